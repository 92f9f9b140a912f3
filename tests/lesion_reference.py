"""A frozen copy of the lesion fixture's numpy rows, as they were before they were compiled.

The tests' oracle for :class:`tandem.fixtures.lesion.LesionFixture` (tests/test_lesion.py):
:class:`ReferenceLesionFixture` is the fixture with its numpy ``sample_points``,
``signed_distances`` and ``rows`` (the surface's numpy reference search
:meth:`LesionMesh._closest_reference` underneath), copied unchanged but for those names, and
for one later addition that the compiled rows made too: with ``point_speed_mps`` a point's reach
is capped at √3 times its step limit.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import product
from typing import Any

import numpy as np

from tandem.fixtures.base import FixtureContext, FloatArray, Rows
from tandem.fixtures.curvature import point_bound, tip_bound
from tandem.fixtures.lesion import LesionFixture
from tandem.fixtures.mesh import IntArray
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
        self._ref_bounds = _arc_bounds(kwargs["cdm"], [f for f in self.sample_fractions if f < 1.0])

    def sample_points(self, state: CoupledState) -> tuple[FloatArray, FloatArray]:
        """(k, 3) sample points and their (k, 3, 7) Jacobians, robot base frame."""
        P = np.empty((self.n_points, 3))
        J = np.empty((self.n_points, 3, N_Q))
        R = state.T_base_cdmbase[:3, :3]
        rel = R.T @ (state.p_tip - state.p_base)
        dp = R.T @ state.cdm_column[:3]
        for i, f in enumerate(self.sample_fractions):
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
        """One row per sample point: ``-nᵀ J_p dq ≥ s + margin (+ B)``."""
        st = ctx.state
        P, J = self.sample_points(st)
        P_cup = (P - self._t) @ self._R
        _, n_cup, s, face = self.mesh._nearest_reference(P_cup)
        n = n_cup @ self._R.T
        G = -np.einsum("ki,kij->kj", n, J)
        h = s + self.margin_m
        d = ctx.step_bound
        limit = None if self.point_speed_mps is None else self.point_speed_mps * ctx.dt
        if d is not None:
            b_kin = np.array(
                [
                    self._kinematic_bound(st, i, P[i], d, ctx.cdm_bounds)
                    for i in range(self.n_points)
                ]
            )
            # Each point moves at most the largest |J_p dq| over the step box (and at most
            # √3 times its step limit, which LesionStepLimits keeps), plus B_kin.
            moves = np.einsum("kij,cj->kic", J * d, _CORNERS)
            reach = np.sqrt(np.max(np.einsum("kic,kic->kc", moves, moves), axis=1))
            if limit is not None:
                reach = np.minimum(reach, np.sqrt(3.0) * limit)
            reach += b_kin
            h += b_kin + self._surface_bounds(P_cup, n_cup, s, reach, face)
        return Rows(G, h)

    def _kinematic_bound(
        self,
        st: CoupledState,
        i: int,
        p: FloatArray,
        d: FloatArray,
        cdm_bounds: tuple[float, float],
    ) -> float:
        if self.sample_fractions[i] == 1.0:
            return tip_bound(st.O, p, d, *cdm_bounds)
        d1, d2 = self._ref_bounds[i]
        dl = float(d[N_ARM])
        return (
            point_bound(st.O, p, d[:N_ARM]) + dl * d1 * float(d[:N_ARM].sum()) + 0.5 * dl * dl * d2
        )

    def _surface_bounds(
        self, P: FloatArray, n: FloatArray, s: FloatArray, delta: FloatArray, face: IntArray
    ) -> FloatArray:
        """``B_surf`` (module docstring) of points ``P`` (cup frame) that move at most ``delta``.

        ``face`` (k,): each point's nearest face; the faces of a convex island that holds it
        (the point outside) are left out.
        """
        out = np.zeros(len(s))
        near = np.flatnonzero(-s - delta < self.margin_m)  # the others cannot reach the wall
        if near.size == 0:
            return out
        g = self.mesh._geo
        p, sn, dn, k = P[near], s[near], delta[near], near.size
        fp = g.fn @ np.column_stack([p.T, n[near].T])  # (F, 2k): n_f·p, then n_f·n
        rel = p - g.origin
        sq = g.centroid_sq[:, None] - 2.0 * (g.centroid_rel @ rel.T) + np.sum(rel * rel, axis=1)
        lower = np.sqrt(np.maximum(sq, 0.0)) - g.r[:, None]  # ≤ dist(p, face)
        t1 = (
            fp[:, :k] - g.plane[:, None] - sn + np.sqrt(np.maximum(2.0 - 2.0 * fp[:, k:], 0.0)) * dn
        )
        t2 = 2.0 * dn - lower - sn
        own = np.where(sn < 0.0, g.convex_piece[face[near]], -1)  # (k,)
        left_out = (g.convex_piece[:, None] == own) & (own >= 0)  # (F, k)
        bound = np.where(left_out, -np.inf, np.minimum(t1, t2))
        out[near] = np.maximum(0.0, np.max(bound, axis=0))
        return out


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
