"""The lesion surface (loading, checks, closest points) and the lesion fixture (rows, closed loop)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from conftest import ISLAND_CENTRE_M, ISLAND_RADIUS_M, rough_sphere, with_island
from lesion_reference import ReferenceLesionFixture
from tandem.control import Controller, ControllerSettings, Status, paper_fixtures
from tandem.errors import InvalidInputError
from tandem.fixtures import FixtureContext, Hardness, LesionFixture, LesionMesh
from tandem.fixtures.lesion import BODY_ROW_POINTS, BODY_SPACING_M, ROWS_PER_POINT
from tandem.fixtures.lesion_kernels import UNUSED_H
from tandem.fixtures.mesh import LesionPiecesWarning
from tandem.kinematics.coupled import N_Q
from tandem.kinematics.transforms import invert, make_transform, rot_z
from tandem.sim.experiment import start_configuration
from tandem.sim.lesion import synthetic_lesion, write_synthetic_lesion
from tandem.sim.paths import paper_path

SLACK = 1e-9  # the true signed distance may exceed -margin by this after a step


@pytest.fixture(scope="module")
def mesh() -> LesionMesh:
    return synthetic_lesion(0)


@pytest.fixture(scope="module")
def coarse() -> LesionMesh:
    """1,280 faces: enough for the oracles, which visit every face."""
    return synthetic_lesion(0, subdivisions=3)


@pytest.fixture(scope="module")
def lesion(mesh, kin, scene) -> LesionFixture:
    return LesionFixture(mesh, scene.T_base_cup, cdm=kin.cdm)


@pytest.fixture(scope="module", params=[None, 0.05], ids=["no-step-limit", "step-limited"])
def guarded(request, mesh, kin, scene) -> LesionFixture:
    """The fixture as is, and with its sample points' step limits (0.4 mm a tick)."""
    return LesionFixture(mesh, scene.T_base_cup, cdm=kin.cdm, point_speed_mps=request.param)


@pytest.fixture(
    scope="module",
    params=[0.0, 0.3],
    ids=["ball", "dented"],
)
def guarded_island(request, mesh, kin, scene) -> LesionFixture:
    """The fixture in the lesion with an island 3.5 mm from the tip at home (1 mm of cable).

    The island a ball, or a ball with a dent (not convex); with step limits (0.4 mm a tick).
    Without them a tick's reach, about 5 mm, takes in the island and the cavity's wall beyond it
    at once, and the rows ask more than any step gives: the tip is held still there.
    """
    island = with_island(mesh, dent=request.param)
    return LesionFixture(island, scene.T_base_cup, cdm=kin.cdm, point_speed_mps=0.05)


def home(scene, cable=0.002):
    q = np.array(scene.q_home)
    q[6] = cable
    return q


def sphere_mm(radius_mm=10.0, centre_mm=(0.0, 0.0, 0.0), subdivisions=2) -> trimesh.Trimesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius_mm)
    s.apply_translation(centre_mm)
    return s


def write(path, vertices, faces):
    trimesh.Trimesh(vertices, faces, process=False).export(str(path))
    return path


# -- independent oracles --------------------------------------------------------------------------
def brute_distance(mesh: LesionMesh, p: np.ndarray) -> float:
    """Unsigned distance by projection onto each face's plane, else onto its three edges."""
    tri = mesh.vertices_m[mesh.faces]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1)[:, None]
    q = p - np.einsum("ij,ij->i", p - a, n)[:, None] * n
    inside = np.ones(len(tri), dtype=bool)
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(v - u, q - u), n) >= 0.0
    best = np.where(inside, np.linalg.norm(p - q, axis=1), np.inf)
    for u, v in ((a, b), (b, c), (c, a)):
        e = v - u
        t = np.clip(np.einsum("ij,ij->i", p - u, e) / np.einsum("ij,ij->i", e, e), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(p - (u + t[:, None] * e), axis=1))
    return float(best.min())


def winding_number(mesh: LesionMesh, p: np.ndarray) -> float:
    """Generalised winding number (1 inside a closed outward surface, 0 outside)."""
    r = mesh.vertices_m[mesh.faces] - p
    la = np.linalg.norm(r, axis=2)
    A, B, C = r[:, 0], r[:, 1], r[:, 2]
    num = np.einsum("ij,ij->i", A, np.cross(B, C))
    den = (
        la[:, 0] * la[:, 1] * la[:, 2]
        + np.einsum("ij,ij->i", A, B) * la[:, 2]
        + np.einsum("ij,ij->i", B, C) * la[:, 0]
        + np.einsum("ij,ij->i", C, A) * la[:, 1]
    )
    return float(np.sum(2.0 * np.arctan2(num, den)) / (4.0 * np.pi))


def random_points(mesh: LesionMesh, n: int, seed: int) -> np.ndarray:
    """Points inside, outside and within 0.2 mm of the surface."""
    rng = np.random.default_rng(seed)
    centre = mesh.vertices_m.mean(axis=0)
    spread = centre + rng.normal(scale=0.015, size=(n, 3))
    v = mesh.vertices_m[rng.integers(len(mesh.vertices_m), size=n)]
    near = v + rng.normal(scale=2e-4, size=(n, 3))
    return np.vstack([spread, near])


# -- the surface ----------------------------------------------------------------------------------
def test_closest_matches_brute_force_and_the_winding_number(coarse):
    """Distances equal a brute-force oracle; the sign agrees with the winding number; n is ∇s."""
    mesh = coarse
    P = random_points(mesh, 150, seed=1)
    c, n, s = mesh.closest(P)
    brute = np.array([brute_distance(mesh, p) for p in P])
    assert np.abs(np.abs(s) - brute).max() < 1e-12
    wn = np.array([winding_number(mesh, p) for p in P])
    assert np.all((wn > 0.5) == (s < 0.0))
    assert 0.2 < np.mean(s < 0.0) < 0.8  # both sides were tried
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.allclose(np.einsum("ij,ij->i", n, P - c), s, atol=1e-15)
    assert np.array_equal(mesh.contains(P), s < 0.0)
    # The gradient: a small step along n changes s by the step.
    h = 1e-7
    deep = np.abs(s) > 1e-5
    assert np.allclose(mesh.closest(P[deep] + h * n[deep])[2] - s[deep], h, atol=1e-12)


def test_closest_agrees_with_trimesh(mesh):
    """Trimesh's own closest point and containment (they need rtree) say the same.

    Trimesh's candidate search sometimes misses the nearest face (its point is then a farther
    surface point; the brute-force test above shows ours is the nearest): never nearer than ours.
    """
    pytest.importorskip("rtree")
    tm = trimesh.Trimesh(mesh.vertices_m, mesh.faces, process=False)
    P = random_points(mesh, 100, seed=2)
    tm_points, dist, _ = trimesh.proximity.closest_point(tm, P)
    _, _, s = mesh.closest(P)
    assert np.all(np.abs(s) <= dist + 1e-12)
    assert np.mean(np.isclose(np.abs(s), dist, rtol=0.0, atol=1e-12)) > 0.8
    assert np.all(np.abs(mesh.closest(tm_points)[2]) < 1e-12)  # trimesh's points are on ours
    clear = np.abs(s) > 1e-6  # ray tests are unreliable on the surface itself
    assert np.array_equal(tm.contains(P[clear]), mesh.contains(P[clear]))


