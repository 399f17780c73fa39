"""glTF 2.0 / GLB: a character with its morph targets and a take as animation, and banks read back.

The export end of the offline path: the bank becomes one mesh whose morph targets are the expression
deltas (names in ``mesh.extras.targetNames``, the convention Blender, three.js and Babylon read), the
solved weights become one ``weights`` animation channel and the stabilised head pose a rotation +
translation animation of the same node. glTF is in metres: positions are converted from the bank's
units once, here. Everything is stored as float32, as glTF requires.
"""

from __future__ import annotations

import base64
import os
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
        anim = g.Animation(name=f"{name}_take", samplers=[], channels=[])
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

def _buffers(doc: g.GLTF2, path: Path) -> list[bytes]:
    out = []
    for i, b in enumerate(doc.buffers):
        if b.uri is None:
            data = doc.binary_blob()
            if data is None:
                raise FacebankError(f"{path}: buffers[{i}] has no uri and the file has no binary chunk")
        elif b.uri.startswith("data:"):
            data = base64.b64decode(b.uri.split(",", 1)[1])
        else:
            from urllib.parse import unquote

            src = path.parent / unquote(b.uri)
            if not src.exists():
                raise FacebankError(f"{path}: buffers[{i}].uri {b.uri!r} not found next to the file")
            data = src.read_bytes()
        if len(data) < (b.byteLength or 0):
            raise FacebankError(f"{path}: buffers[{i}] holds {len(data)} bytes, byteLength says {b.byteLength}")
        out.append(data)
    return out


def _read_view(doc, bufs, path, view_index, dtype, width, count, offset):
    bv = doc.bufferViews[view_index]
    raw = bufs[bv.buffer]
    itemsize = np.dtype(dtype).itemsize
    stride = bv.byteStride or itemsize * width
    start = (bv.byteOffset or 0) + (offset or 0)
    need = stride * (count - 1) + itemsize * width if count else 0
    if start + need > (bv.byteOffset or 0) + bv.byteLength or start + need > len(raw):
        raise FacebankError(f"{path}: bufferViews[{view_index}] is too short for {count} elements")
    arr = np.ndarray((count, width), dtype=dtype, buffer=raw, offset=start, strides=(stride, itemsize))
    return arr.copy()


def _read_accessor(doc: g.GLTF2, bufs: list[bytes], path: Path, index: int) -> np.ndarray:
    """Accessor ``index`` as a (count, width) array; float for float or normalized data."""
    acc = doc.accessors[index]
    dtype = _DTYPES.get(acc.componentType)
    if dtype is None or acc.type not in _WIDTH:
        raise FacebankError(f"{path}: accessors[{index}] has componentType {acc.componentType} / type "
                            f"{acc.type!r}, which facebank does not read")
    width = _WIDTH[acc.type]
    if acc.bufferView is not None:
        arr = _read_view(doc, bufs, path, acc.bufferView, dtype, width, acc.count, acc.byteOffset)
    else:
        arr = np.zeros((acc.count, width), dtype)
    if acc.sparse is not None and acc.sparse.count:
        sp = acc.sparse
        idx = _read_view(doc, bufs, path, sp.indices.bufferView, _DTYPES[sp.indices.componentType], 1,
                         sp.count, sp.indices.byteOffset)[:, 0].astype(np.int64)
        vals = _read_view(doc, bufs, path, sp.values.bufferView, dtype, width, sp.count, sp.values.byteOffset)
        if len(idx) and (idx.max() >= acc.count):
            raise FacebankError(f"{path}: accessors[{index}].sparse.indices go beyond its count {acc.count}")
        arr[idx] = vals
    if acc.normalized and dtype is not np.float32:
        info = np.iinfo(dtype)
        arr = np.maximum(arr.astype(np.float32) / info.max, -1.0)
    return arr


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


