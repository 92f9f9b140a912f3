"""The coverage map: which part of the lesion wall the curette has come close enough to scrape.

A point of the wall counts as covered once the tip's centre has been within ``reach_m`` of it
(the curette's radius plus the depth it scrapes). The wall is sampled uniformly by area (random
points with a fixed seed, about one per ``(reach_m / 8)²`` and at most :data:`MAX_SAMPLES`),
so the covered fraction is an area fraction whatever the mesh's resolution. Each face's
centroid is sampled too, for display only: the per-vertex value shown in the viewer is the
covered share of the samples on the faces around each vertex.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tandem._validate import positive
from tandem.errors import InvalidInputError

FloatArray = NDArray[np.float64]

MAX_SAMPLES = 400_000
"""At most this many random wall samples (besides the centroids), whatever the reach."""


class CoverageMap:
    """Covered wall of a lesion mesh (cup frame [m])."""

    def __init__(
        self, vertices_m: FloatArray, faces: NDArray[np.int_], reach_m: float, *, seed: int = 0
    ) -> None:
        self.vertices_m = np.asarray(vertices_m, dtype=np.float64)
        self.faces = np.asarray(faces)
        self.reach_m = positive("reach_m", reach_m)
        tri = self.vertices_m[self.faces]
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
        total = float(area.sum())
        if not total > 0.0:
            raise InvalidInputError(f"a coverage map needs a wall with area; got {total!r} m²")
        n = int(min(MAX_SAMPLES, max(1.0, np.ceil(total / (self.reach_m / 8.0) ** 2))))
        rng = np.random.default_rng(seed)
        face = rng.choice(len(area), size=n, p=area / total)
        u, v = rng.random(n), rng.random(n)
        flip = u + v > 1.0
        u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
        random_points = tri[face, 0] + u[:, None] * e1[face] + v[:, None] * e2[face]
        centroids = tri.mean(axis=1)
        self.samples_m = np.vstack([centroids, random_points])
        self._face = np.concatenate([np.arange(len(area)), face])
        # The area fraction counts the random samples only (equal weights); the centroids
        # (weight 0) make sure every face has a sample for the per-vertex display.
        self._weights = np.concatenate([np.zeros(len(area)), np.full(n, 1.0 / n)])
        self._per_face = np.bincount(self._face, minlength=len(area)).astype(np.float64)
        self._area = area
        self._samples_covered = np.zeros(len(self.samples_m), dtype=bool)
        from scipy.spatial import cKDTree  # on first use (SciPy start-up cost)

        self._tree = cKDTree(self.samples_m)

    def update(self, tip_cup_m: FloatArray) -> None:
        """The tip was here: mark the wall within reach."""
        if np.all(np.isfinite(tip_cup_m)):
            idx = self._tree.query_ball_point(tip_cup_m, self.reach_m)
            if idx:
                self._samples_covered[idx] = True

    @property
    def fraction(self) -> float:
        """The covered share of the wall's area, 0..1."""
        return self.fraction_of(self._samples_covered)

    @property
    def covered(self) -> FloatArray:
        """(V,) the covered share of the wall around each vertex, 0..1 (for display)."""
        return self.vertex_share(self._samples_covered)

    def fraction_of(self, samples_covered: NDArray[np.bool_]) -> float:
        """The area share of a (S,) mask over :attr:`samples_m`."""
        return float(self._weights[samples_covered].sum())

    def vertex_share(self, samples_covered: NDArray[np.bool_]) -> FloatArray:
        """(V,) the share of the faces around each vertex that a (S,) sample mask covers."""
        hits = np.bincount(
            self._face, weights=samples_covered.astype(np.float64), minlength=len(self._area)
        )
        face_share = hits / self._per_face
        num = np.zeros(len(self.vertices_m))
        den = np.zeros(len(self.vertices_m))
        for k in range(3):
            np.add.at(num, self.faces[:, k], face_share * self._area)
            np.add.at(den, self.faces[:, k], self._area)
        return num / np.maximum(den, 1e-30)

    def first_reached(self, tips_cup_m: FloatArray) -> NDArray[np.int64]:
        """(S,) the first of the (N, 3) tip positions within reach of each sample (N: never).

        Replays a recorded run: ``vertex_share(first <= k)`` is the coverage after tick ``k``.
        """
        tips = np.asarray(tips_cup_m, dtype=np.float64).reshape(-1, 3)
        first = np.full(len(self.samples_m), len(tips), dtype=np.int64)
        seen = np.flatnonzero(np.all(np.isfinite(tips), axis=1))
        near = self._tree.query_ball_point(tips[seen], self.reach_m) if seen.size else []
        for k, idx in zip(seen[::-1], near[::-1], strict=True):
            first[idx] = k  # backwards: the earliest tick is written last
        return first
