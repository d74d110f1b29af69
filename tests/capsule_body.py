"""The capsule mannequin: a small, fast SMPL-format body for tests where anatomy does not matter.

A smooth union of capsules, round cones and ellipsoids on SMPL's 24 joints (same names, order
and parents), in SMPL's rest pose, y-up, facing +z, the subject's left on +x: meshed by
marching cubes, decimated to the requested vertex count, skinned by diffusing each part's
indicator over the surface, given a joint regressor that reproduces its joints exactly, and
charted into a UV atlas with xatlas. Deterministic: the same arguments give the same arrays.

The tests that train, evaluate and write 4D data run on it. On the built-in MakeHuman body
about a fifth of the 2500-vertex copy's height lines do not meet the surface exactly once
(between the fingers, the thighs, under the arms), and the rollout loss is then not smooth
at a finite difference's scale, which tests/test_train.py's gradient check needs.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
import scipy.sparse
import scipy.sparse.linalg
import trimesh
import xatlas
from skimage.measure import marching_cubes

from autoavatar_jax.body.model import SMPL_JOINT_NAMES, SMPL_PARENTS, BodyModel, make_body_model
from autoavatar_jax.body.uv import UVLayout, layout_from_uv_to_vertex

JOINT_INDEX = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}

# Rest joint locations of a 1.75 m male in SMPL's T-pose (metres). Right joints mirror left.
_LEFT_JOINTS = {
    "pelvis": (0.0, -0.220, 0.020),
    "left_hip": (0.088, -0.310, 0.010),
    "spine1": (0.0, -0.110, 0.000),
    "left_knee": (0.112, -0.700, 0.012),
    "spine2": (0.0, 0.030, 0.010),
    "left_ankle": (0.115, -1.100, -0.030),
    "spine3": (0.0, 0.095, 0.020),
    "left_foot": (0.125, -1.160, 0.090),
    "neck": (0.0, 0.300, -0.010),
    "left_collar": (0.075, 0.215, -0.005),
    "head": (0.0, 0.385, 0.040),
    "left_shoulder": (0.180, 0.240, -0.020),
    "left_elbow": (0.440, 0.225, -0.035),
    "left_wrist": (0.700, 0.230, -0.030),
    "left_hand": (0.785, 0.226, -0.035),
}


def capsule_joints() -> np.ndarray:
    """(24,3) rest-pose joint locations of the capsule body, in SMPL order."""
    joints = np.zeros((24, 3))
    for name, position in _LEFT_JOINTS.items():
        joints[JOINT_INDEX[name]] = position
        if name.startswith("left_"):
            joints[JOINT_INDEX["right_" + name[5:]]] = (-position[0], position[1], position[2])
    return joints


@dataclasses.dataclass(frozen=True)
class _Part:
    """A primitive: kind 'cone' (a to b, radii ra to rb) or 'ellipsoid' (centre a, radii r)."""

    owner: str
    kind: str
    a: tuple
    b: tuple = (0.0, 0.0, 0.0)
    radii: tuple = (0.0, 0.0, 0.0)


def _parts() -> list[_Part]:
    j = {name: tuple(p) for name, p in zip(SMPL_JOINT_NAMES, capsule_joints())}
    parts = [
        _Part("pelvis", "ellipsoid", (0.0, -0.245, 0.000), radii=(0.160, 0.115, 0.110)),
        _Part("spine1", "ellipsoid", (0.0, -0.100, 0.010), radii=(0.145, 0.120, 0.105)),
        _Part("spine1", "ellipsoid", (0.0, -0.125, 0.050), radii=(0.115, 0.090, 0.075)),
        _Part("spine2", "ellipsoid", (0.0, 0.030, 0.000), radii=(0.150, 0.120, 0.100)),
        _Part("spine3", "ellipsoid", (0.0, 0.140, 0.000), radii=(0.172, 0.125, 0.108)),
        _Part("neck", "cone", (0.0, 0.250, -0.012), (0.0, 0.385, 0.010), (0.055, 0.050, 0.0)),
        _Part("head", "ellipsoid", (0.0, 0.465, 0.030), radii=(0.078, 0.108, 0.094)),
    ]
    for side, sign in (("left", 1.0), ("right", -1.0)):
        def joint(name):
            return j[f"{side}_{name}"]

        def at(x, y, z):
            return (sign * x, y, z)

        parts += [
            _Part("pelvis", "ellipsoid", at(0.068, -0.285, -0.060), radii=(0.085, 0.090, 0.070)),
            _Part("spine3", "ellipsoid", at(0.070, 0.150, 0.050), radii=(0.080, 0.060, 0.052)),
            _Part(f"{side}_collar", "cone", at(0.040, 0.225, -0.020), joint("shoulder"), (0.055, 0.058, 0.0)),
            _Part(f"{side}_shoulder", "cone", joint("shoulder"), joint("elbow"), (0.056, 0.042, 0.0)),
            _Part(f"{side}_elbow", "cone", joint("elbow"), joint("wrist"), (0.040, 0.030, 0.0)),
            _Part(f"{side}_wrist", "ellipsoid", at(0.760, 0.228, -0.032), radii=(0.075, 0.022, 0.045)),
            _Part(f"{side}_hand", "cone", joint("hand"), at(0.880, 0.222, -0.035), (0.030, 0.020, 0.0)),
            _Part(f"{side}_hip", "cone", joint("hip"), joint("knee"), (0.082, 0.055, 0.0)),
            _Part(f"{side}_knee", "cone", joint("knee"), joint("ankle"), (0.052, 0.036, 0.0)),
            _Part(f"{side}_knee", "ellipsoid", at(0.112, -0.830, -0.030), radii=(0.048, 0.100, 0.048)),
            _Part(f"{side}_ankle", "ellipsoid", at(0.118, -1.150, 0.035), radii=(0.045, 0.038, 0.110)),
            _Part(f"{side}_foot", "cone", joint("foot"), at(0.128, -1.168, 0.175), (0.032, 0.024, 0.0)),
        ]
    return parts


def _part_sdf(points, part: _Part):
    """Approximate signed distance (P,) of points (P,3) to one primitive."""
    a = jnp.asarray(part.a)
    if part.kind == "ellipsoid":
        radii = jnp.asarray(part.radii)
        # First-order distance to an ellipsoid: exact on its axes, smooth everywhere.
        k0 = jnp.linalg.norm((points - a) / radii, axis=-1)
        k1 = jnp.linalg.norm((points - a) / radii**2, axis=-1)
        return k0 * (k0 - 1.0) / jnp.maximum(k1, 1e-9)
    b = jnp.asarray(part.b)
    ra, rb = part.radii[0], part.radii[1]
    axis = b - a
    t = jnp.clip((points - a) @ axis / (axis @ axis), 0.0, 1.0)
    closest = a + t[:, None] * axis
    return jnp.linalg.norm(points - closest, axis=-1) - (ra + (rb - ra) * t)


def _smooth_min(a, b, k):
    h = jnp.maximum(k - jnp.abs(a - b), 0.0) / k
    return jnp.minimum(a, b) - h * h * k * 0.25


def _owner_distances(points, parts, blend):
    """Per-joint distance (P,24): the smooth union of the parts each joint owns (inf if none)."""
    columns = [None] * 24
    for part in parts:
        j = JOINT_INDEX[part.owner]
        d = _part_sdf(points, part)
        columns[j] = d if columns[j] is None else _smooth_min(columns[j], d, blend)
    far = jnp.full(points.shape[0], jnp.inf)
    return jnp.stack([far if c is None else c for c in columns], axis=-1)


def _body_sdf(points, parts, blend):
    d = _part_sdf(points, parts[0])
    for part in parts[1:]:
        d = _smooth_min(d, _part_sdf(points, part), blend)
    return d


def _mesh_template(parts, voxel, blend, num_vertices):
    lo = np.array([-0.95, -1.25, -0.22])
    hi = np.array([0.95, 0.62, 0.32])
    shape = np.ceil((hi - lo) / voxel).astype(int) + 1
    axes = [lo[i] + voxel * np.arange(shape[i]) for i in range(3)]
    sdf = jax.jit(lambda p: _body_sdf(p, parts, blend))
    volume = np.empty(tuple(shape), np.float32)
    yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), -1).reshape(-1, 2)
    for i, x in enumerate(axes[0]):
        slab = np.concatenate([np.full((len(yz), 1), x), yz], axis=1)
        volume[i] = np.asarray(sdf(jnp.asarray(slab, jnp.float32))).reshape(shape[1], shape[2])
    verts, faces, _, _ = marching_cubes(volume, level=0.0, spacing=(voxel,) * 3)
    # scikit-image winds triangles with normals pointing down the gradient (into the body).
    mesh = trimesh.Trimesh(verts + lo, faces[:, ::-1], process=True)
    mesh = max(mesh.split(only_watertight=False), key=lambda m: len(m.faces))
    target_faces = 2 * num_vertices - 4
    mesh = mesh.simplify_quadric_decimation(face_count=target_faces)
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    mesh.fix_normals()
    vertices = _relax_on_surface(np.asarray(mesh.vertices), np.asarray(mesh.faces), sdf_value_and_grad(parts, blend))
    return trimesh.Trimesh(vertices, mesh.faces, process=False)


def sdf_value_and_grad(parts, blend, step=1e-3):
    """points (P,3) -> (sdf (P,), gradient (P,3)) of the template's implicit surface.

    The gradient is a central difference: the field is smooth on the centimetre scale, and
    XLA compiles the reverse-mode graph of a 40-primitive smooth union very slowly."""
    offsets = jnp.concatenate([jnp.zeros((1, 3)), step * jnp.eye(3), -step * jnp.eye(3)])

    def value_and_grad(points):
        values = _body_sdf((points[None] + offsets[:, None]).reshape(-1, 3), parts, blend)
        values = values.reshape(7, -1)
        return values[0], ((values[1:4] - values[4:7]) / (2 * step)).T

    return value_and_grad


def _relax_on_surface(vertices, faces, sdf_and_grad, iterations=15, step=0.5):
    """Evens out triangle shapes: each vertex moves towards the mean of its neighbours within
    its tangent plane, then back onto the implicit surface along the SDF gradient.

    Quadric decimation leaves long slivers along the limbs, and slivers that cross a joint's
    blend zone are the first triangles to turn inside out under skinning."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.unique(np.sort(np.concatenate([edges, edges[:, ::-1]]), axis=1), axis=0)
    source = jnp.asarray(np.concatenate([edges[:, 0], edges[:, 1]]))
    target = jnp.asarray(np.concatenate([edges[:, 1], edges[:, 0]]))
    n = len(vertices)
    degree = jax.ops.segment_sum(jnp.ones_like(source, jnp.float32), source, n)[:, None]

    def project(x):
        value, grad = sdf_and_grad(x)
        return x - value[:, None] * grad / jnp.maximum(jnp.sum(grad**2, -1, keepdims=True), 1e-12)

    def relax(_, x):
        _, grad = sdf_and_grad(x)
        normal = grad / jnp.maximum(jnp.linalg.norm(grad, axis=-1, keepdims=True), 1e-12)
        move = jax.ops.segment_sum(x[target], source, n) / degree - x
        move = move - jnp.sum(move * normal, -1, keepdims=True) * normal
        return project(project(x + step * move))

    relaxed = jax.jit(lambda x: jax.lax.fori_loop(0, iterations, relax, x))
    return np.asarray(relaxed(jnp.asarray(vertices, jnp.float32)), np.float64)


