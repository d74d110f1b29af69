"""UV UNet, untied-bias convs and pose compressors (autoavatar_jax.model.unet).

Parameter counts at the paper configuration (256x256, 131 channels) are checked with
``jax.eval_shape`` only; forward passes run at 32x32 / 48x48 with few channels.
"""

import functools

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from autoavatar_jax.model.unet import (
    Block,
    PoseCompressor,
    UNet,
    UntiedConv,
    count_params,
    upsample2x,
)

from helpers import jit_once

# rbg keys: threefry's initialisation of the paper-width UNet compiles several times slower on
# a CPU (docs/experiments.md).
KEY = jax.random.key(0, impl="rbg")
# A narrow UNet for forward / gradient tests: same topology, few channels.
TINY = dict(down_features=(8, 16, 16, 16, 16), up_features=(16, 16, 16, 8))


@pytest.fixture(scope="module")
def tiny():
    """(model, params, x): the narrow UNet 3 -> 4 initialised once at 32x32."""
    model = UNet(3, 4, **TINY)
    x = jax.random.normal(KEY, (1, 32, 32, 3))
    params = jit_once(model.init)(KEY, x)
    return model, params, x


@pytest.fixture(scope="module")
def tiny_grad(tiny):
    """jit-compiled gradient of mean((UNet(x) - target)^2) w.r.t. the params (compiled once)."""
    model, _, x = tiny

    def loss(p, target):
        return jnp.mean((model.apply(p, x) - target) ** 2)

    return jit_once(loss), jit_once(jax.grad(loss))


def _perturbed(params, scale=0.3):
    """Copy of ``params`` whose zero output conv is replaced by a random one."""
    params = jax.tree_util.tree_map(lambda a: a, params)
    k = params["params"]["out_conv"]["kernel"]
    params["params"]["out_conv"]["kernel"] = scale * jax.random.normal(
        jax.random.key(2, impl="rbg"), k.shape
    )
    return params


def _shapes(model, shape):
    return jax.eval_shape(model.init, KEY, jax.ShapeDtypeStruct(shape, jnp.float32))


# ---------------------------------------------------------------------------- parameter counts


def test_unet_param_count_paper_config():
    params = _shapes(UNet(131, 64), (1, 256, 256, 131))
    assert count_params(params) == 45_470_481
    # The output layer is a plain 1x1 conv with an ordinary per-channel bias.
    out = params["params"]["out_conv"]
    assert out["kernel"].shape == (1, 1, 64, 64)
    assert out["bias"].shape == (64,)


@pytest.mark.parametrize("channels, expected", [(92, 8_140_816), (98, 8_535_556)])
def test_pose_compressor_param_count(channels, expected):
    assert expected == channels * channels + channels * 65536 + 2 * channels * 32 + 32 * 65536
    params = _shapes(PoseCompressor(channels), (1, 256, 256, channels))
    assert count_params(params) == expected


def test_count_params_on_arrays():
    tree = {"a": jnp.zeros((2, 3)), "b": [jnp.zeros(4), {"c": jnp.zeros((1, 1, 5))}]}
    assert count_params(tree) == 6 + 4 + 5


# ---------------------------------------------------------------------------- resolutions


