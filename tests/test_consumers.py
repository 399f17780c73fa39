"""Real consumers of the exported GLBs: three.js (the vendored copy, GLTFLoader + AnimationMixer) in
headless Chromium on a bare page, and Blender as a Python module (``bpy``, in its own environment).

Each loads the bank GLB and the avatar GLB and compares what it plays — three.js's
``morphTargetInfluences``, Blender's shape keys and fcurves — with the weights CSV, linearly
interpolated, at several times between and on the keys. Skipped with the reason when the consumer is
missing (CI installs it: FACEBANK_REQUIRE_BROWSER makes a missing browser fail).
"""

from __future__ import annotations

import functools
import http.server
import json
import os
import shutil
import threading
import warnings
from pathlib import Path

import numpy as np
import pytest

from facebank.export import export_take
from test_avatar_export import _csv, _read_bank, _take, rich_avatar
from test_gltf import accessor, grid_bank, read_glb

VENDOR = Path(__file__).resolve().parents[1] / "facebank" / "viewer" / "static" / "vendor"
_REQUIRED = bool(os.environ.get("FACEBANK_REQUIRE_BROWSER"))
CHROMIUM = os.environ.get("FACEBANK_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--no-first-run",
        "--disable-component-update", "--disable-sync", "--disable-quic"]

PAGE = """<!doctype html><html><head><meta charset="utf-8">
<script type="importmap">{"imports": {"three": "./vendor/three.module.js", "three/addons/": "./vendor/addons/"}}</script>
<script type="module">
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
// influences of every morphed mesh, by object name and target name, at each of `times`
window.sample = async (url, times) => {
  const gltf = await new GLTFLoader().loadAsync(url);
  const mixer = new THREE.AnimationMixer(gltf.scene);
  const action = mixer.clipAction(gltf.animations[0]);
  action.setLoop(THREE.LoopOnce, 1);  // played once and held: the last key is not wrapped to time 0
  action.clampWhenFinished = true;
  action.play();
  const out = [];
  for (const t of times) {
    mixer.setTime(t);
    const frame = {};
    gltf.scene.traverse((o) => {
      if (o.isMesh && o.morphTargetInfluences) {
        const names = Object.keys(o.morphTargetDictionary);
        frame[o.name] = Object.fromEntries(names.map((n) => [n, o.morphTargetInfluences[o.morphTargetDictionary[n]]]));
      }
    });
    out.push(frame);
  }
  return {frames: out, clips: gltf.animations.map((a) => [a.name, a.duration])};
};
window.ready = true;
</script></head><body></body></html>
"""


def _sync_api():
    if _REQUIRED:
        import playwright.sync_api as api
    else:
        api = pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed")
    if not os.path.exists(CHROMIUM):
        if _REQUIRED:
            pytest.fail(f"FACEBANK_REQUIRE_BROWSER is set but there is no chromium at {CHROMIUM}")
        pytest.skip(f"no chromium binary at {CHROMIUM} (apt-get install chromium, or set FACEBANK_CHROMIUM)")
    return api


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    """``sample(glb, times)`` -> three.js's influences per frame, from a bare page served over HTTP."""
    api = _sync_api()
    www = tmp_path_factory.mktemp("www")
    shutil.copytree(VENDOR, www / "vendor")
    (www / "index.html").write_text(PAGE)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(www))
    handler.log_message = lambda *a, **k: None
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    base = f"http://127.0.0.1:{httpd.server_address[1]}/"
    with api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        page = browser.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(base + "index.html")
        page.wait_for_function("window.ready === true", timeout=20000)

        def sample(glb: Path, times) -> dict:
            name = f"{len(list(www.glob('*.glb')))}_{glb.name}"
            shutil.copy(glb, www / name)
            res = page.evaluate("([u, t]) => window.sample(u, t)", [name, [float(x) for x in times]])
            assert errors == [], errors
            return res

        yield sample
        browser.close()
    httpd.shutdown()


