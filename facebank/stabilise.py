"""Head stabilisation: remove the rigid head motion from a take before the solve.

A least-squares rigid fit (Kabsch) of the user's stable markers (forehead, nose bridge, temples) maps
every frame back into the reference frame's head coordinates; the removed pose is kept per frame so an
exporter can animate the head with it. Fits run in float64; the stabilised take is stored as float32.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .errors import FacebankError
from .take import Take

__all__ = ["fit_pose", "kabsch", "HeadPoses", "head_poses", "stabilise", "apply_poses"]

# A marker set whose second principal spread is below this fraction of the first is collinear: the
# rotation about that line is not determined.
_COLLINEAR = 1e-3


def kabsch(P: np.ndarray, Q: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid motion: minimize sum_k w_k ||R P_k + t - Q_k||^2 over rotations R and t.

    Parameters
    ----------
    P, Q : ndarray of shape (K, 3)
        Corresponding points (K >= 3, not collinear for a unique R).
    weights : ndarray of shape (K,), optional
        Non-negative weights w_k (default 1).

    Returns
    -------
    R : ndarray of shape (3, 3), float64, a proper rotation (det +1)
    t : ndarray of shape (3,), float64
        So that Q ~= P @ R.T + t.
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape != Q.shape:
        raise FacebankError(f"kabsch: P and Q must both have shape (K, 3), got {P.shape} and {Q.shape}")
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(P),) or np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
        raise FacebankError(f"kabsch: weights must be {len(P)} finite non-negative numbers, not all zero")
    if len(P) < 3:
        raise FacebankError(f"kabsch: need at least 3 point pairs, got {len(P)}")
    R, t = kabsch_batch(P[None], Q[None], w[None])
    return R[0], t[0]


def kabsch_batch(P: np.ndarray, Q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kabsch for a batch (trusts its inputs): P, Q (B, K, 3), w (B, K) -> R (B, 3, 3), t (B, 3). Zero weight = unused."""
    ws = w.sum(axis=1, keepdims=True)
    ws = np.where(ws > 0, ws, 1.0)
    pc = np.einsum("bk,bkd->bd", w, P) / ws
    qc = np.einsum("bk,bkd->bd", w, Q) / ws
    H = np.einsum("bk,bki,bkj->bij", w, P - pc[:, None], Q - qc[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("bji,bkj->bik", Vt, U)))  # det(V U^T)
    d = np.where(d == 0, 1.0, d)
    D = np.ones((len(P), 3))
    D[:, 2] = d
    R = np.einsum("bji,bj,bkj->bik", Vt, D, U)  # V diag(1,1,d) U^T
    t = qc - np.einsum("bij,bj->bi", R, pc)
    return R, t


@dataclass(frozen=True, eq=False)
class HeadPoses:
    """The rigid head motion of a take.

    Attributes
    ----------
    poses : ndarray of shape (T, 4, 4), float64
        Transform from reference head coordinates to frame t: x_t = R_t x_ref + t_t (take units).
    held : ndarray of shape (T,), bool
        Frames with fewer than 3 valid non-collinear stable markers: the previous pose was held.
    n_used : ndarray of shape (T,), int
        Stable markers used by each frame's fit.
    rms : ndarray of shape (T,), float64
        RMS distance of the stable markers from the fitted rigid motion (take units); NaN when held.
    stable : tuple of str
        The stable marker names.
    centroid : ndarray of shape (3,), float64
        Centroid of the stable markers in the reference frame.
    """

    poses: np.ndarray
    held: np.ndarray
    n_used: np.ndarray
    rms: np.ndarray
    stable: tuple[str, ...]
    centroid: np.ndarray

    @property
    def rotation_deg(self) -> np.ndarray:
        """Rotation angle of each frame's pose relative to the reference, degrees, shape (T,)."""
        tr = np.trace(self.poses[:, :3, :3], axis1=1, axis2=2)
        return np.degrees(np.arccos(np.clip((tr - 1) / 2, -1, 1)))

    @property
    def translation(self) -> np.ndarray:
        """Translation of each frame's pose, shape (T, 3), take units (about the take's origin)."""
        return self.poses[:, :3, 3]

    def displacement(self, point: np.ndarray) -> np.ndarray:
        """Rigid displacement R_t p + t_t - p of a reference-frame point p (3,), shape (T, 3).

        With p the stable markers' centroid this is the head's own translation, independent of where the
        capture volume's origin lies.
        """
        p = np.asarray(point, dtype=np.float64)
        return np.einsum("bij,j->bi", self.poses[:, :3, :3], p) + self.poses[:, :3, 3] - p


