"""`facebank live --view`: the viewer's bound sliders and gains reach the running live solve."""

from __future__ import annotations

import time
import warnings

import numpy as np
import pytest

from facebank.demo import build_demo


@pytest.fixture(scope="module")
def demo():
    return build_demo(frames=10)


def test_viewer_bounds_and_gains_drive_the_live_solve(demo):
    from pythonosc.udp_client import SimpleUDPClient

    from facebank.live.server import LiveServer
    from facebank.viewer import start_viewer

    holder = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        viewer = start_viewer(demo.bank, demo.binding, port=0, marker_map=demo.marker_map,
                              on_message=lambda m: holder["live"].on_feed_message(m))
        live = holder["live"] = LiveServer(demo.bank, demo.marker_map, listen=("127.0.0.1", 0), neutral_frames=1, vmc=None,
                                           osc=None, feed=viewer, filter="none",
                                           neutral=demo.binding.points(demo.bank.neutral))
    viewer.set_hello(live.hello())
    viewer.session.on_bounds(lambda lo, hi: live.set_bounds(lo, hi))
    viewer.session.on_gains(lambda gains: live.set_gains(gains))
    live.start()
    j = demo.bank.index("jawOpen")
    p0 = demo.binding.points(demo.bank.neutral)
    target = p0 + demo.binding.points(demo.bank.deltas[j]) * 0.6
    client = SimpleUDPClient(*live.address)
    frame = [0]

    def solve_now():
        frame[0] += 1
        before = live.solved
        client.send_message("/facebank/frame", [frame[0], frame[0] / 60, *target.astype(float).ravel()])
        t_end = time.monotonic() + 10
        while live.solved == before and time.monotonic() < t_end:
            time.sleep(0.005)
        return live.weights[j]

    try:
        assert abs(solve_now() - 0.6) < 0.02
        viewer.session.set_bounds("jawOpen", hi=0.25)  # the slider
        assert abs(solve_now() - 0.25) < 1e-9
        viewer.session.set_bounds("jawOpen", hi=1.0)
        gains = np.ones((demo.binding.n_markers, 3)) * 0.5  # every marker attenuated by half
        live.set_gains(gains)
        assert abs(solve_now() - 0.3) < 0.02
    finally:
        live.stop()
        viewer.stop()
