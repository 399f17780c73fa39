"""C3D reader: cross-checked against ezc3d and the TRC of the same take; long takes; bad files."""

from __future__ import annotations

import struct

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


def test_all_nan_marker_is_refused(tmp_path):
    pos = np.ones((10, 2, 3), np.float32)
    pos[:, 1] = np.nan
    path = write_c3d(tmp_path / "dead.c3d", Take(names=("ok", "dead"), positions=pos, rate=60.0))
    with pytest.raises(FacebankError, match=r"dead\.c3d: .*'dead' has no valid sample"):
        read_c3d(path)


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
