"""Batch: an archive of takes through several characters on Dask, resumable, on one machine or a cluster.

Every (take, character) pair is one task, and a task is what ``facebank solve`` does for one take: the
character's ``FramePipeline.take`` and ``export.write_solved_take`` (the same calls),
written under ``OUT/<character>/<take>/``. What this module adds is the engine around it:

* **Inputs** (``collect_takes``): take files, folders searched for TRC/C3D/CSV/.fbrec, and manifests --
  a TOML file (``[[take]]`` tables) or a CSV whose first column is ``take`` -- naming the takes, their
  output names, the characters they go through and per-take solve options (``OPTIONS``).
* **Engine**: ``dask.distributed``. By default a ``LocalCluster`` of worker processes with one thread each
  (one per core); or an existing cluster (``dask scheduler`` / ``dask worker``) by its address. A task
  ships paths and small values only; each worker loads a character once, checks its files against the
  driver's hash, warms the compiled kernels on it and keeps it (``_WorkerCache``), so a task pays for
  reading its take, solving and writing -- not for start-up, bank loading or compilation.
* **Resumable and safe**: a task writes into a hidden staging folder and renames it into place when
  complete, with ``task.json`` (its input hash and the hash's parts, outcome, the files' sizes) inside.
  ``OUT/batch.json`` records every task's hash and outcome. A re-run skips a task whose folder is
  complete and whose hash -- of the take's bytes, the character file and every file it names (map, bank,
  accessories), the facebank version, the options and the outputs asked for -- is unchanged, and runs
  the rest. A task that fails
  (a damaged file, a solve error) is recorded with its error and the others go on; a task whose worker
  dies is rerun on another one by the scheduler (up to ``distributed.scheduler.allowed-failures`` times,
  then recorded as failed). A staging folder is named after the worker that writes it
  (``.<take>.partial-HOST-PID-ID``): one whose worker is gone (killed mid-write, or a run killed with its
  workers) is removed at the start of the next run and at the end of this one, never one a live worker
  still writes.
* **Coverage**: a take that carries too few of a character's markers (another performer's take in a
  shared archive) is left out for that character -- status "uncovered", one line in the summary -- not
  failed, unless the run is ``strict``.
* **Summary** (``summarise``): per character the takes done, failed and skipped, frames, the marker
  residual RMS and the worst takes, written to ``OUT/summary.csv``.

Option precedence, lowest first: the character file's ``[solve]``/``[filter]``/``[neutral]``, the run's
``options`` (the CLI flags), a manifest's ``[options]`` table, the take's own row.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import shutil
import socket
import threading
import time
import traceback
import uuid
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from . import __version__
from .errors import CoverageError, FacebankError, did_you_mean
from .formats import TAKE_FORMATS
from .formats._paths import kind as path_kind

__all__ = ["run", "BatchResult", "TaskRecord", "TakeInput", "CharacterInput", "SummaryRow", "collect_takes",
           "read_manifest", "parse_options", "load_characters", "character_digest", "file_digest",
           "summarise", "format_summary", "OPTIONS", "OUTPUTS", "STATE_FILE", "SUMMARY_FILE",
           "TASK_FILE"]

STATE_FILE = "batch.json"
SUMMARY_FILE = "summary.csv"
TASK_FILE = "task.json"
LOCK_FILE = ".batch.lock"
#: seconds to wait for an existing scheduler (``--scheduler``) to answer: nothing listening fails fast
SCHEDULER_CONNECT_S = 5.0
#: extra outputs a task may write besides the weights (``facebank solve``'s flags)
OUTPUTS = ("glb", "report", "obj")
#: the state file is rewritten at most this often while tasks complete (and always at the end)
_SAVE_EVERY_S = 2.0
#: characters a worker keeps loaded
_CACHE_SIZE = 16


# ------------------------------------------------------------------------------------------------
# options: one file form for the CLI flags, a manifest's [options] and a take's row
# ------------------------------------------------------------------------------------------------

def _as_bool(v: Any, where: str) -> bool:
    if isinstance(v, bool):
        return v
    if isinstance(v, str) and v.strip().lower() in ("true", "yes", "1", "false", "no", "0"):
        return v.strip().lower() in ("true", "yes", "1")
    if isinstance(v, int) and v in (0, 1):
        return bool(v)
    raise FacebankError(f"{where}: expected true or false, got {v!r}")


def _as_float(v: Any, where: str) -> float:
    if isinstance(v, bool):
        raise FacebankError(f"{where}: expected a number, got {v!r}")
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise FacebankError(f"{where}: expected a number, got {v!r}") from None
    if not math.isfinite(x):
        raise FacebankError(f"{where}: expected a finite number, got {v!r}")
    return x


def _as_int(v: Any, where: str) -> int:
    x = _as_float(v, where)
    if x != int(x):
        raise FacebankError(f"{where}: expected a whole number, got {v!r}")
    return int(x)


def _as_list(v: Any, where: str) -> list:
    if isinstance(v, str):
        return [p.strip() for p in v.replace(";", ",").split(",") if p.strip()]
    if isinstance(v, (list, tuple)):
        return list(v)
    raise FacebankError(f"{where}: expected a list or a comma-separated string, got {v!r}")


def _opt_stabilise(v, where):
    if isinstance(v, str) and v.strip().lower() == "none":
        return []
    names = _as_list(v, where)
    if not all(isinstance(n, str) for n in names):
        raise FacebankError(f"{where}: expected marker names, got {v!r}")
    return names


def _opt_temporal(v, where):
    parts = [_as_float(p, where) for p in (_as_list(v, where) if not isinstance(v, (int, float)) else [v])]
    if len(parts) not in (1, 2) or min(parts) < 0:
        raise FacebankError(f"{where}: expected MU1 or [MU1, MU2], numbers >= 0, got {v!r}")
    return [parts[0], parts[1] if len(parts) == 2 else 0.0]


def _opt_noise(v, where):
    if isinstance(v, Mapping):
        unknown = set(v) - {"std", "seed"}
        if unknown or "std" not in v:
            raise FacebankError(f"{where}: expected {{ std = STD, seed = SEED }}, got {dict(v)!r}")
    else:
        parts = _as_list(v, where) if not isinstance(v, (int, float)) else [v]
        if len(parts) not in (1, 2):
            raise FacebankError(f"{where}: expected STD[,SEED], got {v!r}")
        v = {"std": parts[0], "seed": parts[1] if len(parts) == 2 else 0}
    std, seed = _as_float(v["std"], f"{where}.std"), _as_int(v.get("seed", 0), f"{where}.seed")
    from .options import Noise

    try:  # its ranges, before any task runs
        Noise(std=std, seed=seed)
    except FacebankError as exc:
        raise FacebankError(f"{where}: {exc}") from None
    return [std, seed]


def _opt_post(v, where):
    from .options import WeightFilter

    if not isinstance(v, str):
        raise FacebankError(f"{where}: expected gaussian[:SIGMA] or savgol[:WINDOW[,ORDER]], got {v!r}")
    WeightFilter.parse(v, where)
    return v.strip()


def _opt_choice(*choices):
    def parse(v, where):
        if v not in choices:
            raise FacebankError(f"{where}: expected one of {', '.join(choices)}, got {v!r}")
        return v
    return parse


def _opt_path(v, where):
    if not isinstance(v, (str, os.PathLike)) or not str(v):
        raise FacebankError(f"{where}: expected a take file, got {v!r}")
    return str(v)


#: per-take options in file form (the CLI's flag names): name -> parser of a TOML or CSV value
OPTIONS: dict[str, Callable[[Any, str], Any]] = {
    "neutral_frame": lambda v, w: _index(_as_int(v, w), w),
    "neutral_take": _opt_path,
    "neutral_method": _opt_choice("frame", "density"),
    "stabilise": _opt_stabilise,
    "lowpass": lambda v, w: _positive(_as_float(v, w), w),
    "smooth": lambda v, w: _nonneg(_as_float(v, w), w),
    "temporal": _opt_temporal,
    "method": _opt_choice("auto", "normal", "lsq"),
    "l1": lambda v, w: _nonneg(_as_float(v, w), w),
    "rigid": _as_bool,
    "post": _opt_post,
    "noise": _opt_noise,
    "hold": _opt_choice("last", "rest"),
    "allow_partial": _as_bool,
    "plain": _as_bool,  # the character's options without the protocol (SolveOptions.plain), then the rest
    "units": _opt_choice("m", "dm", "cm", "mm", "in", "ft", "px"),
}


def _index(x: int, where: str) -> int:
    if x < 0:
        raise FacebankError(f"{where}: expected a frame index >= 0, got {x}")
    return x


def _positive(x: float, where: str) -> float:
    if x <= 0:
        raise FacebankError(f"{where}: expected a number > 0, got {x:g}")
    return x


def _nonneg(x: float, where: str) -> float:
    if x < 0:
        raise FacebankError(f"{where}: expected a number >= 0, got {x:g}")
    return x


def parse_options(values: Mapping[str, Any], where: str, *, base: str | os.PathLike = ".") -> dict:
    """Check per-take options in file form (``OPTIONS``'s names; None or "" = not given).

    Returns a JSON-able dict of the options given, canonical (the input of the task hash); a
    ``neutral_take`` path is made absolute against ``base``. Raises FacebankError naming ``where`` and
    the option.
    """
    out: dict = {}
    for key, value in values.items():
        if value is None or (isinstance(value, str) and not value.strip()):
            continue
        if key not in OPTIONS:
            raise FacebankError(f"{where}: unknown option {key!r}{did_you_mean(key, list(OPTIONS))}; "
                                f"expected some of {', '.join(OPTIONS)}")
        out[key] = OPTIONS[key](value, f"{where}: {key}")
    if "neutral_take" in out:
        if "neutral_frame" in out:
            raise FacebankError(f"{where}: neutral_take and neutral_frame: give one neutral, not both")
        p = Path(out["neutral_take"])
        p = p if p.is_absolute() else Path(base) / p
        if path_kind(p, f"{where}: neutral_take") != "file":
            raise FacebankError(f"{where}: neutral_take: {p}: no such file")
        out["neutral_take"] = str(p.resolve())
    _solve_overrides(out, where)  # what SolveOptions itself refuses, refused before anything runs
    return out


def _solve_overrides(opts: Mapping[str, Any], where: str, *, read_neutral: bool = False) -> dict:
    """File-form options -> ``SolveOptions.override`` keywords (the neutral take read when asked)."""
    from .options import Noise, SolveOptions, WeightFilter

    kw: dict = {}
    if "neutral_frame" in opts:
        kw["neutral"] = int(opts["neutral_frame"])
    if "neutral_take" in opts and read_neutral:
        from .formats import read_take

        kw["neutral"] = read_take(opts["neutral_take"])
    simple = {"neutral_method": "neutral_method", "lowpass": "lowpass_hz", "smooth": "smoothness",
              "method": "method", "l1": "l1", "rigid": "rigid", "hold": "hold", "allow_partial": "allow_partial"}
    for k, f in simple.items():
        if k in opts:
            kw[f] = opts[k]
    if "stabilise" in opts:
        kw["stabilise"] = tuple(opts["stabilise"])
    if "temporal" in opts:
        kw["temporal"] = tuple(opts["temporal"])
    if "post" in opts:
        kw["weight_filter"] = WeightFilter.parse(opts["post"], f"{where}: post")
    if "noise" in opts:
        kw["noise"] = Noise(std=float(opts["noise"][0]), seed=int(opts["noise"][1]))
    try:
        SolveOptions().override(**kw)
    except FacebankError as exc:
        raise FacebankError(f"{where}: {exc}") from None
    return kw


# ------------------------------------------------------------------------------------------------
# inputs
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TakeInput:
    """One take of the archive.

    Attributes
    ----------
    path : Path, absolute
    name : str
        Its output folder's name (``OUT/<character>/<name>/``); the file's stem unless a manifest names it.
    options : Mapping
        Per-take options in file form (``parse_options``), laid over the run's.
    characters : tuple of str or None
        The characters it goes through (names); None: every one.
    source : str
        Where it was listed (the path, the folder or the manifest's row), for messages.
    """

    path: Path
    name: str
    options: Mapping[str, Any] = field(default_factory=dict)
    characters: tuple[str, ...] | None = None
    source: str = ""


def _is_manifest_csv(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096).decode("utf-8", "replace")
    except OSError as exc:
        raise FacebankError(f"{path}: cannot read ({exc.strerror})") from None
    for line in head.splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            first = next(csv.reader([line]), [""])
            return bool(first) and first[0].strip().lower() == "take"
    return False


def _check_name(name: Any, where: str) -> str:
    if not isinstance(name, str) or not name.strip():
        raise FacebankError(f"{where}: name: expected a non-empty string, got {name!r}")
    name = name.strip()
    if name in (".", "..") or "/" in name or "\\" in name or name.startswith("."):
        raise FacebankError(f"{where}: name {name!r}: expected a folder name (no '/', not starting with '.')")
    return name


def _take_entry(row: Mapping[str, Any], where: str, base: Path, defaults: Mapping[str, Any]) -> TakeInput:
    row = dict(row)
    path = row.pop("take", None) if "take" in row else row.pop("path", None)
    if not isinstance(path, str) or not path.strip():
        raise FacebankError(f"{where}: take: expected the path of a take file, got {path!r}")
    p = Path(path.strip())
    p = p if p.is_absolute() else base / p
    if p.suffix.lower() not in TAKE_FORMATS:
        raise FacebankError(f"{where}: take {path!r}: unknown take format {p.suffix!r}, expected one of "
                            f"{', '.join(TAKE_FORMATS)}")
    if path_kind(p, f"{where}: take") != "file":
        raise FacebankError(f"{where}: take {path!r}: no such file ({p})")
    name = row.pop("name", None)
    name = _check_name(name, where) if name not in (None, "") else p.stem
    chars = row.pop("characters", None)
    if chars in (None, "", []):
        chars = None
    else:
        chars = tuple(str(c) for c in _as_list(chars, f"{where}: characters"))
    opts = {**defaults, **parse_options(row, where, base=base)}
    return TakeInput(path=p.resolve(), name=name, options=opts, characters=chars, source=where)


def read_manifest(path: str | os.PathLike) -> list[TakeInput]:
    """The takes a manifest lists.

    TOML::

        [options]                     # optional: options of every take below
        lowpass = 6.0
        [[take]]
        path = "takes/a.c3d"          # relative to the manifest
        name = "a-take1"              # optional: the output folder (default: the file's stem)
        characters = ["hero"]         # optional: only these characters (default: all)
        l1 = 0.03                     # optional: per-take options (``OPTIONS``)

    CSV: a header whose first column is ``take``, then optional ``name``, ``characters`` (names split by
    ``;``) and option columns; an empty cell is "not given". Lines starting with ``#`` are comments.
    """
    p = Path(path)
    base = p.parent
    if p.suffix.lower() == ".toml":
        from .formats.maptoml import read_toml

        data = read_toml(p)
        unknown = set(data) - {"take", "options"}
        if "take" not in data:
            hint = " (a character file? pass characters with --character)" if "bank" in data else ""
            raise FacebankError(f"{p}: not a batch manifest: no [[take]] tables{hint}")
        if unknown:
            key = sorted(unknown)[0]
            raise FacebankError(f"{p}: unknown table {key!r}{did_you_mean(key, ['take', 'options'])}; "
                                "expected [options] and [[take]]")
        defaults = data.get("options", {})
        if not isinstance(defaults, Mapping):
            raise FacebankError(f"{p}: options: expected a table of option = value")
        defaults = parse_options(defaults, f"{p}: options", base=base)
        rows = data["take"]
        if not isinstance(rows, list) or not all(isinstance(r, Mapping) for r in rows):
            raise FacebankError(f"{p}: take: expected [[take]] tables")
        out = []
        for i, row in enumerate(rows):
            where = f"{p}: take[{i}]"
            if "path" not in row:
                raise FacebankError(f"{where}: path: missing, expected the take file")
            out.append(_take_entry({("take" if k == "path" else k): v for k, v in row.items()}, where, base,
                                   defaults))
        return _named_apart(out)
    if p.suffix.lower() == ".csv":
        from .formats._text import decode_text

        try:
            raw = p.read_bytes()
        except OSError as exc:
            raise FacebankError(f"{p}: cannot read ({exc.strerror})") from None
        text = decode_text(raw, p)
        lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
        if lines and not raw.endswith((b"\n", b"\r")):  # a cut name or path still reads as one
            warnings.warn(f"{p}: line {lines[-1][0]} (the last) ends without a line end: cut off while writing? "
                          "It is read as it stands", stacklevel=2)
        if not lines:
            raise FacebankError(f"{p}: empty manifest, expected a header starting with 'take'")
        rows = list(csv.reader([ln for _, ln in lines]))
        header = [h.strip() for h in rows[0]]
        if not header or header[0].lower() != "take":
            raise FacebankError(f"{p}: line {lines[0][0]}: expected a header whose first column is 'take', "
                                f"got {header[:3]}")
        known = {"take", "name", "characters", *OPTIONS}
        for h in header:
            if h not in known:
                raise FacebankError(f"{p}: line {lines[0][0]}: unknown column {h!r}{did_you_mean(h, sorted(known))}")
        out = []
        for (lineno, _), cells in zip(lines[1:], rows[1:]):
            where = f"{p}: line {lineno}"
            if len(cells) > len(header):
                raise FacebankError(f"{where}: {len(cells)} cells, the header has {len(header)}")
            row = dict(zip(header, [c.strip() for c in cells]))
            out.append(_take_entry(row, where, base, {}))
        if not out:
            raise FacebankError(f"{p}: the manifest lists no take")
        return _named_apart(out)
    raise FacebankError(f"{p}: expected a manifest .toml or .csv")


def _named_apart(takes: list[TakeInput]) -> list[TakeInput]:
    """A manifest's takes, each with its own output name: two that share one (names that differ only in
    case too, one folder on macOS and Windows) would write OUT/<character>/<name>/ over each other."""
    seen: dict[str, TakeInput] = {}
    for t in takes:
        other = seen.get(t.name.casefold())
        if other is not None:
            raise FacebankError(f"{t.source}: name {t.name!r}: {other.source} already writes "
                                f"OUT/<character>/{other.name}/, expected a name of its own (name = ...)")
        seen[t.name.casefold()] = t
    return takes


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _distinct_names(found: list[TakeInput], root: Path) -> list[TakeInput]:
    """Output names for the takes of one searched folder: each file's stem, and where stems repeat
    (day1/take01.c3d, day2/take01.c3d; CheeksMoCap.c3d beside CheeksMoCap.trc) the sub-folders joined
    with '-' before it, then its format after it: day1-take01, CheeksMoCap-c3d."""
    def named(rule) -> list[str]:
        return [rule(t) for t in found]

    def rel(t: TakeInput) -> Path:
        return Path(t.path).relative_to(root.resolve())

    names = named(lambda t: t.name)
    for rule in (lambda t: "-".join((*rel(t).parent.parts, t.name)),
                 lambda t: "-".join((*rel(t).parent.parts, t.name, Path(t.path).suffix.lower().lstrip(".")))):
        clash = {n for n in names if names.count(n) > 1}
        if not clash:
            break
        better = named(rule)
        names = [b if n in clash else n for n, b in zip(names, better)]
    return [replace(t, name=n) for t, n in zip(found, names)]


def collect_takes(inputs: Sequence[str | os.PathLike | TakeInput], *,
                  exclude: Sequence[str | os.PathLike] = ()) -> list[TakeInput]:
    """The archive's takes from take files, folders (searched for TRC/C3D/CSV/.fbrec, hidden folders and
    ``exclude`` skipped) and manifests (a ``.toml``, or a ``.csv`` whose header starts with ``take``).

    A folder's takes are named by their stems, made distinct where they repeat (``_distinct_names``).
    Raises FacebankError for a missing input, an input of no known kind, a folder with no take, and two
    inputs whose takes would share an output folder.
    """
    if not inputs:
        raise FacebankError("batch: no inputs: pass take files, folders or a manifest")
    skip = [Path(e).resolve() for e in exclude]
    takes: list[TakeInput] = []
    for item in inputs:
        if isinstance(item, TakeInput):
            takes.append(item)
            continue
        p = Path(item)
        if path_kind(p, "batch input") is None:
            raise FacebankError(f"{p}: no such file or folder")
        if p.is_dir():
            found = []
            for f in sorted(p.rglob("*")):
                rel = f.relative_to(p).parts
                if any(part.startswith(".") for part in rel) or not f.is_file():
                    continue
                fr = f.resolve()
                if any(fr == s or s in fr.parents for s in skip):
                    continue
                if f.suffix.lower() == ".csv" and _is_manifest_csv(f):
                    raise FacebankError(f"{f}: a manifest inside the searched folder {p}; pass it as an input "
                                        "of its own, or move it out of the folder")
                if f.suffix.lower() in TAKE_FORMATS:
                    found.append(TakeInput(path=fr, name=f.stem, source=str(p)))
            if not found:
                raise FacebankError(f"{p}: the folder holds no take ({', '.join(TAKE_FORMATS)})")
            takes.extend(_distinct_names(found, p))
        elif p.suffix.lower() == ".toml" or (p.suffix.lower() == ".csv" and _is_manifest_csv(p)):
            takes.extend(read_manifest(p))
        elif p.suffix.lower() in TAKE_FORMATS:
            takes.append(TakeInput(path=p.resolve(), name=p.stem, source=str(p)))
        else:
            raise FacebankError(f"{p}: not a take ({', '.join(TAKE_FORMATS)}), a folder or a manifest (.toml, .csv)")
    seen: dict[str, TakeInput] = {}
    for t in takes:
        other = seen.get(t.name)
        if other is not None and other.path != t.path:
            raise FacebankError(f"take name {t.name!r}: both {other.path} and {t.path} would write "
                                f"OUT/<character>/{t.name}/; name them apart in a manifest (name = ...)")
        if other is not None and (other.options != t.options or other.characters != t.characters):
            raise FacebankError(f"take {t.path}: listed twice ({other.source}; {t.source}) with other options or "
                                "characters; list it once, or give each listing its own name")
        seen[t.name] = t
    unique, done = [], set()
    for t in takes:  # the same file listed twice alike is one take
        if t.name not in done:
            unique.append(t)
            done.add(t.name)
    return unique


# ------------------------------------------------------------------------------------------------
# characters and hashes
# ------------------------------------------------------------------------------------------------

def file_digest(path: str | os.PathLike) -> str:
    """BLAKE2b of a file's bytes (hex)."""
    h = hashlib.blake2b(digest_size=20)
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _strings(data: Any) -> Iterable[str]:
    if isinstance(data, str):
        yield data
    elif isinstance(data, Mapping):
        for v in data.values():
            yield from _strings(v)
    elif isinstance(data, (list, tuple)):
        for v in data:
            yield from _strings(v)


