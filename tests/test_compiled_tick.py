"""The compiled tick against the reference: same rows, steps, statuses, messages and verdicts.

The reference (``ControllerSettings(compiled=False)``, numpy) is the definition; the compiled
tick (numba kernels, DAQP through its C interface) must agree with it on thousands of random
states near and away from the fixtures' boundaries, under several fixture settings, with the
second-order margins on and off, with an online CDM column and a feedforward, with soft and
infeasible problems, and with a fixture that has no kernel mixed in.

Tolerances. The QP data (``A``, ``b``, ``H``, ``f``) agree to 1e-12 relative, and so do what the
QP determines well: each fixture's worst row ``G dq - h`` and the tip's miss ``‖J dq - dx‖``,
to 1e-12 absolute [m, rad]. The step itself agrees to 1e-12 absolute plus 2e-7 of its own size:
the regularised QP is ill-conditioned in its four redundant directions (``μ D`` down to 1e-10,
where only the tie-breaking regulariser decides), so the reference itself moves its step by
several 1e-8 of its size when its data are perturbed by one rounding error
(:func:`test_the_step_tolerance_is_the_reference_own_sensitivity`); a tighter tolerance would test
which way each side rounded (numpy's BLAS uses fused multiply-adds, the kernels do not).
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from tandem.control import (
    CenterShaftOnRCM,
    Controller,
    ControllerSettings,
    FixtureSettings,
    SolverName,
    Status,
    paper_fixtures,
)
from tandem.control.compiled import qp
from tandem.control.solvers import daqp_once, solve_daqp
from tandem.errors import InvalidInputError
from tandem.fixtures import (
    FixtureContext,
    HalfSpace,
    Hardness,
    InsertionCone,
    RawRows,
    RemoteCenterOfMotion,
    Rows,
    TrackedPoint,
    VirtualWall,
)
from tandem.kinematics import CDMForm, CDMModel, CDMParameters, CoupledKinematics, default_cdm
from tandem.kinematics import jit as jit_module
from tandem.kinematics.compiled import PackedState
from tandem.runtime.supervisor import Supervisor, SupervisorSettings

pytest.importorskip("numba", reason="the compiled tick needs numba")

DT = 0.008
#: Tolerance of the step [rad, m], absolute and relative to the step's size (module docstring).
STEP_ATOL = 1e-12
STEP_RTOL = 2e-7
#: Relative tolerance of the QP data.
DATA_RTOL = 1e-12
#: Soft fixtures put a 1e6 slack weight into a Hessian whose regularised directions are 1e-10:
#: a condition number of 1e16, on which DAQP's step is decided by rounding. The reference itself
#: then stops, within DAQP's tolerances, up to ~1% of the objective away from the optimum, and
#: differently after a one-rounding change of its data; such ticks are compared on what does not
#: depend on rounding (``exact=False`` in :func:`_assert_same`): status, active set, messages,
#: slacks' signs, and the compiled step keeping the reference's rows.


def paper_form_cdm() -> CDMModel:
    """A CDM in the paper's sine form (the compiled kinematics has a branch for it)."""
    return CDMModel(
        CDMParameters(
            x_coeffs=np.array([0.0, 0.004, 0.009, 0.013, 0.016, 0.019]),
            z_coeffs=np.zeros(0),
            sine=np.array([[0.035, 20.0, np.pi / 2], [0.001, 80.0, 0.3], [-0.0005, 150.0, 0.1]]),
            cable_norm_m=0.005,
            cable_min_m=0.0,
            cable_max_m=0.005,
            length_m=0.035,
            outer_diameter_m=0.006,
            form=CDMForm.PAPER,
        )
    )


class ShiftedWall(HalfSpace):
    """A user fixture: a half-space whose rows are its own Python (so it has no kernel)."""

    def rows(self, ctx: FixtureContext) -> Rows:
        G, h = super().rows(ctx)
        return Rows(G, h - 1e-4)


# -- helpers ------------------------------------------------------------------------------------
def _pair(kin, make_fixtures, settings=None, objectives=()):
    """A reference and a compiled controller over equal (separately built) fixtures."""
    base = settings or ControllerSettings()
    ref = Controller(
        kin, make_fixtures(), dataclasses.replace(base, compiled=False), list(objectives)
    )
    comp = Controller(
        kin, make_fixtures(), dataclasses.replace(base, compiled=True), list(objectives)
    )
    assert comp._compiled is None  # laid out on the first tick
    return ref, comp


