"""A run configuration (``tandem run --config FILE.toml``): every setting of a run, checked on load.

One model serves simulated and real runs, the experiment and sweeps: the experiment's flags and
``--set KEY=VALUE`` write into the same keys. Units are the user's and named in the keys (mm,
deg, Hz, s); :mod:`tandem.config.build` converts to the SI settings of the library.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BeforeValidator, Field, field_validator, model_validator

from tandem._validate import MAX_SEED
from tandem.anatomy import Anatomy
from tandem.config.devices import DevicesSection, Host, Section
from tandem.runtime.limits import MAX_SUBSTEPS, MIN_RATE_HZ, MOST_WAIT_S


def _three(value: object) -> object:
    if isinstance(value, list | tuple) and len(value) != 3:
        raise ValueError(f"needs 3 values (x, y, z); got {len(value)}")
    return tuple(value) if isinstance(value, list) else value  # TOML arrays are lists


def _direction(value: tuple[float, float, float]) -> tuple[float, float, float]:
    if sum(v * v for v in value) < 1e-18:
        raise ValueError("must be a direction, not the zero vector")
    return value


#: Three numbers (x, y, z); a list of another length says how many it has.
Vec3 = Annotated[tuple[float, float, float], BeforeValidator(_three)]
#: A direction: three numbers, not all zero (normalised where it is used).
Direction3 = Annotated[Vec3, AfterValidator(_direction)]


class RunSection(Section):
    """What to run."""

    path: str = Field("paper1", description="paper1 | paper2 | a CSV file x_mm,y_mm,z_mm")
    seed: int = Field(
        0, ge=0, le=MAX_SEED, strict=True, description="seed of the simulated devices' noise"
    )
    rate_hz: float = Field(
        125.0,
        ge=MIN_RATE_HZ,
        le=1000,
        description="control rate (at least 10 Hz: the supervisor's limits are a fraction of a s)",
    )
    time_limit_s: float | None = Field(
        None,
        gt=0,
        description="stop after this long (default: 3x the path at the tip speed + 60 s)",
    )

    @field_validator("path")
    @classmethod
    def _named(cls, value: str) -> str:
        if not value.strip():  # a file name taken from the folder: "cannot read ... a directory"
            raise ValueError("is empty; give paper1, paper2, another built-in path or a CSV file")
        return value


def _lower_bound(lowest: float, unit: str, smaller: str) -> Callable[[float], float]:
    """A lower bound whose refusal says which unit mistake a smaller value probably is."""

    def check(value: float) -> float:
        if value < lowest:
            hint = f"; a smaller value is probably {smaller}" if value > 0 else ""
            raise ValueError(f"must be at least {lowest:g} {unit}{hint}")
        return value

    return check


def _at_least(lowest: float, unit: str, smaller: str) -> AfterValidator:
    """:func:`_lower_bound` as a validator."""
    return AfterValidator(_lower_bound(lowest, unit, smaller))


#: A speed in mm/s (at least 0.01: below, a speed in m/s was probably given).
SpeedMMs = Annotated[float, _at_least(0.01, "mm/s", "a speed in m/s given as mm/s")]


def _zero_or_at_least(lowest: float, unit: str, smaller: str) -> AfterValidator:
    """0 (off), or at least ``lowest``: a smaller positive value is probably a unit mistake."""
    check = _lower_bound(lowest, unit, smaller)

    def zero_or(value: float) -> float:
        return value if value == 0.0 else check(value)

    return AfterValidator(zero_or)


_NOISE_HINT = "a noise in metres given as mm"
#: A tracker's noise in mm: 0 (none), or at least 0.001 mm (1 µm: below, metres were given).
NoiseMM = Annotated[float, _zero_or_at_least(0.001, "mm", _NOISE_HINT)]
#: A noise a filter assumes [mm]: at least 0.001 mm.
SensedNoiseMM = Annotated[float, _at_least(0.001, "mm", _NOISE_HINT)]


class NoEffectWarning(UserWarning):
    """A setting that has no effect with the others given (it is kept, and unused)."""


def _default(section: Section, name: str) -> Any:
    """The default of the field ``name`` of ``section``'s class."""
    return type(section).model_fields[name].default


