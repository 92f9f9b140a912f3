"""Teleoperation: the surgeon's mode. Operator input devices behind one small interface.

Device modules (and their libraries) load only when a device is opened; importing this package
imports none of pyspacemouse, pyopenhaptics or termios.
"""

from tandem.teleop.inputs import (
    INPUT_CHOICES,
    BrowserTargetInput,
    InputDevice,
    InputKind,
    OperatorInput,
    axis_matrix,
    open_input,
    parse_input_spec,
)
from tandem.teleop.inputs_hid import SpaceMouseInput, TouchInput
from tandem.teleop.inputs_keyboard import KeyboardInput
from tandem.teleop.inputs_script import InputScript, ScriptInput

__all__ = [
    "INPUT_CHOICES",
    "BrowserTargetInput",
    "InputDevice",
    "InputKind",
    "InputScript",
    "KeyboardInput",
    "OperatorInput",
    "ScriptInput",
    "SpaceMouseInput",
    "TouchInput",
    "axis_matrix",
    "open_input",
    "parse_input_spec",
]
