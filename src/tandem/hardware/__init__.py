"""Device interfaces shared by the simulator and (later) the real adapters."""

from tandem.hardware.interfaces import ArmDevice, CableDevice, TrackerDevice, TrackerFrame

__all__ = ["ArmDevice", "CableDevice", "TrackerDevice", "TrackerFrame"]
