"""The paper's evaluation rollouts (Sec. 4): a prediction starts every 20 frames of an
evaluation sequence, reads the ground-truth height history only before its first frame and
its own re-encoded predictions after, and is scored after 1, 2, 4, 8, 16 and 30 steps.

All starts of a sequence roll out together: one jitted computation, a `lax.scan` over the
steps `vmap`-ped over the starts. Head, hands and feet keep the features of each rollout's
first predicted frame (the paper's inference setting).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.data import formats
from autoavatar_jax.data.prepare import load_manifest, load_sequence_arrays, pose_body, simplified_scan
from autoavatar_jax.meshing import GridSpec, MeshResult, grid_for_box, mesh_sdf
from autoavatar_jax.metrics import inside_fractions, scan_inside, scan_to_prediction_mm, volume_change_mse
from autoavatar_jax.model.autoavatar import (
    AutoAvatar,
    BodyContext,
    ModelConfig,
    decoder_of,
    encode_heights,
    frame_sdf,
    freeze_extremities,
)

REPORTED_STEPS = (1, 2, 4, 8, 16, 30)
START_EVERY = 20


def start_frames(num_frames: int, history: int, horizon: int = max(REPORTED_STEPS),
                 every: int = START_EVERY) -> np.ndarray:
    """First predicted frames (S,) int of a sequence of `num_frames`: every `every`-th frame
    (20, 40, ...), keeping those with `history` ground-truth frames before them and `horizon`
    frames from them on. `history` is what the method reads: T heights and T+1 poses, or the
    TCN's 16 poses (15 before the first prediction)."""
    for name, value in (("num_frames", num_frames), ("history", history), ("horizon", horizon), ("every", every)):
        if int(value) < 1:
            raise ValueError(f"{name} must be a positive integer, got {value}")
    first = every * max(1, -(-history // every))
    return np.arange(first, num_frames - horizon + 1, every, dtype=np.int64)


class RolloutInputs(NamedTuple):
    """Per start (S of them), K = horizon steps: poses (S, F-1+K, 75), the F-1 poses before
    the first predicted frame then the K predicted frames' (F = config.pose_frames); history
    (S, T, N) the ground-truth heights of the T frames before the first predicted frame."""

    poses: jax.Array
    history: jax.Array


def rollout_inputs(poses, heights, starts, config: ModelConfig, horizon: int) -> RolloutInputs:
    """Slices a sequence's poses (L,75) and ground-truth heights (L,N) into RolloutInputs for
    the first predicted frames `starts` (S,)."""
    poses, heights, starts = np.asarray(poses), np.asarray(heights), np.asarray(starts)
    before = config.pose_frames - 1
    if len(starts) and (starts.min() < max(before, config.history) or starts.max() + horizon > len(poses)):
        raise ValueError(
            f"starts {starts.tolist()} need {max(before, config.history)} frames before and {horizon} from "
            f"each, in a sequence of {len(poses)} frames"
        )
    pose_windows = np.stack([poses[s - before : s + horizon] for s in starts])
    histories = np.stack([heights[s - config.history : s] for s in starts])
    return RolloutInputs(jnp.asarray(pose_windows, jnp.float32), jnp.asarray(histories, jnp.float32))


def _step_features(net, params, context, config, heights, poses, reference, first):
    """Features (N,C) of one rollout step, extremities held at `reference` after the first."""
    features = net.apply(params, context, heights, poses, method=AutoAvatar.encode)
    frozen = freeze_extremities(features, reference, context.extremity)
    return jnp.where(first, features, frozen)


def rollout(params, context: BodyContext, config: ModelConfig, inputs: RolloutInputs, horizon: int):
    """Autoregressive rollouts of every start at once.

    Returns (heights (S,K,N), reference (S,N,C')): each step's re-encoded prediction (zeros
    for methods that read no heights) and each rollout's first-frame features, which hold the
    extremities. `step_sdf` rebuilds any step's SDF from these.
    """
    net = AutoAvatar(config)
    frames = config.pose_frames

    if not config.uses_heights:
        # Without heights every step is a pure function of its poses: only the first frame's
        # features (the extremities' reference) need computing here.
        first = jax.vmap(lambda p, h: net.apply(params, context, h, p[:frames], method=AutoAvatar.encode))(
            inputs.poses, inputs.history
        )
        return jnp.zeros(inputs.history.shape[:1] + (horizon,) + inputs.history.shape[2:]), first
    decode = decoder_of(net, params)

    def one(poses, history):
        def step(carry, r):
            heights, reference = carry
            window = jax.lax.dynamic_slice_in_dim(poses, r, frames)
            features = _step_features(net, params, context, config, heights, window, reference, r == 0)
            reference = jnp.where(r == 0, features, reference)
            sdf = frame_sdf(decode, context, features, window[-1], config)
            predicted = encode_heights(context, sdf, window[-1], config)
            heights = jnp.concatenate([heights[1:], predicted[None]], axis=0)
            return (heights, reference), predicted

        channels = jax.eval_shape(
            lambda: net.apply(params, context, history, poses[:frames], method=AutoAvatar.encode)
        ).shape[-1]
        reference = jnp.zeros((history.shape[-1], channels), history.dtype)
        (_, reference), predicted = jax.lax.scan(step, (history, reference), jnp.arange(horizon))
        return predicted, reference

    return jax.vmap(one)(inputs.poses, inputs.history)


# The config and horizon are static: one compilation per method and number of starts.
jitted_rollout = jax.jit(rollout, static_argnums=(2, 4))


def step_history(history, predicted, step):
    """The height history (T,N) that rollout step `step` (1-based, int or traced) reads:
    ground truth history (T,N) followed by predictions (K,N), the T frames before the step's
    frame."""
    heights = jnp.concatenate([history, predicted], axis=0)
    return jax.lax.dynamic_slice_in_dim(heights, step - 1, history.shape[0])


def step_sdf(params, context: BodyContext, config: ModelConfig, poses, history, predicted, reference, step):
    """The SDF ((P,3) -> (P,)) of rollout step `step` (1-based, int or traced) of one start:
    poses (F-1+K,75), history (T,N), predicted (K,N), reference (N,C') as `rollout` returns
    them."""
    net = AutoAvatar(config)
    window = jax.lax.dynamic_slice_in_dim(poses, step - 1, config.pose_frames)
    heights = step_history(history, predicted, step)
    features = _step_features(net, params, context, config, heights, window, reference, step == 1)
    return frame_sdf(decoder_of(net, params), context, features, window[-1], config)


def height_errors(predicted, truth, h_min: float):
    """Mean |predicted - truth| (K,) per step over the vertices where the ground truth found a
    crossing; predicted, truth (S,K,N). A cheap diagnostic beside the mesh metrics."""
    valid = truth > h_min
    return jnp.sum(jnp.abs(predicted - truth) * valid, axis=(0, 2)) / jnp.maximum(jnp.sum(valid, axis=(0, 2)), 1)


def evaluation_ranges(cache_dir, split: str) -> list[tuple[str, int, int]]:
    """The (sequence, start, stop) frame ranges of an evaluation split of a prepared cache."""
    splits = load_manifest(cache_dir)["split"]
    if split not in splits:
        raise ValueError(f"{cache_dir} has no split '{split}'; it has {', '.join(splits)}")
    return [(name, int(a), int(b)) for name, a, b in splits[split]]


@dataclasses.dataclass(frozen=True)
class EvaluationSettings:
    """How predictions are scored: marching cubes on a grid over the posed body's box +-
    mesh_margin with mesh_resolution cells on its longest axis, refined from start_resolution
    (`meshing.mesh_sdf`, exact for SDFs of Lipschitz constant up to `lipschitz`); the reported
    rollout steps (the horizon is the last), a start every `every` frames; the volume change
    from cube_points points drawn (seed) in a cube_size cube around each registration vertex."""

    mesh_resolution: int = 128
    start_resolution: int = 16
    mesh_margin: float = 0.1
    lipschitz: float = 1.5
    steps: tuple = REPORTED_STEPS
    every: int = START_EVERY
    cube_points: int = 10
    cube_size: float = 0.05
    seed: int = 0

    def __post_init__(self):
        steps = tuple(int(s) for s in self.steps)
        if not steps or steps != tuple(sorted(set(steps))) or steps[0] < 1:
            raise ValueError(f"steps must be increasing positive integers, got {self.steps}")
        object.__setattr__(self, "steps", steps)

    @property
    def horizon(self) -> int:
        return self.steps[-1]

    @property
    def volume_steps(self) -> tuple:
        """Reported steps with a volume change: those with a predicted frame before them."""
        return tuple(s for s in self.steps if s >= 2)

    @property
    def inside_steps(self) -> tuple:
        """The steps whose inside fractions the volume changes need."""
        return tuple(sorted({t for s in self.volume_steps for t in (s - 1, s)}))


EVALUATION_PRESETS = {"quick": EvaluationSettings(mesh_resolution=128), "paper": EvaluationSettings(mesh_resolution=256)}


@functools.lru_cache(maxsize=8)
def step_points_sdf(config: ModelConfig):
    """(args, points (P,3)) -> SDF (P,) of a rollout step, args = (params, context, poses,
    history, predicted, reference, step) as for `step_sdf`: one function per config, so
    `meshing.mesh_sdf` compiles it once for every start and step."""

    def sdf(args, points):
        params, context, poses, history, predicted, reference, step = args
        return step_sdf(params, context, config, poses, history, predicted, reference, step)(points)

    return sdf


@functools.lru_cache(maxsize=8)
def _inside_test(config: ModelConfig):
    sdf = step_points_sdf(config)
    return jax.jit(lambda args, points: sdf(args, points) < 0.0)


def load_registrations(cache_dir, names) -> tuple[dict | None, str | None]:
    """The registrations (L,V,3) of the cache's sequences `names`, frame-aligned with the
    cache; (None, why) when the data root has none (the volume change is then skipped)."""
    manifest = load_manifest(cache_dir)
    root, subject = manifest["data_root"], manifest["subject"]
    if manifest["gender"] not in ("male", "female", "m", "f"):
        return None, f"DFaust registrations exist for male and female subjects only, not '{manifest['gender']}'"
    path = formats.registrations_path(root, manifest["gender"])
    if not os.path.isfile(path):
        return None, f"no registrations file {path}"
    sequences = {s.name: s for s in formats.load_sequences(root, subject)}
    registrations = {}
    for name in names:
        source = manifest["sequences"][name]["source"]
        registration = formats.read_registration(path, subject, source)
        if registration is None:
            return None, f"{path} holds no registration '{subject}_{source}'"
        registrations[name] = np.transpose(registration, (2, 0, 1))[sequences[name].pose_index]
    return registrations, None


class ScanFractions:
    """Inside fractions (V,) of the simplified scans at cube points around the registration
    vertices, memoised per (sequence, frame): they are the same for every method."""

    def __init__(self, cache_dir, registrations: dict, offsets):
        self.cache_dir, self.registrations, self.offsets = cache_dir, registrations, np.asarray(offsets)
        self._memo = {}

    def __call__(self, name: str, t: int) -> np.ndarray:
        if (name, t) not in self._memo:
            vertices, faces = simplified_scan(self.cache_dir, name, t)
            inside = lambda points: scan_inside(vertices, faces, points)  # noqa: E731
            self._memo[name, t] = inside_fractions(inside, self.registrations[name][t], self.offsets)
        return self._memo[name, t]


@dataclasses.dataclass
class SequenceScores:
    """Per start of one evaluation range: first predicted frames (S,), scan-to-prediction
    distances (S, len(steps)) mm (NaN where the prediction had no surface), volume-change
    MSEs (S, len(volume_steps)) or None, and the meshes {(start, step): (vertices, faces)}
    kept for rendering."""

    name: str
    starts: np.ndarray
    distance_mm: np.ndarray
    volume_change: np.ndarray | None
    meshes: dict
    queries: int
    dense_queries: int


def _frame_grid(context: BodyContext, pose, settings: EvaluationSettings) -> GridSpec:
    vertices = pose_body(context.body, np.asarray(pose)[None])[0][0]
    return grid_for_box(vertices.min(0), vertices.max(0), settings.mesh_resolution, settings.mesh_margin,
                        settings.start_resolution)


def step_args(params, context, inputs: RolloutInputs, predicted, reference, start: int, step: int):
    """The `step_points_sdf` arguments of rollout step `step` (1-based) of start index `start`."""
    return (params, context, inputs.poses[start], inputs.history[start], predicted[start], reference[start],
            jnp.asarray(step, jnp.int32))


def predicted_mesh(params, context, config, settings, inputs: RolloutInputs, predicted, reference, start: int,
                   step: int) -> MeshResult:
    """The marching-cubes mesh of rollout step `step` of start index `start` (into inputs)."""
    args = step_args(params, context, inputs, predicted, reference, start, step)
    pose = inputs.poses[start, config.pose_frames - 2 + step]
    return mesh_sdf(step_points_sdf(config), args, _frame_grid(context, pose, settings),
                    start_resolution=settings.start_resolution, lipschitz=settings.lipschitz)


def evaluate_sequence(params, context: BodyContext, config: ModelConfig, cache_dir, name: str, first: int,
                      stop: int, settings: EvaluationSettings, scan_fractions: ScanFractions | None = None,
                      keep: np.ndarray | None = None, mesh_steps: tuple = (), progress=None) -> SequenceScores:
    """Scores the rollouts of one evaluation range [first, stop) of sequence `name`: starts
    every settings.every frames, every start rolled out at once, meshes and metrics only at
    the reported steps. scan_fractions and keep (V,) bool (False on head, hands and feet)
    enable the volume change. The first start's meshes at mesh_steps are kept (those of
    unreported steps made from the same rollout); progress, a tqdm bar, advances once per
    (start, step) scored and per extra mesh."""
    arrays = load_sequence_arrays(cache_dir, name)
    poses, heights = np.asarray(arrays["poses"]), np.asarray(arrays["heights"])
    history = max(config.pose_frames - 1, config.history)
    starts = first + start_frames(stop - first, history, settings.horizon, settings.every)
    steps, volume_steps = settings.steps, settings.volume_steps
    distance = np.full((len(starts), len(steps)), np.nan)
    volume = np.full((len(starts), len(volume_steps)), np.nan) if scan_fractions is not None else None
    meshes, queries, dense = {}, 0, 0
    if len(starts) == 0:
        return SequenceScores(name, starts, distance, volume, meshes, 0, 0)
    inputs = rollout_inputs(poses, heights, starts, config, settings.horizon)
    predicted, reference = jitted_rollout(params, context, config, inputs, settings.horizon)
    inside = _inside_test(config)
    offsets = None if scan_fractions is None else jnp.asarray(scan_fractions.offsets, jnp.float32)
    for s, start in enumerate(starts):
        fractions = {}
        if scan_fractions is not None:
            centers = jnp.asarray(scan_fractions.registrations[name][start : start + settings.horizon], jnp.float32)
            for step in settings.inside_steps:
                args = step_args(params, context, inputs, predicted, reference, s, step)
                points = (centers[step - 1][:, None, :] + offsets[None]).reshape(-1, 3)
                flags = np.asarray(inside(args, points)).reshape(-1, len(offsets))
                fractions[step] = (flags.mean(axis=1), scan_fractions(name, int(start) + step - 1))
        for j, step in enumerate(steps):
            mesh = predicted_mesh(params, context, config, settings, inputs, predicted, reference, s, step)
            queries, dense = queries + mesh.queries, dense + mesh.dense_queries
            if len(mesh.faces):
                scan_vertices, _ = simplified_scan(cache_dir, name, int(start) + step - 1)
                distance[s, j] = scan_to_prediction_mm(scan_vertices, mesh.vertices, mesh.faces)
            if s == 0 and step in mesh_steps:
                meshes[int(start), step] = (mesh.vertices, mesh.faces)
            if progress is not None:
                progress.update(1)
        for step in (t for t in mesh_steps if s == 0 and t not in steps):
            mesh = predicted_mesh(params, context, config, settings, inputs, predicted, reference, s, step)
            meshes[int(start), step] = (mesh.vertices, mesh.faces)
            if progress is not None:
                progress.update(1)
        if volume is not None:
            for j, step in enumerate(volume_steps):
                (pred_a, scan_a), (pred_b, scan_b) = fractions[step - 1], fractions[step]
                volume[s, j] = volume_change_mse(np.stack([scan_a, scan_b]), np.stack([pred_a, pred_b]), keep)
    return SequenceScores(name, starts, distance, volume, meshes, queries, dense)



def count_scored(cache_dir, split: str, config: ModelConfig, settings: EvaluationSettings) -> int:
    """How many (start, step) pairs `evaluate_sequence` scores over a split, for progress bars."""
    history = max(config.pose_frames - 1, config.history)
    return sum(len(start_frames(b - a, history, settings.horizon, settings.every)) * len(settings.steps)
               for _, a, b in evaluation_ranges(cache_dir, split))


def summarise(scores: list[SequenceScores], settings: EvaluationSettings) -> dict:
    """Means over every start of a split: {"scan_to_pred_mm": {step: mm}, "volume_change_mse":
    {step: mse} or None, "starts": S, "missing_surfaces": how many predictions had none}."""
    distance = np.concatenate([s.distance_mm for s in scores]) if scores else np.zeros((0, len(settings.steps)))
    result = {
        "scan_to_pred_mm": {str(k): _mean(distance[:, j]) for j, k in enumerate(settings.steps)},
        "volume_change_mse": None,
        "starts": int(len(distance)),
        "missing_surfaces": int(np.isnan(distance).sum()),
    }
    if scores and all(s.volume_change is not None for s in scores):
        volume = np.concatenate([s.volume_change for s in scores])
        result["volume_change_mse"] = {str(k): _mean(volume[:, j]) for j, k in enumerate(settings.volume_steps)}
    return result


def _mean(values) -> float | None:
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    return float(values.mean()) if len(values) else None
