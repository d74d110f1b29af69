"""Converts the MakeHuman body packaged by `anny` into the built-in SMPL-format body.

    python -m pip install -e '.[convert]'       # anny (and torch with it), pymeshlab
    python tools/convert_anny.py                                  # the default body, 6890 vertices
    python tools/convert_anny.py --vertices 2500 \
        --out autoavatar_jax/body/assets/makehuman_male_2500.npz   # a coarse copy for quick runs

The package never imports this script, anny, torch or pymeshlab: it reads only the `.npz`
written here. What the conversion does, in order:

1. Shapes. anny's phenotype blend shapes give the rest surface and the 104 bone heads of a
   phenotype (gender, age, muscle, weight, height, proportions in [0,1]). The subject's
   phenotype is the template; `--samples` random male adults around it span the shape space.
2. Surface. anny's default topology is closed (eye sockets and mouth already sealed) but
   carries the two eyeballs and a 226-vertex shell inside the mouth as separate components:
   only the body's is kept.
3. Rest pose. MakeHuman stands in an A-pose, elbows bent forward. Each shape is reposed by
   linear blend skinning of its own 104-bone rig into SMPL's: upper arms turned to
   `--arm-angle` below horizontal, forearms straightened along them. Then the axes become
   SMPL's (y up, facing +z; anny is z up, facing -y).
4. Decimation to about SMPL's 6890 vertices, by texture-aware quadric edge collapse
   (pymeshlab), which keeps the asset's own UV atlas and its seams. Every shape's surface is
   carried to the new vertices through their closest points on the full-resolution template.
5. SMPL's 24 joints. Each SMPL joint owns a group of anny bones (`JOINT_BONES`) and sits at
   the head of the group's first bone (the mean of several heads for the hand and the foot).
   Skinning weights are the sums of each group's weights, carried like the surface.
6. The joint regressor: per joint, weights over its nearest template vertices that sum to 1
   and give the template's joint exactly, fitted by least squares over the sampled shapes
   (`fit_regressor`), so that it follows shape as SMPL's J_regressor does; shapes held out of
   the fit measure how well.
7. Shape directions: the principal components of the sampled shapes' offsets from the
   template, scaled so that a unit coefficient is one standard deviation of the samples.

The `.npz` records the conversion's own errors (regressor residuals, the shape variance that
the directions explain, the decimation's distance to the full-resolution surface) under
`report_*`; benchmarks/body_report.py prints them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from autoavatar_jax import files  # noqa: E402
from autoavatar_jax.body.model import SMPL_JOINT_NAMES, SMPL_PARENTS  # noqa: E402

DEFAULT_OUT = REPO / "autoavatar_jax" / "body" / "assets" / "makehuman_male_6890.npz"

# The subject, in anny's phenotype parameters (gender 0 is male, 1 female): an adult man of
# DFaust 50002's stocky build, 1.75 m.
SUBJECT_PHENOTYPE = dict(gender=0.0, age=0.55, muscle=0.65, weight=0.65, height=0.5, proportions=0.5)
# The shape space around him: men of any adult age, build, height and proportions.
SAMPLE_RANGES = dict(
    gender=(0.0, 0.25), age=(0.45, 0.85), muscle=(0.0, 1.0), weight=(0.0, 1.0), height=(0.0, 1.0),
    proportions=(0.0, 1.0),
)

_TOES = [f"toe{t}-{s}" for t in range(1, 6) for s in range(1, 4) if not (t == 1 and s == 3)]
_FINGERS = [f"finger{f}-{s}" for f in range(1, 6) for s in range(1, 4)]
_METACARPALS = [f"metacarpal{m}" for m in range(1, 5)]


def _sided(names, side):
    return [f"{name}.{side}" for name in names]


def joint_bones() -> dict[str, list[str]]:
    """Each SMPL joint's anny bones; the first one's head is the joint (but see JOINT_HEADS).
    Every bone of anny's default rig is in exactly one group; the head group takes the
    face, eyes, jaw and tongue."""
    groups = {
        "pelvis": ["root", "spine05", "pelvis.L", "pelvis.R"],
        "spine1": ["spine04", "spine03"],
        "spine2": ["spine02"],
        "spine3": ["spine01"],
        "neck": ["neck01", "neck02", "neck03"],
        "head": ["head", "eye.L", "eye.R"],
    }
    for side, smpl_side in (("L", "left"), ("R", "right")):
        groups |= {
            f"{smpl_side}_hip": _sided(["upperleg01", "upperleg02"], side),
            f"{smpl_side}_knee": _sided(["lowerleg01", "lowerleg02"], side),
            f"{smpl_side}_ankle": _sided(["foot"], side),
            f"{smpl_side}_foot": _sided(_TOES, side),
            f"{smpl_side}_collar": _sided(["clavicle", "shoulder01"], side),
            f"{smpl_side}_shoulder": _sided(["upperarm01", "upperarm02"], side),
            f"{smpl_side}_elbow": _sided(["lowerarm01", "lowerarm02"], side),
            f"{smpl_side}_wrist": _sided(["wrist", *_METACARPALS], side),
            f"{smpl_side}_hand": _sided(_FINGERS, side),
        }
    return groups


def joint_heads() -> dict[str, list[str]]:
    """The bones whose mean head places each joint: the group's first bone, except the hand
    (at the knuckles of the four fingers) and the foot (at the toes' roots)."""
    heads = {name: bones[:1] for name, bones in joint_bones().items()}
    for side, smpl_side in (("L", "left"), ("R", "right")):
        heads[f"{smpl_side}_hand"] = _sided([f"finger{f}-1" for f in range(2, 6)], side)
        heads[f"{smpl_side}_foot"] = _sided([f"toe{t}-1" for t in range(1, 6)], side)
    return heads


def load_anny(samples: int, seed: int):
    """anny's rest surfaces and bone heads of the subject (index 0) and `samples` shapes."""
    import anny
    import torch

    model = anny.Anny(phenotype_blendshapes="original")
    labels = list(model.phenotype_labels)
    rng = np.random.default_rng(seed)
    subject = np.array([[SUBJECT_PHENOTYPE[label] for label in labels]])
    drawn = np.stack([rng.uniform(*SAMPLE_RANGES[label], samples) for label in labels], axis=1)
    phenotypes = np.concatenate([subject, drawn])
    with torch.no_grad():
        parameters = torch.as_tensor(phenotypes, dtype=model.dtype)
        none = torch.zeros(len(phenotypes), 0, dtype=model.dtype)
        coefficients = model._get_phenotype_blendshape_coefficients(parameters, none, none)
        vertices = model.get_rest_vertices(coefficients).numpy()
        heads = model.template_bone_heads[None] + torch.einsum(
            "sk,kbc->sbc", coefficients, model.bone_heads_blendshapes
        )
    weights = np.zeros((vertices.shape[1], len(model.bone_labels)))
    rows = np.arange(vertices.shape[1])[:, None]
    np.add.at(weights, (rows, model.vertex_bone_indices.numpy()), model.vertex_bone_weights.numpy())
    return dict(
        phenotype_labels=labels,
        phenotypes=phenotypes,
        vertices=vertices.astype(np.float64),
        heads=heads.numpy().astype(np.float64),
        faces=model.faces.numpy().astype(np.int64),
        uv=model.texture_coordinates.numpy().astype(np.float64),
        faces_uv=model.face_texture_coordinate_indices.numpy().astype(np.int64),
        weights=weights,
        bone_labels=list(model.bone_labels),
        bone_parents=list(model.bone_parents),
        version=anny.models.model_data.ANNY_VERSION,
    )


def body_component(faces: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The largest connected component of faces (F,3): (its vertex ids (N',), its faces (F',3)
    indexing them, which of the F faces it keeps (F,) bool)."""
    labels = trimesh.graph.connected_component_labels(trimesh.graph.face_adjacency(faces), len(faces))
    largest = np.bincount(labels).argmax()
    kept_faces = faces[labels == largest]
    kept = np.unique(kept_faces)
    remap = np.full(num_vertices, -1)
    remap[kept] = np.arange(len(kept))
    return kept, remap[kept_faces], labels == largest


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3,3) taking direction a to direction b; for opposite directions,
    a half turn about an axis perpendicular to a (every such axis is as small)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12 and c > 0:
        return np.eye(3)
    if s < 1e-12:
        # The cross product with the basis direction least along a is far from zero.
        perpendicular = np.cross(a, np.eye(3)[np.argmin(np.abs(a))])
        k = perpendicular / np.linalg.norm(perpendicular)
        return 2.0 * np.outer(k, k) - np.eye(3)
    k = axis / s
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * cross + (1 - c) * cross @ cross


def repose(vertices, heads, weights, bone_labels, parents, arm_angle_deg):
    """Linear blend skinning of one anny shape into SMPL's rest pose (anny's axes).

    vertices (V,3), heads (B,3), weights (V,B) -> (posed vertices (V,3), posed heads (B,3)).
    Each upper arm turns so that shoulder -> elbow points out and `arm_angle_deg` down; each
    forearm then turns to continue it, which straightens the elbow."""
    index = {name: i for i, name in enumerate(bone_labels)}
    angle = np.radians(arm_angle_deg)
    local = {}
    for side, sign in (("L", 1.0), ("R", -1.0)):
        target = np.array([sign * np.cos(angle), 0.0, -np.sin(angle)])
        shoulder, elbow, wrist = (index[f"{b}.{side}"] for b in ("upperarm01", "lowerarm01", "wrist"))
        upper = _rotation_between(heads[elbow] - heads[shoulder], target)
        local[shoulder] = upper
        # The elbow turns in the upper arm's rest frame, before the shoulder's rotation.
        local[elbow] = _rotation_between(heads[wrist] - heads[elbow], upper.T @ target)
    transforms = np.zeros((len(bone_labels), 3, 4))
    for b, parent in enumerate(parents):
        rotation = local.get(b, np.eye(3))
        own = np.concatenate([rotation, (heads[b] - rotation @ heads[b])[:, None]], axis=1)
        if parent < 0:
            transforms[b] = own
        else:
            p = transforms[parent]
            transforms[b] = np.concatenate([p[:, :3] @ own[:, :3], (p[:, :3] @ own[:, 3] + p[:, 3])[:, None]], 1)
    posed_heads = np.array([
        heads[b] if parent < 0 else transforms[parent][:, :3] @ heads[b] + transforms[parent][:, 3]
        for b, parent in enumerate(parents)
    ])
    blended = np.einsum("vb,bij->vij", weights, transforms)
    posed = np.einsum("vij,vj->vi", blended[:, :, :3], vertices) + blended[:, :, 3]
    return posed, posed_heads


def to_smpl_axes(points: np.ndarray) -> np.ndarray:
    """anny (z up, facing -y) -> SMPL (y up, facing +z), the subject's left on +x in both."""
    return np.stack([points[..., 0], points[..., 2], -points[..., 1]], axis=-1)


def decimate(vertices, faces, uv, faces_uv, target_vertices):
    """Texture-aware quadric decimation. -> (vertices (N,3), faces (F,3), corner UVs (F,3,2))."""
    import tempfile

    import pymeshlab

    # MeshLab counts a corner's UV only with a texture behind it, which it reads from an OBJ's
    # material; the image itself is never opened.
    meshes = pymeshlab.MeshSet()
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        (folder / "body.mtl").write_text("newmtl body\nmap_Kd body.png\n")
        corners = faces_uv + 1
        lines = ["mtllib body.mtl", *(f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in vertices)]
        lines += [f"vt {u:.9f} {v:.9f}" for u, v in uv]
        lines += ["usemtl body", *(
            f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(faces + 1, corners)
        )]
        (folder / "body.obj").write_text("\n".join(lines) + "\n")
        meshes.load_new_mesh(str(folder / "body.obj"))
    # A closed genus-0 surface has F = 2 V - 4.
    meshes.meshing_decimation_quadric_edge_collapse_with_texture(
        targetfacenum=2 * target_vertices - 4, qualitythr=0.5, extratcoordw=1.0, optimalplacement=True,
        preservenormal=True,
    )
    meshes.meshing_remove_unreferenced_vertices()
    out = meshes.current_mesh()
    new_faces = out.face_matrix().astype(np.int64)
    return out.vertex_matrix().astype(np.float64), new_faces, out.wedge_tex_coord_matrix().reshape(-1, 3, 2)


def uv_layout_arrays(faces, corner_uv):
    """Corner UVs (F,3,2) -> (verts_uv (M,2), faces_uv (F,3), uv_to_vertex (M,)): one UV vertex
    per distinct (mesh vertex, UV) pair, so seams give a vertex several."""
    keys = np.concatenate([faces.reshape(-1, 1).astype(np.float64), np.round(corner_uv.reshape(-1, 2), 7)], 1)
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    return unique[:, 1:], inverse.reshape(-1, 3), unique[:, 0].astype(np.int64)


def fit_regressor(vertices, joints, neighbours, ridge, held_out):
    """(J,N) rows summing to 1 that reproduce the template's joints exactly and follow shape.

    vertices (S,N,3) and joints (S,J,3) of S shapes, the template first. Each joint combines
    its `neighbours` nearest template vertices with signed weights: ridge-regularised least
    squares over the shapes but the last `held_out`, under the equality constraints that the
    weights sum to 1 and give the template's joint. Non-negative weights (a convex hull of
    nearby skin) miss joints that MakeHuman's proportions slide along a limb by centimetres.
    -> (regressor, residual (S,J) in metres, fitted (S,) bool: the shapes it was fitted on)."""
    num_shapes, num_vertices, _ = vertices.shape
    fitted = np.arange(num_shapes) < num_shapes - held_out
    regressor = np.zeros((joints.shape[1], num_vertices))
    for j in range(joints.shape[1]):
        ids = np.argsort(np.linalg.norm(vertices[0] - joints[0, j], axis=1))[:neighbours]
        design = vertices[fitted][:, ids, :].transpose(0, 2, 1).reshape(-1, neighbours)
        target = joints[fitted, j, :].reshape(-1)
        constraints = np.vstack([vertices[0, ids].T, np.ones(neighbours)])
        kkt = np.block([
            [design.T @ design + ridge * np.eye(neighbours), constraints.T],
            [constraints, np.zeros((4, 4))],
        ])
        rhs = np.concatenate([design.T @ target, joints[0, j], [1.0]])
        regressor[j, ids] = np.linalg.solve(kkt, rhs)[:neighbours]
    residual = np.linalg.norm(np.einsum("jn,snc->sjc", regressor, vertices) - joints, axis=-1)
    return regressor, residual, fitted


def convert(samples, seed, target_vertices, arm_angle_deg, num_betas, neighbours, ridge, held_out):
    """The converted body's arrays (the .npz's fields), `report` a JSON string of its errors."""
    started = time.time()
    asset = load_anny(samples, seed)
    print(f"anny {asset['version']}: {asset['vertices'].shape[1]} vertices, {len(asset['bone_labels'])} bones, "
          f"{samples} sampled shapes ({time.time() - started:.0f} s)", flush=True)
    kept, faces, kept_faces = body_component(asset["faces"], asset["vertices"].shape[1])
    weights = asset["weights"][kept]
    posed = []
    posed_heads = []
    for vertices, heads in zip(asset["vertices"], asset["heads"]):
        v, h = repose(vertices[kept], heads, weights, asset["bone_labels"], asset["bone_parents"], arm_angle_deg)
        posed.append(to_smpl_axes(v))
        posed_heads.append(to_smpl_axes(h))
    posed = np.stack(posed)
    posed_heads = np.stack(posed_heads)

    full = trimesh.Trimesh(posed[0], faces, process=False)
    new_vertices, new_faces, corner_uv = decimate(
        posed[0], faces, asset["uv"], asset["faces_uv"][kept_faces], target_vertices
    )
    closest, distance, face_index = trimesh.proximity.closest_point(full, new_vertices)
    barycentric = trimesh.triangles.points_to_barycentric(full.triangles[face_index], closest)
    offset = new_vertices - closest

    def carry(per_vertex):
        """Full-resolution per-vertex values (..., V, C) -> at the decimated vertices."""
        return np.einsum("nk,...nkc->...nc", barycentric, per_vertex[..., faces[face_index], :])

    shapes = carry(posed) + offset
    bones = joint_bones()
    index = {name: i for i, name in enumerate(asset["bone_labels"])}
    grouped = sorted(b for names in bones.values() for b in names)
    if grouped != sorted(asset["bone_labels"]):
        raise ValueError(
            "anny's rig and JOINT_BONES disagree: ungrouped "
            f"{sorted(set(asset['bone_labels']) - set(grouped))}, unknown {sorted(set(grouped) - set(index))}"
        )
    merged = np.stack([weights[:, [index[b] for b in bones[name]]].sum(1) for name in SMPL_JOINT_NAMES], 1)
    lbs_weights = np.clip(carry(merged), 0.0, None)
    lbs_weights /= lbs_weights.sum(1, keepdims=True)
    heads = joint_heads()
    joints = np.stack(
        [posed_heads[:, [index[b] for b in heads[name]]].mean(1) for name in SMPL_JOINT_NAMES], axis=1
    )
    regressor, residual, fitted = fit_regressor(shapes, joints, neighbours, ridge, held_out)

    offsets = (shapes[1:] - shapes[:1]).reshape(samples, -1)
    _, singular, components = np.linalg.svd(offsets, full_matrices=False)
    std = singular / np.sqrt(samples)
    shapedirs = (components[:num_betas] * std[:num_betas, None]).T.reshape(-1, 3, num_betas)
    explained = np.cumsum(singular**2) / np.sum(singular**2)
    betas = offsets @ components[:num_betas].T / std[:num_betas]
    reconstruction = np.linalg.norm(
        (offsets - (betas * std[:num_betas]) @ components[:num_betas]).reshape(samples, -1, 3), axis=-1
    )

    verts_uv, faces_uv, uv_to_vertex = uv_layout_arrays(new_faces, corner_uv)
    report = dict(
        asset=f"anny {asset['version']} (MakeHuman, CC0 assets; anny code Apache-2.0)",
        subject_phenotype=SUBJECT_PHENOTYPE,
        sample_ranges=SAMPLE_RANGES,
        samples=samples,
        seed=seed,
        arm_angle_deg=arm_angle_deg,
        full_resolution_vertices=int(len(kept)),
        vertices=int(len(new_vertices)),
        faces=int(len(new_faces)),
        uv_vertices=int(len(verts_uv)),
        decimation_distance_mm=dict(median=float(np.median(distance) * 1e3), max=float(distance.max() * 1e3)),
        regressor_template_error_mm=float(residual[0].max() * 1e3),
        regressor_fitted_shapes_error_mm=dict(
            median=float(np.median(residual[fitted]) * 1e3), max=float(residual[fitted].max() * 1e3)
        ),
        regressor_held_out_shapes_error_mm=dict(
            median=float(np.median(residual[~fitted]) * 1e3), max=float(residual[~fitted].max() * 1e3)
        ),
        regressor_joint_held_out_max_mm={
            name: float(residual[~fitted, j].max() * 1e3) for j, name in enumerate(SMPL_JOINT_NAMES)
        },
        shape_variance_explained=float(explained[num_betas - 1]),
        shape_reconstruction_error_mm=dict(
            median=float(np.median(reconstruction) * 1e3), max=float(reconstruction.max() * 1e3)
        ),
        height_m=float(np.ptp(shapes[0][:, 1])),
        seconds=time.time() - started,
    )
    return dict(
        v_template=shapes[0].astype(np.float32),
        faces=new_faces.astype(np.int32),
        shapedirs=shapedirs.astype(np.float32),
        J_regressor=regressor.astype(np.float32),
        lbs_weights=lbs_weights.astype(np.float32),
        parents=np.asarray(SMPL_PARENTS, np.int32),
        joint_names=np.asarray(SMPL_JOINT_NAMES),
        rest_joints=joints[0].astype(np.float32),
        verts_uv=verts_uv.astype(np.float32),
        faces_uv=faces_uv.astype(np.int32),
        uv_to_vertex=uv_to_vertex.astype(np.int32),
        report=np.asarray(json.dumps(report)),
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--samples", type=int, default=256,
                        help="shapes sampled to fit the regressor and the directions")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--vertices", type=int, default=6890, help="vertex count to decimate to")
    parser.add_argument("--arm-angle", type=float, default=5.0, help="upper arms' angle below horizontal, degrees")
    parser.add_argument("--betas", type=int, default=10, help="shape directions kept")
    parser.add_argument("--neighbours", type=int, default=800, help="template vertices each joint regresses from")
    parser.add_argument("--ridge", type=float, default=1e-4, help="the regressor's ridge penalty (m^2)")
    parser.add_argument("--held-out", type=int, default=56, help="sampled shapes kept out of the regressor's fit")
    args = parser.parse_args(argv)
    arrays = convert(
        args.samples, args.seed, args.vertices, args.arm_angle, args.betas, args.neighbours, args.ridge, args.held_out
    )
    files.write_npz(args.out, arrays, compressed=True)
    print(json.dumps(json.loads(str(arrays["report"])), indent=2))
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
