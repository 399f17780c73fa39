"""The ``.fbrec`` file: a crash-safe recording of a live session, its writer and its reader.

The live server writes it (``Recorder``), every offline reader reads it (``read_recording``); the audio
sources that feed a recorder live (a WAV played alongside, a microphone) are in ``facebank.live.recording``.

A session records, on one clock (``time.perf_counter``, seconds from the recording's start): each
frame's markers as received (before filtering, the sender's units), the solved weights, the head pose
and the sender's own time stamp; and audio (a WAV fed alongside in real time, or a microphone through
``sounddevice`` when it is installed). ``read_recording(path).take`` is a facebank ``Take``, so every
offline command (``solve``, ``export``, ``replay``) accepts a session.

File layout (all integers little-endian)::

    header   b"FBREC\\0" u16 version (1)  u32 n  JSON (n bytes)  u32 crc32(JSON)
    chunk*   4-byte tag  u32 length  u32 crc32(tag + payload)  payload (length bytes)

Chunks are only appended, and the writer flushes and fsyncs at least every ``flush_interval`` seconds
(0.25 s by default; never more than 1 s), so a ``kill -9`` loses at most the frames of the last
interval. The reader skips a corrupt chunk (a CRC mismatch, a length that runs off the file, a body that
does not match its own counts) by scanning for the next good one, and reports what it lost
(``Recording.damage``, ``frames_lost`` and a warning); an incomplete last chunk (a torn tail) is ignored and
counted in ``torn_bytes``. A whole chunk gone leaves nothing to skip: jumps in the frame numbers that no
skipped chunk accounts for, and frames the ``ENDS`` chunk counts (``frames_recorded``) beyond those read,
are reported as frames lost too (``Recording.gaps``, a warning). Tags:

``FRMS``  F frames: u32 F, then int64 frame (F), float64 time (F, session clock), float64 sender time
          (F), float32 markers (F, K, D), float32 weights (F, N), float32 head (F, 16) row-major 4x4
          (NaN when there was none)
``AUDI``  float64 start (session clock), u32 rate, u16 channels, int16 samples (S, channels)
``META``  JSON: events (``{"neutral": [[x, y, z], ...]}`` when the neutral face was captured, ...)
``ENDS``  JSON: the closing statistics of a clean stop, and ``frames_recorded`` (the frames appended)

Numbers are stored float32 (markers, weights, head) and float64 (times).
"""

from __future__ import annotations

import json
import math
import os
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import FacebankError
from ..take import Take

__all__ = ["Recorder", "Recording", "read_recording", "read_wav", "write_wav", "MAGIC", "VERSION"]

MAGIC = b"FBREC\0"
VERSION = 1
_CHUNK = struct.Struct("<4sII")
#: frames a FRMS chunk holds at most (a chunk is also written when the flush interval is up)
BLOCK_FRAMES = 4096


