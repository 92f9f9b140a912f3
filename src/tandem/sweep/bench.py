"""``python -m tandem.sweep.bench``: the sweep engine's overhead on each backend (not a test).

It runs the same trials (``--trials``, default 40: the whole of paper2, 66 waypoints and about
90 s simulated, one seed each; ``--waypoints N`` keeps only the first N) serially to time each
trial, then on the process pool (``spawn`` and ``fork``) and on a local Ray (when installed),
and prints each backend's wall time against the slowest core's share: the sum of the serial
trial times split over the workers. The serial trials run in two halves, one before the
parallel runs and one after, so that a host whose speed drifts during the benchmark (a VM's
did by up to 1.6x within minutes) gives a share from both ends; the two halves' mean trial
times are printed, and a drift of more than 10 % is named as the ratios' error. Issue 13's
target is a ratio <= 1.2 with the process pool and with Ray (2 cores, 40 trials). The wall
times include starting and stopping the backend (the pool's workers, Ray's processes); "after
start" leaves Ray's start out. The table and report are not written.

The ratio is the product of three factors, printed too: ``engine`` (wall time / the busiest
worker's summed trial times: what the pool or Ray adds), ``balance`` (the busiest worker /
an even split of the parallel trial times) and ``contention`` (the trials' summed times in
parallel / serially: trials slowed by sharing the machine, or by the machine's speed drifting
between the serial runs and this one; 1.0 on steady idle cores). On a machine that other jobs
load, only the first two say anything about the engine.

The engine's cost is about fixed per sweep: the pool's workers import tandem (under a second
each, in parallel; nothing with ``fork``), and a local Ray starts and stops its own processes
(about 2 s to the first task on 2 cores, whose CPU it takes from the trials while it starts,
and 0.1-0.4 s to stop; ``ray.init``'s full set took 3-5 s and 1.4 s: see
:func:`tandem.sweep.backends._lean_head`). Each worker's first trial also loads the compiled
kernels (the serial run's is paid by an untimed trial before it). The engine's share of the
wall time therefore falls as the trials get longer: the README gives the figures for whole
paper2 trials and for 30-waypoint ones.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from tandem.io.runlog import json_text
from tandem.provenance import machine_info
from tandem.sweep.backends import Backend, available_cores
from tandem.sweep.campaign import run_sweep
from tandem.sweep.design import SeedRange, Sweep, SweepFile, plan_sweep
from tandem.sweep.runner import run_trial

__all__ = ["bench", "main"]

#: paper2's waypoints: ``--waypoints`` keeps the first N of them.
PAPER2_WAYPOINTS = 66
#: A change of the serial trials' mean time, between before and after, that is named [fraction].
DRIFT_WARNING = 0.10


def _sweep(folder: Path, trials: int, waypoints: int) -> tuple[Sweep, int]:
    """``trials`` seeds of paper2's first ``waypoints`` waypoints (0: all); and how many."""
    from tandem.kinematics import default_cdm
    from tandem.sim.paths import paper_path, save_path_csv

    if waypoints < 0:
        raise ValueError(f"waypoints must be >= 0 (0: the whole path); got {waypoints}")
    points = paper_path("paper2", default_cdm())
    if waypoints > 0:
        points = points[:waypoints]
    csv = folder / "bench-path.csv"
    save_path_csv(csv, points)
    file = SweepFile(paths=[csv.name], seeds=SeedRange(start=0, count=trials))
    return plan_sweep(file, source=folder / "bench.toml"), int(points.shape[0])


