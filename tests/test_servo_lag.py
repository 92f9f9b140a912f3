"""The arm's servo lag: a period moves the arm ``(1 - c)·dq + c·qd·dt``, and the fixtures hold there.

A velocity-servoed arm (``speedJ``) still carries part of its old velocity into each period. A
tick that plans only the command ``dq`` can reverse towards safety and still cross a boundary by
the carried motion (found in teleoperation, where the RCM and the cone are pressed at once). With
``ControllerSettings.servo_lag`` every fixture row but the velocity limits' is on the realised
motion; the supervisor checks the same state.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from tandem.control import Controller, ControllerSettings, Status, paper_fixtures
from tandem.fixtures.base import Hardness
from tandem.fixtures.joint_limits import JointVelocityLimits
from tandem.runtime.events import Supervision
from tandem.runtime.supervisor import Supervisor, SupervisorSettings
from tandem.sim.devices import ArmSimParameters, SimulatedArm

DT = 0.008
LAG = SimulatedArm(np.zeros(6), ArmSimParameters()).servo_lag


def _realised(dq: np.ndarray, qd: np.ndarray, c: float) -> np.ndarray:
    move = dq.copy()
    move[:6] = (1.0 - c) * dq[:6] + c * DT * qd
    return move


def _worst_crossing(kin, fixtures, q, move) -> float:
    """The largest amount by which a hard fixture's margin goes below min(before, 0)."""
    st0, st1 = kin.state(q), kin.state(q + move)
    worst = 0.0
    for f in fixtures:
        if f.hardness is not Hardness.HARD or isinstance(f, JointVelocityLimits):
            continue
        worst = max(worst, min(f.margin(st0), 0.0) - f.margin(st1))
    return worst


def _states_at_the_rcm(scene, kin, rng, n):
    """Joint states with the shaft near the RCM's edge, and velocities that carry it outwards."""
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    rcm = next(f for f in fixtures if f.name == "rcm")
    speed = next(f for f in fixtures if isinstance(f, JointVelocityLimits)).upper_speed[:6]
    out = []
    while len(out) < n:
        q = np.array(scene.q_home, dtype=float)
        q[:6] += rng.normal(scale=3e-3, size=6)
        q[6] = rng.uniform(0.0, 0.004)
        st = kin.state(q)
        if not 0.0 < rcm.margin(st) < 2e-4:
            continue
        # The velocity that moves the shaft fastest away from the RCM centre, scaled to the limits.
        grad = np.array(
            [(rcm.margin(kin.state(q + e)) - rcm.margin(st)) / 1e-7 for e in np.eye(7)[:6] * 1e-7]
        )
        qd = -grad / np.max(np.abs(grad / speed)) * rng.uniform(0.3, 0.9)
        out.append((q, qd))
    return fixtures, out


def test_the_realised_motion_keeps_every_hard_fixture(scene, kin):
    """With the lag planned for, the arm's actual motion crosses no boundary; without, it does."""
    rng = np.random.default_rng(3)
    fixtures, cases = _states_at_the_rcm(scene, kin, rng, 60)
    aware = Controller(kin, fixtures, ControllerSettings(servo_lag=LAG))
    naive = Controller(kin, fixtures, ControllerSettings())
    crossed_naive = 0
    moved = 0
    for q, qd in cases:
        target = -0.0005 * DT * kin.state(q).axis  # pull back along the shaft: a reversal
        st = kin.state(q)
        r = aware.solve(st, target, dt=DT, arm_velocity=qd)
        if r.status.moves:
            moved += 1
            assert _worst_crossing(kin, fixtures, q, _realised(r.dq, qd, LAG)) <= 1e-9
        r0 = naive.solve(st, target, dt=DT)
        if r0.status.moves and _worst_crossing(kin, fixtures, q, _realised(r0.dq, qd, LAG)) > 1e-9:
            crossed_naive += 1
    assert moved >= 40
    assert crossed_naive >= 10  # the case matters: planning the command alone crosses


