"""The cable's play (backlash): the effective cable length behind it, and its width, online.

Between the motor and the CDM the cable has a play of width ``b``: after the motor reverses it
must travel ``b`` before the tip moves again. With the effective length ``e`` (what bends the
CDM) and the motor position ``m``::

    e ← m - b/2  if m - e > b/2   (pulling: the play taken up on the pull side)
    e ← m + b/2  if e - m > b/2   (releasing)

**Identification from separate pull and release estimates.** The tip filter's estimate, compared
with the model tip at the *motor's* length and projected on the cable's column, gives where the
cable acts in metres of cable: ``o = ĉ·(p_est - p_model(m)) / |c| = e - m + E``, with ``E`` the
model's own error. Pulling, ``o = -b/2 + E``; releasing, ``o = +b/2 + E``. The two are averaged
separately (exponentially, over ``memory_s``), only once the motor has travelled ``b̂ + margin``
past its last reversal (so the play is surely taken up), and ``b̂ = ō_release - ō_pull``: ``E``,
which depends on the bend and not on the direction, cancels. The estimate starts at 0 (no play)
unless a width from a calibration is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tandem._validate import positive

#: Motor travel that counts as a change of direction [m] (below it: encoder jitter).
DIRECTION_HYSTERESIS_M = 0.00002
#: The play counts as taken up within this of its side [m] (a few encoder counts).
SIDE_TOLERANCE_M = 0.000001


@dataclass(frozen=True)
class PlaySettings:
    """The play's identification.

    Attributes:
        known_width_m: a width from a calibration (no identification) or None.
        max_width_m: the widest play believed possible (a bound on the estimate).
        margin_m: motor travel past ``b̂`` after a reversal before samples count.
        memory_s: averaging time of the pull and release estimates [s].
        min_samples: samples needed in each direction before the width is used.
        commit_fraction: the motor must be this far into the play (as a fraction of it, and at
            least ``commit_min_m``) before it is crossed at full speed: a brief wish to reverse
            does not commit to a crossing.
        commit_min_m: the least motor travel into the play before a crossing.

    """

    known_width_m: float | None = None
    max_width_m: float = 0.001
    margin_m: float = 0.0001
    memory_s: float = 15.0
    min_samples: int = 30
    commit_fraction: float = 0.15
    commit_min_m: float = 0.00004

    def __post_init__(self) -> None:
        if self.known_width_m is not None:
            positive("known_width_m", self.known_width_m, allow_zero=True)
        positive("max_width_m", self.max_width_m)
        positive("margin_m", self.margin_m, allow_zero=True)
        positive("memory_s", self.memory_s)


class PlayEstimator:
    """The play's state and width; see the module docstring."""

    def __init__(self, settings: PlaySettings | None = None, *, cable_min_m: float = 0.0) -> None:
        self.settings = settings or PlaySettings()
        s = self.settings
        self.width_m = s.known_width_m if s.known_width_m is not None else 0.0
        self.cable_min_m = cable_min_m
        self.effective_m = 0.0
        self.side = 1  # +1: taken up on the pull side, -1: the release side, 0: in between
        self.last_side = 1  # the side it was last on
        self._started = False
        self._direction = 1  # the motor's last direction of travel
        self._extreme = 0.0  # the farthest it got in that direction
        self._turn = 0.0  # where it last changed direction
        self._mean = {1: 0.0, -1: 0.0}
        self._weight = {1: 0.0, -1: 0.0}
        self.samples = {1: 0, -1: 0}
        #: Whether the last estimate reached ``max_width_m`` (and was held there).
        self.at_bound = False

    def reset(self, motor_m: float) -> None:
        """Start with the play taken up on the pull side (the cable was last pulled)."""
        self.effective_m = max(motor_m - 0.5 * self.width_m, self.cable_min_m)
        self._extreme = self._turn = motor_m
        self.side = self.last_side = 1
        self._started = True

    def step(self, motor_m: float) -> None:
        """Follow a new motor position [m]."""
        if not self._started:
            self.reset(motor_m)
            return
        half = 0.5 * self.width_m
        e = self.effective_m
        if motor_m - e > half:
            e = motor_m - half
        elif e - motor_m > half:
            e = motor_m + half
        edge = half - SIDE_TOLERANCE_M
        if motor_m - e >= edge:
            self.side = self.last_side = 1
        elif e - motor_m >= edge:
            self.side = self.last_side = -1
        else:
            self.side = 0
        self.effective_m = self.cable_min_m if self.cable_min_m > e else e  # max(e, min)
        direction = self._direction
        travel = (motor_m - self._extreme) * direction
        if travel < -DIRECTION_HYSTERESIS_M:  # turned at the extreme
            self._direction = -direction
            self._turn = self._extreme
            self._extreme = motor_m
        elif travel > 0.0:
            self._extreme = motor_m

    def band_position(self, motor_m: float) -> float:
        """Where the motor is in the play: +½ pull side taken up, -½ release side, else between."""
        b = self.width_m
        if b <= 0.0:
            return 0.5
        return float((motor_m - self.effective_m) / b)

    def observe(self, offset_m: float, motor_m: float, dt: float) -> None:
        """One sample of where the cable acts, ``offset_m = ĉ·(p_est - p_model(m)) / |c|`` [m].

        Args:
            offset_m: the tip estimate's offset from the motor-length model, in cable metres.
            motor_m: the motor position now.
            dt: time since the last sample [s].

        """
        s = self.settings
        if s.known_width_m is not None or not math.isfinite(offset_m):
            return
        direction = self._direction
        if abs(motor_m - self._turn) < self.width_m + s.margin_m:
            return  # the play may not be taken up yet
        lam = math.exp(-dt / s.memory_s)
        mean, weight, samples = self._mean, self._weight, self.samples
        w = lam * weight[direction] + 1.0
        mean[direction] += (offset_m - mean[direction]) / w
        weight[direction] = w
        samples[direction] += 1
        if samples[1] >= s.min_samples and samples[-1] >= s.min_samples:
            width = mean[-1] - mean[1]
            self.at_bound = width >= s.max_width_m  # the estimate is clipped: the play may be wider
            self.set_width(min(max(width, 0.0), s.max_width_m), motor_m)

    def set_width(self, width_m: float, motor_m: float) -> None:
        """Use a new width, keeping where the motor is in the play (taken up: still taken up)."""
        old = self.width_m
        if abs(width_m - old) < SIDE_TOLERANCE_M:
            return
        if old <= 0.0:  # from no play: taken up in the direction the motor travels
            self.side = self.last_side = self._direction
            u = 0.5 * self._direction
        elif self.side:
            u = 0.5 * self.side
        else:
            u = (motor_m - self.effective_m) / old
        self.width_m = width_m
        self.effective_m = max(motor_m - u * width_m, self.cable_min_m)

    def crossing_target(self) -> float:
        """The motor position where the play is taken up on the side opposite ``last_side``."""
        return self.effective_m - self.last_side * 0.5 * self.width_m

    @property
    def direction(self) -> int:
        """+1 while the motor last moved to pull, -1 to release."""
        return self._direction

    @property
    def reversal_m(self) -> float:
        """Where the motor last changed direction [m]."""
        return self._turn
