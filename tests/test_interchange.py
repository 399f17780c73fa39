"""FBX and USD out (``facebank.formats.fbx``, ``facebank.formats.usd``), each read back by an independent
reader: the FBX by Blender's importer in a fresh Blender process (``tests/fbx_probe.py``), the USD by
``pxr`` (UsdSkel's own blend-shape and skinning queries, and its validators). Both are compared with the
weights CSV and ``head.csv`` that the same export wrote.

Blender comes from its own environment, found as ``tests/test_consumers.py`` finds it (skipped with the
setup line when absent; FACEBANK_REQUIRE_BLENDER makes that a failure).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facebank.bank import Bank
from facebank.errors import FacebankError
from facebank.export import export_take
from facebank.formats.headpose import read_head_csv
from facebank.formats.timing import frame_timing, resample_weights
from facebank.formats.weights import read_weights_csv as _read_csv
from facebank.take import unit_scale

from test_consumers import _blender_python
from test_gltf import grid_bank

REPO = Path(__file__).resolve().parents[1]
KTIME = 46186158000  # FBX time units a second
# bank axes (Y up) -> Blender's (Z up), as Blender's FBX importer turns a Y-up file
TO_BLENDER = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


def _take(bank: Bank, t: int = 30, rate: float = 60.0, seed: int = 4):
    """Weights with negatives and values past 1 (the slider range must hold them), and a head motion."""
    rng = np.random.default_rng(seed)
    times = np.arange(t) / rate
    w = rng.uniform(-0.3, 1.4, (t, bank.n_expressions))
    pose = np.tile(np.eye(4), (t, 1, 1))
    pose[:, :3, :3] = Rotation.from_rotvec(np.outer(np.linspace(0, 0.4, t), [0.3, 1, 0.1])).as_matrix()
    pose[:, :3, 3] = np.linspace(0, 2.0, t)[:, None] * [1, -0.5, 0.3]  # cm
    return times, w, pose


def _parts(t: int):
    """An accessory bank (teeth, two shapes) and a rigid item with its own mesh (glasses)."""
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]], np.float32)
    d = np.zeros((2, 4, 3), np.float32)
    d[0, 1] = [0, -0.2, 0]
    d[1, 3] = [0.1, 0, 0.05]
    teeth = Bank(names=("open", "smile"), neutral=tri, deltas=d, face_sizes=[3, 3], face_vertices=[0, 1, 2, 0, 2, 3])
    glasses = Bank(names=(), neutral=tri + [0, 0.5, 1.2], deltas=np.zeros((0, 4, 3)), face_sizes=[3, 3],
                   face_vertices=[0, 1, 2, 0, 2, 3])
    tw = np.stack([np.linspace(0, 1, t), np.linspace(0.5, -0.2, t)], 1)
    gx = np.tile(np.eye(4), (t, 1, 1))
    gx[:, :3, :3] = Rotation.from_rotvec(np.outer(np.linspace(0, 0.2, t), [0, 0, 1])).as_matrix()
    gx[:, :3, 3] = np.linspace(0, 0.3, t)[:, None] * [0, 1, 0]
    return [("teeth", teeth, tw)], [("glasses", glasses, gx)]


def read_weights_csv(path):
    names, t, w = _read_csv(path)
    return list(names), t, w


def _posed(bank: Bank, w: np.ndarray, pose: np.ndarray) -> np.ndarray:
    pos = bank.neutral.astype(np.float64) + np.einsum("n,nvk->vk", w, bank.deltas.astype(np.float64))
    return pos @ pose[:3, :3].T + pose[:3, 3]


# ---------------------------------------------------------------------------------------------------
# frames

def test_frame_timing_keeps_whole_frames_and_resamples_the_rest():
    tm = frame_timing(np.arange(30) / 60.0)
    assert (tm.fps, tm.fps_base, tm.resampled) == (60, 1.0, False)
    np.testing.assert_array_equal(tm.frames, np.arange(30))
    # frame numbers are absolute: a take starting at 2.5 s starts at frame 150
    tm = frame_timing(2.5 + np.arange(10) / 60.0)
    assert not tm.resampled and tm.frames[0] == 150 and tm.frames[-1] == 159
    # the CSV's microsecond times are on whole frames
    assert not frame_timing(np.round(np.arange(100) / 60.0, 6)).resampled
    # NTSC: 30000/1001 is kept as fps 30, base 1.001
    tm = frame_timing(np.arange(50) * 1.001 / 30)
    assert (tm.fps, tm.fps_base, tm.resampled) == (30, 1.001, False)
    assert tm.rate == pytest.approx(30 / 1.001)
    # 29.5 /s: resampled onto 30 fps, said so
    t = np.arange(60) / 29.5
    tm = frame_timing(t)
    assert tm.resampled and tm.fps == 30 and "29.5 /s is not a whole number" in tm.note
    assert tm.frames[0] == 0 and tm.frames[-1] == round(t[-1] * 30)
    w = np.stack([t, t ** 2], 1)
    np.testing.assert_allclose(resample_weights(t, w, tm), np.stack([tm.times, np.interp(tm.times, t, t ** 2)], 1))
    # jittered live timestamps: resampled onto the mean rate's whole frames
    jit = np.arange(40) / 60 + np.random.default_rng(0).uniform(-0.004, 0.004, 40)
    tm = frame_timing(jit)
    assert tm.resampled and tm.fps == 60 and "irregular" in tm.note
    assert frame_timing(np.array([0.5])).frames.tolist() == [30]
    with pytest.raises(FacebankError, match="strictly increasing"):
        frame_timing(np.array([0.0, 0.0]))


# ---------------------------------------------------------------------------------------------------
# FBX, read back by Blender's importer

@pytest.fixture()
def blender_env(monkeypatch):
    """Blender's Python for the writer (FACEBANK_BLENDER_PYTHON) and for the probe."""
    py = _blender_python()
    monkeypatch.setenv("FACEBANK_BLENDER_PYTHON", py)
    return py


