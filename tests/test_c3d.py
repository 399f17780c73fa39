"""C3D reader: cross-checked against ezc3d and the TRC of the same take; long takes; bad files."""

from __future__ import annotations

import struct
import warnings

import numpy as np
import pytest

ezc3d = pytest.importorskip("ezc3d")

from facebank.errors import FacebankError  # noqa: E402
from facebank.formats.c3d import read_c3d, read_c3d_parameters, write_c3d  # noqa: E402
from facebank.take import Take  # noqa: E402


def _ezc3d_points(path) -> np.ndarray:
    c = ezc3d.c3d(str(path))
    return np.asarray(c["data"]["points"])[:3].transpose(2, 1, 0)


def _random_take(t=50, k=5, seed=0, gaps=True, units="mm") -> Take:
    rng = np.random.default_rng(seed)
    pos = (rng.standard_normal((t, k, 3)) * 40).astype(np.float32)
    if gaps:
        pos[rng.random((t, k)) < 0.1] = np.nan
        pos[0] = np.abs(pos[0]) + 1  # every marker valid at least once
    return Take(names=tuple(f"mk{i}" for i in range(k)), positions=pos, rate=120.0, units=units)


def _data_offset(raw: bytes) -> int:
    return (struct.unpack_from("<H", raw, 16)[0] - 1) * 512


@pytest.mark.parametrize("stem", ["CheeksMoCap", "EyebrowsMoCap"])
def test_animface_c3d_matches_trc_and_ezc3d(animface_dir, stem):
    from facebank.formats.trc import read_trc

    c3d = read_c3d(animface_dir / f"{stem}.c3d")
    trc = read_trc(animface_dir / f"{stem}.trc")
    assert c3d.names == trc.names and len(c3d.names) == 41
    assert c3d.rate == trc.rate == 60.0
    assert c3d.units == trc.units == "mm"
    assert c3d.n_frames == {"CheeksMoCap": 1499, "EyebrowsMoCap": 902}[stem]
    np.testing.assert_array_equal(c3d.positions, trc.positions)
    np.testing.assert_allclose(c3d.times, trc.times, atol=1e-5)
    np.testing.assert_array_equal(c3d.positions, _ezc3d_points(animface_dir / f"{stem}.c3d").astype(np.float32))


def test_roundtrip_with_gaps_matches_ezc3d(tmp_path):
    take = _random_take()
    path = write_c3d(tmp_path / "gaps.c3d", take)
    got = read_c3d(path)
    assert got.names == take.names and got.rate == 120.0 and got.units == "mm"
    np.testing.assert_array_equal(got.positions, take.positions)
    ref = _ezc3d_points(path)
    np.testing.assert_array_equal(np.isnan(got.positions), np.isnan(ref))
    np.testing.assert_array_equal(got.positions, ref.astype(np.float32))


def test_negative_residual_is_a_gap_even_with_coordinates(tmp_path):
    take = _random_take(gaps=False)
    path = write_c3d(tmp_path / "r.c3d", take)
    raw = bytearray(path.read_bytes())
    off = _data_offset(raw) + (3 * 5 + 2) * 16  # frame 3, marker 2
    struct.pack_into("<f", raw, off + 12, -1.0)
    path.write_bytes(bytes(raw))
    got = read_c3d(path)
    assert np.isnan(got.positions[3, 2]).all()
    assert np.isfinite(np.delete(got.positions.reshape(-1, 3), 3 * 5 + 2, axis=0)).all()
    assert np.isnan(_ezc3d_points(path)[3, 2]).all()


def test_units_parameter_and_conversion(tmp_path):
    take = _random_take(gaps=False, units="cm")
    path = write_c3d(tmp_path / "cm.c3d", take)
    got = read_c3d(path)
    assert got.units == "cm"
    np.testing.assert_array_equal(got.positions, take.positions)
    mm = read_c3d(path, units="mm")
    np.testing.assert_allclose(mm.positions, take.positions * 10, rtol=1e-6)


def test_more_than_255_labels_use_labels2(tmp_path):
    take = _random_take(t=3, k=300, gaps=False)
    path = write_c3d(tmp_path / "many.c3d", take)
    params = read_c3d_parameters(path)
    assert ("POINT", "LABELS2") in params
    got = read_c3d(path)
    assert got.names == take.names


