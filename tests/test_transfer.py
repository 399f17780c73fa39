"""Expression transfer (facebank/transfer): exactness on known answers, rigid parts, openings, new ICT
identities against ICT's own linear model, topology independence, semantics kept, the CLI."""

from __future__ import annotations

import numpy as np
import pytest

from facebank import Bank, FacebankError
from facebank.demo import demo_bank
from facebank.transfer import read_pairs, transfer, transfer_map, triangle_quality
from facebank.transfer._geometry import closest_points

ICT_FACE = 9409  # ICT-FaceKit's face region is vertices 0..9408


def _rotation(ax, ay, az):
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", [ax, ay, az], degrees=True).as_matrix()


def _mesh(bank: Bank, positions):
    return (np.asarray(positions, np.float64), bank.face_sizes, bank.face_vertices)


def _crop(bank: Bank, keep: np.ndarray) -> Bank:
    """The sub-bank on vertices ``keep`` (faces with every corner kept)."""
    mask = np.zeros(bank.n_vertices, bool)
    mask[keep] = True
    remap = -np.ones(bank.n_vertices, np.int64)
    remap[keep] = np.arange(len(keep))
    starts = np.r_[0, np.cumsum(bank.face_sizes)[:-1]]
    sizes, verts = [], []
    for s, n in zip(starts, bank.face_sizes):
        f = bank.face_vertices[s:s + n]
        if mask[f].all():
            sizes.append(n)
            verts.extend(remap[f])
    return Bank(names=bank.names, neutral=bank.neutral[keep], deltas=bank.deltas[:, keep],
                face_sizes=np.array(sizes), face_vertices=np.array(verts), source="ict-face-crop")


# ------------------------------------------------------------------------------------------------
# exactness: known answers
# ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def demo():
    return demo_bank(resolution=(48, 40))


def test_template_onto_itself_gives_its_deltas_back(demo):
    res = transfer(demo, demo)
    assert res.correspondence.same_topology
    err = np.abs(res.bank.deltas.astype(np.float64) - demo.deltas).max()
    assert err <= 1e-6, err
    assert res.bank.names == demo.names
    np.testing.assert_array_equal(res.bank.hi, demo.hi)
    assert res.repair.success and res.repair.flagged.sum() == 0  # the repair touches nothing here


def test_similarity_of_the_template_gives_the_transformed_deltas(demo):
    r, s, t = _rotation(25, -40, 12), 2.3, np.array([5.0, -30.0, 11.0])
    y = s * demo.neutral.astype(np.float64) @ r.T + t
    res = transfer(demo, _mesh(demo, y))
    assert res.correspondence.scale == pytest.approx(s, rel=1e-9)
    want = s * demo.deltas.astype(np.float64) @ r.T
    rel = np.linalg.norm(res.bank.deltas - want) / np.linalg.norm(want)
    assert rel <= 1e-6, rel
    assert res.repair.flagged.sum() == 0
    # a plain copy of the deltas would be wrong here: the check can fail
    assert np.linalg.norm(demo.deltas - want) / np.linalg.norm(want) > 0.1


def test_a_stylised_target_changes_the_deltas_but_keeps_them_close(demo):
    x = demo.neutral.astype(np.float64)
    c = x.mean(0)
    y = x + 0.15 * (x - c) * np.exp(-((x[:, 1] - c[1]) / 5.0) ** 2)[:, None]  # a smooth bulge
    res = transfer(demo, _mesh(demo, y))
    d = np.linalg.norm(res.bank.deltas - demo.deltas, axis=2)
    mag = np.linalg.norm(demo.deltas, axis=2)
    assert 0 < d.mean() < 0.25 * mag.mean()
    q = triangle_quality(res.bank, reference=demo)  # only what the template's own expression does not do
    assert q["flipped"].sum() == 0 and q["collapsed"].sum() <= 3, (q["flipped"].sum(), q["collapsed"].sum())


# ------------------------------------------------------------------------------------------------
# rigid parts and openings
# ------------------------------------------------------------------------------------------------

