"""OSC outputs of the live server: VMC blendshapes to an avatar app, and plain ``/facebank/weights``.

Both packets are laid out once, when the output is built; each frame writes the values into the
prepared bytes (one NumPy scatter) and sends one datagram, so the hot path neither formats strings nor
allocates per shape.

* VMC (Virtual Motion Capture protocol, default 127.0.0.1:39539): one OSC bundle holding
  ``/VMC/Ext/Blend/Val s name, f value`` per shape then ``/VMC/Ext/Blend/Apply``, sent as one UDP
  datagram (the VMC reference sender bundles the same way). ``bundle=False`` sends each message as its
  own datagram instead, for receivers that do not read bundles.
* ``/facebank/confidence i frame, f seen, f residual, s held`` after each frame's weights: the share of
  markers seen, the marker residual (model units) and the expressions held (``;``-separated).
* ``/facebank/weights i frame, d time, f w_0 ... f w_{N-1}``: every weight in the bank's order; ``time``
  is the input frame's own time (the sender's clock), so a receiver can measure latency against it.

Values go out as float32 (OSC ``f``).
"""

from __future__ import annotations

import socket
import struct
from typing import Sequence

import numpy as np

from ..errors import FacebankError

__all__ = ["VmcOutput", "WeightsOutput", "parse_hostport"]


def parse_hostport(text: str, default_host: str = "127.0.0.1", *, what: str = "address") -> tuple[str, int]:
    """``"HOST:PORT"``, ``":PORT"`` or ``"PORT"`` -> (host, port)."""
    s = str(text).strip()
    host, sep, port = s.rpartition(":")
    if not sep:
        host, port = "", s
    host = host.strip("[]") or default_host
    try:
        p = int(port)
    except ValueError:
        raise FacebankError(f"{what}: expected HOST:PORT, got {text!r}") from None
    if not 0 <= p <= 65535:
        raise FacebankError(f"{what}: port must be 0..65535, got {p}")
    return host, p


def _pad(b: bytes) -> bytes:
    return b + b"\0" * (4 - len(b) % 4)


class _Udp:
    def __init__(self, host: str, port: int) -> None:
        self.address = (host, int(port))
        try:
            info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        except socket.gaierror as exc:
            raise FacebankError(f"output {host}:{port}: cannot resolve host ({exc.strerror})") from None
        self._sock = socket.socket(info[0], socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._dest = info[4]
        self.sent = 0
        self.errors = 0  # datagrams the kernel refused (no receiver yet, buffer full): not fatal

    def send(self, data) -> None:
        try:
            self._sock.sendto(data, self._dest)
            self.sent += 1
        except OSError:
            self.errors += 1

    def close(self) -> None:
        self._sock.close()


class VmcOutput(_Udp):
    """``/VMC/Ext/Blend/Val`` per shape + ``/VMC/Ext/Blend/Apply`` to ``host:port``.

    Parameters
    ----------
    names : sequence of N str
        Blendshape names as the receiver knows them (``facebank.names.to_arkit`` for "perfect sync").
    host, port : where to send (default 127.0.0.1:39539)
    bundle : bool
        One bundle datagram a frame (default), or N + 1 datagrams.
    """

    def __init__(self, names: Sequence[str], host: str = "127.0.0.1", port: int = 39539, *,
                 bundle: bool = True) -> None:
        super().__init__(host, port)
        self.names = tuple(names)
        self.bundle = bool(bundle)
        addr = _pad(b"/VMC/Ext/Blend/Val") + _pad(b",sf")
        msgs = [addr + _pad(n.encode("utf-8")) + b"\0\0\0\0" for n in self.names]
        apply = _pad(b"/VMC/Ext/Blend/Apply") + _pad(b",")
        if self.bundle:
            parts = [b"#bundle\0" + struct.pack(">Q", 1)]  # timetag 1 = immediately
            offsets = []
            pos = 16
            for m in msgs:
                parts.append(struct.pack(">i", len(m)) + m)
                offsets.append(pos + 4 + len(m) - 4)
                pos += 4 + len(m)
            parts.append(struct.pack(">i", len(apply)) + apply)
            self._packet = bytearray(b"".join(parts))
            self._offsets = np.asarray(offsets, dtype=np.int64)
        else:
            self._msgs = [bytearray(m) for m in msgs]
            self._apply = apply
        self._idx = (self._offsets[:, None] + np.arange(4)).ravel() if self.bundle else None
        self._u8 = np.frombuffer(self._packet, dtype=np.uint8) if self.bundle else None
        self._vals = np.zeros(len(self.names), dtype=">f4")

    def send_weights(self, weights: np.ndarray) -> None:
        """Send one frame: weights (N,) in ``names`` order."""
        self._vals[:] = weights
        if self.bundle:
            self._u8[self._idx] = self._vals.view(np.uint8)
            self.send(self._packet)
        else:
            raw = self._vals.tobytes()
            for i, m in enumerate(self._msgs):
                m[-4:] = raw[4 * i:4 * i + 4]
                self.send(m)
            self.send(self._apply)


class WeightsOutput(_Udp):
    """``/facebank/weights i frame, d time, f * N`` to ``host:port``."""

    def __init__(self, n: int, host: str = "127.0.0.1", port: int = 39539) -> None:
        super().__init__(host, port)
        head = _pad(b"/facebank/weights") + _pad(b",id" + b"f" * int(n))
        self._head = len(head)
        self._packet = bytearray(head + bytes(12 + 4 * int(n)))
        self._vals = np.frombuffer(self._packet, dtype=">f4", count=int(n), offset=self._head + 12)

    def send_weights(self, frame: int, time: float, weights: np.ndarray) -> None:
        """Send one frame: its number, its time (seconds, the input's clock) and the weights (N,)."""
        struct.pack_into(">id", self._packet, self._head, frame, time)
        self._vals[:] = weights
        self.send(self._packet)

    _CONF = _pad(b"/facebank/confidence") + _pad(b",iffs")

    def send_confidence(self, frame: int, seen: float, residual: float, held: Sequence[str]) -> None:
        """``/facebank/confidence i frame, f seen, f residual, s held``: the share of markers seen, the
        marker residual (model units; NaN without markers) and the held expressions, ``;``-separated."""
        body = struct.pack(">iff", int(frame), float(seen), float(residual))
        self.send(self._CONF + body + _pad(";".join(held).encode()))
