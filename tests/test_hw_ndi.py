"""The NDI tracker adapter, against a fake library tracker that behaves as the library's docs say."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tandem.errors import InvalidInputError
from tandem.hardware.interfaces import TIP_TOOL, DeviceError, DeviceFault, TrackerDevice
from tandem.hardware.ndi import (
    NDIModel,
    NDISettings,
    NDITrackerDevice,
    library_settings,
)

REF = "reference"


def T_mm(rotvec: Any, t_mm: Any) -> np.ndarray:
    """A (4, 4) pose [mm] as the library reports it."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t_mm
    return T


@dataclass
class Clock:
    now: float = 100.0

    def __call__(self) -> float:
        return self.now


@dataclass
class Scripted:
    """One scripted reply: a frame number per tool, a 4×4 [mm] or None (missing), quality [mm]."""

    frame_numbers: list[Any]
    poses_mm: list[np.ndarray | None]
    quality_mm: list[float]


class FakeNDITracker:
    """Behaves as ``NDITracker``: takes the settings dict, reports tools in ROM order.

    A missing tool gives an all-NaN 4×4 and NaN quality; with ``"use quaternions"`` a tool is a
    (1, 7) row ``[qw, qx, qy, qz, x, y, z]``. ``close()`` twice raises ValueError, as the library
    does when it has no device any more.
    """

    def __init__(self, config: dict[str, Any]) -> None:
        self.config = dict(config)
        self.calls: list[str] = []
        self.descriptions: list[Any] = list(config.get("romfiles", []))
        self.reply: Scripted | None = None
        self.get_frame_error: Exception | None = None
        self.start_error: Exception | None = None
        self.stop_error: Exception | None = None
        self.closed = False

    def get_tool_descriptions(self) -> tuple[list[int], list[Any]]:
        return list(range(len(self.descriptions))), list(self.descriptions)

    def start_tracking(self) -> None:
        self.calls.append("start")
        if self.start_error is not None:
            raise self.start_error

    def stop_tracking(self) -> None:
        self.calls.append("stop")
        if self.stop_error is not None:
            raise self.stop_error

    def close(self) -> None:
        self.calls.append("close")
        if self.closed:
            raise ValueError("close called with no NDI device")
        self.closed = True

    def _entry(self, pose: np.ndarray | None) -> np.ndarray:
        T = np.full((4, 4), np.nan) if pose is None else pose
        if not self.config.get("use quaternions", False):
            return T
        row = np.full((1, 7), np.nan)
        if pose is not None:
            x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
            row[0] = [w, x, y, z, *T[:3, 3]]
        return row

    def get_frame(self) -> tuple[list[Any], ...]:
        self.calls.append("get_frame")
        if self.get_frame_error is not None:
            raise self.get_frame_error
        assert self.reply is not None, "the test must script a reply"
        r = self.reply
        n = len(r.poses_mm)
        quality = [
            float("nan") if p is None else q for p, q in zip(r.poses_mm, r.quality_mm, strict=True)
        ]
        return (
            list(range(n)),
            [time.time()] * n,
            list(r.frame_numbers),
            [self._entry(p) for p in r.poses_mm],
            quality,
        )


@dataclass
class Factory:
    """A ``tracker_factory`` that keeps the fake it built; ``configure`` edits it before use."""

    made: list[FakeNDITracker] = field(default_factory=list)
    error: Exception | None = None
    quaternions: bool = False

    def __call__(self, config: dict[str, Any]) -> FakeNDITracker:
        if self.error is not None:
            raise self.error
        if self.quaternions:
            config = {**config, "use quaternions": True}
        fake = FakeNDITracker(config)
        self.made.append(fake)
        return fake

    @property
    def fake(self) -> FakeNDITracker:
        return self.made[-1]


@pytest.fixture
def roms(tmp_path: Path) -> tuple[str, str]:
    paths = []
    for name in ("8700339.rom", "tip.rom"):
        p = tmp_path / name
        p.write_bytes(b"\x00rom")
        paths.append(str(p))
    return paths[0], paths[1]


@pytest.fixture
def settings(roms: tuple[str, str]) -> NDISettings:
    return NDISettings(romfiles=roms, tool_names=(REF, TIP_TOOL), serial_port="/dev/ttyUSB0")


def make_device(
    settings: NDISettings, factory: Factory | None = None, clock: Clock | None = None
) -> tuple[NDITrackerDevice, FakeNDITracker]:
    factory = factory or Factory()
    dev = NDITrackerDevice(settings, tracker_factory=factory, clock=clock or Clock())
    return dev, factory.fake