def _random_q(rng, scene, spread):
    q = np.array(scene.q_home, dtype=float)
    q[:6] += rng.normal(scale=spread, size=6)
    q[6] = rng.uniform(0.0, 0.005)
    return q


def _command(rng, scale):
    d = rng.normal(size=3)
    return d / np.linalg.norm(d) * 0.0005 * DT * scale


def _assert_same(ref, comp, r_ref, r_comp, data_rtol=DATA_RTOL, *, exact=True):
    """The two ticks agree: data, step, status, active set, messages (module docstring)."""
    assert r_comp.status is r_ref.status, (r_ref.message, r_comp.message)
    assert r_comp.message == r_ref.message
    assert r_comp.conflicting == r_ref.conflicting
    assert r_comp.fixture_names == r_ref.fixture_names
    if exact:  # a soft QP is 1e16-conditioned: its step (and so its active rows) is checked
        assert r_comp.active == r_ref.active  # below by feasibility on the reference's rows
    assert r_comp.slacks.keys() == r_ref.slacks.keys()
    size = float(np.max(np.abs(r_ref.dq)))
    if exact:
        np.testing.assert_allclose(r_comp.dq, r_ref.dq, rtol=0, atol=STEP_ATOL + STEP_RTOL * size)
    if not r_ref.status.moves:
        return
    for name in ("_A", "_b", "_H", "_f"):
        a, b = getattr(ref, name), getattr(comp, name)
        scale = max(1.0, float(np.max(np.abs(a))))
        np.testing.assert_allclose(b, a, rtol=data_rtol, atol=data_rtol * scale, err_msg=name)
    # A row's value G dq - h (and a soft fixture's slack in it) inherits the step's tolerance;
    # the active rows, near zero, agree to 1e-12.
    slack = max((abs(v) for v in r_ref.slacks.values()), default=0.0)
    if not exact:  # a 1e16-conditioned QP: the step keeps the reference's rows
        x = np.concatenate([r_comp.dq, [r_comp.slacks[f.name] for f in ref._soft]])
        assert np.min(ref._A @ x - ref._b) >= -ref.settings.violation_tolerance
        for k, v in r_ref.slacks.items():
            assert (r_comp.slacks[k] > ref.settings.active_tolerance) == (
                v > ref.settings.active_tolerance
            )
        return
    worst_atol = STEP_ATOL + STEP_RTOL * max(size, slack)
    active = r_ref.fixture_worst < r_ref.active_tolerance
    np.testing.assert_allclose(
        r_comp.fixture_worst[active],
        r_ref.fixture_worst[active],
        rtol=0,
        atol=1e-12 + STEP_RTOL * slack,
    )
    np.testing.assert_allclose(r_comp.fixture_worst, r_ref.fixture_worst, rtol=0, atol=worst_atol)
    for k, v in r_ref.slacks.items():
        assert r_comp.slacks[k] == pytest.approx(v, abs=STEP_ATOL + STEP_RTOL * slack)
    assert r_comp.objective_residual_m == pytest.approx(r_ref.objective_residual_m, abs=1e-12)


def _run_states(
    kin, scene, ref, comp, n, *, seed, spread, scale, column=False, prior=False, velocity=False
):
    """``n`` random ticks on both controllers; returns how many of each status were seen.

    With several re-linearisations the last QP is built at ``q + dq`` of the earlier iterations,
    whose steps differ within the step tolerance: its data are compared to 1e-9 then.
    """
    data_rtol = DATA_RTOL if ref.settings.max_iterations == 1 else 1e-9
    rng = np.random.default_rng(seed)
    seen: dict[Status, int] = {}
    for _ in range(n):
        q = _random_q(rng, scene, spread)
        target = _command(rng, scale)
        kwargs = {}
        if column:
            kwargs["cdm_column"] = ref.kinematics.state(q).cdm_column[:3] * rng.uniform(0.5, 1.5)
        if prior:
            p = np.zeros(7)
            p[6] = rng.uniform(-2e-6, 2e-6)
            kwargs["prior"] = p
        if velocity:  # the arm's measured velocity (a servo lag's carry)
            kwargs["arm_velocity"] = rng.normal(scale=rng.choice([1e-3, 3e-2]), size=6)
        r_ref = ref.solve(ref.kinematics.state(q), target, dt=DT, **kwargs)
        r_comp = comp.solve(comp.kinematics.state(q), target, dt=DT, **kwargs)
        _assert_same(ref, comp, r_ref, r_comp, data_rtol, exact=not ref._soft)
        seen[r_ref.status] = seen.get(r_ref.status, 0) + 1
    return seen


