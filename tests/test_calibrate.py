"""Scale calibration: known gains on a synthetic range of motion, still markers, overrides, real data."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facebank.bank import Bank
from facebank.binding import MarkerEntry, MarkerMap
from facebank.calibrate import calibrate, calibration_table
from facebank.errors import FacebankError
from facebank.take import Take


def _bank() -> Bank:
    """8 vertices; expression 0 moves vertex 4 by (2, 0, 0) cm, expression 1 moves it by (0, -1, 0.5)
    and vertex 5 by (0, 3, 0); vertices 0..3 (the skull) never move."""
    verts = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10], [5, 5, 5], [6, 5, 5], [7, 5, 5],
                      [8, 5, 5]], float)
    deltas = np.zeros((2, 8, 3))
    deltas[0, 4] = [2.0, 0, 0]
    deltas[1, 4] = [0, -1.0, 0.5]
    deltas[1, 5] = [0, 3.0, 0]
    return Bank(names=("a", "b"), neutral=verts, deltas=deltas, face_sizes=[3, 3],
                face_vertices=[0, 1, 2, 4, 5, 6])


def _map(stable=True) -> MarkerMap:
    entries = tuple(MarkerEntry(name=f"m{v}", vertex=v) for v in range(7))
    extra = {"stabilise": {"markers": ["m0", "m1", "m2", "m3"]}} if stable else {}
    return MarkerMap(markers=entries, units="cm", extra=extra)


def _rom(head_motion=True) -> Take:
    """The performer (in mm) moves m4 up to 40 mm in x and 10 mm in y, m5 up to 15 mm in y; m6 stays."""
    t = 200
    base = _bank().neutral.astype(np.float64)[:7] * 10.0  # mm
    pos = np.repeat(base[None], t, axis=0)
    s = np.sin(np.linspace(0, 6 * np.pi, t))
    pos[:, 4, 0] += 40.0 * s
    pos[:, 4, 1] += 10.0 * np.abs(s)
    pos[:, 5, 1] -= 15.0 * np.clip(s, 0, 1)
    if head_motion:
        R = Rotation.from_euler("xyz", np.stack([s * 3, s * 2, s], 1), degrees=True).as_matrix()
        pos = np.einsum("bij,bkj->bki", R, pos) + np.stack([s * 8, s * 4, -s * 2], 1)[:, None]
    return Take(names=tuple(f"m{v}" for v in range(7)), positions=pos, rate=60.0, units="mm")


def test_gains_on_a_synthetic_range_of_motion():
    with pytest.warns(UserWarning, match=r"markers \['m6'\] never move"):
        out = calibrate(_bank(), _map(), _rom())
    g = {e.name: e.gain for e in out.markers}
    # m4: model x 2 cm / marker 4 cm; y 1 cm / 1 cm; z 0.5 cm / no motion -> 1
    np.testing.assert_allclose(g["m4"], [0.5, 1.0, 1.0], rtol=1e-3)
    # m5: model y 3 cm / marker 1.5 cm
    np.testing.assert_allclose(g["m5"], [1.0, 2.0, 1.0], rtol=1e-3)
    assert g["m6"] == (1.0, 1.0, 1.0)
    for n in ("m0", "m1", "m2", "m3"):  # the skull: still, gain 1, no warning for stable markers
        assert g[n] == (1.0, 1.0, 1.0)
    assert out.extra["stabilise"] == _map().extra["stabilise"]
    assert [e.vertex for e in out.markers] == list(range(7))


def test_without_stabilisation_head_motion_spoils_the_gains():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ok = calibrate(_bank(), _map(stable=False), _rom(head_motion=False))
        bad = calibrate(_bank(), _map(stable=False), _rom(head_motion=True))
    assert ok.markers[4].gain[0] == pytest.approx(0.5, rel=1e-3)
    assert abs(bad.markers[4].gain[0] - 0.5) > 0.01


def test_overrides_and_limits():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = calibrate(_bank(), _map(), _rom(), overrides={"m4": 0.5, "m5": [1.0, 2.0, 1.0]},
                        limits=(0.1, 1.5))
    np.testing.assert_allclose(out.markers[4].gain, [0.25, 0.5, 0.5], rtol=1e-3)  # one factor, all axes
    np.testing.assert_allclose(out.markers[5].gain, [1.0, 3.0, 1.0], rtol=1e-3)  # clipped to 1.5, then x2
    assert out.extra["calibration"]["overridden"] == ["m4", "m5"]
    with pytest.raises(FacebankError, match=r"overrides name markers \['zz'\]"):
        calibrate(_bank(), _map(), _rom(), overrides={"zz": 2.0})


def test_table_and_several_takes():
    rom = _rom()
    half = rom.with_positions(rom.positions * np.float32(1.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = calibrate(_bank(), _map(), [rom.frames(0, 40), half])
    np.testing.assert_allclose(out.markers[4].gain[0], 0.5, rtol=1e-3)
    tab = calibration_table(_bank(), out, rom)
    assert tab["model"].shape == (7, 3)
    np.testing.assert_allclose(tab["model"][4], [2.0, 1.0, 0.5])


def test_gain_map_roundtrips_through_toml(tmp_path):
    from facebank.formats.maptoml import read_map, write_map

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = calibrate(_bank(), _map(), _rom())
    back = read_map(write_map(tmp_path / "cal.toml", out))
    assert [e.gain for e in back.markers] == [e.gain for e in out.markers]


def test_missing_reference_marker_is_reported():
    rom = _rom()
    pos = rom.positions.copy()
    pos[0, 5] = np.nan
    with pytest.raises(FacebankError, match=r"markers \['m5'\] are missing in the reference frame 0"):
        calibrate(_bank(), _map(), rom.with_positions(pos))


# ------------------------------------------------------------------------------------------------
# the protocol: prior_solve (exact vs scipy) and fit_ratios (known ratios recovered)
# ------------------------------------------------------------------------------------------------

from scipy.optimize import lsq_linear  # noqa: E402

from facebank.calibrate import fit_ratios, mirror_groups, prior_solve  # noqa: E402
from facebank.solve import rigid_columns  # noqa: E402


def _scipy_l1(B, e, lo, hi, l1, ns):
    """Reference: for each sign branch of the lo < 0 < hi shapes, the linear L1 term is a shift of e
    (B^T delta = c/2), solved by lsq_linear(bvls); the best branch wins."""
    both = [j for j in range(ns) if lo[j] < 0 < hi[j]]
    best = (np.inf, None)
    for signs in np.array(np.meshgrid(*[[1, -1]] * len(both))).reshape(len(both), -1).T if both else [[]]:
        blo, bhi = lo.copy(), hi.copy()
        slope = np.where(lo[:ns] >= 0, 1.0, -1.0)
        for j, sg in zip(both, signs):
            slope[j] = sg
            (blo.__setitem__ if sg > 0 else bhi.__setitem__)(j, 0.0)
        c = np.concatenate([l1 * slope, np.zeros(B.shape[1] - ns)])
        delta = B @ np.linalg.solve(B.T @ B, c / 2)
        x = lsq_linear(B, e - delta, bounds=(blo, bhi), method="bvls", tol=1e-12).x
        obj = float(np.sum((B @ x - e) ** 2) + l1 * np.abs(x[:ns]).sum())
        if obj < best[0]:
            best = (obj, x)
    return best


@pytest.mark.parametrize("l1", [0.0, 0.05, 0.5])
def test_prior_solve_is_exact_against_scipy(l1):
    rng = np.random.default_rng(7)
    K, N = 15, 8
    A = rng.standard_normal((3 * K, N))
    pts = rng.standard_normal((K, 3)) * 3
    lo, hi = np.zeros(N), np.ones(N)
    lo[2] = -0.5  # a shape allowed below 0: split exactly
    E = (A @ rng.uniform(-0.3, 1.2, (N, 20))).T + rng.normal(0, 0.3, (20, 3 * K))
    sol = prior_solve(A, E, lo=lo, hi=hi, l1=l1, rigid_points=pts)
    assert sol.success and sol.weights.shape == (20, N) and sol.nuisance.shape == (20, 6)
    B = np.hstack([A, rigid_columns(pts, 3)])
    flo, fhi = np.r_[lo, np.full(6, -np.inf)], np.r_[hi, np.full(6, np.inf)]
    for t in range(20):
        obj, x = _scipy_l1(B, E[t], flo, fhi, l1, N)
        assert sol.objective[t] == pytest.approx(obj, rel=1e-9)
        np.testing.assert_allclose(np.r_[sol.weights[t], sol.nuisance[t]], x, atol=1e-7)
    assert (sol.weights >= lo - 1e-12).all() and (sol.weights <= hi + 1e-12).all()


def test_prior_solve_l1_keeps_opposite_shapes_from_cancelling():
    """Two near-opposite shapes (cos -0.99): without L1 both switch on and cancel; with it, one does."""
    rng = np.random.default_rng(1)
    a = rng.standard_normal(30)
    b = -a + 0.1 * rng.standard_normal(30)
    A = np.stack([a, b], 1)
    e = 0.5 * a + 0.3 * (a + b)  # a small motion that the pair explains only by cancelling
    plain = prior_solve(A, e[None], lo=np.zeros(2), hi=np.ones(2) * 2).weights[0]
    sparse = prior_solve(A, e[None], lo=np.zeros(2), hi=np.ones(2) * 2, l1=1.0).weights[0]
    np.testing.assert_allclose(plain, [0.8, 0.3], atol=1e-9)  # both on, cancelling
    assert sparse[1] == 0.0 and sparse[0] == pytest.approx(0.5, abs=0.05)


def test_rigid_columns_absorb_a_small_rigid_motion():
    rng = np.random.default_rng(2)
    pts = rng.standard_normal((12, 3)) * 4
    A = rng.standard_normal((36, 3)) * 0.3
    w = np.array([0.4, 0.0, 0.7])
    R = Rotation.from_euler("xyz", [0.5, -0.3, 0.2], degrees=True).as_matrix()
    c = pts.mean(0)
    rigid = ((pts - c) @ R.T + c + [0.05, -0.02, 0.03]) - pts
    e = A @ w + rigid.ravel()
    with_r = prior_solve(A, e[None], lo=np.zeros(3), hi=np.ones(3), rigid_points=pts)
    without = prior_solve(A, e[None], lo=np.zeros(3), hi=np.ones(3))
    np.testing.assert_allclose(with_r.weights[0], w, atol=2e-3)  # small-angle linearisation only
    assert np.abs(without.weights[0] - w).max() > 5 * np.abs(with_r.weights[0] - w).max()


def test_prior_solve_errors():
    A = np.ones((6, 2))
    with pytest.raises(FacebankError, match="E must have 6 columns"):
        prior_solve(A, np.zeros((3, 5)), lo=np.zeros(2), hi=np.ones(2))
    with pytest.raises(FacebankError, match="l1 must be a finite number >= 0"):
        prior_solve(A, np.zeros((1, 6)), lo=np.zeros(2), hi=np.ones(2), l1=-1.0)


def _performer(m_true, seed=0, mirror=False, pitch_deg=0.0, planar=False):
    """A bank of 3 shapes over 10 moving vertices + 4 still skull vertices, a map bound to them, and a
    take of a performer whose markers move m_true times the character's, resting 60% of the time.
    ``mirror``: vertices 9..13 are 4..8 mirrored across x = 0 (a symmetric marker layout).
    ``pitch_deg``: the performer's skin moves in directions turned by -pitch_deg about x from the
    character's (the map needs motion_pitch_deg = pitch_deg to carry them back).
    ``planar``: the head turns only about z (in the image plane of a camera looking along z)."""
    rng = np.random.default_rng(seed)
    V = 14
    verts = rng.uniform(-5, 5, (V, 3))
    verts[:4] = [[0, 6, 0], [4, 6, 1], [-4, 6, 1], [0, 8, 3]]  # skull
    if mirror:
        verts[4:9, 0] = np.abs(verts[4:9, 0]) + 0.5
        verts[9:] = verts[4:9] * [-1, 1, 1]
    deltas = np.zeros((3, V, 3))
    deltas[:, 4:] = rng.normal(0, 0.5, (3, 10, 3))
    bank = Bank(names=("a", "b", "c"), neutral=verts, deltas=deltas, face_sizes=[3], face_vertices=[0, 1, 2])
    names = tuple(f"m{v}" for v in range(V))
    neutral = {n: verts[v].tolist() for v, n in enumerate(names)}
    mmap = MarkerMap(markers=tuple(MarkerEntry(name=n, vertex=v) for v, n in enumerate(names)), units="cm",
                     extra={"stabilise": {"markers": list(names[:4])},
                            "registration": {"scale": 1.0, "rotation": np.eye(3).tolist(),
                                             "translation": [0.0, 0.0, 0.0], "linear": np.eye(3).tolist(),
                                             "neutral": neutral}})
    T = 400
    w = np.zeros((T, 3))
    on = rng.random(T) < 0.4
    w[on] = rng.uniform(0, 0.9, (on.sum(), 3)) * (rng.random((on.sum(), 3)) < 0.6)
    w[0] = 0.0  # frame 0 at rest: the known neutral
    disp = np.einsum("tn,nvd->tvd", w, deltas) * np.asarray(m_true)[None, :, None]
    disp = disp @ Rotation.from_euler("x", -pitch_deg, degrees=True).as_matrix().T
    pos = verts[None] + disp
    angles = rng.normal(0, 2, (T, 3)) * ([0, 0, 1] if planar else 1)
    head = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
    pos = np.einsum("tij,tvj->tvi", head, pos) + rng.normal(0, 1, (T, 1, 3))  # head moves
    take = Take(names=names, positions=pos * 10.0, rate=60.0, units="mm")  # the performer in mm
    return bank, mmap, take


def test_fit_ratios_recovers_known_ratios():
    m_true = np.ones(14)
    m_true[4:] = np.linspace(0.7, 1.6, 10)
    bank, mmap, take = _performer(m_true)
    fit = fit_ratios(bank, mmap, take, symmetric=False, l1=0.0, rigid=True, prior_mm=0.0, lowpass_hz=None, bounds=(0.5, 2.0),
                     neutral="frame")
    assert fit.converged
    # the scale of (m, w) is fixed by m_k = 1 at no marker: ratios agree up to one common factor
    r = fit.ratios[4:] / m_true[4:]
    np.testing.assert_allclose(r / np.median(r), 1.0, atol=0.01)
    # still markers have no data: they take the centre, the mean of the others' ratios (prior_mm = 0: each
    # moving marker's data carries all of its precision)
    assert fit.centre == pytest.approx(fit.ratios[4:].mean(), rel=1e-3)
    np.testing.assert_allclose(fit.ratios[:4], fit.centre)
    for stage in (fit.objective[:fit.first_stage], fit.objective[fit.first_stage:]):  # a descent in each stage
        assert np.all(np.diff(stage) <= 1e-9 * stage[0])
    fixed = fit_ratios(bank, mmap, take, symmetric=False, l1=0.0, rigid=True, prior_mm=0.0, lowpass_hz=None, neutral="frame",
                       centre=1.0)
    np.testing.assert_allclose(fixed.ratios[:4], 1.0)  # a fixed centre of 1: one stage, the old pull
    assert fixed.first_stage == len(fixed.objective) and fixed.centre == 1.0
    cal = fit.marker_map.extra["calibration"]
    assert cal["method"] == "ratio" and set(cal["ratios"]) == set(mmap.names)


def _two_d(mmap, take):
    """The map without head stabilisation (a 2D solve has none) and the take's x, y: a camera along z."""
    extra = {k: v for k, v in mmap.extra.items() if k != "stabilise"}
    flat = Take(names=take.names, positions=take.positions[:, :, :2].copy(), rate=take.rate, units=take.units,
                source="flat.csv")
    return MarkerMap(markers=mmap.markers, units=mmap.units, extra=extra), flat


