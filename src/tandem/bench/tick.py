"""Benchmark of the whole control tick: compiled and reference, a cvxpy baseline and a mink peer.

The tick is what runs every control period: kinematics at the measured state, every fixture's
rows, the QP solve and the safety check of the step (``controller.solve(controller.kinematics.
state(q), ...)``, as :func:`~tandem.control.control_step` calls it). States are random
configurations around an inserted CDM (cable 0-5 mm, joints within a few mrad of the home pose)
with random tip commands at the paper's speed limit; every one of them is feasible.

Measured in one run, on the same states: the compiled tick (``ControllerSettings.compiled``, the
default where numba is installed) and the reference tick; the same QPs solved through cvxpy
(problem built once with parameters, re-solved each tick, its fastest use); a mink tick on a UR5
position task with configuration and velocity limits (:mod:`tandem.bench.peer`, optional); the
supervisor's check of each step; and the compiled kernels' start-up cost in fresh processes: the
first tick with an empty numba cache (the compile, paid once per machine) and with the cache
filled (what every later process pays).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tandem.control import Controller, ControllerSettings, SolverName, paper_fixtures
from tandem.control.step import Measurement, PathState, StepSettings, TipTracking, control_step
from tandem.fixtures import FixtureContext
from tandem.kinematics.coupled import N_Q
from tandem.kinematics.jit import NUMBA_AVAILABLE
from tandem.provenance import machine_info
from tandem.runtime.supervisor import Supervisor, SupervisorSettings
from tandem.sim.scene import Scene, default_scene

#: Runs with fewer ticks (smoke tests) skip the cold compile, which takes seconds.
COLD_COMPILE_MIN_TICKS = 1000
#: What the cvxpy baseline is (the ``baseline`` key of the JSON record).
BASELINE_NAME = "cvxpy (parametrised, built once)"

FloatArray = NDArray[np.float64]


def _figures(us: FloatArray) -> dict[str, float]:
    """Median, p95 and p99 of a series of times [µs]."""
    if not us.size:
        return {"median_us": float("nan"), "p95_us": float("nan"), "p99_us": float("nan")}
    return {
        "median_us": float(np.median(us)),
        "p95_us": float(np.percentile(us, 95)),
        "p99_us": float(np.percentile(us, 99)),
    }


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0.0 and np.isfinite(a) and np.isfinite(b) else float("nan")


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
    compiled: bool = False
    reference_tick_us: FloatArray = field(default_factory=lambda: np.zeros(0))
    reference_violations: int = 0
    max_step_diff: float = float("nan")
    supervisor_us: FloatArray = field(default_factory=lambda: np.zeros(0))
    step_us: FloatArray = field(default_factory=lambda: np.zeros(0))
    compile: dict[str, Any] = field(default_factory=dict)
    peer: dict[str, Any] = field(default_factory=dict)
    baseline_note: str = ""

    def summary(self) -> dict[str, Any]:
        """The JSON record (the ``tick_*`` figures are the tick named by ``tick``)."""
        tick = _figures(self.tick_us)
        ref = _figures(self.reference_tick_us)
        peer = dict(self.peer)
        if peer.get("available"):
            peer["ratio_peer_over_tick"] = _ratio(peer["tick_median_us"], tick["median_us"])
        return {
            "ticks": self.ticks,
            "tick": "compiled" if self.compiled else "reference",
            "tick_median_us": tick["median_us"],
            "tick_p95_us": tick["p95_us"],
            "tick_p99_us": tick["p99_us"],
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
            "baseline": BASELINE_NAME,
            # Why the baseline was not timed ("" when it was, or --baseline-ticks 0 skipped it).
            "baseline_note": self.baseline_note,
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
            "reference_tick_median_us": ref["median_us"],
            "reference_tick_p95_us": ref["p95_us"],
            "reference_tick_p99_us": ref["p99_us"],
            "reference_violations": self.reference_violations,
            "speedup_tick_vs_reference": _ratio(ref["median_us"], tick["median_us"]),
            "max_step_diff_vs_reference": self.max_step_diff,
            "control_step_median_us": _figures(self.step_us)["median_us"],
            "supervisor_check_median_us": _figures(self.supervisor_us)["median_us"],
            "supervisor_check_p99_us": _figures(self.supervisor_us)["p99_us"],
            "compile": self.compile,
            "peer": peer,
            "machine": self.machine,
        }


def cvxpy_missing() -> str:
    """Why the cvxpy baseline cannot run here ("" when it can): cvxpy is optional (``bench``)."""
    try:
        import cvxpy  # noqa: F401
    except ImportError as exc:
        return f"cvxpy baseline unavailable ({exc}); install it with pip install 'cvxpy>=1.5,<2'"
    return ""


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


def _controller(
    scene: Scene, *, compiled: bool, solver: SolverName = SolverName.DAQP
) -> Controller:
    kin = scene.kinematics()
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    return Controller(kin, fixtures, ControllerSettings(solver=solver, compiled=compiled))


def _time_ticks(
    ctrl: Controller, qs: list[FloatArray], cmds: list[FloatArray], dt: float
) -> tuple[FloatArray, FloatArray, FloatArray, int]:
    """``(tick µs, solve µs, steps, ticks not solved)``, after a 200-tick warm-up."""
    for q, c in zip(qs[:200], cmds[:200], strict=True):
        ctrl.solve(ctrl.kinematics.state(q), c, dt=dt)
    n = len(qs)
    tick_us, solve_us, steps = np.empty(n), np.empty(n), np.empty((n, N_Q))
    not_solved = 0
    clock = time.perf_counter
    kin = ctrl.kinematics
    for i, (q, c) in enumerate(zip(qs, cmds, strict=True)):
        t0 = clock()
        r = ctrl.solve(kin.state(q), c, dt=dt)
        tick_us[i] = (clock() - t0) * 1e6
        solve_us[i] = r.solve_time_s * 1e6
        steps[i] = r.dq
        not_solved += not r.status.moves
    return tick_us, solve_us, steps, not_solved


def _violations(ctrl: Controller, qs: list[FloatArray], steps: FloatArray, dt: float) -> int:
    """Steps that break a row of their state, re-checked with the reference rows."""
    kin = ctrl.kinematics.with_compiled(False)
    violations = 0
    for i, q in enumerate(qs):
        ctx = FixtureContext(state=kin.state(q), dt=dt, dq_prior=np.zeros(N_Q))
        for f in ctrl.fixtures:
            G, h = f.rows(ctx)
            if np.min(G @ steps[i] - h) < -ctrl.settings.violation_tolerance:
                violations += 1
                break
    return violations


def _time_supervisor(
    scene: Scene, ctrl: Controller, qs: list[FloatArray], steps: FloatArray, dt: float
) -> FloatArray:
    """µs of ``Supervisor.check_dq`` on each tick's step (compiled where the tick is)."""
    settings = SupervisorSettings(compiled=ctrl.settings.compiled)
    sup = Supervisor(ctrl.kinematics, ctrl.fixtures, dt, settings)
    kin = sup.kinematics
    out = np.empty(len(qs))
    clock = time.perf_counter
    for i, q in enumerate(qs):
        state = kin.state(q)
        t0 = clock()
        sup.check_dq(state, q, steps[i])
        out[i] = (clock() - t0) * 1e6
    return out


