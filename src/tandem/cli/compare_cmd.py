"""``tandem compare``: two settings (static vs adaptive by default) on the same paths and seeds."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from tandem.analysis.table import TABLE_I_ROWS, upper_bound_test
from tandem.cli.common import (
    EXPERIMENT_UNUSED,
    OptionItem,
    add_json_option,
    add_run_options,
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
    set_keys,
    warn_path_under_paper,
)
from tandem.config.loading import warn_unread_tables
from tandem.errors import InvalidInputError
from tandem.provenance import machine_info
from tandem.runtime import signals

DEFAULT_A = ["controller.jacobian='static'"]
DEFAULT_B = ["controller.jacobian='adaptive'"]
#: The metrics whose ratio the comparison prints.
RATIO_KEYS = (
    "mean_error_mm",
    "max_error_mm",
    "std_error_mm",
    "true_mean_error_mm",
    "true_max_error_mm",
    "traversal_s",  # Table I's row: from the first waypoint on
    "duration_s",  # the whole run's
)


def add_parser(sub: Any) -> None:
    """Register ``compare``."""
    cp = sub.add_parser(
        "compare",
        help="run two settings (static vs adaptive by default) on the same paths and seeds",
        description="Run the experiment twice, with settings A and B, on the same paths, seeds, "
        "truth model and noise; print both Table I layouts side by side with B/A, write one JSON "
        "with both arms' results and one report page with both error-over-time curves. A and B "
        "default to --a controller.jacobian=static --b controller.jacobian=adaptive; the run "
        "options (--controller, --tip-speed-mm-s, ...) apply to both. Exit status: 0 when both "
        "arms reached every waypoint with no violation, 1 otherwise, 2 bad input, 130 interrupted.",
    )
    cp.add_argument("--paper", action="store_true", help="the paper's 3 + 2 trials")
    cp.add_argument(
        "--path", help=path_help("the configuration's run.path: paper1 without --config")
    )
    cp.add_argument("--trials", type=int, help="trials of the path (default: 1)")
    cp.add_argument(
        "--seed",
        type=non_negative_int,
        default=None,
        help="first seed (default: the configuration's run.seed, 0 without one)",
    )
    cp.add_argument("--config", help="a run configuration (TOML) whose settings both arms use")
    cp.add_argument(
        "--a", action="append", default=None, metavar="KEY=VALUE", help="a setting of arm A"
    )
    cp.add_argument(
        "--b", action="append", default=None, metavar="KEY=VALUE", help="a setting of arm B"
    )
    cp.add_argument("--out", help="a new directory for both arms' run directories and the page")
    add_json_option(cp, "write both arms' results as JSON")
    add_run_options(cp)


def _label(items: list[str]) -> str:
    return ", ".join(i.replace("'", "").replace('"', "") for i in items)


def _refuse_conflicts(
    args: argparse.Namespace, common: list[OptionItem], arms: dict[str, list[str]]
) -> None:
    """A key set for both arms that an arm sets too would be silently overridden: refused.

    For both arms: the run options and ``--set``, ``--path``, ``--seed``, ``--paper`` (the paths)
    and, against the default arms only, the keys the ``--config`` file sets.
    """
    from tandem.config.loading import flatten_keys, read_toml

    shared = {key: item for _, item in common for key in set_keys([item])}
    if args.path is not None:
        shared["run.path"] = f"--path {args.path}"
    if args.paper:
        shared["run.path"] = "--paper"
    if args.seed is not None:
        shared["run.seed"] = f"--seed {args.seed}"
    defaults = [k for k in arms if getattr(args, k.lower()) is None]
    in_file: dict[str, str] = {}  # what an arm's own --a/--b may override, but not its default
    if args.config is not None and defaults:
        for key in flatten_keys(read_toml(args.config)):
            in_file[key] = f"--config {args.config}: {key}"
    for k, items in arms.items():
        against = {**in_file, **shared} if k in defaults else shared
        for item in items:
            for key in set_keys([item]):
                if key not in against:
                    continue
                if key in in_file and key not in shared:  # the file's, under the default arms
                    defaults_shown = "; ".join(f"{a} {_label(arms[a])}" for a in defaults)
                    raise InvalidInputError(
                        f"{in_file[key]} is a setting the default arms make ({defaults_shown}): "
                        f"the file's value would be replaced in "
                        f"{'both' if len(defaults) == 2 else 'arm ' + defaults[0]}; remove it "
                        "from the file, or name both arms with --a and --b (they replace the "
                        "file's settings)"
                    )
                flag = f"--{k.lower()}"
                given = flag if k not in defaults else f"{flag}'s default"
                raise InvalidInputError(
                    f"{key} is set for both arms ({_label([against[key]])}) and for arm {k} "
                    f"({given} {_label([item])}); set it in one place: per arm with --a/--b, or "
                    "for both with the run options"
                )


def _refuse_unpaired(plans: dict[str, Any]) -> None:
    """Both arms must run the same trials (paths, waypoints, seeds): B/A compares pairs."""
    (_, _, a), (_, _, b) = plans["A"], plans["B"]
    same = len(a) == len(b) and all(
        x.path == y.path and x.seed == y.seed and np.array_equal(x.waypoints_cup, y.waypoints_cup)
        for x, y in zip(a, b, strict=False)
    )
    if not same:
        shown = {k: ", ".join(f"{s.path} seed {s.seed}" for s in p[2]) for k, p in plans.items()}
        raise InvalidInputError(
            f"the arms run different trials (A: {shown['A']}; B: {shown['B']}); tandem compare "
            "runs both on the same paths and seeds: set run.path and run.seed for both"
        )


def run_compare_command(args: argparse.Namespace, console: Console) -> int:
    """Run both arms, print, write."""
    with signals.catching():
        return _run(args, console)


def _run(args: argparse.Namespace, console: Console) -> int:
    from tandem.config import load_config
    from tandem.config.build import experiment_settings, load_cdm, scene_for, settings_in_effect
    from tandem.io.runlog import json_text
    from tandem.sim.campaign import plan, run_plan
    from tandem.sim.experiment import true_calibration

    refuse_path_with_paper(args)
    arms = {"A": args.a or DEFAULT_A, "B": args.b or DEFAULT_B}
    if arms["A"] == arms["B"]:
        raise InvalidInputError(f"--a and --b are the same settings ({_label(arms['A'])})")
    refuse_unused_sets(args.set, EXPERIMENT_UNUSED)
    for name, items in arms.items():
        refuse_unused_sets(items, EXPERIMENT_UNUSED, f"--{name.lower()}")
    common = run_overrides(args)
    refuse_conflicting([*path_seed_items(args), *((f"--set {s}", s) for s in args.set)])
    _refuse_conflicts(args, common, arms)
    configs = {
        k: load_config(args.config, [*common, *((f"--{k.lower()} {s}", s) for s in v)])
        for k, v in arms.items()
    }
    if configs["A"] == configs["B"]:  # different words, the same settings (kp=0.8, kp=0.80)
        raise InvalidInputError(
            f"--a ({_label(arms['A'])}) and --b ({_label(arms['B'])}) give the same settings: "
            "the arms would run the same trials"
        )
    warn_unread_tables(configs["A"], EXPERIMENT_UNUSED, "tandem compare")  # (the file's, both)
    if args.paper:
        warn_path_under_paper(configs["A"], "tandem compare")
    for k, cfg in configs.items():
        if not cfg.devices.simulated:
            raise InvalidInputError(f"arm {k}: tandem compare runs on the simulator")
        if cfg.calibration.source != "truth":
            raise InvalidInputError(
                f"arm {k}: calibration.source = {cfg.calibration.source!r}: tandem compare runs "
                "both arms on the simulator's true calibration; for a calibrated run use tandem "
                "experiment --calibrated with each setting"
            )
    scenes = {k: scene_for(cfg) for k, cfg in configs.items()}  # (each warns once, here)
    if settings_in_effect(configs["A"], scenes["A"]) == settings_in_effect(
        configs["B"], scenes["B"]
    ):
        raise InvalidInputError(
            f"--a ({_label(arms['A'])}) and --b ({_label(arms['B'])}) differ only in settings "
            "that have no effect here (an adaptive filter's key with the static Jacobian, a "
            "tracking mode the Jacobian mode already chose, a calibration's with the true one): "
            "the arms would run the same trials"
        )
    labels = {k: f"{k}: {_label(v)}" for k, v in arms.items()}
    results: dict[str, Any] = {}
    dirs: dict[str, list[Path]] = {}
    # Both arms' plans first: a setting of arm B that cannot run is refused before arm A runs.
    plans = {}
    for k, cfg in configs.items():
        scene = scenes[k]
        cdm = load_cdm(cfg)
        specs = plan(
            paper=args.paper,
            path=args.path if args.path is not None else cfg.run.path,
            trials=args.trials if args.trials is not None else 1,
            seed=args.seed if args.seed is not None else cfg.run.seed,
            cdm=cdm,
            scene=scene,
        )
        plans[k] = (scene, cdm, specs)
    _refuse_unpaired(plans)
    reads = {"--path": args.path}
    for k, cfg in configs.items():
        reads.update({f"{name} (arm {k})": f for name, f in config_reads(args.config, cfg).items()})
    refuse_force_alone(args.force, json=args.json_file)
    json_file = output_file(
        args.json_file, "--json", force=args.force, reads=reads, outside={"--out": args.out}
    )
    out_dir = output_dir(args.out, "--out")  # created once nothing more can be refused
    kept = [k for k in arms if getattr(args, k.lower()) is None]
    if len(kept) == 1:  # the other arm named: this one runs its default, maybe another change
        (k,) = kept
        given = "A" if k == "B" else "B"
        console.print(
            f"arm {k} keeps its default ({_label(arms[k])}), beside --{given.lower()} "
            f"({_label(arms[given])}): B/A compares every setting the two differ in",
            highlight=False,
        )
    wall0 = time.perf_counter()
    interrupted = False
    for k, cfg in configs.items():
        scene, cdm, specs = plans[k]
        console.print(f"[bold]{labels[k]}[/]: {len(specs)} trial(s)")
        campaign = run_plan(
            specs,
            scene=scene,
            settings=experiment_settings(cfg),
            cdm=cdm,
            calibration=true_calibration(scene, cdm),
            log_root=out_dir / k if out_dir is not None else None,
        )
        results[k] = campaign.results
        dirs[k] = campaign.directories
        if campaign.interrupted:  # the trials so far are kept, marked so (as the experiment's)
            interrupted = True
            break
    summaries: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for k, rs in results.items():
        for r in rs:
            summaries.setdefault(r.path, {}).setdefault(labels[k], []).append(r.summary())
    ratios = {  # the paths both arms ran (an interrupted compare may lack some)
        path: _ratios(by_arm[labels["A"]], by_arm[labels["B"]])
        for path, by_arm in summaries.items()
        if labels["A"] in by_arm and labels["B"] in by_arm
    }
    for path, by_arm in summaries.items():
        if path in ratios:
            console.print(_side_by_side(path, by_arm, ratios[path]))
            pairs, trials = int(ratios[path]["pairs"]), len(by_arm[labels["A"]])
            if pairs < trials:
                console.print(
                    f"B/A of path {escape(path)}: over the {pairs} of {trials} seeds both arms "
                    "completed (a trial that stopped or was interrupted is left out of them)"
                )
    record = {
        "wall_s": time.perf_counter() - wall0,
        "arms": {
            k: {
                "label": labels[k],
                "settings": arms[k],
                "trials": [r.summary() for r in results.get(k, [])],
                "t_test": upper_bound_test(
                    np.concatenate([r.errors_m for r in results[k]]) * 1e3
                    if results.get(k)
                    else np.zeros(0)
                ).to_dict(),
            }
            for k in arms
        },
        "ratio_b_over_a": ratios,
        "interrupted": interrupted,
        "machine": machine_info(),
    }
    written: list[Path] = []
    if out_dir is not None:
        from tandem.report.compare import write_comparison

        (out_dir / "compare.json").write_text(json_text(record))
        written.append(out_dir / "compare.json")
    if out_dir is not None and not interrupted:  # the page compares the arms: both are needed
        written += write_comparison(
            runs={labels[k]: v for k, v in dirs.items()},
            summaries=summaries,
            ratios=ratios,
            out=out_dir / "compare.html",
        )
    if json_file is not None:
        json_file.write_text(json_text(record))
        written.append(json_file)
    for w in written:
        console.print(f"wrote {w}")
    if interrupted:
        console.print("interrupted")
        return 130
    from tandem.cli.experiment_cmd import unclean_trials

    problems = [p for k, rs in results.items() for p in unclean_trials(rs, labels[k])]
    for p in problems:
        console.print(f"[yellow]not a clean run:[/] {p}", markup=True, highlight=False)
    return 1 if problems else 0


def _ratios(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> dict[str, float]:
    """B/A of each key's mean over the seeds both arms completed (paired; the others left out).

    A trial that stopped or was interrupted has a shorter traversal and fewer (or no) samples:
    averaged in, it made the ratios of the trials that did complete say something else. No
    such pair: every ratio is NaN.
    """
    done_a = {s["seed"]: s for s in a if s["status"] == "completed"}
    done_b = {s["seed"]: s for s in b if s["status"] == "completed"}
    seeds = [seed for seed in done_a if seed in done_b]
    out: dict[str, float] = {"pairs": float(len(seeds))}
    for key in RATIO_KEYS:
        if not seeds:
            out[key] = float("nan")
            continue
        ma = float(np.mean([done_a[seed][key] for seed in seeds]))
        mb = float(np.mean([done_b[seed][key] for seed in seeds]))
        out[key] = mb / ma if ma > 0 else float("nan")
    return out


def _side_by_side(
    path: str, by_arm: dict[str, list[dict[str, Any]]], ratios: dict[str, float]
) -> Table:
    t = Table(title=f"Path {escape(path)}")
    t.add_column("")
    for label, trials in by_arm.items():
        for i in range(len(trials)):
            t.add_column(f"{label.split(':')[0]} trial {i + 1}", justify="right")
    t.add_column("B/A", justify="right")
    for name, key, fmt in TABLE_I_ROWS:
        cells = [fmt.format(s[key]) for trials in by_arm.values() for s in trials]
        r = ratios.get(key)
        t.add_row(name, *cells, "" if r is None else f"{r:.2f}")
    return t
