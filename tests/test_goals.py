"""The path tracker (``--tracking path``): progress, reached waypoints, and noisy tip estimates.

A kinematic tip follows each tick's request exactly (capped at the tick's speed budget), so these
tests exercise the tracker alone: the controller's fixtures and the simulator are not involved.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tandem.control.goals import SEARCH_AHEAD_M, PathTracker
from tandem.control.step import StepSettings

SETTINGS = StepSettings(tip_speed_mps=0.002)
#: Per-axis noise of the tip estimate in the hairpin tests (0.2 mm RMS): the estimate strays
#: nearer the return leg than the outgoing one, as the tracker's does.
NOISE_M = 0.0002 / np.sqrt(3.0)


def follow(
    waypoints: np.ndarray,
    settings: StepSettings = SETTINGS,
    *,
    noise_m: float = 0.0,
    frame_ticks: int = 2,
    max_ticks: int = 200_000,
    seed: int = 0,
) -> tuple[list[int], np.ndarray, int]:
    """Run the tracker from the first waypoint; the per-tick index, the true tips, the ticks.

    ``noise_m``: per-axis noise on the tip estimate, redrawn every ``frame_ticks`` ticks (a
    tracker frame held over ticks, as the static Jacobian's estimate is).
    """
    rng = np.random.default_rng(seed)
    tracker = PathTracker.start(waypoints)
    tip = np.array(waypoints[0], dtype=np.float64)
    budget = settings.tip_speed_mps * settings.dt
    noise = np.zeros(3)
    indices, tips = [], [tip.copy()]
    for tick in range(max_ticks):
        if tick % frame_ticks == 0:
            noise = rng.normal(scale=noise_m, size=3)
        tracker, request = tracker.advance(tip + noise, settings)
        indices.append(tracker.index)
        if request is None:
            return indices, np.array(tips), tick + 1
        norm = float(np.linalg.norm(request))
        tip = tip + (request if norm <= budget else request * (budget / norm))
        tips.append(tip.copy())
    return indices, np.array(tips), max_ticks


def hairpin(gap_m: float, leg_m: float = 0.0026, spacing_m: float = 0.0005) -> np.ndarray:
    """Out along x for ``leg_m``, then back ``gap_m`` beside the outgoing leg."""
    n = round(leg_m / spacing_m) + 1
    x = np.linspace(0.0, leg_m, n)
    out = np.column_stack([x, np.zeros(n), np.zeros(n)])
    back = np.column_stack([x[::-1], np.full(n, gap_m), np.zeros(n)])
    return np.vstack([out, back])


def closest_approach(tips: np.ndarray, waypoints: np.ndarray) -> np.ndarray:
    return np.linalg.norm(tips[:, None, :] - waypoints[None, :, :], axis=2).min(axis=0)


@pytest.mark.parametrize("gap_m", [0.00005, 0.00026, 0.0005])
def test_a_hairpin_counts_only_the_waypoints_the_tip_came_near(gap_m):
    """Progress may not jump to the return leg: every waypoint is approached within tolerance.

    The tip estimate is noisy, so it is often nearer the return leg than the outgoing one.

    Before the search window, the closest point 4 mm of arc ahead was on the return leg, and the
    far end's waypoints counted as reached with the tip 2 mm away.
    """
    wp = hairpin(gap_m)
    _, tips, ticks = follow(wp, noise_m=NOISE_M)
    near = closest_approach(tips, wp)
    assert np.all(near < SETTINGS.waypoint_tolerance_m), near
    # It went out and came back: at least twice the way to the nearest waypoint within
    # tolerance of the far end.
    far = float(np.linalg.norm(wp[len(wp) // 2 - 1] - wp[0])) - SETTINGS.waypoint_tolerance_m
    assert ticks * SETTINGS.tip_speed_mps * SETTINGS.dt >= 2.0 * far


@settings(max_examples=25, deadline=None)
@given(
    turn=st.floats(min_value=0.2, max_value=3.0),
    gap=st.floats(min_value=0.0, max_value=0.001),
    seed=st.integers(min_value=0, max_value=1000),
)
def test_progress_never_runs_past_the_tip_on_paths_that_double_back(turn, gap, seed):
    """Random out-and-back paths: no waypoint counts before the tip came within tolerance of it.

    Any turn angle, any gap between the legs.
    """
    rng = np.random.default_rng(seed)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    side = np.cross(d, rng.normal(size=3))
    side /= np.linalg.norm(side)
    leg = np.outer(np.arange(7) * 0.0005, d)
    back_dir = np.cos(np.pi - turn) * d + np.sin(np.pi - turn) * side
    back = leg[-1] + gap * side + np.outer(np.arange(1, 7) * 0.0005, back_dir)
    wp = np.vstack([leg, back])
    indices, tips, _ = follow(wp, noise_m=NOISE_M, seed=seed)
    for k, index in enumerate(indices):
        passed = wp[: min(index, len(wp))]
        near = closest_approach(tips[: k + 2], passed) if len(passed) else np.zeros(0)
        assert np.all(near < SETTINGS.waypoint_tolerance_m + 1e-9), (k, index, near)


@pytest.mark.parametrize("seed", [0, 7])
def test_a_noisy_tip_estimate_does_not_stall_the_progress(seed):
    """A tip estimate with 0.35 mm RMS of noise does not stall the progress along the path.

    The static Jacobian's estimate: the path is done in under twice its nominal time at the
    paper's 0.5 mm/s (about 1.7 times here).
    Before the cross-track share was capped, the correction to each noisy sample (dt/τ · e ≈
    11 µm) took the whole 4 µm budget and the tip crept along at a fifth of its speed.
    """
    slow = StepSettings(tip_speed_mps=0.0005)
    t = np.linspace(0.0, 1.0, 10)[:, None]
    wp = np.hstack([0.01 * t, 0.004 * np.sin(3.0 * t), np.zeros_like(t)])
    length = float(np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1)))
    nominal = length / slow.tip_speed_mps / slow.dt
    _, _, ticks = follow(wp, slow, noise_m=0.00035 / np.sqrt(3.0), seed=seed)
    assert ticks < 2.0 * nominal


def test_the_search_never_reaches_past_its_window():
    """closest() returns a point no farther along than the progress plus the window."""
    wp = hairpin(0.0002)
    tracker = PathTracker.start(wp)
    tip = wp[-2] + np.array([0.0, 0.0, 1e-5])  # on the return leg, far along the arc
    for ahead in (0.0005, 0.001, SEARCH_AHEAD_M):
        s, point, _ = tracker.closest(tip, ahead)
        assert s <= tracker.progress_m + ahead + 1e-12
        assert np.linalg.norm(point - wp[0]) <= ahead + 1e-12


def test_a_tip_beyond_the_last_waypoint_is_tracked_back_to_it():
    """Progress at the path's end with the tip outside the tolerance: no empty search window."""
    wp = np.array([[0.0, 0.0, 0.0], [0.003, 0.0, 0.0]])
    tracker = PathTracker.start(wp)
    tracker = PathTracker(waypoints=tracker.waypoints, arc=tracker.arc, progress_m=0.0029, index=1)
    tip = np.array([0.0035, 0.0015, 0.0])
    for _ in range(3):
        tracker, request = tracker.advance(tip, SETTINGS)
        assert request is not None and np.all(np.isfinite(request))
    assert tracker.progress_m == pytest.approx(wp[-1, 0])


def test_waypoints_passed_far_off_the_path_are_not_reached():
    """A tip held 2 mm beside a straight path passes every waypoint, and reaches none of them.

    The progress counted them as reached however far off the tip went: a run at 20 mm/s that
    cut a circle's corners by 3 mm reported every waypoint reached (an independent review).
    """
    wp = np.column_stack([np.linspace(0.0, 0.01, 11), np.zeros(11), np.zeros(11)])
    tracker = PathTracker.start(wp)
    tracker, _ = tracker.advance(wp[0], SETTINGS)  # onto the start
    assert tracker.index == tracker.reached == 1
    offset = np.array([0.0, 0.002, 0.0])  # 2 mm off: twice the waypoint tolerance
    for x in np.linspace(0.0005, 0.0085, 9):
        tracker, _ = tracker.advance(np.array([x, 0.0, 0.0]) + offset, SETTINGS)
    assert tracker.index == 9 and tracker.missed == 8 and tracker.reached == 1
    # On the path, the same passes count.
    on = PathTracker.start(wp)
    on, _ = on.advance(wp[0], SETTINGS)
    for x in np.linspace(0.0005, 0.0085, 9):
        on, _ = on.advance(np.array([x, 0.0, 0.0]), SETTINGS)
    assert on.index == on.reached == 9 and on.missed == 0


def test_one_outlying_tip_estimate_on_the_passing_tick_misses_no_waypoint():
    """On the path throughout but for one 1.2 mm outlier on the tick that passes a waypoint.

    Judged on that tick alone, the waypoint was missed and the run exited 1 (a code review).
    """
    wp = np.column_stack([np.linspace(0.0, 0.004, 5), np.zeros(5), np.zeros(5)])
    tracker = PathTracker.start(wp)
    tracker, _ = tracker.advance(wp[0], SETTINGS)
    for x in (0.0003, 0.0006, 0.0009):
        tracker, _ = tracker.advance(np.array([x, 0.0, 0.0]), SETTINGS)
    tracker, _ = tracker.advance(np.array([0.0012, 0.0012, 0.0]), SETTINGS)  # passes waypoint 2
    assert tracker.index == 2 and tracker.missed == 0
