"""Bank diagnostics (facebank.diagnostics): what a marker layout can and cannot tell apart."""

from __future__ import annotations

import numpy as np
import pytest

from facebank import Bank, Binding, FacebankError
from facebank.diagnostics import describe_vertex, diagnose


def bump_bank() -> Bank:
    """Line of 40 vertices; expressions are bumps (x-motion) at chosen places."""
    v = 40
    neutral = np.stack([np.linspace(-1, 1, v), np.zeros(v), np.zeros(v)], axis=1)
    t = np.arange(v)

    def bump(c, axis=0, s=1.0):  # compact support: exactly zero 3 vertices away
        d = np.zeros((v, 3))
        d[:, axis] = s * np.clip(1 - np.abs(t - c) / 3.0, 0, None)
        return d

    names = ["a", "b", "twice_a", "far", "up", "down", "mix"]
    deltas = [bump(5), bump(15), 2 * bump(5), bump(38), bump(25, 1), bump(25, 1, -0.9) + bump(27, 1, -0.1),
              bump(10) + bump(20, 2)]
    faces = np.array([[i, i + 1, (i + 2) % v] for i in range(v - 2)]).ravel()
    return Bank(names=tuple(names), neutral=neutral, deltas=np.array(deltas), face_sizes=np.full(v - 2, 3),
                face_vertices=faces, source="bumps")


@pytest.fixture
def diag():
    bank = bump_bank()
    # markers see a, b, up/down and mix, not "far"; marker m_dead sits where nothing moves along x, y, z
    binding = Binding.from_vertices([5, 6, 15, 14, 25, 26, 10, 20, 32], names=[f"m{i}" for i in range(8)] + ["m_dead"])
    return bank, binding, diagnose(bank, binding)


def test_zero_rows_and_columns(diag):
    bank, binding, d = diag
    assert d.zero_columns == ("far",)
    assert "far" in d.unidentifiable
    assert "m_dead" in d.dead_markers
    assert ("m0", "y") in d.zero_rows and ("m0", "x") not in d.zero_rows


def test_rank_condition_and_span(diag):
    bank, binding, d = diag
    a = binding.design(bank)
    assert d.rank == np.linalg.matrix_rank(a) == 5  # 7 columns: far is zero, twice_a = 2 a
    assert d.condition == np.inf  # rank-deficient
    assert "twice_a" in d.unidentifiable and "a" in d.unidentifiable
    assert d.separation[bank.index("b")] > 0.9
    # cross-check the separation of an independent column against a least-squares projection
    live = [i for i in range(bank.n_expressions) if bank.names[i] not in ("far", "twice_a", "a")]
    an = a[:, live] / np.linalg.norm(a[:, live], axis=0)
    j = live.index(bank.index("up"))
    others = np.delete(an, j, axis=1)
    resid = an[:, j] - others @ np.linalg.lstsq(others, an[:, j], rcond=None)[0]
    full = diagnose(bank.subset([bank.names[i] for i in live]), binding)
    assert full.separation[j] == pytest.approx(np.linalg.norm(resid), rel=1e-9)
    s = np.linalg.svd(a[:, live], compute_uv=False)
    assert full.condition == pytest.approx(s[0] / s[-1], rel=1e-9)


def test_pairs_and_opposites(diag):
    bank, binding, d = diag
    same = {(p.a, p.b) for p in d.pairs}
    assert ("a", "twice_a") in same
    p = next(p for p in d.pairs if (p.a, p.b) == ("a", "twice_a"))
    assert p.cosine == pytest.approx(1.0) and p.angle_deg == pytest.approx(0.0, abs=1e-5)
    opp = {(p.a, p.b): p for p in d.opposites}
    assert ("up", "down") in opp and opp[("up", "down")].cosine < -0.95


def test_suggestions_and_text(diag):
    bank, binding, d = diag
    text = d.text()
    assert "rank 5 of 7" in text and "condition number inf" in text
    assert "expressions no marker sees (1): far" in text
    assert any(s.startswith("far is invisible to the markers: add a marker near vertex 38") for s in d.suggestions)
    # proportional everywhere: no marker helps, so no "add a marker near vertex 0" (issue 9)
    assert any("a and twice_a are the same shape" in s and "leave one of them out" in s for s in d.suggestions)
    assert not any("a and twice_a" in s and "add a marker" in s for s in d.suggestions)
    assert any("marker m_dead does not move" in s for s in d.suggestions)


def test_a_good_layout_is_clean():
    bank = bump_bank().subset(["a", "b", "up", "mix"])
    d = diagnose(bank, Binding.from_vertices([5, 15, 25, 10, 20]))
    assert d.ok and d.rank == 4 and np.isfinite(d.condition)
    assert "every expression is identifiable" in d.text()


def test_describe_vertex():
    neutral = np.array([[-1.0, -1, -1], [1, 1, 1], [1, 0, 0]])
    assert describe_vertex(neutral, 1).startswith("vertex 1 (left, upper, front")
    assert describe_vertex(neutral, 2).startswith("vertex 2 (left; at")


def test_bad_dims():
    with pytest.raises(FacebankError, match="dims must be 2 or 3"):
        diagnose(bump_bank(), Binding.from_vertices([1]), dims=1)


def test_ict_with_its_68_landmarks(ict_bank, ict_landmarks):
    binding = Binding.from_vertices(ict_landmarks["idx_to_landmark_verts"])
    d = diagnose(ict_bank, binding, candidates=np.arange(9409))
    assert d.n_rows == 204 and d.n_columns == 57
    assert d.zero_columns == ("PupilDilate_L",)  # moves only the eyeball
    assert d.rank == 56  # the condition number is over the columns the markers see
    assert 1e4 < d.condition < 1e5 and 40 < d.condition_normalised < 70
    assert [n for n, _ in d.faint] == ["PupilDilate_R"]
    opp = {(p.a, p.b) for p in d.opposites}
    assert ("jawLeft", "jawRight") in opp
    # without the eyeball-only shapes the rest is full rank and finitely conditioned
    kept = ict_bank.subset([n for n in ict_bank.names if not n.startswith("PupilDilate")])
    d2 = diagnose(kept, binding)
    assert d2.rank == 55 and 100 < d2.condition < 1e4 and not d2.unidentifiable
