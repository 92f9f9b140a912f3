"""The EPOS cable adapter against a simulated CiA 402 drive, over a real CANopen exchange.

Each test connects two ``canopen.Network`` objects to its own python-can ``virtual`` channel in
this process: the adapter on one, the :class:`SimulatedCiA402Drive` (a ``canopen.LocalNode``) on
the other. Every SDO transfer is real; nothing in canopen is mocked.
"""

from __future__ import annotations

import itertools
import logging
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import canopen
import pytest
from canopen.profiles.p402 import OperationMode as CanopenOperationMode
from canopen.profiles.p402 import State402

from tandem.errors import InvalidInputError
from tandem.hardware.cia402_od import (
    Cia402State,
    Controlword,
    ObjectIndex,
    OperationMode,
    StatusBit,
    build_cia402_od,
)
from tandem.hardware.epos import EPOSCable, EPOSSettings, HomingMode
from tandem.hardware.interfaces import CableDevice, DeviceError, DeviceFault
from tandem.sim.cia402_drive import SimulatedCiA402Drive
from tandem.units import m_from_mm

TIMEOUT_S = 0.2  # state timeout in tests: failures show within a fraction of a second
DEFAULTS = EPOSSettings(state_timeout_s=TIMEOUT_S)
COUNTS_PER_MM = 49_152
_channels = itertools.count()


def mm(value_mm: float) -> float:
    return float(m_from_mm(value_mm))


@pytest.fixture
def channel(request: pytest.FixtureRequest) -> str:
    return f"tandem-epos-{request.node.name}-{next(_channels)}"


def _network(channel: str) -> canopen.Network:
    network = canopen.Network()
    network.NOTIFIER_SHUTDOWN_TIMEOUT = 0.0
    network.connect(channel=channel, interface="virtual")
    return network


@pytest.fixture
def master(channel: str) -> Iterator[canopen.Network]:
    """The adapter's side of the bus."""
    network = _network(channel)
    yield network
    network.disconnect()


@pytest.fixture
def drive_net(channel: str) -> Iterator[canopen.Network]:
    """The simulated drive's side of the same bus."""
    network = _network(channel)
    yield network
    network.disconnect()


@pytest.fixture
def drive(drive_net: canopen.Network) -> SimulatedCiA402Drive:
    return SimulatedCiA402Drive(drive_net, node_id=1)


@pytest.fixture
def cable(master: canopen.Network, drive: SimulatedCiA402Drive) -> Iterator[EPOSCable]:
    device = EPOSCable(DEFAULTS, network=master)
    yield device
    device.close()


# --------------------------------------------------------------------------- settings


def test_defaults_give_49152_counts_per_mm_both_ways() -> None:
    s = EPOSSettings()
    assert s.counts_per_m == 49_152_000.0
    assert s.counts_from_m(mm(1.0)) == COUNTS_PER_MM
    assert s.counts_from_m(mm(2.5)) == 122_880
    assert s.m_from_counts(COUNTS_PER_MM) == pytest.approx(1e-3, rel=1e-15)
    assert s.m_from_counts(-122_880) == pytest.approx(-2.5e-3, rel=1e-15)
    count_m = 1.0 / s.counts_per_m
    assert s.counts_from_m(0.4 * count_m) == 0 and s.counts_from_m(0.6 * count_m) == 1


def test_a_count_coarser_than_a_micrometre_names_the_three_settings() -> None:
    """cable_mm_per_rev = 1000 was accepted: 20 µm a count, five ticks' cable steps in one."""
    EPOSSettings(encoder_counts_per_rev=2048, gear_ratio=1.0, cable_mm_per_rev=2.0)  # 0.98 µm
    with pytest.raises(InvalidInputError, match=r"one count is 1\.03 µm") as info:
        EPOSSettings(encoder_counts_per_rev=2048, gear_ratio=1.0, cable_mm_per_rev=2.1)
    assert "encoder_counts_per_rev = 2048 and gear_ratio = 1" in str(info.value)


