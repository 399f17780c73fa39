"""Avatar in, avatar out: a bank read from a user's GLB/VRM exports as that same file plus the take.

The avatars are built here (``tests/avatars.py``, then a texture, a material and a skeleton added to the
JSON); the expected animation is recomputed with numpy from the weights CSV and the head pose, and the
copied parts of the file are compared byte for byte with the source."""

from __future__ import annotations

import json
import struct
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatars import build_avatar
from facebank.bank import Bank
from facebank.errors import FacebankError
from facebank.export import export_take
from facebank.formats.avatar import avatar_source
from facebank.formats.gltf import read_bank_gltf
from test_gltf import errors, read_glb, validate


def _png(w: int = 2, h: int = 2) -> bytes:
    raw = b"".join(b"\0" + bytes([200, 150, 120] * w) for _ in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def _write_glb(path: Path, js: dict, blob: bytes) -> None:
    text = json.dumps(js).encode()
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, 28 + len(text) + len(blob))
                     + struct.pack("<II", len(text), 0x4E4F534A) + text
                     + struct.pack("<II", len(blob), 0x004E4942) + blob)


def rich_avatar(path: Path) -> Path:
    """The test avatar (head, teeth, eye, hair, prop) with a texture on the head and a skeleton
    (Armature > Neck > J_Bip_C_Head) skinning the head mesh; teeth and eye hang under the head bone."""
    build_avatar(path)
    js, blob = read_glb(path)
    blob = bytearray(blob)

    def view(data: bytes) -> int:
        blob.extend(b"\0" * (-len(blob) % 4))
        js["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)})
        blob.extend(data)
        return len(js["bufferViews"]) - 1

    def acc(arr: np.ndarray, ctype: int, kind: str, **kw) -> int:
        js["accessors"].append({"bufferView": view(arr.tobytes()), "componentType": ctype, "count": len(arr),
                                "type": kind, **kw})
        return len(js["accessors"]) - 1

    head = js["meshes"][0]["primitives"][0]
    v = js["accessors"][head["attributes"]["POSITION"]]["count"]
    uv = np.random.default_rng(3).random((v, 2)).astype(np.float32)
    head["attributes"]["TEXCOORD_0"] = acc(uv, 5126, "VEC2")
    head["material"] = 0
    js["images"] = [{"bufferView": view(_png()), "mimeType": "image/png", "name": "skin"}]
    js["samplers"] = [{"magFilter": 9729, "minFilter": 9729}]
    js["textures"] = [{"source": 0, "sampler": 0}]
    js["materials"] = [{"name": "skin", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0},
                                                                  "metallicFactor": 0.0}}]
    # the skeleton: the head mesh's rest pose equals its node's world transform, so the bank is the same
    nodes = js["nodes"]
    w_head = _world(nodes, 0)
    n0 = len(nodes)
    nodes.append({"name": "Armature", "children": [n0 + 1]})
    nodes.append({"name": "Neck", "translation": [0.0, 1.45, 0.0], "children": [n0 + 2]})
    nodes.append({"name": "J_Bip_C_Head", "translation": [0.0, 0.1, 0.02], "rotation": [0.0, 0.0, 0.0998, 0.995]})
    joints = [n0 + 1, n0 + 2]
    ibm = np.stack([np.linalg.inv(_world(nodes, j)) @ w_head for j in joints])
    js["skins"] = [{"joints": joints, "skeleton": n0 + 1,
                    "inverseBindMatrices": acc(ibm.transpose(0, 2, 1).reshape(2, 16).astype(np.float32), 5126, "MAT4")}]
    head["attributes"]["JOINTS_0"] = acc(np.tile(np.array([1, 0, 0, 0], np.uint8), (v, 1)), 5121, "VEC4")
    head["attributes"]["WEIGHTS_0"] = acc(np.tile(np.array([1, 0, 0, 0], np.float32), (v, 1)), 5126, "VEC4")
    # the skinned head node sits at the root (skinning ignores its transform); teeth and eye move under
    # the head bone with their world transforms kept
    hb = n0 + 2
    w_hb = _world(nodes, hb)
    for child in (1, 2):
        wc = _world(nodes, child)
        nodes[child] = {"name": nodes[child]["name"], "mesh": nodes[child]["mesh"],
                        "matrix": (np.linalg.inv(w_hb) @ wc).T.reshape(-1).tolist()}
    nodes[hb]["children"] = [1, 2]
    nodes[0] = {"name": nodes[0]["name"], "mesh": 0, "skin": 0}
    js["scenes"][0]["nodes"] = [0, 3, 4, n0]
    js["buffers"][0]["byteLength"] = len(blob) + (-len(blob) % 4)
    _write_glb(path, js, bytes(blob))
    return path


