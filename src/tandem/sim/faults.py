"""Faults the simulated devices can be told to show, at times from the start of a run [s].

They are set from the ``[faults]`` table of a run configuration (and so with ``--set
faults.KEY=VALUE``):

* ``tracker_freeze_at_s``: from then on the tracker keeps delivering its last frame (same frame
  number, same capture time): data arrive but are no longer new.
* ``tracker_dropout_at_s`` with ``tracker_dropout_s``: the tip marker is not visible for that
  long (frames stay fresh, the tool reads NaN), as when someone blocks the line of sight.
* ``arm_error_at_s`` / ``cable_error_at_s``: the device raises its error (a protective stop of
  the arm, a drive fault of the cable motor) on every call from then on.
* ``deadline_overrun_at_s``: the first tick at or after that time takes 1.5 control periods.
* ``encoder_glitch_at_s``: one arm reading at or after that time has joint 3 off by 0.5 rad.
* ``tracker_jump_at_s`` with ``tracker_jump_m`` (``faults.tracker_jump_mm``): every frame
  captured from then on has the tip marker that far off along the tracker reference's x axis,
  as when the reference body is bumped (the model and the tracker no longer agree); for
  ``tracker_jump_s`` only, when set (a reflection).

The times are ``None`` (off) by default.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, fields

from tandem.errors import InvalidInputError

#: How far an encoder glitch moves joint 3 [rad], and which joint (0-based).
GLITCH_RAD = 0.5
GLITCH_JOINT = 2
#: How long an injected deadline overrun makes the tick take, in control periods.
OVERRUN_PERIODS = 1.5


@dataclass(frozen=True)
class FaultSchedule:
    """When each injected fault starts [s from the start of the run]; None = never."""

    tracker_freeze_at_s: float | None = None
    tracker_dropout_at_s: float | None = None
    tracker_dropout_s: float = 1.0
    arm_error_at_s: float | None = None
    cable_error_at_s: float | None = None
    deadline_overrun_at_s: float | None = None
    encoder_glitch_at_s: float | None = None
    tracker_jump_at_s: float | None = None
    tracker_jump_m: float = 0.01
    tracker_jump_s: float | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            what = "length >= 0 m" if f.name.endswith("_m") else "time >= 0 s"
            if not isinstance(value, int | float) or not value >= 0.0 or value == float("inf"):
                raise InvalidInputError(f"faults.{f.name} must be a finite {what}; got {value!r}")

    def not_reached(self, end_s: float) -> list[str]:
        """The faults scheduled after ``end_s`` [s], the run's end: ``faults.KEY = T`` each."""
        return [
            f"faults.{f.name} = {getattr(self, f.name):g}"
            for f in fields(self)
            if f.name.endswith("_at_s")
            and getattr(self, f.name) is not None
            and getattr(self, f.name) > end_s
        ]

    @property
    def any(self) -> bool:
        """Whether any fault is scheduled."""
        return any(
            getattr(self, f.name) is not None for f in fields(self) if f.name.endswith("_at_s")
        )


class FaultNotReachedWarning(UserWarning):
    """A fault was scheduled after the run had ended: it never fired."""


def warn_if_not_reached(faults: FaultSchedule, ends_s: Sequence[float]) -> None:
    """Say which injected faults runs ended before (a supervisor test that tested nothing).

    ``ends_s``: each run's end [s] (one: a run; several: a campaign's trials).
    """
    late = list(dict.fromkeys(k for end in ends_s for k in faults.not_reached(end)))
    if not late:
        return
    early = [end for end in ends_s if faults.not_reached(end)]
    when = (
        f"the run ended at {early[0]:.3f} s"
        if len(ends_s) == 1
        else f"{len(early)} of {len(ends_s)} trials ended before it (the shortest at "
        f"{min(early):.3f} s)"
    )
    warnings.warn(
        f"{', '.join(late)} s: {when}, before this fault was due, so it never fired; schedule "
        "it earlier (or slow the run down) to test it",
        FaultNotReachedWarning,
        stacklevel=3,
    )


def due(at_s: float | None, time_s: float) -> bool:
    """Whether a fault scheduled at ``at_s`` is active at ``time_s``."""
    return at_s is not None and time_s >= at_s
