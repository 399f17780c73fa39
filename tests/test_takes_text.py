"""TRC and CSV takes: real AnimFace data, gaps, units, and error messages for bad files."""

from __future__ import annotations

import numpy as np
import pytest

from facebank import FacebankError, Take, read_take
from facebank.formats.csvtake import read_csv_take, write_csv_take
from facebank.formats.trc import read_trc, write_trc


def _take(t=5, k=3, seed=0):
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(t, k, 3)) * 10
    pos[2, 1] = np.nan
    return Take(names=tuple(f"M{i}" for i in range(k)), positions=pos, rate=60.0, units="mm")


def test_trc_round_trip_with_gap(tmp_path):
    take = _take()
    back = read_trc(write_trc(tmp_path / "t.trc", take))
    assert back.names == take.names and back.rate == 60.0 and back.units == "mm"
    np.testing.assert_allclose(back.positions, take.positions, atol=1e-4)
    assert not back.mask[2, 1] and back.mask.sum() == take.mask.sum()


def test_csv_round_trip_and_units(tmp_path):
    take = _take()
    back = read_csv_take(write_csv_take(tmp_path / "t.csv", take))
    np.testing.assert_allclose(back.positions, take.positions, rtol=1e-5, atol=1e-4)
    cm = back.to_units("cm")
    np.testing.assert_allclose(cm.positions, take.positions / 10, rtol=1e-5, atol=1e-5)


def test_animface_trc(animface_dir):
    take = read_take(animface_dir / "CheeksMoCap.trc")
    assert take.positions.shape == (1499, 41, 3)
    assert take.rate == 60 and take.units == "mm" and take.mask.all()
    assert "Mouth_Lend" in take.names and "ForeHead_M" in take.names
    eb = read_take(animface_dir / "EyebrowsMoCap.trc")
    assert eb.positions.shape == (902, 41, 3)


HEADER = ("PathFileType\t4\t(X/Y/Z)\tx.trc\n"
          "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\n"
          "60\t60\t2\t2\t{units}\n"
          "Frame#\tTime\tA\t\t\tB\t\t\t\n"
          "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n\n")


@pytest.mark.parametrize("units, rows, message", [
    ("mm", "1\t0\t1\t2\t3\t4\t5\t6\t7\t8\t9\n", r"x\.trc: line 7 has 3 markers' columns, the header declares 2"),
    ("mm", "1\t0\t1\t2\tabc\t4\t5\t6\n", r"x\.trc: line 7, column 5 \(marker A Z\): 'abc' is not a number"),
    ("mm", "1\t0\t1\t2\n", r"x\.trc: line 7 has 4 columns, expected 8"),
    ("parsecs", "1\t0\t1\t2\t3\t4\t5\t6\n", r"x\.trc: header Units 'parsecs'"),
    ("mm", "", r"x\.trc: no frames after the header"),
    ("mm", "1\t0\t1\t2\t3\t\t\t\n2\t0.1\t1\t2\t3\t\t\t\n", r"x\.trc: marker B has no valid sample"),
])
def test_trc_errors(tmp_path, units, rows, message):
    p = tmp_path / "x.trc"
    p.write_text(HEADER.format(units=units) + rows)
    with pytest.raises(FacebankError, match=message):
        read_trc(p)


def test_csv_errors(tmp_path):
    p = tmp_path / "c.csv"
    p.write_text("frame,time,A_x,A_y,A_z\n0,0,1,2,3\n")
    with pytest.raises(FacebankError, match=r"c\.csv: units unknown"):
        read_csv_take(p)
    p.write_text("# units=mm rate=60\nframe,time,A_x,A_y,A_z\n0,0,1,2\n")
    with pytest.raises(FacebankError, match=r"c\.csv: line 3 has 4 columns, the header has 5"):
        read_csv_take(p)
    p.write_text("# units=mm rate=60\nframe,time,A_x,A_y,A_z\n0,0,1,x,3\n")
    with pytest.raises(FacebankError, match=r"c\.csv: line 3, column 'A_y': 'x' is not a number"):
        read_csv_take(p)
    p.write_text("# units=mm\nframe,time,A_x,A_q,A_z\n0,0,1,2,3\n")
    with pytest.raises(FacebankError, match=r"header columns \['A_x', 'A_q', 'A_z'\] should be"):
        read_csv_take(p)


def test_unknown_extension_and_missing_file(tmp_path):
    with pytest.raises(FacebankError, match="no such file"):
        read_take(tmp_path / "nope.trc")
    (tmp_path / "a.bvh").write_text("x")
    with pytest.raises(FacebankError, match=r"a\.bvh: unknown take format '\.bvh'"):
        read_take(tmp_path / "a.bvh")


def test_take_validation():
    with pytest.raises(FacebankError, match="no frames"):
        Take(names=("a",), positions=np.zeros((0, 1, 3)), rate=60)
    with pytest.raises(FacebankError, match="frame rate must be > 0"):
        Take(names=("a",), positions=np.zeros((2, 1, 3)), rate=0)
    with pytest.raises(FacebankError, match="marker name 'a' appears twice"):
        Take(names=("a", "a"), positions=np.zeros((2, 2, 3)), rate=60)
