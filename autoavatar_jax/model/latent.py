"""The paper's latent-code baselines (Sec. 4): autoregression over learned embeddings instead of
signed heights, the comparison behind its central claim.

    g_embed   a global embedding l_g (E,) per frame (E = 512 in the paper), repeated over the
              UV map; its predictor is an MLP with three 512-wide Softplus hidden layers
    l_embed   a local embedding l_l (S/4, S/4, 16) per frame (16 x 64 x 64 at UV 256),
              bilinearly upsampled to the UV map; its predictor is a second UNet

Stage A (auto-decoding, as DeepSDF) learns one embedding per training frame jointly with the
UNet and the decoder: the embedding's map and L(p_t) are the UNet's input in place of the
height maps and the pose-derivative maps. Stage B trains the predictor alone: from p_{t+1},
the pose derivatives of the window and the 3 previous frames' embeddings to l_{t+1}. At
evaluation each history frame's embedding is fitted to its scan (`fit_embeddings`), and the
rollout then predicts embeddings autoregressively, decoding each one.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from autoavatar_jax.model import features as F
from autoavatar_jax.model.unet import PoseCompressor, UNet

LATENT_METHODS = ("g_embed", "l_embed")
# The local embedding's grid is the UV map's divided by this (64 x 64 at UV 256).
LOCAL_DOWNSAMPLING = 4
# DeepSDF's initialisation of auto-decoded codes, and the weight of their |l|^2 in the loss.
EMBEDDING_INIT_STD = 0.01
EMBEDDING_REGULARISATION = 1e-4
PREDICTOR_HIDDEN = 512


def embedding_shape(method: str, uv_resolution: int, global_size: int, local_channels: int) -> tuple[int, ...]:
    """The shape of one frame's embedding: (E,) for g_embed, (S/4, S/4, c) for l_embed."""
    if method == "g_embed":
        return (global_size,)
    grid = uv_resolution // LOCAL_DOWNSAMPLING
    return (grid, grid, local_channels)


def embedding_map(embedding, resolution: int):
    """One frame's embedding as a UV map (S,S,c): a global one (E,) repeated at every texel, a
    local one (g,g,c) bilinearly upsampled (half-pixel centres, as F.interpolate's
    align_corners=False)."""
    if embedding.ndim == 1:
        return jnp.broadcast_to(embedding, (resolution, resolution, embedding.shape[0]))
    return jax.image.resize(embedding, (resolution, resolution, embedding.shape[-1]), "bilinear")


def pose_vector(poses):
    """poses (...,75) -> (...,92): the non-root joints' quaternions, what the global predictor
    reads of a pose (the root's placement does not change the shape in the root frame)."""
    return F.quaternions(poses)[..., 1:, :].reshape(poses.shape[:-1] + (-1,))


def derivative_vector(previous, current):
    """(...,75) x 2 -> (...,98): the non-root joints' relative quaternions and the root's
    derivative, the pose derivative the global predictor reads."""
    relative, root = F.pose_derivative(previous, current)
    return jnp.concatenate([relative[..., 1:, :].reshape(relative.shape[:-2] + (-1,)), root], axis=-1)


class GlobalPredictor(nn.Module):
    """l_{t+1} from p_{t+1}, the T pose derivatives and the T previous embeddings:
    history (T,E), poses (T+1,75) -> (E,). Three 512-wide Softplus hidden layers, a linear
    output."""

    size: int

    @nn.compact
    def __call__(self, history, poses):
        x = jnp.concatenate([pose_vector(poses[-1]), derivative_vector(poses[:-1], poses[1:]).reshape(-1),
                             history.reshape(-1)])
        for _ in range(3):
            x = nn.softplus(nn.Dense(PREDICTOR_HIDDEN)(x))
        return nn.Dense(self.size)(x)


class LocalPredictor(nn.Module):
    """l_{t+1} from the UV maps of L(p_{t+1}), the T L(pdot) and the T previous embeddings
    (upsampled): a UNet over their compressed stack, average-pooled back to the embedding's
    grid. pose_map (S,S,92), derivative_maps (T,S,S,98), history (T,g,g,c) -> (g,g,c)."""

    channels: int
    compressed: int = 32

    @nn.compact
    def __call__(self, pose_map, derivative_maps, history):
        s = pose_map.shape[0]
        upsampled = [embedding_map(h, s) for h in history]
        maps = [PoseCompressor(92, self.compressed, name="pose_compressor")(pose_map),
                *PoseCompressor(98, self.compressed, name="derivative_compressor")(derivative_maps), *upsampled]
        stacked = jnp.concatenate(maps, axis=-1)
        out = UNet(stacked.shape[-1], self.channels, name="unet")(stacked)
        grid = history.shape[1]
        return out.reshape(grid, s // grid, grid, s // grid, self.channels).mean(axis=(1, 3))