def fbx_probe(py: str, fbx: Path, frames=()) -> tuple[dict, dict]:
    out = fbx.with_suffix(".probe.npz")
    proc = subprocess.run([py, str(REPO / "tests" / "fbx_probe.py"), "--", str(fbx), str(out),
                           ",".join(map(str, frames))], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "PROBEOK" in proc.stdout, proc.stderr[-2000:]
    with np.load(out) as z:
        arrays = {k: z[k] for k in z.files}
    return json.loads(str(arrays.pop("meta"))), arrays


def _shape_curves(meta: dict, arrays: dict, obj: str) -> dict[str, np.ndarray]:
    """Shape-key name -> its fcurve's keys (frame, value), from the data paths ``key_blocks["NAME"].value``."""
    o = meta["objects"][obj]
    out = {}
    for j, dp in enumerate(o.get("shape_fcurves", [])):
        assert dp.startswith('key_blocks["') and dp.endswith('"].value'), dp
        name = dp[len('key_blocks["'):-len('"].value')].replace('\\"', '"').replace("\\\\", "\\")
        out[name] = arrays[f"o{o['index']}_curve{j}"]
    return out


def test_fbx_reads_back_in_blender(tmp_path, blender_env):
    import dataclasses

    from facebank.formats.fbx import write_fbx

    # names as an artist types them: a space, a quote (Blender's data paths must escape it)
    bank = dataclasses.replace(grid_bank(), names=("eyeBlink_L", "jaw Open", 'say "O"'))
    names = list(bank.names)
    times, w, pose = _take(bank)
    acc, rigid = _parts(len(times))
    t0 = time.perf_counter()
    fbx = write_fbx(tmp_path / "face.fbx", bank, w, times, head_pose=pose, accessories=acc, rigid=rigid)
    print(f"fbx: {fbx.stat().st_size} bytes in {time.perf_counter() - t0:.2f} s")
    assert not list(tmp_path.glob(".*partial*"))
    wc = w
    probe = [0, 13, len(times) - 1]
    meta, a = fbx_probe(blender_env, fbx, probe)
    n = len(times)

    # the file: Y up, centimetres, the take's rate, one take spanning its frames
    s = meta["settings"]
    assert (s["UpAxis"], s["UpAxisSign"], s["UnitScaleFactor"]) == (1, 1, 1.0)
    assert s["CustomFrameRate"] == pytest.approx(60.0)
    assert meta["fps"] / meta["fps_base"] == pytest.approx(60.0)
    assert meta["stacks"] == [["face_take", 0, round((n - 1) / 60 * KTIME)]]
    assert meta["range"] == [0, n - 1]

    # shape keys by name, keyed on every whole frame with the take's values; what plays is the same
    face = meta["objects"]["face"]
    assert face["keys"] == ["Basis"] + names
    curves = _shape_curves(meta, a, "face")
    assert sorted(curves) == sorted(names)
    for j, nm in enumerate(names):
        np.testing.assert_array_equal(curves[nm][:, 0], np.arange(n))
        np.testing.assert_allclose(curves[nm][:, 1], wc[:, j], atol=1e-5, err_msg=nm)
    np.testing.assert_allclose(a[f"o{face['index']}_values"][:, 1:], wc, atol=1e-5)  # negatives and > 1 kept

    # the mesh: the bank's positions and deltas in its own (file) coordinates, centimetres
    i = face["index"]
    np.testing.assert_allclose(a[f"o{i}_key0"], bank.neutral, atol=1e-5)
    for j in range(bank.n_expressions):
        np.testing.assert_allclose(a[f"o{i}_key{j + 1}"] - a[f"o{i}_key0"], bank.deltas[j], atol=1e-5)
    assert sorted(a[f"o{i}_polys"].tolist()) == sorted(bank.face_sizes.tolist())  # quads stay quads
    loops = a[f"o{i}_loops"]
    np.testing.assert_allclose(a[f"o{i}_uv"], bank.uvs[loops], atol=1e-6)  # texture coordinates per corner
    assert a[f"o{i}_smooth"].all()

    # the head: location + rotation channels; the object's world matrix at every frame is head.csv's pose
    assert {"location[0]", "rotation_euler[0]"} <= set(face["fcurves"])
    to_world = np.eye(4)
    to_world[:3, :3] = TO_BLENDER * 0.01  # cm, Y up -> m, Z up
    expect = np.einsum("ij,tjk->tik", to_world, pose)
    np.testing.assert_allclose(a[f"o{i}_world"], expect, atol=1e-6)
    for f in probe:  # and the evaluated mesh: E0 + sum w xi, moved by the head
        want = _posed(bank, w[f], pose[f]) * 0.01 @ TO_BLENDER.T
        np.testing.assert_allclose(a[f"eval_face_{f}"], want, atol=2e-7 * 100)

    # the teeth: a child of the face with their own shape keys and curves; the glasses: a moving child
    teeth = meta["objects"]["teeth"]
    assert teeth["parent"] == "face" and teeth["keys"] == ["Basis", "open", "smile"]
    tc = _shape_curves(meta, a, "teeth")
    np.testing.assert_allclose(tc["open"][:, 1], acc[0][2][:, 0], atol=1e-5)
    np.testing.assert_allclose(tc["smile"][:, 1], acc[0][2][:, 1], atol=1e-5)
    g = meta["objects"]["glasses"]
    assert g["parent"] == "face"
    glasses_world = np.einsum("ij,tjk,tkl->til", to_world, pose, rigid[0][2])
    np.testing.assert_allclose(a[f"o{g['index']}_world"], glasses_world, atol=1e-6)
    for f in probe:
        np.testing.assert_allclose(a[f"eval_glasses_{f}"], rigid[0][1].neutral @ glasses_world[f][:3, :3].T
                                   + glasses_world[f][:3, 3], atol=1e-6)


def test_fbx_off_whole_frames_is_resampled_and_said(tmp_path, blender_env):
    bank = grid_bank()
    times, w, pose = _take(bank, t=20, rate=29.5)
    with pytest.warns(UserWarning, match=r"FBX: resampled the take \(20 samples; its rate 29.5 /s"):
        paths = export_take(tmp_path, bank, w, times, head_pose=pose, formats=("csv", "fbx"))
    tm = frame_timing(times)
    meta, a = fbx_probe(blender_env, paths["fbx"])
    assert meta["fps"] == 30 and meta["fps_base"] == 1.0 and meta["range"] == [0, int(tm.frames[-1])]
    names, t, wc = read_weights_csv(paths["csv"])
    curves = _shape_curves(meta, a, "face")
    for j, nm in enumerate(names):
        np.testing.assert_array_equal(curves[nm][:, 0], tm.frames)
        # at the take's times: the CSV's time column is rounded to microseconds, 5e-5 of a weight here
        np.testing.assert_allclose(curves[nm][:, 1], np.interp(tm.frames / 30, times, wc[:, j]), atol=1e-5)
    _, ph = read_head_csv(paths["head"])
    world = a[f"o{meta['objects']['face']['index']}_world"]
    mid = len(tm.frames) // 2  # a resampled pose is the slerp between the take's neighbours
    k = np.searchsorted(times, tm.frames[mid] / 30) - 1
    u = (tm.frames[mid] / 30 - times[k]) / (times[k + 1] - times[k])
    rot = Rotation.from_matrix(ph[[k, k + 1], :3, :3])
    r_mid = (rot[0] * Rotation.from_rotvec(u * (rot[0].inv() * rot[1]).as_rotvec())).as_matrix()
    np.testing.assert_allclose(world[mid][:3, :3] / 0.01, TO_BLENDER @ r_mid, atol=1e-5)


def test_fbx_of_an_avatar_is_the_avatar_as_blender_reads_it(tmp_path, blender_env):
    """A bank read from a user's avatar: the FBX is the avatar (meshes, skeleton, the head on its node or
    bone) with the take, equal to what Blender's glTF importer makes of the avatar GLB at every frame."""
    from test_avatar_export import _read_bank, build_avatar, rich_avatar

    for kind in ("plain", "rich"):
        src = tmp_path / kind / "avatar.glb"
        src.parent.mkdir()
        rich_avatar(src) if kind == "rich" else build_avatar(src)
        bank = _read_bank(src)
        times, w, pose = _take(bank)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the prop's own target is not the bank's
            paths = export_take(src.parent / "out", bank, w, times, head_pose=pose, formats=("csv", "glb", "fbx"))
        names, _, wc = read_weights_csv(paths["csv"])
        probe = [0, 17]
        fb, fa = fbx_probe(blender_env, paths["fbx"], probe)
        gb, ga = fbx_probe(blender_env, paths["glb"], probe)
        assert fb["range"] == gb["range"] == [0, len(times) - 1] and fb["fps"] == 60
        assert {n: o["type"] for n, o in fb["objects"].items()} == {n: o["type"] for n, o in gb["objects"].items()}
        driven = 0
        for n, o in gb["objects"].items():
            f, g = fb["objects"][n], o
            assert f["parent"] == g["parent"], n
            gw = ga[f"o{g['index']}_world"]  # float32 in both: tolerance relative to the node's scale
            np.testing.assert_allclose(fa[f"o{f['index']}_world"], gw, atol=2e-6 * max(1.0, np.abs(gw).max()),
                                       err_msg=n)
            if o["type"] != "MESH":
                continue
            assert f["keys"] == g["keys"], n
            curves = _shape_curves(fb, fa, n)
            played = _shape_curves(gb, ga, n)
            for tn in set(curves) - set(played):  # Blender bakes every key of a baked mesh: unplayed ones stay 0
                assert tn not in names and np.all(curves.pop(tn)[:, 1] == 0), (n, tn)
            assert sorted(curves) == sorted(played), n
            for tn, pts in curves.items():
                np.testing.assert_array_equal(pts[:, 0], np.arange(len(times)))
                np.testing.assert_allclose(pts[:, 1], wc[:, names.index(tn)], atol=1e-5, err_msg=f"{n} {tn}")
                driven += 1
            for fr in probe:  # shape keys, skinning and the head together
                np.testing.assert_allclose(fa[f"eval_{n}_{fr}"], ga[f"eval_{n}_{fr}"], atol=1e-5, err_msg=f"{n} {fr}")
        assert driven == 8, driven
        if kind == "rich":  # the head bone carries the head pose
            arm = next(o for o in fb["objects"].values() if o["type"] == "ARMATURE")
            assert {'pose.bones["J_Bip_C_Head"].location[0]', 'pose.bones["J_Bip_C_Head"].rotation_euler[0]'} <= \
                set(arm["fcurves"]) or 'pose.bones["J_Bip_C_Head"].rotation_quaternion[0]' in arm["fcurves"]
        else:
            assert "location[0]" in fb["objects"]["Head_node"]["fcurves"]


# ---------------------------------------------------------------------------------------------------
# USD, read back by pxr

def _validate(stage) -> list[str]:
    """Errors of pxr's compliance checking: ``UsdUtils.ComplianceChecker`` where it ships (usd-core
    < 25.x), else the UsdValidation validators that replaced it (what ``usdchecker`` runs)."""
    try:
        from pxr.UsdUtils.complianceChecker import ComplianceChecker
    except ImportError:
        ComplianceChecker = None
    if ComplianceChecker is not None:
        checker = ComplianceChecker(skipARKitRootLayerCheck=True)
        checker.CheckCompliance(stage.GetRootLayer().identifier)
        return list(checker.GetErrors()) + list(checker.GetFailedChecks())
    from pxr import UsdValidation

    ctx = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    return [f"{e.GetName()}: {e.GetMessage()}" for e in ctx.Validate(stage)
            if e.GetType() == UsdValidation.ValidationErrorType.Error or
            e.GetType() == UsdValidation.ValidationErrorType.Warn]


def usd_read(path: Path, *, posed: bool = True) -> dict:
    """What UsdSkel makes of the stage: per skinned mesh its blend-shape names, its posed points at
    every time code (blend shapes, then skinning, by UsdSkel's queries), the animation's weights and
    joint transforms per time code, and the stage's timing."""
    from pxr import Usd, UsdGeom, UsdSkel

    posed_wanted = posed
    stage = Usd.Stage.Open(str(path))
    root = UsdSkel.Root(stage.GetDefaultPrim())
    assert root, "the default prim is not a SkelRoot"
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    (binding,) = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    sq = cache.GetSkelQuery(binding.GetSkeleton())
    aq = sq.GetAnimQuery()
    codes = aq.GetBlendShapeWeightTimeSamples() or aq.GetJointTransformTimeSamples()
    out = {"stage": stage, "tcps": stage.GetTimeCodesPerSecond(), "fps": stage.GetFramesPerSecond(),
           "range": [stage.GetStartTimeCode(), stage.GetEndTimeCode()], "codes": list(codes),
           "up": UsdGeom.GetStageUpAxis(stage), "mpu": UsdGeom.GetStageMetersPerUnit(stage),
           "order": list(aq.GetBlendShapeOrder()), "joints": list(sq.GetJointOrder()),
           "weights": np.array([np.array(aq.ComputeBlendShapeWeights(Usd.TimeCode(c))) for c in codes]),
           "local": np.array([np.array(sq.ComputeJointLocalTransforms(Usd.TimeCode(c))) for c in codes]).transpose(0, 1, 3, 2),
           "meshes": {}}
    for tgt in binding.GetSkinningTargets():
        prim = tgt.GetPrim()
        mesh = UsdGeom.Mesh(prim)
        order = list(tgt.GetBlendShapeOrder()) if tgt.HasBlendShapes() else []
        bsq = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(prim)) if order else None
        posed = []
        for c in (codes if posed_wanted else ()):
            tc = Usd.TimeCode(c)
            pts = mesh.GetPointsAttr().Get(tc)
            if bsq is not None:
                w = aq.ComputeBlendShapeWeights(tc)
                mapper = tgt.GetBlendShapeMapper()
                w = mapper.Remap(w) if mapper is not None and not mapper.IsNull() else w
                sw, bi, si = bsq.ComputeSubShapeWeights(w)
                assert bsq.ComputeDeformedPoints(sw, bi, si, bsq.ComputeBlendShapePointIndices(),
                                                 bsq.ComputeSubShapePointOffsets(), pts)
            assert tgt.ComputeSkinnedPoints(sq.ComputeSkinningTransforms(tc), pts, tc)
            posed.append(np.array(pts))
        out["meshes"][prim.GetName()] = {
            "order": order, "posed": np.array(posed), "rest": np.array(mesh.GetPointsAttr().Get()),
            "counts": np.array(mesh.GetFaceVertexCountsAttr().Get()),
            "indices": np.array(mesh.GetFaceVertexIndicesAttr().Get())}
    return out


