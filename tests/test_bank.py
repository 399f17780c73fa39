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
    with pytest.raises(FacebankError, match=r"bad\.obj: vertex 2 .* should have 3 numbers"):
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
