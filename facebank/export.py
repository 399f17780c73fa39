"""Exports of a solved take: weights (CSV, JSON), the animated character (GLB/glTF) and OBJ sequences.

The last stage of the offline path: ``retarget`` gives weights (T, N), times and a head pose; this module
writes them in the formats an animator opens (Blender, Unreal, three.js, Maya via OBJ sequences). It only
wires the writers in ``facebank.formats`` together; it validates its arguments once, here.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from .bank import Bank
from .errors import FacebankError
from .take import unit_scale

__all__ = ["write_solved_take", "parse_frames", "write_obj_sequence", "write_rig_obj_sequence", "rig_export_parts", "rig_face_bank", "export_take", "write_confidence_csv",
           "head_pose_in_model", "model_head_pose", "require_formats", "FORMATS"]

Format = Literal["csv", "json", "glb", "gltf", "obj", "fbx", "usd", "usda"]
#: The formats ``export_take`` writes.
FORMATS: tuple[str, ...] = ("csv", "json", "glb", "gltf", "obj", "fbx", "usd", "usda")


def _weights(bank: Bank, weights, where: str = "weights") -> np.ndarray:
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim == 1:
        w = w[None]
    if w.ndim != 2 or w.shape[1] != bank.n_expressions:
        raise FacebankError(f"{where}: expected shape (T, {bank.n_expressions}) for the bank's "
                            f"{bank.n_expressions} expressions, got {np.shape(weights)}")
    if not np.isfinite(w).all():
        raise FacebankError(f"{where}: contains NaN or infinite values")
    return w


def _frames(frames, t: int, where: str = "frames") -> list[int]:
    if frames is None:
        return list(range(t))
    idx = [int(f) for f in np.atleast_1d(np.asarray(frames))]
    bad = [f for f in idx if not 0 <= f < t]
    if bad:
        raise FacebankError(f"{where}: frame {bad[0]} outside 0..{t - 1}")
    return idx


def head_pose_in_model(head_pose: np.ndarray, take_points: np.ndarray, model_points: np.ndarray, *,
                       linear: np.ndarray | None = None) -> np.ndarray:
    """Re-express a head pose measured in take coordinates as a rigid motion of the character's mesh.

    Stabilisation measures x_t = R_t x + t_t in the tracker's space, about the tracker's origin (often a
    metre or more from the head); applied to the mesh as it is, a 4 degree nod would swing the head by
    centimetres. Here the pivot is the centroid c of the markers in the take and p of their bound points on
    the mesh: the mesh turns by R_t about p, and p moves as c does.

    Parameters
    ----------
    head_pose : ndarray of shape (T, 4, 4)
        Reference head coordinates -> frame t, take axes, map units (``Retarget.head_pose``).
    take_points : ndarray of shape (K, 3)
        Neutral marker positions in reference head coordinates, map units.
    model_points : ndarray of shape (K, 3)
        The same markers' bound points on the neutral mesh, model units.
    linear : ndarray of shape (3, 3), optional
        Take axes -> model axes (a registration); its rotation part turns R_t, all of it the motion of c.

    Returns
    -------
    ndarray of shape (T, 4, 4), float64: x_t = R'_t x + t'_t on mesh positions, model units, with
    R'_t = Q R_t Q^T and t'_t = p + L (R_t c + t_t - c) - R'_t p (Q the rotation of L = ``linear``).
    """
    pose = np.asarray(head_pose, dtype=np.float64)
    if pose.ndim != 3 or pose.shape[1:] != (4, 4):
        raise FacebankError(f"head_pose: expected shape (T, 4, 4), got {pose.shape}")
    c = np.nanmean(np.asarray(take_points, dtype=np.float64).reshape(-1, 3), axis=0)
    p = np.mean(np.asarray(model_points, dtype=np.float64).reshape(-1, 3), axis=0)
    L = np.eye(3) if linear is None else np.asarray(linear, dtype=np.float64)
    if L.shape != (3, 3) or abs(np.linalg.det(L)) < 1e-12:
        raise FacebankError(f"linear: expected an invertible (3, 3) matrix, got shape {L.shape}")
    u, _, vt = np.linalg.svd(L)
    Q = u @ vt
    if np.linalg.det(Q) < 0:  # a mirroring registration: keep the rotation proper
        Q = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    R = pose[:, :3, :3]
    Rm = np.einsum("ij,tjk,lk->til", Q, R, Q)
    d = (np.einsum("tij,j->ti", R, c) + pose[:, :3, 3] - c) @ L.T
    out = np.tile(np.eye(4), (len(pose), 1, 1))
    out[:, :3, :3] = Rm
    out[:, :3, 3] = p + d - np.einsum("tij,j->ti", Rm, p)
    return out


def model_head_pose(result, bank: Bank, *, linear: np.ndarray | None = None) -> np.ndarray | None:
    """``head_pose_in_model`` for a ``Retarget`` result: the head motion as a mesh transform, or None.

    The pivots are the solved markers' neutral frame (``result.take``, stabilised, reference head
    coordinates) and their bound points on ``bank``'s neutral.
    """
    if result.head_pose is None:
        return None
    take_points = np.asarray(result.neutral, dtype=np.float64)
    ok = np.isfinite(take_points).all(axis=1)
    model_points = result.binding.points(bank.neutral)[ok]
    lin = result.linear if linear is None else linear
    return head_pose_in_model(result.head_pose, take_points[ok], model_points, linear=lin)


def write_obj_sequence(outdir: str | os.PathLike, bank: Bank, weights: np.ndarray, *,
                       frames: Sequence[int] | None = None, stem: str = "frame",
                       progress: bool = False) -> list[Path]:
    """Write the rebuilt mesh E0 + sum_i w_i xi_i of each chosen frame as ``<stem>_<frame>.obj``.

    Parameters
    ----------
    outdir : path
        Created when missing.
    bank : Bank
    weights : ndarray of shape (T, N)
    frames : sequence of int, optional
        Frame indices to write (default all T); file names carry the frame index, zero-padded.
    stem : str
    progress : bool
        Show a progress bar (OBJ text is slow: about 0.1 s a frame for a 26k-vertex head).

    Returns the paths written, in ``frames`` order. Positions are in the bank's units, with the bank's
    original polygons (quads stay quads).
    """
    from .formats.obj import write_obj
    from .rebuild import rebuild

    w = _weights(bank, weights)
    idx = _frames(frames, len(w))
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    width = max(4, len(str(len(w) - 1)))
    it = idx
    if progress and len(idx) > 1:
        from tqdm import tqdm

        it = tqdm(idx, desc="OBJ frames", unit="frame")
    paths = []
    for f in it:
        # the exact dense rebuild: an OBJ frame costs far more to format than to rebuild
        pos = rebuild(bank, w[f])
        paths.append(write_obj(out / f"{stem}_{f:0{width}d}.obj", pos, bank.face_sizes, bank.face_vertices))
    return paths


def write_rig_obj_sequence(outdir: str | os.PathLike, rig, rig_out, *, frames: Sequence[int],
                           progress: bool = False) -> list[Path]:
    """OBJs of a rigged character for the chosen frames: ``frame_<f>.obj`` (the face, with the rigid
    parts of its own mesh moved rigidly), ``<accessory>_<f>.obj`` for each accessory bank, and
    ``<item>_<f>.obj`` for each rigid item with a mesh of its own (glasses).

    rig : facebank.rig.Rig; rig_out : its RigOutput for all T frames (leading axis T).
    """
    from .formats.obj import write_obj
    from .rig import RigOutput

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    t = len(rig_out.face)
    idx = _frames(frames, t)
    width = max(4, len(str(t - 1)))
    it = idx
    if progress and len(idx) > 1:
        from tqdm import tqdm

        it = tqdm(idx, desc="OBJ frames", unit="frame")
    paths = []
    for f in it:
        one = RigOutput(face=rig_out.face[f], accessories={k: v[f] for k, v in rig_out.accessories.items()},
                        transforms={k: v[f] for k, v in rig_out.transforms.items()})
        paths.append(write_obj(out / f"frame_{f:0{width}d}.obj", rig.face_positions(one),
                               rig.bank.face_sizes, rig.bank.face_vertices))
        for acc in rig.graph.accessories:
            write_obj(out / f"{acc.name}_{f:0{width}d}.obj", rig.accessory_positions(one, acc.name),
                      acc.bank.face_sizes, acc.bank.face_vertices)
        for item in rig.rigid:
            if item.vertices is None and item.faces is not None:
                write_obj(out / f"{item.name}_{f:0{width}d}.obj", rig.accessory_positions(one, item.name),
                          np.full(len(item.faces), 3), np.asarray(item.faces).ravel())
    return paths


def rig_export_parts(rig, rig_out) -> tuple[list, list]:
    """What ``formats.gltf.write_gltf`` (and the FBX and USD writers) need of a rigged take beside the face.

    Returns ``accessories`` — (name, bank, weights (T, N_acc)) per accessory bank — and ``rigid`` —
    (name, mesh as a bank without expressions, transforms (T, 4, 4)) per rigid item with a mesh: its own
    (glasses), or the polygons of the face bank's own vertices it moves (ICT-FaceKit's eyeballs), cut out
    of the face by ``rig_face_bank``, so the item's node moves them as the OBJ frames do.
    """
    accessories = [(acc.name, acc.bank, rig_out.accessories[acc.name]) for acc in rig.graph.accessories]
    rigid = []
    for item in rig.rigid:
        if item.vertices is not None:
            own = _own_polygons(rig.bank, item)
            if own is None:
                continue
            sizes, local = own
            uvs = None if rig.bank.uvs is None else rig.bank.uvs[item.vertices]
            mesh = Bank(names=(), neutral=item.rest, deltas=np.zeros((0, len(item.rest), 3)), face_sizes=sizes,
                        face_vertices=local, uvs=uvs, source=item.name)
        elif item.faces is not None:
            faces = np.asarray(item.faces, dtype=np.int32)
            mesh = Bank(names=(), neutral=item.rest, deltas=np.zeros((0, len(item.rest), 3)),
                        face_sizes=np.full(len(faces), 3), face_vertices=faces.ravel(), source=item.name)
        else:
            continue
        rigid.append((item.name, mesh, rig_out.transforms[item.name]))
    return accessories, rigid


def _polygon_membership(bank: Bank, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per polygon of ``bank``: (all corners in ``vertices``, some corner in ``vertices``), bool (F,)."""
    inside = np.zeros(bank.n_vertices, bool)
    inside[vertices] = True
    corner = inside[bank.face_vertices].astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(bank.face_sizes)[:-1]])
    n_in = np.add.reduceat(corner, starts) if len(starts) else np.zeros(0, np.int64)
    return n_in == bank.face_sizes, n_in > 0


