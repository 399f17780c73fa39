"""The live server end to end on loopback: UDP sender -> LiveServer -> OSC receiver."""

from __future__ import annotations

import io
import socket
import struct
import threading
import time
import warnings

import numpy as np
import pytest

from facebank.bank import Bank
from facebank.binding import MarkerEntry, MarkerMap
from facebank.errors import FacebankError
from facebank.live.protocol import encode_frame, encode_livelink, encode_osc, osc_messages
from facebank.live.server import LiveServer, arkit_mapping, read_arkit_mapping
from facebank.names import arkit_names


# ---------------------------------------------------------------------------------------------------
# a small synthetic bank: a 12 x 12 grid, 6 expressions, 16 markers (mm)

def small_bank(names=("jawOpen", "eyeBlink_L", "eyeBlink_R", "mouthSmile_L", "mouthSmile_R", "browInnerUp_L"),
               seed=0):
    rng = np.random.default_rng(seed)
    n = 12
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    neutral = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], axis=1) * 10.0
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            faces += [(a, a + 1, a + n + 1), (a, a + n + 1, a + n)]
    deltas = np.zeros((len(names), n * n, 3))
    for e in range(len(names)):
        cx, cy = rng.uniform(2, 9, 2)
        g = np.exp(-((xs.ravel() - cx) ** 2 + (ys.ravel() - cy) ** 2) / 6.0)
        deltas[e] = g[:, None] * rng.normal(0, 3, 3)
    return Bank(names=tuple(names), neutral=neutral, deltas=deltas, face_sizes=np.full(len(faces), 3),
                face_vertices=np.asarray(faces).ravel(), source="<small bank>")


def small_map(units="mm", k=16, seed=1):
    rng = np.random.default_rng(seed)
    verts = rng.choice(144, k, replace=False)
    return MarkerMap(markers=tuple(MarkerEntry(name=f"m{i}", vertex=int(v)) for i, v in enumerate(verts)),
                     units=units, source="<small map>")


def markers_for(bank, mmap, weights):
    """Marker positions (T, K, 3) of the bank posed by weights (T, N), in the bank's units."""
    b = mmap.bind(bank)
    pts = b.points(bank.neutral)
    a = b.points(bank.deltas)  # (N, K, 3)
    return pts[None] + np.einsum("tn,nkd->tkd", weights, a)


