"""The simulated setup: devices, the true CDM, paths, and closed-loop trials."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tandem.errors import InvalidInputError, UnknownNameError
from tandem.hardware import TIP_TOOL
from tandem.kinematics import default_cdm
from tandem.sim.campaign import resolve_path
from tandem.sim.devices import (
    CableSimParameters,
    SimulatedArm,
    SimulatedCable,
    SimulatedTracker,
    TrackerSimParameters,
)
from tandem.sim.experiment import ExperimentSettings, run_trial
from tandem.sim.paths import check_reachable, load_path_csv, paper_path, path_length, save_path_csv
from tandem.sim.scene import default_scene
from tandem.sim.truth_cdm import TruthCDM, TruthCDMParameters
from tandem.sim.workspace import reach
from tandem.sim.world import SimDeviceSettings


def short_path(n: int = 8) -> np.ndarray:
    return paper_path("paper2", default_cdm())[:n]


def test_paper_paths_have_the_papers_shape(scene):
    """paper1: 100 waypoints ≈ 70 mm; paper2: 66 waypoints ≈ 45 mm; all reachable."""
    cdm = default_cdm()
    for name, n, length in [("paper1", 100, 0.070), ("paper2", 66, 0.045)]:
        wp = paper_path(name, cdm)
        assert wp.shape == (n, 3)
        assert path_length(wp) == pytest.approx(length, rel=0.1)
        check_reachable(wp, cdm, scene.anatomy)


def test_paper_paths_need_the_bend(scene):
    """No waypoint is reachable by a rigid tool pivoting in the hole within the 12° cone."""
    for name in ("paper1", "paper2"):
        wp = paper_path(name, default_cdm())
        off_axis = np.arctan2(np.hypot(wp[:, 0], wp[:, 1]), wp[:, 2])
        assert np.all(off_axis > scene.anatomy.theta_tol_rad)


def test_workspace_rejects_points_the_cdm_cannot_reach(scene):
    """Straight ahead too deep, far to the side, or in front of the hole: all unreachable."""
    r = reach(
        np.array([[0, 0, 0.060], [0.035, 0, 0.030], [0.0, 0.0, -0.01]]),
        default_cdm(),
        scene.anatomy,
    )
    assert not np.any(r.reachable)
    ok = reach(paper_path("paper1", default_cdm())[:3], default_cdm(), scene.anatomy)
    assert np.all(ok.reachable)


def test_path_csv_round_trip_and_errors(tmp_path, scene):
    """A path survives CSV (mm); malformed or unreachable files raise with the line or waypoint."""
    wp = short_path()
    f = tmp_path / "p.csv"
    save_path_csv(f, wp)
    assert load_path_csv(f) == pytest.approx(wp, abs=1e-7)
    cases = {
        "x,y,z\n1,2,3\n": "header",
        "x_mm,y_mm,z_mm\n1,2\n3,4,5\n": "line 2",
        "x_mm,y_mm,z_mm\n1,2,abc\n3,4,5\n": "numbers",
        "x_mm,y_mm,z_mm\n1,2,nan\n3,4,5\n": "finite",
        "x_mm,y_mm,z_mm\n1,2,3\n": "at least 2",
        "": "empty",
    }
    for text, fragment in cases.items():
        f.write_text(text)
        with pytest.raises(InvalidInputError, match=fragment):
            load_path_csv(f)
    f.write_text("x_mm,y_mm,z_mm\n10,0,36\n60,0,10\n")
    with pytest.raises(InvalidInputError, match="outside the reachable workspace"):
        resolve_path(str(f), default_cdm(), scene)
    with pytest.raises(UnknownNameError):
        paper_path("paper3", default_cdm())


def test_truth_cdm_differs_from_the_model_and_grows_with_bend():
    """The true CDM is not the fitted model, and the difference grows with the bend."""
    truth, model = TruthCDM(), default_cdm()
    gaps = []
    for l in (0.001, 0.003, 0.005):
        truth.reset(l + truth.params.backlash_m / 2)
        truth.actuate(l + truth.params.backlash_m / 2)
        gaps.append(np.linalg.norm(truth.tip() - model.position(l)))
    assert gaps[0] > 1e-5
    assert gaps[0] < gaps[1] < gaps[2]


def test_the_true_chain_points_are_exact_along_its_length():
    """points_at: the base, every segment end, every notch and the tip, and straight between."""
    truth = TruthCDM()
    truth.reset(0.004)
    n = truth.params.n_joints
    line = truth.centre_line()
    assert line.shape == (2 * n + 1, 3)
    np.testing.assert_allclose(truth.points_at(np.arange(n + 1) / n), truth.shape(), atol=1e-15)
    np.testing.assert_allclose(truth.points_at(np.array([1.0]))[0], truth.tip(), atol=1e-15)
    np.testing.assert_allclose(truth.points_at(np.array([0.0]))[0], np.zeros(3), atol=0)
    half = truth.params.length_m / (2 * n)
    np.testing.assert_allclose(np.linalg.norm(np.diff(line, axis=0), axis=1), half, rtol=1e-12)
    mid = truth.points_at(np.array([0.25 / n]))[0]  # a quarter of the way to the first notch
    np.testing.assert_allclose(mid, 0.5 * line[1], atol=1e-15)


def test_the_default_cdm_error_covers_the_true_cdm():
    """teleop.cdm_error_mm's default bounds the true CDM's distance from the stand-in model.

    At the lesion's sample fractions, over 0-5 mm of cable, with the play taken up either way.
    """
    from tandem.config.model import TeleopSection
    from tandem.fixtures.lesion_kernels import arc_point

    bound = TeleopSection().cdm_error_mm * 1e-3
    model, fractions = default_cdm(), np.array([0.5, 0.75, 1.0])
    worst = 0.0
    for l in np.linspace(0.0, 0.005, 101):
        px, pz, dpx, dpz = model._eval(float(l))
        arc = np.array(
            [[u[0], 0.0, u[1]] for u in (arc_point(px, pz, dpx, dpz, f) for f in fractions)]
        )
        for side in (-1.0, 1.0):
            truth = TruthCDM()
            truth.reset(l + side * truth.params.backlash_m)  # the play taken up one way
            truth.actuate(l)
            worst = max(
                worst, float(np.linalg.norm(truth.points_at(fractions) - arc, axis=1).max())
            )
    assert 0.5 * bound < worst <= bound, worst


def test_truth_cdm_has_hysteresis():
    """Going up and coming back to the same motor position leaves a different bend (the play)."""
    t = TruthCDM(TruthCDMParameters(backlash_m=0.0004))
    t.reset(0.002)
    t.actuate(0.003)
    up = t.bend()
    t.actuate(0.004)
    t.actuate(0.003)
    assert t.bend() > up
    assert np.linalg.norm(t.shape()[-1] - t.tip()) < 1e-15


def _observe(tracker, t, p):
    tracker.observe(t, np.asarray(p, dtype=float), np.eye(3), np.eye(3))


def test_tracker_noise_rate_latency_and_loss():
    """RMS noise as configured, frames at the configured rate, NaN while the view is blocked."""
    params = TrackerSimParameters(
        rate_hz=50.0, latency_s=0.02, noise_rms_m=0.0003, dropout_rate_hz=0.0
    )
    tr = SimulatedTracker(np.eye(4), np.random.default_rng(1), params)
    frames = []
    for k in range(1, 5001):
        t = k * 0.002
        _observe(tr, t, [t, 0.0, 0.0])  # the marker moves at 1 m/s along x
        frames.append(tr.read())
    unique = {f.frame: f for f in frames}
    assert len(unique) == pytest.approx(10.0 * 50, abs=2)
    tips = {n: f.tool(TIP_TOOL) for n, f in unique.items()}
    errs = np.array(
        [tips[n].position_ref - [f.time_s, 0, 0] for n, f in unique.items() if tips[n].visible]
    )
    assert len(errs) >= len(unique) - 2  # the placeholder and the frame before any sample
    assert np.sqrt((errs**2).sum(axis=1).mean()) == pytest.approx(0.0003, rel=0.1)
    # The frame published at time t describes the marker at t - latency, not later.
    last = frames[-1]
    assert last.time_s <= 10.0 - 0.02 + 1e-9
    lossy = SimulatedTracker(
        np.eye(4), np.random.default_rng(2), dataclasses.replace(params, dropout_rate_hz=2.0)
    )
    seen = []
    for k in range(1, 5001):
        _observe(lossy, k * 0.002, np.zeros(3))
        seen.append(lossy.read().tool(TIP_TOOL).visible)
    assert 0.2 < np.mean(seen) < 0.99


def test_tracker_freezes_and_is_blocked_on_request():
    """A frozen tracker repeats its last frame (number and time); a block hides the tip only."""
    params = TrackerSimParameters(dropout_rate_hz=0.0)
    tr = SimulatedTracker(np.eye(4), np.random.default_rng(0), params)
    for k in range(1, 60):
        _observe(tr, k * 0.008, np.zeros(3))
    tr.block(0.5, 0.1)
    blocked = []
    for k in range(60, 90):
        _observe(tr, k * 0.008, np.zeros(3))
        f = tr.read()
        blocked.append((f.time_s, f.tool(TIP_TOOL).visible))
    assert all(not v for t, v in blocked if 0.5 <= t < 0.6)
    assert any(v for t, v in blocked if t >= 0.6)
    before = tr.read()
    tr.freeze()
    for k in range(90, 120):
        _observe(tr, k * 0.008, np.zeros(3))
    assert tr.read() is before


def test_simulated_devices_meet_the_hardware_protocols():
    """The simulator's devices are the Protocols the runner drives (checked at run time too)."""
    from tandem.hardware import ArmDevice, CableDevice, Pacer, TrackerDevice
    from tandem.sim.world import SimWorld

    kin = default_scene().kinematics()
    world = SimWorld(
        kin, np.eye(4), np.array(default_scene().q_home), dt=0.008, rng=np.random.default_rng(0)
    )
    assert isinstance(world.arm, ArmDevice)
    assert isinstance(world.cable, CableDevice)
    assert isinstance(world.tracker, TrackerDevice)
    assert isinstance(world, Pacer)