def _uv_sphere(cols: int, rows: int):
    """A closed unit sphere: two poles and (rows - 1) rings of ``cols`` vertices, triangles (F, 3)."""
    th = np.linspace(0, np.pi, rows + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, cols, endpoint=False)
    ring = np.stack([np.sin(th)[:, None] * np.cos(ph), np.sin(th)[:, None] * np.sin(ph),
                     np.cos(th)[:, None] * np.ones_like(ph)], axis=2).reshape(-1, 3)
    pos = np.r_[[[0, 0, 1.0]], ring, [[0, 0, -1.0]]]
    vid = lambda i, j: 1 + i * cols + j % cols  # noqa: E731
    south = len(pos) - 1
    tris = [[0, vid(0, j + 1), vid(0, j)] for j in range(cols)]
    for i in range(rows - 2):
        for j in range(cols):
            tris += [[vid(i, j), vid(i, j + 1), vid(i + 1, j)], [vid(i, j + 1), vid(i + 1, j + 1), vid(i + 1, j)]]
    tris += [[south, vid(rows - 2, j), vid(rows - 2, j + 1)] for j in range(cols)]
    return pos, np.asarray(tris)


def _with_ball(bank: Bank) -> Bank:
    """The demo head plus a separate sphere (an 'eyeball') that one expression rotates by 20 degrees."""
    pos, tris = _uv_sphere(12, 10)
    sizes, verts = np.full(len(tris), 3), tris.ravel()
    pos = pos * 1.2 + bank.neutral.mean(0)
    r = _rotation(0, 20, 0)
    c = pos.mean(0)
    ball_delta = np.zeros((bank.n_expressions, len(pos), 3))
    ball_delta[0] = (pos - c) @ r.T + c - pos
    v = bank.n_vertices
    return Bank(names=bank.names, neutral=np.r_[bank.neutral, pos],
                deltas=np.concatenate([bank.deltas, ball_delta], axis=1),
                face_sizes=np.r_[bank.face_sizes, sizes], face_vertices=np.r_[bank.face_vertices, np.asarray(verts) + v])


def test_rigid_parts_are_found_and_moved_rigidly(demo):
    bank = _with_ball(demo)
    ball = np.arange(demo.n_vertices, bank.n_vertices)
    x = bank.neutral.astype(np.float64)
    y = x * [1.0, 1.15, 1.0] + 0.3 * np.sin(x / 4.0)  # a non-rigid warp of head and ball alike
    res = transfer(bank, _mesh(bank, y))
    assert any(np.array_equal(p.target, ball) for p in res.rigid)
    moved = y[ball] + res.bank.deltas[0, ball]
    c = y[ball].mean(0)
    # the template's 20 degrees about the target ball's centre, the axis fixed to the head (the warped head
    # sits slightly turned against the template: transfer works in the template's frame)
    ra = res.correspondence.rotation
    want = (y[ball] - c) @ (ra @ _rotation(0, 20, 0) @ ra.T).T + c
    assert np.abs(moved - want).max() < 1e-5
    assert np.abs(moved - y[ball]).max() > 0.2  # it did turn
    assert np.abs(res.bank.deltas[1:, ball]).max() < 1e-6  # and stays put where the template's does


def test_a_part_rigid_in_most_expressions_keeps_the_deformation_of_the_one_that_deforms_it(demo):
    """A ball every expression but one moves rigidly or not at all, and one squashes (a pupil dilating):
    it is a rigid part, and the squash comes through, exactly onto the template itself and as the
    template's own squash onto a warped target."""
    bank = _with_ball(demo)
    ball = np.arange(demo.n_vertices, bank.n_vertices)
    x = bank.neutral.astype(np.float64)
    c = x[ball].mean(0)
    deltas = bank.deltas.astype(np.float64)
    deltas[1, ball] = (x[ball] - c) * [0.0, -0.3, 0.0]  # squashed to 70 % of its height
    bank = Bank(names=bank.names, neutral=bank.neutral, deltas=deltas, face_sizes=bank.face_sizes,
                face_vertices=bank.face_vertices)
    own = transfer(bank, bank)
    assert any(np.array_equal(p.target, ball) for p in own.rigid)
    err = np.abs(own.bank.deltas.astype(np.float64) - bank.deltas).max()
    assert err <= 1e-6, err
    y = x * [1.0, 1.15, 1.0] + 0.3 * np.sin(x / 4.0)
    res = transfer(bank, _mesh(bank, y))
    assert any(np.array_equal(p.target, ball) for p in res.rigid)
    corr = res.correspondence
    want = corr.scale * deltas[1, ball] @ corr.rotation.T  # the template's squash, in the target's frame
    assert np.abs(res.bank.deltas[1, ball] - want).max() < 1e-5
    assert np.abs(res.bank.deltas[0, ball]).max() > 0.2  # the rotation still turns it