def _own_polygons(bank: Bank, item) -> tuple[np.ndarray, np.ndarray] | None:
    """The face polygons wholly made of a rigid item's own vertices, as (sizes, corners indexing
    ``item.vertices``); None when there are none. Polygons that mix item and face vertices stay with the
    face, with a warning: only the OBJ frames move their item corners."""
    whole, some = _polygon_membership(bank, item.vertices)
    mixed = int((some & ~whole).sum())
    if mixed:
        import warnings

        warnings.warn(f"rigid item {item.name!r}: {mixed} polygons join its vertices to the face's; in the "
                      "GLB/FBX/USD they stay with the face (only the OBJ frames move those corners)",
                      UserWarning, stacklevel=3)
    if not whole.any():
        return None
    local = np.full(bank.n_vertices, -1, np.int64)
    local[item.vertices] = np.arange(len(item.vertices))
    keep = np.repeat(whole, bank.face_sizes)
    return bank.face_sizes[whole], local[bank.face_vertices[keep]].astype(np.int32)


def rig_face_bank(rig, bank: Bank) -> Bank:
    """``bank`` without the polygons its rigid items move (``rig_export_parts`` gives them to the items'
    nodes); its vertices, their order and the expressions are kept, so weights and targets still line up."""
    if rig is None or not any(item.vertices is not None for item in rig.rigid):
        return bank
    whole = np.zeros(len(bank.face_sizes), bool)
    for item in rig.rigid:
        if item.vertices is not None:
            whole |= _polygon_membership(bank, item.vertices)[0]
    if not whole.any():
        return bank
    import dataclasses

    keep = np.repeat(~whole, bank.face_sizes)
    return dataclasses.replace(bank, face_sizes=bank.face_sizes[~whole], face_vertices=bank.face_vertices[keep])


