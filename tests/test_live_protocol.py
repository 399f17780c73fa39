"""Input packets of the live server: facebank OSC, Live Link Face, Face Cap; drops counted, never raised."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from facebank.live.protocol import (DROP_REASONS, FACECAP_NAMES, Control, FaceCapDecoder, FacebankDecoder,
                                    LiveLinkDecoder, MarkerFrame, WeightFrame, encode_frame, encode_livelink,
                                    encode_osc, make_decoder)
from facebank.names import arkit_names

pythonosc = pytest.importorskip("pythonosc")
from pythonosc.osc_message_builder import OscMessageBuilder  # noqa: E402

NAMES = ("a", "b", "c")


def _msg(address, *args):
    m = OscMessageBuilder(address)
    for a in args:
        m.add_arg(a)
    return m.build().dgram


def _bundle(*dgrams):
    return b"#bundle\0" + struct.pack(">Q", 1) + b"".join(struct.pack(">i", len(d)) + d for d in dgrams)


def _only_drop(dec, reason):
    assert dec.drops[reason] >= 1
    assert all(v == 0 for k, v in dec.drops.items() if k != reason), dict(dec.drops)


# ---------------------------------------------------------------------------------------------------
# facebank OSC

@pytest.mark.parametrize("double", [False, True])
def test_frame_round_trip_with_nan(double):
    dec = FacebankDecoder(NAMES, 3)
    p = np.arange(9, dtype=np.float64).reshape(3, 3)
    p[1] = np.nan
    out = dec.decode(encode_frame(7, 0.5, p, double=double), 0.0)
    assert len(out) == 1 and isinstance(out[0], MarkerFrame)
    fr = out[0]
    assert fr.frame == 7 and fr.time == pytest.approx(0.5)
    np.testing.assert_array_equal(fr.positions, p)
    assert dec.dropped == 0 and dec.frames == 1


def test_frame_with_the_removed_head_rotation():
    """A sender that removed the head's motion itself (facebank track) appends its rotation: 9 floats."""
    from scipy.spatial.transform import Rotation

    dec = FacebankDecoder(NAMES, 3)
    p = np.arange(9, dtype=np.float64).reshape(3, 3)
    R = Rotation.from_euler("xyz", [5, -20, 3], degrees=True).as_matrix()
    (fr,) = dec.decode(encode_frame(1, 0.1, p, head=R), 0.0)
    np.testing.assert_array_equal(fr.positions, p)
    np.testing.assert_allclose(fr.head, R, atol=1e-6)
    (fr,) = dec.decode(encode_frame(2, 0.2, p, head=np.full((3, 3), np.nan)), 0.0)  # no face: no head
    assert fr.head is None and np.isfinite(fr.positions).all()
    (fr,) = dec.decode(encode_frame(3, 0.3, p), 0.0)  # without one, as before
    assert fr.head is None
    for bad in (2.0 * R, -R, np.eye(3) + 0.01):  # not a proper rotation: the packet is malformed
        assert dec.decode(encode_frame(4, 0.4, p, head=bad), 0.0) == []
    assert dec.drops["malformed"] == 3 and dec.frames == 3
    # 9 floats is the only extra length taken
    assert dec.decode(encode_frame(5, 0.5, np.r_[p.ravel(), 0.0, 1.0]), 0.0) == []
    assert dec.drops["malformed"] == 4


def test_frame_from_python_osc_doubles_and_2d():
    dec = FacebankDecoder(NAMES, 2)
    m = OscMessageBuilder("/facebank/frame")
    m.add_arg(3)
    m.add_arg(1.25, "d")
    for v in (1.0, 2.0, 3.0, 4.0, 5.0, 6.0):
        m.add_arg(v, "d")
    (fr,) = dec.decode(m.build().dgram, 0.0)
    assert fr.positions.shape == (3, 2) and fr.positions[2, 1] == 6.0 and fr.time == 1.25


