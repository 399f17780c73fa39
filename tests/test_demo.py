"""The embedded demo: mesh, expressions, marker map, script and take."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facebank import Bank, FacebankError, MarkerMap, Take
from facebank.demo import (DEMO_EXPRESSIONS, Demo, build_demo, demo_bank, demo_head_pose, demo_map,
                           demo_script, demo_take)

MIRROR = np.array([-1.0, 1.0, 1.0])


@pytest.fixture(scope="module")
def bank() -> Bank:
    return demo_bank()


@pytest.fixture(scope="module")
def marker_map(bank) -> MarkerMap:
    return demo_map(bank)


@pytest.fixture(scope="module")
def demo() -> Demo:
    return build_demo()


def _mirror_index(points: np.ndarray) -> np.ndarray:
    """For each point, the index of the point at its mirror image across x = 0."""
    dist, idx = cKDTree(points).query(points * MIRROR)
    assert dist.max() < 1e-5
    return idx


def test_mesh_is_a_head(bank):
    assert bank.n_vertices >= 2000
    assert bank.uvs is not None and bank.uvs.shape == (bank.n_vertices, 2)
    lo, hi = bank.neutral.min(axis=0), bank.neutral.max(axis=0)
    width, height, depth = hi - lo
    assert 14 < width < 18 and 20 < height < 26 and 18 < depth < 24  # cm
    # the nose tip is the most forward point, on the midline
    tip = bank.neutral[np.argmax(bank.neutral[:, 2])]
    assert abs(tip[0]) < 1e-6 and -5 < tip[1] < -2
    # a closed surface: every edge belongs to exactly two triangles
    t = bank.triangles
    edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)


def test_mesh_is_mirror_symmetric(bank):
    mirror = _mirror_index(bank.neutral.astype(np.float64))
    # faces too: the mirrored triangle set equals the triangle set (fan diagonals mirrored)
    tris = {tuple(sorted(tri)) for tri in bank.triangles.tolist()}
    assert {tuple(sorted(mirror[tri])) for tri in bank.triangles.tolist()} == tris


def test_expressions_named_and_sized(bank):
    assert bank.n_expressions >= 20
    assert bank.names == DEMO_EXPRESSIONS
    for name in ("jawOpen", "jawLeft", "jawRight", "mouthPucker", "mouthFunnel", "mouthSmile_L",
                 "mouthSmile_R", "mouthFrown_L", "eyeBlink_L", "eyeBlink_R", "eyeWide_L",
                 "browInnerUp_L", "browDown_R", "browOuterUp_L", "cheekPuff_R", "noseSneer_L"):
        assert name in bank.names
    peak = np.linalg.norm(bank.deltas, axis=2).max(axis=1)
    assert np.all(peak >= 0.3) and np.all(peak <= 2.0), dict(zip(bank.names, peak.round(3)))


def test_left_right_pairs_mirror(bank):
    mirror = _mirror_index(bank.neutral.astype(np.float64))
    pairs = [(n, n[:-2] + "_R") for n in bank.names if n.endswith("_L")]
    pairs += [("jawLeft", "jawRight"), ("mouthLeft", "mouthRight")]
    assert len(pairs) >= 10
    for left, right in pairs:
        dl, dr = bank.deltas[bank.index(left)], bank.deltas[bank.index(right)]
        np.testing.assert_allclose(dl, dr[mirror] * MIRROR, atol=1e-5, err_msg=f"{left} vs {right}")
        # _L shapes act on the character's left, x > 0
        if left.endswith("_L"):
            moved = np.linalg.norm(dl, axis=1)
            assert (moved * bank.neutral[:, 0]).sum() > 0, left


def test_expressions_are_physical(bank):
    n = bank.neutral

    def at(x, y):  # front vertex nearest to (x, y)
        return int(np.argmin(np.where(n[:, 2] > 0, (n[:, 0] - x) ** 2 + (n[:, 1] - y) ** 2, np.inf)))

    d = {name: bank.deltas[i] for i, name in enumerate(bank.names)}
    chin, lip_up = at(0, -9.5), at(0, -6.15)
    assert d["jawOpen"][chin, 1] < -0.8 and d["jawOpen"][chin, 2] < 0  # chin down and back
    assert np.linalg.norm(d["jawOpen"][lip_up]) < 0.2  # the upper lip stays
    assert d["eyeBlink_L"][at(3.2, 1.4), 1] < -0.5  # upper lid closes down
    corner = at(2.6, -6.6)
    assert d["mouthSmile_L"][corner, 1] > 0.3 and d["mouthFrown_L"][corner, 1] < -0.3
    assert d["browInnerUp_L"][at(1.6, 2.6), 1] > 0.3 and d["browDown_L"][at(2.6, 2.6), 1] < -0.3
    assert d["mouthPucker"][lip_up, 2] > 0.3
    far = n[:, 2] < -2  # the back of the head never moves
    assert np.abs(bank.deltas[:, far]).max() < 1e-3


def test_marker_map(bank, marker_map):
    names = marker_map.names
    assert 30 <= len(names) <= 45 and len(set(names)) == len(names) and marker_map.units == "cm"
    for name in ("Brow_L_Inner", "Brow_R_Inner", "Lip_Upper", "Lip_Lower", "Forehead_M", "Chin",
                 "Mouth_L", "Mouth_R", "Eyelid_L_Upper", "Eyelid_R_Lower", "Nose_Tip"):
        assert name in names
    assert any(m.triangle is not None for m in marker_map.markers)
    assert any(m.vertex is not None for m in marker_map.markers)
    assert all(m.gain == (1.0, 1.0, 1.0) for m in marker_map.markers)
    assert {m.weight for m in marker_map.markers} <= {0.5, 1.0}
    binding = marker_map.bind(bank)
    points = binding.points(bank.neutral)
    # markers sit on the face, and the _R set mirrors the _L set
    assert np.all(points[:, 2] > 3)
    for i, name in enumerate(names):
        other = "_".join({"L": "R", "R": "L"}.get(p, p) for p in name.split("_"))
        np.testing.assert_allclose(points[names.index(other)], points[i] * MIRROR, atol=1e-4, err_msg=name)


def test_every_expression_is_identifiable(bank, marker_map):
    binding = marker_map.bind(bank)
    A = binding.design(bank) * binding.row_weights()[:, None]
    assert A.shape == (3 * binding.n_markers, bank.n_expressions)
    assert np.linalg.matrix_rank(A) == bank.n_expressions
    assert np.linalg.cond(A) < 60


def test_script(bank):
    w = demo_script(bank.names, 600, 60.0, 0)
    assert w.shape == (600, bank.n_expressions) and w.dtype == np.float64
    assert w.min() >= 0.0 and w.max() <= 1.0
    assert np.all(w[:30] == 0)  # 0.5 s of neutral first
    # every shape is used, and each rests at zero most of the time
    assert np.all(w.max(axis=0) > 0.1)
    assert np.all((w < 1e-6).mean(axis=0) > 0.5)
    # smooth: no jumps larger than a fast blink's per-frame step
    assert np.abs(np.diff(w, axis=0)).max() < 0.4
    # left and right differ
    il, ir = bank.index("mouthSmile_L"), bank.index("mouthSmile_R")
    assert not np.allclose(w[:, il], w[:, ir])
    np.testing.assert_array_equal(w, demo_script(bank.names, 600, 60.0, 0))
    assert not np.array_equal(w, demo_script(bank.names, 600, 60.0, 1))


def test_script_on_other_names():
    names = ("jawOpen", "eyeBlink_L", "someCustomShape", "mouthClose")
    w = demo_script(names, 900, 30.0, 3)
    assert w.shape == (900, 4) and np.all(w.max(axis=0) > 0.1)


def test_take(demo):
    take = demo.take
    assert isinstance(take, Take)
    assert take.units == "mm" and take.rate == 60.0 and take.dims == 3
    assert take.positions.shape == (600, len(demo.marker_map.names), 3)
    assert take.positions.dtype == np.float32
    assert take.names == demo.marker_map.names
    assert demo.true_weights.shape == (600, demo.bank.n_expressions)
    assert demo.head_pose is None
    lost = ~take.mask
    assert 0.003 < lost.mean() < 0.02
    assert not lost[0].any()
    # gaps are runs of a few frames, not single dropped samples
    starts = (lost[1:] & ~lost[:-1]).sum()
    assert lost.sum() / max(starts, 1) >= 3
    # positions in mm: the face is about 150-250 mm across
    extent = np.nanmax(take.positions, axis=(0, 1)) - np.nanmin(take.positions, axis=(0, 1))
    assert 80 < extent[0] < 200 and 120 < extent[1] < 250


def test_take_noise_level(bank, marker_map):
    w = demo_script(bank.names, 300, 60.0, 0)
    clean = demo_take(bank, marker_map, w, seed=0, noise_mm=0.0, occlusion=0.0)
    noisy = demo_take(bank, marker_map, w, seed=0, noise_mm=0.3, occlusion=0.0)
    err = (noisy.positions - clean.positions).astype(np.float64)
    assert abs(err.std() - 0.3) < 0.01 and abs(err.mean()) < 0.01


def test_deterministic_by_seed():
    a, b, c = build_demo(seed=4, frames=120), build_demo(seed=4, frames=120), build_demo(seed=5, frames=120)
    np.testing.assert_array_equal(a.take.positions, b.take.positions)
    np.testing.assert_array_equal(a.true_weights, b.true_weights)
    assert not np.array_equal(a.true_weights, c.true_weights)


def test_noise_free_take_is_exact(bank, marker_map):
    w = demo_script(bank.names, 240, 60.0, 2)
    take = demo_take(bank, marker_map, w, seed=0, noise_mm=0.0, occlusion=0.0)
    assert np.isfinite(take.positions).all()
    binding = marker_map.bind(bank)
    for f in (0, 60, 123, 239):  # through a full rebuild, not the take's own path
        mesh = bank.neutral.astype(np.float64) + np.tensordot(w[f], bank.deltas.astype(np.float64), axes=1)
        # float32 millimetres: about 6e-7 cm at this head's size (measured 7.6e-7)
        np.testing.assert_allclose(take.positions[f] / 10.0, binding.points(mesh), atol=5e-6)


def test_head_motion():
    d = build_demo(frames=300, head_motion=True, noise_mm=0.0, occlusion=0.0)
    pose = d.head_pose
    assert pose.shape == (300, 4, 4)
    np.testing.assert_allclose(pose[0], np.eye(4), atol=1e-12)
    rot = pose[:, :3, :3]
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    angle = np.degrees(np.arccos(np.clip((np.trace(rot, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert 0.5 < angle.max() < 10
    # undoing the pose gives back the still take
    still = build_demo(frames=300, noise_mm=0.0, occlusion=0.0).take.positions.astype(np.float64)
    moved = d.take.positions.astype(np.float64)
    back = np.einsum("tji,tkj->tki", rot, moved - pose[:, None, :3, 3])
    np.testing.assert_allclose(back, still, atol=1e-3)
    np.testing.assert_array_equal(demo_head_pose(300, 60.0, 0), pose)


def test_bad_arguments(bank, marker_map):
    w = np.zeros((10, bank.n_expressions))
    with pytest.raises(FacebankError, match=r"weights must have shape \(T, 33\), got \(10, 5\)"):
        demo_take(bank, marker_map, w[:, :5])
    with pytest.raises(FacebankError, match=r"occlusion must be in \[0, 1\), got 1.5"):
        demo_take(bank, marker_map, w, occlusion=1.5)
    with pytest.raises(FacebankError, match="noise_mm must be >= 0, got -1"):
        demo_take(bank, marker_map, w, noise_mm=-1)
    with pytest.raises(FacebankError, match="frames must be >= 1, got 0"):
        build_demo(frames=0)
    with pytest.raises(FacebankError, match="even column count >= 16 and >= 8 rows, got 15 x 40"):
        demo_bank(resolution=(15, 40))


def _displacements(take: Take) -> np.ndarray:
    cm = take.to_units("cm").positions.astype(np.float64)
    return (cm - cm[0]).reshape(take.n_frames, -1)


def test_noise_free_take_solves_to_true_weights(demo):
    solve = pytest.importorskip("facebank.solve")
    d = build_demo(frames=600, noise_mm=0.0)  # occlusions kept: NaN rows drop out of the solve
    solver = solve.Solver.from_binding(d.bank, d.binding)
    result = solver.solve_take(_displacements(d.take))
    assert result.success, result.message
    # only the float32 storage of the take's positions stands between them (measured 8.0e-6)
    assert np.abs(result.weights - d.true_weights).max() < 1e-4


def test_noisy_take_solves_close(demo):
    solve = pytest.importorskip("facebank.solve")
    solver = solve.Solver.from_binding(demo.bank, demo.binding)
    result = solver.solve_take(_displacements(demo.take))
    assert result.success, result.message
    rms = np.sqrt(np.mean((result.weights - demo.true_weights) ** 2))
    assert rms < 0.05  # 0.3 mm noise, frame 0 (itself noisy) as the neutral; 0.0445 at seed 0