def _local(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], float).reshape(4, 4).T
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(node.get("rotation", [0, 0, 0, 1])).as_matrix() * np.asarray(
        node.get("scale", [1, 1, 1]), float)
    m[:3, 3] = node.get("translation", [0, 0, 0])
    return m


def _parent(nodes: list, i: int) -> int | None:
    return next((p for p, n in enumerate(nodes) if i in n.get("children", [])), None)


def _world(nodes: list, i: int, override: dict | None = None) -> np.ndarray:
    override = override or {}
    m = override.get(i, _local(nodes[i]))
    p = _parent(nodes, i)
    return m if p is None else _world(nodes, p, override) @ m


def _acc(doc: dict, blob: bytes, i: int) -> np.ndarray:
    a = doc["accessors"][i]
    bv = doc["bufferViews"][a["bufferView"]]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[a["type"]]
    off = bv.get("byteOffset", 0) + a.get("byteOffset", 0)
    return np.frombuffer(blob, np.float32, a["count"] * width, off).reshape(a["count"], width)


def _csv(path: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    data = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    return head[2:], data[:, 1], data[:, 2:]


def _take(bank: Bank, t: int = 12, seed: int = 4):
    rng = np.random.default_rng(seed)
    times = np.arange(t) / 60.0
    w = rng.random((t, bank.n_expressions))
    pose = np.tile(np.eye(4), (t, 1, 1))
    pose[:, :3, :3] = Rotation.from_rotvec(np.outer(np.linspace(0, 0.15, t), [0.3, 1, 0.1])).as_matrix()
    pose[:, :3, 3] = np.linspace(0, 2.0, t)[:, None] * [1, -0.5, 0.3]  # cm
    return times, w, pose


def _read_bank(path: Path) -> Bank:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the prop's own targets are left out, with a note
        return read_bank_gltf(path)


def _export(tmp_path: Path, src: Path, **kw):
    bank = _read_bank(src)
    times, w, pose = _take(bank)
    paths = export_take(tmp_path / "out", bank, w, times, head_pose=pose, formats=("csv", "glb"), **kw)
    return bank, times, w, pose, paths


@pytest.mark.parametrize("kind", ["plain", "rich"])
def test_avatar_out_is_the_avatar_plus_the_take(tmp_path, kind):
    src = tmp_path / "avatar.glb"
    rich_avatar(src) if kind == "rich" else build_avatar(src)
    bank, times, w, pose, paths = _export(tmp_path, src)
    assert avatar_source(bank) == src
    doc0, blob0 = read_glb(src)
    doc, blob = read_glb(paths["glb"])
    # 1. everything of the avatar is there, unchanged
    for key in ("meshes", "materials", "textures", "images", "samplers", "skins", "scenes", "scene"):
        assert doc.get(key) == doc0.get(key), key
    assert len(doc["accessors"]) > len(doc0["accessors"])
    assert doc["accessors"][:len(doc0["accessors"])] == doc0["accessors"]
    for bv0, bv in zip(doc0["bufferViews"], doc["bufferViews"]):
        a, b = bv0.get("byteOffset", 0), bv.get("byteOffset", 0)
        assert blob[b:b + bv["byteLength"]] == blob0[a:a + bv0["byteLength"]]
    again = _read_bank(paths["glb"])
    np.testing.assert_array_equal(again.neutral, bank.neutral)
    np.testing.assert_array_equal(again.deltas, bank.deltas)
    # 2. one animation: a weights channel per node whose mesh carries solved targets, by name
    names, t_csv, w_csv = _csv(paths["csv"])
    # the CSV is the take as given (so the comparisons below are against the take, frame by frame)
    np.testing.assert_allclose(t_csv, times, atol=1e-6)
    np.testing.assert_allclose(w_csv[:, [names.index(n) for n in bank.names]], w, atol=1e-6)
    (anim,) = doc["animations"]
    assert anim["extras"]["facebank"] == {"frames": len(times), "fps": pytest.approx(60.0)}
    by_node = {}
    for ch in anim["channels"]:
        s = anim["samplers"][ch["sampler"]]
        np.testing.assert_allclose(_acc(doc, blob, s["input"])[:, 0], t_csv, atol=1e-6)
        by_node[(ch["target"]["node"], ch["target"]["path"])] = _acc(doc, blob, s["output"])
    weighted = sorted(n for n, p in by_node if p == "weights")
    assert [doc["nodes"][n]["name"] for n in weighted] == ["Head_node", "Teeth_node", "EyeLeft_node"]
    for n in weighted:
        mesh = doc["meshes"][doc["nodes"][n]["mesh"]]
        tn = mesh["extras"]["targetNames"]
        got = by_node[(n, "weights")].reshape(len(times), len(tn))
        for j, name in enumerate(tn):
            np.testing.assert_allclose(got[:, j], w_csv[:, names.index(name)], atol=1e-6)
    # 3. the head pose: each animated node's world transform is M_t applied to its rest world transform
    heads = sorted(n for n, p in by_node if p == "rotation")
    expect = ["J_Bip_C_Head"] if kind == "rich" else ["Head_node", "EyeLeft_node"]
    assert sorted(doc["nodes"][n]["name"] for n in heads) == sorted(expect)
    m = pose.copy()
    m[:, :3, 3] *= 0.01
    for f in range(len(times)):
        for h in heads:
            local = np.eye(4)
            local[:3, :3] = Rotation.from_quat(by_node[(h, "rotation")][f]).as_matrix() * np.asarray(
                doc["nodes"][h].get("scale", [1, 1, 1]))
            local[:3, 3] = by_node[(h, "translation")][f]
            np.testing.assert_allclose(_world(doc["nodes"], h, {h: local}), m[f] @ _world(doc0["nodes"], h),
                                       atol=2e-6)
    # 4. the animation by name
    side = json.loads(paths["avatar json"].read_text())
    assert side["avatar"] == "avatar.glb" and side["fps"] == pytest.approx(60.0)
    tn = side["nodes"]["Teeth_node"]["targetNames"]
    np.testing.assert_allclose(np.array(side["nodes"]["Teeth_node"]["weights"])[:, tn.index("jawOpen")],
                               w[:, bank.names.index("jawOpen")], atol=1e-6)
    assert set(side["head"]) == set(expect)
    # 5. the validator
    assert errors(validate(paths["glb"])) == []


def test_head_node_option(tmp_path):
    src = rich_avatar(tmp_path / "avatar.glb")
    *_, paths = _export(tmp_path, src, head_node="Neck")
    doc, _ = read_glb(paths["glb"])
    rot = [c["target"]["node"] for c in doc["animations"][0]["channels"] if c["target"]["path"] == "rotation"]
    assert [doc["nodes"][n]["name"] for n in rot] == ["Neck"]
    with pytest.raises(FacebankError, match=r"""avatar\.glb: head_node: no node named 'Nek' \(did you mean "Neck"\?\)"""):
        _export(tmp_path, src, head_node="Nek")


def test_obj_bank_keeps_the_bank_glb(tmp_path):
    """A bank of OBJs (or a GLB facebank wrote) exports as a GLB of the bank; head_node is refused there."""
    from test_gltf import grid_bank

    bank = grid_bank()
    times, w, pose = _take(bank)
    paths = export_take(tmp_path / "a", bank, w, times, head_pose=pose, formats=("glb",))
    assert "avatar json" not in paths
    again = read_bank_gltf(paths["glb"])
    assert avatar_source(again) is None
    with pytest.raises(FacebankError, match="head_node: 'Neck' applies to a bank read from an avatar file"):
        export_take(tmp_path / "b", bank, w, times, formats=("glb",), head_node="Neck")


def test_vrm_expressions_drive_their_targets(tmp_path):
    """A bank of VRM 1.0 expressions: each morph target gets sum_e w_e * bind weight."""
    src = tmp_path / "avatar.vrm"
    build_avatar(src, vrm="1")
    bank = _read_bank(src)
    assert set(bank.names) == {"aa", "happy", "smirk"}
    times, w, _ = _take(bank)
    paths = export_take(tmp_path / "out", bank, w, times, formats=("glb",))
    doc, blob = read_glb(paths["glb"])
    assert doc["extensions"] == json.loads(json.dumps(read_glb(src)[0]["extensions"]))
    col = {n: w[:, i] for i, n in enumerate(bank.names)}
    ch = {c["target"]["node"]: doc["animations"][0]["samplers"][c["sampler"]]["output"]
          for c in doc["animations"][0]["channels"]}
    head = _acc(doc, blob, ch[0]).reshape(len(times), 4)  # jawOpen, eyeBlinkLeft, mouthSmileLeft, viseme_aa
    np.testing.assert_allclose(head[:, 0], 0.5 * col["happy"], atol=1e-6)
    np.testing.assert_allclose(head[:, 1], 0.0)
    np.testing.assert_allclose(head[:, 2], 0.25 * col["smirk"], atol=1e-6)
    np.testing.assert_allclose(head[:, 3], col["aa"], atol=1e-6)
    teeth = _acc(doc, blob, ch[1]).reshape(len(times), 2)
    np.testing.assert_allclose(teeth[:, 1], col["happy"], atol=1e-6)
    assert errors(validate(paths["glb"])) == []


def test_gltf_with_external_files_becomes_one_glb(tmp_path):
    """A .gltf avatar whose buffer and texture are files beside it: the GLB embeds both."""
    glb = rich_avatar(tmp_path / "a.glb")
    js, blob = read_glb(glb)
    img = js["images"][0]
    bv = js["bufferViews"][img.pop("bufferView")]
    (tmp_path / "skin.png").write_bytes(blob[bv["byteOffset"]:bv["byteOffset"] + bv["byteLength"]])
    img.pop("mimeType")
    img["uri"] = "skin.png"
    (tmp_path / "a.bin").write_bytes(blob)
    js["buffers"][0]["uri"] = "a.bin"
    (tmp_path / "avatar.gltf").write_text(json.dumps(js))
    *_, paths = _export(tmp_path, tmp_path / "avatar.gltf")
    doc, out = read_glb(paths["glb"])
    img = doc["images"][0]
    assert img["mimeType"] == "image/png" and "uri" not in img
    v = doc["bufferViews"][img["bufferView"]]
    assert out[v["byteOffset"]:v["byteOffset"] + v["byteLength"]] == (tmp_path / "skin.png").read_bytes()
    assert errors(validate(paths["glb"])) == []
    with pytest.raises(FacebankError, match=r"formats: 'gltf' for the avatar avatar\.gltf"):
        bank = _read_bank(tmp_path / "avatar.gltf")
        export_take(tmp_path / "x", bank, np.zeros((2, bank.n_expressions)), [0, 1], formats=("gltf",))


def test_cli_export_onto_the_avatar(tmp_path, capsys):
    """``facebank export WEIGHTS --bank AVATAR.glb``: the avatar with the take, and the animation by name."""
    from facebank.cli import main

    src = rich_avatar(tmp_path / "avatar.glb")
    bank = _read_bank(src)
    times, w, _ = _take(bank)
    csv = export_take(tmp_path / "w", bank, w, times, formats=("csv",))["csv"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["export", str(csv), "--bank", str(src), "-o", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    assert f"glb: {tmp_path / 'out' / 'face.glb'}" in printed
    assert f"avatar json: {tmp_path / 'out' / 'face_animation.json'}" in printed
    doc, _ = read_glb(tmp_path / "out" / "face.glb")
    assert doc["skins"] == read_glb(src)[0]["skins"] and len(doc["animations"]) == 1


def test_cli_solve_onto_the_avatar(tmp_path, capsys):
    """``facebank solve AVATAR.glb TAKE --map MAP -o OUT --glb``: markers on the avatar's own vertices, the
    take made from known weights; out comes the avatar with the solved weights on every matching mesh."""
    from facebank.cli import main
    from facebank.formats.trc import write_trc
    from facebank.rebuild import rebuild
    from facebank.take import Take

    src = rich_avatar(tmp_path / "avatar.glb")
    bank = _read_bank(src)
    markers = range(0, 16)  # the head mesh's vertices
    (tmp_path / "map.toml").write_text('units = "cm"\n' + "".join(f"[markers.M{v}]\nvertex = {v}\n" for v in markers))
    truth = np.clip(np.random.default_rng(8).random((20, bank.n_expressions)), 0, 1)
    truth[0] = 0  # the first frame is the neutral
    pos = np.stack([rebuild(bank, w)[list(markers)] for w in truth]) * 10.0  # mm
    write_trc(tmp_path / "take.trc", Take(names=tuple(f"M{v}" for v in markers), positions=pos, rate=30.0, units="mm"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["solve", str(src), str(tmp_path / "take.trc"), "--map", str(tmp_path / "map.toml"),
                     "-o", str(tmp_path / "out"), "--glb", "--plain", "--neutral-frame", "0", "--stabilise", "none"]) == 0
    glb = next((tmp_path / "out").glob("*.glb"))
    doc, blob = read_glb(glb)
    assert doc["skins"] == read_glb(src)[0]["skins"] and doc["images"] == read_glb(src)[0]["images"]
    names, _, w = _csv(tmp_path / "out" / "weights.csv")
    ch = {doc["nodes"][c["target"]["node"]]["name"]: doc["animations"][0]["samplers"][c["sampler"]]["output"]
          for c in doc["animations"][0]["channels"] if c["target"]["path"] == "weights"}
    assert sorted(ch) == ["EyeLeft_node", "Head_node", "Teeth_node"]
    teeth = _acc(doc, blob, ch["Teeth_node"]).reshape(len(w), 2)
    np.testing.assert_allclose(teeth[:, 0], w[:, names.index("jawOpen")], atol=1e-6)
    # the solve itself saw the face: the head-mesh shapes come back
    for n in ("jawOpen", "mouthSmileLeft", "viseme_aa"):
        np.testing.assert_allclose(w[:, names.index(n)], truth[:, bank.names.index(n)], atol=1e-3)
    assert errors(validate(glb)) == []


def test_cli_head_node_reaches_the_avatar(tmp_path, capsys):
    """``facebank export W --bank AVATAR.glb --head-node NAME``: the head motion (head.csv beside the
    weights) lands on that node; a misspelt node is one clean error."""
    from facebank.cli import main
    from facebank.formats.headpose import write_head_csv

    src = rich_avatar(tmp_path / "avatar.glb")
    bank = _read_bank(src)
    times, w, _ = _take(bank)
    csv = export_take(tmp_path / "w", bank, w, times, formats=("csv",))["csv"]
    pose = np.tile(np.eye(4), (len(times), 1, 1))
    pose[:, 0, 3] = np.linspace(0, 1, len(times))
    write_head_csv(csv.with_name("head.csv"), times, pose)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["export", str(csv), "--bank", str(src), "-o", str(tmp_path / "out"), "--head-node", "Neck"]) == 0
        doc, _ = read_glb(tmp_path / "out" / "face.glb")
        moved = {doc["nodes"][c["target"]["node"]]["name"] for c in doc["animations"][0]["channels"]
                 if c["target"]["path"] in ("translation", "rotation")}
        assert moved == {"Neck"}
        assert main(["export", str(csv), "--bank", str(src), "-o", str(tmp_path / "o2"), "--head-node", "Nek"]) == 2
    assert """no node named 'Nek' (did you mean "Neck"?)""" in capsys.readouterr().err
