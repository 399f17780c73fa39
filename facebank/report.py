"""Look, don't read: plots and a summary of a solved take.

After ``retarget`` (or the demo), ``write_report`` draws the weight curves, a per-marker residual
heatmap over time and the markers before/after filtering, and writes the numbers an animator checks
first (residual RMS in mm, jitter, missing markers, top shapes) as ``summary.json`` and ``summary.txt``.
Matplotlib runs on the Agg backend: no display is needed. ``summarise`` computes the numbers alone.
``write_contact_sheet`` renders the solved face (a NumPy z-buffer, shaded; its eyes, teeth and mouth apart
from the skin, ``facebank.looks``) at the frames of largest marker motion (``pick_frames``) beside the
performer's markers and the fitted points, to judge the solve by eye.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import FacebankError
from .take import Take, unit_scale

__all__ = ["write_report", "summarise", "plot_true_vs_solved", "write_contact_sheet", "write_take_contact_sheet",
           "pick_frames", "sheet_points", "sheet_residual"]

_TOP_CURVES = 8      # weight curves drawn
_AXES = {2: "2D image plane (x, y)", 3: "3D (x, y, z)"}  # what a residual is measured over, by D
_FILTER_MARKERS = 4  # markers drawn before/after filtering


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _check(names, times, weights, where="weights") -> tuple[np.ndarray, np.ndarray]:
    w = np.asarray(weights, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    if w.ndim != 2 or w.shape != (len(t), len(names)):
        raise FacebankError(f"{where}: expected shape ({len(t)}, {len(names)}) for {len(t)} times and "
                            f"{len(names)} names, got {w.shape}")
    return t, w


def summarise(*, names: Sequence[str], times: np.ndarray, weights: np.ndarray,
              residual_per_marker: np.ndarray | None = None, marker_names: Sequence[str] = (),
              raw_take: Take | None = None, true_weights: np.ndarray | None = None,
              units: str = "mm", dims: int | None = None, lo=None, hi=None) -> dict:
    """The summary numbers of a solved take, as a JSON-able dict.

    Parameters
    ----------
    names : sequence of str, length N
    times : ndarray of shape (T,), seconds
    weights : ndarray of shape (T, N)
    residual_per_marker : ndarray of shape (T, K), in ``units``, optional
        Distance between each marker and its fitted model point; NaN where the marker is missing.
    marker_names : sequence of str, length K
    raw_take : Take, optional
        The take as recorded: missing samples are counted from it (restricted to ``marker_names``
        where it has them), else from the NaNs of ``residual_per_marker``.
    true_weights : ndarray of shape (T, N), optional
        Known weights (a synthetic take): adds the recovery error.
    units : str
        Units of ``residual_per_marker``.
    dims : int, optional
        D of the solve the residuals are from: 2 (measured in the image plane, x and y only: the depth a
        2D take does not observe is not counted) or 3. Recorded as ``residual_axes``.
    lo, hi : ndarray of shape (N,), optional
        The weights' bounds (default 0 and 1), for the frames at a bound.

    Returns keys: ``frames``, ``duration_s``, ``residual_rms_mm`` (over all valid samples), ``residual_axes``
    (with ``dims``: "2D image plane (x, y)" or "3D (x, y, z)"),
    ``residual_rms_mm_per_marker``, ``residual_max_mm``, ``jitter`` (mean |Δ²λ| over frames and shapes),
    ``jitter_per_shape``, ``missing_frame_share`` (share of frames with at least one marker missing),
    ``missing_sample_share``, ``missing_per_marker``, ``top_shapes`` ([name, mean weight], five), with the
    residuals ``frames_to_pose`` (the 8 frames an animator's pose would teach the solve most,
    ``poses.suggest_frames``: largest residual, most weights at a bound, different poses), and with
    ``true_weights`` ``weight_rmse`` and ``weight_max_error``.
    """
    t, w = _check(names, times, weights)
    if dims not in (None, 2, 3):
        raise FacebankError(f"report: dims must be 2 or 3, got {dims!r}")
    out: dict = {"frames": int(len(t)), "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
                 "expressions": int(len(names))}
    if residual_per_marker is not None:
        if dims is not None:
            out["residual_axes"] = _AXES[dims]
        r = np.asarray(residual_per_marker, dtype=np.float64)
        if r.ndim != 2 or r.shape[0] != len(t) or (marker_names and r.shape[1] != len(marker_names)):
            raise FacebankError(f"residual_per_marker: expected shape ({len(t)}, {len(marker_names) or 'K'}), "
                                f"got {r.shape}")
        mm = unit_scale(units, "mm", where="report: units")
        r = r * mm
        valid = np.isfinite(r)
        out["residual_rms_mm"] = float(np.sqrt(np.mean(r[valid] ** 2))) if valid.any() else None
        out["residual_max_mm"] = float(np.max(r[valid])) if valid.any() else None
        with np.errstate(invalid="ignore"):
            per = np.sqrt(np.nanmean(np.where(valid, r, np.nan) ** 2, axis=0)) if valid.any() else r[0]
        labels = list(marker_names) or [f"marker{k}" for k in range(r.shape[1])]
        out["residual_rms_mm_per_marker"] = {n: (None if not np.isfinite(v) else float(v))
                                             for n, v in zip(labels, per)}
        missing = ~valid
        from .poses import suggest_frames

        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # frames with no marker: NaN, not suggested
            per_frame = np.sqrt(np.nanmean(np.where(valid, r, np.nan) ** 2, axis=1))
        n = w.shape[1]
        lo_ = np.zeros(n) if lo is None else np.asarray(lo, dtype=np.float64)
        hi_ = np.ones(n) if hi is None else np.asarray(hi, dtype=np.float64)
        out["frames_to_pose"] = [int(f) for f in suggest_frames(w, per_frame, lo_, hi_, 8)]
    else:
        missing = None
    if raw_take is not None:
        idx = [raw_take.names.index(n) for n in marker_names if n in raw_take.names]
        mask = raw_take.mask[:, idx] if idx else raw_take.mask
        labels = [raw_take.names[i] for i in idx] if idx else list(raw_take.names)
        missing = ~mask
    if missing is not None and missing.size:
        out["missing_frame_share"] = float(missing.any(axis=1).mean())
        out["missing_sample_share"] = float(missing.mean())
        out["missing_per_marker"] = {n: float(v) for n, v in zip(labels, missing.mean(axis=0)) if v > 0}
    if len(t) >= 3:
        d2 = np.abs(np.diff(w, n=2, axis=0))
        out["jitter"] = float(d2.mean())
        out["jitter_per_shape"] = {n: float(v) for n, v in zip(names, d2.mean(axis=0))}
    else:
        out["jitter"] = None
    mean = w.mean(axis=0)
    order = np.argsort(-mean, kind="stable")[:5]
    out["top_shapes"] = [[str(names[i]), float(mean[i])] for i in order]
    if true_weights is not None:
        _, tw = _check(names, times, true_weights, "true_weights")
        err = w - tw
        out["weight_rmse"] = float(np.sqrt(np.mean(err ** 2)))
        out["weight_max_error"] = float(np.abs(err).max())
    return out


def _summary_text(s: dict) -> str:
    def num(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    lines = [f"frames                 {s['frames']} ({s['duration_s']:.2f} s), {s['expressions']} expressions"]
    if "residual_rms_mm" in s:
        over = f" over {s['residual_axes']}" if "residual_axes" in s else ""
        lines.append(f"marker residual RMS    {num(s['residual_rms_mm'], '.3f')} mm "
                     f"(max {num(s['residual_max_mm'], '.3f')} mm){over}")
    lines.append(f"jitter mean|d2 w|      {num(s.get('jitter'), '.5f')}")
    if "missing_frame_share" in s:
        lines.append(f"frames with a gap      {100 * s['missing_frame_share']:.1f} % "
                     f"({100 * s['missing_sample_share']:.2f} % of samples)")
    if "weight_rmse" in s:
        lines.append(f"weight error vs true   RMSE {s['weight_rmse']:.4f}, max {s['weight_max_error']:.4f}")
    if s.get("frames_to_pose"):
        lines.append("frames to pose first   " + ", ".join(map(str, s["frames_to_pose"]))
                     + "  (facebank solve --poses / calibrate --poses)")
    lines.append("top shapes by mean weight:")
    lines += [f"  {n:<24} {v:.3f}" for n, v in s["top_shapes"]]
    if s.get("residual_rms_mm_per_marker"):
        worst = sorted(((v, n) for n, v in s["residual_rms_mm_per_marker"].items() if v is not None),
                       reverse=True)[:5]
        lines.append("largest residual RMS by marker:")
        lines += [f"  {n:<24} {v:.3f} mm" for v, n in worst]
    return "\n".join(lines) + "\n"


def _curves(ax, names, t, w, idx, true=None):
    colors = _plt().rcParams["axes.prop_cycle"].by_key()["color"]
    for j, i in enumerate(idx):
        c = colors[j % len(colors)]
        ax.plot(t, w[:, i], color=c, lw=1.2, label=str(names[i]))
        if true is not None:
            ax.plot(t, true[:, i], color=c, lw=1.0, ls="--")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("weight")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)  # off the curves


def plot_true_vs_solved(path: str | os.PathLike, names: Sequence[str], times: np.ndarray,
                        true: np.ndarray, solved: np.ndarray, *, top: int = _TOP_CURVES) -> Path:
    """PNG of the ``top`` shapes with the most motion: solved weights solid, true weights dashed.

    true, solved : ndarray of shape (T, N). Returns the path written.
    """
    t, s = _check(names, times, solved, "solved")
    _, tr = _check(names, times, true, "true")
    plt = _plt()
    idx = np.argsort(-np.ptp(tr, axis=0), kind="stable")[:top]
    fig, ax = plt.subplots(figsize=(11, 4.5), dpi=100)
    _curves(ax, names, t, s, idx, tr)
    rmse = float(np.sqrt(np.mean((s - tr) ** 2)))
    ax.set_title(f"solved (solid) vs true (dashed) weights: RMSE {rmse:.4f}")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def write_report(outdir: str | os.PathLike, *, names: Sequence[str], times: np.ndarray, weights: np.ndarray,
                 residual_per_marker: np.ndarray | None, marker_names: Sequence[str],
                 raw_take: Take | None = None, filtered_take: Take | None = None,
                 true_weights: np.ndarray | None = None, units: str = "mm",
                 dims: int | None = None, lo=None, hi=None) -> dict[str, Path]:
    """Write the plots and summary of a solved take into ``outdir``.

    Parameters are those of ``summarise``, plus ``filtered_take`` (the take after stabilisation or
    filtering, same markers as ``raw_take``) for the before/after plot.

    Returns
    -------
    dict with the paths written: ``weights`` (weights.png: the 8 shapes with the largest mean weight,
    true weights dashed when given), ``residuals`` (residuals.png: marker x time heatmap in mm, gaps
    grey), ``filtering`` (filtering.png: x/y/z of the 4 markers the filter changed most, raw vs filtered),
    ``summary_json`` and ``summary_txt``. A plot whose inputs are absent is not written.
    """
    out = Path(outdir)
    summary = summarise(names=names, times=times, weights=weights, residual_per_marker=residual_per_marker,
                        marker_names=marker_names, raw_take=raw_take, true_weights=true_weights, units=units,
                        dims=dims, lo=lo, hi=hi)
    t, w = _check(names, times, weights)
    tw = None if true_weights is None else _check(names, times, true_weights, "true_weights")[1]
    out.mkdir(parents=True, exist_ok=True)
    plt = _plt()
    paths: dict[str, Path] = {}

    # weight curves
    idx = np.argsort(-w.mean(axis=0), kind="stable")[:_TOP_CURVES]
    fig, ax = plt.subplots(figsize=(11, 4.5), dpi=100)
    _curves(ax, names, t, w, idx, tw)
    ax.set_title("top shapes by mean weight" + (" (dashed: true)" if tw is not None else ""))
    fig.tight_layout()
    paths["weights"] = out / "weights.png"
    fig.savefig(paths["weights"])
    plt.close(fig)

    # residual heatmap
    if residual_per_marker is not None:
        r = np.asarray(residual_per_marker, dtype=np.float64) * unit_scale(units, "mm")
        labels = list(marker_names) or [f"marker{k}" for k in range(r.shape[1])]
        fig, ax = plt.subplots(figsize=(10, max(3.0, 0.16 * len(labels) + 1.2)), dpi=100)
        cmap = plt.get_cmap("magma").with_extremes(bad="0.75")
        finite = r[np.isfinite(r)]
        vmax = float(np.percentile(finite, 99)) if finite.size else 1.0
        im = ax.imshow(np.ma.masked_invalid(r.T), aspect="auto", interpolation="nearest", cmap=cmap,
                       vmin=0, vmax=max(vmax, 1e-9), extent=(t[0], t[-1], len(labels) - 0.5, -0.5))
        ax.set_yticks(range(len(labels)))
        ax.set_yticklabels(labels, fontsize=6)
        ax.set_xlabel("time (s)")
        rms = summary.get("residual_rms_mm")
        over = f" over {summary['residual_axes']}" if "residual_axes" in summary else ""
        ax.set_title(f"marker residual (mm){over}, RMS {rms:.3f} mm; grey: missing" if rms is not None
                     else f"marker residual (mm){over}")
        fig.colorbar(im, ax=ax, label="mm")
        fig.tight_layout()
        paths["residuals"] = out / "residuals.png"
        fig.savefig(paths["residuals"])
        plt.close(fig)

    # markers before / after filtering
    if raw_take is not None and filtered_take is not None:
        common = [n for n in raw_take.names if n in filtered_take.names]
        if common and raw_take.n_frames == filtered_take.n_frames:
            a = raw_take.select(common).positions.astype(np.float64)
            b = filtered_take.to_units(raw_take.units).select(common).positions.astype(np.float64)
            with np.errstate(invalid="ignore"):
                change = np.nanmean(np.linalg.norm(a - b, axis=2), axis=0)
            change = np.where(np.isfinite(change), change, -1)
            pick = np.argsort(-change, kind="stable")[:_FILTER_MARKERS]
            fig, axes = plt.subplots(len(pick), 1, figsize=(10, 2.2 * len(pick)), dpi=100, sharex=True,
                                     squeeze=False)
            tt = raw_take.times
            for ax, k in zip(axes[:, 0], pick):
                for d, c in zip(range(a.shape[2]), ("tab:red", "tab:green", "tab:blue")):
                    # each axis about its own mean, so the three fit one panel
                    mu = np.nanmean(a[:, k, d]) if np.isfinite(a[:, k, d]).any() else 0.0
                    ax.plot(tt, a[:, k, d] - mu, color=c, lw=0.6, alpha=0.45)
                    ax.plot(tt, b[:, k, d] - mu, color=c, lw=1.2, label="xyz"[d])
                ax.set_ylabel(f"{common[k]}\n({raw_take.units})", fontsize=8)
                ax.grid(alpha=0.3)
            axes[0, 0].legend(fontsize=7, ncol=3, loc="upper right")
            axes[0, 0].set_title("markers before (thin) and after (thick) filtering, about their mean")
            axes[-1, 0].set_xlabel("time (s)")
            fig.tight_layout()
            paths["filtering"] = out / "filtering.png"
            fig.savefig(paths["filtering"])
            plt.close(fig)

    paths["summary_json"] = out / "summary.json"
    paths["summary_json"].write_text(json.dumps(summary, indent=1) + "\n")
    paths["summary_txt"] = out / "summary.txt"
    paths["summary_txt"].write_text(_summary_text(summary))
    return paths


# ------------------------------------------------------------------------------------------------
# contact sheet: the solved face at the frames of largest motion, beside the markers
# ------------------------------------------------------------------------------------------------
# Model convention: +y up, the face looks along +z (ICT-FaceKit, ARKit, glTF). Views are orthographic.

#: view rotations, rows (screen right, screen up, toward the camera)
_VIEWS = {"front": np.eye(3),
          "side": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])}  # from the face's right
_CLAY = np.array([0.84, 0.76, 0.70])
_BACKGROUND = 0.96
_TARGET_COLOR = "#d62728"   # the performer's markers
_FIT_COLOR = "#1f57b4"      # the fitted points on the face


def pick_frames(displacements: np.ndarray, n: int = 8, *, min_gap: int | None = None,
                distinct: float = 0.5) -> np.ndarray:
    """The frames of largest marker motion, distinct gestures first, spread over the take.

    The motion of frame t is m(t) = sqrt(mean_k |d_k(t)|^2) over the markers present. Candidates are the
    apexes of movements (frames with the largest m within +-min_gap/2). Frames are chosen greedily by
    m(t) * (0.4 + 0.6 novelty(t)), at least ``min_gap`` frames apart (default T / (4 n)), where novelty
    is min(1, rho / distinct) and rho the smallest relative pose distance |d_t - d_q| / max(|d_t|, |d_q|)
    (over the markers both have) to a frame q already chosen: an exact repeat of a chosen gesture counts
    for 0.4 of its motion, so a new gesture of half its size comes first, and a small twitch does not
    beat a large gesture held in a new way. With too few candidates the other frames fill in, apart
    where possible.

    Parameters
    ----------
    displacements : ndarray of shape (T, K, D)
        Marker displacements from the neutral (any units), NaN where missing.
    n : int
        Frames wanted (all T frames when T <= n).
    min_gap : int, optional
    distinct : float
        Relative pose distance from which two frames count as different gestures; 0 turns it off.

    Returns
    -------
    ndarray of shape (min(n, T),), int64, increasing.
    """
    d = np.asarray(displacements, dtype=np.float64)
    if d.ndim != 3 or d.shape[0] == 0:
        raise FacebankError(f"pick_frames: displacements must have shape (T, K, D) with T >= 1, got {d.shape}")
    if int(n) < 1:
        raise FacebankError(f"pick_frames: n must be >= 1, got {n}")
    n, t_count = int(n), d.shape[0]
    if t_count <= n:
        return np.arange(t_count, dtype=np.int64)
    gap = max(1, t_count // (4 * n)) if min_gap is None else max(1, int(min_gap))
    motion, ok = _motion(d)
    flat = np.where(ok[..., None], d, 0.0).reshape(t_count, -1)            # (T, K*D), 0 where missing
    okr = np.repeat(ok, d.shape[2], axis=1)
    # candidates: the apex of each movement (the largest motion within +-gap/2 frames)
    cand = (motion >= _running_max(motion, max(1, gap // 2))) & (motion > 0)
    novelty = np.ones(t_count)      # min over the chosen of the relative pose distance, over distinct
    free = np.ones(t_count, bool)   # not within gap frames of a chosen one
    chosen: list[int] = []
    while len(chosen) < n:
        pool = free & cand
        if not pool.any():
            pool = free & (motion > 0)
        if not pool.any():
            pool = ~np.isin(np.arange(t_count), chosen)
        score = np.where(pool, motion * (0.4 + 0.6 * novelty), -np.inf)
        f = int(np.argmax(score))
        chosen.append(f)
        free[max(0, f - gap): f + gap + 1] = False
        if distinct > 0:
            both = okr & okr[f]
            diff = np.linalg.norm(np.where(both, flat - flat[f], 0.0), axis=1)
            scale = np.maximum(np.linalg.norm(np.where(both, flat, 0.0), axis=1),
                               np.linalg.norm(np.where(both, flat[f], 0.0), axis=1))
            rel = np.where(scale > 0, diff / np.where(scale > 0, scale, 1.0), 1.0)
            novelty = np.minimum(novelty, np.minimum(1.0, rel / distinct))
    return np.sort(np.asarray(chosen, dtype=np.int64))


def _motion(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RMS displacement per frame over the present markers (0 with none): d (T, K, D) -> (T,), present (T, K)."""
    ok = np.isfinite(d).all(axis=2)
    sq = np.where(ok, np.sum(np.where(ok[..., None], d, 0.0) ** 2, axis=2), 0.0)
    return np.sqrt(sq.sum(axis=1) / np.maximum(ok.sum(axis=1), 1)), ok