def _time_control_step(
    scene: Scene, ctrl: Controller, qs: list[FloatArray], dt: float
) -> FloatArray:
    """µs of one :func:`control_step` (kinematics, goal, tick) towards a waypoint 1 mm away."""
    settings = StepSettings(dt=dt)
    out = np.empty(len(qs))
    clock = time.perf_counter
    tracking = TipTracking()
    for i, q in enumerate(qs):
        tip = ctrl.kinematics.state(q).p_tip
        goal = PathState.start(tip[None, :] + np.array([[0.001, 0.0, 0.0]]))
        m = Measurement(q=q)
        t0 = clock()
        control_step(ctrl, m, goal, tracking, settings)
        out[i] = (clock() - t0) * 1e6
    return out


_FIRST_TICK = """
import json, sys, time
t0 = time.perf_counter()
import numba  # noqa: F401
from tandem.bench.tick import first_tick
t1 = time.perf_counter()
out = first_tick()
out["import_s"] = t1 - t0
print(json.dumps(out))
"""


def first_tick() -> dict[str, Any]:
    """Seconds to the first compiled tick and supervisor check in this process (kernels built)."""
    from tandem.kinematics import jit

    scene = default_scene()
    t0 = time.perf_counter()
    ctrl = _controller(scene, compiled=True)
    q = np.array(scene.q_home, dtype=np.float64)
    r = ctrl.solve(ctrl.kinematics.state(q), np.array([1e-6, 0.0, 0.0]), dt=0.008)
    sup = Supervisor(ctrl.kinematics, ctrl.fixtures, 0.008, SupervisorSettings(compiled=True))
    sup.check_dq(ctrl.kinematics.state(q), q, r.dq)
    return {"first_tick_s": time.perf_counter() - t0, "cache": jit.CACHE_LOCATION}