@pytest.mark.parametrize("rigid", ["auto", "none"])
def test_ict_onto_its_own_neutral_obj_gives_every_delta_back(ict_bank, ict_dir, rigid):
    """`facebank transfer ICT --to generic_neutral_mesh.obj` around the left eye: PupilDilate_L, the one
    shape that deforms the eyeball, came back 3 mm off on 613 vertices: the OBJ's rounding turned the
    normals of the pupil triangles the shape collapses (to 1e-5 of their area) and the repair re-solved
    them. Now the eyeball is a rigid part whose dilation is carried over, and, rigid parts or not, a
    triangle the template collapses is not the repair's to fix."""
    from facebank.formats.obj import read_obj

    names = ["PupilDilate_L", "eyeBlink_L", "eyeLookUp_L", "eyeWide_L"]
    sub = ict_bank.subset(names)
    x = sub.neutral.astype(np.float64)
    pupil = np.linalg.norm(sub.deltas[sub.index("PupilDilate_L")], axis=1) > 0.05
    keep = np.nonzero(np.linalg.norm(x - x[pupil].mean(0), axis=1) < 3.0)[0]  # the eyeball and lids
    template = _crop(sub, keep)
    y = read_obj(ict_dir / "generic_neutral_mesh.obj").vertices[keep]
    res = transfer(template, _mesh(template, y), rigid=rigid)
    assert res.correspondence.same_topology
    assert any(len(p.target) == 800 for p in res.rigid) == (rigid == "auto")  # the eyeball
    # the OBJ's six significant digits put its neutral up to 1e-6 cm off the bank's float32 one
    noise = np.abs(y - template.neutral).max()
    assert 0 < noise < 1e-6
    err = np.abs(res.bank.deltas.astype(np.float64) - template.deltas).max(axis=(1, 2))
    # without rigid parts the eyeball goes through the deformation solve, whose thin pupil triangles
    # amplify that rounding a few times (1.7e-6 cm); 3.6e-1 cm before
    tol = 2 * noise if rigid == "auto" else 1e-5
    assert (err <= tol).all(), dict(zip(template.names, err))
    assert res.repair.flagged.sum() == 0



def _ict_crop(ict_bank):
    return _crop(ict_bank, np.arange(ICT_FACE))


def _big_eyes(x: np.ndarray, centres: np.ndarray, gain: float = 0.35, radius: float = 2.2) -> np.ndarray:
    y = x.copy()
    for c in centres:
        r = np.linalg.norm(x - c, axis=1)
        y += gain * (x - c) * np.exp(-(r / radius) ** 2)[:, None]
    return y


def _closing_gaps(res, template: Bank):
    """Gaps of the target at every candidate pair (not only the kept, spaced ones) the template closes."""
    from facebank.transfer.deformation import contact_pairs

    cp = contact_pairs(template.neutral.astype(np.float64), template.triangles, template.deltas.astype(np.float64),
                       res.correspondence, spacing_edges=0.0)
    x, xi = template.neutral.astype(np.float64), template.deltas.astype(np.float64)
    p0 = x[cp.template[:, 0]] - x[cp.template[:, 1]]
    pe = p0[None] + xi[:, cp.template[:, 0]] - xi[:, cp.template[:, 1]]
    closing = (np.linalg.norm(p0, axis=1)[None] >= 2 * cp.threshold) & (np.linalg.norm(pe, axis=2) < cp.threshold)
    y, d = res.bank.neutral.astype(np.float64), res.bank.deltas.astype(np.float64)
    gap = np.linalg.norm(y[cp.target[:, 0]] - y[cp.target[:, 1]] + d[:, cp.target[:, 0]] - d[:, cp.target[:, 1]], axis=2)
    return gap[closing], closing, cp


