"""The cable actuator: a maxon EPOS position controller over CANopen (CiA 402 profile position).

:class:`EPOSCable` implements :class:`tandem.hardware.interfaces.CableDevice`: lengths are
metres inside tandem and encoder counts on the bus (:attr:`EPOSSettings.counts_per_m`). It uses
``canopen.BaseNode402`` and talks to the drive by SDO only (no PDO is mapped, so the library
falls back to SDO, as ``docs/hardware-apis.md`` §3 describes): a read costs two SDO round
trips and a command five (about 1 ms at 1 Mbit/s each, unmeasured on the real drive).

On connection the adapter clears a fault the drive reports (logging its code), selects profile
position and reads 0x6061 back (``canopen``'s ``op_mode`` setter only logs a timeout), writes the
profile velocity/acceleration, enables the drive (mode before enable, so a drive left in
another mode cannot move on enable), homes as configured, checks that the cable lies within the
software limits and writes them to 0x607D. Any error there disables the drive again and raises.

Errors are :class:`~tandem.hardware.interfaces.DeviceError`: a drive in FAULT is DRIVE_FAULT
(with 0x603F), no SDO answer is TIMEOUT, a closed bus DISCONNECTED, an out-of-limit command
COMMAND_REJECTED. An error met while talking to the drive is latched: later
:meth:`EPOSCable.command_length` calls raise without touching the bus until
:meth:`EPOSCable.reset_fault` succeeds. A refused out-of-limit command is not latched (nothing
was sent). :meth:`EPOSCable.read` always asks the drive.

Adding another motor: write a class with ``name``, ``read``, ``command_length``, ``stop`` and
``close`` (the :class:`~tandem.hardware.interfaces.CableDevice` Protocol) in its own module,
converting at its boundary as this one does; the runner needs nothing else. Another CiA 402
drive may reuse this class with its EDS (``eds_file``) and encoder/gear settings.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from enum import Enum
from typing import Any

from tandem.errors import InvalidInputError
from tandem.hardware.cia402_od import (
    CIA402_PROFILE,
    REQUIRED_OBJECTS,
    Cia402State,
    Controlword,
    ObjectIndex,
    OperationMode,
    StatusBit,
    build_cia402_od,
    state_from_statusword,
)
from tandem.hardware.interfaces import CableReading, DeviceError, DeviceFault
from tandem.kinematics.cdm import RANGE_TOLERANCE_M
from tandem.units import MM_PER_M

logger = logging.getLogger(__name__)


class _SdoFallback(logging.Filter):
    """Drops canopen's "not a configured TPDO, fallback to SDO": SDO is this adapter's design."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "fallback to SDO" not in record.getMessage()


def _quiet_sdo_fallback() -> None:
    """Install :class:`_SdoFallback` on canopen's CiA 402 logger (once)."""
    p402 = logging.getLogger("canopen.profiles.p402")
    if not any(isinstance(f, _SdoFallback) for f in p402.filters):
        p402.addFilter(_SdoFallback())


#: The bit rates CiA 301 defines [bit/s].
CAN_BITRATES = (10_000, 20_000, 50_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)
#: The highest profile velocity accepted [motor rpm]: the group's bend motor configuration
#: (jhu-bigss/maxon_epos2_driver ``config/maxon_466087.json``).
MAX_PROFILE_VELOCITY_RPM = 12_000
#: The coarsest cable length per encoder count accepted [µm]: a tick's cable step at the
#: paper's 0.5 mm/s and 125 Hz is 4 µm, which a coarser count would not resolve (the paper's
#: drive: 2048 counts x 24 per mm, 0.02 µm).
MAX_COUNT_UM = 1.0
#: Plausible range of ``cable_max_mm`` [mm]; below it the value was probably given in metres.
CABLE_MAX_PLAUSIBLE_MM = (0.1, 100.0)
_U32_MAX = 2**32 - 1
_I32_MAX = 2**31 - 1
_POLL_S = 0.002
#: CiA 301 emergency error code classes, by the code's high nibble.
_ERROR_CLASSES = {
    0x0: "no error",
    0x1: "generic",
    0x2: "current",
    0x3: "voltage",
    0x4: "temperature",
    0x5: "device hardware",
    0x6: "device software",
    0x7: "additional modules",
    0x8: "monitoring",
    0x9: "external error",
    0xF: "additional functions / device specific",
}