def _fresh_process(env: dict[str, str] | None = None) -> dict[str, Any]:
    """:func:`first_tick` in a new Python process (its own numba, its own imports)."""
    proc = subprocess.run(
        [sys.executable, "-c", _FIRST_TICK],
        capture_output=True,
        text=True,
        check=False,
        env={**os.environ, **(env or {})},
        timeout=600,
    )
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "failed"}
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def compile_times(*, cold: bool, why_not_cold: str = "") -> dict[str, Any]:
    """Start-up cost of the compiled kernels, each in a fresh process.

    ``cold_compile_s``: the first tick with an empty numba cache (a temporary folder): the
    compile, paid once per machine. ``cached_load_s``: the first tick with the cache as this
    process left it: what every later process pays. Both exclude the imports (``import_s``).
    """
    out: dict[str, Any] = {}
    if cold:
        with tempfile.TemporaryDirectory(prefix="tandem-numba-") as folder:
            first = _fresh_process({"NUMBA_CACHE_DIR": folder})
        out["cold_compile_s"] = first.get("first_tick_s", float("nan"))
        if "error" in first:
            out["cold_compile_error"] = first["error"]
    else:
        out["cold_compile_s"] = float("nan")
        out["cold_compile_note"] = f"skipped: {why_not_cold or 'not asked for'}"
    cached = _fresh_process()
    out["cached_load_s"] = cached.get("first_tick_s", float("nan"))
    out["import_s"] = cached.get("import_s", float("nan"))
    out["cache"] = cached.get("cache", cached.get("error", ""))
    return out


def run(
    ticks: int = 10_000,
    baseline_ticks: int = 2_000,
    seed: int = 0,
    *,
    peer_ticks: int = 2_000,
    compile_timing: bool | None = None,
) -> BenchResult:
    """Time ``ticks`` whole ticks (compiled and reference), the baselines and the start-up.

    Args:
        ticks: ticks timed on each tick.
        baseline_ticks: cvxpy solves of the same QPs (none where cvxpy is not installed: the
            record's ``baseline_note`` says so).
        seed: seed of the random states.
        peer_ticks: mink ticks (at most ``ticks``; 0 skips the peer).
        compile_timing: measure the cold compile in a fresh process (None: when ``ticks`` is at
            least :data:`COLD_COMPILE_MIN_TICKS`); the cached load is always measured.

    """
    baseline_note = cvxpy_missing() if baseline_ticks > 0 else "skipped (--baseline-ticks 0)"
    if baseline_note:
        baseline_ticks = 0
    scene = default_scene()
    dt = 0.008
    qs, cmds = _states(scene, ticks, seed)
    compiled = NUMBA_AVAILABLE
    machine = machine_info()
    t0 = time.perf_counter()
    ctrl = _controller(scene, compiled=compiled)
    ctrl.solve(ctrl.kinematics.state(qs[0]), cmds[0], dt=dt)
    first_call_s = time.perf_counter() - t0
    tick_us, solve_us, steps, not_solved = _time_ticks(ctrl, qs, cmds, dt)
    violations = _violations(ctrl, qs, steps, dt)

    ref = _controller(scene, compiled=False)
    ref_us, _, ref_steps, _ = _time_ticks(ref, qs, cmds, dt)
    ref_violations = _violations(ref, qs, ref_steps, dt)

    medians = {SolverName.DAQP.value: float(np.median(solve_us))}
    other = _controller(scene, compiled=False, solver=SolverName.QUADPROG)
    other_us = []
    for q, c in zip(qs[:2000], cmds[:2000], strict=True):
        other_us.append(other.solve(other.kinematics.state(q), c, dt=dt).solve_time_s * 1e6)
    medians[SolverName.QUADPROG.value] = float(np.median(other_us))

    kin = ref.kinematics
    baseline_us, diff = _baseline(ref, kin, qs[:baseline_ticks], cmds[:baseline_ticks], dt, steps)
    supervisor_us = _time_supervisor(scene, ctrl, qs[:2000], steps, dt)
    step_us = _time_control_step(scene, ctrl, qs[:2000], dt)

    from tandem.bench.peer import run_peer

    n_peer = min(peer_ticks, ticks)
    peer = (
        run_peer(ticks=n_peer, seed=seed)
        if n_peer > 0
        else {"available": False, "reason": "skipped"}
    )
    comp: dict[str, Any] = {"first_call_in_run_s": first_call_s}
    if compiled:
        cold = ticks >= COLD_COMPILE_MIN_TICKS if compile_timing is None else compile_timing
        why = (
            f"runs of under {COLD_COMPILE_MIN_TICKS} ticks"
            if compile_timing is None
            else "--compile-timing cached"
        )
        comp.update(compile_times(cold=cold, why_not_cold=why))
    machine["load_average_1min_end"] = (
        os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    )
    return BenchResult(
        ticks=ticks,
        tick_us=tick_us,
        solve_us=solve_us,
        solver_medians_us=medians,
        baseline_us=baseline_us,
        baseline_tip_motion_diff=diff,
        violations=violations,
        not_solved=not_solved,
        machine=machine,
        compiled=compiled,
        reference_tick_us=ref_us,
        reference_violations=ref_violations,
        max_step_diff=float(np.max(np.abs(steps - ref_steps))),
        supervisor_us=supervisor_us,
        step_us=step_us,
        compile=comp,
        peer=peer,
        baseline_note=baseline_note,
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
