"""CiA 402 (drives and motion control) objects, bits and states, and an object dictionary in code.

Shared by the EPOS adapter (:mod:`tandem.hardware.epos`) and the simulated drive
(:mod:`tandem.sim.cia402_drive`), so both sides of a test speak about the same objects.

The constants need no CANopen library; only :func:`build_cia402_od` imports ``canopen``, when it
is called. Objects and types follow CiA 402 and maxon's EPOS firmware specification
(``docs/domain-facts.md`` §8); the state masks are those of ``canopen.profiles.p402.State402``.
"""

from __future__ import annotations

from enum import Enum, IntEnum, IntFlag
from typing import Any


class ObjectIndex(IntEnum):
    """Object dictionary indices used by the adapter (sub-index 0 unless noted)."""

    DEVICE_TYPE = 0x1000  #: U32 ro; low 16 bits = device profile number (402)
    ERROR_CODE = 0x603F  #: U16 ro; the drive's last error (CiA 301 emergency code)
    CONTROLWORD = 0x6040  #: U16 rw
    STATUSWORD = 0x6041  #: U16 ro
    MODES_OF_OPERATION = 0x6060  #: I8 rw
    MODES_OF_OPERATION_DISPLAY = 0x6061  #: I8 ro
    POSITION_ACTUAL_VALUE = 0x6064  #: I32 ro [counts]
    TARGET_POSITION = 0x607A  #: I32 rw [counts]
    SOFTWARE_POSITION_LIMIT = 0x607D  #: array: sub 1 min, sub 2 max, I32 [counts]
    PROFILE_VELOCITY = 0x6081  #: U32 rw [motor rpm on an EPOS]
    PROFILE_ACCELERATION = 0x6083  #: U32 rw [motor rpm/s on an EPOS]
    PROFILE_DECELERATION = 0x6084  #: U32 rw [motor rpm/s on an EPOS]
    HOMING_METHOD = 0x6098  #: I8 rw
    SUPPORTED_DRIVE_MODES = 0x6502  #: U32 ro; one bit per mode (see :class:`OperationMode`)


#: The device profile number in the low 16 bits of 0x1000 for a CiA 402 drive.
CIA402_PROFILE = 402
#: 0x1000 of a CiA 402 servo drive (additional information 0x0002 = servo), as an EPOS reports.
DEVICE_TYPE_SERVO_DRIVE = 0x0002_0192


class Controlword(IntEnum):
    """Controlword (0x6040) values written by the adapter."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    ENABLE_OPERATION = 0x000F
    START_HOMING = 0x001F  #: enable operation + bit 4 (homing operation start)
    NEW_SETPOINT_ABSOLUTE = 0x003F  #: enable operation + new set-point + change immediately
    NEW_SETPOINT_RELATIVE = 0x005F  #: enable operation + new set-point + relative
    FAULT_RESET = 0x0080  #: acts on the rising edge of bit 7
    HALT = 0x010F  #: enable operation + halt (bit 8): stop with the profile deceleration


class ControlBit(IntFlag):
    """Controlword bits."""

    SWITCH_ON = 1 << 0
    ENABLE_VOLTAGE = 1 << 1
    QUICK_STOP = 1 << 2  #: active low
    ENABLE_OPERATION = 1 << 3
    NEW_SETPOINT = 1 << 4  #: profile position: edge-triggered; homing: start
    CHANGE_IMMEDIATELY = 1 << 5
    RELATIVE = 1 << 6
    FAULT_RESET = 1 << 7
    HALT = 1 << 8


class StatusBit(IntFlag):
    """Statusword bits besides the state bits (whose meaning :class:`Cia402State` decodes)."""

    FAULT = 1 << 3
    TARGET_REACHED = 1 << 10
    SETPOINT_ACKNOWLEDGE = 1 << 12  #: profile position; in homing mode: homing attained
    HOMING_ERROR = 1 << 13  #: homing mode; in profile position: following error


class Cia402State(Enum):
    """Drive states, each with its (statusword mask, value), as in ``canopen``'s ``State402``."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    FAULT = (0x4F, 0x08)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)

    @property
    def mask(self) -> int:
        """The statusword bits that identify the state."""
        return int(self.value[0])

    @property
    def bits(self) -> int:
        """The value of the masked statusword in this state."""
        return int(self.value[1])

    @property
    def label(self) -> str:
        """The state's name as ``canopen.BaseNode402.state`` spells it (``'OPERATION ENABLED'``)."""
        return self.name.replace("_", " ")


def state_from_statusword(statusword: int) -> Cia402State | None:
    """The drive state a statusword shows, or None when it matches no CiA 402 state."""
    for state in Cia402State:
        if statusword & state.mask == state.bits:
            return state
    return None


class OperationMode(IntEnum):
    """Modes of operation (0x6060/0x6061) that the adapter and the simulated drive use."""

    NO_MODE = 0
    PROFILE_POSITION = 1
    PROFILE_VELOCITY = 3
    HOMING = 6

    @property
    def label(self) -> str:
        """The mode's name as ``canopen.BaseNode402.op_mode`` spells it (``'PROFILED POSITION'``)."""
        return _MODE_LABELS[self]

    @property
    def support_bit(self) -> int:
        """The mode's bit in 0x6502 (supported drive modes); 0 for NO_MODE."""
        return _MODE_SUPPORT_BITS[self]


