"""Live outputs a receiver can trust: one value per ARKit name over VMC, /facebank/weights on its own
port, and Live Link Face packets read back by facebank's own Live Link reader, every value checked."""

from __future__ import annotations

import socket

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle
from scipy.spatial.transform import Rotation

from facebank.cli import build_parser
from facebank.errors import FacebankError
from facebank.live.output import WEIGHTS_PORT, LiveLinkOutput, VmcOutput
from facebank.live.protocol import LiveLinkDecoder, _rot, livelink_angles
from facebank.live.server import LiveServer
from facebank.names import arkit_names, arkit_send_names, merge_matrix
from test_live_server import Receiver, small_bank

NAMES = ("browInnerUp_L", "browInnerUp_R", "cheekPuff_L", "cheekRaiser_L", "eyeBlink_L", "jawOpen",
         "mouthSmile_R", "cheekRaiser_R")


def test_arkit_send_names_and_merge_rule():
    send, lost = arkit_send_names(NAMES)
    assert send == ("browInnerUp", "browInnerUp", "cheekPuff", None, "eyeBlinkLeft", "jawOpen",
                    "mouthSmileRight", None)
    assert lost == ("cheekRaiser_L", "cheekRaiser_R")
    out, m = merge_matrix(send)
    assert out == ("browInnerUp", "cheekPuff", "eyeBlinkLeft", "jawOpen", "mouthSmileRight")
    w = np.array([0.2, 0.6, 0.8, 0.9, 0.3, 0.4, 0.5, 0.7])
    # browInnerUp: the mean of both sides; cheekPuff: one side only, half of it (as the weights files)
    np.testing.assert_allclose(m @ w, [0.4, 0.4, 0.3, 0.4, 0.5])
    keep, none_lost = arkit_send_names(NAMES, keep_other=True)
    assert none_lost == () and keep[3] == "cheekRaiser_L" and keep[7] == "cheekRaiser_R"
    # two inputs under one plain name give their mean, never the last one
    out, m = merge_matrix(["a", "b", "a", None])
    assert out == ("a", "b")
    np.testing.assert_allclose(m @ [1.0, 2.0, 3.0, 9.0], [2.0, 2.0])


def _vmc_values(r: Receiver) -> dict:
    msgs = list(OscBundle(r.sock.recv(65536)))
    assert msgs[-1].address == "/VMC/Ext/Blend/Apply"
    names = [m.params[0] for m in msgs[:-1]]
    assert len(names) == len(set(names)), f"a name sent twice: {names}"
    return {m.params[0]: m.params[1] for m in msgs[:-1]}


@pytest.mark.parametrize("bundle", [True, False])
def test_vmc_sends_one_value_per_arkit_name(bundle):
    r = Receiver()
    out = VmcOutput(arkit_send_names(NAMES)[0], *r.address, bundle=bundle)
    out.send_weights(np.array([0.2, 0.6, 0.8, 0.9, 0.3, 0.4, 0.5, 0.7]))
    if bundle:
        got = _vmc_values(r)
    else:
        from pythonosc.osc_message import OscMessage

        msgs = [OscMessage(r.sock.recv(1024)) for _ in range(6)]
        assert msgs[-1].address == "/VMC/Ext/Blend/Apply"
        got = {m.params[0]: m.params[1] for m in msgs[:-1]}
    assert list(got) == ["browInnerUp", "cheekPuff", "eyeBlinkLeft", "jawOpen", "mouthSmileRight"]
    np.testing.assert_allclose(list(got.values()), [0.4, 0.4, 0.3, 0.4, 0.5], atol=1e-7)
    r.close()
    out.close()


def test_live_defaults_keep_the_streams_apart():
    args = build_parser().parse_args(["live", "bank"])
    assert args.vmc == "127.0.0.1:39539" and args.osc == f"127.0.0.1:{WEIGHTS_PORT}"
    assert WEIGHTS_PORT != 39539 and not args.no_osc


def test_livelink_angles_invert_the_reader():
    rng = np.random.default_rng(5)
    for yaw, pitch, roll in rng.uniform([-3, -1.5, -3], [3, 1.5, 3], (50, 3)):
        got = livelink_angles(_rot(yaw, pitch, roll))
        np.testing.assert_allclose(got, (yaw, pitch, roll), atol=1e-9)


