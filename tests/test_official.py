"""The authors' checkpoint layout: the mapping to and from this project's parameters, and the
modules held to an independent float64 numpy forward of the original network
(`original_network`), at UV 16 with the paper's channel widths."""

import jax
import jax.numpy as jnp
import numpy as np
import original_network
import pytest

from autoavatar_jax import official
from autoavatar_jax.body.uv import from_uv, to_uv
from autoavatar_jax.configs import get_config
from autoavatar_jax.model import features as F
from autoavatar_jax.model import original
from autoavatar_jax.model.autoavatar import AutoAvatar, build_context
from autoavatar_jax.model.avatar import Avatar, rollout, shift_history
from autoavatar_jax.model.frame import frame_geometry, frame_neighbours, posed_frame
from autoavatar_jax.model.heights import signed_heights

from helpers import jit_once

SIZE = 16


@pytest.fixture(scope="module")
def config16():
    return get_config("paper", model=dict(uv_resolution=SIZE)).model


@pytest.fixture(scope="module")
def state16():
    return original_network.random_state_dict(0, SIZE)


@pytest.fixture(scope="module")
def modules16(state16, config16):
    return official.modules(official.to_params(state16, config16), config16)


def test_the_paper_preset_has_the_checkpoints_70_tensors_and_62191143_values():
    shapes = official.expected_shapes()
    assert shapes == original_network.state_dict_shapes(256)
    assert list(shapes) == official.network_keys() and len(shapes) == 70
    assert sum(int(np.prod(s)) for s in shapes.values()) == 62_191_143


def test_to_params_gives_the_models_own_tree_and_from_params_inverts_it(state16, config16, small_body):
    body, layout = small_body
    context = build_context(body, layout, config16)
    heights = jnp.zeros((config16.history, body.num_vertices))
    poses = jnp.zeros((config16.pose_frames, 75))
    model_tree = jax.eval_shape(AutoAvatar(config16).init, jax.random.key(0), context, heights, poses)
    params = official.to_params(state16, config16)
    shape_of = lambda tree: jax.tree_util.tree_map(lambda leaf: leaf.shape, tree)  # noqa: E731
    assert shape_of(params) == shape_of(model_tree)
    back = official.from_params(params)
    assert list(back) == list(state16)
    for key, value in state16.items():
        np.testing.assert_array_equal(back[key], value, err_msg=key)


def test_a_checkpoint_that_does_not_fit_is_refused_naming_the_key(state16, config16):
    with pytest.raises(ValueError, match=r"dynamics_net.local_pose_conv_block.conv1.bias' has shape \(1, 92, 16, 16\)"
                                         r".*expects \(1, 92, 256, 256\)"):
        official.to_params(state16)
    missing = {k: v for k, v in state16.items() if k != "shape_enc_dec.weights_fc.bias"}
    with pytest.raises(ValueError, match="no tensor 'shape_enc_dec.weights_fc.bias'"):
        official.to_params(missing, config16)
    with pytest.raises(ValueError, match="method 'ours' without additions"):
        official.to_params(state16, get_config("quick").model)
    two_frames = get_config("paper", model=dict(uv_resolution=SIZE, history=2)).model
    with pytest.raises(ValueError, match=r"conv_in.conv1.weight' has shape \(131, 131, 3, 3\)"):
        official.to_params(state16, two_frames)


def test_the_unet_equals_the_original_forward_in_its_channel_order(state16, modules16):
    x = np.random.default_rng(1).standard_normal((2, 131, SIZE, SIZE)).astype(np.float32)
    expected = original_network.unet(state16, x)
    got = np.asarray(modules16.unet(x))
    assert got.shape == (2, 64, SIZE, SIZE)
    assert np.abs(expected).max() > 0.3  # the output layer is live, not at its zero init
    np.testing.assert_allclose(got, expected, atol=2e-5)
    # The order matters: the same channels in this project's order give another output.
    ours_order = x[:, official.unet_input_order(3)]
    assert np.abs(np.asarray(modules16.unet(ours_order)) - expected).max() > 1e-2


def test_the_compressors_and_decoder_equal_the_original_forward(state16, modules16):
    rng = np.random.default_rng(2)
    pose = rng.standard_normal((2, 92, SIZE, SIZE)).astype(np.float32)
    derivative = rng.standard_normal((2, 98, SIZE, SIZE)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(modules16.pose_compressor(pose)),
                               original_network.block(state16, "dynamics_net.local_pose_conv_block", pose), atol=2e-5)
    np.testing.assert_allclose(np.asarray(modules16.derivative_compressor(derivative)),
                               original_network.block(state16, "dynamics_net.local_pose_vel_conv_block", derivative),
                               atol=2e-5)
    geometry = np.stack([rng.uniform(-1, 1, (50, 20)), rng.uniform(0.0, 0.1, (50, 20))], axis=-1).astype(np.float32)
    features = rng.uniform(-1, 1, (50, 20, 64)).astype(np.float32)
    expected = original_network.decoder(state16, geometry, features)
    got = np.asarray(modules16.decoder(geometry, features))
    assert got.shape == (50,) and np.std(expected) > 1e-3
    np.testing.assert_allclose(got, expected, atol=1e-5)
    # (cosine, distance) in that order: swapped, the SDF is another one.
    assert np.abs(np.asarray(modules16.decoder(geometry[..., ::-1], features)) - expected).max() > 1e-4


