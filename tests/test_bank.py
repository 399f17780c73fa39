"""Bank loading from OBJ folders: topology checks, error messages, cache, the real ICT-FaceKit bank."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from facebank import Bank, FacebankError
from facebank.formats.obj import load_bank, read_obj, write_obj

QUAD = """v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 2 0.5 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vt 1 0.5
f 1/1 2/2 3/3 4/4
f 2/2 5/5 3/3
"""


def _write_bank(folder, shapes=None, neutral_text=QUAD):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "neutral.obj").write_text(neutral_text)
    shapes = shapes or {"smile": 0.5, "blink": -0.25}
    for name, dz in shapes.items():
        lines = []
        for line in neutral_text.splitlines():
            if line.startswith("v "):
                x, y, z = map(float, line.split()[1:])
                line = f"v {x} {y} {z + dz * x}"
            lines.append(line)
        (folder / f"{name}.obj").write_text("\n".join(lines) + "\n")
    return folder


def test_read_obj_triangulates_quads_and_reads_uvs(tmp_path):
    p = tmp_path / "m.obj"
    p.write_text(QUAD)
    mesh = read_obj(p)
    assert mesh.vertices.shape == (5, 3)
    assert mesh.face_sizes.tolist() == [4, 3]
    assert mesh.face_vertices.tolist() == [0, 1, 2, 3, 1, 4, 2]
    np.testing.assert_allclose(mesh.uvs[4], [1, 0.5])
    bank = Bank(names=(), neutral=mesh.vertices, deltas=np.zeros((0, 5, 3)),
                face_sizes=mesh.face_sizes, face_vertices=mesh.face_vertices)
    assert bank.triangles.tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 2]]
    assert bank.tri_face.tolist() == [0, 0, 1]


def test_load_bank_deltas_names_bounds(tmp_path):
    folder = _write_bank(tmp_path / "bank")
    bank = load_bank(folder, cache_dir=tmp_path / "cache")
    assert bank.names == ("blink", "smile")
    np.testing.assert_allclose(bank.deltas[1, :, 2], 0.5 * bank.neutral[:, 0], atol=1e-6)
    np.testing.assert_allclose(bank.deltas[:, :, :2], 0)
    assert bank.lo.tolist() == [0, 0] and bank.hi.tolist() == [1, 1]


def test_cache_is_used_then_rebuilt_when_a_file_changes(tmp_path):
    folder = _write_bank(tmp_path / "bank")
    cache = tmp_path / "cache"
    first = load_bank(folder, cache_dir=cache)
    assert len(list(cache.glob("bank-*.npz"))) == 1
    again = load_bank(folder, cache_dir=cache)
    np.testing.assert_array_equal(first.deltas, again.deltas)
    # change one expression (new size and mtime): the cache key changes and the new data is read
    text = (folder / "smile.obj").read_text().replace("v 1.0 0.0 0.5", "v 1.0 0.0 0.75")
    (folder / "smile.obj").write_text(text)
    st = (folder / "smile.obj").stat()
    os.utime(folder / "smile.obj", ns=(st.st_atime_ns, st.st_mtime_ns + 10_000_000))
    changed = load_bank(folder, cache_dir=cache)
    assert changed.deltas[1, 1, 2] == pytest.approx(0.75)


def test_error_mismatched_vertex_count_names_file(tmp_path):
    folder = _write_bank(tmp_path / "bank")
    text = (folder / "smile.obj").read_text().replace("v 2.0 0.5 1.0\n", "")
    (folder / "smile.obj").write_text(text)
    with pytest.raises(FacebankError, match=r"smile\.obj: 4 vertices, the neutral neutral\.obj has 5"):
        load_bank(folder, use_cache=False)


def test_error_mismatched_faces_names_first_face(tmp_path):
    folder = _write_bank(tmp_path / "bank")
    text = (folder / "blink.obj").read_text().replace("f 2/2 5/5 3/3", "f 2/2 3/3 5/5")
    (folder / "blink.obj").write_text(text)
    with pytest.raises(FacebankError, match=r"blink\.obj: face 2 differs from the neutral"):
        load_bank(folder, use_cache=False)


def test_error_nan_vertex(tmp_path):
    folder = _write_bank(tmp_path / "bank")
    text = (folder / "smile.obj").read_text().replace("v 1.0 1.0 0.5", "v 1.0 nan 0.5")
    (folder / "smile.obj").write_text(text)
    with pytest.raises(FacebankError, match=r"smile\.obj: vertex 3 is not finite"):
        load_bank(folder, use_cache=False)


def test_error_missing_faces_and_neutral(tmp_path):
    folder = tmp_path / "bank"
    folder.mkdir()
    (folder / "neutral.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(FacebankError, match=r"neutral\.obj: no faces"):
        load_bank(folder, use_cache=False)
    with pytest.raises(FacebankError, match=r"no neutral mesh face\.obj \(choose it with --neutral"):
        load_bank(folder, neutral="face", use_cache=False)


def test_error_short_vertex_line(tmp_path):
    p = tmp_path / "bad.obj"
    p.write_text("v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(FacebankError, match=r"bad\.obj: vertex 2 \(.v 1 0.\) has 2 numbers, expected 3 or 4"):
        read_obj(p)


def test_write_obj_round_trip(tmp_path):
    p = tmp_path / "m.obj"
    p.write_text(QUAD)
    mesh = read_obj(p)
    q = write_obj(tmp_path / "out.obj", mesh.vertices + 0.125, mesh.face_sizes, mesh.face_vertices)
    back = read_obj(q)
    np.testing.assert_allclose(back.vertices, mesh.vertices + 0.125, atol=1e-6)
    assert back.face_vertices.tolist() == mesh.face_vertices.tolist()


def test_ict_bank_loads_with_its_topology(ict_bank):
    assert ict_bank.n_vertices == 26719
    assert ict_bank.n_expressions == 57
    assert "jawOpen" in ict_bank.names and "generic_neutral_mesh" not in ict_bank.names
    jaw = np.abs(ict_bank.deltas[ict_bank.index("jawOpen")]).max()
    assert 3.0 < jaw < 5.0  # about 4.2 cm per NOTICE.md
    assert len(ict_bank.face_sizes) == 26384
    assert ict_bank.triangles.shape == (25836 * 2 + 548, 3)


def test_ict_warm_load_reads_the_cache(ict_dir, tmp_path):
    cache = tmp_path / "c"
    load_bank(ict_dir, neutral="generic_neutral_mesh", cache_dir=cache)
    t = time.perf_counter()
    bank = load_bank(ict_dir, neutral="generic_neutral_mesh", cache_dir=cache)
    elapsed = time.perf_counter() - t
    assert bank.n_expressions == 57
    print(f"ICT warm load {elapsed * 1e3:.1f} ms")  # reported, not asserted (no timing thresholds)


# ---------------------------------------------------------------------------------------------------
# OBJ lines that used to read wrongly, and the content-keyed cache

@pytest.mark.parametrize("text, message", [
    ("v 0 0 0 9\nv 1 0\nv 0 1 0\nf 1 2 3\n", r"bad\.obj: vertex 2 \('v 1 0'\) has 2 numbers"),
    ("v 0 0 0 9 9\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", r"bad\.obj: vertex 1 \('v 0 0 0 9 9'\) has 5 numbers"),
    ("v 0 0 0\nv 1 x 0\nv 0 1 0\nf 1 2 3\n", r"bad\.obj: vertex 2 \('v 1 x 0'\): 'x' is not a number"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999\n",
     r"bad\.obj: a face has a vertex index that is not an integer in 1\.\.3"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", r"bad\.obj: face 1 refers to a vertex outside 1\.\.3"),
])
def test_obj_damage_is_refused(tmp_path, text, message):
    p = tmp_path / "bad.obj"
    p.write_text(text)
    with pytest.raises(FacebankError, match=message):
        read_obj(p)


def test_obj_comments_tabs_and_vertex_colours_read(tmp_path):
    p = tmp_path / "ok.obj"
    # a trailing comment, a tab after the keyword (once skipped, renumbering every later vertex),
    # x y z r g b colours, an indented line
    p.write_text("v 0 0 0 # origin\nv\t1 0 0\nv 1 1 0 0.5 0.5 0.5\n  v 0 1 0\nf 1 2 3 4 # quad\n")
    mesh = read_obj(p)
    np.testing.assert_array_equal(mesh.vertices, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    assert mesh.face_vertices.tolist() == [0, 1, 2, 3]


def test_cache_is_keyed_on_content_not_mtime(tmp_path):
    """``cp -p`` of an edited file keeps its size and modification time: the cache must still miss."""
    folder = _write_bank(tmp_path / "bank")
    cache = tmp_path / "cache"
    load_bank(folder, cache_dir=cache)
    f = folder / "smile.obj"
    st = f.stat()
    text = f.read_text()
    assert "v 1.0 0.0 0.5" in text
    f.write_text(text.replace("v 1.0 0.0 0.5", "v 1.0 0.0 0.7"))  # same size
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert f.stat().st_size == st.st_size and f.stat().st_mtime_ns == st.st_mtime_ns
    changed = load_bank(folder, cache_dir=cache)
    assert changed.deltas[1, 1, 2] == pytest.approx(0.7)
    assert len(list(cache.glob("bank-*.npz"))) == 2


@pytest.mark.parametrize("damage", ["truncate", "garbage", "wrong_arrays"])
def test_damaged_cache_is_rebuilt(tmp_path, damage):
    folder = _write_bank(tmp_path / "bank")
    cache = tmp_path / "cache"
    good = load_bank(folder, cache_dir=cache)
    (npz,) = cache.glob("bank-*.npz")
    if damage == "truncate":
        npz.write_bytes(npz.read_bytes()[:200])
    elif damage == "garbage":
        npz.write_bytes(b"PK\x03\x04" + os.urandom(500))
    else:
        np.savez(npz.with_suffix(".tmp.npz"), names=np.array(["x"]), neutral=np.zeros((2, 3)),
                 deltas=np.zeros((3, 2, 3)), face_sizes=np.array([3]), face_vertices=np.array([0, 1, 1]),
                 uvs=np.zeros((0, 2)))
        os.replace(npz.with_suffix(".tmp.npz"), npz)
    back = load_bank(folder, cache_dir=cache)
    np.testing.assert_array_equal(back.deltas, good.deltas)
    assert back.names == good.names
    again = load_bank(folder, cache_dir=cache)  # the rebuilt cache serves the next load
    np.testing.assert_array_equal(again.neutral, good.neutral)


def test_load_bank_reads_gltf_with_a_mesh_choice(tmp_path):
    from facebank.formats.gltf import write_gltf

    folder = _write_bank(tmp_path / "bank")
    bank = load_bank(folder, use_cache=False)
    glb = write_gltf(tmp_path / "face.glb", bank, units="cm")
    back = load_bank(glb, mesh="face")
    assert back.names == bank.names
    np.testing.assert_allclose(back.neutral, bank.neutral, atol=1e-6)
    with pytest.raises(FacebankError, match=r"face\.glb: mesh: no mesh or node named 'nose' \(meshes: face\)"):
        load_bank(glb, mesh="nose")
    with pytest.raises(FacebankError, match=r"bank: mesh='face' selects a mesh of a glTF file"):
        load_bank(folder, mesh="face")
