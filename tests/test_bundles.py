"""Bundles: co-visibility retrieval, verified SIFT matches, the cache, tracks, filter_tracks.

The scene is a textured plane (world z = 0) seen by pinhole cameras; views are rendered with
cv2.warpPerspective, so the plane homographies are the ground truth of every match.
"""

import dataclasses
import os

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgl_jax import bundles, geometry, retrieval, track_filter
from sgl_jax.config import BundleConfig
from sgl_jax.data import Frame

HEIGHT, WIDTH = 240, 320
TEXTURE_PX = 1024
METRES_PER_TEXEL = 0.005
CAMERA_HEIGHT = 2.0
K = geometry.intrinsics(300.0, 310.0, 161.0, 118.5)
# Camera centres (x, y) above the plane and axis-angle rotations: view 1 overlaps view 0
# strongly, view 2 (a pure shift) partly, view 3 not at all.
CENTRES = [(2.0, 2.5), (2.3, 2.6), (3.2, 2.5), (4.6, 4.6)]
ROTATIONS = [(0.0, 0.0, 0.0), (0.06, -0.04, 0.2), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)]


class CountingFrames:
    """A FrameList stand-in: ``.names`` without loading, ``[i]`` counts loads."""

    def __init__(self, frames):
        self.frames = frames
        self.names = [f.name for f in frames]
        self.loads = 0

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        self.loads += 1
        return self.frames[i]


