"""The paper's path-following experiment (§VI–VII) in the simulated setup.

The controller sees only what the hardware gives it: encoder joint angles, the cable motor
encoder, and tracker frames of the tip marker (converted to the robot base with the calibrated
``T_base_ref``). The simulator's true CDM, true joint angles and noise-free tip are used only to
score the run (true error, constraint violations by true geometry).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from tandem.control import (
    CenterShaftOnRCM,
    Controller,
    ControllerSettings,
    FixtureSettings,
    Measurement,
    PathState,
    Status,
    StepSettings,
    control_step,
    paper_fixtures,
)
from tandem.fixtures import JointVelocityLimits
from tandem.kinematics import CDMModel, CoupledKinematics, arm_model
from tandem.kinematics.coupled import CoupledState
from tandem.kinematics.ik import solve_flange_pose
from tandem.kinematics.transforms import invert, make_transform
from tandem.sim.devices import (
    ArmSimParameters,
    CableSimParameters,
    SimulatedArm,
    SimulatedCable,
    SimulatedTracker,
    TrackerSimParameters,
)
from tandem.sim.geometry import distance_to_polyline
from tandem.sim.scene import Scene, default_scene
from tandem.sim.truth_cdm import TruthCDM, TruthCDMParameters
from tandem.sim.workspace import reach

FloatArray = NDArray[np.float64]

#: A true-geometry violation counts when it exceeds this [m, rad, or the limit's unit]: 10 µm,
#: above what the encoders resolve at the shaft (2π/2^20 rad × 0.5 m ≈ 3 µm).
VIOLATION_TOLERANCE = 1e-5


@dataclass(frozen=True)
class Calibration:
    """What the controller believes about the setup (from calibration, or the truth)."""

    cdm: CDMModel
    T_flange_cdmbase: FloatArray
    T_base_ref: FloatArray
    T_base_cup: FloatArray

    @property
    def p_rcm(self) -> FloatArray:
        """(3,) believed centre of the screw hole, base frame."""
        return self.T_base_cup[:3, 3]

    @property
    def entry_axis(self) -> FloatArray:
        """(3,) believed entry axis, base frame."""
        return self.T_base_cup[:3, 2]

    def base_from_cup(self, points_cup: FloatArray) -> FloatArray:
        """Cup-frame points (…, 3) into the base frame as the controller believes the cup lies."""
        T = self.T_base_cup
        return np.asarray(points_cup @ T[:3, :3].T + T[:3, 3], dtype=np.float64)


@dataclass(frozen=True)
class ExperimentSettings:
    """Everything a trial needs besides the path and the seed (defaults: the paper's)."""

    step: StepSettings = field(default_factory=StepSettings)
    fixtures: FixtureSettings = field(default_factory=FixtureSettings)
    controller: ControllerSettings = field(default_factory=ControllerSettings)
    truth: TruthCDMParameters = field(default_factory=TruthCDMParameters)
    arm: ArmSimParameters = field(default_factory=ArmSimParameters)
    cable: CableSimParameters = field(default_factory=CableSimParameters)
    tracker: TrackerSimParameters = field(default_factory=TrackerSimParameters)
    center_shaft_weight: float = 0.01
    timeout_factor: float = 3.0


@dataclass
class TickRecord:
    """One control tick, for logs and figures (SI)."""

    time_s: float
    q: FloatArray
    dq: FloatArray
    marker_cup: FloatArray
    true_tip_cup: FloatArray
    goal_index: int
    status: Status
    active: tuple[str, ...]
    solve_time_s: float
    iterations: int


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
    duration_s: float
    wall_s: float
    waypoints_reached: int
    constraint_violations: int
    violation_kinds: dict[str, int]
    mean_iterations: float
    mean_solve_s: float
    statuses: dict[str, int]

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
            "mean_error_mm": float(e.mean()) if e.size else float("nan"),
            "max_error_mm": float(e.max()) if e.size else float("nan"),
            "std_error_mm": float(e.std(ddof=1)) if e.size > 1 else float("nan"),
            "true_mean_error_mm": float(te.mean()) if te.size else float("nan"),
            "true_max_error_mm": float(te.max()) if te.size else float("nan"),
            "duration_s": self.duration_s,
            "wall_s": self.wall_s,
            "waypoints_reached": self.waypoints_reached,
            "waypoints_total": self.waypoints_total,
            "constraint_violations": self.constraint_violations,
            "violation_kinds": self.violation_kinds,
            "mean_iterations": self.mean_iterations,
            "mean_solve_ms": self.mean_solve_s * 1e3,
            "tracker_samples": int(e.size),
            "statuses": self.statuses,
        }


