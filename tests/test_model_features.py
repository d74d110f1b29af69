import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from autoavatar_jax.body.model import SMPL_PARENTS
from autoavatar_jax.body.observers import joint_association
from autoavatar_jax.model import features as F
from autoavatar_jax.model.decoder import (
    GEOMETRY_CHANNELS,
    decode,
    decode_projected,
    decode_projected_with_partials,
    decoder_weights,
    fourier_encode,
    init_decoder,
    neighbour_geometry,
    project_features,
    softplus,
    softplus_and_slope,
)
from autoavatar_jax.model.losses import LossWeights, igr_loss, sdf_and_gradient
from autoavatar_jax.model.neighbours import knn

from helpers import jit_once, perturbed


@functools.partial(jit_once, static_argnums=1)
def random_poses(key, shape):
    return 0.4 * jax.random.normal(key, shape + (75,))


# The model's functions as one program a call: op by op, each operation would compile on its own.
quaternions, pose_derivative, pose_features = (jit_once(f) for f in (F.quaternions, F.pose_derivative,
                                                                      F.pose_features))
derivative_features = jit_once(F.derivative_features, static_argnames="scale")
decode_once = jit_once(decode)


@jit_once
def neighbours(queries, observers, normals):
    """The 20 nearest observers of each query and their distances and cosines (`decoder`)."""
    idx = knn(queries, observers, 20)
    return (idx, *neighbour_geometry(queries, observers, normals, idx))


def test_quaternions_and_derivatives_match_scipy():
    poses = np.asarray(random_poses(jax.random.key(0), (2,)))
    quats = np.asarray(quaternions(jnp.asarray(poses)))
    assert quats.shape == (2, 24, 4)
    expected = Rotation.from_rotvec(poses[0, 3:].reshape(24, 3)).as_quat(scalar_first=True)
    expected *= np.sign(expected[:, :1])
    np.testing.assert_allclose(quats[0], expected, atol=1e-5)
    relative, root = pose_derivative(jnp.asarray(poses[0]), jnp.asarray(poses[1]))
    r0 = Rotation.from_rotvec(poses[0, 3:].reshape(24, 3))
    r1 = Rotation.from_rotvec(poses[1, 3:].reshape(24, 3))
    expected = (r1 * r0.inv()).as_quat(scalar_first=True)
    expected *= np.sign(expected[:, :1])
    np.testing.assert_allclose(relative, expected, atol=1e-5)
    np.testing.assert_allclose(root[:3], poses[1, :3] - poses[0, :3], atol=1e-6)
    np.testing.assert_allclose(root[3:], (r1[0] * r0[0].inv()).as_rotvec(), atol=1e-5)


def test_localised_features_follow_the_one_ring():
    w = np.zeros((3, 24), np.float32)
    w[0, 18] = 1.0  # left elbow only
    w[1, 0] = 1.0  # pelvis only
    w[2, 16], w[2, 18] = 0.5, 0.5
    association = joint_association(SMPL_PARENTS)
    poses = random_poses(jax.random.key(1), ())
    feats = np.asarray(pose_features(poses, jnp.asarray(w), jnp.asarray(association)))
    assert feats.shape == (3, 92)
    quats = np.asarray(quaternions(poses))
    per_joint = feats.reshape(3, 23, 4)
    # The elbow vertex sees the elbow (joint 18) and its child, the wrist (joint 20).
    nonzero = set(np.nonzero(np.abs(per_joint[0]).sum(axis=1))[0] + 1)
    assert nonzero == {18, 20}
    np.testing.assert_allclose(per_joint[0, 17], quats[18], atol=1e-6)
    # The pelvis vertex sees the pelvis's children: both hips and spine1.
    assert set(np.nonzero(np.abs(per_joint[1]).sum(axis=1))[0] + 1) == {1, 2, 3}
    # The elbow's column holds the elbow and its parent, the shoulder: 0.5 + 0.5.
    np.testing.assert_allclose(per_joint[2, 17], quats[18], atol=1e-6)
    np.testing.assert_allclose(per_joint[2, 15], 0.5 * quats[16], atol=1e-6)  # shoulder: 0.5 itself
    np.testing.assert_allclose(per_joint[2, 17 + 2], 0.5 * quats[20], atol=1e-6)  # wrist via elbow
    derivative = derivative_features(poses, poses * 0.9, jnp.asarray(w), jnp.asarray(association))
    assert derivative.shape == (3, 98)
    np.testing.assert_allclose(derivative[0, 92:], derivative[1, 92:])  # root part unlocalised


