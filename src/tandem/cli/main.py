"""``tandem``: the command line. Each subcommand imports its heavy modules only when it runs.

Exit status: 0 success; 1 the run did not meet its goal (the output says why: violations, an
incomplete path, a stopped run); 2 bad input or configuration (nothing moved); 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from rich.console import Console
from rich.markup import escape

from tandem import __version__
from tandem.cli.common import forget_output_dirs, remove_unused_output_dirs, warnings_shown
from tandem.cli.launch import interrupted
from tandem.cli.parser import Parser
from tandem.errors import OutputError, TandemError

EXIT_BAD_INPUT = 2
#: A run that started and failed (an output it could not write).
EXIT_FAILED = 1


def _parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="tandem",
        description=(
            "Concurrent constrained control of a UR5 arm and a cable-driven continuum manipulator "
            "under virtual fixtures (Wilkening et al., RA-L 2017), with a simulator of the "
            "surgical setup. Exit status: 0 success, 1 goal not met (the output says why), "
            "2 bad input (nothing moved), 130 interrupted."
        ),
    )
    p.add_argument("--version", action="version", version=f"tandem {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    from tandem.cli import (
        bench_cmd,
        calibrate_cmd,
        compare_cmd,
        experiment_cmd,
        run_cmd,
        sweep_cmd,
        teleop_cmd,
        view_cmd,
    )

    experiment_cmd.add_parser(sub)
    sweep_cmd.add_parser(sub)
    compare_cmd.add_parser(sub)
    run_cmd.add_parser(sub)
    teleop_cmd.add_parser(sub)
    calibrate_cmd.add_parser(sub)
    view_cmd.add_parsers(sub)
    bench_cmd.add_parser(sub)
    return p


def _dispatch(args: argparse.Namespace, console: Console) -> int:
    if args.command == "experiment":
        from tandem.cli.experiment_cmd import run_experiment_command

        return run_experiment_command(args, console)
    if args.command == "compare":
        from tandem.cli.compare_cmd import run_compare_command

        return run_compare_command(args, console)
    if args.command == "sweep":
        from tandem.cli.sweep_cmd import run_sweep_command

        return run_sweep_command(args, console)
    if args.command == "teleop":
        from tandem.cli.teleop_cmd import run_teleop_command

        return run_teleop_command(args, console)
    if args.command == "run":
        from tandem.cli.run_cmd import run_run_command

        return run_run_command(args, console)
    if args.command == "calibrate":
        from tandem.cli.calibrate_cmd import run_calibrate_command

        return run_calibrate_command(args, console)
    if args.command == "view":
        from tandem.cli.view_cmd import run_view_command

        return run_view_command(args, console)
    if args.command == "report":
        from tandem.cli.view_cmd import run_report_command

        return run_report_command(args, console)
    if args.command == "bench":
        from tandem.cli.bench_cmd import run_bench_command

        return run_bench_command(args, console)
    raise AssertionError(args.command)  # pragma: no cover - argparse limits the commands


def main(argv: Sequence[str] | None = None, console: Console | None = None) -> int:
    """Entry point; returns the exit status."""
    try:
        parser = _parser()  # imports every command's module: a Ctrl-C may come meanwhile
    except KeyboardInterrupt:
        return interrupted()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_usage(sys.stderr)
        print("tandem: error: a command is required (see tandem --help)", file=sys.stderr)
        return EXIT_BAD_INPUT
    console = console or Console()
    err = Console(stderr=True)
    forget_output_dirs()
    try:
        with warnings_shown(err):
            return _dispatch(args, console)
    except OutputError as exc:  # a run that started: what it wrote is kept
        err.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False)
        return EXIT_FAILED
    except TandemError as exc:
        remove_unused_output_dirs()  # an --out made for a run that was refused: not left behind
        err.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return interrupted()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
