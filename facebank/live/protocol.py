"""Input packets of the live server: UDP datagrams -> marker frames or ARKit weight frames.

Three inputs, one decoder class each, all defensive: a datagram that is oversized, malformed (bad OSC,
wrong argument count or types, bad lengths), foreign (another address or protocol), a duplicate, late
or out of the stream's window is dropped and counted in ``decoder.drops`` (a ``collections.Counter``
keyed by ``DROP_REASONS``); nothing raises.

Ordering (``_Order``): a frame is taken when it comes after the last one taken, in number and in time,
within a window: at most ``WINDOW_SECONDS`` further on the sender's clock than the server's clock moved
since (a sender that paused goes on at once), and at most ``WINDOW_FRAMES`` + ``MAX_RATE`` x that time
further in number. A frame behind the last one by less than the window is late ("out_of_order"); one
outside the window ("far_ahead", "far_behind") may be a lone bad packet or the start of a new timeline
(a sender restarted, its clock jumped): after ``RESYNC`` consecutive frames outside the window that agree
with each other (each within the window of the one before), the stream follows them (``resyncs``
counts it; the server resets its filter). So one packet far ahead costs no valid frame, a restart or a
clock jump costs ``RESYNC - 1``.

facebank OSC (``--input facebank``, the default)
    ``/facebank/frame  i frame, f|d time, then x y z per marker in map order`` (x y in 2D mode; the
    coordinates all ``f`` or all ``d``), optionally followed by 9 more: the performer's head rotation
    (3 x 3, row-major, head frame -> the markers' frame) when the sender removed the head's motion from
    the markers itself (``facebank track``); NaN there = no head this frame. Or per marker ``/facebank/marker s name, x y z`` messages
    closed by ``/facebank/commit i frame, f|d time``: markers not sent before the commit are missing.
    NaN (or inf) = missing marker. Time is in seconds on the sender's clock and must increase.
    OSC bundles are unpacked (nested up to 4 deep). ``/facebank/neutral`` (no arguments) asks the
    server to take the next complete frame as the neutral face.
Live Link Face (``--input livelink``, UDP port 11111)
    Epic's app packet, big-endian: u8 version (6), i32 length + device id, i32 length + subject
    name, i32 frame, f32 sub-frame, i32 fps numerator, i32 fps denominator, u8 count (61), count f32:
    the 52 ARKit weights in Apple's order (``facebank.names.arkit_names``) then head yaw, pitch, roll and
    each eye's yaw, pitch, roll (radians).
Face Cap (``--input facecap``, OSC)
    Bannaflak's live mode: ``/W i index, f value`` (52 blendshapes, Face Cap's own order
    ``FACECAP_NAMES``), ``/HT f x y z`` head position, ``/HR f x y z`` head rotation (Euler degrees),
    ``/HRQ f x y z w`` (quaternion), ``/ELR``/``/ERR f x y`` eye rotations. A frame is closed by the end
    of an OSC bundle holding several messages, by the 52nd distinct weight, or by a weight index
    repeating; its time is the server's receive time (Face Cap sends none), so its frames are taken in the
    order they arrive.

Decoded coordinates are float64 (marker positions in the sender's units); weights are float64 in [0, 1]
as sent (clipped by the server to the bank's bounds).
"""

from __future__ import annotations

import collections
import math
import struct
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..names import arkit_names

__all__ = ["MarkerFrame", "WeightFrame", "Control", "FacebankDecoder", "LiveLinkDecoder", "FaceCapDecoder",
           "make_decoder", "DROP_REASONS", "FACECAP_NAMES", "MAX_PACKET", "encode_osc", "encode_frame",
           "encode_livelink", "livelink_header", "livelink_angles", "osc_messages"]

#: why a packet was dropped (keys of ``decoder.drops``)
DROP_REASONS = ("oversized", "malformed", "foreign", "duplicate", "out_of_order", "far_ahead", "far_behind",
                "unknown_marker")
#: default largest datagram accepted, bytes (a 68-marker 3D frame is about 1.1 kB)
MAX_PACKET = 16384
#: the ordering window (see the module docstring): seconds on the sender's clock beyond the server's,
#: frames beyond MAX_RATE x the time moved (late UDP packets are late by milliseconds)
WINDOW_SECONDS = 0.5
WINDOW_FRAMES = 64
MAX_RATE = 1000.0
#: consecutive frames outside the window, agreeing with each other, that make the stream follow them
RESYNC = 3
#: candidate timelines followed at once (a flood of stray packets cannot push a restart's frames out)
_TRACKS = 4
#: the largest coordinate taken as a position; beyond it a value is treated as missing
_HUGE = 1e7

