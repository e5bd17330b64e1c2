"""Datasets: 7-Scenes, Cambridge Landmarks and the synthetic scene, targets and pipeline."""

from sgl_jax.data.augment import augment_frame, output_size
from sgl_jax.data.check import check_scene
from sgl_jax.data.pipeline import BatchIterator, batch_indices, frame_example, make_batch
from sgl_jax.data.records import DataError, Frame, FrameList, Scene, drop_bad_frames
from sgl_jax.data.scene import data_root, detect_layout, find_scene, open_scene
from sgl_jax.data.synthetic import make_scene
from sgl_jax.data.targets import (
    batch_targets,
    mean_scene_coordinate,
    patch_targets,
    scene_coordinates,
    sparse_depth,
)

__all__ = [
    "BatchIterator",
    "DataError",
    "Frame",
    "FrameList",
    "Scene",
    "augment_frame",
    "batch_indices",
    "batch_targets",
    "check_scene",
    "data_root",
    "detect_layout",
    "drop_bad_frames",
    "find_scene",
    "frame_example",
    "make_batch",
    "make_scene",
    "mean_scene_coordinate",
    "open_scene",
    "output_size",
    "patch_targets",
    "scene_coordinates",
    "sparse_depth",
]
