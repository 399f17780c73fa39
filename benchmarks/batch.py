"""Throughput of ``facebank batch`` against a shell loop of ``facebank solve``, on an archive of short takes.

    python benchmarks/batch.py [--quick] [--takes 200] [--serial 20] [--noop 2000] [--keep DIR]

The archive: ``--takes`` short takes (2-5 s at 60 Hz), half cut from the demo's performances and half
from the shared AnimFace takes (Cheeks, Eyebrows), each through a smooth random time warp (playback
speed 0.75-1.3x, varying within the take) and with 0.2 mm of tracker noise, listed in a TOML manifest
that sends each take through the two characters of its marker set: the demo takes through ``demo`` (the
demo's file) and ``demo-l1`` (an L1 prior and smoothness), the AnimFace takes through ``ict-animface``
(examples/animface-ict-character.toml) and ``ict-plain`` (the same bank and map, no prior). Without the
shared data every take is a demo take. So ``takes`` x 2 tasks in all.

Measured in one run, on one machine:
  * the serial loop: ``facebank solve CHARACTER TAKE -o DIR`` as one subprocess after another, over an even
    sample of ``--serial`` tasks (each pays Python start-up, imports, the bank load, the kernels' cache),
    half before the batch runs and half after them (the load of a shared machine drifts);
  * ``facebank.batch.run`` on a LocalCluster of 1 and of 2 worker processes (one thread each), every task;
    end to end (from the call to the summary, warm-up and character loads included) and steady (first to
    last task result);
  * Dask's own cost per task: ``--noop`` empty tasks through a 2-worker LocalCluster, and the steady wall
    time per task on 1 worker minus the task's own time (read, solve, write; measured in the worker);
  * the machine's own ceiling for 2 processes over 1 under its present load (two CPU-bound loops), just
    before and after the 2-worker run;
  * from those: the expected time for 10,000 takes x 10 characters on 1, 8 and 64 workers, as
    N x (task + worker-side overhead) / W, but never below N x the scheduler's per-task time.

Each row carries the machine's 1-minute load average over its run. ``--quick``: 40 takes, a serial sample
of 6, 500 empty tasks.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SHARED = Path(os.environ.get("FACEBANK_SHARED", REPO.parent / "shared")) / "data"
ICT_LEAVE_OUT = ["eyeLookDown_L", "eyeLookDown_R", "eyeLookIn_L", "eyeLookIn_R", "eyeLookOut_L", "eyeLookOut_R",
                 "eyeLookUp_L", "eyeLookUp_R", "PupilDilate_L", "PupilDilate_R"]


# ------------------------------------------------------------------------------------------------ archive

def time_warp(take, frames: int, rng: np.random.Generator, noise_mm: float):
    """``frames`` frames of ``take`` played at a smoothly varying speed (0.75-1.3x) from a random start,
    linearly interpolated (a gap stays a gap), plus Gaussian noise; the same rate and markers."""
    from facebank.take import Take, unit_scale

    amp = rng.uniform(0.1, 0.25)
    speed = 1.0 + 0.05 * rng.uniform(-1, 1) + amp * np.sin(2 * np.pi * rng.uniform(0.2, 0.6) * np.arange(frames)
                                                          / take.rate + rng.uniform(0, 2 * np.pi))
    tau = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    span = tau[-1]
    if span >= take.n_frames - 1:
        tau *= (take.n_frames - 2) / span
        span = tau[-1]
    tau += rng.uniform(0, take.n_frames - 1 - span)
    i0 = np.floor(tau).astype(int)
    f = (tau - i0)[:, None, None]
    pos = take.positions.astype(np.float64)
    out = (1 - f) * pos[i0] + f * pos[np.minimum(i0 + 1, take.n_frames - 1)]
    out += rng.normal(0.0, noise_mm * unit_scale("mm", take.units), size=out.shape)
    return Take(names=take.names, positions=out.astype(np.float32), rate=take.rate, units=take.units,
                source="<warped>")


def build_archive(root: Path, n_takes: int, seed: int = 0) -> dict:
    """The characters, takes and manifest under ``root``; returns their paths and the task count."""
    from facebank.cli.cmd_demo import DEMO_CHARACTER
    from facebank.demo import demo_bank, demo_map, demo_script, demo_take
    from facebank.formats import read_take
    from facebank.formats.maptoml import write_map
    from facebank.formats.obj import write_obj
    from facebank.formats.trc import write_trc

    rng = np.random.default_rng(seed)
    chars = root / "characters"
    (chars / "bank").mkdir(parents=True)
    bank = demo_bank()
    mmap = demo_map(bank)
    write_obj(chars / "bank" / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, name in enumerate(bank.names):
        write_obj(chars / "bank" / f"{name}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    write_map(chars / "map.toml", mmap)
    (chars / "demo.toml").write_text(DEMO_CHARACTER)
    (chars / "demo-l1.toml").write_text(DEMO_CHARACTER.replace('name = "demo"', 'name = "demo-l1"')
                                        + "\n[solve]\nl1 = 0.01\nsmoothness = 0.5\n")
    families = {"demo": [chars / "demo.toml", chars / "demo-l1.toml"]}
    animface = [SHARED / "animface" / f"{n}MoCap.trc" for n in ("Cheeks", "Eyebrows")]
    ict = SHARED / "ict-facekit"
    example = REPO / "examples" / "animface-ict-character.toml"
    have_shared = all(p.exists() for p in animface) and ict.exists() and example.exists()
    if have_shared:
        plain = chars / "ict-plain.toml"
        plain.write_text(f'name = "ict-plain"\nmap = "{(REPO / "examples" / "animface-ict.toml").as_posix()}"\n\n'
                         f'[bank]\nsource = "{ict.as_posix()}"\nneutral = "generic_neutral_mesh"\n'
                         f"leave_out = {json.dumps(ICT_LEAVE_OUT)}\n\n[filter]\nlowpass_hz = 6.0\n\n"
                         '[neutral]\nmethod = "density"\n')
        families["animface"] = [example, plain]
    takes = root / "takes"
    takes.mkdir()
    rows = []
    sources = {"demo": [demo_take(bank, mmap, demo_script(bank.names, 900, 60.0, s), seed=s, noise_mm=0.0,
                                  occlusion=0.01) for s in range(4)]}
    if have_shared:
        sources["animface"] = [read_take(p) for p in animface]
    fams = list(sources)
    for i in range(n_takes):
        fam = fams[i % len(fams)]
        src = sources[fam][int(rng.integers(len(sources[fam])))]
        take = time_warp(src, int(rng.integers(120, 301)), rng, noise_mm=0.2)
        path = write_trc(takes / f"{fam}-{i:04d}.trc", take)
        names = ", ".join(f'"{_name(c)}"' for c in families[fam])
        rows.append(f'[[take]]\npath = "takes/{path.name}"\ncharacters = [{names}]\n')
    manifest = root / "archive.toml"
    manifest.write_text("# benchmark archive: each take through the two characters of its marker set\n\n"
                        + "\n".join(rows))
    characters = [c for fam in families.values() for c in fam]
    return {"manifest": manifest, "characters": characters, "tasks": 2 * n_takes, "shared": have_shared,
            "families": {f: [_name(c) for c in cs] for f, cs in families.items()}}


def _name(path: Path) -> str:
    import tomllib

    return tomllib.loads(path.read_text()).get("name", path.stem)


# ------------------------------------------------------------------------------------------------ runs

def _loaded(fn) -> dict:
    """``fn()``'s dict with ``load``: the 1-minute load average over the call (the machine is shared)."""
    before = os.getloadavg()[0]
    out = fn()
    out["load"] = (before + os.getloadavg()[0]) / 2
    return out