def test_conversion_follows_gear_and_encoder() -> None:
    s = EPOSSettings(encoder_counts_per_rev=4000, gear_ratio=10.0, cable_mm_per_rev=2.0)
    assert s.counts_from_m(mm(1.0)) == 20_000  # 4000 · 10 / 2 mm


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("interface", ""),
        ("channel", " "),
        ("bitrate", 123_456),
        ("bitrate", 1e6),
        ("node_id", 0),
        ("node_id", 128),
        ("node_id", True),
        ("encoder_counts_per_rev", 0),
        ("gear_ratio", -24.0),
        ("gear_ratio", float("nan")),
        ("cable_mm_per_rev", 0.0),
        ("cable_mm_per_rev", 1000.0),  # 20 µm a count (metres per revolution given as mm?)
        ("cable_min_mm", -1.0),
        ("cable_max_mm", 0.005),  # metres given as millimetres
        ("cable_max_mm", float("inf")),
        ("profile_velocity_rpm", 0),
        ("profile_velocity_rpm", 50_000),
        ("profile_velocity_rpm", 1000.0),
        ("profile_acceleration_rpm_s", -1),
        ("homing", "current"),
        ("eds_file", "/nonexistent/epos.eds"),
        ("state_timeout_s", 0.0),
    ],
)
def test_settings_validation_names_field_and_value(field: str, value: object) -> None:
    with pytest.raises(InvalidInputError, match=rf"^{field} must be") as info:
        EPOSSettings(**{field: value})
    assert repr(value) in str(info.value)


def test_settings_refuse_min_above_max_and_nonzero_min_when_homing() -> None:
    with pytest.raises(InvalidInputError, match=r"cable_min_mm must be below cable_max_mm"):
        EPOSSettings(cable_min_mm=5.0, cable_max_mm=5.0, homing=HomingMode.NONE)
    with pytest.raises(InvalidInputError, match=r"homing sets the cable to 0 mm"):
        EPOSSettings(cable_min_mm=1.0, homing=HomingMode.CURRENT_POSITION)
    assert EPOSSettings(cable_min_mm=1.0, homing=HomingMode.NONE).cable_min_m == mm(1.0)


def test_our_state_masks_and_mode_names_are_canopens() -> None:
    for state in Cia402State:
        assert State402.SW_MASK[state.label] == state.value
    for mode in OperationMode:
        assert CanopenOperationMode.NAME2CODE[mode.label] == int(mode)
        assert CanopenOperationMode.SUPPORTED[mode.label] == mode.support_bit


# --------------------------------------------------------------------------- bring-up


def test_connect_enables_profile_position_and_writes_profile(
    cable: EPOSCable, drive: SimulatedCiA402Drive
) -> None:
    """The adapter walks the state machine to OPERATION ENABLED and confirms the mode."""
    assert isinstance(cable, CableDevice)
    assert drive.state is Cia402State.OPERATION_ENABLED
    assert cable.node.state == "OPERATION ENABLED"  # read over the bus by canopen
    assert cable.node.op_mode == "PROFILED POSITION"
    assert drive.mode is OperationMode.PROFILE_POSITION
    assert drive.profile_velocity_rpm == DEFAULTS.profile_velocity_rpm
    assert drive.software_limits_counts == (0, 5 * COUNTS_PER_MM)
    assert cable.latched_error is None


def test_canopen_s_sdo_fallback_warnings_are_not_shown(
    master: canopen.Network, drive: SimulatedCiA402Drive, caplog: pytest.LogCaptureFixture
) -> None:
    """SDO is the adapter's design: --check printed 46 "fallback to SDO" warnings at connect."""
    with caplog.at_level(logging.WARNING, logger="canopen"):
        device = EPOSCable(DEFAULTS, network=master)
        device.read()
        device.close()
    assert not [r for r in caplog.records if "fallback to SDO" in r.getMessage()]