def script(
    fake: FakeNDITracker,
    frame: Any,
    ref: np.ndarray | None,
    tip: np.ndarray | None,
    quality_mm: tuple[float, float] = (0.1, 0.2),
) -> None:
    fake.reply = Scripted([frame, frame], [ref, tip], list(quality_mm))


# --- the settings dict and the connection -------------------------------------------------------


def test_polaris_settings_dict_has_the_documented_keys(
    settings: NDISettings, roms: tuple[str, str]
) -> None:
    """The library gets its own keys (with spaces), the ROM paths in order, and 4×4 output."""
    dev, fake = make_device(settings)
    assert fake.config == {
        "tracker type": "polaris",
        "romfiles": list(roms),
        "serial port": "/dev/ttyUSB0",
        "use quaternions": False,
        "smoothing buffer": 1,
        "verbose": False,
    }
    assert fake.calls == ["start"]
    assert isinstance(dev, TrackerDevice)
    assert dev.name == "ndi"


def test_vega_settings_dict_uses_the_network_keys(roms: tuple[str, str]) -> None:
    """A Vega gets ``ip address`` and ``port``, no serial port; smoothing passes through."""
    s = NDISettings(
        model=NDIModel.VEGA,
        romfiles=roms,
        tool_names=(REF, TIP_TOOL),
        ip_address="169.254.10.10",
        port=8766,
        smoothing_buffer=3,
    )
    config = library_settings(s)
    assert config["tracker type"] == "vega"
    assert (config["ip address"], config["port"]) == ("169.254.10.10", 8766)
    assert config["smoothing buffer"] == 3
    assert "serial port" not in config


def test_probing_polaris_and_aurora_omit_what_they_do_not_use() -> None:
    """No serial port means the library probes; an Aurora gets no ``romfiles`` key."""
    s = NDISettings(model=NDIModel.AURORA, romfiles=(), tool_names=(REF, TIP_TOOL))
    config = library_settings(s)
    assert config["tracker type"] == "aurora"
    assert "romfiles" not in config
    assert "serial port" not in config


# --- poses --------------------------------------------------------------------------------------


def test_millimetres_become_metres(settings: NDISettings) -> None:
    """Translations and the RMS quality arrive in mm and leave in m."""
    dev, fake = make_device(settings)
    script(fake, 10, T_mm([0, 0, 0], [0, 0, 0]), T_mm([0, 0, 0], [100, -20, 300]), (0.1, 0.25))
    tip = dev.read().tool(TIP_TOOL)
    np.testing.assert_allclose(tip.position_ref, [0.1, -0.02, 0.3], atol=1e-12)
    assert tip.quality == pytest.approx(0.00025)
    assert tip.visible


def test_tip_is_expressed_in_the_rotated_and_translated_reference(settings: NDISettings) -> None:
    """T_ref_tip = inv(T_tracker_ref) @ T_tracker_tip, checked with scipy's Rotation algebra."""
    rng = np.random.default_rng(7)
    R_ref, R_tip = Rotation.random(2, random_state=rng)
    p_ref_mm = np.array([-150.0, 80.0, -1200.0])
    p_tip_mm = np.array([40.0, -35.0, -1050.0])
    dev, fake = make_device(settings)
    script(
        fake, 3, T_mm(R_ref.as_rotvec(), p_ref_mm), T_mm(R_tip.as_rotvec(), p_tip_mm), (0.3, 0.4)
    )
    frame = dev.read()

    tip = frame.tool(TIP_TOOL)
    expected_p_m = R_ref.inv().apply(p_tip_mm - p_ref_mm) / 1000.0
    expected_R = (R_ref.inv() * R_tip).as_matrix()
    np.testing.assert_allclose(tip.position_ref, expected_p_m, atol=1e-12)
    np.testing.assert_allclose(tip.T_ref_tool[:3, :3], expected_R, atol=1e-12)
    np.testing.assert_array_equal(tip.T_ref_tool[3], [0, 0, 0, 1])
    assert tip.quality == pytest.approx(0.0004)

    ref = frame.tool(REF)  # documented: the reference itself stays in the tracker frame
    np.testing.assert_allclose(ref.position_ref, p_ref_mm / 1000.0, atol=1e-12)
    np.testing.assert_allclose(ref.T_ref_tool[:3, :3], R_ref.as_matrix(), atol=1e-12)
    assert ref.quality == pytest.approx(0.0003)


