"""A set of trials (the paper's experiment, or a user's path), and the statistics over them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.errors import InvalidInputError
from tandem.io.runlog import RunLogWriter
from tandem.kinematics import CDMModel
from tandem.sim.experiment import (
    Calibration,
    ExperimentSettings,
    TickRecord,
    TrialResult,
    run_trial,
    true_calibration,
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


def trial_meta(
    spec: TrialSpec, scene: Scene, settings: ExperimentSettings, calibration: Calibration
) -> dict[str, Any]:
    """What a run directory's ``meta.json`` records about the trial (SI, named units).

    Arrays and enums are made JSON-ready by the writer.
    """
    return {
        "kind": "simulation",
        "path": spec.path,
        "seed": spec.seed,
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


def run_plan(
    specs: list[TrialSpec],
    *,
    scene: Scene,
    settings: ExperimentSettings,
    cdm: CDMModel,
    calibration: Calibration | None = None,
    on_tick: Callable[[int, TickRecord], None] | None = None,
    log_root: Path | None = None,
) -> list[TrialResult]:
    """Run every trial in order; ``on_tick(trial_index, record)`` follows progress.

    With ``log_root``, each trial writes a run directory ``trial-NN-PATH-seedS`` under it as it runs.
    """
    results = []
    for i, spec in enumerate(specs):
        calib = calibration or true_calibration(scene, cdm)
        writer = None
        if log_root is not None:
            writer = RunLogWriter(
                log_root / f"trial-{i + 1:02d}-{spec.path}-seed{spec.seed}",
                trial_meta(spec, scene, settings, calib),
                spec.waypoints_cup,
            )

        def cb(rec: TickRecord, i: int = i, writer: RunLogWriter | None = writer) -> None:
            if writer is not None:
                writer.write(
                    time_s=rec.time_s,
                    q=rec.q,
                    dq=rec.dq,
                    marker_cup_m=rec.marker_cup,
                    true_tip_cup_m=rec.true_tip_cup,
                    goal_index=rec.goal_index,
                    status=rec.status.value,
                    active=rec.active,
                    solve_time_s=rec.solve_time_s,
                    iterations=rec.iterations,
                )
            if on_tick is not None:
                on_tick(i, rec)

        try:
            result = run_trial(
                spec.path,
                spec.waypoints_cup,
                seed=spec.seed,
                scene=scene,
                settings=settings,
                cdm=cdm,
                calibration=calib,
                on_tick=cb if (writer is not None or on_tick is not None) else None,
            )
        except BaseException:
            if writer is not None:
                writer.close(status="interrupted")
            raise
        if writer is not None:
            writer.close(result.summary())
        results.append(result)
    return results


#: The rows of the paper's Table I, then the simulator's truth: label, trial-summary key, format.
TABLE_I_ROWS: tuple[tuple[str, str, str], ...] = (
    ("Mean Error (mm)", "mean_error_mm", "{:.2f}"),
    ("Maximum Error (mm)", "max_error_mm", "{:.2f}"),
    ("Stdev of Error (mm)", "std_error_mm", "{:.2f}"),
    ("True mean error (mm)", "true_mean_error_mm", "{:.2f}"),
    ("True max error (mm)", "true_max_error_mm", "{:.2f}"),
    ("Traversal (s, simulated)", "duration_s", "{:.0f}"),
    ("Waypoints reached", "waypoints_reached", "{}"),
    ("Constraint violations", "constraint_violations", "{}"),
)


@dataclass(frozen=True)
class UpperBoundTest:
    """One-sided t-test of the pooled tracked error against an upper bound (paper §VII)."""

    bound_mm: float
    samples: int
    mean_mm: float
    t: float
    p: float

    def describe(self) -> str:
        """One line for terminals and reports."""
        p = "< 1e-300" if self.p == 0.0 else f"= {self.p:.2g}"
        return (
            f"One-sided t-test, H0: mean tracked error >= {self.bound_mm:.1f} mm: n = {self.samples}, "
            f"mean = {self.mean_mm:.3f} mm, t = {self.t:.1f}, p {p}"
        )


def upper_bound_test(errors_mm: FloatArray, bound_mm: float = 1.0) -> UpperBoundTest:
    """H0: mean error ≥ ``bound_mm``; H1: below. Small p supports "error stays below the bound"."""
    from scipy import stats

    e = np.asarray(errors_mm, dtype=np.float64)
    if e.size < 2:
        return UpperBoundTest(
            bound_mm,
            int(e.size),
            float(np.mean(e)) if e.size else float("nan"),
            float("nan"),
            float("nan"),
        )
    t, p = stats.ttest_1samp(e, bound_mm, alternative="less")
    return UpperBoundTest(bound_mm, int(e.size), float(e.mean()), float(t), float(p))
