"""Avatar files as banks: several meshes joined by target name with their node transforms,
KHR_mesh_quantization, texture-only required extensions, VRM expressions, and the files to refuse.

The files are built here with pygltflib (``tests/avatars.py``); expected values are the parts' positions
and targets put through their world transforms by numpy."""

from __future__ import annotations

import json
import struct
import warnings

import numpy as np
import pytest

from avatars import build_avatar, default_parts, expected
from facebank.errors import FacebankError
from facebank.formats.gltf import read_bank_gltf

NAMES = ["jawOpen", "eyeBlinkLeft", "mouthSmileLeft", "viseme_aa", "eyeLookUpLeft"]


def _check(bank, parts, use, names, atol=1e-7):
    neutral, deltas = expected(parts, use, names)
    assert bank.names == tuple(names)
    np.testing.assert_allclose(bank.neutral, neutral, atol=atol)
    np.testing.assert_allclose(bank.deltas, deltas, atol=atol)


def test_default_joins_the_meshes_that_share_target_names(tmp_path):
    """Face + teeth + eye as one character, with the node transforms (scale 2, scale 100 and a rotation,
    a child node), the hair (no targets) and a prop (targets of its own) left out."""
    parts = build_avatar(tmp_path / "rpm.glb")
    with pytest.warns(UserWarning, match=r"rpm\.glb: meshes sharing no target name with the main mesh are left "
                                         r"out: 'Prop_node' \(choose with mesh=\)"):
        bank = read_bank_gltf(tmp_path / "rpm.glb", units="m")
    _check(bank, parts, [0, 1, 2], NAMES)
    # not the 3-vertex eye alone (the old default: the first mesh with targets could be the eye)
    assert bank.n_vertices == 16 + 4 + 3
    # the eye's targets only move eye vertices, the teeth lack eyeBlinkLeft
    assert not bank.deltas[bank.index("eyeLookUpLeft"), :20].any()
    assert not bank.deltas[bank.index("eyeBlinkLeft"), 16:20].any()
    with pytest.warns(UserWarning, match="left out"):
        cm = read_bank_gltf(tmp_path / "rpm.glb", units="cm")
    np.testing.assert_allclose(cm.neutral, bank.neutral * 100, rtol=1e-6)


def test_choose_meshes_by_mesh_or_node_name(tmp_path):
    parts = build_avatar(tmp_path / "rpm.glb")
    head = read_bank_gltf(tmp_path / "rpm.glb", units="m", mesh="Head")
    _check(head, parts, [0], ["jawOpen", "eyeBlinkLeft", "mouthSmileLeft", "viseme_aa"])
    both = read_bank_gltf(tmp_path / "rpm.glb", units="m", mesh=["Head_node", "Prop"])
    _check(both, parts, [0, 4], ["jawOpen", "eyeBlinkLeft", "mouthSmileLeft", "viseme_aa", "wiggle"])
    with pytest.raises(FacebankError, match=r"rpm\.glb: mesh: no mesh or node named 'Face' \(meshes: Head, Teeth, "
                                            r"EyeLeft, Hair, Prop\)"):
        read_bank_gltf(tmp_path / "rpm.glb", mesh="Face")
    with pytest.raises(FacebankError, match=r"rpm\.glb: the selected mesh\(es\) 'Hair_node' have no morph targets"):
        read_bank_gltf(tmp_path / "rpm.glb", mesh="Hair")


