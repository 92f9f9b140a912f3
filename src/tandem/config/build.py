"""From a run configuration to what runs: settings (SI), the scene, the path, the calibration, devices.

The simulated and the real runs share everything here but the devices themselves: the same
controller, fixtures, supervisor, goal and runner are built from the same keys.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.anatomy import Anatomy
from tandem.calibration.pivot import PivotMethod
from tandem.calibration.system import SystemCalibration, compose, cup_frame_ref, jig_to_cdmbase
from tandem.calibration.uncertainty import (
    MIN_DOF,
    MIN_HANDEYE_POSES,
    MIN_PIVOT_POSES,
    MIN_SPHERE_PIVOT_POSES,
    fixture_uncertainty,
    handeye_dof,
    pivot_dof,
)
from tandem.config.model import RunConfig
from tandem.control import (
    ControllerMode,
    ControllerSettings,
    FixtureSettings,
    JacobianMode,
    SolverName,
    StepSettings,
    TrackerLossPolicy,
    TrackingMode,
)
from tandem.control.estimation import AdaptiveSettings, PlaySettings, TipFilterSettings
from tandem.errors import InvalidInputError, UnknownNameError
from tandem.kinematics import CDMModel, CDMParameters, default_cdm
from tandem.runtime.supervisor import SupervisorSettings
from tandem.sim.calibration_data import CalibrationDataParameters
from tandem.sim.devices import ArmSimParameters, TrackerSimParameters
from tandem.sim.experiment import ExperimentSettings
from tandem.sim.faults import FaultSchedule
from tandem.sim.scene import Scene, default_scene
from tandem.sim.truth_cdm import TruthCDMParameters
from tandem.sim.world import SimDeviceSettings
from tandem.units import m_from_mm

FloatArray = NDArray[np.float64]


def step_settings(cfg: RunConfig) -> StepSettings:
    """Gains, speed, tolerance and period."""
    c = cfg.controller
    return StepSettings(
        dt=1.0 / cfg.run.rate_hz,
        kp=c.kp,
        kd=c.kd,
        tip_speed_mps=c.tip_speed_mm_s * 1e-3,
        waypoint_tolerance_m=c.waypoint_tolerance_mm * 1e-3,
        on_tracker_loss=TrackerLossPolicy(c.on_tracker_loss),
    )


def fixture_settings(cfg: RunConfig) -> FixtureSettings:
    """The paper's fixtures in SI."""
    f = cfg.fixtures
    return FixtureSettings(
        rcm_radius_m=f.rcm_radius_mm * 1e-3,
        rcm_planes=f.rcm_planes,
        theta_tol_rad=float(np.deg2rad(f.axis_tolerance_deg)),
        wall_depth_m=f.wall_depth_mm * 1e-3,
        cable_range_m=cable_range_m(cfg),
        cable_speed_mps=f.cable_speed_mm_s * 1e-3,
        arm_speed_scale=f.arm_speed_scale,
        calibration_confidence=cfg.calibration.confidence,
    )


def sim_device_settings(cfg: RunConfig) -> SimDeviceSettings:
    """The simulated devices' assumptions and the injected faults."""
    s = cfg.sim
    given = cfg.faults.model_dump()
    given["tracker_jump_m"] = given.pop("tracker_jump_mm") * 1e-3
    faults = FaultSchedule(**given)
    return SimDeviceSettings(
        truth=dataclasses.replace(
            TruthCDMParameters(),
            backlash_m=s.truth.backlash_mm * 1e-3,
            manufacturing=s.truth.manufacturing,
            friction=s.truth.friction,
            plastic_per_rad2=s.truth.plastic_mm_per_rad2 * 1e-3,
            twist_rad=float(np.deg2rad(s.truth.twist_deg)),
        ),
        arm=dataclasses.replace(ArmSimParameters(), rate_hz=cfg.run.rate_hz),
        tracker=dataclasses.replace(
            TrackerSimParameters(),
            noise_rms_m=s.tracker.noise_rms_mm * 1e-3,
            rate_hz=s.tracker.rate_hz,
            latency_s=s.tracker.latency_ms * 1e-3,
            dropout_rate_hz=s.tracker.dropout_rate_hz,
        ),
        faults=faults,
    )


