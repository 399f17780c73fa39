"""Character files (facebank.character): loading, the banks they make, the rig, and bad files."""

from __future__ import annotations

import textwrap
import warnings

import numpy as np
import pytest

from facebank import Bank, FacebankError
from facebank.character import load_character
from facebank.cli import main
from facebank.formats.obj import write_obj

NAMES = ("pucker", "jawOpen", "smile_L", "smile_R", "brow_L", "brow_R", "blink_L", "blinkHalf_L", "extra")
CENTRES = {"pucker": (0, -0.5), "jawOpen": (0, -0.8), "smile_L": (0.5, -0.4), "smile_R": (-0.5, -0.4),
           "brow_L": (0.5, 0.7), "brow_R": (-0.5, 0.7), "blink_L": (0.45, 0.35), "blinkHalf_L": (0.45, 0.35),
           "extra": (0.0, 0.0)}


def grid_bank(n: int = 15) -> Bank:
    xs = np.linspace(-1, 1, n)
    x, y = np.meshgrid(xs, xs)
    z = 1 - 0.3 * (x ** 2 + y ** 2) + 0.15 * y ** 3
    neutral = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    quads = [(r * n + c, r * n + c + 1, (r + 1) * n + c + 1, (r + 1) * n + c)
             for r in range(n - 1) for c in range(n - 1)]
    deltas = []
    for nm in NAMES:
        cx, cy = CENTRES[nm]
        g = np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / 0.08).ravel() * (0.5 if nm == "blinkHalf_L" else 1.0)
        d = {"pucker": (0, 0, 0.4), "jawOpen": (0, -0.5, 0)}.get(nm, (0.0, -0.2, 0.3))
        deltas.append(g[:, None] * np.array(d))
    return Bank(names=NAMES, neutral=neutral, deltas=np.array(deltas), face_sizes=np.full(len(quads), 4),
                face_vertices=np.array(quads).ravel(), source="grid")


def nearest(bank: Bank, x: float, y: float) -> int:
    return int(np.argmin(np.linalg.norm(bank.neutral[:, :2] - [x, y], axis=1)))


