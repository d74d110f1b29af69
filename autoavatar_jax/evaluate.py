"""The paper's evaluation rollouts (Sec. 4): a prediction starts every 20 frames of an
evaluation sequence, reads the ground-truth height history only before its first frame and
its own re-encoded predictions after, and is scored after 1, 2, 4, 8, 16 and 30 steps.

All starts of an evaluation (every range of both sets) roll out together: one jitted
`model.avatar.rollout` `vmap`-ped over the starts, which keeps every step's `Frame`, so meshing
and the inside tests only decode.
Head, hands and feet keep the features of each rollout's first predicted frame (the paper's
inference setting). `evaluate_ranges` yields one `StepRecord` per start and step.

The untrained rows (`UNTRAINED`) are scored by the same code: 'body' is the untrained 'pose'
model with the body prior (the fitted body's own signed distance), 'hold' the untrained 'ours'
(the last observed surface held). They are where training starts, meshed and scored exactly
as the trained models are, so a trained row below them shows what training added.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
from collections.abc import Callable, Iterator
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from autoavatar_jax.body.observers import extremity_mask
from autoavatar_jax.configs import EvaluationConfig, ExperimentConfig
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.meshing import MeshResult, grid_for_box, mesh_sdf
from autoavatar_jax.metrics import inside_fractions, scan_inside, scan_to_prediction_mm, volume_change_mse
from autoavatar_jax.model.additions import with_body_prior
from autoavatar_jax.model.autoavatar import Frame, ModelConfig
from autoavatar_jax.model.avatar import Avatar, Rollout, rollout, rollout_at
from autoavatar_jax.model.fitting import fit_embeddings, fitted_frame, frame_points, training_mean
from autoavatar_jax.model.heights import crossed
from autoavatar_jax.sharding import replicate, shard_leading


def start_frames(num_frames: int, history: int, horizon: int, every: int) -> np.ndarray:
    """First predicted frames (S,) int of a sequence of `num_frames`: every `every`-th frame
    (20, 40, ...), keeping those with `history` ground-truth frames before them and `horizon`
    frames from them on. `history` is what the method reads (`reads_before`)."""
    for name, value in (("num_frames", num_frames), ("history", history), ("horizon", horizon), ("every", every)):
        if int(value) < 1:
            raise ValueError(f"{name} must be a positive integer, got {value}")
    first = every * max(1, -(-history // every))
    return np.arange(first, num_frames - horizon + 1, every, dtype=np.int64)


def reads_before(config: ModelConfig) -> int:
    """Ground-truth frames a method reads before its first prediction: T heights and T+1
    poses, or the TCN's 16 poses (15 before)."""
    return max(config.pose_frames - 1, config.history)


class RolloutInputs(NamedTuple):
    """Per start (S of them), K = horizon steps: poses (S, F-1+K, 75), the F-1 poses before
    the first predicted frame then the K predicted frames' (F = config.pose_frames); history
    (S, T, N) the ground-truth heights of the T frames before the first predicted frame."""

    poses: jax.Array
    history: jax.Array


def rollout_inputs(poses, heights, starts, config: ModelConfig, horizon: int, histories=None) -> RolloutInputs:
    """Slices a sequence's poses (L,75) and ground-truth heights (L,N) into RolloutInputs for
    the first predicted frames `starts` (S,); histories (S,T,*E) given (the latent methods'
    fitted embeddings) are the history instead, and heights is then not read."""
    poses, starts = np.asarray(poses), np.asarray(starts)
    before = config.pose_frames - 1
    if len(starts) and (starts.min() < reads_before(config) or starts.max() + horizon > len(poses)):
        raise ValueError(
            f"starts {starts.tolist()} need {reads_before(config)} frames before and {horizon} from "
            f"each, in a sequence of {len(poses)} frames"
        )
    pose_windows = np.stack([poses[s - before : s + horizon] for s in starts])
    if histories is None:
        heights = np.asarray(heights)
        histories = np.stack([heights[s - config.history : s] for s in starts])
    return RolloutInputs(jnp.asarray(pose_windows, jnp.float32), jnp.asarray(histories, jnp.float32))


