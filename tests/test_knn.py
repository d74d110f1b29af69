"""The k-NN: the cell list against a numpy brute force (random clouds, the body's observers,
queries that all fall back, the cases its exactness test must reject), under jit and vmap,
and the gradients of what reads its indices."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autoavatar_jax.body.model import vertex_normals
from autoavatar_jax.body.observers import farthest_point_observers
from autoavatar_jax.model import neighbours as N
from autoavatar_jax.model.neighbours import build_cell_list, cell_candidates, knn, knn_blocked, region_boundary

from helpers import jit_once

# Enough queries for the cell list (N.CELL_LIST_MIN_QUERIES) and several fallback chunks;
# the clouds' tests share it, so that their programs compile once.
QUERIES = 1500


def brute_force(queries, observers, k: int):
    """Indices (P,k) of the k nearest, nearest first, and the distances (P,M), in float64."""
    offset = np.asarray(queries, np.float64)[:, None] - np.asarray(observers, np.float64)[None]
    distance = np.linalg.norm(offset, axis=-1)
    return np.argsort(distance, axis=1, kind="stable")[:, :k], distance


def assert_nearest(indices, queries, observers):
    """indices (P,k) are the brute force's, or where not, a float32 tie: the squared distances
    of the observer returned and the expected one agree to the rounding of the blocked
    search's |o|^2 - 2 q.o, 2e-6 of |q|^2 + |o|^2 for each."""
    indices = np.asarray(indices)
    expected, distance = brute_force(queries, observers, indices.shape[1])
    queries, observers = np.asarray(queries, np.float64), np.asarray(observers, np.float64)
    magnitude = np.sum(queries**2, axis=1, keepdims=True) + np.sum(observers**2, axis=1)
    pick = lambda values, rows: np.take_along_axis(values, rows, axis=1)  # noqa: E731
    tolerance = 2e-6 * (pick(magnitude, indices) + pick(magnitude, expected))
    gap = np.abs(pick(distance, indices) ** 2 - pick(distance, expected) ** 2)
    differ = (indices != expected) & (gap > tolerance)
    assert not differ.any(), f"{int(differ.sum())} neighbours differ beyond a tie"
    assert all(len(set(row)) == len(row) for row in indices.tolist())


def cloud(seed: int, count: int, spread: float = 1.0):
    return np.random.default_rng(seed).uniform(-spread, spread, (count, 3)).astype(np.float32)


def hollow_cloud(seed: int, count: int, radius: float):
    """count observers uniform in the cube [-1,1]^3 outside the ball of radius at 0."""
    points = cloud(seed, 4 * count)
    return points[np.linalg.norm(points, axis=1) > radius][:count]


@functools.cache
def cell_search(k: int):
    """The cell list's own answer, exactness flags and cell edge: (queries, observers) ->
    ((P,k), (P,), ())."""

    def search(queries, observers):
        cells = build_cell_list(observers, k)
        return *cell_candidates(cells, queries, k), cells.cell_size

    return jit_once(search)


@pytest.fixture(scope="module")
def body_points(synthetic):
    """The built-in body's observers (3928,3) and its vertices and unit normals (6890,3)."""
    model, _ = synthetic
    vertices = np.asarray(model.v_template)
    normals = np.asarray(vertex_normals(model.v_template, model.faces))
    return vertices[farthest_point_observers(vertices)], vertices, normals


def test_the_blocked_search_is_exact():
    queries = jax.random.normal(jax.random.key(0), (5000, 3))
    observers = jax.random.normal(jax.random.key(1), (257, 3))
    indices = np.asarray(knn_blocked(queries, observers, 20))
    nearest, distance = brute_force(queries, observers, 20)
    np.testing.assert_array_equal(np.sort(indices, axis=1), np.sort(nearest, axis=1))
    np.testing.assert_array_equal(indices[:, 0], distance.argmin(axis=1))