@pytest.fixture(scope="module")
def bank_dir(tmp_path_factory):
    """A small OBJ bank on disk, as a user would have it, plus a teeth bank."""
    root = tmp_path_factory.mktemp("char")
    bank = grid_bank()
    folder = root / "face"
    folder.mkdir()
    write_obj(folder / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, n in enumerate(bank.names):
        write_obj(folder / f"{n}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    teeth = root / "teeth"
    teeth.mkdir()
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    fs, fv = np.array([3, 3]), np.array([0, 1, 2, 0, 2, 3])
    write_obj(teeth / "teeth_neutral.obj", tri, fs, fv)
    for name, off in (("open", [0, -0.1, 0]), ("smile", [0.05, 0, 0]), ("clench", [0, 0.01, 0])):
        write_obj(teeth / f"{name}.obj", tri + off, fs, fv)
    write_obj(root / "glasses.obj", tri + [0, 0.5, 1.2], fs, fv)
    return root, bank


def marker_tables(bank: Bank) -> str:
    mk = {"browL": (0.5, 0.7), "browR": (-0.5, 0.7), "lidTop": (0.45, 0.5), "lidBot": (0.45, 0.2),
          "foreM": (0, 0.5), "cornerL": (0.5, -0.4), "cornerR": (-0.5, -0.4), "lip": (0, -0.5),
          "chin": (0, -0.8), "mid": (0, 0)}
    return "\n".join(f"[markers.{k}]\nvertex = {nearest(bank, *p)}\n" for k, p in mk.items())


FULL = """
name = "grid"
units = "cm"

[bank]
source = "face"
leave_out = ["extra"]

[bounds]
jawOpen = {{ hi = 0.8 }}
pucker = {{ hi = 0.9 }}
pucker_R = {{ rest = 0.1 }}

[split]
expressions = ["pucker"]
unsplittable = ["jawOpen"]
width = 0.3

[solve]
dims = 3
smoothness = 0.1

[filter]
lowpass_hz = 8.0
causal = "one-euro"
min_cutoff = 1.5
beta = 0.01

[stabilise]
markers = ["Head1", "Head2", "Head3"]

[virtual]
per_zone = 2
[[virtual.zones]]
marker = "cornerL"
radii = [0.3, 0.3, 0.5]
rotate = [0, 0, 15]
weight = 0.3

[eyelids.left]
top = "lidTop"
bottom = "lidBot"
shapes = [{{ at = 0.0, expression = "blink_L" }}, {{ at = 0.5, expression = "blinkHalf_L" }}, {{ at = 1.0 }}]

[accessories.teeth]
kind = "bank"
source = "teeth"
neutral = "teeth_neutral"
[[accessories.teeth.drivers]]
target = "open"
sources = {{ jawOpen = 1.0 }}
[[accessories.teeth.drivers]]
target = "smile"
sources = {{ smile_L = 0.5, smile_R = 0.5, pucker_R = 1.0 }}

[accessories.eyeL]
kind = "rigid"
anchors = [{a0}, {a1}, {a2}]
ranges = [[0, 3]]

[accessories.glasses]
kind = "rigid"
anchors = [{a0}, {a1}, {a2}]
mesh = "glasses.obj"

{markers}
"""


def write(root, text: str, name: str = "c.toml"):
    p = root / name
    p.write_text(textwrap.dedent(text))
    return p


def full_text(bank: Bank) -> str:
    return FULL.format(a0=nearest(bank, 0.3, 0.3), a1=nearest(bank, 0.6, 0.3), a2=nearest(bank, 0.45, 0.6),
                       markers=marker_tables(bank))


def test_a_full_character(bank_dir):
    root, bank = bank_dir
    ch = load_character(write(root, full_text(bank)))
    assert ch.name == "grid" and ch.bank.n_expressions == len(NAMES)
    cb = ch.character_bank()
    expected = []
    for n in ch.bank.names:  # the loader's order, with "extra" left out and "pucker" split in place
        expected += ["pucker_L", "pucker_R"] if n == "pucker" else [] if n == "extra" else [n]
    assert cb.names == tuple(expected)
    assert ch.solve_bank().names == tuple(n for n in cb.names if n != "blinkHalf_L")
    assert cb.hi[cb.index("jawOpen")] == 0.8
    il, ir = cb.index("pucker_L"), cb.index("pucker_R")
    assert cb.hi[[il, ir]].tolist() == [0.9, 0.9]  # a bound on the split expression covers both halves
    assert cb.rest[[il, ir]].tolist() == [0.0, 0.1]
    np.testing.assert_array_equal(cb.deltas[il] + cb.deltas[ir], ch.bank.deltas[ch.bank.index("pucker")])
    assert ch.filter.lowpass_hz == 8.0 and ch.filter.causal == "one-euro"
    assert ch.filter.options() == {"min_cutoff": 1.5, "beta": 0.01}
    assert ch.solve.smoothness == 0.1 and ch.stabilise == ("Head1", "Head2", "Head3")
    assert ch.stabilise == ("Head1", "Head2", "Head3")  # the pipeline reads it
    vm = ch.virtual_markers()
    assert vm.n_virtual == 2
    sb = ch.solve_binding()
    assert sb.n_markers == 12 and sb.names[-2:] == vm.names
    # eyelid calibration from the bank: open = neutral lid distance, closed = in blink_L
    lid = ch.eyelids[0]
    assert lid.open > lid.closed
    # the whole chain: synthetic markers -> solve -> rig
    truth = np.zeros(ch.solve_bank().n_expressions)
    names = ch.solve_bank().names
    truth[names.index("pucker_R")] = 0.6
    truth[names.index("jawOpen")] = 0.5
    real = ch.binding()
    e_real = (real.design(ch.solve_bank()) @ truth).reshape(-1, 3)
    e = ch.virtual_markers().augment(e_real)
    assert e.shape == (12, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = ch.solver().solve(e.ravel())
    rig = ch.rig()
    out = rig.evaluate(res.weights, e_real)
    assert out.face.shape == (cb.n_expressions,)
    teeth = ch.accessories[0].bank
    assert out.accessories["teeth"][teeth.index("open")] == pytest.approx(min(1.0, out.face[cb.index("jawOpen")]))
    assert out.face[cb.index("jawOpen")] == pytest.approx(0.5, abs=0.05)
    assert "eyeL" in out.transforms and "left" in out.openings
    assert rig.accessory_positions(out, "glasses").shape == (4, 3)
    assert ch.rigid[1].faces.shape == (2, 3)


def test_map_file_and_subbanks(bank_dir):
    root, bank = bank_dir
    (root / "map.toml").write_text('units = "cm"\n' + marker_tables(bank))
    np.savetxt(root / "paint.txt", (bank.neutral[:, 1] < 0).astype(float))
    p = write(root, """
        map = "map.toml"
        [bank]
        source = "face"
        [subbanks.upper]
        markers = ["browL", "browR", "lidTop", "lidBot", "foreM"]
        expressions = ["brow_L", "brow_R", "blink_L"]
        spheres = [{ centre = [0, 0.6, 1], radius = 0.6 }]
        border = 0.3
        [subbanks.lower]
        markers = ["cornerL", "cornerR", "lip", "chin", "mid"]
        expressions = ["pucker", "jawOpen", "smile_L", "smile_R"]
        paint = "paint.txt"
        [accessories.teeth]
        kind = "bank"
        source = "teeth"
        neutral = "teeth_neutral"
        [[accessories.teeth.drivers]]
        target = "open"
        sources = { "lower.jawOpen" = 1.0 }
        [[accessories.teeth.drivers]]
        target = "smile"
        sources = { smile_L = 1.0 }
    """, "sub.toml")
    ch = load_character(p)
    sb = ch.sub_banks()
    np.testing.assert_allclose(sb.blend.sum(axis=0), 1.0)
    rig = ch.rig()
    w = np.zeros(sb.bank.n_expressions)
    w[sb.bank.names.index("lower.jawOpen")] = 0.4
    w[sb.bank.names.index("lower.smile_L")] = 0.3
    out = rig.evaluate(w)
    teeth = ch.accessories[0].bank
    got = out.accessories["teeth"]
    assert got[teeth.index("open")] == pytest.approx(0.4) and got[teeth.index("smile")] == pytest.approx(0.3)
    assert got[teeth.index("clench")] == 0.0


def test_the_ict_character(ict_bank, ict_landmarks, tmp_path):
    lm = ict_landmarks["idx_to_landmark_verts"]
    markers = "\n".join(f"[markers.lm{i:02d}]\nvertex = {v}\n" for i, v in enumerate(lm))
    p = write(tmp_path, f"""
        [bank]
        source = "unused"
        neutral = "generic_neutral_mesh"
        leave_out = ["PupilDilate_L", "PupilDilate_R"]
        [split]
        expressions = ["mouthPucker"]
        unsplittable = ["jawOpen"]
        [eyelids.left]
        top = "lm43"
        bottom = "lm47"
        shapes = [{{ at = 0.0, expression = "eyeBlink_L" }}, {{ at = 1.0 }}]
        {markers}
    """)
    ch = load_character(p, bank=ict_bank)
    assert ch.solve_bank().n_expressions == 56
    diag = ch.diagnose()
    assert diag.rank == 56 and np.isfinite(diag.condition)


# ------------------------------------------------------------------------------------ bad files
BAD = [
    ("colour = 1\n[bank]\nsource='face'\n", r"c.toml: colour: unknown key"),
    ("[bank]\nsource='face'\n", r"c.toml: map: missing"),
    ("[markers.a]\nvertex=1\n", r"c.toml: bank: missing"),
    ("map = 'nope.toml'\n[bank]\nsource='face'\n", r"c.toml: map: .*nope.toml does not exist"),
    ("[bank]\nsource='nowhere'\n[markers.a]\nvertex=1\n", r"c.toml: bank.source: .*nowhere does not exist"),
    ("[bank]\nsource='face'\nleave_out=['jawOpn']\n[markers.a]\nvertex=1\n",
     r'c.toml: bank.leave_out\[0\]: unknown expression "jawOpn" \(did you mean "jawOpen"\?\)'),
    ("[bank]\nsource='face'\n[markers.a]\nvertex=100000\n", r"markers.a: vertex 100000 is out of range"),
    ("[bank]\nsource='face'\n[split]\nexpressions=['jawOpen']\nunsplittable=['jawOpen']\n[markers.a]\nvertex=1\n",
     r'c.toml: split.expressions\[0\]: "jawOpen" is marked unsplittable'),
    ("[bank]\nsource='face'\n[split]\nexpressions=['smile']\n[markers.a]\nvertex=1\n",
     r'split.expressions\[0\]: unknown expression "smile" \(did you mean "smile_[LR]"\?\)'),
    ("[bank]\nsource='face'\n[bounds]\njawOpen={lo=1, hi=0}\n[markers.a]\nvertex=1\n",
     r"c.toml: bounds.jawOpen: lo 1.0 > hi 0.0"),
    ("[bank]\nsource='face'\n[bounds]\njawOpen={max=1}\n[markers.a]\nvertex=1\n",
     r"c.toml: bounds.jawOpen.max: unknown key"),
    ("[bank]\nsource='face'\n[filter]\ncausal='one-euro'\naccel_std=3\n[markers.a]\nvertex=1\n",
     r"c.toml: filter.accel_std: is not a parameter of causal = 'one-euro'"),
    ("[bank]\nsource='face'\n[filter]\ncausal='butterworth'\n[markers.a]\nvertex=1\n",
     r"c.toml: filter.causal: expected one of 'one-euro', 'kalman', 'none'"),
    ("[bank]\nsource='face'\n[filter]\nlowpass_hz=-3\n[markers.a]\nvertex=1\n",
     r"c.toml: filter.lowpass_hz: expected a number > 0, got -3"),
    ("[bank]\nsource='face'\n[solve]\ndims=4\n[markers.a]\nvertex=1\n", r"c.toml: solve.dims: expected 2 or 3"),
    ("[bank]\nsource='face'\n[virtual]\nzones=[{marker='a', radii=[1,1,1]}]\n[markers.a]\nvertex=1\n",
     r"c.toml: virtual: give vertices = \[...\] or per_zone = n"),
    ("[bank]\nsource='face'\n[virtual]\nper_zone=1\nzones=[{marker='aa', radii=[1,1,1]}]\n[markers.a]\nvertex=1\n",
     r'c.toml: virtual.zones\[0\].marker: unknown marker "aa"'),
    ("[bank]\nsource='face'\n[eyelids.left]\ntop='a'\nbottom='b'\nshapes=[{at=0.0, expression='blink_L'}, {at=0.7}]\n"
     "[markers.a]\nvertex=1\n[markers.b]\nvertex=2\n",
     r"c.toml: eyelids.left.shapes: openings must rise strictly from 0 to 1, got \[0.0, 0.7\]"),
    ("[bank]\nsource='face'\n[eyelids.left]\ntop='a'\nbottom='a'\nshapes=[{at=0.0}, {at=1.0}]\n[markers.a]\nvertex=1\n",
     r'c.toml: eyelids.left: top and bottom are the same marker "a"'),
    ("[bank]\nsource='face'\n[accessories.teeth]\nkind='bank'\nsource='teeth'\nneutral='teeth_neutral'\n"
     "[[accessories.teeth.drivers]]\ntarget='open'\nsources={jawOpen=1}\n"
     "[[accessories.teeth.drivers]]\ntarget='smile'\nsources={smile_L=1}\n"
     "[[accessories.teeth.drivers]]\ntarget='smile'\nsources={smile_R=1}\n[markers.a]\nvertex=1\n",
     r'c.toml: accessories.teeth.drivers\[2\].target: "smile" is already driven'),
    ("[bank]\nsource='face'\n[accessories.teeth]\nkind='bank'\nsource='teeth'\nneutral='teeth_neutral'\n"
     "[[accessories.teeth.drivers]]\ntarget='open'\nsources={jawOpen=1}\n"
     "[[accessories.teeth.drivers]]\ntarget='smile'\nsources={smile_L=1}\n"
     "[[accessories.teeth.drivers]]\ntarget='smile2'\nsources={smlie=1}\n[markers.a]\nvertex=1\n",
     r'c.toml: accessories.teeth.drivers\[2\].target: unknown expression "smile2" \(did you mean "smile"\?\)'),
    ("[bank]\nsource='face'\n[accessories.teeth]\nkind='bank'\nsource='teeth'\nneutral='teeth_neutral'\n"
     "[[accessories.teeth.drivers]]\ntarget='open'\nsources={'teeth.smile'=1}\n"
     "[[accessories.teeth.drivers]]\ntarget='smile'\nsources={'teeth.open'=1}\n[markers.a]\nvertex=1\n",
     r"c.toml: accessories: drivers form a cycle"),
    ("[bank]\nsource='face'\n[accessories.glasses]\nkind='rigid'\nanchors=[5, 5, 6]\nmesh='g.obj'\n"
     "[markers.a]\nvertex=1\n",
     r"c.toml: accessories.glasses.anchors: the anchors are collinear"),
    ("[bank]\nsource='face'\n[accessories.hat]\nkind='hat'\n[markers.a]\nvertex=1\n",
     r"c.toml: accessories.hat.kind: expected one of 'bank', 'rigid'"),
    ("[bank]\nsource='face'\n[subbanks.m]\nmarkers=['a']\nexpressions=['jawOpen']\n[markers.a]\nvertex=1\n",
     r"c.toml: subbanks.m: selects no vertex"),
    ("[bank]\nsource='face'\n[subbanks.m]\nmarkers=['z']\nexpressions=['jawOpen']\nvertices=[1]\n"
     "[markers.a]\nvertex=1\n",
     r'c.toml: subbanks.m.markers\[0\]: unknown marker "z"'),
    ("[bank\nsource='face'\n", r"c.toml: not valid TOML"),
]


@pytest.mark.parametrize("text, message", BAD, ids=[f"bad{i}" for i in range(len(BAD))])
def test_bad_character_files(bank_dir, text, message):
    root, _ = bank_dir
    with pytest.raises(FacebankError, match=message):
        load_character(write(root, text))


def test_unknown_driver_expression_names_the_key_path(bank_dir):
    root, _ = bank_dir
    text = ("[bank]\nsource='face'\n[accessories.teeth]\nkind='bank'\nsource='teeth'\nneutral='teeth_neutral'\n"
            "[[accessories.teeth.drivers]]\ntarget='open'\nsources={jawOpen=1}\n"
            "[[accessories.teeth.drivers]]\ntarget='smile'\nsources={smile_L=1}\n[markers.a]\nvertex=1\n")
    ok = load_character(write(root, text))
    assert ok.accessories[0].drivers[1].sources == (("smile_L", 1.0),)
    text = text.replace("sources={smile_L=1}", "sources={smile_L=1}\n[[accessories.teeth.drivers]]\n"
                        "target='clench'\nsources={smlie_L=1}")
    p = write(root, text)
    with pytest.raises(FacebankError, match=r'accessories.teeth.drivers\[2\]: unknown expression "smlie_L" '
                                            r'\(did you mean "smile_L"\?\)'):
        load_character(p)


# ------------------------------------------------------------------------------------------- CLI
def test_cli_check(bank_dir, capsys):
    root, bank = bank_dir
    p = write(root, full_text(bank), "cli.toml")
    report = root / "out" / "report.txt"
    assert main(["check", str(p), "-o", str(report)]) == 0
    out = capsys.readouterr().out
    assert "character 'grid'" in out and "rank" in out and f"wrote the report to {report}" in out
    assert report.read_text().startswith("character 'grid'")
    bad = write(root, "[bank]\nsource='face'\nleave_out=['jawOpn']\n[markers.a]\nvertex=1\n", "bad.toml")
    assert main(["check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert 'bank.leave_out[0]: unknown expression "jawOpn"' in err and "Traceback" not in err


def test_pipeline_solves_and_rigs_offline_and_live_alike(bank_dir):
    """A character's pipeline: a take and the same frames streamed give the same face and accessories."""
    from facebank import Take
    from facebank.options import SolveOptions

    root, bank = bank_dir
    ch = load_character(write(root, full_text(bank), "anim.toml"))
    names = ch.solve_bank().names
    truth = np.zeros((4, len(names)))
    truth[:, names.index("jawOpen")] = [0.0, 0.2, 0.4, 0.6]
    truth[:, names.index("brow_L")] = 0.3
    real = ch.binding()
    p0 = real.points(ch.solve_bank().neutral)
    pos = p0[None] + (truth @ real.design(ch.solve_bank()).T).reshape(4, -1, 3)
    opts = SolveOptions(neutral=Take(names=real.names, positions=p0[None], rate=30, units="cm"), stabilise=())
    pipe = ch.pipeline(opts)
    take = Take(names=real.names, positions=pos, rate=30, units="cm")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = pipe.take(take)
        stream = pipe.stream(neutral=opts.neutral.positions[0])  # the same float32 samples as the take
        live = [stream.step(x, i / 30) for i, x in enumerate(take.positions)]
    face = ch.rig().bank
    assert res.weights.shape == (4, face.n_expressions) and res.names == face.names
    np.testing.assert_allclose(res.weights[:, face.index("jawOpen")], truth[:, names.index("jawOpen")], atol=0.05)
    np.testing.assert_allclose(np.stack([f.weights for f in live]), res.weights, atol=1e-9)
    teeth = ch.accessories[0].bank
    np.testing.assert_allclose(res.rig.accessories["teeth"][:, teeth.index("open")],
                               res.weights[:, face.index("jawOpen")], atol=1e-12)
    np.testing.assert_allclose(live[2].rig.accessories["teeth"], res.rig.accessories["teeth"][2], atol=1e-9)
    assert res.confidence.seen.tolist() == [1.0] * 4 and not res.confidence.held.any()
    with pytest.raises(FacebankError, match=r"a frame must have shape \(10, 3\)"):
        stream.step(np.zeros((9, 3)), 1.0)


def test_solve_cli_exports_the_accessories(bank_dir, tmp_path):
    """`facebank solve CHARACTER TAKE --glb`: the teeth bank's weights follow the face, in CSV and GLB."""
    import pygltflib

    from facebank import Take, read_weights_csv
    from facebank.cli import main
    from facebank.formats.trc import write_trc

    root, bank = bank_dir
    path = write(root, full_text(bank), "export.toml")
    ch = load_character(path)
    names = ch.solve_bank().names
    truth = np.zeros((6, len(names)))
    truth[:, names.index("jawOpen")] = np.linspace(0, 0.6, 6)
    real = ch.binding()
    p0 = real.points(ch.solve_bank().neutral)
    pos = p0[None] + (truth @ real.design(ch.solve_bank()).T).reshape(6, -1, 3)
    head = np.repeat(np.array([[[0.0, 0, 5], [3, 0, 5], [0, 3, 5]]]), 6, axis=0)  # the still head markers
    stable = ch.stabilise
    take = write_trc(tmp_path / "t.trc", Take(names=real.names + stable, positions=np.concatenate([pos, head], 1),
                                              rate=30, units=ch.marker_map.units))
    out = tmp_path / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["solve", str(path), str(take), "-o", str(out), "--glb", "--obj-frames", "5"]) == 0
    from facebank.formats.obj import read_obj

    teeth = read_obj(out / "obj" / "teeth_0005.obj").vertices
    rest = ch.accessories[0].bank.neutral
    assert not np.allclose(teeth, rest, atol=1e-4)  # the teeth opened with the jaw
    glasses = read_obj(out / "obj" / "glasses_0005.obj").vertices
    assert glasses.shape == (len(ch.rigid[1].rest), 3)
    assert read_obj(out / "obj" / "frame_0005.obj").vertices.shape == (ch.character_bank().n_vertices, 3)
    tnames, _, tw = read_weights_csv(out / "weights_teeth.csv")
    fnames, _, fw = read_weights_csv(out / "weights.csv")
    np.testing.assert_allclose(tw[:, tnames.index("open")], fw[:, fnames.index("jawOpen")], atol=1e-6)
    assert tw[-1, tnames.index("open")] > 0.5
    gltf = pygltflib.GLTF2().load(str(out / "character.glb"))
    assert [m.name for m in gltf.meshes] == ["face", "teeth", "glasses"]  # teeth morph, glasses rigid
    glasses = [i for i, nd in enumerate(gltf.nodes) if nd.name == "glasses"][0]
    paths = {(c.target.node, c.target.path) for c in gltf.animations[0].channels}
    assert (glasses, "rotation") in paths and (glasses, "translation") in paths
    import shutil

    from test_gltf import PACKAGE, errors, validate

    if PACKAGE.exists() and shutil.which("node"):  # the Khronos validator, where installed
        assert errors(validate(out / "character.glb")) == []
