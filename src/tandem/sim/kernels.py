"""Compiled kernels of the simulator's per-period physics (numba), bit for bit the Python ones.

Each kernel does the plain floating-point arithmetic of the Python code it replaces, operation
by operation in the same order (numba contracts no multiply-add and calls the same libm ``sin``
and ``cos``), so the simulated world is the same to the last bit with or without them
(``tests/test_sim_speed_kernels.py`` checks each against its Python twin). The matrix products
of :func:`mounted_pose` and :func:`tracker_pose` are numba's ``@``, which calls BLAS as numpy's
does (scipy's OpenBLAS, numpy's OpenBLAS): the same bits on the 2-core VM, to rounding wherever
the two libraries pick different kernels. They only save the Python interpreter's per-operation
cost on small arrays, once per control period.

Importing this module imports numba; :mod:`tandem.sim.true_arm`, :mod:`tandem.sim.devices` and
:mod:`tandem.sim.truth_cdm` do so only where numba is installed.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from tandem.kinematics.compiled import dh_link
from tandem.kinematics.jit import njit

FloatArray = NDArray[np.float64]

__all__ = [
    "arm_step",
    "encoder_reading",
    "flange_pose",
    "mounted_pose",
    "tracker_pose",
    "truth_tip",
    "velocity_clamp",
]


@njit
def flange_pose(q: FloatArray, dh: FloatArray, out: FloatArray) -> None:  # pragma: no cover
    """Fill ``out`` (4, 4) with ``T_base_flange`` at ``q`` (n,), as ``FlangePose`` computes it.

    ``dh`` (n, 5): per link ``a, d, cos α, sin α, twist class`` (``tandem.sim.true_arm``).
    """
    x0, x1, x2, y0, y1, y2, z0, z1, z2 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    px = py = pz = 0.0
    for j in range(dh.shape[0]):
        a, d, ca, sa, kind = dh[j, 0], dh[j, 1], dh[j, 2], dh[j, 3], dh[j, 4]
        x0, x1, x2, y0, y1, y2, z0, z1, z2, px, py, pz = dh_link(
            q[j], a, d, ca, sa, kind, x0, x1, x2, y0, y1, y2, z0, z1, z2, px, py, pz
        )
    out[0, 0], out[0, 1], out[0, 2], out[0, 3] = x0, y0, z0, px
    out[1, 0], out[1, 1], out[1, 2], out[1, 3] = x1, y1, z1, py
    out[2, 0], out[2, 1], out[2, 2], out[2, 3] = x2, y2, z2, pz
    out[3, 0], out[3, 1], out[3, 2], out[3, 3] = 0.0, 0.0, 0.0, 1.0


@njit
def mounted_pose(
    q: FloatArray,
    dh: FloatArray,
    T_flange_tool: FloatArray,
    p_tool: FloatArray,
    T_out: FloatArray,
    p_out: FloatArray,
) -> None:  # pragma: no cover - compiled
    """``FlangePose.mounted``: ``T_out = T_base_flange(q) @ T_flange_tool`` (4, 4), ``p_out`` (3,).

    ``p_out = T_out[:3, :3] @ p_tool + T_out[:3, 3]``. The two products are numba's ``@``, which
    calls BLAS (``dgemm``, ``dgemv``) as numpy's does; ``T_flange_tool`` is C-contiguous.
    """
    F = np.empty((4, 4))
    flange_pose(q, dh, F)
    T = F @ T_flange_tool
    T_out[:, :] = T
    p = np.ascontiguousarray(T[:3, :3]) @ p_tool
    for i in range(3):
        p_out[i] = p[i] + T[i, 3]


@njit
def tracker_pose(
    R_ref_base: FloatArray,
    t_ref_base: FloatArray,
    R_base_cdmbase: FloatArray,
    R_cdm_tip: FloatArray,
    tip_base: FloatArray,
    noise: FloatArray,
    T_out: FloatArray,
) -> None:  # pragma: no cover - compiled
    """``SimulatedTracker``'s marker pose in the reference frame: ``T_out`` (4, 4).

    Rotation ``R_ref_base @ (R_base_cdmbase @ R_cdm_tip)``, position
    ``R_ref_base @ tip_base + t_ref_base + noise`` (numba's ``@``: BLAS, as numpy's).
    """
    R = np.ascontiguousarray(R_ref_base)
    rotation = R @ (np.ascontiguousarray(R_base_cdmbase) @ np.ascontiguousarray(R_cdm_tip))
    p = R @ np.ascontiguousarray(tip_base)
    for i in range(3):
        for j in range(3):
            T_out[i, j] = rotation[i, j]
        T_out[i, 3] = (p[i] + t_ref_base[i]) + noise[i]
        T_out[3, i] = 0.0
    T_out[3, 3] = 1.0


@njit
def arm_step(
    q: FloatArray,
    qd: FloatArray,
    qd_cmd: FloatArray,
    alpha: float,
    dt: float,
    lag_s: float,
    q_out: FloatArray,
    qd_out: FloatArray,
    resolution: float,
    reading_out: FloatArray,
) -> None:  # pragma: no cover - compiled
    """One servo period of ``SimulatedArm.step``: ``qd_out`` and ``q_out`` from ``q`` and ``qd``.

    Per joint ``qd + α (u - qd)`` and ``q + (u · dt + (qd - u) · lag_s)`` (``u`` the command),
    as numpy evaluates the same expressions element by element; ``reading_out`` is the new
    joints' encoder reading (:func:`encoder_reading` of ``q_out``).
    """
    for i in range(q.shape[0]):
        qd0 = qd[i]
        u = qd_cmd[i]
        qd_out[i] = qd0 + alpha * (u - qd0)
        q1 = q[i] + (u * dt + (qd0 - u) * lag_s)
        q_out[i] = q1
        reading_out[i] = np.rint(q1 / resolution) * resolution


@njit
def encoder_reading(q: FloatArray, resolution: float, out: FloatArray) -> None:  # pragma: no cover
    """``out = np.rint(q / resolution) * resolution``, element by element (round half to even)."""
    for i in range(q.shape[0]):
        out[i] = np.rint(q[i] / resolution) * resolution


@njit
def velocity_clamp(qd: FloatArray, limit: float, out: FloatArray) -> None:  # pragma: no cover
    """``out = np.minimum(np.maximum(qd, -limit), limit)``, NaN kept as numpy keeps it."""
    low = -limit
    for i in range(qd.shape[0]):
        v = qd[i]
        if v < low:  # np.maximum(v, -limit): -limit only where v is smaller (never for NaN)
            v = low
        if v > limit:  # np.minimum(v, limit)
            v = limit
        out[i] = v


@njit
def _numpy_sum(values: FloatArray, start: int, stop: int) -> float:  # pragma: no cover
    """``np.sum(values[start:stop])`` in numpy's order for up to 128 elements (truth_cdm's)."""
    n = stop - start
    if n < 8:
        res = 0.0
        for i in range(start, stop):
            res += values[i]
        return float(0.0 + res)
    r0, r1, r2, r3 = values[start], values[start + 1], values[start + 2], values[start + 3]
    r4, r5, r6, r7 = values[start + 4], values[start + 5], values[start + 6], values[start + 7]
    i = 8
    while i < n - n % 8:
        j = start + i
        r0, r1, r2, r3 = r0 + values[j], r1 + values[j + 1], r2 + values[j + 2], r3 + values[j + 3]
        r4, r5 = r4 + values[j + 4], r5 + values[j + 5]
        r6, r7 = r6 + values[j + 6], r7 + values[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    for k in range(start + i, stop):
        res += values[k]
    return float(0.0 + res)


@njit
def truth_tip(
    share: FloatArray,
    bend: float,
    half_segment: float,
    cos_twist: float,
    sin_twist: float,
    tip: FloatArray,
    rotation: FloatArray,
) -> None:  # pragma: no cover - compiled
    """``TruthCDM.tip``'s arithmetic: the tip (3,) and its rotation (3, 3) at the bend Θ.

    Headings ``0, share_0 Θ, share_0 Θ + share_1 Θ, …`` (a running sum), their sines and
    cosines, each coordinate the half segment times two of numpy's pairwise sums.
    """
    n = share.shape[0]
    sin_h = np.empty(n + 1)
    cos_h = np.empty(n + 1)
    sin_h[0], cos_h[0] = math.sin(0.0), math.cos(0.0)
    acc = 0.0
    for j in range(n):
        acc = share[j] * bend if j == 0 else acc + share[j] * bend
        sin_h[j + 1], cos_h[j + 1] = math.sin(acc), math.cos(acc)
    s, c = math.sin(bend), math.cos(bend)
    x = half_segment * (_numpy_sum(sin_h, 0, n) + _numpy_sum(sin_h, 1, n + 1))
    z = half_segment * (_numpy_sum(cos_h, 0, n) + _numpy_sum(cos_h, 1, n + 1))
    tip[0], tip[1], tip[2] = cos_twist * x, sin_twist * x, z
    rotation[0, 0], rotation[0, 1], rotation[0, 2] = cos_twist * c, -sin_twist, cos_twist * s
    rotation[1, 0], rotation[1, 1], rotation[1, 2] = sin_twist * c, cos_twist, sin_twist * s
    rotation[2, 0], rotation[2, 1], rotation[2, 2] = -s, 0.0, c
