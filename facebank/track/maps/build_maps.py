"""Build the MediaPipe -> character marker maps shipped beside this script.

    python facebank/track/maps/build_maps.py [--ict ../shared/data/ict-facekit] [--template-from-tracker]

How: ``mediapipe_template.json`` holds MediaPipe's 478 landmarks of a real frontal face (scikit-image's
astronaut, tracked by ``mediapipe_tracker.py``, in the model frame with the outer eye corners 1 apart).
Per character, a few anchor landmarks with known counterparts (eye corners, nose, mouth corners, chin;
for ICT-FaceKit its 68 Multi-PIE landmark vertices) fix a similarity transform template -> character and
a thin-plate-spline warp of what remains; every warped landmark is then bound to the nearest skin vertex.
The iris centres (468, 473) of the ICT map are bound to the eye-surface vertices that follow ICT's
eyeLook* shapes, so the solve recovers gaze from them. The face-oval landmarks (silhouette, least reliable) get weight
0.3; the rest 1. ``[stabilise]`` lists rigid landmarks (forehead, nose bridge, eye corners) for the live
server; ``[track] eye_corner_distance`` (map units) is the scale the tracker sends in.

``mediapipe-ict-video.toml``, the video map, binds only the landmarks on image features (lips, eyes,
brows, nose, jaw line, a few cheek points, the iris centres: ``VIDEO_LANDMARKS``) to the same vertices.
MediaPipe's other landmarks (cheek interior, forehead, temples) are interpolated by its regressor from
the features, so they add no information but their error, which is correlated between neighbours and
does not average out. It has no ``[stabilise]``: the tracker and ``facebank.track.video`` remove the
head's similarity motion before the solve (``landmarks.py``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
TRACKER = HERE.parent / "mediapipe_tracker.py"
TEMPLATE = HERE / "mediapipe_template.json"

#: MediaPipe's face oval (FACEMESH_FACE_OVAL): the silhouette, weight 0.3
FACE_OVAL = (10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400, 377, 152,
             148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67, 109)
#: rigid landmarks for head stabilisation: forehead, nose bridge, outer/inner eye corners
STABLE = (10, 151, 9, 8, 168, 6, 33, 133, 362, 263)
#: the video map's landmarks: MediaPipe's FACEMESH_LIPS, _LEFT_EYE/_RIGHT_EYE, _LEFT_EYEBROW/_RIGHT_EYEBROW and
#: _NOSE connection sets (mediapipe.solutions.face_mesh_connections), the lower face oval (jaw line and
#: chin), cheek points over the zygomatic and buccal area (smile, cheek raiser), and the iris centres
VIDEO_LANDMARKS = tuple(sorted(set(
    (0, 13, 14, 17, 37, 39, 40, 61, 78, 80, 81, 82, 84, 87, 88, 91, 95, 146, 178, 181, 185, 191, 267, 269, 270,
     291, 308, 310, 311, 312, 314, 317, 318, 321, 324, 375, 402, 405, 409, 415)                      # lips
    + (249, 263, 362, 373, 374, 380, 381, 382, 384, 385, 386, 387, 388, 390, 398, 466,
       7, 33, 133, 144, 145, 153, 154, 155, 157, 158, 159, 160, 161, 163, 173, 246)                 # eyes
    + (276, 282, 283, 285, 293, 295, 296, 300, 334, 336, 46, 52, 53, 55, 63, 65, 66, 70, 105, 107)  # brows
    + (1, 2, 4, 5, 6, 19, 45, 48, 64, 94, 97, 98, 115, 168, 195, 197, 220, 275, 278, 294, 326, 327, 344,
       440)                                                                                           # nose
    + (152, 148, 176, 149, 150, 136, 172, 58, 132, 377, 400, 378, 379, 365, 397, 288, 361)         # jaw line
    + (50, 280, 205, 425, 207, 427, 117, 346, 101, 330, 36, 266))))                                 # cheeks
#: MediaPipe landmark for each of the 68 Multi-PIE landmarks (jaw 0-16, brows, nose, eyes, lips)
MP_FOR_68 = (127, 234, 132, 58, 172, 150, 149, 148, 152, 377, 378, 379, 397, 288, 361, 454, 356,
             70, 63, 105, 66, 107, 336, 296, 334, 293, 300,
             168, 197, 5, 4, 75, 97, 2, 326, 305,
             33, 160, 158, 133, 153, 144, 362, 385, 387, 263, 373, 380,
             61, 39, 37, 0, 267, 269, 291, 405, 314, 17, 84, 181,
             78, 82, 13, 312, 308, 317, 14, 87)
#: the anchors trusted for the similarity transform (Multi-PIE indices): eye corners, nose, mouth, chin
TRUSTED_68 = (36, 39, 42, 45, 30, 33, 48, 54, 8, 27)
#: demo head anchors: MediaPipe landmark -> (x, y) on the front of the demo head (cm; see facebank.demo)
DEMO_ANCHORS = {263: (4.5, 0.8), 33: (-4.5, 0.8), 362: (1.9, 0.85), 133: (-1.9, 0.85), 1: (0.0, -3.5),
                291: (2.6, -6.6), 61: (-2.6, -6.6), 0: (0.0, -6.15), 17: (0.0, -7.05), 152: (0.0, -9.5),
                334: (3.2, 2.95), 105: (-3.2, 2.95), 151: (0.0, 5.8), 168: (0.0, 0.9)}


def make_template(out: Path = TEMPLATE) -> Path:
    """Track the astronaut with the tracker's own interpreter and store the landmarks (model frame)."""
    sys.path.insert(0, str(HERE.parent))
    from mediapipe_tracker import N_LANDMARKS, to_model_frame

    py = HERE.parents[2] / ".venv-track" / "bin" / "python"
    with tempfile.TemporaryDirectory() as d:
        npz = Path(d) / "astro.npz"
        subprocess.run([str(py), str(TRACKER), "--image", "astronaut", "--save", str(npz), "--quiet"], check=True)
        pts = np.load(npz)["landmarks"][0]
    assert pts.shape == (N_LANDMARKS, 3) and np.isfinite(pts).all()
    model = to_model_frame(pts, 1.0)
    out.write_text(json.dumps({"source": "scikit-image astronaut, mediapipe 0.10.21 face mesh (refined)",
                               "frame": "+x subject's left, +y up, +z out of the face; outer eye corners 1 apart",
                               "landmarks": np.round(model, 6).tolist()}, indent=None))
    return out