def test_arm_follows_velocity_and_reports_quantised_angles():
    """The arm integrates the commanded velocity; the encoder reading is quantised."""
    arm = SimulatedArm(np.zeros(6))
    for _ in range(125):
        arm.command_velocity(np.full(6, 0.1))
        arm.step()
    assert arm.q == pytest.approx(np.full(6, 0.1), rel=0.02)
    res = arm.params.encoder_resolution_rad
    reading = arm.read().q
    assert np.allclose(reading / res, np.round(reading / res))
    assert np.abs(reading - arm.q).max() <= res / 2 + 1e-15
    cable = SimulatedCable(0.0, 125.0, CableSimParameters(speed_limit_mps=0.001))
    cable.command_length(0.01)
    for _ in range(125):
        cable.step()
    assert cable.position == pytest.approx(0.001, rel=1e-6)  # rate-limited to 1 mm/s


def test_a_failed_or_stopped_device_refuses_commands():
    """After fail() every call raises its DeviceError; after stop() commands are refused."""
    from tandem.hardware import DeviceError, DeviceFault

    arm = SimulatedArm(np.zeros(6))
    arm.fail(DeviceFault.PROTECTIVE_STOP, "test")
    with pytest.raises(DeviceError, match="protective_stop"):
        arm.read()
    with pytest.raises(DeviceError):
        arm.command_velocity(np.zeros(6))
    cable = SimulatedCable(0.0, 125.0)
    cable.stop()
    cable.read()
    with pytest.raises(DeviceError, match="stopped"):
        cable.command_length(0.001)


