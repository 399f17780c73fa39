"""MediaPipe face-mesh tracker: video or webcam frames in, 478 landmarks out, streamed to ``facebank live``.

The front of the live path: each frame's landmarks become markers (OSC ``/facebank/frame``: int frame,
float time, then x y z per marker in the map's order, NaN when no face is found). It runs in its own
process and virtual environment (mediapipe 0.10.21 pins numpy < 2), so this file imports nothing from
facebank: only numpy, cv2, mediapipe and python-osc. Run it as a script
(``.venv-track/bin/python facebank/track/mediapipe_tracker.py --video FILE``) or through
``facebank track``, which finds that interpreter.

Coordinates sent (and written by ``--out`` as a facebank CSV take): MediaPipe's landmarks (x right,
y down in pixels, z towards the camera negative, scaled like x) turned into the model frame facebank
uses (+x the subject's left as seen by a camera facing them, +y up, +z out of the face), with the head's
motion removed: a similarity (scale, rotation, translation) fitted per frame on the rigid landmarks
onto MediaPipe's template face scaled to the map's ``[track] eye_corner_distance`` (``landmarks.py``,
beside this file, shared with ``facebank.track.video``), so the markers arrive in the character's
units and head frame whatever the distance to the camera; each frame also carries the removed head
rotation (9 floats after the markers, row-major; NaN without a face), which ``facebank live`` turns into
the character's head motion since the neutral. ``--keep-head`` sends the old way instead:
centred on the eye corners, scaled by their distance, head motion left in for ``facebank live``'s
``[stabilise]``. Landmarks are float64 here and float32 on the wire (OSC floats).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["FaceMeshTracker", "TrackResult", "read_track_map", "to_model_frame", "to_markers", "gaze",
           "write_csv_take", "write_head_csv", "main", "N_LANDMARKS", "EYE_CORNERS"]



def _load_landmarks():
    # landmarks.py is shared with facebank; loaded by path, as this script imports nothing from facebank
    name = "facebank_track_landmarks"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parent / "landmarks.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


_lm = _load_landmarks()
#: landmarks with irises (refine_landmarks=True): 468 face + 2 x 5 iris
N_LANDMARKS = _lm.N_LANDMARKS
#: outer eye corners: subject's right (image left) and subject's left
EYE_CORNERS = _lm.EYE_CORNERS


@dataclass
class TrackResult:
    """Landmarks of one frame: ``points`` (478, 3) float64 in image pixels (x, y, z*width), or None."""

    frame: int
    time: float
    points: np.ndarray | None
    width: int
    height: int


def read_track_map(path) -> tuple[list[str], float, str]:
    """The marker names in map order, the eye-corner distance (model units) and the units of a map.

    Map marker names are ``mpNNN`` (NNN the MediaPipe landmark index) or the eyes' measurements
    (``lidR1``.., ``irisR``, ``landmarks.eye_markers``); other markers are sent as NaN.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise SystemExit(f"facebank track: error: {path}: cannot read the map ({exc})")
    markers = data.get("markers")
    if not isinstance(markers, dict) or not markers:
        raise SystemExit(f"facebank track: error: {path}: no [markers.*] tables")
    track = data.get("track", {}) if isinstance(data.get("track"), dict) else {}
    dist = float(track.get("eye_corner_distance", 9.0))
    return [str(n) for n in markers], dist, str(data.get("units", "cm"))


def to_model_frame(points: np.ndarray, eye_corner_distance: float | None) -> np.ndarray:
    """Pixel landmarks (L, 3) -> the model frame (+x subject's left, +y up, +z out of the face), scaled
    so the outer eye corners lie ``eye_corner_distance`` apart (None: pixels), centred on their midpoint."""
    p = np.asarray(points, dtype=np.float64)
    # image x grows to the camera's right = the subject's left; image y grows down; z < 0 is nearer the camera
    q = np.stack([p[:, 0], -p[:, 1], -p[:, 2]], axis=1)
    a, b = q[EYE_CORNERS[0]], q[EYE_CORNERS[1]]
    q -= (a + b) / 2
    if eye_corner_distance is not None:
        d = float(np.linalg.norm(a - b))
        if d > 0:
            q *= eye_corner_distance / d
    return q


