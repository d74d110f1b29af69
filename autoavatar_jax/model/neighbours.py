"""Exact k nearest observers of query points: a cell list over the observers with an exact
blocked search as its fallback.

`knn` is the entry point (re-exported by `model.decoder`). It reads each query's candidates
from the grid cells around it, checks per query that they hold its k nearest for certain,
and gives the few queries where that check fails to `knn_blocked`, which scans every observer.
The grid is built inside the call from the observers, which change every frame and are traced,
so every shape is derived from M, k and P alone.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

KNN_CHUNK = 4096
# With fewer observers than this many per neighbour, or fewer queries than this, the blocked
# search alone is as fast as building the grid and searching it.
CELL_LIST_MIN_OBSERVERS_PER_NEIGHBOUR = 64
CELL_LIST_MIN_QUERIES = 1024
# A run (3 cells along the last axis) holds at most this many observers per neighbour.
RUN_CAPACITY_PER_NEIGHBOUR = 5.0
# The grid holds at most this many cells per observer.
CELLS_PER_OBSERVER = 8
# Queries that fail the exactness test go through the blocked search this many at a time.
FALLBACK_CHUNK = 256
# A tolerance on the region's boundary, in cell edges, beside one for the rounding of the coordinates.
BOUNDARY_TOLERANCE = 1e-3
# The 9 columns (dx, dy) of the 3 x 3 x 3 cells around a query's cell, its own first and the
# corners last: XLA:CPU's top_k is quicker when the nearest candidates come early.
COLUMN_OFFSETS = np.array([(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)])


def _squared_norm(offset, axis: int = -1):
    """The squared length of 3-vectors along `axis` of offset, summed coordinate by coordinate:
    XLA:CPU's reduction over an axis of 3 is some thirty times slower."""
    x, y, z = (jnp.take(offset, a, axis=axis) for a in range(3))
    return x * x + y * y + z * z


