"""The rig controls: split expressions, virtual markers, sub-banks, accessories, eyelids (facebank.rig)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from facebank import Bank, Binding, FacebankError
from facebank.rig import (AccessoryBank, Driver, DriverGraph, Eyelid, EyelidShape, Plane, Region, Rig,
                          RigidItem, SubBanks, VirtualMarkers, Zone, blend_weights, falloff,
                          inbetween_weights, kabsch, side_weights, split_deltas, split_expression,
                          symmetry_plane)
from facebank.rig.split import split_expressions


def grid_bank(n: int = 17, names=None, seed: int = 0) -> Bank:
    """A symmetric curved n x n patch (x in [-1, 1] left-right, y up, z towards the viewer) with
    Gaussian-bump expressions; names ending _L / _R sit on +x / -x, the others on the midline."""
    xs = np.linspace(-1, 1, n)
    x, y = np.meshgrid(xs, xs)
    z = 1 - 0.3 * (x ** 2 + y ** 2) + 0.15 * y ** 3  # mirror-symmetric in x only, like a face
    neutral = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    quads = [(r * n + c, r * n + c + 1, (r + 1) * n + c + 1, (r + 1) * n + c)
             for r in range(n - 1) for c in range(n - 1)]
    names = names or ["pucker", "jawOpen", "smile_L", "smile_R", "brow_L", "brow_R", "blink_L", "blinkHalf_L"]
    centres = {"pucker": (0, -0.5), "jawOpen": (0, -0.8), "smile_L": (0.5, -0.4), "smile_R": (-0.5, -0.4),
               "brow_L": (0.5, 0.7), "brow_R": (-0.5, 0.7), "blink_L": (0.45, 0.35), "blinkHalf_L": (0.45, 0.35)}
    rng = np.random.default_rng(seed)
    deltas = []
    for nm in names:
        cx, cy = centres.get(nm, tuple(rng.uniform(-0.8, 0.8, 2)))
        g = np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / 0.08).ravel()
        direction = np.array([0.0, -0.2, 0.3]) if nm != "pucker" else np.array([0.0, 0.0, 0.4])
        if nm == "jawOpen":
            direction = np.array([0.0, -0.5, 0.0])
        if nm == "blinkHalf_L":
            g = 0.5 * g
        deltas.append(g[:, None] * direction)
    return Bank(names=tuple(names), neutral=neutral, deltas=np.array(deltas),
                face_sizes=np.full(len(quads), 4), face_vertices=np.array(quads).ravel(), source="grid")


def nearest(bank: Bank, x: float, y: float) -> int:
    return int(np.argmin(np.linalg.norm(bank.neutral[:, :2] - [x, y], axis=1)))


# ------------------------------------------------------------------------------------------ split
class TestSplit:
    def test_halves_sum_exactly_to_the_original(self):
        bank = grid_bank()
        out = split_expression(bank, "pucker", width=0.4)
        assert out.n_expressions == bank.n_expressions + 1
        assert out.names[:2] == ("pucker_L", "pucker_R")
        left, right = out.deltas[0], out.deltas[1]
        assert np.array_equal(left + right, bank.deltas[0])  # bit for bit, float32

    def test_the_band_and_the_sides(self):
        bank = grid_bank()
        out = split_expression(bank, "pucker", width=0.4, plane=Plane([0, 0, 0], [1, 0, 0]))
        x = bank.neutral[:, 0]
        left, right = out.deltas[0], out.deltas[1]
        assert np.all(right[x > 0.2] == 0) and np.all(left[x < -0.2] == 0)
        on = np.abs(x) < 1e-6
        np.testing.assert_allclose(left[on], 0.5 * bank.deltas[0][on], rtol=1e-6)

    def test_hard_cut(self):
        bank = grid_bank()
        out = split_expression(bank, "pucker", width=0.0, plane=Plane([0, 0, 0], [1, 0, 0]))
        x = bank.neutral[:, 0]
        assert np.all(out.deltas[0][x < 0] == 0) and np.all(out.deltas[1][x > 0] == 0)

    def test_bounds_and_order_are_kept(self):
        bank = grid_bank().with_bounds(lo=[0, 0, 0, 0, 0, 0, 0, 0], hi=[0.7, 1, 1, 1, 1, 1, 1, 1])
        out = split_expression(bank, "pucker")
        assert out.hi[:2].tolist() == [0.7, 0.7]
        assert out.names[2:] == bank.names[1:]
        np.testing.assert_array_equal(out.deltas[2:], bank.deltas[1:])

    def test_symmetry_plane_of_a_symmetric_mesh(self):
        bank = grid_bank()
        plane = symmetry_plane(bank.neutral)
        np.testing.assert_allclose(plane.normal, [1, 0, 0], atol=1e-6)
        assert abs(plane.point[0]) < 1e-6 and plane.residual < 1e-6

    def test_symmetry_plane_of_a_rotated_mesh(self):
        from scipy.spatial.transform import Rotation

        bank = grid_bank(25)
        r = Rotation.from_euler("xyz", [10, 25, -7], degrees=True).as_matrix()
        plane = symmetry_plane(bank.neutral @ r.T + [1, 2, 3])
        np.testing.assert_allclose(plane.normal, r @ [1, 0, 0], atol=1e-6)

    def test_unsplittable_and_clashes(self):
        bank = grid_bank()
        with pytest.raises(FacebankError, match="'jawOpen' is marked unsplittable"):
            split_expression(bank, "jawOpen", unsplittable=["jawOpen"])
        with pytest.raises(FacebankError, match="already has 'smile_L'"):
            split_expressions(grid_bank(names=["smile", "smile_L"]), ["smile"])
        with pytest.raises(FacebankError, match="unknown expression 'puker'.*pucker"):
            split_expression(bank, "puker")

    @settings(max_examples=60, deadline=None)
    @given(st.integers(0, 2 ** 32 - 1), st.floats(0.0, 3.0))
    def test_property_split_is_exact(self, seed, width):
        rng = np.random.default_rng(seed)
        v = 50
        neutral = rng.normal(size=(v, 3))
        delta = (rng.normal(size=(v, 3)) * 10.0 ** rng.integers(-8, 3, size=(v, 1))).astype(np.float32)
        w = side_weights(neutral, Plane([0, 0, 0], rng.normal(size=3)), width)
        left, right = split_deltas(delta, w)
        assert np.array_equal(left + right, delta)
        assert left.dtype == right.dtype == np.float32


def test_ict_split_pucker_and_recover_an_asymmetric_pucker(ict_bank, ict_landmarks):
    from facebank.solve import Solver

    bank = ict_bank.subset([n for n in ict_bank.names if not n.startswith("PupilDilate")])
    split = split_expression(bank, "mouthPucker", width=1.0)
    i = bank.index("mouthPucker")
    np.testing.assert_array_equal(split.deltas[i] + split.deltas[i + 1], bank.deltas[i])
    plane = symmetry_plane(bank.neutral)
    np.testing.assert_allclose(plane.normal, [1, 0, 0], atol=1e-5)
    # markers: the 68 landmarks plus the lip corners' neighbourhood the landmarks already cover
    binding = Binding.from_vertices(ict_landmarks["idx_to_landmark_verts"])
    truth = np.zeros(split.n_expressions)
    truth[split.index("mouthPucker_L")] = 0.8
    truth[split.index("mouthPucker_R")] = 0.2
    truth[split.index("jawOpen")] = 0.15
    truth[split.index("browInnerUp_L")] = 0.3
    rng = np.random.default_rng(1)
    e = binding.design(split) @ truth + rng.normal(0, 0.002, binding.n_markers * 3)  # 20 um noise
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = Solver.from_binding(split, binding).solve(e)
    assert res.status == 0
    got = res.weights
    assert abs(got[split.index("mouthPucker_L")] - 0.8) < 0.02
    assert abs(got[split.index("mouthPucker_R")] - 0.2) < 0.02
    assert np.abs(got - truth).max() < 0.05


# ---------------------------------------------------------------------------------------- virtual
class TestVirtual:
    def setup_method(self):
        self.bank = grid_bank()
        self.real = [nearest(self.bank, 0.5, -0.4), nearest(self.bank, -0.5, -0.4), nearest(self.bank, 0, 0.7)]
        self.binding = Binding.from_vertices(self.real, names=["cornerL", "cornerR", "brow"])

    def test_single_zone_moves_as_its_marker_times_the_falloff(self):
        zone = Zone("cornerL", radii=(0.4, 0.3, 0.5), sigma=0.5)
        vert = [nearest(self.bank, 0.6, -0.3), nearest(self.bank, 0.4, -0.45)]
        vm = VirtualMarkers.build(self.bank, self.binding, [zone], vertices=vert)
        centre = self.bank.neutral[self.real[0]].astype(np.float64)
        d = zone.distance(centre, self.bank.neutral[vert])
        f = falloff(d, "gaussian", 0.5)
        np.testing.assert_allclose(f, np.exp(-0.5 * (d / 0.5) ** 2))
        e = np.array([[0.1, -0.2, 0.3], [5.0, 5.0, 5.0], [-1.0, 0.0, 2.0]])
        got = vm.displacements(e)
        np.testing.assert_allclose(got, f[:, None] * e[0], rtol=1e-12)
        np.testing.assert_allclose(vm.mixing() @ e, got, rtol=1e-12)
        # batched over frames
        np.testing.assert_allclose(vm.displacements(np.stack([e, 2 * e]))[1], 2 * got, rtol=1e-12)

    def test_overlapping_zones_average(self):
        z1 = Zone("cornerL", radii=(2.0, 2.0, 2.0), falloff="constant")
        z2 = Zone("cornerR", radii=(2.0, 2.0, 2.0), falloff="constant")
        v = nearest(self.bank, 0, -0.4)
        vm = VirtualMarkers.build(self.bank, self.binding, [z1, z2], vertices=[v])
        e = np.array([[1.0, 0, 0], [0, 1.0, 0], [9, 9, 9]])
        np.testing.assert_allclose(vm.displacements(e)[0], [0.5, 0.5, 0])
        e[0] = np.nan  # a missing real marker drops out
        np.testing.assert_allclose(vm.displacements(e)[0], [0, 1.0, 0])
        e[1] = np.nan
        assert np.isnan(vm.displacements(e)[0]).all()

    def test_rotated_zone(self):
        from scipy.spatial.transform import Rotation

        rot = Rotation.from_euler("z", 90, degrees=True).as_matrix()
        zone = Zone("brow", radii=(0.5, 0.1, 1.0), rotation=rot)
        c = self.bank.neutral[self.real[2]].astype(np.float64)
        # after a 90 degree turn about z the long axis points along y
        assert zone.distance(c, c + [0, 0.4, 0]) < 1 < zone.distance(c, c + [0.4, 0, 0])

    def test_join_the_solve_as_rows_with_their_own_weight(self):
        zone = Zone("cornerL", radii=(0.4, 0.4, 0.6), weight=0.25)
        vm = VirtualMarkers.build(self.bank, self.binding, [zone], per_zone=3)
        assert vm.n_virtual == 3 and not set(vm.vertices) & set(self.real)
        ext = vm.extend(self.binding)
        assert ext.n_markers == 6 and ext.names[3:] == vm.names
        np.testing.assert_allclose(ext.weights[3:], 0.25)
        a = ext.design(self.bank)
        np.testing.assert_allclose(a[9:], vm.design_rows(self.bank))
        assert vm.augment(np.zeros((4, 3, 3))).shape == (4, 6, 3)

    def test_errors(self):
        with pytest.raises(FacebankError, match='unknown marker "cornrL" \\(did you mean "cornerL"\\?\\)'):
            VirtualMarkers.build(self.bank, self.binding, [Zone("cornrL", radii=(1, 1, 1))], per_zone=1)
        with pytest.raises(FacebankError, match="lies outside every zone"):
            VirtualMarkers.build(self.bank, self.binding, [Zone("cornerL", radii=(0.1, 0.1, 0.1))],
                                 vertices=[nearest(self.bank, -1, 1)])
        with pytest.raises(FacebankError, match="radii must be 3 positive numbers"):
            Zone("cornerL", radii=(1, 0, 1))
        with pytest.raises(FacebankError, match="unknown falloff"):
            Zone("cornerL", radii=(1, 1, 1), falloff="cubic")


# -------------------------------------------------------------------------------------- sub-banks
class TestSubBanks:
    def setup_method(self):
        self.bank = grid_bank()
        n = self.bank.neutral
        self.top = np.nonzero(n[:, 1] > 0.1)[0]
        self.bottom = np.nonzero(n[:, 1] < -0.1)[0]
        mk = {"browL": (0.5, 0.7), "browR": (-0.5, 0.7), "lidL": (0.45, 0.35), "foreM": (0, 0.5),
              "cornerL": (0.5, -0.4), "cornerR": (-0.5, -0.4), "lip": (0, -0.5), "chin": (0, -0.8)}
        self.binding = Binding.from_vertices([nearest(self.bank, *p) for p in mk.values()], names=list(mk))
        self.regions = [
            Region("upper", markers=("browL", "browR", "lidL", "foreM"),
                   expressions=("brow_L", "brow_R", "blink_L"), vertices=self.top, border=0.3),
            Region("lower", markers=("cornerL", "cornerR", "lip", "chin"),
                   expressions=("pucker", "jawOpen", "smile_L", "smile_R"), vertices=self.bottom, border=0.3),
        ]

    def test_blend_weights_sum_to_one(self):
        b = blend_weights(self.bank.neutral, self.regions)
        assert b.shape == (2, self.bank.n_vertices) and (b >= 0).all()
        np.testing.assert_allclose(b.sum(axis=0), 1.0, atol=1e-12)
        # overlap across the border, pure inside each region
        assert np.all(b[0, self.top[self.bank.neutral[self.top, 1] > 0.5]] == 1)
        assert ((b[0] > 0) & (b[1] > 0)).any()

    def test_uncovered_vertices_follow_the_nearest_region(self):
        regions = [Region("a", ("browL",), ("brow_L",), vertices=np.arange(5), border=0.0),
                   Region("b", ("chin",), ("jawOpen",), vertices=np.arange(200, 205), border=0.0)]
        b = blend_weights(self.bank.neutral, regions)
        np.testing.assert_allclose(b.sum(axis=0), 1.0)

    def test_a_face_driven_in_one_region_leaves_the_others_at_rest(self):
        sb = SubBanks.build(self.bank, self.binding, self.regions)
        assert sb.bank.names[:3] == ("upper.brow_L", "upper.brow_R", "upper.blink_L")
        truth = np.zeros(self.bank.n_expressions)
        truth[self.bank.index("brow_L")] = 0.7
        truth[self.bank.index("blink_L")] = 0.4
        e = self.binding.design(self.bank) @ truth
        e[12:] = 0.0  # the lower face does not move
        from facebank import Take
        from facebank.options import SolveOptions
        from facebank.pipeline import FramePipeline

        pipe = FramePipeline(self.bank, self.binding, regions=sb)  # each region solved on its own
        p0 = self.binding.points(self.bank.neutral)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fr = pipe.stream(neutral=p0).step(p0 + e.reshape(-1, 3), 0.0)
        assert fr.status == 0
        w = fr.solve_weights
        np.testing.assert_allclose(sb.region_weights_of(w, "lower"), 0.0, atol=1e-9)
        np.testing.assert_allclose(sb.region_weights_of(w, "upper"), [0.7, 0.0, 0.4], atol=1e-6)
        pos = sb.bank.neutral + np.tensordot(w, sb.bank.deltas, axes=1)
        only_lower = sb.blend[1] == 1.0
        assert only_lower.any()
        np.testing.assert_array_equal(pos[only_lower], self.bank.neutral[only_lower])
        # the take path agrees with the frame path, and keeps every frame's status
        take = Take(names=self.binding.names, positions=np.stack([p0 + e.reshape(-1, 3), p0]), rate=30, units="cm")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = pipe.take(take, SolveOptions(neutral=1))
        assert res.solve.status.tolist() == [0, 0]
        np.testing.assert_allclose(res.weights[0], w, atol=1e-5)  # float32 take samples
        np.testing.assert_allclose(res.weights[1], 0, atol=1e-12)

    def test_errors(self):
        with pytest.raises(FacebankError, match="unknown marker 'nose'"):
            SubBanks.build(self.bank, self.binding, [Region("x", ("nose",), ("pucker",), vertices=self.top)])
        with pytest.raises(FacebankError, match="unknown expression 'pout'"):
            SubBanks.build(self.bank, self.binding, [Region("x", ("lip",), ("pout",), vertices=self.top)])
        with pytest.raises(FacebankError, match="appears twice"):
            SubBanks.build(self.bank, self.binding, [self.regions[0], self.regions[0]])


# ------------------------------------------------------------------------------------ accessories
def test_kabsch_recovers_a_rigid_motion():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    p = rng.normal(size=(6, 3))
    rs = Rotation.random(4, random_state=4).as_matrix()
    ts = rng.normal(size=(4, 3))
    q = np.einsum("tij,aj->tai", rs, p) + ts[:, None]
    r, t = kabsch(p, q)
    np.testing.assert_allclose(r, rs, atol=1e-12)
    np.testing.assert_allclose(t, ts, atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1)


def test_rigid_item_follows_its_anchors():
    from scipy.spatial.transform import Rotation

    bank = grid_bank()
    anchors = np.array([nearest(bank, 0.3, 0.3), nearest(bank, 0.6, 0.3), nearest(bank, 0.45, 0.6)])
    rot = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    # an expression that moves the anchors rigidly: rotation about their centroid and a lift
    c = bank.neutral[anchors].mean(axis=0)
    moved = (bank.neutral - c) @ rot.T + c + [0, 0.1, 0]
    deltas = np.concatenate([bank.deltas, (moved - bank.neutral)[None]])
    bank2 = bank.with_expressions(bank.names + ("turn",), deltas)
    item = RigidItem("eyeL", anchors=anchors, rest=bank.neutral[anchors] + [0, 0, -0.2])
    w = np.zeros(bank2.n_expressions)
    w[-1] = 1.0
    m = item.transform(bank2, w)
    np.testing.assert_allclose(m[:3, :3], rot, atol=1e-6)
    np.testing.assert_allclose(item.positions(m), (item.rest - c) @ rot.T + c + [0, 0.1, 0], atol=1e-5)
    np.testing.assert_allclose(item.transform(bank2, np.zeros(bank2.n_expressions)), np.eye(4), atol=1e-12)


def _teeth(names=("smile", "open", "clench")) -> Bank:
    b = grid_bank(5)
    return b.with_expressions(names, np.ones((len(names), 25, 3)) * 0.01)


def test_accessory_weights_follow_the_graph():
    face = ("mouthSmile_L", "mouthPucker_R", "jawOpen", "mouthClose")
    teeth = AccessoryBank("teeth", _teeth(), drivers=(
        Driver("smile", (("mouthSmile_L", 1.0), ("mouthPucker_R", 1.0))),
        Driver("open", (("jawOpen", 1.0), ("mouthClose", -0.5))),
    ))
    tongue = AccessoryBank("tongue", _teeth(("up", "out")), drivers=(
        Driver("up", (("teeth.open", 0.5),)),
    ))
    graph = DriverGraph(face, [tongue, teeth])  # order in the list does not matter
    w = np.array([[0.3, 0.4, 0.8, 0.2], [0.9, 0.6, 0.1, 0.9]])
    out = graph.evaluate(w)
    np.testing.assert_allclose(out["teeth"][:, 0], [0.7, 1.0])  # clip(0.9 + 0.6) = 1
    np.testing.assert_allclose(out["teeth"][:, 1], [0.7, 0.0])  # clip(0.1 - 0.45) = 0
    np.testing.assert_allclose(out["teeth"][:, 2], 0.0)  # undriven: rest
    np.testing.assert_allclose(out["tongue"][:, 0], [0.35, 0.0])
    assert graph.names == ("tongue.up", "tongue.out", "teeth.smile", "teeth.open", "teeth.clench")


def test_accessory_graph_errors():
    face = ("smile", "jawOpen")
    bad = AccessoryBank("teeth", _teeth(), drivers=(
        Driver("open", (("jawOpen", 1.0),)), Driver("clench", (("jawOpen", 1.0),)),
        Driver("smile", (("smlie", 1.0),))))
    with pytest.raises(FacebankError, match=r'accessories.teeth.drivers\[2\]: unknown expression "smlie" '
                                            r'\(did you mean "smile"\?\)'):
        DriverGraph(face, [bad])
    cyc = AccessoryBank("teeth", _teeth(), drivers=(
        Driver("open", (("teeth.smile", 1.0),)), Driver("smile", (("teeth.clench", 1.0),)),
        Driver("clench", (("teeth.open", 1.0),))))
    with pytest.raises(FacebankError,
                       match="drivers form a cycle: teeth.open <- teeth.smile <- teeth.clench <- teeth.open"):
        DriverGraph(face, [cyc])
    with pytest.raises(FacebankError, match='unknown target "opn"'):
        DriverGraph(face, [AccessoryBank("teeth", _teeth(), drivers=(Driver("opn", (("smile", 1.0),)),))])


# ---------------------------------------------------------------------------------------- eyelids
class TestEyelid:
    def lid(self, shapes=((0.0, "blink_L"), (1.0, None))):
        return Eyelid("left", "lidTop", "lidBottom", closed=0.1, open=1.1,
                      shapes=tuple(EyelidShape(a, e) for a, e in shapes))

    def test_factor_zero_and_one_give_the_ends(self):
        lid = self.lid(((0.0, "blink_L"), (0.5, "blinkHalf_L"), (1.0, "wide_L")))
        closed = lid.weights(np.array(0.0))
        opened = lid.weights(np.array(1.0))
        assert {k: float(v) for k, v in closed.items()} == {"blink_L": 1.0, "blinkHalf_L": 0.0, "wide_L": 0.0}
        assert {k: float(v) for k, v in opened.items()} == {"blink_L": 0.0, "blinkHalf_L": 0.0, "wide_L": 1.0}
        mid = lid.weights(np.array(0.25))
        assert float(mid["blink_L"]) == pytest.approx(0.5) and float(mid["blinkHalf_L"]) == pytest.approx(0.5)

    def test_opening_from_the_lid_distance(self):
        lid = self.lid()
        top = np.array([[0, 1.1, 0], [0, 0.6, 0], [0, 0.0, 0], [0, 5, 0]])
        bottom = np.zeros((4, 3))
        np.testing.assert_allclose(lid.factor(top, bottom), [1.0, 0.5, 0.0, 1.0])
        np.testing.assert_allclose(lid.weights(lid.factor(top, bottom))["blink_L"], [0.0, 0.5, 1.0, 0.0])

    def test_inbetween_weights_partition_unity(self):
        keys = np.array([0, 0.3, 0.7, 1.0])
        o = np.linspace(0, 1, 41)
        w = inbetween_weights(o, keys)
        np.testing.assert_allclose(w.sum(axis=1), 1.0)
        np.testing.assert_allclose(w @ keys, o)  # linear precision

    def test_errors(self):
        with pytest.raises(FacebankError, match="expected 2 to 5 shapes"):
            self.lid(((0.0, "a"),))
        with pytest.raises(FacebankError, match="must rise strictly from 0 to 1"):
            self.lid(((0.0, "a"), (0.6, "b"), (0.6, "c"), (1.0, None)))
        with pytest.raises(FacebankError, match="closed < open"):
            Eyelid("left", "a", "b", closed=1.0, open=0.5, shapes=(EyelidShape(0.0, "x"), EyelidShape(1.0)))


def test_rig_overrides_blinks_and_drives_accessories():
    bank = grid_bank()
    lid_top, lid_bot = nearest(bank, 0.45, 0.45), nearest(bank, 0.45, 0.25)
    binding = Binding.from_vertices([lid_top, lid_bot, nearest(bank, 0, -0.5)], names=["top", "bottom", "lip"])
    lid = Eyelid("left", "top", "bottom", closed=0.0, open=0.2,
                 shapes=(EyelidShape(0.0, "blink_L"), EyelidShape(0.5, "blinkHalf_L"), EyelidShape(1.0)))
    teeth = AccessoryBank("teeth", _teeth(), drivers=(Driver("open", (("jawOpen", 2.0),)),))
    anchors = np.array([nearest(bank, 0.3, 0.3), nearest(bank, 0.6, 0.3), nearest(bank, 0.45, 0.6)])
    item = RigidItem("eyeL", anchors=anchors, rest=bank.neutral[anchors].astype(np.float64), vertices=anchors)
    solve_names = tuple(n for n in bank.names if n != "blinkHalf_L")
    rig = Rig(bank, binding, solve_names=solve_names, accessories=[teeth], rigid=[item], eyelids=[lid])
    w = np.zeros((3, len(solve_names)))
    w[:, solve_names.index("blink_L")] = 0.33  # what the solve said
    w[:, solve_names.index("jawOpen")] = [0.1, 0.3, 0.6]
    p_top, p_bot = bank.neutral[lid_top].astype(np.float64), bank.neutral[lid_bot].astype(np.float64)
    e = np.zeros((3, 3, 3))
    e[0, 0] = p_bot + [0, 0.2, 0] - p_top  # lid distance 0.2: open
    e[1, 0] = p_bot + [0, 0.1, 0] - p_top  # 0.1: half
    e[2] = np.nan          # lost: keep the solve
    out = rig.evaluate(w, e)
    ib, ih = bank.index("blink_L"), bank.index("blinkHalf_L")
    np.testing.assert_allclose(out.openings["left"][:2], [1.0, 0.5])
    np.testing.assert_allclose(out.face[:, ib], [0.0, 0.0, 0.33], atol=1e-12)
    np.testing.assert_allclose(out.face[:2, ih], [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(out.accessories["teeth"][:, 1], [0.2, 0.6, 1.0], atol=1e-12)
    assert out.transforms["eyeL"].shape == (3, 4, 4)
    pos = rig.face_positions(out)
    assert pos.shape == (3, bank.n_vertices, 3)
    assert rig.accessory_positions(out, "teeth").shape == (3, 25, 3)
    with pytest.raises(FacebankError, match="marker 'lidTop' is not in the map"):
        Rig(bank, binding, eyelids=[Eyelid("left", "lidTop", "bottom", 0.0, 1.0,
                                           (EyelidShape(0.0, "blink_L"), EyelidShape(1.0)))])


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2 ** 32 - 1))
def test_property_blend_weights_partition_unity(seed):
    rng = np.random.default_rng(seed)
    neutral = rng.uniform(-1, 1, (120, 3))
    regions = [Region(f"r{g}", ("m",), ("e",), vertices=rng.choice(120, rng.integers(1, 30), replace=False),
                      border=float(rng.uniform(0, 0.8))) for g in range(rng.integers(1, 5))]
    b = blend_weights(neutral, regions)
    assert (b >= 0).all()
    np.testing.assert_allclose(b.sum(axis=0), 1.0, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2 ** 32 - 1))
def test_property_accessory_weights_stay_in_bounds(seed):
    rng = np.random.default_rng(seed)
    face = tuple(f"f{i}" for i in range(5))
    acc = _teeth().with_bounds(lo=[-0.5, 0.0, 0.2], hi=[0.5, 1.0, 0.9], rest=[0.0, 0.0, 0.2])
    drivers = tuple(Driver(t, tuple((f, float(rng.normal(0, 2))) for f in rng.choice(face, 2, replace=False)))
                    for t in ("smile", "open"))
    out = DriverGraph(face, [AccessoryBank("teeth", acc, drivers)]).evaluate(rng.uniform(-1, 2, (20, 5)))["teeth"]
    assert (out >= acc.lo).all() and (out <= acc.hi).all()
    np.testing.assert_array_equal(out[:, 2], 0.2)  # undriven: rest