def test_mesh_quantization_is_decoded_with_the_node_scale(tmp_path):
    parts = default_parts()
    parts[1].parent = None  # quantized parts carry their own dequantising transform
    parts = build_avatar(tmp_path / "q.glb", parts, quantized=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bank = read_bank_gltf(tmp_path / "q.glb", units="m")
    _check(bank, parts, [0, 1, 2], NAMES, atol=1e-6)
    raw = json.loads((tmp_path / "q.glb").read_bytes()[20:20 + struct.unpack_from("<I", (tmp_path / "q.glb").read_bytes(), 12)[0]])
    assert raw["extensionsRequired"] == ["KHR_mesh_quantization"]
    assert raw["accessors"][raw["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]["componentType"] == 5123


def test_texture_only_required_extension_is_skipped_with_a_note(tmp_path):
    parts = build_avatar(tmp_path / "vroid.glb", required=("EXT_texture_webp",))
    with pytest.warns(UserWarning, match=r"vroid\.glb: extensionsRequired \['EXT_texture_webp'\] concern materials "
                                         r"or textures only; the geometry is read without them"):
        bank = read_bank_gltf(tmp_path / "vroid.glb", units="m", mesh="Head")
    _check(bank, parts, [0], ["jawOpen", "eyeBlinkLeft", "mouthSmileLeft", "viseme_aa"])
    build_avatar(tmp_path / "draco.glb", required=("KHR_draco_mesh_compression", "EXT_texture_webp"))
    with pytest.raises(FacebankError, match=r"draco\.glb: extensionsRequired \['KHR_draco_mesh_compression'\]: "
                                            r"facebank reads plain or KHR_mesh_quantization geometry only"):
        read_bank_gltf(tmp_path / "draco.glb")


@pytest.mark.parametrize("version", ["0", "1"])
def test_vrm_expressions_become_the_expressions(tmp_path, version):
    parts = build_avatar(tmp_path / "avatar.vrm", vrm=version)
    bank = read_bank_gltf(tmp_path / "avatar.vrm", units="m")
    _, d = expected(parts, [0, 1], ["jawOpen", "eyeBlinkLeft", "mouthSmileLeft", "viseme_aa"])
    face_t = d  # (4, 20, 3): the face's four targets over face + teeth vertices
    teeth_smile = expected(parts, [0, 1], ["mouthSmileLeft"])[1][0]
    if version == "0":
        # a: viseme_aa at 100 %; joy: jawOpen at 50 % and the teeth's target 1 (mouthSmileLeft);
        # the neutral group has no binds and is left out
        assert bank.names == ("a", "joy")
        np.testing.assert_allclose(bank.deltas[0], face_t[3] * np.r_[np.ones(16), np.zeros(4)][:, None], atol=1e-7)
        want = face_t[0] * 0.5 * np.r_[np.ones(16), np.zeros(4)][:, None] + teeth_smile * np.r_[np.zeros(16), np.ones(4)][:, None]
        np.testing.assert_allclose(bank.deltas[1], want, atol=1e-7)
    else:
        assert bank.names == ("aa", "happy", "smirk")
        np.testing.assert_allclose(bank.deltas[2], face_t[2] * 0.25 * np.r_[np.ones(16), np.zeros(4)][:, None], atol=1e-7)
    assert bank.n_vertices == 20  # the meshes the expressions bind: face and teeth


def test_no_targets_is_refused(tmp_path):
    parts = [p for p in default_parts() if not p.targets]
    build_avatar(tmp_path / "static.glb", parts)
    with pytest.raises(FacebankError, match=r"static\.glb: no mesh carries morph targets, expected at least one "
                                            r"expression"):
        read_bank_gltf(tmp_path / "static.glb")


def _rewrite_json(path, edit):
    data = path.read_bytes()
    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + jlen])
    edit(doc)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + data[20 + jlen:]
    path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)


def test_target_names_of_the_wrong_length_are_refused(tmp_path):
    path = tmp_path / "names.glb"
    build_avatar(path)
    _rewrite_json(path, lambda d: d["meshes"][0]["extras"]["targetNames"].pop())
    with pytest.raises(FacebankError, match=r"names\.glb: meshes\[0\]\.extras\.targetNames: 3 names for 4 morph "
                                            r"targets, expected one name a target"):
        read_bank_gltf(path)
    _rewrite_json(path, lambda d: d["meshes"][0]["extras"].update(targetNames=["a", "a", "b", "c"]))
    with pytest.raises(FacebankError, match=r"targetNames: name 'a' appears twice"):
        read_bank_gltf(path)


def test_node_cycles_and_bad_structure_are_refused(tmp_path):
    path = tmp_path / "cycle.glb"
    build_avatar(path)
    _rewrite_json(path, lambda d: d["nodes"][1].update(children=[0]))
    with pytest.raises(FacebankError, match=r"cycle\.glb: nodes\[1\]\.children: node 0 has two parents|cycle"):
        read_bank_gltf(path)
    tiny = tmp_path / "tiny.gltf"
    tiny.write_text('{"meshes":[{"primitives":[{"attributes":{"POSITION":0}}]}]}')  # the 59-byte case
    with pytest.raises(FacebankError, match=r"tiny\.gltf: no mesh carries morph targets"):
        read_bank_gltf(tiny)
    tiny.write_text('{"meshes":[{"primitives":[{"attributes":{"POSITION":0},"targets":[{"POSITION":0}]}]}]}')
    with pytest.raises(FacebankError, match=r"tiny\.gltf: meshes\[0\]\.primitives\[0\]\.attributes\.POSITION: "
                                            r"index 0 outside accessors\[0\.\.-1\]"):
        read_bank_gltf(tiny)


