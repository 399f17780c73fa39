"""Marker maps: TOML parsing, binding to a bank, error messages naming the marker."""

from __future__ import annotations

import numpy as np
import pytest

from facebank import Bank, FacebankError
from facebank.formats.maptoml import parse_map, read_map, write_map


@pytest.fixture()
def bank():
    rng = np.random.default_rng(0)
    neutral = rng.normal(size=(6, 3))
    return Bank(names=("a", "b"), neutral=neutral, deltas=rng.normal(size=(2, 6, 3)),
                face_sizes=[3, 3, 4], face_vertices=[0, 1, 2, 2, 3, 4, 1, 2, 4, 5])


def _map(text, tmp_path):
    p = tmp_path / "map.toml"
    p.write_text(text)
    return read_map(p)


def test_bind_vertex_triangle_face(bank, tmp_path):
    m = _map("""units = "cm"
[markers.Chin]
vertex = 3
weight = 2.0
[markers.Lip]
triangle = [0, 1, 2]
barycentric = [0.2, 0.3, 0.5]
gain = [1.0, 2.0, 0.5]
[markers.Quad]
face = 2
barycentric = [1, 0, 0]
""", tmp_path)
    b = m.bind(bank)
    assert b.names == ("Chin", "Lip", "Quad")
    np.testing.assert_allclose(b.points(bank.neutral)[0], bank.neutral[3], atol=1e-6)
    lip = 0.2 * bank.neutral[0] + 0.3 * bank.neutral[1] + 0.5 * bank.neutral[2]
    np.testing.assert_allclose(b.points(bank.neutral)[1], lip, atol=1e-6)
    np.testing.assert_allclose(b.points(bank.neutral)[2], bank.neutral[1], atol=1e-6)  # face 2 starts at vertex 1
    assert b.weights.tolist() == [2.0, 1.0, 1.0]
    a = b.design(bank)
    assert a.shape == (9, 2)
    np.testing.assert_allclose(a[3:6, 1], 0.2 * bank.deltas[1, 0] + 0.3 * bank.deltas[1, 1] + 0.5 * bank.deltas[1, 2],
                               atol=1e-6)
    assert b.design(bank, dims=2).shape == (6, 2)


def test_round_trip(bank, tmp_path):
    m = _map("""units = "mm"
[stabilise]
markers = ["Chin", "Nose", "Brow"]
[markers.Chin]
vertex = 3
[markers."Lip Upper"]
triangle = [0, 1, 2]
barycentric = [0.2, 0.3, 0.5]
gain = [1.0, 2.0, 0.5]
""", tmp_path)
    p = write_map(tmp_path / "out.toml", m, header="test")
    back = read_map(p)
    assert back.markers == m.markers and back.units == "mm"
    assert back.stabilise == ("Chin", "Nose", "Brow")


@pytest.mark.parametrize("body, message", [
    ("[markers.Chin]\nvertex = 99\n", r"markers\.Chin: vertex 99 is out of range 0\.\.5"),
    ("[markers.Lip]\ntriangle = [0, 1, 2]\nbarycentric = [0.5, 0.5, 0.5]\n",
     r"markers\.Lip: barycentric \[0\.5, 0\.5, 0\.5\] must be non-negative and sum to 1"),
    ("[markers.Lip]\ntriangle = [0, 1]\nbarycentric = [0.5, 0.5, 0]\n", r"markers\.Lip: triangle must be a list of 3"),
    ("[markers.Lip]\ntriangle = [0, 1, 2]\n", r"markers\.Lip: triangle needs barycentric"),
    ("[markers.Lip]\nvertex = 1\nface = 2\n", r"markers\.Lip: give exactly one of vertex, triangle or face"),
    ("[markers.Lip]\nvertx = 1\n", r"markers\.Lip: unknown key 'vertx'"),
    ("[markers.Lip]\nvertex = 1\nweight = \"big\"\n", r"markers\.Lip: weight must be a number"),
    ("[markers.Lip]\nvertex = 1\nweight = -1.0\n", r"markers\.Lip: weight must be a finite number >= 0"),
    ("units = \"furlong\"\n[markers.Lip]\nvertex = 1\n", r"units: unknown units 'furlong'"),
    ("units = \"cm\"\n", r"no \[markers\.NAME\] tables"),
    ("[markers.Lip\nvertex = 1\n", r"map\.toml: not valid TOML"),
])
def test_bad_entries_name_the_marker(bank, tmp_path, body, message):
    with pytest.raises(FacebankError, match=message):
        _map(body, tmp_path).bind(bank)


def test_duplicate_name_in_memory_map(bank):
    from facebank import MarkerEntry, MarkerMap

    m = MarkerMap(markers=(MarkerEntry("A", vertex=1), MarkerEntry("A", vertex=2)), source="mine")
    with pytest.raises(FacebankError, match=r"mine: markers\.A: marker name appears twice"):
        m.bind(bank)


def test_parse_map_types_its_tables():
    m = parse_map({"units": "cm", "markers": {"A": {"vertex": 0}},
                   "registration": {"linear": [[2, 0, 0], [0, 2, 0], [0, 0, 2]]}, "stabilise": {"markers": ["a", "b", "c"]}})
    np.testing.assert_array_equal(m.linear, 2 * np.eye(3))
    assert m.stabilise == ("a", "b", "c") and m.registration.scale == 1.0


@pytest.mark.parametrize("tables, message", [
    ({"registration": {"linear": [[1, 0], [0, 1]]}}, r"registration\.linear: expected a 3x3 matrix of finite numbers"),
    ({"registration": {"linear": [[1, 0, 0]] * 3}}, r"registration\.linear: the matrix is singular"),
    ({"registration": {"scale": 2.0}}, r"registration: needs linear = 3x3 matrix"),
    ({"stablise": {"markers": ["a", "b", "c"]}}, r"\[stablise\]: unknown table \(did you mean \"stabilise\"\?\)"),
    ({"stabilise": {"markers": 5}}, r"stabilise\.markers: expected a list of marker names, got 5"),
    ({"stabilise": {"marker": ["a"]}}, r"stabilise\.marker: unknown key \(did you mean \"markers\"\?\)"),
    ({"stabilise": {"markers": ["a", "a", "b"]}}, r"stabilise\.markers: need at least 3 distinct rigid markers"),
])
def test_map_tables_are_checked_once_when_read(tables, message):
    """Typed [stabilise]/[registration] tables (issue 9): a bad one is one clean error, never a traceback later."""
    with pytest.raises(FacebankError, match=message):
        parse_map({"units": "cm", "markers": {"A": {"vertex": 0}}, **tables}, source="m.toml")


@pytest.mark.parametrize("content, message", [
    (b'units = "cm"\n[markers.A]\nvertex = 1 # caf\xe9\n', r"m\.toml: byte 41 is not UTF-8, expected a UTF-8 TOML file"),
    (b"a = " + b"[" * 5000 + b"]" * 5000 + b"\n", r"m\.toml: not valid TOML \(arrays or tables nested too deeply\)"),
    (b'units = []\n[markers.A]\nvertex = 1\n', r"m\.toml: units: unknown units \[\], expected one of"),
])
def test_toml_decoding_and_value_damage(tmp_path, content, message):
    p = tmp_path / "m.toml"
    p.write_bytes(content)
    with pytest.raises(FacebankError, match=message):
        read_map(p)
