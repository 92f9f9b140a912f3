"""The safety supervisor on the real coupled kinematics and the paper's fixtures."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tandem.control import paper_fixtures
from tandem.control.result import Status, TickResult
from tandem.control.step import PathState, StepOutput, TipTracking
from tandem.fixtures import HalfSpace, JointVelocityLimits, RawRows
from tandem.fixtures.lesion import LesionFixture, LesionMesh
from tandem.hardware import TIP_TOOL
from tandem.hardware.interfaces import ToolPose, TrackerFrame
from tandem.kinematics import CoupledKinematics
from tandem.kinematics.ik import solve_flange_pose
from tandem.kinematics.transforms import invert
from tandem.runtime.events import Supervision
from tandem.runtime.limits import MAX_SUBSTEPS
from tandem.runtime.supervisor import DRIFT_REFERENCE_FRAMES, Supervisor, SupervisorSettings
from tandem.sim.scene import Scene, default_scene

DT = 0.008


@pytest.fixture(scope="module")
def setup() -> tuple[Scene, CoupledKinematics]:
    scene = default_scene()
    return scene, scene.kinematics()


def setup_fixtures(setup) -> list:
    scene, kin = setup
    return paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)


def make_supervisor(setup, **settings) -> Supervisor:
    return Supervisor(setup[1], setup_fixtures(setup), DT, SupervisorSettings(**settings))


def inside(scene: Scene) -> np.ndarray:
    """The home pose (straight CDM 6 mm past the hole) with 2 mm of cable: inside every fixture."""
    q = np.array(scene.q_home, dtype=float)
    q[6] = 0.002
    return q


def base_shifted(kin: CoupledKinematics, q: np.ndarray, shift_m: np.ndarray) -> np.ndarray:
    """``q`` with the CDM base translated by ``shift_m`` (base frame), its orientation kept."""
    T = kin.state(q).T_base_cdmbase.copy()
    T[:3, 3] += shift_m
    T_flange = T @ invert(np.asarray(kin.T_flange_cdmbase))
    return np.append(solve_flange_pose(kin.arm, T_flange, q[:6]), q[6])


def base_step(kin: CoupledKinematics, q: np.ndarray, v_m: np.ndarray) -> np.ndarray:
    """The (7,) arm step that translates the CDM base by ``v_m`` without turning it."""
    J = kin.base_jacobian(q)[:, :6]
    return np.append(np.linalg.solve(J, np.concatenate([v_m, np.zeros(3)])), 0.0)


def frame(
    time_s: float, visible: bool = True, number: int = 1, fit_error_m: float = 0.0003
) -> TrackerFrame:
    pose = ToolPose(np.eye(4), fit_error_m) if visible else ToolPose.missing()
    return TrackerFrame({TIP_TOOL: pose}, number, time_s)


def held_step(status: Status, message: str, q: np.ndarray, kin: CoupledKinematics) -> StepOutput:
    goal = PathState.start(np.zeros((1, 3)))
    result = TickResult.hold(status, message)
    return StepOutput(np.zeros(7), goal, TipTracking(), result, None, None, kin.state(q))


# -- inputs -------------------------------------------------------------------------------------
def test_a_stale_tracker_frame_stops_naming_its_age_and_the_limit(setup):
    """A frame 0.5 s old against a 0.2 s limit stops the run; one 0.1 s old does not."""
    q = inside(setup[0])
    v = make_supervisor(setup).check_inputs(0.5, q, frame(0.0, number=7))
    assert v.action is Supervision.STOP
    assert "stale" in v.reason and "0.500 s old" in v.reason and "limit 0.2 s" in v.reason
    assert make_supervisor(setup).check_inputs(0.1, q, frame(0.0)).action is Supervision.RUN


def test_a_lost_tip_marker_holds_then_stops_after_the_loss_limit(setup):
    """Out of sight: HOLD from the first frame, STOP once longer than tracker_loss_stop_s."""
    sup = make_supervisor(setup, tracker_loss_stop_s=2.0)
    q = inside(setup[0])
    verdicts = [sup.check_inputs(t, q, frame(t, visible=False)) for t in (1.0, 2.0, 2.99)]
    assert [v.action for v in verdicts] == [Supervision.HOLD] * 3
    assert "not visible" in verdicts[0].reason
    v = sup.check_inputs(3.05, q, frame(3.05, visible=False))
    assert v.action is Supervision.STOP
    assert "2.050 s" in v.reason and "limit 2 s" in v.reason  # (2.00 read as within the limit)


def test_the_marker_back_in_sight_resets_the_loss_timer(setup):
    """Seen again in between, a later loss gets its full tracker_loss_stop_s before the stop."""
    sup = make_supervisor(setup, tracker_loss_stop_s=2.0)
    q = inside(setup[0])
    assert sup.check_inputs(1.0, q, frame(1.0, visible=False)).action is Supervision.HOLD
    assert sup.check_inputs(2.5, q, frame(2.5, visible=False)).action is Supervision.HOLD
    assert sup.check_inputs(2.6, q, frame(2.6)).action is Supervision.RUN
    assert sup.check_inputs(2.7, q, frame(2.7, visible=False)).action is Supervision.HOLD
    assert sup.check_inputs(4.6, q, frame(4.6, visible=False)).action is Supervision.HOLD
    assert sup.check_inputs(4.8, q, frame(4.8, visible=False)).action is Supervision.STOP


def _tracked(sup, kin, q, offsets_m, t0=1.0, number0=1):
    """Verdicts on new frames whose tracked tip is the model's tip plus each offset (n, 3)."""
    tip = kin.state(q).p_tip
    return [
        sup.check_inputs(t0 + i * DT, q, frame(t0 + i * DT, number=number0 + i), tip + off)
        for i, off in enumerate(np.asarray(offsets_m))
    ]


