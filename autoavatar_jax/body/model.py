"""The articulated body: an SMPL-format model as a pytree, linear blend skinning and normals.

Conventions: metres, y-up. A pose is 3 + 3 J numbers: the root translation followed by one
axis-angle rotation per joint, in the model's joint order (75 numbers for SMPL's 24 joints).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.body.rotations import axis_angle_to_matrix

SMPL_JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hand", "right_hand",
)  # fmt: skip
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)
SMPL_NUM_JOINTS = len(SMPL_JOINT_NAMES)
SMPL_POSE_DIM = 3 + 3 * SMPL_NUM_JOINTS


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BodyModel:
    """An SMPL-format body model; every field but `parents` is an array leaf.

    Shapes: v_template (N,3), shapedirs (N,3,B), posedirs (N,3,9(J-1)), J_regressor (J,N),
    lbs_weights (N,J), faces (F,3) int32; `parents` is a static tuple of J ints, -1 for the root,
    each parent listed before its children.
    """

    v_template: jax.Array
    shapedirs: jax.Array
    posedirs: jax.Array
    J_regressor: jax.Array
    lbs_weights: jax.Array
    faces: jax.Array
    parents: tuple[int, ...] = dataclasses.field(metadata=dict(static=True))

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    @property
    def pose_dim(self) -> int:
        return 3 + 3 * self.num_joints

    def rest_joints(self, betas=None):
        """Joint locations of the unposed (shaped) template, (...,J,3)."""
        return self.J_regressor @ shaped_template(self, betas)


def make_body_model(
    v_template, shapedirs, posedirs, J_regressor, lbs_weights, faces, parents, *, source="body model"
) -> BodyModel:
    """Validates shapes and builds a BodyModel; `source` names the origin in error messages."""
    v_template = np.asarray(v_template, dtype=np.float32)
    if v_template.ndim != 2 or v_template.shape[1] != 3:
        raise ValueError(f"{source}: v_template must have shape (N,3), got {v_template.shape}")
    n = v_template.shape[0]
    parents = tuple(int(p) for p in np.asarray(parents).reshape(-1))
    j = len(parents)
    if parents[0] != -1 or any(not (0 <= p < i) for i, p in enumerate(parents) if i > 0):
        raise ValueError(
            f"{source}: parents must start with -1 (root) and list each parent before its child, "
            f"got {parents}"
        )
    if shapedirs is None:
        shapedirs = np.zeros((n, 3, 0), np.float32)
    if posedirs is None:
        posedirs = np.zeros((n, 3, 9 * (j - 1)), np.float32)
    expected = {
        "shapedirs": (np.asarray(shapedirs), (n, 3, None)),
        "posedirs": (np.asarray(posedirs), (n, 3, 9 * (j - 1))),
        "J_regressor": (np.asarray(J_regressor), (j, n)),
        "lbs_weights": (np.asarray(lbs_weights), (n, j)),
        "faces": (np.asarray(faces), (None, 3)),
    }
    for name, (array, shape) in expected.items():
        ok = array.ndim == len(shape) and all(e is None or e == a for e, a in zip(shape, array.shape))
        if not ok:
            want = "(" + ",".join("*" if e is None else str(e) for e in shape) + ")"
            raise ValueError(
                f"{source}: {name} must have shape {want} for {n} vertices and {j} joints, "
                f"got {array.shape}"
            )
    faces = expected["faces"][0]
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise ValueError(f"{source}: faces index vertices outside [0, {n})")
    return BodyModel(
        v_template=jnp.asarray(v_template),
        shapedirs=jnp.asarray(expected["shapedirs"][0], jnp.float32),
        posedirs=jnp.asarray(expected["posedirs"][0], jnp.float32),
        J_regressor=jnp.asarray(expected["J_regressor"][0], jnp.float32),
        lbs_weights=jnp.asarray(expected["lbs_weights"][0], jnp.float32),
        faces=jnp.asarray(faces, jnp.int32),
        parents=parents,
    )


class LBSResult(NamedTuple):
    """Posed body. vertices (...,N,3); joints (...,J,3) posed joint locations; transforms
    (...,J,4,4) the skinning transforms taking rest-pose points to posed points (translation
    included); joint_frames (...,J,4,4) each joint's local frame in world coordinates."""

    vertices: jax.Array
    joints: jax.Array
    transforms: jax.Array
    joint_frames: jax.Array


def shaped_template(model: BodyModel, betas=None):
    """v_template plus shape blend shapes. betas (...,B') with B' <= B -> (...,N,3)."""
    if betas is None:
        return model.v_template
    betas = jnp.asarray(betas)
    num = betas.shape[-1]
    if num > model.shapedirs.shape[-1]:
        raise ValueError(
            f"betas has {num} coefficients but the model has {model.shapedirs.shape[-1]} shape directions"
        )
    return model.v_template + jnp.einsum("nkb,...b->...nk", model.shapedirs[..., :num], betas)


def _homogeneous(rotation, translation):
    top = jnp.concatenate([rotation, translation[..., None]], axis=-1)
    bottom = jnp.broadcast_to(
        jnp.array([0.0, 0.0, 0.0, 1.0], rotation.dtype), top.shape[:-2] + (1, 4)
    )
    return jnp.concatenate([top, bottom], axis=-2)


