"""Training: schedule and optimiser against hand computation, a few steps of each stage lower
the loss on a tiny synthetic scene, stage-2 batches and the command-line config logic."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgl_jax import bundles, checkpoint, losses, model, train
from sgl_jax.cli import train as train_cli
from sgl_jax.config import Config, ModelConfig, TrainConfig
from sgl_jax.data import bundle_batches, open_scene, pipeline

from helpers import TINY_SETS, example_targets


@pytest.fixture(scope="module")
def tiny(tiny_scene, tiny_config):
    """The tiny scene (conftest: 64x48, 8 train and 4 test frames), the tiny config and the
    data root holding the scene."""
    return open_scene(f"{tiny_scene}/tiny"), tiny_config, tiny_scene


def test_schedule_warmup_then_cosine_matches_hand_computation():
    cfg = TrainConfig(learning_rate=1e-3, warmup_steps=10, stage1_steps=100, final_lr_fraction=0.1)
    schedule = train.learning_rate_schedule(cfg, 1)
    peak, end = 1e-3, 1e-4
    for step in (0, 5, 10, 40, 99):
        if step < 10:
            expected = peak / 10 + (peak - peak / 10) * step / 10
        else:
            frac = (step - 10) / 90
            expected = end + (peak - end) * 0.5 * (1 + np.cos(np.pi * frac))
        np.testing.assert_allclose(float(schedule(step)), expected, rtol=1e-5)
    # Warmup is capped at a quarter of a short stage.
    short = dataclasses.replace(cfg, stage2_steps=8, stage2_warmup_steps=100)
    np.testing.assert_allclose(
        float(train.learning_rate_schedule(short, 2)(2)), short.stage2_learning_rate, rtol=1e-5
    )


def test_first_adam_step_moves_each_weight_by_the_learning_rate():
    """Adam's first update is -lr * g / (|g| + eps): each weight moves by ~lr against g."""
    cfg = TrainConfig(learning_rate=1e-2, warmup_steps=0, stage1_steps=10, grad_clip_norm=1e9)
    params = model.SGLParams(
        variables={"params": {"w": jnp.array([1.0, -2.0, 3.0])}},
        scene_center=jnp.zeros(3),
        config=ModelConfig(width=0.125),
    )
    state = train.create_train_state(params, cfg)
    grads = {"params": {"w": jnp.array([0.5, -4.0, 1e-3])}}
    new_state, update_metrics = state.apply_gradients(grads)
    grad_norm = update_metrics["grad_norm"]
    expected = np.array([1.0, -2.0, 3.0]) - 1e-2 * np.sign([0.5, -4.0, 1e-3])
    np.testing.assert_allclose(new_state.params.variables["params"]["w"], expected, rtol=1e-4)
    np.testing.assert_allclose(float(grad_norm), np.linalg.norm([0.5, -4.0, 1e-3]), rtol=1e-6)
    assert int(new_state.step) == 1


