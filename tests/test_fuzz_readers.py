"""Mutation fuzzing of every reader: only ``FacebankError`` may escape, whatever the bytes.

Each reader gets small seed files written here (by facebank's writers, ezc3d or pygltflib) and a seeded
loop of mutations: byte flips, interesting integers over header words, cuts, splices, repeated and
deleted stretches; for text, cells replaced by ``nan``/``1e999``/garbage, deleted cells and lines,
non-UTF-8 bytes; for glTF, JSON values swapped for other types, huge or negative numbers, deep nesting.
A case passes when the reader returns or raises FacebankError; any other exception fails the test with
the case that caused it. The loops are bounded (``FUZZ_CASES`` per reader, about a second each);
``python tests/test_fuzz_readers.py 10000`` runs more and prints the counts per reader.

Two loops also judge what a read gave: ``damage`` (known damage per reader) and ``structured`` (mutations
that know the format: counts, rates, frame columns, cuts at every record boundary and inside records,
removed chunks, non-finite and negative numbers in every numeric field, long and odd paths, folders where
files belong). A case that neither raises nor warns must read as its seed did; anything else is silent
damage. ``python tools/fuzz_table.py`` prints the table of all three loops.
"""

from __future__ import annotations

import json
import os
import random
import sys
import time
import traceback
import warnings
from pathlib import Path

import numpy as np
import pytest

from facebank.errors import FacebankError

FUZZ_CASES = int(os.environ.get("FACEBANK_FUZZ_CASES", "300"))

_INTERESTING16 = [0, 1, 2, 0x7F, 0x80, 0xFF, 0x100, 0x7FFF, 0x8000, 0xFFFF, 0xFFFE]
_INTERESTING32 = [0, 1, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 0x10000, 0x7F7FFFFF, 0x7FC00000, 0x7F800000]
_CELLS = ["", "nan", "NaN", "inf", "-inf", "1e999", "-1", "0", "abc", "9" * 30, "1.2.3", "\t", ",", "#",
          "0x10", "1e-30", "-0", " ", "\x00", "v", "f", "[", "]", "{", "=", '"', "1/2/3", "-99999999999"]
_NON_UTF8 = [b"\xff", b"\xc3\x28", b"\xe9", b"\x80\x80", b"\xf0\x28\x8c\x28"]


# ---------------------------------------------------------------------------------------------------
# mutations

def mutate_bytes(rng: random.Random, data: bytes, hot: int = 0) -> bytes:
    """1-4 binary mutations; ``hot`` bytes at the start (headers) get half of them."""
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        if not b:
            b = bytearray(rng.randbytes(rng.randint(1, 64)))
            continue
        n = len(b)
        pos = rng.randrange(min(hot, n)) if hot and rng.random() < 0.5 else rng.randrange(n)
        op = rng.randrange(9)
        if op == 0:
            b[pos] ^= 1 << rng.randrange(8)
        elif op == 1:
            b[pos] = rng.choice([0, 1, 0x7F, 0x80, 0xFF, rng.randrange(256)])
        elif op == 2 and pos + 2 <= n:
            b[pos:pos + 2] = rng.choice(_INTERESTING16).to_bytes(2, rng.choice(["little", "big"]))
        elif op == 3 and pos + 4 <= n:
            b[pos:pos + 4] = rng.choice(_INTERESTING32).to_bytes(4, rng.choice(["little", "big"]))
        elif op == 4:
            del b[rng.randrange(n):]
        elif op == 5:
            del b[pos:pos + rng.randint(1, 64)]
        elif op == 6:
            seg = b[pos:pos + rng.randint(1, 64)]
            at = rng.randrange(n)
            b[at:at] = seg
        elif op == 7:
            b[pos:pos] = rng.randbytes(rng.randint(1, 16))
        else:
            b[pos:pos + 8] = rng.randbytes(8)
    return bytes(b)


def mutate_text(rng: random.Random, data: bytes) -> bytes:
    """1-3 mutations of a text file's cells and lines, or of its bytes."""
    lines = data.split(b"\n")
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(8)
        i = rng.randrange(len(lines))
        line = lines[i]
        import re

        cells = re.split(rb"([\t, ]+)", line)
        if op <= 1 and cells:
            j = rng.randrange(len(cells))
            cells[j] = rng.choice(_CELLS).encode()
            lines[i] = b"".join(cells)
        elif op == 2:  # a number inside a token (rate=60, vertex = 3): 60 -> 6.0.1, nan, ...
            nums = list(re.finditer(rb"\d+(\.\d+)?", line))
            if nums:
                m = rng.choice(nums)
                lines[i] = line[:m.start()] + rng.choice(_CELLS + ["6.0.1", "1e999", "-5"]).encode() + line[m.end():]
        elif op == 3 and len(cells) > 1:
            j = rng.randrange(len(cells))
            del cells[j]
            lines[i] = b"".join(cells)
        elif op == 4:
            del lines[i]
            if not lines:
                lines = [b""]
        elif op == 5:
            lines.insert(rng.randrange(len(lines) + 1), lines[rng.randrange(len(lines))])
        elif op == 6:
            at = rng.randrange(len(line) + 1)
            lines[i] = line[:at] + rng.choice(_NON_UTF8) + line[at:]
        else:
            return mutate_bytes(rng, b"\n".join(lines))
    return b"\n".join(lines)


