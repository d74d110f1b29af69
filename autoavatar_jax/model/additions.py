"""The additions to the paper, in one place: `ModelConfig.additions` (None is the paper's model
exactly) and all of their code. They make short CPU runs converge (`docs/architecture.md`,
numbers in `docs/experiments.md`).

The paper's path calls this module through one seam, and only when `config.additions` is set:

    AutoAvatar.setup      `unet_extra_channels` and `decoder_starts_at_zero`
    AutoAvatar.features   `derivative_scale`, then `finish_features` on the paper's features
    Avatar.sdf            `finish_sdf` on the decoder's output
                          (`finish_sdf_and_partials` in Avatar.sdf_and_gradient)
    build_context         `calibrate`, the body prior's height bias
"""

from __future__ import annotations

import dataclasses
import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from autoavatar_jax.model.frame import BodyContext, encode_heights, frame_sdf, posed_frame
from autoavatar_jax.model.heights import crossed

if TYPE_CHECKING:
    from autoavatar_jax.model.autoavatar import ModelConfig

# The second height (m) at which the body prior's bias is measured: typical soft tissue and
# clothing offsets lie between it and 0, where the bias is close to linear (docs/experiments.md).
PRIOR_CALIBRATION_HEIGHT = 0.01
# The body prior's learned height residual spans +- this (m): soft tissue's few centimetres.
PRIOR_RESIDUAL_SCALE = 0.03
# The learned retention is 2 sigmoid(this x the UNet's channel): 1 (holding) at initialisation,
# with a slope there that lets a short run's small Adam steps move it by tenths (tuned on the
# training split, docs/experiments.md).
RETENTION_SLOPE = 32.0


@dataclasses.dataclass(frozen=True)
class Additions:
    """The additions to the paper that a model turns on (`ModelConfig.additions`).

    body_prior adds a prior signed distance to the decoder's output, so the network starts from
    it and learns the residual: the posed body's own signed distance (the neighbours'
    tangent-plane distances, blended over prior_width metres plus prior_width_growth times the
    nearest one's distance) moved out along the normals by a per-vertex height offset: for
    'ours' the latest height of the history, so the untrained autoregressive model already
    holds the last surface, plus a learned residual of up to PRIOR_RESIDUAL_SCALE read from one
    more UNet output channel. The UNet's output convolution starts at zero (the paper's), the
    decoder's output layer too (the residual on the prior), so the untrained model is the
    prior exactly; through the offset, the UNet's gradient is first order from the first step.
    Blended tangent planes sit outside a convex surface, so the offsets are calibrated by the
    prior's own rest-pose heights (`prior_bias`): re-encoding the untrained prediction gives
    back the heights it was offset by.

    prior_width and prior_width_growth: the prior's blend is over neighbours within about
    prior_width + prior_width_growth d_0 of the nearest one, d_0 its distance. A wide blend
    takes in the far side's planes across a finger, a wrist or an armpit; a fixed narrow one
    turns steeply between planes far from the body, which the Eikonal term then fights; the
    growth with d_0 does neither (docs/experiments.md).

    derivative_scale multiplies the pose derivatives' motion parts (`features.derivative_features`):
    at 60 fps a frame's relative rotations are tens of times smaller than the pose features, so
    a short run's weights cannot grow enough to read them; the frame rate makes them
    per-second rates of the pose features' size. 1 is the paper's.

    learned_retention (with body_prior, for 'ours') multiplies the held latest height by a
    per-vertex retention in (0, 2) read from one more UNet output channel, 1 at
    initialisation: held offsets go stale over a rollout, and decaying them towards the
    pose-driven residual is one number per texel for the network, where cancelling them
    through the residual is a map it must learn.

    prior_extremities (with body_prior) keeps head, hands and feet at the prior: the decoder's
    output, the learned height residual and the retention fade out with the extremity weight
    (`observers.extremity_mask`), blended over the neighbours as the prior's planes are, so
    there the untrained model's surface is kept (the body for the baselines, the held surface
    for 'ours'). A short run learns structure on fingers and toes finer than a coarse
    evaluation grid resolves, which marching cubes turns into error."""

    body_prior: bool = True
    prior_width: float = 0.005
    prior_width_growth: float = 0.1
    derivative_scale: float = 1.0
    learned_retention: bool = False
    prior_extremities: bool = False

    def __post_init__(self):
        if not self.prior_width > 0 or not self.prior_width_growth >= 0:
            raise ValueError(f"model.additions: prior_width must be > 0 and prior_width_growth >= 0, got "
                             f"{self.prior_width} and {self.prior_width_growth}")
        if not self.derivative_scale > 0:
            raise ValueError(f"model.additions.derivative_scale must be > 0, got {self.derivative_scale}")
        if self.learned_retention and not self.body_prior:
            raise ValueError("model.additions: learned_retention scales the body prior's held heights: "
                             "it needs body_prior=True")
        if self.prior_extremities and not self.body_prior:
            raise ValueError("model.additions: prior_extremities keeps head, hands and feet at the body prior: "
                             "it needs body_prior=True")


