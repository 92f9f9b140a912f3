"""Benchmark of the lesion surface's closest-point search and the lesion fixture's rows.

``python -m tandem.bench.lesion [--seed S] [--subdivisions N] [--repeats R]`` prints, as JSON,
the median time of one call [µs] (the median over ``R`` runs of the median over many calls) of

* :meth:`LesionMesh.closest`, compiled, and :meth:`LesionMesh._closest_reference`, numpy, on
  point sets a tick asks for: the fixture's three sample points at the home pose, the
  teleoperation scorer's ten points along the CDM, one point at the lesion's centre (the
  slowest kind: much of the wall is nearly as far) and sixteen points of each of three kinds
  (near the wall, anywhere, deep inside);
* :meth:`LesionFixture.rows` with and without a step bound, :meth:`~LesionFixture.sample_points`
  and :meth:`~LesionFixture.margin` (what the supervisor asks twice per tick);

with the time the surface's construction and first query took in this process (numba's import,
the kernels loaded from its disk cache or compiled, the mesh's checks and hierarchy) and the
host's load. Targets (the lesion
speed-up): ``closest`` of up to 16 points ≤ 30 µs, ``rows`` ≤ 40 µs at the median.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.fixtures import FixtureContext, LesionFixture
from tandem.kinematics.coupled import N_Q
from tandem.kinematics.transforms import invert
from tandem.provenance import machine_info
from tandem.sim.lesion import synthetic_lesion
from tandem.sim.scene import default_scene

FloatArray = NDArray[np.float64]


def median_us(fn: Callable[[], object], calls: int, repeats: int) -> float:
    """Median over ``repeats`` runs of the median time of ``calls`` calls of ``fn`` [µs]."""
    clock = time.perf_counter_ns
    medians = []
    for _ in range(repeats):
        ts = np.empty(calls)
        for i in range(calls):
            t0 = clock()
            fn()
            ts[i] = clock() - t0
        medians.append(float(np.median(ts)))
    return float(np.median(medians)) * 1e-3


def run(seed: int = 0, subdivisions: int = 4, repeats: int = 5) -> dict[str, Any]:
    """Time the queries (module docstring) and return the figures."""
    scene = default_scene()
    kin = scene.kinematics()
    q = np.array(scene.q_home, dtype=np.float64)
    q[N_Q - 1] = 0.002
    state = kin.state(q)
    t0 = time.perf_counter()
    mesh = synthetic_lesion(seed, subdivisions=subdivisions)  # its checks compile or load too
    fixture = LesionFixture(mesh, scene.T_base_cup, cdm=kin.cdm)
    mesh.closest(np.zeros(3))
    fixture.rows(FixtureContext(state, 0.008, np.zeros(N_Q)))
    first_s = time.perf_counter() - t0

    rng = np.random.default_rng(seed)
    V = mesh.vertices_m
    centre = V.mean(axis=0)
    P, _ = fixture.sample_points(state)
    T_cup_cdm = invert(np.asarray(scene.T_base_cup)) @ state.T_base_cdmbase
    body = kin.cdm.shape(float(q[N_Q - 1]), 10) @ T_cup_cdm[:3, :3].T + T_cup_cdm[:3, 3]
    sets: dict[str, FloatArray] = {
        "3 sample points (home)": (P - fixture._t) @ fixture._R,
        "10 points along the CDM (scorer)": body,
        "1 point at the centre": centre[None],
        "16 near the wall": V[rng.integers(len(V), size=16)] + rng.normal(scale=5e-4, size=(16, 3)),
        "16 anywhere": centre + rng.normal(scale=0.01, size=(16, 3)),
        "16 deep inside": centre + rng.normal(scale=0.002, size=(16, 3)),
    }
    closest = {
        name: {
            "fast_us": median_us(partial(mesh.closest, pts), 500, repeats),
            "reference_us": median_us(partial(mesh._closest_reference, pts), 40, repeats),
        }
        for name, pts in sets.items()
    }
    bound = np.full(N_Q, 0.5 * 0.008)  # the paper's joint speed limit over one 8 ms tick
    bound[N_Q - 1] = 0.001 * 0.008
    with_bound = FixtureContext(state, 0.008, np.zeros(N_Q), bound)
    without = FixtureContext(state, 0.008, np.zeros(N_Q))
    fixture_us = {
        "rows (step bound)": median_us(lambda: fixture.rows(with_bound), 500, repeats),
        "rows (no bound)": median_us(lambda: fixture.rows(without), 500, repeats),
        "sample_points": median_us(lambda: fixture.sample_points(state), 500, repeats),
        "margin": median_us(lambda: fixture.margin(state), 500, repeats),
    }
    return {
        "mesh": f"synthetic_lesion({seed}, subdivisions={subdivisions}), {len(mesh.faces)} faces",
        "first_query_s": first_s,
        "closest": closest,
        "fixture_us": fixture_us,
        "repeats": repeats,
        "machine": machine_info(),
    }


def main(argv: Sequence[str] | None = None) -> None:
    """Print the figures as JSON."""
    parser = argparse.ArgumentParser(prog="python -m tandem.bench.lesion", description=__doc__)
    parser.add_argument("--seed", type=int, default=0, help="synthetic lesion (default 0)")
    parser.add_argument("--subdivisions", type=int, default=4, help="3: 1,280 faces; 4: 5,120")
    parser.add_argument("--repeats", type=int, default=5, help="runs per figure (default 5)")
    args = parser.parse_args(argv)
    # Refused here, not with a traceback (or NaN in the JSON) after the first figures.
    for flag, value, allowed in (
        ("--seed", args.seed, range(0, 2**63)),
        ("--subdivisions", args.subdivisions, range(1, 7)),
        ("--repeats", args.repeats, range(1, 2**31)),
    ):
        if value not in allowed:
            parser.error(f"{flag} must be in {allowed.start}..{allowed.stop - 1}; got {value}")
    print(json.dumps(run(args.seed, args.subdivisions, args.repeats), indent=2))


if __name__ == "__main__":
    main()
