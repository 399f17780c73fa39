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

__all__ = ["N_LANDMARKS", "EYE_CORNERS", "RIGID", "TEMPLATE", "EYES", "CLOSED_APERTURE", "image_to_model",
           "template", "umeyama", "stabilise_landmarks", "eye_markers", "markers", "marker_names"]

#: landmarks with irises (refine_landmarks=True): 468 face + 2 x 5 iris
N_LANDMARKS = 478
#: outer eye corners: subject's right (image left) and subject's left
EYE_CORNERS = (33, 263)
#: landmarks on the skull's rigid part: forehead (10, 151, 9, 109, 67, 338, 297, 108, 337), nose bridge
#: and ridge (8, 168, 6, 197, 195, 5, 4, 1), outer and inner eye corners (33, 133, 362, 263)
RIGID = (33, 133, 362, 263, 168, 6, 197, 195, 5, 4, 1)
#: MediaPipe's landmarks of a frontal face in the model frame, outer eye corners 1 apart (build_maps.py)
TEMPLATE = Path(__file__).resolve().parent / "maps" / "mediapipe_template.json"


#: the eyes' own measurements, per eye (subject's R = image left on a camera that is not mirrored):
#: three lid pairs (upper, lower landmark) across the middle of the opening, the iris centre, and the
#: outer and inner corners. ``eye_markers`` turns them into relative markers for the solve.
EYES = {"R": {"lids": ((159, 145), (158, 153), (160, 144)), "iris": 468, "corners": (33, 133)},
        "L": {"lids": ((386, 374), (385, 380), (387, 373)), "iris": 473, "corners": (263, 362)}}
#: an eye whose lid opening (the mean of its lid pairs) is below this share of its width (corner to
#: corner) is shut or nearly: MediaPipe's iris landmark then follows the lid, not the eye, and is not
#: read as gaze. Open eyes measure 0.25-0.45 on the shared clips, shut ones 0.01-0.03.
CLOSED_APERTURE = 0.12


def marker_names(eye: str) -> tuple[str, ...]:
    """The relative markers ``eye_markers`` makes for one eye ("R" or "L"): lidR1..3, irisR."""
    return tuple(f"lid{eye}{i + 1}" for i in range(len(EYES[eye]["lids"]))) + (f"iris{eye}",)


def eye_markers(points: np.ndarray) -> dict[str, np.ndarray]:
    """The eyes' measurements from stabilised landmarks (T, 478, 3) (model frame, map units), as relative
    markers: name -> (T, 3) float64, NaN where not measured.

    ``lid{R,L}{1,2,3}``: upper lid landmark minus lower (the opening; bound with ``span = true``).
    ``iris{R,L}``: the iris centre's motion in the eye, conjugate: both eyes get the mean of their irises'
    vectors from their eye's corner midpoint (the two eyes turn together; MediaPipe reads an iris moving
    toward the nose farther than one moving away, and the mean is the same gaze for both), from the open
    eye alone when the other is shut (``CLOSED_APERTURE``), NaN when both are (the solve holds the gaze
    through a blink). Vergence is not measured.
    """
    p = np.asarray(points, dtype=np.float64)
    out: dict[str, np.ndarray] = {}
    iris, is_open = {}, {}
    for eye, e in EYES.items():
        gaps = [p[:, u] - p[:, l] for u, l in e["lids"]]
        for i, g in enumerate(gaps):
            out[f"lid{eye}{i + 1}"] = g
        a, b = p[:, e["corners"][0]], p[:, e["corners"][1]]
        width = np.linalg.norm((a - b)[:, :2], axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            aperture = np.mean([np.linalg.norm(g[:, :2], axis=1) for g in gaps], axis=0) / width
        is_open[eye] = aperture >= CLOSED_APERTURE  # False where NaN
        iris[eye] = p[:, e["iris"]] - (a + b) / 2
    both = is_open["R"] & is_open["L"]
    conj = np.where(both[:, None], (iris["R"] + iris["L"]) / 2,
                    np.where(is_open["R"][:, None], iris["R"], np.where(is_open["L"][:, None], iris["L"], np.nan)))
    out["irisR"] = conj
    out["irisL"] = conj.copy()
    return out


def markers(points: np.ndarray, names) -> np.ndarray:
    """Stabilised landmarks (T, L, 3) -> markers (T, K, 3) for map marker ``names``: ``mpNNN`` is landmark
    NNN, ``lid*``/``iris*`` the eyes' measurements (``eye_markers``); NaN for landmarks the frames lack."""
    p = np.asarray(points, dtype=np.float64)
    out = np.full((len(p), len(names), 3), np.nan)
    eyes = None
    for k, n in enumerate(names):
        if n.startswith("mp") and n[2:].isdigit() and int(n[2:]) < p.shape[1]:
            out[:, k] = p[:, int(n[2:])]
        elif n.startswith(("lid", "iris")) and p.shape[1] >= N_LANDMARKS:
            eyes = eye_markers(p) if eyes is None else eyes
            if n in eyes:
                out[:, k] = eyes[n]
    return out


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
