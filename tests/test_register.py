"""Assisted registration: Umeyama known answers, exact closest points, a known mesh and the ICT head."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from facebank.bank import Bank
from facebank.errors import FacebankError
from facebank.register import (closest_point_on_triangles, closest_surface_points, register,
                               surface_points_along_z, umeyama)


def _grid_bank(n=12, bump=True) -> Bank:
    """A bumpy height-field patch of n x n vertices, quads split into triangles."""
    u, v = np.meshgrid(np.linspace(0, 10, n), np.linspace(0, 10, n), indexing="ij")
    z = np.sin(u / 2) * np.cos(v / 3) * 2 if bump else np.zeros_like(u)
    verts = np.stack([u, v, z], -1).reshape(-1, 3)
    quads = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            quads.append([a, a + n, a + n + 1, a + 1])
    quads = np.asarray(quads)
    return Bank(names=("e",), neutral=verts, deltas=np.zeros((1, len(verts), 3)),
                face_sizes=np.full(len(quads), 4), face_vertices=quads.ravel())


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_umeyama_recovers_a_known_similarity(seed):
    rng = np.random.default_rng(seed)
    P = rng.standard_normal((8, 3))
    R = Rotation.random(random_state=seed).as_matrix()
    s = float(rng.uniform(0.1, 10))
    t = rng.standard_normal(3) * 3
    s2, R2, t2 = umeyama(P, s * P @ R.T + t)
    assert s2 == pytest.approx(s, rel=1e-9)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-8)


def test_closest_point_regions_against_brute_force():
    """Every Voronoi region of the triangle, checked against a dense sampling of it."""
    rng = np.random.default_rng(0)
    a, b, c = np.array([0.0, 0, 0]), np.array([2.0, 0, 0]), np.array([0.5, 1.5, 0])
    P = rng.uniform(-2, 4, (400, 3))
    q, bary = closest_point_on_triangles(P, *(np.broadcast_to(x, P.shape) for x in (a, b, c)))
    uu, vv = np.meshgrid(np.linspace(0, 1, 301), np.linspace(0, 1, 301))
    keep = uu + vv <= 1
    S = a + uu[keep, None] * (b - a) + vv[keep, None] * (c - a)
    d_brute = np.sqrt(((P[:, None] - S[None]) ** 2).sum(-1)).min(1)
    d = np.linalg.norm(P - q, axis=1)
    assert (d <= d_brute + 1e-12).all()
    assert np.abs(d - d_brute).max() < 0.01
    np.testing.assert_allclose(bary.sum(1), 1)
    assert bary.min() >= -1e-12
    np.testing.assert_allclose(bary @ np.stack([a, b, c]), q, atol=1e-12)


def test_closest_surface_points_is_exact_on_a_mesh():
    bank = _grid_bank()
    rng = np.random.default_rng(1)
    P = rng.uniform([-1, -1, -3], [11, 11, 3], (50, 3))
    ti, bary, q, d = closest_surface_points(P, bank.neutral, bank.triangles)
    V = bank.neutral.astype(np.float64)
    F = bank.triangles
    for i in range(len(P)):  # brute force over all triangles
        qq, _ = closest_point_on_triangles(np.broadcast_to(P[i], (len(F), 3)), V[F[:, 0]], V[F[:, 1]], V[F[:, 2]])
        assert d[i] == pytest.approx(np.linalg.norm(qq - P[i], axis=1).min(), abs=1e-9)


def test_register_recovers_similarity_and_exact_barycentrics():
    bank = _grid_bank()
    V = bank.neutral.astype(np.float64)
    rng = np.random.default_rng(2)
    tri_ids = rng.choice(len(bank.triangles), 12, replace=False)
    bary = rng.dirichlet([3, 3, 3], 12)
    on_mesh = np.einsum("kc,kcd->kd", bary, V[bank.triangles[tri_ids]])
    names = [f"m{i}" for i in range(12)] + ["c0", "c1", "c2", "c3", "c4"]
    corr_vertices = [0, 11, 132, 143, 70]
    pts_mesh = np.vstack([on_mesh, V[corr_vertices]])
    # the performer's markers: the mesh points under the inverse of a known similarity (mm vs cm, turned)
    s, R, t = 0.1, Rotation.from_euler("xyz", [20, -30, 45], degrees=True).as_matrix(), np.array([3.0, -1, 2])
    markers = ((pts_mesh - t) @ R) / s
    reg = register(bank, names, markers, {n: v for n, v in zip(names[12:], corr_vertices)}, units="cm")
    assert reg.scale == pytest.approx(s, rel=1e-9)
    np.testing.assert_allclose(reg.rotation, R, atol=1e-9)
    np.testing.assert_allclose(reg.translation, t, atol=1e-9)
    assert reg.correspondence_rms < 1e-9 and reg.distance.max() < 1e-9
    for k in range(12):
        e = reg.marker_map.markers[k]
        want = dict(zip(bank.triangles[tri_ids[k]].tolist(), bary[k]))
        got = dict(zip(e.triangle, e.barycentric))
        for vtx, w in want.items():
            assert got[vtx] == pytest.approx(w, abs=1e-9)
    binding = reg.marker_map.bind(bank)
    np.testing.assert_allclose(binding.points(bank.neutral), pts_mesh, atol=1e-5)
    assert reg.marker_map.units == "cm"


def test_register_projects_off_surface_markers_and_writes_a_map(tmp_path):
    from facebank.formats.maptoml import read_map, write_map

    bank = _grid_bank(bump=False)  # a flat patch: the projection drops z
    names = ["a", "b", "c", "d", "e"]
    markers = np.array([[0, 0, 0.0], [10, 0, 0], [0, 10, 0], [10, 10, 0], [3.3, 4.4, 0.7]])
    reg = register(bank, names, markers, {"a": 0, "b": 132, "c": 11, "d": 143}, units="mm",
                   weights={"e": 2.0}, stable=["a", "b", "c"])
    np.testing.assert_allclose(reg.surface[4], [3.3, 4.4, 0.0], atol=1e-9)
    assert reg.distance[4] == pytest.approx(0.7)
    path = write_map(tmp_path / "m.toml", reg.marker_map)
    back = read_map(path)
    assert back.extra["stabilise"]["markers"] == ["a", "b", "c"]
    assert back.markers[4].weight == 2.0
    np.testing.assert_allclose(back.bind(bank).points(bank.neutral), reg.surface, atol=1e-6)


def test_register_region_restricts_candidates():
    bank = _grid_bank(bump=False)
    region = np.arange(0, 72)  # the half u <= 5
    markers = np.array([[0, 0, 0.0], [10, 0, 0], [0, 10, 0], [10, 10, 0], [8.0, 5.0, 0]])
    reg = register(bank, list("abcde"), markers, {"a": 0, "b": 132, "c": 11, "d": 143}, units="mm",
                   region=region)
    assert all(v < 72 for v in reg.marker_map.markers[4].triangle)
    assert reg.surface[4][0] <= 5.0 + 1e-9


def test_register_errors():
    bank = _grid_bank()
    m = np.zeros((4, 3))
    with pytest.raises(FacebankError, match="at least 4"):
        register(bank, list("abcd"), m, {"a": 0, "b": 1, "c": 2}, units="cm")
    with pytest.raises(FacebankError, match="'z', which is not among"):
        register(bank, list("abcd"), m, {"a": 0, "b": 1, "c": 2, "z": 3}, units="cm")
    with pytest.raises(FacebankError, match="vertex 9999 is out of range"):
        register(bank, list("abcd"), m, {"a": 0, "b": 1, "c": 2, "d": 9999}, units="cm")
    with pytest.raises(FacebankError, match="collinear"):
        register(bank, list("abcd"), np.outer(np.arange(4), [1, 1, 0.0]), {"a": 0, "b": 1, "c": 2, "d": 3},
                 units="cm")
    bad = np.ones((4, 3))
    bad[1] = np.nan
    with pytest.raises(FacebankError, match="marker 'b' has no position"):
        register(bank, list("abcd"), bad, {"a": 0, "b": 1, "c": 2, "d": 3}, units="cm")


def _on_mesh(bank, k, seed):
    """k points on the mesh: known triangles and barycentric coordinates."""
    rng = np.random.default_rng(seed)
    tri_ids = rng.choice(len(bank.triangles), k, replace=False)
    bary = rng.dirichlet([3, 3, 3], k)
    V = bank.neutral.astype(np.float64)
    return tri_ids, bary, np.einsum("kc,kcd->kd", bary, V[bank.triangles[tri_ids]])


def test_surface_points_along_z_hits_the_front_layer():
    """A bumpy sheet with a flat one above its half u < 5: a ray along z meets the upper one there, the
    sheet elsewhere (at the point it was drawn from), and a point off the mesh binds to its outline."""
    low = _grid_bank()
    tri_ids, bary, pts = _on_mesh(low, 40, seed=3)
    u, v = np.meshgrid(np.linspace(-1, 5, 7), np.linspace(-1, 11, 13), indexing="ij")
    top = np.stack([u, v, np.full_like(u, 5.0)], -1).reshape(-1, 3)
    n0 = len(low.neutral)
    quads = [[n0 + i * 13 + j, n0 + (i + 1) * 13 + j, n0 + (i + 1) * 13 + j + 1, n0 + i * 13 + j + 1]
             for i in range(6) for j in range(12)]
    V = np.vstack([low.neutral.astype(np.float64), top])
    F = np.vstack([low.triangles, np.asarray(quads)[:, [0, 1, 2]], np.asarray(quads)[:, [0, 2, 3]]])
    ti, b, surf, dist = surface_points_along_z(pts[:, :2], V, F)
    under = pts[:, 0] < 5 - 1e-9
    np.testing.assert_allclose(surf[:, :2], pts[:, :2], atol=1e-9)
    np.testing.assert_allclose(surf[under, 2], 5.0, atol=1e-9)
    np.testing.assert_allclose(surf[~under], pts[~under], atol=1e-9)  # the sheet's own point
    np.testing.assert_array_equal(ti[~under], tri_ids[~under])
    np.testing.assert_allclose(b[~under], bary[~under], atol=1e-9)
    assert (dist == 0).all() and under.any() and (~under).any()
    _, _, s_off, d_off = surface_points_along_z(np.array([[12.0, 4.0], [13.0, 14.0]]), V, F)
    np.testing.assert_allclose(s_off[0, :2], [10.0, 4.0], atol=1e-9)  # the nearest edge
    np.testing.assert_allclose(s_off[1], V[143], atol=1e-9)  # the nearest corner, (10, 10)
    np.testing.assert_allclose(d_off, [2.0, 5.0], atol=1e-9)


def test_register_2d_recovers_a_known_image_similarity(tmp_path):
    """2D markers: the mesh points' x, y under the inverse of a known 2D similarity (a camera's pixels)
    register back exactly, each bound at the surface point it came from, depth included."""
    from facebank.formats.maptoml import read_map, write_map

    bank = _grid_bank()
    V = bank.neutral.astype(np.float64)
    tri_ids, bary, on_mesh = _on_mesh(bank, 12, seed=2)
    names = [f"m{i}" for i in range(12)] + ["c0", "c1", "c2", "c3", "c4"]
    corr_vertices = [0, 11, 132, 143, 70]
    pts = np.vstack([on_mesh, V[corr_vertices]])
    a = np.radians(35.0)
    s, R, t = 0.05, np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]), np.array([3.0, -1.0])
    pixels = ((pts[:, :2] - t) @ R) / s  # x_model = s R x_px + t
    reg = register(bank, names, pixels, {n: v for n, v in zip(names[12:], corr_vertices)}, units="cm")
    assert reg.dims == 2 and reg.scale == pytest.approx(s, rel=1e-9)
    R3 = np.eye(3)
    R3[:2, :2] = R
    np.testing.assert_allclose(reg.rotation, R3, atol=1e-9)
    np.testing.assert_allclose(reg.translation, [3.0, -1.0, 0.0], atol=1e-9)
    assert reg.correspondence_rms < 1e-9 and reg.distance.max() < 1e-9
    np.testing.assert_allclose(reg.surface, pts, atol=1e-9)
    for k in range(12):
        got = dict(zip(reg.marker_map.markers[k].triangle, reg.marker_map.markers[k].barycentric))
        for vtx, w in zip(bank.triangles[tri_ids[k]].tolist(), bary[k]):
            assert got[vtx] == pytest.approx(w, abs=1e-9)
    back = read_map(write_map(tmp_path / "m.toml", reg.marker_map))
    np.testing.assert_allclose(back.registration.linear[:2, :2], s * R, atol=1e-9)  # what a 2D solve applies
    assert back.registration.fields["dims"] == 2
    np.testing.assert_allclose(back.registration.neutral["m3"], pts[3], atol=1e-9)  # depth from the surface
    np.testing.assert_allclose(back.bind(bank).points(bank.neutral), pts, atol=1e-6)


def test_register_2d_refuses_a_mirrored_image_stable_markers_and_warp():
    bank = _grid_bank()
    V = bank.neutral.astype(np.float64)
    corr = {"a": 0, "b": 11, "c": 132, "d": 143, "e": 70}
    xy = V[list(corr.values()), :2] * 40.0
    flipped = xy * [1, -1]  # image rows: y down
    with pytest.raises(FacebankError, match=r"^take.csv: the pairs fit a mirror image of the markers \(pair RMS "
                                            r"[0-9.e-]+ cm mirrored, [0-9.]+ as they are\): one image axis is flipped"):
        register(bank, list(corr), flipped, corr, units="cm", where="take.csv")
    reg = register(bank, list(corr), xy, corr, units="cm")
    assert reg.correspondence_rms < 1e-9
    with pytest.raises(FacebankError, match=r"^register: head stabilisation needs 3D markers"):
        register(bank, list(corr), xy, corr, units="cm", stable=["a", "b", "c"])
    with pytest.raises(FacebankError, match=r"^register: warp needs 3D markers"):
        register(bank, list(corr), xy, corr, units="cm", warp=True)
    with pytest.raises(FacebankError, match=r"neutral_markers must have shape \(5, 3\) or \(5, 2\), got \(5, 4\)"):
        register(bank, list(corr), np.zeros((5, 4)), corr, units="cm")


def test_register_on_the_ict_head_recovers_a_known_similarity(ict_bank, ict_landmarks):
    """Markers placed on ICT landmark vertices, moved by a known similarity, register back exactly."""
    lm = np.asarray(ict_landmarks["idx_to_landmark_verts"])
    V = ict_bank.neutral.astype(np.float64)
    picks = [8, 27, 30, 36, 45, 48, 54, 19, 24, 51, 57]
    names = [f"lm{i}" for i in picks]
    R = Rotation.from_euler("xyz", [5, -10, 3], degrees=True).as_matrix()
    s, t = 10.0, np.array([130.0, 720.0, 20.0])  # a performer in mm, standing elsewhere
    markers = s * V[lm[picks]] @ R.T + t
    corr = {n: int(lm[i]) for n, i in zip(names[:5], picks[:5])}
    reg = register(ict_bank, names, markers, corr, units="cm", marker_units="mm",
                   region=np.arange(9409))
    assert reg.scale == pytest.approx(1.0, rel=1e-6)  # 10 mm per cm: the same size once in cm
    np.testing.assert_allclose(reg.rotation, R.T, atol=1e-6)
    assert reg.distance.max() < 1e-4
    np.testing.assert_allclose(reg.marker_map.bind(ict_bank).points(ict_bank.neutral), V[lm[picks]], atol=1e-4)


def test_register_does_not_snap_or_warp_by_default():
    """A paired marker off the surface binds to its closest surface point, not to its paired vertex."""
    bank = _grid_bank(bump=False)
    markers = np.array([[0, 0, 0.0], [10, 0, 0], [0, 10, 0], [10, 10, 0], [5.0, 5.0, 0.4]])
    reg = register(bank, list("abcde"), markers, {"a": 0, "b": 132, "c": 11, "d": 143, "e": 78}, units="mm")
    e = reg.marker_map.markers[4]
    assert e.vertex is None
    np.testing.assert_allclose(reg.surface[4], [5.0, 5.0, 0.0], atol=0.3)  # the least-squares fit moves it a little
    snapped = register(bank, list("abcde"), markers, {"a": 0, "b": 132, "c": 11, "d": 143, "e": 78}, units="mm",
                       snap=True)
    assert snapped.marker_map.markers[4].vertex == 78


def test_read_pairs(tmp_path):
    from facebank.register import read_pairs

    (tmp_path / "lm.json").write_text('{"idx_to_landmark_verts": [5, 6, 7]}')
    p = tmp_path / "pairs.toml"
    p.write_text('landmarks = "lm.json"\nregion = [0, 100]\nstable = ["a", "b", "c"]\n'
                 '[pairs]\na = { landmark = 2 }\nb = { vertex = 40 }\nc = 41\n')
    pairs = read_pairs(p)
    assert pairs.vertices == {"a": 7, "b": 40, "c": 41}
    assert pairs.region == (0, 100) and pairs.stable == ("a", "b", "c")
    p.write_text('[pairs]\na = { landmark = 9 }\n')
    with pytest.raises(FacebankError, match="pairs.a: names a landmark but no landmark file"):
        read_pairs(p)
    (tmp_path / "vertex_indices.json").write_text("[1, 2]")
    with pytest.raises(FacebankError, match="pairs.a: landmark 9 is out of range 0..1"):
        read_pairs(p, bank_path=tmp_path)
    p.write_text('[pairs]\na = { vertex = -1 }\n')
    with pytest.raises(FacebankError, match="pairs.a: vertex must be an integer >= 0"):
        read_pairs(p)
    p.write_text('pair = 1\n[pairs]\na = 1\n')
    with pytest.raises(FacebankError, match=r"unknown keys \['pair'\]"):
        read_pairs(p)


def test_take_linear_aligns_another_take_of_the_performer():
    """A second take whose head frame is turned by a known rotation gets linear = s R Q^T."""
    from facebank.register import take_linear

    bank = _grid_bank()
    rng = np.random.default_rng(4)
    names = [f"m{i}" for i in range(8)]
    X = rng.uniform(0, 10, (8, 3))
    corr = {"m0": 0, "m1": 11, "m2": 132, "m3": 143}
    reg = register(bank, names, X, corr, units="cm", stable=["m0", "m1", "m2", "m3"])
    np.testing.assert_allclose(take_linear(reg.marker_map, names, X), reg.scale * reg.rotation, atol=1e-9)
    Q = Rotation.from_euler("xyz", [4, -7, 2], degrees=True).as_matrix()
    X2 = X @ Q.T + [1.0, 2.0, -3.0]  # the same face in a head frame turned by Q
    L2 = take_linear(reg.marker_map, names, X2)
    np.testing.assert_allclose(L2, reg.scale * reg.rotation @ Q.T, atol=1e-9)


def test_protocol_map_roundtrips_nested_tables(tmp_path):
    from facebank.calibrate import ratio_vector, with_ratios
    from facebank.formats.maptoml import read_map
    from facebank.formats.maptoml import write_map

    bank = _grid_bank(bump=False)
    markers = np.array([[0, 0, 0.0], [10, 0, 0], [0, 10, 0], [10, 10, 0], [3.3, 4.4, 0.7]])
    reg = register(bank, list("abcde"), markers, {"a": 0, "b": 132, "c": 11, "d": 143}, units="mm",
                   stable=["a", "b", "c"])
    mm = with_ratios(reg.marker_map, {"e": 1.25, "a": 1.0}, l1=0.03)
    back = read_map(write_map(tmp_path / "m.toml", mm))
    np.testing.assert_allclose(ratio_vector(back), [1, 1, 1, 1, 1.25])
    ref = back.extra["registration"]["neutral"]
    np.testing.assert_allclose(ref["e"], reg.transformed[4], atol=1e-8)
    assert back.extra["calibration"]["l1"] == 0.03


def test_shipped_animface_map_is_reproducible(ict_dir, animface_dir, tmp_path):
    """examples/animface-ict.toml is what examples/make_animface_map.py makes, and it binds every marker."""
    import subprocess
    import sys
    from pathlib import Path

    from facebank.calibrate import ratio_vector
    from facebank.formats.c3d import read_c3d
    from facebank.formats.maptoml import read_map

    repo = Path(__file__).resolve().parents[1]
    shipped = repo / "examples" / "animface-ict.toml"
    out = tmp_path / "map.toml"
    subprocess.run([sys.executable, str(repo / "examples" / "make_animface_map.py"), "--shared",
                    str(ict_dir.parent), "-o", str(out)], check=True, capture_output=True)
    mmap, again = read_map(shipped), read_map(out)
    assert mmap.names == again.names
    for a, b in zip(mmap.markers, again.markers):  # numerically, not byte for byte (BLAS differ)
        assert (a.vertex, a.triangle) == (b.vertex, b.triangle), a.name
        np.testing.assert_allclose(a.barycentric or (1, 0, 0), b.barycentric or (1, 0, 0), atol=1e-6)
        assert a.gain == (1.0, 1.0, 1.0)  # the protocol leaves gains at 1
    # the alternation stops when no ratio moves by 1e-3: ratios agree to a few times that
    np.testing.assert_allclose(ratio_vector(mmap), ratio_vector(again), atol=5e-3)
    take = read_c3d(animface_dir / "CheeksMoCap.c3d")
    assert set(mmap.names) == set(take.names) and len(mmap.names) == 41
    assert mmap.extra["stabilise"]["markers"] == ["ForeHead_L", "ForeHead_M", "ForeHead_R", "NoseTop"]
    m = dict(zip(mmap.names, ratio_vector(mmap)))
    c = mmap.calibration["centre"]  # the performer's typical ratio (1.15)
    assert 1.0 < c < 1.3
    assert 0.8 < m["Chin"] / c < 1.3 and m["Mouth_Up"] / c > 1.2  # the jaw moves like the rest, the upper lip more


def test_register_cli_on_the_animface_take(ict_dir, animface_dir, tmp_path):
    from pathlib import Path

    from facebank.cli import main
    from facebank.formats.maptoml import read_map

    repo = Path(__file__).resolve().parents[1]
    out = tmp_path / "reg.toml"
    rc = main(["register", str(animface_dir / "CheeksMoCap.c3d"), "--bank", str(ict_dir), "--neutral",
               "generic_neutral_mesh", "--pairs", str(repo / "examples" / "animface-ict-pairs.toml"), "-o", str(out)])
    assert rc == 0
    mm = read_map(out)
    assert len(mm.names) == 41 and all(e.vertex is None for e in mm.markers)  # no snapping
    assert 0.85 < mm.extra["registration"]["scale"] < 0.92
    assert main(["register", str(animface_dir / "CheeksMoCap.c3d"), "--bank", str(ict_dir), "--pairs",
                 str(tmp_path / "none.toml"), "-o", str(out)]) == 2


# ------------------------------------------------------------------------------------------------
# 2D takes end to end on real mocap: the AnimFace Cheeks take seen by an orthographic camera
# ------------------------------------------------------------------------------------------------

def _front_distances(bank, ref, other) -> tuple[np.ndarray, np.ndarray]:
    """Distance (mm) between two maps' bound points, and which markers' bound triangles (in ``ref``)
    face the camera within about 40 degrees (normal z > 0.75): the front of the face."""
    V = bank.neutral.astype(np.float64)
    tri = np.array([e.triangle for e in ref.markers])
    n = np.cross(V[tri[:, 1]] - V[tri[:, 0]], V[tri[:, 2]] - V[tri[:, 0]])
    front = n[:, 2] / np.linalg.norm(n, axis=1) > 0.75
    d = np.linalg.norm(ref.bind(bank).points(bank.neutral) - other.bind(bank).points(bank.neutral), axis=1)
    return 10.0 * d, front


def test_a_2d_take_registers_near_the_3d_registration(ict_dir, ict_bank, animface_dir):
    """The Cheeks take with z dropped, and the take seen along the model's z through a known image
    similarity (pixels): every front marker binds within a few mm of the 3D registration's point (the 3D
    one binds the closest point to a marker 3-4 mm off the skin, the 2D one the point behind it along z),
    and the known similarity comes back."""
    import dataclasses
    from pathlib import Path

    from facebank.formats.c3d import read_c3d
    from facebank.register import read_pairs, register_take

    pairs = read_pairs(Path(__file__).resolve().parents[1] / "examples" / "animface-ict-pairs.toml",
                       bank_path=ict_dir)
    take = read_c3d(animface_dir / "CheeksMoCap.c3d")
    r3 = register_take(ict_bank, take, pairs)
    flat = dataclasses.replace(take, positions=take.positions[:, :, :2].copy())
    r2 = register_take(ict_bank, flat, pairs)
    assert r2.dims == 2 and not r2.marker_map.stabilise and r2.marker_map.registration.fields["dims"] == 2
    assert r2.distance.max() == 0  # every marker is over the face
    d, front = _front_distances(ict_bank, r3.marker_map, r2.marker_map)
    assert front.sum() >= 18 and d[front].max() < 6.5 and np.median(d[front]) < 3.0, d[front]
    # the take in the model's axes (the 3D registration's rotation), then into pixels: 3 px/mm, 20 deg, shifted
    a = np.radians(20.0)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    model = take.positions.astype(np.float64) @ r3.rotation.T
    px = 3.0 * model[:, :, :2] @ R.T + [320.0, 240.0]
    rp = register_take(ict_bank, dataclasses.replace(take, positions=px.astype(np.float32), units="px"), pairs)
    # cm per px: the 3D scale (cm per cm) / 3 / 10; measured 1.1 % off: the pixel take's density neutral has a
    # 3 px (1 mm) kernel against the 3D take's 3 mm, and each marker keeps the densest of its peaks
    assert rp.scale == pytest.approx(r3.scale / 30.0, rel=0.015)
    turn = np.degrees(np.arctan2(rp.rotation[1, 0], rp.rotation[0, 0]))
    assert turn == pytest.approx(-20.0, abs=1.0)
    d, front = _front_distances(ict_bank, r3.marker_map, rp.marker_map)
    assert d[front].max() < 6.5 and np.median(d[front]) < 3.0, d[front]


def test_2d_takes_register_calibrate_and_solve_from_the_command_line(ict_dir, animface_dir, tmp_path, capsys):
    """`facebank register` and `facebank calibrate` on 2D CSV takes, then `facebank solve --report` with a
    `[solve] dims = 2` character: the report's residual is the image-plane one computed here by hand."""
    import dataclasses
    import json
    from pathlib import Path

    from facebank.character import load_character
    from facebank.cli import main
    from facebank.formats import read_take
    from facebank.formats.c3d import read_c3d
    from facebank.formats.csvtake import write_csv_take
    from facebank.formats.maptoml import read_map
    from facebank.pipeline import FramePipeline

    repo = Path(__file__).resolve().parents[1]
    for name, frames in (("CheeksMoCap", None), ("EyebrowsMoCap", 480)):
        t = read_c3d(animface_dir / f"{name}.c3d")
        t = t if frames is None else dataclasses.replace(t, positions=t.positions[:frames], times=t.times[:frames])
        write_csv_take(tmp_path / f"{name}.csv", dataclasses.replace(t, positions=t.positions[:, :, :2].copy()))
    cheeks, brows, mp = tmp_path / "CheeksMoCap.csv", tmp_path / "EyebrowsMoCap.csv", tmp_path / "map2d.toml"
    pairs = str(repo / "examples" / "animface-ict-pairs.toml")
    bank_args = ["--bank", str(ict_dir), "--neutral", "generic_neutral_mesh", "--pairs", pairs]
    assert main(["register", str(cheeks), *bank_args, "-o", str(mp)]) == 0
    out = capsys.readouterr().out
    assert "2D similarity onto the bank's front view" in out and "stable markers are not used" in out
    assert read_map(mp).registration.fields["dims"] == 2 and not read_map(mp).stabilise
    char = (repo / "examples" / "animface-ict-character.toml").read_text()
    char = char.replace('map = "animface-ict.toml"', 'map = "map2d.toml"').replace(
        'source = "../../shared/data/ict-facekit"', f'source = "{ict_dir}"').replace("[solve]\n", "[solve]\ndims = 2\n")
    (tmp_path / "char2d.toml").write_text(char)
    assert main(["calibrate", str(mp), str(brows), "--character", str(tmp_path / "char2d.toml"), "-o", str(mp)]) == 0
    ratios = read_map(mp).calibration["ratios"]
    assert set(ratios) == set(read_map(mp).names) and len(set(ratios.values())) > 5  # fitted, not left at 1
    assert main(["solve", str(tmp_path / "char2d.toml"), str(cheeks), "-o", str(tmp_path / "o"), "--report"]) == 0
    summary = json.loads((tmp_path / "o" / "report" / "summary.json").read_text())
    assert summary["residual_axes"] == "2D image plane (x, y)"
    # by hand: the bank's x, y motion at each bound point (times its ratio) under the solved weights
    pipe = FramePipeline.from_character(load_character(tmp_path / "char2d.toml"))
    res = pipe.take(read_take(cheeks))
    a = res.binding.points(res.fit_bank.deltas).astype(np.float64) * res.binding.scales[None, :, None]
    fit = np.einsum("tn,nkd->tkd", res.weights, a)  # (T, K, 3) cm
    miss = fit[:, :, :2] - res.face_displacements
    rms_mm = 10 * float(np.sqrt(np.mean((miss ** 2).sum(axis=2))))
    assert summary["residual_rms_mm"] == pytest.approx(rms_mm, rel=1e-6)
    with_depth = 10 * float(np.sqrt(np.mean((miss ** 2).sum(axis=2) + fit[:, :, 2] ** 2)))
    assert with_depth > 1.1 * rms_mm  # what counting the unobserved depth would have shown
    rows = (tmp_path / "o" / "confidence.csv").read_text().splitlines()
    assert rows[0] == "frame,time,seen,residual_mm,held"
    col = np.array([float(r.split(",")[3]) for r in rows[1:]])
    np.testing.assert_allclose(col, 10 * res.confidence.residual, rtol=1e-5)
    # wrong inputs: one line naming the file
    t = read_take(cheeks)
    mirrored = tmp_path / "mirrored.csv"
    write_csv_take(mirrored, dataclasses.replace(t, positions=t.positions * np.float32([1, -1])))
    capsys.readouterr()
    assert main(["register", str(mirrored), *bank_args, "-o", str(tmp_path / "m.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"facebank register: error: {mirrored}: the pairs fit a mirror")
    assert main(["calibrate", str(mp), str(brows), "--character", str(tmp_path / "char2d.toml"), "--pitch",
                 "-o", str(tmp_path / "p.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"facebank calibrate: error: {brows}: the motion pitch")
