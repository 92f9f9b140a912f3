"""The UR adapter against fakes that behave as ur_rtde's docs and sources say (no robot, no URSim).

The fakes follow ``src/rtde_control_interface.cpp``: on a protective or emergency stop, or once the
control script has ended, ``sendCommand`` prints "RTDE control script is not running!" to stderr
and the command returns False; nothing raises. ``isConnected()`` stays True through a stop.
"""

from __future__ import annotations

import socket
import sys
import time
import types
from dataclasses import dataclass, field
from datetime import timedelta

import numpy as np
import pytest

from tandem.errors import InvalidInputError, TandemError
from tandem.hardware import ArmDevice, DeviceError, DeviceFault, Pacer
from tandem.hardware import ur as ur_module
from tandem.hardware.ur import RobotMode, URArm, URPacer, URSeries, URSettings, probe_rtde

NOT_RUNNING = "RTDEControlInterface: RTDE control script is not running!"
_LIVE = object()


@dataclass
class Robot:
    """The controller state the fakes share."""

    q: np.ndarray = field(default_factory=lambda: np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0]))
    qd: np.ndarray = field(default_factory=lambda: np.zeros(6))
    mode: int = RobotMode.RUNNING
    protective: bool = False
    emergency: bool = False
    connected: bool = True
    script_running: bool = True
    calls: list[str] = field(default_factory=list)
    timestamp: float | None = None  # the controller's data time [s]; None: always fresh

    @property
    def accepts(self) -> bool:
        return self.connected and self.script_running and not (self.protective or self.emergency)

    def protective_stop(self) -> None:
        self.protective, self.script_running, self.qd = True, False, np.zeros(6)


class FakeControl:
    """``RTDEControlInterface``: ``speedJ`` integrates qd into the shared q over ``time``."""

    def __init__(self, robot: Robot, *, raising: frozenset[str] = frozenset()) -> None:
        self.robot = robot
        self.raising = raising  # methods that raise RuntimeError, as a broken library might
        self.sent: list[tuple[list[float], float, float]] = []
        self.wait_starts: list[timedelta] = []
        self.wait_called_s: list[float] = []  # host monotonic time when waitPeriod was entered
        self.watchdog_hz: float | None = None
        self.kicked_s = 0.0
        self.enforce_watchdog = False  # trip on a late kick (only where a test stalls on purpose)

    def _call(self, name: str) -> None:
        self.robot.calls.append(name)
        if name in self.raising:
            raise RuntimeError(f"fake {name} failure")

    def _command(self) -> bool:
        if not self.robot.accepts:
            print(NOT_RUNNING, file=sys.stderr)
            return False
        return True

    def speedJ(self, qd: list[float], acceleration: float = 0.5, time: float = 0.0) -> bool:
        self._call("speedJ")
        self.sent.append((qd, acceleration, time))
        if not self._command():
            return False
        self.robot.qd = np.array(qd)
        self.robot.q = self.robot.q + self.robot.qd * time
        return True

    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        self._call("setWatchdog")
        self.watchdog_hz = min_frequency
        self.kicked_s = time.monotonic()
        return self.robot.accepts

    def kickWatchdog(self) -> bool:
        """As the control script: no kick for 1 / min_frequency s has stopped the control."""
        self._call("kickWatchdog")
        now = time.monotonic()
        late = self.watchdog_hz is not None and now - self.kicked_s > 1.0 / self.watchdog_hz
        if late and self.enforce_watchdog:
            self.robot.script_running, self.robot.qd = False, np.zeros(6)
        self.kicked_s = now
        return True

    def speedStop(self, a: float = 10.0) -> bool:
        self._call("speedStop")
        ok = self._command()
        self.robot.qd = np.zeros(6)
        return ok

    def stopScript(self) -> None:
        self._call("stopScript")
        self._command()
        self.robot.script_running = False

    def reuploadScript(self) -> bool:
        self._call("reuploadScript")
        if self.robot.protective or self.robot.emergency:
            return False
        self.robot.script_running = True
        return True

    def initPeriod(self) -> timedelta:
        self._call("initPeriod")
        return timedelta(seconds=time.monotonic())

    def waitPeriod(self, t_cycle_start: timedelta) -> None:
        self._call("waitPeriod")
        self.wait_called_s.append(time.monotonic())
        self.wait_starts.append(t_cycle_start)
        end_s = t_cycle_start.total_seconds() + 1.0 / 125.0
        time.sleep(max(0.0, end_s - time.monotonic()))

    def isConnected(self) -> bool:
        return self.robot.connected

    def disconnect(self) -> None:
        self._call("control.disconnect")


