"""Frame rate the viewer page holds: the ICT-FaceKit head (26,719 vertices, 57 morph targets) against
the demo head, in headless Chromium (Debian's, software WebGL: --disable-gpu), same process.

    python benchmarks/viewer_fps.py [--seconds 5] [--size 1280x800]

Two loads per character:
* ``bench``: the page sets new weights for every animation frame (GPU blending of all targets + the
  mask re-fitted in JS) and renders as fast as it can: the page's ceiling.
* ``live 60 Hz``: Python publishes a frame of new weights over the WebSocket feed 60 times a second, as
  ``facebank live`` does; the page renders each one it receives.
Prints renders/s for each, the time of one render waited for to its last pixel ("render ms": the
GPU's work, here SwiftShader's), and the ICT / demo ratio. A real GPU browser is far faster; this machine
renders WebGL on its CPU (SwiftShader).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
        "--disable-component-update", "--disable-sync", "--disable-quic"]


def characters():
    from facebank.demo import build_demo
    from facebank.formats.maptoml import read_map

    demo = build_demo(frames=2)
    yield "demo", demo.bank, demo.marker_map
    ict = ROOT.parent / "shared" / "data" / "ict-facekit"
    if ict.exists():
        import facebank

        bank = facebank.load_bank(ict, neutral="generic_neutral_mesh")
        yield "ICT-FaceKit", bank, read_map(ROOT / "facebank" / "track" / "maps" / "mediapipe-ict.toml")
    else:
        print(f"ICT-FaceKit not found at {ict}; demo only")


def measure(page, seconds: float) -> float:
    r0 = page.evaluate("window.facebank.state.renders")
    t0 = time.perf_counter()
    page.wait_for_timeout(seconds * 1000)
    r1 = page.evaluate("window.facebank.state.renders")
    return (r1 - r0) / (time.perf_counter() - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--size", default="1280x800")
    ap.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    args = ap.parse_args()
    w, h = map(int, args.size.split("x"))
    from playwright.sync_api import sync_playwright

    from facebank.viewer import start_viewer

    rows = []
    with sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
        ctx = pw.chromium.launch_persistent_context(profile, executable_path=args.chromium, args=ARGS,
                                                   headless=True, viewport={"width": w, "height": h})
        for label, bank, mmap in characters():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                viewer = start_viewer(bank, mmap.bind(bank), port=0, marker_map=mmap)
            page = ctx.new_page()
            t0 = time.perf_counter()
            page.goto(viewer.url + "?bench")
            assert page.evaluate("window.facebank.ready"), page.evaluate("window.facebank.state.error")
            load_s = time.perf_counter() - t0
            page.wait_for_timeout(1000)  # warm-up: shader compile, first uploads
            bench = measure(page, args.seconds)
            page.goto(viewer.url)
            page.evaluate("window.facebank.ready")
            page.wait_for_timeout(500)
            render_ms = page.evaluate("window.facebank.timeRender(10)")
            stop = threading.Event()
            rng = np.random.default_rng(0)

            def publish():
                i = 0
                nxt = time.perf_counter()
                while not stop.is_set():
                    wts = np.clip(0.5 + 0.5 * np.sin(i * 0.05 + np.arange(bank.n_expressions)), 0, 1)
                    viewer.publish_frame(wts + 0.01 * rng.standard_normal(bank.n_expressions), frame=i, t=i / 60)
                    i += 1
                    nxt += 1 / 60
                    time.sleep(max(0.0, nxt - time.perf_counter()))

            th = threading.Thread(target=publish, daemon=True)
            th.start()
            page.wait_for_timeout(1000)
            f0 = page.evaluate("window.facebank.state.framesReceived")
            live = measure(page, args.seconds)
            f1 = page.evaluate("window.facebank.state.framesReceived")
            stop.set()
            th.join()
            rows.append((label, bank.n_vertices, bank.n_expressions, len(mmap.markers), len(viewer.glb()) / 1e6,
                         load_s, bench, live, (f1 - f0) / args.seconds, render_ms))
            page.close()
            viewer.stop()
        ctx.close()
    print(f"viewer frame rate, headless Chromium {args.size}, software WebGL (--disable-gpu)")
    print(f"{'character':<12} {'V':>7} {'N':>4} {'K':>4} {'GLB MB':>7} {'load s':>7} {'bench fps':>10} "
          f"{'live fps':>9} {'recv/s':>7} {'render ms':>10}")
    for r in rows:
        print(f"{r[0]:<12} {r[1]:>7} {r[2]:>4} {r[3]:>4} {r[4]:>7.1f} {r[5]:>7.2f} {r[6]:>10.1f} {r[7]:>9.1f} {r[8]:>7.1f} {r[9]:>10.1f}")
    if len(rows) == 2:
        print(f"ratio ICT / demo: bench {rows[1][6] / rows[0][6]:.2f}, live {rows[1][7] / rows[0][7]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
