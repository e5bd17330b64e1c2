"""bin/show-bundles: the bundle's matches split by the confidence filter (checked patch by
patch), and both PNGs written and not blank."""

import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sgl_jax
from sgl_jax import bundles, checkpoint, model, show_bundles, train
from sgl_jax.cli import show_bundles as show_bundles_cli
from sgl_jax.config import SelectionConfig
from sgl_jax.data import open_scene, synthetic


@pytest.fixture(scope="module")
def covisible(tiny_config, tmp_path_factory):
    """The tiny config on a 64x48 scene with 40 training frames: the 8 frames of the tiny
    scene span the whole trajectory (45 deg apart), so no pair has SIFT matches; 40 give
    10-24."""
    config = tiny_config
    # SIFT at full resolution: at the bundles' default 0.75 a 64x48 frame keeps too few.
    config = dataclasses.replace(config, bundle=dataclasses.replace(config.bundle, sift_scale=1.0))
    root = tmp_path_factory.mktemp("covisible")
    scene_config = synthetic.SyntheticSceneConfig(
        width=64, height=48, train_sequences=1, train_frames=40, test_sequences=1, test_frames=2
    )
    synthetic.make_scene(f"{root}/tiny", scene_config, seed=0, progress=False)
    return open_scene(f"{root}/tiny"), config, root


def _unsaturated(params):
    """Random-init params whose confidences spread around 0.5 instead of clipping at 1: the
    He-initialised last refinement conv (the only 1x1 conv with 64 outputs) is shrunk, else
    every patch's c_uv is the clip value and every alpha keeps every patch."""

    def shrink(leaf):
        conf_kernel = leaf.ndim == 4 and leaf.shape[:2] == (1, 1) and leaf.shape[-1] == 64
        return leaf * 0.05 if conf_kernel else leaf

    return params.replace(variables=jax.tree_util.tree_map(shrink, params.variables))


@pytest.fixture(scope="module")
def workdir(covisible, tmp_path_factory):
    """Checkpoints at steps 2 and 4 (two different inits) in a workdir named after the scene,
    its bundle table, and the training frame with the most retrieved neighbours."""
    scene, config, _ = covisible
    run = tmp_path_factory.mktemp("runs") / "tiny"
    manager = checkpoint.checkpoint_manager(run, config.train)
    centre = np.mean(scene.split("train").cam_to_world[:, :3, 3], axis=0)
    for step, seed in ((2, 1), (4, 2)):
        params = _unsaturated(model.init_params(jax.random.PRNGKey(seed), config.model, centre))
        state = train.create_train_state(params, config.train).replace(
            step=jnp.asarray(step, jnp.int32)
        )
        checkpoint.save_checkpoint(manager, state, config)
    manager.close()
    table = bundles.build_bundle_table(
        scene.split("train"), run / "bundles", config.bundle, config.train.bundle_size
    )
    return run, table, int(np.argmax((table.neighbours >= 0).sum(axis=1)))


def _patch(pixels):
    col, row = np.floor(np.asarray(pixels)).astype(int).T // 8
    return row, col


@pytest.mark.parametrize("alpha", [0.0, 0.8])
def test_matches_split_by_the_confidence_filter(covisible, workdir, alpha):
    scene, config, _ = covisible
    config = dataclasses.replace(config, selection=SelectionConfig(alpha=alpha))
    frames = scene.split("train")
    run, table, frame = workdir
    view = show_bundles.bundle_view(sgl_jax.load(run), config, frames, table, frame)
    assert view.indices[0] == frame and len(view.indices) == 1 + config.train.bundle_size
    assert view.images.shape == (len(view.indices), 48, 64, 3)
    total = 0
    for j, (kq, kj, cq, cj) in enumerate(view.matches, start=1):
        total += len(kq) + len(cq)
        for pixels, slot in ((kq, 0), (kj, j)):
            assert np.all(view.kept[slot][_patch(pixels)])  # kept matches: both patches kept
        if len(cq):
            both = view.kept[0][_patch(cq)] & view.kept[j][_patch(cj)]
            assert not np.any(both)  # eliminated: at least one end below the threshold
    assert total > 0
    if alpha == 0.0:  # the threshold is the minimum: every patch and every match survives
        assert view.kept.all() and all(len(cq) == 0 for _, _, cq, _ in view.matches)
    else:
        assert not view.kept.all()


def test_bin_show_bundles_writes_readable_pngs(covisible, workdir, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    _, _, root = covisible
    run, _, frame = workdir
    out = tmp_path / "figures"
    argv = [str(run), "--frame", str(frame), "--out", str(out), "--data-root", str(root), "--quiet"]
    assert show_bundles_cli.main(argv) == 0
    written = sorted(p.name for p in out.iterdir())
    assert written == [f"bundle_{frame:05d}.png", f"mosaic_progress_{frame:05d}.png"]
    for name in written:
        image = cv2.imread(str(out / name))
        assert image is not None and image.shape[0] > 200 and image.shape[1] > 300
        assert image.std() > 20.0 and len(np.unique(image.reshape(-1, 3), axis=0)) > 500
    assert "wrote" in capsys.readouterr().out
    argv = [str(run), "--frame", "99", "--data-root", str(root)]
    assert show_bundles_cli.main(argv) == 2
    assert "training split has frames 0..39" in capsys.readouterr().err
