"""The supervisor's check of a step, compiled: limits, the next state and every margin in one call.

:class:`StepCheck` answers the common case, a step that breaks nothing, with one kernel call
(:func:`supervise`); whenever it finds something wrong, :class:`~tandem.runtime.supervisor.
Supervisor` runs its reference check, which decides and writes the message. Fixtures without a
kernel (the lesion, user fixtures) have their Python ``margin`` evaluated on both states.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from tandem.control.compiled.rows import COUNT, KIND, OFFSET, RAW_ROWS, margins, step_limits
from tandem.fixtures.base import Fixture, Hardness
from tandem.fixtures.halfspace import RawRows
from tandem.fixtures.joint_limits import JointPositionLimits, JointVelocityLimits
from tandem.kinematics.compiled import (
    P_TIP,
    SIZE,
    T_CDMBASE,
    T_FLANGE,
    PackedState,
    pack,
    state_into,
)
from tandem.kinematics.coupled import CoupledKinematics, CoupledState
from tandem.kinematics.jit import njit
from tandem.runtime.limits import MAX_SUBSTEPS

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

OK, LIMIT, OUTSIDE_MODEL, MARGIN = 0, 1, 2, 3


@njit
def supervise(
    st0: FloatArray,
    st1: FloatArray,
    q: FloatArray,
    dq: FloatArray,
    move: FloatArray,
    lagged: bool,
    kin_params: FloatArray,
    limits: IntArray,
    fixtures: IntArray,
    params: FloatArray,
    period: float,
    tol: float,
    resolution: float,
    parts: IntArray,
) -> int:  # pragma: no cover
    """``OK`` or the first kind of failure: ``LIMIT``, ``OUTSIDE_MODEL`` or ``MARGIN``.

    A step whose tip, CDM base or flange moves farther than ``resolution`` is also checked at the
    points between its ends (as ``Supervisor._check_on_the_way``); ``parts[0]`` receives the
    number of parts (``MARGIN`` beyond ``MAX_SUBSTEPS``).

    ``limits`` and ``fixtures`` are kernel tables (:mod:`rows`) of the enabled limit fixtures and
    of the enabled hard geometric ones; ``st1`` receives the packed state at ``q + move``
    (``move`` the motion the command ``dq`` makes; ``dq`` itself without a servo lag). The
    limits pass for both the command and the motion (stricter than the reference, which judges
    the speeds on the command and the positions after the motion, and decides when they differ).
    """
    bad = np.empty(limits.shape[0], dtype=np.int64)
    step_limits(limits, params, q, dq, period, tol, bad)
    for i in range(bad.shape[0]):
        if bad[i] >= 0:
            return LIMIT
    if lagged:
        step_limits(limits, params, q, move, period, tol, bad)
        for i in range(bad.shape[0]):
            if bad[i] >= 0:
                return LIMIT
    nxt = np.empty(7)
    for i in range(7):
        nxt[i] = q[i] + move[i]
    if not state_into(nxt, kin_params, st1):
        return OUTSIDE_MODEL
    k = fixtures.shape[0]
    before = np.empty(k)
    after = np.empty(k)
    margins(st0, fixtures, params, before)
    margins(st1, fixtures, params, after)
    for i in range(k):
        if not after[i] >= min(before[i], 0.0) - tol:  # NaN refuses too
            return MARGIN
        if fixtures[i, KIND] == RAW_ROWS and not _rows_hold(fixtures[i], params, move, tol):
            return MARGIN
    n = _parts(st0, st1, resolution)
    parts[0] = n
    if n > MAX_SUBSTEPS:
        return MARGIN
    if n > 1:
        st = np.empty(st1.shape[0])
        between = np.empty(k)
        for j in range(1, n):
            f = j / n
            for i in range(7):
                nxt[i] = q[i] + f * move[i]
            if not state_into(nxt, kin_params, st):
                return OUTSIDE_MODEL
            margins(st, fixtures, params, between)
            for i in range(k):
                if not between[i] >= min(before[i], 0.0) - tol:
                    return MARGIN
    return OK


@njit
def _parts(st0: FloatArray, st1: FloatArray, resolution: float) -> int:  # pragma: no cover
    """``substeps`` of the largest motion of the tip, the CDM base and the flange between two states."""
    tip = 0.0
    base = 0.0
    flange = 0.0
    for k in range(3):
        d = st1[P_TIP + k] - st0[P_TIP + k]
        tip += d * d
        e = st1[T_CDMBASE + 4 * k + 3] - st0[T_CDMBASE + 4 * k + 3]
        base += e * e
        f = st1[T_FLANGE + 4 * k + 3] - st0[T_FLANGE + 4 * k + 3]
        flange += f * f
    return max(1, math.ceil(math.sqrt(max(tip, base, flange)) / resolution))  # limits.substeps


@njit
def _rows_hold(
    entry: IntArray, params: FloatArray, move: FloatArray, tol: float
) -> bool:  # pragma: no cover
    """Raw rows ``G @ move >= h - tol`` (their constraint is on the step, not on a state)."""
    nr, o = entry[COUNT], entry[OFFSET]
    for i in range(nr):
        g = 0.0
        for j in range(7):
            g += params[o + 7 * i + j] * move[j]
        if not g - params[o + 7 * nr + i] >= -tol:  # NaN refuses too
            return False
    return True


class StepCheck:
    """The compiled check for one supervisor and the current state of its fixtures.

    Rebuilt by the supervisor when a fixture's ``revision`` changes (switched on or off, hardness,
    geometry).
    """

    def __init__(
        self, kinematics: CoupledKinematics, fixtures: Sequence[Fixture], resolution: float
    ) -> None:
        states = kinematics._states
        if states is None:  # pragma: no cover - the supervisor holds a compiled kinematics
            raise ValueError("the compiled step check needs a compiled kinematics")
        self.kin_params = states.params
        self.cdm_bounds = kinematics.cdm.derivative_bounds
        on = [f for f in fixtures if f.enabled]
        limit_types = JointVelocityLimits | JointPositionLimits
        lims = [f for f in on if isinstance(f, limit_types)]
        geo = [f for f in on if f.hardness is Hardness.HARD and not isinstance(f, limit_types)]
        #: A limit fixture without a kernel (a user subclass): every step goes to the reference.
        # So does a raw-rows fixture without one: the reference judges its rows on the step.
        self.reference_only = any(
            f.kernel() is None for f in [*lims, *(f for f in geo if isinstance(f, RawRows))]
        )
        self.python = [f for f in geo if f.kernel() is None]
        rows: list[list[list[int]]] = [[], []]
        chunks: list[FloatArray] = []
        offset = 0
        for which, group in ((0, lims), (1, [f for f in geo if f not in self.python])):
            for f in group:
                kernel = f.kernel()
                if kernel is None:
                    continue
                p = np.ascontiguousarray(kernel.params, dtype=np.float64).reshape(-1)
                rows[which].append([int(kernel.kind), 0, f.n_rows, offset])
                chunks.append(p)
                offset += p.size
        self.limits = np.array(rows[0], dtype=np.int64).reshape(-1, 4)
        self.fixtures = np.array(rows[1], dtype=np.int64).reshape(-1, 4)
        self.params = np.concatenate(chunks) if chunks else np.zeros(0)
        self.packed0 = np.empty(SIZE)
        self.resolution = resolution
        self.parts = np.zeros(1, dtype=np.int64)

    def run(
        self,
        state: CoupledState,
        q: FloatArray,
        dq: FloatArray,
        period: float,
        tol: float,
        move: FloatArray | None = None,
    ) -> bool:
        """Whether the step certainly passes (False: let the reference check decide).

        ``move``: the motion the command ``dq`` makes (a servo lag; default ``dq``).
        """
        if self.reference_only:
            return False
        q = np.ascontiguousarray(q, dtype=np.float64)
        st1 = np.empty(SIZE)
        code = supervise(
            pack(state, self.packed0), st1, q, dq, dq if move is None else move, move is not None,
            self.kin_params, self.limits, self.fixtures, self.params, period, tol,
            self.resolution, self.parts,
        )  # fmt: skip
        if code != OK:
            return False
        if self.python:
            if self.parts[0] > 1:  # their margins along the step: the reference's
                return False
            nxt = PackedState.of(st1, self.cdm_bounds)
            for f in self.python:
                before, after = f.margin(state), f.margin(nxt)
                if not after >= min(before, 0.0) - tol:  # NaN refuses too
                    return False
        return True