def test_homing_at_current_position_zeroes_the_position(
    master: canopen.Network, drive_net: canopen.Network
) -> None:
    drive = SimulatedCiA402Drive(drive_net, position_counts=3 * COUNTS_PER_MM)
    cable = EPOSCable(DEFAULTS, network=master)
    try:
        assert drive.position_counts == 0
        assert cable.read().length_m == 0.0
        assert Controlword.START_HOMING in drive.controlwords
        assert drive.mode is OperationMode.PROFILE_POSITION  # back after homing
    finally:
        cable.close()


def test_without_homing_the_position_is_kept(
    master: canopen.Network, drive_net: canopen.Network
) -> None:
    counts = 12_345
    drive = SimulatedCiA402Drive(drive_net, position_counts=counts)
    cable = EPOSCable(
        EPOSSettings(homing=HomingMode.NONE, state_timeout_s=TIMEOUT_S), network=master
    )
    try:
        assert cable.read().length_m == pytest.approx(counts / 49_152_000.0, rel=1e-12)
        assert Controlword.START_HOMING not in drive.controlwords
    finally:
        cable.close()


@pytest.mark.parametrize(("position_mm", "shown"), [(6.0, "6.0000 mm"), (-1.0, "-1.0000 mm")])
def test_position_outside_the_limits_at_connect_is_refused(
    master: canopen.Network, drive_net: canopen.Network, position_mm: float, shown: str
) -> None:
    drive = SimulatedCiA402Drive(drive_net, position_counts=round(position_mm * COUNTS_PER_MM))
    settings = EPOSSettings(homing=HomingMode.NONE, state_timeout_s=TIMEOUT_S)
    with pytest.raises(DeviceError) as info:
        EPOSCable(settings, network=master)
    assert info.value.fault is DeviceFault.CONFIGURATION
    assert shown in str(info.value) and "[0.0000, 5.0000] mm" in str(info.value)
    assert drive.state is Cia402State.SWITCH_ON_DISABLED  # never enabled
    assert drive.target_writes == ()
    assert 1 not in master  # the node was removed again


def test_swallowed_op_mode_timeout_is_caught(
    master: canopen.Network, drive_net: canopen.Network, caplog: pytest.LogCaptureFixture
) -> None:
    """The canopen library only logs that 0x6061 did not follow; the adapter raises."""
    drive = SimulatedCiA402Drive(drive_net)
    drive.ignore_mode_changes = True
    with caplog.at_level(logging.WARNING, logger="canopen"), pytest.raises(DeviceError) as info:
        EPOSCable(DEFAULTS, network=master)
    assert info.value.fault is DeviceFault.CONFIGURATION
    assert "PROFILED POSITION" in str(info.value) and "NO MODE" in str(info.value)
    assert any("Timeout setting node" in r.getMessage() for r in caplog.records)
    assert drive.state is not Cia402State.OPERATION_ENABLED  # the mode is set before enabling


def test_a_drive_without_profile_position_is_refused(
    master: canopen.Network, drive_net: canopen.Network
) -> None:
    drive = SimulatedCiA402Drive(drive_net, supported_modes=[OperationMode.PROFILE_VELOCITY])
    with pytest.raises(DeviceError, match=r"setting mode PROFILED POSITION: .*not") as info:
        EPOSCable(DEFAULTS, network=master)
    assert info.value.fault is DeviceFault.CONFIGURATION
    assert drive.state is Cia402State.SWITCH_ON_DISABLED


def test_fault_present_at_connect_is_cleared(
    master: canopen.Network, drive_net: canopen.Network
) -> None:
    drive = SimulatedCiA402Drive(drive_net)
    drive.inject_fault(0x3210)
    cable = EPOSCable(DEFAULTS, network=master)
    try:
        assert drive.state is Cia402State.OPERATION_ENABLED and drive.error_code == 0
    finally:
        cable.close()


def test_a_node_that_is_not_a_drive_is_refused(
    master: canopen.Network, drive_net: canopen.Network
) -> None:
    od = build_cia402_od()
    od[ObjectIndex.DEVICE_TYPE].default = 0x000F_0191  # CiA 401: generic I/O
    SimulatedCiA402Drive(drive_net, od=od)
    with pytest.raises(DeviceError, match=r"0x000F0191, not a CiA 402 drive") as info:
        EPOSCable(DEFAULTS, network=master)
    assert info.value.fault is DeviceFault.CONFIGURATION


