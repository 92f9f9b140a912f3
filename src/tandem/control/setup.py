"""The paper's fixture set (§V–VI) built from a calibrated scene, and the controller around it."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np
import numpy.typing as npt

from tandem._validate import parse_enum
from tandem.anatomy import Anatomy
from tandem.calibration.system import SystemCalibration
from tandem.calibration.uncertainty import CalibrationMargins
from tandem.control.controller import Controller, ControllerSettings
from tandem.control.objectives import CenterShaftOnRCM, ObjectiveTerm
from tandem.control.result import Status
from tandem.errors import InvalidInputError
from tandem.fixtures import (
    Fixture,
    InsertionCone,
    JointPositionLimits,
    JointVelocityLimits,
    LesionFixture,
    RemoteCenterOfMotion,
    VirtualWall,
)
from tandem.fixtures.base import MarginUnit
from tandem.fixtures.joint_limits import MAX_CABLE_SPEED_MPS
from tandem.fixtures.rcm import MAX_PLANES, MAX_RADIUS_M
from tandem.kinematics.coupled import CoupledKinematics, CoupledState


class ControllerMode(Enum):
    """Which controller runs.

    * ``PAPER``: the paper's objective (the tip) and fixtures only.
    * ``TANDEM``: the same, plus tandem's documented secondary objective
      (:class:`~tandem.control.objectives.CenterShaftOnRCM`: pivot about the hole rather than
      slide the shaft, which keeps the RCM fixture mostly inactive).
    """

    PAPER = "paper"
    TANDEM = "tandem"

    @classmethod
    def parse(cls, name: str) -> ControllerMode:
        """Member by name, listing the known ones on error."""
        return parse_enum(cls, name, "controller")


@dataclass(frozen=True)
class FixtureSettings:
    """Parameters of the paper's fixtures (defaults: §VI).

    Attributes:
        rcm_radius_m: ε, radius of the RCM cylinder.
        rcm_planes: planes approximating it.
        theta_tol_rad: axis tolerance.
        wall_depth_m: depth of the virtual wall past ``p_RCM`` along the entry axis.
        cable_range_m: cable operating range.
        cable_speed_mps: cable speed limit (assumption: not published).
        arm_speed_scale: fraction of the arm's rated joint speed allowed (assumption).
        calibration_confidence: with a calibration that carries its uncertainty, the RCM, cone
            and wall are tightened so that each holds on the true setup with this probability
            (:mod:`tandem.calibration.uncertainty`).

    """

    rcm_radius_m: float = 0.002
    rcm_planes: int = 16
    theta_tol_rad: float = float(np.deg2rad(12.0))
    wall_depth_m: float = 0.002
    cable_range_m: tuple[float, float] = (0.0, 0.005)
    cable_speed_mps: float = 0.001
    arm_speed_scale: float = 0.1
    calibration_confidence: float = 0.999

    def __post_init__(self) -> None:
        # Bounds a little wider than the run configuration's: metres, not millimetres.
        for name, most, zero in (
            ("rcm_radius_m", MAX_RADIUS_M, False),
            ("wall_depth_m", 0.1, True),  # (a wall at p_RCM itself)
            ("cable_speed_mps", MAX_CABLE_SPEED_MPS, False),
        ):
            value = getattr(self, name)
            low_ok = value >= 0.0 if zero else value > 0.0
            if not (math.isfinite(value) and low_ok and value <= most):
                raise InvalidInputError(
                    f"FixtureSettings.{name} must be {'at least 0' if zero else '> 0'} and at most "
                    f"{most:g} (SI: metres, m/s); got {value!r}: millimetres?"
                )
        n = self.rcm_planes
        if isinstance(n, bool) or not isinstance(n, int) or not 3 <= n <= MAX_PLANES:
            raise InvalidInputError(
                f"FixtureSettings.rcm_planes must be an integer in 3..{MAX_PLANES}; got {n!r}"
            )
        if not (math.isfinite(self.theta_tol_rad) and 0.0 < self.theta_tol_rad < math.pi / 2):
            raise InvalidInputError(
                f"FixtureSettings.theta_tol_rad must be in (0, pi/2) rad; got {self.theta_tol_rad!r}"
                " (degrees?)"
            )
        lo, hi = (float(v) for v in self.cable_range_m)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi and abs(hi) <= 0.1):
            raise InvalidInputError(
                f"FixtureSettings.cable_range_m must be (low, high) m with low < high <= 0.1; got "
                f"{self.cable_range_m!r}"
            )
        if not (math.isfinite(self.arm_speed_scale) and 0.0 < self.arm_speed_scale <= 1.0):
            raise InvalidInputError(
                f"FixtureSettings.arm_speed_scale must be in (0, 1] (a fraction of the rated "
                f"speed); got {self.arm_speed_scale!r}"
            )
        if not 0.5 < self.calibration_confidence < 1.0:
            raise InvalidInputError(
                "FixtureSettings.calibration_confidence must be in (0.5, 1); got "
                f"{self.calibration_confidence!r}"
            )

    def tightened(self, margins: CalibrationMargins | None) -> FixtureSettings:
        """These settings with the RCM, cone and wall tightened by calibration margins."""
        if margins is None:
            return self
        radius = self.rcm_radius_m - margins.rcm_m
        theta = self.theta_tol_rad - margins.cone_rad
        wall = self.wall_depth_m + margins.wall_m
        # The wall moved in past the CDM base's reach leaves it nowhere to be.
        reach = Anatomy().base_sphere_m
        if radius <= 0.0 or theta <= 0.0 or wall >= reach:
            raise InvalidInputError(
                "the calibration is too uncertain for the fixtures: at calibration.confidence = "
                f"{margins.confidence!r} it needs {margins.rcm_m * 1e3:.3f} mm of the {self.rcm_radius_m * 1e3:g}"
                f" mm RCM radius, {np.rad2deg(margins.cone_rad):.3f} deg of the "
                f"{np.rad2deg(self.theta_tol_rad):g} deg cone and {margins.wall_m * 1e3:.3f} mm of "
                f"the {(reach - self.wall_depth_m) * 1e3:g} mm between the wall and the CDM base's "
                f"reach ({reach * 1e3:g} mm past the hole); recalibrate with more poses or lower "
                "calibration.confidence"
            )
        return dataclasses.replace(
            self, rcm_radius_m=radius, theta_tol_rad=theta, wall_depth_m=wall
        )

    def workspace(self, anatomy: Anatomy) -> Anatomy:
        """``anatomy`` with the workspace limits these fixtures set (wall, cone, cable range)."""
        return dataclasses.replace(
            anatomy,
            wall_depth_m=self.wall_depth_m,
            theta_tol_rad=self.theta_tol_rad,
            cable_range_m=self.cable_range_m,
        )


#: The configuration keys that set each built-in fixture (for the messages that name them).
FIXTURE_KEYS = {
    "position_limits": "fixtures.cable_min_mm, fixtures.cable_max_mm and the arm's joint limits",
    "rcm": "fixtures.rcm_radius_mm",
    "axis_cone": "fixtures.axis_tolerance_deg",
    "wall": "fixtures.wall_depth_mm",
    "lesion": "teleop.lesion (or --lesion), teleop.margin_mm and teleop.cdm_error_mm",
}


def check_holdable(
    controller: Controller,
    state: CoupledState,
    rate_hz: float,
    arm_speed_scale: float,
    *,
    configured: FixtureSettings | None = None,
    held: FixtureSettings | None = None,
) -> None:
    """Refuse a start where the fixtures' second-order bounds leave no step at all.

    The bounds cover the largest step the joint speed limits allow in one period; where that step
    is too large for a fixture (a high ``fixtures.arm_speed_scale``, a low ``run.rate_hz``),
    holding still breaks its rows, and if no other step satisfies them either, every tick at the
    start is infeasible (the robot never moves). Raises :class:`InvalidInputError` naming the
    fixtures and the keys; with the fixtures as ``configured`` and as ``held`` (tightened by the
    calibration's uncertainty, :func:`held_fixtures`), also how much of them the calibration took.
    """
    dt = 1.0 / rate_hz
    broken = controller.unholdable(state, dt)
    if not broken or controller.solve(state, np.zeros(3), dt=dt).status is not Status.INFEASIBLE:
        return
    shown = ", ".join(  # rows in metres say by how much; others (a cone's cosines) do not
        f"{f.name!r} (by {h * 1e3:.3g} mm)" if f.margin_unit is MarginUnit.METRE else repr(f.name)
        for f, h in broken
    )
    raise InvalidInputError(
        f"at the start pose, holding still already breaks the hard fixture{'s' * (len(broken) > 1)} "
        f"{shown} once its second-order margin is added: that margin covers the largest step the "
        f"speed limits allow in one period (fixtures.arm_speed_scale = {arm_speed_scale:g} of the "
        f"arm's rated joint speeds, at run.rate_hz = {rate_hz:g} Hz), which is too large for it; "
        "lower fixtures.arm_speed_scale or raise run.rate_hz"
        + "".join(
            f", or widen {f.name!r} ({FIXTURE_KEYS[f.name]})"
            for f, _ in broken
            if f.name in FIXTURE_KEYS
        )
        + (
            " (a lesion's points: teleop.point_speed_factor > 0 limits their steps instead)"
            if any(isinstance(f, LesionFixture) and f.point_speed_mps is None for f, _ in broken)
            else ""
        )
        + _tightening_note(configured, held)
        + "; nothing moved"
    )


def tightening_text(configured: FixtureSettings, held: FixtureSettings) -> str:
    """The RCM, cone and wall as configured and as held (tightened by the calibration)."""
    if held == configured:
        return "as configured (the calibration carries no uncertainty, or none that tightens)"
    return (
        f"RCM radius {configured.rcm_radius_m * 1e3:g} -> {held.rcm_radius_m * 1e3:.3f} mm, "
        f"cone {np.rad2deg(configured.theta_tol_rad):g} -> {np.rad2deg(held.theta_tol_rad):.3f} "
        f"deg, wall {configured.wall_depth_m * 1e3:g} -> {held.wall_depth_m * 1e3:.3f} mm past "
        f"the hole (tightened at calibration.confidence = {configured.calibration_confidence!r})"
    )


def _tightening_note(configured: FixtureSettings | None, held: FixtureSettings | None) -> str:
    """What the calibration's margins left of the configured RCM, cone and wall ('' if nothing)."""
    if configured is None or held is None or held == configured:
        return ""
    return (
        f"; or the calibration's uncertainty took too much of the fixtures: it leaves "
        f"{held.rcm_radius_m * 1e3:.3f} mm of the {configured.rcm_radius_m * 1e3:g} mm RCM radius "
        f"and {np.rad2deg(held.theta_tol_rad):.3f} deg of the "
        f"{np.rad2deg(configured.theta_tol_rad):g} deg cone, and moves the wall from "
        f"{configured.wall_depth_m * 1e3:g} to {held.wall_depth_m * 1e3:.3f} mm past the hole "
        f"(calibration.confidence = {configured.calibration_confidence!r}): recalibrate with "
        "more poses or lower calibration.confidence"
    )


def held_fixtures(fixtures: FixtureSettings, calibration: SystemCalibration) -> FixtureSettings:
    """The fixtures as the controller holds them: tightened by the calibration's uncertainty.

    The same on real devices and in the simulator: the RCM, cone and wall are tightened at
    ``fixtures.calibration_confidence`` by the margins of ``calibration`` (unchanged where the
    calibration carries no uncertainty).
    """
    return fixtures.tightened(calibration.margins(fixtures.calibration_confidence))


def paper_fixtures(
    kin: CoupledKinematics,
    *,
    p_rcm: npt.ArrayLike,
    entry_axis: npt.ArrayLike,
    settings: FixtureSettings | None = None,
) -> list[Fixture]:
    """Velocity and position limits, RCM, axis cone and wall: 14 + 14 + 16 + 1 + 1 = 46 rows.

    Args:
        kin: kinematics.
        p_rcm: (3,) centre of the screw hole, base frame [m].
        entry_axis: (3,) desired insertion direction (into the cup), base frame.
        settings: fixture parameters.

    """
    cfg = settings or FixtureSettings()
    return [
        JointVelocityLimits.symmetric(
            kin, cable_speed_mps=cfg.cable_speed_mps, arm_scale=cfg.arm_speed_scale
        ),
        JointPositionLimits.for_kinematics(kin, cable_range_m=cfg.cable_range_m),
        RemoteCenterOfMotion(p_rcm, radius_m=cfg.rcm_radius_m, n_planes=cfg.rcm_planes),
        InsertionCone(entry_axis, theta_tol_rad=cfg.theta_tol_rad),
        VirtualWall.at_depth(p_rcm, entry_axis, cfg.wall_depth_m),
    ]


class JacobianMode(Enum):
    """How the CDM's Jacobian and the tip are estimated.

    * ``STATIC``: the fitted model, the model tip moved onto each new marker (the paper's).
    * ``ADAPTIVE``: tandem's adaptive feedback (:mod:`tandem.control.estimation`): a tip Kalman
      filter with the tracker's latency compensated, the cable's play identified and crossed,
      and the CDM column corrected online.
    """

    STATIC = "static"
    ADAPTIVE = "adaptive"

    @classmethod
    def parse(cls, name: str) -> JacobianMode:
        """Member by name, listing the known ones on error."""
        return parse_enum(cls, name, "Jacobian mode")


class TrackingMode(Enum):
    """How a path is followed.

    * ``WAYPOINT``: head for the current waypoint, pass it within the tolerance (the paper's).
    * ``PATH``: back to the path's closest point, then along its tangent
      (:class:`~tandem.control.goals.PathTracker`); the adaptive feedback's default, whose
      filtered tip estimate is precise enough to track the path itself.
    """

    WAYPOINT = "waypoint"
    PATH = "path"

    @classmethod
    def parse(cls, name: str) -> TrackingMode:
        """Member by name, listing the known ones on error."""
        return parse_enum(cls, name, "tracking mode")


#: Weight of tandem's secondary objective (``ControllerMode.TANDEM``) [per m² of residual].
CENTER_SHAFT_WEIGHT = 0.01


def build_controller(
    kin: CoupledKinematics,
    *,
    p_rcm: npt.ArrayLike,
    entry_axis: npt.ArrayLike,
    mode: ControllerMode = ControllerMode.TANDEM,
    fixtures: FixtureSettings | None = None,
    settings: ControllerSettings | None = None,
    extra_fixtures: Sequence[Fixture] = (),
) -> Controller:
    """The paper's fixtures (and ``extra_fixtures``) and, for ``TANDEM``, the secondary objective."""
    objectives: list[ObjectiveTerm] = []
    if mode is ControllerMode.TANDEM:
        objectives.append(CenterShaftOnRCM(p_rcm, weight=CENTER_SHAFT_WEIGHT))
    return Controller(
        kin,
        [
            *paper_fixtures(kin, p_rcm=p_rcm, entry_axis=entry_axis, settings=fixtures),
            *extra_fixtures,
        ],
        settings,
        objectives=objectives,
    )
