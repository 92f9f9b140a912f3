"""A frozen copy of the lesion fixture's numpy rows, as they were before they were compiled.

The tests' oracle for :class:`tandem.fixtures.lesion.LesionFixture` (tests/test_lesion.py):
:class:`ReferenceLesionFixture` is the fixture with its numpy ``sample_points``,
``signed_distances`` and ``rows`` (the surface's numpy reference search
:meth:`LesionMesh._closest_reference` underneath), copied unchanged but for those names, and
for the later changes that the compiled rows made too: with ``point_speed_mps`` a point's reach
is capped at √3 times its step limit, and the wall rows (one per group of nearby faces) took the
place of the one row with a surface bound, and the body's point nearest the wall got rows as a
sample point's (which point: the compiled fixture's :meth:`LesionFixture.row_fractions`; the
rows at it are computed here).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import product
from typing import Any

import numpy as np

from tandem.fixtures.base import FixtureContext, FloatArray, Rows
from tandem.fixtures.curvature import point_bound, tip_bound
from tandem.fixtures.lesion import ROWS_PER_POINT, LesionFixture
from tandem.fixtures.lesion_kernels import GROUP_SLACK, UNUSED_H
from tandem.kinematics.cdm import CDMModel
from tandem.kinematics.coupled import N_ARM, N_Q, CoupledState

_CORNERS = np.array([(1.0, *signs) for signs in product((1.0, -1.0), repeat=N_Q - 1)])


def _arc_point(
    px: float, pz: float, dpx: float, dpz: float, t: float
) -> tuple[FloatArray, FloatArray]:
    """Point at fraction ``t`` of the CDM's arc and its derivative in l (CDM base frame, x-z).

    With α = atan2(p_x, p_z) (half the bend) and c = |p|, the arc through the tip puts the point
    at ``u = c k(α) (sin tα, cos tα)``, ``k = sin(tα) / sin α`` (→ t for a straight CDM); the
    derivative follows from ``dc/dl`` and ``dα/dl``. A short series covers ``|α| < 1e-3``.
    """
    c2 = px * px + pz * pz
    c = np.sqrt(c2)
    a = np.arctan2(px, pz)
    dc, da = (px * dpx + pz * dpz) / c, (pz * dpx - px * dpz) / c2
    if abs(a) < 1e-3:
        q = (1.0 - t * t) * a * a
        k = t * (1.0 + q / 6.0 + q * (7.0 - 3.0 * t * t) * a * a / 360.0)
        dk = t * (1.0 - t * t) * a * (1.0 / 3.0 + (7.0 - 3.0 * t * t) * a * a / 90.0)
    else:
        sa, ca = np.sin(a), np.cos(a)
        k = np.sin(t * a) / sa
        dk = (t * np.cos(t * a) * sa - np.sin(t * a) * ca) / (sa * sa)
    s, co = np.sin(t * a), np.cos(t * a)
    u = c * k * np.array([s, co])
    du = (dc * k + c * dk * da) * np.array([s, co]) + c * k * t * da * np.array([co, -s])
    return u, du


class ReferenceLesionFixture(LesionFixture):
    """:class:`LesionFixture` with its numpy rows (module docstring)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._cdm = kwargs["cdm"]
        self._ref_bounds: dict[float, tuple[float, float]] = {}

    def _bounds_at(self, fraction: float) -> tuple[float, float]:
        if fraction not in self._ref_bounds:
            self._ref_bounds[fraction] = _arc_bounds(self._cdm, [fraction])[0]
        return self._ref_bounds[fraction]

    def sample_points(self, state: CoupledState) -> tuple[FloatArray, FloatArray]:
        """(k, 3) sample points and their (k, 3, 7) Jacobians, robot base frame."""
        return self._points_at(state, self.sample_fractions)

    def row_points(self, state: CoupledState) -> tuple[FloatArray, FloatArray]:
        """The points with rows: the sample points, then the compiled fixture's body point."""
        return self._points_at(state, self.row_fractions(state)[0].tolist())

    def _points_at(
        self, state: CoupledState, fractions: Sequence[float]
    ) -> tuple[FloatArray, FloatArray]:
        P = np.empty((len(fractions), 3))
        J = np.empty((len(fractions), 3, N_Q))
        R = state.T_base_cdmbase[:3, :3]
        rel = R.T @ (state.p_tip - state.p_base)
        dp = R.T @ state.cdm_column[:3]
        for i, f in enumerate(fractions):
            if f == 1.0:
                P[i], J[i] = state.p_tip, state.tip_position_jacobian
                continue
            u, du = _arc_point(float(rel[0]), float(rel[2]), float(dp[0]), float(dp[2]), f)
            P[i] = state.p_base + R[:, 0] * u[0] + R[:, 2] * u[1]
            J[i, :, :N_ARM] = state.linear_jacobian(P[i])
            J[i, :, N_ARM] = R[:, 0] * du[0] + R[:, 2] * du[1]
        return P, J

    def signed_distances(self, state: CoupledState) -> FloatArray:
        """(k,) true signed distance of each sample point to the surface [m] (negative inside)."""
        P, _ = self.sample_points(state)
        return self.mesh._closest_reference((P - self._t) @ self._R)[2]

    def rows(self, ctx: FixtureContext) -> Rows:
        """``ROWS_PER_POINT`` rows a point: the nearest face's, then the wall's groups of faces."""
        st = ctx.state
        fractions = self.row_fractions(st)[0].tolist()
        P, J = self.row_points(st)
        P_cup = (P - self._t) @ self._R
        _, n_cup, s = self.mesh._closest_reference(P_cup)
        n = n_cup @ self._R.T
        per = ROWS_PER_POINT
        G, h = np.zeros((self.n_rows, N_Q)), np.full(self.n_rows, UNUSED_H)
        G[::per] = -np.einsum("ki,kij->kj", n, J)
        h[::per] = s + self.margin_m
        d = ctx.step_bound
        if d is None:
            return Rows(G, h)
        limit = None if self.point_speed_mps is None else self.point_speed_mps * ctx.dt
        for i in range(self.n_row_points):
            b_kin = self._kinematic_bound(st, fractions[i], P[i], d, ctx.cdm_bounds)
            # The point moves at most the largest |J_p dq| over the step box (and at most √3
            # times its step limit, which LesionStepLimits keeps).
            moves = (J[i] * d) @ _CORNERS.T
            move = float(np.sqrt(np.max(np.einsum("ic,ic->c", moves, moves))))
            if limit is not None:
                move = min(move, float(np.sqrt(3.0) * limit))
            h[i * per] += b_kin
            radius = self.margin_m + move + b_kin
            if s[i] >= 0.0 or -s[i] >= radius:
                continue
            need0 = self.margin_m + b_kin
            for r, (g, need) in enumerate(self._wall_groups(P_cup[i], need0, radius, move)):
                G[i * per + r] = (self._R @ g) @ J[i]
                h[i * per + r] = need
        return Rows(G, h)

    def _kinematic_bound(
        self,
        st: CoupledState,
        fraction: float,
        p: FloatArray,
        d: FloatArray,
        cdm_bounds: tuple[float, float],
    ) -> float:
        if fraction == 1.0:
            return tip_bound(st.O, p, d, *cdm_bounds)
        d1, d2 = self._bounds_at(fraction)
        dl = float(d[N_ARM])
        return (
            point_bound(st.O, p, d[:N_ARM]) + dl * d1 * float(d[:N_ARM].sum()) + 0.5 * dl * dl * d2
        )

    def _wall_groups(
        self, p: FloatArray, need0: float, radius: float, move: float
    ) -> list[tuple[FloatArray, float]]:
        """Each wall row's direction (cup frame) and need (module docstring, "Wall rows").

        Every face's nearest point in numpy, then the kernel's rule in plain Python, operation
        for operation. The rule depends only on each face's numbers and slot
        (the BVH's order breaks ties), not on the order the faces are visited in.
        """
        mesh = self.mesh
        F = len(mesh.faces)
        c, feat, d2 = mesh._exact(np.repeat(p[None], F, axis=0), np.arange(F))
        near = np.flatnonzero(d2 < radius * radius)
        dist = np.sqrt(d2[near])
        normal = mesh.face_normals[near]
        geo = mesh._geo  # the plane as the kernel's face table has it: n_f·p - n_f·centroid
        plane = normal[:, 0] * p[0] + normal[:, 1] * p[1] + normal[:, 2] * p[2] - geo.plane[near]
        with np.errstate(divide="ignore", invalid="ignore"):
            g = (p - c[near]) / dist[:, None]
        square = (feat[near] == 0) | (dist <= 1e-12)  # the face's normal, exactly
        g[square] = np.where(plane[square, None] <= 0.0, -1.0, 1.0) * normal[square]
        faces = [
            _Face(need0 - dk, gk, need0 + pk if pk < 0.0 else math.inf, -nk, sk)
            for dk, gk, pk, nk, sk in zip(
                dist.tolist(),
                g,
                plane.tolist(),
                normal,
                np.argsort(mesh.bvh.order)[near].tolist(),
                strict=True,
            )
        ]
        out: list[tuple[FloatArray, float]] = []
        free = list(faces)
        served = {id(f): math.inf for f in faces}  # each face's least cost under the rows so far
        while len(out) < ROWS_PER_POINT and free:
            if out:  # the face the rows so far serve worst
                first = max(free, key=lambda f: (served[id(f)], -f.slot))
            else:  # the nearest face
                first = max(free, key=lambda f: (f.c_a, -f.slot))
            free.remove(first)
            own = first.c_a
            costs = [f.cost(first.g, move) for f in free]
            joined = [t for t in costs if t <= own + GROUP_SLACK * move]
            for f, t in zip(free, costs, strict=True):
                served[id(f)] = min(served[id(f)], t)
            free = [f for f, t in zip(free, costs, strict=True) if t > own + GROUP_SLACK * move]
            out.append((first.g, max([own, *joined])))
        for f in free:  # every row taken: to the one it costs least (ties to the first)
            costs = [f.cost(rep, move) for rep, _ in out]
            r = int(np.argmin(costs))
            out[r] = (out[r][0], max(out[r][1], costs[r]))
        return out


