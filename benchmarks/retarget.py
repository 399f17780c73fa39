"""The whole offline path on real data: the AnimFace Cheeks take (1,499 frames, 41 markers) onto ICT-FaceKit.

    python benchmarks/retarget.py [--take ../shared/data/animface/CheeksMoCap.c3d]
                                  [--map examples/animface-ict.toml] [--lowpass 8] [--smooth 0]
                                  [--repeat 5] [--peer]

Prints the time of every stage (read C3D, bind + prepare the solver, head stabilisation, zero-phase
low-pass, displacements, solve of the whole take, GLB export of the animated 26,719-vertex character with
57 morph targets), their sum against the 2 s target, and the one-call ``retarget`` + ``write_gltf`` as a
cross-check. The first pass of the process is reported apart ("cold": numba compilation, imports); the
rest are medians over ``--repeat`` warm passes. The ICT bank loads from its binary cache beforehand and
is not counted (``benchmarks``' bank-load figures are the core issue's). ``--peer`` also solves the same
frames with scipy's ``lsq_linear(method="bvls")`` one frame at a time, in the same process, and prints
the ratio.

Without ``examples/animface-ict.toml`` the 41 markers are bound to 41 of ICT's 68 landmark vertices
(timing only: the weights mean nothing) and stabilised on the forehead and nose-top markers.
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
FALLBACK_STABLE = ("ForeHead_L", "ForeHead_M", "ForeHead_R", "NoseTop")


def fallback_map(take, ict_dir: Path):
    """41 markers on 41 ICT landmark vertices, for timing when the authored map is absent."""
    import json

    from facebank.binding import MarkerEntry, MarkerMap

    landmarks = json.loads((ict_dir / "vertex_indices.json").read_text())["idx_to_landmark_verts"]
    verts = landmarks[17:17 + take.n_markers]  # brows, nose, eyes, mouth (skip the jaw line)
    entries = tuple(MarkerEntry(name=n, vertex=int(v)) for n, v in zip(take.names, verts))
    return MarkerMap(markers=entries, units="cm", source="<benchmark fallback map>",
                     extra={"stabilise": {"markers": list(FALLBACK_STABLE)}})


def run_stages(bank, take_path: Path, marker_map, *, lowpass_hz, smooth, glb: Path) -> tuple[dict, object]:
    """One pass of the path, stage by stage, with the library's own functions. Returns (seconds, weights)."""
    from facebank.export import head_pose_in_model
    from facebank.filter import lowpass
    from facebank.formats import read_take
    from facebank.formats.gltf import write_gltf
    from facebank.retarget import displacements, neutral_pose
    from facebank.solve import Solver
    from facebank.stabilise import stabilise

    t = {}
    c = time.perf_counter()
    take = read_take(take_path)
    t["read C3D"] = time.perf_counter() - c

    c = time.perf_counter()
    take = take.to_units(marker_map.units)
    present = [n for n in marker_map.names if n in take.names]
    binding = marker_map.bind(bank, present)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unidentifiable shapes: reported by `facebank solve`, not here
        solver = Solver.from_binding(bank, binding, dims=3, smoothness=smooth)
    t["bind + prepare solver"] = time.perf_counter() - c

    stable = (marker_map.extra.get("stabilise") or {}).get("markers") or list(FALLBACK_STABLE)
    c = time.perf_counter()
    take, head_pose = stabilise(take, stable)
    t["stabilise"] = time.perf_counter() - c

    if lowpass_hz:
        c = time.perf_counter()
        take = lowpass(take, lowpass_hz)
        t["low-pass"] = time.perf_counter() - c

    reg = marker_map.extra.get("registration") or {}
    linear = np.asarray(reg["linear"], dtype=np.float64) if "linear" in reg else None
    c = time.perf_counter()
    solved = take.select(list(binding.names))
    p0 = neutral_pose(solved, 0)
    e = displacements(solved, binding, p0, linear)
    t["displacements"] = time.perf_counter() - c

    c = time.perf_counter()
    result = solver.solve_take(e.reshape(len(e), -1))
    t["solve take"] = time.perf_counter() - c

    c = time.perf_counter()
    pose = head_pose_in_model(head_pose, p0, binding.points(bank.neutral), linear=linear)
    write_gltf(glb, bank, weights=result.weights, times=solved.times, head_pose=pose, units=marker_map.units)
    t["GLB export"] = time.perf_counter() - c
    return t, (result, e, solver, binding)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--take", type=Path, default=SHARED / "animface" / "CheeksMoCap.c3d")
    ap.add_argument("--data", type=Path, default=SHARED / "ict-facekit", help="ICT-FaceKit folder")
    ap.add_argument("--map", type=Path, default=REPO / "examples" / "animface-ict.toml")
    ap.add_argument("--lowpass", type=float, default=8.0, help="zero-phase low-pass cutoff, Hz (0: off)")
    ap.add_argument("--smooth", type=float, default=0.0, help="temporal smoothness mu of the solve")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--peer", action="store_true", help="also time scipy lsq_linear(bvls) per frame")
    args = ap.parse_args()

    for p in (args.take, args.data):
        if not p.exists():
            print(f"benchmarks/retarget.py: {p} not found (set FACEBANK_SHARED to the folder holding data/)")
            return 2
    from facebank.export import model_head_pose
    from facebank.formats import read_take
    from facebank.formats.gltf import write_gltf
    from facebank.formats.obj import load_bank
    from facebank.retarget import retarget

    c = time.perf_counter()
    bank = load_bank(args.data, neutral="generic_neutral_mesh")
    load_s = time.perf_counter() - c
    if args.map.exists():
        from facebank.formats.maptoml import read_map

        marker_map = read_map(args.map)
        map_label = str(args.map.relative_to(REPO) if args.map.is_relative_to(REPO) else args.map)
    else:
        marker_map = fallback_map(read_take(args.take), args.data)
        map_label = f"fallback: {len(marker_map.markers)} markers on ICT landmark vertices ({args.map.name} absent)"
    print(f"bank   {args.data.name}: {bank.n_vertices} vertices, {bank.n_expressions} expressions "
          f"(loaded in {load_s * 1e3:.0f} ms, not counted)")
    print(f"take   {args.take.name}; map {map_label}; low-pass {args.lowpass or 'off'} Hz; smooth {args.smooth}")

    with tempfile.TemporaryDirectory() as tmp:
        glb = Path(tmp) / "cheeks.glb"
        cold, _ = run_stages(bank, args.take, marker_map, lowpass_hz=args.lowpass, smooth=args.smooth, glb=glb)
        warm = []
        for _ in range(args.repeat):
            t, out = run_stages(bank, args.take, marker_map, lowpass_hz=args.lowpass, smooth=args.smooth, glb=glb)
            warm.append(t)
        result, e, solver, binding = out
        glb_mb = glb.stat().st_size / 1e6

        c = time.perf_counter()
        for _ in range(args.repeat):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = retarget(bank, marker_map, read_take(args.take), lowpass_hz=args.lowpass or None,
                               smoothness=args.smooth)
            write_gltf(glb, bank, weights=res.weights, times=res.times, head_pose=model_head_pose(res, bank),
                       units=marker_map.units)
        one_call = (time.perf_counter() - c) / args.repeat

    frames = len(e)
    print(f"\n{frames} frames x {binding.n_markers} markers -> {bank.n_expressions} weights "
          f"({solver.path} path); GLB {glb_mb:.1f} MB\n")
    print(f"{'stage':<24}{'cold ms':>10}{'warm ms':>10}")
    total_cold = total_warm = 0.0
    for stage in cold:
        med = statistics.median(t[stage] for t in warm)
        total_cold += cold[stage]
        total_warm += med
        print(f"{stage:<24}{cold[stage] * 1e3:>10.1f}{med * 1e3:>10.1f}")
    print(f"{'total':<24}{total_cold * 1e3:>10.1f}{total_warm * 1e3:>10.1f}   "
          f"target <= 2000 ms: {'met' if total_warm <= 2.0 else 'MISSED'} warm, "
          f"{'met' if total_cold <= 2.0 else 'missed'} cold")
    print(f"{'retarget() + write_gltf':<24}{'':>10}{one_call * 1e3:>10.1f}   (one call, mean of {args.repeat})")
    solve_med = statistics.median(t["solve take"] for t in warm)
    print(f"solve: {frames / solve_med:,.0f} frames/s, {solve_med / frames * 1e6:.2f} us/frame; "
          f"status 0 on {int((np.asarray(result.status) == 0).sum())}/{frames} frames")

    if args.peer:
        from scipy.optimize import lsq_linear

        A = binding.design(bank, 3) * binding.row_weights(3)[:, None]
        rw = binding.row_weights(3)
        n_peer = min(frames, 150)
        E = e.reshape(frames, -1)[:n_peer]
        c = time.perf_counter()
        for f in range(n_peer):
            ok = np.isfinite(E[f])
            lsq_linear(A[ok], (rw * E[f])[ok], bounds=(bank.lo, bank.hi), method="bvls", tol=1e-12)
        peer = (time.perf_counter() - c) / n_peer
        print(f"peer scipy lsq_linear(bvls): {peer * 1e6:,.0f} us/frame ({n_peer} frames); "
              f"{frames * peer * 1e3:,.0f} ms for the take; facebank is {peer * frames / solve_med:,.0f}x faster")
    return 0


if __name__ == "__main__":
    sys.exit(main())
