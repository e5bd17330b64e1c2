"""Shared fixtures: the real 7-Scenes samples beside the checkout (skipped when absent)."""

import os
from pathlib import Path

import pytest

SHARED_DATA = Path(
    os.environ.get("SGL_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)


@pytest.fixture
def shared_7scenes() -> Path:
    """``../shared/data/7scenes`` (real samples); the test is skipped where it is absent."""
    root = SHARED_DATA / "7scenes"
    if not root.is_dir():
        pytest.skip(f"real 7-Scenes samples not found at {root}")
    return root
