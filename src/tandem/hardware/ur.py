"""Universal Robots arm over RTDE (the ``ur-rtde`` library), as an :class:`ArmDevice`.

The UR reports and takes SI units (rad, rad/s), so only types change at this boundary: lists of
floats for the library, ``(6,)`` float64 arrays inside tandem.

ur_rtde does not raise on a protective or emergency stop: ``speedJ`` prints "RTDE control script
is not running!" and returns False. :class:`URArm` checks every return value, polls the stop flags
and raises :class:`DeviceError` with the matching :class:`DeviceFault`. The first error latches:
every later command raises again without talking to the robot.

Example:
    >>> with URArm(URSettings(host="192.168.1.10")) as arm:  # doctest: +SKIP
    ...     pacer = arm.pacer()
    ...     pacer.begin()
    ...     arm.command_velocity(np.zeros(6))
    ...     pacer.end()

"""

from __future__ import annotations

import importlib
import logging
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from enum import Enum, IntEnum
from types import TracebackType
from typing import Any, Protocol, TypeVar

import numpy as np
import numpy.typing as npt

from tandem._validate import as_vector, positive
from tandem.errors import InvalidInputError, TandemError
from tandem.hardware.interfaces import ArmReading, DeviceError, DeviceFault, FloatArray

_log = logging.getLogger(__name__)
_T = TypeVar("_T")

NAME = "ur"
#: ur_rtde's hard limits (``rtde_control_interface.h``).
UR_JOINT_SPEED_MAX_RAD_S = 3.14
UR_JOINT_ACCELERATION_MAX_RAD_S2 = 40.0
#: The watchdog's default rate [Hz]: no command for 50 ms stops the arm.
DEFAULT_WATCHDOG_HZ = 20.0
_INSTALL_HINT = "install it with pip install 'tandem[hardware]'"
#: The controller's RTDE port, and how long the probe before ur_rtde's connection waits [s].
RTDE_PORT = 30004
PROBE_TIMEOUT_S = 3.0
#: The arm's data are stale when the controller's timestamp has not moved for this long [s]
#: (at least, and at least five control periods): a stalled RTDE stream keeps the socket up.
STALE_DATA_S = 0.05
#: RTDE's "request protocol version" package (size 5, type 'V', version 2), and its reply's type.
_RTDE_VERSION_REQUEST = struct.pack(">HBH", 5, ord("V"), 2)
_RTDE_VERSION_REPLY = ord("V")


class URSeries(Enum):
    """The controller generation, which fixes the highest RTDE rate."""

    CB3 = "cb3"
    E_SERIES = "e_series"

    @property
    def rate_hz(self) -> float:
        """The controller's RTDE rate [Hz]: 125 for CB3, 500 for e-Series."""
        return 125.0 if self is URSeries.CB3 else 500.0


