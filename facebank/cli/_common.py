"""Argument helpers shared by the sub-commands: inputs (a bank + map, or a character), the solve options,
and the output folder (validated first, written through a staging folder, moved into place at the end)."""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ..bank import Bank
from ..binding import MarkerMap
from ..errors import FacebankError
from ..options import Noise, SolveOptions, WeightFilter


def add_source_arguments(p: argparse.ArgumentParser, *, mesh: bool = True) -> None:
    """``--neutral NAME`` (an OBJ folder's neutral) and ``--mesh NAME`` (a glTF avatar's meshes)."""
    p.add_argument("--neutral", default="neutral", metavar="NAME",
                   help="stem of the neutral OBJ in BANK (default: neutral; ICT-FaceKit: generic_neutral_mesh)")
    if mesh:
        p.add_argument("--mesh", action="append", metavar="NAME",
                       help="glTF/VRM avatar: a mesh to read (repeat for several; default: every mesh that shares "
                            "target names with the main one, joined)")


def add_bank_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bank", metavar="BANK",
                   help="folder of OBJ expressions, a .glb/.gltf with morph targets, or a character .toml")
    add_source_arguments(p)
    p.add_argument("--map", dest="map", metavar="MAP.toml",
                   help="marker map (TOML); with a character file, replaces the character's own (a performer's "
                        "calibrated copy of it: facebank calibrate)")


def load_bank_any(path: str | Path, neutral: str = "neutral", mesh=None) -> Bank:
    """A bank from a folder of OBJs or a glTF/GLB/VRM file (``facebank.character.load_source``)."""
    from ..character.schema import BankSource, load_source

    path = Path(path)
    if not path.exists():
        raise FacebankError(f"{path}: no such file or folder")
    if path.is_file() and path.suffix.lower() == ".toml":
        raise FacebankError(f"{path}: a character file is not a bank here; pass its bank's folder or .glb")
    return load_source(BankSource(path, neutral, tuple(mesh or ())), "cm", str(path))


def load_inputs(args: argparse.Namespace) -> tuple[Bank, MarkerMap | None, object | None]:
    """(bank, marker map, character or None) from the BANK/--neutral/--map arguments.

    With a character file the bank is its solve bank and the map its own, or ``--map``'s in its place (the
    character file's ``map =`` replaced: a performer's calibrated copy of the character's map).
    """
    path = Path(args.bank)
    if path.suffix.lower() == ".toml" and path.is_file():
        from ..character import load_character

        if getattr(args, "mesh", None):
            raise FacebankError(f"--mesh: {path} is a character file; choose meshes with its [bank] mesh = ...")
        try:
            character = load_character(path, marker_map=getattr(args, "map", None))
        except FacebankError as exc:
            raise FacebankError(f"--map: {exc}") if "no such map file" in str(exc) else exc from None
        return character.solve_bank(), character.marker_map, character
    bank = load_bank_any(path, args.neutral, getattr(args, "mesh", None))
    mmap = None
    if getattr(args, "map", None):
        from ..formats.maptoml import read_map

        mmap = read_map(args.map)
    return bank, mmap, None


def load_face(path: str | Path, neutral: str = "neutral", mesh=None):
    """(face bank, character or None) for the commands that take weights: a bank, or a character file
    whose face bank (splits, sub-banks) the weights index."""
    p = Path(path)
    if p.suffix.lower() == ".toml" and p.is_file():
        from ..character import load_character

        if mesh:
            raise FacebankError(f"--mesh: {p} is a character file; choose meshes with its [bank] mesh = ...")
        ch = load_character(p)
        return ch.rig().bank, ch
    return load_bank_any(p, neutral, mesh), None


# ---------------------------------------------------------------------------------------------- options

