"""OSC outputs of the live server: VMC blendshapes to an avatar app, and plain ``/facebank/weights``.

Both packets are laid out once, when the output is built; each frame writes the values into the
prepared bytes (one NumPy scatter) and sends one datagram, so the hot path neither formats strings nor
allocates per shape.

* VMC (Virtual Motion Capture protocol, default 127.0.0.1:39539): one OSC bundle holding
  ``/VMC/Ext/Blend/Val s name, f value`` per shape, ``/VMC/Ext/Bone/Pos s name, f px py pz qx qy qz qw``
  for the bones ``Head``, ``LeftEye`` and ``RightEye``, then ``/VMC/Ext/Blend/Apply``, sent as one UDP
  datagram (the VMC reference sender bundles the same way). ``bundle=False`` sends each message as its
  own datagram instead, for receivers that do not read bundles. Bones are in Unity's frame, as VMC is:
  left-handed, +y up, +z the avatar's forward, +x its right; a rotation R in facebank's bank frame
  (right-handed, +y up, +z out of the face, +x the character's left) is mirrored in x, so its quaternion
  (x, y, z, w) goes out as (x, -y, -z, w) (``vmc_quaternion``). A bone's local rotation is sent, its
  position as 0 0 0 (facebank does not know the avatar's bone offsets: in EVMC4U turn "Bone Position
  Synchronize" off, as for iFacialMocap).
* ``/facebank/confidence i frame, f seen, f residual, s held`` after each frame's weights: the share of
  markers seen, the marker residual (model units) and the expressions held (``;``-separated).
* ``/facebank/weights i frame, d time, f w_0 ... f w_{N-1}`` (default 127.0.0.1:39541, its own port):
  every weight in the bank's order; ``time`` is the input frame's own time (the sender's clock), so a
  receiver can measure latency against it.
* Live Link Face (``LiveLinkOutput``, Unreal's Live Link default port 11111): the phone app's packet
  (``facebank.live.protocol.encode_livelink``): 52 ARKit weights in Apple's order, head yaw/pitch/roll
  and the eyes' (from the eyeLook* weights), so Unreal receives facebank as if from an iPhone.

Values go out as float32 (OSC ``f``).
"""

from __future__ import annotations

import math
import socket
import struct
from typing import Sequence

import numpy as np

from ..errors import FacebankError

__all__ = ["VmcOutput", "WeightsOutput", "LiveLinkOutput", "parse_hostport", "vmc_quaternion", "WEIGHTS_PORT",
           "VMC_BONES"]

#: the bones ``VmcOutput.send_frame`` moves, in VMC's (Unity humanoid) names
VMC_BONES = ("Head", "LeftEye", "RightEye")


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


def vmc_quaternion(rotation: np.ndarray) -> np.ndarray:
    """A rotation (3, 3) in facebank's bank frame (right-handed, +y up, +z out of the face, +x the
    character's left) -> its quaternion (4,) x, y, z, w in Unity's (left-handed, +y up, +z forward,
    +x the avatar's right), w >= 0: the rotation mirrored in x, M R M with M = diag(-1, 1, 1)."""
    return _unity(_quaternion(np.asarray(rotation, dtype=np.float64)[:3, :3].tolist()))


