import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.spatial
from scipy.spatial.transform import Rotation

from autoavatar_jax.body.model import lbs, vertex_normals
from autoavatar_jax.configs import DEPARTURES_FROM_ORIGINAL, config_from_json, get_config
from autoavatar_jax.model.additions import PRIOR_CALIBRATION_HEIGHT, RETENTION_SLOPE, Additions, body_distance
from autoavatar_jax.model.autoavatar import METHODS, AutoAvatar, ModelConfig, build_context
from autoavatar_jax.model.avatar import Avatar
from autoavatar_jax.model.decoder import decode, init_decoder, neighbour_geometry
from autoavatar_jax.model.frame import frame_geometry, frame_neighbours, frame_sdf, freeze_extremities, posed_frame
from autoavatar_jax.model.heights import crossed
from autoavatar_jax.model.latent import LATENT_METHODS
from autoavatar_jax.model.losses import igr_loss, sdf_and_gradient
from autoavatar_jax.runs import EARLIER_DECODER_NAMES, Checkpoints, TrainState

from helpers import jit_once, perturbed


@pytest.fixture(scope="module")
def context16(small_body):
    model, layout = small_body
    return build_context(model, layout, ModelConfig(uv_resolution=16))


@pytest.fixture(scope="module")
def prior_model(context16, small_body):
    """'ours' with the body prior at UV 16: (config, net, untrained parameters)."""
    model, _ = small_body
    config = ModelConfig(uv_resolution=16, additions=Additions())
    net = AutoAvatar(config)
    heights = jnp.zeros((config.history, model.num_vertices))
    poses = jnp.zeros((config.pose_frames, 75))
    return config, net, jit_once(net.init)(jax.random.key(0), context16, heights, poses)


def with_additions(config: ModelConfig, **changes) -> ModelConfig:
    return dataclasses.replace(config, additions=dataclasses.replace(config.additions, **changes))


def test_config_channels_and_validation():
    paper = ModelConfig()
    assert paper.additions is None
    assert paper.unet_input_channels == 131  # the paper: 3 + 32 * 4
    assert paper.unet_output_channels == paper.feature_width == 64
    assert ModelConfig(method="pose").unet_input_channels == 32
    assert ModelConfig(method="pose_dpose").unet_input_channels == 128
    assert ModelConfig(method="pose_tcn").pose_frames == 16
    with pytest.raises(ValueError, match="unknown method 'snarf'"):
        ModelConfig(method="snarf")
    with pytest.raises(ValueError, match="multiple of 16"):
        ModelConfig(uv_resolution=100)
    # The UNet writes the residual and the retention beyond C; the features carry the offsets
    # and the weight of what is learned.
    everything = ModelConfig(additions=dict(learned_retention=True, prior_extremities=True))
    assert everything.additions == Additions(learned_retention=True, prior_extremities=True)
    assert (everything.unet_output_channels, everything.feature_width) == (66, 66)
    assert dataclasses.replace(everything, method="pose").unet_output_channels == 65
    scale_only = ModelConfig(additions=Additions(body_prior=False, derivative_scale=60.0))
    assert (scale_only.unet_output_channels, scale_only.feature_width) == (64, 64)
    with pytest.raises(ValueError, match="prior_extremities .* needs body_prior=True"):
        Additions(body_prior=False, prior_extremities=True)
    with pytest.raises(ValueError, match="prior_width must be > 0"):
        Additions(prior_width=0.0)
    with pytest.raises(TypeError, match="body_prior_width"):
        ModelConfig(additions=dict(body_prior_width=0.01))
    with pytest.raises(ValueError, match="model.additions must be None, an Additions or a dict"):
        ModelConfig(additions=True)


# What each method reads, by pose index into its window (the last is the predicted frame's).
READS = {
    "ours": ("heights", *range(4)),
    "pose": (3,),
    "pose_dpose": tuple(range(4)),
    "pose_tcn": tuple(range(16)),
}


