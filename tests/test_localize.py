"""bin/localize: the resize/crop and K against OpenCV, batched poses against sgl_jax.predict,
bad input as lines, the three pose formats read back, the trajectory figure."""

import cv2
import jax
import numpy as np
import pytest
from test_evaluate import data_root, frames, params  # noqa: F401 - the tiny scene's fixtures

import sgl_jax
from sgl_jax import checkpoint, geometry, localize
from sgl_jax.cli import localize as localize_cli
from sgl_jax.config import Config, DataConfig, PnPConfig, save_json

predict = jax.jit(sgl_jax.predict, static_argnames=("pnp_config", "view_shifts"))
ALPHA = 0.8


def test_resize_scales_K_like_opencv_samples_pixel_centres():
    # One bright pixel at (x, y) = (13, 6) has its centre at (13.5, 6.5); after a 2x upsample
    # its blob must be centred where K' = diag(2, 2, 1) K puts the same ray.
    image = np.zeros((12, 20, 3), np.uint8)
    image[6, 13] = 255
    K = geometry.intrinsics(30.0, 31.0, 10.0, 6.0)
    big, K2 = localize.prepare_image(image, K, short_side=24)
    assert big.shape == (24, 40, 3)
    weight = big[..., 0].astype(np.float64)
    ys, xs = np.mgrid[: big.shape[0], : big.shape[1]] + 0.5
    centroid = np.array([(xs * weight).sum(), (ys * weight).sum()]) / weight.sum()
    ray = np.linalg.solve(K, [13.5, 6.5, 1.0])
    projected = K2 @ ray
    np.testing.assert_allclose(centroid, projected[:2] / projected[2], atol=1e-6)
    # Then the crop to whole patches: bottom/right, K unchanged.
    cropped, K3 = localize.prepare_image(np.zeros((30, 21, 3), np.uint8), K)
    assert cropped.shape == (24, 16, 3) and np.array_equal(K3, K)
    with pytest.raises(ValueError, match="smaller than one"):
        localize.prepare_image(np.zeros((5, 30, 3), np.uint8), K)


def test_quaternions_of_the_formats_invert_to_the_pose():
    R = cv2.Rodrigues(np.array([0.3, -1.2, 2.9]))[0]
    t = np.array([0.5, -1.0, 2.0])
    result = localize.LocalizeResult(
        "a.png", True, R, t, np.asarray(geometry.cam_to_world_matrix(R, t)), 40, 50, 0.5, ""
    )
    colmap = localize.format_line(result, 0, "colmap").split("#")[0].split()
    q, tc = np.array(colmap[1:5], float), np.array(colmap[5:8], float)
    np.testing.assert_allclose(geometry.quaternion_to_rotation(q), R, atol=1e-6)
    np.testing.assert_allclose(tc, t, atol=1e-6)
    tum = np.array(localize.format_line(result, 7, "tum").split("#")[0].split(), float)
    assert tum[0] == 7
    np.testing.assert_allclose(tum[1:4], -R.T @ t, atol=1e-6)  # the camera centre
    qx, qy, qz, qw = tum[4:]
    np.testing.assert_allclose(
        geometry.quaternion_to_rotation(np.array([qw, qx, qy, qz])), R.T, atol=1e-6
    )


def _network(p):
    calls = []

    def run(images):
        calls.append(images.shape)
        return sgl_jax.model.apply(p, images)

    return run, calls


def test_batched_localization_equals_predict_in_order_with_bad_items(params, frames):  # noqa: F811
    images = [frames[i].image for i in range(len(frames))]
    K = frames.K(0)
    small = images[1][:40, :48]  # another size: a batch of its own
    items = [localize.Item(f"f{i}", image, K) for i, image in enumerate(images)]
    items.insert(2, localize.Item("small", small, K))
    items.insert(4, localize.Item("broken", None, None, "not a readable image"))
    items.append(localize.Item("bad K", images[0], np.eye(3) * [1, 1, 0]))
    network, calls = _network(params)
    results = list(
        localize.localize_items(
            network, items, alpha=ALPHA, pnp_config=PnPConfig(), batch_size=2, progress=False
        )
    )
    assert [r.name for r in results] == [item.name for item in items]
    assert {shape for shape in calls} == {(2, 48, 64, 3), (2, 40, 48, 3)}  # padded batches
    assert not results[4].success and results[4].error == "not a readable image"
    assert not results[-1].success and "last row" in results[-1].error
    solved = 0
    for item, result in zip(items, results, strict=True):
        if item.image is None or item.name == "bad K":
            continue
        want = predict(params, item.image, item.K, alpha=ALPHA, pnp_config=PnPConfig())
        assert result.success == bool(want.success) and result.num_inliers == int(want.num_inliers)
        assert result.kept == int(np.sum(want.mask))
        if result.success:
            solved += 1
            np.testing.assert_allclose(result.R, want.R, atol=1e-4)
            np.testing.assert_allclose(result.t, want.t, atol=1e-4)
            inliers = np.asarray(want.inlier_mask)
            assert result.confidence == pytest.approx(float(want.confidence[inliers].mean()))
    assert solved > 0


