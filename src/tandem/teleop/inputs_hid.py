"""Hand-held input devices: a 3Dconnexion SpaceMouse and a Geomagic Touch haptic stylus.

Each library is imported when its device is opened, never before, so tandem runs without them.

**SpaceMouse** (``pyspacemouse`` 2.x, over ``easyhid``/hidapi). The library is asked for its
``AxisConvention.HID_Z_UP`` axes: x to the right, y away from you, z up, each normalised to about
[-1, 1]. The default axis map ``("x", "-z", "y")`` gives the cup frame as the operator sees it
(x right, y down, z into the cup): push the cap right for +x, press it down for +y, push it away
from you to go deeper into the cup. Rotations are not used.

**Touch** (``pyopenhaptics`` 1.x over 3D Systems' OpenHaptics SDK, ``libHD.so``). OpenHaptics
reports the stylus position in millimetres in the device frame: x to the right, y up, z toward the
user; forces are in newtons in the same frame. The default axis map ``("x", "-y", "-z")`` gives the
same operator's cup frame as the SpaceMouse (right = +x, down = +y, away from you = into the cup);
the force sent to the device is ``R_cup_device.T @ force_cup``. Rate control: while the dead-man
(button 1, the stylus's front button) is held, the stylus's displacement from where it was when
the button was pressed, beyond a dead zone, times a gain, is the commanded velocity.
"""

from __future__ import annotations

import contextlib
import importlib
import threading
import time
from collections.abc import Callable, Sequence
from types import ModuleType
from typing import Any

import numpy as np
import numpy.typing as npt

from tandem._validate import FloatArray, as_vector, positive
from tandem.errors import InvalidInputError
from tandem.hardware.interfaces import DeviceError, DeviceFault
from tandem.teleop.inputs import OperatorInput, axis_matrix
from tandem.units import m_from_mm

_INSTALL_HINT = "install it with pip install 'tandem[teleop]'"
_HIDAPI_HINT = (
    "install the hidapi system library (Debian/Ubuntu: sudo apt install libhidapi-hidraw0; "
    "macOS: brew install hidapi)"
)
_HIDRAW_HINT = (
    "plug it in; on Linux your user also needs read access to /dev/hidraw* (a udev rule for "
    "3Dconnexion's USB vendor ids 046d and 256f)"
)
#: At most this many queued HID reports are consumed per read (the device sends ~60-120 a second).
MAX_REPORTS_PER_READ = 64
#: OpenHaptics' ``HD_INVALID_HANDLE``: what ``hdInitDevice`` returns when no device answers.
HD_INVALID_HANDLE = 0xFFFFFFFF


