"""SIGINT and SIGTERM as a request to stop, checked by the loop instead of raised mid-write.

Inside :func:`catching` (nested uses share one handler), a signal only sets a flag: the runner
checks it every tick and ends the run cleanly (devices stopped, log closed, status
``interrupted``), and a command can finish writing what it has before it exits.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from types import FrameType
from typing import Any

_state: dict[str, Any] = {"name": None, "depth": 0, "previous": {}, "escalating": 0}
#: The signals that ask a run to stop.
STOP_SIGNALS = frozenset({signal.SIGINT, signal.SIGTERM})


def _handler(signum: int, frame: FrameType | None) -> None:
    del frame
    if _state["escalating"] and _state["name"] is not None:  # a second one: give up waiting
        raise KeyboardInterrupt(f"{signal.Signals(signum).name} received twice")
    _state["name"] = signal.Signals(signum).name


@contextmanager
def escalating() -> Iterator[None]:
    """Inside :func:`catching`: a second SIGINT/SIGTERM raises :class:`KeyboardInterrupt`.

    For a wait that cannot look at :func:`requested` (a device's connect that hangs): the first
    signal asks, the second one ends it. Outside, a signal only sets the flag.
    """
    _state["escalating"] += 1
    try:
        yield
    finally:
        _state["escalating"] -= 1


@contextmanager
def catching() -> Iterator[None]:
    """Turn SIGINT/SIGTERM into :func:`requested` while inside (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _state["depth"] == 0:
        _state["name"] = None
        _state["previous"] = {s: signal.signal(s, _handler) for s in STOP_SIGNALS}
    _state["depth"] += 1
    try:
        yield
    finally:
        _state["depth"] -= 1
        if _state["depth"] == 0:
            for s, h in _state["previous"].items():
                signal.signal(s, h)


def reassert() -> None:
    """Inside :func:`catching`: install its handler again over those a library put in its place.

    ``ray.init`` installs, in the driver, a Python SIGTERM handler that exits the process
    (``sys.exit``) and, below Python, its core worker's own: the sweep was killed mid-trial
    instead of stopping. Outside :func:`catching`, or off the main thread, nothing changes.
    """
    if _state["depth"] and threading.current_thread() is threading.main_thread():
        for s in STOP_SIGNALS:
            signal.signal(s, _handler)


def requested() -> str | None:
    """The name of the signal received inside :func:`catching` (None if none)."""
    name = _state["name"]
    return str(name) if name is not None else None


#: How often a worker looks at its campaign's stop flag [s].
STOP_FLAG_POLL_S = 0.1


def new_stop_flag(ctx: Any) -> Any:
    """A stop request shared with worker processes: one byte, 0 until the driver sets it to 1.

    Lock-free on purpose: a multiprocessing ``Event`` is a condition variable, and a worker killed
    while waiting on it (the out-of-memory killer) leaves it so that the driver's ``set()``
    waits for ever. A byte in shared memory has nothing to leave behind.
    """
    return ctx.RawValue("b", 0)


@contextmanager
def blocked() -> Iterator[None]:
    """SIGINT/SIGTERM held back while inside (one received is delivered on leaving).

    Worker processes started inside inherit the block, so a Ctrl-C while one imports cannot kill
    it; :func:`enter_worker` lifts it once the worker handles them.
    """
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def enter_worker(flag: Any, signum: Any = None) -> AbstractContextManager[None]:
    """In a pool worker's initializer: stop requests end its running trial cleanly.

    For the worker's whole life a signal never raises mid-trial (:func:`catching`, entered here
    and returned: keep it), the block it was started under (:func:`blocked`) is lifted, and the
    driver's ``flag`` is watched (:func:`watch_stop_flag`).
    """
    entered = catching()
    entered.__enter__()
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    watch_stop_flag(flag, signum)
    return entered


#: How long a worker whose driver died may take to close its trial's log before it exits [s].
ORPHAN_GRACE_S = 5.0


def watch_stop_flag(flag: Any, signum: Any = None) -> None:
    """In a worker: once ``flag`` is set, send this process SIGINT (or ``signum.value``).

    The handler of :func:`catching` then stops the running trial at its next tick. A daemon
    thread polls the flag every :data:`STOP_FLAG_POLL_S`. A driver that died (``kill -9``)
    sets no flag: the worker sees its parent change, stops its trial the same way, and exits
    after :data:`ORPHAN_GRACE_S` (it could never hand its result over; it waited for ever on
    the pipes the other workers hold open).
    """
    import os
    import time

    parent = os.getppid()

    def watch() -> None:
        orphaned = False
        while not flag.value:
            if os.getppid() != parent:
                orphaned = True
                break
            time.sleep(STOP_FLAG_POLL_S)
        os.kill(os.getpid(), signum.value if signum is not None else signal.SIGINT)
        if orphaned:
            time.sleep(ORPHAN_GRACE_S)
            os._exit(1)

    threading.Thread(target=watch, name="tandem-stop-flag", daemon=True).start()
