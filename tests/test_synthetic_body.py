import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from autoavatar_jax.body import synthetic
from autoavatar_jax.body.model import SMPL_JOINT_NAMES, SMPL_PARENTS, lbs, make_body_model
from autoavatar_jax.body.synthetic import everyday_poses, flipped_faces, rest_joints, synthetic_body

J = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}


def test_template_is_a_single_watertight_genus_zero_surface(synthetic):
    model, _ = synthetic
    mesh = trimesh.Trimesh(np.asarray(model.v_template), np.asarray(model.faces), process=False)
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.volume > 0.04  # outward normals, and about a person's volume in m^3
    assert len(mesh.split(only_watertight=False)) == 1
    assert mesh.euler_number == 2
    assert abs(model.num_vertices - 7000) <= 70
    assert len(np.unique(np.asarray(model.faces), axis=0)) == len(model.faces)


def test_human_proportions_y_up_facing_z(synthetic):
    model, _ = synthetic
    v = np.asarray(model.v_template)
    height = v[:, 1].max() - v[:, 1].min()
    assert 1.6 <= height <= 1.9
    span = v[:, 0].max() - v[:, 0].min()
    assert 0.9 * height <= span <= 1.1 * height  # T-pose arm span is about one's height
    joints = rest_joints()
    assert joints[J["head"], 1] > joints[J["pelvis"], 1] > joints[J["left_knee"], 1] > joints[J["left_ankle"], 1]
    assert joints[J["left_wrist"], 0] > 0 > joints[J["right_wrist"], 0]
    assert joints[J["left_foot"], 2] > joints[J["left_ankle"], 2]  # toes point forward (+z)
    np.testing.assert_allclose(joints[J["left_elbow"]] * [-1, 1, 1], joints[J["right_elbow"]])
    depth = v[:, 2].max() - v[:, 2].min()
    assert 0.2 <= depth <= 0.45


def test_joint_regressor_reproduces_the_joints(synthetic):
    model, _ = synthetic
    regressor = np.asarray(model.J_regressor)
    assert regressor.shape == (24, model.num_vertices)
    assert (regressor >= 0).all()
    np.testing.assert_allclose(regressor.sum(axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(model.rest_joints(), rest_joints(), atol=1e-5)
    assert model.parents == SMPL_PARENTS


def test_skinning_weights_are_normalised_and_follow_the_parts(synthetic):
    model, _ = synthetic
    weights = np.asarray(model.lbs_weights)
    v = np.asarray(model.v_template)
    assert (weights >= 0).all()
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)
    joints = rest_joints()
    for bone, child, owner in [
        ("left_shoulder", "left_elbow", "left_shoulder"),
        ("left_elbow", "left_wrist", "left_elbow"),
        ("right_hip", "right_knee", "right_hip"),
        ("right_knee", "right_ankle", "right_knee"),
        ("neck", "head", "neck"),
    ]:
        middle = 0.5 * (joints[J[bone]] + joints[J[child]])
        nearest = np.argsort(np.linalg.norm(v - middle, axis=1))[:5]
        assert (weights[nearest].argmax(axis=1) == J[owner]).all(), bone
    # Smooth: across every edge the weights change by much less than a hard assignment would.
    edges = trimesh.Trimesh(v, np.asarray(model.faces), process=False).edges_unique
    jump = np.abs(weights[edges[:, 0]] - weights[edges[:, 1]]).max(axis=1)
    assert np.percentile(jump, 99) < 0.25
    # Left and right legs never share weight: the blend follows the surface, not space.
    left_leg = weights[:, [J["left_knee"], J["left_ankle"], J["left_foot"]]].sum(axis=1)
    right_leg = weights[:, [J["right_knee"], J["right_ankle"], J["right_foot"]]].sum(axis=1)
    assert np.minimum(left_leg, right_leg).max() < 1e-6


def test_poses_cleanly(synthetic):
    model, _ = synthetic
    poses = everyday_poses()
    flipped = np.asarray(flipped_faces(model, jnp.asarray(np.stack(list(poses.values())))))
    per_pose = dict(zip(poses, flipped.mean(axis=1)))
    assert max(per_pose.values()) <= 0.01, per_pose
    assert flipped.mean() <= 0.003


def test_flipped_faces_detects_inversions():
    """A strip folded 170 degrees over a hard-weighted joint must show inverted faces."""
    n = 11
    xs = np.linspace(-1, 1, n)
    vertices = np.concatenate([np.stack([xs, np.zeros(n), np.zeros(n)], 1),
                               np.stack([xs, np.zeros(n), 0.2 * np.ones(n)], 1)])
    faces = np.concatenate([[[i, i + 1, n + i + 1], [i, n + i + 1, n + i]] for i in range(n - 1)])
    weights = np.zeros((2 * n, 24))
    weights[:, 0] = np.tile(xs <= 0, 2)
    weights[:, 1] = np.tile(xs > 0, 2)
    regressor = np.zeros((24, 2 * n))
    regressor[:, n // 2] = 1.0
    model = make_body_model(vertices, None, None, regressor, weights, faces, SMPL_PARENTS)
    assert not np.asarray(flipped_faces(model, jnp.zeros(75))).any()
    fold = np.zeros(75, np.float32)
    fold[6:9] = (0.0, 0.0, np.radians(170))
    folded = np.asarray(flipped_faces(model, jnp.asarray(fold)))
    # Only the two faces bridging the joint can invert; the rigid halves cannot.
    assert 1 <= folded.sum() <= 2
    bridging = (weights[faces, 0].min(axis=1) == 0) & (weights[faces, 0].max(axis=1) == 1)
    assert np.all(bridging[folded])


def test_uv_atlas_covers_every_vertex(synthetic):
    model, layout = synthetic
    assert layout.num_vertices == model.num_vertices
    assert (layout.v2uv[:, 0] >= 0).all()
    np.testing.assert_array_equal(layout.mesh_faces, np.asarray(model.faces))
    assert layout.verts_uv.min() >= 0 and layout.verts_uv.max() <= 1
    tuv = layout.verts_uv[layout.faces_uv]
    e1, e2 = tuv[:, 1] - tuv[:, 0], tuv[:, 2] - tuv[:, 0]
    # Charts may be mirrored, but almost no triangle may collapse in UV space.
    assert np.mean(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) > 0) > 0.999


def test_shape_directions_pose_with_betas(synthetic):
    model, _ = synthetic
    assert model.shapedirs.shape == (model.num_vertices, 3, 10)
    assert not np.any(np.asarray(model.posedirs))
    betas = jnp.zeros(10).at[0].set(1.0)
    grown = lbs(model, jnp.zeros(75), betas).vertices
    height = lambda v: float(v[:, 1].max() - v[:, 1].min())  # noqa: E731
    assert height(grown) == pytest.approx(1.03 * height(model.v_template), rel=1e-3)


def test_deterministic_and_sized_by_request():
    a, layout_a = synthetic_body(num_vertices=2500, voxel_size=0.008)
    b, layout_b = synthetic_body(num_vertices=2500, voxel_size=0.008)
    assert abs(a.num_vertices - 2500) <= 25
    for field in ("v_template", "lbs_weights", "J_regressor", "faces", "shapedirs"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    np.testing.assert_array_equal(layout_a.verts_uv, layout_b.verts_uv)
    np.testing.assert_array_equal(layout_a.faces_uv, layout_b.faces_uv)
    with pytest.raises(ValueError, match="num_vertices must be at least 500"):
        synthetic.synthetic_body(num_vertices=100)