@pytest.fixture(scope="module")
def official16(state16, small_body):
    """The imported parameters as an Avatar with the original's conventions, and one
    evaluation rollout of 2 steps (hold on) with the UNet's maps of both steps."""
    body, layout = small_body
    config = get_config("paper", model=dict(uv_resolution=SIZE, official_conventions=True)).model
    context = build_context(body, layout, config)
    params = official.to_params(state16, config)
    rng = np.random.default_rng(3)
    history = jnp.asarray(0.01 * rng.standard_normal((3, body.num_vertices)), jnp.float32)
    poses = jnp.asarray(0.3 * rng.standard_normal((5, 75)), jnp.float32)
    uv = jit_once(lambda params, h, p: AutoAvatar(config).apply(params, context, h, p, method=AutoAvatar.uv_features))
    first = uv(params, history, poses[:4])
    # The output bias moves the random network's zero level into the height range, so that
    # re-encoding its surfaces has crossings to find.
    @jit_once
    def middle_sdf(params, first):
        frame = posed_frame(context, poses[3], from_uv(context.raster, first))
        return jnp.median(Avatar(params, context, config).sdf(frame, frame.vertices + 0.03 * frame.normals))

    decoder = params["params"]["decoder"]
    decoder["out_bias"] = jax.device_put(np.asarray(decoder["out_bias"]) - np.asarray(middle_sdf(params, first)))
    avatar = Avatar(params, context, config)
    result = jax.jit(lambda h, p: rollout(avatar, p, h, hold_extremities=True))(history, poses)
    second = uv(params, jit_once(shift_history)(history, result.heights[0]), poses[1:])
    frames = [jax.tree_util.tree_map(lambda x, r=r: jax.device_put(np.asarray(x)[r]), result.frames) for r in range(2)]
    return avatar, history, poses, result, frames, np.stack([np.asarray(first), np.asarray(second)])


def test_the_imported_avatar_stacks_its_inputs_as_the_original_does(state16, official16, small_body):
    """The UNet's map of the imported parameters = the numpy forward of the maps stacked in the
    original's order (derivatives oldest first, pose with its quaternion, heights)."""
    body, _ = small_body
    avatar, history, poses, _, _, maps = official16
    context = avatar.context
    nchw = lambda m: np.moveaxis(np.asarray(m, np.float64), -1, -3)  # noqa: E731
    weights, association = body.lbs_weights, context.association

    @jit_once
    def input_maps(poses, history):
        pose_map = to_uv(context.raster, F.localize(original.quaternions(poses[3]), weights, association))
        derivative_maps = to_uv(context.raster, F.derivative_features(poses[:3], poses[1:4], weights, association))
        return pose_map, derivative_maps, to_uv(context.raster, F.height_features(history))

    pose_map, derivative_maps, height_map = input_maps(poses, history)
    stacked = [original_network.block(state16, "dynamics_net.local_pose_vel_conv_block", nchw(derivative_maps))
               .reshape(1, -1, SIZE, SIZE),
               original_network.block(state16, "dynamics_net.local_pose_conv_block", nchw(pose_map)[None]),
               nchw(height_map)[None]]
    expected = original_network.unet(state16, np.concatenate(stacked, axis=1).astype(np.float32))[0]
    assert np.abs(expected).max() > 0.1
    np.testing.assert_allclose(np.moveaxis(maps[0], -1, 0), expected, atol=5e-5)


def test_the_hold_blends_the_uv_maps_and_later_steps_read_the_blend(official16):
    avatar, _, _, _, frames, maps = official16
    context = avatar.context
    mask = np.asarray(to_uv(context.raster, context.extremity[:, None]))
    blend = maps[1] * (1 - mask) + maps[0] * mask
    expected = np.asarray(from_uv(context.raster, jnp.asarray(blend)))[np.asarray(context.observers)]
    assert np.abs(maps[1] - maps[0]).max() > 1e-3
    np.testing.assert_allclose(np.asarray(frames[1].features), expected, atol=2e-6)
    unheld = np.asarray(from_uv(context.raster, jnp.asarray(maps[0])))[np.asarray(context.observers)]
    np.testing.assert_allclose(np.asarray(frames[0].features), unheld, atol=2e-6)