def _json_paths(obj, path=()):
    yield path
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _json_paths(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _json_paths(v, path + (i,))


_DEEP = "__deep__"


def dump_json(doc) -> bytes:
    """JSON text of a mutated document; ``_DEEP`` values become arrays nested 3,000 deep."""
    return json.dumps(doc).replace(f'"{_DEEP}"', "[" * 3000 + "]" * 3000).encode()


def mutate_json(rng: random.Random, doc):
    """A copy of ``doc`` with 1-3 values replaced by other types or absurd numbers, or keys deleted."""
    doc = json.loads(json.dumps(doc))
    for _ in range(rng.randint(1, 3)):
        paths = list(_json_paths(doc))
        path = rng.choice(paths[1:]) if len(paths) > 1 else ()
        if not path:
            continue
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        if isinstance(parent, dict) and rng.random() < 0.2:
            del parent[key]
            continue
        parent[key] = rng.choice([None, -1, 0, 1, 2, 3, 7, 2 ** 31, 2 ** 40, 2 ** 70, -2 ** 63, 1.5, 1e308,
                                  "x", "", [], {}, [0], [1, 2], {"a": 1}, True, False, _DEEP, [[[[]]]],
                                  [[1, 2]] * 3, [[3, 2 ** 40]], [-1, -1, -1]])
    return doc


# ---------------------------------------------------------------------------------------------------
# seeds and readers: name -> (seed files, how to mutate, how to read)

def _take(t=6, k=3, seed=0):
    from facebank.take import Take

    rng = np.random.default_rng(seed)
    pos = (rng.normal(size=(t, k, 3)) * 20).astype(np.float32)
    pos[2, k - 1] = np.nan
    return Take(names=tuple(f"M{i}" for i in range(k)), positions=pos, rate=60.0, units="mm")


def _seeds_c3d(d: Path) -> list[Path]:
    from facebank.formats.c3d import write_c3d

    return [write_c3d(d / "a.c3d", _take()), write_c3d(d / "b.c3d", _take(t=3, k=1, seed=1))]


def _seeds_trc(d: Path) -> list[Path]:
    from facebank.formats.trc import write_trc

    return [write_trc(d / "a.trc", _take())]


def _seeds_csv(d: Path) -> list[Path]:
    from facebank.formats.csvtake import write_csv_take

    return [write_csv_take(d / "a.csv", _take())]


OBJ = b"""# a quad and a triangle
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 2 0.5 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vt 1 0.5
f 1/1 2/2 3/3 4/4
f 2/2 5/5 3/3
"""


def _seeds_obj(d: Path) -> list[Path]:
    p = d / "a.obj"
    p.write_bytes(OBJ)
    return [p]


def _grid_bank():
    from facebank.bank import Bank

    ys, xs = np.mgrid[0:3, 0:3]
    neutral = np.stack([xs.ravel(), ys.ravel(), np.zeros(9)], 1).astype(np.float32)
    polys = [[j * 3 + i, j * 3 + i + 1, (j + 1) * 3 + i + 1, (j + 1) * 3 + i] for j in range(2) for i in range(2)]
    deltas = np.zeros((2, 9, 3), np.float32)
    deltas[0, 4, 2] = 1.0
    deltas[1, :, 0] = 0.1
    return Bank(names=("smile", "blink"), neutral=neutral, deltas=deltas, face_sizes=[4] * 4,
                face_vertices=np.ravel(polys), hi=[1.0, 0.5])


def _seeds_gltf(d: Path) -> list[Path]:
    from facebank.formats.gltf import write_gltf

    sys.path.insert(0, str(Path(__file__).parent))
    from avatars import build_avatar

    build_avatar(d / "avatar.glb")
    build_avatar(d / "avatar.vrm", vrm="0")
    return [write_gltf(d / "face.glb", _grid_bank()), d / "avatar.glb", d / "avatar.vrm",
            write_gltf(d / "face.gltf", _grid_bank(), sparse=True)]


def _seeds_weights(d: Path) -> list[Path]:
    from facebank.formats.weights import write_weights_csv, write_weights_json

    w = np.random.default_rng(0).random((5, 3))
    t = np.arange(5) / 60
    return [write_weights_csv(d / "w.csv", ["a", "b", "c"], t, w), write_weights_json(d / "w.json", ["a", "b", "c"], t, w)]


MAP = b"""units = "cm"
[stabilise]
markers = ["A", "B", "C"]
[markers.A]
vertex = 3
weight = 2.0
[markers.B]
triangle = [0, 1, 2]
barycentric = [0.2, 0.3, 0.5]
gain = [1.0, 1.0, 0.5]
[markers.C]
face = 1
"""


def _seeds_map(d: Path) -> list[Path]:
    p = d / "m.toml"
    p.write_bytes(MAP)
    return [p]


def _seeds_manifest(d: Path) -> list[Path]:
    """A batch manifest of each form, naming takes that exist beside it (read_manifest checks them)."""
    for n in ("a", "b"):
        (d / f"{n}.trc").write_bytes(b"")
    toml = d / "m.toml"
    toml.write_text('[options]\nlowpass = 6.0\nsmooth = 0.5\n\n[[take]]\npath = "a.trc"\nname = "day1-a"\n'
                    'characters = ["hero", "villain"]\nl1 = 0.03\n\n[[take]]\npath = "b.trc"\n'
                    'neutral_frame = 12\nstabilise = ["m1", "m2", "m3"]\n')
    csv = d / "m.csv"
    csv.write_text("take,name,characters,lowpass,l1,rigid,post\n# a comment\na.trc,one,hero;villain,6,0.03,true,"
                   "gaussian:1.5\nb.trc,,,,,,\n")
    return [toml, csv]


def _read_manifest(path: Path) -> None:
    from facebank import batch

    batch.read_manifest(path)


def _read_manifest_list(path: Path):
    from facebank import batch

    return batch.read_manifest(path)


def _seeds_fbrec(d: Path) -> list[Path]:
    from facebank.formats.fbrec import Recorder

    rng = np.random.default_rng(0)
    path = d / "s.fbrec"
    with Recorder(path, markers=["a", "b"], dims=3, names=["x", "y"], rate=100.0) as rec:
        rec.append_meta({"neutral": rng.normal(size=(2, 3))})
        for i in range(12):
            rec.append_frame(i, 0.01 * i, 0.01 * i, rng.normal(size=(2, 3)), rng.random(2), np.eye(4))
            if i in (3, 7):
                rec.flush()
        rec.append_audio(np.arange(100, dtype=np.int16), 8000, 0.0)
    return [path]


def _read_take(path: Path):
    from facebank.formats import read_take

    return read_take(path)


def _read_obj(path: Path):
    from facebank.formats.obj import read_obj

    return read_obj(path)


def _read_gltf(path: Path):
    from facebank.formats.gltf import read_bank_gltf

    return read_bank_gltf(path)


def _read_weights(path: Path):
    from facebank.formats.weights import read_weights

    return read_weights(path)


def _read_map(path: Path):
    from facebank.formats.maptoml import read_map

    return read_map(path)


def _read_fbrec(path: Path):
    from facebank.formats.fbrec import read_recording

    rec = read_recording(path)
    return rec.take if rec.n_frames else rec


def _gltf_mutation(rng: random.Random, data: bytes, suffix: str) -> bytes:
    """Half the cases mutate the JSON structure (re-packed as GLB or text), half the raw bytes."""
    if rng.random() < 0.5:
        return mutate_bytes(rng, data, hot=64)
    import struct

    if data[:4] == b"glTF":
        jlen = struct.unpack_from("<I", data, 12)[0]
        doc = json.loads(data[20:20 + jlen])
        rest = data[20 + jlen:]
        js = dump_json(mutate_json(rng, doc))
        js += b" " * (-len(js) % 4)
        body = struct.pack("<II", len(js), 0x4E4F534A) + js + rest
        return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body
    return dump_json(mutate_json(rng, json.loads(data)))


def _fbrec_mutation(rng: random.Random, data: bytes, suffix: str) -> bytes:
    """A third mutate the header JSON, a third one chunk's payload (CRCs fixed, so that the field
    checks behind them are reached), a third the raw bytes."""
    import struct
    import zlib

    hlen = struct.unpack_from("<I", data, 8)[0]
    head_end = 12 + hlen + 4
    r = rng.random()
    if r < 1 / 3:
        js = dump_json(mutate_json(rng, json.loads(data[12:12 + hlen])))
        return data[:8] + struct.pack("<I", len(js)) + js + struct.pack("<I", zlib.crc32(js)) + data[head_end:]
    if r < 2 / 3:
        chunks, pos = [], head_end
        while pos + 12 <= len(data):
            tag, length, _ = struct.unpack_from("<4sII", data, pos)
            chunks.append((tag, data[pos + 12:pos + 12 + length]))
            pos += 12 + length
        i = rng.randrange(len(chunks))
        tag, payload = chunks[i]
        if tag in (b"META", b"ENDS") and rng.random() < 0.5:
            payload = dump_json(mutate_json(rng, json.loads(payload)))
        elif tag == b"AUDI" and rng.random() < 0.5:
            payload = struct.pack("<dIH", rng.choice([float("nan"), float("inf"), 1e300, -1e9, 1e6, 0.0]),
                                  rng.choice([0, 1, 8000, 2 ** 32 - 1]), rng.choice([0, 1, 3, 65535])) + payload[14:]
        else:
            payload = mutate_bytes(rng, payload, hot=16)
        chunks[i] = (tag, payload)
        return data[:head_end] + b"".join(struct.pack("<4sII", t, len(b), zlib.crc32(b, zlib.crc32(t))) + b
                                          for t, b in chunks)
    return mutate_bytes(rng, data, hot=400)


READERS = {
    "c3d": (_seeds_c3d, lambda rng, b, sfx: mutate_bytes(rng, b, hot=2048), _read_take),
    "trc": (_seeds_trc, lambda rng, b, sfx: mutate_text(rng, b), _read_take),
    "csv": (_seeds_csv, lambda rng, b, sfx: mutate_text(rng, b), _read_take),
    "obj": (_seeds_obj, lambda rng, b, sfx: mutate_text(rng, b), _read_obj),
    "gltf": (_seeds_gltf, _gltf_mutation, _read_gltf),
    "weights": (_seeds_weights, lambda rng, b, sfx: (_json_text(rng, b) if sfx == ".json" else mutate_text(rng, b)),
                _read_weights),
    "map": (_seeds_map, lambda rng, b, sfx: mutate_text(rng, b), _read_map),
    "fbrec": (_seeds_fbrec, _fbrec_mutation, _read_fbrec),
    "manifest": (_seeds_manifest, lambda rng, b, sfx: mutate_text(rng, b), _read_manifest),
}


def _json_text(rng: random.Random, data: bytes) -> bytes:
    if rng.random() < 0.5:
        return dump_json(mutate_json(rng, json.loads(data)))
    return mutate_text(rng, data)


def fuzz(name: str, cases: int, workdir: Path, seed: int = 0) -> dict:
    """Run ``cases`` mutations of reader ``name``; counts of outcomes and the first escapes."""
    make, mutate, read = READERS[name]
    seeds = make(workdir)
    for src in seeds:  # the seeds themselves read: the mutations start from good files
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            read(src)
    rng = random.Random(f"{name}:{seed}")
    out = {"cases": 0, "accepted": 0, "clean_errors": 0, "other": 0, "escapes": []}
    for i in range(cases):
        src = seeds[i % len(seeds)]
        data = mutate(rng, src.read_bytes(), src.suffix)
        case = workdir / f"case{src.suffix}"
        case.write_bytes(data)
        out["cases"] += 1
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                read(case)
            out["accepted"] += 1
        except FacebankError:
            out["clean_errors"] += 1
        except Exception:  # noqa: BLE001 - the point of the test: anything else is a bug
            out["other"] += 1
            if len(out["escapes"]) < 5:
                keep = workdir / f"escape{out['other']}{src.suffix}"
                keep.write_bytes(data)
                out["escapes"].append((str(keep), traceback.format_exc(limit=3)))
    return out


# ---------------------------------------------------------------------------------------------------
# damage that must be noticed: each maker returns a damaged copy that no reader may take silently

def _data_lines(data: bytes, first: int) -> tuple[list[bytes], list[int]]:
    lines = data.split(b"\n")
    return lines, [i for i in range(first, len(lines)) if lines[i].strip()]


def _damage_text_cell(rng: random.Random, data: bytes, first: int, sep: bytes) -> bytes:
    """One cell deleted from a data row (not the last three cells: that reads as trailing gaps)."""
    lines, rows = _data_lines(data, first)
    i = rng.choice(rows)
    cells = lines[i].split(sep)
    del cells[rng.randrange(1, len(cells) - 3)]
    lines[i] = sep.join(cells)
    return b"\n".join(lines)


def _damage_text_order(rng: random.Random, data: bytes, first: int) -> bytes:
    """Two data rows swapped: the times are no longer increasing."""
    lines, rows = _data_lines(data, first)
    a, b = rng.sample(rows, 2)
    lines[a], lines[b] = lines[b], lines[a]
    return b"\n".join(lines)


def _damage_text_drop_row(rng: random.Random, data: bytes, first: int) -> bytes:
    lines, rows = _data_lines(data, first)
    del lines[rng.choice(rows)]
    return b"\n".join(lines)


def _damage_obj(rng: random.Random, data: bytes) -> bytes:
    """One number removed from a vertex line (once read by borrowing the next line's numbers)."""
    lines = data.split(b"\n")
    vs = [i for i, l in enumerate(lines) if l.startswith(b"v ")]
    i, j = rng.sample(vs, 2)
    parts = lines[i].split()
    del parts[rng.randrange(1, len(parts))]
    lines[i] = b" ".join(parts)
    if rng.random() < 0.5:  # and one more on another line: the totals still add up (v 0 0 0 9 / v 1 0)
        lines[j] += b" 9"
    return b"\n".join(lines)


def _damage_c3d(rng: random.Random, data: bytes, path: Path) -> bytes:
    """A count of the layout off by one or two: POINT:USED, header word 2 or header word 3."""
    import struct

    from facebank.formats.c3d import read_c3d_parameters

    raw = bytearray(data)
    which = rng.randrange(3)
    if which == 0:
        off = read_c3d_parameters(path)[("POINT", "USED")].offset
        k = struct.unpack_from("<h", raw, off)[0]
        struct.pack_into("<h", raw, off, max(k + rng.choice([-1, 1, 2]), 0))
    elif which == 1:
        struct.pack_into("<H", raw, 2, max(struct.unpack_from("<H", raw, 2)[0] + rng.choice([-1, 1]), 0))
    else:
        struct.pack_into("<H", raw, 4, rng.choice([1, 2]))
    return bytes(raw)


def _damage_fbrec(rng: random.Random, data: bytes) -> bytes:
    """A byte flipped inside a chunk that is not the last one."""
    import struct

    hlen = struct.unpack_from("<I", data, 8)[0]
    pos, chunks = 12 + hlen + 4, []
    while pos + 12 <= len(data):
        length = struct.unpack_from("<I", data, pos + 4)[0]
        chunks.append((pos, pos + 12 + length))
        pos += 12 + length
    start, end = rng.choice(chunks[:-1])
    raw = bytearray(data)
    raw[rng.randrange(start, end)] ^= 1 << rng.randrange(8)
    return bytes(raw)


def _damage_gltf(rng: random.Random, data: bytes) -> bytes:
    """targetNames one short (once replaced by target_0... silently)."""
    import struct

    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + jlen])
    names = doc["meshes"][0]["extras"]["targetNames"]
    del names[rng.randrange(len(names))]
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + data[20 + jlen:]
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


