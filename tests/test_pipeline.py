"""The one frame pipeline (issue 9): every face runs the same stages, no option is silently ignored.

Each test here failed before the pipeline existed (the bug it names), and passes through it now.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from facebank import Take
from facebank.errors import FacebankError
from facebank.options import Noise, SolveOptions, WeightFilter
from facebank.pipeline import FramePipeline


def _write_character(root: Path, demo, extra: str = "", name: str = "char.toml") -> Path:
    from facebank.formats.maptoml import write_map
    from facebank.formats.obj import write_obj

    bank = demo.bank
    folder = root / "bank"
    if not folder.exists():
        folder.mkdir(parents=True)
        write_obj(folder / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
        for i, n in enumerate(bank.names):
            write_obj(folder / f"{n}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
        write_map(root / "map.toml", demo.marker_map)
    path = root / name
    path.write_text(f'name = "{path.stem}"\nmap = "map.toml"\n[bank]\nsource = "bank"\n' + extra)
    return path


@pytest.fixture(scope="module")
def demo():
    from facebank.demo import build_demo

    return build_demo(frames=90, occlusion=0.02, head_motion=True)


@pytest.fixture(scope="module")
def scene(tmp_path_factory, demo):
    """The demo as files: a character with splits and head stabilisation, its take as TRC."""
    from facebank.formats.trc import write_trc

    root = tmp_path_factory.mktemp("pipe")
    char = _write_character(root, demo, '[split]\nexpressions = ["mouthPucker"]\n'
                                        '[stabilise]\nmarkers = ["Forehead_M", "Forehead_L", "Forehead_R", "Nose_Bridge"]\n')
    take = write_trc(root / "take.trc", demo.take)
    return root, char, take


def _weights(out: Path) -> np.ndarray:
    from facebank import read_weights_csv

    return read_weights_csv(out / "weights.csv")[2]


def test_character_solve_applies_every_option(scene, tmp_path):
    """`solve CHARACTER --temporal/--smooth/--method/--stabilise/--post/--noise` each change the result
    (before: the character path ignored them, byte-identical output, exit 0)."""
    from facebank.cli import main

    _, char, take = scene
    assert main(["solve", str(char), str(take), "-o", str(tmp_path / "plain")]) == 0
    plain = _weights(tmp_path / "plain")
    for i, flags in enumerate([["--temporal", "1,3"], ["--smooth", "2"], ["--stabilise", "none"],
                               ["--post", "gaussian:3"], ["--noise", "0.02,7"], ["--lowpass", "3"],
                               ["--neutral-frame", "5"]]):
        out = tmp_path / f"run{i}"
        assert main(["solve", str(char), str(take), "-o", str(out), *flags]) == 0, flags
        assert np.abs(_weights(out) - plain).max() > 1e-3, flags
    # the lsq path is the same optimum by another route: equal within its tolerance, and it is the path used
    assert main(["solve", str(char), str(take), "-o", str(tmp_path / "lsq"), "--method", "lsq"]) == 0
    np.testing.assert_allclose(_weights(tmp_path / "lsq"), plain, atol=2e-4)


def test_bad_options_are_refused_not_ignored(scene, tmp_path, capsys):
    from facebank.cli import main

    _, char, take = scene
    for flags, message in [(["--temporal", "a"], "--temporal: expected MU1 or MU1,MU2"),
                           (["--post", "median:3"], "--post: expected gaussian"),
                           (["--post", "savgol:4"], "window must be an odd integer"),
                           (["--noise", "x"], "--noise: expected STD"),
                           (["--map", "m.toml"], "--map: m.toml: no such map file"),
                           (["--units", "mm"], "--units: only a CSV take may lack units"),
                           (["--stabilise", "Forehead_M,Nope,Chin"], "stable markers ['Nope'] are not in the take")]:
        assert main(["solve", str(char), str(take), "-o", str(tmp_path / "x"), *flags]) == 2, flags
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (flags, err)
    assert not (tmp_path / "x").exists()  # nothing half-written
    with pytest.raises(FacebankError, match="unknown option 'lowpas'"):
        SolveOptions().override(lowpas=3)
    with pytest.raises(FacebankError, match="temporal must be"):
        SolveOptions(temporal=(1.0,))


def test_a_character_take_is_solved_once_and_keeps_its_status(scene, demo, monkeypatch):
    """Before: retarget_character solved twice, reported the first solve's status, exported the second's."""
    from facebank.character import load_character
    from facebank.solve import Solver

    _, char, _ = scene
    ch = load_character(char)
    calls = []
    real = Solver.solve_take
    monkeypatch.setattr(Solver, "solve_take", lambda self, E, **kw: calls.append(len(E)) or real(self, E, **kw))
    pipe = FramePipeline.from_character(ch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = pipe.take(demo.take, ch.options().override(lowpass_hz=None) if False else pipe.options)
    assert calls == [demo.take.n_frames]
    assert res.solve.status.shape == (demo.take.n_frames,) and res.solve.weights.shape[1] == len(res.solve_names)
    # the exported face weights are the reported solve's, through the rig
    e3 = res.displacements
    np.testing.assert_allclose(ch.rig().evaluate(res.solve.weights, e3).face, res.weights, atol=1e-12)
    assert res.names == ch.rig().bank.names and "mouthPucker_L" in res.names


def test_subbank_character_keeps_the_status_and_the_stream_never_rebinds(tmp_path, demo, monkeypatch):
    """Before: SubBanks.solve_take dropped the status; the live server re-bound the map every frame."""
    from facebank.binding import Binding, MarkerMap
    from facebank.character import load_character

    upper = [n for n in demo.marker_map.names if n.startswith(("Brow", "Eyelid", "Forehead", "Temple", "Eye_"))]
    lower = [n for n in demo.marker_map.names if n not in upper]
    brows = [n for n in demo.bank.names if n.startswith(("brow", "eye"))]
    mouth = [n for n in demo.bank.names if n not in brows]
    char = _write_character(tmp_path, demo, f"""
