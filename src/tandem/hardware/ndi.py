"""NDI tracker adapter (Polaris, Vega, Aurora) over ``scikit-surgerynditracker``.

:class:`NDITrackerDevice` implements :class:`~tandem.hardware.interfaces.TrackerDevice`. It
converts at its boundary: the library reports millimetres, the adapter reports metres.

* **Poses.** The adapter asks the library for 4×4 matrices (``"use quaternions": False``). The
  ``[qw, qx, qy, qz, x, y, z]`` layout is parsed too, in case a ``tracker_factory`` asks for
  quaternions. Every tool except the reference is reported relative to the reference body,
  ``T_ref_tool = inv(T_tracker_ref) @ T_tracker_tool`` [m].
* **The reference tool itself** is reported under its own name, **in the tracker's (camera)
  frame**: its ``T_ref_tool`` field holds ``T_tracker_ref``. This shows whether the camera sees
  the reference body, and whether the camera or the table has moved.
* **Missing data.** A tool is reported as :meth:`ToolPose.missing` (NaN pose and quality) when
  the library reports it as missing (an all-NaN transform), when the reference is not visible,
  or when any of its numbers is not finite.
* **Frame number and time.** ``frame`` is the tracker's frame number (60 Hz on a Polaris). NDI
  advises using it rather than the host clock, so the library's host time stamps are ignored.
  ``time_s`` is ``clock()`` when this adapter *first* saw that frame number. A tracker that keeps
  returning the same number therefore produces frames whose age keeps growing, so the supervisor
  can tell that the tracker has frozen.
* **Smoothing.** With ``smoothing_buffer > 1`` the library averages over the buffer and skips NaN
  entries. A tool that has just gone out of view can then still report its recent mean pose for
  up to ``smoothing_buffer - 1`` frames. Keep the default of 1 for closed-loop control.

The library is imported only when a device is built without a ``tracker_factory``.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any, Protocol, TypeVar

import numpy as np

from tandem.errors import InvalidInputError
from tandem.hardware.interfaces import (
    DeviceError,
    DeviceFault,
    FloatArray,
    ToolPose,
    TrackerFrame,
)
from tandem.kinematics.transforms import scipy_rotation
from tandem.units import m_from_mm

_LOG = logging.getLogger(__name__)
_T = TypeVar("_T")

#: How to install the optional libraries that the real device adapters need.
INSTALL_HINT = "pip install 'tandem[hardware]'"


class NDIModel(Enum):
    """Which NDI tracker; the values are the library's ``"tracker type"`` strings."""

    POLARIS = "polaris"
    VEGA = "vega"
    AURORA = "aurora"


#: How far a tool pose's rotation may be from orthonormal (and its last row from 0 0 0 1): the
#: library's poses come from unit quaternions, rigid to float rounding.
RIGID_TOLERANCE = 1e-3
#: Models whose tools are defined by ROM files loaded from the host.
_ROM_MODELS = frozenset({NDIModel.POLARIS, NDIModel.VEGA})


class NDILibraryTracker(Protocol):
    """What the adapter needs from ``sksurgerynditracker.nditracker.NDITracker``."""

    def start_tracking(self) -> None:
        """Start tracking."""
        ...

    def stop_tracking(self) -> None:
        """Stop tracking."""
        ...

    def close(self) -> None:
        """Disconnect."""
        ...

    def get_frame(self) -> Sequence[Any]:
        """``(port_handles, time_stamps, frame_numbers, tracking, tracking_quality)``."""
        ...

    def get_tool_descriptions(self) -> Sequence[Any]:
        """``(port_handles, descriptions)``; for ROM tools a description is the ROM path."""
        ...