def test_inverted_winding_is_turned_outward(mesh):
    """A mesh wound inwards (negative volume) is flipped, so inside stays inside."""
    flipped = LesionMesh(mesh.vertices_m, mesh.faces[:, ::-1])
    assert flipped.volume_m3 == pytest.approx(mesh.volume_m3)
    assert flipped.volume_m3 > 0.0
    centre = mesh.vertices_m.mean(axis=0)
    assert flipped.contains([centre])[0]
    assert np.allclose(flipped.face_normals, mesh.face_normals)


@pytest.mark.parametrize("suffix", [".stl", ".ply", ".obj"])
def test_files_round_trip(mesh, tmp_path, suffix):
    """save() writes millimetres; load() reads them back into the same surface."""
    path = tmp_path / f"lesion{suffix}"
    mesh.save(path)
    raw = trimesh.load(str(path), force="mesh")
    assert np.ptp(raw.vertices, axis=0).max() == pytest.approx(
        np.ptp(mesh.vertices_m, axis=0).max() * 1e3, rel=1e-6
    )
    back = LesionMesh.load(path)
    assert len(back.faces) == len(mesh.faces)
    assert back.volume_m3 == pytest.approx(mesh.volume_m3, rel=1e-6)
    P = random_points(mesh, 40, seed=3)
    assert np.allclose(back.closest(P)[2], mesh.closest(P)[2], atol=1e-8)  # STL is float32


def test_write_synthetic_lesion_writes_what_synthetic_lesion_builds(tmp_path, mesh):
    path = write_synthetic_lesion(tmp_path / "blob.stl", seed=0)
    back = LesionMesh.load(path)
    assert back.volume_m3 == pytest.approx(mesh.volume_m3, rel=1e-6)


def test_lps_flip_and_ct_transform_put_a_known_point_where_expected(tmp_path):
    """p_cup = T_cup_file · diag(-1, -1, 1) · p_file, translation in mm; a flip keeps it outward."""
    centre_lps = np.array([10.0, 20.0, 30.0])
    s = sphere_mm(8.0, centre_lps)
    path = write(tmp_path / "ct.stl", s.vertices, s.faces)
    T = make_transform(rot_z(np.pi / 2), [1.0, 2.0, 3.0])  # mm
    loaded = LesionMesh.load(path, T_cup_file=T, lps=True)
    ras = np.array([-10.0, -20.0, 30.0])
    expected_m = (rot_z(np.pi / 2) @ ras + [1.0, 2.0, 3.0]) * 1e-3
    assert np.allclose(expected_m, [0.021, -0.008, 0.033])  # (20, -10, 30) + (1, 2, 3) mm
    assert np.allclose(loaded.vertices_m.mean(axis=0), expected_m, atol=1e-7)
    assert loaded.volume_m3 > 0.0  # the reflection's reversed winding was turned back outward
    assert loaded.contains([expected_m])[0]
    assert not loaded.contains([centre_lps * 1e-3])[0]
    # Without the flip the same transform lands elsewhere.
    plain = LesionMesh.load(path, T_cup_file=T)
    assert np.allclose(
        plain.vertices_m.mean(axis=0), (rot_z(np.pi / 2) @ centre_lps + [1, 2, 3]) * 1e-3, atol=1e-7
    )
    with pytest.raises(InvalidInputError, match="T_cup_file"):
        LesionMesh.load(path, T_cup_file=np.diag([2.0, 2.0, 2.0, 1.0]))


def _open(tmp_path):
    s = sphere_mm()
    return write(tmp_path / "open.stl", s.vertices, s.faces[1:])


def _duplicated_face(tmp_path):
    s = sphere_mm()
    return write(tmp_path / "dup.ply", s.vertices, np.vstack([s.faces, s.faces[:1]]))


def _touching_spheres(tmp_path):
    """Two spheres sharing one vertex (the first's largest x, mirrored)."""
    s = sphere_mm()
    v = np.asarray(s.vertices)
    j = int(np.argmax(v[:, 0]))
    mirrored = v.copy()
    mirrored[:, 0] = 2.0 * v[j, 0] - v[:, 0]
    idx = np.arange(len(v)) + len(v)
    idx[j] = j  # the shared vertex
    faces = np.vstack([s.faces, idx[s.faces][:, ::-1]])
    verts = np.vstack([v, mirrored])
    return write(tmp_path / "touching.ply", verts, faces)


def _flipped_face(tmp_path):
    s = sphere_mm()
    f = np.array(s.faces)
    f[0] = f[0, ::-1]
    return write(tmp_path / "winding.ply", s.vertices, f)


def _empty(tmp_path):
    path = tmp_path / "empty.stl"
    path.write_bytes(b"")
    return path


def _garbage_ply(tmp_path):
    path = tmp_path / "garbage.ply"
    path.write_bytes(b"ply\nformat nonsense\n\x00\x01\x02")
    return path


def _metres(tmp_path):
    s = sphere_mm(15.0)
    return write(tmp_path / "metres.stl", np.asarray(s.vertices) * 1e-3, s.faces)


def _huge(tmp_path):
    s = sphere_mm(15.0)
    return write(tmp_path / "micro.obj", np.asarray(s.vertices) * 1e3, s.faces)


def _flat(tmp_path):
    v = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0], [0.0, 20.0, 0.0]])
    return write(tmp_path / "flat.ply", v, np.array([[0, 1, 2], [0, 2, 1]]))


def _folder(tmp_path):
    """A folder (it said "has type ''")."""
    return tmp_path


def _missing(tmp_path):
    return tmp_path / "missing.stl"


def _nan_vertex(tmp_path):
    s = sphere_mm(15.0)
    v = np.array(s.vertices)
    v[5] = np.nan
    return write(tmp_path / "nanvert.ply", v, s.faces)


def _ply_named_stl(tmp_path):
    s = sphere_mm(15.0)
    ply = write(tmp_path / "lesion.ply", s.vertices, s.faces)
    stl = tmp_path / "lesion.stl"
    stl.write_bytes(ply.read_bytes())
    return stl


def _speck(tmp_path):
    """A 0.8 mm ball in millimetres: too small as millimetres, and as metres (800 mm)."""
    s = sphere_mm(0.4)
    return write(tmp_path / "speck.stl", s.vertices, s.faces)


def _wrong_type(tmp_path):
    path = tmp_path / "lesion.vtk"
    path.write_text("# vtk DataFile Version 3.0\n")
    return path


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (_open, r"open: 3 edges belong to one face only.*closed \(watertight\).*in .*open\.stl"),
        (_nan_vertex, r"nanvert\.ply: vertex 5 is not finite"),
        (_ply_named_stl, r"lesion\.stl holds no triangles when read as STL.*another format"),
        (_duplicated_face, r"non-manifold: 3 edges are shared by more than two faces"),
        (_touching_spheres, r"non-manifold: 1 vertices join surfaces that touch only there"),
        (_flipped_face, r"winding: inconsistent"),
        (_empty, r"holds no triangles"),
        (_garbage_ply, r"cannot read .*garbage\.ply|holds no triangles"),
        (_metres, r"extent: 0\.03 mm read as 'mm'.*are these metres\? pass units='m'"),
        (_huge, r"extent: 3e\+04 mm.*a lesion spans 1-200 mm"),
        (_speck, r"extent: 0\.8 mm read as 'mm'.*spans 1-200 mm: is the file in millimetres"),
        (_flat, r"volume: 0 mm³.*degenerate"),
        (_wrong_type, r"has type '\.vtk'; allowed: \.stl, \.ply, \.obj"),
        (_missing, r"missing\.stl does not exist"),
        (_folder, r"lesion mesh file: .* is a folder; give the path of an STL, PLY or OBJ file"),
    ],
    ids=lambda x: x.__name__[1:] if callable(x) else "",
)
def test_bad_meshes_are_refused_with_a_clear_error(tmp_path, make, message):
    with pytest.raises(InvalidInputError, match=message):
        LesionMesh.load(make(tmp_path))


