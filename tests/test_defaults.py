"""The defaults (issue 23): the marker protocol wherever a real take is solved, ``--plain`` to turn it off,
the character file ``register`` writes, the tables ``transfer`` carries, the viewer's timeline as ``solve``."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from facebank.cli import main
from facebank.errors import FacebankError
from facebank.options import PROTOCOL_FIELDS, SolveOptions, protocol

REPO = Path(__file__).resolve().parents[1]
CHARACTER = REPO / "examples" / "animface-ict-character.toml"
PAIRS = REPO / "examples" / "animface-ict-pairs.toml"


# ---------------------------------------------------------------------------------------------- options

def test_protocol_scales_its_lengths_to_the_model_units():
    cm, mm, m = protocol("cm"), protocol("mm"), protocol("m")
    assert cm.l1 == pytest.approx(0.03) and mm.l1 == pytest.approx(3.0) and m.l1 == pytest.approx(3e-6)
    assert cm.smoothness == pytest.approx(1.0) and mm.smoothness == pytest.approx(10.0)
    for o in (cm, mm, m):
        assert (o.rigid, o.neutral_method, o.neutral_bandwidth, o.lowpass_hz, o.causal) == \
               (True, "density", 3.0, 6.0, "kalman")
    assert protocol("mm", l1=0.5, rigid=None).l1 == 0.5  # None keeps a field, as override does
    with pytest.raises(FacebankError, match="protocol: units: unknown units 'furlong'"):
        protocol("furlong")


def test_plain_turns_the_protocol_off_and_keeps_the_rest():
    o = protocol("cm", hold="rest", min_coverage=0.8, stabilise=("a", "b", "c"))
    p = o.plain()
    fresh = SolveOptions()
    for f in PROTOCOL_FIELDS:
        assert getattr(p, f) == getattr(fresh, f), f
    assert (p.hold, p.min_coverage, p.stabilise) == ("rest", 0.8, ("a", "b", "c"))
    timed = SolveOptions(lowpass_hz=6.0, shape_hz=(("eyeBlink_*", 12.0),)).plain()
    assert timed.shape_hz == () and timed.lowpass_hz is None  # shape timing needs the low-pass it loses


def test_the_example_character_is_the_protocol(ict_dir):
    """One protocol: the shipped character's [solve]/[filter]/[neutral] are ``protocol`` for its units, so
    a bank and its map solve by default as the character does."""
    from facebank.character import load_character

    ch = load_character(CHARACTER)
    opts, ref = ch.options(), protocol(ch.marker_map.units)
    for f in PROTOCOL_FIELDS:
        assert getattr(opts, f) == pytest.approx(getattr(ref, f)), f


# ---------------------------------------------------------------------------------------------- solve

@pytest.fixture(scope="module")
def demo_files(tmp_path_factory):
    """The demo's bank (a folder of OBJs), map and a take that does not start at rest (TRC, mm)."""
    from facebank.demo import build_demo
    from facebank.formats.maptoml import write_map
    from facebank.formats.obj import write_obj
    from facebank.formats.trc import write_trc

    d = build_demo(frames=240, seed=3)
    root = tmp_path_factory.mktemp("demo")
    bank = root / "bank"
    bank.mkdir()
    write_obj(bank / "neutral.obj", d.bank.neutral, d.bank.face_sizes, d.bank.face_vertices)
    for i, n in enumerate(d.bank.names):
        write_obj(bank / f"{n}.obj", d.bank.neutral + d.bank.deltas[i], d.bank.face_sizes, d.bank.face_vertices)
    take = d.take.frames(40, 240)  # frame 0 of this take is mid-gesture
    return {"demo": d, "bank": bank, "map": write_map(root / "map.toml", d.marker_map),
            "take": write_trc(root / "take.trc", take)}


def _weights(folder: Path) -> tuple[tuple[str, ...], np.ndarray]:
    from facebank.formats.weights import read_weights_csv

    names, _, w = read_weights_csv(folder / "weights.csv")
    return tuple(names), w