@functools.partial(jax.jit, static_argnames=("warm_bracket", "steps"))
def rollouts(avatar: Avatar, inputs: RolloutInputs, warm_bracket: float = 0.0, steps: tuple | None = None) -> Rollout:
    """Every start's rollout at once, the extremities held (the paper's inference): a Rollout
    whose heights (S,K,N) and frames lead with (S,K), or with steps (1-based, static) given
    with (S,len(steps)), those steps' frames (read them with `frame_at`'s steps). A method
    that reads no history then computes those steps only (`model.avatar.rollout_at`; its
    heights are zeros). warm_bracket (metres, static) as for `model.avatar.rollout`
    (`EvaluationConfig.warm_bracket`). The avatar's config is static, so this compiles once
    per configuration, steps and input shapes."""
    if steps is not None and not avatar.config.autoregressive:
        frames = jax.vmap(functools.partial(rollout_at, avatar, steps=steps, hold_extremities=True))(*inputs)
        starts, horizon = inputs.poses.shape[0], inputs.poses.shape[1] - avatar.config.pose_frames + 1
        return Rollout(jnp.zeros((starts, horizon, inputs.history.shape[-1]), inputs.history.dtype), frames, None)
    step = functools.partial(rollout, avatar, hold_extremities=True, warm_bracket=warm_bracket)
    result = jax.vmap(step)(inputs.poses, inputs.history)
    if steps is None:
        return result
    kept = jax.tree_util.tree_map(lambda x: x[:, np.asarray(steps) - 1], result.frames)
    return Rollout(result.heights, kept, result.observed)


# The most starts one compiled rollout takes; more roll out in equal chunks of at most this many.
ROLLOUT_CHUNK = 16


def start_bucket(count: int, devices: int = 1) -> int:
    """How many starts the rollout of `count` starts is compiled for: all of them up to
    ROLLOUT_CHUNK, beyond it the size of the fewest equal chunks of at most that many, made
    a multiple of `devices`. The evaluation rolls out all its starts in one call
    (`evaluate_ranges`): one compilation per method, and padded starts only where equal
    chunks or the devices ask for them."""
    if count < 1:
        raise ValueError(f"a rollout needs at least one start, got {count}")
    chunks = -(-count // ROLLOUT_CHUNK)
    bucket = -(-count // chunks)
    return -(-bucket // devices) * devices


def sharded_rollouts(avatar: Avatar, inputs: RolloutInputs, mesh: Mesh | None = None,
                     warm_bracket: float = 0.0, steps: tuple | None = None) -> Rollout:
    """`rollouts` of S starts padded to `start_bucket`'s size with copies of the last start
    (dropped again) and run in chunks of that size, each split over the devices of a
    `sharding.data_mesh`; the result on the first device, where meshing and the metrics read
    it. Every start's rollout is its own, so the padding changes no result."""
    devices = 1 if mesh is None else mesh.size
    count = inputs.poses.shape[0]
    bucket = start_bucket(count, devices)
    pad = (-count) % bucket
    padded = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), inputs)
    if devices > 1:
        avatar = replicate(avatar, mesh)
    chunks = []
    for first in range(0, count + pad, bucket):
        chunk = jax.tree_util.tree_map(lambda x: x[first : first + bucket], padded)
        chunks.append(rollouts(avatar, chunk if devices == 1 else shard_leading(chunk, mesh), warm_bracket, steps))
    if devices > 1:
        chunks = jax.device_put(chunks, mesh.devices.flat[0])
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x)[:count], *chunks)


def frame_at(result: Rollout, start: int, step: int, steps: tuple | None = None) -> Frame:
    """The Frame of rollout step `step` (1-based) of start index `start` of `rollouts`'
    result, made for `steps` (None: every step)."""
    if steps is not None and step not in steps:
        raise ValueError(f"rollout step {step} was not kept: the rollout kept steps {steps}")
    index = step - 1 if steps is None else steps.index(step)
    return jax.tree_util.tree_map(lambda x: x[start, index], result.frames)