def serial_loop(tasks: list[tuple[Path, Path, int]], out: Path) -> dict:
    """``facebank solve`` for each (character, take, frames), one subprocess after another."""
    frames = 0
    t0 = time.perf_counter()
    for i, (char, take, n) in enumerate(tasks):
        subprocess.run([sys.executable, "-m", "facebank", "solve", str(char), str(take), "-o", str(out / f"{i}")],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        frames += n
    wall = time.perf_counter() - t0
    return {"tasks": len(tasks), "frames": frames, "wall": wall}


def batch_run(archive: dict, out: Path, workers: int) -> dict:
    """``facebank.batch.run`` with its own LocalCluster of ``workers`` processes, as the command runs it."""
    from facebank import batch

    stamps = []
    t0 = time.perf_counter()
    res = batch.run([archive["manifest"]], archive["characters"], out, workers=workers, dashboard=None,
                    on_result=lambda r: stamps.append(time.perf_counter()))
    wall = time.perf_counter() - t0
    done = [r for r in res.records if r.status == "done"]
    failed = [r for r in res.records if r.status == "failed"]
    if failed:
        print(f"warning: {len(failed)} tasks failed, e.g. {failed[0].key}: {failed[0].error}")
    steady = stamps[-1] - stamps[0] if len(stamps) > 1 else wall
    loads = [r.data["load_seconds"] for r in done if r.data.get("load_seconds")]
    in_task = [r.data["seconds"] - r.data.get("load_seconds", 0.0) for r in done]
    return {"tasks": len(res.records), "done": len(done), "frames": sum(r.frames or 0 for r in done),
            "wall": wall, "steady": steady, "steady_tasks": max(len(stamps) - 1, 1),
            "in_task": float(np.mean(in_task)), "in_task_sum": float(np.sum(in_task)), "loads": loads,
            "workers": res.workers}


def noop_run(n: int) -> dict:
    """``n`` empty tasks through a LocalCluster of 2 workers: Dask's own cost per task."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                      silence_logs=logging.CRITICAL) as cluster:  # a heartbeat racing the close is not news
        return noop_tasks(cluster.scheduler_address, n)


def _spin(n: int) -> float:
    t0 = time.perf_counter()
    x = 0
    for i in range(n):
        x += i * i
    return time.perf_counter() - t0


def cpu_ceiling(n: int = 3_000_000) -> float:
    """How much faster 2 processes finish 2 equal CPU-bound loops than 1 process finishes one, twice, right
    now: the most 2 workers can give over 1 on this machine under its present load (2.0 on 2 idle cores)."""
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(2) as pool:
        list(pool.map(_spin, [1000, 1000]))
        t0 = time.perf_counter()
        pool.submit(_spin, n).result()
        pool.submit(_spin, n).result()
        serial = time.perf_counter() - t0
        t0 = time.perf_counter()
        list(pool.map(_spin, [n, n]))
        parallel = time.perf_counter() - t0
    return serial / parallel


def _noop(x):
    return x


def noop_tasks(address: str, n: int) -> dict:
    """``n`` empty tasks through the cluster: Dask's own cost per task (scheduler, transfer, bookkeeping)."""
    from distributed import Client, as_completed

    with Client(address) as client:
        client.submit(_noop, -1, pure=False).result()
        t0 = time.perf_counter()
        futs = client.map(_noop, range(n), pure=False)
        for f in as_completed(futs):
            f.result()
        wall = time.perf_counter() - t0
    return {"tasks": n, "wall": wall, "per_task": wall / n}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="40 takes, a serial sample of 6, 500 empty tasks")
    ap.add_argument("--takes", type=int, help="takes in the archive (default 200; quick 40)")
    ap.add_argument("--serial", type=int, help="tasks in the serial facebank-solve sample (default 20; quick 6)")
    ap.add_argument("--noop", type=int, help="empty Dask tasks timed (default 2000; quick 500)")
    ap.add_argument("--keep", metavar="DIR", help="build the archive and outputs here and keep them")
    ap.add_argument("--json", metavar="FILE", help="also write the numbers as JSON")
    args = ap.parse_args(argv)
    n_takes = args.takes or (40 if args.quick else 200)
    n_serial = args.serial or (6 if args.quick else 20)
    n_noop = args.noop or (500 if args.quick else 2000)

    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="facebank-batch-bench-"))
    if args.keep and root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True, exist_ok=True)
    try:
        t = time.perf_counter()
        archive = build_archive(root, n_takes)
        print(f"archive: {n_takes} takes x 2 characters = {archive['tasks']} tasks "
              f"({', '.join(f'{f}: {cs}' for f, cs in archive['families'].items())}), built in "
              f"{time.perf_counter() - t:.1f} s under {root}"
              + ("" if archive["shared"] else " (no shared data: demo takes only)"), flush=True)
        import tomllib

        man = tomllib.loads(archive["manifest"].read_text())["take"]
        by_name = {_name(c): c for c in archive["characters"]}
        from facebank.formats import read_take

        pairs = [(by_name[c], root / row["path"]) for row in man for c in row["characters"]]
        pick = np.linspace(0, len(pairs) - 1, n_serial).round().astype(int)
        sample = [(pairs[i][0], pairs[i][1], read_take(pairs[i][1]).n_frames) for i in pick]

        # the serial sample in two halves, before and after the batch runs: the machine's load drifts
        half = len(sample) // 2
        print(f"serial loop: facebank solve x {half} ...", flush=True)
        first = _loaded(lambda: serial_loop(sample[:half], root / "serial-a"))
        print(f"batch, 1 worker: {archive['tasks']} tasks ...", flush=True)
        one = _loaded(lambda: batch_run(archive, root / "batch-1", 1))
        ceiling = [cpu_ceiling()]
        print(f"batch, 2 workers: {archive['tasks']} tasks ...", flush=True)
        two = _loaded(lambda: batch_run(archive, root / "batch-2", 2))
        ceiling.append(cpu_ceiling())
        print(f"serial loop: facebank solve x {len(sample) - half} ...", flush=True)
        second = _loaded(lambda: serial_loop(sample[half:], root / "serial-b"))
        serial = {k: first[k] + second[k] for k in ("tasks", "frames", "wall")}
        serial["load"] = (first["load"] + second["load"]) / 2
        print(f"empty tasks: {n_noop} ...", flush=True)
        noop = noop_run(n_noop)
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)

    s_tps = serial["tasks"] / serial["wall"]
    s_fps = serial["frames"] / serial["wall"]
    rows = [("serial `facebank solve` loop", serial["tasks"], serial["frames"], serial["wall"], s_tps, s_fps,
             serial["load"])]
    for label, r in (("batch, 1 worker", one), ("batch, 2 workers", two)):
        rows.append((f"{label}, end to end", r["done"], r["frames"], r["wall"], r["done"] / r["wall"],
                     r["frames"] / r["wall"], r["load"]))
        per = r["steady"] / r["steady_tasks"]
        rows.append((f"{label}, steady", r["steady_tasks"], None, r["steady"], 1 / per,
                     r["frames"] / r["done"] / per, None))
    print()
    print("| run | tasks | frames | wall s | tasks/s | frames/s | x serial | load avg |")
    print("|---|---|---|---|---|---|---|---|")
    for label, n, fr, wall, tps, fps, load in rows:
        print(f"| {label} | {n} | {'' if fr is None else f'{fr:,}'} | {wall:.2f} | {tps:.2f} | {fps:,.0f} | "
              f"{tps / s_tps:.1f}x | {'' if load is None else f'{load:.1f}'} |")
    ratio_e2e = (two["done"] / two["wall"]) / (one["done"] / one["wall"])
    ratio_steady = (two["steady_tasks"] / two["steady"]) / (one["steady_tasks"] / one["steady"])
    print()
    print(f"2 workers / 1 worker: {ratio_e2e:.2f}x end to end, {ratio_steady:.2f}x steady "
          f"(target: >= 1.6, within 20% of 2x); the machine's own ceiling, two plain CPU-bound processes "
          f"against one, just before and after the 2-worker run: {ceiling[0]:.2f}x, {ceiling[1]:.2f}x "
          f"(steady batch = {ratio_steady / max(np.mean(ceiling), 1e-9) * 100:.0f}% of it)")
    print(f"2 workers / serial loop: {(two['done'] / two['wall']) / s_tps:.1f}x end to end, "
          f"{(two['steady_tasks'] / two['steady']) / s_tps:.1f}x steady (target: >= 10x)")
    task_s = one["in_task"]
    wall_1 = one["steady"] / one["steady_tasks"]
    # on 1 worker the steady wall is the tasks' own time, the character loads and Dask's share, in series
    overhead = max((one["steady"] - one["in_task_sum"] * one["steady_tasks"] / one["done"]
                    - sum(one["loads"])) / one["steady_tasks"], 0.0)
    sched = noop["per_task"]
    load = float(np.median(one["loads"])) if one["loads"] else 0.0
    print(f"per task: {task_s * 1e3:.1f} ms in the worker (read, solve, write), {wall_1 * 1e3:.1f} ms steady wall "
          f"on 1 worker, of which {overhead * 1e3:.1f} ms is Dask + driver overhead; {noop['tasks']} empty tasks "
          f"through a 2-worker LocalCluster: {sched * 1e3:.2f} ms each")
    print(f"a character's load + hash check + kernel warm-up, once per worker and character: {load:.2f} s median "
          f"({len(one['loads'])} on 1 worker)")
    n, chars = 10_000 * 10, 10
    print()
    print(f"| 10,000 takes x 10 characters ({n:,} tasks of this archive's mean cost) | expected time |")
    print("|---|---|")
    for w in (1, 8, 64):
        compute = n * (task_s + overhead) / w + chars * load
        est = max(compute, n * sched)
        bound = " (bounded by the scheduler's per-task time)" if n * sched >= compute else ""
        print(f"| {w} worker{'s' if w > 1 else ''} | {est / 3600:.2f} h ({est:,.0f} s){bound} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"serial": serial, "one": one, "two": two, "noop": noop, "cpu_ceiling": ceiling}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