@pytest.mark.parametrize("kind", ["usda", "usd"])
def test_usd_reads_back_with_pxr(tmp_path, kind):
    pytest.importorskip("pxr", reason="usd-core is not installed: pip install 'facebank[usd]'")
    bank = grid_bank()
    times, w, pose = _take(bank)
    t0 = time.perf_counter()
    paths = export_take(tmp_path, bank, w, times, head_pose=pose, formats=("csv", kind))
    path = paths[kind]
    assert path.suffix == (".usda" if kind == "usda" else ".usdc")
    print(f"{path.name}: {path.stat().st_size} bytes in {time.perf_counter() - t0:.2f} s")
    names, t, wc = read_weights_csv(paths["csv"])
    th, ph = read_head_csv(paths["head"])
    u = usd_read(path)
    assert _validate(u["stage"]) == []
    assert u["tcps"] == u["fps"] == pytest.approx(60.0)
    assert u["codes"] == list(range(len(t))) and u["range"] == [0, len(t) - 1]
    assert u["up"] == "Y" and u["mpu"] == pytest.approx(unit_scale("cm", "m"))
    assert u["order"] == names and u["joints"] == ["head"]
    np.testing.assert_allclose(u["weights"], wc, atol=1e-6)  # float32 of the CSV's values
    np.testing.assert_allclose(u["local"][:, 0], ph, atol=1e-6)
    m = u["meshes"]["face"]
    assert m["order"] == names
    np.testing.assert_allclose(m["rest"], bank.neutral, atol=1e-6)
    np.testing.assert_array_equal(m["counts"], bank.face_sizes)
    np.testing.assert_array_equal(m["indices"], bank.face_vertices)
    # blend shapes, then the head joint: UsdSkel poses the mesh as E0 + sum w xi moved by head.csv
    for f in range(len(t)):
        np.testing.assert_allclose(m["posed"][f], _posed(bank, wc[f], ph[f]), atol=2e-5)


