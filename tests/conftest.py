"""Shared fixtures: paths to ../shared/data and the ICT-FaceKit bank, loaded once per session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# property tests draw the same examples on every run (a CI gate must not be flaky) and have no deadline
# (the machine is shared); run with HYPOTHESIS_PROFILE=explore to search afresh
settings.register_profile("facebank", derandomize=True, deadline=None)
settings.register_profile("explore", deadline=None, max_examples=500)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "facebank"))

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACEBANK_SHARED", REPO.parent / "shared")) / "data"
ICT = SHARED / "ict-facekit"
ANIMFACE = SHARED / "animface"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not found at {path} (set FACEBANK_SHARED to the folder holding data/)")
    return path


@pytest.fixture(scope="session")
def ict_dir() -> Path:
    return _need(ICT)


@pytest.fixture(scope="session")
def animface_dir() -> Path:
    return _need(ANIMFACE)


@pytest.fixture(scope="session")
def ict_bank(ict_dir, tmp_path_factory):
    """The ICT-FaceKit bank (26,719 vertices, 57 expressions), loaded once per test session."""
    from facebank import load_bank

    return load_bank(ict_dir, neutral="generic_neutral_mesh",
                     cache_dir=tmp_path_factory.mktemp("bank-cache"))


@pytest.fixture(scope="session")
def ict_landmarks(ict_dir):
    """The 68 landmark vertex indices shipped with ICT-FaceKit."""
    import json

    data = json.loads((ict_dir / "vertex_indices.json").read_text())
    return data