def test_long_take_beyond_16_bit_count(tmp_path):
    t = 100_000
    rng = np.random.default_rng(1)
    pos = rng.uniform(1, 2, (t, 1, 3)).astype(np.float32)
    take = Take(names=("a",), positions=pos, rate=1000.0)
    path = write_c3d(tmp_path / "long.c3d", take)
    assert _ezc3d_points(path).shape[0] == 65535  # ezc3d stops at the 16-bit count
    got = read_c3d(path)
    assert got.n_frames == t
    np.testing.assert_array_equal(got.positions, pos)


def test_long_take_through_trial_fields(tmp_path):
    """The 32-bit TRIAL:ACTUAL_END_FIELD wins over the saturated 16-bit count, even with a ragged tail."""
    t = 70_000
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["LABELS"]["value"] = ["a"]
    c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
    pts = np.ones((4, 1, t))
    pts[0, 0] = np.arange(t)
    c["data"]["points"] = pts
    c.add_parameter("TRIAL", "ACTUAL_START_FIELD", [1, 0])
    c.add_parameter("TRIAL", "ACTUAL_END_FIELD", [t & 0xFFFF, t >> 16])
    path = tmp_path / "trial.c3d"
    c.write(str(path))
    with open(path, "ab") as fh:
        fh.write(b"\x01\x02\x03")
    got = read_c3d(path)
    assert got.n_frames == t
    np.testing.assert_array_equal(got.positions[:, 0, 0], np.arange(t, dtype=np.float32))


def test_saturated_count_with_ragged_tail_is_refused(tmp_path):
    t = 70_000
    pos = np.ones((t, 1, 3), np.float32)
    path = write_c3d(tmp_path / "ragged.c3d", Take(names=("a",), positions=pos, rate=100.0))
    with open(path, "ab") as fh:
        fh.write(b"\x01\x02\x03")
    with pytest.raises(FacebankError, match=r"ragged\.c3d: POINT:FRAMES: .*saturated.*cannot tell"):
        read_c3d(path)


def test_truncated_data_is_refused(tmp_path):
    take = _random_take(t=200, k=4, gaps=False)
    path = write_c3d(tmp_path / "cut.c3d", take)
    raw = path.read_bytes()
    path.write_bytes(raw[:_data_offset(raw) + 100 * 4 * 16 + 7])
    with pytest.raises(FacebankError, match=r"cut\.c3d: POINT:FRAMES: declares 200 frames.*only 100"):
        read_c3d(path)


def test_truncated_header_and_parameters(tmp_path):
    path = write_c3d(tmp_path / "h.c3d", _random_take(gaps=False))
    raw = path.read_bytes()
    short = tmp_path / "short.c3d"
    short.write_bytes(raw[:300])
    with pytest.raises(FacebankError, match=r"short\.c3d: header: expected a 512-byte header"):
        read_c3d(short)
    noparam = tmp_path / "noparam.c3d"
    noparam.write_bytes(raw[:512])
    with pytest.raises(FacebankError, match=r"noparam\.c3d: parameter section"):
        read_c3d(noparam)


def test_not_a_c3d_file(tmp_path):
    path = tmp_path / "junk.c3d"
    path.write_bytes(b"hello" * 200)
    with pytest.raises(FacebankError, match=r"junk\.c3d: header: byte 2 .* expected 0x50"):
        read_c3d(path)


def test_corrupt_parameter_record(tmp_path):
    path = write_c3d(tmp_path / "bad.c3d", _random_take(gaps=False))
    raw = bytearray(path.read_bytes())
    pstart = (raw[0] - 1) * 512
    raw[pstart + 3] = 99  # processor type
    path.write_bytes(bytes(raw))
    with pytest.raises(FacebankError, match=r"bad\.c3d: parameter section: processor type 99"):
        read_c3d(path)


def test_never_valid_marker_is_kept_as_gaps_with_a_warning(tmp_path):
    """Real class: a marker with no valid sample in any frame (4 files of the public corpus)."""
    pos = np.ones((10, 2, 3), np.float32)
    pos[:, 1] = np.nan
    path = write_c3d(tmp_path / "dead.c3d", Take(names=("ok", "dead"), positions=pos, rate=60.0))
    with pytest.warns(UserWarning, match=r"dead\.c3d: 1 marker\(s\) have no valid sample in any of the 10 "
                                         r"frames \('dead'\); kept as gaps"):
        got = read_c3d(path)
    assert got.names == ("ok", "dead") and np.isnan(got.positions[:, 1]).all()
    np.testing.assert_array_equal(got.positions, _ezc3d_points(path).astype(np.float32))