def test_a_millimetre_mesh_declared_in_metres_is_told_so(tmp_path):
    """A 28 mm lesion read with units='m' spans 28,000 mm: the hint said "micrometres?"."""
    mm_file = tmp_path / "mm.stl"
    blob = trimesh.creation.icosphere(subdivisions=2)
    blob.apply_scale(14.0)
    blob.export(mm_file)
    with pytest.raises(InvalidInputError, match=r"are these millimetres\? pass units='mm'"):
        LesionMesh.load(mm_file, units="m")
    with pytest.raises(InvalidInputError, match=r"is the file in millimetres .* the lesion alone"):
        LesionMesh.load(_huge(tmp_path))


def test_a_mesh_in_metres_loads_with_units_m(tmp_path):
    """The refused metre file is accepted when its unit is declared."""
    mesh = LesionMesh.load(_metres(tmp_path), units="m")
    assert np.ptp(mesh.vertices_m, axis=0).max() == pytest.approx(0.03, rel=1e-3)
    with pytest.raises(InvalidInputError, match="units: 'cm'"):
        LesionMesh.load(_metres(tmp_path), units="cm")


def test_a_run_configuration_declares_the_mesh_unit(tmp_path):
    """The hint's teleop.lesion_units: the same metre file through tandem teleop's loader."""
    from tandem.config import ConfigError, load_config
    from tandem.teleop.session import load_lesion

    path = _metres(tmp_path)
    with pytest.raises(InvalidInputError, match=r"teleop\.lesion_units = 'm'"):
        load_lesion(str(path), load_config(None, []))
    mesh = load_lesion(str(path), load_config(None, ["teleop.lesion_units=m"]))
    assert np.ptp(mesh.vertices_m, axis=0).max() == pytest.approx(0.03, rel=1e-3)
    with pytest.raises(ConfigError, match=r"teleop\.lesion_units"):
        load_config(None, ["teleop.lesion_units=cm"])


def test_vertices_in_millimetres_are_refused_by_the_constructor():
    s = sphere_mm(15.0)
    with pytest.raises(InvalidInputError, match=r"extent: 3e\+04 mm.*metres"):
        LesionMesh(np.asarray(s.vertices), np.asarray(s.faces))


def test_faceted_obj_with_per_face_normals_is_one_closed_surface(tmp_path):
    """OBJ faces that repeat a vertex under different normals still share it (not "open")."""
    s = sphere_mm(10.0)
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in s.vertices]
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in s.face_normals]
    lines += [
        f"f {a + 1}//{i + 1} {b + 1}//{i + 1} {c + 1}//{i + 1}"
        for i, (a, b, c) in enumerate(s.faces)
    ]
    path = tmp_path / "faceted.obj"
    path.write_text("\n".join(lines) + "\n")
    assert len(trimesh.load(str(path), force="mesh").vertices) > len(s.vertices)  # split there
    mesh = LesionMesh.load(path)
    assert len(mesh.vertices_m) == len(s.vertices)
    assert mesh.volume_m3 == pytest.approx(s.volume * 1e-9, rel=1e-6)


def _pieces(tmp_path, *parts: trimesh.Trimesh, name="pieces.ply"):
    return write(tmp_path / name, *_concatenate(parts))


def _concatenate(parts):
    joined = trimesh.util.concatenate(list(parts))
    return np.asarray(joined.vertices), np.asarray(joined.faces)


def _inverted(m: trimesh.Trimesh) -> trimesh.Trimesh:
    out = m.copy()
    out.invert()
    return out


@pytest.mark.parametrize("inner_inward", [False, True], ids=["both-outward", "island-inward"])
def test_a_piece_inside_another_is_an_island_the_tip_keeps_out_of(tmp_path, inner_inward):
    """Nested surfaces: the gap between them is inside the lesion, the island is not."""
    outer = sphere_mm(10.0, subdivisions=3)
    inner = sphere_mm(4.0, centre_mm=(1.0, 0.5, -0.3), subdivisions=2)
    path = _pieces(tmp_path, outer, _inverted(inner) if inner_inward else inner)
    with pytest.warns(LesionPiecesWarning, match=r"2 separate pieces \(1 cavity and 1 island"):
        mesh = LesionMesh.load(path)
    assert list(mesh.pieces.depth) == [0, 1]
    assert list(mesh.pieces.turned) == [False, not inner_inward]
    gap, island, outside = [7.0, 0.0, 0.0], [1.0, 0.5, -0.3], [0.0, 12.0, 0.0]
    assert list(mesh.contains(np.array([gap, island, outside]) * 1e-3)) == [True, False, False]
    expected = (outer.volume - inner.volume) * 1e-9
    assert mesh.volume_m3 == pytest.approx(expected, rel=1e-9)
    p = np.array([gap, island, [0.0, 0.0, 9.0], [5.0, 0.5, -0.3]]) * 1e-3
    assert mesh.closest(p)[2] == pytest.approx(mesh._closest_reference(p)[2], abs=1e-15)


def test_a_separate_piece_wound_inward_is_turned_outward(tmp_path):
    a = sphere_mm(5.0)
    b = _inverted(sphere_mm(6.0, centre_mm=(20.0, 1.0, 0.0)))
    with pytest.warns(LesionPiecesWarning, match=r"2 separate pieces \(2 separate cavities\)"):
        mesh = LesionMesh.load(_pieces(tmp_path, a, b))
    assert list(mesh.pieces.turned) == [False, True]
    assert list(mesh.contains(np.array([[0.0, 0.0, 0.0], [20e-3, 1e-3, 0.0]]))) == [True, True]
    assert mesh.volume_m3 == pytest.approx((a.volume - b.volume) * 1e-9, rel=1e-9)  # b: < 0


def test_specks_of_bone_inside_a_large_cavity_are_islands_not_flat_pieces(tmp_path):
    """0.4 mm specks in a 40 mm cavity: each piece is judged flat against its own size.

    Against the whole mesh's, a speck's 0.03 mm³ was "a degenerate (flat) surface" and refused.
    """
    specks = [sphere_mm(0.2, (x, 0.3 * x + 0.1, 0.2), subdivisions=1) for x in (-6.0, 0.0, 6.0)]
    path = _pieces(tmp_path, sphere_mm(20.0, subdivisions=3), *specks)
    with pytest.warns(LesionPiecesWarning, match=r"4 separate pieces \(1 cavity and 3 islands"):
        mesh = LesionMesh.load(path)
    assert list(mesh.pieces.depth) == [0, 1, 1, 1]
    assert not mesh.contains(np.array([[0.0, 0.1, 0.2]]) * 1e-3)[0]  # inside a speck: bone


