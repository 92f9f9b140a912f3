"""``tandem view`` (replay a run in the browser) and ``tandem report`` (an HTML report)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rich.console import Console

from tandem.cli.common import output_file, port


def add_parsers(sub: Any) -> None:
    """Register ``view`` and ``report``."""
    vw = sub.add_parser(
        "view",
        help="replay recorded runs in the browser (3D)",
        description="Serve a recorded run directory in the browser: the robot, the CDM, the cup, "
        "the fixtures (highlighted while active), the goal path, the tracked trace and the "
        "guidance force, with play/pause and a time slider. Given a campaign folder (the --out "
        "of `tandem experiment`), a dropdown lists its runs and replays the one chosen. "
        "Positions are shown in the cup frame (origin at the centre of the screw hole, z along "
        "the entry axis into the cup). Ctrl-C stops it. Exit status: 0 stopped; 2 bad input (a "
        "damaged run directory, a port in use or an address that cannot be listened on).",
    )
    vw.add_argument(
        "run", help="a run directory, or a campaign folder of them (a run selector is shown)"
    )
    vw.add_argument(
        "--port", type=port, default=8080, help="port to listen on (0-65535; default 8080)"
    )
    vw.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1, this machine only)",
    )
    rp = sub.add_parser(
        "report",
        help="write an HTML report of recorded runs",
        description="One self-contained HTML file (figures embedded, also written as PNG) with "
        "the paper's Table I, the t-test and the figures of the given run directories. An "
        "existing report is kept unless --force. Exit status: 0 written; 2 bad input (a damaged "
        "run directory, an existing report without --force).",
    )
    rp.add_argument("runs", nargs="+", help="run directories, or folders that hold them")
    rp.add_argument(
        "--out", help="HTML file to write (default: report.html beside the first run directory)"
    )
    rp.add_argument(
        "--force", action="store_true", help="overwrite the HTML file if it exists already"
    )


def run_view_command(args: argparse.Namespace, console: Console) -> int:
    """Replay until Ctrl-C."""
    from tandem.runtime import signals
    from tandem.viz.viewer import replay

    with signals.catching():
        replay(
            args.run,
            host=args.host,
            port=args.port,
            on_ready=lambda url: console.print(f"tandem view: {url}  (Ctrl-C to stop)"),
        )
    return 0


def run_report_command(args: argparse.Namespace, console: Console) -> int:
    """Write the report of the given runs."""
    from tandem.io.runlog import run_directories
    from tandem.report import write_report

    dirs = list(run_directories(args.runs))
    # Every file of every run reported (keyed by file: one key per run kept only its last file).
    reads = {f"run {d}, {f.name}": f for d in dirs for f in d.iterdir() if f.is_file()}
    out = output_file(
        args.out or str(dirs[0].parent / "report.html"), "--out", force=args.force, reads=reads
    )
    assert out is not None
    for f in write_report(dirs, Path(out)):
        console.print(f"wrote {f}")
    return 0
