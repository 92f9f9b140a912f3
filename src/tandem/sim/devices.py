"""Simulated UR5, cable actuator and optical tracker, behind the :mod:`tandem.hardware` interfaces.

Each device owns its own random generator (seeded by the experiment) and advances by
:meth:`step` once per robot period. Parameters are assumptions (docs/simulator.md).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem.hardware.interfaces import TrackerFrame

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ArmSimParameters:
    """UR5 velocity servo (``speedJ``): the joint velocity follows the command with a lag.

    ``encoder_resolution_rad`` quantises the reported angles only; the servo integrates the
    commanded velocity at full resolution, as the robot controller does.
    """

    rate_hz: float = 125.0
    velocity_time_constant_s: float = 0.002
    encoder_resolution_rad: float = 2.0 * np.pi / 2**20
    speed_limit_rad_s: float = np.pi


class SimulatedArm:
    """Joints follow commanded velocities (``speedJ`` semantics), re-sent every period."""

    def __init__(self, q0: FloatArray, params: ArmSimParameters | None = None) -> None:
        self.params = params or ArmSimParameters()
        self.q = np.array(q0, dtype=np.float64)
        self.qd = np.zeros_like(self.q)
        self._qd_cmd = np.zeros_like(self.q)
        self._dt = 1.0 / self.params.rate_hz
        self._alpha = 1.0 - np.exp(-self._dt / self.params.velocity_time_constant_s)

    def read_q(self) -> FloatArray:
        """Encoder reading [rad]."""
        res = self.params.encoder_resolution_rad
        return np.asarray(np.round(self.q / res) * res, dtype=np.float64)

    def speed(self, qd: FloatArray) -> None:
        """Joint velocity command [rad/s] for the next period."""
        lim = self.params.speed_limit_rad_s
        self._qd_cmd = np.minimum(np.maximum(np.asarray(qd, dtype=np.float64), -lim), lim)

    def step(self) -> None:
        """Advance one robot period (the velocity settles within the period, then integrates)."""
        qd0 = self.qd
        qd1 = qd0 + self._alpha * (self._qd_cmd - qd0)
        self.q = self.q + 0.5 * (qd0 + qd1) * self._dt
        self.qd = qd1


@dataclass(frozen=True)
class CableSimParameters:
    """Cable motor: profile position with a speed limit and a lag; encoder in 49,152 counts/mm."""

    time_constant_s: float = 0.002
    speed_limit_mps: float = 0.002
    counts_per_m: float = 49_152_000.0


class SimulatedCable:
    """Motor position follows the target; :attr:`position` drives the true CDM."""

    def __init__(
        self, length0_m: float, rate_hz: float, params: CableSimParameters | None = None
    ) -> None:
        self.params = params or CableSimParameters()
        self.position = float(length0_m)
        self._target = self.position
        dt = 1.0 / rate_hz
        self._alpha = 1.0 - np.exp(-dt / self.params.time_constant_s)
        self._max_step = self.params.speed_limit_mps * dt

    def read_length(self) -> float:
        """Encoder reading [m]."""
        c = self.params.counts_per_m
        return float(np.round(self.position * c) / c)

    def move_to(self, length_m: float) -> None:
        """New target [m]."""
        self._target = float(length_m)

    def step(self) -> None:
        """Advance one robot period."""
        move = self._alpha * (self._target - self.position)
        self.position += max(-self._max_step, min(self._max_step, move))


@dataclass(frozen=True)
class TrackerSimParameters:
    """Optical tracker: rate, latency, noise and line-of-sight loss.

    ``noise_rms_m`` is the 3-D RMS (paper: Polaris 0.35 mm); each axis gets ``rms / √3``.
    A dropout starts with probability ``dropout_rate_hz · frame period`` per frame and lasts a
    uniform time in ``dropout_duration_s``.
    """

    rate_hz: float = 60.0
    latency_s: float = 0.015
    noise_rms_m: float = 0.00035
    dropout_rate_hz: float = 0.02
    dropout_duration_s: tuple[float, float] = (0.1, 0.6)


class SimulatedTracker:
    """Reports the marker position in the reference frame; NaN while the line of sight is lost."""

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
        self._history: deque[tuple[float, FloatArray]] = deque(maxlen=256)
        self._frame = TrackerFrame(np.full(3, np.nan), 0, 0.0)
        self._next_time = 0.0
        self._lost_until = -1.0

    def observe(self, time_s: float, marker_base: FloatArray) -> None:
        """Record the true marker position at ``time_s`` and publish frames that are due."""
        self._history.append((time_s, np.array(marker_base)))
        p = self.params
        while self._next_time + p.latency_s <= time_s:
            capture = self._next_time
            self._publish(capture)
            self._next_time += 1.0 / p.rate_hz

    def _publish(self, capture_s: float) -> None:
        p = self.params
        if capture_s >= self._lost_until and self._rng.random() < p.dropout_rate_hz / p.rate_hz:
            lo, hi = p.dropout_duration_s
            self._lost_until = capture_s + self._rng.uniform(lo, hi)
        true = self._at(capture_s)
        if capture_s < self._lost_until or true is None:
            pos = np.full(3, np.nan)
        else:
            noise = self._rng.normal(scale=p.noise_rms_m / np.sqrt(3.0), size=3)
            pos = self._R @ true + self._t + noise
        self._frame = TrackerFrame(pos, self._frame.frame + 1, capture_s)

    def _at(self, time_s: float) -> FloatArray | None:
        best = None
        for t, pos in reversed(self._history):
            if t <= time_s + 1e-12:
                best = pos
                break
        return best

    def latest(self) -> TrackerFrame:
        """The newest published frame."""
        return self._frame
