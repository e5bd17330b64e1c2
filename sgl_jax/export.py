"""The trained network as a portable artifact: ``jax.export`` of the forward pass, and its loader.

Owns the export directory::

    OUT/forward.jax       serialized jax.export.Exported (StableHLO) of
                          forward(weights: list of arrays, scene_center [3], images [b, 8h, 8w, 3]
                          uint8) -> (coords [b, h, w, 3], conf [b, h, w, 64]); b, h, w symbolic
    OUT/weights.npz       the weights (w0000, w0001, ... in the exported tree's leaf order) and
                          scene_center
    OUT/export.json       format version, platforms, the run's Config (model, selection alpha,
                          PnP settings), the scene's intrinsics defaults (K and the image size
                          it belongs to, or null) and where it came from
    OUT/cameras.npy       training cameras, camera-to-world [N, 4, 4] (only when the scene was
                          found), for trajectory figures

:func:`load` returns an :class:`ExportedModel`: ``model(image [H, W, 3] uint8, K [3, 3])`` runs
the exported forward, :func:`sgl_jax.keypoints.select_keypoints` and OpenCV PnP + RANSAC
(:mod:`sgl_jax.localize`) and returns a :class:`~sgl_jax.localize.LocalizeResult` (``.R``,
``.t`` world-to-camera as ``sgl_jax.predict``'s, ``.success``, ``.num_inliers``). Loading
runs no network definition (the forward is the deserialized StableHLO) and imports no training
code (``sgl_jax.train``, ``losses``, ``bundles``, ``data``); tests/test_export.py checks that.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from sgl_jax import config as config_lib
from sgl_jax import keypoints, localize
from sgl_jax.config import Config

FORMAT_VERSION = 1
FORWARD_FILE = "forward.jax"
WEIGHTS_FILE = "weights.npz"
META_FILE = "export.json"
CAMERAS_FILE = "cameras.npy"
# Image height and width are 8 * (symbolic) so the shape checks of the network hold for all.
IMAGE_SPEC = "b, 8*h, 8*w, 3"


class ExportError(RuntimeError):
    """An export directory that cannot be written or read; the message says why."""


def _leaf_key(index: int) -> str:
    return f"w{index:04d}"


def export_params(
    params,
    out: str | Path,
    config: Config,
    *,
    intrinsics: dict | None = None,
    cameras: np.ndarray | None = None,
    platforms: Sequence[str] = ("cpu", "cuda"),
    source: str = "",
) -> Path:
    """Writes the export directory ``out`` (see the module docstring) for ``params``.

    ``intrinsics``: ``{"K": [3, 3], "image_hw": [H, W]}`` defaults or None; ``cameras``:
    training camera-to-world ``[N, 4, 4]`` or None; ``platforms``: lowering targets of
    ``jax.export`` (one artifact runs on each).
    """
    from jax import export as jax_export

    from sgl_jax import model  # the network definition is needed to export, not to load

    out = Path(out)
    leaves, treedef = jax.tree_util.tree_flatten(params.variables)

    def forward(weights, scene_center, images):
        variables = jax.tree_util.tree_unflatten(treedef, weights)
        return model.apply(params.replace(variables=variables, scene_center=scene_center), images)

    images = jax.ShapeDtypeStruct(jax_export.symbolic_shape(IMAGE_SPEC), np.uint8)
    try:
        exported = jax_export.export(jax.jit(forward), platforms=tuple(platforms))(
            [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves],
            jax.ShapeDtypeStruct((3,), np.float32),
            images,
        )
        serialized = exported.serialize()
    except Exception as error:  # noqa: BLE001 - lowering errors come in many types
        raise ExportError(f"jax.export failed for platforms {list(platforms)}: {error}") from error
    out.mkdir(parents=True, exist_ok=True)
    (out / FORWARD_FILE).write_bytes(serialized)
    weights = {_leaf_key(i): np.asarray(x) for i, x in enumerate(leaves)}
    np.savez(out / WEIGHTS_FILE, scene_center=np.asarray(params.scene_center), **weights)
    if cameras is not None:
        np.save(out / CAMERAS_FILE, np.asarray(cameras, np.float64))
    meta = {
        "format": FORMAT_VERSION,
        "platforms": list(platforms),
        "image_spec": IMAGE_SPEC,
        "jax_version": jax.__version__,
        "weights": len(leaves),
        "config": config_lib.to_dict(dataclasses.replace(config, model=params.config)),
        "intrinsics": intrinsics,
        "source": source,
    }
    (out / META_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return out


def export_run(
    workdir: str | Path,
    out: str | Path,
    *,
    scene: str | None = None,
    data_root: str | Path | None = None,
    platforms: Sequence[str] = ("cpu", "cuda"),
) -> tuple[Path, str]:
    """Exports a training workdir's newest params and run config to ``out``.

    The intrinsics defaults and training cameras come from the workdir's scene
    (:func:`sgl_jax.runs.open_run_scene`); when it cannot be opened the export has none and the
    returned note says why. Returns ``(out, note)``.
    """
    from sgl_jax import evaluate, runs

    params, config = evaluate.load_run(workdir)
    intrinsics, cameras, note = None, None, ""
    try:
        frames = runs.open_run_scene(workdir, config, scene, data_root).split("train")
    except (FileNotFoundError, KeyError, ValueError) as error:
        note = f"no intrinsics defaults or training cameras: {error}"
    else:
        width, height = frames.image_size
        intrinsics = {"K": frames.K(0).tolist(), "image_hw": [height, width]}
        cameras = frames.cam_to_world
    path = export_params(
        params,
        out,
        config,
        intrinsics=intrinsics,
        cameras=cameras,
        platforms=platforms,
        source=str(Path(workdir).resolve()),
    )
    return path, note


def is_export_dir(path: str | Path) -> bool:
    """Whether ``path`` holds an export (its ``export.json`` and ``forward.jax``)."""
    path = Path(path)
    return (path / META_FILE).is_file() and (path / FORWARD_FILE).is_file()


class ExportedModel:
    """A loaded export: ``forward(images)`` and ``model(image, K=None, alpha=None)``.

    ``config``: the run's Config; ``intrinsics``: ``{"K", "image_hw"}`` or None;
    ``cameras``: training camera-to-world ``[N, 4, 4]`` or None.
    """

    def __init__(self, directory: str | Path) -> None:
        from jax import export as jax_export

        directory = Path(directory)
        if not is_export_dir(directory):
            raise ExportError(f"{directory} is not an export ({META_FILE} + {FORWARD_FILE})")
        try:
            meta = json.loads((directory / META_FILE).read_text())
            if meta.get("format") != FORMAT_VERSION:
                raise ExportError(f"{directory}: export format {meta.get('format')}, expected 1")
            self._exported = jax_export.deserialize(
                bytearray((directory / FORWARD_FILE).read_bytes())
            )
            with np.load(directory / WEIGHTS_FILE) as weights:
                self._weights = [weights[_leaf_key(i)] for i in range(meta["weights"])]
                self._center = weights["scene_center"]
        except (OSError, KeyError, ValueError) as error:
            raise ExportError(f"{directory}: unreadable export ({error})") from error
        self.directory = directory
        self.config: Config = config_lib.from_dict(Config, meta["config"])
        self.intrinsics: dict | None = meta.get("intrinsics")
        cameras = directory / CAMERAS_FILE
        self.cameras = np.load(cameras) if cameras.is_file() else None

    def forward(self, images: np.ndarray) -> tuple[jax.Array, jax.Array]:
        """``(coords [B, h, w, 3], conf [B, h, w, 64])`` of ``images [B, 8h, 8w, 3]`` uint8."""
        return tuple(self._exported.call(self._weights, self._center, np.asarray(images, np.uint8)))

    def default_K(self, image_size: tuple[int, int]) -> np.ndarray:
        """The scene's K scaled to an image of ``image_size`` (W, H); ``ExportError`` if none."""
        if not self.intrinsics:
            raise ExportError(f"{self.directory} has no intrinsics defaults; pass K")
        hw = self.intrinsics["image_hw"]
        return localize.scale_intrinsics(self.intrinsics["K"], hw, image_size)

    def __call__(
        self, image: np.ndarray, K: np.ndarray | None = None, alpha: float | None = None
    ) -> localize.LocalizeResult:
        """The pose of one ``image [H, W, 3]`` uint8 RGB with intrinsics ``K [3, 3]`` (default:
        the scene's, scaled to the image size); cropped at the bottom/right to whole patches."""
        image = np.asarray(image)
        if K is None:
            K = self.default_K((image.shape[1], image.shape[0]))
        prepared, K = localize.prepare_image(image, K, None, self.config.model.patch_size)
        shifts = self.config.selection.view_shifts
        views = keypoints.grid_views(prepared[None], shifts, self.config.model.patch_size)
        coords, conf = self.forward(np.asarray(views))
        alpha = self.config.selection.alpha if alpha is None else alpha
        pnp_config = self.config.pnp
        return localize.solve_batch(coords, conf, K[None], ["image"], alpha, pnp_config, shifts)[0]


def load(directory: str | Path) -> ExportedModel:
    """The :class:`ExportedModel` in ``directory`` (written by :func:`export_params`)."""
    return ExportedModel(directory)
