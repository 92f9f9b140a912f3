"""The simulator's forward kinematics of the true arm: the flange pose alone, once per period.

:meth:`ArmModel.chain <tandem.kinematics.arm.ArmModel.chain>` also returns every joint's axis,
origin and their cross products, which the controller's Jacobians need and the simulated world
does not. :class:`FlangePose` evaluates only ``T_base_flange``, with the same floating-point
operations in the same order as ``ArmModel.chain``, so the pose is the same to the last bit
(``tests/test_sim.py`` checks it on every arm model) at less than half the cost. Where numba is
installed, the same arithmetic runs compiled (:func:`tandem.sim.kernels.flange_pose`, the same
bits again) at a fraction of the interpreter's cost.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from tandem.kinematics.arm import ArmModel
from tandem.kinematics.jit import NUMBA_AVAILABLE

FloatArray = NDArray[np.float64]

__all__ = ["FlangePose"]

# Link twist classes, as ArmModel's forward-kinematics fast paths.
_GENERIC, _ALPHA_ZERO, _ALPHA_PLUS, _ALPHA_MINUS = 0, 1, 2, 3


class FlangePose:
    """``T_base_flange(q)`` of one arm model (standard DH), for the simulated truth."""

    def __init__(self, arm: ArmModel, *, compiled: bool = NUMBA_AVAILABLE) -> None:
        rows = []
        for a, d, alpha in zip(arm.dh.a, arm.dh.d, arm.dh.alpha, strict=True):
            ca, sa = float(np.cos(alpha)), float(np.sin(alpha))
            kind = _GENERIC
            if abs(sa) < 1e-15:
                kind = _ALPHA_ZERO if ca > 0 else _GENERIC
            elif abs(ca) < 1e-15:
                kind = _ALPHA_PLUS if sa > 0 else _ALPHA_MINUS
            rows.append((float(a), float(d), ca, sa, kind))
        self._dh = tuple(rows)
        self._dh_array = np.array(rows, dtype=np.float64)
        self._kernel = None
        if compiled:
            from tandem.sim.kernels import flange_pose

            self._kernel = flange_pose

    def __call__(self, q: list[float] | FloatArray) -> FloatArray:
        """(4, 4) ``T_base_flange`` at the six joint angles ``q`` [rad] (floats or an array)."""
        if self._kernel is not None:
            arr = np.asarray(q, dtype=np.float64)
            if arr.shape == (len(self._dh),):  # else the loop below says what is wrong
                out = np.empty((4, 4))
                self._kernel(arr, self._dh_array, out)
                return out
        if isinstance(q, np.ndarray):
            q = q.tolist()
        # Rotation columns x, y, z and origin p, turned link by link by Rz(q_i) then Rx(alpha_i)
        # exactly as in ArmModel._chain.
        x0, x1, x2, y0, y1, y2, z0, z1, z2 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
        px = py = pz = 0.0
        for (a, d, ca, sa, kind), qi in zip(self._dh, q, strict=True):
            c, s = math.cos(qi), math.sin(qi)
            nx0, nx1, nx2 = c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2
            w0, w1, w2 = c * y0 - s * x0, c * y1 - s * x1, c * y2 - s * x2
            px, py, pz = px + a * nx0 + d * z0, py + a * nx1 + d * z1, pz + a * nx2 + d * z2
            x0, x1, x2 = nx0, nx1, nx2
            if kind == _ALPHA_ZERO:
                y0, y1, y2 = w0, w1, w2
            elif kind == _ALPHA_PLUS:
                y0, y1, y2, z0, z1, z2 = z0, z1, z2, -w0, -w1, -w2
            elif kind == _ALPHA_MINUS:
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
        return np.array(
            [[x0, y0, z0, px], [x1, y1, z1, py], [x2, y2, z2, pz], [0.0, 0.0, 0.0, 1.0]]
        )
