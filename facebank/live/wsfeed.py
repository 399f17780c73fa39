"""The WebSocket feed: solved weights (and head pose, markers) pushed to the browser viewer.

The live server calls ``publish`` once a frame from its own thread; an asyncio loop in a background
thread fans the newest message out to every connected client. A slow client is never queued for: it
skips to the newest frame when it can take one, so memory stays bounded whatever the rate.

Wire format (JSON text messages), server -> client::

    {"type": "hello", "names": [N], "lo": [N], "hi": [N], "markers": [K names], "rate": float, ...}
    {"type": "frame", "frame": int, "time": float, "weights": [N], "head": [16] row-major 4x4 or null,
     "markers": [[x, y, z], ...] or null, "solve_us": float}

client -> server: any JSON object with a ``"type"`` goes to ``on_message``; a dict it returns is sent
back to that client. NaN and infinities go out as ``null`` (browsers reject bare NaN in JSON);
NumPy arrays and scalars are accepted in messages and sent as lists and numbers.
"""

from __future__ import annotations

import asyncio
import collections
import json
import math
import re
import threading
from typing import Any, Callable, Sequence

from ..errors import FacebankError

__all__ = ["WeightFeed", "encode"]

#: largest client message accepted (bytes); a viewer sends small control objects
MAX_CLIENT_MESSAGE = 64 * 1024
#: replies waiting for one client before the oldest are dropped
MAX_REPLIES = 64