[subbanks.upper]
markers = {upper!r}
expressions = {brows!r}
spheres = [{{ centre = [0, 4, 8], radius = 6 }}]
[subbanks.lower]
markers = {lower!r}
expressions = {mouth!r}
spheres = [{{ centre = [0, -4, 8], radius = 7 }}]
""".replace("'", '"'))
    ch = load_character(char)
    pipe = ch.pipeline()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = pipe.take(demo.take)
    assert res.solve.status.shape == (demo.take.n_frames,) and (res.solve.status == 0).all()
    assert res.weights.shape == (demo.take.n_frames, ch.sub_banks().bank.n_expressions)
    assert res.names[0].startswith("upper.")
    p0 = pipe.bound_points
    stream = pipe.stream(neutral=p0)

    def refuse(*a, **k):
        raise AssertionError("bound or designed again in the per-frame path")

    monkeypatch.setattr(MarkerMap, "bind", refuse)
    monkeypatch.setattr(Binding, "design", refuse)
    monkeypatch.setattr(Binding, "points", refuse)
    for i in range(3):
        fr = stream.step(p0, i / 60)
        assert fr.status == 0 and np.allclose(fr.weights, 0, atol=1e-9)


def test_a_take_that_barely_matches_the_map_is_an_error(scene, demo, tmp_path, capsys):
    """Before: `solve demo-character CheeksMoCap` ran "with 1 markers" and exited 0."""
    from facebank.cli import main
    from facebank.formats.trc import write_trc

    _, char, _ = scene
    one = demo.take.select(["Chin"])
    path = write_trc(tmp_path / "one.trc", Take(names=("Chin", "Other"), positions=np.concatenate(
        [one.positions, one.positions], axis=1), rate=one.rate, units=one.units))
    assert main(["solve", str(char), str(path), "-o", str(tmp_path / "o"), "--stabilise", "none"]) == 2
    err = capsys.readouterr().err
    assert "carries 1 of the map's 44 markers; missing: Forehead_M" in err and "--allow-partial" in err
    assert main(["solve", str(char), str(path), "-o", str(tmp_path / "o"), "--stabilise", "none",
                 "--allow-partial"]) == 0
    out = capsys.readouterr().out
    assert "43 map markers are not in the take" in out and "with 1 markers" in out


def test_export_of_a_character_keeps_split_shapes_accessories_and_head_motion(scene, tmp_path, capsys):
    """Before: `export W.csv --bank CHARACTER.toml` was refused, and a split character's re-export lost
    the split shapes and the head motion."""
    import pygltflib

    from facebank.cli import main
    from facebank.formats.weights import read_weights_csv, write_weights_csv

    _, char, take = scene
    solved = tmp_path / "solved"
    assert main(["solve", str(char), str(take), "-o", str(solved)]) == 0
    names, times, w = read_weights_csv(solved / "weights.csv")
    w[:, names.index("mouthPucker_L")] = 0.5  # an animator's edit
    edited = write_weights_csv(solved / "edited.csv", names, times, w)
    out = tmp_path / "re"
    assert main(["export", str(edited), "--bank", str(char), "-o", str(out), "--glb", "--csv"]) == 0
    text = capsys.readouterr().out
    assert "with the head motion" in text
    names2, _, w2 = read_weights_csv(out / "weights.csv")
    assert names2 == names and np.allclose(w2[:, names.index("mouthPucker_L")], 0.5)
    gltf = pygltflib.GLTF2().load(str(out / "face.glb"))
    assert "mouthPucker_R" in gltf.meshes[0].extras["targetNames"]
    paths = {c.target.path for a in gltf.animations for c in a.channels}
    assert {"weights", "translation", "rotation"} <= paths
    assert main(["report", str(edited), "--take", str(take), "--bank", str(char), "-o", str(tmp_path / "rep")]) == 0
    assert "residuals.png" in capsys.readouterr().out


def test_confidence_flags_lost_markers_and_an_empty_frame_holds_the_pose(demo):
    """The seed's missing-marker case: per-frame confidence, and no snap to rest when every marker is gone."""
    take = demo.take
    pos = take.positions.copy()
    pos[40:45] = np.nan  # every marker gone for 5 frames
    brow = [demo.marker_map.names.index(n) for n in demo.marker_map.names if n.startswith("Brow_L")]
    pos[60:70, brow] = np.nan
    t2 = take.with_positions(pos)
    pipe = FramePipeline.from_map(demo.bank, demo.marker_map)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        held = pipe.take(t2)
        rest = pipe.take(t2, SolveOptions(hold="rest"))
    c = held.confidence
    assert c.seen[42] == 0 and np.isnan(c.residual[42]) and c.held[42].all()
    np.testing.assert_array_equal(held.weights[42], held.weights[39])  # the last pose, not rest
    np.testing.assert_array_equal(rest.weights[42], demo.bank.rest)
    assert c.seen[65] == pytest.approx(1 - len(brow) / 44)
    assert "browOuterUp_L" in c.held_names(65) and "jawOpen" not in c.held_names(65)
    r = held.marker_residuals()  # (T, K), NaN where missing: the per-frame RMS is the confidence's residual
    np.testing.assert_allclose(c.residual[[10, 65]], np.sqrt(np.nanmean(r[[10, 65]] ** 2, axis=1)), rtol=1e-9)


