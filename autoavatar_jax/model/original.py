"""The original implementation's conventions, where they differ from this project's:
`ModelConfig.official_conventions` (off by default) selects them, so that the authors'
checkpoint (`autoavatar_jax.official`) gives their outputs. docs/architecture.md lists what each
changes, measured on the built-in subject.

    raster          v runs down the rows (this project: up), no dilation at chart borders
                    (`raster`), or the checkpoint's own buffers (`raster_from_buffers`)
    sampling        bilinear reads outside the map read zeros (this project: the border
                    texel), averaged over each vertex's UV copies padded with its first one
                    (this project: each copy once)
    quaternion      w = cos(theta / 2) of the pose's axis-angle, negative past pi
                    (this project: w >= 0)
    hold            head, hands and feet held in UV space (`extremity_part`), not per vertex
    feet            at evaluation, |SDF| near the feet under the original's condition (`feet_rule`)
    re-encoding     5 samples, 2 bisections and a linear interpolation (`encode_heights`)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.body.uv import UVLayout, UVRaster, bilinear_taps, from_uv, rasterize, to_uv

# The file of a run, beside its config.json, that holds a checkpoint's raster buffers and
# observer indices (`with_assets`).
ASSETS = "original.npz"
# SMPL's left_ankle, right_ankle, left_foot, right_foot: the original's feet mask.
FEET_JOINTS = (7, 8, 10, 11)
SAMPLES = 5
BISECTIONS = 2
# The feet rule applies where the four nearest observers are farther than this (m) on average.
FEET_DISTANCE = 0.04


def copy_table(layout: UVLayout) -> np.ndarray:
    """(N,K) the UV copies of each mesh vertex in the order the original's table lists them
    (by first appearance in faces_uv), padded with the first copy, as the original pads."""
    first_seen = np.full(len(layout.verts_uv), np.iinfo(np.int64).max)
    order = layout.faces_uv.ravel()
    np.minimum.at(first_seen, order, np.arange(order.size))
    ranked = np.lexsort((first_seen, layout.uv_to_vertex))
    counts = np.bincount(layout.uv_to_vertex, minlength=layout.num_vertices)
    starts = np.cumsum(counts) - counts
    rank = np.arange(ranked.size) - np.repeat(starts, counts)
    table = np.repeat(ranked[starts][:, None], counts.max(), axis=1)
    table[layout.uv_to_vertex[ranked], rank] = ranked
    return table


def _zero_padded_taps(uv, s: int):
    """Bilinear taps (N,4K) and weights (N,4K) of reads at uv (N,K,2) in [0,1] (u along the
    columns, v down the rows), averaged over the K columns; taps outside the map weigh 0, as
    grid_sample's zero padding."""
    n, k = uv.shape[:2]
    taps, weights = bilinear_taps(uv, np.full((n, k), 1.0 / k), s, zero_padded=True)
    return jnp.asarray(taps, jnp.int32), jnp.asarray(weights, jnp.float32)


def raster(layout: UVLayout, resolution: int) -> UVRaster:
    """The original's raster of a layout: v down the rows, no dilation, zero-padded reads
    averaged over `copy_table`'s columns."""
    flipped = dataclasses.replace(layout, verts_uv=np.stack([layout.verts_uv[:, 0], 1.0 - layout.verts_uv[:, 1]], -1))
    texels = rasterize(flipped, resolution, dilation=0.0)
    taps, weights = _zero_padded_taps(layout.verts_uv[copy_table(layout)], resolution)
    return dataclasses.replace(texels, sample_texels=taps, sample_weights=weights)


def raster_from_buffers(pix_to_v, bary_w, verts_uv, v2uv) -> UVRaster:
    """The raster a checkpoint carries (`geo_fn.*`): pix_to_v (S,S,3) mesh vertices, -1 on
    empty texels; bary_w (S,S,3); verts_uv (M,2) in [-1,1]; v2uv (N,K) UV copies per vertex."""
    pix_to_v, bary_w = np.asarray(pix_to_v), np.asarray(bary_w, np.float32)
    s = pix_to_v.shape[0]
    if pix_to_v.shape != (s, s, 3) or bary_w.shape != (s, s, 3):
        raise ValueError(f"geo_fn.pix_to_v and geo_fn.bary_w must be (S,S,3), got {pix_to_v.shape} and {bary_w.shape}")
    filled = pix_to_v >= 0
    taps, weights = _zero_padded_taps((np.asarray(verts_uv, np.float64)[np.asarray(v2uv)] + 1.0) / 2.0, s)
    return UVRaster(texel_vertices=jnp.asarray(np.where(filled, pix_to_v, 0), jnp.int32),
                    texel_weights=jnp.asarray(np.where(filled, bary_w, 0.0)),
                    sample_texels=taps, sample_weights=weights, resolution=s)


