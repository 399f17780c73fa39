"""Head stabilisation: Kabsch known answers, gaps, degenerate frames, the AnimFace takes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from facebank.errors import FacebankError
from facebank.stabilise import apply_poses, head_poses, kabsch, stabilise
from facebank.take import Take

STABLE = ["ForeHead_L", "ForeHead_M", "ForeHead_R", "NoseTop"]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_kabsch_recovers_a_known_rigid_motion(seed):
    rng = np.random.default_rng(seed)
    P = rng.standard_normal((6, 3)) * 10
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.standard_normal(3) * 5
    Q = P @ R.T + t
    R2, t2 = kabsch(P, Q)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-8)
    assert np.linalg.det(R2) == pytest.approx(1.0)


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(3)
    P = rng.standard_normal((5, 3))
    Q = P * np.array([-1.0, 1.0, 1.0])  # a mirror image: the best proper rotation, not the mirror
    R, _ = kabsch(P, Q)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_kabsch_weights_ignore_an_outlier():
    rng = np.random.default_rng(4)
    P = rng.standard_normal((5, 3))
    R = Rotation.from_euler("xyz", [10, -5, 20], degrees=True).as_matrix()
    Q = P @ R.T
    Q[4] += 100.0
    R2, _ = kabsch(P, Q, weights=np.array([1, 1, 1, 1, 0.0]))
    np.testing.assert_allclose(R2, R, atol=1e-9)


def test_kabsch_rejects_bad_shapes():
    with pytest.raises(FacebankError, match="shape"):
        kabsch(np.zeros((4, 3)), np.zeros((4, 2)))
    with pytest.raises(FacebankError, match="at least 3"):
        kabsch(np.zeros((2, 3)), np.zeros((2, 3)))


def _moving_head(t=60, seed=0):
    """A rigid head (4 stable + 3 moving markers) turning and translating; returns take, true poses."""
    rng = np.random.default_rng(seed)
    base = rng.standard_normal((7, 3)) * 50
    angles = np.stack([np.linspace(0, 5, t), np.sin(np.linspace(0, 3, t)) * 3, np.zeros(t)], 1)
    R = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
    tr = np.stack([np.linspace(0, 15, t), np.zeros(t), np.cos(np.linspace(0, 2, t)) * 4 - 4], 1)
    local = np.repeat(base[None], t, axis=0)
    local[:, 4:] += np.sin(np.arange(t))[:, None, None] * 3  # expression motion of the non-stable markers
    pos = np.einsum("bij,bkj->bki", R, local) + tr[:, None]
    names = ("s0", "s1", "s2", "s3", "a", "b", "c")
    return Take(names=names, positions=pos, rate=60.0), R, tr, local


def test_stabilise_removes_a_known_head_motion():
    take, R, tr, local = _moving_head()
    out, poses = stabilise(take, ["s0", "s1", "s2", "s3"])
    np.testing.assert_allclose(poses[:, :3, :3], R, atol=1e-5)
    np.testing.assert_allclose(poses[:, :3, 3], tr, atol=1e-3)
    np.testing.assert_allclose(out.positions, local, atol=2e-3)
    assert out.names == take.names and out.positions.dtype == np.float32
    back = apply_poses(out.positions, poses)
    np.testing.assert_allclose(back, take.positions, atol=2e-3)


def test_gaps_and_held_frames():
    take, R, tr, local = _moving_head()
    pos = take.positions.copy()
    pos[10, 0] = np.nan  # 3 stable markers left: still fitted
    pos[20, 0:2] = np.nan  # 2 left: pose of frame 19 held
    pos[30, 5] = np.nan  # a gap in a moving marker stays a gap
    take = take.with_positions(pos)
    with pytest.warns(UserWarning, match="1 of 60 frames"):
        out, poses = stabilise(take, ["s0", "s1", "s2", "s3"])
    hp = head_poses(take, ["s0", "s1", "s2", "s3"])
    assert hp.held.tolist().count(True) == 1 and hp.held[20]
    assert hp.n_used[10] == 3
    np.testing.assert_allclose(poses[10, :3, :3], R[10], atol=1e-5)
    np.testing.assert_array_equal(poses[20], poses[19])
    assert np.isnan(out.positions[30, 5]).all()
    assert np.isnan(out.positions[20, 0:2]).all()


def test_collinear_stable_markers_are_degenerate():
    pos = np.zeros((3, 4, 3))
    pos[:, :3, 0] = [0.0, 1.0, 2.0]  # three points on a line
    pos[:, 3] = [0.0, 5.0, 0.0]
    pos[1, 3] = np.nan
    take = Take(names=("a", "b", "c", "d"), positions=pos, rate=30.0)
    hp = head_poses(take, ["a", "b", "c", "d"])
    assert hp.held.tolist() == [False, True, False]
    with pytest.raises(FacebankError, match=r"reference frame 1 has 3 valid stable markers"):
        head_poses(take, ["a", "b", "c", "d"], reference=1)


def test_bad_arguments():
    take, *_ = _moving_head(t=5)
    with pytest.raises(FacebankError, match=r"stable markers \['nope'\] are not in the take"):
        stabilise(take, ["s0", "s1", "nope"])
    with pytest.raises(FacebankError, match="at least 3 distinct"):
        stabilise(take, ["s0", "s1"])
    with pytest.raises(FacebankError, match="reference frame 9"):
        stabilise(take, ["s0", "s1", "s2"], reference=9)


@pytest.mark.parametrize("stem", ["CheeksMoCap", "EyebrowsMoCap"])
def test_animface_head_motion(animface_dir, stem):
    from facebank.formats.c3d import read_c3d

    take = read_c3d(animface_dir / f"{stem}.c3d")
    hp = head_poses(take, STABLE)
    out, poses = stabilise(take, STABLE)
    assert not hp.held.any()
    # the takes carry a few degrees and about a centimetre of head motion (see the data's NOTICE)
    assert 1.0 < hp.rotation_deg.max() < 10.0
    shift = np.linalg.norm(hp.displacement(hp.centroid), axis=1).max()
    assert 2.0 < shift < 40.0
    # the stable markers themselves are nearly still after stabilisation (skin slides a little)
    idx = [take.names.index(n) for n in STABLE]
    still = np.linalg.norm(out.positions[:, idx] - out.positions[0, idx], axis=2).max()
    raw = np.linalg.norm(take.positions[:, idx] - take.positions[0, idx], axis=2).max()
    assert still < 0.4 * raw
    assert np.nanmax(hp.rms) < 6.0  # mm; the forehead skin rides up with the brows in Eyebrows
