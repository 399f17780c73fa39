"""Avatar-like glTF files for the reader tests, written with pygltflib: several meshes with ARKit-named
morph targets (face, teeth, an eye, hair without targets, a prop with targets of its own) under node
transforms, optionally with KHR_mesh_quantization positions, a texture-only required extension, or
VRM 0.x / 1.0 expressions. ``build_avatar`` returns the file and the expected bank in world metres."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pygltflib as g

FLOAT, SHORT, U16 = 5126, 5122, 5123


def _trs(t=(0, 0, 0), r=(0, 0, 0, 1), s=(1, 1, 1)) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(r).as_matrix() * np.asarray(s, float)[None, :]
    m[:3, 3] = t
    return m


@dataclass
class Part:
    name: str
    positions: np.ndarray          # (V, 3) mesh-local
    tris: np.ndarray               # (F, 3)
    targets: dict                  # name -> (V, 3) local deltas
    t: tuple = (0, 0, 0)
    r: tuple = (0, 0, 0, 1)
    s: tuple = (1, 1, 1)
    parent: int | None = None      # index of the parent part's node


def default_parts() -> list[Part]:
    rng = np.random.default_rng(7)
    ys, xs = np.mgrid[0:4, 0:4]
    face = np.stack([xs.ravel(), ys.ravel(), np.zeros(16)], 1) * 0.01
    ftris = np.array([[j * 4 + i, j * 4 + i + 1, (j + 1) * 4 + i + 1] for j in range(3) for i in range(3)]
                     + [[j * 4 + i, (j + 1) * 4 + i + 1, (j + 1) * 4 + i] for j in range(3) for i in range(3)])
    face_t = {n: rng.normal(scale=0.002, size=(16, 3))
              for n in ("jawOpen", "eyeBlinkLeft", "mouthSmileLeft", "viseme_aa")}
    teeth = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.005, 0], [0.01, 0.005, 0]], float)
    teeth_t = {"jawOpen": rng.normal(scale=0.001, size=(4, 3)), "mouthSmileLeft": rng.normal(scale=0.001, size=(4, 3))}
    eye = np.array([[0, 0, 0], [0.0001, 0, 0], [0, 0.0001, 0]], float)
    eye_t = {"eyeLookUpLeft": rng.normal(scale=0.00002, size=(3, 3)), "eyeBlinkLeft": rng.normal(scale=0.00002, size=(3, 3))}
    hair = np.array([[0, 0, 0.02], [0.01, 0, 0.02], [0, 0.01, 0.02]], float)
    prop = np.array([[0.1, 0, 0], [0.11, 0, 0], [0.1, 0.01, 0]], float)
    return [
        Part("Head", face, ftris, face_t, t=(0, 1.5, 0), s=(2, 2, 2)),
        Part("Teeth", teeth, np.array([[0, 1, 2], [1, 3, 2]]), teeth_t, t=(0.005, 0.002, 0.001), parent=0),
        Part("EyeLeft", eye, np.array([[0, 1, 2]]), eye_t, t=(0.01, 1.55, 0.01),
             r=(0, 0.3826834, 0, 0.9238795), s=(100, 100, 100)),
        Part("Hair", hair, np.array([[0, 1, 2]]), {}),
        Part("Prop", prop, np.array([[0, 1, 2]]), {"wiggle": rng.normal(scale=0.001, size=(3, 3))}),
    ]


def world_of(parts: list[Part], i: int) -> np.ndarray:
    p = parts[i]
    local = _trs(p.t, p.r, p.s)
    return local if p.parent is None else world_of(parts, p.parent) @ local


def build_avatar(path: Path, parts: list[Part] | None = None, *, quantized: bool = False,
                 required: tuple[str, ...] = (), vrm: str | None = None, target_names: bool = True) -> list[Part]:
    """Write ``parts`` as a GLB (or .vrm) at ``path``; returns the parts (with their ground truth)."""
    parts = default_parts() if parts is None else parts
    doc = g.GLTF2(asset=g.Asset(version="2.0", generator="avatar-test"))
    blob = bytearray()

    def view(arr: np.ndarray) -> int:
        while len(blob) % 4:
            blob.append(0)
        data = np.ascontiguousarray(arr).tobytes()
        doc.bufferViews.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data)))
        blob.extend(data)
        return len(doc.bufferViews) - 1

    def accessor(arr: np.ndarray, ctype: int, kind: str, normalized: bool = False, minmax: bool = False) -> int:
        acc = g.Accessor(bufferView=view(arr), componentType=ctype, count=len(arr), type=kind,
                         normalized=normalized or None)
        if minmax:
            acc.min = arr.min(axis=0).astype(float).tolist()
            acc.max = arr.max(axis=0).astype(float).tolist()
        doc.accessors.append(acc)
        return len(doc.accessors) - 1

    for p in parts:
        if quantized:
            # gltfpack-style: positions as normalized uint16 over the part's box, targets as normalized
            # int16 of the same extent, and the node's transform carrying the offset and the extent
            assert p.parent is None, "quantized parts must be roots"
            o = p.positions.min(axis=0)
            ext = float(max(np.ptp(p.positions, axis=0).max(), *(np.abs(d).max() for d in p.targets.values()), 1e-9))
            q = np.round((p.positions - o) / ext * 65535).astype("<u2")
            pa = accessor(q, U16, "VEC3", normalized=True, minmax=True)
            targets = []
            for n, d in p.targets.items():
                qd = np.clip(np.round(d / ext * 32767), -32767, 32767).astype("<i2")
                p.targets[n] = qd.astype(float) / 32767
                targets.append({"POSITION": accessor(qd, SHORT, "VEC3", normalized=True)})
            m = _trs(p.t, p.r, p.s)
            p.t = tuple(m[:3, 3] + m[:3, :3] @ o)
            p.s = tuple(np.asarray(p.s, float) * ext)
            p.positions = q.astype(float) / 65535
        else:
            pa = accessor(p.positions.astype(np.float32), FLOAT, "VEC3", minmax=True)
            targets = [{"POSITION": accessor(d.astype(np.float32), FLOAT, "VEC3", minmax=True)}
                       for d in p.targets.values()]
        ia = accessor(p.tris.reshape(-1).astype("<u2"), U16, "SCALAR")
        prim = g.Primitive(attributes=g.Attributes(POSITION=pa), indices=ia, mode=4, targets=targets or None)
        extras = {"targetNames": list(p.targets)} if (p.targets and target_names) else {}
        doc.meshes.append(g.Mesh(name=p.name, primitives=[prim], extras=extras or None))
    for i, p in enumerate(parts):
        doc.nodes.append(g.Node(name=p.name + "_node", mesh=i, translation=list(p.t), rotation=list(p.r),
                                scale=list(p.s)))
    for i, p in enumerate(parts):
        if p.parent is not None:
            doc.nodes[p.parent].children = (doc.nodes[p.parent].children or []) + [i]
    doc.scenes.append(g.Scene(nodes=[i for i, p in enumerate(parts) if p.parent is None]))
    doc.scene = 0
    if required:
        doc.extensionsRequired = list(required)
        doc.extensionsUsed = list(required)
        doc.images.append(g.Image(uri="skin.webp"))
        doc.textures.append(g.Texture(source=0, extensions={r: {"source": 0} for r in required}))
    if quantized:
        doc.extensionsRequired = (doc.extensionsRequired or []) + ["KHR_mesh_quantization"]
        doc.extensionsUsed = (doc.extensionsUsed or []) + ["KHR_mesh_quantization"]
    if vrm == "0":
        doc.extensionsUsed = (doc.extensionsUsed or []) + ["VRM"]
        doc.extensions = {"VRM": {"specVersion": "0.0", "blendShapeMaster": {"blendShapeGroups": [
            {"name": "A", "presetName": "a", "binds": [{"mesh": 0, "index": 3, "weight": 100}]},
            {"name": "Joy", "presetName": "joy", "binds": [{"mesh": 0, "index": 0, "weight": 50},
                                                           {"mesh": 1, "index": 1, "weight": 100}]},
            {"name": "Neutral", "presetName": "neutral", "binds": []},
        ]}}}
    elif vrm == "1":
        doc.extensionsUsed = (doc.extensionsUsed or []) + ["VRMC_vrm"]
        doc.extensions = {"VRMC_vrm": {"specVersion": "1.0", "expressions": {
            "preset": {"aa": {"morphTargetBinds": [{"node": 0, "index": 3, "weight": 1.0}]},
                       "happy": {"morphTargetBinds": [{"node": 0, "index": 0, "weight": 0.5},
                                                      {"node": 1, "index": 1, "weight": 1.0}]}},
            "custom": {"smirk": {"morphTargetBinds": [{"node": 0, "index": 2, "weight": 0.25}]}}}}}
    while len(blob) % 4:
        blob.append(0)
    doc.buffers.append(g.Buffer(byteLength=len(blob)))
    doc.set_binary_blob(bytes(blob))
    path = Path(path)
    glb = b"".join(doc.save_to_bytes())
    path.write_bytes(glb)
    return parts


def expected(parts: list[Part], use: list[int], names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """The joined bank in world metres: neutral (V, 3) and deltas (N, V, 3) for the parts ``use``."""
    neutral, deltas = [], []
    for i in use:
        m = world_of(parts, i)
        p = parts[i]
        neutral.append(p.positions @ m[:3, :3].T + m[:3, 3])
        deltas.append(np.stack([(p.targets[n] if n in p.targets else np.zeros_like(p.positions)) @ m[:3, :3].T
                                for n in names]))
    return np.concatenate(neutral), np.concatenate(deltas, axis=1)
