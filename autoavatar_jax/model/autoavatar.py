"""The dynamics model: a history of signed heights and poses -> per-vertex features -> an SDF.

`AutoAvatar` is one flax module whose configuration selects the paper's method or one of its
non-autoregressive baselines, so all four share every line of code:

  ours        heights (2 compressed differences + the scaled latest) + L(p_{t+1}) + T L(dp)
  pose        L(p_{t+1}) only
  pose_dpose  L(p_{t+1}) + T L(dp), no heights
  pose_tcn    a temporal conv net over the last 16 localised poses -> 64 channels
  g_embed     a per-frame global embedding (repeated over the UV map) + L(p_{t+1}), the
              embedding predicted from the 3 previous ones by an MLP (`model.latent`)
  l_embed     the same with a local embedding (S/4, S/4, 16), predicted by a second UNet

The additions to the paper (`ModelConfig.additions`) live in `model.additions`, called through
one seam; with none the model is the paper's. Constant body data (skinning, UV tables,
observers) travel as a `BodyContext` pytree argument, never inside the parameters; the body
side of decoding (`Frame`, the k-NN geometry, re-encoding) is `model.frame`'s.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.body.model import BodyModel
from autoavatar_jax.body.observers import extremity_mask, farthest_point_observers, joint_association
from autoavatar_jax.body.uv import UVLayout, from_uv, rasterize, to_uv
from autoavatar_jax.model import additions as A
from autoavatar_jax.model import features as F
from autoavatar_jax.model import latent, original
from autoavatar_jax.model.additions import Additions
from autoavatar_jax.model.decoder import init_decoder
from autoavatar_jax.model.frame import (
    BodyContext,
    Frame,
    encode_heights,
    frame_geometry,
    frame_neighbours,
    frame_sdf,
    freeze_extremities,
    posed_body,
    posed_frame,
)
from autoavatar_jax.model.unet import PoseCompressor, UNet

# The body side of decoding, used by every caller of the model, is importable from here too.
__all__ = ["METHODS", "PAPER_NAMES", "Additions", "AutoAvatar", "BodyContext", "Frame", "ModelConfig", "PoseTCN",
           "build_context", "encode_heights", "frame_geometry", "frame_neighbours", "frame_sdf",
           "freeze_extremities", "posed_body", "posed_frame"]

METHODS = ("ours", "pose", "pose_dpose", "pose_tcn", *latent.LATENT_METHODS)
PAPER_NAMES = {"ours": "Ours", "pose": "Pose", "pose_dpose": "Pose+dPose", "pose_tcn": "PoseTCN",
               "g_embed": "G-embed", "l_embed": "L-embed"}


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The paper's model: method; uv_resolution S (divisible by 16); history T; feature
    channels C; k neighbours; the decoder's hidden width; compressed pose channels; tcn_window
    poses for pose_tcn; the embedding sizes of g_embed (E) and l_embed (channels, on a grid
    of S/4); the height range and the tolerance (m) and iteration cap of re-encoding predicted
    surfaces. additions: the additions to the paper that are on
    (`model.additions.Additions`, also accepted as a dict of its fields); None is the paper's
    model exactly. official_conventions: the original implementation's UV raster, sampling,
    quaternion, hold, feet rule and re-encoding (`model.original`), for the authors'
    checkpoint; off, this project's."""

    method: str = "ours"
    uv_resolution: int = 256
    history: int = 3
    feature_channels: int = 64
    neighbours: int = 20
    decoder_hidden: int = 128
    compressed_channels: int = 32
    tcn_window: int = 16
    global_embedding: int = 512
    local_embedding: int = 16
    h_min: float = -0.02
    h_max: float = 0.08
    # Re-encoding a prediction needs heights to a small fraction of a millimetre, not to
    # float32 resolution: a looser tolerance and capped iterations keep rollouts cheap.
    height_atol: float = 1e-5
    height_max_steps: int = 4
    additions: Additions | None = None
    official_conventions: bool = False

    def __post_init__(self):
        if isinstance(self.additions, dict):
            object.__setattr__(self, "additions", Additions(**self.additions))
        if self.additions is not None and not isinstance(self.additions, Additions):
            raise ValueError(f"model.additions must be None, an Additions or a dict of its fields, "
                             f"got {self.additions!r}")
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; valid methods: {', '.join(METHODS)}")
        if self.uv_resolution % 16 or self.uv_resolution < 16:
            raise ValueError(
                "uv_resolution must be a positive multiple of 16 (the UNet halves it 4 times), "
                f"got {self.uv_resolution}"
            )
        if self.history < 2:
            raise ValueError(f"history must be at least 2 frames, got {self.history}")
        if self.official_conventions and self.additions is not None:
            raise ValueError("model.official_conventions reproduce the original's paper model: set "
                             "model.additions=none with them")

    @property
    def uses_heights(self) -> bool:
        return self.method == "ours"

    @property
    def uses_latents(self) -> bool:
        """Whether the method carries learned embeddings from frame to frame (g_embed, l_embed)."""
        return self.method in latent.LATENT_METHODS

    @property
    def autoregressive(self) -> bool:
        """Whether each prediction reads the method's own earlier predictions."""
        return self.uses_heights or self.uses_latents

    @property
    def embedding_shape(self) -> tuple[int, ...]:
        """One frame's embedding for the latent methods: (E,) or (S/4, S/4, c)."""
        return latent.embedding_shape(self.method, self.uv_resolution, self.global_embedding, self.local_embedding)

    def history_shape(self, num_vertices: int) -> tuple[int, ...]:
        """What a prediction reads of the past: T heights (T,N), or T embeddings (T,*E)."""
        return (self.history, *self.embedding_shape) if self.uses_latents else (self.history, num_vertices)

    @property
    def reads_derivatives(self) -> bool:
        return self.method in ("ours", "pose_dpose")

    @property
    def pose_frames(self) -> int:
        """How many consecutive poses one prediction reads: T+1, or the TCN's window."""
        return self.tcn_window if self.method == "pose_tcn" else self.history + 1

    @property
    def unet_input_channels(self) -> int:
        """Channels of the UV maps the UNet reads (the TCN's C for pose_tcn)."""
        c = self.compressed_channels
        return {
            "ours": self.history + c * (self.history + 1),
            "pose": c,
            "pose_dpose": c * (self.history + 1),
            "pose_tcn": self.feature_channels,
            "g_embed": self.global_embedding + c,
            "l_embed": self.local_embedding + c,
        }[self.method]

    @property
    def unet_output_channels(self) -> int:
        """Channels the UNet writes: the paper's C, plus the additions' (`additions.unet_extra_channels`)."""
        return self.feature_channels + A.unet_extra_channels(self)

    @property
    def feature_width(self) -> int:
        """Channels of the per-vertex features `AutoAvatar.features` returns (and a `Frame`
        holds): the paper's C, plus the additions' (`additions.feature_extra_channels`)."""
        return self.feature_channels + A.feature_extra_channels(self)


