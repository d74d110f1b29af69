import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autoavatar_jax.model.autoavatar import (
    METHODS,
    AutoAvatar,
    ModelConfig,
    build_context,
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


def test_ours_prior_holds_the_latest_surface(context16, small_body):
    """With the prior, untrained 'ours' predicts the last frame's surface: the zero level sits
    at the latest heights, and vertices without a crossing (h_min) fall back to the body."""
    from autoavatar_jax.body.model import vertex_normals

    model, _ = small_body
    config = ModelConfig(uv_resolution=16, body_prior=True)
    net = AutoAvatar(config)
    n = model.num_vertices
    latest = jnp.where(jnp.arange(n) % 5 == 0, config.h_min, 0.01)
    heights = jnp.zeros((config.history, n)).at[-1].set(latest)
    poses = jnp.zeros((config.pose_frames, 75))
    params = net.init(jax.random.key(0), context16, heights, poses, jnp.zeros((4, 3)))
    features = net.apply(params, context16, heights, poses, method=AutoAvatar.encode)
    assert features.shape == (n, 65)
    sdf = frame_sdf(lambda *a: net.apply(params, *a, method=AutoAvatar.decode), context16, features, poses[-1], config)
    vertices = np.asarray(model.v_template)
    normals = np.asarray(vertex_normals(model.v_template, model.faces))
    values = np.asarray(sdf(jnp.asarray(vertices + 0.01 * normals)))
    assert abs(np.median(values)) < 4e-3
    # Without the prior the same untrained network's zero level is nowhere near.
    plain = ModelConfig(uv_resolution=16, body_prior=True, method="pose_dpose")
    body_only = frame_sdf(lambda *a: AutoAvatar(plain).apply(
        AutoAvatar(plain).init(jax.random.key(0), context16, heights, poses, jnp.zeros((4, 3))), *a,
        method=AutoAvatar.decode), context16, features[:, :64], poses[-1], plain)
    assert abs(np.median(np.asarray(body_only(jnp.asarray(vertices + 0.01 * normals)))) - 0.01) < 4e-3
