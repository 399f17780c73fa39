"""A take as an animation of the user's own avatar: the avatar file unchanged, plus the solved weights.

The export end for banks read from a glTF / GLB / VRM avatar (``read_bank_gltf``). Instead of a new GLB
of the bank, the avatar's JSON and buffers are copied as they are — every mesh, material, texture, skin,
node and extension — and one animation is appended: a ``weights`` channel for every node whose mesh
carries targets named like the solved expressions (face, teeth, eyes: matched by target name, or through
the VRM expressions the bank was read from), and the head pose as rotation + translation of the head
node (the bank's mesh nodes, or a named neck/head bone for a skinned avatar). ``write_avatar_json``
writes the same animation keyed by node and target names, for a tool that applies it to the avatar.
Values are stored as float32, as glTF requires; poses are composed in float64.
"""

from __future__ import annotations

import json
import mimetypes
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence
from urllib.parse import unquote

import numpy as np

from ..errors import FacebankError
from ..take import unit_scale
from .gltf import _Doc, _local_matrix, _vrm_expressions, _world_matrices

__all__ = ["AvatarAnimation", "avatar_source", "avatar_animation", "write_avatar_glb", "write_avatar_json"]

_AVATAR_SUFFIXES = (".glb", ".gltf", ".vrm")


def avatar_source(bank) -> Path | None:
    """The avatar file a bank was read from (``Bank.source``), or None: a bank of OBJs, a demo bank,
    or a GLB that facebank wrote itself (that one is the bank, not a user's avatar)."""
    src = Path(str(getattr(bank, "source", "")))
    if src.suffix.lower() not in _AVATAR_SUFFIXES or not src.is_file():
        return None
    try:
        gen = str(_Doc(src).js.get("asset", {}).get("generator", ""))
    except FacebankError:
        return None
    return None if gen.startswith("facebank") else src


@dataclass(frozen=True, eq=False)
class AvatarAnimation:
    """The solved take mapped onto an avatar's nodes, before it is written.

    Attributes
    ----------
    times : ndarray of shape (T,), float64, seconds
    weights : tuple of (node index, ndarray of shape (T, M) float32)
        One entry per node whose mesh carries at least one solved target; M the mesh's target count.
        A target the bank does not drive keeps the mesh's default weight.
    head_nodes : tuple of int
        The nodes the head pose animates (empty without a pose).
    rotations, translations : tuple of ndarray (T, 4) xyzw / (T, 3) metres, one per head node
        The nodes' local rotation and translation per frame (their scale stays as it is).
    driven : tuple of str
        The bank's expressions that reached at least one target.
    """

    times: np.ndarray
    weights: tuple[tuple[int, np.ndarray], ...]
    head_nodes: tuple[int, ...]
    rotations: tuple[np.ndarray, ...]
    translations: tuple[np.ndarray, ...]
    driven: tuple[str, ...]


def _target_names(doc: _Doc, mi: int) -> list[str]:
    mesh = doc.item("meshes", mi, f"meshes[{mi}]")
    prims = mesh.get("primitives") if isinstance(mesh.get("primitives"), list) else []
    n = max((len(p.get("targets") or []) for p in prims if isinstance(p, dict)), default=0)
    names = (mesh.get("extras") or {}).get("targetNames") if isinstance(mesh.get("extras"), dict) else None
    if isinstance(names, list) and len(names) == n and all(isinstance(x, str) for x in names):
        return list(names)
    return [f"target_{i}" for i in range(n)]  # read_bank_gltf's names for unnamed targets


def _parents(doc: _Doc) -> list[int]:
    nodes = doc.list("nodes")
    parent = [-1] * len(nodes)
    for i, node in enumerate(nodes):
        for c in node.get("children", []) or []:
            parent[c] = i
    return parent


def _find_node(doc: _Doc, name: str) -> int:
    names = [n.get("name") for n in doc.list("nodes")]
    if name not in names:
        from ..errors import did_you_mean

        raise FacebankError(f"{doc.path}: head_node: no node named {name!r}"
                            f"{did_you_mean(name, [n for n in names if isinstance(n, str)])}")
    return names.index(name)


