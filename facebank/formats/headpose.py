"""Head motion as CSV: ``head.csv`` beside a weights file, so edited weights re-export with the head.

```
frame,time,r00,r01,r02,r10,r11,r12,r20,r21,r22,tx,ty,tz
0,0.000000,1,0,0,0,1,0,0,0,1,0,0,0
```
Each row is the mesh's rigid motion at that frame, x_t = R x + t on the model's positions, model units
(``facebank.export.model_head_pose``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import FacebankError

__all__ = ["write_head_csv", "read_head_csv", "HEADER"]

HEADER = "frame,time,r00,r01,r02,r10,r11,r12,r20,r21,r22,tx,ty,tz"


def write_head_csv(path: str | os.PathLike, times: np.ndarray, poses: np.ndarray) -> Path:
    """Write poses (T, 4, 4) at times (T,) seconds; returns the path (written whole, then renamed)."""
    path = Path(path)
    p = np.asarray(poses, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    if p.shape != (len(t), 4, 4) or not np.isfinite(p).all():
        raise FacebankError(f"{path}: head poses must be {len(t)} finite 4x4 matrices, got shape {p.shape}")
    cols = np.concatenate([p[:, :3, :3].reshape(len(t), 9), p[:, :3, 3]], axis=1)
    rows = [f"{i},{ti:.6f}," + ",".join(f"{v:.9g}" for v in c) for i, (ti, c) in enumerate(zip(t, cols))]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(HEADER + "\n" + "\n".join(rows) + "\n")
    os.replace(tmp, path)
    return path


def read_head_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read ``head.csv``: (times (T,), poses (T, 4, 4)); a damaged file is an error naming the row."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise FacebankError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise FacebankError(f"{path}: not a UTF-8 text file") from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines or lines[0].strip() != HEADER:
        raise FacebankError(f"{path}: header: expected {HEADER!r}")
    vals = []
    for i, ln in enumerate(lines[1:], start=2):
        parts = ln.split(",")
        if len(parts) != 14:
            raise FacebankError(f"{path}: line {i}: expected 14 values, found {len(parts)}")
        try:
            row = [float(x) for x in parts[1:]]
        except ValueError:
            raise FacebankError(f"{path}: line {i}: expected numbers, got {ln[:60]!r}") from None
        if not np.isfinite(row).all():
            raise FacebankError(f"{path}: line {i}: values must be finite")
        vals.append(row)
    if not vals:
        raise FacebankError(f"{path}: no poses")
    a = np.asarray(vals)
    t = a[:, 0]
    if len(t) > 1 and not np.all(np.diff(t) > 0):
        raise FacebankError(f"{path}: times must increase")
    poses = np.tile(np.eye(4), (len(a), 1, 1))
    poses[:, :3, :3] = a[:, 1:10].reshape(-1, 3, 3)
    poses[:, :3, 3] = a[:, 10:13]
    return t, poses
