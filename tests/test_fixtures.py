"""The fixture contract (one parametrised test over every class) and each fixture's behaviour."""

from __future__ import annotations

import numpy as np
import pytest

from tandem.control import Controller, ControllerSettings, Status, paper_fixtures
from tandem.errors import InvalidInputError
from tandem.fixtures import (
    FIXTURE_CLASSES,
    Fixture,
    FixtureContext,
    HalfSpace,
    Hardness,
    InsertionCone,
    JointPositionLimits,
    JointVelocityLimits,
    LesionFixture,
    LesionStepLimits,
    RawRows,
    RemoteCenterOfMotion,
    Rows,
    TrackedPoint,
    VirtualWall,
)
from tandem.sim.lesion import synthetic_lesion


def build(cls, kin, scene) -> Fixture:
    """One instance of each fixture class in the default scene."""
    builders = {
        JointVelocityLimits: lambda: JointVelocityLimits.symmetric(kin, cable_speed_mps=0.001),
        JointPositionLimits: lambda: JointPositionLimits.for_kinematics(
            kin, cable_range_m=(0.0, 0.005)
        ),
        RemoteCenterOfMotion: lambda: RemoteCenterOfMotion(scene.p_rcm),
        InsertionCone: lambda: InsertionCone(scene.entry_axis),
        VirtualWall: lambda: VirtualWall.at_depth(scene.p_rcm, scene.entry_axis, 0.002),
        HalfSpace: lambda: HalfSpace(
            scene.p_rcm + 0.03 * scene.entry_axis, scene.entry_axis, tracked=TrackedPoint.TIP
        ),
        RawRows: lambda: RawRows(np.eye(7)[:2], [-1.0, -1.0]),
        LesionFixture: lambda: LesionFixture(synthetic_lesion(0), scene.T_base_cup, cdm=kin.cdm),
        LesionStepLimits: lambda: LesionStepLimits(  # teleop's: 8 mm/s a point
            LesionFixture(synthetic_lesion(0), scene.T_base_cup, cdm=kin.cdm, point_speed_mps=0.008)
        ),
    }
    return builders[cls]()


def home(scene, cable=0.002):
    q = np.array(scene.q_home)
    q[6] = cable
    return q


@pytest.mark.parametrize("cls", FIXTURE_CLASSES, ids=lambda c: c.__name__)
def test_fixture_contract(cls, kin, scene):
    """Rows have the declared count, touch only the declared columns, are finite; repr is readable."""
    f = build(cls, kin, scene)
    ctx = FixtureContext(state=kin.state(home(scene)), dt=0.008, dq_prior=np.zeros(7))
    G, h = f.rows(ctx)
    assert G.shape == (f.n_rows, 7)
    assert h.shape == (f.n_rows,)
    assert np.all(np.isfinite(G)) and np.all(np.isfinite(h))
    assert np.all(G[:, ~f.columns] == 0.0)
    assert f.name in repr(f) and cls.__name__ in repr(f)
    # Inside the fixture at home, holding still is allowed.
    assert np.all(h <= 1e-12)
    margins = f.named_margins(ctx.state)
    if isinstance(f, JointVelocityLimits | LesionStepLimits):  # judged on motion, not a pose
        assert margins == {}
    else:  # strictly inside at home, reported in mm or degrees as the key says
        assert f.margin(ctx.state) > 0.0
        assert margins and all(v > 0.0 for v in margins.values())
        assert all(k.endswith(("_mm", "_deg")) for k in margins)


@pytest.mark.parametrize("cls", FIXTURE_CLASSES, ids=lambda c: c.__name__)
def test_rows_into_writes_exactly_the_rows(cls, kin, scene):
    """The in-place fast path writes what rows() returns, over stale values, at any state."""
    f = build(cls, kin, scene)
    rng = np.random.default_rng(0)
    for q in (home(scene, 0.001), home(scene, 0.004)):
        q = q.copy()
        q[:6] += rng.normal(scale=1e-3, size=6)
        ctx = FixtureContext(state=kin.state(q), dt=0.008, dq_prior=rng.normal(scale=1e-5, size=7))
        G = np.where(f.columns, rng.normal(size=(f.n_rows, 7)), 0.0)  # stale, unused cols zero
        h = rng.normal(size=f.n_rows)
        f.rows_into(ctx, G, h)
        expected = f.rows(ctx)
        assert np.array_equal(G, expected.G)
        assert np.array_equal(h, expected.h)


GEOMETRIC = [JointPositionLimits, RemoteCenterOfMotion, InsertionCone, VirtualWall, HalfSpace]


@pytest.mark.parametrize("cls", GEOMETRIC, ids=lambda c: c.__name__)
def test_rows_are_the_derivative_of_the_constraint(cls, kin, scene):
    """G equals the derivative of the constraint value -h(q) (central differences)."""
    f = build(cls, kin, scene)
    q = home(scene)
    G = f.rows(FixtureContext(kin.state(q), 0.008, np.zeros(7))).G
    eps = 1e-7
    fd = np.zeros_like(G)
    for i in range(7):
        d = np.zeros(7)
        d[i] = eps
        hp = f.rows(FixtureContext(kin.state(q + d), 0.008, np.zeros(7))).h
        hm = f.rows(FixtureContext(kin.state(q - d), 0.008, np.zeros(7))).h
        fd[:, i] = -(hp - hm) / (2 * eps)
    assert np.abs(G - fd).max() < 1e-6


def _controller(kin, fixtures):
    return Controller(kin, fixtures, ControllerSettings())


