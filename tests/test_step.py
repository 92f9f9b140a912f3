"""The pure control step: tracker correction, waypoint logic, holding on loss and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from tandem.control import (
    Controller,
    Measurement,
    PathState,
    Status,
    StepSettings,
    TipTracking,
    TrackerLossPolicy,
    control_step,
    paper_fixtures,
)
from tandem.errors import InvalidInputError


@pytest.fixture
def setup(kin, scene):
    ctrl = Controller(kin, paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis))
    q = np.array(scene.q_home)
    q[6] = 0.002
    return ctrl, q


def test_marker_replaces_the_model_translation(setup, kin):
    """The tip estimate is the tracked marker; dx points from it to the goal."""
    ctrl, q = setup
    tip = kin.state(q).p_tip
    marker = tip + np.array([0.0005, 0.0, 0.0])
    path = PathState.start([tip + np.array([0.0, 0.005, 0.0])])
    out = control_step(ctrl, Measurement(q, marker, frame=1), path, TipTracking(), StepSettings())
    assert out.tip_estimate == pytest.approx(marker)
    assert out.tracking.offset == pytest.approx([0.0005, 0.0, 0.0])
    # The achieved tip motion points from the marker towards the goal, at the speed limit.
    motion = kin.state(q).tip_position_jacobian @ out.dq
    expected = (path.waypoints[0] - marker) / np.linalg.norm(path.waypoints[0] - marker)
    assert motion / np.linalg.norm(motion) == pytest.approx(expected, abs=1e-6)
    assert np.linalg.norm(motion) == pytest.approx(0.0005 * 0.008, rel=1e-6)


def test_waypoints_advance_within_tolerance_and_complete(setup, kin):
    """A waypoint within 1 mm is passed; after the last one the step holds with PATH_COMPLETE."""
    ctrl, q = setup
    tip = kin.state(q).p_tip
    path = PathState.start([tip + [0.0002, 0, 0], tip + [0.0004, 0, 0], tip + [0.01, 0, 0]])
    out = control_step(ctrl, Measurement(q), path, TipTracking(), StepSettings())
    assert out.goal.index == 2
    near = PathState.start([tip + [0.0002, 0, 0]])
    done = control_step(ctrl, Measurement(q), near, TipTracking(), StepSettings())
    assert done.status is Status.PATH_COMPLETE and np.all(done.dq == 0)


def test_tracker_loss_holds_then_resumes(setup, kin):
    """A NaN frame holds still; the next visible frame resumes; a stale frame keeps the offset."""
    ctrl, q = setup
    tip = kin.state(q).p_tip
    path = PathState.start([tip + [0.0, 0.005, 0.0]])
    s = StepSettings()

    def step(marker, frame, prev, settings=s):
        return control_step(
            ctrl, Measurement(q, marker, frame=frame), prev.goal, prev.tracking, settings
        )

    out = control_step(ctrl, Measurement(q, tip.copy(), frame=1), path, TipTracking(), s)
    assert out.status.moves
    lost = step(np.full(3, np.nan), 2, out)
    assert lost.status is Status.TRACKER_LOST and np.all(lost.dq == 0)
    still = step(np.full(3, np.nan), 2, lost)
    assert still.status is Status.TRACKER_LOST
    back = step(tip.copy(), 3, still)
    assert back.status.moves
    cont = step(np.full(3, np.nan), 4, back, StepSettings(on_tracker_loss=TrackerLossPolicy.MODEL))
    assert cont.status.moves
    assert cont.tip_estimate == pytest.approx(tip)  # the model plus the last offset (zero)


def test_step_is_pure(setup, kin):
    """The same inputs give the same outputs; the input path state is not changed."""
    ctrl, q = setup
    tip = kin.state(q).p_tip
    path = PathState.start([tip + [0.0, 0.005, 0.0]])
    tracking = TipTracking()
    a = control_step(ctrl, Measurement(q, tip, frame=1), path, tracking, StepSettings())
    b = control_step(ctrl, Measurement(q, tip, frame=1), path, tracking, StepSettings())
    assert np.array_equal(a.dq, b.dq) and np.any(a.dq != 0.0)
    assert path.index == 0 and path.prev_dx is None and tracking.last_frame == -1
    assert a.goal.prev_dx is not None and a.tracking.last_frame == 1


def test_bad_measurement_holds_with_invalid_input(setup):
    """A cable reading outside the model holds still and says why."""
    ctrl, q = setup
    bad = q.copy()
    bad[6] = 0.05
    path = PathState.start([[0.0, 0.0, 0.0]])
    out = control_step(ctrl, Measurement(bad), path, TipTracking(), StepSettings())
    assert out.status is Status.INVALID_INPUT and "cable length" in out.result.message
    assert np.all(out.dq == 0)


def test_bad_settings_are_rejected():
    """Non-positive periods or speeds are refused when the settings are made."""
    for kwargs in ({"dt": 0.0}, {"tip_speed_mps": -1.0}, {"kp": float("nan")}):
        with pytest.raises(InvalidInputError):
            StepSettings(**kwargs)
