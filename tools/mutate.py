#!/usr/bin/env python3
"""Mutation check: does the test suite notice when one stage of the library stops working?

Each mutation is a one-line break of the library, a (file, old, new) triple: the old text must occur
exactly once in the file. For every mutation the repository (its tracked and untracked, not ignored
files) is copied to a temporary folder, the break applied, and the tests named for it run there,
without ``../shared`` (``FACEBANK_SHARED`` points nowhere), so only the synthetic tests can catch it.
A mutation is caught when at least one of them fails; the unbroken copy is run first on the union of
the tests (a test that fails there catches nothing). The table lists, per mutation, how many tests
failed and the first of them; the exit status is 1 when a mutation survives.

    python tools/mutate.py                     # every mutation
    python tools/mutate.py --only gains pitch  # mutations whose name contains one of these words
    python tools/mutate.py --list              # the mutations and their tests, nothing run
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    name: str
    file: str
    old: str
    new: str
    tests: tuple[str, ...]


STAGES = ("tests/test_stages_matter.py",)
ORACLES = ("tests/test_oracles.py",)

MUTATIONS = (
    # the solve's inputs: every factor of the objective
    Mutation("ignore calibration ratios", "facebank/binding.py",
             "a = a * self.scales[None, :, None]", "a = a",
             STAGES + ORACLES + ("tests/test_maps.py",)),
    Mutation("ignore marker weights", "facebank/binding.py",
             "rw = np.repeat(self.weights, dims)", "rw = np.repeat(np.ones_like(self.weights), dims)",
             STAGES + ORACLES + ("tests/test_maps.py",)),
    Mutation("ignore axis weights", "facebank/binding.py",
             "rw = rw * np.tile(self.axis_weights[:dims], len(self.weights))", "rw = rw",
             STAGES + ORACLES + ("tests/test_maps.py",)),
    Mutation("ignore gains", "facebank/pipeline.py",
             "d = d * g[:, : self.dims]", "d = d",
             STAGES + ORACLES + ("tests/test_retarget.py",)),
    Mutation("ignore motion pitch", "facebank/pipeline.py",
             "d = d @ self.motion.T", "d = d",
             STAGES + ORACLES),
    Mutation("ignore registration linear", "facebank/pipeline.py",
             "d = d @ lin.T", "d = d",
             STAGES + ORACLES + ("tests/test_retarget.py",)),
    # the solvers
    Mutation("lsq path: smoothness dropped", "facebank/solve.py",
             "Mu[np.arange(len(lcols)), np.arange(len(lcols))] = mu",
             "Mu[np.arange(len(lcols)), np.arange(len(lcols))] = 0.0",
             ORACLES + ("tests/test_solve.py",)),
    Mutation("lsq path: rows unweighted", "facebank/solve.py",
             "r = self._rw * (e - self._c)", "r = (e - self._c)",
             ORACLES + ("tests/test_solve.py",)),
    Mutation("temporal: second difference dropped", "facebank/temporal.py",
             "self.s0, self.s1, self.s2 = difference_bands(T, first, second)",
             "self.s0, self.s1, self.s2 = difference_bands(T, first, 0.0)",
             ORACLES + ("tests/test_temporal.py",)),
    Mutation("temporal: objective without the second difference", "facebank/temporal.py",
             "val += second ** 2 * ", "val += 0.0 * ",
             ORACLES + ("tests/test_temporal.py",)),
    Mutation("temporal: row weights not squared", "facebank/temporal.py",
             "w2 = np.where(valid, (row_weights ** 2)[None, :], 0.0)",
             "w2 = np.where(valid, row_weights[None, :], 0.0)",
             ORACLES + ("tests/test_temporal.py",)),
    # readers
    Mutation("C3D: ignore the analog/point rate ratio", "facebank/formats/c3d.py",
             "per_frame = a_rate / rate", "per_frame = 1.0",
             ("tests/test_c3d.py",)),
    Mutation("Live Link: sub-frame ignored", "facebank/live/protocol.py",
             "t = (frame + sub) * den / num", "t = frame * den / num",
             ORACLES + ("tests/test_live_protocol.py",)),
    Mutation("Live Link: head yaw and pitch swapped", "facebank/live/protocol.py",
             "head[:3, :3] = _rot(vals[52], vals[53], vals[54])",
             "head[:3, :3] = _rot(vals[53], vals[52], vals[54])",
             ORACLES + ("tests/test_live_protocol.py",)),
    Mutation("ARKit order: jawForward and jawOpen swapped", "facebank/names.py",
             '"jawForward", "jawLeft", "jawRight", "jawOpen",', '"jawOpen", "jawLeft", "jawRight", "jawForward",',
             ORACLES + ("tests/test_live_protocol.py", "tests/test_names.py")),
    # exports: a one-frame shift of every format's keys
    Mutation("GLB: weights one frame late", "facebank/formats/gltf.py",
             'channel(0, "weights", w.reshape(-1), "SCALAR")',
             'channel(0, "weights", np.roll(w, 1, axis=0).reshape(-1), "SCALAR")',
             ("tests/test_export.py", "tests/test_gltf.py", "tests/test_interchange.py")),
    Mutation("GLB: head pose one frame late", "facebank/formats/gltf.py",
             "q, tr = _pose_trs(pose, scale)", "q, tr = _pose_trs(np.roll(pose, 1, axis=0), scale)",
             ("tests/test_export.py", "tests/test_gltf.py", "tests/test_interchange.py")),
    Mutation("GLB: accessory weights one frame late", "facebank/formats/gltf.py",
             'channel(node, "weights", aw.reshape(-1), "SCALAR")',
             'channel(node, "weights", np.roll(aw, 1, axis=0).reshape(-1), "SCALAR")',
             ("tests/test_export.py", "tests/test_gltf.py", "tests/test_interchange.py")),
    Mutation("avatar GLB: weights one frame late", "facebank/formats/avatar.py",
             'channel(ni, "weights", vals.reshape(-1), "SCALAR")',
             'channel(ni, "weights", np.roll(vals, 1, axis=0).reshape(-1), "SCALAR")',
             ("tests/test_avatar_export.py",)),
    Mutation("avatar GLB: head one frame late", "facebank/formats/avatar.py",
             'channel(ni, "rotation", q, "VEC4")', 'channel(ni, "rotation", np.roll(q, 1, axis=0), "VEC4")',
             ("tests/test_avatar_export.py",)),
    Mutation("FBX: weights one frame late", "facebank/formats/fbx.py",
             'arrays[f"o{i}_weights"] = w if pb.n_expressions else np.zeros((0, 0))',
             'arrays[f"o{i}_weights"] = np.roll(w, 1, axis=0) if pb.n_expressions else np.zeros((0, 0))',
             ("tests/test_export.py", "tests/test_interchange.py")),
    Mutation("FBX: keys start one frame late", "facebank/formats/fbx.py",
             '"frame_start": int(timing.frames[0]), "frame_end": int(timing.frames[-1]),\n            "scale_length"',
             '"frame_start": int(timing.frames[0]) + 1, "frame_end": int(timing.frames[-1]) + 1,\n'
             '            "scale_length"',
             ("tests/test_export.py", "tests/test_interchange.py")),
    Mutation("USD: time codes one frame late", "facebank/formats/usd.py",
             "tc = Usd.TimeCode(float(code))", "tc = Usd.TimeCode(float(code) + 1.0)",
             ("tests/test_export.py", "tests/test_interchange.py")),
    Mutation("interchange frames one late", "facebank/formats/timing.py",
             "fr = np.round(f).astype(np.int64)", "fr = np.round(f).astype(np.int64) + 1",
             ("tests/test_export.py", "tests/test_interchange.py")),
    Mutation("CSV: weights one row late", "facebank/formats/weights.py",
             'out += [f"{i},{t[i]:.6f}," + ",".join(cells[i]) for i in range(len(w))]',
             'out += [f"{i},{t[i]:.6f}," + ",".join(cells[i - 1]) for i in range(len(w))]',
             ("tests/test_export.py", "tests/test_weights_files.py")),
    Mutation("export_take: every format one frame late", "facebank/export.py",
             "w = _weights(bank, weights)\n    t = np.asarray(times, dtype=np.float64).reshape(-1)",
             "w = np.roll(_weights(bank, weights), 1, axis=0)\n    t = np.asarray(times, dtype=np.float64).reshape(-1)",
             ("tests/test_export.py",)),
    # transfer
    Mutation("transfer: a rigid part (a tooth) never moves", "facebank/transfer/deformation.py",
             "d[part.target] = (ys - ct) @ rot.T + ct + (rot @ cs + tr - cs) - ys + corr.vertex_map[part.target] @ full",
             "d[part.target] = 0.0",
             ("tests/test_transfer.py",)),
    Mutation("transfer: a rigid part keeps the template's deltas", "facebank/transfer/deformation.py",
             "d[part.target] = (ys - ct) @ rot.T + ct + (rot @ cs + tr - cs) - ys + corr.vertex_map[part.target] @ full",
             "d[part.target] = corr.vertex_map[part.target] @ xi",
             ("tests/test_transfer.py",)),
    Mutation("transfer: another topology's rigid parts are not found", "facebank/transfer/deformation.py",
             "out.append(RigidPart(target=tv, template=rigid_labels[best]))", "pass",
             ("tests/test_transfer.py",)),
)


def _files(root: Path) -> list[str]:
    """The repository's tracked and untracked (not ignored) files, relative to ``root``."""
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=root, capture_output=True,
                         check=True).stdout.decode()
    return [f for f in out.split("\0") if f and (root / f).is_file()]


