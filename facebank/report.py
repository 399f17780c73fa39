"""Look, don't read: plots and a summary of a solved take.

After ``retarget`` (or the demo), ``write_report`` draws the weight curves, a per-marker residual
heatmap over time and the markers before/after filtering, and writes the numbers an animator checks
first (residual RMS in mm, jitter, missing markers, top shapes) as ``summary.json`` and ``summary.txt``.
Matplotlib runs on the Agg backend: no display is needed. ``summarise`` computes the numbers alone.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import FacebankError
from .take import Take, unit_scale

__all__ = ["write_report", "summarise", "plot_true_vs_solved"]

_TOP_CURVES = 8      # weight curves drawn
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
              units: str = "mm") -> dict:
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

    Returns keys: ``frames``, ``duration_s``, ``residual_rms_mm`` (over all valid samples),
    ``residual_rms_mm_per_marker``, ``residual_max_mm``, ``jitter`` (mean |Δ²λ| over frames and shapes),
    ``jitter_per_shape``, ``missing_frame_share`` (share of frames with at least one marker missing),
    ``missing_sample_share``, ``missing_per_marker``, ``top_shapes`` ([name, mean weight], five), and with
    ``true_weights`` ``weight_rmse`` and ``weight_max_error``.
    """
    t, w = _check(names, times, weights)
    out: dict = {"frames": int(len(t)), "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
                 "expressions": int(len(names))}
    if residual_per_marker is not None:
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
        lines.append(f"marker residual RMS    {num(s['residual_rms_mm'], '.3f')} mm "
                     f"(max {num(s['residual_max_mm'], '.3f')} mm)")
    lines.append(f"jitter mean|d2 w|      {num(s.get('jitter'), '.5f')}")
    if "missing_frame_share" in s:
        lines.append(f"frames with a gap      {100 * s['missing_frame_share']:.1f} % "
                     f"({100 * s['missing_sample_share']:.2f} % of samples)")
    if "weight_rmse" in s:
        lines.append(f"weight error vs true   RMSE {s['weight_rmse']:.4f}, max {s['weight_max_error']:.4f}")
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
                 true_weights: np.ndarray | None = None, units: str = "mm") -> dict[str, Path]:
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
                        marker_names=marker_names, raw_take=raw_take, true_weights=true_weights, units=units)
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
        ax.set_title(f"marker residual (mm), RMS {rms:.3f} mm; grey: missing" if rms is not None
                     else "marker residual (mm)")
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
