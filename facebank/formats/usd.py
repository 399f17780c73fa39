"""USD: the character with one ``UsdSkelBlendShape`` per expression and one take as a ``SkelAnimation``.

An export end of the offline path, for Omniverse, Apple and Pixar pipelines (``usd-core`` from PyPI,
the ``usd`` extra). The stage (``.usda`` text, ``.usdc`` or ``.usd`` binary) holds:

```
/<name>_root            SkelRoot (the default prim)
    Skeleton            Skeleton: joint "head" (and "head/<item>" per rigid item), identity bind and rest
    Animation           SkelAnimation: blendShapes, blendShapeWeights per frame, head joint motion per frame
    <name>              Mesh bound to the head joint (weight 1) with skel:blendShapes = the bank's names
        <expression>    BlendShape: offsets (deltas) of the moving vertices, pointIndices
    <accessory>         Mesh bound to the head joint, blend shapes "<accessory>_<expression>" in the animation
    <item>              Mesh of a rigid item, bound to joint "head/<item>"
```

The mesh keeps the bank's coordinates and units (``metersPerUnit`` from them; ``upAxis`` Y, glTF's);
time codes are the take's whole frames (``facebank.formats.timing``), ``timeCodesPerSecond`` =
``framesPerSecond`` = the take's rate. The head pose x_t = R_t x + t_t is the head joint's local
transform, applied after the blend shapes as UsdSkel skins. Stored as float32 (rotations quatf, scales
half3, as UsdSkel asks).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ..bank import Bank
from ..errors import FacebankError
from ..take import unit_scale
from .timing import frame_timing, resample_poses, resample_weights

__all__ = ["write_usd", "require_usd", "MISSING"]

#: the one-line error when usd-core is missing
MISSING = "USD export needs usd-core: pip install 'facebank[usd]'"
_SUFFIXES = (".usda", ".usdc", ".usd")


def require_usd() -> None:
    """Raise the one-line FacebankError naming the ``usd`` extra when usd-core is not installed."""
    _pxr()


def _pxr():
    try:
        from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdSkel, Vt
    except ImportError:
        raise FacebankError(MISSING) from None
    return Gf, Sdf, Tf, Usd, UsdGeom, UsdSkel, Vt


def _rigid4(m, t: int, where: str) -> np.ndarray:
    a = np.asarray(m, dtype=np.float64)
    if a.shape != (t, 4, 4) or not np.isfinite(a).all():
        raise FacebankError(f"{where}: expected finite poses of shape ({t}, 4, 4), got {a.shape}")
    r = a[:, :3, :3]
    err = np.abs(np.einsum("tij,tkj->tik", r, r) - np.eye(3)).max(axis=(1, 2))
    bad = (err > 1e-3) | (np.linalg.det(r) <= 0)
    if bad.any():
        raise FacebankError(f"{where}: frame {int(np.argmax(bad))} is not a rotation + translation")
    return a


def _quats(m: np.ndarray) -> np.ndarray:
    """(T, 4, 4) rigid -> (T, 4) quaternions (w, x, y, z), sign-continuous (UsdSkel interpolates them)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(m[:, :3, :3]).as_quat()[:, [3, 0, 1, 2]]
    flip = np.cumsum(np.concatenate([[0], (np.einsum("ti,ti->t", q[1:], q[:-1]) < 0).astype(int)])) % 2
    q[flip == 1] *= -1
    return q


class _Names:
    """Valid, distinct prim names among siblings (``Tf.MakeValidIdentifier``, then a numeric suffix)."""

    def __init__(self, tf, taken=()):
        self.tf, self.taken = tf, set(taken)

    def __call__(self, name: str) -> str:
        base = self.tf.MakeValidIdentifier(name) or "_"
        out, k = base, 1
        while out in self.taken:
            out, k = f"{base}_{k}", k + 1
        self.taken.add(out)
        return out


