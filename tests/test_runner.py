"""The runner end to end on simulated devices, through the code path that drives real hardware."""

from __future__ import annotations

import dataclasses
import io
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from rich.console import Console

from tandem.cli.main import main
from tandem.hardware import DeviceError, DeviceFault
from tandem.io.runlog import RunLog
from tandem.kinematics import default_cdm
from tandem.runtime.events import RunStatus
from tandem.runtime.runner import Devices
from tandem.sim.experiment import ExperimentSettings, build_trial, run_trial
from tandem.sim.faults import FaultSchedule
from tandem.sim.paths import load_path_csv, paper_path, save_path_csv
from tandem.sim.world import SimDeviceSettings

ROOT = Path(__file__).resolve().parents[1]
SIM_TOML = ROOT / "examples" / "sim.toml"
DQ_COLUMNS = [*(f"dq{i}_rad" for i in range(1, 7)), "dcable_mm"]
Q_COLUMNS = [*(f"q{i}_rad" for i in range(1, 7)), "cable_mm"]
FAULT_AT_S = 1.5


def assert_held_still(during: pd.DataFrame) -> None:
    """Ticks that held: the arm stays put; all it is sent is the brake on its lagging servo.

    The brake (``Supervisor.hold_step``) cancels the coast of the servo's last velocity, and
    leaves it about -0.3 times as fast (the simulated servo), so each tick's is smaller.
    """
    assert (during["dcable_mm"] == 0.0).all()
    brakes = during[DQ_COLUMNS[:6]].abs().to_numpy()
    assert (brakes[1:] <= 0.35 * brakes[:-1] + 1e-300).all()
    count = 2.0 * np.pi / 2**20  # the simulated encoders' resolution
    assert (np.ptp(during[Q_COLUMNS[:6]].to_numpy(), axis=0) <= 2.0 * count).all()
    assert np.ptp(during["cable_mm"].to_numpy()) == 0.0


@pytest.fixture(scope="module")
def short_path(tmp_path_factory) -> Path:
    """The first 8 waypoints of paper2 as a path file (about 8 s simulated, 0.5 s of wall time)."""
    f = tmp_path_factory.mktemp("paths") / "short.csv"
    save_path_csv(f, paper_path("paper2", default_cdm())[:8])
    return f


def run(tmp_path: Path, path: Path, *sets: str) -> tuple[int, dict, Path]:
    """``tandem run --config examples/sim.toml`` in-process; (exit status, JSON summary, run dir)."""
    summary, out = tmp_path / "summary.json", tmp_path / "out"
    argv = ["run", "--config", str(SIM_TOML), "--set", f"run.path={json.dumps(str(path))}"]
    for s in sets:
        argv += ["--set", s]
    argv += ["--json", str(summary), "--out", str(out)]
    code = main(argv, console=Console(file=io.StringIO()))
    return code, json.loads(summary.read_text()), out / f"run-{path.stem}"


def test_a_short_path_completes_with_the_documented_summary(tmp_path, short_path):
    """Exit 0; the JSON has every documented key; the run directory reads back and agrees."""
    code, s, run_dir = run(tmp_path, short_path)
    assert code == 0
    assert s["status"] == "completed"
    assert s["stop_reason"] == ""
    assert s["waypoints_reached"] == s["waypoints_total"] == 8
    assert s["constraint_violations"] == 0
    assert isinstance(s["duration_s"], float) and 3.0 < s["duration_s"] < 30.0
    assert 0.0 < s["mean_error_mm"] <= s["max_error_mm"] < 3.0
    log = RunLog.read(run_dir)
    assert log.meta["status"] == "completed" and log.meta["stop_reason"] == ""
    assert log.meta["results"]["waypoints_reached"] == 8
    table = pd.read_csv(run_dir / "ticks.csv")
    assert len(table) == len(log) == s["ticks"]
    assert table["status"].iloc[-1] == "path_complete"
    # The run's duration ends at its last row (it was the time scored from the first waypoint,
    # 0.09 s short); the scored time is traversal_s.
    assert s["duration_s"] == pytest.approx(table["time_s"].iloc[-1], abs=1e-3)
    assert 0.0 < s["traversal_s"] < s["duration_s"]
    assert table["goal_index"].iloc[-1] == 8