@dataclass(frozen=True, eq=False)
class _Face:
    """A face near the point: its two sufficient rows' needs and directions, and its slot."""

    c_a: float
    g: FloatArray
    c_b: float
    w: FloatArray
    slot: int

    def cost(self, rep: FloatArray, move: float) -> float:
        """The least need of row ``rep`` that keeps this face's distance (either of its rows)."""
        t = _implied(self.c_a, *_angle(self.g, rep), move)
        if self.c_b < math.inf:
            t = min(t, _implied(self.c_b, *_angle(self.w, rep), move))
        return t


def _angle(a: FloatArray, r: FloatArray) -> tuple[float, float, float]:
    """``cos θ``, ``sin θ`` and ``|a - r|`` in the kernel's order of operations."""
    ax, ay, az = (float(v) for v in a)
    rx, ry, rz = (float(v) for v in r)
    cx, cy, cz = ay * rz - az * ry, az * rx - ax * rz, ax * ry - ay * rx
    dx, dy, dz = ax - rx, ay - ry, az - rz
    return (
        (ax * rx + az * rz) + ay * ry,
        math.sqrt((cx * cx + cz * cz) + cy * cy),
        math.sqrt((dx * dx + dz * dz) + dy * dy),
    )


def _implied(c: float, cos_t: float, sin_t: float, chord: float, move: float) -> float:
    """The least ``t`` with ``g_rᵀv ≥ t`` ⇒ ``wᵀv ≥ c`` on ``|v| ≤ move`` (the kernel's)."""
    if c <= -move:
        return -math.inf
    if c <= move * cos_t:
        return c * cos_t + math.sqrt(max(move * move - c * c, 0.0)) * sin_t
    return c + chord * move


def _arc_bounds(cdm: CDMModel, fractions: Sequence[float]) -> list[tuple[float, float]]:
    """Bounds on ``|du/dl|`` and ``|d²u/dl²|`` of the arc point at each fraction (×1.5 a grid's).

    As :attr:`CDMModel.derivative_bounds`: 2000 intervals of the model's valid range, the
    second derivative by differences of the analytic first.
    """
    p = cdm.params
    grid = np.linspace(p.cable_min_m, p.cable_max_m, 2001)
    model = [(cdm.position(float(l)), cdm.derivative(float(l))) for l in grid]
    out = []
    for t in fractions:
        du = np.array([_arc_point(x[0], x[2], d[0], d[2], t)[1] for x, d in model])
        d2 = np.diff(du, axis=0) / (grid[1] - grid[0])
        out.append(
            (
                1.5 * float(np.max(np.linalg.norm(du, axis=1))),
                1.5 * float(np.max(np.linalg.norm(d2, axis=1))),
            )
        )
    return out