def test_short_path_reaches_every_waypoint_without_violations(scene):
    """A few waypoints: all reached, zero violations by true geometry, error in the paper's range."""
    r = run_trial("short", short_path(), seed=3, scene=scene)
    s = r.summary()
    assert s["waypoints_reached"] == s["waypoints_total"] == 8
    assert s["constraint_violations"] == 0
    assert 0.1 < s["mean_error_mm"] < 0.7
    assert s["true_mean_error_mm"] < 0.6


def test_a_seed_reproduces_a_trial(scene):
    """The same seed gives exactly the same trial."""
    a = run_trial("short", short_path(5), seed=7, scene=scene)
    b = run_trial("short", short_path(5), seed=7, scene=scene)
    c = run_trial("short", short_path(5), seed=8, scene=scene)
    assert np.array_equal(a.errors_m, b.errors_m)
    assert a.duration_s == b.duration_s
    assert not np.array_equal(a.errors_m, c.errors_m)


def test_tracker_dropouts_are_survived(scene):
    """With frequent loss of line of sight the controller holds, then resumes and finishes."""
    cfg = ExperimentSettings(
        devices=SimDeviceSettings(tracker=TrackerSimParameters(dropout_rate_hz=1.0))
    )
    r = run_trial("short", short_path(), seed=4, scene=scene, settings=cfg)
    assert r.statuses.get("tracker_lost", 0) > 50
    assert r.waypoints_reached == 8
    assert r.constraint_violations == 0


