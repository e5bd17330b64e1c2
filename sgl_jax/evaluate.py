"""Batch evaluation of a scene: per-frame pose errors, the paper's summary, the alpha sweep.

Owns the evaluation loop. A background thread loads test frames, brings each to the training
size (``pipeline.network_frame``: the net sees test frames at the scale it was trained at) and
packs them into fixed-size batches (the last one padded with blank images and masked, so the
jitted call compiles once); each batch is one jitted call: the network forward
(``model.apply``), keypoint selection (``keypoints.select_alphas``: every image of the batch
at every alpha at once) and PnP+RANSAC (``pnp.solve_pnp_ransac``: one host callback that
solves every image and alpha of the batch on ``EvalConfig.pnp_workers`` threads). Errors and
summaries come from :mod:`sgl_jax.metrics`.

Public API (``bin/eval`` and the end of ``bin/train`` call these)::

    evaluate_scene(params: SGLParams, scene_or_frames: Scene | FrameList | Sequence[Frame],
                   config: Config | None = None, *, alpha: float | None = None,
                   batch_size: int | None = None, skip_bad_frames: bool = False,
                   name: str | None = None, progress: bool = True) -> dict
        {"scene": str, "alpha": float, "batch_size": int, "summary": {frames,
         median_translation_cm, median_rotation_deg, within_5cm_5deg, within_2cm_2deg,
         within_10cm_10deg, failures, frames_per_second}, "frames": [per-frame dict],
         "skipped": [{"index", "name", "error"}]}
        per-frame dict: name, index, success, translation_error_cm, rotation_error_deg
        (inf on failure), inliers, kept, network_ms, pnp_ms, cam_to_world (predicted [4][4]),
        gt_cam_to_world ([4][4]).

    sweep_alpha(params, scene_or_frames, alphas: Sequence[float], config=None, *,
                batch_size=None, skip_bad_frames=False, name=None, progress=True) -> dict
        {"scene", "alphas": [float], "results": [evaluate_scene-style dict per alpha]}; the
        network runs once per frame, only selection and PnP repeat per alpha.

    frame_record(name, index, gt_cam_to_world, pnp_result, kept, network_ms, pnp_ms) -> dict
    scene_result(name, alpha | None, records, skipped, elapsed, config, batch_size) -> dict
        the per-frame dict and the result dict above, for other localizers (sgl_jax.baseline)

    write_json(result: dict, path) / load_results(path) -> list[dict]   (JSON I/O; non-finite
        numbers are written as null and read back as inf)

    load_run(path, overrides=(), dataset=None) -> (SGLParams, Config)   params + run config
    open_test_frames(name, data_root, config, skip_bad_frames) -> (Scene, FrameList)
    write_figures(result, frames, params, config, directory) -> list[Path]   (matplotlib)
    write_sweep_figure(sweep, directory) -> Path;  parse_sweep("0.5:0.99:0.05") -> [alphas]

Failures are never dropped: a failed PnP is a frame with infinite errors, and so is a frame
that cannot be loaded (its record carries ``"error"``, the file and problem; its predicted
pose is NaN). With ``skip_bad_frames`` such a frame is instead left out of the statistics and
listed under ``"skipped"``. Neither stops the run.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sgl_jax import api, checkpoint, keypoints, metrics, model, pnp
from sgl_jax import config as config_lib
from sgl_jax.config import Config
from sgl_jax.data import check, pipeline
from sgl_jax.model import SGLParams
from sgl_jax.progress import progress_bar


class EvaluationError(RuntimeError):
    """A scene or frame that cannot be evaluated; the message names it and the problem."""


class _Localized(NamedTuple):
    """One batch of :func:`_localize`, every array with leading axes ``[A, B]`` (alphas,
    images) except ``conf``: the poses, each problem's PnP time and the wall time of the host
    call that solved the batch (ms), the kept patches, and the confidence maps [B, h, w, 64]."""

    pose: pnp.PnPResult
    solve_ms: jax.Array
    call_ms: jax.Array
    kept: jax.Array
    pixels: jax.Array
    mask: jax.Array
    conf: jax.Array


def _localize_impl(
    params: SGLParams,
    images: jax.Array,
    K: jax.Array,
    alphas: jax.Array,
    pnp_config: config_lib.PnPConfig,
    workers: int,
    shifts: keypoints.ViewShifts = keypoints.NO_SHIFT,
) -> _Localized:
    """``images [B, H, W, 3]`` uint8, ``K [B, 3, 3]``, ``alphas [A]``: network (on every grid
    view of ``shifts``), selection for every alpha and PnP for every (alpha, image), the last
    in one host callback. ``conf`` is the first view's ``[B, h, w, 64]``."""
    coords, conf = model.apply(params, keypoints.grid_views(images, shifts))
    points = keypoints.view_points(coords, len(shifts))
    kp = keypoints.select_alphas(conf, alphas, shifts)
    conf = keypoints.split_views(conf, len(shifts))[0]
    solve = functools.partial(pnp.solve_pnp_ransac_timed, config=pnp_config, workers=workers)
    per_alpha = jax.vmap(jax.vmap(solve), in_axes=(None, 0, 0, None))
    pose, solve_ms, call_ms = per_alpha(points, kp.pixels, kp.mask, K)
    kept = jnp.sum(kp.mask, axis=-1)
    return _Localized(pose, solve_ms, call_ms, kept, kp.pixels, kp.mask, conf)