#: Face Cap's blendshape order (its ``/W`` indices), in the ARKit spelling
FACECAP_NAMES = (
    "browInnerUp", "browDownLeft", "browDownRight", "browOuterUpLeft", "browOuterUpRight",
    "eyeLookUpLeft", "eyeLookUpRight", "eyeLookDownLeft", "eyeLookDownRight", "eyeLookInLeft",
    "eyeLookInRight", "eyeLookOutLeft", "eyeLookOutRight", "eyeBlinkLeft", "eyeBlinkRight",
    "eyeSquintLeft", "eyeSquintRight", "eyeWideLeft", "eyeWideRight", "cheekPuff", "cheekSquintLeft",
    "cheekSquintRight", "noseSneerLeft", "noseSneerRight", "jawOpen", "jawForward", "jawLeft",
    "jawRight", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight", "mouthRollUpper",
    "mouthRollLower", "mouthShrugUpper", "mouthShrugLower", "mouthClose", "mouthSmileLeft",
    "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight",
    "mouthUpperUpLeft", "mouthUpperUpRight", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthPressLeft", "mouthPressRight", "mouthStretchLeft", "mouthStretchRight", "tongueOut",
)
assert len(FACECAP_NAMES) == 52 and set(FACECAP_NAMES) == set(arkit_names())


@dataclass(frozen=True, eq=False)
class MarkerFrame:
    """One frame of tracked markers.

    Attributes
    ----------
    frame : int
    time : float, seconds on the sender's clock
    positions : ndarray of shape (K, D), float64; NaN where missing (sender's units)
    head : ndarray of shape (3, 3), float64, or None
        The head rotation the sender removed from the markers (a proper rotation), when it sent one.
    """

    frame: int
    time: float
    positions: np.ndarray
    head: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class WeightFrame:
    """One frame of a phone app: 52 ARKit weights (Apple's order) and the head pose.

    Attributes
    ----------
    frame : int
    time : float, seconds
    weights : ndarray of shape (52,), float64, in ``arkit_names()`` order
    head : ndarray of shape (4, 4), float64, or None
        Head rotation (and translation where the app sends it) as a homogeneous transform.
    """

    frame: int
    time: float
    weights: np.ndarray
    head: np.ndarray | None


@dataclass(frozen=True)
class Control:
    """A control message for the server (``/facebank/neutral``)."""

    name: str


# ---------------------------------------------------------------------------------------------------
# OSC, minimal and strict
# ---------------------------------------------------------------------------------------------------

class _Bad(Exception):
    """A malformed packet (internal: turned into a count)."""


def _string(data, pos: int, end: int) -> tuple[bytes, int]:
    """An OSC string at ``pos``: (bytes without NUL, position after its padding)."""
    nul = data.find(b"\0", pos, end)
    if nul < 0:
        raise _Bad
    nxt = (nul + 4) & ~3
    if nxt > end:
        raise _Bad
    return bytes(data[pos:nul]), nxt


_IF = struct.Struct(">if")
#: a bundle element holding one ``/W i f`` message: size 16, address, type tags, index, value
_W_ELEMENT = np.dtype([("head", "u1", 12), ("i", ">i4"), ("v", ">f4")])
_W_HEAD = np.frombuffer(b"\0\0\0\x10/W\0\0,if\0", np.uint8)
_ARG = {ord("i"): (">i", 4), ord("f"): (">f", 4), ord("d"): (">d", 8), ord("h"): (">q", 8)}


def osc_messages(data, start: int = 0, end: int | None = None, depth: int = 0):
    """Yield ``(address, tags, args_offset, end, bundle_id)`` for each message of an OSC packet.

    ``bundle_id`` numbers the innermost bundle a message came from (0 for a bare message), so a
    decoder can close a frame at a bundle's end. Raises ``_Bad`` on malformed input.
    """
    end = len(data) if end is None else end
    if end - start < 4 or (end - start) % 4:
        raise _Bad
    if data[start:start + 8] != b"#bundle\0":
        yield _message(data, start, end) + (0,)
        return
    if depth >= 4 or end - start < 16:
        raise _Bad
    pos = start + 16
    bid = start + 1
    while pos < end:
        if pos + 4 > end:
            raise _Bad
        (size,) = struct.unpack_from(">i", data, pos)
        pos += 4
        if size <= 0 or size % 4 or pos + size > end:
            raise _Bad
        if data[pos] == 0x2F:  # a message, parsed here: a bundle of many small messages is Face Cap's frame
            yield _message(data, pos, pos + size) + (bid,)
        else:
            for m in osc_messages(data, pos, pos + size, depth + 1):
                yield m if m[4] else m[:4] + (bid,)
        pos += size