class SpaceMouseInput:
    """A 3Dconnexion SpaceMouse: the cap's translation commands the tip velocity.

    Each axis's normalised deflection u (clipped to [-1, 1]) passes a dead zone, rescaled so that
    the velocity starts from zero at its edge: ``sign(u)·(|u| - deadzone)/(1 - deadzone)``. The
    result is mapped to the cup frame, limited to length 1 and scaled by ``max_speed_mps``, so the
    speed never exceeds ``max_speed_mps``.

    Args:
        max_speed_mps: tip speed at full deflection [m/s].
        deadzone: deflection per axis, as a fraction of full scale, that commands nothing.
        axis_map: the device axes (HID_Z_UP) that drive cup x, y, z; see :func:`axis_matrix`.
        require_button: whether ``button`` must be held to move (the dead-man); False reports
            ``enabled`` always.
        button: the dead-man's index in pyspacemouse's button list for the device (0 is the left
            button of a SpaceNavigator or SpaceMouse Compact).
        device_name: pyspacemouse's name of the model to open (``"SpaceNavigator"``); None opens
            the first one connected.
        device_index: which of several connected devices of that model.

    Raises:
        DeviceError: pyspacemouse or hidapi is missing (CONFIGURATION), or no SpaceMouse could be
            opened (DISCONNECTED); the message says what to install or check.
        InvalidInputError: a bad setting, or a button the device does not have.

    """

    name = "spacemouse"
    has_force = False

    def __init__(
        self,
        max_speed_mps: float = 0.002,
        *,
        deadzone: float = 0.05,
        axis_map: Sequence[str] = ("x", "-z", "y"),
        require_button: bool = True,
        button: int = 0,
        device_name: str | None = None,
        device_index: int = 0,
    ) -> None:
        self._max_speed = positive("max_speed_mps", max_speed_mps)
        self._deadzone = positive("deadzone", deadzone, allow_zero=True)
        if self._deadzone >= 1.0:
            raise InvalidInputError(f"deadzone must lie within [0, 1); got {deadzone!r}")
        self._R = axis_matrix(axis_map)
        self._require_button = bool(require_button)
        self._button = int(button)
        library = _import_spacemouse()
        self._device = _open_spacemouse(library, device_name, int(device_index))
        names = tuple(getattr(getattr(self._device, "info", None), "button_names", ()))
        if self._require_button and not 0 <= self._button < len(names):
            self._device.close()
            raise InvalidInputError(
                f"button {button}: this SpaceMouse has {len(names)} buttons "
                f"({', '.join(names) or 'none'}), numbered from 0; choose another or set "
                "require_button=False"
            )

    def read(self, time_s: float) -> OperatorInput:
        """The cap's deflection now, as a cup-frame velocity (the queued reports are consumed)."""
        try:
            state = self._device.read()
            for _ in range(MAX_REPORTS_PER_READ - 1):
                stamp = float(state.t)
                state = self._device.read()
                if float(state.t) == stamp:
                    break
            u = np.array([state.x, state.y, state.z], dtype=np.float64)
            pressed = bool(state.buttons[self._button]) if self._require_button else True
        except Exception as exc:
            raise DeviceError(
                self.name, DeviceFault.DISCONNECTED, f"reading the SpaceMouse failed ({exc})"
            ) from exc
        if not pressed:
            return OperatorInput.still(time_s, enabled=False)
        u = np.clip(np.nan_to_num(u), -1.0, 1.0)
        dz = self._deadzone
        u = np.sign(u) * np.maximum(np.abs(u) - dz, 0.0) / (1.0 - dz)
        v = self._R @ u
        norm = float(np.linalg.norm(v))
        if norm > 1.0:
            v /= norm
        return OperatorInput(time_s, self._max_speed * v, None, True, False)

    def render_force(self, force_n: FloatArray) -> None:
        """Ignored: a SpaceMouse has no force output."""

    def close(self) -> None:
        """Close the HID device; safe to call twice."""
        # already closed or unplugged: nothing left to release
        with contextlib.suppress(Exception):
            self._device.close()


def _import_spacemouse() -> ModuleType:
    try:
        return importlib.import_module("pyspacemouse")
    except ModuleNotFoundError as exc:
        raise DeviceError(
            "spacemouse",
            DeviceFault.CONFIGURATION,
            f"the pyspacemouse library is not installed ({exc}); {_INSTALL_HINT}",
        ) from exc
    except (ImportError, OSError, AttributeError) as exc:
        raise DeviceError(
            "spacemouse",
            DeviceFault.CONFIGURATION,
            f"pyspacemouse could not load hidapi ({exc}); {_HIDAPI_HINT}",
        ) from exc


def _open_spacemouse(library: ModuleType, device_name: str | None, device_index: int) -> Any:
    """``pyspacemouse.open``, its errors turned into DeviceError with what to do about them."""
    name = "spacemouse"
    try:
        return library.open(
            device=device_name,
            device_index=device_index,
            nonblocking=True,
            axis_convention=library.AxisConvention.HID_Z_UP,
        )
    except (AttributeError, OSError) as exc:
        raise DeviceError(
            name, DeviceFault.CONFIGURATION, f"hidapi is not usable ({exc}); {_HIDAPI_HINT}"
        ) from exc
    except ValueError as exc:  # an unknown model name; the library lists the known ones
        raise DeviceError(name, DeviceFault.CONFIGURATION, str(exc)) from exc
    except RuntimeError as exc:
        text = str(exc)
        if "HID API" in text:
            raise DeviceError(
                name, DeviceFault.CONFIGURATION, f"hidapi is not installed; {_HIDAPI_HINT}"
            ) from exc
        if "Failed to open" in text:
            raise DeviceError(
                name,
                DeviceFault.DISCONNECTED,
                f"a SpaceMouse was found but could not be opened ({text}); {_HIDRAW_HINT}",
            ) from exc
        raise DeviceError(
            name, DeviceFault.DISCONNECTED, f"no SpaceMouse found ({text}); {_HIDRAW_HINT}"
        ) from exc


