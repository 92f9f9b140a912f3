"""One trial of a sweep, run where a backend puts it: a record, whatever happens.

:func:`run_trial` is what every backend calls (in this process, a pool worker or a Ray task). It
rebuilds the trial's run configuration (checked on the driver), opens a simulated
:class:`~tandem.session.Session`, runs it and returns a JSON-able record: the trial's id, path,
seed and parameters, its status, and the run's summary (the experiment's JSON keys). A trial that
raises is a ``failed`` record with the error's type and message; it never stops the sweep.
"""

from __future__ import annotations

import os
import platform
import time
import traceback
import warnings
from enum import Enum
from typing import Any

from tandem import __version__
from tandem.sweep.design import TrialSpec

__all__ = ["TrialStatus", "failed_record", "not_run_record", "run_trial"]


class TrialStatus(Enum):
    """How a trial ended."""

    COMPLETED = "completed"  # the run reached the end of the path
    STOPPED = "stopped"  # the supervisor, a device fault or the time limit ended the run
    FAILED = "failed"  # the trial raised (it could not be built, or the run raised)
    INTERRUPTED = "interrupted"  # SIGINT/SIGTERM: not recorded, a rerun runs it again

    @property
    def finished(self) -> bool:
        """Whether a record of this status is kept (a rerun skips the trial)."""
        return self is not TrialStatus.INTERRUPTED


def _record(spec: TrialSpec) -> dict[str, Any]:
    return {
        "trial_id": spec.trial_id,
        "index": spec.index,
        "path": spec.path,
        "seed": spec.seed,
        "parameters": dict(spec.parameters),
        "unread_parameters": list(spec.unread),  # swept keys this trial's settings do not read
        "status": TrialStatus.FAILED.value,
        "error_type": None,
        "error": None,
        "traceback": None,
        "summary": None,
        "trial_wall_s": 0.0,  # the trial's wall time where it ran, building included [s]
        "trial_cpu_s": 0.0,  # its CPU time (the same on every backend, unlike the wall time)
        "warnings": [],  # what the trial warned of, each once
        "worker": f"{platform.node()}:{os.getpid()}",
        "tandem_version": __version__,  # records of another release may share the folder
        "config": spec.config,  # the whole run configuration: `tandem run` can repeat the trial
    }


def run_trial(spec: TrialSpec) -> dict[str, Any]:
    """Run one trial on the simulator and return its record (never raises for a bad trial)."""
    from tandem.config import RunConfig
    from tandem.session import Session
    from tandem.sim.paths import ShortPathWarning

    wall0, cpu0 = time.perf_counter(), time.process_time()
    record = _record(spec)
    # The trial's warnings go into its record, which the driver shows once each: a worker's
    # printed itself, as Python's file:line, across the progress bar.
    caught: list[warnings.WarningMessage] = []
    try:
        with warnings.catch_warnings(record=True) as caught:  # (the filters in force apply)
            warnings.simplefilter("ignore", ShortPathWarning)  # the plan warned, once per path
            cfg = RunConfig.model_validate(spec.config)
            session = Session.open(cfg)
            try:
                summary = session.run()
            finally:
                session.close()
    except Exception as exc:
        record.update(
            error_type=type(exc).__name__,
            error=str(exc) or repr(exc),
            traceback=traceback.format_exc(limit=20),
        )
    else:
        status = str(summary.get("status"))
        record["status"] = (
            status if status in {s.value for s in TrialStatus} else TrialStatus.STOPPED.value
        )
        record["summary"] = summary
    record["warnings"] = list(dict.fromkeys(str(w.message) for w in caught))
    record["trial_wall_s"] = time.perf_counter() - wall0
    record["trial_cpu_s"] = time.process_time() - cpu0
    return record


def failed_record(
    spec: TrialSpec, exc: BaseException, note: str = "", *, worker: int | None = None
) -> dict[str, Any]:
    """The record of a trial whose backend lost it (a worker died, a task failed to start).

    ``worker``: the process id of the worker that ran it on this machine, where known (else the
    record names this process, which made it).
    """
    record = _record(spec)
    message = str(exc) or repr(exc)
    record.update(error_type=type(exc).__name__, error=f"{note}{message}")
    if worker is not None:
        record["worker"] = f"{platform.node()}:{worker}"
    return record


def not_run_record(spec: TrialSpec) -> dict[str, Any]:
    """The record of a trial a stop request kept from running (not stored)."""
    record = _record(spec)
    record["status"] = TrialStatus.INTERRUPTED.value
    return record