def _message(data, start: int, end: int) -> tuple:
    """One OSC message at ``start`` (length a multiple of 4): (address, tags, args_offset, end)."""
    if data[start] != 0x2F:
        raise _Bad
    nul = data.find(b"\0", start, end)  # the two strings inline (``_string``): this runs per message
    pos = (nul + 4) & ~3
    if nul < 0 or pos > end:
        raise _Bad
    addr = bytes(data[start:nul])
    if pos >= end:
        return addr, b"", pos, end  # no type tag string: no arguments (old OSC)
    nul = data.find(b"\0", pos, end)
    nxt = (nul + 4) & ~3
    if nul < 0 or nxt > end or data[pos] != 0x2C:  # ","
        raise _Bad
    return addr, bytes(data[pos + 1:nul]), nxt, end


def _args(data, tags: bytes, pos: int, end: int) -> list:
    """Decode the arguments of one message (i f d h s; T F N I carry no data)."""
    out = []
    for c in tags:
        spec = _ARG.get(c)
        if spec is not None:
            if pos + spec[1] > end:
                raise _Bad
            out.append(struct.unpack_from(spec[0], data, pos)[0])
            pos += spec[1]
        elif c == ord("s"):
            s, pos = _string(data, pos, end)
            try:
                out.append(s.decode("utf-8"))
            except UnicodeDecodeError:
                raise _Bad from None
        elif c in b"TFNI":
            out.append({ord("T"): True, ord("F"): False}.get(c))
        else:
            raise _Bad
    if pos != end:
        raise _Bad
    return out


def _pad(b: bytes) -> bytes:
    return b + b"\0" * (4 - len(b) % 4)


def encode_osc(address: str, tags: str, *args) -> bytes:
    """One OSC message (tags: i f d h s). For senders, tests and benchmarks."""
    fmt = {"i": ">i", "f": ">f", "d": ">d", "h": ">q"}
    body = [_pad(address.encode()), _pad(("," + tags).encode())]
    for t, a in zip(tags, args, strict=True):
        body.append(_pad(str(a).encode()) if t == "s" else struct.pack(fmt[t], a))
    return b"".join(body)


def encode_frame(frame: int, time: float, positions, *, double: bool = False, head=None) -> bytes:
    """A ``/facebank/frame`` packet: frame, time (``d`` when ``double``, else ``f``), K x D floats, and
    the 9 floats of a head rotation (3, 3) when ``head`` is given."""
    p = np.asarray(positions, dtype=">f4").ravel()
    if head is not None:
        p = np.concatenate([p, np.asarray(head, dtype=np.float64).ravel()]).astype(">f4")
    head = _pad(b"/facebank/frame") + _pad(b",i" + (b"d" if double else b"f") + b"f" * len(p))
    return head + struct.pack(">i", int(frame)) + struct.pack(">d" if double else ">f", time) + p.tobytes()


def encode_livelink(frame: int, values, *, subframe: float = 0.0, fps: int = 60, device: str = "facebank-test",
                    subject: str = "iPhone", version: int = 6) -> bytes:
    """A Live Link Face packet holding 61 values (52 weights, head and eye yaw/pitch/roll)."""
    v = np.asarray(values, dtype=">f4").ravel()
    return (livelink_header(device=device, subject=subject, version=version)
            + struct.pack(">ifiiB", frame, subframe, fps, 1, len(v)) + v.tobytes())


# ---------------------------------------------------------------------------------------------------
# decoders
# ---------------------------------------------------------------------------------------------------

