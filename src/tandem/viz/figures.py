"""Figures as PNG files (matplotlib, headless): Fig. 7 workspace, Fig. 9 paths, lesion coverage.

Everything is drawn in the cup frame, in millimetres.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from tandem.anatomy import Anatomy
from tandem.errors import InvalidInputError
from tandem.kinematics import CDMModel
from tandem.viz.headless import pyplot

FloatArray = NDArray[np.float64]


def _axes3d() -> tuple[Any, Any]:
    plt = pyplot()

    fig = plt.figure(figsize=(7.5, 6.5), dpi=110)
    ax = fig.add_subplot(projection="3d")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z (into the cup) [mm]")
    return fig, ax


def _equal_aspect(ax: Any, points_mm: FloatArray) -> None:
    lo, hi = points_mm.min(axis=0), points_mm.max(axis=0)
    centre, half = (lo + hi) / 2.0, max(float((hi - lo).max()) / 2.0, 1.0)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))


def _ring(ax: Any, radius_mm: float, z_mm: float = 0.0, **kw: Any) -> None:
    t = np.linspace(0, 2 * np.pi, 100)
    ax.plot(radius_mm * np.cos(t), radius_mm * np.sin(t), np.full_like(t, z_mm), **kw)


def workspace_samples(cdm: CDMModel, anatomy: Anatomy, n: int = 2500, seed: int = 0) -> FloatArray:
    """(n, 3) tip positions [m] the CDM reaches within the fixtures (cup frame)."""
    rng = np.random.default_rng(seed)
    lo, hi = anatomy.cable_range_m
    out = np.empty((n, 3))
    for i in range(n):
        tilt = anatomy.theta_tol_rad * np.sqrt(rng.uniform())
        az = rng.uniform(0, 2 * np.pi)
        roll = rng.uniform(0, 2 * np.pi)
        depth = rng.uniform(anatomy.wall_depth_m, anatomy.base_sphere_m)
        px, _, pz = cdm.position(float(rng.uniform(lo, hi)))
        s = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
        e1 = np.cross(s, [0.0, 0.0, 1.0]) if tilt > 1e-9 else np.array([1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(s, e1)
        radial = np.cos(roll) * e1 + np.sin(roll) * e2
        out[i] = depth * s + pz * s + px * radial
    return out


def figure7_workspace(
    path: str | Path,
    *,
    cdm: CDMModel,
    anatomy: Anatomy,
    goal_paths_cup: Sequence[FloatArray] = (),
) -> Path:
    """Fig. 7: RCM sphere, cup-hole ring, axis cone, wall plane and the reachable tip workspace."""
    import matplotlib.pyplot as plt

    fig, ax = _axes3d()
    ws = workspace_samples(cdm, anatomy) * 1e3
    ax.scatter(ws[:, 0], ws[:, 1], ws[:, 2], s=1, c="0.7", alpha=0.35, label="reachable tip")
    r = anatomy.base_sphere_m * 1e3
    u, v = np.mgrid[0 : 2 * np.pi : 30j, 0 : np.pi : 15j]
    ax.plot_wireframe(
        r * np.cos(u) * np.sin(v),
        r * np.sin(u) * np.sin(v),
        r * np.cos(v),
        color="tab:blue",
        linewidth=0.4,
        alpha=0.5,
        label="A: CDM-base sphere",
    )
    _ring(ax, anatomy.hole_diameter_m * 500, color="tab:red", linewidth=2, label="B: cup hole")
    h = 45.0
    cr = h * np.tan(anatomy.theta_tol_rad)
    t = np.linspace(0, 2 * np.pi, 40)
    for k in range(0, 40, 4):
        ax.plot([0, cr * np.cos(t[k])], [0, cr * np.sin(t[k])], [0, h], color="tab:green", lw=0.6)
    _ring(ax, cr, h, color="tab:green", linewidth=1, label="C: axis cone")
    wz = anatomy.wall_depth_m * 1e3
    g = np.linspace(-25, 25, 2)
    X, Y = np.meshgrid(g, g)
    ax.plot_surface(X, Y, np.full_like(X, wz), color="tab:orange", alpha=0.25)
    ax.plot([], [], color="tab:orange", label="D: virtual wall")
    for i, p in enumerate(goal_paths_cup):
        pm = p * 1e3
        ax.plot(pm[:, 0], pm[:, 1], pm[:, 2], lw=2, label=f"goal path {i + 1}")
    ax.set_title("Workspace of the CDM tip with all fixtures (cf. paper Fig. 7)")
    ax.legend(loc="upper left", fontsize=7)
    ax.view_init(elev=20, azim=-60)
    out = Path(path)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out


def figure9_paths(
    path: str | Path,
    *,
    goal_paths_cup: Sequence[tuple[str, FloatArray]],
    traces_cup: Sequence[tuple[str, FloatArray, FloatArray]],
    anatomy: Anatomy,
) -> Path:
    """Fig. 9: goal paths, the cup hole and each trial's tracked trace coloured by its error.

    Args:
        path: PNG file to write.
        goal_paths_cup: (name, (N, 3) waypoints [m]) per path.
        traces_cup: (label, (M, 3) tracked marker positions [m], (M,) errors [m]) per trial.
        anatomy: for the hole ring.

    """
    import matplotlib.pyplot as plt

    fig, ax = _axes3d()
    _ring(ax, anatomy.hole_diameter_m * 500, color="tab:red", linewidth=2, label="cup hole")
    sc = None
    for label, trace, err in traces_cup:
        if trace.size:
            tm = trace[::4] * 1e3
            sc = ax.scatter(
                tm[:, 0],
                tm[:, 1],
                tm[:, 2],
                c=err[::4] * 1e3,
                s=2,
                cmap="viridis",
                vmin=0.0,
                vmax=1.0,
            )
            del label
    for name, wp in goal_paths_cup:
        pm = wp * 1e3
        ax.plot(pm[:, 0], pm[:, 1], pm[:, 2], "k-", lw=1.2)
        ax.scatter(pm[:, 0], pm[:, 1], pm[:, 2], s=6, c="k")
        ax.text(pm[0, 0], pm[0, 1], pm[0, 2], f" {name} start", fontsize=7)
    if sc is not None:
        fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.12, label="tracked error [mm]")
    r = anatomy.hole_diameter_m * 500
    pts = [np.array([[-r, -r, 0.0], [r, r, 0.0]])] + [wp * 1e3 for _, wp in goal_paths_cup]
    _equal_aspect(ax, np.vstack(pts))
    ax.set_title("Goal paths (black) and tracked CDM tip (cf. paper Fig. 9)")
    ax.view_init(elev=35, azim=-50)
    out = Path(path)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out


def figure_lesion_coverage(
    path: str | Path,
    *,
    vertices_cup_m: npt.ArrayLike,
    faces: npt.ArrayLike,
    covered: npt.ArrayLike,
    trace_cup_m: npt.ArrayLike,
    fraction: float | None = None,
) -> Path:
    """The lesion wall coloured by coverage (grey → green) with the tip trace, in 3D.

    Args:
        path: PNG file to write.
        vertices_cup_m: (V, 3) lesion vertices, cup frame [m].
        faces: (F, 3) vertex indices.
        covered: (V,) bool, or float in [0, 1]: how much of each vertex the tip has reached.
        trace_cup_m: (M, 3) tip positions [m] (may be empty).
        fraction: the covered share of the wall's area for the title (default: from
            ``covered``, weighted by the faces' areas).

    Returns:
        ``path``.

    """
    import matplotlib.pyplot as plt
    from matplotlib.colors import LinearSegmentedColormap
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # type: ignore[import-untyped]

    from tandem.viz.lesion_layer import COVERED_COLOR, UNCOVERED_COLOR, check_mesh

    v, f = check_mesh(vertices_cup_m, faces)
    c = np.clip(np.nan_to_num(np.asarray(covered, dtype=np.float64).reshape(-1)), 0.0, 1.0)
    if c.shape != (len(v),):
        raise InvalidInputError(f"covered must have one value per vertex ({len(v)}); got {c.shape}")
    trace = np.asarray(trace_cup_m, dtype=np.float64).reshape(-1, 3) * 1e3
    fig, ax = _axes3d()
    cmap = LinearSegmentedColormap.from_list(
        "coverage", [np.array(UNCOVERED_COLOR) / 255, np.array(COVERED_COLOR) / 255]
    )
    vm = v * 1e3
    face_value = c[f].mean(axis=1)
    poly = Poly3DCollection(vm[f], facecolors=cmap(face_value), edgecolors="none", alpha=0.35)
    ax.add_collection3d(poly)
    if len(trace):
        ax.plot(trace[:, 0], trace[:, 1], trace[:, 2], color="tab:red", lw=1.0, label="tip trace")
        ax.legend(loc="upper left", fontsize=7)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0.0, 100.0))
    fig.colorbar(sm, ax=ax, shrink=0.6, pad=0.12, label="covered [%]")
    tri = vm[f]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    share = 100.0 * (
        float(area @ face_value / max(float(area.sum()), 1e-12)) if fraction is None else fraction
    )
    ax.set_title(f"Lesion wall reached by the tip: {share:.0f} % of its area")
    _equal_aspect(ax, np.vstack([vm, trace]) if len(trace) else vm)
    ax.view_init(elev=25, azim=-55)
    out = Path(path)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out
