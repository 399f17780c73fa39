"""MediaPipe landmarks -> head-stabilised markers: the video path's pose removal, before the solve.

Shared by the tracker process (``.venv-track``, numpy < 2; it imports this file by path) and by
facebank (``facebank.track.video``), so it imports only numpy and the standard library.

Why a similarity fit on rigid landmarks, and not MediaPipe's facial transformation matrix: the legacy
face mesh (the model that ships inside the mediapipe wheel) gives no matrix; the Tasks API's
``FaceLandmarker`` does, but it needs a separate ``.task`` model download, and its matrix is itself a
weighted Procrustes fit of the same landmarks onto MediaPipe's canonical face under an assumed camera
(focal length, principal point) that a video file does not state. Fitting here keeps one set of
numbers (pixels x, y; z as MediaPipe scales it) and uses the landmarks that skin motion moves least.

What is rigid and what is not: x, y are pixels; z is a relative depth MediaPipe scales like x (it grows
with the face's size in the image, but it is weakly determined). A face that moves nearer the camera
grows in x, y and z by one factor, so the fit is a similarity (scale s, rotation R, translation t),
``frame = s R reference + t``, found by weighted Umeyama on ``RIGID`` (forehead, nose bridge and
tip, eye corners), reweighted once so that a landmark that moved with the skin (an eye corner in a
squint) counts less. The fit is exactly equivariant: a frame that is a similarity of another gives the
same stabilised markers. Perspective (a turn of the head seen by a near camera) is not a similarity of
the landmarks and stays in as residual motion; the solve's rigid nuisance columns (``rigid=True``)
absorb its rigid part. Positions are float64 here.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["N_LANDMARKS", "EYE_CORNERS", "RIGID", "TEMPLATE", "image_to_model", "template", "umeyama",
           "stabilise_landmarks"]

#: landmarks with irises (refine_landmarks=True): 468 face + 2 x 5 iris
N_LANDMARKS = 478
#: outer eye corners: subject's right (image left) and subject's left
EYE_CORNERS = (33, 263)
#: landmarks on the skull's rigid part: forehead (10, 151, 9, 109, 67, 338, 297, 108, 337), nose bridge
#: and ridge (8, 168, 6, 197, 195, 5, 4, 1), outer and inner eye corners (33, 133, 362, 263)
RIGID = (33, 133, 362, 263, 168, 6, 197, 195, 5, 4, 1)
#: MediaPipe's landmarks of a frontal face in the model frame, outer eye corners 1 apart (build_maps.py)
TEMPLATE = Path(__file__).resolve().parent / "maps" / "mediapipe_template.json"


def image_to_model(points: np.ndarray) -> np.ndarray:
    """Pixel landmarks (..., L, 3) (x right, y down, z negative towards the camera) -> the model frame:
    +x the subject's left as a camera facing them sees it, +y up, +z out of the face. No scaling."""
    p = np.asarray(points, dtype=np.float64)
    return p * np.array([1.0, -1.0, -1.0])


def template(eye_corner_distance: float = 1.0) -> np.ndarray:
    """The reference face (478, 3) float64, model frame, centred on the eye corners' midpoint, scaled so
    the outer eye corners lie ``eye_corner_distance`` apart (map units)."""
    data = json.loads(TEMPLATE.read_text())
    return np.asarray(data["landmarks"], dtype=np.float64) * float(eye_corner_distance)


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None):
    """Weighted similarity ``dst ~ s R src + t`` (Umeyama 1991).

    minimize  sum_k w_k |s R src_k + t - dst_k|^2  over s > 0, R in SO(3), t

    src, dst : (K, 3) float64; weights : (K,) >= 0 or None. Returns (s, R (3, 3), t (3,)); s is NaN
    when the weighted ``src`` points coincide.
    """
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    a, b = src - ms, dst - md
    cov = (b * w[:, None]).T @ a
    u, sig, vt = np.linalg.svd(cov)
    d = np.array([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    r = (u * d) @ vt
    var = float(w @ (a ** 2).sum(1))
    s = float((sig * d).sum() / var) if var > 0 else float("nan")
    return s, r, md - s * r @ ms


def stabilise_landmarks(points: np.ndarray, reference: np.ndarray, *, rigid=RIGID, reweight: bool = True):
    """Remove the head's similarity motion from tracked landmarks.

    Parameters
    ----------
    points : ndarray of shape (T, L, 3)
        Landmark positions in the model frame (``image_to_model``), any scale; NaN rows for frames
        without a face.
    reference : ndarray of shape (L, 3)
        The head frame to bring every frame into (``template(eye_corner_distance)``), map units.
    rigid : sequence of int
        The landmarks the fit uses.
    reweight : bool
        Refit once with Cauchy weights (scale: twice the median residual of the first fit).

    Returns
    -------
    stabilised : ndarray of shape (T, L, 3), float64, map units: ``(R^T (p - t)) / s`` per frame
    poses : ndarray of shape (T, 4, 4), float64: ``[[s R, t], [0, 1]]`` taking the reference to the
        frame (NaN for frames without a face, or with fewer than 4 rigid landmarks, or degenerate ones)
    """
    pts = np.asarray(points, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)[list(rigid)]
    idx = list(rigid)
    out = np.full_like(pts, np.nan)
    poses = np.full((len(pts), 4, 4), np.nan)
    for f in range(len(pts)):
        q = pts[f, idx]
        ok = np.isfinite(q).all(1)
        if ok.sum() < 4:
            continue
        s, r, t = umeyama(ref[ok], q[ok])
        if reweight:
            res = np.linalg.norm((s * ref[ok]) @ r.T + t - q[ok], axis=1)
            c = max(2.0 * float(np.median(res)), 1e-12)
            s, r, t = umeyama(ref[ok], q[ok], 1.0 / (1.0 + (res / c) ** 2))
        if not (np.isfinite(s) and s > 0):  # the rigid landmarks coincide: no pose
            continue
        out[f] = ((pts[f] - t) @ r) / s
        poses[f, :3, :3] = s * r
        poses[f, :3, 3] = t
        poses[f, 3] = (0, 0, 0, 1)
    return out, poses