def test_confidence_csv_and_the_live_stream_carry_it(scene, tmp_path):
    from facebank.cli import main

    _, char, take = scene
    assert main(["solve", str(char), str(take), "-o", str(tmp_path / "o")]) == 0
    lines = (tmp_path / "o" / "confidence.csv").read_text().splitlines()
    assert lines[0] == "frame,time,seen,residual_mm,held" and len(lines) == 91
    from facebank import load_character, read_take
    from facebank.take import unit_scale

    pipe = FramePipeline.from_character(load_character(char))
    res = pipe.take(read_take(take))
    col = np.array([float(r.split(",")[3]) for r in lines[1:]])  # the map is in cm, the column in mm
    np.testing.assert_allclose(col, res.confidence.residual * unit_scale(pipe.units, "mm"), rtol=1e-5)


def test_live_neutral_is_a_median_never_one_packet(demo):
    """One well-formed packet 50 cm off among the first frames does not become the neutral."""
    pipe = FramePipeline.from_map(demo.bank, demo.marker_map)
    stream = pipe.stream(neutral_frames=10)
    p0 = pipe.bound_points
    rng = np.random.default_rng(0)
    for i in range(10):
        x = p0 + rng.normal(0, 0.01, p0.shape)
        if i == 3:
            x = x + 50.0
        assert (stream.step(x, i / 60) is None) == (i < 9)
    np.testing.assert_allclose(stream.neutral, p0, atol=0.05)
    fr = stream.step(p0, 10 / 60)
    assert np.abs(fr.weights).max() < 0.05
    stream.request_neutral()
    assert stream.step(p0 + 1.0, 11 / 60) is None  # gathering again


