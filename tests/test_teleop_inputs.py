"""Operator input devices, each against a fake that behaves as its library does (no hardware).

The SpaceMouse fakes follow pyspacemouse 2.1.0 (``api.py``, ``device.py``): ``open()`` raises
RuntimeError when no device or no hidapi is found, ``read()`` is non-blocking, consumes at most
one HID report and returns the same mutable state, whose ``t`` changes only when a report came.
The Touch fakes follow pyopenhaptics 1.0.1 (``hd_device.py``, ``hd.py``, ``hd_callback.py``):
``HapticDevice`` prints and carries on when ``hdInitDevice`` fails, ``get_transform()`` is a
column-major ctypes 4x4 in millimetres, ``get_buttons()`` a bit mask, and the ``@hd_callback``
servo function runs on the scheduler's thread.
"""

from __future__ import annotations

import ctypes
import importlib
import importlib.abc
import importlib.machinery
import os
import struct
import subprocess
import sys
import threading
import time
import types
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tandem.errors import InvalidInputError, UnknownNameError
from tandem.hardware import DeviceError, DeviceFault
from tandem.teleop import (
    BrowserTargetInput,
    InputDevice,
    InputKind,
    KeyboardInput,
    OperatorInput,
    ScriptInput,
    SpaceMouseInput,
    TouchInput,
    axis_matrix,
    open_input,
    parse_input_spec,
)
from tandem.teleop.inputs_script import InputScript


@dataclass
class Clock:
    now: float = 0.0

    def __call__(self) -> float:
        return self.now