def _tip_goal_towards(kin, q, direction, distance):
    st = kin.state(q)
    return st, np.asarray(direction, dtype=float) / np.linalg.norm(direction) * distance


def test_wall_cuts_a_motion_back_to_the_boundary(kin, scene):
    """A step that would pull the CDM base back through the wall stops short of it, on true geometry.

    The row is tightened by the bound on its second-order remainder for the step the velocity
    limits allow, so one linearisation keeps the true (nonlinear) wall; with the margins off the
    step lands on the linearised wall, a little past the true one.
    """
    q = home(scene)
    st = kin.state(q)
    depth = float((st.p_base - scene.p_rcm) @ scene.entry_axis)
    wall_depth = depth - 1e-4  # 100 µm behind the CDM base (more than the ~40 µm margin)
    vel = JointVelocityLimits.symmetric(kin, cable_speed_mps=1e-9, arm_scale=0.1)
    request = -2e-4 * scene.entry_axis  # 200 µm straight back out of the cup
    for iterations in (1, 4):
        wall = VirtualWall.at_depth(scene.p_rcm, scene.entry_axis, wall_depth)
        ctrl = Controller(kin, [vel, wall], ControllerSettings(max_iterations=iterations))
        r = ctrl.solve(st, request, dt=0.008)
        assert r.status is Status.SOLVED and "wall" in r.active
        new_depth = (kin.state(q + r.dq).p_base - scene.p_rcm) @ scene.entry_axis
        assert new_depth >= wall_depth  # the true wall holds
        if iterations == 1:  # re-linearised increments are bounded less tightly, hence kept farther
            assert new_depth < depth - 5e-5  # the base did move most of the way towards it
    first_order = Controller(
        kin, [vel, wall], ControllerSettings(max_iterations=1, second_order_margins=False)
    ).solve(st, request, dt=0.008)
    assert abs(first_order.residuals["wall"]) < 1e-12  # on the linearised boundary
    # A motion that stays inside is left alone: deeper into the cup.
    r2 = ctrl.solve(st, 5e-6 * scene.entry_axis, dt=0.008)
    assert r2.status is Status.SOLVED and "wall" not in r2.active
    assert r2.objective_residual_m < 1e-9


def test_velocity_limits_scale_with_the_period(kin, scene):
    """Dq never exceeds speed · dt, whatever the period."""
    st = kin.state(home(scene))
    vel = JointVelocityLimits.symmetric(kin, cable_speed_mps=0.001, arm_scale=0.01)
    ctrl = _controller(kin, [vel])
    for dt in (0.002, 0.008, 0.02):
        r = ctrl.solve(st, np.array([0.01, 0.0, 0.0]), dt=dt)
        assert r.status.moves
        assert np.all(
            np.abs(r.dq) <= np.concatenate([kin.arm.limits.speed * 0.01, [0.001]]) * dt + 1e-15
        )
        assert "velocity_limits" in r.active


def test_position_limits_stop_the_cable_at_its_range(kin, scene):
    """The cable stops at the top of its operating range, recomputed from the current q."""
    q = home(scene, cable=0.005 - 2e-7)
    st = kin.state(q)
    pos = JointPositionLimits.for_kinematics(kin, cable_range_m=(0.0, 0.005))
    ctrl = _controller(kin, [pos, JointVelocityLimits.symmetric(kin, cable_speed_mps=0.001)])
    # More bend: the tip moves along +dp/dl.
    r = ctrl.solve(st, st.cdm_column[:3] * 1e-5, dt=0.008)
    assert r.status.moves
    assert q[6] + r.dq[6] <= 0.005 + 1e-15
    assert "position_limits" in r.active


def test_rcm_keeps_the_axis_within_the_cylinder(kin, scene):
    """Pushing the shaft sideways stops where the axis is ε from p_RCM."""
    q = home(scene)
    st = kin.state(q)
    rcm = RemoteCenterOfMotion(scene.p_rcm, radius_m=1e-5)  # a 10 µm cylinder
    ctrl = _controller(kin, [rcm])
    sideways = st.T_base_cdmbase[:3, 0]
    r = ctrl.solve(st, 1e-4 * sideways, dt=0.008)
    assert r.status.moves and "rcm" in r.active
    p_c, _ = kin.state(q + r.dq).closest_axis_point(scene.p_rcm)
    dist = np.linalg.norm(p_c - scene.p_rcm)
    assert dist <= 1e-5 * (1 + 1e-3)
    assert dist >= 1e-5 * np.cos(np.pi / 16) * 0.95


def test_cone_holds_the_axis_angle(kin, scene):
    """A step that would tilt the shaft past θ_tol is cut back to θ_tol (to first order)."""
    q = home(scene)
    st = kin.state(q)
    # A desired axis 11.95° from the current shaft, in the plane that joint 5 tilts it in.
    tol = np.deg2rad(12.0)
    tilt_dir = st.Z[4]  # joint 5 turns the shaft about this axis
    angle = np.deg2rad(11.95)
    k = tilt_dir / np.linalg.norm(tilt_dir)
    s = st.axis
    desired = s * np.cos(angle) + np.cross(k, s) * np.sin(angle) + k * (k @ s) * (1 - np.cos(angle))
    cone = InsertionCone(desired, theta_tol_rad=tol)
    cut = False
    # Only wrist joint 5 may move, so the requested motion can only come from tilting.
    others = [i for i in range(7) if i != 4]
    freeze = RawRows(np.vstack([np.eye(7)[others], -np.eye(7)[others]]), np.zeros(12))
    ctrl = _controller(kin, [cone, freeze])
    J = st.tip_jacobian()
    # First-order row: the overshoot is second order, Δθ² / (2 sin θ) ≈ 2e-6 rad for Δθ = 0.05°.
    second_order = np.deg2rad(0.05) ** 2 / (2 * np.sin(tol)) * 1.5
    for sign in (1.0, -1.0):  # one of the two directions tilts away from the desired axis
        r = ctrl.solve(st, sign * J[:3, 4] * 0.01, dt=0.008)
        assert r.status.moves
        new = np.arccos(np.clip(kin.state(q + r.dq).axis @ desired, -1, 1))
        assert new <= tol + second_order
        if "axis_cone" in r.active:
            assert new == pytest.approx(tol, abs=second_order)
            cut = True
    assert cut


