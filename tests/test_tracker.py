"""The MediaPipe tracker: its own process and interpreter, the shipped maps, OSC into facebank live.

The tracker runs in ``.venv-track`` (mediapipe 0.10.21 needs numpy < 2); tests that run it skip, with
the setup lines, when that interpreter is absent. Map and geometry tests run everywhere.
"""

from __future__ import annotations

import ast
import os
import re
import socket
import subprocess
import threading
import warnings

import numpy as np
import pytest

from facebank.formats.maptoml import read_map
from facebank.track import MAPS, SETUP, TRACKER, landmarks, resolve_map, tracker_python

PY = tracker_python()
# CI sets FACEBANK_REQUIRE_TRACKER=1 where it installed .venv-track: a missing tracker then fails, not skips
_REQUIRED = bool(os.environ.get("FACEBANK_REQUIRE_TRACKER"))


def _no_tracker() -> None:
    why = f"no .venv-track with mediapipe; set it up with: {SETUP}"
    if _REQUIRED:
        pytest.fail(f"FACEBANK_REQUIRE_TRACKER is set but there is {why}")
    pytest.skip(why)


@pytest.fixture
def _tracker():
    if PY is None:
        _no_tracker()


needs_tracker = pytest.mark.usefixtures("_tracker")


def _tracker_module():
    # loaded by path, as its own interpreter runs it (numpy is all it needs at import)
    import importlib.util
    import sys

    name = "facebank_mediapipe_tracker_under_test"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, TRACKER)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


# ------------------------------------------------------------------------------------ everywhere

@pytest.mark.parametrize("path", [TRACKER, TRACKER.parent / "landmarks.py"], ids=["tracker", "landmarks"])
def test_tracker_imports_nothing_from_facebank(path):
    # both run in the tracker's interpreter (numpy < 2, no facebank)
    tree = ast.parse(path.read_text())
    mods = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"relative import in {path.name}"
            mods.add(node.module.split(".")[0])
    third_party = mods - {"__future__", "argparse", "importlib", "json", "math", "re", "sys", "time", "tomllib",
                          "dataclasses", "pathlib"}
    assert third_party <= {"numpy", "cv2", "mediapipe", "pythonosc", "skimage"}, third_party


def _random_similarity(rng, max_deg=12.0):
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    a = np.radians(rng.uniform(-max_deg, max_deg))
    k = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
    r = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    return rng.uniform(5, 9), r, rng.normal(scale=50, size=3)


def test_umeyama_known_answer():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(21, 3))
    s, r, t = _random_similarity(rng)
    dst = s * src @ r.T + t
    s2, r2, t2 = landmarks.umeyama(src, dst)
    np.testing.assert_allclose([s2], [s], rtol=1e-12)
    np.testing.assert_allclose(r2, r, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-9)
    # a zero-weight point does not count: move it anywhere
    dst[4] += 100.0
    w = np.ones(21)
    w[4] = 0
    np.testing.assert_allclose(landmarks.umeyama(src, dst, w)[1], r, atol=1e-12)
    assert not np.allclose(landmarks.umeyama(src, dst)[1], r, atol=1e-3)


def test_stabilise_landmarks_removes_similarity_keeps_expression():
    rng = np.random.default_rng(5)
    ref = landmarks.template(9.0)
    chin = 152
    frames, want = [], []
    for f in range(6):
        face = ref.copy()
        face[chin, 1] -= 0.1 * f           # the chin drops: not a rigid landmark
        s, r, t = _random_similarity(rng)
        frames.append(s * face @ r.T + t)
        want.append((s, r))
    pts = np.array(frames)
    pts[2] = np.nan                         # a frame without a face
    stab, poses = landmarks.stabilise_landmarks(pts, ref)
    ok = [0, 1, 3, 4, 5]
    rigid = list(landmarks.RIGID)
    np.testing.assert_allclose(stab[ok][:, rigid], np.broadcast_to(ref[rigid], (5, len(rigid), 3)), atol=1e-9)
    np.testing.assert_allclose(stab[ok, chin, 1] - ref[chin, 1], -0.1 * np.array(ok), atol=1e-9)
    for f in ok:
        s, r = want[f]
        np.testing.assert_allclose(poses[f, :3, :3], s * r, atol=1e-9)
    assert np.isnan(stab[2]).all() and np.isnan(poses[2]).all()