def _probe_times(times: np.ndarray) -> np.ndarray:
    """Key times and midpoints between keys, spread over the take."""
    idx = np.unique(np.linspace(0, len(times) - 2, 7).astype(int))
    return np.sort(np.concatenate([times[idx], (times[idx] + times[idx + 1]) / 2, times[-1:]]))


def _key_times(glb: Path) -> np.ndarray:
    """The take's key times as the GLB stores them (float32): the CSV's ``time`` column is rounded to
    microseconds, which at 50 /s of weight change would already be 2e-5 off between keys."""
    doc, blob = read_glb(glb)
    anim = doc["animations"][-1]
    return accessor(doc, blob, anim["samplers"][0]["input"])[:, 0].astype(np.float64)


def _expected(csv: Path, glb: Path, at: np.ndarray) -> dict[str, np.ndarray]:
    """The CSV's weights, linearly interpolated at ``at`` between the GLB's key times."""
    names, t, w = _csv(csv)
    keys = _key_times(glb)
    assert np.abs(keys - t).max() < 1e-6
    return {n: np.interp(at, keys, w[:, j]) for j, n in enumerate(names)}


def _worst(frames: list, expect: dict, meshes: dict[str, list[str]]) -> float:
    """Largest |influence - CSV| over the frames, for every (mesh, target) in ``meshes``; checks each
    listed mesh carries exactly those targets."""
    worst = 0.0
    for k, fr in enumerate(frames):
        for mesh, targets in meshes.items():
            assert sorted(fr[mesh]) == sorted(targets), (mesh, sorted(fr[mesh]))
            for tn in targets:
                worst = max(worst, abs(fr[mesh][tn] - expect[tn][k]))
    return worst


def test_three_plays_the_bank_glb(three, tmp_path):
    bank = grid_bank()
    times, w, pose = _take(bank, t=30)
    paths = export_take(tmp_path, bank, w, times, head_pose=pose, formats=("csv", "glb"))
    at = _probe_times(_key_times(paths["glb"]))
    res = three(paths["glb"], at)
    assert res["clips"] == [["face_take", pytest.approx(times[-1], abs=1e-6)]]
    worst = _worst(res["frames"], _expected(paths["csv"], paths["glb"], at), {"face": list(bank.names)})
    print(f"three.js bank GLB: worst {worst:.3g}")
    assert worst < 2e-6, worst


def test_three_plays_the_avatar_glb(three, tmp_path):
    src = rich_avatar(tmp_path / "avatar.glb")
    bank = _read_bank(src)
    times, w, pose = _take(bank, t=30)
    paths = export_take(tmp_path / "out", bank, w, times, head_pose=pose, formats=("csv", "glb"))
    at = _probe_times(_key_times(paths["glb"]))
    res = three(paths["glb"], at)
    expect = _expected(paths["csv"], paths["glb"], at)
    # the prop's own target is not the bank's: it stays at its default (0) while the take plays
    for fr in res["frames"]:
        assert fr["Prop_node"] == {"wiggle": 0}
    worst = _worst(res["frames"], expect, {
        "Head_node": ["jawOpen", "eyeBlinkLeft", "mouthSmileLeft", "viseme_aa"],
        "Teeth_node": ["jawOpen", "mouthSmileLeft"],
        "EyeLeft_node": ["eyeLookUpLeft", "eyeBlinkLeft"]})
    print(f"three.js avatar GLB: worst {worst:.3g}")
    assert worst < 2e-6, worst


def test_three_plays_the_ict_cheeks_glb(three, tmp_path, ict_dir, animface_dir):
    """The real example: ICT-FaceKit solved from the AnimFace Cheeks take."""
    from facebank.cli import main

    repo = Path(__file__).resolve().parents[1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["solve", str(repo / "examples" / "animface-ict-character.toml"),
                     str(animface_dir / "CheeksMoCap.c3d"), "-o", str(tmp_path), "--glb"]) == 0
    glb = next(tmp_path.glob("*.glb"))
    names, t, _ = _csv(tmp_path / "weights.csv")
    at = _probe_times(_key_times(glb))
    res = three(glb, at)
    doc, _ = read_glb(glb)
    face = doc["nodes"][doc["animations"][0]["channels"][0]["target"]["node"]]["name"]
    targets = doc["meshes"][doc["nodes"][[n["name"] for n in doc["nodes"]].index(face)]["mesh"]]["extras"]["targetNames"]
    assert set(targets) <= set(names)
    worst = _worst(res["frames"], _expected(tmp_path / "weights.csv", glb, at), {face: targets})
    print(f"three.js ICT Cheeks GLB: worst {worst:.3g} over {len(at)} times x {len(targets)} targets")
    assert worst < 2e-6, worst


