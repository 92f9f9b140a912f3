"""A set of trials (the paper's experiment, or a user's path) run one after the other, with logs."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.anatomy import Anatomy
from tandem.calibration.system import SystemCalibration
from tandem.errors import InvalidInputError
from tandem.io.runlog import RunLogObserver, RunLogWriter
from tandem.kinematics import CDMModel
from tandem.runtime.events import Observer, RunStatus
from tandem.sim.experiment import (
    ExperimentSettings,
    TrialResult,
    build_trial,
    trial_result,
    true_calibration,
)
from tandem.sim.paths import (
    BUILTIN_PATHS,
    PAPER_PATHS,
    WIDE_PATHS,
    check_path,
    load_path_csv,
    paper_path,
)
from tandem.sim.scene import Scene
from tandem.sim.stress import STRESS_PATHS, stress_path

FloatArray = NDArray[np.float64]

#: The most trials one command runs (a typo such as --trials 100000000 is refused at once).
MAX_TRIALS = 1000


@dataclass(frozen=True)
class TrialSpec:
    """One trial to run: a named path (cup frame [m]) and a seed."""

    path: str
    waypoints_cup: FloatArray
    seed: int


def resolve_path(
    name_or_file: str, cdm: CDMModel, scene: Scene | Anatomy
) -> tuple[str, FloatArray]:
    """A built-in path (``paper1``, ``paper2``, ``stress-*``) or a CSV file → (name, waypoints).

    A malformed file, or one whose waypoints or segments cannot be reached, raises before
    anything moves.
    """
    anatomy = scene if isinstance(scene, Anatomy) else scene.anatomy
    if name_or_file in PAPER_PATHS:
        return name_or_file, paper_path(name_or_file, cdm)
    if name_or_file in WIDE_PATHS:
        points = paper_path(name_or_file, cdm)
        check_path(points, cdm, anatomy)
        return name_or_file, points
    if name_or_file in STRESS_PATHS:
        points = stress_path(name_or_file, cdm, anatomy)
        check_path(points, cdm, anatomy)
        return name_or_file, points
    points = load_path_csv(name_or_file, builtins=BUILTIN_PATHS)
    check_path(points, cdm, anatomy)
    return Path(name_or_file).stem, points


def plan(
    *, paper: bool, path: str, trials: int, seed: int, cdm: CDMModel, scene: Scene
) -> list[TrialSpec]:
    """Trials to run: the paper's 3 + 2, or ``trials`` of one path. Seeds count up from ``seed``."""
    if seed < 0:
        raise InvalidInputError(f"--seed must be >= 0; got {seed}")
    if paper:
        runs = [("paper1", 3), ("paper2", 2)]
    else:
        if not 1 <= trials <= MAX_TRIALS:
            raise InvalidInputError(f"--trials must be in 1..{MAX_TRIALS}; got {trials}")
        runs = [(path, trials)]
    out: list[TrialSpec] = []
    k = 0
    for name, n in runs:
        label, points = resolve_path(name, cdm, scene)
        for _ in range(n):
            out.append(TrialSpec(label, points, seed + k))
            k += 1
    return out


def trial_directory_name(index: int, spec: TrialSpec) -> str:
    """``trial-NN-PATH-seedS``: the run directory of the index-th trial (from 0)."""
    return f"trial-{index + 1:02d}-{spec.path}-seed{spec.seed}"


def trial_meta(
    spec: TrialSpec, scene: Scene, settings: ExperimentSettings, calibration: SystemCalibration
) -> dict[str, Any]:
    """What a run directory's ``meta.json`` records about the trial (SI, named units).

    Arrays and enums are made JSON-ready by the writer.
    """
    return {
        "kind": "simulation",
        "path": spec.path,
        "seed": spec.seed,
        "controller": settings.mode.value,
        "settings": asdict(settings),
        "scene": {
            "arm": scene.arm_name,
            "T_flange_cdmbase": scene.T_flange_cdmbase,
            "T_base_cup": scene.T_base_cup,
            "T_base_ref": scene.T_base_ref,
            "anatomy": asdict(scene.anatomy),
        },
        "controller_calibration": {
            "T_flange_cdmbase": calibration.T_flange_cdmbase,
            "T_base_cup": calibration.T_base_cup,
            "T_base_ref": calibration.T_base_ref,
            "cdm": calibration.cdm.params.to_dict(),
        },
    }


@dataclass
class CampaignResult:
    """The trials that ran, and whether a signal cut the campaign short."""

    results: list[TrialResult]
    interrupted: bool
    directories: list[Path]


def run_plan(
    specs: Sequence[TrialSpec],
    *,
    scene: Scene,
    settings: ExperimentSettings,
    cdm: CDMModel,
    calibration: SystemCalibration | None = None,
    observers_for: Callable[[int, TrialSpec], Sequence[Observer]] | None = None,
    log_root: Path | None = None,
) -> CampaignResult:
    """Run every trial in order; ``observers_for(index, spec)`` gives each trial's observers.

    With ``log_root``, each trial writes a run directory ``trial-NN-PATH-seedS`` under it as it
    runs. A signal (SIGINT/SIGTERM) ends the current trial cleanly and skips the rest.
    """
    results: list[TrialResult] = []
    directories: list[Path] = []
    calib = calibration or true_calibration(scene, cdm)
    for i, spec in enumerate(specs):
        wall0 = time.perf_counter()
        extra = list(observers_for(i, spec)) if observers_for is not None else []
        trial = build_trial(
            spec.waypoints_cup,
            seed=spec.seed,
            scene=scene,
            settings=settings,
            calibration=calib,
            cdm=cdm,
            observers=extra,
        )
        log: RunLogObserver | None = None
        if log_root is not None:
            directory = log_root / trial_directory_name(i, spec)
            writer = RunLogWriter(
                directory, trial_meta(spec, scene, settings, calib), spec.waypoints_cup
            )
            directories.append(directory)
            log = RunLogObserver(writer, true_tip_cup=trial.scorer.true_tip, close=False)
            trial.runner.observers.append(log)
        outcome = trial.runner.run()
        result = trial_result(
            spec.path,
            spec.seed,
            spec.waypoints_cup,
            trial,
            outcome,
            time.perf_counter() - wall0,
            settings.mode,
        )
        if log is not None:
            log.writer.close(
                result.summary(), status=outcome.status.value, stop_reason=outcome.stop_reason
            )
        if outcome.error is not None:
            raise outcome.error
        results.append(result)
        if outcome.status is RunStatus.INTERRUPTED:
            return CampaignResult(results, True, directories)
    return CampaignResult(results, False, directories)