def check_poses(poses, num_joints: int = SMPL_NUM_JOINTS, name: str = "poses"):
    """Raises a ValueError unless poses has shape (...,3+3*num_joints)."""
    expected = 3 + 3 * num_joints
    shape = jnp.shape(poses)
    if len(shape) == 0 or shape[-1] != expected:
        raise ValueError(
            f"{name} must have shape (...,{expected}) = root translation (3) + {num_joints} "
            f"axis-angle rotations ({3 * num_joints}), got {tuple(shape)}"
        )


def lbs(model: BodyModel, poses, betas=None) -> LBSResult:
    """Poses the body with linear blend skinning, SMPL-style.

    poses (...,3+3J) = root translation + J axis-angle rotations; betas (...,B') or None.
    Any leading batch shape; betas broadcast against poses. Returns an LBSResult.
    """
    check_poses(poses, model.num_joints)
    poses = jnp.asarray(poses, jnp.float32)
    batch = poses.shape[:-1]
    translation = poses[..., :3]
    rotations = axis_angle_to_matrix(poses[..., 3:].reshape(batch + (model.num_joints, 3)))

    v_shaped = shaped_template(model, betas)
    rest_joints = model.J_regressor @ v_shaped
    v_shaped = jnp.broadcast_to(v_shaped, batch + v_shaped.shape[-2:])
    rest_joints = jnp.broadcast_to(rest_joints, batch + rest_joints.shape[-2:])

    eye = jnp.eye(3, dtype=poses.dtype)
    pose_feature = (rotations[..., 1:, :, :] - eye).reshape(batch + (-1,))
    v_posed = v_shaped + jnp.einsum("nkp,...p->...nk", model.posedirs, pose_feature)

    parents = model.parents
    offsets = rest_joints - jnp.concatenate(
        [jnp.zeros_like(rest_joints[..., :1, :]), rest_joints[..., list(parents[1:]), :]], axis=-2
    )
    local = _homogeneous(rotations, offsets)
    # The kinematic chain is a loop over joints (24 for SMPL), never over vertices.
    frames = [local[..., 0, :, :]]
    for j in range(1, model.num_joints):
        frames.append(frames[parents[j]] @ local[..., j, :, :])
    frames = jnp.stack(frames, axis=-3)

    joint_frames = frames.at[..., :3, 3].add(translation[..., None, :])
    rest_offset = jnp.einsum("...jab,...jb->...ja", frames[..., :3, :3], rest_joints)
    transforms = joint_frames.at[..., :3, 3].add(-rest_offset)

    blended = jnp.einsum("nj,...jab->...nab", model.lbs_weights, transforms[..., :3, :])
    vertices = jnp.einsum("...nab,...nb->...na", blended[..., :3], v_posed) + blended[..., 3]
    return LBSResult(
        vertices=vertices,
        joints=joint_frames[..., :3, 3],
        transforms=transforms,
        joint_frames=joint_frames,
    )


def face_normals(vertices, faces, normalize: bool = True):
    """vertices (...,N,3), faces (F,3) -> face normals (...,F,3); unnormalised they are
    twice the face area in length."""
    tri = vertices[..., faces, :]
    n = jnp.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
    if normalize:
        n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    return n


def vertex_normals(vertices, faces):
    """Area-weighted unit vertex normals. vertices (...,N,3), faces (F,3) -> (...,N,3)."""
    num_vertices = vertices.shape[-2]
    weighted = face_normals(vertices, faces, normalize=False)
    per_corner = jnp.moveaxis(jnp.concatenate([weighted] * 3, axis=-2), -2, 0)
    summed = jax.ops.segment_sum(
        per_corner, jnp.asarray(faces).T.reshape(-1), num_segments=num_vertices
    )
    summed = jnp.moveaxis(summed, 0, -2)
    return summed / jnp.maximum(jnp.linalg.norm(summed, axis=-1, keepdims=True), 1e-12)


# lbs runs on fixed-size batches so that one compiled function serves every sequence length.
POSE_CHUNK = 32


@jax.jit
def _posed_chunk(model: BodyModel, poses):
    vertices = lbs(model, poses).vertices
    return vertices, vertex_normals(vertices, model.faces)


def pose_body(model: BodyModel, poses) -> tuple[np.ndarray, np.ndarray]:
    """Posed body vertices (T,N,3) and area-weighted unit vertex normals (T,N,3), float32 numpy,
    for poses (T,75): host-side posing of whole sequences, in fixed-size jitted chunks."""
    poses = np.asarray(poses, np.float32)
    vertices, normals = [], []
    for start in range(0, len(poses), POSE_CHUNK):
        chunk = poses[start : start + POSE_CHUNK]
        padded = np.concatenate([chunk, np.repeat(chunk[-1:], POSE_CHUNK - len(chunk), axis=0)])
        v, n = _posed_chunk(model, padded)
        vertices.append(np.asarray(v)[: len(chunk)])
        normals.append(np.asarray(n)[: len(chunk)])
    return np.concatenate(vertices), np.concatenate(normals)
