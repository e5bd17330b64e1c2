"""The SGL network (paper Table 'Instantiation of the Receptive Branch and Structure Branch').

Owns the Flax Linen module :class:`SGLNet`, the parameter container :class:`SGLParams` (flax
variables + per-scene centre + static :class:`~sgl_jax.config.ModelConfig`), and the two pure
functions everything else calls: :func:`init_params` and :func:`apply`.

Layout is NHWC. Receptive branch: R1 (3x3 convs 32 s1, 64 s2, 128 s2, 256 s2), R2 (3x3 256,
1x1 256, 3x3 256, + R1's output), R3 (3x3 512, 1x1 512, 3x3 512, 3x3 512 without ReLU, + 1x1
projection of R2's output), spatial block (S 1x1 512 convs or a transformer). Structure
branch: confidence block (3x3 convs 32 s1, 64 s2, 128 s2, 256 s2) and refinement block (1x1
128, 1x1 64, BReLU-1) giving Conf ``[h, w, 64]``. Fusion: concat(spatial, confidence block) ->
1x1 512 ReLU -> 1x1 512 ReLU -> 3x3 conv to 3, plus the scene centre -> Coord ``[h, w, 3]``.
``h = H / 8``, ``w = W / 8``. Widths scale by ``ModelConfig.width`` except the 64 confidence
channels and the 3 coordinate channels; the receptive branch's layers at 1/8 resolution and the
fusion scale by ``ModelConfig.head_width`` where it is set. Every ``nn.Conv`` is given
:func:`sgl_jax.conv_ops.conv_general_dilated` (the image layer's forward and the gradients rewritten
to run faster on XLA:CPU, switched by ``SGL_CONV_REWRITES``); that module owns the convolutions
themselves.
"""

from __future__ import annotations

import functools
import math

import chex
import flax
import flax.linen as nn
import jax
import jax.numpy as jnp

from sgl_jax import conv_ops
from sgl_jax.config import ModelConfig

# 1 - BRELU_MARGIN is the largest confidence, so Conf lies in [0, 1) as the paper states.
BRELU_MARGIN = 1e-6
CONF_CHANNELS = 64  # one channel per pixel of an 8x8 patch; never scaled by width
COORD_CHANNELS = 3

_relu_init = nn.initializers.variance_scaling(2.0, "fan_in", "truncated_normal")
_linear_init = nn.initializers.lecun_normal()


def scaled_channels(channels: int, width: float) -> int:
    """``channels * width`` rounded to a multiple of 8, at least 8."""
    return max(8, int(round(channels * width / 8.0)) * 8)


def context_kernel(config: ModelConfig, index: int) -> int:
    """Kernel size (3 or 1) of the ``index``-th (0..5) of the six 3x3 convs at 1/8 resolution:
    the first ``config.context_3x3`` keep 3x3, the rest are 1x1."""
    return 3 if index < config.context_3x3 else 1


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def brelu1(x: jax.Array, leak: float) -> jax.Array:
    """BReLU-1: clip to ``[0, 1 - 1e-6]``; the gradient outside the range is ``leak``, not 0.

    A hard clip kills the gradient of every saturated confidence, and the confidence loss
    (BCE against a target in [0, 1]) could then never pull it back.
    """
    return jnp.clip(x, 0.0, 1.0 - BRELU_MARGIN)


@brelu1.defjvp
def _brelu1_jvp(leak, primals, tangents):
    (x,), (dx,) = primals, tangents
    inside = (x >= 0.0) & (x <= 1.0 - BRELU_MARGIN)
    return brelu1(x, leak), dx * jnp.where(inside, 1.0, leak).astype(dx.dtype)


def sinusoidal_position_encoding(height: int, width: int, dim: int) -> jax.Array:
    """2D sine/cosine encoding ``[height * width, dim]`` (row-major tokens); ``dim % 4 == 0``.

    The first half of the channels encodes the row, the second half the column, each as the
    1D encoding of Vaswani et al.; computed for the actual grid so any input size works.
    """
    if dim % 4:
        raise ValueError(f"position encoding needs dim divisible by 4, got {dim}")
    quarter = dim // 4
    freqs = 1.0 / (10000.0 ** (jnp.arange(quarter, dtype=jnp.float32) / quarter))

    def encode(positions):
        angles = positions[:, None] * freqs[None, :]
        return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)

    rows = encode(jnp.arange(height, dtype=jnp.float32))
    cols = encode(jnp.arange(width, dtype=jnp.float32))
    grid = jnp.concatenate(
        [
            jnp.broadcast_to(rows[:, None, :], (height, width, 2 * quarter)),
            jnp.broadcast_to(cols[None, :, :], (height, width, 2 * quarter)),
        ],
        axis=-1,
    )
    return grid.reshape(height * width, dim)