# ---------------------------------------------------------------------------------------------------
# Blender (bpy from PyPI, in its own environment: .ci/run installs it)

REPO = Path(__file__).resolve().parents[1]
BLENDER_SETUP = "python3.11 -m venv .venv-blender && .venv-blender/bin/pip install bpy==5.0.1"


def _blender_python() -> str:
    py = os.environ.get("FACEBANK_BLENDER_PYTHON") or str(REPO / ".venv-blender" / "bin" / "python")
    if not os.path.exists(py):
        msg = f"Blender's bpy is not installed at {py}: run `{BLENDER_SETUP}` (or set FACEBANK_BLENDER_PYTHON)"
        if os.environ.get("FACEBANK_REQUIRE_BLENDER"):
            pytest.fail(msg)
        pytest.skip(msg)
    return py


def blender(glb: Path) -> dict:
    """What Blender imports from ``glb`` (``tests/blender_probe.py``, the README's steps)."""
    import subprocess

    proc = subprocess.run([_blender_python(), str(REPO / "tests" / "blender_probe.py"), str(glb)],
                          capture_output=True, text=True, timeout=600, cwd=glb.parent)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("JSON")), None)
    assert proc.returncode == 0 and line is not None, proc.stderr[-2000:]
    return json.loads(line[4:])


def _check_blender(res: dict, glb: Path, csv: Path, meshes: dict[str, list[str]],
                   heads: list[str]) -> tuple[int, int, float, float]:
    """Shape keys in target order, one fcurve per target keyed on the take's whole frames with the CSV's
    values, and the head objects' location + quaternion fcurves equal to the GLB's channels (glTF +Y up
    -> Blender +Z up). Returns (shape keys, shape fcurves, worst weight error, worst head error)."""
    names, _, w = _csv(csv)
    keys = _key_times(glb)
    n = len(keys)
    fps = res["fps"]
    assert res["range"] == [0, n - 1]
    n_keys = n_curves = 0
    worst = 0.0
    for mesh, targets in meshes.items():
        o = res["objects"][mesh]
        assert o["keys"] == ["Basis"] + targets
        n_keys += len(targets)
        for tn in targets:
            pts = np.asarray(o["shape_fcurves"][f'key_blocks["{tn}"].value'])
            assert pts.shape == (n, 2)
            np.testing.assert_allclose(pts[:, 0], np.arange(n), atol=1e-3)  # whole frames
            np.testing.assert_allclose(pts[:, 0] / fps, keys, atol=1e-6)
            worst = max(worst, float(np.abs(pts[:, 1] - w[:, names.index(tn)]).max()))
            n_curves += 1
    doc, blob = read_glb(glb)
    anim = doc["animations"][-1]
    head_err = 0.0
    for h in heads:
        ni = [nd.get("name") for nd in doc["nodes"]].index(h)
        ch = {c["target"]["path"]: accessor(doc, blob, anim["samplers"][c["sampler"]]["output"])
              for c in anim["channels"] if c["target"]["node"] == ni}
        f = res["objects"][h]["fcurves"]
        loc = np.stack([np.asarray(f[f"location[{i}]"])[:, 1] for i in range(3)], 1)
        quat = np.stack([np.asarray(f[f"rotation_quaternion[{i}]"])[:, 1] for i in range(4)], 1)
        t, q = ch["translation"].astype(float), ch["rotation"].astype(float)
        head_err = max(head_err, float(np.abs(loc - np.stack([t[:, 0], -t[:, 2], t[:, 1]], 1)).max()),
                       float(np.abs(quat - np.stack([q[:, 3], q[:, 0], -q[:, 2], q[:, 1]], 1)).max()))
    return n_keys, n_curves, worst, head_err


