"""The keyboard as an operator input: keys move the tip along the cup axes at a fixed speed.

Default keys: ``w``/``s`` = +x/-x, ``a``/``d`` = +y/-y, ``r``/``f`` = +z/-z (into/out of the cup),
``space`` toggles the dead-man (the input starts disabled: press space to engage), ``q`` quits
(``done``). Upper case works too. The terminal is read in cbreak mode (one key at a time, no
echo; Ctrl-C still interrupts) on a background thread, and restored on :meth:`close` or at exit.

A terminal delivers a held key as repeated key presses, so each press moves its axis for
``hold_s`` (default 0.3 s) and the velocity falls to zero ``hold_s`` after the last press. A held
key therefore stutters once, for the terminal's auto-repeat delay (often 0.25-0.6 s), before it
moves steadily; raise ``hold_s`` past that delay for smooth starts, at the price of a longer
coast after release.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import sys
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from tandem._validate import FloatArray, positive
from tandem.errors import InvalidInputError
from tandem.hardware.interfaces import DeviceError, DeviceFault
from tandem.teleop.inputs import OperatorInput

#: key -> signed cup axis
DEFAULT_BINDINGS: Mapping[str, str] = {
    "w": "+x",
    "s": "-x",
    "a": "+y",
    "d": "-y",
    "r": "+z",
    "f": "-z",
}
TOGGLE_KEY = " "
QUIT_KEYS = ("q", "\x04")  # q, or Ctrl-D
#: Called on the reader thread with a timeout [s]: one key, None on timeout, "" at end of input.
KeySource = Callable[[float], str | None]
_POLL_S = 0.05
NAME = "keyboard"


class TerminalKeys:
    """Keys from the process's terminal (stdin) in cbreak mode, as a :data:`KeySource`.

    Raises:
        DeviceError: stdin is not a terminal, or the platform has no ``termios`` (Windows).

    """

    def __init__(self) -> None:
        try:
            import termios
            import tty
        except ImportError as exc:
            raise DeviceError(
                NAME,
                DeviceFault.CONFIGURATION,
                f"keyboard input needs a POSIX terminal ({exc}); use --input browser or "
                "--input script:FILE.csv",
            ) from exc
        try:
            fd = sys.stdin.fileno()
            is_tty = os.isatty(fd)
        except (AttributeError, OSError, ValueError):
            is_tty = False
        if not is_tty:
            raise DeviceError(
                NAME,
                DeviceFault.CONFIGURATION,
                "keyboard input needs an interactive terminal, but stdin is not one (it is piped, "
                "redirected or closed); run tandem in a terminal, or use --input browser or "
                "--input script:FILE.csv",
            )
        self._termios: Any = termios
        self._fd = fd
        self._saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        self._restored = False
        atexit.register(self.restore)

    def __call__(self, timeout_s: float) -> str | None:
        """One key, or None when none came within ``timeout_s``; "" when the terminal closed."""
        import select

        ready, _, _ = select.select([self._fd], [], [], timeout_s)
        if not ready:
            return None
        data = os.read(self._fd, 1)
        return data.decode("latin-1") if data else ""

    def restore(self) -> None:
        """Put the terminal back as it was (once)."""
        if self._restored:
            return
        self._restored = True
        atexit.unregister(self.restore)
        # the terminal may be gone already; nothing left to restore
        with contextlib.suppress(Exception):
            self._termios.tcsetattr(self._fd, self._termios.TCSADRAIN, self._saved)


class KeyboardInput:
    """Keys move the tip along the cup axes at ``speed_mps`` (see the module docstring).

    Args:
        speed_mps: tip speed along each axis while its key is held [m/s].
        hold_s: how long one key press keeps its axis moving [s].
        bindings: key -> signed cup axis (``"+x"``, ``"-z"``); defaults to :data:`DEFAULT_BINDINGS`.
            Space and q are reserved.
        start_enabled: whether the dead-man starts engaged (default: press space first).
        key_source: where keys come from (for tests and other front ends); None reads the
            terminal (:class:`TerminalKeys`).
        clock: the time of key presses and of reads [s]; real time, not the runner clock, because
            key repeat happens in real time.

    Raises:
        DeviceError: no terminal to read (see :class:`TerminalKeys`).
        InvalidInputError: a bad speed, hold time or binding.

    """

    name = NAME
    has_force = False

    def __init__(
        self,
        speed_mps: float = 0.001,
        *,
        hold_s: float = 0.3,
        bindings: Mapping[str, str] | None = None,
        start_enabled: bool = False,
        key_source: KeySource | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._speed = positive("speed_mps", speed_mps)
        self._hold_s = positive("hold_s", hold_s)
        self._bindings = _parse_bindings(DEFAULT_BINDINGS if bindings is None else bindings)
        self._clock = clock
        self._lock = threading.Lock()
        self._pressed: dict[int, tuple[float, float]] = {}  # axis -> (sign, time of last press)
        self._enabled = bool(start_enabled)
        self._done = False
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._terminal: TerminalKeys | None = None
        if key_source is None:
            self._terminal = TerminalKeys()
            key_source = self._terminal
        self._source: KeySource = key_source
        self._thread = threading.Thread(target=self._run, name="tandem-keyboard", daemon=True)
        self._thread.start()

    def press(self, key: str) -> None:
        """Handle one key press, as the reader thread does (thread-safe)."""
        k = key.lower()
        now = self._clock()
        with self._lock:
            if k in QUIT_KEYS:
                self._done = True
                self._enabled = False
                self._pressed.clear()
            elif k == TOGGLE_KEY and not self._done:
                self._enabled = not self._enabled
                self._pressed.clear()
            elif k in self._bindings and self._enabled and not self._done:
                axis, sign = self._bindings[k]
                self._pressed[axis] = (sign, now)

    @property
    def enabled(self) -> bool:
        """Whether the dead-man is engaged."""
        with self._lock:
            return self._enabled

    def read(self, time_s: float) -> OperatorInput:
        """The velocity of the keys pressed within the last ``hold_s``."""
        if self._error is not None:
            raise DeviceError(
                NAME, DeviceFault.DISCONNECTED, f"reading keys failed: {self._error!r}"
            )
        now = self._clock()
        v = np.zeros(3)
        with self._lock:
            for axis, (sign, pressed_at) in self._pressed.items():
                if now - pressed_at < self._hold_s:
                    v[axis] = sign * self._speed
            enabled, done = self._enabled, self._done
        if not enabled or done:
            v[:] = 0.0
        return OperatorInput(time_s, v, None, enabled, done)

    def render_force(self, force_n: FloatArray) -> None:
        """Ignored: a keyboard has no force output."""

    def close(self) -> None:
        """Stop the reader thread and restore the terminal; safe to call twice."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        if self._terminal is not None:
            self._terminal.restore()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                key = self._source(_POLL_S)
                if key == "":
                    return
                if key is not None:
                    self.press(key)
        except Exception as exc:  # reported by the next read()
            self._error = exc


def _parse_bindings(bindings: Mapping[str, str]) -> dict[str, tuple[int, float]]:
    out: dict[str, tuple[int, float]] = {}
    for key, axis in bindings.items():
        k = str(key).lower()
        a = str(axis).strip().lower()
        sign = -1.0 if a.startswith("-") else 1.0
        name = a.lstrip("+-")
        if len(k) != 1 or k == TOGGLE_KEY or k in QUIT_KEYS:
            raise InvalidInputError(
                f"keyboard binding {key!r}: keys must be single characters other than space and "
                "q (reserved for the dead-man and quit)"
            )
        if name not in ("x", "y", "z") or len(a) - len(name) > 1:
            raise InvalidInputError(
                f"keyboard binding {key!r} -> {axis!r}: the axis must be one of +x, -x, +y, -y, "
                "+z, -z"
            )
        out[k] = ("xyz".index(name), sign)
    return out
