"""The constrained-optimisation controller: fixtures stacked into one QP per tick."""

from tandem.control.controller import Controller, ControllerSettings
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
    "Controller",
    "ControllerSettings",
    "FixtureSettings",
    "Measurement",
    "PathState",
    "SolverName",
    "Status",
    "StepOutput",
    "StepSettings",
    "TickResult",
    "TrackerLossPolicy",
    "control_step",
    "paper_fixtures",
]