def _paper(kin, scene, **settings):
    cfg = FixtureSettings(**settings)
    return lambda: paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis, settings=cfg)


# -- kinematics ---------------------------------------------------------------------------------
@pytest.mark.parametrize("cdm", [default_cdm, paper_form_cdm], ids=["bernstein", "paper-form"])
def test_compiled_kinematics_equals_the_reference(scene, cdm):
    """Every field of the compiled state equals the reference's to 1e-12, at 2000 random q."""
    kin = scene.kinematics(cdm())
    comp = kin.with_compiled(True)
    rng = np.random.default_rng(11)
    lo, hi = kin.cdm.params.cable_min_m, kin.cdm.params.cable_max_m
    for _ in range(2000):
        q = np.concatenate([rng.uniform(-2 * np.pi, 2 * np.pi, 6), [rng.uniform(lo, hi)]])
        a, b = kin.state(q), comp.state(q)
        assert isinstance(b, PackedState)
        for name in ("q", "T_base_flange", "Z", "O", "ZxO", "T_base_cdmbase", "p_base", "axis"):
            np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.p_tip, a.p_tip, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.cdm_column, a.cdm_column, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b.tip_jacobian(), a.tip_jacobian(), rtol=1e-12, atol=1e-12)
        assert b.bend_rad == pytest.approx(a.bend_rad, abs=1e-12)
        assert b.cdm_bounds == a.cdm_bounds


@pytest.mark.parametrize(
    "bad",
    [
        [0.0, 0.0, 0.0, 0.0, 0.0, 7.0, 0.002],  # joint 6 beyond 2π
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3.0],  # 3 m of cable: millimetres passed as metres
        [0.0, np.nan, 0.0, 0.0, 0.0, 0.0, 0.002],
        [0.0, 0.0, 0.0],
    ],
)
def test_compiled_kinematics_refuses_what_the_reference_refuses(kin, bad):
    """An invalid q gets the reference's error, message and all."""
    with pytest.raises(InvalidInputError) as want:
        kin.state(bad)
    with pytest.raises(InvalidInputError) as got:
        kin.with_compiled(True).state(bad)
    assert str(got.value) == str(want.value)


def test_compiled_kinematics_is_a_twin(kin):
    """``with_compiled`` changes how states are computed, not what the kinematics is."""
    comp = kin.with_compiled(True)
    assert comp.compiled and not kin.compiled
    assert comp.with_compiled(True) is comp
    assert comp.arm is kin.arm and comp.cdm is kin.cdm
    ctrl = Controller(kin, [], ControllerSettings(compiled=True))
    assert ctrl.kinematics.compiled
    assert not Controller(kin, [], ControllerSettings(compiled=False)).kinematics.compiled


# -- the tick -----------------------------------------------------------------------------------
def test_paper_tick_agrees_on_thousands_of_states(kin, scene):
    """3000 states near home, commands from a tenth of to 30× the speed limit, paper fixtures."""
    ref, comp = _pair(kin, _paper(kin, scene))
    seen = _run_states(kin, scene, ref, comp, 1500, seed=1, spread=2e-4, scale=1.0)
    seen2 = _run_states(kin, scene, ref, comp, 1500, seed=2, spread=3e-3, scale=30.0)
    assert seen[Status.SOLVED] > 1000
    assert sum(seen2.values()) == 1500
    # Far from home and with large commands the RCM and cone rows are reached.
    assert comp._compiled is not None and comp._compiled.fused


