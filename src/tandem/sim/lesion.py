"""A synthetic lesion for demos and tests: an irregular closed blob behind the screw hole.

Every number here is an assumption of the simulator (cup frame, metres):

* **Body**: an ellipsoid of semi-axes 17 × 17 × 19 mm centred 25 mm deep on the entry axis, its
  radius (seen from the blob's centre) perturbed by ``n_bumps`` smooth Gaussian bumps on the
  sphere of directions (random centres, angular width 0.45 rad, amplitudes uniform in
  ±``bump``, summed and softly clipped to ±``bump``; default 15 %).
* **Reach envelope** (not perturbed, so that every seed keeps it): an ellipsoid of semi-axes
  18.5 × 18.5 × 16 mm centred 29 mm deep, which holds the stand-in CDM's tip at the home pose
  (cable 0-2 mm) and at the paper paths' starts, and a neck of semi-axes 6 × 6 × 13.5 mm centred
  16 mm deep, which reaches 2.5 mm past the hole and holds the CDM near its base. The CDM's whole
  length is then about 2 mm or more inside at those poses, whatever the seed.
* The three are joined by a smooth maximum of their radial functions (log-sum-exp over 1 mm)
  about one centre 24 mm deep: the blob is star-shaped about it, so the icosphere's
  triangulation, moved radially, stays closed, manifold and outward-wound.

The result is about 37 mm across and spans 2.5-46 mm in depth: larger than a typical lesion,
because it must hold the 35 mm CDM, base to tip, at the start poses. The tip reaches its walls
by bending (cable 3 mm and more) and by moving the shaft along the entry axis.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tandem.errors import InvalidInputError
from tandem.fixtures.lesion import LesionMesh

FloatArray = NDArray[np.float64]

#: The blob's centre (cup frame [m]); every part below contains it.
CENTRE_M = np.array([0.0, 0.0, 0.024])
#: (centre [m], semi-axes [m]) of the perturbed body and the unperturbed envelope.
BODY = (np.array([0.0, 0.0, 0.025]), np.array([0.017, 0.017, 0.019]))
ENVELOPE = (
    (np.array([0.0, 0.0, 0.029]), np.array([0.0185, 0.0185, 0.016])),
    (np.array([0.0, 0.0, 0.016]), np.array([0.006, 0.006, 0.0135])),
)
BUMP_WIDTH_RAD = 0.45
SMOOTHING_M = 0.001


def _radial(u: FloatArray, centre: FloatArray, semi: FloatArray) -> FloatArray:
    """Distance from ``CENTRE_M`` along unit rows ``u`` to an ellipsoid's surface."""
    a = u / semi
    b = (CENTRE_M - centre) / semi
    qa, qb, qc = np.sum(a * a, axis=1), 2.0 * (a @ b), float(b @ b) - 1.0
    return np.asarray((-qb + np.sqrt(qb * qb - 4.0 * qa * qc)) / (2.0 * qa), dtype=np.float64)


def synthetic_lesion(
    seed: int = 0, *, subdivisions: int = 4, n_bumps: int = 8, bump: float = 0.15
) -> LesionMesh:
    """The synthetic lesion of ``seed`` (module docstring).

    Args:
        seed: random bumps.
        subdivisions: icosphere subdivisions (3: 1,280 faces; 4: 5,120).
        n_bumps: number of Gaussian bumps on the body.
        bump: the bumps' largest relative change of radius.

    """
    import trimesh

    if not 1 <= subdivisions <= 6 or not 0.0 <= bump < 0.5 or n_bumps < 0:
        raise InvalidInputError(
            f"synthetic lesion: subdivisions must be 1-6, bump in [0, 0.5), n_bumps >= 0; got "
            f"{subdivisions!r}, {bump!r}, {n_bumps!r}"
        )
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    u = np.asarray(sphere.vertices, dtype=np.float64)
    u /= np.linalg.norm(u, axis=1)[:, None]
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n_bumps, 3))
    centres /= np.linalg.norm(centres, axis=1)[:, None]
    amplitude = rng.uniform(-bump, bump, size=n_bumps)
    raw = np.exp(-(1.0 - u @ centres.T) / BUMP_WIDTH_RAD**2) @ amplitude
    scale = 1.0 + (bump * np.tanh(raw / bump) if bump > 0.0 else 0.0)
    radii = [_radial(u, *BODY) * scale] + [_radial(u, c, a) for c, a in ENVELOPE]
    stack = np.stack(radii) / SMOOTHING_M
    top = stack.max(axis=0)
    r = SMOOTHING_M * (top + np.log(np.sum(np.exp(stack - top), axis=0)))
    return LesionMesh(CENTRE_M + u * r[:, None], np.asarray(sphere.faces, dtype=np.int64))


def write_synthetic_lesion(
    path: str | Path, seed: int = 0, *, subdivisions: int = 4, n_bumps: int = 8, bump: float = 0.15
) -> Path:
    """Write :func:`synthetic_lesion` to ``path`` (STL, PLY or OBJ) in millimetres; return it."""
    mesh = synthetic_lesion(seed, subdivisions=subdivisions, n_bumps=n_bumps, bump=bump)
    p = Path(path)
    mesh.save(p)
    return p
