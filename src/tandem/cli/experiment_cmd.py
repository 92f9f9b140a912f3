"""``tandem experiment``: the paper's experiment in the simulator, reported as Table I."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn
from rich.table import Table

from tandem.analysis.table import TABLE_I_ROWS, upper_bound_test
from tandem.cli.common import (
    EXPERIMENT_UNUSED,
    add_json_option,
    add_run_options,
    add_view_address,
    config_reads,
    non_negative_int,
    output_dir,
    output_file,
    path_help,
    path_seed_items,
    refuse_conflicting,
    refuse_force_alone,
    refuse_path_with_paper,
    refuse_unused_sets,
    run_overrides,
    view_address,
    warn_path_under_paper,
)
from tandem.cli.launch import EXIT_INTERRUPTED
from tandem.config.loading import warn_unread_tables
from tandem.errors import InvalidInputError
from tandem.provenance import machine_info
from tandem.runtime import signals
from tandem.runtime.events import LoopTiming, Observer
from tandem.sim.experiment import TrialResult


def add_parser(sub: Any) -> None:
    """Register ``experiment``."""
    ex = sub.add_parser(
        "experiment",
        help="run the paper's path-following experiment in the simulator",
        description="Follow goal paths behind the acetabular cup in the simulated setup and "
        "report the errors as the paper's Table I. Paths are in the cup frame: origin at the "
        "centre of the screw hole, z along the entry axis into the cup, millimetres. Exit status: "
        "0 every trial reached every waypoint with no constraint violation; 1 otherwise (the "
        "output says which); 2 bad input (nothing ran); 130 interrupted (partial results kept).",
    )
    ex.add_argument(
        "--paper",
        action="store_true",
        help="the paper's whole experiment: paper1 three trials, paper2 two trials",
    )
    ex.add_argument(
        "--path",
        help=path_help("the configuration's run.path: paper1 without --config"),
    )
    ex.add_argument("--trials", type=int, help="trials of the path (default: 1)")
    ex.add_argument(
        "--seed",
        type=non_negative_int,
        default=None,
        help="seed of the first trial; each next trial adds 1 (default: the configuration's "
        "run.seed, 0 without one)",
    )
    ex.add_argument("--config", help="a run configuration (TOML) whose settings to use")
    ex.add_argument(
        "--out", help="a new directory for one run directory per trial, results.json and the report"
    )
    add_json_option(ex, "write the results as JSON to this file")
    ex.add_argument(
        "--no-figures", action="store_true", help="do not write the report and its PNG figures"
    )
    ex.add_argument(
        "--jobs",
        type=_jobs,
        metavar="N",
        help="trials run at once, each in a worker process (default: one per core; 1: one after "
        "the other in this process); results, logs and seeds are the same",
    )
    ex.add_argument(
        "--view",
        action="store_true",
        help="show the simulation live in the browser (runs the trials one after the other)",
    )
    add_view_address(ex)
    ex.add_argument(
        "--calibrated",
        action="store_true",
        help="calibrate the simulated setup first (hand-eye, pivot, CDM fit) and run the "
        "controller on the calibrated parameters, with fixtures tightened by the calibration's "
        "uncertainty [calibration.source='simulated']",
    )
    add_run_options(ex)


def table_one(results: Sequence[TrialResult], title: str = "Path") -> list[Table]:
    """One table per path, laid out like the paper's Table I (plus the simulator's truth)."""
    tables = []
    for path in dict.fromkeys(r.path for r in results):
        rs = [r for r in results if r.path == path]
        t = Table(title=f"{title} {escape(path)}")
        t.add_column("")
        for i in range(len(rs)):
            t.add_column(f"Trial {i + 1}", justify="right")
        summaries = [r.summary() for r in rs]
        for label, key, fmt in TABLE_I_ROWS:
            t.add_row(label, *[fmt.format(s[key]) for s in summaries])
        t.add_row(
            "Fixture activity (ticks)",
            *[
                ", ".join(f"{k} {v}" for k, v in s["fixture_active_ticks"].items() if v) or "none"  # type: ignore[attr-defined]
                for s in summaries
            ],
        )
        tables.append(t)
    return tables


def _jobs(text: str) -> int:
    """Argparse type: an integer >= 1 (worker processes)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1; got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1; got {value}")
    return value


