"""Marker-placement advisor (facebank.advisor) and ``facebank advise``."""

from __future__ import annotations

import numpy as np
import pytest

from facebank import Bank, Binding, FacebankError
from facebank.advisor import advise, candidate_vertices, evaluate
from facebank.cli import main
from facebank.formats.maptoml import read_map, write_map
from facebank.formats.obj import write_obj


def random_bank(v: int = 300, n: int = 8, seed: int = 0) -> Bank:
    """Smooth random bumps on a plane; the last 40 vertices never move."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (v, 2))
    neutral = np.concatenate([xy, np.zeros((v, 1))], axis=1)
    deltas = []
    for _ in range(n):
        c = rng.uniform(-0.8, 0.8, 2)
        g = np.exp(-((xy - c) ** 2).sum(axis=1) / 0.1)
        deltas.append(g[:, None] * rng.normal(size=3))
    deltas = np.array(deltas)
    deltas[:, -40:] = 0
    faces = np.array([[i, i + 1, i + 2] for i in range(v - 2)]).ravel()
    return Bank(names=tuple(f"e{i}" for i in range(n)), neutral=neutral, deltas=deltas,
                face_sizes=np.full(v - 2, 3), face_vertices=faces, source="random")


def cond(bank: Bank, vertices) -> float:
    s = np.linalg.svd(Binding.from_vertices(vertices).design(bank), compute_uv=False)
    return s[0] / s[-1]


def test_candidates_skip_still_and_forbidden_vertices():
    bank = random_bank()
    c = candidate_vertices(bank, forbidden=[0, 1, 2], forbidden_spheres=[((0, 0, 0), 0.2)])
    assert not set(c) & {0, 1, 2} and not set(c) & set(range(260, 300))
    assert np.all(np.linalg.norm(bank.neutral[c], axis=1) > 0.2)
    assert set(candidate_vertices(bank, allowed=range(10))) <= set(range(10))


def test_d_optimal_logdet_matches_a_direct_computation():
    bank = random_bank()
    adv = advise(bank, 6)
    a = Binding.from_vertices(adv.vertices).design(bank)
    n = bank.n_expressions
    blocks = np.transpose(bank.deltas[:, candidate_vertices(bank), :], (1, 2, 0))
    eps = 1e-6 * (blocks ** 2).sum(axis=(0, 1)).mean() / len(blocks) * 6
    assert adv.scores[-1] == pytest.approx(np.linalg.slogdet(a.T @ a + eps * np.eye(n))[1], rel=1e-9)
    assert np.all(np.diff(adv.scores) > 0)
    assert adv.condition == pytest.approx(cond(bank, adv.vertices), rel=1e-9)


def test_greedy_choice_beats_random_layouts():
    bank = random_bank()
    cand = candidate_vertices(bank)
    rng = np.random.default_rng(5)
    random_conds = [cond(bank, rng.choice(cand, 6, replace=False)) for _ in range(50)]
    for crit in ("D", "E"):
        adv = advise(bank, 6, criterion=crit)
        assert adv.condition < np.median(random_conds)


def test_exhaustive_best_first_pick_for_one_marker():
    bank = random_bank(n=3)
    adv = advise(bank, 1)
    cand = candidate_vertices(bank)
    # with a tiny ridge the first pick maximises det(I + A_v A_v^T / eps), i.e. the product of (1 + s^2/eps)
    blocks = bank.deltas[:, cand, :].transpose(1, 2, 0).astype(np.float64)
    eps = 1e-6 * (blocks ** 2).sum(axis=(0, 1)).mean() / len(cand) * 1
    score = [np.linalg.slogdet(np.eye(3) + b @ b.T / eps)[1] for b in blocks]
    assert adv.vertices[0] == cand[int(np.argmax(score))]


def test_spacing_fixed_and_forbidden():
    bank = random_bank()
    adv = advise(bank, 8, min_spacing=0.3, fixed=[7])
    assert adv.vertices[0] == 7
    p = bank.neutral[adv.vertices]
    d = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(8) * 9
    assert d.min() >= 0.3
    with pytest.raises(FacebankError, match="ran out of candidates"):
        advise(bank, 50, min_spacing=1.0)
    with pytest.raises(FacebankError, match="only 2 candidate vertices"):
        advise(bank, 3, candidates=[3, 4])
    with pytest.raises(FacebankError, match="unknown criterion 'A'"):
        advise(bank, 3, criterion="A")


def test_map_round_trip(tmp_path):
    bank = random_bank()
    adv = advise(bank, 5)
    mmap = adv.marker_map(units="mm")
    assert mmap.names == adv.names and len(set(mmap.names)) == 5  # named by face region
    assert adv.marker_map(prefix="M").names == ("M00", "M01", "M02", "M03", "M04")
    back = read_map(write_map(tmp_path / "m.toml", mmap))
    assert [m.vertex for m in back.markers] == adv.vertices.tolist() and back.units == "mm"


def test_evaluate_prefers_the_better_layout():
    bank = random_bank()
    good = Binding.from_vertices(advise(bank, 6).vertices)
    cand = candidate_vertices(bank)
    # a clumped layout: the 6 candidates nearest one point
    clump = cand[np.argsort(np.linalg.norm(bank.neutral[cand] - bank.neutral[cand[0]], axis=1))[:6]]
    a = evaluate(bank, good, noise=0.001)
    b = evaluate(bank, Binding.from_vertices(clump), noise=0.001)
    assert a.condition < b.condition and a.weight_rmse < b.weight_rmse
    assert a.rank == bank.n_expressions


def test_cli_advise(tmp_path, capsys):
    bank = random_bank()
    folder = tmp_path / "bank"
    folder.mkdir()
    write_obj(folder / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, n in enumerate(bank.names):
        write_obj(folder / f"{n}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    out = tmp_path / "adv" / "map.toml"
    ref = write_map(tmp_path / "ref.toml", advise(bank, 6, criterion="E").marker_map())
    rc = main(["advise", str(folder), "-k", "6", "-o", str(out), "--forbid", "0:10", "--compare", str(ref)])
    assert rc == 0
    text = capsys.readouterr().out
    assert f"wrote the map to {out}" in text and "advised" in text and "ref.toml" in text
    got = read_map(out)
    assert len(got.markers) == 6 and all(m.vertex >= 10 for m in got.markers)
    assert main(["advise", str(folder), "-k", "0", "-o", str(out)]) == 2


def test_ict_advice_beats_the_68_landmarks(ict_bank, ict_landmarks):
    bank = ict_bank.subset([n for n in ict_bank.names if not n.startswith("PupilDilate")])
    cand = candidate_vertices(bank, allowed=np.arange(9409))  # the face region; no eyeballs, teeth
    adv = advise(bank, 68, candidates=cand)
    land = Binding.from_vertices(ict_landmarks["idx_to_landmark_verts"])
    ours = evaluate(bank, Binding.from_vertices(adv.vertices), frames=100)
    theirs = evaluate(bank, land, frames=100)
    assert ours.rank == theirs.rank == bank.n_expressions
    assert ours.condition < theirs.condition
    assert ours.weight_rmse < theirs.weight_rmse


def test_region_names_follow_the_expressions_and_the_side():
    """Advised markers are named by the region whose expressions move them, the side and a number."""
    from facebank.advisor import region_names

    x = np.array([[2.0, 5, 0], [-2.0, 5, 0], [0.0, -3, 0], [2.0, -3, 0], [0.0, 9, 0]])
    d = np.zeros((3, 5, 3))
    d[0, 0] = d[0, 1] = [0, 1, 0]     # browInnerUp moves the two upper points
    d[1, 2] = d[1, 3] = [0, -1, 0]    # jawOpen the lower ones
    bank = Bank(names=("browInnerUp", "jawOpen", "custom"), neutral=x, deltas=d,
                face_sizes=np.array([3]), face_vertices=np.array([0, 1, 2]))
    assert region_names(bank, [0, 1, 2, 3, 4]) == ("Brow_L1", "Brow_R1", "Jaw_M1", "Jaw_L1", "Face_M1")


def head_bank() -> tuple[Bank, Binding]:
    """A face (a 9 x 9 grid at z = 1, 0.25 apart), joined by a strip of quads to the back of the head (the
    same grid at z = -3), and an eyeball (one triangle of its own, just behind the face). Two expressions
    move the face alike, a little apart at the cheek (vertex 20), and far apart at the back and on the
    eyeball; 16 markers sit on the face."""
    g = np.linspace(-1, 1, 9)
    xy = np.array([(x, y) for y in g for x in g])
    front = np.c_[xy, np.ones(81)]
    back = np.c_[xy, np.full(81, -3.0)]
    eye = np.array([[0.0, 0.0, 0.8], [0.1, 0.0, 0.8], [0.0, 0.1, 0.8]])
    neutral = np.concatenate([front, back, eye])
    quads = [[r * 9 + c, r * 9 + c + 1, (r + 1) * 9 + c + 1, (r + 1) * 9 + c] for r in range(8) for c in range(8)]
    faces = quads + [[q + 81 for q in f] for f in quads] + [[8 - k, 89 - k, 89 - k - 1, 8 - k - 1] for k in range(8)]
    sizes = [4] * len(faces) + [3]
    verts = np.concatenate([np.ravel(faces), [162, 163, 164]])
    bump = np.exp(-(xy ** 2).sum(axis=1) / 0.5)
    a = np.zeros((165, 3))
    a[:81, 2] = bump
    b = a.copy()
    b[20, 2] += 0.05
    b[81:162, 0] = 0.6
    b[162:, 1] = 0.9
    bank = Bank(names=("puff", "squint"), neutral=neutral, deltas=np.stack([a, b]), face_sizes=np.array(sizes),
                face_vertices=verts, source="head")
    return bank, Binding.from_vertices([r * 9 + c for r in (1, 3, 5, 7) for c in (1, 3, 5, 7)])


def test_face_region_is_what_the_bank_character_and_map_define(tmp_path):
    from facebank.advisor import bank_face_vertices, face_region
    from facebank.rig.subbank import Region

    bank, binding = head_bank()
    assert face_region(bank) is None  # nothing defines one: every vertex stays a candidate
    near = face_region(bank, binding=binding)  # 2 x the markers' spacing of 0.5: the face, not the back
    assert set(near.vertices) == set(range(81)) and "of the map's 16 markers" in near.sources[0]
    parts = face_region(bank, binding=binding, reach=None)  # the markers' mesh part: not the eyeball
    assert set(parts.vertices) == set(range(162))
    assert set(face_region(bank, binding=binding, reach=0.5).vertices) < set(range(81))
    sub = Region(name="cheek", markers=(), expressions=("puff",), vertices=np.array([0, 1, 2]), border=0.3)
    got = face_region(bank, binding=binding, regions=[sub], exclude=np.array([1]))
    assert set(got.vertices) == {0, 2, 3, 9, 10, 11} and len(got.sources) == 3  # 0.25 from a core vertex
    assert "sub-bank regions (cheek)" in got.sources[0] and got.sources[2] == "less the rigid items' own vertices (1)"
    (tmp_path / "vertex_indices.json").write_text('{"idx_to_fitting_verts": [40, 41, 200]}')
    with pytest.raises(FacebankError, match=r"vertex_indices\.json: idx_to_fitting_verts: expected a list of "
                                            r"vertex indices in 0\.\.164"):
        bank_face_vertices(tmp_path, bank.n_vertices)
    (tmp_path / "vertex_indices.json").write_text('{"idx_to_fitting_verts": [40, 41, 120]}')
    face = bank_face_vertices(tmp_path, bank.n_vertices)
    assert face.tolist() == [40, 41, 120]
    assert face_region(bank, binding=binding, face_vertices=face).vertices.tolist() == [40, 41]
    (tmp_path / "vertex_indices.json").write_text('{"idx_to_landmark_verts": [1, 2]}')
    assert bank_face_vertices(tmp_path, bank.n_vertices) is None and bank_face_vertices(None, 10) is None


def test_check_suggests_markers_on_the_face_not_the_back_of_the_head(tmp_path, capsys):
    """``facebank check BANK --map MAP``: the pair that looks alike at the markers differs most on the
    back of the head and the eyeball, where no marker can go; the suggestion stays on the face."""
    import re

    bank, binding = head_bank()
    folder = tmp_path / "bank"
    folder.mkdir()
    write_obj(folder / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, n in enumerate(bank.names):
        write_obj(folder / f"{n}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    from facebank.binding import MarkerEntry, MarkerMap

    mmap = MarkerMap(markers=tuple(MarkerEntry(name=f"m{v}", vertex=int(v)) for v in binding.triangles[:, 0]),
                     units="cm")
    write_map(tmp_path / "map.toml", mmap)
    assert main(["check", str(folder), "--map", str(tmp_path / "map.toml")]) == 0
    text = capsys.readouterr().out
    assert "suggestions inside the face region: 81 of 165 vertices: within 1 model units" in text
    hit = re.findall(r"puff and squint look alike at the markers .*?add a marker near vertex (\d+) \(", text)
    assert hit == ["20"], text  # the cheek, where they differ on the face (vertex 82+ is the back, 162+ the eye)


def test_check_keeps_the_ict_character_s_suggestions_on_its_face(ict_dir, capsys):
    """The shipped character: every vertex a suggestion names is one of ICT-FaceKit's face vertices, near
    the markers (before, cheekRaiser/cheekSquint pointed at vertex 10265 on the back of the head, z = -3.5)."""
    import json
    import re
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    assert main(["check", str(repo / "examples" / "animface-ict-character.toml")]) == 0
    text = capsys.readouterr().out
    face = set(json.loads((ict_dir / "vertex_indices.json").read_text())["idx_to_fitting_verts"])
    at = r"near vertex (\d+) \([^)]*at [-\d.]+, [-\d.]+, ([-\d.]+)\)"
    named = [(int(v), float(z)) for v, z in re.findall(at, text)]
    assert len(named) >= 8, text
    assert all(v in face and z > 4.0 for v, z in named), named
    assert "suggestions inside the face region: 5877 of 26719 vertices" in text


def test_advise_keeps_markers_off_the_back_and_the_eyeball(tmp_path, capsys):
    """``facebank advise`` on a bank folder whose vertex_indices.json names the face: every pick is a face
    vertex (without one, the D-optimal picks go where the two shapes differ most: the back, the eyeball)."""
    bank, _ = head_bank()
    free = advise(bank, 4)
    assert any(v >= 81 for v in free.vertices)  # what it does when nothing says where the face is
    folder = tmp_path / "bank"
    folder.mkdir()
    write_obj(folder / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, n in enumerate(bank.names):
        write_obj(folder / f"{n}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    (folder / "vertex_indices.json").write_text('{"idx_to_fitting_verts": %s}' % list(range(81)))
    out = tmp_path / "map.toml"
    assert main(["advise", str(folder), "-k", "4", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "markers inside the face region: 81 of 165 vertices: the 81 face vertices of the bank's vertex_indices.json" in text
    assert all(m.vertex < 81 for m in read_map(out).markers)