def test_a_tool_in_the_reference_frame_is_as_poor_as_the_worse_fit(settings: NDISettings) -> None:
    """The reference body fitted at 1.2 mm RMS, the tip at 0.2: the tip's pose reads 1.2 mm.

    The tip's own fit error used to be all it carried, so a soiled reference body went unseen.
    """
    dev, fake = make_device(settings)
    ref, tip = T_mm([0, 0, 0], [0, 0, 0]), T_mm([0, 0, 0], [10, 0, 0])
    script(fake, 1, ref, tip, (1.2, 0.2))
    assert dev.read().tool(TIP_TOOL).quality == pytest.approx(0.0012)
    script(fake, 2, ref, tip, (0.1, 0.7))
    assert dev.read().tool(TIP_TOOL).quality == pytest.approx(0.0007)


def test_quaternion_rows_give_the_same_pose(roms: tuple[str, str]) -> None:
    """With ``use quaternions`` the library's [qw, qx, qy, qz, x, y, z] rows parse the same."""
    s = NDISettings(romfiles=roms, tool_names=(REF, TIP_TOOL))
    ref_mm = T_mm([0.3, -0.2, 1.1], [10, 20, -900])
    tip_mm = T_mm([-0.5, 0.1, 0.4], [60, -10, -850])
    dev4, fake4 = make_device(s)
    devq, fakeq = make_device(s, Factory(quaternions=True))
    script(fake4, 1, ref_mm, tip_mm)
    script(fakeq, 1, ref_mm, tip_mm)
    assert fakeq.get_frame()[3][0].shape == (1, 7)
    np.testing.assert_allclose(
        devq.read().tool(TIP_TOOL).T_ref_tool, dev4.read().tool(TIP_TOOL).T_ref_tool, atol=1e-12
    )


def test_missing_tip_is_nan_and_the_reference_is_still_reported(settings: NDISettings) -> None:
    """An all-NaN transform from the library gives a missing tool, not a pose."""
    dev, fake = make_device(settings)
    script(fake, 4, T_mm([0, 0, 0], [1, 2, 3]), None)
    frame = dev.read()
    tip = frame.tool(TIP_TOOL)
    assert not tip.visible
    assert np.all(np.isnan(tip.T_ref_tool)) and np.isnan(tip.quality)
    assert frame.tool(REF).visible


def test_missing_reference_makes_the_tip_nan(settings: NDISettings) -> None:
    """Without the reference body the tip cannot be expressed in it, though the camera sees it."""
    dev, fake = make_device(settings)
    script(fake, 4, None, T_mm([0, 0, 0], [1, 2, 3]))
    frame = dev.read()
    assert not frame.tool(TIP_TOOL).visible
    assert np.isnan(frame.tool(TIP_TOOL).quality)
    assert not frame.tool(REF).visible


@pytest.mark.parametrize(
    ("tip_mm", "quality_mm"),
    [
        pytest.param(np.eye(4), np.nan, id="nan-quality"),
        pytest.param(T_mm([0, 0, 0], [np.inf, 0, 0]), 0.2, id="inf-position"),
        pytest.param(np.vstack([np.full((3, 4), np.nan), [0, 0, 0, 1]]), 0.0, id="dummy-mode-rows"),
    ],
)
def test_non_finite_numbers_make_a_tool_missing(
    settings: NDISettings, tip_mm: np.ndarray, quality_mm: float
) -> None:
    """A pose or quality that is not entirely finite is reported as missing."""
    dev, fake = make_device(settings)
    fake.reply = Scripted([1, 1], [T_mm([0, 0, 0], [0, 0, 0]), tip_mm], [0.1, quality_mm])
    assert not dev.read().tool(TIP_TOOL).visible


# --- frame numbers and time ---------------------------------------------------------------------


def test_a_repeated_frame_number_keeps_its_first_seen_time(settings: NDISettings) -> None:
    """A frozen tracker yields frames whose age grows; a new number gets the time it was seen."""
    clock = Clock(100.0)
    dev, fake = make_device(settings, clock=clock)
    ref, tip = T_mm([0, 0, 0], [0, 0, 0]), T_mm([0, 0, 0], [1, 1, 1])
    script(fake, 41, ref, tip)
    first = dev.read()
    clock.now = 100.5
    again = dev.read()
    clock.now = 100.6
    script(fake, 42.0, ref, tip)  # the library's rolling mean hands frame numbers out as floats
    new = dev.read()
    assert (first.frame, first.time_s) == (41, 100.0)
    assert (again.frame, again.time_s) == (41, 100.0)
    assert clock.now - again.time_s > clock.now - new.time_s
    assert (new.frame, new.time_s) == (42, 100.6)
    assert isinstance(new.frame, int)