def test_tandem_run_and_run_trial_give_identical_errors(tmp_path, short_path):
    """The same seed through `tandem run` and through the experiment's run_trial: same errors."""
    code, s, run_dir = run(tmp_path, short_path, "run.seed=5")
    assert code == 0
    waypoints = load_path_csv(short_path)  # as `tandem run` reads it (rounded in the file)
    r = run_trial("short", waypoints, seed=5)
    expected = r.summary()
    assert s["mean_error_mm"] == expected["mean_error_mm"]
    assert s["max_error_mm"] == expected["max_error_mm"]
    assert s["tracker_samples"] == expected["tracker_samples"]
    _, _, logged_mm = RunLog.read(run_dir).tracked_errors()
    np.testing.assert_allclose(logged_mm, r.errors_m * 1e3, atol=1e-5)
    other = run_trial("short", waypoints, seed=6).summary()
    assert other["mean_error_mm"] != s["mean_error_mm"]  # the seed matters


STOPPING_FAULTS = [
    # A frozen tracker's newest frame was captured up to a frame period (and the latency) before.
    pytest.param(["faults.tracker_freeze_at_s=1.5"], "tracker data stale", 0.15, id="freeze"),
    pytest.param(
        ["faults.tracker_dropout_at_s=1.5", "faults.tracker_dropout_s=3.0"],
        "tip marker not visible for",
        2.0,
        id="long_dropout",
    ),
    pytest.param(["faults.arm_error_at_s=1.5"], "sim_arm: protective_stop", 0.0, id="arm_error"),
    pytest.param(["faults.cable_error_at_s=1.5"], "sim_cable: drive_fault", 0.0, id="cable"),
    pytest.param(
        ["faults.deadline_overrun_at_s=1.5"], "missed the control deadline", 0.0, id="deadline"
    ),
    pytest.param(
        ["faults.encoder_glitch_at_s=1.5"],
        "implausible joint reading: joint 3",
        0.0,
        id="encoder_glitch",
    ),
    # A bumped reference body: held from the first shifted frame, stopped after the loss limit.
    pytest.param(
        ["faults.tracker_jump_at_s=1.5"],
        "the tracked tip jumped 10.",
        2.0,
        id="tracker_jump",
    ),
]


@pytest.mark.parametrize(("sets", "reason", "delay_s"), STOPPING_FAULTS)
def test_an_injected_fault_stops_the_run_cleanly(tmp_path, short_path, sets, reason, delay_s):
    """Status stopped naming the fault, exit 1, zero violations, a log ending in a zero stop."""
    code, s, run_dir = run(tmp_path, short_path, *sets)
    assert code == 1
    assert s["status"] == "stopped"
    assert reason in s["stop_reason"]
    assert s["constraint_violations"] == 0
    assert s["waypoints_reached"] < s["waypoints_total"]
    log = RunLog.read(run_dir)
    assert log.meta["status"] == "stopped"
    assert log.meta["stop_reason"] == s["stop_reason"]
    table = pd.read_csv(run_dir / "ticks.csv")
    last = table.iloc[-1]
    assert last["supervision"] == "stop"
    assert (last[DQ_COLUMNS] == 0.0).all()
    # The fault stopped it: the run went on until the fault (and its detection delay), no longer.
    assert FAULT_AT_S + delay_s <= last["time_s"] <= FAULT_AT_S + delay_s + 0.1
    assert (table["supervision"].iloc[:-1] != "stop").all()
    # The log's statuses are the summary's: a closing row (a device's error, a deadline) is
    # "stopped" with no solve; it copied the last tick's status and solve (a review).
    counted = table["status"].value_counts().to_dict()
    if last["status"] == "stopped":
        assert last["iterations"] == 0 and counted.pop("stopped") == 1
    assert counted == s["statuses"]


@pytest.mark.parametrize("jacobian", ["static", "adaptive"])
def test_a_reflection_is_held_through_and_never_reaches_the_controller(
    tmp_path, short_path, jacobian
):
    """0.3 s of a marker 10 mm off: held still, the controller sees the marker as out of sight.

    The supervisor held, but the controller took the jumped marker in: its tracking offset, its
    tip filter and its waypoints moved on a tip 10 mm away (status "solved" while held).
    """
    sets = ["faults.tracker_jump_at_s=1.5", "faults.tracker_jump_s=0.3"]
    code, s, run_dir = run(tmp_path, short_path, *sets, f"controller.jacobian='{jacobian}'")
    assert code == 0 and s["status"] == "completed", s["stop_reason"]
    assert s["constraint_violations"] == 0
    table = pd.read_csv(run_dir / "ticks.csv")
    during = table[(table["time_s"] > 1.56) & (table["time_s"] < 1.78)]
    assert len(during) > 20
    assert (during["supervision"] == "hold").all()
    assert (during["status"] == "tracker_lost").all()
    assert_held_still(during)
    assert during["goal_index"].nunique() == 1  # no waypoint passed on the jumped tip
    # meta.json says why it held, and when (ticks.csv says only tracker_lost / hold).
    holds = RunLog.read(run_dir).meta["holds"]
    jumped = [h for h in holds if "the tracked tip jumped" in h["reason"]]
    assert jumped and all(h["supervision"] == "hold" for h in jumped)
    assert 1.5 <= jumped[0]["from_s"] < 1.56 and 1.78 < jumped[-1]["to_s"] <= 1.85
    assert sum(h["ticks"] for h in holds) == int((table["supervision"] != "run").sum())


