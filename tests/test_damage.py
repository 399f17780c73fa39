"""Damage that readers once took silently, one class a test: each is refused or warned, naming the file, the
field and what was expected (issue 24). Every test here failed before its fix."""

from __future__ import annotations

import struct
import warnings

import numpy as np
import pytest

from facebank.errors import FacebankError
from facebank.take import Take


def _take(t=8, k=3, seed=0, rate=60.0):
    rng = np.random.default_rng(seed)
    pos = (rng.normal(size=(t, k, 3)) * 20).astype(np.float32)
    return Take(names=tuple(f"M{i}" for i in range(k)), positions=pos, rate=rate, units="mm")


def _read_quietly(read, path):
    """(result or None, the FacebankError or None, the warnings' messages)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            return read(path), None, [str(w.message) for w in caught]
        except FacebankError as exc:
            return None, exc, [str(w.message) for w in caught]


# ---------------------------------------------------------------------------------------------------
# a file cut in the middle of its last record

def _trc(p, take):
    from facebank.formats.trc import write_trc

    return write_trc(p, take)


def _csv(p, take):
    from facebank.formats.csvtake import write_csv_take

    return write_csv_take(p, take)


def _weights(p, take):
    from facebank.formats.weights import write_weights_csv

    w = np.random.default_rng(1).random((take.n_frames, 3))
    return write_weights_csv(p, ["a", "b", "c"], take.times, w)


def _read_take(p):
    from facebank.formats import read_take

    return read_take(p)


def _read_weights(p):
    from facebank.formats.weights import read_weights

    return read_weights(p)


def _values(got):
    return got.positions if isinstance(got, Take) else got[2]


@pytest.mark.parametrize("write, read, suffix", [(_trc, _read_take, ".trc"), (_csv, _read_take, ".csv"),
                                                 (_weights, _read_weights, ".csv")], ids=["trc", "csv", "weights"])
def test_a_file_cut_inside_its_last_record_is_never_read_silently(tmp_path, write, read, suffix):
    """Cut at every byte of the last line: refused, or the line dropped with a warning, or (cut after its last
    digit) read equal. Before: the shortened last number was read as data (1.23456 -> 1.2)."""
    src = write(tmp_path / f"whole{suffix}", _take())
    raw = src.read_bytes()
    whole = _values(read(src))
    start = raw.rstrip(b"\n").rfind(b"\n") + 1
    warned = 0
    for cut in range(start + 1, len(raw) - 1):
        p = tmp_path / f"cut{suffix}"
        p.write_bytes(raw[:cut])
        got, err, msgs = _read_quietly(read, p)
        cut_seen = any("(the last) is cut off: the file ends without a line end" in m for m in msgs)
        warned += cut_seen
        if err is not None:  # TRC: NumFrames then declares one frame more than the file holds
            assert str(p) in str(err)
            continue
        vals = _values(got)
        if msgs:
            assert cut_seen, msgs
            np.testing.assert_array_equal(vals, whole[:len(vals)])
            assert len(vals) == len(whole) - 1
        else:  # only a line whose last number is whole reads silently
            assert raw[cut - 1:cut].isdigit() and raw[cut:cut + 1] == b"\n", (cut, raw[start:cut])
            np.testing.assert_array_equal(vals, whole)
    assert warned > 5


def test_trc_cut_with_numframes_is_refused_after_the_warning(tmp_path):
    src = _trc(tmp_path / "t.trc", _take())
    raw = src.read_bytes()
    src.write_bytes(raw[:-4])  # "-12.34567\n" -> "-12.345"
    with pytest.warns(UserWarning, match=r"t\.trc: line 14 \(the last\) is cut off: .*its last number '-?\d+\.\d{2}' "
                                         r"has 2 digits after the point, that column's other rows 5"), \
            pytest.raises(FacebankError, match=r"t\.trc: header NumFrames declares 8 frames, the file has 7 rows"):
        _read_take(src)


# ---------------------------------------------------------------------------------------------------
# a declared rate against the Time column

def test_trc_datarate_against_the_time_column(tmp_path):
    p = _trc(tmp_path / "r.trc", _take(rate=60.0))
    lines = p.read_text().split("\n")
    lines[2] = lines[2].replace("60.00", "120.00", 1)
    p.write_text("\n".join(lines))
    with pytest.warns(UserWarning, match=r"r\.trc: header DataRate declares 120 Hz, the Time column steps at 60 Hz"):
        take = _read_take(p)
    assert abs(take.rate - 60.0) < 1e-3


def test_csv_rate_against_the_time_column(tmp_path):
    p = _csv(tmp_path / "r.csv", _take(rate=60.0))
    p.write_text(p.read_text().replace("rate=60", "rate=30", 1))
    with pytest.warns(UserWarning, match=r"r\.csv: line 1: rate= declares 30 Hz, the Time column steps at 60 Hz"):
        take = _read_take(p)
    assert abs(take.rate - 60.0) < 1e-3


def test_rates_that_agree_read_without_a_warning(tmp_path):
    for p in (_trc(tmp_path / "a.trc", _take(rate=59.94)), _csv(tmp_path / "a.csv", _take(rate=120.0))):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            _read_take(p)


# ---------------------------------------------------------------------------------------------------
# C3D: POINT:RATE against header word 11, header words 4-5 against POINT:FRAMES and the data

def test_c3d_point_rate_against_the_header_rate(tmp_path):
    pytest.importorskip("ezc3d")
    from facebank.formats.c3d import write_c3d

    p = write_c3d(tmp_path / "r.c3d", _take(rate=60.0))
    raw = bytearray(p.read_bytes())
    struct.pack_into("<f", raw, 20, 120.0)  # header word 11
    p.write_bytes(bytes(raw))
    with pytest.warns(UserWarning, match=r"r\.c3d: POINT:RATE is 60 Hz, header word 11 120 Hz"):
        assert _read_take(p).rate == 60.0


def test_c3d_header_last_frame_against_the_data(tmp_path):
    pytest.importorskip("ezc3d")
    from facebank.formats.c3d import write_c3d

    take = _take(t=20)
    p = write_c3d(tmp_path / "f.c3d", take)
    raw = bytearray(p.read_bytes())
    struct.pack_into("<H", raw, 8, 12)  # header word 5: last frame 12 of 20
    p.write_bytes(bytes(raw))
    with pytest.warns(UserWarning, match=r"f\.c3d: header words 4-5 \(first frame 1, last frame 12\) declare 12 "
                                         r"frames, POINT:FRAMES and the data hold 20"):
        got = _read_take(p)
    np.testing.assert_array_equal(got.positions, take.positions)


# ---------------------------------------------------------------------------------------------------
# .fbrec: a whole frames chunk missing

def test_fbrec_with_a_whole_frames_chunk_removed_reports_the_frames_lost(tmp_path):
    from facebank.formats.fbrec import Recorder, read_recording

    path = tmp_path / "s.fbrec"
    rng = np.random.default_rng(0)
    with Recorder(path, markers=["a"], dims=3, names=["x"], rate=60.0) as rec:
        for i in range(30):
            rec.append_frame(i, i / 60, i / 60, rng.normal(size=(1, 3)), rng.random(1))
            if i % 10 == 9:
                rec.flush()
    data = path.read_bytes()
    hlen = struct.unpack_from("<I", data, 8)[0]
    pos, chunks = 12 + hlen + 4, []
    while pos < len(data):
        tag, length, _ = struct.unpack_from("<4sII", data, pos)
        chunks.append((tag, pos, pos + 12 + length))
        pos += 12 + length
    _, a, b = [c for c in chunks if c[0] == b"FRMS"][1]
    (tmp_path / "cut.fbrec").write_bytes(data[:a] + data[b:])  # header, CRC and all: nothing left to skip
    with pytest.warns(UserWarning, match=r"cut\.fbrec: the frame numbers skip 10 frame\(s\) in 1 place\(s\) that no "
                                         r"damaged chunk accounts for \(first: frame 20 after frame 9\): frames lost"):
        r = read_recording(tmp_path / "cut.fbrec")
    assert r.n_frames == 20 and r.frames_lost == 10 and r.gaps == ((10, 10),) and r.damage == ()


def test_fbrec_a_sender_restart_is_no_gap(tmp_path):
    from facebank.formats.fbrec import Recorder, read_recording

    path = tmp_path / "s.fbrec"
    with Recorder(path, markers=["a"], dims=3, names=["x"], rate=60.0) as rec:
        for n, i in enumerate([5, 6, 7, 0, 1, 2]):
            rec.append_frame(i, n / 60, n / 60, np.zeros((1, 3)), np.zeros(1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = read_recording(path)
    assert r.frames_lost == 0 and r.gaps == ()


# ---------------------------------------------------------------------------------------------------
# maps: NaN or negative barycentric coordinates

@pytest.mark.parametrize("bary", ["[nan, 0.5, 0.5]", "[-0.5, 1.0, 0.5]", "[0.5, nan, -0.5]", "[inf, 0.0, 0.0]"])
def test_read_map_refuses_nan_and_negative_barycentric(tmp_path, bary):
    from facebank.formats.maptoml import read_map

    p = tmp_path / "m.toml"
    p.write_text(f"[markers.Lip]\ntriangle = [0, 1, 2]\nbarycentric = {bary}\n")
    with pytest.raises(FacebankError, match=r"m\.toml: markers\.Lip: barycentric \[.*\] must be non-negative and "
                                            r"sum to 1: 3 finite numbers"):
        read_map(p)


@pytest.mark.parametrize("field, value, message", [
    ("weight", "nan", r"weight must be a finite number >= 0, got nan"),
    ("gain", "[1.0, nan, 1.0]", r"gain must be 3 finite numbers"),
    ("vertex", "-3", r"vertex -3: expected indices >= 0"),
])
def test_read_map_refuses_other_non_finite_and_negative_numbers(tmp_path, field, value, message):
    from facebank.formats.maptoml import read_map

    p = tmp_path / "m.toml"
    p.write_text(f"[markers.Lip]\n{'' if field == 'vertex' else 'vertex = 1'}\n{field} = {value}\n")
    with pytest.raises(FacebankError, match=rf"m\.toml: markers\.Lip: {message}"):
        read_map(p)


@pytest.mark.parametrize("bary", [(np.nan, 0.5, 0.5), (np.nan, -0.2, 1.2), (0.5, 0.5, np.nan)])
def test_bind_refuses_nan_barycentric(bary):
    from facebank.bank import Bank
    from facebank.binding import MarkerEntry, MarkerMap

    bank = Bank(names=("e",), neutral=np.eye(3, dtype=np.float32), deltas=np.zeros((1, 3, 3), np.float32),
                face_sizes=[3], face_vertices=[0, 1, 2])
    mm = MarkerMap(markers=(MarkerEntry("Lip", triangle=(0, 1, 2), barycentric=bary),), source="m.toml")
    with pytest.raises(FacebankError, match=r"m\.toml: markers\.Lip: barycentric .* must be non-negative"):
        mm.bind(bank)


# ---------------------------------------------------------------------------------------------------
# a folder named like an expression

def test_a_folder_named_like_an_expression_is_refused(tmp_path):
    from facebank.formats.obj import load_bank

    tri = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    (tmp_path / "neutral.obj").write_text(tri)
    (tmp_path / "smile.obj").write_text(tri.replace("v 1 0 0", "v 1 0.5 0"))
    (tmp_path / "blink.obj").mkdir()
    with pytest.raises(FacebankError, match=r"blink\.obj: named like an expression but a folder, expected an OBJ "
                                            r"file"):
        load_bank(tmp_path, use_cache=False)


# ---------------------------------------------------------------------------------------------------
# an empty value in a TRC header

def _trc_with_header(tmp_path, values: str):
    p = _trc(tmp_path / "h.trc", _take(t=4))
    lines = p.read_text().split("\n")
    lines[2] = values
    p.write_text("\n".join(lines))
    return p


def test_an_empty_trc_header_value_stays_in_its_own_column(tmp_path):
    """NumFrames left empty reads as 'not given' (it once shifted NumMarkers and Units one key left)."""
    p = _trc_with_header(tmp_path, "60.00\t60.00\t\t3\tmm\t60.00\t1\t4")
    take = _read_take(p)
    assert take.n_frames == 4 and take.n_markers == 3 and take.units == "mm" and take.rate == 60.0


def test_an_empty_required_trc_header_value_is_named(tmp_path):
    p = _trc_with_header(tmp_path, "\t60.00\t4\t3\tmm\t60.00\t1\t4")
    with pytest.raises(FacebankError, match=r"h\.trc: header DataRate is empty \(line 3, below DataRate\)"):
        _read_take(p)


# ---------------------------------------------------------------------------------------------------
# the frame column against the rows

def _drop_line(p, i):
    lines = p.read_text().split("\n")
    del lines[i]
    p.write_text("\n".join(lines))
    return p


@pytest.mark.parametrize("write, read, first, name", [
    (_trc, _read_take, 6, "'Frame#'"), (_csv, _read_take, 2, "'frame'"), (_weights, _read_weights, 1, "'frame'")],
    ids=["trc-numframes-empty", "csv", "weights"])
def test_a_row_missing_shows_in_the_frame_column(tmp_path, write, read, first, name):
    p = write(tmp_path / f"f{'.trc' if write is _trc else '.csv'}", _take())
    if write is _trc:  # without NumFrames, nothing but the frame column tells a row is gone
        lines = p.read_text().split("\n")
        lines[2] = "60.00\t60.00\t\t3\tmm\t60.00\t1\t"
        p.write_text("\n".join(lines))
    _drop_line(p, first + 3)
    with pytest.warns(UserWarning, match=rf"f\.(trc|csv): column {name}: the frame numbers skip 1 frame\(s\) in 1 "
                                         r"place\(s\) \(first: line \d+, frame \d+ after frame \d+\)"):
        got = read(p)
    assert len(_values(got)) == 7


@pytest.mark.parametrize("cell, message", [("abc", r"'abc', expected a whole frame number"),
                                           ("2.5", r"'2.5', expected a whole frame number"),
                                           ("0", r"frame 0 does not follow frame \d, expected increasing")])
def test_a_frame_column_that_is_not_increasing_whole_numbers_is_refused(tmp_path, cell, message):
    p = _csv(tmp_path / "c.csv", _take())
    lines = p.read_text().split("\n")
    cells = lines[5].split(",")
    cells[0] = cell
    lines[5] = ",".join(cells)
    p.write_text("\n".join(lines))
    with pytest.raises(FacebankError, match=rf"c\.csv: line 6, column 'frame': {message}"):
        _read_take(p)


# ---------------------------------------------------------------------------------------------------
# batch manifests: two takes, one output name

def _manifest(tmp_path, body: str, suffix=".toml"):
    for n in ("a", "b"):
        _trc(tmp_path / f"{n}.trc", _take(t=3))
    p = tmp_path / f"m{suffix}"
    p.write_text(body)
    return p


@pytest.mark.parametrize("body, suffix, message", [
    ('[[take]]\npath = "a.trc"\nname = "day1"\n[[take]]\npath = "b.trc"\nname = "day1"\n', ".toml",
     r"m\.toml: take\[1\]: name 'day1': .*m\.toml: take\[0\] already writes OUT/<character>/day1/"),
    ('[[take]]\npath = "a.trc"\nname = "Day1"\n[[take]]\npath = "b.trc"\nname = "day1"\n', ".toml",
     r"take\[1\]: name 'day1': .*take\[0\] already writes OUT/<character>/Day1/"),
    ("take,name\na.trc,x\nb.trc,x\n", ".csv", r"m\.csv: line 3: name 'x': .*m\.csv: line 2 already writes"),
    ("take,name\na.trc,b\nb.trc,\n", ".csv", r"m\.csv: line 3: name 'b': .*line 2 already writes"),
])
def test_a_manifest_giving_two_takes_one_name_is_refused(tmp_path, body, suffix, message):
    from facebank.batch import read_manifest

    with pytest.raises(FacebankError, match=message):
        read_manifest(_manifest(tmp_path, body, suffix))


# ---------------------------------------------------------------------------------------------------
# paths longer than the system takes

def test_a_long_take_path_in_a_manifest_is_a_clean_error(tmp_path):
    from facebank.batch import collect_takes, read_manifest

    p = _manifest(tmp_path, f'[[take]]\npath = "{"x" * 300}.trc"\n')
    with pytest.raises(FacebankError, match=r"m\.toml: take\[0\]: take: .*: a name in it is 304 bytes .*at most 255"):
        read_manifest(p)
    with pytest.raises(FacebankError, match=r"batch input: .*: a name in it is 305 bytes"):
        collect_takes([tmp_path / ("y" * 300 + ".toml")])


@pytest.mark.parametrize("body, field", [
    ('map = "{x}.toml"\n[bank]\nsource = "bank"\n', "map"),
    ('[bank]\nsource = "{x}"\n[markers.A]\nvertex = 0\n', "bank.source"),
    ('[bank]\nsource = "{y}"\n[markers.A]\nvertex = 0\n', "bank.source"),
])
def test_a_long_path_in_a_character_is_a_clean_error(tmp_path, body, field):
    from facebank.character import load_character

    p = tmp_path / "c.toml"
    p.write_text(body.format(x="x" * 300, y="/".join(["d" * 200] * 25)))
    with pytest.raises(FacebankError, match=rf"c\.toml: {field}: .*(a name in it is 30\d bytes|the path is \d+ bytes)"):
        load_character(p)


# ---------------------------------------------------------------------------------------------------
# found by the structure-aware fuzz loop (tests/test_fuzz_readers.py: structured)

def test_c3d_frame_removed_before_the_padding_is_warned(tmp_path):
    """A frame's bytes gone from the middle: the block padding became the last frame (all zero: points at
    the origin with residual 0, read as measured)."""
    pytest.importorskip("ezc3d")
    from facebank.formats.c3d import write_c3d

    take = _take(t=6)
    p = write_c3d(tmp_path / "z.c3d", take)
    raw = p.read_bytes()
    at = (struct.unpack_from("<H", raw, 16)[0] - 1) * 512 + 2 * 48
    p.write_bytes(raw[:at] + raw[at + 48:])
    with pytest.warns(UserWarning, match=r"z\.c3d: data: 1 of the 6 frames are all zero bytes \(first: frame 6\)"):
        _read_take(p)


def test_fbrec_last_frames_chunk_removed_is_counted_by_the_closing_chunk(tmp_path):
    from facebank.formats.fbrec import Recorder, read_recording

    path = tmp_path / "s.fbrec"
    with Recorder(path, markers=["a"], dims=3, names=["x"], rate=60.0) as rec:
        for i in range(20):
            rec.append_frame(i, i / 60, i / 60, np.zeros((1, 3)), np.zeros(1))
            if i == 9:
                rec.flush()
    data = path.read_bytes()
    hlen = struct.unpack_from("<I", data, 8)[0]
    pos, frms = 12 + hlen + 4, []
    while pos < len(data):
        tag, length, _ = struct.unpack_from("<4sII", data, pos)
        if tag == b"FRMS":
            frms.append((pos, pos + 12 + length))
        pos += 12 + length
    a, b = frms[-1]
    (tmp_path / "cut.fbrec").write_bytes(data[:a] + data[b:])
    with pytest.warns(UserWarning, match=r"cut\.fbrec: the closing chunk counts 20 frames recorded, the file holds 10: "
                                         r"10 more frame\(s\) lost"):
        r = read_recording(tmp_path / "cut.fbrec")
    assert r.frames_lost == 10 and r.end == {}


def test_obj_keyword_alone_at_the_end_is_refused(tmp_path):
    from facebank.formats.obj import read_obj

    p = tmp_path / "m.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf")
    with pytest.raises(FacebankError, match=r"m\.obj: face 2 has 0 corners, expected at least 3"):
        read_obj(p)


def test_gltf_buffer_view_moved_onto_other_bytes_is_warned(tmp_path):
    import json

    from facebank.formats.gltf import read_bank_gltf, write_gltf

    bank = _grid_bank()
    p = write_gltf(tmp_path / "f.glb", bank)
    data = p.read_bytes()
    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + jlen])
    doc["bufferViews"][0]["byteOffset"] += 4  # the neutral's positions, read one float late
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + data[20 + jlen:]
    p.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
    with pytest.warns(UserWarning, match=r"f\.glb: accessors\[0\] .*: the values span min .* the accessor declares "
                                         r"min .*: its buffer view or offset points at other bytes"):
        read_bank_gltf(p)


def _grid_bank():
    from facebank.bank import Bank

    ys, xs = np.mgrid[0:3, 0:3]
    neutral = np.stack([xs.ravel(), ys.ravel(), np.zeros(9)], 1).astype(np.float32)
    polys = [[j * 3 + i, j * 3 + i + 1, (j + 1) * 3 + i + 1, (j + 1) * 3 + i] for j in range(2) for i in range(2)]
    deltas = np.zeros((1, 9, 3), np.float32)
    deltas[0, 4, 2] = 1.0
    return Bank(names=("smile",), neutral=neutral, deltas=deltas, face_sizes=[4] * 4, face_vertices=np.ravel(polys))


def test_a_toml_cut_inside_a_number_is_warned(tmp_path):
    from facebank.formats.maptoml import read_map

    p = tmp_path / "m.toml"
    p.write_text("[markers.A]\nvertex = 1234\n[markers.B]\nvertex = 12")  # 1234 cut to 12
    with pytest.warns(UserWarning, match=r"m\.toml: the file ends without a line end, in a number \('vertex = 12'\)"):
        read_map(p)


def test_a_csv_manifest_cut_in_its_last_row_is_warned(tmp_path):
    from facebank.batch import read_manifest

    p = _manifest(tmp_path, "take,name\na.trc,first\nb.trc,seco", ".csv")
    with pytest.warns(UserWarning, match=r"m\.csv: line 3 \(the last\) ends without a line end"):
        read_manifest(p)


@pytest.mark.parametrize("table, message", [("[stabilise]\n", r"missing"),
                                            ('[stabilise]\nmarkers = ["A", "B", "C", "C"]\n', r"'C' appears twice")])
def test_stabilise_markers_missing_or_repeated_are_refused(tmp_path, table, message):
    from facebank.formats.maptoml import read_map

    p = tmp_path / "m.toml"
    p.write_text(table + "[markers.A]\nvertex = 1\n")
    with pytest.raises(FacebankError, match=rf"m\.toml: stabilise\.markers: {message}"):
        read_map(p)


def test_a_negative_neutral_frame_in_a_manifest_is_refused(tmp_path):
    from facebank.batch import read_manifest

    p = _manifest(tmp_path, '[[take]]\npath = "a.trc"\nneutral_frame = -1\n')
    with pytest.raises(FacebankError, match=r"m\.toml: take\[0\]: neutral_frame: expected a frame index >= 0, got -1"):
        read_manifest(p)


@pytest.mark.parametrize("reader", ["read_take", "read_bank_gltf"])
def test_a_long_file_name_is_a_clean_error_in_every_reader(tmp_path, reader):
    from facebank.formats import read_take
    from facebank.formats.gltf import read_bank_gltf

    read = {"read_take": read_take, "read_bank_gltf": read_bank_gltf}[reader]
    with pytest.raises(FacebankError, match=r"a name in it is 30\d bytes"):
        read(tmp_path / ("x" * 300 + (".trc" if reader == "read_take" else ".glb")))