def test_a_tracked_tip_that_jumps_away_from_the_model_is_held_then_stopped(setup):
    """A bumped reference body: the marker jumps 10 mm; the robot holds, then the run stops.

    Before, only the first frame was compared with the model: a mid-run jump was followed.
    """
    scene, kin = setup
    q = inside(scene)
    sup = make_supervisor(setup, tracker_loss_stop_s=0.5)
    steady = np.tile([0.0015, -0.0007, 0.0004], (20, 1))  # the model's usual error: believed
    assert all(v.action is Supervision.RUN for v in _tracked(sup, kin, q, steady))
    bumped = steady[:1] + [0.01, 0.0, 0.0]
    held = _tracked(sup, kin, q, np.repeat(bumped, 80, axis=0), t0=2.0, number0=100)
    assert held[0].action is Supervision.HOLD
    assert "jumped 10.00 mm away from the model's tip" in held[0].reason
    assert "supervisor.tip_jump_mm" in held[0].reason
    stop = next(v for v in held if v.action is Supervision.STOP)
    assert held.index(stop) == pytest.approx(0.5 / DT, abs=2)
    assert "jumped 10.00 mm" in stop.reason and "limit 0.5 s" in stop.reason


def test_a_jump_below_the_limit_and_a_slow_drift_are_believed_and_a_return_resumes(setup):
    """4.9 mm of a 5 mm limit runs; a slow drift is followed; the robot runs once the marker is back.

    0.05 mm a frame adds up to 15 mm without a hold (with the drift check off): the offset's
    running mean follows it.
    """
    scene, kin = setup
    q = inside(scene)
    sup = make_supervisor(setup)
    start = np.zeros((5, 3))
    assert all(v.action is Supervision.RUN for v in _tracked(sup, kin, q, start))
    (v,) = _tracked(sup, kin, q, [[0.0049, 0.0, 0.0]], t0=1.1, number0=10)
    assert v.action is Supervision.RUN
    sup = make_supervisor(setup, tip_drift_m=None)
    drift = np.outer(np.arange(300) * 5e-5, [0.0, 0.6, 0.8])
    assert all(v.action is Supervision.RUN for v in _tracked(sup, kin, q, drift))
    last = drift[-1]
    jump, back = _tracked(sup, kin, q, [last + [0.0, 0.0, 0.006], last], t0=4.0, number0=400)
    assert (jump.action, back.action) == (Supervision.HOLD, Supervision.RUN)


@pytest.mark.parametrize("limit_m", [0.004, 0.006])
def test_a_slow_drift_from_the_first_offset_stops_the_run_past_tip_drift(setup, limit_m):
    """A reference body slipping 0.05 mm a frame: no frame jumps, but the run stops past the limit.

    The offset's running mean lags the drift by about (1 - gain) / gain frames: the stop comes
    when the mean, not the last frame, is ``limit_m`` from the first offset.
    """
    scene, kin = setup
    q = inside(scene)
    sup = make_supervisor(setup, tip_drift_m=limit_m)
    first = np.array([0.0012, -0.0004, 0.0003])  # the model's error at the start: believed
    direction = np.array([0.0, 0.6, 0.8])
    settle = DRIFT_REFERENCE_FRAMES  # the reference: the mean of the first frames' offsets
    noise = np.random.default_rng(5).normal(scale=2e-4, size=(settle, 3))
    still = first + noise - noise.mean(axis=0)  # (their mean: the first offset itself)
    steps = np.outer(np.arange(1, 401) * 5e-5, direction)
    verdicts = _tracked(sup, kin, q, np.vstack([still, first + steps]))
    stop = next(i for i, v in enumerate(verdicts) if v.action is not Supervision.RUN)
    assert verdicts[stop].action is Supervision.STOP
    assert "drifted" in verdicts[stop].reason and "supervisor.tip_drift_mm" in verdicts[stop].reason
    assert f"at most {limit_m * 1e3:g} mm" in verdicts[stop].reason
    lag = 9  # frames: (1 - 0.1) / 0.1
    assert stop == pytest.approx(settle + limit_m / 5e-5 + lag, abs=3)
    drifted = float(verdicts[stop].reason.split("drifted ")[1].split(" mm")[0])
    assert limit_m * 1e3 <= drifted <= limit_m * 1e3 + 0.06  # just past it (shown to 0.01 mm)


