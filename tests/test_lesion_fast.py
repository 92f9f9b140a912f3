"""The compiled lesion search and rows against their numpy references (tests/lesion_reference.py)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from conftest import rough_sphere, with_island
from lesion_reference import ReferenceLesionFixture
from tandem.errors import InvalidInputError
from tandem.fixtures import FixtureContext, LesionFixture, LesionMesh
from tandem.fixtures.lesion import BODY_ROW_POINTS, ROWS_PER_POINT
from tandem.kinematics.coupled import N_Q
from tandem.sim.lesion import synthetic_lesion

TOL = 1e-12


def probe_points(mesh: LesionMesh, n: int, seed: int) -> dict[str, np.ndarray]:
    """Points of every kind the search must get right, ``n`` of each."""
    rng = np.random.default_rng(seed)
    V, F = mesh.vertices_m, mesh.faces
    centre = V.mean(axis=0)
    tri = V[F[rng.integers(len(F), size=n)]]
    on_face = np.einsum("ni,nij->nj", rng.dirichlet([1.0, 1.0, 1.0], size=n), tri)
    t = rng.uniform(size=(n, 1))
    on_edge = t * tri[:, 0] + (1.0 - t) * tri[:, 1]
    vertex = V[rng.integers(len(V), size=n)]
    return {
        "spread": centre + rng.normal(scale=0.015, size=(n, 3)),
        "near vertices": vertex + rng.normal(scale=2e-4, size=(n, 3)),
        "on vertices": vertex,
        "on faces": on_face,
        "near faces": on_face + rng.normal(scale=1e-6, size=(n, 3)),
        "near edges": on_edge + rng.normal(scale=1e-6, size=(n, 3)),
        "on edges": on_edge,
        "deep inside": centre + rng.normal(scale=0.002, size=(n, 3)),
        "far away": centre + rng.normal(scale=0.5, size=(n, 3)),
    }


def sphere(radius_mm: float = 10.0, subdivisions: int = 3) -> LesionMesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius_mm)
    return LesionMesh(np.asarray(s.vertices) * 1e-3, np.asarray(s.faces))


def box() -> LesionMesh:
    b = trimesh.creation.box(extents=(10.0, 12.0, 14.0))  # 12 faces: the root is split once
    return LesionMesh(np.asarray(b.vertices) * 1e-3, np.asarray(b.faces))


MESHES = {
    "seed 0": lambda: synthetic_lesion(0),
    "seed 1": lambda: synthetic_lesion(1),
    "seed 7": lambda: synthetic_lesion(7),
    "coarse": lambda: synthetic_lesion(0, subdivisions=3),
    "very coarse": lambda: synthetic_lesion(3, subdivisions=1),
    "sphere": sphere,  # every deep point nearly equidistant from the whole wall
    "box": box,  # flat walls, right-angled edges and corners
    "wound inwards": lambda: LesionMesh(
        synthetic_lesion(2).vertices_m, synthetic_lesion(2).faces[:, ::-1]
    ),
    "convex island": lambda: with_island(synthetic_lesion(0)),
}


@pytest.mark.parametrize("name", list(MESHES))
def test_closest_equals_the_numpy_reference(name):
    """Points, normals and signed distances equal the reference's to 1e-12, for every kind.

    One exception, which only a symmetric mesh shows: a point on an edge (within 1e-19 m) whose
    two faces tie exactly, in distance and in centroid distance. Its normal is then either
    face's, or the edge's, depending on the order the faces are met (the reference's KD-tree
    order among equal distances); both are outward unit normals at the point.
    """
    mesh = MESHES[name]()
    for kind, P in probe_points(mesh, 400, seed=len(name)).items():
        c, n, s = mesh.closest(P)
        cr, nr, sr = mesh._closest_reference(P)
        assert c.shape == cr.shape and n.shape == nr.shape and s.shape == sr.shape
        assert np.abs(c - cr).max() <= TOL, kind
        assert np.abs(s - sr).max() <= TOL, kind
        tie = np.abs(n - nr).max(axis=1) > TOL
        assert np.all(np.abs(sr[tie]) < 1e-15), kind  # only on the surface itself
        assert np.mean(tie) <= (0.02 if name == "sphere" and kind == "on edges" else 0.0), kind
        assert np.all(np.einsum("ij,ij->i", n[tie], nr[tie]) > 0.5), kind
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0), kind
        assert np.array_equal(s < 0.0, sr < 0.0), kind
        assert np.array_equal(mesh.contains(P), sr < 0.0), kind


def test_the_hierarchy_bounds_every_face_once(mesh_seed0):
    """Each face sits in exactly one leaf, inside the boxes and slabs of that leaf and its parents."""
    bvh = mesh_seed0.bvh
    _, nodes, first, count, _ = bvh.tables
    assert np.array_equal(np.sort(bvh.order), np.arange(len(mesh_seed0.faces)))
    tri = mesh_seed0.vertices_m[mesh_seed0.faces[bvh.order]]  # (F, 3, 3), leaf order
    parent = {int(first[i]) + j: i for i in np.flatnonzero(count == 0) for j in (0, 1)}
    for leaf in np.flatnonzero(count > 0):
        pts = tri[first[leaf] : first[leaf] + count[leaf]].reshape(-1, 3)
        node = int(leaf)
        while True:
            row = nodes[node]
            assert np.all(pts >= row[:3]) and np.all(pts <= row[3:6])
            t = pts @ row[6:9]
            assert np.all(t >= row[9]) and np.all(t <= row[10])
            if node == 0:
                break
            node = parent[node]
    assert count.sum() == len(mesh_seed0.faces)


@pytest.fixture(scope="module")
def mesh_seed0() -> LesionMesh:
    return synthetic_lesion(0)


def test_closest_takes_any_point_shape_and_refuses_non_finite_points(mesh_seed0):
    """One (3,) point, an empty (0, 3) set, integers; NaN and inf are refused by name."""
    c, n, s = mesh_seed0.closest([0.0, 0.0, 0.02])
    assert c.shape == (1, 3) and n.shape == (1, 3) and s.shape == (1,) and s[0] < 0.0
    c, n, s = mesh_seed0.closest(np.zeros((0, 3)))
    assert c.shape == (0, 3) and n.shape == (0, 3) and s.shape == (0,)
    assert mesh_seed0.closest([[0, 0, 1]])[2][0] > 0.9  # integers, a metre away
    for bad in ([np.nan, 0.0, 0.02], [[0.0, 0.0, 0.02], [np.inf, 0.0, 0.0]]):
        with pytest.raises(InvalidInputError, match="points: not finite"):
            mesh_seed0.closest(bad)


def _states(kin, scene, n: int, seed: int, spread: float):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q = np.array(scene.q_home)
        q[:6] += rng.normal(scale=spread, size=6)
        q[6] = rng.uniform(0.0, 0.005)
        d = np.full(N_Q, rng.uniform(0.0005, 0.02))
        d[6] = rng.uniform(1e-5, 5e-4)
        yield kin.state(q), d


@pytest.mark.parametrize(
    ("kind", "seed", "fractions", "point_speed"),
    [
        ("synthetic", 0, (0.5, 0.75, 1.0), None),
        ("synthetic", 1, (0.25, 1.0), None),
        ("synthetic", 7, (0.1, 0.4, 0.6, 0.9, 1.0), None),
        ("synthetic", 0, (0.5, 0.75, 1.0), 0.008),
        ("synthetic", 3, (0.3, 1.0), 0.05),
        ("island", 0, (0.5, 0.75, 1.0), None),
        ("island", 0, (0.5, 1.0), 0.05),
        ("rough", 0, (0.5, 1.0), 0.008),
        ("rough", 1, (0.5, 1.0), None),
    ],
)
def test_rows_and_sample_points_equal_the_numpy_reference(
    kin, scene, kind, seed, fractions, point_speed
):
    """The compiled rows equal the numpy ones, with and without a step bound, near the wall too.

    Poses spread around home with step bounds up to 0.02 rad: many points get wall rows (faces
    within reach), often more than one, which the reference is checked to compute. With a point
    speed the reach the step limits allow (√3 of 0.064 or 0.4 mm a tick) is below the step box's
    for most states, and the margin is set for each state so that the tip is within reach of the
    wall. The lesion with an island has points between two walls; the rough one, faces that
    face every way.
    """
    rng = np.random.default_rng(seed)
    mesh = {
        "synthetic": synthetic_lesion,
        "island": lambda k: with_island(synthetic_lesion(k)),
    }.get(kind, rough_sphere)(seed)
    options = {"cdm": kin.cdm, "sample_fractions": fractions, "point_speed_mps": point_speed}
    fast = LesionFixture(mesh, scene.T_base_cup, **options)
    ref = ReferenceLesionFixture(mesh, scene.T_base_cup, **options)
    rows = ROWS_PER_POINT * (len(fractions) + BODY_ROW_POINTS)  # and the body's nearest the wall
    used = []
    # (without step limits many faces are in reach: the reference's Python loop over them is slow)
    for st, d in _states(kin, scene, 120 if point_speed else 40, seed, spread=0.02):
        tip = fast.signed_distances(st)[-1]
        if point_speed is not None and tip < 0.0:  # the tip within the step limit's reach
            fast.margin_m = ref.margin_m = max(0.0, -tip - rng.uniform(0.0, 0.5e-3))
        for points in ("sample_points", "row_points"):
            P, J = getattr(fast, points)(st)
            Pr, Jr = getattr(ref, points)(st)
            assert np.abs(P - Pr).max() <= TOL and np.abs(J - Jr).max() <= TOL
        assert np.abs(fast.signed_distances(st) - ref.signed_distances(st)).max() <= TOL
        for bound in (None, d):
            ctx = FixtureContext(st, 0.008, np.zeros(N_Q), bound)
            G, h = fast.rows(ctx)
            Gr, hr = ref.rows(ctx)
            assert G.shape == Gr.shape == (rows, N_Q) and h.shape == hr.shape
            assert np.abs(G - Gr).max() <= TOL and np.abs(h - hr).max() <= TOL
            if bound is not None:  # each point's rows in use (a zero row is unused)
                used.append(np.any(G != 0.0, axis=1).reshape(-1, ROWS_PER_POINT).sum(axis=1))
    n_used = np.concatenate(used)
    # Points deep inside (their first row only), and points with two or more wall rows.
    # Points with one row (deep inside, or a wall one row serves) and with more.
    assert np.mean(n_used == 1) > 0.05 and np.all(n_used >= 1), np.bincount(n_used)
    if point_speed is None:
        assert np.mean(n_used >= 2) > 0.2, np.bincount(n_used)
    elif kind != "synthetic":
        assert np.sum(n_used >= 2) >= 2, np.bincount(n_used)


def test_a_mesh_put_on_the_fixture_later_gets_rows_of_its_own(kin, scene):
    """The wall rows' room for every face is made again for a mesh of more faces."""
    small, large = synthetic_lesion(0, subdivisions=3), rough_sphere(2)
    fixture = LesionFixture(small, scene.T_base_cup, cdm=kin.cdm, point_speed_mps=0.05)
    st, d = next(_states(kin, scene, 1, 4, spread=0.0))
    ctx = FixtureContext(st, 0.008, np.zeros(N_Q), d)
    fixture.rows(ctx)
    fixture.mesh = large
    fresh = LesionFixture(large, scene.T_base_cup, cdm=kin.cdm, point_speed_mps=0.05)
    G, h = fixture.rows(ctx)
    Gf, hf = fresh.rows(ctx)
    assert np.array_equal(G, Gf) and np.array_equal(h, hf)
    # (the kernel writes one entry a face within reach, unchecked: the room must hold them all)
    assert fixture._room is not None and len(fixture._room[0]) == len(large.faces) > len(
        small.faces
    )