def test_infinite_and_absurd_coordinates_are_missing():
    dec = FacebankDecoder(NAMES, 3)
    p = np.ones((3, 3))
    p[0, 1] = np.inf
    p[2, 2] = 1e30
    (fr,) = dec.decode(encode_frame(1, 0.1, p), 0.0)
    assert np.isnan(fr.positions[0]).all() and np.isnan(fr.positions[2]).all()
    assert np.isfinite(fr.positions[1]).all()


def test_marker_messages_closed_by_commit():
    dec = FacebankDecoder(NAMES, 3)
    assert dec.decode(_msg("/facebank/marker", "c", 1.0, 2.0, 3.0), 0.0) == []
    assert dec.decode(_msg("/facebank/marker", "zz", 1.0, 2.0, 3.0), 0.0) == []  # not in the map
    assert dec.drops["unknown_marker"] == 1
    (fr,) = dec.decode(_msg("/facebank/commit", 4, 0.2), 0.0)
    assert fr.frame == 4
    np.testing.assert_array_equal(fr.positions[2], [1, 2, 3])
    assert np.isnan(fr.positions[:2]).all()  # not sent: missing
    (fr2,) = dec.decode(_msg("/facebank/commit", 5, 0.3), 0.0)
    assert np.isnan(fr2.positions).all()  # the pending frame starts empty again


def test_bundle_of_marker_messages_and_commit():
    dec = FacebankDecoder(NAMES, 3)
    parts = [_msg("/facebank/marker", n, float(i), 0.0, 0.0) for i, n in enumerate(NAMES)]
    parts.append(_msg("/facebank/commit", 1, 0.1))
    (fr,) = dec.decode(_bundle(*parts), 0.0)
    np.testing.assert_array_equal(fr.positions[:, 0], [0, 1, 2])


def test_neutral_control():
    dec = FacebankDecoder(NAMES, 3)
    assert dec.decode(encode_osc("/facebank/neutral", ""), 0.0) == [Control("neutral")]


def test_duplicate_out_of_order_and_restart():
    dec = FacebankDecoder(NAMES, 3)
    p = np.zeros((3, 3))
    assert dec.decode(encode_frame(10, 1.0, p), 0.0)
    assert dec.decode(encode_frame(10, 1.0, p), 0.0) == []
    _only_drop(dec, "duplicate")
    assert dec.decode(encode_frame(9, 0.9, p), 0.0) == []
    assert dec.drops["out_of_order"] == 1
    assert dec.decode(encode_frame(11, 0.95, p), 0.0) == []  # a newer number but an older time
    assert dec.drops["out_of_order"] == 2
    assert dec.decode(encode_frame(12, 5.0, p), 0.0) == []  # 4 s ahead in 0 s: far ahead, a lone packet
    assert dec.drops["far_ahead"] == 1
    assert dec.decode(encode_frame(12, 1.1, p), 0.0)
    # far behind: the sender restarted from 0, its clock too; followed from the third frame that agrees
    assert [len(dec.decode(encode_frame(i, i / 60, p), 0.0)) for i in range(4)] == [0, 0, 1, 1]
    assert dec.resyncs == 1 and dec.drops["far_behind"] == 2  # 0 and 1: 1.1 s behind


@pytest.mark.parametrize("packet,reason", [
    (b"", "malformed"),
    (b"\x00\x01\x02", "malformed"),
    (b"not an osc packet at all!!", "malformed"),
    (encode_frame(1, 0.1, np.zeros((2, 3))), "malformed"),            # 2 markers, the map has 3
    (encode_frame(1, 0.1, np.zeros((3, 3)))[:-4], "malformed"),       # truncated
    (encode_frame(1, 0.1, np.zeros((3, 3))) + b"\0\0\0\0", "malformed"),  # trailing bytes
    (encode_osc("/facebank/frame", "ifs", 1, 0.1, "x"), "malformed"),
    (encode_osc("/facebank/commit", "ff", 1.0, 0.1), "malformed"),
    (encode_osc("/facebank/marker", "sff", "a", 1.0, 2.0), "malformed"),  # 2 coordinates in 3D
    (encode_osc("/some/other/app", "i", 3), "foreign"),
    (b"#bundle\0" + bytes(8) + struct.pack(">i", 1000) + bytes(8), "malformed"),  # element overruns
    (encode_livelink(1, np.zeros(61)), "malformed"),                  # a Live Link packet on the OSC port
])
def test_bad_packets_are_dropped_and_counted(packet, reason):
    dec = FacebankDecoder(NAMES, 3)
    assert dec.decode(packet, 0.0) == []
    _only_drop(dec, reason)


