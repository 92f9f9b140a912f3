"""A mainstream differential-IK peer for ``tandem bench``: one mink tick on a UR5.

mink (kevinzakka/mink, on MuJoCo) solves a *simpler* problem than tandem's tick: the UR5 alone
(6 unknowns), one position task on the tool point, and configuration and velocity limits
(24 inequality rows), with the same QP solver (DAQP, through qpsolvers). It is written the way a
mink user writes a control loop (mink's own ``benchmarks/bench_ik.py``), so the figures say what
the mainstream tool pays for less work. tandem's tick solves 7 unknowns under 46 rows.

The robot is an MJCF model built here from tandem's own UR5 (CB3) DH table, so both tools move
the same arm, and the tool site sits where tandem's CDM base sits. mink and MuJoCo are optional
(``pip install "mink>=1.3,<2"``): without them :func:`run_peer` reports the peer as unavailable
and why; nothing else in tandem needs them.
"""

from __future__ import annotations

import math
import time
from importlib.metadata import version
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem.errors import InvalidInputError
from tandem.kinematics.arm import UR5, ArmModel
from tandem.sim.scene import default_scene

if TYPE_CHECKING:
    import mink

FloatArray = NDArray[np.float64]

#: Joint names of the MJCF model, base to wrist.
JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
#: The tool site (tandem's CDM base) of the MJCF model.
SITE_NAME = "cdm_base"
#: Control period [s], as in tandem's benchmark.
DT_S = 0.008
#: Speed limit of every joint in the peer's velocity limit [rad/s].
SPEED_LIMIT_RAD_S = 3.14 * 0.1
#: Tool-point speed of the commanded step [m/s] (the paper's limit, as in tandem's benchmark).
TOOL_SPEED_M_S = 0.0005
#: Standard deviation of the random joint states around the home pose [rad].
STATE_SPREAD_RAD = 2e-4
#: Ticks solved, untimed, before the timed ones.
WARMUP_TICKS = 200

# Per link, base to wrist: (mass [kg], capsule radius [m]); masses of Universal Robots' UR5 URDF.
_LINKS = ((3.7, 0.06), (8.393, 0.054), (2.275, 0.04), (1.219, 0.04), (1.219, 0.04), (0.1879, 0.04))


def _num(x: float) -> str:
    return repr(float(x))  # the shortest exact round trip: the XML loses no precision


def ur5_mjcf(arm: ArmModel | None = None, *, p_flange_site_m: npt.ArrayLike | None = None) -> str:
    """MJCF of a 6-hinge arm built from its standard DH table, with a site at the tool point.

    Standard DH, ``T_{i-1,i} = Rz(q_i) Tz(d_i) Tx(a_i) Rx(α_i)``, becomes a chain of bodies:
    body ``link<i>`` sits at frame ``i-1`` and turns by ``q_i`` about its own z axis (the
    hinge); its child sits at ``(a_i, 0, d_i)`` in it, turned by ``Rx(α_i)``. The last child is
    the flange (frame 6), which holds the site.

    Args:
        arm: The arm; tandem's UR5 (CB3) when omitted.
        p_flange_site_m: (3,) site position in the flange frame [m]; when omitted, tandem's CDM
            base (0.15 m along the flange z axis, from :func:`tandem.sim.scene.default_scene`).

    Returns:
        The MJCF document: hinge ranges ±2π rad, one capsule per link with the UR5's masses.

    """
    arm = arm or UR5()
    if p_flange_site_m is None:
        p_site = default_scene().T_flange_cdmbase[:3, 3]
    else:
        p_site = np.asarray(p_flange_site_m, dtype=np.float64).reshape(3)
    # Placement of body i in its parent: the origin for link1, then link i-1's DH offset.
    places = [("0 0 0", "1 0 0 0")] + [
        (f"{_num(a)} 0 {_num(d)}", f"{_num(math.cos(al / 2))} {_num(math.sin(al / 2))} 0 0")
        for a, d, al in zip(arm.dh.a, arm.dh.d, arm.dh.alpha, strict=True)
    ]
    lim = _num(2.0 * math.pi)
    lines = [
        '<mujoco model="ur5_dh">',
        '  <compiler angle="radian" autolimits="true"/>',
        '  <default><geom contype="0" conaffinity="0"/></default>',
        "  <worldbody>",
        '    <geom name="base" type="cylinder" size="0.075 0.04" pos="0 0 0.04" mass="4.0"/>',
    ]
    pad = "    "
    links = zip(JOINT_NAMES, arm.dh.a, arm.dh.d, _LINKS, places, strict=False)
    for i, (joint, a, d, (mass, radius), (pos, quat)) in enumerate(links, start=1):
        lines += [
            f'{pad}<body name="link{i}" pos="{pos}" quat="{quat}">',
            f'{pad}  <joint name="{joint}" type="hinge" axis="0 0 1" range="-{lim} {lim}"/>',
            f'{pad}  <geom type="capsule" size="{radius}" fromto="0 0 0 {_num(a)} 0 {_num(d)}" '
            f'mass="{mass}"/>',
        ]
        pad += "  "
    pos, quat = places[-1]
    lines += [
        f'{pad}<body name="flange" pos="{pos}" quat="{quat}">',
        f'{pad}  <geom type="cylinder" size="0.03 0.075" pos="0 0 0.075" mass="0.5"/>',
        f'{pad}  <site name="{SITE_NAME}" pos="{" ".join(_num(x) for x in p_site)}"/>',
        f"{pad}</body>",
    ]
    while len(pad) > 4:
        pad = pad[:-2]
        lines.append(f"{pad}</body>")
    return "\n".join([*lines, "  </worldbody>", "</mujoco>"])