def test_solve_with_a_bank_and_a_map_uses_the_protocol_and_plain_turns_it_off(demo_files, tmp_path):
    from facebank import load_bank, read_map
    from facebank.formats import read_take
    from facebank.pipeline import FramePipeline

    f = demo_files
    args = ["solve", str(f["bank"]), str(f["take"]), "--map", str(f["map"])]
    assert main([*args, "-o", str(tmp_path / "default")]) == 0
    assert main([*args, "--plain", "-o", str(tmp_path / "plain")]) == 0
    assert main([*args, "--plain", "--l1", "0.03", "-o", str(tmp_path / "plain-l1")]) == 0
    bank, mmap, take = load_bank(f["bank"]), read_map(f["map"]), read_take(f["take"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = {k: FramePipeline.from_map(bank, mmap, options=o).take(take)
               for k, o in (("default", protocol(mmap.units)), ("plain", SolveOptions()),
                            ("plain-l1", SolveOptions(l1=0.03)))}
    for k, r in ref.items():
        names, w = _weights(tmp_path / k)
        np.testing.assert_allclose(w, r.weights[:, [r.names.index(n) for n in names]], atol=2e-5, err_msg=k)
    assert np.abs(ref["default"].weights - ref["plain"].weights).max() > 0.05  # not the same solve
    # and the default is the better one on this take, which does not start at rest
    truth = f["demo"].true_weights[40:240]
    rmse = {k: float(np.sqrt(np.mean((r.weights - truth) ** 2))) for k, r in ref.items()}
    assert rmse["default"] < rmse["plain"]


def test_plain_reaches_a_character_solve_and_batch_accepts_it(demo_files, tmp_path):
    from facebank.batch import parse_options

    f = demo_files
    char = tmp_path / "c.toml"
    char.write_text(f'map = "{f["map"]}"\n[bank]\nsource = "{f["bank"]}"\n[solve]\nl1 = 0.03\nrigid = true\n'
                    '[neutral]\nmethod = "density"\n')
    assert main(["solve", str(char), str(f["take"]), "-o", str(tmp_path / "c")]) == 0
    assert main(["solve", str(char), str(f["take"]), "--plain", "-o", str(tmp_path / "p")]) == 0
    assert main(["solve", str(f["bank"]), str(f["take"]), "--map", str(f["map"]), "--plain",
                 "-o", str(tmp_path / "bp")]) == 0
    _, wp = _weights(tmp_path / "p")
    _, wbp = _weights(tmp_path / "bp")
    _, wc = _weights(tmp_path / "c")
    np.testing.assert_allclose(wp, wbp, atol=1e-6)  # --plain: the character's prior and rigid columns off
    assert np.abs(wc - wp).max() > 0.05
    assert parse_options({"plain": True}, "batch.toml: take 1") == {"plain": True}
    with pytest.raises(FacebankError, match="plain"):
        parse_options({"plain": "sometimes"}, "batch.toml: take 1")


# ---------------------------------------------------------------------------------------------- register

def test_register_writes_a_character_file_beside_the_map(ict_dir, animface_dir, tmp_path, monkeypatch, capsys):
    """From another working folder with relative paths: register writes the map and a character file beside
    it (bank, map and the protocol), its paths relative to the file, so it loads from anywhere."""
    import tomllib

    from facebank.character import load_character
    from facebank.formats.c3d import read_c3d
    from facebank.formats.trc import write_trc

    work = tmp_path / "work"
    work.mkdir()
    write_trc(work / "rom.trc", read_c3d(animface_dir / "CheeksMoCap.c3d").frames(0, 300))
    monkeypatch.chdir(work)
    assert main(["register", "rom.trc", "--bank", os.path.relpath(ict_dir, work), "--neutral",
                 "generic_neutral_mesh", "--pairs", str(PAIRS), "-o", "maps/me.toml"]) == 0
    out = capsys.readouterr().out
    path = work / "maps" / "me-character.toml"
    assert "wrote the character file to maps/me-character.toml (solve: the marker protocol)" in out
    assert "next: facebank calibrate maps/me.toml TAKE... --character maps/me-character.toml -o maps/me.toml" in out
    data = tomllib.loads(path.read_text())
    assert data["map"] == "me.toml"  # beside it: relative to the character file, not the working folder
    assert (path.parent / data["bank"]["source"]).resolve() == Path(ict_dir).resolve()
    assert data["bank"]["neutral"] == "generic_neutral_mesh"
    monkeypatch.chdir(tmp_path)  # read from elsewhere: the paths are the file's own
    ch = load_character(path)
    assert Path(ch.bank_source.path).resolve() == Path(ict_dir).resolve()
    assert len(ch.marker_map.names) == 41 and ch.marker_map.registration is not None
    assert ch.options() == protocol("cm")


def test_the_new_performer_runs_register_calibrate_solve_as_written(ict_dir, animface_dir, tmp_path, monkeypatch,
                                                                     capsys):
    """The README's new performer with the example character as template: register carries its tables,
    calibrate --character on register's file refits the map in place and says so, solve takes the file."""
    from facebank.character import load_character
    from facebank.formats.c3d import read_c3d
    from facebank.formats.trc import write_trc

    write_trc(tmp_path / "rom.trc", read_c3d(animface_dir / "CheeksMoCap.c3d").frames(0, 300))
    monkeypatch.chdir(tmp_path)
    assert main(["register", "rom.trc", "--bank", str(CHARACTER), "--pairs", str(PAIRS), "-o", "me.toml",
                 "--character", "hero.toml"]) == 0
    assert f"(solve: the tables of {CHARACTER})" in capsys.readouterr().out
    new, template = load_character("hero.toml"), load_character(CHARACTER)
    assert new.name == "hero" and new.leave_out == template.leave_out and new.bounds == template.bounds
    assert new.options() == template.options()
    assert "calibration" not in new.marker_map.extra
    assert main(["calibrate", "me.toml", "rom.trc", "--character", "hero.toml", "-o", "me.toml"]) == 0
    out = capsys.readouterr().out
    assert "fitted under l1 0.03, rigid columns, low-pass 6.0 Hz, neutral bandwidth 3 mm" in out
    assert "wrote the map to me.toml (in place of the input map: its [calibration] replaced" in out
    assert len(set(load_character("hero.toml").marker_map.calibration["ratios"].values())) > 5
    assert main(["solve", "hero.toml", "rom.trc", "-o", "out"]) == 0
    assert (tmp_path / "out" / "weights.csv").is_file()
    assert main(["register", "rom.trc", "--bank", str(CHARACTER), "--pairs", str(PAIRS), "--units", "mm",
                 "-o", "x.toml"]) == 2
    assert "--units mm: the template" in capsys.readouterr().err


def test_a_missing_relative_bank_source_says_where_it_was_read_from(tmp_path):
    from facebank.character import load_character

    (tmp_path / "m.toml").write_text('units = "cm"\n[markers.A]\nvertex = 0\n')
    (tmp_path / "c.toml").write_text('map = "m.toml"\n[bank]\nsource = "nowhere"\n')
    with pytest.raises(FacebankError, match=r"c.toml: bank.source: .*nowhere does not exist .*a relative source "
                                            r"is read from the character file's folder"):
        load_character(tmp_path / "c.toml")


# ---------------------------------------------------------------------------------------------- transfer

def test_transfer_carries_the_template_characters_tables(tmp_path, capsys):
    from facebank.character import load_character
    from facebank.demo import demo_bank, demo_map
    from facebank.formats.maptoml import write_map
    from facebank.formats.obj import write_obj

    bank = demo_bank(resolution=(48, 40))
    src = tmp_path / "template"
    src.mkdir()
    write_obj(src / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, n in enumerate(bank.names):
        write_obj(src / f"{n}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    write_map(tmp_path / "map.toml", demo_map(bank))
    (tmp_path / "hero.toml").write_text(
        'map = "map.toml"\n[bank]\nsource = "template"\nleave_out = ["jawLeft"]\n'
        '[bounds]\njawOpen = { hi = 0.8 }\n'
        '[filter]\nlowpass_hz = 5.0\ncausal = "one-euro"\nmin_cutoff = 1.5\n'
        '[filter.shapes]\n"eyeBlink_*" = 12\n'
        '[solve]\nl1 = 0.05\nrigid = true\nsmoothness = 0.5\nhold = "rest"\n'
        '[neutral]\nmethod = "density"\nbandwidth_mm = 2.5\n')
    x = bank.neutral.astype(np.float64)
    target = tmp_path / "target.obj"
    write_obj(target, x * [1.1, 0.95, 1.0] + 0.2 * np.sin(x / 3.0), bank.face_sizes, bank.face_vertices)
    assert main(["transfer", str(tmp_path / "hero.toml"), "--to", str(target), "-o", str(tmp_path / "new")]) == 0
    assert "(with " in capsys.readouterr().out
    new, template = load_character(tmp_path / "new" / "new.toml"), load_character(tmp_path / "hero.toml")
    assert new.options() == template.options()
    assert new.bounds == template.bounds and new.leave_out == template.leave_out
    assert new.character_bank().hi[new.character_bank().index("jawOpen")] == pytest.approx(0.8)
    # a bank template: the new character is solved with the protocol
    assert main(["transfer", str(src), "--to", str(target), "--map", str(tmp_path / "map.toml"),
                 "-o", str(tmp_path / "plainnew")]) == 0
    assert load_character(tmp_path / "plainnew" / "plainnew.toml").options() == protocol("cm")


# ---------------------------------------------------------------------------------------------- viewer

def _viewer_timeline(character, take):
    from facebank.viewer import ViewerSession

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        session = ViewerSession(character.solve_bank(), character.binding(), character=character,
                                marker_map=character.marker_map, take=take)
    return session


def test_the_viewer_timeline_is_the_solve_of_the_character(demo_files, tmp_path):
    """The viewer solves its timeline through the character's pipeline and options, as `solve` does; a
    bound changed in the viewer re-solves it under the character's options still."""
    from facebank.character import load_character
    from facebank.formats import read_take

    f = demo_files
    char = tmp_path / "c.toml"
    char.write_text(f'map = "{f["map"]}"\n[bank]\nsource = "{f["bank"]}"\n[solve]\nl1 = 0.05\nrigid = true\n'
                    'smoothness = 0.5\n[neutral]\nmethod = "density"\n[filter]\nlowpass_hz = 6.0\n')
    assert main(["solve", str(char), str(f["take"]), "-o", str(tmp_path / "s")]) == 0
    names, w = _weights(tmp_path / "s")
    ch = load_character(char)
    session = _viewer_timeline(ch, read_take(f["take"]))
    bank = ch.solve_bank()
    tl = session.timeline.weights[:, [bank.index(n) for n in names]]
    np.testing.assert_allclose(tl, w, atol=2e-5)
    top = names[int(w.max(axis=0).argmax())]  # the shape the take moves most
    j, hi = bank.index(top), 0.5 * float(w.max())
    assert hi > 0.1
    session.set_bounds(j, 0.0, hi)  # re-solved with the new bound, under the character's options still
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = ch.pipeline().with_bounds(*_bounds(bank, j, hi)).take(read_take(f["take"]))
    np.testing.assert_allclose(session.timeline.weights, ref.weights, atol=1e-9)
    assert session.timeline.weights[:, j].max() <= hi + 1e-9


def _bounds(bank, j, hi):
    lo, up = bank.lo.copy(), bank.hi.copy()
    up[j] = hi
    return lo, up


def test_the_viewer_timeline_of_cheeks_is_the_solve(ict_dir, animface_dir, tmp_path):
    """Issue 23: frame 250 of Cheeks showed jawLeft 0.51 and jawRight 0.48 in the viewer (default
    options) where solve gives 0.00 / 0.17."""
    from facebank.character import load_character
    from facebank.formats.c3d import read_c3d
    from facebank.formats.trc import write_trc

    take = read_c3d(animface_dir / "CheeksMoCap.c3d").frames(0, 400)
    path = write_trc(tmp_path / "cheeks.trc", take)
    assert main(["solve", str(CHARACTER), str(path), "-o", str(tmp_path / "s")]) == 0
    names, w = _weights(tmp_path / "s")
    ch = load_character(CHARACTER)
    from facebank.formats import read_take

    tl = _viewer_timeline(ch, read_take(path)).timeline.weights
    bank = ch.solve_bank()
    np.testing.assert_allclose(tl[:, [bank.index(n) for n in names]], w, atol=2e-5)
    left, right = tl[250, bank.index("jawLeft")], tl[250, bank.index("jawRight")]
    assert not (left > 0.3 and right > 0.3), (left, right)  # not both sides at once


def test_written_paths_are_relative_to_the_character_file_when_they_share_a_folder(tmp_path, monkeypatch):
    from facebank.character.write import relative_path, write_character

    monkeypatch.chdir(tmp_path)
    (tmp_path / "a" / "bank").mkdir(parents=True)
    p = write_character("b/c/hero.toml", bank="a/bank", map="b/c/hero-map.toml", tables={"solve": {"l1": 0.1}})
    text = p.read_text()
    assert 'source = "../../a/bank"' in text and 'map = "hero-map.toml"' in text and "[solve]\nl1 = 0.1" in text
    assert relative_path("/usr/share", "/tmp/x") == "/usr/share"  # only the root in common: absolute
    with pytest.raises(FacebankError, match=r"hero.toml: cannot write table \[markers\]"):
        write_character("hero.toml", bank="a/bank", map="m.toml", tables={"markers": {}})


def test_calibrate_without_a_character_fits_under_the_protocol_for_the_maps_units():
    import argparse

    from facebank.cli.cmd_calibrate import _defaults

    for units, l1 in (("cm", 0.03), ("mm", 3.0), ("m", 3e-6)):
        args = argparse.Namespace(character=None, l1=None, lowpass=None, bandwidth=None, no_rigid=False)
        _defaults(args, units)
        assert (args.l1, args.lowpass, args.bandwidth, args.no_rigid) == (pytest.approx(l1), 6.0, 3.0, False)
    args = argparse.Namespace(character=None, l1=0.5, lowpass=0.0, bandwidth=2.0, no_rigid=True)
    _defaults(args, "mm")  # the flags win
    assert (args.l1, args.lowpass, args.bandwidth, args.no_rigid) == (0.5, 0.0, 2.0, True)