def test_oversized_packet():
    dec = FacebankDecoder(NAMES, 3, max_packet=256)
    assert dec.decode(bytes(257), 0.0) == []
    _only_drop(dec, "oversized")


def test_nested_bundles_are_bounded():
    inner = encode_frame(1, 0.1, np.zeros((3, 3)))
    pkt = inner
    for _ in range(6):
        pkt = b"#bundle\0" + bytes(8) + struct.pack(">i", len(pkt)) + pkt
    dec = FacebankDecoder(NAMES, 3)
    assert dec.decode(pkt, 0.0) == []
    _only_drop(dec, "malformed")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_never_raise(data):
    for dec in (FacebankDecoder(NAMES, 3), LiveLinkDecoder(), FaceCapDecoder()):
        out = dec.decode(data, 0.0)
        assert isinstance(out, list)
        assert dec.packets == 1


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 200), st.data())
def test_mutated_frames_never_raise(cut, data):
    good = bytearray(encode_frame(1, 0.1, np.ones((3, 3))))
    i = data.draw(st.integers(0, len(good) - 1))
    good[i] = data.draw(st.integers(0, 255))
    dec = FacebankDecoder(NAMES, 3)
    for pkt in (bytes(good), bytes(good[:cut])):
        out = dec.decode(pkt, 0.0)
        assert all(isinstance(f, MarkerFrame) and f.positions.shape == (3, 3) for f in out)
    assert dec.frames + dec.dropped >= 1


# ---------------------------------------------------------------------------------------------------
# Live Link Face

