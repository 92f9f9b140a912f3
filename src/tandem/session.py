"""One run of a configuration, on simulated or real devices, through the same runner and supervisor.

:meth:`Session.open` builds everything from a :class:`~tandem.config.RunConfig`: the CDM model and
the path (refused before anything moves if it cannot be reached), the calibration, the devices
(the simulator's, or the adapters the file names), the controller, the supervisor and the runner.
:meth:`Session.check` reads one sample of every device and checks the fixtures at the current
pose; :meth:`Session.run` runs, logs, streams to Slicer and returns the summary.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rich.console import Console

from tandem.calibration.system import SystemCalibration
from tandem.config import RunConfig
from tandem.config.build import (
    anatomy_for,
    calibration_data,
    calibration_from_files,
    experiment_settings,
    fixture_settings,
    load_cdm,
    scene_for,
    step_settings,
    supervisor_settings,
)
from tandem.control import (
    ControllerMode,
    ControllerSettings,
    PathState,
    SolverName,
    StepSettings,
    build_controller,
    check_holdable,
    held_fixtures,
)
from tandem.control.roll import WristRoll
from tandem.control.setup import FIXTURE_KEYS, tightening_text
from tandem.errors import InvalidInputError, OutputError
from tandem.fixtures.base import Fixture, Hardness
from tandem.fixtures.lesion import LesionFixture
from tandem.hardware.interfaces import TIP_TOOL, DeviceError
from tandem.io.runlog import RunLogObserver, RunLogWriter, file_name, write_json_atomic
from tandem.kinematics import CDMModel, arm_model
from tandem.kinematics.coupled import CoupledState
from tandem.kinematics.transforms import invert
from tandem.runtime import signals
from tandem.runtime.events import Observer, RunOutcome, RunStatus
from tandem.runtime.limits import MIN_RATE_HZ
from tandem.runtime.observers import IGTLObserver, TrackedError
from tandem.runtime.runner import Devices, GoalSource, Runner
from tandem.runtime.supervisor import Supervisor
from tandem.sim.campaign import resolve_path
from tandem.sim.experiment import SimTrial, build_trial, trial_result, true_calibration
from tandem.sim.faults import warn_if_not_reached
from tandem.sim.paths import warn_if_within_tolerance
from tandem.sim.scene import Scene

FloatArray = NDArray[np.float64]

#: How far outside a hard fixture the start pose may lie [m, rad] (encoder and rounding noise).
START_POSE_TOLERANCE = 1e-5


class Session:
    """Everything one configuration runs; build it with :meth:`open`, end it with :meth:`close`."""

    def __init__(
        self,
        cfg: RunConfig,
        *,
        path_name: str,
        waypoints_cup: FloatArray,
        calibration: SystemCalibration,
        runner: Runner,
        trial: SimTrial | None,
        meta: dict[str, Any],
    ) -> None:
        self.cfg = cfg
        self.path_name = path_name
        self.waypoints_cup = waypoints_cup
        self.calibration = calibration
        self.runner = runner
        self.trial = trial
        self.meta = meta
        self._closed = False

    # -- building -------------------------------------------------------------------------------
    @classmethod
    def open(cls, cfg: RunConfig) -> Session:
        """Build the run (simulated devices, or connect to the real ones). Nothing moves yet."""
        cdm = load_cdm(cfg)
        if cfg.devices.simulated:
            return cls._open_sim(cfg, cdm)
        return cls._open_hardware(cfg, cdm)

    @classmethod
    def _open_sim(cls, cfg: RunConfig, cdm: CDMModel) -> Session:
        scene = scene_for(cfg)
        name, waypoints = resolve_path(cfg.run.path, cdm, scene)
        calibration = sim_calibration(cfg, scene, cdm)
        settings = experiment_settings(cfg)
        warn_if_within_tolerance(waypoints, settings.step.waypoint_tolerance_m, name)
        trial = build_trial(
            waypoints,
            seed=cfg.run.seed,
            scene=scene,
            settings=settings,
            calibration=calibration,
            cdm=cdm,
            path_name=name,
        )
        from tandem.sim.campaign import TrialSpec, trial_meta

        meta = trial_meta(TrialSpec(name, waypoints, cfg.run.seed), scene, settings, trial)
        meta["config"] = cfg.model_dump(mode="json")
        return cls(
            cfg,
            path_name=name,
            waypoints_cup=waypoints,
            calibration=calibration,
            runner=trial.runner,
            trial=trial,
            meta=meta,
        )

    @classmethod
    def _open_hardware(cls, cfg: RunConfig, cdm: CDMModel) -> Session:
        calibration = calibration_from_files(cfg, cdm)
        anatomy = anatomy_for(cfg)
        name, waypoints = resolve_path(cfg.run.path, cdm, anatomy)
        steps = step_settings(cfg)
        warn_if_within_tolerance(waypoints, steps.waypoint_tolerance_m, name)
        length = float(np.linalg.norm(np.diff(waypoints, axis=0), axis=1).sum())
        runner = hardware_runner(
            cfg,
            calibration,
            GoalSource(PathState.start(calibration.base_from_cup(waypoints))),
            steps=steps,
            time_limit_s=cfg.run.time_limit_s or 3.0 * length / steps.tip_speed_mps + 60.0,
        )
        return cls(
            cfg,
            path_name=name,
            waypoints_cup=waypoints,
            calibration=calibration,
            runner=runner,
            trial=None,
            meta=hardware_meta(cfg, calibration, name),
        )

    # -- checking -------------------------------------------------------------------------------
    def check(self) -> tuple[list[tuple[str, str, str]], bool]:
        """Read one sample of every device and check the fixtures at the current pose."""
        rows: list[tuple[str, str, str]] = []
        dev = self.runner.devices
        if (
            self.trial is not None
        ):  # the simulated tracker publishes its first frames (nothing moves)
            world = self.trial.world
            while world.time_s < 3 * world.tracker.params.latency_s + 2 * world.period_s:
                world.begin()
        kinds = self.cfg.devices.kinds()
        q: FloatArray | None = None
        try:
            arm = dev.arm.read()
            rows.append((f"devices.arm ({kinds['arm']})", "ok", "q = " + _deg(arm.q)))
            cable = dev.cable.read()
            rows.append(
                (f"devices.cable ({kinds['cable']})", "ok", f"cable {cable.length_m * 1e3:.3f} mm")
            )
            q = np.concatenate([arm.q, [cable.length_m]])
            tracked: FloatArray | None = None  # the tracked tip marker in the base frame [m]
            fits = True  # the tip's fit error within the supervisor's limit
            if dev.tracker is not None:
                frame = dev.tracker.read()
                tip = frame.tool(TIP_TOOL)
                detail = f"frame {frame.frame}, tip {'visible' if tip.visible else 'NOT visible'}"
                if tip.visible:
                    T = self.calibration.T_base_ref @ tip.T_ref_tool
                    tracked = np.asarray(T[:3, 3], dtype=np.float64)
                    fit_limit = self.runner.supervisor.settings.tracker_max_fit_error_m
                    detail += f", RMS fit error {tip.quality * 1e3:.3g} mm"
                    if fit_limit is not None and not tip.quality <= fit_limit:
                        fits = False
                        detail += (
                            f" (over supervisor.tracker_max_fit_error_mm = {fit_limit * 1e3:g} "
                            "mm: its frames are not believed)"
                        )
                result = "ok" if fits else "POOR FIT"
                rows.append((f"devices.tracker ({kinds['tracker']})", result, detail))
        except DeviceError as exc:
            rows.append(("devices", "FAILED", str(exc)))
            return rows, False
        if self.trial is None:
            result, detail, too_slow = self._device_traffic()
            rows.append(("device traffic", result, too_slow or detail))
            if result == "FAILED":
                return rows, False
            ok_traffic = result == "ok"
        else:
            ok_traffic = True
        cal = self.calibration
        rows.append(
            (
                "calibration",
                "ok",
                f"p_RCM {_mm(cal.p_rcm)} mm, F_Base translation {_mm(cal.T_flange_cdmbase[:3, 3])} mm"
                f" ({self.cfg.calibration.source})",
            )
        )
        configured = fixture_settings(self.cfg)
        held = held_fixtures(configured, cal)
        rows.append(("fixtures held", "ok", tightening_text(configured, held)))
        ok = ok_traffic and fits
        kin = self.runner.controller.kinematics
        try:
            state = kin.state(q)
        except InvalidInputError as exc:
            rows.append(("current pose", "FAILED", str(exc)))
            return rows, False
        ok &= _margin_rows(rows, self.runner.controller.fixtures, state, "fixture {}")
        if self.trial is not None:  # the simulator knows the truth: where the fixtures really are
            ok &= self._check_truth(rows)
        if tracked is None and dev.tracker is not None:
            rows.append(("tracked tip", "NOT CHECKED", "the tip marker is not visible"))
            ok = False
        limit = self.runner.supervisor.settings.start_tip_agreement_m
        if tracked is not None and limit is not None:
            gap = float(np.linalg.norm(tracked - state.p_tip))
            agrees = gap <= limit
            rows.append(
                (
                    "tracked tip",
                    "ok" if agrees else "DISAGREES",
                    f"{gap * 1e3:.2f} mm from the model tip (at most {limit * 1e3:g} mm, "
                    "supervisor.start_tip_agreement_mm"
                    + ("" if agrees else "; check the hand-eye calibration and the tip tool")
                    + ")",
                )
            )
            ok &= agrees
        first = cal.base_from_cup(self.waypoints_cup[:1])[0]
        rows.append(
            (
                f"path {self.path_name}",
                "ok",
                f"{len(self.waypoints_cup)} waypoints, all reachable; the model tip is "
                f"{np.linalg.norm(state.p_tip - first) * 1e3:.2f} mm from the first",
            )
        )
        return rows, ok

    def _device_traffic(self) -> tuple[str, str, str | None]:
        """Real devices: one tick's traffic with them against the period.

        Returns a table row's result and detail, and why it is too slow (None: it is not).
        Measured over holding ticks (:meth:`~tandem.runtime.runner.Runner.time_devices`); more
        than :data:`DEVICE_SHARE` of the period leaves the loop too little to meet its deadline.
        """
        rate = self.cfg.run.rate_hz
        period = 1.0 / rate
        try:
            t = self.runner.time_devices()
        except DeviceError as exc:
            return "FAILED", str(exc), None  # (--check shows it; a run is refused before it moves)
        detail = (
            f"{t.total_s * 1e3:.2f} ms of the {period * 1e3:.3g} ms period (arm "
            f"{t.arm_s * 1e3:.2f}, cable {t.cable_s * 1e3:.2f}, tracker {t.tracker_s * 1e3:.2f} "
            "ms: a holding tick's reads, and the cable's command)"
        )
        if t.total_s <= DEVICE_SHARE * period:
            return "ok", detail, None
        slowest = max(
            (
                ("devices.arm", t.arm_s),
                ("devices.cable", t.cable_s),
                ("devices.tracker", t.tracker_s),
            ),
            key=lambda kv: kv[1],
        )[0]
        highest = math.floor(DEVICE_SHARE / t.total_s)
        lower = (
            f"lower run.rate_hz to at most {highest:g} Hz"
            if highest >= MIN_RATE_HZ
            else f"even {MIN_RATE_HZ:g} Hz, the lowest rate, is too fast for them"
        )
        why = (
            f"one tick's traffic with the devices takes {detail}, more than "
            f"{DEVICE_SHARE:.0%} of it at run.rate_hz = {rate:g}: the loop would miss its "
            f"deadlines ({slowest} the slowest); {lower}"
        )
        return "TOO SLOW", detail, why

    def _check_truth(self, rows: list[tuple[str, str, str]]) -> bool:
        """Simulation only: the true fixtures' margins at the true pose, as the scorer judges them.

        A calibration (or an entry axis) that puts the believed fixtures elsewhere passes the
        believed checks above and shows here.
        """
        assert self.trial is not None
        # A lesion is judged on the true CDM's points, in the run.
        judged = [f for f in self.trial.scorer.judged if not isinstance(f, LesionFixture)]
        ok = _margin_rows(
            rows,
            judged,
            self.trial.world.true_state,
            "true {} (simulator)",
            "; the believed setup (calibration, entry_axis_ref) is not the true one",
        )
        # Where the path really lies: the believed cup frame against the true one.
        believed = self.calibration.base_from_cup(self.waypoints_cup)
        T = self.trial.scorer.T_base_cup_true
        true = self.waypoints_cup @ T[:3, :3].T + T[:3, 3]
        offset = float(np.linalg.norm(believed - true, axis=1).max())
        placed = offset <= PATH_PLACEMENT_LIMIT_M
        rows.append(
            (
                "true path (simulator)",
                "ok" if placed else "MISPLACED",
                f"at most {offset * 1e3:.3f} mm from where the true cup puts it (at most "
                f"{PATH_PLACEMENT_LIMIT_M * 1e3:g} mm)"
                + (
                    ""
                    if placed
                    else "; the believed cup frame (calibration, entry_axis_ref, "
                    "cup_x_axis_ref) is not the true one"
                ),
            )
        )
        return ok and placed

    def check_start_pose(self) -> None:
        """Refuse (before anything moves) to start from a pose outside a hard fixture.

        Raises:
            InvalidInputError: the current pose lies outside a hard fixture or the kinematic
                model; the message names the fixtures, their margins and the keys that set them.

        """
        _stop_if_requested()  # (a Ctrl-C while connecting: nothing is read or sent)
        dev = self.runner.devices
        try:
            q = np.concatenate([dev.arm.read().q, [dev.cable.read().length_m]])
        except DeviceError:
            return  # the run itself reports the device (its first read fails: nothing moves)
        try:
            state = self.runner.controller.kinematics.state(q)
        except InvalidInputError as exc:
            raise InvalidInputError(
                f"the current pose is outside the kinematic model ({exc}); nothing moved"
            ) from None
        outside = []
        for f in self.runner.controller.fixtures:
            if not f.enabled or f.hardness is not Hardness.HARD:
                continue
            margin = f.margin(state)
            if margin < -START_POSE_TOLERANCE:
                shown = f.describe_margin(state, margin)
                outside.append(
                    f"{f.name!r} ({shown}; set by {FIXTURE_KEYS.get(f.name, 'fixtures')})"
                )
        if outside:
            raise InvalidInputError(
                "the current pose lies outside the hard fixture"
                + ("s " if len(outside) > 1 else " ")
                + "; ".join(outside)
                + ": nothing moved. Bring the robot inside (tandem run --check shows every "
                "margin) or change the limits"
            )
        for f in self.runner.controller.fixtures:  # (what no fixture keeps: said, not refused)
            if f.enabled and isinstance(f, LesionFixture):
                said = f.warn_if_unkept(state)
                if said is not None:  # (and kept in meta.json)
                    self.meta.setdefault("start_warnings", []).append(said)
        cfg = self.cfg
        configured = fixture_settings(cfg)
        check_holdable(
            self.runner.controller,
            state,
            cfg.run.rate_hz,
            cfg.fixtures.arm_speed_scale,
            configured=configured,
            held=held_fixtures(configured, self.calibration),
        )
        if self.trial is None:  # the simulator checked its own start (build_trial)
            ctrl = self.runner.controller
            wrist = WristRoll.of(ctrl.kinematics, self.calibration.T_base_cup, ctrl.fixtures)
            wrist.check(q, self.waypoints_cup, path=self.path_name, hardware=True)
            self.runner.warm_up(state, q)  # real devices keep time: the first tick must too
            result, detail, too_slow = self._device_traffic()
            if result == "FAILED":  # (a latched drive error would stop the first tick, moving)
                raise InvalidInputError(
                    f"the devices failed while their traffic was timed ({detail}); nothing moved"
                )
            if too_slow:
                raise InvalidInputError(f"{too_slow}; nothing moved")
            _stop_if_requested()

    # -- running --------------------------------------------------------------------------------
    def run(
        self,
        *,
        out_dir: Path | None = None,
        json_file: Path | None = None,
        console: Console | None = None,
        observers: list[Observer] | None = None,
    ) -> dict[str, Any]:
        """Run to the end; log, stream, and write the summary on every exit path.

        Raises:
            InvalidInputError: the current pose lies outside a hard fixture (nothing moved, nothing
                was written).

        """
        self.check_start_pose()
        runner = self.runner
        extra: list[Observer] = list(observers or [])
        tracked: TrackedError | None = None
        if self.trial is None:
            tracked = TrackedError()
            extra.append(tracked)
        # The server first: a port it cannot bind refuses the run before its directory exists.
        streamer = None
        if self.cfg.igtl.port is not None:
            from tandem.hardware.igtl import IGTLSettings, IGTLStreamer

            streamer = IGTLStreamer(
                IGTLSettings(
                    port=self.cfg.igtl.port, host=self.cfg.igtl.host, rate_hz=self.cfg.igtl.rate_hz
                )
            )
            streamer.start()
            if console is not None:
                console.print(
                    f"OpenIGTLink: streaming on {self.cfg.igtl.host}:{self.cfg.igtl.port}"
                )
            extra.append(IGTLObserver(streamer))
        log: RunLogObserver | None = None
        if out_dir is not None:
            try:
                writer = RunLogWriter(
                    out_dir / f"run-{file_name(self.path_name)}", self.meta, self.waypoints_cup
                )
            except BaseException:
                if streamer is not None:
                    streamer.stop()
                raise
            self._log_opened(writer.directory)
            truth = self.trial.scorer.true_tip if self.trial is not None else None
            log = RunLogObserver(writer, true_tip_cup=truth, extra=self._log_extra(), close=False)
            extra.append(log)
        runner.observers.extend(extra)
        wall0 = time.perf_counter()
        outcome: RunOutcome | None = None
        try:
            outcome = runner.run()
        finally:
            if streamer is not None:
                streamer.stop()
            if outcome is None:  # pragma: no cover - the runner returns on every exit path
                outcome = RunOutcome(RunStatus.STOPPED, "internal error", 0, 0.0, 0, 0, {})
            summary = self._summary(outcome, tracked, time.perf_counter() - wall0)
            log_error: OutputError | None = None
            if log is not None:
                try:
                    log.writer.close(
                        summary, status=outcome.status.value, stop_reason=outcome.stop_reason
                    )
                except OutputError as exc:  # (a full disk): the --json file may be elsewhere
                    log_error = exc
                    summary["log_error"] = str(exc)  # (the run's own status stands)
                summary["run_directory"] = str(log.writer.directory)
            if json_file is not None:
                try:
                    write_json_atomic(json_file, summary)
                except OSError as exc:
                    raise OutputError(
                        f"cannot write {json_file}: {exc.strerror or exc}"
                        + (f"; and {log_error}" if log_error is not None else "")
                    ) from None
                summary["json_file"] = str(json_file)
        if log_error is not None and (
            outcome.error is None or isinstance(outcome.error, OutputError)
        ):
            raise log_error  # (it says the most: the table's error, and meta.json's where it failed)
        if outcome.error is not None:
            raise outcome.error
        return summary

    def _log_opened(self, directory: Path) -> None:
        """The run directory exists (subclasses add their files)."""
        del directory

    def _log_extra(self) -> Callable[[], tuple[FloatArray | None, FloatArray | None]] | None:
        """The log's per-tick command and force columns (none for path following)."""
        return None

    def _summary(
        self, outcome: RunOutcome, tracked: TrackedError | None, wall_s: float
    ) -> dict[str, Any]:
        base: dict[str, Any] = {
            "status": outcome.status.value,
            "stop_reason": outcome.stop_reason,
            "kind": "simulation" if self.trial is not None else "hardware",
            "path": self.path_name,
            "controller": self.cfg.controller.mode,
            "waypoints_reached": outcome.waypoints_reached,
            "waypoints_total": outcome.waypoints_total,
            "duration_s": outcome.duration_s,
            "wall_s": wall_s,
            "ticks": outcome.ticks,
            "statuses": outcome.statuses,
            "regularised_ticks": outcome.regularised_ticks,
        }
        if self.trial is not None:
            warn_if_not_reached(self.trial.world.faults, [outcome.duration_s])
            result = trial_result(
                self.path_name,
                self.cfg.run.seed,
                self.waypoints_cup,
                self.trial,
                outcome,
                wall_s,
                ControllerMode.parse(self.cfg.controller.mode),
            ).summary()
            return {**result, **base}
        assert tracked is not None
        return {**base, **tracked.summary(), "constraint_violations": None}

    def close(self) -> None:
        """Stop and disconnect every device (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for device in self.runner.devices.all():
            try:
                device.close()
            except Exception:
                continue


#: One tick's traffic with real devices may take at most this share of the control period.
DEVICE_SHARE = 0.6


def sim_calibration(cfg: RunConfig, scene: Scene, cdm: CDMModel) -> SystemCalibration:
    """The controller's calibration of a simulated setup (``calibration.source``)."""
    source = cfg.calibration.source
    if source == "truth":
        return true_calibration(scene, cdm)
    if source == "simulated":
        from tandem.sim.calibrated import calibrate_setup

        seed = cfg.calibration.seed if cfg.calibration.seed is not None else cfg.run.seed
        return calibrate_setup(scene, seed=seed, data=calibration_data(cfg)).calibration
    return calibration_from_files(cfg, cdm)