def test_no_drive_on_the_bus_is_a_timeout(master: canopen.Network) -> None:
    with pytest.raises(DeviceError, match=r"no answer from node 1") as info:
        EPOSCable(DEFAULTS, network=master)
    assert info.value.fault is DeviceFault.TIMEOUT


def test_eds_file_is_used_and_checked(
    master: canopen.Network, drive: SimulatedCiA402Drive, tmp_path: Path
) -> None:
    full = tmp_path / "drive.eds"
    canopen.export_od(build_cia402_od(), str(full))
    cable = EPOSCable(EPOSSettings(eds_file=str(full), state_timeout_s=TIMEOUT_S), network=master)
    cable.close()
    assert drive.state is Cia402State.READY_TO_SWITCH_ON  # enabled, then shut down by close()

    od = build_cia402_od()
    del od.indices[ObjectIndex.SUPPORTED_DRIVE_MODES]
    partial = tmp_path / "partial.eds"
    canopen.export_od(od, str(partial))
    with pytest.raises(DeviceError, match=r"lacks 0x6502 SUPPORTED_DRIVE_MODES") as info:
        EPOSCable(EPOSSettings(eds_file=str(partial), state_timeout_s=TIMEOUT_S), network=master)
    assert info.value.fault is DeviceFault.CONFIGURATION


def test_the_adapter_opens_its_own_network(
    channel: str, drive: SimulatedCiA402Drive, drive_net: canopen.Network
) -> None:
    settings = EPOSSettings(interface="virtual", channel=channel, state_timeout_s=TIMEOUT_S)
    cable = EPOSCable(settings)
    cable.command_length(mm(1.0))
    assert drive.target_writes == (COUNTS_PER_MM,)
    cable.close()
    assert cable._network.bus is None  # it disconnected the network it opened


def test_a_bus_that_cannot_be_opened_is_disconnected() -> None:
    settings = EPOSSettings(interface="socketcan", channel="tandem-no-such-can9")
    with pytest.raises(DeviceError, match=r"'socketcan'.*'tandem-no-such-can9'") as info:
        EPOSCable(settings)
    assert info.value.fault is DeviceFault.DISCONNECTED
    with pytest.raises(DeviceError, match=r"interface 'no-such-interface'") as info:
        EPOSCable(EPOSSettings(interface="no-such-interface"))
    assert info.value.fault is DeviceFault.CONFIGURATION


def test_missing_canopen_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "canopen", None)  # `import canopen` now fails
    with pytest.raises(DeviceError, match=r"pip install 'tandem\[hardware\]'") as info:
        EPOSCable(DEFAULTS)
    assert info.value.fault is DeviceFault.CONFIGURATION


# --------------------------------------------------------------------------- commands


def test_command_writes_target_and_the_position_follows(
    cable: EPOSCable, drive: SimulatedCiA402Drive
) -> None:
    cable.command_length(mm(2.5))
    assert drive.target_writes == (2.5 * COUNTS_PER_MM,)
    assert drive.controlwords[-2:] == (Controlword.NEW_SETPOINT_ABSOLUTE, 0x000F)
    assert drive.position_counts == 0  # nothing moves until simulated time passes

    drive.advance(0.1)  # rpm · 2048 counts/rev / 60 s · 0.1 s
    before = time.monotonic()
    reading = cable.read()
    moved = DEFAULTS.profile_velocity_rpm * 2048 / 60 * 0.1 / COUNTS_PER_MM
    assert moved < 2.5
    assert reading.length_m == pytest.approx(mm(moved), abs=2e-8)
    assert before <= reading.time_s <= time.monotonic()

    drive.advance(10.0)
    assert cable.read().length_m == pytest.approx(mm(2.5), abs=1e-12)
    assert drive.statusword & StatusBit.TARGET_REACHED

    cable.command_length(mm(1.0))  # a second set-point: bit 4 rose again
    drive.advance(10.0)
    assert drive.position_counts == COUNTS_PER_MM