def export_take(outdir: str | os.PathLike, bank: Bank, weights: np.ndarray, times: np.ndarray, *,
                head_pose: np.ndarray | None = None,
                formats: Sequence[Format] = ("csv", "json", "glb", "obj"),
                rig=None, rig_out=None, confidence=None,
                arkit: bool = False, obj_frames: Sequence[int] | None = None, name: str = "face",
                stem: str | None = None, units: str = "cm", progress: bool = False,
                head_node: str | None = None) -> dict[str, Path]:
    """Write a solved take in every requested format: the one export of solve, export and replay.

    Parameters
    ----------
    outdir : path
        Created when missing.
    bank : Bank
        The character's face bank, in ``units``.
    weights : ndarray of shape (T, N)
        Expression weights in the bank's order.
    times : ndarray of shape (T,), seconds
    head_pose : ndarray of shape (T, 4, 4), optional
        Rigid motion of the mesh per frame, bank units (``model_head_pose(result, bank)``, not the raw
        ``TakeResult.head_pose``, whose pivot is the tracker's origin); animates the glTF node and is
        written as ``head.csv`` so a re-export of edited weights keeps it.
    formats : sequence of {"csv", "json", "glb", "gltf", "obj", "fbx", "usd", "usda"}
        "fbx" through Blender (``facebank.formats.fbx``, the ``fbx`` extra), "usd" a binary ``.usdc`` and
        "usda" a text ``.usda`` stage (``facebank.formats.usd``, the ``usd`` extra). These key whole
        frames: a take off whole frames is resampled onto them, with a warning saying so.
    rig, rig_out : Rig and its RigOutput for the T frames, optional
        A character's accessories: their weights CSVs, their meshes in the glTF (accessory banks with
        morph targets, rigid items with a mesh as animated child nodes) and per-frame OBJs. With ``rig``
        and no ``rig_out``, the accessories are driven from ``weights`` (a re-export of edited weights).
    confidence : Confidence, optional
        Written as ``confidence.csv`` (share of markers seen, residual, held expressions per frame).
    arkit : bool
        Weights files (csv, json) carry the 52 ARKit names (see ``facebank.names``); shapes without an
        ARKit name keep their own, with a warning; the glTF keeps the bank's own target names.
    obj_frames : sequence of int, optional
        Frames written as OBJ (default all).
    name : str
        Node name in the glTF.
    stem : str, optional
        The glTF file's stem (default ``name``).
    units : str
        The bank's units, for the glTF (metres).
    head_node : str, optional
        For a bank read from an avatar: the node (neck or head bone) that carries the head pose.

    Returns
    -------
    dict label -> path: "csv" ``weights.csv``, "json", "glb"/"gltf" ``<name>.glb``, "fbx" ``<name>.fbx``,
    "usd" ``<name>.usdc``, "usda" ``<name>.usda``, "obj" the folder
    ``obj/``, "head" ``head.csv``, "confidence" ``confidence.csv``, "csv <accessory>" per accessory bank;
    for a bank read from a glTF/GLB/VRM avatar, "glb" is the avatar itself with the take appended
    (``facebank.formats.avatar``) and "avatar json" ``<name>_animation.json`` the same animation keyed by
    node and target names ("gltf" is refused there: the avatar is written whole, as a GLB); "fbx" is that
    avatar through Blender's glTF importer, "usd"/"usda" the bank (its morphing meshes joined).
    """
    fmts = list(dict.fromkeys(formats))
    bad = [f for f in fmts if f not in FORMATS]
    if bad:
        raise FacebankError(f"formats: unknown format {bad[0]!r}, expected some of {', '.join(FORMATS)}")
    require_formats(fmts)
    w = _weights(bank, weights)
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    if t.shape != (len(w),):
        raise FacebankError(f"times: expected {len(w)} values (one per frame), got {t.shape[0]}")
    if head_pose is not None and np.shape(head_pose) != (len(w), 4, 4):
        raise FacebankError(f"head_pose: expected shape ({len(w)}, 4, 4), got {np.shape(head_pose)}")
    obj_idx = _frames(obj_frames, len(w), "obj_frames")
    if rig is not None and rig_out is None:
        rig_out = rig.drive(w)
    if rig is not None and rig.bank.names != bank.names:
        raise FacebankError(f"export: the rig's face bank ({rig.bank.n_expressions} expressions) is not the "
                            f"exported bank ({bank.n_expressions})")
    if arkit and ("csv" in fmts or "json" in fmts):
        from .names import to_arkit

        lost = [n for n in bank.names if to_arkit(n) is None]
        if lost:
            import warnings

            warnings.warn(f"--arkit: {len(lost)} expressions have no ARKit name and are not in the weights "
                          f"files: {', '.join(lost[:8])}{' ...' if len(lost) > 8 else ''} (they stay in the glTF)",
                          UserWarning, stacklevel=2)
    from .formats.avatar import avatar_source

    avatar = avatar_source(bank) if ("glb" in fmts or "gltf" in fmts or "fbx" in fmts) else None
    if avatar is None and head_node is not None and avatar_source(bank) is not None:
        raise FacebankError(f"head_node: {head_node!r} applies to the avatar's GLB or FBX; formats "
                            f"{', '.join(fmts)} have neither")
    if avatar is None and head_node is not None:
        raise FacebankError(f"head_node: {head_node!r} applies to a bank read from an avatar file; "
                            f"{bank.source} is not one")
    if avatar is not None and "gltf" in fmts:
        raise FacebankError(f"formats: 'gltf' for the avatar {avatar.name}: the avatar is written whole as a "
                            "GLB, use 'glb'")
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    from .formats import weights as wf

    accessories, rigid = rig_export_parts(rig, rig_out) if rig is not None else ([], [])
    scene_bank = rig_face_bank(rig, bank)  # the face the GLB, FBX and USD write: its rigid items' polygons cut out
    if "csv" in fmts:
        paths["csv"] = wf.write_weights_csv(out / "weights.csv", bank.names, t, w, arkit=arkit)
        for acc_name, acc_bank, w_acc in accessories:  # teeth, tongue: their own banks, driven by the face
            paths[f"csv {acc_name}"] = wf.write_weights_csv(out / f"weights_{acc_name}.csv", acc_bank.names, t, w_acc)
    if "json" in fmts:
        paths["json"] = wf.write_weights_json(out / "weights.json", bank.names, t, w, arkit=arkit)
    if head_pose is not None:
        from .formats.headpose import write_head_csv

        paths["head"] = write_head_csv(out / "head.csv", t, head_pose)
    if confidence is not None:
        paths["confidence"] = write_confidence_csv(out / "confidence.csv", t, confidence, units=units)
    if avatar is not None and ("glb" in fmts or "gltf" in fmts):
        paths.update(_export_avatar(out, avatar, bank, w, t, head_pose=head_pose, rig=rig, rig_out=rig_out,
                                    name=name, stem=stem, units=units, head_node=head_node))
    for kind in ("glb", "gltf"):
        if kind in fmts and avatar is None:
            from .formats.gltf import write_gltf

            paths[kind] = write_gltf(out / f"{stem or name}.{kind}", scene_bank, weights=w, times=t, head_pose=head_pose,
                                     name=name, units=units, accessories=accessories, rigid=rigid)
    paths.update(_export_interchange(out, fmts, scene_bank, w, t, head_pose=head_pose, accessories=accessories,
                                     rigid=rigid, name=name, stem=stem, units=units, avatar=avatar,
                                     avatar_glb=paths.get("glb") if avatar is not None else None,
                                     rig=rig, rig_out=rig_out, head_node=head_node))
    if "obj" in fmts:
        if rig is not None:
            write_rig_obj_sequence(out / "obj", rig, rig_out, frames=obj_idx, progress=progress)
        else:
            write_obj_sequence(out / "obj", bank, w, frames=obj_idx, progress=progress)
        paths["obj"] = out / "obj"
    return paths