def _pixels(model, s=40.0, shift=(256.0, 200.0, 0.0)):
    # the tracker's pixel frame from the model frame: y and z flip, a face ~360 px between the eye corners
    return model * s * np.array([1.0, -1.0, -1.0]) + np.array(shift)


def test_landmarks_take_is_head_stabilised_in_map_units():
    from facebank.track.video import VIDEO_MAP, landmarks_take

    mm = read_map(VIDEO_MAP)
    eye = mm.extra["track"]["eye_corner_distance"]
    ref = landmarks.template(1.0)
    rng = np.random.default_rng(8)
    lm = []
    for f in range(4):
        s, r, t = _random_similarity(rng, max_deg=10)
        lm.append(_pixels(s * ref @ r.T + t / 50))
    tt = landmarks_take(np.array(lm), rate=25.0)
    tk = tt.take
    assert tk.names == mm.names and tk.units == "cm" and tk.rate == 25.0 and tk.positions.shape == (4, len(mm.names), 3)
    lm_cols = [j for j, n in enumerate(mm.names) if n.startswith("mp")]
    order = [int(mm.names[j][2:]) for j in lm_cols]
    np.testing.assert_allclose(tk.positions[:, lm_cols], np.broadcast_to(ref[order] * eye, (4, len(order), 3)),
                               atol=2e-5)
    # the eyes' measurements: a lid pair's upper landmark minus its lower one, the iris from the corners
    j = mm.names.index("lidR1")
    np.testing.assert_allclose(tk.positions[:, j], np.broadcast_to((ref[159] - ref[145]) * eye, (4, 3)), atol=2e-5)
    iris = (ref[468] - (ref[33] + ref[133]) / 2 + ref[473] - (ref[263] + ref[362]) / 2) / 2 * eye
    for n in ("irisR", "irisL"):
        np.testing.assert_allclose(tk.positions[:, mm.names.index(n)], np.broadcast_to(iris, (4, 3)), atol=2e-5)
    np.testing.assert_allclose(tk.times, np.arange(4) / 25.0)
    assert tt.head_pose.shape == (4, 4, 4)


def test_landmarks_take_errors(tmp_path):
    from facebank.errors import FacebankError
    from facebank.track.video import landmarks_take

    with pytest.raises(FacebankError, match=r"landmarks must have shape \(T, 478 or 468, 3\), got \(3, 100, 3\)"):
        landmarks_take(np.zeros((3, 100, 3)))
    bad = tmp_path / "m.toml"
    bad.write_text('units = "cm"\n[markers.mp001]\nvertex = 1\n')
    with pytest.raises(FacebankError, match="eye_corner_distance must be a number > 0"):
        landmarks_take(np.zeros((1, 478, 3)), marker_map=bad)
    bad.write_text('units = "cm"\n[track]\neye_corner_distance = 9.0\n[markers.Chin]\nvertex = 1\n')
    with pytest.raises(FacebankError, match="marker 'Chin' is not a MediaPipe landmark"):
        landmarks_take(np.zeros((1, 478, 3)), marker_map=bad)


def test_video_options_are_the_marker_protocol():
    from facebank.track.video import VIDEO_L1, video_options

    o = video_options()
    assert o.stabilise == () and o.neutral_method == "density" and o.rigid and o.l1 == VIDEO_L1 > 0
    assert video_options(lowpass_hz=None, causal="kalman").causal == "kalman"


def test_to_model_frame_axes_and_scale():
    m = _tracker_module()
    p = np.zeros((478, 3))
    p[33] = [100, 200, 0]      # subject's right outer eye corner, image left
    p[263] = [300, 200, 0]     # subject's left
    p[1] = [200, 300, -50]     # nose tip: below the eyes, nearer the camera
    q = m.to_model_frame(p, 9.0)
    np.testing.assert_allclose(q[263], [4.5, 0, 0])
    np.testing.assert_allclose(q[33], [-4.5, 0, 0])
    np.testing.assert_allclose(q[1], [0, -4.5, 2.25])  # +y up, +z out of the face