def add_solve_options(p: argparse.ArgumentParser) -> None:
    """The flags of ``SolveOptions``: every one reaches the pipeline, with or without a character."""
    g = p.add_argument_group("solve options (default: the marker protocol, a character file's "
                             "[solve]/[filter]/[neutral] with one)")
    g.add_argument("--plain", action="store_true",
                   help="plain bounded least squares: no density neutral, low-pass, smoothness, L1 prior or rigid "
                        "columns (the flags below still apply on top)")
    g.add_argument("--neutral-frame", type=int, metavar="N", help="frame of TAKE holding the neutral face")
    g.add_argument("--neutral-take", metavar="FILE", help="a separate take of the neutral face (its first frame, or with the density "
                   "method each marker's density peak), carried into TAKE's head frame on the stable markers")
    g.add_argument("--neutral-method", choices=["frame", "density"],
                   help="density: each marker's nearest trajectory density peak to the neutral frame")
    g.add_argument("--stabilise", metavar="M1,M2,...|none",
                   help="stable markers for head stabilisation (default: the map's [stabilise]); none: off")
    g.add_argument("--lowpass", type=float, metavar="HZ", help="zero-phase low-pass of the markers before solving")
    g.add_argument("--smooth", type=float, metavar="MU", help="per-frame temporal smoothness mu")
    g.add_argument("--temporal", metavar="MU1[,MU2]",
                   help="solve the whole take at once with first (and second) difference penalties")
    g.add_argument("--method", choices=["auto", "normal", "lsq"], help="solver path")
    g.add_argument("--l1", type=float, metavar="BETA", help="sparsity prior beta * sum|w| (model units squared)")
    g.add_argument("--rigid", action=argparse.BooleanOptionalAction, default=None,
                   help="free rigid-motion columns absorb head motion stabilisation left")
    g.add_argument("--post", metavar="KIND", help="post-filter of the weights: gaussian[:SIGMA] or savgol[:WINDOW[,ORDER]]")
    g.add_argument("--noise", metavar="STD[,SEED]", help="re-introduce seeded noise on the weight curves")
    g.add_argument("--hold", choices=["last", "rest"], help="a frame with no marker: hold the last pose or rest")
    g.add_argument("--allow-partial", action="store_true",
                   help="go on when the take carries fewer than half of the map's markers")


def solve_options(args: argparse.Namespace, base: SolveOptions | None = None) -> SolveOptions:
    """The run's options: ``base`` (a character's, or the protocol) with ``--plain`` and the flags given
    laid over it."""
    from ..formats import read_take

    base = base or SolveOptions()
    if getattr(args, "plain", False):
        base = base.plain()
    neutral = None
    if getattr(args, "neutral_take", None):
        if args.neutral_frame is not None:
            raise FacebankError("--neutral-take and --neutral-frame: give one neutral, not both")
        neutral = read_take(args.neutral_take)
    elif getattr(args, "neutral_frame", None) is not None:
        neutral = args.neutral_frame
    stab = None
    if args.stabilise:
        stab = () if args.stabilise.strip().lower() == "none" else tuple(s.strip() for s in args.stabilise.split(",") if s.strip())
    noise = None
    if args.noise:
        parts = args.noise.split(",")
        try:
            if len(parts) > 2:
                raise ValueError
            std, seed = float(parts[0]), int(parts[1]) if len(parts) > 1 else 0
        except ValueError:
            raise FacebankError(f"--noise: expected STD[,SEED], got {args.noise!r}") from None
        try:
            noise = Noise(std=std, seed=seed)
        except FacebankError as exc:
            raise FacebankError(f"--noise {args.noise}: {exc}") from None
    try:
        return base.override(neutral=neutral, neutral_method=args.neutral_method, stabilise=stab,
                             lowpass_hz=args.lowpass, smoothness=args.smooth, temporal=_temporal(args.temporal),
                             method=args.method, l1=args.l1, rigid=args.rigid,
                             weight_filter=WeightFilter.parse(args.post) if args.post else None, noise=noise,
                             hold=args.hold, allow_partial=True if args.allow_partial else None)
    except FacebankError as exc:
        msg = str(exc)
        raise FacebankError(msg if msg.startswith("--") else f"solve options: {msg}") from None


def _temporal(text: str | None) -> tuple[float, float] | None:
    if not text:
        return None
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError:
        raise FacebankError(f"--temporal: expected MU1 or MU1,MU2 (numbers), got {text!r}") from None
    if len(parts) not in (1, 2) or min(parts) < 0:
        raise FacebankError(f"--temporal: expected one or two numbers >= 0, got {text!r}")
    return (parts[0], parts[1] if len(parts) == 2 else 0.0)


# ---------------------------------------------------------------------------------------------- numbers

@dataclass(frozen=True)
class Range:
    """The values a numeric option takes: finite, ``lo <= x <= hi`` (None: no bound; ``lo`` itself
    excluded with ``open_lo``); ``note`` says the unit or a special value."""

    lo: float | None = None
    hi: float | None = None
    open_lo: bool = False
    note: str = ""

    def problem(self, value: float) -> str | None:
        """None when ``value`` is in range, else what was expected."""
        ok = math.isfinite(value)
        if ok and self.lo is not None:
            ok = value > self.lo if self.open_lo else value >= self.lo
        if ok and self.hi is not None:
            ok = value <= self.hi
        return None if ok else f"expected {self.describe(isinstance(value, int))}"

    def describe(self, integer: bool = False) -> str:
        kind = "a whole number" if integer else "a number"
        if self.lo is not None and self.hi is not None and not self.open_lo:
            text = f"{kind} in {self.lo:g}..{self.hi:g}"
        else:
            parts = ([f"{'>' if self.open_lo else '>='} {self.lo:g}"] if self.lo is not None else []) + \
                    ([f"<= {self.hi:g}"] if self.hi is not None else [])
            text = f"{kind} {' and '.join(parts)}" if parts else f"a finite {kind[2:]}"
        return text + (f" ({self.note})" if self.note else "")


