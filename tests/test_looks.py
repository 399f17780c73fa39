"""facebank.looks: a bank's parts from its OBJs' material groups, painted eyes that turn with the gaze."""

from __future__ import annotations

import base64
import warnings

import numpy as np
import pytest

from eyed_head import EYE_CENTRES, EYE_RADIUS, vertex_span, write_eyed_head
from facebank.formats.obj import load_bank, read_obj_materials
from facebank.looks import KINDS, SHADING, bank_looks, part_kind


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    folder = write_eyed_head(tmp_path_factory.mktemp("eyed") / "head")
    return load_bank(folder, use_cache=False)


@pytest.mark.parametrize("name, kind", [
    ("M_Face", "skin"), ("M_BackHead", "skin"), ("M_GumsTongue", "mouth"), ("M_Teeth", "teeth"),
    ("M_ScleraLeft", "eye"), ("M_IrisRight", "eye"), ("M_LacrimalFluid", "hidden"), ("M_EyeBlend", "hidden"),
    ("M_EyeOcclusion", "hidden"), ("M_EyeLashes", "hidden"), ("Eyeball_L", "eye"), ("tongue", "mouth"),
    ("", "skin"), ("Body", "skin")])
def test_part_kind(name, kind):
    assert part_kind(name) == kind


def test_read_obj_materials(tmp_path):
    p = tmp_path / "m.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nusemtl A\nf 2 4 3\nf 1 2 4\n"
                 "usemtl B\nf 1 3 4\nusemtl A\nf 1 2 3\n")
    names, fm = read_obj_materials(p)
    assert names == ("", "A", "B")
    assert fm.tolist() == [0, 1, 1, 2, 1]
    q = tmp_path / "plain.obj"
    q.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 3 2\n")
    names, fm = read_obj_materials(q)
    assert names == ("",) and fm.tolist() == [0, 0]


def test_parts_from_the_material_groups(head):
    looks = bank_looks(head)
    assert looks.parts == ("M_Face", "M_ScleraLeft", "M_ScleraRight", "M_Teeth", "M_EyeLashes")
    assert looks.kinds == ("skin", "eye", "eye", "teeth", "hidden")
    assert looks.triangle_part.shape == (len(head.triangles),)
    # every triangle's part is the one its vertices belong to
    for i, name in enumerate(looks.parts):
        a, b = vertex_span(name)
        tris = head.triangles[looks.triangle_part == i]
        assert len(tris) and tris.min() >= a and tris.max() < b
    kind = looks.triangle_kind
    assert set(np.unique(kind).tolist()) == {KINDS.index(k) for k in ("skin", "eye", "teeth", "hidden")}
    a, b = vertex_span("M_Teeth")
    np.testing.assert_allclose(looks.colors[a:b].max(axis=0), SHADING["teeth"]["color"], atol=1e-6)


def test_eyes_found_and_painted(head):
    looks = bank_looks(head)
    assert [e.side for e in looks.eyes] == ["left", "right"]
    for eye in looks.eyes:
        np.testing.assert_allclose(eye.centre, EYE_CENTRES[eye.side], atol=1e-6)
        np.testing.assert_allclose(eye.axis, [0, 0, 1])       # a round ball looks along +z
        a, b = vertex_span("M_ScleraLeft" if eye.side == "left" else "M_ScleraRight")
        assert sorted(eye.vertices.tolist()) == list(range(a, b))
        front, back = a, b - 1                                # the UV sphere's poles: +z first, -z last
        assert looks.colors[front].max() < 0.1, "the pupil is dark"
        np.testing.assert_allclose(looks.colors[back], SHADING["eye"]["color"], atol=1e-6)


