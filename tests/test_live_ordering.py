"""Live ordering that one packet cannot freeze: a packet far ahead in frame number or time, a sender that
restarts, a clock that jumps, a 10:1 flood of malformed packets -- after each, the server publishes at
least 95 % of the valid frames; what it dropped is counted by reason. And live confidence says what was
measured: with every marker gone it agrees with the offline solve."""

from __future__ import annotations

import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from facebank.live.protocol import FaceCapDecoder, FacebankDecoder, LiveLinkDecoder, encode_frame, encode_livelink, \
    encode_osc, osc_messages
from facebank.live.server import LiveServer

from test_live_server import markers_for, small_bank, small_map

REPO = Path(__file__).resolve().parents[1]
RATE = 240.0
AFTER = 120  # valid frames sent after the event; >= 95 % of them must be published


class Published:
    """Collects the frame numbers of the /facebank/weights packets a server sends (a background thread)."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()
        self.frames: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, OSError):
                continue
            msgs = list(osc_messages(data))
            if msgs and msgs[0][0] == b"/facebank/weights":
                self.frames.append(struct.unpack_from(">i", data, msgs[0][2])[0])

    def close(self):
        self._stop.set()
        self._thread.join(5)
        self.sock.close()


def _server(kind, rx):
    if kind == "facebank":
        bank, mmap = small_bank(), small_map()
        srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=rx.address,
                         filter="kalman")
        return srv, markers_for(bank, mmap, np.zeros((1, bank.n_expressions)))[0]
    return LiveServer(small_bank(), input=kind, listen=("127.0.0.1", 0), vmc=None, osc=rx.address), None


def _packet(kind, p, frame, t):
    if kind == "facebank":
        return encode_frame(frame, t, p, double=True)
    # Live Link: time is (frame + sub-frame) / fps; a packet's time is its frame's at RATE
    return encode_livelink(frame, np.full(61, 0.1), fps=int(RATE))


def _send(tx, srv, packets, rate=RATE):
    t0 = time.perf_counter()
    for i, pkt in enumerate(packets):
        while time.perf_counter() < t0 + i / rate:
            time.sleep(0.0002)
        tx.sendto(pkt, srv.address)


# the events: (the valid frames before it, the packet(s) of the event, the valid frames after it) as
# (frame, time) pairs; Live Link's time is its frame over the rate, so a time jump is a frame jump there
def _cases(kind):
    run = [(100 + i, 50.0 + i / RATE) for i in range(60)]
    after = [(160 + i, 50.0 + (60 + i) / RATE) for i in range(AFTER)]
    restart = ([(i, i / RATE) for i in range(300)], [], [(i, i / RATE) for i in range(AFTER)])
    if kind == "livelink":
        # +300 frames: 1.25 s ahead at 240 fps
        return {"frame far ahead": ([(f, f / RATE) for f, _ in run], [(160 + 300, 0.0)],
                                    [(f, f / RATE) for f, _ in after]),
                "sender restart": restart}
    return {
        "frame far ahead": (run, [(160 + 900, run[-1][1] + 0.5 / RATE)], after),
        "time far ahead": (run, [(160, run[-1][1] + 1.5)], [(f + 1, t + 1 / RATE) for f, t in after]),
        # a sender that ran 1.25 s restarts: frame numbers and its clock back to 0
        "sender restart": restart,
        # the sender's clock steps back a second (NTP), its frame numbers go on
        "clock jump back": (run, [], [(f, t - 1.0) for f, t in after]),
        "clock jump ahead": (run, [], [(f, t + 30.0) for f, t in after]),
    }


@pytest.mark.parametrize("kind,case", [("facebank", c) for c in _cases("facebank")]
                         + [("livelink", c) for c in _cases("livelink")])
def test_one_event_cannot_freeze_the_stream(kind, case):
    before, event, after = _cases(kind)[case]
    rx = Published()
    srv, p = _server(kind, rx)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with srv:
            _send(tx, srv, [_packet(kind, p, f, t) for f, t in before], rate=4 * RATE)
            time.sleep(0.1)
            mark = len(rx.frames)
            for f, t in event:
                tx.sendto(_packet(kind, p, f, t), srv.address)
            _send(tx, srv, [_packet(kind, p, f, t) for f, t in after])
            time.sleep(0.2)
            st = srv.stats()
    finally:
        rx.close()
    want = {f for f, _ in after}
    got = len(want & set(rx.frames[mark:]))
    print(f"{kind} {case}: {got} of {len(after)} valid frames published after it; {st.line()}")
    assert got >= 0.95 * len(after), (case, got, st.line())
    assert sum(st.dropped.values()) <= len(event) + 3, st.dropped  # the event's packets, and a resync's wait


_FLOOD = textwrap.dedent("""
    import socket, sys, time
    import numpy as np
    sys.path.insert(0, sys.argv[1])
    from facebank.live.protocol import encode_frame, encode_livelink, encode_osc
    kind, host, port, n, rate = sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), float(sys.argv[6])
    burst = int(sys.argv[8])
    rng = np.random.default_rng(0)
    base = np.load(sys.argv[7]) if kind == "facebank" else None

    def valid(i):
        if kind == "facebank":
            return encode_frame(100 + i, 10.0 + i / rate, base, double=True)
        if kind == "livelink":
            return encode_livelink(100 + i, np.full(61, 0.1), fps=int(rate))
        return b"#bundle\\0" + bytes(8) + b"".join(
            len(m).to_bytes(4, "big") + m for m in [encode_osc("/W", "if", j, 0.1) for j in range(52)])

    def junk(i, good):
        # ten malformed packets a valid frame: random bytes, cut frames, frames with 4 bytes too many
        r = i % 3
        if r == 0:
            return bytes(rng.integers(0, 256, int(rng.integers(1, 1500)), dtype=np.uint8))
        if r == 1:  # cut to a length no OSC packet has: never a whole message
            cut = int(rng.integers(1, len(good) - 1))
            return good[: cut - 1 if cut % 4 == 0 else cut]
        return good + b"\\xff" * 4

    pkts = []
    for i in range(n):
        good = valid(i)
        pkts.append([junk(10 * i + j, good) for j in range(10)] + [good])
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.perf_counter()
    for i, group in enumerate(pkts):
        if i % burst == 0:  # frames come in bursts (a network that delivers several at once)
            while time.perf_counter() < t0 + i / rate:
                time.sleep(0.0002)
        for pkt in group:
            tx.sendto(pkt, (host, port))
    print(time.perf_counter() - t0, flush=True)
