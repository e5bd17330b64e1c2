"""Packaging: pyproject names every package folder, and the presets load by import from a
directory outside the clone (the wheel itself is built and used in ``.ci/wheel_smoke.sh``)."""

from pathlib import Path

import pytest

from sgl_jax import config as cfg

from helpers import run_script

REPO = Path(__file__).resolve().parents[1]


def _listed_packages() -> set[str]:
    text = (REPO / "pyproject.toml").read_text()
    line = next(line for line in text.splitlines() if line.startswith("packages = ["))
    return {name.strip(' "') for name in line.split("[", 1)[1].rstrip("]").split(",")}


def test_pyproject_lists_every_package_folder():
    found = {
        ".".join(init.parent.relative_to(REPO).parts)
        for init in (REPO / "sgl_jax").rglob("__init__.py")
    }
    assert _listed_packages() == found | {cfg.PRESET_PACKAGE}
    # The mapped folder is configs/ and holds one module per preset family.
    for module in cfg.PRESET_MODULES.values():
        assert (REPO / "configs" / f"{module}.py").is_file()


@pytest.mark.slow
def test_presets_load_by_import_from_another_directory(tmp_path):
    result = run_script("load_presets.py", cwd=tmp_path, timeout=120)
    assert result.returncode == 0, result.stderr
    for dataset in cfg.PRESET_MODULES:
        assert f"('{dataset}', 'cpu', '{dataset}')" in result.stdout
    assert "('7scenes', 'paper', '7scenes')" in result.stdout


def test_unknown_dataset_names_the_known_ones():
    with pytest.raises(KeyError, match="synthetic"):
        cfg.load_preset("nope")