def _poked(tmp_path):
    """One vertex of a sphere pushed out through the far side: the surface crosses itself."""
    s = sphere_mm(10.0, subdivisions=3)
    v = np.array(s.vertices)
    v[7] = -1.3 * v[7]
    return write(tmp_path / "poked.stl", v, s.faces)


def _overlapping(tmp_path):
    return _pieces(
        tmp_path, sphere_mm(10.0, subdivisions=3), sphere_mm(7.0, (9.0, 1.3, -0.7)), name="o.obj"
    )


def _flat_piece(tmp_path):
    """A sphere and, apart from it, two triangles back to back: a piece enclosing nothing."""
    s = sphere_mm(10.0)
    v = np.vstack([s.vertices, [[30.0, 0.0, 0.0], [40.0, 0.0, 0.0], [30.0, 10.0, 0.0]]])
    n = len(s.vertices)
    faces = np.vstack([s.faces, [[n, n + 1, n + 2], [n, n + 2, n + 1]]])
    return write(tmp_path / "flat_piece.ply", v, faces)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (_poked, r"surface: it crosses itself: \d+ edges pass through faces.*mm in the cup frame"),
        (_overlapping, r"surface: pieces 1 and 2 cross each other.*has no inside.*in .*o\.obj"),
        (_flat_piece, r"volume: piece 2 of 2 encloses 0 mm³.*degenerate"),
    ],
    ids=["poked", "overlapping", "flat-piece"],
)
def test_surfaces_that_cross_or_enclose_nothing_are_refused(tmp_path, make, message):
    with pytest.raises(InvalidInputError, match=message):
        LesionMesh.load(make(tmp_path))


@pytest.mark.parametrize(
    "shape",
    [
        trimesh.creation.torus(10.0, 3.0),
        trimesh.creation.box((10.0, 20.0, 5.0)),
        trimesh.creation.capsule(20.0, 4.0),
        trimesh.creation.annulus(4.0, 9.0, 6.0),
    ],
    ids=["torus", "box", "capsule", "annulus"],
)
def test_concave_and_faceted_single_surfaces_are_not_taken_for_crossing_ones(tmp_path, shape):
    mesh = LesionMesh.load(write(tmp_path / "shape.ply", shape.vertices, shape.faces))
    assert mesh.pieces.count == 1
    assert mesh.volume_m3 == pytest.approx(shape.volume * 1e-9, rel=1e-9)


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    r1=st.floats(3.0, 12.0),
    r2=st.floats(2.0, 12.0),
    direction=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
    distance=st.floats(0.0, 30.0),
)
def test_two_spheres_are_separate_nested_or_refused_as_their_geometry_says(
    tmp_path, r1, r2, direction, distance
):
    """Apart: two cavities; one inside the other: an island; surfaces meeting: refused."""
    u = np.asarray(direction)
    assume(np.linalg.norm(u) > 0.1)
    centre = u / np.linalg.norm(u) * distance
    # The faceted spheres lie between r cos(θ) and r (θ: the widest face's half-angle, < 0.1 rad).
    inner = 0.99
    apart = distance > (r1 + r2) * 1.001
    nested = distance < max(r1, r2) * inner - min(r1, r2) - 1e-3
    meeting = abs(r1 - r2) * 1.001 + 0.05 < distance < (r1 + r2) * inner  # (not coincident)
    assume(apart or nested or meeting)
    path = _pieces(tmp_path, sphere_mm(r1, subdivisions=3), sphere_mm(r2, centre, subdivisions=3))
    if meeting:  # (where vertices of the two coincide, they meet there: non-manifold)
        with pytest.raises(InvalidInputError, match=r"cross each other|non-manifold"):
            LesionMesh.load(path)
        return
    with pytest.warns(LesionPiecesWarning):
        mesh = LesionMesh.load(path)
    expected = [0, 0] if apart else ([0, 1] if r1 > r2 else [1, 0])
    assert list(mesh.pieces.depth) == expected


# -- the synthetic lesion -------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 7])
def test_synthetic_lesion_holds_the_whole_cdm_at_home_and_at_the_paths_starts(kin, scene, seed):
    """Closed and outward; the CDM's whole length (base to tip) ≥ 1 mm inside at those poses."""
    mesh = synthetic_lesion(seed)
    T_cup_base = invert(np.asarray(scene.T_base_cup))
    configs = [home(scene, c) for c in (0.0, 0.001, 0.002)] + [
        start_configuration(scene, kin.cdm, paper_path(name, kin.cdm)[0])
        for name in ("paper1", "paper2")
    ]
    fixture = LesionFixture(mesh, scene.T_base_cup, cdm=kin.cdm)
    for q in configs:
        st = kin.state(q)
        T = T_cup_base @ st.T_base_cdmbase
        body = kin.cdm.shape(q[6], 30) @ T[:3, :3].T + T[:3, 3]
        assert mesh.closest(body)[2].max() < -1e-3
        fixture.check_contains(st)
    extent = np.ptp(mesh.vertices_m, axis=0)
    assert np.all((extent > 0.03) & (extent < 0.05))
    assert mesh.vertices_m[:, 2].min() > 0.0  # behind the hole


def test_synthetic_lesions_differ_by_seed_only():
    a, b, c = synthetic_lesion(0), synthetic_lesion(0), synthetic_lesion(1)
    assert np.array_equal(a.vertices_m, b.vertices_m)
    assert np.abs(a.vertices_m - c.vertices_m).max() > 1e-3  # the bumps move the wall by mm
    with pytest.raises(InvalidInputError, match="subdivisions"):
        synthetic_lesion(0, subdivisions=9)


# -- the fixture ----------------------------------------------------------------------------------
@pytest.mark.parametrize("cable", [0.0, 2e-6, 0.002])
def test_sample_points_lie_on_the_model_arc_with_their_jacobians(kin, scene, lesion, cable):
    """Points at 50 %, 75 % and 100 % of CDMModel.shape; J_p against central differences.

    Cable 0 and 2 µm take the straight and the small-bend (series) branches of the arc formula;
    at the cable's lower end the difference is one-sided.
    """
    q = home(scene, cable)
    rng = np.random.default_rng(4)
    q[:6] += rng.normal(scale=0.01, size=6)
    st = kin.state(q)
    P, J = lesion.sample_points(st)
    T = st.T_base_cdmbase
    shape = kin.cdm.shape(cable, 5)[2:] @ T[:3, :3].T + T[:3, 3]  # fractions 0.5, 0.75, 1
    assert np.allclose(P, shape, atol=1e-15)
    assert np.array_equal(P[-1], st.p_tip)

    def points(x):
        return lesion.sample_points(kin.state(x))[0]

    eps = 1e-7
    fd = np.zeros_like(J)
    for i in range(N_Q):
        d = np.zeros(N_Q)
        d[i] = eps
        if i == N_Q - 1 and cable < eps:
            fd[:, :, i] = (points(q + d) - points(q)) / eps
        else:
            fd[:, :, i] = (points(q + d) - points(q - d)) / (2 * eps)
    tol = 1e-6 if cable >= eps else 2e-4  # one-sided: first-order error ½ |d²p/dl²| ε
    assert np.abs(J[:, :, :6] - fd[:, :, :6]).max() < 1e-6
    assert np.abs(J[:, :, 6] - fd[:, :, 6]).max() < tol


