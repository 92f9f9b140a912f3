"""Run a checked sweep into its output directory: skip what is done, run the rest, write the results.

:func:`run_sweep` opens (or reopens) ``DIR``, skips the trials whose record is there, runs the
others on a backend, stores each record as it arrives, and writes the table, the report and
``sweep.json`` at the end, also when a signal stopped it (finished trials are kept).
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tandem.io.runlog import write_json_atomic
from tandem.provenance import machine_info
from tandem.runtime import signals
from tandem.sweep.backends import (
    DEFAULT_START_METHOD,
    Backend,
    TrialFunction,
    available_cores,
    check_available,
    execute,
)
from tandem.sweep.design import Sweep
from tandem.sweep.exceptions import BackendUnavailableError
from tandem.sweep.report import write_report
from tandem.sweep.results import MANIFEST_FILE, REPORT_FILE, ResultStore, write_tables
from tandem.sweep.runner import TrialStatus, run_trial

__all__ = ["SweepOutcome", "run_sweep"]


@dataclass
class SweepOutcome:
    """What a sweep did: every finished trial's record, and what ran, was skipped or was not run."""

    sweep: Sweep
    directory: Path
    backend: Backend
    workers: int
    records: list[dict[str, Any]]  # every finished trial of the sweep, in the sweep's order
    ran: list[str] = field(default_factory=list)  # ids run now
    skipped: list[str] = field(default_factory=list)  # ids finished by an earlier run
    not_run: list[str] = field(default_factory=list)  # ids a stop request kept from finishing
    interrupted: str | None = None  # the signal that stopped the sweep
    run_wall_s: float = 0.0  # running the trials (backend start and stop included)
    wall_s: float = 0.0  # the whole call, the table and report included
    files: list[Path] = field(default_factory=list)
    others: int = 0  # trial records in the directory that are not this sweep's (not in the table)

    def with_status(self, status: TrialStatus) -> list[dict[str, Any]]:
        """The records of one status."""
        return [r for r in self.records if r.get("status") == status.value]


def run_sweep(
    sweep: Sweep,
    directory: str | Path,
    *,
    backend: Backend = Backend.PROCESS,
    workers: int | None = None,
    address: str | None = None,
    start_method: str = DEFAULT_START_METHOD,
    retry_failed: bool = False,
    fn: TrialFunction = run_trial,
    on_start: Callable[[int, int], None] | None = None,
    on_record: Callable[[dict[str, Any]], None] | None = None,
    report: bool = True,
) -> SweepOutcome:
    """Run the trials of ``sweep`` that ``directory`` has no record of; write the results.

    ``on_start(to_run, already_done)`` is called once before the first trial, ``on_record``
    with each finished record (progress bars). ``retry_failed`` runs failed trials again.
    SIGINT/SIGTERM stop it cleanly: running trials end at their next tick and are not stored.

    Raises:
        SweepError: the directory or an option is not valid.
        BackendUnavailableError: the backend cannot start (nothing ran).

    """
    wall0 = time.perf_counter()
    check_available(backend)
    ids = [t.trial_id for t in sweep.trials]
    made = not Path(directory).exists()
    store = ResultStore.open(directory, sweep.source, ids, sweep.overrides)
    with store.lock():  # one sweep at a time in a directory
        done = store.finished(ids)
        if retry_failed:
            done = {k: v for k, v in done.items() if v.get("status") != TrialStatus.FAILED.value}
        todo = [t for t in sweep.trials if t.trial_id not in done]
        n_workers = (
            1 if backend is Backend.SERIAL else min(workers or available_cores(), max(len(todo), 1))
        )
        outcome = SweepOutcome(sweep, store.directory, backend, n_workers, [], skipped=list(done))
        new: dict[str, dict[str, Any]] = {}
        with signals.catching():
            run0 = time.perf_counter()
            try:
                records = execute(
                    todo,
                    backend=backend,
                    workers=workers,
                    address=address,
                    start_method=start_method,
                    fn=fn,
                    stop=lambda: signals.requested() is not None,
                )
            except BackendUnavailableError:
                if made:  # nothing ran: the --out this call made is not left behind
                    shutil.rmtree(store.directory, ignore_errors=True)
                raise
            try:
                if on_start is not None:
                    on_start(len(todo), len(done))
                for record in records:
                    if not TrialStatus(record["status"]).finished:
                        continue
                    stored = store.write(record)
                    new[stored["trial_id"]] = stored
                    outcome.ran.append(stored["trial_id"])
                    if on_record is not None:
                        on_record(stored)
            finally:
                records.close()  # on an error too: stop the workers and the backend now
            outcome.run_wall_s = time.perf_counter() - run0
            outcome.interrupted = signals.requested()
        outcome.not_run = [t.trial_id for t in todo if t.trial_id not in new]
        outcome.records = [new.get(tid) or done[tid] for tid in ids if tid in new or tid in done]
        planned = [t.parameters for t in sweep.trials]
        outcome.files = write_tables(outcome.records, sweep.parameters, store.directory, planned)
        info = _run_info(outcome, start_method)
        outcome.others = store.others(ids)
        info["--set (every trial)"] = "; ".join(sweep.overrides) or "-"
        info["other trials in this folder (not this sweep's; not in the table)"] = outcome.others
        if report:
            orders = {k: list(p.values) for k, p in sweep.file.parameters.items() if p.values}
            outcome.files.append(
                write_report(
                    store.directory / REPORT_FILE,
                    title=f"tandem sweep {sweep.name}",
                    records=outcome.records,
                    parameters=sweep.parameters,
                    orders=orders,
                    run_info=list(info.items()),
                    planned=len(sweep.trials),
                )
            )
        outcome.wall_s = time.perf_counter() - wall0
        manifest = store.directory / MANIFEST_FILE
        write_json_atomic(manifest, _manifest(outcome, info))
        outcome.files.append(manifest)
        return outcome


def _run_info(outcome: SweepOutcome, start_method: str) -> dict[str, Any]:
    backend = outcome.backend.value
    if outcome.backend is Backend.PROCESS:
        backend += f" ({start_method})"
    trial_s = sum(float(r.get("trial_wall_s") or 0.0) for r in outcome.records)
    return {
        **{f"machine: {k}": v for k, v in machine_info().items()},
        "backend": backend,
        "workers": outcome.workers,
        "trials in the sweep": len(outcome.sweep.trials),
        "run now": len(outcome.ran),
        "finished earlier (skipped)": len(outcome.skipped),
        "not run (stopped)": len(outcome.not_run),
        "wall time running trials [s]": round(outcome.run_wall_s, 2),
        "sum of the trials' own times [s]": round(trial_s, 2),
        "stopped by": outcome.interrupted or "-",
    }


def _manifest(outcome: SweepOutcome, info: dict[str, Any]) -> dict[str, Any]:
    sweep = outcome.sweep
    return {
        "sweep_file": str(sweep.source.resolve()),
        "file": sweep.file.model_dump(mode="json"),
        "parameters": list(sweep.parameters),
        "trials": [
            {"trial_id": t.trial_id, "path": t.path, "seed": t.seed, "parameters": t.parameters}
            for t in sweep.trials
        ],
        "duplicates": sweep.duplicates,
        "overrides": list(sweep.overrides),
        "run": {**info, "wall_s": outcome.wall_s, "ran": outcome.ran, "not_run": outcome.not_run},
    }
