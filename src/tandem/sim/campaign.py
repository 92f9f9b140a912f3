"""A set of trials (the paper's experiment, or a user's path) with logs, serial or in parallel.

The trials run one after the other in this process, or in worker processes (one per core), with
the same results, logs and seeds either way.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem._validate import MAX_SEED
from tandem.anatomy import Anatomy
from tandem.calibration.system import SystemCalibration
from tandem.errors import InvalidInputError, OutputError
from tandem.io.runlog import RunLogObserver, RunLogWriter, file_name
from tandem.kinematics import CDMModel
from tandem.runtime.events import Observer, RunContext, RunOutcome, RunStatus, TickEvent
from tandem.runtime.runner import waypoints_reached
from tandem.sim.experiment import (
    ExperimentSettings,
    SimTrial,
    TrialResult,
    build_trial,
    trial_result,
    true_calibration,
)
from tandem.sim.faults import warn_if_not_reached
from tandem.sim.paths import (
    BUILTIN_PATHS,
    PAPER_PATHS,
    WIDE_PATHS,
    check_path,
    load_path_csv,
    paper_path,
    warn_if_within_tolerance,
)
from tandem.sim.pool import report_progress, run_in_pool, stop_requested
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


class PathNameWarning(UserWarning):
    """A path name that is a built-in's and a file's: the built-in runs."""


def warn_if_shadowed(name: str, file: Path, *, stacklevel: int = 2) -> None:
    """Warn where ``name`` is a built-in path's and ``file`` (where that name would be) exists."""
    if name in BUILTIN_PATHS and file.is_file():
        warnings.warn(
            f"{name} is a built-in path, which runs; the file {file} is not read (give "
            f"./{name} for it)",
            PathNameWarning,
            stacklevel=stacklevel,
        )


def resolve_path(
    name_or_file: str, cdm: CDMModel, scene: Scene | Anatomy
) -> tuple[str, FloatArray]:
    """A built-in path (``paper1``, ``paper2``, ``stress-*``) or a CSV file → (name, waypoints).

    A malformed file, or one whose waypoints or segments cannot be reached, raises before
    anything moves.
    """
    anatomy = scene if isinstance(scene, Anatomy) else scene.anatomy
    warn_if_shadowed(name_or_file, Path(name_or_file), stacklevel=3)
    if name_or_file in PAPER_PATHS or name_or_file in WIDE_PATHS:  # in this workspace too
        points = paper_path(name_or_file, cdm)
        check_path(points, cdm, anatomy)
        return name_or_file, points
    if name_or_file in STRESS_PATHS:
        points = stress_path(name_or_file, cdm, anatomy)
        check_path(points, cdm, anatomy)
        return name_or_file, points
    points = load_path_csv(name_or_file, builtins=BUILTIN_PATHS)
    check_path(points, cdm, anatomy)
    file = Path(name_or_file)  # named by its stem; by its whole name where that is a built-in's
    return (file.name if file.stem in BUILTIN_PATHS else file.stem), points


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
    count = sum(n for _, n in runs)
    if seed + count - 1 > MAX_SEED:  # each trial's seed must be one a later --seed can give
        raise InvalidInputError(
            f"the first seed (--seed, or run.seed) {seed} with {count} trials gives seeds up to "
            f"{seed + count - 1}, above the largest seed {MAX_SEED} (2^63 - 1); give a first "
            f"seed of at most {MAX_SEED - count + 1}"
        )
    out: list[TrialSpec] = []
    k = 0
    for name, n in runs:
        label, points = resolve_path(name, cdm, scene)
        for _ in range(n):
            out.append(TrialSpec(label, points, seed + k))
            k += 1
    return out


def trial_directory_name(index: int, spec: TrialSpec) -> str:
    """``trial-NN-PATH-seedS``: the run directory of the index-th trial (from 0).

    A long path name is shortened (:func:`~tandem.io.runlog.file_name`).
    """
    return f"trial-{index + 1:02d}-{file_name(spec.path)}-seed{spec.seed}"