def test_blender_imports_the_bank_glb(tmp_path):
    bank = grid_bank()
    times, w, pose = _take(bank, t=30)
    paths = export_take(tmp_path, bank, w, times, head_pose=pose, formats=("csv", "glb"))
    res = blender(paths["glb"])
    got = _check_blender(res, paths["glb"], paths["csv"], {"face": list(bank.names)}, ["face"])
    print(f"blender bank GLB: {got}")
    assert got[:2] == (3, 3) and got[2] < 1e-6 and got[3] < 1e-6, got


def test_blender_imports_the_avatar_glb(tmp_path):
    from test_avatar_export import build_avatar

    for kind in ("plain", "rich"):
        src = tmp_path / kind / "avatar.glb"
        src.parent.mkdir()
        rich_avatar(src) if kind == "rich" else build_avatar(src)
        bank = _read_bank(src)
        times, w, pose = _take(bank, t=30)
        paths = export_take(src.parent / "out", bank, w, times, head_pose=pose, formats=("csv", "glb"))
        res = blender(paths["glb"])
        # Blender names a skinned mesh's object after the mesh (its node becomes an empty)
        meshes = {"Head_node" if kind == "plain" else "Head": ["jawOpen", "eyeBlinkLeft", "mouthSmileLeft", "viseme_aa"],
                  "Teeth_node": ["jawOpen", "mouthSmileLeft"], "EyeLeft_node": ["eyeLookUpLeft", "eyeBlinkLeft"]}
        got = _check_blender(res, paths["glb"], paths["csv"], meshes,
                             ["Head_node", "EyeLeft_node"] if kind == "plain" else [])
        print(f"blender avatar GLB ({kind}): {got}")
        assert got[:2] == (8, 8) and got[2] < 1e-6 and got[3] < 1e-6, got
        assert res["objects"]["Prop_node"]["keys"] == ["Basis", "wiggle"]
        assert res["objects"]["Prop_node"]["shape_fcurves"] == {}
        if kind == "rich":  # the head bone carries the head pose
            arm = next(o for o in res["objects"].values() if o["type"] == "ARMATURE")
            for i in range(4):
                assert len(arm["fcurves"][f'pose.bones["J_Bip_C_Head"].rotation_quaternion[{i}]']) == len(times)
            for i in range(3):
                assert len(arm["fcurves"][f'pose.bones["J_Bip_C_Head"].location[{i}]']) == len(times)


def test_blender_imports_the_ict_cheeks_glb(tmp_path, ict_dir, animface_dir):
    from facebank.cli import main

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["solve", str(REPO / "examples" / "animface-ict-character.toml"),
                     str(animface_dir / "CheeksMoCap.c3d"), "-o", str(tmp_path), "--glb"]) == 0
    glb = next(tmp_path.glob("*.glb"))
    doc, _ = read_glb(glb)
    face = doc["nodes"][doc["animations"][0]["channels"][0]["target"]["node"]]["name"]
    targets = doc["meshes"][doc["nodes"][[n["name"] for n in doc["nodes"]].index(face)]["mesh"]]["extras"]["targetNames"]
    res = blender(glb)
    got = _check_blender(res, glb, tmp_path / "weights.csv", {face: targets}, [face])
    print(f"blender ICT Cheeks GLB: {got}")
    assert got[0] == got[1] == len(targets) and got[2] < 1e-6 and got[3] < 1e-6, got