def _similarity(src: np.ndarray, dst: np.ndarray):
    """Umeyama: s, R, t minimising |s R src + t - dst|^2."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, sig, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    r = u @ d @ vt
    s = np.trace(np.diag(sig) @ d) / (a ** 2).sum() * len(src)
    return s, r, md - s * r @ ms


def fit_landmarks(template: np.ndarray, anchors_mp, anchors_pos: np.ndarray, trusted=None) -> np.ndarray:
    """Template landmarks (L, 3) carried onto the character: similarity, then a thin-plate warp."""
    from scipy.interpolate import RBFInterpolator

    anchors_mp = np.asarray(anchors_mp)
    t_idx = np.arange(len(anchors_mp)) if trusted is None else np.asarray(trusted)
    s, r, t = _similarity(template[anchors_mp[t_idx]], anchors_pos[t_idx])
    moved = template @ (s * r).T + t
    resid = anchors_pos - moved[anchors_mp]
    warp = RBFInterpolator(moved[anchors_mp], resid, kernel="thin_plate_spline", smoothing=1e-3)
    return moved + warp(moved)


#: how far the iris centre travels from the eye's middle at a full look (eyeLook* = 1), in eye widths
#: (corner to corner): an eyeball of ~12 mm radius turned to its ~45 degree limit moves its iris ~8.5 mm,
#: in an eye ~30 mm wide. Anatomy, not a fit to the clips.
GAZE_TRAVEL = 0.28
#: ... and up or down: the eye turns ~25-30 degrees vertically before the head does (~0.19 eye widths)
GAZE_TRAVEL_VERTICAL = 0.19
#: the iris measurements' weight: a full look moves them the bank's gaze travel (~2 mm on ICT), the
#: size of a lid landmark's error; weighted up so that one measurement per eye is heard over the L1
#: prior, which is sized for the map's ~150 landmarks
IRIS_WEIGHT = 6.0
#: the eye contour's lid landmarks (not the corners): the lid openings (``lid*``) measure the blink; the
#: contour keeps a smaller say, for the lids' shape (a squint's lower lid, a wide eye's upper one).
#: MediaPipe's shut eye meets halfway (its lower lid rises as far as the upper falls), which no bank's
#: blink does, so at full weight the contour holds every blink at about 0.6
EYE_CONTOUR = (373, 374, 380, 381, 382, 384, 385, 386, 387, 388, 390, 398, 466, 249,
               7, 144, 145, 153, 154, 155, 157, 158, 159, 160, 161, 163, 173, 246)
LID_WEIGHT = 0.3
#: the lid openings' weight: the three openings of an eye (6) outweigh its 14 contour landmarks (14 x 0.3)
SPAN_WEIGHT = 2.0
#: the lids (openings and contour) do not measure a look down: a closing lid is not a look (ICT's
#: eyeLookDown lowers the upper lid, so a closing lid was read as one: 0.92 on a blink of d14; MediaPipe's
#: own blendshapes read shut eyes as eyeLookDown 0.76-0.88). The iris measures the gaze; a look up
#: still lifts the lids as it does in the bank
LOOKS = "eyeLookDown*"
#: the video map's weight of the depth rows: MediaPipe's z is its regressor's guess from one image
DEPTH_WEIGHT = 0.3


def _write(path: Path, header: str, entries: list[tuple[str, dict]], stable, eye_dist: float,
           axis_weights=None) -> Path:
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    lines += ['units = "cm"']
    if axis_weights is not None:
        lines += [f"axis_weights = {json.dumps([float(x) for x in axis_weights])}"]
    lines += ["", "[track]", f"eye_corner_distance = {eye_dist:.6f}", ""]
    if stable:
        lines += ["[stabilise]", "markers = [" + ", ".join(f'"{s}"' for s in stable) + "]", ""]
    for name, e in entries:
        lines.append(f"[markers.{name}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in e.items()]
        lines.append("")
    path.write_text("\n".join(lines))
    return path


def _entries(vertices: np.ndarray, count: int, extra: dict[int, dict] | None = None):
    oval = set(FACE_OVAL)
    out = []
    for i in range(count):
        e = (extra or {}).get(i) or {"vertex": int(vertices[i])}
        if i in oval:
            e = {**e, "weight": 0.3}
        out.append((f"mp{i:03d}", e))
    return out


def build_demo_map(template: np.ndarray) -> Path:
    from facebank.demo import demo_bank

    bank = demo_bank()
    p = bank.neutral.astype(np.float64)
    front = np.nonzero(p[:, 2] > 0)[0]

    def surface(x, y):
        return front[np.argmin((p[front, 0] - x) ** 2 + (p[front, 1] - y) ** 2)]

    mp_idx = list(DEMO_ANCHORS)
    pos = np.array([p[surface(*DEMO_ANCHORS[i])] for i in mp_idx])
    fitted = fit_landmarks(template, mp_idx, pos)
    skin = front
    near = skin[np.argmin(((p[skin][None] - fitted[:468, None]) ** 2).sum(-1), axis=1)]
    eye = float(np.linalg.norm(p[near[33]] - p[near[263]]))
    header = ("MediaPipe face mesh (468 landmarks, mpNNN = landmark NNN) -> the facebank demo head.\n"
              "Made by facebank/track/maps/build_maps.py from mediapipe_template.json; the demo head has no\n"
              "eyeballs or eyeLook shapes, so the iris landmarks (468-477) are not bound.")
    return _write(HERE / "mediapipe-demo.toml", header, _entries(near, 468), [f"mp{i:03d}" for i in STABLE], eye)


def build_ict_map(template: np.ndarray, ict: Path) -> tuple[Path, Path]:
    """The full ICT map (every landmark) and the video map (``VIDEO_LANDMARKS``)."""
    from facebank.formats.obj import load_bank

    bank = load_bank(ict, neutral="generic_neutral_mesh")
    p = bank.neutral.astype(np.float64)
    lm68 = json.loads((ict / "vertex_indices.json").read_text())["idx_to_landmark_verts"]
    pos = p[lm68]
    fitted = fit_landmarks(template, MP_FOR_68, pos, trusted=TRUSTED_68)
    skin = np.arange(9409)  # ICT-FaceKit's face region (skin), see its NOTICE
    near = skin[np.argmin(((p[skin][None] - fitted[:468, None]) ** 2).sum(-1), axis=1)]
    extra = {}
    # irises: 468 (subject's right) and 473 (left). ICT's eyeballs do not turn with eyeLook*: those
    # shapes move the eye's wet/occlusion surface in front of the eyeball. Each iris centre is bound to
    # the vertex there that follows all four gaze shapes in their direction best (in/out along x,
    # up/down along y), with blinking counted against it: its displacement reads as gaze.
    for side, centre, toward_nose in (("R", 468, 1.0), ("L", 473, -1.0)):
        dirs = {"In": (toward_nose, 0, 0), "Out": (-toward_nose, 0, 0), "Up": (0, 1, 0), "Down": (0, -1, 0)}
        along = np.stack([bank.deltas[bank.index(f"eyeLook{k}_{side}")].astype(np.float64) @ np.array(v)
                          for k, v in dirs.items()], axis=1)
        blink = np.linalg.norm(bank.deltas[bank.index(f"eyeBlink_{side}")], axis=1)
        score = along.min(axis=1) - 0.2 * blink
        score[:9409] = -np.inf  # not the skin
        extra[centre] = {"vertex": int(np.argmax(score)), "weight": 2.0}
    entries = _entries(near, 468) + [(f"mp{i:03d}", extra[i]) for i in (468, 473)]
    eye = float(np.linalg.norm(p[near[33]] - p[near[263]]))
    header = ("MediaPipe face mesh (478 landmarks with irises, mpNNN = landmark NNN) -> ICT-FaceKit's head.\n"
              "Made by facebank/track/maps/build_maps.py from mediapipe_template.json and the 68 landmark\n"
              "vertices of vertex_indices.json. The iris centres mp468/mp473 sit on the eye surface that\n"
              "ICT's eyeLook* shapes move, so they drive gaze; the other iris landmarks are not bound.")
    full = _write(HERE / "mediapipe-ict.toml", header, entries, [f"mp{i:03d}" for i in STABLE], eye)
    keep = {f"mp{i:03d}" for i in VIDEO_LANDMARKS}
    lids = {f"mp{i:03d}" for i in EYE_CONTOUR}
    video_entries = [(n, {**e, "weight": LID_WEIGHT, "only": [f"!{LOOKS}"]} if n in lids else e)
                     for n, e in entries if n in keep]
    video_entries += _eye_entries(bank, dict(entries))
    header = ("MediaPipe face mesh -> ICT-FaceKit's head, the video map: the landmarks on image features only\n"
              "(lips, eyes, brows, nose, jaw line, cheek points, iris centres), bound as in mediapipe-ict.toml.\n"
              "Made by facebank/track/maps/build_maps.py. No [stabilise]: the tracker (and facebank.track.video)\n"
              "sends landmarks with the head's similarity motion removed; solve with facebank.track.video's options.")
    video = _write(HERE / "mediapipe-ict-video.toml", header, video_entries, (), eye,
                   axis_weights=(1.0, 1.0, DEPTH_WEIGHT))
    return full, video


def _eye_entries(bank, entries: dict) -> list[tuple[str, dict]]:
    """The video map's eye measurements (``landmarks.eye_markers``) bound as relative markers: each lid pair's
    upper vertex minus its lower one (``span``: the opening closes), each iris vertex minus its eye's two
    corner vertices, with a gain that gives a full look (``GAZE_TRAVEL`` eye widths of iris travel) the
    bank's largest gaze motion there."""
    sys.path.insert(0, str(HERE.parent))
    from landmarks import EYES

    p = bank.neutral.astype(np.float64)
    out = []
    for eye, e in EYES.items():
        for i, (u, l) in enumerate(e["lids"]):
            out.append((f"lid{eye}{i + 1}", {"vertex": entries[f"mp{u:03d}"]["vertex"],
                                              "minus": [entries[f"mp{l:03d}"]["vertex"]], "span": True,
                                              "weight": SPAN_WEIGHT, "only": [f"!{LOOKS}"]}))
        iv = entries[f"mp{e['iris']:03d}"]["vertex"]
        corners = [entries[f"mp{c:03d}"]["vertex"] for c in e["corners"]]
        width = float(np.linalg.norm(p[corners[0]] - p[corners[1]]))
        rel = bank.deltas[:, iv].astype(np.float64) - bank.deltas[:, corners].astype(np.float64).mean(axis=1)
        looks = [bank.index(f"eyeLook{d}_{eye}") for d in ("In", "Out") if f"eyeLook{d}_{eye}" in bank.names]
        ups = [bank.index(f"eyeLook{d}_{eye}") for d in ("Up", "Down") if f"eyeLook{d}_{eye}" in bank.names]
        across = float(np.abs(rel[looks, 0]).max()) if looks else GAZE_TRAVEL * width
        along = float(np.abs(rel[ups, 1]).max()) if ups else GAZE_TRAVEL_VERTICAL * width
        gx = round(across / (GAZE_TRAVEL * width), 6)
        gy = round(along / (GAZE_TRAVEL_VERTICAL * width), 6)
        out.append((f"iris{eye}", {"vertex": iv, "minus": corners, "gain": [gx, gy, gx], "weight": IRIS_WEIGHT,
                                   "only": [f"eyeLook*_{eye}"]}))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ict", type=Path, default=HERE.parents[3] / "shared" / "data" / "ict-facekit")
    ap.add_argument("--template-from-tracker", action="store_true",
                    help="re-track the astronaut with .venv-track to remake mediapipe_template.json")
    args = ap.parse_args(argv)
    if args.template_from_tracker or not TEMPLATE.exists():
        print(f"template: {make_template()}")
    template = np.asarray(json.loads(TEMPLATE.read_text())["landmarks"], dtype=np.float64)
    print(f"demo map: {build_demo_map(template)}")
    if args.ict.exists():
        full, video = build_ict_map(template, args.ict)
        print(f"ICT map: {full}\nICT video map: {video}")
    else:
        print(f"ICT map: skipped, {args.ict} not found")
    return 0


if __name__ == "__main__":
    sys.exit(main())
