"""The live session: UDP packets in -> causal filter -> solve -> rig -> OSC/VMC, WebSocket, recording.

One thread owns the path of a frame. It reads every waiting datagram (every one is decoded, so drops
are counted) into a queue of frames in order (the decoder's window: late frames are never waited for, a
lone packet far ahead or behind is dropped, a new timeline is followed after a few frames), then solves
the queued frames in turn while the next datagrams wait in the kernel's buffer (``RCVBUF``). A frame
that has waited longer than ``MAX_LAG`` since it arrived (in the kernel's buffer too, where the kernel
stamps arrivals) is skipped for a newer one (``superseded``): a burst is caught up on, a sender faster
than the solve is followed at a bounded delay, and a flood of bad packets costs their decoding only.
Each frame goes to the pipeline's ``FrameStream`` (``facebank.pipeline``), which does the per-frame
work once for every face of facebank:

    packet -> decoder (protocol) -> units -> FrameStream.step: neutral (median of the first complete
    frames) -> causal filter with prediction -> head stabilisation -> displacements -> solve -> rig
    -> /facebank/weights + /facebank/confidence, VMC (blend shapes, head and eye bones), WebSocket, recording

This module keeps only sockets, scheduling and publishing.

Phone inputs (Live Link Face, Face Cap) carry 52 ARKit weights instead of markers: they are mapped
onto the bank through the alias table (``facebank.names.alias_matrix``) or a user matrix, clipped to
the bounds, and published the same way. Weights are solved in float64 and sent as float32.
"""

from __future__ import annotations

import collections
import math
import os
import platform
import select
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from ..bank import Bank
from ..binding import Binding, MarkerMap
from ..errors import FacebankError
from ..pipeline import NEUTRAL_FRAMES
from ..rig.gaze import Gaze
from .output import VmcOutput, WeightsOutput
from .protocol import DROP_REASONS, MAX_PACKET, Control, MarkerFrame, WeightFrame, make_decoder

__all__ = ["LiveServer", "LiveStats", "arkit_mapping", "read_arkit_mapping"]

Input = Literal["facebank", "livelink", "facecap"]
#: datagrams read per loop turn at most, and for READ_SLICE seconds at most (then the queued frames are solved)
MAX_DRAIN = 4096
READ_SLICE = 0.01
#: seconds a frame may wait for its solve since it arrived; an older one is skipped when a newer one waits
MAX_LAG = 0.1
#: frames queued at most (the oldest is skipped beyond)
MAX_QUEUE = 4096
#: the socket's receive buffer asked for, bytes (the system caps it: net.core.rmem_max on Linux)
RCVBUF = 1 << 23
#: Linux's SO_TIMESTAMPNS (the generic ABI's number; Python's socket module does not name it; sparc and
#: parisc number it otherwise): the kernel stamps each datagram as it arrives, so the time a frame waited
#: in the buffer counts towards MAX_LAG and the latency. Elsewhere the time read stands for it.
_SO_TIMESTAMPNS = 35 if sys.platform.startswith("linux") and not platform.machine().startswith(("sparc", "parisc")) \
    else None
_STAMP = struct.Struct("qq")  # struct timespec: seconds, nanoseconds (CLOCK_REALTIME)
#: samples kept for the solve-time and latency percentiles (a ring: memory does not grow)
RING = 4096