def character_digest(path: str | os.PathLike) -> str:
    """Hash of a character: its file's bytes and those of every file or folder it names (the map, the
    bank's OBJs or glTF, accessory banks, paint files, meshes), followed through named TOML files.

    Any string value of the TOML that is the path of an existing file or folder (relative to the file's
    folder) is included, so no table's path can be missed; a folder's files are hashed with their
    relative names.
    """
    import tomllib

    h = hashlib.blake2b(digest_size=20)
    seen: set[Path] = set()

    def add(p: Path) -> None:
        p = p.resolve()
        if p in seen:
            return
        seen.add(p)
        if p.is_dir():
            for f in sorted(p.rglob("*")):
                if f.is_file():
                    h.update(f"\0dir-file:{f.relative_to(p).as_posix()}\0".encode())
                    h.update(file_digest(f).encode())
            return
        h.update(f"\0file:{p.name}\0".encode())
        raw = p.read_bytes()
        h.update(raw)
        if p.suffix.lower() == ".toml":
            try:
                data = tomllib.loads(raw.decode("utf-8"))
            except (UnicodeDecodeError, tomllib.TOMLDecodeError):
                return
            base = p.parent
            for s in _strings(data):
                if not s.strip() or len(s) > 4096 or "\0" in s:
                    continue
                q = Path(s) if Path(s).is_absolute() else base / s
                try:
                    q = q.resolve()
                    if q == base or q in base.parents or not q.exists():
                        continue
                except (OSError, ValueError):
                    continue
                add(q)

    add(Path(path))
    return h.hexdigest()