def test_eyelids_close_on_a_big_eyed_target(ict_bank, ict_landmarks):
    crop = _ict_crop(ict_bank)
    lm = np.asarray(ict_landmarks["idx_to_landmark_verts"])
    x = crop.neutral.astype(np.float64)
    eyes = np.stack([x[lm[36:42]].mean(0), x[lm[42:48]].mean(0)])
    y = _big_eyes(x, eyes, gain=0.6)
    res = transfer(crop, _mesh(crop, y))
    blink = [crop.index("eyeBlink_L"), crop.index("eyeBlink_R")]
    gaps, closing, cp = _closing_gaps(res, crop)
    assert closing[blink].sum() > 15  # the lid rims are among the contact pairs
    assert len(res.contacts.target) < len(cp.target)  # the transfer closed a spaced subset of them
    p0 = x[cp.template[:, 0]] - x[cp.template[:, 1]]
    xi = crop.deltas.astype(np.float64)
    template_gap = np.linalg.norm(p0[None] + xi[:, cp.template[:, 0]] - xi[:, cp.template[:, 1]], axis=2)[closing]
    rest = np.linalg.norm(y[cp.target[:, 0]] - y[cp.target[:, 1]], axis=1).mean()
    assert rest > 1.04 * np.linalg.norm(p0, axis=1).mean()  # the target's openings are wider
    # closed where the template closes, to the template's own gap (~0.45 mm)
    dev = np.abs(gaps - template_gap).mean()
    assert dev < 0.005, dev  # cm: 0.05 mm
    off = transfer(crop, _mesh(crop, y), contacts=False)
    y_t, d_off = off.bank.neutral.astype(np.float64), off.bank.deltas.astype(np.float64)
    g_off = np.linalg.norm(y_t[cp.target[:, 0]] - y_t[cp.target[:, 1]]
                           + d_off[:, cp.target[:, 0]] - d_off[:, cp.target[:, 1]], axis=2)[closing]
    off_dev = np.abs(g_off - template_gap).mean()
    assert off_dev > 4 * dev, (off_dev, dev)  # without the contact term the lids stay ajar


@pytest.mark.parametrize("style", ["nose", "jaw"])
def test_stylised_ict_targets_keep_their_triangles(ict_bank, ict_landmarks, style):
    """An exaggerated nose and a longer jaw (smooth warps of the face crop): no collapsed triangle, and
    flips only where ICT's linear model (neutral + the template's deltas) has them too, or a handful."""
    crop = _ict_crop(ict_bank)
    lm = np.asarray(ict_landmarks["idx_to_landmark_verts"])
    x = crop.neutral.astype(np.float64)
    if style == "nose":
        tip = x[lm[30]]
        w = np.exp(-(np.linalg.norm(x - tip, axis=1) / 1.8) ** 2)
        y = x + 0.6 * w[:, None] * (x - x[lm[27]])  # the nose grows out from its bridge
    else:
        chin, mouth = x[lm[8]], x[lm[62]]
        t = np.clip((mouth[1] - x[:, 1]) / (mouth[1] - chin[1]), 0, None)
        y = x.copy()
        y[:, 1] -= 0.25 * (mouth[1] - chin[1]) * (t ** 2 / (1 + t))  # the lower face stretches down
    assert np.abs(y - x).max() > 0.8  # cm: a visible change
    res = transfer(crop, _mesh(crop, y))
    lin = Bank(names=crop.names, neutral=y, deltas=crop.deltas, face_sizes=crop.face_sizes,
               face_vertices=crop.face_vertices)
    q = triangle_quality(res.bank, reference=crop)
    ql = triangle_quality(lin, reference=crop)
    assert q["collapsed"].sum() == 0, q["collapsed"].sum()
    # none the template's own expression does not flip (before the repair: nose 4, jaw 2)
    assert q["flipped"].sum() == 0, (q["flipped"].sum(), ql["flipped"].sum())
    assert res.repair.success


# ------------------------------------------------------------------------------------------------
# real data: new ICT identities, remeshed targets, semantics
# ------------------------------------------------------------------------------------------------

# the expressions whose transfer flipped or collapsed triangles of the face before the repair
# (eyelids, lip corners, the jaw: where the template's own slivers turn by more than 45 degrees)
_FLIPPY = ["eyeBlink_L", "eyeBlink_R", "jawOpen", "mouthClose", "mouthLeft", "mouthRollLower"]