class ControllerSection(Section):
    """The controller (defaults: the paper's §VI)."""

    mode: Literal["paper", "tandem"] = "tandem"
    jacobian: Literal["static", "adaptive"] = "static"
    tracking: Literal["auto", "waypoint", "path"] = Field(
        "auto", description="auto: waypoint with the static Jacobian, path with the adaptive one"
    )
    tracker_noise_mm: SensedNoiseMM = Field(
        0.35, le=10, description="the tracker's 3-D RMS noise the adaptive filter assumes"
    )
    max_play_mm: float = Field(
        1.0,
        gt=0,
        le=5,
        description="the widest cable play the adaptive Jacobian believes possible: the bound "
        "of its estimate (a trial's record says when the estimate reached it)",
    )
    tip_speed_mm_s: SpeedMMs = Field(0.5, le=20, description="the tip's speed limit")
    kp: float = Field(
        0.8,
        gt=0,
        le=2,
        description="path gain; the tip speed limit binds unless kp x tolerance < speed x period",
    )
    kd: float = Field(0.2, ge=0, le=2, description="path damping gain, on the change of dx a tick")
    waypoint_tolerance_mm: Annotated[
        float, _at_least(0.01, "mm", "a tolerance in metres given as mm")
    ] = Field(1.0, le=10)
    solver: Literal["daqp", "quadprog"] = "daqp"
    on_tracker_loss: Literal["hold", "model"] = Field(
        "hold",
        description="hold: the only policy a run carries out (the supervisor holds the robot "
        "while the tip marker is out of sight)",
    )

    @property
    def path_tracking(self) -> bool:
        """Whether the path tracker follows the goal (``tracking``, or ``auto`` with adaptive)."""
        return self.tracking == "path" or (self.tracking == "auto" and self.jacobian == "adaptive")

    @model_validator(mode="after")
    def _settings_in_effect(self) -> ControllerSection:
        if self.on_tracker_loss == "model":
            raise ValueError(
                "on_tracker_loss = 'model' has no effect: the supervisor holds the "
                "robot while the tip marker is out of sight (and stops the run after "
                "supervisor.tracker_loss_stop_s), so no step on the model alone is sent; use "
                "'hold'"
            )
        if self.jacobian == "static" and self.max_play_mm != _default(self, "max_play_mm"):
            warnings.warn(  # (a warning, as for kd below)
                f"controller.max_play_mm = {self.max_play_mm:g} has no effect with the static "
                "Jacobian: only the adaptive one estimates the cable's play",
                NoEffectWarning,
                stacklevel=2,
            )
        if self.path_tracking and self.kd != _default(self, "kd"):
            # A warning, not a refusal: one configuration may serve both Jacobians (compare,
            # a sweep over controller.jacobian), and kd is the static one's.
            warnings.warn(
                f"controller.kd = {self.kd:g} has no effect with path tracking (tracking = "
                f"{self.tracking!r}, jacobian = {self.jacobian!r}): the path tracker feeds back "
                "the distance to the path, without a damping term",
                NoEffectWarning,
                stacklevel=2,
            )
        return self


class FixturesSection(Section):
    """The paper's fixtures (§V–VI)."""

    rcm_radius_mm: Annotated[
        float, _at_least(0.1, "mm", "a radius in metres given as mm (no tracker holds 0.1 mm)")
    ] = Field(2.0, le=20)
    rcm_planes: int = Field(16, ge=3, le=64)
    axis_tolerance_deg: Annotated[
        float, _at_least(0.5, "deg", "an angle in radians given as degrees")
    ] = Field(12.0, lt=90)
    wall_depth_mm: Annotated[
        float, _zero_or_at_least(0.01, "mm", "a depth in metres given as mm")
    ] = Field(
        2.0,
        ge=0,
        lt=Anatomy().base_sphere_m * 1e3,
        description="below the CDM base's reach past the hole (its sphere's radius, 10 mm)",
    )
    cable_min_mm: Annotated[
        float, _zero_or_at_least(0.01, "mm", "a length in metres given as mm")
    ] = Field(0.0, ge=0)
    cable_max_mm: Annotated[float, _at_least(0.1, "mm", "a length in metres given as mm")] = 5.0
    cable_speed_mm_s: SpeedMMs = Field(1.0, le=50)
    arm_speed_scale: float = Field(0.1, gt=0, le=1)

    @model_validator(mode="after")
    def _cable_range(self) -> FixturesSection:
        if self.cable_min_mm >= self.cable_max_mm:
            raise ValueError(
                f"cable_min_mm ({self.cable_min_mm}) must be below cable_max_mm ({self.cable_max_mm})"
            )
        return self


