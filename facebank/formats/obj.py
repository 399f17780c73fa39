"""Wavefront OBJ: read meshes, write meshes, and load a folder of OBJs as an expression bank.

The reader is vectorised (line filtering in Python, number parsing in NumPy) because a bank such as
ICT-FaceKit is 58 files and 148 MB of text; ``load_bank`` also keeps a binary cache keyed by the
source files' names and contents (a CRC-32 of each file, ~50 ms for ICT-FaceKit: a copy that keeps the
modification time, ``cp -p``, cannot serve old geometry), so a second load reads one ``.npz``. A cache
that does not load back is rebuilt. ``load_bank`` also reads a ``.glb``/``.gltf``/``.vrm`` file. Anything
in the folder named like an expression (``x.obj``) that is not a file is refused, not skipped.
"""

from __future__ import annotations

import hashlib
import os
import re
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..bank import Bank
from ..errors import FacebankError

__all__ = ["ObjMesh", "read_obj", "write_obj", "load_bank", "default_cache_dir"]

_CACHE_VERSION = 2
_SLASH_TAIL = re.compile(rb"/\S*")


@dataclass(frozen=True, eq=False)
class ObjMesh:
    """A polygon mesh read from OBJ.

    vertices : (V, 3) float64 positions; face_sizes : (F,) int32; face_vertices : (sum sizes,) int32
    (0-based); uvs : (V, 2) float32 per-vertex texture coordinates (first corner wins) or None.
    """

    vertices: np.ndarray
    face_sizes: np.ndarray
    face_vertices: np.ndarray
    uvs: np.ndarray | None = None


_WS = np.zeros(256, bool)
_WS[[9, 10, 11, 12, 13, 32]] = True
_COMMENT = re.compile(rb"#[^\n]*")
#: numbers a line may hold: v x y z [w] or x y z r g b [a]; vt u v [w]
_VERTEX_WIDTHS = (3, 4, 6, 7)
_UV_WIDTHS = (2, 3)


def _numbers(lines: list[bytes], tag: bytes, width: int, path: Path, what: str,
             allowed: tuple[int, ...] = _VERTEX_WIDTHS) -> np.ndarray:
    """Parse ``tag x y z ...`` lines into an (L, width) float64 array (the first ``width`` numbers of
    each). Every line must hold one of the ``allowed`` counts of numbers, so a short line can never
    borrow numbers from its neighbour."""
    if not lines:
        return np.zeros((0, width))
    n = len(lines)
    blob = b"\n".join(lines)
    if b"#" in blob:  # trailing comments
        blob = _COMMENT.sub(b"", blob)
    a = np.frombuffer(blob, np.uint8)
    ws = _WS[a]
    starts = ~ws
    starts[1:] &= ws[:-1]
    # tokens per line: token starts between consecutive newlines
    bounds = np.concatenate([[0], np.flatnonzero(a == 10), [len(a)]])
    counts = np.diff(np.searchsorted(np.flatnonzero(starts), bounds))
    bad = ~np.isin(counts, allowed)
    if bad.any():
        i = int(np.argmax(bad))
        raise FacebankError(
            f"{path}: {what} {i + 1} ({_show(tag, lines[i])!r}) has {int(counts[i])} "
            f"numbers, expected {' or '.join(map(str, allowed))}")
    try:
        vals = np.fromstring(blob, sep=" ")  # C-speed parsing
    except ValueError:  # numpy 2 refuses a non-numeric token; find it for the message
        vals = None
    if vals is None or vals.size != int(counts.sum()):
        for i, line in enumerate(lines):
            for tok in _COMMENT.sub(b"", line).split():
                try:
                    float(tok)
                except ValueError:
                    raise FacebankError(
                        f"{path}: {what} {i + 1} ({_show(tag, line)!r}): "
                        f"{tok[:20].decode(errors='replace')!r} is not a number") from None
        raise FacebankError(f"{path}: {what} lines could not be parsed as numbers")
    if (counts == counts[0]).all():
        arr = vals.reshape(n, -1)[:, :width]
    else:
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        arr = vals[first[:, None] + np.arange(width)]
    nonfinite = ~np.isfinite(arr).all(axis=1)
    if nonfinite.any():
        i = int(np.nonzero(nonfinite)[0][0])
        raise FacebankError(f"{path}: {what} {i + 1} is not finite ({_show(tag, lines[i])!r})")
    return arr


def _show(tag: bytes, body: bytes) -> str:
    return (tag + b" " + body[:60]).decode(errors="replace")