def test_new_identity_face_has_no_flipped_or_collapsed_triangles(ict_bank):
    """A new ICT identity (seed 0), face region, the expressions that flipped: none flipped or collapsed
    where the template's own expression is not, and the repair is what makes it so."""
    face = _crop(ict_bank.subset(_FLIPPY), np.arange(ICT_FACE))
    y = _identity(ict_bank, 0)[:ICT_FACE]
    res = transfer(face, _mesh(face, y))
    q = triangle_quality(res.bank, reference=face)
    assert q["flipped"].sum() == 0 and q["collapsed"].sum() == 0, (q["flipped"], q["collapsed"])
    assert res.repair.success and res.repair.flagged.sum() > 0
    # stricter than the benchmark's 1/20: the area never falls below 1e-3 of its neutral's either
    assert triangle_quality(res.bank, reference=face, collapse=1e-3)["collapsed"].sum() == 0
    raw = transfer(face, _mesh(face, y), repair=False)
    assert raw.repair is None
    q_raw = triangle_quality(raw.bank, reference=face)
    assert q_raw["flipped"].sum() + q_raw["collapsed"].sum() > 0  # without it the same target flips
    # the repair is local: the patches around the offending triangles move, the rest of the face does not
    moved = (np.abs(res.bank.deltas - raw.bank.deltas).max(axis=2) > 0).sum(axis=1)
    assert moved.max() < 0.2 * len(y), moved  # mouthClose, the widest: 13 % of the face (the lips)
    d = np.linalg.norm(res.bank.deltas.astype(np.float64) - face.deltas, axis=2) * 10
    d_raw = np.linalg.norm(raw.bank.deltas.astype(np.float64) - face.deltas, axis=2) * 10
    assert d.mean() < d_raw.mean() + 0.01, (d.mean(), d_raw.mean())  # mm


def test_repair_on_another_topology_when_asked(demo):
    """Off by default for another topology; asked for, it leaves no triangle flipped or collapsed where
    the template triangles around it are not (the demo head sampled on another grid)."""
    from scipy.spatial import cKDTree

    other = demo_bank(resolution=(40, 32))
    lm = np.linspace(0, demo.n_vertices - 1, 16).astype(int)
    _, tl = cKDTree(other.neutral).query(demo.neutral[lm])
    pairs = np.stack([lm, tl], 1)
    assert transfer(demo, other, pairs=pairs).repair is None
    res = transfer(demo, other, pairs=pairs, repair=True)
    assert res.repair.success and res.repair.flagged.sum() > 0, res.repair


def test_collapse_fraction_is_checked(demo):
    with pytest.raises(FacebankError, match=r"collapse must be an area fraction in \(0, 1\), got 1.5"):
        transfer(demo, demo, collapse=1.5)

def _identity(ict_bank, seed: int):
    from conftest import SHARED

    from facebank.formats.obj import read_obj

    folder = SHARED / "ict-identities"
    if not folder.is_dir():
        pytest.skip(f"real data not found at {folder}")
    g = ict_bank.neutral.astype(np.float64)
    c = np.random.default_rng(seed).uniform(-3, 3, 8)
    return g + sum(ci * (read_obj(folder / f"identity00{i}.obj").vertices - g) for i, ci in enumerate(c))


@pytest.fixture(scope="module")
def ict_new(ict_bank):
    """The one full-size run of the tests: ICT-FaceKit's 57 expressions onto a new ICT identity."""
    y = _identity(ict_bank, 2)
    return y, transfer(ict_bank, _mesh(ict_bank, y))


