"""The package's public names: every one in ``facebank.__all__`` resolves, including the lazily loaded
ones, each from a fresh interpreter (where no submodule is imported yet)."""

from __future__ import annotations

import subprocess
import sys

import facebank


def test_every_public_name_resolves_from_a_fresh_import():
    lazy = subprocess.run([sys.executable, "-c", "import facebank; print(' '.join(n for n in facebank.__all__ "
                           "if n not in vars(facebank)))"], capture_output=True, text=True, check=True).stdout.split()
    assert {"Solver", "Rebuilder", "load_character"} <= set(lazy)  # still lazy: `import facebank` stays light
    for name in lazy:  # before: facebank.Rebuilder recursed without end until facebank.rebuild was imported
        r = subprocess.run([sys.executable, "-c", f"import facebank; print(type(facebank.{name}).__name__)"],
                           capture_output=True, text=True)
        assert r.returncode == 0, (name, r.stderr[-500:])
    assert all(hasattr(facebank, n) for n in facebank.__all__)
