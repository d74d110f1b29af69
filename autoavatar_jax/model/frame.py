"""The body side of decoding: the body's constants, one predicted frame as the decoder reads it,
the query's k-NN geometry in the posed root frame, and the re-encoding of a surface as heights.

These functions know nothing of the network's parameters: the model (`model.autoavatar`), its
additions (`model.additions`) and the trained avatar (`model.avatar`) all build on them.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import jax

from autoavatar_jax.body.model import BodyModel, lbs, vertex_normals
from autoavatar_jax.body.uv import UVRaster
from autoavatar_jax.model import features as F
from autoavatar_jax.model.decoder import neighbour_geometry
from autoavatar_jax.model.heights import signed_heights
from autoavatar_jax.model.neighbours import knn

if TYPE_CHECKING:
    from autoavatar_jax.model.autoavatar import ModelConfig


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BodyContext:
    """The body's constants: the model, its UV raster, observer indices (M,), the 1-ring
    association (J,J-1), the head/hands/feet mask (N,) and the body prior's height bias (2,N)
    (`additions.prior_bias`; zeros without the prior)."""

    body: BodyModel
    raster: UVRaster
    observers: jax.Array
    association: jax.Array
    extremity: jax.Array
    prior_bias: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Frame:
    """One frame as the decoder reads it, computed once and decoded at any number of points:
    the observers' features (M,C') (`AutoAvatar.features` gathered at the observers), their
    positions (M,3) and unit normals (M,3) in the posed root frame, the pose's world joint
    frames (J,4,4), and the posed body's vertices (N,3) and unit normals (N,3) in the world,
    along which the frame's surface is re-encoded as heights. With the original's conventions,
    extremities (M,C'): the part of the observers' features read from head, hands and feet
    in UV space (`original.extremity_part`), which later frames hold; otherwise None. Any
    leading axes (steps, starts) are the caller's; `frame_sdf` reads one frame."""

    features: jax.Array
    observers: jax.Array
    observer_normals: jax.Array
    joint_frames: jax.Array
    vertices: jax.Array
    normals: jax.Array
    extremities: jax.Array | None = None


def posed_body(context: BodyContext, pose):
    """The body posed by pose (75,): the `lbs` result and its unit vertex normals (N,3)."""
    posed = lbs(context.body, pose)
    return posed, vertex_normals(posed.vertices, context.body.faces)


def posed_frame(context: BodyContext, pose, features) -> Frame:
    """The Frame of per-vertex features (N,C') on the body posed by pose (75,)."""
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
    decode(neighbour_features (P,k,C'), distance (P,k), cosine (P,k)) -> (P,)."""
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


def freeze_extremities(features, reference, mask):
    """Holds head, hands and feet at a reference frame's features (the paper's inference
    setting): features, reference (P,C') of the same P vertices or observers, mask (P,) in
    [0,1] (1 = frozen)."""
    return mask[:, None] * reference + (1.0 - mask[:, None]) * features
