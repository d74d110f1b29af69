"""The articulated body: SMPL-format models, UV space, observer points, a synthetic body."""

from autoavatar_jax.body.io import bake_betas, load_body_model, save_body_model
from autoavatar_jax.body.model import (
    SMPL_JOINT_NAMES,
    SMPL_PARENTS,
    BodyModel,
    LBSResult,
    face_normals,
    lbs,
    make_body_model,
    vertex_normals,
)
from autoavatar_jax.body.observers import (
    extremity_mask,
    farthest_point_observers,
    joint_association,
    observer_count,
)
from autoavatar_jax.body.uv import UVLayout, UVRaster, from_uv, load_uv_layout, rasterize, to_uv

__all__ = [
    "SMPL_JOINT_NAMES", "SMPL_PARENTS", "BodyModel", "LBSResult", "UVLayout", "UVRaster",
    "bake_betas", "load_body_model", "save_body_model",
    "extremity_mask", "face_normals", "farthest_point_observers", "from_uv", "joint_association",
    "lbs", "load_uv_layout", "make_body_model", "observer_count", "rasterize", "to_uv",
    "vertex_normals",
]  # fmt: skip