def test_eyes_turn_with_the_gaze(head):
    looks = bank_looks(head)
    assert looks.gaze is not None
    w = np.zeros(head.n_expressions)
    w[head.index("eyeLookOut_L")] = 1.0       # the left eye looks out: to the character's left, +x
    r = looks.eye_rotations(w)
    assert r.shape == (2, 3, 3)
    np.testing.assert_allclose(r[0] @ [0, 0, 1], [np.sin(np.radians(30)), 0, np.cos(np.radians(30))], atol=1e-12)
    np.testing.assert_allclose(r[1], np.eye(3), atol=1e-12)
    p0 = head.neutral.astype(np.float64)
    p = looks.pose(p0, w)
    a, b = vertex_span("M_ScleraLeft")
    np.testing.assert_allclose(np.linalg.norm(p[a:b] - EYE_CENTRES["left"], axis=1), EYE_RADIUS, atol=1e-5)
    assert p[a, 0] - EYE_CENTRES["left"][0] == pytest.approx(EYE_RADIUS * np.sin(np.radians(30)), abs=1e-5)
    rest = np.ones(len(p0), bool)
    rest[a:b] = False
    np.testing.assert_array_equal(p[rest], p0[rest])
    # batches of frames
    assert looks.eye_rotations(np.stack([w, 0 * w])).shape == (2, 2, 3, 3)


def test_gaze_shapes_that_move_the_eyes_do_not_turn_them_again(tmp_path):
    bank = load_bank(write_eyed_head(tmp_path / "moving", gaze_moves_eyes=True), use_cache=False)
    looks = bank_looks(bank)
    assert looks.gaze is None
    w = np.ones(bank.n_expressions)
    np.testing.assert_array_equal(looks.pose(bank.neutral, w), bank.neutral.astype(np.float64))
    assert looks.eye_rotations(w).shape == (2, 3, 3)


def test_a_bank_without_groups_is_skin(head):
    import dataclasses

    bank = dataclasses.replace(head, source="<memory>")
    looks = bank_looks(bank)
    assert looks.parts == ("skin",) and looks.kinds == ("skin",) and looks.eyes == () and looks.gaze is None
    np.testing.assert_allclose(looks.colors, np.broadcast_to(SHADING["skin"]["color"], looks.colors.shape), atol=1e-6)


def test_to_json(head):
    looks = bank_looks(head)
    j = looks.to_json()
    assert j["type"] == "looks" and [p["kind"] for p in j["parts"]] == list(looks.kinds)
    assert sum(n for _, n in j["runs"]) == len(head.triangles)
    assert np.repeat([p for p, _ in j["runs"]], [n for _, n in j["runs"]]).tolist() == looks.triangle_part.tolist()
    rgb = np.frombuffer(base64.b64decode(j["colors"]), np.uint8).reshape(-1, 3)
    np.testing.assert_allclose(rgb / 255, looks.colors, atol=0.5 / 255 + 1e-6)
    assert [e["side"] for e in j["eyes"]] == ["left", "right"]
    assert np.asarray(j["gaze"]).shape == (head.n_expressions, 4)


def test_ict_facekit_parts(ict_dir):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bank = load_bank(ict_dir, neutral="generic_neutral_mesh")
    looks = bank_looks(bank)
    assert len(looks.parts) == 12
    counts = {k: int((looks.triangle_kind == KINDS.index(k)).sum()) for k in KINDS}
    assert all(counts[k] > 1000 for k in ("skin", "eye", "teeth", "mouth", "hidden")), counts
    left, right = looks.eyes
    assert (left.side, right.side) == ("left", "right")
    assert left.centre[0] == pytest.approx(3.1, abs=0.1) and right.centre[0] == pytest.approx(-3.1, abs=0.1)
    assert 10 < left.iris_deg < 30 and left.axis[2] > 0.95
    assert looks.gaze is not None, "ICT-FaceKit's eyeLook shapes leave the eyeballs still: the eyes turn"
    # the mouth darkens inside: the tongue's tip is lighter than the throat
    mouth = np.unique(bank.triangles[looks.triangle_kind == KINDS.index("mouth")])
    z = bank.neutral[mouth, 2]
    assert looks.colors[mouth[np.argmax(z)]].sum() > 3 * looks.colors[mouth[np.argmin(z)]].sum()