def _copy(src: Path, dest: Path) -> None:
    if dest.exists():
        shutil.rmtree(dest)
    for f in _files(src):
        (dest / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src / f, dest / f)  # mtimes kept: numba's cache of the unchanged modules stays valid


def _apply(dest: Path, m: Mutation) -> None:
    path = dest / m.file
    text = path.read_text()
    n = text.count(m.old)
    if n != 1:
        raise SystemExit(f"mutate: {m.name}: {m.file}: the old text occurs {n} times, expected once: {m.old!r}")
    path.write_text(text.replace(m.old, m.new))


_FAILED = re.compile(r"^(?:FAILED|ERROR) (\S+)")


def _run_tests(dest: Path, tests, timeout: float) -> tuple[list[str], str]:
    """Failed test ids (empty when all passed) and pytest's last line."""
    env = dict(os.environ, PYTHONPATH=str(dest), FACEBANK_SHARED=str(dest / "no-shared-data"),
               PYTHONDONTWRITEBYTECODE="1")
    for k in [k for k in env if k.startswith("FACEBANK_REQUIRE_")]:
        env.pop(k)  # the copy has none of the ignored tools (node_modules, .venv-*): those tests skip
    cmd = [sys.executable, "-m", "pytest", "-q", "-rfE", "-p", "no:cacheprovider", *tests]
    try:
        proc = subprocess.run(cmd, cwd=dest, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return ["<timeout>"], f"timed out after {timeout:g} s"
    lines = proc.stdout.splitlines()
    failed = [mm.group(1) for ln in lines if (mm := _FAILED.match(ln))]
    if proc.returncode not in (0, 1) and not failed:  # collection error, crash, usage error
        failed = [f"<pytest exit {proc.returncode}>"]
    last = next((ln.strip("= ") for ln in reversed(lines) if re.search(r"\d+ (passed|failed|skipped|error)", ln)),
                "all passed" if proc.returncode == 0 else f"pytest exit {proc.returncode}")
    return failed, last


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="+", default=(), help="run the mutations whose name contains one of these")
    ap.add_argument("--list", action="store_true", help="list the mutations and their tests")
    ap.add_argument("--no-baseline", action="store_true", help="skip the run of the unbroken copy")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per pytest run (default 900)")
    ap.add_argument("--repo", default=str(REPO), help="the checkout to break (default this one; another "
                                                        "branch's worktree shows what its tests catch)")
    ap.add_argument("--workdir", default=None, help="where the copy is made (default: a fixed folder in the "
                                                     "system's temporary folder, so numba's cache is reused)")
    args = ap.parse_args(argv)
    todo = [m for m in MUTATIONS if not args.only or any(w.lower() in m.name.lower() for w in args.only)]
    if not todo:
        print(f"mutate: no mutation matches {' '.join(args.only)}", file=sys.stderr)
        return 2
    if args.list:
        for m in todo:
            print(f"{m.name}: {m.file}: {m.old!r} -> {m.new!r}\n    {' '.join(m.tests)}")
        return 0
    repo = Path(args.repo).resolve()
    missing = sorted({t for m in todo for t in m.tests if not (repo / t).is_file()})
    if missing and repo == REPO:
        print(f"mutate: no test file {', '.join(missing)}", file=sys.stderr)
        return 2
    if missing:  # another checkout: its own tests only
        print(f"mutate: {repo} has no {', '.join(missing)}; running the others")
        todo = [Mutation(m.name, m.file, m.old, m.new, tuple(t for t in m.tests if t not in missing)) for m in todo]
        todo = [m for m in todo if m.tests]
    for m in todo:  # every triple applies before anything runs
        text = (repo / m.file).read_text()
        if text.count(m.old) != 1:
            print(f"mutate: {m.name}: {m.file}: the old text occurs {text.count(m.old)} times, expected once",
                  file=sys.stderr)
            return 2
    user = os.environ.get("USER") or str(os.getuid())
    work = Path(args.workdir) if args.workdir else Path(tempfile.gettempdir()) / f"facebank-mutate-{user}"
    dest = work / "repo"
    broken_before: set[str] = set()
    if not args.no_baseline:
        union = sorted({t for m in todo for t in m.tests})
        _copy(repo, dest)
        t0 = time.perf_counter()
        broken, last = _run_tests(dest, union, args.timeout)
        print(f"baseline ({len(union)} test files, {time.perf_counter() - t0:.0f} s): {last}", flush=True)
        if broken:
            print("  failing before any mutation (they count for nothing): " + ", ".join(broken), flush=True)
        broken_before = set(broken)
    rows = []
    for m in todo:
        _copy(repo, dest)
        _apply(dest, m)
        t0 = time.perf_counter()
        failed, last = _run_tests(dest, m.tests, args.timeout)
        caught = [f for f in failed if f not in broken_before]
        rows.append((m, caught, time.perf_counter() - t0))
        print(f"{'caught  ' if caught else 'SURVIVED'} {m.name} ({len(caught)} tests, "
              f"{time.perf_counter() - t0:.0f} s){': ' + caught[0] if caught else ': ' + last}", flush=True)
    shutil.rmtree(dest, ignore_errors=True)
    print()
    print("| mutation | file | tests that fail | by test file | first of them |")
    print("|---|---|---|---|---|")
    for m, caught, _ in rows:
        per = {}
        for c in caught:
            f = Path(c.split("::")[0]).name
            per[f] = per.get(f, 0) + 1
        print(f"| {m.name} | `{m.file}` | {len(caught) if caught else '**none: survived**'} | "
              f"{', '.join(f'{f} {n}' for f, n in per.items())} | {caught[0].split('::', 1)[-1] if caught else ''} |")
    survived = [m.name for m, caught, _ in rows if not caught]
    print(f"\n{len(rows) - len(survived)} of {len(rows)} mutations caught"
          + (f"; survived: {', '.join(survived)}" if survived else ""))
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
