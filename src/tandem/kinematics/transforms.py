"""Rigid-transform helpers (SI units; ``T_a_b`` maps coordinates in frame b into frame a).

Rotations off the control tick's hot path go through ``scipy.spatial.transform.Rotation``; the
tick itself never calls these (its kinematics are written out in :mod:`tandem.kinematics.arm`).
SciPy's ``spatial`` package is imported on first use (:func:`scipy_rotation`): a third of a
second that a process needing no rotation (a command that only reads files, a sweep's driver)
does not pay.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def scipy_rotation() -> Any:
    """``scipy.spatial.transform.Rotation`` (imported on first use)."""
    from scipy.spatial.transform import Rotation

    return Rotation


def rot_x(angle_rad: float) -> FloatArray:
    """Rotation about x by ``angle_rad``."""
    return np.asarray(
        scipy_rotation().from_rotvec([angle_rad, 0.0, 0.0]).as_matrix(), dtype=np.float64
    )


def rot_z(angle_rad: float) -> FloatArray:
    """Rotation about z by ``angle_rad``."""
    return np.asarray(
        scipy_rotation().from_rotvec([0.0, 0.0, angle_rad]).as_matrix(), dtype=np.float64
    )


def make_transform(R: npt.ArrayLike, p: npt.ArrayLike) -> FloatArray:
    """(4, 4) transform from a rotation (3, 3) and a translation (3,) in metres."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def invert(T: npt.ArrayLike) -> FloatArray:
    """Inverse of a rigid transform: ``invert(T_a_b) == T_b_a``."""
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def rotation_log(R: npt.ArrayLike) -> FloatArray:
    """Rotation vector (axis × angle, radians) of a rotation matrix."""
    return np.asarray(scipy_rotation().from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec())


def rotation_angle(R: npt.ArrayLike) -> float:
    """Angle of a rotation matrix in radians, in [0, π]."""
    return float(scipy_rotation().from_matrix(np.asarray(R, dtype=np.float64)).magnitude())