#: The simulated tracker may be this much noisier than the adaptive filter assumes before it is
#: warned about: the filter takes a frame farther than 4 of its assumed sigmas for an outlier.
NOISE_MISMATCH = 1.5


def experiment_settings(cfg: RunConfig) -> ExperimentSettings:
    """Everything a simulated trial needs besides the path and the seed.

    A simulated tracker noisier than the adaptive filter assumes is warned about
    (:class:`NoiseMismatchWarning`).
    """
    c = cfg.controller
    simulated = cfg.sim.tracker.noise_rms_mm
    if c.jacobian == "adaptive" and simulated > NOISE_MISMATCH * c.tracker_noise_mm:
        warnings.warn(
            f"sim.tracker.noise_rms_mm = {simulated:g} is more than {NOISE_MISMATCH:g} times "
            f"the controller.tracker_noise_mm = {c.tracker_noise_mm:g} that the adaptive filter "
            "assumes: it takes most frames for outliers and restarts on the raw marker, and the "
            f"run is slower and less accurate than it can be; set controller.tracker_noise_mm = "
            f"{simulated:g}",
            NoiseMismatchWarning,
            stacklevel=2,
        )
    return ExperimentSettings(
        step=step_settings(cfg),
        fixtures=fixture_settings(cfg),
        controller=ControllerSettings(solver=SolverName.parse(c.solver)),
        mode=ControllerMode.parse(c.mode),
        jacobian=JacobianMode.parse(c.jacobian),
        tracking=None if c.tracking == "auto" else TrackingMode.parse(c.tracking),
        adaptive=adaptive_settings(cfg),
        devices=sim_device_settings(cfg),
        supervisor=supervisor_settings(cfg),
        time_limit_s=cfg.run.time_limit_s,
    )


def settings_in_effect(cfg: RunConfig, scene: Scene | None = None) -> str:
    """What a simulated trial of ``cfg`` (in ``scene``) runs with, as JSON, less what has no effect.

    Two configurations with the same text run the same trial. Left out: the adaptive
    estimators' settings with the static Jacobian, ``kd`` with path tracking, the tracking mode
    as the Jacobian mode chooses it (``auto``), the devices, streaming and teleoperation tables,
    and, with ``calibration.source = 'truth'``, the calibration's keys but its CDM.
    """
    from tandem.io.runlog import json_text, jsonable
    from tandem.sim.experiment import tracking_mode

    settings = experiment_settings(cfg)
    settings = dataclasses.replace(settings, tracking=tracking_mode(settings))
    if settings.jacobian is JacobianMode.STATIC:
        settings = dataclasses.replace(settings, adaptive=AdaptiveSettings())
    if settings.tracking is TrackingMode.PATH:  # the path tracker has no damping term
        settings = dataclasses.replace(
            settings, step=dataclasses.replace(settings.step, kd=StepSettings().kd)
        )
    used = cfg.model_dump(mode="json", exclude={"calibration", "devices", "igtl", "teleop"})
    used.pop("controller", None)  # as experiment_settings reads it (above)
    if cfg.calibration.source == "truth":
        used["sim"].pop("calibration", None)
        calibration: Any = {"cdm": cfg.calibration.cdm}
    else:
        calibration = cfg.calibration.model_dump(mode="json")
    return json_text(
        {
            "settings": jsonable(dataclasses.asdict(settings)),
            "scene": jsonable(dataclasses.asdict(scene or scene_for(cfg))),
            "config": used,
            "calibration": calibration,
        }
    )


def supervisor_settings(cfg: RunConfig, servo_lag: float = 0.0) -> SupervisorSettings:
    """The supervisor's limits (``servo_lag``: the arm servo's, as the controller knows it)."""
    s = cfg.supervisor
    return SupervisorSettings(
        tracker_max_age_s=s.tracker_max_age_s,
        tracker_loss_stop_s=s.tracker_loss_stop_s,
        hold_stop_s=s.hold_stop_s,
        stall_stop_s=s.stall_stop_s,
        cable_speed_mps=s.cable_speed_mm_s * 1e-3,
        reading_speed_factor=s.reading_speed_factor,
        step_resolution_m=s.step_resolution_mm * 1e-3,
        servo_lag=servo_lag,
        start_tip_agreement_m=s.start_tip_agreement_mm * 1e-3,
        tip_jump_m=s.tip_jump_mm * 1e-3,
        tip_drift_m=s.tip_drift_mm * 1e-3,
        tracker_max_fit_error_m=s.tracker_max_fit_error_mm * 1e-3,
    )


