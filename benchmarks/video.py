"""The video path on real people's faces, facebank against MediaPipe's own blendshapes, per labelled frame.

    python benchmarks/video.py [--shared ../shared/data] [--clips d3,d14] [--character CHAR.toml] [--demo]

Each clip of ``../shared/data/video`` is tracked once (``facebank track --save``, cached in
``out/video-bench/``; MediaPipe's Face Landmarker task runs beside the face mesh on the same frames,
``--peer``) and solved as the README's video path does (``facebank.track.video``: the head removed, the
video character's options). The frames were labelled by looking at them (``video_labels.toml`` beside
this script: eyes shut or open, gaze, mouth open, smile, ...); each label is scored for facebank and
for the peer on the same frames:

| label | score (facebank / peer) | criterion (facebank) |
|---|---|---|
| both_shut | mean eyeBlink_L / _R; the highest eyeLook* | >= 0.7 each, and >= the peer's; <= 0.3 |
| image_right_eye_shut / image_left_eye_shut (a wink) | the shut eye's eyeBlink, the open one's | >= 0.7, <= 0.25 |
| open | mean of the higher eyeBlink; the highest eyeLook* | <= 0.25; < 0.99 |
| gaze_image_left / _right / up / down | share of frames where both eyes turn that way; the two eyes' mean | >= 0.8; < 0.99 |
| mouth_open | mean jawOpen; mean jawForward | >= the peer's - 0.05; <= 0.3 |
| smile, pucker, brows_up, frown | mean of the label's shapes | >= the peer's - 0.05 |
| neutral | mean summed weight | reported |
| (all frames) | share of frames with any weight at a bound | <= 10 % |

Left is left: on a camera that is not mirrored the performer's left eye is on the image's right, so
``image_right_eye_shut`` scores eyeBlink_L and a gaze to the image's left is eyeLookOut_R with
eyeLookIn_L (the clips' mirroring is unknown; MediaPipe's blendshapes read them the same way).

``--demo`` also drives the embedded demo bank (``facebank.demo``: 33 shapes, no eyeballs, a head of its own;
``mediapipe-demo.toml``: landmarks only, no eye measurements) from the same landmarks and scores it on the
labels its shapes have (eyes, mouth, smile, brows; not gaze): the one thing MediaPipe's blendshapes cannot
do is drive a bank that is not ARKit's. ``--calibrate``: each clip cut in halves, each half solved with
the map's ratios fitted on the other (calibration for a person, held out). ``--live``: each clip streamed
in real time through ``facebank track --send --realtime`` into the live server; ``--causal live`` the
same frame loop (``FrameStream``) fed from the cached landmarks, without sockets or a clock, and
``--causal offline`` that loop given the offline neutral (the live neutral's share of the gap).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tomllib
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

LABELS = Path(__file__).with_name("video_labels.toml")
CACHE = REPO / "out" / "video-bench"
CHARACTER = REPO / "facebank" / "track" / "maps" / "mediapipe-ict-video-character.toml"
DEMO_MAP = REPO / "facebank" / "track" / "maps" / "mediapipe-demo.toml"
#: label -> the shapes (the character's names) whose mean is the label's score, for facebank and the peer
SHAPES = {"mouth_open": ("jawOpen",), "smile": ("mouthSmile_L", "mouthSmile_R"), "pucker": ("mouthPucker",),
          "brows_up": ("browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R"),
          "frown": ("browDown_L", "browDown_R"), "cheeks_puffed": ("cheekPuff_L", "cheekPuff_R")}
#: gaze label -> (the right eye's shape, the left eye's shape) that a look that way moves
GAZE = {"gaze_image_left": ("eyeLookOut_R", "eyeLookIn_L"), "gaze_image_right": ("eyeLookIn_R", "eyeLookOut_L"),
        "gaze_up": ("eyeLookUp_R", "eyeLookUp_L"), "gaze_down": ("eyeLookDown_R", "eyeLookDown_L")}
#: ... and the opposite shapes of each eye
_OPPOSITE = {"Out": "In", "In": "Out", "Up": "Down", "Down": "Up"}
AT_BOUND = 1e-3


def track(clip: Path, cache: Path = CACHE, *, peer: Path | None = None, mirror: bool = False) -> Path:
    """The landmarks of ``clip`` (``facebank track --save``), cached; with the peer's blendshapes."""
    from facebank.track import TRACKER, run_tracker

    cache.mkdir(parents=True, exist_ok=True)
    out = cache / f"{clip.stem}{'-mirror' if mirror else ''}.npz"
    if out.exists() and out.stat().st_mtime > max(clip.stat().st_mtime, TRACKER.stat().st_mtime):
        return out  # tracked since the clip and the tracker last changed
    args = ["--video", str(clip), "--save", str(out), "--quiet"] + (["--peer", str(peer)] if peer else [])
    done = run_tracker(args + ["--mirror"] * mirror, capture_output=True, text=True)
    if done.returncode != 0 or not out.exists():
        raise SystemExit(f"video: tracking {clip} failed:\n{done.stderr[-2000:]}")
    return out