def _timed(sweep: Sweep, out: Path, backend: Backend, **kw: Any) -> dict[str, Any]:
    started: list[float] = []
    t0 = time.perf_counter()
    outcome = run_sweep(
        sweep,
        out,
        backend=backend,
        report=False,
        on_start=lambda n, done: started.append(time.perf_counter()),
        **kw,
    )
    t1 = time.perf_counter()
    ok = sum(r["status"] == "completed" for r in outcome.records)
    if ok != len(sweep.trials):
        raise RuntimeError(f"{backend.value}: only {ok} of {len(sweep.trials)} trials completed")
    busy: dict[str, float] = {}
    for r in outcome.records:
        busy[r["worker"]] = busy.get(r["worker"], 0.0) + float(r["trial_wall_s"])
    return {
        "wall_s": outcome.run_wall_s,
        "after_start_s": outcome.run_wall_s - ((started[0] - t0) if started else 0.0),
        "trial_sum_s": sum(float(r["trial_wall_s"]) for r in outcome.records),
        "trial_cpu_sum_s": sum(float(r["trial_cpu_s"]) for r in outcome.records),
        "busiest_worker_s": max(busy.values()),
        "total_s": t1 - t0,
    }


def _halves(sweep: Sweep) -> tuple[Sweep, Sweep | None]:
    """The first and second half of the trials (one trial: all of it, and ``None``)."""
    if len(sweep.trials) < 2:
        return sweep, None
    half = len(sweep.trials) // 2
    return replace(sweep, trials=sweep.trials[:half]), replace(sweep, trials=sweep.trials[half:])


def _joined(
    before: dict[str, Any], after: dict[str, Any] | None, halves: tuple[Sweep, Sweep | None]
) -> dict[str, Any]:
    """The serial figures of both halves, with each half's mean trial time and their ratio."""
    mean_before = before["trial_sum_s"] / len(halves[0].trials)
    if after is None or halves[1] is None:
        return {**before, "mean_before_s": mean_before, "mean_after_s": None, "drift": None}
    mean_after = after["trial_sum_s"] / len(halves[1].trials)
    joined = {k: before[k] + after[k] for k in ("wall_s", "trial_sum_s", "trial_cpu_sum_s")}
    return {
        **joined,
        "mean_before_s": mean_before,
        "mean_after_s": mean_after,
        "drift": mean_after / mean_before,  # > 1: the host was slower at the end
    }


def bench(
    *,
    trials: int = 40,
    waypoints: int = 0,
    workers: int | None = None,
    ray: bool = True,
    start_methods: tuple[str, ...] = ("spawn", "fork"),
) -> dict[str, Any]:
    """Run the benchmark; returns the figures (seconds and ratios)."""
    n = workers or available_cores()
    out: dict[str, Any] = {
        "machine": machine_info(),
        "trials": trials,
        "waypoints": waypoints,
        "workers": n,
        "load_average_start": os.getloadavg(),
    }
    with tempfile.TemporaryDirectory(prefix="tandem-sweep-bench-") as tmp:
        folder = Path(tmp)
        sweep, out["waypoints"] = _sweep(folder, trials, waypoints)
        halves = _halves(sweep)
        # Untimed: a process's first trial loads the compiled kernels (about a second), which
        # would count in the share and bias the drift (the pool's and Ray's workers pay it).
        run_trial(sweep.trials[0])
        before = _timed(halves[0], folder / "serial-before", Backend.SERIAL)
        runs: dict[str, dict[str, Any]] = {}
        for method in start_methods:
            r = _timed(
                sweep, folder / f"process-{method}", Backend.PROCESS, workers=n, start_method=method
            )
            runs[f"process ({method})"] = r
        if ray:
            try:
                import ray as _ray  # noqa: F401
            except ImportError:
                out["ray"] = "not installed"
            else:
                r = _timed(sweep, folder / "ray", Backend.RAY, workers=n)
                runs["Ray"] = r
        after = _timed(halves[1], folder / "serial-after", Backend.SERIAL) if halves[1] else None
        serial = _joined(before, after, halves)
        share = serial["trial_sum_s"] / n
        out["serial"] = serial
        out["core_share_s"] = share
        for r in runs.values():
            r["ratio"] = r["wall_s"] / share
            r["ratio_after_start"] = r["after_start_s"] / share
            # ratio = engine x balance x contention:
            r["engine"] = r["wall_s"] / r["busiest_worker_s"]  # wall beyond the busiest worker
            r["balance"] = r["busiest_worker_s"] / (r["trial_sum_s"] / n)  # uneven split
            r["contention"] = r["trial_sum_s"] / serial["trial_sum_s"]  # trials slowed in parallel
        out["runs"] = runs
    out["load_average_end"] = os.getloadavg()
    return out


