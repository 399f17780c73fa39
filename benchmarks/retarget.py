"""The whole offline path on real data: the AnimFace Cheeks take (1,499 frames, 41 markers) onto ICT-FaceKit.

    python benchmarks/retarget.py [--take ../shared/data/animface/CheeksMoCap.c3d]
                                  [--character examples/animface-ict-character.toml] [--repeat 5]

What ``facebank solve examples/animface-ict-character.toml TAKE --glb`` runs, through the one frame
pipeline (``FramePipeline.from_character``), stage by stage: read the C3D; ``FramePipeline.take`` (its
front half ``prepare``: coverage, head stabilisation, the character's 6 Hz zero-phase low-pass, each
marker's density neutral, displacements, timed again alone to split it out; then the solve with the
character's L1 prior, rigid columns and smoothness, the rig, the confidence); the export (``export.write_solved_take``: weights, head.csv, confidence.csv and the
animated GLB of the 26,719-vertex character). Their sum is set against the 2 s target. The first pass of
the process is reported apart ("cold": numba compilation or its cache, imports); the rest are medians
over ``--repeat`` warm passes. The character (ICT bank from its binary cache) loads beforehand and is not
counted. The solver's own speed against its peers is ``benchmarks/solve.py``'s.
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

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SHARED = Path(os.environ.get("FACEBANK_SHARED", REPO.parent / "shared")) / "data"


def run_stages(pipe, take_path: Path, out: Path) -> tuple[dict, object]:
    """One pass of the path, stage by stage. Returns ({stage: seconds}, the seconds of ``prepare`` alone,
    the TakeResult)."""
    from facebank.export import write_solved_take
    from facebank.formats import read_take

    t = {}
    c = time.perf_counter()
    take = read_take(take_path)
    t["read C3D"] = time.perf_counter() - c
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unidentifiable shapes: reported by `facebank solve`, not here
        c = time.perf_counter()
        res = pipe.take(take)
        t["FramePipeline.take"] = time.perf_counter() - c
        c = time.perf_counter()
        pipe.prepare(take)  # its front half again, alone: not part of the total
        prepare = time.perf_counter() - c
    c = time.perf_counter()
    write_solved_take(out, pipe, res, formats=("csv", "glb"))
    t["export (CSV, GLB)"] = time.perf_counter() - c
    return t, prepare, res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--take", type=Path, default=SHARED / "animface" / "CheeksMoCap.c3d")
    ap.add_argument("--character", type=Path, default=REPO / "examples" / "animface-ict-character.toml")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    if not args.take.exists() or not (SHARED / "ict-facekit").exists():
        print(f"benchmarks/retarget.py: {args.take} or the ICT bank not found (set FACEBANK_SHARED to the "
              "folder holding data/)")
        return 2
    from facebank.character import load_character
    from facebank.pipeline import FramePipeline

    c = time.perf_counter()
    character = load_character(args.character)
    pipe = FramePipeline.from_character(character)
    load_s = time.perf_counter() - c
    bank = pipe.face_bank
    print(f"character {args.character.name}: {bank.n_vertices} vertices, {bank.n_expressions} expressions "
          f"(loaded in {load_s * 1e3:.0f} ms, not counted); take {args.take.name}")
    o = pipe.options
    print(f"options: low-pass {o.lowpass_hz} Hz, neutral {o.neutral_method}, L1 {o.l1}, rigid {o.rigid}, "
          f"smoothness {o.smoothness}")

    with tempfile.TemporaryDirectory() as tmp:
        cold, _, _ = run_stages(pipe, args.take, Path(tmp) / "cold")
        warm, prepares = [], []
        for i in range(args.repeat):
            t, prep_s, res = run_stages(pipe, args.take, Path(tmp) / f"warm{i}")
            warm.append(t)
            prepares.append(prep_s)
        glb_mb = (Path(tmp) / "warm0" / "character.glb").stat().st_size / 1e6

    frames = len(res.times)
    print(f"\n{frames} frames x {res.binding.n_markers} markers -> {len(res.solve_names)} weights "
          f"({res.solve.path} path); GLB {glb_mb:.1f} MB\n")
    print(f"{'stage':<28}{'cold ms':>10}{'warm ms':>10}")
    total_cold = total_warm = 0.0
    for stage in cold:
        med = statistics.median(t[stage] for t in warm)
        total_cold += cold[stage]
        total_warm += med
        print(f"{stage:<28}{cold[stage] * 1e3:>10.1f}{med * 1e3:>10.1f}")
    print(f"{'total':<28}{total_cold * 1e3:>10.1f}{total_warm * 1e3:>10.1f}   "
          f"target <= 2000 ms: {'met' if total_warm <= 2.0 else 'MISSED'} warm, "
          f"{'met' if total_cold <= 2.0 else 'missed'} cold")
    take_med = statistics.median(t["FramePipeline.take"] for t in warm)
    prep_med = statistics.median(prepares)
    solve_med = take_med - prep_med
    print(f"  of FramePipeline.take (warm): prepare (coverage, stabilise, low-pass, density neutral, "
          f"displacements) {prep_med * 1e3:.1f} ms; solve + rig + confidence {solve_med * 1e3:.1f} ms = "
          f"{solve_med / frames * 1e6:.2f} us/frame; status 0 on "
          f"{int((np.asarray(res.solve.status) == 0).sum())}/{frames} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