@dataclass(frozen=True, eq=False)
class Recording:
    """A recorded session, as read back from a ``.fbrec`` file.

    Attributes
    ----------
    path : Path
    header : dict
        What the recorder declared: ``markers`` (K names), ``dims``, ``units``, ``names`` (N expression
        names), ``rate`` (nominal Hz), ``input``, ``started`` (ISO wall-clock time of session time 0).
    frames : ndarray of shape (T,), int64
        Frame numbers as the sender numbered them.
    times : ndarray of shape (T,), float64
        Session clock of each frame (seconds from the start of the recording), the clock of ``audio``.
    sender_times : ndarray of shape (T,), float64
        The time stamp each frame carried.
    markers : ndarray of shape (T, K, D), float32
        Markers as received, NaN where missing.
    weights : ndarray of shape (T, N), float32
        Solved weights, ``names`` order.
    head_pose : ndarray of shape (T, 4, 4), float64, or None when no frame had one
    audio : tuple (samples int16 (S, C), rate, start) or None
        ``start`` is the session time of the first sample.
    meta : list of dict
        META chunks in order (the neutral face, events).
    end : dict or None
        The closing statistics (None when the session did not stop cleanly).
    torn_bytes : int
        Bytes after the last good chunk that were ignored (0 for a clean file).
    damage : tuple of (offset, bytes, frames), one per skipped stretch
        Corrupt chunks skipped before the last good one: where, how many bytes, and how many frames they
        held (counted from the chunk's own header when it is legible, else estimated from its size).
    gaps : tuple of (index, frames), one per jump in the frame numbers that no skipped chunk accounts for
        The frame numbers skip ``frames`` numbers before ``frames[index]``: a whole frames chunk gone (its
        header and CRC with it, so nothing is left to skip), or frames the sender numbered that were
        never recorded.
    """

    path: Path
    header: dict
    frames: np.ndarray
    times: np.ndarray
    sender_times: np.ndarray
    markers: np.ndarray
    weights: np.ndarray
    head_pose: np.ndarray | None
    audio: tuple | None
    meta: list = field(default_factory=list)
    end: dict | None = None
    torn_bytes: int = 0
    damage: tuple = ()
    gaps: tuple = ()

    @property
    def frames_lost(self) -> int:
        """Frames in the corrupt chunks that were skipped and frame numbers skipped besides (``gaps``);
        0 for an undamaged file of consecutive frames."""
        return int(sum(d[2] for d in self.damage) + sum(g[1] for g in self.gaps))

    @property
    def names(self) -> tuple[str, ...]:
        """Expression names of ``weights``."""
        return tuple(self.header.get("names", ()))

    @property
    def marker_names(self) -> tuple[str, ...]:
        return tuple(self.header.get("markers", ()))

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    @property
    def neutral(self) -> np.ndarray | None:
        """Neutral marker positions (K, D) the live solve used, float64, or None."""
        for m in reversed(self.meta):
            if "neutral" in m:
                return np.asarray(m["neutral"], dtype=np.float64)
        return None

    @property
    def take(self) -> Take:
        """The session's markers as a ``Take`` (session clock, the sender's units)."""
        if self.n_frames == 0:
            raise FacebankError(f"{self.path}: the recording holds no frames")
        rate = float(self.header.get("rate") or 0)
        if not rate > 0:
            dt = np.diff(self.times)
            dt = dt[dt > 0]
            rate = 1.0 / float(np.median(dt)) if len(dt) else 60.0
        times = self.times
        if not np.isfinite(times).all() or (len(times) > 1 and not np.all(np.diff(times) > 0)):
            import warnings

            warnings.warn(f"{self.path}: the session clock is not finite and increasing; frame times are "
                          f"taken as frame / {rate:g} Hz", stacklevel=2)
            times = None
        return Take(names=self.marker_names, positions=self.markers, rate=rate,
                    units=str(self.header.get("units", "mm")), times=times, source=str(self.path))

    def neutral_take(self) -> Take | None:
        """The neutral face the live solve used, as a one-frame ``Take`` (for ``retarget(neutral=...)``)."""
        n = self.neutral
        if n is None or n.shape != self.markers.shape[1:]:
            return None
        n = n.copy()
        for k in np.nonzero(~np.isfinite(n).all(axis=1))[0]:  # not seen at capture: its first sample
            valid = np.nonzero(np.isfinite(self.markers[:, k]).all(axis=1))[0]
            if len(valid):
                n[k] = self.markers[valid[0], k]
        return Take(names=self.marker_names, positions=n[None].astype(np.float32), rate=self.take.rate,
                    units=str(self.header.get("units", "mm")), source=f"{self.path} (neutral)")


# ---------------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------------

def _chunk(tag: bytes, payload: bytes) -> bytes:
    return _CHUNK.pack(tag, len(payload), zlib.crc32(payload, zlib.crc32(tag))) + payload