def adaptive_settings(cfg: RunConfig) -> AdaptiveSettings:
    """The adaptive feedback's settings (the cable's speed and range from the fixtures)."""
    f = fixture_settings(cfg)
    return AdaptiveSettings(
        tip=TipFilterSettings(measurement_noise_m=cfg.controller.tracker_noise_mm * 1e-3),
        play=PlaySettings(max_width_m=cfg.controller.max_play_mm * 1e-3),
        cable_speed_mps=f.cable_speed_mps,
        cable_range_m=f.cable_range_m,
    )


def calibration_data(cfg: RunConfig) -> CalibrationDataParameters:
    """The simulated calibration runs' sizes and noise.

    The CDM's bending samples cover the cable range the run uses (``fixtures.cable_max_mm``),
    at least the paper's 0-5 mm: a model fitted over 0-5 mm is valid only there.
    """
    c = cfg.sim.calibration
    default = CalibrationDataParameters()
    return dataclasses.replace(
        default,
        cdm_cable_max_m=max(default.cdm_cable_max_m, cfg.fixtures.cable_max_mm * 1e-3),
        noise_rms_m=c.tracker_noise_mm * 1e-3,
        rotation_noise_rms_rad=float(np.deg2rad(c.rotation_noise_deg)),
        pivot_poses=c.pivot_poses,
        handeye_poses=c.handeye_poses,
        handeye_rotation_rad=float(np.deg2rad(c.handeye_rotation_deg)),
    )


def anatomy_for(cfg: RunConfig) -> Anatomy:
    """The workspace limits of the configured fixtures (the rest: the default anatomy)."""
    return fixture_settings(cfg).workspace(Anatomy())


def scene_for(cfg: RunConfig) -> Scene:
    """The simulated setup, with the workspace limits of the configured fixtures.

    An RCM wider than the simulated screw hole leaves room for is warned about
    (:class:`BoneNotJudgedWarning`).
    """
    scene = dataclasses.replace(default_scene(), anatomy=anatomy_for(cfg))
    hole = scene.anatomy.hole_diameter_m
    shaft = default_cdm().params.outer_diameter_m
    room = (hole - shaft) / 2.0
    if cfg.fixtures.rcm_radius_mm * 1e-3 > room + 1e-12:
        warnings.warn(
            f"fixtures.rcm_radius_mm = {cfg.fixtures.rcm_radius_mm:g} lets the shaft's axis that "
            f"far from the screw hole's centre, but the simulated hole ({hole * 1e3:g} mm) "
            f"leaves the {shaft * 1e3:g} mm CDM {room * 1e3:g} mm: the shaft may press on the "
            "bone around the hole, which the simulator does not judge (it judges the RCM as "
            "configured)",
            BoneNotJudgedWarning,
            stacklevel=2,
        )
    return scene


def cable_range_m(cfg: RunConfig) -> tuple[float, float]:
    """The configured cable range [m]; divided, so that 18 mm is the model's 0.018 m exactly."""
    return float(m_from_mm(cfg.fixtures.cable_min_mm)), float(m_from_mm(cfg.fixtures.cable_max_mm))


def load_cdm(cfg: RunConfig) -> CDMModel:
    """The controller's CDM model: the shipped stand-in or a parameter file."""
    name = cfg.calibration.cdm
    model = default_cdm() if name == "standin" else CDMModel(_load_cdm_file(name))
    p = model.params
    lo, hi = cable_range_m(cfg)
    if lo < p.cable_min_m or hi > p.cable_max_m:  # the same test as the cable's position limits
        raise InvalidInputError(
            f"fixtures.cable_min_mm..cable_max_mm = {cfg.fixtures.cable_min_mm:g}.."
            f"{cfg.fixtures.cable_max_mm:g} mm lies outside the CDM model's valid range "
            f"{p.cable_min_m * 1e3:g}..{p.cable_max_m * 1e3:g} mm ({name})"
        )
    return model


