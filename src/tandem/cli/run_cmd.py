"""``tandem run --config FILE.toml``: a path on the devices the file names (simulated or real)."""

from __future__ import annotations

import argparse
from typing import Any

from rich.console import Console
from rich.table import Table

from tandem.cli.common import (
    RUN_UNUSED,
    OptionItem,
    add_igtl_options,
    add_json_option,
    add_run_options,
    config_reads,
    exit_status,
    igtl_overrides,
    output_dir,
    output_file,
    path_help,
    path_seed_items,
    refuse_force_alone,
    refuse_host_without_port,
    refuse_unused_sets,
    run_overrides,
)
from tandem.cli.launch import interrupted
from tandem.errors import InvalidInputError


def add_parser(sub: Any) -> None:
    """Register ``run``."""
    rn = sub.add_parser(
        "run",
        help="run a path on the devices of a configuration file (simulated or real)",
        description="Run a path on the devices the configuration names: kind = 'sim' for the "
        "simulator, or a UR over RTDE, an NDI tracker and an EPOS cable motor, through the same "
        "runner and safety supervisor. See examples/sim.toml and examples/lab.toml. Exit status: "
        "0 completed, 1 stopped (the JSON and the output say why) or, in the simulator, a "
        "violation of the true geometry, 2 bad configuration (nothing moved), 130 interrupted.",
    )
    rn.add_argument("--config", required=True, help="the run configuration (TOML)")
    rn.add_argument("--path", help=path_help("the config's run.path"))
    rn.add_argument(
        "--check",
        action="store_true",
        help="connect to every device, read one sample, check the calibration and the fixtures "
        "against the current pose, print a table; moves nothing. Exit status 0: every row ok; "
        "2: a row failed or is flagged (the table says which), or a bad configuration",
    )
    rn.add_argument("--out", help="a new directory for the run directory (meta, waypoints, ticks)")
    add_json_option(
        rn,
        "write a summary (status, stop_reason, waypoints, violations, errors) to this file; "
        "written however a started run ends; a refusal before anything moves (exit 2) writes "
        "nothing",
    )
    add_igtl_options(rn, "Flange, CDMBase, Tip and Path")
    add_run_options(rn)


def _overrides(args: argparse.Namespace) -> list[OptionItem]:
    return run_overrides(args, [*path_seed_items(args), *igtl_overrides(args)])


def run_run_command(args: argparse.Namespace, console: Console) -> int:
    """Check or run; the JSON summary is written however a started run ends."""
    from tandem.config import load_config
    from tandem.runtime import signals
    from tandem.session import Session

    if args.check:
        given = {
            "--out": args.out,
            "--json": args.json_file,
            "--force": args.force or None,
            "--igtl": args.igtl,
            "--igtl-host": args.igtl_host,
        }
        unused = [flag for flag, value in given.items() if value is not None]
        if unused:
            raise InvalidInputError(
                f"--check connects, reads and prints a table: it writes no run and streams "
                f"nothing, so {', '.join(unused)} would have no effect; leave "
                f"{'it' if len(unused) == 1 else 'them'} out"
            )
    refuse_unused_sets(args.set, RUN_UNUSED)
    cfg = load_config(args.config, _overrides(args))
    refuse_host_without_port(args, cfg)
    refuse_force_alone(args.force, json=args.json_file)
    json_file = output_file(
        args.json_file,
        "--json",
        force=args.force,
        reads=config_reads(args.config, cfg),
        outside={"--out": args.out},
    )
    out_dir = None if args.check else output_dir(args.out, "--out")
    with signals.catching():
        session = Session.open(cfg)
        try:
            if args.check:
                rows, ok = session.check()
                _print_check(console, rows)
                if signals.requested() is not None:  # (the check itself moves nothing)
                    return interrupted()
                return 0 if ok else 2
            summary = session.run(out_dir=out_dir, json_file=json_file, console=console)
        finally:
            session.close()
    _print_summary(console, summary)
    return exit_status(summary)


def _print_check(console: Console, rows: list[tuple[str, str, str]]) -> None:
    t = Table(title="tandem run --check (nothing moved)")
    t.add_column("check")
    t.add_column("result")
    t.add_column("detail")
    for name, result, detail in rows:
        style = "green" if result == "ok" else "red"
        t.add_row(name, f"[{style}]{result}[/]", detail)
    console.print(t)


def _print_summary(console: Console, summary: dict[str, Any]) -> None:
    t = Table(title=f"tandem run: {summary['status']}")
    t.add_column("")
    t.add_column("value", justify="right")
    for key in (
        "stop_reason",
        "waypoints_reached",
        "waypoints_total",
        "duration_s",
        "mean_error_mm",
        "max_error_mm",
        "constraint_violations",
        "regularised_ticks",
    ):
        value = summary.get(key)
        text = f"{value:.3f}" if isinstance(value, float) else str(value)
        t.add_row(key, text)
    console.print(t)
    for key in ("json_file", "run_directory"):
        if summary.get(key):
            console.print(f"wrote {summary[key]}")