class _Bars:
    """The progress bars, moved with the waypoints and redrawn at most every 0.1 s.

    The display has no refresh thread (``auto_refresh=False``), so worker processes can be
    forked while it shows.
    """

    def __init__(self, progress: Progress, tasks: list[TaskID]) -> None:
        self.progress = progress
        self.tasks = tasks
        self._drawn = 0.0

    def __call__(self, index: int, reached: int) -> None:
        self.progress.update(self.tasks[index], completed=reached)
        now = time.monotonic()
        if now - self._drawn >= 0.1:
            self._drawn = now
            self.progress.refresh()


#: The loop's parts as ``tandem experiment`` names them (observers by their class).
_PART_NAMES = {
    "observer TrialScorer": "scorer",
    "observer RunLogObserver": "run log",
    "pacer": "simulator",
}


def _timing_line(results: Sequence[TrialResult]) -> tuple[str, dict[str, float]]:
    """Mean time per tick of each part of the loop over every trial [µs], and a line to print."""
    total = LoopTiming()
    for r in results:
        if r.timing is not None:
            total.add(r.timing)
    if not total.ticks:
        return "", {}
    parts: dict[str, float] = {}
    for key, us in total.per_tick_us().items():
        name = _PART_NAMES.get(key, "observers" if key.startswith("observer ") else key)
        parts[name] = parts.get(name, 0.0) + us
    sim = sum(v for k, v in parts.items() if k not in ("control", "supervisor", "total"))
    shown = ", ".join(f"{k} {v:.0f}" for k, v in parts.items() if k != "total")
    line = (
        f"Per tick (µs, mean of {total.ticks} ticks): {shown}; total {parts['total']:.0f} "
        f"(controller and supervisor {parts['control'] + parts['supervisor']:.0f}, "
        f"the rest {sim:.0f})."
    )
    return line, parts


def _check_arguments(args: argparse.Namespace) -> None:
    refuse_path_with_paper(args)
    sets = [(f"--set {item}", item) for item in args.set]
    refuse_conflicting([*path_seed_items(args), *sets])
    if args.view and args.jobs is not None and args.jobs > 1:
        raise InvalidInputError(
            f"--view shows one trial at a time; it cannot be combined with --jobs {args.jobs}"
        )


def run_experiment_command(args: argparse.Namespace, console: Console) -> int:
    """Plan, run, report and write the results."""
    with signals.catching():
        return _run(args, console)


