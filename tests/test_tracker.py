"""The MediaPipe tracker: its own process and interpreter, the shipped maps, OSC into facebank live.

The tracker runs in ``.venv-track`` (mediapipe 0.10.21 needs numpy < 2); tests that run it skip, with
the setup lines, when that interpreter is absent. Map and geometry tests run everywhere.
"""

from __future__ import annotations

import ast
import re
import socket
import subprocess
import threading
import warnings

import numpy as np
import pytest

from facebank.formats.maptoml import read_map
from facebank.track import MAPS, SETUP, TRACKER, resolve_map, tracker_python

PY = tracker_python()
needs_tracker = pytest.mark.skipif(PY is None, reason=f"no .venv-track with mediapipe; set it up with: {SETUP}")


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

def test_tracker_imports_nothing_from_facebank():
    tree = ast.parse(TRACKER.read_text())
    mods = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, "relative import in the tracker"
            mods.add(node.module.split(".")[0])
    third_party = mods - {"__future__", "argparse", "math", "re", "sys", "time", "tomllib", "dataclasses",
                          "pathlib"}
    assert third_party <= {"numpy", "cv2", "mediapipe", "pythonosc", "skimage"}, third_party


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


@pytest.mark.parametrize("which", ["demo", "ict"])
def test_shipped_maps_name_landmarks(which):
    mm = read_map(MAPS[which])
    idx = [int(re.fullmatch(r"mp(\d{3})", n).group(1)) for n in mm.names]
    assert idx == sorted(idx) and idx[0] == 0 and max(idx) < 478
    assert set(range(468)) <= set(idx)
    assert (468 in idx and 473 in idx) == (which == "ict")  # iris centres drive gaze on ICT
    assert set(mm.extra["stabilise"]["markers"]) <= set(mm.names)
    assert mm.extra["track"]["eye_corner_distance"] > 5  # cm: a human-sized face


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
        pytest.skip(f"no .venv-track with mediapipe; set it up with: {SETUP}")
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

    stop = threading.Event()
    th = threading.Thread(target=listen, daemon=True)
    th.start()
    out = _run(["--video", str(video), "--map", str(MAPS["demo"]), "--send", f"127.0.0.1:{sock.getsockname()[1]}",
                "--quiet"])
    stop.set()
    th.join(5)
    sock.close()
    assert "face found in 30" in out
    lps = float(re.search(r"= ([\d,]+) landmarks/s", out).group(1).replace(",", ""))
    assert lps > 0
    assert len(got) == 30 and all(m.address == "/facebank/frame" for m in got)
    assert [m.params[0] for m in got] == list(range(30))
    k = len(mm.names)
    pts = np.array([m.params[2:] for m in got], dtype=np.float64)
    assert pts.shape == (30, 3 * k) and np.isfinite(pts).all()
    pts = pts.reshape(30, k, 3)
    eye = np.linalg.norm(pts[:, mm.names.index("mp033")] - pts[:, mm.names.index("mp263")], axis=1)
    np.testing.assert_allclose(eye, mm.extra["track"]["eye_corner_distance"], rtol=1e-5)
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
    w = live.weights() if callable(getattr(live, "weights", None)) else live.weights
    assert np.all(np.isfinite(w))