def test_new_identity_against_icts_linear_model(ict_bank, ict_new):
    """ICT's own rule for a new person: neutral_new + the template's deltas (a reference, not a truth)."""
    y, res = ict_new
    # upper and lower teeth (16 + 16), the eyeballs PupilDilate_L/R deform (2 x 800 vertices: rigid in the 56
    # other shapes, their dilation carried over) and four eye parts no shape moves (2 x 770, 2 x 24)
    assert len(res.rigid) == 38
    d = np.linalg.norm(res.bank.deltas[:, :ICT_FACE].astype(np.float64) - ict_bank.deltas[:, :ICT_FACE], axis=2) * 10
    mean, p99 = d.mean(axis=1), np.percentile(d, 99, axis=1)
    assert mean.max() < 1.0 and np.median(mean) < 0.15, (mean.max(), np.median(mean))
    assert np.median(p99) < 1.5
    face = np.arange(ICT_FACE)
    q, q0 = triangle_quality(res.bank, region=face), triangle_quality(ict_bank, region=face)
    assert (q["collapsed"] <= q0["collapsed"] + 2).all()
    # flips the template's own expression does not have: fewer than ICT's linear model makes on this person
    lin = Bank(names=ict_bank.names, neutral=y, deltas=ict_bank.deltas, face_sizes=ict_bank.face_sizes,
               face_vertices=ict_bank.face_vertices)
    new_flips = triangle_quality(res.bank, region=face, reference=ict_bank)["flipped"].sum()
    lin_flips = triangle_quality(lin, region=face, reference=ict_bank)["flipped"].sum()
    assert new_flips == 0 and lin_flips > 0, (new_flips, lin_flips)
    assert triangle_quality(res.bank, reference=ict_bank)["collapsed"].sum() == 0
    assert res.repair.success
    # rigid parts: a lower tooth moves as rigidly as the template's does (ICT's own: 0.4 % of its size)
    lower = next(p for p in res.rigid if p.target.min() == 19247)
    jaw = ict_bank.index("jawOpen")

    def bend(rest, moved):
        d0 = np.linalg.norm(rest[:, None] - rest[None], axis=2)
        return np.abs(np.linalg.norm(moved[:, None] - moved[None], axis=2) - d0).max()

    tooth = lower.target
    x = ict_bank.neutral.astype(np.float64)
    own = bend(x[tooth], x[tooth] + ict_bank.deltas[jaw, tooth])
    assert bend(y[tooth], y[tooth] + res.bank.deltas[jaw, tooth]) < 1.2 * own + 1e-5


def test_remeshed_target_matches_the_same_topology_transfer(ict_bank, ict_landmarks):
    """Topology independence on the face region: the same identity decimated by a mesh library."""
    fs = pytest.importorskip("fast_simplification", reason="pip install fast-simplification (the test extra)")
    from scipy.spatial import cKDTree

    crop = _ict_crop(ict_bank)
    y = _identity(ict_bank, 1)[:ICT_FACE]
    pts, faces = fs.simplify(np.array(y), np.array(crop.triangles, np.int32), target_reduction=0.3)
    assert len(pts) < 0.8 * len(y)
    lm = np.asarray(ict_landmarks["idx_to_landmark_verts"])
    _, tl = cKDTree(pts).query(y[lm])
    same = transfer(crop, _mesh(crop, y), contacts=False)
    res = transfer(crop, (pts, np.full(len(faces), 3), faces.ravel()), pairs=np.stack([lm, tl], 1), contacts=False)
    assert not res.correspondence.same_topology
    tri, bary, dist = closest_points(y, pts, faces)
    assert dist.mean() * 10 < 0.05  # the remesh is the same surface
    sampled = np.einsum("qj,nqjd->nqd", bary, res.bank.deltas.astype(np.float64)[:, faces[tri]])
    d = np.linalg.norm(sampled - same.bank.deltas, axis=2) * 10
    assert d.mean() <= 0.1, d.mean()
    # a marker map carried over lands where the template's points are on this person
    from facebank import MarkerEntry, MarkerMap

    verts = lm[17:]  # brows, nose, eyes, mouth
    mmap = MarkerMap(markers=tuple(MarkerEntry(name=f"m{k}", vertex=int(v)) for k, v in enumerate(verts)))
    binding = transfer_map(mmap, crop, res).bind(res.bank)
    placed = binding.points(res.bank.neutral.astype(np.float64))
    miss = np.linalg.norm(placed - y[verts], axis=1) * 10
    assert np.median(miss) < 1.0 and miss.max() < 3.0, (np.median(miss), miss.max())


def _synthetic_take(bank: Bank, vertices: np.ndarray, weights: np.ndarray):
    from facebank import Take

    pos = bank.neutral[vertices][None].astype(np.float64) + np.einsum("tn,nkd->tkd", weights,
                                                                        bank.deltas[:, vertices].astype(np.float64))
    pos = np.concatenate([bank.neutral[vertices][None], pos])
    names = tuple(f"m{k}" for k in range(len(vertices)))
    return Take(names=names, times=np.arange(len(pos)) / 60.0, positions=pos, rate=60.0, units="cm")