def test_fit_ratios_on_a_2d_take_recovers_known_ratios():
    """The same performer seen by a camera along z (x, y only, the head turning in the image plane): the
    2D solves (x, y rows, 2D rigid columns) recover the ratios as the 3D fit does."""
    m_true = np.ones(14)
    m_true[4:] = np.linspace(0.7, 1.6, 10)
    bank, mmap, take = _performer(m_true, seed=3, planar=True)
    mmap2, flat = _two_d(mmap, take)
    kw = dict(symmetric=False, l1=0.0, rigid=True, prior_mm=0.0, lowpass_hz=None, neutral="frame")
    fit = fit_ratios(bank, mmap2, flat, **kw)
    assert fit.converged
    r = fit.ratios[4:] / m_true[4:]
    np.testing.assert_allclose(r / np.median(r), 1.0, atol=0.02)
    for stage in (fit.objective[:fit.first_stage], fit.objective[fit.first_stage:]):
        assert np.all(np.diff(stage) <= 1e-9 * stage[0])


def test_fit_ratios_2d_errors():
    bank, mmap, take = _performer(np.ones(14), seed=4, planar=True)
    mmap2, flat = _two_d(mmap, take)
    with pytest.raises(FacebankError, match=r"^<memory>: the take has 3D markers, flat.csv has 2D; calibrate on "
                                            r"takes of one kind$"):
        fit_ratios(bank, mmap2, [flat, take], lowpass_hz=None)
    with pytest.raises(FacebankError, match=r"^flat.csv: the motion pitch turns displacements in depth"):
        fit_ratios(bank, mmap2, flat, pitch=True, lowpass_hz=None)
    with pytest.raises(FacebankError, match=r"^flat.csv: head stabilisation needs 3D markers"):
        fit_ratios(bank, mmap, flat, lowpass_hz=None)  # the map stabilises: a 2D solve cannot


