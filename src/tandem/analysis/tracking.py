"""The tracked error, defined once: which tracker samples count, and their distance to the path.

The paper measures "the distance from the CDM marker position to the closest point on the
current path" for every recorded sample. tandem counts a sample for every *new* tracker frame
(a frame number not seen on the previous tick) in which the marker is visible, from the moment the
first waypoint is reached. The simulator's scorer, run logs, the live view and the report all use
these two functions.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tandem.kinematics.jit import NUMBA_AVAILABLE

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Points × segments evaluated at once by :func:`distance_to_polyline`: bounds its memory to a few
#: arrays of 3 × 8 bytes × this (about 12 MB each).
_CHUNK_ELEMENTS = 500_000


def is_tracked_sample(frame: int, previous_frame: int, visible: bool, started: bool) -> bool:
    """Whether one tick's tracker reading is a sample of the tracked error."""
    return started and visible and frame != previous_frame


def tracked_sample_mask(
    frames: NDArray[np.int64], visible: BoolArray, started: BoolArray
) -> BoolArray:
    """Vectorised :func:`is_tracked_sample` over a run's ticks (the first tick's previous is -1)."""
    frames = np.asarray(frames)
    previous = np.empty_like(frames)
    previous[0:1] = -1
    previous[1:] = frames[:-1]
    return np.asarray(started & visible & (frames != previous), dtype=bool)


def distance_to_polyline(
    points: FloatArray, polyline: FloatArray, *, compiled: bool = NUMBA_AVAILABLE
) -> FloatArray:
    """Distance of each of (N, 3) ``points`` to the closest point on a (M, 3) polyline.

    Compiled where numba is installed (:mod:`tandem.analysis.tracking_kernels`, the same
    arithmetic); the numpy reference computes in chunks, so memory stays bounded (linear in N + M)
    whatever the sizes.
    """
    P = np.atleast_2d(np.asarray(points, dtype=np.float64))
    W = np.atleast_2d(np.asarray(polyline, dtype=np.float64))
    if W.shape[0] == 1:
        return np.asarray(np.linalg.norm(P - W[0], axis=1), dtype=np.float64)
    A = W[:-1]
    AB = W[1:] - A
    L2 = np.maximum(np.einsum("ij,ij->i", AB, AB), 1e-30)
    if compiled and P.ndim == 2 and P.shape[1] == 3 == A.shape[1]:
        from tandem.analysis.tracking_kernels import polyline_distances

        out = np.empty(P.shape[0])
        c = np.ascontiguousarray
        polyline_distances(c(P), c(A), c(AB), c(L2), out)
        return out
    out = np.full(P.shape[0], np.inf)
    seg_chunk = max(1, min(A.shape[0], _CHUNK_ELEMENTS))
    pt_chunk = max(1, _CHUNK_ELEMENTS // seg_chunk)
    for s0 in range(0, A.shape[0], seg_chunk):
        a, ab, l2 = A[s0 : s0 + seg_chunk], AB[s0 : s0 + seg_chunk], L2[s0 : s0 + seg_chunk]
        for p0 in range(0, P.shape[0], pt_chunk):
            p = P[p0 : p0 + pt_chunk]
            ap = p[:, None, :] - a[None, :, :]
            t = np.clip(np.einsum("nij,ij->ni", ap, ab) / l2, 0.0, 1.0)
            d = ap - t[..., None] * ab[None, :, :]
            dist = np.sqrt(np.einsum("nij,nij->ni", d, d)).min(axis=1)
            np.minimum(out[p0 : p0 + pt_chunk], dist, out=out[p0 : p0 + pt_chunk])
    return out
