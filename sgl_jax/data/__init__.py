"""Datasets: 7-Scenes, Cambridge Landmarks and the synthetic scene, targets and pipeline."""

from sgl_jax.data.records import DataError, Frame, FrameList, Scene
from sgl_jax.data.scene import data_root, detect_layout, find_scene, open_scene

__all__ = [
    "DataError",
    "Frame",
    "FrameList",
    "Scene",
    "data_root",
    "detect_layout",
    "find_scene",
    "open_scene",
]