def test_the_derivative_scale_multiplies_what_moves_and_keeps_the_real_parts():
    rng = np.random.default_rng(3)
    w = rng.dirichlet(np.ones(24), size=5).astype(np.float32)
    association = jnp.asarray(joint_association(SMPL_PARENTS))
    previous = rng.normal(scale=0.3, size=(2, 75)).astype(np.float32)
    current = previous + rng.normal(scale=0.01, size=(2, 75)).astype(np.float32)
    paper = np.asarray(derivative_features(previous, current, jnp.asarray(w), association))
    scaled = np.asarray(derivative_features(previous, current, jnp.asarray(w), association, scale=60.0))
    influence = w @ np.asarray(association)
    real = np.arange(0, 92, 4)
    # The localised real parts are each joint's influence times a quaternion's w, near 1.
    np.testing.assert_allclose(scaled[..., real], paper[..., real], rtol=1e-6)
    assert np.all(paper[..., real] <= influence[None] + 1e-6) and np.all(paper[..., real] >= 0.99 * influence[None])
    motion = np.setdiff1d(np.arange(98), real)
    np.testing.assert_allclose(scaled[..., motion], 60.0 * paper[..., motion], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(paper[..., 92:95], np.broadcast_to((current - previous)[:, None, :3], (2, 5, 3)),
                               rtol=1e-5)


def test_height_features_and_log_compression():
    history = jnp.array([[0.0, 0.01], [0.002, 0.01], [0.001, 0.03]])
    feats = np.asarray(F.height_features(history))
    assert feats.shape == (2, 3)
    np.testing.assert_allclose(feats[0], [np.log(3.0) * 0.25, -np.log(2.0) * 0.25, 0.02], atol=1e-6)
    np.testing.assert_allclose(feats[1], [0.0, np.log(21.0) * 0.25, 0.6], atol=1e-6)
    grad = jax.grad(lambda x: F.log_compress(x).sum())(jnp.array([0.0, 1e-3, -1e-3]))
    assert np.isfinite(grad).all()
    np.testing.assert_allclose(grad[1:], 250.0 / 2.0, rtol=1e-5)


def test_root_frame_removes_the_global_placement():
    frames = jnp.eye(4)[None].repeat(24, 0)
    rotation = Rotation.from_rotvec([0.3, -1.0, 0.2]).as_matrix()
    frames = frames.at[0, :3, :3].set(jnp.asarray(rotation, jnp.float32)).at[0, :3, 3].set(jnp.array([1.0, 2.0, 3.0]))
    local = jnp.array([[0.1, 0.2, 0.3], [-0.5, 0.0, 0.4]])
    world = local @ jnp.asarray(rotation, jnp.float32).T + jnp.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(F.to_root_frame(world, frames), local, atol=1e-6)


@pytest.fixture(scope="module")
def cloud_decoder():
    """Decoder parameters (paper widths) with a random output layer over 64 observers of a
    0.2 m cloud; sdf(params, queries, observers, normals) -> (P,)."""
    observers = jax.random.normal(jax.random.key(3), (64, 3)) * 0.2
    normals = observers / jnp.linalg.norm(observers, axis=1, keepdims=True)
    features = jax.random.normal(jax.random.key(4), (64, 64))

    def sdf(params, q, obs, nrm):
        idx = knn(q, obs, 20)
        d, c = neighbour_geometry(q, obs, nrm, idx)
        return decode(params, features[idx], d, c)

    params = init_decoder(jax.random.key(0), 64, 128)
    return params, sdf, observers, normals, features


def test_decoder_initialisation():
    """Fixed keys and shapes; weight-normalised kernels applied as stored (unit columns, unit
    scales); zero biases; the output layer zero when it is a residual on a prior."""
    params = init_decoder(jax.random.key(0), feature_channels=10, hidden=16)
    shapes = {name: value.shape for name, value in params.items()}
    assert shapes == {"first": (GEOMETRY_CHANNELS + 10, 16), "first_scale": (16,), "first_bias": (16,),
                      "hidden": (16, 16), "hidden_scale": (16,), "hidden_bias": (16,), "pool": (16,),
                      "pool_bias": (), "head": (16, 16), "head_scale": (16,), "head_bias": (16,), "out": (16,),
                      "out_bias": ()}
    weights = decoder_weights(params)
    np.testing.assert_allclose(np.concatenate([weights.geometry, weights.features]), params["first"], rtol=1e-6)
    np.testing.assert_allclose(weights.head, params["head"], rtol=1e-6)
    for name in ("first", "hidden", "head"):
        np.testing.assert_allclose(np.linalg.norm(params[name], axis=0), 1.0, rtol=1e-5)
        np.testing.assert_array_equal(params[f"{name}_scale"], 1.0)
        np.testing.assert_array_equal(params[f"{name}_bias"], 0.0)
    assert float(jnp.std(params["out"])) > 0.1 and float(jnp.std(params["pool"])) > 0.1
    residual = init_decoder(jax.random.key(0), feature_channels=10, hidden=16, zero_output=True)
    np.testing.assert_array_equal(residual["out"], 0.0)
    np.testing.assert_array_equal(residual["first"], params["first"])


def test_decoder_is_rotation_invariant(cloud_decoder):
    params, sdf, observers, normals, _ = cloud_decoder
    queries = jax.random.normal(jax.random.key(5), (32, 3)) * 0.3
    rotation = jnp.asarray(Rotation.from_rotvec([0.4, 1.1, -0.3]).as_matrix(), jnp.float32)
    sdf = jit_once(sdf)
    np.testing.assert_allclose(
        sdf(params, queries, observers, normals),
        sdf(params, queries @ rotation.T, observers @ rotation.T, normals @ rotation.T), atol=1e-5,
    )


def test_decoder_ignores_the_order_of_the_neighbours(cloud_decoder):
    params, _, observers, normals, features = cloud_decoder
    queries = jax.random.normal(jax.random.key(6), (16, 3)) * 0.3
    idx, d, c = neighbours(queries, observers, normals)
    order = np.random.default_rng(7).permutation(20)
    read = np.asarray(features)[np.asarray(idx)]
    values = decode_once(params, read, d, c)
    shuffled = decode_once(params, read[:, order], d[:, order], c[:, order])
    np.testing.assert_allclose(values, shuffled, rtol=1e-5, atol=1e-6)
    # ... while the features it reads do matter.
    assert np.abs(np.asarray(decode_once(params, -read, d, c) - values)).max() > 1e-3


def test_decoder_gradients_match_finite_differences(cloud_decoder):
    """Away from queries whose neighbour set a small step changes, the SDF is smooth: its
    gradient matches central differences at check_grads' float32 tolerance."""
    params, sdf, observers, normals, _ = cloud_decoder
    queries = np.asarray(jax.random.normal(jax.random.key(8), (400, 3)) * 0.3)
    distance = np.sort(np.linalg.norm(queries[:, None] - np.asarray(observers)[None], axis=-1), axis=1)
    stable = queries[distance[:, 20] - distance[:, 19] > 0.01][:24]
    assert len(stable) == 24
    check_grads(jax.jit(lambda q: sdf(params, q, observers, normals)), (jnp.asarray(stable),), order=1,
                modes=["rev", "fwd"])


def numpy_decoder(params: dict, features, distance, cosine):
    """An independent float64 forward of the decoder: (P,k,C) features, (P,k) distances and
    cosines -> (P,). Fourier features, weight norm, Softplus(beta=100, threshold=20), softmax
    pooling over the k neighbours, the head."""
    p = {name: np.asarray(value, np.float64) for name, value in params.items()}
    x = np.stack([cosine, distance], axis=-1).astype(np.float64)
    encoded = [x]
    for frequency in (1.0, 2.0, 4.0, 8.0):
        encoded += [np.sin(frequency * x), np.cos(frequency * x)]
    x = np.concatenate(encoded + [np.asarray(features, np.float64)], axis=-1)

    def normalised(name):
        kernel = p[name]
        return p[f"{name}_scale"] * kernel / np.sqrt(np.sum(kernel**2, axis=0) + 1e-12)

    def softplus(y):
        return np.where(100.0 * y > 20.0, y, np.log1p(np.exp(np.minimum(100.0 * y, 20.0))) / 100.0)

    x = softplus(x @ normalised("first") + p["first_bias"])
    x = softplus(x @ normalised("hidden") + p["hidden_bias"])
    logits = x @ p["pool"] + p["pool_bias"]
    pooling = np.exp(logits - logits.max(axis=-1, keepdims=True))
    pooling /= pooling.sum(axis=-1, keepdims=True)
    pooled = np.einsum("pk,pkc->pc", pooling, x)
    return softplus(pooled @ normalised("head") + p["head_bias"]) @ p["out"] + p["out_bias"]


def test_decoder_equals_a_float64_numpy_forward(cloud_decoder):
    """The decoder (weights normalised once, the first layer's feature rows applied per
    observer) against an independent float64 forward, with every parameter perturbed so that
    the weight-norm scales, biases and the output layer all matter."""
    params, _, observers, normals, features = cloud_decoder
    params = perturbed(params, 11, 0.05)
    queries = jax.random.normal(jax.random.key(12), (48, 3)) * 0.3
    idx, d, c = neighbours(queries, observers, normals)
    read = np.asarray(features)[np.asarray(idx)]
    reference = numpy_decoder(params, read, d, c)
    assert np.std(reference) > 1e-2
    np.testing.assert_allclose(decode_once(params, read, d, c), reference, rtol=1e-4, atol=1e-5)

    @jit_once
    def projected_decode(params, d, c):
        weights = decoder_weights(params)
        return decode_projected(weights, project_features(weights, features)[idx], d, c)

    np.testing.assert_allclose(projected_decode(params, d, c), reference, rtol=1e-4, atol=1e-5)


def test_decoder_partials_match_central_differences_in_float64(cloud_decoder):
    """`decode_projected_with_partials`' written-out partials in each neighbour's distance and
    cosine against central differences of the float64 numpy forward (each query's SDF reads
    its own row only, so one step moves neighbour j of every query at once)."""
    params, _, observers, normals, features = cloud_decoder
    params = perturbed(params, 13, 0.05)
    queries = jax.random.normal(jax.random.key(14), (16, 3)) * 0.3
    idx, *geometry = neighbours(queries, observers, normals)
    d, c = (np.asarray(a, np.float64) for a in geometry)
    neighbour_features = np.asarray(features, np.float64)[np.asarray(idx)]

    @jit_once
    def with_partials(params, neighbour_features, d, c):
        weights = decoder_weights(params)
        return decode_projected_with_partials(weights, neighbour_features @ weights.features, d, c)

    with jax.enable_x64(True):
        params64 = {name: np.asarray(value, np.float64) for name, value in params.items()}
        sdf, d_distance, d_cosine = (np.asarray(a) for a in with_partials(params64, neighbour_features, d, c))
    np.testing.assert_allclose(sdf, numpy_decoder(params, neighbour_features, d, c), rtol=1e-10, atol=1e-12)
    step = 1e-6
    for got, moved in ((d_distance, "distance"), (d_cosine, "cosine")):
        expected = np.zeros_like(got)
        for j in range(d.shape[1]):
            shift = np.zeros_like(d)
            shift[:, j] = step
            if moved == "distance":
                plus, minus = (numpy_decoder(params, neighbour_features, d + s, c) for s in (shift, -shift))
            else:
                plus, minus = (numpy_decoder(params, neighbour_features, d, c + s) for s in (shift, -shift))
            expected[:, j] = (plus - minus) / (2.0 * step)
        assert np.abs(expected).max() > 1e-2, moved
        np.testing.assert_allclose(got, expected, atol=1e-6 * np.abs(expected).max(), err_msg=moved)


def test_softplus_and_slope_equal_softplus_and_its_derivative():
    """Across the threshold (beta x = 20 at x = 0.2) and far below it."""
    x = jnp.concatenate([jnp.linspace(-1.0, 1.0, 201), jnp.array([0.0, 0.2, -0.2, 0.19999, 0.20001])])
    value, slope = jit_once(softplus_and_slope)(x)
    np.testing.assert_allclose(value, jit_once(softplus)(x), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(slope, jit_once(jax.vmap(jax.grad(softplus)))(x), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(jit_once(jax.vmap(jax.grad(lambda x: softplus_and_slope(x)[1])))(x),
                               jit_once(jax.vmap(jax.grad(jax.grad(softplus))))(x), rtol=1e-4, atol=1e-3)


def test_fourier_encoding_values():
    """The original implementation's channel order: raw (cos, distance), then per frequency
    1, 2, 4, 8 the sines of both and then the cosines of both."""
    x = jnp.array([[0.3, -0.7], [1.0, 0.05]])
    encoded = np.asarray(fourier_encode(x))
    assert encoded.shape == (2, 18)
    for row, (a, b) in zip(encoded, np.asarray(x, np.float64)):
        expected = [a, b]
        for frequency in (1.0, 2.0, 4.0, 8.0):
            expected += [np.sin(frequency * a), np.sin(frequency * b), np.cos(frequency * a), np.cos(frequency * b)]
        np.testing.assert_allclose(row, expected, atol=1e-5)


def test_softplus_matches_pytorch():
    x = jnp.linspace(-1, 1, 11)
    expected = np.where(100 * x > 20, x, np.log1p(np.exp(np.minimum(100 * np.asarray(x), 20))) / 100)
    np.testing.assert_allclose(softplus(x), expected, atol=1e-6)


def test_softplus_derivatives_are_the_logistic_and_its_slope():
    """The written-out derivative: sigmoid(100 x) below the threshold, 1 beyond it; its own
    derivative 100 s (1 - s); both against finite differences in float64 (away from the
    threshold's kink at x = 0.2)."""
    x = np.concatenate([np.linspace(-0.1, 0.19, 40), np.linspace(0.21, 0.5, 10)])
    s = 1.0 / (1.0 + np.exp(-100.0 * x))
    first = jit_once(jax.vmap(jax.grad(softplus)))(jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(first, np.where(100 * x > 20, 1.0, s), atol=1e-6)
    second = jit_once(jax.vmap(jax.grad(jax.grad(softplus))))(jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(second, np.where(100 * x > 20, 0.0, 100.0 * s * (1.0 - s)), rtol=1e-4, atol=1e-4)
    with jax.enable_x64(True):
        check_grads(softplus, (jnp.asarray(x, jnp.float64),), order=2, modes=["fwd", "rev"], eps=1e-6)


def test_igr_loss_terms_against_numpy():
    """A field whose gradient norm is |p| / r, 1 on its zero set only, scored on points off
    the surface: every term, its point set and its weight in the total against numpy."""
    radius = 0.3

    def field(points):
        return (jnp.sum(points**2, axis=-1) - radius**2) / (2.0 * radius)

    rng = np.random.default_rng(0)
    directions = rng.standard_normal((200, 3)).astype(np.float32)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    surface = (radius + 0.02 * rng.standard_normal((200, 1)).astype(np.float32)) * directions
    normals = directions + 0.2 * rng.standard_normal((200, 3)).astype(np.float32)
    near = surface + 0.05 * rng.standard_normal((200, 3)).astype(np.float32)
    box = rng.uniform(-0.5, 0.5, (100, 3)).astype(np.float32)
    weights = LossWeights(surface=3.0, normal=0.5, eikonal=0.25, off_surface=2.0, gamma=20.0)
    total, terms = jit_once(lambda *points: igr_loss(functools.partial(sdf_and_gradient, field), *points, weights))(
        surface, normals, near, box)

    s, n, p, u = (np.asarray(a, np.float64) for a in (surface, normals, near, box))
    value = lambda x: (np.sum(x**2, axis=-1) - radius**2) / (2 * radius)  # noqa: E731
    gradient = lambda x: x / radius  # noqa: E731
    expected = {
        "surface": np.mean(np.abs(value(s))),
        "normal": np.mean(np.linalg.norm(gradient(s) - n, axis=-1)),
        "eikonal": np.mean((np.linalg.norm(gradient(np.concatenate([p, u])), axis=-1) - 1.0) ** 2),
        "off_surface": np.mean(np.exp(-20.0 * np.abs(value(u)))),
    }
    for name, reference in expected.items():
        assert reference > 1e-3, name  # every term is live on this field
        np.testing.assert_allclose(terms[name], reference, rtol=1e-5, err_msg=name)
    weighted = (3.0 * expected["surface"] + 0.5 * expected["normal"] + 0.25 * expected["eikonal"]
                + 2.0 * expected["off_surface"])
    np.testing.assert_allclose(total, weighted, rtol=1e-5)
    values, gradient_of_double = jit_once(lambda x: sdf_and_gradient(lambda y: 2.0 * field(y), x))(surface)
    np.testing.assert_allclose(values, 2.0 * value(s), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(gradient_of_double, 2.0 * gradient(s), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("bad", [-0.01])
def test_log_compress_is_odd(bad):
    np.testing.assert_allclose(F.log_compress(jnp.asarray(bad)), -F.log_compress(jnp.asarray(-bad)))