def test_near_the_boundaries_the_active_sets_agree(kin, scene):
    """Tight fixtures (1 mm RCM, 3° cone) and large commands: most ticks end on a boundary."""
    make = _paper(kin, scene, rcm_radius_m=0.001, theta_tol_rad=np.deg2rad(3.0), rcm_planes=8)
    ref, comp = _pair(kin, make)
    rng = np.random.default_rng(5)
    active = 0
    for _ in range(600):
        q = _random_q(rng, scene, 1e-3)
        target = _command(rng, 200.0)
        r_ref = ref.solve(ref.kinematics.state(q), target, dt=DT)
        r_comp = comp.solve(comp.kinematics.state(q), target, dt=DT)
        _assert_same(ref, comp, r_ref, r_comp)
        active += any(n in r_ref.active for n in ("rcm", "axis_cone", "wall"))
    assert active > 100


@pytest.mark.parametrize("second_order", [True, False])
@pytest.mark.parametrize("iterations", [1, 3])
def test_settings_variants_agree(kin, scene, second_order, iterations):
    """Second-order margins on and off, one and several re-linearisations."""
    settings = ControllerSettings(second_order_margins=second_order, max_iterations=iterations)
    ref, comp = _pair(kin, _paper(kin, scene), settings)
    _run_states(kin, scene, ref, comp, 300, seed=3, spread=1e-3, scale=20.0)


def test_tandem_objective_column_and_feedforward_agree(kin, scene):
    """The secondary objective, an online CDM column and a cable feedforward (adaptive feedback)."""
    objectives = [CenterShaftOnRCM(scene.p_rcm, weight=0.01)]
    ref, comp = _pair(kin, _paper(kin, scene), objectives=objectives)
    _run_states(kin, scene, ref, comp, 400, seed=4, spread=1e-3, scale=5.0, column=True)
    _run_states(kin, scene, ref, comp, 400, seed=6, spread=1e-3, scale=5.0, prior=True)
    _run_states(kin, scene, ref, comp, 200, seed=8, spread=1e-3, scale=5.0, column=True, prior=True)


@pytest.mark.parametrize("iterations", [1, 2])
def test_a_servo_lag_agrees(kin, scene, iterations):
    """Rows on the realised motion: the fused tick, the general path and the feedforward."""
    settings = ControllerSettings(servo_lag=0.25, max_iterations=iterations)
    objectives = [CenterShaftOnRCM(scene.p_rcm, weight=0.01)]
    ref, comp = _pair(kin, _paper(kin, scene), settings, objectives)
    seen = _run_states(kin, scene, ref, comp, 300, seed=12, spread=1e-3, scale=20.0, velocity=True)
    assert seen.get(Status.SOLVED, 0) > 50
    _run_states(
        kin, scene, ref, comp, 100, seed=13, spread=1e-3, scale=5.0, prior=True, velocity=True
    )


def test_paper_form_cdm_tick_agrees(scene):
    """The compiled kinematics' sine branch, through the whole tick."""
    kin = scene.kinematics(paper_form_cdm())
    ref, comp = _pair(kin, _paper(kin, scene))
    _run_states(kin, scene, ref, comp, 300, seed=9, spread=1e-3, scale=10.0)


def test_soft_fixture_and_quadprog_agree(kin, scene):
    """A soft RCM (slack columns) and the quadprog back-end (the compiled tick's general path)."""

    def make():
        fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
        for f in fixtures:
            if isinstance(f, RemoteCenterOfMotion):
                f.hardness = Hardness.SOFT
                f.radius_m = 0.0005
        return fixtures

    for solver in (SolverName.DAQP, SolverName.QUADPROG):
        ref, comp = _pair(kin, make, ControllerSettings(solver=solver))
        seen = _run_states(kin, scene, ref, comp, 300, seed=10, spread=2e-3, scale=50.0)
        assert seen.get(Status.SOFTENED, 0) > 10


