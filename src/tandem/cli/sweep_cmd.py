"""``tandem sweep``: a grid or random design of simulated trials, on a process pool or Ray."""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from tandem.cli.launch import EXIT_INTERRUPTED

if TYPE_CHECKING:
    from tandem.sweep import Backend, Sweep, SweepOutcome

#: Problem lines printed in full (the rest are counted; the report lists every one).
_SHOWN_PROBLEMS = 20


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1; got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1; got {value}")
    return value


def add_parser(sub: Any) -> None:
    """Register ``sweep``."""
    p = sub.add_parser(
        "sweep",
        help="run a grid or random design of simulated trials (Monte Carlo campaigns)",
        description="Run every trial of a sweep file (a grid or random design over run-"
        "configuration keys x paths x seeds) on the simulator, in parallel, into a resumable "
        "directory: trials/ID.json per finished trial, results.parquet and results.csv (one row "
        "per trial), sweep.html (errors against each parameter). A rerun with the same --out "
        "skips finished trials. Exit status: 0 every trial completed; 1 a trial failed or was "
        "stopped (the output says which); 2 bad input (nothing ran); 130 interrupted (finished "
        "trials kept; rerun to finish).",
    )
    p.add_argument("--config", required=True, metavar="SWEEP.toml", help="the sweep file")
    p.add_argument(
        "--backend",
        choices=("serial", "process", "ray"),
        help="where trials run: in this process, a local process pool, or Ray (default: "
        "process; ray with --address)",
    )
    p.add_argument(
        "--address",
        metavar="ADDR",
        help="a running Ray cluster to use (e.g. auto, or HOST:6379); without it --backend ray "
        "starts a local Ray and stops it at the end",
    )
    p.add_argument(
        "--workers",
        type=_positive_int,
        metavar="N",
        help="worker processes, or the CPUs of the local Ray (default: every core)",
    )
    p.add_argument(
        "--start-method",
        choices=("spawn", "fork", "forkserver"),
        default=None,
        help="how the process pool starts its workers (default: spawn, clean interpreters; "
        "each imports tandem once, about 1 s, in parallel)",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        help="the sweep directory (default: runs/sweep-NAME, NAME the file's, without a second "
        "'sweep-')",
    )
    p.add_argument("--retry-failed", action="store_true", help="run failed trials again")
    p.add_argument("--dry-run", action="store_true", help="check the file, list trials, run none")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="set a run-configuration key for every trial, e.g. --set run.time_limit_s=60",
    )


#: A number in a warning (its kind is the message with each replaced by ``#``).
_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def run_sweep_command(args: argparse.Namespace, console: Console) -> int:
    """Check the sweep, run it with a progress bar, print the summary and where it wrote."""
    from tandem.runtime import signals

    planned = _plan(args, console)  # a Ctrl-C while planning interrupts it (exit 130)
    if planned is None:  # --dry-run
        return 0
    with signals.catching():  # from here on a signal stops the trials cleanly
        return _run(args, console, *planned)


def _plan(args: argparse.Namespace, console: Console) -> tuple[Sweep, Backend, Path] | None:
    """The checked sweep, its backend and its --out; None after --dry-run printed the plan."""
    from tandem.sweep import Backend, load_sweep
    from tandem.sweep.backends import check_available, check_reachable
    from tandem.sweep.exceptions import SweepError
    from tandem.sweep.results import ResultStore

    sweep = load_sweep(args.config, args.set)
    if args.backend is not None:
        backend = Backend.parse(args.backend)
    else:
        backend = Backend.RAY if args.address else Backend.PROCESS
    if args.address and backend is not Backend.RAY:
        raise SweepError(f"--address {args.address} is a Ray cluster's; use it with --backend ray")
    if args.address:
        check_reachable(args.address)  # before --out is made (ray.init would wait for ever)
    if args.start_method is not None and backend is not Backend.PROCESS:
        raise SweepError("--start-method is for --backend process")
    if args.workers is not None and backend is Backend.SERIAL:
        raise SweepError(
            f"--workers {args.workers} has no effect with --backend serial (one trial after "
            "the other, in this process); use --backend process"
        )
    if args.out is not None and not args.out.strip():
        raise SweepError("--out is empty: give a folder for the table and the page")
    out = Path(args.out) if args.out is not None else default_out(sweep.name)
    # Refused before the plan is printed, as every other bad input (--dry-run too: a plan it
    # passes must be one the run takes).
    check_available(backend)
    ResultStore.check(out, sweep.source, [t.trial_id for t in sweep.trials], sweep.overrides)
    n = len(sweep.trials)
    extra = (
        f" ({sweep.duplicates} repeated trials run once: a draw again, or settings that change "
        "nothing in them, such as calibration keys their calibration.source does not read or "
        "the adaptive Jacobian's with the static one)"
        if sweep.duplicates
        else ""
    )
    console.print(
        f"sweep {escape(str(sweep.source))}: {n} trials{extra} = "
        f"{_points(sweep)} points x {len({t.path for t in sweep.trials})} paths x "
        f"{len({t.seed for t in sweep.trials})} seeds"
    )
    if args.dry_run:
        done = (
            ResultStore(out).finished([t.trial_id for t in sweep.trials])
            if (out / "trials").is_dir()
            else {}
        )
        _print_plan(console, sweep, done)
        if done:
            retried = sum(r.get("status") == "failed" for r in done.values())
            again = f" ({retried} failed, which --retry-failed runs again)" if retried else ""
            console.print(
                f"{len(done)} of them finished earlier in {escape(str(out))}{again}: a run now "
                f"would run {len(sweep.trials) - len(done)}"
            )
        return None
    return sweep, backend, out