def test_semantics_kept_animface_take(ict_bank, ict_new, animface_dir):
    """The AnimFace Cheeks take (a real performer, 41 markers) through the example map, retargeted onto
    the template and onto the new identity's bank with the carried map: the same weights."""
    import warnings

    import facebank

    from conftest import REPO

    y, res = ict_new
    ch = facebank.load_character(REPO / "examples" / "animface-ict-character.toml")
    keep = [n for n in ict_bank.names if n not in ch.leave_out]
    mmap = facebank.read_map(REPO / "examples" / "animface-ict.toml")
    new_map = transfer_map(mmap, ict_bank, res)
    assert new_map.names == mmap.names
    take = facebank.read_take(animface_dir / "CheeksMoCap.c3d")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w0 = facebank.retarget(ict_bank.subset(keep), mmap, take, lowpass_hz=6).weights
        w1 = facebank.retarget(res.bank.subset(keep), new_map, take, lowpass_hz=6).weights
    assert w0.std() > 0.05  # the take moves the face
    rms = np.sqrt(np.mean((w1 - w0) ** 2))
    assert rms <= 0.05, rms


def test_semantics_kept_synthetic_take_from_the_template(ict_bank, ict_new):
    """A take made from the template (markers at template vertices, a few shapes active at a time under
    known weights) onto the template and onto the new bank."""
    from facebank import MarkerEntry, MarkerMap, retarget

    y, res = ict_new
    rng = np.random.default_rng(3)
    verts = np.arange(0, ICT_FACE, 97)
    keep = [n for n in ict_bank.names if not n.startswith(("eyeLook", "Pupil"))]  # the face markers see no gaze
    tb, nb = ict_bank.subset(keep), res.bank.subset(keep)
    w = np.zeros((120, len(keep)))
    for t in range(len(w)):  # a performance: three shapes at a time
        w[t, rng.choice(len(keep), 3, replace=False)] = rng.uniform(0.2, 1.0, 3)
    take = _synthetic_take(tb, verts, w)
    mmap = MarkerMap(markers=tuple(MarkerEntry(name=f"m{k}", vertex=int(v)) for k, v in enumerate(verts)))
    w_template = retarget(tb, mmap, take).weights[1:]
    w_new = retarget(nb, transfer_map(mmap, ict_bank, res), take).weights[1:]
    assert np.sqrt(np.mean((w_template - w) ** 2)) < 1e-3  # the template recovers its own weights
    rms = np.sqrt(np.mean((w_new - w_template) ** 2))
    assert rms <= 0.05, rms


# ------------------------------------------------------------------------------------------------
# errors, files, CLI
# ------------------------------------------------------------------------------------------------

def test_other_topology_without_pairs_is_refused(demo):
    other = demo_bank(resolution=(40, 32))
    with pytest.raises(FacebankError, match=r"topology differs .* give at least 4 landmark pairs \(got 0\)"):
        transfer(demo, other)
    with pytest.raises(FacebankError, match=r"pair 1: target vertex 999999 is outside"):
        transfer(demo, other, pairs=[[0, 0], [1, 999999], [2, 2], [3, 3]])
    with pytest.raises(FacebankError, match=r"rigid must be 'auto', 'none'"):
        transfer(demo, demo, rigid="maybe")


def test_read_pairs(tmp_path):
    p = tmp_path / "pairs.toml"
    p.write_text("pairs = [[1, 10], [2, 20]]\n")
    np.testing.assert_array_equal(read_pairs(p), [[1, 10], [2, 20]])
    p.write_text("template = [1, 2]\ntarget = [10, 20]\n")
    np.testing.assert_array_equal(read_pairs(p), [[1, 10], [2, 20]])
    p.write_text("template = [1, 2]\ntarget = [10]\n")
    with pytest.raises(FacebankError, match="same length"):
        read_pairs(p)
    p.write_text("vertices = [1]\n")
    with pytest.raises(FacebankError, match=r"expected pairs = \[\[template, target\]"):
        read_pairs(p)