def test_the_blocked_search_takes_the_nearest_blocks_exactly_on_a_surface():
    # Observers on a sphere and queries along its normals, as the height encoding asks: the k
    # nearest come from the k blocks of nearest minima, whatever the block boundaries (1003
    # observers is no multiple of the block size).
    rng = np.random.default_rng(0)
    observers = rng.normal(size=(1003, 3))
    observers /= np.linalg.norm(observers, axis=1, keepdims=True)
    queries = observers[rng.choice(1003, 400)] * rng.uniform(0.9, 1.1, (400, 1))
    for k in (1, 8, 20):
        indices = np.asarray(knn_blocked(jnp.asarray(queries, jnp.float32), jnp.asarray(observers, jnp.float32), k))
        got = np.linalg.norm(observers[indices] - queries[:, None], axis=-1)
        expected = np.sort(brute_force(queries, observers, k)[1], axis=1)[:, :k]
        np.testing.assert_allclose(got, expected, atol=1e-6)
    with pytest.raises(ValueError, match="at least k = 8 observers, got 5"):
        knn_blocked(jnp.zeros((3, 3)), jnp.zeros((5, 3)), 8)


@pytest.mark.parametrize("count, k", [(1283, 20), (600, 8), (333, 1)])
def test_random_clouds_match_brute_force(count, k):
    # No observer count is a multiple of the run capacity or the block size; a fifth of the
    # queries lie outside the observers' box.
    observers = cloud(count, count)
    queries = cloud(count + 1, QUERIES, spread=1.25)
    assert count >= N.CELL_LIST_MIN_OBSERVERS_PER_NEIGHBOUR * k
    assert_nearest(knn(queries, observers, k), queries, observers)


def test_few_observers_or_queries_take_the_blocked_search():
    observers = cloud(0, 300)
    queries = cloud(1, 200)
    np.testing.assert_array_equal(knn(queries, observers, 8), knn_blocked(queries, observers, 8))
    assert_nearest(knn(queries, observers, 8), queries, observers)
    with pytest.raises(ValueError, match="at least k = 8 observers, got 5"):
        knn(queries, observers[:5], 8)


@pytest.mark.parametrize("k", [8, 20])
def test_body_observers_on_near_and_far_from_the_surface(body_points, k):
    observers, vertices, normals = body_points
    rng = np.random.default_rng(k)
    picked = rng.choice(len(vertices), 2000)
    # On the surface, a few millimetres off it, the height range's centimetres, and metres away.
    offsets = np.concatenate([np.zeros(500), rng.uniform(-0.005, 0.005, 500), rng.uniform(-0.02, 0.08, 500),
                              rng.uniform(1.0, 3.0, 500) * rng.choice([-1, 1], 500)])
    queries = (vertices[picked] + offsets[:, None] * normals[picked]).astype(np.float32)
    assert_nearest(knn(queries, observers, k), queries, observers)


def test_every_query_outside_the_grid_falls_back():
    observers = hollow_cloud(11, 2000, 0.6)
    directions = cloud(7, QUERIES)
    queries = (5.0 * directions / np.linalg.norm(directions, axis=1, keepdims=True)).astype(np.float32)
    _, exact, _ = cell_search(8)(queries, observers)
    assert not np.asarray(exact).any()
    assert QUERIES > 4 * N.FALLBACK_CHUNK
    assert_nearest(knn(queries, observers, 8), queries, observers)


def test_region_boundary_is_the_nearest_cell_beyond_the_27():
    # Each grid cell as a box: no cell outside a query's 27 lies nearer than region_boundary
    # (an observer in it could be missed), and from inside the grid the nearest one lies at it.
    observers = cloud(600, 600)
    queries = np.concatenate([cloud(19, 1000, spread=1.25), cloud(20, 200, spread=3.0)])
    cells = jit_once(functools.partial(build_cell_list, k=8))(observers)
    boundary = np.asarray(jit_once(region_boundary)(cells, queries), np.float64)
    origin, edge, shape = np.asarray(cells.origin, np.float64), float(cells.cell_size), np.asarray(cells.shape)
    assert (shape >= 5).all()
    cell = np.clip(np.floor((queries - origin) / edge), -2, shape + 1)
    grid = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), axis=-1).reshape(-1, 3)
    low = origin + grid * edge
    box_distance = np.linalg.norm(queries[:, None] - np.clip(queries[:, None], low, low + edge), axis=-1)
    beyond = (np.abs(grid[None] - cell[:, None]) > 1).any(axis=-1)
    nearest_beyond = np.where(beyond, box_distance, np.inf).min(axis=1)
    assert (boundary <= nearest_beyond + 1e-6).all()
    in_grid = ((cell >= 0) & (cell < shape)).all(axis=1)
    np.testing.assert_allclose(boundary[in_grid], nearest_beyond[in_grid], rtol=1e-5, atol=1e-6)


