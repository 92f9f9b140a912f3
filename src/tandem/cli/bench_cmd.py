"""``tandem bench``."""

from __future__ import annotations

import argparse
import math
from typing import Any

from rich.console import Console
from rich.table import Table

from tandem.cli.common import non_negative_int
from tandem.errors import InvalidInputError

#: The fewest ticks ``tandem bench`` times: its p99 is a percentile only from 100 on.
MIN_TICKS = 100
#: The most: the numpy reference tick times each of them too (about 0.3 ms each).
MAX_TICKS = 1_000_000


def add_parser(sub: Any) -> None:
    """Register ``bench``."""
    be = sub.add_parser(
        "bench",
        help="time the whole control tick against a cvxpy baseline and a mink peer",
        description="Time kinematics + all fixture rows + QP solve + safety check over random "
        "feasible states, compiled and reference, the same QPs through parametrised cvxpy, a "
        "mink tick on a UR5 position task (cvxpy and mink when installed: pip install "
        "'tandem[bench]'), the supervisor's check of "
        "each step and the compiled kernels' start-up (compile and cached load, each in a "
        "fresh process). Exit status: 0 no step broke a fixture, 1 a step did, 2 bad input, "
        "130 interrupted.",
    )
    be.add_argument(
        "--ticks",
        type=int,
        default=10_000,
        help=f"ticks to time, {MIN_TICKS}..{MAX_TICKS} (default: 10000)",
    )
    be.add_argument(
        "--baseline-ticks",
        type=int,
        default=None,
        help="cvxpy solves, at most --ticks (default: 2000, or --ticks if fewer)",
    )
    be.add_argument(
        "--seed", type=non_negative_int, default=0, help="seed of the random states (default: 0)"
    )
    be.add_argument(
        "--peer-ticks",
        type=non_negative_int,
        default=None,
        help="mink peer ticks, at most --ticks; 0 skips the peer (default: 2000, or --ticks "
        "if fewer)",
    )
    be.add_argument(
        "--compile-timing",
        choices=("auto", "cold", "cached"),
        default="auto",
        help="cold: also time the compile with an empty numba cache (seconds); cached: only "
        "the cached load; auto: cold for runs of 1000 ticks or more (default: auto)",
    )
    be.add_argument(
        "--jacobian",
        choices=("static", "adaptive"),
        default="static",
        help="adaptive: also time the adaptive feedback (tip filter, play, CDM column) that "
        "runs before the QP each tick, on recorded inputs (tandem.bench.estimator), and report "
        "what it adds to the median tick (default: static)",
    )
    be.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object on stdout instead of the table (a flag: it takes no file)",
    )


def run_bench_command(args: argparse.Namespace, console: Console) -> int:
    """Run the tick benchmark and print the figures."""
    from tandem.bench.tick import cvxpy_missing, run

    if not MIN_TICKS <= args.ticks <= MAX_TICKS:
        raise InvalidInputError(
            f"--ticks must be in {MIN_TICKS}..{MAX_TICKS} (the p99 of fewer ticks is their "
            f"largest; more would take hours, each is also timed on the numpy reference); "
            f"got {args.ticks}"
        )
    for flag in ("baseline_ticks", "peer_ticks"):
        given = getattr(args, flag)
        name = "--" + flag.replace("_", "-")
        if given is None:
            setattr(args, flag, min(2_000, args.ticks))
        elif given < 0 or given > args.ticks:
            raise InvalidInputError(
                f"{name} must be in 0..--ticks ({args.ticks}): it times the same random states; "
                f"got {given}"
            )
    if not args.json:
        solves = 0 if args.baseline_ticks and cvxpy_missing() else args.baseline_ticks
        console.print(
            f"timing {args.ticks} ticks (compiled and reference), {solves} cvxpy solves and "
            f"{args.peer_ticks} mink ticks ..."
        )
    cold = {"auto": None, "cold": True, "cached": False}[args.compile_timing]
    result = run(
        ticks=args.ticks,
        baseline_ticks=args.baseline_ticks,
        seed=args.seed,
        peer_ticks=args.peer_ticks,
        compile_timing=cold,
    )
    s = result.summary()
    if args.jacobian == "adaptive":
        from tandem.bench import estimator

        est = estimator.run(ticks=min(args.ticks, 5000), repeats=5, seed=args.seed)
        s["estimator"] = est
        s["estimator_added_median_us"] = est["tick_median_us"]
        s["tick_with_estimator_median_us"] = s["tick_median_us"] + est["tick_median_us"]
    if args.json:
        from tandem.io.runlog import json_text

        print(json_text(s, indent=None), end="")
        return 0 if s["violations"] == 0 else 1
    console.print(_table(s))
    m = s["machine"]
    console.print(
        f"machine: {m['cores']} cores, {m['cpu']}, Python {m['python']}, numpy {m['numpy']}, "
        f"numba {m['numba']}, daqp {m['daqp']}, commit {m['commit']}; load average "
        f"{m['load_average_1min']:.2f} at the start, {m['load_average_1min_end']:.2f} at the end"
    )
    return 0 if s["violations"] == 0 else 1


