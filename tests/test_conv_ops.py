"""The conv rewrites (sgl_jax/conv_ops.py): same values and gradients as XLA's convs.

Which of the network's convs take them, and the ``SGL_CONV_REWRITES`` switch, are tested with
the network in tests/test_model.py.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgl_jax import conv_ops


@pytest.mark.parametrize("shape", [(2, 12, 16, 5), (1, 10, 6, 8)])
def test_stride2_conv_matches_lax_in_value_and_gradients(shape):
    # The stride-2 convs take their gradients from a space-to-depth rewrite; it must be
    # the same linear map as XLA's own strided conv.
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    w = jnp.asarray(rng.normal(size=(3, 3, shape[-1], 7)), jnp.float32)
    dims = ("NHWC", "HWIO", "NHWC")

    def reference(x, w):
        return jax.lax.conv_general_dilated(x, w, (2, 2), ((1, 1), (1, 1)), dimension_numbers=dims)

    y_ref, vjp_ref = jax.vjp(reference, x, w)
    y, vjp = jax.vjp(jax.jit(conv_ops.stride2_conv), x, w)
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(conv_ops.stride2_conv_s2d(x, w), y_ref, rtol=1e-5, atol=1e-5)
    dy = jnp.asarray(rng.normal(size=y_ref.shape), jnp.float32)
    for got, expected in zip(vjp(dy), vjp_ref(dy), strict=True):
        np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


def test_odd_small_and_one_by_one_convs_stay_on_lax():
    for x, w, strides, padding in (
        (jnp.ones((1, 7, 8, 2)), jnp.ones((3, 3, 2, 4)), (2, 2), ((1, 1), (1, 1))),  # odd height
        # 1x1: XLA's dot is as fast
        (jnp.ones((1, 7, 8, 2)), jnp.ones((1, 1, 2, 4)), (1, 1), ((0, 0), (0, 0))),
        # stride 2 below 2500 input pixels: XLA's gradients are faster there
        (jnp.ones((2, 32, 48, 2)), jnp.ones((3, 3, 2, 4)), (2, 2), ((1, 1), (1, 1))),
    ):
        dims = jax.lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))
        ours = functools.partial(
            conv_ops.conv_general_dilated,
            window_strides=strides,
            padding=padding,
            dimension_numbers=dims,
        )
        assert "custom_vjp_call" not in str(jax.make_jaxpr(ours)(x, w))
        np.testing.assert_allclose(
            ours(x, w),
            jax.lax.conv_general_dilated(x, w, strides, padding, dimension_numbers=dims),
        )


def test_stride1_conv_gradients_match_lax():
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(2, 9, 11, 5)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(3, 3, 5, 6)), jnp.float32)
    padding = ((1, 1), (1, 1))
    dims = ("NHWC", "HWIO", "NHWC")
    y_ref, vjp_ref = jax.vjp(
        lambda x, w: jax.lax.conv_general_dilated(x, w, (1, 1), padding, dimension_numbers=dims),
        x,
        w,
    )
    y, vjp = jax.vjp(jax.jit(conv_ops.conv_stride1, static_argnums=2), x, w, padding)
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
    dy = jnp.asarray(rng.normal(size=y_ref.shape), jnp.float32)
    for got, expected in zip(vjp(dy)[:2], vjp_ref(dy), strict=True):
        np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(
    ("shape", "kernel", "padding"),
    [((2, 9, 11, 3), 3, ((1, 1), (1, 1))), ((1, 8, 6, 1), 5, ((2, 1), (0, 3)))],
)
def test_tap_sum_conv_matches_lax_in_value_and_gradients(shape, kernel, padding):
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    w = jnp.asarray(rng.normal(size=(kernel, kernel, shape[-1], 8)), jnp.float32)
    dims = ("NHWC", "HWIO", "NHWC")
    y_ref, vjp_ref = jax.vjp(
        lambda x, w: jax.lax.conv_general_dilated(x, w, (1, 1), padding, dimension_numbers=dims),
        x,
        w,
    )
    forward = jax.jit(conv_ops.tap_sum_conv, static_argnums=2)
    np.testing.assert_allclose(forward(x, w, padding), y_ref, rtol=1e-5, atol=1e-5)
    y, vjp = jax.vjp(forward, x, w, padding)
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)
    dy = jnp.asarray(rng.normal(size=y_ref.shape), jnp.float32)
    for got, expected in zip(vjp(dy)[:2], vjp_ref(dy), strict=True):
        np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


def test_tap_sum_conv_accumulates_bfloat16_in_float32():
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(1, 8, 8, 3)), jnp.bfloat16)
    w = jnp.asarray(rng.normal(size=(3, 3, 3, 4)), jnp.bfloat16)
    padding = ((1, 1), (1, 1))
    y = conv_ops.tap_sum_conv(x, w, padding)
    assert y.dtype == jnp.bfloat16
    exact = jax.lax.conv_general_dilated(
        x.astype(jnp.float32),
        w.astype(jnp.float32),
        (1, 1),
        padding,
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )
    # One bfloat16 rounding of the float32 sum (relative 2^-8), not 27 of partial sums.
    np.testing.assert_allclose(y.astype(jnp.float32), exact, rtol=2**-8, atol=1e-2)


def test_image_layer_forward_is_the_tap_sum_and_its_gradient_the_conv():
    # Without differentiation the 3-channel conv compiles to no XLA convolution at all; under
    # jax.grad the forward is XLA's conv again (the sum would be recomputed in its consumers).
    # A 4-channel input is not the image layer: XLA's conv in the forward.
    def conv(x, w):
        dims = jax.lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))
        return conv_ops.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=dims)

    def compiled_convs(fn, *args):
        return jax.jit(fn).lower(*args).compile().as_text().count("convolution(")

    image, w = jnp.ones((1, 16, 16, 3)), jnp.ones((3, 3, 3, 8))
    assert compiled_convs(conv, image, w) == 0
    value_and_weight_gradient = jax.value_and_grad(lambda w: jnp.sum(conv(image, w) ** 2))
    assert compiled_convs(value_and_weight_gradient, w) == 2
    assert compiled_convs(conv, jnp.ones((1, 16, 16, 4)), jnp.ones((3, 3, 4, 8))) == 1
