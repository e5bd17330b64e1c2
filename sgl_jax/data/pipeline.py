"""Training batches: fixed-shape NumPy dicts, a pure function of (seed, step), prefetched.

``make_batch(frames, config, batch_size, seed, step)`` builds batch ``step``; the order is an
epoch-wise permutation drawn from (seed, epoch) and each slot's augmentation from
(seed, step, slot), so a run resumed at step s sees exactly what an unbroken run sees.
``BatchIterator`` runs ``make_batch`` for consecutive steps in a background thread (frames of
a batch are decoded by ``config.loader_threads`` threads; OpenCV and NumPy release the GIL);
that thread is :func:`prefetch`, the package's one prefetcher.

Batch keys: image [B, H, W, 3] uint8, K [B, 3, 3] float32, cam_to_world [B, 4, 4] float32,
depth [B, H, W] float32 (0 = no target), has_depth [B] bool, index [B] int32. The scene
coordinate targets are that depth back-projected (``targets.batch_targets``, inside the jitted
steps). Frames without dense depth (Cambridge) get their SfM points splatted into ``depth`` as
sparse targets (has_depth False); frames with neither have no valid target.

``network_frame(frame, config)`` is a frame as the network sees it without augmentation (the
training size); evaluation and the diagnosis take test frames through it.
"""

from __future__ import annotations

import dataclasses
import itertools
import queue
import threading
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import numpy as np

from sgl_jax.config import DataConfig
from sgl_jax.data.augment import augment_frame, cutout, output_size, warp_pixels
from sgl_jax.data.records import LOG, DataError, Frame, FrameList
from sgl_jax.data.targets import sparse_depth

_ORDER_STREAM, _AUGMENT_STREAM = 0, 1  # independent RNG streams per seed
T = TypeVar("T")


def batch_indices(
    num_frames: int, batch_size: int, seed: int, step: int, shuffle: bool = True
) -> np.ndarray:
    """Frame indices [B] int of batch ``step``: a fresh permutation of all frames per epoch."""
    if num_frames <= 0:
        raise ValueError("the split has no frames")
    positions = step * batch_size + np.arange(batch_size)
    if not shuffle:
        return positions % num_frames
    epochs, offsets = np.divmod(positions, num_frames)
    out = np.empty(batch_size, dtype=np.int64)
    for epoch in np.unique(epochs):
        order = np.random.default_rng([seed, _ORDER_STREAM, int(epoch)]).permutation(num_frames)
        out[epochs == epoch] = order[offsets[epochs == epoch]]
    return out


def _load(frames: FrameList, index: int, skip: bool) -> tuple[int, Frame]:
    """Frame ``index``, or with ``skip`` the next loadable one (logged)."""
    for attempt in range(len(frames)):
        candidate = (index + attempt) % len(frames)
        try:
            return candidate, frames[candidate]
        except DataError as error:
            if not skip:
                raise
            LOG.warning("skipping bad frame %s: %s", frames.names[candidate], error)
    raise DataError(frames.names[index], "no frame of the split could be loaded")


class CachedFrames:
    """A view of a :class:`FrameList` that keeps decoded frames in memory.

    Decoding a 7-Scenes frame (JPEG/PNG, depth re-registration) costs more than a CPU training
    step of the small nets, and training visits every frame many times, so frames are loaded
    once and kept while they fit in ``max_bytes`` (later ones are loaded on every access).
    Everything else (``names``, ``cam_to_world``, ``K(i)``, ``image_size``, ...) is the
    wrapped list's. Thread-safe: the prefetch threads share it.
    """

    def __init__(self, frames: FrameList, max_bytes: int) -> None:
        self._frames, self._max_bytes = frames, max_bytes
        self._cache: dict[int, Frame] = {}
        self._bytes = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._frames)

    def __getattr__(self, name: str):
        return getattr(self._frames, name)

    def __getitem__(self, index: int) -> Frame:
        if -len(self) <= index < len(self):
            index = int(index) % len(self)  # -1 and len - 1 are one cache entry
        with self._lock:
            frame = self._cache.get(index)
        if frame is not None:
            return frame
        frame = self._frames[index]
        size = sum(
            a.nbytes
            for a in (frame.image, frame.depth, frame.sparse_pixels, frame.sparse_points)
            if a is not None
        )
        with self._lock:
            if index not in self._cache and self._bytes + size <= self._max_bytes:
                self._cache[index] = frame
                self._bytes += size
        return frame