def test_exactness_test_rejects_what_the_cells_cannot_answer():
    # A cloud with an empty ball of 0.6 in its middle: the 27 cells around its centre (at most
    # 1.5 cells from it to their box's faces) hold fewer than k observers within their faces;
    # near the hollow's edge some cells do and some do not.
    observers = hollow_cloud(11, 2000, 0.6)
    directions = cloud(13, 1000)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    centre = 0.02 * directions[:500]
    edge = np.random.default_rng(14).uniform(0.3, 0.6, (500, 1)) * directions[500:]
    queries = np.concatenate([centre, edge, cloud(15, 500, spread=0.9)]).astype(np.float32)
    indices, exact, cell_size = (np.asarray(x) for x in cell_search(8)(queries, observers))
    assert cell_size < 0.35
    assert not exact[:500].any()
    assert 0.0 < exact[500:].mean() < 1.0
    assert_nearest(indices[exact], queries[exact], observers)
    assert_nearest(knn(queries, observers, 8), queries, observers)


def test_exactness_test_rejects_cells_cut_short():
    # 300 observers within 0.1 mm of one point: no grid within the cell budget splits them into
    # runs of N.run_capacity(8) = 40, so the runs around them are cut short. The clump is near
    # the origin, where the fallback's |o|^2 - 2 q.o still tells its observers apart.
    clump = np.array([0.01, 0.02, 0.03]) + 1e-4 * cloud(12, 300)
    observers = np.concatenate([cloud(16, 1700), clump]).astype(np.float32)
    queries = np.concatenate([np.array([0.01, 0.02, 0.03]) + 1e-3 * cloud(17, 1000), cloud(18, 500)]).astype(np.float32)
    _, exact, _ = cell_search(8)(queries, observers)
    assert not np.asarray(exact)[:1000].any()
    assert_nearest(knn(queries, observers, 8), queries, observers)


def test_jit_and_vmap_with_one_query_a_lane():
    observers = jnp.asarray(cloud(600, 600))
    queries = cloud(601, QUERIES, spread=1.25)
    one_a_lane = jax.vmap(lambda query: knn(query[None], observers, 8)[0])
    # Shared observers: the lanes' queries are flattened into one search.
    jaxpr = jax.make_jaxpr(one_a_lane)(queries)
    assert [equation.invars[0].aval.shape for equation in jaxpr.eqns
            if equation.primitive.name == "custom_vmap_call"] == [(QUERIES, 3)]
    assert_nearest(one_a_lane(queries), queries, observers)
    nested = jit_once(jax.vmap(one_a_lane))(queries.reshape(3, QUERIES // 3, 3))
    assert_nearest(nested.reshape(QUERIES, 8), queries, observers)
    # Observers of each lane's own: each lane searches its own.
    mirrored = jnp.stack([observers, -observers])
    per_lane = jax.vmap(lambda o: knn(queries, o, 8))(mirrored)
    assert_nearest(per_lane[0], queries, observers)
    assert_nearest(per_lane[1], queries, -observers)


def test_gradients_pass_through_the_query_geometry():
    observers = jnp.asarray(cloud(600, 600))
    queries = jnp.asarray(cloud(601, QUERIES, spread=1.25))

    def spread(points):
        # What the decoder reads: distances to the neighbours, differentiable in the queries.
        return jnp.sum((points[:, None, :] - observers[knn(points, observers, 8)]) ** 2)

    nearest, _ = brute_force(queries, observers, 8)
    expected = 2.0 * np.sum(np.asarray(queries)[:, None] - np.asarray(observers)[nearest], axis=1)
    np.testing.assert_allclose(jit_once(jax.grad(spread))(queries), expected, rtol=1e-5, atol=1e-5)
    one_a_lane = jit_once(jax.vmap(jax.grad(lambda point: spread(point[None]))))(queries)
    np.testing.assert_allclose(one_a_lane, expected, rtol=1e-5, atol=1e-5)
    steps = jit_once(jax.grad(lambda points: jax.lax.scan(lambda total, scale: (total + spread(scale * points), None),
                                                          0.0, jnp.array([1.0, 1.0]))[0]))(queries)
    np.testing.assert_allclose(steps, 2 * expected, rtol=1e-5, atol=1e-4)