def _chunked(queries, chunk_fn):
    """chunk_fn applied to (chunk,3) pieces of queries (P,3) in equal chunks of at most
    KNN_CHUNK queries (zeros pad the last); its outputs, each (chunk,...), concatenated to
    (P,...)."""
    p = queries.shape[0]
    # Equal chunks: 4500 queries are two of 2250, not 4096 and 4096 of padding.
    chunks = -(-p // KNN_CHUNK)
    chunk = -(-p // chunks)
    padded = jnp.concatenate([queries, jnp.zeros((chunks * chunk - p, 3), queries.dtype)]).reshape(chunks, chunk, 3)
    outputs = jax.lax.map(chunk_fn, padded)
    return jax.tree_util.tree_map(lambda x: x.reshape((chunks * chunk,) + x.shape[2:])[:p], outputs)


def knn_blocked(queries, observers, k: int):
    """Exact k nearest observers of each query by a scan over all of them. queries (P,3),
    observers (M,3) -> indices (P,k) int32, nearest first. Evaluated in equal chunks of at
    most KNN_CHUNK queries so that the (chunk, M) distance matrix, not (P, M), bounds the memory.

    A full `top_k` over all M observers costs many times the distance matrix on XLA:CPU
    (docs/experiments.md), so the observers are cut into about sqrt(M k) blocks and the k
    nearest are taken from the k blocks with the nearest block minima. This is exact: the k-th
    smallest block minimum tau is the distance of an observer, so at least k observers of
    those blocks lie within tau, and every observer of any other block lies at tau or beyond,
    its block's minimum being at least tau.
    """
    m = observers.shape[0]
    if m < k:
        raise ValueError(f"knn needs at least k = {k} observers, got {m}")
    size = max(1, round(math.sqrt(m / k)))
    blocks = -(-m // size)
    squared = jnp.sum(observers**2, axis=-1)
    # Padding observers sit at infinity, beyond every real one.
    squared = jnp.concatenate([squared, jnp.full((blocks * size - m,), jnp.inf, squared.dtype)])
    observers = jnp.concatenate([observers, jnp.zeros((blocks * size - m, 3), observers.dtype)])

    def nearest(block):
        # |q|^2 is the same for every observer of a query, so it does not change the ranking.
        distance = squared[None, :] - 2.0 * block @ observers.T
        if blocks <= k:
            return jax.lax.top_k(-distance, k)[1]
        chunk = block.shape[0]
        grouped = distance.reshape(chunk, blocks, size)
        chosen = jax.lax.top_k(-grouped.min(axis=-1), k)[1]
        candidates = jnp.take_along_axis(grouped, chosen[:, :, None], axis=1).reshape(chunk, k * size)
        best = jax.lax.top_k(-candidates, k)[1]
        return jnp.take_along_axis(chosen, best // size, axis=1) * size + best % size

    return _chunked(jax.lax.stop_gradient(queries), nearest).astype(jnp.int32)


class CellList(NamedTuple):
    """Observers (M,3) sorted into a uniform grid of cubic cells, for one k: `order`
    (M+R,) int32, the observer at each sorted position; `sorted_observers` (3,M+R), their
    coordinates axis by axis (R = `run_capacity(k)` copies of the last pad both, so that a
    run's slice never leaves them); `first` (C+1,) int32, the sorted position of each cell's
    first observer (its observers are first[c] to first[c+1] - 1; cell (x, y, z) is
    c = (x ny + y) nz + z, C static); `origin` (3,) the grid's low corner; `cell_size` () the
    cells' edge; `shape` (3,) int32 the grid's cells per axis (traced, their product at most C)."""

    order: jax.Array
    sorted_observers: jax.Array
    first: jax.Array
    origin: jax.Array
    cell_size: jax.Array
    shape: jax.Array


def run_capacity(k: int) -> int:
    """The most observers a query reads from one run of 3 cells: more make it fail the test."""
    return max(4, math.ceil(RUN_CAPACITY_PER_NEIGHBOUR * k))


def _cell_ids(observers, origin, cell_size):
    """The grid of edge cell_size () from origin (3,) over observers (M,3): its cells per axis
    (3,) int32 and each observer's cell (M,) int32."""
    coordinates = jnp.floor((observers - origin) / cell_size).astype(jnp.int32)
    shape = coordinates.max(axis=0) + 1
    return shape, (coordinates[:, 0] * shape[1] + coordinates[:, 1]) * shape[2] + coordinates[:, 2]


def build_cell_list(observers, k: int) -> CellList:
    """The `CellList` of observers (M,3) for k-NN queries, its cell edge the largest on a
    ladder from the observers' span down by factors of 2^(1/8) at which no run of 3 cells holds
    more than R = `run_capacity(k)` observers (found by bisection), among the edges whose grid
    has at most CELLS_PER_OBSERVER M cells (the smallest of those if none is that sparse). The
    candidates a query reads are 9 R whatever the edge, and the wider the cells, the more
    queries they hold the k nearest of; no run is cut short where such an edge exists."""
    m = observers.shape[0]
    cells = CELLS_PER_OBSERVER * m
    capacity = run_capacity(k)
    origin = observers.min(axis=0)
    extent = observers.max(axis=0) - origin
    # Coincident observers still get a positive edge, a rounding error of their coordinates.
    span = extent.max() + jnp.finfo(observers.dtype).eps * (1.0 + jnp.abs(origin).max())
    # Down to span / cells, below the narrowest edge that fits even observers on a line.
    steps = 8 * math.ceil(math.log2(cells)) + 1
    ladder = span * 2.0 ** (-jnp.arange(steps, dtype=observers.dtype) / 8)
    fitting = jnp.sum(jnp.prod(jnp.floor(extent / ladder[:, None]) + 1, axis=-1) <= cells)

    def fullest_run(edge):
        counts = jnp.zeros((cells,), jnp.int32).at[_cell_ids(observers, origin, edge)[1]].add(1, mode="drop")
        # Any 3 consecutive cells, across columns too: an upper bound on every run.
        return (counts[:-2] + counts[1:-1] + counts[2:]).max()

    def bisect(_, bounds):
        low, high = bounds
        middle = (low + high) // 2
        sparse = fullest_run(ladder[middle]) <= capacity
        # Once low meets high the bounds stay: the search never leaves the fitting edges.
        return jnp.where(sparse, low, jnp.minimum(middle + 1, high)), jnp.where(sparse, middle, high)

    # The span itself fits (at most 2 cells an axis), so the search starts from a fitting edge.
    low, _ = jax.lax.fori_loop(0, math.ceil(math.log2(steps)), bisect, (jnp.int32(0), fitting - 1))
    cell_size = ladder[low]
    shape, cell = _cell_ids(observers, origin, cell_size)
    order = jnp.argsort(cell).astype(jnp.int32)
    order = jnp.concatenate([order, jnp.full((capacity,), order[-1])])
    counts = jnp.zeros((cells,), jnp.int32).at[cell].add(1)
    first = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(counts, dtype=jnp.int32)])
    return CellList(order, observers[order].T, first, origin, cell_size, shape)


def query_cells(cells: CellList, queries):
    """The cell (P,3) int32 of each query (P,3), those more than a cell outside the grid moved
    to the first cell beyond it that none of the 27 around reaches: any farther cell reads
    the same, none of its observers."""
    return jnp.clip(jnp.floor((queries - cells.origin) / cells.cell_size), -2, cells.shape + 1).astype(jnp.int32)


def region_boundary(cells: CellList, queries):
    """The distance (P,) from each query (P,3) to the nearest face of the box of the 27 cells
    around its own (`query_cells`) beyond which the grid has cells, inf where it has none:
    every observer outside those 27 cells lies at least this far from the query."""
    cell = query_cells(cells, queries)
    low_face = cells.origin + (cell - 1) * cells.cell_size
    high_face = cells.origin + (cell + 2) * cells.cell_size
    to_low = jnp.where(cell >= 2, queries - low_face, jnp.inf)
    to_high = jnp.where(cell + 2 < cells.shape, high_face - queries, jnp.inf)
    return jnp.minimum(to_low, to_high).min(axis=-1)


def cell_candidates(cells: CellList, queries, k: int):
    """The k nearest of each query among the observers of the 3 x 3 x 3 cells around its own,
    and whether they are its k nearest of all: queries (P,3) -> indices (P,k) int32, nearest
    first, and exact (P,) bool.

    The cells are read as 9 runs of 3 cells along the last axis, contiguous in the sorted
    order, each up to `run_capacity(k)` observers. A query is exact when no run was cut short
    and its k-th candidate is no farther than `region_boundary`, since every observer that
    was not a candidate lies beyond it. Queries more than a cell outside the grid read no
    observers and are not exact."""
    capacity = run_capacity(k)
    shape = cells.shape
    columns = jnp.asarray(COLUMN_OFFSETS, jnp.int32)
    magnitude = jnp.abs(cells.origin).max() + (shape.max() + 2) * cells.cell_size
    tolerance = BOUNDARY_TOLERANCE * cells.cell_size + 16 * jnp.finfo(cells.origin.dtype).eps * magnitude
    # Slices of the (3, M+R) coordinates, one per run: far cheaper on XLA:CPU than a gather per candidate.
    run = lambda start: jax.lax.dynamic_slice(cells.sorted_observers, (0, start), (3, capacity))  # noqa: E731
    read_run = jax.vmap(jax.vmap(run))

    def search(block):
        cell = query_cells(cells, block)
        x = cell[:, None, 0] + columns[:, 0]
        y = cell[:, None, 1] + columns[:, 1]
        low_z = jnp.maximum(cell[:, 2] - 1, 0)[:, None]
        high_z = jnp.minimum(cell[:, 2] + 1, shape[2] - 1)[:, None]
        inside = (x >= 0) & (x < shape[0]) & (y >= 0) & (y < shape[1]) & (high_z >= low_z)
        column = (jnp.clip(x, 0, shape[0] - 1) * shape[1] + jnp.clip(y, 0, shape[1] - 1)) * shape[2]
        start = cells.first[column + jnp.clip(low_z, 0, shape[2] - 1)]
        count = jnp.where(inside, cells.first[column + jnp.clip(high_z, -1, shape[2] - 1) + 1] - start, 0)
        offset = read_run(start) - block[:, None, :, None]
        distance = jnp.where(jnp.arange(capacity) < count[:, :, None], _squared_norm(offset, axis=2), jnp.inf)
        nearest, chosen = jax.lax.top_k(-distance.reshape(block.shape[0], -1), k)
        slot = jnp.take_along_axis(start, chosen // capacity, axis=1) + chosen % capacity
        boundary = region_boundary(cells, block) - tolerance
        # A minimum, not the last column: XLA:CPU sorts whole rows for a top_k sliced to one column.
        kth = -nearest.min(axis=-1)
        exact = (count <= capacity).all(axis=-1) & (boundary > 0) & (kth <= boundary * boundary)
        return cells.order[slot], exact

    return _chunked(jax.lax.stop_gradient(queries), search)


@functools.partial(jax.jit, static_argnames="k")
def _cell_knn(queries, observers, k: int):
    """`knn` of one example by the cell list, queries (P,3) and observers (M,3)."""
    p = queries.shape[0]
    indices, exact = cell_candidates(build_cell_list(observers, k), queries, k)
    failures = p - exact.sum()
    # The failed queries' rows first, in order, then P (dropped when written back).
    rank = jnp.where(exact, p, jnp.cumsum(~exact) - 1)
    failed = jnp.full((p,), p, jnp.int32).at[rank].set(jnp.arange(p, dtype=jnp.int32), mode="drop")
    chunk = min(p, FALLBACK_CHUNK)

    def fall_back(state):
        step, indices = state
        # The last window is moved back to end at P: it repeats a few rows, it skips none.
        rows = jax.lax.dynamic_slice(failed, (step * chunk,), (chunk,))
        found = knn_blocked(queries[jnp.minimum(rows, p - 1)], observers, k)
        return step + 1, indices.at[rows].set(found, mode="drop")

    return jax.lax.while_loop(lambda state: state[0] * chunk < failures, fall_back, (0, indices))[1]


def _knn_one(queries, observers, k: int):
    """`knn` of one example, queries (P,3) and observers (M,3), without the vmap rule."""
    if queries.shape[0] < CELL_LIST_MIN_QUERIES:
        return knn_blocked(queries, observers, k)
    return _cell_knn(queries, observers, k)


@functools.cache
def _batched_knn(k: int):
    """`_knn_one` for one k with its vmap rule: under vmap with observers shared by the
    lanes, the lanes' queries are searched as one set, so that the grid is built once and
    the fallback's loop runs once; with observers per lane, lane by lane."""

    @jax.custom_batching.custom_vmap
    def search(queries, observers):
        return _knn_one(queries, observers, k)

    @search.def_vmap
    def rule(axis_size, in_batched, queries, observers):
        queries_batched, observers_batched = in_batched
        if observers_batched:
            in_axes = (0 if queries_batched else None, 0)
            return jax.vmap(functools.partial(_knn_one, k=k), in_axes=in_axes)(queries, observers), True
        lanes, p = queries.shape[:2]
        return search(queries.reshape(lanes * p, 3), observers).reshape(lanes, p, k), True

    return search


def knn(queries, observers, k: int):
    """Exact k nearest observers of each query: queries (P,3), observers (M,3) -> indices
    (P,k) int32, nearest first, the same as a brute-force sort of all distances up to float32
    near-ties (the fallback ranks by |o|^2 - 2 q.o, which rounds at about 1e-7 of |o|^2). No
    gradient flows through the indices.

    The observers are sorted into a grid of cubic cells (`build_cell_list`) and each query
    ranks the observers of the 27 cells around its own (`cell_candidates`). That ranking is
    exact where the k-th candidate lies no farther than the nearest face of those cells' box
    (every other observer lies beyond a face) and no cell was cut short. The queries where it
    is not (far from the observers, or in crowded cells) are gathered, FALLBACK_CHUNK at a
    time until none is left, and searched over all observers by `knn_blocked`. With fewer
    than CELL_LIST_MIN_OBSERVERS_PER_NEIGHBOUR k observers or CELL_LIST_MIN_QUERIES queries
    `knn_blocked` does it all. Under vmap with observers shared by the lanes, the lanes'
    queries are searched as one set; with observers per lane, each lane builds its grid.
    """
    m = observers.shape[0]
    if m < k:
        raise ValueError(f"knn needs at least k = {k} observers, got {m}")
    queries, observers = jax.lax.stop_gradient(queries), jax.lax.stop_gradient(observers)
    if m < CELL_LIST_MIN_OBSERVERS_PER_NEIGHBOUR * k:
        return knn_blocked(queries, observers, k)
    return _batched_knn(k)(queries, observers)
