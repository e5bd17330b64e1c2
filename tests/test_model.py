"""The SGL network: parameter count vs the paper's table, shapes, dtypes, variants, BReLU-1."""

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgl_jax import conv_ops, model
from sgl_jax.config import ModelConfig
from sgl_jax.model import apply, brelu1, init_params, param_count, sinusoidal_position_encoding

from helpers import TINY_MODEL

TINY = TINY_MODEL


@pytest.fixture(scope="module")
def tiny_params():
    return init_params(jax.random.PRNGKey(0), TINY)


def _table_layers(width: float = 1.0, spatial_layers: int = 4, head_width: float | None = None):
    """(k, c_in, c_out) of every conv, transcribed from the paper's architecture table; the
    receptive branch from its 1/8-resolution conv on, and the fusion, at ``head_width``."""

    def w(c):
        return max(8, int(round(c * width / 8.0)) * 8)

    def h(c):
        return max(8, int(round(c * (head_width or width) / 8.0)) * 8)

    return (
        # R1
        [(3, 3, w(32)), (3, w(32), w(64)), (3, w(64), w(128)), (3, w(128), h(256))]
        # R2
        + [(3, h(256), h(256)), (1, h(256), h(256)), (3, h(256), h(256))]
        # R3 and its 1x1 projection shortcut from R2
        + [(3, h(256), h(512)), (1, h(512), h(512)), (3, h(512), h(512)), (3, h(512), h(512))]
        + [(1, h(256), h(512))]
        # Spatial block
        + [(1, h(512), h(512))] * spatial_layers
        # Confidence block
        + [(3, 3, w(32)), (3, w(32), w(64)), (3, w(64), w(128)), (3, w(128), w(256))]
        # Refinement block (64 channels = 8x8 patch pixels, never scaled)
        + [(1, w(256), w(128)), (1, w(128), 64)]
        # Fusion (S1): concat(spatial 512, confidence block 256)
        + [(1, h(512) + w(256), h(512)), (1, h(512), h(512)), (3, h(512), 3)]
    )


def _count(layers):
    return sum(k * k * c_in * c_out + c_out for k, c_in, c_out in layers)


def _abstract_count(config):
    shapes = jax.eval_shape(lambda key: init_params(key, config), jax.random.PRNGKey(0))
    return param_count(shapes)


@pytest.mark.parametrize("spatial_layers", [2, 4, 6])
def test_paper_parameter_count_matches_table(spatial_layers):
    config = ModelConfig(width=1.0, spatial_layers=spatial_layers)
    assert _abstract_count(config) == _count(_table_layers(1.0, spatial_layers))


def test_paper_default_count_value():
    # The paper-size default (S = 4) written out once, so a table slip shows up as a number.
    assert _count(_table_layers()) == 10_078_787
    assert _abstract_count(ModelConfig()) == 10_078_787


@pytest.mark.parametrize("width", [0.125, 0.25, 0.5])
def test_width_scaling(width):
    assert _abstract_count(ModelConfig(width=width)) == _count(_table_layers(width))


@pytest.mark.parametrize("head_width", [0.125, 0.5, 0.75])
def test_head_width_scales_the_layers_at_one_eighth_resolution(head_width):
    config = ModelConfig(width=0.25, head_width=head_width)
    assert _abstract_count(config) == _count(_table_layers(0.25, head_width=head_width))
    assert _abstract_count(config) != _abstract_count(ModelConfig(width=0.25))


def test_head_width_keeps_the_output_contract():
    params = init_params(jax.random.PRNGKey(0), dataclasses.replace(TINY, head_width=0.25))
    images = jax.random.randint(jax.random.PRNGKey(1), (2, 32, 48, 3), 0, 256).astype(jnp.uint8)
    coords, conf = jax.jit(apply)(params, images)
    assert coords.shape == (2, 4, 6, 3) and conf.shape == (2, 4, 6, 64)
    assert np.isfinite(np.asarray(coords)).all()


def test_head_width_must_be_positive():
    with pytest.raises(ValueError, match="head_width"):
        ModelConfig(head_width=0.0)