class FakeReceive:
    """``RTDEReceiveInterface``: reads the shared q and flags."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.q_override: object = _LIVE  # what getActualQ returns instead of the shared q

    def getActualQ(self) -> object:
        return list(self.robot.q) if self.q_override is _LIVE else self.q_override

    def getActualQd(self) -> list[float]:
        return list(self.robot.qd)

    def getRobotMode(self) -> int:
        return int(self.robot.mode)

    def isProtectiveStopped(self) -> bool:
        return self.robot.protective

    def isEmergencyStopped(self) -> bool:
        return self.robot.emergency

    def isConnected(self) -> bool:
        return self.robot.connected

    def getTimestamp(self) -> float:
        """The controller's clock: the host's, unless the test froze it."""
        return time.monotonic() if self.robot.timestamp is None else self.robot.timestamp

    def disconnect(self) -> None:
        self.robot.calls.append("receive.disconnect")


class FakeDashboard:
    """``DashboardClient``: unlocks a protective stop unless told to refuse (UR's 5 s rule)."""

    def __init__(self, robot: Robot, *, refuse: bool = False) -> None:
        self.robot, self.refuse, self.connected = robot, refuse, False

    def connect(self) -> None:
        self.robot.calls.append("dashboard.connect")
        self.connected = True

    def isConnected(self) -> bool:
        return self.connected

    def unlockProtectiveStop(self) -> None:
        self.robot.calls.append("unlockProtectiveStop")
        if self.refuse:
            raise RuntimeError("Unlock protective stop failure: Cannot unlock until 5s after")
        self.robot.protective = False

    def disconnect(self) -> None:
        self.robot.calls.append("dashboard.disconnect")


@pytest.fixture
def robot() -> Robot:
    return Robot()


def make_arm(robot: Robot, **settings: object) -> tuple[URArm, FakeControl]:
    control = FakeControl(robot)
    arm = URArm(
        URSettings(host="ur5.test", **settings),  # type: ignore[arg-type]
        control=control,
        receive=FakeReceive(robot),
        dashboard=FakeDashboard(robot),
    )
    return arm, control


def stops_in(calls: list[str]) -> list[str]:
    return [c for c in calls if c in ("speedStop", "stopScript")]


# -- settings ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("series", "frequency_hz", "rate_hz"),
    [
        (URSeries.CB3, None, 125.0),
        (URSeries.E_SERIES, None, 500.0),
        (URSeries.E_SERIES, 250, 250.0),
    ],
)
def test_settings_resolve_the_rate(
    series: URSeries, frequency_hz: float | None, rate_hz: float
) -> None:
    """None takes the series' RTDE rate; an explicit rate is kept; the period is its inverse."""
    s = URSettings(host="h", series=series, frequency_hz=frequency_hz)
    assert s.rate_hz == rate_hz
    assert s.period_s == pytest.approx(1.0 / rate_hz)


@pytest.mark.parametrize(
    ("field_name", "value", "allowed"),
    [
        ("frequency_hz", 0.0, "> 0"),
        ("frequency_hz", -5.0, "> 0"),
        ("frequency_hz", float("nan"), "finite"),
        ("frequency_hz", 500.0, "125"),  # above the CB3 rate
        ("acceleration_rad_s2", 0.0, "> 0"),
        ("acceleration_rad_s2", 50.0, "40"),
        ("max_speed_rad_s", 180.0, "3.14"),  # degrees by mistake
        ("max_speed_rad_s", -1.0, "> 0"),
        ("host", "", "non-empty"),
        ("series", "cb3", "URSeries.CB3"),
    ],
)
def test_settings_errors_name_field_value_and_limit(
    field_name: str, value: object, allowed: str
) -> None:
    """Each bad field raises InvalidInputError naming the field, the value and what is allowed."""
    with pytest.raises(InvalidInputError) as info:
        URSettings(**{"host": "h", field_name: value})  # type: ignore[arg-type]
    text = str(info.value)
    assert field_name in text and repr(value) in text and allowed in text


def test_e_series_allows_500_hz() -> None:
    """The rate limit depends on the series: 500 Hz is fine for an e-Series."""
    assert URSettings(host="h", series=URSeries.E_SERIES, frequency_hz=500.0).rate_hz == 500.0


# -- protocols and reading ---------------------------------------------------------------------