def _faces(flines: list[bytes], n_vertices: int, path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Face lines -> sizes, 0-based vertex indices and (if present) 0-based texture indices."""
    if not flines:
        raise FacebankError(f"{path}: no faces ('f' lines); a bank needs the mesh topology")
    bodies = flines
    if any(b"#" in b for b in bodies):
        bodies = [_COMMENT.sub(b"", b) for b in bodies]
    toks = [b.split() for b in bodies]
    sizes = np.fromiter((len(t) for t in toks), dtype=np.int32, count=len(toks))
    if sizes.min() < 3:
        i = int(np.argmin(sizes))
        raise FacebankError(f"{path}: face {i + 1} has {sizes[i]} corners, expected at least 3")
    blob = b" ".join(bodies)
    try:
        fv = np.array(_SLASH_TAIL.sub(b"", blob).split(), dtype=np.int64)
    except (ValueError, OverflowError):
        raise FacebankError(f"{path}: a face has a vertex index that is not an integer in 1..{n_vertices}") from None
    if fv.size != sizes.sum():
        raise FacebankError(f"{path}: face lines could not be parsed")
    fv = np.where(fv < 0, fv + n_vertices, fv - 1)  # OBJ is 1-based; negative = relative
    if fv.min() < 0 or fv.max() >= n_vertices:
        bad = int(np.nonzero((fv < 0) | (fv >= n_vertices))[0][0])
        face = int(np.searchsorted(np.cumsum(sizes), bad, side="right"))
        raise FacebankError(f"{path}: face {face + 1} refers to a vertex outside 1..{n_vertices}")
    ft = None
    first = toks[0][0]
    if first.count(b"/") >= 1 and first.split(b"/")[1]:
        try:
            ft = np.array([t.split(b"/")[1] for t in blob.split()], dtype=np.int64) - 1
        except (ValueError, IndexError, OverflowError):
            ft = None
    return sizes, fv.astype(np.int32), ft


def _split(data: bytes) -> tuple[list[bytes], list[bytes], list[bytes]]:
    """Bodies of the ``v``, ``f`` and ``vt`` lines (the text after the keyword and its space or tab;
    indented lines too)."""
    if b"\r" in data:
        data = data.replace(b"\r", b"")
    lines = data.split(b"\n")
    if b"\n " in data or b"\n\t" in data or data[:1] in (b" ", b"\t"):
        lines = [l.lstrip(b" \t") for l in lines]
    if b"\t" in data:  # keywords followed by a tab (rare): one spelling for the comparisons below
        lines = [l[:1] + b" " + l[2:] if l[1:2] == b"\t" else
                 (l[:2] + b" " + l[3:] if l[:3] == b"vt\t" else l) for l in lines]
    # a keyword alone ("f" at the end of a cut file) is a record with nothing in it: kept, so that its
    # count of numbers is checked, not skipped as an unknown line
    v = [l[2:] for l in lines if l[:2] == b"v " or l.rstrip() == b"v"]
    f = [l[2:] for l in lines if l[:2] == b"f " or l.rstrip() == b"f"]
    vt = [l[3:] for l in lines if l[:3] == b"vt " or l.rstrip() == b"vt"]
    return v, f, vt


def read_obj(path: str | os.PathLike, *, need_faces: bool = True) -> ObjMesh:
    """Read an OBJ mesh (positions, polygons, per-vertex UVs when present).

    Raises FacebankError naming the file and the line kind on malformed input.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FacebankError(f"{path}: cannot read ({exc.strerror})") from None
    vlines, flines, vtlines = _split(data)
    if not vlines:
        raise FacebankError(f"{path}: no vertices ('v' lines); is this an OBJ file?")
    verts = _numbers(vlines, b"v", 3, path, "vertex")
    if not need_faces and not flines:
        return ObjMesh(verts, np.zeros(0, np.int32), np.zeros(0, np.int32))
    sizes, fv, ft = _faces(flines, len(verts), path)
    uvs = None
    if vtlines and ft is not None and ft.size == fv.size:
        vt = _numbers(vtlines, b"vt", 2, path, "texture coordinate", _UV_WIDTHS)
        if ft.min() >= 0 and ft.max() < len(vt):
            uvs = np.zeros((len(verts), 2), np.float32)
            uvs[fv[::-1]] = vt[ft[::-1]]  # reversed so the first corner of each vertex wins
    return ObjMesh(verts, sizes, fv, uvs)


def write_obj(path: str | os.PathLike, positions: np.ndarray, face_sizes: np.ndarray,
              face_vertices: np.ndarray, *, precision: int = 6) -> Path:
    """Write positions (V, 3) and CSR polygons as an OBJ file; returns the path."""
    path = Path(path)
    pos = np.asarray(positions, dtype=np.float64)
    fmt = f"%.{precision}f"
    buf = []
    vals = np.char.mod(fmt, pos)  # vectorised formatting
    buf.append("\n".join("v " + " ".join(r) for r in vals.tolist()))
    idx = (np.asarray(face_vertices, dtype=np.int64) + 1).astype(str)
    ends = np.cumsum(face_sizes)
    starts = ends - np.asarray(face_sizes)
    lst = idx.tolist()
    buf.append("\n".join("f " + " ".join(lst[s:e]) for s, e in zip(starts.tolist(), ends.tolist())))
    path.write_text("# written by facebank\n" + "\n".join(buf) + "\n")
    return path


def default_cache_dir() -> Path:
    """``$FACEBANK_CACHE``, else ``~/.cache/facebank``."""
    env = os.environ.get("FACEBANK_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "facebank"


def _bank_files(folder: Path, neutral: str) -> tuple[Path, list[Path]]:
    if not folder.is_dir():
        raise FacebankError(f"{folder}: not a folder of OBJ files")
    named = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".obj")
    odd = next((p for p in named if not p.is_file()), None)
    if odd is not None:  # skipped, the bank would silently lack that expression
        raise FacebankError(f"{odd}: named like an expression but {'a folder' if odd.is_dir() else 'not a file'}, "
                            f"expected an OBJ file (rename or move it out of {folder})")
    objs = named
    if not objs:
        raise FacebankError(f"{folder}: no .obj files found")
    neutral_path = next((p for p in objs if p.stem == neutral), None)
    if neutral_path is None:
        stems = ", ".join(p.stem for p in objs[:6])
        raise FacebankError(
            f"{folder}: no neutral mesh {neutral}.obj (choose it with --neutral NAME; found {stems}...)")
    return neutral_path, [p for p in objs if p is not neutral_path]


def _cache_key(files: list[Path], neutral: str) -> str:
    """Names and contents of the source files: a CRC-32 of each (reading 148 MB costs ~50 ms, far below
    a parse), so an edited file is never served from an old cache whatever its mtime says."""
    h = hashlib.sha1(f"{_CACHE_VERSION}|{neutral}".encode())
    for p in files:
        try:
            data = p.read_bytes()
        except OSError as exc:
            raise FacebankError(f"{p}: cannot read ({exc.strerror})") from None
        h.update(f"|{p.name}:{len(data)}:{zlib.crc32(data):08x}".encode())
    return h.hexdigest()[:20]


def _read_cache(cache_file: Path, source: str) -> Bank | None:
    """The cached bank, or None when the cache is missing or does not load back whole."""
    if not cache_file.exists():
        return None
    try:
        with np.load(cache_file, allow_pickle=False) as z:
            return Bank(names=tuple(z["names"].tolist()), neutral=z["neutral"], deltas=z["deltas"],
                        face_sizes=z["face_sizes"], face_vertices=z["face_vertices"],
                        uvs=z["uvs"] if z["uvs"].size else None, source=source)
    except Exception:  # noqa: BLE001 - any damage (zip, npy header, shapes) means: rebuild it
        return None


def load_bank(folder: str | os.PathLike, *, neutral: str = "neutral",
              cache_dir: str | os.PathLike | None = None, use_cache: bool = True,
              mesh: str | int | Sequence[str] | None = None, units: str = "cm") -> Bank:
    """Load a folder of OBJ files as a bank: one expression per file, named after the file.

    Parameters
    ----------
    folder : path
        Folder holding ``<neutral>.obj`` and one OBJ per expression, all with the neutral's topology.
        A ``.glb``, ``.gltf`` or ``.vrm`` file is read by ``facebank.formats.gltf.read_bank_gltf``
        (with ``mesh`` and ``units``).
    neutral : str
        Stem of the neutral mesh (``generic_neutral_mesh`` for ICT-FaceKit).
    cache_dir : path, optional
        Where the binary cache lives (default ``default_cache_dir()``); it is keyed on the source files'
        names and contents and rebuilt whenever it does not load back.
    mesh : str, int or sequence of str, optional
        glTF only: the mesh (or meshes, or nodes) to read; default every mesh with morph targets.
    units : str
        glTF only: units of the returned bank (glTF is metres).

    Raises FacebankError naming the file and the first mismatch when an expression's topology differs.
    """
    folder = Path(folder)
    if folder.suffix.lower() in (".glb", ".gltf", ".vrm") and not folder.is_dir():
        from .gltf import read_bank_gltf

        return read_bank_gltf(folder, units=units, mesh=mesh)
    if mesh is not None:
        raise FacebankError(f"{folder}: mesh={mesh!r} selects a mesh of a glTF file; a folder of OBJs "
                            "has one mesh")
    neutral_path, expr_paths = _bank_files(folder, neutral)
    all_files = [neutral_path, *expr_paths]
    cache_file = None
    if use_cache:
        cache_file = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        cache_file = cache_file / f"bank-{_cache_key(all_files, neutral)}.npz"
        cached = _read_cache(cache_file, str(folder))
        if cached is not None:
            return cached
    bank = _load_bank_text(folder, neutral_path, expr_paths)
    if cache_file is not None:
        tmp = cache_file.with_name(f"{cache_file.stem}.{os.getpid()}.tmp.npz")
        try:
            cache_file.parent.mkdir(parents=True, exist_ok=True)
            np.savez(tmp, names=np.array(bank.names), neutral=bank.neutral, deltas=bank.deltas,
                     face_sizes=bank.face_sizes, face_vertices=bank.face_vertices,
                     uvs=bank.uvs if bank.uvs is not None else np.zeros((0, 2), np.float32))
            os.replace(tmp, cache_file)
        except OSError:
            tmp.unlink(missing_ok=True)  # a read-only cache location only costs speed
    return bank


def _load_bank_text(folder: Path, neutral_path: Path, expr_paths: list[Path]) -> Bank:
    base = read_obj(neutral_path)
    v = len(base.vertices)
    neutral_faces = None
    deltas = np.empty((len(expr_paths), v, 3), np.float32)
    for i, p in enumerate(expr_paths):
        try:
            data = p.read_bytes()
        except OSError as exc:
            raise FacebankError(f"{p}: cannot read ({exc.strerror})") from None
        vlines, flines, _ = _split(data)
        verts = _numbers(vlines, b"v", 3, p, "vertex")
        if len(verts) != v:
            raise FacebankError(f"{p}: {len(verts)} vertices, the neutral {neutral_path.name} has {v}")
        if neutral_faces is None:
            neutral_faces = b"\n".join(_split(neutral_path.read_bytes())[1])
        if flines and b"\n".join(flines) != neutral_faces:
            _check_same_faces(p, flines, v, base, neutral_path)
        deltas[i] = verts - base.vertices
    return Bank(names=tuple(p.stem for p in expr_paths), neutral=base.vertices, deltas=deltas,
                face_sizes=base.face_sizes, face_vertices=base.face_vertices, uvs=base.uvs,
                source=str(folder))


def _check_same_faces(p: Path, flines: list[bytes], v: int, base: ObjMesh, neutral_path: Path) -> None:
    sizes, fv, _ = _faces(flines, v, p)
    if len(sizes) != len(base.face_sizes):
        raise FacebankError(f"{p}: {len(sizes)} faces, the neutral {neutral_path.name} has {len(base.face_sizes)}")
    if not np.array_equal(sizes, base.face_sizes) or not np.array_equal(fv, base.face_vertices):
        ends = np.cumsum(sizes)
        diff = np.nonzero(fv != base.face_vertices)[0] if np.array_equal(sizes, base.face_sizes) else \
            np.nonzero(sizes != base.face_sizes)[0]
        first = int(diff[0])
        face = int(np.searchsorted(ends, first, side="right")) if np.array_equal(sizes, base.face_sizes) else first
        raise FacebankError(f"{p}: face {face + 1} differs from the neutral {neutral_path.name} "
                            f"(expected the same topology)")


def read_obj_materials(path: str | os.PathLike) -> tuple[tuple[str, ...], np.ndarray]:
    """The material of each polygon of an OBJ (its ``usemtl`` groups), in the file's face order.

    Returns ``names`` (M,), the materials in order of first use ("" for faces before any ``usemtl``),
    and ``face_material`` (F,) int32 indexing them. A file without ``usemtl`` gives one name, "".
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FacebankError(f"{path}: cannot read ({exc.strerror})") from None
    names: dict[str, int] = {}
    current = -1
    counts: list[tuple[int, int]] = []  # runs of (material, faces)
    n = 0
    for line in data.replace(b"\r", b"").split(b"\n"):
        line = line.lstrip(b" \t")
        if line[:2] in (b"f ", b"f\t"):
            n += 1
        elif line[:7] in (b"usemtl ", b"usemtl\t"):
            counts.append((current, n))
            name = line[7:].strip().decode(errors="replace")
            current = names.setdefault(name, len(names))
            n = 0
    counts.append((current, n))
    if any(m < 0 and c for m, c in counts):
        names = {"": -1, **names}
    order = {m: i for i, m in enumerate(names.values())}
    runs = [(order[m], c) for m, c in counts if c]
    face_material = np.repeat(np.array([m for m, _ in runs], np.int32), [c for _, c in runs]) if runs \
        else np.zeros(0, np.int32)
    return tuple(names) if names else ("",), face_material