def test_trial_json_has_the_documented_keys(scene):
    """The per-trial record has every key the issue lists."""
    s = run_trial("short", short_path(3), seed=1, scene=scene).summary()
    for key in (
        "path",
        "seed",
        "mean_error_mm",
        "max_error_mm",
        "std_error_mm",
        "true_mean_error_mm",
        "true_max_error_mm",
        "duration_s",
        "wall_s",
        "waypoints_reached",
        "waypoints_total",
        "constraint_violations",
        "mean_iterations",
        "mean_solve_ms",
    ):
        assert key in s


@pytest.mark.parametrize("preferred_margin_m", [0.0, None])
def test_a_start_pose_for_any_reachable_point_lies_inside_every_fixture(
    scene, kin, monkeypatch, preferred_margin_m
):
    """reach() and the fixtures agree: every start pose inside every hard fixture.

    The wall is a plane ⟂ the entry axis, not a depth along the tilted shaft: the witness pose of
    every reachable point of a random sample across the workspace and its edges satisfies every
    hard fixture of the model, with its tip on the point.
    """
    from tandem.control.setup import paper_fixtures
    from tandem.sim import workspace
    from tandem.sim.experiment import start_configuration

    if preferred_margin_m is not None:  # 0: the witness may sit on the wall (the bare geometry)
        monkeypatch.setattr(workspace, "PREFERRED_MARGIN_M", preferred_margin_m)
    cdm = default_cdm()
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    rng = np.random.default_rng(2026)
    n = 400
    points = np.column_stack(
        [rng.uniform(-0.02, 0.02, n), rng.uniform(-0.02, 0.02, n), rng.uniform(0.02, 0.045, n)]
    )
    r = reach(points, cdm, scene.anatomy)
    assert 30 < r.reachable.sum() < n  # the sample spans the workspace and its outside
    R, t = scene.T_base_cup[:3, :3], scene.T_base_cup[:3, 3]
    for P in points[r.reachable]:
        state = kin.state(start_configuration(scene, cdm, P))
        assert np.linalg.norm(R.T @ (state.p_tip - t) - P) < 5e-5
        for f in fixtures:
            assert f.margin(state) >= -1e-9, (f.name, P)
    # A point outside the workspace: the start pose still lies inside every fixture.
    outside = points[~r.reachable]
    assert np.any(r.violation_m[~r.reachable] > 1e-4)  # some by far more than the margin
    for P in outside:
        state = kin.state(start_configuration(scene, cdm, P))
        for f in fixtures:
            assert f.margin(state) >= -1e-9, (f.name, P)
    # A tilted start that a depth-along-the-shaft test put 6 µm "inside": 0.1 mm inside.
    state = kin.state(start_configuration(scene, cdm, np.array([0.005, 0.006, 0.035])))
    wall = next(f for f in fixtures if f.name == "wall")
    assert wall.margin(state) >= workspace.PREFERRED_MARGIN_M - 1e-6


