"""Distances used to score a run."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def distance_to_polyline(points: FloatArray, polyline: FloatArray) -> FloatArray:
    """Distance of each of (N, 3) ``points`` to the closest point on a (M, 3) polyline."""
    P = np.atleast_2d(points)
    A = polyline[:-1]
    AB = polyline[1:] - A
    L2 = np.maximum(np.einsum("ij,ij->i", AB, AB), 1e-30)
    AP = P[:, None, :] - A[None, :, :]
    t = np.clip(np.einsum("nij,ij->ni", AP, AB) / L2, 0.0, 1.0)
    closest = A[None, :, :] + t[..., None] * AB[None, :, :]
    d = np.linalg.norm(P[:, None, :] - closest, axis=2)
    return np.asarray(d.min(axis=1), dtype=np.float64)