def read_bank_gltf(path: str | os.PathLike, *, units: str = "cm", mesh: int | str | None = None) -> Bank:
    """Read a bank from the morph targets of a glTF / GLB mesh.

    Parameters
    ----------
    path : .glb or .gltf file
    units : str
        Units of the returned bank; glTF positions (metres) are converted.
    mesh : int or str, optional
        Index or name of the mesh; default the first mesh with morph targets.

    Returns a Bank: the mesh's POSITION as the neutral, each target's POSITION as an expression delta,
    named from ``mesh.extras.targetNames`` (``target_<i>`` where absent). All triangle primitives of the
    mesh are merged; node transforms are ignored (positions are mesh-local). Polygons and bounds written
    by ``write_gltf`` (``extras.facebank``) come back as they were.
    """
    path = Path(path)
    if not path.exists():
        raise FacebankError(f"{path}: file not found")
    scale = unit_scale("m", units, where=f"{path}: units")
    try:
        doc = g.GLTF2().load(str(path))
    except Exception as exc:  # pygltflib raises bare exceptions for broken JSON / chunks
        raise FacebankError(f"{path}: not a readable glTF/GLB file ({type(exc).__name__}: {exc})") from None
    if doc is None or not doc.meshes:
        raise FacebankError(f"{path}: the file has no meshes")
    if doc.extensionsRequired:
        # Draco / meshopt compressed geometry has no plain accessor data to read
        raise FacebankError(f"{path}: extensionsRequired {doc.extensionsRequired}: facebank reads "
                            "uncompressed glTF only (re-export without compression)")
    if mesh is None:
        mi = next((i for i, m in enumerate(doc.meshes) if any(p.targets for p in m.primitives)), 0)
    elif isinstance(mesh, str):
        names = [m.name for m in doc.meshes]
        if mesh not in names:
            raise FacebankError(f"{path}: no mesh named {mesh!r} (meshes: {', '.join(map(str, names))})")
        mi = names.index(mesh)
    else:
        if not 0 <= mesh < len(doc.meshes):
            raise FacebankError(f"{path}: mesh index {mesh} outside 0..{len(doc.meshes) - 1}")
        mi = mesh
    m = doc.meshes[mi]
    where = f"{path}: meshes[{mi}]"
    bufs = _buffers(doc, path)
    n_targets = {len(p.targets or []) for p in m.primitives}
    if len(n_targets) != 1:
        raise FacebankError(f"{where}: primitives have different numbers of morph targets {sorted(n_targets)}")
    n = n_targets.pop()

    neutral, deltas, tris, uvs = [], [], [], []
    seen: dict[int, int] = {}  # POSITION accessor -> vertex offset, for primitives sharing vertices
    offset = 0
    for pi, p in enumerate(m.primitives):
        if p.mode not in (None, 4):
            raise FacebankError(f"{where}.primitives[{pi}]: mode {p.mode}, expected 4 (triangles)")
        if p.attributes.POSITION is None:
            raise FacebankError(f"{where}.primitives[{pi}]: no POSITION attribute")
        pa = p.attributes.POSITION
        if pa in seen:
            base = seen[pa]
            count = doc.accessors[pa].count
        else:
            base = seen[pa] = offset
            pos = _read_accessor(doc, bufs, path, pa)
            count = len(pos)
            offset += count
            neutral.append(pos)
            d = np.zeros((n, count, 3), np.float32)
            for ti, t in enumerate(p.targets or []):
                ta = t.get("POSITION") if isinstance(t, dict) else t.POSITION  # pygltflib reads dicts
                if ta is None:
                    raise FacebankError(f"{where}.primitives[{pi}].targets[{ti}]: no POSITION")
                d[ti] = _read_accessor(doc, bufs, path, ta)
            deltas.append(d)
            uv = None
            if p.attributes.TEXCOORD_0 is not None:
                uv = _read_accessor(doc, bufs, path, p.attributes.TEXCOORD_0).astype(np.float32)
                uv[:, 1] = 1.0 - uv[:, 1]
            uvs.append(uv)
        idx = (_read_accessor(doc, bufs, path, p.indices)[:, 0].astype(np.int64) if p.indices is not None
               else np.arange(count))
        if len(idx) % 3:
            raise FacebankError(f"{where}.primitives[{pi}]: {len(idx)} indices is not a multiple of 3")
        if len(idx) and idx.max() >= count:
            raise FacebankError(f"{where}.primitives[{pi}]: index {int(idx.max())} beyond {count} vertices")
        tris.append(idx.reshape(-1, 3) + base)

    extras = m.extras or {}
    names = extras.get("targetNames") or (m.primitives[0].extras or {}).get("targetNames")
    if not isinstance(names, list) or len(names) != n:
        names = [f"target_{i}" for i in range(n)]
    tri = np.concatenate(tris).astype(np.int32) if tris else np.zeros((0, 3), np.int32)
    fb = extras.get("facebank") or {}
    if fb.get("faceSizes"):
        sizes = np.repeat([s for s, _ in fb["faceSizes"]], [c for _, c in fb["faceSizes"]]).astype(np.int32)
        fverts = _unfan(sizes, tri, path)
    else:
        sizes = np.full(len(tri), 3, np.int32)
        fverts = tri.reshape(-1)
    uv_all = None
    if all(u is not None for u in uvs):
        uv_all = np.concatenate(uvs)
    s32 = np.float32(scale) if scale != 1.0 else None
    neu = np.concatenate(neutral).astype(np.float32)
    dl = np.concatenate(deltas, axis=1)
    if s32 is not None:
        neu = (neu.astype(np.float64) * scale).astype(np.float32)
        dl = (dl.astype(np.float64) * scale).astype(np.float32)
    return Bank(names=tuple(str(x) for x in names), neutral=neu, deltas=dl, face_sizes=sizes,
                face_vertices=fverts, lo=fb.get("lo"), hi=fb.get("hi"), rest=fb.get("rest"),
                uvs=uv_all, source=str(path))