class MinkPeer:
    """mink's problem on the MJCF UR5, built once; :meth:`tick` is one control period.

    One ``mink.FrameTask`` on the tool site (position cost 1, orientation cost 0), a
    ``mink.ConfigurationLimit`` and a ``mink.VelocityLimit`` of :data:`SPEED_LIMIT_RAD_S` on
    every joint, solved by ``mink.solve_ik`` with DAQP and mink's default damping (1e-12).

    Raises:
        ImportError: mink, MuJoCo or DAQP is not installed.

    """

    def __init__(self) -> None:
        import daqp  # noqa: F401  # solve_ik reaches it through qpsolvers
        import mink
        import mujoco

        self.model: Any = mujoco.MjModel.from_xml_string(ur5_mjcf())
        self.configuration = mink.Configuration(self.model)
        self.task = mink.FrameTask(
            frame_name=SITE_NAME, frame_type="site", position_cost=1.0, orientation_cost=0.0
        )
        self.limits: list[mink.Limit] = [
            mink.ConfigurationLimit(self.model),
            mink.VelocityLimit(self.model, dict.fromkeys(JOINT_NAMES, SPEED_LIMIT_RAD_S)),
        ]
        self._solve_ik = mink.solve_ik
        self._SE3 = mink.SE3

    def tick(self, q: FloatArray, step_m: FloatArray) -> FloatArray:
        """Move to a measured state, aim the task ``step_m`` away and solve.

        Args:
            q: (6,) measured joint angles [rad].
            step_m: (3,) wanted tool-point displacement this period, world frame [m].

        Returns:
            (6,) joint velocities [rad/s]; ``velocity · dt`` is the step.

        """
        configuration = self.configuration
        configuration.update(q)
        T_world_site = configuration.get_transform_frame_to_world(SITE_NAME, "site")
        self.task.set_target(
            self._SE3.from_rotation_and_translation(
                T_world_site.rotation(), T_world_site.translation() + step_m
            )
        )
        return self._solve_ik(configuration, [self.task], DT_S, "daqp", limits=self.limits)

    def site_position(self) -> FloatArray:
        """(3,) tool site at the current configuration, world frame [m]."""
        T = self.configuration.get_transform_frame_to_world(SITE_NAME, "site")
        return np.array(T.translation(), dtype=np.float64)


def home_q() -> FloatArray:
    """(6,) the arm's home pose [rad], tandem's simulated scene's."""
    return np.array(default_scene().q_home[:6], dtype=np.float64)


def _states(n: int, seed: int) -> tuple[list[FloatArray], list[FloatArray]]:
    rng = np.random.default_rng(seed)
    q0 = home_q()
    qs, steps = [], []
    for _ in range(n):
        qs.append(q0 + rng.normal(scale=STATE_SPREAD_RAD, size=6))
        d = rng.normal(size=3)
        steps.append(d / np.linalg.norm(d) * TOOL_SPEED_M_S * DT_S)
    return qs, steps


def run_peer(ticks: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Time ``ticks`` mink ticks at random states near the home pose.

    A tick, timed like tandem's (kinematics, rows, solve): ``configuration.update`` at the new
    state, the target set from the site pose, ``mink.solve_ik`` up to the velocity. Then
    ``configuration.integrate_inplace``, as a mink loop does, outside the clock.

    Args:
        ticks: Number of timed ticks, after :data:`WARMUP_TICKS` untimed ones.
        seed: Seed of the random states and step directions.

    Returns:
        ``name``, ``available`` (True), ``ticks``, ``tick_median_us``, ``tick_p99_us`` and
        ``solve_note`` (what was solved and timed); or ``available`` (False) and ``reason``
        when mink, MuJoCo or DAQP is not installed.

    Raises:
        InvalidInputError: ``ticks`` is below 1.

    """
    if ticks < 1:
        raise InvalidInputError(f"the peer needs ticks >= 1; got {ticks}")
    try:
        peer = MinkPeer()
    except ImportError as exc:
        return {
            "available": False,
            "reason": f"mink peer unavailable ({exc}); install it with pip install 'mink>=1.3,<2'",
        }
    qs, steps = _states(WARMUP_TICKS + ticks, seed)
    configuration = peer.configuration
    for q, step in zip(qs[:WARMUP_TICKS], steps[:WARMUP_TICKS], strict=True):
        configuration.integrate_inplace(peer.tick(q, step), DT_S)
    tick_us = np.empty(ticks)
    clock = time.perf_counter
    for i, (q, step) in enumerate(zip(qs[WARMUP_TICKS:], steps[WARMUP_TICKS:], strict=True)):
        t0 = clock()
        v = peer.tick(q, step)
        tick_us[i] = (clock() - t0) * 1e6
        configuration.integrate_inplace(v, DT_S)
    return {
        "name": f"mink {version('mink')} (UR5 position task, configuration + velocity limits, daqp)",
        "available": True,
        "ticks": ticks,
        "tick_median_us": float(np.median(tick_us)),
        "tick_p99_us": float(np.percentile(tick_us, 99)),
        "solve_note": (
            f"6 unknowns, 24 inequality rows (12 configuration + 12 velocity limits), one "
            f"position task, damping 1e-12 (mink's default); mink.solve_ik -> qpsolvers "
            f"{version('qpsolvers')} -> daqp {version('daqp')}, MuJoCo {version('mujoco')}. "
            "Timed: configuration.update, target from the site pose, solve_ik to the velocity; "
            "integrate_inplace runs after the clock. tandem's tick: 7 unknowns, 46 rows."
        ),
    }
