import jax
import numpy as np
import pytest
import trimesh

from autoavatar_jax.metrics import (
    closest_distances,
    cube_offsets,
    inside_fractions,
    point_triangle_distance,
    scan_inside,
    scan_to_prediction_mm,
    volume_change_mse,
)


def _segment_distance(p, a, b):
    ab = b - a
    length2 = ab @ ab
    t = 0.0 if length2 == 0 else np.clip((p - a) @ ab / length2, 0.0, 1.0)
    return np.linalg.norm(p - (a + t * ab))


def _reference_distance(p, triangle):
    """Plane distance when the projection falls inside the triangle, else the nearest edge."""
    a, b, c = triangle
    edges = min(_segment_distance(p, a, b), _segment_distance(p, b, c), _segment_distance(p, c, a))
    n = np.cross(b - a, c - a)
    longest2 = max((b - a) @ (b - a), (c - b) @ (c - b), (a - c) @ (a - c))
    if np.linalg.norm(n) <= 1e-9 * longest2:
        return edges
    projection = p - ((p - a) @ n / (n @ n)) * n
    e0, e1, r = b - a, c - a, projection - a
    gram = np.array([[e0 @ e0, e0 @ e1], [e0 @ e1, e1 @ e1]])
    s, t = np.linalg.solve(gram, [r @ e0, r @ e1])
    if s >= 0 and t >= 0 and s + t <= 1:
        return min(np.linalg.norm(p - projection), edges)
    return edges


def _random_triangles(rng, count):
    triangles = rng.normal(size=(count, 3, 3))
    kind = rng.integers(0, 6, size=count)
    a, b = triangles[:, 0], triangles[:, 1]
    # Collinear with c inside and beyond ab, a repeated corner, one point, a thin sliver.
    triangles[kind == 1, 2] = (a + 0.3 * (b - a))[kind == 1]
    triangles[kind == 2, 2] = (a + 2.0 * (b - a))[kind == 2]
    triangles[kind == 3, 1] = a[kind == 3]
    triangles[kind == 4] = a[kind == 4, None]
    sliver = kind == 5
    triangles[sliver, 2] = (a + 0.5 * (b - a) + 1e-3 * rng.normal(size=(count, 3)))[sliver]
    return triangles


def _jittered_sphere(rng):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    return mesh.vertices + rng.normal(0, 0.03, mesh.vertices.shape), mesh.faces


def _brute_force(points, vertices, faces):
    triangles = vertices[faces]
    pairs = point_triangle_distance(
        np.repeat(points, len(faces), axis=0), np.tile(triangles, (len(points), 1, 1))
    )
    return pairs.reshape(len(points), len(faces)).min(axis=1)


# 1. point_triangle_distance


def test_point_triangle_distance_matches_reference():
    rng = np.random.default_rng(0)
    triangles = _random_triangles(rng, 3000)
    points = rng.normal(size=(3000, 3)) * 1.5
    # Points on the triangles' planes and at their corners hit the region boundaries.
    points[:300] = triangles[:300].mean(axis=1)
    points[300:600] = triangles[300:600, 1]
    got = point_triangle_distance(points, triangles)
    expected = np.array([_reference_distance(p, t) for p, t in zip(points, triangles)])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_point_triangle_distance_hand_cases():
    triangle = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    cases = {
        (1 / 3, 1 / 3, 2.0): 2.0,  # above the centroid: face region
        (-1.0, -1.0, 0.0): np.sqrt(2.0),  # beyond corner a
        (2.0, -1.0, 1.0): np.sqrt(3.0),  # beyond corner b
        (-0.5, 2.0, 0.0): np.sqrt(1.25),  # beyond corner c
        (0.5, -2.0, 0.0): 2.0,  # beyond edge ab
        (1.0, 1.0, 1.0): np.sqrt(0.5 + 1.0),  # beyond edge bc
        (-3.0, 0.5, -4.0): 5.0,  # beyond edge ca
        (0.25, 0.25, 0.0): 0.0,  # on the face
    }
    points = np.array(list(cases))
    got = point_triangle_distance(points, np.repeat(triangle[None], len(points), axis=0))
    np.testing.assert_allclose(got, list(cases.values()), atol=1e-15)


def test_point_triangle_distance_degenerate_hand_cases():
    segment = np.array([[0.0, 0, 0], [2, 0, 0], [1, 0, 0]])  # collinear: the segment [0, 2]
    point = np.array([[0.0, 0, 0], [0, 0, 0], [0, 0, 0]])  # all corners coincide
    triangles = np.stack([segment, segment, point])
    points = np.array([[1.0, 3, 4], [5, 0, 4], [3, 4, 0]])
    np.testing.assert_allclose(point_triangle_distance(points, triangles), [5.0, 5.0, 5.0])


# 2. closest_distances


