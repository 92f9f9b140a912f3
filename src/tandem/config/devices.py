"""The ``[devices]`` tables of a run configuration: which arm, cable motor and tracker to use.

Each table has a ``kind``: ``sim`` (the simulator; all three devices then share one simulated
world) or the name of a real adapter. Units are the user's (mm, Hz) and say so in the keys; the
adapters' own settings classes (SI) are built from them.
"""

from __future__ import annotations

import ipaddress
import re
import types
import typing
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from tandem._validate import is_number


def _numeric_or_flag(annotation: Any) -> type | None:
    """``int``, ``float`` or ``bool`` where a field takes only such values (and None), else None."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) is typing.Annotated:
        return _numeric_or_flag(args[0])
    if args and typing.get_origin(annotation) in (typing.Union, types.UnionType):
        kinds = {_numeric_or_flag(a) for a in args}
        return kinds.pop() if len(kinds) == 1 else None
    return annotation if annotation in (int, float, bool) else None


#: One label of a host name (RFC 1123): letters, digits and hyphens, not at either end (and
#: underscores, which /etc/hosts and container networks resolve).
_LABEL = re.compile(r"^(?!-)[A-Za-z0-9_-]{1,63}(?<!-)$")


def check_host(value: str) -> str:
    """An IPv4 or IPv6 address or a host name, without a scheme or a port (else ValueError)."""
    host = value.strip()
    forms = "an IPv4 address (192.168.1.10), an IPv6 address or a host name, without a port"
    if "://" in host or "/" in host:
        raise ValueError(f"must be {forms} or a scheme (http://)")
    try:
        ipaddress.ip_address(host)
        return host
    except ValueError:
        pass
    if re.fullmatch(r"[\d.]+", host):
        raise ValueError(
            f"is not an IPv4 address (four numbers 0-255, without leading zeros); give {forms}"
        )
    if host.startswith("["):
        raise ValueError(f"must be {forms}: an IPv6 address without its brackets")
    if ":" in host:
        raise ValueError(f"must be {forms} (the port is the adapter's own)")
    name = host.removesuffix(".")  # (a fully qualified name may end with its root's dot)
    if len(name) > 253 or not all(_LABEL.match(part) for part in name.split(".")):
        raise ValueError(f"must be {forms}")
    return host


#: A device's or a server's address (:func:`check_host`).
Host = Annotated[str, AfterValidator(check_host)]


class Section(BaseModel):
    """A table of the configuration: unknown keys are errors, values are checked on load.

    A number or a flag written as a string (``kp = "0.5"``) is refused, not converted, and so is
    a flag where a number is asked for (``kp = true`` is not 1); an integer is a float where a
    float is asked for.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _no_quoted_numbers(cls, data: Any) -> Any:
        if isinstance(data, dict):
            for key, value in data.items():
                field = cls.model_fields.get(key) if isinstance(value, str | bool) else None
                kind = _numeric_or_flag(field.annotation) if field is not None else None
                if kind is None:
                    continue
                if isinstance(value, str):
                    raise ValueError(_text_for(key, value, kind))
                if kind is not bool:
                    raise ValueError(
                        f"{key} = {str(value).lower()} must be a number, not true or false"
                    )
        return data


def _text_for(key: str, value: str, kind: type) -> str:
    """Why text where a number (or a flag) is asked for is refused, and what to write."""
    what = "true or false" if kind is bool else "a number"
    stripped = value.strip()
    quoted = stripped.lower() in ("true", "false") if kind is bool else is_number(stripped)
    if quoted:
        hint = "write it without quotes"
    elif kind is not bool and is_number(stripped.replace(",", ".", 1)):
        hint = f"write decimals with a point: {stripped.replace(',', '.', 1)}"
    else:
        return f"{key} = {value!r} must be {what}: that text is not one"
    return f"{key} = {value!r} must be {what}, not text: {hint}"


class SimArmConfig(Section):
    """The simulated UR5 (``speedJ`` servo)."""

    kind: Literal["sim"] = "sim"