@pytest.mark.parametrize("cable", [0.0005, 0.001, 0.002])
def test_rows_are_the_derivative_of_the_signed_distance(kin, scene, lesion, mesh, cable):
    """G = -d(s + margin)/dq (central differences, ±1e-7) where the nearest feature stays put."""
    q = home(scene, cable)
    rng = np.random.default_rng(5)
    q[:6] += rng.normal(scale=0.005, size=6)
    G, h = lesion.rows(FixtureContext(kin.state(q), 0.008, np.zeros(N_Q)))

    def normals(state):
        return mesh.closest((lesion.row_points(state)[0] - lesion._t) @ lesion._R)[1]

    first = slice(None, None, ROWS_PER_POINT)  # each point's; without a step bound the others
    unused = np.ones(len(h), dtype=bool)  # are unused (zero rows that always hold)
    unused[first] = False
    assert np.all(G[unused] == 0.0) and np.all(h[unused] == UNUSED_H)
    st = kin.state(q)
    distances = lesion.distances_at(st, lesion.row_fractions(st)[0])
    assert np.allclose(-h[first], -distances - lesion.margin_m)
    eps = 1e-7
    fd = np.zeros_like(G)
    for i in range(N_Q):
        d = np.zeros(N_Q)
        d[i] = eps
        sp, sm = kin.state(q + d), kin.state(q - d)
        assert np.allclose(normals(sp), normals(sm), atol=1e-5)  # the same face on both sides
        hp = lesion.rows(FixtureContext(sp, 0.008, np.zeros(N_Q))).h
        hm = lesion.rows(FixtureContext(sm, 0.008, np.zeros(N_Q))).h
        fd[:, i] = -(hp - hm) / (2 * eps)
    assert np.abs(G - fd).max() < 1e-6
    assert np.abs(G).max() > 0.1  # the rows are not trivially zero


def test_margin_is_the_smallest_distance_inside_less_the_margin(kin, scene, lesion):
    st = kin.state(home(scene))
    s = lesion.signed_distances(st)
    assert lesion.margin(st) == pytest.approx(-s.max() - 0.0005)
    assert lesion.named_margins(st) == {"lesion_mm": pytest.approx(lesion.margin(st) * 1e3)}
    assert lesion.sample_names == ("CDM at 50% of its length", "CDM at 75% of its length", "tip")


def test_a_moved_cup_frame_moves_every_margin_and_a_bad_one_is_refused(kin, scene, mesh):
    """Assigning ``T_base_cup`` later moves the judge of given points too (it kept the old frame).

    ``margin_of_points`` of the state's own sample points equals ``margin`` before and after;
    a margin below 0 or a frame that is not rigid is refused on assignment, as when built.
    """
    from tandem.errors import InvalidInputError
    from tandem.kinematics.transforms import make_transform

    fixture = LesionFixture(mesh, scene.T_base_cup, cdm=kin.cdm)
    st = kin.state(home(scene))
    points, _ = fixture.sample_points(st)
    body = fixture.body_points(st)
    revision = fixture.revision
    fixture.T_base_cup = make_transform(np.eye(3), [0.003, 0.0, 0.0]) @ scene.T_base_cup
    assert fixture.revision > revision  # a compiled check is rebuilt
    assert fixture.margin_of_points(points, body) == pytest.approx(fixture.margin(st), abs=1e-12)
    assert fixture.margin(st) != pytest.approx(
        LesionFixture(mesh, scene.T_base_cup, cdm=kin.cdm).margin(st)
    )
    with pytest.raises(InvalidInputError, match="margin_m"):
        fixture.margin_m = -1e-3
    with pytest.raises(InvalidInputError, match="T_base_cup"):
        fixture.T_base_cup = np.diag([2.0, 1.0, 1.0, 1.0])


def _fin_mesh_mm(z_lo: float, z_hi: float) -> trimesh.Trimesh:
    """A box cavity (cup frame, mm) with a thin bone blade, z in [z_lo, z_hi], from its +y wall.

    The profile in (y, z) is extruded along x; the blade reaches y = -2.5 mm, past the CDM's
    bending plane (y = 0).
    """
    profile = [(-15, 3), (15, 3), (15, z_lo), (-2.5, z_lo), (-2.5, z_hi), (15, z_hi), (15, 50)]
    profile.append((-15, 50))
    tris = [(0, 1, 2), (0, 2, 3), (0, 3, 7), (3, 4, 7), (4, 6, 7), (4, 5, 6)]
    n = len(profile)
    V = [[x, y, z] for x in (-15.0, 25.0) for y, z in profile]
    F = [f for a, b, c in tris for f in ([a, c, b], [a + n, b + n, c + n])]
    for i in range(n):
        j = (i + 1) % n
        F += [[i, j, j + n], [i, j + n, i + n]]
    m = trimesh.Trimesh(np.array(V, dtype=float), np.array(F), process=True)
    trimesh.repair.fix_normals(m)
    assert m.is_watertight and m.volume > 0
    return m


def test_the_centre_line_between_sample_points_counts_a_blade_it_crosses(kin, scene):
    """A 1 mm blade between the 75 % point and the tip: every sample point is well inside.

    The rows keep only the sample points, and the margin (so the supervisor's check and the
    scorer) judged only them: the CDM cut through the blade with 0 violations. The centre line
    between them (1 mm apart) now counts, without the curette's margin.
    """
    st = kin.state(home(scene))
    m = _fin_mesh_mm(33.0, 34.0)
    blade = LesionMesh(np.asarray(m.vertices) * 1e-3, np.asarray(m.faces))
    f = LesionFixture(blade, scene.T_base_cup, cdm=kin.cdm)
    assert f.sample_fractions == (0.5, 0.75, 1.0)
    assert np.all(f.signed_distances(st) < -f.margin_m)  # the sample points: inside, with margin
    body = f.body_distances(st)
    assert np.diff(f.body_fractions).max() * kin.cdm.params.length_m <= BODY_SPACING_M + 1e-12
    assert 0.2e-3 < body.max() <= 0.5e-3 + 1e-9  # in the blade: at most half its width deep
    assert f.margin(st) == pytest.approx(-body.max() - f.margin_m, rel=1e-12)
    points = [f.sample_points(st)[0], f.body_points(st)]
    assert f.margin_of_points(points[0]) > 0.0
    assert f.margin_of_points(*points) == pytest.approx(f.margin(st), abs=1e-9)
    with pytest.raises(InvalidInputError, match=r"centre line at 8\d% of its length is 0\.\d+ mm"):
        f.check_contains(st)


def test_check_contains_names_the_point_outside(kin, scene):
    """A 6 mm ball around the tip holds the tip but not the CDM's middle: that point is named."""
    st = kin.state(home(scene))
    tip_cup = invert(np.asarray(scene.T_base_cup)) @ np.append(st.p_tip, 1.0)
    s = sphere_mm(6.0, tip_cup[:3] * 1e3, subdivisions=3)
    ball = LesionMesh(np.asarray(s.vertices) * 1e-3, np.asarray(s.faces))
    f = LesionFixture(ball, scene.T_base_cup, cdm=kin.cdm)
    d = f.signed_distances(st)
    assert d[2] < -0.005 and d[0] > 0.0
    expected = rf"CDM at 50% of its length \(at \(.*\) mm in the cup frame\) is {d[0] * 1e3:.3f} mm outside"
    with pytest.raises(InvalidInputError, match=expected) as err:
        f.check_contains(st)
    assert "the tip (" not in str(err.value)  # the tip is well inside
    assert (
        "before motion each sample point, and the CDM's centre line from the first of them to "
        "the tip, must be at least 0.5 mm inside"
    ) in str(err.value)
    # Hard, it holds the robot; soft, it yields with slack.
    fixtures = paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis)
    r = Controller(kin, [*fixtures, f]).solve(st, np.zeros(3), dt=0.008)
    assert r.status is Status.INFEASIBLE and "lesion" in r.conflicting
    soft = LesionFixture(ball, scene.T_base_cup, cdm=kin.cdm, hardness=Hardness.SOFT)
    assert (
        Controller(kin, [*fixtures, soft]).solve(st, np.zeros(3), dt=0.008).status
        is Status.SOFTENED
    )