def test_fit_ratios_prior_and_bounds():
    m_true = np.ones(14)
    m_true[4:] = 3.0  # beyond the bound
    bank, mmap, take = _performer(m_true, seed=1)
    fit = fit_ratios(bank, mmap, take, symmetric=False, l1=0.0, prior_mm=0.0, lowpass_hz=None, bounds=(0.5, 2.0))
    assert fit.ratios[4:].max() <= 2.0 and fit.ratios[4:].min() > 1.5
    strong = fit_ratios(bank, mmap, take, symmetric=False, l1=0.0, prior_mm=50.0, lowpass_hz=None)
    assert np.abs(strong.ratios - 1).max() < np.abs(fit.ratios - 1).max() / 2  # pulled toward 1
    pinned = fit_ratios(bank, mmap, take, symmetric=False, l1=0.0, prior_mm=0.0, lowpass_hz=None, fixed=["m4", "m5"])
    assert pinned.ratios[4] == 1.0 and pinned.ratios[5] == 1.0 and pinned.ratios[6:].min() > 1.5
    with pytest.raises(FacebankError, match="bounds must satisfy 0 < lo <= 1 <= hi"):
        fit_ratios(bank, mmap, take, symmetric=False, bounds=(1.2, 2.0))
    with pytest.raises(FacebankError, match=r"fixed names markers \['zz'\]"):
        fit_ratios(bank, mmap, take, symmetric=False, fixed=["zz"])
    with pytest.raises(FacebankError, match=r"centre must be a number within the bounds \[0.5, 2.0\], got 3"):
        fit_ratios(bank, mmap, take, symmetric=False, centre=3)