def require_formats(formats: Sequence[str]) -> None:
    """Check that the optional writers of ``formats`` can run (Blender for "fbx", usd-core for "usd" and
    "usda") before anything is solved or written; raises the one-line error naming the extra."""
    if "fbx" in formats:
        from .formats.fbx import blender_command

        blender_command()
    if "usd" in formats or "usda" in formats:
        from .formats.usd import require_usd

        require_usd()


def _export_interchange(out: Path, fmts: list[str], bank: Bank, w: np.ndarray, t: np.ndarray, *, head_pose,
                        accessories, rigid, name: str, stem: str | None, units: str, avatar: Path | None = None,
                        avatar_glb: Path | None = None, rig=None, rig_out=None,
                        head_node: str | None = None) -> dict[str, Path]:
    """FBX and USD (``<stem>.fbx``, ``.usdc``, ``.usda``): the character, its accessories and rigid items.

    For a bank read from an avatar the FBX is the avatar itself with the take (its GLB with the take
    appended, ``avatar_glb`` or written here, through Blender's glTF importer); the USD is the bank (the
    avatar's morphing meshes joined), as there is no glTF reader for USD here."""
    kinds = [k for k in ("fbx", "usd", "usda") if k in fmts]
    if not kinds:
        return {}
    from .formats.timing import frame_timing

    timing = frame_timing(t)
    if timing.resampled:
        import warnings

        warnings.warn(f"{'/'.join(k.upper() for k in kinds)}: {timing.note}", UserWarning, stacklevel=3)
    base = stem or name
    paths: dict[str, Path] = {}
    if "usd" in kinds or "usda" in kinds:
        from .formats.usd import write_usd

        for kind, ext in (("usd", "usdc"), ("usda", "usda")):
            if kind in kinds:
                paths[kind] = write_usd(out / f"{base}.{ext}", bank, w, t, head_pose=head_pose,
                                        accessories=accessories, rigid=rigid, name=name, units=units)
    if "fbx" in kinds and avatar is not None:
        import tempfile

        from .formats.fbx import write_fbx_avatar

        with tempfile.TemporaryDirectory(prefix="facebank-avatar-") as td:
            glb = avatar_glb
            if glb is None:
                glb = _export_avatar(Path(td), avatar, bank, w, t, head_pose=head_pose, rig=rig, rig_out=rig_out,
                                     name=name, stem=stem, units=units, head_node=head_node)["glb"]
            paths["fbx"] = write_fbx_avatar(out / f"{base}.fbx", glb, t, take=f"{name}_take")
    elif "fbx" in kinds:
        from .formats.fbx import write_fbx

        paths["fbx"] = write_fbx(out / f"{base}.fbx", bank, w, t, head_pose=head_pose, accessories=accessories,
                                 rigid=rigid, name=name, units=units)
    return paths