def test_check_contains_names_a_point_within_the_margin(kin, scene, mesh, lesion):
    """Inside, but closer to the wall than the margin: refused too, with how far inside it is."""
    st = kin.state(home(scene))
    lesion.check_contains(st)  # the default 0.5 mm margin holds at home
    s_tip = lesion.signed_distances(st)[-1]
    wide = LesionFixture(mesh, scene.T_base_cup, cdm=kin.cdm, margin_m=-s_tip + 1e-4)
    with pytest.raises(
        InvalidInputError,
        match=rf"the tip \(at .* mm in the cup frame\) is only {-s_tip * 1e3:.3f} mm inside",
    ):
        wide.check_contains(st)


def test_sample_fractions_always_include_the_tip(kin, scene, mesh):
    f = LesionFixture(mesh, scene.T_base_cup, cdm=kin.cdm, sample_fractions=(0.25,))
    # (and the rows of the body's points nearest the wall)
    assert f.sample_fractions == (0.25, 1.0)
    assert f.n_rows == (2 + BODY_ROW_POINTS) * ROWS_PER_POINT
    with pytest.raises(InvalidInputError, match=r"sample_fractions must lie in \(0, 1\]"):
        LesionFixture(mesh, scene.T_base_cup, cdm=kin.cdm, sample_fractions=(0.0, 0.5))


def _push(kin, scene, lesion, q, direction_base, ticks, *, second_order=True):
    """Push the tip along ``direction_base`` at full speed; apply each step exactly.

    Returns the last q, the worst true signed distance after a step, the ticks with the lesion
    active, the first of them, and the worst of ``s + margin - B`` (B: the rows' remainder bound
    for the step the velocity limits allow, whether or not the controller adds it).
    """
    fixtures = [
        *paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis),
        lesion,
        *lesion.relies_on(),
    ]
    ctrl = Controller(kin, fixtures, ControllerSettings(second_order_margins=second_order))
    vel = fixtures[0]
    step_bound = np.maximum(-vel.lower_speed, vel.upper_speed) * 0.008
    worst, active, first_contact, excess = -np.inf, 0, None, -np.inf
    for tick in range(ticks):
        st = kin.state(q)
        fractions = lesion.row_fractions(st)[0].copy()  # the points with rows this tick
        bound = (
            lesion.rows(FixtureContext(st, 0.008, np.zeros(N_Q), step_bound)).h
            - lesion.rows(FixtureContext(st, 0.008, np.zeros(N_Q))).h
        )[::ROWS_PER_POINT]  # each point's first row (the step limits' do not use the bound)
        r = ctrl.solve(st, 0.05 * direction_base, dt=0.008)  # far more than a tick allows
        if second_order:  # inside by more than a tick's remainder: holding still is allowed
            assert r.status.moves or r.status is Status.STUCK, r.message
        q = q + r.dq
        after = kin.state(q)
        s = lesion.distances_at(after, fractions)
        # The body between the sample points too: its points with rows and the rest.
        worst = max(worst, float(s.max()), float(lesion.body_distances(after).max()))
        excess = max(excess, float(np.max(s + lesion.margin_m - bound)))
        if "lesion" in r.active:
            active += 1
            first_contact = tick if first_contact is None else first_contact
    return q, worst, active, first_contact, excess


def test_pushing_straight_into_the_wall_holds_on_true_geometry(kin, scene, guarded, mesh):
    """200 ticks at full speed into the far wall: true s ≤ -margin every tick, contact counted.

    The tip starts 4 mm from the wall, reaches it in a few free ticks, and then rests against
    it (within a millimetre: the margin plus the remainder bounds).
    """
    q = home(scene, 0.0)
    axis = np.asarray(scene.T_base_cup)[:3, 2]  # straight ahead, deeper into the lesion
    start = guarded.signed_distances(kin.state(q))[-1]
    assert -0.006 < start < -0.003
    q, worst, active, first, _ = _push(kin, scene, guarded, q, axis, 200)
    assert worst <= -guarded.margin_m + SLACK
    assert first is not None and first >= 1  # some free motion first
    assert active >= 150
    assert guarded.signed_distances(kin.state(q))[-1] > -guarded.margin_m - 0.001  # at the wall


def _towards_island(lesion, state):
    """(3,) base-frame unit direction from the model tip to the island's centre."""
    d = np.asarray(ISLAND_CENTRE_M) - (state.p_tip - lesion._t) @ lesion._R
    return lesion._R @ d / np.linalg.norm(d)


def _island_gap(lesion, state) -> float:
    """The model tip's distance to the island's surface [m] (a ball: to its centre less r)."""
    d = np.asarray(ISLAND_CENTRE_M) - (state.p_tip - lesion._t) @ lesion._R
    return float(np.linalg.norm(d)) - ISLAND_RADIUS_M


def test_pushing_into_an_island_rests_against_it_without_running_out_of_steps(
    kin, scene, guarded_island
):
    """200 full-speed ticks into the island: a step every tick, true s ≤ -margin, contact.

    The tip comes to the island, at the margin, and stays near it. With one row a point, the
    nearest face's plane with a bound on how far the wall curves into it, the island's
    neighbouring faces asked the tip back by more than a tick allows: no safe step, and a
    teleoperation stopped. Each face's own row, grouped, asks only what the face needs.
    """
    lesion = guarded_island
    q = home(scene, 0.001)
    assert 0.003 < _island_gap(lesion, kin.state(q)) < 0.004
    gaps, contact = [], 0
    for _ in range(20):  # aimed at the centre again every 10 ticks: it does not slide off
        towards = _towards_island(lesion, kin.state(q))
        q, worst, active, _, _ = _push(kin, scene, lesion, q, towards, 10)  # a step every tick
        assert worst <= -lesion.margin_m + SLACK
        gaps.append(_island_gap(lesion, kin.state(q)))
        contact += active
    assert contact > 0 and lesion.margin_m < min(gaps) < lesion.margin_m + 5e-4  # + B_kin
    # Then held off it by no more than the tip's kinematic remainder bound for a full-speed tick.
    assert max(gaps[gaps.index(min(gaps)) :]) < lesion.margin_m + 0.0025