def test_fit_ratios_centre_is_the_typical_ratio_of_the_markers_that_move():
    """A performer whose face moves 1.4x the character's everywhere: the four markers the bank does not
    move are pulled toward the ratio the moving markers settle on, not toward 1. (The common scale of m
    and w is seen only where the performer drives a weight past its bound, so the moving markers'
    ratios come out between 1 and 1.4.)"""
    m_true = np.full(14, 1.4)
    bank, mmap, take = _performer(m_true, seed=2)
    kw = dict(symmetric=False, l1=0.0, rigid=True, prior_mm=1.0, lowpass_hz=None, neutral="frame")
    pooled = fit_ratios(bank, mmap, take, **kw)
    anchored = fit_ratios(bank, mmap, take, centre=1.0, **kw)
    stage1 = pooled.history[pooled.first_stage - 1][4:]  # the moving markers' ratios, anchored at 1
    assert 1.1 < pooled.centre < 1.4 and stage1.min() <= pooled.centre <= stage1.max()
    np.testing.assert_allclose(pooled.ratios[:4], pooled.centre, atol=0.02)  # no data there: the centre
    np.testing.assert_allclose(anchored.ratios[:4], 1.0, atol=0.02)
    assert pooled.marker_map.extra["calibration"]["centre"] == pytest.approx(pooled.centre, abs=1e-6)


