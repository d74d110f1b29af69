"""A synthetic DFaust-like subject, written in exactly the files a DFaust user has.

python -m autoavatar_jax.data.synthetic4d --out DIR [--seed S] [--frames N] [--sequences a,b]
    [--preset smoke|quick|paper] [--set data.frames=none]

The sequences are cut to the configuration's data.frames (--frames), full length when none.

Subject 90001 (male) performs DFaust's 14 motions with oscillator-driven soft tissue
(`softtissue`: bulges along the surface normal of up to a few centimetres in jumps). Its scans
are the deformed surface re-meshed to another topology, with a 4D scanner's 0.3 mm noise, holes
at the armpits, soles and crown, and small detached fragments off the body; its AMASS poses
carry a MoSh-like fitting error, smaller than the tissue's motion where the tissue is soft.
Written under DIR:

  DFaust_67/90001/90001_<sequence>_poses.npz, DFaust_67/90001/shape.npz   (AMASS, z-up)
  scans/90001/<sequence>/<sequence>.<frame:06d>.ply                      (y-up)
  registrations_m.hdf5                                                    (exact surfaces)
  SMPL/synthetic_male.npz, SMPL/synthetic_male.obj                        (body model, UVs)
  animation/90001_dance_poses.npz                                         (unseen motion)
  truth/90001/<sequence>.npz, truth/90001/summary.json                    (generator truth)

Deterministic for a seed; each sequence draws from its own stream, so any subset of
sequences is generated identically. A finished sequence is skipped on re-run; one made with
other settings is made again, and one not asked for is deleted.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import shutil
import sys
import threading
import time
from pathlib import Path

import numpy as np
import scipy.ndimage
import scipy.sparse
import scipy.sparse.csgraph
import trimesh
from scipy.spatial import cKDTree
from tqdm import tqdm

from autoavatar_jax import files
from autoavatar_jax.body.io import save_body_model
from autoavatar_jax.body.model import SMPL_JOINT_NAMES, SMPL_PARENTS, BodyModel, pose_body, vertex_normals
from autoavatar_jax.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from autoavatar_jax.body.synthetic import BUILT_IN_SIZES, synthetic_body
from autoavatar_jax.body.uv import UVLayout, save_obj_uv
from autoavatar_jax.configs import add_config_arguments, config_from_arguments
from autoavatar_jax.data import formats
from autoavatar_jax.data.motions import DEFAULT_LENGTHS, FPS, UNSEEN_MOTIONS, motion
from autoavatar_jax.data.softtissue import default_regions, deform, simulate
from autoavatar_jax.host import available_cores

SUBJECT = "90001"
GENDER = "male"
BODY_NAME = "synthetic_male"
J = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}


@dataclasses.dataclass(frozen=True)
class CaptureSettings:
    """How the simulated capture departs from the truth: the scans' vertex count, noise and
    detached fragments, and the pose fit's joint and root errors (not the preprocessing's
    `data.prepare.PreprocessSettings`)."""

    vertices: int = 12000
    noise_m: float = 0.0003
    fragments: tuple = (1, 3)
    fragment_distance_m: tuple = (0.15, 0.35)
    joint_error_deg: float = 0.3
    root_error_m: float = 0.001


@dataclasses.dataclass(frozen=True)
class ScanTopology:
    """A re-meshing of the template: scan vertex i lies at barycentric (S,3) coordinates of
    template face face_index (S,); faces (F',3) connect scan vertices, holes already cut."""

    face_index: np.ndarray
    barycentric: np.ndarray
    faces: np.ndarray

    def place(self, template_faces: np.ndarray, surface: np.ndarray) -> np.ndarray:
        """Scan vertices (S,3) on a deformed template surface (N,3)."""
        corners = surface[template_faces[self.face_index]]
        return np.einsum("sk,ska->sa", self.barycentric, corners)


def uniform_remesh(vertices: np.ndarray, faces: np.ndarray, count: int) -> trimesh.Trimesh:
    """About `count` vertices spread evenly over the surface (V,3), (F,3), as a structured-light
    scanner samples it: the surface is subdivided finely, then its vertices are clustered in
    cubes of one size, each connected piece of surface in a cube becoming one vertex at its
    centroid (vertex clustering that keeps apart what does not touch within a cube). A template
    modelled densely at the face and hands (MakeHuman's) would otherwise hand those parts most
    of the scan's vertices, and with them most of every per-vertex error. Where a cube's pieces
    still fold over each other (finger tips, creases), the folded faces are turned to the
    surface's side and those left on an edge with more than two faces, or wound against a
    neighbour, are dropped, so the scan has small holes there, as a real one does, and stays
    consistently wound."""
    surface = trimesh.Trimesh(vertices, faces, process=False)
    # Clusters of a smooth surface hold about 1.3 cube faces of area each.
    cube = float(np.sqrt(1.3 * surface.area / count))
    fine_v, fine_f = trimesh.remesh.subdivide_to_size(vertices, faces, max_edge=cube / 3)
    _, cell = np.unique(np.floor(fine_v / cube).astype(np.int64), axis=0, return_inverse=True)
    cell = cell.ravel()
    # A cluster is a connected piece of the surface within one cube, so parts that pass
    # through the same cube without touching in it (neighbouring fingers, an ear and the
    # scalp) stay apart.
    edges = fine_f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    edges = edges[cell[edges[:, 0]] == cell[edges[:, 1]]]
    within_cube = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(fine_v),) * 2)
    _, cluster = scipy.sparse.csgraph.connected_components(within_cube, directed=False)
    members = np.bincount(cluster)
    centroids = np.zeros((len(members), 3))
    np.add.at(centroids, cluster, fine_v)
    centroids /= members[:, None]
    merged = cluster[fine_f]
    distinct = (merged[:, 0] != merged[:, 1]) & (merged[:, 1] != merged[:, 2]) & (merged[:, 0] != merged[:, 2])
    merged = merged[distinct]
    _, first = np.unique(np.sort(merged, axis=1), axis=0, return_index=True)
    merged = merged[np.sort(first)]
    corners = centroids[merged]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    _, _, nearest_face = trimesh.proximity.closest_point(surface, corners.mean(axis=1))
    folded = np.einsum("fa,fa->f", normals, surface.face_normals[nearest_face]) < 0
    merged[folded] = merged[folded][:, ::-1]
    while len(merged):
        directed = merged[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        _, edge, shared = np.unique(np.sort(directed, axis=1), axis=0, return_inverse=True, return_counts=True)
        _, same_way, repeated = np.unique(directed, axis=0, return_inverse=True, return_counts=True)
        bad = ((shared[edge.ravel()] > 2) | (repeated[same_way.ravel()] > 1)).reshape(-1, 3).any(axis=1)
        if not bad.any():
            break
        merged = merged[~bad]
    return trimesh.Trimesh(centroids, merged, process=False)


def scan_topology(model: BodyModel, vertices: int) -> ScanTopology:
    """Re-meshes the template evenly (`uniform_remesh`, so no vertex or face of the template
    survives) and cuts the holes a scanner leaves at armpits, soles and crown."""
    template = trimesh.Trimesh(np.asarray(model.v_template), np.asarray(model.faces), process=False)
    remeshed = uniform_remesh(template.vertices, template.faces, vertices)
    points, _, face_index = trimesh.proximity.closest_point(template, remeshed.vertices)
    barycentric = trimesh.triangles.points_to_barycentric(template.triangles[face_index], points)
    barycentric = np.clip(barycentric, 0.0, None)
    barycentric /= barycentric.sum(axis=1, keepdims=True)

    joints = np.asarray(model.rest_joints())
    centroids = remeshed.triangles_center
    normals = remeshed.face_normals
    holes = np.zeros(len(centroids), bool)
    for side in ("left", "right"):
        armpit = joints[J[f"{side}_shoulder"]] + np.array([0.0, -0.07, 0.0])
        holes |= np.linalg.norm(centroids - armpit, axis=1) < 0.045
        ankle = joints[J[f"{side}_ankle"]]
        holes |= (centroids[:, 1] < ankle[1] - 0.06) & (normals[:, 1] < -0.7)
    crown = remeshed.vertices[:, 1].max()
    holes |= (centroids[:, 1] > crown - 0.02) & (normals[:, 1] > 0.7)
    kept = remeshed.faces[~holes]
    used = np.unique(kept)
    remap = np.full(len(remeshed.vertices), -1)
    remap[used] = np.arange(len(used))
    return ScanTopology(face_index[used], barycentric[used], remap[kept])


def _fragments(rng, body: np.ndarray, tree: cKDTree, settings: CaptureSettings):
    """Small detached blobs (vertices, faces) at least fragment_distance_m[0] from the body."""
    vertices, faces = [], []
    offset = 0
    for _ in range(rng.integers(settings.fragments[0], settings.fragments[1] + 1)):
        for _attempt in range(50):
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            centre = body[rng.integers(len(body))] + direction * rng.uniform(*settings.fragment_distance_m)
            if tree.query(centre)[0] >= settings.fragment_distance_m[0]:
                break
        blob = trimesh.creation.icosphere(subdivisions=1, radius=rng.uniform(0.01, 0.03))
        vertices.append(blob.vertices + centre)
        faces.append(blob.faces + offset)
        offset += len(blob.vertices)
    return np.concatenate(vertices), np.concatenate(faces)


def _smooth_noise(rng, shape, sigma_frames, std):
    """Temporally correlated Gaussian noise with the given per-sample std, shape (T,...)."""
    noise = scipy.ndimage.gaussian_filter1d(rng.normal(size=shape), sigma_frames, axis=0, mode="wrap")
    return noise * std / max(noise.std(), 1e-12)


def fitted_poses(rng, poses, settings: CaptureSettings, parents=SMPL_PARENTS) -> np.ndarray:
    """MoSh-like fits (T,75): every bone's world orientation is off by a slowly varying error of
    about joint_error_deg, the root by about root_error_m.

    The error is drawn per bone in the world, not per joint angle: a fit to markers places each
    limb segment independently, so the errors of a chain compensate instead of adding up along
    it (independent 1.5 degree joint-angle errors would put the hands 5 cm off). Each local
    joint rotation is then off by about sqrt(2) x joint_error_deg.
    """
    t = len(poses)
    local = np.asarray(axis_angle_to_matrix(poses[:, 3:].reshape(t, 24, 3)), np.float64)
    world = [local[:, 0]]
    for j in range(1, 24):
        world.append(world[parents[j]] @ local[:, j])
    world = np.stack(world, axis=1)
    error = _smooth_noise(rng, (t, 24, 3), 4.0, np.radians(settings.joint_error_deg) / np.sqrt(3))
    fitted_world = np.asarray(axis_angle_to_matrix(error.astype(np.float32)), np.float64) @ world
    fitted_local = np.concatenate(
        [fitted_world[:, :1], np.swapaxes(fitted_world[:, list(parents[1:])], -1, -2) @ fitted_world[:, 1:]], axis=1
    )
    fitted = np.array(poses, np.float64)
    fitted[:, 3:] = np.asarray(matrix_to_axis_angle(fitted_local.astype(np.float32))).reshape(t, 72)
    fitted[:, :3] += _smooth_noise(rng, (t, 3), 4.0, settings.root_error_m / np.sqrt(3))
    return fitted.astype(np.float32)


def _sequence_stream(seed: int, name: str) -> np.random.Generator:
    index = list(DEFAULT_LENGTHS).index(name)
    return np.random.default_rng([seed, index])


def generate_sequence(
    out: Path, name: str, model: BodyModel, topology: ScanTopology, seed: int,
    frames: int | None, settings: CaptureSettings, progress=None,
) -> dict:
    """Writes one DFaust sequence (AMASS file, scans, truth) and returns its statistics."""
    rng = _sequence_stream(seed, name)
    true_poses = motion(name, min(frames, DEFAULT_LENGTHS[name]) if frames else None)
    tissue = simulate(model, true_poses, fps=FPS)
    surfaces = deform(model, true_poses, tissue["offsets"])
    fitted = fitted_poses(rng, true_poses, settings)
    root = np.asarray(model.rest_joints())[0]
    poses156, trans = formats.smpl_to_amass_poses(fitted, root)
    formats.write_amass_npz(formats.amass_path(out, SUBJECT, name), poses156, trans, np.zeros(16), GENDER, FPS)

    template_faces = np.asarray(model.faces)
    noise_normal = []
    for frame, surface in enumerate(surfaces):
        scan = topology.place(template_faces, surface)
        noise = rng.normal(scale=settings.noise_m, size=scan.shape)
        corners = surface[template_faces[topology.face_index]]
        face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        face_normals /= np.maximum(np.linalg.norm(face_normals, axis=1, keepdims=True), 1e-12)
        noise_normal.append(np.mean(np.abs(np.einsum("sa,sa->s", noise, face_normals))))
        scan = scan + noise
        blob_v, blob_f = _fragments(rng, surface, cKDTree(surface), settings)
        vertices = np.concatenate([scan, blob_v])
        faces = np.concatenate([topology.faces, blob_f + len(scan)])
        formats.write_scan(formats.scan_path(out, SUBJECT, name, frame), vertices, faces)
        if progress is not None:
            progress.update(1)

    dynamic = np.abs(tissue["dynamic"])
    moving = dynamic.max(axis=0) > 0.002
    stats = {
        "frames": len(true_poses),
        "dynamic_peak_mm": float(1000 * dynamic.max()),
        "dynamic_rms_mm": float(1000 * np.sqrt(np.mean(dynamic[:, moving] ** 2))) if moving.any() else 0.0,
        "offset_peak_mm": float(1000 * np.linalg.norm(tissue["offsets"], axis=-1).max()),
        "noise_normal_mm": float(1000 * np.mean(noise_normal)),
    }
    files.write_npz(
        out / "truth" / SUBJECT / f"{name}.npz",
        dict(
            true_poses=true_poses,
            fitted_poses=fitted,
            region_displacement=tissue["region_displacement"],
            region_names=np.array([r.name for r in default_regions()]),
            static_tissue=tissue["static"],
            dynamic_tissue=tissue["dynamic"],
            registration=surfaces.astype(np.float32),
            stats=np.array(json.dumps(stats)),
        ),
        compressed=True,
    )
    return stats


def error_budget(model: BodyModel, truth) -> dict:
    """Where a sequence's scans depart from its fitted body, along the fitted body's normals:
    truth, a sequence's truth arrays (out/truth/90001/<sequence>.npz). Returns 'fit', 'static',
    'dynamic' (T,N) signed normal components (m) of the pose-fit error (the true pose's body
    less the fitted one), the static tissue and the dynamic tissue, each posed by the true
    pose; the scan noise is per scan vertex, in the sequence's stats ('noise_normal_mm')."""
    true_poses, fitted = np.asarray(truth["true_poses"]), np.asarray(truth["fitted_poses"])
    rest_normals = np.asarray(vertex_normals(model.v_template, model.faces))
    static = np.asarray(truth["static_tissue"])[..., None] * rest_normals
    dynamic = np.asarray(truth["dynamic_tissue"])[..., None] * rest_normals
    fitted_body, normals = pose_body(model, fitted)
    true_body = deform(model, true_poses, np.zeros_like(static))
    with_static = deform(model, true_poses, static)
    with_tissue = deform(model, true_poses, static + dynamic)
    along = lambda a, b: np.einsum("tna,tna->tn", a - b, normals)  # noqa: E731
    return {"fit": along(true_body, fitted_body), "static": along(with_static, true_body),
            "dynamic": along(with_tissue, with_static)}


def generate_subject(
    out, *, seed: int = 0, frames: int | None = None, sequences=None,
    body: tuple[BodyModel, UVLayout] | None = None, settings: CaptureSettings = CaptureSettings(),
    show_progress: bool = True,
) -> dict:
    """Generates (or completes) the synthetic subject under `out`; returns the summary that
    is also written to out/truth/90001/summary.json. `body` defaults to synthetic_body().
    A sequence made with other settings (or cut short by a kill) is made again from an empty
    scan folder and a sequence not asked for is deleted, so nothing of an earlier run with
    other settings is left behind; the process owns `out` throughout (`files.owned_directory`)."""
    out = Path(out)
    names = list(formats.DFAUST_SEQUENCES) if sequences is None else list(sequences)
    unknown = [n for n in names if n not in formats.DFAUST_SEQUENCES]
    if unknown:
        raise ValueError(f"unknown DFaust sequences {unknown}; valid: {', '.join(formats.DFAUST_SEQUENCES)}")
    if frames is not None and (isinstance(frames, bool) or frames < 1):
        raise ValueError(f"frames must be a positive number of frames per sequence (or None for full length), "
                         f"got {frames}")
    with files.owned_directory(out):
        return _generate_owned(out, seed, frames, names, body, settings, show_progress)


def _generate_owned(out: Path, seed, frames, names, body, settings: CaptureSettings, show_progress: bool) -> dict:
    started = time.perf_counter()
    model, layout = synthetic_body() if body is None else body
    smpl_dir = out / "SMPL"
    smpl_dir.mkdir(parents=True, exist_ok=True)
    save_body_model(model, smpl_dir / f"{BODY_NAME}.npz")
    save_obj_uv(smpl_dir / f"{BODY_NAME}.obj", np.asarray(model.v_template), np.asarray(model.faces), layout)
    formats.write_shape_npz(formats.shape_path(out, SUBJECT), np.zeros(16), GENDER)

    truth_dir = out / "truth" / SUBJECT
    # Round-tripped through JSON so that it compares equal to the record read back from disk.
    settings_record = json.loads(json.dumps({"seed": seed, "frames": frames, "num_vertices": model.num_vertices,
                                             "scan": dataclasses.asdict(settings)}))
    for folder in (out, smpl_dir, truth_dir, out / "animation", Path(formats.shape_path(out, SUBJECT)).parent):
        files.remove_temporaries(folder)
    # The data root holds exactly the sequences asked for: preprocessing reads every one there.
    for name in set(formats.DFAUST_SEQUENCES) - set(names):
        shutil.rmtree(formats.scan_dir(out, SUBJECT, name), ignore_errors=True)
        for leftover in (Path(formats.amass_path(out, SUBJECT, name)), truth_dir / f"{name}.npz",
                         truth_dir / f"{name}.json"):
            leftover.unlink(missing_ok=True)
    todo = [n for n in names if not _finished(truth_dir, n, settings_record)]
    topology = scan_topology(model, settings.vertices) if todo else None
    lengths = {n: min(frames, DEFAULT_LENGTHS[n]) if frames else DEFAULT_LENGTHS[n] for n in todo}

    def make(name: str) -> None:
        (truth_dir / f"{name}.json").unlink(missing_ok=True)
        shutil.rmtree(formats.scan_dir(out, SUBJECT, name), ignore_errors=True)
        generate_sequence(out, name, model, topology, seed, frames, settings, progress)
        files.write_json(truth_dir / f"{name}.json", settings_record, indent=None)

    # Each sequence draws from its own random stream, so threads make the same files in any
    # order; numpy, jax and the file writes release the GIL for most of a sequence's work.
    with tqdm(total=sum(lengths.values()), desc="synthetic scans", unit="scan", disable=not show_progress) as bar, \
            concurrent.futures.ThreadPoolExecutor(_generation_threads(len(todo))) as pool:
        progress = _SharedProgress(bar)
        for made in [pool.submit(make, name) for name in todo]:
            made.result()

    for name in UNSEEN_MOTIONS:
        poses = motion(name, min(frames, DEFAULT_LENGTHS[name]) if frames else None)
        poses156, trans = formats.smpl_to_amass_poses(poses, np.asarray(model.rest_joints())[0])
        formats.write_amass_npz(out / "animation" / f"{SUBJECT}_{name}_poses.npz", poses156, trans, np.zeros(16),
                                GENDER, FPS)

    stats, registrations = {}, {}
    for name in names:
        truth = files.load_npz(truth_dir / f"{name}.npz")
        stats[name] = json.loads(str(truth["stats"]))
        registrations[f"{SUBJECT}_{name}"] = np.transpose(truth["registration"], (1, 2, 0))
    formats.write_registrations(formats.registrations_path(out, GENDER), registrations, np.asarray(model.faces))
    summary = {"subject": SUBJECT, "gender": GENDER, **settings_record, "sequences": stats,
               "seconds": round(time.perf_counter() - started, 2)}
    files.write_json(truth_dir / "summary.json", summary)
    return summary


class _SharedProgress:
    """A progress bar that several threads advance: tqdm's own counter is not locked."""

    def __init__(self, bar):
        self._bar, self._lock = bar, threading.Lock()

    def update(self, n: int = 1) -> None:
        with self._lock:
            self._bar.update(n)


def _generation_threads(sequences: int) -> int:
    """Threads for generating `sequences` sequences: one per available core, at most one a sequence."""
    return max(1, min(available_cores(), sequences))


def _finished(truth_dir: Path, name: str, settings_record: dict) -> bool:
    marker = truth_dir / f"{name}.json"
    if not (marker.exists() and (truth_dir / f"{name}.npz").exists()):
        return False
    try:
        return files.read_json(marker) == settings_record
    except ValueError:
        return False


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m autoavatar_jax.data.synthetic4d", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="data root to write")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=None,
                        help="cap every sequence at N >= 1 frames (data.frames; the preset's by default, "
                             "full length with --set data.frames=none)")
    parser.add_argument("--sequences", type=str, default=None, help="comma-separated subset of the 14 DFaust motions")
    parser.add_argument("--num-vertices", type=int, default=6890, choices=BUILT_IN_SIZES,
                        help="the built-in body's vertex count")
    add_config_arguments(parser)
    args = parser.parse_args(argv)
    sequences = args.sequences.split(",") if args.sequences else None
    try:
        config = config_from_arguments(args, data=dict(frames=args.frames))
        body = synthetic_body(args.num_vertices)
        summary = generate_subject(args.out, seed=args.seed, frames=config.data.frames, sequences=sequences,
                                   body=body)
    except (ValueError, OSError) as error:
        print(f"error: {files.describe_error(error)}", file=sys.stderr)
        return 2
    for name, s in summary["sequences"].items():
        print(f"{name:22s} {s['frames']:4d} frames  soft tissue peak {s['dynamic_peak_mm']:5.1f} mm  "
              f"rms {s['dynamic_rms_mm']:4.1f} mm")
    print(f"wrote {args.out} in {summary['seconds']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