#: Builds a connected library tracker from the library's settings dict (keys contain spaces).
TrackerFactory = Callable[[dict[str, Any]], NDILibraryTracker]


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True, kw_only=True)
class NDISettings:
    """How to reach an NDI tracker and which tools it tracks.

    Construction checks that the settings fit together. :meth:`validate`, which the device
    calls, also checks the ROM files on disk.

    Attributes:
        model: which tracker.
        romfiles: one ROM file path per tool (Polaris and Vega). Leave empty for an Aurora,
            whose wired tools carry their own definitions.
        tool_names: one name per tool, in the order of ``romfiles``. For an Aurora, the wired
            tools in the order the tracker reports them. For example ``("reference", "tip")``.
        reference_tool: the name of the reference body. Every other tool is reported relative
            to it.
        serial_port: Polaris and Aurora: a device name (``"/dev/ttyUSB0"``), an index into the
            host's serial-port list, or None to probe the ports.
        ip_address: Vega only: the tracker's address.
        port: Vega only: the TCP port, 1–65535.
        smoothing_buffer: the number of frames the library averages over (1 = no averaging).

    """

    model: NDIModel = NDIModel.POLARIS
    romfiles: tuple[str, ...]
    tool_names: tuple[str, ...]
    reference_tool: str = "reference"
    serial_port: str | int | None = None
    ip_address: str | None = None
    port: int = 8765
    smoothing_buffer: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.model, NDIModel):
            allowed = ", ".join(f"NDIModel.{m.name}" for m in NDIModel)
            raise InvalidInputError(f"model must be one of {allowed}; got {self.model!r}")
        object.__setattr__(self, "romfiles", _romfile_tuple(self.romfiles))
        object.__setattr__(self, "tool_names", _name_tuple(self.tool_names))
        self._check_tools()
        self._check_connection()
        if not _is_int(self.smoothing_buffer) or self.smoothing_buffer < 1:
            raise InvalidInputError(
                f"smoothing_buffer must be an integer >= 1 (frames); got {self.smoothing_buffer!r}"
            )

    def _check_tools(self) -> None:
        names, roms = self.tool_names, self.romfiles
        if self.model in _ROM_MODELS and not roms:
            raise InvalidInputError(
                f"romfiles must list one ROM file per tool for {self.model.value}; got ()"
            )
        if self.model not in _ROM_MODELS and roms:
            raise InvalidInputError(
                f"romfiles must be empty for {self.model.value} (wired tools carry their own "
                f"definitions); got {roms!r}"
            )
        if not names:
            raise InvalidInputError("tool_names must name at least one tool; got ()")
        if roms and len(names) != len(roms):
            raise InvalidInputError(
                f"tool_names must give one name per ROM file ({len(roms)}: {roms!r}); "
                f"got {len(names)}: {names!r}"
            )
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise InvalidInputError(
                f"tool_names must be unique; {duplicates!r} repeat in {names!r}"
            )
        if self.reference_tool not in names:
            raise InvalidInputError(
                f"reference_tool must be one of tool_names {names!r}; got {self.reference_tool!r}"
            )

    def _check_connection(self) -> None:
        if self.model is NDIModel.VEGA:
            if not isinstance(self.ip_address, str) or not self.ip_address.strip():
                raise InvalidInputError(
                    f"ip_address must be the Vega's address (e.g. '169.254.10.10'); "
                    f"got {self.ip_address!r}"
                )
            if self.serial_port is not None:
                raise InvalidInputError(
                    f"serial_port must be None (left out) for vega, which uses ip_address; "
                    f"got {self.serial_port!r}"
                )
        elif self.ip_address is not None:
            raise InvalidInputError(
                f"ip_address must be None (left out) for {self.model.value}, a serial device "
                f'that uses serial_port (or set model = "vega"); got {self.ip_address!r}'
            )
        port = self.serial_port
        if port is not None and not (
            (isinstance(port, int) and not isinstance(port, bool) and port >= 0)
            or (isinstance(port, str) and port.strip())
        ):
            raise InvalidInputError(
                "serial_port must be None (probe), a device name such as '/dev/ttyUSB0' or "
                f"an index >= 0; got {port!r}"
            )
        if not _is_int(self.port) or not 1 <= self.port <= 65535:
            raise InvalidInputError(f"port must be an integer in 1–65535; got {self.port!r}")

    def validate(self) -> None:
        """Check that every ROM file exists and can be read.

        Raises:
            InvalidInputError: naming the ``romfiles`` entry, its tool and the path.

        """
        for index, (path, name) in enumerate(zip(self.romfiles, self.tool_names, strict=True)):
            where = f"romfiles[{index}] (tool {name!r}) = {path!r}"
            if not os.path.isfile(path):
                raise InvalidInputError(f"{where}: no such file; give the path of a .rom file")
            try:
                with open(path, "rb"):
                    pass
            except OSError as exc:
                raise InvalidInputError(f"{where}: cannot be read ({exc.strerror})") from exc


def _romfile_tuple(value: object) -> tuple[str, ...]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise InvalidInputError(f"romfiles must be a tuple of paths; got {value!r}")
    paths = tuple(os.fspath(p) if isinstance(p, os.PathLike) else p for p in value)
    for index, path in enumerate(paths):
        if not isinstance(path, str) or not path:
            raise InvalidInputError(f"romfiles[{index}] must be a non-empty path; got {path!r}")
    return paths