def test_the_drift_check_needs_neither_the_jump_check_nor_a_first_frame_in_the_model(setup):
    """Drift on, jump off: still judged; a first frame the model cannot place is no reference.

    A cable reading outside the model or a marker without a position raised an AssertionError.
    """
    scene, kin = setup
    q = inside(scene)
    sup = make_supervisor(setup, tip_jump_m=None, tip_drift_m=0.004)
    tip = kin.state(q).p_tip
    assert sup.check_inputs(1.0, q, frame(1.0, number=1), np.full(3, np.nan)) is not None
    bad = q.copy()
    bad[6] = 1.0
    sup.check_inputs(1.0 + DT, bad, frame(1.0 + DT, number=2), tip)
    drift = np.outer(np.arange(400) * 1e-4, [1.0, 0.0, 0.0])
    verdicts = _tracked(sup, kin, q, drift, t0=1.1, number0=3)
    assert any(v.action is Supervision.STOP and "drifted" in v.reason for v in verdicts)


def test_a_poorly_fitted_marker_is_not_believed_held_then_stopped(setup):
    """A 1.5 mm RMS fit error against a 1 mm limit: held as not visible, the mean untouched.

    The tracker's fit error (ToolPose.quality) used to be read and never looked at.
    """
    scene, kin = setup
    q = inside(scene)
    sup = make_supervisor(setup, tracker_loss_stop_s=0.5)
    tip = kin.state(q).p_tip
    assert sup.check_inputs(1.0, q, frame(1.0, number=1), tip).action is Supervision.RUN
    poor = [
        sup.check_inputs(t, q, frame(t, number=n, fit_error_m=0.0015), tip + [0.004, 0.0, 0.0])
        for n, t in enumerate(np.arange(1.01, 1.6, DT), start=2)
    ]
    assert poor[0].action is Supervision.HOLD and not sup.marker_believed
    assert "RMS fit error of 1.5 mm" in poor[0].reason
    assert "supervisor.tracker_max_fit_error_mm" in poor[0].reason
    stop = next(v for v in poor if v.action is Supervision.STOP)
    assert poor.index(stop) == pytest.approx(0.5 / DT, abs=2) and "fit error" in stop.reason
    # A fit at the limit is believed; the poor frames did not move the offset's mean (a 4 mm
    # offset believed would have): the next good frame is judged against the first one.
    sup = make_supervisor(setup, tracker_loss_stop_s=0.5)
    sup.check_inputs(1.0, q, frame(1.0, number=1), tip)
    for n in range(2, 30):  # 4 mm the other way: believed, they would move the mean to it
        poorly = frame(1.0 + n * DT, number=n, fit_error_m=0.002)
        sup.check_inputs(1.0 + n * DT, q, poorly, tip - [0.004, 0.0, 0.0])
    at_limit = frame(1.3, number=40, fit_error_m=0.001)
    assert sup.check_inputs(1.3, q, at_limit, tip + [0.0049, 0, 0]).action is Supervision.RUN
    off = make_supervisor(setup, tracker_max_fit_error_m=None)
    assert off.check_inputs(1.0, q, frame(1.0, fit_error_m=0.05), tip).action is Supervision.RUN


def test_the_jump_check_can_be_switched_off(setup):
    scene, kin = setup
    q = inside(scene)
    sup = make_supervisor(setup, tip_jump_m=None)
    verdicts = _tracked(sup, kin, q, [[0.0, 0.0, 0.0], [0.02, 0.0, 0.0]])
    assert [v.action for v in verdicts] == [Supervision.RUN, Supervision.RUN]


def test_an_implausible_joint_jump_stops_naming_the_joint(setup):
    """Joint 3 jumping 0.5 rad in one period stops the run; a 1 mrad move is plausible."""
    q = inside(setup[0])
    sup = make_supervisor(setup)
    assert sup.check_inputs(0.0, q, None).action is Supervision.RUN
    nudged = q + np.array([1e-3, 0, 0, 0, 0, 0, 0])
    assert sup.check_inputs(DT, nudged, None).action is Supervision.RUN
    jumped = nudged + np.array([0, 0, 0.5, 0, 0, 0, 0])
    v = sup.check_inputs(2 * DT, jumped, None)
    assert v.action is Supervision.STOP
    assert "implausible joint reading: joint 3 moved 0.5 rad" in v.reason