def test_disabled_fixture_produces_no_rows(kin, scene):
    """Switching a fixture off removes its rows from the problem."""
    q = home(scene)
    st = kin.state(q)
    wall = VirtualWall.at_depth(scene.p_rcm, scene.entry_axis, 0.1)  # far too deep: infeasible
    ctrl = _controller(kin, [JointVelocityLimits.symmetric(kin, cable_speed_mps=0.001), wall])
    assert ctrl.solve(st, np.zeros(3), dt=0.008).status is Status.INFEASIBLE
    wall.enabled = False
    assert ctrl.solve(st, np.zeros(3), dt=0.008).status.moves


def test_infeasible_names_the_conflict_and_holds(kin, scene):
    """Two walls that cannot both hold give INFEASIBLE, name both, and a zero step."""
    q = home(scene)
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    st = kin.state(q)
    depth = float((st.p_base - scene.p_rcm) @ scene.entry_axis)
    # The base must be 1 mm deeper *and* no deeper than it is now.
    fixtures.append(
        HalfSpace(
            scene.p_rcm + (depth - 0.001) * scene.entry_axis,
            -scene.entry_axis,
            tracked=TrackedPoint.CDM_BASE,
            name="ceiling",
        )
    )
    fixtures[4] = VirtualWall.at_depth(scene.p_rcm, scene.entry_axis, depth + 0.001)
    ctrl = _controller(kin, fixtures)
    r = ctrl.solve(st, np.array([1e-6, 0, 0]), dt=0.008)
    assert r.status is Status.INFEASIBLE
    assert set(r.conflicting) == {"wall", "ceiling"}
    assert np.all(r.dq == 0.0)
    assert "wall" in r.message and "ceiling" in r.message


def test_unreachable_wall_in_one_tick_conflicts_with_velocity_limits(kin, scene):
    """A wall 5 mm away cannot be reached in one 8 ms tick: velocity limits and wall conflict."""
    q = home(scene)
    st = kin.state(q)
    depth = float((st.p_base - scene.p_rcm) @ scene.entry_axis)
    fixtures = [
        JointVelocityLimits.symmetric(kin, cable_speed_mps=0.001, arm_scale=0.01),
        RemoteCenterOfMotion(scene.p_rcm),
        VirtualWall.at_depth(scene.p_rcm, scene.entry_axis, depth + 0.005),
    ]
    r = _controller(kin, fixtures).solve(st, np.zeros(3), dt=0.008)
    assert r.status is Status.INFEASIBLE
    assert set(r.conflicting) == {"velocity_limits", "wall"}


def test_soft_fixture_yields_with_slack(kin, scene):
    """A soft wall may be violated at a cost: the step is taken and the status says so."""
    q = home(scene)
    st = kin.state(q)
    depth = float((st.p_base - scene.p_rcm) @ scene.entry_axis)
    wall = VirtualWall.at_depth(
        scene.p_rcm, scene.entry_axis, depth + 0.005, hardness=Hardness.SOFT
    )
    vel = JointVelocityLimits.symmetric(kin, cable_speed_mps=0.001, arm_scale=0.01)
    r = _controller(kin, [vel, wall]).solve(st, np.zeros(3), dt=0.008)
    assert r.status is Status.SOFTENED
    assert r.slacks["wall"] > 0.0
    assert r.residuals["velocity_limits"] >= -1e-12


def test_invalid_target_is_a_status_not_a_crash(kin, scene):
    """NaN in the objective or a bad period gives INVALID_INPUT and a zero step."""
    st = kin.state(home(scene))
    ctrl = _controller(kin, [JointVelocityLimits.symmetric(kin, cable_speed_mps=0.001)])
    targets = [
        (np.array([np.nan, 0, 0]), 0.008),
        (np.zeros(3), 0.0),
        (np.zeros(2), 0.008),
        (np.array(["a", "b", "c"]), 0.008),  # (the reach check raised TypeError on text)
        (np.zeros(3, dtype=complex), 0.008),
    ]
    for target, dt in targets:
        r = ctrl.solve(st, target, dt=dt)
        assert r.status is Status.INVALID_INPUT
        assert np.all(r.dq == 0.0) and r.message


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "reference"])
@pytest.mark.parametrize(
    ("given", "words"),
    [
        ({"cdm_column": np.array([0.0, 0.0, 5e-3, 7e-3])[:2]}, "cdm_column must have shape (3,)"),
        ({"cdm_column": np.ones((3, 1))}, "cdm_column must have shape (3,)"),
        ({"cdm_column": np.array([0.0, np.nan, 0.0])}, "cdm_column must be finite"),
        ({"prior": np.full(6, 1e-5)}, "prior must have shape (7,)"),
        ({"prior": ["a"] * 7}, "prior must be numeric"),
        ({"prior": np.full(7, np.inf)}, "prior must be finite"),
        ({"dt": 8.0}, "milliseconds given as seconds?"),
        ({"dt": "0.008"}, "dt must be a number of seconds; got '0.008'"),
        ({"dt": None}, "dt must be a number of seconds; got None"),
        ({"dt": np.array([0.008])}, "dt must be a number of seconds"),
        ({"dt": True}, "dt must be a number of seconds; got True"),
    ],
    ids=[
        "short-view",
        "column-matrix",
        "nan-column",
        "short-prior",
        "text",
        "inf-prior",
        "dt-ms",
        "dt-text",
        "dt-none",
        "dt-array",
        "dt-flag",
    ],
)
def test_a_bad_column_prior_or_period_is_invalid_input_naming_it(
    kin, scene, compiled, given, words
):
    """The compiled tick read a (2,) view's third value from the memory after it; now refused.

    A wrong prior raised numpy's broadcast error or an AttributeError; a period in milliseconds
    was "infeasible".
    """
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    ctrl = Controller(kin, fixtures, ControllerSettings(compiled=compiled))
    st = kin.state(home(scene))
    kwargs = {"dt": 0.008, **given}
    r = ctrl.solve(st, np.array([3e-6, 0.0, 0.0]), **kwargs)
    assert r.status is Status.INVALID_INPUT
    assert words in r.message and np.all(r.dq == 0.0)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "reference"])
