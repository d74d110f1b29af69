import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from autoavatar_jax.meshing import SMALLEST_CHUNK, GridSpec, chunk_sizes, dense_mesh, grid_for_box, mesh_sdf

CENTRE = np.array([0.02, -0.01, 0.03])


def sphere_sdf(args, points):
    return jnp.linalg.norm(points - args["centre"], axis=-1) - args["radius"]


def doubled_sphere_sdf(args, points):
    return 2.0 * sphere_sdf(args, points)


def sphere_args(radius, centre=CENTRE):
    return {"centre": jnp.asarray(centre, jnp.float32), "radius": jnp.float32(radius)}


def sphere_grid(radius, resolution, start_resolution=16):
    return grid_for_box(CENTRE - radius, CENTRE + radius, resolution, start_resolution=start_resolution)


def assert_same_mesh(a, b):
    assert a.vertices.shape == b.vertices.shape and a.vertices.shape[0] > 0
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-6, rtol=0)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.dense_queries == b.dense_queries == b.queries


def test_sphere_equals_dense_with_under_an_eighth_of_the_queries():
    radius = 0.3
    grid = sphere_grid(radius, 64)
    fine = mesh_sdf(sphere_sdf, sphere_args(radius), grid)
    dense = dense_mesh(sphere_sdf, sphere_args(radius), grid)
    assert_same_mesh(fine, dense)
    assert fine.vertices.dtype == np.float32 and fine.faces.dtype == np.int32
    assert fine.dense_queries == 65**3
    assert fine.queries < fine.dense_queries / 8
    distance = np.linalg.norm(fine.vertices - CENTRE, axis=1)
    np.testing.assert_allclose(distance, radius, atol=1e-3)
    mesh = trimesh.Trimesh(fine.vertices, fine.faces, process=False)
    assert mesh.is_watertight
    assert mesh.volume > 0
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * radius**3, rel=0.02)
    # Outward winding: face normals point away from the centre (marching cubes leaves a few
    # slivers of ~1e-15 m^2, too small to have a normal).
    outward = np.sum(mesh.face_normals * (mesh.triangles_center - CENTRE), axis=1)
    assert np.all(outward[mesh.area_faces > 1e-12] > 0)


def test_nonzero_level_is_the_offset_surface():
    radius, level = 0.25, 0.05
    grid = sphere_grid(radius + level, 32, start_resolution=8)
    fine = mesh_sdf(sphere_sdf, sphere_args(radius), grid, start_resolution=8, level=level)
    assert_same_mesh(fine, dense_mesh(sphere_sdf, sphere_args(radius), grid, level=level))
    np.testing.assert_allclose(np.linalg.norm(fine.vertices - CENTRE, axis=1), radius + level, atol=3e-3)


def spheres_and_torus_sdf(args, points):
    a = jnp.linalg.norm(points - args["a"], axis=-1) - args["radius"]
    b = jnp.linalg.norm(points - args["b"], axis=-1) - args["radius"]
    # A torus in the plane x = b[0], around sphere b without touching it.
    q = points - args["b"]
    ring = jnp.sqrt(q[:, 1] ** 2 + q[:, 2] ** 2) - args["major"]
    torus = jnp.sqrt(ring**2 + q[:, 0] ** 2) - args["minor"]
    return jnp.minimum(jnp.minimum(a, b), torus)


def test_separate_components_with_a_thin_gap_equal_dense():
    radius, gap, major, minor = 0.2, 0.04, 0.3, 0.04
    args = {
        "a": jnp.array([-(radius + gap / 2), 0.0, 0.0]),
        "b": jnp.array([radius + gap / 2, 0.0, 0.0]),
        "radius": jnp.float32(radius),
        "major": jnp.float32(major),
        "minor": jnp.float32(minor),
    }
    half = np.array([2 * radius + gap / 2, major + minor, major + minor])
    grid = grid_for_box(-half, half, 128, start_resolution=16)
    coarse_cell = grid.voxel * 128 / 16
    assert grid.voxel < gap < coarse_cell
    fine = mesh_sdf(spheres_and_torus_sdf, args, grid, start_resolution=16)
    assert_same_mesh(fine, dense_mesh(spheres_and_torus_sdf, args, grid))
    assert fine.queries < 0.25 * fine.dense_queries
    parts = trimesh.Trimesh(fine.vertices, fine.faces, process=False).split(only_watertight=False)
    assert len(parts) == 3
    assert all(part.is_watertight and part.volume > 0 for part in parts)
    assert sorted(part.euler_number for part in parts) == [0, 2, 2]