def test_params_average_follows_the_numpy_recursion_and_is_off_by_default():
    """``ema_decay``: the optimiser state holds avg_k = d avg_{k-1} + (1 - d) p_k, avg_0 = p_0;
    ``averaged()`` swaps it in. Off (0), the optimiser is the plain one and averaged() is a
    no-op, so checkpoints written without it keep their tree."""
    decay = 0.75
    cfg = TrainConfig(learning_rate=1e-2, warmup_steps=0, stage1_steps=10, ema_decay=decay)
    params = model.SGLParams(
        variables={"params": {"w": jnp.array([1.0, -2.0, 3.0]), "b": jnp.array([0.5])}},
        scene_center=jnp.zeros(3),
        config=ModelConfig(width=0.125),
    )
    state = train.create_train_state(params, cfg)
    grads = [
        {"params": {"w": jnp.array(g[:3]), "b": jnp.array(g[3:])}}
        for g in ([0.5, -4.0, 1.0, 2.0], [-1.0, 1.0, 0.3, -0.2], [0.2, 0.1, -3.0, 1.0])
    ]
    expected = {k: np.asarray(v) for k, v in params.variables["params"].items()}
    for g in grads:
        state, _ = jax.jit(lambda s, g: s.apply_gradients(g))(state, g)
        for k in expected:
            raw = np.asarray(state.params.variables["params"][k])
            expected[k] = decay * expected[k] + (1 - decay) * raw
    averaged = state.averaged()
    for k in expected:
        np.testing.assert_allclose(averaged.params.variables["params"][k], expected[k], rtol=1e-6)
        assert not np.allclose(
            averaged.params.variables["params"][k], state.params.variables["params"][k]
        )
    assert int(averaged.step) == int(state.step) == 3

    plain = train.create_train_state(params, dataclasses.replace(cfg, ema_decay=0.0))
    assert plain.averaged() is plain
    structure = jax.tree_util.tree_structure
    assert structure(plain.opt_state) == structure(
        train.make_optimizer(cfg, 1).init(params.variables)[0]
    )


def _state(config: Config, frames) -> train.TrainState:
    from sgl_jax.data import targets

    center = targets.mean_scene_coordinate(frames)
    params = model.init_params(jax.random.PRNGKey(0), config.model, center)
    return train.create_train_state(params, config.train)


@pytest.mark.slow
def test_stage1_steps_lower_the_loss(tiny):
    scene, config, _ = tiny
    # The reprojection weight ramps up over steps 2-6 (small: the loss must still fall).
    stage1 = 16
    config = dataclasses.replace(
        config,
        loss=dataclasses.replace(
            config.loss,
            depth_repro_weight=0.0,
            depth_repro_weight_late=0.002,
            depth_repro_ramp=(0.125, 0.375),
        ),
        train=dataclasses.replace(config.train, stage1_steps=stage1),
    )
    frames = scene.split("train")
    batch = pipeline.make_batch(frames, config.data, 2, seed=0, step=0)
    state = _state(config, frames)
    losses, weights = [], []
    for _step in range(8):
        state, metrics = train.train_step_stage1(state, batch, config)
        losses.append(float(metrics["loss"]))
        weights.append(float(metrics["depth_repro_weight"]))
    assert np.all(np.isfinite(losses))
    assert losses[-1] < 0.8 * losses[0], losses
    assert int(state.step) == 8
    np.testing.assert_allclose(weights, np.interp(np.arange(8), [2, 6], [0.0, 0.002]), atol=1e-9)


@pytest.mark.slow
def test_stage1_dropout_masks_follow_seed_and_step(tiny):
    scene, config, _ = tiny
    frames = scene.split("train")
    # A constant reprojection weight: at fixed weights and batch, only the mask can make the
    # loss depend on the step (the learning rate acts after the loss is taken).
    config = dataclasses.replace(
        config,
        model=dataclasses.replace(config.model, feature_dropout=0.5),
        loss=dataclasses.replace(config.loss, depth_repro_weight_late=None),
    )
    batch = pipeline.make_batch(frames, config.data, 2, seed=0, step=0)

    def loss_at(config, step=0):
        state = _state(config, frames)
        _, metrics = train.train_step_stage1(state.replace(step=state.step + step), batch, config)
        return float(metrics["loss"])

    reseeded = dataclasses.replace(config, train=dataclasses.replace(config.train, seed=1))
    # Same (seed, step): the same mask, so a resumed run repeats an unbroken one.
    assert loss_at(config) == loss_at(config)
    assert loss_at(config, step=1) != loss_at(config)
    assert loss_at(reseeded) != loss_at(config)