def _plain(obj: Any) -> Any:
    """NumPy arrays/scalars -> lists/numbers, non-finite floats -> None, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    tolist = getattr(obj, "tolist", None)
    if tolist is not None:  # numpy array or scalar
        return _plain(tolist())
    return obj


def encode(message: dict) -> str:
    """One message as strict JSON text (no NaN/Infinity tokens)."""
    try:
        return json.dumps(message, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError):
        return json.dumps(_plain(message), allow_nan=False, separators=(",", ":"))


def _same_host_patterns(host: str) -> list:
    hosts = {"127.0.0.1", "localhost", "[::1]"}
    if host and host not in ("0.0.0.0", "::", ""):
        hosts.add(f"[{host}]" if ":" in host and not host.startswith("[") else host)
    alt = "|".join(re.escape(h) for h in sorted(hosts))
    return [re.compile(rf"https?://(?:{alt})(?::\d{{1,5}})?/?", re.IGNORECASE)]


class _Client:
    __slots__ = ("ws", "wake", "sent_seq", "hello_seq", "replies")

    def __init__(self, ws) -> None:
        self.ws = ws
        self.wake = asyncio.Event()
        self.sent_seq = 0      # seq of the last frame sent to this client
        self.hello_seq = 0     # seq of the last hello sent
        self.replies: collections.deque[str] = collections.deque(maxlen=MAX_REPLIES)


class WeightFeed:
    """A WebSocket server that streams the newest frame to every client.

    Parameters
    ----------
    host, port : str, int
        Where to listen; 127.0.0.1 by default. Port 0 picks a free port (read ``port`` after ``start``).
    allowed_origins : sequence of str, optional
        Accepted ``Origin`` headers, exactly as browsers send them (``"http://studio.local:8000"``);
        ``"*"`` accepts any origin. None (default) accepts same-host pages only: no Origin header
        (non-browser clients), or ``http(s)://127.0.0.1:*``, ``localhost:*`` or ``<host>:*``.
        Others get HTTP 403.
    on_message : callable, optional
        Called in the feed thread with each JSON object (having a ``"type"``) a client sends; a dict it
        returns is sent back to that client. Exceptions it raises are counted, not propagated.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *,
                 allowed_origins: Sequence[str] | None = None,
                 on_message: Callable[[dict], dict | None] | None = None) -> None:
        port = int(port)
        if not 0 <= port <= 65535:
            raise FacebankError(f"WebSocket feed: port must be 0..65535, got {port}")
        self._host = host
        self._req_port = port
        self._port = port
        if allowed_origins is None:
            self._origins: list | None = _same_host_patterns(host)
            self._any_origin = False
        else:
            allowed = [str(o) for o in allowed_origins]
            self._any_origin = "*" in allowed
            self._origins = [o.rstrip("/") for o in allowed if o != "*"]
        self._on_message = on_message
        self._lock = threading.Lock()
        self._latest: dict | None = None   # newest published frame (not yet encoded)
        self._latest_seq = 0
        self._latest_text = ""
        self._encoded_seq = 0
        self._hello: dict | None = None
        self._hello_text: str | None = None
        self._hello_seq = 0
        self._wake_pending = False
        self._clients: set[_Client] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server = None
        self._stopped: asyncio.Event | None = None
        self._broadcast_wake: asyncio.Event | None = None
        #: counters: clients accepted / rejected (origin), frames published, frames skipped by slow
        #: clients, client messages handled / dropped (not JSON, no type, too big, handler error)
        self.stats = collections.Counter()

    # ---- properties
    @property
    def port(self) -> int:
        """The port listened on (the real one after ``start`` with port 0)."""
        return self._port

    @property
    def url(self) -> str:
        """``ws://HOST:PORT`` of the feed."""
        host = f"[{self._host}]" if ":" in self._host else self._host
        return f"ws://{host}:{self._port}"

    @property
    def n_clients(self) -> int:
        return len(self._clients)

    # ---- lifecycle
    def start(self) -> "WeightFeed":
        """Start listening in a background thread; returns self once the socket is bound."""
        if self._thread is not None:
            return self
        ready = threading.Event()
        error: list[BaseException] = []
        self._thread = threading.Thread(target=self._run, args=(ready, error), name="facebank-wsfeed",
                                        daemon=True)
        self._thread.start()
        ready.wait(10.0)
        if error:
            self._thread.join(2.0)
            self._thread = None
            exc = error[0]
            raise FacebankError(f"WebSocket feed: cannot listen on {self._host}:{self._req_port} "
                                f"({getattr(exc, 'strerror', None) or exc})") from None
        if not ready.is_set():
            raise FacebankError(f"WebSocket feed: {self._host}:{self._req_port} did not start within 10 s")
        return self

    def stop(self) -> None:
        """Close every client and stop listening (idempotent)."""
        loop, thread = self._loop, self._thread
        if loop is None or thread is None:
            return
        try:
            loop.call_soon_threadsafe(self._stopped.set)  # type: ignore[union-attr]
        except RuntimeError:  # loop already closed
            pass
        thread.join(10.0)
        self._thread = None
        self._loop = None

    def __enter__(self) -> "WeightFeed":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- publishing (any thread)
    def set_hello(self, message: dict) -> None:
        """The message sent to each client on connect; also sent now to the connected ones."""
        text = encode(dict(message))
        with self._lock:
            self._hello = dict(message)
            self._hello_text = text
            self._hello_seq += 1
        self._kick()

    def publish(self, message: dict) -> None:
        """Offer the newest frame to every client. Thread-safe and non-blocking: the message is encoded
        once, in the feed thread, and a client still busy with an older frame skips to this one."""
        with self._lock:
            self._latest = message
            self._latest_seq += 1
            self.stats["published"] += 1
        self._kick()

    def _kick(self) -> None:
        # one wake-up per burst: publish at 1 kHz costs one call_soon_threadsafe while the loop is busy
        loop = self._loop
        if loop is None or self._wake_pending:
            return
        self._wake_pending = True
        try:
            loop.call_soon_threadsafe(self._on_kick)
        except RuntimeError:
            self._wake_pending = False

    def _on_kick(self) -> None:
        self._wake_pending = False
        for c in self._clients:
            c.wake.set()

    # ---- the loop thread
    def _run(self, ready: threading.Event, error: list) -> None:
        loop = asyncio.new_event_loop()
        try:
            loop.run_until_complete(self._main(ready, error))
        except BaseException as exc:  # noqa: BLE001 - reported to start()
            if not ready.is_set():
                error.append(exc)
                ready.set()
        finally:
            try:
                loop.run_until_complete(loop.shutdown_asyncgens())
            finally:
                loop.close()

    async def _main(self, ready: threading.Event, error: list) -> None:
        from websockets.asyncio.server import serve

        self._stopped = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        try:
            server = await serve(self._handler, self._host, self._req_port,
                                 process_request=self._check_origin, max_size=MAX_CLIENT_MESSAGE,
                                 max_queue=4, compression=None, write_limit=2 ** 16)
        except BaseException as exc:  # noqa: BLE001
            self._loop = None
            error.append(exc)
            ready.set()
            return
        self._server = server
        self._port = server.sockets[0].getsockname()[1] if server.sockets else self._req_port
        ready.set()
        try:
            await self._stopped.wait()
        finally:
            self._loop = None
            server.close()
            try:
                await asyncio.wait_for(server.wait_closed(), 5.0)
            except (asyncio.TimeoutError, Exception):  # noqa: BLE001 - shutting down
                pass

    def _check_origin(self, connection, request):
        origin = request.headers.get("Origin")
        if origin is None or self._any_origin:
            return None
        o = origin.rstrip("/")
        for allowed in self._origins or ():
            if (isinstance(allowed, re.Pattern) and allowed.fullmatch(o)) or allowed == o:
                return None
        self.stats["rejected_origin"] += 1
        return connection.respond(403, f"Origin {origin} is not allowed\n")

    async def _handler(self, ws) -> None:
        client = _Client(ws)
        self._clients.add(client)
        self.stats["clients"] += 1
        sender = asyncio.ensure_future(self._sender(client))
        client.wake.set()  # the hello, and the newest frame if any
        try:
            async for raw in ws:
                self._receive(client, raw)
        except Exception:  # noqa: BLE001 - a client vanishing is not an error of the feed
            pass
        finally:
            self._clients.discard(client)
            sender.cancel()
            try:
                await sender
            except BaseException:  # noqa: BLE001
                pass

    def _frame_text(self) -> tuple[int, str]:
        with self._lock:
            seq, msg = self._latest_seq, self._latest
        if seq != self._encoded_seq and msg is not None:
            self._latest_text = encode(msg)  # once per frame, however many clients
            self._encoded_seq = seq
        return self._encoded_seq, self._latest_text

    async def _sender(self, c: _Client) -> None:
        ws = c.ws
        while True:
            await c.wake.wait()
            c.wake.clear()
            while c.replies:
                await ws.send(c.replies.popleft())
            with self._lock:
                hseq, htext = self._hello_seq, self._hello_text
            if htext is not None and hseq != c.hello_seq:
                c.hello_seq = hseq
                await ws.send(htext)
            seq, text = self._frame_text()
            if seq > c.sent_seq and text:
                if c.sent_seq and seq - c.sent_seq > 1:
                    self.stats["skipped"] += seq - c.sent_seq - 1
                c.sent_seq = seq
                await ws.send(text)

    def _receive(self, c: _Client, raw) -> None:
        try:
            msg = json.loads(raw)
        except (ValueError, TypeError):
            self.stats["bad_message"] += 1
            return
        if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
            self.stats["bad_message"] += 1
            return
        self.stats["messages"] += 1
        if self._on_message is None:
            return
        try:
            reply = self._on_message(msg)
        except Exception:  # noqa: BLE001 - a handler bug must not take the feed down
            self.stats["handler_error"] += 1
            return
        if isinstance(reply, dict):
            c.replies.append(encode(reply))
            c.wake.set()