def _default_head(doc: _Doc, mesh_nodes: list[int], parent: list[int]) -> list[int]:
    """The VRM humanoid head bone; else, for a skinned avatar, a joint named ...head; else the bank's
    mesh nodes less those under another of them."""
    ext = doc.js.get("extensions") or {}
    bones = ((ext.get("VRMC_vrm") or {}).get("humanoid") or {}).get("humanBones") or {}
    if isinstance(bones.get("head"), dict) and isinstance(bones["head"].get("node"), int):
        return [bones["head"]["node"]]
    for b in ((ext.get("VRM") or {}).get("humanoid") or {}).get("humanBones") or []:
        if isinstance(b, dict) and b.get("bone") == "head" and isinstance(b.get("node"), int):
            return [b["node"]]
    nodes = doc.list("nodes")
    skins = [nodes[n]["skin"] for n in mesh_nodes if isinstance(nodes[n].get("skin"), int)]
    if skins:
        joints = [j for s in dict.fromkeys(skins) for j in doc.list("skins")[s].get("joints", [])]
        heads = [j for j in joints if str(nodes[j].get("name", "")).lower().split(":")[-1].endswith("head")]
        if heads:
            return heads[:1]
        raise FacebankError(f"{doc.path}: the avatar is skinned and no joint is named like 'head': name the "
                            "head or neck bone (head_node=) to carry the head pose")

    def under(n: int, others: set[int]) -> bool:
        p = parent[n]
        while p != -1:
            if p in others:
                return True
            p = parent[p]
        return False

    s = set(mesh_nodes)
    return [n for n in mesh_nodes if not under(n, s)]


def _quat(r: np.ndarray) -> np.ndarray:
    """Rotation parts (T, 3, 3), possibly scaled -> sign-continuous unit quaternions (T, 4) xyzw."""
    from scipy.spatial.transform import Rotation

    u, _, vt = np.linalg.svd(r)  # the nearest rotation: a non-uniform parent scale leaves shear
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, 2] *= d[:, None]
    q = Rotation.from_matrix(u @ vt).as_quat()
    flip = np.cumsum(np.concatenate([[0], (np.einsum("ti,ti->t", q[1:], q[:-1]) < 0).astype(int)])) % 2
    q[flip == 1] *= -1
    return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)


def avatar_animation(source: str | os.PathLike, names: Sequence[str], weights: np.ndarray, times: np.ndarray,
                     *, head_pose: np.ndarray | None = None, units: str = "cm",
                     head_node: str | None = None) -> AvatarAnimation:
    """Map a take onto the nodes of the avatar ``source``.

    Parameters
    ----------
    source : the avatar file (.glb, .gltf, .vrm)
    names : sequence of N str
        The bank's expression names: morph target names, or VRM expression names for a bank read from
        a VRM's expressions (each target then gets sum_e w_e * bind weight).
    weights : ndarray of shape (T, N)
    times : ndarray of shape (T,), seconds, strictly increasing
    head_pose : ndarray of shape (T, 4, 4), optional
        x_t = R_t x + t_t on the bank's positions (world coordinates of the avatar, ``units``).
    head_node : str, optional
        The node (a neck or head bone) carrying the head pose; default see ``_default_head``.
    """
    path = Path(source)
    doc = _Doc(path)
    scale = unit_scale(units, "m", where=f"{path}: units")
    w = np.asarray(weights, dtype=np.float64)
    nodes = doc.list("nodes")
    vrm = _vrm_expressions(doc) or []
    vrm_names = {e for e, _ in vrm}
    col = {n: i for i, n in enumerate(names)}
    use_vrm = bool(vrm_names & set(names))
    driven: set[str] = set()
    out_w = []
    mesh_nodes = []
    for ni, node in enumerate(nodes):
        mi = node.get("mesh")
        if not isinstance(mi, int):
            continue
        tnames = _target_names(doc, mi)
        if not tnames:
            continue
        default = doc.item("meshes", mi, f"meshes[{mi}]").get("weights")
        base = np.asarray(default if isinstance(default, list) and len(default) == len(tnames)
                          else np.zeros(len(tnames)), dtype=np.float64)
        vals = np.tile(base, (len(w), 1))
        hit = False
        if use_vrm:
            touched = np.zeros(len(tnames), bool)
            acc = np.zeros_like(vals)
            for ename, binds in vrm:
                if ename not in col:
                    continue
                for kind, idx, ti, bw in binds:
                    if ((kind == "mesh" and idx == mi) or (kind == "node" and idx == ni)) and ti < len(tnames):
                        acc[:, ti] += w[:, col[ename]] * bw
                        touched[ti] = True
                        driven.add(ename)
            vals[:, touched] = acc[:, touched]
            hit = bool(touched.any())
        else:
            for ti, tn in enumerate(tnames):
                if tn in col:
                    vals[:, ti] = w[:, col[tn]]
                    driven.add(tn)
                    hit = True
        if hit:
            out_w.append((ni, vals.astype(np.float32)))
            mesh_nodes.append(ni)
    if not out_w:
        raise FacebankError(f"{path}: no mesh of the avatar has a target named like the bank's expressions "
                            f"({', '.join(list(names)[:6])}...)")
    heads: list[int] = []
    rots, trans = [], []
    if head_pose is not None:
        parent = _parents(doc)
        heads = [_find_node(doc, head_node)] if head_node else _default_head(doc, mesh_nodes, parent)
        world, _ = _world_matrices(doc)
        m = np.asarray(head_pose, dtype=np.float64).copy()
        m[:, :3, 3] *= scale
        for h in heads:
            p = world[parent[h]] if parent[h] != -1 else np.eye(4)
            local = _local_matrix(doc, nodes[h], f"nodes[{h}]")
            # the node's world W = P L becomes M_t W: L_t = P^-1 M_t P L (scale of L kept)
            lt = np.einsum("ij,tjk,kl->til", np.linalg.inv(p) @ np.eye(4), m, p @ local)
            s = np.asarray(nodes[h].get("scale", [1.0, 1.0, 1.0]), dtype=np.float64)
            if "matrix" in nodes[h]:
                s = np.linalg.norm(local[:3, :3], axis=0)
            rots.append(_quat(lt[:, :3, :3] / s[None, None, :]))
            trans.append(lt[:, :3, 3].astype(np.float32))
    return AvatarAnimation(times=np.asarray(times, dtype=np.float64), weights=tuple(out_w),
                           head_nodes=tuple(heads), rotations=tuple(rots), translations=tuple(trans),
                           driven=tuple(n for n in names if n in driven))