@dataclass(frozen=True)
class CharacterInput:
    """A character of the run: its file (absolute), its name (``OUT/<name>/``) and content hash."""

    path: Path
    name: str
    digest: str


def load_characters(paths: Sequence[str | os.PathLike]) -> list[CharacterInput]:
    """Check each character file by loading it once (every mistake is reported before a task runs) and
    hash it; names must be distinct."""
    from .character import load_character

    if not paths:
        raise FacebankError("batch: no character: pass --character FILE.toml (repeatable)")
    out: list[CharacterInput] = []
    names: dict[str, Path] = {}
    for item in paths:
        p = Path(item)
        if not p.is_file():
            raise FacebankError(f"--character {p}: no such file")
        if p.suffix.lower() != ".toml":
            raise FacebankError(f"--character {p}: expected a character .toml file")
        ch = load_character(p)
        name = _check_name(ch.name, f"{p}: name")
        if name in names and names[name] != p.resolve():
            raise FacebankError(f"--character {p}: the name {name!r} is also {names[name]}'s; "
                                "characters need distinct names (their output folders)")
        if name in names:
            continue
        names[name] = p.resolve()
        out.append(CharacterInput(path=p.resolve(), name=name, digest=character_digest(p)))
    return out


def _task_digest(take_digest: str, ch: CharacterInput, options: Mapping, outputs: Mapping) -> str:
    h = hashlib.blake2b(digest_size=20)
    payload = {"facebank": __version__, "take": take_digest, "character": ch.digest, "options": options,
               "outputs": outputs}
    if "neutral_take" in options:
        payload["neutral_take"] = file_digest(options["neutral_take"])
    h.update(json.dumps(payload, sort_keys=True).encode())
    return h.hexdigest()