def test_the_margin_preference_never_costs_reachability(scene, monkeypatch):
    """Preferring a CDM base 0.1 mm inside the wall picks among feasible tilts only.

    Every point's violation is what it is without the preference (a point whose best tilt clamps
    the cable, 1 µm from the table's end, was once lost).
    """
    from tandem.sim import workspace

    rng = np.random.default_rng(1)
    n = 4000
    points = np.column_stack(
        [rng.uniform(-0.02, 0.02, n), rng.uniform(-0.02, 0.02, n), rng.uniform(0.0, 0.03, n)]
    )
    points = np.vstack([points, [[-0.01922612, -0.0027851, 0.02676364]]])
    with_margin = reach(points, default_cdm(), scene.anatomy)
    monkeypatch.setattr(workspace, "PREFERRED_MARGIN_M", -1.0)  # never "tight": no preference
    without = reach(points, default_cdm(), scene.anatomy)
    assert np.array_equal(with_margin.violation_m, without.violation_m)
    assert with_margin.reachable[-1]


@pytest.mark.parametrize("path", ["stress-wall", "stress-cone", "paper1"])
def test_a_calibrated_trial_starts_inside_the_fixtures_the_controller_holds(scene, path):
    """The start pose is placed with the calibration's frames and the tightened fixtures.

    Placed in the true frames with the configured fixtures, the stress-wall path's start lay
    0.04 mm outside the wall as tightened by the calibration's uncertainty, and ``tandem run``
    refused it. Every hard fixture the controller holds must have room at the start.
    """
    from tandem.sim.calibrated import calibrate_setup
    from tandem.sim.experiment import build_trial, held_fixtures

    cdm = default_cdm()
    calibration = calibrate_setup(scene, seed=3).calibration
    settings = ExperimentSettings()
    held = held_fixtures(settings.fixtures, calibration)
    assert held.wall_depth_m > settings.fixtures.wall_depth_m  # the wall is tightened
    _, waypoints = resolve_path(path, cdm, scene)
    trial = build_trial(waypoints, seed=0, scene=scene, settings=settings, calibration=calibration)
    q0 = np.concatenate([trial.world.arm.q, [trial.world.cable.position]])
    state = trial.controller.kinematics.state(q0)
    margins = {f.name: f.margin(state) for f in trial.controller.fixtures}
    assert margins["wall"] > 0.0, margins
    assert min(margins.values()) >= -1e-9, margins


def test_past_the_fold_the_witness_keeps_room_where_either_bend_branch_has_it(scene, monkeypatch):
    """Past the fold, the witness keeps room from the wall where either bend branch has it.

    With the cable range past the fold (two cable lengths per radius) the branches are merged by
    the same order as the tilts: a point that some branch and tilt reach with room from the wall
    and the base sphere gets a witness with that room (they were once merged on violation alone,
    keeping a first branch that sat on the wall).
    """
    from tandem.sim import workspace

    cdm = default_cdm()
    anatomy = dataclasses.replace(scene.anatomy, cable_range_m=(0.0, cdm.params.cable_max_m))
    m = workspace.PREFERRED_MARGIN_M
    rng = np.random.default_rng(7)
    n = 6000
    points = np.column_stack(
        [rng.uniform(-0.02, 0.02, n), rng.uniform(-0.02, 0.02, n), rng.uniform(-0.005, 0.03, n)]
    )
    r = reach(points, cdm, anatomy)
    shrunk = dataclasses.replace(
        anatomy, wall_depth_m=anatomy.wall_depth_m + m, base_sphere_m=anatomy.base_sphere_m - m
    )
    monkeypatch.setattr(workspace, "PREFERRED_MARGIN_M", 0.0)
    roomy = reach(points, cdm, shrunk).reachable  # some branch and tilt leave the room
    ok = r.reachable & roomy
    assert ok.sum() > 500
    room = np.minimum(
        r.depth_m * np.cos(r.tilt_rad) - anatomy.wall_depth_m, anatomy.base_sphere_m - r.depth_m
    )
    assert np.all(room[ok] >= m - 1e-9), points[ok][room[ok] < m - 1e-9]