def test_feature_dropout_drops_fusion_inputs_with_a_key_only():
    config = dataclasses.replace(TINY, feature_dropout=0.5)
    params = init_params(jax.random.PRNGKey(0), config)
    images = jax.random.randint(jax.random.PRNGKey(1), (2, 32, 48, 3), 0, 256).astype(jnp.uint8)
    run = jax.jit(model.apply_pixel_points)
    plain = run(params, images)
    same_weights = init_params(jax.random.PRNGKey(0), TINY)
    # Without a key the net is the deterministic one, as without dropout at all.
    for a, b in zip(plain, run(same_weights, images), strict=True):
        np.testing.assert_array_equal(a, b)
    key_a, key_b = jax.random.PRNGKey(2), jax.random.PRNGKey(3)
    dropped_a, dropped_b = run(params, images, key_a), run(params, images, key_a)
    np.testing.assert_array_equal(dropped_a[0], dropped_b[0])
    assert not np.allclose(dropped_a[0], plain[0])
    assert not np.allclose(dropped_a[0], run(params, images, key_b)[0])
    # The confidence branch does not read the dropped map.
    np.testing.assert_array_equal(dropped_a[1], plain[1])
    # At rate 0 a key changes nothing.
    for a, b in zip(plain, run(same_weights, images, key_a), strict=True):
        np.testing.assert_array_equal(a, b)


def test_feature_dropout_is_inverted_dropout_on_the_fusion_input():
    """Independent check: capture the first fusion conv's input and compare it with the
    concatenated branch outputs masked and scaled by 1 / (1 - rate) by hand."""
    rate = 0.25
    config = dataclasses.replace(TINY, feature_dropout=rate)
    params = init_params(jax.random.PRNGKey(0), config)
    images = jax.random.randint(jax.random.PRNGKey(1), (1, 32, 48, 3), 0, 256).astype(jnp.uint8)
    x = model.normalize_images(images, config)
    net = model.SGLNet(config)

    def fusion_input(train):
        _, state = net.apply(
            params.variables,
            x,
            train,
            rngs={"dropout": jax.random.PRNGKey(5)} if train else None,
            capture_intermediates=lambda mdl, _: isinstance(mdl, nn.Dropout),
            mutable=["intermediates"],
        )
        (value,) = jax.tree_util.tree_leaves(state["intermediates"])
        return np.asarray(value)

    kept, full = fusion_input(True), fusion_input(False)
    nonzero = full != 0
    survived = kept[nonzero] != 0
    np.testing.assert_allclose(
        kept[nonzero][survived], full[nonzero][survived] / (1 - rate), rtol=1e-6
    )
    assert abs(1 - survived.mean() - rate) < 0.05, survived.mean()


def test_feature_dropout_rate_is_checked():
    for rate in (-0.1, 1.0):
        with pytest.raises(ValueError, match="feature_dropout"):
            ModelConfig(feature_dropout=rate)