# ------------------------------------------------------------------------------------------------
# a task, on a worker
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Task:
    """What is shipped to a worker: paths and small values, never a bank."""

    key: str
    take_path: str
    take_name: str
    take_digest: str
    character_path: str
    character_name: str
    character_digest: str
    options: Mapping[str, Any]
    outputs: Mapping[str, Any]
    out_dir: str  # absolute: a worker may run in another folder (a `dask worker` started elsewhere)
    digest: str
    version: str = __version__
    strict: bool = False


@dataclass
class _Loaded:
    pipeline: Any
    seconds: float


class _WorkerCache:
    """The characters one worker process has loaded: (path, hash) -> its warmed pipeline (LRU)."""

    def __init__(self, size: int = _CACHE_SIZE) -> None:
        self.size = size
        self.items: OrderedDict = OrderedDict()
        self.lock = threading.Lock()

    def get(self, path: str, digest: str) -> tuple[Any, float]:
        """(pipeline, seconds spent loading it now: 0 when it was cached)."""
        key = (path, digest)
        with self.lock:
            hit = self.items.get(key)
            if hit is not None:
                self.items.move_to_end(key)
                return hit.pipeline, 0.0
            t0 = time.perf_counter()
            here = character_digest(path)
            if here != digest:
                raise FacebankError(f"{path}: the character or a file it names differs on this worker "
                                    f"({socket.gethostname()}) from the driver's, or changed during the run; "
                                    "every worker must see the same files (a shared filesystem)")
            from .character import load_character

            pipe = load_character(path).pipeline()
            _warm(pipe)
            item = _Loaded(pipe, time.perf_counter() - t0)
            self.items[key] = item
            while len(self.items) > self.size:
                self.items.popitem(last=False)
            return pipe, item.seconds


_CACHE = _WorkerCache()