def _camera_change(
    frame: Frame, config: DataConfig, rng: np.random.Generator | None, patch_size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(image, depth [0 where none], K, cam_to_world) of ``frame`` at the training size, with
    ``rng``'s augmentation (``rng=None``: the plain resize + centre crop)."""
    depth = frame.depth if frame.depth is not None else np.zeros(frame.image.shape[:2], np.float32)
    return augment_frame(
        frame.image,
        depth,
        frame.K,
        frame.cam_to_world,
        output_size(config, patch_size),
        config,
        rng,
    )


def frame_example(
    frame: Frame,
    config: DataConfig,
    rng: np.random.Generator | None,
    patch_size: int = 8,
) -> dict[str, np.ndarray]:
    """One example (the batch keys without the batch axis, no index) of a frame; its scene
    coordinate targets are ``patch_targets(depth, K, cam_to_world)``.

    ``rng=None``: no augmentation, only the resize/crop to the configured size; with an rng
    and ``config.crop_width`` set, the example is a random training crop of that size.
    """
    image, depth, K, pose = _camera_change(frame, config, rng, patch_size)
    if frame.depth is None and frame.sparse_points is not None and len(frame.sparse_points):
        # SfM observations are moved with the camera change and splatted afterwards: a nearest
        # warp of their splatted depth map would drop most of them whenever it shrinks.
        pixels = warp_pixels(frame.sparse_pixels, frame.K, frame.cam_to_world, K, pose)
        depth = sparse_depth(pixels, frame.sparse_points, pose, image.shape[1::-1])
    if rng is not None:
        image, depth = cutout(image, depth, rng, config)
    return dict(
        image=image,
        K=K.astype(np.float32),
        cam_to_world=pose.astype(np.float32),
        depth=depth.astype(np.float32),
        has_depth=np.bool_(frame.depth is not None),
    )


def network_frame(frame: Frame, config: DataConfig, patch_size: int = 8) -> Frame:
    """``frame`` as the network sees it without augmentation: image ``[H, W, 3]``, depth and
    K brought to the training size ``output_size(config)`` by the resize + centre crop of
    :func:`frame_example` with ``rng=None`` (so a 640x480 7-Scenes frame meets a 320x240 net
    at the scale it was trained at); SfM pixels move with it (those left outside are dropped).
    A frame already at that size comes back unchanged (the same object). Evaluation and the
    diagnosis see every test frame through this, as training sees its frames."""
    size = output_size(config, patch_size)
    if (frame.image.shape[1], frame.image.shape[0]) == size:
        return frame
    image, depth, K, pose = _camera_change(frame, config, None, patch_size)
    pixels, points = frame.sparse_pixels, frame.sparse_points
    if pixels is not None and points is not None:
        pixels = warp_pixels(pixels, frame.K, frame.cam_to_world, K, pose)
        inside = np.all((pixels >= 0) & (pixels < np.asarray(size, np.float32)), axis=1)
        pixels, points = pixels[inside], points[inside]
    return dataclasses.replace(
        frame,
        image=image,
        K=K,
        cam_to_world=pose,
        depth=depth if frame.depth is not None else None,
        sparse_pixels=pixels,
        sparse_points=points,
    )


def make_batch(
    frames: FrameList,
    config: DataConfig,
    batch_size: int,
    seed: int,
    step: int,
    *,
    augment: bool | None = None,
    shuffle: bool = True,
    pool: ThreadPoolExecutor | None = None,
) -> dict[str, np.ndarray]:
    """Batch ``step`` (see module doc); ``augment`` defaults to ``config.augment``."""
    augment = config.augment if augment is None else augment
    indices = batch_indices(len(frames), batch_size, seed, step, shuffle)

    def example(slot: int) -> dict[str, np.ndarray]:
        index, frame = _load(frames, int(indices[slot]), config.skip_bad_frames)
        rng = np.random.default_rng([seed, _AUGMENT_STREAM, step, slot]) if augment else None
        return dict(frame_example(frame, config, rng), index=np.int32(index))

    slots = range(batch_size)
    examples = list(pool.map(example, slots)) if pool is not None else [example(s) for s in slots]
    return {key: np.stack([e[key] for e in examples]) for key in examples[0]}


_DONE = object()


def prefetch(iterator: Iterable[T], depth: int) -> Iterator[T]:
    """``iterator``'s items, produced by a background thread up to ``depth`` items ahead.

    The one prefetcher of the package: stage-1 batches (:class:`BatchIterator`), stage-2
    bundle batches (:mod:`sgl_jax.train`) and test batches (:mod:`sgl_jax.evaluate`). An
    error raised while producing an item is re-raised by the ``next`` that would have returned
    it; closing the generator (``close()``, or leaving a ``for`` loop over it) stops the
    thread after the item it is producing.
    """
    items: queue.Queue = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()

    def put(item: Any) -> None:
        while not stop.is_set():
            try:
                items.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def work() -> None:
        try:
            for item in iterator:
                put(item)
                if stop.is_set():
                    return
            put(_DONE)
        except BaseException as error:  # noqa: BLE001 - handed to the consumer thread
            put(error)

    def consume() -> Iterator[T]:
        try:
            while True:
                item = items.get()
                if item is _DONE:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            thread.join(timeout=10)

    thread = threading.Thread(target=work, name="sgl-prefetch", daemon=True)
    thread.start()  # now, not at the first ``next``: the first item is made meanwhile
    return consume()


class BatchIterator(Iterator[dict[str, np.ndarray]]):
    """Yields ``make_batch(..., step)`` for step = start_step, start_step + 1, ... forever.

    :func:`prefetch` keeps up to ``config.prefetch`` batches ready; errors raised while
    building a batch are re-raised by ``next``. ``step`` is the step of the next batch.
    Use as a context manager or call ``close()``.
    """

    def __init__(
        self,
        frames: FrameList,
        config: DataConfig,
        batch_size: int,
        seed: int = 0,
        start_step: int = 0,
        *,
        augment: bool | None = None,
        shuffle: bool = True,
    ) -> None:
        self.step = start_step
        self._pool = ThreadPoolExecutor(max_workers=max(1, config.loader_threads))
        options = dict(augment=augment, shuffle=shuffle, pool=self._pool)
        # make_batch is looked up per batch (benchmarks.loop times it by replacing it).
        batches = (
            make_batch(frames, config, batch_size, seed, step, **options)
            for step in itertools.count(start_step)
        )
        self._batches = prefetch(batches, config.prefetch)

    def __next__(self) -> dict[str, np.ndarray]:
        batch = next(self._batches)
        self.step += 1
        return batch

    def close(self) -> None:
        self._batches.close()
        self._pool.shutdown(wait=False, cancel_futures=True)

    def __enter__(self) -> BatchIterator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