def test_frames_with_new_args_never_retrace():
    traces = []

    def counted_sphere(args, points):
        traces.append(points.shape)
        return sphere_sdf(args, points)

    grid = sphere_grid(0.3, 32, start_resolution=8)
    volumes = []
    for radius in (0.2, 0.25, 0.3):
        result = mesh_sdf(counted_sphere, sphere_args(radius), grid, start_resolution=8, chunk=1000)
        volumes.append(trimesh.Trimesh(result.vertices, result.faces, process=False).volume)
    assert traces == [(1000, 3)]
    np.testing.assert_allclose(volumes, [4 / 3 * np.pi * r**3 for r in (0.2, 0.25, 0.3)], rtol=0.05)


def test_a_level_is_evaluated_in_calls_about_its_own_size():
    """Full chunks, then the rest padded to a power of two: the level sizes of a 128^3 body mesh
    (1530, 5920, 21199, 72076 points) take 2048, 8192, 32768 and 32768 + 32768 + 8192 points
    instead of a whole chunk each."""
    assert SMALLEST_CHUNK == 2048
    assert [chunk_sizes(n, 32768) for n in (1530, 5920, 21199, 72076)] == [
        [2048], [8192], [32768], [32768, 32768, 8192]]
    assert chunk_sizes(0, 32768) == [] and chunk_sizes(65536, 32768) == [32768, 32768]
    assert chunk_sizes(1, 32768) == [2048] and chunk_sizes(2049, 32768) == [4096]
    # A chunk below the smallest size, or not a power of two, bounds every call.
    assert chunk_sizes(700, 1000) == [1000] and chunk_sizes(2500, 3000) == [3000]
    assert chunk_sizes(7000, 3000) == [3000, 3000, 2048]

    traces = []

    def counted_sphere(args, points):
        traces.append(points.shape[0])
        return sphere_sdf(args, points)

    grid = sphere_grid(0.3, 64)
    for radius in (0.3, 0.25):
        result = mesh_sdf(counted_sphere, sphere_args(radius), grid, chunk=8192)
        assert_same_mesh(result, dense_mesh(sphere_sdf, sphere_args(radius), grid))
    # Each size traced once, for both frames; at most four sizes from 2048 to 8192.
    assert len(traces) == len(set(traces)) >= 2 and set(traces) <= {2048, 4096, 8192}, traces


def test_no_sign_change_gives_an_empty_mesh_with_queries_counted():
    grid = sphere_grid(0.3, 32, start_resolution=8)
    outside = sphere_args(0.1, centre=CENTRE + 5.0)
    for result in (mesh_sdf(sphere_sdf, outside, grid, start_resolution=8), dense_mesh(sphere_sdf, outside, grid)):
        assert result.vertices.shape == (0, 3) and result.faces.shape == (0, 3)
        assert result.queries > 0
    assert mesh_sdf(sphere_sdf, outside, grid, start_resolution=8).queries == 9**3


def test_non_exact_sdf_with_its_lipschitz_constant_equals_dense():
    radius = 0.3
    grid = sphere_grid(radius, 64)
    fine = mesh_sdf(doubled_sphere_sdf, sphere_args(radius), grid, lipschitz=2.0)
    assert_same_mesh(fine, dense_mesh(doubled_sphere_sdf, sphere_args(radius), grid))
    # Scaling the field and the bound together refines exactly the same cells.
    assert fine.queries == mesh_sdf(sphere_sdf, sphere_args(radius), grid).queries


def test_underestimated_lipschitz_can_miss_a_feature_inside_one_coarse_cell():
    grid = sphere_grid(0.3, 64)
    coarse_cell = 4 * grid.voxel
    tiny = sphere_args(0.4 * coarse_cell, centre=grid.origin + 8.5 * coarse_cell)

    def tripled_sphere_sdf(args, points):
        return 3.0 * sphere_sdf(args, points)

    dense = dense_mesh(tripled_sphere_sdf, tiny, grid)
    assert_same_mesh(mesh_sdf(tripled_sphere_sdf, tiny, grid, lipschitz=3.0), dense)
    # Read as a distance, the corner values say the cell is empty and it is never refined.
    assert mesh_sdf(tripled_sphere_sdf, tiny, grid, lipschitz=1.0).faces.shape == (0, 3)