def solve(npz: Path, pipeline, marker_map) -> tuple[np.ndarray, tuple[str, ...], np.ndarray, np.ndarray]:
    """facebank's weights (T, N) and names, the upper and lower bounds, for a tracked clip."""
    from facebank.track.video import landmarks_take, read_landmarks

    lm, times, _ = read_landmarks(npz)
    take = landmarks_take(lm, times, rate=30.0, marker_map=marker_map, source=str(npz)).take
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = pipeline.take(take)
    bank = pipeline.face_bank
    return res.weights, res.names, np.asarray(bank.lo), np.asarray(bank.hi)


class _Collect:
    """A live output that keeps every published pose by its frame time."""

    def __init__(self) -> None:
        self.got: dict[float, np.ndarray] = {}

    def send_frame(self, time: float, weights: np.ndarray, head=None) -> None:
        self.got[round(float(time), 4)] = np.array(weights, dtype=np.float64)

    def close(self) -> None:
        pass


def solve_live(clip: Path, character, n_frames: int, rate: float = 30.0) -> np.ndarray:
    """The live path on a clip: ``facebank track --send --realtime`` into a ``LiveServer`` of the character
    (its causal filter, the median-of-first-frames neutral): the published weights (T, N) by frame, NaN
    rows for frames that published none (the neutral's frames)."""
    import subprocess

    from facebank.live.server import LiveServer
    from facebank.track import MAPS, TRACKER, tracker_python

    col = _Collect()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        live = LiveServer(character.solve_bank(), character.marker_map, character=character,
                          listen=("127.0.0.1", 0), vmc=None, osc=None, outputs=[col])
    live.start()
    try:
        host, port = live.address[:2]
        done = subprocess.run([str(tracker_python()), str(TRACKER), "--video", str(clip), "--map", str(MAPS["ict-video"]),
                               "--send", f"{host}:{port}", "--quiet", "--realtime"], capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"video: streaming {clip} failed:\n{done.stderr[-2000:]}")
        time.sleep(0.3)
    finally:
        live.stop()
    W = np.full((n_frames, len(character.solve_bank().names)), np.nan)
    for t, w in col.got.items():
        f = int(round(t * rate))
        if 0 <= f < n_frames and len(w) == W.shape[1]:
            W[f] = w
    return W


def solve_causal(npz: Path, character, marker_map, neutral: str = "live") -> np.ndarray:
    """The live path's frame loop without sockets or a clock: every tracked frame through one
    ``FrameStream`` of the character (its causal filter, the live neutral: captured from the first frames,
    refined as the stream goes), in order. Deterministic, so a change to the live solve can be measured
    on a loaded machine; ``--live`` is the same path end to end. ``neutral="offline"`` gives the stream
    the offline solve's neutral of the whole clip instead (what a perfect live neutral would reach).
    The weights (T, N), NaN rows for the frames that published none."""
    from facebank.pipeline import FramePipeline
    from facebank.track.video import landmarks_take, read_landmarks

    lm, times, _ = read_landmarks(npz)
    take = landmarks_take(lm, times, rate=30.0, marker_map=marker_map, source=str(npz)).take
    pipe = FramePipeline.from_character(character)
    opts = character.options()
    names = list(take.names)
    idx = [names.index(n) if n in names else -1 for n in pipe.binding.names]
    X = np.stack([take.positions[:, j] if j >= 0 else np.full(take.positions.shape[::2], np.nan)
                  for j in idx], axis=1).astype(np.float64)  # (T, K, D) in the binding's order
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        start = pipe.prepare(take, opts).neutral if neutral == "offline" else None
        stream = pipe.stream(options=opts, neutral=start)
        W = np.full((take.n_frames, len(pipe.face_bank.names)), np.nan)
        for f in range(take.n_frames):
            r = stream.step(X[f], float(take.times[f]))
            if r is not None:
                W[f] = r.weights
    return W


