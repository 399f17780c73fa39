"""The live session: UDP packets in -> causal filter -> solve -> rig -> OSC/VMC, WebSocket, recording.

One thread owns the path of a frame. It drains the socket (every datagram is decoded, so drops are
counted), keeps only the newest frame -- late frames are never waited for, a frame older than the last
one solved is dropped -- and runs it through the prepared objects built once at start-up:

    packet -> decoder (protocol) -> units -> causal filter with prediction (bridges short gaps, then
    leaves the marker out) -> head stabilisation (rigid, when the map names stable markers) ->
    displacements e = gain * L (x - x_neutral) -> Solver.solve (NaN rows dropped, warm start)
    -> rig (eyelids, accessories: with a character) -> /facebank/weights, VMC, WebSocket, recording

Phone inputs (Live Link Face, Face Cap) carry 52 ARKit weights instead of markers: they are mapped
onto the bank through the alias table (``facebank.names.alias_matrix``) or a user matrix, clipped to
the bounds, and published the same way. Weights are solved in float64 and sent as float32.
"""

from __future__ import annotations

import collections
import math
import os
import select
import socket
import sys
import threading
import time
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from ..bank import Bank
from ..binding import Binding, MarkerMap
from ..errors import FacebankError
from .output import VmcOutput, WeightsOutput
from .protocol import DROP_REASONS, MAX_PACKET, Control, MarkerFrame, WeightFrame, make_decoder

__all__ = ["LiveServer", "LiveStats", "LiveKalman", "arkit_mapping", "read_arkit_mapping"]

Input = Literal["facebank", "livelink", "facecap"]
#: datagrams drained per loop turn at most (then the newest frame among them is solved)
MAX_DRAIN = 4096
#: samples kept for the solve-time and latency percentiles (a ring: memory does not grow)
RING = 4096
#: incomplete frames waited for before the fullest one is taken as the neutral face
NEUTRAL_WAIT = 30


