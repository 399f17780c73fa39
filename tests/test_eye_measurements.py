"""The video path's eye measurements: relative markers (``minus``), openings that close (``span``), markers
that measure only some shapes (``only``), per-axis row weights, the eyes from landmarks, and left is left
on a real clip flipped horizontally."""

from __future__ import annotations

import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from facebank import FacebankError
from facebank.bank import Bank
from facebank.formats.maptoml import map_to_dict, parse_map, read_map, write_map
from facebank.pipeline import FramePipeline
from facebank.solve import rigid_columns
from facebank.take import Take
from facebank.track import landmarks as lm

from conftest import SHARED

REPO = Path(__file__).resolve().parents[1]


def eye_bank():
    """Four vertices: an upper lid (0) over a lower lid (1), an iris (2), a corner (3). ``blink`` brings the
    upper lid 0.8 of the way down (and drags the iris), ``look`` moves the iris 0.2 sideways, ``raise``
    lifts the whole eye (a translation: no opening changes)."""
    neutral = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.5, 0.2], [1.0, 0.5, 0.0]])
    d = np.zeros((3, 4, 3))
    d[0, 0, 1] = -0.8
    d[0, 2, 1] = -0.3
    d[1, 2, 0] = 0.2
    d[2, :, 1] = 0.5
    faces = np.array([[0, 1, 2], [1, 2, 3]])
    return Bank(names=("blink", "look", "raise"), neutral=neutral, deltas=d, face_sizes=np.full(2, 3),
                face_vertices=faces.ravel())


def eye_map(**extra):
    return parse_map({"units": "cm", "markers": {
        "lid": {"vertex": 0, "minus": [1], "span": True},
        "iris": {"vertex": 2, "minus": [3, 1], "only": ["look"]},
        "corner": {"vertex": 3}}, **extra}, source="eye.toml")


def test_relative_design_rows_and_rigid_columns():
    bank = eye_bank()
    b = eye_map().bind(bank)
    A = b.design(bank).reshape(3, 3, 3)  # (marker, axis, shape)
    np.testing.assert_allclose(A[0, :, 0], bank.deltas[0, 0] - bank.deltas[0, 1])      # lid: upper less lower
    np.testing.assert_allclose(A[0, :, 2], 0)                                           # a shift opens nothing
    np.testing.assert_allclose(A[1, :, 1], bank.deltas[1, 2] - (bank.deltas[1, 3] + bank.deltas[1, 1]) / 2)
    np.testing.assert_allclose(A[1, :, [0, 2]], 0)                                      # only "look"
    np.testing.assert_allclose(A[2, :, 2], [0, 0.5, 0])                                 # a plain marker
    assert list(b.relative) == [True, True, False] and list(b.spans) == [True, False, False]
    # rigid motion turns a vector and does not shift it: the translation columns are 0 on relative rows
    R = rigid_columns(b.rigid_points(bank.neutral), 3).reshape(3, 3, 6)
    np.testing.assert_allclose(R[:2, :, 3:], 0)
    np.testing.assert_allclose(R[2, :, 3:], np.eye(3))
    v = b.points(bank.neutral)[0]
    np.testing.assert_allclose(R[0, :, 2], np.cross([0, 0, 1.0], v))                    # about z, no centroid


def test_map_round_trip_and_axis_weights(tmp_path):
    mm = eye_map(axis_weights=[1, 1, 0.25])
    p = write_map(tmp_path / "m.toml", mm)
    back = read_map(p)
    assert map_to_dict(back) == map_to_dict(mm) and back.axis_weights == (1.0, 1.0, 0.25)
    b = back.bind(eye_bank())
    np.testing.assert_allclose(b.row_weights(3), [1, 1, 0.25] * 3)
    np.testing.assert_allclose(b.row_weights(2), [1, 1] * 3)


@pytest.mark.parametrize("spec, message", [
    ({"vertex": 0, "minus": [1, 2, 3]}, "minus must be a list of one or two"),
    ({"triangle": [0, 1, 2], "barycentric": [1, 0, 0], "minus": [1]}, "minus goes with vertex"),
    ({"vertex": 0, "span": True}, "span goes with minus"),
    ({"vertex": 0, "minus": [9]}, "out of range"),
    ({"vertex": 0, "span": 1}, "span must be true or false"),
    ({"vertex": 0, "only": "look"}, "only must be a list"),
])
def test_relative_marker_errors(spec, message):
    with pytest.raises(FacebankError, match=message) as exc:
        parse_map({"markers": {"m": spec}}, source="bad.toml").bind(eye_bank())
    assert "bad.toml: markers.m" in str(exc.value)
    with pytest.raises(FacebankError, match="axis_weights must be 3 numbers > 0"):
        parse_map({"axis_weights": [1, 1, 0], "markers": {"m": {"vertex": 0}}}, source="bad.toml")