def test_urarm_and_pacer_satisfy_the_protocols(robot: Robot) -> None:
    """URArm is an ArmDevice and its pacer a Pacer (runtime_checkable), named "ur"."""
    arm, _ = make_arm(robot)
    assert isinstance(arm, ArmDevice)
    assert isinstance(arm.pacer(), Pacer)
    assert arm.name == "ur"


def test_read_gives_float_arrays_of_the_controller_values(robot: Robot) -> None:
    """read() returns (6,) float64 q [rad] and qd [rad/s] equal to the library's lists, stamped now."""
    robot.qd = np.array([0.1, 0, 0, 0, 0, -0.2])
    arm, _ = make_arm(robot)
    before = time.monotonic()
    reading = arm.read()
    after = time.monotonic()
    assert reading.q.shape == (6,) and reading.q.dtype == np.float64
    assert reading.qd.shape == (6,) and reading.qd.dtype == np.float64
    np.testing.assert_array_equal(reading.q, robot.q)
    np.testing.assert_array_equal(reading.qd, robot.qd)
    assert before <= reading.time_s <= after


@pytest.mark.parametrize("bad_q", [[], [0.0] * 5, [0.0] * 5 + [float("nan")], None])
def test_read_refuses_malformed_data(robot: Robot, bad_q: object) -> None:
    """An empty, short, NaN or missing joint vector is a DISCONNECTED error quoting what came back."""
    receive = FakeReceive(robot)
    receive.q_override = bad_q
    arm = URArm(URSettings(host="h"), control=FakeControl(robot), receive=receive)
    with pytest.raises(DeviceError) as info:
        arm.read()
    assert info.value.fault is DeviceFault.DISCONNECTED
    assert "getActualQ" in str(info.value) and "6 finite values" in str(info.value)


# -- streaming -----------------------------------------------------------------------------------


def test_command_sends_speedj_with_settings_and_moves_q(robot: Robot) -> None:
    """The speedJ call gets a list of floats [rad/s], the acceleration and 1/frequency; q advances qd·dt."""
    arm, control = make_arm(robot, frequency_hz=100.0, acceleration_rad_s2=1.2)
    q0 = robot.q.copy()
    qd = np.array([0.1, -0.2, 0.3, 0.0, 0.05, -0.05])
    for _ in range(10):
        arm.command_velocity(qd)
    qd_sent, accel, dt = control.sent[-1]
    assert isinstance(qd_sent, list) and all(type(v) is float for v in qd_sent)
    assert qd_sent == qd.tolist() and accel == 1.2 and dt == pytest.approx(0.01)
    np.testing.assert_allclose(arm.read().q, q0 + 10 * qd * 0.01)


@pytest.mark.parametrize(
    ("qd", "text"),
    [
        (np.zeros(5), "shape (6,)"),
        ([0, 0, float("nan"), 0, 0, 0], "finite"),
        ([0, 0, 0, 0, 3.5, 0], "joints [4]"),  # 200 deg/s passed as rad/s, say
    ],
)
def test_bad_command_is_refused_decelerated_and_latched(
    robot: Robot, qd: object, text: str
) -> None:
    """A bad qd is never sent: InvalidInputError, a speedStop, and every later command refused."""
    arm, control = make_arm(robot)
    arm.command_velocity(np.full(6, 0.1))
    with pytest.raises(InvalidInputError, match="qd") as info:
        arm.command_velocity(qd)  # type: ignore[arg-type]
    assert text in str(info.value)
    assert robot.calls[-1] == "speedStop" and len(control.sent) == 1
    with pytest.raises(DeviceError) as later:
        arm.command_velocity(np.zeros(6))
    assert later.value.fault is DeviceFault.COMMAND_REJECTED and len(control.sent) == 1


def test_max_speed_is_a_setting(robot: Robot) -> None:
    """A lower max_speed_rad_s refuses what the default would send."""
    arm, control = make_arm(robot, max_speed_rad_s=0.5)
    with pytest.raises(InvalidInputError, match=r"0\.5 rad/s"):
        arm.command_velocity([0.6, 0, 0, 0, 0, 0])
    assert control.sent == []


def stream_until_error(arm: URArm, fail_at: int, trigger: object) -> tuple[int, DeviceError]:
    """Stream 0.1 rad/s for up to 20 ticks, calling ``trigger()`` before tick ``fail_at``."""
    for tick in range(20):
        if tick == fail_at:
            trigger()  # type: ignore[operator]
        try:
            arm.command_velocity(np.full(6, 0.1))
        except DeviceError as exc:
            return tick, exc
    pytest.fail("streaming never raised")