def test_usd_accessories_and_rigid_items(tmp_path):
    pytest.importorskip("pxr", reason="usd-core is not installed: pip install 'facebank[usd]'")
    import dataclasses

    from facebank.formats.usd import write_usd

    # prim names are made valid identifiers; the blend-shape tokens keep the names as they are
    bank = dataclasses.replace(grid_bank(), names=("eyeBlink_L", "jaw Open", 'say "O"'))
    times, w, pose = _take(bank, t=12)
    acc, rigid = _parts(len(times))
    u = usd_read(write_usd(tmp_path / "c.usda", bank, w, times, head_pose=pose, accessories=acc, rigid=rigid))
    assert _validate(u["stage"]) == []
    assert u["joints"] == ["head", "head/glasses"]
    assert u["order"] == list(bank.names) + ["teeth_open", "teeth_smile"]
    assert u["meshes"]["teeth"]["order"] == ["teeth_open", "teeth_smile"]
    assert [p.GetName() for p in u["stage"].GetPrimAtPath("/face_root/face").GetChildren()] == \
        ["eyeBlink_L", "jaw_Open", "say__O_"]
    np.testing.assert_allclose(u["weights"][:, :3], w, atol=1e-6)
    for f in range(len(times)):
        np.testing.assert_allclose(u["meshes"]["face"]["posed"][f], _posed(bank, w[f], pose[f]), atol=2e-5)
    np.testing.assert_allclose(u["weights"][:, -2:], acc[0][2], atol=1e-6)
    teeth, glasses = acc[0][1], rigid[0][1]
    for f in range(len(times)):
        np.testing.assert_allclose(u["meshes"]["teeth"]["posed"][f], _posed(teeth, acc[0][2][f], pose[f]), atol=2e-6)
        moved = pose[f] @ rigid[0][2][f]  # the glasses' joint is a child of the head's
        np.testing.assert_allclose(u["meshes"]["glasses"]["posed"][f],
                                   glasses.neutral @ moved[:3, :3].T + moved[:3, 3], atol=2e-6)
    with pytest.raises(FacebankError, match=r"c\.obj: expected a \.usda, \.usdc or \.usd file name"):
        write_usd(tmp_path / "c.obj", bank, w, times)
    with pytest.raises(FacebankError, match=r"head_pose: frame 0 is not a rotation \+ translation"):
        write_usd(tmp_path / "c.usda", bank, w, times, head_pose=pose * 2)


