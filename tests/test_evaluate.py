"""Batch evaluation against unbatched predict, the alpha sweep's single forward, bin/eval."""

import dataclasses
import json
import math
import shutil

import jax
import numpy as np
import pytest

import sgl_jax
from sgl_jax import checkpoint, diagnose, evaluate, metrics, model
from sgl_jax.config import Config, DataConfig, LossConfig, ModelConfig, PnPConfig, save_json
from sgl_jax.data import open_scene, pipeline, synthetic

BATCH = 2  # 5 test frames: two full batches and a padded one
TINY = synthetic.SyntheticSceneConfig(
    width=64, height=48, train_sequences=1, train_frames=2, test_sequences=1, test_frames=5
)
SUMMARY_KEYS = {
    "frames",
    "median_translation_cm",
    "median_rotation_deg",
    "within_5cm_5deg",
    "within_2cm_2deg",
    "within_10cm_10deg",
    "failures",
    "frames_per_second",
}


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    synthetic.make_scene(root / "tiny", TINY, seed=0, workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def frames(data_root):
    return open_scene("tiny", data_root).split("test")


@pytest.fixture(scope="module")
def params(frames):
    # Spread-out random coordinates (large final-layer init) so that RANSAC finds poses and
    # the comparison below is between real solutions, not between two identity fallbacks.
    model_config = ModelConfig(width=0.125, coord_init_scale=3.0)
    centre = np.mean(frames.cam_to_world[:, :3, 3], axis=0)
    return sgl_jax.init(jax.random.PRNGKey(0), model_config, scene_center=centre)


# Jitted to compile once instead of dispatching op by op; still one image, no batch.
predict = jax.jit(sgl_jax.predict, static_argnames=("pnp_config", "view_shifts"))


TINY_DATA = DataConfig(image_height=TINY.height, image_width=TINY.width)  # the files' size


def _config(**pnp):
    return Config(data=TINY_DATA, pnp=dataclasses.replace(PnPConfig(), **pnp))


def test_error_by_view_distance_pairs_each_frame_with_its_nearest_training_view():
    # Training cameras at x = 0, 1, 2 m (one pose missing); test cameras 0.1-0.5 m beside them.
    train = np.tile(np.eye(4), (4, 1, 1))
    train[:3, 0, 3] = [0.0, 1.0, 2.0]
    train[3] = np.nan
    offsets = [0.3, 0.1, 0.5, 0.2, 0.4]
    frames = []
    for k, offset in enumerate(offsets):
        gt = np.eye(4)
        gt[:3, 3] = [k % 3, offset, 0.0]
        frames.append({"gt_cam_to_world": gt, "translation_error_cm": 10.0 * offset})
        frames[-1]["rotation_error_deg"] = offset
    table = evaluate.error_by_view_distance({"frames": frames}, train)
    assert [row["distance_cm"][1] for row in table["bins"]] == pytest.approx([10, 20, 30, 40, 50])
    assert [row["median_translation_cm"] for row in table["bins"]] == pytest.approx([1, 2, 3, 4, 5])
    assert table["spearman"] == pytest.approx(1.0)


def test_padded_last_batch_matches_unbatched_predict(params, frames):
    config = _config()
    before = evaluate._localize._cache_size()
    result = evaluate.evaluate_scene(params, frames, config, batch_size=BATCH, progress=False)
    # One compile for three batches, the padded last one included.
    assert evaluate._localize._cache_size() == before + 1
    assert [r["name"] for r in result["frames"]] == frames.names
    assert any(r["success"] for r in result["frames"])
    for record in result["frames"]:
        frame = frames[record["index"]]
        expected = predict(
            params, frame.image, frame.K, alpha=config.selection.alpha, pnp_config=config.pnp
        )
        assert record["kept"] == int(np.sum(expected.mask))
        assert record["success"] == bool(expected.success)
        assert record["inliers"] == int(expected.num_inliers)
        if record["success"]:
            np.testing.assert_allclose(record["cam_to_world"], expected.cam_to_world, atol=1e-3)
    # Evaluating again (other frame count, same batch size) reuses the compiled network.
    evaluate.evaluate_scene(params, [frames[0]], config, batch_size=BATCH, progress=False)
    assert evaluate._localize._cache_size() == before + 1


def test_grid_views_in_batches_match_predict_with_the_same_views(params, frames):
    shifts = ((0, 0), (4, 0), (0, 4))
    config = _config()
    config = dataclasses.replace(
        config, selection=dataclasses.replace(config.selection, view_shifts=shifts)
    )
    result = evaluate.evaluate_scene(params, frames, config, batch_size=BATCH, progress=False)
    assert any(r["success"] for r in result["frames"])
    for record in result["frames"]:
        frame = frames[record["index"]]
        expected = predict(
            params,
            frame.image,
            frame.K,
            alpha=config.selection.alpha,
            pnp_config=config.pnp,
            view_shifts=shifts,
        )
        assert record["kept"] == int(np.sum(expected.mask))
        assert record["success"] == bool(expected.success)
        if record["success"]:
            np.testing.assert_allclose(record["cam_to_world"], expected.cam_to_world, atol=1e-3)


def test_errors_follow_the_predicted_pose(params, frames):
    result = evaluate.evaluate_scene(params, frames, _config(), batch_size=BATCH, progress=False)
    for record in result["frames"]:
        gt, pred = np.array(record["gt_cam_to_world"]), np.array(record["cam_to_world"])
        np.testing.assert_allclose(gt, frames.cam_to_world[record["index"]])
        if record["success"]:
            centre_cm = 100 * np.linalg.norm(gt[:3, 3] - pred[:3, 3])
            assert record["translation_error_cm"] == pytest.approx(centre_cm)
        else:
            assert record["translation_error_cm"] == math.inf
    summary = result["summary"]
    assert set(summary) == SUMMARY_KEYS
    assert summary["frames"] == len(frames)
    assert summary["failures"] == sum(not r["success"] for r in result["frames"])


def test_failed_pnp_counts_as_failure(params, frames):
    # PnP cannot succeed with fewer kept points than it needs: every frame must fail loudly.
    config = _config(min_points=10_000)
    result = evaluate.evaluate_scene(params, frames, config, batch_size=BATCH, progress=False)
    summary = result["summary"]
    assert summary["frames"] == len(frames) and summary["failures"] == len(frames)
    assert summary["median_translation_cm"] == math.inf
    assert summary["within_10cm_10deg"] == 0.0


def test_sweep_runs_the_network_once_per_frame(params, frames, monkeypatch):
    calls = []
    localize = evaluate._localize

    def counting(p, images, K, alphas, pnp_config, workers, shifts):
        calls.append((images.shape[0], alphas.shape[0]))
        return localize(p, images, K, alphas, pnp_config, workers, shifts)

    monkeypatch.setattr(evaluate, "_localize", counting)
    alphas = [0.5, 0.8, 0.95]
    sweep = evaluate.sweep_alpha(
        params, frames, alphas, _config(), batch_size=BATCH, progress=False
    )
    # One warm-up (compile) call plus one per batch, ceil(5 / 2) = 3 batches, each with the
    # network once and every alpha's selection and PnP.
    assert calls == [(BATCH, len(alphas))] * (1 + math.ceil(len(frames) / BATCH))
    assert sweep["alphas"] == alphas and len(sweep["results"]) == 3
    kept = np.array([[r["kept"] for r in result["frames"]] for result in sweep["results"]])
    assert np.all(np.diff(kept, axis=0) <= 0)  # a higher threshold keeps no more patches
    monkeypatch.setattr(evaluate, "_localize", localize)
    single = evaluate.evaluate_scene(
        params, frames, _config(), alpha=0.95, batch_size=BATCH, progress=False
    )
    for swept, alone in zip(sweep["results"][2]["frames"], single["frames"], strict=True):
        assert swept["kept"] == alone["kept"] and swept["success"] == alone["success"]
        assert swept["inliers"] == alone["inliers"]


def test_parse_sweep():
    assert evaluate.parse_sweep("0.5:0.99:0.05") == pytest.approx(
        [0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95]
    )
    assert evaluate.parse_sweep("0.7:0.9:0.1") == pytest.approx([0.7, 0.8, 0.9])
    with pytest.raises(ValueError, match="START:STOP:STEP"):
        evaluate.parse_sweep("0.5-0.9")


def test_json_round_trip_keeps_failures_infinite(tmp_path):
    result = {
        "scene": "x",
        "alpha": 0.8,
        "summary": {"median_translation_cm": math.inf, "median_rotation_deg": 1.0},
        "frames": [{"translation_error_cm": math.inf, "rotation_error_deg": math.inf}],
    }
    path = evaluate.write_json(result, tmp_path / "r.json")
    text = path.read_text()
    assert "Infinity" not in text and json.loads(text)["summary"]["median_translation_cm"] is None
    (loaded,) = evaluate.load_results(path)
    assert loaded["summary"]["median_translation_cm"] == math.inf
    assert loaded["frames"][0]["rotation_error_deg"] == math.inf


def test_frames_are_evaluated_at_the_training_size(params, frames):
    # A net trained at half the files' size is tested at that size, as training saw frames.
    half = dataclasses.replace(_config(), data=DataConfig(image_height=24, image_width=32))
    result = evaluate.evaluate_scene(params, frames, half, batch_size=BATCH, progress=False)
    for record in result["frames"]:
        frame = pipeline.network_frame(frames[record["index"]], half.data)
        assert frame.image.shape == (24, 32, 3)
        expected = predict(params, frame.image, frame.K, alpha=half.selection.alpha)
        assert record["kept"] == int(np.sum(expected.mask))
        assert record["inliers"] == int(expected.num_inliers)
    diagnosis = diagnose.diagnose_frames(params, frames, half, alpha=0.0, progress=False)
    assert {r["kept"] for r in diagnosis["frames"]} == {3 * 4}  # every patch of 32x24
    (row,) = diagnose.kept_point_curve(params, frames, half, [0.0], progress=False)
    assert row["kept_frac"] == 1.0 and row["median_cm"] is not None
    assert row["change_cm_interval"] == [0.0, 0.0]  # the first alpha against itself


def test_kept_points_depth_split_matches_the_depth_images(params, frames):
    # At alpha 0 every patch is kept: the kept true points' depth is the depth image's value
    # at the confidence's pixel, and cm per m is the 3D error over it, pooled over frames.
    config = _config()
    (row,) = diagnose.kept_point_curve(params, frames, config, [0.0], progress=False)
    depths, errors_cm = [], []
    for index in range(len(frames)):
        frame = frames[index]
        coords, conf = model.apply(params, frame.image[None])
        coords, conf = np.asarray(coords[0]), np.asarray(conf[0])
        grid_h, grid_w = conf.shape[:2]
        chosen = conf.argmax(axis=-1)
        rows = np.arange(grid_h)[:, None] * 8 + chosen // 8
        cols = np.arange(grid_w)[None, :] * 8 + chosen % 8
        z = frame.depth[rows, cols].astype(np.float64)
        pixels = np.stack([cols + 0.5, rows + 0.5, np.ones_like(z)], axis=-1)
        in_camera = (pixels @ np.linalg.inv(frame.K).T) * z[..., None]
        world = in_camera @ frame.cam_to_world[:3, :3].T + frame.cam_to_world[:3, 3]
        valid = z > 0
        depths.append(z[valid])
        errors_cm.append(100.0 * np.linalg.norm(coords - world, axis=-1)[valid])
    depths, errors_cm = np.concatenate(depths), np.concatenate(errors_cm)
    np.testing.assert_allclose(row["median_depth_m"], np.median(depths), rtol=1e-5)
    np.testing.assert_allclose(row["median_cm"], np.median(errors_cm), rtol=1e-4)
    np.testing.assert_allclose(row["median_cm_per_m"], np.median(errors_cm / depths), rtol=1e-4)
    assert row["change_cm_per_m_interval"] == [0.0, 0.0]
    assert "cm per m" in diagnose.format_kept_points("tiny", [row])
    # With two alphas the change from the alpha before is the change from the first: the same
    # bootstrap draws give the same interval; the first row has no alpha before it.
    first, second = diagnose.kept_point_curve(params, frames, config, [0.0, 0.5], progress=False)
    assert first["step_change_cm_interval"] is None
    assert second["step_change_cm_interval"] == second["change_cm_interval"]
    assert second["kept_frac"] < 1.0


def test_median_change_interval_is_a_paired_frame_bootstrap():
    rng = np.random.default_rng(0)
    frames = [rng.normal(5.0, 1.0, size=50) for _ in range(20)]
    lower = [v - 0.5 for v in frames]  # every frame's values 0.5 lower
    noisy = [np.append(v[:25], np.nan) for v in frames]  # half the values of each, NaN ignored
    rows = diagnose.median_change_interval([frames, lower, noisy], draws=200)
    np.testing.assert_allclose(rows[0], [0.0, 0.0])
    np.testing.assert_allclose(rows[1], [-0.5, -0.5], atol=1e-9)  # paired: no spread at all
    low, high = rows[2]
    assert low < 0.0 < high and high - low < 0.5  # a subsample of the same values
    # By hand for one draw: NumPy's own resample and medians.
    (one,) = np.random.default_rng(3).integers(0, 20, size=(1, 20))
    expected = np.median(np.concatenate([noisy[f][:-1] for f in one])) - np.median(
        np.concatenate([frames[f] for f in one])
    )
    single = diagnose.median_change_interval([frames, noisy], draws=1, seed=3)[1]
    np.testing.assert_allclose(single, [expected, expected])
    # A row some draw leaves empty has no interval.
    empty = [np.array([])] * 19 + [np.array([1.0])]
    assert diagnose.median_change_interval([frames, empty], draws=50)[1] is None


def test_diagnosis_matches_numpy_and_true_points_give_the_true_pose(params, frames):
    # A threshold that splits the random net's patches, so the inlier share is a real count.
    config = _config(inlier_threshold_px=100.0)
    result = diagnose.diagnose_frames(params, frames, config, alpha=0.0, progress=False)
    assert len(result["frames"]) == len(frames)
    frame, record = frames[0], result["frames"][0]
    coords, conf = (np.asarray(x[0], np.float64) for x in model.apply(params, frame.image[None]))
    # Independent reprojection of every patch's point to its 64 pixel centres (GT pose).
    w2c = np.linalg.inv(frame.cam_to_world)
    cam = coords.reshape(-1, 3) @ w2c[:3, :3].T + w2c[:3, 3]
    # Points behind the camera are projected at the clamped depth, as geometry.project does.
    uv = (cam[:, :2] / np.maximum(cam[:, 2:], 1e-6)) @ frame.K[:2, :2].T + frame.K[:2, 2]
    grid_w = coords.shape[1]
    patch = np.arange(len(uv))
    k = np.arange(64)
    centres = np.stack(
        [
            8 * (patch[:, None] % grid_w) + k % 8 + 0.5,
            8 * (patch[:, None] // grid_w) + k // 8 + 0.5,
        ],
        axis=-1,
    )
    errors = np.linalg.norm(uv[:, None] - centres, axis=-1)
    chosen = errors[patch, conf.reshape(len(uv), 64).argmax(-1)]
    assert record["kept"] == len(uv)  # alpha 0 keeps every patch
    np.testing.assert_allclose(record["nearest_px"], np.median(errors.min(-1)), rtol=1e-3)
    np.testing.assert_allclose(record["keypoint_px"], np.median(chosen), rtol=1e-3)
    threshold = config.pnp.inlier_threshold_px
    assert 0 < np.mean(chosen < threshold) < 1  # a share that a wrong count would miss
    assert record["inlier_frac"] == pytest.approx(np.mean(chosen < threshold), abs=1e-9)
    for record in result["frames"]:
        assert record["keypoint_px"] >= record["nearest_px"]
        assert 0 <= record["ransac_inliers"] <= record["kept"]
        # The true points (rendered depth, 1 mm noise) at any pixels give the true pose.
        t_cm, r_deg = record["true_points"]
        assert t_cm < 1.0 and r_deg < 0.5
        assert record["coord_error_cm"] > 0
    summary = result["summary"]
    for way in diagnose.WAYS:
        t_cm = [r[way][0] for r in result["frames"]]
        assert summary[way]["median_translation_cm"] == pytest.approx(np.median(t_cm))
    shares = [r["inlier_frac"] for r in result["frames"]]
    assert summary["inlier_frac"] == pytest.approx(np.median(shares))
    sgl_cm = [r["sgl"][0] for r in result["frames"]]
    assert summary["inlier_frac_spearman"] == pytest.approx(
        metrics.rank_correlation(shares, sgl_cm)
    )
    assert "residual correlation" in diagnose.format_diagnosis("tiny", "test", result)
    with pytest.raises(ValueError, match="every"):
        diagnose.diagnose_frames(params, frames, config, every=0)


def test_neighbour_residual_correlation_against_a_direct_sum():
    rng = np.random.default_rng(0)
    residuals = rng.normal(size=(12, 15, 2))
    inliers = rng.random((12, 15)) < 0.7
    correlation = diagnose.neighbour_residual_correlation
    # Independent computation: each right and lower neighbour pair, one at a time.
    mean = residuals[inliers].mean(axis=0)
    dot = first = second = 0.0
    for i, j in np.ndindex(12, 15):
        for k, m in ((i, j + 1), (i + 1, j)):
            if k < 12 and m < 15 and inliers[i, j] and inliers[k, m]:
                a, b = residuals[i, j] - mean, residuals[k, m] - mean
                dot, first, second = dot + a @ b, first + a @ a, second + b @ b
    independent = correlation(residuals, inliers)
    assert independent == pytest.approx(dot / math.sqrt(first * second))
    assert abs(independent) < 0.15  # independent errors hardly correlate
    # Errors that regions share correlate; a shift of the whole image is taken out.
    rows, cols = np.mgrid[0:12, 0:15]
    smooth = np.stack([np.sin(cols / 4.0), np.cos(rows / 4.0)], axis=-1)
    assert correlation(smooth, inliers) > 0.8
    assert correlation(smooth + [3.0, -2.0], inliers) == pytest.approx(correlation(smooth, inliers))
    checkerboard = np.where(((rows + cols) % 2 == 0)[..., None], 1.0, -1.0) * [1.0, 0.0]
    assert correlation(checkerboard, np.ones((12, 15), bool)) == pytest.approx(-1.0)
    assert math.isnan(correlation(residuals, np.zeros((12, 15), bool)))


def test_pixel_choice_matches_numpy(params, frames):
    # Every patch counts (the random net's points land anywhere), one frame.
    config = Config(data=TINY_DATA, loss=LossConfig(metric_inlier_px=1e9))
    result = diagnose.pixel_choice(params, frames, config, every=len(frames), progress=False)
    frame = frames[0]
    coords, conf = (np.asarray(x[0], np.float64) for x in model.apply(params, frame.image[None]))
    w2c = np.linalg.inv(frame.cam_to_world)
    cam = coords.reshape(-1, 3) @ w2c[:3, :3].T + w2c[:3, 3]
    uv = (cam[:, :2] / np.maximum(cam[:, 2:], 1e-6)) @ frame.K[:2, :2].T + frame.K[:2, 2]
    grid_w, n = coords.shape[1], len(uv)
    corner = np.stack([8 * (np.arange(n) % grid_w), 8 * (np.arange(n) // grid_w)], -1)
    inside = np.stack([np.arange(64) % 8, np.arange(64) // 8], -1) + 0.5  # pixel centres
    conf = conf.reshape(n, 64)
    best = conf.argmax(-1)
    soft = np.exp((conf - conf.max(-1, keepdims=True)) / 0.1)
    soft = corner + (soft / soft.sum(-1, keepdims=True)) @ inside
    to_pixels = np.linalg.norm(uv[:, None] - (corner[:, None] + inside), axis=-1)
    expected = {
        "argmax": to_pixels[np.arange(n), best],
        "centre_pixel": np.linalg.norm(uv - (corner + [4.5, 4.5]), axis=-1),
        "patch_centre": np.linalg.norm(uv - (corner + 4.0), axis=-1),
        "soft_argmax_0.1": np.linalg.norm(uv - soft, axis=-1),
        "nearest": to_pixels.min(-1),
    }
    for key, values in expected.items():
        np.testing.assert_allclose(result[key], np.median(values), rtol=1e-3, err_msg=key)
    assert result["argmax_is_centre_pixel"] == pytest.approx(np.mean(best == 36))
    assert result["nearest"] <= result["argmax"]


# ---- bin/eval end to end -------------------------------------------------------------------


def _bin_eval():
    from sgl_jax.cli.eval import main

    return main


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, params):
    directory = tmp_path_factory.mktemp("run")
    checkpoint.save_params(directory / "params", params)
    save_json(dataclasses.replace(_config(), model=params.config), directory / "config.json")
    return directory


def test_bin_eval_end_to_end(workdir, data_root, tmp_path, capsys):
    main = _bin_eval()
    out = tmp_path / "tiny.json"
    figure_dir = tmp_path / "figures"
    args = ["--scene", "tiny", "--workdir", str(workdir), "--data-root", str(data_root)]
    args += ["--json", str(out), "--batch", str(BATCH), "--quiet"]
    assert main(args + ["--alpha-sweep", "0.7:0.9:0.1", "--figures", str(figure_dir)]) == 0
    sweep = json.loads(out.read_text())
    assert [r["alpha"] for r in sweep["results"]] == pytest.approx([0.7, 0.8, 0.9])
    for result in sweep["results"]:
        assert set(result["summary"]) == SUMMARY_KEYS
        assert len(result["frames"]) == TINY.test_frames
    # The kept points' curve beside the sweep, as diagnose computes it (JSON and printout).
    kept = sweep["kept_points"]
    assert [r["alpha"] for r in kept] == pytest.approx([0.7, 0.8, 0.9])
    assert kept[0]["change_px_interval"] == [0.0, 0.0]
    assert [r["kept_frac"] for r in kept] == sorted((r["kept_frac"] for r in kept), reverse=True)
    printed = capsys.readouterr().out
    assert (
        "| alpha | kept % |" in printed and f"| 0.8 | {100 * kept[1]['kept_frac']:.1f} |" in printed
    )
    pngs = sorted(p.name for p in figure_dir.glob("*.png"))
    assert "tiny_alpha_sweep.png" in pngs and "tiny_trajectory.png" in pngs
    assert "tiny_errors.png" in pngs and sum("saliency" in p for p in pngs) == 3
    assert all((figure_dir / p).stat().st_size > 5_000 for p in pngs)
    table = (tmp_path / "table.md").read_text()
    assert table.count("| tiny |") == 3  # one row per alpha
    assert "| tiny |" in printed

    assert main(args + ["--alpha", "0.8", "--diagnose", "--diagnose-every", "2"]) == 0
    printed = capsys.readouterr().out
    assert "perfect confidence" in printed and "distance to the nearest training view" in printed
    diagnosis = json.loads((tmp_path / "tiny_diagnosis_test.json").read_text())
    assert diagnosis["alpha"] == 0.8 and len(diagnosis["frames"]) == 3  # frames 0, 2, 4
    single = json.loads(out.read_text())
    assert set(single["summary"]) == SUMMARY_KEYS and single["alpha"] == 0.8
    by_distance = single["by_view_distance"]
    assert by_distance["alpha"] == 0.8 and len(by_distance["bins"]) == 5
    assert sum(row["frames"] for row in by_distance["bins"]) == TINY.test_frames
    lows = [row["distance_cm"][0] for row in by_distance["bins"]]
    assert lows == sorted(lows)
    merged = tmp_path / "merged.md"
    assert main(["--merge", str(out), "--table", str(merged)]) == 0
    assert merged.read_text().count("| tiny |") == 1
    # Several scenes are rows of one table; each pairs with the --workdir at its position.
    pair = ["--scene", "tiny", "--workdir", str(workdir)]
    rows = tmp_path / "rows.md"
    more = ["--data-root", str(data_root), "--batch", str(BATCH), "--table", str(rows), "--quiet"]
    assert main(pair + pair + more) == 0
    assert rows.read_text().count("| tiny |") == 2
    assert (workdir / "eval" / "tiny.json").is_file()


def test_bin_eval_checkpoint_config_mismatch(workdir, data_root, tmp_path, capsys):
    main = _bin_eval()
    bad = tmp_path / "bad_run"
    shutil.copytree(workdir, bad)
    args = ["--scene", "tiny", "--workdir", str(bad), "--data-root", str(data_root), "--quiet"]
    save_json(Config(model=ModelConfig(width=0.25)), bad / "config.json")
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "does not match" in err and "config.json" in err and "width" in err
    # An architecture file that does not fit the saved tree: orbax cannot restore it.
    (bad / "config.json").unlink()
    model_file = bad / "params" / checkpoint.MODEL_CONFIG_FILE
    model_file.write_text(model_file.read_text().replace('"width": 0.125', '"width": 0.25'))
    assert main(args) == 2
    assert "does not match its architecture" in capsys.readouterr().err
    assert main(["--scene", "tiny", "--workdir", str(tmp_path / "nothing"), "--quiet"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_bin_eval_bad_frame_and_missing_test_split(workdir, data_root, tmp_path, capsys):
    scene = tmp_path / "data" / "broken"
    synthetic.make_scene(scene, TINY, seed=1, workers=1, progress=False)
    colour = scene / "seq-02" / "frame-000003.color.png"
    colour.write_bytes(colour.read_bytes()[:200])  # truncated PNG
    main = _bin_eval()
    args = ["--scene", "broken", "--workdir", str(workdir), "--data-root", str(tmp_path / "data")]
    args += ["--json", str(tmp_path / "b.json"), "--batch", str(BATCH), "--quiet"]
    # The bad frame is a failure of that frame: counted, named, the run goes on.
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "1 bad test frame(s) counted as failures" in err and "frame-000003.color.png" in err
    result = json.loads((tmp_path / "b.json").read_text())
    assert result["summary"]["frames"] == TINY.test_frames and result["skipped"] == []
    bad = [r for r in result["frames"] if "error" in r]
    assert [r["name"] for r in bad] == ["seq-02/frame-000003"]
    assert "truncated PNG" in bad[0]["error"]
    assert bad[0]["success"] is False and bad[0]["translation_error_cm"] is None  # inf in JSON
    assert [r["index"] for r in result["frames"]] == list(range(TINY.test_frames))
    others = [r["success"] for r in result["frames"] if "error" not in r]
    assert result["summary"]["failures"] == 1 + others.count(False)
    # --skip-bad-frames leaves it out of the statistics instead.
    assert main(args + ["--skip-bad-frames"]) == 0
    result = json.loads((tmp_path / "b.json").read_text())
    assert [s["name"] for s in result["skipped"]] == ["seq-02/frame-000003"]
    assert result["summary"]["frames"] == TINY.test_frames - 1
    assert "1 bad test frame(s) left out" in capsys.readouterr().err

    (scene / "TestSplit.txt").write_text("")
    assert main(args) != 0
    assert "TestSplit.txt" in capsys.readouterr().err


def test_load_run_reads_the_training_checkpoint_layout(params, tmp_path):
    # <workdir>/checkpoints/<step>/{params, config}: the config item holds the run's Config as
    # JSON beside orbax's own files, which must be skipped.
    step = tmp_path / "checkpoints" / "7"
    checkpoint.save_params(step / "params", params)
    (step / "config").mkdir()
    (step / "config" / "commit_success.txt").write_text("done")
    run = dataclasses.replace(_config(), model=params.config, pnp=PnPConfig(iterations=123))
    save_json(run, step / "config" / "metadata")
    loaded, config = evaluate.load_run(tmp_path, ["selection.alpha=0.9"])
    assert config.pnp.iterations == 123 and config.selection.alpha == 0.9
    assert config.model == params.config
    np.testing.assert_allclose(loaded.scene_center, params.scene_center)
    save_json(Config(model=ModelConfig(width=0.5)), step / "config" / "metadata")
    with pytest.raises(evaluate.EvaluationError, match="width"):
        evaluate.load_run(tmp_path)
