"""The surgeon's command as the control step's goal: a tip velocity (or a tip target) each tick.

Each tick the input device gives a commanded tip velocity ``v`` in the cup frame (or, for the
browser handle, a target point); it is clamped to the configured speed, turned into the robot
base frame, and becomes the same QP as path following, ``dx_obj = v dt``, with every fixture hard.

The velocity is followed on the model (the Jacobian, static or adaptive), without a position loop
on the tracker: in rate control the operator closes the position loop, and a loop on the tracked
tip would put the tracker's noise into the velocity (``σ / τ``: 1 mm/s for 0.25 mm of noise and a
0.25 s correction, measured 0.46 mm/s of velocity error against 0.03 mm/s without it, free space,
simulator defaults). A target (the browser handle) is a position goal and is followed in closed
loop, ``dx_obj = k_p (target - tip)``, at most the speed cap's motion in a tick. A released
dead-man asks for no motion: the QP then holds the robot still. When a scripted input ends, the
goal is complete and the run ends.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from tandem._validate import positive
from tandem.control.step import Goal, StepSettings, speed_capped
from tandem.runtime.runner import GoalSource
from tandem.teleop.inputs import InputDevice, OperatorInput

FloatArray = NDArray[np.float64]
_ZERO = np.zeros(3)
_ZERO.flags.writeable = False


@dataclass(frozen=True)
class TeleopGoal:
    """One tick's operator command, base frame.

    Attributes:
        velocity_mps: (3,) commanded tip velocity [m/s] (already clamped).
        target_m: (3,) a tip target [m], or None.
        enabled: the dead-man is held.
        done: the input has ended (the goal is complete).
        commanded_m: (3,) the operator's own motion request this tick [m], within the speed cap
            (set by :meth:`advance`; guidance compares it with what the QP did).

    """

    velocity_mps: FloatArray
    target_m: FloatArray | None = None
    enabled: bool = True
    done: bool = False
    commanded_m: FloatArray | None = None

    @property
    def point(self) -> FloatArray | None:
        """The target, if any."""
        return self.target_m

    def advance(
        self, tip: FloatArray, settings: StepSettings
    ) -> tuple[TeleopGoal, FloatArray | None]:
        """The request: ``v dt``, or towards the target; none when released; None when done."""
        if self.done:
            return self, None
        if not self.enabled:
            request = _ZERO
        elif self.target_m is not None:
            # At most a tick's speed, as the step takes it: the guidance compares the request
            # with what the QP did, and the speed cap is no fixture pushing back.
            request = speed_capped(settings.kp * (self.target_m - tip), settings)
        else:
            request = self.velocity_mps * settings.dt
        return replace(self, commanded_m=request), request


class TeleopSource(GoalSource):
    """Reads the input device every tick and makes the tick's :class:`TeleopGoal`.

    Args:
        device: the operator's input.
        T_base_cup: the believed cup frame (the operator works in it).
        max_speed_mps: the commanded speed is clamped to this (default 2 mm/s).

    """

    def __init__(
        self, device: InputDevice, *, T_base_cup: FloatArray, max_speed_mps: float = 0.002
    ) -> None:
        super().__init__(TeleopGoal(_ZERO, enabled=False))
        self.device = device
        self.max_speed_mps = positive("max_speed_mps", max_speed_mps)
        self._R = np.asarray(T_base_cup[:3, :3], dtype=np.float64)
        self._t = np.asarray(T_base_cup[:3, 3], dtype=np.float64)
        self.last_input: OperatorInput | None = None
        self.command_cup_mps = np.zeros(3)  # the clamped command of the last tick (cup frame)

    def goal_for_tick(self, time_s: float, previous: Goal) -> Goal:
        """The goal for the tick at ``time_s``, from the device's latest input."""
        del previous
        inp = self.device.read(time_s)
        self.last_input = inp
        v = np.asarray(inp.velocity_mps, dtype=np.float64)
        speed = math.sqrt(float(v @ v))
        if speed > self.max_speed_mps:
            v = v * (self.max_speed_mps / speed)
        if not inp.enabled or inp.done:
            v = np.zeros(3)
        self.command_cup_mps = v
        target = None
        if inp.target_m is not None:
            target = self._R @ np.asarray(inp.target_m, dtype=np.float64) + self._t
        return TeleopGoal(self._R @ v, target, inp.enabled, inp.done)

    def progress(self, goal: Goal) -> tuple[int, int]:
        """Teleoperation has no waypoints."""
        del goal
        return 0, 0