# The latent methods read embeddings, not heights: tests/test_latent.py holds their inputs.
@pytest.mark.parametrize("method", [m for m in METHODS if m not in LATENT_METHODS])
def test_every_method_reads_exactly_its_own_inputs(method, context16, small_body):
    """With live parameters, each method's features and SDF change with exactly the inputs it
    reads: heights for 'ours' only, every pose of its window (all 16 for the TCN, the predicted
    frame's alone for 'pose'); the SDF is finite and the wrong number of poses is refused."""
    model, _ = small_body
    config = ModelConfig(method=method, uv_resolution=16)
    net = AutoAvatar(config)
    n, frames = model.num_vertices, config.pose_frames
    heights = 0.01 * jax.random.normal(jax.random.key(0), (config.history, n))
    poses = 0.2 * jax.random.normal(jax.random.key(1), (frames, 75))
    queries = model.v_template[:: n // 64][:64] + 0.01
    params = perturbed(jit_once(net.init)(jax.random.key(3), context16, heights, poses), 4, 1e-2)
    # One variant per input: the base, heights moved, then each pose's rotations moved in turn
    # (joints 1-23, so the root frame and hence the decoder's geometry stay put).
    bend = jnp.zeros(75).at[6:].set(0.3)
    variants_h = jnp.stack([heights, heights + 0.01] + [heights] * frames)
    variants_p = jnp.stack([poses, poses] + [poses.at[i].add(bend) for i in range(frames)])

    # The parameters and the context are arguments: as constants XLA would fold what it can of the network.
    @jit_once
    def features_and_sdf(params, context, h, p):
        avatar = Avatar(params, context, config)
        features = avatar.features(h, p)
        # Every variant is decoded in the base pose, so the SDF differs only through features.
        return features, avatar.sdf(posed_frame(context, poses[-1], features), queries)

    features, sdf = jax.vmap(features_and_sdf, in_axes=(None, None, 0, 0))(params, context16, variants_h, variants_p)
    assert features.shape == (len(variants_h), n, 64) and sdf.shape == (len(variants_h), 64)
    assert np.isfinite(np.asarray(sdf)).all()
    names = ["heights", *range(frames)]
    for i, name in enumerate(names, start=1):
        reads = name in READS[method]
        feature_change = float(jnp.abs(features[i] - features[0]).max())
        sdf_change = float(jnp.abs(sdf[i] - sdf[0]).max())
        if reads:
            assert feature_change > 1e-5 and sdf_change > 1e-6, (method, name, feature_change, sdf_change)
        else:
            assert feature_change == 0.0 and sdf_change == 0.0, (method, name, feature_change, sdf_change)
    with pytest.raises(ValueError, match="poses per prediction"):
        net.apply(params, context16, heights, poses[:-1], method=AutoAvatar.features)


def test_a_root_rotation_moves_the_sdf_rigidly(context16, small_body):
    """Rotating and translating the root alone moves the body rigidly, and so must the SDF:
    sdf_moved(R q + t) = sdf_rest(q), which needs both the points and the observers' normals
    taken into the root frame (a world-frame normal would change every cosine)."""
    model, _ = small_body
    config = ModelConfig(method="pose", uv_resolution=16)
    n = model.num_vertices
    # Drawn in numpy, posed as one program: op by op, each JAX operation would compile alone.
    rng = np.random.default_rng(0)
    features = jax.device_put(rng.standard_normal((n, 64)).astype(np.float32))
    decoder_params = jit_once(init_decoder, static_argnums=(1, 2))(jax.random.key(1), config.feature_channels,
                                                                   config.decoder_hidden)
    decoder = functools.partial(decode, decoder_params)
    rest = np.zeros(75, np.float32)
    rest[9:] = 0.1 * rng.standard_normal(66)
    rotation = Rotation.from_rotvec([0.5, -1.2, 0.3])
    moved = rest.copy()
    moved[:3], moved[3:6] = (0.2, -0.1, 0.4), rotation.as_rotvec()
    # The rigid motion, read off the posed vertices (any convention of lbs' root would do).
    posed = jit_once(lambda pose: lbs(model, pose).vertices)
    before, after = (np.asarray(posed(p), np.float64) for p in (rest, moved))
    r = rotation.as_matrix()
    t = after.mean(0) - before.mean(0) @ r.T
    np.testing.assert_allclose(after, before @ r.T + t, atol=1e-5)
    queries = before[:: n // 200][:200] + 0.02 * rng.standard_normal((200, 3))
    sdf = jit_once(lambda pose, points: frame_sdf(decoder, posed_frame(context16, pose, features), points,
                                                 config.neighbours))
    expected = np.asarray(sdf(rest, jnp.asarray(queries, jnp.float32)))
    got = np.asarray(sdf(moved, jnp.asarray(queries @ r.T + t, jnp.float32)))
    assert np.std(expected) > 1e-3
    np.testing.assert_allclose(got, expected, atol=2e-5)


def test_avatar_sdf_gradient_and_loss_gradient_equal_autodiff_of_the_sdf(context16, small_body, prior_model):
    """`Avatar.sdf_and_gradient` (the query partials written out, the body prior's on top:
    `additions.finish_sdf_and_partials`) against reverse-mode autodiff of `Avatar.sdf`: the
    SDF, its spatial gradient, and the parameter and feature gradients of the IGR loss; with
    prior_extremities, whose fading of the decoder is a function of the query too. (The
    decoder's forward against a float64 numpy one: tests/test_model_features.py.)"""
    model, _ = small_body
    config, _, params = prior_model
    config = with_additions(config, prior_extremities=True)
    params = perturbed(params, 5, 3e-2)
    n = model.num_vertices
    # Drawn in numpy: a JAX draw of each shape would compile a program.
    rng = np.random.default_rng(0)
    heights = (0.005 * rng.standard_normal((config.history, n))).astype(np.float32)
    poses = (0.2 * rng.standard_normal((config.pose_frames, 75))).astype(np.float32)
    frame = jit_once(Avatar.frame)(Avatar(params, context16, config), heights, poses)
    on_body = np.asarray(model.v_template)[:: n // 96][:96]
    points = np.concatenate([on_body, on_body + 0.03 * rng.standard_normal(on_body.shape)]).astype(np.float32)
    normals = rng.standard_normal((96, 3)).astype(np.float32)

    def reference(params, frame, points):
        return sdf_and_gradient(functools.partial(Avatar(params, context16, config).sdf, frame), points)

    def fast(params, frame, points):
        return Avatar(params, context16, config).sdf_and_gradient(frame, points)

    @jit_once
    def both(params, frame, points, normals):
        def loss_gradient(values_and_gradients):
            def loss(params, features):
                field = functools.partial(values_and_gradients, params, dataclasses.replace(frame, features=features))
                return igr_loss(field, points[:96], normals, points[96:160], points[160:])[0]
            return jax.grad(loss, argnums=(0, 1))(params, frame.features)

        return [(f(params, frame, points), loss_gradient(f)) for f in (reference, fast)]

    outputs = jax.tree_util.tree_map(np.asarray, both(params, frame, points, normals))
    ((expected_sdf, expected_gradient), expected), ((sdf, gradient), got) = outputs
    assert float(np.std(expected_sdf)) > 1e-3
    np.testing.assert_allclose(sdf, expected_sdf, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(gradient, expected_gradient, atol=1e-4 * float(np.abs(expected_gradient).max()))
    for (path, e), g in zip(jax.tree_util.tree_leaves_with_path(expected), jax.tree_util.tree_leaves(got)):
        np.testing.assert_allclose(g, e, atol=1e-4 * float(np.abs(e).max()) + 1e-6, err_msg=jax.tree_util.keystr(path))
    # Every decoder parameter is live, bar the pooling logit's bias: a softmax ignores a shift.
    decoder = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(got[0]["params"]["decoder"])}
    assert all(float(np.abs(v).max()) > 1e-5 for k, v in decoder.items() if k != "['pool_bias']"), decoder.keys()


def test_prior_extremities_keep_head_hands_and_feet_at_the_prior(context16, small_body, prior_model):
    """With prior_extremities, a model whose every layer is live still holds the latest
    heights (times no retention, plus no residual) on head, hands and feet, and decodes the
    untrained model's SDF wherever all neighbours are there; elsewhere it has moved off it."""
    model, _ = small_body
    config = with_additions(prior_model[0], learned_retention=True, prior_extremities=True)
    net = AutoAvatar(config)
    n = model.num_vertices
    latest = 0.01 * (1.0 + 0.5 * jnp.sin(5.0 * model.v_template[:, 0]))
    heights = jnp.zeros((config.history, n)).at[-1].set(latest)
    poses = 0.2 * jax.random.normal(jax.random.key(1), (config.pose_frames, 75))
    untrained = jit_once(net.init)(jax.random.key(0), context16, heights, poses)
    live = perturbed(untrained, 6, 3e-2)
    points = model.v_template + 0.005 * jax.random.normal(jax.random.key(2), model.v_template.shape)

    @jit_once
    def evaluate(params):
        avatar = Avatar(params, context16, config)
        frame = avatar.frame(heights, poses)
        indices = frame_neighbours(frame, points, config.neighbours)
        return frame.features, avatar.sdf(frame, points), context16.extremity[context16.observers][indices]

    (features, sdf, neighbour_mask), (features0, sdf0, _) = evaluate(live), evaluate(untrained)
    observer_extremity = np.asarray(context16.extremity)[np.asarray(context16.observers)]
    on, off = np.all(np.asarray(neighbour_mask) == 1.0, axis=1), np.all(np.asarray(neighbour_mask) == 0.0, axis=1)
    assert on.sum() > 20 and off.sum() > 20
    np.testing.assert_allclose(features[:, -1], 1.0 - observer_extremity)
    observers_on = observer_extremity == 1.0
    np.testing.assert_allclose(features[observers_on, -2], features0[observers_on, -2], atol=1e-7)
    np.testing.assert_allclose(sdf[on], sdf0[on], atol=1e-6)
    moved = np.abs(np.asarray(sdf - sdf0))
    assert np.median(moved[off]) > 1e-3, np.median(moved[off])
    assert np.median(np.abs(np.asarray(features - features0))[~observers_on, -2]) > 1e-4


def test_freeze_extremities(context16):
    mask = context16.extremity
    features = jnp.ones((mask.shape[0], 4))
    frozen = freeze_extremities(features, jnp.zeros_like(features), mask)
    np.testing.assert_allclose(frozen[:, 0], 1.0 - mask)
    assert (mask == 1).any() and (mask == 0).any()


def test_body_prior_starts_at_the_body(context16, small_body, prior_model):
    """With the prior, the untrained SDF is the posed body's own signed distance."""
    model, _ = small_body
    config, _, params = prior_model
    heights = jnp.zeros((config.history, model.num_vertices))
    poses = jnp.zeros((config.pose_frames, 75))
    vertices = np.asarray(model.v_template)
    normals = np.asarray(vertex_normals(model.v_template, model.faces))
    offsets = jnp.array([-0.01, 0.0, 0.01])

    @jit_once
    def at_offsets(params):
        avatar = Avatar(params, context16, config)
        points = vertices[None] + offsets[:, None, None] * normals[None]
        return avatar.sdf(avatar.frame(heights, poses), points.reshape(-1, 3)).reshape(3, -1)

    # Tangent planes of neighbours a few centimetres apart sit a few millimetres off a curved
    # surface; the residual network learns that, the prior only has to be close and monotone.
    medians = np.median(np.asarray(at_offsets(params)), axis=1)
    assert all(abs(m - o) < 4e-3 for m, o in zip(medians, (-0.01, 0.0, 0.01))), medians
    assert 0.7 < (medians[2] - medians[0]) / 0.02 < 1.3


def test_an_untrained_residual_is_skipped_for_the_same_sdf(context16, small_body, prior_model):
    """On the body prior the decoder's output layer starts at zero: the avatar that knows it
    (`with_zero_decoder_known`) gives the very SDF of the one that runs the decoder, by the same
    compiled program as an avatar whose output layer moved and that runs it."""
    model, _ = small_body
    config, _, params = prior_model
    heights = jnp.zeros((config.history, model.num_vertices))
    poses = jnp.zeros((config.pose_frames, 75))
    points = jax.random.normal(jax.random.key(1), (3000, 3)) * 0.1 + jnp.asarray(model.v_template).mean(axis=0)
    avatar = Avatar(params, context16, config)
    known = avatar.with_zero_decoder_known()
    assert bool(known.zero_decoder) and avatar.zero_decoder is None
    sdf = jit_once(lambda avatar: avatar.sdf(avatar.frame(heights, poses), points))
    np.testing.assert_array_equal(sdf(known), sdf(avatar))
    moved = jax.tree_util.tree_map(lambda x: x, params)
    moved["params"]["decoder"] = {**params["params"]["decoder"], "out_bias": jnp.float32(1e-3)}
    moved_known = Avatar(moved, context16, config).with_zero_decoder_known()
    assert not bool(moved_known.zero_decoder)
    traces = sdf._cache_size()
    np.testing.assert_allclose(sdf(moved_known), sdf(known) + 1e-3, atol=1e-6)
    assert sdf._cache_size() == traces


def test_the_body_prior_keeps_a_finger_thin_part_its_own_size():
    """Across a cylinder of a finger's radius (8 mm), sampled by observers 8 mm apart, the far
    side's tangent planes face the other way; a blend that reaches them moves the prior's
    surface out by most of a radius. The default width keeps it within the polygon's own bias."""
    radius, spacing, per_ring = 0.008, 0.008, 8
    angle, z = np.meshgrid(np.linspace(0, 2 * np.pi, per_ring, endpoint=False), np.arange(-10, 11) * spacing,
                           indexing="ij")
    normals = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], -1).reshape(-1, 3)
    observers = radius * normals + np.stack([0 * z, 0 * z, z], -1).reshape(-1, 3)
    k = ModelConfig().neighbours
    tree = scipy.spatial.cKDTree(observers)

    def surface_radius(width, growth, direction):
        rho = np.linspace(0.0, 0.02, 801)
        queries = np.stack([rho * np.cos(direction), rho * np.sin(direction), np.full_like(rho, spacing / 2)], -1)
        distance, cosine = neighbour_geometry(jnp.asarray(queries, jnp.float32), jnp.asarray(observers, jnp.float32),
                                              jnp.asarray(normals, jnp.float32), jnp.asarray(tree.query(queries, k)[1]))
        outside = np.asarray(body_distance(distance, cosine, width, growth)) > 0
        assert outside.any() and not outside[0]
        return rho[np.argmax(outside)]

    directions = (0.0, np.pi / per_ring)  # through an observer column, and between two
    default = [surface_radius(Additions().prior_width, Additions().prior_width_growth, d) for d in directions]
    wide = [surface_radius(0.02, 0.0, d) for d in directions]
    assert max(abs(r - radius) for r in default) < 3e-3, default
    assert min(wide) - radius > 6e-3, wide


def test_the_unet_gradient_is_first_order_at_initialisation(context16, small_body, prior_model):
    """With the prior both the UNet's output convolution and the decoder's last layer start at
    zero; the learned height residual still gives the UNet a non-zero gradient at step 0, on
    its output convolution (its inner layers follow from the first update on)."""
    model, _ = small_body
    config, _, params = prior_model
    heights = jnp.full((config.history, model.num_vertices), 0.004)
    poses = jnp.zeros((config.pose_frames, 75))
    normals = vertex_normals(model.v_template, model.faces)
    points = (model.v_template + 0.006 * normals)[::7]

    def loss(params):
        avatar = Avatar(params, context16, config)
        return jnp.mean(avatar.sdf(avatar.frame(heights, poses), points) ** 2)

    gradient = jit_once(jax.grad(loss))(params)["params"]
    unet = jax.tree_util.tree_leaves(gradient["unet"])
    assert sum(float(jnp.sum(g**2)) for g in unet) > 0.0
    # The decoder's path is second order at step 0: only its last layer moves.
    decoder = {layer: sum(float(jnp.sum(g**2)) for g in jax.tree_util.tree_leaves(leaves))
               for layer, leaves in gradient["decoder"].items()}
    assert decoder["out"] > 0.0 and decoder["first"] == 0.0


@functools.partial(jax.jit, static_argnums=0)
def _reencode(config, params, context, heights, poses):
    """The heights (N,) at which the untrained model's predicted surface re-encodes."""
    avatar = Avatar(params, context, config)
    return avatar.encode(avatar.frame(heights, poses))


def test_calibrated_prior_gives_back_the_heights_it_holds(small_body):
    """Untrained, 'ours' with the prior predicts the last frame's surface and the baselines the
    body: re-encoding their SDFs gives back the latest heights (0 where none was found, the
    body) and zero. A 2 cm blend's tangent planes miss by millimetres, outwards, and need the
    calibration for it; the default blend is close to the nearest plane, whose observer lies
    on the surface, so the re-encoding is close without it. The lines without a crossing (at
    h_min, or inside throughout: in the last sample interval) hold the body, line by line."""
    model, layout = small_body
    n = model.num_vertices
    # A smooth offset field, with two regions without a crossing: the top tenth of the body at
    # h_min, the bottom twentieth inside throughout.
    up = model.v_template[:, 1]
    top, bottom = up > jnp.percentile(up, 90), up < jnp.percentile(up, 5)
    smooth = 0.01 * (1.0 + 0.5 * jnp.sin(5.0 * model.v_template[:, 0]))
    parameters = {}  # the blend width is no parameter: one initialisation a method
    for width in (Additions().prior_width, 0.02):
        config = ModelConfig(uv_resolution=16, additions=Additions(prior_width=width))
        assert not crossed(0.07, config.h_min, config.h_max)
        context = build_context(model, layout, config)
        latest = jnp.where(top, config.h_min, jnp.where(bottom, 0.07, smooth))
        heights = jnp.zeros((config.history, n)).at[-1].set(latest)
        expected = {"ours": jnp.where(top | bottom, 0.0, latest), "pose_dpose": jnp.zeros(n)}
        poses = jnp.zeros((config.pose_frames, 75))
        # The bias is the body's, whatever the method: the wide blend's calibration is checked once.
        methods = ("ours",) if width == 0.02 else tuple(expected)
        for method in methods:
            target = expected[method]
            method_config = dataclasses.replace(config, method=method)
            if method not in parameters:
                net = AutoAvatar(method_config)
                parameters[method] = jit_once(net.init)(jax.random.key(0), context, heights, poses)
            uncalibrated = dataclasses.replace(context, prior_bias=jnp.zeros((2, n)))
            reencoded, reencoded_uncalibrated = (np.asarray(_reencode(method_config, parameters[method], c, heights,
                                                                      poses)) for c in (context, uncalibrated))
            error, error_uncalibrated = (np.median(np.abs(r - target)) for r in (reencoded, reencoded_uncalibrated))
            assert error < 1e-3, (width, method, error)
            if width == 0.02:
                assert float(jnp.mean(context.prior_bias[0])) > 2e-3
                assert error / error_uncalibrated < 0.4, (error, error_uncalibrated)
            else:
                assert error_uncalibrated < 1e-3, (method, error_uncalibrated)
            if method == "ours":
                # Every line of both regions re-encodes as where the history holds the body (0).
                body_there = heights.at[-1].set(target)
                held_body = np.asarray(_reencode(method_config, parameters[method], context, body_there, poses))
                without = np.asarray(top | bottom)
                np.testing.assert_allclose(reencoded[without], held_body[without], atol=1e-6)


def test_learned_retention_starts_at_holding_and_scales_the_held_heights(context16, small_body, prior_model):
    """learned_retention reads one more UNet channel: zero at initialisation, so the untrained
    model offsets the prior by the held heights exactly (the context measures no prior bias
    here); with that channel's output bias at b they are scaled by 2 sigmoid(RETENTION_SLOPE
    tanh(b)), whose slope at b = 0 makes the channel's gradient first order from step 0."""
    model, _ = small_body
    config = with_additions(prior_model[0], learned_retention=True)
    retaining = AutoAvatar(config)
    n = model.num_vertices
    latest = 0.01 * (1.0 + 0.5 * jnp.sin(5.0 * model.v_template[:, 0]))
    heights = jnp.zeros((config.history, n)).at[-1].set(latest)
    poses = jnp.zeros((config.pose_frames, 75))
    params = jit_once(retaining.init)(jax.random.key(0), context16, heights, poses)
    assert params["params"]["unet"]["out_conv"]["bias"].shape == (config.feature_channels + 2,)
    encode = jit_once(lambda params, heights: retaining.apply(params, context16, heights, poses, method="features"))
    np.testing.assert_allclose(encode(params, heights)[:, -1], latest, atol=1e-7)

    bias = 0.02
    scaled = jax.tree_util.tree_map(lambda x: x, params)
    scaled["params"]["unet"]["out_conv"]["bias"] = scaled["params"]["unet"]["out_conv"]["bias"].at[-2].set(bias)
    retention = 2.0 / (1.0 + np.exp(-RETENTION_SLOPE * np.tanh(bias)))
    assert 1.2 < retention < 1.9
    np.testing.assert_allclose(encode(scaled, heights)[:, -1], retention * latest, rtol=1e-5)

    with pytest.raises(ValueError, match="learned_retention .* needs body_prior=True"):
        Additions(body_prior=False, learned_retention=True)


@functools.partial(jit_once, static_argnums=0)
def _features_of_an_untrained_unet(config, params, context, heights, poses):
    """`AutoAvatar.features` of config with the UNet's output replaced by the zeros an untrained
    UNet writes (its output convolution starts at zero), and the UV maps (T,S,S,98) that the
    derivative compressor read on their way into the UNet: every input and addition of the
    model, without compiling a UNet."""
    read = {}

    def untrained_unet(next_fun, args, kwargs, call):
        if call.method_name == "__call__" and call.module.name == "unet":
            return jnp.zeros(args[0].shape[:-1] + (config.unet_output_channels,))
        if call.method_name == "__call__" and call.module.name == "derivative_compressor":
            read["derivatives"] = args[0]
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(untrained_unet):
        features = AutoAvatar(config).apply(params, context, heights, poses, method=AutoAvatar.features)
    return features, read["derivatives"]


def test_the_derivative_scale_scales_the_motion_the_unet_reads(context16, small_body, prior_model):
    """model.additions.derivative_scale reaches the model: the pose derivatives' UV maps that
    the derivative compressor reads on the way into the UNet have their motion parts (vector
    parts of the relative quaternions, the root's derivative) multiplied by it, their real
    parts (each joint's influence, times a w near 1) unchanged."""
    model, _ = small_body
    config, _, params = prior_model
    heights = jnp.zeros((config.history, model.num_vertices))
    poses = 0.1 * jax.random.normal(jax.random.key(1), (config.pose_frames, 75))
    paper, scaled = (np.asarray(_features_of_an_untrained_unet(c, params, context16, heights, poses)[1])
                     for c in (config, with_additions(config, derivative_scale=60.0)))
    real = np.arange(0, 92, 4)
    motion = np.setdiff1d(np.arange(98), real)
    assert paper.shape[-1] == 98 and np.abs(paper[..., motion]).max() > 1e-2
    np.testing.assert_allclose(scaled[..., real], paper[..., real], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(scaled[..., motion], 60.0 * paper[..., motion], rtol=1e-4, atol=1e-6)


def test_the_height_range_decides_which_latest_heights_the_prior_holds(context16, small_body, prior_model):
    """model.h_min and h_max reach the body prior: a latest height is held where it is a
    crossing, inside (h_min, h_max - one of the 4 sample intervals), and the body (0) is held
    elsewhere; widening the range holds lines that the paper's range has no crossing on. The
    features' offset channel against the calibration's linear correction, in numpy."""
    model, _ = small_body
    config, _, params = prior_model
    n = model.num_vertices
    latest = np.resize(np.float32([-0.025, -0.02, 0.01, 0.06, 0.075]), n)
    heights = jnp.zeros((config.history, n)).at[-1].set(latest)
    poses = jnp.zeros((config.pose_frames, 75))
    at_zero, at_calibration = np.asarray(context16.prior_bias)
    held_count = []
    for h_min, h_max in ((-0.02, 0.08), (-0.03, 0.1)):
        ranged = dataclasses.replace(config, h_min=h_min, h_max=h_max)
        features = np.asarray(_features_of_an_untrained_unet(ranged, params, context16, heights, poses)[0])
        held = np.where((latest > h_min) & (latest < h_max - (h_max - h_min) / 4), latest, 0.0)
        bias = at_zero + (at_calibration - at_zero) * held / PRIOR_CALIBRATION_HEIGHT
        np.testing.assert_allclose(features[:, -1], held - bias, atol=1e-6)
        held_count.append(np.count_nonzero(held))
    assert held_count[1] > 3 * held_count[0] > 0, held_count


def _blended_planes(distance, cosine, offsets, width, growth):
    """The body prior's documented blend in numpy: the neighbours' tangent-plane distances d c
    less their offsets, weighted by softmax(-(d - d_0)^2 / (width + growth d_0)^2)."""
    nearest = distance[:, :1]
    logits = -((distance - nearest) ** 2) / (width + growth * nearest) ** 2
    weights = np.exp(logits - logits.max(axis=1, keepdims=True))
    return np.sum(weights * (distance * cosine - offsets), axis=1) / weights.sum(axis=1)


def test_the_sdf_reads_the_configured_neighbours_and_prior_blend(context16, small_body, prior_model):
    """Untrained (the decoder's output layer starts at zero), the SDF is the body prior alone:
    with model.neighbours = 1 the distance to the nearest observer's tangent plane (found here
    with a k-d tree), less that observer's offset; with the default 20 neighbours their planes
    blended over model.additions.prior_width + prior_width_growth d_0, as configured."""
    model, _ = small_body
    config, _, params = prior_model
    n = model.num_vertices
    features = np.zeros((n, config.feature_width), np.float32)
    features[:, -1] = 0.004 * (1.0 + np.sin(7.0 * np.asarray(model.v_template[:, 1])))
    away = jnp.asarray(np.repeat([0.002, 0.01, 0.03, 0.06], n // 4 + 1)[:n:10, None], jnp.float32)
    nearest = dataclasses.replace(config, neighbours=1)
    blends = ((0.005, 0.1), (0.02, 0.0), (0.005, 0.5))
    configs = (nearest, *(with_additions(config, prior_width=w, prior_width_growth=g) for w, g in blends))

    @jit_once
    def frame_and_sdfs(features):
        frame = posed_frame(context16, jnp.zeros(75), features)
        points = frame.vertices[::10] + away * frame.normals[::10]
        indices = frame_neighbours(frame, points, config.neighbours)
        geometry = (*frame_geometry(frame, points, indices), frame.features[indices][..., -1])
        return frame, points, [Avatar(params, context16, c).sdf(frame, points) for c in configs], geometry

    frame, points, (one, *blended), geometry = frame_and_sdfs(jnp.asarray(features))
    root = np.asarray(frame.joint_frames[0])
    local = (np.asarray(points) - root[:3, 3]) @ root[:3, :3]
    observers, observer_normals = np.asarray(frame.observers), np.asarray(frame.observer_normals)
    closest = scipy.spatial.cKDTree(observers).query(local)[1]
    plane = np.einsum("pa,pa->p", local - observers[closest], observer_normals[closest])
    np.testing.assert_allclose(one, plane - np.asarray(frame.features)[closest, -1], atol=1e-6)
    geometry = [np.asarray(g, np.float64) for g in geometry]
    for (width, growth), sdf in zip(blends, blended):
        np.testing.assert_allclose(sdf, _blended_planes(*geometry, width, growth), atol=1e-6)
    # The blends are apart at these points: the test sees each option.
    assert np.abs(blended[0] - blended[1]).max() > 1e-3 and np.abs(blended[0] - blended[2]).max() > 1e-3


def test_a_run_record_written_before_the_additions_nested_loads():
    """An old record's flat addition fields move into model.additions; a record with the
    paper's values (no body prior, dPose x1) becomes the paper's model."""
    record = get_config("quick").to_json()
    assert record["model"]["additions"]["derivative_scale"] == 60.0
    flat = {**{k: v for k, v in record["model"].items() if k != "additions"}, **record["model"]["additions"]}
    old = {**record, "model": flat}
    assert config_from_json(old) == config_from_json(record) == get_config("quick")
    paper = {**flat, "body_prior": False, "learned_retention": False, "prior_extremities": False,
             "derivative_scale": 1.0}
    assert config_from_json({**record, "model": paper}).model.additions is None
    scaled = config_from_json({**record, "model": {**paper, "derivative_scale": 60.0}}).model.additions
    assert scaled == Additions(body_prior=False, derivative_scale=60.0)
    assert get_config("quick", model=dict(additions=None)).model.additions is None
    assert get_config("paper", model=dict(additions=dict(derivative_scale=30.0))).model.additions == Additions(
        derivative_scale=30.0)


def test_a_checkpoint_of_the_earlier_decoder_layout_restores_renamed(tmp_path):
    """A checkpoint whose decoder leaves carry flax's automatic names (written before the
    decoder had its own layout) restores into today's layout, in the parameters and in the
    optimiser's moments alike."""
    def state(decoder):
        tree = {"params": {"decoder": decoder}}
        return TrainState(params=tree, opt_state=({"mu": tree},), step=jnp.ones((), jnp.int32),
                          key=jnp.zeros((2,), jnp.uint32), nonfinite=jnp.zeros((), jnp.int32))

    like = init_decoder(jax.random.key(0), feature_channels=2, hidden=3)
    values = {name: jnp.arange(value.size, dtype=jnp.float32).reshape(value.shape) + 0.5
              for name, value in like.items()}
    earlier = {}
    for name, value in values.items():
        layer, leaf = EARLIER_DECODER_NAMES[name].split(".", 1)
        earlier.setdefault(layer, {})[leaf] = value.reshape(value.shape + (1,)) if name in ("pool", "out") else \
            value.reshape((1,)) if name.endswith(("pool_bias", "out_bias")) else value
    assert set(earlier) == {"Dense_0", "Dense_1", "Dense_2", "Dense_3", "Dense_4", "WeightNorm_0", "WeightNorm_1",
                            "WeightNorm_2"}
    with Checkpoints(tmp_path) as checkpoints:
        checkpoints.save(state(earlier))
        restored = checkpoints.restore(state(jax.tree_util.tree_map(jnp.zeros_like, like)))
    for tree in (restored.params, restored.opt_state[0]["mu"]):
        for name, value in values.items():
            np.testing.assert_array_equal(tree["params"]["decoder"][name], value, err_msg=name)


def test_departures_from_the_original_name_fields_of_the_paper_preset():
    paper = get_config("paper")
    assert DEPARTURES_FROM_ORIGINAL
    for path, why in DEPARTURES_FROM_ORIGINAL.items():
        section, field = path.split(".")
        assert hasattr(getattr(paper, section), field) and why, path
    assert paper.evaluation.warm_bracket > 0.0 and paper.model.height_max_steps == 4
