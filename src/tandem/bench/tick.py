"""Benchmark of the whole control tick against a parametrised cvxpy baseline.

The tick is what runs every control period: kinematics at the measured state, every fixture's
rows, the QP solve and the safety check of the step. States are random configurations around an
inserted CDM (cable 0-5 mm, joints within a few mrad of the home pose) with random tip commands at
the paper's speed limit; every one of them is feasible. The same QPs are then solved through cvxpy
(problem built once with parameters, re-solved each tick), its fastest use.
"""

from __future__ import annotations

import os
import platform
import subprocess
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.control import Controller, ControllerSettings, SolverName, paper_fixtures
from tandem.fixtures import FixtureContext
from tandem.kinematics.coupled import N_Q
from tandem.sim.scene import Scene, default_scene

FloatArray = NDArray[np.float64]


@dataclass
class BenchResult:
    """Figures of one benchmark run (times in microseconds)."""

    ticks: int
    tick_us: FloatArray
    solve_us: FloatArray
    solver_medians_us: dict[str, float]
    baseline_us: FloatArray
    baseline_tip_motion_diff: float
    violations: int
    not_solved: int
    machine: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """The JSON record."""
        return {
            "ticks": self.ticks,
            "tick_median_us": float(np.median(self.tick_us)),
            "tick_p95_us": float(np.percentile(self.tick_us, 95)),
            "tick_p99_us": float(np.percentile(self.tick_us, 99)),
            # The host's load drifts within a run: medians of 10 consecutive windows of ticks
            # show how much (the quietest and the busiest window).
            "tick_median_window_min_us": float(
                min(np.median(w) for w in np.array_split(self.tick_us, 10))
            ),
            "tick_median_window_max_us": float(
                max(np.median(w) for w in np.array_split(self.tick_us, 10))
            ),
            "solve_median_us": float(np.median(self.solve_us)),
            "solver_medians_us": self.solver_medians_us,
            "baseline": "cvxpy (parametrised, built once)",
            "baseline_ticks": int(self.baseline_us.size),
            "baseline_solve_median_us": float(np.median(self.baseline_us))
            if self.baseline_us.size
            else float("nan"),
            "baseline_max_tip_motion_diff_rel": self.baseline_tip_motion_diff,
            "speedup_tick_vs_baseline_solve": float(
                np.median(self.baseline_us) / np.median(self.tick_us)
            )
            if self.baseline_us.size
            else float("nan"),
            "violations": self.violations,
            "not_solved": self.not_solved,
            "machine": self.machine,
        }


def machine_info() -> dict[str, Any]:
    """Where the figures were measured."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
        ).stdout.strip()
    except OSError:
        commit = ""
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
        "commit": commit,
    }


def _states(scene: Scene, n: int, seed: int) -> tuple[list[FloatArray], list[FloatArray]]:
    rng = np.random.default_rng(seed)
    qs, cmds = [], []
    for _ in range(n):
        q = np.array(scene.q_home, dtype=np.float64)
        q[:6] += rng.normal(scale=2e-4, size=6)
        q[6] = rng.uniform(0.0, 0.005)
        d = rng.normal(size=3)
        qs.append(q)
        cmds.append(d / np.linalg.norm(d) * 0.0005 * 0.008)
    return qs, cmds


def run(ticks: int = 10_000, baseline_ticks: int = 2_000, seed: int = 0) -> BenchResult:
    """Time ``ticks`` whole ticks and ``baseline_ticks`` cvxpy solves of the same QPs."""
    scene = default_scene()
    kin = scene.kinematics()
    dt = 0.008
    qs, cmds = _states(scene, ticks, seed)

    def controller(solver: SolverName) -> Controller:
        fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
        return Controller(kin, fixtures, ControllerSettings(solver=solver))

    ctrl = controller(SolverName.DAQP)
    for q, c in zip(qs[:200], cmds[:200], strict=True):  # warm-up
        ctrl.solve(kin.state(q), c, dt=dt)
    tick_us = np.empty(ticks)
    solve_us = np.empty(ticks)
    steps = np.empty((ticks, N_Q))
    not_solved = 0
    clock = time.perf_counter
    for i, (q, c) in enumerate(zip(qs, cmds, strict=True)):
        t0 = clock()
        r = ctrl.solve(kin.state(q), c, dt=dt)
        tick_us[i] = (clock() - t0) * 1e6
        solve_us[i] = r.solve_time_s * 1e6
        steps[i] = r.dq
        not_solved += not r.status.moves

    violations = 0
    for i, q in enumerate(qs):  # independent re-check of every step, outside the timing
        ctx = FixtureContext(state=kin.state(q), dt=dt, dq_prior=np.zeros(N_Q))
        for f in ctrl.fixtures:
            G, h = f.rows(ctx)
            if np.min(G @ steps[i] - h) < -ctrl.settings.violation_tolerance:
                violations += 1
                break

    medians = {SolverName.DAQP.value: float(np.median(solve_us))}
    other = controller(SolverName.QUADPROG)
    other_us = []
    for q, c in zip(qs[:2000], cmds[:2000], strict=True):
        other_us.append(other.solve(kin.state(q), c, dt=dt).solve_time_s * 1e6)
    medians[SolverName.QUADPROG.value] = float(np.median(other_us))

    baseline_us, diff = _baseline(ctrl, kin, qs[:baseline_ticks], cmds[:baseline_ticks], dt, steps)
    return BenchResult(
        ticks=ticks,
        tick_us=tick_us,
        solve_us=solve_us,
        solver_medians_us=medians,
        baseline_us=baseline_us,
        baseline_tip_motion_diff=diff,
        violations=violations,
        not_solved=not_solved,
        machine=machine_info(),
    )


def _baseline(
    ctrl: Controller,
    kin: Any,
    qs: list[FloatArray],
    cmds: list[FloatArray],
    dt: float,
    steps: FloatArray,
) -> tuple[FloatArray, float]:
    if not qs:
        return np.zeros(0), float("nan")
    import cvxpy as cp

    m = ctrl._A.shape[0]
    x = cp.Variable(N_Q)
    L = cp.Parameter((N_Q, N_Q))  # Cholesky factor of H: ½xᵀHx = ½‖Lᵀx‖²
    f = cp.Parameter(N_Q)
    A = cp.Parameter((m, N_Q))
    b = cp.Parameter(m)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(L.T @ x) + f @ x), [A @ x >= b])
    out = np.empty(len(qs))
    worst = 0.0
    for i, (q, c) in enumerate(zip(qs, cmds, strict=True)):
        state = kin.state(q)
        ctrl.solve(state, c, dt=dt)  # assemble exactly the QP the tick solved
        L.value = np.linalg.cholesky(ctrl._H)
        f.value = ctrl._f.copy()
        A.value = ctrl._A.copy()
        b.value = ctrl._b.copy()
        t0 = time.perf_counter()
        prob.solve(warm_start=True)
        out[i] = (time.perf_counter() - t0) * 1e6
        if x.value is not None:
            # Compared where the objective is: the tip motion, relative to the request (joint
            # space differences along the weakly regularised redundant directions are allowed).
            J = state.tip_position_jacobian
            gap = np.linalg.norm(J @ (x.value - steps[i])) / np.linalg.norm(c)
            worst = max(worst, float(gap))
    return out, worst