@pytest.mark.parametrize("dx", [np.array([1e300, 0.0, 0.0]), [0.0, 3.0, 0.0]], ids=["huge", "list"])
def test_a_request_beyond_any_reach_is_invalid_input_not_a_solver_failure(kin, scene, compiled, dx):
    """1e300 m "failed although a step satisfies every hard fixture": its square overflowed."""
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    ctrl = Controller(kin, fixtures, ControllerSettings(compiled=compiled))
    r = ctrl.solve(kin.state(home(scene)), dx, dt=0.008)
    assert r.status is Status.INVALID_INPUT and np.all(r.dq == 0.0)
    assert "more than any arm reaches (2 m): millimetres given as metres?" in r.message
    near = ctrl.solve(kin.state(home(scene)), np.array([0.0, 1.9, 0.0]), dt=0.008)
    assert near.status.moves  # far, yet within reach: the speed limits bound the step


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "reference"])
def test_a_column_or_prior_given_as_a_list_or_strided_view_is_the_same_tick(kin, scene, compiled):
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    ctrl = Controller(kin, fixtures, ControllerSettings(compiled=compiled))
    st = kin.state(home(scene))
    dx = np.array([3e-6, 0.0, 0.0])
    column = np.array([1e-3, -2e-3, 5e-3])
    prior = np.full(7, 1e-6)
    want = ctrl.solve(st, dx, dt=0.008, cdm_column=column, prior=prior)
    assert want.status is Status.SOLVED
    strided = np.repeat(column, 2)[::2]
    for c, pr in [(column.tolist(), prior.tolist()), (strided, np.repeat(prior, 2)[::2])]:
        got = ctrl.solve(st, dx, dt=0.008, cdm_column=c, prior=pr)
        np.testing.assert_array_equal(got.dq, want.dq)


def test_an_rcm_in_millimetres_is_refused(kin, scene):
    with pytest.raises(InvalidInputError, match=r"p_rcm .* m from the arm's base.*millimetres"):
        paper_fixtures(kin, p_rcm=np.asarray(scene.p_rcm) * 1e3, entry_axis=scene.entry_axis)


def test_paper_setup_has_46_rows(kin, scene):
    """14 velocity + 14 position + 16 RCM + 1 cone + 1 wall = 46 inequality rows."""
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    assert [f.n_rows for f in fixtures] == [14, 14, 16, 1, 1]
    assert sum(f.n_rows for f in fixtures) == 46


@pytest.mark.parametrize("cls", FIXTURE_CLASSES, ids=lambda c: c.__name__)
def test_a_motion_inside_the_fixture_is_left_alone(cls, kin, scene):
    """A 2 µm tip motion that violates nothing is achieved exactly and the fixture is not active."""
    f = build(cls, kin, scene)
    st = kin.state(home(scene))
    r = _controller(kin, [f]).solve(st, np.array([2e-6, -1e-6, 1e-6]), dt=0.008)
    assert r.status is Status.SOLVED
    assert f.name not in r.active
    assert r.objective_residual_m < 1e-10


def test_halfspace_on_the_tip_cuts_the_motion_at_the_plane(kin, scene):
    """A plane 5 µm ahead of the tip stops a 20 µm tip motion towards it at the plane."""
    q = home(scene)
    st = kin.state(q)
    n = np.array([1.0, 0.0, 0.0])
    plane = HalfSpace(st.p_tip + 5e-6 * n, -n, tracked=TrackedPoint.TIP, name="ahead")
    r = _controller(kin, [plane]).solve(st, 2e-5 * n, dt=0.008)
    assert r.status is Status.SOLVED
    assert "ahead" in r.active
    moved = (kin.state(q + r.dq).p_tip - st.p_tip) @ n
    assert moved == pytest.approx(5e-6, abs=1e-9)


def test_raw_rows_bound_the_cable_step(kin, scene):
    """Raw rows dl ≤ 1 µm cap the cable step of a motion that would need more."""
    st = kin.state(home(scene))
    raw = RawRows(-np.eye(7)[6:7], [-1e-6], name="cable_cap")
    r = _controller(kin, [raw]).solve(st, st.cdm_column[:3] * 1e-5, dt=0.008)
    assert r.status is Status.SOLVED
    assert r.dq[6] <= 1e-6 + 1e-15
    assert "cable_cap" in r.active


