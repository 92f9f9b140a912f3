"""The paper's fixture margins over many true states at once (the scorer judges ticks in batches).

:class:`~tandem.sim.scoring.TrialScorer` judges every scored tick by each fixture's true
margin. Evaluating ``Fixture.margin`` tick by tick costs a :class:`CoupledState` and a handful
of small numpy calls per fixture; here the same formulas run once over a batch of ticks, as
arrays. Only fixtures whose ``margin`` (and ``named_margins``) is the known implementation get a
batched form; any other (a lesion, a subclass that redefines its margin) is judged tick by tick
on the true state, as before.

The joint limits' batched margins are the same arithmetic as their own, element by element, so
they are exact. The RCM, cone and wall margins use dot products, which numpy sums in another
order than one tick's ``a @ b``: they agree to about 1e-15 (1e-12 for the cone's arc cosine),
and the scorer judges again with the fixture's own ``margin`` every tick that could decide a
count or a minimum (:data:`RECHECK_BAND`), so its results are exactly the per-tick ones.
``tests/test_sim.py`` checks each batched form against the fixture's own methods.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem.fixtures.base import Fixture
from tandem.fixtures.cone import InsertionCone
from tandem.fixtures.halfspace import HalfSpace, TrackedPoint
from tandem.fixtures.joint_limits import JointPositionLimits, JointVelocityLimits
from tandem.fixtures.rcm import RemoteCenterOfMotion

FloatArray = NDArray[np.float64]

__all__ = ["RECHECK_BAND", "BatchMargin", "TrueStates", "batch_margin", "speed_judge"]

#: Ticks whose batched margin lies within this of a decision (the violation threshold, or the
#: batch's smallest margin) are judged again by the fixture itself [the fixture's unit: m, rad].
#: Far wider than the batched forms' disagreement with ``Fixture.margin``.
RECHECK_BAND = 1e-9


@dataclass(frozen=True)
class TrueStates:
    """The true quantities a batch of ticks is judged on (one row per tick).

    Attributes:
        q: (n, 7) true joints [rad] and motor cable length [m].
        p_base: (n, 3) the true CDM base, base frame [m].
        axis: (n, 3) the true shaft axis (unit), base frame.

    """

    q: FloatArray
    p_base: FloatArray
    axis: FloatArray


@dataclass(frozen=True)
class BatchMargin:
    """A fixture's margin over a batch of true states.

    Attributes:
        margins: every tick's margin (n,), in the fixture's unit.
        named: the batch's smallest ``named_margins``, exactly; None when ``margins`` only
            agrees with ``Fixture.margin`` to rounding (the scorer then judges the deciding
            ticks again with the fixture).

    """

    margins: Callable[[TrueStates], FloatArray]
    named: Callable[[TrueStates], dict[str, float]] | None = None


def _own(fixture: Fixture, cls: type[Fixture]) -> bool:
    """Whether ``fixture`` measures its margin exactly as ``cls`` does."""
    return isinstance(fixture, cls) and type(fixture).margin is cls.margin


def _rcm(f: RemoteCenterOfMotion) -> BatchMargin:
    p_rcm, radius = np.asarray(f.p_rcm), f.radius_m

    def margins(s: TrueStates) -> FloatArray:
        # CoupledState.closest_axis_point, then ε - |p_c - p_RCM|.
        t = np.einsum("ij,ij->i", p_rcm - s.p_base, s.axis)
        d = s.p_base + t[:, None] * s.axis - p_rcm
        return np.asarray(radius - np.sqrt(np.einsum("ij,ij->i", d, d)), dtype=np.float64)

    return BatchMargin(margins)


def _cone(f: InsertionCone) -> BatchMargin:
    axis, tol = np.asarray(f.axis), f.theta_tol_rad

    def margins(s: TrueStates) -> FloatArray:
        return np.asarray(tol - np.arccos(np.clip(s.axis @ axis, -1.0, 1.0)), dtype=np.float64)

    return BatchMargin(margins)


def _halfspace(f: HalfSpace) -> BatchMargin:
    normal, point = np.asarray(f.normal), np.asarray(f.point)

    def margins(s: TrueStates) -> FloatArray:
        return np.asarray((s.p_base - point) @ normal, dtype=np.float64)

    return BatchMargin(margins)


def _position_limits(f: JointPositionLimits) -> BatchMargin:
    lower, upper = np.asarray(f.lower), np.asarray(f.upper)

    def spare(s: TrueStates) -> FloatArray:
        return np.asarray(np.minimum(s.q - lower, upper - s.q), dtype=np.float64)

    def margins(s: TrueStates) -> FloatArray:
        # min(min(q - lower), min(upper - q)) is the smallest of the elementwise minima.
        return np.asarray(spare(s).min(axis=1), dtype=np.float64)

    def named(s: TrueStates) -> dict[str, float]:
        # JointPositionLimits.named_margins: the joints' smallest spare in degrees, the cable's
        # in millimetres (both monotone in the spare: the batch's minimum of each, converted).
        m = spare(s)
        return {
            f"{f.name}_deg": float(np.rad2deg(m[:, :6].min())),
            f"{f.name}_cable_mm": float(m[:, 6].min() * 1e3),
        }

    return BatchMargin(margins, named)


def batch_margin(fixture: Fixture) -> BatchMargin | None:
    """The batched margin of ``fixture``, or None when it must be judged tick by tick."""
    base_names = type(fixture).named_margins is Fixture.named_margins
    if _own(fixture, RemoteCenterOfMotion) and base_names:
        return _rcm(fixture)  # type: ignore[arg-type]
    if _own(fixture, InsertionCone) and base_names:
        return _cone(fixture)  # type: ignore[arg-type]
    if (
        _own(fixture, HalfSpace)
        and base_names
        and getattr(fixture, "tracked", None) is TrackedPoint.CDM_BASE
    ):
        return _halfspace(fixture)  # type: ignore[arg-type]
    if (
        _own(fixture, JointPositionLimits)
        and type(fixture).named_margins is JointPositionLimits.named_margins
    ):
        return _position_limits(fixture)  # type: ignore[arg-type]
    return None


def speed_judge(
    limits: JointVelocityLimits, speed: FloatArray, tolerance: float
) -> tuple[int, dict[str, float]]:
    """Ticks over the velocity limits by more than ``tolerance``, and the smallest spare speeds.

    The same elementwise arithmetic as judging one tick at a time, so the result is exact.

    Args:
        limits: the velocity limits.
        speed: (n, 7) true joint [rad/s] and cable [m/s] speeds, one row per tick.
        tolerance: how far over a limit counts (as the scorer's violation tolerance).

    Returns:
        ``(violating ticks, {NAME_deg_s: smallest joint spare [°/s], NAME_cable_mm_s: ...})``.

    """
    up, lo = np.asarray(limits.upper_speed), np.asarray(limits.lower_speed)
    over = np.any(speed > up + tolerance, axis=1) | np.any(speed < lo - tolerance, axis=1)
    spare = np.minimum(up - speed, speed - lo)
    named = {
        f"{limits.name}_deg_s": float(np.rad2deg(spare[:, :6].min())),
        f"{limits.name}_cable_mm_s": float(spare[:, 6].min() * 1e3),
    }
    return int(np.count_nonzero(over)), named