def test_protective_stop_while_streaming_raises_and_nothing_more_is_sent(
    robot: Robot, capsys: pytest.CaptureFixture[str]
) -> None:
    """A speedJ returning False under a protective stop is a PROTECTIVE_STOP error; then silence."""
    arm, control = make_arm(robot)
    tick, error = stream_until_error(arm, 5, robot.protective_stop)
    assert tick == 5 and error.fault is DeviceFault.PROTECTIVE_STOP
    assert "protective stop" in str(error) and "unlock" in str(error)
    assert NOT_RUNNING in capsys.readouterr().err  # the library only printed; we raised
    sent = len(control.sent)
    assert sent == 6
    robot.protective, robot.script_running = False, True  # even if the robot looks fine again
    with pytest.raises(DeviceError) as again:
        arm.command_velocity(np.zeros(6))
    assert again.value.fault is DeviceFault.PROTECTIVE_STOP and len(control.sent) == sent


def test_emergency_stop_while_streaming(robot: Robot) -> None:
    """An emergency stop gives EMERGENCY_STOP and tells the user to release the button."""
    arm, _ = make_arm(robot)

    def press() -> None:
        robot.emergency, robot.script_running = True, False

    _, error = stream_until_error(arm, 3, press)
    assert error.fault is DeviceFault.EMERGENCY_STOP and "emergency-stop button" in str(error)


def test_lost_connection_while_streaming(robot: Robot) -> None:
    """A dropped link gives DISCONNECTED, even though the stale stop flags say nothing."""
    arm, _ = make_arm(robot)

    def unplug() -> None:
        robot.connected = False

    _, error = stream_until_error(arm, 2, unplug)
    assert error.fault is DeviceFault.DISCONNECTED and "ur5.test" in str(error)


def test_script_ended_elsewhere_is_command_rejected(robot: Robot) -> None:
    """A speedJ False with no stop flag set (script stopped from the pendant) is COMMAND_REJECTED."""
    arm, _ = make_arm(robot)

    def end_script() -> None:
        robot.script_running = False

    _, error = stream_until_error(arm, 1, end_script)
    assert error.fault is DeviceFault.COMMAND_REJECTED and "returned False" in str(error)


def test_speedj_exception_becomes_device_error(robot: Robot) -> None:
    """A library exception from speedJ is a DeviceError, not a bare RuntimeError."""
    control = FakeControl(robot, raising=frozenset({"speedJ"}))
    arm = URArm(URSettings(host="h"), control=control, receive=FakeReceive(robot))
    with pytest.raises(DeviceError) as info:
        arm.command_velocity(np.zeros(6))
    assert info.value.fault is DeviceFault.COMMAND_REJECTED and "fake speedJ failure" in str(
        info.value
    )


def test_read_reports_a_protective_stop(robot: Robot) -> None:
    """read() polls the flags first: a protective stop is an error, not a quiet stale reading."""
    arm, _ = make_arm(robot)
    robot.protective_stop()
    with pytest.raises(DeviceError) as info:
        arm.read()
    assert info.value.fault is DeviceFault.PROTECTIVE_STOP


# -- stopping ------------------------------------------------------------------------------------


def test_stop_after_normal_end(robot: Robot) -> None:
    """stop() sends speedStop then stopScript, and later commands are refused unsent."""
    arm, control = make_arm(robot)
    arm.command_velocity(np.full(6, 0.1))
    arm.stop()
    assert robot.calls[-2:] == ["speedStop", "stopScript"]
    np.testing.assert_array_equal(robot.qd, np.zeros(6))
    with pytest.raises(DeviceError, match="stop"):
        arm.command_velocity(np.zeros(6))
    assert len(control.sent) == 1


def test_stop_after_an_error_and_twice(robot: Robot) -> None:
    """After a protective-stop error, stop() still sends both calls, twice over, without raising."""
    arm, _ = make_arm(robot)
    stream_until_error(arm, 2, robot.protective_stop)
    robot.calls.clear()
    arm.stop()
    arm.stop()
    assert stops_in(robot.calls) == ["speedStop", "stopScript"] * 2