def solve_calibrated(npz: Path, character, marker_map) -> np.ndarray:
    """Calibration for a person, held out: the clip cut in two halves; each half is solved with the video
    map's ratios fitted (``calibrate.fit_ratios`` under the character's options, as ``facebank calibrate
    --character`` fits them) on the other half only. The weights (T, N), both halves."""
    import dataclasses

    from facebank.calibrate import fit_ratios
    from facebank.pipeline import FramePipeline
    from facebank.track.video import landmarks_take, read_landmarks

    lms, times, _ = read_landmarks(npz)
    take = landmarks_take(lms, times, rate=30.0, marker_map=marker_map, source=str(npz)).take
    half = take.n_frames // 2
    parts = [slice(0, half), slice(half, take.n_frames)]
    cut = [dataclasses.replace(take, positions=take.positions[s], times=take.times[s] - take.times[s][0])
           for s in parts]
    import tempfile

    from facebank.character import load_character
    from facebank.formats.maptoml import write_map

    opts = character.options()
    bank = character.solve_bank()
    W = None
    with warnings.catch_warnings(), tempfile.TemporaryDirectory() as tmp:
        warnings.simplefilter("ignore")
        for i, s in enumerate(parts):
            fit = fit_ratios(bank, marker_map, [cut[1 - i]], l1=opts.l1, rigid=opts.rigid,
                             lowpass_hz=opts.lowpass_hz, bandwidth_mm=opts.neutral_bandwidth)
            fitted = load_character(character.path, bank=character.bank,
                                    marker_map=write_map(Path(tmp) / f"half{i}.toml", fit.marker_map))
            w = FramePipeline.from_character(fitted).take(cut[i]).weights
            W = np.zeros((take.n_frames, w.shape[1])) if W is None else W
            W[s] = w
    return W


def peer_weights(npz: Path, names) -> np.ndarray | None:
    """The peer's scores in facebank's names (T, N) (NaN for shapes it has not), or None without a peer."""
    from facebank.names import map_weights

    d = np.load(npz)
    if "peer_blendshapes" not in d:
        return None
    pn = [str(n) for n in d["peer_names"]]
    keep = [i for i, n in enumerate(pn) if n != "_neutral"]
    P = d["peer_blendshapes"][:, keep]
    out = map_weights([pn[i] for i in keep], np.nan_to_num(P), list(names))
    have = np.isin(np.arange(len(names)), [j for j, n in enumerate(names) if _has(n, [pn[i] for i in keep])])
    out[:, ~have] = np.nan
    return out


def _has(name, peer_names) -> bool:
    from facebank.names import canonical

    return bool(set(canonical(name)) & {c for p in peer_names for c in canonical(p)})


def frames(ranges, n: int) -> np.ndarray:
    idx = [f for a, b in ranges for f in range(int(a), int(b) + 1) if f < n]
    return np.array(sorted(set(idx)), dtype=int)


def col(W, names, n):
    return W[:, list(names).index(n)] if n in names else np.full(len(W), np.nan)