# Module-level so the compile cache outlives one call (its size is what the tests check).
_localize = jax.jit(_localize_impl, static_argnames=("pnp_config", "workers", "shifts"))


class _Batch(NamedTuple):
    images: np.ndarray  # [B, H, W, 3] uint8, rows >= count are blank padding
    K: np.ndarray  # [B, 3, 3] float64
    gt: np.ndarray  # [B, 4, 4] float64 camera-to-world
    indices: list[int]  # [count] frame index in the split
    names: list[str]  # [count]
    count: int


def _frames_of(scene_or_frames: Any) -> Sequence:
    if hasattr(scene_or_frames, "split") and callable(scene_or_frames.split):
        try:
            frames = scene_or_frames.split("test")
        except (FileNotFoundError, KeyError, ValueError) as error:
            raise EvaluationError(
                f"scene {getattr(scene_or_frames, 'name', scene_or_frames)!r} has no usable "
                f"test split: {error}"
            ) from error
    else:
        frames = scene_or_frames
    if len(frames) == 0:
        raise EvaluationError(
            f"scene {getattr(scene_or_frames, 'name', '?')!r}: the test split has no frames"
        )
    return frames


def _frame_name(frames: Sequence, index: int) -> str:
    names = getattr(frames, "names", None)
    return str(names[index]) if names is not None else f"frame {index}"


def _batches(
    frames: Sequence,
    batch_size: int,
    data_config: config_lib.DataConfig,
    patch_size: int,
    unusable: list[dict],
) -> Iterator[_Batch]:
    """Fixed-size batches of frames; a frame that cannot be used is appended to ``unusable``.

    Each frame is first brought to the training size (``pipeline.network_frame``: a net
    trained at 320x240 is tested at 320x240, whatever the files hold); images are then cropped
    at the bottom/right to whole patches (``api.crop_to_patches``, K unchanged); every image
    must then have the first good frame's size (one batch, one shape).
    """
    shape = None
    pending: list[tuple[int, Any, np.ndarray]] = []

    def pack(items: list[tuple[int, Any, np.ndarray]]) -> _Batch:
        images = np.zeros((batch_size, *shape), dtype=np.uint8)
        K = np.tile(np.eye(3), (batch_size, 1, 1))
        gt = np.tile(np.eye(4), (batch_size, 1, 1))
        for row, (_, frame, image) in enumerate(items):
            images[row], K[row], gt[row] = image, frame.K, frame.cam_to_world
        return _Batch(
            images, K, gt, [i for i, _, _ in items], [f.name for _, f, _ in items], len(items)
        )

    for index in range(len(frames)):
        try:
            frame = pipeline.network_frame(frames[index], data_config, patch_size)
            image = np.asarray(frame.image)
            if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
                raise ValueError(f"image must be [H, W, 3] uint8, got {image.shape} {image.dtype}")
            image = api.crop_to_patches(image, patch_size)
            if min(image.shape[:2]) == 0:
                raise ValueError(f"image {frame.image.shape[:2]} is smaller than one patch")
            if shape is None:
                shape = image.shape
            elif image.shape != shape:
                raise ValueError(
                    f"image size {frame.image.shape[:2]} differs from the first test image's "
                    f"(cropped to {shape[:2]}); one scene must have one image size"
                )
        except Exception as error:  # noqa: BLE001 - every load failure is reported by name
            unusable.append(
                {"index": index, "name": _frame_name(frames, index), "error": str(error)}
            )
            continue
        pending.append((index, frame, image))
        if len(pending) == batch_size:
            yield pack(pending)
            pending = []
    if pending:
        yield pack(pending)