class RobotMode(IntEnum):
    """``getRobotMode()`` values of the UR controller."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


_MODE_ADVICE = {
    RobotMode.NO_CONTROLLER: "start the controller and wait for PolyScope",
    RobotMode.DISCONNECTED: "the arm is not connected to the controller; check the arm cable",
    RobotMode.CONFIRM_SAFETY: "confirm the safety configuration on the teach pendant",
    RobotMode.BOOTING: "wait until the controller has booted",
    RobotMode.POWER_OFF: "power the arm on and release the brakes on the teach pendant",
    RobotMode.POWER_ON: "release the brakes on the teach pendant",
    RobotMode.IDLE: "release the brakes on the teach pendant",
    RobotMode.BACKDRIVE: "leave backdrive mode and release the brakes on the teach pendant",
    RobotMode.UPDATING_FIRMWARE: "wait until the firmware update has finished",
}


def _mode_message(mode: int) -> str:
    """What is wrong with a robot mode other than RUNNING, and what the user must do."""
    try:
        known = RobotMode(mode)
    except ValueError:
        return f"the robot mode is {mode} (unknown), not RUNNING (7); check the teach pendant"
    return f"the robot mode is {known.name} ({mode}), not RUNNING (7): {_MODE_ADVICE[known]}"


#: The slowest watchdog accepted [Hz]: the arm stops within a second of the last command.
MIN_WATCHDOG_HZ = 1.0


def _bounded(name: str, value: float, high: float, unit: str) -> float:
    """``value`` if it is finite and in (0, ``high``]; else an error naming ``name``."""
    v = positive(name, value)
    if v > high:
        raise InvalidInputError(f"{name} must be in (0, {high:g}] {unit}; got {value!r}")
    return v


@dataclass(frozen=True)
class URSettings:
    """How to reach and drive the UR.

    Attributes:
        host: the controller's IP address or host name.
        series: the controller generation; it sets the highest rate.
        frequency_hz: control and RTDE rate [Hz], in (0, series rate]; None uses the series' rate.
        acceleration_rad_s2: ``speedJ`` acceleration of the leading joint [rad/s²], at most 40.
        max_speed_rad_s: joint speeds above this are refused, not clipped [rad/s], at most 3.14.
        check_robot_mode: refuse to connect unless the robot mode is RUNNING (7). The stop flags
            are checked either way.
        watchdog_hz: ur_rtde's watchdog, armed at the first command: the control script stops
            the arm when no command arrives for ``1 / watchdog_hz`` s (a stalled host must not
            leave the last velocity in force); at most half the control rate. None (default):
            20 Hz, or half the rate below 40 Hz; 0: off.

    Raises:
        InvalidInputError: a field is outside what is allowed; the message names it.

    """

    host: str
    series: URSeries = URSeries.CB3
    frequency_hz: float | None = None
    acceleration_rad_s2: float = 0.5
    max_speed_rad_s: float = 3.14
    check_robot_mode: bool = True
    watchdog_hz: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host.strip():
            raise InvalidInputError(
                f"host must be a non-empty IP address or name; got {self.host!r}"
            )
        if not isinstance(self.series, URSeries):
            known = ", ".join(f"URSeries.{s.name}" for s in URSeries)
            raise InvalidInputError(f"series must be one of {known}; got {self.series!r}")
        if self.frequency_hz is not None:
            rate_hz = self.series.rate_hz
            _bounded("frequency_hz", self.frequency_hz, rate_hz, f"Hz for {self.series.name}")
        accel_max = UR_JOINT_ACCELERATION_MAX_RAD_S2
        _bounded("acceleration_rad_s2", self.acceleration_rad_s2, accel_max, "rad/s²")
        _bounded("max_speed_rad_s", self.max_speed_rad_s, UR_JOINT_SPEED_MAX_RAD_S, "rad/s")
        if self.watchdog_hz is not None and self.watchdog_hz != 0:
            # Below half the rate: one late tick must not trip it.
            _bounded("watchdog_hz", self.watchdog_hz, self.rate_hz / 2, "Hz (half the rate)")
            if self.watchdog_hz < MIN_WATCHDOG_HZ:
                raise InvalidInputError(
                    f"watchdog_hz must be at least {MIN_WATCHDOG_HZ:g} Hz (a stalled host may "
                    f"leave the arm moving 1 / watchdog_hz s), or 0 to switch it off; got "
                    f"{self.watchdog_hz!r}"
                )

    @property
    def rate_hz(self) -> float:
        """The control rate in use [Hz]."""
        return self.series.rate_hz if self.frequency_hz is None else float(self.frequency_hz)

    @property
    def period_s(self) -> float:
        """One control period [s]."""
        return 1.0 / self.rate_hz

    @property
    def watchdog_rate_hz(self) -> float | None:
        """The watchdog's minimum command rate in use [Hz]; None when it is off."""
        if self.watchdog_hz is None:
            return min(DEFAULT_WATCHDOG_HZ, self.rate_hz / 2)
        return None if self.watchdog_hz == 0 else float(self.watchdog_hz)


