"""Test-time embeddings for the latent baselines (Sec. 4 of the paper): at evaluation each
history frame's embedding is fitted to its scan with the IGR loss, "the best possible
history" for the autoregression to start from. Each frame starts from the frame before's
result (the first from the training frames' mean) and takes a fixed number of Adam steps with
the network held, all frames of all starts in one jitted program.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax

from autoavatar_jax.model.avatar import Avatar
from autoavatar_jax.model.latent import EMBEDDING_REGULARISATION
from autoavatar_jax.model.losses import LossWeights, igr_loss

# The perturbation of the fitting's near-surface points (m) and the box margin around a frame's
# points, as training draws them (`data.pipeline.PointCounts`).
PERTURBATION_SIGMA = 0.1
BOX_MARGIN = 0.1


def frame_points(key, pool, normals, counts: tuple[int, int, int]):
    """The fixed point sets one frame's fit reads, from its pool (P,3) and normals (P,3):
    surface points and normals (Ps,3), perturbed points (Pp,3) and uniform points (Pu,3) in
    the pool's box, counts = (Ps, Pp, Pu) with Ps + Pp <= P."""
    surface, perturbed, uniform = counts
    k_order, k_noise, k_uniform = jax.random.split(key, 3)
    order = jax.random.permutation(k_order, pool.shape[0])
    low, high = pool.min(axis=0) - BOX_MARGIN, pool.max(axis=0) + BOX_MARGIN
    near = pool[order[surface : surface + perturbed]] + PERTURBATION_SIGMA * jax.random.normal(k_noise, (perturbed, 3))
    box = low + jax.random.uniform(k_uniform, (uniform, 3)) * (high - low)
    return pool[order[:surface]], normals[order[:surface]], jnp.clip(near, low, high), box


def fitted_frame(avatar: Avatar, embedding, pose):
    """The Frame a fit decodes: embedding (*E) in pose (75,), the pose held over the window."""
    return avatar.embedding_frame(embedding, jnp.broadcast_to(pose, (avatar.config.pose_frames, pose.shape[-1])))


def embedding_loss(avatar: Avatar, embedding, pose, points, weights: LossWeights | None = None):
    """The IGR loss of the frame decoded from embedding (*E) in pose (75,) against points
    (`frame_points`' four arrays), plus the embeddings' regularisation, as auto-decoding
    trains them."""
    frame = fitted_frame(avatar, embedding, pose)
    total, _ = igr_loss(functools.partial(avatar.sdf_and_gradient, frame), *points, weights or LossWeights())
    return total + EMBEDDING_REGULARISATION * jnp.sum(embedding**2)


@functools.partial(jax.jit, static_argnames=("steps", "learning_rate"))
def fit_embeddings(avatar: Avatar, poses, points, start, steps: int, learning_rate: float):
    """The embeddings (T,*E) of T consecutive frames, fitted one after the other to their
    points (`frame_points`' arrays with a leading T) in their poses (T,75), the first from
    start (*E), each later one from the frame before's; and each frame's final loss (T,).
    steps Adam steps at learning_rate per frame, the network held."""
    optimizer = optax.adam(learning_rate)
    value_and_grad = jax.value_and_grad(functools.partial(embedding_loss, avatar))

    def fit(embedding, frame):
        pose, frame_points = frame

        def step(_, carry):
            embedding, state = carry
            _, gradient = value_and_grad(embedding, pose, frame_points)
            updates, state = optimizer.update(gradient, state, embedding)
            return optax.apply_updates(embedding, updates), state

        embedding, _ = jax.lax.fori_loop(0, steps, step, (embedding, optimizer.init(embedding)))
        return embedding, (embedding, embedding_loss(avatar, embedding, pose, frame_points))

    _, (embeddings, losses) = jax.lax.scan(fit, start, (poses, points))
    return embeddings, losses


def training_mean(avatar: Avatar):
    """The mean (*E) of the training frames' embeddings: where a fit starts, and what a
    collapsed rollout predicts."""
    return jnp.mean(avatar.params["embeddings"], axis=0)