def _export_avatar(out: Path, avatar: Path, bank: Bank, w: np.ndarray, t: np.ndarray, *, head_pose, rig, rig_out,
                   name: str, stem: str | None, units: str, head_node: str | None) -> dict[str, Path]:
    """The avatar with the take appended (``<stem>.glb``) and the animation by name (``<stem>_animation.json``)."""
    from .formats.avatar import avatar_animation, write_avatar_glb, write_avatar_json

    names, cols = list(bank.names), [w]
    if rig is not None:
        accessories, rigid = rig_export_parts(rig, rig_out)
        if rigid:  # the avatar is written as it is: no node to move an item by, nor polygons to cut out
            raise FacebankError(f"export: rigid items ({', '.join(r[0] for r in rigid)}) have no node in the "
                                f"avatar {avatar.name}; rig them in the avatar (eye bones) or export an OBJ bank")
        for _, acc_bank, w_acc in accessories:  # accessory banks drive the avatar's targets of their names
            new = [i for i, n in enumerate(acc_bank.names) if n not in names]
            names += [acc_bank.names[i] for i in new]
            cols.append(np.asarray(w_acc, dtype=np.float64)[:, new])
    anim = avatar_animation(avatar, names, np.concatenate(cols, axis=1), t, head_pose=head_pose, units=units,
                            head_node=head_node)
    lost = [n for n in bank.names if n not in anim.driven]
    if lost:
        import warnings

        warnings.warn(f"{avatar.name}: {len(lost)} expressions match no target of the avatar and are not "
                      f"animated: {', '.join(lost[:8])}{' ...' if len(lost) > 8 else ''}", UserWarning, stacklevel=3)
    base = stem or name
    return {"glb": write_avatar_glb(out / f"{base}.glb", avatar, anim, name=f"{name}_take"),
            "avatar json": write_avatar_json(out / f"{base}_animation.json", avatar, anim)}