def test_face_sizes_asking_for_more_than_the_file_holds(tmp_path):
    from test_gltf import grid_bank

    from facebank.formats.gltf import write_gltf

    path = write_gltf(tmp_path / "f.glb", grid_bank())
    _rewrite_json(path, lambda d: d["meshes"][0]["extras"]["facebank"].update(faceSizes=[[4, 2 ** 36]]))
    with pytest.raises(FacebankError, match=r"f\.glb: meshes\[0\]\.extras\.facebank\.faceSizes: describe more than "
                                            r"\d+ triangles, the mesh has 51"):
        read_bank_gltf(path)


def test_skinned_mesh_is_read_in_its_rest_pose(tmp_path):
    """A skinned mesh ignores its node's transform; its joints (world x inverse bind) place it."""
    path = tmp_path / "skin.glb"
    parts = build_avatar(path, [default_parts()[0]])
    ibm = np.eye(4)
    ibm[:3, 3] = [0, -1.0, 0]  # the inverse bind matrix moves the mesh down 1 m ...

    def edit(doc):  # the matrices, joints and weights go after the mesh data in the BIN chunk
        doc["nodes"].append({"name": "joint", "translation": [0.5, 0, 0]})  # ... and the joint 0.5 m right
        doc["scenes"][0]["nodes"].append(1)
        doc["skins"] = [{"joints": [1], "inverseBindMatrices": len(doc["accessors"])}]
        doc["nodes"][0]["skin"] = 0
        blen = doc["buffers"][0]["byteLength"]
        doc["bufferViews"].append({"buffer": 0, "byteOffset": blen, "byteLength": 64})
        doc["accessors"].append({"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5126, "count": 1,
                                 "type": "MAT4"})
        doc["buffers"][0]["byteLength"] = blen + 64
        prim = doc["meshes"][0]["primitives"][0]
        prim["attributes"]["JOINTS_0"] = len(doc["accessors"])
        doc["bufferViews"].append({"buffer": 0, "byteOffset": blen + 64, "byteLength": 16 * 4})
        doc["accessors"].append({"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5121, "count": 16,
                                 "type": "VEC4"})
        prim["attributes"]["WEIGHTS_0"] = len(doc["accessors"])
        doc["bufferViews"].append({"buffer": 0, "byteOffset": blen + 128, "byteLength": 16 * 16})
        doc["accessors"].append({"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5126, "count": 16,
                                 "type": "VEC4"})

    data = path.read_bytes()
    jlen = struct.unpack_from("<I", data, 12)[0]
    blen = struct.unpack_from("<I", data, 20 + jlen)[0]
    w = np.zeros((16, 4), np.float32)
    w[:, 0] = 1
    extra = ibm.T.astype(np.float32).tobytes() + np.zeros((16, 4), np.uint8).tobytes() + w.tobytes()
    new_bin = data[28 + jlen:28 + jlen + blen] + extra
    path.write_bytes(data[:20 + jlen] + struct.pack("<II", len(new_bin), 0x004E4942) + new_bin)
    fixed = path.read_bytes()
    path.write_bytes(fixed[:8] + struct.pack("<I", len(fixed)) + fixed[12:])
    _rewrite_json(path, edit)
    bank = read_bank_gltf(path, units="m")
    np.testing.assert_allclose(bank.neutral, parts[0].positions + [0.5, -1.0, 0], atol=1e-6)
    np.testing.assert_allclose(bank.deltas[0], parts[0].targets["jawOpen"], atol=1e-7)


def test_vrm_mesh_choice_without_expressions_uses_its_targets(tmp_path):
    parts = build_avatar(tmp_path / "avatar.vrm", vrm="0")
    bank = read_bank_gltf(tmp_path / "avatar.vrm", units="m", mesh="EyeLeft")  # no VRM group binds the eye
    _check(bank, parts, [2], ["eyeLookUpLeft", "eyeBlinkLeft"])
