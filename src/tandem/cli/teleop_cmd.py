"""``tandem teleop``: the surgeon's mode, on the devices of a configuration (simulated or real)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape as rich_escape
from rich.table import Table

from tandem.cli.common import (
    OptionItem,
    add_igtl_options,
    add_json_option,
    add_run_options,
    add_view_address,
    config_reads,
    exit_status,
    igtl_overrides,
    output_dir,
    output_file,
    refuse_force_alone,
    refuse_host_without_port,
    refuse_unused_sets,
    run_overrides,
    view_address,
    warnings_kept,
)
from tandem.config.model import TELEOP_UNUSED_KEYS
from tandem.errors import TandemError


def add_parser(sub: Any) -> None:
    """Register ``teleop``."""
    tp = sub.add_parser(
        "teleop",
        help="teleoperate the CDM tip inside a lesion, with every fixture hard and haptic guidance",
        description="The surgeon's mode: each tick the operator's commanded tip velocity (cup "
        "frame, clamped to teleop.max_speed_mm_s) is the goal of the same QP as path following, "
        "with every fixture hard; a lesion mesh keeps the tip and points along the CDM inside "
        "the cavity; the guidance force (what the fixtures blocked) goes back to a force-capable "
        "device. Exit status: 0 completed, 1 stopped or, in the simulator, a violation of the "
        "true geometry, 2 bad input (nothing moved), 130 interrupted.",
    )
    tp.add_argument("--config", help="the run configuration (TOML); default: the simulator")
    tp.add_argument(
        "--input",
        required=True,
        metavar="DEVICE",
        help="spacemouse, touch (Geomagic Touch: input and force), keyboard, browser (a "
        "draggable handle at the tip of the live view) or script:FILE.csv (t_s,vx_mm_s,vy_mm_s,"
        "vz_mm_s in the cup frame)",
    )
    tp.add_argument(
        "--lesion",
        metavar="FILE",
        help="the lesion: a closed mesh (STL, PLY or OBJ; mm, cup frame, see teleop."
        "lesion_transform_mm and teleop.lesion_lps for CT coordinates) or synthetic[:SEED]",
    )
    tp.add_argument("--out", help="a new directory for the run directory (meta, ticks, lesion)")
    add_json_option(
        tp,
        "write the summary (status, stop_reason, violations, lesion penetration and "
        "contact, velocity tracking, guidance force, coverage); written however a started run "
        "ends; a refusal before anything moves (exit 2) writes nothing",
    )
    tp.add_argument(
        "--no-figures",
        action="store_true",
        help="do not write the report (report.html in --out: coverage, speed, force, fixtures)",
    )
    add_igtl_options(tp, "Flange, CDMBase and Tip")
    tp.add_argument(
        "--view",
        action="store_true",
        help="show the run live in the browser (implied by --input browser)",
    )
    add_view_address(tp)
    tp.add_argument(
        "--real-time",
        action="store_true",
        help="simulated devices run at the wall clock's pace (the default for every input but "
        "a script)",
    )
    tp.add_argument(
        "--time-limit-s",
        type=float,
        metavar="S",
        help="stop after this long [teleop.time_limit_s] (default: a script's length + 30 s, "
        "else none)",
    )
    add_run_options(tp, follows_paths=False)


def _overrides(args: argparse.Namespace) -> list[OptionItem]:
    out = []
    if args.lesion is not None:
        out.append((f"--lesion {args.lesion}", f"teleop.lesion={json.dumps(args.lesion)}"))
    if args.time_limit_s is not None:
        limit = (
            f"--time-limit-s {args.time_limit_s:g}",
            f"teleop.time_limit_s={args.time_limit_s!r}",
        )
        out.append(limit)
    return run_overrides(args, [*out, *igtl_overrides(args)])


def run_teleop_command(args: argparse.Namespace, console: Console) -> int:
    """Open the input, build the run, run it; the JSON summary is written however a started run ends."""
    from tandem.config import load_config
    from tandem.runtime import signals
    from tandem.teleop.inputs import InputKind, open_input, parse_input_spec
    from tandem.teleop.session import TeleopSession, input_settings

    # A configuration's own path-following keys (for tandem run) are warned about, as is.
    refuse_unused_sets(args.set, TELEOP_UNUSED_KEYS)
    cfg = load_config(args.config, _overrides(args))
    refuse_host_without_port(args, cfg)
    kind, script = parse_input_spec(args.input)
    reads = {"--input": script, **config_reads(args.config, cfg)}
    refuse_force_alone(args.force, json=args.json_file)
    json_file = output_file(
        args.json_file, "--json", force=args.force, reads=reads, outside={"--out": args.out}
    )
    view = args.view or kind is InputKind.BROWSER
    host, view_port = view_address(args, view)
    if view:
        from tandem.viz.scene_view import check_bindable

        check_bindable(host, view_port)
    out_dir = output_dir(args.out, "--out")
    real_time = args.real_time or kind is not InputKind.SCRIPT
    with signals.catching():
        session: TeleopSession | None = None
        live = None
        try:
            said: list[str] = []  # the start's warnings (a clamped script row, a mesh's pieces)
            with warnings_kept(said):
                device = open_input(args.input, **input_settings(args.input, cfg))
                try:
                    session = TeleopSession.open_teleop(cfg, device, real_time=real_time)
                except BaseException:
                    device.close()
                    raise
            if said:  # kept in meta.json, with those the start pose's check adds
                session.meta.setdefault("start_warnings", []).extend(dict.fromkeys(said))
            observers = []
            if view:
                from tandem.teleop.live import open_live_view

                live, observer = open_live_view(session, host=host, port=view_port)
                console.print(f"live view: {live.view.url}")
                observers.append(observer)
            if kind is not InputKind.SCRIPT:
                console.print(_hint(kind))
            summary = session.run(
                out_dir=out_dir, json_file=json_file, console=console, observers=observers
            )
        finally:
            if session is not None:
                session.close()
            if live is not None:
                live.view.stop()
    _print_summary(console, summary)
    if out_dir is not None and summary.get("run_directory") and not args.no_figures:
        from tandem.report import write_report

        try:  # the run is over and logged: a report that fails does not change its outcome
            report = write_report([Path(summary["run_directory"])], out_dir / "report.html")
            console.print(f"Report: {report[0]}")
        except (OSError, TandemError) as exc:
            console.print(f"[red]the report could not be written:[/red] {rich_escape(str(exc))}")
    return exit_status(summary)


def _hint(kind: Any) -> str:
    from tandem.teleop.inputs import InputKind

    return {
        InputKind.BROWSER: "drag the handle at the tip in the live view; Ctrl-C ends the run",
        InputKind.KEYBOARD: "w/s a/d r/f move the tip along x, y, z; space engages; q ends",
        InputKind.SPACEMOUSE: "push the cap to move the tip; Ctrl-C ends the run",
        InputKind.TOUCH: "hold the stylus button and move it; Ctrl-C ends the run",
    }.get(kind, "Ctrl-C ends the run")


def _print_summary(console: Console, summary: dict[str, Any]) -> None:
    from tandem.report.teleop import SUMMARY_KEYS

    t = Table(title=f"tandem teleop: {summary['status']}")
    t.add_column("")
    t.add_column("value", justify="right")
    for key in SUMMARY_KEYS:
        if key in ("status", "input"):  # in the title; the input was given
            continue
        value = summary.get(key)
        text = f"{value:.3f}" if isinstance(value, float) else "—" if value is None else str(value)
        t.add_row(key, text)
    console.print(t)
    for key in ("json_file", "run_directory"):
        if summary.get(key):
            console.print(f"wrote {summary[key]}")