def test_older_frame_numbers_replayed_are_not_new(settings: NDISettings) -> None:
    """160, 161, 160, 161, ...: only 161 was new; the frames age from when it was first seen.

    Before, every change of number counted as new: a tracker replaying two frozen frames was
    never stale, and the robot moved on a tracked tip that did not move.
    """
    clock = Clock(100.0)
    dev, fake = make_device(settings, clock=clock)
    ref, tip = T_mm([0, 0, 0], [0, 0, 0]), T_mm([0, 0, 0], [1, 1, 1])
    times, numbers = [], []
    for i, number in enumerate([160, 161, 160, 161, 160, 3]):  # (3: the count restarted)
        clock.now = 100.0 + 0.01 * i
        script(fake, number, ref, tip)
        frame = dev.read()
        times.append(frame.time_s)
        numbers.append(frame.frame)
    assert times == [100.0, 100.01, 100.01, 100.01, 100.01, 100.01]
    assert numbers == [160, 161, 161, 161, 161, 161]  # not a new measurement to the controller
    script(fake, 162, ref, tip)
    assert dev.read().time_s == clock.now


def test_the_newest_tool_frame_number_is_the_frame(settings: NDISettings) -> None:
    """Tools may carry different frame numbers; the frame is the newest of them."""
    dev, fake = make_device(settings)
    fake.reply = Scripted([7, 9], [T_mm([0, 0, 0], [0, 0, 0]), None], [0.1, 0.2])
    assert dev.read().frame == 9


# --- settings validation ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"tool_names": (REF,)}, r"tool_names must give one name per ROM file \(2"),
        ({"tool_names": (REF, REF)}, r"tool_names must be unique; \['reference'\]"),
        ({"tool_names": (REF, "")}, r"tool_names\[1\] must be a non-empty string"),
        ({"reference_tool": "table"}, r"reference_tool must be one of .*got 'table'"),
        ({"model": NDIModel.VEGA, "serial_port": None}, r"ip_address must be .*got None"),
        (
            {"model": NDIModel.VEGA, "ip_address": "10.0.0.2"},
            r"serial_port must be None \(left out\) for vega",
        ),
        ({"ip_address": "10.0.0.2"}, r"ip_address must be None \(left out\) for polaris"),
        ({"port": 0}, r"port must be an integer in 1–65535; got 0"),
        ({"port": 65536}, r"port must be an integer in 1–65535; got 65536"),
        ({"port": True}, r"port must be an integer in 1–65535; got True"),
        ({"serial_port": -1}, r"serial_port must be None .*got -1"),
        ({"smoothing_buffer": 0}, r"smoothing_buffer must be an integer >= 1 .*got 0"),
        ({"model": "polaris"}, r"model must be one of NDIModel.POLARIS.*got 'polaris'"),
        ({"romfiles": ()}, r"romfiles must list one ROM file per tool for polaris"),
        ({"model": NDIModel.AURORA}, r"romfiles must be empty for aurora"),
    ],
)
def test_inconsistent_settings_are_refused_naming_the_field(
    roms: tuple[str, str], changes: dict[str, Any], match: str
) -> None:
    """Each bad field is refused with its name, the value and what is allowed."""
    fields: dict[str, Any] = {
        "romfiles": roms,
        "tool_names": (REF, TIP_TOOL),
        "serial_port": "/dev/ttyUSB0",
        **changes,
    }
    with pytest.raises(InvalidInputError, match=match):
        NDISettings(**fields)


def test_a_missing_rom_file_is_refused_before_connecting(
    tmp_path: Path, roms: tuple[str, str]
) -> None:
    """The message names the key, the tool and the file; the library is never called."""
    missing = str(tmp_path / "nope.rom")
    s = NDISettings(romfiles=(roms[0], missing), tool_names=(REF, TIP_TOOL))
    factory = Factory()
    with pytest.raises(InvalidInputError, match=r"romfiles\[1\] \(tool 'tip'\) = .*nope\.rom"):
        NDITrackerDevice(s, tracker_factory=factory)
    assert factory.made == []