def test_livelink_packet():
    v = np.zeros(61)
    v[arkit_names().index("jawOpen")] = 0.75
    v[52] = 0.2  # head yaw, radians
    dec = LiveLinkDecoder()
    (fr,) = dec.decode(encode_livelink(100, v, subframe=0.5, fps=60), 0.0)
    assert isinstance(fr, WeightFrame)
    assert fr.weights[arkit_names().index("jawOpen")] == pytest.approx(0.75)
    assert fr.time == pytest.approx(100.5 / 60)
    R = fr.head[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.degrees(np.arctan2(R[0, 2], R[2, 2])) == pytest.approx(np.degrees(0.2), abs=1e-4)


def test_livelink_bad_packets():
    dec = LiveLinkDecoder()
    good = encode_livelink(5, np.zeros(61))
    assert dec.decode(good, 0.0)
    assert dec.decode(good, 0.0) == []
    _only_drop(dec, "duplicate")
    dec = LiveLinkDecoder()
    assert dec.decode(encode_livelink(5, np.zeros(61))[:-3], 0.0) == []
    assert dec.decode(encode_livelink(6, np.zeros(40)), 0.0) == []     # fewer than the 52 weights
    assert dec.decode(encode_livelink(7, np.full(61, np.nan)), 0.0) == []
    assert dec.drops["malformed"] == 3
    assert dec.decode(encode_osc("/facebank/frame", "i", 1), 0.0) == []
    assert dec.drops["foreign"] == 1
    bad_len = bytearray(good)
    bad_len[1:5] = struct.pack(">i", 10 ** 6)
    assert dec.decode(bytes(bad_len), 0.0) == []
    assert dec.drops["malformed"] == 4


# ---------------------------------------------------------------------------------------------------
# Face Cap

def _facecap_bundle(values, hr=(0.0, 0.0, 0.0)):
    parts = [_msg("/HT", 0.0, 0.0, 0.0), _msg("/HR", *map(float, hr))]
    parts += [_msg("/W", i, float(v)) for i, v in enumerate(values)]
    return _bundle(*parts)


def test_facecap_bundle_is_one_frame_in_arkit_order():
    vals = np.linspace(0, 1, 52)
    dec = FaceCapDecoder()
    (fr,) = dec.decode(_facecap_bundle(vals, hr=(0.0, 30.0, 0.0)), 1.0)
    ark = arkit_names()
    for i, name in enumerate(FACECAP_NAMES):
        assert fr.weights[ark.index(name)] == pytest.approx(vals[i], abs=1e-6)
    R = fr.head[:3, :3]
    assert np.degrees(np.arctan2(R[0, 2], R[2, 2])) == pytest.approx(30.0, abs=1e-4)  # yaw about +y


def test_facecap_unbundled_messages():
    dec = FaceCapDecoder()
    out = []
    for frame in range(2):
        for i in range(52):
            out += dec.decode(_msg("/W", i, 0.5 * frame), float(frame))
    assert len(out) == 2  # each frame closes at its 52nd weight
    out = dec.decode(_msg("/W", 3, 0.1), 2.0) + dec.decode(_msg("/W", 3, 0.2), 2.1)
    assert len(out) == 1  # an index repeating closes the partial frame (others keep their value)
    assert out[0].weights[arkit_names().index(FACECAP_NAMES[3])] == pytest.approx(0.1)


def test_facecap_bad_messages():
    dec = FaceCapDecoder()
    assert dec.decode(_msg("/W", 60, 0.5), 0.0) == []     # index out of range
    assert dec.decode(_msg("/W", 1.0, 0.5), 0.0) == []    # float index
    assert dec.drops["malformed"] == 2
    assert dec.decode(_msg("/avatar/parameters/x", 1.0), 0.0) == []
    assert dec.drops["foreign"] == 1


def test_make_decoder_names_the_bad_input():
    from facebank.errors import FacebankError

    assert isinstance(make_decoder("livelink"), LiveLinkDecoder)
    with pytest.raises(FacebankError, match="unknown input 'mocap'"):
        make_decoder("mocap")
    assert set(DROP_REASONS) >= {"oversized", "malformed", "foreign", "duplicate", "out_of_order"}


def test_facecap_weights_bundle_read_at_once_as_message_by_message():
    """A bundle of /W messages only is read in one step; it gives what the messages give one by one, and
    the same bundle cut anywhere, or with bytes after it, is malformed and changes nothing."""
    vals = np.random.default_rng(5).uniform(0, 1, 52)
    bundle = _bundle(*[_msg("/W", i, float(v)) for i, v in enumerate(vals)])
    fast, slow = FaceCapDecoder(), FaceCapDecoder()
    (a,) = fast.decode(bundle, 1.0)
    b = [f for i, v in enumerate(vals) for f in slow.decode(_msg("/W", i, float(v)), 1.0)]
    np.testing.assert_array_equal(a.weights, b[0].weights)
    cuts = [c for c in range(1, len(bundle)) if c < 16 or (c - 16) % 20]  # not a shorter whole bundle
    for cut in cuts:
        assert fast.decode(bundle[:cut], 2.0) == []
    assert fast.decode(bundle + b"\xff" * 4, 2.0) == [] and fast.decode(bundle + bytes(8), 2.0) == []
    assert fast.drops["malformed"] == len(cuts) + 2 and fast.drops["foreign"] == 0
    (c,) = fast.decode(bundle, 3.0)
    np.testing.assert_array_equal(c.weights, a.weights)  # nothing of the bad packets stuck
    # a bundle with the head among the weights is read the general way
    (d,) = fast.decode(_facecap_bundle(vals, hr=(0.0, 30.0, 0.0)), 4.0)
    np.testing.assert_array_equal(d.weights, a.weights)
    assert d.head is not None