class HomingMode(Enum):
    """How the adapter sets the drive's zero at connection (values: CiA 402 homing methods).

    ``CURRENT_POSITION`` homes on the current position: **the cable must be at its zero (straight
    CDM, no pull) when the adapter connects**, since wherever it is becomes 0 m. maxon's EPOS2
    firmware numbers the same method 35 (older CiA 402 revisions); use ``CURRENT_POSITION_35``
    if the drive refuses 37. ``NONE`` keeps the drive's position counter as it is.
    """

    NONE = 0
    CURRENT_POSITION = 37
    CURRENT_POSITION_35 = 35


def _fail_field(name: str, value: object, allowed: str) -> InvalidInputError:
    return InvalidInputError(f"{name} must be {allowed}; got {value!r}")


def _check_int(name: str, value: object, lo: int, hi: int, allowed: str = "") -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise _fail_field(name, value, allowed or f"an integer in {lo}..{hi}")


def _check_float(name: str, value: object, lo: float, hi: float, allowed: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail_field(name, value, allowed)
    if not (math.isfinite(value) and lo <= value <= hi):
        raise _fail_field(name, value, allowed)


@dataclass(frozen=True)
class EPOSSettings:
    """How to reach the EPOS and how its counts map to cable length.

    Attributes:
        interface: python-can interface (``"socketcan"``, ``"pcan"``, ``"virtual"``, ...).
        channel: python-can channel (``"can0"``).
        bitrate: CAN bit rate [bit/s], one of :data:`CAN_BITRATES`.
        node_id: the drive's CANopen node id, 1..127.
        encoder_counts_per_rev: encoder counts per motor revolution after quadrature (512 × 4).
        gear_ratio: motor revolutions per gearbox output revolution.
        cable_mm_per_rev: cable pulled per gearbox output revolution [mm].
        cable_min_mm, cable_max_mm: software limits of the cable length [mm]; commands outside
            are refused (one within 100 nm, five counts, of a limit is sent as the limit's count,
            as the CDM model accepts such readings), and the drive's 0x607D (if in the object
            dictionary) gets them too.
        profile_velocity_rpm: profile velocity 0x6081 [motor rpm].
        profile_acceleration_rpm_s: profile acceleration and deceleration 0x6083/0x6084
            [motor rpm/s].
        homing: how to set the zero at connection (see :class:`HomingMode`).
        eds_file: an EDS/DCF file for the drive; None builds the objects used in code
            (:func:`tandem.hardware.cia402_od.build_cia402_od`).
        state_timeout_s: how long to wait for a state change, mode change, set-point
            acknowledge or homing [s].

    """

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    node_id: int = 1
    encoder_counts_per_rev: int = 2048
    gear_ratio: float = 24.0
    cable_mm_per_rev: float = 1.0
    cable_min_mm: float = 0.0
    cable_max_mm: float = 5.0
    profile_velocity_rpm: int = 3000
    profile_acceleration_rpm_s: int = 10_000
    homing: HomingMode = HomingMode.CURRENT_POSITION
    eds_file: str | None = None
    state_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("interface", "channel"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value.strip():
                raise _fail_field(name, value, "a non-empty string")
        if (
            isinstance(self.bitrate, bool)
            or not isinstance(self.bitrate, int)
            or self.bitrate not in CAN_BITRATES
        ):
            raise _fail_field("bitrate", self.bitrate, f"one of {CAN_BITRATES} bit/s")
        _check_int("node_id", self.node_id, 1, 127)
        _check_int("encoder_counts_per_rev", self.encoder_counts_per_rev, 1, _I32_MAX)
        _check_float("gear_ratio", self.gear_ratio, 1e-6, 1e6, "a finite ratio > 0")
        _check_float("cable_mm_per_rev", self.cable_mm_per_rev, 1e-6, 1e3, "a finite length > 0 mm")
        count_um = self.cable_mm_per_rev * 1e3 / (self.encoder_counts_per_rev * self.gear_ratio)
        if count_um > MAX_COUNT_UM:
            raise _fail_field(
                "cable_mm_per_rev",
                self.cable_mm_per_rev,
                f"at most {MAX_COUNT_UM:g} µm of cable per encoder count; with "
                f"encoder_counts_per_rev = {self.encoder_counts_per_rev} and gear_ratio = "
                f"{self.gear_ratio:g} one count is {count_um:.3g} µm, coarser than the "
                "controller's cable steps (a few µm a tick): check its units (mm per output "
                "revolution) and the gear ratio",
            )
        _check_float("cable_min_mm", self.cable_min_mm, 0.0, math.inf, "a finite length >= 0 mm")
        lo, hi = CABLE_MAX_PLAUSIBLE_MM
        _check_float(
            "cable_max_mm",
            self.cable_max_mm,
            lo,
            hi,
            f"a length in [{lo}, {hi}] mm (below {lo} mm it was probably given in metres)",
        )
        if not self.cable_min_mm < self.cable_max_mm:
            raise _fail_field(
                "cable_min_mm", self.cable_min_mm, f"below cable_max_mm = {self.cable_max_mm!r}"
            )
        if abs(self.counts_from_m(self.cable_max_m)) > _I32_MAX:
            raise _fail_field(
                "cable_max_mm", self.cable_max_mm, "within the drive's 32-bit position range"
            )
        _check_int("profile_velocity_rpm", self.profile_velocity_rpm, 1, MAX_PROFILE_VELOCITY_RPM)
        _check_int("profile_acceleration_rpm_s", self.profile_acceleration_rpm_s, 1, _U32_MAX)
        if not isinstance(self.homing, HomingMode):
            raise _fail_field("homing", self.homing, f"a HomingMode ({list(HomingMode)})")
        if self.homing is not HomingMode.NONE and self.cable_min_mm > 0.0:
            raise _fail_field(
                "cable_min_mm",
                self.cable_min_mm,
                "0 when homing at the current position (homing sets the cable to 0 mm)",
            )
        if self.eds_file is not None and (
            not isinstance(self.eds_file, str) or not os.path.isfile(self.eds_file)
        ):
            raise _fail_field(
                "eds_file",
                self.eds_file,
                "the path of an existing EDS/DCF file (or left out: the objects are built in code)",
            )
        _check_float("state_timeout_s", self.state_timeout_s, 1e-3, 60.0, "a time in [0.001, 60] s")

    @property
    def counts_per_m(self) -> float:
        """Encoder counts per metre of cable: counts/rev × gear / (mm/rev) × 1000 (49,152,000)."""
        return self.encoder_counts_per_rev * self.gear_ratio * MM_PER_M / self.cable_mm_per_rev

    @property
    def cable_min_m(self) -> float:
        """The lower software limit [m]."""
        return self.cable_min_mm / MM_PER_M

    @property
    def cable_max_m(self) -> float:
        """The upper software limit [m]."""
        return self.cable_max_mm / MM_PER_M

    def counts_from_m(self, length_m: float) -> int:
        """Cable length [m] to encoder counts, rounded to the nearest count (ties to even).

        One count is 1 / :attr:`counts_per_m` m (about 20 nm with the defaults).
        """
        value = float(length_m)
        if not math.isfinite(value):
            raise InvalidInputError(f"length_m must be finite; got {length_m!r}")
        return round(value * self.counts_per_m)

    def m_from_counts(self, counts: int) -> float:
        """Encoder counts to cable length [m] (exact division, no rounding)."""
        return int(counts) / self.counts_per_m


def require_library() -> None:
    """Import canopen now (before any device connects), or say how to install it."""
    _import_canopen()


def _import_canopen() -> Any:
    try:
        import canopen
    except ImportError as exc:
        raise DeviceError(
            EPOSCable.name,
            DeviceFault.CONFIGURATION,
            "the EPOS adapter needs the Python packages 'canopen' and 'python-can': "
            "pip install 'tandem[hardware]'",
        ) from exc
    return canopen


def describe_error_code(code: int) -> str:
    """An error code (0x603F, a CiA 301 emergency code) with its class: ``0x8611 (monitoring)``."""
    return f"0x{code:04X} ({_ERROR_CLASSES.get((code >> 12) & 0xF, 'unknown class')})"


class EPOSCable:
    """A maxon EPOS pulling the CDM cable, in CiA 402 profile position mode over CANopen.

    Args:
        settings: the bus, the drive and the count/length conversion.
        network: a connected ``canopen.Network`` to add the drive to (it stays open on
            :meth:`close`); None connects one from ``settings`` (and :meth:`close` disconnects it).

    Raises:
        DeviceError: CONFIGURATION (library missing, EDS unusable, mode not taken, position
            outside the software limits), DISCONNECTED (bus cannot be opened), TIMEOUT (the
            drive does not answer or does not change state), DRIVE_FAULT (a fault that reset
            does not clear, a failed homing).

    """

    name = "epos"

    def __init__(self, settings: EPOSSettings, *, network: Any = None) -> None:
        self.settings = settings
        self._co = _import_canopen()
        self._latched: DeviceError | None = None
        self._closed = False
        self._node: Any = None
        self._owns_network = network is None
        self._network: Any = self._open_network() if network is None else network
        try:
            self._node = self._make_node()
            self._bring_up()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ CableDevice

    def read(self) -> CableReading:
        """The cable length from 0x6064 [m], stamped with host ``time.monotonic()`` [s].

        The time stamp is the middle of the position's SDO exchange.

        Raises:
            DeviceError: DRIVE_FAULT (statusword bit 3, with 0x603F), TIMEOUT, DISCONNECTED.

        """
        self._require_open()
        sw = self._read(ObjectIndex.STATUSWORD, "read: statusword")
        self._raise_if_faulted(sw, "read")
        t0 = time.monotonic()
        counts = self._read(ObjectIndex.POSITION_ACTUAL_VALUE, "read: position actual value")
        t1 = time.monotonic()
        return CableReading(self.settings.m_from_counts(counts), 0.5 * (t0 + t1))

    def command_length(self, length_m: float) -> None:
        """Move to cable length ``length_m`` [m] (absolute, replacing any set-point in progress).

        Checks that the drive is in OPERATION ENABLED (a drive someone disabled or quick-stopped
        is not re-enabled by the command), writes 0x607A [counts], controlword 0x003F (new
        set-point, change immediately), waits for the set-point acknowledge (statusword bit 12),
        then writes 0x000F so the next set-point is a new rising edge of bit 4.

        Raises:
            DeviceError: COMMAND_REJECTED for a length outside the software limits by more than
                :data:`~tandem.kinematics.cdm.RANGE_TOLERANCE_M` (nothing is sent; within it, the
                limit's count is sent);
                the latched error after an earlier failure; DRIVE_FAULT,
                TIMEOUT or DISCONNECTED from the exchange.

        """
        self._require_open()
        if self._latched is not None:
            raise DeviceError(
                self.name,
                self._latched.fault,
                f"command refused without contacting the drive: an earlier error is latched "
                f"({self._latched}); call reset_fault()",
            )
        s = self.settings
        value = float(length_m)
        # A set-point within the CDM model's range tolerance of a limit (100 nm: a solver's
        # -1e-32 m at 0, or the encoder's standstill jitter read back as a holding tick's
        # set-point) is the limit's own count; the model accepts such readings as well.
        tol = RANGE_TOLERANCE_M
        if s.cable_min_m - tol <= value <= s.cable_max_m + tol:  # (NaN and 1e305 m: refused)
            low, high = s.counts_from_m(s.cable_min_m), s.counts_from_m(s.cable_max_m)
            counts = min(max(s.counts_from_m(value), low), high)
        else:
            raise DeviceError(
                self.name,
                DeviceFault.COMMAND_REJECTED,
                f"cable length {value * MM_PER_M:.4f} mm is outside the software limits "
                f"[{s.cable_min_mm:.4f}, {s.cable_max_mm:.4f}] mm (EPOSSettings.cable_min_mm/"
                f"cable_max_mm); nothing was sent",
            )
        action = f"command_length({value * MM_PER_M:.4f} mm)"
        # Check first: 0x003F would itself enable a drive in SWITCHED ON or QUICK STOP ACTIVE.
        self._require_enabled(self._read(ObjectIndex.STATUSWORD, action), action)
        self._write(ObjectIndex.TARGET_POSITION, counts, action)
        self._controlword(Controlword.NEW_SETPOINT_ABSOLUTE, action)
        self._await_setpoint_ack(action)
        self._controlword(Controlword.ENABLE_OPERATION, action)

    def stop(self) -> None:
        """Halt the motor where it is (controlword 0x010F); idempotent, never raises.

        Halt decelerates with the profile deceleration and then **holds the position with the
        drive enabled**, so the cable keeps its tension and the CDM stays as it is: disabling
        (or a quick stop, which on an EPOS ends in SWITCH ON DISABLED) would let the elastic CDM
        back-drive the motor. The halt is sent only in OPERATION ENABLED: in another state the
        motor is not driven, and 0x010F would enable the drive. A later :meth:`command_length`
        releases the halt. After :meth:`close` this does nothing.
        """
        self._halt()

    def _halt(self) -> bool:
        """Send the halt if the drive is enabled; False when the drive could not be reached."""
        if self._closed or self._node is None:
            return False
        try:
            sw = int(self._node.sdo[ObjectIndex.STATUSWORD].raw)
            if state_from_statusword(sw) is Cia402State.OPERATION_ENABLED:
                self._node.controlword = int(Controlword.HALT)
        except Exception as exc:  # stop() must never raise
            logger.warning("epos: stop() could not halt the drive: %s", exc)
            return False
        return True

    def close(self) -> None:
        """Halt, disable the power stage (shutdown 0x0006) and release the bus; never raises.

        After the halt has come to rest (statusword bit 10, at most ``state_timeout_s``) the
        drive is shut down to READY TO SWITCH ON, since no one supervises it after this; the
        cable is then held only by the drive train. A network this object connected is
        disconnected; a network passed in only loses the drive's node. Idempotent.
        """
        if self._closed:
            return
        try:
            if self._halt():  # a drive that does not answer is not asked again
                self._shutdown_drive()
        finally:
            self._closed = True
            self._release_network()

    # ------------------------------------------------------------------ EPOS extras

    def reset_fault(self) -> None:
        """Clear a drive fault (fault reset 0x80) and re-enable profile position; clear the latch.

        The position counter survives a fault, so the drive is not homed again.

        Raises:
            DeviceError: DRIVE_FAULT if the fault persists (its cause is still there), TIMEOUT,
                DISCONNECTED or CONFIGURATION from re-enabling; the latch then stays.

        """
        self._require_open()
        sw = self._read(ObjectIndex.STATUSWORD, "reset_fault: statusword")
        if sw & StatusBit.FAULT:
            self._clear_fault("reset_fault")
        self._set_mode(OperationMode.PROFILE_POSITION)
        self._enable("reset_fault")
        self._latched = None

    @property
    def latched_error(self) -> DeviceError | None:
        """The error that blocks commands until :meth:`reset_fault`, or None."""
        return self._latched

    @property
    def node(self) -> Any:
        """The ``canopen.BaseNode402`` of the drive (for diagnostics: ``node.state``)."""
        return self._node

    # ------------------------------------------------------------------ connection

    def _open_network(self) -> Any:
        s = self.settings
        import can

        network = self._co.Network()
        network.NOTIFIER_CYCLE = 0.1  # [s] the receive thread's wake-up: disconnect within 0.1 s
        try:
            network.connect(interface=s.interface, channel=s.channel, bitrate=s.bitrate)
        except can.CanInterfaceNotImplementedError as exc:
            raise DeviceError(
                self.name,
                DeviceFault.CONFIGURATION,
                f"python-can cannot use interface {s.interface!r} (EPOSSettings.interface): {exc}",
            ) from exc
        except (can.CanError, OSError, ValueError) as exc:
            raise DeviceError(
                self.name,
                DeviceFault.DISCONNECTED,
                f"cannot open the CAN bus: interface {s.interface!r}, channel {s.channel!r}, "
                f"{s.bitrate} bit/s: {exc}; check the adapter and that the link is up",
            ) from exc
        return network

    def _make_node(self) -> Any:
        s = self.settings
        if s.eds_file is None:
            od = build_cia402_od()
        else:
            try:
                od = self._co.import_od(s.eds_file, s.node_id)
            except Exception as exc:
                raise self._fail(
                    DeviceFault.CONFIGURATION, f"cannot read EDS file {s.eds_file!r}: {exc}"
                ) from exc
        needed = list(REQUIRED_OBJECTS)
        if s.homing is not HomingMode.NONE:
            needed.append(ObjectIndex.HOMING_METHOD)
        missing = [f"0x{i:04X} {i.name}" for i in needed if int(i) not in od]
        if missing:
            raise self._fail(
                DeviceFault.CONFIGURATION,
                f"object dictionary {s.eds_file!r} lacks {', '.join(missing)}",
            )
        node = self._co.BaseNode402(s.node_id, od)
        # The library's documented timeouts, per instance, so state_timeout_s governs them.
        for attr in (
            "TIMEOUT_SWITCH_STATE_FINAL",
            "TIMEOUT_SWITCH_STATE_SINGLE",
            "TIMEOUT_SWITCH_OP_MODE",
            "TIMEOUT_RESET_FAULT",
        ):
            setattr(node, attr, s.state_timeout_s)
        self._network.add_node(node)
        node.setup_402_state_machine(read_pdos=False)  # no PDOs: every access goes by SDO
        _quiet_sdo_fallback()
        return node

    def _bring_up(self) -> None:
        s = self.settings
        od = self._node.object_dictionary
        if ObjectIndex.DEVICE_TYPE in od:
            device_type = self._read(ObjectIndex.DEVICE_TYPE, "connect: device type", config=True)
            if device_type & 0xFFFF != CIA402_PROFILE:
                raise self._fail(
                    DeviceFault.CONFIGURATION,
                    f"node {s.node_id} reports device type 0x{device_type:08X}, not a CiA 402 "
                    f"drive (profile {CIA402_PROFILE}); check EPOSSettings.node_id",
                )
        sw = self._read(ObjectIndex.STATUSWORD, "connect: statusword")
        if sw & StatusBit.FAULT:
            logger.warning("epos: drive in FAULT at connect (%s); resetting", self._error_text())
            self._clear_fault("connect")
        self._set_mode(OperationMode.PROFILE_POSITION)
        self._write(ObjectIndex.PROFILE_VELOCITY, s.profile_velocity_rpm, "connect", config=True)
        for index in (ObjectIndex.PROFILE_ACCELERATION, ObjectIndex.PROFILE_DECELERATION):
            if index in od:
                self._write(index, s.profile_acceleration_rpm_s, "connect", config=True)
        if s.homing is HomingMode.NONE:
            self._check_within_limits()
            self._enable("connect")
        else:
            self._enable("connect")
            self._home()
            self._check_within_limits()
        if ObjectIndex.SOFTWARE_POSITION_LIMIT in od:
            limits = self._node.sdo[ObjectIndex.SOFTWARE_POSITION_LIMIT]
            for sub, length_m in ((1, s.cable_min_m), (2, s.cable_max_m)):
                with self._bus("connect: software position limit 0x607D", config=True):
                    limits[sub].raw = s.counts_from_m(length_m)

    def _home(self) -> None:
        s = self.settings
        method = s.homing.value
        action = f"homing (method {method}, {s.homing.name})"
        with self._bus(f"{action}: 0x6098", config=True):
            self._node.sdo[ObjectIndex.HOMING_METHOD].raw = method
        self._set_mode(OperationMode.HOMING)
        self._controlword(Controlword.ENABLE_OPERATION, action)
        self._controlword(Controlword.START_HOMING, action)
        done = StatusBit.TARGET_REACHED | StatusBit.SETPOINT_ACKNOWLEDGE  # reached + attained
        deadline = time.monotonic() + s.state_timeout_s
        while True:
            sw = self._read(ObjectIndex.STATUSWORD, action)
            self._raise_if_faulted(sw, action)
            if sw & StatusBit.HOMING_ERROR:
                raise self._fail(
                    DeviceFault.DRIVE_FAULT, f"{action} failed: statusword 0x{sw:04X} (bit 13)"
                )
            if sw & done == done:
                break
            if time.monotonic() > deadline:
                raise self._fail(
                    DeviceFault.TIMEOUT,
                    f"{action} not attained within {s.state_timeout_s} s (statusword 0x{sw:04X})",
                )
            time.sleep(_POLL_S)
        self._controlword(Controlword.ENABLE_OPERATION, action)
        self._set_mode(OperationMode.PROFILE_POSITION)

    def _check_within_limits(self) -> None:
        s = self.settings
        counts = self._read(ObjectIndex.POSITION_ACTUAL_VALUE, "connect: position")
        if not s.counts_from_m(s.cable_min_m) <= counts <= s.counts_from_m(s.cable_max_m):
            raise self._fail(
                DeviceFault.CONFIGURATION,
                f"the cable is at {s.m_from_counts(counts) * MM_PER_M:.4f} mm ({counts} counts), "
                f"outside the software limits [{s.cable_min_mm:.4f}, {s.cable_max_mm:.4f}] mm; "
                f"nothing was moved. Bring the cable within the limits, or home it straight",
            )

    # ------------------------------------------------------------------ state machine

    def _set_mode(self, mode: OperationMode) -> None:
        """Select ``mode`` with ``BaseNode402.op_mode`` and confirm it by reading 0x6061 back."""
        action = f"setting mode {mode.label}"
        try:
            with self._bus(action, config=True):
                self._node.op_mode = mode.label  # logs, but does not raise, on a timeout
        except TypeError as exc:  # not advertised in 0x6502
            raise self._fail(DeviceFault.CONFIGURATION, f"{action}: {exc}") from exc
        except KeyError:
            pass  # the drive shows a mode code canopen cannot name; the read-back reports it
        with self._bus(f"{action}: reading 0x6061 back"):
            try:
                shown = str(self._node.op_mode)
            except KeyError:
                shown = f"code {int(self._node.sdo[ObjectIndex.MODES_OF_OPERATION_DISPLAY].raw)}"
        if shown != mode.label:
            raise self._fail(
                DeviceFault.CONFIGURATION,
                f"{action}: the drive still shows {shown} in 0x6061 after "
                f"{self.settings.state_timeout_s} s (0x6060 = {int(mode)} was not taken)",
            )

    def _enable(self, action: str) -> None:
        try:
            with self._bus(f"{action}: enabling"):
                self._node.state = Cia402State.OPERATION_ENABLED.label
        except RuntimeError as exc:  # the library's state-change timeout
            raise self._fail(
                DeviceFault.TIMEOUT,
                f"{action}: the drive did not reach OPERATION ENABLED within "
                f"{self.settings.state_timeout_s} s (it is in {self._state_text()}): {exc}",
            ) from exc
        except ValueError as exc:  # an illegal transition (from an unknown state)
            raise self._fail(
                DeviceFault.DRIVE_FAULT, f"{action}: cannot enable the drive: {exc}"
            ) from exc

    def _clear_fault(self, action: str) -> None:
        self._controlword(Controlword.DISABLE_VOLTAGE, action)  # bit 7 low: the reset is an edge
        self._controlword(Controlword.FAULT_RESET, action)
        deadline = time.monotonic() + self.settings.state_timeout_s
        while self._read(ObjectIndex.STATUSWORD, action) & StatusBit.FAULT:
            if time.monotonic() > deadline:
                raise self._fail(
                    DeviceFault.DRIVE_FAULT,
                    f"{action}: the drive stays in FAULT after a fault reset ({self._error_text()}); "
                    f"remove the cause first",
                )
            time.sleep(_POLL_S)

    def _await_setpoint_ack(self, action: str) -> None:
        deadline = time.monotonic() + self.settings.state_timeout_s
        while True:
            sw = self._read(ObjectIndex.STATUSWORD, action)
            self._require_enabled(sw, action)
            if sw & StatusBit.SETPOINT_ACKNOWLEDGE:
                return
            if time.monotonic() > deadline:
                error = self._fail(
                    DeviceFault.TIMEOUT,
                    f"{action}: no set-point acknowledge (statusword bit 12) within "
                    f"{self.settings.state_timeout_s} s",
                )
                try:
                    self._node.controlword = int(Controlword.ENABLE_OPERATION)
                except Exception as exc:
                    logger.warning("epos: could not clear the set-point bit: %s", exc)
                raise error
            time.sleep(_POLL_S)

    def _require_enabled(self, statusword: int, action: str) -> None:
        self._raise_if_faulted(statusword, action)
        state = state_from_statusword(statusword)
        if state is not Cia402State.OPERATION_ENABLED:
            raise self._fail(
                DeviceFault.DRIVE_FAULT,
                f"{action}: the drive is in {state.label if state else 'an unknown state'} "
                f"(statusword 0x{statusword:04X}), not OPERATION ENABLED; nothing was sent; "
                f"reset_fault() re-enables it",
            )

    def _raise_if_faulted(self, statusword: int, action: str) -> None:
        if statusword & StatusBit.FAULT:
            raise self._fail(
                DeviceFault.DRIVE_FAULT,
                f"{action}: the drive is in FAULT (statusword 0x{statusword:04X}, "
                f"{self._error_text()}); remove the cause, then reset_fault()",
            )

    def _shutdown_drive(self) -> None:
        try:
            deadline = time.monotonic() + self.settings.state_timeout_s
            while True:
                sw = int(self._node.sdo[ObjectIndex.STATUSWORD].raw)
                if state_from_statusword(sw) is not Cia402State.OPERATION_ENABLED:
                    return  # not enabled: nothing to switch off
                if sw & StatusBit.TARGET_REACHED or time.monotonic() > deadline:
                    break
                time.sleep(_POLL_S)
            self._node.controlword = int(Controlword.SHUTDOWN)
        except Exception as exc:  # close() must never raise
            logger.warning("epos: close() could not disable the drive: %s", exc)

    def _release_network(self) -> None:
        try:
            if self._owns_network:
                self._network.disconnect()
            elif self._node is not None and self._network.get(self._node.id) is self._node:
                del self._network[self._node.id]
        except Exception as exc:
            logger.warning("epos: releasing the CAN network failed: %s", exc)

    # ------------------------------------------------------------------ SDO plumbing

    def _require_open(self) -> None:
        if self._closed:
            raise DeviceError(
                self.name, DeviceFault.DISCONNECTED, "the adapter is closed; create a new one"
            )

    def _fail(self, fault: DeviceFault, message: str) -> DeviceError:
        """A DeviceError for ``message``, latched so later commands are refused."""
        self._latched = DeviceError(self.name, fault, message)
        return self._latched

    def _read(self, index: ObjectIndex, action: str, *, config: bool = False) -> int:
        with self._bus(f"{action} (0x{index:04X})", config=config):
            return int(self._node.sdo[index].raw)

    def _write(self, index: ObjectIndex, value: int, action: str, *, config: bool = False) -> None:
        with self._bus(f"{action}: 0x{index:04X} = {value}", config=config):
            self._node.sdo[index].raw = value

    def _controlword(self, value: Controlword, action: str) -> None:
        with self._bus(f"{action}: controlword 0x{value:04X}"):
            self._node.controlword = int(value)

    @contextmanager
    def _bus(self, action: str, *, config: bool = False) -> Iterator[None]:
        """Turn canopen/python-can errors into latched DeviceErrors.

        An SDO abort is COMMAND_REJECTED (CONFIGURATION with ``config``); no SDO answer is
        TIMEOUT; a closed or failing bus DISCONNECTED. Other RuntimeErrors (the library's state
        timeouts) pass through while the bus is up.
        """
        import can

        s = self.settings
        where = f"node {s.node_id} on {s.interface}/{s.channel}"
        try:
            yield
        except self._co.SdoAbortedError as exc:
            fault = DeviceFault.CONFIGURATION if config else DeviceFault.COMMAND_REJECTED
            raise self._fail(fault, f"{action}: the drive refused: {exc}") from exc
        except self._co.SdoCommunicationError as exc:
            raise self._fail(
                DeviceFault.TIMEOUT,
                f"{action}: no answer from {where} ({exc}); check power, cabling and node_id",
            ) from exc
        except can.CanError as exc:
            raise self._fail(
                DeviceFault.DISCONNECTED, f"{action}: CAN error on {where}: {exc}"
            ) from exc
        except RuntimeError as exc:
            if getattr(self._network, "bus", None) is not None:
                raise
            raise self._fail(
                DeviceFault.DISCONNECTED, f"{action}: the CAN bus is not connected: {exc}"
            ) from exc

    def _error_text(self) -> str:
        if ObjectIndex.ERROR_CODE not in self._node.object_dictionary:
            return "error code unavailable (no 0x603F)"
        try:
            code = int(self._node.sdo[ObjectIndex.ERROR_CODE].raw)
        except Exception as exc:
            return f"error code unreadable: {exc}"
        return f"error code {describe_error_code(code)}"

    def _state_text(self) -> str:
        try:
            state = state_from_statusword(int(self._node.sdo[ObjectIndex.STATUSWORD].raw))
        except Exception:
            return "an unreadable state"
        return state.label if state is not None else "an unknown state"


__all__ = [
    "CABLE_MAX_PLAUSIBLE_MM",
    "CAN_BITRATES",
    "MAX_PROFILE_VELOCITY_RPM",
    "EPOSCable",
    "EPOSSettings",
    "HomingMode",
    "describe_error_code",
    "require_library",
]