class URArmConfig(Section):
    """A Universal Robots arm over RTDE (``ur-rtde``)."""

    kind: Literal["ur_rtde"]
    host: Host = Field(min_length=1, description="the robot controller's address")
    series: Literal["cb3", "e_series"] = "cb3"
    frequency_hz: float | None = Field(None, gt=0, le=500)
    acceleration_rad_s2: float = Field(
        40.0,
        gt=0,
        le=40,
        description="speedJ's acceleration: at least the fastest allowed joint speed times the "
        "rate (the arm reaches and leaves it within a period, as the controller plans)",
    )
    model: Literal["ur5", "ur5e", "ur10"] = "ur5"
    watchdog_hz: float | None = Field(
        None,
        ge=0,
        description="the robot stops when no command arrives at this rate (a stalled host); "
        "default 20 Hz, or half the rate below 40 Hz; at most half the rate; 0: off",
    )
    servo_lag: float = Field(
        0.0,
        ge=0,
        lt=0.5,
        description=(
            "the share of a period's joint motion still set by the velocity at its start "
            "(measure it from a speedJ step response; 0 plans as if the arm followed at once)"
        ),
    )

    def settings(self) -> Any:
        """The adapter's settings."""
        from tandem.hardware.ur import URSeries, URSettings

        return URSettings(
            host=self.host,
            series=URSeries(self.series),
            frequency_hz=self.frequency_hz,
            acceleration_rad_s2=self.acceleration_rad_s2,
            watchdog_hz=self.watchdog_hz,
        )


class SimCableConfig(Section):
    """The simulated cable motor."""

    kind: Literal["sim"] = "sim"


class EPOSCableConfig(Section):
    """A Maxon EPOS over CANopen (``canopen``), profile position mode."""

    kind: Literal["epos"]
    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = Field(1_000_000, gt=0)
    node_id: int = Field(1, ge=1, le=127)
    encoder_counts_per_rev: int = Field(2048, gt=0)
    gear_ratio: float = Field(24.0, gt=0)
    cable_mm_per_rev: float = Field(1.0, gt=0)
    profile_velocity_rpm: int = Field(3000, gt=0)
    profile_acceleration_rpm_s: int = Field(10000, gt=0)
    homing: Literal["current_position", "none"] = "current_position"
    eds_file: str | None = None

    def settings(self, cable_min_mm: float, cable_max_mm: float) -> Any:
        """The adapter's settings, with the software limits of the fixtures' cable range."""
        from tandem.hardware.epos import EPOSSettings, HomingMode

        return EPOSSettings(
            interface=self.interface,
            channel=self.channel,
            bitrate=self.bitrate,
            node_id=self.node_id,
            encoder_counts_per_rev=self.encoder_counts_per_rev,
            gear_ratio=self.gear_ratio,
            cable_mm_per_rev=self.cable_mm_per_rev,
            cable_min_mm=cable_min_mm,
            cable_max_mm=cable_max_mm,
            profile_velocity_rpm=self.profile_velocity_rpm,
            profile_acceleration_rpm_s=self.profile_acceleration_rpm_s,
            homing=HomingMode[self.homing.upper()],
            eds_file=self.eds_file,
        )


class SimTrackerConfig(Section):
    """The simulated optical tracker."""

    kind: Literal["sim"] = "sim"


class NDITrackerConfig(Section):
    """An NDI Polaris/Vega/Aurora (``scikit-surgerynditracker``)."""

    kind: Literal["ndi"]
    model: Literal["polaris", "vega", "aurora"] = "polaris"
    romfiles: list[str] = Field(default_factory=list)
    tool_names: list[str] = Field(default_factory=lambda: ["reference", "tip"])
    reference_tool: str = "reference"
    serial_port: str | int | None = None
    ip_address: Host | None = None
    port: int = Field(8765, ge=1, le=65535)

    def settings(self) -> Any:
        """The adapter's settings (tool names map onto tandem's ``tip``)."""
        from tandem.hardware.ndi import NDIModel, NDISettings

        return NDISettings(
            model=NDIModel(self.model),
            romfiles=tuple(self.romfiles),
            tool_names=tuple(self.tool_names),
            reference_tool=self.reference_tool,
            serial_port=self.serial_port,
            ip_address=self.ip_address,
            port=self.port,
        )


ArmConfig = Annotated[SimArmConfig | URArmConfig, Field(discriminator="kind")]
CableConfig = Annotated[SimCableConfig | EPOSCableConfig, Field(discriminator="kind")]
TrackerConfig = Annotated[SimTrackerConfig | NDITrackerConfig, Field(discriminator="kind")]


class DevicesSection(Section):
    """The arm, the cable motor and the tracker."""

    arm: ArmConfig = SimArmConfig()
    cable: CableConfig = SimCableConfig()
    tracker: TrackerConfig = SimTrackerConfig()

    @property
    def simulated(self) -> bool:
        """Whether the devices are the simulator's."""
        return self.arm.kind == "sim"

    def kinds(self) -> dict[str, str]:
        """``{"arm": kind, ...}``."""
        return {"arm": self.arm.kind, "cable": self.cable.kind, "tracker": self.tracker.kind}
