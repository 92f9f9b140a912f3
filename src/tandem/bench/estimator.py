"""Benchmark of the adaptive feedback's tick (:meth:`AdaptiveFeedback.estimate`), alone.

``python -m tandem.bench.estimator [--ticks N] [--repeats R] [--trial PATH]`` prints the median
time of one ``estimate`` call per tick, with the ticks that take a new tracker frame and those
that do not apart, over ``R`` replays of the same inputs on fresh estimators (the median of the
replays' medians, and their spread), and the host's load.

The inputs are recorded once, outside the timing. By default they are synthetic: an open-loop
run at 125 Hz with a tracker frame every second tick seen 30 ms late, the cable pulling and
releasing through a 0.4 mm play behind a CDM 20 % longer than the model (so the play is
identified, crossed, and the column corrected). ``--trial paper2`` records them instead from a
closed-loop simulated trial of that path (the first ``--waypoints``), which takes longer.

Issue 11's target: at most 15 µs per tick at the median on the 2-core development machine.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.control.estimation import AdaptiveFeedback, AdaptiveSettings, FeedbackEstimate
from tandem.kinematics.coupled import CoupledState
from tandem.provenance import machine_info
from tandem.sim.paths import PAPER_PATHS, WIDE_PATHS
from tandem.sim.scene import Scene, default_scene

FloatArray = NDArray[np.float64]
#: The paths ``--trial`` records (those :func:`~tandem.sim.paths.paper_path` builds).
TRIAL_PATHS: tuple[str, ...] = (*PAPER_PATHS, *WIDE_PATHS)
#: One call's arguments: state, time, marker (or None), frame, capture time, dt.
Inputs = tuple[CoupledState, float, FloatArray | None, int, float, float]


def synthetic_inputs(scene: Scene, ticks: int, seed: int = 0) -> list[Inputs]:
    """The default inputs (module docstring): ``ticks`` ticks of 8 ms."""
    kin = scene.kinematics()
    rng = np.random.default_rng(seed)
    dt, latency, width = 0.008, 0.03, 0.0004
    q0 = np.array(scene.q_home, dtype=np.float64)
    sway = rng.uniform(0.2, 1.0, size=6)
    e: float | None = None
    truth: list[FloatArray] = []
    out: list[Inputs] = []
    frame, marker, marker_time = 0, None, 0.0
    for k in range(ticks):
        t = k * dt
        m = 0.0026 + 0.0012 * np.sin(2 * np.pi * t / 2.5) + 0.0003 * np.sin(2 * np.pi * 1.7 * t)
        e = m - width / 2 if e is None else min(max(e, m - width / 2), m + width / 2)
        q = q0.copy()
        q[:6] += 0.01 * np.sin(sway * t)
        q[6] = m
        qe = q.copy()
        qe[6] = e
        st_e = kin.state(qe)
        truth.append(st_e.p_base + 1.2 * (st_e.p_tip - st_e.p_base))
        if k % 2 == 0:
            frame += 1
            marker_time = t - latency
            noise = rng.normal(scale=0.00035 / np.sqrt(3.0), size=3)
            marker = truth[max(k - round(latency / dt), 0)] + noise
        out.append((kin.state(q), t, marker, frame, marker_time, dt))
    return out


def trial_inputs(
    scene: Scene, path: str, waypoints: int, seed: int = 21
) -> tuple[AdaptiveSettings, list[Inputs]]:
    """The inputs of a closed-loop adaptive trial on ``path`` (its first ``waypoints``)."""
    from tandem.control import JacobianMode
    from tandem.sim.experiment import ExperimentSettings, build_trial
    from tandem.sim.paths import paper_path

    recorded: list[Inputs] = []

    class Recording(AdaptiveFeedback):
        def estimate(
            self,
            state: CoupledState,
            time_s: float,
            marker_base: FloatArray | None,
            frame: int,
            marker_time_s: float,
            dt: float,
        ) -> FeedbackEstimate:
            marker = None if marker_base is None else marker_base.copy()
            recorded.append((state, time_s, marker, frame, marker_time_s, dt))
            return super().estimate(state, time_s, marker_base, frame, marker_time_s, dt)

    wp = paper_path(path, scene.kinematics().cdm)[:waypoints]
    settings = ExperimentSettings(jacobian=JacobianMode.ADAPTIVE)
    trial = build_trial(wp, seed=seed, scene=scene, settings=settings)
    feedback = trial.runner.feedback
    assert feedback is not None  # ADAPTIVE builds one
    trial.runner.feedback = Recording(feedback.settings)
    trial.runner.run()
    return feedback.settings, recorded


def time_ticks(settings: AdaptiveSettings, inputs: Sequence[Inputs]) -> FloatArray:
    """(n,) time of each ``estimate`` call [µs] on a fresh estimator."""
    feedback = AdaptiveFeedback(settings)
    estimate = feedback.estimate
    clock = time.perf_counter_ns
    out = np.empty(len(inputs))
    for i, args in enumerate(inputs):
        t0 = clock()
        estimate(*args)
        out[i] = clock() - t0
    return out * 1e-3


def new_frames(inputs: Sequence[Inputs]) -> NDArray[np.bool_]:
    """(n,) whether each tick takes a new tracker frame."""
    out = np.zeros(len(inputs), dtype=bool)
    last = -1
    for i, (_, _, marker, frame, _, _) in enumerate(inputs):
        if marker is not None and frame != last:
            out[i], last = True, frame
    return out


def run(
    ticks: int = 5000,
    repeats: int = 7,
    trial: str | None = None,
    waypoints: int = 30,
    *,
    seed: int = 0,
) -> dict[str, Any]:
    """Record the inputs, replay them ``repeats`` times, and return the figures [µs].

    ``seed``: of the synthetic inputs' sway and tracker noise (a ``trial`` has its own).
    """
    scene = default_scene()
    if trial is None:
        settings, inputs = AdaptiveSettings(), synthetic_inputs(scene, ticks, seed)
        source = f"synthetic, {ticks} ticks"
    else:
        settings, inputs = trial_inputs(scene, trial, waypoints)
        source = f"closed-loop trial {trial}[:{waypoints}], {len(inputs)} ticks"
    frames = new_frames(inputs)
    time_ticks(settings, inputs[:500])  # warm-up
    machine = machine_info()  # (its load average: at the start)
    runs = [time_ticks(settings, inputs) for _ in range(repeats)]
    medians = np.array([[np.median(t), np.median(t[frames]), np.median(t[~frames])] for t in runs])
    probe = AdaptiveFeedback(settings)
    for args in inputs:
        probe.estimate(*args)
    return {
        "source": source,
        "repeats": repeats,
        "tick_median_us": float(np.median(medians[:, 0])),
        "tick_median_range_us": [float(medians[:, 0].min()), float(medians[:, 0].max())],
        "frame_tick_median_us": float(np.median(medians[:, 1])),
        "other_tick_median_us": float(np.median(medians[:, 2])),
        "tick_p95_us": float(np.median([np.percentile(t, 95) for t in runs])),
        "frame_share": float(frames.mean()),
        "crossing_ticks": probe.crossing_ticks,
        "column_updates": probe.jacobian.updates,
        "play_width_mm": probe.play.width_m * 1e3,
        "machine": {**machine, "load_average_1min_end": os.getloadavg()[0]},
    }


def main(argv: Sequence[str] | None = None) -> None:
    """Print the figures as JSON."""
    parser = argparse.ArgumentParser(prog="python -m tandem.bench.estimator", description=__doc__)
    parser.add_argument(
        "--ticks", type=int, default=5000, help="synthetic ticks, at least 2 (default 5000)"
    )
    parser.add_argument("--repeats", type=int, default=7, help="replays, at least 1 (default 7)")
    parser.add_argument(
        "--trial",
        default=None,
        choices=TRIAL_PATHS,
        help="record a closed-loop trial of this built-in path instead",
    )
    parser.add_argument(
        "--waypoints", type=int, default=30, help="of the trial's path, at least 2 (default 30)"
    )
    args = parser.parse_args(argv)
    # Refused here, not with a traceback (or NaN in the JSON) after the recording.
    for flag, value, least in (
        ("--ticks", args.ticks, 2),  # a new tracker frame and a tick without one
        ("--repeats", args.repeats, 1),
        ("--waypoints", args.waypoints, 2),
    ):
        if value < least:
            parser.error(f"{flag} must be at least {least}; got {value}")
    print(json.dumps(run(args.ticks, args.repeats, args.trial, args.waypoints), indent=2))


if __name__ == "__main__":
    main()