def _print(result: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    s = result["serial"]
    t = Table(
        title=f"tandem sweep: {result['trials']} trials of {result['waypoints']} waypoints, "
        f"{result['workers']} workers ({result['machine']['cores']} cores)"
    )
    for col in (
        "backend",
        "wall [s]",
        "wall / core share",
        "after start [s]",
        "ratio after start",
        "trials' sum [s]",
        "trials' CPU [s]",
        "engine",
        "balance",
        "contention",
    ):
        t.add_column(col, justify="right" if col != "backend" else "left")
    t.add_row(
        "serial",
        f"{s['wall_s']:.1f}",
        *["-"] * 3,
        f"{s['trial_sum_s']:.1f}",
        f"{s['trial_cpu_sum_s']:.1f}",
        *["-"] * 3,
    )
    for name, r in result["runs"].items():
        t.add_row(
            name,
            f"{r['wall_s']:.1f}",
            f"{r['ratio']:.2f}",
            f"{r['after_start_s']:.1f}",
            f"{r['ratio_after_start']:.2f}",
            f"{r['trial_sum_s']:.1f}",
            f"{r['trial_cpu_sum_s']:.1f}",
            f"{r['engine']:.2f}",
            f"{r['balance']:.2f}",
            f"{r['contention']:.2f}",
        )
    console = Console(width=max(Console().width, 150))
    console.print(t)
    console.print(
        f"slowest core's share: {s['trial_sum_s']:.1f} s / {result['workers']} = "
        f"{result['core_share_s']:.1f} s (target: wall <= 1.2x). Load average "
        f"{result['load_average_start'][0]:.1f} at the start, {result['load_average_end'][0]:.1f} "
        "at the end."
    )
    if s["drift"] is not None:
        drift = s["drift"]
        console.print(
            f"serial trials: {s['mean_before_s']:.2f} s on average before the parallel runs, "
            f"{s['mean_after_s']:.2f} s after them ({drift:.2f}x)"
            + (
                f": the host's speed changed by {abs(drift - 1):.0%} during the benchmark, and "
                "the ratios carry an error of that order"
                if abs(drift - 1) > DRIFT_WARNING
                else ""
            )
            + "."
        )


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m tandem.sweep.bench [--trials N] [--json]``."""
    p = argparse.ArgumentParser(prog="python -m tandem.sweep.bench", description=__doc__)
    p.add_argument("--trials", type=int, default=40)
    p.add_argument(
        "--waypoints", type=int, default=0, help="the first N of paper2's (default 0: all 66)"
    )
    p.add_argument("--workers", type=int, help="default: every core")
    p.add_argument("--no-ray", action="store_true")
    p.add_argument("--start-methods", default="spawn,fork", help="default: spawn,fork")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = p.parse_args(argv)
    # Refused before the serial run (minutes), not after it, and not quietly changed.
    whole = PAPER2_WAYPOINTS
    if args.waypoints < 0 or args.waypoints == 1 or args.waypoints > whole:
        p.error(
            f"--waypoints must be 0 (the whole path) or 2..{whole} (paper2 has {whole}); "
            f"got {args.waypoints}"
        )
    if args.trials < 1:
        p.error(f"--trials must be >= 1; got {args.trials}")
    if args.workers is not None and args.workers < 1:
        p.error(f"--workers must be >= 1 (default: every core); got {args.workers}")
    methods = tuple(m for m in args.start_methods.split(",") if m)
    known = multiprocessing.get_all_start_methods()
    for method in methods:
        if method not in known:
            p.error(f"--start-methods: {method!r} is not one of {', '.join(known)} here")
    result = bench(
        trials=args.trials,
        waypoints=args.waypoints,
        workers=args.workers,
        ray=not args.no_ray,
        start_methods=methods,
    )
    if args.json:
        print(json_text(result), end="")
    else:
        _print(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