# What an old run record's flat `model` fields were: the fields of `Additions`, which now nest.
FLAT_FIELDS = tuple(field.name for field in dataclasses.fields(Additions))


def from_flat_fields(model: dict) -> dict:
    """An old `model` record (flat addition fields beside the paper's) as today's: the addition
    fields moved into `additions`, None when they were the paper's (no body prior, dPose x1)."""
    if not any(name in model for name in FLAT_FIELDS):
        return model
    flat = {name: model[name] for name in FLAT_FIELDS if name in model}
    rest = {name: value for name, value in model.items() if name not in FLAT_FIELDS}
    paper = not flat.get("body_prior", False) and flat.get("derivative_scale", 1.0) == 1.0
    return {**rest, "additions": None if paper else {"body_prior": False, **flat}}


def with_body_prior(config: ModelConfig) -> ModelConfig:
    """config with the body prior on (the other additions as they are; the defaults when it
    had none): the model an untrained row evaluates."""
    additions = config.additions if config.additions is not None else Additions()
    return dataclasses.replace(config, additions=dataclasses.replace(additions, body_prior=True))


def _on(config: ModelConfig, name: str) -> bool:
    return config.additions is not None and bool(getattr(config.additions, name))


def retains(config: ModelConfig) -> bool:
    """Whether the held latest heights are scaled by a learned retention ('ours' only)."""
    return _on(config, "learned_retention") and config.uses_heights


def unet_extra_channels(config: ModelConfig) -> int:
    """The UNet's output channels beyond the paper's C: the prior's height residual and the
    retention."""
    return int(_on(config, "body_prior")) + int(retains(config))


def feature_extra_channels(config: ModelConfig) -> int:
    """The channels `finish_features` appends to the paper's C: the prior's height offsets and
    the weight of what is learned (prior_extremities)."""
    return int(_on(config, "body_prior")) + int(_on(config, "prior_extremities"))


def decoder_starts_at_zero(config: ModelConfig) -> bool:
    """With the body prior the decoder is a residual on it, so its output layer starts at zero."""
    return _on(config, "body_prior")


def derivative_scale(config: ModelConfig) -> float:
    """What `features.derivative_features` multiplies the pose derivatives' motion parts by."""
    return 1.0 if config.additions is None else config.additions.derivative_scale


def finish_features(config: ModelConfig, context: BodyContext, unet_features, heights):
    """The per-vertex features (N, C + `feature_extra_channels`) from the UNet's output
    (N, C + `unet_extra_channels`) and the heights (T,N): the paper's C channels, then with
    the body prior its height offsets, the latest heights for 'ours' (zero for the baselines;
    times the learned retention with learned_retention) plus the UNet's learned residual, less
    the prior's bias; with prior_extremities last the weight (1 off head, hands and feet, 0 on
    them) of what is learned."""
    if not _on(config, "body_prior"):
        return unet_features
    extremities = _on(config, "prior_extremities")
    learned = 1.0 - context.extremity if extremities else 1.0
    # A line without a crossing (at h_min, or inside throughout) is no evidence of the surface,
    # so the body it is.
    latest = (jnp.where(crossed(heights[-1], config.h_min, config.h_max), heights[-1], 0.0)
              if config.uses_heights else 0.0)
    if retains(config):
        retention = 2.0 * jax.nn.sigmoid(RETENTION_SLOPE * unet_features[:, -2])
        latest = latest * (1.0 + learned * (retention - 1.0))
    height = latest + learned * PRIOR_RESIDUAL_SCALE * unet_features[:, -1]
    at_zero, at_calibration = context.prior_bias
    offsets = height - (at_zero + (at_calibration - at_zero) * height / PRIOR_CALIBRATION_HEIGHT)
    extra = [offsets[:, None]] + ([learned[:, None]] if extremities else [])
    return jnp.concatenate([unet_features[:, : config.feature_channels]] + extra, axis=-1)


def prior_weights(distance, width: float, growth: float):
    """The body prior's blend (P,k) of the neighbours at (P,k) distances, nearest first:
    softmax(-(d - d_0)^2 / w^2) with w = width + growth d_0 (metres)."""
    nearest = distance[..., :1]
    blend = width + growth * nearest
    return jax.nn.softmax(-((distance - nearest) ** 2) / blend**2, axis=-1)