""")


@pytest.mark.parametrize("kind", ["facebank", "livelink", "facecap"])
def test_ten_malformed_packets_a_frame(kind, tmp_path):
    """1,200 valid frames among 12,000 malformed packets, at 480 frames/s (5,280 packets/s) in bursts of 8
    frames and their 80 malformed packets: >= 95 % published (the newest frame of a burst alone was)."""
    n, rate, burst = 1200, 480.0, 8
    rx = Published()
    srv, p = _server(kind, rx)
    np.save(tmp_path / "base.npy", p if p is not None else np.zeros(1))
    script = tmp_path / "flood.py"
    script.write_text(_FLOOD)
    try:
        with srv:
            if p is not None:
                neutral = encode_frame(99, 10.0 - 1 / rate, p, double=True)  # the flood's frames follow it
                socket.socket(socket.AF_INET, socket.SOCK_DGRAM).sendto(neutral, srv.address)
                time.sleep(0.1)  # the neutral
            host, port = srv.address
            out = subprocess.run([sys.executable, str(script), str(REPO), kind, host, str(port), str(n), str(rate),
                                  str(tmp_path / "base.npy"), str(burst)], capture_output=True, text=True, timeout=120)
            time.sleep(0.5)
            st = srv.stats()
    finally:
        rx.close()
    assert out.returncode == 0, out.stderr
    got = len(set(rx.frames) - {99}) if kind != "facecap" else len(rx.frames)
    print(f"{kind} flood: {got} of {n} valid frames published in {float(out.stdout):.2f} s; {st.line()}")
    assert st.dropped["malformed"] + st.dropped["foreign"] >= 9 * n  # the junk was seen and counted
    assert got >= 0.95 * n, st.line()


def test_drops_are_counted_by_reason_and_the_status_line_names_them():
    dec = FacebankDecoder(["a", "b", "c"], 3)
    p = np.zeros((3, 3))
    for i in range(5):
        assert dec.decode(encode_frame(100 + i, 1.0 + i / 60, p), 0.0)
    assert dec.decode(encode_frame(104, 1.1, p), 0.0) == []           # duplicate
    assert dec.decode(encode_frame(103, 1.05, p), 0.0) == []          # late: out of order
    assert dec.decode(encode_frame(1004, 1.1, p), 0.0) == []          # +900 frames
    assert dec.decode(encode_frame(105, 3.0, p), 0.0) == []           # +1.9 s
    assert dec.decode(encode_frame(105, 1.0 + 5 / 60, p), 0.0)        # the stream goes on
    assert {k: v for k, v in dec.drops.items() if v} == {"duplicate": 1, "out_of_order": 1, "far_ahead": 2}
    for i in range(3):  # a restart: three frames that agree with each other, far behind
        out = dec.decode(encode_frame(i, i / 60, p), 0.0)
    assert out and out[0].frame == 2 and dec.resyncs == 1 and dec.drops["far_behind"] == 2
    line = _stats_line(dec)
    assert "dropped 6 (duplicate 1, out_of_order 1, far_ahead 2, far_behind 2)" in line and "resyncs 1" in line


def _stats_line(dec):
    from facebank.live.server import LiveStats

    return LiveStats(packets=dec.packets, frames=dec.frames, solved=dec.frames, superseded=0, dropped=dict(dec.drops),
                     input_hz=0.0, solve_us=(float("nan"),) * 2, latency_us=(float("nan"),) * 3, missing=0,
                     left_out=0, status=0, resyncs=dec.resyncs).line()


def test_a_pause_is_not_a_jump():
    """A sender that stops for 2 s and goes on: its first frame after the pause is taken at once (its time
    moved as far as the server's clock did)."""
    dec = LiveLinkDecoder()
    for i in range(10):
        assert dec.decode(encode_livelink(i, np.zeros(61), fps=60), 10.0 + i / 60)
    assert dec.decode(encode_livelink(130, np.zeros(61), fps=60), 12.2)
    assert dec.decode(encode_livelink(400, np.zeros(61), fps=60), 12.21) == []  # but not 4.5 s in 10 ms
    assert dec.drops["far_ahead"] == 1 and dec.resyncs == 0
    fc = FaceCapDecoder()  # Face Cap sends no frame numbers nor time: its frames are ordered as received
    msg = encode_osc("/W", "if", 0, 0.5)
    for now in (1.0, 1.01, 9.0, 9.01):
        assert fc.decode(b"#bundle\0" + bytes(8) + b"".join(len(m).to_bytes(4, "big") + m for m in [msg, msg]), now)
    assert sum(fc.drops.values()) == 0


def test_live_and_offline_confidence_agree_with_every_marker_missing():
    """Markers the filter bridges are predicted, not seen: from the first frame with every marker gone,
    the live stream reports 0 seen, no residual and every expression held, as the offline solve does."""
    from facebank.pipeline import FramePipeline
    from facebank.options import SolveOptions
    from facebank.take import Take

    bank, mmap = small_bank(), small_map()
    rng = np.random.default_rng(3)
    w = np.clip(rng.normal(0.3, 0.2, (60, bank.n_expressions)), 0, 1)
    w[0] = 0.0
    pos = markers_for(bank, mmap, w)
    pos[40:] = np.nan
    take = Take(names=mmap.names, positions=pos, rate=60.0, units="mm")
    pipe = FramePipeline.from_map(bank, mmap)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        off = pipe.take(take).confidence
    stream = pipe.stream(neutral=pos[0], options=SolveOptions(causal="kalman", max_gap=10))
    live = [stream.step(pos[t], t / 60.0) for t in range(60)]
    seen = np.array([r.seen for r in live])
    residual = np.array([r.residual for r in live])
    np.testing.assert_array_equal(seen, off.seen)
    assert (seen[40:] == 0).all() and np.isnan(residual[40:]).all() and np.isnan(off.residual[40:]).all()
    assert np.isfinite(residual[:40]).all() and np.isfinite(off.residual[:40]).all()
    assert all(len(r.held) == bank.n_expressions for r in live[40:]) and off.held[40:].all()
    assert not any(r.held for r in live[:40]) and not off.held[:40].any()


def test_solve_says_the_pose_is_held_under_hold_last(tmp_path, capsys):
    """Offline, frames with every marker gone hold the last pose (``--hold last``, the default) and the
    warning says so; ``--hold rest`` returns the rest values and says that."""
    from facebank.cli import main
    from facebank.formats.maptoml import write_map
    from facebank.formats.trc import write_trc
    from facebank.take import Take

    from test_live_server import _write_bank

    bank, mmap = small_bank(), small_map()
    _write_bank(tmp_path / "bank", bank)
    mfile = write_map(tmp_path / "map.toml", mmap)
    pos = markers_for(bank, mmap, np.linspace(0, 0.5, 30)[:, None] * np.ones((1, bank.n_expressions)))
    pos[20:25] = np.nan
    take = write_trc(tmp_path / "take.trc", Take(names=mmap.names, positions=pos, rate=60.0, units="mm"))
    for hold, said in (("last", "the last solved pose is held"), ("rest", "rest values returned")):
        out = tmp_path / hold
        assert main(["solve", str(tmp_path / "bank"), str(take), "--map", str(mfile), "-o", str(out),
                     "--hold", hold]) == 0
        text = capsys.readouterr().out
        assert f"warning: 5 frames (20, 21, 22, 23, 24): no usable data in this frame; {said}" in text, text
        if hold == "last":
            assert "rest values" not in text
