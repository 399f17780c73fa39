"""Every CLI failure is one line on stderr with exit 2, no traceback, and leaves nothing behind: outputs that
cannot be written, folders named like files, ports and every numeric option out of range, an unreachable
scheduler, a bad character given to replay."""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from facebank.cli import build_parser, main

UNWRITABLE = "/proc/facebank-test/out"  # /proc takes no new files, even for root


def _one_line_error(capsys, rc, *needles):
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A small bank folder, its map, a take and a character file (the demo character, 10 frames)."""
    from facebank.cli.cmd_demo import DEMO_CHARACTER
    from facebank.demo import build_demo
    from facebank.formats.maptoml import write_map
    from facebank.formats.obj import write_obj
    from facebank.formats.trc import write_trc
    from facebank.formats.weights import write_weights_csv

    root = tmp_path_factory.mktemp("inputs")
    d = build_demo(frames=10)
    (root / "bank").mkdir()
    write_obj(root / "bank" / "neutral.obj", d.bank.neutral, d.bank.face_sizes, d.bank.face_vertices)
    for i, name in enumerate(d.bank.names):
        write_obj(root / "bank" / f"{name}.obj", d.bank.neutral + d.bank.deltas[i], d.bank.face_sizes,
                  d.bank.face_vertices)
    write_map(root / "map.toml", d.marker_map)
    write_trc(root / "take.trc", d.take)
    (root / "character.toml").write_text(DEMO_CHARACTER)
    write_weights_csv(root / "weights.csv", d.bank.names, d.take.times, d.true_weights)
    return root


# ------------------------------------------------------------------------------------------------ outputs

@pytest.mark.parametrize("argv", [
    ["solve", "{i}/character.toml", "{i}/take.trc", "-o", UNWRITABLE],
    ["export", "{i}/weights.csv", "--bank", "{i}/character.toml", "-o", UNWRITABLE],
    ["calibrate", "{i}/map.toml", "{i}/take.trc", "--character", "{i}/character.toml", "-o", UNWRITABLE + ".toml"],
    ["register", "{i}/take.trc", "--bank", "{i}/bank", "--pairs", "p.toml", "-o", UNWRITABLE + ".toml"],
    ["advise", "{i}/bank", "-k", "3", "-o", UNWRITABLE + ".toml"],
    ["check", "{i}/character.toml", "-o", UNWRITABLE + ".txt"],
    ["report", "{i}/weights.csv", "-o", UNWRITABLE],
    ["transfer", "{i}/character.toml", "--to", "{i}/bank/neutral.obj", "-o", UNWRITABLE],
    ["replay", "s.fbrec", "-o", UNWRITABLE],
    ["demo", "-o", UNWRITABLE],
    ["batch", "{i}/take.trc", "--character", "{i}/character.toml", "-o", UNWRITABLE],
    ["live", "{i}/character.toml", "--record", UNWRITABLE + ".fbrec", "--duration", "0.1"],
], ids=lambda a: a[0])
def test_an_output_that_cannot_be_written_is_one_line(inputs, capsys, argv):
    argv = [a.replace("{i}", str(inputs)) for a in argv]
    rc = main(argv)
    _one_line_error(capsys, rc, "facebank-test", "cannot write into /proc")


@pytest.mark.parametrize("argv, expected", [
    (["export", "{i}/weights.csv", "--bank", "{i}/character.toml", "-o", "{t}/e3.xyz"], "expected an output folder"),
    (["solve", "{i}/character.toml", "{i}/take.trc", "-o", "{t}/solved.glb"], "expected an output folder"),
    (["transfer", "{i}/character.toml", "--to", "{i}/bank/neutral.obj", "-o", "{t}/new.obj"],
     "expected an output folder"),
    (["calibrate", "{i}/map.toml", "{i}/take.trc", "--character", "{i}/character.toml", "-o", "{t}/sub/m.xyz"],
     "expected a .toml file"),
    (["calibrate", "{i}/map.toml", "{i}/take.trc", "--character", "{i}/character.toml", "-o", "{i}/take.trc/m.toml"],
     "is a file, not a folder"),
])
def test_an_output_named_like_something_else_is_refused_and_not_made(inputs, tmp_path, capsys, argv, expected):
    argv = [a.replace("{i}", str(inputs)).replace("{t}", str(tmp_path)) for a in argv]
    rc = main(argv)
    _one_line_error(capsys, rc, expected)
    assert not any(tmp_path.iterdir())


def test_an_existing_folder_with_a_dot_in_its_name_is_still_an_output_folder(inputs, tmp_path, capsys):
    out = tmp_path / "take.v2"
    out.mkdir()
    assert main(["export", str(inputs / "weights.csv"), "--bank", str(inputs / "character.toml"), "-o", str(out),
                 "--csv"]) == 0
    assert (out / "weights.csv").is_file()


def test_a_command_that_raises_oserror_is_one_line_naming_the_file(monkeypatch, tmp_path, capsys):
    from facebank.cli import cmd_report

    def fail(args):
        Path(args.out).mkdir(parents=True)
        raise PermissionError(13, "Permission denied", str(tmp_path / "out" / "plot.png"))

    monkeypatch.setattr(cmd_report, "run", fail)
    rc = main(["report", "w.csv", "-o", str(tmp_path / "out" / "deep")])
    _one_line_error(capsys, rc, f"{tmp_path / 'out' / 'plot.png'}: Permission denied")
    assert not (tmp_path / "out").exists()  # the folders it made, with no file in them, are gone


def test_replay_with_a_bad_character_leaves_no_output_folder(tmp_path, capsys):
    from facebank.formats.fbrec import Recorder

    with Recorder(tmp_path / "s.fbrec", markers=("a", "b", "c"), dims=3, names=("x",), units="mm", rate=60.0) as rec:
        for i in range(3):
            rec.append_frame(i, i / 60, i / 60, np.zeros((3, 3), np.float32), np.zeros(1, np.float32))
    (tmp_path / "bad.toml").write_text("x = 1\n")
    rc = main(["replay", str(tmp_path / "s.fbrec"), "--character", str(tmp_path / "bad.toml"),
               "-o", str(tmp_path / "out")])
    _one_line_error(capsys, rc, "bad.toml")
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------------------ ports

@pytest.mark.parametrize("argv", [
    ["view", "demo", "--port", "99999"],
    ["view", "demo", "--port", "-1"],
    ["view", "demo", "--ws-port", "70000"],
    ["live", "c.toml", "--view", "99999"],
    ["batch", "t.trc", "--character", "c.toml", "--dashboard", "127.0.0.1:99999"],
    ["track", "--image", "astronaut", "--send", "127.0.0.1:99999"],
    ["batch", "t.trc", "--character", "c.toml", "--scheduler", "tcp://127.0.0.1:70000"],
], ids=lambda a: f"{a[0]} {a[-2]}")
def test_a_port_out_of_range_is_one_line(capsys, tmp_path, argv):
    rc = main(argv + (["-o", str(tmp_path / "out")] if argv[0] == "batch" else []))
    _one_line_error(capsys, rc, "65535")


def test_an_unreachable_scheduler_fails_in_seconds_and_leaves_nothing(inputs, tmp_path):
    out = tmp_path / "batch"
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "facebank", "batch", str(inputs / "take.trc"), "--character",
                           str(inputs / "character.toml"), "-o", str(out), "--scheduler", "tcp://127.0.0.1:1",
                           "--no-progress"], capture_output=True, text=True, timeout=120)
    took = time.monotonic() - t0
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "cannot reach a Dask scheduler" in proc.stderr
    assert took < 40, took  # the connect gives up after 5 s (it waited 60 s); the rest is start-up
    assert not out.exists()


# ------------------------------------------------------------------------------------------------ numbers

def _numeric_options():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, command in sub.choices.items():
        for action in command._actions:
            if action.option_strings and getattr(action.type, "__name__", None) in ("int", "float") \
                    and not action.choices:
                yield name, action


def test_every_numeric_option_has_a_declared_range():
    from facebank.cli._common import option_range

    options = list(_numeric_options())
    assert len(options) > 30
    missing = [f"{c} {a.option_strings[-1]}" for c, a in options if option_range(c, a.dest) is None]
    assert not missing, f"add these to facebank.cli._common.OPTION_RANGES: {missing}"


def _outside(rng, integer: bool) -> list[str]:
    vals = []
    if rng.lo is not None:
        vals.append(str(int(rng.lo) if rng.open_lo else int(rng.lo) - 1) if integer else
                    str(rng.lo if rng.open_lo else rng.lo - 1))
    if rng.hi is not None:
        vals.append(str(int(rng.hi) + 1) if integer else str(rng.hi * 2 + 1))
    if not integer:
        vals += ["nan", "inf"]
    return vals


@pytest.mark.parametrize("command, option", [(c, a.option_strings[-1]) for c, a in _numeric_options()])
def test_every_numeric_option_refuses_a_value_out_of_its_range(capsys, command, option):
    from facebank.cli._common import option_range

    action = next(a for c, a in _numeric_options() if c == command and a.option_strings[-1] == option)
    rng = option_range(command, action.dest)
    bad = _outside(rng, action.type.__name__ == "int")
    assert bad
    for value in bad:
        rc = main([command, f"{option}={value}"] if option.startswith("--") else [command, option, value])
        _one_line_error(capsys, rc, f"argument {option}", "expected", repr(value))


@pytest.mark.parametrize("argv, expected", [
    (["live", "c.toml", "--rate", "-5"], "argument --rate: expected a number >= 0"),
    (["solve", "b", "t", "--neutral-frame", "-1"], "argument --neutral-frame"),
    (["demo", "--seed", "-1"], "argument --seed"),
    (["check", "c.toml", "--threshold", "5"], "argument --threshold"),
    (["advise", "b", "--min-spacing", "-1"], "argument --min-spacing"),
])
def test_values_that_used_to_be_accepted_are_refused(capsys, argv, expected):
    _one_line_error(capsys, main(argv), expected)


@pytest.mark.parametrize("flag, expected", [
    ("1", "std must be a number in 0..0.25"),  # it was accepted: noise larger than the weights themselves
    ("0.02,-3", "seed must be an integer >= 0"),  # it was a numpy ValueError traceback
    ("0.02,1,2", "expected STD[,SEED]"),
])
def test_noise_out_of_range_is_one_line(inputs, tmp_path, capsys, flag, expected):
    rc = main(["solve", str(inputs / "character.toml"), str(inputs / "take.trc"), "-o", str(tmp_path / "out"),
               "--noise", flag])
    _one_line_error(capsys, rc, "--noise", expected)
    assert not (tmp_path / "out").exists()


def test_calibrate_bounds_must_be_finite(inputs, tmp_path, capsys):
    rc = main(["calibrate", str(inputs / "map.toml"), str(inputs / "take.trc"), "--bank", str(inputs / "bank"),
               "--bound", "jawOpen=-inf:inf", "-o", str(tmp_path / "m.toml")])
    _one_line_error(capsys, rc, "--bound jawOpen=-inf:inf")
    assert not (tmp_path / "m.toml").exists()


def test_batch_noise_out_of_range_is_refused_before_any_task(inputs, tmp_path):
    from facebank import batch
    from facebank.errors import FacebankError

    with pytest.raises(FacebankError, match="noise: std must be a number in 0..0.25"):
        batch.run([inputs / "take.trc"], [inputs / "character.toml"], tmp_path / "out", options={"noise": "1"})
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------------------ argparse

def test_argparse_errors_are_one_line(capsys):
    _one_line_error(capsys, main(["solve", "--lowpass"]), "argument --lowpass: expected one argument",
                    "facebank solve -h")
    _one_line_error(capsys, main(["solve", "b", "t", "--bogus"]), "unrecognized arguments: --bogus")
    _one_line_error(capsys, main(["nosuchcommand"]), "invalid choice")
