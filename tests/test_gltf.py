"""glTF / GLB export and import: round trips, animation contents, and the Khronos glTF-Validator.

The validator is the npm package ``gltf-validator`` (version pinned by tools/node/package-lock.json),
installed with ``npm ci --prefix tools/node`` and run through ``tools/validate_gltf.mjs``; the validator
tests skip with that command as the reason when node or the package is missing, or fail instead when
``FACEBANK_REQUIRE_VALIDATOR=1`` (CI).
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facebank.bank import Bank
from facebank.errors import FacebankError
from facebank.formats.gltf import read_bank_gltf, write_gltf

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "tools" / "validate_gltf.mjs"
PACKAGE = REPO / "tools" / "node" / "node_modules" / "gltf-validator"


def _missing(reason: str) -> None:
    # CI sets FACEBANK_REQUIRE_VALIDATOR=1 so that a missing validator fails instead of skipping
    if os.environ.get("FACEBANK_REQUIRE_VALIDATOR"):
        pytest.fail(reason)
    pytest.skip(reason)


def validate(path: Path) -> dict:
    """The validator's report for ``path``; skips the test when the validator is not installed."""
    node = shutil.which("node")
    if node is None:
        _missing("node not found on PATH: the glTF-Validator tests need Node.js >= 18")
    if not PACKAGE.exists():
        _missing(f"gltf-validator not installed in {PACKAGE.parent}: run "
                 "`npm ci --prefix tools/node` (or `npm install --prefix tools/node gltf-validator`)")
    proc = subprocess.run([node, str(SCRIPT), str(path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode in (0, 1), proc.stderr
    return json.loads(proc.stdout)


def errors(report: dict) -> list[dict]:
    return [m for m in report["issues"]["messages"] if m["severity"] == 0]


def grid_bank(nx: int = 6, *, uvs: bool = True) -> Bank:
    """A flat nx*nx grid of quads plus one triangle, in cm, with a sparse, a dense and a zero expression."""
    ys, xs = np.mgrid[0:nx, 0:nx]
    neutral = np.stack([xs.ravel(), ys.ravel(), np.zeros(nx * nx)], 1).astype(np.float32)
    polys = [[j * nx + i, j * nx + i + 1, (j + 1) * nx + i + 1, (j + 1) * nx + i]
             for j in range(nx - 1) for i in range(nx - 1)]
    polys.append([0, nx + 1, 1])
    rng = np.random.default_rng(1)
    d = np.zeros((3, nx * nx, 3), np.float32)
    d[0, :5] = rng.normal(size=(5, 3))
    d[1] = rng.normal(size=(nx * nx, 3))
    return Bank(names=("eyeBlink_L", "jawOpen", "still"), neutral=neutral, deltas=d,
                face_sizes=[len(p) for p in polys], face_vertices=np.concatenate(polys),
                hi=[1.0, 1.5, 1.0], uvs=neutral[:, :2] / nx if uvs else None)


def take(t: int = 8, n: int = 3, seed: int = 2):
    rng = np.random.default_rng(seed)
    times = np.arange(t) / 30.0
    weights = rng.random((t, n))
    pose = np.tile(np.eye(4), (t, 1, 1))
    pose[:, :3, :3] = Rotation.from_rotvec(np.outer(np.linspace(0, 0.08, t), [0.2, 1, 0])).as_matrix()
    pose[:, :3, 3] = np.linspace(0, 1.5, t)[:, None] * [1, -0.5, 0.2]
    return times, weights, pose


def accessor(doc: dict, blob: bytes, i: int) -> np.ndarray:
    """Decode a dense float accessor from a GLB's JSON and binary chunk (independent of the reader)."""
    acc = doc["accessors"][i]
    bv = doc["bufferViews"][acc["bufferView"]]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[acc["type"]]
    assert acc["componentType"] == 5126
    off = bv.get("byteOffset", 0) + acc.get("byteOffset", 0)
    return np.frombuffer(blob, np.float32, acc["count"] * width, off).reshape(acc["count"], width)


def read_glb(path: Path) -> tuple[dict, bytes]:
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2 and length == len(data)
    jlen, jtype = struct.unpack_from("<II", data, 12)
    assert jtype == 0x4E4F534A
    doc = json.loads(data[20:20 + jlen])
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    assert btype == 0x004E4942
    return doc, data[28 + jlen:28 + jlen + blen]


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
@pytest.mark.parametrize("sparse", [None, True, False])
def test_round_trip(tmp_path, suffix, sparse):
    bank = grid_bank()
    path = write_gltf(tmp_path / f"face{suffix}", bank, sparse=sparse)
    back = read_bank_gltf(path)
    assert back.names == bank.names
    np.testing.assert_allclose(back.neutral, bank.neutral, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(back.deltas, bank.deltas, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(back.face_sizes, bank.face_sizes)
    np.testing.assert_array_equal(back.face_vertices, bank.face_vertices)
    np.testing.assert_allclose(back.uvs, bank.uvs, atol=1e-7)
    np.testing.assert_array_equal(back.hi, bank.hi)


def test_units_metres(tmp_path):
    bank = grid_bank(uvs=False)
    doc, blob = read_glb(write_gltf(tmp_path / "f.glb", bank, units="cm"))
    pos = accessor(doc, blob, doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"])
    np.testing.assert_allclose(pos, bank.neutral * 0.01, rtol=1e-6)
    assert doc["meshes"][0]["extras"]["targetNames"] == list(bank.names)
    mm = read_bank_gltf(tmp_path / "f.glb", units="mm")
    np.testing.assert_allclose(mm.neutral, bank.neutral * 10, rtol=1e-6)
    assert mm.uvs is None


def test_animation_contents(tmp_path):
    bank = grid_bank()
    times, weights, pose = take()
    path = write_gltf(tmp_path / "take.glb", bank, weights=weights, times=times, head_pose=pose, name="hero")
    doc, blob = read_glb(path)
    (anim,) = doc["animations"]
    by_path = {c["target"]["path"]: anim["samplers"][c["sampler"]] for c in anim["channels"]}
    assert set(by_path) == {"weights", "rotation", "translation"}
    assert all(c["target"]["node"] == 0 for c in anim["channels"]) and doc["nodes"][0]["name"] == "hero"
    for s in by_path.values():
        assert s["interpolation"] == "LINEAR"
        np.testing.assert_array_equal(accessor(doc, blob, s["input"])[:, 0], times.astype(np.float32))
    w = accessor(doc, blob, by_path["weights"]["output"]).reshape(len(times), bank.n_expressions)
    np.testing.assert_array_equal(w, weights.astype(np.float32))
    q = accessor(doc, blob, by_path["rotation"]["output"])
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), pose[:, :3, :3], atol=1e-6)
    tr = accessor(doc, blob, by_path["translation"]["output"])
    np.testing.assert_allclose(tr, pose[:, :3, 3] * 0.01, rtol=1e-6, atol=1e-9)  # cm -> m
    t_acc = doc["accessors"][by_path["weights"]["input"]]
    assert t_acc["min"] == [0.0] and t_acc["max"] == [float(np.float32(times[-1]))]


def test_static_weights(tmp_path):
    doc, _ = read_glb(write_gltf(tmp_path / "s.glb", grid_bank(), weights=[0.25, 0.5, 0.0]))
    assert "animations" not in doc
    assert doc["meshes"][0]["weights"] == [0.25, 0.5, 0.0]


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_validator_accepts_export(tmp_path, suffix):
    bank = grid_bank()
    times, weights, pose = take()
    teeth = grid_bank(4, uvs=False)
    path = write_gltf(tmp_path / f"take{suffix}", bank, weights=weights, times=times, head_pose=pose,
                      accessories=[("teeth", teeth, np.full((len(times), 3), 0.5))], target_normals=True)
    report = validate(path)
    assert errors(report) == [], errors(report)
    assert report["issues"]["numErrors"] == 0
    assert report["info"]["animationCount"] == 1 and report["info"]["drawCallCount"] == 2


def test_validator_ict_bank(ict_bank, tmp_path):
    times, _, pose = take(t=12)
    weights = np.random.default_rng(3).random((12, ict_bank.n_expressions))
    path = write_gltf(tmp_path / "ict.glb", ict_bank, weights=weights, times=times, head_pose=pose)
    report = validate(path)
    assert report["issues"]["numErrors"] == 0, errors(report)[:5]
    back = read_bank_gltf(path)
    assert back.names == ict_bank.names
    np.testing.assert_allclose(back.deltas, ict_bank.deltas, atol=1e-5)  # cm; float32 through metres
    np.testing.assert_array_equal(back.face_vertices, ict_bank.face_vertices)


def test_bad_arguments(tmp_path):
    bank = grid_bank()
    times, weights, pose = take()
    with pytest.raises(FacebankError, match=r"face\.fbx: expected a \.glb or \.gltf file name, got '\.fbx'"):
        write_gltf(tmp_path / "face.fbx", bank)
    with pytest.raises(FacebankError, match=r"weights: expected shape \(T, 3\), got \(8, 2\)"):
        write_gltf(tmp_path / "a.glb", bank, weights=weights[:, :2], times=times)
    with pytest.raises(FacebankError, match=r"times: required with an animation of 8 frames"):
        write_gltf(tmp_path / "a.glb", bank, weights=weights)
    with pytest.raises(FacebankError, match=r"times: must be finite and strictly increasing, frame 3"):
        write_gltf(tmp_path / "a.glb", bank, weights=weights, times=np.r_[0, 1, 2, 2, 4, 5, 6, 7.0])
    skew = pose.copy()
    skew[2, 0, 1] += 0.1
    with pytest.raises(FacebankError, match=r"head_pose: frame 2 is not a rotation \+ translation"):
        write_gltf(tmp_path / "a.glb", bank, weights=weights, times=times, head_pose=skew)
    with pytest.raises(FacebankError, match=r"head_pose: expected shape \(8, 4, 4\), got \(7, 4, 4\)"):
        write_gltf(tmp_path / "a.glb", bank, weights=weights, times=times, head_pose=pose[:7])
    with pytest.raises(FacebankError, match=r"units: unknown units 'furlong'"):
        write_gltf(tmp_path / "a.glb", bank, units="furlong")


def test_bad_files(tmp_path):
    junk = tmp_path / "junk.glb"
    junk.write_bytes(b"this is not a glb")
    with pytest.raises(FacebankError, match=r"junk\.glb: not a readable glTF/GLB file"):
        read_bank_gltf(junk)
    with pytest.raises(FacebankError, match=r"missing\.glb: file not found"):
        read_bank_gltf(tmp_path / "missing.glb")
    path = write_gltf(tmp_path / "f.gltf", grid_bank())
    path.with_suffix(".bin").unlink()
    with pytest.raises(FacebankError, match=r"f\.gltf: buffers\[0\]\.uri: 'f\.bin' not found"):
        read_bank_gltf(path)


def _foreign_gltf(tmp_path, **extra) -> Path:
    """A minimal glTF as another tool might write it: data-URI buffer, no indices, no target names."""
    import base64

    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    tgt = np.array([[0, 0, 0.5], [0, 0, 0], [0, 0, 0]], np.float32)
    blob = pos.tobytes() + tgt.tobytes()
    doc = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "targets": [{"POSITION": 1}]}]}],
        "buffers": [{"byteLength": len(blob),
                     "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36},
                        {"buffer": 0, "byteOffset": 36, "byteLength": 36}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                       "min": [0, 0, 0], "max": [1, 1, 0]},
                      {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC3",
                       "min": [0, 0, 0], "max": [0, 0, 0.5]}],
        **extra,
    }
    path = tmp_path / "foreign.gltf"
    path.write_text(json.dumps(doc))
    return path


def test_read_foreign_gltf(tmp_path):
    bank = read_bank_gltf(_foreign_gltf(tmp_path), units="m")
    assert bank.names == ("target_0",)
    np.testing.assert_array_equal(bank.triangles, [[0, 1, 2]])
    np.testing.assert_allclose(bank.deltas[0, 0], [0, 0, 0.5])
    with pytest.raises(FacebankError, match=r"foreign\.gltf: extensionsRequired \['KHR_draco_mesh_compression'\]"):
        read_bank_gltf(_foreign_gltf(tmp_path, extensionsRequired=["KHR_draco_mesh_compression"],
                                     extensionsUsed=["KHR_draco_mesh_compression"]))


def test_animation_carries_the_sample_rate(tmp_path):
    """``extras.facebank``: the take's rate and frame count, for an importer's scene rate and range."""
    times, weights, pose = take(t=12)
    path = write_gltf(tmp_path / "a.glb", grid_bank(), weights=weights, times=times * 0.5, head_pose=pose)
    doc, _ = read_glb(path)
    assert doc["animations"][0]["extras"]["facebank"] == {"frames": 12, "fps": pytest.approx(60.0)}
