"""Exports of a solved take: weights CSV/JSON (with ARKit renaming), OBJ sequences, export_take."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facebank.bank import Bank
from facebank.errors import FacebankError
from facebank.export import export_take, write_obj_sequence
from facebank.formats.gltf import read_bank_gltf
from facebank.formats.obj import read_obj
from facebank.formats.weights import (read_weights_csv, read_weights_json, write_weights_csv,
                                      write_weights_json)
from facebank.names import arkit_names
from facebank.rebuild import rebuild
from facebank.take import Take

NAMES = ("eyeBlink_L", "browInnerUp_L", "browInnerUp_R", "cheekRaiser_L")


def small_bank() -> Bank:
    rng = np.random.default_rng(4)
    neutral = rng.normal(size=(6, 3)).astype(np.float32)
    deltas = rng.normal(size=(4, 6, 3)).astype(np.float32)
    return Bank(names=NAMES, neutral=neutral, deltas=deltas, face_sizes=[4, 3, 3],
                face_vertices=[0, 1, 2, 3, 2, 4, 5, 0, 3, 5])


def take(t: int = 5):
    rng = np.random.default_rng(5)
    return np.arange(t) / 60.0, rng.random((t, 4))


def test_weights_json_round_trip(tmp_path):
    times, w = take()
    path = write_weights_json(tmp_path / "w.json", NAMES, times, w, meta={"take": "x.c3d"})
    doc = json.loads(path.read_text())
    assert doc["format"] == "facebank.weights" and doc["version"] == 1 and doc["meta"] == {"take": "x.c3d"}
    names, t2, w2 = read_weights_json(path)
    assert names == NAMES
    np.testing.assert_allclose(t2, times, atol=1e-6)
    np.testing.assert_allclose(w2, w, atol=1e-6)


@pytest.mark.parametrize("fmt", ["csv", "json"])
def test_weights_arkit(tmp_path, fmt):
    times, w = take()
    write, read = (write_weights_csv, read_weights_csv) if fmt == "csv" else (write_weights_json, read_weights_json)
    names, _, a = read(write(tmp_path / f"w.{fmt}", NAMES, times, w, arkit=True))
    assert names == arkit_names()
    np.testing.assert_allclose(a[:, names.index("eyeBlinkLeft")], w[:, 0], atol=1e-6)
    np.testing.assert_allclose(a[:, names.index("browInnerUp")], w[:, 1:3].mean(axis=1), atol=1e-6)
    assert not a[:, names.index("jawOpen")].any()  # ARKit shapes the bank lacks are 0


def test_weights_json_bad_files(tmp_path):
    p = tmp_path / "w.json"
    p.write_text("{nope")
    with pytest.raises(FacebankError, match=r"w\.json: not JSON \(line 1"):
        read_weights_json(p)
    p.write_text(json.dumps({"format": "other"}))
    with pytest.raises(FacebankError, match=r"w\.json: format must be 'facebank\.weights', got 'other'"):
        read_weights_json(p)
    p.write_text(json.dumps({"format": "facebank.weights", "names": ["a", "b"], "times": [0, 1],
                             "weights": [[0, 1], [1]]}))
    with pytest.raises(FacebankError, match=r"w\.json: 'times' and 'weights' must hold numbers"):
        read_weights_json(p)
    p.write_text(json.dumps({"format": "facebank.weights", "names": ["a", "b"], "times": [0, 1],
                             "weights": [[0, 1, 2], [1, 2, 3]]}))
    with pytest.raises(FacebankError, match=r"w\.json: 'weights' has shape \(2, 3\), expected \(2, 2\)"):
        read_weights_json(p)
    p.write_text(json.dumps({"format": "facebank.weights", "names": ["a"], "times": 0, "weights": []}))
    with pytest.raises(FacebankError, match=r"w\.json: field 'times' must be a list, got int"):
        read_weights_json(p)


def test_obj_sequence(tmp_path):
    bank = small_bank()
    _, w = take()
    paths = write_obj_sequence(tmp_path / "seq", bank, w, frames=[3, 0], stem="f")
    assert [p.name for p in paths] == ["f_0003.obj", "f_0000.obj"]
    for f, p in zip([3, 0], paths):
        mesh = read_obj(p)
        np.testing.assert_allclose(mesh.vertices, rebuild(bank, w[f]), atol=1e-5)
        np.testing.assert_array_equal(mesh.face_sizes, bank.face_sizes)
        np.testing.assert_array_equal(mesh.face_vertices, bank.face_vertices)
    assert len(write_obj_sequence(tmp_path / "all", bank, w)) == len(w)
    with pytest.raises(FacebankError, match=r"frames: frame 7 outside 0\.\.4"):
        write_obj_sequence(tmp_path / "bad", bank, w, frames=[7])


def test_export_take_all_formats(tmp_path):
    bank = small_bank()
    times, w = take()
    pose = np.tile(np.eye(4), (len(times), 1, 1))
    pose[:, 0, 3] = np.linspace(0, 1, len(times))
    paths = export_take(tmp_path / "out", bank, w, times, head_pose=pose,
                        formats=("csv", "json", "glb", "gltf", "obj"), obj_frames=[0, 4])
    assert set(paths) == {"csv", "json", "glb", "gltf", "obj", "head"}  # head.csv: the head motion, re-exportable
    assert all(p.exists() for p in paths.values())
    names, t2, w2 = read_weights_csv(paths["csv"])
    assert names == NAMES
    np.testing.assert_allclose(w2, w, atol=1e-6)
    np.testing.assert_allclose(t2, times, atol=1e-6)
    # frame by frame, as written: row f is "f,time_f,w_f..."
    rows = [ln.split(",") for ln in paths["csv"].read_text().splitlines()[1:]]
    assert [int(r[0]) for r in rows] == list(range(len(times)))
    for f, r in enumerate(rows):
        assert float(r[1]) == pytest.approx(times[f], abs=1e-6)
        np.testing.assert_allclose([float(x) for x in r[2:]], w[f], atol=1e-6, err_msg=f"row {f}")
    names, t3, w3 = read_weights_json(paths["json"])
    np.testing.assert_allclose(w3, w, atol=1e-6)
    np.testing.assert_allclose(t3, times, atol=1e-6)
    assert read_bank_gltf(paths["glb"]).names == NAMES
    # the GLB's keys: times as given, frame f's weights and head pose at key f
    from pygltflib import GLTF2

    doc = GLTF2().load(str(paths["glb"]))
    blob = doc.binary_blob()
    (anim,) = doc.animations
    track = {ch.target.path: (_accessor(doc, blob, anim.samplers[ch.sampler].input),
                              _accessor(doc, blob, anim.samplers[ch.sampler].output)) for ch in anim.channels}
    assert set(track) == {"weights", "rotation", "translation"}
    for kt, _ in track.values():
        np.testing.assert_array_equal(kt, times.astype(np.float32))
    np.testing.assert_allclose(track["weights"][1].reshape(len(times), -1), w, atol=1e-6)
    np.testing.assert_allclose(track["translation"][1] * 100.0, pose[:, :3, 3], atol=1e-6)  # m -> cm
    from facebank.formats.headpose import read_head_csv

    th, ph = read_head_csv(paths["head"])
    np.testing.assert_allclose(th, times, atol=1e-6)
    np.testing.assert_allclose(ph, pose, atol=1e-6)
    assert sorted(p.name for p in paths["obj"].iterdir()) == ["frame_0000.obj", "frame_0004.obj"]
    for f in (0, 4):  # the OBJ named frame f is frame f's face
        np.testing.assert_allclose(read_obj(paths["obj"] / f"frame_{f:04d}.obj").vertices, rebuild(bank, w[f]),
                                   atol=1e-5)


def test_export_take_arkit(tmp_path):
    bank = small_bank()
    times, w = take()
    paths = export_take(tmp_path, bank, w, times, formats=["csv", "glb"], arkit=True)
    assert set(paths) == {"csv", "glb"}
    assert read_weights_csv(paths["csv"])[0] == arkit_names()
    assert read_bank_gltf(paths["glb"]).names == NAMES  # the morph targets keep the bank's names


def test_export_take_bad_arguments(tmp_path):
    bank = small_bank()
    times, w = take()
    with pytest.raises(FacebankError, match=r"formats: unknown format 'stl', expected some of csv, json"):
        export_take(tmp_path, bank, w, times, formats=["csv", "stl"])
    with pytest.raises(FacebankError, match=r"weights: expected shape \(T, 4\) for the bank's 4 expressions"):
        export_take(tmp_path, bank, w[:, :3], times)
    with pytest.raises(FacebankError, match=r"times: expected 5 values \(one per frame\), got 4"):
        export_take(tmp_path, bank, w, times[:4])
    with pytest.raises(FacebankError, match=r"head_pose: expected shape \(5, 4, 4\), got \(5, 3, 4\)"):
        export_take(tmp_path, bank, w, times, head_pose=np.zeros((5, 3, 4)))
    with pytest.raises(FacebankError, match=r"obj_frames: frame 9 outside 0\.\.4"):
        export_take(tmp_path, bank, w, times, obj_frames=[9])


# ---- facebank export (CLI)

def bank_folder(tmp_path, monkeypatch):
    from facebank.formats.obj import write_obj

    monkeypatch.setenv("FACEBANK_CACHE", str(tmp_path / "cache"))
    bank = small_bank()
    folder = tmp_path / "bank"
    folder.mkdir()
    write_obj(folder / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, n in enumerate(bank.names):
        write_obj(folder / f"{n}.obj", bank.expression(i), bank.face_sizes, bank.face_vertices)
    return bank, folder


def test_cli_export_arkit_weights_onto_bank(tmp_path, monkeypatch, capsys):
    from facebank.cli import main
    from facebank.names import map_weights

    bank, folder = bank_folder(tmp_path, monkeypatch)
    times, w = take()
    # an edited ARKit-named file (as from Live Link Face) drives the _L/_R bank through the alias table
    arkit = map_weights(bank.names, w, arkit_names())
    src = write_weights_csv(tmp_path / "edited.csv", arkit_names(), times, arkit)
    out = tmp_path / "out"
    assert main(["export", str(src), "--bank", str(folder), "-o", str(out), "--glb", "--json",
                 "--obj-frames", "0,2"]) == 0
    text = capsys.readouterr().out
    assert f"glb: {out / 'face.glb'}" in text and f"json: {out / 'weights.json'}" in text
    assert f"obj: {out / 'obj'}" in text
    assert "warning: 50 columns match no expression of the bank and are ignored: eyeLookDownLeft" in text
    assert "stay at 0: cheekRaiser_L" in text
    names, _, back = read_weights_json(out / "weights.json")
    assert sorted(names) == sorted(bank.names)  # the folder's bank, in its own (file) order
    col = {n: back[:, names.index(n)] for n in names}
    np.testing.assert_allclose(col["eyeBlink_L"], w[:, 0], atol=1e-6)
    np.testing.assert_allclose(col["browInnerUp_L"], w[:, 1:3].mean(axis=1), atol=1e-6)  # ARKit drives both
    np.testing.assert_allclose(col["browInnerUp_R"], w[:, 1:3].mean(axis=1), atol=1e-6)
    assert len(list((out / "obj").iterdir())) == 2


def test_cli_export_errors(tmp_path, monkeypatch, capsys):
    from facebank.cli import main

    _, folder = bank_folder(tmp_path, monkeypatch)
    times, w = take()
    src = write_weights_csv(tmp_path / "w.csv", ["a", "b", "c", "d"], times, w)
    assert main(["export", str(src), "--bank", str(folder), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "w.csv: none of its 4 columns (a, b, c, d...) name an expression of" in err
    assert main(["export", str(tmp_path / "w.txt"), "--bank", str(folder)]) == 2
    assert "unknown weights format '.txt', expected .csv or .json" in capsys.readouterr().err


# ---- head pose: tracker space -> mesh transform

def test_head_pose_in_model_moves_mesh_like_the_markers():
    from scipy.spatial.transform import Rotation

    from facebank.export import head_pose_in_model

    rng = np.random.default_rng(7)
    model = rng.normal(scale=8.0, size=(12, 3))                       # bound points on the mesh, cm
    q0 = Rotation.from_euler("xyz", [90, 0, 20], degrees=True).as_matrix()  # take axes -> model axes
    offset = np.array([30.0, 150.0, -40.0])                           # the head is far from the origin
    take_pts = (model - model.mean(0)) @ q0 + offset                  # rigid registration, inverse
    t = 6
    pose = np.tile(np.eye(4), (t, 1, 1))
    pose[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.05, size=(t, 3))).as_matrix()
    pose[:, :3, 3] = rng.normal(scale=1.0, size=(t, 3))
    moved_take = np.einsum("tij,kj->tki", pose[:, :3, :3], take_pts) + pose[:, None, :3, 3]
    expected = (moved_take - offset) @ q0.T + model.mean(0)           # the same motion seen on the mesh
    out = head_pose_in_model(pose, take_pts, model, linear=q0)
    got = np.einsum("tij,kj->tki", out[:, :3, :3], model) + out[:, None, :3, 3]
    np.testing.assert_allclose(got, expected, atol=1e-9)
    # the naive use of the tracker-space pose would throw the head by centimetres
    naive = np.einsum("tij,kj->tki", pose[:, :3, :3], model) + pose[:, None, :3, 3]
    assert np.abs(naive - expected).max() > 1.0


def test_model_head_pose_from_retarget_result():
    from types import SimpleNamespace

    from facebank.binding import Binding
    from facebank.export import model_head_pose

    bank = small_bank()
    binding = Binding.from_vertices([0, 2, 4, 5], names=("a", "b", "c", "d"))
    pos = np.repeat(binding.points(bank.neutral)[None], 3, axis=0) * 10 + 500  # take: mm, far away
    tk = Take(names=binding.names, positions=pos, rate=30.0)
    pose = np.tile(np.eye(4), (3, 1, 1))
    pose[:, 0, 3] = [0.0, 1.0, 2.0]
    res = SimpleNamespace(head_pose=pose, take=tk, binding=binding, neutral=pos[0].astype(np.float64), linear=None)
    out = model_head_pose(res, bank)
    np.testing.assert_allclose(out[:, 0, 3], [0.0, 1.0, 2.0], atol=1e-9)  # pure translation passes through
    assert model_head_pose(SimpleNamespace(head_pose=None), bank) is None


# ---------------------------------------------------------------------------------------------------
# rigid items over the bank's own vertices (ICT-FaceKit's eyeballs) move in the GLB and the FBX too

def _eyeball_rig():
    """A face (a quad) and an eyeball (an octahedron, the bank's own vertices 4..9) that two gaze shapes
    turn about its centre; the eyeball a rigid item over its own vertices, anchored on them."""
    from scipy.spatial.transform import Rotation

    from facebank.binding import Binding
    from facebank.rig import Rig, RigidItem

    c = np.array([0.3, 0.5, 0.2])
    eye = c + 0.1 * np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    face = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0.0]])
    neutral = np.concatenate([face, eye])
    octa = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]) + 4
    deltas = np.zeros((3, 10, 3))
    deltas[0, :2, 1] = -0.3  # jawOpen: the chin edge drops
    for k, (axis, deg) in enumerate((("y", 25.0), ("x", -15.0)), start=1):
        r = Rotation.from_euler(axis, deg, degrees=True).as_matrix()
        deltas[k, 4:] = (eye - c) @ r.T + c - eye
    bank = Bank(names=("jawOpen", "eyeLookOut_L", "eyeLookUp_L"), neutral=neutral, deltas=deltas,
                face_sizes=[4] + [3] * 8, face_vertices=np.concatenate([[0, 1, 2, 3], octa.ravel()]),
                source="<eyeball bank>")
    vs = np.arange(4, 10, dtype=np.int32)
    item = RigidItem("eyeL", anchors=vs, rest=bank.neutral[vs].astype(np.float64), vertices=vs)
    return bank, Rig(bank, Binding.from_vertices([0, 1, 2]), rigid=[item]), vs


def _accessor(doc, blob: bytes, i: int) -> np.ndarray:
    a = doc.accessors[i]
    assert a.sparse is None
    v = doc.bufferViews[a.bufferView]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[a.type]
    dtype = {5126: np.float32, 5123: np.uint16, 5125: np.uint32}[a.componentType]
    arr = np.frombuffer(blob, dtype=dtype, count=a.count * width, offset=(v.byteOffset or 0) + (a.byteOffset or 0))
    return arr.reshape(a.count, width) if width > 1 else arr


def test_glb_moves_eyeballs_bound_over_the_banks_own_vertices_as_the_obj_frames_do(tmp_path):
    from pygltflib import GLTF2
    from scipy.spatial.transform import Rotation

    bank, rig, vs = _eyeball_rig()
    times = np.arange(4) / 30.0
    w = np.array([[0, 0, 0], [0.2, 1.0, 0], [0.5, 0.6, 0.8], [0, 0, 1.0]])
    paths = export_take(tmp_path / "out", bank, w, times, formats=("glb", "obj"), rig=rig, units="cm")
    doc = GLTF2().load(str(paths["glb"]))
    blob = doc.binary_blob()
    nodes = {n.name: i for i, n in enumerate(doc.nodes)}
    assert doc.nodes[nodes["face"]].children == [nodes["eyeL"]]  # follows the head
    # the face no longer draws the eyeball: its polygons are the eyeball node's
    face_idx = _accessor(doc, blob, doc.meshes[doc.nodes[nodes["face"]].mesh].primitives[0].indices)
    assert not np.isin(face_idx, vs).any() and len(face_idx) == 6
    eye_prim = doc.meshes[doc.nodes[nodes["eyeL"]].mesh].primitives[0]
    eye_rest = _accessor(doc, blob, eye_prim.attributes.POSITION) * 100.0  # metres -> the bank's cm
    np.testing.assert_allclose(eye_rest, bank.neutral[vs], atol=1e-5)
    assert len(_accessor(doc, blob, eye_prim.indices)) == 24
    anim = doc.animations[0]
    track = {}
    for ch in anim.channels:
        if ch.target.node == nodes["eyeL"]:
            track[ch.target.path] = _accessor(doc, blob, anim.samplers[ch.sampler].output)
    assert set(track) == {"rotation", "translation"}
    for f in range(len(times)):
        obj = read_obj(paths["obj"] / f"frame_{f:04d}.obj").vertices[vs]
        m = Rotation.from_quat(track["rotation"][f]).as_matrix()
        moved = eye_rest @ m.T + track["translation"][f] * 100.0
        np.testing.assert_allclose(moved, obj, atol=1e-4)
    # it does move: frame 1 turns the eye 25 degrees about y
    angle = np.degrees(Rotation.from_quat(track["rotation"][1]).magnitude())
    assert angle == pytest.approx(25.0, abs=0.5)


def test_fbx_gets_the_eyeball_as_an_animated_child(tmp_path, monkeypatch):
    """What ``write_fbx`` hands Blender (no Blender here: its runner is replaced by a catcher): the face
    without the eyeball's polygons and the eyeball as a child object keyed with the OBJ frames' motion."""
    import facebank.formats.fbx as fbx
    from facebank.formats.fbx import _TO_BLENDER

    caught = {}

    def catch(path, meta, arrays, timeout):
        caught.update(meta=meta, arrays=arrays)
        path.write_bytes(b"")
        return path

    monkeypatch.setattr(fbx, "blender_command", lambda: ["blender"])
    monkeypatch.setattr(fbx, "_run_blender", catch)
    bank, rig, vs = _eyeball_rig()
    times = np.arange(3) / 30.0
    w = np.array([[0, 0, 0], [0.2, 1.0, 0], [0.5, 0.6, 0.8]])
    export_take(tmp_path / "out", bank, w, times, formats=("fbx",), rig=rig, units="cm")
    objs = caught["meta"]["objects"]
    assert [(o["name"], o["parent"]) for o in objs] == [("face", -1), ("eyeL", 0)]
    a = caught["arrays"]
    assert a["o0_sizes"].tolist() == [4] and not np.isin(a["o0_verts"], vs).any()
    assert a["o1_sizes"].tolist() == [3] * 8
    transforms = rig.drive(w).transforms["eyeL"]
    meta = caught["meta"]
    assert (meta["fps"], meta["frame_start"], meta["frame_end"]) == (30, 0, 2)  # keyed on frames 0, 1, 2
    np.testing.assert_allclose(a["o0_weights"], w, atol=1e-12)  # row f keyed on frame f
    for f in range(len(times)):
        # Blender's pose maps Blender points: M_b = B M B^T, so M_b (B p) = B (M p)
        want = (bank.neutral[vs] @ transforms[f][:3, :3].T + transforms[f][:3, 3]) @ _TO_BLENDER.T
        got = a["o1_points"].astype(np.float64) @ a["o1_pose"][f][:3, :3].T + a["o1_pose"][f][:3, 3]
        np.testing.assert_allclose(got, want, atol=1e-5)