def body_distance(distance, cosine, width: float, growth: float, offsets=0.0):
    """An approximate signed distance (P,) to the posed body from (P,k) neighbour distances and
    cosines: the neighbours' tangent-plane distances d c, blended by `prior_weights`; with
    offsets (P,k) (heights along the neighbours' normals) the distance to the body's surface
    moved out by them."""
    return jnp.sum(prior_weights(distance, width, growth) * (distance * cosine - offsets), axis=-1)


def finish_sdf(config: ModelConfig, decoded, distance, cosine, observer_features, indices):
    """The model's SDF (P,) from the decoder's output decoded (P,), the (P,k) neighbour
    distances and cosines, the frame's observer features (M,C') and the neighbours' indices
    (P,k) into them: with the body prior, decoded on the prior's `body_distance`, offset by the
    neighbours' heights (channel C); with prior_extremities decoded faded by the neighbours'
    weights of what is learned (channel C+1), blended as the prior blends its planes."""
    if not _on(config, "body_prior"):
        return decoded
    additions, prior_features = config.additions, observer_features[:, config.feature_channels:][indices]
    weights = prior_weights(distance, additions.prior_width, additions.prior_width_growth)
    prior = jnp.sum(weights * (distance * cosine - prior_features[..., 0]), axis=-1)
    if additions.prior_extremities:
        decoded = decoded * jnp.sum(weights * prior_features[..., 1], axis=-1)
    return decoded + prior


def finish_sdf_and_partials(config: ModelConfig, decoded, d_distance, d_cosine, distance, cosine,
                            observer_features, indices):
    """`finish_sdf` and its partials in the (P,k) distances and cosines, from the decoder's
    output decoded (P,) and its partials d_distance, d_cosine (P,k): (sdf (P,), (P,k), (P,k))."""
    if not _on(config, "body_prior"):
        return decoded, d_distance, d_cosine
    combined = functools.partial(finish_sdf, config, observer_features=observer_features, indices=indices)
    sdf, pullback = jax.vjp(combined, decoded, distance, cosine)
    d_decoded, prior_distance, prior_cosine = pullback(jnp.ones_like(sdf))
    return sdf, d_decoded[:, None] * d_distance + prior_distance, d_decoded[:, None] * d_cosine + prior_cosine


def calibrate(context: BodyContext, config: ModelConfig) -> BodyContext:
    """context with the body prior's height bias measured (`prior_bias`); as it is without
    the prior."""
    if not _on(config, "body_prior"):
        return context
    return dataclasses.replace(context, prior_bias=prior_bias(context, config))


def prior_bias(context: BodyContext, config: ModelConfig):
    """The uncalibrated body prior's height bias (2,N) along the rest-pose normals: where the
    blended tangent planes of the neighbours put the surface when offset by 0 and by
    PRIOR_CALIBRATION_HEIGHT, less that offset (outwards on convex parts, by millimetres);
    0 where no crossing is found. `finish_features` interpolates it linearly in the height."""
    return jnp.stack([_prior_offset_bias(context, 0.0, config),
                      _prior_offset_bias(context, PRIOR_CALIBRATION_HEIGHT, config)])


# Module-level, so that every context of one body and configuration shares one compilation.
@functools.partial(jax.jit, static_argnums=2)
def _prior_offset_bias(context: BodyContext, offset, config: ModelConfig):
    pose = jnp.zeros((75,), jnp.float32)
    exact = dataclasses.replace(config, height_max_steps=16, height_atol=1e-7)
    additions = config.additions

    def decode(features, distance, cosine):
        return body_distance(distance, cosine, additions.prior_width, additions.prior_width_growth, features[..., 0])

    frame = posed_frame(context, pose, jnp.full((context.body.num_vertices, 1), offset, jnp.float32))
    sdf = functools.partial(frame_sdf, decode, frame, neighbours=config.neighbours)
    heights = encode_heights(sdf, frame.vertices, frame.normals, exact)
    return jnp.where(crossed(heights, config.h_min, config.h_max), heights - offset, 0.0)


def addition_labels(config: ModelConfig) -> tuple[str, ...]:
    """The short labels of the additions that are on for this model, as the tables list them:
    the body prior (the last surface held for 'ours', the body for the baselines), head, hands
    and feet kept at it, its learned retention of the held surface, and the pose derivatives'
    scale where the method reads them; () for the paper's model."""
    if config.additions is None:
        return ()
    additions, labels = config.additions, []
    if additions.body_prior:
        labels.append(f"{'hold' if config.method == 'ours' else 'body'} prior")
    if additions.prior_extremities:
        labels.append("prior on head/hands/feet")
    if retains(config):
        labels.append("learned retention")
    if additions.derivative_scale != 1.0 and config.reads_derivatives:
        labels.append(f"dPose x{additions.derivative_scale:g}")
    return tuple(labels)
