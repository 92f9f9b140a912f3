"""One runner for simulated and real devices: read → measure → control → supervise → send → log.

The loop runs at the pacer's period. Every exit path — the goal reached, a supervisor stop, a
device error, the time limit, SIGINT/SIGTERM, an exception — ends in ``stop()`` on every device
and ``on_end`` to every observer with a status that says why; nothing is commanded after an error.

A stop found outside a tick's own verdict (a device that fails when read, a missed deadline, the
time limit, a stop signal) is told to the observers as one closing tick: the last measured
joints, the last control step, the supervisor's STOP and nothing sent. So the last row of a run
log always says how a stopped run stopped.

The loop times its parts (:class:`~tandem.runtime.events.LoopTiming`, in the outcome): the
pacer, the device reads and commands, the control step, the supervisor, each observer, and the
rest, its own work.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Sequence
from contextlib import suppress
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem._validate import frozen_new
from tandem.control.controller import Controller
from tandem.control.estimation.adaptive import AdaptiveFeedback
from tandem.control.result import Status, TickResult
from tandem.control.step import (
    Goal,
    Measurement,
    StepOutput,
    StepSettings,
    TipTracking,
    control_step,
)
from tandem.errors import OutputError
from tandem.hardware.interfaces import (
    TIP_TOOL,
    ArmDevice,
    CableDevice,
    DeviceError,
    Pacer,
    TrackerDevice,
    TrackerFrame,
)
from tandem.kinematics.coupled import CoupledState
from tandem.runtime import signals
from tandem.runtime.events import (
    HOLD_STILL,
    LoopTiming,
    Observer,
    RunContext,
    RunOutcome,
    RunStatus,
    Supervision,
    TickEvent,
    Verdict,
)
from tandem.runtime.supervisor import Supervisor

FloatArray = NDArray[np.float64]
_NO_MARKER = np.full(3, np.nan)
_NO_MARKER.flags.writeable = False


@dataclass
class Devices:
    """The devices of one run and the clock that paces it."""

    arm: ArmDevice
    cable: CableDevice
    tracker: TrackerDevice | None
    pacer: Pacer

    def all(self) -> list[ArmDevice | CableDevice | TrackerDevice]:
        """The devices, the arm first (it is the one to stop first)."""
        out: list[ArmDevice | CableDevice | TrackerDevice] = [self.arm, self.cable]
        if self.tracker is not None:
            out.append(self.tracker)
        return out


class GoalSource:
    """Gives the goal for each tick; the default keeps the goal the control step returned.

    A path is one :class:`~tandem.control.step.PathState` that the step advances; a
    teleoperation source makes a new goal every tick from the operator's input.
    """

    def __init__(self, goal: Goal) -> None:
        self.initial = goal

    def goal_for_tick(self, time_s: float, previous: Goal) -> Goal:
        """The goal to pursue this tick, given the one the last tick left."""
        return previous

    def progress(self, goal: Goal) -> tuple[int, int]:
        """``(waypoints reached, waypoints in all)`` (0, 0 for goals without waypoints)."""
        waypoints = getattr(goal, "waypoints", None)
        if waypoints is None:
            return 0, 0
        return waypoints_reached(goal), int(waypoints.shape[0])

    def points(self) -> FloatArray:
        """(N, 3) the path's points in the base frame [m], for logs and views."""
        waypoints = getattr(self.initial, "waypoints", None)
        return np.zeros((0, 3)) if waypoints is None else np.asarray(waypoints)


def waypoints_reached(goal: Goal) -> int:
    """The waypoints a goal has reached (0 for a goal without waypoints).

    Its ``reached`` where it has one (a path tracker's passed waypoints less those it passed too
    far off the path), else its ``index``.
    """
    return int(getattr(goal, "reached", getattr(goal, "index", 0)))


@dataclass(frozen=True)
class DeviceTiming:
    """One tick's traffic with each device [s] (:meth:`Runner.time_devices`)."""

    arm_s: float
    cable_s: float
    tracker_s: float

    @property
    def total_s(self) -> float:
        """All three."""
        return self.arm_s + self.cable_s + self.tracker_s