class RTDEControl(Protocol):
    """What :class:`URArm` uses of ``rtde_control.RTDEControlInterface``."""

    def speedJ(self, qd: list[float], acceleration: float, time: float, /) -> bool:
        """Joint speeds [rad/s]; False when the control script is not running."""

    def speedStop(self) -> bool:
        """Decelerate to rest; False when the control script is not running."""

    def setWatchdog(self, min_frequency: float, /) -> bool:
        """Stop the control when no input update arrives at ``min_frequency`` [Hz]."""

    def kickWatchdog(self) -> bool:
        """An input update for the watchdog."""

    def stopScript(self) -> None:
        """End the control script on the controller."""

    def reuploadScript(self) -> bool:
        """Upload the control script again."""

    def initPeriod(self) -> timedelta:
        """The start of a period on the library's steady clock."""

    def waitPeriod(self, t_cycle_start: timedelta, /) -> None:
        """Sleep out the rest of the period begun at ``t_cycle_start``."""

    def disconnect(self) -> None:
        """Close the connection."""


class RTDEReceive(Protocol):
    """What :class:`URArm` uses of ``rtde_receive.RTDEReceiveInterface``."""

    def getActualQ(self) -> list[float]:
        """Joint positions [rad]."""

    def getActualQd(self) -> list[float]:
        """Joint velocities [rad/s]."""

    def getRobotMode(self) -> int:
        """The robot mode (7 = RUNNING)."""

    def isProtectiveStopped(self) -> bool:
        """Whether the arm is in a protective stop."""

    def isEmergencyStopped(self) -> bool:
        """Whether the arm is emergency-stopped."""

    def isConnected(self) -> bool:
        """Whether the RTDE connection is up."""

    def getTimestamp(self) -> float:
        """The controller's time of the data [s] (since it started)."""

    def disconnect(self) -> None:
        """Close the connection."""


class Dashboard(Protocol):
    """What :class:`URArm` uses of ``dashboard_client.DashboardClient``."""

    def connect(self) -> None:
        """Connect to the dashboard server (port 29999)."""

    def isConnected(self) -> bool:
        """Whether the dashboard connection is up."""

    def unlockProtectiveStop(self) -> None:
        """Unlock a protective stop; RuntimeError when the controller refuses."""

    def disconnect(self) -> None:
        """Close the connection."""


def _load(module: str) -> Any:
    """Import a ur-rtde module, or say how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        message = f"the ur-rtde library is not available ({exc}); {_INSTALL_HINT}"
        raise DeviceError(NAME, DeviceFault.CONFIGURATION, message) from exc


def require_library() -> None:
    """Import ur-rtde's modules now (before any device connects), or say how to install them."""
    _load("rtde_receive")
    _load("rtde_control")


def _connect(host: str, factory: Callable[[], _T]) -> _T:
    """Call a ur-rtde constructor, turning its RuntimeError into a DeviceError."""
    try:
        return factory()
    except RuntimeError as exc:
        fault, advice = DeviceFault.DISCONNECTED, ""
        if "remote control" in str(exc).lower():
            fault, advice = (
                DeviceFault.CONFIGURATION,
                "; switch the teach pendant to Remote Control",
            )
        message = f"cannot reach the UR controller at {host}: {exc}{advice}"
        raise DeviceError(NAME, fault, message) from exc


