"""Numerical inverse kinematics of the arm for a desired flange pose (damped least squares).

Used to place the robot at the start of a run; the controller itself never needs IK.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem._validate import as_transform, as_vector
from tandem.errors import TandemError
from tandem.kinematics.arm import ArmModel
from tandem.kinematics.transforms import rotation_log

FloatArray = NDArray[np.float64]


class IKError(TandemError):
    """No joint solution was found near the seed."""


def solve_flange_pose(
    arm: ArmModel,
    T_base_flange: npt.ArrayLike,
    q_seed: npt.ArrayLike,
    *,
    tol_m: float = 1e-10,
    tol_rad: float = 1e-10,
    max_iterations: int = 100,
    damping: float = 1e-6,
) -> FloatArray:
    """Joint angles (6,) near ``q_seed`` that put the flange at ``T_base_flange``.

    A joint that wound more than half a turn from the seed is unwound by whole turns (the same
    pose); the solution must lie within the arm's joint limits.

    Raises:
        IKError: when the pose is not reached within the tolerances, or only outside the limits.

    """
    target = as_transform("T_base_flange", T_base_flange)
    seed = as_vector("q_seed", q_seed, 6)
    q = seed.copy()
    for _ in range(max_iterations):
        T = arm.forward(q)
        err = np.concatenate([target[:3, 3] - T[:3, 3], rotation_log(target[:3, :3] @ T[:3, :3].T)])
        if np.linalg.norm(err[:3]) < tol_m and np.linalg.norm(err[3:]) < tol_rad:
            return _within_limits(arm, seed, q)
        J = arm.jacobian(q)
        step = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), err)
        q = q + step
    raise IKError(
        f"no joint solution reaches the requested flange pose from the seed "
        f"(position error {np.linalg.norm(err[:3]):.3g} m, rotation error "
        f"{np.linalg.norm(err[3:]):.3g} rad)"
    )


def _within_limits(arm: ArmModel, seed: FloatArray, q: FloatArray) -> FloatArray:
    """``q`` unwound towards the seed by whole turns where it wound past half a turn; in limits."""
    d = q - seed
    if np.any(np.abs(d) > np.pi):
        q = seed + (d + np.pi) % (2.0 * np.pi) - np.pi
    lo, hi = arm.limits.lower, arm.limits.upper
    bad = np.flatnonzero((q < lo) | (q > hi))
    if bad.size:
        j = int(bad[0])
        raise IKError(
            f"the flange pose is reached only with joint {j + 1} at {q[j]:.4g} rad, outside its "
            f"limits [{lo[j]:.4g}, {hi[j]:.4g}] rad"
        )
    return q
