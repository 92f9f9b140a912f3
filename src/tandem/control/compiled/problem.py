"""The compiled tick: :meth:`Controller.solve` with its numerical work in compiled kernels.

:class:`CompiledProblem` is made by the controller each time it lays out its problem. It sorts
the enabled fixtures into those with a compiled kernel (:meth:`Fixture.kernel`), whose rows the
kernel writes, and the others (the lesion, user fixtures), whose Python ``rows_into`` fills their
rows of the same arrays; likewise the secondary objective terms (tandem's
:class:`~tandem.control.objectives.CenterShaftOnRCM` is compiled). The QP is DAQP through its C
interface (:mod:`tandem.control.compiled.qp`) where available, else the controller's back-end.
A tick with only compiled parts, one iteration and no feedforward is one kernel call. The
result (step, status, active set, messages) is built by the same code as the reference's.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from tandem.control.compiled import tick
from tandem.control.objectives import CenterShaftOnRCM
from tandem.control.result import FloatArray, TickResult
from tandem.control.solvers import SolverName
from tandem.errors import InvalidInputError
from tandem.fixtures.base import ZERO_STEP, Fixture, FixtureContext, Hardness
from tandem.kinematics.compiled import SIZE, PackedState, pack
from tandem.kinematics.coupled import N_Q, CoupledState

if TYPE_CHECKING:
    from tandem.control.controller import Controller

# Stand-ins for "no column" and "no step yet" (never written). Writable like every other array
# argument: numba compiles a kernel once per combination of argument types, read-only included.
_NO_COLUMN = np.zeros(3)
_NO_STEP = np.zeros(N_Q)


def kernel_table(spans: list[tuple[Fixture, int, int]]) -> tuple[np.ndarray, FloatArray, set[int]]:
    """``(table (k, 4), params, picked)`` of the fixtures ``(fixture, start, stop)`` with kernels.

    ``picked``: the positions in ``spans`` of the fixtures that have one.
    """
    table: list[list[int]] = []
    chunks: list[FloatArray] = []
    picked: set[int] = set()
    offset = 0
    for i, (f, start, stop) in enumerate(spans):
        kernel = f.kernel()
        if kernel is None:
            continue
        params = np.ascontiguousarray(kernel.params, dtype=np.float64).reshape(-1)
        table.append([int(kernel.kind), start, stop - start, offset])
        chunks.append(params)
        offset += params.size
        picked.add(i)
    arr = np.array(table, dtype=np.int64).reshape(-1, 4)
    return arr, np.concatenate(chunks) if chunks else np.zeros(0), picked


class CompiledProblem:
    """The compiled tick of one controller layout (see the module docstring).

    Args:
        ctrl: the controller; its layout must be built up to its fixture spans.
        m, n_var: the QP's rows and unknowns.

    """

    def __init__(self, ctrl: Controller, m: int, n_var: int) -> None:
        self.ctrl = ctrl
        spans = ctrl._spans
        table, params, picked = kernel_table(spans)
        self.python_spans = [(f, s, e) for i, (f, s, e) in enumerate(spans) if i not in picked]
        self.python_terms = [t for t in ctrl.objectives if type(t) is not CenterShaftOnRCM]
        terms = np.array(
            [
                [t.weight, t.gain, *t.p_rcm.tolist()]
                for t in ctrl.objectives
                if type(t) is CenterShaftOnRCM
            ],
            dtype=np.float64,
        ).reshape(-1, 5)
        self.ws = tick.Workspace(
            m=m,
            n_var=n_var,
            n_fix_rows=spans[-1][2] if spans else 0,
            table=table,
            params=params,
            starts=np.array([s for _, s, _ in spans], dtype=np.int64),
            hard=np.array([f.hardness is Hardness.HARD for f, _, _ in spans], dtype=np.int64),
            terms=terms,
            D=ctrl._D,
            speed=ctrl._speed_bound,
            cdm_bounds=ctrl.kinematics.cdm.derivative_bounds,
            carry_rows=ctrl._carry_rows.astype(np.int64),
            servo_lag=ctrl.settings.servo_lag,
        )
        self.direct = self.ws.direct and ctrl.settings.solver is SolverName.DAQP
        self.fused = self.direct and not self.python_spans and not self.python_terms
        self.packed0 = np.empty(SIZE)
        self.packed = np.empty(SIZE)

    def bind(self) -> None:
        """Hand the fallback fixtures their views of the controller's arrays (after its layout)."""
        A, b = self.ctrl._A, self.ctrl._b
        self.python_views = [(f, A[s:e, :N_Q], b[s:e]) for f, s, e in self.python_spans]

    # -- pieces of the general path -------------------------------------------------------------
    def _context(self, st: CoupledState, dt: float, dq: FloatArray) -> FixtureContext:
        bound = self.ws.d.copy() if self.ctrl._speed_bound is not None else None
        return FixtureContext(state=st, dt=dt, dq_prior=dq, step_bound=bound)

    def _python_rows(self, ctx: FixtureContext) -> None:
        for f, G_view, h_view in self.python_views:
            f.rows_into(ctx, G_view, h_view)

    def _python_terms(self, ctx: FixtureContext) -> None:
        H, f = self.ctrl._Hq, self.ctrl._fq
        for term in self.python_terms:
            M, v = term.terms(ctx)
            H += term.weight * (M.T @ M)
            f -= term.weight * (M.T @ v)

    # -- the tick -------------------------------------------------------------------------------
    def solve(
        self,
        state: CoupledState,
        target: FloatArray,
        dt: float,
        cdm_column: FloatArray | None,
        prior: FloatArray | None,
        carry: FloatArray | None = None,
    ) -> TickResult | None:
        """:meth:`Controller.solve` for a (3,) float64 ``target`` and a valid ``dt``, laid out.

        ``carry`` (6,): the arm's motion from its velocity this period (a servo lag), or None.

        Returns None when the tick is not solved here (a request that is not finite, an
        infeasible QP, a solver failure, a feedforward that leaves the model): the controller's
        reference tick then decides and says why.
        """
        ctrl = self.ctrl
        ws = self.ws
        packed0 = state.packed if type(state) is PackedState else pack(state, self.packed0)
        column = _NO_COLUMN if cdm_column is None else cdm_column
        lag = 0
        if carry is not None:
            ws.carry[...] = carry
            lag = tick.LAG
        if not self.fused or prior is not None or ctrl.settings.max_iterations != 1:
            return self._solve_general(state, packed0, target, dt, cdm_column, column, prior, lag)
        flags = tick.ALL | tick.FIRST | lag | (0 if cdm_column is None else tick.USE_COLUMN)
        if lag:
            flags |= tick.ACHIEVED_ON_MOTION
        t0 = time.perf_counter()
        out = tick.run(packed0, packed0, ws.work, ws.ints, target, column, _NO_STEP, flags, dt)
        total = time.perf_counter() - t0
        if (out[0] != 1 and out[0] != 2) or not math.isfinite(out[2]):
            return None
        return ctrl._result(
            ws.worst.copy(), ws.achieved.copy(), out[3], target, ws.dq.copy(), ws.x,
            total - out[7], out[7], 1, out[1], hard_min=out[4], t2=out[5], a2=out[6],
        )  # fmt: skip

    def _solve_general(
        self,
        state: CoupledState,
        packed0: FloatArray,
        target: FloatArray,
        dt: float,
        cdm_column: FloatArray | None,
        column: FloatArray,
        prior: FloatArray | None,
        lag: int = 0,
    ) -> TickResult | None:
        """Python fixtures or terms, several iterations, a feedforward or another solver.

        ``lag`` (``tick.LAG`` or 0) turns the rows into rows on the realised motion once every
        fixture has written them, before the QP.
        """
        ctrl = self.ctrl
        cfg = ctrl.settings
        ws = self.ws
        use = 0 if cdm_column is None else tick.USE_COLUMN
        q0 = state.q
        dq: FloatArray = ZERO_STEP
        build = solve = 0.0
        solver_its = 0
        regularised = False
        it = 0
        st: CoupledState = state
        packed = packed0
        mode = 0
        if prior is not None and prior.any():
            dq = np.array(prior, dtype=np.float64)
            try:
                st = ctrl.kinematics.state(q0 + dq)
            except InvalidInputError:
                return None
            packed = pack(st, self.packed)
            mode = tick.AFTER_PRIOR
        out = (0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        for it in range(1, cfg.max_iterations + 1):
            tb = time.perf_counter()
            if it > 1:
                st = ctrl.kinematics.state(q0 + dq)
                packed = pack(st, self.packed)
                mode = tick.RELINEARISED
            first = dq is ZERO_STEP
            flags = use | mode | (tick.FIRST if first else 0)
            if not first and dq.any():
                flags |= tick.PRIOR_NONZERO
            step = _NO_STEP if first else dq
            args = (packed0, packed, ws.work, ws.ints, target, column, step)
            out = tick.run(*args, flags | tick.ROWS | tick.OBJECTIVE, dt)
            if out[0] == tick.NOT_FINITE:
                return None
            if self.python_views or self.python_terms:
                ctx = self._context(st, dt, dq)
                self._python_rows(ctx)
                self._python_terms(ctx)
            ts = time.perf_counter()
            build += ts - tb
            if self.direct:
                out = tick.run(*args, flags | lag | tick.QP | tick.CHECK, dt)
                ok, its = out[0] in (1, 2), out[1]
            else:
                if lag:
                    tick.run(*args, flags | lag, dt)
                res = ctrl._backend(ctrl._H, ctrl._f, ctrl._A, ctrl._b, 0)
                ok, its = res.ok, res.iterations
                regularised = regularised or res.regularised
                if ok:
                    ws.x[...] = res.x
                    out = tick.run(*args, flags | tick.CHECK, dt)
            solve += time.perf_counter() - ts
            solver_its += its
            if not ok or not math.isfinite(out[2]):
                return None
            delta = ws.x[:N_Q]
            dq = ws.dq.copy()
            if cfg.max_iterations > 1 and math.sqrt(float(delta @ delta)) <= cfg.convergence_m:
                break
        on_motion = tick.ACHIEVED_ON_MOTION if lag else 0
        fin = tick.run(
            packed0,
            packed,
            ws.work,
            ws.ints,
            target,
            column,
            dq,
            use | tick.ACHIEVED | on_motion,
            dt,
        )
        return ctrl._result(
            ws.worst.copy(), ws.achieved.copy(), fin[3], target, dq, ws.x,
            build, solve, it, solver_its, hard_min=out[4], t2=fin[5], a2=fin[6],
            regularised=regularised,
        )  # fmt: skip
