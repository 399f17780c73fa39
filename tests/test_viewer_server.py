"""The viewer's server side without a browser: mask, keys, session operations, HTTP routes, the feed."""

from __future__ import annotations

import json
import tomllib
import urllib.error
import urllib.request
import warnings

import numpy as np
import pytest

from facebank.errors import FacebankError
from facebank.formats.weights import read_weights_csv, write_weights_csv
from facebank.viewer import Key, ViewerSession, interpolate_keys, load_timeline, mask_edges, start_viewer


@pytest.fixture(scope="module")
def demo():
    from facebank.demo import build_demo

    return build_demo(frames=90)


@pytest.fixture()
def session(demo):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ViewerSession(demo.bank, demo.binding, marker_map=demo.marker_map)


@pytest.fixture(scope="module")
def viewer(demo):
    v = start_viewer(demo.bank, demo.binding, port=0, marker_map=demo.marker_map, take=demo.take)
    yield v
    v.stop()


# ------------------------------------------------------------------------------------------- mask

def test_mask_edges_square_with_centre():
    p = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 0]], float)
    e = mask_edges(p)
    assert {tuple(x) for x in e} >= {(0, 4), (1, 4), (2, 4), (3, 4)}
    assert (e[:, 0] < e[:, 1]).all()


def test_mask_edges_drop_long_hull_edges():
    # a dense grid plus one far point: the edges to it are far longer than the median and are dropped
    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0)), -1).reshape(-1, 2)
    p = np.vstack([g, [[40.0, 2.0]]])
    e = mask_edges(p)
    assert not (e == len(p) - 1).any()


def test_mask_edges_collinear_and_tiny():
    assert mask_edges(np.zeros((1, 3))).shape == (0, 2)
    e = mask_edges(np.array([[0, 0], [2, 0], [1, 0]], float))
    assert {tuple(x) for x in e} == {(0, 2), (1, 2)}


def test_demo_mask_is_connected(session):
    k = session.binding.n_markers
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    e = session.edges
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(k, k))
    assert connected_components(g, directed=False)[0] == 1


# ------------------------------------------------------------------------------------------- keys

def test_interpolate_keys_linear_and_smooth():
    keys = [Key(1.0, np.array([0.0, 1.0])), Key(0.0, np.array([1.0, 0.0]))]  # unsorted on purpose
    t, w = interpolate_keys(keys, rate=10, interpolation="linear")
    assert t[0] == 0.0 and t[-1] == pytest.approx(1.0) and len(t) == 11
    np.testing.assert_allclose(w[5], [0.5, 0.5], atol=1e-12)
    t, w = interpolate_keys(keys, rate=100, interpolation="smooth")
    np.testing.assert_allclose(w[0], [1, 0]); np.testing.assert_allclose(w[-1], [0, 1])
    assert abs(w[1, 0] - 1.0) < 1e-3  # flat at the key
    assert w.min() >= 0 and w.max() <= 1


def test_interpolate_keys_errors():
    with pytest.raises(FacebankError, match="no keys"):
        interpolate_keys([])
    with pytest.raises(FacebankError, match="unknown interpolation 'cubic'"):
        interpolate_keys([Key(0, np.zeros(2))], interpolation="cubic")
    with pytest.raises(FacebankError, match="rate must be > 0"):
        interpolate_keys([Key(0, np.zeros(2))], rate=0)


def test_keys_export_like_a_take(session, tmp_path):
    session.add_key(0.0)
    session.set_weights({"jawOpen": 0.8, "mouthSmile_L": 0.5})
    session.add_key(2.0)
    p = session.export_keys(tmp_path / "keys.csv", rate=10)
    names, times, weights = read_weights_csv(p)
    assert names == session.bank.names and len(times) == 21
    j = session.bank.index("jawOpen")
    assert weights[0, j] == 0 and weights[-1, j] == pytest.approx(0.8)
    # a second key at the same time replaces the first
    session.add_key(2.0)
    assert [k.time for k in session.keys] == [0.0, 2.0]
    session.delete_key(0)
    assert [k.time for k in session.keys] == [2.0]
    with pytest.raises(FacebankError, match=r"key: index 5 is outside 0\.\.0"):
        session.delete_key(5)


# ---------------------------------------------------------------------------------------- session

def test_drag_resolves_the_whole_face(session):
    k = session.binding.names.index("Mouth_L")
    before = session.weights.copy()
    target = session.mask[k] + [0.6, 0.5, 0.0]  # corner of the mouth up and out: a smile
    msg = session.drag(k, target)
    w = session.weights
    assert not np.allclose(w, before)
    assert w[session.bank.index("mouthSmile_L")] > 0.3
    assert (w >= session.lo - 1e-12).all() and (w <= session.hi + 1e-12).all()
    np.testing.assert_allclose(msg["mask"][k], target)  # the dragged point stays under the pointer
    others = np.delete(np.arange(session.binding.n_markers), k)
    np.testing.assert_allclose(msg["mask"][others], session.fit()[others])  # the rest sit on the face
    session.drag(k, target, release=True)
    np.testing.assert_allclose(session.mask, session.fit())  # on release every point snaps onto the face


