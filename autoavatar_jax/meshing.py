"""Triangle meshes of signed distance functions: coarse-to-fine grid evaluation + marching cubes.

AutoAvatar's evaluation meshes every predicted SDF frame (negative inside) with marching cubes
at 256^3 over the SMPL box +- 0.1 m. Evaluated densely that is 257^3 ~ 17M network queries a
frame, almost all far from the surface, where only the sign matters. `mesh_sdf` starts from a
coarse grid (`start_resolution` cells on the longest axis) and at each finer level subdivides
only the cells that may contain the level set, evaluating the SDF once at each corner of the
active cells. Grid points never evaluated get a value of the right sign, interpolated from the
coarser level and pushed at least a voxel away from the level, so on every cell the surface
crosses marching cubes sees the values a dense evaluation gives: the mesh equals `dense_mesh`'s.

Conventions: a `GridSpec` is isotropic; grid point (i,j,k) lies at origin + voxel * (i,j,k) and
value volumes are indexed [i,j,k] (x,y,z). With L refinement levels, level l (0 coarsest, L the
final grid) has a stride of 2**(L-l) final-grid points and its cells are indexed in its own units.
The SDF is called as sdf(sdf_args, points) with points (P,3) float32 and returns (P,), P one of a
few chunk sizes (`chunk_sizes`); it must be pointwise (each value depends on its own point only),
as chunking and padding assume.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np
from skimage.measure import marching_cubes

# Cell corner offsets (8,3): corner c of a cell is also the corner shared with its child c.
_CORNERS = np.array(list(itertools.product((0, 1), repeat=3)), np.int64)


class GridSpec(NamedTuple):
    """An isotropic grid: origin (3,) world position of point (0,0,0); voxel, the cell edge
    length (m); shape, the number of grid points per axis (cells + 1)."""

    origin: np.ndarray
    voxel: float
    shape: tuple[int, int, int]


class MeshResult(NamedTuple):
    """vertices (V,3) float32 world positions; faces (F,3) int32, counter-clockwise seen from
    outside (normals toward increasing SDF); queries, the SDF evaluations made (padding not
    counted); dense_queries, the evaluations a dense pass over the same grid makes."""

    vertices: np.ndarray
    faces: np.ndarray
    queries: int
    dense_queries: int


def _num_levels(cells: int, start_resolution: int, name: str) -> int:
    """Refinement levels L such that cells == start_resolution * 2**L, or a ValueError."""
    if start_resolution < 2:
        raise ValueError(f"start_resolution must be >= 2, got {start_resolution}")
    if cells < start_resolution:
        raise ValueError(f"{name} ({cells} cells on the longest axis) must be >= start_resolution ({start_resolution})")
    levels = int(round(np.log2(cells / start_resolution)))
    if start_resolution * 2**levels != cells:
        raise ValueError(
            f"{name} ({cells} cells on the longest axis) must be start_resolution ({start_resolution}) "
            "times a power of two"
        )
    return levels


def grid_for_box(lower, upper, resolution: int, margin: float = 0.1, start_resolution: int = 16) -> GridSpec:
    """The grid `mesh_sdf` refines from `start_resolution`, covering a box plus a margin.

    lower, upper (3,): box corners. The box is enlarged by `margin` on every side; the longest
    axis gets exactly `resolution` cells, so voxel = (longest side + 2 margin) / resolution.
    Every axis's cell count is rounded up to a multiple of 2**L, where resolution =
    start_resolution * 2**L (a power of two is required), by growing the box symmetrically about
    its centre; the grid therefore covers [lower - margin, upper + margin] and shape = cells + 1.
    """
    lower = np.asarray(lower, np.float64)
    upper = np.asarray(upper, np.float64)
    if lower.shape != (3,) or upper.shape != (3,):
        raise ValueError(f"lower and upper must have shape (3,), got {lower.shape} and {upper.shape}")
    if not np.all(lower < upper):
        raise ValueError(f"lower must be < upper on every axis, got lower={lower}, upper={upper}")
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    step = 2 ** _num_levels(resolution, start_resolution, "resolution")
    lo, hi = lower - margin, upper + margin
    voxel = float((hi - lo).max() / resolution)
    # The tolerance keeps the longest axis at `resolution` despite the rounding of the division.
    cells = np.ceil((hi - lo) / voxel - 1e-9).astype(np.int64)
    cells = -(-cells // step) * step
    origin = (lo + hi) / 2 - cells * voxel / 2
    return GridSpec(origin, voxel, tuple(int(c) + 1 for c in cells))


@functools.lru_cache(maxsize=16)
def _jitted(sdf: Callable) -> Callable:
    # One jitted function per SDF callable, compiled once per chunk size whatever the frame.
    # lru_cache hashes bound methods by function and instance, so they hit too (a
    # WeakKeyDictionary would drop them at once), and its bound limits the closures kept alive.
    return jax.jit(lambda args, pts: sdf(args, pts))


# A level's last chunk is padded to a power of two from this size up: a small level then
# costs about what it holds (coarse levels hold a few thousand points), and at most
# log2(chunk / SMALLEST_CHUNK) + 1 call sizes compile.
SMALLEST_CHUNK = 2048


def chunk_sizes(count: int, chunk: int) -> list[int]:
    """The point counts of the calls that evaluate `count` points: as many full chunks as fit,
    then the rest padded to the next power of two (at least SMALLEST_CHUNK, at most chunk)."""
    full, rest = divmod(count, chunk)
    tail = [min(chunk, max(SMALLEST_CHUNK, 1 << (rest - 1).bit_length()))] if rest else []
    return [chunk] * full + tail


def _evaluate(sdf, sdf_args, grid: GridSpec, ids: np.ndarray, chunk: int) -> np.ndarray:
    """ids (P,) int64 flat grid point indices -> (P,) float32 SDF values, in calls of
    `chunk_sizes(P, chunk)` points."""
    if ids.size == 0:
        return np.empty(0, np.float32)
    fn = _jitted(sdf)
    sizes = chunk_sizes(ids.size, chunk)
    # Padding with a real grid point keeps the shapes fixed and the SDF finite.
    padded = np.full(sum(sizes), ids[0], np.int64)
    padded[: ids.size] = ids
    outputs, first = [], 0
    for size in sizes:
        index = np.stack(np.unravel_index(padded[first : first + size], grid.shape), axis=-1)
        points = (grid.origin + index * grid.voxel).astype(np.float32)
        out = fn(sdf_args, points)
        if getattr(out, "shape", None) != (size,):
            shape = getattr(out, "shape", type(out).__name__)
            raise ValueError(f"sdf must return shape ({size},) for points ({size}, 3), got {shape}")
        outputs.append(out)  # left on the device so the next chunk's dispatch overlaps this one
        first += size
    values = np.concatenate([np.asarray(o, np.float32) for o in outputs])[: ids.size]
    bad = ~np.isfinite(values)
    if bad.any():
        raise ValueError(
            f"sdf returned non-finite values at {int(bad.sum())} of {ids.size} points "
            f"({int(np.isnan(values).sum())} NaN, {int(np.isinf(values).sum())} inf)"
        )
    return values


def _check_grid(grid: GridSpec, chunk: int) -> None:
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    if len(grid.shape) != 3 or min(grid.shape) < 2:
        raise ValueError(f"grid.shape must be 3 point counts >= 2, got {grid.shape}")
    if not grid.voxel > 0:
        raise ValueError(f"grid.voxel must be > 0, got {grid.voxel}")


def _extract(values: np.ndarray, grid: GridSpec, level: float, queries: int) -> MeshResult:
    """values (X,Y,Z) on the grid -> MeshResult; empty when no value is on each side of level."""
    dense_queries = int(np.prod(grid.shape))
    if not values.min() < level < values.max():
        return MeshResult(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), queries, dense_queries)
    verts, faces, _, _ = marching_cubes(values, level, spacing=(grid.voxel,) * 3, allow_degenerate=False)
    vertices = (verts + np.asarray(grid.origin, np.float64)).astype(np.float32)
    # scikit-image's winding already puts the normals up the gradient, out of a negative inside.
    return MeshResult(vertices, np.ascontiguousarray(faces, np.int32), queries, dense_queries)


def dense_mesh(sdf, sdf_args, grid: GridSpec, chunk: int = 32768, level: float = 0.0) -> MeshResult:
    """The reference: evaluates the SDF at all prod(grid.shape) points, then marching cubes.

    sdf(sdf_args, points (P,3)) -> (P,), a pure JAX function; sdf_args any pytree of arrays.
    Returns vertices (V,3) float32 and faces (F,3) int32 (empty, with queries still counted, when
    the grid has no value on each side of `level`).
    """
    _check_grid(grid, chunk)
    ids = np.arange(int(np.prod(grid.shape)), dtype=np.int64)
    values = _evaluate(sdf, sdf_args, grid, ids, chunk).reshape(grid.shape)
    return _extract(values, grid, level, ids.size)


def _distinct(ids: np.ndarray, size: int) -> np.ndarray:
    """The distinct flat grid indices among ids (any shape), sorted: np.unique's result, from
    a mask over the grid's `size` points rather than a sort."""
    mask = np.zeros(size, bool)
    mask[ids.reshape(-1)] = True
    return np.flatnonzero(mask)


