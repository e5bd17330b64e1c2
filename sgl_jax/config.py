"""Configuration: frozen dataclasses holding every tunable number of the paper and the code.

Each area of the library has its own section (``ModelConfig``, ``SelectionConfig``, ...);
``Config`` composes them. Presets per dataset live in the repository's ``configs/`` folder
(``configs/seven_scenes.py``, ``configs/cambridge.py``, ``configs/synthetic.py``), each
exposing ``get_config(preset: str) -> Config``; it is installed as the package
``sgl_jax_configs`` and :func:`load_preset` imports it. Command lines override fields with dotted
``key=value`` pairs (``model.width=0.25``, ``loss.beta=50``) through :func:`override`.

Names follow the paper where the paper names the quantity: ``alpha`` (the confidence ratio of
the dynamic threshold), ``beta`` and ``gamma`` (the weights in L_all), ``patch_size`` (8).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
from pathlib import Path
from typing import Any

# The network downsamples by three stride-2 convolutions, so one output cell is one 8x8 patch.
PAPER_PATCH_SIZE = 8


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The SGL network (paper Table 'Instantiation of the Receptive Branch and ...')."""

    width: float = 1.0  # channel multiplier; 1.0 is the paper-size net
    spatial_block: str = "conv"  # "conv" (S 1x1 convs) or "transformer"
    spatial_layers: int = 4  # S in the paper's ablation: 2, 4 (default) or 6
    transformer_heads: int = 8
    transformer_layers: int = 1
    transformer_mlp_ratio: float = 2.0
    patch_size: int = PAPER_PATCH_SIZE
    dtype: str = "float32"  # compute dtype: "float32" or "bfloat16"; params stay float32
    input_mean: float = 0.45  # images are scaled to [0, 1], then (x - mean) / std
    input_std: float = 0.25
    brelu_leak: float = 0.01  # BReLU-1 gradient slope outside [0, 1) (forward still clips)
    conf_init_bias: float = 0.5  # bias of the last refinement conv: initial Conf ~ 0.5
    coord_init_scale: float = 0.01  # final coord conv starts at this x LeCun std
    # False (the paper): one point per patch, Coord [h, w, 3]. True: the coordinate head
    # predicts a point for each of the patch's 64 pixels and Coord is the one at Fine_uv, so
    # the 2D-3D pair agrees by construction (docs/DESIGN.md, "Pixel points").
    pixel_points: bool = False
    # How many of the six 3x3 convs at 1/8 resolution (R2's two, R3's three, the coordinate
    # output, in network order) keep their 3x3 kernel; the later ones become 1x1. The
    # coordinate's receptive field is 17 + 16 * context_3x3 px: 113 px at 6 (the paper), which
    # is a fifth of a 640x480 frame's width but 70 % of a 160x120 one's (docs/DESIGN.md).
    context_3x3: int = 6
    # Channel multiplier of the receptive branch's layers at 1/8 resolution (R1's last conv,
    # R2, R3, the spatial block) and of the fusion; None keeps ``width``. These layers see
    # 1/64 of the pixels, so widening them costs far less than widening the whole net.
    head_width: float | None = None
    # Dropout rate on the 1/8-resolution feature map the fusion reads (the receptive and the
    # structure branch concatenated), in stage-1 steps only (stage 2's loss must see the points
    # its host RANSAC saw); 0 (the paper) turns it off.
    feature_dropout: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.context_3x3 <= 6:
            raise ValueError(f"context_3x3 must be in 0..6, got {self.context_3x3}")
        if self.patch_size != PAPER_PATCH_SIZE:
            raise ValueError(
                f"patch_size={self.patch_size}: the network's three stride-2 convolutions fix "
                f"the patch at {PAPER_PATCH_SIZE}x{PAPER_PATCH_SIZE}"
            )
        if self.spatial_block not in ("conv", "transformer"):
            raise ValueError(
                f"spatial_block must be 'conv' or 'transformer', got {self.spatial_block!r}"
            )
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {self.dtype!r}")
        if self.width <= 0:
            raise ValueError(f"width must be positive, got {self.width}")
        if self.head_width is not None and self.head_width <= 0:
            raise ValueError(f"head_width must be positive or None, got {self.head_width}")
        if not 0 <= self.feature_dropout < 1:
            raise ValueError(f"feature_dropout must be in [0, 1), got {self.feature_dropout}")