def write_usd(path: str | os.PathLike, bank: Bank, weights: np.ndarray, times: np.ndarray, *,
              head_pose: np.ndarray | None = None,
              accessories: Sequence[tuple[str, Bank, np.ndarray]] = (),
              rigid: Sequence[tuple[str, Bank, np.ndarray]] = (),
              name: str = "face", units: str = "cm", sparse: bool | None = None) -> Path:
    """Write the character and one take as a USD stage (UsdSkel blend shapes and a SkelAnimation).

    Parameters
    ----------
    path : path ending in .usda (text), .usdc or .usd (binary)
    bank : Bank
        The face: neutral (V, 3) positions and N expression deltas (N, V, 3), in ``units``, Y up.
    weights : ndarray of shape (T, N)
        Expression weights per frame: ``blendShapeWeights``, one time sample per whole frame.
    times : ndarray of shape (T,), seconds, strictly increasing
        On whole frames at the take's rate, or resampled (``facebank.formats.timing``).
    head_pose : ndarray of shape (T, 4, 4), optional
        Rigid motion of the mesh per frame, x_t = R_t x + t_t, ``units``: the head joint's animation.
    accessories : sequence of (name, Bank, weights (T, Na))
        Accessory banks: meshes bound to the head joint, their blend shapes ``<name>_<expression>``.
    rigid : sequence of (name, Bank, transforms (T, 4, 4))
        Rigid items with their own mesh (at rest in the face's coordinates): a joint each, child of the
        head, animated by the transforms.
    name : str
        The face mesh's prim name (the SkelRoot is ``<name>_root``).
    units : str
        The bank's units (``metersPerUnit``); positions are written as they are.
    sparse : bool or None
        Blend-shape offsets of the moving vertices only (with ``pointIndices``); None decides per shape
        by size.

    Returns the path written (through a temporary name, renamed when complete). Raises FacebankError
    naming the ``usd`` extra when usd-core is missing.
    """
    path = Path(path)
    if path.suffix.lower() not in _SUFFIXES:
        raise FacebankError(f"{path}: expected a .usda, .usdc or .usd file name, got {path.suffix or 'no suffix'!r}")
    Gf, Sdf, Tf, Usd, UsdGeom, UsdSkel, Vt = _pxr()
    mpu = unit_scale(units, "m", where=f"{path}: units")
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    timing = frame_timing(t)
    codes = timing.frames.astype(np.float64)

    parts = [(name, bank, weights, "weights")]
    parts += [(an, ab, aw, f"accessories[{an!r}].weights") for an, ab, aw in accessories]
    ws = []
    for pn, pb, pw, where in parts:
        w = np.asarray(pw, dtype=np.float64)
        if w.shape != (len(t), pb.n_expressions) or not np.isfinite(w).all():
            raise FacebankError(f"{where}: expected finite weights of shape ({len(t)}, {pb.n_expressions}), "
                                f"got {w.shape}")
        ws.append(resample_weights(t, w, timing).astype(np.float32))
    head = None if head_pose is None else _quats_and_moves(resample_poses(t, _rigid4(head_pose, len(t), "head_pose"), timing))
    rig = [(rn, rb, _quats_and_moves(resample_poses(t, _rigid4(rt, len(t), f"rigid[{rn!r}].transforms"), timing)))
           for rn, rb, rt in rigid]

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    tmp.unlink(missing_ok=True)
    stage = Usd.Stage.CreateNew(str(tmp))
    try:
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, mpu)
        stage.SetTimeCodesPerSecond(timing.rate)
        stage.SetFramesPerSecond(timing.rate)
        stage.SetStartTimeCode(codes[0])
        stage.SetEndTimeCode(codes[-1])
        names = _Names(Tf)
        root = UsdSkel.Root.Define(stage, Sdf.Path("/" + names(f"{name}_root")))
        stage.SetDefaultPrim(root.GetPrim())
        children = _Names(Tf, ["Skeleton", "Animation"])
        skel = UsdSkel.Skeleton.Define(stage, root.GetPath().AppendChild("Skeleton"))
        anim = UsdSkel.Animation.Define(stage, root.GetPath().AppendChild("Animation"))
        joint_names = _Names(Tf, ["head"])
        joints = ["head"] + [f"head/{joint_names(rn)}" for rn, _, _ in rig]
        eye = Vt.Matrix4dArray([Gf.Matrix4d(1.0)] * len(joints))
        skel.CreateJointsAttr(Vt.TokenArray(joints))
        skel.CreateBindTransformsAttr(eye)
        skel.CreateRestTransformsAttr(eye)
        UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])

        tokens: list[str] = []
        for k, ((pn, pb, _, _), w) in enumerate(zip(parts, ws)):
            mesh_tokens = list(pb.names) if k == 0 else [f"{pn}_{n}" for n in pb.names]
            clash = set(mesh_tokens) & set(tokens)
            if clash:
                raise FacebankError(f"{path}: blend shape {sorted(clash)[0]!r} of {pn} is already an "
                                    "animation channel; give the accessory another name")
            tokens += mesh_tokens
            _mesh(stage, root.GetPath().AppendChild(children(pn)), pb, skel, mesh_tokens, 0, sparse,
                  Gf=Gf, Sdf=Sdf, Tf=Tf, UsdGeom=UsdGeom, UsdSkel=UsdSkel, Vt=Vt)
        for j, (rn, rb, _) in enumerate(rig, start=1):
            _mesh(stage, root.GetPath().AppendChild(children(rn)), rb, skel, [], j, sparse,
                  Gf=Gf, Sdf=Sdf, Tf=Tf, UsdGeom=UsdGeom, UsdSkel=UsdSkel, Vt=Vt)

        anim.CreateJointsAttr(Vt.TokenArray(joints))
        anim.CreateBlendShapesAttr(Vt.TokenArray(tokens))
        bsw = anim.CreateBlendShapeWeightsAttr()
        allw = np.concatenate(ws, axis=1) if tokens else np.zeros((len(codes), 0), np.float32)
        moves = [head] + [m for _, _, m in rig]
        tr_attr, rot_attr, sc_attr = (anim.CreateTranslationsAttr(), anim.CreateRotationsAttr(),
                                      anim.CreateScalesAttr())
        sc_attr.Set(Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)] * len(joints)))
        animated = any(m is not None for m in moves)
        still_q = np.array([1.0, 0, 0, 0])
        for f, code in enumerate(codes):
            tc = Usd.TimeCode(float(code))
            if tokens:
                bsw.Set(Vt.FloatArray.FromNumpy(np.ascontiguousarray(allw[f])), tc)
            if animated:
                tr = np.stack([np.zeros(3) if m is None else m[1][f] for m in moves]).astype(np.float32)
                q = np.stack([still_q if m is None else m[0][f] for m in moves])
                tr_attr.Set(Vt.Vec3fArray.FromNumpy(tr), tc)
                rot_attr.Set(Vt.QuatfArray([Gf.Quatf(float(a), float(b), float(c), float(d)) for a, b, c, d in q]), tc)
        if not animated:
            tr_attr.Set(Vt.Vec3fArray([Gf.Vec3f(0.0)] * len(joints)))
            rot_attr.Set(Vt.QuatfArray([Gf.Quatf(1.0)] * len(joints)))
        stage.GetRootLayer().Save()
    except BaseException:
        del stage
        tmp.unlink(missing_ok=True)
        raise
    del stage
    os.replace(tmp, path)
    return path