def _damage_weights(rng: random.Random, data: bytes) -> bytes:
    lines = data.split(b"\n")
    i = rng.randrange(1, len([l for l in lines if l]))
    cells = lines[i].split(b",")
    cells[rng.randrange(1, len(cells))] = rng.choice([b"nan", b"inf", b"-inf"])
    lines[i] = b",".join(cells)
    return b"\n".join(lines)


DAMAGE = {
    "trc": (_seeds_trc, lambda rng, b, p: rng.choice([
        lambda: _damage_text_cell(rng, b, 6, b"\t"), lambda: _damage_text_order(rng, b, 6),
        lambda: _damage_text_drop_row(rng, b, 6)])(), _read_take),
    "csv": (_seeds_csv, lambda rng, b, p: rng.choice([
        lambda: _damage_text_cell(rng, b, 2, b","), lambda: _damage_text_order(rng, b, 2)])(), _read_take),
    "obj": (_seeds_obj, lambda rng, b, p: _damage_obj(rng, b), _read_obj),
    "c3d": (lambda d: [_seeds_c3d(d)[0]], _damage_c3d, _read_take),
    "fbrec": (_seeds_fbrec, lambda rng, b, p: _damage_fbrec(rng, b), _read_fbrec),
    "gltf": (lambda d: [_seeds_gltf(d)[0]], lambda rng, b, p: _damage_gltf(rng, b), _read_gltf),
    "weights": (lambda d: [_seeds_weights(d)[0]], lambda rng, b, p: _damage_weights(rng, b), _read_weights),
}