def test_without_second_order_margins_the_overshoot_stays_within_the_bound(kin, scene, guarded):
    """Along the curved side wall: first-order rows overshoot, but never past their bound B."""
    q = home(scene, 0.002)
    st = kin.state(q)
    P, _ = guarded.sample_points(st)
    _, n, _ = guarded.mesh.closest((P - guarded._t) @ guarded._R)
    R = np.asarray(scene.T_base_cup)[:3, :3]
    tangent = np.cross(R @ n[-1], R[:, 1])
    direction = R @ n[-1] + 0.7 * tangent / np.linalg.norm(tangent)  # into and along the wall
    _, worst_2nd, active, _, _ = _push(kin, scene, guarded, q, direction, 60)
    assert worst_2nd <= -guarded.margin_m + SLACK and active > 0
    _, worst_1st, _, _, excess = _push(kin, scene, guarded, q, direction, 60, second_order=False)
    assert worst_1st > -guarded.margin_m + 1e-7  # the linear rows alone let it through
    assert excess <= SLACK  # but by less than the bound the second-order rows add


unit = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)


def _tip_normal(lesion, state):
    P, _ = lesion.sample_points(state)
    return lesion.T_base_cup[:3, :3] @ lesion.mesh.closest((P - lesion._t) @ lesion._R)[1][-1]


def _cut_steps(examples, cable_m, ticks):
    """Hypothesis cases of :func:`_check_a_cut_step`: cable, warm-up and push (ranges given)."""
    cases = given(
        cable=st.floats(min_value=cable_m[0], max_value=cable_m[1]),
        warmup=st.lists(unit, min_size=3, max_size=3),
        ticks=st.integers(min_value=ticks[0], max_value=ticks[1]),
        command=st.lists(unit, min_size=3, max_size=3),
        size=st.floats(min_value=1e-4, max_value=0.01),
    )
    health = [HealthCheck.function_scoped_fixture, HealthCheck.filter_too_much]
    return lambda test: settings(
        max_examples=examples, deadline=None, suppress_health_check=health
    )(cases(test))


@_cut_steps(40, cable_m=(0.0, 0.0025), ticks=(0, 8))
def test_a_step_with_the_fixture_active_keeps_every_sample_point_inside(
    kin, scene, guarded, cable, warmup, ticks, command, size
):
    """A step the lesion cuts keeps every sample point inside, on the true mesh.

    From any state whose rows ask less than the margin back. A few ticks towards (and along) the
    wall nearest the tip first bring the CDM against it (where the re-evaluated bounds may ask it
    back a little: ``0 < h < margin``); the tested step pushes at a random angle into that wall.
    """
    _check_a_cut_step(kin, scene, guarded, cable, warmup, ticks, command, size, _tip_normal)


@_cut_steps(25, cable_m=(0.0008, 0.0012), ticks=(15, 40))
def test_a_step_against_an_island_keeps_every_sample_point_outside_it(
    kin, scene, guarded_island, cable, warmup, ticks, command, size
):
    """As above, against an island (a ball, a dented ball), a wall that curves away from the tip.

    The warm-up aims at the island's centre afresh every tick (else the tip slides off it).
    """
    lesion = guarded_island
    _check_a_cut_step(
        kin, scene, lesion, cable, warmup, ticks, command, size, _towards_island, re_aim=True
    )


def _check_a_cut_step(
    kin, scene, lesion, cable, warmup, ticks, command, size, aim, *, re_aim=False
):
    """Warm up towards a wall, push into it once: every sample point ends inside.

    The warm-up ticks go along ``aim(lesion, state)`` (a base direction; taken at the start, or
    every tick with ``re_aim``) tilted by ``warmup``; the step pushes along it tilted by
    ``command``.
    """
    fixtures = [
        *paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis),
        lesion,
        *lesion.relies_on(),
    ]
    ctrl = Controller(kin, fixtures)
    q = home(scene, cable)
    towards = aim(lesion, kin.state(q)) + 0.8 * np.asarray(warmup)
    for _ in range(ticks):
        if re_aim:
            towards = aim(lesion, kin.state(q)) + 0.8 * np.asarray(warmup)
        q = q + ctrl.solve(kin.state(q), (0.05 if re_aim else 0.01) * towards, dt=0.008).dq
    state = kin.state(q)
    assume(np.all(lesion.rows(ctrl.context(state, 0.008)).h < lesion.margin_m))
    push = size * (aim(lesion, state) + 0.8 * np.asarray(command))
    r = ctrl.solve(state, push, dt=0.008)
    assume(r.status.moves or r.status is Status.STUCK)  # other fixtures may hold it
    assume("lesion" in r.active)
    assert np.all(lesion.signed_distances(kin.state(q + r.dq)) <= -lesion.margin_m + SLACK)


def test_a_step_limited_lesion_needs_its_step_limits_in_the_controller(kin, scene, mesh):
    """Refused without its companion, and again on every solve while it is off; fixed speed."""
    lesion = LesionFixture(mesh, scene.T_base_cup, cdm=kin.cdm, point_speed_mps=0.008)
    (limits,) = lesion.relies_on()
    fixtures = [*paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis), lesion]
    st = kin.state(home(scene, 0.002))
    with pytest.raises(InvalidInputError, match=r"'lesion' needs 'lesion_speed' enabled and hard"):
        Controller(kin, fixtures).solve(st, np.zeros(3), dt=0.008)
    ctrl = Controller(kin, [*fixtures, limits])
    assert ctrl.solve(st, np.zeros(3), dt=0.008).status.moves
    limits.enabled = False
    for _ in range(2):  # a refused layout is not taken as done
        with pytest.raises(InvalidInputError, match="needs 'lesion_speed'"):
            ctrl.solve(st, np.zeros(3), dt=0.008)
    limits.enabled = True
    assert ctrl.solve(st, np.zeros(3), dt=0.008).status.moves
    lesion.enabled = False  # a lesion switched off needs nothing
    limits.enabled = False
    assert ctrl.solve(st, np.zeros(3), dt=0.008).status.moves
    with pytest.raises(InvalidInputError, match="point_speed_mps is fixed"):
        lesion.point_speed_mps = 0.02
    assert lesion.point_speed_mps == 0.008


def test_an_unused_vertex_that_is_not_finite_is_dropped_not_refused(tmp_path):
    """Only the vertices the faces use must be finite (trimesh drops the others)."""
    s = sphere_mm(15.0)
    v = np.vstack([s.vertices, [[np.nan, 0.0, 0.0]]])
    mesh = LesionMesh.load(write(tmp_path / "spare.ply", v, s.faces))
    assert len(mesh.vertices_m) == len(s.vertices)