def _recv_socket():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(10.0)
    return s


def test_livelink_output_round_trips_through_the_reader():
    """Every one of the 61 values: 52 ARKit weights (L/R pairs merged by the mean), head yaw, pitch and
    roll (the reader's head rotation equals the one sent), eyes 0; the frame time comes back."""
    rx = _recv_socket()
    out = LiveLinkOutput(NAMES, *rx.getsockname(), fps=60, subject="face1")
    assert out.unused == ("cheekRaiser_L", "cheekRaiser_R")
    dec = LiveLinkDecoder()
    ark = arkit_names()
    rng = np.random.default_rng(2)
    for k in range(5):
        t = 0.5 + k / 60.0 + 0.003 * k
        w = rng.random(len(NAMES))
        head = np.eye(4)
        head[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix()
        out.send_frame(t, w, head)
        data = rx.recv(65536)
        (fr,) = dec.decode(data, 0.0)
        assert fr.time == pytest.approx(t, abs=1e-6)
        expect = np.zeros(52)
        expect[ark.index("browInnerUp")] = (w[0] + w[1]) / 2
        expect[ark.index("cheekPuff")] = w[2] / 2
        expect[ark.index("eyeBlinkLeft")] = w[4]
        expect[ark.index("jawOpen")] = w[5]
        expect[ark.index("mouthSmileRight")] = w[6]
        np.testing.assert_allclose(fr.weights, expect, atol=1e-7)
        np.testing.assert_allclose(fr.head[:3, :3], head[:3, :3], atol=1e-6)
        raw = np.frombuffer(data, ">f4", count=61, offset=len(data) - 61 * 4)
        np.testing.assert_array_equal(raw[55:], 0.0)
    out.send_frame(1.0, np.zeros(len(NAMES)), None)
    (fr,) = dec.decode(rx.recv(65536), 0.0)
    np.testing.assert_allclose(fr.head[:3, :3], np.eye(3), atol=1e-12)
    assert sum(dec.drops.values()) == 0
    rx.close()
    out.close()
    with pytest.raises(FacebankError, match="livelink output: fps must be a positive integer, got 0"):
        LiveLinkOutput(NAMES, fps=0)


def test_livelink_output_drives_a_live_server_as_a_phone():
    """facebank -> Live Link packets -> ``LiveServer(input="livelink")`` -> /facebank/weights: the bank's
    weights come back (browInnerUp_L alone: ARKit browInnerUp is half of it, and drives it back as such)."""
    bank = small_bank()
    r = Receiver()
    srv = LiveServer(bank, None, input="livelink", listen=("127.0.0.1", 0), neutral_frames=1, vmc=None,
                     osc=r.address)
    with srv:
        out = LiveLinkOutput(bank.names, *srv.address)
        w = np.array([0.6, 0.3, 0.1, 0.8, 0.2, 0.5])
        out.send_frame(0.25, w)
        frame, t, got = r.weights()
        out.close()
    assert frame == 15 and t == pytest.approx(0.25, abs=1e-6)
    np.testing.assert_allclose(got, [0.6, 0.3, 0.1, 0.8, 0.2, 0.25], atol=1e-6)
    r.close()


def test_a_marker_session_feeds_live_link_through_the_server():
    """`facebank live --livelink-out`: every solved frame goes out as a Live Link Face packet too, with
    the published weights (merged onto ARKit names) and the head pose the stabilisation removed."""
    from test_live_server import _sender, markers_for, small_map

    from facebank.live.protocol import encode_frame

    bank, mmap = small_bank(), small_map()
    rx = _recv_socket()
    out = LiveLinkOutput(bank.names, *rx.getsockname())
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=None, filter="none",
                     outputs=[out])
    w = np.zeros((2, bank.n_expressions))
    w[1, bank.index("jawOpen")] = 0.5
    pos = markers_for(bank, mmap, w)
    dec = LiveLinkDecoder()
    tx = _sender()
    with srv:
        got = []
        for i in range(2):
            tx.sendto(encode_frame(i, i / 60, pos[i]), srv.address)
            (fr,) = dec.decode(rx.recv(65536), 0.0)
            got.append(fr.weights)
    ark = arkit_names()
    assert got[0][ark.index("jawOpen")] == pytest.approx(0.0, abs=1e-6)
    assert got[1][ark.index("jawOpen")] == pytest.approx(0.5, abs=1e-4)
    rx.close()
    tx.close()