def _take(positions):
    p = np.asarray(positions, dtype=np.float32)
    return Take(names=("lid", "iris", "corner"), positions=p, rate=30.0, units="cm")


def test_a_closed_opening_closes_the_character_whatever_the_apertures():
    """The performer's opening is 3 cm (three times the character's): shut, it reads as the most the bank
    closes it (blink 1); half shut, half of that (the character's blink closes 0.8 cm at full weight, the
    displacement is 0.8 * 0.5, blink 0.5)."""
    bank = eye_bank()
    pipe = FramePipeline.from_map(bank, eye_map())
    open_, half, shut = [0, 3.0, 0], [0, 1.5, 0], [0, 0.0, 0]
    iris, corner = [0.0, 0.0, 0.2], [1.0, 0.5, 0.0]
    take = _take([[open_, iris, corner], [half, iris, corner], [shut, iris, corner]])
    res = pipe.take(take)
    np.testing.assert_allclose(pipe.span_factors(res.neutral), [0.8 / 3.0, 1, 1])
    np.testing.assert_allclose(res.weights[:, 0], [0, 0.5, 1.0], atol=1e-9)
    np.testing.assert_allclose(res.weights[:, 1:], 0, atol=1e-9)
    # the same frames solved by hand: lsq_linear on the design with the scaled rows
    A = pipe.solve_binding.design(bank)
    e = res.displacements[1].reshape(-1)
    ref = lsq_linear(A, np.nan_to_num(e), bounds=(0, 1)).x
    np.testing.assert_allclose(res.weights[1], ref, atol=1e-8)


def test_relative_markers_refuse_head_stabilisation():
    from facebank.options import SolveOptions

    pipe = FramePipeline.from_map(eye_bank(), eye_map())
    take = _take([[[0, 1.0, 0], [0.0, 0.0, 0.2], [1.0, 0.5, 0.0]]] * 3)
    with pytest.raises(FacebankError, match="would shift the relative markers"):
        pipe.take(take, SolveOptions(stabilise=("corner", "iris", "lid")))
    with pytest.raises(FacebankError, match="live: head stabilisation would shift"):
        pipe.stream(options=SolveOptions(stabilise=("corner", "iris", "lid")))


def test_the_iris_measures_gaze_not_the_lid():
    """A blink drags the bank's iris vertex down; the iris marker (``only = ["look"]``) does not see it, so
    an eye that closes with the iris held still is a blink, not a blink fought by the iris rows."""
    bank = eye_bank()
    pipe = FramePipeline.from_map(bank, eye_map())
    iris, corner = [0.0, 0.0, 0.2], [1.0, 0.5, 0.0]
    res = pipe.take(_take([[[0, 1, 0], iris, corner], [[0, 0.2, 0], iris, corner],
                           [[0, 1, 0], [0.1, 0, 0.2], corner]]))
    # 0.8 of the performer's opening closed: 0.8 of the bank's closure, however the bank's iris moves
    np.testing.assert_allclose(res.weights[1], [0.8, 0, 0], atol=1e-9)
    np.testing.assert_allclose(res.weights[2], [0, 0.1 / 0.2, 0], atol=1e-9)  # look moves the iris 0.2


def test_open_rest_of_an_opening_is_its_upper_quantile():
    """A take that holds the eye half shut most of the time: the density neutral would be half shut and
    every open frame a wide eye; the opening's rest is its 0.75 quantile instead."""
    from facebank.options import SolveOptions

    bank = eye_bank()
    pipe = FramePipeline.from_map(bank, eye_map(), options=SolveOptions(neutral_method="density"))
    iris, corner = [0.0, 0.0, 0.2], [1.0, 0.5, 0.0]
    gaps = [0.5] * 60 + [1.0] * 40
    res = pipe.take(_take([[[0, g, 0], iris, corner] for g in gaps]))
    assert abs(res.neutral[0, 1] - np.quantile(gaps, 0.75)) < 1e-6
    assert np.all(res.weights[60:, 0] < 1e-9) and np.all(res.weights[:60, 0] > 0.3)


def test_eye_markers_from_landmarks():
    p = np.repeat(lm.template(9.0)[None], 3, axis=0)
    r = p[0, 468] - (p[0, 33] + p[0, 133]) / 2
    l_ = p[0, 473] - (p[0, 263] + p[0, 362]) / 2
    p[1, [159, 158, 160], 1] = p[1, [145, 153, 144], 1]      # frame 1: the right eye shut
    p[2, [159, 158, 160], 1] = p[2, [145, 153, 144], 1]      # frame 2: both shut
    p[2, [386, 385, 387], 1] = p[2, [374, 380, 373], 1]
    out = lm.eye_markers(p)
    np.testing.assert_allclose(out["lidR1"][0], p[0, 159] - p[0, 145])
    np.testing.assert_allclose(out["irisR"][0], (r + l_) / 2)   # conjugate: both eyes the mean
    np.testing.assert_allclose(out["irisL"][1], l_)              # the open eye alone
    assert np.isnan(out["irisR"][2]).all() and np.isnan(out["irisL"][2]).all()  # both shut: no gaze
    names = ["mp001", "lidL2", "irisR", "nothing"]
    m = lm.markers(p, names)
    np.testing.assert_allclose(m[:, 0], p[:, 1])
    np.testing.assert_allclose(m[:, 1], out["lidL2"])
    assert np.isnan(m[:, 3]).all()


