"""A fixture whose rows or margin come out undefined (NaN) never lets a step through.

DAQP ignores a NaN constraint and still reports success, and every ``x < limit`` comparison is
False for NaN: the controller (compiled and reference) and the supervisor must treat an undefined
row or margin as a violation, not as a pass.
"""

from __future__ import annotations

import numpy as np
import pytest

from tandem.control import Controller, ControllerSettings, paper_fixtures
from tandem.control.result import Status
from tandem.fixtures.base import ALL_COLUMNS, Fixture, FixtureContext, Rows
from tandem.kinematics.coupled import N_Q, CoupledState
from tandem.kinematics.jit import NUMBA_AVAILABLE
from tandem.runtime.events import Supervision
from tandem.runtime.supervisor import Supervisor, SupervisorSettings

COMPILED = [False, *([True] if NUMBA_AVAILABLE else [])]


class _Undefined(Fixture):
    """One row whose bound (or the margin) is NaN, as a degenerate geometry could give."""

    n_rows = 1
    columns = ALL_COLUMNS

    def __init__(self, *, nan_rows: bool, nan_margin: bool) -> None:
        super().__init__("undefined")
        self.nan_rows, self.nan_margin = nan_rows, nan_margin

    def rows(self, ctx: FixtureContext) -> Rows:
        G = np.zeros((1, N_Q))
        G[0, 6] = 1.0
        return Rows(G, np.array([np.nan if self.nan_rows else -1.0]))

    def margin(self, state: CoupledState) -> float:
        return float("nan") if self.nan_margin else 1.0


@pytest.fixture
def inserted(scene):
    kin = scene.kinematics()
    q = np.array(scene.q_home)
    q[6] = 0.002
    return kin, kin.state(q), q


@pytest.mark.parametrize("compiled", COMPILED)
def test_a_nan_row_is_an_unsafe_step_not_a_solved_one(scene, inserted, compiled):
    kin, state, _ = inserted
    fixtures = [
        *paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis),
        _Undefined(nan_rows=True, nan_margin=False),
    ]
    ctrl = Controller(kin, fixtures, ControllerSettings(compiled=compiled))
    result = ctrl.solve(state, np.array([2e-6, 0.0, 0.0]), dt=0.008)
    assert result.status is Status.UNSAFE_STEP, result.message
    assert "undefined (a row of it is not finite: NaN)" in result.message  # (it said "by nan")
    assert not result.status.moves and np.array_equal(result.dq, np.zeros(7))
    assert "undefined" in result.message


@pytest.mark.parametrize("compiled", COMPILED)
def test_the_supervisor_refuses_a_step_whose_margin_is_undefined(scene, inserted, compiled):
    kin, state, q = inserted
    fixtures = [
        *paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis),
        _Undefined(nan_rows=False, nan_margin=True),
    ]
    sup = Supervisor(kin, fixtures, 0.008, SupervisorSettings(compiled=compiled))
    verdict = sup.check_dq(state, q, np.zeros(7))
    assert verdict.action is Supervision.STOP
    assert "undefined" in verdict.reason
    fixtures[-1].nan_margin = False  # the same step with a defined margin is fine
    assert sup.check_dq(state, q, np.zeros(7)).action is Supervision.RUN