# ---------------------------------------------------------------------------------------------------
# the head and the eyes as VMC bones, read by python-osc's own UDP server

GAZE_BANK = ("jawOpen", "eyeBlink_L", "eyeLookIn_L", "eyeLookOut_L", "eyeLookUp_L", "eyeLookDown_L",
             "eyeLookIn_R", "eyeLookOut_R", "eyeLookUp_R", "eyeLookDown_R")


class OscCatcher:
    """python-osc's ThreadingOSCUDPServer on loopback, keeping every VMC message as (address, params)."""

    def __init__(self):
        import threading

        from pythonosc.dispatcher import Dispatcher
        from pythonosc.osc_server import ThreadingOSCUDPServer

        self.messages: list = []
        self.applied = threading.Event()
        d = Dispatcher()
        d.map("/VMC/Ext/*", self._on)
        self.server = ThreadingOSCUDPServer(("127.0.0.1", 0), d)
        self.address = self.server.server_address
        self._thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self._thread.start()

    def _on(self, address, *params):
        self.messages.append((address, list(params)))
        if address == "/VMC/Ext/Blend/Apply":
            self.applied.set()

    def frame(self, timeout=10.0) -> list:
        """The messages up to the next Apply."""
        assert self.applied.wait(timeout), "no /VMC/Ext/Blend/Apply arrived"
        self.applied.clear()
        out = list(self.messages)
        self.messages.clear()
        return out

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def catcher():
    c = OscCatcher()
    yield c
    c.close()


def _unity_quat(axis: str, degrees: float) -> np.ndarray:
    """Unity's quaternion (x, y, z, w) of a rotation about one of its axes, by its own (left-handed) sign."""
    h = np.radians(degrees) / 2
    v = {"x": (1, 0, 0), "y": (0, 1, 0)}[axis]
    return np.array([*(np.sin(h) * np.array(v)), np.cos(h)])


def _unity_forward(q: np.ndarray) -> np.ndarray:
    """Where Unity's +z (the eye's forward) points after q: Unity's left-handed rotation of a vector equals
    the right-handed formula on the same components (a quaternion product is handedness-free)."""
    return Rotation.from_quat(q).apply([0.0, 0.0, 1.0])


def test_vmc_quaternion_mirrors_into_unitys_frame():
    from facebank.live.output import vmc_quaternion

    # the character turns its head to its own left: about +y in the bank frame (+z out of the face -> +x)
    r = Rotation.from_euler("y", 20, degrees=True).as_matrix()
    q = vmc_quaternion(r)
    np.testing.assert_allclose(q, _unity_quat("y", -20), atol=1e-12)
    # in Unity the avatar's left is -x: its forward turns to -x
    assert _unity_forward(q)[0] < -0.3
    for rv in np.random.default_rng(0).normal(size=(20, 3)):  # every branch of the conversion
        m = Rotation.from_rotvec(rv).as_matrix()
        mirror = np.diag([-1.0, 1.0, 1.0])
        want = Rotation.from_matrix(mirror @ m @ mirror).as_quat()
        want = -want if want[3] < 0 else want
        np.testing.assert_allclose(vmc_quaternion(m), want, atol=1e-12)


