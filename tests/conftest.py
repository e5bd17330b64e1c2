"""Shared fixtures: the tiny synthetic scene and run config (built once per session), and the
real 7-Scenes samples beside the checkout (skipped when absent). Plain helpers are in
tests/helpers.py."""

import os
from pathlib import Path

import pytest

from sgl_jax.config import Config
from sgl_jax.data import synthetic

import helpers

SHARED_DATA = Path(
    os.environ.get("SGL_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    """A data root holding ``tiny``: :data:`helpers.TINY_SCENE` (64x48, 8 train and 4 test
    frames) rendered once per session. Shared by every test that asks: do not write into it
    (copy it first, as tests/test_cli.py does)."""
    root = tmp_path_factory.mktemp("tiny_scene")
    synthetic.make_scene(
        root / "tiny", helpers.TINY_SCENE, seed=helpers.TINY_SCENE_SEED, progress=False
    )
    return root


@pytest.fixture(scope="session")
def tiny_config() -> Config:
    """:func:`helpers.tiny_config` with its defaults: the tiny net on the tiny scene."""
    return helpers.tiny_config()


@pytest.fixture
def shared_7scenes() -> Path:
    """``../shared/data/7scenes`` (real samples); the test is skipped where it is absent."""
    root = SHARED_DATA / "7scenes"
    if not root.is_dir():
        pytest.skip(f"real 7-Scenes samples not found at {root}")
    return root
