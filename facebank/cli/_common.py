"""Argument helpers shared by the sub-commands: load a bank + map, or a character file."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..bank import Bank
from ..binding import MarkerMap
from ..errors import FacebankError


def add_bank_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bank", metavar="BANK",
                   help="folder of OBJ expressions, a .glb/.gltf with morph targets, or a character .toml")
    p.add_argument("--neutral", default="neutral", metavar="NAME",
                   help="stem of the neutral OBJ in BANK (default: neutral; ICT-FaceKit: generic_neutral_mesh)")
    p.add_argument("--map", dest="map", metavar="MAP.toml",
                   help="marker map (TOML); not needed with a character file")


def load_bank_any(path: str | Path, neutral: str = "neutral") -> Bank:
    """A bank from a folder of OBJs or a glTF/GLB file."""
    path = Path(path)
    if path.is_dir():
        from ..formats.obj import load_bank

        return load_bank(path, neutral=neutral)
    if path.suffix.lower() in (".glb", ".gltf"):
        from ..formats.gltf import read_bank_gltf

        return read_bank_gltf(path)
    if not path.exists():
        raise FacebankError(f"{path}: no such file or folder")
    raise FacebankError(f"{path}: expected a folder of OBJ files, a .glb/.gltf file or a character .toml")


def load_inputs(args: argparse.Namespace) -> tuple[Bank, MarkerMap | None, object | None]:
    """(bank, marker map, character or None) from the BANK/--neutral/--map arguments."""
    path = Path(args.bank)
    if path.suffix.lower() == ".toml" and path.is_file():
        from ..character import load_character

        character = load_character(path)
        mmap = character.marker_map
        if getattr(args, "map", None):
            from ..formats.maptoml import read_map

            mmap = read_map(args.map)
        return character.solve_bank(), mmap, character
    bank = load_bank_any(path, args.neutral)
    mmap = None
    if getattr(args, "map", None):
        from ..formats.maptoml import read_map

        mmap = read_map(args.map)
    return bank, mmap, None


def parse_frames(text: str | None, n_frames: int) -> list[int]:
    """'0,10,20' or '0:100:10' -> frame indices within the take."""
    if not text:
        return []
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if ":" in part:
                bits = [int(b) if b else None for b in part.split(":")]
                out.extend(range(*slice(*bits).indices(n_frames)))
            else:
                out.append(int(part))
        except ValueError:
            raise FacebankError(f"--obj-frames: {part!r} is not a frame number or start:stop:step") from None
    bad = [f for f in out if not 0 <= f < n_frames]
    if bad:
        raise FacebankError(f"--obj-frames: frame {bad[0]} is outside 0..{n_frames - 1}")
    return out


def note_first_compile() -> None:
    """Say so when the compiled kernels have no cache yet (the first run compiles them for ~30 s)."""
    cache = Path(__file__).resolve().parents[1] / "__pycache__"
    if not any(cache.glob("_bvls*.nbi")):
        print("first run: compiling the solver and rebuild kernels (about 30 s; cached for later runs)",
              flush=True)