def test_a_later_change_of_slack_weight_takes_effect(kin, scene):
    """Re-weighting a soft fixture after the controller was built changes its next solve."""
    q = home(scene)
    st = kin.state(q)
    depth = float((st.p_base - scene.p_rcm) @ scene.entry_axis)
    wall = VirtualWall.at_depth(
        scene.p_rcm, scene.entry_axis, depth + 0.005, hardness=Hardness.SOFT
    )
    vel = JointVelocityLimits.symmetric(kin, cable_speed_mps=0.001, arm_scale=0.01)
    ctrl = _controller(kin, [vel, wall])
    stiff = ctrl.solve(st, np.zeros(3), dt=0.008).slacks["wall"]
    wall.slack_weight = 1e-12  # almost free to violate: the arm no longer strains to reach it
    loose = ctrl.solve(st, np.zeros(3), dt=0.008).slacks["wall"]
    assert loose > stiff + 1e-6


def test_controllers_do_not_share_layout_state(kin, scene):
    """Switching a fixture off in one controller leaves another controller's problem as it was."""
    st = kin.state(home(scene))
    a = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    b = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    ca, cb = _controller(kin, a), _controller(kin, b)
    ra = ca.solve(st, np.array([2e-6, 0.0, 0.0]), dt=0.008)
    a[2].enabled = False
    assert "rcm" not in ca.solve(st, np.array([2e-6, 0.0, 0.0]), dt=0.008).fixture_names
    rb = cb.solve(st, np.array([2e-6, 0.0, 0.0]), dt=0.008)
    assert rb.fixture_names == ra.fixture_names and "rcm" in rb.fixture_names


def test_reassigned_geometry_reaches_the_rows_the_margin_and_the_kernel(kin, scene):
    """A cone axis, a cone angle or an RCM radius assigned later is what every path uses."""
    ctx = FixtureContext(state=kin.state(home(scene)), dt=0.008, dq_prior=np.zeros(7))
    s = ctx.state.axis
    cone = InsertionCone(scene.entry_axis, theta_tol_rad=np.deg2rad(12.0))
    tilted = np.array([s[1], -s[0], 0.0]) / np.hypot(s[0], s[1])  # perpendicular to the shaft
    revision = cone.revision
    cone.axis = tilted
    cone.theta_tol_rad = np.deg2rad(80.0)
    assert cone.revision == revision + 2
    assert cone.rows(ctx).h[0] == pytest.approx(np.cos(np.deg2rad(80.0)) - tilted @ s, abs=1e-12)
    assert cone.margin(ctx.state) == pytest.approx(np.deg2rad(80.0) - np.pi / 2, abs=1e-9)
    kernel = cone.kernel()
    assert kernel is not None and np.allclose(kernel.params[:4], [*tilted, np.cos(np.deg2rad(80))])
    with pytest.raises(InvalidInputError, match="theta_tol_rad"):
        cone.theta_tol_rad = 2.0
    rcm = RemoteCenterOfMotion(scene.p_rcm, radius_m=0.002)
    h_wide = rcm.rows(ctx).h.copy()
    rcm.radius_m = 0.001
    # Every plane moves in by the change of its offset, ε cos(π/n).
    assert np.allclose(rcm.rows(ctx).h - h_wide, 0.001 * np.cos(np.pi / rcm.n_rows), atol=1e-15)
    kernel = rcm.kernel()
    assert kernel is not None and kernel.params[3] == 0.001
    assert kernel.params[5] == pytest.approx(0.001 * np.cos(np.pi / rcm.n_rows))
    with pytest.raises(ValueError, match="read-only"):
        rcm.p_rcm[0] = 1.0  # in-place edits would bypass the revision: refused


@pytest.mark.parametrize("cls", FIXTURE_CLASSES, ids=lambda c: c.__name__)
def test_a_fixtures_arrays_cannot_be_edited_in_place(cls, kin, scene):
    """Every public float array a fixture holds is a read-only copy.

    Compiled kernels copy a fixture's geometry at layout time, and only an assignment bumps its
    revision: an array edited in place would leave them on the old geometry.
    """
    f = build(cls, kin, scene)
    arrays = {}
    for name in dir(f):
        if name.startswith("_"):
            continue
        value = getattr(f, name)
        if isinstance(value, np.ndarray) and value.dtype.kind == "f":
            arrays[name] = value
    if cls not in (LesionFixture, LesionStepLimits):  # the lesion's arrays live in its mesh
        assert arrays, "every geometric fixture holds some float array"
    for name, value in arrays.items():
        assert not value.flags.writeable, f"{cls.__name__}.{name} is writable"