class TouchInput:
    """A Geomagic Touch stylus: rate control in, guidance force out (see the module docstring).

    The OpenHaptics servo loop (about 1 kHz, on the device's scheduler thread) reads the stylus and
    its buttons and sends the latest force from :meth:`render_force`; :meth:`read` on the control
    thread turns the last reading into a velocity. Both sides share state under one lock. The
    servo sends zero force while the dead-man is released, after :meth:`close`, and when no new
    force has come for ``force_timeout_s`` (a stalled control loop must not keep pushing).

    Velocity: with ``d`` the stylus displacement [m] from where it was when the dead-man was
    pressed, ``d' = d·(|d| - deadzone_m)/|d|`` beyond the dead zone (zero inside it), and
    ``v = gain_per_s · R_cup_device @ d'``, shortened to ``max_speed_mps`` if longer.

    Args:
        gain_per_s: velocity per displacement [1/s]: 0.5 turns 4 mm into 2 mm/s.
        deadzone_m: displacement that commands nothing [m].
        max_speed_mps: the velocity's saturation [m/s].
        max_force_n: forces sent to the device are shortened to this length [N] (the Touch's
            peak is about 3.3 N).
        axis_map: the device axes (OpenHaptics) that drive cup x, y, z; see :func:`axis_matrix`.
        button: the dead-man, in OpenHaptics' numbering: 1 is ``HD_DEVICE_BUTTON_1``.
        device_name: the OpenHaptics device name (as Touch_Setup configured it).
        force_timeout_s: a force older than this is dropped to zero [s].
        stale_after_s: :meth:`read` raises when the servo loop has not run for this long [s].
        clock: the time source of both threads [s].

    Raises:
        DeviceError: pyopenhaptics or the OpenHaptics SDK is missing (CONFIGURATION), or no
            device answered (DISCONNECTED).

    """

    name = "touch"
    has_force = True

    def __init__(
        self,
        *,
        gain_per_s: float = 0.5,
        deadzone_m: float = 0.001,
        max_speed_mps: float = 0.002,
        max_force_n: float = 3.0,
        axis_map: Sequence[str] = ("x", "-y", "-z"),
        button: int = 1,
        device_name: str = "Default Device",
        force_timeout_s: float = 0.1,
        stale_after_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._gain = positive("gain_per_s", gain_per_s)
        self._deadzone = positive("deadzone_m", deadzone_m, allow_zero=True)
        self._max_speed = positive("max_speed_mps", max_speed_mps)
        self._max_force = positive("max_force_n", max_force_n, allow_zero=True)
        self._R = axis_matrix(axis_map)
        if not 1 <= int(button) <= 4:
            raise InvalidInputError(f"button must be one of 1-4 (HD_DEVICE_BUTTON_n); got {button}")
        self._mask = 1 << (int(button) - 1)
        self._force_timeout_s = positive("force_timeout_s", force_timeout_s)
        self._stale_after_s = positive("stale_after_s", stale_after_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._position: FloatArray | None = None  # device frame [m]
        self._anchor: FloatArray | None = None
        self._servo_at = clock()
        self._force_device = np.zeros(3)
        self._force_at = -np.inf
        self._closing = False
        self._error: BaseException | None = None
        hd_device, self._hd, hd_callback = _import_openhaptics()

        def servo() -> None:
            self._servo()

        self._callback = hd_callback.hd_callback(servo)  # kept: ctypes must not free it
        try:
            self._device = hd_device.HapticDevice(
                callback=self._callback, device_name=device_name, scheduler_type="async"
            )
        except Exception as exc:
            raise DeviceError(
                self.name, DeviceFault.DISCONNECTED, f"opening {device_name!r} failed ({exc})"
            ) from exc
        # pyopenhaptics prints and returns None when hdInitDevice fails, and compares the handle
        # with the wrong constant, so check the handle here.
        if getattr(self._device, "id", None) in (None, HD_INVALID_HANDLE):
            self.close()
            raise DeviceError(
                self.name,
                DeviceFault.DISCONNECTED,
                f"no haptic device answered as {device_name!r}; check that the Touch is "
                "connected and powered, that Touch_Setup names it so, and that its driver runs",
            )

    def _servo(self) -> None:
        """One servo tick, on the OpenHaptics scheduler thread: read the stylus, send the force."""
        try:
            T = self._hd.get_transform()  # column-major 4x4: the translation is row 3 [mm]
            p = m_from_mm([T[3][0], T[3][1], T[3][2]])
            pressed = bool(int(self._hd.get_buttons()) & self._mask)
            now = self._clock()
            with self._lock:
                if not pressed:
                    self._anchor = None
                elif self._anchor is None:
                    self._anchor = p
                self._position = p
                self._servo_at = now
                fresh = now - self._force_at <= self._force_timeout_s
                send = pressed and fresh and not self._closing and self._error is None
                force = self._force_device.tolist() if send else [0.0, 0.0, 0.0]
            self._hd.set_force(force)
        except Exception as exc:  # an exception must not cross into the C scheduler
            self._error = exc
            # if even this fails the device is gone, and nothing is being sent
            with contextlib.suppress(Exception):
                self._hd.set_force([0.0, 0.0, 0.0])

    def read(self, time_s: float) -> OperatorInput:
        """The velocity that the stylus's displacement commands now."""
        now = self._clock()
        with self._lock:
            error, p, anchor, servo_at = self._error, self._position, self._anchor, self._servo_at
        if error is not None:
            raise DeviceError(
                self.name, DeviceFault.DISCONNECTED, f"the servo loop failed ({error!r})"
            )
        if now - servo_at > self._stale_after_s:
            raise DeviceError(
                self.name,
                DeviceFault.TIMEOUT,
                f"the servo loop has not run for {now - servo_at:.2f} s (OpenHaptics stopped it "
                "after an error, or the device was disconnected)",
            )
        if p is None or anchor is None:
            return OperatorInput.still(time_s, enabled=False)
        d = p - anchor
        n = float(np.linalg.norm(d))
        if n <= self._deadzone:
            return OperatorInput.still(time_s)
        v = self._gain * (self._R @ (d * (n - self._deadzone) / n))
        speed = float(np.linalg.norm(v))
        if speed > self._max_speed:
            v *= self._max_speed / speed
        return OperatorInput(time_s, v, None, True, False)

    def render_force(self, force_n: FloatArray | npt.ArrayLike) -> None:
        """Set the force the servo loop sends: (3,) in the cup frame [N], capped at max_force_n."""
        f = self._R.T @ as_vector("force_n", force_n, 3)
        n = float(np.linalg.norm(f))
        if n > self._max_force:
            f *= self._max_force / n
        now = self._clock()
        with self._lock:
            self._force_device = f
            self._force_at = now

    @property
    def force_device_n(self) -> FloatArray:
        """The force the servo loop would send now if the dead-man is held (device frame) [N]."""
        with self._lock:
            return np.array(self._force_device)

    def close(self) -> None:
        """Send zero force, stop the scheduler and release the device; safe to call twice."""
        with self._lock:
            if self._closing:
                return
            self._closing = True
            self._force_device = np.zeros(3)
        device = getattr(self, "_device", None)
        if device is not None:
            # a device that is already gone has nothing left to release
            with contextlib.suppress(Exception):
                device.close()


def _import_openhaptics() -> tuple[ModuleType, ModuleType, ModuleType]:
    """The modules ``hd_device``, ``hd`` and ``hd_callback`` of pyOpenHaptics (importing loads ``libHD.so``)."""
    try:
        return (
            importlib.import_module("pyOpenHaptics.hd_device"),
            importlib.import_module("pyOpenHaptics.hd"),
            importlib.import_module("pyOpenHaptics.hd_callback"),
        )
    except ModuleNotFoundError as exc:
        message = f"the pyopenhaptics library is not installed ({exc}); {_INSTALL_HINT}"
    except OSError as exc:
        message = (
            f"pyopenhaptics could not load the OpenHaptics SDK ({exc}); install 3D Systems' "
            "OpenHaptics and the Touch device driver, and put libHD.so on LD_LIBRARY_PATH"
        )
    except Exception as exc:  # NameError on platforms it does not support (macOS)
        message = f"pyopenhaptics failed to import ({exc!r}); it supports Linux and Windows"
    raise DeviceError("touch", DeviceFault.CONFIGURATION, message)
