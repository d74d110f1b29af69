"""Linear blend skinning and normals against an independent float64 NumPy implementation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from autoavatar_jax.body.model import SMPL_PARENTS, lbs, make_body_model, vertex_normals

from helpers import jit_once

NUM_JOINTS = len(SMPL_PARENTS)
NUM_BETAS = 10
POSE_DIM = 3 + 3 * NUM_JOINTS
TOL = 1e-5  # metres; the implementation under test runs in float32


def random_smpl_arrays(seed, zero_posedirs=False):
    """Float64 arrays of a random SMPL-format model on a perturbed 42-vertex icosphere."""
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.8)
    n = len(sphere.vertices)
    regressor = rng.uniform(size=(NUM_JOINTS, n)) ** 4
    weights = rng.uniform(size=(n, NUM_JOINTS)) ** 6
    return dict(
        v_template=sphere.vertices + rng.normal(scale=0.05, size=(n, 3)),
        shapedirs=rng.normal(scale=0.02, size=(n, 3, NUM_BETAS)),
        posedirs=np.zeros((n, 3, 9 * (NUM_JOINTS - 1)))
        if zero_posedirs
        else rng.normal(scale=0.005, size=(n, 3, 9 * (NUM_JOINTS - 1))),
        J_regressor=regressor / regressor.sum(axis=1, keepdims=True),
        lbs_weights=weights / weights.sum(axis=1, keepdims=True),
        faces=np.asarray(sphere.faces),
        parents=SMPL_PARENTS,
    )


def as_model(arrays):
    return make_body_model(**arrays, source="random test model")


def reference_lbs(arrays, pose, betas=None):
    """Textbook SMPL for one pose (75,) in float64: returns vertices (N,3), joints (J,3),
    skinning transforms (J,4,4) and world joint frames (J,4,4)."""
    pose = np.asarray(pose, np.float64)
    translation, rotvecs = pose[:3], pose[3:].reshape(NUM_JOINTS, 3)
    rotations = Rotation.from_rotvec(rotvecs).as_matrix()
    shaped = arrays["v_template"].copy()
    if betas is not None:
        betas = np.asarray(betas, np.float64)
        shaped = shaped + arrays["shapedirs"][:, :, : len(betas)] @ betas
    rest_joints = arrays["J_regressor"] @ shaped
    pose_feature = (rotations[1:] - np.eye(3)).reshape(-1)
    posed = shaped + arrays["posedirs"] @ pose_feature

    world = np.zeros((NUM_JOINTS, 4, 4))
    for j, parent in enumerate(arrays["parents"]):
        local = np.eye(4)
        local[:3, :3] = rotations[j]
        local[:3, 3] = rest_joints[j] - (rest_joints[parent] if parent >= 0 else 0.0)
        world[j] = local if parent < 0 else world[parent] @ local
    frames = world.copy()
    frames[:, :3, 3] += translation
    skinning = np.zeros_like(frames)
    for j in range(NUM_JOINTS):
        # Undo the rest pose: a point at the rest joint must land on the posed joint.
        to_rest_joint = np.eye(4)
        to_rest_joint[:3, 3] = -rest_joints[j]
        skinning[j] = frames[j] @ to_rest_joint

    homogeneous = np.concatenate([posed, np.ones((len(posed), 1))], axis=1)
    blended = np.tensordot(arrays["lbs_weights"], skinning, axes=1)  # (N,4,4)
    vertices = np.matmul(blended, homogeneous[:, :, None])[:, :3, 0]
    return vertices, frames[:, :3, 3], skinning, frames


def reference_lbs_batched(arrays, poses, betas=None):
    """reference_lbs over any leading shape of poses (...,75) and betas (...,B') or (B',)."""
    poses = np.asarray(poses)
    batch = poses.shape[:-1]
    flat_poses = poses.reshape(-1, POSE_DIM)
    flat_betas = (
        [None] * len(flat_poses)
        if betas is None
        else np.broadcast_to(betas, batch + np.shape(betas)[-1:]).reshape(len(flat_poses), -1)
    )
    results = [reference_lbs(arrays, p, b) for p, b in zip(flat_poses, flat_betas)]
    return [np.stack(r).reshape(batch + r[0].shape) for r in zip(*results)]


def random_poses(rng, shape=(), scale=0.6):
    poses = rng.normal(scale=scale, size=shape + (POSE_DIM,))
    poses[..., :3] = rng.normal(scale=0.5, size=shape + (3,))
    return poses.astype(np.float32)


def assert_matches_reference(result, reference):
    vertices, joints, transforms, frames = reference
    for got, want in zip(result, (vertices, joints, transforms, frames)):
        assert got.shape == want.shape
    assert np.abs(np.asarray(result.vertices) - vertices).max() < TOL
    assert np.abs(np.asarray(result.joints) - joints).max() < TOL
    assert np.abs(np.asarray(result.transforms) - transforms).max() < TOL
    assert np.abs(np.asarray(result.joint_frames) - frames).max() < TOL


@pytest.fixture(scope="module")
def arrays():
    return random_smpl_arrays(0)


@pytest.fixture(scope="module")
def model(arrays):
    return as_model(arrays)


@pytest.fixture(scope="module")
def lbs_jit():
    return jit_once(lbs)


def test_zero_pose_is_the_shaped_template(arrays, model, lbs_jit):
    betas = np.random.default_rng(1).normal(size=NUM_BETAS).astype(np.float32)
    zero = np.zeros(POSE_DIM, np.float32)
    for b in (None, betas):
        result = lbs_jit(model, zero, b)
        reference = reference_lbs(arrays, zero, b)
        assert_matches_reference(result, reference)
        assert np.abs(np.asarray(model.rest_joints(b)) - reference[1]).max() < TOL
    result = lbs_jit(model, zero, None)
    np.testing.assert_allclose(result.vertices, arrays["v_template"], atol=TOL)
    identity = np.broadcast_to(np.eye(4), (NUM_JOINTS, 4, 4))
    np.testing.assert_allclose(result.transforms, identity, atol=1e-6)


@pytest.mark.parametrize("with_betas", [False, True])
def test_random_poses_match_reference(arrays, model, lbs_jit, with_betas):
    rng = np.random.default_rng(2)
    betas = rng.normal(size=NUM_BETAS).astype(np.float32) if with_betas else None
    for _ in range(3):
        pose = random_poses(rng)
        assert_matches_reference(lbs_jit(model, pose, betas), reference_lbs(arrays, pose, betas))


def test_batched_poses_and_betas_match_reference(arrays, model, lbs_jit):
    rng = np.random.default_rng(3)
    poses = random_poses(rng, (2, 3))
    shared_betas = rng.normal(size=4).astype(np.float32)  # fewer than the model's 10
    per_pose_betas = rng.normal(size=(2, 3, NUM_BETAS)).astype(np.float32)
    for betas in (None, shared_betas, per_pose_betas):
        result = lbs_jit(model, poses, betas)
        assert result.vertices.shape == (2, 3, model.num_vertices, 3)
        assert_matches_reference(result, reference_lbs_batched(arrays, poses, betas))


def test_transforms_reproduce_vertices_without_pose_correctives(lbs_jit):
    arrays = random_smpl_arrays(4, zero_posedirs=True)
    model = as_model(arrays)
    rng = np.random.default_rng(5)
    poses, betas = random_poses(rng, (2,)), rng.normal(size=NUM_BETAS).astype(np.float32)
    result = lbs_jit(model, poses, betas)
    shaped = arrays["v_template"] + arrays["shapedirs"] @ betas.astype(np.float64)
    homogeneous = np.concatenate([shaped, np.ones((len(shaped), 1))], axis=1)
    transforms = np.asarray(result.transforms, np.float64)
    blended = np.einsum("nj,bjkl->bnkl", arrays["lbs_weights"], transforms)
    skinned = np.einsum("bnkl,nl->bnk", blended, homogeneous)[..., :3]
    assert np.abs(skinned - np.asarray(result.vertices)).max() < TOL
    # A rest joint is carried exactly onto its posed joint by its own transform.
    rest = np.concatenate([arrays["J_regressor"] @ shaped, np.ones((NUM_JOINTS, 1))], axis=1)
    carried = np.einsum("bjkl,jl->bjk", transforms, rest)[..., :3]
    assert np.abs(carried - np.asarray(result.joints)).max() < TOL


def test_jit_matches_eager(model, lbs_jit):
    rng = np.random.default_rng(6)
    poses, betas = random_poses(rng, (2,)), rng.normal(size=NUM_BETAS).astype(np.float32)
    eager, jitted = lbs(model, poses, betas), lbs_jit(model, poses, betas)
    for a, b in zip(eager, jitted):
        np.testing.assert_allclose(a, b, atol=1e-6)


@pytest.fixture(scope="module")
def probe(model):
    """A fixed random linear functional of the posed vertices and joints, so that one scalar's
    gradient covers every output: returns its weights (N,3), (J,3) and its jitted gradient."""
    rng = np.random.default_rng(9)
    weights_v = rng.normal(size=(model.num_vertices, 3)).astype(np.float32)
    weights_j = rng.normal(size=(model.num_joints, 3)).astype(np.float32)

    def scalar(poses, betas):
        result = lbs(model, poses, betas)
        return jnp.sum(result.vertices * weights_v) + jnp.sum(result.joints * weights_j)

    return weights_v, weights_j, jit_once(jax.grad(scalar, argnums=(0, 1)))


def test_check_grads_in_poses_and_betas(model):
    rng = np.random.default_rng(7)
    pose = jnp.asarray(random_poses(rng))
    betas = jnp.asarray(rng.normal(size=NUM_BETAS), jnp.float32)
    # float32 finite differences need a larger step and a looser tolerance than float64 ones.
    check_grads(
        jax.jit(lambda p, b: lbs(model, p, b).vertices),
        (pose, betas),
        order=1,
        modes=["fwd", "rev"],
        eps=1e-2,
        atol=5e-3,
        rtol=5e-3,
    )


@pytest.mark.parametrize("at_zero", [True, False])
def test_gradient_matches_reference_finite_differences(arrays, probe, at_zero):
    rng = np.random.default_rng(8)
    pose = np.zeros(POSE_DIM) if at_zero else random_poses(rng).astype(np.float64)
    betas = rng.normal(size=NUM_BETAS).astype(np.float32).astype(np.float64)
    weights_v, weights_j, grad = probe

    def reference_scalar(p, b):
        vertices, joints, _, _ = reference_lbs(arrays, p, b)
        return np.sum(vertices * weights_v) + np.sum(joints * weights_j)

    grad_pose, grad_betas = grad(jnp.asarray(pose, jnp.float32), jnp.asarray(betas, jnp.float32))
    assert np.isfinite(grad_pose).all() and np.isfinite(grad_betas).all()
    step = 1e-6
    eye = np.eye(POSE_DIM)
    fd_pose = np.array(
        [
            (reference_scalar(pose + step * e, betas) - reference_scalar(pose - step * e, betas))
            / (2 * step)
            for e in eye
        ]
    )
    fd_betas = np.array(
        [
            (reference_scalar(pose, betas + step * e) - reference_scalar(pose, betas - step * e))
            / (2 * step)
            for e in np.eye(NUM_BETAS)
        ]
    )
    scale = np.abs(fd_pose).max()
    assert np.abs(np.asarray(grad_pose) - fd_pose).max() < 1e-4 * scale
    assert np.abs(np.asarray(grad_betas) - fd_betas).max() < 1e-4 * np.abs(fd_betas).max()


def reference_vertex_normals(vertices, faces):
    """Area-weighted vertex normals: each face adds its unnormalised normal to its corners."""
    tri = vertices[faces]
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_normals)
    return normals / np.linalg.norm(normals, axis=-1, keepdims=True)


def test_vertex_normals_match_reference(arrays):
    rng = np.random.default_rng(10)
    vertices = arrays["v_template"] + rng.normal(scale=0.05, size=(2,) + arrays["v_template"].shape)
    got = np.asarray(vertex_normals(jnp.asarray(vertices, jnp.float32), arrays["faces"]))
    assert got.shape == vertices.shape
    for b in range(2):
        np.testing.assert_allclose(
            got[b], reference_vertex_normals(vertices[b], arrays["faces"]), atol=1e-5
        )


def test_vertex_normals_of_a_sphere_converge_to_the_radial_direction():
    radius = 1.3
    errors = []
    for subdivisions in (3, 4):
        sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
        normals = jit_once(vertex_normals)(sphere.vertices.astype(np.float32), sphere.faces)
        errors.append(np.abs(np.asarray(normals) - sphere.vertices / radius).max())
    # The discretisation error halves with each subdivision.
    assert errors[1] < 1e-2
    assert errors[1] < 0.6 * errors[0]


@pytest.mark.parametrize("shape", [(72,), (2, 3, 72), (76,), ()])
def test_wrong_pose_shape_is_rejected(model, shape):
    with pytest.raises(ValueError, match="75"):
        lbs(model, np.zeros(shape, np.float32))


def test_too_many_betas_are_rejected(model):
    with pytest.raises(ValueError, match="11 coefficients"):
        lbs(model, np.zeros(POSE_DIM, np.float32), np.zeros(NUM_BETAS + 1, np.float32))