@pytest.mark.parametrize("size", [(32, 48), (16, 16), (40, 24)])
def test_output_shapes_and_ranges(tiny_params, size):
    h, w = size
    params = tiny_params.replace(scene_center=jnp.array([1.0, -2.0, 3.0]))
    images = jax.random.randint(jax.random.PRNGKey(1), (2, h, w, 3), 0, 256).astype(jnp.uint8)
    coords, conf = jax.jit(apply)(params, images)
    assert coords.shape == (2, h // 8, w // 8, 3) and coords.dtype == jnp.float32
    assert conf.shape == (2, h // 8, w // 8, 64) and conf.dtype == jnp.float32
    assert float(conf.min()) >= 0.0 and float(conf.max()) < 1.0
    # Small final conv: the untrained net predicts (nearly) the scene centre ...
    np.testing.assert_allclose(coords, np.broadcast_to([1.0, -2.0, 3.0], coords.shape), atol=0.5)
    # ... and a confidence around the initial bias.
    assert 0.3 < float(conf.mean()) < 0.7


def test_uint8_and_float_inputs_agree(tiny_params):
    params = tiny_params
    images = jax.random.randint(jax.random.PRNGKey(1), (1, 16, 24, 3), 0, 256).astype(jnp.uint8)
    a = jax.jit(apply)(params, images)
    b = jax.jit(apply)(params, images.astype(jnp.float32))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


def test_bfloat16_compute_close_to_float32(tiny_params):
    config = dataclasses.replace(TINY, dtype="bfloat16")
    params32 = tiny_params
    params16 = tiny_params.replace(config=config)  # same float32 weights, bfloat16 compute
    abstract = jax.eval_shape(lambda key: init_params(key, config), jax.random.PRNGKey(0))
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(abstract.variables))
    images = jax.random.randint(jax.random.PRNGKey(1), (1, 32, 48, 3), 0, 256).astype(jnp.uint8)
    coords16, conf16 = jax.jit(apply)(params16, images)
    coords32, conf32 = jax.jit(apply)(params32, images)
    assert coords16.dtype == jnp.float32 and conf16.dtype == jnp.float32
    assert float(conf16.max()) < 1.0
    np.testing.assert_allclose(conf16, conf32, atol=0.05)
    np.testing.assert_allclose(coords16, coords32, atol=0.05)


@pytest.mark.parametrize("size", [(32, 48), (24, 16)])
def test_transformer_variant(size):
    config = dataclasses.replace(TINY, spatial_block="transformer", transformer_heads=4)
    params = init_params(jax.random.PRNGKey(0), config)
    h, w = size
    images = jnp.full((2, h, w, 3), 128, jnp.uint8)
    coords, conf = jax.jit(apply)(params, images)
    assert coords.shape == (2, h // 8, w // 8, 3) and conf.shape == (2, h // 8, w // 8, 64)
    assert bool(jnp.all(jnp.isfinite(coords)))


def test_position_encoding_distinguishes_tokens():
    pe = np.asarray(sinusoidal_position_encoding(3, 5, 16))
    assert pe.shape == (15, 16)
    # Token (row 1, col 2): rows in the first half, columns in the second half.
    np.testing.assert_allclose(pe[1 * 5 + 2, 0], np.sin(1.0), rtol=1e-6)
    np.testing.assert_allclose(pe[1 * 5 + 2, 8], np.sin(2.0), rtol=1e-6)
    dists = np.linalg.norm(pe[:, None] - pe[None], axis=-1) + np.eye(15)
    assert dists.min() > 1e-3


def test_brelu1_clips_forward_and_leaks_gradient():
    x = jnp.array([-1.0, 0.25, 0.75, 2.0])
    np.testing.assert_allclose(brelu1(x, 0.01), [0.0, 0.25, 0.75, 1.0 - 1e-6])
    grad = jax.grad(lambda v: jnp.sum(brelu1(v, 0.01) * jnp.array([1.0, 2.0, 3.0, 4.0])))(x)
    np.testing.assert_allclose(grad, [0.01, 2.0, 3.0, 0.04], rtol=1e-6)


def test_gradients_reach_every_weight(tiny_params):
    params = tiny_params
    images = jax.random.randint(jax.random.PRNGKey(1), (1, 16, 16, 3), 0, 256).astype(jnp.uint8)

    def loss(variables):
        coords, conf = apply(params.replace(variables=variables), images)
        return jnp.sum(coords**2) + jnp.sum(conf)

    grads = jax.jit(jax.grad(loss))(params.variables)
    norms = [float(jnp.linalg.norm(g)) for g in jax.tree_util.tree_leaves(grads)]
    assert all(n > 0 for n in norms)


def test_bad_image_shape(tiny_params):
    with pytest.raises(ValueError, match="multiples of 8"):
        apply(tiny_params, jnp.zeros((1, 20, 16, 3), jnp.uint8))


@pytest.mark.parametrize(
    ("width", "height", "image_width", "expected"),
    [(0.125, 192, 256, 14), (1.0, 192, 256, 12), (0.125, 32, 48, 8), (1.0, 32, 48, 8)],
)
def test_which_convs_take_the_gradient_rewrites(width, height, image_width, expected):
    # Eight stride-1 3x3 convs, plus the stride-2 convs with < 128 input channels and at least
    # 2500 input pixels: at 192x256 all three per branch at width 0.125 and the first two per
    # branch in the paper net (its third has 128 input channels); at 32x48 none.
    config = ModelConfig(width=width)
    params = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), config))
    images = jax.ShapeDtypeStruct((1, height, image_width, 3), jnp.float32)
    jaxpr = str(jax.make_jaxpr(apply)(params, images))
    assert jaxpr.count("custom_vjp_call") == expected