def _texture(seed: int = 0) -> np.ndarray:
    """Multi-scale random texture [512, 512, 3] uint8 with blobs and edges for SIFT."""
    rng = np.random.default_rng(seed)
    img = np.zeros((TEXTURE_PX, TEXTURE_PX), np.float32)
    for size in (2, 8, 32):
        noise = rng.uniform(0, 1, (TEXTURE_PX // size, TEXTURE_PX // size)).astype(np.float32)
        img += cv2.resize(noise, (TEXTURE_PX, TEXTURE_PX), interpolation=cv2.INTER_CUBIC)
    for _ in range(1500):
        centre = tuple(int(v) for v in rng.integers(0, TEXTURE_PX, 2))
        cv2.circle(img, centre, int(rng.integers(2, 9)), float(rng.uniform(-1, 4)), -1)
    gray = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return np.stack([gray, gray // 2 + 100, 255 - gray // 4], -1)


def _pose(index: int) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) of a camera at CAMERA_HEIGHT looking down at the plane (+z)."""
    R = np.asarray(geometry.so3_exp(jnp.asarray(ROTATIONS[index], jnp.float32)), np.float64)
    centre = np.array([*CENTRES[index], -CAMERA_HEIGHT])
    return R, -R @ centre


def _plane_homography(index: int) -> np.ndarray:
    """Texture -> image homography in the +0.5 pixel-centre convention of both."""
    R, t = _pose(index)
    return K @ np.column_stack([R[:, 0] * METRES_PER_TEXEL, R[:, 1] * METRES_PER_TEXEL, t])


def _shift(dx: float) -> np.ndarray:
    return np.array([[1.0, 0, dx], [0, 1.0, dx], [0, 0, 1.0]])


def _apply(H: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    p = np.c_[pixels, np.ones(len(pixels))] @ H.T
    return p[:, :2] / p[:, 2:]


def _render(index: int, texture: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image [H, W, 3] uint8 and z-depth [H, W] of view ``index``."""
    # warpPerspective uses OpenCV's integer-centre pixels: conjugate by the 0.5 shift.
    H_cv = _shift(-0.5) @ _plane_homography(index) @ _shift(0.5)
    image = cv2.warpPerspective(texture, H_cv, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR)
    R, t = _pose(index)
    pixels = np.asarray(geometry.pixel_centers(HEIGHT, WIDTH), np.float64).reshape(-1, 2)
    rays = np.c_[pixels, np.ones(len(pixels))] @ np.linalg.inv(K).T  # z = 1 camera rays
    centre = -R.T @ t
    depth = -centre[2] / (rays @ R)[:, 2]  # ray / plane z = 0 intersection, as z-depth
    return image, depth.reshape(HEIGHT, WIDTH).astype(np.float32)


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    texture = _texture()
    out = []
    for i in range(len(CENTRES)):
        image, depth = _render(i, texture)
        R, t = _pose(i)
        c2w = np.asarray(geometry.cam_to_world_matrix(jnp.asarray(R), jnp.asarray(t)), np.float64)
        out.append(Frame(image, K.copy(), c2w, depth, f"seq-00/frame-{i:06d}"))
    return out


def _gt_map(a: int, b: int) -> np.ndarray:
    """Image a -> image b homography (pixel centres at +0.5)."""
    return _plane_homography(b) @ np.linalg.inv(_plane_homography(a))


def test_directed_overlap_matches_analytic_shift(frames):
    config = BundleConfig()
    views = retrieval.view_geometry(frames, config)
    overlap = retrieval.directed_overlap(views, config)
    # Views 0 and 2 differ by a pure shift at constant depth: a sample moves by -f dx / h.
    xs = (np.arange(config.covis_grid_x) + 0.5) * WIDTH / config.covis_grid_x
    shifted = xs - K[0, 0] * (CENTRES[2][0] - CENTRES[0][0]) / CAMERA_HEIGHT
    expected = np.mean((shifted >= 0) & (shifted < WIDTH))
    assert overlap[0, 2] == pytest.approx(expected, abs=1e-6)
    assert overlap[2, 0] == pytest.approx(expected, abs=1e-6)
    assert overlap[0, 0] == pytest.approx(1.0)
    assert overlap[0, 3] == 0.0 and overlap[3, 0] == 0.0
    # Without depth the frame falls back to the scene's median depth (the same plane).
    no_depth = [dataclasses.replace(f, depth=None) if i == 0 else f for i, f in enumerate(frames)]
    views = retrieval.view_geometry(no_depth, config)
    assert views.median_depth[0] == pytest.approx(np.median(views.median_depth[1:]))
    assert retrieval.directed_overlap(views, config)[0, 2] == pytest.approx(expected, abs=1e-6)
    # An occluder 1 m in front of view 2 everywhere hides view 0's samples from it.
    occluded = list(frames)
    occluded[2] = dataclasses.replace(frames[2], depth=np.ones((HEIGHT, WIDTH), np.float32))
    views = retrieval.view_geometry(occluded, config)
    assert retrieval.directed_overlap(views, config)[0, 2] == 0.0


def test_covisibility_ranks_overlapping_views(frames):
    config = BundleConfig(min_overlap=0.1)
    views = retrieval.view_geometry(frames, config)
    retrieve = retrieval.CoVisibilityRetrieval(config)
    scores = retrieve.scores(views)
    np.testing.assert_allclose(scores, scores.T)
    neighbours = retrieve(views, 3)
    assert neighbours.shape == (4, 3) and neighbours.dtype == np.int32
    np.testing.assert_array_equal(neighbours[0], [1, 2, -1])
    np.testing.assert_array_equal(neighbours[3], [-1, -1, -1])
    assert scores[0, 1] > scores[0, 2] > config.min_overlap > scores[0, 3]


def test_top_k_neighbours_against_sort():
    rng = np.random.default_rng(3)
    scores = rng.uniform(0, 1, (7, 7))
    got = retrieval.top_k_neighbours(scores, 4, 0.3)
    for i in range(7):
        candidates = [j for j in np.argsort(-scores[i]) if j != i and scores[i, j] >= 0.3][:4]
        np.testing.assert_array_equal(got[i], candidates + [-1] * (4 - len(candidates)))
    small = retrieval.top_k_neighbours(scores[:3, :3], 4, -np.inf)
    assert small.shape == (3, 4) and np.all(small[:, 2:] == -1)
    assert not np.any(small == np.arange(3)[:, None])


def test_sparse_depth_grid_matches_depth_map(frames):
    frame = frames[1]
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(0, HEIGHT, 4000), rng.integers(0, WIDTH, 4000)
    pixels = np.stack([cols, rows], -1) + 0.5
    R, t = geometry.world_to_cam_from_matrix(frame.cam_to_world)
    cam = np.c_[pixels, np.ones(len(pixels))] @ np.linalg.inv(K).T * frame.depth[rows, cols, None]
    points = (cam - np.asarray(t)) @ np.asarray(R)  # R^T (x - t)
    sparse = retrieval.sparse_depth_grid(
        pixels, points, frame.cam_to_world, (HEIGHT, WIDTH), (6, 8)
    )
    dense = retrieval.depth_map_grid(frame.depth, (6, 8))
    np.testing.assert_allclose(sparse, dense, rtol=0.02)
    # A frame without depth but with SfM points (Cambridge) gets its grid from the points.
    config = BundleConfig(covis_grid_x=8, covis_grid_y=6)
    cambridge = dataclasses.replace(frame, depth=None, sparse_pixels=pixels, sparse_points=points)
    views = retrieval.view_geometry([frames[0], cambridge], config)
    np.testing.assert_allclose(views.depth_grid[1], sparse, rtol=1e-6)
    assert views.median_depth[1] == pytest.approx(np.median(sparse), rel=1e-6)


@pytest.mark.parametrize(
    "shape, grid",
    [((480, 640), (12, 16)), ((48, 64), (6, 8)), ((77, 101), (7, 11)), ((3, 5), (6, 8))],
)
def test_depth_map_grid_equals_per_pixel_medians(shape, grid):
    # The block-wise medians against the per-pixel sort (the retrieval's original
    # computation), with invalid pixels (0, NaN), cells without depth, equal and unequal cells
    # and more cells than pixels.
    rng = np.random.default_rng(shape[0])
    depth = rng.uniform(0.5, 5.0, shape).astype(np.float32)
    depth[rng.random(shape) < 0.4] = 0.0
    depth[rng.random(shape) < 0.05] = np.nan
    depth[: shape[0] // 2, : shape[1] // 3] = 0.0  # whole cells without depth
    got = retrieval.depth_map_grid(depth, grid)
    assert got.dtype == np.float32 and got.shape == grid
    np.testing.assert_array_equal(got, retrieval._depth_map_grid_reference(depth, grid))
    assert (got == 0).any() and (got > 0).any()


def test_matches_agree_with_homography(frames):
    config = BundleConfig()
    features = [bundles.sift_features(frames[i].image, config) for i in (0, 1)]
    pa, pb, ratio = bundles.match_features(features[0], features[1], config)
    assert len(pa) >= 100
    assert np.all(ratio < config.ratio)
    error = np.linalg.norm(_apply(_gt_map(0, 1), pa) - pb, axis=1)
    assert error.max() < 2.0
    assert np.median(error) < 0.5
    # Views that share no texture keep no match.
    far = bundles.match_features(
        features[0], bundles.sift_features(frames[3].image, config), config
    )
    assert len(far[0]) == 0


def test_mutual_nearest_neighbours_equal_brute_force():
    rng = np.random.default_rng(5)
    desc_a = rng.integers(0, 256, (300, 128)).astype(np.uint8)
    # b: noisy copies of some of a's rows (true matches) plus unrelated rows.
    noisy = np.clip(desc_a[:120].astype(int) + rng.integers(-20, 21, (120, 128)), 0, 255)
    desc_b = np.r_[noisy, rng.integers(0, 256, (200, 128))].astype(np.uint8)
    qa, tb, ratio = bundles.mutual_nearest_neighbours(desc_a, desc_b)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    fa, fb = desc_a.astype(np.float32), desc_b.astype(np.float32)
    knn = matcher.knnMatch(fa, fb, k=2)
    backward = np.array([m.trainIdx for m in matcher.match(fb, fa)])
    best = np.array([m[0].trainIdx for m in knn])
    ref_ratio = np.array([m[0].distance / m[1].distance for m in knn], np.float32)
    mutual = np.flatnonzero(backward[best] == np.arange(len(fa)))
    np.testing.assert_array_equal(qa, mutual)
    np.testing.assert_array_equal(tb, best[mutual])
    np.testing.assert_allclose(ratio, ref_ratio[mutual], rtol=1e-6)
    assert set(range(120)) <= set(qa[tb == qa].tolist())  # every planted match is found


def test_mutual_nearest_neighbours_equal_the_two_product_reference():
    # One product and column maxima against two products and arg-maxima, with tied rows and
    # columns (duplicated descriptors: the first index wins, as np.argmax) and float input.
    rng = np.random.default_rng(6)
    desc_a = rng.integers(0, 256, (400, 128)).astype(np.uint8)
    noisy = np.clip(desc_a[:150].astype(int) + rng.integers(-25, 26, (150, 128)), 0, 255)
    desc_b = np.r_[noisy, rng.integers(0, 256, (250, 128))].astype(np.uint8)
    tied_a = np.r_[desc_a, desc_a[:30]]  # rows 400..429 repeat rows 0..29
    tied_b = np.r_[desc_b[:20], desc_b]  # columns 0..19 repeat columns 20..39
    for a, b in [(desc_a, desc_b), (tied_a, desc_b), (desc_a, tied_b), (tied_a, tied_b)]:
        for got, want in zip(
            bundles.mutual_nearest_neighbours(a, b),
            bundles._mutual_nearest_neighbours_reference(a, b),
            strict=True,
        ):
            np.testing.assert_array_equal(got, want)
    qa, _, _ = bundles.mutual_nearest_neighbours(tied_a, desc_b)
    assert not set(range(400, 430)) & set(qa.tolist())  # a tie goes to the first row
    floats = desc_a.astype(np.float32) / 7.0
    got = bundles.mutual_nearest_neighbours(floats, desc_b.astype(np.float32) / 7.0)
    want = bundles._mutual_nearest_neighbours_reference(floats, desc_b.astype(np.float32) / 7.0)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_allclose(got[2], want[2], rtol=1e-5)


def test_sift_scale_reports_pixels_of_the_given_image(frames):
    config = BundleConfig(sift_scale=0.5)
    features = [bundles.sift_features(frames[i].image, config) for i in (0, 1)]
    full = bundles.sift_features(frames[0].image, BundleConfig(sift_scale=1.0))
    assert features[0][1].dtype == np.uint8 and len(features[0][0]) < len(full[0])
    pixels = features[0][0]
    assert pixels[:, 0].max() > WIDTH * 0.8 and pixels[:, 1].max() > HEIGHT * 0.8
    pa, pb, _ = bundles.match_features(features[0], features[1], config)
    assert len(pa) >= 30
    # Keypoints found at half size, mapped back: the true homography of the full images holds.
    error = np.linalg.norm(_apply(_gt_map(0, 1), pa) - pb, axis=1)
    assert np.median(error) < 1.0 and error.max() < 4.0
    with pytest.raises(ValueError, match="sift_scale"):
        bundles.sift_features(frames[0].image, BundleConfig(sift_scale=0.0))


def test_ground_truth_errors_against_homography(frames, tmp_path):
    config = BundleConfig(max_tracks=64)
    table = bundles.build_bundle_table(frames, tmp_path, config, k=2)
    errors = bundles.ground_truth_errors(table, frames)
    assert len(errors["pair"]) == len(table.ratio) == len(errors["transfer"])
    for p, (a, b) in enumerate(table.pairs.tolist()):
        pa, pb, _ = table.pair_matches(a, b)
        rows = errors["pair"] == p
        reference = np.linalg.norm(_apply(_gt_map(a, b), pa) - pb, axis=1)
        # The depth is read at the pixel containing the match (a plane: nearly exact).
        np.testing.assert_allclose(errors["transfer"][rows], reference, atol=0.05)
        # The true point lies on the epipolar line: its distance to the line is shorter.
        assert np.all(errors["epipolar"][rows] <= reference + 0.05)
    # Patch-level errors at half resolution: one match per patch, half the pixels.
    half = bundles.ground_truth_errors(
        table, frames, np.array([0]), (HEIGHT // 2, WIDTH // 2), (0.5, 0.5)
    )
    patches = bundles.downsample_to_patches(
        *table.pair_matches(0, 1), (HEIGHT // 2, WIDTH // 2), (0.5, 0.5)
    )
    assert len(half["pair"]) == len(patches[0]) < np.diff(table.offsets)[0]
    reference = np.linalg.norm(_apply(_gt_map(0, 1), patches[2] / 0.5) - patches[3] / 0.5, axis=1)
    np.testing.assert_allclose(half["transfer"], reference * 0.5, atol=0.05)
    # Without depth in image a there is no transfer error, the epipolar one remains.
    no_depth = [dataclasses.replace(f, depth=None) for f in frames]
    blind = bundles.ground_truth_errors(table, no_depth, np.array([0]))
    assert np.all(np.isnan(blind["transfer"])) and np.all(np.isfinite(blind["epipolar"]))


def test_thread_count_does_not_change_the_table(frames, tmp_path):
    tables = [
        bundles.build_bundle_table(frames, tmp_path / str(w), BundleConfig(workers=w), k=2)
        for w in (1, 3)
    ]
    for field in dataclasses.fields(bundles.BundleTable):
        np.testing.assert_array_equal(
            getattr(tables[0], field.name), getattr(tables[1], field.name)
        )


# Putative matches (x_a, y_a, x_b, y_b) of two synthetic-room frames seeing mostly one wall:
# OpenCV 5.1's USAC_MAGSAC fundamental matrix raises cv2.error ("!model.empty()") on them.
_PLANAR_MATCHES = np.array(
    [
        [13.49, 25.63, 75.46, 26.15],
        [13.77, 76.54, 69.96, 73.0],
        [25.49, 84.52, 78.85, 81.15],
        [28.37, 13.91, 89.37, 15.1],
        [31.69, 57.43, 87.53, 56.62],
        [33.1, 81.57, 86.7, 80.26],
        [34.01, 100.64, 89.6, 99.45],
        [34.52, 74.95, 88.28, 73.83],
        [42.72, 89.04, 97.2, 89.3],
        [45.16, 54.56, 100.76, 55.19],
        [61.81, 20.58, 122.83, 21.44],
        [65.63, 54.84, 122.37, 57.72],
        [67.55, 7.87, 131.04, 7.98],
        [84.31, 40.25, 142.41, 33.58],
        [138.56, 8.97, 30.74, 41.2],
    ]
)


def test_verify_matches_degenerate_and_duplicates():
    config = BundleConfig(min_matches=8)
    pa, pb = _PLANAR_MATCHES[:, :2], _PLANAR_MATCHES[:, 2:]
    # Duplicated rows (SIFT's repeated keypoints) are merged, keeping the better ratio.
    ratio = np.linspace(0.1, 0.5, 15)
    dup_a, dup_b = np.r_[pa, pa[:3]], np.r_[pb, pb[:3]]
    out_a, out_b, out_ratio = bundles.verify_matches(
        dup_a, dup_b, np.r_[ratio, ratio[:3] - 0.05], config
    )
    assert len(np.unique(np.c_[out_a, out_b], axis=0)) == len(out_a) >= 8
    # The homography fallback keeps a consistent plane: a least-squares H fits all kept matches.
    H, _ = cv2.findHomography(out_a.astype(np.float64), out_b.astype(np.float64), 0)
    assert np.abs(_apply(H, out_a) - out_b).max() < config.homography_threshold_px
    assert not np.any(np.all(out_a == pa[-1], axis=1))  # the outlier (last row) is gone
    kept_dup = np.all(out_a[:, None] == pa[None, :3], axis=2)
    np.testing.assert_allclose(out_ratio[kept_dup.any(1)], ratio[:3][kept_dup.any(0)] - 0.05)


def test_downsample_keeps_one_match_per_patch():
    rng = np.random.default_rng(1)
    pa = rng.uniform(-5, 170, (600, 2)).astype(np.float32)
    pb = rng.uniform(0, 165, (600, 2)).astype(np.float32)
    ratio = rng.uniform(0, 1, 600).astype(np.float32)
    image_hw, scale = (80, 96), (0.5, 0.5)
    patch_a, patch_b, qa, qb, r = bundles.downsample_to_patches(pa, pb, ratio, image_hw, scale)
    assert len(np.unique(patch_a)) == len(patch_a) == len(np.unique(patch_b)) > 20
    np.testing.assert_array_equal(patch_a, (qa[:, 1] // 8) * 12 + qa[:, 0] // 8)
    np.testing.assert_array_equal(patch_b, (qb[:, 1] // 8) * 12 + qb[:, 0] // 8)
    assert np.all((qa >= 0) & (qa < (96, 80)) & (qb >= 0) & (qb < (96, 80)))
    # Each kept match is the best-ratio input match of its patch in image a.
    sa, sb = pa * 0.5, pb * 0.5
    inside = np.all((sa >= 0) & (sa < (96, 80)) & (sb >= 0) & (sb < (96, 80)), 1)
    input_patch = (np.floor(sa[:, 1] / 8) * 12 + np.floor(sa[:, 0] / 8)).astype(int)
    for patch, value in zip(patch_a, r, strict=True):
        assert value == ratio[inside & (input_patch == patch)].min()
    empty = bundles.downsample_to_patches(pa[:0], pb[:0], ratio[:0], image_hw, scale)
    assert all(len(x) == 0 for x in empty)


def test_table_cache_tracks_and_reuse(frames, tmp_path):
    config = BundleConfig(max_tracks=256)
    counted = CountingFrames(frames)
    table = bundles.build_bundle_table(counted, tmp_path, config, k=2)
    files = list(tmp_path.glob("bundles-*.npz"))
    assert len(files) == 1 and counted.loads > 0
    np.testing.assert_array_equal(table.neighbours, [[1, 2], [0, 2], [1, 0], [-1, -1]])
    np.testing.assert_array_equal(table.pairs, [[0, 1], [0, 2], [1, 2]])
    mtime = os.stat(files[0]).st_mtime_ns
    # Second call: loaded from disk, no frame touched, the file left as it was.
    fresh = CountingFrames(frames)
    again = bundles.build_bundle_table(fresh, tmp_path, config, k=2)
    assert fresh.loads == 0 and os.stat(files[0]).st_mtime_ns == mtime
    for field in dataclasses.fields(bundles.BundleTable):
        np.testing.assert_array_equal(getattr(again, field.name), getattr(table, field.name))
    # Batch-time settings share the cache; matching settings get their own file.
    bundles.build_bundle_table(
        CountingFrames(frames), tmp_path, dataclasses.replace(config, max_tracks=8), 2
    )
    assert len(list(tmp_path.glob("bundles-*.npz"))) == 1
    bundles.build_bundle_table(
        CountingFrames(frames), tmp_path, dataclasses.replace(config, ratio=0.7), 2
    )
    assert len(list(tmp_path.glob("bundles-*.npz"))) == 2

    # Tracks of bundle 0 at half resolution: matched pixels agree with the homographies.
    image_hw, scale = (HEIGHT // 2, WIDTH // 2), (0.5, 0.5)
    batch = bundles.bundle_batch(np.array([0, 3]), table, image_hw, config, scale)
    assert batch["tracks"].shape == (2, 256, 3) and batch["tracks"].dtype == np.int32
    assert batch["track_pixels"].shape == (2, 256, 3, 2)
    np.testing.assert_array_equal(batch["bundle_index"], [[0, 1, 2], [3, 3, 3]])
    np.testing.assert_array_equal(batch["bundle_valid"], [[True, True, True], [True, False, False]])
    assert not batch["track_mask"][1].any()
    mask, pixels, tracks = batch["track_mask"][0], batch["track_pixels"][0], batch["tracks"][0]
    lengths = mask.sum(1)
    assert (lengths >= 2).sum() > 50 and set(np.unique(lengths)) <= {0, 2, 3}
    assert np.all(np.diff(lengths) <= 0)  # longer tracks first
    assert (lengths == 3).sum() > 10
    stats = bundles.table_stats(table, image_hw, config, scale)
    assert (stats["frames"], stats["pairs"], stats["missing_neighbours"]) == (4, 3, 2)
    assert stats["tracks_per_bundle_max"] >= (lengths >= 2).sum()
    assert 2 <= stats["observations_per_track_mean"] <= 3
    for slot in range(3):
        seen = mask[:, slot]
        cells = np.floor(pixels[seen, slot] / 8).astype(int)
        np.testing.assert_array_equal(tracks[seen, slot], cells[:, 1] * (WIDTH // 16) + cells[:, 0])
        assert len(np.unique(tracks[seen, slot])) == seen.sum()  # a patch in one track only
    # Tracks join patches, so observations linked only through a third image's patch may be
    # up to one patch diagonal (8 * sqrt(2) px here) apart; most are direct matches.
    for a, b in [(0, 1), (0, 2), (1, 2)]:
        both = mask[:, a] & mask[:, b]
        full_a, full_b = pixels[both, a] / 0.5, pixels[both, b] / 0.5
        error = np.linalg.norm(_apply(_gt_map(a, b), full_a) - full_b, axis=1) * 0.5
        assert both.sum() > 10 and np.median(error) < 0.5
        assert error.max() < 8 * np.sqrt(2) + 1


def _hand_table(with_pair_12: bool) -> bundles.BundleTable:
    """Three 16x16 images (2x2 patches); pairs (0, 1), (0, 2) and optionally (1, 2)."""
    matches = {
        (0, 1): [((1, 1), (9, 1), 0.1), ((9, 9), (1, 9), 0.2), ((2, 2), (3, 3), 0.5)],
        (0, 2): [((1.5, 1.5), (1, 1), 0.3), ((9, 1), (9, 9), 0.4)],
        (1, 2): [((9, 1), (9, 9), 0.2)],
    }
    pairs = [(0, 1), (0, 2)] + ([(1, 2)] if with_pair_12 else [])
    rows = [m for pair in pairs for m in matches[pair]]
    neighbours = [[1, 2], [0, 2], [0, 1]] if with_pair_12 else [[1, 2], [0, -1], [0, -1]]
    return bundles.BundleTable(
        names=("a", "b", "c"),
        neighbours=np.array(neighbours, np.int32),
        image_hw=np.full((3, 2), 16),
        pairs=np.array(pairs, np.int32),
        offsets=np.cumsum([0] + [len(matches[pair]) for pair in pairs]),
        pixels_a=np.array([r[0] for r in rows], np.float32),
        pixels_b=np.array([r[1] for r in rows], np.float32),
        ratio=np.array([r[2] for r in rows], np.float32),
    )


def _track_set(out: dict) -> set:
    return {
        tuple((s, int(out["tracks"][t, s])) for s in range(3) if out["track_mask"][t, s])
        for t in range(len(out["tracks"]))
        if out["track_mask"][t].any()
    }


def test_tracks_join_pairs_and_drop_conflicts():
    config = BundleConfig(max_tracks=6)
    out = bundles.bundle_tracks(_hand_table(False), 0, (16, 16), config)
    assert _track_set(out) == {((0, 0), (1, 1), (2, 0)), ((0, 3), (1, 2)), ((0, 1), (2, 3))}
    assert out["track_mask"][0].sum() == 3  # the longest track first
    # Image 0's patch 0 is in two matches: it keeps the pixel of the better ratio (0.1).
    np.testing.assert_allclose(out["track_pixels"][0], [[1, 1], [9, 1], [1, 1]])
    # Pair (1, 2) links the two tracks through two patches of image 0 and of image 2: dropped.
    out = bundles.bundle_tracks(_hand_table(True), 0, (16, 16), config)
    assert _track_set(out) == {((0, 3), (1, 2))}
    # T = 1 keeps the longest track only.
    out = bundles.bundle_tracks(_hand_table(False), 0, (16, 16), BundleConfig(max_tracks=1))
    assert _track_set(out) == {((0, 0), (1, 1), (2, 0))}
    # Bundle of image 1: its only neighbour is 0, so slot 2 is a padded repeat of the query.
    out = bundles.bundle_tracks(_hand_table(False), 1, (16, 16), config)
    np.testing.assert_array_equal(out["bundle_index"], [1, 0, 1])
    np.testing.assert_array_equal(out["bundle_valid"], [True, True, False])
    assert _track_set(out) == {((0, 1), (1, 0)), ((0, 2), (1, 3))}


def _filter_reference(patch, pixels, mask, kp_mask, kp_pixels, snap):
    out_mask = np.zeros_like(mask)
    out_pixels = np.zeros_like(pixels)
    for t in range(patch.shape[0]):
        kept = [s for s in range(patch.shape[1]) if mask[t, s] and kp_mask[s, patch[t, s]]]
        if len(kept) < 2:
            continue
        for s in kept:
            out_mask[t, s] = True
            out_pixels[t, s] = kp_pixels[s, patch[t, s]] if snap else pixels[t, s]
    return out_pixels, out_mask


@pytest.mark.parametrize("snap", [True, False])
def test_filter_tracks_jit_vmap_against_numpy(snap):
    rng = np.random.default_rng(2)
    batch, num_tracks, n, patches = 2, 40, 4, 30
    patch = rng.integers(0, patches, (batch, num_tracks, n)).astype(np.int32)
    pixels = rng.uniform(0, 50, (batch, num_tracks, n, 2)).astype(np.float32)
    mask = rng.uniform(size=(batch, num_tracks, n)) < 0.7
    kp_mask = rng.uniform(size=(batch, n, patches)) < 0.6
    kp_pixels = rng.uniform(0, 50, (batch, n, patches, 2)).astype(np.float32)
    fn = jax.jit(jax.vmap(lambda *a: track_filter.filter_tracks(*a, snap=snap)))
    got_pixels, got_mask = fn(patch, pixels, mask, kp_mask, kp_pixels)
    for b in range(batch):
        ref_pixels, ref_mask = _filter_reference(
            patch[b], pixels[b], mask[b], kp_mask[b], kp_pixels[b], snap
        )
        np.testing.assert_array_equal(np.asarray(got_mask[b]), ref_mask)
        np.testing.assert_allclose(np.asarray(got_pixels[b]), ref_pixels)
    assert 0 < int(got_mask.sum()) < int(mask.sum())


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="multiples of 8"):
        bundles.downsample_to_patches(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(1), (30, 40))
    with pytest.raises(ValueError, match="uint8"):
        bundles.sift_features(np.zeros((8, 8, 3), np.float32), BundleConfig())
    with pytest.raises(ValueError, match="empty"):
        retrieval.view_geometry([], BundleConfig())