def _decode(args, points):
    avatar, frame = args
    return avatar.sdf(frame, points, evaluation=True)


@jax.jit
def inside_test(avatar: Avatar, frame: Frame, points):
    """Whether world points (P,3) lie inside a frame's predicted surface: (P,) bool."""
    return avatar.sdf(frame, points, evaluation=True) < 0.0


def frame_mesh(avatar: Avatar, frame: Frame, settings: EvaluationConfig) -> MeshResult:
    """The marching-cubes mesh of a frame's SDF on a grid over its posed body's box +-
    settings.mesh_margin; the SDF compiles once per configuration, whatever the frame."""
    vertices = np.asarray(frame.vertices)
    grid = grid_for_box(vertices.min(0), vertices.max(0), settings.mesh_resolution, settings.mesh_margin,
                        settings.start_resolution)
    return mesh_sdf(_decode, (avatar, frame), grid, start_resolution=settings.start_resolution,
                    lipschitz=settings.lipschitz)


def height_errors(predicted, truth, h_min: float, h_max: float, signed: bool = False):
    """Mean |predicted - truth| (K,) per step over the vertices where the ground truth found a
    crossing (`heights.crossed`); predicted, truth (S,K,N). signed: the mean of predicted -
    truth instead, the bias (negative where the predicted surface lies inside the scan's). A
    cheap diagnostic beside the mesh metrics."""
    valid = crossed(truth, h_min, h_max)
    difference = predicted - truth
    if not signed:
        difference = jnp.abs(difference)
    return jnp.sum(difference * valid, axis=(0, 2)) / jnp.maximum(jnp.sum(valid, axis=(0, 2)), 1)


def volume_change_vertices(body) -> np.ndarray:
    """The registration vertices (V',) int whose volume change is scored: those off head,
    hands and feet (`body.observers.extremity_mask` below 0.5), as the paper's metric reads
    them. body: a `BodyModel`, or its skinning weights (N,J)."""
    weights = getattr(body, "lbs_weights", body)
    return np.flatnonzero(extremity_mask(np.asarray(weights)) < 0.5)


class ScanFractions:
    """Inside fractions (V',) of the simplified scans at cube points around the registration
    vertices `vertices` (V',) int (None: all V of them), memoised per (sequence, frame): they
    are the same for every method. `evaluate_ranges` tests its predictions at the same
    vertices; `volume_change_vertices` names the ones the volume change reads, and the others
    would cost their inside tests for nothing."""

    def __init__(self, cache: Cache, registrations: dict, offsets, vertices=None):
        self.cache, self.registrations, self.offsets = cache, registrations, np.asarray(offsets)
        counts = {np.shape(r)[1] for r in registrations.values()}
        self.vertices = None if vertices is None else np.asarray(vertices, np.int64)
        if self.vertices is not None and (self.vertices.ndim != 1 or not all(
                np.all((self.vertices >= 0) & (self.vertices < count)) for count in counts)):
            raise ValueError(f"ScanFractions: vertices must be indices (V',) into the registrations' "
                             f"{', '.join(map(str, sorted(counts)))} vertices, got {self.vertices.shape} "
                             f"from {self.vertices.min(initial=0)} to {self.vertices.max(initial=0)}")
        self._memo = {}

    def centers(self, name: str, t: int) -> np.ndarray:
        """The scored registration vertices (V',3) of frame t of sequence `name`."""
        centers = np.asarray(self.registrations[name][t])
        return centers if self.vertices is None else centers[self.vertices]

    def scored(self, mask) -> np.ndarray:
        """A per-vertex array (V,...) at the scored vertices (V',...)."""
        return np.asarray(mask) if self.vertices is None else np.asarray(mask)[self.vertices]

    def __call__(self, name: str, t: int) -> np.ndarray:
        if (name, t) not in self._memo:
            vertices, faces = self.cache.scan(name, t)
            inside = lambda points: scan_inside(vertices, faces, points)  # noqa: E731
            # Evaluation threads may both compute a frame; they store the same fractions.
            self._memo.setdefault((name, t), inside_fractions(inside, self.centers(name, t), self.offsets))
        return self._memo[name, t]