@pytest.mark.parametrize(
    ("length_m", "shown"),
    [(mm(5.001), "5.0010 mm"), (mm(-0.01), "-0.0100 mm"), (5.0, "5000.0000 mm")],
)
def test_out_of_limit_command_is_refused_and_nothing_written(
    cable: EPOSCable, drive: SimulatedCiA402Drive, length_m: float, shown: str
) -> None:
    requests = drive.sdo_requests
    with pytest.raises(DeviceError) as info:
        cable.command_length(length_m)
    assert info.value.fault is DeviceFault.COMMAND_REJECTED
    assert shown in str(info.value) and "[0.0000, 5.0000] mm" in str(info.value)
    assert drive.target_writes == () and drive.sdo_requests == requests
    cable.command_length(mm(5.0))  # the limit itself is allowed; a refusal does not latch
    assert drive.target_writes == (5 * COUNTS_PER_MM,)


def test_a_command_within_the_models_tolerance_of_a_limit_is_sent_as_the_limits_count(
    cable: EPOSCable, drive: SimulatedCiA402Drive
) -> None:
    """Within 100 nm (five counts) of a limit is the limit; farther is refused.

    A solver's -1e-32 m at 0, and a holding tick's set-point a few counts beyond a limit (the
    encoder's standstill jitter read back, which the CDM model accepts as a reading).
    """
    count = 1.0 / (COUNTS_PER_MM * 1e3)  # [m]
    top = 5 * COUNTS_PER_MM
    for length_m in (-1.6e-32, -count, -4.9 * count, mm(5.0) + count, mm(5.0) + 0.4 * count):
        cable.command_length(length_m)
    assert drive.target_writes == (0, 0, 0, top, top)
    for length_m in (-6 * count, mm(5.0) + 6 * count, 1e305, -1e305, float("inf")):
        with pytest.raises(DeviceError, match="outside the software limits"):
            cable.command_length(length_m)
    assert drive.target_writes == (0, 0, 0, top, top)


def test_nan_command_is_refused(cable: EPOSCable, drive: SimulatedCiA402Drive) -> None:
    with pytest.raises(DeviceError, match="outside the software limits"):
        cable.command_length(float("nan"))
    assert drive.target_writes == ()


def test_drive_fault_is_reported_latched_and_reset(
    cable: EPOSCable, drive: SimulatedCiA402Drive
) -> None:
    cable.command_length(mm(2.0))
    drive.advance(0.05)
    drive.inject_fault(0x8611)
    with pytest.raises(DeviceError, match=r"error code 0x8611 \(monitoring\)") as info:
        cable.read()
    assert info.value.fault is DeviceFault.DRIVE_FAULT

    requests, writes = drive.sdo_requests, drive.target_writes
    with pytest.raises(DeviceError, match=r"without contacting the drive") as info:
        cable.command_length(mm(1.0))
    assert info.value.fault is DeviceFault.DRIVE_FAULT
    assert drive.sdo_requests == requests and drive.target_writes == writes

    cable.reset_fault()
    assert drive.state is Cia402State.OPERATION_ENABLED and cable.latched_error is None
    assert cable.node.state == "OPERATION ENABLED"
    held = drive.position_counts
    drive.advance(1.0)
    assert drive.position_counts == held  # re-enabling holds; the old set-point is gone
    cable.command_length(mm(1.0))
    drive.advance(10.0)
    assert cable.read().length_m == pytest.approx(mm(1.0), abs=1e-12)


def test_reset_fault_fails_while_the_cause_persists(
    cable: EPOSCable, drive: SimulatedCiA402Drive
) -> None:
    drive.inject_fault(0x2310, persistent=True)
    with pytest.raises(DeviceError, match=r"stays in FAULT.*0x2310 \(current\)") as info:
        cable.reset_fault()
    assert info.value.fault is DeviceFault.DRIVE_FAULT
    with pytest.raises(DeviceError, match="latched"):
        cable.command_length(mm(1.0))
    drive.clear_fault_cause()
    cable.reset_fault()
    cable.command_length(mm(1.0))
    assert drive.target_writes == (COUNTS_PER_MM,)