def _quats_and_moves(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 4, 4) rigid -> (quaternions (F, 4) w, x, y, z; translations (F, 3))."""
    return _quats(m), m[:, :3, 3].copy()


def _mesh(stage, where, bank: Bank, skel, tokens: list[str], joint: int, sparse: bool | None, *,
          Gf, Sdf, Tf, UsdGeom, UsdSkel, Vt) -> None:
    """One mesh bound rigidly to ``joint`` of ``skel``, with a BlendShape child per expression."""
    mesh = UsdGeom.Mesh.Define(stage, where)
    pts = np.ascontiguousarray(bank.neutral, dtype=np.float32)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(bank.face_sizes, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(bank.face_vertices, dtype=np.int32)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)  # a scanned or sculpted face, not a cage
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    # the extent covers every shape at its full weight (the skinned motion is the joint's)
    ext = np.concatenate([pts.min(0, keepdims=True), pts.max(0, keepdims=True)])
    if bank.n_expressions:
        moved = pts[None] + bank.deltas * np.maximum(np.abs(bank.lo), np.abs(bank.hi))[:, None, None]
        ext = np.stack([np.minimum(ext[0], moved.min(axis=(0, 1))), np.maximum(ext[1], moved.max(axis=(0, 1)))])
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(ext.astype(np.float32)))
    if bank.uvs is not None:
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.vertex)
        st.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(bank.uvs, dtype=np.float32)))
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    binding.CreateJointIndicesPrimvar(True, 1).Set(Vt.IntArray([joint]))
    binding.CreateJointWeightsPrimvar(True, 1).Set(Vt.FloatArray([1.0]))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    if not tokens:
        return
    names = _Names(Tf)
    targets = []
    n_v = len(pts)
    for i, tok in enumerate(tokens):
        shape = UsdSkel.BlendShape.Define(stage, where.AppendChild(names(bank.names[i])))
        d = np.ascontiguousarray(bank.deltas[i], dtype=np.float32)
        moving = np.flatnonzero(np.any(d != 0, axis=1))
        if sparse if sparse is not None else len(moving) * 16 < n_v * 12:
            shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(d[moving])))
            shape.CreatePointIndicesAttr(Vt.IntArray.FromNumpy(moving.astype(np.int32)))
        else:
            shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(d))
        targets.append(shape.GetPath())
    binding.CreateBlendShapesAttr(Vt.TokenArray(tokens))
    binding.CreateBlendShapeTargetsRel().SetTargets(targets)
