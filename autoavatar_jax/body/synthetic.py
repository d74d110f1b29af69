"""The built-in SMPL-format body, so that everything runs without the licence-gated SMPL files.

It is a real human: MakeHuman's CC0 base mesh and shape targets as the `anny` package ships
them, converted once by `tools/convert_anny.py` into `assets/makehuman_male_<N>.npz` for
N = 6890 (SMPL's vertex count, the default) and 2500 (a coarse copy for quick runs). Each
holds SMPL's 24 joints with SMPL's names and parents, skinning weights merged onto them, a
joint regressor fitted over MakeHuman's shapes, the asset's own UV atlas, 10 principal shape
directions, SMPL's rest pose and axes (y-up, facing +z, the subject's left on +x). Loading
reads that file only; the converter's measurements travel in it (`synthetic_body_report`).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.body.model import SMPL_JOINT_NAMES, BodyModel, lbs, make_body_model
from autoavatar_jax.body.uv import UVLayout, layout_from_uv_to_vertex

JOINT_INDEX = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}
ASSETS = Path(__file__).resolve().parent / "assets"
BUILT_IN_SIZES = (6890, 2500)
_FIELDS = (
    "v_template", "faces", "shapedirs", "J_regressor", "lbs_weights", "parents", "joint_names",
    "verts_uv", "faces_uv", "uv_to_vertex", "report",
)  # fmt: skip


def built_in_body_path(num_vertices: int = 6890) -> Path:
    """The converted body file of one of BUILT_IN_SIZES."""
    if num_vertices not in BUILT_IN_SIZES:
        raise ValueError(f"synthetic_body: num_vertices must be one of {BUILT_IN_SIZES}, got {num_vertices}")
    return ASSETS / f"makehuman_male_{num_vertices}.npz"


def load_converted_body(path) -> tuple[BodyModel, UVLayout]:
    """A body written by tools/convert_anny.py -> (BodyModel, UVLayout)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"built-in body not found: {path}; rebuild it with `python tools/convert_anny.py --out {path}`"
        )
    with np.load(path) as data:
        missing = [field for field in _FIELDS if field not in data.files]
        if missing:
            raise ValueError(f"{path}: not a converted body, missing fields {missing}")
        arrays = {field: data[field] for field in _FIELDS}
    if tuple(str(name) for name in arrays["joint_names"]) != SMPL_JOINT_NAMES:
        raise ValueError(f"{path}: joint_names are not SMPL's 24 joints in SMPL's order")
    model = make_body_model(
        v_template=arrays["v_template"],
        shapedirs=arrays["shapedirs"],
        posedirs=None,
        J_regressor=arrays["J_regressor"],
        lbs_weights=arrays["lbs_weights"],
        faces=arrays["faces"],
        parents=arrays["parents"],
        source=str(path),
    )
    layout = layout_from_uv_to_vertex(
        arrays["verts_uv"], arrays["faces_uv"], arrays["uv_to_vertex"], model.num_vertices, source=str(path)
    )
    return model, layout


def synthetic_body(num_vertices: int = 6890) -> tuple[BodyModel, UVLayout]:
    """The built-in body: MakeHuman's man, 1.75 m, with `num_vertices` (one of
    BUILT_IN_SIZES) vertices, 24 SMPL joints, 10 shape directions and zero pose correctives,
    and its UV layout."""
    return load_converted_body(built_in_body_path(num_vertices))


def synthetic_body_report(num_vertices: int = 6890) -> dict:
    """What the converter measured when it wrote the built-in body (tools/convert_anny.py)."""
    with np.load(built_in_body_path(num_vertices)) as data:
        return json.loads(str(data["report"]))


def _axis_angle(**rotations):
    pose = np.zeros(75, np.float32)
    for name, rotation in rotations.items():
        j = JOINT_INDEX[name]
        pose[3 + 3 * j : 6 + 3 * j] = rotation
    return pose


def everyday_poses() -> dict[str, np.ndarray]:
    """Named (75,) poses a body should pose cleanly in (angles in radians)."""
    return {
        "arms_raised": _axis_angle(left_shoulder=(0, 0, 0.9), right_shoulder=(0, 0, -0.9)),
        "arms_down": _axis_angle(left_shoulder=(0, 0, -1.0), right_shoulder=(0, 0, 1.0)),
        "arms_forward": _axis_angle(left_shoulder=(0, -1.2, 0), right_shoulder=(0, 1.2, 0)),
        "elbows_bent": _axis_angle(left_elbow=(0, -1.6, 0), right_elbow=(0, 1.6, 0)),
        "knees_bent": _axis_angle(left_knee=(1.5, 0, 0), right_knee=(1.5, 0, 0)),
        "hip_flexion": _axis_angle(left_hip=(-1.2, 0, 0), right_hip=(-0.4, 0, 0), left_knee=(1.2, 0, 0)),
        "squat": _axis_angle(
            left_hip=(-1.3, 0, 0.1), right_hip=(-1.3, 0, -0.1), left_knee=(1.9, 0, 0),
            right_knee=(1.9, 0, 0), left_ankle=(-0.3, 0, 0), right_ankle=(-0.3, 0, 0),
        ),
        "torso_twist_bend": _axis_angle(
            spine1=(0.3, 0.2, 0), spine2=(0.2, 0.2, 0), spine3=(0.2, 0.2, 0), neck=(0.3, 0, 0), head=(0, 0.5, 0)
        ),
        "running_stride": _axis_angle(
            left_hip=(-0.8, 0, 0), right_hip=(0.5, 0, 0), left_knee=(0.6, 0, 0), right_knee=(1.3, 0, 0),
            left_shoulder=(0, 0.4, -1.1), right_shoulder=(0, 0.4, 1.1), left_elbow=(0, -1.2, 0),
            right_elbow=(0, 1.2, 0),
        ),
        "wrists_ankles": _axis_angle(
            left_wrist=(0, 0, 0.7), right_wrist=(0, 0, -0.7), left_ankle=(0.5, 0, 0), right_ankle=(-0.4, 0, 0)
        ),
    }


def flipped_faces(model: BodyModel, poses) -> jax.Array:
    """Which faces turn inside out under LBS. poses (...,75) -> bool (...,F).

    A face flips when its posed normal opposes its rest normal carried by the skinning
    transform blended at the face (the cofactor of the mean 3x3 of its vertices' transforms).
    """
    posed = lbs(model, poses)
    faces = model.faces
    rest_tri = model.v_template[faces]
    rest_normal = jnp.cross(rest_tri[:, 1] - rest_tri[:, 0], rest_tri[:, 2] - rest_tri[:, 0])
    tri = posed.vertices[..., faces, :]
    normal = jnp.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
    face_weights = model.lbs_weights[faces].mean(axis=1)
    blended = jnp.einsum("fj,...jab->...fab", face_weights, posed.transforms[..., :3, :3])
    cofactor = jnp.linalg.det(blended)[..., None, None] * jnp.linalg.inv(blended).swapaxes(-1, -2)
    expected = jnp.einsum("...fab,fb->...fa", cofactor, rest_normal)
    return jnp.sum(normal * expected, axis=-1) <= 0.0
