"""``tandem``: the command line. Each subcommand imports its heavy modules only when it runs."""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Sequence

from rich.console import Console

from tandem import __version__
from tandem.errors import TandemError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tandem",
        description=(
            "Concurrent constrained control of a UR5 arm and a cable-driven continuum manipulator "
            "under virtual fixtures (Wilkening et al., RA-L 2017), with a simulator of the "
            "surgical setup."
        ),
    )
    p.add_argument("--version", action="version", version=f"tandem {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    ex = sub.add_parser(
        "experiment",
        help="run the paper's path-following experiment in the simulator",
        description="Follow goal paths behind the acetabular cup in the simulated setup and "
        "report the errors as the paper's Table I.",
    )
    ex.add_argument(
        "--paper",
        action="store_true",
        help="the paper's whole experiment: paper1 three trials, paper2 two trials",
    )
    ex.add_argument(
        "--path",
        default="paper1",
        help="paper1, paper2, or a CSV file x_mm,y_mm,z_mm in the cup frame (default: paper1)",
    )
    ex.add_argument("--trials", type=int, default=1, help="trials of the path (default: 1)")
    ex.add_argument("--seed", type=int, default=0, help="seed of the first trial (default: 0)")
    ex.add_argument(
        "--out", help="directory for one run directory per trial, results.json and the report"
    )
    ex.add_argument("--json", dest="json_file", help="write the results as JSON to this file")
    ex.add_argument(
        "--no-figures", action="store_true", help="do not write the report and its PNG figures"
    )
    ex.add_argument("--view", action="store_true", help="show the simulation live in the browser")
    ex.add_argument("--port", type=int, default=8080, help="port of the live view (default 8080)")
    ex.add_argument(
        "--host", default="127.0.0.1", help="address of the live view (default 127.0.0.1)"
    )
    ex.add_argument(
        "--calibrated",
        action="store_true",
        help="calibrate the simulated setup first (hand-eye, pivot, CDM fit) and run the "
        "controller on the calibrated parameters instead of the simulator's truth",
    )

    from tandem.cli.calibrate_cmd import add_parser as add_calibrate

    add_calibrate(sub)

    vw = sub.add_parser("view", help="replay a recorded run in the browser (3D)")
    vw.add_argument("run", help="a run directory")
    vw.add_argument("--port", type=int, default=8080)
    vw.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1, this machine only)",
    )

    rp = sub.add_parser("report", help="write an HTML report of recorded runs")
    rp.add_argument("runs", nargs="+", help="run directories, or folders that hold them")
    rp.add_argument("--out", help="HTML file (default: report.html beside the first run)")

    be = sub.add_parser(
        "bench",
        help="time the whole control tick against a cvxpy baseline",
        description="Time kinematics + all fixture rows + QP solve + safety check over random "
        "feasible states, and the same QPs through parametrised cvxpy.",
    )
    be.add_argument("--ticks", type=int, default=10_000, help="ticks to time (default: 10000)")
    be.add_argument(
        "--baseline-ticks", type=int, default=2_000, help="cvxpy solves (default: 2000)"
    )
    be.add_argument("--seed", type=int, default=0)
    be.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    return p


def main(argv: Sequence[str] | None = None, console: Console | None = None) -> int:
    """Entry point; returns the exit status."""
    args = _parser().parse_args(argv)
    console = console or Console()
    err = Console(stderr=True)
    try:
        if args.command == "experiment":
            from tandem.cli.experiment_cmd import run_experiment_command

            return run_experiment_command(args, console)
        if args.command == "calibrate":
            from tandem.cli.calibrate_cmd import run_calibrate_command

            return run_calibrate_command(args, console)
        if args.command == "view":
            from tandem.viz.viewer import replay

            console.print(f"tandem view: http://{args.host}:{args.port}  (Ctrl-C to stop)")
            with contextlib.suppress(KeyboardInterrupt):
                replay(args.run, host=args.host, port=args.port)
            return 0
        if args.command == "report":
            from pathlib import Path

            from tandem.io.runlog import run_directories
            from tandem.report import write_report

            dirs = list(run_directories(args.runs))
            out = Path(args.out) if args.out else dirs[0].parent / "report.html"
            for f in write_report(dirs, out):
                console.print(f"wrote {f}")
            return 0
        if args.command == "bench":
            from tandem.cli.bench_cmd import run_bench_command

            return run_bench_command(args, console)
    except TandemError as exc:
        err.print(f"[bold red]error:[/] {exc}")
        return 2
    _parser().print_help()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