def true_calibration(scene: Scene, cdm: CDMModel) -> Calibration:
    """The simulator's true setup, with the controller's fitted CDM model."""
    return Calibration(
        cdm=cdm,
        T_flange_cdmbase=np.array(scene.T_flange_cdmbase),
        T_base_ref=np.array(scene.T_base_ref),
        T_base_cup=np.array(scene.T_base_cup),
    )


def start_configuration(scene: Scene, cdm: CDMModel, first_waypoint_cup: FloatArray) -> FloatArray:
    """A configuration whose model tip is on the first waypoint (inside every fixture).

    The workspace witness gives the shaft tilt, the CDM-base depth and the cable length; the roll
    turns the bending plane towards the waypoint; the arm reaches that CDM-base pose by IK.
    """
    P = np.asarray(first_waypoint_cup, dtype=np.float64)
    r = reach(P[None, :], cdm, scene.anatomy)
    tilt, depth, cable = float(r.tilt_rad[0]), float(r.depth_m[0]), float(r.cable_m[0])
    phi = float(np.arctan2(P[1], P[0]))
    s = np.array([np.sin(tilt) * np.cos(phi), np.sin(tilt) * np.sin(phi), np.cos(tilt)])
    radial = P - (P @ s) * s
    if np.linalg.norm(radial) < 1e-9:  # straight ahead: keep the home roll
        radial = np.array([1.0, 0.0, 0.0]) - s[0] * s
    x = radial / np.linalg.norm(radial)
    T_cup_cdmbase = make_transform(np.column_stack([x, np.cross(s, x), s]), depth * s)
    T_base_flange = scene.T_base_cup @ T_cup_cdmbase @ invert(scene.T_flange_cdmbase)
    arm = arm_model(scene.arm_name)
    q_arm = solve_flange_pose(arm, T_base_flange, np.asarray(scene.q_home[:6]))
    return np.concatenate([q_arm, [cable]])