def test_a_joint_reading_faster_than_any_command_stops_even_below_the_rated_speed(setup):
    """The bound is the joints' velocity limit (the fastest the controller moves them).

    Bounded by the rated speed (3.14 rad/s, 38 mrad a period) a 36 mrad glitch on joint 3 passed,
    and the controller planned and checked its step on a false state. A late reading may have
    moved as much farther as it is late.
    """
    q = inside(setup[0])
    limit = next(f for f in setup_fixtures(setup) if isinstance(f, JointVelocityLimits))
    bound = 1.5 * float(limit.upper_speed[2]) * DT  # 3.8 mrad a period
    sup = make_supervisor(setup)
    assert sup.check_inputs(0.0, q, None).action is Supervision.RUN
    moved = q + np.array([0, 0, 0.9 * bound, 0, 0, 0, 0])
    assert sup.check_inputs(DT, moved, None).action is Supervision.RUN
    late = moved + np.array([0, 0, 1.8 * bound, 0, 0, 0, 0])  # two periods later: plausible
    assert sup.check_inputs(3 * DT, late, None).action is Supervision.RUN
    v = sup.check_inputs(4 * DT, late + np.array([0, 0, 0.036, 0, 0, 0, 0]), None)
    assert v.action is Supervision.STOP
    assert "joint 3 moved 0.036 rad in one 8 ms period (at most 0.00377 rad" in v.reason
    assert "supervisor.reading_speed_factor" in v.reason
    off = [f for f in setup_fixtures(setup) if isinstance(f, JointVelocityLimits)]
    off[0].enabled = False  # a disabled limit bounds nothing: the rated speed does
    for rated in (Supervisor(setup[1], [], DT), Supervisor(setup[1], off, DT)):
        rated.check_inputs(0.0, q, None)
        assert rated.check_inputs(DT, q + [0, 0, 0.036, 0, 0, 0, 0], None).action is Supervision.RUN
    rated = Supervisor(setup[1], [], DT)  # no velocity limits: the rated speed bounds it
    rated.check_inputs(0.0, q, None)
    assert rated.check_inputs(DT, q + [0, 0, 0.036, 0, 0, 0, 0], None).action is Supervision.RUN


def test_an_implausible_cable_jump_stops_naming_the_cable(setup):
    """The cable reading jumping 3 mm in one period stops; 50 µm (a fast drive) does not.

    The six joints were checked and the cable was not: a glitch went into the controller.
    """
    q = inside(setup[0])
    sup = make_supervisor(setup)
    assert sup.check_inputs(0.0, q, None).action is Supervision.RUN
    pulled = q + np.array([0, 0, 0, 0, 0, 0, 50e-6])
    assert sup.check_inputs(DT, pulled, None).action is Supervision.RUN
    v = sup.check_inputs(2 * DT, pulled + np.array([0, 0, 0, 0, 0, 0, 0.003]), None)
    assert v.action is Supervision.STOP
    assert "implausible cable reading: it moved 3 mm" in v.reason
    assert "at most 0.12 mm" in v.reason  # 1.5 x 10 mm/s x 8 ms
    slow = make_supervisor(setup, cable_speed_mps=0.001)  # the fixtures' 1 mm/s: still 12 µm
    slow.check_inputs(0.0, q, None)
    v = slow.check_inputs(DT, q + np.array([0, 0, 0, 0, 0, 0, 13e-6]), None)
    assert v.action is Supervision.STOP and "at most 0.012 mm" in v.reason


@pytest.mark.parametrize(
    ("stamp", "fine"),
    [
        (float("nan"), False),
        (float("inf"), False),
        (5.0, False),
        (0.1 + 0.051, False),
        (0.1 + DT / 2, True),
        (0.1 + 0.049, True),
        (0.09, True),
    ],
)
def test_a_tracker_frame_stamped_in_the_future_or_not_finite_stops(setup, stamp, fine):
    """A frame's capture time must be finite and at most 50 ms (or a period) after the tick's start.

    A NaN stamp was never stale (NaN > limit is false), nor was one 5 s in the future. A frame
    read after slow arm and cable reads (9 ms, a period at 125 Hz) is stamped that late: it was
    blamed on the tracker.
    """
    q = inside(setup[0])
    v = make_supervisor(setup).check_inputs(0.1, q, frame(stamp, number=3))
    if fine:
        assert v.action is Supervision.RUN
    else:
        assert v.action is Supervision.STOP
        assert "implausible tracker time stamp: frame 3" in v.reason


# -- steps --------------------------------------------------------------------------------------
def test_check_dq_accepts_a_tiny_feasible_step(setup):
    """A micro-radian step from inside every fixture is sent (the checks are not always-stop)."""
    scene, kin = setup
    q = inside(scene)
    dq = np.array([1e-6, -1e-6, 1e-6, 0.0, 0.0, 1e-6, 1e-6])
    assert make_supervisor(setup).check_dq(kin.state(q), q, dq).action is Supervision.RUN


