"""The viewer in a real browser: headless Chromium (Debian's) driven by playwright.

The page must render the demo character (a screenshot region is not blank and changes when a weight
changes), dragging a mask point must change the weights the server reports, and a bound slider must
change the solve. A bank with drawing parts (``tests/eyed_head.py``) shows them apart and turns its
eyes with the gaze weights; a browser without WebGL gets a visible message, not an empty view.
Skipped, with the reason, when playwright or chromium is missing.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import time
import urllib.request
import warnings

import numpy as np
import pytest

# CI sets FACEBANK_REQUIRE_BROWSER=1 where it installed chromium: a missing piece then fails, not skips
_REQUIRED = bool(os.environ.get("FACEBANK_REQUIRE_BROWSER"))
if _REQUIRED:
    import playwright.sync_api as sync_api
else:
    sync_api = pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed "
                                   "(pip install playwright; no browser download is needed)")
CHROMIUM = os.environ.get("FACEBANK_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
if not os.path.exists(CHROMIUM):
    if _REQUIRED:
        raise RuntimeError(f"FACEBANK_REQUIRE_BROWSER is set but there is no chromium at {CHROMIUM}")
    pytest.skip(f"no chromium binary at {CHROMIUM} (apt-get install chromium, or set FACEBANK_CHROMIUM)",
                allow_module_level=True)

ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
        "--disable-component-update", "--disable-sync", "--disable-quic"]


@pytest.fixture(scope="module")
def viewer():
    from facebank.demo import build_demo
    from facebank.viewer import start_viewer

    demo = build_demo(frames=120)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        v = start_viewer(demo.bank, demo.binding, port=0, marker_map=demo.marker_map, take=demo.take)
    yield v
    v.stop()


@pytest.fixture(scope="module")
def playwright():
    with sync_api.sync_playwright() as pw:
        yield pw


def _browser(pw, profile, args=ARGS):
    return pw.chromium.launch_persistent_context(str(profile), executable_path=CHROMIUM, args=args,
                                                headless=True, viewport={"width": 1100, "height": 760})


def _open(ctx, url):
    pg = ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(url)
    assert pg.evaluate("window.facebank.ready") is True, pg.evaluate("window.facebank.state.error")
    pg.wait_for_function("window.facebank.state.renders > 0", timeout=20000)
    pg.errors = errors
    return pg


@pytest.fixture(scope="module")
def browser(playwright, tmp_path_factory):
    ctx = _browser(playwright, tmp_path_factory.mktemp("chromium-profile"))
    yield ctx
    ctx.close()


@pytest.fixture(scope="module")
def page(viewer, browser):
    pg = _open(browser, viewer.url)
    yield pg
    pg.close()


def _state(viewer) -> dict:
    with urllib.request.urlopen(viewer.url + "api/state", timeout=10) as r:
        return json.loads(r.read())


def _post(viewer, msg) -> dict:
    req = urllib.request.Request(viewer.url + "api/message", data=json.dumps(msg).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def _shot(page) -> np.ndarray:
    from matplotlib.image import imread

    box = page.locator("#view").bounding_box()
    clip = {"x": box["x"] + box["width"] * 0.2, "y": box["y"] + box["height"] * 0.1,
            "width": box["width"] * 0.6, "height": box["height"] * 0.8}
    return imread(io.BytesIO(page.screenshot(clip=clip)), format="png")[..., :3] * 255.0


def _wait(pred, timeout=10.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    return pred()


def _neutral(viewer, page):
    n = page.evaluate("window.facebank.state.framesApplied")
    names = viewer.session.bank.names
    _post(viewer, {"type": "weights", "weights": {k: 0.0 for k in names}})
    page.wait_for_function(f"window.facebank.state.framesApplied > {n}", timeout=10000)


def _rendered_after(page, frames_applied):
    # the page renders on demand: wait until a render has drawn the new frame
    page.wait_for_function(f"window.facebank.state.renderedApplied > {frames_applied}", timeout=10000)


def test_page_connects_and_builds_the_panel(page, viewer):
    assert page.errors == []
    assert page.locator(".expr").count() == viewer.session.bank.n_expressions
    assert page.locator(".gain").count() == viewer.session.binding.n_markers
    assert page.evaluate("window.facebank.state.targetIndex.every(i => i >= 0)")
    assert page.locator("#timeline").is_visible()


def test_mesh_renders_and_changes_with_a_weight(page, viewer):
    _neutral(viewer, page)
    page.evaluate("window.facebank.render()")
    page.wait_for_timeout(200)
    a = _shot(page)
    background = np.array([0x15, 0x17, 0x1C], float)
    face = np.abs(a - background).sum(axis=2) > 30
    assert face.mean() > 0.2, "the character covers too little of the view: nothing rendered?"
    assert a[face].std() > 5, "the face is one flat colour: no shading"
    n = page.evaluate("window.facebank.state.framesApplied")
    _post(viewer, {"type": "weights", "weights": {"jawOpen": 1.0}})  # published over the WebSocket
    _rendered_after(page, n)
    page.wait_for_timeout(200)
    b = _shot(page)
    changed = np.abs(a - b).sum(axis=2) > 30
    assert changed.mean() > 0.005, "opening the jaw did not change the picture"
    assert page.evaluate("window.facebank.state.framesReceived") > 0  # it came over the feed


def test_dragging_a_mask_point_changes_the_weights(page, viewer):
    _neutral(viewer, page)
    before = np.array(_state(viewer)["weights"])
    k = viewer.session.binding.names.index("Mouth_L")
    p = page.evaluate(f"window.facebank.screenOf({k})")
    page.mouse.move(p["x"], p["y"])
    page.mouse.down()
    for i in range(1, 11):  # up and out, towards the cheek: a smile
        page.mouse.move(p["x"] + 3 * i, p["y"] - 3 * i)
        page.wait_for_timeout(30)
    page.mouse.up()
    names = viewer.session.bank.names
    assert _wait(lambda: _state(viewer)["weights"][names.index("mouthSmile_L")] > 0.1), \
        "the drag did not pull the mouth corner into a smile"
    page.wait_for_timeout(200)  # the release message
    after = np.array(_state(viewer)["weights"])
    assert np.abs(after - before).max() > 0.1
    assert after[names.index("mouthSmile_L")] > 0.1
    # the page shows what the server solved
    page.wait_for_timeout(300)
    shown = np.array(page.evaluate("Array.from(window.facebank.state.weights)"))
    np.testing.assert_allclose(shown, np.array(_state(viewer)["weights"]), atol=1e-6)


def test_a_bound_slider_changes_the_solve(page, viewer):
    names = viewer.session.bank.names
    w = np.array(_state(viewer)["weights"])
    j = int(np.argmax(w))
    assert w[j] > 0.1, "the drag test leaves a pose to bound"
    page.locator(f'.expr[data-name="{names[j]}"] .hi').fill("0.05")
    st = _wait(lambda: (s := _state(viewer))["hi"][j] == pytest.approx(0.05) and s)
    assert st, "the slider did not reach the server"
    w2 = np.array(st["weights"])
    assert w2[j] <= 0.05 + 1e-9
    assert np.abs(w2 - w).max() > 0.05
    assert viewer.session.solve_mask()[j] <= 0.05 + 1e-9  # the running solve has the bound
    page.locator(f'.expr[data-name="{names[j]}"] .hi').fill("1")
    assert _wait(lambda: _state(viewer)["hi"][j] == 1.0)


def test_timeline_scrub_poses_the_face(page, viewer):
    page.locator("#scrub").fill("60")
    tl = viewer.session.timeline
    st = _wait(lambda: (s := _state(viewer))["frame"] == 60 and s)
    assert st, "scrubbing did not seek the server"
    np.testing.assert_allclose(st["weights"], np.clip(tl.weights[60], viewer.session.lo, viewer.session.hi),
                               atol=1e-9)
    assert page.evaluate("window.facebank.state.frame") == 60


def test_drag_strength_slider_and_mask_keys(page, viewer):
    page.locator("#strength").fill("1.5")  # a log scale: 10 ** 1.5
    st = _wait(lambda: (s := _state(viewer))["drag_strength"] == pytest.approx(10 ** 1.5) and s)
    assert st, "the drag-strength slider did not reach the server"
    assert page.locator("#strengthval").text_content() == "32"
    n = len(_state(viewer)["keys"])
    page.locator("#keytime").fill("")
    page.click("#addmaskkey")
    st = _wait(lambda: len((s := _state(viewer))["keys"]) == n + 1 and s)
    assert st, "the mask-key button did not store a key"
    assert st["keys"][-1]["kind"] == "mask" and len(st["keys"][-1]["mask"]) == viewer.session.binding.n_markers
    assert _wait(lambda: page.locator("#keys .key.mask").count() == 1), "the page does not show the mask key"


# ------------------------------------------------------------------------------- looks, headless

def test_no_webgl_shows_a_message(viewer, playwright, tmp_path):
    # a browser with the 3D APIs off: the page says why the view is empty; the panel still works
    ctx = _browser(playwright, tmp_path / "profile", ARGS + ["--disable-3d-apis"])
    try:
        pg = ctx.new_page()
        pg.goto(viewer.url)
        assert pg.evaluate("window.facebank.ready") is False
        note = pg.locator("#nogl")
        assert note.is_visible()
        assert "No WebGL" in note.text_content() and "--use-gl=swiftshader" in note.text_content()
        assert pg.evaluate("window.facebank.state.webgl") is False
        assert pg.locator(".expr").count() == viewer.session.bank.n_expressions
        assert "no WebGL" in pg.locator("#status").text_content()
        # the panel still follows the session over the feed
        pg.wait_for_function("window.facebank.state.timeline !== null", timeout=10000)
        _post(viewer, {"type": "weights", "weights": {"jawOpen": 0.5}})
        val = pg.locator('.expr[data-name="jawOpen"] .val')
        assert _wait(lambda: val.text_content() == "0.50"), val.text_content()
    finally:
        ctx.close()


def test_the_message_stays_hidden_with_webgl(page):
    assert page.evaluate("window.facebank.state.webgl") is True
    assert not page.locator("#nogl").is_visible()
    # the demo's bank has no parts: one skin, no eyes
    assert page.evaluate("window.facebank.state.looks.parts.map(p => p.kind)") == ["skin"]


@pytest.fixture(scope="module")
def eyed_viewer(tmp_path_factory):
    from eyed_head import write_eyed_head
    from facebank.binding import MarkerEntry, MarkerMap
    from facebank.formats.obj import load_bank
    from facebank.viewer import start_viewer

    bank = load_bank(write_eyed_head(tmp_path_factory.mktemp("eyed") / "head"), use_cache=False)
    p = bank.neutral
    # mask points on the face around the eyes (the grid's vertices at whole centimetres)
    spots = [(-4, 0), (-4, 3), (0, 0), (0, 3), (4, 0), (4, 3), (0, -4)]
    entries = tuple(MarkerEntry(f"m{i}", vertex=int(np.argmin(np.abs(p[:, 0] - x) + np.abs(p[:, 1] - y) + np.abs(p[:, 2]))))
                    for i, (x, y) in enumerate(spots))
    mmap = MarkerMap(markers=entries, units="cm")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        v = start_viewer(bank, mmap.bind(bank), port=0, marker_map=mmap)
    yield v
    v.stop()


def test_parts_drawn_apart_and_eyes_turn_with_the_gaze(eyed_viewer, browser):
    pg = _open(browser, eyed_viewer.url)
    try:
        looks = pg.evaluate("window.facebank.state.looks")
        assert [p["kind"] for p in looks["parts"]] == ["skin", "eye", "eye", "teeth", "hidden"]
        assert looks["gaze"] is not None

        def eyes_shot():  # the face between the mask points around the eyes
            from matplotlib.image import imread

            q = [pg.evaluate(f"window.facebank.screenOf({k})") for k in range(6)]
            x0, x1 = int(min(p["x"] for p in q)) + 3, int(max(p["x"] for p in q)) - 3
            y0, y1 = int(min(p["y"] for p in q)) + 3, int(max(p["y"] for p in q)) - 3
            return imread(io.BytesIO(pg.screenshot()), format="png")[y0:y1, x0:x1, :3] * 255.0

        pg.evaluate("window.facebank.render()")
        pg.wait_for_timeout(200)
        a = eyes_shot()
        assert (a.sum(axis=2) < 250).mean() > 0.002, "no dark pupil in the eye region"
        n = pg.evaluate("window.facebank.state.framesApplied")
        _post(eyed_viewer, {"type": "weights", "weights": {"eyeLookOut_L": 1.0, "eyeLookIn_R": 1.0}})
        _rendered_after(pg, n)
        pg.wait_for_timeout(200)
        yaw = np.radians(30)
        np.testing.assert_allclose(pg.evaluate("window.facebank.state.eyeAngles"), [yaw, 0, yaw, 0], atol=1e-9)
        b = eyes_shot()
        assert (np.abs(a - b).sum(axis=2) > 60).mean() > 0.01, "the eyes did not turn"
        assert pg.errors == []
    finally:
        pg.close()


def test_a_frame_posed_in_the_page_is_saved_and_the_take_solved_again(browser, tmp_path):
    """On a frame of the timeline, a slider poses jawOpen and "Save pose on this frame" writes the poses file;
    the server solves the take again (that frame shows the pose, its neighbours follow) and the page shows the
    posed frame, the frames to pose first and the curves from before."""
    from facebank.demo import build_demo
    from facebank.poses import read_poses
    from facebank.viewer import start_viewer

    demo = build_demo(frames=120)
    path = tmp_path / "poses.toml"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        v = start_viewer(demo.bank, demo.binding, port=0, marker_map=demo.marker_map, take=demo.take,
                         poses_path=path)
    try:
        pg = _open(browser, v.url)
        assert pg.locator("#posing").is_visible() and pg.locator("#topose .key").count() == 8
        plain = v.session.timeline.weights.copy()
        j = demo.bank.index("jawOpen")
        pg.locator("#scrub").fill("50")
        assert _wait(lambda: _state(v)["frame"] == 50), "scrubbing did not seek the server"
        bar = pg.locator('.expr[data-name="jawOpen"] .bar').bounding_box()
        pg.mouse.click(bar["x"] + bar["width"] * 0.9, bar["y"] + bar["height"] / 2)
        assert _wait(lambda: _state(v)["weights"][j] > 0.8), "the slider did not pose the face"
        pg.click("#savepose")
        assert _wait(lambda: path.exists() and v.session.timeline.before is not None), "no pose saved"
        poses = read_poses(path)
        assert [p.frame for p in poses] == [50] and list(poses[0].weights) == ["jawOpen"]
        want = poses[0].weights["jawOpen"]
        assert want == pytest.approx(0.9, abs=0.03)
        w = v.session.timeline.weights
        assert abs(w[50, j] - want) < 0.01 and abs(w[45, j] - plain[45, j]) > 0.05
        assert _wait(lambda: pg.locator("#poses .key.pose").count() == 1), "the page does not show the pose"
        assert pg.evaluate("window.facebank.state.timeline.before !== null")
        assert pg.errors == []
        pg.close()
    finally:
        v.stop()
