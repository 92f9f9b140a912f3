"""A set of trials (the paper's experiment, or a user's path), and the statistics over them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tandem.kinematics import CDMModel
from tandem.sim.experiment import (
    Calibration,
    ExperimentSettings,
    TickRecord,
    TrialResult,
    run_trial,
)
from tandem.sim.paths import PAPER_PATHS, check_reachable, load_path_csv, paper_path
from tandem.sim.scene import Scene

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TrialSpec:
    """One trial to run: a named path (cup frame [m]) and a seed."""

    path: str
    waypoints_cup: FloatArray
    seed: int


def resolve_path(name_or_file: str, cdm: CDMModel, scene: Scene) -> tuple[str, FloatArray]:
    """``paper1``/``paper2`` or a CSV file → (name, waypoints); a bad or unreachable file raises."""
    if name_or_file in PAPER_PATHS:
        return name_or_file, paper_path(name_or_file, cdm)
    points = load_path_csv(name_or_file)
    check_reachable(points, cdm, scene.anatomy)
    return Path(name_or_file).stem, points


def plan(
    *, paper: bool, path: str, trials: int, seed: int, cdm: CDMModel, scene: Scene
) -> list[TrialSpec]:
    """Trials to run: the paper's 3 + 2, or ``trials`` of one path. Seeds count up from ``seed``."""
    if paper:
        runs = [("paper1", 3), ("paper2", 2)]
    else:
        if trials < 1:
            from tandem.errors import InvalidInputError

            raise InvalidInputError(f"--trials must be >= 1; got {trials}")
        runs = [(path, trials)]
    out: list[TrialSpec] = []
    k = 0
    for name, n in runs:
        label, points = resolve_path(name, cdm, scene)
        for _ in range(n):
            out.append(TrialSpec(label, points, seed + k))
            k += 1
    return out


def run_plan(
    specs: list[TrialSpec],
    *,
    scene: Scene,
    settings: ExperimentSettings,
    cdm: CDMModel,
    calibration: Calibration | None = None,
    on_tick: Callable[[int, TickRecord], None] | None = None,
) -> list[TrialResult]:
    """Run every trial in order; ``on_tick(trial_index, record)`` follows progress."""
    results = []
    for i, spec in enumerate(specs):
        cb = None if on_tick is None else (lambda rec, i=i: on_tick(i, rec))
        results.append(
            run_trial(
                spec.path,
                spec.waypoints_cup,
                seed=spec.seed,
                scene=scene,
                settings=settings,
                cdm=cdm,
                calibration=calibration,
                on_tick=cb,
            )
        )
    return results


@dataclass(frozen=True)
class UpperBoundTest:
    """One-sided t-test of the pooled tracked error against an upper bound (paper §VII)."""

    bound_mm: float
    samples: int
    mean_mm: float
    t: float
    p: float


def upper_bound_test(results: list[TrialResult], bound_mm: float = 1.0) -> UpperBoundTest:
    """H0: mean error ≥ ``bound_mm``; H1: below. Small p supports "error stays below the bound"."""
    from scipy import stats

    e = np.concatenate([r.errors_m for r in results]) * 1e3
    t, p = stats.ttest_1samp(e, bound_mm, alternative="less")
    return UpperBoundTest(bound_mm, int(e.size), float(e.mean()), float(t), float(p))
