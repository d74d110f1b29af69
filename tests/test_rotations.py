"""Rotation conversions against scipy.spatial.transform.Rotation, round trips and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from autoavatar_jax.body import rotations as rot

# Eager dispatch compiles every primitive separately, which is slower than one jit per function.
JIT = {
    name: jax.jit(getattr(rot, name))
    for name in [
        "skew", "axis_angle_to_matrix", "axis_angle_to_quaternion", "quaternion_to_matrix",
        "matrix_to_quaternion", "quaternion_to_axis_angle", "matrix_to_axis_angle",
    ]
}  # fmt: skip

# Angles that exercise the Taylor branches (theta^2 < 1e-8 means theta < 1e-4), the switch
# between branches, and the neighbourhood of pi where the quaternion's w vanishes.
SPECIAL_ANGLES = [0.0, 1e-7, 1e-5, 9.9e-5, 1.01e-4, 3e-4, 1e-3, 1e-2, np.pi - 1e-2, np.pi - 1e-4]


def random_rotvecs(seed, num=64):
    """(num + len(SPECIAL_ANGLES), 3) float64 rotation vectors with angles in [0, pi)."""
    rng = np.random.default_rng(seed)
    angles = np.concatenate([rng.uniform(0.0, np.pi, num), SPECIAL_ANGLES])
    axes = rng.normal(size=(angles.size, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    return axes * angles[:, None]


def as_f32(x):
    """Float32 inputs, and the float64 copies of exactly those values for the references."""
    x32 = np.asarray(x, np.float32)
    return jnp.asarray(x32), x32.astype(np.float64)


def assert_same_quaternion(q, q_ref, atol):
    """q and -q are the same rotation; compare against whichever sign of q_ref is closer."""
    q, q_ref = np.asarray(q, np.float64), np.asarray(q_ref, np.float64)
    err = np.minimum(np.abs(q - q_ref).max(-1), np.abs(q + q_ref).max(-1))
    assert err.max() < atol, err.max()


def test_skew_is_the_cross_product():
    rng = np.random.default_rng(0)
    v, u = rng.normal(size=(2, 5, 3))
    np.testing.assert_allclose(
        np.einsum("nab,nb->na", JIT["skew"](jnp.asarray(v)), u), np.cross(v, u), atol=1e-5
    )


def test_axis_angle_to_matrix_matches_scipy():
    aa, aa64 = as_f32(random_rotvecs(1))
    np.testing.assert_allclose(
        JIT["axis_angle_to_matrix"](aa), Rotation.from_rotvec(aa64).as_matrix(), atol=1e-6
    )


def test_axis_angle_to_matrix_at_pi_and_with_batch_shape():
    axes = np.eye(3)
    aa, aa64 = as_f32(np.stack([np.pi * axes, -np.pi * axes, 2.5 * axes]).reshape(3, 3, 3))
    got = JIT["axis_angle_to_matrix"](aa)
    assert got.shape == (3, 3, 3, 3)
    ref = Rotation.from_rotvec(aa64.reshape(-1, 3)).as_matrix().reshape(3, 3, 3, 3)
    np.testing.assert_allclose(got, ref, atol=1e-6)


def test_axis_angle_to_quaternion_matches_scipy():
    aa, aa64 = as_f32(random_rotvecs(2))
    q = JIT["axis_angle_to_quaternion"](aa)
    ref = Rotation.from_rotvec(aa64).as_quat(scalar_first=True)
    # For angles below pi the half-angle cosine is positive, so the sign is determined.
    np.testing.assert_allclose(q, ref * np.sign(ref[:, :1]), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)


def test_quaternion_to_matrix_matches_scipy_and_normalises():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(64, 4)) * rng.uniform(0.2, 5.0, size=(64, 1))
    q_jax, q64 = as_f32(q)
    np.testing.assert_allclose(
        JIT["quaternion_to_matrix"](q_jax),
        Rotation.from_quat(q64, scalar_first=True).as_matrix(),
        atol=1e-6,
    )


def _matrices_for_every_branch(seed):
    """Random rotations plus rotations close to pi about each axis, so that each of the four
    Shepperd candidates (largest of w, x, y, z) is picked."""
    near_pi = np.concatenate([np.eye(3) * (np.pi - 1e-3), np.eye(3) * np.pi, [[0.1, 2.0, -2.3]]])
    return np.concatenate([random_rotvecs(seed), near_pi])


def test_matrix_to_quaternion_matches_scipy():
    rotvecs = _matrices_for_every_branch(4)
    m, m64 = as_f32(Rotation.from_rotvec(rotvecs).as_matrix())
    q = np.asarray(JIT["matrix_to_quaternion"](m))
    largest = np.argmax(np.abs(Rotation.from_rotvec(rotvecs).as_quat(scalar_first=True)), -1)
    assert set(largest) == {0, 1, 2, 3}
    assert (q[:, 0] >= 0).all()
    assert_same_quaternion(q, Rotation.from_matrix(m64).as_quat(scalar_first=True), atol=2e-6)


def test_quaternion_to_axis_angle_matches_scipy_for_both_signs():
    aa64 = random_rotvecs(5)
    q = Rotation.from_rotvec(aa64).as_quat(scalar_first=True)
    for sign in (1.0, -1.0):
        q_jax, q64 = as_f32(sign * q)
        ref = Rotation.from_quat(q64, scalar_first=True).as_rotvec()
        np.testing.assert_allclose(JIT["quaternion_to_axis_angle"](q_jax), ref, atol=2e-6)


def test_matrix_to_axis_angle_matches_scipy():
    aa64 = random_rotvecs(6)
    m, m64 = as_f32(Rotation.from_rotvec(aa64).as_matrix())
    np.testing.assert_allclose(
        JIT["matrix_to_axis_angle"](m), Rotation.from_matrix(m64).as_rotvec(), atol=1e-5
    )


def test_matrix_to_axis_angle_at_pi_gives_the_same_rotation():
    # At exactly pi, n*pi and -n*pi are the same rotation: only the rotation can be compared.
    aa64 = np.eye(3) * np.pi
    m = Rotation.from_rotvec(aa64).as_matrix()
    aa = np.asarray(JIT["matrix_to_axis_angle"](jnp.asarray(m, jnp.float32)), np.float64)
    np.testing.assert_allclose(np.linalg.norm(aa, axis=-1), np.pi, atol=1e-5)
    np.testing.assert_allclose(Rotation.from_rotvec(aa).as_matrix(), m, atol=1e-5)


def test_round_trips():
    aa = jnp.asarray(random_rotvecs(7), jnp.float32)
    q = JIT["axis_angle_to_quaternion"](aa)
    m = JIT["axis_angle_to_matrix"](aa)
    np.testing.assert_allclose(JIT["quaternion_to_axis_angle"](q), aa, atol=2e-6)
    np.testing.assert_allclose(JIT["matrix_to_axis_angle"](m), aa, atol=1e-5)
    q_again = JIT["matrix_to_quaternion"](JIT["quaternion_to_matrix"](q))
    assert_same_quaternion(q_again, q, atol=2e-6)
    m_again = JIT["quaternion_to_matrix"](JIT["matrix_to_quaternion"](m))
    np.testing.assert_allclose(m_again, m, atol=2e-6)


GENERATORS = np.asarray(rot.skew(jnp.eye(3)))  # GENERATORS[i] = skew(e_i)


@pytest.mark.parametrize("jac", [jax.jacfwd, jax.jacrev])
def test_axis_angle_to_matrix_derivatives_at_zero(jac):
    zero = jnp.zeros(3)
    d = np.asarray(jax.jit(jac(rot.axis_angle_to_matrix))(zero))  # (3,3,3): dR[a,b] / daa[i]
    np.testing.assert_allclose(np.moveaxis(d, -1, 0), GENERATORS, atol=1e-7)
    # R = I + K + K^2/2 + O(|aa|^3), so the Hessian is the symmetrised product of generators.
    h = np.asarray(jax.jit(jax.hessian(rot.axis_angle_to_matrix))(zero))  # (3,3,3,3)
    expected = 0.5 * (
        np.einsum("iab,jbc->acij", GENERATORS, GENERATORS)
        + np.einsum("jab,ibc->acij", GENERATORS, GENERATORS)
    )
    np.testing.assert_allclose(h, expected, atol=1e-6)


@pytest.mark.parametrize("jac", [jax.jacfwd, jax.jacrev])
def test_other_derivatives_at_zero(jac):
    # A NaN from the unused branch of a `where` would show up here in either mode.
    zero = jnp.zeros(3)
    identity_q = jnp.array([1.0, 0.0, 0.0, 0.0])
    d_quat = np.asarray(jax.jit(jac(rot.axis_angle_to_quaternion))(zero))
    np.testing.assert_allclose(d_quat, np.vstack([np.zeros((1, 3)), 0.5 * np.eye(3)]), atol=1e-7)
    d_aa = np.asarray(jax.jit(jac(rot.quaternion_to_axis_angle))(identity_q))
    np.testing.assert_allclose(d_aa, np.hstack([np.zeros((3, 1)), 2.0 * np.eye(3)]), atol=1e-6)
    via_matrix = lambda aa: rot.matrix_to_axis_angle(rot.axis_angle_to_matrix(aa))  # noqa: E731
    np.testing.assert_allclose(jax.jit(jac(via_matrix))(zero), np.eye(3), atol=1e-6)
    via_quat = lambda q: rot.matrix_to_quaternion(rot.quaternion_to_matrix(q))  # noqa: E731
    d_q = np.asarray(jax.jit(jac(via_quat))(identity_q))
    # Normalisation removes the radial direction: the Jacobian is the tangent-space projector.
    np.testing.assert_allclose(d_q, np.diag([0.0, 1.0, 1.0, 1.0]), atol=1e-6)


@pytest.mark.parametrize(
    "fn, make_input",
    [
        (rot.axis_angle_to_matrix, lambda rng: rng.normal(size=(4, 3))),
        (rot.axis_angle_to_quaternion, lambda rng: rng.normal(size=(4, 3))),
        (rot.quaternion_to_matrix, lambda rng: rng.normal(size=(4, 4))),
        (rot.quaternion_to_axis_angle, lambda rng: rng.normal(size=(4, 4)) * [1, 0.3, 0.3, 0.3]),
        (
            rot.matrix_to_quaternion,
            lambda rng: Rotation.from_rotvec(rng.normal(size=(4, 3))).as_matrix(),
        ),
        (
            rot.matrix_to_axis_angle,
            lambda rng: Rotation.from_rotvec(rng.normal(size=(4, 3))).as_matrix(),
        ),
    ],
    ids=[
        "aa_to_matrix", "aa_to_quat", "quat_to_matrix", "quat_to_aa", "matrix_to_quat",
        "matrix_to_aa",
    ],  # fmt: skip
)
def test_check_grads_away_from_zero(fn, make_input):
    # Rotations have no float32 casts, so the finite differences can be taken in float64.
    with jax.enable_x64(True):
        x = jnp.asarray(make_input(np.random.default_rng(8)), jnp.float64)
        check_grads(jax.jit(fn), (x,), order=1, modes=["fwd", "rev"])


@pytest.mark.parametrize(
    "fn",
    [
        rot.axis_angle_to_matrix,
        rot.axis_angle_to_quaternion,
        lambda aa: rot.quaternion_to_axis_angle(rot.axis_angle_to_quaternion(aa)),
    ],
    ids=["aa_to_matrix", "aa_to_quat", "quat_to_aa"],
)
def test_float32_jacobians_are_accurate_just_outside_the_taylor_branch(fn):
    # Just above the Taylor threshold, formulas like (1 - cos t) / t^2 cancel catastrophically
    # in float32; the Jacobians (entries of order 1) must stay float32-accurate there.
    rng = np.random.default_rng(9)
    angles = np.geomspace(1.001e-4, 1e-1, 40)
    axes = rng.normal(size=(angles.size, 3))
    aa = axes / np.linalg.norm(axes, axis=-1, keepdims=True) * angles[:, None]
    aa32 = aa.astype(np.float32)
    batched_jacobian = jax.jit(jax.vmap(jax.jacfwd(fn)))
    jac32 = np.asarray(batched_jacobian(jnp.asarray(aa32)))
    with jax.enable_x64(True):
        jac64 = np.asarray(batched_jacobian(jnp.asarray(aa32.astype(np.float64))))
    assert np.abs(jac32 - jac64).max() < 2e-6
