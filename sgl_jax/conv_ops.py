"""Convolutions rewritten to run faster on XLA:CPU: the image layer's forward, the gradients.

Owns :func:`conv_general_dilated`, the drop-in ``lax.conv_general_dilated`` that every
``nn.Conv`` of :mod:`sgl_jax.model` is given, the three ``jax.custom_vjp`` convolutions it
routes to (:func:`conv_stride1`: an explicit weight-gradient conv; :func:`stride2_conv`: a
space-to-depth backward; :func:`tap_sum_conv`: the 3-channel image layer's forward as a fused
sum of taps when it is not differentiated) and the switch :func:`conv_rewrites` (environment
variable ``SGL_CONV_REWRITES``). Values and parameter trees are those of plain ``nn.Conv``, and
values and gradients equal XLA's to rounding (tests/test_conv_ops.py). Measured in
docs/PERFORMANCE.md (``python -m benchmarks.conv_layers``). Pure JAX: no Flax, no config.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp

_NHWC = ("NHWC", "HWIO", "NHWC")
_STRIDE2_MAX_INPUT_CHANNELS = 128  # space-to-depth gradients only below this (measured)
# ... and only from this many input pixels per image: on the CPU presets' 16 x 64x80 crops
# XLA's own gradients were faster at 32x40 and 16x20 (1280 and 320 px), the space-to-depth
# ones at 64x80 (5120 px) and at the 60x80 of whole 160x120 frames (docs/PERFORMANCE.md).
_STRIDE2_MIN_INPUT_PIXELS = 2500
# Stride-1 convs with at most this many input channels take the tap-sum forward: measured on
# the image layer (3 channels, 3x3, to 8 and to 32 outputs); a sum of kh * kw * C terms is
# not a good idea for wide inputs.
_TAP_SUM_MAX_INPUT_CHANNELS = 3


def _nhwc_dimensions(lhs_shape, rhs_shape):
    return jax.lax.conv_dimension_numbers(lhs_shape, rhs_shape, _NHWC)


def _conv_nhwc(x: jax.Array, w: jax.Array, padding) -> jax.Array:
    return jax.lax.conv_general_dilated(x, w, (1, 1), padding, dimension_numbers=_NHWC)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def conv_stride1(x: jax.Array, w: jax.Array, padding: tuple) -> jax.Array:
    """A stride-1 NHWC conv (``padding`` as ((top, bottom), (left, right))) whose weight
    gradient is computed as one explicit conv over the batch (see ``_conv_stride1_bwd``)."""
    return _conv_nhwc(x, w, padding)


def _conv_stride1_fwd(x, w, padding):
    return _conv_nhwc(x, w, padding), (x, w)


def _conv_stride1_bwd(padding, residuals, dy):
    x, w = residuals
    dx = jax.vjp(lambda x: _conv_nhwc(x, w, padding), x)[1](dy)[0]
    # dw[i, j, c, o] = sum over (b, h, w) of x_pad[b, h + i, w + j, c] * dy[b, h, w, o]: a
    # VALID conv with c as its batch, b as its input feature and dy as a (h, w)-sized kernel.
    # Written out like this it runs 1.3-3.5x faster on XLA:CPU than the weight gradient XLA
    # derives itself (docs/PERFORMANCE.md).
    x_pad = jnp.pad(x, ((0, 0), *padding, (0, 0)))
    dw = jax.lax.conv_general_dilated(
        x_pad, dy, (1, 1), "VALID", dimension_numbers=("CHWN", "IHWO", "NHWC")
    )
    return dx, dw.transpose(1, 2, 0, 3).astype(w.dtype)


conv_stride1.defvjp(_conv_stride1_fwd, _conv_stride1_bwd)


def _tap_sum(x: jax.Array, w: jax.Array, padding: tuple) -> jax.Array:
    # One term per (row, column, input channel) of the kernel: a shifted input channel times
    # that tap's row of output weights. Accumulated in float32 at least, as the conv does.
    accumulate = jnp.promote_types(x.dtype, jnp.float32)
    x_pad = jnp.pad(x, ((0, 0), *padding, (0, 0))).astype(accumulate)
    kernel = w.astype(accumulate)
    kh, kw, channels, _ = w.shape
    height = x_pad.shape[1] - kh + 1
    width = x_pad.shape[2] - kw + 1
    terms = (
        x_pad[:, i : i + height, j : j + width, c : c + 1] * kernel[i, j, c]
        for i in range(kh)
        for j in range(kw)
        for c in range(channels)
    )
    return sum(terms).astype(jnp.result_type(x.dtype, w.dtype))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def tap_sum_conv(x: jax.Array, w: jax.Array, padding: tuple) -> jax.Array:
    """A stride-1 NHWC conv of an input with few channels (the image layer's three): without
    differentiation the sum of its ``kh * kw * C`` taps, each a shifted input channel times
    one row of the kernel; differentiated, exactly :func:`conv_stride1`.

    XLA fuses the sum into one elementwise loop, where its conv kernel handles three input
    channels badly: the image layer's forward ran 4-6x faster on the AVX-512 AMD EPYC kind
    (docs/PERFORMANCE.md, session 30). Not in training: there XLA fuses the sum into each
    consumer of the layer's output, the backward's relayouts and activation masks among them,
    and so computes it three times, which cost more than the forward saved.
    """
    return _tap_sum(x, w, padding)


tap_sum_conv.defvjp(_conv_stride1_fwd, _conv_stride1_bwd)


def stride2_conv_s2d(x: jax.Array, w: jax.Array) -> jax.Array:
    """The 3x3, stride-2, pad-1 NHWC conv written as space-to-depth + a 2x2 stride-1 conv.

    Output pixel (i, j) reads padded rows 2i..2i+2: in the space-to-depth image (2x2 blocks
    stacked into 4C channels, order (row, col, c)) that is blocks i..i+1, so the 3x3 kernel,
    zero-padded to 4x4 and regrouped the same way, becomes a 2x2 kernel over 4C channels.
    """
    batch, height, width, channels = x.shape
    padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    blocks = padded.reshape(batch, height // 2 + 1, 2, width // 2 + 1, 2, channels)
    blocks = blocks.transpose(0, 1, 3, 2, 4, 5).reshape(
        batch, height // 2 + 1, width // 2 + 1, 4 * channels
    )
    out = w.shape[-1]
    kernel = jnp.pad(w, ((0, 1), (0, 1), (0, 0), (0, 0))).reshape(2, 2, 2, 2, channels, out)
    kernel = kernel.transpose(0, 2, 1, 3, 4, 5).reshape(2, 2, 4 * channels, out)
    return conv_stride1(blocks, kernel, ((0, 0), (0, 0)))


@jax.custom_vjp
def stride2_conv(x: jax.Array, w: jax.Array) -> jax.Array:
    """The 3x3, stride-2, pad-1 NHWC conv: XLA's direct forward, the gradients of
    :func:`stride2_conv_s2d` (see ``_stride2_conv_bwd``)."""
    return jax.lax.conv_general_dilated(x, w, (2, 2), ((1, 1), (1, 1)), dimension_numbers=_NHWC)


def _stride2_conv_fwd(x, w):
    return stride2_conv(x, w), (x, w)


def _stride2_conv_bwd(residuals, dy):
    # XLA:CPU's gradients of a strided conv run up to 2x slower than those of the equivalent
    # space-to-depth stride-1 conv; the forward stays the direct conv, which is faster than
    # the space-to-depth form at wide layers (docs/PERFORMANCE.md).
    return jax.vjp(stride2_conv_s2d, *residuals)[1](dy)


stride2_conv.defvjp(_stride2_conv_fwd, _stride2_conv_bwd)


CONV_REWRITES_ENV = "SGL_CONV_REWRITES"
CONV_REWRITES_CHOICES = ("auto", "on", "off")


def conv_rewrites() -> bool:
    """Whether convs traced now take the rewrites of ``conv_general_dilated``.

    ``SGL_CONV_REWRITES``: ``auto`` (default) rewrites on the CPU backend only (measured
    there; cuDNN has its own kernels and gradients), ``on`` everywhere, ``off`` never (XLA's
    own convs and gradients). Read when a function is traced: set it before the first jit
    call (or call ``jax.clear_caches()`` after changing it). An environment variable rather than a
    ``ModelConfig`` field because it changes speed, not the network, so checkpoints must not
    depend on it.
    """
    choice = os.environ.get(CONV_REWRITES_ENV, "auto").strip().lower() or "auto"
    if choice not in CONV_REWRITES_CHOICES:
        raise ValueError(
            f"{CONV_REWRITES_ENV}={choice!r}: expected one of {', '.join(CONV_REWRITES_CHOICES)}"
        )
    return choice == "on" or (choice == "auto" and jax.default_backend() == "cpu")


def conv_general_dilated(
    lhs,
    rhs,
    window_strides,
    padding,
    lhs_dilation=None,
    rhs_dilation=None,
    dimension_numbers=None,
    feature_group_count=1,
    precision=None,
):
    """``lax.conv_general_dilated`` for ``nn.Conv``, faster on XLA:CPU.

    Where :func:`conv_rewrites` (default: the CPU backend), plain NHWC convs with
    a kernel larger than 1x1 go through ``tap_sum_conv`` (stride 1, at most 3 input channels:
    the image layer), ``conv_stride1`` (other stride-1 convs) or ``stride2_conv`` (3x3, stride
    2, pad 1, even height and width, fewer than 128 input channels, at least 2500 pixels per
    image: from 128 channels on, and on smaller images, XLA's own gradients were as fast or
    faster). Same values as ``lax.conv_general_dilated``.
    """
    strides = tuple(window_strides)
    padding = tuple(map(tuple, padding))
    plain = (
        conv_rewrites()
        and feature_group_count == 1
        and precision is None
        and all(d == 1 for d in (lhs_dilation or (1, 1)) + (rhs_dilation or (1, 1)))
        and dimension_numbers == _nhwc_dimensions(lhs.shape, rhs.shape)
        and rhs.shape[:2] != (1, 1)
    )
    # Symbolic sizes (jax.export of the forward): no gradient is traced, and the forward is
    # XLA's direct conv.
    symbolic = any(jax.export.is_symbolic_dim(d) for d in lhs.shape[1:3])
    if plain and strides == (1, 1):
        if rhs.shape[2] <= _TAP_SUM_MAX_INPUT_CHANNELS and not symbolic:
            return tap_sum_conv(lhs, rhs, padding)
        return conv_stride1(lhs, rhs, padding)
    even = lhs.shape[1] % 2 == 0 and lhs.shape[2] % 2 == 0
    narrow = rhs.shape[2] < _STRIDE2_MAX_INPUT_CHANNELS
    large = not symbolic and lhs.shape[1] * lhs.shape[2] >= _STRIDE2_MIN_INPUT_PIXELS
    stride2 = strides == (2, 2) and rhs.shape[:2] == (3, 3) and padding == ((1, 1),) * 2
    if plain and stride2 and even and narrow and large:
        return stride2_conv(lhs, rhs)
    return jax.lax.conv_general_dilated(
        lhs,
        rhs,
        window_strides,
        padding,
        lhs_dilation=lhs_dilation,
        rhs_dilation=rhs_dilation,
        dimension_numbers=dimension_numbers,
        feature_group_count=feature_group_count,
        precision=precision,
    )