_PORT = Range(0, 65535, note="a port; 0: any free one")
_HZ_OR_OFF = Range(0, note="Hz; 0: none")

#: The range of every numeric option (``type=int`` or ``float``), by ``"command.dest"`` or by ``dest`` for
#: every command; ``apply_ranges`` checks each value as it is parsed, so a bad one is refused before any
#: work. A numeric option missing here is still checked finite (and tests/test_cli_errors.py fails).
OPTION_RANGES: dict[str, Range] = {
    "port": _PORT, "ws_port": _PORT, "live.view": _PORT,
    "k": Range(1, note="markers"),
    "min_spacing": Range(0, note="model units"),
    "workers": Range(1, note="worker processes"),
    "neutral_frame": Range(0, note="a frame of the take"),
    "lowpass": Range(0, open_lo=True, note="Hz"),
    "calibrate.lowpass": _HZ_OR_OFF, "register.lowpass": _HZ_OR_OFF, "demo.lowpass": _HZ_OR_OFF,
    "smooth": Range(0),
    "l1": Range(0, note="model units squared"),
    "bandwidth": Range(0, open_lo=True, note="mm"),
    "prior_mm": Range(0, note="mm"),
    "threshold": Range(0, 1, open_lo=True, note="|cos| of two expressions"),
    "frames": Range(1),
    "seed": Range(0),
    "seconds": Range(0),
    "max_gap": Range(0, note="frames"),
    "neutral_frames": Range(1, note="frames"),
    "rate": Range(0, note="Hz; 0: not declared"),
    "duration": Range(0, open_lo=True, note="seconds"),
    "frame": Range(0, note="a frame of the take"),
    "max_frames": Range(1, note="frames"),
    "spread": Range(0, note="seconds"),
}


def option_range(command: str, dest: str) -> Range | None:
    return OPTION_RANGES.get(f"{command}.{dest}", OPTION_RANGES.get(dest))


def apply_ranges(command: str, parser: argparse.ArgumentParser) -> None:
    """Wrap the ``type`` of each numeric option of ``parser`` so that argparse refuses a value out of its
    range (``OPTION_RANGES``) with one line naming the option."""
    for action in parser._actions:
        if action.type not in (int, float) or action.choices:
            continue
        action.type = _ranged(action.type, option_range(command, action.dest) or Range())


def _ranged(base, rng: Range):
    def parse(text: str):
        value = base(text)  # a ValueError here is argparse's own "invalid int value: 'x'"
        problem = rng.problem(value)
        if problem:
            raise argparse.ArgumentTypeError(f"{problem}, got {text!r}")
        return value

    parse.__name__ = base.__name__
    return parse


# ---------------------------------------------------------------------------------------------- outputs

def add_interchange_arguments(p: argparse.ArgumentParser) -> None:
    """``--fbx``, ``--usd``, ``--usda``: the character and the take for Maya/Unreal/Unity and USD pipelines."""
    p.add_argument("--fbx", action="store_true",
                   help="also write the character with its blend shapes and the take as FBX (through Blender: "
                        "pip install 'facebank[fbx]', or FACEBANK_BLENDER_PYTHON)")
    p.add_argument("--usd", action="store_true",
                   help="also write a USD stage (.usdc): UsdSkel blend shapes and a SkelAnimation "
                        "(pip install 'facebank[usd]')")
    p.add_argument("--usda", action="store_true", help="the same USD stage as text (.usda)")


def interchange_formats(args: argparse.Namespace) -> list[str]:
    """The formats of ``--fbx/--usd/--usda``, checked before anything runs (a missing extra is named)."""
    from ..export import require_formats

    fmts = [f for f in ("fbx", "usd", "usda") if getattr(args, f, False)]
    require_formats(fmts)
    return fmts


#: suffixes an output folder may not have: it would be a folder named like a file (``-o face.glb``)
_FOLDER_SUFFIX = re.compile(r"\.[A-Za-z][A-Za-z0-9]{0,4}$")