def test_check_dq_refuses_a_step_beyond_the_velocity_limits(setup):
    """0.01 rad of joint 1 in 8 ms is beyond 10 % of the UR5's speed: refused, naming it."""
    scene, kin = setup
    q = inside(scene)
    dq = np.array([0.01, 0, 0, 0, 0, 0, 0])
    v = make_supervisor(setup).check_dq(kin.state(q), q, dq)
    assert v.action is Supervision.STOP
    assert "velocity limits: variable 1" in v.reason


def test_check_dq_refuses_a_step_beyond_the_position_limits(setup):
    """5 µm more cable at 4.998 mm passes the 5 mm limit: refused; the same step at 2 mm is not."""
    scene, kin = setup
    dq = np.array([0, 0, 0, 0, 0, 0, 5e-6])
    near = inside(scene)
    near[6] = 0.004998
    v = make_supervisor(setup).check_dq(kin.state(near), near, dq)
    assert v.action is Supervision.STOP
    assert "position limits: variable 7" in v.reason
    q = inside(scene)
    assert make_supervisor(setup).check_dq(kin.state(q), q, dq).action is Supervision.RUN


def test_check_dq_refuses_a_step_through_the_wall(setup):
    """2 µm before the wall, moving the CDM base 5 µm back out is refused; 5 µm deeper is not."""
    scene, kin = setup
    axis = scene.entry_axis
    # The home base is 6 mm past the hole and the wall 2 mm: 2 µm of margin remain.
    q = base_shifted(kin, inside(scene), -(0.004 - 2e-6) * axis)
    sup = make_supervisor(setup)
    wall = next(f for f in sup.fixtures if f.name == "wall")
    assert wall.margin(kin.state(q)) == pytest.approx(2e-6, abs=1e-8)
    v = sup.check_dq(kin.state(q), q, base_step(kin, q, -5e-6 * axis))
    assert v.action is Supervision.STOP
    assert "'wall'" in v.reason and "model geometry" in v.reason
    assert sup.check_dq(kin.state(q), q, base_step(kin, q, 5e-6 * axis)).action is Supervision.RUN


def test_check_dq_refuses_a_step_that_moves_the_shaft_off_the_rcm(setup):
    """With the shaft 1.998 mm off p_RCM (2 mm allowed), 5 µm further sideways is refused."""
    scene, kin = setup
    side = np.asarray(scene.T_base_cup)[:3, 0]
    q = base_shifted(kin, inside(scene), 0.001998 * side)
    sup = make_supervisor(setup)
    v = sup.check_dq(kin.state(q), q, base_step(kin, q, 5e-6 * side))
    assert v.action is Supervision.STOP
    assert "'rcm'" in v.reason


def test_check_dq_allows_a_step_back_towards_a_fixture_it_is_outside_of(setup):
    """0.5 mm outside the RCM, a step back towards it is sent; one further out is refused."""
    scene, kin = setup
    side = np.asarray(scene.T_base_cup)[:3, 0]
    q = base_shifted(kin, inside(scene), 0.0025 * side)
    sup = make_supervisor(setup)
    rcm = next(f for f in sup.fixtures if f.name == "rcm")
    assert rcm.margin(kin.state(q)) == pytest.approx(-0.0005, abs=1e-8)
    state = kin.state(q)
    assert sup.check_dq(state, q, base_step(kin, q, -5e-6 * side)).action is Supervision.RUN
    assert sup.check_dq(state, q, base_step(kin, q, 5e-6 * side)).action is Supervision.STOP


class _PythonRows(RawRows):
    """Raw rows without the compiled kernel (a user's subclass): checked by the reference."""

    def rows(self, ctx):
        return super().rows(ctx)


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("kind", [RawRows, _PythonRows])
def test_hard_raw_rows_are_checked_on_the_step(setup, compiled, kind):
    """``dq_1 >= 0`` as hard raw rows: -0.1 mrad is refused naming the rows, +0.1 mrad is sent.

    Raw rows constrain the step, not a state: their margin at a state is a constant, so they
    were never checked (a step breaking them was sent).
    """
    scene, kin = setup
    q = inside(scene)
    rows = kind(np.eye(7)[:1], [0.0], name="user_rows")
    fixtures = [*paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis), rows]
    sup = Supervisor(kin, fixtures, DT, SupervisorSettings(compiled=compiled))
    back = np.array([-1e-4, 0, 0, 0, 0, 0, 0])
    v = sup.check_dq(kin.state(q), q, back)
    assert v.action is Supervision.STOP
    assert "hard rows 'user_rows': row 1" in v.reason
    assert sup.check_dq(kin.state(q), q, -back).action is Supervision.RUN
    # With a servo lag the rows hold on the motion, as the controller plans them: a command
    # forward whose motion goes back (the arm still moving back) is refused.
    move = np.array([-1e-5, 0, 0, 0, 0, 0, 0])
    v = sup.check_dq(kin.state(q), q, -back, move)
    assert v.action is Supervision.STOP and "user_rows" in v.reason