def test_the_supervisor_refuses_a_command_whose_motion_crosses(scene, kin):
    """A step safe at ``q + dq`` is refused when the carried motion takes the arm out."""
    rng = np.random.default_rng(4)
    fixtures, cases = _states_at_the_rcm(scene, kin, rng, 20)
    lagged = Supervisor(kin, fixtures, DT, SupervisorSettings(servo_lag=LAG))
    plain = Supervisor(kin, fixtures, DT, SupervisorSettings())
    naive = Controller(kin, fixtures, ControllerSettings())
    refused = 0
    for q, qd in cases:
        st = kin.state(q)
        r = naive.solve(st, -0.0005 * DT * st.axis, dt=DT)
        if not r.status.moves:
            continue
        assert plain.check_dq(st, q, r.dq).action.value == "run"
        crosses = _worst_crossing(kin, fixtures, q, _realised(r.dq, qd, LAG)) > 1e-9
        verdict = lagged.check_dq(st, q, r.dq, _realised(r.dq, qd, LAG))
        assert (verdict.action.value == "stop") == crosses, verdict.reason
        refused += crosses
    assert refused >= 3


@pytest.mark.parametrize("lag", [-0.1, 0.5, float("nan")])
def test_a_lag_outside_zero_to_one_is_refused(lag):
    with pytest.raises(Exception, match="servo_lag"):
        ControllerSettings(servo_lag=lag)
    with pytest.raises(Exception, match="servo_lag"):
        SupervisorSettings(servo_lag=lag)


def test_a_bad_arm_velocity_holds_with_a_clear_reason(scene, kin):
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    ctrl = Controller(kin, fixtures, ControllerSettings(servo_lag=LAG))
    st = kin.state(np.array(scene.q_home, dtype=float))
    r = ctrl.solve(st, np.zeros(3), dt=DT, arm_velocity=np.full(6, np.nan))
    assert r.status is Status.INVALID_INPUT and "arm_velocity" in r.message


class _Truth:
    """Every tick: the verdict, what was commanded, the true joints, cable and arm velocity.

    The true state is the tick's start: joints and cable (7,), the arm's velocity (6,).
    """

    def __init__(self, world) -> None:
        self.world = world
        self.ticks: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]] = []

    def on_start(self, context) -> None:
        del context

    def on_tick(self, tick) -> None:
        world = self.world
        verdict = tick.verdict.action.value
        self.ticks.append((verdict, tick.dq_sent, world.true_q(), world.arm.qd.copy()))

    def on_end(self, outcome) -> None:
        del outcome


def test_a_tick_that_holds_leaves_the_lagging_arm_where_it_was(scene):
    """Holding brakes the arm: the true arm ends the period where it began, not ``c·qd·dt`` on.

    The tip marker drops out of sight mid-path, at the tip's speed, and the controller holds. A
    zero command would let the arm coast on by the lag's share of its last velocity (the
    previous step's plan, ending at a boundary, does not cover that).
    """
    from tandem.kinematics import default_cdm
    from tandem.sim.experiment import ExperimentSettings, build_trial
    from tandem.sim.faults import FaultSchedule
    from tandem.sim.paths import paper_path
    from tandem.sim.world import SimDeviceSettings

    dropout = FaultSchedule(tracker_dropout_at_s=6.0, tracker_dropout_s=0.5)
    cfg = ExperimentSettings(time_limit_s=8.0, devices=SimDeviceSettings(faults=dropout))
    trial = build_trial(paper_path("paper1", default_cdm()), seed=2, scene=scene, settings=cfg)
    truth = _Truth(trial.world)
    trial.runner.observers.append(truth)
    trial.runner.run()
    lag = trial.world.arm.servo_lag
    assert trial.runner.supervisor.settings.servo_lag == lag > 0.2
    held = 0
    for (action, dq, q0, qd0), (_, _, q1, _) in itertools.pairwise(truth.ticks):
        if action != "hold":
            continue
        coast = lag * DT * np.abs(qd0).max()  # what a zero command would have let it move
        if coast < 1e-7:
            continue  # at rest already (the approach's first ticks)
        held += 1
        assert np.abs(q1[:6] - q0[:6]).max() <= 1e-9 * coast, (q1 - q0, coast)
        # The brake is the command that cancels the coast, within the speeds the arm had.
        assert np.allclose(dq[:6], -lag / (1.0 - lag) * DT * qd0, rtol=1e-12, atol=0.0)
        assert dq[6] == 0.0
    assert held >= 3, held  # the case occurs: holds while the arm moves (6 here)