def damage(name: str, cases: int, workdir: Path, seed: int = 0) -> dict:
    """Known damage per case: counts of refusals, warnings, equal reads and silent acceptances."""
    make, hurt, read = DAMAGE[name]
    seeds = make(workdir)
    rng = random.Random(f"damage:{name}:{seed}")
    out = {"cases": 0, "refused": 0, "warned": 0, "same": 0, "silent": 0, "other": 0, "examples": []}
    for i in range(cases):
        src = seeds[i % len(seeds)]
        data = hurt(rng, src.read_bytes(), src)
        case = workdir / f"damaged{src.suffix}"
        case.write_bytes(data)
        out["cases"] += 1
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                got = read(case)
        except FacebankError:
            out["refused"] += 1
            continue
        except Exception:  # noqa: BLE001
            out["other"] += 1
            continue
        if caught:
            out["warned"] += 1
        elif name == "c3d" and _same_take(got, read(src)):
            out["same"] += 1  # a count that damage made inconsistent, read to the same values anyway
        else:
            out["silent"] += 1
            if len(out["examples"]) < 3:
                keep = workdir / f"silent{out['silent']}{src.suffix}"
                keep.write_bytes(data)
                out["examples"].append(str(keep))
    return out


def _same_take(a, b) -> bool:
    return (a.positions.shape == b.positions.shape and a.names == b.names
            and np.array_equal(a.positions, b.positions, equal_nan=True))


