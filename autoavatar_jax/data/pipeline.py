"""Device-side sampling of training windows and point sets (jax.random only, no host loop).

A split of the preprocessed cache is concatenated once into a `DeviceCache` on the device; every
training step then draws its data with `sample_window` / `sample_batch`, pure functions of a PRNG
key, so the whole step, sampling included, is one `jit` and never touches the host.

A window is L = T + R consecutive frames of one contiguous split range: T = `history` frames
whose ground-truth heights are known, followed by R = `rollout` frames to predict. Rollout step
r (0-based) predicts frame T + r from the T + 1 poses `poses[r : r + T + 1]` and the heights of
frames r .. r + T - 1 (ground truth for r = 0, earlier predictions after that).

`load_device_cache` reads the poses, heights, points and normals of a split of a `data.cache.Cache`.
Split ranges are [start, stop) frame indices of one sequence.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.data.cache import Cache

ARRAY_NAMES = ("poses", "heights", "points", "normals")
# Expected array rank per cache file, with the layout used in error messages.
_LAYOUT = {
    "poses": (2, "(T,D)"), "heights": (2, "(T,N)"), "points": (3, "(T,P,3)"),
    "normals": (3, "(T,P,3)"),
}  # fmt: skip


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DeviceCache:
    """All frames of one split, concatenated range after range, on the device.

    Shapes: poses (F,D) (D = 75 for SMPL), heights (F,N), points (F,P,3), normals (F,P,3), all
    float32; window_starts (W,) int32, the first frame of every valid window, i.e. every global
    frame index s such that frames s .. s + L - 1 lie in one split range (L = history + rollout).
    Static: `history` T, `rollout` R, and `ranges`, the (sequence, start, stop) split ranges kept
    (those with at least L frames), in concatenation order; see `source_frame`.
    """

    poses: jax.Array
    heights: jax.Array
    points: jax.Array
    normals: jax.Array
    window_starts: jax.Array
    history: int = dataclasses.field(metadata=dict(static=True))
    rollout: int = dataclasses.field(metadata=dict(static=True))
    ranges: tuple[tuple[str, int, int], ...] = dataclasses.field(metadata=dict(static=True))

    @property
    def window_length(self) -> int:
        return self.history + self.rollout


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PointCounts:
    """How many points `sample_window` draws per target frame, and how.

    surface: scan-surface points with normals (L_s, L_n); perturbed: surface points plus
    N(0, sigma) noise per coordinate, clipped to the box (L_igr); uniform: uniform points in the
    box (L_igr, L_o). The box is the bounding box of the frame's point pool grown by `margin` on
    every side. Metres. All fields are static (a pytree without leaves), so a PointCounts can be
    passed straight into `jit` / `vmap`; a different value compiles a new program.
    """

    surface: int = dataclasses.field(metadata=dict(static=True))
    perturbed: int = dataclasses.field(metadata=dict(static=True))
    uniform: int = dataclasses.field(metadata=dict(static=True))
    sigma: float = dataclasses.field(default=0.1, metadata=dict(static=True))
    margin: float = dataclasses.field(default=0.1, metadata=dict(static=True))

    def __post_init__(self):
        for name in ("surface", "perturbed", "uniform"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"PointCounts.{name} must be a positive integer, got {value!r}")
        for name in ("sigma", "margin"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"PointCounts.{name} must be >= 0, got {getattr(self, name)!r}")


class Window(NamedTuple):
    """One training window (see the module docstring); T history, R target, L = T + R frames.

    Shapes: poses (L,D); heights (T,N) ground-truth heights of the history frames;
    target_heights (R,N) ground-truth heights of the target frames (diagnostics);
    surface_points, surface_normals (R,Ps,3); perturbed_points (R,Pp,3); uniform_points (R,Pu,3);
    box_min, box_max (R,3) per target frame; start () int32, the window's first global frame
    index into the DeviceCache. `sample_batch` adds a leading batch axis to every field.
    """

    poses: jax.Array
    heights: jax.Array
    target_heights: jax.Array
    surface_points: jax.Array
    surface_normals: jax.Array
    perturbed_points: jax.Array
    uniform_points: jax.Array
    box_min: jax.Array
    box_max: jax.Array
    start: jax.Array


def _check_window_sizes(history, rollout) -> None:
    for name, value in (("history", history), ("rollout", rollout)):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")


def _check_sequence(name: str, arrays: Mapping, frames: int | None) -> None:
    """Raises a ValueError naming the sequence when its arrays are missing, misshapen or
    disagree on the frame count (with each other or with `frames`, the manifest's count)."""
    missing = [key for key in ARRAY_NAMES if key not in arrays]
    if missing:
        raise ValueError(f"sequence '{name}': missing arrays {missing}; needs {list(ARRAY_NAMES)}")
    for key in ARRAY_NAMES:
        ndim, layout = _LAYOUT[key]
        shape = arrays[key].shape
        if len(shape) != ndim or (ndim == 3 and shape[2] != 3):
            raise ValueError(f"sequence '{name}': {key} must have shape {layout}, got {shape}")
    counts = {key: arrays[key].shape[0] for key in ARRAY_NAMES}
    if frames is not None:
        counts = {"manifest": frames, **counts}
    if len(set(counts.values())) > 1:
        found = ", ".join(f"{key} {count}" for key, count in counts.items())
        raise ValueError(f"sequence '{name}': inconsistent frame counts: {found}")
    if arrays["points"].shape != arrays["normals"].shape:
        raise ValueError(
            f"sequence '{name}': points {arrays['points'].shape} and normals "
            f"{arrays['normals'].shape} differ in shape"
        )


def _build(sequences, ranges, history, rollout, device, what: str) -> DeviceCache:
    """Shared by both constructors; `what` names the split in error messages."""
    _check_window_sizes(history, rollout)
    length = history + rollout
    ranges = [(str(name), int(start), int(stop)) for name, start, stop in ranges]
    if not ranges:
        raise ValueError(f"{what} is empty: no frame ranges to sample windows from")
    for name, start, stop in ranges:
        if name not in sequences:
            raise ValueError(f"{what}: range {name}[{start}:{stop}] names an unknown sequence")
        frames = sequences[name]["poses"].shape[0]
        if not 0 <= start <= stop <= frames:
            raise ValueError(
                f"{what}: range {name}[{start}:{stop}] is outside the sequence's {frames} frames"
            )
    kept = [r for r in ranges if r[2] - r[1] >= length]
    if not kept:
        name, start, stop = max(ranges, key=lambda r: r[2] - r[1])
        raise ValueError(
            f"{what} has no window of L = {length} frames (history {history} + rollout "
            f"{rollout}): its longest range, {name}[{start}:{stop}], has {stop - start} frames"
        )
    for key in ("poses", "heights", "points"):
        shapes = {name: sequences[name][key].shape[1:] for name, _, _ in kept}
        if len(set(shapes.values())) > 1:
            found = ", ".join(f"'{name}' {shape}" for name, shape in shapes.items())
            raise ValueError(f"{what}: {key} differ in per-frame shape across sequences: {found}")

    offsets = np.cumsum([0] + [stop - start for _, start, stop in kept])
    starts = [offset + np.arange(stop - start - length + 1) for offset, (_, start, stop) in
              zip(offsets, kept)]  # fmt: skip
    window_starts = np.concatenate(starts).astype(np.int32)
    # Only the kept ranges are read: slicing a memory map first keeps unused frames on disk.
    arrays = {
        key: np.concatenate(
            [np.asarray(sequences[name][key][start:stop], np.float32) for name, start, stop in kept]
        )
        for key in ARRAY_NAMES
    }
    arrays["window_starts"] = window_starts
    arrays = jax.device_put(arrays, device)
    return DeviceCache(**arrays, history=history, rollout=rollout, ranges=tuple(kept))


def device_cache_from_arrays(
    sequences: Mapping[str, Mapping[str, np.ndarray]],
    ranges: Sequence[tuple[str, int, int]],
    history: int = 3,
    rollout: int = 1,
    device=None,
) -> DeviceCache:
    """A DeviceCache of in-memory sequences.

    sequences: {name: {'poses' (T,D), 'heights' (T,N), 'points' (T,P,3), 'normals' (T,P,3)}}
    (N, P and D shared by all sequences); ranges: (name, start, stop) frame ranges [start, stop).
    Ranges shorter than L = history + rollout hold no window and are left out; it is an error
    when no range is long enough. `device`: a jax Device or Sharding (default: the default device).
    """
    sequences = {
        name: {key: np.asarray(value) for key, value in arrays.items()}
        for name, arrays in sequences.items()
    }
    for name, arrays in sequences.items():
        _check_sequence(name, arrays, None)
    return _build(sequences, ranges, history, rollout, device, "ranges")


def load_device_cache(
    cache: Cache | str | os.PathLike, split: str = "train", history: int = 3, rollout: int = 1, device=None
) -> DeviceCache:
    """The DeviceCache of one split ('train', 'interpolation', 'extrapolation') of a prepared
    cache (a `Cache` or its directory); shapes as in DeviceCache.

    Arrays are memory-mapped and only the split's ranges are read. Ranges shorter than
    L = history + rollout are left out; it is an error when the split is missing or empty, or
    when none of its ranges holds a window. `device`: a jax Device or Sharding.
    """
    cache = cache if isinstance(cache, Cache) else Cache(cache)
    ranges = cache.split(split)
    what = f"split '{split}' of {cache.path}"
    sequences = {}
    for name in dict.fromkeys(name for name, _, _ in ranges):
        if name not in cache.sequences:
            raise ValueError(f"{what}: sequence '{name}' is not in the manifest")
        sequences[name] = {key: cache.array(name, key) for key in ARRAY_NAMES}
        _check_sequence(name, sequences[name], cache.sequences[name].get("frames"))
    return _build(sequences, ranges, history, rollout, device, what)


def split_frames(cache: Cache, split: str = "train", length: int = 4) -> int:
    """How many frames the DeviceCache of a split with windows of `length` frames holds (its
    ranges of at least that many frames): the latent methods embed each of them."""
    return sum(stop - start for _, start, stop in cache.split(split) if stop - start >= length)


def source_frame(cache: DeviceCache, index: int) -> tuple[str, int]:
    """(sequence, frame within the sequence) of global frame `index` of the cache (host side,
    e.g. for a Window's `start`)."""
    index = int(index)
    offset = 0
    for name, start, stop in cache.ranges:
        if index < offset + stop - start:
            return name, start + index - offset
        offset += stop - start
    raise IndexError(f"frame {index} is outside the cache's {offset} frames")


def _subsets(key, num_frames: int, pool: int, count: int) -> jax.Array:
    """(num_frames, count) int32 point indices, each row a uniform subset of range(pool)."""
    keys = jax.random.split(key, num_frames)
    return jax.vmap(lambda k: jax.random.choice(k, pool, (count,), replace=False))(keys)


@jax.jit
def sample_window(key, cache: DeviceCache, counts: PointCounts) -> Window:
    """Draws one training Window (shapes in Window; Ps, Pp, Pu = counts.surface, .perturbed,
    .uniform) with jax.random only, so it runs inside a jitted step without a host round trip.

    The window start is uniform over `cache.window_starts`. Per target frame: the surface
    points (with their normals) and the base points of the perturbed set are two independent
    subsets of that frame's pool drawn without replacement, so a loss average never counts a
    pool point twice (hence counts.surface and counts.perturbed must not exceed the pool size P).
    The box is the bounding box of the frame's whole pool +- counts.margin: the body model is not
    at hand here, and the pool spans the scan, which preprocessing already cropped to the SMPL
    box +- 0.1 m, so it stands in for the original implementation's SMPL bounds +- 0.1 m
    (docs/architecture.md, "What the paper leaves out"). Perturbed points are
    surface points + N(0, counts.sigma) per coordinate, clipped to the box; uniform points are
    uniform in the box.
    """
    _check_pool(cache, counts)
    history, rollout = cache.history, cache.rollout
    k_start, *k_points = jax.random.split(key, 5)
    choice = jax.random.randint(k_start, (), 0, cache.window_starts.shape[0])
    start = cache.window_starts[choice]
    return Window(
        poses=jax.lax.dynamic_slice_in_dim(cache.poses, start, cache.window_length),
        heights=jax.lax.dynamic_slice_in_dim(cache.heights, start, history),
        target_heights=jax.lax.dynamic_slice_in_dim(cache.heights, start + history, rollout),
        **_target_points(k_points, cache, start + history + jnp.arange(rollout), counts),
        start=start,
    )


def sample_frame(key, cache: DeviceCache, counts: PointCounts) -> Window:
    """One frame drawn uniformly from all of the cache's, as a Window of one target and no
    history (poses (1,D), heights (0,N)); start is the frame's global index. What the latent
    methods' auto-decoding trains on: every frame's embedding is fitted, the first of each
    range too."""
    _check_pool(cache, counts)
    k_frame, *k_points = jax.random.split(key, 5)
    frame = jax.random.randint(k_frame, (), 0, cache.poses.shape[0])
    return Window(
        poses=cache.poses[frame][None],
        heights=jnp.zeros((0, cache.heights.shape[1]), cache.heights.dtype),
        target_heights=cache.heights[frame][None],
        **_target_points(k_points, cache, frame[None], counts),
        start=frame,
    )


def _check_pool(cache: DeviceCache, counts: PointCounts) -> None:
    pool = cache.points.shape[1]
    for name in ("surface", "perturbed"):
        if getattr(counts, name) > pool:
            raise ValueError(
                f"counts.{name} = {getattr(counts, name)} exceeds the {pool} points per frame of "
                "the cache's pools (subsets are drawn without replacement); prepare the cache "
                "with more points (data.points, --points) or use smaller counts"
            )


def _target_points(keys, cache: DeviceCache, targets, counts: PointCounts) -> dict:
    """The point sets of target frames (R,) (global indices) from 4 keys, as `sample_window`
    describes: the Window fields surface_points ... box_max."""
    pool, rollout = cache.points.shape[1], targets.shape[0]
    k_surface, k_base, k_noise, k_uniform = keys
    frame_pool = cache.points[targets]
    box_min = frame_pool.min(axis=1) - counts.margin
    box_max = frame_pool.max(axis=1) + counts.margin
    surface = _subsets(k_surface, rollout, pool, counts.surface)
    base = _subsets(k_base, rollout, pool, counts.perturbed)
    noise = counts.sigma * jax.random.normal(k_noise, (rollout, counts.perturbed, 3))
    perturbed = jnp.clip(cache.points[targets[:, None], base] + noise, box_min[:, None], box_max[:, None])
    unit = jax.random.uniform(k_uniform, (rollout, counts.uniform, 3))
    rows = targets[:, None]
    return dict(surface_points=cache.points[rows, surface], surface_normals=cache.normals[rows, surface],
                perturbed_points=perturbed, uniform_points=box_min[:, None] + unit * (box_max - box_min)[:, None],
                box_min=box_min, box_max=box_max)


@jax.jit(static_argnames="batch_size")
def sample_batch(key, cache: DeviceCache, counts: PointCounts, batch_size: int) -> Window:
    """`batch_size` independent windows: every Window field gains a leading (batch_size,) axis."""
    keys = jax.random.split(key, batch_size)
    return jax.vmap(sample_window, in_axes=(0, None, None))(keys, cache, counts)


def with_rollout(cache: DeviceCache, rollout: int) -> DeviceCache:
    """The same device arrays with windows of `rollout` predicted frames (no copy): the window
    starts are recomputed from the cache's ranges; ranges too short for them hold none."""
    _check_window_sizes(cache.history, rollout)
    length = cache.history + rollout
    offsets = np.cumsum([0] + [stop - start for _, start, stop in cache.ranges])
    starts = [offset + np.arange(max(stop - start - length + 1, 0))
              for offset, (_, start, stop) in zip(offsets, cache.ranges)]  # fmt: skip
    window_starts = np.concatenate(starts).astype(np.int32)
    if window_starts.size == 0:
        raise ValueError(f"no range of the cache holds a window of {length} frames")
    return dataclasses.replace(
        cache, rollout=rollout, window_starts=jax.device_put(window_starts, cache.window_starts.sharding)
    )