def build_context(body: BodyModel, layout: UVLayout, config: ModelConfig, observers=None) -> BodyContext:
    """Rasterises the layout at the config's resolution and picks the observers (M,) (farthest
    points of the template unless given); the additions measure what they need of the body."""
    if layout.num_vertices != body.num_vertices:
        raise ValueError(
            f"the UV layout covers {layout.num_vertices} vertices, the body model has {body.num_vertices}"
        )
    if observers is None:
        observers = farthest_point_observers(np.asarray(body.v_template))
    raster = (original.raster if config.official_conventions else rasterize)(layout, config.uv_resolution)
    context = BodyContext(
        body=body,
        raster=raster,
        observers=jnp.asarray(observers, jnp.int32),
        association=jnp.asarray(joint_association(body.parents)),
        extremity=jnp.asarray(extremity_mask(np.asarray(body.lbs_weights))),
        prior_bias=jnp.zeros((2, body.num_vertices), jnp.float32),
    )
    if config.additions is None:
        return context
    return A.calibrate(context, config)


class PoseTCN(nn.Module):
    """A causal temporal conv net over per-vertex localised poses: (N,16,92) -> (N,C).
    Kernel-2 convolutions dilated 1, 2, 4, 8 shrink 16 frames to exactly one."""

    channels: int = 64

    @nn.compact
    def __call__(self, x):
        for dilation in (1, 2, 4, 8):
            x = nn.Conv(self.channels, (2,), kernel_dilation=(dilation,), padding="VALID")(x)
            x = nn.leaky_relu(x, 0.2)
        return nn.Dense(self.channels)(x[:, -1])