@pytest.mark.parametrize("name", sorted(DAMAGE))
def test_damage_is_never_accepted_silently(name, tmp_path):
    if name == "c3d":
        pytest.importorskip("ezc3d")
    res = damage(name, max(FUZZ_CASES // 3, 20), tmp_path)
    assert res["silent"] == 0 and res["other"] == 0, res


@pytest.mark.parametrize("name", sorted(READERS))
def test_only_facebank_errors_escape(name, tmp_path):
    if name == "c3d":
        pytest.importorskip("ezc3d")
    res = fuzz(name, FUZZ_CASES, tmp_path)
    assert res["cases"] == FUZZ_CASES
    assert res["other"] == 0, f"{res['other']} of {res['cases']} cases escaped: {res['escapes'][0]}"
    # the mutations must reach the checks, not only bounce off the first one
    assert res["clean_errors"] > FUZZ_CASES // 10, res


def test_live_decoders_never_raise():
    """The live input decoders drop what they cannot read; nothing raises, every packet is counted."""
    from facebank.live.protocol import (FaceCapDecoder, FacebankDecoder, LiveLinkDecoder, encode_frame,
                                        encode_livelink, encode_osc)

    rng = random.Random("live")
    seeds = [encode_frame(3, 0.05, np.arange(6, dtype=float).reshape(2, 3)),
             encode_osc("/facebank/marker", "sfff", "a", 1.0, 2.0, 3.0),
             encode_osc("/facebank/commit", "if", 4, 0.1), encode_osc("/facebank/neutral", ""),
             encode_livelink(5, np.linspace(0, 1, 61)), encode_osc("/W", "if", 3, 0.5),
             encode_osc("/HRQ", "ffff", 0.0, 0.0, 0.0, 1.0)]
    decoders = [FacebankDecoder(["a", "b"], 3), LiveLinkDecoder(), FaceCapDecoder()]
    n = 0
    for i in range(FUZZ_CASES * 4):
        data = mutate_bytes(rng, seeds[i % len(seeds)], hot=48)
        for dec in decoders:
            dec.decode(data, 0.01 * i)
            n += 1
    assert all(d.packets == FUZZ_CASES * 4 for d in decoders)
    assert sum(d.dropped for d in decoders) > 0


# ---------------------------------------------------------------------------------------------------
# structure-aware mutations: each case knows what it broke, so that a read can be judged
#
# A case is (class, bytes or a path maker, expect). ``expect`` says what a read that neither raises nor warns
# must give: "damage" -> the seed's own reading (a count made inconsistent that the reader resolved to the
# same values, a padding byte cut); "prefix" -> the seed's first frames, whole (a file cut at a record end, in
# a format that counts nothing: nothing is left to tell a shorter file from a cut one); "benign" -> anything
# (a value the format allows: a negative coordinate, a NaN gap). Any other quiet read is silent damage.

_NONFINITE = [b"nan", b"inf", b"-inf", b"1e999"]
_NEGATIVE = [b"-1", b"-0.5"]


class Case:
    __slots__ = ("cls", "data", "expect", "make")

    def __init__(self, cls, data=None, expect="damage", make=None):
        self.cls, self.data, self.expect, self.make = cls, data, expect, make


def _split_lines(data: bytes) -> list[bytes]:
    return data.split(b"\n")


def _set_cell(data: bytes, li: int, ci: int, value: bytes, sep: bytes) -> bytes:
    lines = _split_lines(data)
    cells = lines[li].split(sep)
    cells[ci] = value
    lines[li] = sep.join(cells)
    return b"\n".join(lines)


def _negated(cell: bytes) -> bytes:
    c = cell.strip()
    return c[1:] if c.startswith(b"-") else b"-" + c


def _cut_cases(data: bytes, boundary: str, inside: str = "damage", every: int = 1) -> list[Case]:
    """The file cut at every line end (``boundary``) and at every ``every``-th byte inside the lines."""
    out = []
    ends = {i + 1 for i, b in enumerate(data) if b == 10}
    for at in range(1, len(data), every):
        if at not in ends:
            out.append(Case("truncation inside a record", data[:at], inside))
    out += [Case("truncation at a record boundary", data[:at], boundary) for at in sorted(ends) if at < len(data)]
    return out


def _line_cases(data: bytes, first: int, sep: bytes, numeric, *, frame_col=True, rate=None,
                prefix_expect="prefix") -> list[Case]:
    """Rows removed, the frame column changed, every numeric cell made non-finite or negative, a rate
    changed (``rate``: (line, cell) of the declared rate). ``numeric(li, ci, value)`` -> expect."""
    lines = _split_lines(data)
    rows = [i for i in range(first, len(lines)) if lines[i].strip()]
    out = []
    for i in range(len(lines)):
        if lines[i].strip():  # the first or last row gone leaves whole frames: only a count could tell
            end = i in (rows[0], rows[-1])
            out.append(Case("removed chunk (a line)", b"\n".join(lines[:i] + lines[i + 1:]),
                            prefix_expect if end else "damage"))
    if frame_col:
        for i in rows:
            f = lines[i].split(sep)[0]
            for v in (str(int(float(f)) + 1).encode(), str(int(float(f)) - 1).encode(), b"x", b"2.5", b"", b"1e30"):
                out.append(Case("frame column", _set_cell(data, i, 0, v, sep)))
    for i in range(len(lines)):
        cells = lines[i].split(sep)
        for j, c in enumerate(cells):
            if _shape_number(c) is None:
                continue
            for v in _NONFINITE + _NEGATIVE + [_negated(c)]:
                out.append(Case("non-finite or negative number", _set_cell(data, i, j, v, sep), numeric(i, j, v)))
    if rate is not None:
        li, ci = rate
        r = float(lines[li].split(sep)[ci].split(b"=")[-1])
        for factor in (2.0, 0.5, 1.5):
            cells = lines[li].split(sep)
            head = cells[ci].split(b"=")
            head[-1] = f"{r * factor:g}".encode()
            cells[ci] = b"=".join(head)
            out.append(Case("rate", b"\n".join(lines[:li] + [sep.join(cells)] + lines[li + 1:])))
    return out


def _shape_number(cell: bytes):
    try:
        float(cell)
    except ValueError:
        return None
    return cell.strip() or None


def _is_bad(v: bytes) -> bool:
    return v in (b"nan", b"inf", b"-inf", b"1e999")


def _coord_expect(v: bytes) -> str:
    """A coordinate: NaN is a gap and a negative number a position; infinity is damage."""
    return "damage" if v in (b"inf", b"-inf", b"1e999") else "benign"


def _time_expect(row: int, v: bytes) -> str:
    """A time: a negative first time is a time; anything else breaks finite, increasing times."""
    return "benign" if row == 0 and v.startswith(b"-") and not _is_bad(v) else "damage"


def _structured_trc(seed: Path, rng: random.Random) -> list[Case]:
    data = seed.read_bytes()
    lines = _split_lines(data)
    keys = lines[1].split(b"\t")

    def numeric(li, ci, v):
        if li == 2:  # header values: CameraRate and Orig* are not read
            return "damage" if keys[ci] in (b"DataRate", b"NumFrames", b"NumMarkers") else "benign"
        if li >= 6:
            return "damage" if ci == 0 else _time_expect(li - 6, v) if ci == 1 else _coord_expect(v)
        return "benign"

    out = _cut_cases(data, "damage") + _line_cases(data, 6, b"\t", numeric, rate=(2, 0), prefix_expect="damage")
    vals = lines[2].split(b"\t")
    for ci, name in enumerate(keys):
        out.append(Case("empty header value", _set_cell(data, 2, ci, b"", b"\t"),
                        "damage" if name in (b"DataRate", b"NumFrames", b"NumMarkers", b"Units") else "benign"))
        if name in (b"NumFrames", b"NumMarkers"):
            for d in (-2, -1, 1, 2):
                out.append(Case("counts", _set_cell(data, 2, ci, str(int(vals[ci]) + d).encode(), b"\t")))
    return out


def _structured_csv(seed: Path, rng: random.Random) -> list[Case]:
    data = seed.read_bytes()

    def numeric(li, ci, v):
        return "damage" if ci == 0 else _time_expect(li - 2, v) if ci == 1 else _coord_expect(v)

    lines = _split_lines(data)
    out = _cut_cases(data, "prefix", "prefix") + _line_cases(data, 2, b",", numeric)
    for rate in (b"nan", b"inf", b"-60", b"0", b"120", b"30", b"90"):
        out.append(Case("rate", data.replace(b"rate=60", b"rate=" + rate, 1)))
    for j in range(2, len(lines[1].split(b","))):  # a column name removed or repeated: the counts disagree
        cells = lines[1].split(b",")
        out.append(Case("counts", b"\n".join([lines[0], b",".join(cells[:j] + cells[j + 1:])] + lines[2:])))
        out.append(Case("counts", b"\n".join([lines[0], b",".join(cells[:j + 1] + cells[j:])] + lines[2:])))
    return out


def _structured_weights(seed: Path, rng: random.Random) -> list[Case]:
    data = seed.read_bytes()
    if seed.suffix == ".json":
        doc = json.loads(data)
        out = [Case("truncation inside a record", data[:at]) for at in range(1, len(data) - 1, 3)]
        for key in ("times", "weights"):
            for i in range(len(doc[key])):
                d = json.loads(data)
                del d[key][i]
                out.append(Case("removed chunk (a row)", json.dumps(d).encode()))
        for i in range(len(doc["times"])):
            for v in (float("nan"), float("inf"), -1.0):
                d = json.loads(data)
                d["times"][i] = v
                out.append(Case("non-finite or negative number", json.dumps(d).encode(),
                                "benign" if i == 0 and v == -1.0 else "damage"))
            for j in range(len(doc["names"])):
                for v in (float("nan"), float("-inf"), -0.5):
                    d = json.loads(data)
                    d["weights"][i][j] = v
                    out.append(Case("non-finite or negative number", json.dumps(d).encode(),
                                    "benign" if v == -0.5 else "damage"))
        d = json.loads(data)
        d["names"].append("extra")
        out.append(Case("counts", json.dumps(d).encode()))
        return out

    def numeric(li, ci, v):
        if ci == 0:
            return "damage"
        if ci == 1:
            return _time_expect(li - 1, v)
        return "benign" if v.startswith(b"-") and not _is_bad(v) else "damage"

    lines = _split_lines(data)
    out = _cut_cases(data, "prefix", "prefix") + _line_cases(data, 1, b",", numeric)
    cells = lines[0].split(b",")
    for j in range(2, len(cells)):
        out.append(Case("counts", b"\n".join([b",".join(cells[:j] + cells[j + 1:])] + lines[1:])))
    return out


def _structured_c3d(seed: Path, rng: random.Random) -> list[Case]:
    import struct

    from facebank.formats.c3d import read_c3d_parameters

    data = seed.read_bytes()
    params = read_c3d_parameters(seed)
    off = lambda g, n: params[(g, n)].offset  # noqa: E731
    data_off = (struct.unpack_from("<H", data, 16)[0] - 1) * 512
    k = struct.unpack_from("<H", data, 2)[0]
    t = struct.unpack_from("<H", data, 8)[0]
    frame = 16 * k

    def patch(fmt, at, value):
        raw = bytearray(data)
        struct.pack_into(fmt, raw, at, value)
        return bytes(raw)

    out = []
    for d in (-1, 1, 2):
        out.append(Case("counts", patch("<H", 2, k + d)))                         # header word 2
        out.append(Case("counts", patch("<h", off("POINT", "USED"), k + d)))
        out.append(Case("counts", patch("<h", off("POINT", "FRAMES"), t + d)))
        out.append(Case("counts", patch("<H", 8, t + d)))                         # header word 5: last frame
        out.append(Case("counts", patch("<H", 4, max(d, 0))))                    # header word 3: analog words
    out.append(Case("frame column", patch("<H", 6, 2)))                             # header word 4: first frame
    rate = struct.unpack_from("<f", data, off("POINT", "RATE"))[0]
    for factor in (2.0, 0.5):
        out.append(Case("rate", patch("<f", off("POINT", "RATE"), rate * factor)))
        out.append(Case("rate", patch("<f", 20, rate * factor)))                  # header word 11
    for v in (float("nan"), float("inf"), -60.0, 0.0):
        out.append(Case("non-finite or negative number", patch("<f", off("POINT", "RATE"), v)))
        out.append(Case("non-finite or negative number", patch("<f", 20, v), "benign"))  # POINT:RATE stands
        out.append(Case("non-finite or negative number", patch("<f", off("POINT", "SCALE"), v)))
    out.append(Case("non-finite or negative number", patch("<f", off("POINT", "SCALE"), 1.0)))  # float -> int16
    for v in (0, 1, 0xFFFF):
        out.append(Case("counts", patch("<H", 16, v)))                           # header word 9: data block
    for f in range(t):
        for m in range(k):
            at = data_off + (f * k + m) * 16
            for axis in range(3):
                for v in (float("nan"), float("inf"), -1.0):
                    out.append(Case("non-finite or negative number", patch("<f", at + 4 * axis, v),
                                    "damage" if v == float("inf") else "benign"))
            out.append(Case("non-finite or negative number", patch("<f", at + 12, -1.0), "benign"))  # a gap
    for at in range(512, len(data), 512):                                          # a whole block removed
        out.append(Case("removed chunk (a block)", data[:at - 512] + data[at:]))
    for f in range(t):                                                             # a whole frame removed
        at = data_off + f * frame
        out.append(Case("removed chunk (a frame)", data[:at] + data[at + frame:]))
    out += [Case("truncation at a record boundary", data[:data_off + f * frame]) for f in range(t)]
    out += [Case("truncation inside a record", data[:at]) for at in range(1, data_off + t * frame, 3)
            if at < data_off or (at - data_off) % frame]
    return out


def _structured_fbrec(seed: Path, rng: random.Random) -> list[Case]:
    import struct
    import zlib

    data = seed.read_bytes()
    hlen = struct.unpack_from("<I", data, 8)[0]
    head_end = 12 + hlen + 4
    chunks, pos = [], head_end
    while pos + 12 <= len(data):
        tag, length, _ = struct.unpack_from("<4sII", data, pos)
        chunks.append((tag, pos, pos + 12 + length))
        pos += 12 + length

    def rebuild(parts):
        return data[:head_end] + b"".join(struct.pack("<4sII", t, len(b), zlib.crc32(b, zlib.crc32(t))) + b
                                          for t, b in parts)

    parts = [(t, data[a + 12:b]) for t, a, b in chunks]
    out = []
    for i, (tag, a, b) in enumerate(chunks):
        out.append(Case("removed chunk", data[:a] + data[b:]))
        if tag == b"FRMS":
            p = parts[i][1]
            (f,) = struct.unpack_from("<I", p, 0)
            for d in (-1, 1):
                q = struct.pack("<I", f + d) + p[4:]
                out.append(Case("counts", rebuild(parts[:i] + [(tag, q)] + parts[i + 1:])))
            frms = [x for x, c in enumerate(chunks) if c[0] == b"FRMS"]
            for j in range(f):
                n = struct.unpack_from("<q", p, 4 + 8 * j)[0]
                # the session's first and last numbers have nothing on one side to disagree with (a first
                # number moved up reads as a sender that restarted)
                tail = "benign" if (i == frms[-1] and j == f - 1) or (i == frms[0] and j == 0) else "damage"
                for v, expect in ((n + 3, tail), (n - 1, tail), (0, "benign")):
                    q = p[:4 + 8 * j] + struct.pack("<q", v) + p[12 + 8 * j:]
                    out.append(Case("frame column", rebuild(parts[:i] + [(tag, q)] + parts[i + 1:]), expect))
    header = json.loads(data[12:12 + hlen])
    for v in (float("nan"), float("inf"), -60.0):
        h = dict(header, rate=v)
        js = json.dumps(h).encode()
        out.append(Case("non-finite or negative number",
                        data[:8] + struct.pack("<I", len(js)) + js + struct.pack("<I", zlib.crc32(js)) + data[head_end:]))
    ends = [a for _, a, _ in chunks]
    out += [Case("truncation at a record boundary", data[:a], "prefix") for a in ends[1:]]
    out += [Case("truncation inside a record", data[:at], "prefix" if at >= head_end else "damage")
            for at in range(1, len(data), 5) if at not in ends]
    return out


def _structured_map(seed: Path, rng: random.Random) -> list[Case]:
    import re

    data = seed.read_bytes()
    lines = _split_lines(data)
    out = []
    for i, line in enumerate(lines):
        m = re.match(rb"(\w+) = (.*)$", line)
        if not m or m.group(1) in (b"units",):
            continue
        key, value = m.group(1), m.group(2)
        nums = list(re.finditer(rb"-?\d+(\.\d+)?", value))
        for n in nums:
            for v in [b"nan", b"inf", b"-inf", b"-1", b"-0.2"]:
                body = value[:n.start()] + v + value[n.end():]
                expect = "benign" if key == b"gain" and v in (b"-1", b"-0.2") else "damage"
                out.append(Case("non-finite or negative number",
                                b"\n".join(lines[:i] + [key + b" = " + body] + lines[i + 1:]), expect))
        if value.startswith(b"["):
            items = value[1:-1].split(b", ")
            for body in (b"[" + b", ".join(items[:-1]) + b"]", b"[" + b", ".join(items + items[-1:]) + b"]"):
                out.append(Case("counts", b"\n".join(lines[:i] + [key + b" = " + body] + lines[i + 1:])))
        out.append(Case("removed chunk (a key)", b"\n".join(lines[:i] + lines[i + 1:]),
                        "benign" if key in (b"weight", b"gain") else "damage"))
    # a map cut at a line end is a shorter map (TOML counts nothing): read, unjudged; cut inside a line, it
    # must not read as a changed value
    ends = [i + 1 for i, b in enumerate(data) if b == 10]
    out += [Case("truncation at a record boundary", data[:a], "benign") for a in ends[:-1]]
    out += [Case("truncation inside a record", data[:at],
                 "benign" if data[at - 1:at] in (b"]", b'"') or data[at:at + 1] == b"\n" else "damage")
            for at in range(1, len(data)) if at not in ends]
    return out


def _structured_obj(seed: Path, rng: random.Random) -> list[Case]:
    data = seed.read_bytes()
    lines = _split_lines(data)
    out = []
    for i, line in enumerate(lines):
        parts = line.split(b" ")
        if parts[0] == b"v":
            for j in range(1, len(parts)):
                for v in _NONFINITE + _NEGATIVE:
                    q = parts[:j] + [v] + parts[j + 1:]
                    out.append(Case("non-finite or negative number", b"\n".join(lines[:i] + [b" ".join(q)] + lines[i + 1:]),
                                    "benign" if v in _NEGATIVE else "damage"))
            out.append(Case("counts", b"\n".join(lines[:i] + [b" ".join(parts[:-1])] + lines[i + 1:])))
        if parts[0] == b"f":
            for j in range(1, len(parts)):
                for v, expect in ((b"0", "damage"), (b"99", "damage"), (b"-1", "benign"), (b"nan", "damage")):
                    q = parts[:j] + [v] + parts[j + 1:]
                    out.append(Case("non-finite or negative number", b"\n".join(lines[:i] + [b" ".join(q)] + lines[i + 1:]),
                                    expect))
            out.append(Case("counts", b"\n".join(lines[:i] + [b" ".join(parts[:3])] + lines[i + 1:])))
    ends = [i + 1 for i, b in enumerate(data) if b == 10]
    out += [Case("truncation at a record boundary", data[:a], "benign") for a in ends[:-1]]  # a smaller mesh
    last = data.rstrip(b"\n").rfind(b"\n") + 1
    out += [Case("truncation inside a record", data[:at]) for at in range(last + 1, len(data) - 1)]
    return out


def _structured_manifest(seed: Path, rng: random.Random) -> list[Case]:
    import re

    data = seed.read_bytes()
    lines = _split_lines(data)
    out = []
    if seed.suffix == ".toml":
        for i, line in enumerate(lines):
            m = re.match(rb"(\w+) = (-?\d+(\.\d+)?)$", line)
            if m:
                for v in (b"nan", b"inf", b"-1", b"-0.5"):
                    out.append(Case("non-finite or negative number",
                                    b"\n".join(lines[:i] + [m.group(1) + b" = " + v] + lines[i + 1:])))
        out.append(Case("counts", data.replace(b'name = "day1-a"', b'name = "b"')))      # two takes, one name
        out.append(Case("counts", data.replace(b'name = "day1-a"', b'name = "B"')))
        out.append(Case("directory where a file belongs", data.replace(b'"a.trc"', b'"sub.trc"')))
        out.append(Case("long path", data.replace(b'"a.trc"', b'"' + b"x" * 300 + b'.trc"')))
        out.append(Case("long path", data.replace(b'"a.trc"', b'"' + b"/".join([b"d" * 200] * 25) + b'.trc"')))
        ends = [i + 1 for i, b in enumerate(data) if b == 10]
        out += [Case("truncation at a record boundary", data[:a], "benign") for a in ends[:-1]]
        out += [Case("truncation inside a record", data[:at],
                     "benign" if data[at - 1:at] in (b"]", b'"') or data[at:at + 1] == b"\n" else "damage")
                for at in range(1, len(data)) if at not in ends]
        return out
    for i in range(2, len(lines)):
        cells = lines[i].split(b",")
        for j in (3, 4):
            if j < len(cells) and cells[j]:
                for v in (b"nan", b"inf", b"-1"):
                    out.append(Case("non-finite or negative number", _set_cell(data, i, j, v, b",")))
    out.append(Case("counts", data.replace(b"a.trc,one,", b"a.trc,b,")))
    out.append(Case("directory where a file belongs", data.replace(b"a.trc,", b"sub.trc,")))
    out.append(Case("long path", data.replace(b"a.trc,", b"x" * 300 + b".trc,")))
    out += _cut_cases(data, "prefix", "prefix")
    return out


def _structured_gltf(seed: Path, rng: random.Random) -> list[Case]:
    import struct

    data = seed.read_bytes()
    if data[:4] != b"glTF":
        return []
    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + jlen])
    rest = data[20 + jlen:]

    def pack(d, bin_=rest):
        js = json.dumps(d).encode()
        js += b" " * (-len(js) % 4)
        body = struct.pack("<II", len(js), 0x4E4F534A) + js + bin_
        return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body

    out = []
    for i, acc in enumerate(doc.get("accessors", [])):
        for d in (-1, 1):
            x = json.loads(json.dumps(doc))
            x["accessors"][i]["count"] = acc["count"] + d
            out.append(Case("counts", pack(x)))
        for v in (-1, -4):
            x = json.loads(json.dumps(doc))
            x["accessors"][i]["count"] = v
            out.append(Case("non-finite or negative number", pack(x)))
        x = json.loads(json.dumps(doc))
        x["accessors"][i]["byteOffset"] = acc.get("byteOffset", 0) + 4
        out.append(Case("counts", pack(x)))
    float_views = {a["bufferView"] for a in doc["accessors"] if a["componentType"] == 5126 and "bufferView" in a}
    float_views |= {a["sparse"]["values"]["bufferView"] for a in doc["accessors"] if "sparse" in a}
    for i, bv in enumerate(doc.get("bufferViews", [])):
        for key, d in (("byteLength", -4), ("byteOffset", 4), ("byteLength", -1)):
            x = json.loads(json.dumps(doc))
            x["bufferViews"][i][key] = bv.get(key, 0) + d
            # floats carry min/max to check them by; an index view moved onto other bytes that still read as
            # indices in range is a valid file, whatever it meant
            moved = key == "byteOffset" and i not in float_views
            out.append(Case("counts", pack(x), "benign" if moved else "damage"))
    for key in ("accessors", "bufferViews", "meshes", "buffers"):
        for i in range(len(doc.get(key, []))):
            x = json.loads(json.dumps(doc))
            del x[key][i]
            out.append(Case("removed chunk", pack(x)))
    out.append(Case("removed chunk", pack(doc, b"")))
    binary = rest[8:]
    floats = set()  # the bytes of float data: another pattern in an index is an index, not a non-finite number
    for acc in doc["accessors"]:
        if acc["componentType"] != 5126:
            continue
        for ref in ([acc] if "bufferView" in acc else []) + ([acc["sparse"]["values"]] if "sparse" in acc else []):
            bv = doc["bufferViews"][ref["bufferView"]]
            start = bv.get("byteOffset", 0) + ref.get("byteOffset", 0)
            floats.update(range(start, start + bv["byteLength"], 4))
    for at in sorted(floats):
        for v, expect in ((float("nan"), "damage"), (float("inf"), "damage"), (-1.0, "benign")):
            b = bytearray(binary)
            struct.pack_into("<f", b, at, v)
            out.append(Case("non-finite or negative number", pack(doc, rest[:8] + bytes(b)), expect))
    out += [Case("truncation inside a record", data[:at]) for at in range(1, len(data), 7)]
    return out


