"""Dense QP back-ends behind one call: ``min ½xᵀHx + fᵀx  s.t.  A[:n_eq] x = b[:n_eq], A[n_eq:] x ≥ b[n_eq:]``.

DAQP (dual active-set) is the default: on this problem (7 unknowns, 46 rows) it measured
≈ 8.5 µs against quadprog's ≈ 12 µs per solve on the 2-core development machine, and both give
the same optimum; ``tandem bench`` re-measures both. Only well-kept libraries are used.
"""

from __future__ import annotations

from enum import Enum
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from tandem._validate import parse_enum

FloatArray = NDArray[np.float64]

_INF = 1e30
#: Feasibility tolerance asked of the solvers; steps are micrometres, so it must be tiny.
PRIMAL_TOLERANCE = 1e-12


class SolverName(Enum):
    """Selectable QP back-ends."""

    DAQP = "daqp"
    QUADPROG = "quadprog"

    @classmethod
    def parse(cls, name: str) -> SolverName:
        """Member by name, listing the known ones on error."""
        return parse_enum(cls, name, "QP solver")


class QPOutcome(NamedTuple):
    """What a back-end returns: the solution (NaN when none), and why."""

    x: FloatArray
    ok: bool
    infeasible: bool
    iterations: int
    message: str
    regularised: bool = False  # solved on the regularised Hessian of the infeasible retry


@lru_cache(maxsize=16)
def _daqp_bounds(m: int, n_eq: int) -> tuple[FloatArray, NDArray[np.int32]]:
    """Upper bounds (+∞) and constraint senses for ``m`` rows, the first ``n_eq`` equalities.

    Cached across calls: DAQP reads these without changing them (its buffers must be writable).
    """
    upper = np.full(m, _INF)
    sense = np.zeros(m, dtype=np.int32)
    sense[:n_eq] = 5
    return upper, sense


#: On a "primal infeasible" answer, DAQP is asked again with ``ρ`` added to the joints' diagonal
#: (the first :data:`N_JOINT_VARIABLES` entries), ``ρ`` this fraction of the largest of them:
#: with a nearly singular H (an adaptive Jacobian's smallest singular values near 1e-5) its dual
#: active set declared feasible rows infeasible and the robot held. Slack columns (soft fixtures,
#: weights of 1e6) are left alone: sized by them, ``ρ`` would damp the step to a fraction.
INFEASIBLE_RETRY_REGULARISATION = 1e-6
#: The joint step's variables (6 arm joints and the cable) lead every QP's unknowns.
N_JOINT_VARIABLES = 7


def daqp_once(
    H: FloatArray, f: FloatArray, A: FloatArray, b: FloatArray, n_eq: int
) -> tuple[FloatArray, int, int]:
    """One ``daqp.solve`` call: (x, DAQP's exit flag, iterations)."""
    import daqp

    upper, sense = _daqp_bounds(b.shape[0], n_eq)
    if n_eq:
        upper = upper.copy()
        upper[:n_eq] = b[:n_eq]
    # DAQP's default primal tolerance (1e-6) is larger than a whole tick's step here.
    x, _, flag, info = daqp.solve(H, f, A, upper, b, sense, primal_tol=PRIMAL_TOLERANCE)
    iterations = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
    return np.asarray(x, dtype=np.float64), int(flag), iterations


def solve_daqp(H: FloatArray, f: FloatArray, A: FloatArray, b: FloatArray, n_eq: int) -> QPOutcome:
    """Solve with DAQP; an infeasible answer is rechecked on a regularised Hessian.

    The retry changes nothing where DAQP solves at once; where it succeeds the step is the
    optimum of the slightly damped objective, and it satisfies every row like any other.
    """
    x, flag, iterations = daqp_once(H, f, A, b, n_eq)
    message = "optimal"
    regularised = flag == -1
    if regularised:
        n = min(N_JOINT_VARIABLES, H.shape[0])
        diag = np.diag(H)[:n]
        rho = INFEASIBLE_RETRY_REGULARISATION * max(float(np.max(diag)), 1e-12)
        H_reg = H.copy()
        H_reg[np.arange(n), np.arange(n)] += rho
        x, flag, more = daqp_once(H_reg, f, A, b, n_eq)
        iterations += more
        message = f"optimal (regularised by {rho:.2g}: H nearly singular)"
    if flag in (1, 2):
        x = np.asarray(x, dtype=np.float64)
        return QPOutcome(x, True, False, iterations, message, regularised)
    x_nan = np.full(H.shape[0], np.nan)
    if flag == -1:
        return QPOutcome(x_nan, False, True, iterations, "daqp: primal infeasible")
    return QPOutcome(x_nan, False, False, iterations, f"daqp: exit flag {flag}")


def solve_quadprog(
    H: FloatArray, f: FloatArray, A: FloatArray, b: FloatArray, n_eq: int
) -> QPOutcome:
    """Solve with quadprog (Goldfarb–Idnani)."""
    import quadprog

    try:
        x, _, _, iters, _, _ = quadprog.solve_qp(H, -f, np.ascontiguousarray(A.T), b, n_eq)
    except ValueError as exc:
        x_nan = np.full(H.shape[0], np.nan)
        infeasible = "inconsistent" in str(exc)
        return QPOutcome(x_nan, False, infeasible, 0, f"quadprog: {exc}")
    return QPOutcome(np.asarray(x, dtype=np.float64), True, False, int(iters[0]), "optimal")


BACKENDS = {SolverName.DAQP: solve_daqp, SolverName.QUADPROG: solve_quadprog}
