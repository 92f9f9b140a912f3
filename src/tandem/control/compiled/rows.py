"""Compiled kernels of tandem's fixtures: their rows ``G dq ≥ h``, margins and remainder bounds.

Each kernel computes what its fixture's Python ``rows_into`` / ``margin`` computes
(:mod:`tandem.fixtures`), with the same formulas in the same order, reading the packed state of
:mod:`tandem.kinematics.compiled` (``st``) and the fixture's parameters (:class:`Kernel`). The
table that drives :func:`fill_rows` and :func:`margins` has one row per compiled fixture:
``kind, first row, number of rows, offset of its parameters``.

Parameter layouts, by kind (:class:`~tandem.fixtures.base.KernelKind`):

* ``VELOCITY_LIMITS``, ``POSITION_LIMITS``: lower (7), upper (7);
* ``RCM``: ``p_rcm`` (3), ε, cos(π/n), ε cos(π/n), n, the (n, 2) plane directions;
* ``CONE``: the unit axis (3), cos θ_tol, θ_tol;
* ``HALFSPACE``: point (3), unit normal (3), tracked point (0 tip, 1 CDM base, 2 flange);
* ``RAW_ROWS``: ``G`` (k, 7) row-major, ``h`` (k).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from tandem.kinematics.compiled import COLUMN, P_TIP, T_CDMBASE, T_FLANGE, ZXO, O, Z
from tandem.kinematics.jit import njit

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

VELOCITY_LIMITS, POSITION_LIMITS, RCM, CONE, HALFSPACE, RAW_ROWS = 1, 2, 3, 4, 5, 6
#: Columns of the kernel table.
KIND, START, COUNT, OFFSET = 0, 1, 2, 3

# pragma: no cover below: compiled code is exercised by the tests but not seen by coverage.


@njit
def linear_row(
    st: FloatArray, k: int, px: float, py: float, pz: float, out: FloatArray
) -> None:  # pragma: no cover
    """Row ``k`` (0 x, 1 y, 2 z) of the arm's (3, 6) linear Jacobian at ``p``, into ``out`` (6,)."""
    for j in range(6):
        z0, z1, z2 = st[Z + 3 * j], st[Z + 3 * j + 1], st[Z + 3 * j + 2]
        if k == 0:
            out[j] = (z1 * pz - z2 * py) - st[ZXO + 3 * j]
        elif k == 1:
            out[j] = (z2 * px - z0 * pz) - st[ZXO + 3 * j + 1]
        else:
            out[j] = (z0 * py - z1 * px) - st[ZXO + 3 * j + 2]


@njit
def directional(
    st: FloatArray, p: FloatArray, n: FloatArray, out: FloatArray
) -> None:  # pragma: no cover
    """``nᵀ J(p)`` on the arm columns, ``Z (p × n) - (Z×O) n``, into ``out`` (6,)."""
    c0 = p[1] * n[2] - p[2] * n[1]
    c1 = p[2] * n[0] - p[0] * n[2]
    c2 = p[0] * n[1] - p[1] * n[0]
    for j in range(6):
        zc = st[Z + 3 * j] * c0 + st[Z + 3 * j + 1] * c1 + st[Z + 3 * j + 2] * c2
        zo = st[ZXO + 3 * j] * n[0] + st[ZXO + 3 * j + 1] * n[1] + st[ZXO + 3 * j + 2] * n[2]
        out[j] = zc - zo


@njit
def point_bound(st: FloatArray, p: FloatArray, d: FloatArray) -> float:  # pragma: no cover
    """:func:`tandem.fixtures.curvature.point_bound` of the point ``p`` for the step bound ``d``."""
    rho = np.empty(6)
    rho_max = 0.0
    for j in range(6):
        e0 = p[0] - st[O + 3 * j]
        e1 = p[1] - st[O + 3 * j + 1]
        e2 = p[2] - st[O + 3 * j + 2]
        rho[j] = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        rho_max = max(rho_max, rho[j])
    s = 0.0
    for j in range(6):
        s += d[j]
    total = 0.0
    before = 0.0
    for j in range(6):
        r = rho[j] + 2.0 * s * rho_max
        before_j = (before + d[j]) - d[j]  # cumsum(d) - d, as the reference
        total += r * d[j] * (d[j] + 2.0 * before_j)
        before += d[j]
    return float(0.5 * total)


@njit
def tip_bound(
    st: FloatArray, p: FloatArray, d: FloatArray, d1: float, d2: float
) -> float:  # pragma: no cover
    """:func:`tandem.fixtures.curvature.tip_bound`."""
    arm = point_bound(st, p, d)
    s = 0.0
    for j in range(6):
        s += d[j]
    dl = d[6]
    return float(arm + dl * d1 * s + 0.5 * dl * dl * d2)


@njit
def _box(G: FloatArray) -> None:  # pragma: no cover
    for i in range(7):
        for j in range(7):
            G[i, j] = 1.0 if i == j else 0.0
            G[7 + i, j] = -1.0 if i == j else 0.0


