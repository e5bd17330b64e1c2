"""Configs: presets load, overrides parse by field type, JSON round trip."""

import dataclasses

import pytest

from sgl_jax import config as cfg
from sgl_jax import keypoints


@pytest.mark.parametrize("dataset", ["7scenes", "cambridge", "synthetic"])
@pytest.mark.parametrize("preset", ["paper", "cpu"])
def test_presets_load(dataset, preset):
    config = cfg.load_preset(dataset, preset)
    assert config.dataset == dataset
    assert config.loss.beta == 100.0 and config.loss.gamma == 0.25
    if preset == "paper":  # the paper's range; the CPU demo's lower alpha is a measured choice
        assert 0.7 <= config.selection.alpha <= 0.95
        assert config.selection.view_shifts == ((0, 0),)  # the paper's single view
    assert config.model.patch_size == 8


def test_override_parses_by_type_and_rejects_unknown_keys():
    config = cfg.override(cfg.Config(), ["model.width=0.5", "pnp.refine=false", "train.seed=3"])
    assert config.model.width == 0.5 and config.pnp.refine is False and config.train.seed == 3
    with pytest.raises(KeyError, match="widht"):
        cfg.override(config, ["model.widht=1"])
    with pytest.raises(KeyError, match="section"):
        cfg.override(config, ["model=1"])
    with pytest.raises(ValueError, match="key=value"):
        cfg.override(config, ["model.width"])
    with pytest.raises(ValueError, match="boolean"):
        cfg.override(config, ["pnp.refine=maybe"])
    # An optional number: parsed as a float while it holds None, "none" resets it.
    ramped = cfg.override(config, ["loss.depth_repro_weight_late=0.3"])
    assert ramped.loss.depth_repro_weight_late == 0.3
    assert cfg.override(ramped, ["loss.depth_repro_weight_late=none"]) == config


def test_json_round_trip(tmp_path):
    config = cfg.override(
        cfg.load_preset("synthetic", "cpu"),
        ["model.spatial_block=transformer", "loss.depth_repro_ramp=0.4,0.6"],
    )
    cfg.save_json(config, tmp_path / "config.json")
    assert cfg.load_json(cfg.Config, tmp_path / "config.json") == config


def test_model_config_validates():
    with pytest.raises(ValueError, match="patch"):
        cfg.ModelConfig(patch_size=16)
    with pytest.raises(ValueError, match="spatial_block"):
        dataclasses.replace(cfg.ModelConfig(), spatial_block="mlp")


def test_missing_preset_module_is_named_and_other_import_errors_pass_through(monkeypatch):
    monkeypatch.setitem(cfg.PRESET_MODULES, "nowhere", "no_such_preset")
    with pytest.raises(FileNotFoundError, match="sgl_jax_configs.no_such_preset"):
        cfg.load_preset("nowhere")

    def broken_preset(name):
        raise ModuleNotFoundError("No module named 'some_dependency'", name="some_dependency")

    monkeypatch.setattr(cfg.importlib, "import_module", broken_preset)
    with pytest.raises(ModuleNotFoundError, match="some_dependency"):
        cfg.load_preset("synthetic")


def test_view_shifts_are_settable_from_the_command_line_and_survive_json(tmp_path):
    config = cfg.override(cfg.Config(), ["selection.view_shifts=0:0,4:0,0:4"])
    assert keypoints.check_shifts(config.selection.view_shifts) == ((0, 0), (4, 0), (0, 4))
    cfg.save_json(config, tmp_path / "c.json")
    again = cfg.load_json(cfg.Config, tmp_path / "c.json")
    assert keypoints.check_shifts(again.selection.view_shifts) == ((0, 0), (4, 0), (0, 4))
    with pytest.raises(ValueError, match="5:5"):
        cfg.override(config, ["selection.view_shifts=4,4"])