class CalibrationSection(Section):
    """What the controller believes about the setup.

    ``source``: ``truth`` (simulation only: the simulator's own frames), ``simulated`` (run the
    paper's three calibrations on simulated data first), or ``files`` (the outputs of
    ``tandem calibrate``: ``handeye``, ``pivot``, and ``cdm``).
    """

    source: Literal["truth", "simulated", "files"] = "truth"
    seed: int | None = Field(
        None, ge=0, le=MAX_SEED, strict=True, description="seed of the simulated calibration data"
    )
    cdm: str = Field("standin", description="'standin' or a CDM parameter file (JSON)")
    handeye: str | None = None
    pivot: str | None = None
    entry_axis_ref: Direction3 | None = Field(
        None, description="the desired entry axis in the reference-body frame (into the cup)"
    )
    cup_x_axis_ref: Direction3 | None = Field(
        None, description="a direction in the reference frame that orients the cup frame's x"
    )
    confidence: float = Field(
        0.999,
        gt=0.5,
        lt=1.0,
        description="the fixtures hold on the true setup with this confidence",
    )

    @field_validator("confidence", mode="before")
    @classmethod
    def _a_fraction(cls, value: Any) -> Any:
        # (A percentage of 50 or less is no allowed confidence as a fraction either.)
        if isinstance(value, int | float) and not isinstance(value, bool) and 50 < value < 100:
            raise ValueError(
                f"must be a fraction in (0.5, 1); got {value!r}, a percentage? "
                f"({value / 100:g} for {value:g} %)"
            )
        return value


class SupervisorSection(Section):
    """The safety supervisor."""

    tracker_max_age_s: float = Field(
        0.2,
        gt=0,
        le=MOST_WAIT_S["tracker_max_age_s"],
        description="older tracker data stop the run (a frozen tracker)",
    )
    tracker_loss_stop_s: float = Field(
        2.0,
        gt=0,
        le=MOST_WAIT_S["tracker_loss_stop_s"],
        description="the marker may be out of sight this long (holding)",
    )
    hold_stop_s: float = Field(
        5.0,
        gt=0,
        le=MOST_WAIT_S["hold_stop_s"],
        description="no safe step found this long stops the run",
    )
    stall_stop_s: float = Field(
        20.0,
        gt=0,
        le=MOST_WAIT_S["stall_stop_s"],
        description="a path's tip may sit still (moving less than 0.1 mm), held short of its "
        "waypoint by the fixtures while every tick solves, this long",
    )
    cable_speed_mm_s: SpeedMMs = Field(
        10.0,
        le=100,
        description="the fastest the cable drive can move; a cable reading that jumps more "
        "(1.5 times this, or the fixtures' cable speed where faster) in one period stops the run",
    )
    reading_speed_factor: float = Field(
        1.5,
        ge=1.0,
        le=10.0,
        description="a joint or cable reading may move at most this times its velocity limit "
        "in one period (a faster one is a glitch or a collision, and stops the run)",
    )
    step_resolution_mm: float = Field(
        0.1,
        ge=0.001,
        le=1.0,
        description="a step whose tip, CDM base or flange moves farther in one period is also "
        "checked at points this far apart along it (it may not pass through a thin wall)",
    )
    start_tip_agreement_mm: float = Field(
        3.0,
        gt=0,
        le=50,
        description="the first tracked tip may lie this far from the model's (else: a "
        "calibration that does not match stops the run before it moves; --check too)",
    )
    tip_jump_mm: float = Field(
        5.0,
        gt=0,
        le=1000,
        description="a new frame's tracked tip may jump this far from the model's, beyond their "
        "usual offset (else: held as not visible: a reflection, a swapped tool, a bumped "
        "reference body)",
    )
    tip_drift_mm: float = Field(
        8.0,
        gt=0,
        le=50,
        description="the tracked tip's usual offset from the model's tip may move this far from "
        "its value at the start over the run (else: a reference body or marker that slipped "
        "stops the run)",
    )
    tracker_max_fit_error_mm: float = Field(
        1.0,
        gt=0,
        le=10,
        description="a new frame whose tip marker (or reference body) the tracker fits with a "
        "larger RMS error is not believed (held as not visible: a marker partly hidden, soiled "
        "or loose); the simulated tracker reports its noise as the fit error",
    )