def test_empty_take_is_refused(tmp_path):
    path = write_c3d(tmp_path / "one.c3d", _random_take(t=1, k=2, gaps=False))
    raw = bytearray(path.read_bytes())
    p = read_c3d_parameters(path)[("POINT", "FRAMES")]
    struct.pack_into("<h", raw, p.offset, 0)
    struct.pack_into("<HH", raw, 6, 1, 0)  # header first frame 1, last frame 0
    path.write_bytes(bytes(raw[:_data_offset(raw)]))
    with pytest.raises(FacebankError, match=r"one\.c3d: POINT:FRAMES: the file has no frames"):
        read_c3d(path)


def _to_int16(path, scale=0.01):
    """Rewrite a float C3D as the scaled-int16 format (the layout older systems write)."""
    raw = bytearray(path.read_bytes())
    params = read_c3d_parameters(path)
    k = int(params[("POINT", "USED")].value[0])
    t = int(params[("POINT", "FRAMES")].value[0])
    struct.pack_into("<f", raw, params[("POINT", "SCALE")].offset, scale)
    struct.pack_into("<f", raw, 12, scale)
    off = _data_offset(raw)
    data = np.frombuffer(bytes(raw), "<f4", count=t * k * 4, offset=off).reshape(t, k, 4)
    ints = np.zeros((t, k, 4), "<i2")
    xyz = np.nan_to_num(data[..., :3]) / scale
    ints[..., :3] = np.round(xyz).astype("<i2")
    ints[..., 3] = np.where((data[..., 3] < 0) | np.isnan(data[..., :3]).any(-1), -1, 0)
    body = ints.tobytes()
    body += b"\0" * (-len(body) % 512)
    path.write_bytes(bytes(raw[:off]) + body)


def test_int16_format_matches_ezc3d(tmp_path):
    take = _random_take(t=40, k=6)
    path = write_c3d(tmp_path / "int.c3d", take)
    _to_int16(path)
    got = read_c3d(path)
    ref = _ezc3d_points(path)
    np.testing.assert_array_equal(np.isnan(got.positions), np.isnan(take.positions))
    np.testing.assert_allclose(got.positions, ref, atol=1e-5, equal_nan=True)
    np.testing.assert_allclose(got.positions, take.positions, atol=0.006, equal_nan=True)


def _ieee_to_dec(b: bytes) -> bytes:
    f = np.frombuffer(b, "<f4") * np.float32(4.0)
    return f.astype("<f4").view("<u2").reshape(-1, 2)[:, ::-1].tobytes()


def test_dec_processor_floats(tmp_path):
    take = _random_take(t=30, k=3)
    path = write_c3d(tmp_path / "dec.c3d", take)
    raw = bytearray(path.read_bytes())
    params = read_c3d_parameters(path)
    for p in params.values():
        if p.type == 4:
            n = 4 * int(np.prod(p.dims) if p.dims else 1)
            raw[p.offset:p.offset + n] = _ieee_to_dec(bytes(raw[p.offset:p.offset + n]))
    for word in (7, 11):
        o = 2 * (word - 1)
        raw[o:o + 4] = _ieee_to_dec(bytes(raw[o:o + 4]))
    off = _data_offset(raw)
    n = take.n_frames * take.n_markers * 16
    raw[off:off + n] = _ieee_to_dec(bytes(raw[off:off + n]))
    raw[(raw[0] - 1) * 512 + 3] = 85
    path.write_bytes(bytes(raw))
    got = read_c3d(path)
    assert got.rate == 120.0
    np.testing.assert_allclose(got.positions, take.positions, rtol=1e-6, equal_nan=True)


# ---------------------------------------------------------------------------------------------------
# the classes of real files the references read, and damage that must not read silently

def _ezc3d_file(path, labels, t=12, analog_channels=0, seed=0):
    rng = np.random.default_rng(seed)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [60.0]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(labels)
    pts = np.ones((4, len(labels), t))
    pts[:3] = rng.normal(size=(3, len(labels), t)) * 50
    c["data"]["points"] = pts
    if analog_channels:
        c["parameters"]["ANALOG"]["RATE"]["value"] = [240.0]
        c["parameters"]["ANALOG"]["LABELS"]["value"] = [f"an{i}" for i in range(analog_channels)]
        c["data"]["analogs"] = rng.normal(size=(1, analog_channels, 4 * t))
    c.write(str(path))
    return path