def test_close_stops_before_disconnecting_and_stop_after_close_is_silent(robot: Robot) -> None:
    """close() = speedStop, stopScript, then disconnects; stop()/close() after it touch nothing."""
    arm, _ = make_arm(robot)
    arm.command_velocity(np.full(6, 0.1))
    robot.calls.clear()
    arm.close()
    assert robot.calls == [
        "speedStop",
        "stopScript",
        "control.disconnect",
        "receive.disconnect",
        "dashboard.disconnect",
    ]
    robot.calls.clear()
    arm.stop()
    arm.close()
    assert robot.calls == []
    with pytest.raises(DeviceError) as info:
        arm.command_velocity(np.zeros(6))
    assert info.value.fault is DeviceFault.DISCONNECTED
    with pytest.raises(DeviceError, match="close"):
        arm.read()


def test_stop_and_close_never_raise_when_the_library_does(
    robot: Robot, caplog: pytest.LogCaptureFixture
) -> None:
    """Every step is tried even when each one raises; the failures are logged, not raised."""
    raising = frozenset({"speedStop", "stopScript", "control.disconnect"})
    control = FakeControl(robot, raising=raising)
    arm = URArm(URSettings(host="h"), control=control, receive=FakeReceive(robot))
    arm.stop()
    arm.close()
    assert robot.calls == [
        "speedStop",
        "stopScript",
        "speedStop",
        "stopScript",
        "control.disconnect",
        "receive.disconnect",
    ]
    assert "speedStop raised" in caplog.text


def test_context_manager_closes(robot: Robot) -> None:
    """Leaving a with-block, even by an exception, stops and disconnects."""
    with pytest.raises(ZeroDivisionError), make_arm(robot)[0]:
        _ = 1 / 0
    assert stops_in(robot.calls) == ["speedStop", "stopScript"]
    assert "control.disconnect" in robot.calls


# -- connecting ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("mode", "advice"),
    [
        (RobotMode.POWER_OFF, "power the arm on"),
        (RobotMode.IDLE, "release the brakes"),
        (RobotMode.BOOTING, "wait"),
        (42, "unknown"),
    ],
)
def test_connect_refuses_a_robot_that_is_not_running(robot: Robot, mode: int, advice: str) -> None:
    """A robot mode other than RUNNING is a CONFIGURATION error that says what to do."""
    robot.mode = mode
    with pytest.raises(DeviceError) as info:
        make_arm(robot)
    assert info.value.fault is DeviceFault.CONFIGURATION
    assert advice in str(info.value) and "not RUNNING" in str(info.value)


def test_check_robot_mode_off_skips_the_mode_but_not_the_stops(robot: Robot) -> None:
    """check_robot_mode=False connects in IDLE, but a protective stop still refuses."""
    robot.mode = RobotMode.IDLE
    make_arm(robot, check_robot_mode=False)
    robot.protective = True
    with pytest.raises(DeviceError) as info:
        make_arm(robot, check_robot_mode=False)
    assert info.value.fault is DeviceFault.PROTECTIVE_STOP


@pytest.mark.parametrize(
    ("flag", "fault", "advice"),
    [
        ("protective", DeviceFault.PROTECTIVE_STOP, "unlock the protective stop"),
        ("emergency", DeviceFault.EMERGENCY_STOP, "release the emergency-stop button"),
        ("connected", DeviceFault.DISCONNECTED, "lost the RTDE connection"),
    ],
)
def test_connect_refuses_a_stopped_robot(
    robot: Robot, flag: str, fault: DeviceFault, advice: str
) -> None:
    """A robot already stopped or unreachable at connect time gives the matching fault."""
    setattr(robot, flag, not getattr(robot, flag))
    with pytest.raises(DeviceError) as info:
        make_arm(robot)
    assert info.value.fault is fault and advice in str(info.value)


def fake_modules(monkeypatch: pytest.MonkeyPatch, robot: Robot, control_error: str | None) -> list:
    """Install fake rtde_receive/rtde_control modules; returns the constructor calls.

    The RTDE probe before them is recorded as ``("probe", host)`` (nothing is contacted).
    """
    opened: list = []
    monkeypatch.setattr(ur_module, "probe_rtde", lambda host: opened.append(("probe", host)))

    def receive_cls(host: str, frequency: float) -> FakeReceive:
        opened.append(("receive", host, frequency))
        return FakeReceive(robot)

    def control_cls(host: str, frequency: float) -> FakeControl:
        opened.append(("control", host, frequency))
        if control_error is not None:
            raise RuntimeError(control_error)
        return FakeControl(robot)

    for name, attr, cls in [
        ("rtde_receive", "RTDEReceiveInterface", receive_cls),
        ("rtde_control", "RTDEControlInterface", control_cls),
    ]:
        module = types.ModuleType(name)
        setattr(module, attr, cls)
        monkeypatch.setitem(sys.modules, name, module)
    return opened