#: supervisor.tip_jump_mm must be at least this times the tracker's 3-D RMS noise: a frame's noise
#: (less the running mean's) exceeds 4 times the RMS about once in 10^9 frames (3 times: 10^-5, a
#: frame held in most runs).
TIP_JUMP_NOISE_RATIO = 4.0


class FaultsSection(Section):
    """Faults the simulated devices show (seconds from the start of the run; see examples/sim.toml)."""

    tracker_freeze_at_s: float | None = Field(None, ge=0)
    tracker_dropout_at_s: float | None = Field(None, ge=0)
    tracker_dropout_s: float = Field(1.0, gt=0)
    arm_error_at_s: float | None = Field(None, ge=0)
    cable_error_at_s: float | None = Field(None, ge=0)
    deadline_overrun_at_s: float | None = Field(None, ge=0)
    encoder_glitch_at_s: float | None = Field(None, ge=0)
    tracker_jump_at_s: float | None = Field(None, ge=0)
    tracker_jump_mm: float = Field(10.0, gt=0, le=1000)
    tracker_jump_s: float | None = Field(None, gt=0)

    @model_validator(mode="after")
    def _lengths_need_their_start(self) -> FaultsSection:
        for name, unit, start, when in (
            ("tracker_dropout_s", "", "tracker_dropout_at_s", "the dropout starts"),
            ("tracker_jump_mm", " mm", "tracker_jump_at_s", "the reference body is bumped"),
            ("tracker_jump_s", " s", "tracker_jump_at_s", "the marker jumps"),
        ):
            value = getattr(self, name)
            if value != type(self).model_fields[name].default and getattr(self, start) is None:
                raise ValueError(
                    f"{name} = {value:g}{unit} has no effect without {start} (when {when})"
                )
        return self


class IGTLSection(Section):
    """Streaming to 3D Slicer over OpenIGTLink."""

    port: int | None = Field(None, ge=1, le=65535, description="off when not set")
    host: Host = "127.0.0.1"
    rate_hz: float | None = Field(None, gt=0)


#: Keys that teleoperation does not read, and why: ``tandem teleop`` refuses them with --set and
#: warns about them from a configuration file (shared with ``tandem run``).
_NO_PATH = "there is no path (the operator gives the goal"
TELEOP_UNUSED_KEYS = {
    "run.path": f"{_NO_PATH})",
    "controller.tip_speed_mm_s": f"{_NO_PATH}; teleop.max_speed_mm_s caps its speed)",
    "controller.tracking": f"{_NO_PATH})",
    "controller.waypoint_tolerance_mm": f"{_NO_PATH})",
    "run.time_limit_s": "teleop.time_limit_s (--time-limit-s) limits a teleoperation",
}