class _Order:
    """The ordering of one input's frames (see the module docstring): ``accept(frame, time, now, drops)``
    with ``now`` the receive time (server clock, s); a frame dropped is counted in ``drops`` by reason."""

    def __init__(self) -> None:
        self.frames = 0       # frames taken
        self.resyncs = 0      # new timelines followed (a restart, a clock jump, a long silence)
        self.reset()

    def reset(self) -> None:
        self.last: tuple[int, float, float] | None = None  # (frame, sender time, server time) taken last
        self._tracks: list[list] = []                        # [frame, time, now, count] outside the window

    @staticmethod
    def _follows(prev, frame: int, time: float, now: float) -> bool:
        """Whether (frame, time) comes after ``prev`` = (frame, time, now), within the window."""
        f0, t0, n0 = prev[0], prev[1], prev[2]
        dt = time - t0
        return (f0 < frame and 0.0 < dt <= WINDOW_SECONDS + max(0.0, now - n0)
                and frame - f0 <= WINDOW_FRAMES + MAX_RATE * dt)

    def accept(self, frame: int, time: float, now: float, drops: collections.Counter) -> bool:
        last = self.last
        if last is None or self._follows(last, frame, time, now):
            return self.take(frame, time, now)
        f0, t0 = last[0], last[1]
        if frame == f0:
            reason = "duplicate"
        elif abs(frame - f0) <= WINDOW_FRAMES and abs(time - t0) <= WINDOW_SECONDS:
            reason = "out_of_order"  # late, or newer in number and older in time
        else:
            reason = "far_behind" if frame < f0 or time <= t0 else "far_ahead"
        for tr in self._tracks:
            if self._follows(tr, frame, time, now):
                tr[:] = frame, time, now, tr[3] + 1
                if tr[3] >= RESYNC:
                    self.resyncs += 1
                    return self.take(frame, time, now)
                break
        else:
            if len(self._tracks) >= _TRACKS:
                self._tracks.pop(0)
            self._tracks.append([frame, time, now, 1])
        drops[reason] += 1
        return False

    def take(self, frame: int, time: float, now: float) -> bool:
        """Take a frame without the order check (an input whose frames are ordered as received)."""
        self.last = (frame, time, now)
        self._tracks.clear()  # consecutive: a frame taken ends every candidate timeline
        self.frames += 1
        return True


class _Decoder:
    """Counting and ordering shared by the decoders."""

    def __init__(self, max_packet: int = MAX_PACKET) -> None:
        self.max_packet = int(max_packet)
        self.drops: collections.Counter = collections.Counter({r: 0 for r in DROP_REASONS})
        self.packets = 0      # datagrams seen
        self._order = _Order()
        self._now = 0.0       # the receive time of the datagram being decoded
        #: what was wrong with the first malformed datagram, for the one warning the server gives
        self.first_malformed: str | None = None

    @property
    def frames(self) -> int:
        """Frames emitted."""
        return self._order.frames

    @property
    def resyncs(self) -> int:
        """New timelines followed: a sender restarted, its clock jumped (see the module docstring)."""
        return self._order.resyncs

    def reset_order(self) -> None:
        """Forget the last frame (a new sender may start from frame 0)."""
        self._order.reset()

    def _accept(self, frame: int, time: float) -> bool:
        """Order check: a frame must come after the last one, in number and in time, within the window."""
        return self._order.accept(frame, time, self._now, self.drops)

    @property
    def dropped(self) -> int:
        return sum(self.drops.values())

    def decode(self, data, now: float) -> list:
        """Decode one datagram (bytes-like) received at ``now`` (seconds, server clock): a list of
        ``MarkerFrame`` / ``WeightFrame`` / ``Control``, usually of length 0 or 1. Never raises."""
        self.packets += 1
        self._now = now
        if len(data) > self.max_packet:
            self.drops["oversized"] += 1
            return []
        try:
            return self._decode(data, now)
        except _Bad as exc:
            self.drops["malformed"] += 1
            why = str(exc)
        except (struct.error, ValueError, IndexError, OverflowError):
            self.drops["malformed"] += 1
            why = ""
        if self.first_malformed is None:
            self.first_malformed = why or "not valid OSC or the protocol's layout"
        return []

    def _decode(self, data, now: float) -> list:  # pragma: no cover - overridden
        raise NotImplementedError