def _running_max(x: np.ndarray, half: int) -> np.ndarray:
    """max(x[i - half : i + half + 1]) for every i (a sparse table: O(T log half))."""
    width = 2 * half + 1
    pad = np.concatenate([np.full(half, -np.inf), x, np.full(half, -np.inf)])
    m, span = pad.copy(), 1                       # m[i] = max(pad[i : i + span])
    while 2 * span <= width:
        m[: len(m) - span] = np.maximum(m[: len(m) - span], m[span:])
        span *= 2
    return np.maximum(m[: len(x)], m[width - span: width - span + len(x)])


def sheet_points(result, pipeline) -> tuple[np.ndarray, np.ndarray]:
    """The contact sheet's markers from a solved take: (targets, fitted), each (T, K, 3) float64, model units.

    targets = bound point + the displacement the face explains, in the character's scale (the head motion
    the rigid columns took removed, divided by the marker's motion ratio m_k; NaN where the marker is
    missing; a 2D take's z displacement is 0); fitted = bound point + A w (the face's point under each
    marker). ``result`` is a ``TakeResult`` of ``pipeline`` (a ``FramePipeline``); the bound points are
    ``pipeline.bound_points``.
    """
    bound = np.asarray(pipeline.bound_points, dtype=np.float64)
    e = np.asarray(result.face_displacements, dtype=np.float64)
    if result.binding.scales is not None:
        e = e / result.binding.scales[None, :, None]
    if e.shape[2] < 3:
        e = np.concatenate([e, np.zeros(e.shape[:2] + (3 - e.shape[2],))], axis=2)
    bank = result.fit_bank if result.fit_bank is not None else pipeline.face_bank
    a = result.binding.points(bank.deltas)                              # (N, K, 3)
    fitted = bound + np.einsum("tn,nkd->tkd", np.asarray(result.weights, dtype=np.float64), a)
    return bound + e, fitted


