"""The fixtures hold on true (nonlinear) geometry after a full-speed step along their boundary.

Each case puts the robot at (or just inside) a fixture's boundary and asks for a motion far beyond
what one tick allows, straight into the boundary, so the velocity limits saturate and the fixture
cuts the step. The check is the fixture's *true* margin at ``q + dq`` on the kinematic model — not
its linear rows. ``hypothesis.assume`` keeps only the examples in which the fixture was active
(touched the boundary); hypothesis fails its health check if too few do.

The same cases with the second-order margins switched off break the true constraints: the
margins are what makes the property hold (``test_first_order_rows_alone_overshoot``). To see the
property test itself fail without them, run it with ``TANDEM_TEST_FIRST_ORDER_ONLY=1``.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from tandem.control import Controller, ControllerSettings
from tandem.fixtures import (
    HalfSpace,
    InsertionCone,
    JointPositionLimits,
    JointVelocityLimits,
    RemoteCenterOfMotion,
    TrackedPoint,
    VirtualWall,
)

#: Numerical tolerance on the true margin after the step [m or rad].
TOL = 1e-12
#: Set to remove the second-order margins from the property test (it must then fail).
FIRST_ORDER_ONLY = os.environ.get("TANDEM_TEST_FIRST_ORDER_ONLY") == "1"
#: A request far beyond one tick's reach (the paper's arm speeds move the tip ~2 mm per tick).
FAR = 0.02


def _perpendicular(axis: np.ndarray, angle: float) -> np.ndarray:
    x = np.cross(axis, [1.0, 0.0, 0.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(axis, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(axis, x)
    return np.cos(angle) * x + np.sin(angle) * y


def _case(kin, scene, kind, noise, cable, inset, angle, *, second_order=True):
    """Build a boundary case; returns (fixture, step result, true margin after the step)."""
    q = np.array(scene.q_home, dtype=float)
    q[:6] += np.asarray(noise) * 0.03
    q[6] = cable
    state = kin.state(q)
    s = state.axis
    vel = JointVelocityLimits.symmetric(kin, cable_speed_mps=0.001, arm_scale=0.1)
    pos = JointPositionLimits.for_kinematics(kin, cable_range_m=(0.0, 0.005))
    extra = []
    if kind == "rcm":
        u = _perpendicular(s, angle)
        radius = 0.002
        p_c, _ = state.closest_axis_point(state.p_base - 0.006 * s)
        fixture = RemoteCenterOfMotion(p_c + (radius - inset) * u, radius_m=radius)
        # Away from p_RCM (out of the cylinder) and around it (along the boundary).
        request = FAR * (-u + np.cross(s, u))
    elif kind == "cone":
        tol = np.deg2rad(12.0)
        k = _perpendicular(s, angle)
        tilt = tol - inset
        desired = s * np.cos(tilt) + np.cross(k, s) * np.sin(tilt)
        fixture = InsertionCone(desired, theta_tol_rad=tol)
        # The shaft pivots about a hole 6 mm behind the base, so moving the tip sideways tilts it.
        extra = [RemoteCenterOfMotion(state.p_base - 0.006 * s, radius_m=0.002)]
        away = (s - desired) / np.linalg.norm(s - desired)
        request = FAR * (away + np.cross(s, away))  # tilt further out and around the cone
    elif kind == "wall":
        fixture = VirtualWall(state.p_base - inset * s, s)
        # Pull the CDM base back through the wall and sideways along it.
        request = FAR * (-s + _perpendicular(s, angle))
    else:  # the tip half-space
        n = _perpendicular(s, angle)
        fixture = HalfSpace(state.p_tip + inset * n, -n, tracked=TrackedPoint.TIP, name="plane")
        request = FAR * (n + np.cross(s, n) + 0.5 * s)  # into the plane and along it
    ctrl = Controller(
        kin,
        [vel, pos, fixture, *extra],
        ControllerSettings(second_order_margins=second_order),
    )
    result = ctrl.solve(state, request, dt=0.008)
    after = kin.state(q + result.dq)
    return fixture, result, fixture.margin(after), [f.margin(after) for f in extra]


CASES = ("rcm", "cone", "wall", "tip_plane")
INSET = {"rcm": 1e-4, "cone": 3e-4, "wall": 1e-4, "tip_plane": 1e-4}
joint_noise = st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=6, max_size=6)


@pytest.mark.parametrize("kind", CASES)
@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    noise=joint_noise,
    cable=st.floats(0.0, 0.005),
    inset_fraction=st.floats(0.0, 1.0),
    angle=st.floats(0.0, 2 * np.pi),
)
def test_true_fixture_holds_after_a_full_speed_step(
    kin, scene, kind, noise, cable, inset_fraction, angle
):
    """A step cut by a fixture at full speed keeps the fixture's true margin ≥ 0 (not just its rows)."""
    fixture, r, margin, extra = _case(
        kin,
        scene,
        kind,
        noise,
        cable,
        inset_fraction * INSET[kind],
        angle,
        second_order=not FIRST_ORDER_ONLY,
    )
    assert r.status.moves, r.message
    assume(fixture.name in r.active)  # only examples that really touch the boundary count
    assert margin >= -TOL, f"{fixture.name} violated by {-margin:.3g} on true geometry"
    assert all(m >= -TOL for m in extra)


@pytest.mark.parametrize("kind", CASES)
def test_first_order_rows_alone_overshoot(kin, scene, kind):
    """Without the second-order margins the same cases break the true constraint.

    This is what the property above guards against: were the margins not needed, the property
    test could not fail.
    """
    rng = np.random.default_rng(7)
    worst = 0.0
    touched = 0
    for _ in range(40):
        noise = rng.uniform(-1, 1, 6)
        cable = rng.uniform(0.0, 0.005)
        angle = rng.uniform(0, 2 * np.pi)
        fixture, r, margin, _ = _case(
            kin, scene, kind, noise, cable, 0.0, angle, second_order=False
        )
        if r.status.moves and fixture.name in r.active:
            touched += 1
            worst = min(worst, margin)
    assert touched >= 20
    assert worst < -1e-9, f"first-order {kind} rows did not overshoot (worst {worst:.3g})"