def test_a_halfspace_and_raw_rows_keep_their_own_copies(kin, scene):
    point = scene.p_rcm + 0.03 * scene.entry_axis
    normal = np.array(scene.entry_axis, dtype=np.float64)
    wall = HalfSpace(point, normal)
    G, h = np.eye(7)[:2].copy(), np.array([-1.0, -1.0])
    raw = RawRows(G, h)
    kept = (wall.point.copy(), wall.normal.copy(), raw.G.copy(), raw.h.copy())
    point += 1.0  # the caller's arrays change afterwards: the fixtures' do not
    normal *= -1.0
    G[0, 0] = 5.0
    h[0] = 3.0
    for now, before in zip((wall.point, wall.normal, raw.G, raw.h), kept, strict=True):
        assert np.array_equal(now, before)
    revision = wall.revision
    wall.point = point  # an assignment is validated and bumps the revision
    assert wall.revision == revision + 1 and np.array_equal(wall.point, point)
    with pytest.raises(InvalidInputError, match="point"):
        wall.point = [1.0, 2.0]
    with pytest.raises(InvalidInputError, match="normal"):
        wall.normal = [0.0, 0.0, 0.0]
    revision = raw.revision
    raw.G = np.eye(7)[[0, 6]]  # the same number of rows: taken, and its columns follow
    assert raw.revision > revision and raw.columns.tolist() == [True] + [False] * 5 + [True]
    with pytest.raises(InvalidInputError, match="G"):
        raw.G = np.eye(7)[:3]
    with pytest.raises(InvalidInputError, match="h"):
        raw.h = [1.0]


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "reference"])
def test_a_user_fixture_with_rows_of_the_wrong_shape_is_named(kin, scene, compiled):
    """The error was numpy's "could not broadcast (1,6) into (1,7)", naming no fixture."""
    from tandem.fixtures.base import Rows

    class Floor(Fixture):
        n_rows = 1

        def rows(self, ctx):
            J = ctx.state.tip_position_jacobian
            return Rows(J[2:3, :6].copy(), np.array([-1.0]))  # the cable's column left out

    fixtures = [
        *paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis),
        Floor("floor"),
    ]
    ctrl = Controller(kin, fixtures, ControllerSettings(compiled=compiled))
    with pytest.raises(InvalidInputError, match=r"fixture 'floor' \(Floor\)\.rows returned G of "):
        ctrl.solve(kin.state(home(scene)), np.array([3e-6, 0.0, 0.0]), dt=0.008)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "reference"])
def test_velocity_limits_assigned_between_ticks_bind_the_next_step(kin, scene, compiled):
    """The reference tick kept its cached rows: steps 100 times the new limits were SOLVED.

    An assignment is checked as the constructor checks (lower <= 0 <= upper).
    """
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    vl = next(f for f in fixtures if isinstance(f, JointVelocityLimits))
    ctrl = Controller(kin, fixtures, ControllerSettings(compiled=compiled))
    st = kin.state(home(scene))
    dx = np.array([2e-4, 1e-4, 0.0])
    assert ctrl.solve(st, dx, dt=0.008).status.moves
    vl.upper_speed = vl.upper_speed * 0.01
    vl.lower_speed = vl.lower_speed * 0.01
    r = ctrl.solve(st, dx, dt=0.008)
    assert r.status.moves
    assert np.all(np.abs(r.dq) <= vl.upper_speed * 0.008 * (1 + 1e-9) + 1e-12)
    with pytest.raises(InvalidInputError, match=r"lower <= 0 <= upper.*lower_speed=\[0\.1"):
        vl.lower_speed = np.full(7, 0.1)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "reference"])
def test_a_state_keeps_its_configuration_when_the_caller_reuses_the_array(kin, scene, compiled):
    """The reference kinematics kept the caller's array: a later q[6] = ... moved the state."""
    k = kin.with_compiled(compiled)
    q = home(scene)
    st = k.state(q)
    q[6] = 0.001
    assert st.q[6] == 0.002
    with pytest.raises(InvalidInputError, match="must be numeric with shape"):
        k.state("abc")


class _NoRows(Fixture):
    """A user fixture with no rows (its constructor's checks are what is tested)."""

    n_rows = 0

    def rows(self, ctx):
        return Rows(np.zeros((0, 7)), np.zeros(0))


@pytest.mark.parametrize(
    ("make", "words"),
    [
        (
            lambda: HalfSpace([0, 0, 0], [0, 0, 1], tracked="tip"),
            "tracked must be one of TrackedPoint.TIP.*the text 'tip' is TrackedPoint.TIP",
        ),
        (
            lambda: RawRows(np.zeros((1, 7)), np.zeros(1), hardness="hard"),
            "hardness must be one of Hardness.HARD, Hardness.SOFT.*'hard' is Hardness.HARD",
        ),
        (
            lambda: _NoRows("mine", slack_weight=-1.0),
            "mine: slack_weight must be finite",
        ),
        (lambda: ControllerSettings(solver="daqp"), "solver must be one of SolverName.DAQP"),
        (lambda: ControllerSettings(max_iterations=2.5), "max_iterations must be an integer"),
        (
            lambda: ControllerSettings(violation_tolerance=1.0),
            r"violation_tolerance must be a number in \[-0.001, 0.001\]",
        ),
    ],
    ids=["tracked-text", "hardness-text", "slack", "solver-text", "iterations", "tolerance"],
)
def test_settings_given_as_text_or_out_of_range_are_refused_naming_them(make, words):
    """tracked="tip" constrained the flange; hardness="hard" was neither; "daqp" a KeyError."""
    with pytest.raises(InvalidInputError, match=words):
        make()


def test_an_experiment_mode_given_as_text_is_refused_before_the_trial():
    """mode="paper" ran a whole trial, then failed on its last line (AttributeError)."""
    from tandem.sim.experiment import ExperimentSettings

    with pytest.raises(InvalidInputError, match="mode must be one of ControllerMode"):
        ExperimentSettings(mode="paper")
    with pytest.raises(InvalidInputError, match="time_limit_s"):
        ExperimentSettings(time_limit_s=-1.0)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "reference"])
def test_a_configuration_given_as_the_state_is_invalid_input(kin, scene, compiled):
    """solve(q, ...) raised AttributeError deep in the kinematics."""
    ctrl = Controller(kin, [], ControllerSettings(compiled=compiled))
    r = ctrl.solve(home(scene), np.zeros(3), dt=0.008)
    assert r.status is Status.INVALID_INPUT
    assert "state must be a CoupledState (kinematics.state(q)); got ndarray" in r.message


