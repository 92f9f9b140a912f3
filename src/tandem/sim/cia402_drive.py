"""A CiA 402 position drive emulated on a ``canopen.LocalNode``: a stand-in for the EPOS.

The drive answers real SDO transfers on a ``canopen.Network`` (in tests, python-can's
in-process ``virtual`` bus), so an adapter talks to it exactly as to the real controller. Its
read callback computes the statusword (0x6041), the mode display (0x6061), the actual position
(0x6064), the error code (0x603F) and the supported modes (0x6502) live from the state below;
its write callback runs the controlword (0x6040), the mode (0x6060) and the profile objects.

Model (what the simulated drive does, and what it leaves out):

* **State machine** (CiA 402): SWITCH ON DISABLED at start; shutdown 0x06, switch on 0x07,
  enable operation 0x0F (from READY TO SWITCH ON straight through SWITCHED ON, as drives do),
  disable voltage 0x00, quick stop 0x02 (QUICK STOP ACTIVE holds there until enable 0x0F or
  disable voltage), fault reset on the **rising edge** of bit 7. FAULT REACTION ACTIVE is not
  modelled: a fault goes straight to FAULT.
* **Profile position** (mode 1): the rising edge of bit 4 (new set-point) accepts 0x607A as the
  set-point (absolute, or relative to the last set-point with bit 6) and raises bit 12 (set-point
  acknowledge) until bit 4 falls. Every set-point acts immediately (bit 5 is not needed; no
  set-point buffering). Bit 10 (target reached) is set when the position equals the set-point
  or the drive is halted.
* **Motion** happens only in :meth:`SimulatedCiA402Drive.advance` (simulated time; nothing moves
  between calls): the position moves toward the set-point at the profile velocity 0x6081
  (motor rpm × ``counts_per_rev`` / 60 counts/s) with no acceleration ramp, only in OPERATION
  ENABLED, and not while halt (bit 8) is set. Releasing halt resumes toward the set-point.
  Entering OPERATION ENABLED holds the present position.
* **Homing** (mode 6): bit 4 rising in OPERATION ENABLED runs the method in 0x6098. Methods 37
  and 35 (home on the current position; 35 is the older CiA 402 number) set the position to 0
  at once and show bits 10 and 12 (homing attained); any other method shows bit 13 (error).
* **Faults**: :meth:`SimulatedCiA402Drive.inject_fault` puts the drive in FAULT with an error code
  in 0x603F; a persistent fault survives fault reset until :meth:`clear_fault_cause`.
* :attr:`SimulatedCiA402Drive.ignore_mode_changes` makes it accept 0x6060 writes without
  switching 0x6061, the failure that ``canopen``'s ``op_mode`` setter only logs.

The callbacks run on the network's receive thread; a lock guards the state.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from typing import Any

from tandem.errors import InvalidInputError
from tandem.hardware.cia402_od import (
    Cia402State,
    ControlBit,
    ObjectIndex,
    OperationMode,
    StatusBit,
    build_cia402_od,
)

#: Homing methods that home on the current position (CiA 402: 37; older revisions: 35).
HOME_ON_CURRENT_POSITION = frozenset({35, 37})
#: 0x603F written by :meth:`SimulatedCiA402Drive.inject_fault` by default (following error).
DEFAULT_FAULT_CODE = 0x8611
#: SDO abort code "value range of parameter exceeded" (CiA 301), for unsupported modes.
_ABORT_VALUE_RANGE = 0x0609_0030

_ENABLED_STATES = frozenset({Cia402State.OPERATION_ENABLED})


class SimulatedCiA402Drive:
    """A CiA 402 profile-position drive served by a ``canopen.LocalNode`` on ``network``.

    Args:
        network: a connected ``canopen.Network`` (the drive's side of the bus).
        node_id: CANopen node id, 1..127.
        od: the object dictionary to serve; None builds
            :func:`tandem.hardware.cia402_od.build_cia402_od`.
        counts_per_rev: encoder counts per motor revolution (after quadrature), to turn the
            profile velocity [rpm] into [counts/s].
        position_counts: the initial position [counts].
        supported_modes: the modes 0x6502 advertises and 0x6060 accepts.
        mode: the mode shown in 0x6061 at start.

    """

    def __init__(
        self,
        network: Any,
        node_id: int = 1,
        *,
        od: Any = None,
        counts_per_rev: int = 2048,
        position_counts: int = 0,
        supported_modes: Iterable[OperationMode] = (
            OperationMode.PROFILE_POSITION,
            OperationMode.HOMING,
        ),
        mode: OperationMode = OperationMode.NO_MODE,
    ) -> None:
        if isinstance(counts_per_rev, bool) or not isinstance(counts_per_rev, int):
            raise InvalidInputError(f"counts_per_rev must be an int; got {counts_per_rev!r}")
        if counts_per_rev <= 0:
            raise InvalidInputError(f"counts_per_rev must be positive; got {counts_per_rev!r}")
        self._lock = threading.RLock()
        self._counts_per_rev = counts_per_rev
        self._supported = frozenset(OperationMode(m) for m in supported_modes)
        self._state = Cia402State.SWITCH_ON_DISABLED
        self._mode = OperationMode(mode)
        self._position = float(position_counts)
        self._setpoint = float(position_counts)
        self._target = 0
        self._profile_velocity_rpm = 0
        self._homing_method = 0
        self._controlword = 0
        self._ack = False
        self._homing_attained = False
        self._homing_error = False
        self._error_code = 0
        self._fault_persistent = False
        self._limits: dict[int, int] = {}
        self._target_writes: list[int] = []
        self._controlwords: list[int] = []
        self._requests = 0
        #: Accept 0x6060 writes but keep 0x6061 unchanged (a drive that ignores a mode change).
        self.ignore_mode_changes = False
        self.node: Any = network.create_node(node_id, od if od is not None else build_cia402_od())
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)

    # ----------------------------------------------------------------- simulated time, faults

    def advance(self, dt_s: float) -> None:
        """Advance simulated time by ``dt_s`` [s]: move toward the set-point at the profile velocity."""
        if not dt_s >= 0.0:
            raise InvalidInputError(f"dt_s must be a non-negative time [s]; got {dt_s!r}")
        with self._lock:
            if self._state not in _ENABLED_STATES or self._halted:
                return
            if self._mode is not OperationMode.PROFILE_POSITION:
                return
            step = self._profile_velocity_rpm * self._counts_per_rev / 60.0 * dt_s
            error = self._setpoint - self._position
            self._position = (
                self._setpoint
                if abs(error) <= step
                else self._position + (step if error > 0 else -step)
            )

    def inject_fault(self, code: int = DEFAULT_FAULT_CODE, *, persistent: bool = False) -> None:
        """Put the drive into FAULT with ``code`` in 0x603F (motion stops where it is).

        Args:
            code: the error code (U16) the drive reports in 0x603F.
            persistent: the cause stays, so a fault reset fails until :meth:`clear_fault_cause`.

        """
        if not 0 < code <= 0xFFFF:
            raise InvalidInputError(f"code must be a U16 error code in 1..0xFFFF; got {code!r}")
        with self._lock:
            self._state = Cia402State.FAULT
            self._error_code = code
            self._fault_persistent = persistent
            self._hold()

    def clear_fault_cause(self) -> None:
        """Remove the cause of a persistent fault (the drive stays in FAULT until reset)."""
        with self._lock:
            self._fault_persistent = False

    def detach(self) -> None:
        """Remove the drive's node from its network (it stops answering)."""
        network = self.node.network
        del network[self.node.id]

    # ----------------------------------------------------------------- what tests look at

    @property
    def state(self) -> Cia402State:
        """The drive's CiA 402 state."""
        with self._lock:
            return self._state

    @property
    def mode(self) -> OperationMode:
        """The mode of operation shown in 0x6061."""
        with self._lock:
            return self._mode

    @property
    def statusword(self) -> int:
        """The statusword 0x6041 as a master would read it now."""
        with self._lock:
            return self._statusword()

    @property
    def position_counts(self) -> int:
        """The actual position 0x6064 [counts]."""
        with self._lock:
            return round(self._position)

    @property
    def setpoint_counts(self) -> int:
        """The position the drive is moving to [counts]."""
        with self._lock:
            return round(self._setpoint)

    @property
    def target_writes(self) -> tuple[int, ...]:
        """Every value written to 0x607A (target position) [counts], oldest first."""
        with self._lock:
            return tuple(self._target_writes)

    @property
    def controlwords(self) -> tuple[int, ...]:
        """Every value written to 0x6040 (controlword), oldest first."""
        with self._lock:
            return tuple(self._controlwords)

    @property
    def halted(self) -> bool:
        """Whether the last controlword had halt (bit 8) set."""
        with self._lock:
            return self._halted

    @property
    def profile_velocity_rpm(self) -> int:
        """The profile velocity last written to 0x6081 [motor rpm]."""
        with self._lock:
            return self._profile_velocity_rpm

    @property
    def software_limits_counts(self) -> tuple[int, int] | None:
        """(min, max) written to 0x607D [counts], or None until both are written."""
        with self._lock:
            if 1 in self._limits and 2 in self._limits:
                return self._limits[1], self._limits[2]
            return None

    @property
    def sdo_requests(self) -> int:
        """How many SDO reads and writes of the drive's objects it has served."""
        with self._lock:
            return self._requests

    @property
    def error_code(self) -> int:
        """0x603F, the error code (0 without a fault)."""
        with self._lock:
            return self._error_code

    # ----------------------------------------------------------------- SDO callbacks

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        with self._lock:
            self._requests += 1
            if index == ObjectIndex.STATUSWORD:
                return self._statusword()
            if index == ObjectIndex.MODES_OF_OPERATION_DISPLAY:
                return int(self._mode)
            if index == ObjectIndex.POSITION_ACTUAL_VALUE:
                return round(self._position)
            if index == ObjectIndex.ERROR_CODE:
                return self._error_code
            if index == ObjectIndex.SUPPORTED_DRIVE_MODES:
                bits = 0
                for mode in self._supported:
                    bits |= mode.support_bit
                return bits
            return None

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        value = int(od.decode_raw(data))
        with self._lock:
            self._requests += 1
            if index == ObjectIndex.CONTROLWORD:
                self._on_controlword(value)
            elif index == ObjectIndex.MODES_OF_OPERATION:
                self._on_mode(value)
            elif index == ObjectIndex.TARGET_POSITION:
                self._target = value
                self._target_writes.append(value)
            elif index == ObjectIndex.PROFILE_VELOCITY:
                self._profile_velocity_rpm = value
            elif index == ObjectIndex.HOMING_METHOD:
                self._homing_method = value
            elif index == ObjectIndex.SOFTWARE_POSITION_LIMIT:
                self._limits[subindex] = value

    def _on_mode(self, value: int) -> None:
        from canopen import SdoAbortedError

        if value not in {int(m) for m in self._supported}:
            raise SdoAbortedError(_ABORT_VALUE_RANGE)
        if self.ignore_mode_changes:
            return
        self._mode = OperationMode(value)
        self._ack = False
        self._homing_attained = False
        self._homing_error = False

    def _on_controlword(self, cw: int) -> None:
        rising = cw & ~self._controlword
        self._controlword = cw
        self._controlwords.append(cw)
        if self._state is Cia402State.FAULT:
            if rising & ControlBit.FAULT_RESET and not self._fault_persistent:
                self._state = Cia402State.SWITCH_ON_DISABLED
                self._error_code = 0
            return
        if cw & ControlBit.FAULT_RESET:
            return  # fault reset outside FAULT: no effect
        before = self._state
        self._state = self._next_state(before, cw)
        if self._state is Cia402State.OPERATION_ENABLED:
            if before is not Cia402State.OPERATION_ENABLED:
                self._hold()
            if rising & ControlBit.NEW_SETPOINT:
                self._on_new_setpoint(cw)
        elif before is Cia402State.OPERATION_ENABLED:
            self._hold()
        if not cw & ControlBit.NEW_SETPOINT:
            self._ack = False

    @staticmethod
    def _next_state(state: Cia402State, cw: int) -> Cia402State:
        """The state after a controlword command (CiA 402 device control, bit 7 clear)."""
        s = Cia402State
        if cw & 0x82 == 0x00:  # disable voltage
            return s.SWITCH_ON_DISABLED if state is not s.NOT_READY_TO_SWITCH_ON else state
        if cw & 0x86 == 0x02:  # quick stop
            if state is s.OPERATION_ENABLED:
                return s.QUICK_STOP_ACTIVE
            if state in (s.READY_TO_SWITCH_ON, s.SWITCHED_ON):
                return s.SWITCH_ON_DISABLED
            return state
        if cw & 0x87 == 0x06:  # shutdown
            if state in (s.SWITCH_ON_DISABLED, s.SWITCHED_ON, s.OPERATION_ENABLED):
                return s.READY_TO_SWITCH_ON
            return state
        if cw & 0x8F == 0x07:  # switch on / disable operation
            if state in (s.READY_TO_SWITCH_ON, s.OPERATION_ENABLED):
                return s.SWITCHED_ON
            return state
        if cw & 0x8F == 0x0F:  # enable operation (switch on + enable from READY TO SWITCH ON)
            if state in (s.READY_TO_SWITCH_ON, s.SWITCHED_ON, s.QUICK_STOP_ACTIVE):
                return s.OPERATION_ENABLED
            return state
        return state

    def _on_new_setpoint(self, cw: int) -> None:
        if self._mode is OperationMode.PROFILE_POSITION:
            base = self._setpoint if cw & ControlBit.RELATIVE else 0.0
            self._setpoint = base + self._target
            self._ack = True
        elif self._mode is OperationMode.HOMING:
            if self._homing_method in HOME_ON_CURRENT_POSITION:
                self._position = 0.0
                self._setpoint = 0.0
                self._homing_attained, self._homing_error = True, False
            else:
                self._homing_attained, self._homing_error = False, True

    # ----------------------------------------------------------------- helpers

    @property
    def _halted(self) -> bool:
        return bool(self._controlword & ControlBit.HALT)

    def _hold(self) -> None:
        """Stop where the drive is: the set-point becomes the present position."""
        self._setpoint = self._position
        self._ack = False

    def _statusword(self) -> int:
        sw = self._state.bits
        if self._mode is OperationMode.PROFILE_POSITION:
            if self._halted or self._position == self._setpoint:
                sw |= StatusBit.TARGET_REACHED
            if self._ack:
                sw |= StatusBit.SETPOINT_ACKNOWLEDGE
        elif self._mode is OperationMode.HOMING:
            if self._homing_attained:
                sw |= StatusBit.TARGET_REACHED | StatusBit.SETPOINT_ACKNOWLEDGE
            if self._homing_error:
                sw |= StatusBit.HOMING_ERROR
        return int(sw)


__all__ = ["DEFAULT_FAULT_CODE", "HOME_ON_CURRENT_POSITION", "SimulatedCiA402Drive"]