def test_drag_errors(session):
    with pytest.raises(FacebankError, match=r"marker index 99 is outside 0\.\.43"):
        session.drag(99, [0, 0, 0])
    with pytest.raises(FacebankError, match="position must be 3 finite numbers"):
        session.drag(0, [0, np.nan, 0])
    with pytest.raises(FacebankError, match="marker 'Nope' is not in the map"):
        session.drag("Nope", [0, 0, 0])


def test_bounds_apply_to_the_running_solve(session):
    k = session.binding.names.index("Mouth_L")
    session.drag(k, session.mask[k] + [0.6, 0.5, 0.0], release=True)
    j = session.bank.index("mouthSmile_L")
    assert session.weights[j] > 0.3
    seen = []
    session.on_bounds(lambda lo, hi: seen.append(hi[j]))
    session.set_bounds("mouthSmile_L", hi=0.1)
    assert session.weights[j] <= 0.1 + 1e-12
    assert seen == [0.1]
    with pytest.raises(FacebankError, match="bounds: mouthSmile_L needs finite lo <= hi, got lo 0.5, hi 0.1"):
        session.set_bounds(j, lo=0.5)
    with pytest.raises(FacebankError, match="unknown expression 'smile'"):
        session.set_bounds("smile", hi=1)


def test_gains_resolve_a_take(demo):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = ViewerSession(demo.bank, demo.binding, marker_map=demo.marker_map, take=demo.take)
    w0 = s.timeline.weights.copy()
    got = []
    s.on_gains(got.append)
    s.set_gain("Mouth_L", 2.0)
    assert got and got[0][s.binding.names.index("Mouth_L")].tolist() == [2.0, 2.0, 2.0]
    assert not np.allclose(s.timeline.weights, w0)
    with pytest.raises(FacebankError, match=r"gain: marker Mouth_L needs 1 or 3 finite numbers"):
        s.set_gain("Mouth_L", [1, 2])


def test_set_weights_clips_to_bounds(session):
    session.set_bounds("jawOpen", hi=0.5)
    session.set_weights({"jawOpen": 0.9})
    assert session.weights[session.bank.index("jawOpen")] == 0.5
    np.testing.assert_allclose(session.mask, session.fit())


def test_handle_messages(session):
    assert session.handle({"type": "nope"}) == {"type": "error", "message": "unknown message type 'nope'"}
    r = session.handle({"type": "mask", "index": 0})
    assert r["type"] == "error" and "malformed" in r["message"]
    published = []
    session.publish = published.append
    assert session.handle({"type": "weights", "weights": {"jawOpen": 0.3}}) is None
    assert published[-1]["type"] == "frame" and published[-1]["weights"][0] == pytest.approx(0.3)
    r = session.handle({"type": "bounds", "index": 0, "lo": 0.0, "hi": 0.2})
    assert r["type"] == "bounds" and r["hi"][0] == 0.2
    r = session.handle({"type": "key", "time": 1.5})
    assert r == {"type": "keys", "keys": [{"time": 1.5, "kind": "weights"}], "added": 1.5}
    r = session.handle({"type": "seek", "frame": 0})
    assert r["type"] == "error" and "no timeline" in r["message"]
    assert session.handle({"type": "state"})["weights"][0] == pytest.approx(0.2)


def test_save_writes_bounds_and_gains(session, tmp_path):
    session.set_bounds("jawOpen", lo=-0.1, hi=0.7)
    session.set_gain("Chin", [1.0, 2.0, 1.0])
    (p,) = session.save(tmp_path / "char.viewer.toml")
    data = tomllib.loads(p.read_text())
    assert data["bounds"]["jawOpen"] == [-0.1, 0.7]
    assert data["gains"]["Chin"] == [1.0, 2.0, 1.0]
    assert data["markers"]["Chin"]["gain"] == [1.0, 2.0, 1.0]


CHARACTER = """# a test character
name = "tiny"
units = "cm"

[bank]
source = "bank"

[bounds]
jawOpen = { rest = 0.0 }

[markers.Chin]
vertex = {chin}
weight = 1.0

[markers.Mouth_L]
vertex = {mouth}

[markers.Brow_L]
vertex = {brow}
gain = [1.0, 1.0, 1.0]

[solve]
dims = 3
"""


