"""The command line: the demo runs and says where its outputs went; user errors exit 2 with one line."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from facebank.cli import main


def test_demo_writes_outputs_and_reports_error(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--frames", "240"]) == 0
    text = capsys.readouterr().out
    assert "recovery error: weight RMSE" in text
    import re

    rmse = float(re.search(r"recovery error: weight RMSE ([0-9.]+)", text).group(1))
    assert rmse < 0.08
    for name in ("weights.csv", "true_weights.csv", "weights.png", "inputs/map.toml", "inputs/take.trc"):
        assert (out / name).exists(), name
        assert str(out / name.split("/")[0]) in text
    assert len(list((out / "obj").glob("*.obj"))) >= 2
    # the same job from the files the demo wrote (a synthetic take at rest on frame 0: the demo solves it
    # plainly, without the protocol a real take gets by default)
    assert main(["solve", str(out / "inputs" / "bank"), str(out / "inputs" / "take.trc"),
                 "--map", str(out / "inputs" / "map.toml"), "-o", str(out / "solve"), "--obj-frames", "0,10",
                 "--plain", "--lowpass", "6"]) == 0
    text = capsys.readouterr().out
    assert f"weights: {out / 'solve' / 'weights.csv'}" in text
    from facebank import read_weights_csv

    names, times, w = read_weights_csv(out / "solve" / "weights.csv")
    names2, _, w2 = read_weights_csv(out / "weights.csv")
    assert sorted(names) == sorted(names2)  # a folder bank is in file-name order
    w2 = w2[:, [names2.index(n) for n in names]]
    np.testing.assert_allclose(w, w2, atol=5e-3)  # TRC stores 5 decimals of mm
    assert len(list((out / "solve" / "obj").glob("*.obj"))) == 2
    # and through the character file (its [filter] low-pass and eyelid control)
    assert main(["solve", str(out / "inputs" / "character.toml"), str(out / "inputs" / "take.trc"),
                 "-o", str(out / "char")]) == 0
    names3, _, w3 = read_weights_csv(out / "char" / "weights.csv")
    keep = [i for i, n in enumerate(names3) if not n.startswith("eyeBlink")]
    w3 = w3[:, [names3.index(n) for n in names]]
    moving = [i for i, n in enumerate(names) if not n.startswith("eyeBlink")]
    np.testing.assert_allclose(w3[:, moving], w[:, moving], atol=5e-3)
    assert keep
    assert main(["check", str(out / "inputs" / "character.toml")]) == 0


@pytest.mark.parametrize("argv, message", [
    (["solve", "/nonexistent-bank", "take.trc", "--map", "m.toml"], "no such file or folder"),
    (["solve", "{bank}", "{take}"], "a marker map is needed"),
    (["solve", "{bank}", "{bad_take}", "--map", "{map}"], "line 7 has 4 columns, expected"),
    (["solve", "{bank}", "{take}", "--map", "{bad_map}"], r"markers.X: vertex 999999 is out of range"),
])
def test_user_errors_exit_2_without_traceback(tmp_path, argv, message):
    from facebank.demo import build_demo
    from facebank.formats.maptoml import write_map
    from facebank.formats.obj import write_obj
    from facebank.formats.trc import write_trc

    d = build_demo(frames=10)
    bank_dir = tmp_path / "bank"
    bank_dir.mkdir()
    write_obj(bank_dir / "neutral.obj", d.bank.neutral, d.bank.face_sizes, d.bank.face_vertices)
    write_obj(bank_dir / "jawOpen.obj", d.bank.expression("jawOpen"), d.bank.face_sizes, d.bank.face_vertices)
    take = write_trc(tmp_path / "take.trc", d.take)
    bad_take = tmp_path / "bad.trc"
    bad_take.write_text("\n".join(take.read_text().splitlines()[:6] + ["1\t0\t1\t2"]) + "\n")
    mp = write_map(tmp_path / "map.toml", d.marker_map)
    bad_map = tmp_path / "bad_map.toml"
    bad_map.write_text('units = "cm"\n[markers.X]\nvertex = 999999\n')
    fill = dict(bank=bank_dir, take=take, bad_take=bad_take, map=mp, bad_map=bad_map)
    argv = [a.format(**fill) for a in argv]
    proc = subprocess.run([sys.executable, "-m", "facebank", *argv, "-o", str(tmp_path / "out")],
                          capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert message.replace("\\", "") in proc.stderr.replace("\\", "") or __import__("re").search(message, proc.stderr)
    assert len(proc.stderr.strip().splitlines()) == 1


def test_the_animface_example_end_to_end(ict_dir, animface_dir, tmp_path, capsys):
    """The README's real example: AnimFace Cheeks -> ICT-FaceKit through the example character file."""
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "examples" / "animface-ict-character.toml"
    if not (example.parent / "../../shared/data/ict-facekit").resolve().exists():
        pytest.skip("the example character expects ../shared beside the checkout")
    out = tmp_path / "cheeks"
    assert main(["solve", str(example), str(animface_dir / "CheeksMoCap.c3d"), "-o", str(out),
                 "--glb", "--report"]) == 0
    text = capsys.readouterr().out
    assert "1499 optimal" in text and f"glb: {out / 'character.glb'}" in text
    import json

    summary = json.loads((out / "report" / "summary.json").read_text())
    from facebank import read_weights_csv

    names, times, w = read_weights_csv(out / "weights.csv")
    assert w.shape == (1499, 47) and "eyeLookUp_L" not in names  # left out by the character
    from facebank.character import load_character

    face = load_character(example).rig().bank  # within the character's own bounds (jawForward may retract)
    assert (w >= face.lo - 1e-6).all() and (w <= face.hi + 1e-6).all()
    assert summary["residual_rms_mm"] < 4.0  # about 2.6 mm on this take
    assert main(["check", str(example)]) == 0
    assert "rank" in capsys.readouterr().out