def hardware_runner(
    cfg: RunConfig,
    calibration: SystemCalibration,
    goals: GoalSource,
    *,
    steps: StepSettings,
    time_limit_s: float | None,
    extra_fixtures: Sequence[Fixture] = (),
) -> Runner:
    """The runner on the real devices the configuration names (connected here)."""
    kin = calibration.kinematics(_arm_name(cfg))
    controller = build_controller(
        kin,
        p_rcm=calibration.p_rcm,
        entry_axis=calibration.entry_axis,
        mode=ControllerMode.parse(cfg.controller.mode),
        fixtures=held_fixtures(fixture_settings(cfg), calibration),
        settings=ControllerSettings(
            solver=SolverName.parse(cfg.controller.solver), servo_lag=_servo_lag(cfg)
        ),
        extra_fixtures=extra_fixtures,
    )
    _check_igtl_port(cfg)
    return Runner(
        devices=open_devices(cfg),
        controller=controller,
        goals=goals,
        step_settings=steps,
        supervisor=Supervisor(
            kin, controller.fixtures, steps.dt, supervisor_settings(cfg, _servo_lag(cfg))
        ),
        T_base_ref=calibration.T_base_ref,
        T_base_cup=calibration.T_base_cup,
        time_limit_s=time_limit_s,
    )