def test_signs_from_neighbours_match_a_point_by_point_search():
    """The final grid's sign proofs (`meshing._signs_from_neighbours`, shifted views of the
    whole grid) against a loop over each point's 26 neighbours: a point is proven when an
    evaluated neighbour's |value - level| exceeds the bound times their distance, and not
    when neighbours prove both signs (an SDF steeper than the bound), which then asks for
    its value."""
    from autoavatar_jax import meshing

    rng = np.random.default_rng(3)
    shape, voxel, level, lipschitz = (6, 5, 4), 0.01, 0.002, 1.5
    grid = GridSpec(np.zeros(3), voxel, shape)
    values = rng.uniform(-0.06, 0.06, shape).astype(np.float32)
    known = rng.random(shape) < 0.4
    ids = np.flatnonzero(~known)
    proven, sign = meshing._signs_from_neighbours(ids, values.reshape(-1), known.reshape(-1), grid, level, lipschitz)
    conflicts = 0
    for index, i in enumerate(ids):
        point = np.array(np.unravel_index(i, shape))
        signs = set()
        for offset in np.array(np.meshgrid(*[(-1, 0, 1)] * 3, indexing="ij")).reshape(3, -1).T:
            q = point + offset
            if not offset.any() or (q < 0).any() or (q >= shape).any() or not known[tuple(q)]:
                continue
            if abs(values[tuple(q)] - level) > lipschitz * voxel * np.linalg.norm(offset):
                signs.add(float(np.sign(values[tuple(q)] - level)))
        assert proven[index] == (len(signs) == 1), (point, signs)
        if len(signs) == 1:
            assert sign[index] == signs.pop()
        conflicts += len(signs) == 2
    assert proven.any() and (~proven).any() and conflicts > 0


def test_grid_for_box_covers_the_box_with_refinable_cells():
    lower, upper, margin = np.array([-0.3, -0.5, -0.1]), np.array([0.4, 0.6, 0.2]), 0.1
    grid = grid_for_box(lower, upper, 64, margin=margin, start_resolution=16)
    assert isinstance(grid, GridSpec)
    assert grid.voxel == pytest.approx((1.1 + 2 * margin) / 64)
    cells = np.array(grid.shape) - 1
    assert cells.max() == 64 and np.all(cells % 4 == 0)
    far = grid.origin + cells * grid.voxel
    assert np.all(grid.origin <= lower - margin + 1e-12) and np.all(far >= upper + margin - 1e-12)
    # Rounded up by less than one refinement block per axis, symmetrically about the box centre.
    assert np.all(cells * grid.voxel < (upper - lower + 2 * margin) + 4 * grid.voxel)
    np.testing.assert_allclose((grid.origin + far) / 2, (lower + upper) / 2, atol=1e-12)


def nan_beyond(args, points):
    return jnp.where(points[:, 0] > 0.2, jnp.nan, sphere_sdf(args, points))


def wrong_shape(args, points):
    return sphere_sdf(args, points)[:, None]


GRID = grid_for_box(-np.ones(3) * 0.3, np.ones(3) * 0.3, 32, start_resolution=8)


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: grid_for_box(-np.ones(3), np.ones(3), 8, start_resolution=16), "start_resolution"),
        (lambda: grid_for_box(-np.ones(3), np.ones(3), 48, start_resolution=16), "resolution"),
        (lambda: grid_for_box(-np.ones(3), np.ones(3), 16, start_resolution=1), "start_resolution"),
        (lambda: grid_for_box(np.ones(3), np.array([2.0, 0.5, 2.0]), 16), "lower"),
        (lambda: mesh_sdf(sphere_sdf, sphere_args(0.2), GRID, start_resolution=1), "start_resolution"),
        (lambda: mesh_sdf(sphere_sdf, sphere_args(0.2), GRID, start_resolution=64), "start_resolution"),
        (lambda: mesh_sdf(sphere_sdf, sphere_args(0.2), GRID, start_resolution=8, chunk=0), "chunk"),
        (lambda: dense_mesh(sphere_sdf, sphere_args(0.2), GRID, chunk=0), "chunk"),
        (lambda: mesh_sdf(sphere_sdf, sphere_args(0.2), GRID._replace(shape=(33, 33, 31)), start_resolution=8), "grid"),
        (lambda: mesh_sdf(wrong_shape, sphere_args(0.2), GRID, start_resolution=8, chunk=500), r"\(500,\).*\(500, 1\)"),
        (lambda: mesh_sdf(nan_beyond, sphere_args(0.2), GRID, start_resolution=8), "non-finite"),
    ],
)
def test_bad_arguments_raise_value_error_naming_them(call, name):
    with pytest.raises(ValueError, match=name):
        call()


def test_non_finite_message_counts_the_points():
    xs = GRID.origin[0] + GRID.voxel * np.arange(GRID.shape[0])
    expected = int(np.sum(xs.astype(np.float32) > 0.2)) * GRID.shape[1] * GRID.shape[2]
    message = rf"non-finite values at {expected} of {np.prod(GRID.shape)} points \({expected} NaN, 0 inf\)"
    with pytest.raises(ValueError, match=message):
        dense_mesh(nan_beyond, sphere_args(0.2), GRID)