def _cotangent_laplacian(vertices, faces):
    """Cotangent stiffness matrix L (N,N, positive semi-definite) and lumped mass M (N,)."""
    n = len(vertices)
    tri = vertices[faces]
    rows, cols, vals = [], [], []
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    for k in range(3):
        i, j, o = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3], faces[:, k]
        u = vertices[i] - vertices[o]
        v = vertices[j] - vertices[o]
        cot = np.einsum("ij,ij->i", u, v) / np.maximum(np.linalg.norm(np.cross(u, v), axis=1), 1e-12)
        cot = np.clip(cot, -10.0, 10.0) * 0.5
        rows += [i, j, i, j]
        cols += [j, i, i, j]
        vals += [-cot, -cot, cot, cot]
    stiffness = scipy.sparse.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    ).tocsc()
    mass = np.bincount(faces.reshape(-1), np.repeat(area / 3.0, 3), minlength=n)
    return stiffness, mass


def _skinning_weights(vertices, faces, parts, sharpness, diffusion):
    owner_distances = jax.jit(lambda p: _owner_distances(p, parts, 0.01))
    owner = np.asarray(owner_distances(jnp.asarray(vertices, jnp.float32)))
    logits = -owner / sharpness
    logits -= logits.max(axis=1, keepdims=True)
    hard = np.exp(logits)
    hard /= hard.sum(axis=1, keepdims=True)
    # Heat diffusion along the surface blends neighbouring parts over about `diffusion` metres,
    # and, unlike a blend in space, never leaks across a gap (one thigh into the other).
    stiffness, mass = _cotangent_laplacian(vertices, faces)
    system = scipy.sparse.diags(mass) + diffusion**2 * stiffness
    weights = scipy.sparse.linalg.splu(system.tocsc()).solve(mass[:, None] * hard)
    weights = np.clip(weights, 0.0, None)
    weights[weights < 1e-3] = 0.0
    return weights / weights.sum(axis=1, keepdims=True)