def test_violations_are_judged_from_the_first_tick_not_the_first_waypoint(scene):
    """A calibration 10 mm off: the true shaft lies outside the hole from the start.

    The first waypoint lies out of reach, so the run never gets there and no error is scored;
    the violations on true geometry must still be counted (they once were judged only from the first waypoint, and such
    a run reported none).
    """
    from tandem.kinematics.transforms import make_transform
    from tandem.sim.experiment import build_trial, true_calibration

    cdm = default_cdm()
    shifted = np.array(scene.T_base_cup) @ make_transform(np.eye(3), [0.010, 0.0, 0.0])
    calibration = dataclasses.replace(true_calibration(scene, cdm), T_base_cup=shifted)
    wp = np.array([[0.0, 0.0, 0.060], [0.0, 0.0, 0.061]])  # deeper than the CDM reaches
    assert not reach(wp, cdm, scene.anatomy).reachable.any()
    trial = build_trial(wp, seed=0, scene=scene, calibration=calibration, check_reach=False)
    trial.runner.time_limit_s = 1.0
    outcome = trial.runner.run()
    assert outcome.waypoints_reached == 0 and not trial.scorer.tracked.scored
    kinds = trial.scorer.violation_kinds
    assert kinds["rcm"] == outcome.ticks, kinds  # every tick, the approach included
    assert trial.scorer.min_margins["rcm_mm"] < -5.0


def test_a_calibration_whose_tracked_tip_disagrees_stops_the_run_before_it_moves(scene):
    """F_TR 10 mm off: the first tracked tip is ~10 mm from the model's; stopped, nothing moved.

    (A run on such a calibration once went to the end, or to its time limit, with the true
    shaft outside the fixtures on every tick.) A good calibration is not stopped.
    """
    from tandem.kinematics.transforms import make_transform
    from tandem.sim.experiment import build_trial, true_calibration

    cdm = default_cdm()
    good = true_calibration(scene, cdm)
    off = np.array(scene.T_base_ref) @ make_transform(np.eye(3), [0.0, 0.010, 0.0])
    wp = paper_path("paper2", cdm)[:6]
    trial = build_trial(
        wp, seed=0, scene=scene, calibration=dataclasses.replace(good, T_base_ref=off)
    )
    q0 = trial.world.true_q().copy()
    outcome = trial.runner.run()
    assert outcome.status.value == "stopped"
    assert "from the model's tip at the start" in outcome.stop_reason
    assert "supervisor.start_tip_agreement_mm" in outcome.stop_reason
    assert np.array_equal(trial.world.true_q(), q0)  # held until the frame, then stopped
    ok = build_trial(wp, seed=0, scene=scene, calibration=good).runner.run()
    assert ok.status.value == "completed"


@pytest.mark.parametrize(
    ("waypoints", "seed", "words"),
    [
        ("mm", 0, "lie outside the reachable workspace"),  # millimetres: 12 m away
        (np.zeros((4, 2)), 0, r"waypoints_cup must be \(N, 3\) points in metres.*\(4, 2\)"),
        (np.zeros(3), 0, r"must be \(N, 3\).*got shape \(3,\)"),
        (np.zeros((0, 3)), 0, r"N >= 1; got shape \(0, 3\)"),
        ("ok", -1, "seed must be an integer >= 0; got -1"),
        ("ok", 1.5, "seed must be an integer >= 0; got 1.5"),
    ],
    ids=["mm", "2d", "1d", "empty", "negative-seed", "float-seed"],
)
def test_build_trial_checks_its_path_and_seed_as_the_command_does(waypoints, seed, words):
    """The API ran waypoints in mm until the time limit, and broadcast or index errors for shapes."""
    from tandem.sim.experiment import build_trial

    good = paper_path("paper2", default_cdm())[:4]
    wp = good * 1e3 if isinstance(waypoints, str) and waypoints == "mm" else waypoints
    wp = good if isinstance(wp, str) else wp
    with pytest.raises(InvalidInputError, match=words):
        build_trial(wp, seed=seed)