def _quaternion(r: list) -> tuple[float, float, float, float]:
    """A rotation as nested lists (3 x 3) -> x, y, z, w (Shepperd: from the largest of the four squared
    components, so no branch divides by ~0); plain floats: this runs per frame."""
    tr = r[0][0] + r[1][1] + r[2][2]
    k = max(range(4), key=(tr, r[0][0], r[1][1], r[2][2]).__getitem__)
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        return (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s, s / 4
    if k == 1:
        s = 2.0 * math.sqrt(max(1.0 + r[0][0] - r[1][1] - r[2][2], 0.0))
        return s / 4, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s, (r[2][1] - r[1][2]) / s
    if k == 2:
        s = 2.0 * math.sqrt(max(1.0 - r[0][0] + r[1][1] - r[2][2], 0.0))
        return (r[0][1] + r[1][0]) / s, s / 4, (r[1][2] + r[2][1]) / s, (r[0][2] - r[2][0]) / s
    s = 2.0 * math.sqrt(max(1.0 - r[0][0] - r[1][1] + r[2][2], 0.0))
    return (r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, s / 4, (r[1][0] - r[0][1]) / s


def _unity(q) -> np.ndarray:
    """A quaternion x, y, z, w in the bank frame -> Unity's (mirrored in x: x, -y, -z, w), unit, w >= 0."""
    x, y, z, w = q
    n = math.sqrt(x * x + y * y + z * z + w * w)
    n = -n if w < 0 else n
    return np.array([x / n, -y / n, -z / n, w / n])


class VmcOutput(_Udp):
    """``/VMC/Ext/Blend/Val`` per shape, ``/VMC/Ext/Bone/Pos`` for the head and eyes, then
    ``/VMC/Ext/Blend/Apply``, to ``host:port``.

    Parameters
    ----------
    names : sequence of N str or None
        The name each weight goes out under, as the receiver knows it (``facebank.names.arkit_send_names``
        for "perfect sync"). None: the weight is not sent. A name given several times (``browInnerUp`` for
        browInnerUp_L and _R) is sent once, its value combined by ``facebank.names.merge_matrix`` (the
        mean): a receiver keeps one value per name.
    host, port : where to send (default 127.0.0.1:39539)
    bundle : bool
        One bundle datagram a frame (default), or one datagram per message.

    ``names`` (after the merge) holds the names sent, in order.
    """

    def __init__(self, names: Sequence[str | None], host: str = "127.0.0.1", port: int = 39539, *,
                 bundle: bool = True) -> None:
        from ..names import merge_matrix

        super().__init__(host, port)
        given = tuple(names)
        self.names, m = merge_matrix(given)
        identity = len(self.names) == len(given) and self.names == given
        self._merge = None if identity else m
        self.bundle = bool(bundle)
        addr = _pad(b"/VMC/Ext/Blend/Val") + _pad(b",sf")
        msgs = [addr + _pad(n.encode("utf-8")) + b"\0\0\0\0" for n in self.names]
        apply = _pad(b"/VMC/Ext/Blend/Apply") + _pad(b",")
        bone = _pad(b"/VMC/Ext/Bone/Pos") + _pad(b",sfffffff")
        # the bones' messages, 7 big-endian floats at the end of each, written per frame
        self._bones = [bytearray(bone + _pad(n.encode()) + bytes(28)) for n in VMC_BONES]
        self._bone_vals = [np.frombuffer(b, dtype=">f4", count=7, offset=len(b) - 28) for b in self._bones]
        if self.bundle:
            parts = [b"#bundle\0" + struct.pack(">Q", 1)]  # timetag 1 = immediately
            offsets = []
            pos = 16
            for m in msgs:
                parts.append(struct.pack(">i", len(m)) + m)
                offsets.append(pos + 4 + len(m) - 4)
                pos += 4 + len(m)
            self._packet = bytearray(b"".join(parts))
            self._offsets = np.asarray(offsets, dtype=np.int64)
            self._apply = struct.pack(">i", len(apply)) + apply
            self._bone_sizes = [struct.pack(">i", len(b)) for b in self._bones]
        else:
            self._msgs = [bytearray(m) for m in msgs]
            self._apply = apply
        self._idx = (self._offsets[:, None] + np.arange(4)).ravel() if self.bundle else None
        self._u8 = np.frombuffer(self._packet, dtype=np.uint8) if self.bundle else None
        self._vals = np.zeros(len(self.names), dtype=">f4")

    def send_weights(self, weights: np.ndarray) -> None:
        """Send one frame of blend shapes only: weights (N,) in the order of the ``names`` given."""
        self.send_frame(weights)

    def send_frame(self, weights: np.ndarray, head: np.ndarray | None = None,
                   eyes: np.ndarray | None = None) -> None:
        """Send one frame: weights (N,) in the order of the ``names`` given; ``head`` the head's rotation
        (3, 3) or pose (4, 4, its rotation part is sent) and ``eyes`` (2, 4) the left and right eyes'
        quaternions x, y, z, w (``facebank.rig.Gaze.quaternions``), in facebank's bank frame (see the
        module docstring); None: that bone is not sent."""
        self._vals[:] = weights if self._merge is None else self._merge @ weights
        rots = []
        if head is not None:
            rots.append((0, vmc_quaternion(head)))
        if eyes is not None:
            e = np.asarray(eyes, dtype=np.float64).tolist()
            rots += [(1, _unity(e[0])), (2, _unity(e[1]))]
        for b, q in rots:
            self._bone_vals[b][3:] = q
        if self.bundle:
            self._u8[self._idx] = self._vals.view(np.uint8)
            if not rots:
                self.send(self._packet + self._apply)
                return
            parts = [self._packet]
            for b, _ in rots:
                parts += [self._bone_sizes[b], self._bones[b]]
            parts.append(self._apply)
            self.send(b"".join(parts))
        else:
            raw = self._vals.tobytes()
            for i, m in enumerate(self._msgs):
                m[-4:] = raw[4 * i:4 * i + 4]
                self.send(m)
            for b, _ in rots:
                self.send(self._bones[b])
            self.send(self._apply)


#: the default port of ``/facebank/weights``: its own, so a VMC receiver never gets both streams
WEIGHTS_PORT = 39541


class WeightsOutput(_Udp):
    """``/facebank/weights i frame, d time, f * N`` to ``host:port`` (default 127.0.0.1:39541)."""

    def __init__(self, n: int, host: str = "127.0.0.1", port: int = WEIGHTS_PORT) -> None:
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


class LiveLinkOutput(_Udp):
    """Live Link Face packets to ``host:port`` (Unreal's Live Link Face source listens on 11111).

    The packet ``--input livelink`` reads (``facebank.live.protocol``): version 6, device id, subject,
    i32 frame, f32 sub-frame, i32 fps numerator, i32 denominator 1, u8 61, then 61 float32: the 52 ARKit
    weights in Apple's order, head yaw, pitch, roll and both eyes' yaw, pitch, roll (radians; the eyes
    are sent as 0: their motion is in the eyeLook* weights).

    Parameters
    ----------
    names : sequence of N str
        The published weights' names (the bank's); each ARKit name gets the mean of the names that map
        onto it (``facebank.names.alias_matrix``: browInnerUp = mean of browInnerUp_L and _R); an ARKit
        name no bank name drives is 0.
    host, port : where to send
    fps : int
        The nominal rate written in the packet; a frame at time t (seconds) goes out as frame
        floor(t * fps) + sub-frame, so the receiver's time (frame + sub) / fps is t.
    subject : str
        The Live Link subject name Unreal shows.
    """

    def __init__(self, names: Sequence[str], host: str = "127.0.0.1", port: int = 11111, *, fps: int = 60,
                 subject: str = "facebank") -> None:
        from ..names import alias_matrix, arkit_names
        from .protocol import livelink_header

        if isinstance(fps, bool) or int(fps) != fps or fps <= 0:
            raise FacebankError(f"livelink output: fps must be a positive integer, got {fps!r}")
        super().__init__(host, port)
        self.fps = int(fps)
        self._m = alias_matrix(list(names), list(arkit_names()))
        self.unused = tuple(n for j, n in enumerate(names) if not self._m[:, j].any())
        head = livelink_header(subject=subject)
        self._at = len(head)
        self._packet = bytearray(head + bytes(17 + 61 * 4))
        struct.pack_into(">iiB", self._packet, self._at + 8, self.fps, 1, 61)
        self._vals = np.frombuffer(self._packet, dtype=">f4", count=61, offset=self._at + 17)

    def send_frame(self, time: float, weights: np.ndarray, head: np.ndarray | None = None) -> None:
        """Send one frame: its time (seconds), the weights (N,) in ``names`` order and the head pose
        (4, 4) or (3, 3) (its rotation part is sent; None: no rotation)."""
        from .protocol import livelink_angles

        x = float(time) * self.fps
        frame = math.floor(x)
        struct.pack_into(">if", self._packet, self._at, frame, x - frame)
        self._vals[:52] = self._m @ weights
        self._vals[52:55] = (0.0, 0.0, 0.0) if head is None else livelink_angles(np.asarray(head)[:3, :3])
        self.send(self._packet)