@dataclass(frozen=True)
class LiveStats:
    """A snapshot of the server's counters.

    Attributes
    ----------
    packets : int, datagrams received
    frames : int, frames accepted by the decoder (valid, in order)
    solved : int, frames solved and published
    superseded : int, frames skipped because they waited longer than ``MAX_LAG`` since they arrived
        while a newer one waited (the server was behind)
    dropped : dict of reason -> count (see ``protocol.DROP_REASONS``; "no_neutral": frames before the
        neutral face was captured; "bad_frame": a frame the filter or solver refused)
    input_hz : float, accepted frames per second over the last status interval
    solve_us : (p50, p99) of the solve time, microseconds
    latency_us : (p50, p99, max) packet arrived (the kernel's stamp, on Linux) -> weights sent, microseconds
    missing : int, markers missing in the last frame as received
    left_out : int, markers left out of the last solve (missing longer than the filter bridges)
    status : int, the last solve's status
    resyncs : int, new timelines the input was followed onto (a sender restarted, its clock jumped)
    """

    packets: int
    frames: int
    solved: int
    superseded: int
    dropped: dict
    input_hz: float
    solve_us: tuple
    latency_us: tuple
    missing: int
    left_out: int
    status: int
    resyncs: int = 0

    def line(self) -> str:
        """The terminal status line."""
        drops = {k: v for k, v in self.dropped.items() if v}
        d = sum(drops.values())
        detail = (" (" + ", ".join(f"{k} {v}" for k, v in drops.items()) + ")") if drops else ""
        solve = ("solve     -    " if math.isnan(self.solve_us[0])
                 else f"solve {self.solve_us[0]:6.1f} us (p99 {self.solve_us[1]:.0f})")
        lat = "-" if math.isnan(self.latency_us[1]) else f"{self.latency_us[1] / 1000:.2f} ms"
        skipped = f" (superseded {self.superseded})" if self.superseded else ""
        resyncs = f" | resyncs {self.resyncs}" if self.resyncs else ""
        return (f"in {self.input_hz:6.1f} Hz | {solve} | latency p99 {lat} | frames {self.solved}{skipped} | "
                f"dropped {d}{detail}{resyncs} | missing {self.missing} (left out {self.left_out})")


def arkit_mapping(bank_names: Sequence[str], src_names: Sequence[str] | None = None) -> np.ndarray:
    """The (N, 52) matrix from ARKit weights to a bank's weights, by name (the alias table)."""
    from ..names import alias_matrix, arkit_names

    m = alias_matrix(list(src_names or arkit_names()), list(bank_names))
    if not m.any():
        raise FacebankError(f"ARKit input: no bank expression matches an ARKit name (bank has "
                            f"{', '.join(list(bank_names)[:5])}...); give a mapping file (--arkit-map)")
    return m


def read_arkit_mapping(path, bank_names: Sequence[str]) -> np.ndarray:
    """A user's linear mapping ARKit -> bank from TOML or JSON: ``{bank_name = {arkitName = coef, ...}}``.

    Bank expressions not listed keep the alias-table mapping (their row of ``arkit_mapping``).
    """
    import json
    import tomllib
    from pathlib import Path

    from ..names import alias_matrix, arkit_names

    path = Path(path)
    try:
        text = path.read_text()
        data = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (OSError, ValueError) as exc:
        raise FacebankError(f"{path}: cannot read the ARKit mapping ({exc})") from None
    table = data.get("map", data) if isinstance(data, dict) else None
    if not isinstance(table, dict):
        raise FacebankError(f"{path}: expected a table of bank expression -> {{arkitName = coefficient}}")
    ark = list(arkit_names())
    m = alias_matrix(ark, list(bank_names))
    for dst, row in table.items():
        if dst not in bank_names:
            raise FacebankError(f"{path}: {dst}: not an expression of the bank")
        if not isinstance(row, dict):
            raise FacebankError(f"{path}: {dst}: expected a table {{arkitName = coefficient}}, got {row!r}")
        i = list(bank_names).index(dst)
        m[i] = 0.0
        for src, c in row.items():
            if src not in ark:
                raise FacebankError(f"{path}: {dst}.{src}: not one of the 52 ARKit names")
            if isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c):
                raise FacebankError(f"{path}: {dst}.{src}: expected a finite number, got {c!r}")
            m[i, ark.index(src)] = float(c)
    return m


class _Ring:
    """Fixed-size ring of float samples for percentiles."""

    def __init__(self, n: int = RING) -> None:
        self.a = np.zeros(n)
        self.n = 0

    def add(self, v: float) -> None:
        self.a[self.n % len(self.a)] = v
        self.n += 1

    def clear(self) -> None:
        self.n = 0

    def pct(self, *q: float) -> tuple:
        k = min(self.n, len(self.a))
        if k == 0:
            return tuple(math.nan for _ in q)
        return tuple(float(x) for x in np.percentile(self.a[:k], q))