def test_gaze_from_irises():
    m = _tracker_module()
    p = np.zeros((478, 3))
    for outer, inner, up, down, iris, x0 in ((33, 133, 159, 145, 468, 100), (263, 362, 386, 374, 473, 300)):
        sgn = 1 if outer == 33 else -1  # the right eye's outer corner is on the image left
        p[outer] = [x0 - sgn * 20, 100, 0]
        p[inner] = [x0 + sgn * 20, 100, 0]
        p[up], p[down] = [x0, 92, 0], [x0, 108, 0]
        p[iris] = [x0, 100, 0]
    g = m.gaze(p)
    assert max(g.values()) == 0.0  # looking straight ahead
    p[468, 0] += 6   # right iris towards the nose (image right)
    p[473, 0] += 6   # left iris away from the nose
    p[[468, 473], 1] -= 4  # both up
    g = m.gaze(p)
    assert g["eyeLookIn_R"] > 0.5 and g["eyeLookOut_R"] == 0
    assert g["eyeLookOut_L"] > 0.5 and g["eyeLookIn_L"] == 0
    assert g["eyeLookUp_R"] > 0.5 and g["eyeLookDown_L"] == 0


@pytest.mark.parametrize("which", ["demo", "ict", "ict-video"])
def test_shipped_maps_name_landmarks(which):
    mm = read_map(MAPS[which])
    eyes = [n for n in mm.names if not n.startswith("mp")]
    idx = [int(re.fullmatch(r"mp(\d{3})", n).group(1)) for n in mm.names if n.startswith("mp")]
    assert idx == sorted(idx) and idx[0] == 0 and max(idx) < 478
    assert (468 in idx and 473 in idx) == (which == "ict")  # iris centres drive gaze on the full ICT map
    assert eyes == ([] if which != "ict-video" else list(landmarks.marker_names("R") + landmarks.marker_names("L")))
    assert mm.extra["track"]["eye_corner_distance"] > 5  # cm: a human-sized face
    if which == "ict-video":
        # image-feature landmarks only, bound like the full map, no second stabilisation
        assert len(idx) == 145 and "stabilise" not in mm.extra and mm.axis_weights == (1.0, 1.0, 0.3)
        full = {m.name: m for m in read_map(MAPS["ict"]).markers}
        # bound like the full map; the eye contour weighted down (the lid openings measure the blink)
        assert all(m.vertex == full[m.name].vertex for m in mm.markers if m.name.startswith("mp"))
        by = {m.name: m for m in mm.markers}
        assert by["mp159"].weight == 0.3 and by["mp061"].weight == full["mp061"].weight
        assert by["lidR1"].minus == (by["mp145"].vertex,) and by["lidR1"].span
        assert by["irisL"].minus == (by["mp263"].vertex, by["mp362"].vertex) and by["irisL"].only == ("eyeLook*_L",)
        assert not {10, 151, 109, 338, 123, 352, 187, 411} & set(idx)  # forehead, cheek interior left out
    else:
        assert set(range(468)) <= set(idx)
        assert set(mm.extra["stabilise"]["markers"]) <= set(mm.names)


VIDEO_CHARACTER = MAPS["ict-video"].with_name("mediapipe-ict-video-character.toml")


def _video_character(ict_dir, tmp_path):
    import shutil

    from facebank.character import load_character

    # the shipped file points at ../shared/data from the repository; the test's data may sit elsewhere
    text = VIDEO_CHARACTER.read_text()
    assert '"../../../../shared/data/ict-facekit"' in text
    path = tmp_path / VIDEO_CHARACTER.name
    path.write_text(text.replace('"../../../../shared/data/ict-facekit"', f'"{ict_dir}"'))
    shutil.copy(MAPS["ict-video"], tmp_path)
    return load_character(path)


def test_video_character_file_is_the_video_path(ict_dir, tmp_path):
    from facebank.track.video import VIDEO_LEAVE_OUT, video_options

    ch = _video_character(ict_dir, tmp_path)
    o, v = ch.options(), video_options()
    assert (o.neutral_method, o.neutral_bandwidth, o.l1, o.rigid, o.lowpass_hz) == \
        (v.neutral_method, v.neutral_bandwidth, v.l1, v.rigid, v.lowpass_hz)
    assert o.causal == "kalman" and not ch.stabilise  # the head is removed before the solve
    names = ch.solve_bank().names
    assert not set(VIDEO_LEAVE_OUT) & set(names) and "eyeLookIn_L" in names
    assert ch.marker_map.names == read_map(MAPS["ict-video"]).names


