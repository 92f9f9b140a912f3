"""Haptic guidance from each tick's QP: push the surgeon's hand back toward what the fixtures allow.

The QP follows the commanded tip motion as far as every hard fixture lets it. What it could *not*
do is the blocked part of the command, as a velocity (cup frame):

    u = (dx_requested - dx_achieved) / dt,   dx_achieved = J_p m   (the QP's own tip motion,
                                                                m the motion its step makes).

In free motion (no fixture active for :data:`FREE_TICKS` ticks in a row) ``u`` is zero to
solver precision and the force is zero: the hand is let go. While a fixture is active, the
blocked command accumulates into a virtual penetration ``x`` (how far the surgeon's command has
pushed past what the fixtures allow), which relaxes with time constant ``τ`` once the command
stops pushing (and on the first free ticks: sliding along a wall, the active set may flicker
from one tick to the next, which must not switch the force on and off); the force is a spring
on ``x`` and a damper on ``u``, capped at the device's limit:

    x ← x∥ + x⊥ e^(-dt/τ) + u dt  (pushing; x∥ the part of x along u, where positive),
    x ← x e^(-dt/τ)  (active, not pushing; free < FREE_TICKS),
    x ← 0  (free for FREE_TICKS ticks),   |x| ≤ F_max / K,   F = -(K x + B ū),   |F| ≤ F_max,

``ū`` is ``u`` low-passed with time constant :data:`DAMPER_FILTER_S` (towards zero while not
pushing; zero once free): the damper on the one-tick blocked velocity alone jumped by over 1 N
from tick to tick while the active set flickered along a rough wall.

``x`` is held to what the capped spring can render (no wind-up): a long push against a wall does
not leave a force that outlasts it.

``-u`` and ``-x`` point from the blocked command back toward the achievable motion, i.e. back into
the safe set. ``K`` [N/m], ``B`` [N per m/s], ``τ`` [s] and ``F_max`` [N] come from the
configuration; a small dead band on ``u`` keeps the solver's rounding from buzzing the device.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem._validate import positive
from tandem.runtime.events import RunContext, RunOutcome, Supervision, TickEvent
from tandem.teleop.inputs import InputDevice

FloatArray = NDArray[np.float64]
#: Ticks in a row with no fixture active that let the hand go (3: 24 ms at 125 Hz).
FREE_TICKS = 3
#: The damper's low-pass on the blocked velocity [s] (three periods at 125 Hz).
DAMPER_FILTER_S = 0.024


@dataclass(frozen=True)
class GuidanceSettings:
    """The guidance law's gains and limits (defaults sized for a Geomagic Touch, ~3.3 N peak).

    Attributes:
        stiffness_n_per_m: K, force per metre of virtual penetration (1000 = 1 N per mm).
        damping_n_s_per_m: B, force per blocked velocity (500 = 0.5 N per mm/s).
        relax_s: τ, how fast the penetration relaxes once the command no longer pushes [s].
        force_limit_n: F_max.
        deadband_mps: blocked velocities below this count as none.

    """

    stiffness_n_per_m: float = 1000.0
    damping_n_s_per_m: float = 500.0
    relax_s: float = 0.2
    force_limit_n: float = 3.0
    deadband_mps: float = 1e-6

    def __post_init__(self) -> None:
        positive("stiffness_n_per_m", self.stiffness_n_per_m, allow_zero=True)
        positive("damping_n_s_per_m", self.damping_n_s_per_m, allow_zero=True)
        positive("relax_s", self.relax_s)
        positive("force_limit_n", self.force_limit_n)
        positive("deadband_mps", self.deadband_mps, allow_zero=True)


class Guidance:
    """The guidance force, tick by tick (stateful: the virtual penetration)."""

    def __init__(self, settings: GuidanceSettings | None = None) -> None:
        self.settings = settings or GuidanceSettings()
        self.penetration_m = np.zeros(3)
        self.force_n = np.zeros(3)
        self.max_force_n = 0.0
        self._free_ticks = 0
        self._blocked_mps = np.zeros(3)  # ū, the damper's filtered blocked velocity

    def update(
        self,
        requested_cup_m: FloatArray,
        achieved_cup_m: FloatArray,
        dt: float,
        *,
        fixture_active: bool,
    ) -> FloatArray:
        """The force (3,) [N] in the cup frame for one tick's requested and achieved tip motion."""
        s = self.settings
        u = (np.asarray(requested_cup_m, dtype=np.float64) - achieved_cup_m) / dt
        pushing = fixture_active and float(np.linalg.norm(u)) >= s.deadband_mps
        self._free_ticks = 0 if fixture_active else self._free_ticks + 1
        share = dt / (DAMPER_FILTER_S + dt)
        if pushing:
            # What was pushed in another direction, or against this one, relaxes as a push that
            # stopped does: after a push down, a push sideways still blocked kept the capped
            # spring pointing up (along the new command's own upward part) for seconds.
            x = self.penetration_m
            along = u / math.sqrt(float(u @ u))
            kept = max(float(x @ along), 0.0) * along
            x = kept + (x - kept) * math.exp(-dt / s.relax_s) + u * dt
            reach = math.sqrt(float(x @ x)) * s.stiffness_n_per_m
            if reach > s.force_limit_n:  # no wind-up beyond what the capped spring renders
                x = x * (s.force_limit_n / reach)
            self.penetration_m = x
            self._blocked_mps = self._blocked_mps + share * (u - self._blocked_mps)
        elif self._free_ticks < FREE_TICKS:
            self.penetration_m = self.penetration_m * math.exp(-dt / s.relax_s)
            self._blocked_mps = self._blocked_mps * (1.0 - share)
        else:  # free motion: nothing holds the hand back
            self.penetration_m = np.zeros(3)
            self._blocked_mps = np.zeros(3)
        f = -(s.stiffness_n_per_m * self.penetration_m + s.damping_n_s_per_m * self._blocked_mps)
        norm = math.sqrt(float(f @ f))
        if norm > s.force_limit_n:
            f = f * (s.force_limit_n / norm)
            norm = s.force_limit_n
        if norm < 1e-9:
            f, norm = np.zeros(3), 0.0
        self.force_n = f
        self.max_force_n = max(self.max_force_n, norm)
        return f


