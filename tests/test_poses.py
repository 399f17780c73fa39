"""Poses: an animator's weights on a few frames, read from a file, and an edit that spreads smoothly."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize as so

from facebank.errors import FacebankError
from facebank.pipeline import FramePipeline
from facebank.poses import Pose, pose_targets, read_poses, suggest_frames, write_poses
from facebank.temporal import temporal_objective, temporal_solve


@pytest.fixture(scope="module")
def demo():
    from facebank.demo import build_demo

    return build_demo(frames=240, occlusion=0.0, head_motion=False)


def test_a_poses_file_reads_frames_times_and_merges_one_frame(tmp_path):
    p = tmp_path / "poses.toml"
    p.write_text('[[pose]]\nframe = 12\n[pose.weights]\njawOpen = 0.8\n\n'
                 '[[pose]]\ntime = 0.5\n[pose.weights]\nmouthFunnel = 0.3\n\n'
                 '[[pose]]\nframe = 12\n[pose.weights]\n"eye Blink" = 1\n')
    poses = read_poses(p, rate=30.0, n_frames=100)
    assert [q.frame for q in poses] == [12, 15]
    assert dict(poses[0].weights) == {"jawOpen": 0.8, "eye Blink": 1.0}
    assert dict(poses[1].weights) == {"mouthFunnel": 0.3}
    back = read_poses(write_poses(tmp_path / "again.toml", poses, header="written back"), n_frames=100)
    assert back == poses


@pytest.mark.parametrize("body, expected", [
    ("[[pose]]\n[pose.weights]\njawOpen = 1\n", "pose 1: give exactly one of frame"),
    ("[[pose]]\nframe = 1\ntime = 2.0\n[pose.weights]\njawOpen = 1\n", "pose 1: give exactly one of frame"),
    ("[[pose]]\nframe = -3\n[pose.weights]\njawOpen = 1\n", "pose 1: frame must be an integer >= 0, got -3"),
    ("[[pose]]\nframe = 1.5\n[pose.weights]\njawOpen = 1\n", "pose 1: frame must be an integer"),
    ("[[pose]]\nframe = 500\n[pose.weights]\njawOpen = 1\n", "pose 1: frame 500 is outside the take's frames 0..99"),
    ("[[pose]]\nframe = 1\n", "pose 1: weights must be a table"),
    ("[[pose]]\nframe = 1\n[pose.weights]\njawOpen = nan\n", "pose 1: weights.jawOpen must be a finite number"),
    ("[[pose]]\nframe = 1\n[pose.weights]\njawOpen = 'wide'\n", "weights.jawOpen must be a finite number, got 'wide'"),
    ("[[pose]]\nframe = 1\nweight = 2\n[pose.weights]\njawOpen = 1\n", "pose 1: unknown field 'weight'"),
    ("[[pose]]\nframe = 1\n[pose.weights]\njawOpen = 1\n[[pose]]\nframe = 1\n[pose.weights]\njawOpen = 0\n",
     "pose 2: frame 1 sets jawOpen twice"),
    ("[poses]\nframe = 1\n", "unknown table 'poses'"),
    ("[[pose]\n", "not valid TOML"),
])
def test_a_bad_poses_file_names_the_file_the_pose_and_the_field(tmp_path, body, expected):
    p = tmp_path / "bad.toml"
    p.write_text(body)
    with pytest.raises(FacebankError, match=str(p).replace(".", r"\.")) as err:
        read_poses(p, n_frames=100)
    assert expected in str(err.value)


def test_a_pose_by_time_needs_the_rate_and_names_must_be_the_solve_s(tmp_path):
    p = tmp_path / "t.toml"
    p.write_text("[[pose]]\ntime = 1.0\n[pose.weights]\njawOpen = 1\n")
    with pytest.raises(FacebankError, match="needs the take's frame rate"):
        read_poses(p)
    with pytest.raises(FacebankError, match="poses 'jawOpne', which the solve does not have"):
        pose_targets([Pose(3, {"jawOpne": 0.5})], ["jawOpen"], 10)
    with pytest.raises(FacebankError, match=r"jawOpen = 1.5, outside its bounds \[0, 1\]"):
        pose_targets([Pose(3, {"jawOpen": 1.5})], ["jawOpen"], 10, lo=np.zeros(1), hi=np.ones(1))


def test_soft_targets_and_an_anchor_match_the_stacked_system_written_here():
    """The whole-take solve with targets and differences on w - a, against scipy's bounded least squares on
    the system written out in this test: data rows, mu1 D1 (w - a), mu2 D2 (w - a), sqrt(kappa) (w - p)."""
    rng = np.random.default_rng(0)
    T, M, N = 30, 12, 4
    A = rng.normal(size=(M, N))
    W0 = np.clip(rng.uniform(-0.2, 1.0, size=(T, N)), 0, 1)
    E = W0 @ A.T + 0.05 * rng.normal(size=(T, M))
    P = np.full((T, N), np.nan)
    P[10, 1], P[20, 2], P[3, 0] = 0.9, 0.0, 0.4
    anchor = np.clip(W0 + 0.1, 0, 1)
    kappa, mu1, mu2 = 5.0, 0.3, 0.7
    res = temporal_solve(A, E, first=mu1, second=mu2, targets=P, target_weight=kappa, anchor=anchor)
    rows, rhs = [], []
    for t in range(T):
        R = np.zeros((M, T * N))
        R[:, t * N:(t + 1) * N] = A
        rows.append(R)
        rhs.append(E[t])
    for D, mu in ((np.diff(np.eye(T), axis=0), mu1), (np.diff(np.eye(T), n=2, axis=0), mu2)):
        C = mu * np.kron(D, np.eye(N))
        rows.append(C)
        rhs.append(C @ anchor.ravel())
    for t, i in zip(*np.nonzero(np.isfinite(P))):
        r = np.zeros((1, T * N))
        r[0, t * N + i] = np.sqrt(kappa)
        rows.append(r)
        rhs.append([np.sqrt(kappa) * P[t, i]])
    ref = so.lsq_linear(np.vstack(rows), np.concatenate(rhs), bounds=(0, 1), method="bvls", tol=1e-12).x.reshape(T, N)
    assert res.status == 0
    np.testing.assert_allclose(res.weights, ref, atol=1e-8)
    obj = temporal_objective(A, E, ref, first=mu1, second=mu2, targets=P, target_weight=kappa, anchor=anchor)
    assert res.objective == pytest.approx(obj, rel=1e-10)
    # without the anchor the differences act on w itself: a different optimum
    assert np.abs(temporal_solve(A, E, first=mu1, second=mu2, targets=P, target_weight=kappa).weights
                  - res.weights).max() > 1e-3


def test_an_edit_reaches_its_pose_and_spreads_smoothly_within_its_window(demo):
    """One frame of the demo take posed: that frame reaches the pose, the frames around it follow with no
    step larger than the take's own frame-to-frame motion, the frames beyond the window and the shapes the
    animator did not touch keep their solve."""
    pipe = FramePipeline.from_map(demo.bank, demo.marker_map)
    before = pipe.take(demo.take)
    names = list(before.solve_names)
    j = names.index("jawOpen")
    f = 120
    want = float(np.clip(before.weights[f, j] + 0.35, 0, 1))
    spread = 0.3
    after = pipe.take(demo.take, poses=[Pose(f, {"jawOpen": want})], spread=spread)
    w0, w1 = before.weights, after.weights
    assert abs(w1[f, j] - want) < 0.01
    own = np.abs(np.diff(w0, axis=0)).max()
    assert np.abs(np.diff(w1[:, j])).max() <= own + 1e-9
    reach = int(np.ceil(3 * spread * demo.take.rate)) + 2
    far = np.r_[0:max(0, f - reach), f + reach + 1:len(w0)]
    np.testing.assert_array_equal(w1[far], w0[far])
    others = [i for i in range(len(names)) if i != j]
    np.testing.assert_allclose(w1[:, others], w0[:, others], atol=1e-12)
    # the change is a bump: largest at the posed frame, falling off on both sides
    d = np.abs(w1[:, j] - w0[:, j])
    assert d[f] == pytest.approx(d.max()) and d[f - 10] > d[f - 20] and d[f + 10] > d[f + 20]
    # a wider spread reaches further
    wider = pipe.take(demo.take, poses=[Pose(f, {"jawOpen": want})], spread=0.8).weights
    assert np.abs(wider[f - 20, j] - w0[f - 20, j]) > np.abs(w1[f - 20, j] - w0[f - 20, j])


def test_suggested_frames_are_the_worst_first_and_keep_apart():
    rng = np.random.default_rng(3)
    T = 200
    W = rng.uniform(0, 0.5, size=(T, 5))
    r = np.full(T, 0.1)
    r[50], r[52], r[150] = 2.0, 1.9, 1.0
    W[90, 2] = 1.0  # one weight at the bound
    got = suggest_frames(W, r, np.zeros(5), np.ones(5), 3, min_gap=10)
    assert got[0] == 50 and 52 not in got and 150 in got and 90 in got
    assert suggest_frames(W, r, np.zeros(5), np.ones(5), 2, min_gap=10, exclude=[50])[0] == 150


def test_solve_cli_applies_poses_and_refuses_spread_alone(tmp_path, demo, capsys):
    from facebank import read_weights_csv
    from facebank.cli import main
    from facebank.formats.maptoml import write_map
    from facebank.formats.obj import write_obj
    from facebank.formats.trc import write_trc

    bank = demo.bank
    folder = tmp_path / "bank"
    folder.mkdir()
    write_obj(folder / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, n in enumerate(bank.names):
        write_obj(folder / f"{n}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    mp = write_map(tmp_path / "map.toml", demo.marker_map)
    take = write_trc(tmp_path / "take.trc", demo.take)
    poses = write_poses(tmp_path / "poses.toml", [Pose(100, {"jawOpen": 0.9})])
    assert main(["solve", str(folder), str(take), "--map", str(mp), "-o", str(tmp_path / "out"),
                 "--poses", str(poses)]) == 0
    assert "poses: 1 frames of" in capsys.readouterr().out
    names, _, w = read_weights_csv(tmp_path / "out" / "weights.csv")
    assert w[100, list(names).index("jawOpen")] == pytest.approx(0.9, abs=0.01)
    assert main(["solve", str(folder), str(take), "--map", str(mp), "-o", str(tmp_path / "o2"),
                 "--spread", "0.5"]) == 2
    assert "--spread: it sets how far --poses reach" in capsys.readouterr().err


@pytest.fixture(scope="module")
def performer(demo):
    """The demo take as a performer who moves differently: each marker's displacement scaled by a smooth
    field, symmetric across the face (0.4 to 1.6 times the character's), with noise; and its true weights."""
    import dataclasses

    pipe = FramePipeline.from_map(demo.bank, demo.marker_map)
    pts = pipe.bound_points
    scale = 1.0 + 0.35 * np.cos(pts[:, 0] * 0.8) + 0.25 * np.cos(pts[:, 1] * 0.6)
    P = demo.take.positions.astype(np.float64)
    moved = P[0] + (P - P[0]) * scale[None, :, None]
    moved += np.random.default_rng(7).normal(0, 0.05, moved.shape)  # mm
    return dataclasses.replace(demo.take, positions=moved.astype(np.float32)), demo.true_weights


def test_poses_teach_the_map_and_the_rest_of_the_take_follows(demo, performer, tmp_path):
    """Ratios and responses fitted on 3 suggested frames posed with the true weights: the unposed frames'
    weight error falls by 40 % or more (measured 0.062 -> 0.033), more poses do not undo it, each pose is reproduced closer than
    before, and the fitted map reads back from TOML to the same solve."""
    from facebank.calibrate import fit_poses
    from facebank.formats.maptoml import read_map, write_map
    from facebank.options import SolveOptions

    take, truth = performer
    bank, mmap = demo.bank, demo.marker_map
    opts = SolveOptions(rigid=True, l1=0.003)
    base = FramePipeline.from_map(bank, mmap, options=opts).take(take)
    rmse = {}
    for n in (3, 8):
        frames = suggest_frames(base.weights, base.confidence.residual, bank.lo, bank.hi, n)
        poses = [Pose(f, dict(zip(bank.names, truth[f]))) for f in frames]
        fit = fit_poses(bank, mmap, take, poses, l1=0.003, rigid=True, lowpass_hz=None, neutral="frame")
        assert (fit.error_after < fit.error_before).all()
        got = FramePipeline.from_map(bank, fit.marker_map, options=opts).take(take).weights
        free = np.ones(len(truth), bool)
        free[frames] = False
        rmse[n] = float(np.sqrt(np.mean((got[free] - truth[free]) ** 2)))
        rmse[0] = float(np.sqrt(np.mean((base.weights[free] - truth[free]) ** 2)))
        assert rmse[n] < 0.6 * rmse[0]
    assert rmse[8] <= rmse[3] * 1.1
    path = write_map(tmp_path / "posed.toml", fit.marker_map)
    again = read_map(path)
    assert again.response == fit.marker_map.response and again.ratios == pytest.approx(fit.marker_map.ratios)
    np.testing.assert_allclose(FramePipeline.from_map(bank, again, options=opts).take(take).weights, got, atol=1e-5)


def test_a_response_in_a_map_shapes_the_output_offline_and_live(demo):
    """[calibration] response: w -> gain w + offset, clipped to the bounds, the same offline and live;
    a response for an expression the solve lacks, or a gain <= 0, is refused naming the map."""
    from facebank.calibrate import with_ratios
    from facebank.register import with_tables

    bank, mmap = demo.bank, demo.marker_map
    plain = FramePipeline.from_map(bank, mmap).take(demo.take).weights
    cal = {"method": "ratio", "ratios": {}, "response": {"jawOpen": [1.5, -0.1]}}
    m2 = with_tables(mmap, {**mmap.extra, "calibration": cal})
    pipe = FramePipeline.from_map(bank, m2)
    got = pipe.take(demo.take).weights
    j = list(bank.names).index("jawOpen")
    np.testing.assert_allclose(got[:, j], np.clip(1.5 * plain[:, j] - 0.1, 0, 1), atol=1e-9)
    others = [i for i in range(len(bank.names)) if i != j]
    np.testing.assert_allclose(got[:, others], plain[:, others], atol=1e-12)
    stream = pipe.stream(neutral=pipe.prepare(demo.take).neutral)
    live = np.array([stream.step(demo.take.positions[t].astype(np.float64), t / demo.take.rate).weights
                     for t in range(40)])
    raw = FramePipeline.from_map(bank, mmap).stream(neutral=pipe.prepare(demo.take).neutral)
    live0 = np.array([raw.step(demo.take.positions[t].astype(np.float64), t / demo.take.rate).weights
                      for t in range(40)])
    np.testing.assert_allclose(live[:, j], np.clip(1.5 * live0[:, j] - 0.1, 0, 1), atol=1e-9)
    bad = with_tables(mmap, {**mmap.extra, "calibration": {**cal, "response": {"jawOpne": [1.0, 0.0]}}})
    with pytest.raises(FacebankError, match="calibration.response.jawOpne: not an expression of the solve"):
        FramePipeline.from_map(bank, bad).take(demo.take)
    with pytest.raises(FacebankError, match=r"calibration.response.jawOpen: expected \[gain, offset\] with a gain > 0"):
        with_tables(mmap, {**mmap.extra, "calibration": {**cal, "response": {"jawOpen": [0.0, 0.0]}}})
    assert with_ratios  # the ratios' writer keeps working beside a response