def test_live_density_neutral_finds_the_rest_after_a_start_mid_expression(demo):
    """A stream whose first second is a smile: the median neutral is the smile (a relaxed face then reads as
    its opposite); with the "density" method the neutral is re-estimated from the frames seen so far and
    settles on the rest face the stream holds most, as the offline estimate does, and the smile is a smile."""
    from facebank.pipeline import DENSITY_REFINE

    bank, pipe = demo.bank, FramePipeline.from_map(demo.bank, demo.marker_map)
    j = bank.index("mouthSmile_L")
    p0 = pipe.bound_points
    smile = pipe.solve_binding.points(bank.neutral[None] + bank.deltas[j][None])[0]
    rng = np.random.default_rng(1)
    frames = [smile] * 40 + [p0] * 200 + [smile] * 20
    results = {}
    for mode in ("frame", "density"):
        stream = pipe.stream(options=SolveOptions(neutral_method=mode))
        out = [stream.step(x + rng.normal(0, 0.005, x.shape), i / 30) for i, x in enumerate(frames)]
        results[mode] = (stream.neutral.copy(), np.array([o.weights if o is not None else np.full(len(bank.names), np.nan)
                                                           for o in out]))
    n_frame, w_frame = results["frame"]
    n_dens, w_dens = results["density"]
    np.testing.assert_allclose(n_frame, smile, atol=0.02)          # the median of the first frames
    np.testing.assert_allclose(n_dens, p0, atol=0.05)              # re-estimated: the rest (the 3 mm kernel
    # leans toward the smile by a fraction of a millimetre, as offline)
    assert max(DENSITY_REFINE) > 240 and min(DENSITY_REFINE) <= 60
    # once the rest frames outnumber the smile's (from frame 99), the rest reads as rest and the smile as a
    # smile; with the median neutral, the rest reads as an anti-smile and the smile as nothing
    assert w_dens[-5:, j].mean() > 0.9 and np.nanmax(np.abs(w_dens[110:230])) < 0.15
    assert w_frame[-5:, j].mean() < 0.1 and np.nanmax(np.abs(w_frame[110:230])) > 0.4


def test_live_refuses_offline_only_options(demo):
    pipe = FramePipeline.from_map(demo.bank, demo.marker_map)
    for opts in (SolveOptions(temporal=(1.0, 0.0)), SolveOptions(weight_filter=WeightFilter()),
                 SolveOptions(noise=Noise())):
        with pytest.raises(FacebankError, match="need the whole take"):
            pipe.stream(options=opts)


def test_solve_line_counts_virtual_markers(tmp_path, demo, capsys):
    """Before: "with 34 markers" when virtual markers made it 50."""
    from facebank.cli import main
    from facebank.formats.trc import write_trc

    char = _write_character(tmp_path, demo, """
[virtual]
per_zone = 3
[[virtual.zones]]
marker = "Mouth_L"
radii = [1.5, 1.0, 1.0]
""")
    take = write_trc(tmp_path / "t.trc", demo.take)
    assert main(["solve", str(char), str(take), "-o", str(tmp_path / "o")]) == 0
    assert "with 44 markers (+3 virtual)" in capsys.readouterr().out


def test_first_compile_notice_follows_numba_cache_dir(tmp_path, monkeypatch, capsys):
    """Before: with NUMBA_CACHE_DIR set the notice printed on every run."""
    import facebank
    from facebank.cli._common import note_first_compile

    pkg = Path(facebank.__file__).resolve().parent
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    note_first_compile()
    assert "first run: compiling" in capsys.readouterr().out
    mirrored = tmp_path / pkg.relative_to(pkg.anchor)
    mirrored.mkdir(parents=True)
    (mirrored / "_bvls.frame-1.py311.nbi").write_bytes(b"")
    note_first_compile()
    assert capsys.readouterr().out == ""
    # a user cache folder not made yet (a fresh machine) is an empty cache, whatever the package's
    # __pycache__ holds (before: a dev checkout's old kernels there hid the notice)
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    monkeypatch.setenv("FACEBANK_CACHE", str(tmp_path / "fresh"))
    note_first_compile()
    assert "first run: compiling" in capsys.readouterr().out


