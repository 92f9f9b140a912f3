"""The roll a path needs about the entry axis, against wrist 3's range: checked before anything moves.

The CDM bends in one plane, so a tip that goes round the entry axis turns the shaft with it: a
path that circles the axis ``n`` times needs ``n`` turns of the roll, which wrist 3 (±360° on a
UR5) gives. A path that needs more roll than wrist 3 has left from its start would run into the
joint limit and grind there until the time limit; it is refused instead, before anything moves,
saying how far it turns and how far the wrist can. The simulator starts wrist 3 on the branch
(``q6`` or ``q6 ± 2π``, the same flange pose) that leaves the path its roll; on hardware the
current pose is the start, and the message says to unwind wrist 3.

The roll is measured, not assumed: wrist 3's effect on the tip's azimuth is taken from the
kinematics at the start (about ±1 where the shaft runs along the axis). A path that keeps near
the axis (within :data:`AXIS_RADIUS_M`) needs no roll there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem.errors import InvalidInputError
from tandem.fixtures import Fixture, JointPositionLimits
from tandem.kinematics.coupled import CoupledKinematics

FloatArray = NDArray[np.float64]

#: Waypoints this close to the entry axis [m] have no azimuth to keep (any roll reaches them).
AXIS_RADIUS_M = 0.5e-3
#: Wrist 3 rolls the tip's azimuth by at least this much per radian for the check to judge [-]
#: (about 1 where the shaft runs along the axis; a pose where it does not is not judged).
MIN_ROLL_RATE = 0.5
#: What the other joints and the waypoint tolerance give besides wrist 3 [rad].
ROLL_SLACK_RAD = math.radians(5.0)
_WRIST = 5  # wrist 3: the roll about the flange's (and the shaft's) axis
_STEP_RAD = 1e-4


def _azimuth_cup(p_base: FloatArray, T_base_cup: FloatArray) -> tuple[float, float]:
    """``(azimuth [rad], distance from the axis [m])`` of a base-frame point about the cup's z."""
    p = T_base_cup[:3, :3].T @ (p_base - T_base_cup[:3, 3])
    return math.atan2(p[1], p[0]), math.hypot(p[0], p[1])


def path_roll(points_cup: FloatArray, start_azimuth_rad: float | None) -> FloatArray:
    """(k,) the roll the path needs at each waypoint off the axis, from the start [rad].

    The azimuths of the waypoints farther than :data:`AXIS_RADIUS_M` from the axis, unwrapped
    (each step the short way round, as the controller turns), relative to ``start_azimuth_rad``
    (the tip's at the start; None: the first such waypoint's).
    """
    P = np.asarray(points_cup, dtype=np.float64).reshape(-1, 3)
    off = np.hypot(P[:, 0], P[:, 1]) > AXIS_RADIUS_M
    phi = np.arctan2(P[off, 1], P[off, 0])
    if phi.size == 0:
        return np.zeros(0)
    seq = np.concatenate([[start_azimuth_rad if start_azimuth_rad is not None else phi[0]], phi])
    unwrapped = np.unwrap(seq)
    return np.asarray(unwrapped[1:] - unwrapped[0], dtype=np.float64)