def test_a_directory_is_not_a_rom_file(tmp_path: Path, roms: tuple[str, str]) -> None:
    """A path that exists but is not a file is refused too."""
    s = NDISettings(romfiles=(str(tmp_path), roms[1]), tool_names=(REF, TIP_TOOL))
    with pytest.raises(
        InvalidInputError, match=r"romfiles\[0\] \(tool 'reference'\).*no such file"
    ):
        s.validate()


# --- library errors -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("changes", "where"),
    [
        ({"serial_port": "/dev/ttyUSB0"}, "on serial port '/dev/ttyUSB0'"),
        ({"serial_port": 2}, "on serial port index 2"),
        ({"serial_port": None}, "probed"),
        (
            {"model": NDIModel.VEGA, "serial_port": None, "ip_address": "169.254.1.2"},
            "at 169.254.1.2:8765",
        ),
    ],
)
def test_no_device_is_disconnected_naming_where_it_looked(
    roms: tuple[str, str], changes: dict[str, Any], where: str
) -> None:
    """The library's IOError when nothing answers becomes DISCONNECTED with the port/address."""
    s = NDISettings(romfiles=roms, tool_names=(REF, TIP_TOOL), **changes)
    with pytest.raises(DeviceError) as info:
        NDITrackerDevice(s, tracker_factory=Factory(error=OSError("Could not connect")))
    assert info.value.fault is DeviceFault.DISCONNECTED
    assert where in str(info.value) and "Could not connect" in str(info.value)


@pytest.mark.parametrize(
    "error",
    [
        KeyError("Configuration for vega must contain 'ip address'"),
        ValueError("Supported trackers are 'vega', 'aurora', 'polaris'"),
        FileNotFoundError("ROM file 'x.rom' not found."),
    ],
    ids=["KeyError", "ValueError", "FileNotFoundError"],
)
def test_refused_settings_are_configuration_errors(settings: NDISettings, error: Exception) -> None:
    """Bad settings (FileNotFoundError is an OSError, yet no disconnection) say so with the text."""
    with pytest.raises(DeviceError) as info:
        NDITrackerDevice(settings, tracker_factory=Factory(error=error))
    assert info.value.fault is DeviceFault.CONFIGURATION
    assert str(error.args[0]) in str(info.value)