def _rate(times: np.ndarray) -> float | None:
    if len(times) < 2:
        return None
    return float(1.0 / np.median(np.diff(times)))


def _gathered(doc: _Doc) -> tuple[dict, bytearray]:
    """The avatar's JSON with every buffer joined into one (GLB buffer 0) and external images embedded."""
    js = json.loads(json.dumps(doc.js))
    blob = bytearray()
    base = []
    for i, _ in enumerate(js.get("buffers", [])):
        while len(blob) % 16:
            blob.append(0)
        base.append(len(blob))
        blob.extend(doc.buffer(i, f"buffers[{i}]")[:js["buffers"][i]["byteLength"]])
    for bv in js.get("bufferViews", []):
        bv["byteOffset"] = base[bv["buffer"]] + bv.get("byteOffset", 0)
        bv["buffer"] = 0
        mo = (bv.get("extensions") or {}).get("EXT_meshopt_compression")
        if isinstance(mo, dict) and isinstance(mo.get("buffer"), int):
            mo["byteOffset"] = base[mo["buffer"]] + mo.get("byteOffset", 0)
            mo["buffer"] = 0
    for ii, img in enumerate(js.get("images", [])):
        uri = img.get("uri")
        if not isinstance(uri, str):
            continue
        if uri.startswith("data:"):
            import base64

            head, _, payload = uri.partition(",")
            data, mime = base64.b64decode(payload), head[5:].split(";")[0]
        else:
            src = path_of(doc, uri)
            if not src.is_file():
                raise FacebankError(f"{doc.path}: images[{ii}].uri: {uri!r} not found next to the file")
            data, mime = src.read_bytes(), mimetypes.guess_type(src.name)[0] or "application/octet-stream"
        del img["uri"]
        img["bufferView"] = _append_view(js, blob, data)
        img["mimeType"] = mime
    return js, blob


def path_of(doc: _Doc, uri: str) -> Path:
    return doc.path.parent / unquote(uri)


def _append_view(js: dict, blob: bytearray, data: bytes) -> int:
    while len(blob) % 4:
        blob.append(0)
    js.setdefault("bufferViews", []).append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)})
    blob.extend(data)
    return len(js["bufferViews"]) - 1


def _append_accessor(js: dict, blob: bytearray, arr: np.ndarray, kind: str, minmax: bool = False) -> int:
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    acc = {"bufferView": _append_view(js, blob, arr.tobytes()), "componentType": 5126,
           "count": int(arr.shape[0] if kind != "SCALAR" else arr.size), "type": kind}
    if minmax:
        flat = arr.reshape(acc["count"], -1)
        acc["min"], acc["max"] = flat.min(axis=0).tolist(), flat.max(axis=0).tolist()
    js.setdefault("accessors", []).append(acc)
    return len(js["accessors"]) - 1