def _batch_size(batch_size: int | None, config: Config) -> int:
    batch_size = int(batch_size or config.eval.batch_size)
    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    return batch_size


def _run(
    params: SGLParams,
    scene_or_frames: Any,
    alphas: Sequence[float],
    config: Config,
    batch_size: int,
    skip_bad_frames: bool,
    progress: bool,
) -> tuple[list[list[dict]], list[dict], float]:
    """Per-alpha per-frame records, skipped frames and the timed wall-clock seconds."""
    frames = _frames_of(scene_or_frames)
    alpha_array = jnp.asarray(np.asarray(alphas, dtype=np.float32))
    chex.assert_rank(alpha_array, 1)
    records: list[list[dict]] = [[] for _ in alphas]
    unusable: list[dict] = []
    shifts = keypoints.check_shifts(config.selection.view_shifts, params.config.patch_size)
    static = (config.pnp, config.eval.pnp_workers, shifts)
    batches = pipeline.prefetch(
        _batches(frames, batch_size, config.data, params.config.patch_size, unusable),
        config.eval.prefetch,
    )
    bar = progress_bar(total=len(frames), desc="evaluate", unit="frame", disable=not progress)
    start = None
    try:
        for batch in batches:
            args = (params, batch.images, batch.K.astype(np.float32), alpha_array)
            if start is None:
                # Compile outside the timed region: frames/s is the steady-state throughput.
                jax.block_until_ready(_localize(*args, *static))
                start = time.perf_counter()
            t0 = time.perf_counter()
            out = jax.device_get(
                _localize(*args, *static)._replace(pixels=None, mask=None, conf=None)
            )
            batch_ms = 1000.0 * (time.perf_counter() - t0)
            network_ms = max(batch_ms - float(out.call_ms.flat[0]), 0.0) / batch.count
            for a in range(len(alphas)):
                for row in range(batch.count):
                    pose = jax.tree_util.tree_map(lambda x, a=a, row=row: x[a, row], out.pose)
                    records[a].append(
                        frame_record(
                            batch.names[row],
                            batch.indices[row],
                            batch.gt[row],
                            pose,
                            int(out.kept[a, row]),
                            network_ms,
                            float(out.solve_ms[a, row]),
                        )
                    )
            bar.update(batch.count)
    finally:
        batches.close()
        bar.close()
    if start is None:
        raise EvaluationError(f"no test frame of {len(frames)} could be loaded: {unusable[:3]}")
    elapsed = time.perf_counter() - start
    if skip_bad_frames:
        return records, unusable, elapsed
    for per_alpha in records:
        per_alpha.extend(_unusable_record(frames, bad) for bad in unusable)
        per_alpha.sort(key=lambda record: record["index"])
    return records, [], elapsed