def _run(args: argparse.Namespace, console: Console) -> int:
    from tandem.config import load_config
    from tandem.config.build import experiment_settings, load_cdm, scene_for
    from tandem.io.runlog import json_text
    from tandem.sim.campaign import plan, run_plan
    from tandem.sim.experiment import true_calibration

    _check_arguments(args)
    host, view_port = view_address(args, args.view)
    calibrated = [("--calibrated", "calibration.source='simulated'")] if args.calibrated else []
    refuse_unused_sets(args.set, EXPERIMENT_UNUSED)
    overrides = run_overrides(args, calibrated)
    if args.calibrated and args.config is not None:  # the source without --calibrated
        # (its calibration keys are checked below, against the source --calibrated sets)
        given = load_config(args.config, overrides[len(calibrated) :], check_unused=False)
        source = given.calibration.source
        if source == "files":
            raise InvalidInputError(
                f"--calibrated calibrates the simulated setup, but {args.config} sets "
                "calibration.source = 'files' (the calibration files would not be used); "
                "leave out --calibrated, or set calibration.source = 'simulated'"
            )
    cfg = load_config(args.config, overrides)
    warn_unread_tables(cfg, EXPERIMENT_UNUSED, "tandem experiment")
    if args.paper:
        warn_path_under_paper(cfg, "tandem experiment")
    if not cfg.devices.simulated:
        raise InvalidInputError(
            "tandem experiment runs on the simulator; for real devices use tandem run --config"
        )
    scene = scene_for(cfg)
    cdm = load_cdm(cfg)
    settings = experiment_settings(cfg)
    seed = args.seed if args.seed is not None else cfg.run.seed
    specs = plan(
        paper=args.paper,
        path=args.path if args.path is not None else cfg.run.path,
        trials=args.trials if args.trials is not None else 1,
        seed=seed,
        cdm=cdm,
        scene=scene,
    )
    # Everything that can be refused is checked before --out is created (nothing is written).
    reads = {"--path": args.path, **config_reads(args.config, cfg)}
    refuse_force_alone(args.force, json=args.json_file)
    json_file = output_file(
        args.json_file, "--json", force=args.force, reads=reads, outside={"--out": args.out}
    )
    if args.view:
        from tandem.viz.viewer import check_bindable

        check_bindable(host, view_port)
    out_dir = output_dir(args.out, "--out")
    calibration = true_calibration(scene, cdm)
    calib_record: dict[str, float | int] = {}
    if cfg.calibration.source == "files":  # a lab's calibration results, on the simulated setup
        from tandem.config.build import calibration_from_files

        calibration = calibration_from_files(cfg, cdm)
    elif cfg.calibration.source == "simulated":
        from tandem.config.build import calibration_data
        from tandem.sim.calibrated import calibrate_setup

        calib_seed = cfg.calibration.seed if cfg.calibration.seed is not None else seed
        setup = calibrate_setup(scene, seed=calib_seed, data=calibration_data(cfg))
        calibration = setup.calibration
        calib_record = setup.summary()
        t = Table(title="Calibration in the simulator (errors against the truth)")
        t.add_column("")
        t.add_column("value", justify="right")
        for key, value in calib_record.items():
            t.add_row(key, f"{value:.3f}" if isinstance(value, float) else str(value))
        console.print(t)
    live = None
    if args.view:
        from tandem.sim.experiment import held_fixtures, start_pose
        from tandem.viz.viewer import LiveView, SceneGeometry

        geometry = SceneGeometry.for_scene(scene, calibration.cdm, specs[0].waypoints_cup)
        held = held_fixtures(settings.fixtures, calibration)
        q0 = start_pose(scene, calibration, held, specs[0].waypoints_cup[0], specs[0].waypoints_cup)
        live = LiveView(geometry, q0, host=host, port=view_port)
        console.print(f"live view: {live.view.url}")
    from tandem.sim.pool import available_cores

    jobs = 1 if live is not None else min(args.jobs or available_cores(), len(specs))
    wall0 = time.perf_counter()
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.0f}/{task.total:.0f} waypoints"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
        auto_refresh=False,
    ) as progress:
        tasks = [
            progress.add_task(
                f"{escape(s.path)} trial {i + 1} (seed {s.seed})", total=len(s.waypoints_cup)
            )
            for i, s in enumerate(specs)
        ]

        observers: Callable[[int, Any], list[Observer]] | None = None
        if live is not None:
            view = live

            def observers(i: int, spec: Any) -> list[Observer]:
                return [view.observer(f"{spec.path} trial {i + 1}", spec.waypoints_cup)]

        campaign = run_plan(
            specs,
            scene=scene,
            settings=settings,
            cdm=cdm,
            calibration=calibration,
            observers_for=observers,
            log_root=out_dir,
            jobs=jobs,
            on_progress=_Bars(progress, tasks),
        )
    results = campaign.results
    wall = time.perf_counter() - wall0
    for t in table_one(results):
        console.print(t)
    # As tandem report's: the trials that completed (a stopped one's errors are of part of a path).
    pooled = [r for r in results if r.status == "completed"]
    test = upper_bound_test(
        np.concatenate([r.errors_m for r in pooled]) * 1e3 if pooled else np.zeros(0)
    )
    left_out = len(results) - len(pooled)
    console.print(
        test.describe()
        + (f" ({left_out} trial(s) that did not complete left out.)" if left_out else "")
    )
    # Every tick's period (the approach to the first waypoint too, and a trial stopped early).
    simulated = sum(
        r.timing.ticks * settings.step.dt if r.timing is not None else r.duration_s for r in results
    )
    processes = f"{jobs} processes" if jobs > 1 else "1 process"
    console.print(
        f"Simulated {simulated:.0f} s in {wall:.1f} s of wall time "
        f"({_times(simulated / max(wall, 1e-9))} real time, {len(results)} trial(s) on "
        f"{processes})."
    )
    line, parts = _timing_line(results)
    if line:
        console.print(line, highlight=False)
    record = {
        "controller": cfg.controller.mode,
        "trials": [r.summary() for r in results],
        "t_test": test.to_dict(),
        "wall_s": wall,
        "simulated_s": simulated,
        "jobs": jobs,
        "tick_us": parts,
        "calibrated": cfg.calibration.source != "truth",
        "calibration_source": cfg.calibration.source,
        "calibration": calib_record,
        "interrupted": campaign.interrupted,
        "machine": machine_info(),
    }
    written: list[Path] = []
    if out_dir is not None:
        res = out_dir / "results.json"

        res.write_text(json_text(record))
        written.append(res)
    if json_file is not None:  # before the report: the record is kept whatever the report does
        json_file.write_text(json_text(record))
        written.append(json_file)
    if out_dir is not None and not args.no_figures and campaign.directories:
        from tandem.report import write_report

        written += write_report(campaign.directories, out_dir / "report.html")
    for w in written:
        console.print(f"wrote {w}")
    if out_dir is not None and not args.no_figures and campaign.directories:
        console.print(f"[bold]Report:[/] {out_dir / 'report.html'}")
    received = signals.requested()
    if campaign.interrupted or received is not None:
        where = f"; partial run in {out_dir}" if out_dir is not None else ""
        finished = sum(r.status == "completed" for r in results)
        others = len(results) - finished  # the trial the signal cut short, or one that stopped
        console.print(
            f"interrupted ({received or 'signal'}) after {finished} finished trial(s)"
            + (f" and {others} not finished (in the table as far as it ran)" if others else "")
            + where
        )
        return EXIT_INTERRUPTED
    if live is not None:
        console.print("live view stays open; Ctrl-C to stop")
        while signals.requested() is None:
            time.sleep(0.2)
        live.view.stop()
    return _exit_status(results, console)