def _servo_lag(cfg: RunConfig) -> float:
    """The real arm's servo lag (``devices.arm.servo_lag``; 0 for an arm without the key)."""
    return float(getattr(cfg.devices.arm, "servo_lag", 0.0))


def hardware_meta(cfg: RunConfig, calibration: SystemCalibration, name: str) -> dict[str, Any]:
    """The run log's metadata of a run on real devices."""
    return {
        "kind": "hardware",
        "path": name,
        "seed": None,
        "controller": cfg.controller.mode,
        "config": cfg.model_dump(mode="json"),
        "scene": {
            "arm": _arm_name(cfg),
            "T_flange_cdmbase": calibration.T_flange_cdmbase,
            "T_base_cup": calibration.T_base_cup,
            "T_base_ref": calibration.T_base_ref,
            "anatomy": dataclasses.asdict(anatomy_for(cfg)),
        },
        "controller_calibration": {
            "T_flange_cdmbase": calibration.T_flange_cdmbase,
            "T_base_cup": calibration.T_base_cup,
            "T_base_ref": calibration.T_base_ref,
            "cdm": calibration.cdm.params.to_dict(),
        },
        # The fixtures as the controller and the supervisor hold them (tightened).
        "in_effect": {
            "fixtures": dataclasses.asdict(held_fixtures(fixture_settings(cfg), calibration))
        },
        **({"start_warnings": [off]} if (off := watchdog_off(cfg)) is not None else {}),
    }


