"""The live server under bad input and load: every bad packet dropped and counted, never a crash; a
flood at 10x the nominal rate keeps memory bounded and the server answering, and it recovers after."""

from __future__ import annotations

import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from facebank.live.protocol import encode_frame, encode_livelink, encode_osc
from facebank.live.server import LiveServer

from test_live_server import Receiver, markers_for, small_bank, small_map

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def setup():
    bank, mmap = small_bank(), small_map()
    rx = Receiver()
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=rx.address, filter="kalman",
                     max_packet=4096)
    p = markers_for(bank, mmap, np.zeros((1, bank.n_expressions)))[0]
    srv.start()
    yield srv, rx, p
    srv.stop()
    rx.close()


def _wait_frame(rx, frame, timeout=10.0):
    """Receive until /facebank/weights of ``frame`` arrives; returns the number of replies read."""
    deadline = time.monotonic() + timeout
    n = 0
    while time.monotonic() < deadline:
        rx.sock.settimeout(max(0.01, deadline - time.monotonic()))
        f, _, _ = rx.weights()
        n += 1
        if f == frame:
            return n
    raise AssertionError(f"no reply for frame {frame}")


def test_every_bad_packet_is_dropped_and_counted(setup):
    srv, rx, p = setup
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.sendto(encode_frame(10, 1.0, p), srv.address)
    _wait_frame(rx, 10)
    bad = {
        "malformed": [b"", b"\x01\x02\x03\x04", b"/facebank/frame\0,i\0\0" + bytes(4),
                      encode_frame(11, 1.1, p[:-1]), encode_frame(11, 1.1, p)[:-8], b"\xff" * 64],
        "oversized": [bytes(5000), encode_osc("/facebank/frame", "s", "x" * 4500)],
        "foreign": [encode_osc("/avatar/parameters/Smile", "f", 1.0), encode_osc("/VMC/Ext/Blend/Val", "sf", "a", 1.0)],
        "duplicate": [encode_frame(10, 1.0, p)] * 3,
        "out_of_order": [encode_frame(9, 0.9, p), encode_frame(5, 0.5, p)],
        "unknown_marker": [encode_osc("/facebank/marker", "sfff", "nobody", 1.0, 2.0, 3.0)],
    }
    for packets in bad.values():
        for pkt in packets:
            tx.sendto(pkt, srv.address)
    p2 = p.copy()
    p2[3] = np.nan  # a missing marker is not a bad packet
    tx.sendto(encode_frame(11, 1.1, p2), srv.address)
    _wait_frame(rx, 11)
    st = srv.stats()
    for reason, packets in bad.items():
        assert st.dropped[reason] == len(packets), (reason, st.dropped)
    assert st.dropped["bad_frame"] == 0
    assert st.packets == 1 + sum(len(v) for v in bad.values()) + 1
    assert st.solved == 2 and st.missing == 1 and st.left_out == 0
    assert srv._thread is not None and srv._thread.is_alive()


def test_sender_restart_and_livelink_on_the_wrong_port(setup):
    srv, rx, p = setup
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for i in range(5):
        tx.sendto(encode_frame(5000 + i, 100.0 + i / 60, p), srv.address)
        _wait_frame(rx, 5000 + i)
    tx.sendto(encode_livelink(1, np.zeros(61)), srv.address)
    for i in range(5):  # the sender restarted: frame numbers and its clock start over; followed from frame 2
        tx.sendto(encode_frame(i, i / 60, p), srv.address)
        if i >= 2:
            _wait_frame(rx, i)
    st = srv.stats()
    assert st.dropped["malformed"] == 1 and st.dropped["far_behind"] == 2 and st.resyncs == 1
    assert st.solved == 8 and st.dropped["bad_frame"] == 0


_FLOOD = textwrap.dedent("""
    import socket, sys, time
    import numpy as np
    sys.path.insert(0, sys.argv[1])
    from facebank.live.protocol import encode_frame
    host, port, rate, seconds, k = sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]), int(sys.argv[6])
    rng = np.random.default_rng(0)
    base = rng.normal(0, 10, (k, 3))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.perf_counter()
    i = sent = junk = 0
    while True:
        now = time.perf_counter()
        if now - t0 >= seconds:
            break
        due = t0 + i / rate
        if now < due:
            time.sleep(min(due - now, 0.0005))
            continue
        if i % 10 == 9:
            tx.sendto(b"junk" * (i % 7 + 1), (host, port))  # a tenth of the flood is garbage
            junk += 1
        else:
            tx.sendto(encode_frame(i + 1, 1.0 + i / rate, base + rng.normal(0, 0.01, (k, 3))), (host, port))
        sent += 1
        i += 1
    print(sent, junk, flush=True)
""")


def _rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def test_flood_at_ten_times_the_rate(tmp_path):
    """3 s at 2400 packets/s (10 x 240 Hz, a tenth garbage): bounded memory, answers, recovers."""
    bank, mmap = small_bank(), small_map()
    rx = Receiver()
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=rx.address, filter="kalman")
    p = markers_for(bank, mmap, np.zeros((1, bank.n_expressions)))[0]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    replies = []

    def drain(stop):
        rx.sock.settimeout(0.05)
        while not stop.is_set():
            try:
                rx.sock.recv(65536)
                replies.append(time.monotonic())
            except (TimeoutError, OSError):
                pass

    with srv:
        tx.sendto(encode_frame(0, 0.5, p), srv.address)  # the neutral
        _wait_frame(rx, 0)
        rss0 = _rss_mb()
        stop = threading.Event()
        t = threading.Thread(target=drain, args=(stop,))
        t.start()
        script = tmp_path / "flood.py"
        script.write_text(_FLOOD)
        host, port = srv.address
        out = subprocess.run([sys.executable, str(script), str(REPO), host, str(port), "2400", "3", "16"],
                             capture_output=True, text=True, timeout=120)
        stop.set()
        t.join(10)
        assert out.returncode == 0, out.stderr
        sent, junk = map(int, out.stdout.split())
        rss1 = _rss_mb()
        during = len(replies)
        st = srv.stats()
        time.sleep(0.2)  # let the server finish the backlog, then forget its replies
        rx.sock.settimeout(0.01)
        try:
            while True:
                rx.sock.recv(65536)
        except (TimeoutError, OSError):
            pass
        # recovery: lock-step frames are answered at once, each reply is the frame just sent (no backlog)
        last = sent + 1  # the flood's timeline goes on (frame i + 1 at 1 + i / 2400 s)
        srv.reset_latency()
        for i in range(20):
            tx.sendto(encode_frame(last + i, 1.0 + (sent + i) / 2400, p), srv.address)
            assert _wait_frame(rx, last + i, timeout=10.0) <= 2  # at most one late reply from the flood
        after = srv.stats()
    rx.close()
    print(f"flood: {sent} packets sent ({junk} garbage) in 3 s, {st.packets} received, "
          f"{sum(st.dropped.values())} dropped ({st.dropped['malformed']} malformed), {st.solved} solved, "
          f"{during} replies during the flood; RSS {rss0:.1f} -> {rss1:.1f} MB; "
          f"latency after p50 {after.latency_us[0]:.0f} us, max {after.latency_us[2]:.0f} us")
    assert sent > 1000 and st.packets <= sent + 1
    assert st.dropped["malformed"] <= junk and during > 0
    assert rss1 - rss0 < 64  # bounded: the rings and buffers are fixed-size
    assert after.solved >= st.solved + 20 and after.latency_us[2] < 10e6
