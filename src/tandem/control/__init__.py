"""The constrained-optimisation controller: fixtures stacked into one QP per tick."""

from tandem.control.controller import Controller, ControllerSettings
from tandem.control.objectives import CenterShaftOnRCM, ObjectiveTerm, Terms
from tandem.control.result import Status, TickResult
from tandem.control.setup import (
    CENTER_SHAFT_WEIGHT,
    ControllerMode,
    FixtureSettings,
    JacobianMode,
    TrackingMode,
    build_controller,
    check_holdable,
    held_fixtures,
    paper_fixtures,
)
from tandem.control.solvers import SolverName
from tandem.control.step import (
    Goal,
    Measurement,
    PathState,
    StepOutput,
    StepSettings,
    TipTracking,
    TrackerLossPolicy,
    control_step,
    track_tip,
)

__all__ = [
    "CENTER_SHAFT_WEIGHT",
    "CenterShaftOnRCM",
    "Controller",
    "ControllerMode",
    "ControllerSettings",
    "FixtureSettings",
    "Goal",
    "JacobianMode",
    "Measurement",
    "ObjectiveTerm",
    "PathState",
    "SolverName",
    "Status",
    "StepOutput",
    "StepSettings",
    "Terms",
    "TickResult",
    "TipTracking",
    "TrackerLossPolicy",
    "TrackingMode",
    "build_controller",
    "check_holdable",
    "control_step",
    "held_fixtures",
    "paper_fixtures",
    "track_tip",
]