def trial_meta(
    spec: TrialSpec, scene: Scene, settings: ExperimentSettings, trial: SimTrial
) -> dict[str, Any]:
    """What a run directory's ``meta.json`` records about the trial (SI, named units).

    ``settings`` are the inputs; ``in_effect`` what the trial runs with where it differs
    (:meth:`SimTrial.settings_in_effect`). Arrays and enums are made JSON-ready by the writer.
    """
    calibration = trial.calibration
    return {
        "kind": "simulation",
        "path": spec.path,
        "seed": spec.seed,
        "controller": settings.mode.value,
        "settings": asdict(settings),
        "in_effect": trial.settings_in_effect(settings),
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


@dataclass(frozen=True)
class _Trial:
    """One trial of a campaign and everything it is run with (what a worker receives)."""

    index: int
    spec: TrialSpec
    scene: Scene
    settings: ExperimentSettings
    cdm: CDMModel
    calibration: SystemCalibration
    log_root: Path | None


@dataclass
class _TrialDone:
    """A trial that ran: its result, how it ended, its run directory and its error, if any."""

    index: int
    result: TrialResult
    interrupted: bool
    directory: Path | None
    error: BaseException | None


class _Progress:
    """Runner observer reporting the waypoints reached (when they change, not every tick)."""

    def __init__(self, index: int, report: Callable[[int, int], None]) -> None:
        self.index = index
        self.report = report
        self._shown = -1

    def on_start(self, context: RunContext) -> None:
        del context

    def on_tick(self, tick: TickEvent) -> None:
        reached = waypoints_reached(tick.step.goal)
        if reached != self._shown:
            self._shown = reached
            self.report(self.index, reached)

    def on_end(self, outcome: RunOutcome) -> None:
        del outcome


def _run_one(
    job: _Trial,
    observers: Sequence[Observer] = (),
    progress: Callable[[int, int], None] | None = None,
) -> _TrialDone:
    """Build, run and score one trial, writing its run directory (the same in a worker)."""
    wall0 = time.perf_counter()
    spec = job.spec
    extra = list(observers)
    if progress is not None:
        extra.append(_Progress(job.index, progress))
    trial = build_trial(
        spec.waypoints_cup,
        seed=spec.seed,
        scene=job.scene,
        settings=job.settings,
        calibration=job.calibration,
        cdm=job.cdm,
        observers=extra,
        path_name=spec.path,
    )
    log: RunLogObserver | None = None
    directory: Path | None = None
    if job.log_root is not None:
        directory = job.log_root / trial_directory_name(job.index, spec)
        meta = trial_meta(spec, job.scene, job.settings, trial)
        writer = RunLogWriter(directory, meta, spec.waypoints_cup)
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
        job.settings.mode,
    )
    error = outcome.error
    if log is not None:
        try:
            log.writer.close(
                result.summary(), status=outcome.status.value, stop_reason=outcome.stop_reason
            )
        except OutputError as exc:  # (a full disk): the trial's own error, unless it was the log's
            error = exc if error is None or isinstance(error, OutputError) else error
    interrupted = outcome.status is RunStatus.INTERRUPTED
    return _TrialDone(job.index, result, interrupted, directory, error)


def _run_in_worker(job: _Trial) -> _TrialDone | None:
    """A worker's trial (None: the campaign was stopping, so it did not start)."""
    if stop_requested():
        return None
    return _run_one(job, progress=report_progress)


def run_plan(
    specs: Sequence[TrialSpec],
    *,
    scene: Scene,
    settings: ExperimentSettings,
    cdm: CDMModel,
    calibration: SystemCalibration | None = None,
    observers_for: Callable[[int, TrialSpec], Sequence[Observer]] | None = None,
    log_root: Path | None = None,
    jobs: int = 1,
    on_progress: Callable[[int, int], None] | None = None,
) -> CampaignResult:
    """Run every trial; ``observers_for(index, spec)`` gives each trial's observers.

    With ``log_root``, each trial writes a run directory ``trial-NN-PATH-seedS`` under it as it
    runs. A signal (SIGINT/SIGTERM) ends the current trial(s) cleanly and skips the rest.

    Args:
        specs: the trials.
        scene: the simulated setup.
        settings: the experiment's settings.
        cdm: the controller's CDM model.
        calibration: what the controller believes (default: the truth, with ``cdm``).
        observers_for: observers for each trial. They run in this process, so they make the
            trials run one after the other, whatever ``jobs`` says.
        log_root: where the run directories go (None: no logs).
        jobs: trials run at once, each in a worker process (:mod:`tandem.sim.pool`); 1 runs
            them one after the other in this process. Results, logs and seeds are the same.
        on_progress: ``on_progress(index, waypoints_reached)`` in this process as trials go.

    """
    calib = calibration or true_calibration(scene, cdm)
    for name in dict.fromkeys(spec.path for spec in specs):  # each path once, in order
        first = next(spec for spec in specs if spec.path == name)
        warn_if_within_tolerance(first.waypoints_cup, settings.step.waypoint_tolerance_m, name)
    trials = [
        _Trial(i, spec, scene, settings, cdm, calib, log_root) for i, spec in enumerate(specs)
    ]
    if jobs > 1 and len(trials) > 1 and observers_for is None:
        done = run_in_pool(
            _run_in_worker,
            trials,
            jobs=jobs,
            stops=lambda d: d.interrupted or d.error is not None,
            on_progress=on_progress,
        )
        for d in done:
            if d.error is not None:
                raise d.error
        finished = CampaignResult(
            [d.result for d in done],
            any(d.interrupted for d in done),
            [d.directory for d in done if d.directory is not None],
        )
        return _faults_said(finished, settings)
    results: list[TrialResult] = []
    directories: list[Path] = []
    for job in trials:
        extra = observers_for(job.index, job.spec) if observers_for is not None else ()
        d = _run_one(job, extra, on_progress)
        if d.directory is not None:
            directories.append(d.directory)
        if d.error is not None:
            raise d.error
        results.append(d.result)
        if d.interrupted:
            return _faults_said(CampaignResult(results, True, directories), settings)
    return _faults_said(CampaignResult(results, False, directories), settings)


def _faults_said(result: CampaignResult, settings: ExperimentSettings) -> CampaignResult:
    """``result``, once the faults its finished trials ended before are warned about."""
    ends = [r.duration_s for r in result.results if r.status != RunStatus.INTERRUPTED.value]
    warn_if_not_reached(settings.devices.faults, ends)
    return result