class _Conv(nn.Module):
    """The table's conv: kernel k, stride s, padding k // 2 (p = 1 for 3x3, 0 for 1x1)."""

    features: int
    kernel: int
    stride: int = 1
    relu: bool = True
    dtype: jnp.dtype = jnp.float32
    kernel_init: nn.initializers.Initializer | None = None
    bias_init: nn.initializers.Initializer = nn.initializers.zeros

    @nn.compact
    def __call__(self, x):
        pad = self.kernel // 2
        init = self.kernel_init or (_relu_init if self.relu else _linear_init)
        x = nn.Conv(
            self.features,
            (self.kernel, self.kernel),
            strides=(self.stride, self.stride),
            padding=((pad, pad), (pad, pad)),
            dtype=self.dtype,
            param_dtype=jnp.float32,
            kernel_init=init,
            bias_init=self.bias_init,
            conv_general_dilated=conv_ops.conv_general_dilated,
        )(x)
        return nn.relu(x) if self.relu else x


class _TransformerLayer(nn.Module):
    """Pre-norm MHSA + MLP, both residual, over ``[B, T, D]`` tokens."""

    heads: int
    mlp_ratio: float
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, tokens):
        dim = tokens.shape[-1]
        y = nn.LayerNorm(dtype=self.dtype, param_dtype=jnp.float32)(tokens)
        y = nn.MultiHeadDotProductAttention(
            num_heads=self.heads, dtype=self.dtype, param_dtype=jnp.float32
        )(y, y)
        tokens = tokens + y
        y = nn.LayerNorm(dtype=self.dtype, param_dtype=jnp.float32)(tokens)
        y = nn.Dense(int(dim * self.mlp_ratio), dtype=self.dtype, param_dtype=jnp.float32)(y)
        y = nn.Dense(dim, dtype=self.dtype, param_dtype=jnp.float32)(nn.gelu(y))
        return tokens + y


class SGLNet(nn.Module):
    """The SGL network; ``__call__(x [B, H, W, 3] normalised, train) -> (offsets [B, h, w, P, 3],
    conf [B, h, w, 64])``, both float32, P = 64 with ``pixel_points`` (one point per pixel of
    the patch) else 1. Offsets are relative to the scene centre. ``train`` turns on
    ``feature_dropout`` (then ``apply`` needs a ``"dropout"`` rng where the rate is > 0)."""

    config: ModelConfig

    @nn.compact
    def __call__(self, x, train: bool = False):
        cfg = self.config
        dtype = jnp.dtype(cfg.dtype)
        c = functools.partial(scaled_channels, width=cfg.width)
        head_width = cfg.width if cfg.head_width is None else cfg.head_width
        h = functools.partial(scaled_channels, width=head_width)
        conv = functools.partial(_Conv, dtype=dtype)
        x = x.astype(dtype)

        # Receptive branch: the stem at width, everything from 1/8 resolution on at head width.
        r = x
        for features, stride in ((32, 1), (64, 2), (128, 2)):
            r = conv(c(features), 3, stride)(r)
        r = conv(h(256), 3, 2)(r)
        r1 = r
        kernel = functools.partial(context_kernel, cfg)
        r = conv(h(256), kernel(0))(r)
        r = conv(h(256), 1)(r)
        r = conv(h(256), kernel(1))(r)
        r2 = r + r1
        r = conv(h(512), kernel(2))(r2)
        r = conv(h(512), 1)(r)
        r = conv(h(512), kernel(3))(r)
        r = conv(h(512), kernel(4), relu=False)(r)
        r = r + conv(h(512), 1, relu=False)(r2)
        r = self._spatial_block(r, conv, h(512), dtype)

        # Structure branch.
        s = x
        for features, stride in ((32, 1), (64, 2), (128, 2), (256, 2)):
            s = conv(c(features), 3, stride)(s)
        q = conv(c(128), 1, relu=False)(s)
        q = conv(
            CONF_CHANNELS,
            1,
            relu=False,
            bias_init=nn.initializers.constant(cfg.conf_init_bias),
        )(q)
        # Clip in float32: bfloat16 cannot represent 1 - 1e-6 and would round it to 1.
        conf = brelu1(q.astype(jnp.float32), cfg.brelu_leak)

        # Fusion.
        f = jnp.concatenate([r, s], axis=-1)
        f = nn.Dropout(cfg.feature_dropout, deterministic=not train)(f)
        f = conv(h(512), 1)(f)
        f = conv(h(512), 1)(f)
        coord_init = nn.initializers.variance_scaling(
            cfg.coord_init_scale**2, "fan_in", "truncated_normal"
        )
        points = CONF_CHANNELS if cfg.pixel_points else 1
        offsets = conv(points * COORD_CHANNELS, kernel(5), relu=False, kernel_init=coord_init)(f)
        offsets = offsets.reshape(*offsets.shape[:-1], points, COORD_CHANNELS)
        return offsets.astype(jnp.float32), conf

    def _spatial_block(self, r, conv, features, dtype):
        cfg = self.config
        if cfg.spatial_block == "conv":
            for _ in range(cfg.spatial_layers):
                r = conv(features, 1)(r)
            return r
        if features % cfg.transformer_heads:
            raise ValueError(
                f"transformer width {features} (width={cfg.width}, head_width={cfg.head_width}) "
                f"is not divisible by transformer_heads={cfg.transformer_heads}"
            )
        batch, height, width, dim = r.shape
        pe = sinusoidal_position_encoding(height, width, dim).astype(dtype)
        tokens = r.reshape(batch, height * width, dim) + pe[None]
        for _ in range(cfg.transformer_layers):
            tokens = _TransformerLayer(cfg.transformer_heads, cfg.transformer_mlp_ratio, dtype)(
                tokens
            )
        return tokens.reshape(batch, height, width, dim)


