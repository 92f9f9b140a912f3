"""What the runner tells its observers: the run's context, every tick, and how the run ended."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Protocol, overload

import numpy as np
from numpy.typing import NDArray

from tandem.control.step import StepOutput
from tandem.hardware.interfaces import TrackerFrame
from tandem.kinematics.coupled import CoupledKinematics, CoupledState

FloatArray = NDArray[np.float64]

#: The hold of an arm that follows its command at once (and of a stop): zero motion, read-only.
HOLD_STILL = np.zeros(7)
HOLD_STILL.flags.writeable = False


class RunStatus(Enum):
    """How a run ended."""

    RUNNING = "running"
    COMPLETED = "completed"  # the goal was reached
    STOPPED = "stopped"  # the supervisor, a device or the time limit ended it
    INTERRUPTED = "interrupted"  # SIGINT / SIGTERM


class Supervision(Enum):
    """The supervisor's verdict on one tick."""

    RUN = "run"  # the step was checked and sent
    HOLD = "hold"  # hold still this tick
    STOP = "stop"  # stop every device and end the run


@dataclass(frozen=True)
class Verdict:
    """A supervision verdict and why."""

    action: Supervision
    reason: str = ""


RUN = Verdict(Supervision.RUN)


@dataclass(frozen=True)
class RunContext:
    """What observers may know about a run before it starts.

    Attributes:
        kinematics: the controller's (believed) kinematics.
        T_base_ref: the believed pose of the tracker's reference body [m].
        T_base_cup: the believed cup frame [m] (origin at p_RCM, z into the cup).
        goal_points_base: (N, 3) the path's waypoints [m] (empty for goals without a path).
        period_s: the control period [s].
        meta: what the run's configuration says about it (for logs).

    """

    kinematics: CoupledKinematics
    T_base_ref: FloatArray
    T_base_cup: FloatArray
    goal_points_base: FloatArray
    period_s: float
    meta: dict[str, Any] = field(default_factory=dict)


class _Active:
    """:attr:`TickEvent.active`: ``step.result.active``, computed on first use and kept.

    A non-data descriptor (no lock, unlike ``functools.cached_property`` in Python 3.11): the
    first access stores the value in the event's ``__dict__``, where later accesses find it.
    """

    @overload
    def __get__(self, obj: None, owner: type | None = None) -> _Active: ...
    @overload
    def __get__(self, obj: TickEvent, owner: type | None = None) -> tuple[str, ...]: ...
    def __get__(
        self, obj: TickEvent | None, owner: type | None = None
    ) -> tuple[str, ...] | _Active:
        if obj is None:
            return self
        value = obj.step.result.active
        obj.__dict__["active"] = value
        return value


@dataclass(frozen=True)
class TickEvent:
    """One control tick as the runner saw and decided it.

    Attributes:
        index: tick number from 0.
        time_s: the tick's time on the runner clock [s].
        q: (7,) measured joints [rad] and cable [m].
        frame: the tracker frame read this tick (None without a tracker).
        marker_base: (3,) the tip marker in the base frame [m] (NaN when not visible).
        state: the believed kinematics at ``q`` (None when the reading was invalid).
        step: the control step's output.
        verdict: the supervisor's verdict.
        sent: whether ``step.dq`` was commanded (False: held still or stopped).
        hold_dq: (7,) what a tick that holds commanded instead [rad, m]: zeros, or with a servo
            lag the command that brakes the arm where it is
            (:meth:`~tandem.runtime.supervisor.Supervisor.hold_step`); zeros when stopped.
        active: the fixtures with an active row this tick (``step.result.active``, computed
            once).

    """

    index: int
    time_s: float
    q: FloatArray
    frame: TrackerFrame | None
    marker_base: FloatArray
    state: CoupledState | None
    step: StepOutput
    verdict: Verdict
    sent: bool
    hold_dq: FloatArray = field(default_factory=lambda: HOLD_STILL)

    @property
    def dq_sent(self) -> FloatArray:
        """(7,) the step actually commanded (``hold_dq`` when held)."""
        return self.step.dq if self.sent else self.hold_dq

    active = _Active()


@dataclass
class LoopTiming:
    """Where a run's loop spent its wall time, summed over its ticks [s].

    The runner times each part of every tick with ``time.perf_counter``: the pacer (on hardware
    the wait for the period, in simulation the physics of one period), the device reads and
    commands, the control step, the supervisor and each observer. The rest is the runner's own
    work (``runner_s``).
    """

    ticks: int = 0
    total_s: float = 0.0
    pacer_s: float = 0.0
    devices_s: float = 0.0
    control_s: float = 0.0
    supervisor_s: float = 0.0
    observers_s: dict[str, float] = field(default_factory=dict)

    @property
    def runner_s(self) -> float:
        """The loop's own time: everything but the parts timed separately [s]."""
        parts = self.pacer_s + self.devices_s + self.control_s + self.supervisor_s
        return self.total_s - parts - sum(self.observers_s.values())

    def per_tick_us(self) -> dict[str, float]:
        """Each part's mean time per tick [µs]: ``pacer``, ``devices``, ``control``, …, ``total``."""
        n = max(self.ticks, 1)
        out = {
            "pacer": self.pacer_s,
            "devices": self.devices_s,
            "control": self.control_s,
            "supervisor": self.supervisor_s,
            **{f"observer {k}": v for k, v in self.observers_s.items()},
            "runner": self.runner_s,
            "total": self.total_s,
        }
        return {k: v / n * 1e6 for k, v in out.items()}

    def add(self, other: LoopTiming) -> None:
        """Add another run's times to these."""
        self.ticks += other.ticks
        self.total_s += other.total_s
        self.pacer_s += other.pacer_s
        self.devices_s += other.devices_s
        self.control_s += other.control_s
        self.supervisor_s += other.supervisor_s
        for k, v in other.observers_s.items():
            self.observers_s[k] = self.observers_s.get(k, 0.0) + v


@dataclass(frozen=True)
class RunOutcome:
    """How the run ended, and its progress."""

    status: RunStatus
    stop_reason: str
    ticks: int
    duration_s: float
    waypoints_reached: int
    waypoints_total: int
    statuses: dict[str, int]
    error: BaseException | None = None
    timing: LoopTiming | None = None
    #: Ticks whose step was solved on a regularised Hessian (the solver's infeasible retry).
    regularised_ticks: int = 0


class Observer(Protocol):
    """Something that follows a run: a log writer, a live view, a stream to Slicer, a scorer."""

    def on_start(self, context: RunContext) -> None:
        """Before the first tick."""
        ...

    def on_tick(self, tick: TickEvent) -> None:
        """After every tick's commands were sent."""
        ...

    def on_end(self, outcome: RunOutcome) -> None:
        """After every device was stopped (on every exit path)."""
        ...