def to_markers(points: np.ndarray | None, names, eye_corner_distance: float, *,
               keep_head: bool = False, with_head: bool = False):
    """Pixel landmarks (L, 3) of one frame -> markers (K, 3) for the map's marker ``names`` (``mpNNN``
    landmarks and the eyes' measurements ``lid*``/``iris*``, ``landmarks.markers``), map units; NaN rows for
    markers the frame lacks (no face: all NaN).

    Default: the head's similarity motion removed (``landmarks.stabilise_landmarks`` onto the template at
    ``eye_corner_distance``). ``keep_head``: ``to_model_frame`` (eye corners centred and scaled).
    ``with_head``: returns (markers, R) with R (3, 3) the removed head rotation (template head frame ->
    the model frame; None without a face or with ``keep_head``)."""
    out = np.full((len(names), 3), np.nan)
    rot = None
    if points is None:
        return (out, rot) if with_head else out
    full = np.full((N_LANDMARKS, 3), np.nan)
    full[:len(points)] = points
    if keep_head:
        model = to_model_frame(full, eye_corner_distance)
    else:
        stab, poses = _lm.stabilise_landmarks(_lm.image_to_model(full)[None], _lm.template(eye_corner_distance))
        model = stab[0]
        sr = poses[0, :3, :3]
        if np.isfinite(sr).all():
            rot = sr / np.cbrt(np.linalg.det(sr))  # s R -> R (det(s R) = s^3)
    out = _lm.markers(model[None], list(names))[0]
    return (out, rot) if with_head else out


def write_head_csv(path, times: np.ndarray, rotations: list) -> None:
    """facebank's ``head.csv`` layout (``facebank.formats.headpose``): each frame's head rotation relative to
    the take's mean head orientation (the chordal mean of the frames with a face), no translation; a frame
    without a face holds the nearest one's. Nothing is written when no frame has a face."""
    have = [i for i, r in enumerate(rotations) if r is not None]
    if not have:
        return
    U, _, Vt = np.linalg.svd(np.sum([rotations[i] for i in have], axis=0))
    mean = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt
    idx = np.array(have)
    with open(path, "w", newline="") as f:
        f.write("frame,time,r00,r01,r02,r10,r11,r12,r20,r21,r22,tx,ty,tz\n")
        for i, t in enumerate(times):
            r = rotations[int(idx[np.argmin(np.abs(idx - i))])] @ mean.T
            f.write(f"{i},{t:.6f}," + ",".join(f"{v:.9g}" for v in r.reshape(-1)) + ",0,0,0\n")


def write_csv_take(path, names, times: np.ndarray, markers: np.ndarray, rate: float, units: str) -> None:
    """The facebank CSV take layout (``facebank.formats.csvtake``): markers (T, K, 3), NaN -> empty cells."""
    with open(path, "w", newline="") as f:
        f.write(f"# units={units} rate={rate:g} source=facebank track (MediaPipe face mesh, head motion "
                "removed)\n")
        f.write(",".join(["frame", "time"] + [f"{n}_{a}" for n in names for a in "xyz"]) + "\n")
        for i, (t, row) in enumerate(zip(times, markers)):
            cells = ["" if not np.isfinite(v) else f"{v:.6f}" for v in row.reshape(-1)]
            f.write(f"{i},{t:.6f}," + ",".join(cells) + "\n")


