"""Articulation-aware SDF decoding: a query point reads the features of its k nearest
observer vertices through rotation-invariant (distance, cosine) encodings, and a PointNet-like
MLP pools them with learned soft weights into one signed distance.

One implementation, with its parameters in a layout of its own (`init_decoder`): the query
enters through (distance, cosine) per neighbour, the features through the first layer's feature
rows, applied once per observer (`project_features`); `decode_projected_with_partials` adds the
partials in distance and cosine, written out, that the IGR loss's spatial gradient reads.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

NUM_FREQUENCIES = 4
GEOMETRY_CHANNELS = 2 + 4 * NUM_FREQUENCIES
SOFTPLUS_BETA = 100.0
# Under the squared norm of weight normalisation, as flax.linen.WeightNorm's default.
WEIGHT_NORM_EPSILON = 1e-12


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def softplus(x, beta: float = SOFTPLUS_BETA, threshold: float = 20.0):
    """PyTorch's Softplus(beta, threshold): log(1 + exp(beta x)) / beta, linear beyond the
    threshold. Its derivative is the logistic sigmoid(beta x) (1 beyond the threshold), written
    out: the IGR loss differentiates the decoder twice, and autodiff through `logaddexp` builds
    several times the elementwise work of the logistic's own derivative, s (1 - s)."""
    scaled = beta * x
    return jnp.where(scaled > threshold, x, jax.nn.softplus(jnp.minimum(scaled, threshold)) / beta)


@softplus.defjvp
def _softplus_jvp(beta, threshold, primals, tangents):
    (x,), (t,) = primals, tangents
    scaled = beta * x
    slope = jnp.where(scaled > threshold, 1.0, jax.nn.sigmoid(jnp.minimum(scaled, threshold)))
    return softplus(x, beta, threshold), slope * t


def fourier_encode(x):
    """x (...,C) -> (...,C + 2 C F): the raw values, then for each frequency 2^f, f < F = 4
    (no factor pi, as in the original implementation), the sines of all C values and then
    their cosines."""
    frequencies = 2.0 ** jnp.arange(NUM_FREQUENCIES, dtype=x.dtype)
    angles = frequencies[:, None] * x[..., None, :]
    encoded = jnp.stack([jnp.sin(angles), jnp.cos(angles)], axis=-2)
    return jnp.concatenate([x, encoded.reshape(x.shape[:-1] + (-1,))], axis=-1)


def neighbour_geometry(queries, observers, normals, indices, eps: float = 1e-6):
    """Rotation-invariant encoding of each query relative to its neighbours.

    queries (P,3), observers (M,3), normals (M,3), indices (P,k) -> distance (P,k) and cosine
    (P,k) between the vertex-to-query vector and the vertex normal; smooth in the query.
    """
    offset = queries[:, None, :] - observers[indices]
    distance = jnp.sqrt(jnp.sum(offset**2, axis=-1) + eps**2)
    cosine = jnp.sum(offset * normals[indices], axis=-1) / distance
    return distance, cosine


def init_decoder(key, feature_channels: int, hidden: int, zero_output: bool = False) -> dict:
    """Fresh decoder parameters for C = feature_channels features and width H = hidden: a dict
    with fixed keys (G = GEOMETRY_CHANNELS, the Fourier-encoded distance and cosine)

        first (G+C,H), first_scale (H,), first_bias (H,)    per neighbour, weight-normalised
        hidden (H,H), hidden_scale (H,), hidden_bias (H,)   per neighbour, weight-normalised
        pool (H,), pool_bias ()                             the pooling logit
        head (H,H), head_scale (H,), head_bias (H,)         per point, weight-normalised
        out (H,), out_bias ()                               the signed distance

    Kernels are lecun-normal and biases zero; a weight-normalised kernel's columns are stored
    at unit norm with unit scales, so the kernel applied at initialisation is the stored one
    (as flax's WeightNorm initialises). zero_output starts the output layer at zero: a residual
    on top of a prior then starts at exactly zero, so training starts from the prior."""
    first_key, hidden_key, pool_key, head_key, out_key = jax.random.split(key, 5)
    lecun = jax.nn.initializers.lecun_normal()

    def normalised(key, name: str, fan_in: int) -> dict:
        kernel = lecun(key, (fan_in, hidden), jnp.float32)
        kernel = kernel * jax.lax.rsqrt(jnp.sum(kernel * kernel, axis=0) + WEIGHT_NORM_EPSILON)
        return {name: kernel, f"{name}_scale": jnp.ones((hidden,)), f"{name}_bias": jnp.zeros((hidden,))}

    out = jnp.zeros((hidden,)) if zero_output else lecun(out_key, (hidden, 1), jnp.float32)[:, 0]
    return {
        **normalised(first_key, "first", GEOMETRY_CHANNELS + feature_channels),
        **normalised(hidden_key, "hidden", hidden),
        "pool": lecun(pool_key, (hidden, 1), jnp.float32)[:, 0], "pool_bias": jnp.zeros(()),
        **normalised(head_key, "head", hidden),
        "out": out, "out_bias": jnp.zeros(()),
    }


