"""Rotation conversions between axis-angle, rotation matrices and unit quaternions.

Quaternions are stored as (w, x, y, z). Every function accepts any leading batch shape and
is safe to differentiate at the identity: small angles use Taylor expansions behind a
`where` whose unused branch is fed a harmless value, so no NaN leaks into gradients.
"""

from __future__ import annotations

import jax.numpy as jnp

_SMALL_ANGLE_SQ = 1e-8


def skew(v):
    """Cross-product matrices. v (...,3) -> (...,3,3) with skew(v) @ u == cross(v, u)."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def _angle_terms(theta_sq):
    """sin(t)/t and (1-cos t)/t^2 for t = sqrt(theta_sq), finite with finite grads at 0."""
    small = theta_sq < _SMALL_ANGLE_SQ
    safe_sq = jnp.where(small, 1.0, theta_sq)
    theta = jnp.sqrt(safe_sq)
    sinc = jnp.where(small, 1.0 - theta_sq / 6.0, jnp.sin(theta) / theta)
    # 1 - cos t = 2 sin^2(t/2): the direct form cancels in float32 for small t, which costs
    # about 1e-4 of absolute accuracy in the Jacobian just above the Taylor threshold.
    half_sinc = jnp.sin(0.5 * theta) / (0.5 * theta)
    cosc = jnp.where(small, 0.5 - theta_sq / 24.0, 0.5 * half_sinc**2)
    return sinc, cosc


def axis_angle_to_matrix(axis_angle):
    """Rodrigues' formula. axis_angle (...,3) -> rotation matrices (...,3,3)."""
    theta_sq = jnp.sum(axis_angle**2, axis=-1)
    sinc, cosc = _angle_terms(theta_sq)
    k = skew(axis_angle)
    eye = jnp.eye(3, dtype=axis_angle.dtype)
    return eye + sinc[..., None, None] * k + cosc[..., None, None] * (k @ k)


def axis_angle_to_quaternion(axis_angle):
    """axis_angle (...,3) -> unit quaternions (...,4) as (w, x, y, z), w >= 0 for angles <= pi."""
    theta_sq = jnp.sum(axis_angle**2, axis=-1)
    small = theta_sq < _SMALL_ANGLE_SQ
    safe_sq = jnp.where(small, 1.0, theta_sq)
    theta = jnp.sqrt(safe_sq)
    half_sinc = jnp.where(small, 0.5 - theta_sq / 48.0, jnp.sin(0.5 * theta) / theta)
    w = jnp.where(small, 1.0 - theta_sq / 8.0, jnp.cos(0.5 * theta))
    return jnp.concatenate([w[..., None], half_sinc[..., None] * axis_angle], axis=-1)


def quaternion_to_axis_angle(quaternion):
    """Unit quaternions (...,4) (w, x, y, z) -> axis-angle (...,3) with angle in [0, pi]."""
    q = quaternion * jnp.where(quaternion[..., :1] < 0, -1.0, 1.0)
    w, v = q[..., 0], q[..., 1:]
    sin_half_sq = jnp.sum(v**2, axis=-1)
    small = sin_half_sq < _SMALL_ANGLE_SQ
    sin_half = jnp.sqrt(jnp.where(small, 1.0, sin_half_sq))
    # In the small branch w is close to 1; elsewhere w may be 0 and must not reach a division.
    safe_w = jnp.where(small, w, 1.0)
    angle_over_sin = jnp.where(
        small,
        2.0 / safe_w * (1.0 - sin_half_sq / (3.0 * safe_w**2)),
        2.0 * jnp.arctan2(sin_half, w) / sin_half,
    )
    return angle_over_sin[..., None] * v


def quaternion_to_matrix(quaternion):
    """Quaternions (...,4) (w, x, y, z), normalised here -> rotation matrices (...,3,3)."""
    q = quaternion / jnp.linalg.norm(quaternion, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def matrix_to_quaternion(matrix):
    """Rotation matrices (...,3,3) -> unit quaternions (...,4) (w, x, y, z) with w >= 0.

    Branch-free Shepperd's method: the four candidate formulas are all evaluated and the one
    with the largest (hence best conditioned) denominator is kept.
    """
    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    four_sq = jnp.stack(
        [1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1
    )
    root = jnp.sqrt(jnp.clip(four_sq, 1e-12))
    d10, d01 = m[..., 1, 0], m[..., 0, 1]
    d20, d02 = m[..., 2, 0], m[..., 0, 2]
    d21, d12 = m[..., 2, 1], m[..., 1, 2]
    candidates = jnp.stack(
        [
            jnp.stack([root[..., 0] ** 2, d21 - d12, d02 - d20, d10 - d01], -1),
            jnp.stack([d21 - d12, root[..., 1] ** 2, d10 + d01, d02 + d20], -1),
            jnp.stack([d02 - d20, d10 + d01, root[..., 2] ** 2, d21 + d12], -1),
            jnp.stack([d10 - d01, d20 + d02, d21 + d12, root[..., 3] ** 2], -1),
        ],
        axis=-2,
    ) / (2.0 * root[..., :, None])
    best = jnp.argmax(four_sq, axis=-1)
    q = jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def matrix_to_axis_angle(matrix):
    """Rotation matrices (...,3,3) -> axis-angle (...,3) with angle in [0, pi]."""
    return quaternion_to_axis_angle(matrix_to_quaternion(matrix))