def test_cli_transfer_writes_a_bank_a_character_and_a_glb(tmp_path, demo, capsys):
    from facebank.cli import main
    from facebank.demo import demo_map
    from facebank.formats.maptoml import write_map
    from facebank.formats.obj import load_bank, write_obj

    src = tmp_path / "template"
    src.mkdir()
    write_obj(src / "neutral.obj", demo.neutral, demo.face_sizes, demo.face_vertices)
    for i, n in enumerate(demo.names):
        write_obj(src / f"{n}.obj", demo.neutral + demo.deltas[i], demo.face_sizes, demo.face_vertices)
    write_map(tmp_path / "map.toml", demo_map(demo))
    x = demo.neutral.astype(np.float64)
    target = tmp_path / "target.obj"
    write_obj(target, x * [1.1, 0.95, 1.0] + 0.2 * np.sin(x / 3.0), demo.face_sizes, demo.face_vertices)
    out = tmp_path / "new"
    rc = main(["transfer", str(src), "--to", str(target), "-o", str(out), "--map", str(tmp_path / "map.toml"),
               "--glb"])
    text = capsys.readouterr().out
    assert rc == 0
    assert f"wrote the bank (neutral + {demo.n_expressions} OBJs) to {out}" in text
    assert (out / "new.glb").is_file()
    new = load_bank(out, neutral="neutral", use_cache=False)
    assert new.names == tuple(sorted(demo.names)) or set(new.names) == set(demo.names)
    from facebank import load_character

    ch = load_character(out / "new.toml")
    assert ch.bank.n_vertices == demo.n_vertices
    assert ch.marker_map.names == demo_map(demo).names
    rc = main(["check", str(out / "new.toml")])
    assert rc == 0
    assert "character 'new'" in capsys.readouterr().out
    rc = main(["view", str(out / "new.toml"), "--no-browser", "--seconds", "0.3", "--port", "0"])
    assert rc == 0
    assert f"viewer: {demo.n_vertices} vertices, {demo.n_expressions} expressions" in capsys.readouterr().out
    # the user error path: one line, exit 2
    rc = main(["transfer", str(src), "--to", str(tmp_path / "nope.obj"), "-o", str(out)])
    assert rc == 2
    assert "nope.obj: no such target mesh" in capsys.readouterr().err


def test_cli_other_topology_with_the_templates_landmarks(tmp_path, demo, capsys):
    """A remeshed head (the demo head sampled on another grid) through --pairs with ``target`` alone: the
    template's landmarks come from its vertex_indices.json, as ICT-FaceKit ships them."""
    import json

    from scipy.spatial import cKDTree

    from facebank.cli import main
    from facebank.formats.obj import load_bank, write_obj

    src = tmp_path / "template"
    src.mkdir()
    write_obj(src / "neutral.obj", demo.neutral, demo.face_sizes, demo.face_vertices)
    for i, n in enumerate(demo.names):
        write_obj(src / f"{n}.obj", demo.neutral + demo.deltas[i], demo.face_sizes, demo.face_vertices)
    other = demo_bank(resolution=(40, 32))
    lm = np.linspace(0, demo.n_vertices - 1, 16).astype(int)
    (src / "vertex_indices.json").write_text(json.dumps({"idx_to_landmark_verts": lm.tolist()}))
    _, tl = cKDTree(other.neutral).query(demo.neutral[lm])
    write_obj(tmp_path / "other.obj", other.neutral, other.face_sizes, other.face_vertices)
    (tmp_path / "pairs.toml").write_text(f"target = {tl.tolist()}\n")
    out = tmp_path / "new"
    rc = main(["transfer", str(src), "--to", str(tmp_path / "other.obj"), "-o", str(out),
               "--pairs", str(tmp_path / "pairs.toml")])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "16 landmark pairs + non-rigid registration" in text
    new = load_bank(out, neutral="neutral", use_cache=False)
    assert new.n_vertices == other.n_vertices
    # the demo bank's own expressions at the other resolution are the reference: the same functions of
    # the surface, sampled on the other grid
    jaw_new, jaw_ref = new.deltas[new.index("jawOpen")], other.deltas[other.index("jawOpen")]
    err = np.linalg.norm(jaw_new - jaw_ref, axis=1).mean()
    assert err < 0.1 * np.linalg.norm(jaw_ref, axis=1).mean(), err
    (tmp_path / "bad.toml").write_text("target = [1, 2]\n")
    rc = main(["transfer", str(src), "--to", str(tmp_path / "other.obj"), "-o", str(out),
               "--pairs", str(tmp_path / "bad.toml")])
    assert rc == 2
    assert "target: expected 16 vertices (the template's landmarks), got 2" in capsys.readouterr().err
    rc = main(["transfer", str(src), "--to", str(tmp_path / "other.obj"), "-o", str(out), "--region", "9:3"])
    assert rc == 2
    assert "--region: range '9:3' must have 0 <= START < STOP" in capsys.readouterr().err