def _closest_step(lesion, ctrl, state, faces_per_point=60):
    """The smallest of ``dist(p + J_p dq, f) - margin - B_kin`` over every step the rows allow.

    An oracle independent of the rows' construction: for each sample point inside and each face
    within its reach, a convex QP (cvxpy, Clarabel; millimetres) over the tick's step box, the
    lesion's rows and its step limits minimises the distance from the point's linearised new
    position to the face. None: no step is allowed at all.
    """
    cp = pytest.importorskip("cvxpy", reason="cvxpy (tandem[bench]) solves the oracle's QPs")
    ctx = ctrl.context(state, 0.008)
    d = np.asarray(ctx.step_bound)
    G, h = lesion.rows(ctx)
    P, J = lesion.sample_points(state)
    ref = ReferenceLesionFixture(
        lesion.mesh,
        lesion.T_base_cup,
        cdm=ctrl.kinematics.cdm,
        margin_m=lesion.margin_m,
        sample_fractions=lesion.sample_fractions,
        point_speed_mps=lesion.point_speed_mps,
    )
    x = cp.Variable(N_Q)  # dq / d
    rows = [cp.abs(x) <= 1, (G * d * 1e3) @ x >= h * 1e3]
    if lesion.point_speed_mps is not None:
        limit = lesion.point_speed_mps * 0.008 * 1e3
        rows += [cp.abs((Ji * d * 1e3) @ x) <= limit for Ji in J]
    if cp.Problem(cp.Minimize(0), rows).solve(solver=cp.CLARABEL) == np.inf:
        return None
    bary = cp.Variable(3, nonneg=True)
    tri, Jp, p = cp.Parameter((3, 3)), cp.Parameter((3, N_Q)), cp.Parameter(3)
    gap = cp.Problem(
        cp.Minimize(cp.sum_squares(p + Jp @ x - tri @ bary)), [*rows, cp.sum(bary) == 1]
    )
    mesh, worst = lesion.mesh, np.inf
    P_cup, J_cup = (P - lesion._t) @ lesion._R, np.einsum("ab,kbj->kaj", lesion._R.T, J)
    for i, s in enumerate(lesion.signed_distances(state)):
        if s >= 0.0:
            continue
        b_kin = ref._kinematic_bound(state, i, P[i], d, state.cdm_bounds)
        dist = np.linalg.norm(mesh.closest(P_cup[i])[0][0] - P_cup[i])
        faces = mesh._exact(
            np.repeat(P_cup[i][None], len(mesh.faces), 0), np.arange(len(mesh.faces))
        )
        near = np.argsort(faces[2])[:faces_per_point]
        assert np.sqrt(faces[2][near[0]]) == pytest.approx(dist)
        Jp.value, p.value = J_cup[i] * d * 1e3, P_cup[i] * 1e3
        for f in near:
            tri.value = mesh.vertices_m[mesh.faces[f]].T * 1e3
            gap.solve(solver=cp.CLARABEL)
            worst = min(worst, np.sqrt(max(gap.value, 0.0)) * 1e-3 - lesion.margin_m - b_kin)
    return worst


@pytest.mark.parametrize("kind", ["rough", "island", "synthetic"])
def test_no_step_the_rows_allow_brings_a_point_within_its_margin_of_any_face(kin, scene, kind):
    """Every linear step the rows allow keeps each face within reach margin + B_kin away.

    Checked by the oracle (:func:`_closest_step`) at states against the wall, where the
    controller pushed the tip: a rough wall, an island, the synthetic lesion.
    """
    mesh = {"rough": rough_sphere(5), "island": with_island(synthetic_lesion(0))}.get(
        kind, synthetic_lesion(0)
    )
    lesion = LesionFixture(mesh, scene.T_base_cup, cdm=kin.cdm, point_speed_mps=0.05)
    fixtures = [
        *paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis),
        lesion,
        *lesion.relies_on(),
    ]
    ctrl = Controller(kin, fixtures)
    rng = np.random.default_rng(len(kind))
    checked = 0
    for _ in range(4):
        q = home(scene, 0.001)
        aim = _towards_island if kind == "island" else _tip_normal
        tilt = rng.uniform(-0.5, 0.5, 3)
        for _ in range(40):
            q = q + ctrl.solve(kin.state(q), 0.05 * (aim(lesion, kin.state(q)) + tilt), dt=0.008).dq
        worst = _closest_step(lesion, ctrl, kin.state(q))
        if worst is None:
            continue
        assert worst >= -1e-9
        checked += 1
    assert checked >= 2


def _cone_ahead(kin, scene, q, half_angle_deg, clearance_m):
    """A conical cavity (96 sides) along the CDM's tip tangent, the tip ``clearance_m`` off its side.

    Its apex lies just ahead of the tip at ``q``; it opens backwards past the CDM's base.
    """
    st = kin.state(q)
    T_cup = invert(np.asarray(scene.T_base_cup)) @ st.T_base_cdmbase
    body = kin.cdm.shape(q[6], 200) @ T_cup[:3, :3].T + T_cup[:3, 3]
    tip, tangent = body[-1], (body[-1] - body[-2]) / np.linalg.norm(body[-1] - body[-2])
    angle = np.radians(half_angle_deg)
    apex = tip + tangent * clearance_m / np.sin(angle)
    cone = trimesh.creation.cone(radius=0.045 * np.tan(angle), height=0.045, sections=96)
    V = np.asarray(cone.vertices) - [0.0, 0.0, 0.045]  # apex at the origin, opening to -z
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, tangent)
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    turn = np.eye(3) + K + K @ K * ((1.0 - z @ tangent) / (v @ v))  # z onto the tangent
    return LesionMesh(V @ turn.T + apex, np.asarray(cone.faces)), tangent


@pytest.mark.parametrize("half_angle_deg", [15.0, 25.0])
def test_pushed_into_a_narrow_cone_s_apex_the_tip_always_has_a_step(kin, scene, half_angle_deg):
    """400 ticks towards the apex at teleoperation's step limit: never a tick with no step.

    At the apex the faces within reach face every way round; rows grouped by need alone (three
    of them, the next taking the face that asked most) asked more than any step gives, although
    holding still kept every face: no safe step. Rows placed at the faces served worst, six of
    them, keep a step.
    """
    q = home(scene, 0.001)
    mesh, tangent = _cone_ahead(kin, scene, q, half_angle_deg, 0.9e-3)
    lesion = LesionFixture(mesh, scene.T_base_cup, cdm=kin.cdm, point_speed_mps=0.008)
    lesion.check_contains(kin.state(q))
    fixtures = [
        *paper_fixtures(kin, p_rcm=scene.p_rcm, entry_axis=scene.entry_axis),
        lesion,
        *lesion.relies_on(),
    ]
    ctrl = Controller(kin, fixtures)
    towards = np.asarray(scene.T_base_cup)[:3, :3] @ tangent
    worst, contact = -np.inf, 0
    for k in range(400):
        r = ctrl.solve(kin.state(q), (0.0005 if k % 2 else 0.02) * towards, dt=0.008)
        assert r.status.moves or r.status is Status.STUCK, (k, r.message)
        q = q + r.dq
        worst = max(worst, float(lesion.signed_distances(kin.state(q)).max()))
        contact += "lesion" in r.active
    assert worst <= -lesion.margin_m + SLACK
    assert contact > 100  # against the cone's sides, near its apex


def test_the_body_points_with_rows_follow_the_fixture_when_it_changes(kin, scene):
    """The choice is redone for the same state after the cup frame moved (it was kept before).

    The points with rows are the body's point nearest the wall and its neighbours.
    """
    from tandem.kinematics.transforms import make_transform

    st = kin.state(home(scene))
    m = _fin_mesh_mm(33.0, 34.0)
    f = LesionFixture(
        LesionMesh(np.asarray(m.vertices) * 1e-3, np.asarray(m.faces)),
        scene.T_base_cup,
        cdm=kin.cdm,
    )

    def chosen():
        rows = f.row_fractions(st)[0][f.n_points :].copy()
        body = f.body_distances(st)
        candidates = [i for i, b in enumerate(f.body_fractions) if b not in f.sample_fractions]
        nearest = f.body_fractions[max(candidates, key=lambda i: body[i])]
        return rows, nearest

    rows, nearest = chosen()
    assert len(rows) == BODY_ROW_POINTS and nearest in rows
    f.T_base_cup = make_transform(np.eye(3), [0.0, 0.0, -0.007]) @ scene.T_base_cup
    moved, nearest_now = chosen()
    assert nearest_now != nearest and nearest_now in moved
