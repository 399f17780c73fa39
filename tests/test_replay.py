"""Replay of a recorded session through several characters; edits re-exported without solving."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from facebank.errors import FacebankError
from facebank.formats.weights import read_weights_csv
from facebank.formats.fbrec import Recorder, read_recording, read_wav
from facebank.live.replay import apply_edits, read_edits, replay
from facebank.names import arkit_names
from facebank.retarget import retarget

from test_live_server import markers_for, small_bank, small_map


def _session(path, bank, mmap, *, frames=40, audio_start=0.1, seed=0):
    """A recorded session of ``bank`` posed by random weights; audio starts ``audio_start`` s after frame 0."""
    rng = np.random.default_rng(seed)
    w = np.clip(np.cumsum(rng.normal(0, 0.1, (frames, bank.n_expressions)), axis=0), 0, 1)
    w[0] = 0
    pos = markers_for(bank, mmap, w)
    t0 = 0.5
    with Recorder(path, markers=mmap.names, dims=3, names=bank.names, units="mm", rate=60.0) as rec:
        rec.append_meta({"neutral": pos[0]})
        for i in range(frames):
            rec.append_frame(i, t0 + i / 60, i / 60, pos[i], w[i])
        rec.append_audio(np.full(800, 1000, np.int16), 8000, t0 + audio_start)
    return w, pos


def test_replay_through_two_characters(tmp_path):
    bank, mmap = small_bank(), small_map()
    other = small_bank(names=("jawOpen", "mouthSmile_L", "browInnerUp_L"), seed=5)
    w, pos = _session(tmp_path / "s.fbrec", bank, mmap)
    res = replay(tmp_path / "s.fbrec", [("hero", bank, mmap), ("villain", other, mmap)], tmp_path / "out")
    assert set(res) == {"hero", "villain"}
    for name, b in (("hero", bank), ("villain", other)):
        r = res[name]
        assert r["solved"] == "solved" and r["frames"] == 40
        names, times, got = read_weights_csv(r["csv"])
        assert names == b.names and times[0] == 0.0
        np.testing.assert_allclose(np.diff(times), 1 / 60, atol=1e-6)
        rec = read_recording(tmp_path / "s.fbrec")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            off = retarget(b, mmap, rec.take, neutral=rec.neutral_take())
        np.testing.assert_allclose(got, off.weights, atol=1e-5)
        assert r["glb"].exists()
        # the audio began 0.1 s after the first frame: the WAV starts with 0.1 s of silence
        samples, rate = read_wav(r["wav"])
        assert rate == 8000 and np.all(samples[:800] == 0) and np.all(samples[800:1600] == 1000)
        meta = json.loads(r["meta"].read_text())
        assert meta["session_time_zero"] == pytest.approx(0.5) and meta["audio_offset_s"] == 0.0
    names, _, hero = read_weights_csv(res["hero"]["csv"])
    np.testing.assert_allclose(hero, w, atol=1e-4)  # the hero's own bank recovers the performance


def test_edits_reexport_without_solving(tmp_path):
    bank, mmap = small_bank(), small_map()
    _session(tmp_path / "s.fbrec", bank, mmap)
    first = replay(tmp_path / "s.fbrec", [("hero", bank, mmap)], tmp_path / "out")["hero"]
    _, times, base = read_weights_csv(first["csv"])
    edits = tmp_path / "edits.toml"
    edits.write_text("[scale]\njawOpen = 0.5\n[offset]\neyeBlink_L = 0.25\n"
                     "[keys]\nmouthSmile_L = [[0.11, 0.0], [0.21, 1.0]]\n")
    again = replay(tmp_path / "s.fbrec", [("hero", bank, mmap)], tmp_path / "out", edits=edits)["hero"]
    assert again["solved"] == "reused"
    _, _, got = read_weights_csv(again["csv"])
    j = bank.names.index("jawOpen")
    np.testing.assert_allclose(got[:, j], base[:, j] * 0.5, atol=2e-6)
    b = bank.names.index("eyeBlink_L")
    np.testing.assert_allclose(got[:, b], np.clip(base[:, b] + 0.25, 0, 1), atol=2e-6)
    s = bank.names.index("mouthSmile_L")
    inside = (times >= 0.11) & (times <= 0.21)
    assert inside.sum() == 6
    np.testing.assert_allclose(got[inside, s], np.interp(times[inside], [0.11, 0.21], [0.0, 1.0]), atol=2e-5)
    np.testing.assert_allclose(got[~inside, s], base[~inside, s], atol=2e-6)
    assert replay(tmp_path / "s.fbrec", [("hero", bank, mmap)], tmp_path / "out", resolve=True)["hero"]["solved"] == "solved"


def test_session_weights_exported_with_edits_and_no_character(tmp_path):
    bank, mmap = small_bank(), small_map()
    w, _ = _session(tmp_path / "s.fbrec", bank, mmap)
    res = replay(tmp_path / "s.fbrec", [], tmp_path / "out", edits={"scale": {"jawOpen": 2.0}})
    r = res["session"]
    assert r["solved"] == "live"
    names, _, got = read_weights_csv(r["csv"])
    np.testing.assert_allclose(got[:, 0], w[:, 0].astype(np.float32) * 2.0, atol=1e-5)


def test_arkit_session_maps_by_name(tmp_path):
    bank = small_bank()
    ark = arkit_names()
    w = np.zeros((5, 52))
    w[:, ark.index("jawOpen")] = np.linspace(0, 1, 5)
    with Recorder(tmp_path / "p.fbrec", markers=[], dims=3, names=ark, units="mm", rate=60.0,
                  extra={"input": "livelink"}) as rec:
        for i in range(5):
            rec.append_frame(i, i / 60, i / 60, None, w[i])
    res = replay(tmp_path / "p.fbrec", [("hero", bank, small_map())], tmp_path / "out")
    names, _, got = read_weights_csv(res["hero"]["csv"])
    np.testing.assert_allclose(got[:, names.index("jawOpen")], np.linspace(0, 1, 5), atol=1e-6)


def test_edit_errors(tmp_path):
    f = tmp_path / "e.toml"
    f.write_text("[scal]\njawOpen = 1\n")
    with pytest.raises(FacebankError, match="unknown table 'scal'"):
        read_edits(f)
    f.write_text("[keys]\njawOpen = [[0.2, 1.0], [0.1, 0.0]]\n")
    with pytest.raises(FacebankError, match="keys.jawOpen: key times must increase"):
        read_edits(f)
    f.write_text("[scale]\njawOpen = 'big'\n")
    with pytest.raises(FacebankError, match="scale.jawOpen: expected a finite number"):
        read_edits(f)
    with pytest.raises(FacebankError, match="unknown shape 'jawOpn' \\(did you mean \"jawOpen\"\\?\\)"):
        apply_edits(["jawOpen"], np.zeros(2), np.zeros((2, 1)), read_edits({"scale": {"jawOpn": 1.0}}))


def test_cli_replay_with_a_character_file(tmp_path, capsys):
    from facebank.cli import main
    from facebank.formats.obj import write_obj

    bank, mmap = small_bank(), small_map()
    folder = tmp_path / "bank"
    folder.mkdir()
    write_obj(folder / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, n in enumerate(bank.names):
        write_obj(folder / f"{n}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    lines = ['name = "hero"', 'units = "mm"', "[bank]", 'source = "bank"']
    for m in mmap.markers:
        lines += [f"[markers.{m.name}]", f"vertex = {m.vertex}"]
    (tmp_path / "hero.toml").write_text("\n".join(lines) + "\n")
    _session(tmp_path / "s.fbrec", bank, mmap)
    rc = main(["replay", str(tmp_path / "s.fbrec"), "--character", str(tmp_path / "hero.toml"),
               "-o", str(tmp_path / "out")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "hero: 40 frames (solved)" in out and "csv:" in out and "wav:" in out
    assert (tmp_path / "out" / "hero" / "weights.csv").exists()


def test_head_node_reaches_an_avatar_character(tmp_path, capsys):
    """``replay --head-node NAME``: an avatar character's head motion lands on that node of its GLB; a
    replay with no avatar character refuses the option by name."""
    from scipy.spatial.transform import Rotation

    from facebank.binding import MarkerEntry, MarkerMap
    from facebank.cli import main

    from test_avatar_export import _read_bank, rich_avatar
    from test_gltf import read_glb

    src = rich_avatar(tmp_path / "avatar.glb")
    bank = _read_bank(src)
    rng = np.random.default_rng(3)
    verts = rng.choice(bank.n_vertices, 12, replace=False)
    mmap = MarkerMap(markers=tuple(MarkerEntry(name=f"m{i}", vertex=int(v)) for i, v in enumerate(verts)),
                     units="cm", source="<avatar map>", extra={"stabilise": {"markers": ["m0", "m1", "m2", "m3"]}})
    frames = 30
    w = np.zeros((frames, bank.n_expressions))
    pos = markers_for(bank, mmap, w)
    centre = pos[0].mean(axis=0)
    for i in range(frames):  # the head nods: the whole marker cloud turns about its centre
        R = Rotation.from_euler("x", 8 * np.sin(i / 5), degrees=True).as_matrix()
        pos[i] = (pos[i] - centre) @ R.T + centre
    with Recorder(tmp_path / "s.fbrec", markers=mmap.names, dims=3, names=bank.names, units="cm", rate=60.0) as rec:
        rec.append_meta({"neutral": pos[0]})
        for i in range(frames):
            rec.append_frame(i, i / 60, i / 60, pos[i], w[i])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = replay(tmp_path / "s.fbrec", [("avatar", bank, mmap)], tmp_path / "out", formats=("glb",),
                     head_node="Neck")
    doc, _ = read_glb(res["avatar"]["glb"])
    moved = {doc["nodes"][c["target"]["node"]]["name"] for c in doc["animations"][0]["channels"]
             if c["target"]["path"] == "rotation"}
    assert moved == {"Neck"}
    small = small_bank()
    _session(tmp_path / "t.fbrec", small, small_map())
    with pytest.raises(FacebankError, match="head_node: 'Neck' applies to an avatar character"):
        replay(tmp_path / "t.fbrec", [("plain", small, small_map())], tmp_path / "o2", head_node="Neck")
    assert main(["replay", str(tmp_path / "t.fbrec"), "-o", str(tmp_path / "o3"), "--head-node", "Neck"]) == 2
    assert "applies to an avatar character" in capsys.readouterr().err
