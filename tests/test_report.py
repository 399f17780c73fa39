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


# ------------------------------------------------------------------------------------------------
# contact sheet
# ------------------------------------------------------------------------------------------------

def sphere_bank(n_lat=14, n_lon=20, radius=8.0):
    """A closed UV sphere "head" (cm, +y up, looking along +z), outward counter-clockwise, 3 expressions."""
    from facebank.bank import Bank

    lat = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    ring = np.stack([np.sin(la) * np.sin(lo), np.cos(la), np.sin(la) * np.cos(lo)], axis=-1).reshape(-1, 3)
    verts = np.concatenate([[[0, 1, 0]], ring, [[0, -1, 0]]]) * radius
    idx = lambda i, j: 1 + i * n_lon + (j % n_lon)  # noqa: E731
    tris = []
    for j in range(n_lon):
        tris.append((0, idx(0, j), idx(0, j + 1)))
        tris.append((len(verts) - 1, idx(n_lat - 2, j + 1), idx(n_lat - 2, j)))
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b, c, d = idx(i, j), idx(i, j + 1), idx(i + 1, j + 1), idx(i + 1, j)
            tris += [(a, d, c), (a, c, b)]
    tris = np.array(tris)
    p = verts[tris]
    inward = np.einsum("fd,fd->f", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p.mean(1)) < 0
    tris[inward] = tris[inward][:, ::-1]
    front = verts[:, 2] > 0
    deltas = np.zeros((3, len(verts), 3))
    deltas[0, front & (verts[:, 1] < -2), 1] = -1.5          # "jawOpen": the lower front drops
    deltas[1, front & (verts[:, 1] > 3), 1] = 0.8            # "browRaise": the upper front rises
    deltas[2, front & (np.abs(verts[:, 0]) > 3), 0] = 0.6 * np.sign(verts[front & (np.abs(verts[:, 0]) > 3), 0])
    return Bank(names=("jawOpen", "browRaise", "smile"), neutral=verts.astype(np.float32),
                deltas=deltas.astype(np.float32), face_sizes=np.full(len(tris), 3),
                face_vertices=tris.ravel())