def test_conv_gradient_switch(monkeypatch):
    # SGL_CONV_REWRITES=off traces XLA's own gradients; the values and gradients agree.
    config = TINY_MODEL
    params = init_params(jax.random.PRNGKey(0), config)
    # 64x64: the first stride-2 conv of each branch (4096 input pixels) takes the
    # space-to-depth gradients, the smaller ones XLA's (conv_ops._STRIDE2_MIN_INPUT_PIXELS).
    images = jnp.asarray(np.random.default_rng(0).integers(0, 256, (1, 64, 64, 3)), jnp.float32)

    def loss(variables):
        coords, conf = apply(params.replace(variables=variables), images)
        return jnp.sum(coords**2) + jnp.sum(conf)

    results = {}
    for choice, rewrites in (("off", 0), ("on", 10), ("auto", 10)):
        monkeypatch.setenv(conv_ops.CONV_REWRITES_ENV, choice)
        jax.clear_caches()  # the switch is read when a function is traced
        jaxpr = str(jax.make_jaxpr(loss)(params.variables))
        assert jaxpr.count("custom_vjp_call") == rewrites
        results[choice] = jax.grad(loss)(params.variables)
    for got, expected in zip(
        jax.tree.leaves(results["on"]), jax.tree.leaves(results["off"]), strict=True
    ):
        np.testing.assert_allclose(got, expected, rtol=2e-4, atol=2e-4)
    monkeypatch.setenv(conv_ops.CONV_REWRITES_ENV, "fast")
    with pytest.raises(ValueError, match="SGL_CONV_REWRITES"):
        conv_ops.conv_rewrites()


def test_pixel_points_give_one_point_per_pixel_and_coord_is_the_one_at_fine_uv(tiny_params):
    config = dataclasses.replace(TINY, pixel_points=True)
    params = init_params(jax.random.PRNGKey(0), config)
    # Only the last coordinate conv grows (3 -> 64 x 3 outputs); the rest of the tree is the
    # paper's, so a pixel-points net differs from a plain one in that layer alone.
    last = _table_layers(0.125, 2)[-1]
    grown = last[0] * last[0] * last[1] * 63 * 3 + 63 * 3
    assert param_count(params) == param_count(tiny_params) + grown
    images = jax.random.randint(jax.random.PRNGKey(1), (2, 16, 24, 3), 0, 256).astype(jnp.uint8)
    points, conf = jax.jit(model.apply_pixel_points)(params, images)
    assert points.shape == (2, 2, 3, 64, 3) and conf.shape == (2, 2, 3, 64)
    coords, conf_again = jax.jit(apply)(params, images)
    np.testing.assert_array_equal(conf, conf_again)
    best = np.asarray(conf).argmax(-1)
    expected = np.take_along_axis(np.asarray(points), best[..., None, None], axis=-2)[..., 0, :]
    np.testing.assert_allclose(coords, expected, rtol=1e-6)
    # The paper's net: one point per patch, [B, h, w, 1, 3], and apply drops that axis.
    single, _ = model.apply_pixel_points(tiny_params, images)
    assert single.shape == (2, 2, 3, 1, 3)
    np.testing.assert_allclose(apply(tiny_params, images)[0], single[..., 0, :], rtol=1e-6)


@pytest.mark.parametrize("context_3x3", [6, 2, 0])
def test_context_3x3_sets_the_receptive_field(context_3x3):
    """The columns whose pixels move one patch's Coord span 17 + 16 * context_3x3 px."""
    config = dataclasses.replace(TINY, context_3x3=context_3x3)
    params = init_params(jax.random.PRNGKey(0), config)
    image = 0.5 + 0.1 * jax.random.normal(jax.random.PRNGKey(1), (1, 128, 128, 3))
    grad = jax.grad(lambda x: apply(params, x)[0][0, 8, 8].sum())(image)
    columns = np.flatnonzero(np.abs(np.asarray(grad[0])).sum(axis=(0, 2)) > 0)
    assert columns.max() - columns.min() + 1 == 17 + 16 * context_3x3
    # the same six convs, now 1x1, in the table's parameter count
    layers = _table_layers(TINY.width, TINY.spatial_layers)
    low_res_3x3 = [4, 6, 7, 9, 10, len(layers) - 1]  # R2 two, R3 three, coordinate output
    for index in low_res_3x3[context_3x3:]:
        layers[index] = (1, *layers[index][1:])
    assert param_count(params) == _count(layers)
