"""Device interfaces and the adapters for real devices (each imported only when it is used)."""

from tandem.hardware.interfaces import (
    TIP_TOOL,
    ArmDevice,
    ArmReading,
    CableDevice,
    CableReading,
    DeviceError,
    DeviceFault,
    Pacer,
    ToolPose,
    TrackerDevice,
    TrackerFrame,
)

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
