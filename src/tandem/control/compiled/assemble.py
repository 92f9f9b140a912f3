"""Compiled kernels of the controller around the fixtures: the objective and the step's check.

:func:`objective` writes the QP's ``H`` and ``f`` as :meth:`Controller.solve` does (the tip's
least squares, the Tikhonov term and tandem's secondary objective
:class:`~tandem.control.objectives.CenterShaftOnRCM`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tandem.control.compiled.rows import axis_point, linear_row
from tandem.kinematics.compiled import COLUMN, P_TIP
from tandem.kinematics.jit import njit

FloatArray = NDArray[np.float64]

#: How the objective's residual ``r`` is formed (see :func:`objective`).
FIRST, AFTER_PRIOR, RELINEARISED = 0, 1, 2
#: Words per secondary objective term: weight, gain, ``p_rcm`` (3).
TERM_WORDS = 5


@njit
def tip_jacobian(
    st: FloatArray, column: FloatArray, use_column: bool, J: FloatArray
) -> None:  # pragma: no cover
    """The objective's (3, 7) tip Jacobian into ``J``, the cable column replaced by ``column``."""
    row = np.empty(6)
    px, py, pz = st[P_TIP], st[P_TIP + 1], st[P_TIP + 2]
    for k in range(3):
        linear_row(st, k, px, py, pz, row)
        for j in range(6):
            J[k, j] = row[j]
        J[k, 6] = column[k] if use_column else st[COLUMN + k]


@njit
def objective(
    st0: FloatArray,
    st: FloatArray,
    mode: int,
    target: FloatArray,
    dq: FloatArray,
    column: FloatArray,
    use_column: bool,
    D: FloatArray,
    terms: FloatArray,
    H: FloatArray,
    f: FloatArray,
) -> None:  # pragma: no cover
    """``H[:7, :7]`` and ``f[:7]`` of one iteration.

    Args:
        st0: packed state at the measured configuration.
        st: packed state at the linearisation point.
        mode: ``FIRST`` (``r = target``), ``AFTER_PRIOR`` (``r = target - J(st0) dq``) or
            ``RELINEARISED`` (``r = target - (p_tip(st) - p_tip(st0))``).
        target: (3,) requested tip displacement [m].
        dq: (7,) step so far this tick.
        column: (3,) the objective's cable column, used when ``use_column``.
        use_column: whether ``column`` replaces the model's.
        D: (7, 7) the Tikhonov term ``μ diag(w)``.
        terms: (k, 5) secondary terms ``weight, gain, p_rcm``.
        H: the QP's Hessian (its slack part is left alone).
        f: the QP's linear term (likewise).

    """
    J = np.empty((3, 7))
    tip_jacobian(st, column, use_column, J)
    r = np.empty(3)
    if mode == FIRST:
        for k in range(3):
            r[k] = target[k]
    elif mode == AFTER_PRIOR:
        J0 = np.empty((3, 7))
        tip_jacobian(st0, column, use_column, J0)
        for k in range(3):
            acc = 0.0
            for j in range(7):
                acc += J0[k, j] * dq[j]
            r[k] = target[k] - acc
    else:
        for k in range(3):
            r[k] = target[k] - (st[P_TIP + k] - st0[P_TIP + k])
    for i in range(7):
        for j in range(7):
            H[i, j] = (J[0, i] * J[0, j] + J[1, i] * J[1, j] + J[2, i] * J[2, j]) + D[i, j]
        f[i] = -(r[0] * J[0, i] + r[1] * J[1, i] + r[2] * J[2, i])
    for t in range(terms.shape[0]):
        _center_shaft(st, terms[t], H, f)


@njit
def _center_shaft(
    st: FloatArray, term: FloatArray, H: FloatArray, f: FloatArray
) -> None:  # pragma: no cover
    """Add ``CenterShaftOnRCM.terms``: ``w MᵀM`` to ``H`` and ``-w Mᵀv`` to ``f``."""
    weight, gain = term[0], term[1]
    s, pc, LJ = axis_point(st, term[2], term[3], term[4])
    P = np.empty((3, 3))
    for a in range(3):
        for c in range(3):
            P[a, c] = (1.0 if a == c else 0.0) - s[a] * s[c]
    M = np.zeros((3, 7))
    v = np.empty(3)
    for a in range(3):
        for j in range(6):
            M[a, j] = P[a, 0] * LJ[0, j] + P[a, 1] * LJ[1, j] + P[a, 2] * LJ[2, j]
        e = 0.0
        for c in range(3):
            e += P[a, c] * (pc[c] - term[2 + c])
        v[a] = -gain * e
    for i in range(7):
        for j in range(7):
            H[i, j] += weight * (M[0, i] * M[0, j] + M[1, i] * M[1, j] + M[2, i] * M[2, j])
        f[i] -= weight * (M[0, i] * v[0] + M[1, i] * v[1] + M[2, i] * v[2])