_MODE_LABELS = {
    OperationMode.NO_MODE: "NO MODE",
    OperationMode.PROFILE_POSITION: "PROFILED POSITION",
    OperationMode.PROFILE_VELOCITY: "PROFILED VELOCITY",
    OperationMode.HOMING: "HOMING",
}
_MODE_SUPPORT_BITS = {
    OperationMode.NO_MODE: 0,
    OperationMode.PROFILE_POSITION: 1 << 0,
    OperationMode.PROFILE_VELOCITY: 1 << 2,
    OperationMode.HOMING: 1 << 5,
}


#: (index, name, data type name, access) of each single-variable object :func:`build_cia402_od`
#: creates; the data type names are those of ``canopen.objectdictionary.datatypes``.
_VARIABLES: tuple[tuple[ObjectIndex, str, str, str], ...] = (
    (ObjectIndex.DEVICE_TYPE, "Device type", "UNSIGNED32", "ro"),
    (ObjectIndex.ERROR_CODE, "Error code", "UNSIGNED16", "ro"),
    (ObjectIndex.CONTROLWORD, "Controlword", "UNSIGNED16", "rw"),
    (ObjectIndex.STATUSWORD, "Statusword", "UNSIGNED16", "ro"),
    (ObjectIndex.MODES_OF_OPERATION, "Modes of operation", "INTEGER8", "rw"),
    (ObjectIndex.MODES_OF_OPERATION_DISPLAY, "Modes of operation display", "INTEGER8", "ro"),
    (ObjectIndex.POSITION_ACTUAL_VALUE, "Position actual value", "INTEGER32", "ro"),
    (ObjectIndex.TARGET_POSITION, "Target position", "INTEGER32", "rw"),
    (ObjectIndex.PROFILE_VELOCITY, "Profile velocity", "UNSIGNED32", "rw"),
    (ObjectIndex.PROFILE_ACCELERATION, "Profile acceleration", "UNSIGNED32", "rw"),
    (ObjectIndex.PROFILE_DECELERATION, "Profile deceleration", "UNSIGNED32", "rw"),
    (ObjectIndex.HOMING_METHOD, "Homing method", "INTEGER8", "rw"),
    (ObjectIndex.SUPPORTED_DRIVE_MODES, "Supported drive modes", "UNSIGNED32", "ro"),
)

#: The objects the adapter cannot work without (an EDS lacking one is refused).
REQUIRED_OBJECTS: tuple[ObjectIndex, ...] = (
    ObjectIndex.CONTROLWORD,
    ObjectIndex.STATUSWORD,
    ObjectIndex.MODES_OF_OPERATION,
    ObjectIndex.MODES_OF_OPERATION_DISPLAY,
    ObjectIndex.POSITION_ACTUAL_VALUE,
    ObjectIndex.TARGET_POSITION,
    ObjectIndex.PROFILE_VELOCITY,
    ObjectIndex.PROFILE_ACCELERATION,
    ObjectIndex.SUPPORTED_DRIVE_MODES,
)


def build_cia402_od() -> Any:
    """A ``canopen.ObjectDictionary`` holding the CiA 402 objects of :class:`ObjectIndex`.

    Built in code, as upstream canopen's ``test/test_p402.py::_make_od`` does, so no EDS file is
    needed. Every variable has a default of 0 (0x1000: :data:`DEVICE_TYPE_SERVO_DRIVE`), so a
    ``canopen.LocalNode`` can answer reads of objects nobody has written. 0x607D is an array:
    sub-index 0 (U8, const 2) the number of entries, 1 the minimum and 2 the maximum position
    limit (I32, counts).

    Returns:
        A new ``canopen.ObjectDictionary`` (each call builds a fresh one).

    """
    from canopen.objectdictionary import ObjectDictionary, ODArray, ODVariable, datatypes

    od = ObjectDictionary()
    for index, name, type_name, access in _VARIABLES:
        var = ODVariable(name, int(index))
        var.data_type = getattr(datatypes, type_name)
        var.access_type = access
        var.default = DEVICE_TYPE_SERVO_DRIVE if index is ObjectIndex.DEVICE_TYPE else 0
        od.add_object(var)

    limits = ODArray("Software position limit", int(ObjectIndex.SOFTWARE_POSITION_LIMIT))
    count = ODVariable("Number of entries", int(ObjectIndex.SOFTWARE_POSITION_LIMIT), 0)
    count.data_type = datatypes.UNSIGNED8
    count.access_type = "const"
    count.default = 2
    limits.add_member(count)
    for sub, name in ((1, "Min position limit"), (2, "Max position limit")):
        var = ODVariable(name, int(ObjectIndex.SOFTWARE_POSITION_LIMIT), sub)
        var.data_type = datatypes.INTEGER32
        var.access_type = "rw"
        var.default = 0
        limits.add_member(var)
    od.add_object(limits)
    return od


__all__ = [
    "CIA402_PROFILE",
    "DEVICE_TYPE_SERVO_DRIVE",
    "REQUIRED_OBJECTS",
    "Cia402State",
    "ControlBit",
    "Controlword",
    "ObjectIndex",
    "OperationMode",
    "StatusBit",
    "build_cia402_od",
    "state_from_statusword",
]