def test_video_bank_leaves_out_what_landmarks_cannot_see(ict_bank):
    from facebank.track.video import video_bank, video_pipeline

    vb = video_bank(ict_bank)
    assert "PupilDilate_L" not in vb.names and "PupilDilate_R" not in vb.names
    assert vb.n_expressions == ict_bank.n_expressions - 2 and "eyeLookIn_L" in vb.names
    assert video_pipeline(ict_bank).names == vb.names


def test_demo_map_binds_and_solves():
    from facebank.demo import demo_bank
    from facebank.solve import Solver

    bank = demo_bank()
    mm = read_map(MAPS["demo"])
    b = mm.bind(bank)
    p = b.points(bank.neutral)
    # left landmarks on the left of the head, right on the right (mp263 is the subject's left eye corner)
    assert p[b.names.index("mp263"), 0] > 2 and p[b.names.index("mp033"), 0] < -2
    assert p[b.names.index("mp152"), 1] < p[b.names.index("mp001"), 1] < p[b.names.index("mp168"), 1]
    w = np.zeros(bank.n_expressions)
    w[bank.index("jawOpen")], w[bank.index("mouthSmile_L")] = 0.6, 0.5
    e = (b.points(bank.neutral + np.tensordot(w, bank.deltas, 1)) - p).reshape(-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = Solver.from_binding(bank, b).solve(e)
    assert r.success
    assert abs(r.weights[bank.index("jawOpen")] - 0.6) < 0.02
    assert abs(r.weights[bank.index("mouthSmile_L")] - 0.5) < 0.05


def test_ict_map_irises_recover_gaze(ict_bank):
    from facebank.solve import Solver

    mm = read_map(MAPS["ict"])
    b = mm.bind(ict_bank)
    names = ict_bank.names
    w = np.zeros(ict_bank.n_expressions)
    pose = {"eyeLookIn_R": 0.6, "eyeLookOut_L": 0.6, "eyeLookUp_R": 0.4, "eyeLookUp_L": 0.4, "jawOpen": 0.3}
    for n, v in pose.items():
        w[names.index(n)] = v
    p0 = b.points(ict_bank.neutral)
    e = (b.points(ict_bank.neutral + np.tensordot(w, ict_bank.deltas, 1)) - p0).reshape(-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        solver = Solver.from_binding(ict_bank, b)
        got = solver.solve(e).weights
        # without the two iris markers gaze is barely seen: the irises are what drives it
        k = [b.names.index("mp468"), b.names.index("mp473")]
        no_iris = b.subset([n for n in b.names if n not in ("mp468", "mp473")])
        e2 = np.delete(e.reshape(-1, 3), k, axis=0).reshape(-1)
        base = Solver.from_binding(ict_bank, no_iris).solve(e2).weights
    for n, v in pose.items():
        assert abs(got[names.index(n)] - v) < 0.03, (n, got[names.index(n)])
    look = [names.index(n) for n in names if n.startswith("eyeLook")]
    assert np.abs(got[look] - w[look]).max() <= np.abs(base[look] - w[look]).max() + 1e-9


def test_resolve_map_errors():
    from facebank.errors import FacebankError

    assert resolve_map("ict") == MAPS["ict"] and resolve_map(None) is None
    with pytest.raises(FacebankError, match="nope.toml: no such map"):
        resolve_map("nope.toml")


# ---------------------------------------------------------------------------- in .venv-track

def _run(args, timeout=120):
    out = subprocess.run([str(PY), str(TRACKER), *args], capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stdout + out.stderr[-2000:]
    return out.stdout


@needs_tracker
def test_astronaut_landmarks(tmp_path):
    out = _run(["--image", "astronaut", "--max-frames", "3", "--save", str(tmp_path / "a.npz"), "--quiet"])
    assert "face found in 3" in out
    d = np.load(tmp_path / "a.npz")
    lm = d["landmarks"]
    assert lm.shape == (3, 478, 3) and np.isfinite(lm).all()
    assert d["size"].tolist() == [512, 512]
    f = lm[0]
    # iris centres inside their eyes: between the corners in x, near the corners' height
    assert min(f[33, 0], f[133, 0]) < f[468, 0] < max(f[33, 0], f[133, 0])
    assert min(f[362, 0], f[263, 0]) < f[473, 0] < max(f[362, 0], f[263, 0])
    assert abs(f[468, 1] - f[33, 1]) < 10
    # the face sits where the astronaut's face is (upper middle of the picture)
    assert 150 < f[1, 0] < 300 and 80 < f[1, 1] < 200


MAKE_VIDEO = """
import sys, cv2, numpy as np
from skimage import data
img = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)
out = cv2.VideoWriter(sys.argv[1], cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (512, 512))
assert out.isOpened()
for i in range(int(sys.argv[2])):
    a = 2.0 * np.sin(i / 4.0)   # the head drifts and turns a little
    m = cv2.getRotationMatrix2D((230, 150), a, 1.0 + 0.01 * np.sin(i / 6.0))
    m[0, 2] += 3 * np.sin(i / 5.0)
    out.write(cv2.warpAffine(img, m, (512, 512), borderMode=cv2.BORDER_REFLECT))
out.release()
"""


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    if PY is None:
        _no_tracker()
    path = tmp_path_factory.mktemp("video") / "astronaut.avi"
    subprocess.run([str(PY), "-c", MAKE_VIDEO, str(path), "30"], check=True, timeout=60)
    return path


@needs_tracker
def test_video_streams_markers_over_osc(video):
    from pythonosc.osc_message import OscMessage

    mm = read_map(MAPS["demo"])
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    got = []

    def listen():
        while True:
            try:
                data, _ = sock.recvfrom(65536)
            except socket.timeout:
                if stop.is_set():
                    return
                continue
            except OSError:
                return
            got.append(OscMessage(data))

    def stream(*extra):
        got.clear()
        stop.clear()
        th = threading.Thread(target=listen, daemon=True)
        th.start()
        out = _run(["--video", str(video), "--map", str(MAPS["demo"]), "--send",
                    f"127.0.0.1:{sock.getsockname()[1]}", "--quiet", *extra])
        stop.set()
        th.join(5)
        return out, list(got)

    stop = threading.Event()
    _, kept = stream("--keep-head")
    out, got = stream()
    sock.close()
    assert "face found in 30" in out
    lps = float(re.search(r"= ([\d,]+) landmarks/s", out).group(1).replace(",", ""))
    assert lps > 0
    assert len(got) == 30 and all(m.address == "/facebank/frame" for m in got)
    assert [m.params[0] for m in got] == list(range(30))
    k = len(mm.names)
    params = np.array([m.params[2:] for m in got], dtype=np.float64)
    assert params.shape == (30, 3 * k + 9) and np.isfinite(params).all()
    pts = params[:, :3 * k].reshape(30, k, 3)
    # each frame carries the head rotation it removed: the video's in-plane turn of 2 sin(i / 4) degrees,
    # counter-clockwise on screen = about +z (towards the camera) in the model frame
    rot = params[:, 3 * k:].reshape(30, 3, 3)
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (30, 3, 3)), atol=1e-5)
    rel = rot @ rot[0].T
    roll = np.degrees(np.arctan2(rel[:, 1, 0], rel[:, 0, 0]))
    np.testing.assert_allclose(roll, 2.0 * np.sin(np.arange(30) / 4.0), atol=0.5)
    # the head's turn and drift are removed: the nose tip stays put, at the character's scale
    eye = np.linalg.norm(pts[:, mm.names.index("mp033")] - pts[:, mm.names.index("mp263")], axis=1)
    np.testing.assert_allclose(eye, mm.extra["track"]["eye_corner_distance"], rtol=0.03)
    # against --keep-head (eye corners centred and scaled, the turn left in), the nose tip moves far less
    nose = pts[:, mm.names.index("mp001")]
    assert all(len(m.params) == 2 + 3 * k for m in kept)  # --keep-head: the head is in the markers, no rotation
    kept = np.array([m.params[2:] for m in kept], dtype=np.float64).reshape(30, k, 3)
    eye_kept = np.linalg.norm(kept[:, mm.names.index("mp033")] - kept[:, mm.names.index("mp263")], axis=1)
    np.testing.assert_allclose(eye_kept, mm.extra["track"]["eye_corner_distance"], rtol=1e-5)
    raw = kept[:, mm.names.index("mp001")]
    spread, spread_raw = (np.linalg.norm(p - p.mean(0), axis=1).mean() for p in (nose, raw))
    assert spread < 0.5 * spread_raw, (spread, spread_raw)
    times = np.array([m.params[1] for m in got])
    np.testing.assert_allclose(np.diff(times), 1 / 30, rtol=1e-3)


@needs_tracker
def test_tracker_drives_facebank_live(video):
    from facebank.demo import demo_bank
    from facebank.live.server import LiveServer

    bank = demo_bank()
    mm = read_map(MAPS["demo"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        live = LiveServer(bank, mm, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=None)
    live.start()
    try:
        host, port = live.address[:2]
        _run(["--video", str(video), "--map", str(MAPS["demo"]), "--send", f"{host}:{port}", "--quiet"])
        import time

        t_end = time.monotonic() + 5
        while live.stats().frames < 30 and time.monotonic() < t_end:
            time.sleep(0.05)
        st = live.stats()
    finally:
        live.stop()
    assert st.frames == 30 and live.solved > 0, st
    assert sum(st.dropped.values()) == 0, st.dropped
    # the head rotation the tracker removed reaches the character: its turn since the neutral (frame 0)
    head = live.last_frame.head
    roll = np.degrees(np.arctan2(head[1, 0], head[0, 0]))
    assert roll == pytest.approx(2.0 * np.sin(29 / 4.0), abs=0.5)
    w = live.weights() if callable(getattr(live, "weights", None)) else live.weights
    assert np.all(np.isfinite(w))


# ------------------------------------------------------------------- the video path, end to end

MAKE_RIGID = """
import sys, cv2, numpy as np
from skimage import data
img = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)
path, n = sys.argv[1], int(sys.argv[2])
out = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (512, 512))
assert out.isOpened()
for i in range(n):   # turns of +-10 deg, scalings of +-10 %, shifts of 15 and 10 px: no expression
    ph = 2 * np.pi * i / n
    m = cv2.getRotationMatrix2D((235.0, 140.0), 10 * np.sin(ph), 1 + 0.1 * np.sin(2 * ph + 1))
    m[:, 2] += (15 * np.sin(3 * ph), 10 * np.cos(2 * ph))
    out.write(cv2.warpAffine(img, m, (512, 512), borderMode=cv2.BORDER_REFLECT))
out.release()
"""

MAKE_RIGID_CURVES = """
import sys, cv2, numpy as np
from skimage import data
img = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)
path, n, kind, seed = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
rng = np.random.default_rng(seed)
t = np.arange(n) / 30.0
def curve(amp):   # a random smooth curve: three sines of random frequency (0.1-0.6 Hz), phase and size
    f, ph, a = rng.uniform(0.1, 0.6, 3), rng.uniform(0, 2 * np.pi, 3), rng.normal(size=3)
    c = (a[:, None] * np.sin(2 * np.pi * f[:, None] * t + ph[:, None])).sum(0)
    return amp * c / np.abs(c).max()
turn = curve(10) if kind == "turn" else 0 * t
scale = 1 + (curve(0.1) if kind == "scale" else 0 * t)
sx, sy = (curve(15), curve(10)) if kind == "shift" else (0 * t, 0 * t)
out = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (512, 512))
assert out.isOpened()
for i in range(n):
    m = cv2.getRotationMatrix2D((235.0, 140.0), float(turn[i]), float(scale[i]))
    m[:, 2] += (sx[i], sy[i])
    out.write(cv2.warpAffine(img, m, (512, 512), borderMode=cv2.BORDER_REFLECT))
out.release()
"""

MAKE_JAW = """
import sys, cv2, numpy as np, mediapipe as mp
from skimage import data
img = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)
path, n, amp = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
with mp.solutions.face_mesh.FaceMesh(static_image_mode=True, refine_landmarks=True) as fm:
    lm = fm.process(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)).multi_face_landmarks[0].landmark
p = np.array([(q.x * 512, q.y * 512) for q in lm])
lips, chin, xc = (p[13, 1] + p[14, 1]) / 2, p[152, 1], p[152, 0]
half = abs(p[291, 0] - p[61, 0])
# the face below the lips moves down (full stretch from a little under the lip line to the chin, fading
# out over the neck and sideways): the lips part and the chin drops, like a jaw opening
yy, xx = np.mgrid[0:512, 0:512].astype(np.float32)
u = np.clip((yy - lips) / (0.35 * (chin - lips)), 0, 1)
v = np.clip((yy - chin) / (0.8 * (chin - lips)), 0, 1)
g = u * u * (3 - 2 * u) * (1 - v * v * (3 - 2 * v)) * np.exp(-((xx - xc) / (1.6 * half)) ** 2)
stretch = amp * 0.5 * (1 - np.cos(4 * np.pi * np.arange(n) / n))   # down and back, twice
np.savetxt(path + ".stretch", stretch)
out = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (512, 512))
assert out.isOpened()
for a in stretch:
    out.write(cv2.remap(img, xx, yy - a * g, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
out.release()
"""


def _track_video(tmp_path, script, *args):
    """Make a test video in the tracker interpreter, track it: (TrackedTake from --save, take from --out)."""
    from facebank.formats.csvtake import read_csv_take
    from facebank.track.video import VIDEO_MAP, landmarks_take, read_landmarks

    video = tmp_path / "clip.avi"
    subprocess.run([str(PY), "-c", script, str(video), *map(str, args)], check=True, timeout=120,
                   capture_output=True)
    npz, csv = tmp_path / "clip.npz", tmp_path / "clip.csv"
    out = _run(["--video", str(video), "--map", str(VIDEO_MAP), "--save", str(npz), "--out", str(csv), "--quiet"])
    n = int(args[0])
    assert f"face found in {n}" in out
    lm, times, size = read_landmarks(npz)
    tracked = landmarks_take(lm, times, source=str(video))
    csv_take = read_csv_take(csv)
    # the tracker's take file is the library's take: one stabilisation, in both processes
    assert csv_take.names == tracked.take.names and csv_take.units == "cm" and csv_take.rate == 30.0
    np.testing.assert_allclose(csv_take.positions, tracked.take.positions, atol=1e-5)
    return tracked, csv_take, video


@needs_tracker
def test_video_of_a_moving_still_face_gives_no_expression(tmp_path, ict_bank):
    from facebank.track.video import video_pipeline

    tracked, take, _ = _track_video(tmp_path, MAKE_RIGID, 90)
    # the head motion was there and was measured: scale +-10 %, in-plane turn +-10 deg
    pose = tracked.head_pose
    scale = np.linalg.norm(pose[:, :3, 0], axis=1)
    turn = np.degrees(np.arctan2(pose[:, 1, 0], pose[:, 0, 0]))
    assert 1.15 < scale.max() / scale.min() < 1.3 and 17 < np.ptp(turn) < 23
    # --out wrote the head's rotation beside the take: the turn about the take's mean orientation, which
    # `facebank solve --head` exports as the character's head motion
    from facebank.formats.headpose import read_head_csv

    head_t, head = read_head_csv(tmp_path / "clip.head.csv")
    np.testing.assert_allclose(head_t, take.times, atol=1e-5)
    roll = np.degrees(np.arctan2(head[:, 1, 0], head[:, 0, 0]))
    np.testing.assert_allclose(roll, turn - turn.mean(), atol=0.3)
    np.testing.assert_array_equal(head[:, :3, 3], 0.0)
    pipe = video_pipeline(ict_bank)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w = pipe.take(take).weights
    total = w.sum(axis=1)
    print(f"moving still face: mean sum of weights {total.mean():.3f}, max {total.max():.3f}; top "
          + ", ".join(f"{pipe.names[i]} {w[:, i].mean():.3f}" for i in np.argsort(-w.mean(0))[:3]))
    assert total.mean() <= 0.2


@needs_tracker
@pytest.mark.parametrize("kind", ["turn", "scale", "shift"])
def test_a_still_face_moved_by_random_curves_gives_no_expression(tmp_path, ict_dir, kind):
    """A still photo turned (+-10 deg), scaled (+-10 %) or shifted (15, 10 px) by a random smooth curve, each
    motion on its own, through the video character: no expression on any frame, the first included (the
    tracker's first pass on a newly found face is re-tracked)."""
    import facebank
    from facebank.pipeline import FramePipeline
    from facebank.track.video import landmarks_take, read_landmarks

    video = tmp_path / f"{kind}.avi"
    subprocess.run([str(PY), "-c", MAKE_RIGID_CURVES, str(video), "150", kind, "1"], check=True, timeout=120,
                   capture_output=True)
    npz = tmp_path / f"{kind}.npz"
    _run(["--video", str(video), "--save", str(npz), "--quiet"])
    ch = facebank.load_character(MAPS["ict-video"].with_name("mediapipe-ict-video-character.toml"))
    lm_, times, _ = read_landmarks(npz)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w = FramePipeline.from_character(ch).take(landmarks_take(lm_, times, marker_map=ch.marker_map).take).weights
    total = w.sum(axis=1)
    print(f"{kind}: sum of weights mean {total.mean():.3f}, max {total.max():.3f} (frame {int(np.argmax(total))})")
    assert total.mean() <= 0.1 and total.max() <= 0.25


@needs_tracker
def test_video_jaw_stretch_moves_jawOpen(tmp_path, ict_bank):
    from facebank.track.video import video_pipeline

    tracked, take, video = _track_video(tmp_path, MAKE_JAW, 60, 14.0)
    stretch = np.loadtxt(str(video) + ".stretch")
    pipe = video_pipeline(ict_bank)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w = pipe.take(take).weights
    jaw = w[:, pipe.names.index("jawOpen")]
    r = float(np.corrcoef(jaw, stretch)[0, 1])
    print(f"jaw stretch: jawOpen correlation {r:.3f}, jawOpen at the widest {jaw[np.argmax(stretch)]:.2f}")
    assert r >= 0.9
    assert jaw[np.argmax(stretch)] > 0.1 and jaw[np.argmin(stretch)] < 0.05


@needs_tracker
def test_video_character_live_and_offline(tmp_path, ict_dir):
    """facebank track --send into facebank live with the video character, and facebank solve of --out."""
    import time

    from facebank.live.server import LiveServer
    from facebank.pipeline import FramePipeline

    ch = _video_character(ict_dir, tmp_path)
    _, take, video = _track_video(tmp_path, MAKE_RIGID, 90)
    offline = FramePipeline.from_character(ch).take(take).weights
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        live = LiveServer(ch.solve_bank(), ch.marker_map, character=ch, listen=("127.0.0.1", 0), neutral_frames=10,
                          vmc=None, osc=None)
    live.start()
    got = []
    try:
        host, port = live.address[:2]
        proc = subprocess.Popen([str(PY), str(TRACKER), "--video", str(video), "--map", str(MAPS["ict-video"]),
                                 "--send", f"{host}:{port}", "--quiet", "--realtime"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        seen = -1
        while proc.poll() is None:      # sample the published pose as the frames arrive (30 Hz, --realtime)
            if live.solved > seen and live.solved > 10:
                seen = live.solved
                got.append(np.array(live.weights, dtype=np.float64))
            time.sleep(0.01)
        assert proc.returncode == 0, proc.stderr.read()[-2000:]
        time.sleep(0.2)
        st = live.stats()
    finally:
        live.stop()
    # the first 9 frames go into the neutral (the median of 10), the rest are solved
    assert st.frames == 90 and st.solved == 81 and st.dropped.pop("no_neutral") == 9, st
    assert sum(st.dropped.values()) == 0, st
    w = np.array(got)
    assert len(w) > 20 and np.isfinite(w).all()
    print(f"live, video character: mean sum of weights {w.sum(1).mean():.3f} over {len(w)} published poses; "
          f"offline {offline.sum(1).mean():.3f}")
    assert w.sum(1).mean() <= 0.2 and offline.sum(1).mean() <= 0.2  # live reaches the offline bound