class GuidanceObserver:
    """Runner observer: each tick's guidance force from its QP, rendered on the input device.

    The requested tip motion is the operator's (``v dt``, the goal's ``commanded_m``; else the
    step's objective); the achieved one is the QP's own tip motion at the believed state
    (:attr:`~tandem.control.result.TickResult.achieved_m`: with a servo lag, what the arm realises
    of the command this period; zero when the step was held).
    A fixture counts as pushing back when one is active, or when a requested motion was held.

    Args:
        guidance: the guidance law (its state: the virtual penetration).
        device: the operator's input; its :meth:`render_force` receives the force.
        T_base_cup: the believed cup frame (forces are in it).
        dt: the control period [s].

    """

    def __init__(
        self, guidance: Guidance, device: InputDevice, T_base_cup: FloatArray, dt: float
    ) -> None:
        self.guidance = guidance
        self.device = device
        self._R_cup_base = np.asarray(T_base_cup, dtype=np.float64)[:3, :3].T
        self.dt = positive("dt", dt)
        self.contact_ticks = 0
        self._moved = False  # a step was sent: the robot has followed the hand since the start

    @property
    def force_n(self) -> FloatArray:
        """The last tick's force (3,) [N], cup frame."""
        return self.guidance.force_n

    def on_start(self, context: RunContext) -> None:
        """No force before the first tick."""
        del context
        self.device.render_force(np.zeros(3))

    def on_tick(self, tick: TickEvent) -> None:
        """Compute and render the tick's force (none on the tick that stops the run)."""
        if tick.verdict.action is Supervision.STOP:  # the run ends: nothing pushes back now
            self.guidance.force_n = np.zeros(3)
            self.device.render_force(self.guidance.force_n)
            return
        step = tick.step
        commanded = getattr(step.goal, "commanded_m", None)
        if commanded is None and self._moved:  # held before taking the request (tracker lost)
            commanded = _velocity_request(step.goal, self.dt)  # (not the start's wait for it)
        self._moved |= tick.sent
        requested = commanded if commanded is not None else step.request
        if requested is None:
            requested = np.zeros(3)
        state = step.state
        motion = step.result.achieved_m  # the tip's motion under the step (a servo lag's too)
        if not tick.sent or state is None:
            achieved = np.zeros(3)
        elif motion is not None:
            achieved = motion
        else:
            achieved = state.tip_position_jacobian @ tick.dq_sent
        held = not tick.sent and float(np.linalg.norm(requested)) > 0.0
        force = self.guidance.update(
            self._R_cup_base @ requested,
            self._R_cup_base @ achieved,
            self.dt,
            fixture_active=bool(step.result.active) or held,
        )
        self.device.render_force(force)

    def on_end(self, outcome: RunOutcome) -> None:
        """Let go of the operator's hand."""
        del outcome
        self.guidance.force_n = np.zeros(3)
        self.device.render_force(np.zeros(3))


def _velocity_request(goal: object, dt: float) -> FloatArray | None:
    """An operator's velocity command as this tick's motion [m], or None (a target, released).

    A tick that holds before the control step takes the request (the tracker lost) leaves the
    goal's ``commanded_m`` unset: the hand then felt nothing while the robot stood still.
    """
    v = getattr(goal, "velocity_mps", None)
    if (
        v is None
        or not getattr(goal, "enabled", False)
        or getattr(goal, "target_m", None) is not None
    ):
        return None
    return np.asarray(v, dtype=np.float64) * dt