class TeleopSection(Section):
    """The surgeon's mode (``tandem teleop``)."""

    max_speed_mm_s: SpeedMMs = Field(2.0, le=20, description="commanded speeds are clamped")
    lesion: str | None = Field(
        None, description="a closed mesh (STL/PLY/OBJ, mm, cup frame), or synthetic[:SEED]"
    )
    lesion_transform_mm: list[list[float]] | None = Field(
        None, description="4x4 from the mesh file's (CT) frame to the cup frame, translation mm"
    )
    lesion_lps: bool = Field(False, description="the mesh is in LPS (Slicer's files); flip to RAS")
    lesion_units: Literal["mm", "m"] = Field("mm", description="the mesh file's length unit")
    margin_mm: float = Field(0.5, ge=0, le=5, description="the curette's radius")
    cdm_error_mm: float = Field(
        1.5,
        ge=0,
        le=10,
        description=(
            "how far the real CDM (tip and sample points) may lie from the model: the lesion is "
            "kept this much further inside (the default covers the simulated CDM against the "
            "stand-in model over 0-5 mm of cable, play included; docs/simulator.md)"
        ),
    )
    sample_fractions: list[Annotated[float, Field(gt=0, le=1)]] = Field(
        default_factory=lambda: [0.5, 0.75, 1.0],
        min_length=1,
        description="points along the CDM kept inside the lesion (fractions of its length, (0, 1])",
    )
    reach_mm: float = Field(
        3.5, gt=0, le=10, description="coverage: wall within this of the tip centre counts"
    )
    point_speed_factor: float = Field(
        4.0,
        ge=0,
        le=100,
        description=(
            "the lesion fixture keeps each sample point below this times max_speed_mm_s, which "
            "bounds how far a point can move in a tick, and so how far a faceted or rough wall "
            "holds it off (tandem.fixtures.lesion, 'Step limits'); 0: no such limit"
        ),
    )
    start_mm: Vec3 | None = Field(
        None, description="simulation: the tip's start in the cup frame (default: the home pose)"
    )
    start_cable_mm: float = Field(
        1.0, ge=0, le=20, description="simulation: the cable at the home pose (without start_mm)"
    )
    time_limit_s: float | None = Field(None, gt=0, description="stop after this long")
    stiffness_n_per_mm: float = Field(1.0, ge=0, le=100, description="guidance spring")
    damping_n_per_mm_s: float = Field(0.5, ge=0, le=100, description="guidance damper")
    relax_s: float = Field(0.2, gt=0, le=10)
    force_limit_n: float = Field(3.0, gt=0, le=50)
    deadman: bool = Field(False, description="devices with a button: hold it to move")

    @model_validator(mode="after")
    def _reach_beyond_radius(self) -> TeleopSection:
        standoff = self.margin_mm + self.cdm_error_mm
        if self.reach_mm <= standoff:
            raise ValueError(
                f"reach_mm ({self.reach_mm}) must exceed margin_mm + cdm_error_mm "
                f"({self.margin_mm} + {self.cdm_error_mm}), the curette's radius and the CDM "
                "model's error: the tip's centre is kept that far from the wall"
            )
        return self


class SimTrackerSection(Section):
    """The simulated tracker (assumptions, docs/simulator.md)."""

    noise_rms_mm: NoiseMM = Field(0.35, le=10)
    rate_hz: float = Field(60.0, gt=0, le=1000)
    latency_ms: Annotated[
        float, _zero_or_at_least(0.1, "ms", "a latency in seconds given as ms")
    ] = Field(15.0, ge=0, le=1000)
    dropout_rate_hz: float = Field(0.02, ge=0, le=10)


class SimTruthSection(Section):
    """The simulated true CDM (assumptions, docs/simulator.md)."""

    backlash_mm: Annotated[
        float, _zero_or_at_least(0.001, "mm", "a play in metres given as mm")
    ] = Field(0.4, ge=0, le=5)
    manufacturing: float = Field(0.06, gt=-0.5, lt=0.5)
    friction: float = Field(0.5, ge=0, le=5)
    plastic_mm_per_rad2: float = Field(0.12, ge=0, le=5)
    twist_deg: float = Field(1.5, ge=-45, le=45)


class SimCalibrationSection(Section):
    """The simulated calibration data (used with ``calibration.source = "simulated"``)."""

    tracker_noise_mm: NoiseMM = Field(0.35, le=10)
    rotation_noise_deg: float = Field(0.05, ge=0, le=10)
    # At least uncertainty.MIN_PIVOT_POSES / MIN_HANDEYE_POSES: enough residuals to tighten by.
    pivot_poses: int = Field(20, ge=6, le=1000)
    handeye_poses: int = Field(15, ge=4, le=1000)
    handeye_rotation_deg: float = Field(40.0, gt=0, le=90)


class SimSection(Section):
    """The simulator."""

    tracker: SimTrackerSection = SimTrackerSection()
    truth: SimTruthSection = SimTruthSection()
    calibration: SimCalibrationSection = SimCalibrationSection()


