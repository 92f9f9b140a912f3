"""Compiled kernels of the simulator's per-period physics (numba), bit for bit the Python ones.

Each kernel does the plain floating-point arithmetic of the Python code it replaces, operation
by operation in the same order (numba contracts no multiply-add and calls the same libm ``sin``
and ``cos``), so the simulated world is the same to the last bit with or without them
(``tests/test_sim_speed_kernels.py`` checks each against its Python twin). They only save the
Python interpreter's per-operation cost on six-element arithmetic, once per control period.

Importing this module imports numba; :mod:`tandem.sim.true_arm` and :mod:`tandem.sim.devices`
do so only where numba is installed.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from tandem.kinematics.jit import njit

FloatArray = NDArray[np.float64]

__all__ = ["arm_step", "flange_pose"]


@njit
def flange_pose(q: FloatArray, dh: FloatArray, out: FloatArray) -> None:  # pragma: no cover
    """Fill ``out`` (4, 4) with ``T_base_flange`` at ``q`` (n,), as ``FlangePose`` computes it.

    ``dh`` (n, 5): per link ``a, d, cos α, sin α, twist class`` (``tandem.sim.true_arm``).
    """
    x0, x1, x2, y0, y1, y2, z0, z1, z2 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    px = py = pz = 0.0
    for j in range(dh.shape[0]):
        a, d, ca, sa, kind = dh[j, 0], dh[j, 1], dh[j, 2], dh[j, 3], dh[j, 4]
        c, s = math.cos(q[j]), math.sin(q[j])
        nx0, nx1, nx2 = c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2
        w0, w1, w2 = c * y0 - s * x0, c * y1 - s * x1, c * y2 - s * x2
        px, py, pz = px + a * nx0 + d * z0, py + a * nx1 + d * z1, pz + a * nx2 + d * z2
        x0, x1, x2 = nx0, nx1, nx2
        if kind == 1.0:  # α = 0
            y0, y1, y2 = w0, w1, w2
        elif kind == 2.0:  # α = +π/2
            y0, y1, y2, z0, z1, z2 = z0, z1, z2, -w0, -w1, -w2
        elif kind == 3.0:  # α = -π/2
            y0, y1, y2, z0, z1, z2 = -z0, -z1, -z2, w0, w1, w2
        else:
            y0, y1, y2, z0, z1, z2 = (
                ca * w0 + sa * z0,
                ca * w1 + sa * z1,
                ca * w2 + sa * z2,
                ca * z0 - sa * w0,
                ca * z1 - sa * w1,
                ca * z2 - sa * w2,
            )
    out[0, 0], out[0, 1], out[0, 2], out[0, 3] = x0, y0, z0, px
    out[1, 0], out[1, 1], out[1, 2], out[1, 3] = x1, y1, z1, py
    out[2, 0], out[2, 1], out[2, 2], out[2, 3] = x2, y2, z2, pz
    out[3, 0], out[3, 1], out[3, 2], out[3, 3] = 0.0, 0.0, 0.0, 1.0


@njit
def arm_step(
    q: FloatArray,
    qd: FloatArray,
    qd_cmd: FloatArray,
    alpha: float,
    half_dt: float,
    q_out: FloatArray,
    qd_out: FloatArray,
) -> None:  # pragma: no cover - compiled
    """One servo period of ``SimulatedArm.step``: ``qd_out`` and ``q_out`` from ``q`` and ``qd``.

    Per joint ``qd1 = qd + α (qd_cmd - qd)`` and ``q + (qd + qd1) · dt/2``, as numpy evaluates
    the same expressions element by element.
    """
    for i in range(q.shape[0]):
        qd0 = qd[i]
        qd1 = qd0 + alpha * (qd_cmd[i] - qd0)
        qd_out[i] = qd1
        q_out[i] = q[i] + (qd0 + qd1) * half_dt