def test_arkit_export_says_what_it_drops(tmp_path, capsys):
    from facebank.bank import Bank
    from facebank.export import export_take

    bank = Bank(names=("jawOpen", "cheekRaiser_L"), neutral=np.zeros((3, 3)), deltas=np.ones((2, 3, 3)),
                face_sizes=np.array([3]), face_vertices=np.array([0, 1, 2]))
    with pytest.warns(UserWarning, match="1 expressions have no ARKit name .*cheekRaiser_L"):
        export_take(tmp_path, bank, np.zeros((2, 2)), np.array([0.0, 0.1]), formats=["csv"], arkit=True)


def test_outputs_are_checked_first_and_never_half_written(scene, tmp_path, capsys, monkeypatch):
    """`-o` naming a file or an uncreatable folder is one clean error before any work; an error during the
    export leaves nothing behind (the outputs are staged and moved into place at the end)."""
    from facebank.cli import main

    _, char, take = scene
    f = tmp_path / "file"
    f.write_text("x")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    cases = [(["solve", str(char), str(take), "-o", str(f)], "exists and is not a folder"),
             (["export", str(take), "--bank", str(char), "-o", str(f)], "exists and is not a folder"),
             (["report", str(take), "-o", str(f)], "exists and is not a folder"),
             (["replay", str(take), "-o", str(tmp_path / "r"), "--formats", "csv,stl"], "--formats: unknown format 'stl'"),
             (["advise", str(char), "-k", "3", "-o", str(tmp_path)], "is a folder; expected a file name")]
    import os
    if os.geteuid() != 0:  # root may write anywhere
        cases.append((["solve", str(char), str(take), "-o", str(ro / "sub")], "cannot write into"))
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (argv, err)
    from facebank import export as export_mod

    def broken(*a, **k):
        raise FacebankError("disk full (simulated)")

    out = tmp_path / "staged"
    monkeypatch.setattr(export_mod, "write_confidence_csv", broken)
    assert main(["solve", str(char), str(take), "-o", str(out), "--glb"]) == 2
    assert "disk full" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob(".staged.partial-*"))


@pytest.mark.parametrize("method", ["frame", "density"])
def test_a_neutral_take_is_carried_into_the_take_head_frame(demo, method):
    """A separate rest take, recorded with the head elsewhere, gives the neutral in the solved take's own
    head frame, by either neutral method (the density method used to ignore the rest take, the frame method
    to use its raw coordinates)."""
    from scipy.spatial.transform import Rotation

    stable = ["Forehead_M", "Forehead_L", "Forehead_R", "Nose_Bridge"]
    take, pose = demo.take, demo.head_pose
    rest = take.positions[0].astype(np.float64)  # the demo's frame 0 is the neutral face, head pose identity
    moving = np.array([n not in stable for n in take.names])
    # the take to solve moves the head as the demo's frames 30.. do and holds every other marker 3 mm up
    # throughout: its own frames never show the rest
    held_up = rest + np.where(moving[:, None], [0.0, 3.0, 0.0], 0.0)
    pos = np.einsum("tij,kj->tki", pose[30:, :3, :3], held_up) + pose[30:, None, :3, 3]
    solved = Take(names=take.names, positions=pos, rate=take.rate, units=take.units)
    R = Rotation.from_euler("xyz", [4.0, 10.0, -3.0], degrees=True).as_matrix()
    rng = np.random.default_rng(3)
    held = rest @ R.T + [20.0, -5.0, 40.0] + rng.normal(0, 0.01, (20,) + rest.shape)
    rest_take = Take(names=take.names, positions=held, rate=take.rate, units=take.units, source="rest.trc")
    opts = SolveOptions(stabilise=stable, neutral=rest_take, neutral_method=method, lowpass_hz=None)
    prep = FramePipeline.from_map(demo.bank, demo.marker_map, options=opts).prepare(solved)
    want = rest @ pose[30, :3, :3].T + pose[30, :3, 3]  # the rest, in frame 30's head frame (mm)
    got = prep.neutral * 10.0  # the map's cm
    err = np.linalg.norm(got - want, axis=1)
    assert err.max() < 0.05, err.max()
    own = FramePipeline.from_map(demo.bank, demo.marker_map, options=opts.override(neutral=0)).prepare(solved)
    assert np.linalg.norm(own.neutral * 10.0 - want, axis=1)[moving].min() > 2.5  # what the take alone gives
    short = Take(names=take.names[1:], positions=held[:, 1:], rate=take.rate, units=take.units, source="rest.trc")
    with pytest.raises(FacebankError, match=r"rest\.trc: the neutral take lacks markers"):
        FramePipeline.from_map(demo.bank, demo.marker_map, options=opts.override(neutral=short)).prepare(solved)


