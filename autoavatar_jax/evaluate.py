"""The paper's evaluation rollouts (Sec. 4): a prediction starts every 20 frames of an
evaluation sequence, reads the ground-truth height history only before its first frame and
its own re-encoded predictions after, and is scored after 1, 2, 4, 8, 16 and 30 steps.

All starts of a sequence roll out together: one jitted computation, a `lax.scan` over the
steps `vmap`-ped over the starts. Head, hands and feet keep the features of each rollout's
first predicted frame (the paper's inference setting).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.data.prepare import load_manifest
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


def step_history(history, predicted, step: int):
    """The height history (T,N) that rollout step `step` (1-based) reads: ground truth
    history (T,N) followed by predictions (K,N), the T frames before the step's frame."""
    heights = jnp.concatenate([history, predicted], axis=0)
    t = history.shape[0]
    return heights[step - 1 : step - 1 + t]


def step_sdf(params, context: BodyContext, config: ModelConfig, poses, history, predicted, reference, step: int):
    """The SDF ((P,3) -> (P,)) of rollout step `step` (1-based) of one start: poses
    (F-1+K,75), history (T,N), predicted (K,N), reference (N,C') as `rollout` returns them."""
    net = AutoAvatar(config)
    window = poses[step - 1 : step - 1 + config.pose_frames]
    heights = step_history(history, predicted, step)
    features = _step_features(net, params, context, config, heights, window, reference, step == 1)
    return frame_sdf(decoder_of(net, params), context, features, window[-1], config)


def height_errors(predicted, truth, h_min: float):
    """Mean |predicted - truth| (K,) per step over the vertices where the ground truth found a
    crossing; predicted, truth (S,K,N). A cheap diagnostic beside the mesh metrics."""
    valid = truth > h_min
    return jnp.sum(jnp.abs(predicted - truth) * valid, axis=(0, 2)) / jnp.maximum(jnp.sum(valid, axis=(0, 2)), 1)


def load_run_record(run_dir) -> dict:
    """RUN/config.json, with a clear error when the directory holds no run."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {run_dir} is not a training run (python -m autoavatar_jax.train)")
    return json.loads(path.read_text())


def evaluation_ranges(cache_dir, split: str) -> list[tuple[str, int, int]]:
    """The (sequence, start, stop) frame ranges of an evaluation split of a prepared cache."""
    splits = load_manifest(cache_dir)["split"]
    if split not in splits:
        raise ValueError(f"{cache_dir} has no split '{split}'; it has {', '.join(splits)}")
    return [(name, int(a), int(b)) for name, a, b in splits[split]]
