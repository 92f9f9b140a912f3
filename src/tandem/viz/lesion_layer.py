"""The lesion in the viewer: a translucent wall whose covered part is coloured, grey → green.

viser's simple meshes have one colour each (no vertex colours), so the wall is split into
:data:`BANDS` meshes that share the vertices: a face goes to the band of its mean vertex coverage.
Refreshing the coverage only re-sends the face indices of the bands that changed (the vertices
are sent once, the meshes stay the same nodes in the browser). Measured on a 2-core machine for
a 5,120-face lesion: 0.6 ms of server time per refresh (at most ~60 kB sent), against 1.9 ms to
re-export and re-add a vertex-coloured GLB (``add_mesh_trimesh``), which also makes the browser
parse and rebuild the node each time. Either is fast enough for the live view's 2 refreshes per
second; the bands keep one node per colour and the translucency of ``add_mesh_simple``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem.errors import InvalidInputError

if TYPE_CHECKING:
    import viser

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int32]

BANDS = 5
UNCOVERED_COLOR = (175, 175, 185)
COVERED_COLOR = (30, 185, 75)
#: Colour of an active fixture's mesh (every fixture: the mesh's place says which one it is).
ACTIVE_COLOR = (230, 30, 200)
_OPACITY = (0.3, 0.45, 0.5, 0.55, 0.6)  # the CDM stays visible inside


def check_mesh(vertices: npt.ArrayLike, faces: npt.ArrayLike) -> tuple[FloatArray, IntArray]:
    """Validate a triangle mesh: (V, 3) finite vertices [m], (F ≥ 1, 3) indices below V."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or not v.shape[0]:
        raise InvalidInputError(f"lesion vertices must have shape (V, 3); got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise InvalidInputError("lesion vertices must be finite")
    if float(np.abs(v).max()) > 1.0:
        raise InvalidInputError(
            f"lesion vertices reach {float(np.abs(v).max()):.4g} m from the hole; they must be in "
            "metres (cup frame): did you pass millimetres? Use tandem.units.m_from_mm"
        )
    if f.ndim != 2 or f.shape[1] != 3 or not f.shape[0] or not np.issubdtype(f.dtype, np.integer):
        raise InvalidInputError(f"lesion faces must be integers of shape (F, 3); got {f.shape}")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise InvalidInputError(f"lesion faces index vertices 0-{v.shape[0] - 1}; got {f.max()}")
    return v, f.astype(np.int32)


def band_colors() -> list[tuple[int, int, int]]:
    """The band colours, uncovered (grey) to covered (green)."""
    a, b = np.array(UNCOVERED_COLOR), np.array(COVERED_COLOR)
    return [
        (int(c[0]), int(c[1]), int(c[2]))
        for c in (np.rint(a + (b - a) * i / (BANDS - 1)) for i in range(BANDS))
    ]


class LesionLayer:
    """The lesion's meshes in a viser scene (cup frame, metres)."""

    def __init__(
        self,
        scene: viser.SceneApi,
        vertices_cup_m: npt.ArrayLike,
        faces: npt.ArrayLike,
        *,
        name: str = "/lesion",
    ) -> None:
        self.vertices, self.faces = check_mesh(vertices_cup_m, faces)
        self._colors = band_colors()
        self._active = False
        self._band_of_face = np.zeros(len(self.faces), dtype=np.int64)
        self._handles = [
            scene.add_mesh_simple(
                f"{name}/band{i}",
                self.vertices,
                self.faces if i == 0 else self.faces[:1],
                color=self._colors[i],
                opacity=_OPACITY[i],
                side="double",
                cast_shadow=False,
                receive_shadow=False,
                visible=i == 0,
            )
            for i in range(BANDS)
        ]

    def set_coverage(self, covered: npt.ArrayLike) -> None:
        """Colour the wall by ``covered``: (V,) bool, or float in [0, 1] per vertex (NaN = 0)."""
        c = np.asarray(covered, dtype=np.float64).reshape(-1)
        if c.shape != (len(self.vertices),):
            raise InvalidInputError(
                f"coverage must have one value per lesion vertex ({len(self.vertices)}); "
                f"got shape {np.shape(covered)}"
            )
        c = np.clip(np.nan_to_num(c, nan=0.0), 0.0, 1.0)
        band = np.rint(c[self.faces].mean(axis=1) * (BANDS - 1)).astype(np.int64)
        changed = band != self._band_of_face
        if not changed.any():
            return
        touched = np.union1d(band[changed], self._band_of_face[changed])
        self._band_of_face = band
        for i in touched.tolist():
            handle, faces = self._handles[i], self.faces[band == i]
            if len(faces):
                handle.faces = faces.astype(np.uint32)
            handle.visible = bool(len(faces))

    def covered_fraction(self) -> float:
        """Fraction of the faces drawn in the top (fully covered) band."""
        return float(np.mean(self._band_of_face == BANDS - 1))

    def set_active(self, active: bool) -> None:
        """Show the uncovered wall in :data:`ACTIVE_COLOR` while the lesion fixture is active."""
        if active == self._active:
            return
        self._active = active
        h = self._handles[0]
        h.color = ACTIVE_COLOR if active else self._colors[0]
        h.opacity = 0.4 if active else _OPACITY[0]  # still see the CDM and the force inside

    def remove(self) -> None:
        """Take the lesion out of the scene."""
        for h in self._handles:
            h.remove()
