"""Articulation-aware SDF decoding: a query point reads the features of its k nearest
observer vertices through rotation-invariant (distance, cosine) encodings, and a PointNet-like
MLP pools them with learned soft weights into one signed distance.
"""

from __future__ import annotations

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

NUM_FREQUENCIES = 4
KNN_CHUNK = 4096


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def softplus(x, beta: float = 100.0, threshold: float = 20.0):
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


def knn(queries, observers, k: int):
    """Exact k nearest observers of each query. queries (P,3), observers (M,3) ->
    indices (P,k) int32, nearest first. Evaluated in equal chunks of at most KNN_CHUNK queries
    so that the (chunk, M) distance matrix, not (P, M), bounds the memory.

    A full `top_k` over all M observers costs ten times the distance matrix on XLA:CPU, so the
    observers are cut into about sqrt(M k) blocks and the k nearest are taken from the k blocks
    with the nearest block minima. This is exact: the k-th smallest block minimum tau is the
    distance of an observer, so at least k observers of those blocks lie within tau, and every
    observer of any other block lies at tau or beyond, its block's minimum being at least tau.
    """
    p, m = queries.shape[0], observers.shape[0]
    if m < k:
        raise ValueError(f"knn needs at least k = {k} observers, got {m}")
    # Equal chunks: 4500 queries are two of 2250, not 4096 and 4096 of padding.
    chunks = -(-p // KNN_CHUNK)
    chunk = -(-p // chunks)
    padded = jnp.concatenate([queries, jnp.zeros((chunks * chunk - p, 3), queries.dtype)]).reshape(chunks, chunk, 3)
    size = max(1, round(math.sqrt(m / k)))
    blocks = -(-m // size)
    squared = jnp.sum(observers**2, axis=-1)
    # Padding observers sit at infinity, beyond every real one.
    squared = jnp.concatenate([squared, jnp.full((blocks * size - m,), jnp.inf, squared.dtype)])
    observers = jnp.concatenate([observers, jnp.zeros((blocks * size - m, 3), observers.dtype)])

    def nearest(block):
        # |q|^2 is the same for every observer of a query, so it does not change the ranking.
        distance = squared[None, :] - 2.0 * block @ observers.T
        if blocks <= k:
            return jax.lax.top_k(-distance, k)[1]
        grouped = distance.reshape(chunk, blocks, size)
        chosen = jax.lax.top_k(-grouped.min(axis=-1), k)[1]
        candidates = jnp.take_along_axis(grouped, chosen[:, :, None], axis=1).reshape(chunk, k * size)
        best = jax.lax.top_k(-candidates, k)[1]
        return jnp.take_along_axis(chosen, best // size, axis=1) * size + best % size

    indices = jax.lax.map(nearest, jax.lax.stop_gradient(padded))
    return indices.reshape(-1, k)[:p].astype(jnp.int32)


def fourier_encode(x):
    """x (...,C) -> (...,C + 2 C F): the raw values and sin, cos of 2^f pi x for f < F = 4."""
    frequencies = jnp.pi * 2.0 ** jnp.arange(NUM_FREQUENCIES)
    angles = x[..., None] * frequencies
    encoded = jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)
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


class SDFDecoder(nn.Module):
    """(P,k,C) neighbour features, (P,k) distances and cosines -> SDF (P,).

    82 -> 128 -> 128 (weight-normalised, Softplus beta=100) per neighbour, a linear pooling
    logit softmaxed over the k neighbours, the weighted average, then 128 -> 128 -> 1.
    """

    hidden: int = 128
    feature_channels: int = 64
    # A residual on top of a prior starts at exactly zero, so training starts from the prior.
    zero_output: bool = False

    @nn.compact
    def __call__(self, features, distance, cosine):
        geometry = fourier_encode(jnp.stack([cosine, distance], axis=-1))
        x = jnp.concatenate([geometry, features[..., : self.feature_channels]], axis=-1)
        x = softplus(nn.WeightNorm(nn.Dense(self.hidden))(x))
        x = softplus(nn.WeightNorm(nn.Dense(self.hidden))(x))
        logits = nn.Dense(1)(x)[..., 0]
        weights = jax.nn.softmax(logits, axis=-1)
        pooled = jnp.einsum("...k,...kc->...c", weights, x)
        pooled = softplus(nn.WeightNorm(nn.Dense(self.hidden))(pooled))
        init = nn.initializers.zeros if self.zero_output else nn.initializers.lecun_normal()
        return nn.Dense(1, kernel_init=init)(pooled)[..., 0]