def probe_rtde(host: str, port: int = RTDE_PORT, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """Check that ``host:port`` answers RTDE's protocol request within ``timeout_s``.

    ur_rtde's constructors wait without a deadline for a host that accepts the connection but
    does not speak RTDE (another machine at that address, a port forwarded elsewhere): the run
    would hang before anything moved. This asks the protocol version and closes; any RTDE reply
    (accepted or not: ur_rtde negotiates its own) passes.

    Raises:
        DeviceError: DISCONNECTED, naming the host and what it did.

    """
    where = f"{host}:{port}"
    reply = b""
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as sock:
            sock.sendall(_RTDE_VERSION_REQUEST)
            deadline = time.monotonic() + timeout_s
            while len(reply) < 4:
                sock.settimeout(max(deadline - time.monotonic(), 1e-3))
                try:
                    chunk = sock.recv(4 - len(reply))
                except TimeoutError:
                    break
                if not chunk:
                    break
                reply += chunk
    except OSError as exc:  # (refused, unreachable, a name that does not resolve, a timeout)
        message = f"cannot reach the UR controller at {where}: {exc.strerror or exc}"
        raise DeviceError(NAME, DeviceFault.DISCONNECTED, message) from exc
    if len(reply) < 4:
        what = "sent nothing back" if not reply else f"sent {len(reply)} byte(s) and stopped"
        message = (
            f"the host at {where} accepted the connection but {what} within {timeout_s:g} s of "
            "RTDE's protocol request: is devices.arm.host a UR controller, and is it booted?"
        )
        raise DeviceError(NAME, DeviceFault.DISCONNECTED, message)
    size, kind = struct.unpack(">HB", reply[:3])
    if kind != _RTDE_VERSION_REPLY or size != 4:
        message = (
            f"the host at {where} does not speak RTDE (its reply to the protocol request begins "
            f"{reply.hex()}): is devices.arm.host a UR controller?"
        )
        raise DeviceError(NAME, DeviceFault.DISCONNECTED, message)


def _quietly(what: str, call: Callable[[], object]) -> None:
    """Call ``call`` and log whatever it raises, so a stop path always finishes."""
    try:
        call()
    except Exception:  # stop() must never raise, whatever the library does
        _log.warning("ur: %s raised while stopping", what, exc_info=True)


class _Phase(Enum):
    READY = "ready"
    STOPPED = "stopped"
    CLOSED = "closed"


class URPacer:
    """A :class:`Pacer` on ur_rtde's ``initPeriod``/``waitPeriod``.

    Args:
        control: the control interface whose clock paces the loop.
        period_s: one period [s]; the rate the interface was opened with.

    """

    def __init__(self, control: RTDEControl, period_s: float) -> None:
        self._control = control
        self.period_s = positive("period_s", period_s)
        self._cycle_start: timedelta | None = None
        self._begin_s = 0.0

    def begin(self) -> float:
        """Start a tick; returns its start on the host ``time.monotonic()`` clock [s].

        Raises:
            DeviceError: DISCONNECTED, the library failed (as :meth:`URArm._ask` maps it).

        """
        self._cycle_start = _paced(self._control.initPeriod)
        self._begin_s = time.monotonic()
        return self._begin_s

    def end(self) -> float:
        """Wait out the period; returns how long the tick's work took before the wait [s]."""
        if self._cycle_start is None:
            raise TandemError("URPacer.end() called before begin()")
        work_s = time.monotonic() - self._begin_s
        start = self._cycle_start
        _paced(lambda: self._control.waitPeriod(start))
        self._cycle_start = None
        return work_s


def _paced(call: Callable[[], _T]) -> _T:
    try:
        return call()
    except (RuntimeError, OSError) as exc:
        raise DeviceError(
            NAME, DeviceFault.DISCONNECTED, f"the UR's period clock failed: {exc}"
        ) from exc


class URArm:
    """A UR arm streamed with ``speedJ`` over RTDE; implements :class:`ArmDevice`.

    Connecting checks, before the control interface uploads its script, that the arm is neither
    emergency- nor protective-stopped and (with ``check_robot_mode``) that it is RUNNING.

    Args:
        settings: host, rate and limits.
        control: an ``RTDEControlInterface``; None opens one to ``settings.host``.
        receive: an ``RTDEReceiveInterface``; None opens one.
        dashboard: a ``DashboardClient`` for :meth:`unlock_protective_stop`; None makes one then.

    Raises:
        DeviceError: CONFIGURATION when ur-rtde is missing or the arm is not RUNNING;
            DISCONNECTED when no controller answers; EMERGENCY_STOP or PROTECTIVE_STOP when the
            arm is stopped. An interface this constructor opened is disconnected again.

    """

    name: str = NAME

    def __init__(
        self,
        settings: URSettings,
        *,
        control: RTDEControl | None = None,
        receive: RTDEReceive | None = None,
        dashboard: Dashboard | None = None,
    ) -> None:
        self.settings = settings
        self._dashboard = dashboard
        self._latched: DeviceError | None = None
        self._phase = _Phase.READY
        self._watchdog_armed = False
        self._stamp: tuple[float, float] | None = None  # (controller's timestamp, host time seen)
        opened = receive is None
        if receive is None:
            receive = self._open("rtde_receive", "RTDEReceiveInterface", probe=True)
        self._receive: RTDEReceive = receive
        try:
            self._check_ready()
            if control is None:
                control = self._open("rtde_control", "RTDEControlInterface")
        except DeviceError:
            if opened:
                _quietly("receive.disconnect", receive.disconnect)
            raise
        self._control: RTDEControl = control

    @property
    def period_s(self) -> float:
        """One control period [s]."""
        return self.settings.period_s

    def read(self) -> ArmReading:
        """The latest joint reading: ``q`` [rad], ``qd`` [rad/s], host monotonic time [s].

        Raises:
            DeviceError: DISCONNECTED (lost link, malformed data, after close), EMERGENCY_STOP
                or PROTECTIVE_STOP, from the flags polled before reading.

        """
        if self._phase is _Phase.CLOSED:
            raise DeviceError(NAME, DeviceFault.DISCONNECTED, "read() after close()")
        self._check_safety()
        q = self._joints("getActualQ", self._receive.getActualQ)
        qd = self._joints("getActualQd", self._receive.getActualQd)
        now = time.monotonic()
        self._check_fresh(self._ask(self._receive.getTimestamp), now)
        return ArmReading(q=q, qd=qd, time_s=now)

    def _check_fresh(self, stamp: float, now: float) -> None:
        """Raise DISCONNECTED when the controller's timestamp has stood still too long.

        A stalled RTDE stream (a controller that hangs, a link that stops forwarding) can keep
        the socket up and the last data readable: the same joints every tick, as if the arm stood
        still while it moves.
        """
        seen = self._stamp
        if seen is None or stamp != seen[0]:
            self._stamp = (stamp, now)
            return
        limit = max(STALE_DATA_S, 5.0 * self.settings.period_s)
        if now - seen[1] > limit:
            self._raise(
                DeviceFault.DISCONNECTED,
                f"the UR controller's data stopped: its timestamp has stayed at {stamp:.3f} s for "
                f"{(now - seen[1]) * 1e3:.0f} ms (at most {limit * 1e3:.0f} ms); the RTDE stream "
                f"from {self.settings.host} has stalled",
            )

    def command_velocity(self, qd: npt.ArrayLike) -> None:
        """Send joint velocities for the next period with ``speedJ``.

        Args:
            qd: (6,) joint velocities [rad/s], each at most ``max_speed_rad_s`` in magnitude.

        Raises:
            InvalidInputError: ``qd`` has the wrong shape, is not finite or too fast; the arm is
                decelerated (``speedStop``) and later commands are refused.
            DeviceError: the robot refused (the fault its stop flags give, else
                COMMAND_REJECTED), or an earlier error, ``stop()`` or ``close()`` ended commanding.

        """
        self._refuse_if_not_ready()
        try:
            qd_rad_s = self._checked_velocity(qd)
        except InvalidInputError as exc:
            self._latch(DeviceError(NAME, DeviceFault.COMMAND_REJECTED, f"refused: {exc}"))
            _quietly("speedStop", self._control.speedStop)
            raise
        accel, dt = self.settings.acceleration_rad_s2, self.settings.period_s
        self._kick_watchdog()
        try:
            accepted = self._control.speedJ(qd_rad_s.tolist(), accel, dt)
        except (RuntimeError, ValueError) as exc:
            raise self._rejection(f"speedJ raised {exc!r}") from exc
        if not accepted:
            raise self._rejection("speedJ returned False (the control script is not running)")

    def stop(self) -> None:
        """Decelerate (``speedStop``), then end the control script (``stopScript``).

        Never raises. Safe to call twice, after an error, and after :meth:`close` (where it does
        nothing: ur_rtde must not be called once disconnected). Later commands are refused.
        """
        if self._phase is _Phase.CLOSED:
            return
        _quietly("speedStop", self._control.speedStop)
        _quietly("stopScript", self._control.stopScript)
        self._phase = _Phase.STOPPED

    def close(self) -> None:
        """Stop, then disconnect the control, receive and dashboard interfaces; never raises."""
        if self._phase is _Phase.CLOSED:
            return
        self.stop()
        _quietly("control.disconnect", self._control.disconnect)
        _quietly("receive.disconnect", self._receive.disconnect)
        if self._dashboard is not None:
            _quietly("dashboard.disconnect", self._dashboard.disconnect)
        self._phase = _Phase.CLOSED

    def pacer(self) -> URPacer:
        """A pacer on the control interface's clock, with this arm's period."""
        return URPacer(self._control, self.period_s)

    def unlock_protective_stop(self) -> None:
        """Unlock a protective stop from the dashboard server, then re-upload the control script.

        Clear the cause first (a collision, a joint or safety limit): unlocking does not, and UR
        refuses to unlock until about 5 s after the stop. On success the latched error is cleared
        and commands are accepted again. Without a protective stop, only the script is
        re-uploaded (this also resumes after :meth:`stop`).

        Raises:
            DeviceError: PROTECTIVE_STOP when the controller refused to unlock; COMMAND_REJECTED
                when the script could not be re-uploaded; DISCONNECTED after close; whatever
                fault the arm still reports afterwards.

        """
        if self._phase is _Phase.CLOSED:
            raise DeviceError(NAME, DeviceFault.DISCONNECTED, "unlock after close()")
        if self._ask(self._receive.isProtectiveStopped):
            self._unlock_from_dashboard()
        if not self._ask(self._control.reuploadScript):
            message = "could not re-upload the RTDE control script; check the teach pendant"
            raise DeviceError(NAME, DeviceFault.COMMAND_REJECTED, message)
        self._latched = None  # handled; _check_ready latches again if the arm is still not ready
        self._watchdog_armed = False  # a new script: armed again at its first command
        self._check_ready()
        self._phase = _Phase.READY

    def __enter__(self) -> URArm:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _open(self, module_name: str, class_name: str, *, probe: bool = False) -> Any:
        """Open a ur_rtde interface to the settings' host at the settings' rate.

        ``probe``: first check, with a deadline, that the host answers RTDE (:func:`probe_rtde`).
        """
        cls = getattr(_load(module_name), class_name)
        host, rate_hz = self.settings.host, self.settings.rate_hz
        if probe:
            probe_rtde(host)
        return _connect(host, lambda: cls(host, rate_hz))

    def _latch(self, error: DeviceError) -> DeviceError:
        """Remember the first error, so later commands are refused; returns ``error``."""
        if self._latched is None:
            self._latched = error
        return error

    def _raise(self, fault: DeviceFault, message: str) -> None:
        """Latch and raise a DeviceError."""
        raise self._latch(DeviceError(NAME, fault, message))

    def _ask(self, call: Callable[[], _T]) -> _T:
        """Call the library; its RuntimeError or OSError means the controller is gone (DISCONNECTED).

        (A socket's ConnectionResetError or TimeoutError comes through as an OSError.)
        """
        try:
            return call()
        except (RuntimeError, OSError) as exc:
            message = f"lost the UR controller at {self.settings.host}: {exc}"
            raise self._latch(DeviceError(NAME, DeviceFault.DISCONNECTED, message)) from exc

    def _check_safety(self) -> None:
        """Raise the matching DeviceError when disconnected, emergency- or protective-stopped."""
        if not self._ask(self._receive.isConnected):
            host = self.settings.host
            self._raise(DeviceFault.DISCONNECTED, f"lost the RTDE connection to {host}")
        if self._ask(self._receive.isEmergencyStopped):
            self._raise(
                DeviceFault.EMERGENCY_STOP,
                "the arm is emergency-stopped; release the emergency-stop button, then power on "
                "and release the brakes on the teach pendant",
            )
        if self._ask(self._receive.isProtectiveStopped):
            self._raise(
                DeviceFault.PROTECTIVE_STOP,
                "the arm is in a protective stop; clear its cause, then unlock the protective "
                "stop on the teach pendant or with URArm.unlock_protective_stop()",
            )

    def _check_ready(self) -> None:
        """Raise unless connected, not stopped and (when checked) in robot mode RUNNING."""
        self._check_safety()
        if self.settings.check_robot_mode:
            mode = int(self._ask(self._receive.getRobotMode))
            if mode != RobotMode.RUNNING:
                self._raise(DeviceFault.CONFIGURATION, _mode_message(mode))

    def _refuse_if_not_ready(self) -> None:
        """Raise, without talking to the robot, once an error, stop() or close() ended commanding."""
        if self._latched is not None:
            message = f"not sent; an earlier error ended commanding ({self._latched})"
            raise DeviceError(NAME, self._latched.fault, message)
        if self._phase is _Phase.STOPPED:
            message = "not sent; stop() ended the control script (unlock_protective_stop resumes)"
            raise DeviceError(NAME, DeviceFault.COMMAND_REJECTED, message)
        if self._phase is _Phase.CLOSED:
            raise DeviceError(NAME, DeviceFault.DISCONNECTED, "not sent; the arm is closed")

    def _checked_velocity(self, qd: npt.ArrayLike) -> FloatArray:
        """``qd`` as a finite (6,) array within ``max_speed_rad_s`` [rad/s], or InvalidInputError."""
        v = as_vector("qd", qd, 6)
        limit = self.settings.max_speed_rad_s
        too_fast = np.abs(v) > limit
        if np.any(too_fast):
            raise InvalidInputError(
                f"qd must be at most {limit:g} rad/s per joint (max_speed_rad_s); joints "
                f"{np.flatnonzero(too_fast).tolist()} ask for {v[too_fast].tolist()} rad/s"
            )
        return v

    def _kick_watchdog(self) -> None:
        """Arm the watchdog at the first command after the script started, then kick it."""
        hz = self.settings.watchdog_rate_hz
        if hz is None:
            return
        try:
            if not self._watchdog_armed:
                if not self._control.setWatchdog(hz):
                    raise self._rejection("setWatchdog returned False")
                self._watchdog_armed = True
            kicked = self._control.kickWatchdog()
        except (RuntimeError, ValueError) as exc:
            raise self._rejection(f"the watchdog call raised {exc!r}") from exc
        if not kicked:
            raise self._rejection("kickWatchdog returned False")

    def _rejection(self, what: str) -> DeviceError:
        """The error for a refused command: the stop flag that explains it, else COMMAND_REJECTED."""
        self._check_safety()
        message = f"{what}, yet no stop is reported; check the teach pendant"
        return self._latch(DeviceError(NAME, DeviceFault.COMMAND_REJECTED, message))

    def _joints(self, what: str, getter: Callable[[], list[float]]) -> FloatArray:
        """A finite (6,) float array from a ur_rtde getter, or DISCONNECTED."""
        values = self._ask(getter)
        try:
            arr = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError):
            arr = np.full(0, np.nan)
        if arr.shape != (6,) or not np.all(np.isfinite(arr)):
            self._raise(
                DeviceFault.DISCONNECTED,
                f"{what} returned {values!r}, not 6 finite values; the RTDE data are not valid",
            )
        return arr

    def _unlock_from_dashboard(self) -> None:
        """Connect to the dashboard server and unlock the protective stop."""
        if self._dashboard is None:
            module = _load("dashboard_client")
            self._dashboard = module.DashboardClient(self.settings.host)
        dashboard = self._dashboard
        try:
            if not dashboard.isConnected():
                dashboard.connect()
            dashboard.unlockProtectiveStop()
        except RuntimeError as exc:
            raise DeviceError(
                NAME,
                DeviceFault.PROTECTIVE_STOP,
                f"the controller did not unlock the protective stop ({exc}); clear its cause, "
                "wait 5 s after the stop, then try again",
            ) from exc


__all__ = [
    "Dashboard",
    "RTDEControl",
    "RTDEReceive",
    "RobotMode",
    "URArm",
    "URPacer",
    "URSeries",
    "URSettings",
    "probe_rtde",
    "require_library",
]
