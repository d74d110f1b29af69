"""The dynamics model: a history of signed heights and poses -> per-vertex features -> an SDF.

`AutoAvatar` is one flax module whose configuration selects the paper's method or one of its
non-autoregressive baselines, so all four share every line of code:

  ours        heights (2 compressed differences + the scaled latest) + L(p_{t+1}) + T L(dp)
  pose        L(p_{t+1}) only
  pose_dpose  L(p_{t+1}) + T L(dp), no heights
  pose_tcn    a temporal conv net over the last 16 localised poses -> 64 channels

Constant body data (skinning, UV tables, observers) travel as a `BodyContext` pytree argument,
never inside the parameters.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.body.model import BodyModel, lbs, vertex_normals
from autoavatar_jax.body.observers import extremity_mask, farthest_point_observers, joint_association
from autoavatar_jax.body.uv import UVLayout, UVRaster, from_uv, rasterize, to_uv
from autoavatar_jax.model import features as F
from autoavatar_jax.model.decoder import SDFDecoder, knn, neighbour_geometry
from autoavatar_jax.model.heights import crossed, signed_heights
from autoavatar_jax.model.unet import PoseCompressor, UNet

# The second height (m) at which the body prior's bias is measured: typical soft tissue and
# clothing offsets lie between it and 0, where the linear interpolation leaves 0.1 mm on average.
PRIOR_CALIBRATION_HEIGHT = 0.01
# The body prior's learned height residual spans +- this (m): soft tissue's few centimetres.
PRIOR_RESIDUAL_SCALE = 0.03
# The learned retention is 2 sigmoid(this x the UNet's channel): 1 (holding) at initialisation,
# with a slope there that lets a short run's Adam steps of ~1e-4 move it by tenths (tuned on
# the training split: 32 came out 0-6 % below 8 from step 4 on and level before it).
RETENTION_SLOPE = 32.0

METHODS = ("ours", "pose", "pose_dpose", "pose_tcn")
PAPER_NAMES = {"ours": "Ours", "pose": "Pose", "pose_dpose": "Pose+dPose", "pose_tcn": "PoseTCN"}


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """method; uv_resolution S (divisible by 16); history T; feature channels C; k neighbours;
    the decoder's hidden width; compressed pose channels; tcn_window poses for pose_tcn; the
    height range and the tolerance (m) and iteration cap of re-encoding predicted surfaces.

    body_prior adds a prior signed distance to the decoder's output, so the network starts from
    it and learns the residual: the posed body's own signed distance (the neighbours'
    tangent-plane distances, blended over prior_width metres plus prior_width_growth times the
    nearest one's distance) moved out along the normals by a per-vertex height offset: for
    'ours' the latest height of the history, so the untrained autoregressive model already
    holds the last surface, plus a learned residual of up to
    PRIOR_RESIDUAL_SCALE read from one more UNet output channel. The UNet's output convolution
    starts at zero (the paper's), the decoder's last layer too (the residual on the prior), so
    the untrained model is the prior exactly; through the offset, the UNet's gradient is first
    order from the first step. Blended tangent planes sit outside a convex surface, so the
    offsets are calibrated by the prior's own rest-pose heights (`BodyContext.prior_bias`):
    re-encoding the untrained prediction gives back the heights it was offset by. An addition
    to the paper that makes short CPU runs converge; off reproduces the paper's model exactly.

    derivative_scale multiplies the pose derivatives' motion parts (`features.derivative_features`):
    at 60 fps a frame's relative rotations are ~1e-3, tens of times smaller than the pose
    features, so a short run's weights cannot grow enough to read them; the frame rate makes
    them per-second rates of the pose features' size. Another addition (1, the paper's, is
    the default).

    learned_retention (with body_prior, for 'ours') multiplies the held latest height by a
    per-vertex retention in (0, 2) read from one more UNet output channel, 1 at
    initialisation: held offsets go stale over a rollout (the fit error and tissue of the frame
    they came from), and decaying them towards the pose-driven residual is one number per
    texel for the network, where cancelling them through the residual is a map it must learn.
    Another addition (off is the paper's, and the hold prior alone).

    prior_extremities (with body_prior) keeps head, hands and feet at the prior: the decoder's
    output, the learned height residual and the retention fade out with the extremity weight
    (`observers.extremity_mask`), blended over the neighbours as the prior's planes are, so
    there the untrained model's surface is kept (the body for the baselines, the held surface
    for 'ours'). A short run's decoder learns structure on fingers and toes finer than the
    quick preset's 128^3 evaluation grid resolves, which marching cubes turns into error
    (`docs/architecture.md`). Another addition (off is the paper's)."""

    method: str = "ours"
    uv_resolution: int = 256
    history: int = 3
    feature_channels: int = 64
    neighbours: int = 20
    decoder_hidden: int = 128
    compressed_channels: int = 32
    tcn_window: int = 16
    h_min: float = -0.02
    h_max: float = 0.08
    body_prior: bool = False
    # The prior's blend is over neighbours within about prior_width + prior_width_growth d_0 of
    # the nearest one, d_0 its distance. Across a finger, a wrist or an armpit a wide blend takes
    # in the far side's planes, facing the other way: decoding the true heights of
    # training-split frames gave 1.91 mm scan-to-prediction at 0.02 (5.0 on head, hands and
    # feet), 0.86 at 0.005 (1.5), and no better below it. Away from the body, planes a few
    # degrees apart are centimetres apart, and a fixed 5 mm blend turns between them steeply:
    # the Eikonal residual at uniform box points went from 0.032 to 0.32, it led the loss,
    # and trained rows came out behind their untrained starts. Growing by 0.1 d_0 it is 0.037,
    # at a floor of 0.88 mm.
    prior_width: float = 0.005
    prior_width_growth: float = 0.1
    derivative_scale: float = 1.0
    learned_retention: bool = False
    prior_extremities: bool = False
    # Re-encoding a prediction needs heights to a small fraction of a millimetre, not to
    # float32 resolution: a looser tolerance and capped iterations keep rollouts cheap.
    height_atol: float = 1e-5
    height_max_steps: int = 4

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; valid methods: {', '.join(METHODS)}")
        if self.uv_resolution % 16 or self.uv_resolution < 16:
            raise ValueError(
                "uv_resolution must be a positive multiple of 16 (the UNet halves it 4 times), "
                f"got {self.uv_resolution}"
            )
        if self.history < 2:
            raise ValueError(f"history must be at least 2 frames, got {self.history}")
        if not self.prior_width > 0 or not self.prior_width_growth >= 0:
            raise ValueError(f"prior_width must be > 0 and prior_width_growth >= 0, got {self.prior_width} "
                             f"and {self.prior_width_growth}")
        if self.learned_retention and not self.body_prior:
            raise ValueError("learned_retention scales the body prior's held heights: it needs body_prior=True")
        if self.prior_extremities and not self.body_prior:
            raise ValueError("prior_extremities keeps head, hands and feet at the body prior: it needs body_prior=True")

    @property
    def uses_heights(self) -> bool:
        return self.method == "ours"

    @property
    def reads_derivatives(self) -> bool:
        return self.method in ("ours", "pose_dpose")

    @property
    def retains(self) -> bool:
        """Whether the held latest heights are scaled by a learned retention."""
        return self.learned_retention and self.uses_heights

    @property
    def pose_frames(self) -> int:
        """How many consecutive poses one prediction reads: T+1, or the TCN's window."""
        return self.tcn_window if self.method == "pose_tcn" else self.history + 1

    @property
    def frame_channels(self) -> int:
        """Channels of the features `AutoAvatar.encode` returns: C, plus the prior's offsets,
        plus the weight of what is learned with prior_extremities."""
        return self.feature_channels + int(self.body_prior) + int(self.prior_extremities)

    @property
    def unet_channels(self) -> int:
        c = self.compressed_channels
        return {
            "ours": self.history + c * (self.history + 1),
            "pose": c,
            "pose_dpose": c * (self.history + 1),
            "pose_tcn": self.feature_channels,
        }[self.method]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BodyContext:
    """The body's constants: the model, its UV raster, observer indices (M,), the 1-ring
    association (J,J-1), the head/hands/feet mask (N,) and the body prior's height bias (2,N)
    (`prior_bias`; zeros without the prior)."""

    body: BodyModel
    raster: UVRaster
    observers: jax.Array
    association: jax.Array
    extremity: jax.Array
    prior_bias: jax.Array


def build_context(body: BodyModel, layout: UVLayout, config: ModelConfig, observers=None) -> BodyContext:
    """Rasterises the layout at the config's resolution, picks the observers and, with the
    body prior, measures its height bias."""
    if layout.num_vertices != body.num_vertices:
        raise ValueError(
            f"the UV layout covers {layout.num_vertices} vertices, the body model has {body.num_vertices}"
        )
    if observers is None:
        observers = farthest_point_observers(np.asarray(body.v_template))
    context = BodyContext(
        body=body,
        raster=rasterize(layout, config.uv_resolution),
        observers=jnp.asarray(observers, jnp.int32),
        association=jnp.asarray(joint_association(body.parents)),
        extremity=jnp.asarray(extremity_mask(np.asarray(body.lbs_weights))),
        prior_bias=jnp.zeros((2, body.num_vertices), jnp.float32),
    )
    if config.body_prior:
        context = dataclasses.replace(context, prior_bias=prior_bias(context, config))
    return context


def prior_bias(context: BodyContext, config: ModelConfig):
    """The uncalibrated body prior's height bias (2,N) along the rest-pose normals: where the
    blended tangent planes of the neighbours put the surface when offset by 0 and by
    PRIOR_CALIBRATION_HEIGHT, less that offset (outwards on convex parts, by millimetres);
    0 where no crossing is found. `AutoAvatar.encode` interpolates it linearly in the height."""
    return jnp.stack([_prior_offset_bias(context, 0.0, config),
                      _prior_offset_bias(context, PRIOR_CALIBRATION_HEIGHT, config)])


# Module-level, so that every context of one body and configuration shares one compilation.
@functools.partial(jax.jit, static_argnums=2)
def _prior_offset_bias(context: BodyContext, offset, config: ModelConfig):
    pose = jnp.zeros((75,), jnp.float32)
    exact = dataclasses.replace(config, height_max_steps=16, height_atol=1e-7)

    def decode(features, distance, cosine):
        return body_distance(distance, cosine, config.prior_width, config.prior_width_growth, features[..., 0])

    frame = posed_frame(context, pose, jnp.full((context.body.num_vertices, 1), offset, jnp.float32))
    sdf = functools.partial(frame_sdf, decode, frame, neighbours=config.neighbours)
    heights = encode_heights(sdf, frame.vertices, frame.normals, exact)
    return jnp.where(crossed(heights, config.h_min, config.h_max), heights - offset, 0.0)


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
    config: ModelConfig

    def setup(self):
        c = self.config
        if c.method == "pose_tcn":
            self.tcn = PoseTCN(c.feature_channels)
        else:
            self.pose_compressor = PoseCompressor(92, c.compressed_channels)
            if c.reads_derivatives:
                self.derivative_compressor = PoseCompressor(98, c.compressed_channels)
        self.unet = UNet(c.unet_channels, c.feature_channels + int(c.body_prior) + int(c.retains))
        self.decoder = SDFDecoder(hidden=c.decoder_hidden, feature_channels=c.feature_channels,
                                  zero_output=c.body_prior)

    def encode(self, context: BodyContext, heights, poses):
        """Per-vertex dynamic features Z (N,C) of the next frame; (N,C+1) with body_prior, the
        prior's height offsets as the last channel: the latest heights for 'ours' (zero for
        the baselines; times the learned retention with learned_retention) plus the UNet's
        learned residual, less the prior's bias; (N,C+2) with prior_extremities, the weight
        (1 off head, hands and feet, 0 on them) of what is learned last.

        heights (T,N) signed heights of the last T frames (ignored unless method 'ours');
        poses (config.pose_frames,75), the last one being the frame to predict.
        """
        c = self.config
        raster, weights, association = context.raster, context.body.lbs_weights, context.association
        if poses.shape[0] != c.pose_frames:
            raise ValueError(f"{c.method} reads {c.pose_frames} poses per prediction, got {poses.shape[0]}")
        if c.method == "pose_tcn":
            localized = F.pose_features(poses, weights, association)
            maps = to_uv(raster, self.tcn(jnp.moveaxis(localized, 0, 1)))
        else:
            maps = [self.pose_compressor(to_uv(raster, F.pose_features(poses[-1], weights, association)))]
            if c.reads_derivatives:
                derivatives = F.derivative_features(poses[:-1], poses[1:], weights, association,
                                                    c.derivative_scale)
                maps += list(self.derivative_compressor(to_uv(raster, derivatives)))
            if c.uses_heights:
                maps.insert(0, to_uv(raster, F.height_features(heights)))
            maps = jnp.concatenate(maps, axis=-1)
        features = from_uv(raster, self.unet(maps))
        if not c.body_prior:
            return features
        learned = 1.0 - context.extremity if c.prior_extremities else 1.0
        # A line without a crossing (at h_min, or inside throughout) is no evidence of the
        # surface, so the body it is.
        latest = jnp.where(crossed(heights[-1], c.h_min, c.h_max), heights[-1], 0.0) if c.uses_heights else 0.0
        if c.retains:
            retention = 2.0 * jax.nn.sigmoid(RETENTION_SLOPE * features[:, -2])
            latest = latest * (1.0 + learned * (retention - 1.0))
        height = latest + learned * PRIOR_RESIDUAL_SCALE * features[:, -1]
        at_zero, at_calibration = context.prior_bias
        offsets = height - (at_zero + (at_calibration - at_zero) * height / PRIOR_CALIBRATION_HEIGHT)
        extra = [offsets[:, None]] + ([learned[:, None]] if c.prior_extremities else [])
        return jnp.concatenate([features[:, :c.feature_channels]] + extra, axis=-1)

    def decode(self, neighbour_features, distance, cosine):
        """SDF (P,) from (P,k,C') neighbour features (the output of `encode` gathered) and (P,k)
        distances and cosines."""
        c = self.config
        sdf = self.decoder(neighbour_features, distance, cosine)
        if not c.body_prior:
            return sdf
        return with_body_prior(c, sdf, distance, cosine, neighbour_features[..., c.feature_channels:])

    def __call__(self, context: BodyContext, heights, poses, queries):
        """Initialisation entry: the SDF (P,) of the next frame at world queries (P,3)."""
        frame = posed_frame(context, poses[-1], self.encode(context, heights, poses))
        return frame_sdf(self.decode, frame, queries, self.config.neighbours)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Frame:
    """One frame as the decoder reads it, computed once and decoded at any number of points:
    the observers' features (M,C) (`AutoAvatar.encode` gathered at the observers), their
    positions (M,3) and unit normals (M,3) in the posed root frame, the pose's world joint
    frames (J,4,4), and the posed body's vertices (N,3) and unit normals (N,3) in the world,
    along which the frame's surface is re-encoded as heights. Any leading axes (steps, starts)
    are the caller's; `frame_sdf` reads one frame."""

    features: jax.Array
    observers: jax.Array
    observer_normals: jax.Array
    joint_frames: jax.Array
    vertices: jax.Array
    normals: jax.Array


def posed_body(context: BodyContext, pose):
    """The body posed by pose (75,): the `lbs` result and its unit vertex normals (N,3)."""
    posed = lbs(context.body, pose)
    return posed, vertex_normals(posed.vertices, context.body.faces)


def posed_frame(context: BodyContext, pose, features) -> Frame:
    """The Frame of per-vertex features (N,C) on the body posed by pose (75,)."""
    posed, normals = posed_body(context, pose)
    return Frame(
        features=features[context.observers],
        observers=F.to_root_frame(posed.vertices[context.observers], posed.joint_frames),
        observer_normals=F.rotate_to_root_frame(normals[context.observers], posed.joint_frames),
        joint_frames=posed.joint_frames,
        vertices=posed.vertices,
        normals=normals,
    )


def frame_neighbours(frame: Frame, points, neighbours: int):
    """Indices (P,k) of the k = neighbours nearest observers of world points (P,3), nearest
    first, found in the root frame."""
    return knn(F.to_root_frame(points, frame.joint_frames), frame.observers, neighbours)


def frame_geometry(frame: Frame, points, indices):
    """(distance, cosine) (P,k) of world points (P,3) to the observers `indices` (P,k) of a
    frame, in its root frame: the query's only way into the decoder."""
    local = F.to_root_frame(points, frame.joint_frames)
    return neighbour_geometry(local, frame.observers, frame.observer_normals, indices)


def frame_sdf(decode, frame: Frame, points, neighbours: int):
    """The SDF (P,) of a frame at world points (P,3): the k nearest observers of each point in
    the root frame, their features, distances and cosines, through
    decode(neighbour_features (P,k,C), distance (P,k), cosine (P,k)) -> (P,)."""
    indices = frame_neighbours(frame, points, neighbours)
    distance, cosine = frame_geometry(frame, points, indices)
    return decode(frame.features[indices], distance, cosine)


def encode_heights(sdf, vertices, normals, config: ModelConfig, guess=None, guess_half_width: float = 0.0):
    """The signed heights (N,) of the surface of sdf ((P,3) -> (P,)) along the lines
    vertices (N,3) + h normals (N,3), h in [h_min, h_max]: what the next autoregressive step
    reads (Sec. 3.2 of the paper). With guess (N,) and guess_half_width > 0 (metres) the
    root find brackets near the guess first (`heights.bracket_near_guess`)."""
    if guess_half_width <= 0.0:
        guess = None
    return signed_heights(sdf, vertices, normals, config.h_min, config.h_max,
                          max_steps=config.height_max_steps, atol=config.height_atol, rtol=0.0,
                          guess=guess, guess_half_width=guess_half_width)


def prior_weights(distance, width: float, growth: float):
    """The body prior's blend (P,k) of the neighbours at (P,k) distances, nearest first:
    softmax(-(d - d_0)^2 / w^2) with w = width + growth d_0 (metres)."""
    nearest = distance[..., :1]
    blend = width + growth * nearest
    return jax.nn.softmax(-((distance - nearest) ** 2) / blend**2, axis=-1)


def body_distance(distance, cosine, width: float, growth: float, offsets=0.0):
    """An approximate signed distance to the posed body from (P,k) neighbour distances and
    cosines: the neighbours' tangent-plane distances d c, blended by `prior_weights`; with
    offsets (P,k) (heights along the neighbours' normals) the distance to the body's surface
    moved out by them."""
    return jnp.sum(prior_weights(distance, width, growth) * (distance * cosine - offsets), axis=-1)


def with_body_prior(config: ModelConfig, decoded, distance, cosine, prior_features):
    """The SDF (P,) of a model with the body prior: the decoder's output decoded (P,) on the
    prior's `body_distance` at (P,k) distances and cosines, with prior_features (P,k,1) the
    neighbours' offsets, or (P,k,2) with prior_extremities: the offsets and the weights of
    what is learned, which scale decoded as the prior blends them."""
    weights = prior_weights(distance, config.prior_width, config.prior_width_growth)
    prior = jnp.sum(weights * (distance * cosine - prior_features[..., 0]), axis=-1)
    if config.prior_extremities:
        decoded = decoded * jnp.sum(weights * prior_features[..., 1], axis=-1)
    return decoded + prior


def freeze_extremities(features, reference, mask):
    """Holds head, hands and feet at a reference frame's features: features, reference (P,C)
    of the same P vertices or observers, mask (P,) in [0,1] (1 = frozen)."""
    return mask[:, None] * reference + (1.0 - mask[:, None]) * features