@dataclasses.dataclass(frozen=True)
class StepRecord:
    """One rollout step of one start: the sequence, the start's index among the sequence's
    starts and its first predicted frame, the 1-based step and the frame it predicts (step 0:
    for the latent methods, the fitted history's last frame, scored as a prediction is).
    distance_mm: scan-to-prediction (NaN when the prediction has no surface), None for a step
    meshed without being reported; volume_change: the MSE of this step against the one
    before (None where not computed); mesh when the caller asked for it; the SDF queries the
    mesh took and a dense grid would have; for the latent methods the RMS distance of the
    step's predicted embedding to the training frames' mean (None otherwise)."""

    sequence: str
    start_index: int
    start: int
    step: int
    frame: int
    distance_mm: float | None
    volume_change: float | None
    mesh: MeshResult | None
    queries: int
    dense_queries: int
    embedding_distance: float | None = None

    @property
    def reported(self) -> bool:
        return self.distance_mm is not None and self.step > 0


def steps_to_compute(config: ModelConfig, settings: EvaluationConfig, inside: bool, extra=()) -> tuple | None:
    """The 1-based rollout steps an evaluation reads (the reported ones, the inside test's when
    `inside`, and `extra`) for `rollouts`' steps, or None (every step): a method that reads no
    history of its own computes only those, an autoregressive one must roll out every step."""
    read = {*settings.steps, *(settings.inside_steps if inside else ()), *extra}
    return None if config.autoregressive or len(read) == settings.horizon else tuple(sorted(read))


def evaluate_sequence(avatar: Avatar, cache: Cache, name: str, first: int, stop: int, settings: EvaluationConfig,
                      scan_fractions: ScanFractions | None = None,
                      keep_mesh: Callable[[int, int], bool] | None = None, extra_steps: tuple = (),
                      progress=None, mesh: Mesh | None = None) -> Iterator[StepRecord]:
    """`evaluate_ranges` of the one evaluation range [first, stop) of sequence `name`;
    keep_mesh(start_index, step) and extra_steps are that range's."""
    keep = None if keep_mesh is None else (lambda sequence, start_index, step: keep_mesh(start_index, step))
    yield from evaluate_ranges(avatar, cache, [(name, first, stop)], settings, scan_fractions, keep,
                               {name: tuple(extra_steps)}, progress, mesh)