class Recorder:
    """Appends frames and audio to a ``.fbrec`` file, flushing and fsyncing every ``flush_interval``.

    ``append_frame`` copies into a preallocated block and returns at once; a background thread writes
    the block as a chunk. Thread-safe. Use as a context manager, or call ``close``.

    Parameters
    ----------
    path : path of the file (created; an existing file is replaced)
    markers : sequence of K str
    dims : 2 or 3
    names : sequence of N str, the expression names of the weights
    units : str, units of the markers as received
    rate : float, nominal frame rate (Hz), 0 if unknown
    flush_interval : float, seconds (at most 1)
    extra : dict, more header fields (the input kind, the character file...)
    clock : callable returning seconds; the session clock is ``clock() - start``
    """

    def __init__(self, path: str | os.PathLike, *, markers: Sequence[str], dims: int, names: Sequence[str],
                 units: str = "mm", rate: float = 0.0, flush_interval: float = 0.25,
                 extra: dict | None = None, clock=time.perf_counter) -> None:
        if not 0 < flush_interval <= 1.0:
            raise FacebankError(f"recording: flush_interval must be in (0, 1] s, got {flush_interval}")
        self.path = Path(path)
        self.clock = clock
        self.start = clock()
        k, d, n = len(markers), int(dims), len(names)
        self._k, self._d, self._n = k, d, n
        header = {"format": "facebank session", "version": VERSION, "markers": list(markers), "dims": d,
                  "names": list(names), "units": units, "rate": float(rate),
                  "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "clock": "perf_counter, s from start",
                  **(extra or {})}
        js = json.dumps(header).encode()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "wb", buffering=0)
        except OSError as exc:
            raise FacebankError(f"{self.path}: cannot create the recording ({exc.strerror})") from None
        self._f.write(MAGIC + struct.pack("<HI", VERSION, len(js)) + js + struct.pack("<I", zlib.crc32(js)))
        os.fsync(self._f.fileno())
        self.flush_interval = float(flush_interval)
        self._lock = threading.Lock()
        self._wlock = threading.Lock()
        self._blocks = [self._new_block(), self._new_block()]
        self._cur = 0
        self._fill = 0
        self._pending: list[bytes] = []  # audio / meta chunks waiting for the writer
        self.frames_written = 0
        self.frames_appended = 0
        self.bytes_written = self._f.tell()
        self._closed = False
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._writer, name="facebank-recorder", daemon=True)
        self._thread.start()

    def _new_block(self) -> dict:
        b, k, d, n = BLOCK_FRAMES, self._k, self._d, self._n
        return {"frame": np.zeros(b, np.int64), "time": np.zeros(b), "sender": np.zeros(b),
                "markers": np.zeros((b, k, d), np.float32), "weights": np.zeros((b, n), np.float32),
                "head": np.zeros((b, 16), np.float32)}

    def now(self) -> float:
        """The session clock: seconds since the recording started."""
        return self.clock() - self.start

    def append_frame(self, frame: int, time: float, sender_time: float, markers: np.ndarray | None,
                     weights: np.ndarray, head: np.ndarray | None = None) -> None:
        """Record one frame. ``time`` on the session clock (``now()``); markers (K, D) as received."""
        with self._lock:
            if self._closed:
                return
            i = self._fill
            if i == BLOCK_FRAMES:
                self._swap_locked()
                i = 0
            blk = self._blocks[self._cur]
            blk["frame"][i] = frame
            blk["time"][i] = time
            blk["sender"][i] = sender_time
            if markers is not None and self._k:
                blk["markers"][i] = markers
            else:
                blk["markers"][i] = np.nan
            blk["weights"][i] = weights
            if head is None:
                blk["head"][i] = np.nan
            else:
                blk["head"][i] = np.asarray(head).reshape(16)
            self._fill = i + 1
            self.frames_appended += 1

    def append_audio(self, samples: np.ndarray, rate: int, start: float) -> None:
        """Record a block of audio: samples (S,) or (S, C) int16 or float in [-1, 1]; ``start`` is the
        session time of its first sample."""
        s = np.asarray(samples)
        if s.ndim == 1:
            s = s[:, None]
        if s.dtype.kind == "f":
            s = np.clip(np.round(s * 32767.0), -32768, 32767).astype(np.int16)
        s = np.ascontiguousarray(s, dtype="<i2")
        payload = struct.pack("<dIH", float(start), int(rate), s.shape[1]) + s.tobytes()
        with self._lock:
            if not self._closed:
                self._pending.append(_chunk(b"AUDI", payload))

    def append_meta(self, meta: dict) -> None:
        """Record an event (JSON-serialisable dict), e.g. ``{"neutral": [[x, y, z], ...]}``."""
        payload = json.dumps(meta, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)).encode()
        with self._lock:
            if not self._closed:
                self._pending.append(_chunk(b"META", payload))
        self._wake.set()

    def _swap_locked(self) -> bytes | None:
        """Take the filled block out as chunk bytes (caller holds the lock)."""
        n = self._fill
        if n == 0:
            return None
        blk = self._blocks[self._cur]
        payload = b"".join([struct.pack("<I", n), blk["frame"][:n].astype("<i8").tobytes(),
                            blk["time"][:n].astype("<f8").tobytes(), blk["sender"][:n].astype("<f8").tobytes(),
                            blk["markers"][:n].astype("<f4").tobytes(), blk["weights"][:n].astype("<f4").tobytes(),
                            blk["head"][:n].astype("<f4").tobytes()])
        self._pending.append(_chunk(b"FRMS", payload))
        self._cur ^= 1
        self._fill = 0
        return None

    def flush(self) -> None:
        """Write everything recorded so far, flush and fsync."""
        with self._wlock:  # one writer at a time keeps the chunks in order
            with self._lock:
                nframes = self._fill
                self._swap_locked()
                chunks, self._pending = self._pending, []
            if not chunks:
                return
            data = b"".join(chunks)
            try:
                self._f.write(data)
                os.fsync(self._f.fileno())
            except (OSError, ValueError):
                return
            self.bytes_written += len(data)
            self.frames_written += nframes

    def _writer(self) -> None:
        while not self._closed:
            self._wake.wait(self.flush_interval)
            self._wake.clear()
            if self._closed:
                break
            self.flush()

    def close(self, stats: dict | None = None) -> Path:
        """Write the rest and an ``ENDS`` chunk with ``stats``; returns the path."""
        if self._closed:
            return self.path
        self._closed = True
        self._wake.set()
        self._thread.join(5.0)
        with self._wlock:
            with self._lock:
                self._swap_locked()
                # the frame count lets a reader tell a frames chunk gone from a session that ended
                ends = {**(stats or {}), _RECORDED: self.frames_appended}
                self._pending.append(_chunk(b"ENDS", json.dumps(ends, default=str).encode()))
                chunks, self._pending = self._pending, []
            self._f.write(b"".join(chunks))
            os.fsync(self._f.fileno())
            self.bytes_written = self._f.tell()
        self.frames_written = self.frames_appended
        self._f.close()
        return self.path

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------------
# audio sources
# ---------------------------------------------------------------------------------------------------

