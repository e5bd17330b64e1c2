"""``bin/import-colmap``'s work: a COLMAP model and its images written as a DSAC*/ACE scene.

Owns :func:`import_colmap`: each frame of :mod:`sgl_jax.data.colmap_scene`'s splits (undistorted,
optionally resized) written with :func:`sgl_jax.data.dsac_layout.write_frame`: its pose, full
3x3 K and ``sparse/`` observations, the image copied unchanged where no resampling was needed.
The CLI is :mod:`sgl_jax.cli.import_colmap`.
"""

from __future__ import annotations

from pathlib import Path

from sgl_jax.data import colmap_scene, dsac_layout
from sgl_jax.data.records import Problems
from sgl_jax.progress import progress_bar


def import_colmap(
    model_dir: str | Path,
    images_dir: str | Path,
    out: str | Path,
    problems: Problems,
    *,
    test_every: int | None = None,
    test_list: str | Path | None = None,
    short_side: int | None = None,
) -> dict[str, list[str]]:
    """Writes a COLMAP model as a DSAC*/ACE-layout scene at ``out``; returns the frame names
    written per split.

    Distorted or resized (``short_side``, as in
    :func:`~sgl_jax.data.colmap_scene.open_colmap`) images are written as PNG; the others are
    copied unchanged. Each frame gets its pose, full 3x3 K and ``sparse/``
    observations. Frame names are the image paths without extension, ``/`` replaced by ``-``.
    """
    out = Path(out)
    splits = colmap_scene.open_splits(
        model_dir, images_dir, problems, test_every, test_list, short_side
    )
    seen: dict[str, str] = {}
    written: dict[str, list[str]] = {}
    for which, split in splits.items():
        for index in progress_bar(range(len(split.names)), desc=f"import {which}", unit="image"):
            name = split.names[index].replace("/", "-")
            if name in seen:
                raise ValueError(
                    f"images {seen[name]!r} and {split.names[index]!r} both map to {name!r}"
                )
            seen[name] = split.names[index]
            frame = split.load(index)
            dsac_layout.write_frame(
                out,
                which,
                name,
                frame.cam_to_world,
                frame.K,
                image=frame.image if split.needs_resampling(index) else None,
                image_file=None if split.needs_resampling(index) else split.paths[index],
                sparse_pixels=frame.sparse_pixels,
                sparse_points=frame.sparse_points,
            )
        written[which] = [name.replace("/", "-") for name in split.names]
    return written
