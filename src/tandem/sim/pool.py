"""Trials of a campaign in worker processes, one per core: :func:`run_in_pool`.

Each trial is independent (its own world, controller and seeded generator), so a worker runs
exactly what the serial loop runs and gives the same result. The workers are forked from this
process where the platform allows it and no other Python thread runs: a spawned interpreter
would first import tandem again (about 1 s on the 2-core machine, and its first trial loads the
compiled kernels again).

A stop request (SIGINT/SIGTERM to this process, or to the whole process group as a terminal's
Ctrl-C sends it) ends the running trials at their next tick with the status ``interrupted`` (their
logs closed as such) and skips the trials not started; a trial that raised stops the others the
same way. Progress (waypoints reached) comes back from the workers through a queue.

The sweep's backends (:mod:`tandem.sweep.backends`) follow the same pattern for sweep records;
this one returns each trial's full :class:`~tandem.sim.experiment.TrialResult` and streams the
progress that ``tandem experiment`` shows.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing.connection import wait as wait_for_ended
from typing import Any, TypeVar

from tandem.provenance import available_cores
from tandem.runtime import signals

__all__ = [
    "available_cores",
    "end_broken",
    "report_progress",
    "run_in_pool",
    "start_method",
    "stop_requested",
]

A = TypeVar("A")
T = TypeVar("T")
#: ``(trial index, waypoints reached)``, as the workers report their progress.
Progress = Callable[[int, int], None]
#: How often the waiting process looks at progress and stop requests [s].
_POLL_S = 0.05
_worker: dict[str, Any] = {}


def start_method() -> str:
    """``fork`` where available with no other Python thread running, else ``spawn``."""
    if "fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1:
        return "fork"
    return "spawn"


def _init_worker(flag: Any, signum: Any, queue: Any) -> None:
    """In each worker: SIGINT/SIGTERM and the campaign's stop flag end the running trial cleanly.

    The runner stops at its next tick, saying which signal stopped the campaign (``signum``:
    SIGINT when a trial's failure did).
    """
    catching = signals.enter_worker(flag, signum)
    _worker.update(flag=flag, queue=queue, catching=catching)


def stop_requested() -> bool:
    """In a worker: whether the campaign is stopping (a trial not started should not start)."""
    flag = _worker.get("flag")
    return (flag is not None and bool(flag.value)) or signals.requested() is not None


def report_progress(index: int, reached: int) -> None:
    """In a worker: tell the campaign that trial ``index`` reached ``reached`` waypoints."""
    queue = _worker.get("queue")
    if queue is not None:
        queue.put((index, reached))


def run_in_pool(
    fn: Callable[[A], T | None],
    calls: Sequence[A],
    *,
    jobs: int,
    stops: Callable[[T], bool],
    on_progress: Progress | None = None,
) -> list[T]:
    """Run ``fn(a)`` for every ``a`` of ``calls`` in ``jobs`` worker processes; results in order.

    Args:
        fn: a module-level function (it is pickled, as is each argument); it returns None for a
            call it did not start (see :func:`stop_requested`).
        calls: the argument of each call.
        jobs: worker processes (at most one per call).
        stops: whether a result stops the campaign (an interrupted or failed trial).
        on_progress: receives the workers' :func:`report_progress` calls, in this process.

    Returns:
        The results of the calls that ran, in the order of ``calls``. A call that raised
        re-raises here, after the others were stopped.

    """
    method = start_method()
    ctx = multiprocessing.get_context(method)
    flag = signals.new_stop_flag(ctx)
    signum = ctx.Value("i", int(signal.SIGINT), lock=False)
    queue = ctx.SimpleQueue()
    pool = ProcessPoolExecutor(
        max_workers=max(1, min(jobs, len(calls))),
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(flag, signum, queue),
    )
    results: dict[int, T] = {}
    error: BaseException | None = None

    def drain() -> None:
        while not queue.empty():
            index, reached = queue.get()
            if on_progress is not None:
                on_progress(index, reached)

    with signals.catching():
        try:
            futures = _submit(pool, fn, calls, method)
            pending: set[Future[T | None]] = set(futures)
            stopping = False
            while pending:
                done, pending = wait(pending, timeout=_POLL_S, return_when=FIRST_COMPLETED)
                drain()
                for f in done:
                    if f.cancelled():
                        continue
                    exc = f.exception()
                    if exc is not None:
                        if isinstance(exc, BrokenProcessPool):
                            end_broken(pool)  # (3.12+ would wait for ever on the live workers)
                        error = error or exc
                        continue
                    value = f.result()
                    if value is not None:
                        results[futures[f]] = value
                        stopping = stopping or stops(value)
                received = signals.requested()
                if error is not None or stopping or received is not None:
                    if received is not None and not flag.value:
                        signum.value = int(signal.Signals[received])
                    flag.value = 1
                    for f in pending:
                        f.cancel()
        finally:
            flag.value = 1
            pool.shutdown(wait=True, cancel_futures=True)
            drain()
    if error is not None:
        raise error
    return [results[i] for i in sorted(results)]


#: How long a worker that has ended may take to have its exit code read [s] (the pool's own
#: thread reaps it at the same time).
EXIT_CODE_WAIT_S = 2.0


def end_broken(pool: ProcessPoolExecutor) -> dict[int, int | None]:
    """A broken pool's workers: how each had ended (None: alive, or exited 0); then kill the rest.

    The exits are read before anything is killed, so only the worker that died by itself has a
    code. The live ones are then killed: Python 3.12 and later send them SIGTERM and wait, and a
    worker handles SIGTERM as a stop request (it would finish its trial, or never exit). The
    processes are CPython's ``ProcessPoolExecutor._processes``; without them, nothing is known.
    """
    processes = dict(getattr(pool, "_processes", None) or {})
    # Which had ended at this moment (a sentinel is ready once its process has ended). The
    # pool's own thread reaps them meanwhile (joins them): a code read while it waits may come
    # back None once (two waitpid calls, one of them too late), so an ended process's code is
    # read again until the join has stored it.
    try:
        gone = set(wait_for_ended([p.sentinel for p in processes.values()], timeout=0))
    except (ValueError, OSError):  # (a process object closed: its code is all there is)
        gone = set()
    deadline = time.monotonic() + EXIT_CODE_WAIT_S
    ended: dict[int, int | None] = {}
    for pid, p in processes.items():
        code = p.exitcode
        while code is None and p.sentinel in gone and time.monotonic() < deadline:
            time.sleep(0.005)
            code = p.exitcode
        ended[pid] = code or None
    for p in processes.values():
        if p.exitcode is None:
            with contextlib.suppress(Exception):  # (it may have ended meanwhile)
                p.kill()
    return ended


def _submit(
    pool: ProcessPoolExecutor, fn: Callable[[A], T | None], calls: Sequence[A], method: str
) -> dict[Future[T | None], int]:
    """Submit every call; the workers start now, with SIGINT/SIGTERM blocked until they handle them."""
    with signals.blocked(), warnings.catch_warnings():
        if method == "fork":
            # Python >= 3.12 warns when forking a process with other OS threads. The only ones
            # here are the BLAS libraries' native pools (start_method checked that no other
            # Python thread runs), which re-initialise in the child at fork.
            warnings.filterwarnings(
                "ignore",
                message=r".*use of fork\(\) may lead to deadlocks",
                category=DeprecationWarning,
            )
        return {pool.submit(fn, a): i for i, a in enumerate(calls)}
