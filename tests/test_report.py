"""Report: PNGs written and non-trivial, summary numbers right on a known input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facebank.errors import FacebankError
from facebank.report import plot_true_vs_solved, summarise, write_report
from facebank.take import Take

NAMES = ("jawOpen", "eyeBlink_L", "eyeBlink_R", "mouthSmile_L", "mouthSmile_R", "browDown_L")
MARKERS = ("Chin", "LipUpper", "BrowL")


def known():
    """T = 10 frames; weights rise linearly (zero second difference) except one shape with a kink."""
    t = np.arange(10) / 10.0
    w = np.zeros((10, 6))
    w[:, 0] = np.linspace(0, 0.9, 10)        # mean 0.45, jitter 0
    w[:, 1] = 0.6                             # mean 0.6
    w[:, 2] = 0.3
    w[:, 3] = 0.2
    w[:, 4] = 0.1
    w[5, 5] = 0.5                             # mean 0.05; |d2| = 0.5, 1.0, 0.5 at three frames
    r = np.full((10, 3), 0.2)                 # residuals in cm: 2 mm
    r[3, 1] = np.nan                          # one missing sample
    r[7, :] = np.nan                          # a frame with every marker missing
    return t, w, r


def test_summary_numbers():
    t, w, r = known()
    s = summarise(names=NAMES, times=t, weights=w, residual_per_marker=r, marker_names=MARKERS, units="cm")
    assert s["frames"] == 10 and s["expressions"] == 6
    assert s["residual_rms_mm"] == pytest.approx(2.0)
    assert s["residual_max_mm"] == pytest.approx(2.0)
    assert s["residual_rms_mm_per_marker"] == {"Chin": pytest.approx(2.0), "LipUpper": pytest.approx(2.0),
                                               "BrowL": pytest.approx(2.0)}
    assert s["missing_frame_share"] == pytest.approx(0.2)
    assert s["missing_sample_share"] == pytest.approx(4 / 30)
    assert s["jitter"] == pytest.approx(2.0 / (8 * 6))
    assert s["jitter_per_shape"]["jawOpen"] == pytest.approx(0, abs=1e-12)
    assert s["jitter_per_shape"]["browDown_L"] == pytest.approx(2.0 / 8)
    assert [n for n, _ in s["top_shapes"]] == ["eyeBlink_L", "jawOpen", "eyeBlink_R", "mouthSmile_L",
                                               "mouthSmile_R"]
    assert s["top_shapes"][1][1] == pytest.approx(0.45)
    s2 = summarise(names=NAMES, times=t, weights=w, true_weights=w + 0.1)
    assert s2["weight_rmse"] == pytest.approx(0.1) and s2["weight_max_error"] == pytest.approx(0.1)


def test_missing_from_raw_take():
    t, w, _ = known()
    pos = np.zeros((10, 4, 3))
    pos[2, 0] = np.nan   # a bound marker
    pos[4, 3] = np.nan   # a marker the map does not use: not counted
    take = Take(names=MARKERS + ("Extra",), positions=pos, rate=10.0)
    s = summarise(names=NAMES, times=t, weights=w, marker_names=MARKERS, raw_take=take)
    assert s["missing_frame_share"] == pytest.approx(0.1)
    assert s["missing_per_marker"] == {"Chin": pytest.approx(0.1)}


def _png_ok(path, min_bytes=5000):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > min_bytes  # a plot, not an empty canvas
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    assert img.shape[0] > 200 and img.shape[1] > 400
    assert img[..., :3].std() > 0.05  # not a blank image


def test_write_report(tmp_path):
    t, w, r = known()
    rng = np.random.default_rng(0)
    clean = np.cumsum(rng.normal(size=(10, 3, 3)), axis=0)
    raw = Take(names=MARKERS, positions=clean + rng.normal(scale=0.5, size=clean.shape), rate=10.0)
    filt = raw.with_positions(clean)
    paths = write_report(tmp_path / "rep", names=NAMES, times=t, weights=w, residual_per_marker=r,
                         marker_names=MARKERS, raw_take=raw, filtered_take=filt, true_weights=w * 0.9,
                         units="cm")
    assert set(paths) == {"weights", "residuals", "filtering", "summary_json", "summary_txt"}
    for key in ("weights", "residuals", "filtering"):
        _png_ok(paths[key])
    s = json.loads(paths["summary_json"].read_text())
    assert s["residual_rms_mm"] == pytest.approx(2.0)
    text = paths["summary_txt"].read_text()
    assert "marker residual RMS    2.000 mm" in text and "eyeBlink_L" in text


def test_report_without_optional_inputs(tmp_path):
    t, w, _ = known()
    paths = write_report(tmp_path, names=NAMES, times=t, weights=w, residual_per_marker=None, marker_names=())
    assert set(paths) == {"weights", "summary_json", "summary_txt"}
    assert "residual_rms_mm" not in json.loads(paths["summary_json"].read_text())


def test_plot_true_vs_solved(tmp_path):
    t, w, _ = known()
    p = plot_true_vs_solved(tmp_path / "sub" / "tv.png", NAMES, t, w, w * 0.95)
    _png_ok(p)


def test_bad_inputs(tmp_path):
    t, w, r = known()
    with pytest.raises(FacebankError, match=r"weights: expected shape \(10, 6\) for 10 times and 6 names, "
                                             r"got \(10, 5\)"):
        summarise(names=NAMES, times=t, weights=w[:, :5])
    with pytest.raises(FacebankError, match=r"residual_per_marker: expected shape \(10, 3\), got \(9, 3\)"):
        summarise(names=NAMES, times=t, weights=w, residual_per_marker=r[:9], marker_names=MARKERS)
    with pytest.raises(FacebankError, match=r"report: units: unknown units 'parsec'"):
        summarise(names=NAMES, times=t, weights=w, residual_per_marker=r, marker_names=MARKERS, units="parsec")


def test_cli_report(tmp_path, capsys):
    from facebank.cli import main
    from facebank.formats.trc import write_trc
    from facebank.formats.weights import write_weights_csv

    t, w, _ = known()
    src = write_weights_csv(tmp_path / "w.csv", NAMES, t, w)
    pos = np.cumsum(np.random.default_rng(1).normal(size=(10, 3, 3)), axis=0) + 100
    pos[2, 1] = np.nan
    take_path = tmp_path / "take.trc"
    write_trc(take_path, Take(names=MARKERS, positions=pos, rate=10.0))
    out = tmp_path / "rep"
    assert main(["report", str(src), "--take", str(take_path), "--lowpass", "2", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "frames with a gap      10.0 %" in text
    for name in ("weights.png", "filtering.png", "summary.json", "summary.txt"):
        assert f"{out / name}" in text and (out / name).exists()
    assert main(["report", str(src), "--bank", "x", "-o", str(out)]) == 2
    assert "residuals need --take and --bank with --map (or a character file as --bank)" in capsys.readouterr().err