def sheet_residual(targets: np.ndarray, fitted: np.ndarray, *, dims: int = 3) -> np.ndarray:
    """Per-frame RMS distance (T,) between ``fitted`` and ``targets`` (T, K, 3) over their present markers,
    on the first ``dims`` axes: 2 for a 2D solve (the image plane; its targets carry no depth), 3 else.
    Model units; NaN for a frame with no marker."""
    d = np.asarray(fitted, dtype=np.float64) - np.asarray(targets, dtype=np.float64)
    with np.errstate(invalid="ignore"), _quiet():
        return np.sqrt(np.nanmean(np.sum(d[..., :dims] ** 2, axis=2), axis=1))


def write_take_contact_sheet(path: str | os.PathLike, result, pipeline, *, frames: Sequence[int] | None = None,
                             n: int = 8) -> Path:
    """``write_contact_sheet`` for a ``TakeResult`` of a ``FramePipeline``: everything taken from the two."""
    targets, fitted = sheet_points(result, pipeline)
    return write_contact_sheet(path, pipeline.face_bank, result.weights, frames=frames, n=n, targets=targets,
                               fitted=fitted, neutral=pipeline.bound_points, times=result.times,
                               names=result.names, units=pipeline.units, dims=pipeline.dims,
                               title=f"{pipeline.name}: {Path(str(result.take.source)).name}")


