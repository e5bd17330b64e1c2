"""bin/export: the exported forward against model.apply on two image sizes, the loaded
callable's pose against sgl_jax.predict, loading without the training code, the CLI."""

import json

import jax
import numpy as np
import pytest
from test_evaluate import data_root, frames, params  # noqa: F401 - the tiny scene's fixtures

import sgl_jax
from sgl_jax import checkpoint, export, model
from sgl_jax.cli import export as export_cli
from sgl_jax.config import Config, save_json

from helpers import run_script

predict = jax.jit(sgl_jax.predict, static_argnames="pnp_config")


@pytest.fixture(scope="module")
def exported(params, tmp_path_factory):  # noqa: F811 - fixture argument
    out = tmp_path_factory.mktemp("export") / "model"
    export.export_params(params, out, Config(), platforms=("cpu",))
    return out


@pytest.mark.parametrize("shape", [(2, 48, 64), (1, 24, 40)])
def test_exported_forward_equals_model_apply(exported, params, shape):  # noqa: F811
    images = np.random.default_rng(0).integers(0, 256, (*shape, 3), dtype=np.uint8)
    coords, conf = export.load(exported).forward(images)
    expected_coords, expected_conf = model.apply(params, images)
    assert coords.shape == (shape[0], shape[1] // 8, shape[2] // 8, 3)
    # Coordinates are metres of magnitude ~10 here: 1e-5 relative is a few float32 ulps.
    np.testing.assert_allclose(coords, expected_coords, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(conf, expected_conf, atol=1e-5, rtol=0)


def test_loaded_localize_equals_predict(exported, params, frames):  # noqa: F811
    localize = export.load(exported)
    config = localize.config
    solved = 0
    for i in range(len(frames)):
        frame = frames[i]
        got = localize(frame.image, frame.K)
        want = predict(
            params, frame.image, frame.K, alpha=config.selection.alpha, pnp_config=config.pnp
        )
        assert got.success == bool(want.success)
        assert got.num_inliers == int(want.num_inliers)
        if got.success:
            solved += 1
            np.testing.assert_allclose(got.R, want.R, atol=1e-4)
            np.testing.assert_allclose(got.t, want.t, atol=1e-4)
    assert solved > 0  # the comparison was between real poses, not identity fallbacks


@pytest.mark.slow
def test_loading_and_localizing_import_no_training_code(exported):
    run = run_script("export_load_only.py", str(exported))
    assert run.returncode == 0, run.stderr
    loaded = run.stdout.strip().splitlines()[-1]
    for training in ("sgl_jax.train", "sgl_jax.losses", "sgl_jax.bundles", "sgl_jax.data"):
        assert f"'{training}'" not in loaded, loaded
    assert "'sgl_jax.localize'" in loaded


def test_bin_export_writes_defaults_from_the_scene(params, frames, data_root, tmp_path, capsys):  # noqa: F811
    workdir = tmp_path / "tiny"  # named after the scene: bin/export finds it under --data-root
    checkpoint.save_params(workdir, params)
    save_json(Config(model=params.config), workdir / "config.json")
    out = tmp_path / "out"
    # The default platforms: one artifact lowered for CPU and CUDA (lowering needs no GPU).
    assert export_cli.main([str(workdir), str(out), "--data-root", str(data_root)]) == 0
    meta = json.loads((out / export.META_FILE).read_text())
    assert meta["platforms"] == ["cpu", "cuda"] and meta["config"]["model"]["width"] == 0.125
    np.testing.assert_allclose(meta["intrinsics"]["K"], frames.K(0))
    loaded = export.load(out)
    assert loaded.cameras.shape == (2, 4, 4)  # the tiny scene's training frames
    frame = frames[0]
    np.testing.assert_allclose(loaded.default_K((64, 48)), frame.K)
    np.testing.assert_allclose(loaded.default_K((32, 24)), np.diag([0.5, 0.5, 1]) @ frame.K)
    default, explicit = loaded(frame.image), loaded(frame.image, frame.K)
    assert default.success == explicit.success and default.num_inliers == explicit.num_inliers
    # A missing workdir and a folder that is not an export are one line each, status 2.
    assert export_cli.main([str(tmp_path / "nowhere"), str(tmp_path / "x")]) == 2
    assert "export: error:" in capsys.readouterr().err
    with pytest.raises(export.ExportError, match="not an export"):
        export.load(workdir)
