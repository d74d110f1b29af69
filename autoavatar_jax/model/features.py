"""Network inputs: quaternions, pose derivatives, localised pose features and height features.

Shapes use J = 24 joints, N body vertices, T history frames. Quaternions are (w, x, y, z)
with w >= 0, so a rotation has one representation and features vary continuously.
"""

from __future__ import annotations

import jax.numpy as jnp

from autoavatar_jax.body.rotations import (
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    matrix_to_quaternion,
)

HEIGHT_SCALE = 20.0
LOG_ALPHA = 1000.0
LOG_BETA = 0.25


def _rotations(poses):
    return axis_angle_to_matrix(poses[..., 3:].reshape(poses.shape[:-1] + (-1, 3)))


def quaternions(poses):
    """poses (...,75) -> joint rotations as quaternions (...,24,4)."""
    return matrix_to_quaternion(_rotations(poses))


def pose_derivative(previous, current):
    """The paper's p_k p_{k-1}^{-1}: (...,75) x 2 -> relative rotations R_k R_{k-1}^T as
    quaternions (...,24,4) and the root's derivative (...,6) = (translation difference,
    axis-angle of the root's relative rotation)."""
    relative = _rotations(current) @ jnp.swapaxes(_rotations(previous), -1, -2)
    root = jnp.concatenate(
        [current[..., :3] - previous[..., :3], matrix_to_axis_angle(relative[..., 0, :, :])], axis=-1
    )
    return matrix_to_quaternion(relative), root


def localize(joint_features, lbs_weights, association):
    """L(p) = (W w_i) o p. joint_features (...,J,C), lbs_weights (N,J), association (J,J-1)
    -> (...,N,(J-1)C): each non-root joint's features scaled by how much that joint's 1-ring
    moves vertex i."""
    influence = lbs_weights @ association
    localized = influence[..., :, :, None] * joint_features[..., None, 1:, :]
    return localized.reshape(localized.shape[:-2] + (-1,))


def pose_features(poses, lbs_weights, association):
    """Localised pose L(p): poses (...,75) -> (...,N,92)."""
    return localize(quaternions(poses), lbs_weights, association)


def derivative_features(previous, current, lbs_weights, association, scale: float = 1.0):
    """Localised pose derivative with the root's appended: (...,75) x 2 -> (...,N,98). scale
    multiplies what changes with the motion's speed (the relative quaternions' vector parts and
    the root's derivative; their real parts stay near 1); 1 is the paper's."""
    relative, root = pose_derivative(previous, current)
    relative = jnp.concatenate([relative[..., :1], scale * relative[..., 1:]], axis=-1)
    root = scale * root
    localized = localize(relative, lbs_weights, association)
    root = jnp.broadcast_to(root[..., None, :], localized.shape[:-1] + (6,))
    return jnp.concatenate([localized, root], axis=-1)


def log_compress(x):
    """g(x) = sign(x) ln(alpha |x| + 1) beta with alpha = 1000, beta = 0.25: stretches the
    millimetre-sized height changes that carry the dynamics."""
    return jnp.sign(x) * jnp.log1p(LOG_ALPHA * jnp.abs(x)) * LOG_BETA


def height_features(history):
    """history (...,T,N) signed heights, oldest first -> (...,N,T): the T-1 compressed
    differences g(H_k - H_{k-1}) followed by 20 H_t, the latest heights scaled."""
    differences = log_compress(history[..., 1:, :] - history[..., :-1, :])
    latest = HEIGHT_SCALE * history[..., -1:, :]
    return jnp.moveaxis(jnp.concatenate([differences, latest], axis=-2), -2, -1)


def to_root_frame(points, joint_frames):
    """points (...,P,3) world -> the root joint's local frame, joint_frames (...,J,4,4) from
    lbs: the translation is removed first, then the root's rotation undone."""
    root = joint_frames[..., 0, :, :]
    return jnp.einsum("...ba,...pb->...pa", root[..., :3, :3], points - root[..., None, :3, 3])


def rotate_to_root_frame(directions, joint_frames):
    """directions (...,P,3) -> the root frame (rotation only), joint_frames (...,J,4,4)."""
    return jnp.einsum("...ba,...pb->...pa", joint_frames[..., 0, :3, :3], directions)