@dataclass(frozen=True)
class LiveStats:
    """A snapshot of the server's counters.

    Attributes
    ----------
    packets : int, datagrams received
    frames : int, frames accepted by the decoder (valid, in order)
    solved : int, frames solved and published (a frame superseded by a newer one in the same drain
        is not solved: ``frames - solved`` of them, ``superseded``)
    dropped : dict of reason -> count (see ``protocol.DROP_REASONS``; "no_neutral": frames before the
        neutral face was captured; "bad_frame": a frame the filter or solver refused)
    input_hz : float, accepted frames per second over the last status interval
    solve_us : (p50, p99) of the solve time, microseconds
    latency_us : (p50, p99, max) packet received -> weights sent, microseconds
    missing : int, markers missing in the last frame as received
    left_out : int, markers left out of the last solve (missing longer than the filter bridges)
    status : int, the last solve's status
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

    def line(self) -> str:
        """The terminal status line."""
        drops = {k: v for k, v in self.dropped.items() if v}
        d = sum(drops.values())
        detail = (" (" + ", ".join(f"{k} {v}" for k, v in drops.items()) + ")") if drops else ""
        solve = ("solve     -    " if math.isnan(self.solve_us[0])
                 else f"solve {self.solve_us[0]:6.1f} us (p99 {self.solve_us[1]:.0f})")
        lat = "-" if math.isnan(self.latency_us[1]) else f"{self.latency_us[1] / 1000:.2f} ms"
        return (f"in {self.input_hz:6.1f} Hz | {solve} | latency p99 {lat} | frames {self.solved} | "
                f"dropped {d}{detail} | missing {self.missing} (left out {self.left_out})")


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


def _kalman_step_py(z, t, x, v, t_upd, alive, missed, p11, p12, p22, q, r, max_gap, out):  # pragma: no cover
    """One frame of ``facebank.filter.ConstantVelocityKalman.step``, marker by marker, in place.

    The same arithmetic as the library filter (the test suite checks they agree); compiled, it costs
    a couple of microseconds a frame where the vectorised version costs about 100 (fancy indexing of
    small arrays). z, x, v, p11, p12, p22, out: (K, D); t_upd (K,); alive (K,) bool; missed (K,) int.
    """
    k, d = z.shape
    for i in range(k):
        seen = True
        for j in range(d):
            if not math.isfinite(z[i, j]):
                seen = False
        if seen and not alive[i]:
            for j in range(d):
                x[i, j] = z[i, j]
                v[i, j] = 0.0
                p11[i, j] = r
                p12[i, j] = 0.0
                p22[i, j] = 1e6 * r
            t_upd[i] = t
            alive[i] = True
        elif seen:
            dt = t - t_upd[i]
            for j in range(d):
                a11 = p11[i, j] + dt * (2 * p12[i, j] + dt * p22[i, j]) + q * dt ** 3 / 3
                a12 = p12[i, j] + dt * p22[i, j] + q * dt ** 2 / 2
                a22 = p22[i, j] + q * dt
                xp = x[i, j] + v[i, j] * dt
                s = a11 + r
                k1 = a11 / s
                k2 = a12 / s
                y = z[i, j] - xp
                x[i, j] = xp + k1 * y
                v[i, j] = v[i, j] + k2 * y
                p11[i, j] = (1 - k1) * a11
                p12[i, j] = (1 - k1) * a12
                p22[i, j] = a22 - k2 * a12
            t_upd[i] = t
        if seen:
            missed[i] = 0
            for j in range(d):
                out[i, j] = x[i, j]
        else:
            missed[i] += 1
            if alive[i] and missed[i] <= max_gap:
                dt = t - t_upd[i]
                for j in range(d):
                    out[i, j] = x[i, j] + v[i, j] * dt
            else:
                for j in range(d):
                    out[i, j] = math.nan
                if missed[i] > max_gap:
                    alive[i] = False


_kalman_kernel = None


def _kernel():
    global _kalman_kernel
    if _kalman_kernel is None:
        try:
            import numba

            _kalman_kernel = numba.njit(cache=True, nogil=True)(_kalman_step_py)
        except Exception:  # noqa: BLE001 - numba missing or failing: the Python version is exact too
            _kalman_kernel = _kalman_step_py
    return _kalman_kernel


class LiveKalman:
    """``facebank.filter.ConstantVelocityKalman`` for the live path: the same filter (same parameters,
    same output frame by frame), compiled, writing into a preallocated output.

    Parameters as ``ConstantVelocityKalman``: shape (K, D), accel_std (units/s^2), noise_std (units),
    max_gap (frames). ``step(x, t)`` returns the filter's own (K, D) output buffer: copy it to keep it.
    """

    def __init__(self, shape, *, accel_std: float = 500.0, noise_std: float = 0.5, max_gap: int = 10):
        from ..filter import ConstantVelocityKalman

        ConstantVelocityKalman(shape, accel_std=accel_std, noise_std=noise_std, max_gap=max_gap)  # validates
        self.shape = tuple(int(s) for s in shape)
        self.q, self.r, self.max_gap = float(accel_std) ** 2, float(noise_std) ** 2, int(max_gap)
        self._step = _kernel()
        self._out = np.zeros(self.shape)
        self.reset()

    def reset(self) -> None:
        k, d = self.shape
        self._x, self._v = np.zeros((k, d)), np.zeros((k, d))
        self._p11, self._p12, self._p22 = np.zeros((k, d)), np.zeros((k, d)), np.zeros((k, d))
        self._t_upd = np.full(k, np.nan)
        self._alive = np.zeros(k, np.bool_)
        self._missed = np.zeros(k, np.int64)
        self._t = -math.inf

    def step(self, x: np.ndarray, t: float) -> np.ndarray:
        if not t > self._t:
            raise FacebankError(f"causal filter: time {t} does not increase (last {self._t})")
        self._t = t
        self._step(np.asarray(x, dtype=np.float64), float(t), self._x, self._v, self._t_upd, self._alive,
                   self._missed, self._p11, self._p12, self._p22, self.q, self.r, self.max_gap, self._out)
        return self._out


class LiveServer:
    """A live retargeting session on one UDP port.

    Parameters
    ----------
    bank : Bank
        The bank solved for (``character.solve_bank()`` for a character).
    marker_map : MarkerMap or Binding, optional
        The markers, in the order ``/facebank/frame`` carries them. Needed for marker input.
    character : Character, optional
        Supplies the solver (virtual markers, sub-banks), the filter, stable markers and the rig
        (eyelids, accessories) from its file.
    input : {"facebank", "livelink", "facecap"}
    listen : (host, port)
        Where to listen; 127.0.0.1 unless told otherwise. Port 0 picks a free one (``address``).
    dims : 2 or 3
    units : str, optional
        Units of the incoming markers (default: the map's units; "px" in 2D is taken as is).
    vmc, osc : (host, port) or None
        Where VMC blendshapes and ``/facebank/weights`` go (None: not sent).
    vmc_names : sequence of N str, optional
        Names VMC receives (default: the output names, e.g. ARKit names through ``to_arkit``).
    feed : WeightFeed, optional
        The browser feed (started by the caller); frames are offered at most ``feed_hz`` times a second.
    recorder : Recorder, optional
        Records every solved frame.
    filter : "kalman", "one-euro", "none", or an object with ``step(x, t)`` / ``reset()``
    max_gap : int, frames a missing marker is bridged by prediction before being left out
    filter_options : dict, keyword arguments of the filter
    neutral : ndarray of shape (K, D), optional
        Neutral marker positions (incoming units). Default: the first frame with every marker present
        (or after a ``/facebank/neutral`` message, the next complete frame).
    smoothness : float, temporal term of the solver
    arkit_matrix : ndarray of shape (N_out, 52), optional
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
                 input: Input = "facebank", listen: tuple[str, int] = ("127.0.0.1", 9000), dims: int = 3,
                 units: str | None = None, vmc: tuple[str, int] | None = ("127.0.0.1", 39539),
                 osc: tuple[str, int] | None = None, vmc_names: Sequence[str] | None = None,
                 feed=None, feed_hz: float = 60.0, recorder=None,
                 filter="kalman", max_gap: int = 8, filter_options: dict | None = None,
                 neutral: np.ndarray | None = None, smoothness: float = 0.0,
                 arkit_matrix: np.ndarray | None = None, status=False, status_interval: float = 0.5,
                 max_packet: int = MAX_PACKET, clock=time.perf_counter, rate: float = 0.0,
                 realtime: bool = False) -> None:
        if input not in ("facebank", "livelink", "facecap"):
            raise FacebankError(f"live: unknown input {input!r}, expected facebank, livelink or facecap")
        if dims not in (2, 3):
            raise FacebankError(f"live: dims must be 2 or 3, got {dims}")
        self.bank = bank
        self.character = character
        self.input = input
        self.dims = dims if character is None else int(character.solve.dims)
        dims = self.dims
        self.clock = clock
        self.rate = float(rate)
        self._markers_mode = input == "facebank"

        # ---- markers, binding, solver (prepared once)
        self.linear = None
        stable: Sequence[str] = ()
        if character is not None:
            self.binding = character.binding()
            self._virtual = character.virtual_markers()
            self._subbanks = character.sub_banks()
            self.solver = None if self._subbanks is not None else character.solver()
            self.rig = character.rig()
            stable = character.stabilise
            map_units = character.marker_map.units
            extra = character.marker_map.extra
            if filter == "kalman" and character.filter.causal != "none":
                filter = character.filter.causal
                filter_options = {**character.filter.options(), **(filter_options or {})}
            self._acc = [(a.name, a.bank) for a in self.rig.graph.accessories]
            self.out_names = self.rig.bank.names + tuple(f"{a}.{n}" for a, b in self._acc for n in b.names)
            self._solve_names = tuple(self.rig.solve_names)
        else:
            self._virtual = self._subbanks = None
            self.rig = None
            if isinstance(marker_map, MarkerMap):
                self.binding = marker_map.bind(bank)
                map_units = marker_map.units
                extra = marker_map.extra
            elif isinstance(marker_map, Binding):
                self.binding, map_units, extra = marker_map, (units or "mm"), {}
            elif self._markers_mode:
                raise FacebankError("live: marker input needs a marker map (--map MAP.toml) or a character")
            else:
                self.binding, map_units, extra = Binding.from_vertices(np.zeros(0, np.int32)), "cm", {}
            if self._markers_mode:
                from ..solve import Solver

                self.solver = Solver.from_binding(bank, self.binding, dims=dims, smoothness=smoothness)
            else:
                self.solver = None
            self._acc = []
            self.out_names = bank.names
            self._solve_names = bank.names
            if isinstance(extra.get("stabilise"), dict):
                stable = extra["stabilise"].get("markers") or ()
        if isinstance(extra.get("registration"), dict) and "linear" in extra["registration"]:
            self.linear = np.asarray(extra["registration"]["linear"], dtype=np.float64)[:dims, :dims]
        self.marker_names = self.binding.names
        k = len(self.marker_names)
        self.units = units or map_units
        if self.units == "px" or map_units == "px":
            self._scale = 1.0
        else:
            from ..take import unit_scale

            self._scale = unit_scale(self.units, map_units, where="--units")
        self._gains = self.binding.gains[:, :dims].copy()
        self._bound = self.binding.points(self.rig.bank.neutral if self.rig is not None else bank.neutral) \
            if k else np.zeros((0, 3))
        self._stable = np.array([self.marker_names.index(m) for m in stable if m in self.marker_names], dtype=np.int64)
        if len(stable) and len(self._stable) != len(stable):
            absent = [m for m in stable if m not in self.marker_names]
            raise FacebankError(f"live: stable markers {absent} are not in the map")
        if dims == 2:
            self._stable = np.zeros(0, np.int64)  # rigid stabilisation needs 3D markers

        # ---- ARKit inputs: mapped onto the solved expressions, then the rig as for a solve
        self._arkit = None
        solve_bank = character.solve_bank() if character is not None else bank
        if not self._markers_mode:
            n_solve = len(self._solve_names)
            self._arkit = arkit_matrix if arkit_matrix is not None else arkit_mapping(self._solve_names)
            if self._arkit.shape != (n_solve, 52):
                raise FacebankError(f"live: ARKit mapping must have shape ({n_solve}, 52), got {self._arkit.shape}")
        self._solve_lo = solve_bank.lo if len(solve_bank.names) == len(self._solve_names) else None
        self._solve_hi = solve_bank.hi if self._solve_lo is not None else None
        out_banks = [self.rig.bank if self.rig is not None else bank] + [b for _, b in self._acc]
        self._lo = np.concatenate([b.lo for b in out_banks])
        self._hi = np.concatenate([b.hi for b in out_banks])
        rest = np.concatenate([b.rest for b in out_banks])

        # ---- filter
        self.filter = self._make_filter(filter, (k, dims), max_gap, filter_options or {}) if self._markers_mode else None

        # ---- neutral
        self.neutral = None
        if neutral is not None:
            n = np.asarray(neutral, dtype=np.float64)
            if n.shape != (k, dims):
                raise FacebankError(f"live: neutral must have shape ({k}, {dims}), got {n.shape}")
            self.neutral = n * self._scale
        self._want_neutral = self.neutral is None
        self._neutral_tries = 0
        self._neutral_missing = np.zeros(k, bool) if self.neutral is None else ~np.isfinite(self.neutral).all(axis=1)
        self._neutral_raw = None if neutral is None else np.asarray(neutral, dtype=np.float64)

        # ---- socket and outputs
        self.decoder = make_decoder(input, self.marker_names, dims, max_packet=max_packet)
        host, port = listen
        try:
            info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
            self._sock = socket.socket(info[0], socket.SOCK_DGRAM)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self._sock.bind(info[4])
        except OSError as exc:
            raise FacebankError(f"--listen {host}:{port}: cannot bind ({exc.strerror or exc})") from None
        self._sock.setblocking(False)
        self.address = self._sock.getsockname()[:2]
        self._buf = bytearray(65536)
        self._mv = memoryview(self._buf)
        self.vmc_names = tuple(vmc_names) if vmc_names is not None else self.out_names
        self.vmc = VmcOutput(self.vmc_names, *vmc) if vmc else None
        self.osc = WeightsOutput(len(self.out_names), *osc) if osc else None
        self.feed = feed
        self._feed_dt = 1.0 / feed_hz if feed_hz > 0 else 0.0
        self._feed_next = 0.0
        self.recorder = recorder
        self.status = status
        self.status_interval = float(status_interval)
        self.realtime = bool(realtime)
        self.realtime_ok = False

        # ---- preallocated per-frame buffers
        self._e = np.zeros(k * dims)
        self._ekd = self._e.reshape(k, dims)
        self._out = np.zeros(len(self.out_names))
        self._wsolve = np.zeros(len(self._solve_names))
        self._head: np.ndarray | None = None
        self._last_weights = rest.copy()

        # ---- counters
        self._extra_drops = collections.Counter({"no_neutral": 0, "bad_frame": 0})
        self.solved = 0
        self.superseded = 0
        self.last_status = 0
        self.missing = 0
        self.left_out = 0
        self._solve_us = _Ring()
        self._latency_us = _Ring()
        self._rate_mark = (clock(), 0)
        self._input_hz = 0.0
        self._restarts_seen = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._pending_controls: collections.deque = collections.deque(maxlen=64)
        self._warm_up()
        if self.feed is not None:
            self.feed.set_hello(self.hello())

    def _warm_up(self) -> None:
        """Run the per-frame path once on a neutral frame, so compiled kernels load before the first packet."""
        if self.solver is not None:
            self.solver.solve(np.zeros(self.solver.n_rows))
            self.solver.reset()
        elif self._subbanks is not None:
            self._subbanks.solve(np.zeros(len(self.character.solve_binding().names) * self.dims),
                                 self.character.solve_binding().names, dims=self.dims)
        if self.filter is not None:
            k = len(self.marker_names)
            self.filter.step(np.zeros((k, self.dims)), 0.0)
            self.filter.reset()

    # ---------------------------------------------------------------------------------------------
    @staticmethod
    def _make_filter(kind, shape, max_gap, options):
        options = dict(options)
        if "max_gap" in options:  # a character's [filter] may set it
            max_gap = int(options.pop("max_gap"))
        if kind is None or kind == "none":
            return None
        if not isinstance(kind, str):
            return kind  # a filter object
        from .. import filter as filt

        if kind == "kalman":
            return LiveKalman(shape, max_gap=max_gap, **options)
        if kind in ("one-euro", "oneeuro", "one_euro"):
            return filt.OneEuro(shape, max_gap=max_gap, **options)
        raise FacebankError(f"live: unknown filter {kind!r}, expected kalman, one-euro or none")

    def hello(self) -> dict:
        """The WebSocket hello: names, bounds, markers, rate."""
        return {"type": "hello", "names": list(self.out_names), "lo": self._lo.tolist(), "hi": self._hi.tolist(),
                "markers": list(self.marker_names), "rate": self.rate, "input": self.input, "dims": self.dims,
                "units": self.units}

    def recorder_fields(self) -> dict:
        """What a ``Recorder`` for this server needs: markers, dims, names, units."""
        return {"markers": self.marker_names, "dims": self.dims, "names": self.out_names, "units": self.units}

    def request_neutral(self) -> None:
        """Take the next complete frame as the neutral face (thread-safe)."""
        self._pending_controls.append("neutral")

    def set_bounds(self, lo, hi) -> None:
        """New per-expression bounds for the running solve (from the viewer's sliders); thread-safe swap."""
        if self.solver is None:
            raise FacebankError("live: this input carries weights, there is no marker solve to bound")
        self.solver = self.solver.with_bounds(lo, hi)

    def set_gains(self, gains) -> None:
        """New per-marker gains (K, 3) for the running solve."""
        g = np.asarray(gains, dtype=np.float64)
        if g.shape[0] != len(self.marker_names):
            raise FacebankError(f"live: gains for {g.shape[0]} markers, the map has {len(self.marker_names)}")
        self._gains[:] = g[:, : self.dims]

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
                         status=self.last_status)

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
        for out in (self.vmc, self.osc):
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
                self._drain()
        if self.status:
            self._tick(self.clock(), final=True)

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

    def _drain(self) -> None:
        """Read every waiting datagram; solve the newest frame."""
        sock, buf, mv, dec = self._sock, self._buf, self._mv, self.decoder
        newest = None
        t_in = 0
        for _ in range(MAX_DRAIN):
            try:
                n = sock.recv_into(buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            t = time.perf_counter_ns()
            for item in dec.decode(bytes(mv[:n]), self.clock()):
                if isinstance(item, Control):
                    self._pending_controls.append(item.name)
                    continue
                if newest is not None:
                    self.superseded += 1
                newest, t_in = item, t
        while self._pending_controls:
            if self._pending_controls.popleft() == "neutral":
                self._want_neutral = True
        if dec.restarts != self._restarts_seen:  # the sender restarted: its clock did too
            self._restarts_seen = dec.restarts
            if self.filter is not None:
                self.filter.reset()
        if newest is None:
            return
        try:
            if isinstance(newest, MarkerFrame):
                ok = self._process_markers(newest)
            else:
                ok = self._process_weights(newest)
        except FacebankError:
            self._extra_drops["bad_frame"] += 1
            return
        if ok:
            self._latency_us.add((time.perf_counter_ns() - t_in) / 1000.0)

    # ---------------------------------------------------------------------------------------------
    def _process_markers(self, fr: MarkerFrame) -> bool:
        raw = fr.positions
        x = raw * self._scale if self._scale != 1.0 else raw
        seen = np.isfinite(x).all(axis=1)
        self.missing = int(len(seen) - seen.sum())
        if self._want_neutral:
            # the first complete frame; for a tracker that never sees some markers (no irises, say), after
            # NEUTRAL_WAIT incomplete frames the next with half of them, the rest taking their first sample later
            k = len(seen)
            if self.missing and not (self._neutral_tries >= NEUTRAL_WAIT and seen.sum() >= max(3, k // 2)):
                self._neutral_tries += 1
                self._extra_drops["no_neutral"] += 1
                return False
            self.neutral = x.copy()
            self._neutral_raw = raw.copy()
            self._neutral_missing = ~seen
            self._want_neutral = False
            self._neutral_tries = 0
            if self.filter is not None:
                self.filter.reset()
            if self.solver is not None:
                self.solver.reset()
            self._record_neutral(fr)
        if self.neutral is None:
            self._extra_drops["no_neutral"] += 1
            return False
        if self._neutral_missing.any():
            fill = self._neutral_missing & seen
            if fill.any():
                self.neutral[fill] = x[fill]
                self._neutral_raw[fill] = raw[fill]
                self._neutral_missing &= ~fill
                self._record_neutral(fr)
        xf = self.filter.step(x, fr.time) if self.filter is not None else x
        left = ~np.isfinite(xf).all(axis=1)
        self.left_out = int(left.sum())
        head = None
        if len(self._stable):
            head, xf = self._stabilise(xf)
        e = self._ekd
        np.subtract(xf, self.neutral, out=e)
        if self.linear is not None:
            e[:] = e @ self.linear.T
        e *= self._gains
        t0 = time.perf_counter_ns()
        if self._subbanks is not None:
            ev = self.character.solve_displacements(e) if self._virtual is not None else e
            w, results = self._subbanks.solve(ev.ravel(), self.character.solve_binding().names, dims=self.dims)
            status = max(r.status for r in results) if results else 0
        else:
            ev = self._e if self._virtual is None else self.character.solve_displacements(e).ravel()
            res = self.solver.solve(ev)
            w, status = res.weights, res.status
        self._solve_us.add((time.perf_counter_ns() - t0) / 1000.0)
        self.last_status = status
        if self.rig is not None:
            w = self._rig(w, e if self.dims == 3 else np.concatenate([e, np.zeros((len(e), 1))], axis=1))
        self._publish(fr, w, head, raw, e)
        return True

    def _rig(self, w: np.ndarray, disp: np.ndarray | None) -> np.ndarray:
        """Solved weights -> face weights (eyelids applied) then each accessory's, in ``out_names`` order."""
        out = self.rig.evaluate(w, disp)
        buf = self._out
        nf = len(out.face)
        buf[:nf] = out.face
        pos = nf
        for name, b in self._acc:
            buf[pos:pos + b.n_expressions] = out.accessories[name]
            pos += b.n_expressions
        return buf

    def _record_neutral(self, fr) -> None:
        if self.recorder is not None:
            self.recorder.append_meta({"neutral": self._neutral_raw, "frame": fr.frame, "time": self.recorder.now()})

    def _stabilise(self, xf: np.ndarray):
        from ..stabilise import kabsch

        idx = self._stable
        ok = np.isfinite(xf[idx]).all(axis=1) & np.isfinite(self.neutral[idx]).all(axis=1)
        if ok.sum() < 3:
            head = self._head  # hold the last pose
        else:
            R, t = kabsch(self.neutral[idx][ok], xf[idx][ok])
            head = np.eye(4)
            head[:3, :3], head[:3, 3] = R, t
            self._head = head
        if head is None:
            return None, xf
        R, t = head[:3, :3], head[:3, 3]
        return head, (xf - t) @ R  # the inverse motion: back to the neutral head frame

    def _process_weights(self, fr: WeightFrame) -> bool:
        w = self._wsolve
        np.matmul(self._arkit, fr.weights, out=w)
        if self._solve_lo is not None:
            np.clip(w, self._solve_lo, self._solve_hi, out=w)
        if self.rig is not None:
            w = self._rig(w, None)
        self.missing = self.left_out = 0
        self.last_status = 0
        self._publish(fr, w, fr.head, None, None)
        return True

    def _publish(self, fr, w: np.ndarray, head, raw, e) -> None:
        self.solved += 1  # counted first: a receiver that reads stats() on a reply sees this frame
        self._last_weights = w
        if self.osc is not None:
            self.osc.send_weights(fr.frame, fr.time, w)
        if self.vmc is not None:
            self.vmc.send_weights(w)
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
                                   if self._solve_us.n else 0.0})

    @property
    def weights(self) -> np.ndarray:
        """The last published weights (N_out,), float64."""
        return np.array(self._last_weights)