def _run(
    args: argparse.Namespace, console: Console, sweep: Sweep, backend: Backend, out: Path
) -> int:
    from tandem.sweep import Backend, run_sweep
    from tandem.sweep.backends import DEFAULT_START_METHOD, available_cores

    where = {Backend.PROCESS: "workers", Backend.RAY: "CPUs"}
    cores = args.workers or available_cores()
    wall0 = time.perf_counter()
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("trials run now, {task.fields[failed]} failed"),
        TimeElapsedColumn(),
        TextColumn("left"),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    ) as progress:
        task = progress.add_task("starting", total=None, failed=0)
        failed = 0

        def on_start(to_run: int, done: int) -> None:
            n = min(cores, to_run) or cores
            if not to_run:
                label = "nothing to run"
            elif backend is Backend.SERIAL:
                label = "serial"
            elif args.address:
                label = f"ray ({args.address})"
            else:
                label = f"{backend.value} ({n} {where[backend] if n != 1 else where[backend][:-1]})"
            resumed = f", {done} finished earlier" if done else ""
            progress.update(task, total=to_run, description=f"{label}{resumed}")

        said: set[str] = set()
        err = Console(stderr=True)

        def on_record(record: dict[str, Any]) -> None:
            nonlocal failed
            failed += record.get("status") == "failed"
            for message in record.get("warnings") or ():
                kind = _NUMBER.sub("#", str(message))  # (a fault's "ended at 10.3 s" differs)
                if kind not in said:  # each kind once: the first trial that gave it is named
                    said.add(kind)
                    err.print(  # (stderr, above the progress bar, as warnings_shown's)
                        f"[yellow]warning:[/] trial {escape(str(record.get('trial_id')))}: "
                        f"{escape(str(message))} (later trials' warnings like it are in their "
                        "records only)",
                        highlight=False,
                    )
            progress.update(task, advance=1, failed=failed)

        outcome = run_sweep(
            sweep,
            out,
            backend=backend,
            workers=args.workers,
            address=args.address,
            start_method=args.start_method or DEFAULT_START_METHOD,
            retry_failed=args.retry_failed,
            on_start=on_start,
            on_record=on_record,
        )
    _print_summary(console, outcome, time.perf_counter() - wall0)
    for f in outcome.files:
        console.print(f"wrote {escape(str(f))}")
    if outcome.interrupted is not None:
        console.print(
            f"interrupted ({outcome.interrupted}): {len(outcome.not_run)} trial(s) not run; "
            f"rerun the same command to finish them (finished trials are kept in {escape(str(out))})"
        )
        return EXIT_INTERRUPTED
    return _exit_status(console, outcome)


def _points(sweep: Sweep) -> int:
    return len({tuple(sorted((k, repr(v)) for k, v in t.parameters.items())) for t in sweep.trials})


def _print_plan(console: Console, sweep: Sweep, done: dict[str, dict[str, Any]]) -> None:
    t = Table(title="Trials (dry run: nothing ran)")
    for col in ("#", "id", "path", "seed", *sweep.parameters, "in --out"):
        t.add_column(col)
    for spec in sweep.trials:
        t.add_row(
            str(spec.index),
            spec.trial_id,
            spec.path,
            str(spec.seed),
            *[repr(spec.parameters[k]) for k in sweep.parameters],
            str(done[spec.trial_id].get("status")) if spec.trial_id in done else "-",
        )
    console.print(t)