def evaluate_ranges(avatar: Avatar, cache: Cache, ranges, settings: EvaluationConfig,
                    scan_fractions: ScanFractions | None = None,
                    keep_mesh: Callable[[str, int, int], bool] | None = None, extra_steps: dict | None = None,
                    progress=None, mesh: Mesh | None = None, workers: int = 1) -> Iterator[StepRecord]:
    """Scores the rollouts of evaluation ranges [(sequence, first, stop), ...] (a split's, or
    both splits'): starts every settings.every frames of each, all of them rolled out in one
    call (one compilation, `start_bucket`), meshes and metrics only at the reported steps;
    yields a StepRecord per start and step, range by range. scan_fractions enables the
    volume change (over its vertices off head, hands and feet). keep_mesh(sequence,
    start_index, step) says which meshes the records carry; extra_steps {sequence: steps}
    are meshed (not scored) for the starts and steps it keeps. progress, a tqdm bar, advances
    once per record. With a mesh of several devices the starts roll out split over them
    (`sharded_rollouts`). workers > 1 meshes and scores that many starts at a time, on
    threads (meshing's host work and its SDF calls then overlap; each start's records come
    whole, in the same order): for a machine the evaluation has to itself."""
    config = avatar.config
    keep_mesh = keep_mesh or (lambda sequence, start_index, step: False)
    extra_steps = extra_steps or {}
    plans, inputs = [], []
    for name, first, stop in ranges:
        starts = first + start_frames(stop - first, reads_before(config), settings.horizon, settings.every)
        if len(starts) == 0:
            continue
        arrays = cache.arrays(name)
        histories = fitted_histories(avatar, arrays, starts, settings) if config.uses_latents else None
        inputs.append(rollout_inputs(arrays["poses"], None if config.uses_latents else arrays["heights"], starts,
                                     config, settings.horizon, histories))
        extras = [tuple(t for t in extra_steps.get(name, ()) if t not in settings.steps and keep_mesh(name, s, t))
                  for s in range(len(starts))]
        plans.append((name, [int(t) for t in starts], histories, extras))
    if not plans:
        return
    # Committed where meshing reads it, as a restored checkpoint is: jit keys its executables
    # on whether arguments are committed, so a trained avatar and the untrained one of the
    # same configuration then share every compiled rollout, SDF and inside test.
    avatar = jax.device_put(avatar, jax.devices()[0] if mesh is None else mesh.devices.flat[0])
    steps = steps_to_compute(config, settings, scan_fractions is not None,
                             [t for plan in plans for extras in plan[3] for t in extras])
    result = sharded_rollouts(avatar, jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *inputs), mesh,
                              settings.warm_bracket, steps)
    distances = None
    if config.uses_latents:
        # How far each predicted embedding lies from the training mean (RMS per component):
        # a collapse to the mean shape shows as a distance falling to zero.
        offsets_from_mean = np.asarray(result.heights - training_mean(avatar))
        distances = np.sqrt(np.mean(offsets_from_mean.reshape(*offsets_from_mean.shape[:2], -1) ** 2, axis=-1))
    keep = offsets = None
    if scan_fractions is not None:
        keep = scan_fractions.scored(np.asarray(avatar.context.extremity) < 0.5)
        offsets = jnp.asarray(scan_fractions.offsets, jnp.float32)
    # One task per start, `row` its place in the rollout: ranges in order, their starts in order.
    tasks = []
    for name, starts, histories, extras in plans:
        for s, start in enumerate(starts):
            row = len(tasks)
            tasks.append(functools.partial(
                _start_records, avatar, cache, name, s, start, row, result, steps, settings, scan_fractions,
                keep, offsets, extras[s], keep_mesh, None if histories is None else histories[s, -1],
                None if distances is None else distances[row]))
    for records in _run_in_order(tasks, workers):
        for record in records:
            if progress is not None:
                progress.update(1)
            yield record


def _run_in_order(tasks, workers: int) -> Iterator:
    """The tasks' generators (callables returning iterators), one after the other; with
    workers > 1 the tasks after the first run on that many threads, each task's output
    gathered whole, in order. The first runs alone, so that what it compiles the others
    find compiled."""
    if workers < 1:
        raise ValueError(f"workers must be a positive number of threads, got {workers}")
    if workers == 1 or len(tasks) < 2:
        yield from (task() for task in tasks)
        return
    yield list(tasks[0]())
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        yield from pool.map(lambda task: list(task()), tasks[1:])


