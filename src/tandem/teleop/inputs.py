"""Operator input devices for teleoperation, behind one small interface.

Every device turns what the operator does into one :class:`OperatorInput` per control tick: a
commanded tip velocity in the **cup frame** [m/s] (or, for the browser's draggable handle, a
position goal in the cup frame [m]), a dead-man flag and a "script ended" flag. The teleoperation
goal source clamps the velocity to its configured maximum; devices do not.

The devices:

* :class:`~tandem.teleop.inputs_script.ScriptInput`: a CSV file of piecewise-constant velocities
  (tests, demos, reproducible runs).
* :class:`~tandem.teleop.inputs_keyboard.KeyboardInput`: keys step the tip along the cup axes.
* :class:`~tandem.teleop.inputs_hid.SpaceMouseInput`: a 3Dconnexion SpaceMouse (``pyspacemouse``).
* :class:`~tandem.teleop.inputs_hid.TouchInput`: a Geomagic Touch stylus (``pyopenhaptics``),
  the one device with force output.
* :class:`BrowserTargetInput`: a position goal set by the 3D viewer's draggable handle.

Device libraries are imported only when their device is opened; without the library or the
device, :class:`~tandem.hardware.DeviceError` says what is missing and how to install it.

**The cup frame as the operator sees it.** Looking down the entry axis into the cup, the cup frame
is laid out like a camera's: x to the right, y down, z forward (into the cup). The default axis
maps of the SpaceMouse and the Touch follow it: push away from you to go deeper into the cup, right
for +x, down for +y. An axis map (:func:`axis_matrix`) changes that per device.
"""

from __future__ import annotations

import difflib
import inspect
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from tandem._validate import FloatArray, as_vector, positive, readonly
from tandem.errors import InvalidInputError, UnknownNameError

#: The choices :func:`open_input` accepts, as the CLI's ``--input`` lists them.
INPUT_CHOICES = ("spacemouse", "touch", "keyboard", "browser", "script:FILE.csv")
#: A browser target farther than this from the hole centre is refused [m]: the CDM's workspace
#: spans a few centimetres, so a larger value is almost certainly in millimetres.
MAX_TARGET_DISTANCE_M = 0.2
_ZERO3 = readonly(np.zeros(3))


@dataclass(frozen=True)
class OperatorInput:
    """What the operator commands at one control tick.

    Attributes:
        time_s: the tick's time on the runner clock [s] (the ``time_s`` given to ``read``).
        velocity_mps: (3,) commanded tip velocity in the cup frame [m/s], not clamped. It is zero
            whenever ``enabled`` is False or ``done`` is True (checked here).
        target_m: (3,) position goal in the cup frame [m] for devices that set a goal instead of a
            velocity (the browser handle); None otherwise.
        enabled: the dead-man: False means hold still. Devices without a button report True.
        done: a scripted input has ended (or the operator quit); the run should stop.

    """

    time_s: float
    velocity_mps: FloatArray
    target_m: FloatArray | None = None
    enabled: bool = True
    done: bool = False

    def __post_init__(self) -> None:
        v = as_vector("velocity_mps", self.velocity_mps, 3)
        if (not self.enabled or self.done) and np.any(v != 0.0):
            raise InvalidInputError(
                f"velocity_mps must be zero while the input is disabled or done; got {v.tolist()}"
            )
        object.__setattr__(self, "velocity_mps", readonly(v))
        if self.target_m is not None:
            object.__setattr__(self, "target_m", readonly(as_vector("target_m", self.target_m, 3)))
        object.__setattr__(self, "time_s", float(self.time_s))

    @classmethod
    def still(cls, time_s: float, *, enabled: bool = True, done: bool = False) -> OperatorInput:
        """An input that commands no motion."""
        return cls(time_s, _ZERO3, None, enabled, done)


@runtime_checkable
class InputDevice(Protocol):
    """An operator input device, read once per control tick.

    Attributes:
        name: the device's name in messages and logs (``"spacemouse"``, ``"script:run.csv"``).
        has_force: whether :meth:`render_force` reaches the operator's hand.

    """

    name: str
    has_force: bool

    def read(self, time_s: float) -> OperatorInput:
        """The operator's command now; ``time_s`` is the tick's time on the runner clock [s]."""
        ...

    def render_force(self, force_n: FloatArray) -> None:
        """Push the operator's hand with ``force_n``, a (3,) force in the cup frame [N].

        Devices without force output ignore it.
        """
        ...

    def close(self) -> None:
        """Release the device (stop threads, restore the terminal); safe to call twice."""
        ...


class InputKind(Enum):
    """The kinds of input device :func:`open_input` knows."""

    SPACEMOUSE = "spacemouse"
    TOUCH = "touch"
    KEYBOARD = "keyboard"
    BROWSER = "browser"
    SCRIPT = "script"


_AXES = ("x", "y", "z")


def axis_matrix(axis_map: Sequence[str], *, what: str = "axis_map") -> FloatArray:
    """The (3, 3) signed permutation ``R_cup_device`` that an axis map describes.

    ``axis_map[i]`` names the device axis that drives cup axis i, optionally signed: the default
    SpaceMouse map ``("x", "-z", "y")`` reads cup x from the device's +x, cup y from its -z and cup z
    from its +y, so ``v_cup = R_cup_device @ v_device``. Each device axis must appear once. A
    mirrored (left-handed) map is allowed; its inverse is still the transpose.

    Args:
        axis_map: three names from ``x, y, z``, each optionally prefixed by ``+`` or ``-``.
        what: the setting's name in the error message.

    """
    names = list(axis_map) if not isinstance(axis_map, str) else [axis_map]
    R = np.zeros((3, 3))
    used: list[str] = []
    ok = len(names) == 3
    for i, raw in enumerate(names if ok else []):
        token = str(raw).strip().lower()
        sign = -1.0 if token.startswith("-") else 1.0
        axis = token.lstrip("+-")
        if axis not in _AXES or axis in used or len(token) - len(axis) > 1:
            ok = False
            break
        used.append(axis)
        R[i, _AXES.index(axis)] = sign
    if not ok:
        raise InvalidInputError(
            f"{what} must name each device axis x, y, z once, one per cup axis (x, y, z), each "
            f"optionally signed, e.g. ('x', '-z', 'y'); got {tuple(names)!r}"
        )
    return readonly(R)