def test_temporal_solve_takes_the_l1_prior_and_rigid_columns(demo):
    """--temporal with a character's L1 prior and rigid columns (it used to be refused): the whole-take
    optimum of the same terms plus the difference penalty, so its objective is below the per-frame
    weights' and its weights move less from frame to frame; without penalties it is the per-frame solve."""
    from facebank.temporal import temporal_objective

    base = SolveOptions(l1=0.02, rigid=True, lowpass_hz=None)
    pipe = FramePipeline.from_map(demo.bank, demo.marker_map, options=base)
    per = pipe.take(demo.take)
    flat = pipe.take(demo.take, base.override(temporal=(0.0, 0.0)))
    np.testing.assert_allclose(flat.weights, per.weights, atol=1e-8)
    smooth = pipe.take(demo.take, base.override(temporal=(3.0, 0.0)))
    stage = pipe._stage(base)
    s = stage.solvers[0]
    E = pipe.solve_rows(per.displacements)

    def objective(w, fit):
        nu = np.linalg.lstsq(stage._R[0], (fit - w @ s._A.T).T, rcond=None)[0].T  # R nu back from the fit
        return temporal_objective(s._A, E, w, row_weights=s._rw, first=3.0, l1=s.l1,
                                  rigid_points=stage._points[0], rigid=nu)

    def rigid_fit(res):
        return res.weights @ s._A.T + res.rigid_motion.reshape(len(E), -1)

    assert objective(smooth.weights, rigid_fit(smooth)) < objective(per.weights, rigid_fit(per))
    assert np.abs(np.diff(smooth.weights, axis=0)).mean() < 0.8 * np.abs(np.diff(per.weights, axis=0)).mean()


def test_live_stream_turns_a_given_head_rotation_into_the_head_pose(demo):
    """Markers that arrive with the head already removed (facebank track) and its rotation beside them:
    the frame's head pose is the rotation since the neutral (the chordal mean of the neutral's frames)."""
    from scipy.spatial.transform import Rotation

    pipe = FramePipeline.from_map(demo.bank, demo.marker_map, options=SolveOptions(stabilise=(), lowpass_hz=None))
    rest = demo.take.positions[0].astype(np.float64) / 10.0  # the map's cm
    rot = lambda *deg: Rotation.from_euler("xyz", deg, degrees=True).as_matrix()  # noqa: E731
    stream = pipe.stream(neutral_frames=3)
    for i, r in enumerate((rot(2, 0, 0), rot(-2, 0, 0))):
        assert stream.step(rest, i / 60, head=r) is None  # the neutral is being taken
    np.testing.assert_allclose(stream.step(rest, 2 / 60, head=rot(0, 0, 0)).head, np.eye(4), atol=1e-3)
    fr = stream.step(rest, 3 / 60, head=rot(0, 15, 0))
    np.testing.assert_allclose(fr.head[:3, :3], rot(0, 15, 0), atol=1e-3)  # the mean of +-2 deg and 0 is 0
    np.testing.assert_array_equal(fr.head[:3, 3], 0.0)
    assert stream.step(rest, 4 / 60).head is None  # a frame without one has none
    # a neutral given up front: the first rotation given is the rest
    given = pipe.stream(neutral=rest)
    assert np.allclose(given.step(rest, 0.0, head=rot(0, 0, 10)).head, np.eye(4))
    np.testing.assert_allclose(given.step(rest, 0.1, head=rot(0, 0, 30)).head[:3, :3], rot(0, 0, 20), atol=1e-9)
    # a stream that also stabilises on its stable markers composes the two: the rotation given, then the
    # motion its markers still show (here a 3 degree turn left in them)
    stab = pipe.stream(neutral=rest, options=SolveOptions(stabilise=("Forehead_M", "Forehead_L", "Forehead_R",
                                                                     "Nose_Bridge"), lowpass_hz=None))
    np.testing.assert_allclose(stab.step(rest, 0.0, head=rot(0, 40, 0)).head, np.eye(4), atol=1e-9)
    turned = rest @ rot(0, 0, 3).T
    np.testing.assert_allclose(stab.step(turned, 0.1, head=rot(0, 50, 0)).head[:3, :3], rot(0, 10, 0) @ rot(0, 0, 3),
                               atol=1e-6)
    with pytest.raises(FacebankError, match=r"a head rotation must have shape \(3, 3\)"):
        stream.step(rest, 5 / 60, head=np.eye(4))


