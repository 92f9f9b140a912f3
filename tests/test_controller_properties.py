"""Property-based and optimality tests of the tick (hypothesis; KKT; agreement between solvers)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import nnls

from tandem.control import Controller, ControllerSettings, SolverName, Status, paper_fixtures
from tandem.fixtures import FixtureContext, Hardness, RemoteCenterOfMotion
from tandem.kinematics.coupled import N_Q

floats = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)


def _state_and_controller(kin, scene, joint_noise, cable, solver=SolverName.DAQP):
    q = np.array(scene.q_home, dtype=float)
    q[:6] += np.asarray(joint_noise) * 0.01
    q[6] = cable
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    return kin.state(q), Controller(kin, fixtures, ControllerSettings(solver=solver))


def _inside(ctrl, state, dt):
    """Whether the zero step satisfies every row the controller solves.

    Second-order margins included: the robot inside every fixture by more than one tick's
    curvature.
    """
    ctx = ctrl.context(state, dt)
    return all(np.all(f.rows(ctx).h <= 0.0) for f in ctrl.fixtures)


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    joint_noise=st.lists(floats, min_size=6, max_size=6),
    cable=st.floats(min_value=0.0, max_value=0.005),
    command=st.lists(st.floats(min_value=-2e-4, max_value=2e-4), min_size=3, max_size=3),
    dt=st.sampled_from([0.002, 0.008, 0.02]),
)
def test_every_returned_step_satisfies_every_hard_row(kin, scene, joint_noise, cable, command, dt):
    """Inside every fixture, the tick returns a step that may be commanded and keeps every row.

    (Zero is feasible there, so any other status would be a failure of the tick.)
    """
    state, ctrl = _state_and_controller(kin, scene, joint_noise, cable)
    assume(_inside(ctrl, state, dt))
    r = ctrl.solve(state, np.array(command), dt=dt)
    assert r.status.moves, r.message
    ctx = FixtureContext(state=state, dt=dt, dq_prior=np.zeros(N_Q))
    for f in ctrl.fixtures:
        G, h = f.rows(ctx)
        assert np.min(G @ r.dq - h) >= -ctrl.settings.violation_tolerance, f.name


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    joint_noise=st.lists(floats, min_size=6, max_size=6),
    cable=st.floats(min_value=0.0, max_value=0.005),
)
def test_holding_still_is_feasible_inside_every_fixture(kin, scene, joint_noise, cable):
    """Where zero satisfies every row, a zero command gives a zero step that may be commanded.

    (The RCM's rows are an inscribed polygon, so "inside" is judged on the rows, not the circle.)
    """
    state, ctrl = _state_and_controller(kin, scene, joint_noise, cable)
    assume(_inside(ctrl, state, 0.008))
    r = ctrl.solve(state, np.zeros(3), dt=0.008)
    assert r.status.moves, r.message
    assert np.linalg.norm(r.dq) < 1e-9


@pytest.mark.parametrize("seed", range(5))
def test_outside_a_fixture_the_tick_still_says_why_it_holds(kin, scene, seed):
    """Far outside the RCM no step can restore it within one tick: INFEASIBLE, zero step, named."""
    rng = np.random.default_rng(seed)
    q = np.array(scene.q_home, dtype=float)
    q[6] = rng.uniform(0.0, 0.005)
    state = kin.state(q)
    offset = state.T_base_cdmbase[:3, 0] * 0.05  # p_RCM 50 mm off the shaft
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm + offset, entry_axis=scene.entry_axis)
    r = Controller(kin, fixtures).solve(state, rng.normal(scale=2e-6, size=3), dt=0.008)
    assert r.status is Status.INFEASIBLE
    assert np.all(r.dq == 0.0)
    assert "rcm" in r.conflicting and "rcm" in r.message


def _kkt_residual(H, f, A, b, x):
    """Smallest stationarity residual over multipliers λ ≥ 0 on the active rows."""
    slack = A @ x - b
    active = slack < 1e-9
    grad = H @ x + f
    if not np.any(active):
        return float(np.linalg.norm(grad)), float(slack.min())
    lam, res = nnls(A[active].T, grad)
    return float(res), float(slack.min())


@pytest.mark.parametrize("seed", range(30))
def test_solution_satisfies_kkt_and_matches_quadprog(kin, scene, seed):
    """The DAQP step is a KKT point of the assembled QP and equals quadprog's step."""
    rng = np.random.default_rng(seed)
    noise = rng.uniform(-0.1, 0.1, 6)  # stays inside the RCM cylinder
    cable = rng.uniform(0.0, 0.005)
    command = rng.normal(scale=2e-5, size=3)
    state, ctrl = _state_and_controller(kin, scene, noise, cable)
    r = ctrl.solve(state, command, dt=0.008)
    assert r.status.moves
    H, f, A, b = ctrl._H, ctrl._f, ctrl._A, ctrl._b
    res, min_slack = _kkt_residual(H, f, A, b, r.dq)
    scale = np.linalg.norm(f) + 1e-30
    assert res / scale < 1e-6
    assert min_slack >= -1e-12
    state_q, ctrl_q = _state_and_controller(kin, scene, noise, cable, SolverName.QUADPROG)
    rq = ctrl_q.solve(state_q, command, dt=0.008)
    assert rq.status.moves
    J = state.tip_position_jacobian
    # Same tip motion (the objective) to solver precision; same step up to the tiny regulariser.
    assert np.linalg.norm(J @ (r.dq - rq.dq)) < 1e-12 + 1e-6 * np.linalg.norm(command)
    assert np.linalg.norm(r.dq - rq.dq) < 1e-6


def test_soft_rcm_is_reported_as_softened_only_when_used(kin, scene):
    """A soft RCM that is not needed reports no slack; the step stays solved."""
    state, ctrl = _state_and_controller(kin, scene, np.zeros(6), 0.002)
    rcm = ctrl.fixture("rcm")
    assert isinstance(rcm, RemoteCenterOfMotion)
    rcm.hardness = Hardness.SOFT
    try:
        r = ctrl.solve(state, np.array([1e-6, 0.0, 0.0]), dt=0.008)
        assert r.status is Status.SOLVED
        assert r.slacks["rcm"] == pytest.approx(0.0, abs=1e-12)
    finally:
        rcm.hardness = Hardness.HARD


def test_a_solver_that_misreports_infeasibility_is_named_not_the_fixtures(kin, scene):
    """A back-end that says "infeasible" where the rows hold together: the hold says so.

    It names no fixture (it once named every fixture, as if all of them conflicted).
    """
    from tandem.control.solvers import QPOutcome

    state, reference = _state_and_controller(kin, scene, [0.0] * 6, 0.002)
    ctrl = Controller(kin, reference.fixtures, ControllerSettings(compiled=False))
    real = ctrl._backend

    def misreporting(H, f, A, b, n_eq):
        if H.shape[0] == N_Q and np.array_equal(H, np.eye(N_Q)):  # the feasibility check: real
            return real(H, f, A, b, n_eq)
        return QPOutcome(np.full(H.shape[0], np.nan), False, True, 1, "daqp: primal infeasible")

    ctrl._backend = misreporting
    r = ctrl.solve(state, np.array([1e-5, 0.0, 0.0]), dt=0.008)
    assert r.status is Status.SOLVER_FAILURE and np.all(r.dq == 0.0)
    assert r.conflicting == ()
    assert "although a step satisfies every hard fixture" in r.message
    assert "a numerical failure of the solver" in r.message


def test_the_infeasible_retry_regularises_the_joints_only(monkeypatch):
    """A soft fixture's slack weight (1e6) must not size the retry's damping of the joint step."""
    from tandem.control import solvers

    H = np.diag([2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.5, 1e6])
    seen = []
    real = solvers.daqp_once

    def first_says_infeasible(H_, f, A, b, n_eq):
        seen.append(H_.copy())
        if len(seen) == 1:
            return np.full(H_.shape[0], np.nan), -1, 3
        return real(H_, f, A, b, n_eq)

    monkeypatch.setattr(solvers, "daqp_once", first_says_infeasible)
    out = solvers.solve_daqp(H, np.zeros(8), np.eye(8)[:1], np.array([-1.0]), 0)
    assert out.ok and "regularised by 2e-06" in out.message
    assert out.regularised
    assert not solvers.solve_daqp(H, np.zeros(8), np.eye(8)[:1], np.array([-1.0]), 0).regularised
    added = np.diag(seen[1] - H)
    assert np.allclose(added[:7], 2e-6) and added[7] == 0.0