def head_poses(take: Take, stable: Sequence[str], *, reference: int = 0) -> HeadPoses:
    """Fit the rigid head pose of every frame to the reference frame (see ``stabilise``)."""
    stable = tuple(stable)
    if take.dims != 3:
        raise FacebankError(f"{take.source}: stabilisation needs 3D markers, the take has D = {take.dims}")
    missing = [n for n in stable if n not in take.names]
    if missing:
        raise FacebankError(f"{take.source}: stable markers {missing} are not in the take "
                            f"(it has {len(take.names)} markers)")
    if len(set(stable)) < 3:
        raise FacebankError(f"stabilise: need at least 3 distinct stable markers, got {list(stable)}")
    if not -take.n_frames <= reference < take.n_frames:
        raise FacebankError(f"{take.source}: reference frame {reference} is outside 0..{take.n_frames - 1}")
    reference %= take.n_frames
    idx = [take.names.index(n) for n in dict.fromkeys(stable)]
    S = take.positions[:, idx].astype(np.float64)  # (T, S, 3)
    ok = np.isfinite(S).all(axis=2)
    ref = S[reference]
    ok &= ok[reference][None]
    if not _spread_ok(np.where(ok[reference][:, None], ref, 0.0)[None], ok[reference][None])[0]:
        raise FacebankError(
            f"{take.source}: reference frame {reference} has {int(ok[reference].sum())} valid stable markers "
            f"of {list(stable)}; expected at least 3 that are not collinear")
    w = ok.astype(np.float64)
    P = np.broadcast_to(np.where(ok[reference][:, None], ref, 0.0), S.shape)
    Q = np.where(ok[..., None], S, 0.0)
    good = _spread_ok(np.where(ok[..., None], P, 0.0), ok)
    R, t = kabsch_batch(P, Q, w)
    fit = np.einsum("bij,bkj->bki", R, P) + t[:, None]
    err2 = (((fit - Q) ** 2).sum(axis=2) * w).sum(axis=1) / np.maximum(w.sum(axis=1), 1)
    rms = np.where(good, np.sqrt(err2), np.nan)
    poses = np.tile(np.eye(4), (take.n_frames, 1, 1))
    poses[:, :3, :3] = R
    poses[:, :3, 3] = t
    held = ~good
    if held.any():
        # hold the previous good pose; frames before the first good one take that first good pose
        last = np.where(good, np.arange(take.n_frames), -1)
        last = np.maximum.accumulate(last)
        first_good = int(np.argmax(good))
        src = np.where(last >= 0, last, first_good)
        poses = poses[src]
    return HeadPoses(poses=poses, held=held, n_used=ok.sum(axis=1), rms=rms, stable=stable,
                     centroid=ref[ok[reference]].mean(axis=0))


def fit_pose(reference: np.ndarray, current: np.ndarray) -> np.ndarray | None:
    """One frame's head pose (4, 4) from the stable markers, as ``head_poses`` fits each frame of a take.

    reference, current : ndarray of shape (S, 3): the stable markers in the reference (neutral) frame and
    now, NaN where missing. Returns x_now = R x_ref + t as a 4x4 matrix, or None when fewer than 3
    non-collinear markers are valid in both (the caller holds its last pose).
    """
    P = np.asarray(reference, dtype=np.float64)[None]
    Q = np.asarray(current, dtype=np.float64)[None]
    ok = np.isfinite(P).all(axis=2) & np.isfinite(Q).all(axis=2)
    P0 = np.where(ok[..., None], P, 0.0)
    if not _spread_ok(P0, ok)[0]:
        return None
    R, t = kabsch_batch(P0, np.where(ok[..., None], Q, 0.0), ok.astype(np.float64))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R[0], t[0]
    return pose


def _spread_ok(P: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Whether each frame's valid points (B, K, 3) span a plane: >= 3 points, not collinear."""
    n = ok.sum(axis=1)
    w = ok.astype(np.float64)
    c = np.einsum("bk,bkd->bd", w, P) / np.maximum(n, 1)[:, None]
    X = (P - c[:, None]) * w[..., None]
    ev = np.linalg.eigvalsh(np.einsum("bki,bkj->bij", X, X))  # ascending
    return (n >= 3) & (ev[:, 1] > (_COLLINEAR ** 2) * np.maximum(ev[:, 2], 1e-300))


def apply_poses(positions: np.ndarray, poses: np.ndarray, *, inverse: bool = False) -> np.ndarray:
    """Map points through per-frame poses.

    positions : ndarray of shape (T, K, 3); poses : ndarray of shape (T, 4, 4).
    ``inverse=False`` maps reference coordinates into frame t (x_t = R x + t); ``inverse=True`` maps frame t
    back into reference coordinates. NaN stays NaN. Returns float64.
    """
    X = np.asarray(positions, dtype=np.float64)
    R = poses[:, :3, :3]
    t = poses[:, :3, 3]
    if inverse:
        return np.einsum("bji,bkj->bki", R, X - t[:, None])
    return np.einsum("bij,bkj->bki", R, X) + t[:, None]


def stabilise(take: Take, stable: Sequence[str], *, reference: int = 0) -> tuple[Take, np.ndarray]:
    """Remove the rigid head motion of a take.

    For every frame t, the stable markers valid both in t and in the reference frame give the rigid fit
    ``minimize sum_k ||R_t s_k(ref) + t_t - s_k(t)||^2`` (Kabsch); every marker of frame t is then mapped
    back into the reference frame's head coordinates, x' = R_t^T (x - t_t). A frame with fewer than 3
    valid non-collinear stable markers holds the previous pose (a warning gives the count).

    Parameters
    ----------
    take : Take, positions (T, K, 3)
    stable : sequence of str
        Marker names that move rigidly with the skull (forehead, nose bridge, temples), at least 3.
    reference : int
        Frame whose head coordinates the output uses (default 0, the neutral frame).

    Returns
    -------
    stabilised : Take
        Same names, rate and units; positions (T, K, 3) float32 in reference head coordinates.
    poses : ndarray of shape (T, 4, 4), float64
        Transform from reference head coordinates to frame t (the removed head motion).
    """
    hp = head_poses(take, stable, reference=reference)
    if hp.held.any():
        warnings.warn(f"{take.source}: {int(hp.held.sum())} of {take.n_frames} frames have fewer than 3 "
                      "valid non-collinear stable markers; they hold the previous head pose", stacklevel=2)
    out = apply_poses(take.positions, hp.poses, inverse=True)
    return take.with_positions(out.astype(np.float32)), hp.poses