@flax.struct.dataclass
class SGLParams:
    """Network weights, the scene centre ``[3]`` (world metres) and the static architecture."""

    variables: dict
    scene_center: jax.Array
    config: ModelConfig = flax.struct.field(pytree_node=False)


def normalize_images(images: jax.Array, config: ModelConfig) -> jax.Array:
    """``[B, H, W, 3]`` uint8 or float in [0, 255] -> float32 ``(x / 255 - mean) / std``."""
    return (images.astype(jnp.float32) / 255.0 - config.input_mean) / config.input_std


@functools.lru_cache(maxsize=16)
def _compiled_init(config: ModelConfig):
    return jax.jit(SGLNet(config).init)


def init_params(
    key: jax.Array, config: ModelConfig | None = None, scene_center: jax.Array | None = None
) -> SGLParams:
    """Random weights for ``config`` (paper size by default); scene centre defaults to 0."""
    config = config or ModelConfig()
    patch = config.patch_size
    dummy = jnp.zeros((1, 2 * patch, 2 * patch, 3), jnp.float32)
    # The non-partitionable threefry lowering compiles ~4x faster on XLA:CPU (the default took
    # over 20 s of CPU for the tiny net); init is one compiled call, cached per config.
    with jax.threefry_partitionable(False):
        variables = _compiled_init(config)(key, dummy)
    center = jnp.zeros(3) if scene_center is None else jnp.asarray(scene_center)
    chex.assert_shape(center, (3,))
    return SGLParams(
        variables=flax.core.unfreeze(variables),
        scene_center=center.astype(jnp.float32),
        config=config,
    )


def apply_pixel_points(
    params: SGLParams, images: jax.Array, dropout_key: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Every predicted point ``[B, h, w, P, 3]`` (world metres) and Conf ``[B, h, w, 64]``.

    ``P`` is 64 (the point of each pixel of the patch, channel order as Conf's) with
    ``ModelConfig.pixel_points``, else 1 (the paper's one point per patch). ``images``:
    ``[B, H, W, 3]`` uint8 or float in [0, 255]; H and W multiples of 8. Training uses this
    form, with a ``dropout_key`` (a PRNG key) that draws ``ModelConfig.feature_dropout``'s
    mask; without one the net is deterministic, as at test time. Everything that pairs points
    with keypoints uses :func:`apply`.
    """
    patch = params.config.patch_size
    chex.assert_rank(images, 4)
    batch, height, width, channels = images.shape
    if channels != 3 or height % patch or width % patch or height == 0 or width == 0:
        raise ValueError(
            f"images must be [B, H, W, 3] with H, W positive multiples of {patch}, "
            f"got {images.shape}"
        )
    train = dropout_key is not None
    offsets, conf = SGLNet(params.config).apply(
        params.variables,
        normalize_images(images, params.config),
        train,
        rngs={"dropout": dropout_key} if train else None,
    )
    return offsets + params.scene_center, conf


def point_at_keypoint(points: jax.Array, conf: jax.Array) -> jax.Array:
    """Coord ``[..., 3]``: of points ``[..., P, 3]`` the one at Fine_uv (Conf's argmax over
    ``conf [..., 64]``) when P = 64, the only one when P = 1. The choice is constant."""
    if points.shape[-2] == 1:
        return points[..., 0, :]
    choice = jnp.argmax(jax.lax.stop_gradient(conf), axis=-1)
    return jnp.take_along_axis(points, choice[..., None, None], axis=-2)[..., 0, :]


def apply(params: SGLParams, images: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Coord ``[B, h, w, 3]`` (world metres; the point at Fine_uv) and Conf ``[B, h, w, 64]``
    in [0, 1), float32. ``images`` as in :func:`apply_pixel_points`."""
    points, conf = apply_pixel_points(params, images)
    return point_at_keypoint(points, conf), conf


def param_count(params: SGLParams) -> int:
    """Number of scalars in the network weights."""
    return sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(params.variables))