def write(tmp_path: Path, text: str, name: str = "input.csv") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def wait_for(condition: Callable[[], bool], timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


# --------------------------------------------------------------------------- OperatorInput


def test_operator_input_is_frozen_with_read_only_arrays() -> None:
    """The velocity and target are (3,) float copies that cannot be written."""
    v = [1e-3, 0.0, 0.0]
    op = OperatorInput(1.0, v, [0.0, 0.0, 0.01])
    assert op.velocity_mps.shape == (3,) and op.velocity_mps.dtype == np.float64
    with pytest.raises(ValueError, match="read-only"):
        op.velocity_mps[0] = 5.0
    assert op.target_m is not None and not op.target_m.flags.writeable


@pytest.mark.parametrize(("enabled", "done"), [(False, False), (True, True)])
def test_operator_input_refuses_motion_while_disabled_or_done(enabled: bool, done: bool) -> None:
    """Disabled or done means hold still, so a non-zero velocity there is a device bug."""
    with pytest.raises(InvalidInputError, match="must be zero"):
        OperatorInput(0.0, [1e-3, 0.0, 0.0], None, enabled, done)


def test_operator_input_checks_shape_and_finiteness() -> None:
    with pytest.raises(InvalidInputError, match=r"shape \(3,\)"):
        OperatorInput(0.0, [1.0, 2.0])
    with pytest.raises(InvalidInputError, match="finite"):
        OperatorInput(0.0, [0.0, np.nan, 0.0])


def test_axis_matrix_reads_each_cup_axis_from_a_signed_device_axis() -> None:
    """("x", "-z", "y"): cup x = +device x, cup y = -device z, cup z = +device y."""
    R = axis_matrix(("x", "-z", "y"))
    np.testing.assert_array_equal(R @ [1.0, 2.0, 3.0], [1.0, -3.0, 2.0])
    np.testing.assert_array_equal(R.T @ R, np.eye(3))


@pytest.mark.parametrize("bad", [("x", "x", "y"), ("x", "y"), ("x", "y", "w"), ("x", "--y", "z")])
def test_axis_matrix_refuses_maps_that_are_not_signed_permutations(bad: tuple[str, ...]) -> None:
    with pytest.raises(InvalidInputError, match="each device axis x, y, z once"):
        axis_matrix(bad)


# --------------------------------------------------------------------------- ScriptInput

SCRIPT = """t_s,vx_mm_s,vy_mm_s,vz_mm_s
0,0,0,1
2,0.5,0,0
4,0,-2,0
5,0,0,0
"""


def test_script_velocities_hold_from_each_row_until_the_next(tmp_path: Path) -> None:
    """Each row's velocity (mm/s -> m/s) holds over [its time, the next row's time)."""
    s = ScriptInput(write(tmp_path, SCRIPT))
    assert isinstance(s, InputDevice) and not s.has_force
    assert s.duration_s == 5.0
    t0 = 100.0  # the first read starts the script, whatever the runner clock says
    expected = {
        0.0: [0, 0, 1e-3],
        1.999: [0, 0, 1e-3],
        2.0: [0.5e-3, 0, 0],
        3.5: [0.5e-3, 0, 0],
        4.0: [0, -2e-3, 0],
        4.999: [0, -2e-3, 0],
    }
    for t, v in expected.items():
        op = s.read(t0 + t)
        np.testing.assert_allclose(op.velocity_mps, v, atol=1e-15, err_msg=f"t={t}")
        assert op.enabled and not op.done and op.target_m is None and op.time_s == t0 + t


def test_script_is_done_with_zero_velocity_from_its_last_rows_time(tmp_path: Path) -> None:
    s = ScriptInput(write(tmp_path, SCRIPT), start_time_s=0.0)
    for t in (5.0, 5.01, 60.0):
        op = s.read(t)
        assert op.done and not op.enabled
        np.testing.assert_array_equal(op.velocity_mps, 0.0)
    assert not s.read(4.99).done


def test_script_holds_still_before_its_first_row_and_honours_start_time(tmp_path: Path) -> None:
    s = ScriptInput(
        write(tmp_path, "t_s,vx_mm_s,vy_mm_s,vz_mm_s\n1,3,0,0\n2,0,0,0\n"), start_time_s=10.0
    )
    before = s.read(10.5)
    assert before.enabled and not before.done
    np.testing.assert_array_equal(before.velocity_mps, 0.0)
    np.testing.assert_allclose(s.read(11.0).velocity_mps, [3e-3, 0, 0])


def test_script_enabled_column_is_the_dead_man(tmp_path: Path) -> None:
    """A row with enabled = 0 holds still (zero velocity) even where the row has a velocity."""
    text = "t_s,vx_mm_s,vy_mm_s,vz_mm_s,enabled\n0,1,0,0,1\n1,1,0,0,0\n2,0,1,0,1\n3,0,0,0,0\n"
    s = ScriptInput(write(tmp_path, text), start_time_s=0.0)
    assert s.read(0.5).enabled
    off = s.read(1.5)
    assert not off.enabled and not off.done
    np.testing.assert_array_equal(off.velocity_mps, 0.0)
    on = s.read(2.5)
    assert on.enabled
    np.testing.assert_allclose(on.velocity_mps, [0, 1e-3, 0])


def test_script_that_only_holds_still_is_accepted(tmp_path: Path) -> None:
    """All-zero velocities are not mistaken for metres per second."""
    s = InputScript.load(write(tmp_path, "t_s,vx_mm_s,vy_mm_s,vz_mm_s\n0,0,0,0\n3,0,0,0\n"))
    assert s.duration_s == 3.0


H4 = "t_s,vx_mm_s,vy_mm_s,vz_mm_s\n"
H5 = "t_s,vx_mm_s,vy_mm_s,vz_mm_s,enabled\n"
BAD_SCRIPTS = {
    "empty": ("", ["is empty"]),
    "wrong header": (
        "t,vx,vy,vz\n0,0,0,0\n",
        ["header must be t_s,vx_mm_s,vy_mm_s,vz_mm_s", "enabled"],
    ),
    "wrong 5th column": (
        "t_s,vx_mm_s,vy_mm_s,vz_mm_s,button\n0,0,0,0,1\n",
        ["header must be", "got t_s,vx_mm_s,vy_mm_s,vz_mm_s,button"],
    ),
    "header only": (H4, ["no rows"]),
    "short row": (H4 + "0,1,0\n1,0,0,0\n", ["line 2", "expected 4 values; got 3"]),
    "not a number": (
        H4 + "0,0,0,0\n1,fast,0,0\n2,0,0,0\n",
        ["line 3", "must be numbers", "vx_mm_s is 'fast'"],
    ),
    "nan": (H4 + "0,0,nan,0\n1,0,0,0\n", ["line 2", "vy_mm_s must be finite", "nan"]),
    "negative time": (H4 + "-1,0,0,1\n1,0,0,0\n", ["line 2", "t_s must be >= 0", "got -1.0"]),
    "time going back": (
        H4 + "0,0,0,1\n2,0,0,1\n1.5,0,0,0\n",
        ["line 4", "t_s must increase", "1.5 s after 2.0 s"],
    ),
    "repeated time": (H4 + "0,0,0,1\n0,0,0,0\n", ["line 3", "t_s must increase"]),
    "milliseconds": (
        H4 + "0,0,0,1\n1000,0,0,1\n5000,0,0,0\n",
        ["line 4", "[0, 3600] s", "milliseconds"],
    ),
    "too fast": (
        H4 + "0,0,0,1\n1,300,400,0\n2,0,0,0\n",
        ["line 3", "[0, 100] mm/s", "500.0 mm/s", "µm/s"],
    ),
    "overflowing speed": (  # its norm overflowed: "got inf mm/s", with numpy's warning
        H4 + "0,1e308,1e308,0\n1,0,0,0\n",
        ["line 2", "[0, 100] mm/s", "e+308 mm/s from (1e+308, 1e+308, 0.0)"],
    ),
    "metres per second": (
        H4 + "0,0,0,0.002\n1,0.001,0,0\n2,0,0,0\n",
        ["line 2", "0.002 mm/s", "are these m/s?"],
    ),
    "enabled not 0 or 1": (
        H5 + "0,0,0,1,1\n1,0,0,1,0.5\n2,0,0,0,1\n",
        ["line 3", "enabled must be 0 or 1", "0.5"],
    ),
    "last row barely moving": (
        H4 + "0,0,0,1\n5,0,0,0.001\n",
        ["line 3", "must be zero", "(0.0, 0.0, 0.001)"],
    ),
    "time barely going back": (
        H4 + "0,0,0,1\n5.004,0,0,1\n5.001,0,0,0\n",
        ["line 4", "5.001 s after 5.004 s"],
    ),
    "underscore in a number": (H4 + "0,1_5,0,0\n1,0,0,0\n", ["line 2", "must be numbers", "1_5"]),
    "last row moving": (
        H4 + "0,0,0,1\n2,0,1,0\n",
        [
            "line 3",
            "last row ends the script at t_s = 2.0 s",
            "must be zero",
            "(0.0, 1.0, 0.0)",
        ],
    ),
}


@pytest.mark.parametrize("case", list(BAD_SCRIPTS))
def test_bad_script_files_are_refused_naming_file_line_field_and_range(
    tmp_path: Path, case: str
) -> None:
    text, fragments = BAD_SCRIPTS[case]
    path = write(tmp_path, text)
    with pytest.raises(InvalidInputError) as info:
        ScriptInput(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"


def test_missing_script_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match=r"cannot read input script .*nope\.csv"):
        ScriptInput(tmp_path / "nope.csv")


# --------------------------------------------------------------------------- KeyboardInput


def no_keys(timeout_s: float) -> str | None:
    return ""  # end of input: the reader thread stops at once


def keyboard(clock: Clock, **settings: Any) -> KeyboardInput:
    settings.setdefault("start_enabled", True)
    return KeyboardInput(0.002, key_source=no_keys, clock=clock, **settings)


@pytest.mark.parametrize(
    ("key", "axis", "sign"),
    [("w", 0, 1), ("s", 0, -1), ("a", 1, 1), ("d", 1, -1), ("r", 2, 1), ("f", 2, -1), ("R", 2, 1)],
)
def test_keys_move_the_tip_along_the_cup_axes(key: str, axis: int, sign: int) -> None:
    kb = keyboard(Clock())
    assert isinstance(kb, InputDevice)
    kb.press(key)
    expected = np.zeros(3)
    expected[axis] = sign * 0.002
    np.testing.assert_array_equal(kb.read(0.0).velocity_mps, expected)
    kb.close()


def test_key_velocity_falls_to_zero_hold_s_after_the_last_press() -> None:
    """A held key is a stream of presses; each keeps its axis moving for hold_s (0.3 s)."""
    clock = Clock(10.0)
    kb = keyboard(clock)
    kb.press("w")
    clock.now = 10.29
    assert kb.read(0.0).velocity_mps[0] == 0.002
    kb.press("w")  # auto-repeat
    clock.now = 10.58
    assert kb.read(0.0).velocity_mps[0] == 0.002
    clock.now = 10.60
    np.testing.assert_array_equal(kb.read(0.0).velocity_mps, 0.0)
    kb.close()


def test_keys_on_different_axes_combine() -> None:
    clock = Clock()
    kb = keyboard(clock)
    kb.press("w")
    kb.press("f")
    np.testing.assert_array_equal(kb.read(0.0).velocity_mps, [0.002, 0.0, -0.002])
    kb.press("s")  # the opposite key on the same axis replaces it
    np.testing.assert_array_equal(kb.read(0.0).velocity_mps, [-0.002, 0.0, -0.002])


def test_space_toggles_the_dead_man_which_starts_released() -> None:
    clock = Clock()
    kb = KeyboardInput(0.002, key_source=no_keys, clock=clock)
    kb.press("w")
    op = kb.read(0.0)
    assert not op.enabled and not op.velocity_mps.any()
    kb.press(" ")
    kb.press("w")
    assert kb.read(0.0).enabled and kb.read(0.0).velocity_mps[0] == 0.002
    kb.press(" ")  # release: stop at once
    op = kb.read(0.0)
    assert not op.enabled and not op.velocity_mps.any()
    kb.press(" ")  # engage again: the press made before the release does not resume
    op = kb.read(0.0)
    assert op.enabled and not op.velocity_mps.any()


def test_q_quits_and_later_keys_are_ignored() -> None:
    kb = keyboard(Clock())
    kb.press("w")
    kb.press("q")
    op = kb.read(0.0)
    assert op.done and not op.enabled and not op.velocity_mps.any()
    kb.press(" ")
    kb.press("w")
    assert kb.read(0.0).done and not kb.read(0.0).velocity_mps.any()


def test_injected_key_stream_is_read_on_the_background_thread() -> None:
    keys = iter([None, " ", "d"])

    def source(timeout_s: float) -> str | None:
        return next(keys, "")

    kb = KeyboardInput(0.001, key_source=source, hold_s=60.0)
    assert wait_for(lambda: kb.read(0.0).velocity_mps[1] == -0.001)
    kb.close()


def test_a_failing_key_source_is_reported_by_read() -> None:
    def broken(timeout_s: float) -> str | None:
        raise OSError("terminal went away")

    kb = KeyboardInput(key_source=broken)
    assert wait_for(lambda: not kb._thread.is_alive())
    with pytest.raises(DeviceError, match="terminal went away") as info:
        kb.read(0.0)
    assert info.value.fault is DeviceFault.DISCONNECTED


@pytest.mark.parametrize(
    ("bindings", "match"),
    [
        ({"i": "+w"}, "must be one of"),
        ({"q": "+x"}, "reserved"),
        ({"up": "+x"}, "single characters"),
    ],
)
def test_bad_key_bindings_are_refused(bindings: dict[str, str], match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        KeyboardInput(bindings=bindings, key_source=no_keys)


def test_custom_bindings_replace_the_defaults() -> None:
    kb = keyboard(Clock(), bindings={"i": "-z", "k": "+z"})
    kb.press("w")
    assert not kb.read(0.0).velocity_mps.any()
    kb.press("i")
    np.testing.assert_array_equal(kb.read(0.0).velocity_mps, [0, 0, -0.002])


def test_keyboard_without_a_terminal_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    r, w = os.pipe()
    with os.fdopen(r) as pipe:
        monkeypatch.setattr(sys, "stdin", pipe)
        with pytest.raises(DeviceError, match="stdin is not one") as info:
            KeyboardInput()
    os.close(w)
    assert info.value.fault is DeviceFault.CONFIGURATION
    assert "script:FILE.csv" in str(info.value)


def test_keyboard_reads_a_real_terminal_in_cbreak_mode_and_restores_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """On a pseudo-terminal: cbreak while open (no line buffering), the old modes after close."""
    termios = pytest.importorskip("termios")
    pty = pytest.importorskip("pty")
    master, slave = pty.openpty()
    try:
        before = termios.tcgetattr(slave)
        with os.fdopen(os.dup(slave)) as tty_in:
            monkeypatch.setattr(sys, "stdin", tty_in)
            kb = KeyboardInput(0.001, hold_s=60.0)
            assert not termios.tcgetattr(slave)[3] & termios.ICANON
            os.write(master, b" r")
            assert wait_for(lambda: kb.read(0.0).velocity_mps[2] == 0.001)
            kb.close()
            assert termios.tcgetattr(slave) == before
    finally:
        os.close(master)
        os.close(slave)


# --------------------------------------------------------------------------- SpaceMouse, stubbed


@dataclass
class FakeState:
    """pyspacemouse's ``SpaceMouseState``: HID_Z_UP axes in [-1, 1], ``t`` set per report."""

    t: float = -1.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    buttons: list[int] = field(default_factory=lambda: [0, 0])


class FakeSpaceMouse:
    """``SpaceMouseDevice`` after ``open``: each ``read`` consumes at most one queued report."""

    def __init__(self, buttons: tuple[str, ...] = ("LEFT", "RIGHT")) -> None:
        self.info = types.SimpleNamespace(name="SpaceNavigator", button_names=buttons)
        self.state = FakeState(buttons=[0] * len(buttons))
        self.reports: list[dict[str, Any]] = []
        self.reads = 0
        self.closed = False
        self.read_error: Exception | None = None

    def report(self, **values: Any) -> None:
        self.reports.append(values)

    def read(self) -> FakeState:
        self.reads += 1
        if self.read_error is not None:
            raise self.read_error
        if self.reports:
            for k, v in self.reports.pop(0).items():
                setattr(self.state, k, v)
            self.state.t = time.perf_counter()
        return self.state  # the same object every time, as the library does

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def spacemouse(monkeypatch: pytest.MonkeyPatch) -> types.SimpleNamespace:
    """A stub ``pyspacemouse`` module; ``.device`` is what ``open`` returns, ``.error`` it raises."""
    handle = types.SimpleNamespace(device=FakeSpaceMouse(), error=None, kwargs=None)
    module = types.ModuleType("pyspacemouse")

    def fake_open(**kwargs: Any) -> FakeSpaceMouse:
        handle.kwargs = kwargs
        if handle.error is not None:
            raise handle.error
        return handle.device

    module.open = fake_open  # type: ignore[attr-defined]
    module.AxisConvention = types.SimpleNamespace(HID_Z_UP="hid_z_up", LEGACY="legacy")  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "pyspacemouse", module)
    return handle


def pressed(device: FakeSpaceMouse, **axes: float) -> None:
    device.report(buttons=[1, 0], **axes)


def test_spacemouse_opens_the_library_with_z_up_axes_non_blocking(spacemouse: Any) -> None:
    sm = SpaceMouseInput(device_name="SpaceNavigator", device_index=1)
    assert isinstance(sm, InputDevice) and not sm.has_force
    assert spacemouse.kwargs == {
        "device": "SpaceNavigator",
        "device_index": 1,
        "nonblocking": True,
        "axis_convention": "hid_z_up",
    }
    sm.close()
    assert spacemouse.device.closed


@pytest.mark.parametrize(
    ("axes", "cup"),
    [
        ({"x": 1.0}, [1, 0, 0]),  # right -> +x
        ({"x": -1.0}, [-1, 0, 0]),
        ({"y": 1.0}, [0, 0, 1]),  # away from you -> into the cup
        ({"z": 1.0}, [0, -1, 0]),  # lift the cap -> -y (y is down)
        ({"z": -1.0}, [0, 1, 0]),
    ],
)
def test_spacemouse_axes_map_to_the_cup_frame_with_their_signs(
    spacemouse: Any, axes: dict[str, float], cup: list[float]
) -> None:
    sm = SpaceMouseInput(0.004)
    pressed(spacemouse.device, **axes)
    np.testing.assert_allclose(sm.read(0.0).velocity_mps, 0.004 * np.array(cup))


def test_spacemouse_axis_map_is_configurable(spacemouse: Any) -> None:
    sm = SpaceMouseInput(0.001, axis_map=("-y", "x", "z"))
    pressed(spacemouse.device, x=0.0, y=1.0, z=0.0)
    np.testing.assert_allclose(sm.read(0.0).velocity_mps, [-0.001, 0, 0])


def test_spacemouse_dead_zone_starts_from_zero_at_its_edge(spacemouse: Any) -> None:
    sm = SpaceMouseInput(0.002, deadzone=0.05)
    pressed(spacemouse.device, x=0.049, y=-0.05, z=0.02)
    op = sm.read(0.0)
    assert op.enabled and not op.velocity_mps.any()
    pressed(spacemouse.device, x=0.525, y=0.0, z=0.0)  # (0.525 - 0.05) / 0.95 = 0.5
    np.testing.assert_allclose(sm.read(0.0).velocity_mps, [0.001, 0, 0])
    pressed(spacemouse.device, x=-0.525)
    np.testing.assert_allclose(sm.read(0.0).velocity_mps, [-0.001, 0, 0])


def test_spacemouse_speed_never_exceeds_max_speed(spacemouse: Any) -> None:
    """Full deflection on two axes (and beyond full scale) still gives max_speed."""
    sm = SpaceMouseInput(0.002)
    pressed(spacemouse.device, x=1.4, y=1.0, z=0.0)
    v = sm.read(0.0).velocity_mps
    assert np.linalg.norm(v) == pytest.approx(0.002)
    assert v[0] == pytest.approx(v[2])


def test_spacemouse_button_zero_is_the_dead_man(spacemouse: Any) -> None:
    sm = SpaceMouseInput(0.002)
    spacemouse.device.report(x=1.0, buttons=[0, 1])  # the other button does not enable
    op = sm.read(0.0)
    assert not op.enabled and not op.velocity_mps.any()
    spacemouse.device.report(buttons=[1, 0])
    assert sm.read(0.0).velocity_mps[0] == pytest.approx(0.002)


def test_spacemouse_without_require_button_is_always_enabled(spacemouse: Any) -> None:
    sm = SpaceMouseInput(0.002, require_button=False)
    spacemouse.device.report(x=1.0, buttons=[0, 0])
    op = sm.read(0.0)
    assert op.enabled and op.velocity_mps[0] == pytest.approx(0.002)


def test_spacemouse_read_consumes_the_queued_reports(spacemouse: Any) -> None:
    """The newest deflection wins; reports queued since the last tick do not lag behind."""
    sm = SpaceMouseInput(0.002)
    for x in (0.2, 0.6, 1.0):
        pressed(spacemouse.device, x=x)
    assert sm.read(0.0).velocity_mps[0] == pytest.approx(0.002)
    assert spacemouse.device.reads == 4  # three reports, then one that brought nothing


def test_spacemouse_button_the_device_lacks_is_refused(spacemouse: Any) -> None:
    with pytest.raises(
        InvalidInputError, match=r"button 2: this SpaceMouse has 2 buttons \(LEFT, RIGHT\)"
    ):
        SpaceMouseInput(button=2)
    assert spacemouse.device.closed


@pytest.mark.parametrize(
    ("error", "fault", "fragment"),
    [
        (
            RuntimeError("No connected or supported devices found."),
            DeviceFault.DISCONNECTED,
            "plug it in",
        ),
        (
            RuntimeError("Device 'SpaceNavigator' not found."),
            DeviceFault.DISCONNECTED,
            "/dev/hidraw",
        ),
        (RuntimeError("Failed to open device"), DeviceFault.DISCONNECTED, "could not be opened"),
        (
            RuntimeError(
                "HID API is probably not installed. See https://spacemouse.kubaandrysek.cz"
            ),
            DeviceFault.CONFIGURATION,
            "libhidapi-hidraw0",
        ),
        (
            AttributeError("function/symbol 'hid_enumerate' not found in library '<None>'"),
            DeviceFault.CONFIGURATION,
            "libhidapi-hidraw0",
        ),
        (
            ValueError("Unknown device: 'Nope'. Available: ['SpaceNavigator']"),
            DeviceFault.CONFIGURATION,
            "Available",
        ),
    ],
)
def test_spacemouse_open_failures_say_what_is_missing(
    spacemouse: Any, error: Exception, fault: DeviceFault, fragment: str
) -> None:
    spacemouse.error = error
    with pytest.raises(DeviceError) as info:
        SpaceMouseInput()
    assert info.value.fault is fault
    assert fragment in str(info.value)


def test_spacemouse_without_the_library_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyspacemouse", None)
    with pytest.raises(DeviceError, match=r"pip install 'tandem\[teleop\]'") as info:
        SpaceMouseInput()
    assert info.value.fault is DeviceFault.CONFIGURATION


def test_spacemouse_unplugged_while_reading_is_a_device_error(spacemouse: Any) -> None:
    sm = SpaceMouseInput()
    spacemouse.device.read_error = OSError("Failed to read from HID device: -1")
    with pytest.raises(DeviceError, match="Failed to read") as info:
        sm.read(0.0)
    assert info.value.fault is DeviceFault.DISCONNECTED


@pytest.mark.parametrize(
    ("setting", "value"), [("deadzone", 1.0), ("deadzone", -0.1), ("max_speed_mps", 0.0)]
)
def test_spacemouse_bad_settings_are_refused(spacemouse: Any, setting: str, value: float) -> None:
    with pytest.raises(InvalidInputError, match=setting):
        SpaceMouseInput(**{setting: value})


# ------------------------------------------------------- SpaceMouse, real library on a fake HID


class FakeHID:
    """An ``easyhid.HIDDevice`` for a SpaceNavigator (046d:c626) that replays raw reports."""

    vendor_id = 0x46D
    product_id = 0xC626
    path = b"/dev/hidraw9"
    product_string = "SpaceNavigator"
    manufacturer_string = "3Dconnexion"
    release_number = 0x0430
    serial_number = ""

    def __init__(self) -> None:
        self.reports: list[bytes] = []
        self.opened = False

    def open(self) -> None:
        self.opened = True

    def close(self) -> None:
        self.opened = False

    def set_nonblocking(self, enable: bool) -> None:
        assert enable

    def read(self, size: int = 64, timeout: int | None = None) -> bytes:
        return self.reports.pop(0) if self.reports else b""


@pytest.fixture
def real_spacemouse(monkeypatch: pytest.MonkeyPatch) -> Iterator[FakeHID]:
    """The installed pyspacemouse, imported afresh over a stub ``easyhid`` that finds a FakeHID."""
    if importlib.util.find_spec("pyspacemouse") is None:
        pytest.skip("pyspacemouse is not installed")
    hid = FakeHID()
    easyhid = types.ModuleType("easyhid")

    class HIDException(Exception):  # noqa: N818 - the library's name
        pass

    class Enumeration:
        def __init__(self, vid: int = 0, pid: int = 0) -> None:
            self.device_list = [hid]

        def find(self, **kwargs: Any) -> list[FakeHID]:
            return [hid]

    easyhid.HIDException = HIDException  # type: ignore[attr-defined]
    easyhid.Enumeration = Enumeration  # type: ignore[attr-defined]
    easyhid.Device = FakeHID  # type: ignore[attr-defined]
    saved = {k: v for k, v in sys.modules.items() if k.split(".")[0] in ("pyspacemouse", "easyhid")}
    for k in saved:
        del sys.modules[k]
    sys.modules["easyhid"] = easyhid
    try:
        yield hid
    finally:
        for k in [k for k in sys.modules if k.split(".")[0] in ("pyspacemouse", "easyhid")]:
            del sys.modules[k]
        sys.modules.update(saved)


def translation_report(x: int, y: int, z: int) -> bytes:
    """A SpaceNavigator translation report: channel 1, raw HID int16 x (right), y (toward you), z (down)."""
    return struct.pack("<Bhhh", 1, x, y, z)


def button_report(left: bool) -> bytes:
    return bytes([3, 1 if left else 0])


@pytest.mark.parametrize(
    ("raw", "cup"),
    [
        ((350, 0, 0), [1, 0, 0]),  # HID +x: right
        ((0, -350, 0), [0, 0, 1]),  # HID -y: away from you -> into the cup
        ((0, 0, 350), [0, 1, 0]),  # HID +z: pressed down -> +y
    ],
)
def test_spacemouse_through_pyspacemouse_maps_raw_hid_axes_to_the_cup_frame(
    real_spacemouse: FakeHID, raw: tuple[int, int, int], cup: list[float]
) -> None:
    """The real library parses raw reports; no deprecated axis convention is asked for."""
    sm = SpaceMouseInput(0.002, device_name="SpaceNavigator")
    assert real_spacemouse.opened
    real_spacemouse.reports += [button_report(True), translation_report(*raw)]
    np.testing.assert_allclose(sm.read(0.0).velocity_mps, 0.002 * np.array(cup), atol=1e-12)
    real_spacemouse.reports += [button_report(False)]
    assert not sm.read(0.0).enabled
    sm.close()
    assert not real_spacemouse.opened


# --------------------------------------------------------------------------- Touch, stubbed

HDU_MATRIX = (ctypes.c_double * 4) * 4  # pyOpenHaptics.hdu_matrix.hduMatrix


@dataclass
class HD:
    """The device as the stub ``pyOpenHaptics.hd`` sees it."""

    position_mm: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    buttons: int = 0
    forces: list[list[float]] = field(default_factory=list)
    transform_error: Exception | None = None
    handle: Any = 0
    devices: list[Any] = field(default_factory=list)

    def get_transform(self) -> Any:
        if self.transform_error is not None:
            raise self.transform_error
        T = HDU_MATRIX()
        for i in range(4):
            T[i][i] = 1.0
        T[3][0], T[3][1], T[3][2] = self.position_mm  # column-major: translation in row 3
        return T

    def tick(self) -> None:
        """One servo tick, as the OpenHaptics scheduler runs it."""
        self.devices[-1].callback(None)


class FakeHapticDevice:
    def __init__(self, hd: HD, callback: Any, device_name: str, scheduler_type: str) -> None:
        self.callback = callback
        self.device_name = device_name
        self.scheduler_type = scheduler_type
        self.id = hd.handle  # None or 0xFFFFFFFF when hdInitDevice failed: no exception
        self.closed = False
        hd.devices.append(self)

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def touch(monkeypatch: pytest.MonkeyPatch) -> HD:
    """Stub ``pyOpenHaptics`` modules (the real package loads libHD.so at import)."""
    hd = HD()
    package = types.ModuleType("pyOpenHaptics")
    hd_module = types.ModuleType("pyOpenHaptics.hd")
    hd_module.get_transform = hd.get_transform  # type: ignore[attr-defined]
    hd_module.get_buttons = lambda: hd.buttons  # type: ignore[attr-defined]
    hd_module.set_force = lambda f: hd.forces.append(list(f))  # type: ignore[attr-defined]
    cb_module = types.ModuleType("pyOpenHaptics.hd_callback")

    def hd_callback(function: Callable[[], None]) -> Callable[[Any], int]:
        def _callback(p_user_data: Any) -> int:  # begin_frame / end_frame around the call
            function()
            return 1  # HD_CALLBACK_CONTINUE

        return _callback

    cb_module.hd_callback = hd_callback  # type: ignore[attr-defined]
    dev_module = types.ModuleType("pyOpenHaptics.hd_device")

    def haptic_device(
        callback: Any, device_name: str = "Default Device", scheduler_type: str = "async"
    ) -> FakeHapticDevice:
        return FakeHapticDevice(hd, callback, device_name, scheduler_type)

    dev_module.HapticDevice = haptic_device  # type: ignore[attr-defined]
    for name, module in [
        ("pyOpenHaptics", package),
        ("pyOpenHaptics.hd", hd_module),
        ("pyOpenHaptics.hd_callback", cb_module),
        ("pyOpenHaptics.hd_device", dev_module),
    ]:
        monkeypatch.setitem(sys.modules, name, module)
    return hd


def touch_input(clock: Clock, **settings: Any) -> TouchInput:
    settings.setdefault("max_speed_mps", 0.01)
    return TouchInput(clock=clock, **settings)


def test_touch_opens_an_async_servo_loop_on_the_named_device(touch: HD) -> None:
    t = touch_input(Clock(), device_name="Left Touch")
    assert isinstance(t, InputDevice) and t.has_force
    device = touch.devices[-1]
    assert (device.device_name, device.scheduler_type) == ("Left Touch", "async")
    t.close()
    assert device.closed


def test_touch_without_the_dead_man_commands_nothing_and_pushes_nothing(touch: HD) -> None:
    t = touch_input(Clock())
    t.render_force([0.0, 0.0, 1.0])
    touch.position_mm = [20.0, 0.0, 0.0]
    touch.tick()
    op = t.read(0.0)
    assert not op.enabled and not op.velocity_mps.any()
    assert touch.forces[-1] == [0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    ("move_mm", "cup"),
    [
        ([5.0, 0.0, 0.0], [1, 0, 0]),  # right -> +x
        ([0.0, -5.0, 0.0], [0, 1, 0]),  # down -> +y
        ([0.0, 0.0, -5.0], [0, 0, 1]),  # away from you (device -z) -> into the cup
        ([0.0, 0.0, 5.0], [0, 0, -1]),
    ],
)
def test_touch_rate_control_from_the_displacement_since_the_press(
    touch: HD, move_mm: list[float], cup: list[float]
) -> None:
    """The velocity is gain · R (d beyond the dead zone): 5 mm, 1 mm dead zone, 0.5 /s -> 2 mm/s."""
    t = touch_input(Clock(), gain_per_s=0.5, deadzone_m=0.001)
    touch.position_mm = [10.0, 20.0, 30.0]
    touch.buttons = 0b01
    touch.tick()  # pressed here: the anchor
    op = t.read(0.0)
    assert op.enabled and not op.velocity_mps.any()
    touch.position_mm = list(np.add([10.0, 20.0, 30.0], move_mm))
    touch.tick()
    np.testing.assert_allclose(t.read(0.0).velocity_mps, 0.002 * np.array(cup), atol=1e-12)


def test_touch_dead_zone_saturation_and_re_anchoring(touch: HD) -> None:
    t = touch_input(Clock(), gain_per_s=1.0, deadzone_m=0.001, max_speed_mps=0.003)
    touch.buttons = 1
    touch.tick()
    touch.position_mm = [0.9, 0.0, 0.0]
    touch.tick()
    assert t.read(0.0).enabled and not t.read(0.0).velocity_mps.any()
    touch.position_mm = [100.0, 0.0, 0.0]
    touch.tick()
    assert np.linalg.norm(t.read(0.0).velocity_mps) == pytest.approx(0.003)
    touch.buttons = 0
    touch.tick()
    touch.buttons = 1
    touch.tick()  # pressed again far away: that is the new zero
    assert not t.read(0.0).velocity_mps.any()


def test_touch_dead_man_button_is_configurable(touch: HD) -> None:
    t = touch_input(Clock(), button=2)
    touch.buttons = 0b01
    touch.tick()
    assert not t.read(0.0).enabled
    touch.buttons = 0b10
    touch.tick()
    assert t.read(0.0).enabled


def test_touch_force_is_mapped_to_the_device_frame_clamped_and_sent_by_the_servo(touch: HD) -> None:
    """Into the cup is device -z; 10 N is shortened to max_force_n = 3 N."""
    t = touch_input(Clock(), max_force_n=3.0)
    touch.buttons = 1
    t.render_force(np.array([0.0, 0.0, 1.0]))
    assert touch.forces == []  # only the servo loop talks to the device
    touch.tick()
    np.testing.assert_allclose(touch.forces[-1], [0.0, 0.0, -1.0])
    t.render_force([0.0, 6.0, 8.0])
    touch.tick()
    np.testing.assert_allclose(touch.forces[-1], [0.0, -1.8, -2.4])
    assert np.linalg.norm(touch.forces[-1]) == pytest.approx(3.0)


def test_touch_force_and_velocity_use_the_same_axis_map(touch: HD) -> None:
    """A cup-frame force goes out as R.T @ f; following it commands a velocity along f.

    The map is not symmetric, so R and R.T differ.
    """
    t = touch_input(Clock(), axis_map=("x", "-z", "y"), deadzone_m=0.0)
    touch.buttons = 1
    touch.tick()
    t.render_force([0.0, 1.0, 0.0])  # cup +y
    touch.tick()
    sent = touch.forces[-1]
    np.testing.assert_allclose(sent, [0.0, 0.0, -1.0])  # cup y = device -z
    touch.position_mm = list(4.0 * np.array(sent))  # follow the push
    touch.tick()
    v = t.read(0.0).velocity_mps
    np.testing.assert_allclose(v / np.linalg.norm(v), [0.0, 1.0, 0.0], atol=1e-12)


def test_touch_stale_force_drops_to_zero(touch: HD) -> None:
    """A control loop that stops calling render_force must not leave the hand pushed."""
    clock = Clock()
    t = touch_input(clock, force_timeout_s=0.1)
    touch.buttons = 1
    t.render_force([1.0, 0.0, 0.0])
    clock.now = 0.09
    touch.tick()
    assert touch.forces[-1] == [1.0, 0.0, 0.0]
    clock.now = 0.11
    touch.tick()
    assert touch.forces[-1] == [0.0, 0.0, 0.0]


def test_touch_close_sends_zero_force_and_releases_the_device(touch: HD) -> None:
    t = touch_input(Clock())
    touch.buttons = 1
    t.render_force([1.0, 0.0, 0.0])
    t.close()
    touch.tick()  # a last tick the scheduler may still run
    assert touch.forces[-1] == [0.0, 0.0, 0.0]
    assert touch.devices[-1].closed
    assert not t.force_device_n.any()
    t.close()


def test_touch_servo_errors_stop_the_force_and_surface_in_read(touch: HD) -> None:
    t = touch_input(Clock())
    touch.transform_error = RuntimeError("HD_COMM_ERROR")
    touch.tick()  # must not raise into the C scheduler
    assert touch.forces[-1] == [0.0, 0.0, 0.0]
    with pytest.raises(DeviceError, match="HD_COMM_ERROR"):
        t.read(0.0)


def test_touch_stopped_servo_loop_is_a_timeout(touch: HD) -> None:
    clock = Clock()
    t = touch_input(clock, stale_after_s=0.5)
    touch.tick()
    clock.now = 0.4
    t.read(0.0)
    clock.now = 0.6
    with pytest.raises(DeviceError, match=r"has not run for 0\.60 s") as info:
        t.read(0.0)
    assert info.value.fault is DeviceFault.TIMEOUT


def test_touch_servo_and_control_threads_share_state_safely(touch: HD) -> None:
    """A servo thread at full speed against reads and force updates: no error, no torn force."""
    # The real clock; the watchdog is tested on its own (above): a loaded host can starve the
    # scheduler thread for over the default 0.5 s, which is not what this test is about.
    t = TouchInput(max_force_n=3.0, stale_after_s=60.0)
    touch.buttons = 1
    stop = threading.Event()

    def scheduler() -> None:
        k = 0
        while not stop.is_set():
            touch.position_mm = [float(k % 7), 0.0, 0.0]
            touch.tick()
            k += 1

    thread = threading.Thread(target=scheduler)
    thread.start()
    try:
        for i in range(3000):
            t.render_force([1.0, 0.0, 0.0] if i % 2 else [0.0, 2.0, 0.0])
            op = t.read(0.0)
            assert np.all(np.isfinite(op.velocity_mps))
    finally:
        stop.set()
        thread.join()
    allowed = ([1.0, 0.0, 0.0], [0.0, -2.0, 0.0], [0.0, 0.0, 0.0])
    assert len(touch.forces) > 10
    assert all(f in allowed for f in touch.forces)


@pytest.mark.parametrize("handle", [None, 0xFFFFFFFF])
def test_touch_that_does_not_answer_is_reported_and_released(touch: HD, handle: Any) -> None:
    """The library only prints when hdInitDevice fails; the adapter checks the handle."""
    touch.handle = handle
    with pytest.raises(DeviceError, match="no haptic device answered as 'Default Device'") as info:
        TouchInput()
    assert info.value.fault is DeviceFault.DISCONNECTED
    assert touch.devices[-1].closed


def test_touch_without_the_library_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyOpenHaptics", None)
    with pytest.raises(DeviceError, match=r"pip install 'tandem\[teleop\]'") as info:
        TouchInput()
    assert info.value.fault is DeviceFault.CONFIGURATION


class _NoLibHD(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Imports ``pyOpenHaptics`` the way it fails without the SDK: CDLL raises OSError."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> Any:
        if name.split(".")[0] == "pyOpenHaptics":
            return importlib.machinery.ModuleSpec(name, self, is_package=True)
        return None

    def create_module(self, spec: Any) -> None:
        return None

    def exec_module(self, module: types.ModuleType) -> None:
        raise OSError("libHD.so: cannot open shared object file: No such file or directory")


def test_touch_without_the_openhaptics_sdk_says_what_to_install(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    for name in [k for k in sys.modules if k.split(".")[0] == "pyOpenHaptics"]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "meta_path", [_NoLibHD(), *sys.meta_path])
    with pytest.raises(DeviceError, match="OpenHaptics") as info:
        TouchInput()
    assert info.value.fault is DeviceFault.CONFIGURATION
    assert "libHD.so" in str(info.value) and "LD_LIBRARY_PATH" in str(info.value)


# --------------------------------------------------------------------------- BrowserTargetInput


def test_browser_target_enables_once_set_and_returns_the_goal() -> None:
    b = BrowserTargetInput()
    assert isinstance(b, InputDevice) and not b.has_force
    first = b.read(0.0)
    assert not first.enabled and first.target_m is None
    setter = threading.Thread(target=b.set_target, args=([0.001, -0.002, 0.012],))
    setter.start()
    setter.join()
    op = b.read(1.0)
    assert op.enabled and not op.done and not op.velocity_mps.any()
    np.testing.assert_array_equal(op.target_m, [0.001, -0.002, 0.012])
    b.set_target([0.0, 0.0, 0.02])
    np.testing.assert_array_equal(b.read(2.0).target_m, [0.0, 0.0, 0.02])
    b.clear_target()
    assert not b.read(3.0).enabled


def test_browser_target_in_millimetres_is_refused() -> None:
    b = BrowserTargetInput()
    with pytest.raises(InvalidInputError, match="is it in millimetres"):
        b.set_target([1.0, -2.0, 12.0])
    with pytest.raises(InvalidInputError, match=r"shape \(3,\)"):
        b.set_target([0.0, 0.0])
    assert b.target_m is None


def test_browser_target_after_close_is_ignored() -> None:
    b = BrowserTargetInput()
    b.close()
    b.set_target([0.0, 0.0, 0.01])  # the viewer's thread may still call it
    assert not b.read(0.0).enabled


# --------------------------------------------------------------------------- open_input


@pytest.mark.parametrize(
    ("spec", "kind", "path"),
    [
        ("spacemouse", InputKind.SPACEMOUSE, None),
        (" Touch ", InputKind.TOUCH, None),
        ("keyboard", InputKind.KEYBOARD, None),
        ("browser", InputKind.BROWSER, None),
        ("script:runs/a.csv", InputKind.SCRIPT, "runs/a.csv"),
        ("script:C:/runs/a.csv", InputKind.SCRIPT, "C:/runs/a.csv"),
    ],
)
def test_parse_input_spec(spec: str, kind: InputKind, path: str | None) -> None:
    assert parse_input_spec(spec) == (kind, path)


def test_open_input_builds_each_device(tmp_path: Path, spacemouse: Any, touch: HD) -> None:
    script = write(tmp_path, SCRIPT)
    made = {
        "script": open_input(f"script:{script}"),
        "browser": open_input("browser"),
        "keyboard": open_input("keyboard", speed_mps=0.002, key_source=no_keys),
        "spacemouse": open_input("spacemouse", max_speed_mps=0.001, require_button=False),
        "touch": open_input("touch", max_force_n=1.0),
    }
    kinds = {
        "script": ScriptInput,
        "browser": BrowserTargetInput,
        "keyboard": KeyboardInput,
        "spacemouse": SpaceMouseInput,
        "touch": TouchInput,
    }
    for name, device in made.items():
        assert isinstance(device, kinds[name]) and isinstance(device, InputDevice)
        device.close()
    assert made["script"].name == f"script:{script}"
    spacemouse.device.report(x=1.0)
    assert made["spacemouse"].read(0.0).velocity_mps[0] == pytest.approx(0.001)


def test_open_input_lists_the_choices_for_an_unknown_kind() -> None:
    with pytest.raises(UnknownNameError) as info:
        open_input("joystick")
    message = str(info.value)
    assert "spacemouse, touch, keyboard, browser, script:FILE.csv" in message
    with pytest.raises(UnknownNameError, match="did you mean 'spacemouse'"):
        open_input("spacemous")


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("script", "needs its file"),
        ("script:", "needs its file"),
        ("browser:x.csv", "only script takes a file"),
    ],
)
def test_open_input_refuses_a_misplaced_file(spec: str, match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        open_input(spec)


def test_open_input_refuses_settings_the_device_does_not_take() -> None:
    with pytest.raises(
        InvalidInputError, match=r"browser input: .*its settings are max_distance_m"
    ):
        open_input("browser", speed_mps=0.001)


def test_importing_teleop_loads_no_device_library() -> None:
    """The libraries load when a device is opened, not when tandem is imported."""
    code = (
        "import sys, tandem.teleop; "
        "print([m for m in ('pyspacemouse', 'easyhid', 'pyOpenHaptics') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("option", [["--tip-speed-mm-s", "5"], ["--tracking", "path"]])
def test_teleop_has_no_path_following_options(capsys, option):
    """--tip-speed-mm-s and --tracking did nothing in teleoperation: they are not its options."""
    from tandem.cli.main import main

    with pytest.raises(SystemExit) as info:
        main(["teleop", "--input", "keyboard", *option])
    assert info.value.code == 2
    assert f"unrecognized arguments: {' '.join(option)}" in capsys.readouterr().err