def gaze(points: np.ndarray) -> dict[str, float]:
    """Eye gaze from the iris landmarks: ARKit ``eyeLook*`` weights in [0, 1] (needs 478 landmarks).

    The iris centre's offset from the eye's centre, over half the eye's width (horizontal) or its
    height (vertical); a quick read-out for the terminal and for banks driven by weights. The marker
    path (the iris landmarks bound to the eyeballs in ``mediapipe-ict.toml``) needs none of it."""
    p = np.asarray(points, dtype=np.float64)
    out = {}
    # (side, iris centre, outer corner, inner corner, upper lid, lower lid); image x: subject's right eye left
    for side, iris, outer, inner, up, down in (("R", 468, 33, 133, 159, 145), ("L", 473, 263, 362, 386, 374)):
        c = (p[outer, :2] + p[inner, :2]) / 2
        half = max(np.linalg.norm(p[outer, :2] - p[inner, :2]) / 2, 1e-9)
        dx = (p[iris, 0] - c[0]) / half     # + towards the image right
        dy = (p[iris, 1] - (p[up, 1] + p[down, 1]) / 2) / half  # + down
        toward_nose = dx if side == "R" else -dx
        out[f"eyeLookIn_{side}"] = float(np.clip(toward_nose / 0.35, 0, 1))
        out[f"eyeLookOut_{side}"] = float(np.clip(-toward_nose / 0.35, 0, 1))
        out[f"eyeLookDown_{side}"] = float(np.clip(dy / 0.25, 0, 1))
        out[f"eyeLookUp_{side}"] = float(np.clip(-dy / 0.25, 0, 1))
    return out


class FaceMeshTracker:
    """MediaPipe's legacy face mesh (``mediapipe.solutions.face_mesh``) on one face, irises refined.

    ``track(frame_bgr)`` -> (478, 3) float64 pixel landmarks, or None when no face is found.
    ``static=True`` detects on every frame (still images); otherwise it tracks between frames.
    """

    def __init__(self, *, static: bool = False, min_confidence: float = 0.5) -> None:
        import mediapipe as mp

        self._mesh = mp.solutions.face_mesh.FaceMesh(
            static_image_mode=static, max_num_faces=1, refine_landmarks=True,
            min_detection_confidence=min_confidence, min_tracking_confidence=min_confidence)
        self._static = static
        self._had_face = False

    def track(self, frame_bgr: np.ndarray) -> np.ndarray | None:
        """The landmarks of one frame. A frame where the face is found afresh (the first, or after frames
        without one) is tracked twice: the first pass crops on the face detector's box and its landmarks
        are visibly off (a still face read as a 0.5 weight expression on that frame alone); the second
        crops on those landmarks, as every later frame does."""
        import cv2

        h, w = frame_bgr.shape[:2]
        rgb = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2RGB)
        res = self._mesh.process(rgb)
        if res.multi_face_landmarks and not self._had_face and not self._static:
            res = self._mesh.process(rgb)
        self._had_face = bool(res.multi_face_landmarks)
        if not res.multi_face_landmarks:
            return None
        lm = res.multi_face_landmarks[0].landmark
        return np.array([(p.x * w, p.y * h, p.z * w) for p in lm], dtype=np.float64)

    def close(self) -> None:
        self._mesh.close()


class BlendshapePeer:
    """MediaPipe's Face Landmarker task (``face_landmarker.task``): its own 52 ARKit-style blendshape scores per
    frame, the product a video user compares facebank with. ``scores(frame_bgr, t)`` -> (52,) float64 in
    ``names`` order, NaN when it finds no face. VIDEO mode (it tracks between frames, as its apps run it)."""

    def __init__(self, model: str) -> None:
        from mediapipe.tasks.python import vision
        from mediapipe.tasks.python.core.base_options import BaseOptions

        if not Path(model).is_file():
            raise SystemExit(f"facebank track: error: --peer {model}: no such model file (face_landmarker.task)")
        self._lm = vision.FaceLandmarker.create_from_options(vision.FaceLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(model)), running_mode=vision.RunningMode.VIDEO,
            num_faces=1, output_face_blendshapes=True))
        self.names: list[str] = []
        self._last_ms = -1

    def scores(self, frame_bgr: np.ndarray, t: float) -> np.ndarray:
        import cv2
        import mediapipe as mp

        ms = max(int(round(t * 1000)), self._last_ms + 1)  # VIDEO mode needs increasing timestamps
        self._last_ms = ms
        img = mp.Image(image_format=mp.ImageFormat.SRGB, data=cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2RGB))
        res = self._lm.detect_for_video(img, ms)
        if not res.face_blendshapes:
            return np.full(len(self.names) or 52, np.nan)
        cats = res.face_blendshapes[0]
        if not self.names:
            self.names = [c.category_name for c in cats]
        return np.array([c.score for c in cats], dtype=np.float64)

    def close(self) -> None:
        self._lm.close()