def score(label: str, W: np.ndarray, names, f: np.ndarray) -> dict:
    """The label's numbers on frames ``f`` for one weight matrix (facebank's or the peer's; frames with no
    weights, a live stream's neutral frames, are left out)."""
    f = f[~np.isnan(W[f]).all(axis=1)]
    if not len(f):
        return {}
    g = lambda n: col(W, names, n)[f]  # noqa: E731
    if label == "both_shut":
        look = [g(n) for n in names if n.startswith("eyeLook")]
        return {"L": float(np.mean(g("eyeBlink_L"))), "R": float(np.mean(g("eyeBlink_R"))),
                "look": float(np.mean(np.max(look, axis=0))) if look else float("nan")}
    if label in ("image_right_eye_shut", "image_left_eye_shut"):
        shut, other = ("L", "R") if label == "image_right_eye_shut" else ("R", "L")
        return {"shut": float(np.mean(g(f"eyeBlink_{shut}"))), "open": float(np.mean(g(f"eyeBlink_{other}")))}
    if label == "open":
        look = [n for n in names if n.startswith("eyeLook")]
        return {"blink": float(np.mean(np.fmax(g("eyeBlink_L"), g("eyeBlink_R")))),
                "look_max": float(np.nanmax([np.nanmax(g(n)) for n in look])) if look else float("nan")}
    if label in GAZE:
        r, l = GAZE[label]
        ro, lo = (f"eyeLook{_OPPOSITE[s.split('_')[0][7:]]}_{s[-1]}" for s in (r, l))
        way = (g(r) > g(ro) + 0.05) & (g(l) > g(lo) + 0.05)
        both = np.fmax(g(r), g(l))
        return {"same_way": float(np.mean(way)), "mean": float(np.mean((g(r) + g(l)) / 2)),
                "max": float(np.nanmax(both))}
    if label == "mouth_open":
        return {"jawOpen": float(np.mean(g("jawOpen"))), "jawForward": float(np.mean(g("jawForward")))}
    if label in SHAPES:
        return {"mean": float(np.nanmean([g(n) for n in SHAPES[label] if n in names]))}
    if label == "neutral":
        return {"sum": float(np.mean(np.nansum(W[f], axis=1)))}
    return {}


def passes(label: str, fb: dict, peer: dict | None) -> bool | None:
    """The issue's criterion for facebank on one label (None: reported only)."""
    p = peer or {}
    if not fb:
        return None
    if label == "both_shut":  # shut, and not read as a look
        ok = fb["L"] >= 0.7 and fb["R"] >= 0.7 and not fb["look"] > 0.3
        return ok and (not p or (fb["L"] >= p["L"] - 1e-9 and fb["R"] >= p["R"] - 1e-9))
    if label.endswith("_eye_shut"):
        return fb["shut"] >= 0.7 and fb["open"] <= 0.25
    if label == "open":
        return fb["blink"] <= 0.25 and not fb["look_max"] >= 0.99
    if label in GAZE:
        return fb["same_way"] >= 0.8 and fb["max"] < 0.99
    if label == "mouth_open":
        return not fb["jawForward"] > 0.3 and (not p or fb["jawOpen"] >= p["jawOpen"] - 0.05)
    if label in SHAPES:
        return not p or not np.isfinite(p["mean"]) or fb["mean"] >= p["mean"] - 0.05
    return None


