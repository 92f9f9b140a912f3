"""Stress paths load each fixture in closed loop; every waypoint is reached with no true violation.

The shares are of all ticks of the trial (the approach to the first waypoint included); the
figures measured when these tests were written are in the comments, the asserted bounds below
them.
"""

from __future__ import annotations

import pytest

from tandem.control import ControllerMode
from tandem.kinematics import default_cdm
from tandem.sim.experiment import ExperimentSettings, run_trial
from tandem.sim.paths import check_path, paper_path
from tandem.sim.stress import STRESS_PATHS, stress_path

CASES = [
    # path, controller, the fixture it loads, the least share of ticks it must be active
    ("stress-cone", ControllerMode.TANDEM, "axis_cone", 0.05),  # measured 0.145 (seed 0)
    ("stress-wall", ControllerMode.PAPER, "wall", 0.05),  # measured 0.135
    ("stress-cable", ControllerMode.PAPER, "position_limits", 0.03),  # measured 0.095
    ("paper2", ControllerMode.PAPER, "rcm", 0.3),  # measured 0.69 on the whole path
]


@pytest.mark.parametrize("name", STRESS_PATHS)
def test_stress_paths_are_reachable_and_dense(scene, name):
    """Each stress path passes the workspace check, waypoints and segments, 0.7 mm apart."""
    import numpy as np

    wp = stress_path(name, default_cdm(), scene.anatomy)
    check_path(wp, default_cdm(), scene.anatomy)
    spacing = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    assert len(wp) > 15
    assert spacing.max() < 0.00075


@pytest.mark.parametrize(("path", "mode", "fixture", "share"), CASES)
def test_stress_path_loads_its_fixture_without_violation(scene, path, mode, fixture, share):
    """Every waypoint reached, the loaded fixture active on a stated share of ticks, 0 violations."""
    cdm = default_cdm()
    if path == "paper2":
        wp = paper_path("paper2", cdm)[:25]
    else:
        wp = stress_path(path, cdm, scene.anatomy)
    r = run_trial(path, wp, seed=11, scene=scene, settings=ExperimentSettings(mode=mode))
    s = r.summary()
    assert s["status"] == "completed", s["stop_reason"]
    assert s["waypoints_reached"] == s["waypoints_total"]
    assert s["constraint_violations"] == 0, s["violation_kinds"]
    ticks = sum(s["statuses"].values())
    active = s["fixture_active_ticks"][fixture] / ticks
    assert active >= share, f"{fixture} active on {active:.1%} of ticks"