@njit
def axis_point(
    st: FloatArray, x: float, y: float, z: float
) -> tuple[FloatArray, FloatArray, FloatArray]:  # pragma: no cover
    """The shaft axis ``s``, its point ``p_c`` closest to ``(x, y, z)`` and that point's (3, 6) Jacobian.

    As ``CoupledState.closest_axis_point``; for the RCM rows and the shaft-centring term.
    """
    s = np.empty(3)
    pb = np.empty(3)
    for k in range(3):
        s[k] = st[T_CDMBASE + 4 * k + 2]
        pb[k] = st[T_CDMBASE + 4 * k + 3]
    t = (x - pb[0]) * s[0] + (y - pb[1]) * s[1] + (z - pb[2]) * s[2]
    pc = np.empty(3)
    for k in range(3):
        pc[k] = pb[k] + t * s[k]
    LJ = np.empty((3, 6))
    for k in range(3):
        linear_row(st, k, pc[0], pc[1], pc[2], LJ[k])
    return s, pc, LJ


@njit
def _rcm(
    st: FloatArray, P: FloatArray, G: FloatArray, h: FloatArray, d: FloatArray, bounded: bool
) -> None:  # pragma: no cover
    n_planes = int(P[6])
    s, pc, LJ = axis_point(st, P[0], P[1], P[2])
    offset = P[5]
    if bounded:
        b = point_bound(st, pc, d)
        along_row = np.empty(6)
        directional(st, pc, s, along_row)
        along = 0.0
        ssum = 0.0
        for j in range(6):
            along += abs(along_row[j]) * d[j]
            ssum += d[j]
        offset -= P[4] * (b + ssum * (along + b))
    for i in range(n_planes):
        c0, c1 = P[7 + 2 * i], P[8 + 2 * i]
        u0 = c0 * st[T_CDMBASE] + c1 * st[T_CDMBASE + 1]
        u1 = c0 * st[T_CDMBASE + 4] + c1 * st[T_CDMBASE + 5]
        u2 = c0 * st[T_CDMBASE + 8] + c1 * st[T_CDMBASE + 9]
        for j in range(6):
            G[i, j] = -(u0 * LJ[0, j] + u1 * LJ[1, j] + u2 * LJ[2, j])
        h[i] = (u0 * (pc[0] - P[0]) + u1 * (pc[1] - P[1]) + u2 * (pc[2] - P[2])) - offset


@njit
def _cone(
    st: FloatArray, P: FloatArray, G: FloatArray, h: FloatArray, d: FloatArray, bounded: bool
) -> None:  # pragma: no cover
    sx, sy, sz = st[T_CDMBASE + 2], st[T_CDMBASE + 6], st[T_CDMBASE + 10]
    ax, ay, az = P[0], P[1], P[2]
    c0 = sy * az - sz * ay
    c1 = sz * ax - sx * az
    c2 = sx * ay - sy * ax
    for j in range(6):
        G[0, j] = st[Z + 3 * j] * c0 + st[Z + 3 * j + 1] * c1 + st[Z + 3 * j + 2] * c2
    value = P[3] - (ax * sx + ay * sy + az * sz)
    if bounded:
        s = 0.0
        for j in range(6):
            s += d[j]
        value += 0.5 * s * s
    h[0] = value


@njit
def _tracked(st: FloatArray, code: float, p: FloatArray) -> None:  # pragma: no cover
    for k in range(3):
        if code == 0.0:
            p[k] = st[P_TIP + k]
        elif code == 1.0:
            p[k] = st[T_CDMBASE + 4 * k + 3]
        else:
            p[k] = st[T_FLANGE + 4 * k + 3]


@njit
def _halfspace(
    st: FloatArray,
    P: FloatArray,
    G: FloatArray,
    h: FloatArray,
    d: FloatArray,
    bounded: bool,
    d1: float,
    d2: float,
) -> None:  # pragma: no cover
    p = np.empty(3)
    _tracked(st, P[6], p)
    n = P[3:6]
    if P[6] == 0.0:  # the tip: nᵀ [J_arm(p_tip) | cdm column], all 7 columns
        row = np.empty(6)
        acc = np.zeros(7)
        for k in range(3):
            linear_row(st, k, p[0], p[1], p[2], row)
            for j in range(6):
                acc[j] += n[k] * row[j]
            acc[6] += n[k] * st[COLUMN + k]
        for j in range(7):
            G[0, j] = acc[j]
    else:
        row = np.empty(6)
        directional(st, p, n, row)
        for j in range(6):
            G[0, j] = row[j]
    value = n[0] * (P[0] - p[0]) + n[1] * (P[1] - p[1]) + n[2] * (P[2] - p[2])
    if bounded:
        value += tip_bound(st, p, d, d1, d2) if P[6] == 0.0 else point_bound(st, p, d)
    h[0] = value