@pytest.mark.parametrize(
    ("given", "words"),
    [
        ({"rcm_radius_m": 2.0}, "rcm_radius_m must be > 0 and at most 0.05 .* millimetres"),
        ({"wall_depth_m": 2.0}, "wall_depth_m must be at least 0 and at most 0.1"),
        ({"arm_speed_scale": 50.0}, r"arm_speed_scale must be in \(0, 1\]"),
        ({"arm_speed_scale": 0.0}, r"arm_speed_scale must be in \(0, 1\]"),
        ({"calibration_confidence": 5.0}, r"calibration_confidence must be in \(0.5, 1\)"),
        ({"theta_tol_rad": 12.0}, r"theta_tol_rad must be in \(0, pi/2\) rad.*degrees"),
        ({"cable_range_m": (0.005, 0.0)}, "cable_range_m must be"),
    ],
    ids=["rcm-mm", "wall-mm", "speed-scale", "zero-scale", "confidence", "theta-deg", "cable"],
)
def test_fixture_settings_out_of_range_are_refused_naming_them(given, words):
    """FixtureSettings had no checks: a 2 m RCM radius, a 50x speed scale, confidence 5 ran."""
    from tandem.control.setup import FixtureSettings

    with pytest.raises(InvalidInputError, match=words):
        FixtureSettings(**given)


# -- the contract after construction -------------------------------------------------------------
@pytest.mark.parametrize("compiled", [False, True])
def test_a_controllers_fixtures_are_replaced_whole_and_the_new_ones_enforced(kin, scene, compiled):
    """An in-place edit of the list was never seen (the layout's revision sum stayed the same)."""
    from tandem.runtime.supervisor import Supervisor

    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    ctrl = Controller(kin, fixtures, ControllerSettings(compiled=compiled))
    st = kin.state(home(scene))
    dx = np.array([1e-4, 0.0, 0.0])
    assert ctrl.solve(st, dx, dt=0.008).status is Status.SOLVED
    assert isinstance(ctrl.fixtures, tuple) and isinstance(ctrl.objectives, tuple)
    with pytest.raises(AttributeError):
        ctrl.fixtures.append(RawRows(np.eye(7), np.zeros(7)))  # type: ignore[attr-defined]
    frozen = RawRows(np.vstack([np.eye(7), -np.eye(7)]), np.zeros(14), name="frozen")
    ctrl.fixtures = [*ctrl.fixtures, frozen]  # only dq = 0 is allowed now
    r = ctrl.solve(st, dx, dt=0.008)
    assert "frozen" in r.fixture_names and np.abs(r.dq).max() <= 1e-9
    with pytest.raises(InvalidInputError, match="unique"):
        ctrl.fixtures = [*ctrl.fixtures, RawRows(np.eye(7), np.zeros(7), name="frozen")]
    sup = Supervisor(kin, fixtures, 0.008)
    assert isinstance(sup.fixtures, tuple)
    with pytest.raises(AttributeError):  # a supervisor is made for one set of fixtures
        sup.fixtures = ()  # type: ignore[misc]


def test_a_renamed_fixture_that_shares_a_name_is_refused_at_the_next_tick(kin, scene):
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    ctrl = _controller(kin, fixtures)
    st = kin.state(home(scene))
    ctrl.solve(st, np.zeros(3), dt=0.008)
    ctrl.fixture("rcm").name = "wall"
    with pytest.raises(InvalidInputError, match="unique"):
        ctrl.solve(st, np.zeros(3), dt=0.008)


@pytest.mark.parametrize("cls", [JointVelocityLimits, JointPositionLimits])
def test_the_limits_cannot_be_made_soft(kin, scene, cls):
    """Soft velocity limits let a SOFTENED step 230x their bound break the hard fixtures by cm."""
    f = build(cls, kin, scene)
    with pytest.raises(InvalidInputError, match="must stay hard"):
        f.hardness = Hardness.SOFT
    assert f.hardness is Hardness.HARD


@pytest.mark.parametrize(
    ("attribute", "value", "shown"),
    [
        ("hardness", "soft", "the text 'soft' is Hardness.SOFT"),
        ("slack_weight", -1.0, "slack_weight must be finite and > 0"),
        ("slack_weight", "1e6", "slack_weight must be a number"),
        ("enabled", "no", "enabled must be True or False"),
        ("name", "", "non-empty text"),
        ("n_rows", 4, "n_rows is fixed once set"),
    ],
)
def test_assignments_are_checked_as_at_construction(kin, scene, attribute, value, shown):
    """``rcm.hardness = "soft"`` was taken and the fixture silently stayed hard."""
    f = build(RemoteCenterOfMotion, kin, scene)
    revision = f.revision
    with pytest.raises(InvalidInputError, match=shown):
        setattr(f, attribute, value)
    assert f.revision == revision  # a refused value changes nothing (no layout again)


def test_a_halfspaces_tracked_point_is_checked_and_sets_its_columns(kin, scene):
    """``tracked = "tip"`` was taken: the reference then kept the flange, the compiled tick raised."""
    hs = build(HalfSpace, kin, scene)
    with pytest.raises(InvalidInputError, match=r"TrackedPoint\.TIP"):
        hs.tracked = "tip"  # type: ignore[assignment]
    hs.tracked = TrackedPoint.FLANGE
    assert not hs.columns[6]
    hs.tracked = TrackedPoint.TIP
    assert hs.columns.all()