def _table(s: dict[str, Any]) -> Table:
    table = Table(
        title=f"Whole control tick ({s['tick']}: kinematics + 46 fixture rows + QP + check)"
    )
    table.add_column("figure")
    table.add_column("value", justify="right")
    for key in (
        "tick_median_us",
        "tick_p95_us",
        "tick_p99_us",
        "tick_median_window_min_us",
        "tick_median_window_max_us",
        "solve_median_us",
        "reference_tick_median_us",
        "reference_tick_p95_us",
        "reference_tick_p99_us",
        "speedup_tick_vs_reference",
        "baseline_solve_median_us",
        "speedup_tick_vs_baseline_solve",
        "control_step_median_us",
        "supervisor_check_median_us",
        "supervisor_check_p99_us",
    ):
        skipped = s["baseline_note"] or "skipped (--baseline-ticks 0)"
        missing = skipped if "baseline" in key else "not measured"
        table.add_row(key, _value(s[key], ".1f", missing))
    for name, value in s["solver_medians_us"].items():
        table.add_row(f"solve median, {name} (us)", f"{value:.1f}")
    peer = s["peer"]
    if peer.get("available"):
        table.add_row("peer: " + peer["name"], "")
        table.add_row("peer tick_median_us", f"{peer['tick_median_us']:.1f}")
        table.add_row("peer tick_p99_us", f"{peer['tick_p99_us']:.1f}")
        table.add_row("ratio peer / tick (median)", f"{peer['ratio_peer_over_tick']:.2f}")
    else:
        table.add_row("peer", str(peer.get("reason", "unavailable")))
    comp = s["compile"]
    for key in ("first_call_in_run_s", "cold_compile_s", "cached_load_s", "import_s"):
        if key in comp:
            stem = key.removesuffix("_s")
            why = comp.get(f"{stem}_note", comp.get(f"{stem}_error", "not measured"))
            table.add_row(f"compile: {key}", _value(comp[key], ".2f", why))
    if "cache" in comp:
        table.add_row("compile: numba cache", str(comp["cache"]))
    if "estimator" in s:
        table.add_row(
            "adaptive feedback: added median (us)", f"{s['estimator_added_median_us']:.1f}"
        )
        table.add_row(
            "tick + adaptive feedback, median (us)", f"{s['tick_with_estimator_median_us']:.1f}"
        )
    table.add_row("ticks", str(s["ticks"]))
    table.add_row("violations", str(s["violations"]))
    table.add_row("reference violations", str(s["reference_violations"]))
    table.add_row("max step difference vs reference", f"{s['max_step_diff_vs_reference']:.2e}")
    table.add_row(
        "baseline tip motion difference (max, relative)",
        _value(
            s["baseline_max_tip_motion_diff_rel"],
            ".2e",
            s["baseline_note"] or "skipped (--baseline-ticks 0)",
        ),
    )
    return table


def _value(value: float, spec: str, missing: str) -> str:
    """``value`` formatted, or why it is missing (nan: the figure was not measured)."""
    return missing if math.isnan(value) else format(value, spec)