def test_connect_opens_receive_checks_then_control_at_the_rate(
    robot: Robot, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without injection both interfaces open at host and rate; receive first, checked first."""
    opened = fake_modules(monkeypatch, robot, None)
    arm = URArm(URSettings(host="10.0.0.2", series=URSeries.E_SERIES))
    assert opened == [
        ("probe", "10.0.0.2"),
        ("receive", "10.0.0.2", 500.0),
        ("control", "10.0.0.2", 500.0),
    ]
    arm.command_velocity(np.zeros(6))
    robot.mode, opened[:] = RobotMode.POWER_OFF, []
    with pytest.raises(DeviceError):
        URArm(URSettings(host="10.0.0.2"))
    assert opened == [("probe", "10.0.0.2"), ("receive", "10.0.0.2", 125.0)]  # no control script
    assert robot.calls[-1] == "receive.disconnect"


@pytest.mark.parametrize(
    ("error", "fault", "text"),
    [
        ("Error: Could not connect to: h at 30004, verify the IP", DeviceFault.DISCONNECTED, ""),
        (
            "ur_rtde: Please enable remote control on the robot!",
            DeviceFault.CONFIGURATION,
            "Remote",
        ),
    ],
)
def test_control_constructor_failure(
    robot: Robot, monkeypatch: pytest.MonkeyPatch, error: str, fault: DeviceFault, text: str
) -> None:
    """A RuntimeError from RTDEControlInterface is a DeviceError; the receive side is closed."""
    fake_modules(monkeypatch, robot, error)
    with pytest.raises(DeviceError) as info:
        URArm(URSettings(host="h"))
    assert info.value.fault is fault
    assert "cannot reach the UR controller at h" in str(info.value) and error in str(info.value)
    assert text in str(info.value) and robot.calls == ["receive.disconnect"]


def test_missing_library_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without ur-rtde the error is CONFIGURATION and names the pip extra."""
    monkeypatch.setitem(sys.modules, "rtde_receive", None)
    with pytest.raises(DeviceError) as info:
        URArm(URSettings(host="h"))
    assert info.value.fault is DeviceFault.CONFIGURATION
    assert "pip install 'tandem[hardware]'" in str(info.value)


RTDE_PORT = 30004


def loopback_refuses_rtde() -> str | None:
    """None when 127.0.0.1:30004 refuses at once; else why the unreachable-host test can't run."""
    with socket.socket() as s:
        s.settimeout(1.0)
        try:
            s.connect(("127.0.0.1", RTDE_PORT))
        except ConnectionRefusedError:
            return None
        except OSError as exc:
            return f"127.0.0.1:{RTDE_PORT} did not refuse within 1 s ({exc})"
    return f"something listens on 127.0.0.1:{RTDE_PORT} (a URSim?), so it is not unreachable"


def test_unreachable_host_with_the_real_library() -> None:
    """The real ur_rtde against a host with no controller gives DISCONNECTED, quickly."""
    pytest.importorskip("rtde_receive", reason="ur-rtde is not installed")
    reason = loopback_refuses_rtde()
    if reason is not None:
        pytest.skip(reason)
    start = time.monotonic()
    with pytest.raises(DeviceError) as info:
        URArm(URSettings(host="127.0.0.1"))
    assert time.monotonic() - start < 5.0
    assert info.value.fault is DeviceFault.DISCONNECTED
    assert "cannot reach the UR controller at 127.0.0.1" in str(info.value)


def _serve_once(reply: bytes | None, close: bool = False):
    """A one-connection TCP server on 127.0.0.1 that reads the request, then sends ``reply``.

    ``reply`` None: sends nothing and keeps the connection open (until the test ends it).
    Returns the port and a function that ends the server.
    """
    import threading

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    done = threading.Event()

    def serve() -> None:
        conn, _ = server.accept()
        with conn:
            conn.recv(16)
            if reply is not None:
                conn.sendall(reply)
            if not close:
                done.wait(5.0)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()

    def stop() -> None:
        done.set()
        thread.join(5.0)
        server.close()

    return server.getsockname()[1], stop


@pytest.mark.parametrize(
    ("reply", "close", "message"),
    [
        (None, False, r"accepted the connection but sent nothing back within 0\.3 s"),
        (b"\x00\x04", False, r"sent 2 byte\(s\) and stopped within 0\.3 s"),
        (b"", True, r"accepted the connection but sent nothing back"),
        (b"HTTP/1.1 400 Bad Request\r\n", False, r"does not speak RTDE .* begins 48545450"),
    ],
    ids=["silent", "short", "closes", "another-server"],
)
def test_a_host_that_does_not_answer_rtde_is_refused_within_the_probe_timeout(
    reply, close, message
) -> None:
    """ur_rtde's constructors hung for ever on such a host (an independent review: 170 s)."""
    port, stop = _serve_once(reply, close)
    try:
        start = time.monotonic()
        with pytest.raises(DeviceError, match=message) as info:
            probe_rtde("127.0.0.1", port, timeout_s=0.3)
        assert time.monotonic() - start < 2.0
        assert info.value.fault is DeviceFault.DISCONNECTED
        assert f"127.0.0.1:{port}" in str(info.value)
    finally:
        stop()


@pytest.mark.parametrize("accepted", [b"\x01", b"\x00"])
def test_an_rtde_reply_passes_the_probe_accepted_or_not(accepted) -> None:
    port, stop = _serve_once(b"\x00\x04V" + accepted)
    try:
        probe_rtde("127.0.0.1", port, timeout_s=2.0)
    finally:
        stop()


def test_the_probe_names_a_port_with_nothing_listening() -> None:
    with socket.socket() as s:  # a port that was free a moment ago
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(DeviceError, match=f"cannot reach the UR controller at 127.0.0.1:{port}"):
        probe_rtde("127.0.0.1", port, timeout_s=1.0)


# -- pacing and recovery -------------------------------------------------------------------------


def test_pacer_brackets_the_tick_with_init_and_wait_period(robot: Robot) -> None:
    """begin() calls initPeriod and returns now; end() returns the work time, then waits."""
    arm, control = make_arm(robot)
    pacer = arm.pacer()
    assert pacer.period_s == pytest.approx(1 / 125)
    before = time.monotonic()
    t_s = pacer.begin()
    time.sleep(0.002)
    work_s = pacer.end()
    after = time.monotonic()
    assert robot.calls == ["initPeriod", "waitPeriod"]
    assert before <= t_s <= after
    assert 0.002 <= work_s <= control.wait_called_s[0] - t_s  # measured before the wait
    assert after - before >= 1 / 125 - 1e-4  # end() waited out the period (fake waitPeriod)
    assert control.wait_starts[0].total_seconds() <= t_s


@pytest.mark.parametrize("error", [ConnectionResetError(104, "reset by peer"), TimeoutError()])
def test_a_socket_error_of_the_library_is_disconnected(robot: Robot, error: OSError) -> None:
    """An OSError from ur_rtde (not only its RuntimeError) is the controller gone, latched."""
    arm, _ = make_arm(robot)

    def broken() -> object:
        raise error

    arm._receive.getActualQ = broken  # type: ignore[attr-defined]
    with pytest.raises(DeviceError) as info:
        arm.read()
    assert info.value.fault is DeviceFault.DISCONNECTED and "lost the UR controller" in str(
        info.value
    )


@pytest.mark.parametrize("method", ["initPeriod", "waitPeriod"])
def test_a_failing_period_clock_is_a_device_error(robot: Robot, method: str) -> None:
    """initPeriod/waitPeriod raising: DISCONNECTED (the runner stops as for any device error)."""
    pacer = URPacer(FakeControl(robot, raising=frozenset({method})), 0.008)
    tick = pacer.end if method == "waitPeriod" else pacer.begin
    if method == "waitPeriod":
        pacer.begin()
    with pytest.raises(DeviceError, match="period clock failed") as info:
        tick()
    assert info.value.fault is DeviceFault.DISCONNECTED


def test_pacer_end_without_begin_is_an_error(robot: Robot) -> None:
    """end() before begin() is a programming error, not a silent zero wait."""
    with pytest.raises(TandemError, match="before begin"):
        URPacer(FakeControl(robot), 0.008).end()


def test_unlock_protective_stop_resumes_commanding(robot: Robot) -> None:
    """Dashboard connect, unlock, re-upload; then the latch is cleared and speedJ flows again."""
    arm, control = make_arm(robot)
    stream_until_error(arm, 1, robot.protective_stop)
    robot.calls.clear()
    arm.unlock_protective_stop()
    assert robot.calls == ["dashboard.connect", "unlockProtectiveStop", "reuploadScript"]
    arm.command_velocity(np.full(6, 0.1))
    assert control.sent[-1][0] == [0.1] * 6 and robot.calls[-1] == "speedJ"


def test_unlock_refused_keeps_the_arm_latched(robot: Robot) -> None:
    """When UR refuses the unlock (too soon), the error says so and commands stay refused."""
    arm = URArm(
        URSettings(host="h"),
        control=(control := FakeControl(robot)),
        receive=FakeReceive(robot),
        dashboard=FakeDashboard(robot, refuse=True),
    )
    stream_until_error(arm, 0, robot.protective_stop)
    with pytest.raises(DeviceError) as info:
        arm.unlock_protective_stop()
    assert info.value.fault is DeviceFault.PROTECTIVE_STOP and "wait 5 s" in str(info.value)
    sent = len(control.sent)
    with pytest.raises(DeviceError):
        arm.command_velocity(np.zeros(6))
    assert len(control.sent) == sent


def test_the_watchdog_is_armed_at_the_first_command_and_kicked_by_every_one(robot: Robot) -> None:
    """setWatchdog(20 Hz) once, before the first speedJ; kickWatchdog before each speedJ."""
    arm, _ = make_arm(robot)
    assert "setWatchdog" not in robot.calls  # not at connect: nothing streams yet
    for _ in range(3):
        arm.command_velocity(np.zeros(6))
    calls = [c for c in robot.calls if c in ("setWatchdog", "kickWatchdog", "speedJ")]
    assert calls == ["setWatchdog"] + ["kickWatchdog", "speedJ"] * 3
    assert arm._control.watchdog_hz == 20.0  # type: ignore[attr-defined]


def test_a_stalled_host_trips_the_watchdog_and_the_next_command_fails(robot: Robot) -> None:
    """No command for 0.1 s with a 20 Hz watchdog: the next command raises.

    The control script stopped the arm; without the watchdog the late command is taken.
    """
    arm, control = make_arm(robot)
    control.enforce_watchdog = True
    arm.command_velocity(np.full(6, 0.01))
    time.sleep(0.1)
    with pytest.raises(DeviceError) as info:
        arm.command_velocity(np.full(6, 0.01))
    assert info.value.fault is DeviceFault.COMMAND_REJECTED
    assert np.array_equal(robot.qd, np.zeros(6))
    off, off_control = make_arm(Robot(), watchdog_hz=0)
    off_control.enforce_watchdog = True
    off.command_velocity(np.full(6, 0.01))
    time.sleep(0.1)
    off.command_velocity(np.full(6, 0.01))  # no watchdog: the late command is taken


def test_a_watchdog_slower_than_half_the_rate_is_refused() -> None:
    """watchdog_hz above half the control rate would trip on one late tick: named and refused."""
    with pytest.raises(InvalidInputError, match=r"watchdog_hz must be in \(0, 62.5\]"):
        URSettings(host="ur5.test", watchdog_hz=100.0)
    assert URSettings(host="ur5.test", series=URSeries.E_SERIES, watchdog_hz=100.0).watchdog_hz
    # The default: 20 Hz, or half a rate below 40 Hz (a slow loop is not refused for it).
    assert URSettings(host="ur5.test").watchdog_rate_hz == 20.0
    assert URSettings(host="ur5.test", frequency_hz=30.0).watchdog_rate_hz == 15.0
    assert URSettings(host="ur5.test", watchdog_hz=0).watchdog_rate_hz is None
    # A watchdog of 0.001 Hz (1,000 s) is no watchdog: refused, with 0 to switch it off.
    with pytest.raises(InvalidInputError, match=r"watchdog_hz must be at least 1 Hz.*or 0"):
        URSettings(host="ur5.test", watchdog_hz=0.001)


def test_data_whose_timestamp_stands_still_are_stale(robot: Robot) -> None:
    """A stalled RTDE stream keeps the socket up and the last joints readable: it must stop.

    Nothing checked that the arm's data were fresh: the same joints every tick, as if the arm
    stood still (an independent review). A repeated sample within the limit is fine.
    """
    arm, _ = make_arm(robot)
    robot.timestamp = 12.5
    arm.read()
    arm.read()  # the same sample again at once: RTDE's rate and the loop's beat apart
    time.sleep(0.08)  # more than max(50 ms, 5 periods of 8 ms)
    with pytest.raises(DeviceError, match=r"timestamp has stayed at 12\.500 s for \d+ ms") as info:
        arm.read()
    assert info.value.fault is DeviceFault.DISCONNECTED
    robot.timestamp = 12.6  # the error latches: fresh data do not undo it
    with pytest.raises(DeviceError):
        arm.command_velocity(np.zeros(6))