def _upsample_fill(values: np.ndarray, known: np.ndarray) -> None:
    """Fills, in place, the points of a level's grid that were not evaluated.

    values, known (X,Y,Z): the level's grid (views into the final arrays), whose even points
    hold the coarser level. Unknown points get the trilinear interpolation of the coarser level,
    one axis at a time (midpoints of edges, then of faces, then of cells).
    """
    upsampled = values.copy()
    upsampled[1::2, ::2, ::2] = 0.5 * (upsampled[:-1:2, ::2, ::2] + upsampled[2::2, ::2, ::2])
    upsampled[:, 1::2, ::2] = 0.5 * (upsampled[:, :-1:2, ::2] + upsampled[:, 2::2, ::2])
    upsampled[:, :, 1::2] = 0.5 * (upsampled[:, :, :-1:2] + upsampled[:, :, 2::2])
    values[~known] = upsampled[~known]


# The 26 neighbours of a grid point, in grid units, in three classes by their distance in
# voxels: the 6 across a face (1), the 12 across an edge (sqrt 2), the 8 across a corner (sqrt 3).
_NEIGHBOURS = np.array([o for o in itertools.product((-1, 0, 1), repeat=3) if any(o)], np.int64)
_NEIGHBOUR_CLASSES = tuple((_NEIGHBOURS[np.abs(_NEIGHBOURS).sum(axis=1) == n], np.sqrt(n)) for n in (1, 2, 3))


