"""The constrained least-squares tick (paper §V).

``min_dq ‖J_p dq - dx_obj‖² + Σ_terms w ‖M dq - v‖² + μ dqᵀ D dq + Σ_soft ρ_f s_f²``  subject to
every enabled fixture's
rows ``G dq (+ s_f) ≥ h`` (``s_f ≥ 0`` for soft fixtures). ``J_p`` is the position part of the
combined tip Jacobian. The small Tikhonov term ``μ D`` keeps the problem strictly convex when
``J_p`` loses rank and chooses, among equally good steps, the one that moves the cable before
the arm (``D = diag(joint_weights)``: arm joints in 1/rad², the cable in 1/m²).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import numpy.typing as npt

from tandem._validate import (
    REACH_M,
    as_vector,
    check_enum,
    frozen_new,
    lag_fraction,
    positive,
)
from tandem.control.objectives import ObjectiveTerm
from tandem.control.result import FloatArray, Status, TickResult
from tandem.control.solvers import BACKENDS, SolverName
from tandem.errors import InvalidInputError
from tandem.fixtures.base import (
    ZERO_STEP,
    Fixture,
    FixtureContext,
    Hardness,
    Revised,
    Rows,
    check_fixtures,
)
from tandem.fixtures.joint_limits import JointVelocityLimits
from tandem.kinematics.coupled import N_Q, CoupledKinematics, CoupledState
from tandem.kinematics.jit import NUMBA_AVAILABLE

if TYPE_CHECKING:
    from tandem.control.compiled.problem import CompiledProblem


@dataclass(frozen=True)
class ControllerSettings:
    """Numerical settings of the tick.

    Attributes:
        solver: QP back-end.
        regularization: μ, weight of the Tikhonov term [m² per unit of D].
        joint_weights: the diagonal of D, six arm joints [1/rad²] then the cable [1/m²]. The
            defaults make rolling the CDM (joint 6 turns it about the shaft) and pulling the cable
            cheap, and moving the shaft expensive: the paper's "minimal movements of the UR5".
        max_iterations: re-linearisation iterations per tick (the paper used ~4).
        convergence_m: stop iterating when the iteration's step is below this (norm of dq).
        violation_tolerance: a hard row may be violated by at most this after the solve.
        active_tolerance: a row with ``G dq - h`` below this counts as active.
        stuck_ratio: STUCK when the achieved tip motion is below this fraction of the request.
        second_order_margins: tighten the geometric fixtures' rows by the bound on their
            second-order remainder for the step the velocity limits allow, so that the true
            (nonlinear) constraints hold after the step, not only their linear models. Without
            an enabled velocity-limit fixture the step is unbounded and the rows stay first order.
        compiled: run the tick's numerical work in compiled kernels (numba; on by default
            where numba is installed): the kinematics, every fixture that has a kernel
            (:meth:`~tandem.fixtures.base.Fixture.kernel`; the others, such as the lesion and
            user fixtures, through their Python rows into the same arrays), the objective, the
            QP (DAQP through its C interface) and the safety check. The same step, status,
            active set and messages as the reference (``False``) to rounding; the reference
            stays the definition (:mod:`tandem.control.compiled`).
        servo_lag: the arm servo's lag ``c`` in [0, 0.5): over a period under the command ``dq``
            the arm moves ``(1 - c)·dq + c·qd·dt`` (``qd`` its velocity at the period's start,
            which the tick is given as ``arm_velocity``). With ``c > 0`` every fixture but the
            velocity limits constrains that realised motion, not the command: a row
            ``G dq ≥ h`` becomes ``G (D dq + carry) ≥ h`` (``D`` scales the arm's columns by
            ``1 - c``, ``carry = c·qd·dt``), so a reversal is planned for the motion the arm
            will still make. The velocity limits stay on the command. The objective (the tip's
            request and the secondary terms) is asked of the same realised motion, so that the
            QP cannot trade the two against each other (:meth:`_objective_on_motion`).

    """

    solver: SolverName = SolverName.DAQP
    regularization: float = 1e-7
    joint_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1e-3, 1e-2)
    max_iterations: int = 1
    convergence_m: float = 1e-9
    violation_tolerance: float = 1e-9
    active_tolerance: float = 1e-10
    stuck_ratio: float = 1e-3
    second_order_margins: bool = True
    compiled: bool = NUMBA_AVAILABLE
    servo_lag: float = 0.0

    def __post_init__(self) -> None:
        check_enum("solver", self.solver, SolverName)
        positive("regularization", self.regularization)
        w = as_vector("joint_weights", self.joint_weights, N_Q)
        if np.any(w <= 0.0):
            raise InvalidInputError(f"joint_weights must all be > 0; got {w.tolist()}")
        n = self.max_iterations
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise InvalidInputError(f"max_iterations must be an integer >= 1; got {n!r}")
        for name in ("convergence_m", "violation_tolerance", "active_tolerance"):
            value = getattr(self, name)
            # (a negative violation tolerance asks every hard row to hold with that to spare)
            lowest = -MAX_TOLERANCE if name == "violation_tolerance" else 0.0
            if not (math.isfinite(value) and lowest <= value <= MAX_TOLERANCE):
                raise InvalidInputError(  # a tolerance of 1 passed steps 1 m (1 rad) outside
                    f"{name} must be a number in [{lowest:g}, {MAX_TOLERANCE:g}] [m, rad]; "
                    f"got {value!r}"
                )
        positive("stuck_ratio", self.stuck_ratio, allow_zero=True)
        lag_fraction("servo_lag", self.servo_lag)
        if self.compiled and not NUMBA_AVAILABLE:
            raise InvalidInputError(
                "the compiled tick needs numba (pip install 'numba>=0.60'); "
                "or set compiled=False for the reference tick"
            )


class Controller:
    """Solves one tick for a set of fixtures. Holds preallocated buffers, no control state."""

    def __init__(
        self,
        kinematics: CoupledKinematics,
        fixtures: Sequence[Fixture],
        settings: ControllerSettings | None = None,
        objectives: Sequence[ObjectiveTerm] = (),
    ) -> None:
        self.settings = settings or ControllerSettings()
        # The compiled tick evaluates its states with the compiled kernel too: a twin of
        # ``kinematics`` (equal to it) whose ``state`` is compiled, used by ``control_step``.
        self.kinematics = kinematics.with_compiled(self.settings.compiled)
        self._compiled: CompiledProblem | None = None
        self._backend = BACKENDS[self.settings.solver]
        self.fixtures = fixtures  # (a sequence in, a tuple out)
        self.objectives = objectives
        self._D = np.diag(self.settings.joint_weights) * self.settings.regularization

    # A tuple each, replaced whole: the layout is rebuilt for a new one. (A list edited in place
    # was never seen: its revisions' sum stayed the same.)
    @property
    def fixtures(self) -> tuple[Fixture, ...]:
        """The fixtures, in the order of their rows; assign a new sequence to change them."""
        return self._fixtures

    @fixtures.setter
    def fixtures(self, value: Sequence[Fixture]) -> None:
        fixtures = tuple(value)
        check_fixtures(fixtures)
        self._fixtures = fixtures
        self._relayout()

    @property
    def objectives(self) -> tuple[ObjectiveTerm, ...]:
        """The secondary objective terms; assign a new sequence to change them."""
        return self._objectives

    @objectives.setter
    def objectives(self, value: Sequence[ObjectiveTerm]) -> None:
        objectives = tuple(value)
        for term in objectives:
            if not isinstance(term, ObjectiveTerm):
                raise InvalidInputError(
                    f"objectives must be ObjectiveTerm objects; got {type(term).__name__}"
                )
        self._objectives = objectives
        self._relayout()

    def _relayout(self) -> None:
        """Lay the problem out again before the next tick."""
        self._layout_revision = -1
        self._changes_seen = -1

    def fixture(self, name: str) -> Fixture:
        """The fixture called ``name``."""
        for f in self.fixtures:
            if f.name == name:
                return f
        raise InvalidInputError(
            f"no fixture named {name!r}; fixtures: {', '.join(f.name for f in self.fixtures)}"
        )

    # -- layout -------------------------------------------------------------------------------
    def _layout(self) -> None:
        changes = Revised.changes
        if changes == self._changes_seen:  # no fixture anywhere changed since the last check
            return
        # Each change raises one fixture's or term's revision.
        revision = sum(f.revision for f in self.fixtures) + sum(t.revision for t in self.objectives)
        if revision == self._layout_revision:
            self._changes_seen = changes
            return
        # Before the counters: a refused layout is refused again next time.
        check_fixtures(self.fixtures)  # (a renamed fixture may now share a name)
        on = [f for f in self.fixtures if f.enabled]
        _check_reliance(on)
        self._changes_seen = changes
        self._layout_revision = revision
        self._on = on
        soft = [f for f in on if f.hardness is Hardness.SOFT]
        self._n_var = N_Q + len(soft)
        self._slack_col = {id(f): N_Q + i for i, f in enumerate(soft)}
        self._spans: list[tuple[Fixture, int, int]] = []
        r = 0
        for f in on:
            self._spans.append((f, r, r + f.n_rows))
            r += f.n_rows
        self._n_fix_rows = r
        # The rows on the realised motion (with a servo lag): all but the velocity limits'.
        self._carry_rows = np.array(
            [
                i
                for f, a, e in self._spans
                if not isinstance(f, JointVelocityLimits)
                for i in range(a, e)
            ],
            dtype=np.intp,
        )
        m = r + len(soft)
        vel = [f for f in on if isinstance(f, JointVelocityLimits)]
        self._speed_bound = (
            np.maximum(np.abs(vel[0].lower_speed), np.abs(vel[0].upper_speed))
            if vel and self.settings.second_order_margins
            else None
        )
        self._compiled = None
        if self.settings.compiled:  # the QP's arrays live in the compiled tick's workspace
            from tandem.control.compiled.problem import CompiledProblem

            self._compiled = CompiledProblem(self, m, self._n_var)
            ws = self._compiled.ws
            self._A, self._b, self._H, self._f = ws.A, ws.b, ws.H, ws.f
        else:
            self._A = np.zeros((m, self._n_var))
            self._b = np.zeros(m)
            self._H = np.zeros((self._n_var, self._n_var))
            self._f = np.zeros(self._n_var)
        for i, f in enumerate(soft):  # slack rows s_f >= 0 and the slack columns
            col = N_Q + i
            self._A[r + i, col] = 1.0
            start, stop = next((s, e) for g, s, e in self._spans if g is f)
            self._A[start:stop, col] = 1.0
        for i, f in enumerate(soft):
            self._H[N_Q + i, N_Q + i] = f.slack_weight
        self._soft = soft
        self._bound_dt = float("nan")
        self._bound0: FloatArray | None = None
        self._names = tuple(f.name for f in on)
        self._hard = [f.hardness is Hardness.HARD for f in on]
        self._starts = np.array([s for _, s, _ in self._spans], dtype=np.intp)
        self._hard_idx = np.flatnonzero(self._hard)
        self._all_hard = all(self._hard)
        self._views = [(f, self._A[s:e, :N_Q], self._b[s:e]) for f, s, e in self._spans]
        self._A_fix, self._b_fix = self._A[:r, :N_Q], self._b[:r]
        self._Hq, self._fq = self._H[:N_Q, :N_Q], self._f[:N_Q]
        if self._compiled is not None:
            self._compiled.bind()

    def context(self, state: CoupledState, dt: float) -> FixtureContext:
        """The context the first iteration of a tick at ``state`` linearises its fixtures in."""
        self._layout()
        return FixtureContext(
            state=state, dt=dt, dq_prior=ZERO_STEP, step_bound=self._step_bound(dt, ZERO_STEP)
        )

    def unholdable(self, state: CoupledState, dt: float) -> list[tuple[Fixture, float]]:
        """The enabled hard fixtures whose rows at ``state`` forbid holding still, by their bound.

        Those whose rows allow holding still without the second-order bounds for the step the
        velocity limits allow in ``dt``, but not with them (``max h > 0``): each with that
        ``max h`` [its row unit]. Unless some other step satisfies the rows
        (:func:`~tandem.control.setup.check_holdable` asks the QP), a start there is infeasible
        on every tick.
        """
        self._layout()
        ctx = self.context(state, dt)
        if ctx.step_bound is None:
            return []
        plain = FixtureContext(state=state, dt=dt, dq_prior=ZERO_STEP)
        out = []
        for f in self._on:
            if f.hardness is not Hardness.HARD or isinstance(f, JointVelocityLimits):
                continue
            worst = float(np.max(f.rows_at(ctx).h, initial=-math.inf))
            if worst > _HOLD_TOLERANCE and np.max(f.rows_at(plain).h, initial=-math.inf) <= 0.0:
                out.append((f, worst))
        return out

    def _step_bound(self, dt: float, dq_prior: FloatArray) -> FloatArray | None:
        """(7,) bound on ``|dq|`` this iteration from the velocity limits (None: unbounded)."""
        if self._speed_bound is None:
            return None
        if dq_prior is ZERO_STEP:
            if dt != self._bound_dt:
                self._bound_dt = dt
                self._bound0 = self._speed_bound * dt
            return self._bound0
        return np.asarray(np.abs(self._speed_bound * dt) + np.abs(dq_prior), dtype=np.float64)

    def _fill(self, ctx: FixtureContext) -> None:
        for f, G_view, h_view in self._views:
            f.rows_into(ctx, G_view, h_view)

    # -- solve --------------------------------------------------------------------------------
    def solve(
        self,
        state: CoupledState,
        dx_obj: npt.ArrayLike,
        *,
        dt: float,
        cdm_column: FloatArray | None = None,
        prior: FloatArray | None = None,
        arm_velocity: FloatArray | None = None,
    ) -> TickResult:
        """One tick at ``state`` towards the tip displacement ``dx_obj`` (3,) [m] in period ``dt``.

        Args:
            state: kinematics at the measured configuration.
            dx_obj: (3,) requested tip displacement [m].
            dt: the period [s].
            cdm_column: (3,) the cable's tip Jacobian column to use in the *objective* instead of
                the model's (an online estimate; zeros while the cable crosses its backlash). The
                fixtures always use the model.
            prior: (7,) part of the step decided before the solve (a feedforward, e.g. the cable
                crossing its play); the fixtures are linearised after it and the returned step
                includes it.
            arm_velocity: (6,) the arm's measured joint velocities [rad/s], what it carries into
                this period with ``settings.servo_lag`` (None: at rest).

        """
        compiled = self._compiled
        try:
            if type(dt) is not float:  # an int is a period too; text, None, an array are not
                dt = _period(dt)
            if not isinstance(state, CoupledState):
                raise InvalidInputError(
                    f"state must be a CoupledState (kinematics.state(q)); got "
                    f"{type(state).__name__}"
                )
            carry = self._carry(arm_velocity, dt)
            if cdm_column is not None:
                cdm_column = _vector("cdm_column", cdm_column, 3)
            if prior is not None:
                prior = _vector("prior", prior, N_Q)
            if type(dx_obj) is np.ndarray and dx_obj.shape == (3,) and dx_obj.dtype == np.float64:
                _within_reach(math.hypot(*dx_obj.tolist()))  # (hypot: no overflow at 1e300)
        except InvalidInputError as exc:
            return TickResult.hold(Status.INVALID_INPUT, str(exc))
        tried = (
            compiled is not None
            and type(dx_obj) is np.ndarray
            and dx_obj.shape == (3,)
            and dx_obj.dtype == np.float64
            and 0.0 < dt <= MAX_DT_S
            and Revised.changes == self._changes_seen
        )
        if tried:
            assert compiled is not None
            # The compiled tick answers every tick whose QP it solves (its kernel checks that
            # the request is finite); a tick it cannot solve (a bad request, infeasible, a
            # solver failure, a feedforward off the model) is decided, and diagnosed, by the
            # reference below, so the two never disagree on why a tick holds.
            result = compiled.solve(state, cast(FloatArray, dx_obj), dt, cdm_column, prior, carry)
            if result is not None:
                return result
        try:
            target = _as_step_target(dx_obj)
            if not dt > 0.0 or not math.isfinite(dt):
                positive("dt", dt)
            if dt > MAX_DT_S:
                raise InvalidInputError(
                    f"dt must be a control period of at most {MAX_DT_S:g} s; got {dt!r} s "
                    "(milliseconds given as seconds?)"
                )
        except InvalidInputError as exc:
            return TickResult.hold(Status.INVALID_INPUT, str(exc))
        self._layout()
        if self._compiled is not None and not (tried and self._compiled is compiled):
            result = self._compiled.solve(state, target, dt, cdm_column, prior, carry)
            if result is not None:
                return result
        return self._solve_reference(state, target, dt, cdm_column, prior, carry)

    def _carry(self, arm_velocity: FloatArray | None, dt: float) -> FloatArray | None:
        """(6,) ``c·qd·dt``: the arm's motion this period from its velocity (None: no lag)."""
        c = self.settings.servo_lag
        if c == 0.0:
            return None
        if arm_velocity is None:
            return np.zeros(6)
        return np.asarray(c * dt * as_vector("arm_velocity", arm_velocity, 6), dtype=np.float64)

    def _apply_carry(self, carry: FloatArray | None) -> None:
        """Turn the fixture rows on the command into rows on the realised motion (servo lag)."""
        if carry is None:
            return
        rows = self._carry_rows
        G = self._A_fix[rows, :6]
        self._b_fix[rows] -= G @ carry
        self._A_fix[rows, :6] = G * (1.0 - self.settings.servo_lag)

    def _objective_on_motion(self, carry: FloatArray | None) -> None:
        """Turn the objective on the command into one on the realised motion (servo lag).

        The objective ``Σ ‖A dq - b‖²`` (``H = Q + D``, ``f = -Σ Aᵀb``) becomes
        ``Σ ‖A m - b‖²`` on the motion ``m = S dq + (carry, 0)`` that the rows constrain (``S``
        scales the arm's entries by ``1 - c``): ``Q → S Q S`` and ``f → S (f + Q (carry, 0))``;
        the Tikhonov term ``D`` stays on the command. Without it the QP could move the arm and the
        cable against each other along a direction the objective cannot see (the null space of
        ``J``) but the rows can (that of ``J S``): a step the model calls still, which the lagging
        arm turns into a lurch of the tip.
        """
        if carry is None:
            return
        H, f = self._Hq, self._fq
        Q = H - self._D
        f += Q[:, :6] @ carry
        s = 1.0 - self.settings.servo_lag
        f[:6] *= s
        Q[:6, :] *= s
        Q[:, :6] *= s
        np.add(Q, self._D, out=H)

    def _solve_reference(
        self,
        state: CoupledState,
        target: FloatArray,
        dt: float,
        cdm_column: FloatArray | None,
        prior: FloatArray | None,
        carry: FloatArray | None = None,
    ) -> TickResult:
        """The reference tick (numpy), after the input checks and the layout."""
        cfg = self.settings
        q0 = state.q
        p0 = state.p_tip
        dq = ZERO_STEP
        build = solve = 0.0
        solver_its = 0
        regularised = False
        it = 0
        x_last = dq
        st = state
        J = self._objective_jacobian(st, cdm_column)
        r = target
        if prior is not None and prior.any():
            dq = np.array(prior, dtype=np.float64)
            try:
                st = self.kinematics.state(q0 + dq)
            except InvalidInputError as exc:
                return TickResult.hold(Status.INVALID_INPUT, f"feedforward step: {exc}")
            J = self._objective_jacobian(st, cdm_column)
            r = target - self._objective_jacobian(state, cdm_column) @ dq
        for it in range(1, cfg.max_iterations + 1):
            tb = time.perf_counter()
            if it > 1:
                st = self.kinematics.state(q0 + dq)
                J = self._objective_jacobian(st, cdm_column)
                r = target - (st.p_tip - p0)
            ctx = frozen_new(
                FixtureContext,
                {"state": st, "dt": dt, "dq_prior": dq, "step_bound": self._step_bound(dt, dq)},
            )
            self._fill(ctx)
            self._apply_carry(carry)
            H, f = self._Hq, self._fq  # views into the QP's buffers
            np.matmul(J.T, J, out=H)
            H += self._D
            np.matmul(r, J, out=f)
            np.negative(f, out=f)
            for term in self.objectives:
                M, v = term.terms(ctx)
                H += term.weight * (M.T @ M)
                f -= term.weight * (M.T @ v)
            self._objective_on_motion(carry)
            ts = time.perf_counter()
            build += ts - tb
            out = self._backend(self._H, self._f, self._A, self._b, 0)
            solve += time.perf_counter() - ts
            solver_its += out.iterations
            regularised = regularised or out.regularised
            if not out.ok:
                conflict = self._conflicting_fixtures() if out.infeasible else ()
                if conflict:
                    return TickResult.hold(
                        Status.INFEASIBLE,
                        f"no step satisfies the hard fixtures together: {', '.join(conflict)}",
                        conflicting=conflict,
                        build_time_s=build,
                        solve_time_s=solve,
                        iterations=it,
                    )
                why = (
                    "the QP solver found no step, although a step satisfies every hard fixture "
                    f"({out.message}: a numerical failure of the solver)"
                    if out.infeasible
                    else out.message
                )
                return TickResult.hold(
                    Status.SOLVER_FAILURE, why, build_time_s=build, solve_time_s=solve
                )
            delta = out.x[:N_Q]
            if not math.isfinite(float(out.x @ out.x)):
                return TickResult.hold(Status.SOLVER_FAILURE, "solver returned a non-finite step")
            dq = dq + delta
            x_last = out.x
            if cfg.max_iterations > 1 and math.sqrt(float(delta @ delta)) <= cfg.convergence_m:
                break
        # Safety check, independent of the solver's own tolerance: the last increment against the
        # rows it was solved for (linearised at the last iterate, with the earlier increments
        # already folded into the velocity and position rows).
        slack_all = self._A_fix @ x_last[:N_Q] - self._b_fix
        J0 = self._objective_jacobian(state, cdm_column)
        return self._finish(
            J0, target, self._motion(dq, carry), dq, x_last, slack_all, build, solve, it,
            solver_its, regularised,
        )  # fmt: skip

    def _motion(self, dq: FloatArray, carry: FloatArray | None) -> FloatArray:
        """(7,) the motion the command ``dq`` makes this period (itself without a servo lag)."""
        if carry is None:
            return dq
        m = np.array(dq, dtype=np.float64)
        m[:6] = (1.0 - self.settings.servo_lag) * dq[:6] + carry
        return m

    @staticmethod
    def _objective_jacobian(st: CoupledState, cdm_column: FloatArray | None) -> FloatArray:
        """(3, 7) the objective's tip Jacobian: the model's, with the cable column replaced."""
        if cdm_column is None:
            return st.tip_position_jacobian
        J = np.array(st.tip_position_jacobian)
        J[:, N_Q - 1] = cdm_column
        return J

    def _finish(
        self,
        J0: FloatArray,
        target: FloatArray,
        motion: FloatArray,
        dq: FloatArray,
        x_last: FloatArray,
        slack_all: FloatArray,
        build: float,
        solve: float,
        iterations: int,
        solver_its: int,
        regularised: bool,
    ) -> TickResult:
        if self._n_var > N_Q:  # soft fixtures: their rows hold with the slack added
            slack_all = slack_all + self._A[: self._n_fix_rows, N_Q:] @ x_last[N_Q:]
        worst = np.minimum.reduceat(slack_all, self._starts) if self._starts.size else slack_all
        achieved = J0 @ motion
        err = achieved - target
        obj_res = math.sqrt(float(err @ err))
        return self._result(
            worst, achieved, obj_res, target, dq, x_last, build, solve, iterations, solver_its,
            regularised=regularised,
        )  # fmt: skip

    def _result(
        self,
        worst: FloatArray,
        achieved: FloatArray | None,
        obj_res: float,
        target: FloatArray,
        dq: FloatArray,
        x_last: FloatArray,
        build: float,
        solve: float,
        iterations: int,
        solver_its: int,
        *,
        hard_min: float | None = None,
        t2: float | None = None,
        a2: float | None = None,
        regularised: bool = False,
    ) -> TickResult:
        """The tick's result from the step's per-fixture worst rows and tip motion (both paths).

        ``hard_min`` (the worst hard fixture's ``worst``, +inf without any), ``t2 = target ·
        target`` and ``a2 = achieved · achieved`` may be passed already computed.
        """
        cfg = self.settings
        slacks = {f.name: float(x_last[self._slack_col[id(f)]]) for f in self._soft}
        common: dict[str, Any] = {
            "fixture_names": self._names,
            "fixture_worst": worst,
            "slacks": slacks,
            "active_tolerance": cfg.active_tolerance,
            "objective_residual_m": obj_res,
            "build_time_s": build,
            "solve_time_s": solve,
            "iterations": iterations,
            "solver_iterations": solver_its,
            "regularised": regularised,
            "achieved_m": achieved,
        }
        if hard_min is None:
            hard_worst = worst if self._all_hard else worst[self._hard_idx]
            hard_min = float(hard_worst.min()) if hard_worst.size else math.inf
        if not hard_min >= -cfg.violation_tolerance:  # NaN (an undefined row) is unsafe too
            unsafe = [
                f"{n} by {-w:.3g}" if math.isfinite(w) else f"{n} (a row of it is not finite: NaN)"
                for n, w, hard in zip(self._names, worst.tolist(), self._hard, strict=True)
                if hard and not w >= -cfg.violation_tolerance
            ]
            return TickResult.hold(
                Status.UNSAFE_STEP,
                "solver step violates hard fixtures beyond tolerance "
                f"{cfg.violation_tolerance:g}: {'; '.join(unsafe)}",
                **common,
            )
        if t2 is None:
            t2 = float(target @ target)
        if a2 is None:
            if achieved is None:
                raise ValueError("a2 or achieved is needed")
            a2 = float(achieved @ achieved)
        if slacks and max(slacks.values()) > cfg.active_tolerance:
            status = Status.SOFTENED
        elif t2 > 0.0 and a2 < cfg.stuck_ratio**2 * t2:
            status = Status.STUCK
        else:
            status = Status.SOLVED
        common.update(dq=dq, status=status, message="", conflicting=())
        return frozen_new(TickResult, common)

    # -- diagnosis ----------------------------------------------------------------------------
    def _conflicting_fixtures(self) -> tuple[str, ...]:
        """Names of an irreducible set of hard fixtures whose rows cannot hold together.

        The rows are those of the QP just solved (on the realised motion where a servo lag
        carries the last command). Deletion filter: drop each fixture in turn and keep
        it dropped when the rest stay infeasible; what remains is a minimal conflicting set.
        Empty when all of them hold together (the solver failed, not the fixtures).
        """
        rows = {
            f.name: Rows(G.copy(), h.copy())
            for f, G, h in self._views
            if f.hardness is Hardness.HARD
        }
        if not rows or self._feasible(list(rows.values())):
            return ()
        keep = list(rows)
        for name in list(keep):
            trial = [n for n in keep if n != name]
            if trial and not self._feasible([rows[n] for n in trial]):
                keep = trial
        return tuple(keep)

    def _feasible(self, rows: list[Rows]) -> bool:
        G = np.vstack([r.G for r in rows])
        h = np.concatenate([r.h for r in rows])
        return self._backend(np.eye(N_Q), np.zeros(N_Q), G, h, 0).ok