def with_assets(context, assets: dict, resolution: int):
    """The BodyContext with a checkpoint's own raster (`raster_from_buffers` of assets'
    pix_to_v, bary_w, verts_uv, v2uv) and, when assets hold them, its observer indices."""
    raster_ = raster_from_buffers(assets["pix_to_v"], assets["bary_w"], assets["verts_uv"], assets["v2uv"])
    if raster_.resolution != resolution:
        raise ValueError(f"the checkpoint's raster is {raster_.resolution} texels wide, the model's UV size "
                         f"{resolution}")
    if assets["v2uv"].shape[0] != context.body.num_vertices:
        raise ValueError(f"the checkpoint's v2uv covers {assets['v2uv'].shape[0]} vertices, the body "
                         f"{context.body.num_vertices}")
    observers = context.observers
    if "observers" in assets:
        observers = jnp.asarray(np.sort(assets["observers"]), jnp.int32)
        if observers.size and (observers[0] < 0 or observers[-1] >= context.body.num_vertices):
            raise ValueError(f"observer indices outside [0, {context.body.num_vertices})")
    return dataclasses.replace(context, raster=raster_, observers=observers)


def quaternions(poses):
    """poses (...,75) -> (...,24,4) (w, x, y, z) straight from each joint's axis-angle:
    w = cos(theta / 2), which turns negative past pi."""
    axis_angle = poses[..., 3:].reshape(poses.shape[:-1] + (-1, 3))
    squared = jnp.sum(axis_angle**2, axis=-1, keepdims=True)
    angle = jnp.sqrt(jnp.maximum(squared, 1e-12))
    # sin(theta/2) / theta, by its series near 0 where the ratio is 0/0.
    ratio = jnp.where(squared < 1e-8, 0.5 - squared / 48.0, jnp.sin(0.5 * angle) / angle)
    return jnp.concatenate([jnp.cos(0.5 * angle), axis_angle * ratio], axis=-1)


def extremity_part(raster_: UVRaster, uv_map, mask):
    """The vertex features (N,C) read from the UV map (S,S,C) where the head/hands/feet mask
    (N,), rasterised, covers it: holding that part of the map at a reference frame's is the
    original's UV-space hold, features - part + reference part."""
    return from_uv(raster_, uv_map * to_uv(raster_, mask[:, None]))


def feet_weights(lbs_weights):
    """(N,) the original's feet mask: each vertex's skinning weight on ankles and feet."""
    return jnp.sum(lbs_weights[:, list(FEET_JOINTS)], axis=-1)


def feet_rule(sdf, distance, cosine, feet):
    """The original's evaluation-time rule near the feet: where the query lies on the outer
    side of its nearest observer and its four nearest are on average beyond FEET_DISTANCE,
    the SDF's magnitude replaces it, in proportion to the nearest observer's feet weight.
    sdf (P,), distance and cosine (P,k) nearest first, feet (P,) -> (P,)."""
    outside = (cosine[:, 0] > 0) & (jnp.mean(distance[:, :4], axis=-1) > FEET_DISTANCE)
    return sdf * (1.0 - feet) + jnp.where(outside, jnp.abs(sdf), sdf) * feet


def encode_heights(sdf, vertices, normals, h_min: float, h_max: float):
    """The original's re-encoding of a surface sdf ((P,3) -> (P,)) along vertices (N,3) +
    h normals (N,3): SAMPLES evenly spaced heights, the first outside (SDF >= 0) and the one
    before it as the bracket, BISECTIONS bisections, then a linear interpolation of the SDF
    between the bracket ends (their midpoint where both are one sample). -> heights (N,)."""
    offsets = jnp.linspace(h_min, h_max, SAMPLES)
    n = vertices.shape[0]
    at = lambda h: sdf((vertices[:, None, :] + h[..., None] * normals[:, None, :]).reshape(-1, 3)).reshape(h.shape)  # noqa: E731
    values = at(jnp.broadcast_to(offsets, (n, SAMPLES)))
    outer = jnp.minimum(jnp.argmax(values >= 0, axis=-1) + jnp.where((values >= 0).any(-1), 0, SAMPLES), SAMPLES - 1)
    inner = jnp.maximum(outer - 1, 0)
    rows = jnp.arange(n)
    low, high = offsets[inner], offsets[outer]
    f_low, f_high = values[rows, inner], values[rows, outer]
    for _ in range(BISECTIONS):
        mid = 0.5 * (low + high)
        f_mid = at(mid[:, None])[:, 0]
        inside = f_mid <= 0
        low, f_low = jnp.where(inside, mid, low), jnp.where(inside, f_mid, f_low)
        high, f_high = jnp.where(inside, high, mid), jnp.where(inside, f_high, f_mid)
    total = jnp.abs(f_low) + jnp.abs(f_high)
    interpolate = (inner != outer) & (total > 1e-10)
    w_low = jnp.where(interpolate, jnp.abs(f_high) / jnp.where(interpolate, total, 1.0), 0.5)
    return jax.lax.stop_gradient(w_low * low + (1.0 - w_low) * high)