def _name_tuple(value: object) -> tuple[str, ...]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise InvalidInputError(f"tool_names must be a tuple of names; got {value!r}")
    names = tuple(value)
    for index, name in enumerate(names):
        if not isinstance(name, str) or not name:
            raise InvalidInputError(f"tool_names[{index}] must be a non-empty string; got {name!r}")
    return names


def library_settings(settings: NDISettings) -> dict[str, Any]:
    """The settings dict that ``NDITracker`` takes (its keys contain spaces).

    Args:
        settings: validated tandem settings.

    Returns:
        A new dict, with only the keys that matter for ``settings.model``.

    """
    out: dict[str, Any] = {"tracker type": settings.model.value}
    if settings.romfiles:
        out["romfiles"] = list(settings.romfiles)
    if settings.model is NDIModel.VEGA:
        out["ip address"] = settings.ip_address
        out["port"] = settings.port
    elif settings.serial_port is not None:
        out["serial port"] = settings.serial_port
    out["use quaternions"] = False
    out["smoothing buffer"] = settings.smoothing_buffer
    out["verbose"] = False
    return out


def _where(settings: NDISettings) -> str:
    """Where the adapter looked for the tracker, for error messages."""
    if settings.model is NDIModel.VEGA:
        return f"at {settings.ip_address}:{settings.port}"
    if settings.serial_port is None:
        return "on any serial port (probed; set serial_port to choose one)"
    if isinstance(settings.serial_port, int):
        return f"on serial port index {settings.serial_port}"
    return f"on serial port {settings.serial_port!r}"