def _exit_status(results: Sequence[TrialResult], console: Console) -> int:
    problems = unclean_trials(results)
    for p in problems:
        console.print(f"[yellow]not a clean run:[/] {p}", markup=True, highlight=False)
    return 1 if problems else 0


def unclean_trials(results: Sequence[TrialResult], arm: str = "") -> list[str]:
    """What keeps each trial from a clean run (violations, waypoints not reached), one line each.

    ``arm``: the comparison arm's label, put before each line.
    """
    problems = []
    for r in results:
        s = r.summary()
        who = f"{arm}: " if arm else ""
        if r.constraint_violations:
            kinds = ", ".join(f"{k} {v}" for k, v in r.violation_kinds.items() if v)
            problems.append(
                f"{who}{r.path} seed {r.seed}: {r.constraint_violations} violations ({kinds})"
            )
        if r.waypoints_reached < r.waypoints_total:
            why = s["stop_reason"] or "incomplete"
            if s["status"] == "completed":  # to the end: some were passed too far off the path
                why = (
                    f"{r.waypoints_total - r.waypoints_reached} passed farther than the waypoint "
                    "tolerance from the path"
                )
            problems.append(
                f"{who}{r.path} seed {r.seed}: reached {r.waypoints_reached} of "
                f"{r.waypoints_total} waypoints ({s['status']}: {why})"
            )
    return problems


def _times(ratio: float) -> str:
    """A speed-up as ``45x``, ``2.5x`` or ``0.12x`` (a short run that paid the compile is slow)."""
    return f"{ratio:.0f}x" if ratio >= 10 else f"{ratio:.2g}x"