def _start_records(avatar: Avatar, cache: Cache, name: str, s: int, start: int, row: int, result: Rollout,
                   steps, settings: EvaluationConfig, scan_fractions, keep, offsets, extras, keep_mesh,
                   history, distances) -> Iterator[StepRecord]:
    """The records of start index s (first predicted frame `start`) of sequence `name`, row
    `row` of the rollout `result` (made for `steps`): as `evaluate_ranges` yields them."""
    if history is not None:
        yield _history_record(avatar, cache, name, s, start, history, settings)
    fractions = {}
    if scan_fractions is not None:
        for step in settings.inside_steps:
            centers = scan_fractions.centers(name, start + step - 1)
            points = jnp.asarray(centers, jnp.float32)[:, None, :] + offsets[None]
            flags = np.asarray(inside_test(avatar, frame_at(result, row, step, steps), points.reshape(-1, 3)))
            fractions[step] = (flags.reshape(-1, len(offsets)).mean(axis=1), scan_fractions(name, start + step - 1))
    for step in sorted((*settings.steps, *extras)):
        target = start + step - 1
        surface = frame_mesh(avatar, frame_at(result, row, step, steps), settings)
        distance = volume = None
        if step in settings.steps:
            distance = _scored_mesh(cache, name, target, surface)
            if fractions and step in settings.volume_steps:
                (pred_a, scan_a), (pred_b, scan_b) = fractions[step - 1], fractions[step]
                volume = volume_change_mse(np.stack([scan_a, scan_b]), np.stack([pred_a, pred_b]), keep)
        yield StepRecord(name, s, start, step, target, distance, volume,
                         surface if keep_mesh(name, s, step) else None, surface.queries, surface.dense_queries,
                         None if distances is None else float(distances[step - 1]))


def _scored_mesh(cache: Cache, name: str, frame: int, surface: MeshResult) -> float:
    """A mesh's scan-to-prediction distance to frame `frame` of sequence `name` (mm; NaN for
    a mesh with no surface)."""
    if not len(surface.faces):
        return float("nan")
    return scan_to_prediction_mm(cache.scan(name, frame)[0], surface.vertices, surface.faces)


_fitted_frame = jax.jit(fitted_frame)


def embedding_mesh_mm(avatar: Avatar, cache: Cache, name: str, frame: int, embedding,
                      settings: EvaluationConfig) -> tuple[float, MeshResult]:
    """A latent method's embedding (*E) decoded in the pose of frame `frame` of sequence `name`
    as the fit decodes it, meshed and scored as a prediction is: (mm, its mesh)."""
    pose = jax.device_put(np.asarray(cache.arrays(name)["poses"][frame], np.float32))
    surface = frame_mesh(avatar, _fitted_frame(avatar, embedding, pose), settings)
    return _scored_mesh(cache, name, frame, surface), surface


def _history_record(avatar: Avatar, cache: Cache, name: str, index: int, start: int, embedding,
                    settings: EvaluationConfig) -> StepRecord:
    """Step 0 of a latent method's start: the last fitted history frame (start - 1) decoded
    from its embedding (*E), meshed and scored as a prediction is."""
    distance, surface = embedding_mesh_mm(avatar, cache, name, start - 1, embedding, settings)
    return StepRecord(name, index, start, 0, start - 1, distance, None, None, surface.queries, surface.dense_queries)


# How many training frames `training_frames_mm` scores, spread evenly over the training split:
# twice the default protocol's 13 starts, about a minute of meshing in `quick`.
TRAINING_REFERENCE_FRAMES = 26


def training_frames_mm(avatar: Avatar, cache: Cache, settings: EvaluationConfig,
                       count: int = TRAINING_REFERENCE_FRAMES) -> float:
    """The latent methods' reference for their fitted histories: the mean scan-to-prediction
    distance (mm) of `count` training frames, spread evenly over the training split, each
    decoded from the embedding training learnt for it (the embeddings' table is over the
    training ranges that hold a window, as `data.pipeline.split_frames` counts them)."""
    length = avatar.config.pose_frames
    frames = [(name, t) for name, first, stop in cache.split("train") if stop - first >= length
              for t in range(first, stop)]
    table = avatar.params["embeddings"]
    if len(frames) != table.shape[0]:
        raise ValueError(f"the avatar holds {table.shape[0]} training embeddings, the cache's training split "
                         f"{len(frames)} frames: it was trained on another split")
    chosen = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    return _mean([embedding_mesh_mm(avatar, cache, *frames[i], table[i], settings)[0] for i in chosen])


