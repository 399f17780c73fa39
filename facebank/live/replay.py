"""Replay a recorded session through other characters (seed §3.3), and re-export edited weights.

One recorded performance, many characters: for each one the session's markers are retargeted offline
onto that character's bank (its map, bounds, stabilisation, virtual markers, sub-banks, rig), with the
neutral face the live session used. Sessions from phone apps (ARKit weights, no markers) are mapped by
name instead. Each character gets a folder holding its weights CSV, a GLB where glTF export is
available, and the session's audio as ``audio.wav``.

Timing: every export's time 0 is the session's first frame. ``audio.wav`` is cut (or padded with
silence) so that its first sample is also at that time 0: played together from their starts, the
audio and the animation are in sync, offset 0. ``replay.json`` in each folder records the session-clock
time of that time 0 (``session_time_zero``) and the audio's original start.

Edits (``read_edits``: TOML or JSON) change solved curves after capture without solving again::

    [scale]                  # multiply a curve
    jawOpen = 0.8
    [offset]                 # add to a curve
    mouthSmile_L = 0.05
    [keys]                   # replace a curve between its first and last key by linear interpolation
    eyeBlink_L = [[1.20, 0.0], [1.25, 1.0], [1.40, 0.0]]   # [time s, value], export times

Edited weights are clipped to the bank's bounds. Each character folder keeps ``solved.npz`` (the raw
solve); replaying again with other edits reuses it when the session and the character file have not
changed (``resolve=True`` forces a new solve).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..bank import Bank
from ..errors import FacebankError, did_you_mean
from ..formats.fbrec import Recording, read_recording, write_wav

__all__ = ["replay", "read_edits", "apply_edits", "Edits", "solve_session"]


@dataclass(frozen=True)
class Edits:
    """Per-shape curve edits: ``scale`` and ``offset`` by name, ``keys`` name -> ((time, value), ...)."""

    scale: Mapping[str, float] = field(default_factory=dict)
    offset: Mapping[str, float] = field(default_factory=dict)
    keys: Mapping[str, tuple] = field(default_factory=dict)
    source: str = "<edits>"

    def __bool__(self) -> bool:
        return bool(self.scale or self.offset or self.keys)


def read_edits(path: str | os.PathLike | Mapping | None) -> Edits:
    """Edits from a TOML/JSON file or a dict (see the module docstring); None -> no edits."""
    if path is None:
        return Edits()
    if isinstance(path, Edits):
        return path
    if isinstance(path, Mapping):
        data, src = dict(path), "<edits>"
    else:
        p = Path(path)
        src = str(p)
        try:
            text = p.read_text()
        except OSError as exc:
            raise FacebankError(f"{p}: cannot read the edits ({exc.strerror})") from None
        try:
            if p.suffix.lower() == ".json":
                data = json.loads(text)
            else:
                import tomllib

                data = tomllib.loads(text)
        except ValueError as exc:
            raise FacebankError(f"{p}: not valid {'JSON' if p.suffix.lower() == '.json' else 'TOML'} ({exc})") from None
    unknown = set(data) - {"scale", "offset", "keys"}
    if unknown:
        raise FacebankError(f"{src}: unknown table {sorted(unknown)[0]!r}, expected scale, offset or keys")

    def numbers(table: str) -> dict:
        t = data.get(table, {})
        if not isinstance(t, Mapping):
            raise FacebankError(f"{src}: {table}: expected a table of shape = number")
        out = {}
        for k, v in t.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise FacebankError(f"{src}: {table}.{k}: expected a finite number, got {v!r}")
            out[str(k)] = float(v)
        return out

    keys = {}
    kt = data.get("keys", {})
    if not isinstance(kt, Mapping):
        raise FacebankError(f"{src}: keys: expected a table of shape = [[time, value], ...]")
    for k, v in kt.items():
        try:
            arr = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            arr = np.zeros((0,))
        if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 1 or not np.isfinite(arr).all():
            raise FacebankError(f"{src}: keys.{k}: expected a list of [time, value] pairs, got {v!r}")
        if np.any(np.diff(arr[:, 0]) <= 0):
            raise FacebankError(f"{src}: keys.{k}: key times must increase, got {arr[:, 0].tolist()}")
        keys[str(k)] = tuple(map(tuple, arr.tolist()))
    return Edits(scale=numbers("scale"), offset=numbers("offset"), keys=keys, source=src)


def apply_edits(names: Sequence[str], times: np.ndarray, weights: np.ndarray, edits: Edits, *,
                lo: np.ndarray | None = None, hi: np.ndarray | None = None, strict: bool = True) -> np.ndarray:
    """Edited copy of weights (T, N): scale, then offset, then keys; clipped to [lo, hi].

    A name the weights do not have is an error (``strict``) or skipped (a shape another character lacks).
    """
    w = np.array(weights, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    pos = {n: i for i, n in enumerate(names)}
    for table in (edits.scale, edits.offset, edits.keys):
        for n in table:
            if n not in pos and strict:
                raise FacebankError(f"{edits.source}: unknown shape {n!r}{did_you_mean(n, names)}")
    for n, s in edits.scale.items():
        if n in pos:
            w[:, pos[n]] *= s
    for n, o in edits.offset.items():
        if n in pos:
            w[:, pos[n]] += o
    for n, ks in edits.keys.items():
        if n in pos:
            k = np.asarray(ks)
            inside = (t >= k[0, 0]) & (t <= k[-1, 0])
            w[inside, pos[n]] = np.interp(t[inside], k[:, 0], k[:, 1])
    if lo is not None or hi is not None:
        w = np.clip(w, -np.inf if lo is None else lo, np.inf if hi is None else hi)
    return w


# ---------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class _Target:
    name: str
    pipeline: Any           # the character's FramePipeline
    character: Any          # a Character or None
    fingerprint: str

    @property
    def bank(self) -> Bank:  # the bank whose weights are exported (the character's face bank)
        return self.pipeline.face_bank


def _target(item, index: int) -> _Target:
    from ..pipeline import FramePipeline

    if isinstance(item, (str, os.PathLike)):
        from ..character import load_character

        p = Path(item)
        ch = load_character(p)
        st = p.stat()
        return _Target(ch.name, FramePipeline.from_character(ch), ch, f"{p.resolve()}:{st.st_size}:{st.st_mtime_ns}")
    if isinstance(item, tuple) and len(item) in (2, 3):
        bank, mmap = item[-2], item[-1]
        name = item[0] if len(item) == 3 else f"character{index}"
        return _Target(str(name), FramePipeline.from_map(bank, mmap), None, f"memory:{id(bank)}:{id(mmap)}")
    if hasattr(item, "solve_bank") and hasattr(item, "marker_map"):
        return _Target(item.name, FramePipeline.from_character(item), item, f"character:{item.path}")
    raise FacebankError(f"replay: character {index}: expected a character .toml path, a Character or "
                        f"(name, bank, marker_map), got {type(item).__name__}")


def solve_session(rec: Recording, target) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """Solve a recorded session on one character: (weights (T, N_face), head_pose (T, 4, 4) or None, info).

    The session's markers go through the character's pipeline with the neutral the live session used;
    the head pose returned is the mesh's motion (``export.model_head_pose``). ``info["result"]`` is the
    pipeline's ``TakeResult`` (status, confidence, rig output).
    """
    tg = target if isinstance(target, _Target) else _target(target, 0)
    info: dict = {}
    if rec.markers.shape[1] == 0:  # a phone session: ARKit weights, mapped by name
        from ..names import conform_weights

        w, dropped, undriven = conform_weights(rec.names, rec.weights.astype(np.float64), tg.bank.names)
        info.update(mapped="by name", dropped=list(dropped), undriven=list(undriven))
        return np.clip(w, tg.bank.lo, tg.bank.hi), rec.head_pose, info
    import warnings

    from ..export import model_head_pose

    take = rec.take
    neutral = rec.neutral_take() or 0
    seen = [n for k, n in enumerate(take.names) if np.isfinite(take.positions[:, k]).all(axis=1).any()]
    if len(seen) < take.n_markers:  # markers the tracker never saw cannot be solved for
        info["never_seen"] = [n for n in take.names if n not in seen]
        take = take.select(seen)
        if not isinstance(neutral, int):
            neutral = neutral.select(seen)
    pipe = tg.pipeline
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = pipe.take(take, pipe.options.override(neutral=neutral, neutral_method="frame"))
    info["warnings"] = [str(w.message) for w in caught]
    info["result"] = res
    return res.weights, model_head_pose(res, pipe.face_bank), info


def _fingerprint(path: Path | None, tg: _Target) -> str:
    h = hashlib.sha256()
    if path is not None:
        st = path.stat()
        h.update(f"{path.resolve()}:{st.st_size}:{st.st_mtime_ns}".encode())
    h.update(tg.fingerprint.encode())
    return h.hexdigest()[:16]


def _audio_from_zero(rec: Recording, t_zero: float):
    """The session audio cut/padded so that sample 0 is at session time ``t_zero``."""
    if rec.audio is None:
        return None
    samples, rate, start = rec.audio
    shift = int(round((start - t_zero) * rate))  # > 0: audio began after the first frame
    if shift >= 0:
        out = np.concatenate([np.zeros((shift, samples.shape[1]), np.int16), samples])
    else:
        out = samples[-shift:]
    return out, rate, start


def replay(recording: Recording | str | os.PathLike, characters: Sequence, outdir: str | os.PathLike, *,
           edits: Edits | str | os.PathLike | Mapping | None = None, formats: Sequence[str] = ("csv", "glb"),
           resolve: bool = False, progress=None, head_node: str | None = None) -> dict:
    """Run one recorded performance through each character and write each one's export.

    Parameters
    ----------
    recording : Recording or path of a ``.fbrec``
    characters : sequence of character .toml paths, ``Character`` objects or (name, bank, marker_map)
        With none, the session's own live weights are exported (edits applied, nothing solved).
    outdir : folder; each character writes ``outdir/<name>/``
    edits : Edits, a TOML/JSON path or a dict, optional
    formats : subset of ("csv", "json", "glb", "gltf", "obj", "fbx", "usd", "usda"), as ``facebank.export.export_take``
    resolve : bool, solve again even when a cached ``solved.npz`` matches
    head_node : str, optional
        For the avatar characters (a bank read from the user's GLB/VRM), the node or bone that carries
        the head motion in their GLB/FBX (``export.export_take``); at least one character must be one.

    Returns
    -------
    dict name -> {"folder", "csv", "glb", "wav", "solved" ("solved", "reused" or "live"), "frames", ...}
    """
    rec = recording if isinstance(recording, Recording) else read_recording(recording)
    rec_path = None if isinstance(recording, Recording) else Path(recording)
    if rec.n_frames == 0:
        raise FacebankError(f"{rec.path}: the session holds no frames to replay")
    ed = read_edits(edits)
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    t_zero = float(rec.times[0])
    times = rec.times - t_zero
    audio = _audio_from_zero(rec, t_zero)
    results: dict = {}
    jobs = [(_target(c, i), c) for i, c in enumerate(characters)]
    if not jobs:
        jobs = [(None, None)]
    from ..formats.avatar import avatar_source

    if head_node is not None and not any(tg is not None and avatar_source(tg.bank) for tg, _ in jobs):
        raise FacebankError(f"head_node: {head_node!r} applies to an avatar character (a bank read from a "
                            "GLB or VRM); none of these characters is one")
    names_seen: set[str] = set()
    for tg, _src in jobs:
        name = "session" if tg is None else tg.name
        base = name
        i = 2
        while name in names_seen:
            name, i = f"{base}-{i}", i + 1
        names_seen.add(name)
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        info: dict = {}
        if tg is None:
            weights, head, how = rec.weights.astype(np.float64), rec.head_pose, "live"
            wnames, bank = rec.names, None
        else:
            fp = _fingerprint(rec_path, tg)
            cache = folder / "solved.npz"
            cached = None
            if cache.exists() and not resolve:
                try:
                    z = np.load(cache)
                    if str(z["fingerprint"]) == fp and z["weights"].shape == (rec.n_frames, tg.bank.n_expressions):
                        cached = z
                except (OSError, ValueError, KeyError):
                    cached = None
            if cached is not None:
                weights = cached["weights"]
                head = cached["head"] if cached["head"].ndim == 3 else None
                how = "reused"
            else:
                weights, head, info = solve_session(rec, tg)
                info.pop("result", None)
                np.savez(cache, weights=weights, head=head if head is not None else np.zeros(0),
                         fingerprint=np.array(fp))
                how = "solved"
            wnames, bank = tg.bank.names, tg.bank
        edited = apply_edits(wnames, times, weights, ed, lo=None if bank is None else bank.lo,
                             hi=None if bank is None else bank.hi, strict=False) if ed else weights
        paths: dict[str, Any] = {"folder": folder, "solved": how, "frames": int(rec.n_frames)}
        if bank is not None:
            from ..export import export_take

            fmts = [f for f in formats if f != "glb" or _has_gltf()]
            written = export_take(folder, bank, edited, times, head_pose=head, formats=fmts, name=name,
                                  units=tg.pipeline.units, rig=tg.pipeline.rig,
                                  head_node=head_node if avatar_source(bank) is not None else None)
            paths.update(written)
        else:
            from ..formats.weights import write_weights_csv

            paths["csv"] = write_weights_csv(folder / "weights.csv", wnames, times, edited)
        if audio is not None:
            paths["wav"] = write_wav(folder / "audio.wav", audio[0], audio[1])
        meta = {"session": str(rec.path), "character": name, "frames": int(rec.n_frames),
                "session_time_zero": t_zero, "audio_start_session": None if audio is None else audio[2],
                "audio_offset_s": 0.0 if audio is not None else None, "solved": how,
                "edits": None if not ed else ed.source, **{k: v for k, v in info.items() if v}}
        (folder / "replay.json").write_text(json.dumps(meta, indent=2, default=str))
        paths["meta"] = folder / "replay.json"
        results[name] = paths
    return results


def _has_gltf() -> bool:
    try:
        import pygltflib  # noqa: F401
    except ImportError:
        return False
    return True