def test_duplicate_and_empty_labels_are_named_deterministically(tmp_path):
    """Real classes: a label used by two points (9 files: RTHI of points 3 and 4), an empty label (1)."""
    path = _ezc3d_file(tmp_path / "dup.c3d", ["LASI", "RASI", "RTHI", "RTHI", "", "RTHI_4"])
    with pytest.warns(UserWarning) as rec:
        got = read_c3d(path)
    assert got.names == ("LASI", "RASI", "RTHI", "RTHI_4_", "point5", "RTHI_4")
    messages = " | ".join(str(w.message) for w in rec)
    assert "POINT:LABELS: 1 point(s) have an empty label (first: point 5)" in messages
    assert "'RTHI' of point 4 (also point 3) -> 'RTHI_4_'" in messages
    np.testing.assert_array_equal(got.positions, _ezc3d_points(path).astype(np.float32))
    with pytest.warns(UserWarning):
        assert read_c3d(path).names == got.names  # the same names every time


def test_parameter_section_longer_than_its_block_count(tmp_path):
    """Real class (5 files): parameter block count too small; the record chain is followed, like ezc3d."""
    path = _ezc3d_file(tmp_path / "blocks.c3d", [f"m{i}" for i in range(8)])
    raw = bytearray(path.read_bytes())
    pstart = (raw[0] - 1) * 512
    assert raw[pstart + 2] >= 2  # ezc3d's section spans several blocks
    raw[pstart + 2] = 1
    path.write_bytes(bytes(raw))
    got = read_c3d(path)
    assert got.names == tuple(f"m{i}" for i in range(8)) and got.rate == 60.0
    np.testing.assert_array_equal(got.positions, _ezc3d_points(path).astype(np.float32))


def test_analog_channels_between_the_points(tmp_path):
    path = _ezc3d_file(tmp_path / "analog.c3d", ["a", "b", "c"], analog_channels=3)
    np.testing.assert_array_equal(read_c3d(path).positions, _ezc3d_points(path).astype(np.float32))


def _patch_param(path, group, name, fmt, value):
    raw = bytearray(path.read_bytes())
    struct.pack_into(fmt, raw, read_c3d_parameters(path)[(group, name)].offset, value)
    path.write_bytes(bytes(raw))


def test_point_used_one_less_than_stored_reads_what_the_data_holds(tmp_path):
    path = _ezc3d_file(tmp_path / "used.c3d", ["a", "b", "c", "d"], t=40)
    want = _ezc3d_points(path).astype(np.float32)
    _patch_param(path, "POINT", "USED", "<h", 3)
    with pytest.warns(UserWarning, match=r"used\.c3d: the file's counts disagree \(POINT:USED 3 vs header word 2 "
                                         r"4\); reading 4 points"):
        got = read_c3d(path)
    np.testing.assert_array_equal(got.positions, want)


def test_point_counts_that_fit_no_reading_are_refused(tmp_path):
    path = _ezc3d_file(tmp_path / "used.c3d", ["a", "b", "c", "d"], t=40)
    _patch_param(path, "POINT", "USED", "<h", 9)
    raw = bytearray(path.read_bytes())
    struct.pack_into("<H", raw, 2, 7)
    path.write_bytes(bytes(raw))
    with pytest.warns(UserWarning, match=r"used\.c3d: the file's counts disagree \(POINT:USED 9 vs header word 2 7\) "
                                         r"and no reading fits the \d+ bytes of data for 40 frames; reading 9 points"):
        with pytest.raises(FacebankError, match=r"used\.c3d: POINT:FRAMES: declares 40 frames of 144 bytes, the file "
                                                r"holds only \d+ complete frames"):
            read_c3d(path)


@pytest.mark.parametrize("off", [1, 2])
def test_header_analog_word_off_by_one_or_two(tmp_path, off):
    path = _ezc3d_file(tmp_path / "w3.c3d", ["a", "b", "c"], t=30)
    want = _ezc3d_points(path).astype(np.float32)
    raw = bytearray(path.read_bytes())
    struct.pack_into("<H", raw, 4, off)  # header word 3: analog words a frame
    path.write_bytes(bytes(raw))
    np.testing.assert_array_equal(_ezc3d_points(path).astype(np.float32), want)  # ezc3d goes by ANALOG:*
    with pytest.warns(UserWarning, match=rf"w3\.c3d: the file's counts disagree \(header word 3 \({off} analog"):
        got = read_c3d(path)
    np.testing.assert_array_equal(got.positions, want)