class NDITrackerDevice:
    """An NDI tracker as a :class:`~tandem.hardware.interfaces.TrackerDevice`.

    The constructor connects and starts tracking. See the module docstring for units, frames,
    the reference tool and the time stamps.

    Args:
        settings: the tracker and its tools; ROM files are checked on disk first.
        tracker_factory: builds the library tracker from the library's settings dict. None
            imports ``sksurgerynditracker.nditracker.NDITracker``.
        clock: the runner clock [s], read when a new frame number is first seen.

    Raises:
        InvalidInputError: a ROM file is missing or unreadable.
        DeviceError: ``CONFIGURATION`` when the library is missing or refuses the settings,
            or when the tracker reports other tools than the settings name. ``DISCONNECTED``
            when no tracker answers.

    """

    name = "ndi"

    def __init__(
        self,
        settings: NDISettings,
        *,
        tracker_factory: TrackerFactory | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        settings.validate()
        self._settings = settings
        self._clock = clock
        self._last_frame: int | None = None
        self._last_frame_time_s = math.nan
        self._closed = False
        self._tracking = False
        factory = tracker_factory if tracker_factory is not None else _library_factory()
        config = library_settings(settings)
        self._tracker = self._call(lambda: factory(config), "connecting")
        try:
            self._check_tools()
            self._call(self._tracker.start_tracking, "starting tracking")
        except DeviceError:
            self.close()
            raise
        self._tracking = True

    def _call(self, action: Callable[[], _T], doing: str) -> _T:
        """Run a library call, turning its exceptions into :class:`DeviceError`."""
        model = self._settings.model.value
        try:
            return action()
        except FileNotFoundError as exc:  # an OSError, but a settings problem
            hint = (
                " (scikit-surgerynditracker runs the system's ping to find a Vega: install it, "
                "e.g. apt-get install iputils-ping)"
                if exc.filename == "ping"
                else ""
            )
            raise DeviceError(
                self.name, DeviceFault.CONFIGURATION, f"{doing}: {exc}{hint}"
            ) from exc
        except OSError as exc:
            message = f"{doing}: no NDI {model} answered {_where(self._settings)}: {exc}"
            raise DeviceError(self.name, DeviceFault.DISCONNECTED, message) from exc
        except (ValueError, KeyError) as exc:
            message = f"{doing}: the library refused the {model} settings: {exc}"
            raise DeviceError(self.name, DeviceFault.CONFIGURATION, message) from exc

    def _check_tools(self) -> None:
        """Check that the tracker lists the named tools first, in ROM order."""
        _, descriptions = self._call(self._tracker.get_tool_descriptions, "listing tools")
        names, roms = self._settings.tool_names, self._settings.romfiles
        if len(descriptions) < len(names):
            raise DeviceError(
                self.name,
                DeviceFault.CONFIGURATION,
                f"the tracker reports {len(descriptions)} tools {list(descriptions)!r}; "
                f"the settings name {len(names)}: {names!r}",
            )
        for index, (rom, got) in enumerate(zip(roms, descriptions, strict=False)):
            if str(got) != rom:
                raise DeviceError(
                    self.name,
                    DeviceFault.CONFIGURATION,
                    f"tool {index} ({names[index]!r}) is {got!r} on the tracker; expected {rom!r}",
                )

    def read(self) -> TrackerFrame:
        """The newest frame: every named tool, the frame number and when it was first seen.

        Returns:
            Tool poses [m], the tracker's frame number, and ``time_s`` [s] on ``clock``.

        Raises:
            DeviceError: ``DISCONNECTED`` when the device is closed, ``get_frame()`` raises,
                or its reply is malformed.

        """
        if self._closed:
            raise DeviceError(self.name, DeviceFault.DISCONNECTED, "read() after close()")
        try:
            reply = tuple(self._tracker.get_frame())
        except Exception as exc:
            raise DeviceError(
                self.name, DeviceFault.DISCONNECTED, f"get_frame() failed: {exc!r}"
            ) from exc
        frame_numbers, tracking, quality = self._unpack(reply)
        time_s = self._first_seen_time(self._newest_frame_number(frame_numbers))
        tools = self._tool_poses(tracking, quality)
        # The newest number seen, as its time: a replayed older frame is that frame again to
        # the controller and the log (which take a new number for a new measurement).
        assert self._last_frame is not None
        return TrackerFrame(tools=tools, frame=self._last_frame, time_s=time_s)

    def _malformed(self, what: str) -> DeviceError:
        return DeviceError(self.name, DeviceFault.DISCONNECTED, f"get_frame() returned {what}")

    def _as_float(self, value: Any, what: str) -> float:
        try:
            return float(value)
        except (TypeError, ValueError) as exc:
            raise self._malformed(f"a {what} that is not a number: {value!r}") from exc

    def _unpack(self, reply: tuple[Any, ...]) -> tuple[list[Any], list[Any], list[Any]]:
        """``(frame_numbers, tracking, quality)`` from a ``get_frame()`` reply, checked."""
        if len(reply) != 5:
            raise self._malformed(f"{len(reply)} items; expected 5")
        try:
            _, _, frame_numbers, tracking, quality = (list(item) for item in reply)
        except TypeError as exc:
            raise self._malformed(f"a non-list item ({exc})") from exc
        n = len(self._settings.tool_names)
        if min(len(frame_numbers), len(tracking), len(quality)) < n:
            raise self._malformed(f"fewer than the {n} tools named in the settings")
        return frame_numbers, tracking, quality

    def _newest_frame_number(self, frame_numbers: list[Any]) -> int:
        """The largest finite frame number (the library may return them as floats)."""
        values = [self._as_float(f, "frame number") for f in frame_numbers]
        finite = [f for f in values if math.isfinite(f)]
        if not finite:
            raise self._malformed(f"no finite frame number: {frame_numbers!r}")
        return round(max(finite))

    def _first_seen_time(self, frame: int) -> float:
        """``clock()`` at the first read that returned ``frame`` [s], or a higher number.

        Only a frame number above every one seen is new: a tracker that replays older frames
        (160, 161, 160, ...) or restarts its count gives data as old as the newest it gave,
        which the supervisor stops on once older than ``tracker_max_age_s``.
        """
        if self._last_frame is None or frame > self._last_frame:
            self._last_frame = frame
            self._last_frame_time_s = float(self._clock())
        return self._last_frame_time_s

    def _tool_poses(self, tracking: list[Any], quality: list[Any]) -> dict[str, ToolPose]:
        """Each named tool relative to the reference; the reference in the tracker frame."""
        names = self._settings.tool_names
        in_tracker = {
            name: self._pose_in_tracker(tracking[i], quality[i]) for i, name in enumerate(names)
        }
        ref = in_tracker[self._settings.reference_tool]
        tools: dict[str, ToolPose] = {}
        for name, pose in in_tracker.items():
            if name == self._settings.reference_tool:
                tools[name] = pose
            elif pose.visible and ref.visible:
                tools[name] = _relative_to(ref, pose)
            else:
                tools[name] = ToolPose.missing()
        return tools

    def _pose_in_tracker(self, entry: Any, quality_mm: Any) -> ToolPose:
        """One tool in the tracker frame [m]; missing when any number is not finite."""
        try:
            arr = np.asarray(entry, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise self._malformed(f"a tracking entry that is not numeric: {entry!r}") from exc
        if arr.shape == (4, 4):
            T = arr.copy()
        elif arr.size == 7:
            T = _matrix_from_quaternion_row(arr.reshape(7))
        else:
            raise self._malformed(f"a tracking entry of shape {arr.shape}; expected (4, 4) or 7")
        quality_m = float(m_from_mm(self._as_float(quality_mm, "tracking quality")))
        if not (np.all(np.isfinite(T)) and math.isfinite(quality_m)):
            return ToolPose.missing()
        if not _rigid(T.tolist()):  # (an all-zero pose broke the reference's inverse mid-run)
            raise self._malformed(
                f"a tool pose that is not a rigid transform (rotation not orthonormal, or last "
                f"row not 0 0 0 1): {T.tolist()}"
            )
        T[:3, 3] = m_from_mm(T[:3, 3])
        T.flags.writeable = False
        return ToolPose(T, quality_m)

    def stop(self) -> None:
        """Stop tracking; idempotent, never raises (a library error is logged)."""
        if not self._tracking:
            return
        self._tracking = False
        try:
            self._tracker.stop_tracking()
        except Exception:  # stop() must never raise
            _LOG.warning("ndi: stop_tracking() failed", exc_info=True)

    def close(self) -> None:
        """Stop tracking and disconnect; idempotent, never raises (a library error is logged)."""
        if self._closed:
            return
        self.stop()
        self._closed = True
        try:
            self._tracker.close()
        except Exception:  # close() runs on every exit path
            _LOG.warning("ndi: close() failed", exc_info=True)


def _matrix_from_quaternion_row(row: FloatArray) -> FloatArray:
    """(4, 4) from ``[qw, qx, qy, qz, x, y, z]`` (translation unchanged); NaN when invalid."""
    T = np.full((4, 4), np.nan)
    if not np.all(np.isfinite(row)) or not np.any(row[:4]):
        return T
    qw, qx, qy, qz = row[:4]
    T[:3, :3] = scipy_rotation().from_quat([qx, qy, qz, qw]).as_matrix()
    T[:3, 3] = row[4:7]
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


def _rigid(T: list[list[float]]) -> bool:
    """Whether the (4, 4) ``T`` is a rigid transform to :data:`RIGID_TOLERANCE`.

    Plain floats: numpy's small-array calls cost ten times as much, on every read of every tool.
    """
    tol = RIGID_TOLERANCE
    r0, r1, r2, last = T[0][:3], T[1][:3], T[2][:3], T[3]
    if abs(last[0]) > tol or abs(last[1]) > tol or abs(last[2]) > tol or abs(last[3] - 1.0) > tol:
        return False
    for a, b, want in ((r0, r0, 1.0), (r1, r1, 1.0), (r2, r2, 1.0), (r0, r1, 0.0), (r0, r2, 0.0)):
        if abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] - want) > tol:
            return False
    if abs(r1[0] * r2[0] + r1[1] * r2[1] + r1[2] * r2[2]) > tol:
        return False
    # Rows orthonormal: the determinant is +1 (a rotation) or -1 (a reflection).
    det = (
        r0[0] * (r1[1] * r2[2] - r1[2] * r2[1])
        - r0[1] * (r1[0] * r2[2] - r1[2] * r2[0])
        + r0[2] * (r1[0] * r2[1] - r1[1] * r2[0])
    )
    return det > 0.0