def test_the_rollout_reencodes_the_originals_way_with_its_feet_rule(official16):
    avatar, _, _, result, frames, _ = official16
    frame = frames[0]
    evaluated = jax.jit(lambda p: avatar.sdf(frame, p, evaluation=True))
    expected = original.encode_heights(evaluated, frame.vertices, frame.normals, -0.02, 0.08)
    np.testing.assert_allclose(np.asarray(result.heights[0]), np.asarray(expected), atol=1e-6)
    exact = signed_heights(evaluated, frame.vertices, frame.normals, -0.02, 0.08)
    inside = (result.heights[0] > -0.02 + 1e-6) & (result.heights[0] < 0.06)
    assert float(inside.sum()) > 50  # lines that cross inside the range
    assert float(jnp.abs(result.heights[0] - exact).max()) > 1e-4  # not this project's root find


def test_the_feet_rule_applies_at_evaluation_only(official16, small_body):
    body, _ = small_body
    avatar, _, _, _, frames, _ = official16
    frame = frames[0]
    feet = np.asarray(original.feet_weights(body.lbs_weights)) > 0.5
    points = jnp.asarray(np.asarray(body.v_template)[feet][:200] + np.array([0.0, -0.06, 0.0]), jnp.float32)

    @jit_once
    def both(points):
        plain, evaluated = avatar.sdf(frame, points), avatar.sdf(frame, points, evaluation=True)
        indices = frame_neighbours(frame, points, avatar.config.neighbours)
        distance, cosine = frame_geometry(frame, points, indices)
        weights = original.feet_weights(body.lbs_weights)[avatar.context.observers][indices[:, 0]]
        return plain, evaluated, original.feet_rule(plain, distance, cosine, weights), avatar.sdf_and_gradient(
            frame, points)[0]

    plain, evaluated, expected, trained = both(points)
    np.testing.assert_allclose(np.asarray(evaluated), np.asarray(expected), atol=1e-7)
    assert np.abs(np.asarray(evaluated) - np.asarray(plain)).max() > 0.0
    np.testing.assert_allclose(np.asarray(trained), np.asarray(plain), atol=1e-6)


def test_import_writes_a_run_that_load_run_opens_and_export_gives_the_tensors_back(state16, small_body, tmp_path):
    from autoavatar_jax.official.__main__ import main
    from autoavatar_jax.runs import load_run

    body, layout = small_body
    raster = original.raster(layout, SIZE)
    filled = np.asarray(raster.texel_weights).sum(-1, keepdims=True) > 0
    n = body.num_vertices
    checkpoint = dict(state16)
    checkpoint.update({
        "smpl_model.v_template": np.asarray(body.v_template), "smpl_model.shapedirs": np.asarray(body.shapedirs),
        "smpl_model.posedirs": np.asarray(body.posedirs).reshape(n * 3, -1).T,
        "smpl_model.J_regressor": np.asarray(body.J_regressor), "smpl_model.lbs_weights": np.asarray(body.lbs_weights),
        "smpl_model.faces_tensor": np.asarray(body.faces, np.int64),
        "smpl_model.parents": np.asarray(body.parents, np.int64),
        "geo_fn.pix_to_v": np.where(filled, np.asarray(raster.texel_vertices), -1).astype(np.int64),
        "geo_fn.bary_w": np.asarray(raster.texel_weights), "geo_fn.verts_uv": layout.verts_uv * 2 - 1,
        "geo_fn.faces_uv": layout.faces_uv, "geo_fn.v2uv": original.copy_table(layout),
    })
    path = tmp_path / "dyn_net_097500.pth"
    official.save_state_dict(checkpoint, path)
    indices = np.random.default_rng(7).choice(n, 600, replace=False)
    np.savez(tmp_path / "smpl_resample_idxs.npz", idxs=indices)
    run = tmp_path / "imported"
    assert main(["import", str(path), "--out", str(run), "--observers", str(tmp_path / "smpl_resample_idxs.npz")]) == 0
    avatar, config = load_run(run)
    np.testing.assert_array_equal(np.asarray(avatar.context.observers), np.sort(indices))
    assert config.model.official_conventions and config.model.uv_resolution == SIZE
    np.testing.assert_array_equal(np.asarray(avatar.context.body.v_template), np.asarray(body.v_template))
    np.testing.assert_array_equal(np.asarray(avatar.context.body.posedirs), np.asarray(body.posedirs))
    np.testing.assert_allclose(np.asarray(avatar.context.raster.sample_weights), np.asarray(raster.sample_weights),
                               atol=1e-6)
    np.testing.assert_array_equal(np.asarray(avatar.context.raster.texel_vertices), np.asarray(raster.texel_vertices))
    exported = tmp_path / "exported.pth"
    assert main(["export", str(run), "--out", str(exported)]) == 0
    back = official.load_state_dict(exported)
    assert list(back) == official.network_keys()
    for key in back:
        np.testing.assert_array_equal(back[key], state16[key], err_msg=key)
    assert main(["import", str(path), "--out", str(run)]) == 2  # an existing run is refused