class Receiver:
    """An OSC receiver on loopback collecting /facebank/weights and VMC bundles."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(10.0)
        self.address = self.sock.getsockname()

    def weights(self):
        """Wait for the next /facebank/weights: (frame, time, weights)."""
        while True:
            data = self.sock.recv(65536)
            msgs = list(osc_messages(data))
            if msgs and msgs[0][0] == b"/facebank/weights":
                _, tags, pos, _end, _ = msgs[0]
                frame, t = struct.unpack_from(">id", data, pos)
                return frame, t, np.frombuffer(data, ">f4", count=len(tags) - 2, offset=pos + 12).astype(float)

    def close(self):
        self.sock.close()


@pytest.fixture
def rx():
    r = Receiver()
    yield r
    r.close()


def _sender():
    return socket.socket(socket.AF_INET, socket.SOCK_DGRAM)


def test_end_to_end_matches_offline_solve(rx):
    from facebank.demo import build_demo
    from facebank.retarget import retarget

    demo = build_demo(frames=40, occlusion=0.05)
    take = demo.take
    srv = LiveServer(demo.bank, demo.marker_map, listen=("127.0.0.1", 0), neutral_frames=1, units=take.units, vmc=None,
                     osc=rx.address, filter="none")
    tx = _sender()
    got = {}
    with srv:
        for i in range(take.n_frames):
            tx.sendto(encode_frame(i, float(take.times[i]), take.positions[i], double=True), srv.address)
            frame, t, w = rx.weights()
            got[frame] = w
            assert t == pytest.approx(take.times[i])
    assert sorted(got) == list(range(take.n_frames))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        off = retarget(demo.bank, demo.marker_map, take)
    live = np.array([got[i] for i in range(take.n_frames)])
    np.testing.assert_allclose(live, off.weights, atol=1e-5)  # float32 on the wire
    st = srv.stats()
    assert st.solved == take.n_frames and sum(st.dropped.values()) == 0


def test_causal_filter_live_equals_filter_then_offline_solve(rx):
    from facebank.filter import ConstantVelocityKalman, filter_take
    from facebank.retarget import retarget
    from facebank.take import Take

    bank, mmap = small_bank(), small_map()
    rng = np.random.default_rng(3)
    T = 30
    w = np.clip(np.cumsum(rng.normal(0, 0.08, (T, bank.n_expressions)), axis=0), 0, 1)
    w[0] = 0
    pos = markers_for(bank, mmap, w) + rng.normal(0, 0.05, (T, 16, 3))
    pos[10:13, 4] = np.nan  # bridged (3 frames <= max_gap)
    take = Take(names=mmap.names, positions=pos, rate=60.0, units="mm")
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=rx.address, filter="kalman", max_gap=5)
    tx = _sender()
    live, left = [], []
    with srv:
        for i in range(T):
            tx.sendto(encode_frame(i, float(take.times[i]), take.positions[i], double=True), srv.address)
            live.append(rx.weights()[2])
            left.append(srv.stats().left_out)
    assert max(left) == 0  # the gap was bridged by prediction
    filt = filter_take(take, ConstantVelocityKalman((16, 3), max_gap=5))
    off = retarget(bank, mmap, filt)
    np.testing.assert_allclose(np.array(live), off.weights, atol=1e-4)


def test_long_gap_is_bridged_then_left_out(rx):
    bank, mmap = small_bank(), small_map()
    p0 = markers_for(bank, mmap, np.zeros((1, bank.n_expressions)))[0]
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=rx.address, filter="kalman", max_gap=3)
    tx = _sender()
    left = []
    with srv:
        for i in range(10):
            p = p0.copy()
            if i >= 2:
                p[5] = np.nan
            tx.sendto(encode_frame(i, i / 60, p), srv.address)
            rx.weights()
            left.append(srv.stats().left_out)
    assert left[:5] == [0, 0, 0, 0, 0]  # missing in frames 2, 3, 4: bridged
    assert left[5:] == [1] * 5          # then left out of the solve
    assert srv.stats().missing == 1


def test_neutral_waits_for_a_complete_frame_and_can_be_recaptured(rx):
    bank, mmap = small_bank(), small_map()
    p0 = markers_for(bank, mmap, np.zeros((1, bank.n_expressions)))[0]
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=rx.address, filter="none")
    tx = _sender()
    with srv:
        incomplete = p0.copy()
        incomplete[0] = np.nan
        tx.sendto(encode_frame(0, 0.0, incomplete), srv.address)
        deadline = time.monotonic() + 10
        while srv.stats().dropped["no_neutral"] == 0 and time.monotonic() < deadline:
            time.sleep(0.005)  # no reply comes for a frame without a neutral
        assert srv.stats().dropped["no_neutral"] == 1
        shifted = p0 + 1.0
        tx.sendto(encode_frame(1, 0.01, p0), srv.address)
        _, _, w = rx.weights()
        assert np.allclose(w, 0, atol=1e-6)
        tx.sendto(encode_frame(2, 0.02, shifted), srv.address)
        rx.weights()
        tx.sendto(encode_osc("/facebank/neutral", ""), srv.address)
        tx.sendto(encode_frame(3, 0.03, shifted), srv.address)  # the new neutral
        _, _, w = rx.weights()
        assert np.allclose(w, 0, atol=1e-6)
        np.testing.assert_allclose(srv.neutral, shifted)


def test_vmc_bundle_carries_every_shape_then_apply(rx):
    bank, mmap = small_bank(), small_map()
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=rx.address, osc=None, filter="none",
                     vmc_names=[f"S{i}" for i in range(bank.n_expressions)])
    p = markers_for(bank, mmap, np.array([[0.0] * 6, [0.5, 0, 0, 0, 0, 0]]))
    tx = _sender()
    with srv:
        tx.sendto(encode_frame(0, 0.0, p[0]), srv.address)
        rx.sock.recv(65536)
        tx.sendto(encode_frame(1, 0.1, p[1]), srv.address)
        data = rx.sock.recv(65536)
    from pythonosc.osc_bundle import OscBundle

    assert OscBundle.dgram_is_bundle(data)
    msgs = [c for c in OscBundle(data)]
    assert [m.address for m in msgs] == ["/VMC/Ext/Blend/Val"] * 6 + ["/VMC/Ext/Blend/Apply"]
    vals = {m.params[0]: m.params[1] for m in msgs[:-1]}
    assert list(vals) == [f"S{i}" for i in range(6)]
    assert vals["S0"] == pytest.approx(0.5, abs=1e-4)


def test_vmc_without_bundles():
    from facebank.live.output import VmcOutput

    r = Receiver()
    out = VmcOutput(["a", "b"], *r.address, bundle=False)
    out.send_weights(np.array([0.25, 0.75]))
    from pythonosc.osc_message import OscMessage

    msgs = [OscMessage(r.sock.recv(1024)) for _ in range(3)]
    assert [(m.address, m.params) for m in msgs] == [("/VMC/Ext/Blend/Val", ["a", 0.25]),
                                                      ("/VMC/Ext/Blend/Val", ["b", 0.75]),
                                                      ("/VMC/Ext/Blend/Apply", [])]
    r.close()
    out.close()


def test_livelink_input_maps_arkit_weights_by_name(rx):
    bank = small_bank()
    srv = LiveServer(bank, None, input="livelink", listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=rx.address)
    v = np.zeros(61)
    ark = arkit_names()
    v[ark.index("jawOpen")] = 0.6
    v[ark.index("eyeBlinkLeft")] = 0.3
    v[ark.index("browInnerUp")] = 1.5  # beyond the bound: clipped
    tx = _sender()
    with srv:
        tx.sendto(encode_livelink(1, v), srv.address)
        _, _, w = rx.weights()
    got = dict(zip(bank.names, w))
    assert got["jawOpen"] == pytest.approx(0.6) and got["eyeBlink_L"] == pytest.approx(0.3)
    assert got["eyeBlink_R"] == 0 and got["browInnerUp_L"] == pytest.approx(1.0)


def test_arkit_mapping_file(tmp_path):
    bank = small_bank(names=("open", "blinkL"))
    with pytest.raises(FacebankError, match="no bank expression matches an ARKit name"):
        arkit_mapping(bank.names)
    f = tmp_path / "m.toml"
    f.write_text('open = { jawOpen = 1.0, mouthClose = -0.5 }\nblinkL = { eyeBlinkLeft = 1.0 }\n')
    m = read_arkit_mapping(f, bank.names)
    assert m.shape == (2, 52) and m[0, arkit_names().index("mouthClose")] == -0.5
    f.write_text('open = { jawOpn = 1.0 }\n')
    with pytest.raises(FacebankError, match="open.jawOpn: not one of the 52 ARKit names"):
        read_arkit_mapping(f, bank.names)


def test_feed_receives_frames_with_markers(rx):
    from websockets.sync.client import connect

    from facebank.live.wsfeed import WeightFeed

    bank, mmap = small_bank(), small_map()
    feed = WeightFeed("127.0.0.1", 0).start()
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=rx.address, filter="none", feed=feed,
                     feed_hz=0)
    p = markers_for(bank, mmap, np.zeros((1, 6)))[0]
    tx = _sender()
    import json

    try:
        with srv, connect(feed.url) as ws:
            hello = json.loads(ws.recv(timeout=5))
            assert hello["type"] == "hello" and hello["names"] == list(bank.names)
            assert hello["markers"] == list(mmap.names)
            tx.sendto(encode_frame(0, 0.0, p), srv.address)
            rx.weights()
            msg = json.loads(ws.recv(timeout=5))
            assert msg["type"] == "frame" and msg["frame"] == 0 and len(msg["weights"]) == 6
            np.testing.assert_allclose(np.array(msg["markers"]), p, atol=1e-9)
            assert msg["head"] is None and msg["solve_us"] > 0
    finally:
        feed.stop()


def test_status_line_and_bind_errors():
    bank, mmap = small_bank(), small_map()
    out = io.StringIO()
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, status=out, status_interval=0.05)
    t = threading.Thread(target=srv.serve, args=(0.3,))
    t.start()
    t.join(10)
    srv.stop()
    assert "Hz | solve" in out.getvalue() and "dropped 0" in out.getvalue()
    with pytest.raises(FacebankError, match="--listen 127.0.0.1:.*cannot bind"):
        s2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s2.bind(("127.0.0.1", 0))
        try:
            LiveServer(bank, mmap, listen=s2.getsockname(), neutral_frames=1, vmc=None)
        finally:
            s2.close()
    with pytest.raises(FacebankError, match="marker input needs a marker map"):
        LiveServer(bank, None, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None)


def test_recording_during_a_session(tmp_path, rx):
    from facebank.formats import read_take
    from facebank.formats.fbrec import Recorder, read_recording

    bank, mmap = small_bank(), small_map()
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=rx.address, filter="none")
    f = srv.recorder_fields()
    rec = Recorder(tmp_path / "s.fbrec", markers=f["markers"], dims=f["dims"], names=f["names"], units=f["units"])
    srv.recorder = rec
    rng = np.random.default_rng(0)
    w = np.clip(rng.uniform(0, 0.8, (12, 6)), 0, 1)
    w[0] = 0
    p = markers_for(bank, mmap, w)
    tx = _sender()
    sent = []
    with srv:
        for i in range(12):
            tx.sendto(encode_frame(100 + i, 5.0 + i / 60, p[i], double=True), srv.address)
            sent.append(rx.weights()[2])
    rec.close(srv.stats().__dict__)
    r = read_recording(tmp_path / "s.fbrec")
    assert r.n_frames == 12 and r.torn_bytes == 0 and r.end["solved"] == 12
    np.testing.assert_array_equal(r.frames, np.arange(100, 112))
    np.testing.assert_allclose(r.markers, p.astype(np.float32), atol=1e-5)
    np.testing.assert_allclose(r.weights, np.array(sent), atol=1e-6)
    np.testing.assert_allclose(r.sender_times, 5.0 + np.arange(12) / 60)
    assert np.all(np.diff(r.times) > 0)
    np.testing.assert_allclose(r.neutral, p[0], atol=1e-5)
    take = read_take(tmp_path / "s.fbrec")
    assert take.names == mmap.names and take.n_frames == 12


def _free_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_cli_live_records_and_solve_reads_the_session(tmp_path, rx, capsys):
    from facebank.cli import main
    from facebank.formats.maptoml import write_map
    from facebank.formats.obj import write_obj

    bank, mmap = small_bank(), small_map()
    folder = tmp_path / "bank"
    folder.mkdir()
    write_obj(folder / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, n in enumerate(bank.names):
        write_obj(folder / f"{n}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    mfile = write_map(tmp_path / "map.toml", mmap)
    port = _free_port()
    session = tmp_path / "s.fbrec"
    argv = ["live", str(folder), "--map", str(mfile), "--listen", f"127.0.0.1:{port}", "--no-vmc",
            "--osc", f"{rx.address[0]}:{rx.address[1]}", "--record", str(session), "--duration", "4", "--quiet",
            "--neutral-frames", "1"]
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("rc", main(argv)))
    t.start()
    p = markers_for(bank, mmap, np.linspace(0, 0.5, 20)[:, None] * np.ones((1, 6)))
    tx = _sender()
    got = 0
    deadline = time.monotonic() + 120  # a clean clone compiles the solver's kernels first
    i = 0
    while got < 20 and time.monotonic() < deadline and t.is_alive():
        tx.sendto(encode_frame(i, i / 60, p[i % 20]), ("127.0.0.1", port))
        rx.sock.settimeout(0.2)
        try:
            frame, _, _ = rx.weights()
            got += 1
            i += 1
        except TimeoutError:
            pass  # the server was still loading
    t.join(120)
    assert result.get("rc") == 0 and got == 20
    text = capsys.readouterr().out
    assert f"listening: udp://127.0.0.1:{port}" in text and f"recording: {session}" in text
    assert main(["solve", str(folder), str(session), "--map", str(mfile), "-o", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "weights.csv").exists()


def _write_bank(folder, bank, neutral="neutral"):
    from facebank.formats.obj import write_obj

    folder.mkdir()
    write_obj(folder / f"{neutral}.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, n in enumerate(bank.names):
        write_obj(folder / f"{n}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)


def test_character_drives_its_accessories_live(tmp_path, rx):
    from facebank.character import load_character

    bank, mmap = small_bank(), small_map()
    _write_bank(tmp_path / "face", bank)
    teeth = Bank(names=("open", "clench"), neutral=np.eye(3) * 10, deltas=np.array([np.eye(3), -np.eye(3)]),
                 face_sizes=[3], face_vertices=[0, 1, 2])
    _write_bank(tmp_path / "teeth", teeth, neutral="teeth_neutral")
    lines = ['name = "hero"', 'units = "mm"', "[bank]", 'source = "face"', "[filter]", 'causal = "one-euro"',
             "min_cutoff = 50.0", "[accessories.teeth]", 'kind = "bank"', 'source = "teeth"',
             'neutral = "teeth_neutral"', "[[accessories.teeth.drivers]]", 'target = "open"',
             "sources = { jawOpen = 1.0 }"]
    for m in mmap.markers:
        lines += [f"[markers.{m.name}]", f"vertex = {m.vertex}"]
    (tmp_path / "hero.toml").write_text("\n".join(lines) + "\n")
    ch = load_character(tmp_path / "hero.toml")
    srv = LiveServer(ch.solve_bank(), character=ch, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=rx.address)
    face = ch.rig().bank.names  # the OBJ folder's order
    tn = ch.accessories[0].bank.names
    assert sorted(face) == sorted(bank.names) and srv.out_names == face + tuple(f"teeth.{n}" for n in tn)
    w = np.zeros((30, bank.n_expressions))
    w[10:, 0] = 0.6  # jawOpen held
    p = markers_for(bank, mmap, w)
    tx = _sender()
    with srv:
        for i in range(30):
            tx.sendto(encode_frame(i, i / 60, p[i]), srv.address)
            _, _, out = rx.weights()
    jaw = out[face.index("jawOpen")]
    assert jaw == pytest.approx(0.6, abs=0.02)             # the face, through the one-euro filter
    acc = dict(zip(tn, out[len(face):]))
    assert acc["open"] == pytest.approx(jaw, abs=1e-6)     # teeth.open follows jawOpen
    assert acc["clench"] == 0.0


def test_neutral_from_a_tracker_that_never_sees_some_markers(rx):
    from facebank.pipeline import NEUTRAL_WAIT

    bank, mmap = small_bank(), small_map()
    p0 = markers_for(bank, mmap, np.zeros((1, bank.n_expressions)))[0]
    p0[15] = np.nan  # never tracked
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=rx.address, filter="none")
    tx = _sender()
    with srv:
        for i in range(NEUTRAL_WAIT):
            tx.sendto(encode_frame(i, i / 60, p0), srv.address)
            deadline = time.monotonic() + 10
            while srv.stats().dropped["no_neutral"] <= i and time.monotonic() < deadline:
                time.sleep(0.002)
        tx.sendto(encode_frame(NEUTRAL_WAIT, NEUTRAL_WAIT / 60, p0), srv.address)
        _, _, w = rx.weights()  # taken as the neutral, without marker 15
        assert np.allclose(w, 0, atol=1e-6) and np.isnan(srv.neutral[15]).all()
        p1 = p0.copy()
        p1[15] = [1.0, 2.0, 3.0]  # seen at last: its first sample is its neutral
        tx.sendto(encode_frame(NEUTRAL_WAIT + 1, (NEUTRAL_WAIT + 1) / 60, p1), srv.address)
        rx.weights()
        np.testing.assert_allclose(srv.neutral[15], [1.0, 2.0, 3.0])


def _character_3d(tmp_path, bank, mmap, *, stable=()):
    _write_bank(tmp_path / "face", bank)
    lines = ['name = "hero"', 'units = "mm"', "[bank]", 'source = "face"', "[solve]", "dims = 3"]
    if stable:
        lines += ["[stabilise]", "markers = [" + ", ".join(f'"{m}"' for m in stable) + "]"]
    for m in mmap.markers:
        lines += [f"[markers.{m.name}]", f"vertex = {m.vertex}"]
    path = tmp_path / "hero.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_3d_character_solves_2d_packets(tmp_path, rx):
    """``dims=2`` with a 3D character: x, y packets are solved against its bank in the image plane."""
    from facebank.character import load_character

    bank, mmap = small_bank(), small_map(k=24)
    ch = load_character(_character_3d(tmp_path, bank, mmap))
    srv = LiveServer(ch.solve_bank(), character=ch, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None,
                     osc=rx.address, filter="none", dims=2)
    assert srv.dims == 2 and srv.pipeline.dims == 2
    names = ch.rig().bank.names
    truth = np.zeros((2, len(names)))
    truth[1, names.index("jawOpen")] = 0.6
    truth[1, names.index("mouthSmile_L")] = 0.3
    order = [bank.names.index(n) for n in names]
    p = markers_for(bank, mmap, truth[:, np.argsort(order)])  # the OBJ folder's order -> the bank's
    tx = _sender()
    with srv:
        for i in range(2):
            tx.sendto(encode_frame(i, i / 60, p[i, :, :2]), srv.address)
            _, _, w = rx.weights()
    np.testing.assert_allclose(w, truth[1], atol=1e-4)
    st = srv.stats()
    assert st.solved == 2 and st.dropped["malformed"] == 0
    # the character's own dims when none is asked for
    assert LiveServer(ch.solve_bank(), character=ch, listen=("127.0.0.1", 0), vmc=None, osc=None).dims == 3


def test_cli_live_2d_with_a_3d_character_and_malformed_packets_said_once(tmp_path, rx, capsys):
    """``facebank live CHARACTER --2d`` over real UDP: 2D frames are solved; 3D frames sent to it are
    malformed, said once with the reason and counted."""
    from facebank.cli import main

    bank, mmap = small_bank(), small_map(k=24)
    path = _character_3d(tmp_path, bank, mmap, stable=("m0", "m1", "m2"))
    port = _free_port()
    argv = ["live", str(path), "--2d", "--listen", f"127.0.0.1:{port}", "--no-vmc", "--osc",
            f"{rx.address[0]}:{rx.address[1]}", "--duration", "4", "--quiet", "--neutral-frames", "1",
            "--filter", "none"]
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("rc", main(argv)))
    t.start()
    w = np.zeros((20, bank.n_expressions))
    w[:, bank.names.index("jawOpen")] = np.linspace(0, 0.5, 20)
    p = markers_for(bank, mmap, w)
    tx = _sender()
    got, i = {}, 0
    deadline = time.monotonic() + 120
    while len(got) < 20 and time.monotonic() < deadline and t.is_alive():
        tx.sendto(encode_frame(i, i / 60, p[i % 20, :, :2]), ("127.0.0.1", port))
        rx.sock.settimeout(0.2)
        try:
            frame, _, out = rx.weights()
            got[frame] = out
            i += 1
        except TimeoutError:
            pass  # the server was still loading
    for j in range(3):  # a 3D sender at a 2D server
        tx.sendto(encode_frame(100 + j, 10.0 + j, p[0]), ("127.0.0.1", port))
    t.join(120)
    assert result.get("rc") == 0 and len(got) == 20
    from facebank.character import load_character

    face = load_character(path).rig().bank.names
    jaw = np.array([got[k][face.index("jawOpen")] for k in range(20)])
    np.testing.assert_allclose(jaw, np.linspace(0, 0.5, 20), atol=1e-4)
    captured = capsys.readouterr()
    assert "head stabilisation (m0, m1, m2) needs 3D markers and is off" in captured.err
    said = [ln for ln in captured.err.splitlines() if "malformed packets" in ln]
    assert said == ["warning: live: dropping malformed packets (/facebank/frame: 72 coordinates, expected 48 "
                    "(24 markers x 2) or 57 with a head rotation: 24 markers x 3 coordinates, leave out --2d); "
                    "the status line counts them as malformed"]
    assert "malformed 3" in captured.out
