"""Read speed of a long C3D take: facebank's vectorised reader against ezc3d, in the same process.

Writes a T x K float C3D (default 60,000 frames x 100 markers, a few gaps) with ezc3d into a temporary
folder, reads it back with both readers, checks they agree and prints the median times and the ratio.

    python benchmarks/c3d_read.py [--frames 60000] [--markers 100] [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

try:
    import facebank  # noqa: F401
except ImportError:  # run from a checkout without installing
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _median_time(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60_000)
    ap.add_argument("--markers", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    import ezc3d

    from facebank.formats.c3d import read_c3d, write_c3d
    from facebank.take import Take

    rng = np.random.default_rng(0)
    t, k = args.frames, args.markers
    pos = (rng.standard_normal((t, k, 3)) * 50).astype(np.float32)
    pos[rng.random((t, k)) < 0.01] = np.nan
    take = Take(names=tuple(f"M{i:03d}" for i in range(k)), positions=pos, rate=120.0, units="mm")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "long.c3d"
        t0 = time.perf_counter()
        write_c3d(path, take)
        print(f"wrote {t} x {k} C3D ({path.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t0:.2f} s")

        def ez():
            c = ezc3d.c3d(str(path))
            return c["data"]["points"]

        t_fb, got = _median_time(lambda: read_c3d(path), args.repeat)
        t_ez, ref = _median_time(ez, args.repeat)
        ref_pos = np.asarray(ref)[:3].transpose(2, 1, 0)
        n = min(ref_pos.shape[0], got.n_frames)
        same = np.array_equal(got.positions[:n], ref_pos[:n].astype(np.float32), equal_nan=True)
        print(f"frames read: facebank {got.n_frames}, ezc3d {ref_pos.shape[0]}; same values: {same}")
        print(f"{'reader':<12}{'median s':>10}")
        print(f"{'ezc3d':<12}{t_ez:>10.3f}")
        print(f"{'facebank':<12}{t_fb:>10.3f}")
        print(f"ratio ezc3d / facebank: {t_ez / t_fb:.1f}x")


if __name__ == "__main__":
    main()
