"""glTF 2.0 / GLB: a character with its morph targets and a take as animation, and banks read back.

The export end of the offline path: the bank becomes one mesh whose morph targets are the expression
deltas (names in ``mesh.extras.targetNames``, the convention Blender, three.js and Babylon read), the
solved weights become one ``weights`` animation channel and the stabilised head pose a rotation +
translation animation of the same node; the animation's ``extras.facebank`` gives the take's ``fps`` and
``frames`` (an importer sets its scene rate and range from them, so keys land on whole frames). glTF is in metres: positions are converted from the bank's
units once, here. Everything is stored as float32, as glTF requires.

The read end (``read_bank_gltf``) takes avatars from other tools as banks: every mesh with morph targets
that shares target names with the main one (face, teeth, eyes), placed by its node transforms (and a
skinned mesh by its skin's rest pose), ``KHR_mesh_quantization`` decoded, VRM expressions as the
expressions. It checks every JSON field and count against the bytes present before allocating, so a
damaged file is one FacebankError naming the field.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import os
import struct
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import pygltflib as g

from ..bank import Bank
from ..errors import FacebankError
from ..take import unit_scale

__all__ = ["write_gltf", "read_bank_gltf"]

_FLOAT, _U16, _U32 = 5126, 5123, 5125
_ARRAY, _ELEMENTS = 34962, 34963
_DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


class _Blob:
    """Collects binary chunks into one buffer and the bufferViews / accessors that describe them."""

    def __init__(self, doc: g.GLTF2):
        self.doc = doc
        self.parts: list[bytes] = []
        self.size = 0

    def view(self, arr: np.ndarray, target: int | None = None) -> int:
        data = np.ascontiguousarray(arr).tobytes()
        pad = (-self.size) % 4  # every accessor here has 4-byte components at most
        if pad:
            self.parts.append(b"\0" * pad)
            self.size += pad
        self.doc.bufferViews.append(g.BufferView(buffer=0, byteOffset=self.size, byteLength=len(data),
                                                 target=target))
        self.parts.append(data)
        self.size += len(data)
        return len(self.doc.bufferViews) - 1

    def accessor(self, arr: np.ndarray, kind: str, *, target: int | None = None, minmax: bool = False,
                 name: str | None = None) -> int:
        arr = np.ascontiguousarray(arr)
        ctype = {np.float32: _FLOAT, np.uint16: _U16, np.uint32: _U32}[arr.dtype.type]
        count = arr.shape[0] if kind != "SCALAR" else arr.size
        acc = g.Accessor(bufferView=self.view(arr, target), componentType=ctype, count=int(count),
                         type=kind, name=name)
        if minmax:
            flat = arr.reshape(count, -1)
            acc.min, acc.max = flat.min(axis=0).tolist(), flat.max(axis=0).tolist()
        else:
            acc.min = acc.max = None
        self.doc.accessors.append(acc)
        return len(self.doc.accessors) - 1

    def sparse_vec3(self, arr: np.ndarray, name: str | None = None, moving: np.ndarray | None = None) -> int:
        """A VEC3 float accessor of ``arr`` (V, 3) stored as its non-zero rows on implicit zeros."""
        v = arr.shape[0]
        rows = np.flatnonzero(np.any(arr != 0, axis=1) if moving is None else moving)
        if len(rows) == 0:
            rows = np.zeros(1, np.int64)  # sparse count must be >= 1: one explicit zero
        itype = np.uint16 if v < 65535 else np.uint32
        vals = np.ascontiguousarray(arr[rows], dtype=np.float32)
        full_min = vals.min(axis=0)
        full_max = vals.max(axis=0)
        if len(rows) < v:  # the implicit zeros count towards min/max
            full_min = np.minimum(full_min, 0)
            full_max = np.maximum(full_max, 0)
        sparse = g.Sparse(count=int(len(rows)),
                          indices=g.AccessorSparseIndices(bufferView=self.view(rows.astype(itype)),
                                                          componentType=_U16 if itype is np.uint16 else _U32),
                          values=g.AccessorSparseValues(bufferView=self.view(vals)))
        acc = g.Accessor(bufferView=None, componentType=_FLOAT, count=int(v), type="VEC3", sparse=sparse,
                         min=full_min.astype(np.float32).tolist(), max=full_max.astype(np.float32).tolist(),
                         name=name)
        acc.byteOffset = None
        self.doc.accessors.append(acc)
        return len(self.doc.accessors) - 1

    def bytes(self) -> bytes:
        pad = (-self.size) % 4
        return b"".join(self.parts) + b"\0" * pad


def _vertex_normals(pos: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3), float32; (0, 0, 1) where a vertex touches no face."""
    p = pos.astype(np.float64)
    fn = np.cross(p[tris[:, 1]] - p[tris[:, 0]], p[tris[:, 2]] - p[tris[:, 0]])
    idx = tris.T.reshape(-1)  # bincount is ~10x faster than np.add.at here
    n = np.stack([np.bincount(idx, np.tile(fn[:, k], 3), minlength=len(p)) for k in range(3)], axis=1)
    length = np.linalg.norm(n, axis=1)
    bad = length < 1e-20
    n[bad] = (0.0, 0.0, 1.0)
    length[bad] = 1.0
    return (n / length[:, None]).astype(np.float32)


def _rle(sizes: np.ndarray) -> list[list[int]]:
    """Run-length code of face sizes: [[size, count], ...]."""
    if len(sizes) == 0:
        return []
    edges = np.flatnonzero(np.diff(sizes)) + 1
    starts = np.concatenate([[0], edges])
    counts = np.diff(np.concatenate([starts, [len(sizes)]]))
    return [[int(sizes[s]), int(c)] for s, c in zip(starts, counts)]


def _accessory_list(accessories: Iterable[Any]) -> list[tuple[str, Bank, np.ndarray | None]]:
    out = []
    for i, a in enumerate(accessories):
        if isinstance(a, tuple):
            name, bank, w = (a + (None,))[:3] if len(a) in (2, 3) else (None, None, None)
        else:
            name, bank, w = getattr(a, "name", None), getattr(a, "bank", None), getattr(a, "weights", None)
        if not isinstance(bank, Bank):
            raise FacebankError(f"accessories[{i}]: expected (name, Bank[, weights]) or an object with "
                                f".name and .bank, got {type(a).__name__}")
        out.append((str(name or f"accessory{i}"), bank, w))
    return out