class Runner:
    """Drives a controller on a set of devices under a supervisor.

    Args:
        devices: arm, cable, tracker and pacer.
        controller: the QP controller (its kinematics are what the controller believes).
        goals: the goal source.
        step_settings: gains, speed limit, period (``dt`` must equal the pacer's period).
        supervisor: the safety supervisor.
        T_base_ref: the believed pose of the tracker's reference body [m] (tracker → base).
        T_base_cup: the believed cup frame [m], for observers.
        observers: who follows the run.
        time_limit_s: stop when the run takes longer than this (None: no limit).
        meta: what observers may record about the run's configuration.

    """

    def __init__(
        self,
        *,
        devices: Devices,
        controller: Controller,
        goals: GoalSource,
        step_settings: StepSettings,
        supervisor: Supervisor,
        T_base_ref: FloatArray,
        T_base_cup: FloatArray,
        observers: Sequence[Observer] = (),
        time_limit_s: float | None = None,
        meta: dict[str, object] | None = None,
        feedback: AdaptiveFeedback | None = None,
    ) -> None:
        if abs(devices.pacer.period_s - step_settings.dt) > 1e-12:
            raise ValueError(
                f"the control period {step_settings.dt} s differs from the pacer's "
                f"{devices.pacer.period_s} s"
            )
        self.devices = devices
        self.controller = controller
        self.goals = goals
        self.settings = step_settings
        self.supervisor = supervisor
        self._R_br = np.asarray(T_base_ref[:3, :3], dtype=np.float64)
        self._t_br = np.asarray(T_base_ref[:3, 3], dtype=np.float64)
        self.context = RunContext(
            kinematics=controller.kinematics,
            T_base_ref=np.asarray(T_base_ref, dtype=np.float64),
            T_base_cup=np.asarray(T_base_cup, dtype=np.float64),
            goal_points_base=goals.points(),
            period_s=step_settings.dt,
            meta=dict(meta or {}),
        )
        self.observers = list(observers)
        self.time_limit_s = time_limit_s
        self.feedback = feedback
        self.timing: LoopTiming | None = None  # the last run's, once it has ended
        self._marker_frame: TrackerFrame | None = None
        self._marker = _NO_MARKER

    def warm_up(self, state: CoupledState, q: FloatArray) -> None:
        """Pay the first tick's one-off costs at ``state`` (``q`` (7,)) before the loop.

        The controller's compiled problem and the supervisor's step check are built, and their
        kernels loaded, on first use: tens of milliseconds, several periods of a real arm, so
        that the first tick would miss its deadline. One solve towards no motion and one check of
        the zero step do it here; neither keeps anything from them, and nothing is commanded.
        """
        dt = self.settings.dt
        self.controller.solve(state, np.zeros(3), dt=dt)
        zero = np.zeros(7)
        lagging = self.supervisor.settings.servo_lag != 0.0
        self.supervisor.check_dq(state, q, zero, zero if lagging else None)

    def time_devices(self, ticks: int = 5) -> DeviceTiming:
        """The median time of one tick's traffic with each device, over ``ticks`` holding ticks.

        Each: the arm read, the cable read and commanded to the length it reads (what a holding
        tick sends it: nothing moves), the tracker read. The arm is sent nothing: its first
        command arms its watchdog, which the setup before the loop must not have to feed.

        Raises:
            DeviceError: a device failed (nothing more is sent to any).

        """
        dev = self.devices
        clock = time.perf_counter
        samples: list[tuple[float, float, float]] = []
        for _ in range(ticks):
            c0 = clock()
            dev.arm.read()
            c1 = clock()
            dev.cable.command_length(dev.cable.read().length_m)
            c2 = clock()
            if dev.tracker is not None:
                dev.tracker.read()
            samples.append((c1 - c0, c2 - c1, clock() - c2))
        arm, cable, tracker = (float(np.median(column)) for column in zip(*samples, strict=True))
        return DeviceTiming(arm_s=arm, cable_s=cable, tracker_s=tracker)

    def run(self) -> RunOutcome:
        """Run until the goal is reached or something stops it; always stops every device."""
        with signals.catching():
            return self._run()

    def _run(self) -> RunOutcome:
        for obs in self.observers:
            obs.on_start(self.context)
        dev = self.devices
        goal = self.goals.initial
        tracking = TipTracking()
        statuses: dict[str, int] = {}
        regularised = 0
        status, reason = RunStatus.COMPLETED, ""
        error: BaseException | None = None
        ticks = 0
        t = t0 = 0.0
        settings = self.settings
        dt = settings.dt
        q_last = np.full(7, np.nan)  # the last joints measured (for a closing tick)
        out_last: StepOutput | None = None
        timing = LoopTiming()
        observed = [(obs, type(obs).__name__) for obs in self.observers]
        observer_s = {name: 0.0 for _, name in observed}
        pacer_s = devices_s = control_s = supervisor_s = 0.0
        clock = time.perf_counter
        loop0 = clock()
        try:
            while True:
                received = signals.requested()
                if received is not None:
                    status, reason = RunStatus.INTERRUPTED, f"{received} received"
                    self._hold_all(None)
                    if ticks:  # the log's last row says that the run stopped, and why
                        at = t + dt  # (the tick that did not start)
                        self._closing_tick(ticks, at, q_last, out_last, goal, tracking, reason)
                        ticks += 1
                    break
                c0 = clock()
                try:
                    t = dev.pacer.begin()
                except DeviceError as exc:  # (a pacer on the arm's own clock)
                    status, reason = self._device_stop(
                        exc, ticks, t, q_last, out_last, goal, tracking
                    )
                    ticks += 1
                    break
                c1 = clock()
                pacer_s += c1 - c0
                if ticks == 0:
                    t0 = t - dt
                if self.time_limit_s is not None and t - t0 > self.time_limit_s:
                    status = RunStatus.STOPPED
                    reason = f"time limit of {self.time_limit_s:g} s reached"
                    self._hold_all(None)
                    self._closing_tick(ticks, t, q_last, out_last, goal, tracking, reason)
                    ticks += 1
                    break
                try:
                    arm = dev.arm.read()
                    cable = dev.cable.read()
                    frame = dev.tracker.read() if dev.tracker is not None else None
                except DeviceError as exc:
                    status, reason = self._device_stop(
                        exc, ticks, t, q_last, out_last, goal, tracking
                    )
                    ticks += 1
                    break
                c2 = clock()
                devices_s += c2 - c1
                q = np.empty(7)
                q[:6] = arm.q
                q[6] = cable.length_m
                q_last = q
                marker = self._marker_base(frame)
                c3 = clock()
                verdict = self.supervisor.check_inputs(t, q, frame, marker)
                c4 = clock()
                goal = self.goals.goal_for_tick(t, goal)
                meas = frozen_new(
                    Measurement,
                    {
                        "q": q,
                        # A marker the supervisor does not believe (it jumped) reaches the
                        # controller as out of sight: no tracking offset, filter or waypoint
                        # is updated from it.
                        "marker_base": marker if self.supervisor.marker_believed else _NO_MARKER,
                        "frame": frame.frame if frame is not None else 0,
                        "time_s": t,
                        "marker_time_s": frame.time_s if frame is not None else t,
                        "arm_velocity": arm.qd,
                    },
                )
                c5 = clock()
                out = control_step(self.controller, meas, goal, tracking, settings, self.feedback)
                c6 = clock()
                control_s += c6 - c5
                goal, tracking = out.goal, out.tracking
                out_last = out
                key = out.status.value
                statuses[key] = statuses.get(key, 0) + 1
                regularised += out.result.regularised
                if verdict.action is Supervision.RUN:
                    verdict = self.supervisor.check_step(t, q, out, arm.qd)
                c7 = clock()
                supervisor_s += (c4 - c3) + (c7 - c6)
                sent = False
                hold = HOLD_STILL
                if verdict.action is Supervision.STOP:
                    status, reason = RunStatus.STOPPED, verdict.reason
                    self._hold_all(None)
                else:
                    try:
                        if verdict.action is Supervision.RUN:
                            dev.arm.command_velocity(out.dq[:6] / dt)
                            dev.cable.command_length(float(q[6] + out.dq[6]))
                            sent = True
                        else:  # still: a lagging arm is braked, not left to coast
                            hold = self.supervisor.hold_step(arm.qd)
                            dev.arm.command_velocity(hold[:6] / dt)
                            dev.cable.command_length(float(q[6]))
                    except DeviceError as exc:
                        status, reason = RunStatus.STOPPED, f"device error: {exc}"
                        verdict = Verdict(Supervision.STOP, reason)
                        sent, hold = False, HOLD_STILL  # the zero of the stop is in force
                        self._hold_all(exc.device)
                c8 = clock()
                devices_s += c8 - c7
                event = _tick_event(ticks, t, q, frame, marker, out, verdict, sent, hold)
                ticks += 1
                for obs, name in observed:
                    obs.on_tick(event)
                    c9 = clock()
                    observer_s[name] += c9 - c8
                    c8 = c9
                if verdict.action is Supervision.STOP:
                    break
                if out.status is Status.PATH_COMPLETE:
                    break
                try:
                    work_s = dev.pacer.end()
                except DeviceError as exc:
                    status, reason = self._device_stop(exc, ticks, t, q, out, goal, tracking)
                    ticks += 1
                    break
                c10 = clock()
                pacer_s += c10 - c8
                deadline = self.supervisor.check_deadline(work_s)
                supervisor_s += clock() - c10
                if deadline.action is Supervision.STOP:
                    status, reason = RunStatus.STOPPED, deadline.reason
                    self._hold_all(None)
                    self._closing_tick(ticks, t + work_s, q, out, goal, tracking, reason)
                    ticks += 1
                    break
        except Exception as exc:  # a bug must still leave the devices stopped and the log closed
            status = RunStatus.STOPPED
            # (an output that cannot be written, a full disk, is no bug: its message says which)
            reason = (
                str(exc)
                if isinstance(exc, OutputError)
                else (f"internal error: {type(exc).__name__}: {exc}")
            )
            error = exc
            error.__traceback_text__ = traceback.format_exc()  # type: ignore[attr-defined]
            self._hold_all(None)  # zero velocity first: the last command must not stay in force
        finally:
            self._stop_all()
        timing.ticks = ticks
        timing.total_s = clock() - loop0
        timing.pacer_s, timing.devices_s = pacer_s, devices_s
        timing.control_s, timing.supervisor_s = control_s, supervisor_s
        timing.observers_s = observer_s
        self.timing = timing
        reached, total = self.goals.progress(goal)
        outcome = RunOutcome(
            status=status,
            stop_reason=reason,
            ticks=ticks,
            duration_s=max(t - t0, 0.0),
            waypoints_reached=reached,
            waypoints_total=total,
            statuses=statuses,
            error=error,
            timing=timing,
            regularised_ticks=regularised,
        )
        for obs in self.observers:
            obs.on_end(outcome)
        return outcome

    def _device_stop(
        self,
        exc: DeviceError,
        index: int,
        time_s: float,
        q: FloatArray,
        out: StepOutput | None,
        goal: Goal,
        tracking: TipTracking,
    ) -> tuple[RunStatus, str]:
        """Stop on a device's error: hold the others still, and tell the observers why."""
        reason = f"device error: {exc}"
        self._hold_all(exc.device)
        self._closing_tick(index, time_s, q, out, goal, tracking, reason)
        return RunStatus.STOPPED, reason

    def _closing_tick(
        self,
        index: int,
        time_s: float,
        q: FloatArray,
        out: StepOutput | None,
        goal: Goal,
        tracking: TipTracking,
        reason: str,
    ) -> None:
        """Tell the observers about a stop that no tick's verdict carried (nothing was sent).

        Its row is no control step: status ``stopped``, no solve (the last tick's solve and
        status were copied into it, so that a device error's row read as a solved tick).
        """
        result = TickResult.hold(Status.STOPPED, reason)
        state = out.state if out is not None else None
        tip = out.tip_estimate if out is not None else None
        closing = StepOutput(np.zeros(7), goal, tracking, result, tip, goal.point, state)
        stop = Verdict(Supervision.STOP, reason)
        event = TickEvent(index, time_s, q, None, _NO_MARKER, state, closing, stop, False)
        for obs in self.observers:
            obs.on_tick(event)

    def _marker_base(self, frame: TrackerFrame | None) -> FloatArray:
        if frame is None:
            return _NO_MARKER
        if frame is self._marker_frame:  # the same frame as the last tick: the same marker
            return self._marker
        tool = frame.tools.get(TIP_TOOL)
        marker = _NO_MARKER
        if tool is not None:
            marker = np.asarray(self._R_br @ tool.T_ref_tool[:3, 3] + self._t_br, dtype=np.float64)
            marker.flags.writeable = False  # shared by the ticks that see this frame
        self._marker_frame, self._marker = frame, marker
        return marker

    def _hold_all(self, failed: str | None) -> None:
        """Best-effort hold on every device that has not failed (before stopping them).

        The arm gets zero velocity; the cable is halted where it is (its ``stop``), never sent a
        new length: this tick's reading may be the implausible one that stops the run, and a
        step already sent for this tick must not be taken back by a set-point nobody checked.
        """
        dev = self.devices
        _quietly(lambda: dev.arm.command_velocity(np.zeros(6)), dev.arm.name != failed)
        _quietly(dev.cable.stop, dev.cable.name != failed)

    def _stop_all(self) -> None:
        for device in self.devices.all():
            _quietly(device.stop)


def _tick_event(
    index: int,
    time_s: float,
    q: FloatArray,
    frame: TrackerFrame | None,
    marker: FloatArray,
    out: StepOutput,
    verdict: Verdict,
    sent: bool,
    hold: FloatArray,
) -> TickEvent:
    """The tick's event (built without the frozen dataclass's per-field ``__init__``)."""
    return frozen_new(
        TickEvent,
        {
            "index": index,
            "time_s": time_s,
            "q": q,
            "frame": frame,
            "marker_base": marker,
            "state": out.state,
            "step": out,
            "verdict": verdict,
            "sent": sent,
            "hold_dq": hold,
        },
    )


def _quietly(call: Callable[[], None], enabled: bool = True) -> None:
    """Call a device, ignoring its errors (used only on the way to stopping it)."""
    if not enabled:
        return
    with suppress(Exception):  # stopping must go on whatever one device says
        call()