def _far_step(kin: CoupledKinematics, q: np.ndarray) -> np.ndarray:
    """A step within 10 % of the rated joint speeds that moves the tip about 3 mm in 8 ms."""
    vel = JointVelocityLimits.symmetric(kin, cable_speed_mps=0.001, arm_scale=0.1)
    rng = np.random.default_rng(0)
    steps = [rng.choice([-1.0, 1.0], 7) * vel.upper_speed * DT * 0.999 for _ in range(300)]
    p0 = kin.state(q).p_tip
    return max(steps, key=lambda dq: float(np.linalg.norm(kin.state(q + dq).p_tip - p0)))


@pytest.mark.parametrize("compiled", [True, False])
def test_a_step_whose_ends_are_inside_but_its_middle_is_not_is_refused(setup, compiled):
    """A tip half-space the step's curved path leaves between two ends inside it.

    Only the ends were checked: the step was sent. The step is now checked at points at most
    ``step_resolution_m`` apart; with the resolution of the whole step it passes again.
    """
    scene, kin = setup
    q = inside(scene)
    dq = _far_step(kin, q)
    path = np.array([kin.state(q + t * dq).p_tip for t in np.linspace(0.0, 1.0, 41)])
    chord = path[-1] - path[0]
    off = path - path[0] - np.outer(np.linspace(0.0, 1.0, 41), chord)
    off -= np.outer(off @ chord / (chord @ chord), chord)  # away from the chord
    bulge = off[int(np.argmax(np.linalg.norm(off, axis=1)))]
    normal = -bulge / np.linalg.norm(bulge)
    wall = HalfSpace(path[0] - 0.5 * np.linalg.norm(bulge) * normal, normal, name="tip_side")
    assert wall.margin(kin.state(q)) > 1e-6 and wall.margin(kin.state(q + dq)) > 1e-6
    vel = JointVelocityLimits.symmetric(kin, cable_speed_mps=0.001, arm_scale=0.1)
    v = Supervisor(kin, [vel, wall], DT, SupervisorSettings(compiled=compiled)).check_dq(
        kin.state(q), q, dq
    )
    assert v.action is Supervision.STOP
    assert "cross the hard fixture 'tip_side' on its way" in v.reason
    coarse = SupervisorSettings(compiled=compiled, step_resolution_m=1.0)
    assert Supervisor(kin, [vel, wall], DT, coarse).check_dq(kin.state(q), q, dq).action is (
        Supervision.RUN
    )


@pytest.mark.parametrize("compiled", [True, False])
def test_a_step_cannot_carry_the_tip_through_bone_between_two_lobes_of_a_lesion(setup, compiled):
    """A U-shaped cavity, its lobes 1.3 mm apart: one 3 mm step from one lobe into the other.

    Both ends lie 0.8 mm inside the cavity; the middle of the step 0.9 mm inside the bone.
    """
    scene, kin = setup
    q = inside(scene)
    dq = _far_step(kin, q)
    p0, p1 = kin.state(q).p_tip, kin.state(q + dq).p_tip
    length = float(np.linalg.norm(p1 - p0)) * 1e3
    ex = (p1 - p0) / np.linalg.norm(p1 - p0)
    ey = np.cross(ex, [0.0, 0.0, 1.0])
    ey /= np.linalg.norm(ey)
    ez = np.cross(ex, ey)
    outline = [(-1, -1), (1, -1), (1, 2), (length - 1, 2), (length - 1, -1), (length + 1, -1)]
    outline += [(length + 1, 3), (-1, 3)]  # a U in the (x, y) plane, 2 mm thick along z
    n = len(outline)
    vertices = [p0 + 1e-3 * (x * ex + y * ey + z * ez) for z in (-1, 1) for x, y in outline]
    faces = []
    for a, b, c in [(0, 1, 2), (0, 2, 7), (3, 4, 5), (3, 5, 6), (2, 3, 6), (2, 6, 7)]:
        faces += [(c, b, a), (n + a, n + b, n + c)]
    for i in range(n):
        j = (i + 1) % n
        faces += [(i, j, n + j), (i, n + j, n + i)]
    mesh = LesionMesh(np.array(vertices), np.array(faces))
    lesion = LesionFixture(mesh, np.eye(4), cdm=kin.cdm, margin_m=2e-4, sample_fractions=(1.0,))
    middle = lesion.margin(kin.state(q + 0.5 * dq))
    assert lesion.margin(kin.state(q)) > 5e-4 and lesion.margin(kin.state(q + dq)) > 5e-4
    assert middle < -5e-4
    vel = JointVelocityLimits.symmetric(kin, cable_speed_mps=0.001, arm_scale=0.1)
    sup = Supervisor(kin, [vel, lesion], DT, SupervisorSettings(compiled=compiled))
    v = sup.check_dq(kin.state(q), q, dq)
    assert v.action is Supervision.STOP and "on its way" in v.reason and "lesion" in v.reason