def _joint_regressor(vertices, joints, neighbours=60):
    """(24,N) non-negative rows summing to 1 with J_regressor @ vertices == joints.

    Each row is the weighting of the joint's nearest vertices closest to uniform that
    reproduces the joint exactly (a small quadratic programme per joint).
    """
    regressor = np.zeros((len(joints), len(vertices)))
    for j, joint in enumerate(joints):
        order = np.argsort(np.linalg.norm(vertices - joint, axis=1))
        for count in (neighbours, 2 * neighbours, 4 * neighbours):
            ids = order[:count]
            local = vertices[ids]
            constraint = np.vstack([local.T, np.ones(count)])
            target = np.append(joint, 1.0)
            uniform = np.full(count, 1.0 / count)
            result = scipy.optimize.minimize(
                lambda w: 0.5 * np.sum((w - uniform) ** 2),
                uniform,
                jac=lambda w: w - uniform,
                constraints=[{"type": "eq", "fun": lambda w: constraint @ w - target, "jac": lambda w: constraint}],
                bounds=[(0.0, None)] * count,
                method="SLSQP",
                options={"ftol": 1e-15, "maxiter": 500},
            )
            w = np.clip(result.x, 0.0, None)
            if np.abs(local.T @ w - joint).max() < 1e-7 and abs(w.sum() - 1) < 1e-9:
                break
        else:
            raise RuntimeError(f"no exact joint regressor for joint {SMPL_JOINT_NAMES[j]}")
        regressor[j, ids] = w
    return regressor