def _unusable_record(frames: Sequence, bad: dict) -> dict:
    """The record of a frame that could not be loaded: a failure, with the problem named."""
    poses = getattr(frames, "cam_to_world", None)
    gt = poses[bad["index"]] if poses is not None else np.full((4, 4), np.nan)
    return {
        "name": bad["name"],
        "index": bad["index"],
        "success": False,
        "translation_error_cm": math.inf,
        "rotation_error_deg": math.inf,
        "inliers": 0,
        "kept": 0,
        "network_ms": 0.0,
        "pnp_ms": 0.0,
        "cam_to_world": np.full((4, 4), np.nan).tolist(),
        "gt_cam_to_world": np.asarray(gt, np.float64).tolist(),
        "error": bad["error"],
    }


def print_bad_frames(result: dict, name: str, stream: Any = None) -> None:
    """Names the test frames of an :func:`evaluate_scene` result that could not be loaded
    (counted as failures, or left out with ``skip_bad_frames``) on ``stream`` (stderr)."""
    stream = sys.stderr if stream is None else stream
    failed = [r for r in result["frames"] if "error" in r]
    for what, bad in (("counted as failures", failed), ("left out", result["skipped"])):
        if bad:
            print(f"{name}: {len(bad)} bad test frame(s) {what}:", file=stream)
            for record in bad:
                print(f"  {record['name']}: {record['error']}", file=stream)


def frame_record(
    name: str,
    index: int,
    gt_cam_to_world: np.ndarray,
    result: Any,
    kept: int,
    network_ms: float,
    pnp_ms: float,
) -> dict:
    """The per-frame dict of one localized frame (see the module docstring).

    ``result`` is a :class:`sgl_jax.pnp.PnPResult`; ``gt_cam_to_world`` [4, 4]; a failed or
    non-finite pose gets infinite errors.
    """
    success = bool(result.success)
    cam_to_world = np.asarray(result.cam_to_world, dtype=np.float64)
    gt = np.asarray(gt_cam_to_world, dtype=np.float64)
    if success:
        translation_cm, rotation_deg = metrics.pose_errors(gt, cam_to_world)
        success = math.isfinite(translation_cm) and math.isfinite(rotation_deg)
    if not success:
        translation_cm = rotation_deg = math.inf
    return {
        "name": name,
        "index": int(index),
        "success": success,
        "translation_error_cm": translation_cm,
        "rotation_error_deg": rotation_deg,
        "inliers": int(result.num_inliers),
        "kept": int(kept),
        "network_ms": float(network_ms),
        "pnp_ms": float(pnp_ms),
        "cam_to_world": cam_to_world.tolist(),
        "gt_cam_to_world": gt.tolist(),
    }


def scene_result(
    name: str,
    alpha: float | None,
    records: list[dict],
    skipped: list[dict],
    elapsed: float,
    config: Config,
    batch_size: int,
) -> dict:
    """An :func:`evaluate_scene`-style dict of per-frame records (``alpha`` None: no alpha)."""
    summary = metrics.summarize(
        [r["translation_error_cm"] for r in records],
        [r["rotation_error_deg"] for r in records],
        [r["success"] for r in records],
        elapsed,
        config.eval.thresholds,
    )
    return {
        "scene": name,
        "alpha": None if alpha is None else float(alpha),
        "batch_size": batch_size,
        "summary": summary,
        "frames": records,
        "skipped": skipped,
    }


def _scene_name(scene_or_frames: Any, name: str | None) -> str:
    return name or str(getattr(scene_or_frames, "name", "scene"))


def evaluate_scene(
    params: SGLParams,
    scene_or_frames: Any,
    config: Config | None = None,
    *,
    alpha: float | None = None,
    batch_size: int | None = None,
    skip_bad_frames: bool = False,
    name: str | None = None,
    progress: bool = True,
) -> dict:
    """Localizes every test frame and summarises the errors (see the module docstring).

    scene_or_frames: a ``data.Scene`` (its "test" split is used), a ``FrameList`` or any
    sequence of ``Frame``. ``alpha`` defaults to ``config.selection.alpha``, ``batch_size``
    to ``config.eval.batch_size``.
    """
    config = config or Config()
    alpha = config.selection.alpha if alpha is None else float(alpha)
    batch_size = _batch_size(batch_size, config)
    records, skipped, elapsed = _run(
        params, scene_or_frames, [alpha], config, batch_size, skip_bad_frames, progress
    )
    scene = _scene_name(scene_or_frames, name)
    return scene_result(scene, alpha, records[0], skipped, elapsed, config, batch_size)


