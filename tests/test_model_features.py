import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from autoavatar_jax.body.model import SMPL_PARENTS
from autoavatar_jax.body.observers import joint_association
from autoavatar_jax.model import features as F
from autoavatar_jax.model.decoder import SDFDecoder, fourier_encode, knn, neighbour_geometry, softplus
from autoavatar_jax.model.losses import igr_loss, sdf_and_gradient


def random_poses(key, shape):
    return 0.4 * jax.random.normal(key, shape + (75,))


def test_quaternions_and_derivatives_match_scipy():
    poses = np.asarray(random_poses(jax.random.key(0), (2,)))
    quats = np.asarray(F.quaternions(jnp.asarray(poses)))
    assert quats.shape == (2, 24, 4)
    expected = Rotation.from_rotvec(poses[0, 3:].reshape(24, 3)).as_quat(scalar_first=True)
    expected *= np.sign(expected[:, :1])
    np.testing.assert_allclose(quats[0], expected, atol=1e-5)
    relative, root = F.pose_derivative(jnp.asarray(poses[0]), jnp.asarray(poses[1]))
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
    feats = np.asarray(F.pose_features(poses, jnp.asarray(w), jnp.asarray(association)))
    assert feats.shape == (3, 92)
    quats = np.asarray(F.quaternions(poses))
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
    derivative = F.derivative_features(poses, poses * 0.9, jnp.asarray(w), jnp.asarray(association))
    assert derivative.shape == (3, 98)
    np.testing.assert_allclose(derivative[0, 92:], derivative[1, 92:])  # root part unlocalised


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


def test_knn_is_exact():
    queries = jax.random.normal(jax.random.key(0), (5000, 3))
    observers = jax.random.normal(jax.random.key(1), (257, 3))
    indices = np.asarray(knn(queries, observers, 20))
    distance = np.linalg.norm(np.asarray(queries)[:, None] - np.asarray(observers)[None], axis=-1)
    np.testing.assert_array_equal(np.sort(indices, axis=1), np.sort(np.argsort(distance, axis=1)[:, :20], axis=1))
    np.testing.assert_array_equal(indices[:, 0], distance.argmin(axis=1))


def test_decoder_is_rotation_invariant_and_smooth():
    key = jax.random.key(3)
    observers = jax.random.normal(key, (64, 3)) * 0.2
    normals = observers / jnp.linalg.norm(observers, axis=1, keepdims=True)
    features = jax.random.normal(jax.random.key(4), (64, 64))
    decoder = SDFDecoder()
    queries = jax.random.normal(jax.random.key(5), (32, 3)) * 0.3

    def sdf(params, q, obs, nrm):
        idx = knn(q, obs, 20)
        d, c = neighbour_geometry(q, obs, nrm, idx)
        return decoder.apply(params, features[idx], d, c)

    idx = knn(queries, observers, 20)
    d, c = neighbour_geometry(queries, observers, normals, idx)
    params = decoder.init(jax.random.key(0), features[idx], d, c)
    rotation = jnp.asarray(Rotation.from_rotvec([0.4, 1.1, -0.3]).as_matrix(), jnp.float32)
    np.testing.assert_allclose(
        sdf(params, queries, observers, normals),
        sdf(params, queries @ rotation.T, observers @ rotation.T, normals @ rotation.T), atol=1e-5,
    )
    assert fourier_encode(jnp.zeros((5, 2))).shape == (5, 18)
    check_grads(lambda q: sdf(params, q, observers, normals), (queries,), order=1, modes=["rev"], atol=5e-2, rtol=5e-2)
    x = jnp.linspace(-1, 1, 11)
    np.testing.assert_allclose(softplus(x), np.where(100 * x > 20, x, np.log1p(np.exp(np.minimum(100 * np.asarray(x), 20))) / 100), atol=1e-6)


def test_igr_loss_terms_on_an_exact_sphere():
    radius = 0.3

    def sphere(points):
        return jnp.linalg.norm(points, axis=-1) - radius

    directions = jax.random.normal(jax.random.key(0), (200, 3))
    directions /= jnp.linalg.norm(directions, axis=1, keepdims=True)
    surface = radius * directions
    near = surface + 0.05 * jax.random.normal(jax.random.key(1), (200, 3))
    box = jax.random.uniform(jax.random.key(2), (100, 3), minval=-0.5, maxval=0.5)
    total, terms = igr_loss(sphere, surface, directions, near, box)
    assert terms["surface"] < 1e-6 and terms["normal"] < 1e-5 and terms["eikonal"] < 1e-8
    expected_off = np.mean(np.exp(-50 * np.abs(np.linalg.norm(np.asarray(box), axis=1) - radius)))
    np.testing.assert_allclose(terms["off_surface"], expected_off, rtol=1e-4)
    np.testing.assert_allclose(total, sum(terms[k] for k in ("surface", "normal", "eikonal")) + 0.1 * expected_off, rtol=1e-5)
    _, flipped = igr_loss(sphere, surface, -directions, near, box)
    np.testing.assert_allclose(flipped["normal"], 2.0, atol=1e-4)
    values, gradient = sdf_and_gradient(lambda p: 2.0 * sphere(p), surface)
    np.testing.assert_allclose(np.linalg.norm(gradient, axis=1), 2.0, atol=1e-5)


@pytest.mark.parametrize("bad", [-0.01])
def test_log_compress_is_odd(bad):
    np.testing.assert_allclose(F.log_compress(jnp.asarray(bad)), -F.log_compress(jnp.asarray(-bad)))
