"""The body converter's helpers (tools/convert_anny.py) against independent computations, on
tiny arrays. The script is no package module: it is loaded by its path, and it imports anny,
torch and pymeshlab only inside the functions that need them, so these tests run without them."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "convert_anny.py"


@pytest.fixture(scope="module")
def convert():
    spec = importlib.util.spec_from_file_location("convert_anny", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_the_rotation_between_two_directions_takes_one_to_the_other_by_their_angle(convert):
    rng = np.random.default_rng(0)
    random = [(a, b) for a, b in rng.normal(size=(20, 2, 3))]
    parallel = [(a, 3.0 * a) for a in rng.normal(size=(3, 3))]
    # Opposite pairs, along a basis axis too, where a cross product with that axis would vanish.
    opposite = [(a, -0.5 * a) for a in [*rng.normal(size=(3, 3)), np.array([1.0, 0, 0]), np.array([0, 0, 2.0])]]
    for a, b in random + parallel + opposite:
        rotation = convert._rotation_between(a, b)
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(rotation @ _unit(a), _unit(b), atol=1e-12)
        # The smallest rotation turns by the angle between the two directions, no further.
        angle = Rotation.from_matrix(rotation).magnitude()
        assert angle == pytest.approx(np.arccos(np.clip(_unit(a) @ _unit(b), -1, 1)), abs=1e-6)


def test_the_axis_change_is_the_documented_one(convert):
    """anny's up (+z) is SMPL's (+y), anny's facing direction (-y) is SMPL's (+z), the left
    (+x) stays; a rotation, so that no shape is mirrored; any leading axes."""
    anny = np.array([[0, 0, 1.0], [0, -1.0, 0], [1.0, 0, 0]])
    np.testing.assert_array_equal(convert.to_smpl_axes(anny), [[0, 1.0, 0], [0, 0, 1.0], [1.0, 0, 0]])
    matrix = convert.to_smpl_axes(np.eye(3)).T
    assert np.linalg.det(matrix) == pytest.approx(1.0)
    points = np.random.default_rng(1).normal(size=(2, 4, 3))
    np.testing.assert_allclose(convert.to_smpl_axes(points), points @ matrix.T)


# A two-armed rig in anny's axes (z up, facing -y): a root, and on each side an upper arm, a
# forearm and a wrist bone; each bone carries the vertices along it, skinned to it alone.
BONES = ["root", "upperarm01.L", "lowerarm01.L", "wrist.L", "upperarm01.R", "lowerarm01.R", "wrist.R"]
PARENTS = [-1, 0, 1, 2, 0, 4, 5]


def _arm_rig(forearm_forward: float):
    """(vertices (V,3), heads (7,3), one-hot weights (V,7)): arms horizontal and out, each
    forearm turned forward (-y) by forearm_forward radians at the elbow."""
    heads = [np.array([0.0, 0.0, 1.0])]
    for sign in (1.0, -1.0):
        shoulder = np.array([sign * 0.2, 0.0, 1.4])
        elbow = shoulder + [sign * 0.3, 0.0, 0.0]
        wrist = elbow + 0.25 * np.array([sign * np.cos(forearm_forward), -np.sin(forearm_forward), 0.0])
        heads += [shoulder, elbow, wrist]
    heads = np.stack(heads)
    vertices, bone = [heads[0] + [0.0, 0.05, 0.0]], [0]
    for b, parent in enumerate(PARENTS):
        if parent >= 0 and b not in (3, 6):
            # A ring of points around each bone's segment to its child, and one on its axis.
            start, end = heads[b], heads[b + 1]
            for t, radial in ((0.5, (0.0, 0.0, 0.0)), (0.3, (0.0, 0.03, 0.0)), (0.7, (0.0, 0.0, -0.03))):
                vertices.append(start + t * (end - start) + radial)
                bone.append(b)
    for b in (3, 6):
        vertices.append(heads[b] + 0.05 * _unit(heads[b] - heads[b - 1]))
        bone.append(b)
    return np.stack(vertices), heads, np.eye(len(BONES))[bone]


def test_reposing_an_arm_already_in_the_target_pose_changes_nothing(convert):
    vertices, heads, weights = _arm_rig(forearm_forward=0.0)
    posed, posed_heads = convert.repose(vertices, heads, weights, BONES, PARENTS, arm_angle_deg=0.0)
    np.testing.assert_allclose(posed, vertices, atol=1e-12)
    np.testing.assert_allclose(posed_heads, heads, atol=1e-12)


def test_reposing_lowers_each_arm_rigidly_about_its_shoulder_by_the_angle(convert):
    """Straight horizontal arms lowered to 30 degrees: every vertex of an arm turns about its
    shoulder by 30 degrees about the forward axis, downwards on both sides; the root stays."""
    vertices, heads, weights = _arm_rig(forearm_forward=0.0)
    posed, posed_heads = convert.repose(vertices, heads, weights, BONES, PARENTS, arm_angle_deg=30.0)
    bone = weights.argmax(1)
    for side, sign, arm in (("L", 1.0, [1, 2, 3]), ("R", -1.0, [4, 5, 6])):
        # About +y, +x turns towards -z; the right arm (-x) turns about -y.
        turn = Rotation.from_rotvec([0.0, sign * np.radians(30.0), 0.0])
        shoulder = heads[arm[0]]
        on_arm = np.isin(bone, arm)
        np.testing.assert_allclose(posed[on_arm], shoulder + turn.apply(vertices[on_arm] - shoulder), atol=1e-12)
        np.testing.assert_allclose(posed_heads[arm], shoulder + turn.apply(heads[arm] - shoulder), atol=1e-12)
        assert np.all(posed_heads[arm[1:], 2] < shoulder[2]), side
    np.testing.assert_allclose(posed[bone == 0], vertices[bone == 0])


def test_reposing_straightens_a_bent_elbow_along_the_upper_arm(convert):
    """Forearms bent 40 degrees forward: after reposing to 10 degrees down, each wrist lies on
    the line from the shoulder through the elbow, at the forearm's own length, and the
    forearm's vertices keep their distances to its bones' heads (a rigid motion)."""
    vertices, heads, weights = _arm_rig(forearm_forward=np.radians(40.0))
    posed, posed_heads = convert.repose(vertices, heads, weights, BONES, PARENTS, arm_angle_deg=10.0)
    angle = np.radians(10.0)
    bone = weights.argmax(1)
    for sign, (shoulder, elbow, wrist) in ((1.0, (1, 2, 3)), (-1.0, (4, 5, 6))):
        target = np.array([sign * np.cos(angle), 0.0, -np.sin(angle)])
        np.testing.assert_allclose(_unit(posed_heads[elbow] - posed_heads[shoulder]), target, atol=1e-12)
        np.testing.assert_allclose(posed_heads[wrist] - posed_heads[elbow], 0.25 * target, atol=1e-12)
        on_forearm = bone == elbow
        for head in (elbow, wrist):
            np.testing.assert_allclose(np.linalg.norm(posed[on_forearm] - posed_heads[head], axis=1),
                                       np.linalg.norm(vertices[on_forearm] - heads[head], axis=1), atol=1e-12)


def test_the_uv_layout_gives_each_distinct_vertex_and_uv_pair_one_uv_vertex(convert):
    """Two triangles sharing the edge 1-2: vertex 1 has one UV in both (one UV vertex), vertex
    2 two (a seam: two UV vertices); a UV off by less than the rounding is the same one."""
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    corner_uv = np.array([[[0.0, 0.0], [0.5, 0.0], [0.0, 0.5]],
                          [[0.5 + 1e-9, 0.0], [1.0, 1.0], [0.9, 0.9]]])
    verts_uv, faces_uv, uv_to_vertex = convert.uv_layout_arrays(faces, corner_uv)
    distinct = {(v, tuple(np.round(uv, 7))) for v, uv in zip(faces.ravel(), corner_uv.reshape(-1, 2))}
    assert len(verts_uv) == len(distinct) == 5
    np.testing.assert_array_equal(uv_to_vertex[faces_uv], faces)
    np.testing.assert_allclose(verts_uv[faces_uv], corner_uv, atol=1e-7)
    assert faces_uv[0, 1] == faces_uv[1, 0] and faces_uv[0, 2] != faces_uv[1, 2]


def test_the_body_component_is_the_largest_one_renumbered(convert):
    """An octahedron (8 faces) and a separate tetrahedron (4), their vertex ids interleaved:
    the octahedron is kept, its faces renumbered onto its own vertices."""
    octahedron = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    tetrahedron = np.array([[0, 1, 2], [0, 3, 1], [1, 3, 2], [2, 3, 0]])
    octahedron_ids, tetrahedron_ids = np.array([0, 2, 4, 6, 8, 9]), np.array([1, 3, 5, 7])
    faces = np.concatenate([tetrahedron_ids[tetrahedron], octahedron_ids[octahedron]])
    kept, kept_faces, face_mask = convert.body_component(faces, num_vertices=10)
    np.testing.assert_array_equal(kept, octahedron_ids)
    np.testing.assert_array_equal(face_mask, [False] * 4 + [True] * 8)
    np.testing.assert_array_equal(kept[kept_faces], faces[face_mask])
    assert kept_faces.max() == len(kept) - 1


def test_the_regressor_recovers_joints_that_are_a_linear_function_of_the_vertices(convert):
    """Joints made by a known regressor (rows summing to 1) of random shapes: fitted on all
    vertices, the fit is that regressor, exact on the held-out shapes too."""
    rng = np.random.default_rng(2)
    shapes, vertices, joints = 10, 12, 3
    template = rng.uniform(-0.5, 0.5, (vertices, 3))
    surfaces = template + 0.1 * rng.normal(size=(shapes, vertices, 3))
    surfaces[0] = template
    truth = rng.normal(size=(joints, vertices))
    truth[:, -1] += 1.0 - truth.sum(1)
    regressor, residual, fitted = convert.fit_regressor(
        surfaces, np.einsum("jn,snc->sjc", truth, surfaces), neighbours=vertices, ridge=1e-12, held_out=3)
    np.testing.assert_array_equal(fitted, np.arange(shapes) < 7)
    np.testing.assert_allclose(regressor, truth, atol=1e-6)
    assert residual.max() < 1e-8


def test_the_regressor_is_exact_on_the_template_and_reads_only_the_nearest_vertices(convert):
    """Joints that no regressor reproduces on every shape: each row still sums to 1, gives the
    template's joint exactly and weighs only the joint's nearest template vertices."""
    rng = np.random.default_rng(3)
    surfaces = rng.uniform(-0.5, 0.5, (8, 30, 3))
    joints = rng.uniform(-0.3, 0.3, (8, 2, 3))
    regressor, residual, _ = convert.fit_regressor(surfaces, joints, neighbours=10, ridge=1e-4, held_out=2)
    np.testing.assert_allclose(regressor.sum(1), 1.0, atol=1e-9)
    np.testing.assert_allclose(regressor @ surfaces[0], joints[0], atol=1e-9)
    assert residual[0].max() < 1e-9 and residual[1:].max() > 1e-3
    for row, joint in zip(regressor, joints[0]):
        nearest = np.argsort(np.linalg.norm(surfaces[0] - joint, axis=1))[:10]
        assert set(np.flatnonzero(row)) <= set(nearest)