def test_a_dropout_shorter_than_the_hold_limit_holds_then_completes(tmp_path, short_path):
    """0.8 s out of sight (limit 2 s): held still meanwhile (tracker_lost), then completed."""
    code, s, run_dir = run(
        tmp_path, short_path, "faults.tracker_dropout_at_s=1.5", "faults.tracker_dropout_s=0.8"
    )
    assert code == 0
    assert s["status"] == "completed" and s["waypoints_reached"] == 8
    assert s["constraint_violations"] == 0
    table = pd.read_csv(run_dir / "ticks.csv")
    during = table[(table["time_s"] > 1.6) & (table["time_s"] < 2.3)]
    assert (during["status"] == "tracker_lost").all()
    assert (during["supervision"] == "hold").all()
    assert_held_still(during)
    assert len(during) > 80  # 0.7 s at 125 Hz
    after = table[table["time_s"] > 2.5]
    assert (after["supervision"] == "run").any()


class Recording:
    """A device proxy that records every call: (device, method, arguments, raised, result)."""

    def __init__(self, device, calls: list) -> None:
        self._device = device
        self._calls = calls
        self.name = device.name

    def __getattr__(self, attr):
        target = getattr(self._device, attr)

        def call(*args):
            try:
                result = target(*args)
            except DeviceError:
                self._calls.append((self.name, attr, args, True, None))
                raise
            self._calls.append((self.name, attr, args, False, result))
            return result

        return call


@pytest.mark.parametrize(
    ("fault", "failed"), [("arm_error_at_s", "sim_arm"), ("cable_error_at_s", "sim_cable")]
)
def test_after_a_device_error_the_failed_device_gets_no_command_and_the_others_stop(fault, failed):
    """No command reaches the failed device; the others are only held still, then stopped."""
    settings = ExperimentSettings(devices=SimDeviceSettings(faults=FaultSchedule(**{fault: 1.0})))
    trial = build_trial(paper_path("paper2", default_cdm())[:8], seed=0, settings=settings)
    world = trial.world
    calls: list = []
    arm, cable, tracker = (Recording(d, calls) for d in (world.arm, world.cable, world.tracker))
    trial.runner.devices = Devices(arm, cable, tracker, world)
    outcome = trial.runner.run()
    assert outcome.status is RunStatus.STOPPED
    assert outcome.stop_reason.startswith(f"device error: {failed}:")
    first_error = next(i for i, c in enumerate(calls) if c[3])
    assert calls[first_error][0] == failed
    assert any(c[1].startswith("command_") for c in calls[:first_error])  # it was moving before
    after = calls[first_error + 1 :]
    assert not [c for c in after if c[0] == failed and c[1].startswith("command_")]
    readings = [c[4] for c in calls[:first_error] if c[:2] == ("sim_cable", "read")]
    last_cable = readings[-1].length_m
    for _, method, args, raised, _ in after:
        assert not raised
        if method == "command_velocity":
            assert np.array_equal(args[0], np.zeros(6))
        if method == "command_length":
            assert args[0] == pytest.approx(last_cable, abs=1e-7)
    stopped = {c[0] for c in after if c[1] == "stop"}
    assert stopped == {"sim_arm", "sim_cable", "sim_tracker"}
    for device in ("sim_arm", "sim_cable", "sim_tracker"):
        own = [c[1] for c in after if c[0] == device]
        if own:
            assert own[-1] == "stop"  # nothing after its stop
    for _ in range(5):  # the simulated arm comes to rest once stopped
        world.begin()
    assert world.arm.qd == pytest.approx(np.zeros(6), abs=1e-9)


