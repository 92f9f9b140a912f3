"""The device interfaces. A simulated device and a real adapter implement the same Protocol.

Units are SI. Real adapters convert at their boundary (the UR reports radians; NDI trackers
report millimetres and quaternions; an EPOS reports encoder counts).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TrackerFrame:
    """One tracker frame: a tool position in the reference-body frame [m] (NaN = not visible).

    ``frame`` increments with each new measurement (NDI frame number); ``time_s`` is its
    capture time on the tracker's clock.
    """

    position_ref: FloatArray
    frame: int
    time_s: float

    @property
    def visible(self) -> bool:
        """Whether the tool was seen."""
        return bool(np.all(np.isfinite(self.position_ref)))


class ArmDevice(Protocol):
    """A velocity-commanded 6-joint arm (UR ``speedJ`` semantics: re-sent every period)."""

    def read_q(self) -> FloatArray:
        """(6,) measured joint angles [rad]."""
        ...

    def speed(self, qd: FloatArray) -> None:
        """Command joint velocities [rad/s] for the next control period (zeros = stop)."""
        ...


class CableDevice(Protocol):
    """The CDM cable actuator (profile-position motor)."""

    def read_length(self) -> float:
        """Measured cable length [m] (motor encoder)."""
        ...

    def move_to(self, length_m: float) -> None:
        """Set the cable length target [m]."""
        ...


class TrackerDevice(Protocol):
    """An optical tracker reporting the CDM-tip marker."""

    def latest(self) -> TrackerFrame:
        """The newest frame available now."""
        ...
