"""``tandem bench``."""

from __future__ import annotations

import argparse
import json
from typing import Any

from rich.console import Console
from rich.table import Table

from tandem.cli.common import non_negative_int
from tandem.errors import InvalidInputError


def add_parser(sub: Any) -> None:
    """Register ``bench``."""
    be = sub.add_parser(
        "bench",
        help="time the whole control tick against a cvxpy baseline and a mink peer",
        description="Time kinematics + all fixture rows + QP solve + safety check over random "
        "feasible states, the same QPs through parametrised cvxpy, and a mink tick on a UR5 "
        "position task (when mink is installed).",
    )
    be.add_argument("--ticks", type=int, default=10_000, help="ticks to time (default: 10000)")
    be.add_argument(
        "--baseline-ticks", type=int, default=2_000, help="cvxpy solves (default: 2000)"
    )
    be.add_argument(
        "--seed", type=non_negative_int, default=0, help="seed of the random states (default: 0)"
    )
    be.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object on stdout instead of the table (a flag: it takes no file)",
    )


def run_bench_command(args: argparse.Namespace, console: Console) -> int:
    """Run the tick benchmark and print the figures."""
    from tandem.bench.tick import run

    if args.ticks < 1 or args.baseline_ticks < 0:
        raise InvalidInputError(
            f"--ticks must be >= 1 and --baseline-ticks >= 0; got {args.ticks}, {args.baseline_ticks}"
        )
    if not args.json:
        console.print(f"timing {args.ticks} ticks and {args.baseline_ticks} cvxpy solves ...")
    result = run(ticks=args.ticks, baseline_ticks=args.baseline_ticks, seed=args.seed)
    s = result.summary()
    if args.json:
        print(json.dumps(s))
        return 0 if s["violations"] == 0 else 1
    table = Table(title="Whole control tick (kinematics + 46 fixture rows + QP + safety check)")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for key in (
        "tick_median_us",
        "tick_p95_us",
        "tick_p99_us",
        "tick_median_window_min_us",
        "tick_median_window_max_us",
        "solve_median_us",
        "baseline_solve_median_us",
        "speedup_tick_vs_baseline_solve",
    ):
        table.add_row(key, f"{s[key]:.1f}")
    for name, value in s["solver_medians_us"].items():
        table.add_row(f"solve median, {name} (us)", f"{value:.1f}")
    table.add_row("ticks", str(s["ticks"]))
    table.add_row("violations", str(s["violations"]))
    table.add_row(
        "baseline tip motion difference (max, relative)",
        f"{s['baseline_max_tip_motion_diff_rel']:.2e}",
    )
    console.print(table)
    m = s["machine"]
    console.print(
        f"machine: {m['cores']} cores, {m['cpu']}, Python {m['python']}, numpy {m['numpy']}, "
        f"commit {m['commit']}"
    )
    return 0 if s["violations"] == 0 else 1