def run_trial(
    path_name: str,
    waypoints_cup: FloatArray,
    *,
    seed: int,
    scene: Scene | None = None,
    settings: ExperimentSettings | None = None,
    calibration: Calibration | None = None,
    cdm: CDMModel | None = None,
    on_tick: Callable[[TickRecord], None] | None = None,
) -> TrialResult:
    """Run one trial: approach the first waypoint, then follow the path to its end.

    Errors are scored from the moment the first waypoint is reached (as the paper scores a
    traversal). ``on_tick`` receives every tick (for logs and live views).
    """
    wall0 = time.perf_counter()
    scene = scene or default_scene()
    cfg = settings or ExperimentSettings()
    kin_true = scene.kinematics(cdm)
    calib = calibration or true_calibration(scene, kin_true.cdm)
    kin = CoupledKinematics(kin_true.arm, calib.cdm, calib.T_flange_cdmbase)
    rng = np.random.default_rng(seed)

    dt = cfg.step.dt
    rate = 1.0 / dt
    arm_params = dataclasses.replace(cfg.arm, rate_hz=rate)
    q0 = start_configuration(scene, calib.cdm, waypoints_cup[0])
    arm = SimulatedArm(q0[:6], arm_params)
    cable = SimulatedCable(float(q0[6]), rate, cfg.cable)
    truth = TruthCDM(cfg.truth)
    truth.reset(cable.position)
    T_ref_base = invert(scene.T_base_ref)
    tracker = SimulatedTracker(T_ref_base, rng, cfg.tracker)

    controller = Controller(
        kin,
        paper_fixtures(kin, p_rcm=calib.p_rcm, entry_axis=calib.entry_axis, settings=cfg.fixtures),
        cfg.controller,
        objectives=(
            [CenterShaftOnRCM(calib.p_rcm, weight=cfg.center_shaft_weight)]
            if cfg.center_shaft_weight > 0
            else []
        ),
    )
    # The true fixtures, on true geometry, score violations.
    judge = paper_fixtures(
        kin_true, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis, settings=cfg.fixtures
    )
    # Judged every tick on the true state: the geometric fixtures and position limits by their
    # margins, the velocity limits by the true joint and cable speeds.
    judged = [f for f in judge if not isinstance(f, JointVelocityLimits)]
    speed_limits = next(f for f in judge if isinstance(f, JointVelocityLimits))
    path = PathState.start(calib.base_from_cup(waypoints_cup))
    T_base_cup_inv = invert(scene.T_base_cup)
    # True tip → true cup frame (the true error); tracked marker → the cup as the system believes
    # it lies (the error as the paper measures it, tracker and calibrated path alike).
    R_cb, t_cb = T_base_cup_inv[:3, :3], T_base_cup_inv[:3, 3]
    R_br, t_br = calib.T_base_ref[:3, :3], calib.T_base_ref[:3, 3]
    T_cup_ref = invert(calib.T_base_cup) @ calib.T_base_ref
    R_cr, t_cr = T_cup_ref[:3, :3], T_cup_ref[:3, 3]

    length = float(np.linalg.norm(np.diff(waypoints_cup, axis=0), axis=1).sum())
    timeout = cfg.timeout_factor * (length / cfg.step.tip_speed_mps) + 60.0

    markers: list[FloatArray] = []
    true_tips: list[FloatArray] = []
    violation_kinds = {f.name: 0 for f in judge}
    statuses: dict[str, int] = {}
    its: list[int] = []
    solves: list[float] = []
    t = 0.0
    started_at: float | None = None
    last_frame = -1
    while t < timeout:
        t += dt
        cable_before = cable.position
        arm.step()
        cable.step()
        truth.actuate(cable.position)
        q_true = np.concatenate([arm.q, [cable.position]])
        st_true = CoupledState.build(kin_true, q_true)
        true_tip = st_true.T_base_cdmbase[:3, :3] @ truth.tip() + st_true.T_base_cdmbase[:3, 3]
        tracker.observe(t, true_tip)
        frame = tracker.latest()
        marker_base = R_br @ frame.position_ref + t_br
        meas = Measurement(
            q=np.concatenate([arm.read_q(), [cable.read_length()]]),
            marker_base=marker_base,
            frame=frame.frame,
        )
        out = control_step(controller, meas, path, cfg.step)
        path = out.path
        status = out.status
        statuses[status.value] = statuses.get(status.value, 0) + 1
        if status.moves:
            arm.speed(out.dq[:6] / dt)
            cable.move_to(float(meas.q[6] + out.dq[6]))
        else:
            arm.speed(np.zeros(6))
            cable.move_to(float(meas.q[6]))
        if started_at is None and path.index >= 1:
            started_at = t
        scoring = started_at is not None
        if scoring:
            for f in judged:
                if f.margin(st_true) < -VIOLATION_TOLERANCE:
                    violation_kinds[f.name] += 1
            speed = np.append(arm.qd, (cable.position - cable_before) / dt)
            if np.any(speed > speed_limits.upper_speed + VIOLATION_TOLERANCE) or np.any(
                speed < speed_limits.lower_speed - VIOLATION_TOLERANCE
            ):
                violation_kinds[speed_limits.name] += 1
            if status.moves:
                its.append(out.result.iterations)
                solves.append(out.result.solve_time_s)
        true_cup = R_cb @ true_tip + t_cb
        if scoring:
            true_tips.append(true_cup)
            if frame.frame != last_frame and frame.visible:
                markers.append(R_cr @ frame.position_ref + t_cr)
        last_frame = frame.frame
        if on_tick is not None:
            on_tick(
                TickRecord(
                    time_s=t,
                    q=meas.q,
                    dq=out.dq,
                    marker_cup=R_cr @ frame.position_ref + t_cr,
                    true_tip_cup=true_cup,
                    goal_index=path.index,
                    status=status,
                    active=out.result.active,
                    solve_time_s=out.result.solve_time_s,
                    iterations=out.result.iterations,
                )
            )
        if status is Status.PATH_COMPLETE:
            break
    marker_arr = np.array(markers).reshape(-1, 3)
    true_arr = np.array(true_tips).reshape(-1, 3)
    errors_arr = distance_to_polyline(marker_arr, waypoints_cup) if marker_arr.size else np.zeros(0)
    true_err = distance_to_polyline(true_arr, waypoints_cup) if true_arr.size else np.zeros(0)
    return TrialResult(
        path=path_name,
        seed=seed,
        waypoints_cup=waypoints_cup,
        errors_m=errors_arr,
        true_errors_m=true_err,
        marker_cup=marker_arr,
        true_tip_cup=true_arr,
        duration_s=(t - started_at) if started_at is not None else 0.0,
        wall_s=time.perf_counter() - wall0,
        waypoints_reached=int(path.index),
        constraint_violations=int(sum(violation_kinds.values())),
        violation_kinds=violation_kinds,
        mean_iterations=float(np.mean(its)) if its else 0.0,
        mean_solve_s=float(np.mean(solves)) if solves else 0.0,
        statuses=statuses,
    )
