"""C3D motion-capture files: bytes <-> ``Take``.

``read_c3d`` is a vectorised NumPy reader of the 3D point block (ezc3d's Python reader is several times
slower on long takes); ``write_c3d`` writes through ezc3d. Positions are stored as float32, in the
file's POINT:UNITS. A sample is a gap (NaN) when its residual word is negative or a coordinate is NaN.

The header counts frames in 16 bits. Longer takes are read through TRIAL:ACTUAL_START_FIELD /
ACTUAL_END_FIELD or POINT:LONG_FRAMES when present, else through the size of the data section when the
16-bit count is saturated (65535) or wrapped; a take whose length cannot be told is refused, never
silently truncated.

Real files are read as ezc3d reads them: the parameter section is followed along its record chain (some
writers declare fewer blocks than they fill), duplicate labels are made unique (``RTHI``, ``RTHI_4``)
and empty labels named by their index (``point7``), with a warning; a marker that is never valid stays
in the take as a gap, with a warning. Fields that contradict each other (POINT:USED against header word
2, the analog words of header word 3 against ANALOG:USED and ANALOG:RATE) are resolved by the size of
the data actually present, with a warning, or refused when no reading fits it; so are POINT:RATE against
header word 11 (POINT:RATE is used) and header words 4-5 against POINT:FRAMES and the data. As the
reference readers do: POINT:UNITS spelt out or cut to its first four letters (``mete``) is read, the
latter with a warning; a last frame the data stops inside is left out, with a warning (the ``c3d``
package reads the complete frames); frames of all zero bytes (padding where data should be) are warned.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FacebankError
from ..take import UNITS, Take

__all__ = ["read_c3d", "write_c3d", "C3DParameter", "read_c3d_parameters"]

_BLOCK = 512
_INTEL, _DEC, _MIPS = 84, 85, 86
_U16_MAX = 65535


@dataclass(frozen=True)
class C3DParameter:
    """One parameter of the parameter section.

    Attributes
    ----------
    group, name : str
        Upper-case names, e.g. ("POINT", "LABELS").
    type : int
        -1 char, 1 byte, 2 int16, 4 float32.
    dims : tuple of int
        Dimensions as stored (first dimension fastest; for strings dims[0] is the string length).
    value : ndarray or tuple of str
        Decoded value: strings for char parameters (trailing blanks stripped), else a flat array.
    offset : int
        Byte offset of the value in the file (for tools that patch a file in place).
    """

    group: str
    name: str
    type: int
    dims: tuple[int, ...]
    value: object
    offset: int


class _Reader:
    """Parses the header and the parameter section of one file; messages name the file."""

    def __init__(self, path: Path):
        self.path = path
        self.src = str(path)
        try:
            self.size = os.path.getsize(path)
            with open(path, "rb") as fh:
                self.head = fh.read(_BLOCK)
        except OSError as exc:
            raise FacebankError(f"{self.src}: cannot read the file ({exc.strerror or exc})") from None
        if len(self.head) < _BLOCK:
            raise FacebankError(f"{self.src}: header: expected a 512-byte header block, "
                                f"the file has {self.size} bytes")
        if self.head[1] != 0x50:
            raise FacebankError(f"{self.src}: header: byte 2 is 0x{self.head[1]:02x}, expected 0x50 "
                                "(not a C3D file)")
        pblock = self.head[0]
        if pblock < 2:
            raise FacebankError(f"{self.src}: header: parameter block is {pblock}, expected >= 2")
        pstart = (pblock - 1) * _BLOCK
        with open(path, "rb") as fh:
            fh.seek(pstart)
            first = fh.read(4)
            if len(first) < 4:
                raise FacebankError(f"{self.src}: parameter section: starts at byte {pstart}, "
                                    f"beyond the end of the file ({self.size} bytes)")
            nblocks, proc = first[2], first[3]
            if proc not in (_INTEL, _DEC, _MIPS):
                raise FacebankError(f"{self.src}: parameter section: processor type {proc}, "
                                    "expected 84 (Intel), 85 (DEC) or 86 (MIPS)")
            self.proc = proc
            self.bo = ">" if proc == _MIPS else "<"
            # The record chain, not the declared block count, says where the section ends (ezc3d reads
            # it so): read up to the data section when that follows, else the declared blocks.
            end = pstart + max(nblocks, 1) * _BLOCK
            data_off = (self.header_u16(9) - 1) * _BLOCK
            if data_off > end:
                end = data_off
            fh.seek(pstart)
            self.pbytes = fh.read(min(end, self.size) - pstart)
        self.pstart = pstart
        self.declared_blocks = nblocks
        self.params: dict[tuple[str, str], C3DParameter] = {}
        self._parse_parameters()

    # -- low level decoding ---------------------------------------------------------------------------
    def floats(self, raw: bytes | np.ndarray, count: int = -1, offset: int = 0) -> np.ndarray:
        if self.proc == _DEC:
            return _dec_to_ieee(np.frombuffer(raw, "<u2", count=2 * count if count >= 0 else -1,
                                              offset=offset))
        return np.frombuffer(raw, self.bo + "f4", count=count, offset=offset)

    def ints(self, raw: bytes, count: int = -1, offset: int = 0) -> np.ndarray:
        return np.frombuffer(raw, self.bo + "i2", count=count, offset=offset)

    def header_u16(self, word: int) -> int:
        """1-based 16-bit header word, unsigned."""
        return int(np.frombuffer(self.head, self.bo + "u2", count=1, offset=2 * (word - 1))[0])

    def header_float(self, word: int) -> float:
        return float(self.floats(self.head, 1, 2 * (word - 1))[0])

    def _parse_parameters(self) -> None:
        b = self.pbytes
        pos = 4
        groups: dict[int, str] = {}
        pending: list[tuple[int, str, int, tuple[int, ...], object, int]] = []
        while pos + 2 <= len(b):
            nchar = _s8(b[pos])
            gid = _s8(b[pos + 1])
            if nchar == 0 or gid == 0:
                break
            nchar = abs(nchar)
            name_end = pos + 2 + nchar
            if name_end + 2 > len(b):
                raise FacebankError(f"{self.src}: parameter section: record at byte "
                                    f"{self.pstart + pos} runs past the end of the section")
            name = b[pos + 2:name_end].decode("latin-1").strip().upper()
            nxt = int(np.frombuffer(b, self.bo + "i2", count=1, offset=name_end)[0])
            body = name_end + 2
            if gid < 0:
                groups[-gid] = name
            else:
                try:
                    ptype = _s8(b[body])
                    ndim = b[body + 1]
                    dims = tuple(int(d) for d in b[body + 2:body + 2 + ndim])
                    if len(dims) != ndim:
                        raise IndexError
                except IndexError:
                    raise FacebankError(f"{self.src}: parameter section: parameter {name!r} is cut off "
                                        "at the end of the section") from None
                if ptype not in (-1, 1, 2, 4):
                    raise FacebankError(f"{self.src}: parameter section: parameter {name!r} has type "
                                        f"{ptype}, expected -1, 1, 2 or 4")
                count = int(np.prod(dims)) if dims else 1
                vstart = body + 2 + ndim
                vend = vstart + count * abs(ptype)
                if vend > len(b):
                    raise FacebankError(f"{self.src}: parameter section: parameter {name!r} needs "
                                        f"{vend - vstart} bytes of data, the section ends first")
                raw = b[vstart:vend]
                if ptype == -1:
                    if len(dims) <= 1:
                        value: object = (raw.decode("latin-1").rstrip(" \x00"),)
                    else:
                        width = dims[0]
                        value = tuple(raw[i * width:(i + 1) * width].decode("latin-1").rstrip(" \x00")
                                      for i in range(count // max(width, 1)))
                elif ptype == 1:
                    value = np.frombuffer(raw, np.int8).copy()
                elif ptype == 2:
                    value = self.ints(raw).copy()
                else:
                    value = self.floats(raw).astype(np.float64)
                pending.append((gid, name, ptype, dims, value, self.pstart + vstart))
            if nxt == 0:
                break
            if nxt < 0:
                raise FacebankError(f"{self.src}: parameter section: record {name!r} points backwards "
                                    f"({nxt} bytes)")
            pos = name_end + nxt
        for gid, name, ptype, dims, value, off in pending:
            group = groups.get(gid, f"GROUP{gid}")
            self.params[(group, name)] = C3DParameter(group, name, ptype, dims, value, off)

    # -- typed parameter access -----------------------------------------------------------------------
    def get(self, group: str, name: str) -> C3DParameter | None:
        return self.params.get((group, name))

    def scalar(self, group: str, name: str, *, unsigned: bool = False) -> float | None:
        p = self.get(group, name)
        if p is None or isinstance(p.value, tuple) or len(p.value) == 0:  # type: ignore[arg-type]
            return None
        v = p.value[0]  # type: ignore[index]
        if p.type == 2 and unsigned:
            return int(np.uint16(np.int16(v)))
        if p.type == 1 and unsigned:
            return int(np.uint8(np.int8(v)))
        return float(v) if p.type == 4 else int(v)

    def count(self, group: str, name: str) -> int | None:
        """A non-negative integer count (int16 read unsigned, or a float holding a whole number)."""
        v = self.scalar(group, name, unsigned=True)
        if v is None:
            return None
        if not (np.isfinite(v) and 0 <= v < 2 ** 31 and float(v) == int(v)):
            raise FacebankError(f"{self.src}: {group}:{name}: {v}, expected a whole number >= 0")
        return int(v)

    def strings(self, group: str, name: str) -> tuple[str, ...] | None:
        p = self.get(group, name)
        if p is None or not isinstance(p.value, tuple):
            return None
        return p.value

    def long_field(self, name: str) -> int | None:
        """TRIAL:ACTUAL_*_FIELD: two 16-bit words, low word first, forming a 32-bit frame number."""
        p = self.get("TRIAL", name)
        if p is None or isinstance(p.value, tuple):
            return None
        v = np.asarray(p.value)
        if len(v) and not (np.isfinite(v[:2]).all() and (np.abs(v[:2]) < 2 ** 31).all()):
            raise FacebankError(f"{self.src}: TRIAL:{name}: {v[:2].tolist()}, expected two 16-bit words")
        if len(v) >= 2:  # ezc3d stores the two words as floats, others as int16
            w = v[:2].astype(np.int64) & 0xFFFF
            return int(w[0] + (w[1] << 16))
        if len(v) == 1:
            return int(v[0]) if p.type == 4 else int(np.uint16(np.int16(v[0])))
        return None


def _s8(x: int) -> int:
    return x - 256 if x > 127 else x


def _dec_to_ieee(words: np.ndarray) -> np.ndarray:
    """DEC (VAX F) floats given as little-endian 16-bit words -> float32 (swap the words, divide by 4)."""
    w = words.reshape(-1, 2)[:, ::-1].copy()
    return (w.view("<f4").ravel() / np.float32(4.0)).astype(np.float32)


def read_c3d_parameters(path: str | os.PathLike) -> dict[tuple[str, str], C3DParameter]:
    """All parameters of a C3D file, keyed by (GROUP, NAME)."""
    return dict(_Reader(Path(path)).params)


def _labels(r: _Reader, k: int) -> tuple[str, ...]:
    """K unique labels: POINT:LABELS, LABELS2, ...; missing or empty ones named ``point<i>`` and
    repeated ones ``<label>_<i>`` (i the 1-based point index), with a warning, as the references keep
    such files readable."""
    labels: list[str] = []
    for name in ["LABELS"] + [f"LABELS{i}" for i in range(2, 100)]:
        chunk = r.strings("POINT", name)
        if chunk is None:
            if name != "LABELS":
                break
            continue
        labels.extend(chunk)
        if len(labels) >= k:
            break
    names = [s.strip() for s in labels[:k]]
    empty = [i for i, n in enumerate(names) if not n]
    if empty:
        warnings.warn(f"{r.src}: POINT:LABELS: {len(empty)} point(s) have an empty label (first: point "
                      f"{empty[0] + 1}); named point<index>", stacklevel=3)
    names = [n or f"point{i + 1}" for i, n in enumerate(names)]
    if len(names) < k:
        warnings.warn(f"{r.src}: POINT:LABELS names {len(names)} of the {k} points; the others are named "
                      f"point<index> (point{len(names) + 1}...)", stacklevel=3)
    names += [f"point{i + 1}" for i in range(len(names), k)]
    taken = set(names)
    first_at: dict[str, int] = {}
    renamed = []
    for i, n in enumerate(names):
        if n not in first_at:
            first_at[n] = i
            continue
        new = f"{n}_{i + 1}"
        while new in taken:
            new += "_"
        taken.add(new)
        renamed.append(f"{n!r} of point {i + 1} (also point {first_at[n] + 1}) -> {new!r}")
        names[i] = new
    if renamed:
        warnings.warn(f"{r.src}: POINT:LABELS: {len(renamed)} duplicate label(s) renamed: "
                      + "; ".join(renamed[:5]) + ("; ..." if len(renamed) > 5 else ""), stacklevel=3)
    return tuple(names)


def _frame_count(r: _Reader, data_off: int, frame_bytes: int, read_bytes) -> int:
    """Number of frames: the 16-bit counts, the 32-bit TRIAL fields and the data actually present."""
    avail = max(r.size - data_off, 0)
    n_file = avail // frame_bytes
    tail_partial = avail - n_file * frame_bytes

    n16 = _declared_frames(r)

    start, end = r.long_field("ACTUAL_START_FIELD"), r.long_field("ACTUAL_END_FIELD")
    n_long: int | None = None
    field_name = "POINT:FRAMES"
    if start is not None and end is not None and end >= start:
        n_long, field_name = end - start + 1, "TRIAL:ACTUAL_END_FIELD"
    lf = r.count("POINT", "LONG_FRAMES") if r.get("POINT", "LONG_FRAMES") is not None else None
    if n_long is None and lf is not None and lf > 0:
        n_long, field_name = int(lf), "POINT:LONG_FRAMES"

    def _short(n_decl: int) -> int:
        """The frames present when fewer than declared: all but an incomplete last one (the ``c3d``
        package reads such a file so), with a warning; any more missing is a truncated file."""
        if n_file == n_decl - 1 and tail_partial:
            warnings.warn(f"{r.src}: {field_name}: declares {n_decl} frames of {frame_bytes} bytes, the last "
                          f"one is incomplete ({tail_partial} bytes); the {n_file} complete frames are read",
                          stacklevel=4)
            return n_file
        raise FacebankError(f"{r.src}: {field_name}: declares {n_decl} frames of {frame_bytes} bytes, "
                            f"the file holds only {n_file} complete frames (truncated?)")

    if n_long is not None and n_long >= n16:
        return n_long if n_file >= n_long else _short(n_long)

    saturated = n16 == _U16_MAX
    if n_file <= n16:
        return n16 if n_file == n16 else _short(n16)
    # The file holds more frames than the 16-bit count says. Trailing zero bytes inside the last
    # 512 bytes are block padding, not frames (ezc3d pads a whole block even when aligned).
    pad_frames = 0
    if frame_bytes <= _BLOCK:
        k = min(n_file - n16, _BLOCK // frame_bytes)
        tail = read_bytes(data_off + (n_file - k) * frame_bytes, k * frame_bytes + tail_partial)
        arr = np.frombuffer(tail, np.uint8)
        if not arr[k * frame_bytes:].any():
            frames = arr[:k * frame_bytes].reshape(k, frame_bytes).any(axis=1) if k else np.zeros(0, bool)
            nz = np.nonzero(frames)[0]
            pad_frames = k if len(nz) == 0 else k - 1 - int(nz[-1])
    n_data = n_file - pad_frames
    if n_data == n16:
        return n16
    wrapped = (n_data - n16) % 65536 == 0
    if saturated or wrapped:
        if tail_partial and read_bytes(data_off + n_file * frame_bytes, tail_partial).strip(b"\0"):
            raise FacebankError(
                f"{r.src}: POINT:FRAMES: the 16-bit frame count is {n16} (saturated or wrapped), there is "
                f"no TRIAL:ACTUAL_END_FIELD, and the data ends partway through frame {n_file + 1}: "
                "cannot tell how many frames the take has")
        return n_data
    warnings.warn(f"{r.src}: POINT:FRAMES declares {n16} frames; {n_data - n16} more frames of data "
                  "follow and are ignored", stacklevel=3)
    return n16


def _header_frames(r: _Reader) -> int:
    """The frame count of header words 4 (first frame) and 5 (last frame), modulo 2**16."""
    first, last = r.header_u16(4), r.header_u16(5)
    return (last - first + 1) % 65536 if first else last


def _check_header_frames(r: _Reader, t: int, tail: int) -> None:
    """Header words 4-5 against the T frames read (from POINT:FRAMES and the data): a warning where they
    disagree, as the 16-bit words may only differ by wrapping or saturating past 65535 frames, or count
    an incomplete last frame (``tail`` bytes of data after the T frames, already warned of)."""
    n = _header_frames(r)
    if n == t % 65536 or (t >= _U16_MAX and n in (_U16_MAX, 0)) or (tail and n == (t + 1) % 65536):
        return
    warnings.warn(f"{r.src}: header words 4-5 (first frame {r.header_u16(4)}, last frame {r.header_u16(5)}) "
                  f"declare {n} frames, POINT:FRAMES and the data hold {t}; the {t} frames are read",
                  stacklevel=3)


def _declared_frames(r: _Reader) -> int:
    """The frame count of POINT:FRAMES (16 bits, or a float count), else header words 4-5."""
    n_header = _header_frames(r)
    if r.get("POINT", "FRAMES") is None:
        return int(n_header)
    n = r.count("POINT", "FRAMES")
    return int(n_header) if n is None else n


#: frame rates (Hz) taken as real; outside, the field is damaged
_RATE_MIN, _RATE_MAX = 0.01, 1e6


def _rate(r: _Reader) -> float:
    """POINT:RATE, else header word 11; a value outside a plausible range falls back to the other
    source with a warning, or is refused when both are absurd."""
    header = r.header_float(11)
    sane = lambda x: x is not None and np.isfinite(x) and _RATE_MIN <= x <= _RATE_MAX  # noqa: E731
    param = r.scalar("POINT", "RATE") if r.get("POINT", "RATE") is not None else None
    if sane(param):
        if sane(header) and abs(header - param) > 1e-4 * param:  # type: ignore[operator]
            warnings.warn(f"{r.src}: POINT:RATE is {param:g} Hz, header word 11 {header:g} Hz; the take is "
                          f"read at POINT:RATE's {param:g} Hz", stacklevel=3)
        return float(param)  # type: ignore[arg-type]
    if sane(header):
        if param is not None and param != 0:
            warnings.warn(f"{r.src}: POINT:RATE is {param:g}, outside {_RATE_MIN:g}..{_RATE_MAX:g} Hz; "
                          f"using the header's {header:g} Hz", stacklevel=3)
        return float(header)
    got = param if param is not None else header
    raise FacebankError(f"{r.src}: POINT:RATE: {got:g} Hz (header word 11: {header:g}), expected a "
                        f"frame rate between {_RATE_MIN:g} and {_RATE_MAX:g} Hz")


def _layout(r: _Reader, rate: float, data_off: int, word: int) -> tuple[int, int]:
    """(K points, analog words per frame), from the parameters and the header; where they disagree,
    the reading whose frame size fits the data present (to within a block of padding) wins."""
    k_head, aw_head = r.header_u16(2), r.header_u16(3)
    k_param = r.count("POINT", "USED") if r.get("POINT", "USED") is not None else None
    ks = [k_param] if k_param is not None else []
    if k_head not in ks:
        ks.append(k_head)
    aws: list[int] = []
    a_used = r.count("ANALOG", "USED") if r.get("ANALOG", "USED") is not None else None
    a_rate = r.scalar("ANALOG", "RATE") if r.get("ANALOG", "RATE") is not None else None
    if a_used is not None:
        if a_used == 0:
            aws.append(0)
        elif a_rate is not None and np.isfinite(a_rate) and a_rate > 0:
            per_frame = a_rate / rate
            if abs(per_frame - round(per_frame)) < 1e-6 and round(per_frame) >= 1:
                aws.append(int(a_used * round(per_frame)))
    if aw_head not in aws:
        aws.append(aw_head)
    if len(ks) == 1 and len(aws) == 1:
        return ks[0], aws[0]
    avail = max(r.size - data_off, 0)
    n = _declared_frames(r)
    lf = r.get("POINT", "LONG_FRAMES")
    start, end = r.long_field("ACTUAL_START_FIELD"), r.long_field("ACTUAL_END_FIELD")
    if start is not None and end is not None and end >= start:
        n = max(n, end - start + 1)
    elif lf is not None:
        n = max(n, r.count("POINT", "LONG_FRAMES") or 0)
    # where the data really ends: trailing zero bytes within the last two blocks are padding
    with open(r.path, "rb") as fh:
        tail_at = max(data_off, r.size - 2 * _BLOCK)
        fh.seek(tail_at)
        nz = np.flatnonzero(np.frombuffer(fh.read(), np.uint8))
    data_end = (tail_at + int(nz[-1]) + 1 - data_off) if len(nz) else 0
    loose = [(k, aw) for k in ks for aw in aws
             if 0 <= avail - n * (4 * k + aw) * word < _BLOCK + (4 * k + aw) * word]
    fits = [c for c in loose if n * (4 * c[0] + c[1]) * word >= data_end] or loose
    what = (f"POINT:USED {k_param} vs header word 2 {k_head}" if len(ks) > 1 else
            f"header word 3 ({aw_head} analog words a frame) vs ANALOG:USED x ANALOG:RATE / POINT:RATE "
            f"({aws[0]})")
    if not fits:
        # as ezc3d does: the parameters win; the frame count check that follows refuses a file whose
        # data is then too short
        k, aw = ks[0], aws[0]
        warnings.warn(f"{r.src}: the file's counts disagree ({what}) and no reading fits the {avail} bytes "
                      f"of data for {n} frames; reading {k} points and {aw} analog words a frame",
                      stacklevel=3)
        return k, aw
    k, aw = fits[0]
    warnings.warn(f"{r.src}: the file's counts disagree ({what}); reading {k} points and {aw} analog "
                  f"words a frame, which fit the {avail} bytes of data", stacklevel=3)
    return k, aw


#: units spelt out; a writer that stores POINT:UNITS in 4 characters leaves the first four ("mete")
_UNIT_WORDS = {"millimeters": "mm", "millimetres": "mm", "centimeters": "cm", "centimetres": "cm",
               "decimeters": "dm", "decimetres": "dm", "meters": "m", "metres": "m", "inches": "in",
               "feet": "ft"}


def _units(r: _Reader, spelling: str) -> str:
    """POINT:UNITS as one of ``UNITS``: a unit symbol, a unit spelt out, or its first 4 or more letters
    (read as ezc3d and the ``c3d`` package keep them) with a warning."""
    if spelling in UNITS:
        return spelling
    low = spelling.lower()
    if low in UNITS or low in _UNIT_WORDS:
        return _UNIT_WORDS.get(low, low)
    cut = {u for word, u in _UNIT_WORDS.items() if len(low) >= 4 and word.startswith(low)}
    if len(cut) == 1:
        unit = cut.pop()
        warnings.warn(f"{r.src}: POINT:UNITS is {spelling!r}, read as {unit!r} (the start of a unit's name)",
                      stacklevel=3)
        return unit
    raise FacebankError(f"{r.src}: POINT:UNITS: unknown units {spelling!r}, expected one of {', '.join(UNITS)} "
                        "or a unit's name")


def read_c3d(path: str | os.PathLike, *, units: str | None = None) -> Take:
    """Read the 3D points of a C3D file.

    Parameters
    ----------
    path : path of a .c3d file (Intel, DEC or MIPS byte order; float or scaled-int16 data).
    units : str, optional
        Convert to these length units (else the file's POINT:UNITS, default "mm").

    Returns
    -------
    Take
        ``positions`` of shape (T, K, 3), float32, NaN where the residual is negative or a coordinate
        NaN; ``names`` from POINT:LABELS (+ LABELS2, ...); ``rate`` from POINT:RATE (or the header).

    Raises
    ------
    FacebankError
        Not a C3D file, a truncated or corrupt header, parameter section or data block, unknown units,
        or a frame count that cannot be determined; the message names the file and the field.
    """
    path = Path(path)
    r = _Reader(path)
    src = r.src

    scale_p = r.scalar("POINT", "SCALE")
    scale = float(scale_p) if scale_p is not None else r.header_float(7)
    if not np.isfinite(scale) or scale == 0:
        raise FacebankError(f"{src}: POINT:SCALE: {scale}, expected a finite non-zero number")
    is_float = scale < 0
    word = 4 if is_float else 2

    data_block = r.header_u16(9)
    if data_block == 0:
        ds = r.count("POINT", "DATA_START") if r.get("POINT", "DATA_START") is not None else None
        data_block = int(ds) if ds else 0
    if data_block < 2:
        raise FacebankError(f"{src}: header: data start block is {data_block}, expected >= 2")
    data_off = (data_block - 1) * _BLOCK
    if data_off > r.size:
        raise FacebankError(f"{src}: header: the data block starts at byte {data_off}, "
                            f"beyond the end of the file ({r.size} bytes, truncated?)")

    rate = _rate(r)
    k, analog_words = _layout(r, rate, data_off, word)
    if k == 0:
        raise FacebankError(f"{src}: POINT:USED: the file has no 3D points, expected at least 1 marker")

    unit_s = r.strings("POINT", "UNITS")
    file_units = _units(r, unit_s[0].strip() if unit_s and unit_s[0].strip() else "mm")

    names = _labels(r, k)
    frame_words = 4 * k + analog_words
    frame_bytes = frame_words * word

    def read_bytes(offset: int, count: int) -> bytes:
        with open(path, "rb") as fh:
            fh.seek(offset)
            return fh.read(count)

    t = _frame_count(r, data_off, frame_bytes, read_bytes)
    if t == 0:
        raise FacebankError(f"{src}: POINT:FRAMES: the file has no frames, expected at least 1")
    _check_header_frames(r, t, 0 < r.size - data_off - t * frame_bytes < frame_bytes)

    with open(path, "rb") as fh:
        fh.seek(data_off)
        if r.proc == _DEC and is_float:
            raw = np.fromfile(fh, "<u2", count=2 * t * frame_words)
        else:
            raw = np.fromfile(fh, (r.bo + ("f4" if is_float else "i2")), count=t * frame_words)
    expected = t * frame_words * (2 if (r.proc == _DEC and is_float) else 1)
    if raw.size != expected:  # the file changed under us, or a race with the size check
        raise FacebankError(f"{src}: data: expected {t} frames, the file ends early")
    if r.proc == _DEC and is_float:
        raw = _dec_to_ieee(raw)
    frames = raw.reshape(t, frame_words)
    empty = np.flatnonzero(~frames.any(axis=1))
    if len(empty):  # every word 0, residuals too: block padding where a frame should be, not a measurement
        warnings.warn(f"{src}: data: {len(empty)} of the {t} frames are all zero bytes (first: frame {empty[0] + 1}), "
                      "expected points or negative residuals: data missing before the padding?", stacklevel=2)
    block = frames[:, :4 * k].reshape(t, k, 4)
    if is_float:
        pos = block[:, :, :3].astype(np.float32)
        resid = block[:, :, 3]
        bad = resid < 0
    else:
        pos = block[:, :, :3].astype(np.float32) * np.float32(scale)
        bad = block[:, :, 3] < 0
    if bad.any():
        pos[bad] = np.nan
    if np.isinf(pos).any():
        f, m = (int(x[0]) for x in np.nonzero(np.isinf(pos).any(axis=2)))
        raise FacebankError(f"{src}: data: frame {f + 1}, point {names[m]!r} is infinite, expected a "
                            "finite coordinate or a negative residual")
    gone = np.nonzero(~np.isfinite(pos).all(axis=2).any(axis=0))[0]
    if len(gone):
        shown = ", ".join(repr(names[i]) for i in gone[:5]) + (", ..." if len(gone) > 5 else "")
        warnings.warn(f"{src}: {len(gone)} marker(s) have no valid sample in any of the {t} frames "
                      f"({shown}); kept as gaps", stacklevel=2)
    take = Take(names=names, positions=pos, rate=rate, units=file_units, source=src)
    return take.to_units(units) if units is not None else take


def write_c3d(path: str | os.PathLike, take: Take) -> Path:
    """Write ``take`` (3D positions) as a float C3D file through ezc3d; gaps get residual -1.

    Returns the path written.
    """
    import ezc3d

    path = Path(path)
    if take.dims != 3:
        raise FacebankError(f"{path}: C3D holds 3D points, the take has D = {take.dims}")
    if take.units not in ("mm", "cm", "m"):
        take = take.to_units("mm")
    pos = np.asarray(take.positions, dtype=np.float64)  # (T, K, 3)
    gap = ~np.isfinite(pos).all(axis=2)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(take.rate)]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(take.names)
    c["parameters"]["POINT"]["UNITS"]["value"] = [take.units]
    pts = np.ones((4, take.n_markers, take.n_frames))
    pts[:3] = pos.transpose(2, 1, 0)
    pts[:3][:, gap.T] = np.nan
    c["data"]["points"] = pts
    resid = np.zeros((1, take.n_markers, take.n_frames))
    resid[0][gap.T] = -1.0
    c["data"]["meta_points"] = {"residuals": resid,
                                "camera_masks": np.zeros((7, take.n_markers, take.n_frames), dtype=bool)}
    try:
        c.write(str(path))
    except Exception as exc:  # ezc3d raises RuntimeError/IOError with a bare message
        raise FacebankError(f"{path}: cannot write the C3D file ({exc})") from None
    return path
