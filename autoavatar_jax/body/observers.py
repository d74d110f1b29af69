"""Articulated observer points and the per-vertex tables the paper builds on the body model.

Observers are a well-spread subset of the template's vertices (the paper uses 3928 of SMPL's
6890, chosen by Poisson-disk sampling) among which the SDF decoder finds each query's nearest
neighbours; farthest-point sampling gives the same blue-noise spread deterministically.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.body.model import SMPL_JOINT_NAMES

SMPL_VERTEX_COUNT = 6890
SMPL_OBSERVER_COUNT = 3928

# Joints whose skinning weight marks a vertex as head, hands or feet: regions where scans
# are noisiest and SMPL fits worst, so their features are frozen at inference.
EXTREMITY_JOINTS = (
    "left_wrist", "right_wrist", "left_hand", "right_hand", "left_ankle", "right_ankle",
    "left_foot", "right_foot", "head",
)  # fmt: skip


def observer_count(num_vertices: int) -> int:
    """3928 for an SMPL-sized mesh (6890 vertices), in proportion otherwise."""
    return max(1, round(num_vertices * SMPL_OBSERVER_COUNT / SMPL_VERTEX_COUNT))


def farthest_point_observers(vertices, count: int | None = None, start: int = 0) -> np.ndarray:
    """Indices (M,) of `count` template vertices (N,3) picked by farthest-point sampling from
    vertex `start`; M defaults to observer_count(N). Sorted ascending."""
    vertices = jnp.asarray(vertices, jnp.float32)
    n = vertices.shape[0]
    count = observer_count(n) if count is None else int(count)
    if not 1 <= count <= n:
        raise ValueError(f"farthest_point_observers: count must be in [1, {n}], got {count}")

    def pick(i, state):
        chosen, distance = state
        nxt = jnp.argmax(distance)
        d = jnp.sum((vertices - vertices[nxt]) ** 2, axis=-1)
        return chosen.at[i].set(nxt), jnp.minimum(distance, d)

    first = jnp.sum((vertices - vertices[start]) ** 2, axis=-1)
    chosen = jnp.zeros(count, jnp.int32).at[0].set(start)
    chosen, _ = jax.jit(lambda c, d: jax.lax.fori_loop(1, count, pick, (c, d)))(chosen, first)
    return np.sort(np.asarray(chosen))


def joint_association(parents) -> np.ndarray:
    """The paper's 1-ring matrix W (J, J-1): column c (non-root joint c+1) is 1 at that joint
    and at its parent, so (lbs_weights @ W)[i, c] says how much vertex i is moved by the
    rotation of joint c+1."""
    parents = tuple(int(p) for p in parents)
    w = np.zeros((len(parents), len(parents) - 1), np.float32)
    for joint in range(1, len(parents)):
        w[joint, joint - 1] = 1.0
        w[parents[joint], joint - 1] = 1.0
    return w


def extremity_mask(lbs_weights, joint_names=SMPL_JOINT_NAMES) -> np.ndarray:
    """Head/hands/feet mask (N,) in [0,1] from skinning weights (N,J): the summed weight on
    EXTREMITY_JOINTS, values below 0.02 dropped, then scaled by 10 and clipped to 1."""
    weights = np.asarray(lbs_weights)
    missing = [name for name in EXTREMITY_JOINTS if name not in joint_names]
    if missing:
        raise ValueError(f"extremity_mask: joint names lack {missing}")
    ids = [list(joint_names).index(name) for name in EXTREMITY_JOINTS]
    total = weights[:, ids].sum(axis=1)
    total = np.where(total < 0.02, 0.0, total)
    return np.clip(total * 10.0, 0.0, 1.0).astype(np.float32)