def test_closest_distances_equal_brute_force_and_trimesh():
    rng = np.random.default_rng(1)
    vertices, faces = _jittered_sphere(rng)
    # An unused vertex right at a query point must be ignored; degenerate faces (on an existing
    # edge and corner, so the surface is unchanged for trimesh) must not break it.
    points = np.concatenate([
        rng.uniform(-1.5, 1.5, size=(400, 3)),
        vertices[:50] + rng.normal(0, 1e-3, (50, 3)),
        rng.normal(size=(20, 3)) * 5.0,
    ])
    vertices = np.concatenate([vertices, points[:1]])
    i, j, k = faces[0]
    faces = np.concatenate([faces, [[i, i, j], [k, k, k]]])
    got = closest_distances(points, vertices, faces)
    np.testing.assert_allclose(got, _brute_force(points, vertices, faces), rtol=0, atol=1e-9)
    # trimesh's own point-triangle kernel over all faces is an independent brute force.
    triangles = vertices[faces[:-2]]
    kernel = trimesh.triangles.closest_point(
        np.tile(triangles, (len(points), 1, 1)), np.repeat(points, len(triangles), axis=0)
    )
    kernel = np.linalg.norm(kernel - np.repeat(points, len(triangles), axis=0), axis=1)
    np.testing.assert_allclose(got, kernel.reshape(len(points), -1).min(axis=1), rtol=0, atol=1e-9)
    # trimesh.proximity.closest_point breaks near-ties (squared distances within tol.merge = 1e-8)
    # by face orientation rather than distance, so it can report the second-best face, far off
    # relative to a distance of 1e-4; it is never closer than the exact distance.
    mesh = trimesh.Trimesh(vertices, faces[:-2], process=False)
    _, expected, _ = trimesh.proximity.closest_point(mesh, points)
    assert np.all(got <= expected + 1e-12)
    far = expected > 1e-3
    assert far.sum() > 400
    np.testing.assert_allclose(got[far], expected[far], rtol=0, atol=1e-7)


def test_closest_distances_with_very_uneven_triangles():
    rng = np.random.default_rng(2)
    fine = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    big = np.array([[-3.0, -3, 0.5], [3, -3, 0.5], [0, 4, 0.5]])
    vertices = np.concatenate([fine.vertices, big])
    faces = np.concatenate([fine.faces, [len(fine.vertices) + np.arange(3)]])
    # Points just above the big triangle, whose corners are metres away.
    above = rng.uniform(-2, 2, (100, 3)) * [1, 1, 0] + [0, 0, 0.6]
    points = np.concatenate([rng.uniform(-1, 1, (300, 3)), above])
    got = closest_distances(points, vertices, faces)
    np.testing.assert_allclose(got, _brute_force(points, vertices, faces), rtol=0, atol=1e-9)


# 3. scan_to_prediction_mm


def test_scan_to_prediction_mm_on_spheres():
    rng = np.random.default_rng(3)
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    directions = rng.normal(size=(2000, 3))
    scan = 1.01 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    # Radially, the mesh lies between the unit sphere and its closest face plane.
    a, b, c = (sphere.vertices[sphere.faces[:, k]] for k in range(3))
    normals = np.cross(b - a, c - a)
    plane_offsets = np.abs(np.einsum("ij,ij->i", normals, a)) / np.linalg.norm(normals, axis=1)
    nearest_plane = plane_offsets.min()
    mm = scan_to_prediction_mm(scan, sphere.vertices, sphere.faces)
    assert 10.0 <= mm <= (1.01 - nearest_plane) * 1000
    assert (1.01 - nearest_plane) * 1000 < 12.0  # the faceting error is small at this resolution
    assert scan_to_prediction_mm(sphere.vertices, sphere.vertices, sphere.faces) < 1e-6


# 4. inside_fractions and cube_offsets


def test_cube_offsets_reproducible_and_in_cube():
    offsets = cube_offsets(7)
    assert offsets.shape == (10, 3)
    np.testing.assert_array_equal(offsets, cube_offsets(7))
    assert not np.array_equal(offsets, cube_offsets(8))
    assert np.abs(offsets).max() <= 0.025
    typed = cube_offsets(jax.random.key(3), 5, 0.1)
    np.testing.assert_array_equal(typed, cube_offsets(jax.random.key(3), 5, 0.1))
    assert np.abs(typed).max() <= 0.05
    raw = cube_offsets(jax.random.PRNGKey(3), 5)
    np.testing.assert_array_equal(raw, cube_offsets(jax.random.PRNGKey(3), 5))
    assert not np.array_equal(raw, cube_offsets(jax.random.PRNGKey(4), 5))
    many = cube_offsets(0, count=20000, size=0.2)
    assert np.abs(many).max() <= 0.1
    np.testing.assert_allclose(many.mean(axis=0), 0.0, atol=3e-3)
    np.testing.assert_allclose(many.var(axis=0), 0.2**2 / 12, rtol=0.05)


