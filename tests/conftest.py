"""Shared fixtures: where the real sensor samples live."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# The real recordings are not copied into the repository: they sit in ../shared/realdata beside the
# checkout (on developer machines and in CI alike). VELVET_REALDATA points elsewhere if needed.
REALDATA = Path(os.environ.get("VELVET_REALDATA", REPO.parent / "shared" / "realdata"))


@pytest.fixture(scope="session")
def realdata() -> Path:
    """Folder of ../shared/realdata; fails in CI when missing (so real-data checks cannot vanish)."""
    if not REALDATA.is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"real sensor data not found at {REALDATA}; set VELVET_REALDATA")
        pytest.skip(f"real sensor data not found at {REALDATA}")
    return REALDATA
