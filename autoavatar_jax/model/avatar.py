"""A trained avatar and its one rollout.

`Avatar` (a pytree: the parameters and the body context; its `ModelConfig` static) is what
training produces and what evaluation and animation drive. Its methods are the three things
everything above the network needs: the `Frame` of a prediction (the UNet once), the SDF of a
frame at any points (the decoder only), and one autoregressive step (predict, re-encode, shift
the history; Sec. 3.2 of the paper). `rollout` scans steps over a pose sequence; training
stage 2, evaluation (`jax.vmap` over starts) and animation all call it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.body.uv import from_uv
from autoavatar_jax.model import additions as A
from autoavatar_jax.model import original
from autoavatar_jax.model.autoavatar import AutoAvatar, ModelConfig
from autoavatar_jax.model.decoder import (
    decode_projected,
    decode_projected_with_partials,
    decoder_weights,
    project_features,
)
from autoavatar_jax.model.frame import (
    BodyContext,
    Frame,
    encode_heights,
    frame_geometry,
    frame_neighbours,
    freeze_extremities,
    posed_body,
    posed_frame,
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Avatar:
    """params, the `AutoAvatar` variables, and for the latent methods the training frames'
    embeddings (F,*E) under 'embeddings'; context, the body's constants; config static.
    zero_decoder (`with_zero_decoder_known`), a () bool array or None (not known): whether the
    decoder's output layer is zero, as where training starts on the body prior, so that the
    decoder gives exactly zero at every point and `sdf` does not run it. Traced, not static,
    so that untrained and trained avatars share their compiled programs."""

    params: dict
    context: BodyContext
    config: ModelConfig = dataclasses.field(metadata=dict(static=True))
    zero_decoder: jax.Array | None = None

    @property
    def net(self) -> AutoAvatar:
        return AutoAvatar(self.config)

    @property
    def variables(self) -> dict:
        """The network's variables, without the training frames' embeddings."""
        return {"params": self.params["params"]}

    def features(self, heights, poses):
        """Per-vertex features (N, config.feature_width) of the frame predicted from heights
        (T,N) and poses (config.pose_frames,75), the last being the predicted frame's
        (`AutoAvatar.features`)."""
        return self.net.apply(self.variables, self.context, heights, poses, method=AutoAvatar.features)

    def predict(self, history, poses):
        """The latent methods' next embedding (*E) from the T previous ones (T,*E) and poses
        (T+1,75) (`AutoAvatar.predict`)."""
        return self.net.apply(self.variables, self.context, history, poses, method=AutoAvatar.predict)

    def frame(self, heights, poses, reference=None, hold=True) -> Frame:
        """The Frame predicted from heights (T,N) (for the latent methods, embeddings (T,*E),
        whose successor is predicted first) and poses (config.pose_frames,75); with reference
        (M,C'), an earlier frame's `held_part`, head, hands and feet keep that frame's
        features where hold (a bool, traced or not) is true: the paper's inference setting
        (with the original's conventions, held in UV space)."""
        if self.config.uses_latents:
            return self.embedding_frame(self.predict(heights, poses), poses, reference, hold)
        return self._frame(heights, poses, reference, hold)

    def embedding_frame(self, embedding, poses, reference=None, hold=True) -> Frame:
        """The latent methods' Frame of one embedding (*E) in the pose poses[-1]; reference
        and hold as for `frame`."""
        return self._frame(embedding, poses, reference, hold)

    def _frame(self, heights, poses, reference, hold) -> Frame:
        context = self.context
        extremities = None
        if self.config.official_conventions:
            uv_map = self.net.apply(self.variables, context, heights, poses, method=AutoAvatar.uv_features)
            features = from_uv(context.raster, uv_map)
            extremities = original.extremity_part(context.raster, uv_map, context.extremity)[context.observers]
        else:
            features = self.features(heights, poses)
        frame = dataclasses.replace(posed_frame(context, poses[-1], features), extremities=extremities)
        if reference is None:
            return frame
        if extremities is not None:
            held = frame.features - extremities + reference
        else:
            held = freeze_extremities(frame.features, reference, context.extremity[context.observers])
        return dataclasses.replace(frame, features=jnp.where(hold, held, frame.features))

    def held_part(self, frame: Frame):
        """What later frames hold of this one (`frame`'s reference): its observer features
        (M,C'), or with the original's conventions their head/hands/feet part."""
        return frame.extremities if self.config.official_conventions else frame.features

    def sdf(self, frame: Frame, points, evaluation: bool = False):
        """The SDF (P,) of a frame at world points (P,3) (Sec. 3.3 of the paper): the k nearest
        observers of each point in the root frame, their (distance, cosine) and features,
        through the decoder; the additions, when on, finish it (`additions.finish_sdf`).
        evaluation: with the original's conventions, apply its feet rule (`original.feet_rule`),
        as it does at evaluation only."""
        indices = frame_neighbours(frame, points, self.config.neighbours)
        distance, cosine = frame_geometry(frame, points, indices)
        decoded = functools.partial(self._decoded_sdf, frame, distance, cosine, indices, evaluation)
        if self.zero_decoder is None:
            return decoded()
        # Under vmap over anything but avatars (starts, lines) the predicate stays unbatched, so one branch runs.
        return jax.lax.cond(self.zero_decoder, lambda: A.finish_sdf(self.config, jnp.zeros_like(distance[:, 0]),
                                                                    distance, cosine, frame.features, indices),
                            decoded)

    def _decoded_sdf(self, frame: Frame, distance, cosine, indices, evaluation: bool):
        weights = decoder_weights(self.params["params"]["decoder"])
        sdf = decode_projected(weights, project_features(weights, frame.features)[indices], distance, cosine)
        if evaluation and self.config.official_conventions:
            feet = original.feet_weights(self.context.body.lbs_weights)[self.context.observers]
            return original.feet_rule(sdf, distance, cosine, feet[indices[:, 0]])
        if self.config.additions is None:
            return sdf
        return A.finish_sdf(self.config, sdf, distance, cosine, frame.features, indices)

    def with_zero_decoder_known(self) -> Avatar:
        """This avatar, told whether its decoder's output layer is zero (read from the
        parameters on the host, so not under a transformation): on the body prior, the decoder's
        output is then exactly zero at every point (zero weights and bias times finite
        activations) and `sdf` computes the prior alone, the same values at half the cost.
        Only for evaluating: `sdf`'s gradient in the decoder's parameters is not the
        decoder's where it is skipped, so training builds its avatars without it."""
        decoder = self.params["params"]["decoder"]
        zero = (A.decoder_starts_at_zero(self.config) and not np.any(np.asarray(decoder["out"]))
                and not np.any(np.asarray(decoder["out_bias"])))
        return dataclasses.replace(self, zero_decoder=jnp.asarray(zero))

    def sdf_and_gradient(self, frame: Frame, points):
        """The SDF (P,) of a frame at world points (P,3) and its spatial gradient (P,3), what
        the IGR loss reads: the decoder's partials in each neighbour's distance and cosine
        (`decode_projected_with_partials`), pulled back through the query's geometry."""
        indices = frame_neighbours(frame, points, self.config.neighbours)
        (distance, cosine), geometry_pullback = jax.vjp(lambda p: frame_geometry(frame, p, indices), points)
        weights = decoder_weights(self.params["params"]["decoder"])
        projected = project_features(weights, frame.features)[indices]
        sdf, d_distance, d_cosine = decode_projected_with_partials(weights, projected, distance, cosine)
        if self.config.additions is not None:
            sdf, d_distance, d_cosine = A.finish_sdf_and_partials(self.config, sdf, d_distance, d_cosine, distance,
                                                                  cosine, frame.features, indices)
        (gradient,) = geometry_pullback((d_distance, d_cosine))
        return sdf, gradient

    def encode(self, frame: Frame, guess=None, guess_half_width: float = 0.0, evaluation: bool = False):
        """The frame's surface as signed heights (N,) along its own posed body's normals;
        guess (N,) and guess_half_width as for `encode_heights`; evaluation as for `sdf`. With
        the original's conventions, its re-encoding (`original.encode_heights`; no guess)."""
        sdf = functools.partial(self.sdf, frame, evaluation=evaluation)
        if self.config.official_conventions:
            return original.encode_heights(sdf, frame.vertices, frame.normals, self.config.h_min, self.config.h_max)
        return encode_heights(sdf, frame.vertices, frame.normals, self.config, guess, guess_half_width)

    def heights_of(self, sdf, pose):
        """Any surface sdf ((P,3) -> (P,)) as this avatar's signed heights (N,) along its body
        posed by pose (75,): how another model's prediction becomes this one's history."""
        posed, normals = posed_body(self.context, pose)
        return encode_heights(sdf, posed.vertices, normals, self.config)

    def step(self, heights, poses, reference=None, hold=True, warm_bracket: float = 0.0):
        """One autoregressive step: (the predicted Frame, the next history (T,N) or (T,*E)),
        which drops the oldest heights and appends the prediction re-encoded; reference and hold as for
        `frame`, a reference marking an evaluation (`sdf`'s evaluation). The latent methods
        append their predicted embedding instead; methods that read no history pass it on
        unchanged. warm_bracket > 0 (metres) re-encodes near the
        latest heights of the history first (`heights.bracket_near_guess`)."""
        if self.config.uses_latents:
            embedding = self.predict(heights, poses)
            return self.embedding_frame(embedding, poses, reference, hold), shift_history(heights, embedding)
        frame = self.frame(heights, poses, reference, hold)
        if not self.config.uses_heights:
            return frame, heights
        latest = self.encode(frame, heights[-1], warm_bracket, evaluation=reference is not None)
        return frame, shift_history(heights, latest)


def shift_history(heights, latest):
    """heights (T,N) without its oldest frame, latest (N,) appended."""
    return jnp.concatenate([heights[1:], latest[None]], axis=0)


class Rollout(NamedTuple):
    """K steps of one rollout: heights (K,N), each step's prediction re-encoded (for the latent
    methods each step's predicted embedding (K,*E); zeros for methods that read no history);
    frames, a Frame whose leaves lead with K (None when not kept); observed, what the
    `observe` callback returned per step, stacked (or None)."""

    heights: jax.Array
    frames: Frame | None
    observed: object


def rollout(avatar: Avatar, poses, history, *, hold_extremities: bool = False, observe=None,
            keep_frames: bool = True, checkpoint: bool = False, warm_bracket: float = 0.0) -> Rollout:
    """Autoregressive predictions of the K frames after a history: a `lax.scan` of
    `Avatar.step`. `jax.vmap` it over starts.

    poses (F-1+K,75): the F-1 poses before the first predicted frame (F = config.pose_frames),
    then the K predicted frames'; history (T,N) the heights of the T frames before the first
    predicted one (their embeddings (T,*E) for the latent methods). hold_extremities keeps
    head, hands and feet at the first predicted frame's features. observe(frame, r) ->
    pytree, called on every step's frame inside the scan (a training loss); checkpoint
    rematerialises each step in the backward pass, so differentiating the rollout (through
    each re-encoding's root find) keeps one step's memory. warm_bracket > 0 (metres) brackets
    each re-encoding near the step's latest history first
    (`EvaluationConfig.warm_bracket`, `TrainConfig.warm_bracket`).
    """
    frames = avatar.config.pose_frames
    steps = poses.shape[0] - frames + 1
    if steps < 1:
        raise ValueError(f"rollout poses must hold the {frames - 1} poses before the first predicted frame and at "
                         f"least one predicted frame: got {poses.shape[0]} poses")
    # Held extremities read the first step's observer features; without the hold nothing is carried.
    reference = None
    if hold_extremities:
        reference = jnp.zeros((avatar.context.observers.shape[0], avatar.config.feature_width), history.dtype)

    def step(carry, r):
        heights, reference = carry
        window = jax.lax.dynamic_slice_in_dim(poses, r, frames)
        frame, next_heights = avatar.step(heights, window, reference, hold=r > 0, warm_bracket=warm_bracket)
        if hold_extremities:
            # The first step holds nothing and becomes the reference of the later ones.
            reference = jnp.where(r == 0, avatar.held_part(frame), reference)
        latest = next_heights[-1] if avatar.config.autoregressive else jnp.zeros_like(next_heights[-1])
        outputs = (latest, frame if keep_frames else None, None if observe is None else observe(frame, r))
        return (next_heights, reference), outputs

    body = jax.checkpoint(step) if checkpoint else step
    _, (heights, kept, observed) = jax.lax.scan(body, (history, reference), jnp.arange(steps))
    return Rollout(heights, kept, observed)


def rollout_at(avatar: Avatar, poses, history, steps: tuple, *, hold_extremities: bool = False) -> Frame:
    """`rollout`'s frames at the 1-based steps `steps` only (a static increasing tuple), for a
    method that reads no history of its own (not `config.autoregressive`): each of its frames
    depends on its poses and, with hold_extremities, on the first step's features alone, so
    the steps between are never computed. poses and history as for `rollout`; a Frame whose
    leaves lead with len(steps)."""
    if avatar.config.autoregressive:
        raise ValueError(f"rollout_at: {avatar.config.method} reads its own predictions; roll it out with `rollout`")
    frames = avatar.config.pose_frames
    count = poses.shape[0] - frames + 1
    if not steps or list(steps) != sorted(set(steps)) or steps[0] < 1 or steps[-1] > count:
        raise ValueError(f"rollout_at: steps must be increasing, within 1..{count}, got {steps}")
    window = lambda step: jax.lax.dynamic_slice_in_dim(poses, step - 1, frames)  # noqa: E731
    reference, hold, first = None, False, None
    if hold_extremities:
        # The first step holds nothing and becomes the reference of the later ones, as in `rollout`.
        first = avatar.frame(history, window(1), None, False)
        reference, hold = avatar.held_part(first), True
    computed = [step for step in steps if first is None or step > 1]
    kept = None
    if computed:
        windows = jnp.stack([window(step) for step in computed])
        kept = jax.vmap(lambda w: avatar.frame(history, w, reference, hold))(windows)
    if first is not None and steps[0] == 1:
        leading = jax.tree_util.tree_map(lambda x: x[None], first)
        kept = leading if kept is None else jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), leading, kept)
    return kept