def fitted_histories(avatar: Avatar, arrays: dict, starts, settings: EvaluationConfig):
    """The latent methods' history (S,T,*E): each start's T frames before its first predicted
    one fitted to their scans' point pools (`model.fitting.fit_embeddings`), the first from
    the training frames' mean; the points drawn with settings.seed."""
    history = avatar.config.history
    frames = np.stack([np.arange(s - history, s) for s in starts])
    pools, normals = (jnp.asarray(np.asarray(arrays[key])[frames], jnp.float32) for key in ("points", "normals"))
    keys = jax.random.split(jax.random.key(settings.seed), frames.size).reshape(frames.shape)
    draw = functools.partial(frame_points, counts=settings.embedding_points)
    points = jax.vmap(jax.vmap(draw))(keys, pools, normals)
    poses = jnp.asarray(np.asarray(arrays["poses"])[frames], jnp.float32)
    start = jnp.broadcast_to(training_mean(avatar), (len(starts), *avatar.config.embedding_shape))
    fit = functools.partial(fit_embeddings, steps=settings.embedding_steps,
                            learning_rate=settings.embedding_learning_rate)
    embeddings, _ = jax.vmap(fit, in_axes=(None, 0, 0, 0))(avatar, poses, points, start)
    return embeddings


# The untrained rows and the method whose untrained model, with the body prior, each one is.
UNTRAINED = {"body": "pose", "hold": "ours"}


def untrained_config(kind: str, config: ExperimentConfig) -> ExperimentConfig:
    """The configuration of an untrained row (`UNTRAINED`): its method with the body prior on,
    everything else `config`'s, so its model is the one that method's training starts from."""
    if kind not in UNTRAINED:
        raise ValueError(f"unknown untrained row {kind!r}; valid: {', '.join(UNTRAINED)}")
    config = config.with_method(UNTRAINED[kind])
    return dataclasses.replace(config, model=with_body_prior(config.model))


def count_records(cache: Cache, split: str, config: ModelConfig, settings: EvaluationConfig) -> int:
    """How many reported (start, step) records `evaluate_ranges` yields over a split."""
    return sum(len(start_frames(b - a, reads_before(config), settings.horizon, settings.every)) * len(settings.steps)
               for _, a, b in cache.split(split))


def summarise(records: list[StepRecord], settings: EvaluationConfig) -> dict:
    """Means over every start of a split's reported records: {"scan_to_pred_mm": {step: mm},
    "volume_change_mse": {step: mse} or None (when any start lacks it), "starts": S,
    "missing_surfaces": how many predictions had none, "query_ratio": SDF queries made over a
    dense grid's}; for the latent methods also "embedding_distance_to_mean" {step: RMS} and
    "history_fit_mm", the fitted histories' last frames' distance (their step-0 records)."""
    reported = [r for r in records if r.reported]
    histories = [r.distance_mm for r in records if r.step == 0]
    by_step = {step: [r for r in reported if r.step == step] for step in settings.steps}
    volume = None
    volume_records = [r for r in reported if r.step in settings.volume_steps]
    if volume_records and all(r.volume_change is not None for r in volume_records):
        volume = {str(step): _mean([r.volume_change for r in by_step[step]]) for step in settings.volume_steps}
    latent = {}
    if reported and reported[0].embedding_distance is not None:
        latent["embedding_distance_to_mean"] = {str(step): _mean([r.embedding_distance for r in rs])
                                                for step, rs in by_step.items()}
    if histories:
        latent["history_fit_mm"] = _mean(histories)
    return {
        **latent,
        "scan_to_pred_mm": {str(step): _mean([r.distance_mm for r in rs]) for step, rs in by_step.items()},
        "volume_change_mse": volume,
        "starts": len({(r.sequence, r.start) for r in reported}),
        "missing_surfaces": int(sum(np.isnan(r.distance_mm) for r in reported)),
        "query_ratio": round(sum(r.queries for r in reported) / max(1, sum(r.dense_queries for r in reported)), 4),
    }


def _mean(values) -> float | None:
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    return float(values.mean()) if len(values) else None