@njit
def fill_rows(
    st: FloatArray,
    table: IntArray,
    params: FloatArray,
    dt: float,
    dq_prior: FloatArray,
    prior_nonzero: bool,
    d: FloatArray,
    bounded: bool,
    d1: float,
    d2: float,
    A: FloatArray,
    b: FloatArray,
) -> None:  # pragma: no cover
    """Write every compiled fixture's rows into ``A[:, :7]`` and ``b`` (the controller's QP).

    Args:
        st: packed state at the linearisation point.
        table: (k, 4) kernel table.
        params: the kernels' parameters.
        dt: period [s].
        dq_prior: (7,) step already taken this tick.
        prior_nonzero: whether ``dq_prior`` has a nonzero entry.
        d: (7,) bound on this iteration's step, for the second-order margins.
        bounded: whether ``d`` applies (else the rows stay first order).
        d1: the CDM's bound on ``|dp/dl|``.
        d2: the CDM's bound on ``|d²p/dl²|`` [1/m].
        A: the QP's rows; columns 7 and beyond (slacks) are left alone.
        b: the QP's right-hand sides.

    """
    for f in range(table.shape[0]):
        kind, r0, nr, o = table[f, KIND], table[f, START], table[f, COUNT], table[f, OFFSET]
        G = A[r0 : r0 + nr, :7]
        h = b[r0 : r0 + nr]
        if kind == VELOCITY_LIMITS:
            _box(G)
            for i in range(7):
                lo = params[o + i] * dt
                hi = -params[o + 7 + i] * dt
                if prior_nonzero:
                    lo = lo + -dq_prior[i]
                    hi = hi + dq_prior[i]
                h[i] = lo
                h[7 + i] = hi
        elif kind == POSITION_LIMITS:
            _box(G)
            for i in range(7):
                h[i] = params[o + i] - st[i]
                h[7 + i] = st[i] - params[o + 7 + i]
        elif kind == RCM:
            _rcm(st, params[o:], G, h, d, bounded)
        elif kind == CONE:
            _cone(st, params[o:], G, h, d, bounded)
        elif kind == HALFSPACE:
            _halfspace(st, params[o:], G, h, d, bounded, d1, d2)
        elif kind == RAW_ROWS:
            for i in range(nr):
                for j in range(7):
                    G[i, j] = params[o + 7 * i + j]
                h[i] = params[o + 7 * nr + i]


@njit
def margins(
    st: FloatArray, table: IntArray, params: FloatArray, out: FloatArray
) -> None:  # pragma: no cover
    """Each compiled fixture's ``margin(state)`` into ``out`` (k,), as its Python method.

    The velocity limits' margin is 0; the position limits' the smallest distance to a bound; the
    raw rows' ``min(-h)``.
    """
    p = np.empty(3)
    for f in range(table.shape[0]):
        kind, nr, o = table[f, KIND], table[f, COUNT], table[f, OFFSET]
        if kind == VELOCITY_LIMITS:
            out[f] = 0.0
        elif kind == POSITION_LIMITS:
            m = math.inf
            for i in range(7):
                m = min(m, st[i] - params[o + i], params[o + 7 + i] - st[i])
            out[f] = m
        elif kind == RCM:
            t = 0.0
            for k in range(3):
                t += (params[o + k] - st[T_CDMBASE + 4 * k + 3]) * st[T_CDMBASE + 4 * k + 2]
            sq = 0.0
            for k in range(3):
                e = st[T_CDMBASE + 4 * k + 3] + t * st[T_CDMBASE + 4 * k + 2] - params[o + k]
                sq += e * e
            out[f] = params[o + 3] - math.sqrt(sq)
        elif kind == CONE:
            c = 0.0
            for k in range(3):
                c += params[o + k] * st[T_CDMBASE + 4 * k + 2]
            out[f] = params[o + 4] - math.acos(max(-1.0, min(1.0, c)))
        elif kind == HALFSPACE:
            _tracked(st, params[o + 6], p)
            v = 0.0
            for k in range(3):
                v += params[o + 3 + k] * (p[k] - params[o + k])
            out[f] = v
        elif kind == RAW_ROWS:
            m = math.inf
            for i in range(nr):
                m = min(m, -params[o + 7 * nr + i])
            out[f] = m


@njit
def step_limits(
    table: IntArray,
    params: FloatArray,
    q: FloatArray,
    dq: FloatArray,
    period: float,
    tol: float,
    bad: IntArray,
) -> None:  # pragma: no cover
    """Per limit fixture, the first variable the step breaks (-1: none), as ``Supervisor.check_dq``.

    Velocity limits: ``dq`` outside ``[lower · period - tol, upper · period + tol]``; position
    limits: ``q + dq`` further outside a bound than ``q`` already was (or than 0), by ``tol``.
    """
    for f in range(table.shape[0]):
        kind, o = table[f, KIND], table[f, OFFSET]
        bad[f] = -1
        for i in range(7):
            lower, upper = params[o + i], params[o + 7 + i]
            if kind == VELOCITY_LIMITS:
                lo, hi = lower * period, upper * period
                broken = dq[i] < lo - tol or dq[i] > hi + tol
            elif kind == POSITION_LIMITS:
                nxt = q[i] + dq[i]
                now_out = max(lower - q[i], q[i] - upper)
                new_out = max(lower - nxt, nxt - upper)
                broken = new_out > max(now_out, 0.0) + tol
            else:
                break
            if broken:
                bad[f] = i
                break