def test_a_step_too_long_to_check_is_refused(setup):
    """The same 3 mm step with a 10 µm resolution needs more than MAX_SUBSTEPS parts."""
    scene, kin = setup
    q = inside(scene)
    dq = _far_step(kin, q)
    vel = JointVelocityLimits.symmetric(kin, cable_speed_mps=0.001, arm_scale=0.1)
    for compiled in (True, False):
        fine = SupervisorSettings(compiled=compiled, step_resolution_m=1e-5)
        v = Supervisor(kin, [vel], DT, fine).check_dq(kin.state(q), q, dq)
        assert v.action is Supervision.STOP
        assert f"at most {MAX_SUBSTEPS} x supervisor.step_resolution_mm = 0.64 mm" in v.reason


def test_check_dq_refuses_a_step_that_is_not_finite(setup):
    """A NaN in the step is refused before any fixture is evaluated."""
    scene, kin = setup
    q = inside(scene)
    dq = np.array([0, 0, np.nan, 0, 0, 0, 0])
    v = make_supervisor(setup).check_dq(kin.state(q), q, dq)
    assert v.action is Supervision.STOP
    assert "7 finite values" in v.reason


# -- time ---------------------------------------------------------------------------------------
def test_a_missed_deadline_stops(setup):
    """12 ms of work in an 8 ms period stops the run; 4 ms and exactly 8 ms do not."""
    sup = make_supervisor(setup)
    v = sup.check_deadline(0.012)
    assert v.action is Supervision.STOP
    assert "missed the control deadline" in v.reason and "12.00 ms of a 8.00 ms" in v.reason
    assert sup.check_deadline(0.004).action is Supervision.RUN
    assert sup.check_deadline(DT).action is Supervision.RUN
    assert sup.check_deadline(float("nan")).action is Supervision.STOP


def test_a_controller_holding_longer_than_hold_stop_s_stops_with_its_message(setup):
    """INFEASIBLE holds until hold_stop_s has passed, then stops quoting the controller."""
    scene, kin = setup
    q = inside(scene)
    sup = make_supervisor(setup, hold_stop_s=5.0)
    message = "no step satisfies the hard fixtures together: rcm, axis_cone"
    out = held_step(Status.INFEASIBLE, message, q, kin)
    for t in (0.0, 2.0, 4.99):
        v = sup.check_step(t, q, out)
        assert v.action is Supervision.HOLD
        assert message in v.reason
    v = sup.check_step(5.1, q, out)
    assert v.action is Supervision.STOP
    assert "5.100 s (limit 5 s)" in v.reason and f"infeasible: {message}" in v.reason


def test_a_moving_step_resets_the_hold_timer(setup):
    """A tick that moves in between gives the next hold its full hold_stop_s."""
    scene, kin = setup
    q = inside(scene)
    sup = make_supervisor(setup, hold_stop_s=5.0)
    held = held_step(Status.INFEASIBLE, "no step", q, kin)
    moving = held_step(Status.SOLVED, "", q, kin)
    assert sup.check_step(0.0, q, held).action is Supervision.HOLD
    assert sup.check_step(4.0, q, moving).action is Supervision.RUN
    assert sup.check_step(4.1, q, held).action is Supervision.HOLD
    assert sup.check_step(9.0, q, held).action is Supervision.HOLD
    assert sup.check_step(9.2, q, held).action is Supervision.STOP


def test_holding_for_a_lost_tracker_never_counts_towards_hold_stop_s(setup):
    """TRACKER_LOST holds are the tracker limit's business: no stop from the hold timer."""
    scene, kin = setup
    q = inside(scene)
    sup = make_supervisor(setup, hold_stop_s=1.0)
    out = held_step(Status.TRACKER_LOST, "tip marker not visible: holding still", q, kin)
    assert all(sup.check_step(t, q, out).action is Supervision.HOLD for t in (0.0, 5.0, 10.0))


@pytest.mark.parametrize(
    ("name", "value", "most"),
    [
        ("tracker_max_age_s", 200.0, "1"),
        ("tracker_loss_stop_s", 31.0, "30"),
        ("hold_stop_s", 61, "60"),
    ],
)
def test_a_wait_so_long_that_a_fault_goes_unnoticed_is_refused(name, value, most):
    """A frozen tracker must be caught: 200 (milliseconds meant?) is refused, naming the limit."""
    from tandem.errors import InvalidInputError
    from tandem.runtime.supervisor import SupervisorSettings

    with pytest.raises(InvalidInputError, match=rf"supervisor\.{name} must be at most {most} s"):
        SupervisorSettings(**{name: value})
    SupervisorSettings(**{name: float(most)})  # the limit itself is allowed


