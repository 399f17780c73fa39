"""Sizes and write times of the interchange exports for the ICT Cheeks take: FBX (through Blender), USD
binary (.usdc) and text (.usda), with the GLB written in the same process as the peer.

    python benchmarks/interchange.py [--out DIR] [--repeat 3] [--no-fbx]

Solves ``examples/animface-ict-character.toml`` on the AnimFace Cheeks take once (not timed), then times
each writer on the solved take (weights, head motion) — the same calls ``facebank solve --glb --usd --usda
--fbx`` makes — and prints the median over ``--repeat`` runs, the file sizes and the ratios to the GLB.
The FBX time includes starting Blender's Python (FACEBANK_BLENDER_PYTHON, or the repository's
``.venv-blender``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SHARED = Path(os.environ.get("FACEBANK_SHARED", REPO.parent / "shared")) / "data"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="folder for the files (default: a temporary one)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-fbx", action="store_true")
    args = ap.parse_args()
    if not os.environ.get("FACEBANK_BLENDER_PYTHON") and (REPO / ".venv-blender" / "bin" / "python").exists():
        os.environ["FACEBANK_BLENDER_PYTHON"] = str(REPO / ".venv-blender" / "bin" / "python")

    from facebank import load_character, read_take
    from facebank.export import model_head_pose, rig_export_parts
    from facebank.formats.fbx import write_fbx
    from facebank.formats.gltf import write_gltf
    from facebank.formats.usd import write_usd
    from facebank.pipeline import FramePipeline

    pipe = FramePipeline.from_character(load_character(REPO / "examples" / "animface-ict-character.toml"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = pipe.take(read_take(SHARED / "animface" / "CheeksMoCap.c3d"), pipe.options)
    face = pipe.face_bank
    head = model_head_pose(res, face)
    acc, rigid = rig_export_parts(pipe.rig, res.rig) if pipe.rig is not None else ([], [])
    kw = dict(head_pose=head, accessories=acc, rigid=rigid, name="face", units=pipe.units)
    out = Path(args.out or tempfile.mkdtemp(prefix="facebank-interchange-"))
    out.mkdir(parents=True, exist_ok=True)
    jobs = {"glb": lambda: write_gltf(out / "character.glb", face, weights=res.weights, times=res.times, **kw),
            "usdc": lambda: write_usd(out / "character.usdc", face, res.weights, res.times, **kw),
            "usda": lambda: write_usd(out / "character.usda", face, res.weights, res.times, **kw)}
    if not args.no_fbx:
        jobs["fbx"] = lambda: write_fbx(out / "character.fbx", face, res.weights, res.times, **kw)
    print(f"ICT Cheeks: {len(res.times)} frames x {face.n_expressions} expressions, {face.n_vertices} vertices, "
          f"{len(acc)} accessory banks, {len(rigid)} rigid meshes; files in {out}")
    rows = {}
    for kind, job in jobs.items():
        ts = []
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            path = job()
            ts.append(time.perf_counter() - t0)
        rows[kind] = (statistics.median(ts), path.stat().st_size)
    g_t, g_s = rows["glb"]
    for kind, (t, s) in rows.items():
        print(f"  {kind:5s} {s / 1e6:7.2f} MB  {t:6.2f} s   ({s / g_s:4.2f}x the GLB's size, {t / g_t:5.1f}x its time)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