@pytest.mark.slow
def test_stage2_batches_and_steps_lower_the_loss(tiny, tmp_path):
    scene, config, _ = tiny
    frames = scene.split("train")
    table = bundles.build_bundle_table(frames, tmp_path, config.bundle, config.train.bundle_size)
    make = bundle_batches.BundleBatches(frames, table, config)
    batch = make(3)
    n = config.train.bundle_size + 1
    assert batch["image"].shape == (2, n, 48, 64, 3)
    assert batch["depth"].shape == (2, n, 48, 64)
    assert batch["tracks"].shape == (2, 64, n)
    # Bundle slot 0 is the anchor drawn like the stage-1 order; images are the frames'
    # un-augmented examples.
    anchors = pipeline.batch_indices(len(frames), 2, config.train.seed, 3)
    np.testing.assert_array_equal(batch["bundle_index"][:, 0], anchors)
    np.testing.assert_array_equal(batch["image"][1, 0], frames[int(anchors[1])].image)
    np.testing.assert_array_equal(make(3)["tracks"], batch["tracks"])

    # Stage 2 starts from a briefly trained stage 1 (random coordinates give no RANSAC pose).
    state = _state(config, frames)
    first = pipeline.make_batch(frames, config.data, 2, seed=0, step=0)
    for _step in range(8):
        state, _ = train.train_step_stage1(state, first, config)
    stage2 = dataclasses.replace(
        config, train=dataclasses.replace(config.train, stage2_learning_rate=3e-4)
    )
    state = train.start_stage(state, stage2.train, 2)
    losses = []
    for _step in range(4):
        state, metrics = train.train_step_stage2(state, batch, stage2)
        losses.append(float(metrics["loss"]))
        assert np.isfinite(float(metrics["grad_norm"])) and float(metrics["grad_norm"]) > 0
    assert losses[-1] < losses[0], losses


def test_scale_steps_keeps_the_preset_ratio_and_run_config_reads_saved_config(tmp_path):
    config = Config(train=TrainConfig(stage1_steps=1500, stage2_steps=100))
    scaled = train_cli.scale_steps(config, 160)
    assert (scaled.train.stage1_steps, scaled.train.stage2_steps) == (150, 10)
    with pytest.raises(ValueError, match="--steps"):
        train_cli.scale_steps(config, 0)
    fresh = train_cli.run_config("synthetic", tmp_path, preset="cpu", steps=None, resume=True)
    assert fresh.dataset == "synthetic"
    from sgl_jax import config as config_lib

    saved = config_lib.override(fresh, ["train.batch_size=6"])
    config_lib.save_json(saved, tmp_path / checkpoint.RUN_CONFIG_FILE)
    resumed = train_cli.run_config(
        "synthetic", tmp_path, preset="cpu", steps=None, resume=True, overrides=("train.seed=3",)
    )
    assert resumed.train.batch_size == 6 and resumed.train.seed == 3
    assert train_cli.dataset_of("fire", None) == "7scenes"
    assert train_cli.dataset_of("KingsCollege", None) == "cambridge"


@pytest.mark.parametrize("with_depth, expected", [(True, "7scenes"), (False, "cambridge")])
def test_own_scenes_pick_the_preset_by_their_depth(tmp_path, with_depth, expected):
    from sgl_jax.data import dsac_layout, open_scene

    K = np.array([[40.0, 0, 16], [0, 42.0, 12], [0, 0, 1]])
    for split in ("train", "test"):
        dsac_layout.write_frame(
            tmp_path / "mine",
            split,
            "frame-000000",
            np.eye(4),
            K,
            image=np.zeros((24, 32, 3), np.uint8),
            depth_m=np.full((24, 32), 2.0, np.float32) if with_depth else None,
        )
    scene = open_scene("mine", tmp_path)
    assert scene.layout == "dsac"
    assert train_cli.dataset_of("mine", scene) == expected