def _path_cases(seed: Path, rng: random.Random) -> list[Case]:
    """Long and odd paths, directories and devices where the file belongs."""
    def at(name, how="copy"):
        def make(d: Path) -> Path:
            p = d / name
            if how == "copy":
                p.write_bytes(seed.read_bytes())
            elif how == "dir":
                p.mkdir()
            elif how == "link":
                p.symlink_to(d / "no-such-target")
            return p
        return make

    sfx = seed.suffix
    return [Case("directory where a file belongs", make=at(f"dir{sfx}", "dir")),
            Case("long path", make=lambda d: d / ("x" * 300 + sfx)),
            Case("long path", make=lambda d: d / ("/".join(["y" * 200] * 25) + sfx)),
            Case("odd path", make=lambda d: Path("/dev/null")),
            Case("odd path", make=at(f"broken{sfx}", "link")),
            Case("odd path", make=at(f"-dash \u00e9\u6f22 {sfx}")),
            Case("odd path", make=at(f"new\nline{sfx}")),
            Case("odd path", make=at(os.fsdecode(b"bad\xff" + sfx.encode())))]


def _canon(result):
    """What a read gave, in comparable form."""
    from facebank.formats.fbrec import Recording
    from facebank.take import Take

    if isinstance(result, Take):
        return ("take", result.names, np.asarray(result.positions, np.float64), result.rate, result.times)
    if isinstance(result, Recording):
        return ("rec", result.frames, result.markers, result.weights, result.times)
    if isinstance(result, tuple) and len(result) == 3:  # weights
        return ("weights", result[0], result[2], None, result[1])
    if isinstance(result, list):  # manifest
        return ("manifest", [(str(t.path), t.name, json.dumps(t.options, sort_keys=True), t.characters) for t in result])
    if hasattr(result, "markers") and hasattr(result, "units"):  # a marker map
        return ("map", result.markers, result.units, tuple(result.axis_weights), result.extra)
    if hasattr(result, "deltas"):
        return ("bank", result.names, result.neutral, result.deltas)
    return ("mesh", result.vertices, result.face_sizes, result.face_vertices)