def read_wav(path: str | os.PathLike) -> tuple[np.ndarray, int]:
    """A PCM WAV as (samples int16 (S, C), rate)."""
    import wave

    path = Path(path)
    try:
        with wave.open(str(path), "rb") as w:
            rate, ch, width, n = w.getframerate(), w.getnchannels(), w.getsampwidth(), w.getnframes()
            raw = w.readframes(n)
    except (OSError, EOFError, wave.Error) as exc:
        raise FacebankError(f"{path}: not a readable PCM WAV file ({exc})") from None
    if width == 2:
        s = np.frombuffer(raw, "<i2")
    elif width == 1:
        s = ((np.frombuffer(raw, np.uint8).astype(np.int16) - 128) << 8).astype(np.int16)
    elif width == 3:
        b = np.frombuffer(raw, np.uint8).reshape(-1, 3)
        s = (b[:, 2].astype(np.int8).astype(np.int16) << 8 | b[:, 1]).astype(np.int16)
    elif width == 4:
        s = (np.frombuffer(raw, "<i4") >> 16).astype(np.int16)
    else:
        raise FacebankError(f"{path}: {8 * width}-bit WAV is not supported (8/16/24/32-bit PCM)")
    return s.reshape(-1, ch).copy(), rate


def write_wav(path: str | os.PathLike, samples: np.ndarray, rate: int) -> Path:
    """Write int16 samples (S,) or (S, C) as a PCM WAV; returns the path."""
    import wave

    path = Path(path)
    s = np.asarray(samples, dtype="<i2")
    if s.ndim == 1:
        s = s[:, None]
    with wave.open(str(path), "wb") as w:
        w.setnchannels(s.shape[1])
        w.setsampwidth(2)
        w.setframerate(int(rate))
        w.writeframes(np.ascontiguousarray(s).tobytes())
    return path