class WatchdogOffWarning(UserWarning):
    """``devices.arm.watchdog_hz = 0``: nothing stops the arm when the host stalls."""


def watchdog_off(cfg: RunConfig) -> str | None:
    """What a real arm's switched-off watchdog means, or None where it is on (or simulated)."""
    if getattr(cfg.devices.arm, "watchdog_hz", None) != 0:
        return None
    return (
        "devices.arm.watchdog_hz = 0 switches the UR's watchdog off: if this host stalls (a "
        "hung process, a cable pulled), nothing on this side stops the arm at its last joint "
        "speeds (only a protective or emergency stop does); leave it out for the default 20 Hz"
    )


def _arm_name(cfg: RunConfig) -> str:
    return cfg.devices.arm.model if cfg.devices.arm.kind == "ur_rtde" else "ur5"


def _check_igtl_port(cfg: RunConfig) -> None:
    """Bind the OpenIGTLink port once, before any device connects (the run binds it again).

    A port in use was refused only once every device had connected and the EPOS had homed.
    """
    if cfg.igtl.port is None:
        return
    from tandem.hardware.igtl import IGTLSettings, IGTLStreamer

    streamer = IGTLStreamer(IGTLSettings(port=cfg.igtl.port, host=cfg.igtl.host))
    try:
        streamer.start()
    except DeviceError as exc:
        raise InvalidInputError(f"igtl.port: {exc}") from None
    streamer.stop()


