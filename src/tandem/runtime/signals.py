"""SIGINT and SIGTERM as a request to stop, checked by the loop instead of raised mid-write.

Inside :func:`catching` (nested uses share one handler), a signal only sets a flag: the runner
checks it every tick and ends the run cleanly (devices stopped, log closed, status
``interrupted``), and a command can finish writing what it has before it exits.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

_state: dict[str, Any] = {"name": None, "depth": 0, "previous": {}}


def _handler(signum: int, frame: FrameType | None) -> None:
    del frame
    _state["name"] = signal.Signals(signum).name


@contextmanager
def catching() -> Iterator[None]:
    """Turn SIGINT/SIGTERM into :func:`requested` while inside (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _state["depth"] == 0:
        _state["name"] = None
        _state["previous"] = {
            s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)
        }
    _state["depth"] += 1
    try:
        yield
    finally:
        _state["depth"] -= 1
        if _state["depth"] == 0:
            for s, h in _state["previous"].items():
                signal.signal(s, h)


def requested() -> str | None:
    """The name of the signal received inside :func:`catching` (None if none)."""
    name = _state["name"]
    return str(name) if name is not None else None