def test_untied_bias_shapes_follow_resolution():
    s = 48
    p = _shapes(UNet(5, 8), (2, s, s, 5))["params"]
    # in-block at S, down_i output at S / 2^i, up_i output at S / 2^(4 - i).
    assert p["in_block"]["conv1"]["bias"].shape == (s, s, 5)
    assert p["in_block"]["conv2"]["bias"].shape == (s, s, 64)
    for i, (f_in, f_out) in enumerate([(64, 128), (128, 256), (256, 256), (256, 256)], start=1):
        r_in, r_out = s // 2 ** (i - 1), s // 2**i
        assert p[f"down{i}"]["conv1"]["bias"].shape == (r_in, r_in, f_in)
        assert p[f"down{i}"]["conv2"]["bias"].shape == (r_out, r_out, f_out)
        assert p[f"down{i}"]["skip"]["kernel"].shape == (1, 1, f_in, f_out)
    for i, (f_in, f_out) in enumerate([(256, 256), (256, 256), (256, 128), (128, 64)], start=1):
        r = s // 2 ** (4 - i)
        assert p[f"up{i}"]["conv1"]["bias"].shape == (r, r, f_out)
        assert p[f"up{i}"]["conv1"]["conv"]["kernel"].shape == (3, 3, f_in, f_out)
        assert p[f"up{i}"]["conv2"]["bias"].shape == (r, r, f_out)
        assert p[f"up{i}"]["skip"]["kernel"].shape == (1, 1, f_in, f_out)