def open_devices(cfg: RunConfig) -> Devices:
    """Connect to the real devices the configuration names (closing them again on failure).

    Every device's settings are checked first (rates, tools, ROM files, ...), so that a wrong
    value is named before any device is connected; then they connect, the arm first.
    """
    from tandem.hardware import epos, ndi, ur
    from tandem.runtime.pacing import RealTimePacer

    d = cfg.devices
    period = 1.0 / cfg.run.rate_hz
    key = "devices.arm"
    try:
        arm_cfg = d.arm
        assert arm_cfg.kind == "ur_rtde"
        if arm_cfg.frequency_hz is not None and abs(arm_cfg.frequency_hz - cfg.run.rate_hz) > 1e-9:
            raise InvalidInputError(
                f"devices.arm.frequency_hz = {arm_cfg.frequency_hz:g} differs from run.rate_hz = "
                f"{cfg.run.rate_hz:g}: the loop runs at the arm's rate; set one of them"
            )
        arm_settings = arm_cfg.settings()
        off = watchdog_off(cfg)
        if off is not None:
            warnings.warn(off, WatchdogOffWarning, stacklevel=2)
        if cfg.run.rate_hz > arm_settings.series.rate_hz:
            raise InvalidInputError(
                f"run.rate_hz = {cfg.run.rate_hz:g} is above the {arm_settings.series.name} "
                f"controller's {arm_settings.series.rate_hz:g} Hz (devices.arm.series = "
                f"{arm_cfg.series!r}): the loop runs at the arm's rate"
            )
        arm_settings = dataclasses.replace(arm_settings, frequency_hz=cfg.run.rate_hz)
        _check_acceleration(cfg, arm_settings.acceleration_rad_s2)
        key = "devices.cable"
        cable_cfg = d.cable
        assert cable_cfg.kind == "epos"
        cable_settings = cable_cfg.settings(cfg.fixtures.cable_min_mm, cfg.fixtures.cable_max_mm)
        drive_mm_s = (
            cable_cfg.profile_velocity_rpm
            / 60.0
            / cable_cfg.gear_ratio
            * cable_cfg.cable_mm_per_rev
        )
        if drive_mm_s < cfg.fixtures.cable_speed_mm_s:
            needed_rpm = math.ceil(
                cfg.fixtures.cable_speed_mm_s
                * 60.0
                * cable_cfg.gear_ratio
                / cable_cfg.cable_mm_per_rev
            )
            raise InvalidInputError(
                f"devices.cable.profile_velocity_rpm = {cable_cfg.profile_velocity_rpm} moves the "
                f"cable at {drive_mm_s:.3g} mm/s (through gear_ratio = {cable_cfg.gear_ratio:g} "
                f"at cable_mm_per_rev = {cable_cfg.cable_mm_per_rev:g}), slower than "
                f"fixtures.cable_speed_mm_s = {cfg.fixtures.cable_speed_mm_s:g} that the "
                "controller plans with: the drive would lag every cable step; raise the profile "
                f"velocity to at least {needed_rpm} rpm or lower fixtures.cable_speed_mm_s"
            )
        key = "devices.tracker"
        tracker_cfg = d.tracker
        assert tracker_cfg.kind == "ndi"
        if TIP_TOOL not in tracker_cfg.tool_names:
            raise InvalidInputError(
                f"devices.tracker.tool_names = {tracker_cfg.tool_names}: one tool must be named "
                f"{TIP_TOOL!r} (the marker on the CDM tip)"
            )
        tracker_settings = tracker_cfg.settings()
        tracker_settings.validate()  # the ROM files exist and can be read
    except InvalidInputError as exc:
        message = str(exc)
        raise InvalidInputError(
            message if message.startswith(("devices.", "run.")) else f"{key}: {message}"
        ) from None
    # Every device's library before the first connects (the arm's uploads its control script).
    for key, module in (("devices.arm", ur), ("devices.cable", epos), ("devices.tracker", ndi)):
        try:
            module.require_library()
        except DeviceError as exc:
            raise InvalidInputError(f"{key}: {exc}") from None
    opened: list[Any] = []
    try:
        with signals.escalating():  # a connect that hangs: a second Ctrl-C ends it
            key = "devices.arm"
            arm = ur.URArm(arm_settings)
            opened.append(arm)
            _stop_if_requested()
            key = "devices.cable"
            cable = epos.EPOSCable(cable_settings)
            opened.append(cable)
            _stop_if_requested()
            key = "devices.tracker"
            tracker = ndi.NDITrackerDevice(tracker_settings)
            opened.append(tracker)
            _stop_if_requested()
        pacer = arm.pacer() if hasattr(arm, "pacer") else RealTimePacer(period)
        return Devices(arm=arm, cable=cable, tracker=tracker, pacer=pacer)
    except DeviceError as exc:
        _close_all(opened)
        _stop_if_requested()  # a connect that a Ctrl-C broke off ("Interrupted system call")
        raise InvalidInputError(f"{key}: {exc}") from None
    except BaseException:
        _close_all(opened)
        raise