# ---------------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------------

_TAGS = (b"FRMS", b"AUDI", b"META", b"ENDS")
#: the ENDS key holding the number of frames the recorder appended (not part of ``Recording.end``)
_RECORDED = "frames_recorded"


def _header(path: Path, js: bytes) -> dict:
    """The header JSON, with the fields the reader relies on checked."""
    try:
        header = json.loads(js)
    except (ValueError, RecursionError):
        raise FacebankError(f"{path}: header: not valid JSON, expected the recorder's header object") from None
    if not isinstance(header, dict):
        raise FacebankError(f"{path}: header: a JSON {type(header).__name__}, expected an object")
    for key in ("markers", "names"):
        v = header.get(key)
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise FacebankError(f"{path}: header.{key}: expected a list of names, got {v!r:.60}")
    dims = header.get("dims")
    if isinstance(dims, bool) or dims not in (2, 3):
        raise FacebankError(f"{path}: header.dims: expected 2 or 3, got {dims!r:.40}")
    rate = header.get("rate", 0.0)
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not (math.isfinite(rate) and rate >= 0):
        raise FacebankError(f"{path}: header.rate: expected a frame rate >= 0 (0 = unknown), got {rate!r:.40}")
    if not isinstance(header.get("units", "mm"), str):
        raise FacebankError(f"{path}: header.units: expected a string, got {header.get('units')!r:.40}")
    return header


def _good_chunk(data: bytes, pos: int) -> int | None:
    """End of the chunk at ``pos`` when it is whole and its CRC matches, else None."""
    if pos + _CHUNK.size > len(data):
        return None
    tag, length, crc = _CHUNK.unpack_from(data, pos)
    body = pos + _CHUNK.size
    if body + length > len(data):
        return None
    if zlib.crc32(data[body:body + length], zlib.crc32(tag)) != crc:
        return None
    return body + length


def _next_good(data: bytes, pos: int) -> int | None:
    """Offset of the next whole, CRC-checked chunk with a known tag after ``pos``, or None."""
    while True:
        hits = [i for i in (data.find(t, pos) for t in _TAGS) if i >= 0]
        if not hits:
            return None
        i = min(hits)
        if _good_chunk(data, i) is not None:
            return i
        pos = i + 1


