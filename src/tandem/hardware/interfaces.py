"""The device interfaces. A simulated device and a real adapter implement the same Protocols.

Units are SI. Real adapters convert at their boundary (the UR reports radians; NDI trackers
report millimetres and quaternions; an EPOS reports encoder counts). Every reading carries a time
stamp on the runner's clock (host ``time.monotonic()`` for real devices, simulated time in the
simulator), so the supervisor can tell how old it is.

A device reports trouble by raising :class:`DeviceError`; ``stop()`` brings it to rest and never
raises, so it can be called on every exit path.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from tandem._validate import all_finite
from tandem.errors import TandemError
from tandem.kinematics.transforms import scipy_rotation

FloatArray = NDArray[np.float64]

#: The tracked tool on the CDM tip, as named in a :class:`TrackerFrame`.
TIP_TOOL = "tip"


class DeviceFault(Enum):
    """Why a device failed."""

    DISCONNECTED = "disconnected"
    PROTECTIVE_STOP = "protective_stop"
    EMERGENCY_STOP = "emergency_stop"
    DRIVE_FAULT = "drive_fault"
    COMMAND_REJECTED = "command_rejected"
    TIMEOUT = "timeout"
    CONFIGURATION = "configuration"


class DeviceError(TandemError):
    """A device could not do what was asked; ``device`` names it and ``fault`` says why."""

    def __init__(self, device: str, fault: DeviceFault, message: str) -> None:
        super().__init__(f"{device}: {fault.value}: {message}")
        self.device = device
        self.fault = fault


@dataclass(frozen=True)
class ArmReading:
    """One arm reading: ``q`` (6,) [rad], ``qd`` (6,) [rad/s], ``time_s`` [s]."""

    q: FloatArray
    qd: FloatArray
    time_s: float


@dataclass(frozen=True)
class CableReading:
    """One cable-actuator reading: the cable length [m] (motor encoder) at ``time_s`` [s]."""

    length_m: float
    time_s: float


@dataclass(frozen=True)
class ToolPose:
    """A tracked tool in the reference-body frame.

    Attributes:
        T_ref_tool: (4, 4) pose [m]; all NaN when the tool is not visible.
        quality: the tracker's RMS marker fit error [m]; NaN when not visible.

    """

    T_ref_tool: FloatArray
    quality: float

    @property
    def visible(self) -> bool:
        """Whether the tool was seen in this frame."""
        T = self.T_ref_tool
        return math.isfinite(T[0, 3]) and all_finite(T)

    @property
    def position_ref(self) -> FloatArray:
        """(3,) tool origin in the reference frame [m] (NaN when not visible)."""
        return self.T_ref_tool[:3, 3]

    def quaternion_wxyz(self) -> FloatArray:
        """(4,) orientation as a unit quaternion (w, x, y, z); NaN when not visible."""
        if not self.visible:
            return np.full(4, np.nan)
        x, y, z, w = scipy_rotation().from_matrix(self.T_ref_tool[:3, :3]).as_quat()
        return np.array([w, x, y, z])

    @classmethod
    def missing(cls) -> ToolPose:
        """A tool the tracker cannot see."""
        return cls(np.full((4, 4), np.nan), float("nan"))

    @classmethod
    def from_quaternion(
        cls, wxyz: FloatArray, position_m: FloatArray, quality: float = 0.0
    ) -> ToolPose:
        """A pose from a (possibly slightly un-normalised) quaternion and a position [m]."""
        w, x, y, z = (float(v) for v in wxyz)
        T = np.eye(4)
        T[:3, :3] = scipy_rotation().from_quat([x, y, z, w]).as_matrix()
        T[:3, 3] = position_m
        return cls(T, float(quality))


@dataclass(frozen=True)
class TrackerFrame:
    """One tracker frame: every tool's pose, the tracker's frame number and its time.

    ``frame`` increments with each new measurement (the NDI frame number); a frame number seen
    before carries no new data. ``time_s`` is when the frame was captured, on the runner clock.
    """

    tools: Mapping[str, ToolPose]
    frame: int
    time_s: float

    def tool(self, name: str) -> ToolPose:
        """The named tool (missing when the tracker does not report it)."""
        return self.tools.get(name) or ToolPose.missing()


@runtime_checkable
class ArmDevice(Protocol):
    """A velocity-commanded 6-joint arm (UR ``speedJ`` semantics: re-sent every period)."""

    name: str

    def read(self) -> ArmReading:
        """The latest joint reading."""
        ...

    def command_velocity(self, qd: FloatArray) -> None:
        """Joint velocities [rad/s] for the next period (zeros hold still)."""
        ...

    def stop(self) -> None:
        """Decelerate to rest and release the command interface; idempotent, never raises."""
        ...

    def close(self) -> None:
        """Disconnect."""
        ...


@runtime_checkable
class CableDevice(Protocol):
    """The CDM cable actuator (a position-commanded motor)."""

    name: str

    def read(self) -> CableReading:
        """The latest cable length reading."""
        ...

    def command_length(self, length_m: float) -> None:
        """New cable length target [m]."""
        ...

    def stop(self) -> None:
        """Halt the motor where it is; idempotent, never raises."""
        ...

    def close(self) -> None:
        """Disconnect."""
        ...


@runtime_checkable
class TrackerDevice(Protocol):
    """An optical tracker: tool poses in the reference-body frame."""

    name: str

    def read(self) -> TrackerFrame:
        """The newest frame available now."""
        ...

    def stop(self) -> None:
        """Stop tracking; idempotent, never raises."""
        ...

    def close(self) -> None:
        """Disconnect."""
        ...


@runtime_checkable
class Pacer(Protocol):
    """The control loop's clock: starts each tick and waits out its period.

    Real hardware paces on the host clock (or the UR's ``initPeriod``/``waitPeriod``); the
    simulator advances its physics by one period instead of waiting.
    """

    period_s: float

    def begin(self) -> float:
        """Start a tick; returns its time [s] on the runner clock."""
        ...

    def end(self) -> float:
        """Wait for the end of the period; returns how long the tick's work took [s]."""
        ...


__all__ = [
    "TIP_TOOL",
    "ArmDevice",
    "ArmReading",
    "CableDevice",
    "CableReading",
    "DeviceError",
    "DeviceFault",
    "Pacer",
    "ToolPose",
    "TrackerDevice",
    "TrackerFrame",
]