class FacebankDecoder(_Decoder):
    """``/facebank/frame`` and ``/facebank/marker`` + ``/facebank/commit`` packets for K markers.

    Parameters
    ----------
    marker_names : sequence of K str
        The map's markers, in the order ``/facebank/frame`` carries them.
    dims : 2 or 3
    max_packet : int, bytes
    """

    def __init__(self, marker_names: Sequence[str], dims: int = 3, *, max_packet: int = MAX_PACKET) -> None:
        super().__init__(max_packet)
        self.names = tuple(marker_names)
        self.dims = int(dims)
        k = len(self.names)
        self._index = {n.encode(): i for i, n in enumerate(self.names)}
        self._pending = np.full((k, self.dims), np.nan)
        self._pending_n = 0
        n = k * self.dims
        # the fast path compares the whole type-tag string at once; a frame may end with 9 more: a rotation
        self._frame_tags = {}
        for extra in (0, 9):
            for tt, ts in ((b"f", 4), (b"d", 8)):
                for ct, cd, cs in ((b"f", ">f4", 4), (b"d", ">f8", 8)):
                    self._frame_tags[b"i" + tt + ct * (n + extra)] = (cd, ts, cs, extra)
        self._n = n

    def _frame_problem(self, tags: bytes) -> str:
        """Why a ``/facebank/frame`` type-tag string does not fit: the count against K x D (+ 9)."""
        k, d = len(self.names), self.dims
        n = len(tags) - 2
        if tags[:1] != b"i" or len(tags) < 2 or tags[1:2] not in (b"f", b"d") or any(c not in b"fd" for c in tags[2:]):
            return f"/facebank/frame: type tags {tags.decode('ascii', 'replace')!r}, expected i, f|d, then f or d"
        other = 5 - d  # the other dimensionality
        hint = ""
        if n in (k * other, k * other + 9):
            hint = f": {k} markers x {other} coordinates, " + ("add --2d" if other == 2 else "leave out --2d")
        return (f"/facebank/frame: {n} coordinates, expected {k * d} ({k} markers x {d}) or {k * d + 9} "
                f"with a head rotation{hint}")

    def _positions(self, raw: np.ndarray) -> np.ndarray:
        p = raw.astype(np.float64).reshape(-1, self.dims)
        bad = ~(np.abs(p) < _HUGE)  # NaN, inf and absurd values are missing markers
        if bad.any():
            p[bad.any(axis=1)] = np.nan
        return p

    def _decode(self, data, now: float) -> list:
        out = []
        foreign = False
        for addr, tags, pos, end, bid in list(osc_messages(data)):  # the whole packet parses first
            if addr == b"/facebank/frame":
                spec = self._frame_tags.get(tags)
                if spec is None:
                    raise _Bad(self._frame_problem(tags))
                dt, tsize, csize, extra = spec
                if end - pos != 4 + tsize + (self._n + extra) * csize:
                    raise _Bad
                (frame,) = struct.unpack_from(">i", data, pos)
                (t,) = struct.unpack_from(">f" if tsize == 4 else ">d", data, pos + 4)
                if not math.isfinite(t):
                    raise _Bad
                raw = np.frombuffer(data, dtype=dt, count=self._n + extra, offset=pos + 4 + tsize)
                head = _rotation(raw[self._n:]) if extra else None
                if self._accept(frame, t):
                    out.append(MarkerFrame(frame, t, self._positions(raw[: self._n]), head))
            elif addr == b"/facebank/marker":
                if not tags or tags[0] != ord("s") or len(tags) != 1 + self.dims or \
                        any(c not in b"fd" for c in tags[1:]):
                    raise _Bad
                name, p = _string(data, pos, end)
                vals = _args(data, tags[1:], p, end)
                k = self._index.get(name)
                if k is None:
                    self.drops["unknown_marker"] += 1
                    continue
                v = np.array(vals, dtype=np.float64)
                self._pending[k] = v if (np.abs(v) < _HUGE).all() else np.nan
                self._pending_n += 1
            elif addr == b"/facebank/commit":
                if tags not in (b"if", b"id"):
                    raise _Bad
                frame, t = _args(data, tags, pos, end)
                if not math.isfinite(t):
                    raise _Bad
                pending = self._pending
                self._pending = np.full_like(pending, np.nan)
                self._pending_n = 0
                if self._accept(frame, t):
                    out.append(MarkerFrame(frame, t, pending))
            elif addr == b"/facebank/neutral":
                out.append(Control("neutral"))
            else:
                foreign = True
        if foreign:
            self.drops["foreign"] += 1
        return out