class RunConfig(Section):
    """Every setting of a run."""

    run: RunSection = RunSection()
    controller: ControllerSection = ControllerSection()
    fixtures: FixturesSection = FixturesSection()
    calibration: CalibrationSection = CalibrationSection()
    devices: DevicesSection = DevicesSection()
    supervisor: SupervisorSection = SupervisorSection()
    faults: FaultsSection = FaultsSection()
    igtl: IGTLSection = IGTLSection()
    teleop: TeleopSection = TeleopSection()
    sim: SimSection = SimSection()

    @model_validator(mode="after")
    def _consistent(self) -> RunConfig:
        kinds = self.devices.kinds()
        cable = self.devices.cable
        homing = getattr(cable, "homing", "none")
        if homing != "none" and self.fixtures.cable_min_mm > 0.0:
            raise ValueError(
                f"fixtures.cable_min_mm = {self.fixtures.cable_min_mm:g} must be 0 with "
                f"devices.cable.homing = {homing!r}: homing sets the cable's present length to 0 "
                "mm, and the EPOS's software limits are the fixtures' cable range; home at the "
                "cable's shortest length, or set devices.cable.homing = 'none'"
            )
        if self.igtl.rate_hz is not None and self.igtl.rate_hz > self.run.rate_hz:
            raise ValueError(
                f"igtl.rate_hz = {self.igtl.rate_hz:g} is above run.rate_hz = "
                f"{self.run.rate_hz:g}: the stream sends at most one pose a tick; give at most "
                f"{self.run.rate_hz:g}, or leave it out to send every tick"
            )
        simulated = [k for k, v in kinds.items() if v == "sim"]
        if simulated and len(simulated) != len(kinds):
            real = ", ".join(f"devices.{k}.kind = {v!r}" for k, v in kinds.items() if v != "sim")
            raise ValueError(
                f"the simulated devices share one simulated world: {real} cannot run with "
                f"simulated {', '.join(simulated)}; make every device 'sim' or none"
            )
        tracker = self.sim.tracker
        oldest_s = tracker.latency_ms * 1e-3 + 1.0 / tracker.rate_hz  # a frame just before the next
        if simulated and oldest_s >= self.supervisor.tracker_max_age_s:
            raise ValueError(
                f"sim.tracker.latency_ms = {tracker.latency_ms:g} with sim.tracker.rate_hz = "
                f"{tracker.rate_hz:g} delivers frames up to {oldest_s:.3g} s old, at or above "
                f"supervisor.tracker_max_age_s = {self.supervisor.tracker_max_age_s:g} s (at "
                f"most {MOST_WAIT_S['tracker_max_age_s']:g}): the supervisor would stop the run "
                "as soon as it starts; a faster or less delayed tracker, or a longer age limit"
            )
        if simulated:
            from tandem.sim.devices import ArmSimParameters

            arm = ArmSimParameters()
            lag = arm.servo_lag_at(self.run.rate_hz)
            if not lag < 0.5:
                raise ValueError(
                    f"run.rate_hz = {self.run.rate_hz:g} is too fast for the simulated arm: its "
                    f"servo ({arm.velocity_time_constant_s * 1e3:g} ms time constant) would carry "
                    f"{lag:.2f} of each period's motion into the next, and the controller plans "
                    f"stably below 0.5; at most {math.floor(arm.highest_rate_hz()):g} Hz in the "
                    "simulator"
                )
        fastest = max(self.controller.tip_speed_mm_s, self.teleop.max_speed_mm_s)
        reach = MAX_SUBSTEPS * self.supervisor.step_resolution_mm  # the longest step checked
        if reach < 2.0 * fastest / self.run.rate_hz:
            raise ValueError(
                f"supervisor.step_resolution_mm = {self.supervisor.step_resolution_mm:g} checks "
                f"steps of at most {MAX_SUBSTEPS} x that = {reach:.3g} mm, less than twice a "
                f"period's motion at {fastest:g} mm/s (controller.tip_speed_mm_s, "
                f"teleop.max_speed_mm_s) and run.rate_hz = {self.run.rate_hz:g}: the supervisor "
                "would refuse ordinary steps; a coarser resolution"
            )
        noises = [("controller.tracker_noise_mm", self.controller.tracker_noise_mm)]
        if simulated:
            noises.append(("sim.tracker.noise_rms_mm", tracker.noise_rms_mm))
        key, noise = max(noises, key=lambda kv: kv[1])
        if noise * TIP_JUMP_NOISE_RATIO > self.supervisor.tip_jump_mm:
            raise ValueError(
                f"{key} = {noise:g} mm would trip the supervisor's jump check on ordinary "
                f"frames: supervisor.tip_jump_mm = {self.supervisor.tip_jump_mm:g} must be at "
                f"least {TIP_JUMP_NOISE_RATIO:g} times the tracker's noise "
                f"({noise * TIP_JUMP_NOISE_RATIO:g} mm here); raise it"
            )
        fit_limit = self.supervisor.tracker_max_fit_error_mm
        if simulated and tracker.noise_rms_mm > fit_limit:
            raise ValueError(
                f"sim.tracker.noise_rms_mm = {tracker.noise_rms_mm:g} mm: the simulated tracker "
                "reports its noise as the markers' fit error, which the supervisor refuses above "
                f"supervisor.tracker_max_fit_error_mm = {fit_limit:g} mm, so no frame would be "
                "believed; raise that limit"
            )
        if not simulated:
            unused = changed_keys("faults", self.faults, FaultsSection()) + changed_keys(
                "sim", self.sim, SimSection()
            )
            if unused:
                raise ValueError(
                    f"{', '.join(unused)} set with real devices: [faults] and [sim] describe only "
                    "the simulator and would have no effect here; remove them"
                )
            if "seed" in self.run.model_fields_set:
                raise ValueError(
                    f"run.seed = {self.run.seed} set with real devices: it seeds the simulated "
                    "devices' noise and would have no effect here; remove it"
                )
        if not simulated and self.calibration.source != "files":
            raise ValueError(
                f"calibration.source = {self.calibration.source!r} needs simulated devices; real "
                "devices need calibration.source = 'files' (with handeye, pivot and cdm)"
            )
        if self.calibration.source == "files":
            missing = [k for k in ("handeye", "pivot") if getattr(self.calibration, k) is None]
            if self.calibration.entry_axis_ref is None:
                missing.append("entry_axis_ref")
            if missing:
                raise ValueError(
                    "calibration.source = 'files' needs "
                    + ", ".join(f"calibration.{k}" for k in missing)
                )
        return self

    def unused_calibration_keys(self) -> list[str]:
        """The calibration keys set here (not their defaults) that this calibration.source ignores."""
        default = CalibrationSection()
        return [
            k
            for k in _UNUSED_CALIBRATION[self.calibration.source]
            if getattr(self.calibration, k) != getattr(default, k)
        ]

    def unused_calibration(self) -> str | None:
        """Why calibration keys set here have no effect with this calibration.source, or None.

        Checked where one configuration is loaded (:func:`tandem.config.load_config`), not by
        the model: a sweep may cross ``calibration.source`` with a key only one source reads.
        """
        source = self.calibration.source
        unused = [
            f"calibration.{k} = {_shown(getattr(self.calibration, k))!r}"
            for k in self.unused_calibration_keys()
        ]
        if source != "simulated":  # the simulated calibration runs' data: read by no other source
            unused += changed_keys("sim.calibration", self.sim.calibration, SimCalibrationSection())
        if not unused:
            return None
        one = len(unused) == 1
        them, they = ("it", "it") if one else ("them", "they")
        return (
            f"{', '.join(unused)} set with calibration.source = {source!r}, which does not use "
            f"{them} ({_CALIBRATION_USES[source]}): {they} would have no effect; remove "
            f"{them}, or set calibration.source"
        )