def test_a_fixture_without_a_kernel_still_works(kin, scene):
    """A user fixture (its own rows), RawRows and a tracked-point half-space mixed in."""

    def make():
        fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
        st0 = kin.state(np.array(scene.q_home))
        user = ShiftedWall(st0.p_tip - 0.002 * scene.entry_axis, scene.entry_axis, name="user")
        flange = HalfSpace(
            st0.T_base_flange[:3, 3] - 0.001 * scene.entry_axis,
            scene.entry_axis,
            tracked=TrackedPoint.FLANGE,
            name="flange_plane",
        )
        tip = HalfSpace(st0.p_tip - 0.0005 * scene.entry_axis, scene.entry_axis, name="tip_plane")
        raw = RawRows(-np.eye(7)[:1], [-1e-3], name="raw")
        return [*fixtures, user, flange, tip, raw]

    ref, comp = _pair(kin, make)
    assert ShiftedWall(np.zeros(3), [0, 0, 1]).kernel() is None  # it overrides rows
    seen = _run_states(kin, scene, ref, comp, 500, seed=12, spread=1e-3, scale=20.0)
    assert comp._compiled is not None and not comp._compiled.fused
    assert [f.name for f, _, _ in comp._compiled.python_spans] == ["user"]
    assert sum(seen.values()) == 500


def test_infeasible_ticks_give_the_same_diagnosis(kin, scene):
    """A wall 10 cm deep: infeasible, with the same message and conflicting set."""

    def make():
        fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
        return [
            *[f for f in fixtures if not isinstance(f, VirtualWall)],
            VirtualWall.at_depth(scene.p_rcm, scene.entry_axis, 0.1),
        ]

    ref, comp = _pair(kin, make)
    seen = _run_states(kin, scene, ref, comp, 50, seed=13, spread=1e-4, scale=1.0)
    assert seen == {Status.INFEASIBLE: 50}


def test_switching_fixtures_and_changing_geometry_relayouts(kin, scene):
    """Turning a fixture off, changing its hardness or its geometry reaches the kernels."""
    ref, comp = _pair(kin, _paper(kin, scene))
    for step in range(4):
        for ctrl in (ref, comp):
            cone = ctrl.fixture("axis_cone")
            assert isinstance(cone, InsertionCone)
            if step == 1:
                ctrl.fixture("rcm").enabled = False
            if step == 2:
                ctrl.fixture("rcm").enabled = True
                rcm = ctrl.fixture("rcm")
                assert isinstance(rcm, RemoteCenterOfMotion)
                rcm.p_rcm = rcm.p_rcm + 1e-4
            if step == 3:
                cone.hardness = Hardness.SOFT
        _run_states(kin, scene, ref, comp, 50, seed=20 + step, spread=1e-3, scale=20.0)


def test_the_safety_check_agrees(kin, scene):
    """With a demanding violation tolerance, the same ticks are refused, naming the same fixtures.

    ``violation_tolerance=-1e-6`` asks every hard row to hold with 1e-6 to spare, so a step that
    ends on a boundary is an UNSAFE_STEP: the compiled check's worst rows decide as the
    reference's do. (The figures in the message are the rows' values, equal to the tolerance of
    the step, so only the names are compared.)
    """
    ref, comp = _pair(kin, _paper(kin, scene), ControllerSettings(violation_tolerance=-1e-6))
    rng = np.random.default_rng(35)
    seen: dict[Status, int] = {}
    for _ in range(400):
        q = _random_q(rng, scene, 1e-3)
        target = _command(rng, float(rng.choice([0.3, 50.0])))
        a = ref.solve(ref.kinematics.state(q), target, dt=DT)
        b = comp.solve(comp.kinematics.state(q), target, dt=DT)
        assert a.status is b.status
        names = [re.sub(r" by .*", "", part) for part in a.message.split(": ", 1)[-1].split("; ")]
        got = [re.sub(r" by .*", "", part) for part in b.message.split(": ", 1)[-1].split("; ")]
        assert got == names
        seen[a.status] = seen.get(a.status, 0) + 1
    assert seen.get(Status.UNSAFE_STEP, 0) > 50 and seen.get(Status.SOLVED, 0) > 50, seen


def test_a_wrong_kernel_is_caught(kin, scene):
    """The comparison bites: a cone whose kernel has another tolerance than its rows fails it."""

    class WrongCone(InsertionCone):
        def kernel(self):
            k = super().kernel()
            assert k is not None
            params = k.params.copy()
            params[3] = math.cos(self.theta_tol_rad * 0.5)
            return type(k)(k.kind, params)

    def make():
        fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
        return [f for f in fixtures if not isinstance(f, InsertionCone)] + [
            WrongCone(scene.entry_axis, theta_tol_rad=np.deg2rad(12.0))
        ]

    ref, comp = _pair(kin, make)
    with pytest.raises(AssertionError):
        _run_states(kin, scene, ref, comp, 20, seed=30, spread=1e-3, scale=5.0)


