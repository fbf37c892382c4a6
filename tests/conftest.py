"""Shared fixtures. Tests write only to tmp_path; ../shared/data is optional (tests skip without it)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"needs the shared reference data at {SHARED} (absent on this machine)")
    return SHARED


@pytest.fixture(scope="session")
def tracker():
    from facemorph.landmarks import FaceTracker

    return FaceTracker()


@pytest.fixture(scope="session")
def astronaut() -> np.ndarray:
    from facemorph.sources import sample_image

    return sample_image("astronaut")


@pytest.fixture(scope="session")
def grace_hopper() -> np.ndarray:
    from facemorph.sources import sample_image

    return sample_image("grace_hopper")


@pytest.fixture()
def fresh(tracker):
    """The session tracker with its tracks forgotten."""
    tracker.reset()
    return tracker


def inter_ocular(lm: np.ndarray) -> float:
    """Distance between the eye outer corners (landmarks 33 and 263), pixels."""
    return float(np.linalg.norm(lm[33, :2] - lm[263, :2]))
