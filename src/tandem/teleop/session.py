"""The surgeon's mode as one run: an operator's input, the lesion, guidance, on sim or real devices.

:meth:`TeleopSession.open` builds what :class:`~tandem.session.Session` builds for path following
(the calibration, the devices, the controller with every fixture hard, the supervisor, the
runner), with three differences: the goal is the operator's command
(:class:`~tandem.teleop.goal.TeleopSource`), the lesion is one more hard fixture, and two
observers follow every tick: the haptic guidance (rendered on the input device) and the
teleoperation scorer (lesion contact and penetration, free-space velocity tracking, coverage).

In simulation the lesion judged for violations is the same mesh in the *true* cup frame, at the
configured margin, and it judges the *true* CDM's points at the sample fractions (the simulator's
notch-joint chain, not the model's arc). The controller's lesion sits in the *believed* cup frame
and keeps the model's points further inside by ``teleop.cdm_error_mm`` (the CDM model's error, which
nothing measures inside the bone) and by the calibration's position margin (the larger of the RCM
and wall margins, for the confidence of ``calibration.confidence``), since a lesion wall can face
any way.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.calibration.system import SystemCalibration
from tandem.config import RunConfig
from tandem.config.build import (
    calibration_from_files,
    experiment_settings,
    load_cdm,
    scene_for,
    step_settings,
)
from tandem.errors import InvalidInputError
from tandem.fixtures.base import Fixture
from tandem.fixtures.lesion import LesionFixture, LesionMesh, UnkeptBodyWarning
from tandem.kinematics import CDMModel
from tandem.runtime.events import Observer, RunOutcome, RunStatus
from tandem.runtime.observers import TrackedError
from tandem.runtime.pacing import WallClockPacer
from tandem.session import (
    Session,
    hardware_meta,
    hardware_runner,
    sim_calibration,
)
from tandem.sim.experiment import (
    TrialParts,
    believed_scene,
    build_trial,
    held_fixtures,
    start_configuration,
)
from tandem.sim.paths import check_reachable
from tandem.teleop.goal import TeleopSource
from tandem.teleop.guidance import Guidance, GuidanceObserver, GuidanceSettings
from tandem.teleop.inputs import InputDevice, InputKind, parse_input_spec
from tandem.teleop.scoring import TeleopScorer
from tandem.units import m_from_mm

FloatArray = NDArray[np.float64]

#: The name of the built-in lesion (``synthetic`` or ``synthetic:SEED``).
SYNTHETIC = "synthetic"
#: The run directory's copy of the lesion (mm, cup frame; PLY keeps the vertex order).
LESION_FILE = "lesion.ply"
#: A scripted run stops this long after its script should have ended [s].
SCRIPT_GRACE_S = 30.0


class IgnoredSettingWarning(UserWarning):
    """A configuration key that has no effect in this mode (the message names it and why)."""


def _warn_path_following_keys(cfg: RunConfig) -> None:
    """Path following's keys do nothing here: say so rather than ignore them silently.

    (A configuration's own ``run.path`` is for ``tandem run``: not a word about it.)
    """
    from tandem.config.model import TELEOP_UNUSED_KEYS, RunConfig

    default = RunConfig()
    for key, why in TELEOP_UNUSED_KEYS.items():
        table, name = key.split(".")
        value = getattr(getattr(cfg, table), name)
        if key != "run.path" and value != getattr(getattr(default, table), name):
            warnings.warn(
                f"{key} = {value!r} has no effect in teleoperation: {why}",
                IgnoredSettingWarning,
                stacklevel=3,
            )


class UncoveredModelErrorWarning(UserWarning):
    """``teleop.cdm_error_mm`` left at its default, which covers only 0-5 mm of cable."""


#: The cable range the default ``teleop.cdm_error_mm`` was measured over [mm] (docs/simulator.md).
CDM_ERROR_COVERED_CABLE_MM = 5.0


def _warn_uncovered_model_error(cfg: RunConfig) -> None:
    """A longer cable than the default model error covers, with that default: say so."""
    t, cable_mm = cfg.teleop, cfg.fixtures.cable_max_mm
    if "cdm_error_mm" in t.model_fields_set or cable_mm <= CDM_ERROR_COVERED_CABLE_MM:
        return
    warnings.warn(
        f"fixtures.cable_max_mm = {cable_mm:g} mm, but teleop.cdm_error_mm (the CDM model's "
        f"error the lesion is kept inside by) is its default, {t.cdm_error_mm:g} mm, which covers "
        f"the simulated CDM against its model over 0-{CDM_ERROR_COVERED_CABLE_MM:g} mm of cable "
        "only (docs/simulator.md): more bend, more error, and the true CDM may leave the lesion. "
        "Set teleop.cdm_error_mm from tandem calibrate cdm's largest residual over your cable "
        "range plus the cable's play",
        UncoveredModelErrorWarning,
        stacklevel=3,
    )


class ClampedScriptWarning(UserWarning):
    """A script asks for speeds above ``teleop.max_speed_mm_s``: they are clamped to it."""


#: The unkept stretch's exit from the lesion that is said (less: the mesh's facets, noise) [m].
UNKEPT_LEFT_SAID_M = 1e-4


def _warn_unkept_body_left(scorer: TeleopScorer, first_fraction: float) -> None:
    """Say where the true CDM before the first sample point left the lesion during the run.

    Nothing keeps or judges that stretch (it runs through the channel to the lesion), so the run
    reported 0 violations while it went 3 mm out through the lesion's side (a review).
    """
    at = scorer.unkept_left_at
    if at is None or scorer.unkept_left_m < UNKEPT_LEFT_SAID_M:
        return
    warnings.warn(
        f"the true CDM before its first sample point ({first_fraction:.0%}: neither kept inside "
        f"the lesion nor judged), inside it at the start, left it by "
        f"{scorer.unkept_left_m * 1e3:.3f} mm at {at[0]:.3f} s, {at[1]:.0%} of its length; a lower first "
        "teleop.sample_fractions keeps more of it inside (summary key lesion_unkept_body_left_mm)",
        UnkeptBodyWarning,
        stacklevel=3,
    )


def _warn_script_above_the_cap(device: InputDevice, cap_mm_s: float) -> None:
    """A scripted velocity above the cap is run at the cap: say so (a live device's is its use)."""
    script = getattr(device, "script", None)
    if script is None:
        return
    speeds = np.linalg.norm(script.velocities_mps, axis=1) * 1e3
    over = np.flatnonzero(script.enabled & (speeds > cap_mm_s * (1 + 1e-9)))
    if over.size:
        i = int(over[np.argmax(speeds[over])])
        warnings.warn(
            f"{device.name}: {over.size} row(s) ask more than teleop.max_speed_mm_s = "
            f"{cap_mm_s:g} mm/s (the fastest {speeds[i]:.3g} mm/s at t_s = "
            f"{script.times_s[i]:g}); they run clamped to {cap_mm_s:g} mm/s",
            ClampedScriptWarning,
            stacklevel=3,
        )


class ShortScriptRowWarning(UserWarning):
    """A script row lasts less than the control period: it may never be read."""


def _warn_rows_shorter_than_a_tick(device: InputDevice, period_s: float) -> None:
    """A row shorter than a tick may fall between two reads of the script: say so."""
    script = getattr(device, "script", None)
    if script is None or len(script.times_s) < 2:
        return
    lengths = np.diff(script.times_s)
    short = np.flatnonzero(lengths < period_s * (1 - 1e-9))
    if short.size:
        i = int(short[np.argmin(lengths[short])])
        warnings.warn(
            f"{device.name}: {short.size} row(s) last less than the control period, "
            f"{period_s * 1e3:g} ms (1 / run.rate_hz; the shortest {lengths[i] * 1e3:.3g} ms at "
            f"t_s = {script.times_s[i]:g}); the script is read once a tick, so such a row runs "
            "for a whole tick or not at all",
            ShortScriptRowWarning,
            stacklevel=3,
        )


#: The settings that say how to read a lesion's mesh file.
LESION_FILE_KEYS = ("lesion_transform_mm", "lesion_lps", "lesion_units")


def refuse_file_keys(cfg: RunConfig, where: str) -> None:
    """Refuse the mesh file's settings where no mesh file is read (``where``: why not)."""
    from tandem.config.model import TeleopSection

    default = TeleopSection()
    given = [k for k in LESION_FILE_KEYS if getattr(cfg.teleop, k) != getattr(default, k)]
    if given:
        raise InvalidInputError(
            f"{', '.join(f'teleop.{k}' for k in given)} {'has' if len(given) == 1 else 'have'} "
            f"no effect {where}: {'it says' if len(given) == 1 else 'they say'} how to read a "
            f"lesion's mesh file; remove {'it' if len(given) == 1 else 'them'}, or give the file"
        )


def load_lesion(spec: str, cfg: RunConfig) -> LesionMesh:
    """The lesion ``spec`` names: ``synthetic[:SEED]``, or a mesh file read with ``cfg.teleop``.

    Raises:
        InvalidInputError: a bad seed, or a file that is not a closed lesion surface.

    """
    text = spec.strip()
    head, sep, tail = text.partition(":")
    if head.lower() == SYNTHETIC and not Path(text).is_file():
        from tandem.sim.lesion import synthetic_lesion

        try:
            seed = int(tail) if sep else 0
        except ValueError:
            seed = -1
        if seed < 0:
            raise InvalidInputError(
                f"lesion {spec!r}: the synthetic lesion's seed must be a whole number >= 0, "
                "as synthetic:7"
            )
        refuse_file_keys(cfg, f"with the synthetic lesion ({spec}: made in the cup frame)")
        return synthetic_lesion(seed)
    t = cfg.teleop
    try:
        return LesionMesh.load(
            text, T_cup_file=t.lesion_transform_mm, lps=t.lesion_lps, units=t.lesion_units
        )
    except InvalidInputError as exc:
        if str(exc).startswith("T_cup_file"):  # the configuration's name for it
            hint = (
                "; for Slicer's LPS files set teleop.lesion_lps = true"
                if "mirror" in str(exc)
                else ""
            )
            raise InvalidInputError(f"teleop.lesion_transform_mm: {exc}{hint}") from None
        raise


def input_settings(spec: str, cfg: RunConfig) -> dict[str, Any]:
    """The input device's settings that come from ``[teleop]``."""
    kind, _ = parse_input_spec(spec)
    t = cfg.teleop
    if t.deadman and kind is not InputKind.SPACEMOUSE:
        # (A Touch always needs its button held; the others have no dead-man button.)
        raise InvalidInputError(
            f"teleop.deadman = true has no effect with --input {kind.value}: only the SpaceMouse "
            "reads it (the Touch always needs its button held; a script, the keyboard and the "
            "browser have no dead-man button); remove it"
        )
    speed = t.max_speed_mm_s * 1e-3
    if kind is InputKind.SPACEMOUSE:
        return {"max_speed_mps": speed, "require_button": t.deadman}
    if kind is InputKind.TOUCH:
        return {"max_speed_mps": speed, "max_force_n": t.force_limit_n}
    if kind is InputKind.KEYBOARD:
        return {"speed_mps": min(speed, 1e-3)}
    return {}


def guidance_settings(cfg: RunConfig) -> GuidanceSettings:
    """The guidance law of ``[teleop]`` in SI."""
    t = cfg.teleop
    return GuidanceSettings(
        stiffness_n_per_m=t.stiffness_n_per_mm * 1e3,
        damping_n_s_per_m=t.damping_n_per_mm_s * 1e3,
        relax_s=t.relax_s,
        force_limit_n=t.force_limit_n,
    )


class TeleopSession(Session):
    """A :class:`~tandem.session.Session` whose goal is an operator's command.

    Build it with :meth:`open_teleop`; :meth:`run` adds the guidance and the scorer.
    """

    def __init__(
        self,
        cfg: RunConfig,
        *,
        base: Session,
        device: InputDevice,
        source: TeleopSource,
        lesion: LesionMesh | None,
        guidance: GuidanceObserver,
        scorer: TeleopScorer,
        q0: FloatArray,
    ) -> None:
        super().__init__(
            cfg,
            path_name="teleop",
            waypoints_cup=base.waypoints_cup,
            calibration=base.calibration,
            runner=base.runner,
            trial=base.trial,
            meta=base.meta,
        )
        self.device = device
        self.source = source
        self.lesion = lesion
        self.guidance = guidance
        self.scorer = scorer
        self.q0 = q0

    @classmethod
    def open_teleop(
        cls,
        cfg: RunConfig,
        device: InputDevice,
        *,
        lesion: LesionMesh | None = None,
        real_time: bool = False,
    ) -> TeleopSession:
        """Build the run around an opened input device; nothing moves yet.

        Args:
            cfg: the configuration (its ``[teleop]`` section).
            device: the operator's input (closed by :meth:`close`).
            lesion: the lesion (default: ``teleop.lesion``, or none).
            real_time: simulated devices run no faster than the wall clock (live inputs).

        """
        _warn_path_following_keys(cfg)
        _warn_script_above_the_cap(device, cfg.teleop.max_speed_mm_s)
        _warn_rows_shorter_than_a_tick(device, 1.0 / cfg.run.rate_hz)
        if lesion is None and cfg.teleop.lesion is not None:
            lesion = load_lesion(cfg.teleop.lesion, cfg)
        elif lesion is None:
            refuse_file_keys(cfg, "without a lesion (--lesion)")
        cdm = load_cdm(cfg)
        limit = _time_limit(cfg, device)
        if cfg.devices.simulated:
            return cls._open_sim_teleop(cfg, cdm, device, lesion, real_time, limit)
        return cls._open_hardware_teleop(cfg, cdm, device, lesion, limit)

    @classmethod
    def _open_sim_teleop(
        cls,
        cfg: RunConfig,
        cdm: CDMModel,
        device: InputDevice,
        lesion: LesionMesh | None,
        real_time: bool,
        limit: float | None,
    ) -> TeleopSession:
        scene = scene_for(cfg)
        calibration = sim_calibration(cfg, scene, cdm)
        settings = experiment_settings(cfg)
        t = cfg.teleop
        if t.start_mm is not None:
            start = np.asarray(t.start_mm, dtype=np.float64) * 1e-3
            held = held_fixtures(settings.fixtures, calibration)
            believed = believed_scene(scene, calibration, held)
            try:  # within the fixtures as the controller holds them (tightened by a calibration)
                check_reachable(start[None, :], calibration.cdm, believed.anatomy, path=False)
            except InvalidInputError as exc:
                tightened = believed.anatomy != scene.anatomy
                where = " (the fixtures tightened by the calibration's uncertainty)" * tightened
                raise InvalidInputError(
                    f"teleop.start_mm = {list(t.start_mm)}{where}: {exc}"
                ) from None
            q0 = start_configuration(believed, calibration.cdm, start)
        else:
            q0 = np.array(scene.q_home, dtype=np.float64)
            q0[6] = float(m_from_mm(t.start_cable_mm))  # divided: the mm limit's own metres
            lo, hi = cfg.fixtures.cable_min_mm, cfg.fixtures.cable_max_mm
            if not lo <= t.start_cable_mm <= hi:
                raise InvalidInputError(
                    f"teleop.start_cable_mm = {t.start_cable_mm:g} lies outside the cable range "
                    f"fixtures.cable_min_mm..cable_max_mm = {lo:g}..{hi:g} mm"
                )
        kin = calibration.kinematics(scene.arm_name)
        start_cup = calibration.cup_from_base(kin.state(q0).p_tip[None, :])
        source = _source(cfg, device, calibration)
        settings = dataclasses.replace(
            settings,
            step=dataclasses.replace(settings.step, tip_speed_mps=t.max_speed_mm_s * 1e-3),
        )
        truth = scene.kinematics(cdm)
        parts = TrialParts(
            q0=q0,
            goals=lambda _c: source,
            fixtures=_lesion_fixtures(cfg, lesion, calibration, calibration.cdm, tighten=True),
            judge=_lesion_fixtures(
                cfg,
                lesion,
                dataclasses.replace(calibration, T_base_cup=scene.T_base_cup),
                truth.cdm,
                tighten=False,
            ),
            pacer=WallClockPacer if real_time else None,
            time_limit_s=limit,
        )
        trial = build_trial(
            start_cup,
            seed=cfg.run.seed,
            scene=scene,
            settings=settings,
            calibration=calibration,
            cdm=cdm,
            parts=parts,
        )
        from tandem.sim.campaign import TrialSpec, trial_meta

        meta = trial_meta(TrialSpec("teleop", start_cup, cfg.run.seed), scene, settings, trial)
        base = Session(
            cfg,
            path_name="teleop",
            waypoints_cup=start_cup,
            calibration=calibration,
            runner=trial.runner,
            trial=trial,
            meta=meta,
        )
        scorer = TeleopScorer(
            source,
            np.asarray(scene.T_base_cup),
            lesion,
            reach_m=t.reach_mm * 1e-3,
            world=trial.world,
            sample_fraction=min(t.sample_fractions),
        )
        return cls._finish(cfg, base, device, source, lesion, scorer, q0)

    @classmethod
    def _open_hardware_teleop(
        cls,
        cfg: RunConfig,
        cdm: CDMModel,
        device: InputDevice,
        lesion: LesionMesh | None,
        limit: float | None,
    ) -> TeleopSession:
        calibration = calibration_from_files(cfg, cdm)
        source = _source(cfg, device, calibration)
        steps = dataclasses.replace(step_settings(cfg), tip_speed_mps=source.max_speed_mps)
        runner = hardware_runner(
            cfg,
            calibration,
            source,
            steps=steps,
            time_limit_s=limit,
            extra_fixtures=_lesion_fixtures(
                cfg, lesion, calibration, calibration.cdm, tighten=True
            ),
        )
        q0 = np.concatenate([runner.devices.arm.read().q, [runner.devices.cable.read().length_m]])
        state = runner.controller.kinematics.state(q0)
        start_cup = calibration.cup_from_base(state.p_tip[None, :])
        base = Session(
            cfg,
            path_name="teleop",
            waypoints_cup=start_cup,
            calibration=calibration,
            runner=runner,
            trial=None,
            meta=hardware_meta(cfg, calibration, "teleop"),
        )
        scorer = TeleopScorer(
            source, calibration.T_base_cup, lesion, reach_m=cfg.teleop.reach_mm * 1e-3
        )
        return cls._finish(cfg, base, device, source, lesion, scorer, q0)

    @classmethod
    def _finish(
        cls,
        cfg: RunConfig,
        base: Session,
        device: InputDevice,
        source: TeleopSource,
        lesion: LesionMesh | None,
        scorer: TeleopScorer,
        q0: FloatArray,
    ) -> TeleopSession:
        guidance = GuidanceObserver(
            Guidance(guidance_settings(cfg)),
            device,
            base.calibration.T_base_cup,
            base.runner.settings.dt,
        )
        base.meta["config"] = cfg.model_dump(mode="json")
        base.meta["teleop"] = {
            "input": device.name,
            "lesion": cfg.teleop.lesion,
            "lesion_file": LESION_FILE if lesion is not None else None,
            "reach_mm": cfg.teleop.reach_mm,
            "margin_mm": cfg.teleop.margin_mm,
            "cdm_error_mm": cfg.teleop.cdm_error_mm,
        }
        return cls(
            cfg,
            base=base,
            device=device,
            source=source,
            lesion=lesion,
            guidance=guidance,
            scorer=scorer,
            q0=q0,
        )

    # -- running --------------------------------------------------------------------------------
    def run(
        self,
        *,
        out_dir: Path | None = None,
        json_file: Path | None = None,
        console: Any = None,
        observers: list[Observer] | None = None,
    ) -> dict[str, Any]:
        """Run until the input ends, the time limit, a stop or Ctrl-C (see :meth:`Session.run`)."""
        mine: list[Observer] = [self.guidance, self.scorer]
        return super().run(
            out_dir=out_dir,
            json_file=json_file,
            console=console,
            observers=[*mine, *(observers or [])],
        )

    def _log_opened(self, directory: Path) -> None:
        if self.lesion is not None:
            self.lesion.save(directory / LESION_FILE)

    def _log_extra(self) -> Callable[[], tuple[FloatArray | None, FloatArray | None]]:
        source, guidance = self.source, self.guidance
        return lambda: (source.command_cup_mps, guidance.force_n)

    def _summary(
        self, outcome: RunOutcome, tracked: TrackedError | None, wall_s: float
    ) -> dict[str, Any]:
        summary: dict[str, Any] = {
            "status": outcome.status.value,
            "stop_reason": outcome.stop_reason
            or ("the input ended" if outcome.status is RunStatus.COMPLETED else ""),
            "kind": "simulation" if self.trial is not None else "hardware",
            "mode": "teleop",
            "input": self.device.name,
            "controller": self.cfg.controller.mode,
            "duration_s": outcome.duration_s,
            "wall_s": wall_s,
            "ticks": outcome.ticks,
            "statuses": outcome.statuses,
            "regularised_ticks": outcome.regularised_ticks,
            "constraint_violations": None,
            "max_guidance_force_n": self.guidance.guidance.max_force_n,
        }
        if self.trial is not None:
            sc = self.trial.scorer
            summary["constraint_violations"] = int(sum(sc.violation_kinds.values()))
            summary["violation_kinds"] = dict(sc.violation_kinds)
            summary["fixture_active_ticks"] = dict(sc.active_ticks)
            summary["fixture_min_true_margin"] = dict(sc.min_margins)
        summary.update(self.scorer.summary())
        _warn_unkept_body_left(self.scorer, self.cfg.teleop.sample_fractions[0])
        return summary

    def close(self) -> None:
        """Release the input device, then every robot device."""
        try:
            self.device.close()
        finally:
            super().close()


def _source(cfg: RunConfig, device: InputDevice, calibration: SystemCalibration) -> TeleopSource:
    return TeleopSource(
        device,
        T_base_cup=calibration.T_base_cup,
        max_speed_mps=cfg.teleop.max_speed_mm_s * 1e-3,
    )


def _lesion_fixtures(
    cfg: RunConfig,
    lesion: LesionMesh | None,
    calibration: SystemCalibration,
    cdm: CDMModel,
    *,
    tighten: bool,
) -> list[Fixture]:
    """The lesion fixture in ``calibration``'s cup frame.

    ``tighten``: the controller's, tightened by the margins, with its points' step limits
    (``teleop.point_speed_factor``) as a second fixture; else the judge's.
    """
    if lesion is None:
        return []
    t = cfg.teleop
    margin = t.margin_mm * 1e-3
    if tighten:
        _warn_uncovered_model_error(cfg)
        margin += t.cdm_error_mm * 1e-3
        m = calibration.margins(cfg.calibration.confidence)
        if m is not None:
            margin += m.lesion_m
    if t.reach_mm * 1e-3 <= margin:
        raise InvalidInputError(
            f"teleop.reach_mm ({t.reach_mm:g}) must exceed the tip's standoff from the "
            f"lesion wall, {margin * 1e3:.3g} mm (teleop.margin_mm {t.margin_mm:g} plus "
            f"teleop.cdm_error_mm {t.cdm_error_mm:g} plus the calibration's margin): the tip "
            "never comes that close, so no wall would count as covered"
        )
    speed = t.point_speed_factor * t.max_speed_mm_s * 1e-3 if tighten else 0.0
    fixture = LesionFixture(
        lesion,
        calibration.T_base_cup,
        cdm=cdm,
        margin_m=margin,
        sample_fractions=cfg.teleop.sample_fractions,
        point_speed_mps=speed or None,
    )
    return [fixture, *fixture.relies_on()]


def _time_limit(cfg: RunConfig, device: InputDevice) -> float | None:
    if cfg.teleop.time_limit_s is not None:
        return cfg.teleop.time_limit_s
    duration = getattr(device, "duration_s", None)
    if duration is not None:
        return float(duration) + SCRIPT_GRACE_S
    return None


__all__ = [
    "LESION_FILE",
    "SYNTHETIC",
    "TeleopSession",
    "guidance_settings",
    "input_settings",
    "load_lesion",
]
