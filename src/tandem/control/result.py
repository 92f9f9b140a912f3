"""Statuses and the per-tick result object."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class Status(Enum):
    """Outcome of a tick. Only SOLVED, SOFTENED and STUCK carry a step that may be commanded."""

    SOLVED = "solved"
    SOFTENED = "softened"  # a soft fixture's slack was used
    STUCK = "stuck"  # solved, but the fixtures leave (almost) no motion towards the goal
    INFEASIBLE = "infeasible"
    INVALID_INPUT = "invalid_input"
    SOLVER_FAILURE = "solver_failure"
    UNSAFE_STEP = "unsafe_step"  # the solver's step broke a hard row beyond tolerance
    TRACKER_LOST = "tracker_lost"  # holding still until the tip marker is seen again
    PATH_COMPLETE = "path_complete"

    @property
    def moves(self) -> bool:
        """Whether the tick's step may be commanded."""
        return self in (Status.SOLVED, Status.SOFTENED, Status.STUCK)


@dataclass(frozen=True)
class TickResult:
    """Everything one tick decided.

    Attributes:
        dq: (7,) step to command (zeros unless ``status.moves``): six [rad], then cable [m].
        status: outcome.
        message: why, in words (names fixtures and values on failure).
        active: names of fixtures with at least one active row.
        conflicting: names of the fixtures that together make the problem infeasible.
        residuals: per fixture, ``min(G dq - h)`` (≥ 0 satisfied) in the fixture's row units.
        slacks: per soft fixture, the slack used.
        objective_residual_m: ``‖J_p dq - dx_obj‖`` [m].
        build_time_s, solve_time_s: time to assemble and to solve (all iterations).
        iterations: re-linearisation iterations used; ``solver_iterations``: the solver's count.

    """

    dq: FloatArray
    status: Status
    message: str = ""
    active: tuple[str, ...] = ()
    conflicting: tuple[str, ...] = ()
    residuals: dict[str, float] = field(default_factory=dict)
    slacks: dict[str, float] = field(default_factory=dict)
    objective_residual_m: float = float("nan")
    build_time_s: float = 0.0
    solve_time_s: float = 0.0
    iterations: int = 0
    solver_iterations: int = 0

    @classmethod
    def hold(cls, status: Status, message: str, **kwargs: object) -> TickResult:
        """A zero step with a reason."""
        return cls(dq=np.zeros(7), status=status, message=message, **kwargs)  # type: ignore[arg-type]
