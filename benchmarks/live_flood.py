"""A flood at 10x the nominal rate: 2400 packets/s for 60 s at a live server solving the ICT bank.

The server runs in this process; a separate sender process floods it with ``/facebank/frame`` packets
(68 markers) at ``--rate`` x ``--factor`` per second, of which a tenth are garbage, a twentieth
duplicates and a twentieth out of order. Before and after the flood, lock-step probes (send a frame,
wait for its weights) measure the round-trip latency at the nominal rate; the server's resident memory
is read before and after. Prints packets sent / received / dropped by reason, and the table.

Then ten malformed packets a valid frame (random bytes, cut frames, frames with bytes left over),
``--valid`` frames of them: in bursts of 8 frames at 2 x ``--rate`` frames/s, and as fast as the sender
goes (the fuzzer's case: 2,400 valid frames among 24,000 malformed packets in about 0.1 s). Prints the
valid frames published of those sent.

    python benchmarks/live_flood.py                # 60 s
    python benchmarks/live_flood.py --seconds 10
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import socket
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
ICT = REPO.parent / "shared" / "data" / "ict-facekit"


def flood(port: int, rate: float, seconds: float, base: np.ndarray, out) -> None:
    from facebank.live.protocol import encode_frame

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = np.random.default_rng(1)
    pool = [base + rng.normal(0, 0.02, base.shape) for _ in range(64)]  # noisy frames, made up front
    t0 = time.perf_counter()
    i = sent = 0
    kinds = {"valid": 0, "garbage": 0, "duplicate": 0, "out_of_order": 0}
    last = None
    frame = 10_000
    while True:
        now = time.perf_counter()
        if now - t0 >= seconds:
            break
        due = t0 + i / rate
        if now < due:
            time.sleep(min(due - now, 0.0005))
            continue
        r = i % 20
        if r in (3, 13):
            pkt, kind = bytes(rng.integers(0, 256, int(rng.integers(1, 2000)), dtype=np.uint8)), "garbage"
        elif r == 7 and last is not None:
            pkt, kind = last, "duplicate"
        elif r == 17:
            pkt, kind = encode_frame(frame - 5, 10_000.0 + (frame - 5) / rate, base, double=True), "out_of_order"
        else:
            frame += 1
            pkt = encode_frame(frame, 10_000.0 + frame / rate, pool[i % 64], double=True)
            kind, last = "valid", pkt
        tx.sendto(pkt, ("127.0.0.1", port))
        kinds[kind] += 1
        sent += 1
        i += 1
    out.put({"sent": sent, **kinds, "last_frame": frame, "seconds": time.perf_counter() - t0})


def malformed_flood(port: int, n: int, rate: float, burst: int, base: np.ndarray, first: int, t0: float, out) -> None:
    """``n`` valid frames (``first``, ... at ``t0`` + i / rate s), each after ten malformed packets, sent in
    bursts of ``burst`` frames at ``rate`` frames/s (``rate`` 0: as fast as the sender goes)."""
    from facebank.live.protocol import encode_frame

    rng = np.random.default_rng(2)
    groups = []
    for i in range(n):
        good = encode_frame(first + i, t0 + i / (rate or 240.0), base + rng.normal(0, 0.02, base.shape), double=True)
        junk = []
        for j in range(10):
            if j % 3 == 0:
                junk.append(bytes(rng.integers(0, 256, int(rng.integers(1, 1500)), dtype=np.uint8)))
            elif j % 3 == 1:
                cut = int(rng.integers(1, len(good) - 1))
                junk.append(good[: cut - 1 if cut % 4 == 0 else cut])
            else:
                junk.append(good + b"\xff" * 4)
        groups.append(junk + [good])
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    start = time.perf_counter()
    for i, group in enumerate(groups):
        if rate and i % burst == 0:
            while time.perf_counter() < start + i / rate:
                time.sleep(0.0002)
        for pkt in group:
            tx.sendto(pkt, ("127.0.0.1", port))
    out.put(time.perf_counter() - start)


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def probes(srv, rx, base, start_frame: int, n: int, rate: float, t0: float) -> np.ndarray:
    """Lock-step round trips (ms) at ``rate``: send frames ``start_frame``, ... at ``t0`` + i / rate s, each
    after the weights of the one before."""
    from facebank.live.protocol import encode_frame, osc_messages

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rtt = []
    for i in range(n):
        f = start_frame + i
        t = time.perf_counter()
        tx.sendto(encode_frame(f, t0 + i / rate, base, double=True), srv.address)
        while True:
            data = rx.recv(65536)
            (_, _, pos, _, _), = list(osc_messages(data))
            if struct.unpack_from(">i", data, pos)[0] == f:
                break
        rtt.append(time.perf_counter() - t)
        time.sleep(max(0.0, 1 / rate - (time.perf_counter() - t)))
    return np.asarray(rtt) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=240.0, help="nominal rate (Hz)")
    ap.add_argument("--factor", type=float, default=10.0)
    ap.add_argument("--valid", type=int, default=2400, help="valid frames of the malformed floods")
    args = ap.parse_args()

    from facebank import load_bank
    from facebank.binding import MarkerEntry, MarkerMap
    from facebank.live.server import MAX_LAG, LiveServer

    bank = load_bank(ICT, neutral="generic_neutral_mesh")
    idx = json.loads((ICT / "vertex_indices.json").read_text())["idx_to_landmark_verts"]
    mmap = MarkerMap(markers=tuple(MarkerEntry(name=f"lm{i:02d}", vertex=int(v)) for i, v in enumerate(idx)),
                     units="cm")
    base = mmap.bind(bank).points(bank.neutral).astype(np.float32)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(10.0)
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None, osc=rx.getsockname(), filter="kalman")
    th = threading.Thread(target=srv.serve, daemon=True)
    th.start()
    before = probes(srv, rx, base, 0, 480, args.rate, 5_000.0)
    rss0 = rss_mb()

    replies = [0]
    published: set = set()
    stop = threading.Event()

    def drain():
        from facebank.live.protocol import osc_messages

        rx.settimeout(0.05)
        while not stop.is_set():
            try:
                data = rx.recv(65536)
            except (TimeoutError, OSError):
                continue
            replies[0] += 1
            m = list(osc_messages(data))
            if m and m[0][0] == b"/facebank/weights":
                published.add(struct.unpack_from(">i", data, m[0][2])[0])

    st0 = srv.stats()
    d = threading.Thread(target=drain)
    d.start()
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=flood, args=(srv.address[1], args.rate * args.factor, args.seconds, base, q))
    p.start()
    mid = []
    while p.is_alive():
        time.sleep(1.0)
        mid.append(rss_mb())
    p.join()
    sent = q.get(timeout=30)
    elapsed = sent["seconds"]
    time.sleep(0.3)
    stop.set()
    d.join()
    rx.settimeout(10.0)
    st1 = srv.stats()
    rss1 = rss_mb()
    last = sent["last_frame"]  # the flood's timeline goes on (a jump would wait for a resync)
    after = probes(srv, rx, base, last + 1, 480, args.rate, 10_000.0 + last / (args.rate * args.factor) + 0.3)

    # ten malformed packets a valid frame: in bursts, then as fast as the sender goes
    ten = []
    first, t_first = last + 481, 10_000.0 + last / (args.rate * args.factor) + 0.3 + 480 / args.rate
    for label, rate, burst in ((f"bursts of 8 at {2 * args.rate:g} frames/s", 2 * args.rate, 8),
                               ("as fast as the sender goes", 0.0, 1)):
        stop.clear()
        published.clear()
        s0 = srv.stats()
        d = threading.Thread(target=drain)
        d.start()
        p = ctx.Process(target=malformed_flood, args=(srv.address[1], args.valid, rate, burst, base, first, t_first, q))
        p.start()
        p.join()
        took = q.get(timeout=30)
        time.sleep(0.5)
        stop.set()
        d.join()
        s1 = srv.stats()
        got = len(published & set(range(first, first + args.valid)))
        lost = 11 * args.valid - (s1.packets - s0.packets)
        ten.append((label, took, got, lost, s1.superseded - s0.superseded))
        first, t_first = first + args.valid, t_first + args.valid / (rate or 240.0) + 0.5
    srv.stop()

    got = st1.packets - st0.packets
    drops = {k: st1.dropped[k] - st0.dropped.get(k, 0) for k in st1.dropped}
    print(f"flood: {sent['sent']} packets in {elapsed:.1f} s ({sent['sent'] / elapsed:.0f}/s = "
          f"{sent['sent'] / elapsed / args.rate:.1f} x {args.rate:g} Hz): {sent['valid']} valid, {sent['garbage']} "
          f"garbage, {sent['duplicate']} duplicates, {sent['out_of_order']} out of order")
    print(f"server: {got} received ({sent['sent'] - got} lost in the kernel), dropped "
          + ", ".join(f"{k} {v}" for k, v in drops.items() if v)
          + f"; {st1.solved - st0.solved} solved, {st1.superseded - st0.superseded} superseded "
          f"(waited over {MAX_LAG * 1000:g} ms); {replies[0]} weights packets out during the flood")
    print(f"memory (RSS): {rss0:.1f} MB before, max {max(mid or [rss1]):.1f} MB during, {rss1:.1f} MB after")
    print()
    print("| lock-step round trip at 240 Hz (ms) |   p50 |   p99 |   max |")
    print("|-------------------------------------|------:|------:|------:|")
    for label, r in (("before the flood", before), ("after the flood", after)):
        print(f"| {label:<35} | {np.percentile(r, 50):5.3f} | {np.percentile(r, 99):5.3f} | {r.max():5.3f} |")
    print()
    print(f"| {args.valid} valid frames among {10 * args.valid} malformed | sent in (s) | published | "
          "lost in the kernel | superseded |")
    print("|---|---:|---:|---:|---:|")
    for label, took, got, lost, sup in ten:
        print(f"| {label} | {took:.2f} | {got} ({100 * got / args.valid:.1f} %) | {lost} | {sup} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