#: The largest numerical tolerance a controller accepts [m, rad] (the defaults: 1e-9 to 1e-10).
MAX_TOLERANCE = 1e-3
#: The longest control period a tick accepts [s] (the configuration's rates are at least 10 Hz).
MAX_DT_S = 1.0


def _vector(name: str, value: Any, size: int) -> FloatArray:
    """``value`` as a finite float64 vector of ``size`` (the array itself when it is one).

    The compiled tick reads ``size`` values from its memory: a shorter or strided array must not
    get there.
    """
    if (
        type(value) is np.ndarray
        and value.shape == (size,)
        and value.dtype == np.float64
        and value.flags.c_contiguous
        and all(map(math.isfinite, value.tolist()))
    ):
        return value
    return np.ascontiguousarray(as_vector(name, value, size))


def _as_step_target(dx_obj: npt.ArrayLike) -> FloatArray:
    if (
        isinstance(dx_obj, np.ndarray)
        and dx_obj.shape == (3,)
        and dx_obj.dtype == np.float64
        and math.isfinite(float(dx_obj.sum()))
    ):
        return dx_obj
    target = as_vector("dx_obj", dx_obj, 3)
    _within_reach(math.hypot(*target.tolist()))  # (a list or another dtype: not checked before)
    return target


def _period(dt: object) -> float:
    """``dt`` as a float [s]: a number (an int too); text, a flag or an array are refused."""
    if isinstance(dt, bool) or not isinstance(dt, int | float | np.floating | np.integer):
        raise InvalidInputError(f"dt must be a number of seconds; got {dt!r}")
    return float(dt)


def _within_reach(norm_m: float) -> None:
    """Refuse a requested tip displacement longer than any arm's reach (NaN, inf: elsewhere)."""
    if math.isfinite(norm_m) and norm_m > REACH_M:
        raise InvalidInputError(
            f"dx_obj asks the tip to move {norm_m:.4g} m in one tick, more than any arm reaches "
            f"({REACH_M:g} m): millimetres given as metres?"
        )


#: How far a row may ask the point back at rest before holding still counts as broken [m, rad].
_HOLD_TOLERANCE = 1e-9


def _check_reliance(on: Sequence[Fixture]) -> None:
    """Each enabled hard fixture's :meth:`~Fixture.relies_on` is enabled and hard beside it."""
    hard = {id(f) for f in on if f.hardness is Hardness.HARD}
    for f in on:
        if id(f) not in hard:
            continue
        for needed in f.relies_on():
            if id(needed) not in hard:
                raise InvalidInputError(
                    f"fixture {f.name!r} needs {needed.name!r} enabled and hard in the same "
                    f"controller (its bound assumes {needed.name!r}'s rows); add it, or switch "
                    f"{f.name!r} off"
                )