def write_avatar_glb(path: str | os.PathLike, source: str | os.PathLike, anim: AvatarAnimation, *,
                     name: str = "take") -> Path:
    """Write the avatar ``source`` unchanged plus ``anim`` as one animation named ``name`` (a GLB).

    The JSON is copied field by field (unknown fields and extensions included); buffers are joined into
    the GLB's binary chunk (a .gltf's external buffers and images are embedded, so the file stands
    alone); a head node given as a ``matrix`` gets the same transform as translation/rotation/scale, as
    glTF requires of animated nodes. The animation's ``extras.facebank`` carries the take's sample rate
    (``fps``) and ``frames``, so an importer can set its scene rate and range.
    """
    path = Path(path)
    if path.suffix.lower() not in (".glb", ".vrm"):
        raise FacebankError(f"{path}: expected a .glb or .vrm file name, got {path.suffix or 'no suffix'!r}")
    doc = _Doc(Path(source))
    js, blob = _gathered(doc)
    t = anim.times.astype(np.float32)
    samplers, channels = [], []
    t_acc = _append_accessor(js, blob, t, "SCALAR", minmax=True)

    def channel(node: int, target: str, values: np.ndarray, kind: str) -> None:
        samplers.append({"input": t_acc, "output": _append_accessor(js, blob, values, kind),
                         "interpolation": "LINEAR"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": target}})

    for ni, vals in anim.weights:
        channel(ni, "weights", vals.reshape(-1), "SCALAR")
    for ni, q, tr in zip(anim.head_nodes, anim.rotations, anim.translations):
        node = js["nodes"][ni]
        if "matrix" in node:
            local = _local_matrix(doc, doc.js["nodes"][ni], f"nodes[{ni}]")
            s = np.linalg.norm(local[:3, :3], axis=0)
            del node["matrix"]
            node["translation"] = local[:3, 3].tolist()
            node["rotation"] = _quat((local[:3, :3] / s)[None])[0].astype(float).tolist()
            node["scale"] = s.tolist()
        channel(ni, "rotation", q, "VEC4")
        channel(ni, "translation", tr, "VEC3")
    extras = {"facebank": {"frames": int(len(t))}}
    rate = _rate(anim.times)
    if rate is not None:
        extras["facebank"]["fps"] = rate
    js.setdefault("animations", []).append({"name": name, "samplers": samplers, "channels": channels,
                                            "extras": extras})
    while len(blob) % 4:
        blob.append(0)
    js["buffers"] = [{"byteLength": len(blob)}]
    text = json.dumps(js, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    data = (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<II", len(text), 0x4E4F534A) + text
            + struct.pack("<II", len(blob), 0x004E4942) + bytes(blob))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


def write_avatar_json(path: str | os.PathLike, source: str | os.PathLike, anim: AvatarAnimation) -> Path:
    """The animation alone, keyed by names, to apply to the avatar in any tool::

        {"avatar": "face.glb", "fps": 60.0, "times": [T seconds],
         "nodes": {"<node name>": {"mesh": "<mesh name>", "targetNames": [M names],
                                   "weights": [T lists of M]}},
         "head": {"<node name>": {"translation": [T x 3, metres, local], "rotation": [T x 4, xyzw, local]}}}

    Node names come from the avatar (``node<i>`` for an unnamed node).
    """
    path = Path(path)
    doc = _Doc(Path(source))
    nodes = doc.list("nodes")

    def nname(i: int) -> str:
        n = nodes[i].get("name")
        return n if isinstance(n, str) and n else f"node{i}"

    out = {"avatar": Path(source).name, "fps": _rate(anim.times), "times": anim.times.round(6).tolist(),
           "nodes": {}, "head": {}}
    for ni, vals in anim.weights:
        mi = nodes[ni]["mesh"]
        out["nodes"][nname(ni)] = {"mesh": doc.list("meshes")[mi].get("name", f"mesh{mi}"),
                                   "targetNames": _target_names(doc, mi),
                                   "weights": np.round(vals.astype(np.float64), 6).tolist()}
    for ni, q, tr in zip(anim.head_nodes, anim.rotations, anim.translations):
        out["head"][nname(ni)] = {"translation": np.round(tr.astype(np.float64), 7).tolist(),
                                  "rotation": np.round(q.astype(np.float64), 7).tolist()}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out))
    return path