def _rotation(v: np.ndarray) -> np.ndarray | None:
    """9 floats -> a proper rotation (3, 3), None when any is NaN (no head this frame); anything else that is
    not a rotation (within float32 round-off) makes the packet malformed."""
    r = v.astype(np.float64).reshape(3, 3)
    if np.isnan(r).any():
        return None
    if not np.isfinite(r).all() or np.abs(r @ r.T - np.eye(3)).max() > 1e-4 or np.linalg.det(r) <= 0:
        raise _Bad
    return r


def _rot(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R = Ry(yaw) Rx(pitch) Rz(roll), radians (+y up, +z out of the face)."""
    cy, sy, cp, sp, cr, sr = (math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch),
                              math.cos(roll), math.sin(roll))
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return ry @ rx @ rz


def livelink_angles(rotation: np.ndarray) -> tuple[float, float, float]:
    """The inverse of ``_rot``: a rotation (3, 3) -> (yaw, pitch, roll), radians, R = Ry(yaw) Rx(pitch) Rz(roll).

    Pitch is taken in [-pi/2, pi/2]; at +-pi/2 (the head looking straight up or down) yaw and roll are
    one angle and roll carries it."""
    r = np.asarray(rotation, dtype=np.float64)
    pitch = math.asin(max(-1.0, min(1.0, -r[1, 2])))
    if abs(r[1, 2]) < 1.0 - 1e-12:
        return math.atan2(r[0, 2], r[2, 2]), pitch, math.atan2(r[1, 0], r[1, 1])
    return 0.0, pitch, math.atan2(-r[0, 1], r[0, 0])


def livelink_header(*, device: str = "facebank", subject: str = "facebank", version: int = 6) -> bytes:
    """The fixed start of a Live Link Face packet: version, device id and subject name (length-prefixed)."""
    dev, sub = device.encode(), subject.encode()
    return struct.pack(">B", version) + struct.pack(">i", len(dev)) + dev + struct.pack(">i", len(sub)) + sub


class LiveLinkDecoder(_Decoder):
    """Epic's Live Link Face UDP packets (see the module docstring)."""

    def _decode(self, data, now: float) -> list:
        b = memoryview(data)
        n = len(b)
        if n < 1 + 4 + 4 + 17 or b[0] != 6:
            raise _Bad if n >= 1 and b[0] == 6 else _Foreign
        pos = 1
        for _ in range(2):  # device id, subject name
            (length,) = struct.unpack_from(">i", b, pos)
            if not 0 <= length <= 1024 or pos + 4 + length > n:
                raise _Bad
            pos += 4 + length
        if pos + 17 > n:
            raise _Bad
        frame, sub, num, den, count = struct.unpack_from(">ifiiB", b, pos)
        pos += 17
        if count < 52 or pos + 4 * count != n or num <= 0 or den <= 0 or not math.isfinite(sub):
            raise _Bad
        vals = np.frombuffer(data, dtype=">f4", count=count, offset=pos).astype(np.float64)
        if not np.isfinite(vals).all():
            raise _Bad
        t = (frame + sub) * den / num
        if not self._accept(frame, t):
            return []
        head = None
        if count >= 55:
            head = np.eye(4)
            head[:3, :3] = _rot(vals[52], vals[53], vals[54])
        return [WeightFrame(frame, t, vals[:52].copy(), head)]

    def decode(self, data, now: float) -> list:
        try:
            return super().decode(data, now)
        except _Foreign:
            self.drops["foreign"] += 1
            return []


class _Foreign(Exception):
    pass


class FaceCapDecoder(_Decoder):
    """Face Cap OSC live mode (see the module docstring). Weights come out in ARKit (Apple's) order."""

    def __init__(self, *, max_packet: int = MAX_PACKET) -> None:
        super().__init__(max_packet)
        ark = arkit_names()
        self._to_arkit = np.array([ark.index(n) for n in FACECAP_NAMES])
        self._w = np.zeros(52)          # sticky: an index not resent keeps its value
        self._seen = np.zeros(52, bool)
        self._n_seen = 0
        self._head_t = np.zeros(3)
        self._head_r: np.ndarray | None = None
        self._count = 0

    def _commit(self, now: float, out: list) -> None:
        if not self._n_seen:
            return
        self._seen[:] = False
        self._n_seen = 0
        self._count += 1
        head = None
        if self._head_r is not None:
            head = np.eye(4)
            head[:3, :3] = self._head_r
            head[:3, 3] = self._head_t
        w = np.empty(52)
        w[self._to_arkit] = self._w
        # Face Cap sends no frame number nor time: its frames are ordered as they arrive
        self._order.take(self._count, now, now)
        out.append(WeightFrame(self._count, now, w, head))

    def _decode(self, data, now: float) -> list:
        out: list = []
        if self._weights_bundle(data, now, out):
            return out
        msgs = list(osc_messages(data))  # validate the whole packet before using any of it
        per_bundle = collections.Counter(m[4] for m in msgs)
        foreign = False
        for j, (addr, tags, pos, end, bid) in enumerate(msgs):
            if addr == b"/W":
                if tags == b"if" and end - pos == 8:
                    i, v = _IF.unpack_from(data, pos)
                elif tags == b"id":
                    i, v = _args(data, tags, pos, end)
                else:
                    raise _Bad
                if not 0 <= i < 52 or not math.isfinite(v):
                    raise _Bad
                if self._seen[i]:  # an index repeating starts the next frame
                    self._commit(now, out)
                self._w[i] = v
                self._seen[i] = True
                self._n_seen += 1
                if self._n_seen == 52:
                    self._commit(now, out)
            elif addr in (b"/HT", b"/HR", b"/HRQ", b"/ELR", b"/ERR"):
                self._head(addr, _args(data, tags, pos, end))
            else:
                foreign = True
            last_of_bundle = bid and (j + 1 == len(msgs) or msgs[j + 1][4] != bid)
            if last_of_bundle and per_bundle[bid] > 1:  # a bundle of several messages is one frame
                self._commit(now, out)
        if foreign:
            self.drops["foreign"] += 1
        return out

    def _weights_bundle(self, data, now: float, out: list) -> bool:
        """The common packet at once: a bundle of several ``/W i f`` messages and nothing else, no index
        twice nor pending. A bundle of them cut or with bytes left over is malformed (raises ``_Bad``
        without reading every message); False (nothing done) for any other packet: the general path
        reads it."""
        n = len(data) - 16
        if n < 20 or data[:8] != b"#bundle\0":
            return False
        k = n // 20
        el = np.frombuffer(data, _W_ELEMENT, count=k, offset=16)
        if not (el["head"] == _W_HEAD).all():
            return False
        rest = n - 20 * k
        if rest:  # what follows the weights: a size and a whole element, or malformed
            if rest < 4:
                raise _Bad
            (size,) = struct.unpack_from(">i", data, 16 + 20 * k)
            if size <= 0 or size % 4 or size + 4 > rest:
                raise _Bad
            return False
        if k < 2:
            return False
        i, v = el["i"], el["v"].astype(np.float64)
        if (i < 0).any() or (i >= 52).any() or not np.isfinite(v).all():
            raise _Bad
        if self._n_seen and self._seen[i].any() or np.bincount(i, minlength=52).max() > 1:
            return False
        self._w[i] = v
        self._seen[i] = True
        self._n_seen += k
        self._commit(now, out)  # a bundle of several messages is one frame
        return True

    def _head(self, addr: bytes, vals: list) -> None:
        if not all(isinstance(v, float) and math.isfinite(v) for v in vals):
            raise _Bad
        if addr == b"/HT" and len(vals) == 3:
            self._head_t = np.array(vals)
        elif addr == b"/HR" and len(vals) == 3:
            x, y, z = np.radians(vals)
            self._head_r = _rot(y, x, z)
        elif addr == b"/HRQ" and len(vals) == 4:
            x, y, z, w = vals
            nq = math.sqrt(x * x + y * y + z * z + w * w)
            if nq == 0:
                raise _Bad
            x, y, z, w = x / nq, y / nq, z / nq, w / nq
            self._head_r = np.array([
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        elif addr in (b"/HT", b"/HR", b"/HRQ"):
            raise _Bad


def make_decoder(kind: str, marker_names: Sequence[str] = (), dims: int = 3, *,
                 max_packet: int = MAX_PACKET) -> _Decoder:
    """The decoder for ``--input`` ``kind`` ("facebank", "livelink" or "facecap")."""
    from ..errors import FacebankError

    if kind == "facebank":
        return FacebankDecoder(marker_names, dims, max_packet=max_packet)
    if kind == "livelink":
        return LiveLinkDecoder(max_packet)
    if kind == "facecap":
        return FaceCapDecoder(max_packet=max_packet)
    raise FacebankError(f"--input: unknown input {kind!r}, expected facebank, livelink or facecap")