def test_a_missing_library_says_how_to_install_it(
    settings: NDISettings, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without a factory the library is imported lazily; its absence is a CONFIGURATION error."""
    monkeypatch.setitem(sys.modules, "sksurgerynditracker.nditracker", None)
    with pytest.raises(DeviceError) as info:
        NDITrackerDevice(settings)
    assert info.value.fault is DeviceFault.CONFIGURATION
    assert "pip install 'tandem[hardware]'" in str(info.value)


def test_tools_in_another_order_than_the_roms_are_refused(settings: NDISettings) -> None:
    """Names are matched to tools by ROM order, so a tracker listing others is refused and closed."""

    class Swapped(Factory):
        def __call__(self, config: dict[str, Any]) -> FakeNDITracker:
            fake = super().__call__(config)
            fake.descriptions.reverse()
            return fake

    factory = Swapped()
    with pytest.raises(DeviceError, match=r"tool 0 \('reference'\) is .*tip\.rom") as info:
        NDITrackerDevice(settings, tracker_factory=factory)
    assert info.value.fault is DeviceFault.CONFIGURATION
    assert factory.fake.calls == ["close"]


def test_a_failed_start_closes_the_tracker(settings: NDISettings) -> None:
    """start_tracking() failing (IOError from the device) is DISCONNECTED and closes it."""

    class FailingStart(Factory):
        def __call__(self, config: dict[str, Any]) -> FakeNDITracker:
            fake = super().__call__(config)
            fake.start_error = OSError("error when starting tracking")
            return fake

    factory = FailingStart()
    with pytest.raises(DeviceError) as info:
        NDITrackerDevice(settings, tracker_factory=factory)
    assert info.value.fault is DeviceFault.DISCONNECTED
    assert factory.fake.calls == ["start", "close"]


def test_an_exception_in_get_frame_is_disconnected(settings: NDISettings) -> None:
    """Whatever get_frame() raises, read() reports DISCONNECTED with the cause."""
    dev, fake = make_device(settings)
    fake.get_frame_error = OSError("serial read timed out")
    with pytest.raises(DeviceError, match="serial read timed out") as info:
        dev.read()
    assert info.value.fault is DeviceFault.DISCONNECTED


def test_a_malformed_reply_is_disconnected(settings: NDISettings) -> None:
    """A reply with fewer tools than the settings name is refused rather than misread."""
    dev, fake = make_device(settings)
    fake.reply = Scripted([1], [T_mm([0, 0, 0], [0, 0, 0])], [0.1])
    with pytest.raises(DeviceError, match="fewer than the 2 tools") as info:
        dev.read()
    assert info.value.fault is DeviceFault.DISCONNECTED


@pytest.mark.parametrize(
    "pose_mm",
    [
        np.zeros((4, 4)),  # (broke the reference's inverse: LinAlgError mid-run)
        np.diag([2.0, 1.0, 1.0, 1.0]),  # a scaled rotation
        np.diag([-1.0, 1.0, 1.0, 1.0]),  # a reflection
        np.vstack([np.eye(4)[:3], [0.0, 0.0, 1.0, 1.0]]),  # a projective last row
    ],
)
def test_a_pose_that_is_not_rigid_is_a_malformed_reply(settings: NDISettings, pose_mm) -> None:
    """A finite pose that is no rigid transform is refused rather than used (or inverted)."""
    dev, fake = make_device(settings)
    fake.reply = Scripted([1, 1], [T_mm([0, 0, 0], [0, 0, 0]), pose_mm], [0.1, 0.1])
    with pytest.raises(DeviceError, match="not a rigid transform") as info:
        dev.read()
    assert info.value.fault is DeviceFault.DISCONNECTED


# --- stop and close -----------------------------------------------------------------------------


def test_stop_then_close_calls_the_library_once_each(settings: NDISettings) -> None:
    """stop() and close() are idempotent; a read after close is refused."""
    dev, fake = make_device(settings)
    dev.stop()
    dev.stop()
    dev.close()
    dev.close()
    assert fake.calls == ["start", "stop", "close"]
    with pytest.raises(DeviceError) as info:
        dev.read()
    assert info.value.fault is DeviceFault.DISCONNECTED


def test_stop_and_close_never_raise(settings: NDISettings) -> None:
    """Library errors in stop_tracking() and close() are swallowed (and logged)."""
    dev, fake = make_device(settings)
    fake.stop_error = OSError("error when stopping tracking")
    fake.closed = True  # the library's close() now raises ValueError
    dev.close()
    dev.stop()
    dev.close()
    assert fake.calls == ["start", "stop", "close"]


# --- the real library ---------------------------------------------------------------------------


def test_the_real_library_accepts_the_settings_in_dummy_mode(settings: NDISettings) -> None:
    """The real constructor takes our dict (as "dummy"); the adapter reads its NaN poses.

    Dummy mode refuses start/stop_tracking with ValueError, so the test's factory skips them.
    """
    nditracker = pytest.importorskip("sksurgerynditracker.nditracker")

    class DummyTracker(nditracker.NDITracker):  # type: ignore[misc,name-defined]
        def start_tracking(self) -> None:
            pass

        def stop_tracking(self) -> None:
            pass

    configs: list[dict[str, Any]] = []

    def factory(config: dict[str, Any]) -> Any:
        configs.append(config)
        return DummyTracker({**config, "tracker type": "dummy"})

    dev = NDITrackerDevice(settings, tracker_factory=factory)
    frame = dev.read()
    dev.close()
    assert configs[0]["tracker type"] == "polaris"
    assert frame.frame == 0
    assert set(frame.tools) == {REF, TIP_TOOL}
    assert not frame.tool(REF).visible and not frame.tool(TIP_TOOL).visible
    assert np.isnan(frame.tool(REF).quality)  # dummy mode says 0.0; missing means NaN


def test_the_real_library_without_a_device_is_disconnected(roms: tuple[str, str]) -> None:
    """The lazily imported library, pointed at a port that does not exist, gives DISCONNECTED."""
    pytest.importorskip("sksurgerynditracker.nditracker")
    port = "/dev/tandem-test-no-such-port"
    s = NDISettings(romfiles=roms, tool_names=(REF, TIP_TOOL), serial_port=port)
    with pytest.raises(DeviceError) as info:
        NDITrackerDevice(s)
    assert info.value.fault is DeviceFault.DISCONNECTED
    assert port in str(info.value)


def test_a_missing_ping_says_what_to_install(settings: NDISettings) -> None:
    """The library pings a Vega first; without a ping binary its error named only the file."""
    missing = FileNotFoundError(2, "No such file or directory")
    missing.filename = "ping"
    with pytest.raises(DeviceError, match=r"runs the system's ping .* iputils-ping") as info:
        NDITrackerDevice(settings, tracker_factory=Factory(error=missing))
    assert info.value.fault is DeviceFault.CONFIGURATION