# ---------------------------------------------------------------------------------------------------
# the commands

def _demo_inputs(root: Path, frames: int = 45) -> tuple[Path, Path]:
    """The demo's character, bank, map and take as files (what ``facebank demo`` writes to inputs/)."""
    from facebank.cli.cmd_demo import DEMO_CHARACTER
    from facebank.demo import build_demo
    from facebank.formats.maptoml import write_map
    from facebank.formats.obj import write_obj
    from facebank.formats.trc import write_trc

    d = build_demo(frames=frames)
    (root / "bank").mkdir(parents=True)
    write_obj(root / "bank" / "neutral.obj", d.bank.neutral, d.bank.face_sizes, d.bank.face_vertices)
    for i, nm in enumerate(d.bank.names):
        write_obj(root / "bank" / f"{nm}.obj", d.bank.neutral + d.bank.deltas[i], d.bank.face_sizes,
                  d.bank.face_vertices)
    write_map(root / "map.toml", d.marker_map)
    (root / "character.toml").write_text(DEMO_CHARACTER)
    return root / "character.toml", write_trc(root / "take.trc", d.take)


def test_solve_and_export_write_usd_and_fbx(tmp_path, capsys, blender_env):
    from facebank.cli import main

    character, take = _demo_inputs(tmp_path / "in")
    out = tmp_path / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["solve", str(character), str(take), "-o", str(out), "--usd", "--fbx"]) == 0
    text = capsys.readouterr().out
    for label, name in (("fbx", "character.fbx"), ("usd", "character.usdc"), ("weights", "weights.csv")):
        assert f"{label}: {out / name}" in text
    names, t, wc = read_weights_csv(out / "weights.csv")
    u = usd_read(out / "character.usdc")
    assert u["order"] == names and u["tcps"] == pytest.approx(60.0)
    np.testing.assert_allclose(u["weights"], wc, atol=1e-6)
    meta, a = fbx_probe(blender_env, out / "character.fbx")
    assert meta["objects"]["face"]["keys"] == ["Basis"] + names
    curves = _shape_curves(meta, a, "face")
    worst = max(float(np.abs(curves[nm][:, 1] - wc[:, j]).max()) for j, nm in enumerate(names))
    assert worst < 1e-5 and meta["range"] == [0, len(t) - 1]
    # export: edited weights re-exported with a head motion beside them (head.csv), as text USD
    from facebank.formats.headpose import write_head_csv

    edit = tmp_path / "edit"
    edit.mkdir()
    (edit / "weights.csv").write_text((out / "weights.csv").read_text())
    pose = _take(grid_bank(), t=len(t))[2]
    write_head_csv(edit / "head.csv", t, pose)
    assert main(["export", str(edit / "weights.csv"), "--bank", str(character), "--usda", "-o", str(tmp_path / "ex")]) == 0
    text = capsys.readouterr().out
    assert f"usda: {tmp_path / 'ex' / 'face.usda'}" in text and "with the head motion" in text
    v = usd_read(tmp_path / "ex" / "face.usda")
    np.testing.assert_allclose(v["weights"], wc, atol=1e-6)
    np.testing.assert_allclose(v["local"][:, 0], read_head_csv(edit / "head.csv")[1], atol=1e-6)