def _markers(value, where: str, t: int, k: int | None) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 3 or a.shape[0] != t or a.shape[2] != 3 or (k is not None and a.shape[1] != k):
        raise FacebankError(f"{where}: expected shape ({t}, {'K' if k is None else k}, 3) for {t} frames, "
                            f"got {a.shape}")
    return a


def write_contact_sheet(path: str | os.PathLike, bank, weights: np.ndarray, *,
                        frames: Sequence[int] | None = None, n: int = 8, targets: np.ndarray | None = None,
                        fitted: np.ndarray | None = None, neutral: np.ndarray | None = None,
                        times: np.ndarray | None = None, names: Sequence[str] | None = None,
                        residual: np.ndarray | None = None, units: str = "cm", columns: int = 2,
                        title: str = "", dims: int = 3) -> Path:
    """PNG of the solved face at a few frames, each beside the markers it was solved from.

    Per frame: the face rebuilt from ``weights`` (its eyes turned with the gaze weights, where
    ``facebank.looks`` finds eyes that turn) and rendered shaded from the front and from its right
    side, each part of the bank in its own colour (skin, eyes with iris and pupil, teeth, a dark mouth), the targets (red rings) and fitted points (blue dots) drawn on it at their positions, and two
    panels of the markers' motion from ``neutral``, magnified (red: the performer, blue: the face), with
    the frame number and time, the three largest weights and the residual. A strip on top shows the
    marker motion over the take and where the frames are. Model convention: +y up, the face looks
    along +z.

    Parameters
    ----------
    path : output PNG
    bank : Bank
        The face bank the weights index: V vertices, N expressions, its triangles.
    weights : ndarray of shape (T, N)
    frames : sequence of int, optional
        Frames to show; default ``pick_frames(targets - neutral, n)`` (without targets: the face's own
        motion at a sample of its vertices).
    n : int
        Frames picked when ``frames`` is not given.
    targets : ndarray of shape (T, K, 3), optional
        The performer's stabilised markers in model space (bound point + displacement), model units;
        NaN where missing.
    fitted : ndarray of shape (T, K, 3), optional
        The face's points under the markers (bound point + A w), model units.
    neutral : ndarray of shape (K, 3), optional
        The bound points on the neutral face (``FramePipeline.bound_points``): needed for the motion
        panels and for picking by marker motion.
    times : ndarray of shape (T,), seconds, optional
    names : sequence of str, length N, optional (default ``bank.names``)
    residual : ndarray of shape (T,) or (T, K), model units, optional
        Per-frame RMS (or per-marker) residual; default: RMS |fitted - targets| over the present markers,
        on their first ``dims`` axes.
    units : str
        The model's units (residuals are shown in mm).
    dims : int
        D of the solve: 2 measures the default residual in the image plane (x, y; a 2D take's targets
        carry no depth, so the fitted points' z motion is not a miss) and says "2D" beside it; 3 over x, y, z.
    columns : int
        Frames per row of the sheet.
    title : str

    Returns the path written. ``sheet_points`` / ``write_take_contact_sheet`` build the marker inputs
    from a ``TakeResult``.
    """
    w = np.asarray(weights, dtype=np.float64)
    nx = bank.n_expressions
    if w.ndim != 2 or w.shape[1] != nx or w.shape[0] == 0:
        raise FacebankError(f"weights: expected shape (T, {nx}) for the bank's {nx} expressions with T >= 1, "
                            f"got {w.shape}")
    t_count = w.shape[0]
    names = tuple(bank.names if names is None else names)
    if len(names) != nx:
        raise FacebankError(f"names: expected {nx} names for the bank's expressions, got {len(names)}")
    tg = None if targets is None else _markers(targets, "targets", t_count, None)
    k = None if tg is None else tg.shape[1]
    ft = None if fitted is None else _markers(fitted, "fitted", t_count, k)
    k = k if k is not None else (None if ft is None else ft.shape[1])
    nu = None
    if neutral is not None:
        nu = np.asarray(neutral, dtype=np.float64)
        if k is None or nu.shape != (k, 3):
            raise FacebankError(f"neutral: expected shape ({'K' if k is None else k}, 3) for the markers' bound "
                                f"points{' (and targets or fitted with it)' if k is None else ''}, got {nu.shape}")
    tm = None
    if times is not None:
        tm = np.asarray(times, dtype=np.float64).reshape(-1)
        if len(tm) != t_count:
            raise FacebankError(f"times: expected {t_count} times for {t_count} frames, got {len(tm)}")
    mm = 1.0 if units == "px" else unit_scale(units, "mm", where="contact sheet: units")
    if dims not in (2, 3):
        raise FacebankError(f"dims: must be 2 or 3, got {dims!r}")
    res_unit = "px" if units == "px" else "mm"
    if residual is not None:
        r = np.asarray(residual, dtype=np.float64)
        if r.ndim == 2 and r.shape[0] == t_count and (k is None or r.shape[1] == k):
            with np.errstate(invalid="ignore"), _quiet():
                r = np.sqrt(np.nanmean(r * r, axis=1))
        elif r.shape != (t_count,):
            raise FacebankError(f"residual: expected shape ({t_count},) or ({t_count}, K), got {r.shape}")
    elif tg is not None and ft is not None:
        r = sheet_residual(tg, ft, dims=dims)
    else:
        r = None
    if int(columns) < 1:
        raise FacebankError(f"columns: must be >= 1, got {columns}")

    # the motion the frames are picked on, and shown in the strip
    if tg is not None and nu is not None:
        motion_src, motion_label = tg - nu, "marker motion"
    else:
        # the 256 vertices the bank moves most stand for the face
        energy = np.einsum("nvd,nvd->v", bank.deltas, bank.deltas)
        sub = bank.deltas[:, np.argsort(-energy, kind="stable")[:256]].astype(np.float32)   # (N, 256, 3)
        motion_src = np.einsum("tn,nvd->tvd", w.astype(np.float32), sub)
        motion_label = "face motion"
    if frames is None:
        picked = pick_frames(motion_src, n)
    else:
        picked = np.asarray(list(frames), dtype=np.int64).reshape(-1)
        if picked.size == 0:
            raise FacebankError("frames: no frame given")
        bad = picked[(picked < 0) | (picked >= t_count)]
        if bad.size:
            raise FacebankError(f"frames: frame {int(bad[0])} is outside 0..{t_count - 1}")
    motion = _motion(motion_src)[0]

    # the faces, and the boxes both views frame (the markers' region with a margin, else the mesh)
    faces = bank.neutral.astype(np.float64) + np.tensordot(w[picked], bank.deltas.astype(np.float32),
                                                           axes=1).astype(np.float64)
    ref = nu[np.isfinite(nu).all(axis=1)] if nu is not None else bank.neutral.astype(np.float64)
    if len(ref) < 2:
        ref = bank.neutral.astype(np.float64)
    lo_, hi_ = ref.min(axis=0), ref.max(axis=0)
    m = 0.12 * float(max(hi_[0] - lo_[0], hi_[1] - lo_[1]))
    v0, v1 = lo_[1] - 1.6 * m, hi_[1] + 0.6 * m                         # room below for an open jaw
    side_w = max(hi_[2] - lo_[2] + 2.5 * m, 0.75 * (v1 - v0))
    boxes = {"front": (lo_[0] - m, hi_[0] + m, v0, v1), "side": (hi_[2] + m - side_w, hi_[2] + m, v0, v1)}
    size = v1 - v0
    px_per_unit = 320.0 / size
    looks, tris, paint = _sheet_paint(bank)

    # magnification of the motion panels: the largest shown motion about a tenth of the box
    gain = 1.0
    if nu is not None:
        parts = [np.linalg.norm(a[picked] - nu, axis=2) for a in (tg, ft) if a is not None]
        big = np.nanpercentile(np.concatenate([p.ravel() for p in parts]), 90) if parts else np.nan
        if np.isfinite(big) and big > 0:
            raw = 0.1 * size / big
            gain = float(max([1.0] + [g for g in (1.5, 2, 3, 5, 10, 20, 30, 50, 100) if g <= raw]))

    plt = _plt()
    n_show = len(picked)
    cols = min(int(columns), n_show)
    rows = -(-n_show // cols)
    # the layout in inches: per frame a title, then the panels side by side at one scale
    ph, gap, title_h, cell_gap, head_h, margin = 2.7, 0.04, 0.42, 0.3, 1.75, 0.15
    views = ("front", "side") * (2 if nu is not None else 1)
    widths = [ph * (boxes[v][1] - boxes[v][0]) / size for v in views]
    cell_w = sum(widths) + gap * (len(widths) - 1)
    cell_h = title_h + ph
    fig_w = 2 * margin + cols * cell_w + (cols - 1) * cell_gap
    fig_h = head_h + rows * (cell_h + cell_gap) + margin
    fig = plt.figure(figsize=(fig_w, fig_h), dpi=100)
    _sheet_header(fig, (margin, fig_h - head_h, fig_w - 2 * margin, head_h), (fig_w, fig_h), motion, tm, picked,
                  motion_label, title, gain, nu is not None, units, (tg is not None, ft is not None), dims)
    # side views show the markers on the camera's side of the face (and the midline), not those behind it
    near = np.ones(k or 0, bool)
    if k:
        xk = nu[:, 0] if nu is not None else np.nanmedian((tg if tg is not None else ft)[:, :, 0], axis=0)
        mid = np.nanmedian(xk) if np.isfinite(xk).any() else 0.0
        near = ~(xk > mid + 0.04 * size)
    neutral_imgs = {}
    if nu is not None:
        for v in ("front", "side"):
            neutral_imgs[v] = _fade(_render(bank.neutral.astype(np.float64), tris, _VIEWS[v], boxes[v],
                                            px_per_unit, **paint))
    for j, f in enumerate(picked):
        row, col = divmod(j, cols)
        left = margin + col * (cell_w + cell_gap)
        top = fig_h - head_h - row * (cell_h + cell_gap)
        x = left
        axes = []
        for wd in widths:
            axes.append(fig.add_axes([x / fig_w, (top - cell_h) / fig_h, wd / fig_w, ph / fig_h]))
            x += wd + gap
        face = looks.pose(faces[j], w[f])   # the eyes turned with the gaze
        for ax, v in zip(axes[:2], ("front", "side")):
            _show(ax, _render(face, tris, _VIEWS[v], boxes[v], px_per_unit, **paint), boxes[v])
            rot = _VIEWS[v]
            for arr, style in ((tg, dict(s=16, facecolors="none", edgecolors=_TARGET_COLOR, lw=0.8)),
                               (ft, dict(s=5, color=_FIT_COLOR, lw=0))):
                if arr is not None:
                    q = arr[f] @ rot.T
                    shown = near if v == "side" else slice(None)
                    ax.scatter(q[shown, 0], q[shown, 1], **style)
        for ax, v in zip(axes[2:], ("front", "side")):
            _show(ax, neutral_imgs[v], boxes[v])
            rot = _VIEWS[v]
            shown = near if v == "side" else np.ones(len(nu), bool)
            base = nu @ rot.T
            ax.scatter(base[shown, 0], base[shown, 1], s=3, color="0.35", lw=0)
            for arr, colr, wdt in ((tg, _TARGET_COLOR, 0.012), (ft, _FIT_COLOR, 0.007)):
                if arr is None:
                    continue
                dv = (arr[f] - nu) @ rot.T * gain
                good = np.isfinite(dv).all(axis=1) & shown
                ax.quiver(base[good, 0], base[good, 1], dv[good, 0], dv[good, 1], angles="xy", scale_units="xy",
                          scale=1, color=colr, width=wdt, headwidth=3, headlength=3.5, headaxislength=3)
        labels = ["front", "side"] + ([f"motion x{gain:g}: front", "side"] if nu is not None else [])
        for ax, lab in zip(axes, labels):
            ax.text(0.03, 0.98, lab, transform=ax.transAxes, fontsize=7, va="top", color="0.25")
        when = f"frame {int(f)}" + (f"  ·  {tm[f]:.2f} s" if tm is not None else "")
        plane = " (2D)" if dims == 2 else ""
        res_txt = "" if r is None or not np.isfinite(r[f]) else f"  ·  residual {r[f] * mm:.2f} {res_unit}{plane}"
        order = np.argsort(-w[f], kind="stable")[:3]
        tops = ",  ".join(f"{names[i]} {w[f, i]:.2f}" for i in order)
        fig.text((left + cell_w / 2) / fig_w, top / fig_h, f"{when}{res_txt}\n{tops}", ha="center", va="top",
                 fontsize=8.5)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


class _quiet:
    """Silence numpy's 'mean of empty slice' for frames with every marker missing (they read NaN)."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)


def _sheet_header(fig, rect, fig_size, motion, times, picked, label, title, gain, have_motion, units,
                  drawn=(True, True), dims: int = 3) -> None:
    """The sheet's title, key and the motion strip with the picked frames; rect (left, bottom, w, h) inches."""
    left, bottom, width, height = rect
    fw, fh = fig_size
    key = "; ".join(part for part, shown in (
        ("red rings: the performer's stabilised markers (bound point + displacement)" if dims == 3 else
         "red rings: the performer's 2D markers (bound point + x, y displacement; no depth measured)", drawn[0]),
        ("blue dots: the fitted points on the face (bound point + A w)", drawn[1]),
        (f"motion panels: from the neutral bound points (grey), magnified x{gain:g}", have_motion)) if shown)
    fig.text(0.5, (bottom + height - 0.05) / fh, (title + " — " if title else "") + f"the solved face at "
             f"{len(picked)} frames of largest {label} (peaks, one per distinct gesture)\n" + key, ha="center",
             va="top", fontsize=8.5)
    ax = fig.add_axes([(left + 0.55) / fw, (bottom + 0.38) / fh, (width - 0.7) / fw, (height - 0.95) / fh])
    x = times if times is not None else np.arange(len(motion))
    mm = 1.0 if units == "px" else unit_scale(units, "mm")
    ax.plot(x, motion * mm, color="0.3", lw=0.9)
    ax.scatter(x[picked], motion[picked] * mm, color=_TARGET_COLOR, s=16, zorder=3)
    for f in picked:
        ax.annotate(str(int(f)), (x[f], motion[f] * mm), textcoords="offset points", xytext=(0, 4),
                    ha="center", fontsize=6.5, color=_TARGET_COLOR)
    ax.set_xlim(x[0], x[-1] if len(x) > 1 else x[0] + 1)
    ax.set_ylim(0, max(float(np.max(motion * mm)) * 1.25, 1e-9))
    ax.set_ylabel(f"RMS {label}\n({'px' if units == 'px' else 'mm'})", fontsize=7)
    ax.set_xlabel("time (s)" if times is not None else "frame", fontsize=7, labelpad=1)
    ax.tick_params(labelsize=6.5)
    ax.grid(alpha=0.3)


def _show(ax, img, box) -> None:
    u0, u1, v0, v1 = box
    ax.imshow(img, extent=(u0, u1, v0, v1), origin="upper", interpolation="antialiased")
    ax.set_xlim(u0, u1)
    ax.set_ylim(v0, v1)
    ax.set_aspect("equal")
    ax.set_axis_off()


def _fade(img: np.ndarray) -> np.ndarray:
    return 1.0 - 0.35 * (1.0 - img)


def _sheet_paint(bank):
    """The bank's parts shaded apart (eyes, teeth, a dark mouth; see-through layers left out):
    (its ``Looks``, the triangles drawn (F, 3) int64, ``_render``'s colors and specular for them)."""
    from .looks import KINDS, SHADING, bank_looks

    looks = bank_looks(bank)
    kind = looks.triangle_kind
    shown = kind != KINDS.index("hidden")
    paint = dict(colors=_display(looks.colors),
                 specular=np.array([SHADING[k]["specular"] for k in KINDS])[kind[shown]])
    return looks, np.asarray(bank.triangles, dtype=np.int64)[shown], paint


def _display(linear: np.ndarray) -> np.ndarray:
    """Linear RGB (the viewer's colours) -> the sheet's display values (sRGB's gamma, near enough)."""
    return np.clip(linear, 0.0, 1.0).astype(np.float64) ** (1.0 / 2.2)


def _render(positions: np.ndarray, tris: np.ndarray, rot: np.ndarray, box, px_per_unit: float, *,
            colors: np.ndarray | None = None, specular: np.ndarray | None = None) -> np.ndarray:
    """Orthographic z-buffered render with per-pixel (Phong-interpolated) normals: (H, W, 3) floats in [0, 1].

    positions (V, 3) model units; tris (F, 3) counter-clockwise seen from outside (back faces culled);
    rot the view rows (screen right, up, toward the camera); box (u0, u1, v0, v1) the framed area;
    colors (V, 3) display colours per vertex, interpolated (default clay); specular (F,) each
    triangle's highlight strength (default 0.12).
    """
    u0, u1, v0, v1 = box
    width = max(1, int(round((u1 - u0) * px_per_unit)))
    height = max(1, int(round((v1 - v0) * px_per_unit)))
    p = positions @ rot.T                                                # view space: u, v, toward camera
    a, b, c = p[tris[:, 0]], p[tris[:, 1]], p[tris[:, 2]]
    fn = np.cross(b - a, c - a)
    # vertex normals: area-weighted face normals, summed per vertex
    vn = np.zeros_like(p)
    for corner in range(3):
        for d in range(3):
            vn[:, d] += np.bincount(tris[:, corner], fn[:, d], minlength=len(p))
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
    xs = (p[:, 0] - u0) * px_per_unit
    ys = (v1 - p[:, 1]) * px_per_unit
    img = np.full((height, width, 3), _BACKGROUND)
    front = fn[:, 2] > 0                                                 # back faces culled
    tris = tris[front]
    if specular is not None:
        specular = np.asarray(specular, dtype=np.float64)[front]
    tx, ty = xs[tris], ys[tris]                                          # (F, 3) pixel coordinates
    x0 = np.maximum(np.ceil(np.minimum(np.minimum(tx[:, 0], tx[:, 1]), tx[:, 2]) - 0.5), 0).astype(np.int64)
    x1 = np.minimum(np.floor(np.maximum(np.maximum(tx[:, 0], tx[:, 1]), tx[:, 2]) - 0.5), width - 1).astype(np.int64)
    y0 = np.maximum(np.ceil(np.minimum(np.minimum(ty[:, 0], ty[:, 1]), ty[:, 2]) - 0.5), 0).astype(np.int64)
    y1 = np.minimum(np.floor(np.maximum(np.maximum(ty[:, 0], ty[:, 1]), ty[:, 2]) - 0.5), height - 1).astype(np.int64)
    nxp, nyp = x1 - x0 + 1, y1 - y0 + 1
    den = (ty[:, 1] - ty[:, 2]) * (tx[:, 0] - tx[:, 2]) + (tx[:, 2] - tx[:, 1]) * (ty[:, 0] - ty[:, 2])
    keep = (nxp > 0) & (nyp > 0) & (np.abs(den) > 1e-12)
    if not keep.any():
        return img
    idx = np.nonzero(keep)[0]
    tris, tx, ty, x0, y0, nxp, nyp, den = (a[idx] for a in (tris, tx, ty, x0, y0, nxp, nyp, den))
    if specular is not None:
        specular = specular[idx]
    keep = np.ones(len(idx), bool)
    # barycentrics and depth are affine in the pixel centre (X, Y): l = a X + b Y + c per triangle
    dinv = np.where(keep, 1.0 / np.where(keep, den, 1.0), 0.0)
    a0 = (ty[:, 1] - ty[:, 2]) * dinv
    b0 = (tx[:, 2] - tx[:, 1]) * dinv
    c0 = -a0 * tx[:, 2] - b0 * ty[:, 2]
    a1 = (ty[:, 2] - ty[:, 0]) * dinv
    b1 = (tx[:, 0] - tx[:, 2]) * dinv
    c1 = -a1 * tx[:, 2] - b1 * ty[:, 2]
    z = p[:, 2][tris]
    az = a0 * (z[:, 0] - z[:, 2]) + a1 * (z[:, 1] - z[:, 2])
    bz = b0 * (z[:, 0] - z[:, 2]) + b1 * (z[:, 1] - z[:, 2])
    cz = c0 * (z[:, 0] - z[:, 2]) + c1 * (z[:, 1] - z[:, 2]) + z[:, 2]
    coef = np.stack([a0, b0, c0, a1, b1, c1, az, bz, cz], axis=1).astype(np.float32)
    # triangles grouped by the power-of-two size of their pixel box, each group tested on a fixed grid
    sx = np.where(keep, np.ceil(np.log2(np.maximum(nxp, 1))).astype(np.int64), -1)
    sy = np.where(keep, np.ceil(np.log2(np.maximum(nyp, 1))).astype(np.int64), -1)
    pix_l, dep_l, tri_l = [], [], []
    for kx, ky in set(zip(sx[keep].tolist(), sy[keep].tolist())):
        sel = np.nonzero((sx == kx) & (sy == ky))[0]
        ox, oy = np.meshgrid(np.arange(1 << kx), np.arange(1 << ky))
        ox, oy = ox.ravel(), oy.ravel()
        X = (x0[sel, None] + ox).astype(np.float32) + np.float32(0.5)
        Y = (y0[sel, None] + oy).astype(np.float32) + np.float32(0.5)
        cf = coef[sel]
        l0 = cf[:, 0:1] * X + cf[:, 1:2] * Y + cf[:, 2:3]
        l1 = cf[:, 3:4] * X + cf[:, 4:5] * Y + cf[:, 5:6]
        tol = np.float32(-1e-5)
        inside = (l0 >= tol) & (l1 >= tol) & (l0 + l1 <= 1 - tol)
        inside &= (ox < nxp[sel, None]) & (oy < nyp[sel, None])
        r, c = np.nonzero(inside)
        pix_l.append((y0[sel[r]] + oy[c]) * width + x0[sel[r]] + ox[c])
        dep_l.append(cf[r, 6] * X[r, c] + cf[r, 7] * Y[r, c] + cf[r, 8])
        tri_l.append(sel[r])
    pix = np.concatenate(pix_l)
    depth = np.concatenate(dep_l)
    g = np.concatenate(tri_l)
    zbuf = np.full(width * height, -np.inf, dtype=np.float32)
    np.maximum.at(zbuf, pix, depth)
    win = depth >= zbuf[pix]
    pix, g = pix[win], g[win]
    X = (pix % width).astype(np.float64) + 0.5
    Y = (pix // width).astype(np.float64) + 0.5
    l0 = (a0[g] * X + b0[g] * Y + c0[g])[:, None]
    l1 = (a1[g] * X + b1[g] * Y + c1[g])[:, None]
    l2 = 1.0 - l0 - l1
    t3 = tris[g]
    nrm = l0 * vn[t3[:, 0]] + l1 * vn[t3[:, 1]] + l2 * vn[t3[:, 2]]
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    # a key light from the upper left front (lit from above, lips, brows and the jaw line cast their
    # gradients down), a soft fill from the right, a little specular to show the curvature
    key = np.array([-0.45, 0.6, 0.66]); key /= np.linalg.norm(key)
    fill = np.array([0.7, -0.1, 0.7]); fill /= np.linalg.norm(fill)
    half = key + np.array([0.0, 0.0, 1.0]); half /= np.linalg.norm(half)
    lam = np.clip(nrm @ key, 0, None)
    shade = 0.16 + 0.72 * lam + 0.22 * np.clip(nrm @ fill, 0, None)
    strength = 0.12 if specular is None else specular[g]
    spec = strength * np.clip(nrm @ half, 0, None) ** 30
    albedo = _CLAY if colors is None else l0 * colors[t3[:, 0]] + l1 * colors[t3[:, 1]] + l2 * colors[t3[:, 2]]
    col = np.clip(shade[:, None] * albedo + spec[:, None], 0, 1)
    flat = img.reshape(-1, 3)
    flat[pix] = col
    return img