def _relative_to(ref: ToolPose, tool: ToolPose) -> ToolPose:
    """``T_ref_tool = inv(T_tracker_ref) @ T_tracker_tool``; its quality the larger fit error.

    The relative pose is as poor as the worse fit of the two (a soiled reference body spoils
    every tool's pose in its frame).
    """
    T: FloatArray = np.linalg.solve(ref.T_ref_tool, tool.T_ref_tool).astype(np.float64)
    T[3] = [0.0, 0.0, 0.0, 1.0]
    T.flags.writeable = False
    return ToolPose(T, max(ref.quality, tool.quality))


def require_library() -> None:
    """Import scikit-surgerynditracker now (before any device connects), or say how to install it."""
    _library_factory()


def _library_factory() -> TrackerFactory:
    """``NDITracker`` from scikit-surgerynditracker, imported only now."""
    try:
        from sksurgerynditracker.nditracker import NDITracker
    except ImportError as exc:
        raise DeviceError(
            NDITrackerDevice.name,
            DeviceFault.CONFIGURATION,
            f"the NDI tracker needs scikit-surgerynditracker ({exc}); {INSTALL_HINT}",
        ) from exc
    factory: TrackerFactory = NDITracker
    return factory


__all__ = [
    "INSTALL_HINT",
    "NDILibraryTracker",
    "NDIModel",
    "NDISettings",
    "NDITrackerDevice",
    "TrackerFactory",
    "library_settings",
    "require_library",
]
