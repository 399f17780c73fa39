"""The neutral face of a take: the marker positions that displacements are measured from.

Runs after stabilisation and low-pass, before displacements are formed. Frame 0 of a capture is rarely
a rest face (the performer is already talking, or the jaw hangs a little), so by default each marker's
neutral is the density peak of its own trajectory nearest a start: where the marker sits most of the
time. The pipeline starts it from the performer's registered rest face when the map has one (a take
may begin mid-gesture), else from frame 0. Computation in float64.
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np

from .errors import FacebankError
from .take import Take, unit_scale

__all__ = ["NeutralMethod", "estimate_neutral", "densest_samples", "carry_neutral", "DEFAULT_BANDWIDTH_MM"]

NeutralMethod = Literal["density", "frame"]
_METHODS = get_args(NeutralMethod)

#: Gaussian kernel bandwidth of the density neutral, millimetres: about the spread of a marker's
#: position while the face rests (tracker noise, breathing, residual head-stabilisation error), and well
#: under a typical gesture's displacement, so a gesture's poses do not merge with the rest pose.
DEFAULT_BANDWIDTH_MM = 3.0


def estimate_neutral(take: Take, *, method: NeutralMethod = "density", bandwidth: float = DEFAULT_BANDWIDTH_MM,
                     bandwidth_units: str = "mm", frame: int = 0, refine: bool = False, tol: float = 1e-6,
                     max_iter: int = 500, start: np.ndarray | None = None, search: bool = True) -> np.ndarray:
    """Neutral position of every marker of ``take``: positions (K, D), float64, in the take's units.

    ``method="density"`` (mean shift). For marker k with trajectory p_k(t) (valid frames only), the
    kernel density of its positions is

        f_k(x) = sum_t exp(-||p_k(t) - x||^2 / (2 h^2))

    and the neutral is the local maximum of f_k reached by mean shift (a fixed-point gradient ascent of
    f_k) started from p_k(frame): the densest place the marker visits that is connected to where it
    starts. A marker that rests most of the take but starts mid-gesture ends at its rest position; one
    whose frame 0 is already at rest stays there (to within h). Without ``start`` (and with ``search``,
    the default; a caller that names its start frame turns it off) a second climb starts
    at the marker's densest sample (``densest_samples``) and the denser of the two peaks is kept: a take
    that begins inside a gesture held further than h from the rest (its own dense mode) would otherwise
    keep the gesture as the neutral (3 of 8 synthetic takes that begin mid-gesture, weight RMSE 0.14-0.23
    against 0.03-0.06 with the second climb). Each marker is estimated on its own.
    The 3 mm kernel's peak is pulled toward the gestures' flanks (about 0.5 mm when the face rests 70%
    of the time). With ``refine`` the climb goes on with h/2 and then h/4, each from the previous peak,
    which removes that pull. Off by default: on the AnimFace takes the refined peaks (a rest face is not
    one sharp mode) gave worse solves (residual 1.60 -> 1.76 mm, frames at a bound 32% -> 39% on Cheeks).

    ``method="frame"``: the positions of frame ``frame`` (a marker missing there takes its nearest valid
    sample in time).

    Give the take stabilised (head motion removed) and low-passed: the density is over positions in head
    coordinates, and noise wider than h flattens the peak.

    Parameters
    ----------
    take : Take, positions (T, K, D), NaN where missing
    method : {"density", "frame"}
    bandwidth : float
        h, the Gaussian kernel's standard deviation, in ``bandwidth_units`` (default 3 mm).
    bandwidth_units : str
        Length units of ``bandwidth`` (a 2D take in "px" needs "px").
    frame : int
        Start frame of the mean shift, or the neutral frame for ``method="frame"``.
    start : ndarray of shape (K, D), optional
        Start positions of the mean shift instead (NaN rows: that marker starts at ``frame``), trusted: no
        second climb.
    search : bool
        Without ``start``, also climb from each marker's densest sample and keep the denser peak.
    refine : bool
        Continue with h/2 and h/4 (see above).
    tol : float
        Stop when every marker's step is below ``tol * h``.
    max_iter : int

    Returns
    -------
    ndarray of shape (K, D), float64, positions in ``take.units``.
    """
    if method not in _METHODS:
        raise FacebankError(f"estimate_neutral: unknown method {method!r}, expected one of {', '.join(_METHODS)}")
    n = take.n_frames
    if n == 0:
        raise FacebankError(f"{take.source}: the take has no frames")
    if not -n <= int(frame) < n:
        raise FacebankError(f"{take.source}: neutral frame {frame} is outside 0..{n - 1}")
    frame = int(frame) % n
    pos = take.positions.astype(np.float64)  # (T, K, D)
    valid = np.isfinite(pos).all(axis=2)
    given = start
    start = pos[frame].copy()
    for k in np.nonzero(~valid[frame])[0]:
        ok = np.nonzero(valid[:, k])[0]
        if len(ok) == 0:
            raise FacebankError(f"{take.source}: marker {take.names[k]} has no valid sample in any frame")
        start[k] = pos[ok[np.argmin(np.abs(ok - frame))], k]
    if method == "frame":
        return start
    if given is not None:
        g = np.asarray(given, dtype=np.float64)
        if g.shape != start.shape:
            raise FacebankError(f"estimate_neutral: start must have shape {start.shape}, got {g.shape}")
        start = np.where(np.isfinite(g).all(axis=1, keepdims=True), g, start)
    if take.units == "px" or bandwidth_units == "px":
        if take.units != bandwidth_units:
            raise FacebankError(f"estimate_neutral: bandwidth in {bandwidth_units!r} cannot be used on a take in "
                                f"{take.units!r}; give bandwidth_units={take.units!r}")
        h = float(bandwidth)
    else:
        h = float(bandwidth) * unit_scale(bandwidth_units, take.units, where="estimate_neutral: bandwidth_units")
    if not (np.isfinite(h) and h > 0):
        raise FacebankError(f"estimate_neutral: bandwidth must be a finite length > 0, got {bandwidth}")
    P = np.where(valid[..., None], pos, 0.0)
    wv = valid.astype(np.float64)
    scales = (h, h / 2, h / 4) if refine else (h,)
    x = start
    for hs in scales:
        x = _mean_shift(P, wv, x, hs, tol, int(max_iter))
    if given is None and search:
        # no trusted start (a registered rest face): a take that begins inside a held gesture further than
        # h from the rest climbs to the gesture's mode; each marker keeps the denser of that mode and the
        # one climbed from its densest sample
        y = densest_samples(pos, h, fallback=x)
        for hs in scales:
            y = _mean_shift(P, wv, y, hs, tol, int(max_iter))
        x = np.where((_density(P, wv, y, h) > _density(P, wv, x, h) * (1 + 1e-9))[:, None], y, x)
    return x


def _density(P: np.ndarray, w_valid: np.ndarray, x: np.ndarray, h: float) -> np.ndarray:
    """The kernel density f_k(x_k) of each marker (K,) over its samples P (T, K, D)."""
    d2 = ((P - x[None]) ** 2).sum(axis=2)
    return (np.exp(-0.5 * d2 / (h * h)) * w_valid).sum(axis=0)


def densest_samples(positions: np.ndarray, h: float, fallback: np.ndarray, n: int = 64) -> np.ndarray:
    """(K, D) per marker, the sample of ``positions`` (T, K, D) with the highest Gaussian kernel density
    (width ``h``) among ``n`` evenly spread samples: where a climb starts that should reach the mode the
    take holds longest, not the one nearest its first frames (the live neutral's, and the offline one's
    second climb). ``fallback`` for
    markers never seen."""
    p = np.asarray(positions, dtype=np.float64)[np.linspace(0, len(positions) - 1, min(n, len(positions))).astype(int)]
    d2 = ((p[:, None] - p[None]) ** 2).sum(axis=-1)                 # (S, S, K)
    dens = np.nansum(np.exp(-0.5 * d2 / (h * h)), axis=1)           # (S, K), NaN samples count 0
    dens[~np.isfinite(p).all(axis=-1)] = -1.0
    best = np.argmax(dens, axis=0)                                   # (K,)
    out = p[best, np.arange(p.shape[1])]
    bad = ~np.isfinite(out).all(axis=1)
    out[bad] = np.asarray(fallback, dtype=np.float64)[bad]
    return out


def _mean_shift(P: np.ndarray, w_valid: np.ndarray, x: np.ndarray, h: float, tol: float, max_iter: int) -> np.ndarray:
    """Gaussian mean shift of K points at once over their own samples P (T, K, D), weights (T, K)."""
    for _ in range(max_iter):
        d2 = ((P - x[None]) ** 2).sum(axis=2)  # (T, K)
        w = np.exp(-0.5 * d2 / (h * h)) * w_valid
        ws = w.sum(axis=0)
        # a start far from every sample (not reached from a valid start) stays put
        new = np.where(ws[:, None] > 0, np.einsum("tk,tkd->kd", w, P) / np.where(ws > 0, ws, 1.0)[:, None], x)
        step = np.sqrt(((new - x) ** 2).sum(axis=1)).max()
        x = new
        if step < tol * h:
            break
    return x


def carry_neutral(neutral: np.ndarray, names, take: Take, stable) -> np.ndarray:
    """A neutral found on another take (a rest take), carried into ``take``'s head frame.

    Each take is stabilised in its own frame 0's head coordinates, so a neutral from a separate rest
    take sits in other coordinates. The rigid motion G of

        minimize sum_s ||G n_s - q_s||^2   over rotations and translations, s over the stable markers

    with n_s the rest take's neutral and q_s the median position of each stable marker in ``take``
    (stabilised: they barely move), maps the neutral over: returns G n (K, 3) in ``take``'s units
    (both must be in the same units).

    Parameters
    ----------
    neutral : ndarray of shape (K, 3), the rest take's neutral positions
    names : sequence of K str, their marker names
    take : Take, stabilised on ``stable``
    stable : sequence of str, at least 3 stable markers present in both
    """
    from .stabilise import kabsch

    names = list(names)
    n = np.asarray(neutral, dtype=np.float64)
    if n.shape != (len(names), 3):
        raise FacebankError(f"carry_neutral: neutral must have shape ({len(names)}, 3), got {n.shape}")
    use = [m for m in stable if m in names and m in take.names]
    if len(use) < 3:
        raise FacebankError(f"carry_neutral: need 3 stable markers in both takes, got {use}")
    q = np.nanmedian(take.positions[:, [take.names.index(m) for m in use]].astype(np.float64), axis=0)
    if not np.isfinite(q).all():
        raise FacebankError(f"{take.source}: a stable marker of {use} has no valid sample")
    R, t = kabsch(n[[names.index(m) for m in use]], q)
    return n @ R.T + t
