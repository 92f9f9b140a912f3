"""The paper's path-following experiment (§VI–VII) in the simulated setup: runner + sim devices + scoring.

A trial is the same :class:`~tandem.runtime.runner.Runner` that drives real hardware, on the
devices of a :class:`~tandem.sim.world.SimWorld`, under the same supervisor. The controller sees only
what the hardware gives it: encoder joint angles, the cable motor encoder, and tracker frames of
the tip marker (converted to the robot base with the calibrated ``T_base_ref``). The simulator's
true state is read only by the :class:`~tandem.sim.scoring.TrialScorer` observer (true error,
constraint violations by true geometry).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem._validate import as_matrix, check_enum, positive
from tandem.analysis.tracking import distance_to_polyline
from tandem.calibration.system import SystemCalibration
from tandem.control import (
    Controller,
    ControllerMode,
    ControllerSettings,
    FixtureSettings,
    JacobianMode,
    PathState,
    StepSettings,
    TrackingMode,
    build_controller,
    check_holdable,
    held_fixtures,
    paper_fixtures,
)
from tandem.control.estimation import AdaptiveFeedback, AdaptiveSettings
from tandem.control.goals import PathTracker
from tandem.control.roll import WristRoll
from tandem.errors import InvalidInputError
from tandem.fixtures.base import Fixture
from tandem.hardware.interfaces import Pacer
from tandem.kinematics import CDMModel, CoupledKinematics, arm_model
from tandem.kinematics.ik import IKError, solve_flange_pose
from tandem.kinematics.transforms import invert, make_transform
from tandem.runtime.events import LoopTiming, Observer, RunOutcome
from tandem.runtime.runner import Devices, GoalSource, Runner
from tandem.runtime.supervisor import Supervisor, SupervisorSettings
from tandem.sim.paths import check_path
from tandem.sim.scene import Scene, default_scene
from tandem.sim.scoring import VIOLATION_TOLERANCE, TrialScorer
from tandem.sim.workspace import PREFERRED_MARGIN_M, reach
from tandem.sim.world import SimDeviceSettings, SimWorld

FloatArray = NDArray[np.float64]

__all__ = [
    "VIOLATION_TOLERANCE",
    "ExperimentSettings",
    "SimTrial",
    "TrialParts",
    "TrialResult",
    "believed_scene",
    "build_trial",
    "held_fixtures",
    "run_trial",
    "start_configuration",
    "start_pose",
    "true_calibration",
]


@dataclass(frozen=True)
class ExperimentSettings:
    """Everything a trial needs besides the path and the seed (defaults: the paper's)."""

    step: StepSettings = field(default_factory=StepSettings)
    fixtures: FixtureSettings = field(default_factory=FixtureSettings)
    controller: ControllerSettings = field(default_factory=ControllerSettings)
    mode: ControllerMode = ControllerMode.TANDEM
    jacobian: JacobianMode = JacobianMode.STATIC
    tracking: TrackingMode | None = None  # None: WAYPOINT with STATIC, PATH with ADAPTIVE
    adaptive: AdaptiveSettings = field(default_factory=AdaptiveSettings)
    devices: SimDeviceSettings = field(default_factory=SimDeviceSettings)
    supervisor: SupervisorSettings = field(default_factory=SupervisorSettings)
    timeout_factor: float = 3.0  # the time limit: this times the path's length at the tip speed
    time_limit_s: float | None = None  # or this [s] (``run.time_limit_s``)

    def __post_init__(self) -> None:
        check_enum("mode", self.mode, ControllerMode)
        check_enum("jacobian", self.jacobian, JacobianMode)
        if self.tracking is not None:
            check_enum("tracking", self.tracking, TrackingMode)
        positive("timeout_factor", self.timeout_factor)
        if self.time_limit_s is not None:
            positive("time_limit_s", self.time_limit_s)
        fit_limit = self.supervisor.tracker_max_fit_error_m
        noise = self.devices.tracker.noise_rms_m
        if fit_limit is not None and noise > fit_limit:
            raise InvalidInputError(
                f"devices.tracker.noise_rms_m = {noise:g} m: the simulated tracker reports its "
                "noise as the markers' fit error, which the supervisor refuses above "
                f"supervisor.tracker_max_fit_error_m = {fit_limit:g} m, so no frame would be "
                "believed; raise that limit (or None: not checked)"
            )


@dataclass
class TrialResult:
    """Scores and traces of one trial (errors in metres here; the CLI reports mm)."""

    path: str
    seed: int
    waypoints_cup: FloatArray
    errors_m: FloatArray
    true_errors_m: FloatArray
    marker_cup: FloatArray
    true_tip_cup: FloatArray
    duration_s: float  # the run's: from its start to its last tick [s]
    traversal_s: float  # from the first waypoint reached to the run's end (the scored time) [s]
    wall_s: float
    waypoints_reached: int
    constraint_violations: int
    violation_kinds: dict[str, int]
    mean_iterations: float
    mean_solve_s: float
    statuses: dict[str, int]
    status: str = "completed"
    stop_reason: str = ""
    fixture_active_ticks: dict[str, int] = field(default_factory=dict)
    fixture_min_true_margin: dict[str, float] = field(default_factory=dict)
    controller: str = ControllerMode.TANDEM.value
    timing: LoopTiming | None = field(default=None, compare=False)  # where the loop's time went
    regularised_ticks: int = 0  # steps solved on the solver's regularised retry
    #: The adaptive estimators' findings (:meth:`AdaptiveFeedback.report`; None: static).
    adaptive: dict[str, float | int | bool] | None = None
    #: How far the tracked-minus-model offset moved from its first value [m] (the supervisor's).
    tip_drift_m: float = 0.0

    @property
    def waypoints_total(self) -> int:
        """Number of waypoints."""
        return int(self.waypoints_cup.shape[0])

    def summary(self) -> dict[str, object]:
        """The JSON record of the trial (mm, s)."""
        e = self.errors_m * 1e3
        te = self.true_errors_m * 1e3
        return {
            "path": self.path,
            "seed": self.seed,
            "controller": self.controller,
            "status": self.status,
            "stop_reason": self.stop_reason,
            "mean_error_mm": float(e.mean()) if e.size else float("nan"),
            "max_error_mm": float(e.max()) if e.size else float("nan"),
            "std_error_mm": float(e.std(ddof=1)) if e.size > 1 else float("nan"),
            "true_mean_error_mm": float(te.mean()) if te.size else float("nan"),
            "true_max_error_mm": float(te.max()) if te.size else float("nan"),
            "duration_s": self.duration_s,
            "traversal_s": self.traversal_s,
            "wall_s": self.wall_s,
            "waypoints_reached": self.waypoints_reached,
            "waypoints_total": self.waypoints_total,
            "constraint_violations": self.constraint_violations,
            "violation_kinds": self.violation_kinds,
            "fixture_active_ticks": self.fixture_active_ticks,
            "fixture_min_true_margin": self.fixture_min_true_margin,
            "mean_iterations": self.mean_iterations,
            "mean_solve_ms": self.mean_solve_s * 1e3,
            "tracker_samples": int(e.size),
            "statuses": self.statuses,
            "regularised_ticks": self.regularised_ticks,
            "max_tip_drift_mm": self.tip_drift_m * 1e3,
            "adaptive": self.adaptive,
        }


def true_calibration(scene: Scene, cdm: CDMModel) -> SystemCalibration:
    """The simulator's true setup, with the controller's fitted CDM model."""
    return SystemCalibration(
        cdm=cdm,
        T_flange_cdmbase=np.array(scene.T_flange_cdmbase),
        T_base_ref=np.array(scene.T_base_ref),
        T_base_cup=np.array(scene.T_base_cup),
    )


def believed_scene(scene: Scene, calibration: SystemCalibration, held: FixtureSettings) -> Scene:
    """``scene`` as the controller knows it: the calibration's frames, the workspace ``held`` leaves.

    ``held``: the fixtures as the controller holds them (:func:`held_fixtures`). A start pose is placed with what the system knows (as a lab would place it), so it lies inside
    the fixtures the controller and the supervisor hold, not only inside the true ones.
    """
    return dataclasses.replace(
        scene,
        T_flange_cdmbase=np.array(calibration.T_flange_cdmbase),
        T_base_cup=np.array(calibration.T_base_cup),
        T_base_ref=np.array(calibration.T_base_ref),
        anatomy=held.workspace(scene.anatomy),
    )


def start_pose(
    scene: Scene,
    calibration: SystemCalibration,
    held: FixtureSettings,
    first_waypoint_cup: FloatArray,
    path_cup: FloatArray | None = None,
) -> FloatArray:
    """(7,) the start of a trial: :func:`start_configuration` in :func:`believed_scene`."""
    believed = believed_scene(scene, calibration, held)
    return start_configuration(believed, calibration.cdm, first_waypoint_cup, path_cup)


def start_configuration(
    scene: Scene,
    cdm: CDMModel,
    first_waypoint_cup: FloatArray,
    path_cup: FloatArray | None = None,
) -> FloatArray:
    """A configuration whose model tip is on the first waypoint (inside every fixture).

    The workspace witness gives the shaft tilt, the CDM-base depth and the cable length; the roll
    turns the bending plane towards the waypoint; the arm reaches that CDM-base pose by IK. A
    waypoint outside ``scene.anatomy`` gets the witness's pose with its CDM base moved inside the
    wall and the base sphere: the start stays inside the fixtures, the tip as near as they allow
    along the shaft (the run then approaches the waypoint under the fixtures). With the whole
    path (``path_cup``), wrist 3 starts on the branch (``q6 ± 2π``) that leaves the path's roll
    about the axis within its limits (:meth:`~tandem.control.roll.WristRoll.unwound`).
    """
    P = np.asarray(first_waypoint_cup, dtype=np.float64)
    a = scene.anatomy
    r = reach(P[None, :], cdm, a)
    tilt, depth, cable = float(r.tilt_rad[0]), float(r.depth_m[0]), float(r.cable_m[0])
    if r.violation_m[0] > 0.0:
        shallowest, deepest = a.wall_depth_m / np.cos(tilt), a.base_sphere_m
        room = min(PREFERRED_MARGIN_M, max(deepest - shallowest, 0.0) / 2.0)
        depth = float(np.clip(depth, shallowest + room, deepest - room))
    phi = float(np.arctan2(P[1], P[0]))
    s = np.array([np.sin(tilt) * np.cos(phi), np.sin(tilt) * np.sin(phi), np.cos(tilt)])
    radial = P - (P @ s) * s
    if np.linalg.norm(radial) < 1e-9:  # straight ahead: keep the home roll
        radial = np.array([1.0, 0.0, 0.0]) - s[0] * s
    x = radial / np.linalg.norm(radial)
    T_cup_cdmbase = make_transform(np.column_stack([x, np.cross(s, x), s]), depth * s)
    T_base_flange = scene.T_base_cup @ T_cup_cdmbase @ invert(scene.T_flange_cdmbase)
    arm = arm_model(scene.arm_name)
    try:
        q_arm = solve_flange_pose(arm, T_base_flange, np.asarray(scene.q_home[:6]))
    except IKError as exc:
        raise InvalidInputError(
            f"no start pose: the arm cannot put the tip on the first waypoint in the cup frame "
            f"the calibration gives ({exc}); check calibration.entry_axis_ref and "
            "calibration.cup_x_axis_ref (the entry axis points into the cup, in the tracker's "
            "reference frame)"
        ) from None
    q = np.concatenate([q_arm, [cable]])
    if path_cup is None:
        return q
    return WristRoll.of(scene.kinematics(cdm), scene.T_base_cup).unwound(q, path_cup)


@dataclass(frozen=True)
class TrialParts:
    """What a trial other than path following changes (all optional).

    Attributes:
        q0: (7,) the start configuration (default: the model tip on the first waypoint).
        goals: makes the goal source from the controller's calibration (default: the path).
        fixtures: extra fixtures for the controller (in its believed geometry).
        judge: the same fixtures in the true geometry (they score violations).
        pacer: wraps the simulated world's clock (e.g. to run in real time).
        time_limit_s: the run's time limit (default: from the path's length).

    """

    q0: FloatArray | None = None
    goals: Callable[[SystemCalibration], GoalSource] | None = None
    fixtures: Sequence[Fixture] = ()
    judge: Sequence[Fixture] = ()
    pacer: Callable[[SimWorld], Pacer] | None = None
    time_limit_s: float | None = None


@dataclass
class SimTrial:
    """A trial ready to run: the runner on simulated devices, and its scorer."""

    runner: Runner
    world: SimWorld
    scorer: TrialScorer
    controller: Controller
    calibration: SystemCalibration
    fixtures: FixtureSettings  # as the controller holds them (tightened by the uncertainty)
    follows_path: bool = True  # False: another goal source (teleoperation), no tracking mode

    def settings_in_effect(self, settings: ExperimentSettings) -> dict[str, Any]:
        """What the trial runs with where it differs from ``settings`` (the inputs).

        The controller's and the supervisor's settings (the simulated servo's lag), the fixtures
        as the controller holds them (tightened by the calibration's uncertainty), the tracking
        mode the Jacobian mode chose (None when the trial follows no path).
        """
        return {
            "controller": dataclasses.asdict(self.controller.settings),
            "supervisor": dataclasses.asdict(self.runner.supervisor.settings),
            "fixtures": dataclasses.asdict(self.fixtures),
            "tracking": tracking_mode(settings).value if self.follows_path else None,
        }


def _checked_path(
    waypoints_cup: npt.ArrayLike, cdm: CDMModel, scene: Scene, name: str, reachable: bool
) -> FloatArray:
    """(N, 3) finite waypoints [m]; with ``reachable``, each and every segment within reach."""
    try:
        arr = None if isinstance(waypoints_cup, str) else np.asarray(waypoints_cup, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.ndim != 2 or arr.shape[1:] != (3,) or arr.shape[0] == 0:
        shape = None if arr is None else arr.shape
        raise InvalidInputError(
            f"path {name}: waypoints_cup must be (N, 3) points in metres, N >= 1; got shape {shape}"
        )
    points = as_matrix(f"path {name}: waypoints_cup", arr, arr.shape)
    try:
        if reachable:
            check_path(points, cdm, scene.anatomy)
    except InvalidInputError as exc:
        raise InvalidInputError(f"path {name}: {exc}") from None
    return points


def build_trial(
    waypoints_cup: FloatArray,
    *,
    seed: int,
    scene: Scene | None = None,
    settings: ExperimentSettings | None = None,
    calibration: SystemCalibration | None = None,
    cdm: CDMModel | None = None,
    observers: Sequence[Observer] = (),
    parts: TrialParts | None = None,
    path_name: str = "given",
    check_reach: bool = True,
) -> SimTrial:
    """The runner, the simulated world and the scorer of one trial (nothing runs yet).

    ``parts`` replaces the path's goal, start pose and time limit and adds fixtures (the surgeon's
    mode: an operator's goal source and a lesion). ``path_name`` names the path in a refusal.
    The waypoints (N, 3) [m] are checked as ``tandem experiment`` checks a path file: finite,
    and (``check_reach``) each waypoint and segment within the workspace; False runs towards
    waypoints out of reach (a study of what a run does then).
    """
    scene = scene or default_scene()
    cfg = settings or ExperimentSettings()
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InvalidInputError(f"seed must be an integer >= 0; got {seed!r}")
    kin_true = scene.kinematics(cdm)
    calib = calibration or true_calibration(scene, kin_true.cdm)
    if parts is None or parts.goals is None:  # a path: the checks tandem experiment makes
        waypoints_cup = _checked_path(waypoints_cup, calib.cdm, scene, path_name, check_reach)
    kin = CoupledKinematics(kin_true.arm, calib.cdm, calib.T_flange_cdmbase)
    dt = cfg.step.dt
    extra = parts or TrialParts()
    fixtures = held_fixtures(cfg.fixtures, calib)
    q0 = (
        np.asarray(extra.q0, dtype=np.float64)
        if extra.q0 is not None
        else start_pose(scene, calib, fixtures, waypoints_cup[0], waypoints_cup)
    )
    world = SimWorld(
        kin_true,
        np.asarray(scene.T_base_ref),
        q0,
        dt=dt,
        rng=np.random.default_rng(seed),
        settings=cfg.devices,
    )
    # The controller and the supervisor know the simulated servo's lag (an assumption: a lab
    # measures its arm's; docs/simulator.md).
    lag = world.arm.servo_lag
    controller = build_controller(
        kin,
        p_rcm=calib.p_rcm,
        entry_axis=calib.entry_axis,
        mode=cfg.mode,
        fixtures=fixtures,
        settings=dataclasses.replace(cfg.controller, servo_lag=lag),
        extra_fixtures=extra.fixtures,
    )
    if extra.goals is None:  # a path: its roll about the axis within wrist 3's range
        wrist = WristRoll.of(kin, calib.T_base_cup, controller.fixtures)
        wrist.check(q0, waypoints_cup, path=path_name)
    # Refused before anything runs where holding still at the start breaks a fixture's bound.
    check_holdable(
        controller,
        controller.kinematics.state(q0),
        1.0 / dt,
        cfg.fixtures.arm_speed_scale,
        configured=cfg.fixtures,
        held=fixtures,
    )
    # The true fixtures, on true geometry, score violations.
    judge = [
        *paper_fixtures(
            kin_true, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis, settings=cfg.fixtures
        ),
        *extra.judge,
    ]
    scorer = TrialScorer(
        world, judge, np.asarray(scene.T_base_cup), from_start=extra.goals is not None
    )
    length = float(np.linalg.norm(np.diff(waypoints_cup, axis=0), axis=1).sum())
    limit = (
        cfg.time_limit_s
        if cfg.time_limit_s is not None
        else cfg.timeout_factor * (length / cfg.step.tip_speed_mps) + 60.0
    )
    runner = Runner(
        devices=Devices(
            world.arm, world.cable, world.tracker, extra.pacer(world) if extra.pacer else world
        ),
        controller=controller,
        goals=(
            extra.goals(calib)
            if extra.goals is not None
            else GoalSource(path_goal(calib.base_from_cup(waypoints_cup), cfg))
        ),
        step_settings=cfg.step,
        supervisor=Supervisor(
            kin, controller.fixtures, dt, dataclasses.replace(cfg.supervisor, servo_lag=lag)
        ),
        T_base_ref=calib.T_base_ref,
        T_base_cup=calib.T_base_cup,
        observers=[scorer, *observers],
        time_limit_s=extra.time_limit_s if extra.time_limit_s is not None else limit,
        feedback=adaptive_feedback(cfg.jacobian, cfg.adaptive, cfg.fixtures),
    )
    return SimTrial(
        runner, world, scorer, controller, calib, fixtures, follows_path=extra.goals is None
    )


def tracking_mode(settings: ExperimentSettings) -> TrackingMode:
    """The tracking mode in use (the default follows the Jacobian mode)."""
    if settings.tracking is not None:
        return settings.tracking
    return (
        TrackingMode.PATH if settings.jacobian is JacobianMode.ADAPTIVE else TrackingMode.WAYPOINT
    )


def path_goal(waypoints_base: FloatArray, settings: ExperimentSettings) -> PathState | PathTracker:
    """The path goal for the tracking mode in use."""
    if tracking_mode(settings) is TrackingMode.PATH:
        return PathTracker.start(waypoints_base)
    return PathState.start(waypoints_base)


def adaptive_feedback(
    mode: JacobianMode, settings: AdaptiveSettings, fixtures: FixtureSettings
) -> AdaptiveFeedback | None:
    """The adaptive feedback for ``ADAPTIVE`` (crossing the play within the cable's limits)."""
    if mode is JacobianMode.STATIC:
        return None
    return AdaptiveFeedback(
        dataclasses.replace(
            settings, cable_speed_mps=fixtures.cable_speed_mps, cable_range_m=fixtures.cable_range_m
        )
    )


def trial_result(
    path_name: str,
    seed: int,
    waypoints_cup: FloatArray,
    trial: SimTrial,
    outcome: RunOutcome,
    wall_s: float,
    mode: ControllerMode,
) -> TrialResult:
    """Score a finished trial."""
    sc = trial.scorer
    marker_arr = np.array(sc.tracked.markers_cup).reshape(-1, 3)
    true_arr = np.array(sc.true_tips).reshape(-1, 3)
    errors = distance_to_polyline(marker_arr, waypoints_cup) if marker_arr.size else np.zeros(0)
    true_err = distance_to_polyline(true_arr, waypoints_cup) if true_arr.size else np.zeros(0)
    return TrialResult(
        path=path_name,
        seed=seed,
        waypoints_cup=waypoints_cup,
        errors_m=errors,
        true_errors_m=true_err,
        marker_cup=marker_arr,
        true_tip_cup=true_arr,
        duration_s=outcome.duration_s,
        traversal_s=sc.duration_s,
        wall_s=wall_s,
        waypoints_reached=outcome.waypoints_reached,
        constraint_violations=int(sum(sc.violation_kinds.values())),
        violation_kinds=dict(sc.violation_kinds),
        mean_iterations=float(np.mean(sc.iterations)) if sc.iterations else 0.0,
        mean_solve_s=float(np.mean(sc.solve_times)) if sc.solve_times else 0.0,
        statuses=outcome.statuses,
        regularised_ticks=outcome.regularised_ticks,
        status=outcome.status.value,
        stop_reason=outcome.stop_reason,
        fixture_active_ticks=dict(sc.active_ticks),
        fixture_min_true_margin=dict(sc.min_margins),
        controller=mode.value,
        timing=outcome.timing,
        adaptive=trial.runner.feedback.report() if trial.runner.feedback is not None else None,
        tip_drift_m=trial.runner.supervisor.offset_drift_m,
    )


def run_trial(
    path_name: str,
    waypoints_cup: FloatArray,
    *,
    seed: int,
    scene: Scene | None = None,
    settings: ExperimentSettings | None = None,
    calibration: SystemCalibration | None = None,
    cdm: CDMModel | None = None,
    observers: Sequence[Observer] = (),
) -> TrialResult:
    """Run one trial: approach the first waypoint, then follow the path to its end.

    Errors are scored from the moment the first waypoint is reached (as the paper scores a
    traversal). ``observers`` follow every tick (logs, live views, streams).
    """
    wall0 = time.perf_counter()
    cfg = settings or ExperimentSettings()
    trial = build_trial(
        waypoints_cup,
        seed=seed,
        scene=scene,
        settings=cfg,
        calibration=calibration,
        cdm=cdm,
        observers=observers,
    )
    outcome = trial.runner.run()
    if outcome.error is not None:
        raise outcome.error
    return trial_result(
        path_name, seed, waypoints_cup, trial, outcome, time.perf_counter() - wall0, cfg.mode
    )
