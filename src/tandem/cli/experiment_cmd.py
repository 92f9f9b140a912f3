"""``tandem experiment``: the paper's experiment in the simulator, reported as Table I."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from tandem.sim.campaign import TABLE_I_ROWS
from tandem.sim.experiment import TickRecord, TrialResult


def table_one(results: list[TrialResult]) -> list[Table]:
    """One table per path, laid out like the paper's Table I (plus the simulator's truth)."""
    tables = []
    for path in dict.fromkeys(r.path for r in results):
        rs = [r for r in results if r.path == path]
        t = Table(title=f"Path {path}")
        t.add_column("")
        for i in range(len(rs)):
            t.add_column(f"Trial {i + 1}", justify="right")
        summaries = [r.summary() for r in rs]
        for label, key, fmt in TABLE_I_ROWS:
            t.add_row(label, *[fmt.format(s[key]) for s in summaries])
        tables.append(t)
    return tables


def run_experiment_command(args: argparse.Namespace, console: Console) -> int:
    """Plan, run, report and write the results."""
    from tandem.kinematics import default_cdm
    from tandem.sim.campaign import plan, run_plan, upper_bound_test
    from tandem.sim.experiment import ExperimentSettings
    from tandem.sim.scene import default_scene

    scene = default_scene()
    cdm = default_cdm()
    specs = plan(
        paper=args.paper, path=args.path, trials=args.trials, seed=args.seed, cdm=cdm, scene=scene
    )
    out_dir = Path(args.out) if args.out else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    settings = ExperimentSettings()
    calibration = None
    calib_record: dict[str, float | int] = {}
    if args.calibrated:
        from tandem.sim.calibrated import calibrate_setup

        setup = calibrate_setup(scene, seed=args.seed)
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
        from tandem.sim.experiment import start_configuration, true_calibration
        from tandem.viz.viewer import LiveView, SceneGeometry

        calib = calibration or true_calibration(scene, cdm)
        geometry = SceneGeometry(
            scene.kinematics(calib.cdm),
            np.asarray(np.linalg.inv(scene.T_base_cup), dtype=np.float64),
            {**asdict(scene.anatomy)},
            specs[0].waypoints_cup,
        )
        q0 = start_configuration(scene, calib.cdm, specs[0].waypoints_cup[0])
        live = LiveView(geometry, q0, host=args.host, port=args.port)
        console.print(f"live view: http://{args.host}:{args.port}")
    wall0 = time.perf_counter()
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.0f}/{task.total:.0f} waypoints"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as progress:
        tasks = [
            progress.add_task(f"{s.path} trial {i + 1} (seed {s.seed})", total=len(s.waypoints_cup))
            for i, s in enumerate(specs)
        ]

        shown = [-1] * len(specs)

        def on_tick(i: int, rec: TickRecord) -> None:
            if rec.goal_index != shown[i]:  # the bar moves with the waypoints, not every tick
                if live is not None and shown[i] == -1:
                    live.start_trial(specs[i].waypoints_cup)
                shown[i] = rec.goal_index
                progress.update(tasks[i], completed=rec.goal_index)
            if live is not None:
                live.on_tick(f"{specs[i].path} trial {i + 1}", rec)

        results = run_plan(
            specs,
            scene=scene,
            settings=settings,
            cdm=cdm,
            calibration=calibration,
            on_tick=on_tick,
            log_root=out_dir,
        )
    wall = time.perf_counter() - wall0
    for t in table_one(results):
        console.print(t)
    test = upper_bound_test(np.concatenate([r.errors_m for r in results]) * 1e3)
    console.print(test.describe())
    simulated = sum(r.duration_s for r in results)
    console.print(
        f"Simulated {simulated:.0f} s in {wall:.1f} s of wall time "
        f"({simulated / max(wall, 1e-9):.0f}x real time)."
    )
    record = {
        "trials": [r.summary() for r in results],
        "t_test": {
            "bound_mm": test.bound_mm,
            "samples": test.samples,
            "mean_mm": test.mean_mm,
            "t": test.t,
            "p": test.p,
        },
        "wall_s": wall,
        "simulated_s": simulated,
        "calibrated": bool(args.calibrated),
        "calibration": calib_record,
    }
    written: list[Path] = []
    if out_dir is not None:
        res = out_dir / "results.json"
        res.write_text(json.dumps(record, indent=2) + "\n")
        written.append(res)
        if not args.no_figures:
            from tandem.io.runlog import run_directories
            from tandem.report import write_report

            written += write_report(list(run_directories([out_dir])), out_dir / "report.html")
    if args.json_file:
        Path(args.json_file).write_text(json.dumps(record, indent=2) + "\n")
        written.append(Path(args.json_file))
    for w in written:
        console.print(f"wrote {w}")
    if out_dir is not None and not args.no_figures:
        console.print(f"[bold]Report:[/] {out_dir / 'report.html'}")
    if live is not None:
        console.print("live view stays open; Ctrl-C to stop")
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            live.view.stop()
    bad = sum(r.constraint_violations for r in results)
    incomplete = sum(r.waypoints_reached < r.waypoints_total for r in results)
    return 0 if bad == 0 and incomplete == 0 else 1