def _has_neighbour(mask: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(X,Y,Z) bool: whether some grid point at one of offsets (K,3) from each point is set
    in mask (X,Y,Z); points off the grid are not. One shifted view of the mask per offset."""
    padded = np.pad(mask, 1)
    found = np.zeros_like(mask)
    for offset in offsets:
        found |= padded[tuple(slice(1 + o, 1 + o + n) for o, n in zip(offset, mask.shape))]
    return found


def _signs_from_neighbours(ids, flat_values, flat_known, grid: GridSpec, level: float, lipschitz: float):
    """Which of the grid points ids (P,) have a sign proven by an evaluated neighbour among
    their 26 (|sdf - level| there above lipschitz times the distance between them), and that
    sign: (P,) bool, (P,) float32 of +-1. A point that neighbours prove both ways (an SDF
    steeper than the bound) is not proven: it is evaluated. Shifted views of the whole grid's
    proofs, per distance class and sign, instead of gathering 26 neighbours per point."""
    offset = flat_values.reshape(grid.shape) - level
    known = flat_known.reshape(grid.shape)
    above, below = np.zeros(grid.shape, bool), np.zeros(grid.shape, bool)
    for offsets, distance in _NEIGHBOUR_CLASSES:
        # In float64, as the values' float32 offsets would round the bound.
        bound = np.float64(lipschitz * grid.voxel * distance)
        above |= _has_neighbour(known & (offset > bound), offsets)
        below |= _has_neighbour(known & (offset < -bound), offsets)
    above, below = above.reshape(-1)[ids], below.reshape(-1)[ids]
    return above != below, np.where(above, 1.0, -1.0).astype(np.float32)


def _evaluate_final_level(sdf, sdf_args, grid: GridSpec, ids, cell_corners, flat_values, flat_known, level: float,
                          lipschitz: float, chunk: int) -> None:
    """Values for the final grid's unknown points ids (P,), the corners of its cells that may
    hold the level set (cell_corners (A,8) flat ids), written in place. Marching cubes reads
    values only at the corners of the cells the level crosses and signs elsewhere, so a
    point whose sign an evaluated neighbour proves is not evaluated unless one of its cells
    turns out to cross. The points are taken in three rounds, those with three odd
    coordinates first (the farthest from the coarser level's points), so that each round's
    values can prove the next round's signs."""
    odd = (np.stack(np.unravel_index(ids, grid.shape), axis=-1) % 2).sum(axis=1)
    for parity in (3, 2, 1):
        pending = ~flat_known[ids]
        waiting = ids[pending]
        proven, sign = _signs_from_neighbours(waiting, flat_values, flat_known, grid, level, lipschitz)
        # Any value of the proven sign will do unless a crossing asks for the exact one.
        flat_values[waiting[proven]] = level + sign[proven] * grid.voxel
        evaluated = waiting[~proven & (odd[pending] == parity)]
        flat_values[evaluated] = _evaluate(sdf, sdf_args, grid, evaluated, chunk)
        flat_known[evaluated] = True
    corner = flat_values[cell_corners] - level
    crossing = (corner < 0).any(axis=1) & (corner > 0).any(axis=1)
    exact = _distinct(cell_corners[crossing], flat_values.size)
    exact = exact[~flat_known[exact]]
    flat_values[exact] = _evaluate(sdf, sdf_args, grid, exact, chunk)
    flat_known[exact] = True


def mesh_sdf(
    sdf,
    sdf_args,
    grid: GridSpec,
    start_resolution: int = 16,
    chunk: int = 32768,
    level: float = 0.0,
    lipschitz: float = 1.0,
) -> MeshResult:
    """Marching cubes of the `level` set of an SDF, evaluated coarse to fine; equals `dense_mesh`.

    sdf(sdf_args, points (P,3)) -> (P,), a pure JAX function (negative inside); sdf_args any
    pytree of arrays (new values of the same shapes reuse the compiled function). grid: its
    longest axis must have start_resolution * 2**L cells and every axis a multiple of 2**L (what
    `grid_for_box` builds). A cell of diagonal D is refined into its 8 children unless it cannot
    hold the level set: it stays active when every corner has |sdf - level| <= D * lipschitz and
    the nearest one <= D/2 * lipschitz, or when its corners change sign; of its children only
    those whose corner shared with it has |sdf - level| <= D/2 * lipschitz are evaluated, the
    others taking that corner's value (they lie on its side of the level); on the final grid a
    point whose sign an evaluated neighbour proves is evaluated only when a cell it is a corner
    of crosses the level (`_evaluate_final_level`). This is exact (the mesh
    equals `dense_mesh`'s) for an SDF whose Lipschitz constant is at most `lipschitz` (1 for a
    true distance; raise it for a learnt SDF whose gradient norm exceeds 1).
    Returns vertices (V,3) float32 and faces (F,3) int32 (empty, with queries still counted,
    when the grid has no value on each side of `level`).
    """
    _check_grid(grid, chunk)
    if not lipschitz > 0:
        raise ValueError(f"lipschitz must be > 0, got {lipschitz}")
    shape = tuple(int(n) for n in grid.shape)
    cells = np.array(shape) - 1
    levels = _num_levels(int(cells.max()), start_resolution, "grid resolution")
    if np.any(cells % 2**levels):
        raise ValueError(
            f"grid cells per axis {tuple(cells)} must be multiples of 2**{levels} to refine from "
            f"start_resolution={start_resolution}; build the grid with grid_for_box(..., start_resolution=...)"
        )
    strides = np.array([shape[1] * shape[2], shape[2], 1], np.int64)
    values = np.zeros(shape, np.float32)
    known = np.zeros(shape, bool)
    flat_values, flat_known = values.reshape(-1), known.reshape(-1)

    stride = 2**levels
    coarse = np.stack(np.meshgrid(*[np.arange(0, n, stride) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    ids = coarse @ strides
    flat_values[ids] = _evaluate(sdf, sdf_args, grid, ids, chunk)
    flat_known[ids] = True
    active = np.stack(np.meshgrid(*[np.arange(c) for c in cells // stride], indexing="ij"), -1).reshape(-1, 3)

    for depth in range(levels):
        stride = 2 ** (levels - depth)
        base = (active * stride) @ strides  # (M,) flat index of each active cell's first corner
        corner = flat_values[base[:, None] + (_CORNERS * stride) @ strides] - level  # (M,8)
        # With d = |sdf - level| at the corners and D the diagonal, a cell holding a point of the
        # level set has it within D of every corner and within D/2 of the nearest one (the
        # point lies in that corner's octant), so d <= lipschitz * distance bounds both.
        reach = np.sqrt(3.0) * stride * grid.voxel * lipschitz
        near = (np.abs(corner).max(axis=1) <= reach) & (np.abs(corner).min(axis=1) <= reach / 2)
        # A sign change between corners proves a crossing whatever the Lipschitz bound.
        crossing = (corner < 0).any(axis=1) & (corner > 0).any(axis=1)
        refined = near | crossing
        parents, shared = active[refined], corner[refined]
        # Child c of a parent shares the parent's corner c, whose value is known: a child
        # holding a point of the level set has it within its diagonal D/2 of that corner.
        holds = np.abs(shared) <= reach / 2  # (M,8)
        children = (2 * parents[:, None, :] + _CORNERS)  # (M,8,3) in the child level's units
        active = children[holds]

        child = stride // 2
        child_corners = (_CORNERS * child) @ strides
        view = (slice(None, None, child),) * 3
        # The fill reads the coarser level's points only, which this level does not evaluate.
        _upsample_fill(values[view], known[view])
        # A child proven empty lies on one side of the level, that of its known corner: its
        # other corners take that corner's value, where a parent's interpolation could cross.
        empty_corners = ((children[~holds] * child) @ strides)[:, None] + child_corners
        unknown = ~flat_known[empty_corners]
        flat_values[empty_corners[unknown]] = np.broadcast_to(
            (shared[~holds] + level)[:, None], empty_corners.shape)[unknown]
        cell_corners = ((active * child) @ strides)[:, None] + child_corners  # (A,8)
        ids = _distinct(cell_corners, flat_values.size)
        ids = ids[~flat_known[ids]]
        if child > 1:
            flat_values[ids] = _evaluate(sdf, sdf_args, grid, ids, chunk)
            flat_known[ids] = True
        else:
            _evaluate_final_level(sdf, sdf_args, grid, ids, cell_corners, flat_values, flat_known, level,
                                  lipschitz, chunk)

    # Interpolated values only carry a sign; keeping them a voxel from the level stops marching
    # cubes from ever placing a vertex near them.
    offset = values[~known] - level
    values[~known] = level + np.copysign(np.maximum(np.abs(offset), grid.voxel), offset)
    return _extract(values, grid, level, int(flat_known.sum()))
