"""The simulated surgical setup on one clock: the true CDM, the arm, the cable motor, the tracker.

:class:`SimWorld` is the runner's :class:`~tandem.hardware.Pacer` in simulation: instead of
waiting out a control period, :meth:`SimWorld.begin` advances the physics by one. Its devices
implement the hardware Protocols, so the runner drives them exactly as it drives real ones. The
true state (:attr:`SimWorld.true_state`, :meth:`SimWorld.true_tip_base`) exists only here and is
read only by sim-side scoring, never by the controller.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from tandem.hardware.interfaces import DeviceFault
from tandem.kinematics.coupled import CoupledKinematics, CoupledState
from tandem.kinematics.transforms import invert
from tandem.sim.devices import (
    ArmSimParameters,
    CableSimParameters,
    SimulatedArm,
    SimulatedCable,
    SimulatedTracker,
    TrackerSimParameters,
)
from tandem.sim.faults import GLITCH_JOINT, GLITCH_RAD, OVERRUN_PERIODS, FaultSchedule, due
from tandem.sim.true_arm import FlangePose
from tandem.sim.truth_cdm import TruthCDM, TruthCDMParameters

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SimDeviceSettings:
    """Every simulated device's parameters (assumptions, docs/simulator.md) and injected faults."""

    truth: TruthCDMParameters = field(default_factory=TruthCDMParameters)
    arm: ArmSimParameters = field(default_factory=ArmSimParameters)
    cable: CableSimParameters = field(default_factory=CableSimParameters)
    tracker: TrackerSimParameters = field(default_factory=TrackerSimParameters)
    faults: FaultSchedule = field(default_factory=FaultSchedule)


class SimWorld:
    """Simulated devices sharing one true state, advanced one control period per tick.

    Args:
        kin_true: the true kinematics (arm, true F_Base); its CDM model is not used for the tip.
        T_base_ref: true pose of the tracker's reference body.
        q0: (7,) the start configuration (arm joints [rad], motor cable length [m]).
        dt: the control period [s].
        rng: the tracker's random generator.
        settings: device parameters and faults.

    Attributes:
        T_base_cdmbase: (4, 4) the true CDM base pose at the current time [m].

    """

    T_base_cdmbase: FloatArray
    _true_tip: FloatArray
    _true_state: CoupledState | None

    def __init__(
        self,
        kin_true: CoupledKinematics,
        T_base_ref: FloatArray,
        q0: FloatArray,
        *,
        dt: float,
        rng: np.random.Generator,
        settings: SimDeviceSettings | None = None,
    ) -> None:
        cfg = settings or SimDeviceSettings()
        self.settings = cfg
        self.period_s = float(dt)
        self.time_s = 0.0
        self.kin_true = kin_true
        clock = self.now
        rate = 1.0 / dt
        self.arm = SimulatedArm(q0[:6], dataclasses.replace(cfg.arm, rate_hz=rate), clock)
        self.cable = SimulatedCable(float(q0[6]), rate, cfg.cable, clock)
        self.truth = TruthCDM(cfg.truth)
        self.truth.reset(self.cable.position)
        self.tracker = SimulatedTracker(invert(T_base_ref), rng, cfg.tracker)
        self.faults = cfg.faults
        self._any_faults = cfg.faults.any
        self.cable_speed_mps = 0.0
        self._overrun_done = False
        self._glitch_done = False
        self._fault_started: set[str] = set()
        self._flange_pose = FlangePose(kin_true.arm)
        self._T_flange_cdmbase = np.ascontiguousarray(kin_true.T_flange_cdmbase, dtype=np.float64)
        self._settle()

    def now(self) -> float:
        """Simulated time [s]."""
        return self.time_s

    def true_q(self) -> FloatArray:
        """(7,) true joint angles [rad] and motor cable length [m]."""
        return np.concatenate([self.arm.q, [self.cable.position]])

    @property
    def true_state(self) -> CoupledState:
        """The true kinematic state at the current time (built on first use each period)."""
        if self._true_state is None:
            self._true_state = CoupledState.build(self.kin_true, self.true_q())
        return self._true_state

    def true_points_base(self, fractions: Sequence[float] | FloatArray) -> FloatArray:
        """(k, 3) the true CDM's points at ``fractions`` of its length, base frame [m] (now)."""
        return self.cdm_to_base(self.truth.points_at(np.asarray(fractions, dtype=np.float64)))

    def cdm_to_base(self, points_cdmbase: FloatArray) -> FloatArray:
        """(k, 3) points of the true CDM base frame [m] in the robot base frame, now."""
        T = self.T_base_cdmbase
        return np.asarray(points_cdmbase @ T[:3, :3].T + T[:3, 3], dtype=np.float64)

    def true_tip_base(self) -> FloatArray:
        """(3,) the true CDM tip in the base frame [m] (at the current time; read-only)."""
        return self._true_tip

    # -- Pacer ------------------------------------------------------------------------------------
    def begin(self) -> float:
        """Advance the physics by one period and publish the tracker frames that are due."""
        self.time_s += self.period_s
        t = self.time_s
        before = self.cable.position
        self.arm.step()
        self.cable.step()
        self.cable_speed_mps = (self.cable.position - before) / self.period_s
        self.truth.actuate(self.cable.position)
        self._settle()
        if self._any_faults:
            self._inject(t)
        self.tracker.observe(
            t, self._true_tip, self.T_base_cdmbase[:3, :3], self.truth.tip_rotation()
        )
        return t

    def _settle(self) -> None:
        """The true CDM base and tip at the devices' new positions.

        Only the arm's flange pose is evaluated each period (:meth:`FlangePose.mounted`: the
        same arithmetic as :meth:`CoupledState.build`, so the values are identical, to rounding
        where numba's BLAS and numpy's differ); the full true state, with its Jacobians, is built
        only when something asks for :attr:`true_state`.
        """
        T, tip = self._flange_pose.mounted(self.arm.q, self._T_flange_cdmbase, self.truth.tip())
        self.T_base_cdmbase = T
        tip.flags.writeable = False
        self._true_tip = tip
        self._true_state = None

    def end(self) -> float:
        """The tick's work time on the simulated clock: zero, unless an overrun is injected."""
        f = self.faults
        if not self._overrun_done and due(f.deadline_overrun_at_s, self.time_s):
            self._overrun_done = True
            return OVERRUN_PERIODS * self.period_s
        return 0.0

    def _inject(self, t: float) -> None:
        f = self.faults
        if due(f.tracker_freeze_at_s, t) and self._start("freeze"):
            self.tracker.freeze()
        if due(f.tracker_dropout_at_s, t) and self._start("dropout"):
            self.tracker.block(t, f.tracker_dropout_s)
        if due(f.arm_error_at_s, t) and self._start("arm"):
            self.arm.fail(DeviceFault.PROTECTIVE_STOP, "injected fault: protective stop")
        if due(f.cable_error_at_s, t) and self._start("cable"):
            self.cable.fail(DeviceFault.DRIVE_FAULT, "injected fault: drive fault")
        if due(f.tracker_jump_at_s, t) and self._start("jump"):
            self.tracker.shift(t, np.array([f.tracker_jump_m, 0.0, 0.0]), f.tracker_jump_s)
        if not self._glitch_done and due(f.encoder_glitch_at_s, t):
            self._glitch_done = True
            offset = np.zeros(6)
            offset[GLITCH_JOINT] = GLITCH_RAD
            self.arm.glitch_once(offset)

    def _start(self, name: str) -> bool:
        if name in self._fault_started:
            return False
        self._fault_started.add(name)
        return True
