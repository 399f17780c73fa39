"""Weights files read back: damage (non-UTF-8, NaN, times out of order, wrong types) is refused with the
file, the frame and the field named."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facebank.errors import FacebankError
from facebank.formats.weights import read_weights, write_weights_csv, write_weights_json

NAMES = ["jawOpen", "smile"]


@pytest.mark.parametrize("suffix", [".csv", ".json"])
def test_round_trip(tmp_path, suffix):
    w = np.random.default_rng(0).random((4, 2))
    t = np.arange(4) / 30
    write = write_weights_csv if suffix == ".csv" else write_weights_json
    names, t2, w2 = read_weights(write(tmp_path / f"w{suffix}", NAMES, t, w))
    assert names == tuple(NAMES)
    np.testing.assert_allclose(t2, t, atol=1e-6)
    np.testing.assert_allclose(w2, w, atol=1e-6)


@pytest.mark.parametrize("text, message", [
    (b"frame,time,jawOpen,smile\n0,0.0,0.5,0.2\n1,0.1,nan,0.1\n", r"w\.csv: frame 1: weight 'jawOpen' is nan"),
    (b"frame,time,jawOpen,smile\n0,0.1,0.5,0.2\n1,0.1,0.4,0.1\n",
     r"w\.csv: frame 1: time 0.1 s does not follow 0.1 s, expected increasing times"),
    (b"frame,time,jawOpen,smile\n0,inf,0.5,0.2\n", r"w\.csv: frame 0: time inf, expected a finite time"),
    (b"frame,time,jawOpen,smile\n0,0.0,0.5,0.2\xff\n", r"w\.csv: byte 38 is not UTF-8 text, expected a UTF-8 weights file"),
    (b"frame,time,jawOpen,smile\n0,0.0,0.5,x\n", r"w\.csv: line 2, column 'smile': 'x' is not a number"),
    (b"frame,time,a,a\n0,0.0,0.5,0.2\n", r"w\.csv: names: expression 'a' appears twice"),
])
def test_csv_damage(tmp_path, text, message):
    p = tmp_path / "w.csv"
    p.write_bytes(text)
    with pytest.raises(FacebankError, match=message):
        read_weights(p)


@pytest.mark.parametrize("doc, message", [
    ({"names": ["a"], "times": [0.0, 0.1], "weights": [[0.1], [float("nan")]]}, r"w\.json: frame 1: weight 'a' is nan"),
    ({"names": ["a"], "times": [0.1, 0.0], "weights": [[0.1], [0.2]]}, r"w\.json: frame 1: time 0 s does not follow"),
    ({"names": [1], "times": [0.0], "weights": [[0.1]]}, r"w\.json: field 'names' must hold strings"),
    ({"names": ["a"], "times": [0.0], "weights": [["x"]]}, r"w\.json: 'times' and 'weights' must hold numbers"),
    ({"names": ["a"], "times": [0.0], "weights": [[10 ** 400]]}, r"w\.json: 'times' and 'weights' must hold numbers"),
])
def test_json_damage(tmp_path, doc, message):
    p = tmp_path / "w.json"
    p.write_text(json.dumps({"format": "facebank.weights", "version": 1, **doc}))
    with pytest.raises(FacebankError, match=message):
        read_weights(p)


def test_json_nested_too_deep(tmp_path):
    p = tmp_path / "w.json"
    p.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(FacebankError, match=r"w\.json: not a weights file \(JSON nested too deeply\)"):
        read_weights(p)