def _same(a, b, prefix: bool = False) -> bool:
    if a[0] != b[0]:
        return False
    if a[0] == "manifest":
        return a[1] == b[1] or (prefix and 0 < len(a[1]) < len(b[1]) and a[1] == b[1][:len(a[1])])
    if a[0] == "map":
        return a[1:] == b[1:] or (prefix and a[2:] == b[2:] and a[1] == b[1][:len(a[1])])
    if a[0] in ("take", "weights"):
        n, m = len(a[2]), len(b[2])
        if a[1] != b[1] or not (n == m or (prefix and 0 < n < m)):
            return False
        if not (a[3] is None or abs(a[3] - b[3]) <= 1e-9 * b[3]):
            return False
        # whole frames at one end gone ("prefix"): the first n, or the last n on their own times
        return any(np.array_equal(a[2], b[2][s:s + n], equal_nan=True)
                   and np.allclose(a[4], b[4][s:s + n], rtol=0, atol=1e-12) for s in {0, m - n})
    if a[0] == "rec":
        n = len(a[1])
        if not (n == len(b[1]) or (prefix and n < len(b[1]))):
            return False
        return all(np.array_equal(x, y[:n], equal_nan=True) for x, y in zip(a[1:], b[1:]))
    return all(x == y if isinstance(x, tuple) else np.array_equal(x, y, equal_nan=True) for x, y in zip(a[1:], b[1:]))