#: Per calibration source, the calibration keys it does not read.
_UNUSED_CALIBRATION = {
    "truth": ("handeye", "pivot", "entry_axis_ref", "cup_x_axis_ref", "seed", "confidence"),
    # The simulated calibrations fit the CDM too: a CDM file would not reach the controller.
    "simulated": ("cdm", "handeye", "pivot", "entry_axis_ref", "cup_x_axis_ref"),
    "files": ("seed",),
}
_CALIBRATION_USES = {
    "truth": "the simulator's own frames, with calibration.cdm",
    "simulated": "simulated calibrations, the CDM fit among them, with seed and confidence",
    "files": "the files handeye, pivot and cdm, with the axes and confidence",
}


def _shown(value: object) -> object:
    """A value as the configuration writes it (a vector as a list)."""
    return list(value) if isinstance(value, tuple) else value


def changed_keys(prefix: str, section: Section, default: Section) -> list[str]:
    """The keys of ``section`` (dotted under ``prefix``) whose values differ from ``default``'s."""
    out: list[str] = []
    for name in type(section).model_fields:
        value, base = getattr(section, name), getattr(default, name)
        if isinstance(value, Section):
            out += changed_keys(f"{prefix}.{name}", value, base)
        elif value != base:
            out.append(f"{prefix}.{name} = {value!r}")
    return out