def _warm(pipe) -> None:
    """Run the character's own solve on a short synthetic take (its markers at their bound points plus
    noise), so the compiled kernels its options use are loaded before the first real task is timed."""
    import numpy as np

    from .take import Take

    try:
        rng = np.random.default_rng(0)
        k = pipe.binding.n_markers
        pts = np.asarray(pipe.bound_points, dtype=np.float64)
        pos = pts[None] + rng.normal(0.0, 1e-3, size=(64, k, 3)) * max(float(np.ptp(pts)), 1e-6)
        take = Take(names=pipe.binding.names, positions=pos.astype(np.float32), rate=60.0, units=pipe.units,
                    source="<warm-up>")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pipe.take(take)
    except Exception:  # noqa: BLE001 - a warm-up is best effort: the real task reports real errors
        pass


def _one_thread() -> None:
    """A task uses one core: BLAS held to one thread (process-wide) and numba's parallel loops to one
    thread (numba's setting is per calling thread, so each task sets it). Parallelism is the workers'."""
    try:
        import numba

        numba.set_num_threads(1)
    except Exception:  # noqa: BLE001 - best effort
        pass
    global _BLAS_LIMITED
    if _BLAS_LIMITED:
        return
    _BLAS_LIMITED = True
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except Exception:  # noqa: BLE001 - threadpoolctl is optional here
        pass


_BLAS_LIMITED = False


def _warm_process() -> float:
    """Per worker process: BLAS to one thread, the solve's kernels loaded (the demo's pipeline on a few
    frames). Returns the seconds it took."""
    t0 = time.perf_counter()
    _one_thread()
    try:
        from .demo import build_demo
        from .pipeline import FramePipeline

        d = build_demo(frames=32, seed=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            FramePipeline.from_map(d.bank, d.marker_map).take(d.take)
    except Exception:  # noqa: BLE001 - best effort, as _warm
        pass
    return time.perf_counter() - t0


def _plugin():
    from distributed.diagnostics.plugin import WorkerPlugin

    class FacebankWarm(WorkerPlugin):
        """Set up each worker once: one BLAS thread, the compiled kernels loaded."""

        name = "facebank-batch-warm"
        idempotent = True

        def setup(self, worker) -> None:  # noqa: D401 - Dask's hook
            _warm_process()

    return FacebankWarm()


def _files(folder: Path) -> dict[str, int]:
    return {f.relative_to(folder).as_posix(): f.stat().st_size for f in sorted(folder.rglob("*"))
            if f.is_file() and f.name != TASK_FILE}


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True, default=str))
    os.replace(tmp, path)


def _owner() -> tuple[str, int]:
    """This process as the owner of the staging folders it writes: (host name, pid)."""
    return socket.gethostname(), os.getpid()


def _scratch(final: Path, kind: str) -> Path:
    """A hidden folder beside ``final`` named after this process: ``.<name>.<kind>-HOST-PID-ID``."""
    host, pid = _owner()
    return final.with_name(f".{final.name}.{kind}-{host}-{pid}-{uuid.uuid4().hex[:8]}")


def _clear_stale(out: Path, live: set[tuple[str, int]] | None = None) -> list[Path]:
    """Remove the staging and replaced folders under ``OUT/<character>/`` whose writer is gone: on this host
    a process that no longer runs, on another host one not among ``live`` (the cluster's workers; None:
    unknown, kept). A folder without an owner in its name (an older facebank's) counts as gone. The caller
    holds the output folder's lock, so no other run writes here. Returns the folders removed."""
    here = socket.gethostname()
    gone = []
    for d in [out, *(p for p in out.iterdir() if p.is_dir() and not p.name.startswith("."))]:
        for junk in [*d.glob(".*.partial-*"), *d.glob(".*.old-*")]:
            kind = ".partial-" if ".partial-" in junk.name else ".old-"
            owner = junk.name.rsplit(kind, 1)[1].rsplit("-", 2)
            if len(owner) == 3 and owner[1].isdigit():
                host, pid = owner[0], int(owner[1])
                if (_alive(pid) if host == here else live is None or (host, pid) in live):
                    continue
            shutil.rmtree(junk, ignore_errors=True)
            gone.append(junk)
    return gone