class AutoAvatar(nn.Module):
    """The network: pose compressors (or the TCN), the UV UNet and the decoder's parameters
    (`decoder.init_decoder`'s layout, under 'decoder'). `features` is the part that runs once
    per frame; the decoder runs per query point in `Avatar.sdf`."""

    config: ModelConfig

    def setup(self):
        c = self.config
        if c.method == "pose_tcn":
            self.tcn = PoseTCN(c.feature_channels)
        else:
            self.pose_compressor = PoseCompressor(92, c.compressed_channels)
            if c.reads_derivatives:
                self.derivative_compressor = PoseCompressor(98, c.compressed_channels)
        self.unet = UNet(c.unet_input_channels, c.unet_output_channels)
        self.decoder = self.param("decoder", init_decoder, c.feature_channels, c.decoder_hidden,
                                  A.decoder_starts_at_zero(c))
        if c.method == "g_embed":
            self.predictor = latent.GlobalPredictor(c.global_embedding)
        elif c.method == "l_embed":
            self.predictor = latent.LocalPredictor(c.local_embedding, c.compressed_channels)

    def uv_features(self, context: BodyContext, heights, poses):
        """The UNet's dynamic feature map (S,S,config.unet_output_channels) of the next frame
        (Sec. 3.3 of the paper): the localised pose L(p_{t+1}), for 'ours' and pose_dpose the
        localised pose derivatives L(p_k p_{k-1}^-1) of the window, each compressed by a 1x1
        conv net, for 'ours' the height features of the history, stacked as UV maps -> the UNet.

        heights (T,N) signed heights of the last T frames (ignored unless method 'ours'); for
        the latent methods, the predicted frame's own embedding (*config.embedding_shape)
        and L(p_{t+1}) instead; poses (config.pose_frames,75), the last one being the frame to
        predict.
        """
        c = self.config
        raster, weights, association = context.raster, context.body.lbs_weights, context.association
        if poses.shape[0] != c.pose_frames:
            raise ValueError(f"{c.method} reads {c.pose_frames} poses per prediction, got {poses.shape[0]}")
        quaternions = original.quaternions if c.official_conventions else F.quaternions
        if c.method == "pose_tcn":
            localized = F.localize(quaternions(poses), weights, association)
            return self.unet(to_uv(raster, self.tcn(jnp.moveaxis(localized, 0, 1))))
        maps = [self.pose_compressor(to_uv(raster, F.localize(quaternions(poses[-1]), weights, association)))]
        if c.uses_latents:
            maps.insert(0, latent.embedding_map(heights, c.uv_resolution))
        if c.reads_derivatives:
            derivatives = F.derivative_features(poses[:-1], poses[1:], weights, association, A.derivative_scale(c))
            maps += list(self.derivative_compressor(to_uv(raster, derivatives)))
        if c.uses_heights:
            maps.insert(0, to_uv(raster, F.height_features(heights)))
        return self.unet(jnp.concatenate(maps, axis=-1))

    def features(self, context: BodyContext, heights, poses):
        """Per-vertex dynamic features Z (N, config.feature_width) of the next frame: the
        `uv_features` map read at the vertices. The additions, when on, finish them
        (`additions.finish_features`). heights (T,N), poses (config.pose_frames,75)."""
        c = self.config
        features = from_uv(context.raster, self.uv_features(context, heights, poses))
        if c.additions is None:
            return features
        return A.finish_features(c, context, features, heights)

    def predict(self, context: BodyContext, history, poses):
        """The latent methods' next embedding (*config.embedding_shape) from the T previous
        ones, history (T,*E), and poses (T+1,75) (Sec. 4 of the paper, G-embed and L-embed)."""
        if self.config.method == "g_embed":
            return self.predictor(history, poses)
        weights, association = context.body.lbs_weights, context.association
        pose_map = to_uv(context.raster, F.pose_features(poses[-1], weights, association))
        derivative_maps = to_uv(context.raster, F.derivative_features(poses[:-1], poses[1:], weights, association))
        return self.predictor(pose_map, derivative_maps, history)

    def __call__(self, context: BodyContext, heights, poses):
        """Initialisation entry (`features`, after `predict` for the latent methods): every
        parameter, the decoder's included, is made."""
        if self.config.uses_latents:
            heights = self.predict(context, heights, poses)
        return self.features(context, heights, poses)
