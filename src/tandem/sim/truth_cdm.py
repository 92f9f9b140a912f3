"""The simulator's "true" CDM: deliberately not the controller's fitted model.

Assumptions (docs/simulator.md lists them with their values):

* **Notch-joint chain.** ``n_joints`` equally spaced notch joints along ``length_m``; the total bend
  ``Θ`` is shared unequally: cable friction lowers the tension towards the tip, so joint j gets a
  share ∝ ``exp(-friction · j / n)``. The shape is therefore not a circular arc.
* **Bend law.** ``Θ(l) = π (1 - exp(-l/τ)) / (1 - exp(-l_max/τ))`` as for the stand-in model, but
  this CDM was made slightly differently from the one that was calibrated: ``τ`` is scaled by
  ``(1 + manufacturing)``.
* **Cable hysteresis.** The cable acts through a play (backlash) of width ``backlash_m``: the
  effective length follows the motor only after the play is taken up.
* **Plastic deformation.** Repeated bending stretches the cable: the effective length loses
  ``plastic_per_rad2 · Θ²``, an error that grows with the bend.
* **Out-of-plane twist.** The bending plane is turned by ``twist_rad`` about the CDM axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import accumulate

import numpy as np
from numpy.typing import NDArray

from tandem.kinematics.jit import NUMBA_AVAILABLE

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TruthCDMParameters:
    """Parameters of the true CDM (SI)."""

    length_m: float = 0.035
    n_joints: int = 14
    cable_max_m: float = 0.018
    tau_m: float = 0.008713  # the stand-in model's law (scripts/make_standin_cdm.py)
    manufacturing: float = 0.06
    friction: float = 0.5
    backlash_m: float = 0.0004
    plastic_per_rad2: float = 0.00012
    twist_rad: float = float(np.deg2rad(1.5))


#: The longest chain whose tip the compiled kernel computes (its sums are numpy's up to 128).
_KERNEL_MAX_JOINTS = 127


class TruthCDM:
    """Stateful true CDM: call :meth:`actuate` with each new motor length, then read the tip.

    Where numba is installed, :meth:`tip`'s arithmetic runs compiled
    (:func:`tandem.sim.kernels.truth_tip`: the same operations in the same order, the same bits).
    """

    def __init__(
        self, params: TruthCDMParameters | None = None, *, compiled: bool = NUMBA_AVAILABLE
    ) -> None:
        self.params = params or TruthCDMParameters()
        p = self.params
        share = np.exp(-p.friction * np.arange(p.n_joints) / p.n_joints)
        self._share = share / share.sum()
        self._share_list: list[float] = self._share.tolist()
        self._tau = p.tau_m * (1.0 + p.manufacturing)
        self._scale = float(1.0 - np.exp(-p.cable_max_m / self._tau))
        self._half_segment = 0.5 * p.length_m / p.n_joints
        self._effective = 0.0  # cable length after the play [m]
        self._cos_twist, self._sin_twist = np.cos(p.twist_rad), np.sin(p.twist_rad)
        self._twist = (float(self._cos_twist), float(self._sin_twist))  # the kernel's arguments
        self._tip_for = float("nan")
        self._tip = np.zeros(3)
        self._line_for = float("nan")
        self._line = np.zeros((2 * self.params.n_joints + 1, 3))
        self._tip_rotation = np.eye(3)
        self._kernel = None
        if compiled and p.n_joints <= _KERNEL_MAX_JOINTS:
            from tandem.sim.kernels import truth_tip

            self._kernel = truth_tip

    def reset(self, motor_length_m: float) -> None:
        """Start with the play centred at ``motor_length_m`` minus half the backlash."""
        self._effective = max(0.0, motor_length_m - 0.5 * self.params.backlash_m)

    def actuate(self, motor_length_m: float) -> None:
        """Advance the play model to a new motor position."""
        half = 0.5 * self.params.backlash_m
        if motor_length_m - self._effective > half:
            self._effective = motor_length_m - half
        elif self._effective - motor_length_m > half:
            self._effective = motor_length_m + half
        self._effective = max(self._effective, 0.0)

    def bend(self) -> float:
        """Total bend Θ [rad] at the current effective cable length."""
        tau, scale = self._tau, self._scale

        def law(l: float) -> float:  # math.exp: libm's (np.exp's too, but with AVX-512)
            return float(math.pi * (1.0 - math.exp(-max(l, 0.0) / tau)) / scale)

        th = law(self._effective)
        return law(self._effective - self.params.plastic_per_rad2 * th * th)

    def centre_line(self) -> FloatArray:
        """(2 n_joints + 1, 3) the chain's corners base → tip, CDM base frame [m].

        Each segment is half straight, the notch joint, half straight: the corners alternate
        between segment ends (even rows, the base first and the tip last) and notches (odd rows),
        ``length_m / (2 n_joints)`` apart along the CDM; the chain is straight between them.
        Computed once per effective cable length, as :meth:`tip` (read-only).
        """
        if self._line_for == self._effective:
            return self._line
        p = self.params
        seg = p.length_m / p.n_joints
        angles = np.cumsum(self._share * self.bend())
        heading = np.concatenate([[0.0], angles])
        d_before = 0.5 * seg * np.column_stack([np.sin(heading[:-1]), np.cos(heading[:-1])])
        d_after = 0.5 * seg * np.column_stack([np.sin(heading[1:]), np.cos(heading[1:])])
        steps = np.empty((2 * p.n_joints, 2))
        steps[0::2] = d_before
        steps[1::2] = d_after
        pts2 = np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)])
        c, s = np.cos(p.twist_rad), np.sin(p.twist_rad)
        x, z = pts2[:, 0], pts2[:, 1]
        line = np.column_stack([c * x, s * x, z])
        line.flags.writeable = False
        self._line, self._line_for = line, self._effective
        return line

    def shape(self) -> FloatArray:
        """(n_joints + 1, 3) points base → tip (segment ends) in the CDM base frame [m]."""
        return self.centre_line()[0::2]

    def points_at(self, fractions: FloatArray) -> FloatArray:
        """(k, 3) the points at ``fractions`` (in [0, 1]) of the CDM's length from its base [m].

        Exact: the chain is straight between the corners of :meth:`centre_line`.
        """
        line = self.centre_line()
        u = np.clip(np.asarray(fractions, dtype=np.float64), 0.0, 1.0) * (len(line) - 1)
        i = np.minimum(np.floor(u).astype(np.intp), len(line) - 2)
        w = (u - i)[:, None]
        return np.asarray((1.0 - w) * line[i] + w * line[i + 1], dtype=np.float64)

    def tip(self) -> FloatArray:
        """(3,) tip position in the CDM base frame [m] (cached while the play is not taken up)."""
        if self._tip_for != self._effective:
            bend = self.bend()
            if self._kernel is not None:
                # The arithmetic below, compiled; new arrays each time (the tracker keeps them).
                tip, rotation = np.empty(3), np.empty((3, 3))
                self._kernel(
                    self._share,
                    bend,
                    self._half_segment,
                    *self._twist,
                    tip,
                    rotation,
                )
                self._tip, self._tip_rotation = tip, rotation
                self._tip_for = self._effective
                return tip
            # The heading of each segment: 0, then the joints' cumulative angles (np.cumsum's
            # running sum of share · Θ), and Θ itself for the tip's rotation: one np.sin and one
            # np.cos for all. The sums are numpy's, in its order (_numpy_sum).
            angles = accumulate(share * bend for share in self._share_list)
            h = np.array([0.0, *angles, bend])
            sin_h, cos_h = np.sin(h).tolist(), np.cos(h).tolist()
            s, c = sin_h.pop(), cos_h.pop()
            half = self._half_segment
            x = half * (_numpy_sum(sin_h[:-1]) + _numpy_sum(sin_h[1:]))
            z = half * (_numpy_sum(cos_h[:-1]) + _numpy_sum(cos_h[1:]))
            self._tip = np.array([self._cos_twist * x, self._sin_twist * x, z])
            ct, st = self._cos_twist, self._sin_twist
            # Rz(twist) · Ry(bend): the tip tangent turned by the bend in the twisted plane.
            self._tip_rotation = np.array(
                [[ct * c, -st, ct * s], [st * c, ct, st * s], [-s, 0.0, c]]
            )
            self._tip_for = self._effective
        return self._tip

    def tip_rotation(self) -> FloatArray:
        """(3, 3) ``R_cdmbase_tip``: z along the true tip tangent, y normal to the bending plane."""
        self.tip()
        return self._tip_rotation


def _numpy_sum(values: list[float]) -> float:
    """``float(np.sum(values))`` in numpy's own order, without an array (plain floats are cheaper).

    numpy adds a float64 array pairwise: below 8 elements one after the other, up to 128 in
    eight running sums combined as a tree and the rest one by one, onto the identity 0.0.
    ``tests/test_sim.py`` checks this against ``np.sum``. Longer lists are left to numpy.
    """
    n = len(values)
    if n > 128:
        return float(np.sum(np.array(values)))
    if n < 8:
        res = 0.0
        for v in values:
            res += v
        return 0.0 + res
    r0, r1, r2, r3, r4, r5, r6, r7 = values[:8]
    i = 8
    while i < n - n % 8:
        b0, b1, b2, b3, b4, b5, b6, b7 = values[i : i + 8]
        r0, r1, r2, r3 = r0 + b0, r1 + b1, r2 + b2, r3 + b3
        r4, r5, r6, r7 = r4 + b4, r5 + b5, r6 + b6, r7 + b7
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    for v in values[i:]:
        res += v
    return 0.0 + res