def _check_weights(w, n: int, t: int | None, where: str) -> np.ndarray:
    arr = np.asarray(w, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != n or (t is not None and arr.shape[0] != t):
        exp = f"({t if t is not None else 'T'}, {n})"
        raise FacebankError(f"{where}: expected shape {exp}, got {np.shape(w)}")
    if not np.isfinite(arr).all():
        raise FacebankError(f"{where}: contains NaN or infinite values")
    return arr.astype(np.float32)


def _pose_trs(pose: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Rigid 4x4 poses (T, 4, 4) -> unit quaternions (T, 4) xyzw, sign-continuous, and translations (T, 3)."""
    from scipy.spatial.transform import Rotation

    r = pose[:, :3, :3]
    err = np.abs(np.einsum("tij,tkj->tik", r, r) - np.eye(3)).max(axis=(1, 2))
    if (err > 1e-3).any() or (np.linalg.det(r) <= 0).any():
        bad = int(np.argmax((err > 1e-3) | (np.linalg.det(r) <= 0)))
        raise FacebankError(f"head_pose: frame {bad} is not a rotation + translation "
                            f"(|R R^T - I| = {err[bad]:.3g}, det {np.linalg.det(r[bad]):.3g})")
    q = Rotation.from_matrix(r).as_quat()  # x, y, z, w
    # keep consecutive quaternions in one hemisphere so LINEAR (slerp) takes the short way
    flip = np.cumsum(np.concatenate([[0], (np.einsum("ti,ti->t", q[1:], q[:-1]) < 0).astype(int)])) % 2
    q[flip == 1] *= -1
    q = q.astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q, (pose[:, :3, 3] * scale).astype(np.float32)


def _mesh(doc: g.GLTF2, blob: _Blob, bank: Bank, name: str, scale: float, *, normals: bool,
          target_normals: bool, sparse: bool | None, material: int | None) -> int:
    pos = (bank.neutral.astype(np.float64) * scale).astype(np.float32)
    v = pos.shape[0]
    tris = bank.triangles
    itype = np.uint16 if v < 65535 else np.uint32  # 65535 is the uint16 primitive-restart value
    attrs = g.Attributes(POSITION=blob.accessor(pos, "VEC3", target=_ARRAY, minmax=True))
    base_n = None
    if normals:
        base_n = _vertex_normals(pos, tris)
        attrs.NORMAL = blob.accessor(base_n, "VEC3", target=_ARRAY)
    if bank.uvs is not None:
        uv = bank.uvs.copy()
        uv[:, 1] = 1.0 - uv[:, 1]  # OBJ puts v = 0 at the bottom, glTF at the top
        attrs.TEXCOORD_0 = blob.accessor(uv, "VEC2", target=_ARRAY)
    targets = []
    deltas = bank.deltas
    for i, tname in enumerate(bank.names):
        d = (deltas[i].astype(np.float64) * scale).astype(np.float32) if scale != 1.0 else deltas[i]
        moving = np.any(d != 0, axis=1)
        nnz = int(np.count_nonzero(moving))
        # sparse pays when the index (2-4 bytes) + value (12) of the moving rows beat 12 bytes a vertex
        use_sparse = sparse if sparse is not None else nnz * (12 + itype().itemsize) < 12 * v
        t = g.Attributes()
        t.POSITION = (blob.sparse_vec3(d, name=tname, moving=moving) if use_sparse
                      else blob.accessor(d, "VEC3", target=_ARRAY, minmax=True, name=tname))
        if normals and target_normals:
            dn = _vertex_normals(pos + d, tris) - base_n
            dn[np.abs(dn) < 1e-6] = 0
            t.NORMAL = (blob.sparse_vec3(dn) if use_sparse
                        else blob.accessor(dn, "VEC3", target=_ARRAY, minmax=True))
        targets.append(t)
    prim = g.Primitive(attributes=attrs, indices=blob.accessor(tris.astype(itype).reshape(-1), "SCALAR",
                                                               target=_ELEMENTS),
                       mode=4, targets=targets or None, material=material)
    extras: dict[str, Any] = {"targetNames": list(bank.names)}
    fb: dict[str, Any] = {}
    if (bank.face_sizes != 3).any():
        fb["faceSizes"] = _rle(bank.face_sizes)  # lets read_bank_gltf give back the original polygons
    for key, arr, default in (("lo", bank.lo, 0.0), ("hi", bank.hi, 1.0), ("rest", bank.rest, 0.0)):
        if (arr != default).any():
            fb[key] = arr.tolist()
    if fb:
        extras["facebank"] = fb
    doc.meshes.append(g.Mesh(name=name, primitives=[prim], extras=extras,
                             weights=[0.0] * len(bank.names) if bank.names else None))
    return len(doc.meshes) - 1


def write_gltf(path: str | os.PathLike, bank: Bank, *, weights: np.ndarray | None = None,
               times: np.ndarray | None = None, head_pose: np.ndarray | None = None, name: str = "face",
               accessories: Sequence[Any] = (), rigid: Sequence[tuple[str, Bank, np.ndarray]] = (),
               units: str = "cm", normals: bool = True,
               target_normals: bool = False, sparse: bool | None = None) -> Path:
    """Write a bank (and optionally a take's animation) as ``.glb`` (binary) or ``.gltf`` + ``.bin``.

    Parameters
    ----------
    path : path ending in .glb or .gltf
    bank : Bank
        The character: neutral (V, 3) and N expression deltas (N, V, 3), in ``units``.
    weights : ndarray of shape (T, N) or (N,), optional
        Expression weights per frame; (N,) or T = 1 without ``times`` sets the mesh's static weights.
        Otherwise one ``weights`` animation channel, LINEAR, sampled at ``times``.
    times : ndarray of shape (T,), seconds, strictly increasing
    head_pose : ndarray of shape (T, 4, 4), optional
        Rigid motion of the mesh per frame, in ``units``: x_t = R_t x + t_t on the bank's positions.
        Written as rotation + translation channels of the face node. A pose measured by stabilisation
        is about the tracker's origin: convert it with ``facebank.export.model_head_pose`` first.
    name : str
        Node and mesh name.
    accessories : sequence of (name, Bank[, weights (T, Na)]) or objects with ``.name``, ``.bank``,
        ``.weights``
        Extra meshes (eyes, teeth, tongue) written as children of the face node, so they follow the head;
        each with its own morph targets and weights channel.
    rigid : sequence of (name, Bank, transforms (T, 4, 4))
        Rigid items with a mesh of their own (glasses): the mesh at rest in the face's coordinates (a
        bank without expressions) and its rigid motion per frame (``RigOutput.transforms``), written as
        child nodes of the face with rotation + translation channels.
    units : str
        Units of the bank's positions ("cm" for ICT-FaceKit); glTF is metres.
    normals : bool
        Write area-weighted vertex normals of the neutral (viewers otherwise shade flat).
    target_normals : bool
        Also write per-target normal deltas (correct shading of deformed shapes; slower, larger).
    sparse : bool or None
        Store morph targets as sparse accessors (only the vertices that move); None decides per target
        by size.

    Returns the path written. The file passes the Khronos glTF-Validator with no errors
    (``tests/test_gltf.py``).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in (".glb", ".gltf"):
        raise FacebankError(f"{path}: expected a .glb or .gltf file name, got {path.suffix or 'no suffix'!r}")
    scale = unit_scale(units, "m", where=f"{path}: units")
    accs = _accessory_list(accessories)
    n = bank.n_expressions

    t_count = None
    animated = False
    w = None
    if weights is not None:
        w = _check_weights(weights, n, None, "weights")
        animated = not (w.shape[0] == 1 and times is None)
        t_count = w.shape[0]
    pose = None
    if head_pose is not None:
        pose = np.asarray(head_pose, dtype=np.float64)
        if pose.ndim != 3 or pose.shape[1:] != (4, 4) or (t_count is not None and pose.shape[0] != t_count):
            raise FacebankError(f"head_pose: expected shape ({t_count or 'T'}, 4, 4), got {pose.shape}")
        if not np.isfinite(pose).all():
            raise FacebankError("head_pose: contains NaN or infinite values")
        t_count = pose.shape[0]
        animated = True
    acc_w = []
    for an, ab, aw in accs:
        acc_w.append(None if aw is None else _check_weights(aw, ab.n_expressions, t_count,
                                                            f"accessories[{an!r}].weights"))
        if acc_w[-1] is not None and t_count is None and (len(acc_w[-1]) > 1 or times is not None):
            t_count, animated = len(acc_w[-1]), True
    rig_items = []
    for rn, rb, rt in rigid:
        m = np.asarray(rt, dtype=np.float64)
        if m.ndim != 3 or m.shape[1:] != (4, 4) or (t_count is not None and m.shape[0] != t_count):
            raise FacebankError(f"rigid[{rn!r}]: transforms must have shape ({t_count or 'T'}, 4, 4), got {m.shape}")
        if not np.isfinite(m).all():
            raise FacebankError(f"rigid[{rn!r}]: transforms contain NaN or infinite values")
        t_count, animated = m.shape[0], True
        rig_items.append((rn, rb, m))
    tt = None
    if animated:
        if times is None:
            raise FacebankError(f"times: required with an animation of {t_count} frames")
        tt = np.asarray(times, dtype=np.float64).reshape(-1)
        if tt.shape != (t_count,):
            raise FacebankError(f"times: expected {t_count} values (one per frame), got {tt.shape[0]}")
        t32 = tt.astype(np.float32)
        if not np.isfinite(tt).all() or (len(t32) > 1 and (np.diff(t32) <= 0).any()):
            bad = int(np.argmax(~(np.diff(t32) > 0))) + 1 if len(t32) > 1 else 0
            raise FacebankError(f"times: must be finite and strictly increasing, frame {bad} is not")

    from .. import __version__

    doc = g.GLTF2(asset=g.Asset(version="2.0", generator=f"facebank {__version__}"))
    doc.scene = 0
    blob = _Blob(doc)
    doc.materials.append(g.Material(name=f"{name}_skin", pbrMetallicRoughness=g.PbrMetallicRoughness(
        baseColorFactor=[0.8, 0.62, 0.54, 1.0], metallicFactor=0.0, roughnessFactor=0.6)))

    face_mesh = _mesh(doc, blob, bank, name, scale, normals=normals, target_normals=target_normals,
                      sparse=sparse, material=0)
    doc.nodes.append(g.Node(name=name, mesh=face_mesh))
    if w is not None and not animated:
        doc.meshes[face_mesh].weights = w[0].tolist()
    children = []
    for (an, ab, _), aw in zip(accs, acc_w):
        mi = _mesh(doc, blob, ab, an, scale, normals=normals, target_normals=target_normals,
                   sparse=sparse, material=0)
        if aw is not None and not animated:
            doc.meshes[mi].weights = aw[0].tolist()
        doc.nodes.append(g.Node(name=an, mesh=mi))
        children.append(len(doc.nodes) - 1)
    rigid_nodes = []
    for rn, rb, _ in rig_items:
        mi = _mesh(doc, blob, rb, rn, scale, normals=normals, target_normals=False, sparse=False, material=0)
        doc.nodes.append(g.Node(name=rn, mesh=mi))
        children.append(len(doc.nodes) - 1)
        rigid_nodes.append(len(doc.nodes) - 1)
    if children:
        doc.nodes[0].children = children
    doc.scenes.append(g.Scene(name=f"{name}_scene", nodes=[0]))

    has_channel = ((w is not None and n > 0) or pose is not None or bool(rig_items)
                   or any(aw is not None and ab.n_expressions for (_, ab, _), aw in zip(accs, acc_w)))
    if animated and has_channel:
        hint: dict[str, Any] = {"frames": int(len(tt))}
        if len(tt) > 1:  # the take's rate, so an importer can set its scene rate and range to whole frames
            hint["fps"] = float(1.0 / np.median(np.diff(tt)))
        anim = g.Animation(name=f"{name}_take", samplers=[], channels=[], extras={"facebank": hint})
        t_acc = blob.accessor(tt.astype(np.float32), "SCALAR", minmax=True, name="times")

        def channel(node: int, target_path: str, values: np.ndarray, kind: str) -> None:
            out = blob.accessor(values, kind, name=f"{doc.nodes[node].name}.{target_path}")
            anim.samplers.append(g.AnimationSampler(input=t_acc, output=out, interpolation="LINEAR"))
            anim.channels.append(g.AnimationChannel(sampler=len(anim.samplers) - 1,
                                                    target=g.AnimationChannelTarget(node=node, path=target_path)))

        if w is not None and n:
            channel(0, "weights", w.reshape(-1), "SCALAR")
        if pose is not None:
            q, tr = _pose_trs(pose, scale)
            channel(0, "rotation", q, "VEC4")
            channel(0, "translation", tr, "VEC3")
        for node, ((_, ab, _), aw) in enumerate(zip(accs, acc_w), start=1):
            if aw is not None and ab.n_expressions:
                channel(node, "weights", aw.reshape(-1), "SCALAR")
        for node, (_, _, m) in zip(rigid_nodes, rig_items):
            q, tr = _pose_trs(m, scale)
            channel(node, "rotation", q, "VEC4")
            channel(node, "translation", tr, "VEC3")
        doc.animations.append(anim)

    data = blob.bytes()
    path.parent.mkdir(parents=True, exist_ok=True)
    if ext == ".glb":
        doc.buffers.append(g.Buffer(byteLength=len(data)))
        doc.set_binary_blob(data)
        doc.save_binary(str(path))
    else:
        bin_path = path.with_suffix(".bin")
        bin_path.write_bytes(data)
        doc.buffers.append(g.Buffer(byteLength=len(data), uri=bin_path.name))
        doc.save_json(str(path))
    return path


# ---------------------------------------------------------------------------------------------------
# reading
#
# The reader parses the GLB container and the JSON itself and checks every field it follows (types,
# indices, counts against the bytes present) before it allocates anything: a damaged file is one
# FacebankError naming the file, the JSON path and what was expected.

_GLB_MAGIC, _JSON_CHUNK, _BIN_CHUNK = b"glTF", 0x4E4F534A, 0x004E4942
#: required extensions the reader decodes
_DECODED = {"KHR_mesh_quantization"}
#: required extensions about materials, textures, lights or metadata only: the geometry reads without them
_NON_GEOMETRY_PREFIXES = ("KHR_texture_", "EXT_texture_", "KHR_materials_", "KHR_lights_", "EXT_lights_",
                          "MSFT_texture_", "KHR_xmp", "MSFT_packing_", "KHR_animation_pointer")
_INDEX_TYPES = (5121, 5123, 5125)
#: the largest bank the reader builds (N x V x 3 float32 deltas)
_MAX_DELTA_BYTES = 8 << 30
_MAX_NODE_DEPTH = 256


def _fail(path: Path, where: str, msg: str) -> FacebankError:
    return FacebankError(f"{path}: {where}: {msg}" if where else f"{path}: {msg}")


class _Doc:
    """A glTF's JSON and binary chunk, with checked access; messages name the file and the JSON path."""

    def __init__(self, path: Path):
        self.path = path
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise _fail(path, "", f"cannot read ({exc.strerror})") from None
        self.bin: bytes | None = None
        if data[:4] == _GLB_MAGIC:
            js = self._glb(data)
        else:
            js = data
        try:
            text = js.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise _fail(path, "", f"not a readable glTF/GLB file (JSON byte {exc.start} is not UTF-8)") from None
        try:
            self.js = json.loads(text)
        except RecursionError:
            raise _fail(path, "", "not a readable glTF/GLB file (JSON nested too deeply)") from None
        except ValueError as exc:
            raise _fail(path, "", f"not a readable glTF/GLB file ({exc})") from None
        if not isinstance(self.js, dict):
            raise _fail(path, "", f"not a readable glTF/GLB file (the JSON is a {type(self.js).__name__}, "
                                  "expected an object)")
        self._buffers: dict[int, bytes] = {}

    def _glb(self, data: bytes) -> bytes:
        p = self.path
        if len(data) < 20:
            raise _fail(p, "GLB header", f"{len(data)} bytes, expected a 12-byte header and a JSON chunk")
        version, length = struct.unpack_from("<II", data, 4)
        if version != 2:
            raise _fail(p, "GLB header", f"version {version}, expected 2")
        if length > len(data):
            raise _fail(p, "GLB header", f"declares {length} bytes, the file has {len(data)} (truncated?)")
        pos, js = 12, None
        while pos + 8 <= length:
            clen, ctype = struct.unpack_from("<II", data, pos)
            if pos + 8 + clen > length:
                raise _fail(p, f"GLB chunk at byte {pos}", f"declares {clen} bytes, the file ends first")
            body = data[pos + 8:pos + 8 + clen]
            if js is None:
                if ctype != _JSON_CHUNK:
                    raise _fail(p, "GLB chunk 0", f"type 0x{ctype:08x}, expected JSON (0x4e4f534a)")
                js = body
            elif ctype == _BIN_CHUNK and self.bin is None:
                self.bin = body
            pos += 8 + clen + (-clen % 4 if pos + 8 + clen + (-clen % 4) <= length else 0)
        if js is None:
            raise _fail(p, "GLB", "no JSON chunk")
        return js

    # -- typed access -------------------------------------------------------------------------------
    def list(self, key: str) -> list:
        v = self.js.get(key, [])
        if not isinstance(v, list):
            raise _fail(self.path, key, f"expected an array, got {type(v).__name__}")
        return v

    def item(self, key: str, i: int, where: str) -> dict:
        arr = self.list(key)
        if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < len(arr):
            raise _fail(self.path, where, f"index {i!r} outside {key}[0..{len(arr) - 1}]")
        v = arr[i]
        if not isinstance(v, dict):
            raise _fail(self.path, f"{key}[{i}]", f"expected an object, got {type(v).__name__}")
        return v

    def get(self, obj: dict, key: str, kind: type | tuple, where: str, default: Any = None) -> Any:
        """obj[key] checked to be of ``kind`` (int excludes bool), or ``default`` when absent."""
        if key not in obj:
            return default
        v = obj[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        ok = isinstance(v, kinds) and not (isinstance(v, bool) and bool not in kinds)
        if ok and isinstance(v, float) and not np.isfinite(v):
            ok = False
        if not ok:
            names = "/".join("number" if k is float else "integer" if k is int else
                             {str: "string", list: "array", dict: "object", bool: "boolean"}.get(k, k.__name__)
                             for k in kinds)
            raise _fail(self.path, f"{where}.{key}" if where else key, f"expected {names}, got {v!r:.60}")
        return v

    def count(self, obj: dict, key: str, where: str, *, lo: int = 0, default: int | None = None) -> int:
        v = self.get(obj, key, int, where, default)
        if v is None:
            raise _fail(self.path, f"{where}.{key}", "missing, expected an integer")
        if not lo <= v < 2 ** 40:
            raise _fail(self.path, f"{where}.{key}", f"{v}, expected an integer >= {lo}")
        return v

    def numbers(self, obj: dict, key: str, n: int, where: str) -> np.ndarray | None:
        v = self.get(obj, key, list, where)
        if v is None:
            return None
        if len(v) != n or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            raise _fail(self.path, f"{where}.{key}", f"expected {n} numbers, got {v!r:.80}")
        arr = np.asarray(v, dtype=np.float64)
        if not np.isfinite(arr).all():
            raise _fail(self.path, f"{where}.{key}", "expected finite numbers")
        return arr

    # -- binary data --------------------------------------------------------------------------------
    def buffer(self, i: int, where: str) -> bytes:
        if i in self._buffers:
            return self._buffers[i]
        b = self.item("buffers", i, where)
        w = f"buffers[{i}]"
        length = self.count(b, "byteLength", w, lo=1)
        uri = self.get(b, "uri", str, w)
        if uri is None:
            if self.bin is None:
                raise _fail(self.path, w, "has no uri and the file has no binary chunk")
            data = self.bin
        elif uri.startswith("data:"):
            head, sep, payload = uri.partition(",")
            if not sep or not head.endswith(";base64"):
                raise _fail(self.path, f"{w}.uri", "a data URI must be base64 (data:...;base64,...)")
            try:
                data = base64.b64decode(payload, validate=True)
            except (binascii.Error, ValueError):
                raise _fail(self.path, f"{w}.uri", "the data URI is not valid base64") from None
        else:
            from urllib.parse import unquote

            src = self.path.parent / unquote(uri)
            if not src.is_file():  # a device or a folder is no buffer (and /dev/zero never ends)
                raise _fail(self.path, f"{w}.uri", f"{uri!r} not found next to the file")
            try:
                with open(src, "rb") as fh:
                    data = fh.read(length)
            except OSError:
                raise _fail(self.path, f"{w}.uri", f"{uri!r} cannot be read") from None
        if len(data) < length:
            raise _fail(self.path, w, f"holds {len(data)} bytes, byteLength says {length}")
        self._buffers[i] = data
        return data

    def _view(self, vi: int, where: str, itemsize: int, width: int, count: int, offset: int,
              packed: bool = False) -> np.ndarray:
        bv = self.item("bufferViews", vi, where)
        w = f"bufferViews[{vi}]"
        raw = self.buffer(self.count(bv, "buffer", w), f"{w}.buffer")
        start = self.count(bv, "byteOffset", w, default=0)
        length = self.count(bv, "byteLength", w, lo=1)
        if start + length > len(raw):
            raise _fail(self.path, w, f"bytes {start}..{start + length} lie beyond its buffer's {len(raw)}")
        elem = itemsize * width
        stride = elem if packed else self.count(bv, "byteStride", w, default=elem) or elem
        if stride < elem:
            raise _fail(self.path, f"{w}.byteStride", f"{stride}, expected at least {elem} (one element)")
        need = offset + stride * (count - 1) + elem
        if need > length:
            raise _fail(self.path, where, f"{count} elements of {elem} bytes need {need} bytes of "
                                          f"{w}, which has {length}")
        base = np.frombuffer(raw, np.uint8, count=need - offset, offset=start + offset)
        return np.lib.stride_tricks.as_strided(base, (count, elem), (stride, 1)).copy()

    def _check_bounds(self, acc: dict, out: np.ndarray, w: str, where: str) -> None:
        """The accessor's ``min``/``max`` (written for every POSITION) against its values: a buffer view or
        offset moved onto other bytes reads numbers of the right kind, but not these bounds."""
        lo, hi = acc.get("min"), acc.get("max")
        width = out.shape[1]
        ok = lambda b: isinstance(b, list) and len(b) == width and all(  # noqa: E731
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in b)
        if not (ok(lo) and ok(hi)):
            return
        got_lo, got_hi = out.min(axis=0).astype(np.float64), out.max(axis=0).astype(np.float64)
        tol = 1e-5 * max(1.0, float(np.abs(out).max())) + 1e-7
        if np.abs(got_lo - lo).max() > tol or np.abs(got_hi - hi).max() > tol:
            warnings.warn(f"{self.path}: {w} ({where}): the values span min {np.round(got_lo, 6).tolist()} max "
                          f"{np.round(got_hi, 6).tolist()}, the accessor declares min {lo} max {hi}: its buffer "
                          "view or offset points at other bytes?", stacklevel=5)

    def accessor(self, i: int, where: str, *, types: tuple[str, ...], expect_count: int | None = None,
                 need_view: bool = False) -> np.ndarray:
        """Accessor ``i`` as a (count, width) array: float32 for float or normalized data, else as stored."""
        acc = self.item("accessors", i, where)
        w = f"accessors[{i}]"
        ctype = self.get(acc, "componentType", int, w)
        kind = self.get(acc, "type", str, w)
        if ctype not in _DTYPES or kind not in types:
            raise _fail(self.path, w, f"componentType {ctype} / type {kind!r}, expected one of "
                                      f"{sorted(_DTYPES)} / {', '.join(types)} for {where}")
        dtype = np.dtype(_DTYPES[ctype]).newbyteorder("<")
        width = _WIDTH[kind]
        count = self.count(acc, "count", w, lo=1)
        if expect_count is not None and count != expect_count:
            raise _fail(self.path, w, f"count {count}, expected {expect_count} for {where}")
        normalized = self.get(acc, "normalized", bool, w, False)
        sparse = self.get(acc, "sparse", dict, w)
        vi = self.get(acc, "bufferView", int, w)
        if vi is not None:
            raw = self._view(vi, w, dtype.itemsize, width, count, self.count(acc, "byteOffset", w, default=0))
            arr = raw.view(dtype).reshape(count, width)
        elif need_view or expect_count is None:  # a count no bytes stand behind
            raise _fail(self.path, w, f"has no bufferView, expected stored values for {where}")
        else:
            arr = np.zeros((count, width), dtype)
        if sparse is not None:
            sw = f"{w}.sparse"
            n = self.count(sparse, "count", sw, lo=1)
            if n > count:
                raise _fail(self.path, f"{sw}.count", f"{n}, more than the accessor's count {count}")
            ind = self.get(sparse, "indices", dict, sw)
            val = self.get(sparse, "values", dict, sw)
            if ind is None or val is None:
                raise _fail(self.path, sw, "expected indices and values")
            itype = self.get(ind, "componentType", int, f"{sw}.indices")
            if itype not in _INDEX_TYPES:
                raise _fail(self.path, f"{sw}.indices.componentType", f"{itype}, expected 5121, 5123 or 5125")
            idt = np.dtype(_DTYPES[itype]).newbyteorder("<")
            idx = self._view(self.count(ind, "bufferView", f"{sw}.indices"), f"{sw}.indices", idt.itemsize, 1, n,
                             self.count(ind, "byteOffset", f"{sw}.indices", default=0), packed=True)
            idx = idx.view(idt).reshape(n).astype(np.int64)
            vals = self._view(self.count(val, "bufferView", f"{sw}.values"), f"{sw}.values", dtype.itemsize,
                              width, n, self.count(val, "byteOffset", f"{sw}.values", default=0), packed=True)
            if idx.max() >= count:
                raise _fail(self.path, f"{sw}.indices", f"index {int(idx.max())} beyond the count {count}")
            arr = arr.copy()
            arr[idx] = vals.view(dtype).reshape(n, width)
        if dtype.kind == "f":
            out = arr.astype(np.float32)
            if not np.isfinite(out).all():
                raise _fail(self.path, w, f"holds non-finite values ({where})")
            self._check_bounds(acc, out, w, where)
            return out
        if normalized:
            info = np.iinfo(dtype)
            return np.maximum(arr.astype(np.float32) / np.float32(info.max), -1.0)
        return arr.astype(np.int64)


# -- the scene: node transforms ----------------------------------------------------------------------

def _local_matrix(doc: _Doc, node: dict, where: str) -> np.ndarray:
    m = doc.numbers(node, "matrix", 16, where)
    if m is not None:
        return m.reshape(4, 4).T  # column-major
    out = np.eye(4)
    t = doc.numbers(node, "translation", 3, where)
    r = doc.numbers(node, "rotation", 4, where)
    sc = doc.numbers(node, "scale", 3, where)
    if r is not None:
        norm = np.linalg.norm(r)
        if norm < 1e-12:
            raise _fail(doc.path, f"{where}.rotation", "a zero quaternion, expected a unit quaternion")
        x, y, z, w = r / norm
        out[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                       [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                       [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    if sc is not None:
        out[:3, :3] = out[:3, :3] * sc[None, :]
    if t is not None:
        out[:3, 3] = t
    return out


def _world_matrices(doc: _Doc) -> tuple[list[np.ndarray], list[int]]:
    """World matrix of every node and the nodes of the scene (in traversal order)."""
    nodes = doc.list("nodes")
    n = len(nodes)
    parent = [-1] * n
    for i in range(n):
        node = doc.item("nodes", i, f"nodes[{i}]")
        kids = doc.get(node, "children", list, f"nodes[{i}]", [])
        for c in kids:
            if isinstance(c, bool) or not isinstance(c, int) or not 0 <= c < n:
                raise _fail(doc.path, f"nodes[{i}].children", f"{c!r} is not a node index 0..{n - 1}")
            if parent[c] != -1 or c == i:
                raise _fail(doc.path, f"nodes[{i}].children", f"node {c} has two parents (or is its own), "
                                                              "expected a tree")
            parent[c] = i
    world: list[np.ndarray | None] = [None] * n
    for i in range(n):
        chain, j = [], i
        while j != -1 and world[j] is None:
            chain.append(j)
            j = parent[j]
            if len(chain) > min(n, _MAX_NODE_DEPTH):
                raise _fail(doc.path, f"nodes[{i}]", "the node hierarchy has a cycle or is deeper than "
                                                     f"{_MAX_NODE_DEPTH}")
        m = np.eye(4) if j == -1 else world[j]
        for k in reversed(chain):
            m = m @ _local_matrix(doc, nodes[k], f"nodes[{k}]")
            world[k] = m
    scenes = doc.list("scenes")
    roots: list[int]
    if scenes:
        si = doc.get(doc.js, "scene", int, "", 0)
        scene = doc.item("scenes", si, "scene")
        roots = doc.get(scene, "nodes", list, f"scenes[{si}]", [])
        for r in roots:
            if isinstance(r, bool) or not isinstance(r, int) or not 0 <= r < n:
                raise _fail(doc.path, f"scenes[{si}].nodes", f"{r!r} is not a node index 0..{n - 1}")
    else:
        roots = [i for i in range(n) if parent[i] == -1]
    order, stack, seen = [], list(reversed(roots)), set()
    while stack:
        i = stack.pop()
        if i in seen:
            raise _fail(doc.path, "scene", f"node {i} appears twice in the scene")
        seen.add(i)
        order.append(i)
        stack.extend(reversed(doc.get(nodes[i], "children", list, f"nodes[{i}]", [])))
    return world, order  # type: ignore[return-value]


def _skin_matrices(doc: _Doc, world: list[np.ndarray], si: int, prim: dict, count: int,
                   where: str) -> np.ndarray:
    """Per-vertex rest-pose matrices (V, 4, 4) of a skinned primitive: sum_k w_k J_k IBM_k."""
    skin = doc.item("skins", si, f"{where}.skin")
    sw = f"skins[{si}]"
    joints = doc.get(skin, "joints", list, sw)
    if not joints:
        raise _fail(doc.path, f"{sw}.joints", "expected at least one joint")
    n_nodes = len(world)
    for j in joints:
        if isinstance(j, bool) or not isinstance(j, int) or not 0 <= j < n_nodes:
            raise _fail(doc.path, f"{sw}.joints", f"{j!r} is not a node index 0..{n_nodes - 1}")
    ibm = np.tile(np.eye(4), (len(joints), 1, 1))
    ia = doc.get(skin, "inverseBindMatrices", int, sw)
    if ia is not None:
        ibm = doc.accessor(ia, f"{sw}.inverseBindMatrices", types=("MAT4",), expect_count=len(joints),
                           need_view=True).astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
    jm = np.stack([world[j] for j in joints]) @ ibm  # (J, 4, 4)
    attrs = prim["attributes"]
    out = np.zeros((count, 4, 4))
    total = np.zeros(count)
    for k in range(8):
        ja, wa = attrs.get(f"JOINTS_{k}"), attrs.get(f"WEIGHTS_{k}")
        if ja is None and wa is None:
            break
        if ja is None or wa is None:
            raise _fail(doc.path, f"{where}.attributes", f"JOINTS_{k} and WEIGHTS_{k} go together")
        jv = doc.accessor(ja, f"{where}.attributes.JOINTS_{k}", types=("VEC4",), expect_count=count,
                          need_view=True)
        wv = doc.accessor(wa, f"{where}.attributes.WEIGHTS_{k}", types=("VEC4",), expect_count=count,
                          need_view=True).astype(np.float64)
        if jv.dtype.kind == "f" or jv.min() < 0 or jv.max() >= len(joints):
            raise _fail(doc.path, f"{where}.attributes.JOINTS_{k}", f"joint indices outside 0..{len(joints) - 1}")
        for c in range(4):
            out += wv[:, c, None, None] * jm[jv[:, c]]
        total += wv.sum(axis=1)
    none = total <= 1e-12
    out[none] = np.eye(4)
    out[~none] /= total[~none, None, None]
    return out


# -- meshes -------------------------------------------------------------------------------------------

@dataclass
class _Part:
    """One mesh instance, in world coordinates (metres): positions (V, 3), target deltas by name."""

    name: str
    mesh: int
    node: int | None
    positions: np.ndarray
    targets: list[np.ndarray]
    target_names: list[str]
    face_sizes: np.ndarray
    face_vertices: np.ndarray
    uvs: np.ndarray | None
    extras: dict = field(default_factory=dict)


def _target_names(doc: _Doc, mesh: dict, n: int, where: str) -> list[str]:
    extras = doc.get(mesh, "extras", dict, where, {})
    names = extras.get("targetNames")
    src = f"{where}.extras.targetNames"
    if names is None:
        prims = mesh.get("primitives") or [{}]
        p0 = prims[0] if isinstance(prims[0], dict) else {}
        pex = p0.get("extras") if isinstance(p0.get("extras"), dict) else {}
        names, src = pex.get("targetNames"), f"{where}.primitives[0].extras.targetNames"
    if names is None:
        return [f"target_{i}" for i in range(n)]
    if not isinstance(names, list) or not all(isinstance(x, str) for x in names):
        raise _fail(doc.path, src, f"expected an array of strings, got {names!r:.60}")
    if len(names) != n:
        raise _fail(doc.path, src, f"{len(names)} names for {n} morph targets, expected one name a target")
    if len(set(names)) != n:
        dup = next(x for x in names if names.count(x) > 1)
        raise _fail(doc.path, src, f"name {dup!r} appears twice, expected unique names")
    return list(names)


def _read_mesh(doc: _Doc, mi: int) -> tuple[np.ndarray, list[np.ndarray], list[str], np.ndarray, np.ndarray,
                                             np.ndarray | None, list[dict], dict]:
    """Mesh ``mi`` in its own coordinates: positions, target deltas, names, polygons, uvs."""
    where = f"meshes[{mi}]"
    mesh = doc.item("meshes", mi, where)
    prims = doc.get(mesh, "primitives", list, where)
    if not prims:
        raise _fail(doc.path, f"{where}.primitives", "expected at least one primitive")
    counts = set()
    for pi, p in enumerate(prims):
        if not isinstance(p, dict):
            raise _fail(doc.path, f"{where}.primitives[{pi}]", "expected an object")
        counts.add(len(doc.get(p, "targets", list, f"{where}.primitives[{pi}]", [])))
    if len(counts) != 1:
        raise _fail(doc.path, where, f"primitives have different numbers of morph targets {sorted(counts)}")
    n = counts.pop()
    names = _target_names(doc, mesh, n, where)
    neutral, deltas, tris, uvs, prim_list = [], [], [], [], []
    seen: dict[int, tuple[int, int]] = {}
    offset = 0
    for pi, p in enumerate(prims):
        pw = f"{where}.primitives[{pi}]"
        mode = doc.get(p, "mode", int, pw, 4)
        if mode != 4:
            raise _fail(doc.path, f"{pw}.mode", f"{mode}, expected 4 (triangles)")
        attrs = doc.get(p, "attributes", dict, pw)
        if attrs is None or "POSITION" not in attrs:
            raise _fail(doc.path, f"{pw}.attributes", "no POSITION attribute")
        pa = doc.get(attrs, "POSITION", int, f"{pw}.attributes")
        if pa in seen:
            base, count = seen[pa]
        else:
            pos = doc.accessor(pa, f"{pw}.attributes.POSITION", types=("VEC3",), need_view=True)
            count = len(pos)
            base = offset
            seen[pa] = (base, count)
            offset += count
            neutral.append(pos)
            d = []
            for ti, t in enumerate(p.get("targets") or []):
                tw = f"{pw}.targets[{ti}]"
                if not isinstance(t, dict):
                    raise _fail(doc.path, tw, "expected an object")
                ta = doc.get(t, "POSITION", int, tw)
                d.append(np.zeros((count, 3), np.float32) if ta is None else
                         doc.accessor(ta, f"{tw}.POSITION", types=("VEC3",), expect_count=count).astype(np.float32))
            deltas.append(d)
            ua = doc.get(attrs, "TEXCOORD_0", int, f"{pw}.attributes")
            uv = None
            if ua is not None:
                uv = doc.accessor(ua, f"{pw}.attributes.TEXCOORD_0", types=("VEC2",), expect_count=count,
                                  need_view=True).astype(np.float32)
                uv[:, 1] = 1.0 - uv[:, 1]
            uvs.append(uv)
            prim_list.append(p)
        ia = doc.get(p, "indices", int, pw)
        if ia is None:
            idx = np.arange(count)
        else:
            acc = doc.item("accessors", ia, f"{pw}.indices")
            if acc.get("componentType") not in _INDEX_TYPES:
                raise _fail(doc.path, f"accessors[{ia}].componentType",
                            f"{acc.get('componentType')!r}, expected 5121, 5123 or 5125 for indices")
            idx = doc.accessor(ia, f"{pw}.indices", types=("SCALAR",), need_view=True)[:, 0]
        if len(idx) % 3:
            raise _fail(doc.path, f"{pw}.indices", f"{len(idx)} indices is not a multiple of 3")
        if len(idx) and idx.max() >= count:
            raise _fail(doc.path, f"{pw}.indices", f"index {int(idx.max())} beyond {count} vertices")
        tris.append(idx.reshape(-1, 3) + base)
    pos = np.concatenate(neutral).astype(np.float64)
    dl = [np.concatenate([d[i] for d in deltas]) for i in range(n)]
    tri = np.concatenate(tris).astype(np.int32) if tris else np.zeros((0, 3), np.int32)
    fb = doc.get(doc.get(mesh, "extras", dict, where, {}), "facebank", dict, f"{where}.extras", {})
    rle = doc.get(fb, "faceSizes", list, f"{where}.extras.facebank")
    if rle:
        sizes = _face_sizes(doc, rle, len(tri), f"{where}.extras.facebank.faceSizes")
        fverts = _unfan(sizes, tri, doc.path)
    else:
        sizes = np.full(len(tri), 3, np.int32)
        fverts = tri.reshape(-1)
    uv_all = np.concatenate(uvs) if all(u is not None for u in uvs) else None
    return pos, dl, names, sizes, fverts, uv_all, prim_list, fb


def _face_sizes(doc: _Doc, rle: list, n_tri: int, where: str) -> np.ndarray:
    """Run-length face sizes [[size, count], ...], checked against the triangles present first."""
    total = 0
    for i, pair in enumerate(rle):
        if (not isinstance(pair, list) or len(pair) != 2
                or not all(isinstance(x, int) and not isinstance(x, bool) for x in pair)
                or pair[0] < 3 or pair[1] < 1):
            raise _fail(doc.path, f"{where}[{i}]", f"expected [size >= 3, count >= 1], got {pair!r:.40}")
        total += (pair[0] - 2) * pair[1]
        if total > n_tri:
            break
    if total != n_tri:
        raise _fail(doc.path, where, f"describe {'more than ' if total > n_tri else ''}{total} triangles, "
                                     f"the mesh has {n_tri}")
    return np.repeat([s for s, _ in rle], [c for _, c in rle]).astype(np.int32)


def _unfan(face_sizes: np.ndarray, tris: np.ndarray, path: Path) -> np.ndarray:
    """Polygon corner lists from their fan triangulation (inverse of ``bank.triangulate``)."""
    if int((face_sizes - 2).sum()) != len(tris):
        raise FacebankError(f"{path}: extras.facebank.faceSizes describe {int((face_sizes - 2).sum())} "
                            f"triangles, the mesh has {len(tris)}")
    first = np.concatenate([[0], np.cumsum(face_sizes - 2)[:-1]])
    out = np.empty(int(face_sizes.sum()), np.int32)
    corner_start = np.concatenate([[0], np.cumsum(face_sizes)[:-1]])
    out[corner_start] = tris[first, 0]
    out[corner_start + 1] = tris[first, 1]
    # corner k >= 2 of polygon f is the third vertex of its (k-2)-th triangle
    ntri = face_sizes - 2
    local = np.arange(len(tris)) - np.repeat(first, ntri)
    out[np.repeat(corner_start, ntri) + local + 2] = tris[:, 2]
    return out


def _check_extensions(doc: _Doc) -> None:
    req = doc.get(doc.js, "extensionsRequired", list, "", [])
    if not all(isinstance(e, str) for e in req):
        raise _fail(doc.path, "extensionsRequired", "expected an array of strings")
    skipped = [e for e in req if e.startswith(_NON_GEOMETRY_PREFIXES)]
    blocking = [e for e in req if e not in _DECODED and e not in skipped]
    if blocking:
        # Draco / meshopt compressed geometry has no plain accessor data to read
        raise _fail(doc.path, "", f"extensionsRequired {blocking}: facebank reads plain or "
                                  "KHR_mesh_quantization geometry only (re-export without compression)")
    if skipped:
        warnings.warn(f"{doc.path}: extensionsRequired {skipped} concern materials or textures only; "
                      "the geometry is read without them", stacklevel=3)


def _select(doc: _Doc, mesh: int | str | Sequence[str | int] | None, instances: list[tuple[int, int | None]],
            nodes: list) -> list[tuple[int, int | None]]:
    """The mesh instances (mesh index, node index) that ``mesh`` names."""
    meshes = doc.list("meshes")
    wanted = [mesh] if isinstance(mesh, (int, str)) else list(mesh)  # type: ignore[arg-type]
    if not wanted:
        raise FacebankError(f"{doc.path}: mesh: expected a mesh name or index, got an empty list")
    mesh_names = [m.get("name") if isinstance(m, dict) else None for m in meshes]
    node_names = [n.get("name") if isinstance(n, dict) else None for n in nodes]
    out: list[tuple[int, int | None]] = []
    for w in wanted:
        if isinstance(w, bool) or not isinstance(w, (int, str)):
            raise FacebankError(f"{doc.path}: mesh: expected a mesh name or index, got {w!r}")
        if isinstance(w, int):
            if not 0 <= w < len(meshes):
                raise FacebankError(f"{doc.path}: mesh index {w} outside 0..{len(meshes) - 1}")
            hit = [x for x in instances if x[0] == w] or [(w, None)]
        elif w in mesh_names:
            mi = mesh_names.index(w)
            hit = [x for x in instances if x[0] == mi] or [(mi, None)]
        else:
            hit = [x for x in instances if x[1] is not None and node_names[x[1]] == w]
            if not hit:
                shown = ", ".join(str(n) for n in mesh_names)
                raise FacebankError(f"{doc.path}: mesh: no mesh or node named {w!r} (meshes: {shown})")
        out += [x for x in hit if x not in out]
    return out


def _vrm_expressions(doc: _Doc) -> list[tuple[str, list[tuple[str, int, int, float]]]] | None:
    """VRM expressions as (name, [("mesh"|"node", index, target, weight 0..1), ...]); None if not VRM."""
    ext = doc.get(doc.js, "extensions", dict, "", {})
    out: list[tuple[str, list]] = []
    if isinstance(ext.get("VRMC_vrm"), dict):  # VRM 1.0
        w = "extensions.VRMC_vrm.expressions"
        exprs = doc.get(ext["VRMC_vrm"], "expressions", dict, "extensions.VRMC_vrm", {})
        for group in ("preset", "custom"):
            for name, e in doc.get(exprs, group, dict, w, {}).items():
                if not isinstance(e, dict):
                    raise _fail(doc.path, f"{w}.{group}.{name}", "expected an object")
                binds = []
                for bi, b in enumerate(doc.get(e, "morphTargetBinds", list, f"{w}.{group}.{name}", [])):
                    bw = f"{w}.{group}.{name}.morphTargetBinds[{bi}]"
                    if not isinstance(b, dict):
                        raise _fail(doc.path, bw, "expected an object")
                    binds.append(("node", doc.count(b, "node", bw), doc.count(b, "index", bw),
                                  float(doc.get(b, "weight", (int, float), bw, 1.0))))
                out.append((str(name), binds))
        return out
    if isinstance(ext.get("VRM"), dict):  # VRM 0.x
        w = "extensions.VRM.blendShapeMaster"
        master = doc.get(ext["VRM"], "blendShapeMaster", dict, "extensions.VRM", {})
        for gi, grp in enumerate(doc.get(master, "blendShapeGroups", list, w, [])):
            gw = f"{w}.blendShapeGroups[{gi}]"
            if not isinstance(grp, dict):
                raise _fail(doc.path, gw, "expected an object")
            preset = doc.get(grp, "presetName", str, gw, "unknown")
            name = preset if preset and preset != "unknown" else doc.get(grp, "name", str, gw, f"group{gi}")
            binds = []
            for bi, b in enumerate(doc.get(grp, "binds", list, gw, [])):
                bw = f"{gw}.binds[{bi}]"
                if not isinstance(b, dict):
                    raise _fail(doc.path, bw, "expected an object")
                binds.append(("mesh", doc.count(b, "mesh", bw), doc.count(b, "index", bw),
                              float(doc.get(b, "weight", (int, float), bw, 100.0)) / 100.0))
            out.append((name, binds))
        return out
    return None


def read_bank_gltf(path: str | os.PathLike, *, units: str = "cm",
                   mesh: int | str | Sequence[str | int] | None = None) -> Bank:
    """Read a bank from the morph targets of a glTF / GLB / VRM file.

    Parameters
    ----------
    path : .glb, .gltf or .vrm file
    units : str
        Units of the returned bank; glTF positions (metres) are converted.
    mesh : int, str or sequence of them, optional
        The mesh(es) to read: a mesh index, a mesh name or a node name. Default: every mesh of the scene
        that carries morph targets and shares target names with the one that has the most (face, teeth
        and eyes of an avatar as one character); a file written by facebank gives back its face mesh.

    Returns a Bank: the meshes' POSITION, with their node transforms (and, for skinned meshes, the rest
    pose of their skin) applied, as the neutral; each target name an expression, its deltas the targets
    of that name in every mesh (zero where a mesh lacks it). Names come from ``extras.targetNames``
    (``target_<i>`` where absent); a VRM file's expressions (VRM 0.x blend shape groups, VRM 1.0
    expressions) become the expressions instead, each the weighted sum of its morph targets.
    ``KHR_mesh_quantization`` data is decoded; required extensions about textures or materials only are
    skipped with a warning. Polygons and bounds written by ``write_gltf`` (``extras.facebank``) come back
    as they were.

    Raises FacebankError naming the file and the JSON field for any damaged or unsupported file, and
    when the selection carries no morph targets (a bank needs at least one expression).
    """
    from ._paths import kind as path_kind

    path = Path(path)
    if path_kind(path, "glTF file") is None:
        raise FacebankError(f"{path}: file not found")
    scale = unit_scale("m", units, where=f"{path}: units")
    doc = _Doc(path)
    meshes = doc.list("meshes")
    if not meshes:
        raise FacebankError(f"{path}: the file has no meshes")
    _check_extensions(doc)
    asset = doc.get(doc.js, "asset", dict, "", {})
    by_facebank = str(asset.get("generator", "")).startswith("facebank")
    world, order = _world_matrices(doc)
    nodes = doc.list("nodes")
    instances: list[tuple[int, int | None]] = []
    for ni in order:
        m = doc.get(nodes[ni], "mesh", int, f"nodes[{ni}]")
        if m is not None:
            doc.item("meshes", m, f"nodes[{ni}].mesh")
            instances.append((m, ni))
    if not instances:  # no scene: every mesh as it is
        instances = [(i, None) for i in range(len(meshes))]
    vrm = _vrm_expressions(doc)

    raw: dict[int, tuple] = {}

    def mesh_data(mi: int) -> tuple:
        if mi not in raw:
            raw[mi] = _read_mesh(doc, mi)
        return raw[mi]

    def n_targets(mi: int) -> int:
        m = doc.item("meshes", mi, "mesh")
        prims = m.get("primitives") if isinstance(m.get("primitives"), list) else []
        p0 = prims[0] if prims and isinstance(prims[0], dict) else {}
        t = p0.get("targets")
        return len(t) if isinstance(t, list) else 0

    notes = []
    if mesh is not None:
        chosen = _select(doc, mesh, instances, nodes)
    elif vrm:
        used_meshes = {idx for kind, idx, _, _ in (b for _, bs in vrm for b in bs) if kind == "mesh"}
        used_nodes = {idx for kind, idx, _, _ in (b for _, bs in vrm for b in bs) if kind == "node"}
        chosen = [x for x in instances if x[0] in used_meshes or x[1] in used_nodes]
    elif by_facebank:
        first = next((i for i in range(len(meshes)) if n_targets(i) > 0), 0)
        chosen = [next(x for x in instances if x[0] == first) if any(x[0] == first for x in instances)
                  else (first, None)]
    else:
        chosen = [x for x in instances if n_targets(x[0]) > 0]
        if len(chosen) > 1:
            primary = max(chosen, key=lambda x: n_targets(x[0]))
            pnames = set(mesh_data(primary[0])[2])
            keep = [x for x in chosen if x == primary or pnames & set(mesh_data(x[0])[2])]
            left = [x for x in chosen if x not in keep]
            if left:
                notes.append("meshes sharing no target name with the main mesh are left out: "
                             + ", ".join(repr(_instance_name(doc, x)) for x in left) + " (choose with mesh=)")
            chosen = keep
    if not chosen:
        raise FacebankError(f"{path}: no mesh carries morph targets, expected at least one expression "
                            "(a bank needs expressions)")

    parts: list[_Part] = []
    for mi, ni in chosen:
        pos, dl, names, sizes, fverts, uv, prims, fb = mesh_data(mi)
        m4 = world[ni] if ni is not None else np.eye(4)
        skin = doc.get(nodes[ni], "skin", int, f"nodes[{ni}]") if ni is not None else None
        if skin is not None:
            per_v = np.concatenate([
                _skin_matrices(doc, world, skin, pr, _count_of(doc, pr["attributes"]["POSITION"]),
                               f"meshes[{mi}].primitives[{k}]") for k, pr in enumerate(prims)])
            lin = per_v[:, :3, :3]
            wpos = np.einsum("vij,vj->vi", lin, pos) + per_v[:, :3, 3]
            wd = [np.einsum("vij,vj->vi", lin, d.astype(np.float64)) for d in dl]
        else:
            lin = m4[:3, :3]
            wpos = pos @ lin.T + m4[:3, 3]
            wd = [d.astype(np.float64) @ lin.T for d in dl]
        if not (np.isfinite(wpos).all() and all(np.isfinite(d).all() for d in wd)):
            raise _fail(path, f"nodes[{ni}]", "its transform makes positions non-finite")
        parts.append(_Part(name=_instance_name(doc, (mi, ni)), mesh=mi, node=ni, positions=wpos,
                           targets=wd, target_names=names, face_sizes=sizes, face_vertices=fverts, uvs=uv,
                           extras=fb))

    if vrm:
        exprs = []
        for name, binds in vrm:
            if any(kind == "mesh" and idx in {p.mesh for p in parts} or
                   kind == "node" and idx in {p.node for p in parts} for kind, idx, _, _ in binds):
                exprs.append((name, binds))
        if exprs:
            names_out = []
            for name, _ in exprs:
                if name in names_out:
                    notes.append(f"VRM expression {name!r} defined twice: the first is kept")
                else:
                    names_out.append(name)
            exprs = [e for e in exprs if e[0] in names_out and names_out.index(e[0]) == exprs.index(e)]
        else:  # no expression binds these meshes: their morph targets are the expressions
            vrm = None
    total_v = sum(len(p.positions) for p in parts)
    if vrm:
        n = len(exprs)
    else:
        union: list[str] = []
        for p in parts:
            union += [x for x in p.target_names if x not in union]
        n = len(union)
    if n == 0:
        raise FacebankError(f"{path}: the selected mesh(es) {', '.join(repr(p.name) for p in parts)} have no "
                            "morph targets, expected at least one expression (a bank needs expressions)")
    if n * total_v * 12 > _MAX_DELTA_BYTES:
        raise FacebankError(f"{path}: {n} expressions of {total_v} vertices would need "
                            f"{n * total_v * 12 / 2 ** 30:.1f} GiB, more than facebank reads")
    deltas = np.zeros((n, total_v, 3), np.float32)
    off = 0
    for p in parts:
        v = len(p.positions)
        if vrm:
            for ei, (_, binds) in enumerate(exprs):
                for kind, idx, ti, wgt in binds:
                    if (kind == "mesh" and idx == p.mesh) or (kind == "node" and idx == p.node):
                        if ti >= len(p.targets):
                            raise _fail(path, f"VRM expression {exprs[ei][0]!r}",
                                        f"target index {ti} beyond the {len(p.targets)} targets of mesh {p.name!r}")
                        deltas[ei, off:off + v] += (p.targets[ti] * wgt).astype(np.float32)
        else:
            for ti, tname in enumerate(p.target_names):
                deltas[union.index(tname), off:off + v] = p.targets[ti]
        off += v
    names_final = [e[0] for e in exprs] if vrm else union
    neutral = np.concatenate([p.positions for p in parts])
    sizes = np.concatenate([p.face_sizes for p in parts])
    offsets = np.cumsum([0] + [len(p.positions) for p in parts[:-1]])
    fverts = np.concatenate([p.face_vertices.astype(np.int64) + o for p, o in zip(parts, offsets)])
    uv_all = np.concatenate([p.uvs for p in parts]) if all(p.uvs is not None for p in parts) else None
    lo = hi = rest = None
    if len(parts) == 1 and not vrm:
        fb = parts[0].extras
        got = []
        for key in ("lo", "hi", "rest"):
            got.append(doc.numbers(fb, key, n, f"meshes[{parts[0].mesh}].extras.facebank"))
        lo, hi, rest = got
    for note in notes:
        warnings.warn(f"{path}: {note}", stacklevel=2)
    return Bank(names=tuple(names_final), neutral=(neutral * scale).astype(np.float32),
                deltas=deltas if scale == 1.0 else (deltas.astype(np.float64) * scale).astype(np.float32),
                face_sizes=sizes, face_vertices=fverts.astype(np.int32), lo=lo, hi=hi, rest=rest,
                uvs=uv_all, source=str(path))


def _count_of(doc: _Doc, accessor: int) -> int:
    """The count of an accessor already read (so already checked)."""
    return int(doc.item("accessors", accessor, "accessor")["count"])


def _instance_name(doc: _Doc, inst: tuple[int, int | None]) -> str:
    mi, ni = inst
    if ni is not None:
        nn = doc.list("nodes")[ni].get("name")
        if isinstance(nn, str) and nn:
            return nn
    mn = doc.list("meshes")[mi]
    mn = mn.get("name") if isinstance(mn, dict) else None
    return mn if isinstance(mn, str) and mn else f"mesh{mi}"