def test_a_drive_that_left_operation_enabled_refuses_commands(
    cable: EPOSCable, drive: SimulatedCiA402Drive
) -> None:
    drive.node.sdo[ObjectIndex.CONTROLWORD].raw = Controlword.QUICK_STOP  # e.g. a panel button
    assert drive.state is Cia402State.QUICK_STOP_ACTIVE
    with pytest.raises(DeviceError, match=r"QUICK STOP ACTIVE.*not OPERATION ENABLED") as info:
        cable.command_length(mm(1.0))
    assert info.value.fault is DeviceFault.DRIVE_FAULT
    assert drive.state is Cia402State.QUICK_STOP_ACTIVE and drive.target_writes == ()
    drive.advance(10.0)
    assert drive.position_counts == 0
    cable.reset_fault()
    cable.command_length(mm(1.0))
    drive.advance(10.0)
    assert drive.position_counts == COUNTS_PER_MM


def test_lost_drive_is_a_timeout_and_latches(
    cable: EPOSCable,
    drive: SimulatedCiA402Drive,
    master: canopen.Network,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    drive.detach()  # the drive stops answering
    with pytest.raises(DeviceError, match=r"no answer from node 1 on socketcan/can0") as info:
        cable.read()
    assert info.value.fault is DeviceFault.TIMEOUT
    sent: list[int] = []
    send = master.send_message
    monkeypatch.setattr(
        master, "send_message", lambda can_id, *a, **k: (sent.append(can_id), send(can_id, *a, **k))
    )
    with pytest.raises(DeviceError, match="latched") as info:
        cable.command_length(mm(1.0))
    assert info.value.fault is DeviceFault.TIMEOUT
    assert sent == []  # refused at once: not one frame sent to the drive
    cable.stop()  # never raises, even without an answer


# --------------------------------------------------------------------------- stop and close


def test_stop_halts_and_close_disables(cable: EPOSCable, drive: SimulatedCiA402Drive) -> None:
    cable.command_length(mm(2.5))
    drive.advance(0.1)
    cable.stop()
    assert drive.controlwords[-1] == Controlword.HALT and drive.halted
    assert drive.state is Cia402State.OPERATION_ENABLED  # holds the cable under control
    held = drive.position_counts
    drive.advance(1.0)
    assert drive.position_counts == held
    cable.stop()  # idempotent
    assert drive.controlwords[-2:] == (Controlword.HALT, Controlword.HALT)

    cable.close()
    assert drive.state is Cia402State.READY_TO_SWITCH_ON  # power stage off
    count = len(drive.controlwords)
    cable.stop()
    cable.stop()
    cable.close()
    assert len(drive.controlwords) == count  # nothing sent after close
    with pytest.raises(DeviceError, match="closed") as info:
        cable.read()
    assert info.value.fault is DeviceFault.DISCONNECTED


def test_stop_does_not_enable_a_drive_that_is_not_enabled(
    cable: EPOSCable, drive: SimulatedCiA402Drive
) -> None:
    """0x010F would enable a drive in SWITCHED ON or leave QUICK STOP ACTIVE: stop() skips it."""
    drive.node.sdo[ObjectIndex.CONTROLWORD].raw = Controlword.SWITCH_ON  # disable operation
    assert drive.state is Cia402State.SWITCHED_ON
    count = len(drive.controlwords)
    cable.stop()
    assert drive.state is Cia402State.SWITCHED_ON and len(drive.controlwords) == count


def test_command_after_stop_releases_the_halt(
    cable: EPOSCable, drive: SimulatedCiA402Drive
) -> None:
    cable.stop()
    cable.command_length(mm(0.5))
    assert not drive.halted
    drive.advance(10.0)
    assert drive.position_counts == COUNTS_PER_MM // 2