def error_by_view_distance(result: dict, train_cam_to_world: np.ndarray, bins: int = 5) -> dict:
    """:func:`metrics.error_by_distance` of ``result``'s frames (an :func:`evaluate_scene`
    dict), each at its camera distance to the nearest training view
    (``data.check.nearest_views``; ``train_cam_to_world`` [N, 4, 4]). Where the error grows
    with that distance, the points extrapolate badly to new camera positions."""
    frames = result["frames"]
    test = np.stack([np.asarray(r["gt_cam_to_world"], np.float64) for r in frames])
    _, distance_m, _ = check.nearest_views(train_cam_to_world, test)
    return metrics.error_by_distance(
        100.0 * distance_m,
        [r["translation_error_cm"] for r in frames],
        [r["rotation_error_deg"] for r in frames],
        bins,
    )


def sweep_alpha(
    params: SGLParams,
    scene_or_frames: Any,
    alphas: Sequence[float],
    config: Config | None = None,
    *,
    batch_size: int | None = None,
    skip_bad_frames: bool = False,
    name: str | None = None,
    progress: bool = True,
) -> dict:
    """:func:`evaluate_scene` for every alpha, with one network forward per frame.

    Each result's ``frames_per_second`` is the sweep's total frames / total time, i.e. the
    throughput of evaluating all alphas together.
    """
    config = config or Config()
    alphas = [float(a) for a in alphas]
    if not alphas:
        raise ValueError("alpha sweep needs at least one alpha")
    batch_size = _batch_size(batch_size, config)
    records, skipped, elapsed = _run(
        params, scene_or_frames, alphas, config, batch_size, skip_bad_frames, progress
    )
    scene = _scene_name(scene_or_frames, name)
    return {
        "scene": scene,
        "alphas": alphas,
        "results": [
            scene_result(scene, a, per_frame, skipped, elapsed, config, batch_size)
            for a, per_frame in zip(alphas, records, strict=True)
        ],
    }


def parse_sweep(text: str) -> list[float]:
    """Alphas of ``"START:STOP:STEP"``, STOP included when on the grid (``0.5:0.99:0.05``)."""
    try:
        start, stop, step = (float(x) for x in text.split(":"))
    except ValueError as error:
        raise ValueError(
            f"--alpha-sweep {text!r} must be START:STOP:STEP, e.g. 0.5:0.99:0.05"
        ) from error
    if step <= 0 or stop < start or not (0.0 <= start and stop <= 1.0):
        raise ValueError(f"--alpha-sweep {text!r}: need 0 <= START <= STOP <= 1 and STEP > 0")
    count = int(math.floor((stop - start) / step + 1e-9)) + 1
    return [round(start + i * step, 10) for i in range(count)]


