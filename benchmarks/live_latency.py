"""Packet-in -> weights-out latency of the live server, three processes on one machine.

The server (this process) solves the ICT-FaceKit bank (57 expressions) from 68 landmark markers; a
sender process sends ``/facebank/frame`` packets at 240 Hz whose time field is the sender's
``time.perf_counter()`` at sending (CLOCK_MONOTONIC: one clock for every process on the machine); a
receiver process takes ``/facebank/weights`` (and the VMC bundle, on a second port) and measures
``perf_counter() at receipt - the frame's time``: UDP in, filter, solve, OSC out, UDP back, end to end.

    python benchmarks/live_latency.py                 # 20 s at 240 Hz, Kalman filter
    python benchmarks/live_latency.py --seconds 5 --filter none

Target: p99 <= 1 ms. The first second (warm-up, neutral capture) is left out of the table.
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


def _pin(cpu: int | None) -> None:
    if cpu is not None and hasattr(__import__("os"), "sched_setaffinity"):
        import os

        try:
            os.sched_setaffinity(0, {cpu % os.cpu_count()})
        except OSError:
            pass


def _fifo() -> bool:
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        return True
    except (AttributeError, OSError):
        return False


def receiver(ready, result, seconds: float, warmup: float, cpu, realtime: bool = False) -> None:
    _pin(cpu)
    if realtime:
        _fifo()
    from facebank.live.protocol import osc_messages

    osc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    osc.bind(("127.0.0.1", 0))
    vmc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vmc.bind(("127.0.0.1", 0))
    vmc.setblocking(False)
    ready.put((osc.getsockname()[1], vmc.getsockname()[1]))
    osc.settimeout(0.5)
    lat, frames, vmc_count = [], [], 0
    end = None
    first = None
    while True:
        try:
            data = osc.recv(65536)
        except TimeoutError:
            if end is not None and time.perf_counter() > end:
                break
            continue
        now = time.perf_counter()
        try:
            while True:
                vmc.recv(65536)
                vmc_count += 1
        except BlockingIOError:
            pass
        (addr, tags, pos, _e, _b), = list(osc_messages(data))
        frame, t_sent = struct.unpack_from(">id", data, pos)
        if first is None:
            first = t_sent
            end = now + seconds + 2.0
        if t_sent - first >= warmup:
            lat.append(now - t_sent)
            frames.append(frame)
        if now > end:
            break
    result.put({"latency_s": lat, "frames": frames, "vmc": vmc_count})


def sender(port: int, rate: float, seconds: float, positions: np.ndarray, cpu) -> None:
    _pin(cpu)
    from facebank.live.protocol import encode_frame

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.perf_counter()
    n = int(rate * seconds)
    for i in range(n):
        due = t0 + i / rate
        while True:
            wait = due - time.perf_counter()
            if wait <= 0:
                break
            time.sleep(wait - 0.0003 if wait > 0.0005 else 0)
        tx.sendto(encode_frame(i, time.perf_counter(), positions[i % len(positions)], double=True),
                  ("127.0.0.1", port))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=240.0)
    ap.add_argument("--filter", default="kalman", choices=["kalman", "one-euro", "none"])
    ap.add_argument("--warmup", type=float, default=1.0)
    ap.add_argument("--pin", action="store_true", help="pin server, sender and receiver to CPUs 0, 1, 2")
    ap.add_argument("--realtime", action="store_true",
                    help="server thread and receiver under SCHED_FIFO (Linux, CAP_SYS_NICE)")
    args = ap.parse_args()

    from facebank import load_bank
    from facebank.binding import MarkerEntry, MarkerMap
    from facebank.live.server import LiveServer

    if not ICT.exists():
        print(f"ICT-FaceKit not found at {ICT}")
        return 2
    t = time.perf_counter()
    bank = load_bank(ICT, neutral="generic_neutral_mesh")
    idx = json.loads((ICT / "vertex_indices.json").read_text())["idx_to_landmark_verts"]
    mmap = MarkerMap(markers=tuple(MarkerEntry(name=f"lm{i:02d}", vertex=int(v)) for i, v in enumerate(idx)),
                     units="cm", source="ICT 68 landmarks")
    print(f"bank: {bank.n_vertices} vertices, {bank.n_expressions} expressions, 68 markers "
          f"(loaded in {time.perf_counter() - t:.2f} s)")

    # a performance: smooth random weights, 2 s loop, markers in cm with 0.02 cm noise
    rng = np.random.default_rng(0)
    T = int(args.rate * 2)
    tt = np.arange(T) / args.rate
    f = rng.uniform(0.3, 2.0, bank.n_expressions)
    ph = rng.uniform(0, 2 * np.pi, bank.n_expressions)
    w = np.clip(0.5 * np.sin(2 * np.pi * f * tt[:, None] + ph), 0, 1) * (rng.uniform(size=bank.n_expressions) < 0.5)
    w[0] = 0
    b = mmap.bind(bank)
    pos = b.points(bank.neutral)[None] + np.einsum("tn,nkd->tkd", w, b.points(bank.deltas))
    pos += rng.normal(0, 0.02, pos.shape)

    ctx = mp.get_context("spawn")
    ready, result = ctx.Queue(), ctx.Queue()
    pins = (0, 1, 2) if args.pin else (None, None, None)
    rxp = ctx.Process(target=receiver, args=(ready, result, args.seconds, args.warmup, pins[2], args.realtime))
    rxp.start()
    osc_port, vmc_port = ready.get(timeout=60)
    _pin(pins[0])
    srv = LiveServer(bank, mmap, listen=("127.0.0.1", 0), neutral_frames=1, vmc=("127.0.0.1", vmc_port), osc=("127.0.0.1", osc_port),
                     filter=args.filter, rate=args.rate, realtime=args.realtime)
    th = threading.Thread(target=srv.serve, daemon=True)
    th.start()
    txp = ctx.Process(target=sender, args=(srv.address[1], args.rate, args.seconds, pos.astype(np.float32), pins[1]))
    txp.start()
    time.sleep(args.warmup)
    srv.reset_latency()
    txp.join()
    res = result.get(timeout=60)
    rxp.join(10)
    st = srv.stats()
    srv.stop()

    lat = np.asarray(res["latency_s"]) * 1e3
    sent = int(args.rate * args.seconds)
    mode = ("SCHED_FIFO" if srv.realtime_ok else "SCHED_FIFO refused, normal") if args.realtime else "normal"
    print(f"sent {sent} frames at {args.rate:g} Hz for {args.seconds:g} s ({args.filter} filter, {mode} scheduling); "
          f"server: {st.packets} packets, {st.solved} solved, {st.superseded} superseded, "
          f"{sum(st.dropped.values())} dropped; receiver: {len(lat)} weights packets after warm-up, "
          f"{res['vmc']} VMC bundles")
    print()
    print("| stage (ms)                                   |   p50 |   p99 |   max |")
    print("|----------------------------------------------|------:|------:|------:|")
    if len(lat):
        p50, p99, mx = np.percentile(lat, 50), np.percentile(lat, 99), lat.max()
        print(f"| packet sent -> /facebank/weights received     | {p50:5.3f} | {p99:5.3f} | {mx:5.3f} |")
    s50, s99 = st.latency_us[0] / 1e3, st.latency_us[1] / 1e3
    print(f"| in server: packet read -> weights sent        | {s50:5.3f} | {s99:5.3f} | {st.latency_us[2] / 1e3:5.3f} |")
    print(f"| of which solve                                | {st.solve_us[0] / 1e3:5.3f} | {st.solve_us[1] / 1e3:5.3f} |       |")
    if len(lat):
        print()
        print(f"target p99 <= 1 ms: {'met' if p99 <= 1.0 else 'NOT met'} (p99 {p99:.3f} ms); "
              f"{(lat > 1.0).sum()} of {len(lat)} frames over 1 ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