@pytest.mark.parametrize("method", ["begin", "end"])
def test_a_pacer_that_fails_stops_the_run_as_a_device_error(method, monkeypatch):
    """A pacer on the arm's clock (ur_rtde's initPeriod/waitPeriod) that fails: a device error.

    Before, it was an internal error with a traceback.
    """
    trial = build_trial(paper_path("paper2", default_cdm())[:8], seed=0)
    world = trial.world
    calls = {"n": 0}
    real = getattr(world, method)

    def failing():
        calls["n"] += 1
        if calls["n"] == 50:
            raise DeviceError("ur_rtde", DeviceFault.DISCONNECTED, "the UR's period clock failed")
        return real()

    monkeypatch.setattr(world, method, failing)
    outcome = trial.runner.run()
    assert outcome.status is RunStatus.STOPPED and outcome.error is None
    assert (
        outcome.stop_reason == "device error: ur_rtde: disconnected: the UR's period clock failed"
    )
    assert world.arm._stopped and world.cable._stopped  # every device stopped


class _GlitchingCable(Recording):
    """The cable proxy, whose ``at``-th reading is ``offset_m`` off (a glitch on the bus)."""

    def __init__(self, device, calls: list, at: int, offset_m: float) -> None:
        super().__init__(device, calls)
        self._reads, self._at, self._offset = 0, at, offset_m

    def read(self):
        reading = self._device.read()
        self._reads += 1
        if self._reads == self._at:
            reading = dataclasses.replace(reading, length_m=reading.length_m + self._offset)
        self._calls.append((self.name, "read", (), False, reading))
        return reading


def test_an_implausible_reading_stops_without_a_new_set_point_from_it():
    """The glitched length stops the run; no cable length is sent after it, only the halt."""
    trial = build_trial(paper_path("paper2", default_cdm())[:8], seed=0)
    world = trial.world
    calls: list = []
    arm, tracker = (Recording(d, calls) for d in (world.arm, world.tracker))
    cable = _GlitchingCable(world.cable, calls, at=150, offset_m=3e-3)
    trial.runner.devices = Devices(arm, cable, tracker, world)
    outcome = trial.runner.run()
    assert outcome.status is RunStatus.STOPPED
    assert outcome.stop_reason.startswith("implausible cable reading")
    reads = [i for i, c in enumerate(calls) if c[:2] == ("sim_cable", "read")]
    glitch = reads[149]
    assert any(c[1] == "command_length" for c in calls[:glitch])  # it was moving before
    after = calls[glitch + 1 :]
    assert [c[1] for c in after if c[0] == "sim_cable"] == ["stop", "stop"]  # held, then stopped
    for c in after:
        if c[1] == "command_velocity":
            assert np.array_equal(c[2][0], np.zeros(6))


class _FailingObserver:
    """An observer with a bug: it raises on tick ``at`` (after that tick's commands were sent)."""

    def __init__(self, at: int) -> None:
        self.at, self.seen = at, 0

    def on_start(self, context: object) -> None:
        pass

    def on_tick(self, tick: object) -> None:
        self.seen += 1
        if self.seen == self.at:
            raise RuntimeError("observer bug")

    def on_end(self, outcome: object) -> None:
        pass


def test_an_internal_error_holds_every_device_still_then_stops_it():
    """A bug mid-run: the last velocity command is zero before every device is stopped."""
    trial = build_trial(paper_path("paper2", default_cdm())[:8], seed=0)
    world = trial.world
    calls: list = []
    arm, cable, tracker = (Recording(d, calls) for d in (world.arm, world.cable, world.tracker))
    trial.runner.devices = Devices(arm, cable, tracker, world)
    trial.runner.observers.append(_FailingObserver(at=200))
    outcome = trial.runner.run()
    assert outcome.status is RunStatus.STOPPED
    assert outcome.stop_reason == "internal error: RuntimeError: observer bug"
    velocities = [c[2][0] for c in calls if c[:2] == ("sim_arm", "command_velocity")]
    assert len(velocities) > 150 and np.any(velocities[-2] != 0.0)  # it was moving ...
    assert np.array_equal(velocities[-1], np.zeros(6))  # ... and was held still
    own = [c[1] for c in calls if c[0] == "sim_arm"]
    assert own[-1] == "stop" and own[-2] == "command_velocity"
    assert {c[0] for c in calls if c[1] == "stop"} == {"sim_arm", "sim_cable", "sim_tracker"}