def _shape_directions(vertices, normals, weights, joints):
    """(N,3,10) smooth shape directions: overall size, height, width, depth, then normal
    offsets of belly, chest, hips and buttocks, thighs, upper arms, calves (1 cm per unit)."""
    centre = joints[JOINT_INDEX["pelvis"]]
    offset = vertices - centre
    region = lambda *names: sum(weights[:, JOINT_INDEX[n]] for n in names)  # noqa: E731
    directions = [
        0.03 * offset,
        0.03 * offset * np.array([0.0, 1.0, 0.0]),
        0.03 * offset * np.array([1.0, 0.0, 0.0]),
        0.03 * offset * np.array([0.0, 0.0, 1.0]),
        0.01 * normals * region("spine1")[:, None],
        0.01 * normals * region("spine3")[:, None],
        0.01 * normals * region("pelvis")[:, None],
        0.01 * normals * region("left_hip", "right_hip")[:, None],
        0.01 * normals * region("left_shoulder", "right_shoulder")[:, None],
        0.01 * normals * region("left_knee", "right_knee")[:, None],
    ]
    return np.stack(directions, axis=-1)


def _uv_atlas(vertices, faces, pack_resolution):
    atlas = xatlas.Atlas()
    atlas.add_mesh(vertices.astype(np.float32), faces.astype(np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution = pack_resolution
    pack.padding = max(2, pack_resolution // 128)
    pack.bilinear = True
    pack.blockAlign = False
    chart = xatlas.ChartOptions()
    atlas.generate(chart_options=chart, pack_options=pack)
    uv_to_vertex, faces_uv, verts_uv = atlas[0]
    return layout_from_uv_to_vertex(
        verts_uv, faces_uv.astype(np.int64), uv_to_vertex.astype(np.int64), len(vertices),
        source="capsule body atlas",
    )


def capsule_body(
    num_vertices: int = 7000,
    *,
    voxel_size: float = 0.005,
    uv_pack_resolution: int = 512,
) -> tuple[BodyModel, UVLayout]:
    """Builds the capsule body: a BodyModel with about `num_vertices` vertices, 24 SMPL
    joints, 10 shape directions and zero pose correctives, and its UV layout."""
    if num_vertices < 500:
        raise ValueError(f"capsule_body: num_vertices must be at least 500, got {num_vertices}")
    parts = _parts()
    mesh = _mesh_template(parts, voxel_size, 0.02, num_vertices)
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    joints = capsule_joints()
    weights = _skinning_weights(vertices, faces, parts, sharpness=0.01, diffusion=0.06)
    regressor = _joint_regressor(vertices, joints)
    normals = np.asarray(mesh.vertex_normals)
    model = make_body_model(
        v_template=vertices,
        shapedirs=_shape_directions(vertices, normals, weights, joints),
        posedirs=None,
        J_regressor=regressor,
        lbs_weights=weights,
        faces=faces,
        parents=SMPL_PARENTS,
        source="capsule body",
    )
    return model, _uv_atlas(vertices, faces, uv_pack_resolution)