def _check_acceleration(cfg: RunConfig, acceleration: float) -> None:
    """Refuse a ``speedJ`` acceleration too low to reach (or leave) the allowed speed in a period.

    The controller and the supervisor plan each step as the arm's motion within its period
    (with ``servo_lag`` of the last velocity): an arm that takes longer to change its speed
    goes on moving after a hold, where nothing checked it (0.5 rad/s² coasts 0.1 rad from
    0.31 rad/s).
    """
    from tandem.hardware.ur import UR_JOINT_ACCELERATION_MAX_RAD_S2 as UR_ACCELERATION_MAX

    rate = cfg.run.rate_hz
    rated = float(np.max(arm_model(_arm_name(cfg)).limits.speed))
    speed = rated * cfg.fixtures.arm_speed_scale
    needed = speed * rate
    if acceleration >= needed:
        return
    # Only the remedies that exist: speedJ's acceleration is at most the UR's 40 rad/s².
    top = UR_ACCELERATION_MAX
    if needed <= top:
        remedy = (
            f"set it to at least {math.ceil(needed * 10) / 10:g} (speedJ takes at most {top:g}), "
            f"or lower fixtures.arm_speed_scale to at most "
            f"{math.floor(acceleration / (rated * rate) * 1e4) / 1e4:g}"
        )
    else:
        remedy = (
            f"even speedJ's most, {top:g} rad/s², is too little: lower fixtures.arm_speed_scale to "
            f"at most {math.floor(top / (rated * rate) * 1e4) / 1e4:g} or run.rate_hz to at most "
            f"{math.floor(top / speed):g} (with acceleration_rad_s2 = {top:g})"
        )
    raise InvalidInputError(
        f"devices.arm.acceleration_rad_s2 = {acceleration:g} takes {speed / acceleration:.3g} s to "
        f"reach or leave the fastest joint speed the fixtures allow ({speed:.3g} rad/s, "
        f"fixtures.arm_speed_scale = {cfg.fixtures.arm_speed_scale:g}), not one "
        f"{1e3 / rate:.3g} ms period as the controller and the supervisor plan: the arm would "
        f"coast up to {speed**2 / (2 * acceleration):.3g} rad after a hold; {remedy}"
    )