@dataclasses.dataclass(frozen=True)
class SelectionConfig:
    """Keypoint refinement and the dynamic threshold (paper Eqs. B_uv, Thresh, Fine_uv)."""

    alpha: float = 0.8  # Thresh = alpha * max(c) + (1 - alpha) * min(c); paper: 0.70 to 0.95
    # Test-time grid views (not in the paper; keypoints.grid_views): (dx, dy) pixel shifts of
    # the patch grid, each view's patches pooled into the one PnP of the image. The paper's
    # single view is ((0, 0),).
    view_shifts: tuple = ((0, 0),)


@dataclasses.dataclass(frozen=True)
class PnPConfig:
    """Host-side OpenCV PnP + RANSAC."""

    inlier_threshold_px: float = 10.0
    iterations: int = 1000
    confidence: float = 0.999
    refine: bool = True  # cv2.solvePnPRefineLM on the RANSAC inliers
    # Then LM again on the correspondences within each fraction x inlier_threshold_px of the
    # refined pose, in turn: a robust fit annealed towards the well-fitting points (the
    # points' errors are correlated and heavy-tailed, so 5-10 px residuals pull a plain
    # least-squares fit). Synthetic scene: 11.9 -> 6.8 cm on the same net (docs/ACCURACY.md).
    refine_shrink: tuple = (0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2)
    min_points: int = 6
    ransac_method: str = "p3p"  # minimal solver in RANSAC: p3p, ap3p, sqpnp or epnp


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Training losses (paper Section 'Bundle Adjustment Training')."""

    beta: float = 100.0  # weight of L_trans in L_all
    gamma: float = 0.25  # weight of L_BA in L_all
    # Width of the confidence target exp(-(r_k / sigma)^2); 2 px (not 4) made the argmax follow
    # the point: pixel gap 1.77 vs 2.68 px on the synthetic scene (docs/ACCURACY.md).
    sigma_px: float = 2.0
    confidence_weight: float = 1.0
    # > 0: on frames with depth the confidence target also carries exp(-(d / this)^2), d (m)
    # the point's distance to its 3D target, so that c_uv rates the point in 3D as well as
    # where it lands (issue 11 point 4; docs/DESIGN.md "Confidence target with the point's 3D
    # error"; off in every preset: it cost pose on redkitchen-dev). 0: the paper's
    # reading, the reprojection residual alone.
    confidence_sigma_m: float = 0.0
    coord_clamp_m: float = 1.0  # robust clamp of the coordinate loss
    # Which pixel of its patch a point is trained to stand for: "nearest" (the nearest valid
    # target, anywhere in the patch), "centre" (channel 36, DSAC*'s patch-centre target) or
    # "confidence" (the confidence's stop-gradient argmax, Fine_uv). docs/DESIGN.md.
    coord_target: str = "confidence"
    # Soft-min temperature (m) over the patch's targets ("nearest" only); 0 = the hard nearest.
    coord_softmin_m: float = 0.0
    repro_clamp_px: float = 50.0  # DSAC*-style bound on reprojection errors
    min_depth_m: float = 0.1
    max_depth_m: float = 1000.0
    target_depth_m: float = 10.0  # depth of the fallback point for invalid predictions
    pose_refine_steps: int = 5  # Gauss-Newton steps of the differentiable pose
    repro_soft_clamp_px: float = 10.0  # valid reprojection errors above this grow as sqrt
    confidence_eps: float = 1e-4  # BCE clips Conf to [eps, 1 - eps]
    use_depth: bool = True  # False: reprojection loss even for frames that have depth
    # Frames with depth add this x their reprojection loss (px) to the coordinate loss (m), so
    # the points are also fitted in the image-space units PnP scores (0: the 3D loss alone).
    depth_repro_weight: float = 0.0
    # DSAC*'s hand-over towards the reprojection loss, as a ramp: a number makes that weight
    # go linearly from depth_repro_weight to this between the two fractions of stage 1 in
    # depth_repro_ramp (losses.depth_repro_weight_at); None keeps it constant.
    depth_repro_weight_late: float | None = None
    depth_repro_ramp: tuple = (0.5, 0.75)
    metric_inlier_px: float = 10.0  # logged fraction of patches reprojecting within this
    pose_huber_px: float = 3.0  # Huber threshold of the differentiable pose refinement
    pose_damping: float = 1e-4  # LM damping lambda * diag(H) of the pose refinement
    ba_consistency_weight: float = 1.0  # weight (per metre) of the track-consistency term
    # Depth-free frames with SfM points (issue 16, losses.sparse_coordinate_terms): patches
    # holding a point learn its position, the others the reprojection loss.
    sparse_targets: bool = False
    # Weight (per metre) of a point's distance against the px terms. 100 puts 1 cm on the scale
    # of 1 px at indoor depths and CPU resolutions (1 px = 1.5 cm at 2 m, 160x120): at 5000
    # steps it gave 14.9 cm against 1.0's failure to pull the points in (docs/ACCURACY.md).
    sparse_weight: float = 100.0
    sparse_switch_m: float = 0.0  # > 0: DSAC*'s rule, reprojection once within this of it

    def __post_init__(self) -> None:
        if self.confidence_sigma_m < 0:
            raise ValueError(
                f"confidence_sigma_m must be >= 0 (0: off), got {self.confidence_sigma_m}"
            )
        start, end = self.depth_repro_ramp
        if not 0.0 <= start <= end <= 1.0:
            raise ValueError(f"depth_repro_ramp must be 0 <= start <= end <= 1, got {start, end}")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Dataset loading, training targets and augmentation."""

    image_height: int = 480
    image_width: int = 640
    aug_scale_min: float = 2.0 / 3.0
    aug_scale_max: float = 3.0 / 2.0
    aug_rotation_deg: float = 30.0
    aug_tilt_deg: float = 0.0  # pan and tilt of the camera, up to +- this each (a homography)
    aug_brightness: float = 0.1
    aug_contrast: float = 0.1
    aug_saturation: float = 0.1
    # Cutout (not in the paper; augment.cutout): the probability that an augmented training
    # example gets one rectangle, each side a uniform fraction in aug_cutout_size of the
    # example's, filled with its mean colour and with no depth there (on frames with depth, no
    # coordinate target), so that a patch learns its point from the part of its context it
    # still sees (a new viewpoint hides and reveals parts of it).
    aug_cutout: float = 0.0
    aug_cutout_size: tuple = (0.25, 0.5)
    # Training crops (ACE's many-views-per-step diversity): > 0 makes each augmented training
    # example a random crop of this size (px, whole patches) of the frame as scaled to
    # image_width x image_height, so that batch_size counts crops; 0 trains on whole frames.
    crop_width: int = 0
    crop_height: int = 0
    # Novel views (data.novel_views): > 0 adds that many renders of each training frame with
    # depth to stage 1's frames, each from its camera moved by up to novel_view_shift_m (a
    # uniform draw in the ball), the parallax that the image warps above cannot make.
    # novel_view_share is the renders' share of stage 1's examples: each real frame appears
    # novel_views * (1 - share) / share times per epoch, which must be a whole number.
    novel_views: int = 0
    novel_view_shift_m: float = 0.2
    novel_view_share: float = 0.5
    prefetch: int = 2
    skip_bad_frames: bool = False
    cambridge_short_side: int = 480  # Cambridge images are rescaled to this short side (px)
    # 7-Scenes depth-to-colour calibration (data.seven_scenes.CALIBRATIONS): "none" (the cameras
    # share centre and orientation, the dataset's poses), "baseline" or "liris" (the colour
    # camera where the Kinect calibration puts it; poses moved onto the colour sensor).
    seven_scenes_calibration: str = "none"
    augment: bool = True  # training batches get random scale/rotation/colour jitter
    loader_threads: int = 2  # frames decoded in parallel by the prefetch thread
    frame_cache_mb: int = 4096  # decoded training frames kept in memory (pipeline.CachedFrames)

    def __post_init__(self) -> None:
        # (pairs are checked where used, augment.crop_size: overrides set one field at a time)
        if min(self.crop_width, self.crop_height) < 0:
            raise ValueError(f"crop size must be >= 0, got {self.crop_width}x{self.crop_height}")
        if self.novel_views < 0 or self.novel_view_shift_m < 0:
            raise ValueError(
                f"novel_views and novel_view_shift_m must be >= 0, got {self.novel_views} and "
                f"{self.novel_view_shift_m}"
            )
        if not 0.0 < self.novel_view_share < 1.0:
            raise ValueError(f"novel_view_share must be in (0, 1), got {self.novel_view_share}")
        low, high = self.aug_cutout_size
        if not 0.0 <= self.aug_cutout <= 1.0 or not 0.0 < low <= high <= 1.0:
            raise ValueError(
                "aug_cutout must be in [0, 1] and aug_cutout_size (low, high) with "
                f"0 < low <= high <= 1, got {self.aug_cutout} and {self.aug_cutout_size}"
            )


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Both training stages and checkpointing."""

    batch_size: int = 4
    stage1_steps: int = 100_000
    stage2_steps: int = 10_000
    learning_rate: float = 3e-4
    stage2_learning_rate: float = 1e-5
    warmup_steps: int = 500
    bundle_size: int = 4  # k co-visible images per training image
    # Bundles a stage-2 step (each of 1 + bundle_size whole frames); its own number because
    # batch_size counts stage-1 crops when data.crop_width is set.
    stage2_batch_size: int = 4
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3
    log_every: int = 50
    seed: int = 0
    weight_decay: float = 0.0  # AdamW decoupled weight decay
    final_lr_fraction: float = 0.05  # cosine decay ends at this fraction of the peak rate
    ema_decay: float = 0.0  # > 0: each stage ends on this exponential moving average of its params
    stage2_warmup_steps: int = 20
    grad_clip_norm: float = 10.0  # global-norm gradient clipping
    stage2_regularizer_weight: float = 1.0  # weight of the stage-1 loss inside stage 2
    stage2_pnp: str = "callback"  # stage-2 RANSAC: "callback" (inside the step) or "host"
    eval_every: int = 0  # evaluate the test split every N steps into metrics.jsonl (0: never)
    eval_frames: int = 0  # test frames of those evaluations (a fixed, evenly spaced subset; 0: all)


@dataclasses.dataclass(frozen=True)
class BundleConfig:
    """BA-trainer bundles: co-visibility retrieval, SIFT matches, match tables (bundles.py)."""

    covis_grid_x: int = 16  # pixels sampled per image row for the frustum overlap
    covis_grid_y: int = 12  # pixels sampled per image column
    min_overlap: float = 0.1  # symmetric overlap (fraction of samples) a neighbour needs
    depth_tolerance: float = 0.2  # relative depth disagreement that marks a sample occluded
    fallback_depth_m: float = 2.0  # sample depth when no frame of the scene has any depth
    sift_features: int = 0  # cv2.SIFT_create nfeatures; 0 keeps all
    sift_scale: float = 0.75  # SIFT on the frames resized by this (measured, docs/DESIGN.md)
    sift_contrast_threshold: float = 0.01  # OpenCV's 0.04 finds 1/4 the matches (design doc)
    ratio: float = 0.8  # Lowe ratio test: best distance < ratio * second best
    fundamental_threshold_px: float = 1.0  # USAC_MAGSAC epipolar inlier threshold
    fundamental_confidence: float = 0.999
    fundamental_iterations: int = 10_000
    homography_threshold_px: float = 1.5  # USAC_MAGSAC homography inlier threshold
    planar_inlier_ratio: float = 0.8  # H inliers >= this x F inliers: keep H's (COLMAP)
    min_matches: int = 15  # a pair with fewer verified matches keeps none
    workers: int = 0  # threads loading frames and matching pairs; 0: one per CPU core
    max_tracks: int = 1024  # T: rows of a bundle's fixed-shape match table
    snap_to_keypoints: bool = True  # paper's pixel-wise matches: observation at SGL's keypoint


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Batch evaluation."""

    batch_size: int = 4
    prefetch: int = 2
    thresholds: tuple = ((5.0, 5.0), (2.0, 2.0), (10.0, 10.0))  # (cm, deg) accuracy bins
    saliency_frames: int = 3  # test frames drawn as confidence saliency maps by --figures
    pnp_workers: int = 4  # host threads solving PnP + RANSAC for the images of a batch


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """The classical side-by-side (``bin/eval --baseline sift``, :mod:`sgl_jax.baseline`).

    SIFT detection and pairwise matching use the ``bundle`` section's settings, except the
    detection scale: the baseline's figures were measured at full resolution.
    """

    train_every: int = 5  # every Nth training frame goes into the SIFT map
    sift_scale: float = 1.0  # replaces bundle.sift_scale (0.75, a speed choice of the bundles)
    matching: str = "all"  # "all": every map descriptor at once; "retrieval": top-k frames
    retrieval_k: int = 5  # map frames a test frame is matched to ("retrieval")
    thumbnail_width: int = 32  # global descriptor: grey thumbnail this wide, normalised
    sparse_radius_px: float = 2.0  # without depth: a keypoint takes an SfM point this close
    pnp: PnPConfig = PnPConfig()


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything a run needs; one preset per dataset in ``configs/``."""

    dataset: str = "7scenes"  # "7scenes", "cambridge" or "synthetic"
    model: ModelConfig = ModelConfig()
    selection: SelectionConfig = SelectionConfig()
    pnp: PnPConfig = PnPConfig()
    loss: LossConfig = LossConfig()
    data: DataConfig = DataConfig()
    train: TrainConfig = TrainConfig()
    bundle: BundleConfig = BundleConfig()
    eval: EvalConfig = EvalConfig()
    baseline: BaselineConfig = BaselineConfig()


def _parse_value(text: str, current: Any) -> Any:
    if isinstance(current, bool):
        lowered = text.lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected a boolean, got {text!r}")
    if isinstance(current, int):
        return int(text)
    if isinstance(current, float):
        return float(text)
    if isinstance(current, tuple):
        # numbers, comma separated ("" is the empty tuple); a tuple of tuples takes its inner
        # tuples colon separated ("0:0,4:4")
        items = [item for item in text.split(",") if item.strip()]
        if any(isinstance(item, tuple) for item in current):
            if not all(":" in item for item in items):
                raise ValueError(f"a nested tuple takes items like 5:5 (a:b,c:d), got {text!r}")
            return tuple(tuple(float(x) for x in item.split(":")) for item in items)
        return tuple(float(item) for item in items)
    return text


def _parse_optional(text: str, current: Any, annotation: str) -> Any:
    """:func:`_parse_value`, where a field annotated ``float | None`` (or ``int | None``)
    also takes "none", and parses as its number type while it holds None."""
    optional = annotation.replace(" ", "").endswith("|None")
    if optional and text.lower() == "none":
        return None
    if optional and current is None:
        number = {"float": float, "int": int}.get(annotation.split("|")[0].strip())
        return number(text) if number else text
    return _parse_value(text, current)


def override(config: Any, assignments: list[str] | tuple[str, ...]) -> Any:
    """Returns ``config`` with dotted ``key=value`` assignments applied.

    ``override(cfg, ["model.width=0.25", "loss.beta=50"])``. Values are parsed by the type of
    the field they replace; an unknown key raises ``KeyError`` naming the valid ones.
    """
    for assignment in assignments:
        if "=" not in assignment:
            raise ValueError(f"override {assignment!r} is not of the form key=value")
        key, text = assignment.split("=", 1)
        config = _set_path(config, key.strip().split("."), text.strip(), key)
    return config


def _set_path(node: Any, path: list[str], text: str, full_key: str) -> Any:
    names = [f.name for f in dataclasses.fields(node)]
    if path[0] not in names:
        raise KeyError(f"unknown config key {full_key!r}; {type(node).__name__} has {names}")
    current = getattr(node, path[0])
    if len(path) == 1:
        if dataclasses.is_dataclass(current):
            raise KeyError(f"{full_key!r} is a section; set one of its fields")
        annotation = str(next(f.type for f in dataclasses.fields(node) if f.name == path[0]))
        value = _parse_optional(text, current, annotation)
    else:
        if not dataclasses.is_dataclass(current):
            raise KeyError(f"{full_key!r}: {path[0]!r} is not a section")
        value = _set_path(current, path[1:], text, full_key)
    return dataclasses.replace(node, **{path[0]: value})


def to_dict(config: Any) -> dict:
    """A JSON-ready nested dict of a config dataclass."""
    return dataclasses.asdict(config)


def from_dict(cls: type, data: dict) -> Any:
    """Rebuilds a (nested) config dataclass of type ``cls`` from :func:`to_dict` output."""
    kwargs = {}
    for field in dataclasses.fields(cls):
        if field.name not in data:
            continue
        value = data[field.name]
        default = getattr(cls(), field.name)
        if dataclasses.is_dataclass(default):
            value = from_dict(type(default), value)
        elif isinstance(default, tuple):
            value = _as_tuples(value)  # JSON has only lists; frozen configs hold tuples
        kwargs[field.name] = value
    return cls(**kwargs)


def _as_tuples(value: Any) -> Any:
    return tuple(_as_tuples(v) for v in value) if isinstance(value, list) else value


def save_json(config: Any, path: str | Path) -> None:
    Path(path).write_text(json.dumps(to_dict(config), indent=2, sort_keys=True) + "\n")


def load_json(cls: type, path: str | Path) -> Any:
    return from_dict(cls, json.loads(Path(path).read_text()))


# configs/ at the top of the clone is installed as this package (pyproject.toml); presets are
# found by import, so editable installs, `pip install .` and wheels work from any directory.
PRESET_PACKAGE = "sgl_jax_configs"
PRESET_MODULES = {
    "7scenes": "seven_scenes",
    "cambridge": "cambridge",
    "synthetic": "synthetic",
}


def load_preset(dataset: str, preset: str = "paper") -> Config:
    """The config of ``configs/<dataset module>.py`` for ``preset`` ("paper" or "cpu")."""
    if dataset not in PRESET_MODULES:
        raise KeyError(f"no preset for dataset {dataset!r}; known: {sorted(PRESET_MODULES)}")
    name = f"{PRESET_PACKAGE}.{PRESET_MODULES[dataset]}"
    try:
        module = importlib.import_module(name)
    except ModuleNotFoundError as error:
        if error.name not in (PRESET_PACKAGE, name):
            raise  # the preset exists but imports something missing: that error, unchanged
        raise FileNotFoundError(
            f"preset module {name} is not installed ({error}); reinstall the package "
            "(pip install . or pip install -e . from the clone)"
        ) from error
    return module.get_config(preset)
