"""Simulated UR5, cable actuator and optical tracker, implementing the :mod:`tandem.hardware` Protocols.

The physics (``step``, ``observe``) is driven by :class:`~tandem.sim.world.SimWorld` once per
control period; the runner only sees the Protocol methods (``read``, ``command_*``, ``stop``,
``close``). Each device can be told to fail (:meth:`fail`), as a real one would, by raising
:class:`~tandem.hardware.DeviceError` from then on. Parameters are assumptions
(docs/simulator.md).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem._validate import frozen_new
from tandem.hardware.interfaces import (
    TIP_TOOL,
    ArmReading,
    CableReading,
    DeviceError,
    DeviceFault,
    ToolPose,
    TrackerFrame,
)
from tandem.kinematics.jit import NUMBA_AVAILABLE

FloatArray = NDArray[np.float64]
Clock = Callable[[], float]


def _zero_clock() -> float:
    return 0.0


class _Faultable:
    """A latched device fault: once set, every call raises it."""

    name = "sim_device"
    _fault: DeviceError | None = None
    _stopped: bool = False

    def fail(self, fault: DeviceFault, message: str) -> None:
        """From now on, every call raises ``DeviceError(self.name, fault, message)``."""
        self._fault = DeviceError(self.name, fault, message)

    def _check(self) -> None:
        if self._fault is not None:
            raise self._fault

    def _check_command(self) -> None:
        self._check()
        if self._stopped:
            raise DeviceError(self.name, DeviceFault.COMMAND_REJECTED, "stopped: commands refused")


@dataclass(frozen=True)
class ArmSimParameters:
    """UR5 velocity servo (``speedJ``): the joint velocity follows the command with a lag.

    The velocity is a first-order lag of the command (time constant
    ``velocity_time_constant_s``), integrated exactly over each period: from ``qd0`` under a
    command ``u`` the joints move ``u·dt + (qd0 - u)·τ(1 - e^(-dt/τ))``, so a fraction
    :attr:`SimulatedArm.servo_lag` of a period's motion is still the previous velocity's (the
    controller is told this fraction; a real arm's is measured). ``encoder_resolution_rad``
    quantises the reported angles only; the servo integrates at full resolution, as the robot
    controller does.
    """

    rate_hz: float = 125.0
    velocity_time_constant_s: float = 0.002
    encoder_resolution_rad: float = 2.0 * np.pi / 2**20
    speed_limit_rad_s: float = np.pi

    def velocity_step(self, rate_hz: float) -> float:
        """``α = 1 - e^(-dt/τ)``: the share of the command the velocity reaches in one period."""
        return float(1.0 - np.exp(-(1.0 / rate_hz) / self.velocity_time_constant_s))

    def servo_lag_at(self, rate_hz: float) -> float:
        """The servo's lag ``c = τ α / dt`` at a control rate (:attr:`SimulatedArm.servo_lag`)."""
        return self.velocity_time_constant_s * self.velocity_step(rate_hz) / (1.0 / rate_hz)

    def highest_rate_hz(self) -> float:
        """The fastest control rate whose lag stays below ½ (the controller's plan is stable)."""
        low, high = 1.0, 1e6  # the lag grows with the rate
        for _ in range(100):
            mid = 0.5 * (low + high)
            low, high = (mid, high) if self.servo_lag_at(mid) < 0.5 else (low, mid)
        return low


class SimulatedArm(_Faultable):
    """Joints follow commanded velocities (``speedJ`` semantics), re-sent every period."""

    name = "sim_arm"

    def __init__(
        self, q0: FloatArray, params: ArmSimParameters | None = None, clock: Clock = _zero_clock
    ) -> None:
        self.params = params or ArmSimParameters()
        self.q = np.array(q0, dtype=np.float64)
        self.qd = np.zeros_like(self.q)
        self._qd_cmd = np.zeros_like(self.q)
        self._dt = 1.0 / self.params.rate_hz
        self._alpha = self.params.velocity_step(self.params.rate_hz)
        self._lag_s = self.params.velocity_time_constant_s * self._alpha  # τ(1 - e^(-dt/τ))
        self._clock = clock
        self._glitch: FloatArray | None = None
        self._step_kernel = None
        # The encoder reading of the current self.q, when the compiled period made it.
        self._reading_for: FloatArray | None = None
        self._reading_q = self.q
        if NUMBA_AVAILABLE:
            from tandem.sim.kernels import arm_step, encoder_reading, velocity_clamp

            self._step_kernel = arm_step
            self._encoder_kernel = encoder_reading
            self._clamp_kernel = velocity_clamp

    # -- ArmDevice ------------------------------------------------------------------------------
    def read(self) -> ArmReading:
        """Encoder reading [rad] and the servo's velocity [rad/s]."""
        self._check()
        res = self.params.encoder_resolution_rad
        if self._reading_for is self.q:  # the compiled period's reading of these joints
            q, self._reading_for = self._reading_q, None  # each reading its own array
        elif self._step_kernel is not None and self.q.shape == (6,):
            q = np.empty(6)  # the arithmetic below, compiled (the same bits)
            self._encoder_kernel(self.q, res, q)
        else:
            q = np.rint(self.q / res) * res  # np.round's arithmetic without its wrapper
        if self._glitch is not None:
            q = q + self._glitch
            self._glitch = None
        return frozen_new(ArmReading, {"q": q, "qd": self.qd.copy(), "time_s": self._clock()})

    def command_velocity(self, qd: FloatArray) -> None:
        """Joint velocity command [rad/s] for the next period (the servo saturates at its limit)."""
        self._check_command()
        lim = self.params.speed_limit_rad_s
        cmd = np.asarray(qd, dtype=np.float64)
        if self._step_kernel is not None and cmd.ndim == 1:
            out = np.empty_like(cmd)  # the clamp below, compiled (the same bits)
            self._clamp_kernel(cmd, lim, out)
            self._qd_cmd = out
            return
        self._qd_cmd = np.minimum(np.maximum(cmd, -lim), lim)

    def stop(self) -> None:
        """Zero velocity; later commands are refused."""
        self._qd_cmd = np.zeros_like(self.q)
        self._stopped = True

    def close(self) -> None:
        """Nothing to disconnect."""
        self.stop()

    # -- simulation -----------------------------------------------------------------------------
    def glitch_once(self, offset: FloatArray) -> None:
        """The next reading is off by ``offset`` [rad] (an implausible encoder value)."""
        self._glitch = np.asarray(offset, dtype=np.float64)

    def step(self) -> None:
        """Advance one robot period (the velocity settles within the period, then integrates)."""
        kernel = self._step_kernel
        if kernel is not None and self._qd_cmd.shape == self.q.shape:
            # The arithmetic below, compiled (the same bits); new arrays each period, as below.
            q, qd = np.empty_like(self.q), np.empty_like(self.qd)
            # With the encoder reading of the new joints, which read() hands out once.
            reading = np.empty_like(q)
            res = self.params.encoder_resolution_rad
            args = (self._alpha, self._dt, self._lag_s, q, qd, res, reading)
            kernel(self.q, self.qd, self._qd_cmd, *args)
            self.q, self.qd = q, qd
            self._reading_q, self._reading_for = reading, q
            return
        qd0, cmd = self.qd, self._qd_cmd
        self.qd = qd0 + self._alpha * (cmd - qd0)
        self.q = self.q + (cmd * self._dt + (qd0 - cmd) * self._lag_s)

    @property
    def servo_lag(self) -> float:
        """The fraction ``c`` of a period's motion set by the velocity at its start.

        A period moves the joints ``(1 - c)·u·dt + c·qd0·dt`` under the command ``u`` from the
        velocity ``qd0``: ``c = τ(1 - e^(-dt/τ)) / dt``.
        """
        return self._lag_s / self._dt


@dataclass(frozen=True)
class CableSimParameters:
    """Cable motor: profile position with a speed limit and a lag; encoder in 49,152 counts/mm."""

    time_constant_s: float = 0.002
    speed_limit_mps: float = 0.002
    counts_per_m: float = 49_152_000.0


class SimulatedCable(_Faultable):
    """Motor position follows the target; :attr:`position` drives the true CDM."""

    name = "sim_cable"

    def __init__(
        self,
        length0_m: float,
        rate_hz: float,
        params: CableSimParameters | None = None,
        clock: Clock = _zero_clock,
    ) -> None:
        self.params = params or CableSimParameters()
        self.position = float(length0_m)
        self._target = self.position
        dt = 1.0 / rate_hz
        # Python floats (not numpy scalars): the same values, and the per-period arithmetic on
        # the motor position stays in cheap float operations.
        self._alpha = float(1.0 - np.exp(-dt / self.params.time_constant_s))
        self._max_step = float(self.params.speed_limit_mps * dt)
        self._counts_per_m = float(self.params.counts_per_m)
        self._clock = clock

    # -- CableDevice ----------------------------------------------------------------------------
    def read(self) -> CableReading:
        """Encoder reading [m]."""
        self._check()
        c = self._counts_per_m
        counts = self.position * c
        # round() is round-half-even, as np.round; copysign keeps np.round's -0.0 for a count
        # that rounds to zero from below, so the reading is the same float either way.
        length = math.copysign(round(counts) / c, counts)
        return frozen_new(CableReading, {"length_m": length, "time_s": self._clock()})

    def command_length(self, length_m: float) -> None:
        """New target [m]."""
        self._check_command()
        self._target = float(length_m)

    def stop(self) -> None:
        """Halt where the motor is; later commands are refused."""
        self._target = self.position
        self._stopped = True

    def close(self) -> None:
        """Nothing to disconnect."""
        self.stop()

    # -- simulation -----------------------------------------------------------------------------
    def step(self) -> None:
        """Advance one robot period."""
        move = self._alpha * (self._target - self.position)
        self.position += max(-self._max_step, min(self._max_step, move))


@dataclass(frozen=True)
class TrackerSimParameters:
    """Optical tracker: rate, latency, noise and line-of-sight loss.

    ``noise_rms_m`` is the 3-D RMS of the position (paper: Polaris 0.35 mm); each axis gets
    ``rms / √3``. The orientation is reported without noise (the controller uses the position
    only). A dropout starts with probability ``dropout_rate_hz · frame period`` per frame and
    lasts a uniform time in ``dropout_duration_s``.
    """

    rate_hz: float = 60.0
    latency_s: float = 0.015
    noise_rms_m: float = 0.00035
    dropout_rate_hz: float = 0.02
    dropout_duration_s: tuple[float, float] = (0.1, 0.6)


#: What the tracker history keeps per sample: time, true tip position, and what gives its
#: orientation (the CDM base rotation and the CDM's own tip rotation).
_Sample = tuple[float, FloatArray, FloatArray, FloatArray]
_EYE4 = np.eye(4)
_EYE4.flags.writeable = False  # copied for each frame's pose


class SimulatedTracker(_Faultable):
    """Reports the tip marker in the reference frame; NaN while the line of sight is lost."""

    name = "sim_tracker"

    def __init__(
        self,
        T_ref_base: FloatArray,
        rng: np.random.Generator,
        params: TrackerSimParameters | None = None,
    ) -> None:
        self.params = params or TrackerSimParameters()
        self._R = np.asarray(T_ref_base[:3, :3])
        self._t = np.asarray(T_ref_base[:3, 3])
        self._rng = rng
        self._axis_sigma_m = self.params.noise_rms_m / np.sqrt(3.0)  # each axis' noise
        self._history: deque[_Sample] = deque(maxlen=256)
        self._frame = TrackerFrame({TIP_TOOL: ToolPose.missing()}, 0, 0.0)
        self._next_time = 0.0
        self._lost_until = -1.0
        self._blocked: tuple[float, float] | None = None
        self._shift: tuple[float, float, FloatArray] | None = None  # start, end, offset
        self._frozen = False
        self._pose_kernel = None
        if NUMBA_AVAILABLE:
            from tandem.sim.kernels import tracker_pose

            self._pose_kernel = tracker_pose

    # -- TrackerDevice --------------------------------------------------------------------------
    def read(self) -> TrackerFrame:
        """The newest published frame."""
        self._check()
        return self._frame

    def stop(self) -> None:
        """Nothing to stop."""
        self._stopped = True

    def close(self) -> None:
        """Nothing to disconnect."""
        self.stop()

    # -- simulation -----------------------------------------------------------------------------
    def freeze(self) -> None:
        """Keep delivering the current frame from now on (no new frame numbers)."""
        self._frozen = True

    def block(self, start_s: float, duration_s: float) -> None:
        """The marker is out of sight for frames captured in ``[start_s, start_s + duration_s)``."""
        self._blocked = (start_s, start_s + duration_s)

    def shift(
        self, start_s: float, offset_ref_m: FloatArray, duration_s: float | None = None
    ) -> None:
        """Frames captured from ``start_s`` on report the marker ``offset_ref_m`` (3,) off [m].

        In the tracker's reference frame: as when the reference body is bumped (for good), or,
        for ``duration_s``, a reflection.
        """
        end = math.inf if duration_s is None else start_s + duration_s
        self._shift = (start_s, end, np.asarray(offset_ref_m, dtype=np.float64))

    def observe(
        self, time_s: float, tip_base: FloatArray, R_base_cdmbase: FloatArray, R_cdm_tip: FloatArray
    ) -> None:
        """Record the true tip pose at ``time_s`` and publish the frames that are due."""
        self._history.append((time_s, tip_base, R_base_cdmbase, R_cdm_tip))
        p = self.params
        latency = p.latency_s
        while self._next_time + latency <= time_s:
            capture = self._next_time
            if not self._frozen:
                self._publish(capture)
            self._next_time += 1.0 / p.rate_hz

    def _publish(self, capture_s: float) -> None:
        p = self.params
        if capture_s >= self._lost_until and self._rng.random() < p.dropout_rate_hz / p.rate_hz:
            lo, hi = p.dropout_duration_s
            self._lost_until = capture_s + self._rng.uniform(lo, hi)
        sample = self._at(capture_s)
        blocked = self._blocked is not None and self._blocked[0] <= capture_s < self._blocked[1]
        if capture_s < self._lost_until or sample is None or blocked:
            tool = ToolPose.missing()
        else:
            noise = self._rng.normal(scale=self._axis_sigma_m, size=3)
            _, tip, R_bc, R_ct = sample
            if self._pose_kernel is not None:  # the arithmetic below, compiled (the same bits)
                T = np.empty((4, 4))
                self._pose_kernel(self._R, self._t, R_bc, R_ct, tip, noise, T)
            else:
                T = _EYE4.copy()  # np.eye(4), then the pose
                T[:3, :3] = self._R @ (R_bc @ R_ct)
                T[:3, 3] = self._R @ tip + self._t + noise
            if self._shift is not None and self._shift[0] <= capture_s < self._shift[1]:
                T[:3, 3] += self._shift[2]
            # ToolPose(T, rms) and TrackerFrame(...) without their per-field __init__ (a frame
            # per tracker period).
            tool = frozen_new(ToolPose, {"T_ref_tool": T, "quality": p.noise_rms_m})
        self._frame = frozen_new(
            TrackerFrame,
            {"tools": {TIP_TOOL: tool}, "frame": self._frame.frame + 1, "time_s": capture_s},
        )

    def _at(self, time_s: float) -> _Sample | None:
        for sample in reversed(self._history):
            if sample[0] <= time_s + 1e-12:
                return sample
        return None