def test_the_step_tolerance_is_the_reference_own_sensitivity(kin, scene):
    """One rounding error in the reference's own QP data moves its step by ~1e-8 of its size.

    So a step tolerance much tighter than :data:`STEP_RTOL` would only test which way each side
    rounded; the QP data and the well-determined results are held to 1e-12 instead.
    """
    ref = Controller(
        kin,
        paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis),
        ControllerSettings(compiled=False),
    )
    rng = np.random.default_rng(40)
    worst = 0.0
    for _ in range(300):
        q = _random_q(rng, scene, 3e-3)
        r = ref.solve(kin.state(q), _command(rng, 30.0), dt=DT)
        H, f, A, b = (x.copy() for x in (ref._H, ref._f, ref._A, ref._b))
        f2 = f * (1.0 + 2.2e-16 * rng.choice([-1.0, 0.0, 1.0], size=f.shape))
        out = solve_daqp(H, f2, A, b, 0)
        worst = max(worst, float(np.max(np.abs(out.x - r.dq)) / np.max(np.abs(r.dq))))
    assert 1e-9 < worst < STEP_RTOL


# -- the supervisor -----------------------------------------------------------------------------
def test_supervisor_verdicts_agree(kin, scene):
    """Steps inside, beyond the velocity limits, the position limits, the RCM and the model."""
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    ref = Supervisor(kin, fixtures, DT, SupervisorSettings(compiled=False))
    comp = Supervisor(kin, fixtures, DT, SupervisorSettings(compiled=True))
    assert comp.kinematics.compiled and not ref.kinematics.compiled
    rng = np.random.default_rng(50)
    kinds: dict[str, int] = {}
    for i in range(1500):
        q = _random_q(rng, scene, 2e-3)
        if i % 7 == 0:
            q[6] = 0.005  # at the cable's limit
        scale = rng.choice([1e-6, 1e-4, 2e-3, 1e-2])
        dq = rng.normal(size=7) * scale
        dq[6] *= 1e-2
        state = kin.state(q)
        a = ref.check_dq(state, q, dq)
        b = comp.check_dq(comp.kinematics.state(q), q, dq)
        assert a == b
        key = a.reason.split(":")[0] if a.reason else "run"
        kinds[key] = kinds.get(key, 0) + 1
    assert kinds["run"] > 200
    assert len(kinds) >= 4, kinds


def test_supervisor_verdicts_agree_with_a_servo_lag(kin, scene):
    """With a lag, both check the command's speeds and the state the arm will reach."""
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    ref = Supervisor(kin, fixtures, DT, SupervisorSettings(compiled=False, servo_lag=0.3))
    comp = Supervisor(kin, fixtures, DT, SupervisorSettings(compiled=True, servo_lag=0.3))
    rng = np.random.default_rng(51)
    kinds: dict[str, int] = {}
    for _ in range(600):
        q = _random_q(rng, scene, 2e-3)
        dq = rng.normal(size=7) * rng.choice([1e-6, 1e-4, 2e-3])
        dq[6] *= 1e-2
        move = dq.copy()
        move[:6] = 0.7 * dq[:6] + 0.3 * DT * rng.normal(scale=0.05, size=6)
        a = ref.check_dq(kin.state(q), q, dq, move)
        b = comp.check_dq(comp.kinematics.state(q), q, dq, move)
        assert a == b
        key = a.reason.split(":")[0] if a.reason else "run"
        kinds[key] = kinds.get(key, 0) + 1
    assert kinds["run"] > 100
    assert len(kinds) >= 3, kinds


def test_supervisor_checks_a_fixture_without_a_kernel(kin, scene):
    """The user fixture's Python margin is checked on the compiled next state too."""
    st0 = kin.state(np.array(scene.q_home))
    user = ShiftedWall(st0.p_tip - 1e-5 * scene.entry_axis, scene.entry_axis, name="user")
    ref = Supervisor(kin, [user], DT, SupervisorSettings(compiled=False))
    comp = Supervisor(kin, [user], DT, SupervisorSettings(compiled=True))
    q = np.array(scene.q_home)
    for sign in (1.0, -1.0):
        dq = np.zeros(7)
        dq[6] = sign * 2e-4  # the cable bends the tip towards or away from the plane
        assert ref.check_dq(st0, q, dq) == comp.check_dq(comp.kinematics.state(q), q, dq)


