"""The compiled kernel of :func:`~tandem.analysis.tracking.distance_to_polyline`.

It repeats the numpy reference operation for operation, including numpy's order of the three
products in ``einsum``'s dot product on this machine, ``(x₀y₀ + x₂y₂) + x₁y₁`` (as
:mod:`tandem.fixtures.mesh_kernels` does): the distances agree to the last bit here, and to
rounding wherever numpy sums in another order. A NaN point or waypoint gives NaN, as numpy's
``min`` does.

Importing this module imports numba; :mod:`tandem.analysis.tracking` imports it on the first
call, where numba is installed.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from tandem.kinematics.jit import njit

FloatArray = NDArray[np.float64]

__all__ = ["polyline_distances"]


@njit
def polyline_distances(
    P: FloatArray, A: FloatArray, AB: FloatArray, L2: FloatArray, out: FloatArray
) -> None:  # pragma: no cover - compiled
    """``out[i]``: the distance of point ``P[i]`` (N, 3) to the nearest of the segments.

    Segment ``j`` runs from ``A[j]`` (M, 3) along ``AB[j]``; ``L2[j]`` is its squared length
    (at least 1e-30).
    """
    for i in range(P.shape[0]):
        p0, p1, p2 = P[i, 0], P[i, 1], P[i, 2]
        best = math.inf
        for j in range(A.shape[0]):
            a0, a1, a2 = p0 - A[j, 0], p1 - A[j, 1], p2 - A[j, 2]
            b0, b1, b2 = AB[j, 0], AB[j, 1], AB[j, 2]
            t = ((a0 * b0 + a2 * b2) + a1 * b1) / L2[j]
            t = min(max(t, 0.0), 1.0) if t == t else t  # np.clip keeps a NaN
            d0, d1, d2 = a0 - t * b0, a1 - t * b1, a2 - t * b2
            d = np.sqrt((d0 * d0 + d2 * d2) + d1 * d1)
            if d != d:  # np.min: a NaN anywhere is the minimum
                best = d
                break
            if d < best:
                best = d
        out[i] = best