def test_batched_localization_with_grid_views_equals_predict(params, frames):  # noqa: F811
    shifts = ((0, 0), (4, 4))
    items = [localize.Item(f"f{i}", frames[i].image, frames.K(0)) for i in range(3)]
    network, calls = _network(params)
    results = list(
        localize.localize_items(
            network, items, alpha=ALPHA, shifts=shifts, batch_size=2, progress=False
        )
    )
    assert set(calls) == {(2 * 2, 48, 64, 3)}  # two views of a padded batch of two
    for item, result in zip(items, results, strict=True):
        want = predict(params, item.image, item.K, alpha=ALPHA, view_shifts=shifts)
        assert result.success == bool(want.success) and result.kept == int(np.sum(want.mask))
        if result.success:
            np.testing.assert_allclose(result.t, want.t, atol=1e-4)


@pytest.fixture()
def image_folder(frames, tmp_path):  # noqa: F811
    """The test frames as PNGs with one K file each, plus a greyscale, a corrupt, a uniform
    image and an image without a K file."""
    folder, calibration = tmp_path / "images", tmp_path / "K"
    folder.mkdir()
    calibration.mkdir()
    for i in range(len(frames)):
        frame = frames[i]
        cv2.imwrite(str(folder / f"a{i}.png"), cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR))
        np.savetxt(calibration / f"a{i}.txt", frame.K)
    bad = {"b_grey": frames[0].image[..., 0], "b_flat": np.full((48, 64, 3), 128, np.uint8)}
    for name, image in bad.items():
        cv2.imwrite(str(folder / f"{name}.png"), image)
        np.savetxt(calibration / f"{name}.txt", frames.K(0))
    (folder / "b_corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    np.savetxt(calibration / "b_corrupt.txt", frames.K(0))
    cv2.imwrite(str(folder / "c_nok.png"), cv2.cvtColor(frames[0].image, cv2.COLOR_RGB2BGR))
    return folder, calibration


def test_bin_localize_formats_failures_and_figure(
    params,  # noqa: F811 - the fixtures imported above
    frames,  # noqa: F811
    data_root,  # noqa: F811
    image_folder,
    tmp_path,
):
    pytest.importorskip("matplotlib")
    folder, calibration = image_folder
    workdir = tmp_path / "tiny"  # named after the scene: its training cameras draw the figure
    checkpoint.save_params(workdir, params)
    # Trained at the frames' size, so bin/localize's default resize leaves them as they are.
    config = Config(model=params.config, data=DataConfig(image_height=48, image_width=64))
    save_json(config, workdir / "config.json")
    common = ["--workdir", str(workdir), "--images", str(folder), "--intrinsics", str(calibration)]
    common += ["--data-root", str(data_root), "--quiet", "--batch", "2"]
    expected = [
        predict(params, frames[i].image, frames[i].K, alpha=ALPHA, pnp_config=PnPConfig())
        for i in range(len(frames))
    ]
    for fmt in localize.FORMATS:
        out = tmp_path / f"poses_{fmt}.txt"
        figure = tmp_path / "traj.png"
        argv = [*common, "--out", str(out), "--format", fmt, "--figure", str(figure)]
        assert localize_cli.main(argv) == 0
        lines = out.read_text().splitlines()
        assert lines[0].startswith("# ") and len(lines) == 1 + len(frames) + 4
        failures = [line for line in lines[1:] if "FAILED" in line]
        assert sorted(line.split()[1].rsplit("/", 1)[1] for line in failures) == sorted(
            ["b_corrupt.png", "b_flat.png", "b_grey.png", "c_nok.png"]
            + [f"a{i}.png" for i, e in enumerate(expected) if not bool(e.success)]
        )
        assert any("greyscale" in line for line in failures)
        assert any("no intrinsics file c_nok.txt" in line for line in failures)
        for i, want in enumerate(expected):
            line = next(line for line in lines if f"/a{i}.png" in line)
            if not bool(want.success):
                continue
            numbers = np.array(line.split("#")[0].split()[1:], float)
            assert f"inliers={int(want.num_inliers)}" in line
            if fmt == "7scenes":
                np.testing.assert_allclose(numbers.reshape(4, 4), want.cam_to_world, atol=1e-4)
            elif fmt == "colmap":
                np.testing.assert_allclose(numbers[4:], want.t, atol=1e-4)
            else:
                np.testing.assert_allclose(numbers[:3], want.cam_to_world[:3, 3], atol=1e-4)
        image = cv2.imread(str(figure))
        assert image is not None and image.std() > 5.0
    # Bad flags are one message and status 2.
    with pytest.raises(SystemExit) as exit_info:
        localize_cli.main(["--workdir", str(workdir)])
    assert exit_info.value.code == 2
    assert localize_cli.main(["--workdir", str(tmp_path / "none"), str(folder)]) == 2
