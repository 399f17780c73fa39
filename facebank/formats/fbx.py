"""FBX: the character with its blend shapes and one take, written through Blender (``bpy``).

An export end of the offline path, for Maya, MotionBuilder, Unreal and Unity. Blender's own FBX exporter
writes the file; Blender runs in a subprocess — ``bpy`` is about 1 GB, keeps global state and exists
only for CPython 3.11 — found as (1) this interpreter when it can import ``bpy``, (2) the Python named by
``FACEBANK_BLENDER_PYTHON``, (3) a ``blender`` on PATH (``--background --factory-startup``). The scene
goes to it as a temporary ``.npz`` read by ``facebank/formats/_fbx_blender.py``.

What the file holds (``write_fbx``): one mesh object per part (the face, each accessory bank as a child
of the face, each rigid item with a mesh as an animated child), smooth-shaded, with its UVs, one shape key
per expression (names kept, slider range widened to the take's values), the take's weights keyed on
every whole frame (FBX blend-shape channels, ``DeformPercent`` = 100 x weight), the head pose as the
face object's translation and rotation, the scene rate (``fps / fps_base``) and the take's frame range
as the animation stack's span (``facebank.formats.timing``: resampled, and said so, when the take is not
on whole frames). The file is Y up in centimetres (``UnitScaleFactor`` 1, as Maya and Unreal expect);
its mesh and transforms are the bank's own coordinates converted to centimetres, float32.

For a bank read from a user's avatar (``write_fbx_avatar``) the file is the avatar itself: Blender's
glTF importer reads the avatar GLB with the take appended (``facebank.formats.avatar``) and the same
exporter bakes it, skeleton, skinning and materials included.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from ..bank import Bank
from ..errors import FacebankError
from ..take import unit_scale
from .timing import frame_timing, resample_poses, resample_weights

__all__ = ["write_fbx", "write_fbx_avatar", "blender_command", "BLENDER_ENV", "MISSING"]

#: the environment variable naming a Python that can import bpy
BLENDER_ENV = "FACEBANK_BLENDER_PYTHON"
#: the one-line error when no Blender is found
MISSING = (f"FBX export needs Blender's Python module: pip install 'facebank[fbx]' (CPython 3.11), "
           f"or set {BLENDER_ENV} to a Python that can import bpy, or put blender on PATH")
_SCRIPT = Path(__file__).resolve().with_name("_fbx_blender.py")
# bank axes (Y up, glTF's) -> Blender's (Z up): (x, y, z) -> (x, -z, y); the exporter turns it back
_TO_BLENDER = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
_MAX_NAME = 63  # bytes: Blender's object and shape-key names
_SLIDER = 10.0  # Blender's shape-key value range is -10..10


def blender_command() -> list[str]:
    """The command prefix that runs a Blender Python script (the script path and ``--`` args follow)."""
    if importlib.util.find_spec("bpy") is not None:
        return [sys.executable]
    env = os.environ.get(BLENDER_ENV)
    if env:
        if not (os.path.isfile(env) and os.access(env, os.X_OK)):
            raise FacebankError(f"{BLENDER_ENV}={env}: no such executable; {MISSING}")
        return [env]
    blender = shutil.which("blender")
    if blender:
        return [blender, "--background", "--factory-startup", "--python-exit-code", "1", "--python"]
    raise FacebankError(MISSING)


def _check_name(name: str, where: str) -> str:
    if not name or len(name.encode("utf-8")) > _MAX_NAME:
        raise FacebankError(f"{where}: {name!r}: FBX (Blender) names must be 1 to {_MAX_NAME} bytes")
    return name


def _rigid4(m: np.ndarray, where: str) -> np.ndarray:
    r = m[:, :3, :3]
    err = np.abs(np.einsum("tij,tkj->tik", r, r) - np.eye(3)).max(axis=(1, 2))
    if (err > 1e-3).any() or (np.linalg.det(r) <= 0).any():
        bad = int(np.argmax((err > 1e-3) | (np.linalg.det(r) <= 0)))
        raise FacebankError(f"{where}: frame {bad} is not a rotation + translation")
    return m


def _to_blender_pose(m: np.ndarray, scale: float) -> np.ndarray:
    """Rigid motions (T, 4, 4) in bank axes and units -> Blender axes, centimetres."""
    out = np.tile(np.eye(4), (len(m), 1, 1))
    out[:, :3, :3] = np.einsum("ij,tjk,lk->til", _TO_BLENDER, m[:, :3, :3], _TO_BLENDER)
    out[:, :3, 3] = (m[:, :3, 3] * scale) @ _TO_BLENDER.T
    return out


def write_fbx(path: str | os.PathLike, bank: Bank, weights: np.ndarray, times: np.ndarray, *,
              head_pose: np.ndarray | None = None,
              accessories: Sequence[tuple[str, Bank, np.ndarray]] = (),
              rigid: Sequence[tuple[str, Bank, np.ndarray]] = (),
              name: str = "face", units: str = "cm", timeout: float = 1800.0) -> Path:
    """Write the character and one take as a binary FBX (through Blender, in a subprocess).

    Parameters
    ----------
    path : path ending in .fbx
    bank : Bank
        The face: neutral (V, 3) positions and N expression deltas (N, V, 3), in ``units``, Y up.
    weights : ndarray of shape (T, N)
        Expression weights per frame, in -10..10 (Blender's shape-key range).
    times : ndarray of shape (T,), seconds, strictly increasing
        Keyed on whole frames at the take's rate, or resampled (``facebank.formats.timing``).
    head_pose : ndarray of shape (T, 4, 4), optional
        Rigid motion of the mesh per frame, x_t = R_t x + t_t, ``units``: the face object's animation.
    accessories : sequence of (name, Bank, weights (T, Na))
        Accessory banks (teeth, tongue): child objects of the face with their own shape keys and keys.
    rigid : sequence of (name, Bank, transforms (T, 4, 4))
        Rigid items with their own mesh (a bank without expressions, at rest in the face's coordinates):
        child objects of the face animated by their transforms.
    name : str
        The face object's name (and the scene's).
    units : str
        The bank's units; the file is in centimetres.
    timeout : float
        Seconds Blender may take.

    Returns the path written (through a temporary name, renamed when Blender is done). Raises
    FacebankError naming the ``fbx`` extra when no Blender is found.
    """
    path = Path(path)
    if path.suffix.lower() != ".fbx":
        raise FacebankError(f"{path}: expected a .fbx file name, got {path.suffix or 'no suffix'!r}")
    scale = unit_scale(units, "cm", where=f"{path}: units")
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    timing = frame_timing(t)
    parts = [(name, bank, weights, None, -1)]
    parts += [(an, ab, aw, None, 0) for an, ab, aw in accessories]
    parts += [(rn, rb, None, rt, 0) for rn, rb, rt in rigid]
    seen: set[str] = set()
    meta_objects, arrays = [], {}
    for i, (pn, pb, pw, pt, parent) in enumerate(parts):
        where = "weights" if i == 0 else f"{'accessories' if pt is None else 'rigid'}[{pn!r}]"
        _check_name(pn, f"{path}: object name")
        if pn in seen:
            raise FacebankError(f"{path}: two parts are named {pn!r}; FBX object names must differ")
        seen.add(pn)
        for sn in pb.names:
            _check_name(sn, f"{path}: {pn}: shape")
        if "Basis" in pb.names:
            raise FacebankError(f"{path}: {pn}: an expression named 'Basis' clashes with Blender's basis shape")
        w = np.zeros((len(t), 0)) if pw is None else np.asarray(pw, dtype=np.float64)
        if w.shape != (len(t), pb.n_expressions) or not np.isfinite(w).all():
            raise FacebankError(f"{where}: expected finite weights of shape ({len(t)}, {pb.n_expressions}), "
                                f"got {w.shape}")
        if w.size and np.abs(w).max() > _SLIDER:
            raise FacebankError(f"{where}: a weight of {np.abs(w).max():.4g}; FBX (Blender) shape keys hold "
                                f"-{_SLIDER:g}..{_SLIDER:g}")
        w = resample_weights(t, w, timing)
        pose = head_pose if i == 0 else pt
        if pose is not None:
            pose = _rigid4(np.asarray(pose, dtype=np.float64), "head_pose" if i == 0 else f"{where}.transforms")
            if pose.shape != (len(t), 4, 4) or not np.isfinite(pose).all():
                raise FacebankError(f"{'head_pose' if i == 0 else where}: expected finite ({len(t)}, 4, 4) poses, "
                                    f"got {pose.shape}")
            pose = _to_blender_pose(resample_poses(t, pose, timing), scale)
        lo = np.minimum(np.minimum(pb.lo, 0.0), w.min(axis=0) if len(w) else 0.0)
        hi = np.maximum(np.maximum(pb.hi, 1.0), w.max(axis=0) if len(w) else 1.0)
        slider = np.stack([np.clip(lo, -_SLIDER, _SLIDER), np.clip(hi, -_SLIDER, _SLIDER)], axis=1)
        meta_objects.append({"name": pn, "parent": parent, "shapes": list(pb.names), "slider": slider.tolist()})
        arrays[f"o{i}_points"] = ((pb.neutral.astype(np.float64) * scale) @ _TO_BLENDER.T).astype(np.float32)
        arrays[f"o{i}_sizes"] = np.asarray(pb.face_sizes, dtype=np.int32)
        arrays[f"o{i}_verts"] = np.asarray(pb.face_vertices, dtype=np.int32)
        d = pb.deltas if scale == 1.0 else pb.deltas.astype(np.float64) * scale
        arrays[f"o{i}_deltas"] = (d @ _TO_BLENDER.T.astype(d.dtype)).astype(np.float32)
        arrays[f"o{i}_weights"] = w if pb.n_expressions else np.zeros((0, 0))
        arrays[f"o{i}_pose"] = pose if pose is not None else np.zeros((0, 4, 4))
        if pb.uvs is not None:
            arrays[f"o{i}_uv"] = np.asarray(pb.uvs, dtype=np.float32)
    meta = {"mode": "scene", "scene": f"{name}_take", "fps": timing.fps, "fps_base": timing.fps_base,
            "frame_start": int(timing.frames[0]), "frame_end": int(timing.frames[-1]),
            "scale_length": 0.01, "objects": meta_objects}
    return _run_blender(path, meta, arrays, timeout)


def write_fbx_avatar(path: str | os.PathLike, glb: str | os.PathLike, times: np.ndarray, *, take: str,
                     timeout: float = 1800.0) -> Path:
    """The avatar GLB ``glb`` (a user's avatar with the take appended, ``facebank.formats.avatar``) as FBX.

    Blender imports the GLB with its glTF importer at the take's rate (so time t lands on frame
    t x rate), keeps only the animation named ``take`` (the avatar's own animations are not baked), and
    exports every mesh, armature and empty with the take baked on whole frames: the skeleton, skinning,
    materials and shape keys of the avatar as Blender reads them, Y up, in centimetres as every FBX here.

    times : ndarray of shape (T,), seconds: the take's times, as in the GLB.
    """
    path = Path(path)
    if path.suffix.lower() != ".fbx":
        raise FacebankError(f"{path}: expected a .fbx file name, got {path.suffix or 'no suffix'!r}")
    timing = frame_timing(np.asarray(times, dtype=np.float64).reshape(-1))
    meta = {"mode": "gltf", "gltf": str(Path(glb).resolve()), "take": take, "fps": timing.fps,
            "fps_base": timing.fps_base, "frame_start": int(timing.frames[0]),
            "frame_end": int(timing.frames[-1])}
    return _run_blender(path, meta, {}, timeout)


def _run_blender(path: Path, meta: dict, arrays: dict, timeout: float) -> Path:
    """Run ``_fbx_blender.py`` on ``meta`` + ``arrays`` (through a temporary .npz); the FBX is written to
    a temporary name beside ``path`` and renamed when Blender says it is done. Blender runs in a
    temporary folder, so every path it is given is absolute."""
    cmd = blender_command()
    target = path.absolute()
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.stem}.partial-{os.getpid()}.fbx")
    with tempfile.TemporaryDirectory(prefix="facebank-fbx-") as td:
        npz = Path(td) / "scene.npz"
        np.savez(npz, meta=np.array(json.dumps(meta)), **arrays)
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
        try:
            proc = subprocess.run(cmd + [str(_SCRIPT), "--", str(npz), str(tmp)], capture_output=True,
                                  text=True, timeout=timeout, env=env, cwd=td)
        except subprocess.TimeoutExpired:
            tmp.unlink(missing_ok=True)
            raise FacebankError(f"{path}: Blender did not finish the FBX in {timeout:g} s") from None
        except OSError as exc:
            raise FacebankError(f"{path}: cannot run Blender ({cmd[0]}): {exc.strerror}") from None
    if proc.returncode != 0 or "FBXOK" not in proc.stdout or not tmp.is_file():
        if not tmp.is_dir():
            tmp.unlink(missing_ok=True)
        raise FacebankError(f"{path}: Blender ({cmd[0]}) could not write the FBX (exit {proc.returncode}): "
                            f"{_blender_error(proc.stderr, proc.stdout)[:400]}")
    os.replace(tmp, target)
    return path


#: a Python exception line: ``FileNotFoundError: [Errno 2] ...``, ``bpy.types.X.Error: ...``
_EXCEPTION = re.compile(r"^(?:[A-Za-z_][\w]*\.)*[A-Za-z_]\w*(?:Error|Exception|Exit|Interrupt)(?::\s.*)?$")


def _blender_error(stderr: str, stdout: str = "") -> str:
    """The cause of a failed Blender run, one line: the last exception line of its output (a failing
    operator wraps the script's traceback in ``RuntimeError: Error: Python: Traceback ...``, whose last
    line is the real error), else its last ``Error`` line, else its last line."""
    for text in (stderr, stdout):
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
        hits = [ln for ln in lines if _EXCEPTION.match(ln) and not ln.endswith("Traceback (most recent call last):")]
        if hits:
            return hits[-1]
    lines = [ln.strip() for ln in (stderr + "\n" + stdout).splitlines() if ln.strip()]
    return next((ln for ln in reversed(lines) if "Error" in ln), lines[-1] if lines else "no output")