def _load_cdm_file(name: str) -> CDMParameters:
    try:
        return CDMParameters.load(name)
    except OSError as exc:
        raise InvalidInputError(
            f"calibration.cdm = {name!r}: cannot read it: {exc.strerror}"
        ) from None
    except InvalidInputError as exc:  # the file's own message, with the key that named it
        raise InvalidInputError(f"calibration.cdm = {name!r}: {exc}") from None


def _read_json(key: str, name: str) -> dict[str, Any]:
    try:
        data = json.loads(Path(name).read_text(encoding="utf-8"))
    except OSError as exc:
        # A --set value is read from the working directory, a file's from the file's folder.
        where = (
            f" (read from the working directory, {Path.cwd()}: a path in a configuration file "
            "is read from the file's folder, one given with --set from here)"
            if not Path(name).is_absolute()
            else ""
        )
        raise InvalidInputError(
            f"{key} = {name!r}: cannot read it: {exc.strerror}{where}"
        ) from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidInputError(f"{key} = {name!r} is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise InvalidInputError(f"{key} = {name!r} must hold a JSON object")
    return data


def _matrix_m(key: str, data: dict[str, Any], field: str) -> FloatArray:
    from tandem._validate import as_transform

    if field not in data:
        raise InvalidInputError(f"{key}: the file lacks {field!r} (a 4x4, translation in mm)")
    try:
        T = np.array(data[field], dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{key}: {field} must be a 4x4 matrix of numbers") from None
    if T.shape == (4, 4):
        T = _mm_to_m(T)
    return as_transform(f"{key} {field}", T)


def _refuse_metres(key: str, field: str, position_m: FloatArray) -> None:
    """A calibrated position this close to its frame's origin was written in metres.

    The screw hole lies tens of millimetres or more from the reference body, the jig (the CDM's
    tip) from the flange, the robot's base from the tracker (the pose files' own check).
    """
    from tandem.calibration.poses import METRES_SUSPECT_M

    distance = float(np.linalg.norm(position_m))
    if distance < METRES_SUSPECT_M:
        raise InvalidInputError(
            f"{key}: {field} lies {distance * 1e3:.3g} mm from its frame's origin (under "
            f"{METRES_SUSPECT_M * 1e3:g} mm): are these metres? The file is in millimetres"
        )


def _mm_to_m(T: FloatArray) -> FloatArray:
    out = T.copy()
    out[:3, 3] *= 1e-3
    return out


def calibration_from_files(cfg: RunConfig, cdm: CDMModel) -> SystemCalibration:
    """The system calibration from ``tandem calibrate`` outputs (hand-eye, pivot) and the axis."""
    c = cfg.calibration
    if c.handeye is None or c.pivot is None or c.entry_axis_ref is None:
        raise InvalidInputError(
            "calibration.source = 'files' needs calibration.handeye, calibration.pivot and "
            "calibration.entry_axis_ref"
        )
    he = _read_json("calibration.handeye", c.handeye)
    piv = _read_json("calibration.pivot", c.pivot)
    pivot_key = f"calibration.pivot = {c.pivot!r}"
    if "pivot_point_mm" not in piv:
        raise InvalidInputError(
            f"{pivot_key}: the file lacks 'pivot_point_mm' "
            "(write it with tandem calibrate pivot --json)"
        )
    try:
        pivot_ref = np.asarray(piv["pivot_point_mm"], dtype=np.float64) * 1e-3
    except (TypeError, ValueError):
        pivot_ref = np.zeros(0)
    if pivot_ref.shape != (3,) or not np.all(np.isfinite(pivot_ref)):
        raise InvalidInputError(
            f"{pivot_key}: pivot_point_mm must be 3 finite numbers; got {piv['pivot_point_mm']!r}"
        )
    _refuse_metres(pivot_key, "pivot_point_mm", pivot_ref)
    hint = np.asarray(c.cup_x_axis_ref) if c.cup_x_axis_ref is not None else None
    he_key = f"calibration.handeye = {c.handeye!r}"
    X = _matrix_m(he_key, he, "T_flange_jig")
    Y = _matrix_m(he_key, he, "T_tracker_base")
    _refuse_metres(he_key, "T_flange_jig", X[:3, 3])
    _refuse_metres(he_key, "T_tracker_base", Y[:3, 3])
    cov_he = _covariance("calibration.handeye", he, "covariance_rad_m", 12, 1.0)
    cov_pv = _covariance("calibration.pivot", piv, "pivot_covariance_mm2", 3, 1e-6)
    uncertainty = None
    if cdm.params.straight_length_sd_m == 0.0 and not cdm.params.stand_in:
        # As a zero variance in the files above: no fit of noisy samples is exact.
        raise InvalidInputError(
            "calibration.cdm: straight_length_sd_m must be above 0 (a fit of noisy samples is "
            "never exact); got 0, which would leave the wall untightened by the CDM's "
            "uncertainty: write it again with tandem calibrate cdm"
        )
    if cov_he is not None and cov_pv is not None:
        uncertainty = fixture_uncertainty(
            X=X,
            Y=Y,
            cov_handeye=cov_he,
            pivot_ref=pivot_ref,
            cov_pivot=cov_pv,
            entry_axis_ref=np.asarray(c.entry_axis_ref, dtype=np.float64),
            T_jig_cdmbase=jig_to_cdmbase(cdm),
            straight_length_sd_m=cdm.params.straight_length_sd_m or 0.0,
            dof=_residual_dof(he, piv),
        )
        if cdm.params.straight_length_sd_m is None and not cdm.params.stand_in:
            _untightened(
                cfg,
                "calibration.cdm carries no straight_length_sd_m (written by an older tandem "
                "calibrate cdm)",
                effect="the wall is tightened without the CDM fit's uncertainty",
                needed="the wall must be tightened with the CDM fit's uncertainty",
                fix="write it again with tandem calibrate cdm",
            )
    else:
        missing = [k for k, v in (("handeye", cov_he), ("pivot", cov_pv)) if v is None]
        _untightened(
            cfg,
            f"calibration.{' and calibration.'.join(missing)} "
            f"carr{'y' if len(missing) > 1 else 'ies'} no covariance (written by an older "
            "tandem calibrate)",
            effect="the fixtures are NOT tightened by the calibration's uncertainty (its "
            "propagation needs both the hand-eye's and the pivot's covariance)",
            needed="the fixtures must be tightened by the calibration's uncertainty",
            fix=f"write {'them' if len(missing) > 1 else 'it'} again with tandem calibrate",
        )
    return compose(
        cdm=cdm,
        T_flange_jig=X,
        T_ref_base=Y,
        T_ref_cup=_cup_frame(pivot_ref, np.asarray(c.entry_axis_ref), hint),
        uncertainty=uncertainty,
    )


def _cup_frame(pivot_ref: FloatArray, axis_ref: FloatArray, hint: FloatArray | None) -> FloatArray:
    """:func:`cup_frame_ref`, its refusal naming the key that gave the direction."""
    try:
        return cup_frame_ref(pivot_ref, axis_ref, hint)
    except InvalidInputError as exc:
        key = "calibration.cup_x_axis_ref" if hint is not None else "calibration.entry_axis_ref"
        raise InvalidInputError(f"{key}: {exc}") from None


class NoiseMismatchWarning(UserWarning):
    """The simulated tracker is noisier than the adaptive filter is told."""


class BoneNotJudgedWarning(UserWarning):
    """The configured RCM lets the simulated shaft reach the bone around the screw hole."""


class UntightenedWarning(UserWarning):
    """Calibration files without their covariance: the fixtures are used as configured."""


def _untightened(cfg: RunConfig, lacking: str, *, effect: str, needed: str, fix: str) -> None:
    """Refuse on real devices, warn in the simulator: fixtures not tightened by the uncertainty.

    On real devices a fixture that the calibration's error may have moved guards the patient, so
    every file must carry its uncertainty; the simulator runs such files, as a study, warning.
    """
    if not cfg.devices.simulated:
        raise InvalidInputError(
            f"{lacking}: on real devices {needed}; {fix} (the simulator runs such files, with "
            "a warning)"
        )
    warnings.warn(
        f"{lacking}: {effect}; {fix}",
        UntightenedWarning,
        stacklevel=3,
    )


def _residual_dof(he: dict[str, Any], piv: dict[str, Any]) -> float | None:
    """The smaller residual degrees of freedom of the two files (None: a file has no count)."""
    counts = []
    method = _pivot_method(piv)
    least_pivot = MIN_SPHERE_PIVOT_POSES if method is PivotMethod.SPHERE else MIN_PIVOT_POSES
    for key, data, dof, least in (
        ("calibration.handeye", he, handeye_dof, f"{MIN_HANDEYE_POSES} pose pairs"),
        (
            "calibration.pivot",
            piv,
            lambda n: pivot_dof(n, method),
            f"{least_pivot} poses ({method.value})",
        ),
    ):
        if "poses_used" not in data:
            warnings.warn(
                f"{key} carries no poses_used (a file not written by tandem calibrate): the "
                "fixtures are tightened with Gaussian quantiles, as if its variance were known "
                "exactly; write it again with tandem calibrate",
                UntightenedWarning,
                stacklevel=3,
            )
            return None
        n = data["poses_used"]
        if isinstance(n, bool) or not isinstance(n, int):
            raise InvalidInputError(
                f"{key}: poses_used must be a whole number (the poses the calibration used, "
                f"as tandem calibrate writes it); got {n!r}"
            )
        if dof(n) < MIN_DOF:
            raise InvalidInputError(
                f"{key}: the calibration used {n!r} poses (poses_used); it needs at least "
                f"{least} to estimate its uncertainty (which tightens the fixtures): calibrate "
                "with more poses"
            )
        counts.append(dof(n))
    return float(min(counts))


def _pivot_method(piv: dict[str, Any]) -> PivotMethod:
    """The pivot file's method (its covariance and residual count follow it); aos if absent."""
    name = piv.get("method", PivotMethod.AOS.value)
    if not isinstance(name, str):
        raise InvalidInputError(
            f"calibration.pivot: method must be one of "
            f"{', '.join(m.value for m in PivotMethod)}; got {name!r}"
        )
    try:
        return PivotMethod.parse(name)
    except UnknownNameError as exc:
        raise InvalidInputError(f"calibration.pivot: {exc}") from None


def _covariance(
    key: str, data: dict[str, Any], field: str, n: int, to_si: float
) -> FloatArray | None:
    """An (n, n) covariance from a calibration file, scaled to SI (None: the file has none)."""
    if field not in data:
        return None
    try:
        C = np.array(data[field], dtype=np.float64) * to_si
    except (TypeError, ValueError):
        raise InvalidInputError(f"{key}: {field} must be a {n}x{n} matrix of numbers") from None
    if C.shape != (n, n) or not np.all(np.isfinite(C)) or not np.allclose(C, C.T, atol=1e-18):
        raise InvalidInputError(f"{key}: {field} must be a finite, symmetric {n}x{n} matrix")
    zero = np.flatnonzero(np.diag(C) == 0.0)
    if zero.size:
        # A fit of noisy poses leaves every parameter some variance: a zero one claims a
        # certainty no calibration has, and the fixtures would not be tightened along it.
        raise InvalidInputError(
            f"{key}: {field} must give every parameter a variance above 0 (a calibration from "
            f"noisy poses is never exact); entries {', '.join(f'[{i}][{i}]' for i in zero)} of "
            "its diagonal are 0: write it again with tandem calibrate"
        )
    eig = np.linalg.eigvalsh(C)
    if eig[0] < -1e-9 * max(float(np.abs(eig).max()), 1e-300):
        # A negative variance would loosen nothing: the margins take max(variance, 0), so the
        # fixtures would silently not be tightened along it.
        raise InvalidInputError(
            f"{key}: {field} must be positive semi-definite (a covariance has no negative "
            f"variance); its smallest eigenvalue is {eig[0] / to_si:.4g} in the file's units"
        )
    return C