def test_mirror_groups_pairs_mirror_images_only():
    rng = np.random.default_rng(3)
    right = rng.uniform([0.8, -5, -1], [5, 5, 1], (6, 3))
    left = right * [-1, 1, 1] + rng.normal(0, 0.01, (6, 3))  # placed by hand: not exactly mirrored
    mid = np.array([[0.0, 3.0, 0.5], [0.02, -2.0, 1.0]])
    lone = np.array([[3.0, 9.0, 0.0]])  # its mirror has no marker
    P = np.vstack([right, left, mid, lone]) + [1.5, 0.0, 0.0]  # midplane away from x = 0
    g = mirror_groups(P)
    for k in range(6):
        assert g[k] == g[6 + k] and np.sum(g == g[k]) == 2
    for k in (12, 13, 14):
        assert np.sum(g == g[k]) == 1
    assert len(np.unique(g)) == 9
    np.testing.assert_array_equal(mirror_groups(P, tol=1e-4), np.arange(15))  # nothing that close


def test_fit_ratios_symmetric_ties_mirror_pairs():
    m_true = np.ones(14)
    m_true[4:9] = m_true[9:] = np.linspace(0.8, 1.6, 5)  # the same tissue on both sides
    bank, mmap, take = _performer(m_true, seed=4, mirror=True)
    kw = dict(l1=0.0, rigid=True, prior_mm=0.0, lowpass_hz=None, bounds=(0.5, 2.0), neutral="frame")
    fit = fit_ratios(bank, mmap, take, symmetric=True, **kw)
    assert fit.converged and fit.marker_map.extra["calibration"]["symmetric"] is True
    np.testing.assert_array_equal(fit.ratios[4:9], fit.ratios[9:])  # one ratio a pair
    r = fit.ratios[4:] / m_true[4:]
    np.testing.assert_allclose(r / np.median(r), 1.0, atol=0.01)
    assert np.all(np.diff(fit.objective) <= 1e-9 * fit.objective[0])  # still a block descent
    # sides that disagree still get one ratio a pair, by a descent; a fixed marker pins its partner
    m_true[9:] = m_true[4:9] * 1.3
    bank, mmap, take = _performer(m_true, seed=4, mirror=True)
    tied = fit_ratios(bank, mmap, take, symmetric=True, **kw)
    np.testing.assert_array_equal(tied.ratios[4:9], tied.ratios[9:])
    assert np.all(np.diff(tied.objective) <= 1e-9 * tied.objective[0])
    pinned = fit_ratios(bank, mmap, take, symmetric=True, fixed=["m4"], **kw)
    assert pinned.ratios[4] == 1.0 and pinned.ratios[9] == 1.0 and pinned.ratios[5] != 1.0