def gesture_take(t_count=300, k=6):
    """Displacements (T, K, 3): gesture A at 50, A again at 150 (a repeat, a bit smaller), B at 230."""
    rng = np.random.default_rng(3)
    pa, pb = np.zeros((k, 3)), np.zeros((k, 3))
    pa[: k // 2, 1] = -1.0
    pb[k // 2:, 0] = 1.0
    t = np.arange(t_count)[:, None, None]
    bump = lambda c, s=8.0: np.exp(-0.5 * ((t - c) / s) ** 2)  # noqa: E731
    d = bump(50) * pa + 0.95 * bump(150) * pa + 0.6 * bump(230) * pb
    return d + rng.normal(scale=0.002, size=d.shape)


def test_pick_frames_apexes_of_distinct_gestures():
    from facebank.report import pick_frames

    d = gesture_take()
    two = pick_frames(d, 2)
    assert two.tolist() == [50, 230]                # the new gesture B before A's repeat, though smaller
    three = pick_frames(d, 3)
    assert three.tolist() == [50, 150, 230]
    four = pick_frames(d, 4)
    assert set(three) <= set(four) and np.min(np.diff(four)) >= 300 // 16  # apart, not neighbours of a peak
    # without the distinctness test the repeat of A comes first
    assert pick_frames(d, 2, distinct=0).tolist() == [50, 150]
    assert pick_frames(d[:5], 8).tolist() == [0, 1, 2, 3, 4]


def test_pick_frames_tolerates_missing_markers():
    from facebank.report import pick_frames

    d = gesture_take()
    d[40:60, 0] = np.nan              # a marker lost over A's apex
    d[230] = np.nan                   # every marker lost at B's apex: that frame has no motion
    f = pick_frames(d, 3)
    assert f[0] in range(48, 53) and 230 not in f and any(abs(x - 230) <= 3 for x in f)
    assert np.isfinite(f).all() and len(set(f.tolist())) == 3


def test_pick_frames_errors():
    from facebank.report import pick_frames

    with pytest.raises(FacebankError, match=r"pick_frames: displacements must have shape \(T, K, D\) with "
                                             r"T >= 1, got \(10, 3\)"):
        pick_frames(np.zeros((10, 3)))
    with pytest.raises(FacebankError, match=r"pick_frames: n must be >= 1, got 0"):
        pick_frames(np.zeros((10, 3, 3)), 0)


def test_render_sphere_is_a_lit_disc():
    from facebank.report import _BACKGROUND, _VIEWS, _render

    bank = sphere_bank(n_lat=30, n_lon=40)
    img = _render(bank.neutral.astype(np.float64), bank.triangles.astype(np.int64), _VIEWS["front"],
                  (-10, 10, -10, 10), 10.0)
    assert img.shape == (200, 200, 3)
    gray = img.mean(axis=2)
    yy, xx = np.mgrid[:200, :200]
    r = np.hypot(xx + 0.5 - 100, yy + 0.5 - 100)
    assert np.all(gray[r > 82] == _BACKGROUND)       # outside the 80 px radius: background
    assert np.all(gray[r < 76] != _BACKGROUND)       # inside: the surface, no holes
    # lit from the upper left: that quadrant brighter than the lower right
    assert gray[50:80, 50:80].mean() > gray[120:150, 120:150].mean() + 0.2


def _sheet_inputs(bank, t_count=60):
    """Weights with a jaw gesture then a brow gesture; marker targets and fits at 5 vertices."""
    w = np.zeros((t_count, 3))
    t = np.arange(t_count)
    w[:, 0] = np.exp(-0.5 * ((t - 15) / 4) ** 2)
    w[:, 1] = np.exp(-0.5 * ((t - 45) / 4) ** 2)
    v = bank.neutral.astype(np.float64)
    front = np.nonzero(v[:, 2] > 5)[0]
    verts = front[np.linspace(0, len(front) - 1, 5).astype(int)]
    neutral = v[verts]
    fitted = neutral + np.einsum("tn,nkd->tkd", w, bank.deltas[:, verts].astype(np.float64))
    targets = fitted + 0.05
    targets[10:20, 1] = np.nan                        # a marker lost during the jaw gesture
    targets[30] = np.nan                              # a frame without markers
    return w, targets, fitted, neutral


def test_contact_sheet(tmp_path):
    from facebank.report import write_contact_sheet

    bank = sphere_bank()
    w, targets, fitted, neutral = _sheet_inputs(bank)
    p = write_contact_sheet(tmp_path / "sub" / "sheet.png", bank, w, n=4, targets=targets, fitted=fitted,
                            neutral=neutral, times=np.arange(60) / 30.0, units="cm", title="sphere")
    assert p == tmp_path / "sub" / "sheet.png"
    _png_ok(p, min_bytes=20000)
    # picked by marker motion: both gestures' apexes are on the sheet
    from facebank.report import pick_frames

    picked = pick_frames(targets - neutral, 4)
    assert any(abs(f - 15) <= 1 for f in picked) and any(abs(f - 45) <= 1 for f in picked)
    # chosen frames, a per-marker residual, no markers at all: all written
    p2 = write_contact_sheet(tmp_path / "b.png", bank, w, frames=[15, 30, 45], targets=targets, fitted=fitted,
                             neutral=neutral, residual=np.full((60, 5), 0.1), columns=3)
    _png_ok(p2)
    p3 = write_contact_sheet(tmp_path / "c.png", bank, w, n=2)
    _png_ok(p3)


def test_contact_sheet_bad_inputs(tmp_path):
    from facebank.report import write_contact_sheet

    bank = sphere_bank()
    w, targets, fitted, neutral = _sheet_inputs(bank)
    out = tmp_path / "x.png"
    cases = [
        (dict(weights=w[:, :2]), r"weights: expected shape \(T, 3\) for the bank's 3 expressions with T >= 1, "
                                 r"got \(60, 2\)"),
        (dict(targets=targets[:50]), r"targets: expected shape \(60, K, 3\) for 60 frames, got \(50, 5, 3\)"),
        (dict(targets=targets, fitted=fitted[:, :4]), r"fitted: expected shape \(60, 5, 3\) for 60 frames, "
                                                      r"got \(60, 4, 3\)"),
        (dict(targets=targets, neutral=neutral[:3]), r"neutral: expected shape \(5, 3\) for the markers' bound "
                                                     r"points, got \(3, 3\)"),
        (dict(neutral=neutral), r"neutral: expected shape \(K, 3\) .*\(and targets or fitted with it\)"),
        (dict(frames=[3, 60]), r"frames: frame 60 is outside 0..59"),
        (dict(frames=[]), r"frames: no frame given"),
        (dict(times=np.arange(59)), r"times: expected 60 times for 60 frames, got 59"),
        (dict(names=("a", "b")), r"names: expected 3 names for the bank's expressions, got 2"),
        (dict(targets=targets, residual=np.zeros((60, 2))), r"residual: expected shape \(60,\) or \(60, K\), "
                                                            r"got \(60, 2\)"),
        (dict(units="parsec"), r"contact sheet: units: unknown units 'parsec'"),
    ]
    for kw, msg in cases:
        kw = {"weights": w, **kw}
        with pytest.raises(FacebankError, match=msg):
            write_contact_sheet(out, bank, kw.pop("weights"), **kw)
    assert not out.exists()


def test_sheet_points_from_a_pipeline(tmp_path):
    from facebank.binding import Binding
    from facebank.pipeline import FramePipeline
    from facebank.report import sheet_points, write_take_contact_sheet

    bank = sphere_bank()
    w, _, fitted, neutral = _sheet_inputs(bank)
    v = bank.neutral.astype(np.float64)
    verts = np.nonzero(v[:, 2] > 5)[0][::3]
    binding = Binding.from_vertices(verts, names=[f"m{i}" for i in range(len(verts))])
    truth = v[verts] + np.einsum("tn,nkd->tkd", w, bank.deltas[:, verts].astype(np.float64))
    pos = truth + np.random.default_rng(0).normal(scale=0.01, size=truth.shape)
    pos[20:25, 2] = np.nan
    take = Take(names=binding.names, positions=pos, rate=30.0, units="cm")
    pipe = FramePipeline.from_map(bank, binding)
    res = pipe.take(take)
    targets, fit = sheet_points(res, pipe)
    assert targets.shape == fit.shape == (60, len(verts), 3)
    np.testing.assert_allclose(targets - pipe.bound_points, res.displacements, atol=1e-12)
    assert np.isnan(targets[20:25, 2]).all() and np.isfinite(fit).all()
    # the fit is the solve's: its distance to the targets is the pipeline's residual
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.nanmean(np.sum((fit - targets) ** 2, axis=2), axis=1))
    np.testing.assert_allclose(rms, res.confidence.residual, rtol=1e-9, atol=1e-12)
    p = write_take_contact_sheet(tmp_path / "take.png", res, pipe, n=3)
    _png_ok(p)



def test_a_2d_solve_measures_its_residual_in_the_image_plane(tmp_path, monkeypatch):
    """A 2D take (x, y): the summary, the confidence and the contact sheet count x, y only, never the
    depth the take does not observe, and say so."""
    from facebank.binding import Binding
    from facebank.pipeline import FramePipeline
    from facebank.report import sheet_points, sheet_residual, write_take_contact_sheet

    from facebank.bank import Bank

    sphere = sphere_bank()
    deltas = sphere.deltas.copy()
    deltas[0, :, 2] = -0.8 * deltas[0, :, 1]  # the jaw drops and comes forward: depth a camera does not see
    bank = Bank(names=sphere.names, neutral=sphere.neutral, deltas=deltas, face_sizes=sphere.face_sizes,
                face_vertices=sphere.face_vertices)
    w, _, _, _ = _sheet_inputs(bank)
    v = bank.neutral.astype(np.float64)
    verts = np.nonzero(v[:, 2] > 5)[0][::3]
    binding = Binding.from_vertices(verts, names=[f"m{i}" for i in range(len(verts))])
    truth = v[verts] + np.einsum("tn,nkd->tkd", w, bank.deltas[:, verts].astype(np.float64))
    pos = truth[:, :, :2] + np.random.default_rng(1).normal(scale=0.02, size=truth[:, :, :2].shape)
    take = Take(names=binding.names, positions=pos, rate=30.0, units="cm")
    pipe = FramePipeline.from_map(bank, binding, dims=2)
    res = pipe.take(take)
    # by hand: the bank's x, y motion at the bound points under the solved weights against the take's
    a = bank.deltas[:, verts, :2].astype(np.float64)
    stored = take.positions.astype(np.float64)  # a take stores float32
    e = stored - stored[0]  # frame 0 is the rest face: the neutral
    miss = np.einsum("tn,nkd->tkd", res.weights, a) - e
    per_frame = np.sqrt((miss ** 2).sum(axis=2).mean(axis=1))
    np.testing.assert_allclose(res.confidence.residual, per_frame, rtol=1e-6, atol=1e-6)
    targets, fit = sheet_points(res, pipe)
    np.testing.assert_allclose(sheet_residual(targets, fit, dims=2), per_frame, rtol=1e-6, atol=1e-6)
    # counting the face's unobserved z motion (what the sheet did) is a different, larger number
    assert np.nanmean(sheet_residual(targets, fit, dims=3)) > 2 * per_frame.mean()
    rms = float(np.sqrt((miss ** 2).sum(axis=2).mean()))
    paths = write_report(tmp_path / "r", names=res.names, times=res.times, weights=res.weights,
                         residual_per_marker=res.marker_residuals(), marker_names=res.binding.names,
                         units="cm", dims=pipe.dims)
    s = json.loads(paths["summary_json"].read_text())
    assert s["residual_rms_mm"] == pytest.approx(10 * rms, rel=1e-6)
    assert s["residual_axes"] == "2D image plane (x, y)"
    assert f"marker residual RMS    {10 * rms:.3f} mm" in paths["summary_txt"].read_text()
    assert "over 2D image plane (x, y)" in paths["summary_txt"].read_text()
    import facebank.report as report

    shown = []  # the residual the sheet prints under each frame
    monkeypatch.setattr(report, "sheet_residual", lambda *a, **k: shown.append(sheet_residual(*a, **k)) or shown[-1])
    _png_ok(write_take_contact_sheet(tmp_path / "sheet.png", res, pipe, n=2))
    np.testing.assert_allclose(shown[0], per_frame, rtol=1e-6, atol=1e-6)
    with pytest.raises(FacebankError, match=r"report: dims must be 2 or 3, got 4"):
        summarise(names=res.names, times=res.times, weights=res.weights, dims=4)


def test_sheet_draws_the_parts_apart(tmp_path):
    """The eyes show an iris and pupil, turning with the gaze; a see-through card (the lashes) is left out."""
    from eyed_head import EYE_CENTRES, write_eyed_head
    from facebank.formats.obj import load_bank
    from facebank.report import _VIEWS, _render, _sheet_paint

    bank = load_bank(write_eyed_head(tmp_path / "head"), use_cache=False)
    looks, tris, paint = _sheet_paint(bank)
    assert len(tris) == len(bank.triangles) - 2          # the lash card's quad, two triangles, is not drawn
    box, px = (-6.0, 6.0, -6.0, 6.0), 20.0

    def pixel(img, p):  # the pixel under model point p in the front view
        return img[int((box[3] - p[1]) * px), int((p[0] - box[0]) * px)]

    def front_pole(eye):
        return EYE_CENTRES[eye] + [0.0, 0.0, 1.0]

    p0 = bank.neutral.astype(np.float64)
    img = _render(p0, tris, _VIEWS["front"], box, px, **paint)
    plain = _render(p0, bank.triangles.astype(np.int64), _VIEWS["front"], box, px)
    for eye in ("left", "right"):
        assert pixel(img, front_pole(eye)).max() < 0.25, f"the {eye} pupil is not dark"
    assert pixel(plain, front_pole("right")).min() > 0.5  # clay everywhere before
    side = EYE_CENTRES["right"] + [0.0, 0.7, 0.72]       # up on the white of the eye
    assert pixel(img, side).min() > 0.6 and np.ptp(pixel(img, side)) < 0.1
    # the left eye looks out (towards +x): its pupil moves off the pole, the right one stays
    w = np.zeros(bank.n_expressions)
    w[bank.index("eyeLookOut_L")] = 1.0
    turned = _render(looks.pose(p0, w), tris, _VIEWS["front"], box, px, **paint)
    assert pixel(turned, front_pole("left")).max() > 0.25
    assert pixel(turned, EYE_CENTRES["left"] + [np.sin(np.radians(30)), 0, 0]).max() < 0.25
    assert pixel(turned, front_pole("right")).max() < 0.25


def test_the_summary_names_the_frames_to_pose_first():
    """The frames an animator's pose would teach most: the largest residual first, frames at a bound, apart."""
    from facebank.report import _summary_text, summarise

    T, N, K = 400, 4, 5
    t = np.arange(T) / 30.0
    w = np.full((T, N), 0.2)
    r = np.full((T, K), 0.5)
    r[40] = 4.0      # the worst fit
    r[41] = 3.9      # too near the worst to be listed as well
    w[90, 1] = 1.0   # a weight at its bound
    s = summarise(names=[f"s{i}" for i in range(N)], times=t, weights=w, residual_per_marker=r,
                  marker_names=[f"m{k}" for k in range(K)])
    assert s["frames_to_pose"][:2] == [40, 90] and 41 not in s["frames_to_pose"] and len(s["frames_to_pose"]) == 8
    assert "frames to pose first   40, 90" in _summary_text(s)