def read_recording(path: str | os.PathLike) -> Recording:
    """Read a ``.fbrec`` session.

    A corrupt chunk is skipped up to the next good one, with a warning naming the byte offset and the
    frames lost (``Recording.damage``); a torn tail (a crash while writing) is ignored and reported in
    ``Recording.torn_bytes``. Raises FacebankError when the header itself is unreadable."""
    import warnings

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FacebankError(f"{path}: cannot read ({exc.strerror})") from None
    if not data.startswith(MAGIC):
        raise FacebankError(f"{path}: not a facebank session (expected the FBREC header)")
    pos = len(MAGIC)
    if len(data) < pos + 6:
        raise FacebankError(f"{path}: the header is truncated")
    version, hlen = struct.unpack_from("<HI", data, pos)
    pos += 6
    if version != VERSION:
        raise FacebankError(f"{path}: session format version {version}, this facebank reads {VERSION}")
    if len(data) < pos + hlen + 4:
        raise FacebankError(f"{path}: the header is truncated (declares {hlen} bytes of JSON, the file has "
                            f"{len(data)} bytes)")
    js = data[pos:pos + hlen]
    (crc,) = struct.unpack_from("<I", data, pos + hlen)
    if zlib.crc32(js) != crc:
        raise FacebankError(f"{path}: the header is corrupt (CRC mismatch)")
    header = _header(path, js)
    pos += hlen + 4
    k, d, n = len(header["markers"]), int(header["dims"]), len(header["names"])
    frame_bytes = 8 + 8 + 8 + 4 * k * d + 4 * n + 64
    blocks, audio, meta, end = [], [], [], None
    damage: list[tuple[int, int, int]] = []
    skipped_before: list[int] = []  # per block, the frames of the damaged chunks skipped since the last block
    bad_audio = 0

    def lost_frames(at: int, upto: int) -> int:
        # the damaged chunk's own header, when it still reads as a frames chunk of a consistent size
        if at + _CHUNK.size + 4 <= len(data) and data[at:at + 4] == b"FRMS":
            _, length, _ = _CHUNK.unpack_from(data, at)
            (f,) = struct.unpack_from("<I", data, at + _CHUNK.size)
            if length == 4 + f * frame_bytes and at + _CHUNK.size + length <= upto:
                return int(f)
        return max(0, (upto - at - _CHUNK.size - 4) // frame_bytes)

    while pos + _CHUNK.size <= len(data):
        stop = _good_chunk(data, pos)
        if stop is None:
            nxt = _next_good(data, pos + 1)
            if nxt is None:
                break  # a torn tail
            damage.append((pos, nxt - pos, lost_frames(pos, nxt)))
            pos = nxt
            continue
        tag, length, _ = _CHUNK.unpack_from(data, pos)
        payload = data[pos + _CHUNK.size:stop]
        if tag == b"FRMS":
            chunk = _frames_chunk(payload, k, d, n)
            if chunk is None:
                damage.append((pos, stop - pos, lost_frames(pos, stop)))
            else:
                skipped_before.append(sum(x[2] for x in damage) - sum(skipped_before))
                blocks.append(chunk)
        elif tag == b"AUDI":
            block = _audio_chunk(payload)
            if block is None:
                bad_audio += 1
            else:
                audio.append(block)
        elif tag in (b"META", b"ENDS"):
            try:
                obj = json.loads(payload)
            except (ValueError, RecursionError):
                obj = None
            if not isinstance(obj, dict):
                damage.append((pos, stop - pos, 0))
            elif tag == b"META":
                meta.append(obj)
            else:
                end = obj
        pos = stop
    torn = len(data) - pos
    if damage:
        lost = sum(x[2] for x in damage)
        warnings.warn(f"{path}: {len(damage)} corrupt chunk(s) skipped (first at byte {damage[0][0]}, "
                      f"{sum(x[1] for x in damage)} bytes in all): {lost} frame(s) lost; the frames after "
                      "them are read", stacklevel=2)
    if bad_audio:
        warnings.warn(f"{path}: {bad_audio} audio chunk(s) with an impossible start, rate or size skipped",
                      stacklevel=2)
    cat = (lambda key, shape, dt: np.concatenate([b[key] for b in blocks]) if blocks
           else np.zeros((0,) + shape, dt))
    frames = cat("frame", (), np.int64)
    gaps = _gaps(frames, [len(b["frame"]) for b in blocks], skipped_before)
    if gaps:
        first = gaps[0][0]
        warnings.warn(f"{path}: the frame numbers skip {sum(g[1] for g in gaps)} frame(s) in {len(gaps)} place(s) "
                      f"that no damaged chunk accounts for (first: frame {frames[first]} after frame "
                      f"{frames[first - 1]}): frames lost (a frames chunk missing, or frames the sender numbered "
                      "that were not recorded)", stacklevel=2)
    recorded = end.pop(_RECORDED, None) if end is not None else None
    accounted = len(frames) + sum(x[2] for x in damage) + sum(g[1] for g in gaps)
    if isinstance(recorded, int) and not isinstance(recorded, bool) and recorded > accounted:
        warnings.warn(f"{path}: the closing chunk counts {recorded} frames recorded, the file holds {len(frames)}"
                      f"{f' and reports {accounted - len(frames)} lost' if accounted > len(frames) else ''}: "
                      f"{recorded - accounted} more frame(s) lost (a frames chunk missing)", stacklevel=2)
        gaps += ((len(frames), recorded - accounted),)
    times = cat("time", (), np.float64)
    head = cat("head", (16,), np.float32).astype(np.float64).reshape(-1, 4, 4)
    has_head = np.isfinite(head).all(axis=(1, 2))
    if has_head.any():
        head[~has_head] = np.eye(4)
    else:
        head = None
    span = float(np.nanmax(times)) if len(times) and np.isfinite(times).any() else None
    return Recording(path=path, header=header, frames=frames, times=times,
                     sender_times=cat("sender", (), np.float64), markers=cat("markers", (k, d), np.float32),
                     weights=cat("weights", (n,), np.float32), head_pose=head, audio=_join_audio(audio, span),
                     meta=meta, end=end, torn_bytes=torn, damage=tuple(damage), gaps=gaps)


def _gaps(frames: np.ndarray, sizes: list[int], skipped: list[int]) -> tuple:
    """Jumps in the frame numbers (index, numbers skipped), less what the damaged chunks skipped just before
    each block held. A number that goes back (a sender that restarted) is no gap."""
    jump = np.diff(frames) - 1
    out = []
    starts = set(np.cumsum(sizes)[:-1].tolist()) if sizes else set()
    budget = dict(zip(np.cumsum([0] + sizes[:-1]).tolist(), skipped))
    for i in np.nonzero(jump > 0)[0]:
        at = int(i) + 1
        missing = int(jump[i]) - (budget.get(at, 0) if at in starts else 0)
        if missing > 0:
            out.append((at, missing))
    return tuple(out)


def _frames_chunk(p: bytes, k: int, d: int, n: int) -> dict | None:
    """A FRMS payload as arrays, or None when its size does not match its own frame count."""
    if len(p) < 4:
        return None
    (f,) = struct.unpack_from("<I", p, 0)
    if len(p) != 4 + f * (8 + 8 + 8 + 4 * k * d + 4 * n + 64):
        return None
    pos = 4
    out = {}
    for key, dt, shape in (("frame", "<i8", (f,)), ("time", "<f8", (f,)), ("sender", "<f8", (f,)),
                           ("markers", "<f4", (f, k, d)), ("weights", "<f4", (f, n)), ("head", "<f4", (f, 16))):
        count = int(np.prod(shape))
        out[key] = np.frombuffer(p, dt, count=count, offset=pos).reshape(shape)
        pos += count * np.dtype(dt).itemsize
    return out


#: an audio block starting further than this from the session's start (seconds) is damage
_AUDIO_SPAN = 7 * 24 * 3600.0


def _audio_chunk(p: bytes) -> tuple | None:
    """An AUDI payload as (start, rate, samples (S, C)), or None when a field is impossible."""
    if len(p) < 14:
        return None
    start, rate, ch = struct.unpack_from("<dIH", p, 0)
    if not (math.isfinite(start) and abs(start) <= _AUDIO_SPAN and 1 <= rate <= 1_000_000 and 1 <= ch <= 256):
        return None
    if (len(p) - 14) % (2 * ch):
        return None
    return start, rate, np.frombuffer(p, "<i2", offset=14).reshape(-1, ch)


def _join_audio(blocks: list, duration: float | None = None) -> tuple | None:
    """Audio blocks placed on the session clock: (samples (S, C) int16, rate, start).

    Blocks of another rate or channel count than the first, or starting more than a minute outside the
    frames' span (``duration`` s), are left out; gaps between blocks are silence, up to 10 minutes of
    it in all, so a damaged start can never ask for more memory than the audio present justifies."""
    if not blocks:
        return None
    blocks.sort(key=lambda b: b[0])
    if duration is not None:
        inside = [b for b in blocks if -60.0 <= b[0] <= duration + 60.0]
        blocks = inside or blocks[:1]
    start, rate, first = blocks[0]
    ch = first.shape[1]
    blocks = [b for b in blocks if b[1] == rate and b[2].shape[1] == ch]
    budget = sum(len(x) for _, _, x in blocks) + 600 * rate
    kept = []
    for b in blocks:
        if int(round((b[0] - start) * rate)) + len(b[2]) > budget:
            break
        kept.append(b)
    end = max(int(round((s - start) * rate)) + len(x) for s, _, x in kept)
    out = np.zeros((end, ch), np.int16)
    for s, _, x in kept:
        i = int(round((s - start) * rate))
        out[i:i + len(x)] = x
    return out, rate, start