def check_output_dir(path: str | Path, what: str = "-o") -> Path:
    """The output folder, checked before anything runs: not a file, not named like one (``e3.glb``) unless
    it already is a folder, and creatable (tried: a probe folder is made and removed in the nearest folder
    that exists, so a read-only or virtual file system such as /proc is refused here, not half-way)."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise FacebankError(f"{what} {out}: exists and is not a folder")
    if not out.exists() and _FOLDER_SUFFIX.search(out.name):
        raise FacebankError(f"{what} {out}: names a file ({out.suffix}); expected an output folder, into which "
                            f"the command writes its files (a name without an extension, or an existing folder)")
    _probe_writable(out, out, what)
    return out


def check_output_file(path: str | Path, what: str = "-o", suffixes: Sequence[str] = ()) -> Path:
    """An output file, checked before anything runs: not a folder, with one of ``suffixes`` (when given), in a
    folder that exists or can be made."""
    out = Path(path)
    if out.is_dir():
        raise FacebankError(f"{what} {out}: is a folder; expected a file name")
    if suffixes and out.suffix.lower() not in suffixes:
        raise FacebankError(f"{what} {out}: expected a {' or '.join(suffixes)} file, got "
                            f"{repr(out.suffix) if out.suffix else 'no extension'}")
    _probe_writable(out.parent, out, what)
    return out


def _probe_writable(folder: Path, out: Path, what: str) -> None:
    """Make and remove a probe folder where ``folder`` (the folder ``out`` is written into) would be made."""
    parent = folder if folder.is_dir() else next((p for p in folder.parents if p.is_dir()), Path("."))
    blocked = next((p for p in [folder, *folder.parents] if p.exists() and not p.is_dir()), None)
    if blocked is not None:
        raise FacebankError(f"{what} {out}: {blocked} is a file, not a folder")
    try:
        probe = tempfile.mkdtemp(prefix=".facebank-probe-", dir=parent)
    except OSError as exc:
        raise FacebankError(f"{what} {out}: cannot write into {parent} ({exc.strerror or exc})") from None
    os.rmdir(probe)


def created_root(path: str | Path) -> Path | None:
    """The outermost folder or file of ``path`` that does not exist yet (what a command creating ``path``
    creates), or None when ``path`` exists."""
    out = Path(path)
    if os.path.lexists(out):
        return None
    top = out
    for p in out.parents:
        if os.path.lexists(p) or not str(p) or str(p) == ".":
            break
        top = p
    return top


def remove_if_no_files(path: Path) -> None:
    """Remove ``path`` (a file, or a folder tree) when it holds no file: what a failed command made and left
    empty. A folder with any file in it is left alone: it may hold results."""
    with contextlib.suppress(OSError):
        if path.is_dir() and not path.is_symlink():
            if any(p.is_file() or p.is_symlink() for p in path.rglob("*")):
                return
            shutil.rmtree(path)
        elif path.is_file() and path.stat().st_size == 0:
            path.unlink()


@contextlib.contextmanager
def staged_output(path: str | Path, what: str = "-o"):
    """Write into a staging folder beside ``path`` and move its contents into ``path`` when the block
    ends without an error; on an error nothing is left behind. Yields the staging folder."""
    out = check_output_dir(path, what)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    out.mkdir(parents=True, exist_ok=True)
    for item in sorted(stage.iterdir()):
        dst = out / item.name
        if dst.is_dir() and not dst.is_symlink():
            shutil.rmtree(dst)
        elif dst.exists() or dst.is_symlink():
            dst.unlink()
        os.replace(item, dst)
    shutil.rmtree(stage, ignore_errors=True)


def final_paths(paths: dict, stage: Path, out: Path) -> dict:
    """Paths inside the staging folder -> where they are once moved into ``out``."""
    res = {}
    for k, p in paths.items():
        p = Path(p)
        try:
            res[k] = out / p.relative_to(stage)
        except ValueError:
            res[k] = p
    return res


def note_first_compile() -> None:
    """Say so when the compiled kernels have no cache yet (the first run compiles those it uses).

    facebank keeps numba's cache of its kernels in ``facebank.numba_cache_dir()`` (``NUMBA_CACHE_DIR`` when
    set, else the user cache folder), in a subfolder per package path; else numba's own rule put it in the
    package's ``__pycache__``.
    """
    from numba.core.caching import _CacheLocator

    from .. import numba_cache_dir

    pkg = Path(__file__).resolve().parents[1]
    root = numba_cache_dir()
    # numba names the folder of a source folder by its name and a hash of its path (older numba
    # mirrored the path below the cache root)
    places = [root / _CacheLocator.get_suitable_cache_subpath(str(pkg / "_bvls.py")),
              root / pkg.relative_to(pkg.anchor)]
    try:  # numba makes it on its first write; where it cannot be made, numba's own rule applies
        root.mkdir(parents=True, exist_ok=True)
    except OSError:
        places.append(pkg / "__pycache__")
    found = any(any(d.glob("_bvls*.nbi")) for d in places if d.is_dir())
    if not found:
        print("first run: compiling the solver and rebuild kernels it uses (about 10 s; cached for later runs)",
              flush=True)