def _ball(center, radius):
    return lambda points: np.linalg.norm(points - center, axis=1) < radius


def test_inside_fractions_match_direct_count():
    axis = np.linspace(-0.3, 0.3, 7)
    centers = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    offsets = cube_offsets(0, count=10, size=0.2)
    balls = [(np.zeros(3), 0.2), (np.array([0.05, 0, 0]), 0.25)]
    exact = np.array([
        [np.mean([np.linalg.norm(c + o - center) < radius for o in offsets]) for c in centers]
        for center, radius in balls
    ])
    assert 0 < exact.mean() < 1 and np.any((exact > 0) & (exact < 1))
    np.testing.assert_array_equal(inside_fractions(_ball(*balls[0]), centers, offsets), exact[0])
    frames = np.stack([centers, centers])
    per_frame = inside_fractions([_ball(*ball) for ball in balls], frames, offsets)
    np.testing.assert_array_equal(per_frame, exact)
    shared = inside_fractions(_ball(*balls[0]), frames, offsets)
    np.testing.assert_array_equal(shared, exact[[0, 0]])


def test_inside_fractions_half_space_is_half():
    offsets = cube_offsets(1, count=20000)
    centers = np.array([[0.0, 0, 0], [0.3, -1, 2]])
    def inside(points):
        """The half-space x < 0 near the first centre, x < 0.3 near the second."""
        return points[:, 0] < np.where(points[:, 1] < -0.5, 0.3, 0.0)

    fractions = inside_fractions(inside, centers, offsets)
    np.testing.assert_allclose(fractions, 0.5, atol=0.015)


# 5. scan_inside


def test_scan_inside_agrees_with_contains_on_closed_meshes():
    rng = np.random.default_rng(5)
    sphere = trimesh.creation.icosphere(subdivisions=3)
    torus = trimesh.creation.torus(1.0, 0.35, major_sections=24, minor_sections=12)
    torus = trimesh.Trimesh(torus.vertices + rng.normal(0, 0.01, torus.vertices.shape), torus.faces)
    for mesh in (sphere, torus):
        assert mesh.is_watertight and mesh.volume > 0
        # Near the vertices, where the closest feature is often a vertex or an edge.
        corners = mesh.vertices[rng.integers(0, len(mesh.vertices), 3000)]
        points = np.concatenate([
            rng.uniform(-1.5, 1.5, (3000, 3)), corners + rng.normal(0, 0.03, (3000, 3))
        ])
        points = points[closest_distances(points, mesh.vertices, mesh.faces) > 1e-3]
        inside = scan_inside(mesh.vertices, mesh.faces, points)
        np.testing.assert_array_equal(inside, mesh.contains(points))


def test_scan_inside_at_a_sharp_spike():
    # Around the apex of a thin pyramid the closest point is the apex or an edge for most points,
    # shared by faces whose normals point in nearly opposite directions: the normal of an
    # arbitrary one of them misclassifies many of these points, the pseudo-normals none.
    vertices = np.array([[-0.1, -0.1, 0], [0.1, -0.1, 0], [0.1, 0.1, 0], [-0.1, 0.1, 0], [0, 0, 1]])
    faces = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4], [0, 2, 1], [0, 3, 2]])
    pyramid = trimesh.Trimesh(vertices, faces, process=False)
    assert pyramid.is_watertight and pyramid.volume > 0
    directions = np.random.default_rng(8).normal(size=(3000, 3))
    points = vertices[4] + 0.05 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    np.testing.assert_array_equal(scan_inside(vertices, faces, points), pyramid.contains(points))


def test_scan_inside_on_open_scan():
    rng = np.random.default_rng(6)
    sphere = trimesh.creation.icosphere(subdivisions=3)
    centroids = sphere.triangles_center
    scan = trimesh.Trimesh(sphere.vertices, sphere.faces[centroids[:, 2] < 0.7])
    assert not scan.is_watertight
    low = trimesh.Trimesh(scan.vertices, scan.faces[scan.triangles_center[:, 2] < 0.5])
    surface, face = trimesh.sample.sample_surface(low, 4000, seed=6)
    depth = rng.uniform(1e-3, 0.02, len(surface))[:, None]
    normals = low.face_normals[face]
    assert scan_inside(scan.vertices, scan.faces, surface - depth * normals).all()
    assert not scan_inside(scan.vertices, scan.faces, surface + depth * normals).any()


# 6. volume_change_mse


