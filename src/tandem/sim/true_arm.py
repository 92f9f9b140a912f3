"""The simulator's forward kinematics of the true arm: the flange pose alone, once per period.

:meth:`ArmModel.chain <tandem.kinematics.arm.ArmModel.chain>` also returns every joint's axis,
origin and their cross products, which the controller's Jacobians need and the simulated world
does not. :class:`FlangePose` evaluates only ``T_base_flange``, link by link with the same
:func:`~tandem.kinematics.arm.dh_link` as ``ArmModel.chain``, so the pose is the same to the last
bit (``tests/test_sim_fast.py`` checks it on every arm model) at less than half the cost. Where numba is
installed, the same arithmetic runs compiled (:func:`tandem.sim.kernels.flange_pose`, the same
bits again) at a fraction of the interpreter's cost.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tandem.kinematics.arm import ArmModel, dh_link
from tandem.kinematics.jit import NUMBA_AVAILABLE

FloatArray = NDArray[np.float64]

__all__ = ["FlangePose"]


class FlangePose:
    """``T_base_flange(q)`` of one arm model (standard DH), for the simulated truth."""

    def __init__(self, arm: ArmModel, *, compiled: bool = NUMBA_AVAILABLE) -> None:
        self._dh = arm.dh_rows
        self._dh_array = np.array(self._dh, dtype=np.float64)
        self._kernel = self._mounted_kernel = None
        if compiled:
            from tandem.sim.kernels import flange_pose, mounted_pose

            self._kernel, self._mounted_kernel = flange_pose, mounted_pose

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
        x0, x1, x2, y0, y1, y2, z0, z1, z2 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
        px = py = pz = 0.0
        for (a, d, ca, sa, kind), qi in zip(self._dh, q, strict=True):
            x0, x1, x2, y0, y1, y2, z0, z1, z2, px, py, pz = dh_link(
                qi, a, d, ca, sa, kind, x0, x1, x2, y0, y1, y2, z0, z1, z2, px, py, pz
            )
        return np.array(
            [[x0, y0, z0, px], [x1, y1, z1, py], [x2, y2, z2, pz], [0.0, 0.0, 0.0, 1.0]]
        )

    def mounted(
        self, q: FloatArray, T_flange_tool: FloatArray, p_tool: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """The pose (4, 4) of a frame fixed on the flange, and a point of it (3,), in the base [m].

        ``T = T_base_flange(q) @ T_flange_tool`` and ``T[:3, :3] @ p_tool + T[:3, 3]``: new
        arrays, computed by one compiled call where numba is installed (the same products as
        numpy's: ``tests/test_sim_speed_kernels.py``).
        """
        kernel = self._mounted_kernel
        q = np.asarray(q, dtype=np.float64)
        tool, p = T_flange_tool, p_tool
        if (
            kernel is not None
            and q.shape == (len(self._dh),)
            and tool.shape == (4, 4)
            and p.shape == (3,)
            and tool.dtype == p.dtype == np.float64
            and tool.flags.c_contiguous
            and p.flags.c_contiguous
        ):
            T, point = np.empty((4, 4)), np.empty(3)
            kernel(q, self._dh_array, tool, p, T, point)
            return T, point
        T = self(q) @ T_flange_tool
        return T, np.asarray(T[:3, :3] @ p_tool + T[:3, 3], dtype=np.float64)