def test_gaze_weights_give_the_eye_bones_over_vmc(catcher):
    """A known gaze solved from markers reaches a python-osc receiver as known LeftEye/RightEye quaternions,
    the head's rotation as Head, beside every blend shape and before Apply."""
    from facebank.rig.gaze import DEFAULT_ANGLES

    bank = small_bank(GAZE_BANK, seed=3)
    from test_live_server import markers_for, small_map

    mmap = small_map(k=24)
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=catcher.address, osc=None,
                     filter="none")
    assert srv.gaze is not None and len(srv.gaze.driven) == 8
    w = np.zeros((3, len(GAZE_BANK)))
    ix = {n: i for i, n in enumerate(GAZE_BANK)}
    w[1, ix["eyeLookOut_L"]] = 0.5   # both eyes to the character's left: the left eye out, the right eye in
    w[1, ix["eyeLookIn_R"]] = 0.5
    w[2, ix["eyeLookUp_L"]] = 0.4    # the left eye alone looks up
    p = markers_for(bank, mmap, w)
    head = Rotation.from_euler("y", 20, degrees=True).as_matrix()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    frames = []
    with srv:
        from facebank.live.protocol import encode_frame

        for i, h in enumerate([np.eye(3), head, head]):
            tx.sendto(encode_frame(i, i / 60, p[i], head=h), srv.address)
            frames.append(catcher.frame())
    tx.close()
    horizontal, up, _ = DEFAULT_ANGLES
    for i, msgs in enumerate(frames):
        addrs = [a for a, _ in msgs]
        assert addrs == ["/VMC/Ext/Blend/Val"] * len(GAZE_BANK) + ["/VMC/Ext/Bone/Pos"] * 3 + ["/VMC/Ext/Blend/Apply"]
        bones = {p[0]: np.array(p[1:]) for a, p in msgs if a == "/VMC/Ext/Bone/Pos"}
        assert list(bones) == ["Head", "LeftEye", "RightEye"]
        for b in bones.values():
            assert b.shape == (7,) and np.all(b[:3] == 0.0)  # positions are not sent
        if i == 0:
            for b in bones.values():
                np.testing.assert_allclose(b[3:], [0, 0, 0, 1], atol=1e-4)
        if i >= 1:  # the head turned 20 degrees to its left since the neutral: Unity -y
            np.testing.assert_allclose(bones["Head"][3:], _unity_quat("y", -20), atol=1e-4)
        if i == 1:
            turn = _unity_quat("y", -0.5 * horizontal)
            np.testing.assert_allclose(bones["LeftEye"][3:], turn, atol=1e-4)
            np.testing.assert_allclose(bones["RightEye"][3:], turn, atol=1e-4)
            assert _unity_forward(bones["LeftEye"][3:])[0] < -0.2  # Unity -x: the avatar's left
        if i == 2:
            np.testing.assert_allclose(bones["LeftEye"][3:], _unity_quat("x", -0.4 * up), atol=1e-4)
            assert _unity_forward(bones["LeftEye"][3:])[1] > 0.1  # up
            np.testing.assert_allclose(bones["RightEye"][3:], [0, 0, 0, 1], atol=1e-4)
        vals = {p[0]: p[1] for a, p in msgs if a == "/VMC/Ext/Blend/Val"}
        np.testing.assert_allclose([vals[n] for n in GAZE_BANK], w[i], atol=1e-4)


def test_vmc_sends_no_bones_it_does_not_know(catcher):
    """No gaze shapes and no head pose: blend shapes and Apply only."""
    out = VmcOutput(["jawOpen"], *catcher.address)
    out.send_frame(np.array([0.3]))
    msgs = catcher.frame()
    assert [a for a, _ in msgs] == ["/VMC/Ext/Blend/Val", "/VMC/Ext/Blend/Apply"]
    out.send_frame(np.array([0.3]), head=np.eye(4))
    assert [p[0] for a, p in catcher.frame() if a == "/VMC/Ext/Bone/Pos"] == ["Head"]
    out.close()


def test_gaze_angles_and_errors():
    from facebank.rig.gaze import Gaze

    g = Gaze(["eyeLookInLeft", "eyeLookOut_L", "eyeLookDown_R", "jawOpen"], horizontal=40, down=10)
    assert g.driven == ("eyeLookInLeft", "eyeLookOutLeft", "eyeLookDownRight")
    a = g.angles(np.array([1.0, 0.25, 0.5, 1.0]))
    np.testing.assert_allclose(np.degrees(a), [[-30.0, 0.0], [0.0, -5.0]])  # left: in 40 - out 10; right: down 5
    r = g.rotations(np.array([0.0, 1.0, 0.0, 0.0]))[0]
    np.testing.assert_allclose(r @ [0, 0, 1], [np.sin(np.radians(40)), 0, np.cos(np.radians(40))], atol=1e-12)
    for wv in np.random.default_rng(1).uniform(0, 1, (10, 4)):  # the live path's closed form, against the matrix
        for q, m in zip(g.quaternions(wv), g.rotations(wv)):
            np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), m, atol=1e-12)
    with pytest.raises(FacebankError, match="the up angle must be in"):
        Gaze(["eyeLookUp_L"], up=0)
    with pytest.raises(FacebankError, match="expected 4 weights, got 3"):
        g.angles(np.zeros(3))