def test_volume_change_mse_matches_loop_and_ignores_masked():
    rng = np.random.default_rng(7)
    scan, predicted = rng.uniform(size=(2, 6, 40))
    keep = rng.uniform(size=40) < 0.7
    total, count = 0.0, 0
    for t in range(1, 6):
        for v in range(40):
            if keep[v]:
                change = (scan[t, v] - scan[t - 1, v]) - (predicted[t, v] - predicted[t - 1, v])
                total += change**2
                count += 1
    expected = total / count
    assert volume_change_mse(scan, predicted, keep) == pytest.approx(expected, rel=1e-12)
    changed = predicted.copy()
    changed[:, ~keep] = rng.uniform(size=(6, (~keep).sum()))
    assert volume_change_mse(scan, changed, keep) == pytest.approx(expected, rel=1e-12)
    assert volume_change_mse(scan, scan + 0.25, keep) == pytest.approx(0.0, abs=1e-15)


# 7. errors


def test_errors():
    sphere = trimesh.creation.icosphere(subdivisions=1)
    vertices, faces = sphere.vertices, sphere.faces
    points = np.zeros((4, 3))
    with pytest.raises(ValueError, match=r"scan_vertices must be \(S,3\), got \(5, 2\)"):
        scan_to_prediction_mm(np.zeros((5, 2)), vertices, faces)
    nan_scan = np.zeros((4, 3))
    nan_scan[0, :] = np.nan
    with pytest.raises(ValueError, match="scan_vertices holds 3 NaN values"):
        scan_to_prediction_mm(nan_scan, vertices, faces)
    with pytest.raises(ValueError, match="mesh_vertices holds 1 infinite values"):
        scan_to_prediction_mm(points, np.concatenate([vertices, [[np.inf, 0, 0]]]), faces)
    with pytest.raises(ValueError, match=f"mesh_faces indexes vertex {len(vertices)} but mesh_"):
        scan_to_prediction_mm(points, vertices, np.concatenate([faces, [[0, 1, len(vertices)]]]))
    with pytest.raises(ValueError, match="mesh_faces indexes vertex -1"):
        scan_to_prediction_mm(points, vertices, np.concatenate([faces, [[0, 1, -1]]]))
    with pytest.raises(ValueError, match="mesh_faces must hold integer"):
        scan_to_prediction_mm(points, vertices, faces.astype(float))
    with pytest.raises(ValueError, match="scan_vertices is empty"):
        scan_to_prediction_mm(np.zeros((0, 3)), vertices, faces)
    with pytest.raises(ValueError, match="the predicted mesh has no faces"):
        closest_distances(points, vertices, np.zeros((0, 3), dtype=int))
    with pytest.raises(ValueError, match="the predicted mesh has no faces"):
        scan_to_prediction_mm(points, vertices, np.zeros((0, 3), dtype=int))
    with pytest.raises(ValueError, match=r"triangles must be \(P,3,3\)"):
        point_triangle_distance(points, np.zeros((3, 3, 3)))
    with pytest.raises(ValueError, match="the scan has no faces"):
        scan_inside(vertices, np.zeros((0, 3), dtype=int), points)
    with pytest.raises(ValueError, match=r"scan_faces must be \(F,3\)"):
        scan_inside(vertices, faces[:, :2], points)
    with pytest.raises(ValueError, match="scan_vertices is empty"):
        scan_inside(np.zeros((0, 3)), np.zeros((0, 3), dtype=int), points)

    fractions = np.zeros((3, 5))
    with pytest.raises(ValueError, match="scan_fractions needs at least 2 frames"):
        volume_change_mse(fractions[:1], fractions[:1], np.ones(5, bool))
    with pytest.raises(ValueError, match="predicted_fractions must match"):
        volume_change_mse(fractions, fractions[:2], np.ones(5, bool))
    with pytest.raises(ValueError, match=r"keep must be a \(5,\) bool array"):
        volume_change_mse(fractions, fractions, np.ones(5))
    with pytest.raises(ValueError, match="keep selects no vertex"):
        volume_change_mse(fractions, fractions, np.zeros(5, bool))
    with_nan = fractions.copy()
    with_nan[1, 2] = np.nan
    with pytest.raises(ValueError, match="predicted_fractions holds 1 NaN values"):
        volume_change_mse(fractions, with_nan, np.ones(5, bool))

    offsets = cube_offsets(0)
    with pytest.raises(ValueError, match="inside must return a bool"):
        inside_fractions(lambda p: p[:, 0], points, offsets)
    with pytest.raises(ValueError, match="one function per frame"):
        inside_fractions([_ball(np.zeros(3), 1.0)], np.zeros((2, 4, 3)), offsets)
    with pytest.raises(ValueError, match=r"centers must be \(T,V,3\) or \(V,3\)"):
        inside_fractions(_ball(np.zeros(3), 1.0), np.zeros((4, 2)), offsets)
    with pytest.raises(ValueError, match="count must be at least 1"):
        cube_offsets(0, count=0)
    with pytest.raises(ValueError, match="key_or_seed must be an int seed or a JAX key"):
        cube_offsets(np.array([0.5, 1.5]))