def test_a_characters_accessories_reach_usd_and_fbx(tmp_path, blender_env, capsys):
    """``facebank solve CHARACTER TAKE --usd --fbx`` on a character with a teeth bank (driven by the face
    weights) and glasses (a rigid item with its own mesh): both files carry them, as the GLB does."""
    from facebank import Take
    from facebank.cli import main
    from facebank.formats.trc import write_trc
    from test_character import full_text, grid_bank as char_bank, write

    root = tmp_path / "char"
    (root / "face").mkdir(parents=True)
    from facebank.formats.obj import write_obj

    bank = char_bank()
    write_obj(root / "face" / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, nm in enumerate(bank.names):
        write_obj(root / "face" / f"{nm}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    (root / "teeth").mkdir()
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    fs, fv = np.array([3, 3]), np.array([0, 1, 2, 0, 2, 3])
    write_obj(root / "teeth" / "teeth_neutral.obj", tri, fs, fv)
    for nm, off in (("open", [0, -0.1, 0]), ("smile", [0.05, 0, 0]), ("clench", [0, 0.01, 0])):
        write_obj(root / "teeth" / f"{nm}.obj", tri + off, fs, fv)
    write_obj(root / "glasses.obj", tri + [0, 0.5, 1.2], fs, fv)
    from facebank.character import load_character

    path = write(root, full_text(bank), "c.toml")
    ch = load_character(path)
    names = ch.solve_bank().names
    truth = np.zeros((6, len(names)))
    truth[:, names.index("jawOpen")] = np.linspace(0, 0.6, 6)
    real = ch.binding()
    pos = real.points(ch.solve_bank().neutral)[None] + (truth @ real.design(ch.solve_bank()).T).reshape(6, -1, 3)
    head = np.repeat(np.array([[[0.0, 0, 5], [3, 0, 5], [0, 3, 5]]]), 6, axis=0)
    take = write_trc(tmp_path / "t.trc", Take(names=real.names + ch.stabilise, positions=np.concatenate([pos, head], 1),
                                              rate=30, units=ch.marker_map.units))
    out = tmp_path / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["solve", str(path), str(take), "-o", str(out), "--usd", "--fbx"]) == 0
    capsys.readouterr()
    tnames, _, tw = read_weights_csv(out / "weights_teeth.csv")
    u = usd_read(out / "character.usdc")
    assert u["joints"] == ["head", "head/glasses"]
    assert sorted(u["meshes"]) == ["face", "glasses", "teeth"]
    assert u["meshes"]["teeth"]["order"] == [f"teeth_{n}" for n in tnames]
    np.testing.assert_allclose(u["weights"][:, -len(tnames):], tw, atol=1e-6)
    assert tw[:, tnames.index("open")].max() > 0.5  # the teeth opened with the jaw
    meta, a = fbx_probe(blender_env, out / "character.fbx")
    assert meta["objects"]["teeth"]["parent"] == meta["objects"]["glasses"]["parent"] == "face"
    curves = _shape_curves(meta, a, "teeth")
    for j, nm in enumerate(tnames):
        np.testing.assert_allclose(curves[nm][:, 1], tw[:, j], atol=1e-5)


def test_replay_writes_usd(tmp_path, capsys):
    pytest.importorskip("pxr", reason="usd-core is not installed: pip install 'facebank[usd]'")
    from facebank.cli import main
    from test_live_server import small_bank, small_map
    from test_replay import _session

    bank, mmap = small_bank(), small_map()
    folder = tmp_path / "bank"
    folder.mkdir()
    from facebank.formats.obj import write_obj

    write_obj(folder / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, nm in enumerate(bank.names):
        write_obj(folder / f"{nm}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    lines = ['name = "hero"', 'units = "mm"', "[bank]", 'source = "bank"']
    lines += [f"[markers.{m.name}]\nvertex = {m.vertex}" for m in mmap.markers]
    (tmp_path / "hero.toml").write_text("\n".join(lines) + "\n")
    _session(tmp_path / "s.fbrec", bank, mmap)
    assert main(["replay", str(tmp_path / "s.fbrec"), "--character", str(tmp_path / "hero.toml"),
                 "-o", str(tmp_path / "out"), "--formats", "csv", "--usda"]) == 0
    usda = tmp_path / "out" / "hero" / "hero.usda"
    assert f"usda: {usda}" in capsys.readouterr().out
    names, t, wc = read_weights_csv(tmp_path / "out" / "hero" / "weights.csv")
    u = usd_read(usda)
    assert u["order"] == names and u["mpu"] == pytest.approx(0.001)
    tm = frame_timing(t)
    np.testing.assert_allclose(u["weights"], resample_weights(t, wc, tm), atol=1e-6)


def test_missing_extras_are_one_line_errors_before_solving(tmp_path, monkeypatch):
    character, take = _demo_inputs(tmp_path / "in", frames=10)

    def run(*flags):
        proc = subprocess.run([sys.executable, "-c", SIMULATE, str(character), str(take), str(tmp_path / "o"), *flags],
                              capture_output=True, text=True, timeout=300, env=env)
        return proc.returncode, proc.stderr.strip(), proc.stdout

    env = {k: v for k, v in os.environ.items() if k != "FACEBANK_BLENDER_PYTHON"}
    env["PATH"] = str(tmp_path)  # no blender on PATH
    rc, err, out = run("--usd")
    assert rc == 2 and err == ("facebank solve: error: USD export needs usd-core: pip install 'facebank[usd]'"), err
    assert "solved" not in out and not (tmp_path / "o").exists()
    rc, err, _ = run("--fbx")
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "pip install 'facebank[fbx]'" in err and "FACEBANK_BLENDER_PYTHON" in err
    env["FACEBANK_BLENDER_PYTHON"] = str(tmp_path / "nowhere" / "python")
    rc, err, _ = run("--fbx")
    assert rc == 2 and f"FACEBANK_BLENDER_PYTHON={tmp_path / 'nowhere' / 'python'}: no such executable" in err
    # the library says the same
    monkeypatch.setitem(sys.modules, "pxr", None)
    with pytest.raises(FacebankError, match=r"^USD export needs usd-core: pip install 'facebank\[usd\]'$"):
        export_take(tmp_path / "lib", grid_bank(), np.zeros((2, 3)), np.arange(2) / 60, formats=("csv", "usd"))
    assert not (tmp_path / "lib").exists()


# a child Python without pxr and bpy: their imports fail as if the extras were not installed
SIMULATE = """
import sys
sys.modules['pxr'] = None
sys.modules['bpy'] = None
from facebank.cli import main
character, take, out, *flags = sys.argv[1:]
sys.exit(main(['solve', character, take, '-o', out, *flags]))
"""


def test_ict_cheeks_sizes_and_times(tmp_path, ict_dir, animface_dir, blender_env, capsys):
    """The real example (measured, printed): FBX, USDC and USDA of the ICT Cheeks take."""
    pytest.importorskip("pxr", reason="usd-core is not installed: pip install 'facebank[usd]'")
    from facebank.cli import main

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        assert main(["solve", str(REPO / "examples" / "animface-ict-character.toml"),
                     str(animface_dir / "CheeksMoCap.c3d"), "-o", str(tmp_path), "--usd", "--usda", "--fbx"]) == 0
    total = time.perf_counter() - t0
    names, t, wc = read_weights_csv(tmp_path / "weights.csv")
    sizes = {p.suffix: p.stat().st_size for p in tmp_path.glob("character.*")}
    capsys.readouterr()
    print(f"ICT Cheeks ({len(t)} frames x {len(names)} shapes): {sizes}; solve + all three {total:.1f} s")
    assert set(sizes) == {".fbx", ".usdc", ".usda"}
    u = usd_read(tmp_path / "character.usdc", posed=False)
    assert u["order"] == names and u["tcps"] == pytest.approx(60.0)
    np.testing.assert_allclose(u["weights"], wc, atol=1e-6)


# ---------------------------------------------------------------------------------------------------
# timing, frame by frame: every writer keys frame f with frame f's values (a one-frame shift fails here)

def _glb_tracks(path: Path) -> dict:
    """(node name, path) -> (key times (T,), values (T, ...)) of the GLB's one animation, decoded here."""
    from test_gltf import accessor, read_glb

    doc, blob = read_glb(path)
    (anim,) = doc["animations"]
    out = {}
    for ch in anim["channels"]:
        s = anim["samplers"][ch["sampler"]]
        assert s["interpolation"] == "LINEAR"
        out[(doc["nodes"][ch["target"]["node"]]["name"], ch["target"]["path"])] = (
            accessor(doc, blob, s["input"])[:, 0], accessor(doc, blob, s["output"]))
    return out


def test_every_writer_keys_frame_f_with_frame_fs_values(tmp_path, monkeypatch):
    """A take of 9 frames starting at 2.5 s (frame 150 at 60 fps), every frame's values distinct: the GLB's
    key times are the take's times and key f holds frame f; the FBX handed to Blender keys frames
    150..158 with frame f's weights and poses; the USD's time codes are 150..158 with frame f's weights
    and joint transforms. Face, accessory (teeth) and rigid item (glasses) alike."""
    import facebank.formats.fbx as fbx
    from facebank.formats.gltf import write_gltf
    from facebank.formats.usd import write_usd

    bank = grid_bank()
    t_n = 9
    times, w, pose = _take(bank, t=t_n, seed=9)
    times = times + 2.5
    acc, rigid = _parts(t_n)
    tw, gx = acc[0][2], rigid[0][2]
    assert np.abs(np.diff(w, axis=0)).min() > 1e-3 and np.abs(np.diff(tw, axis=0)).min() > 1e-3

    # GLB (metres)
    tracks = _glb_tracks(write_gltf(tmp_path / "t.glb", bank, weights=w, times=times, head_pose=pose,
                                    accessories=acc, rigid=rigid, units="cm"))
    assert set(tracks) == {("face", "weights"), ("face", "rotation"), ("face", "translation"),
                           ("teeth", "weights"), ("glasses", "rotation"), ("glasses", "translation")}
    for key, (kt, _) in tracks.items():
        np.testing.assert_array_equal(kt, times.astype(np.float32), err_msg=str(key))
    for f in range(t_n):
        np.testing.assert_allclose(tracks[("face", "weights")][1].reshape(t_n, -1)[f], w[f], atol=1e-6)
        np.testing.assert_allclose(tracks[("teeth", "weights")][1].reshape(t_n, -1)[f], tw[f], atol=1e-6)
        for node, m in (("face", pose[f]), ("glasses", gx[f])):
            q = tracks[(node, "rotation")][1][f]
            np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), m[:3, :3], atol=1e-6)
            np.testing.assert_allclose(tracks[(node, "translation")][1][f] * 100.0, m[:3, 3], atol=1e-5)

    # FBX: what Blender is handed (no Blender needed)
    caught = {}

    def catch(path, meta, arrays, timeout):
        caught.update(meta=meta, arrays=arrays)
        return path

    monkeypatch.setattr(fbx, "blender_command", lambda: ["blender"])
    monkeypatch.setattr(fbx, "_run_blender", catch)
    fbx.write_fbx(tmp_path / "t.fbx", bank, w, times, head_pose=pose, accessories=acc, rigid=rigid, units="cm")
    meta, a = caught["meta"], caught["arrays"]
    assert (meta["fps"], meta["fps_base"], meta["frame_start"], meta["frame_end"]) == (60, 1.0, 150, 158)
    assert [o["name"] for o in meta["objects"]] == ["face", "teeth", "glasses"]
    for f in range(t_n):
        np.testing.assert_allclose(a["o0_weights"][f], w[f], atol=1e-12)
        np.testing.assert_allclose(a["o1_weights"][f], tw[f], atol=1e-12)
        for i, m in ((0, pose[f]), (2, gx[f])):
            np.testing.assert_allclose(a[f"o{i}_pose"][f][:3, :3], TO_BLENDER @ m[:3, :3] @ TO_BLENDER.T, atol=1e-9)
            np.testing.assert_allclose(a[f"o{i}_pose"][f][:3, 3], TO_BLENDER @ m[:3, 3], atol=1e-9)  # cm

    # USD
    pytest.importorskip("pxr", reason="usd-core is not installed: pip install 'facebank[usd]'")
    u = usd_read(write_usd(tmp_path / "t.usda", bank, w, times, head_pose=pose, accessories=acc, rigid=rigid),
                 posed=False)
    assert u["codes"] == list(range(150, 159)) and u["range"] == [150, 158] and u["tcps"] == pytest.approx(60.0)
    assert u["joints"] == ["head", "head/glasses"]
    for f in range(t_n):
        np.testing.assert_allclose(u["weights"][f], np.r_[w[f], tw[f]], atol=1e-6)
        np.testing.assert_allclose(u["local"][f, 0], pose[f], atol=1e-6)
        np.testing.assert_allclose(u["local"][f, 1], gx[f], atol=1e-6)