def write_solved_take(outdir: str | os.PathLike, pipe, result, *, formats: Sequence[Format] = ("csv",),
                      report: bool = False, obj_frames: Sequence[int] | None = None, arkit: bool = False,
                      head_node: str | None = None, progress: bool = False,
                      head_pose: np.ndarray | None = None) -> dict[str, Path]:
    """Write one take solved by ``pipe`` (a ``FramePipeline``; ``result`` its ``TakeResult``): what
    ``facebank solve`` and every ``facebank batch`` task write.

    ``export_take`` of the character's face with its head motion in model units (``head_pose`` (T, 4, 4)
    instead when given, e.g. a tracker's ``head.csv``), its rig's accessories and the per-frame
    confidence, in ``formats`` ("obj" added for ``obj_frames``), the files named ``character``; with
    ``report``, ``report.write_report`` and the contact sheet under ``report/``. Returns {label: path}.
    """
    out = Path(outdir)
    frames = list(obj_frames or [])
    fmts = list(dict.fromkeys([*formats, *(["obj"] if frames else [])]))
    face = pipe.face_bank
    head = model_head_pose(result, face) if head_pose is None else head_pose
    paths = export_take(out, face, result.weights, result.times, head_pose=head,
                        formats=fmts, rig=pipe.rig, rig_out=result.rig, confidence=result.confidence,
                        arkit=arkit, obj_frames=frames or None, stem="character", units=pipe.units,
                        progress=progress, head_node=head_node)
    if report:
        from .report import write_report, write_take_contact_sheet

        rep = write_report(out / "report", names=result.names, times=result.times, weights=result.weights,
                           residual_per_marker=result.marker_residuals(), marker_names=result.binding.names,
                           raw_take=result.raw_take, filtered_take=result.take, units=pipe.units,
                           dims=pipe.dims, lo=face.lo, hi=face.hi)
        rep["contact_sheet"] = write_take_contact_sheet(out / "report" / "contact_sheet.png", result, pipe)
        paths.update({f"report {k}": v for k, v in rep.items()})
    return paths