def _tiny_character(tmp_path):
    from facebank.demo import demo_bank
    from facebank.formats.obj import write_obj

    b = demo_bank(resolution=(24, 20))
    (tmp_path / "bank").mkdir()
    write_obj(tmp_path / "bank" / "neutral.obj", b.neutral, b.face_sizes, b.face_vertices)
    for name in ("jawOpen", "mouthSmile_L", "browInnerUp_L"):
        write_obj(tmp_path / "bank" / f"{name}.obj", b.neutral + b.deltas[b.index(name)], b.face_sizes,
                  b.face_vertices)
    p = b.neutral
    front = np.nonzero(p[:, 2] > 0)[0]
    near = lambda x, y: int(front[np.argmin((p[front, 0] - x) ** 2 + (p[front, 1] - y) ** 2)])  # noqa: E731
    path = tmp_path / "tiny.toml"
    path.write_text(CHARACTER.replace("{chin}", str(near(0, -9.5))).replace("{mouth}", str(near(2.6, -6.6)))
                    .replace("{brow}", str(near(3.2, 2.9))))
    return path


def test_save_back_to_the_character_file(tmp_path):
    from facebank.character import load_character

    path = _tiny_character(tmp_path)
    ch = load_character(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = ViewerSession(ch.solve_bank(), ch.marker_map.bind(ch.solve_bank()), character=ch,
                          marker_map=ch.marker_map)
    s.set_bounds("mouthSmile_L", hi=0.6)
    s.set_gain("Mouth_L", [2.0, 1.0, 1.0])
    s.set_gain("Brow_L", 0.5)
    assert s.save() == (path,)
    text = path.read_text()
    assert text.startswith("# a test character") and "[solve]" in text
    again = load_character(path)
    bounds = {n: (lo, hi, rest) for n, lo, hi, rest in again.bounds}
    assert bounds["mouthSmile_L"][:2] == (0.0, 0.6)
    assert bounds["jawOpen"] == (0.0, 1.0, 0.0)  # its rest is kept
    assert again.solve_bank().hi[again.solve_bank().index("mouthSmile_L")] == 0.6
    gains = {m.name: m.gain for m in again.marker_map.markers}
    assert gains == {"Chin": (1.0, 1.0, 1.0), "Mouth_L": (2.0, 1.0, 1.0), "Brow_L": (0.5, 0.5, 0.5)}


def test_timeline_from_weights_csv_and_take(demo, tmp_path):
    names = ("jawOpen", "eyeBlink_L", "notAShape")
    w = np.array([[0.0, 0.0, 1.0], [0.5, 1.0, 1.0]])
    p = write_weights_csv(tmp_path / "w.csv", names, np.array([0.0, 0.1]), w)
    tl = load_timeline(p, demo.bank)
    assert tl.weights.shape == (2, demo.bank.n_expressions) and tl.markers is None
    assert tl.weights[1, demo.bank.index("eyeBlink_L")] == 1.0
    bad = write_weights_csv(tmp_path / "bad.csv", ("x", "y"), np.array([0.0]), np.zeros((1, 2)))
    with pytest.raises(FacebankError, match="none of its 2 weight columns"):
        load_timeline(bad, demo.bank)
    from facebank.formats.trc import write_trc

    trc = write_trc(tmp_path / "take.trc", demo.take.frames(0, 30))
    with pytest.raises(FacebankError, match="a marker map is needed"):
        load_timeline(trc, demo.bank)
    tl = load_timeline(trc, demo.bank, demo.marker_map)
    assert tl.n_frames == 30 and tl.markers.shape == (30, demo.binding.n_markers, 3)
    from facebank.options import protocol
    from facebank.retarget import retarget

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the timeline is solved as `facebank solve` solves: the protocol
        ref = retarget(demo.bank, demo.marker_map, demo.take.frames(0, 30), options=protocol("cm"))
    np.testing.assert_allclose(tl.weights, ref.weights, atol=1e-4)  # the TRC text rounds positions


def test_seek(demo):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = ViewerSession(demo.bank, demo.binding, marker_map=demo.marker_map, take=demo.take)
    msg = s.seek(60)
    np.testing.assert_allclose(msg["weights"], np.clip(s.timeline.weights[60], s.lo, s.hi))
    assert msg["markers"].shape == (s.binding.n_markers, 3) and msg["time"] == pytest.approx(1.0)
    with pytest.raises(FacebankError, match=r"seek: frame 90 is outside 0\.\.89"):
        s.seek(90)


# ------------------------------------------------------------------------------------------- HTTP

def _get(url, headers=None):
    req = urllib.request.Request(url, headers=headers or {})
    with urllib.request.urlopen(req, timeout=10) as r:
        return r.status, r.headers.get("Content-Type"), r.read()


def _post(viewer, msg, headers=None):
    req = urllib.request.Request(viewer.url + "api/message", data=json.dumps(msg).encode(), method="POST",
                                 headers={"Content-Type": "application/json", **(headers or {})})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def test_routes(viewer):
    code, ctype, body = _get(viewer.url)
    assert code == 200 and ctype.startswith("text/html") and b'type="importmap"' in body
    assert b"cdn" not in body.lower() and b"https://" not in body
    code, ctype, body = _get(viewer.url + "static/app.js")
    assert ctype == "text/javascript" and b"morphTargetInfluences" in body
    for vendored in ("vendor/three.module.js", "vendor/three.core.js", "vendor/addons/loaders/GLTFLoader.js",
                     "vendor/addons/controls/OrbitControls.js", "vendor/LICENSE"):
        assert _get(viewer.url + "static/" + vendored)[0] == 200
    code, ctype, body = _get(viewer.url + "character.glb")
    assert body[:4] == b"glTF" and ctype == "model/gltf-binary"
    hello = json.loads(_get(viewer.url + "api/hello")[2])
    assert hello["type"] == "hello" and hello["names"] == list(viewer.session.bank.names)
    assert hello["ws"] == viewer.feed.url and hello["scale"] == pytest.approx(0.01)
    assert np.asarray(hello["bound_deltas"]).shape == (44, 3, 33)
    assert np.asarray(hello["mask_edges"]).shape[1] == 2
    tl = json.loads(_get(viewer.url + "api/timeline")[2])
    assert np.asarray(tl["weights"]).shape == (90, 33)


def test_routes_refuse_escapes_and_foreign_hosts(viewer):
    for bad in ("static/../server.py", "static/%2e%2e/server.py", "nothing"):
        with pytest.raises(urllib.error.HTTPError) as exc:
            _get(viewer.url + bad)
        assert exc.value.code == 404
    with pytest.raises(urllib.error.HTTPError) as exc:
        _get(viewer.url, headers={"Host": "evil.example:80"})  # DNS rebinding
    assert exc.value.code == 403
    with pytest.raises(urllib.error.HTTPError) as exc:
        _post(viewer, {"type": "state"}, headers={"Origin": "http://evil.example"})
    assert exc.value.code == 403


def test_post_message(viewer):
    r = _post(viewer, {"type": "weights", "weights": {"jawOpen": 0.4}})
    assert r["type"] == "ok" and r["frame"]["weights"][0] == pytest.approx(0.4)
    state = json.loads(_get(viewer.url + "api/state")[2])
    assert state["weights"][0] == pytest.approx(0.4)
    r = _post(viewer, {"type": "seek", "frame": 10})
    assert r["frame"]["frame"] == 10
    _post(viewer, {"type": "key", "time": 0})
    _post(viewer, {"type": "weights", "weights": {"jawOpen": 1.0}})
    _post(viewer, {"type": "key", "time": 1})
    code, ctype, body = _get(viewer.url + "api/keys.csv")
    assert ctype == "text/csv" and body.startswith(b"frame,time,jawOpen")


def test_feed_hello_and_mask_over_websocket(viewer):
    import asyncio

    from websockets.asyncio.client import connect

    async def go():
        async with connect(viewer.feed.url, origin=viewer.url.rstrip("/")) as ws:
            hello = json.loads(await asyncio.wait_for(ws.recv(), 5))
            while hello["type"] != "hello":
                hello = json.loads(await asyncio.wait_for(ws.recv(), 5))
            k = hello["markers"].index("Mouth_L")
            p = (np.asarray(hello["mask"][k]) + [0.6, 0.5, 0]).tolist()
            await ws.send(json.dumps({"type": "mask", "index": k, "position": p}))
            while True:
                m = json.loads(await asyncio.wait_for(ws.recv(), 5))
                if m["type"] == "frame" and m["mask"][k] == pytest.approx(p):
                    return m

    m = asyncio.run(go())
    assert m["weights"][viewer.session.bank.index("mouthSmile_L")] > 0.3


def test_cli_view_prints_the_url(capsys):
    from facebank.cli import main

    assert main(["view", "demo", "--no-browser", "--port", "0", "--seconds", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "viewer: http://127.0.0.1:" in out and "44 markers" in out


def test_cli_view_needs_a_map(tmp_path, capsys):
    from facebank.cli import main

    from facebank.demo import demo_bank
    from facebank.formats.obj import write_obj

    b = demo_bank(resolution=(24, 20))
    (tmp_path / "bank").mkdir()
    write_obj(tmp_path / "bank" / "neutral.obj", b.neutral, b.face_sizes, b.face_vertices)
    write_obj(tmp_path / "bank" / "a.obj", b.neutral + b.deltas[0], b.face_sizes, b.face_vertices)
    assert main(["view", str(tmp_path / "bank"), "--no-browser", "--port", "0", "--seconds", "0"]) == 2
    assert "view: a marker map is needed" in capsys.readouterr().err


def test_live_server_publishes_through_the_viewer(demo):
    """``facebank live --view``: LiveServer(feed=viewer); frames reach the page, the session follows."""
    import asyncio
    import time

    from pythonosc.udp_client import SimpleUDPClient
    from websockets.asyncio.client import connect

    from facebank.live.server import LiveServer

    holder = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        viewer = start_viewer(demo.bank, demo.binding, port=0, marker_map=demo.marker_map,
                              on_message=lambda m: holder["live"].on_feed_message(m))
        live = holder["live"] = LiveServer(demo.bank, demo.marker_map, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None,
                                           osc=None, feed=viewer, filter="none", feed_hz=1000.0,
                                           neutral=demo.binding.points(demo.bank.neutral))
    viewer.set_hello(live.hello())
    live.start()
    try:
        client = SimpleUDPClient(*live.address)
        p0 = demo.binding.points(demo.bank.neutral)  # model units: the map's, which live expects
        j = demo.bank.index("jawOpen")
        target = p0 + demo.binding.points(demo.bank.deltas[j]) * 0.5

        async def go():
            async with connect(viewer.feed.url) as ws:
                for i in range(1, 6):
                    client.send_message("/facebank/frame", [i, i / 60, *target.astype(float).ravel()])
                    await asyncio.sleep(0.02)
                got, ack = None, None
                t_end = time.monotonic() + 10
                while got is None and time.monotonic() < t_end:
                    m = json.loads(await asyncio.wait_for(ws.recv(), 10))
                    if m["type"] == "frame" and m.get("frame") == 5:
                        got = m
                await ws.send(json.dumps({"type": "neutral"}))  # not the viewer's: routed to live
                while ack is None and time.monotonic() < t_end:
                    m = json.loads(await asyncio.wait_for(ws.recv(), 10))
                    if m["type"] == "ack":
                        ack = m
                return got, ack

        frame, ack = asyncio.run(go())
    finally:
        live.stop()
        viewer.stop()
    assert ack == {"type": "ack", "what": "neutral"}
    assert frame is not None and abs(frame["weights"][j] - 0.5) < 0.05
    assert abs(viewer.session.weights[j] - 0.5) < 0.05  # the session's pose follows the live one
    assert np.asarray(frame["markers"]).shape == (demo.binding.n_markers, 3)


def test_timeline_from_a_recorded_session(demo, tmp_path):
    from facebank.formats.fbrec import Recorder

    names = demo.bank.names
    path = tmp_path / "s.fbrec"
    rec = Recorder(path, markers=demo.binding.names, dims=3, names=names, units="cm", rate=60)
    w = np.zeros((12, len(names)))
    w[:, names.index("jawOpen")] = np.linspace(0, 1, 12)
    for i in range(12):
        rec.append_frame(i, i / 60, i / 60, demo.binding.points(demo.bank.neutral), w[i])
    rec.close()
    tl = load_timeline(path, demo.bank)
    assert tl.n_frames == 12 and tl.source == str(path)
    np.testing.assert_allclose(tl.weights, w, atol=1e-6)  # float32 on disk
    np.testing.assert_allclose(tl.times, np.arange(12) / 60, atol=1e-9)


def test_cli_view_a_character_file(tmp_path, capsys):
    from facebank.cli import main

    path = _tiny_character(tmp_path)
    assert main(["view", str(path), "--no-browser", "--port", "0", "--seconds", "0"]) == 0
    assert "3 expressions, 3 markers" in capsys.readouterr().out


# --------------------------------------------------------------------- the mask's drag, meant as meant

def _toy():
    """A toy face of 6 control points and shapes with known roles (model units cm), bound vertex = point."""
    from facebank.bank import Bank
    from facebank.binding import Binding

    names = ["Mouth_L", "Mouth_R", "Chin", "Brow_L", "Brow_R", "Nose"]
    p0 = np.array([[2, 0, 0], [-2, 0, 0], [0, -2, 0.5], [2, 3, 0], [-2, 3, 0], [0, 1.5, 1]], float)
    shapes = {  # name: {point: delta}
        "smile_L": {0: (0.6, 0.7, -0.5)},
        "smile_R": {1: (-0.6, 0.7, -0.5)},
        "lowerDown_R": {1: (0.0, -0.1, 0.0), 2: (0.0, -0.2, 0.0)},  # hardly moves the left corner
        "mouthLeft": {0: (0.5, 0.1, 0), 1: (0.8, 0.1, 0), 2: (0.3, 0, 0)},  # the whole mouth, most at the right
        "jawOpen": {2: (0, -1.2, -1.0), 0: (0, -0.3, -0.2), 1: (0, -0.3, -0.2)},
        "jawLeft": {2: (0.6, -0.1, 0)},
        "jawRight": {2: (-0.6, -0.1, 0)},
        "browUp_L": {3: (0.1, 0.6, 0)},
        "browDown_L": {3: (-0.2, -0.5, 0.1)},
        "browUp_R": {4: (-0.1, 0.6, 0)},
    }
    deltas = np.zeros((len(shapes), len(p0), 3))
    for j, d in enumerate(shapes.values()):
        for k, v in d.items():
            deltas[j, k] = v
    bank = Bank(names=tuple(shapes), neutral=p0, deltas=deltas, face_sizes=np.array([3, 3]),
                face_vertices=np.array([0, 2, 1, 3, 4, 5]), source="toy")
    return bank, Binding.from_vertices(np.arange(len(p0)), names=names)


def _drag(session, name, delta, **kw):
    k = session.binding.names.index(name)
    session.drag(k, session.mask[k] + np.asarray(delta, float), **kw)
    return session.weights.copy()


def _top(session, w):
    return session.bank.names[int(np.argmax(w))]


def test_drag_moves_the_shapes_of_that_point_and_side_only():
    bank, binding = _toy()
    s = ViewerSession(bank, binding)
    w = _drag(s, "Mouth_L", [0.3, 0.3, 0.0])
    assert _top(s, w) == "smile_L"
    # the other side's shapes and those that hardly move the corner are held: exactly unchanged
    for n in ("smile_R", "lowerDown_R", "browUp_R", "jawOpen"):
        assert w[bank.index(n)] == 0.0, n
    # the pointer moves in the plane facing the camera: the corner's depth is the smile's to choose
    k = binding.names.index("Mouth_L")
    np.testing.assert_allclose(s.fit()[k, :2], s.mask[k, :2], atol=0.03)
    assert s.fit()[k, 2] < -0.1


def test_drag_chin_and_brow_and_opposites_stay_off():
    bank, binding = _toy()
    s = ViewerSession(bank, binding)
    w = _drag(s, "Chin", [0, -0.5, 0], release=True)
    assert _top(s, w) == "jawOpen" and w[bank.index("jawOpen")] > 0.3
    # far past jawOpen's bound: jawLeft + jawRight together would pull it lower, but they oppose at the chin
    s = ViewerSession(bank, binding)
    w = _drag(s, "Chin", [0, -3.0, 0])
    assert w[bank.index("jawOpen")] == pytest.approx(1.0)
    assert w[bank.index("jawLeft")] == 0.0 and w[bank.index("jawRight")] == 0.0
    s = ViewerSession(bank, binding)
    w = _drag(s, "Brow_L", [0, 0.3, 0])
    assert _top(s, w) == "browUp_L" and w[bank.index("browDown_L")] == 0.0
    assert w[bank.index("browUp_R")] == 0.0


def test_drag_starts_from_the_current_pose_and_depends_on_the_pointer_only():
    bank, binding = _toy()
    s = ViewerSession(bank, binding)
    s.set_weights({"jawOpen": 0.5, "browUp_R": 0.4})
    k = binding.names.index("Mouth_L")
    start = s.mask[k].copy()
    for step in np.linspace(0, 1, 7)[1:]:  # a wandering path ...
        s.drag(k, start + step * np.array([0.6, -0.2, 0.0]))
    w_path = _drag(s, "Mouth_L", start + [0.3, 0.3, 0] - s.mask[k])  # ... ending at one place
    s2 = ViewerSession(bank, binding)
    s2.set_weights({"jawOpen": 0.5, "browUp_R": 0.4})
    w_direct = _drag(s2, "Mouth_L", [0.3, 0.3, 0])
    np.testing.assert_allclose(w_path, w_direct, atol=1e-9)
    assert w_direct[bank.index("browUp_R")] == pytest.approx(0.4)  # far and on the other side: kept
    assert w_direct[bank.index("smile_L")] > 0.2


def test_drag_view_plane():
    bank, binding = _toy()
    s = ViewerSession(bank, binding)
    w = _drag(s, "Chin", [0, 0, 0.8], release=True)  # seen from the front, a pure depth move is no move
    np.testing.assert_allclose(w, 0.0, atol=1e-12)
    side = [-1.0, 0.0, 0.0]  # seen from the +x side the same move is a move in the view plane
    w = _drag(s, "Chin", [0, -0.4, -0.4], view=side)
    assert _top(s, w) == "jawOpen"
    with pytest.raises(FacebankError, match="view must be 3 finite numbers"):
        s.drag(0, s.mask[0], view=[0, 0, 0])


def test_drag_strength_control(demo):
    k = demo.binding.names.index("Mouth_L")
    miss, moved = [], []
    for strength in (1.0, 10.0, 100.0):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            s = ViewerSession(demo.bank, demo.binding)
        s.set_drag_strength(strength)
        target = s.mask[k] + [0.8, 0.6, 0.0]
        s.drag(k, target)
        fit = s.fit()
        miss.append(np.linalg.norm(fit[k, :2] - target[:2]))
        moved.append(np.linalg.norm(np.delete(fit - s.p0, k, axis=0)))
    assert miss[0] > miss[1] > miss[2]  # a stronger drag follows the pointer closer ...
    assert moved[0] < moved[1] < moved[2]  # ... and the rest of the face gives way more
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = ViewerSession(demo.bank, demo.binding)
    assert s.handle({"type": "drag_strength", "value": 30}) == {"type": "drag_strength", "value": 30.0}
    assert s.state()["drag_strength"] == 30.0 and s.hello()["drag_strength"] == 30.0
    assert s.handle({"type": "drag_strength", "value": 0})["message"] == \
        "drag_strength: expected a number > 0, got 0"
    assert "expected a number > 0, got 'x'" in s.handle({"type": "drag_strength", "value": "x"})["message"]


def _px(bank, n_px=45.0, canvas_px=760.0):
    """Model units per ``n_px`` CSS pixels at the page's start camera (28° vertical field of view, at
    1.62 bounding-box diagonals from the box centre) on a canvas ``canvas_px`` tall, at the box centre."""
    import math

    diag = float(np.linalg.norm(bank.neutral.max(0) - bank.neutral.min(0)))
    dist = diag * math.sqrt(0.25 ** 2 + 0.08 ** 2 + 1.6 ** 2)
    return n_px * 2 * dist * math.tan(math.radians(14)) / canvas_px


# The gestures on the real ICT-FaceKit bank, through the AnimFace map and through ICT's own 68 landmarks.
GESTURES = {  # gesture: (AnimFace marker, 68-landmark index, direction (x away from the midline), expected top)
    "corner_L": ("Mouth_Lend", 54, (1, 1, 0), {"mouthSmile_L"}),
    "corner_R": ("Mouth_Rend", 48, (1, 1, 0), {"mouthSmile_R"}),
    "chin": ("Chin", 8, (0, -1, 0), {"jawOpen"}),
    "brow_L": ("Leyebrow_M", 24, (0, 1, 0), {"browInnerUp_L", "browOuterUp_L"}),
    "brow_R": ("Reyebrow_M", 19, (0, 1, 0), {"browInnerUp_R", "browOuterUp_R"}),
}


@pytest.fixture(scope="module", params=["animface-map", "landmarks68"])
def ict_mask(request, ict_bank, ict_landmarks):
    from pathlib import Path

    from facebank.binding import Binding
    from facebank import read_map

    if request.param == "animface-map":
        mmap = read_map(Path(__file__).resolve().parents[1] / "examples" / "animface-ict.toml")
        binding = mmap.bind(ict_bank)
        pick = 0
    else:
        lm = ict_landmarks["idx_to_landmark_verts"]
        binding = Binding.from_vertices(lm, names=[f"lm{i}" for i in range(len(lm))])
        pick = 1
    return ict_bank, binding, pick


@pytest.mark.parametrize("gesture", list(GESTURES))
def test_ict_drag_gestures(ict_mask, gesture):
    bank, binding, pick = ict_mask
    marker, landmark, direction, want = GESTURES[gesture]
    name = marker if pick == 0 else f"lm{landmark}"
    for size in (0.3, _px(bank)):  # 3 mm, and a 45 px drag at the page's start view (about 23 mm)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            s = ViewerSession(bank, binding)
        k = binding.names.index(name)
        d = np.array(direction, float) / np.linalg.norm(direction) * size
        d[0] *= np.sign(s.p0[k, 0])
        w = _drag(s, name, d)
        top = bank.names[int(np.argmax(w))]
        assert top in want, (gesture, size, top, w.max())
        at_bounds = int(np.sum(w >= s.hi - 1e-9))
        assert at_bounds <= 2, (gesture, size, [bank.names[j] for j in np.nonzero(w >= s.hi - 1e-9)[0]])
        side = "_R" if "_L" in next(iter(want)) else "_L" if "_R" in next(iter(want)) else None
        if side is not None:  # a one-sided gesture moves no shape of the other side
            other = [j for j, n in enumerate(bank.names) if n.endswith(side)]
            assert np.all(w[other] == 0.0), [bank.names[j] for j in other if w[j] != 0]


# ------------------------------------------------------------------------------------------ mask keys

def test_mask_keys_interpolate_positions_and_resolve_every_frame(demo, tmp_path):
    from facebank.viewer import sample_keys

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = ViewerSession(demo.bank, demo.binding, rate=10)
    k = demo.binding.names.index("Mouth_L")
    s.add_key(0.0, kind="mask")
    s.drag(k, s.mask[k] + [0.8, 0.6, 0.0], release=True)
    j = demo.bank.index("mouthSmile_L")
    assert s.weights[j] > 0.5
    key = s.add_key(1.0, kind="mask")
    assert key.kind == "mask" and key.mask.shape == (demo.binding.n_markers, 3)
    np.testing.assert_allclose(key.mask, s.fit())
    assert s.state()["keys"][1]["kind"] == "mask"
    # a lower bound set after the keys: every frame of the sequence is solved again, within it
    s.set_bounds("mouthSmile_L", hi=0.3)
    t, w = s.key_sequence(interpolation="linear")
    assert len(t) == 11 and w[:, j].max() <= 0.3 + 1e-12
    assert w[-1, j] == pytest.approx(0.3)  # the weights interpolated would end at the stored > 0.5
    # each frame is the pipeline's solve of the positions interpolated between the two keys
    _, ks, seg, u = sample_keys(s.keys, 10, interpolation="linear")
    m = ks[0].mask[None] * (1 - u)[:, None, None] + ks[1].mask[None] * u[:, None, None]
    np.testing.assert_allclose(w, s.masker.positions(m, s.lo, s.hi, l1=s.mask_options.l1), atol=1e-12)
    # and export writes that sequence
    names, times, weights = read_weights_csv(s.export_keys(tmp_path / "keys.csv", rate=10, interpolation="linear"))
    np.testing.assert_allclose(weights, w, atol=1e-5)


def test_mixed_keys_blend_weights_where_a_weights_key_is_involved(demo):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = ViewerSession(demo.bank, demo.binding, rate=4)
    s.set_weights({"jawOpen": 0.8})
    s.add_key(0.0)  # a weights key
    s.set_weights({"jawOpen": 0.0, "mouthSmile_L": 0.6})
    s.add_key(1.0, kind="mask")
    s.set_weights({"mouthSmile_L": 0.0})
    s.add_key(2.0, kind="mask")
    r = s.handle({"type": "key", "time": 3.0, "kind": "pose"})
    assert r == {"type": "error", "message": "key: unknown kind 'pose', expected weights or mask"}
    t, w = s.key_sequence(interpolation="linear")
    jaw, smile = demo.bank.index("jawOpen"), demo.bank.index("mouthSmile_L")
    half = np.argmin(np.abs(t - 0.5))
    assert w[half, jaw] == pytest.approx(0.4) and w[half, smile] == pytest.approx(0.3)  # weights blended
    late = np.argmin(np.abs(t - 1.5))
    mid_mask = 0.5 * (s.keys[1].mask + s.keys[2].mask)
    np.testing.assert_allclose(w[late], s.masker.positions(mid_mask[None], s.lo, s.hi)[0], atol=1e-12)


def test_a_pose_saved_on_a_frame_teaches_the_timeline(demo, tmp_path):
    """The face posed on a frame of the take (a slider) and saved: the poses file holds the changed shape, the
    take is solved again so that the frame shows the pose and its neighbours follow, the curves before are
    kept, a second viewer reads the file back, and deleting the pose restores the solve."""
    from facebank.poses import read_poses

    path = tmp_path / "poses.toml"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = ViewerSession(demo.bank, demo.binding, marker_map=demo.marker_map, take=demo.take, poses_path=path)
    j = demo.bank.index("jawOpen")
    plain = s.timeline.weights.copy()
    assert len(s.timeline.to_pose) == 8
    with pytest.raises(FacebankError, match="nothing changed on frame 40"):
        s.seek(40) and s.save_pose()
    s.seek(40)
    want = float(np.clip(plain[40, j] + 0.4, 0, 1))
    s.set_weights({"jawOpen": want})
    reply = s.handle({"type": "save_pose", "frame": 40})
    assert reply["type"] == "poses" and reply["path"] == str(path)
    assert [(p.frame, dict(p.weights)) for p in read_poses(path)] == [(40, {"jawOpen": round(want, 6)})]
    w = s.timeline.weights
    assert abs(w[40, j] - want) < 0.01 and abs(s.weights[j] - want) < 0.01
    assert abs(w[36, j] - plain[36, j]) > 0.05                          # the neighbours follow
    np.testing.assert_allclose(s.timeline.before, plain)                 # the curves from before
    others = [i for i in range(demo.bank.n_expressions) if i != j]
    np.testing.assert_allclose(w[:, others], plain[:, others], atol=1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = ViewerSession(demo.bank, demo.binding, marker_map=demo.marker_map, take=demo.take, poses_path=path)
    np.testing.assert_allclose(again.timeline.weights, w, atol=1e-9)
    assert s.handle({"type": "delete_pose", "frame": 40})["poses"] == []
    np.testing.assert_allclose(s.timeline.weights, plain, atol=1e-9)
    assert s.handle({"type": "delete_pose", "frame": 40}) == {"type": "error", "message": "pose: frame 40 has no pose"}
    no_take = ViewerSession(demo.bank, demo.binding, marker_map=demo.marker_map)
    assert "start the viewer with --take" in no_take.handle({"type": "save_pose"})["message"]


def test_the_timeline_route_carries_poses_and_frames_to_pose(viewer):
    _, _, body = _get(viewer.url + "api/timeline")
    tl = json.loads(body)
    assert tl["poses"] == [] and len(tl["to_pose"]) == 8 and tl["before"] is None
