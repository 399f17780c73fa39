"""The readers' fuzz table: per reader, cases, accepted, clean errors, other exceptions and silent damage.

Runs the three loops of ``tests/test_fuzz_readers.py`` on each reader: random byte and cell mutations
(``fuzz``; judged only on the exception type), the known damage of ``damage`` and every structure-aware case
of ``structured`` (counts, rates, frame columns, cuts at every record boundary and inside records, removed
chunks, non-finite and negative numbers, long and odd paths, folders); the last two are judged on the value
read too: a read that neither raises nor warns must give the seed's values (or, for a cut at a record end in
a format that counts nothing, its first frames). "silent damage" counts the reads that did not; "allowed"
counts the quiet reads of a case that changed only what the format allows (a negative coordinate, a NaN
gap, a map cut at a line end: TOML counts nothing), not judged.

    python tools/fuzz_table.py [RANDOM_CASES] [--classes] [reader ...]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import test_fuzz_readers as fz  # noqa: E402


def main(argv: list[str]) -> int:
    classes = "--classes" in argv
    args = [a for a in argv if a != "--classes"]
    count = int(args[0]) if args and args[0].isdigit() else 1000
    names = [a for a in args if not a.isdigit()] or sorted(set(fz.READERS) | set(fz.STRUCTURED))
    head = (f"{'reader':9s} {'cases':>7s} {'accepted':>9s} {'(warned)':>9s} {'(allowed)':>10s} {'clean errors':>13s} "
            f"{'other exceptions':>17s} {'silent damage':>14s} {'seconds':>8s}")
    print(head)
    print("-" * len(head))
    total = dict.fromkeys(("cases", "accepted", "warned", "allowed", "clean", "other", "silent"), 0)
    details = []
    for name in names:
        t0 = time.perf_counter()
        row = dict.fromkeys(total, 0)
        with tempfile.TemporaryDirectory() as tmp:
            if name in fz.READERS:
                r = fz.fuzz(name, count, Path(tmp))
                row["cases"] += r["cases"]
                row["accepted"] += r["accepted"]
                row["clean"] += r["clean_errors"]
                row["other"] += r["other"]
        if name in fz.DAMAGE:
            with tempfile.TemporaryDirectory() as tmp:
                r = fz.damage(name, max(count // 10, 20), Path(tmp))
                row["cases"] += r["cases"]
                row["accepted"] += r["warned"] + r["same"] + r["silent"]
                row["warned"] += r["warned"]
                row["clean"] += r["refused"]
                row["other"] += r["other"]
                row["silent"] += r["silent"]
        if name in fz.STRUCTURED:
            with tempfile.TemporaryDirectory() as tmp:
                r = fz.structured(name, Path(tmp))
                for k, src in (("cases", "cases"), ("accepted", "accepted"), ("warned", "warned"), ("allowed", "allowed"),
                               ("clean", "clean_errors"), ("other", "other"), ("silent", "silent")):
                    row[k] += r[src]
                details.append((name, r))
        for k in total:
            total[k] += row[k]
        print(f"{name:9s} {row['cases']:7d} {row['accepted']:9d} {row['warned']:9d} {row['allowed']:10d} "
              f"{row['clean']:13d} {row['other']:17d} {row['silent']:14d} {time.perf_counter() - t0:8.1f}")
    print("-" * len(head))
    print(f"{'all':9s} {total['cases']:7d} {total['accepted']:9d} {total['warned']:9d} {total['allowed']:10d} "
          f"{total['clean']:13d} {total['other']:17d} {total['silent']:14d}")
    print(f"\n{count} random mutations a reader, {max(count // 10, 20)} known-damage cases a reader that has them, "
          "and every structure-aware case")
    if classes:
        print(f"\n{'reader':9s} {'structure-aware class':36s} {'cases':>6s} {'allowed':>8s} {'other':>6s} "
              f"{'silent':>7s}")
        for name, r in details:
            for cls, c in sorted(r["classes"].items()):
                print(f"{name:9s} {cls:36s} {c['cases']:6d} {c['allowed']:8d} {c['other']:6d} {c['silent']:7d}")
    for name, r in details:
        for cls, where in r["examples"][:3]:
            print(f"silent: {name} {cls}: {where}")
        for cls, tb in r["escapes"][:3]:
            print(f"escape: {name} {cls}: {tb.strip().splitlines()[-1]}")
    return 1 if total["other"] or total["silent"] else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