def test_intermediate_resolutions(tiny):
    model, params, x = tiny
    s = x.shape[1]
    _, state = jit_once(
        lambda p, x: model.apply(
            p, x, capture_intermediates=lambda mdl, _: isinstance(mdl, Block)
        )
    )(params, x)
    inter = state["intermediates"]
    res = lambda name: inter[name]["__call__"][0].shape[1]
    assert res("in_block") == s
    assert [res(f"down{i}") for i in range(1, 5)] == [s // 2, s // 4, s // 8, s // 16]
    assert [res(f"up{i}") for i in range(1, 5)] == [s // 8, s // 4, s // 2, s]


@pytest.mark.parametrize("s", [40, 24, 8])
def test_resolution_not_divisible_by_16_raises(s):
    with pytest.raises(ValueError, match=rf"{s}x{s}.*divisible by 16"):
        UNet(3, 4, **TINY).init(KEY, jnp.zeros((1, s, s, 3)))


def test_wrong_resolution_after_init_fails(tiny):
    model, params, _ = tiny
    # The untied biases were made for 32x32: flax names the parameter and both shapes.
    with pytest.raises(flax.errors.ScopeParamShapeError, match=r"bias.*\(48, 48, 3\).*\(32, 32, 3\)"):
        model.apply(params, jnp.zeros((1, 48, 48, 3)))


# ---------------------------------------------------------------------------- forward


@pytest.mark.parametrize("s, widths", [(32, {}), (48, TINY)])
def test_output_shape_and_zero_at_init(s, widths):
    model = UNet(6, 64, **widths)  # paper (or narrow) widths, few input channels, small map
    x = jax.random.normal(KEY, (2, s, s, 6))
    params = jit_once(model.init)(KEY, x)
    y = jit_once(model.apply)(params, x)
    assert y.shape == (2, s, s, 64)
    assert np.all(np.asarray(y) == 0.0)


def test_unbatched_input(tiny):
    model, params, xb = tiny
    params = _perturbed(params)  # a non-zero output makes the comparison meaningful
    x = xb[0]
    apply = jit_once(model.apply)
    y = apply(params, x)
    yb = apply(params, x[None])
    assert np.any(np.asarray(y) != 0)
    assert y.shape == (32, 32, 4)
    np.testing.assert_allclose(np.asarray(y), np.asarray(yb[0]), rtol=1e-6, atol=1e-6)

    pc = PoseCompressor(5)
    z = jnp.ones((8, 8, 5))
    pp = pc.init(KEY, z)
    assert pc.apply(pp, z).shape == (8, 8, 32)
    assert pc.apply(pp, z[None]).shape == (1, 8, 8, 32)


def test_block_shapes():
    # Shapes only: traced abstractly, nothing is compiled.
    x = jax.ShapeDtypeStruct((2, 16, 16, 4), jnp.float32)
    for kwargs, shape in [({}, (2, 16, 16, 6)), ({"down": True}, (2, 8, 8, 6)), ({"up": True}, (2, 32, 32, 6))]:
        blk = Block(4, 6, **kwargs)
        p = jax.eval_shape(blk.init, KEY, x)
        assert jax.eval_shape(blk.apply, p, x).shape == shape
    blk = Block(4, 6, down=True)
    p = jax.eval_shape(blk.init, KEY, x)["params"]
    assert p["conv1"]["conv"]["kernel"].shape == (3, 3, 4, 4)  # in -> in
    assert p["conv2"]["conv"]["kernel"].shape == (3, 3, 4, 6)  # in -> out
    blk = Block(4, 6, up=True)
    p = jax.eval_shape(blk.init, KEY, x)["params"]
    assert p["conv1"]["conv"]["kernel"].shape == (3, 3, 4, 6)  # in -> out
    assert p["conv2"]["conv"]["kernel"].shape == (3, 3, 6, 6)  # out -> out


def test_one_adam_step_makes_output_nonzero_and_bounded(tiny, tiny_grad):
    model, params, x = tiny
    loss, grad = tiny_grad
    target = 0.5 * jnp.ones((1, 32, 32, 4))
    opt = optax.adam(1e-2)
    state = opt.init(params)
    assert float(loss(params, target)) == pytest.approx(0.25)  # tanh(0) = 0 vs 0.5

    @jit_once
    def adam_step(params, grads, state):
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    params, state = adam_step(params, grad(params, target), state)
    y = np.asarray(jit_once(model.apply)(params, x))
    assert np.any(y != 0.0)
    assert np.all(np.abs(y) < 1.0)
    assert float(loss(params, target)) < 0.25


# ---------------------------------------------------------------------------- untied bias


def test_untied_bias_varies_per_texel():
    conv = UntiedConv(3, 3)
    x = jnp.zeros((1, 8, 8, 2))
    params = conv.init(KEY, x)
    assert params["params"]["bias"].shape == (8, 8, 3)
    assert np.all(np.asarray(params["params"]["bias"]) == 0.0)
    pattern = jnp.arange(8 * 8 * 3, dtype=jnp.float32).reshape(8, 8, 3)
    params["params"]["bias"] = pattern
    y = conv.apply(params, x)
    np.testing.assert_array_equal(np.asarray(y[0]), np.asarray(pattern))

    strided = UntiedConv(3, 3, stride=2)
    p = strided.init(KEY, x)
    assert p["params"]["bias"].shape == (4, 4, 3)
    assert "bias" not in p["params"]["conv"]  # no tied per-channel bias


def test_strided_conv_is_centred_like_pytorch():
    # A 3x3 stride-2 conv with a kernel that picks the centre tap must sample texels 0, 2, 4,
    # ... (PyTorch padding=1), i.e. the same texels as the stride-2 1x1 skip.
    conv = UntiedConv(1, 3, stride=2)
    x = jnp.arange(64, dtype=jnp.float32).reshape(1, 8, 8, 1)
    p = conv.init(KEY, x)
    k = np.zeros((3, 3, 1, 1), np.float32)
    k[1, 1] = 1.0
    p["params"]["conv"]["kernel"] = jnp.asarray(k)
    y = conv.apply(p, x)
    np.testing.assert_array_equal(np.asarray(y), np.asarray(x[:, ::2, ::2]))


# ---------------------------------------------------------------------------- upsampling


def _torch_bilinear_up2(a):
    """numpy transcription of PyTorch bilinear, align_corners=False, scale 2, (H, W) arrays."""

    def axis_weights(n):
        out = 2 * n
        src = np.maximum((np.arange(out) + 0.5) / 2.0 - 0.5, 0.0)
        i0 = np.floor(src).astype(int)
        i1 = np.minimum(i0 + 1, n - 1)
        l1 = src - i0
        m = np.zeros((out, n))
        m[np.arange(out), i0] += 1 - l1
        m[np.arange(out), i1] += l1
        return m

    return axis_weights(a.shape[0]) @ a @ axis_weights(a.shape[1]).T


def test_bilinear_upsampling_matches_pytorch_align_corners_false():
    a, b, c, d = 1.0, 2.0, 3.0, 5.0
    x = jnp.array([[a, b], [c, d]]).reshape(1, 2, 2, 1)
    row = lambda p, q: [p, 0.75 * p + 0.25 * q, 0.25 * p + 0.75 * q, q]
    top, bot = np.array(row(a, b)), np.array(row(c, d))
    expected = np.stack(row(top, bot))  # separable: rows then columns
    y = np.asarray(upsample2x(x))[0, :, :, 0]
    np.testing.assert_allclose(y, expected, rtol=1e-6)
    np.testing.assert_allclose(expected, _torch_bilinear_up2(np.array([[a, b], [c, d]])))

    r = np.asarray(jax.random.normal(KEY, (3, 5)))
    y = np.asarray(upsample2x(jnp.asarray(r)[None, :, :, None]))[0, :, :, 0]
    np.testing.assert_allclose(y, _torch_bilinear_up2(r), rtol=1e-5, atol=1e-6)


def test_upsample_matches_jax_image_resize():
    x = jax.random.normal(KEY, (2, 4, 6, 3))
    ref = jax.image.resize(x, (2, 8, 12, 3), method="bilinear")
    np.testing.assert_allclose(np.asarray(upsample2x(x)), np.asarray(ref), rtol=1e-5, atol=1e-6)
    one = jnp.full((1, 1, 1, 2), 3.0)  # a single texel stays constant
    np.testing.assert_allclose(np.asarray(upsample2x(one)), 3.0)


# ---------------------------------------------------------------------------- gradients


def test_gradients_reach_all_params(tiny, tiny_grad):
    _, params, _ = tiny
    _, grad = tiny_grad
    target = jax.random.normal(jax.random.key(1, impl="rbg"), (1, 32, 32, 4))
    # At init the zero output conv blocks every gradient except its own.
    g0 = grad(params, target)["params"]
    assert np.any(np.asarray(g0["out_conv"]["kernel"]) != 0)
    assert np.all(np.asarray(g0["in_block"]["conv1"]["conv"]["kernel"]) == 0)

    grads = grad(_perturbed(params), target)
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        g = np.asarray(g)
        name = jax.tree_util.keystr(path)
        assert np.all(np.isfinite(g)), name
        assert np.mean(g != 0) > 0.5, name


# ---------------------------------------------------------------------------- values


def _numpy_conv(x, kernel, stride):
    """Cross-correlation of an (H, W, Ci) map with a (k, k, Ci, Co) kernel, zero padding k // 2
    on every side (PyTorch's padding=k//2), in float64."""
    k = kernel.shape[0]
    pad = k // 2
    padded = np.pad(x, ((pad, pad), (pad, pad), (0, 0)))
    h_out, w_out = -(-x.shape[0] // stride), -(-x.shape[1] // stride)
    out = np.zeros((h_out, w_out, kernel.shape[-1]))
    for a in range(k):
        for b in range(k):
            taps = padded[a : a + stride * h_out : stride, b : b + stride * w_out : stride]
            out += taps @ kernel[a, b]
    return out


def _numpy_block(p, x, down=False, up=False):
    leaky = lambda v: np.where(v > 0, v, 0.2 * v)  # noqa: E731
    if up:
        x = np.stack([_torch_bilinear_up2(x[..., c]) for c in range(x.shape[-1])], axis=-1)
    stride = 2 if down else 1
    h = leaky(_numpy_conv(x, p["conv1"]["conv"]["kernel"], 1) + p["conv1"]["bias"])
    h = leaky(_numpy_conv(h, p["conv2"]["conv"]["kernel"], stride) + p["conv2"]["bias"])
    return h + x[::stride, ::stride] @ p["skip"]["kernel"][0, 0]


def _numpy_unet(p, x):
    """An independent float64 forward of the UNet's topology: an input block, four stride-2
    blocks, four upsampling blocks each plus the skip of its resolution, tanh of a 1x1 conv."""
    y = _numpy_block(p["in_block"], x)
    skips = [y]
    for i in range(1, 5):
        y = _numpy_block(p[f"down{i}"], y, down=True)
        skips.append(y)
    for i in range(1, 5):
        y = _numpy_block(p[f"up{i}"], y, up=True) + skips[4 - i]
    return np.tanh(y @ p["out_conv"]["kernel"][0, 0] + p["out_conv"]["bias"])


def test_unet_values_match_an_independent_forward(tiny):
    """Every parameter random (untied biases and the output layer included): the output equals
    a numpy transcription of the architecture, so dropping a skip, another LeakyReLU slope,
    another upsampling or padding would all show."""
    model, params, x = tiny
    rng = np.random.default_rng(7)
    # Kernels at a fan-in scale, so that 14 convolutions deep the output is not saturated.
    random = jax.tree_util.tree_map(
        lambda leaf: jnp.asarray(rng.standard_normal(leaf.shape)
                                 * (0.1 if leaf.ndim < 4 else 0.5 / np.sqrt(np.prod(leaf.shape[:-1]))), jnp.float32),
        params,
    )
    y = np.asarray(jit_once(model.apply)(random, x))[0]
    as_numpy = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), random)["params"]
    expected = _numpy_unet(as_numpy, np.asarray(x[0], np.float64))
    assert np.std(expected) > 0.05 and np.median(np.abs(expected)) < 0.8  # neither flat nor saturated
    np.testing.assert_allclose(y, expected, atol=1e-5)


def test_cpu_workarounds_on_and_off_agree():
    """A one-level UNet with `autoavatar_jax.cpu`'s gradients and with XLA's own: the same
    parameter tree, forward outputs and parameter gradients to float32 rounding, every
    parameter random so that each gradient is non-trivial; the two are different programs
    (only the workarounds' trace holds custom-gradient calls)."""
    widths = dict(down_features=(4, 8), up_features=(4,))
    models = {on: UNet(3, 4, **widths, cpu_workarounds=on) for on in (True, False)}
    x = jax.random.normal(KEY, (2, 8, 8, 3))
    target = jax.random.normal(jax.random.key(5, impl="rbg"), (2, 8, 8, 4))
    shapes = {on: _shapes(model, x.shape) for on, model in models.items()}
    assert jax.tree_util.tree_structure(shapes[True]) == jax.tree_util.tree_structure(shapes[False])
    rng = np.random.default_rng(3)
    params = jax.tree_util.tree_map(
        lambda leaf: jnp.asarray(rng.standard_normal(leaf.shape)
                                 * (0.1 if len(leaf.shape) < 4 else 0.5 / np.sqrt(np.prod(leaf.shape[:-1]))),
                                 jnp.float32),
        shapes[True],
    )

    def loss(model, p):
        output = model.apply(p, x)
        return jnp.mean((output - target) ** 2), output

    results = {on: jit_once(jax.grad(functools.partial(loss, model), has_aux=True))(params)
               for on, model in models.items()}
    (gradient_on, output_on), (gradient_off, output_off) = results[True], results[False]
    assert np.std(output_off) > 0.05
    np.testing.assert_allclose(output_on, output_off, rtol=1e-5, atol=1e-6)
    for on, off in zip(jax.tree_util.tree_leaves(gradient_on), jax.tree_util.tree_leaves(gradient_off)):
        assert np.abs(off).max() > 0
        np.testing.assert_allclose(on, off, rtol=1e-4, atol=1e-5 * np.abs(off).max())
    traced = {on: str(jax.make_jaxpr(model.apply)(params, x)) for on, model in models.items()}
    assert "custom_vjp_call" in traced[True] and "custom_vjp_call" not in traced[False]
