import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autoavatar_jax.model.autoavatar import (
    METHODS,
    AutoAvatar,
    ModelConfig,
    build_context,
    decoder_of,
    encode_heights,
    frame_sdf,
    freeze_extremities,
)


@pytest.fixture(scope="module")
def context16(small_body):
    model, layout = small_body
    return build_context(model, layout, ModelConfig(uv_resolution=16))


def test_config_channels_and_validation():
    assert ModelConfig().unet_channels == 131  # the paper: 3 + 32 * 4
    assert ModelConfig(method="pose").unet_channels == 32
    assert ModelConfig(method="pose_dpose").unet_channels == 128
    assert ModelConfig(method="pose_tcn").pose_frames == 16
    with pytest.raises(ValueError, match="unknown method 'snarf'"):
        ModelConfig(method="snarf")
    with pytest.raises(ValueError, match="multiple of 16"):
        ModelConfig(uv_resolution=100)


@pytest.mark.parametrize("method", METHODS)
def test_every_method_encodes_and_decodes(method, context16, small_body):
    model, _ = small_body
    config = ModelConfig(method=method, uv_resolution=16)
    net = AutoAvatar(config)
    n = model.num_vertices
    heights = 0.01 * jax.random.normal(jax.random.key(0), (config.history, n))
    poses = 0.2 * jax.random.normal(jax.random.key(1), (config.pose_frames, 75))
    queries = 0.3 * jax.random.normal(jax.random.key(2), (64, 3))
    params = jax.jit(net.init)(jax.random.key(3), context16, heights, poses, queries)
    features = jax.jit(lambda p: net.apply(p, context16, heights, poses, method=AutoAvatar.encode))(params)
    assert features.shape == (n, 64)
    sdf = frame_sdf(lambda *a: net.apply(params, *a, method=AutoAvatar.decode), context16, features, poses[-1], config)
    values = jax.jit(sdf)(queries)
    assert values.shape == (64,) and np.isfinite(values).all()
    with pytest.raises(ValueError, match="poses per prediction"):
        net.apply(params, context16, heights, poses[:-1], method=AutoAvatar.encode)


def test_heights_matter_only_for_ours(context16, small_body):
    model, _ = small_body
    for method, sensitive in (("ours", True), ("pose_dpose", False)):
        config = ModelConfig(method=method, uv_resolution=16)
        net = AutoAvatar(config)
        heights = jnp.zeros((config.history, model.num_vertices))
        poses = jnp.zeros((config.pose_frames, 75))
        params = net.init(jax.random.key(0), context16, heights, poses, jnp.zeros((4, 3)))
        # Make the zero-initialised output layer live, so inputs reach the features.
        leaves, treedef = jax.tree_util.tree_flatten(params)
        keys = jax.random.split(jax.random.key(1), len(leaves))
        params = jax.tree_util.tree_unflatten(
            treedef, [x + 1e-3 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)]
        )
        encode = lambda h: net.apply(params, context16, h, poses, method=AutoAvatar.encode)  # noqa: E731
        change = jnp.abs(encode(heights + 0.01) - encode(heights)).max()
        assert (change > 1e-6) == sensitive, method


def test_freeze_extremities(context16):
    mask = context16.extremity
    features = jnp.ones((mask.shape[0], 4))
    frozen = freeze_extremities(features, jnp.zeros_like(features), mask)
    np.testing.assert_allclose(frozen[:, 0], 1.0 - mask)
    assert (mask == 1).any() and (mask == 0).any()


def test_body_prior_starts_at_the_body(context16, small_body):
    """With the prior, the untrained SDF is the posed body's own signed distance."""
    model, _ = small_body
    config = ModelConfig(uv_resolution=16, body_prior=True)
    net = AutoAvatar(config)
    heights = jnp.zeros((config.history, model.num_vertices))
    poses = jnp.zeros((config.pose_frames, 75))
    params = net.init(jax.random.key(0), context16, heights, poses, jnp.zeros((4, 3)))
    features = net.apply(params, context16, heights, poses, method=AutoAvatar.encode)
    sdf = frame_sdf(lambda *a: net.apply(params, *a, method=AutoAvatar.decode), context16, features, poses[-1], config)
    vertices = np.asarray(model.v_template)
    from autoavatar_jax.body.model import vertex_normals
    normals = np.asarray(vertex_normals(model.v_template, model.faces))
    # Tangent planes of neighbours a few centimetres apart sit a few millimetres off a curved
    # surface; the residual network learns that, the prior only has to be close and monotone.
    medians = [np.median(np.asarray(sdf(jnp.asarray(vertices + o * normals)))) for o in (-0.01, 0.0, 0.01)]
    assert all(abs(m - o) < 4e-3 for m, o in zip(medians, (-0.01, 0.0, 0.01))), medians
    assert 0.7 < (medians[2] - medians[0]) / 0.02 < 1.3


def test_calibrated_prior_gives_back_the_heights_it_holds(small_body):
    """Untrained, 'ours' with the prior predicts the last frame's surface and the baselines the
    body: re-encoding their SDFs gives back the latest heights (0 where none was found, the
    body) and zero, well within the millimetres by which uncalibrated tangent planes miss."""
    model, layout = small_body
    config = ModelConfig(uv_resolution=16, body_prior=True)
    context = build_context(model, layout, config)
    assert float(jnp.mean(context.prior_bias[0])) > 5e-4  # the uncalibrated prior sits outwards
    n = model.num_vertices
    # A smooth offset field, with one region (the top tenth of the body) without a crossing.
    up = model.v_template[:, 1]
    smooth = 0.01 * (1.0 + 0.5 * jnp.sin(5.0 * model.v_template[:, 0]))
    latest = jnp.where(up > jnp.percentile(up, 90), config.h_min, smooth)
    heights = jnp.zeros((config.history, n)).at[-1].set(latest)
    expected = {"ours": jnp.where(latest > config.h_min, latest, 0.0), "pose_dpose": jnp.zeros(n)}
    poses = jnp.zeros((config.pose_frames, 75))
    for method, target in expected.items():
        method_config = ModelConfig(uv_resolution=16, body_prior=True, method=method)
        net = AutoAvatar(method_config)
        params = net.init(jax.random.key(0), context, heights, poses, jnp.zeros((4, 3)))

        def reencode(context):
            features = net.apply(params, context, heights, poses, method=AutoAvatar.encode)
            sdf = frame_sdf(decoder_of(net, params), context, features, poses[-1], method_config)
            return encode_heights(context, sdf, poses[-1], method_config)

        error = np.abs(np.asarray(jax.jit(reencode)(context) - target))
        uncalibrated = dataclasses.replace(context, prior_bias=jnp.zeros((2, n)))
        error_uncalibrated = np.abs(np.asarray(jax.jit(reencode)(uncalibrated) - target))
        assert np.median(error) < 1e-3, (method, np.median(error))
        assert np.median(error) < 0.4 * np.median(error_uncalibrated), (method, np.median(error), np.median(error_uncalibrated))
