"""The compiled tick's one kernel and the workspace it runs in.

:class:`Workspace` holds, in one float64 array (``work``) and one int64 array (``ints``),
everything a controller layout needs: the QP's ``A``, ``b``, ``H``, ``f`` (the controller's own
buffers are views of it), the solution, the per-fixture worst rows, the fixture kernels' table and
parameters, and DAQP's problem, result and settings structures, which point into it. A kernel
then takes a handful of arguments (each argument costs numba ≈ 0.15 µs to pass).

:func:`run` does, by the bits of ``phases``: the compiled fixtures' rows (``ROWS``), the
objective (``OBJECTIVE``), DAQP (``QP``), the step's safety check (``CHECK``) and the tip motion
(``ACHIEVED``). A tick with only compiled fixtures and terms runs all five in one call.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from tandem.control.compiled import assemble, qp, rows
from tandem.kinematics.jit import njit

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

ROWS, OBJECTIVE, QP, CHECK, ACHIEVED = 1, 2, 4, 8, 16
ALL = ROWS | OBJECTIVE | QP | CHECK | ACHIEVED
#: More bits of :func:`run`'s ``flags``: the objective's cable column is given
#: (``USE_COLUMN``); the step so far is not all zero (``PRIOR_NONZERO``); the tick's first
#: linearisation without a feedforward (``FIRST``); the objective's residual after a feedforward
#: (``AFTER_PRIOR``) or re-linearised (``RELINEARISED``), else the request itself.
USE_COLUMN, PRIOR_NONZERO, FIRST, AFTER_PRIOR, RELINEARISED = 32, 64, 128, 256, 512
#: The servo lag's phase: the fixture rows (all but the velocity limits') become rows on the
#: realised motion, and the objective with them, before the QP (``Controller._apply_carry``,
#: ``Controller._objective_on_motion``; the lag and the carry in ``lag``).
LAG = 1024
#: ``ACHIEVED`` on the realised motion (``(1 - c) dq + carry`` for the arm) rather than the command.
ACHIEVED_ON_MOTION = 2048
#: :func:`run`'s exit flag when the request is not finite (DAQP's own flags are small).
NOT_FINITE = -1000

# Header of ``ints``: sizes, then offsets into ``work`` and into ``ints``.
(M, NV, NFIX, NK, NSPANS, NTERMS, BOUNDED) = range(7)
(F_A, F_B, F_H, F_F, F_X, F_LAM, F_UP, F_WORST, F_ACH, F_DQ, F_D, F_DMAT, F_PAR, F_TERMS) = range(
    7, 21
)
F_SET, F_SPEED, F_CDM, F_LAG = 21, 22, 23, 24
(I_TABLE, I_STARTS, I_HARD, I_PROB, I_RES, I_SENSE, I_CARRY) = range(25, 32)
HEADER = 32


class Workspace:
    """The arrays of one controller layout (see the module docstring).

    Args:
        m: QP rows (fixture rows then slack rows); n_var: unknowns (7, then one slack per soft
            fixture); n_fix_rows: fixture rows.
        table, params: the compiled fixtures' kernel table and parameters.
        starts: (k,) first row of each enabled fixture; hard: (k,) 1 for the hard ones.
        terms: (t, 5) compiled secondary objective terms; D: (7, 7) Tikhonov term.
        speed: (7,) the velocity limits' largest rates when the rows get their second-order
            margins (None: first order only).
        cdm_bounds: the CDM model's bounds on ``|dp/dl|`` and ``|d²p/dl²|``.
        carry_rows: the fixture rows on the realised motion with a servo lag (the ``LAG``
            phase), and servo_lag: that lag ``c``; the tick writes its carry into :attr:`carry`.

    """

    def __init__(
        self,
        *,
        m: int,
        n_var: int,
        n_fix_rows: int,
        table: IntArray,
        params: FloatArray,
        starts: IntArray,
        hard: IntArray,
        terms: FloatArray,
        D: FloatArray,
        speed: FloatArray | None,
        cdm_bounds: tuple[float, float],
        carry_rows: IntArray | None = None,
        servo_lag: float = 0.0,
    ) -> None:
        k = starts.size
        rows_lag = np.zeros(0, dtype=np.int64) if carry_rows is None else carry_rows
        sizes = [
            (F_A, m * n_var),
            (F_B, m),
            (F_H, n_var * n_var),
            (F_F, n_var),
            (F_X, n_var),
            (F_LAM, max(m, 1)),
            (F_UP, m),
            (F_WORST, k),
            (F_ACH, 3),
            (F_DQ, 7),
            (F_D, 7),
            (F_DMAT, 49),
            (F_PAR, params.size),
            (F_TERMS, terms.size),
            (F_SET, qp.SETTINGS_WORDS),
            (F_SPEED, 7),
            (F_CDM, 2),
            (F_LAG, 7),
        ]
        header = np.zeros(HEADER, dtype=np.int64)
        header[[M, NV, NFIX, NK, NSPANS, NTERMS, BOUNDED]] = [
            m, n_var, n_fix_rows, table.shape[0], k, terms.shape[0], int(speed is not None),
        ]  # fmt: skip
        offset = 0
        for slot, size in sizes:
            header[slot] = offset
            offset += size
        self.work = np.zeros(offset)
        int_sizes = [
            (I_TABLE, table.size),
            (I_STARTS, k),
            (I_HARD, k),
            (I_PROB, qp.PROBLEM_WORDS),
            (I_RES, qp.RESULT_WORDS),
            (I_SENSE, -(-m // 2)),
            (I_CARRY, rows_lag.size + 1),
        ]
        offset = HEADER
        for slot, size in int_sizes:
            header[slot] = offset
            offset += size
        self.ints = np.zeros(offset, dtype=np.int64)
        self.ints[:HEADER] = header
        self.header = header
        self.A = self.view(F_A, m * n_var).reshape(m, n_var)
        self.b = self.view(F_B, m)
        self.H = self.view(F_H, n_var * n_var).reshape(n_var, n_var)
        self.f = self.view(F_F, n_var)
        self.x = self.view(F_X, n_var)
        self.worst = self.view(F_WORST, k)
        self.dq = self.view(F_DQ, 7)
        self.achieved = self.view(F_ACH, 3)  # the step's tip motion (the ACHIEVED phase)
        self.d = self.view(F_D, 7)
        if speed is not None:
            self.view(F_SPEED, 7)[...] = speed
        self.view(F_CDM, 2)[...] = cdm_bounds
        self.view(F_UP, m)[...] = 1e30  # DAQP's "no upper bound", as solvers.solve_daqp
        self.view(F_DMAT, 49)[...] = D.reshape(-1)
        self.view(F_PAR, params.size)[...] = params
        self.view(F_TERMS, terms.size)[...] = terms.reshape(-1)
        self._ints(I_TABLE, table.size)[...] = table.reshape(-1)
        self._ints(I_STARTS, k)[...] = starts
        self._ints(I_HARD, k)[...] = hard
        carry = self._ints(I_CARRY, rows_lag.size + 1)
        carry[0] = rows_lag.size
        carry[1:] = rows_lag
        lag = self.view(F_LAG, 7)  # the servo lag c, then its carry c·qd·dt (6)
        lag[0] = servo_lag
        self.carry = lag[1:]
        self.direct = qp.direct_available()
        if self.direct:
            self.view(F_SET, qp.SETTINGS_WORDS)[...] = qp.default_settings()
            base, ints = self.work.ctypes.data, self.ints.ctypes.data
            qp.write_problem(
                self._ints(I_PROB, qp.PROBLEM_WORDS),
                n_var,
                m,
                {
                    "H": base + 8 * int(header[F_H]),
                    "f": base + 8 * int(header[F_F]),
                    "A": base + 8 * int(header[F_A]),
                    "bupper": base + 8 * int(header[F_UP]),
                    "blower": base + 8 * int(header[F_B]),
                    "sense": ints + 8 * int(header[I_SENSE]),
                },
            )
            qp.write_result(
                self._ints(I_RES, qp.RESULT_WORDS),
                base + 8 * int(header[F_X]),
                base + 8 * int(header[F_LAM]),
            )

    def view(self, slot: int, size: int) -> FloatArray:
        """The ``size`` words of ``work`` at the offset in header ``slot``."""
        o = int(self.header[slot])
        return self.work[o : o + size]

    def _ints(self, slot: int, size: int) -> IntArray:
        o = int(self.header[slot])
        return self.ints[o : o + size]


@njit
def run(
    st0: FloatArray,
    st: FloatArray,
    work: FloatArray,
    ints: IntArray,
    target: FloatArray,
    column: FloatArray,
    dq_prior: FloatArray,
    flags: int,
    dt: float,
) -> tuple[int, int, float, float, float, float, float, float]:  # pragma: no cover
    """One iteration's work, by the bits of ``flags`` (module docstring and above).

    Args:
        st0: packed state at the measured configuration.
        st: packed state at the linearisation point.
        work: the :class:`Workspace`'s float array.
        ints: the :class:`Workspace`'s int array.
        target: (3,) the requested tip displacement [m].
        column: (3,) the objective's cable column (with ``USE_COLUMN``).
        dq_prior: (7,) the step taken so far this tick.
        flags: the phases to run and how (module constants).
        dt: period [s].

    Returns:
        ``(exit flag, DAQP iterations, x·x, ‖J dq - target‖, worst hard row, target·target,
        achieved·achieved, DAQP's own time [s])``; the exit flag is DAQP's (0 when ``QP`` was
        not asked, :data:`NOT_FINITE` for a request that is not finite). The step so far plus
        this increment is left in the workspace's ``dq``.

    """
    nan = math.nan
    if not (math.isfinite(target[0]) and math.isfinite(target[1]) and math.isfinite(target[2])):
        return NOT_FINITE, 0, nan, nan, nan, nan, nan, nan
    m, nv, nfix = ints[M], ints[NV], ints[NFIX]
    A = work[ints[F_A] : ints[F_A] + m * nv].reshape((m, nv))
    b = work[ints[F_B] : ints[F_B] + m]
    H = work[ints[F_H] : ints[F_H] + nv * nv].reshape((nv, nv))
    f = work[ints[F_F] : ints[F_F] + nv]
    x = work[ints[F_X] : ints[F_X] + nv]
    dq = work[ints[F_DQ] : ints[F_DQ] + 7]
    d = work[ints[F_D] : ints[F_D] + 7]
    use_column = (flags & USE_COLUMN) != 0
    if flags & ROWS:
        bounded = ints[BOUNDED] != 0
        first = (flags & FIRST) != 0
        if bounded:  # Controller._step_bound
            speed = work[ints[F_SPEED] : ints[F_SPEED] + 7]
            for j in range(7):
                if first:
                    d[j] = speed[j] * dt
                else:
                    d[j] = abs(speed[j] * dt) + abs(dq_prior[j])
        nk = ints[NK]
        table = ints[ints[I_TABLE] : ints[I_TABLE] + 4 * nk].reshape((nk, 4))
        params = work[ints[F_PAR] : ints[F_TERMS]]
        d1, d2 = work[ints[F_CDM]], work[ints[F_CDM] + 1]
        nonzero = (flags & PRIOR_NONZERO) != 0
        rows.fill_rows(st, table, params, dt, dq_prior, nonzero, d, bounded, d1, d2, A, b)
    if flags & OBJECTIVE:
        D = work[ints[F_DMAT] : ints[F_DMAT] + 49].reshape((7, 7))
        nt = ints[NTERMS]
        terms = work[ints[F_TERMS] : ints[F_TERMS] + 5 * nt].reshape((nt, 5))
        mode = assemble.FIRST
        if flags & AFTER_PRIOR:
            mode = assemble.AFTER_PRIOR
        elif flags & RELINEARISED:
            mode = assemble.RELINEARISED
        assemble.objective(st0, st, mode, target, dq_prior, column, use_column, D, terms, H, f)
    if flags & LAG:
        lag = work[ints[F_LAG] : ints[F_LAG] + 7]
        scale = 1.0 - lag[0]
        o = ints[I_CARRY]
        for r in range(ints[o]):
            i = ints[o + 1 + r]
            acc = 0.0
            for j in range(6):
                acc += A[i, j] * lag[1 + j]
            b[i] -= acc
            for j in range(6):
                A[i, j] = A[i, j] * scale
        # The objective on the realised motion too (Controller._objective_on_motion).
        D = work[ints[F_DMAT] : ints[F_DMAT] + 49].reshape((7, 7))
        for i in range(7):
            acc = 0.0
            for j in range(6):
                acc += (H[i, j] - D[i, j]) * lag[1 + j]
            f[i] += acc
        for i in range(6):
            f[i] *= scale
        for i in range(7):
            for j in range(7):
                qij = H[i, j] - D[i, j]
                if i < 6:
                    qij *= scale
                if j < 6:
                    qij *= scale
                H[i, j] = qij + D[i, j]
    flag, its, seconds = 0, 0, nan
    if flags & QP:
        res = ints[ints[I_RES] : ints[I_RES] + qp.RESULT_WORDS]
        qp.daqp_quadprog(
            res.ctypes.data, ints[ints[I_PROB] :].ctypes.data, work[ints[F_SET] :].ctypes.data
        )
        flag, its = qp.result_flag(res)
        times = res.view(np.float64)
        seconds = times[qp.SETUP_TIME] + times[qp.SOLVE_TIME]
        if flag != 1 and flag != 2:
            return flag, its, nan, nan, nan, nan, nan, seconds
    xx = hard_min = nan
    if flags & CHECK:
        xx = 0.0
        for j in range(nv):
            xx += x[j] * x[j]
        for j in range(7):
            dq[j] = dq_prior[j] + x[j]
        nspans = ints[NSPANS]
        starts = ints[ints[I_STARTS] : ints[I_STARTS] + nspans]
        hard = ints[ints[I_HARD] : ints[I_HARD] + nspans]
        worst = work[ints[F_WORST] : ints[F_WORST] + nspans]
        _worst_rows(A, b, x, nfix, starts, worst)
        hard_min = math.inf
        for k in range(nspans):  # a NaN row (an undefined fixture) makes hard_min NaN: unsafe
            if hard[k] != 0 and (worst[k] < hard_min or math.isnan(worst[k])):
                hard_min = worst[k]
                if math.isnan(hard_min):
                    break
    residual = t2 = a2 = nan
    if flags & ACHIEVED:
        ach = work[ints[F_ACH] : ints[F_ACH] + 3]
        J = np.empty((3, 7))
        assemble.tip_jacobian(st0, column, use_column, J)
        motion = np.empty(7)
        for j in range(7):
            motion[j] = dq[j]
        if flags & ACHIEVED_ON_MOTION:  # Controller._motion
            lag = work[ints[F_LAG] : ints[F_LAG] + 7]
            for j in range(6):
                motion[j] = (1.0 - lag[0]) * dq[j] + lag[1 + j]
        e2 = t2 = a2 = 0.0
        for k in range(3):
            acc = 0.0
            for j in range(7):
                acc += J[k, j] * motion[j]
            ach[k] = acc
            e = acc - target[k]
            e2 += e * e
            t2 += target[k] * target[k]
            a2 += acc * acc
        residual = math.sqrt(e2)
    return flag, its, xx, residual, hard_min, t2, a2, seconds


@njit
def _worst_rows(
    A: FloatArray,
    b: FloatArray,
    x: FloatArray,
    n_fix_rows: int,
    starts: IntArray,
    worst: FloatArray,
) -> None:  # pragma: no cover
    """Per fixture, the worst ``G x - h`` of the increment ``x`` (slacks added) into ``worst``."""
    nv = A.shape[1]
    k = 0
    n_spans = starts.shape[0]
    for r in range(n_fix_rows):
        while k + 1 < n_spans and r >= starts[k + 1]:
            k += 1
        acc = 0.0
        for j in range(7):
            acc += A[r, j] * x[j]
        value = acc - b[r]
        if nv > 7:
            soft = 0.0
            for j in range(7, nv):
                soft += A[r, j] * x[j]
            value = value + soft
        if r == starts[k] or value < worst[k] or math.isnan(value):
            worst[k] = value  # NaN stays: no later value compares below it
