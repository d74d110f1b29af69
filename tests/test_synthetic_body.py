import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from autoavatar_jax.body import synthetic
from autoavatar_jax.body.model import SMPL_JOINT_NAMES, SMPL_PARENTS, lbs, make_body_model
from autoavatar_jax.body.synthetic import (
    BUILT_IN_SIZES,
    built_in_body_path,
    everyday_poses,
    synthetic_body,
    synthetic_body_report,
)
from autoavatar_jax.data.motions import DEFAULT_LENGTHS, motion

# One program a call: op by op, each operation of the posing would compile on its own.
flipped_faces = jax.jit(synthetic.flipped_faces)

J = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}


@pytest.fixture(scope="module", params=BUILT_IN_SIZES)
def body(request, synthetic):
    return synthetic if request.param == 6890 else synthetic_body(request.param)


def test_template_is_a_single_closed_genus_zero_surface_wound_outwards(body):
    model, _ = body
    mesh = trimesh.Trimesh(np.asarray(model.v_template), np.asarray(model.faces), process=False)
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert 0.05 < mesh.volume < 0.1  # outward normals, and a man's volume in m^3
    assert len(mesh.split(only_watertight=False)) == 1
    assert mesh.euler_number == 2
    assert model.num_vertices in BUILT_IN_SIZES
    assert len(np.unique(np.sort(np.asarray(model.faces), axis=1), axis=0)) == len(model.faces)


def test_a_man_in_smpls_rest_pose_y_up_facing_z(synthetic):
    model, _ = synthetic
    v = np.asarray(model.v_template)
    joints = np.asarray(model.rest_joints())
    height = v[:, 1].max() - v[:, 1].min()
    assert 1.7 <= height <= 1.8
    span = v[:, 0].max() - v[:, 0].min()
    assert 0.95 * height <= span <= 1.1 * height  # arms out: the span is about one's height
    assert joints[J["head"], 1] > joints[J["neck"], 1] > joints[J["spine3"], 1] > joints[J["pelvis"], 1]
    assert joints[J["pelvis"], 1] > joints[J["left_knee"], 1] > joints[J["left_ankle"], 1]
    assert joints[J["left_wrist"], 0] > joints[J["left_elbow"], 0] > joints[J["left_shoulder"], 0] > 0
    assert joints[J["left_foot"], 2] > joints[J["left_ankle"], 2] + 0.08  # toes point forward (+z)
    # Upper arms out and slightly down, elbows straight, as SMPL's template stands.
    arm = joints[J["left_elbow"]] - joints[J["left_shoulder"]]
    forearm = joints[J["left_wrist"]] - joints[J["left_elbow"]]
    assert np.degrees(np.arctan2(-arm[1], arm[0])) == pytest.approx(5.0, abs=1.0)
    # atan2 of sine and cosine: the arccos of a float32 cosine rounds past 1 for straight elbows.
    arm, forearm = arm.astype(np.float64), forearm.astype(np.float64)
    assert np.degrees(np.arctan2(np.linalg.norm(np.cross(arm, forearm)), arm @ forearm)) < 1.0
    # Legs slightly apart: the ankles wider than the hips.
    assert joints[J["left_ankle"], 0] > joints[J["left_hip"], 0] > 0.05
    # Left-right symmetric, as MakeHuman's base mesh is.
    swapped = [n.replace("left", "@").replace("right", "left").replace("@", "right") for n in SMPL_JOINT_NAMES]
    mirrored = joints[[J[n] for n in swapped]]
    np.testing.assert_allclose(mirrored * [-1, 1, 1], joints, atol=1e-3)
    nose = v[np.argmax(v[:, 2] * (v[:, 1] > joints[J["head"], 1]))]
    assert abs(nose[0]) < 0.01 and nose[2] > joints[J["head"], 2] + 0.05


def test_smpl_joints_parents_and_a_regressor_that_gives_the_assets_joints(body):
    model, _ = body
    assert model.parents == SMPL_PARENTS
    regressor = np.asarray(model.J_regressor)
    assert regressor.shape == (24, model.num_vertices)
    np.testing.assert_allclose(regressor.sum(axis=1), 1.0, atol=1e-5)
    with np.load(built_in_body_path(model.num_vertices)) as data:
        assert [str(n) for n in data["joint_names"]] == list(SMPL_JOINT_NAMES)
        asset_joints = data["rest_joints"]
    # The heads of MakeHuman's bones, reposed; the regressor reads them off the skin.
    assert np.abs(np.asarray(model.rest_joints(), np.float64) - asset_joints).max() < 1e-3
    report = synthetic_body_report(model.num_vertices)
    assert report["regressor_held_out_shapes_error_mm"]["median"] < 1.0
    assert report["regressor_held_out_shapes_error_mm"]["max"] < 5.0