class LiveServer:
    """A live retargeting session on one UDP port: sockets, scheduling and publishing around one
    ``FrameStream`` of the pipeline (``facebank.pipeline``), which does the per-frame work.

    Parameters
    ----------
    bank : Bank
        The bank solved for (``character.solve_bank()`` for a character).
    marker_map : MarkerMap or Binding, optional
        The markers, in the order ``/facebank/frame`` carries them. Needed for marker input.
    character : Character, optional
        Supplies the pipeline (virtual markers, sub-banks, rig, stable markers) and its file's options.
    input : {"facebank", "livelink", "facecap"}
    listen : (host, port)
        Where to listen; 127.0.0.1 unless told otherwise. Port 0 picks a free one (``address``).
    dims : 2, 3 or None
        Coordinates per marker in a packet. None: the character's ``[solve] dims`` (3 without one). 2 with a
        3D character solves its bank in the image plane (x, y rows; no head stabilisation).
    units : str, optional
        Units of the incoming markers (default: the map's units; "px" in 2D is taken as is).
    vmc, osc : (host, port) or None
        Where VMC (blend shapes; the head and, from the gaze weights, the eyes as bones: ``gaze``) and
        ``/facebank/weights`` + ``/facebank/confidence`` go (None: not sent).
    vmc_names : sequence of N str, optional
        Names VMC receives (default: the output names, e.g. ARKit names through ``to_arkit``).
    feed : WeightFeed, optional
        The browser feed (started by the caller); frames are offered at most ``feed_hz`` times a second.
    recorder : Recorder, optional
        Records every solved frame.
    outputs : sequence of objects with ``send_frame(time, weights (N_out,), head (4, 4) or None)`` and
        ``close()``, optional
        Further outputs fed every published frame (``LiveLinkOutput`` for Unreal's Live Link).
    options : SolveOptions, optional
        The run's options (default: the character's, else ``SolveOptions(causal="kalman")``); ``filter``,
        ``max_gap``, ``filter_options`` and ``smoothness``, when given, are laid over them.
    neutral : ndarray of shape (K, D), optional
        Neutral marker positions (incoming units). Default: the per-marker median of the first
        ``neutral_frames`` complete frames (again after a ``/facebank/neutral`` message).
    arkit_matrix : ndarray of shape (N_solve, 52), optional
        ARKit -> bank weights for phone inputs (default: ``arkit_mapping``).
    status : bool or file
        Print a status line (to stderr, or this stream) every ``status_interval`` seconds.
    max_packet : int, bytes; larger datagrams are dropped as "oversized"
    clock : callable returning seconds (``time.perf_counter``)
    rate : float, nominal input rate (Hz), for the hello and the recording
    realtime : bool
        Run the serving thread under SCHED_FIFO (Linux, needs CAP_SYS_NICE) so other processes do not
        delay a frame; ``realtime_ok`` says whether it took effect.
    """

    def __init__(self, bank: Bank, marker_map: MarkerMap | Binding | None = None, *, character=None,
                 input: Input = "facebank", listen: tuple[str, int] = ("127.0.0.1", 9000), dims: int | None = None,
                 units: str | None = None, vmc: tuple[str, int] | None = ("127.0.0.1", 39539),
                 osc: tuple[str, int] | None = None, vmc_names: Sequence[str] | None = None,
                 feed=None, feed_hz: float = 60.0, recorder=None, outputs: Sequence = (), options=None,
                 filter: str | None = None, max_gap: int | None = None, filter_options: dict | None = None,
                 neutral: np.ndarray | None = None, neutral_frames: int = NEUTRAL_FRAMES,
                 smoothness: float | None = None, arkit_matrix: np.ndarray | None = None, status=False,
                 status_interval: float = 0.5, max_packet: int = MAX_PACKET, clock=time.perf_counter,
                 rate: float = 0.0, realtime: bool = False) -> None:
        if input not in ("facebank", "livelink", "facecap"):
            raise FacebankError(f"live: unknown input {input!r}, expected facebank, livelink or facecap")
        if dims is not None and dims not in (2, 3):
            raise FacebankError(f"live: dims must be 2 or 3, got {dims}")
        self.bank = bank
        self.character = character
        self.input = input
        self.clock = clock
        self.rate = float(rate)
        self._markers_mode = input == "facebank"
        if self._markers_mode and marker_map is None and character is None:
            raise FacebankError("live: marker input needs a marker map (--map MAP.toml) or a character")
        self.pipeline = p = _pipeline(bank, marker_map, character, dims)
        self.dims = dims = p.dims if p is not None else (dims or 3)
        self.options = _options(options, character, filter, max_gap, filter_options, smoothness)
        self.rig = p.rig if p is not None else (character.rig() if character is not None else None)
        self.binding = p.binding if p is not None else Binding.from_vertices(np.zeros(0, np.int32))
        self.marker_names = self.binding.names
        face = p.face_bank if p is not None else (self.rig.bank if self.rig is not None else bank)
        acc = [(a.name, a.bank) for a in self.rig.graph.accessories] if self.rig is not None else []
        self.out_names = face.names + tuple(f"{a}.{n}" for a, b in acc for n in b.names)
        self._solve_names = (p.solve_names(self.options) if p is not None
                             else self.rig.solve_names if self.rig is not None else bank.names)
        map_units = p.units if p is not None else (character.marker_map.units if character is not None else "cm")
        self.units = units or map_units
        if self.units == "px" or map_units == "px":
            self._scale = 1.0
        else:
            from ..take import unit_scale

            self._scale = unit_scale(self.units, map_units, where="--units")

        # ---- the stream (markers) or the ARKit mapping (phones), prepared once
        self.stream = None
        self._neutral_raw = None
        if self._markers_mode:
            n = None if neutral is None else np.asarray(neutral, dtype=np.float64)
            k = len(self.marker_names)
            if n is not None and n.shape != (k, dims):
                raise FacebankError(f"live: neutral must have shape ({k}, {dims}), got {n.shape}")
            self.stream = p.stream(neutral=None if n is None else n * self._scale, neutral_frames=neutral_frames,
                                   options=self.options)
            self._neutral_raw = n
        else:
            solve_bank = character.solve_bank() if character is not None else bank
            n_solve = len(self._solve_names)
            self._arkit = arkit_matrix if arkit_matrix is not None else arkit_mapping(self._solve_names)
            if self._arkit.shape != (n_solve, 52):
                raise FacebankError(f"live: ARKit mapping must have shape ({n_solve}, 52), got {self._arkit.shape}")
            same = len(solve_bank.names) == n_solve
            self._solve_lo, self._solve_hi = (solve_bank.lo, solve_bank.hi) if same else (None, None)
            self._wsolve = np.zeros(n_solve)
        out_banks = [face] + [b for _, b in acc]
        self._lo = np.concatenate([b.lo for b in out_banks])
        self._hi = np.concatenate([b.hi for b in out_banks])
        self._last_weights = np.concatenate([b.rest for b in out_banks])
        self._bound = p.bound_points if p is not None else np.zeros((0, 3))

        # ---- socket and outputs
        self.decoder = make_decoder(input, self.marker_names, dims, max_packet=max_packet)
        self._sock, self._stamped = _bind(listen)
        self.address = self._sock.getsockname()[:2]
        self._buf = bytearray(65536)
        self._mv = memoryview(self._buf)
        self._bufs = [self._buf]
        self.vmc_names = tuple(vmc_names) if vmc_names is not None else self.out_names
        self.vmc = VmcOutput(self.vmc_names, *vmc) if vmc else None
        gaze = Gaze(self.out_names)
        #: the eye rotations VMC's LeftEye/RightEye get, from the gaze weights (None: the bank has none)
        self.gaze = gaze if gaze.driven else None
        self._linear_q = (None, None)  # (the stream's registration linear, its rotation part)
        self.osc = WeightsOutput(len(self.out_names), *osc) if osc else None
        self.outputs = tuple(outputs)
        self.feed = feed
        self._feed_dt = 1.0 / feed_hz if feed_hz > 0 else 0.0
        self._feed_next = 0.0
        self.recorder = recorder
        self.status = status
        self.status_interval = float(status_interval)
        self.realtime = bool(realtime)
        self.realtime_ok = False

        # ---- counters
        self._extra_drops = collections.Counter({"no_neutral": 0, "bad_frame": 0})
        self.solved = 0
        self.superseded = 0
        self.last_status = 0
        self.missing = 0
        self.left_out = 0
        self.last_frame = None
        self._solve_us = _Ring()
        self._latency_us = _Ring()
        self._rate_mark = (clock(), 0)
        self._input_hz = 0.0
        self._resyncs_seen = 0
        #: frames read and not yet solved: (frame, arrival in ns (``perf_counter_ns``), the decoder's resyncs)
        self._queue: collections.deque = collections.deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pending_controls: collections.deque = collections.deque(maxlen=64)
        self._told_malformed = False
        self._warm_up()
        if self.feed is not None:
            self.feed.set_hello(self.hello())

    @property
    def neutral(self) -> np.ndarray | None:
        """The neutral marker positions in use (map units), or None before it is captured."""
        return None if self.stream is None else self.stream.neutral

    @property
    def filter(self):
        """The causal filter of the running stream (None without one)."""
        return None if self.stream is None else self.stream.filter

    @property
    def solver(self):
        """The running solve stage (None for weight inputs)."""
        return None if self.stream is None else self.stream.stage

    def _warm_up(self) -> None:
        """Run the per-frame path once on a neutral frame, so compiled kernels load before the first packet."""
        if self.stream is None:
            return
        from ..pipeline import FrameStream

        p = self.pipeline
        zero = np.zeros((p.binding.n_markers, p.dims))
        FrameStream(p, neutral=zero, options=self.options).step(zero, 0.0)
        self.stream.stage.reset()

    def hello(self) -> dict:
        """The WebSocket hello: names, bounds, markers, rate."""
        return {"type": "hello", "names": list(self.out_names), "lo": self._lo.tolist(), "hi": self._hi.tolist(),
                "markers": list(self.marker_names), "rate": self.rate, "input": self.input, "dims": self.dims,
                "units": self.units}

    def recorder_fields(self) -> dict:
        """What a ``Recorder`` for this server needs: markers, dims, names, units."""
        return {"markers": self.marker_names, "dims": self.dims, "names": self.out_names, "units": self.units}

    def request_neutral(self) -> None:
        """Take the neutral again from the next complete frames (thread-safe)."""
        self._pending_controls.append("neutral")

    def set_bounds(self, lo, hi) -> None:
        """New per-expression bounds for the running solve (from the viewer's sliders)."""
        if self.stream is None:
            raise FacebankError("live: this input carries weights, there is no marker solve to bound")
        self.stream.set_bounds(lo, hi)

    def set_gains(self, gains) -> None:
        """New per-marker gains (K, 3) for the running solve."""
        if self.stream is None:
            raise FacebankError("live: this input carries weights, there is no marker solve")
        self.stream.set_gains(gains)

    def on_feed_message(self, msg: dict) -> dict | None:
        """Handler for the WebSocket feed's client messages (``{"type": "neutral"}``)."""
        if msg.get("type") == "neutral":
            self.request_neutral()
            return {"type": "ack", "what": "neutral"}
        if msg.get("type") == "status":
            return {"type": "status", **self.stats().__dict__}
        return None

    # ---------------------------------------------------------------------------------------------
    def stats(self) -> LiveStats:
        """The counters now."""
        d = self.decoder
        dropped = {**{r: d.drops[r] for r in DROP_REASONS}, **self._extra_drops}
        lat = self._latency_us
        k = min(lat.n, len(lat.a))
        mx = float(lat.a[:k].max()) if k else math.nan
        p50, p99 = lat.pct(50, 99)
        return LiveStats(packets=d.packets, frames=d.frames, solved=self.solved, superseded=self.superseded,
                         dropped=dropped, input_hz=self._input_hz, solve_us=self._solve_us.pct(50, 99),
                         latency_us=(p50, p99, mx), missing=self.missing, left_out=self.left_out,
                         status=self.last_status, resyncs=d.resyncs)

    def reset_latency(self) -> None:
        """Forget the latency and solve-time samples (after a warm-up or a flood)."""
        self._latency_us.clear()
        self._solve_us.clear()

    # ---------------------------------------------------------------------------------------------
    def start(self) -> "LiveServer":
        """Serve in a background thread."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self.serve, name="facebank-live", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and close the socket (the recorder and feed are the caller's to close)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)
        self._thread = None
        try:
            self._sock.close()
        except OSError:
            pass
        for out in (self.vmc, self.osc, *self.outputs):
            if out is not None:
                out.close()

    def __enter__(self) -> "LiveServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def serve(self, duration: float | None = None) -> None:
        """Serve in this thread until ``stop()`` (or for ``duration`` seconds)."""
        from threadpoolctl import threadpool_limits

        # the per-frame path multiplies small matrices (registration, rig): multi-threaded BLAS on those
        # stalls for milliseconds on a busy machine, so BLAS runs on one thread while serving
        with threadpool_limits(1):
            self._serve(duration)

    def _serve(self, duration: float | None) -> None:
        if self.realtime:
            try:  # this thread only: on Linux, pid 0 is the calling thread
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
                self.realtime_ok = True
            except (AttributeError, OSError, PermissionError):
                self.realtime_ok = False
        end = math.inf if duration is None else self.clock() + float(duration)
        next_status = self.clock() + self.status_interval
        sock = self._sock
        while not self._stop.is_set():
            now = self.clock()
            if now >= end:
                break
            if now >= next_status:
                self._tick(now)
                next_status = now + self.status_interval
            try:
                ready, _, _ = select.select([sock], [], [], min(0.05, max(0.0, end - now), self.status_interval))
            except (OSError, ValueError):
                break
            if ready:
                self._read()
            while self._queue:  # what waits in the kernel meanwhile is read next turn (its buffer is large)
                self._solve_next()
        if self.status:
            self._tick(self.clock(), final=True)

    def _say(self, text: str) -> None:
        """One line to the status stream (stderr unless ``status`` is a stream), even when the status is off."""
        stream = self.status if self.status not in (True, False, None) else sys.stderr
        try:
            stream.write(text + "\n")
            stream.flush()
        except (OSError, ValueError):
            pass

    def _tick(self, now: float, final: bool = False) -> None:
        t0, n0 = self._rate_mark
        frames = self.decoder.frames
        if now > t0:
            self._input_hz = (frames - n0) / (now - t0)
        self._rate_mark = (now, frames)
        if self.status:
            stream = sys.stderr if self.status is True else self.status
            end = "\n" if final or not getattr(stream, "isatty", lambda: False)() else "\r"
            try:
                stream.write(self.stats().line() + ("\n" if end == "\n" else "\r"))
                stream.flush()
            except (OSError, ValueError):
                pass

    def _read(self) -> None:
        """Read the waiting datagrams (for ``READ_SLICE`` at most); queue their frames (controls are applied
        at once)."""
        sock, buf, mv, dec, q = self._sock, self._buf, self._mv, self.decoder, self._queue
        deadline = time.perf_counter_ns() + int(READ_SLICE * 1e9)
        anc = socket.CMSG_SPACE(_STAMP.size)
        for _ in range(MAX_DRAIN):
            try:
                if self._stamped:
                    n, stamp, _, _ = sock.recvmsg_into(self._bufs, anc)
                else:
                    n, stamp = sock.recv_into(buf), ()
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            t, now = time.perf_counter_ns(), self.clock()
            for level, kind, data in stamp:  # the kernel's arrival time: the wait in its buffer
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _STAMP.size:
                    sec, ns = _STAMP.unpack_from(data)
                    waited = max(0, time.time_ns() - (sec * 1_000_000_000 + ns))
                    t, now = t - waited, now - waited * 1e-9
            for item in dec.decode(bytes(mv[:n]), now):
                if isinstance(item, Control):
                    self._pending_controls.append(item.name)
                    continue
                if len(q) >= MAX_QUEUE:
                    q.popleft()
                    self.superseded += 1
                q.append((item, t, dec.resyncs))
            if t > deadline:  # a flood is read on next turn: what was queued is solved first
                break
        while self._pending_controls:
            if self._pending_controls.popleft() == "neutral" and self.stream is not None:
                self.stream.request_neutral()
        if dec.first_malformed is not None and not self._told_malformed:
            self._told_malformed = True
            self._say(f"warning: live: dropping malformed packets ({dec.first_malformed}); the status line "
                      "counts them as malformed")

    def _solve_next(self) -> None:
        """Solve and publish the oldest queued frame that has not waited longer than ``MAX_LAG`` since it
        arrived (the last one queued always is)."""
        q = self._queue
        stale = time.perf_counter_ns() - int(MAX_LAG * 1e9)
        while len(q) > 1 and q[0][1] < stale:
            q.popleft()
            self.superseded += 1
        item, t_in, resyncs = q.popleft()
        if resyncs != self._resyncs_seen:  # a new timeline (a restart, a clock jump): the filter's clock is gone
            self._resyncs_seen = resyncs
            if self.stream is not None:
                self.stream.reset_filter()
        try:
            if isinstance(item, MarkerFrame):
                ok = self._process_markers(item)
            else:
                ok = self._process_weights(item)
        except FacebankError:
            self._extra_drops["bad_frame"] += 1
            return
        if ok:
            self._latency_us.add((time.perf_counter_ns() - t_in) / 1000.0)

    # ---------------------------------------------------------------------------------------------
    # ---------------------------------------------------------------------------------------------
    def _process_markers(self, fr: MarkerFrame) -> bool:
        raw = fr.positions
        x = raw * self._scale if self._scale != 1.0 else raw
        seen = np.isfinite(x).all(axis=1)
        self.missing = int(len(seen) - seen.sum())
        t0 = time.perf_counter_ns()
        res = self.stream.step(x, fr.time, fr.head)
        if self.stream.neutral_changed:
            self._neutral_raw = self.stream.neutral / self._scale
            self._record_neutral(fr)
        if res is None:
            self._extra_drops["no_neutral"] += 1
            return False
        self._solve_us.add((time.perf_counter_ns() - t0) / 1000.0)
        self.last_status = res.status
        self.left_out = int((~np.isfinite(res.displacements).all(axis=1)).sum())
        self.last_frame = res
        self._publish(fr, res.outputs, res.head, raw, res.displacements, res)
        return True

    def _record_neutral(self, fr) -> None:
        if self.recorder is not None:
            self.recorder.append_meta({"neutral": self._neutral_raw, "frame": fr.frame, "time": self.recorder.now()})

    def _process_weights(self, fr: WeightFrame) -> bool:
        w = self._wsolve
        np.matmul(self._arkit, fr.weights, out=w)
        if self._solve_lo is not None:
            np.clip(w, self._solve_lo, self._solve_hi, out=w)
        if self.rig is not None:
            out = self.rig.evaluate(w, None)
            w = np.concatenate([out.face] + [out.accessories[a.name] for a in self.rig.graph.accessories])
        self.missing = self.left_out = 0
        self.last_status = 0
        self._publish(fr, w, fr.head, None, None)
        return True

    def _publish(self, fr, w: np.ndarray, head, raw, e, res=None) -> None:
        self.solved += 1  # counted first: a receiver that reads stats() on a reply sees this frame
        self._last_weights = w
        if self.osc is not None:
            self.osc.send_weights(fr.frame, fr.time, w)
            if res is not None:
                self.osc.send_confidence(fr.frame, res.seen, res.residual, res.held)
        if self.vmc is not None:
            self.vmc.send_frame(w, self._model_head(head), None if self.gaze is None else self.gaze.quaternions(w))
        for out in self.outputs:
            out.send_frame(fr.time, w, head)
        if self.recorder is not None:
            self.recorder.append_frame(fr.frame, self.recorder.now(), fr.time, raw, w, head)
        if self.feed is not None:
            now = self.clock()
            if now >= self._feed_next:
                self._feed_next = now + self._feed_dt
                markers = None
                if e is not None and len(e):
                    m = self._bound.copy()
                    ok = np.isfinite(e).all(axis=1)
                    m[ok, :self.dims] += e[ok]
                    m[~ok] = np.nan
                    markers = m.tolist()
                self.feed.publish({"type": "frame", "frame": int(fr.frame), "time": float(fr.time),
                                   "weights": w.tolist(), "head": None if head is None else np.asarray(head).ravel().tolist(),
                                   "markers": markers, "solve_us": self._solve_us.a[(self._solve_us.n - 1) % RING]
                                   if self._solve_us.n else 0.0,
                                   "confidence": None if res is None else {
                                       "seen": res.seen,
                                       "residual": None if math.isnan(res.residual) else res.residual,
                                       "held": list(res.held)}})

    def _model_head(self, head) -> np.ndarray | None:
        """The head's rotation (3, 3) in the bank's axes: a marker stream's pose is in the take's axes, turned
        by the rotation Q of the registration's linear map (R' = Q R Q^T); a phone's is in the bank's."""
        if head is None:
            return None
        r = np.asarray(head, dtype=np.float64)[:3, :3]
        lin = None if self.stream is None else self.stream.linear
        if lin is None or lin.shape != (3, 3):
            return r
        if self._linear_q[0] is not lin:
            u, _, vt = np.linalg.svd(lin)
            q = u @ vt
            if np.linalg.det(q) < 0:  # a mirroring registration: keep the rotation proper
                q = u @ np.diag([1.0, 1.0, -1.0]) @ vt
            self._linear_q = (lin, q)
        q = self._linear_q[1]
        return q @ r @ q.T

    @property
    def weights(self) -> np.ndarray:
        """The last published weights (N_out,), float64."""
        return np.array(self._last_weights)


def _pipeline(bank, marker_map, character, dims):
    """The server's pipeline: the character's, or one for the bank and the map (None for weight inputs)."""
    from ..pipeline import FramePipeline

    if character is not None:
        return FramePipeline.from_character(character, dims=dims)
    if marker_map is None:
        return None
    return FramePipeline.from_map(bank, marker_map, dims=dims or 3)


def _options(options, character, filter, max_gap, filter_options, smoothness):
    """The run's options: given, or the character's, or a Kalman filter; explicit arguments laid over."""
    from ..options import SolveOptions

    if options is None:
        options = character.options() if character is not None else SolveOptions(causal="kalman")
    changes: dict = {"max_gap": max_gap, "smoothness": smoothness}
    if filter is not None:
        changes["causal"] = "one-euro" if filter in ("oneeuro", "one_euro") else filter
        if changes["causal"] != options.causal:
            changes["causal_params"] = ()
    if filter_options:
        fo = dict(filter_options)
        if "max_gap" in fo:
            changes["max_gap"] = int(fo.pop("max_gap"))
        base = dict(options.causal_params) if changes.get("causal", options.causal) == options.causal else {}
        changes["causal_params"] = tuple({**base, **fo}.items())
    return options.override(**changes)


def _bind(listen: tuple[str, int]) -> tuple[socket.socket, bool]:
    """The bound, non-blocking socket, and whether the kernel stamps its datagrams' arrival."""
    host, port = listen
    try:
        info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        sock = socket.socket(info[0], socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
        sock.bind(info[4])
    except OSError as exc:
        raise FacebankError(f"--listen {host}:{port}: cannot bind ({exc.strerror or exc})") from None
    sock.setblocking(False)
    stamped = False
    if _SO_TIMESTAMPNS is not None:
        try:
            sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            stamped = True
        except OSError:
            pass
    return sock, stamped