def test_the_hold_step_cancels_the_coast_and_falls_back_to_zero(scene, kin):
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    lagged = Supervisor(kin, fixtures, DT, SupervisorSettings(servo_lag=LAG))
    plain = Supervisor(kin, fixtures, DT, SupervisorSettings())
    speed = next(f for f in fixtures if isinstance(f, JointVelocityLimits)).upper_speed[:6]
    rng = np.random.default_rng(5)
    q = np.array(scene.q_home, dtype=float)
    st = kin.state(q)
    for _ in range(50):
        qd = rng.uniform(-1.0, 1.0, 6) * speed
        hold = lagged.hold_step(qd)
        assert np.allclose(_realised(hold, qd, LAG), 0.0, atol=1e-18)
        verdict = lagged.check_dq(st, q, hold, _realised(hold, qd, LAG))
        assert verdict.action is Supervision.RUN, verdict.reason
        assert not plain.hold_step(qd).any()  # an arm without a lag: zero
    assert not lagged.hold_step(None).any()
    assert not lagged.hold_step(np.full(6, np.nan)).any()
    # A measured velocity a reading may show (up to 1.5 times the limits) is braked; one beyond
    # it is not a velocity this arm can have, and nothing is built from it: zero, as before.
    factor = lagged.settings.reading_speed_factor
    assert lagged.hold_step(0.99 * factor * speed).any()
    assert not lagged.hold_step(1.01 * factor * speed).any()
    one_fast = 0.5 * speed
    one_fast[2] = -1.01 * factor * speed[2]
    assert not lagged.hold_step(one_fast).any()


@pytest.mark.filterwarnings(
    "ignore::tandem.fixtures.lesion.UnkeptBodyWarning"
)  # (said, not judged)
def test_a_hold_right_after_pressing_a_boundary_takes_none_of_its_true_margin(
    tmp_path, monkeypatch
):
    """No "no safe step" hold right after a pressed boundary lowers a true margin.

    Fast teleoperation into the lesion's wall, with holds put right after ticks that pressed a
    fixture: on the true setup no hold lowers the RCM's, the cone's or the wall's margin, where
    the coast of a zero command would have (the case occurs).
    """
    import tandem.runtime.runner as runner_module
    from tandem.config.loading import load_config
    from tandem.control.result import TickResult
    from tandem.kinematics.coupled import CoupledState
    from tandem.teleop.inputs import open_input
    from tandem.teleop.session import TeleopSession, input_settings

    rng = np.random.default_rng(7)
    original = runner_module.control_step
    seen = {"pressed": False, "left": 0, "held": 0}

    def pressed_then_held(*args, **kwargs):
        out = original(*args, **kwargs)
        pressed = out.status.moves and bool(out.result.active)
        if seen["left"] or (seen["pressed"] and out.status.moves and rng.random() < 0.3):
            seen["left"] = seen["left"] - 1 if seen["left"] else int(rng.integers(0, 3))
            seen["held"] += 1
            hold = TickResult.hold(Status.INFEASIBLE, "injected: no safe step")
            out = dataclasses.replace(out, dq=np.zeros(7), result=hold)
            pressed = False
        seen["pressed"] = pressed
        return out

    monkeypatch.setattr(runner_module, "control_step", pressed_then_held)
    script = tmp_path / "fast.csv"
    script.write_text("t_s,vx_mm_s,vy_mm_s,vz_mm_s\n0,20,0,0\n2,0,20,0\n4,0,0,20\n6,0,0,0\n")
    cfg = load_config(None, ['teleop.lesion="synthetic"', "teleop.max_speed_mm_s=20"])
    spec = f"script:{script}"
    session = TeleopSession.open_teleop(cfg, open_input(spec, **input_settings(spec, cfg)))
    world, scorer = session.trial.world, session.trial.scorer
    judged = [f for f in scorer.judged if f.name in ("rcm", "axis_cone", "wall")]
    truth = _Truth(world)
    try:
        summary = session.run(observers=[truth])
    finally:
        session.close()
    assert summary["constraint_violations"] == 0
    assert seen["held"] >= 20, seen

    def margins(q: np.ndarray) -> dict[str, float]:
        state = CoupledState.build(world.kin_true, q)
        return {f.name: f.margin(state) for f in judged}

    lag = world.arm.servo_lag
    coast_would_take = 0
    for (action, _, q0, qd0), (_, _, q1, _) in itertools.pairwise(truth.ticks):
        if action != "hold":
            continue
        before, after = margins(q0), margins(q1)
        for name, margin in before.items():
            assert after[name] >= margin - 1e-12, (name, margin, after[name])
        coasted = q0.copy()
        coasted[:6] += lag * DT * qd0  # where a zero command would have left the arm
        coasted_margins = margins(coasted)
        coast_would_take += any(coasted_margins[n] < before[n] - 1e-6 for n in before)
    assert coast_would_take >= 5, coast_would_take
