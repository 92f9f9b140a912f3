"""The constrained-optimisation controller: fixtures stacked into one QP per tick."""

from tandem.control.controller import Controller, ControllerSettings
from tandem.control.objectives import CenterShaftOnRCM, ObjectiveTerm, Terms
from tandem.control.result import Status, TickResult
from tandem.control.setup import FixtureSettings, paper_fixtures
from tandem.control.solvers import SolverName
from tandem.control.step import (
    Measurement,
    PathState,
    StepOutput,
    StepSettings,
    TrackerLossPolicy,
    control_step,
)

__all__ = [
    "CenterShaftOnRCM",
    "Controller",
    "ControllerSettings",
    "FixtureSettings",
    "Measurement",
    "ObjectiveTerm",
    "PathState",
    "SolverName",
    "Status",
    "StepOutput",
    "StepSettings",
    "Terms",
    "TickResult",
    "TrackerLossPolicy",
    "control_step",
    "paper_fixtures",
]
