"""Work done in a forked child process, on another core, while this process goes on.

The report draws its two 3-D figures (half its drawing time) this way. Whatever happens to the
child — it fails, it hangs past ``timeout_s``, it cannot be forked — the work is done here at
:meth:`Alongside.wait`, so that its result (or its error) is this process's. Leaving the
``with`` block without waiting (an error here) kills the child: nothing is written after it.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import warnings
from collections.abc import Callable
from types import TracebackType
from typing import Any

__all__ = ["Alongside"]


class Alongside:
    """``work`` started in a forked child where this process can fork safely and has 2+ cores."""

    def __init__(self, work: Callable[[], None], *, timeout_s: float = 60.0) -> None:
        self.work = work
        self.timeout_s = timeout_s
        self._child: Any = None
        self._done = False
        from tandem.sim.pool import available_cores, start_method

        # start_method() says "fork" only where no other Python thread runs; native threads
        # (BLAS pools, Arrow's, the allocator's) stay behind in the parent: the work touches no
        # lock of theirs that a thread could be holding at the fork.
        if available_cores() < 2 or start_method() != "fork":
            return
        for stream in (sys.stdout, sys.stderr):
            if stream is not None:  # None where the stream is closed
                stream.flush()  # what the child inherits unwritten it must not write again
        with warnings.catch_warnings():
            # Python >= 3.12 warns about forking with other OS threads (the native ones above).
            warnings.filterwarnings(
                "ignore",
                message=r".*use of fork\(\) may lead to deadlocks",
                category=DeprecationWarning,
            )
            child = multiprocessing.get_context("fork").Process(
                target=_child, args=(work,), daemon=True
            )
            try:
                child.start()
            except OSError:  # no memory or no process slot for a fork: the work is done here
                return
        self._child = child

    @property
    def forked(self) -> bool:
        """Whether a child was started for the work."""
        return self._child is not None

    def wait(self) -> None:
        """Wait for the child (at most ``timeout_s``); do the work here if it did not finish it."""
        if self._done:
            return
        self._done = True
        child = self._child
        if child is not None:
            child.join(self.timeout_s)
            if child.is_alive():  # hung (or far too slow): this process does the work instead
                child.kill()
                child.join()
            if child.exitcode == 0:
                return
        self.work()

    def cancel(self) -> None:
        """Kill the child if it still runs (the work is abandoned)."""
        self._done = True
        child = self._child
        if child is not None and child.is_alive():
            child.kill()
        if child is not None:
            child.join()

    def __enter__(self) -> Alongside:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.cancel()


def _child(work: Callable[[], None]) -> None:
    """A forked child's whole life: ``work``, then an exit that flushes and prints nothing."""
    code = 1
    try:
        # The parent's handlers (a run's, which only record a signal) must not keep it alive.
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        work()
        code = 0
    finally:
        os._exit(code)  # an error is raised again by the parent, which does the work itself
