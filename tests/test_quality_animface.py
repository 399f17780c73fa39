"""Issue 10's done-when numbers on the shared AnimFace takes, each take solved with registration and
calibration fitted on the OTHER take only (benchmarks/quality.py runs the same protocol and prints them).

The test take goes through the one frame pipeline with the example character's own options, i.e. what
``facebank solve examples/animface-ict-character.toml TAKE`` does."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def protocol(ict_dir, animface_dir):
    spec = importlib.util.spec_from_file_location("facebank_benchmark_quality", REPO / "benchmarks" / "quality.py")
    quality = importlib.util.module_from_spec(spec)
    sys.modules["facebank_benchmark_quality"] = quality  # dataclasses look their module up here
    spec.loader.exec_module(quality)
    return quality.run_protocol(ict_dir.parent, verbose=False)


def test_cheeks_calibrated_on_eyebrows(protocol):
    m, s, _ = protocol["CheeksMoCap"]
    # measured 1.596 with the ratio prior centred on the performer's typical ratio (1.614 centred on 1)
    assert m["residual_mm"] <= 1.6
    assert m["pegged"] <= 0.30
    assert m["eye_brow_mass"] <= 0.7
    assert m["jawOpen_corr"] >= 0.9  # jawOpen follows the chin's drop
    assert np.all((s.weights >= s.lo - 1e-9) & (s.weights <= s.hi + 1e-9))


def test_eyebrows_calibrated_on_cheeks(protocol):
    m, _, _ = protocol["EyebrowsMoCap"]
    assert m["residual_mm"] <= 1.25
    assert m["pegged"] <= 0.25
    assert m["jaw_mass"] <= 0.10
    assert m["eyeWide_L"] <= 0.25 and m["eyeWide_R"] <= 0.25


def test_the_right_shape_families(protocol):
    """A brow take is carried by brow shapes, a cheek take by mouth/cheek shapes."""
    for take, family, other in (("EyebrowsMoCap", ("brow",), ("jaw", "mouth")),
                                ("CheeksMoCap", ("mouth", "cheek", "jaw"), ("brow",))):
        _, s, _ = protocol[take]
        mass = np.abs(s.weights).sum(axis=0)
        fam = sum(v for n, v in zip(s.names, mass) if n.startswith(family))
        oth = sum(v for n, v in zip(s.names, mass) if n.startswith(other))
        assert fam > 3 * oth, (take, fam, oth)


def test_residual_floor_of_the_design(protocol):
    """The least-constrained per-frame fit of the same design (w >= lo only, no L1, no upper bound) is a
    floor no solve option goes under: the protocol sits within 0.06 mm of it (benchmarks/quality.py)."""
    quality = sys.modules["facebank_benchmark_quality"]
    for take in ("CheeksMoCap", "EyebrowsMoCap"):
        m, s, _ = protocol[take]
        lo_only, free = quality.floor(s)
        assert free <= lo_only <= m["residual_mm"]
        assert m["residual_mm"] - lo_only < 0.1
