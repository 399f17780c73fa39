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
    ("mm", "1\t0\t1\t2\t3\t4\t5\t6\n", r"x\.trc: header NumFrames declares 2 frames, the file has 1 rows"),
    ("mm", "1\t0\t1\t2\t3\t4\t5\t6\n2\tnan\t1\t2\t3\t4\t5\t6\n", r"x\.trc: row 2 \(Time\): nan, expected a finite"),
    ("mm", "1\t0.1\t1\t2\t3\t4\t5\t6\n2\t0.05\t1\t2\t3\t4\t5\t6\n",
     r"x\.trc: row 2 \(Time\): 0.05 s does not follow 0.1 s, expected increasing times"),
    ("mm", "1\t0\t1\t2\t3\t4\t5\t6\n2\t0.1\t1\t2\t3\t4\t5\n", r"x\.trc: line 8 has 7 columns, expected 8"),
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


TRC_OK = "1\t0\t1\t2\t3\t4\t5\t6\n2\t0.016667\t7\t8\t9\t10\t11\t12\n"


def test_trc_never_valid_marker_is_a_gap_with_a_warning(tmp_path):
    p = tmp_path / "x.trc"
    p.write_text(HEADER.format(units="mm") + "1\t0\t1\t2\t3\t\t\t\n2\t0.016667\t1\t2\t3\t\t\t\n")
    with pytest.warns(UserWarning, match=r"x\.trc: 1 marker\(s\) have no valid sample in any frame \(first: B\)"):
        take = read_trc(p)
    assert np.isnan(take.positions[:, 1]).all() and np.isfinite(take.positions[:, 0]).all()


def test_trc_rows_cut_by_whole_markers_read_as_gaps_with_a_warning(tmp_path):
    p = tmp_path / "x.trc"
    p.write_text(HEADER.format(units="mm") + "1\t0\t1\t2\t3\t4\t5\t6\n2\t0.016667\t7\t8\t9\n")
    with pytest.warns(UserWarning, match=r"x\.trc: 1 row\(s\) stop before the last marker \(first: line 8\)"):
        take = read_trc(p)
    assert np.isnan(take.positions[1, 1]).all()


def test_trc_more_rows_than_numframes_warns(tmp_path):
    p = tmp_path / "x.trc"
    p.write_text(HEADER.format(units="mm") + TRC_OK + "3\t0.033333\t1\t2\t3\t4\t5\t6\n")
    with pytest.warns(UserWarning, match=r"NumFrames declares 2 frames, the file has 3 rows"):
        assert read_trc(p).n_frames == 3


def _expected_ok(take):
    np.testing.assert_array_equal(take.positions.reshape(2, 6), [[1, 2, 3, 4, 5, 6], [7, 8, 9, 10, 11, 12]])
    assert take.names == ("A", "B") and take.rate == 60.0 and take.units == "mm"
    np.testing.assert_allclose(take.times, [0, 1 / 60], atol=1e-6)


def test_trc_tab_padded_header_values(tmp_path):
    """Two OpenSim/pyomeca files pad the header values with tabs (and spaces)."""
    p = tmp_path / "pad.trc"
    p.write_text("PathFileType\t4\t(X/Y/Z)\tpad.trc\n"
                 "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\t\n"
                 "60.00 \t\t60.00\t2\t\t2\tmm\t\t\n"
                 "Frame#\tTime\tA\t\t\tB\t\t\t\n\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n\n" + TRC_OK)
    _expected_ok(read_trc(p))


def test_trc_comma_separated_and_no_blank_line(tmp_path):
    p = tmp_path / "comma.trc"
    p.write_text("PathFileType,4,(X/Y/Z),comma.trc\n"
                 "DataRate,CameraRate,NumFrames,NumMarkers,Units,OrigDataRate,OrigDataStartFrame,OrigNumFrames\n"
                 "60,60,2,2,millimeters,60,1,2\n"
                 "Frame#,Time,A,,,B,,\n,,X1,Y1,Z1,X2,Y2,Z2\n" + TRC_OK.replace("\t", ","))
    _expected_ok(read_trc(p))


def test_trc_header_key_value_mismatch_and_absurd_rate(tmp_path):
    p = tmp_path / "x.trc"
    p.write_text(HEADER.format(units="mm").replace("60\t60\t2", "60\t2") + TRC_OK)
    with pytest.raises(FacebankError, match=r"x\.trc: header line 2 has 5 keys, line 3 has 4 values"):
        read_trc(p)
    p.write_text(HEADER.format(units="mm").replace("60\t60\t2", "1e-30\t60\t2") + TRC_OK)
    with pytest.raises(FacebankError, match=r"x\.trc: header DataRate is 1e-30, expected a frame rate between"):
        read_trc(p)


@pytest.mark.parametrize("text, message", [
    ("# units=mm rate=6.0.1\nframe,time,A_x,A_y,A_z\n0,0,1,2,3\n", r"c\.csv: line 1: rate='6\.0\.1' is not a number"),
    ("# units=mm rate=1e-30\nframe,time,A_x,A_y,A_z\n0,0,1,2,3\n", r"c\.csv: line 1: rate=1e-30, expected a frame rate"),
    ("# units=mm rate=60\nframe,time,A_x,A_y,A_z\n0,nan,1,2,3\n", r"c\.csv: line 3, column 'time': 'nan', expected a finite"),
    ("# units=mm rate=60\nframe,time,A_x,A_y,A_z\n0,0.1,1,2,3\n1,0.1,1,2,3\n",
     r"c\.csv: line 4, column 'time': 0.1 s does not follow 0.1 s, expected increasing times"),
    ("# units=mm rate=60\nframe,time,A_x,A_y,A_z\n0,0,1,inf,3\n", r"c\.csv: line 3, column 'A_y': 'inf', expected a finite"),
    (b"# units=mm rate=60\nframe,time,A_x,A_y,A_z\n0,0,1,\xff2,3\n", "c\\.csv: line 3, column 'A_y': '\u00ff2' is not a number"),
    ("# units=mm rate=60\nframe,time,A_x,A_y,A_z,A_x,A_y,A_z\n0,0,1,2,3,4,5,6\n", r"c\.csv: header: marker 'A' appears twice"),
])
def test_csv_damage_is_refused(tmp_path, text, message):
    p = tmp_path / "c.csv"
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(FacebankError, match=message):
        read_csv_take(p)


def test_latin1_marker_names_keep_their_letters(tmp_path):
    p = tmp_path / "x.trc"
    p.write_bytes((HEADER.format(units="mm").replace("\tA\t", "\tM\u00e2choire\t") + TRC_OK).encode("latin-1"))
    with pytest.warns(UserWarning, match=r"x\.trc: byte \d+ is not UTF-8; the file is read as Latin-1"):
        take = read_trc(p)
    assert take.names == ("M\u00e2choire", "B")


def test_a_folder_is_not_a_take(tmp_path):
    (tmp_path / "dir.trc").mkdir()
    with pytest.raises(FacebankError, match=r"dir\.trc: not a regular file"):
        read_take(tmp_path / "dir.trc")