def test_density_neutral_starts_from_the_registered_rest(demo):
    """A take that begins mid-gesture: the density neutral climbed from a named frame 0 stays in the gesture
    it starts in; on a registered map it starts from the performer's registered rest face (carried onto the take's head
    frame) and finds the rest. On the shared AnimFace takes cut in halves this took the residual from 1.87 to
    1.66 mm (Cheeks) and 1.70 to 1.11 mm (Eyebrows) (benchmarks/quality.py --halves)."""
    from scipy.spatial.transform import Rotation

    from facebank.register import register

    stable = ["Forehead_M", "Forehead_L", "Forehead_R", "Nose_Bridge"]
    rest = demo.take.positions[0].astype(np.float64)  # mm, the demo's neutral face
    names = demo.take.names
    pairs = {e.name: e.vertex for e in demo.marker_map.markers if e.vertex is not None}
    reg = register(demo.bank, names, rest, pairs, units="cm", marker_units="mm", stable=stable)
    mmap = reg.marker_map
    # another session: the head elsewhere, a gesture held for the first 40% of the take, then rest
    rng = np.random.default_rng(0)
    T = 200
    moving = np.array([n not in stable for n in names])
    d = rng.normal(0, 1, (len(names), 3))
    gesture = np.where(moving[:, None], 10.0 * d / np.linalg.norm(d, axis=1, keepdims=True), 0.0)  # 10 mm each
    pos = np.repeat(rest[None], T, axis=0) + rng.normal(0, 0.2, (T,) + rest.shape)
    pos[:80] += gesture
    R = Rotation.from_euler("xyz", [5.0, -12.0, 4.0], degrees=True).as_matrix()
    pos = pos @ R.T + [30.0, -10.0, 15.0]
    take = Take(names=names, positions=pos, rate=60.0, units="mm")
    opts = SolveOptions(neutral_method="density", lowpass_hz=None)
    prep = FramePipeline.from_map(demo.bank, mmap, options=opts).prepare(take)
    want = np.median(prep.take.positions[80:], axis=0)  # the rest as the stabilised take shows it, cm
    got = prep.neutral
    assert np.linalg.norm(got - want, axis=1).max() < 0.03  # within 0.3 mm
    from_frame0 = FramePipeline.from_map(demo.bank, mmap, options=opts.override(neutral=0)).prepare(take).neutral
    assert np.linalg.norm(from_frame0 - want, axis=1)[moving].min() > 0.4  # stuck in the gesture
    # without a registration the denser of the peaks climbed from frame 0 and from the densest sample:
    # the rest as well (a neutral frame the user names is trusted, as above)
    plain = FramePipeline.from_map(demo.bank, demo.marker_map,
                                   options=opts.override(stabilise=tuple(stable))).prepare(take).neutral
    assert np.linalg.norm(plain - want, axis=1).max() < 0.03


def test_solve_exports_a_given_head_motion(scene, demo, tmp_path, capsys):
    """``solve --head HEAD.csv`` (a tracker's head rotation, which its markers no longer carry) exports that
    head motion, one pose a frame; another length is one clean error naming both files."""
    from scipy.spatial.transform import Rotation

    from facebank.cli import main
    from facebank.formats.headpose import read_head_csv, write_head_csv

    _, char, take = scene
    T = demo.take.n_frames
    poses = np.tile(np.eye(4), (T, 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("y", 20 * np.sin(np.arange(T) / 9)[:, None], degrees=True).as_matrix()
    given = write_head_csv(tmp_path / "take.head.csv", demo.take.times, poses)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["solve", str(char), str(take), "-o", str(tmp_path / "out"), "--head", str(given)]) == 0
    _, got = read_head_csv(tmp_path / "out" / "head.csv")
    np.testing.assert_allclose(got, poses, atol=1e-8)
    short = write_head_csv(tmp_path / "short.head.csv", demo.take.times[:10], poses[:10])
    assert main(["solve", str(char), str(take), "-o", str(tmp_path / "o2"), "--head", str(short)]) == 2
    err = capsys.readouterr().err
    assert f"short.head.csv: 10 head poses, the take {take} has {T} frames" in err