class BrowserTargetInput:
    """A position goal set from another thread: the 3D viewer's draggable handle at the tip.

    The viewer calls :meth:`set_target` from its own thread whenever the handle moves; each tick
    :meth:`read` returns the latest goal as ``target_m`` with zero velocity. Until a target has been
    set (and after :meth:`clear_target`) the input is not enabled, so the tip holds still.

    Args:
        max_distance_m: a target farther than this from the hole centre is refused [m].

    """

    name = "browser"
    has_force = False

    def __init__(self, *, max_distance_m: float = MAX_TARGET_DISTANCE_M) -> None:
        self._max_distance_m = positive("max_distance_m", max_distance_m)
        self._lock = threading.Lock()
        self._target: FloatArray | None = None
        self._closed = False

    def set_target(self, position_cup_m: npt.ArrayLike) -> None:
        """Set the goal: a (3,) position in the cup frame [m]. Thread-safe."""
        p = as_vector("position_cup_m", position_cup_m, 3)
        distance = float(np.linalg.norm(p))
        if distance > self._max_distance_m:
            raise InvalidInputError(
                f"browser target {p.tolist()} m lies {distance:.3g} m from the hole centre, "
                f"outside the allowed {self._max_distance_m:g} m; is it in millimetres? "
                "Targets are in metres"
            )
        with self._lock:
            if not self._closed:
                self._target = readonly(p)

    def clear_target(self) -> None:
        """Forget the goal: the input is disabled until the next :meth:`set_target`."""
        with self._lock:
            self._target = None

    @property
    def target_m(self) -> FloatArray | None:
        """The current goal (3,) in the cup frame [m], or None."""
        with self._lock:
            return self._target

    def read(self, time_s: float) -> OperatorInput:
        """The latest goal as ``target_m``; not enabled before the first target."""
        target = self.target_m
        return OperatorInput(time_s, _ZERO3, target, target is not None, False)

    def render_force(self, force_n: FloatArray) -> None:
        """Ignored: a browser has no force output."""

    def close(self) -> None:
        """Stop accepting targets."""
        with self._lock:
            self._closed = True
            self._target = None


def parse_input_spec(spec: str) -> tuple[InputKind, str | None]:
    """Split ``--input`` into its kind and, for ``script:FILE.csv``, the file.

    Raises:
        UnknownNameError: the kind is not one of :data:`INPUT_CHOICES` (the message lists them).
        InvalidInputError: ``script`` without a file, or a file given to another kind.

    """
    text = str(spec).strip()
    head, sep, tail = text.partition(":")
    name = head.strip().lower()
    kinds = {k.value: k for k in InputKind}
    if name not in kinds:
        close = difflib.get_close_matches(name, list(kinds), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise UnknownNameError(
            f"unknown input {spec!r}; choose one of {', '.join(INPUT_CHOICES)}{hint}"
        )
    kind = kinds[name]
    path = tail.strip()
    if kind is InputKind.SCRIPT:
        if not path:
            raise InvalidInputError(
                f"input {spec!r}: a script input needs its file, as script:FILE.csv"
            )
        return kind, path
    if sep:
        raise InvalidInputError(
            f"input {spec!r}: only script takes a file (script:FILE.csv); write {name!r} alone"
        )
    return kind, None


def open_input(spec: str, **settings: Any) -> InputDevice:
    """Open the input device that ``spec`` names, with keyword ``settings`` for its constructor.

    ``spec`` is one of ``spacemouse``, ``touch``, ``keyboard``, ``browser`` or
    ``script:FILE.csv``. Example: ``open_input("spacemouse", max_speed_mps=0.002)``.

    Raises:
        UnknownNameError: an unknown kind; the message lists the choices.
        InvalidInputError: a setting the device does not take (the message lists the ones it
            does), or a bad setting value.
        DeviceError: the device or its library is missing.

    """
    kind, path = parse_input_spec(spec)
    factory = _factory(kind)
    args: tuple[Any, ...] = (path,) if path is not None else ()
    signature = inspect.signature(factory)
    try:
        signature.bind(*args, **settings)
    except TypeError as exc:
        takes = ", ".join(n for n in signature.parameters if not (path is not None and n == "path"))
        raise InvalidInputError(
            f"{kind.value} input: {exc}; its settings are {takes or 'none'}"
        ) from None
    device: InputDevice = factory(*args, **settings)
    return device


def _factory(kind: InputKind) -> Any:
    """The class for ``kind``; imported here, so that no device module loads before it is used."""
    if kind is InputKind.SCRIPT:
        from tandem.teleop.inputs_script import ScriptInput

        return ScriptInput
    if kind is InputKind.KEYBOARD:
        from tandem.teleop.inputs_keyboard import KeyboardInput

        return KeyboardInput
    if kind is InputKind.SPACEMOUSE:
        from tandem.teleop.inputs_hid import SpaceMouseInput

        return SpaceMouseInput
    if kind is InputKind.TOUCH:
        from tandem.teleop.inputs_hid import TouchInput

        return TouchInput
    return BrowserTargetInput
