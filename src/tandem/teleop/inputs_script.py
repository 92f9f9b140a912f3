"""A scripted operator: piecewise-constant tip velocities from a CSV file, for tests and demos.

The file (cup frame, millimetres per second)::

    t_s,vx_mm_s,vy_mm_s,vz_mm_s,enabled
    0,0,0,1,1
    2.5,0.5,0,0,1
    4,0,0,0,0
    6,0,0,0,1

Each row's velocity holds from its time ``t_s`` until the next row's time. **The last row ends the
script**: at its time the script is done, and from then on :meth:`ScriptInput.read` reports
``done``, not ``enabled``, with zero velocity; so the last row's velocity must be zero (it
would never be used).
Before the first row's time the input holds still. The optional ``enabled`` column (0 or 1) is the
dead-man: 0 holds still whatever the velocity. Times are seconds from the script's start, which is
the time of the first :meth:`~ScriptInput.read` unless ``start_time_s`` says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tandem._validate import FloatArray, readonly
from tandem.errors import InvalidInputError
from tandem.io.csvfile import format_value, read_numeric_csv, read_text_file
from tandem.teleop.inputs import OperatorInput
from tandem.units import m_from_mm

SCRIPT_HEADER = ("t_s", "vx_mm_s", "vy_mm_s", "vz_mm_s")
SCRIPT_HEADER_ENABLED = (*SCRIPT_HEADER, "enabled")
#: A faster row is refused [mm/s]: the CDM tip moves a few mm/s.
MAX_SCRIPT_SPEED_MM_S = 100.0
#: A script whose fastest row is slower than this is refused [mm/s]: metres per second written
#: into a mm/s column (2 mm/s as 0.002) look like this.
MIN_SCRIPT_SPEED_MM_S = 0.01
#: A later row is refused [s]: times in milliseconds look like this.
MAX_SCRIPT_DURATION_S = 3600.0
_WHAT = "input script"


@dataclass(frozen=True)
class InputScript:
    """The rows of an input script, in SI units.

    Attributes:
        times_s: (N,) row times from the script's start [s], increasing from >= 0.
        velocities_mps: (N, 3) cup-frame velocity of each row [m/s]; the last row's is zero.
        enabled: (N,) the dead-man of each row.

    """

    times_s: FloatArray
    velocities_mps: FloatArray
    enabled: NDArray[np.bool_]

    @property
    def duration_s(self) -> float:
        """The script's end: the last row's time [s]."""
        return float(self.times_s[-1])

    @classmethod
    def load(cls, path: str | Path) -> InputScript:
        """Read and check a script file; see the module docstring for its format.

        Raises:
            InvalidInputError: naming the file, the line, the field and what is allowed.

        """
        p = Path(path)
        text = read_text_file(p, _WHAT)
        lines = text.splitlines()
        first = [h.strip() for h in lines[0].split(",")] if lines else []
        header = SCRIPT_HEADER_ENABLED if len(first) == 5 else SCRIPT_HEADER
        if lines and first not in (list(SCRIPT_HEADER), list(SCRIPT_HEADER_ENABLED)):
            raise InvalidInputError(
                f"{_WHAT} {p}: header must be {','.join(SCRIPT_HEADER)} (optionally followed "
                f"by ,enabled); got {lines[0].strip()}"
            )
        needs = f"a row needs {', '.join(header)}"
        values, line_numbers = read_numeric_csv(p, header, what=_WHAT, row_needs=needs)
        _check(p, values, line_numbers, header)
        enabled = values[:, 4] == 1.0 if len(header) == 5 else np.ones(len(values), dtype=bool)
        enabled.flags.writeable = False
        return cls(readonly(values[:, 0]), readonly(m_from_mm(values[:, 1:4])), enabled)

    def at(self, t_s: float) -> tuple[FloatArray, bool, bool]:
        """The velocity [m/s], dead-man and done flag at ``t_s`` seconds from the start."""
        if t_s >= self.duration_s:
            return np.zeros(3), False, True
        i = int(np.searchsorted(self.times_s, t_s, side="right")) - 1
        if i < 0:
            return np.zeros(3), True, False
        if not self.enabled[i]:
            return np.zeros(3), False, False
        return np.array(self.velocities_mps[i]), True, False


def _check(
    path: Path, values: FloatArray, lines: NDArray[np.int64], header: tuple[str, ...]
) -> None:
    """Raise for the first bad value: non-finite, times, speeds, the enabled column, the end."""
    where = f"{_WHAT} {path}"
    bad = ~np.isfinite(values)
    if bad.any():
        row, col = (int(i) for i in np.argwhere(bad)[0])
        raise InvalidInputError(
            f"{where} line {lines[row]}: {header[col]} must be finite; got {values[row, col]}"
        )
    t = values[:, 0]
    if t[0] < 0.0:
        raise InvalidInputError(
            f"{where} line {lines[0]}: t_s must be >= 0 (seconds from the script's start); "
            f"got {format_value(t[0])}"
        )
    back = np.flatnonzero(np.diff(t) <= 0.0)
    if back.size:
        k = int(back[0]) + 1
        raise InvalidInputError(
            f"{where} line {lines[k]}: t_s must increase from row to row (each row holds until "
            f"the next row's time); got {format_value(t[k])} s after {format_value(t[k - 1])} s"
        )
    if t[-1] > MAX_SCRIPT_DURATION_S:
        k = int(np.argmax(t > MAX_SCRIPT_DURATION_S))
        raise InvalidInputError(
            f"{where} line {lines[k]}: t_s must lie within [0, {MAX_SCRIPT_DURATION_S:g}] s; got "
            f"{format_value(t[k])} s; are these milliseconds? t_s is in seconds"
        )
    with np.errstate(over="ignore"):  # hypot: 1e308 mm/s is shown as such, not as inf
        speed = np.hypot(np.hypot(values[:, 1], values[:, 2]), values[:, 3])
    fast = np.flatnonzero(speed > MAX_SCRIPT_SPEED_MM_S)
    if fast.size:
        k = int(fast[0])
        shown = ", ".join(format_value(v) for v in values[k, 1:4])
        raise InvalidInputError(
            f"{where} line {lines[k]}: the speed |(vx_mm_s, vy_mm_s, vz_mm_s)| must lie within "
            f"[0, {MAX_SCRIPT_SPEED_MM_S:g}] mm/s (the tip moves a few mm/s); got "
            f"{format_value(speed[k])} mm/s from ({shown}); are these µm/s? Velocities are in "
            "mm/s"
        )
    if 0.0 < speed.max() < MIN_SCRIPT_SPEED_MM_S:
        k = int(np.argmax(speed))
        raise InvalidInputError(
            f"{where} line {lines[k]}: the fastest row moves at {speed[k]:.3g} mm/s, below "
            f"{MIN_SCRIPT_SPEED_MM_S:g} mm/s; are these m/s? Velocities are in mm/s "
            "(2 mm/s is written 2, not 0.002)"
        )
    if len(header) == 5:
        odd = np.flatnonzero((values[:, 4] != 0.0) & (values[:, 4] != 1.0))
        if odd.size:
            k = int(odd[0])
            raise InvalidInputError(
                f"{where} line {lines[k]}: enabled must be 0 or 1; got {format_value(values[k, 4])}"
            )
    if speed[-1] > 0.0:
        shown = ", ".join(format_value(v) for v in values[-1, 1:4])
        raise InvalidInputError(
            f"{where} line {lines[-1]}: the last row ends the script at t_s = "
            f"{format_value(t[-1])} s, so its velocity must be zero; got ({shown}) mm/s; add a "
            "final row with zero velocity at the time the motion should stop"
        )


class ScriptInput:
    """Replay an input script (see the module docstring) as an :class:`InputDevice`.

    Args:
        path: the CSV file.
        start_time_s: the runner-clock time of the script's ``t_s = 0`` [s]; None starts it at the
            first :meth:`read`.

    Raises:
        InvalidInputError: the file is missing or malformed.

    """

    has_force = False

    def __init__(self, path: str | Path, *, start_time_s: float | None = None) -> None:
        self.script = InputScript.load(path)
        self.name = f"script:{path}"
        self._start_s = None if start_time_s is None else float(start_time_s)

    @property
    def duration_s(self) -> float:
        """The script's length [s]: its last row's time."""
        return self.script.duration_s

    def read(self, time_s: float) -> OperatorInput:
        """The scripted velocity at ``time_s`` on the runner clock."""
        if self._start_s is None:
            self._start_s = float(time_s)
        velocity, enabled, done = self.script.at(float(time_s) - self._start_s)
        return OperatorInput(time_s, velocity, None, enabled, done)

    def render_force(self, force_n: FloatArray) -> None:
        """Ignored: a script has no hand to push."""

    def close(self) -> None:
        """Nothing to release."""