def _jsonable(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


_INFINITE_WHEN_NULL = (
    "median_translation_cm",
    "median_rotation_deg",
    "translation_error_cm",
    "rotation_error_deg",
)


def _restore(value: Any) -> Any:
    if isinstance(value, dict):
        return {
            k: (math.inf if v is None and k in _INFINITE_WHEN_NULL else _restore(v))
            for k, v in value.items()
        }
    if isinstance(value, list):
        return [_restore(v) for v in value]
    return value


def write_json(result: dict, path: str | Path) -> Path:
    """Writes a result as strict JSON (infinite errors of failed frames become null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(result), indent=1, allow_nan=False) + "\n")
    return path


def load_results(path: str | Path) -> list[dict]:
    """Scene results in a JSON file written by :func:`write_json` (one, a sweep or a list)."""
    path = Path(path)
    try:
        data = _restore(json.loads(path.read_text()))
    except (OSError, json.JSONDecodeError) as error:
        raise EvaluationError(f"cannot read evaluation results {path}: {error}") from error
    items = data.get("scenes", [data]) if isinstance(data, dict) else data
    results = []
    for item in items:
        for result in item.get("results", [item]):  # a sweep holds one result per alpha
            if "summary" not in result or "scene" not in result:
                raise EvaluationError(f"{path} holds no evaluation result (no scene/summary)")
            results.append(result)
    return results


def _run_config_data(params_dir: Path, workdir: Path) -> tuple[dict | None, Path | None]:
    """The run's Config dict and its file: the checkpoint's ``config`` item (orbax writes
    other files beside the JSON there), else ``<workdir>/config.json``; (None, None) if none."""
    saved = checkpoint.saved_run_config(params_dir)
    if saved is not None:
        return saved
    candidate = workdir / checkpoint.RUN_CONFIG_FILE
    if not candidate.is_file():
        return None, None
    try:
        data = json.loads(candidate.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise EvaluationError(f"{candidate} is not a valid run config: {error}") from error
    if not (isinstance(data, dict) and isinstance(data.get("model"), dict)):
        raise EvaluationError(f"{candidate} is not a run config (no 'model' section)")
    return data, candidate


def load_run(
    path: str | Path, overrides: Sequence[str] = (), dataset: str | None = None
) -> tuple[SGLParams, Config]:
    """Params (``sgl_jax.load``) and the Config to evaluate them with.

    ``path`` is a training workdir or a params directory. The Config is the run's own (the
    checkpoint's ``config`` item, or ``<path>/config.json``), else the paper preset of
    ``dataset`` (default 7scenes). A checkpoint whose tree does not fit its architecture, or
    whose architecture differs from the run config's ``model`` section, is an
    :class:`EvaluationError` naming the files; ``overrides`` (``key=value``) apply last.
    """
    path = Path(path)
    if not path.exists():
        raise EvaluationError(f"workdir {path} does not exist")
    try:
        params_dir = checkpoint.find_params_dir(path)
    except FileNotFoundError as error:
        raise EvaluationError(f"no params in {path}: {error}") from error
    try:
        params = api.load(params_dir)
    except Exception as error:  # noqa: BLE001 - orbax raises many types; all mean "unusable"
        raise EvaluationError(
            f"checkpoint {params_dir} does not match its architecture "
            f"({checkpoint.MODEL_CONFIG_FILE} or the run config): {type(error).__name__}: "
            f"{str(error)[:500]}"
        ) from error
    data, source = _run_config_data(params_dir, path)
    if data is None:
        config = config_lib.load_preset(dataset or "7scenes", "paper")
    else:
        config = config_lib.from_dict(Config, data)
        if config.model != params.config:
            differing = [
                f"{f.name}: run config {getattr(config.model, f.name)!r}, "
                f"checkpoint {getattr(params.config, f.name)!r}"
                for f in dataclasses.fields(config.model)
                if getattr(config.model, f.name) != getattr(params.config, f.name)
            ]
            raise EvaluationError(
                f"checkpoint {params_dir} does not match {source}: " + "; ".join(differing)
            )
    config = dataclasses.replace(config, model=params.config)
    return params, config_lib.override(config, list(overrides))


def open_test_frames(
    name: str,
    data_root: str | Path | None,
    config: Config,
    skip_bad_frames: bool,
    poses: tuple[str, Sequence[str | Path]] = ("gt", ()),
) -> tuple[Any, Sequence]:
    """(Scene, its test FrameList); a missing scene or test split is an EvaluationError.

    ``poses``: ``("gt", ())`` keeps the dataset's poses, ``("pgt", files)`` evaluates against
    pseudo ground-truth lists (:func:`sgl_jax.data.pgt.apply_pose_override`).
    """
    from sgl_jax import data
    from sgl_jax.data.pgt import apply_pose_override

    try:
        scene = data.open_scene(
            name, data_root, config=config.data, skip_bad_frames=skip_bad_frames
        )
        scene = apply_pose_override(scene, *poses)
    except (FileNotFoundError, ValueError) as error:  # DataError is a ValueError
        raise EvaluationError(f"cannot open scene {name!r}: {error}") from error
    return scene, _frames_of(scene)


def write_figures(
    result: dict,
    frames: Sequence,
    params: SGLParams | None,
    config: Config,
    directory: str | Path,
) -> list[Path]:
    """Trajectory, error curves and ``config.eval.saliency_frames`` saliency maps as PNGs.

    ``result`` is an :func:`evaluate_scene` output; the saliency maps re-run the network and
    selection on evenly spaced evaluated frames (at the result's alpha) for their confidence
    maps, which the evaluation does not keep. Without ``params`` (a result of the classical
    baseline, which has no confidence) only the trajectory and the error curves are drawn.
    """
    from sgl_jax import figures  # matplotlib is optional; only figures need it

    directory = Path(directory)
    scene, per_frame = result["scene"], result["frames"]
    if not per_frame:
        return []
    method = result.get("method")
    tag = f"{scene} ({method})" if method else f"{scene} (alpha {result['alpha']:.2f})"
    stem = _file_stem(scene) + (f"_{method}" if method else "")
    paths = [
        figures.plot_trajectory(
            np.array([r["gt_cam_to_world"] for r in per_frame]),
            np.array([r["cam_to_world"] for r in per_frame]),
            np.array([r["success"] for r in per_frame]),
            directory / f"{stem}_trajectory.png",
            title=f"{tag}: ground truth (green) vs predicted (blue) camera centres",
            segments=[r["name"].rsplit("/", 1)[0] for r in per_frame],  # one line per sequence
            label=f"{method} baseline" if method else "SGL (ours)",
        ),
        figures.plot_error_curves(
            np.array([r["translation_error_cm"] for r in per_frame]),
            np.array([r["rotation_error_deg"] for r in per_frame]),
            directory / f"{stem}_errors.png",
            title=f"{tag}: per-frame errors",
        ),
    ]
    if params is None:
        return paths
    loaded = [r for r in per_frame if "error" not in r]  # unloadable frames have no image
    count = min(config.eval.saliency_frames, len(loaded))
    picked = [loaded[i] for i in np.linspace(0, len(loaded) - 1, count).round().astype(int)]
    subset = [frames[record["index"]] for record in picked]
    alpha = jnp.asarray([result["alpha"]], jnp.float32)
    # The evaluation's own jitted call at its batch size (PnP of these few frames included).
    for batch in _batches(subset, result["batch_size"], config.data, params.config.patch_size, []):
        out = _localize(
            params,
            batch.images,
            batch.K.astype(np.float32),
            alpha,
            config.pnp,
            config.eval.pnp_workers,
        )
        conf, pixels, mask = jax.device_get((out.conf, out.pixels[0], out.mask[0]))
        for row, position in enumerate(batch.indices):
            record = picked[position]
            paths.append(
                figures.plot_saliency(
                    batch.images[row],
                    conf[row],
                    pixels[row],
                    mask[row],
                    directory / f"{_file_stem(scene)}_saliency_{record['index']:05d}.png",
                    title=f"{tag}: {record['name']}",
                )
            )
    return paths


def write_sweep_figure(sweep: dict, directory: str | Path) -> Path:
    """The alpha-sweep plot (median errors against alpha) of a :func:`sweep_alpha` output,
    with the kept points' panel where the output has ``kept_points`` (``bin/eval``)."""
    from sgl_jax import figures

    summaries = [r["summary"] for r in sweep["results"]]
    return figures.plot_alpha_sweep(
        np.array(sweep["alphas"]),
        np.array([s["median_translation_cm"] for s in summaries]),
        np.array([s["median_rotation_deg"] for s in summaries]),
        Path(directory) / f"{_file_stem(sweep['scene'])}_alpha_sweep.png",
        title=f"{sweep['scene']}: median errors vs confidence ratio alpha",
        kept_points=sweep.get("kept_points"),
    )


def _file_stem(scene: str) -> str:
    """A file-name-safe stem of a scene name or path (its last component)."""
    last = Path(scene.rstrip("/\\")).name
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in last) or "scene"