def _stop_if_requested() -> None:
    """Raise :class:`KeyboardInterrupt` if Ctrl-C or SIGTERM came (connecting goes no further).

    Inside :func:`tandem.runtime.signals.catching` a signal only sets a flag; a connect in
    progress finishes, then what was opened is closed and nothing more is done.
    """
    received = signals.requested()
    if received is not None:
        raise KeyboardInterrupt(f"{received} received while connecting")


def _close_all(devices: list[Any]) -> None:
    for device in reversed(devices):
        try:
            device.close()
        except Exception:
            continue


def _deg(q: FloatArray) -> str:
    return "[" + ", ".join(f"{math.degrees(v):.2f}" for v in q) + "] deg"


def _mm(p: FloatArray) -> str:
    return "(" + ", ".join(f"{v * 1e3:.2f}" for v in p) + ")"


__all__ = ["Session", "arm_model", "invert", "open_devices"]


#: ``--check`` on simulated devices: the believed path may lie this far from the true one [m]
#: (the simulated calibrations place it within about 0.5 mm; a cup frame turned about the entry
#: axis, a missing ``cup_x_axis_ref``, puts it millimetres off).
PATH_PLACEMENT_LIMIT_M = 0.002


def _margin_rows(
    rows: list[tuple[str, str, str]],
    fixtures: Sequence[Fixture],
    state: CoupledState,
    label: str,
    outside_note: str = "",
) -> bool:
    """A ``--check`` row per fixture with named margins at ``state``; whether all hold.

    A fixture holds as a run's start judges it: its margin at least ``-START_POSE_TOLERANCE``
    (a pose the tool placed on a fixture's edge reads ``-0.000`` and holds).
    """
    ok = True
    for f in fixtures:
        margin = f.margin(state)
        margins = f.named_margins(state, margin)
        if not margins:
            continue
        bad = not margin >= -START_POSE_TOLERANCE
        shown = ", ".join(f"{k} {v:.3f}" for k, v in margins.items())
        rows.append(
            (
                label.format(f.name),
                "ok" if not bad else "OUTSIDE",
                shown + (outside_note if bad else ""),
            )
        )
        ok &= not bad
    return ok