def _move_into_place(stage: Path, final: Path) -> None:
    """Rename a complete staging folder to ``final``, replacing an old one; never a half-written final."""
    if final.exists():
        old = _scratch(final, "old")
        os.replace(final, old)
        os.replace(stage, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(stage, final)


def _run_task(task: _Task) -> dict:
    """One (take, character) pair on a worker. Never raises for a bad input or a failed solve: the
    outcome is returned (and, when done, written as ``task.json`` in the task's folder)."""
    import numpy as np

    t0 = time.perf_counter()
    rec: dict = {"key": task.key, "character": task.character_name, "take": task.take_name,
                 "take_path": task.take_path, "character_path": task.character_path, "digest": task.digest,
                 "inputs": {"take": task.take_digest, "character": task.character_digest, "facebank": task.version,
                            "options": dict(task.options), "outputs": dict(task.outputs)},
                 "worker": f"{socket.gethostname()}:{os.getpid()}", "facebank": __version__}
    final = Path(task.out_dir)
    stage = _scratch(final, "partial")
    _one_thread()
    try:
        if task.version != __version__:
            raise FacebankError(f"this worker runs facebank {__version__}, the driver {task.version}; "
                                "install the same version on every worker")
        with open(task.take_path, "rb") as fh:
            raw = fh.read()
        if hashlib.blake2b(raw, digest_size=20).hexdigest() != task.take_digest:
            raise FacebankError(f"{task.take_path}: the take differs on this worker from the driver's, or changed "
                                "during the run (every worker must see the same files)")
        pipe, load_s = _CACHE.get(task.character_path, task.character_digest)
        rec["load_seconds"] = load_s
        from .formats import read_take

        t1 = time.perf_counter()
        opts = dict(task.options)
        kw = {"units": opts["units"]} if "units" in opts else {}
        if kw and not task.take_path.lower().endswith(".csv"):
            raise FacebankError(f"units: only a CSV take may lack units; {task.take_path} declares its own")
        take = read_take(task.take_path, **kw)
        base = pipe.options.plain() if opts.get("plain") else pipe.options
        options = base.override(**_solve_overrides(opts, task.take_name, read_neutral=True))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            res = pipe.take(take, options)
        t2 = time.perf_counter()
        frames = None
        if task.outputs.get("obj"):
            from .export import parse_frames  # the CLI's frame-list syntax, one parser

            spec = task.outputs["obj"]
            frames = list(range(take.n_frames)) if spec is True else parse_frames(spec, take.n_frames)
        stage.mkdir(parents=True)
        from .export import write_solved_take

        write_solved_take(stage, pipe, res, formats=["csv"] + (["glb"] if task.outputs.get("glb") else [])
                          + list(task.outputs.get("interchange", [])),
                          report=bool(task.outputs.get("report")), obj_frames=frames,
                          arkit=bool(task.outputs.get("arkit")), head_node=task.outputs.get("head_node"))
        status = np.asarray(res.solve.status)
        resid = np.asarray(res.confidence.residual, dtype=np.float64)
        from .take import unit_scale

        scale, runits = (1.0, "px") if pipe.units == "px" else (unit_scale(pipe.units, "mm"), "mm")
        ok = np.isfinite(resid)
        rms = float(np.sqrt(np.mean(resid[ok] ** 2)) * scale) if ok.any() else None
        rec.update(status="done", frames=int(take.n_frames), optimal=int((status == 0).sum()),
                   residual_rms=rms, residual_units=runits, missing=list(res.missing),
                   warnings=sorted({str(w.message) for w in caught})[:10], solve_seconds=t2 - t1,
                   write_seconds=time.perf_counter() - t2)
        rec["files"] = _files(stage)
        rec["seconds"] = time.perf_counter() - t0
        rec["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        _write_json(stage / TASK_FILE, rec)
        _move_into_place(stage, final)
        return rec
    except Exception as exc:  # noqa: BLE001 - one task's failure is recorded, the others go on
        shutil.rmtree(stage, ignore_errors=True)
        if isinstance(exc, FacebankError):
            msg = str(exc)
        elif isinstance(exc, OSError) and exc.filename:
            msg = f"{exc.filename}: {exc.strerror or exc}"
        else:
            msg = f"{type(exc).__name__}: {exc}"
            rec["traceback"] = traceback.format_exc(limit=6)[-2000:]
        uncovered = isinstance(exc, CoverageError) and not task.strict
        rec.update(status="uncovered" if uncovered else "failed",
                   error=msg.splitlines()[0] if msg else type(exc).__name__, seconds=time.perf_counter() - t0,
                   finished=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        return rec


# ------------------------------------------------------------------------------------------------
# the run, on the driver
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TaskRecord:
    """The outcome of one (take, character) task.

    ``status`` is "done" (run now), "skipped" (complete and unchanged from an earlier run), "uncovered"
    (the take carries too few of the character's markers: left out, ``error`` says which) or "failed"
    (``error`` says why). ``ran``: whether this run executed it (an unchanged uncovered pair is known
    from ``batch.json``). ``residual_rms`` is the marker residual RMS over the take's frames, in
    ``residual_units`` (mm; px for a 2D pixel solve). ``data`` is the full record (``task.json``).
    """

    key: str
    character: str
    take: str
    status: str
    digest: str
    frames: int | None = None
    residual_rms: float | None = None
    residual_units: str = "mm"
    seconds: float | None = None
    error: str | None = None
    folder: Path | None = None
    data: Mapping[str, Any] = field(default_factory=dict, repr=False)
    ran: bool = True


@dataclass(frozen=True)
class SummaryRow:
    """One character's line of the summary (``residual_rms`` frame-weighted over done and skipped takes;
    ``uncovered``: (take, why) of each take the character's map cannot cover)."""

    character: str
    takes: int
    done: int
    skipped: int
    failed: int
    frames: int
    residual_rms: float | None
    worst: tuple[tuple[str, float], ...]
    failures: tuple[tuple[str, str], ...]
    residual_units: str = "mm"
    uncovered: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class BatchResult:
    """What a run did: every task's record, the summary, where things went."""

    out: Path
    records: tuple[TaskRecord, ...]
    summary: tuple[SummaryRow, ...]
    state_file: Path
    summary_file: Path
    dashboard: str | None
    workers: int
    seconds: float

    def count(self, status: str) -> int:
        return sum(r.status == status for r in self.records)

    @property
    def ran(self) -> tuple[TaskRecord, ...]:
        """The tasks this run executed (done, failed or found uncovered)."""
        return tuple(r for r in self.records if r.ran)


def _record(data: Mapping[str, Any], status: str | None = None, folder: Path | None = None, *,
            ran: bool = True) -> TaskRecord:
    return TaskRecord(key=data["key"], character=data["character"], take=data["take"],
                      status=status or data.get("status", "failed"), digest=data.get("digest", ""),
                      frames=data.get("frames"), residual_rms=data.get("residual_rms"),
                      residual_units=data.get("residual_units", "mm"), seconds=data.get("seconds"),
                      error=data.get("error"), folder=folder, data=dict(data), ran=ran)


def _complete(folder: Path, digest: str) -> dict | None:
    """The folder's ``task.json`` when it is a finished task of this hash with all its files in place."""
    try:
        data = json.loads((folder / TASK_FILE).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("digest") != digest or data.get("status") != "done":
        return None
    files = data.get("files")
    if not isinstance(files, dict):
        return None
    for rel, size in files.items():
        try:
            if (folder / rel).stat().st_size != size:
                return None
        except OSError:
            return None
    return data


class _Lock:
    """``OUT/.batch.lock``: one run writes a folder at a time (a lock left by a dead run on this host is
    taken over)."""

    def __init__(self, out: Path) -> None:
        self.path = out / LOCK_FILE
        self.held = False

    def __enter__(self):
        me = {"pid": os.getpid(), "host": socket.gethostname()}
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    other = json.loads(self.path.read_text())
                except (OSError, ValueError):
                    other = {}
                if other.get("host") == me["host"] and not _alive(other.get("pid")):
                    self.path.unlink(missing_ok=True)
                    continue
                raise FacebankError(f"{self.path.parent}: another batch run writes here (pid {other.get('pid')} on "
                                    f"{other.get('host')}); wait for it, or remove {self.path} if it is gone")
            with os.fdopen(fd, "w") as fh:
                json.dump(me, fh)
            self.held = True
            return self
        raise FacebankError(f"{self.path}: cannot take the lock")

    def __exit__(self, *exc) -> None:
        if self.held:
            self.path.unlink(missing_ok=True)


def _alive(pid: Any) -> bool:
    """Whether process ``pid`` of this host runs (a zombie, killed and not yet reaped, does not)."""
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):  # not Linux, or gone meanwhile
        return True


@contextlib.contextmanager
def _cluster(scheduler: str | None, workers: int | None, dashboard: str | None, timeout: float):
    """A ``distributed.Client``: on an existing scheduler, or on a LocalCluster of ``workers`` processes
    (one thread each) bound to 127.0.0.1, closed at the end."""
    import logging

    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise FacebankError("batch needs Dask's distributed scheduler: pip install 'facebank[batch]'") from None
    if scheduler:
        try:
            client = Client(scheduler, timeout=min(timeout, SCHEDULER_CONNECT_S))
        except (OSError, TimeoutError) as exc:
            raise FacebankError(f"--scheduler {scheduler}: cannot reach a Dask scheduler there ({exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    env = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "port 8787 is already in use": Dask takes another one
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=dashboard, silence_logs=logging.ERROR, env=env)
    try:
        client = Client(cluster, timeout=timeout)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def run(inputs: Sequence[str | os.PathLike | TakeInput], characters: Sequence[str | os.PathLike], out: str | os.PathLike,
        *, options: Mapping[str, Any] | None = None, glb: bool = False, report: bool = False,
        obj: bool | str = False, arkit: bool = False, head_node: str | None = None,
        interchange: Sequence[str] = (), workers: int | None = None, scheduler: str | None = None, dashboard: str | None = "127.0.0.1:8787",
        redo: bool = False, strict: bool = False, progress: bool = False,
        log: Callable[[str], None] | None = None, on_result: Callable[[TaskRecord], None] | None = None,
        timeout: float = 60.0) -> BatchResult:
    """Run every (take, character) pair of an archive on Dask and write ``OUT/<character>/<take>/``.

    Parameters
    ----------
    inputs : take files, folders, manifests (``collect_takes``) or ``TakeInput``s
    characters : character .toml files
    out : the output folder; ``batch.json`` and ``summary.csv`` are written in it
    options : file-form solve options of every take (``OPTIONS``), laid over each character's file
    glb, report, obj, arkit, head_node : extra outputs, as ``facebank solve --glb/--report/--obj[-frames]/
        --arkit/--head-node`` (``obj``: True for every frame, or a frame list "0,10,20" / "0:100:5")
    interchange : formats among "fbx", "usd", "usda", as ``facebank solve --fbx/--usd/--usda`` (their
        extras are checked here, before any task runs)
    workers : LocalCluster size (default: the cores this process may use); not with ``scheduler``
    scheduler : address of a running Dask scheduler ("tcp://host:8786"); its workers must see the
        inputs and ``out`` at the same paths (a shared filesystem) and run this facebank version
    dashboard : the LocalCluster's dashboard address (None: no dashboard)
    redo : run every task, complete or not
    strict : a take that carries too few of a character's markers fails that task (default: the pair is
        left out, status "uncovered", one line in the summary)
    progress : show a progress bar (tqdm, on stderr)
    log : called with one line each for the dashboard address and the plan
    on_result : called on the driver with each task's record as it completes (and for skipped ones)
    timeout : seconds a LocalCluster may take to start; an existing scheduler must answer within
        ``SCHEDULER_CONNECT_S`` (5 s), and a run that cannot reach it leaves nothing in ``out``

    Returns
    -------
    BatchResult. Raises FacebankError for bad inputs before any task runs; a task's own failure is a
    "failed" record, not an exception.
    """
    t_start = time.perf_counter()
    say = log or (lambda _msg: None)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FacebankError(f"-o {out}: exists and is not a folder")
    if scheduler and workers is not None:
        raise FacebankError(f"--workers: the cluster at {scheduler} has its own workers; start more with dask worker")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise FacebankError(f"--workers: expected a whole number >= 1, got {workers!r}")
    if scheduler is not None and not (isinstance(scheduler, str) and "://" in scheduler):
        raise FacebankError(f"--scheduler: expected an address like tcp://HOST:8786, got {scheduler!r}")
    if scheduler is not None:
        from .live.output import parse_hostport

        parse_hostport(scheduler.split("://", 1)[1], what=f"--scheduler {scheduler}")
    base_opts = parse_options(options or {}, "options")
    outputs: dict[str, Any] = {"glb": bool(glb), "report": bool(report), "arkit": bool(arkit)}
    if interchange:
        from .export import require_formats

        fmts = list(dict.fromkeys(str(f) for f in interchange))
        bad = [f for f in fmts if f not in ("fbx", "usd", "usda")]
        if bad:
            raise FacebankError(f"interchange: unknown format {bad[0]!r}; expected fbx, usd or usda")
        require_formats(fmts)
        outputs["interchange"] = fmts
    if obj:
        if not (obj is True or isinstance(obj, str)):
            raise FacebankError(f"obj: expected True or a frame list, got {obj!r}")
        if isinstance(obj, str):
            from .export import parse_frames

            parse_frames(obj, 1 << 30)  # the syntax now; the range against each take on its worker
        outputs["obj"] = obj
    if head_node:
        outputs["head_node"] = str(head_node)
    takes = collect_takes(inputs, exclude=[out])
    chars = load_characters(characters)
    by_name = {c.name: c for c in chars}
    for t in takes:
        for c in t.characters or ():
            if c not in by_name:
                raise FacebankError(f"{t.source}: characters: unknown character {c!r}{did_you_mean(c, list(by_name))}; "
                                    f"the run has {', '.join(by_name)}")
    made = next((p for p in [*reversed(out.parents), out] if not p.exists()), None)
    out.mkdir(parents=True, exist_ok=True)
    try:
        with _Lock(out):
            return _run_locked(takes, chars, out, base_opts, outputs, workers=workers, scheduler=scheduler,
                               dashboard=dashboard, redo=redo, strict=strict, progress=progress, say=say,
                               on_result=on_result, timeout=timeout, t_start=t_start)
    except BaseException:
        # a run that failed before writing anything (no scheduler there) leaves no folder behind
        if made is not None and made.is_dir() and not any(p.is_file() for p in made.rglob("*")):
            shutil.rmtree(made, ignore_errors=True)
        raise


def _run_locked(takes, chars, out: Path, base_opts, outputs, *, workers, scheduler, dashboard, redo, strict,
                progress, say, on_result, timeout, t_start) -> BatchResult:
    state_file = out / STATE_FILE
    try:
        state = json.loads(state_file.read_text()) if state_file.exists() else {}
    except (OSError, ValueError):
        state = {}
    if not isinstance(state.get("tasks"), dict):
        state = {"tasks": {}}
    state.update(format=1, facebank=__version__)
    _clear_stale(out)  # what a killed run or worker on this host left half-written


    take_digest = {t.name: file_digest(t.path) for t in takes}
    records: dict[str, TaskRecord] = {}
    todo: list[_Task] = []
    order: list[str] = []
    for ch in chars:
        for t in takes:
            if t.characters is not None and ch.name not in t.characters:
                continue
            opts = {**base_opts, **t.options}
            key = f"{ch.name}/{t.name}"
            digest = _task_digest(take_digest[t.name], ch, opts, outputs)
            folder = out / ch.name / t.name
            order.append(key)
            done = None if redo else _complete(folder, digest)
            if done is not None:
                records[key] = _record(done, "skipped", folder, ran=False)
                state["tasks"][key] = {**done, "last_run": "skipped"}
                continue
            known = state["tasks"].get(key)
            if not (redo or strict) and isinstance(known, dict) and known.get("status") == "uncovered" \
                    and known.get("digest") == digest:  # the same take through the same map: still uncovered
                records[key] = _record(known, "uncovered", ran=False)
                continue
            todo.append(_Task(key=key, take_path=str(t.path), take_name=t.name, take_digest=take_digest[t.name],
                              character_path=str(ch.path), character_name=ch.name, character_digest=ch.digest,
                              options=opts, outputs=outputs, out_dir=str(folder.absolute()), digest=digest,
                              strict=strict))
    if not order:
        raise FacebankError("batch: no task: no take goes through any of the characters (check 'characters')")
    pairs = len(takes) * len(chars)
    plan = f"{_count(len(takes), 'take')} x {_count(len(chars), 'character')}"
    if len(order) < pairs:
        plan += f" = {pairs} pairs, {pairs - len(order)} left out by the manifests' characters"
    known = sum(r.status == "uncovered" for r in records.values())
    say(f"{_count(len(order), 'task')} ({plan}): {len(todo)} to run, "
        f"{len(order) - len(todo) - known} complete and unchanged"
        + (f", {known} known not covered by the character's map" if known else ""))
    for key in order:
        if key in records and on_result is not None:
            on_result(records[key])

    dash = None
    n_workers = 0
    if todo:
        n = workers if workers is not None or scheduler else _cores()
        with _cluster(scheduler, n, dashboard, timeout) as client:
            dash = client.dashboard_link if dashboard or scheduler else None
            if dash:
                say(f"dashboard: {dash}")
            client.register_plugin(_plugin())
            n_workers = len(client.scheduler_info().get("workers", {}))
            for ch in chars:  # once there is a cluster to write them
                (out / ch.name).mkdir(parents=True, exist_ok=True)
            _clear_stale(out, _live_workers(client))  # a dead run's workers elsewhere
            try:
                _execute(client, todo, records, state, state_file, out, progress, on_result)
            finally:
                _clear_stale(out, _live_workers(client))  # a worker killed while it wrote
    state["updated"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    _write_json(state_file, state)
    recs = tuple(records[k] for k in order)
    rows = summarise(recs, [c.name for c in chars])
    summary_file = write_summary(out / SUMMARY_FILE, rows)
    return BatchResult(out=out, records=recs, summary=rows, state_file=state_file, summary_file=summary_file,
                       dashboard=dash, workers=n_workers, seconds=time.perf_counter() - t_start)


def _live_workers(client) -> set[tuple[str, int]] | None:
    """The (host, pid) of every worker of the cluster now; None when they cannot be asked."""
    try:
        return {tuple(v) for v in client.run(_owner).values()}
    except Exception:  # noqa: BLE001 - a worker dying as it is asked: keep what other hosts left
        return None


def _cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _execute(client, todo: list[_Task], records: dict, state: dict, state_file: Path, out: Path, progress: bool,
             on_result) -> None:
    from distributed import as_completed

    run_id = uuid.uuid4().hex[:8]
    keys = [f"facebank-batch-{run_id}-{i}" for i in range(len(todo))]
    futures = client.map(_run_task, todo, key=keys, retries=1, pure=False)
    by_key = dict(zip(keys, todo))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), unit="task", desc="batch", dynamic_ncols=True)
    frames = failed = 0
    last_save = time.monotonic()
    t0 = time.perf_counter()
    try:
        for fut in as_completed(futures):
            task = by_key[fut.key]
            try:
                data = fut.result()
            except Exception as exc:  # noqa: BLE001 - a worker died too often running it, or unpicklable
                name = type(exc).__name__
                why = ("its worker died each time it ran it (memory? a crash in a compiled library?)"
                       if name == "KilledWorker" else str(exc).splitlines()[0] if str(exc) else "")
                data = {"key": task.key, "character": task.character_name, "take": task.take_name,
                        "take_path": task.take_path, "character_path": task.character_path, "digest": task.digest,
                        "status": "failed", "error": f"{name}: {why}" if why else name}
            fut.release()
            status = data.get("status", "failed")
            rec = _record(data, status, Path(task.out_dir) if status == "done" else None)
            records[task.key] = rec
            state["tasks"][task.key] = {**data, "last_run": status}
            frames += rec.frames or 0
            failed += status == "failed"
            if on_result is not None:
                on_result(rec)
            if bar is not None:
                bar.update(1)
                dt = max(time.perf_counter() - t0, 1e-9)
                bar.set_postfix(frames=frames, fps=f"{frames / dt:,.0f}", failed=failed, refresh=False)
            if time.monotonic() - last_save > _SAVE_EVERY_S:
                _write_json(state_file, state)
                last_save = time.monotonic()
    finally:
        if bar is not None:
            bar.close()
        pending = [f for f in futures if not f.done()]
        if pending:
            client.cancel(pending)
        _write_json(state_file, state)


# ------------------------------------------------------------------------------------------------
# summary
# ------------------------------------------------------------------------------------------------

def summarise(records: Sequence[TaskRecord], characters: Sequence[str] | None = None, *,
              worst: int = 3) -> tuple[SummaryRow, ...]:
    """Per character: takes, done, skipped, failed, frames and the frame-weighted residual RMS of the done
    and skipped takes, the ``worst`` takes by residual, each failed take with its error and each take the
    character's map cannot cover with why."""
    names = list(characters) if characters is not None else list(dict.fromkeys(r.character for r in records))
    rows = []
    for name in names:
        rs = [r for r in records if r.character == name]
        good = [r for r in rs if r.status in ("done", "skipped")]
        frames = sum(r.frames or 0 for r in good)
        with_res = [r for r in good if r.residual_rms is not None and r.frames]
        n = sum(r.frames for r in with_res)
        rms = math.sqrt(sum(r.frames * r.residual_rms ** 2 for r in with_res) / n) if n else None
        bad = sorted(with_res, key=lambda r: -r.residual_rms)[:worst]
        units = with_res[0].residual_units if with_res else "mm"
        rows.append(SummaryRow(character=name, takes=len(rs), done=sum(r.status == "done" for r in rs),
                               skipped=sum(r.status == "skipped" for r in rs),
                               failed=sum(r.status == "failed" for r in rs), frames=frames, residual_rms=rms,
                               worst=tuple((r.take, r.residual_rms) for r in bad),
                               failures=tuple((r.take, r.error or "") for r in rs if r.status == "failed"),
                               residual_units=units,
                               uncovered=tuple((r.take, r.error or "") for r in rs if r.status == "uncovered")))
    return tuple(rows)


_COLUMNS = ("character", "takes", "done", "skipped", "failed", "uncovered", "frames", "residual_rms",
            "residual_units", "worst_takes", "failed_takes", "uncovered_takes")


def _row_cells(r: SummaryRow) -> list[str]:
    return [r.character, str(r.takes), str(r.done), str(r.skipped), str(r.failed), str(len(r.uncovered)),
            str(r.frames), "" if r.residual_rms is None else f"{r.residual_rms:.4f}", r.residual_units,
            "; ".join(f"{t} ({v:.3f})" for t, v in r.worst),
            " | ".join(f"{t}: {e}" for t, e in r.failures), " | ".join(f"{t}: {e}" for t, e in r.uncovered)]


def write_summary(path: str | os.PathLike, rows: Sequence[SummaryRow]) -> Path:
    """``summary.csv``: one row a character (``_COLUMNS``), written to a temporary name and renamed."""
    path = Path(path)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_COLUMNS)
    for r in rows:
        w.writerow(_row_cells(r))
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(buf.getvalue())
    os.replace(tmp, path)
    return path


def format_summary(rows: Sequence[SummaryRow]) -> str:
    """The summary as a text table, then one line per failed task with its error and one per take a
    character's map cannot cover (left out) with why."""
    head = ["character", "takes", "done", "skipped", "failed", "not covered", "frames", "residual RMS",
            "worst takes"]
    body = []
    for r in rows:
        res = "-" if r.residual_rms is None else f"{r.residual_rms:.3f} {r.residual_units}"
        body.append([r.character, str(r.takes), str(r.done), str(r.skipped), str(r.failed), str(len(r.uncovered)),
                     f"{r.frames:,}", res, ", ".join(f"{t} ({v:.2f})" for t, v in r.worst) or "-"])
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    lines = ["  ".join(c.ljust(wd) for c, wd in zip(row, widths)).rstrip() for row in [head, *body]]
    lines.insert(1, "  ".join("-" * wd for wd in widths))
    for r in rows:
        for t, e in r.failures:
            lines.append(f"failed: {r.character}/{t}: {e}")
    for r in rows:
        for t, e in r.uncovered:
            lines.append(f"not covered, left out: {r.character}/{t}: {e}")
    return "\n".join(lines)