def test_the_configuration_refuses_the_same_waits(capsys):
    from tandem.cli.main import main

    code = main(
        [
            "run",
            "--config",
            "examples/sim.toml",
            "--set",
            "supervisor.tracker_max_age_s=200",
            "--check",
        ]
    )
    assert code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "supervisor.tracker_max_age_s = 200" in err and "less than or equal to 1" in err


def moving_step(q: np.ndarray, kin: CoupledKinematics, goal: PathState) -> StepOutput:
    """A solved (moving) step of zero motion towards ``goal``'s current waypoint."""
    result = TickResult(dq=np.zeros(7), status=Status.SOLVED, message="")
    state = kin.state(q)
    return StepOutput(np.zeros(7), goal, TipTracking(), result, state.p_tip, goal.point, state)


def still_path(setup):
    """A supervisor with a 1 s stall limit, the inside pose, and a still step on a 2-point path."""
    scene, kin = setup
    q = inside(scene)
    goal = PathState.start(np.array([[0.0, 0.0, 0.1], [0.0, 0.01, 0.1]]))
    return make_supervisor(setup, stall_stop_s=1.0), q, goal, moving_step(q, kin, goal)


def test_a_path_whose_steps_leave_the_tip_still_stops_after_the_stall_limit(setup):
    """Held short of a waypoint by the fixtures, every tick solved: it sat until the time limit.

    Still for the limit: it stops, naming the waypoint and the limit.
    """
    sup, q, _, still = still_path(setup)
    ticks = int(1.0 / DT)
    for k in range(ticks + 1):  # 1 s of still steps: within the limit
        assert sup.check_step(k * DT, q, still).action is Supervision.RUN, k
    v = sup.check_step((ticks + 1) * DT, q, still)
    assert v.action is Supervision.STOP
    assert "no progress for 1.0" in v.reason and "supervisor.stall_stop_s" in v.reason
    assert "waypoint 1 of 2" in v.reason


@pytest.mark.parametrize("reset", ["motion", "next waypoint", "a hold", "held for its inputs"])
def test_the_stall_count_starts_again(setup, reset):
    """Motion, a new waypoint, a hold, and ticks held for their inputs start the count again.

    Motion of more than 0.1 mm; for the inputs, a marker out of sight: the runner does not call
    check_step, and that time counted towards the stall.
    """
    _, kin = setup
    sup, q, goal, still = still_path(setup)
    ticks = int(1.0 / DT)
    t = 0.0
    for _ in range(ticks):
        assert sup.check_step(t, q, still).action is Supervision.RUN
        t += DT
    if reset == "motion":
        moved = base_shifted(kin, q, np.array([0.0, 0.0, 2e-4]))
        sup.check_step(t, moved, moving_step(moved, kin, goal))
    elif reset == "next waypoint":
        goal = dataclasses.replace(goal, index=1)
        sup.check_step(t, q, moving_step(q, kin, goal))
    elif reset == "a hold":
        sup.check_step(t, q, held_step(Status.INFEASIBLE, "no step", q, kin))
    else:
        t += 10 * DT  # ten ticks held in check_inputs
    t += DT
    for _ in range(ticks - 2):  # (less than the limit since the reset: float sums)
        assert sup.check_step(t, q, moving_step(q, kin, goal)).action is Supervision.RUN
        t += DT


def test_a_goal_without_waypoints_is_not_judged_for_progress(setup):
    """Teleoperation's goals have no waypoints: an operator may hold the tip still."""
    from tandem.teleop.goal import TeleopGoal

    _, kin = setup
    sup, q, _, still = still_path(setup)
    goal = TeleopGoal(np.zeros(3))
    step = dataclasses.replace(still, goal=goal)
    for k in range(int(3.0 / DT)):
        assert sup.check_step(k * DT, q, step).action is Supervision.RUN, k


def test_the_reviewers_path_held_short_by_the_fixtures_stops_for_want_of_progress(tmp_path):
    """A path the workspace check passes, whose second waypoint the fixtures hold 4 mm off."""
    import json
    from pathlib import Path

    from tandem.cli.main import main

    path = tmp_path / "chord.csv"
    path.write_text("x_mm,y_mm,z_mm\n-11.9112,-3.1916,37.9050\n12,3,37.9\n")
    summary = tmp_path / "s.json"
    sim = Path(__file__).resolve().parents[1] / "examples" / "sim.toml"
    assert main(["run", "--config", str(sim), "--path", str(path), "--json", str(summary)]) == 1
    record = json.loads(summary.read_text())
    assert record["status"] == "stopped"
    assert record["stop_reason"].startswith("no progress for 20.0 s (limit 20 s")
    assert record["duration_s"] < 150  # the time limit was 208 s