# -- machinery ----------------------------------------------------------------------------------
def test_direct_daqp_gives_daqp_solve_bits():
    """DAQP through its C interface returns exactly what daqp.solve returns."""
    assert qp.direct_available()
    rng = np.random.default_rng(60)
    for _ in range(50):
        n, m = 7, int(rng.integers(1, 40))
        M = rng.normal(size=(n, n))
        H = M @ M.T + 1e-6 * np.eye(n)
        f, A, b = rng.normal(size=n), rng.normal(size=(m, n)), rng.normal(size=m)
        call = qp.DaqpCall(H, f, A, b)
        flag, its = call.solve()
        x, ref_flag, ref_its = daqp_once(H, f, A, b, 0)
        assert flag == ref_flag and its == ref_its
        if flag in (1, 2):
            assert np.array_equal(call.x, x)
            assert np.array_equal(solve_daqp(H, f, A, b, 0).x, x)  # the retry only on -1


def test_compiled_needs_numba(monkeypatch):
    """Asking for the compiled tick without numba says how to get it."""
    import tandem.control.controller as controller_module

    monkeypatch.setattr(controller_module, "NUMBA_AVAILABLE", False)
    with pytest.raises(InvalidInputError, match="pip install"):
        ControllerSettings(compiled=True)
    assert not ControllerSettings(compiled=False).compiled


def test_cache_falls_back_to_a_private_temporary_folder(monkeypatch, tmp_path):
    """A read-only install without a writable user cache still caches (in the temp folder)."""
    monkeypatch.delenv(jit_module.CACHE_ENV, raising=False)
    monkeypatch.setattr(jit_module, "_writable", lambda folder: False)
    monkeypatch.setattr(jit_module.tempfile, "gettempdir", lambda: str(tmp_path))
    where = jit_module.configure_cache(tmp_path / "pkg")
    assert jit_module.os.environ[jit_module.CACHE_ENV].startswith(str(tmp_path))
    assert where.startswith(jit_module.CACHE_ENV)


def test_cache_respects_the_user_setting_and_writable_sources(monkeypatch, tmp_path):
    """NUMBA_CACHE_DIR set by the user wins; a writable source folder is used as numba does."""
    monkeypatch.setenv(jit_module.CACHE_ENV, str(tmp_path / "mine"))
    assert jit_module.configure_cache(tmp_path) == f"{jit_module.CACHE_ENV}={tmp_path / 'mine'}"
    monkeypatch.delenv(jit_module.CACHE_ENV)
    assert jit_module.configure_cache(tmp_path) == "beside the source"
    assert jit_module.CACHE_ENV not in jit_module.os.environ


def test_kinematics_equality_ignores_the_compiled_flag(scene):
    """``compiled`` is how, not what: it is left out of equality and of the fields compared."""
    kin = scene.kinematics()
    fields = {f.name: f for f in dataclasses.fields(CoupledKinematics)}
    assert fields["compiled"].compare is False
    twin = kin.with_compiled(True)
    assert np.array_equal(twin.T_flange_cdmbase, kin.T_flange_cdmbase)
    assert twin.arm == kin.arm and twin.cdm is kin.cdm


def test_every_kernel_is_stamped_with_every_kernel_file():
    """A change to any kernel file recompiles every kernel (numba alone watches one file each)."""
    from pathlib import Path

    import tandem
    from tandem.control.compiled import check, rows, tick
    from tandem.kinematics import compiled as kin_compiled

    root = Path(tandem.__file__).parent
    with_kernels = {
        p.relative_to(root).as_posix() for p in root.rglob("*.py") if "@njit" in p.read_text()
    }
    files = jit_module.kernel_files()
    assert with_kernels <= set(files)
    assert {"control/compiled/qp.py", "control/compiled/tick.py", "kinematics/compiled.py"} <= set(
        files
    )
    for kernel in (tick.run, rows.fill_rows, check.supervise, kin_compiled.state_into):
        stamp = jit_module.stamp_of(kernel)
        assert isinstance(stamp, tuple) and stamp[1] == jit_module.kernels_hash()