def test_skinning_weights_are_normalised_and_follow_the_limbs(synthetic):
    model, _ = synthetic
    weights = np.asarray(model.lbs_weights)
    v = np.asarray(model.v_template)
    assert (weights >= 0).all()
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)
    joints = np.asarray(model.rest_joints())
    for bone, child in [("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
                        ("right_hip", "right_knee"), ("right_knee", "right_ankle")]:
        middle = 0.5 * (joints[J[bone]] + joints[J[child]])
        nearest = np.argsort(np.linalg.norm(v - middle, axis=1))[:5]
        assert (weights[nearest].argmax(axis=1) == J[bone]).all(), bone
    left_leg = weights[:, [J["left_knee"], J["left_ankle"], J["left_foot"]]].sum(axis=1)
    right_leg = weights[:, [J["right_knee"], J["right_ankle"], J["right_foot"]]].sum(axis=1)
    assert np.minimum(left_leg, right_leg).max() < 1e-6


def test_poses_cleanly_in_everyday_and_dfaust_poses(body):
    model, _ = body
    poses = everyday_poses()
    flipped = np.asarray(flipped_faces(model, jnp.asarray(np.stack(list(poses.values())))))
    per_pose = dict(zip(poses, flipped.mean(axis=1)))
    assert max(per_pose.values()) <= 0.01, per_pose
    assert flipped.mean() <= 0.003
    dfaust = np.concatenate([motion(name)[::10] for name in DEFAULT_LENGTHS])
    flipped = np.asarray(flipped_faces(model, jnp.asarray(dfaust, jnp.float32)))
    assert flipped.mean(axis=1).max() <= 0.01
    assert flipped.mean() <= 0.002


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


def test_the_assets_uv_atlas_covers_every_face_without_overlap(body):
    model, layout = body
    assert layout.num_vertices == model.num_vertices
    assert (layout.v2uv[:, 0] >= 0).all()
    np.testing.assert_array_equal(layout.mesh_faces, np.asarray(model.faces))
    tuv = layout.verts_uv[layout.faces_uv]
    e1, e2 = tuv[:, 1] - tuv[:, 0], tuv[:, 2] - tuv[:, 0]
    signed_area = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    assert (np.abs(signed_area) > 0).all()
    # No chart folds over itself or another: rasterised at a fine resolution, the triangles'
    # areas add up to the covered fraction of the square.
    resolution = 1024
    hits = np.zeros((resolution, resolution), np.int32)
    for a, b, c in tuv * resolution - 0.5:
        lo = np.clip(np.floor(np.minimum(np.minimum(a, b), c)).astype(int), 0, resolution - 1)
        hi = np.clip(np.ceil(np.maximum(np.maximum(a, b), c)).astype(int), 0, resolution - 1)
        cols, rows = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
        p = np.stack([cols.ravel(), rows.ravel()], 1) - a
        basis = np.array([b - a, c - a]).T
        s, t = np.linalg.solve(basis, p.T)
        inside = (s >= 0) & (t >= 0) & (s + t <= 1)
        hits[rows.ravel()[inside], cols.ravel()[inside]] += 1
    assert (hits > 1).mean() < 1e-3
    assert np.abs(signed_area).sum() == pytest.approx((hits > 0).mean(), abs=0.01)


def test_shape_directions_are_principal_and_keep_the_surface_closed(synthetic):
    model, _ = synthetic
    assert model.shapedirs.shape == (model.num_vertices, 3, 10)
    assert not np.any(np.asarray(model.posedirs))
    directions = np.asarray(model.shapedirs).reshape(-1, 10)
    gram = directions.T @ directions
    np.testing.assert_allclose(gram - np.diag(np.diag(gram)), 0.0, atol=1e-3 * gram.max())
    assert np.all(np.diff(np.diag(gram)) <= 0)  # ordered by the variance they explain
    assert synthetic_body_report()["shape_variance_explained"] > 0.99
    # One standard deviation of the sampled men either way (two leave the sampled range).
    for beta in (-1.0, 1.0):
        shaped = lbs(model, jnp.zeros(75), jnp.zeros(10).at[0].set(beta)).vertices
        mesh = trimesh.Trimesh(np.asarray(shaped), np.asarray(model.faces), process=False)
        assert 0.03 < mesh.volume < 0.15
        assert mesh.is_winding_consistent and mesh.is_watertight
        assert 1.35 < np.ptp(np.asarray(shaped)[:, 1]) < 2.2


def test_bad_sizes_and_files_are_named(tmp_path):
    with pytest.raises(ValueError, match=r"num_vertices must be one of \(6890, 2500\)"):
        synthetic_body(7000)
    with pytest.raises(FileNotFoundError, match="convert_anny.py"):
        synthetic.load_converted_body(tmp_path / "absent.npz")
    np.savez(tmp_path / "partial.npz", v_template=np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"partial.npz: not a converted body, missing fields \['faces'"):
        synthetic.load_converted_body(tmp_path / "partial.npz")