def test_position_limits_assigned_are_checked_against_each_other(kin, scene):
    f = build(JointPositionLimits, kin, scene)
    with pytest.raises(InvalidInputError, match=r"shape \(7,\)"):
        f.lower = [0.0, 0.0, 0.0]
    with pytest.raises(InvalidInputError, match="exceeds its upper bound"):
        f.lower = f.upper + 0.1
    f.upper = f.upper + 0.1
    assert f.margin(kin.state(home(scene))) > 0.0


@pytest.mark.parametrize("compiled", [False, True])
def test_an_objective_terms_new_weight_is_used_by_the_next_tick(kin, scene, compiled):
    """The compiled tick copied weight and gain at layout time and kept them."""
    from tandem.control.objectives import CenterShaftOnRCM

    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    term = CenterShaftOnRCM(scene.p_rcm + [0.0005, 0.0, 0.0])
    ctrl = Controller(kin, fixtures, ControllerSettings(compiled=compiled), objectives=[term])
    st = kin.state(home(scene))
    dx = np.array([1e-4, 0.0, 0.0])
    before = ctrl.solve(st, dx, dt=0.008).dq
    term.weight, term.gain = 50.0, 0.9
    after = ctrl.solve(st, dx, dt=0.008).dq
    fresh = Controller(kin, fixtures, ControllerSettings(compiled=not compiled), objectives=[term])
    assert np.abs(after - before).max() > 1e-6
    np.testing.assert_allclose(after, fresh.solve(st, dx, dt=0.008).dq, atol=1e-12)
    with pytest.raises(InvalidInputError, match=r"in \(0, 1\]"):
        term.gain = 50.0
    with pytest.raises(ValueError, match="read-only"):
        term.p_rcm[0] = 1.0


class _NoRows(Fixture):
    """A user fixture that forgot ``n_rows``."""

    def rows(self, ctx: FixtureContext) -> Rows:
        return Rows(np.zeros((1, 7)), np.zeros(1))


class _PairRows(Fixture):
    """A user fixture whose rows() returns a plain (G, h) pair; or something else."""

    n_rows = 1

    def __init__(self, out: object) -> None:
        super().__init__("pair")
        self._out = out

    def rows(self, ctx: FixtureContext) -> Rows:
        return self._out  # type: ignore[return-value]


class _Strip(Fixture):
    """A user fixture: k rows, set in ``__init__`` over a class default; ``rows`` gives a pair."""

    n_rows = 1

    def __init__(self, k: int) -> None:
        super().__init__("strip")
        self.n_rows = k

    def rows(self, ctx: FixtureContext) -> Rows:
        G = np.zeros((self.n_rows, 7))
        G[:, 0] = 1.0
        return (G, np.full(self.n_rows, -1.0))  # type: ignore[return-value]


def test_a_user_fixtures_pair_is_read_by_the_controller_the_supervisor_and_its_margin(kin, scene):
    """Only the controller's buffers took a (G, h) pair: margin() and the supervisor raised."""
    from tandem.runtime.events import Supervision
    from tandem.runtime.supervisor import Supervisor, SupervisorSettings

    f = _Strip(3)
    assert f.n_rows == 3
    with pytest.raises(InvalidInputError, match="fixed once set"):
        f.n_rows = 4
    st = kin.state(home(scene))
    assert f.margin(st) == pytest.approx(1.0)
    fixtures = [*paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis), f]
    r = _controller(kin, fixtures).solve(st, np.array([1e-5, 0.0, 0.0]), dt=0.008)
    assert r.status is Status.SOLVED
    for compiled in (False, True):
        sup = Supervisor(kin, fixtures, 0.008, SupervisorSettings(compiled=compiled))
        assert sup.check_dq(st, home(scene), r.dq).action is Supervision.RUN
    with pytest.raises(InvalidInputError, match="may_be_soft"):
        fixtures[0].may_be_soft = True


def test_a_user_fixture_that_breaks_the_contract_gets_a_clear_error(kin, scene):
    with pytest.raises(InvalidInputError, match="must set n_rows"):
        _controller(kin, [_NoRows("mine")])
    st = kin.state(home(scene))
    pair = _controller(kin, [_PairRows((np.zeros((1, 7)), np.array([-1.0])))])
    assert pair.solve(st, np.zeros(3), dt=0.008).status is Status.SOLVED  # a pair is accepted
    bad = _controller(kin, [_PairRows("G and h")])
    with pytest.raises(InvalidInputError, match=r"must return Rows\(G, h\)"):
        bad.solve(st, np.zeros(3), dt=0.008)


@pytest.mark.parametrize(
    ("make", "shown"),
    [
        (lambda s: RemoteCenterOfMotion(s.p_rcm, radius_m=2.0), "radius_m must be at most 0.05"),
        (lambda s: RemoteCenterOfMotion([400.0, 100.0, 200.0]), "millimetres given as metres"),
        (lambda s: RemoteCenterOfMotion(s.p_rcm, n_planes=10**7), r"n_planes must be .* 3\.\.64"),
        (lambda s: VirtualWall([400.0, 100.0, 200.0], s.entry_axis), "point = .* lies"),
        (
            lambda s: JointVelocityLimits(np.zeros(7), [0.3] * 6 + [1.0]),
            r"upper_speed\[6\] = 1\.0 m/s is faster than any cable drive",
        ),
        (
            lambda s: JointVelocityLimits(np.zeros(7), [180.0] * 6 + [0.001]),
            r"upper_speed\[0\] = 180\.0 rad/s",
        ),
    ],
)
def test_fixture_values_in_a_wrong_unit_are_refused(scene, make, shown):
    """As FixtureSettings refuses them: millimetres given as metres, degrees as radians."""
    with pytest.raises(InvalidInputError, match=shown):
        make(scene)
