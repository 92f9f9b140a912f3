"""Which tip positions behind the cup the CDM can reach under the paper's fixtures (Fig. 7).

The shaft passes through ``p_RCM``, tilted by ``t`` (at most ``θ_tol``) from the entry axis; the
CDM base is ``d`` along the shaft, past the wall (a plane ⟂ the entry axis: ``d cos t ≥
wall_depth``) and within the base sphere (``d ≤ base_sphere``); any roll; any cable length in the
operating range. For a target ``P`` (cup frame) and a shaft direction ``s``, the bend must give
the radial distance ``ρ = |P - (P·s) s| = p_x(l)`` and the depth ``P·s = d + p_z(l)``. By symmetry
the best ``s`` lies in the plane of the entry axis and ``P``, so one signed tilt is searched.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tandem.anatomy import Anatomy
from tandem.errors import InvalidInputError
from tandem.kinematics import CDMModel

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Reach:
    """Per target: how far outside the workspace it is [m] (0 = reachable) and a witness pose."""

    violation_m: FloatArray
    tilt_rad: FloatArray
    cable_m: FloatArray
    depth_m: FloatArray

    FIELDS = ("violation_m", "tilt_rad", "cable_m", "depth_m")

    @property
    def reachable(self) -> NDArray[np.bool_]:
        """Targets inside the workspace."""
        return np.asarray(self.violation_m <= 1e-6)


#: Points evaluated at once (bounds the memory of a long path's check to tens of MB).
_CHUNK = 2000

#: The witness pose keeps its CDM base this far inside the wall and the base sphere where it can
#: (a start pose on the boundary would leave no room for the truth's deviation from the model).
PREFERRED_MARGIN_M = 1e-4


def reach(points_cup: FloatArray, cdm: CDMModel, anatomy: Anatomy, n_tilt: int = 241) -> Reach:
    """Evaluate reachability of (N, 3) cup-frame points [m].

    Past about 134° of bend the tip's radial reach ``p_x`` shrinks again, so a radial distance
    has up to two cable lengths: the table of the model over the cable range is split where
    ``p_x`` peaks, each monotone branch is inverted, and the better of the two is kept (by the
    same order as the tilts within a branch: least violation, then room, then least tilt).
    """
    P = np.atleast_2d(np.asarray(points_cup, dtype=np.float64))
    lo, hi = anatomy.cable_range_m
    table_l = np.linspace(lo, hi, 401)
    table = np.array([cdm.position(float(l)) for l in table_l])
    px_t, pz_t = table[:, 0], table[:, 2]
    peak = int(np.argmax(px_t))
    branches = [(table_l[: peak + 1], px_t[: peak + 1], pz_t[: peak + 1])]
    if peak < len(table_l) - 1:  # the folded branch, with p_x reversed to increase
        branches.append((table_l[peak:][::-1], px_t[peak:][::-1], pz_t[peak:][::-1]))
    for bl, bx, _ in branches:
        if len(bl) > 1 and np.any(np.diff(bx) <= 0):
            raise InvalidInputError(
                "the CDM model's bend (p_x) must grow with the cable up to one peak over the "
                f"operating range {lo * 1e3:g}-{hi * 1e3:g} mm; this model's does not"
            )
    out = []
    for i in range(0, P.shape[0], _CHUNK):
        chunk = P[i : i + _CHUNK]
        best: tuple[Reach, FloatArray] | None = None
        for bl, bx, bz in branches:
            if len(bl) < 2:
                continue
            r, score = _reach(chunk, bl, bx, bz, anatomy, n_tilt)
            if best is None:
                best = r, score
            else:
                take = score < best[1]
                best = (
                    Reach(
                        *(np.where(take, getattr(r, f), getattr(best[0], f)) for f in Reach.FIELDS)
                    ),
                    np.where(take, score, best[1]),
                )
        assert best is not None
        out.append(best[0])
    if not out:
        return Reach(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))
    return Reach(*(np.concatenate([getattr(p, f) for p in out]) for f in Reach.FIELDS))


def _reach(
    P: FloatArray,
    table_l: FloatArray,
    px_t: FloatArray,
    pz_t: FloatArray,
    anatomy: Anatomy,
    n_tilt: int,
) -> tuple[Reach, FloatArray]:
    """One branch's best tilt per point, and its score (lower is better; see below)."""
    r = np.hypot(P[:, 0], P[:, 1])
    tilts = np.linspace(-anatomy.theta_tol_rad, anatomy.theta_tol_rad, n_tilt)
    # s in the plane of z and P: s = (sin t cos φ, sin t sin φ, cos t)
    st, ct = np.sin(tilts)[None, :], np.cos(tilts)[None, :]
    axial = r[:, None] * st + P[:, 2:3] * ct
    rho = np.abs(r[:, None] * ct - P[:, 2:3] * st)
    cable = np.interp(rho, px_t, table_l)
    pz = np.interp(rho, px_t, pz_t)  # p_x increases along each branch (l may not)
    depth = axial - pz
    wall = anatomy.wall_depth_m - depth * ct  # the wall is a plane ⟂ the entry axis
    sphere = depth - anatomy.base_sphere_m
    viol = np.maximum.reduce(
        [np.zeros_like(depth), wall, sphere, rho - px_t.max(), px_t.min() - rho]
    )
    # The least violating tilt; among the feasible ones, those whose CDM base keeps
    # PREFERRED_MARGIN_M from the wall and the base sphere first, then the one closest to the
    # entry axis (|tilt| < 1 rad orders within each class).
    tight = np.maximum(wall, sphere) > -PREFERRED_MARGIN_M
    score = np.where(viol > 0.0, 1e3 + viol * 1e6, 10.0 * tight) + np.abs(tilts)[None, :]
    best = np.argmin(score, axis=1)
    idx = np.arange(P.shape[0])
    witness = Reach(
        violation_m=viol[idx, best],
        tilt_rad=tilts[best],
        cable_m=cable[idx, best],
        depth_m=depth[idx, best],
    )
    return witness, score[idx, best]