class DecoderWeights(NamedTuple):
    """The decoder's parameters as the matrices it applies, weight normalisation done: the
    first layer split into its geometry rows (G,H) and feature rows (C,H), the hidden layer
    (H,H), the pooling logit (H,) and the head (H,H) and output (H,) with their biases."""

    geometry: jax.Array
    features: jax.Array
    bias: jax.Array
    hidden: jax.Array
    hidden_bias: jax.Array
    pool: jax.Array
    pool_bias: jax.Array
    head: jax.Array
    head_bias: jax.Array
    out: jax.Array
    out_bias: jax.Array


def _weight_normalised(params: dict, name: str):
    kernel = params[name]
    return params[f"{name}_scale"] * kernel * jax.lax.rsqrt(jnp.sum(kernel * kernel, axis=0) + WEIGHT_NORM_EPSILON)


def decoder_weights(params: dict) -> DecoderWeights:
    """The `DecoderWeights` of decoder parameters laid out as `init_decoder`'s."""
    first = _weight_normalised(params, "first")
    return DecoderWeights(
        geometry=first[:GEOMETRY_CHANNELS], features=first[GEOMETRY_CHANNELS:], bias=params["first_bias"],
        hidden=_weight_normalised(params, "hidden"), hidden_bias=params["hidden_bias"],
        pool=params["pool"], pool_bias=params["pool_bias"],
        head=_weight_normalised(params, "head"), head_bias=params["head_bias"],
        out=params["out"], out_bias=params["out_bias"],
    )


def softplus_and_slope(x, beta: float = SOFTPLUS_BETA):
    """`softplus` (x) and its derivative sigmoid(beta x), from one exponential: with
    e = exp(-beta |x|), log(1 + exp(beta x)) / beta = max(x, 0) + log1p(e) / beta and the
    sigmoid is 1 / (1 + e) or e / (1 + e). Equal to `softplus` in float32 beyond its threshold
    too (there they differ by under 1e-10, and sigmoid(20) rounds to 1)."""
    e = jnp.exp(-beta * jnp.abs(x))
    reciprocal = 1.0 / (1.0 + e)
    return jnp.maximum(x, 0.0) + jnp.log1p(e) / beta, jnp.where(x >= 0.0, reciprocal, e * reciprocal)


def project_features(weights: DecoderWeights, features):
    """The first layer's feature half, applied once per observer rather than once per
    neighbour row: features (M,C'), of which the first C are read -> (M,H)."""
    return features[:, : weights.features.shape[0]] @ weights.features


def _per_neighbour(weights: DecoderWeights, projected, distance, cosine):
    """The two per-neighbour layers: (P,k,H) activations, the geometry's pullback and the
    two layers' Softplus slopes."""
    geometry = lambda cosine, distance: fourier_encode(jnp.stack([cosine, distance], axis=-1)) @ weights.geometry  # noqa: E731
    first, geometry_pullback = jax.vjp(geometry, cosine, distance)
    x1, slope1 = softplus_and_slope(first + projected + weights.bias)
    x2, slope2 = softplus_and_slope(x1 @ weights.hidden + weights.hidden_bias)
    return x2, (geometry_pullback, slope1, slope2)


def _pool_and_head(weights: DecoderWeights, x2):
    """(P,k,H) per-neighbour activations -> SDF (P,): the softmax pooling and the head."""
    pooling = jax.nn.softmax(x2 @ weights.pool + weights.pool_bias, axis=-1)
    pooled = jnp.einsum("...k,...kc->...c", pooling, x2)
    return softplus(pooled @ weights.head + weights.head_bias) @ weights.out + weights.out_bias


def decode_projected(weights: DecoderWeights, projected, distance, cosine):
    """The decoder from projected neighbour features (P,k,H) (`project_features` gathered)
    and (P,k) distances and cosines -> SDF (P,): Fourier features of (cosine, distance), two
    weight-normalised Softplus(beta=100) layers per neighbour, a softmax over the k neighbours
    of a linear pooling logit, the pooled average, a weight-normalised Softplus head and a
    linear output."""
    return _pool_and_head(weights, _per_neighbour(weights, projected, distance, cosine)[0])


def decode(params: dict, neighbour_features, distance, cosine):
    """The decoder (`init_decoder`'s parameters) at (P,k,C') neighbour features, of which the
    first C are read, and (P,k) distances and cosines -> SDF (P,)."""
    weights = decoder_weights(params)
    return decode_projected(weights, neighbour_features[..., : weights.features.shape[0]] @ weights.features,
                            distance, cosine)


def decode_projected_with_partials(weights: DecoderWeights, projected, distance, cosine):
    """`decode_projected` and its partial derivatives in each neighbour's distance and cosine:
    -> sdf (P,), d sdf / d distance (P,k), d sdf / d cosine (P,k).

    The query reaches the decoder through these two numbers per neighbour only, so this is all
    a query gradient needs. The backward pass through the per-neighbour layers, where the
    work is, is written out: it reuses the forward's sigmoids, skips the first layer's feature
    rows and leaves one plain graph for the parameter gradient of the IGR loss instead of
    reverse mode over reverse mode. The pooling and the head, per point, are left to autodiff."""
    x2, (geometry_pullback, slope1, slope2) = _per_neighbour(weights, projected, distance, cosine)
    sdf, head_pullback = jax.vjp(functools.partial(_pool_and_head, weights), x2)
    (d_x2,) = head_pullback(jnp.ones_like(sdf))
    d_first = slope1 * ((slope2 * d_x2) @ weights.hidden.T)
    d_cosine, d_distance = geometry_pullback(d_first)
    return sdf, d_distance, d_cosine
