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
    STOPPED = "stopped"  # a run's closing row: it stopped before this tick's step (none solved)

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
        conflicting: names of the fixtures that together make the problem infeasible.
        fixture_names: the enabled fixtures, in row order.
        fixture_worst: per enabled fixture, ``min(G dq - h)`` (≥ 0 satisfied, slack included
            for soft fixtures) in the fixture's row units; None when nothing was solved.
        slacks: per soft fixture, the slack used.
        active_tolerance: a fixture whose worst row is below this counts as active.
        objective_residual_m: ``‖J_p m - dx_obj‖`` [m], ``m`` the motion the step makes (the
            command ``dq``; with a servo lag, what the lagging arm realises of it this period).
        achieved_m: (3,) ``J_p m``, the tip's motion under the step this period, base frame [m]
            (None: nothing was solved).
        build_time_s, solve_time_s: time to assemble and to solve (all iterations).
        iterations: re-linearisation iterations used; ``solver_iterations``: the solver's count.
        regularised: the step was solved on a regularised Hessian, after the solver declared
            the QP infeasible (:data:`~tandem.control.solvers.INFEASIBLE_RETRY_REGULARISATION`).

    """

    dq: FloatArray
    status: Status
    message: str = ""
    conflicting: tuple[str, ...] = ()
    fixture_names: tuple[str, ...] = ()
    fixture_worst: FloatArray | None = None
    slacks: dict[str, float] = field(default_factory=dict)
    active_tolerance: float = 1e-10
    objective_residual_m: float = float("nan")
    build_time_s: float = 0.0
    solve_time_s: float = 0.0
    iterations: int = 0
    solver_iterations: int = 0
    regularised: bool = False
    achieved_m: FloatArray | None = None

    @property
    def residuals(self) -> dict[str, float]:
        """Per fixture, ``min(G dq - h)`` (≥ 0: satisfied)."""
        if self.fixture_worst is None:
            return {}
        return dict(zip(self.fixture_names, self.fixture_worst.tolist(), strict=True))

    @property
    def active(self) -> tuple[str, ...]:
        """Names of the fixtures with at least one active row."""
        if self.fixture_worst is None:
            return ()
        tol = self.active_tolerance
        return tuple(
            n
            for n, w in zip(self.fixture_names, self.fixture_worst.tolist(), strict=True)
            if w < tol
        )

    @classmethod
    def hold(cls, status: Status, message: str, **kwargs: object) -> TickResult:
        """A zero step with a reason."""
        return cls(dq=np.zeros(7), status=status, message=message, **kwargs)  # type: ignore[arg-type]