def test_solve_with_a_relative_out_writes_the_fbx(tmp_path, monkeypatch, capsys):
    """The README's ``facebank solve CHARACTER TAKE -o out/cheeks --fbx`` from the working folder: Blender
    runs in a temporary folder of its own, so the writer hands it absolute paths; the FBX it wrote is the
    take (read back by Blender's importer), beside the USD and GLB of the same relative -o."""
    from facebank.cli import main
    from facebank.formats.weights import read_weights_csv
    from test_interchange import _demo_inputs, _shape_curves, fbx_probe

    py = _blender_python()
    monkeypatch.setenv("FACEBANK_BLENDER_PYTHON", py)
    character, take = _demo_inputs(tmp_path / "in")
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["solve", "in/character.toml", "in/take.trc", "-o", "out/demo", "--fbx", "--usda", "--glb"]) == 0
    text = capsys.readouterr().out
    for label, name in (("fbx", "character.fbx"), ("usda", "character.usda"), ("glb", "character.glb")):
        assert f"{label}: out/demo/{name}" in text, text
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["demo"]  # no staging folder left
    names, _, w = read_weights_csv(tmp_path / "out" / "demo" / "weights.csv")
    meta, a = fbx_probe(py, tmp_path / "out" / "demo" / "character.fbx")
    assert meta["objects"]["face"]["keys"] == ["Basis", *names]
    curves = _shape_curves(meta, a, "face")
    assert max(float(np.abs(curves[n][:, 1] - w[:, j]).max()) for j, n in enumerate(names)) < 1e-5


def test_a_failed_fbx_says_blender_s_own_error(tmp_path, monkeypatch):
    """When Blender cannot write the file, the one-line error is its real cause (the exception a failing
    operator wraps in ``RuntimeError: Error: Python: Traceback ...``), not the traceback's first line."""
    from facebank.errors import FacebankError
    from facebank.formats.fbx import write_fbx

    monkeypatch.setenv("FACEBANK_BLENDER_PYTHON", _blender_python())
    monkeypatch.chdir(tmp_path)
    bank = grid_bank()
    (tmp_path / "rel" / f".face.partial-{os.getpid()}.fbx").mkdir(parents=True)  # the writer's temporary name
    with pytest.raises(FacebankError) as err:
        write_fbx("rel/face.fbx", bank, np.zeros((3, bank.n_expressions)), np.arange(3) / 30)
    msg = str(err.value)
    assert msg.startswith("rel/face.fbx: Blender (") and "could not write the FBX (exit 1): " in msg, msg
    partial = tmp_path / "rel" / f".face.partial-{os.getpid()}.fbx"
    assert msg.endswith(f"IsADirectoryError: [Errno 21] Is a directory: '{partial}'"), msg
    assert "\n" not in msg and "Traceback" not in msg


def test_blender_s_error_is_the_last_exception_line():
    """What Blender 5.0 prints when its FBX exporter fails (stderr, then stdout), cut down: the cause is the
    wrapped exception's line; a crash with no traceback gives its last error line."""
    from facebank.formats.fbx import _blender_error

    stderr = """Traceback (most recent call last):
  File "_fbx_blender.py", line 224, in <module>
    code = main(sys.argv)
RuntimeError: Error: Python: Traceback (most recent call last):
  File "io_scene_fbx/encode_bin.py", line 402, in write
    with open(fn, 'wb') as f:
         ^^^^^^^^^^^^^^
FileNotFoundError: [Errno 2] No such file or directory: '/tmp/facebank-fbx-x/out/.c.partial-1.fbx'
Location: bpy/ops.py:109
"""
    stdout = """FBX export starting... '/tmp/facebank-fbx-x/out/.c.partial-1.fbx'
00:00.678  bpy.rna          | ERROR Python script error in EXPORT_SCENE_OT_fbx.execute
Error: Python: Traceback (most recent call last):
"""
    assert _blender_error(stderr, stdout) == ("FileNotFoundError: [Errno 2] No such file or directory: "
                                              "'/tmp/facebank-fbx-x/out/.c.partial-1.fbx'")
    missing = "ModuleNotFoundError: No module named 'bpy'"
    assert _blender_error(f"Traceback (most recent call last):\n  File \"x.py\", line 1\n{missing}\n") == missing
    assert _blender_error("", "Read prefs\nError: Not freed memory blocks: 2\nSegmentation fault\n") == \
        "Error: Not freed memory blocks: 2"
    assert _blender_error("", "") == "no output"