# ---- left is left, on a real clip ----------------------------------------------------------------------

CLIP = SHARED / "video" / "d14.mp4"
PAIRS = [("eyeBlink_L", "eyeBlink_R"), ("eyeLookIn_L", "eyeLookIn_R"), ("eyeLookOut_L", "eyeLookOut_R"),
         ("mouthSmile_L", "mouthSmile_R"), ("browDown_L", "browDown_R"), ("browOuterUp_L", "browOuterUp_R"),
         ("eyeSquint_L", "eyeSquint_R")]


@pytest.fixture(scope="module")
def flipped(tmp_path_factory):
    from facebank.track import tracker_python

    if not CLIP.exists():
        pytest.skip(f"real video not found at {CLIP} (set FACEBANK_SHARED)")
    py = tracker_python()
    if py is None:
        pytest.skip("no MediaPipe tracker environment (.venv-track): facebank track --setup")
    d = tmp_path_factory.mktemp("flip")
    out = {}
    for mirror in (False, True):
        npz = d / f"{mirror}.npz"
        subprocess.run([str(py), str(REPO / "facebank" / "track" / "mediapipe_tracker.py"), "--video", str(CLIP),
                        "--max-frames", "260", "--save", str(npz), "--quiet"] + ["--mirror"] * mirror,
                       check=True, capture_output=True)
        out[mirror] = npz
    return out


def test_a_flipped_clip_swaps_every_left_right_pair(flipped, ict_dir):
    """d14's first 260 frames (blinks, looks left and right, a smile, brows) tracked as they are and
    flipped horizontally (``--mirror``): every _L/_R pair of the solve swaps, and the unflipped clip's
    performer's left eye (the image's right) drives eyeBlink_L as MediaPipe's own blendshapes say."""
    import facebank
    from facebank.track.video import landmarks_take, read_landmarks

    ch = facebank.load_character(REPO / "facebank" / "track" / "maps" / "mediapipe-ict-video-character.toml")
    pipe = FramePipeline.from_character(ch)
    W = {}
    for mirror, npz in flipped.items():
        lms, times, _ = read_landmarks(npz)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = pipe.take(landmarks_take(lms, times, marker_map=ch.marker_map).take)
        W[mirror] = res.weights
    names = list(res.names)
    moved = 0
    for a, b in PAIRS:
        ia, ib = names.index(a), names.index(b)
        wa, wb = W[False][:, ia], W[True][:, ib]
        if max(wa.max(), W[False][:, ib].max()) < 0.1:
            continue  # a pair the clip does not move says nothing
        moved += 1
        # the flipped clip's right is the clip's left, frame by frame
        assert np.corrcoef(wa, wb)[0, 1] > 0.8, (a, b)
        assert np.abs(wa - wb).mean() < 0.08, (a, b)
    assert moved >= 4
    look_in_l, look_out_r = names.index("eyeLookIn_L"), names.index("eyeLookOut_R")
    # frames 56-64: both irises toward the image's left = the performer's right: right eye out, left eye in
    assert W[False][56:65, look_out_r].mean() > 0.3 and W[False][56:65, look_in_l].mean() > 0.3
    assert W[True][56:65, names.index("eyeLookOut_L")].mean() > 0.3


def test_only_leaves_out_with_a_bang():
    bank = eye_bank()
    mm = parse_map({"markers": {"lid": {"vertex": 0, "minus": [1], "span": True, "only": ["!look", "!raise"]},
                                "any": {"vertex": 2, "only": ["*", "!blink"]}}}, source="m.toml")
    b = mm.bind(bank)
    np.testing.assert_array_equal(b.sees(bank.names), [[1, 0, 0], [0, 1, 1]])
    A = b.design(bank).reshape(2, 3, 3)
    np.testing.assert_allclose(A[1, :, 0], 0)
    np.testing.assert_allclose(A[1, :, 1], bank.deltas[1, 2])


def test_a_mask_takes_relative_markers_at_their_vertex():
    from facebank.viewer.mask import MaskSolver

    bank = eye_bank()
    b = eye_map().bind(bank)
    m = MaskSolver(bank, b)
    np.testing.assert_allclose(m.p0, bank.neutral[[0, 2, 3]])              # lid at the upper lid, iris at the iris
    np.testing.assert_allclose(m.A[0], bank.deltas[:, 0].T)               # a point's motion, not an opening's
    np.testing.assert_allclose(b.anchor_points(bank.neutral), m.p0)