@dataclass(frozen=True)
class WristRoll:
    """Wrist 3 against a path's roll, for one controller model and cup frame.

    Attributes:
        kinematics: the model the start is judged on.
        T_base_cup: (4, 4) the cup frame (its z the entry axis) [m].
        lower, upper: wrist 3's limits [rad].

    """

    kinematics: CoupledKinematics
    T_base_cup: FloatArray
    lower: float
    upper: float

    @classmethod
    def of(
        cls, kinematics: CoupledKinematics, T_base_cup: FloatArray, fixtures: Sequence[Fixture] = ()
    ) -> WristRoll:
        """Wrist 3's limits from the enabled joint position limits, else from the arm model."""
        limits = kinematics.arm.limits
        lower, upper = float(limits.lower[_WRIST]), float(limits.upper[_WRIST])
        for f in fixtures:
            if f.enabled and isinstance(f, JointPositionLimits):
                lower, upper = float(f.lower[_WRIST]), float(f.upper[_WRIST])
                break
        return cls(kinematics, np.asarray(T_base_cup, dtype=np.float64), lower, upper)

    def needed(self, q: FloatArray, points_cup: FloatArray) -> tuple[float, float] | None:
        """``(lowest, highest)`` wrist 3 angle [rad] the path needs from the start ``q`` (7,).

        None where the check cannot judge: no waypoint off the axis, or wrist 3 barely turns the
        tip's azimuth at ``q``.
        """
        q = np.asarray(q, dtype=np.float64)
        kin, T = self.kinematics, self.T_base_cup
        phi0, r0 = _azimuth_cup(kin.state(q).p_tip, T)
        dq = np.zeros(7)
        dq[_WRIST] = _STEP_RAD
        up, _ = _azimuth_cup(kin.state(q + dq).p_tip, T)
        down, _ = _azimuth_cup(kin.state(q - dq).p_tip, T)
        rate = math.remainder(up - down, 2.0 * math.pi) / (2.0 * _STEP_RAD)
        roll = path_roll(points_cup, phi0 if r0 > AXIS_RADIUS_M else None)
        if roll.size == 0 or not abs(rate) >= MIN_ROLL_RATE:
            return None
        needed = q[_WRIST] + roll / rate
        return float(needed.min()), float(needed.max())

    def unwound(self, q: FloatArray, points_cup: FloatArray) -> FloatArray:
        """``q`` (7,) with wrist 3 on the branch (``q6``, ``q6 ± 2π``) that best leaves the roll.

        The same flange pose either way. ``q`` itself where it leaves the roll already (or where
        the roll cannot be judged), so that a path that fits starts as before.
        """
        needed = self.needed(q, points_cup)
        lower, upper = self.lower, self.upper
        if needed is None or (needed[0] >= lower and needed[1] <= upper):
            return q
        lo, hi = needed

        def room(shift: float) -> float:
            return min(lo + shift - lower, upper - (hi + shift))

        shifts = [s for s in (-2.0 * math.pi, 2.0 * math.pi) if lower <= q[_WRIST] + s <= upper]
        best = max(shifts, key=room, default=None)
        if best is None or room(best) <= room(0.0):
            return q
        out = np.array(q, dtype=np.float64)
        out[_WRIST] += best
        return out

    def check(
        self, q: FloatArray, points_cup: FloatArray, *, path: str, hardware: bool = False
    ) -> None:
        """Refuse a path whose roll about the entry axis wrist 3 cannot give from ``q`` (7,).

        ``hardware``: the start is the arm's current pose (the message says to unwind the
        wrist); otherwise the simulator chose it.
        """
        needed = self.needed(q, points_cup)
        if needed is None:
            return
        lo, hi = needed
        lower, upper = self.lower, self.upper
        if lo >= lower - ROLL_SLACK_RAD and hi <= upper + ROLL_SLACK_RAD:
            return
        turns = (hi - lo) / (2.0 * math.pi)
        deg = math.degrees
        q6 = float(q[_WRIST])
        if hi - lo > upper - lower + ROLL_SLACK_RAD:
            fix = f"split the path into parts of less than {deg(upper - lower):.0f}° of roll"
        elif hardware:
            fix = "unwind wrist 3 by a turn before the run (the same pose, 360° the other way)"
        else:  # the start is fixed up to whole turns of wrist 3: say how far each way it goes
            branches = [q6 + k * 2.0 * math.pi for k in (-1, 0, 1)]
            branches = [b for b in branches if lower <= b <= upper]
            fix = (
                f"from the first waypoint the path may turn at most "
                f"{deg(upper - min(branches)):.0f}° one way and {deg(max(branches) - lower):.0f}° "
                "the other; reverse the loop, or split the path"
            )
        raise InvalidInputError(
            f"path {path} turns the tip {deg(hi - lo):.0f}° about the entry axis ({turns:.2f} "
            f"turns), and the CDM's bending plane turns with it: wrist 3 would have to go from "
            f"{deg(lo):.0f}° to {deg(hi):.0f}°, starting at {deg(q6):.0f}°, beyond its limits "
            f"[{deg(lower):.0f}°, {deg(upper):.0f}°]; {fix}; nothing moved"
        )