def _start(tmp_path: Path) -> tuple[subprocess.Popen, Path, Path]:
    summary, out = tmp_path / "summary.json", tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tandem.cli.main", "run", "--config", str(SIM_TOML)]
        + ["--json", str(summary), "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return proc, summary, out / "run-paper2"


def _wait_for_rows(proc: subprocess.Popen, ticks: Path, rows: int, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if ticks.is_file() and ticks.read_text().count("\n") > rows:
            return
        if proc.poll() is not None:
            pytest.fail(f"tandem run ended before the signal: {proc.communicate()}")
        time.sleep(0.02)
    proc.kill()
    pytest.fail("ticks.csv did not grow in time")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_interrupts_the_run_cleanly(tmp_path, sig):
    """Exit 130, JSON status interrupted, the log closed as interrupted, no traceback."""
    proc, summary, run_dir = _start(tmp_path)  # paper2: about 9 s of wall time
    try:
        _wait_for_rows(proc, run_dir / "ticks.csv", 200)
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    s = json.loads(summary.read_text())
    assert s["status"] == "interrupted"
    assert s["stop_reason"] == f"{sig.name} received"
    assert s["waypoints_reached"] < s["waypoints_total"] == 66
    assert s["constraint_violations"] == 0
    log = RunLog.read(run_dir)
    assert log.meta["status"] == "interrupted" and "ended" in log.meta
    table = pd.read_csv(run_dir / "ticks.csv")
    assert len(table) == len(log) == s["ticks"] > 200
    # The last row is the stop: nothing sent (the log's last row said "run" before).
    last = table.iloc[-1]
    assert last["supervision"] == "stop", last.to_dict()
    assert all(last[f"dq{j}_rad"] == 0.0 for j in range(1, 7)) and last["dcable_mm"] == 0.0


def test_a_second_signal_ends_a_wait_that_cannot_look_at_the_stop_request():
    """A connect that hangs: the first Ctrl-C only asks, the second raises KeyboardInterrupt.

    Outside ``escalating`` (the run loop) a second signal still only sets the flag.
    """
    import os
    import signal as sig

    from tandem.runtime import signals

    with signals.catching():
        os.kill(os.getpid(), sig.SIGINT)
        os.kill(os.getpid(), sig.SIGINT)  # not escalating: a flag, twice
        assert signals.requested() == "SIGINT"

    def connect_that_hangs() -> None:
        with signals.escalating():
            os.kill(os.getpid(), sig.SIGINT)
            assert signals.requested() == "SIGINT"
            os.kill(os.getpid(), sig.SIGINT)
            for _ in range(1000):  # (the handler runs between bytecodes)
                pass

    with signals.catching(), pytest.raises(KeyboardInterrupt, match="received twice"):
        connect_that_hangs()


def test_a_fault_scheduled_after_the_run_ended_is_warned_about(tmp_path, short_path, capsys):
    """``faults.arm_error_at_s = 1000`` on a run of seconds: "completed", exit 0, and nothing said."""
    import warnings

    from tandem.sim.faults import FaultNotReachedWarning

    with warnings.catch_warnings():
        warnings.simplefilter("always", FaultNotReachedWarning)  # (printed by the command)
        code, s, _ = run(tmp_path, short_path, "faults.arm_error_at_s=1000")
        err = " ".join(capsys.readouterr().err.split())
        assert code == 0 and s["status"] == "completed"
        assert "warning: faults.arm_error_at_s = 1000 s: the run ended at" in err
        assert "never fired" in err
        (tmp_path / "early").mkdir()
        run(tmp_path / "early", short_path, "faults.tracker_dropout_at_s=1.0")
        assert "never fired" not in capsys.readouterr().err


def test_tandem_experiment_warns_of_a_fault_its_trials_ended_before(tmp_path, short_path, capsys):
    """``tandem run`` warned of it; ``tandem experiment`` said nothing (a review)."""
    import warnings

    from tandem.sim.faults import FaultNotReachedWarning

    argv = ["experiment", "--path", str(short_path), "--trials", "2", "--jobs", "1"]
    argv += ["--no-figures", "--set", "faults.arm_error_at_s=1000"]
    with warnings.catch_warnings():
        warnings.simplefilter("always", FaultNotReachedWarning)  # (printed by the command)
        assert main(argv, console=Console(file=io.StringIO())) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert "warning: faults.arm_error_at_s = 1000 s: 2 of 2 trials ended before it" in err
    assert err.count("never fired") == 1  # once for the campaign, not once a trial


def test_the_experiments_t_test_leaves_out_the_trials_that_did_not_complete(tmp_path, short_path):
    """It pooled a stopped trial's errors, where tandem report's left it out (a review)."""
    summary = tmp_path / "s.json"
    argv = ["experiment", "--path", str(short_path), "--trials", "2", "--jobs", "1"]
    argv += ["--no-figures", "--json", str(summary), "--set", "faults.arm_error_at_s=3"]
    console = Console(file=io.StringIO(), width=300)
    assert main(argv, console=console) == 1
    assert "(2 trial(s) that did not complete left out.)" in console.file.getvalue()
    assert json.loads(summary.read_text())["t_test"]["samples"] == 0