def test_fit_ratios_recovers_the_motion_pitch(tmp_path):
    from facebank.formats.maptoml import read_map, write_map
    from facebank.pipeline import FramePipeline

    m_true = np.ones(14)
    m_true[4:] = np.linspace(0.8, 1.4, 10)
    bank, mmap, take = _performer(m_true, seed=5, pitch_deg=12.0)
    kw = dict(l1=0.0, rigid=True, prior_mm=0.0, lowpass_hz=None, bounds=(0.5, 2.0), neutral="frame")
    plain = fit_ratios(bank, mmap, take, **kw)
    fit = fit_ratios(bank, mmap, take, pitch=True, **kw)
    assert fit.converged and abs(fit.pitch_deg - 12.0) < 0.2, fit.pitch_deg
    assert plain.pitch_deg == 0.0 and "motion_pitch_deg" not in plain.marker_map.extra["registration"]
    r = fit.ratios[4:] / m_true[4:]
    np.testing.assert_allclose(r / np.median(r), 1.0, atol=0.01)
    assert np.all(np.diff(fit.objective) <= 1e-9 * fit.objective[0])  # the pitch step is a block descent too
    assert fit.objective[-1] < 0.01 * plain.objective[-1]
    # the map carries it (written, read back, applied by the pipeline to displacements only)
    path = write_map(tmp_path / "m.toml", fit.marker_map)
    back = read_map(path)
    assert back.registration.motion_pitch_deg == pytest.approx(fit.pitch_deg, abs=1e-5)
    res_fit = FramePipeline.from_map(bank, back).take(take)
    res_plain = FramePipeline.from_map(bank, plain.marker_map).take(take)
    assert np.nanmean(res_fit.marker_residuals()) < 0.2 * np.nanmean(res_plain.marker_residuals())
    np.testing.assert_allclose(res_fit.linear, res_plain.linear)  # the head frame is not turned
    # a second fit on the carrying map finds nothing more to turn
    again = fit_ratios(bank, back, take, pitch=True, **kw)
    assert abs(again.pitch_deg - fit.pitch_deg) < 0.05
    bad = dict(back.extra)
    bad["registration"] = {**bad["registration"], "motion_pitch_deg": 90}
    with pytest.raises(FacebankError, match=r"registration.motion_pitch_deg: expected a number of degrees within \[-45, 45\]"):
        MarkerMap(markers=back.markers, units="cm", source="m.toml", extra=bad)