def _fmt(values: list[float], fmt: str) -> str:
    return fmt.format(sum(values) / len(values)) if values else "-"


def _print_summary(console: Console, outcome: SweepOutcome, wall_s: float) -> None:
    from tandem.sweep.runner import TrialStatus

    records = outcome.records
    kept = (TrialStatus.COMPLETED, TrialStatus.STOPPED, TrialStatus.FAILED)
    counts = {s.value: sum(r.get("status") == s.value for r in records) for s in kept}
    ran = [r["summary"] for r in records if r.get("summary")]
    t = Table(title=f"Sweep {escape(outcome.sweep.name)}")
    t.add_column("")
    t.add_column("value", justify="right")
    t.add_row("trials in the sweep", str(len(outcome.sweep.trials)))
    if outcome.sweep.overrides:
        t.add_row("--set (every trial)", escape("; ".join(outcome.sweep.overrides)))
    if outcome.others:
        t.add_row(
            "other trials in --out (earlier runs', not this sweep's; not in the table)",
            str(outcome.others),
        )
    t.add_row("run now / finished earlier", f"{len(outcome.ran)} / {len(outcome.skipped)}")
    for status, count in counts.items():
        t.add_row(status, str(count))
    # A stopped trial scored only part of its path: its errors would say something else.
    completed = [
        r["summary"]
        for r in records
        if r.get("status") == TrialStatus.COMPLETED.value and r.get("summary")
    ]
    for key, label in (
        ("true_mean_error_mm", "true mean error (mean over completed trials, mm)"),
        ("true_max_error_mm", "true max error (mean over completed trials, mm)"),
        ("mean_error_mm", "tracked mean error (mean over completed trials, mm)"),
    ):
        values = [float(s[key]) for s in completed if isinstance(s.get(key), int | float)]
        t.add_row(label, _fmt(values, "{:.3f}"))
    violations = sum(int(s.get("constraint_violations") or 0) for s in ran)
    t.add_row("constraint violations (all trials)", str(violations))
    trial_s = sum(
        float(r.get("trial_wall_s") or 0.0) for r in records if r["trial_id"] in set(outcome.ran)
    )
    on = (
        "nothing ran"
        if not outcome.ran
        else "serial"
        if outcome.backend.value == "serial"
        else f"{outcome.backend.value}, {outcome.workers} worker{'s' if outcome.workers != 1 else ''}"
    )
    t.add_row("wall time", f"{wall_s:.1f} s ({on})")
    t.add_row("trial time run now (sum)", f"{trial_s:.1f} s")
    console.print(t)


def _short(text: str, limit: int = 200) -> str:
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _exit_status(console: Console, outcome: SweepOutcome) -> int:
    problems = []
    for r in outcome.records:
        params = ", ".join(f"{k}={v!r}" for k, v in (r.get("parameters") or {}).items())
        who = f"{r['trial_id']} ({r['path']}, seed {r['seed']}{', ' + params if params else ''})"
        if r.get("status") == "failed":
            error = _short(f"{r.get('error_type')}: {r.get('error')}")
            problems.append(f"[red]failed[/]: {escape(who)}: {escape(error)}")
        elif r.get("status") == "stopped":
            reason = (r.get("summary") or {}).get("stop_reason") or "stopped"
            problems.append(f"[yellow]stopped[/]: {escape(who)}: {escape(_short(str(reason)))}")
    for line in problems[:_SHOWN_PROBLEMS]:
        console.print(line, highlight=False)
    if len(problems) > _SHOWN_PROBLEMS:
        console.print(f"... and {len(problems) - _SHOWN_PROBLEMS} more (see sweep.html)")
    ran = set(outcome.ran)
    earlier = sum(r.get("status") == "failed" and r["trial_id"] not in ran for r in outcome.records)
    if earlier:
        console.print(
            f"{earlier} failed trial(s) of an earlier run kept: a rerun runs them again with "
            "--retry-failed"
        )
    return 1 if problems else 0


def default_out(name: str) -> Path:
    """``runs/sweep-NAME`` (``runs/NAME`` when the name already starts with ``sweep``)."""
    return Path("runs") / (name if name.startswith("sweep") else f"sweep-{name}")