def _read_fbrec_whole(path: Path):
    from facebank.formats.fbrec import read_recording

    return read_recording(path)


STRUCTURED = {
    "trc": (_seeds_trc, _structured_trc, _read_take),
    "csv": (_seeds_csv, _structured_csv, _read_take),
    "c3d": (lambda d: [_seeds_c3d(d)[0]], _structured_c3d, _read_take),
    "weights": (_seeds_weights, _structured_weights, _read_weights),
    "fbrec": (_seeds_fbrec, _structured_fbrec, _read_fbrec_whole),
    "map": (_seeds_map, _structured_map, _read_map),
    "obj": (_seeds_obj, _structured_obj, _read_obj),
    "manifest": (_seeds_manifest, _structured_manifest, _read_manifest_list),  # read_manifest's takes
    "gltf": (lambda d: _seeds_gltf(d)[:1], _structured_gltf, _read_gltf),
}


def _sample(cases: list[Case], limit: int | None) -> list[Case]:
    """At most about ``limit`` cases: every class kept, the large ones (cuts at every byte) evenly thinned."""
    if not limit or len(cases) <= limit:
        return cases
    by: dict[str, list[Case]] = {}
    for c in cases:
        by.setdefault(c.cls, []).append(c)
    share = max(limit // len(by), 1)
    out = []
    for group in by.values():
        step = max(len(group) / share, 1.0)
        out += [group[int(i * step)] for i in range(min(share, len(group)))]
    return out


def structured(name: str, workdir: Path, seed: int = 0, limit: int | None = None) -> dict:
    """The structure-aware cases of reader ``name`` (all, or about ``limit`` a seed file): the counts of
    outcomes, silent damage with examples."""
    make, cases_of, read = STRUCTURED[name]
    seeds = make(workdir)
    rng = random.Random(f"structured:{name}:{seed}")
    if name == "manifest":
        (workdir / "sub.trc").mkdir(exist_ok=True)  # a take path that is a folder
    out = {"cases": 0, "accepted": 0, "warned": 0, "allowed": 0, "clean_errors": 0, "other": 0, "silent": 0,
           "classes": {}, "examples": [], "escapes": []}
    for src in seeds:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            want = _canon(read(src))
        cases = _sample(cases_of(src, rng), limit) + _path_cases(src, rng)
        for i, case in enumerate(cases):
            out["cases"] += 1
            cls = out["classes"].setdefault(case.cls, {"cases": 0, "allowed": 0, "silent": 0, "other": 0})
            cls["cases"] += 1
            if case.make is None:
                path = workdir / f"case{src.suffix}"
                path.write_bytes(case.data)
            else:
                sub = workdir / f"paths{i}"
                sub.mkdir()
                try:
                    path = case.make(sub)
                except OSError:  # a path this system cannot even create: the reader is given it anyway
                    path = sub / "unmade"
            try:
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    got = read(path)
            except FacebankError:
                out["clean_errors"] += 1
                continue
            except Exception:  # noqa: BLE001 - the point of the test
                out["other"] += 1
                cls["other"] += 1
                if len(out["escapes"]) < 5:
                    out["escapes"].append((case.cls, traceback.format_exc(limit=3)))
                continue
            out["accepted"] += 1
            if caught:
                out["warned"] += 1
                continue
            if case.expect == "benign":  # a value the format allows, or a change nothing in it can tell
                out["allowed"] += 1
                cls["allowed"] += 1
                continue
            if not _same(_canon(got), want, prefix=case.expect == "prefix"):
                out["silent"] += 1
                cls["silent"] += 1
                if len(out["examples"]) < 5:
                    keep = workdir / f"silent{out['silent']}{src.suffix}"
                    if case.data is not None:
                        keep.write_bytes(case.data)
                    out["examples"].append((case.cls, str(keep)))
    return out


@pytest.mark.parametrize("name", sorted(STRUCTURED))
def test_structure_aware_mutations_are_refused_warned_or_read_equal(name, tmp_path):
    if name == "c3d":
        pytest.importorskip("ezc3d")
    res = structured(name, tmp_path, limit=FUZZ_CASES)
    assert res["other"] == 0, f"{res['other']} of {res['cases']} cases escaped: {res['escapes'][0]}"
    assert res["silent"] == 0, f"{res['silent']} of {res['cases']} cases read silently as other data: {res['examples']}"
    assert res["clean_errors"] > res["cases"] // 10, res


if __name__ == "__main__":  # the long run quoted in reports: python tests/test_fuzz_readers.py 10000
    import tempfile

    count = int(sys.argv[1]) if len(sys.argv) > 1 else 1000
    only = sys.argv[2:] or sorted(READERS)
    for name in only:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            r = fuzz(name, count, Path(tmp))
            print(f"{name:8s} cases {r['cases']:6d}  accepted {r['accepted']:6d}  clean errors "
                  f"{r['clean_errors']:6d}  other {r['other']:4d}  ({time.perf_counter() - t0:.1f} s)")
            for where, tb in r["escapes"][:3]:
                print("   ", tb.strip().splitlines()[-1], "|", tb.strip().splitlines()[-3].strip()[:120])
    for name in only:
        if name not in DAMAGE:
            continue
        with tempfile.TemporaryDirectory() as tmp:
            r = damage(name, max(count // 10, 20), Path(tmp))
            print(f"damage {name:8s} cases {r['cases']:5d}  refused {r['refused']:5d}  warned {r['warned']:5d}  "
                  f"read equal {r['same']:5d}  silent {r['silent']:5d}  other {r['other']:4d}")