def test_absurd_rate(tmp_path):
    path = _ezc3d_file(tmp_path / "rate.c3d", ["a", "b"])
    _patch_param(path, "POINT", "RATE", "<f", 1e-30)
    with pytest.warns(UserWarning, match=r"rate\.c3d: POINT:RATE is 1e-30, outside 0.01\.\.1e\+06 Hz; using the "
                                         r"header's 60 Hz"):
        assert read_c3d(path).rate == 60.0
    raw = bytearray(path.read_bytes())
    struct.pack_into("<f", raw, 20, 1e-30)  # header word 11 too
    path.write_bytes(bytes(raw))
    with pytest.raises(FacebankError, match=r"rate\.c3d: POINT:RATE: 1e-30 Hz \(header word 11: 1e-30\), expected "
                                            r"a frame rate between 0.01 and 1e\+06 Hz"):
        read_c3d(path)


def test_nan_frame_count_parameter_is_a_clean_error(tmp_path):
    path = _ezc3d_file(tmp_path / "frames.c3d", ["a"])
    raw = bytearray(path.read_bytes())
    # retype POINT:FRAMES (int16, no dimensions) as a float holding NaN
    fr = read_c3d_parameters(path)[("POINT", "FRAMES")]
    assert fr.type == 2 and fr.dims == ()
    raw[fr.offset - 2] = 4  # type byte: float
    struct.pack_into("<f", raw, fr.offset, float("nan"))
    path.write_bytes(bytes(raw))
    with pytest.raises(FacebankError, match=r"frames\.c3d: POINT:FRAMES: nan, expected a whole number >= 0"):
        read_c3d(path)


def test_four_letter_unit_spelling_reads_with_a_warning(tmp_path):
    """Two public samples store POINT:UNITS as 'mete' (4 characters); ezc3d reads them, facebank refused them."""
    path = _ezc3d_file(tmp_path / "mete.c3d", ["a", "b"])
    c = ezc3d.c3d(str(path))
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mete"]
    c.write(str(path))
    want = _ezc3d_points(path).astype(np.float32)
    with pytest.warns(UserWarning, match=r"mete\.c3d: POINT:UNITS is 'mete', read as 'm' \(the start of a unit's name\)"):
        got = read_c3d(path)
    assert got.units == "m"
    np.testing.assert_array_equal(got.positions, want)
    for spelling, unit in (("millimeters", "mm"), ("MM", "mm"), ("cent", "cm")):
        c["parameters"]["POINT"]["UNITS"]["value"] = [spelling]
        c.write(str(path))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert read_c3d(path).units == unit
        assert bool(caught) == (spelling == "cent")
    c["parameters"]["POINT"]["UNITS"]["value"] = ["me"]  # too short to tell metres from millimetres
    c.write(str(path))
    with pytest.raises(FacebankError, match=r"mete\.c3d: POINT:UNITS: unknown units 'me'"):
        read_c3d(path)


@pytest.mark.parametrize("keep", [1, 8, 15])
def test_incomplete_last_frame_reads_the_complete_frames_with_a_warning(tmp_path, keep):
    """Two public samples end partway through their last frame; the c3d package reads the complete ones."""
    take = _random_take(t=30, k=4, gaps=False)
    path = write_c3d(tmp_path / "tail.c3d", take)
    raw = path.read_bytes()
    frame = 4 * 4 * 4  # 4 points of 4 float32 words
    path.write_bytes(raw[:_data_offset(raw) + 29 * frame + keep])
    with pytest.warns(UserWarning, match=rf"tail\.c3d: POINT:FRAMES: declares 30 frames of 64 bytes, the last one is "
                                         rf"incomplete \({keep} bytes\); the 29 complete frames are read"):
        got = read_c3d(path)
    np.testing.assert_array_equal(got.positions, take.positions[:29])
    path.write_bytes(raw[:_data_offset(raw) + 28 * frame + keep])  # two frames short: truncated
    with pytest.raises(FacebankError, match=r"tail\.c3d: POINT:FRAMES: declares 30 frames.*only 28 complete"):
        read_c3d(path)