def at_bound(W: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Share of frames with any weight at its upper bound (or at a lower bound below 0)."""
    hit = (W >= hi - AT_BOUND) | ((lo < 0) & (W <= lo + AT_BOUND))
    return float(hit.any(axis=1)[~np.isnan(W).all(axis=1)].mean())


def most_at_bound(W: np.ndarray, names, lo: np.ndarray, hi: np.ndarray) -> str:
    """The shape most often at a bound, with its share of frames."""
    hit = ((W >= hi - AT_BOUND) | ((lo < 0) & (W <= lo + AT_BOUND)))[~np.isnan(W).all(axis=1)]
    if not hit.any():
        return ""
    j = int(np.argmax(hit.mean(axis=0)))
    return f" ({names[j]} {hit[:, j].mean():.0%})"


def _fmt(d: dict | None) -> str:
    return "-" if not d else " ".join(f"{k} {v:.2f}" for k, v in d.items())


def demo_pipeline():
    """The embedded demo bank (33 ARKit-named shapes, no eyeballs) on its MediaPipe map, solved as video."""
    from facebank.demo import demo_bank
    from facebank.track.video import video_pipeline

    return video_pipeline(demo_bank(), DEMO_MAP), DEMO_MAP


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", type=Path, default=Path(os.environ.get("FACEBANK_SHARED", REPO.parent / "shared")) / "data")
    ap.add_argument("--clips", default=None, help="comma-separated clip names (default: every labelled clip)")
    ap.add_argument("--character", type=Path, default=CHARACTER)
    ap.add_argument("--labels", type=Path, default=LABELS)
    ap.add_argument("--demo", action="store_true", help="also drive the demo bank, scored by shape family")
    ap.add_argument("--calibrate", action="store_true",
                    help="calibration for a person: each clip's map ratios fitted on one half of the clip "
                         "(facebank calibrate), each half scored with the ratios of the other")
    ap.add_argument("--causal", choices=("live", "offline"), default=None,
                    help="score the live frame loop without sockets or a clock (deterministic): 'live' with the "
                         "live neutral, 'offline' with the offline solve's neutral of the whole clip")
    ap.add_argument("--live", action="store_true",
                    help="score the live path instead: each clip streamed in real time (track --send --realtime) "
                         "into facebank live's server")
    args = ap.parse_args(argv)

    import facebank
    from facebank.pipeline import FramePipeline

    video = args.shared / "video"
    if not video.exists():
        print(f"video: no clips at {video} (set --shared or FACEBANK_SHARED)")
        return 2
    labels = tomllib.loads(args.labels.read_text())
    clips = args.clips.split(",") if args.clips else list(labels)
    model = video / "face_landmarker.task"
    if not model.exists():
        print(f"video: {model} not found: the peer (MediaPipe's blendshapes) is skipped")
    t0 = time.perf_counter()
    character = facebank.load_character(args.character)
    pipe = FramePipeline.from_character(character)
    mmap = character.marker_map
    print(f"character {args.character.name}: {len(pipe.binding.names)} markers, {len(pipe.face_bank.names)} shapes "
          f"({time.perf_counter() - t0:.1f} s to load)")
    rows, verdicts = [], []
    for clip in clips:
        npz = track(video / f"{clip}.mp4", peer=model if model.exists() else None)
        W, names, lo, hi = solve(npz, pipe, mmap)
        if args.calibrate:
            W = solve_calibrated(npz, character, mmap)
        if args.causal:
            W = solve_causal(npz, character, mmap, args.causal)
        if args.live:
            W = solve_live(video / f"{clip}.mp4", character, len(W))
            assert list(pipe.face_bank.names) == list(names)
        P = peer_weights(npz, names)
        bound = at_bound(W, lo, hi)
        pbound = at_bound(P, lo, hi) if P is not None else float("nan")
        ok = bound <= 0.10
        verdicts.append(ok)
        rows.append((clip, "(all frames)", len(W), f"at a bound {bound:.1%}{most_at_bound(W, names, lo, hi)}",
                     f"at a bound {pbound:.1%}", "ok" if ok else "FAIL"))
        for label, ranges in labels[clip].items():
            f = frames(ranges, len(W))
            if not len(f):
                continue
            fb = score(label, W, names, f)
            pe = score(label, P, names, f) if P is not None else None
            v = passes(label, fb, pe)
            if v is not None:
                verdicts.append(v)
            rows.append((clip, label, len(f), _fmt(fb), _fmt(pe), "" if v is None else ("ok" if v else "FAIL")))
    if args.demo:
        dpipe, dmap = demo_pipeline()
        for clip in clips:
            npz = track(video / f"{clip}.mp4", peer=model if model.exists() else None)
            W, names, lo, hi = solve(npz, dpipe, dmap)
            P = peer_weights(npz, names)
            rows.append((f"{clip} demo", "(all frames)", len(W), f"at a bound {at_bound(W, lo, hi):.1%}"
                         f"{most_at_bound(W, names, lo, hi)}", "", ""))
            for label, ranges in labels[clip].items():
                f = frames(ranges, len(W))
                need = {"open": "eyeBlink_L", **{g: GAZE[g][0] for g in GAZE}}.get(label, "eyeBlink_L")
                if not len(f) or need not in names:
                    continue  # the demo bank has no gaze shapes
                fb, pe = score(label, W, names, f), score(label, P, names, f) if P is not None else None
                v = passes(label, fb, pe)
                rows.append((f"{clip} demo", label, len(f), _fmt(fb), _fmt(pe), "" if v is None else ("ok" if v else "FAIL")))
    w = [max(len(str(r[i])) for r in rows) for i in range(6)]
    head = ("clip", "label", "frames", "facebank", "MediaPipe blendshapes", "")
    w = [max(a, len(b)) for a, b in zip(w, head)]
    print("  ".join(h.ljust(x) for h, x in zip(head, w)))
    for r in rows:
        print("  ".join(str(c).ljust(x) for c, x in zip(r, w)))
    print(f"\n{sum(verdicts)} of {len(verdicts)} criteria met ({time.perf_counter() - t0:.1f} s); "
          f"landmarks cached in {CACHE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
