"""The WebSocket feed of the browser viewer: hello, frames, origins, client messages."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from facebank.live.wsfeed import WeightFeed

connect = pytest.importorskip("websockets.sync.client").connect
InvalidStatus = pytest.importorskip("websockets.exceptions").InvalidStatus


def _recv(ws, timeout=5.0) -> dict:
    return json.loads(ws.recv(timeout=timeout))


@pytest.fixture
def feed():
    f = WeightFeed("127.0.0.1", 0).start()
    yield f
    f.stop()


def test_port_zero_picks_a_free_port(feed):
    assert feed.port > 0
    assert feed.url == f"ws://127.0.0.1:{feed.port}"


def test_hello_on_connect_and_to_connected_clients(feed):
    feed.set_hello({"type": "hello", "names": ["a", "b"], "lo": [0, 0], "hi": [1, 1], "markers": [], "rate": 60.0})
    with connect(feed.url) as ws:
        hello = _recv(ws)
        assert hello["type"] == "hello" and hello["names"] == ["a", "b"]
        feed.set_hello({"type": "hello", "names": ["c"], "lo": [0], "hi": [1], "markers": [], "rate": 30.0})
        again = _recv(ws)
        assert again["names"] == ["c"] and again["rate"] == 30.0


def test_publish_reaches_a_client_with_numpy_and_nan(feed):
    feed.set_hello({"type": "hello", "names": ["a", "b"]})
    with connect(feed.url) as ws:
        assert _recv(ws)["type"] == "hello"
        feed.publish({"type": "frame", "frame": 7, "time": 0.5, "weights": np.array([0.25, np.nan]),
                      "head": None, "markers": None, "solve_us": 3.5})
        msg = _recv(ws)
        assert msg == {"type": "frame", "frame": 7, "time": 0.5, "weights": [0.25, None], "head": None,
                       "markers": None, "solve_us": 3.5}


def test_slow_client_gets_the_newest_frame_only(feed):
    with connect(feed.url) as ws:
        for i in range(2000):
            feed.publish({"type": "frame", "frame": i, "weights": [i]})
        deadline = time.monotonic() + 5
        last, n = -1, 0
        while time.monotonic() < deadline and last != 1999:
            msg = _recv(ws)
            assert msg["frame"] > last  # never out of order
            last, n = msg["frame"], n + 1
        assert last == 1999
        assert n < 2000  # frames were skipped rather than queued


def test_foreign_origin_is_rejected_with_403(feed):
    with pytest.raises(InvalidStatus) as info:
        connect(feed.url, origin="http://evil.example:8000", open_timeout=5)
    assert info.value.response.status_code == 403
    assert feed.stats["rejected_origin"] == 1


@pytest.mark.parametrize("origin", [None, "http://127.0.0.1:8000", "http://localhost:5173", "http://localhost"])
def test_same_host_origins_are_accepted(feed, origin):
    with connect(feed.url, origin=origin, open_timeout=5) as ws:
        feed.publish({"type": "frame", "frame": 1})
        assert _recv(ws)["frame"] == 1


def test_allowed_origins_list():
    with WeightFeed("127.0.0.1", 0, allowed_origins=["http://studio.example:8000"]) as f:
        with connect(f.url, origin="http://studio.example:8000", open_timeout=5):
            pass
        with pytest.raises(InvalidStatus):
            connect(f.url, origin="http://127.0.0.1:8000", open_timeout=5)


def test_on_message_reply_and_bad_messages():
    seen = []

    def handler(msg):
        seen.append(msg)
        if msg["type"] == "gain":
            return {"type": "ack", "gain": msg["value"]}
        if msg["type"] == "boom":
            raise RuntimeError("handler bug")
        return None

    with WeightFeed("127.0.0.1", 0, on_message=handler) as f:
        with connect(f.url) as ws:
            ws.send("not json")
            ws.send(json.dumps([1, 2]))
            ws.send(json.dumps({"type": "boom"}))
            ws.send(json.dumps({"type": "mask", "names": ["a"]}))
            ws.send(json.dumps({"type": "gain", "value": 2.0}))
            assert _recv(ws) == {"type": "ack", "gain": 2.0}
        assert [m["type"] for m in seen] == ["boom", "mask", "gain"]
        assert f.stats["bad_message"] == 2 and f.stats["handler_error"] == 1


def test_port_in_use_is_a_clear_error(feed):
    from facebank.errors import FacebankError

    with pytest.raises(FacebankError, match=f"cannot listen on 127.0.0.1:{feed.port}"):
        WeightFeed("127.0.0.1", feed.port).start()


def test_stop_is_idempotent_and_closes_clients():
    f = WeightFeed("127.0.0.1", 0).start()
    with connect(f.url) as ws:
        f.stop()
        f.stop()
        with pytest.raises(Exception):
            ws.recv(timeout=5)