def _matchless_table(frames) -> bundles.BundleTable:
    """A bundle table of ``frames`` without neighbours or matches (only the image sizes)."""
    n, (height, width) = len(frames), frames[0].image.shape[:2]
    return bundles.BundleTable(
        names=tuple(frames.names),
        neighbours=np.full((n, 1), -1, np.int32),
        image_hw=np.tile([height, width], (n, 1)),
        pairs=np.zeros((0, 2), np.int32),
        offsets=np.zeros(1, np.int64),
        pixels_a=np.zeros((0, 2), np.float32),
        pixels_b=np.zeros((0, 2), np.float32),
        ratio=np.zeros(0, np.float32),
    )


def test_bundle_batches_map_match_pixels_onto_the_cropped_example(tiny):
    """64x48 frames into a 40x24 example: resize by 0.625 to 40x30, centre crop of 3 rows. A
    source pixel mapped like a match lands where the example's camera sees its scene point,
    and the example's target there is that point (to a fraction of a pixel's footprint)."""
    scene, config, _ = tiny
    frames = scene.split("train")
    config = dataclasses.replace(
        config, data=dataclasses.replace(config.data, image_height=24, image_width=40)
    )
    make = bundle_batches.BundleBatches(frames, _matchless_table(frames), config)
    np.testing.assert_allclose(make.pixel_scale, (0.625, 0.625))
    np.testing.assert_allclose(make.pixel_offset, (0.0, 3.0))

    frame = frames[1]
    example = pipeline.frame_example(frame, config.data, None)
    coords, valid = example_targets(example)
    rows, cols = np.nonzero(frame.depth > 0)
    source = np.stack([cols, rows], -1) + 0.5  # pixel centres, as SIFT matches are stored
    depth = frame.depth[rows, cols].astype(np.float64)
    rays = np.linalg.solve(frame.K, np.c_[source, np.ones(len(source))].T).T
    world = (frame.cam_to_world @ np.c_[rays * depth[:, None], np.ones(len(rays))].T).T[:, :3]

    def mapped(offset):
        return source * np.asarray(make.pixel_scale) - np.asarray(offset)

    pixels = mapped(make.pixel_offset)
    inside = np.all((pixels >= 0) & (pixels < (40, 24)), axis=1)
    assert inside.mean() > 0.5
    world_to_cam = np.linalg.inv(example["cam_to_world"].astype(np.float64))
    cam = (world_to_cam @ np.c_[world, np.ones(len(world))].T).T[:, :3]
    projected = (example["K"].astype(np.float64) @ cam.T).T
    projected = projected[:, :2] / projected[:, 2:]
    np.testing.assert_allclose(projected[inside], pixels[inside], atol=1e-3)

    footprint = cam[:, 2] / example["K"][0, 0]  # metres per example pixel at the point

    def target_error(pixels):
        ok = np.all((pixels >= 0) & (pixels < (40, 24)), axis=1)
        col, row = np.floor(pixels[ok]).astype(int).T
        channel = (row % 8) * 8 + col % 8
        target = coords[row // 8, col // 8, channel]
        error = np.linalg.norm(target - world[ok], axis=1) / footprint[ok]
        return np.median(error[valid[row // 8, col // 8, channel]])

    assert target_error(pixels) < 0.75
    assert target_error(mapped((0.0, 0.0))) > 2.0  # the crop ignored: rows 3 px off


@pytest.mark.slow
def test_bin_train_runs_both_stages_then_evaluates(tiny, tmp_path, capsys):
    _, _, root = tiny
    workdir = tmp_path / "run"
    tiny_sets = [
        *TINY_SETS,
        "bundle.max_tracks=64",
        "bundle.min_matches=8",
        "train.batch_size=2",
        "train.stage2_batch_size=2",
        "train.bundle_size=2",
        "train.stage1_steps=10",  # a 10:1 stage ratio, so that both stages run
        "train.stage2_steps=1",
        "train.warmup_steps=0",
        "train.stage2_warmup_steps=0",
        "train.checkpoint_every=2",
        "train.log_every=1",
        "train.eval_every=3",
        "train.eval_frames=2",
        "eval.batch_size=2",
    ]
    argv = ["--scene", "tiny", "--data-root", str(root), "--workdir", str(workdir)]
    argv += [arg for item in tiny_sets for arg in ("--set", item)]
    # --steps 6 keeps the configured stage ratio (10:1): 5 + 1 steps.
    assert train_cli.main(argv + ["--steps", "6"]) == 0
    out = capsys.readouterr().out
    assert "training tiny (7scenes, preset cpu): 5 + 1 steps, batch 2" in out
    assert "test: median" in out and "(4 frames," in out
    saved = json.loads((workdir / "config.json").read_text())
    assert (saved["train"]["stage1_steps"], saved["train"]["stage2_steps"]) == (5, 1)
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert {r["stage"] for r in records if "stage" in r} == {1, 2}
    trained = [r for r in records if r["event"] == "train"]
    assert [r["step"] for r in trained] == [1, 2, 3, 4, 5, 6]
    assert all(r["train_s"] <= r["wall_s"] and r["learning_rate"] > 0 for r in trained)
    # Test evaluations every 3 steps, on 2 of the 4 test frames, logged beside the losses.
    evaluated = [r for r in records if r["event"] == "eval"]
    assert [(r["step"], r["stage"]) for r in evaluated] == [(3, 1), (6, 2)]
    assert all(r["test_frames"] == 2 and "test_median_cm" in r for r in evaluated)
    assert json.loads((workdir / "eval_test.json").read_text())["summary"]["frames"] == 4
    assert (
        sorted(p.name for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())[-1] == "6"
    )
    # An unknown scene is one clear error line and exit status 2.
    assert train_cli.main(["--scene", "nowhere", "--data-root", str(root)]) == 2
    assert "train:" in capsys.readouterr().err


def _pixel_gap_px(params, frames) -> float:
    """Median over training patches (points within 4 px of their patch) of how far the
    confidence's pixel is from the pixel the point really projects nearest to (GT pose)."""
    gaps = []
    for i in range(len(frames)):
        frame = frames[i]
        coords, conf = model.apply(params, jnp.asarray(frame.image)[None])
        errors, _ = losses.patch_reprojection_errors(
            coords[0], jnp.float32(frame.K), jnp.float32(frame.cam_to_world)
        )
        errors = np.asarray(errors).reshape(-1, 64)
        chosen = np.asarray(jnp.argmax(conf[0], axis=-1)).reshape(-1)
        rows = np.arange(len(chosen))
        inside = errors.min(axis=1) < 4.0
        gaps.append((errors[rows, chosen] - errors.min(axis=1))[inside])
    return float(np.median(np.concatenate(gaps)))


@pytest.mark.slow
def test_confidence_pixel_gap_shrinks_with_training(tiny, tmp_path):
    """Issue 11's keypoint-point coupling on a tiny scene: with the points trained to be the
    scene point at the confidence's pixel, the confidence's pixel moves towards where the
    point projects as training goes on. (At 200 steps the gap was still 2.3-4.6 px and moved
    with the batches' float rounding; by 300 it is 1.4 px from 4.1 at step 60.)"""
    scene, config, _ = tiny
    cfg = dataclasses.replace(
        config,
        loss=dataclasses.replace(config.loss, coord_target="confidence"),
        train=dataclasses.replace(
            config.train, stage1_steps=300, stage2_steps=0, checkpoint_every=60, keep_checkpoints=6
        ),
    )
    train.train(cfg, scene, tmp_path, progress=False)
    frames = scene.split("train")
    early = checkpoint.load_params(tmp_path / "checkpoints" / "60" / "params")
    late = checkpoint.load_params(tmp_path / "checkpoints" / "300" / "params")
    gap_early, gap_late = _pixel_gap_px(early, frames), _pixel_gap_px(late, frames)
    print(f"pixel gap: {gap_early:.2f} px at step 60, {gap_late:.2f} px at step 300")
    assert gap_late < 0.6 * gap_early