def test_calibrate_command_fits_ratios_and_the_pitch(tmp_path, capsys):
    """`facebank calibrate MAP TAKE --bank BANK --pitch [--per-side] -o OUT`: the same fit as the library."""
    from facebank.cli import main
    from facebank.formats.maptoml import read_map, write_map
    from facebank.formats.obj import write_obj
    from facebank.formats.trc import write_trc

    m_true = np.ones(14)
    m_true[4:] = np.linspace(0.8, 1.4, 10)
    bank, mmap, take = _performer(m_true, seed=5, pitch_deg=12.0)
    folder = tmp_path / "bank"
    folder.mkdir()
    write_obj(folder / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, n in enumerate(bank.names):
        write_obj(folder / f"{n}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    write_map(tmp_path / "map.toml", mmap)
    write_trc(tmp_path / "take.trc", take)
    args = ["calibrate", str(tmp_path / "map.toml"), str(tmp_path / "take.trc"), "--bank", str(folder),
            "--l1", "0", "--lowpass", "0", "--prior-mm", "0"]
    assert main(args + ["--pitch", "-o", str(tmp_path / "out.toml")]) == 0
    text = capsys.readouterr().out
    import re

    said = re.search(r"motion pitch \+(\d+\.\d) deg", text)
    assert said and f"wrote the map to {tmp_path / 'out.toml'}" in text, text
    out = read_map(tmp_path / "out.toml")
    assert out.registration.motion_pitch_deg == pytest.approx(12.0, abs=0.3)
    assert float(said.group(1)) == pytest.approx(out.registration.motion_pitch_deg, abs=0.05)
    assert out.calibration["symmetric"] is True  # mirror pairs share a ratio unless told
    assert main(args + ["--per-side", "-o", str(tmp_path / "own.toml")]) == 0
    own = read_map(tmp_path / "own.toml")
    assert own.calibration["symmetric"] is False and own.registration.motion_pitch_deg == 0.0
    assert "prior centre" in capsys.readouterr().out