def _frames(args):
    """(index, time s, BGR image) from --video, --camera or --image."""
    import cv2

    if args.image:
        img = cv2.imread(args.image) if args.image != "astronaut" else _astronaut()
        if img is None:
            raise SystemExit(f"facebank track: error: {args.image}: cannot read the image")
        for i in range(args.max_frames or 1):
            yield i, i / args.rate, img
        return
    cap = cv2.VideoCapture(args.video if args.video else int(args.camera))
    if not cap.isOpened():
        what = args.video or f"camera {args.camera}"
        raise SystemExit(f"facebank track: error: {what}: cannot open")
    rate = cap.get(cv2.CAP_PROP_FPS) or args.rate
    t0 = time.monotonic()
    i = 0
    try:
        while args.max_frames is None or i < args.max_frames:
            ok, img = cap.read()
            if not ok:
                break
            t = i / rate if args.video else time.monotonic() - t0
            yield i, t, img
            i += 1
    finally:
        cap.release()


def _video_rate(path) -> float:
    import cv2

    cap = cv2.VideoCapture(path)
    rate = cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    return float(rate) if rate and rate > 0 else 0.0


def _astronaut():
    import cv2
    from skimage import data

    return cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)


def _parse_send(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        return host or "127.0.0.1", int(port)
    except ValueError:
        raise SystemExit(f"facebank track: error: --send must be HOST:PORT, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="facebank track", description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--video", metavar="FILE", help="a video file")
    src.add_argument("--camera", metavar="N", help="a camera index (0 = the first webcam)")
    src.add_argument("--image", metavar="FILE", help="a still image ('astronaut': scikit-image's), repeated")
    p.add_argument("--map", metavar="MAP.toml", help="marker map with mpNNN markers (default: all 478 landmarks)")
    p.add_argument("--send", metavar="HOST:PORT", help="stream /facebank/frame over OSC to facebank live")
    p.add_argument("--save", metavar="FILE.npz", help="save landmarks (T, 478, 3) pixels, times and image size")
    p.add_argument("--peer", metavar="MODEL.task",
                   help="with --save: also run MediaPipe's Face Landmarker task and save its blendshape scores "
                        "(the peer facebank is compared with)")
    p.add_argument("--mirror", action="store_true",
                   help="the source is mirrored (a selfie camera): flip each image before tracking, so the "
                        "performer's left drives the character's left")
    p.add_argument("--out", metavar="TAKE.csv", help="write the markers (map order, map units, head motion removed) "
                                                   "as a facebank CSV take, for facebank solve, and the head's "
                                                   "rotation beside it as TAKE.head.csv (solve --head)")
    p.add_argument("--keep-head", action="store_true",
                   help="send/write markers with head motion left in (centred and scaled on the eye corners)")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--rate", type=float, default=30.0, help="frame rate of --image / a video without one")
    p.add_argument("--realtime", action="store_true", help="pace a video at its frame rate (default: as fast as possible)")
    p.add_argument("--quiet", action="store_true", help="no per-second status line")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.map:
        names, eye_dist, units = read_track_map(args.map)
    else:
        names, eye_dist, units = [f"mp{i:03d}" for i in range(N_LANDMARKS)], 9.0, "cm"
    written = []
    head_out = None
    client = None
    if args.send:
        from pythonosc.udp_client import SimpleUDPClient

        client = SimpleUDPClient(*_parse_send(args.send))
    tracker = FaceMeshTracker(static=bool(args.image))
    peer = BlendshapePeer(args.peer) if args.peer else None
    saved_pts, saved_t, saved_peer = [], [], []
    n_found = n_frames = 0
    size = (0, 0)
    t_start = time.perf_counter()
    t_track = 0.0
    last_status = t_start
    for i, t, img in _frames(args):
        if args.realtime and args.video:
            delay = t - (time.perf_counter() - t_start)
            if delay > 0:
                time.sleep(delay)
        if args.mirror:
            img = img[:, ::-1].copy()
        size = img.shape[1], img.shape[0]
        t0 = time.perf_counter()
        pts = tracker.track(img)
        t_track += time.perf_counter() - t0
        n_frames += 1
        if pts is not None:
            n_found += 1
        if args.save:
            saved_pts.append(pts if pts is not None else np.full((N_LANDMARKS, 3), np.nan))
            saved_t.append(t)
            if peer is not None:
                saved_peer.append(peer.scores(img, t))
        if client is not None or args.out:
            # 468 landmarks (no irises): the iris markers stay NaN
            out, rot = to_markers(pts, names, eye_dist, keep_head=args.keep_head, with_head=True)
            if args.out:
                written.append((t, out, rot))
        if client is not None:
            msg = [int(i), float(t), *map(float, out.reshape(-1))]
            if not args.keep_head:  # the head rotation removed from the markers: the character's head follows it
                msg += [float(v) for v in (rot.reshape(-1) if rot is not None else np.full(9, np.nan))]
            client.send_message("/facebank/frame", msg)
        now = time.perf_counter()
        if not args.quiet and now - last_status >= 1.0:
            last_status = now
            sys.stderr.write(f"\rtrack: frame {i}, face in {n_found}/{n_frames}, "
                             f"{n_frames / max(t_track, 1e-9):.1f} frames/s\n")
    tracker.close()
    wall = time.perf_counter() - t_start
    if args.save:
        extra = {}
        if peer is not None:
            peer.close()
            extra = dict(peer_blendshapes=np.array(saved_peer, dtype=np.float64).reshape(len(saved_peer), -1),
                         peer_names=np.array(peer.names or [f"score{i}" for i in range(52)]))
        np.savez(args.save, landmarks=np.array(saved_pts, dtype=np.float64).reshape(-1, N_LANDMARKS, 3),
                 times=np.array(saved_t), size=np.array(size), mirrored=np.array(bool(args.mirror)), **extra)
    if args.out:
        rate = args.rate if not args.video else (_video_rate(args.video) or args.rate)
        times = np.array([t for t, _, _ in written])
        write_csv_take(args.out, names, times,
                       np.array([m for _, m, _ in written]).reshape(len(written), len(names), 3), rate, units)
        if not args.keep_head:  # the head motion taken out of the markers, for `facebank solve --head`
            head_out = str(Path(args.out).with_suffix("")) + ".head.csv"
            write_head_csv(head_out, times, [r for _, _, r in written])
    fps = n_frames / t_track if t_track > 0 else math.nan
    print(f"track: {n_frames} frames, face found in {n_found}; tracking {fps:.1f} frames/s = "
          f"{fps * N_LANDMARKS:,.0f} landmarks/s ({t_track / max(n_frames, 1) * 1e3:.1f} ms a frame, "
          f"{wall:.2f} s wall)" + (f"; sent {len(names)} markers in {units} to {args.send}" if client else "")
          + (f"; saved {args.save}" if args.save else "") + (f"; wrote {args.out}" if args.out else "")
          + (f" and its head motion {head_out}" if head_out and Path(head_out).exists() else ""), flush=True)
    return 0 if n_found else 1


if __name__ == "__main__":
    sys.exit(main())