def parse_frames(text: str | None, n_frames: int, *, where: str = "--obj-frames") -> list[int]:
    """'0,10,20' or '0:100:10' -> frame indices within a take of ``n_frames`` frames."""
    if not text:
        return []
    out: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        try:
            if ":" in part:
                bits = [int(b) if b else None for b in part.split(":")]
                out.extend(range(*slice(*bits).indices(n_frames)))
            else:
                out.append(int(part))
        except ValueError:
            raise FacebankError(f"{where}: {part!r} is not a frame number or start:stop:step") from None
    bad = [f for f in out if not 0 <= f < n_frames]
    if bad:
        raise FacebankError(f"{where}: frame {bad[0]} is outside 0..{n_frames - 1}")
    return out


def write_confidence_csv(path: str | os.PathLike, times: np.ndarray, confidence, *, units: str = "cm") -> Path:
    """``frame,time,seen,residual_mm,held``: per frame the time (seconds), the share of markers seen,
    the RMS marker residual in millimetres (``residual_px`` for a model in pixels; over x, y for a 2D
    solve) and the expressions held because no present marker sees them (``;``-separated).
    ``confidence.residual`` is in the model's ``units``."""
    path = Path(path)
    unit = "px" if units == "px" else "mm"
    scale = 1.0 if units == "px" else unit_scale(units, "mm", where=f"{path}: units")
    lines = [f"frame,time,seen,residual_{unit},held"]
    held = confidence.held
    names = confidence.names
    for f, (tt, s, r) in enumerate(zip(times, confidence.seen, confidence.residual)):
        h = ";".join(n for n, x in zip(names, held[f]) if x)
        lines.append(f"{f},{tt:.6f},{s:.4f},{'' if not np.isfinite(r) else f'{r * scale:.6g}'},{h}")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return path
