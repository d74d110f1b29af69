"""The one-off preprocessing cache: fitted poses, simplified scans, ground-truth heights, points.

python -m autoavatar_jax.data.prepare --data-root DIR --subject ID --out CACHE
    [--preset smoke|quick|paper] [--set data.points=N ...] [--split-like 50002] [--workers N] [--force]
    [--quiet]

It reads the configuration's data section and height range (--help lists every field).

For every frame of every sequence of a subject (`formats.load_sequences`):

1. the AMASS fit becomes a y-up pose (75,) and poses the subject's template (LBS), with
   area-weighted vertex normals;
2. the scan is cropped to the posed body's box +- crop_margin_m, quadric-decimated to about
   decimation_vertices vertices, and stripped of vertices farther than outlier_distance_m from
   every body vertex (detached fragments); this "simplified scan" is what evaluation uses;
3. the ground-truth signed height of body vertex i is where the ray v_i + h n_i, h in
   [h_min, h_max], first leaves the simplified scan (inside-to-outside, the crossing the
   model's own height encoder finds), h_max when it is inside throughout, h_min otherwise;
4. `points` surface points are drawn area-weighted on the simplified scan, with face normals.

The cache layout is `data.cache`'s (its module docstring); `data.cache.Cache` reads it.

While a sequence is in progress each finished frame is CACHE/<sequence>/frames/<t:06d>.npz, so
an interrupted run resumes frame by frame. Every file is written to a temporary name in its
folder and moved into place, so a kill leaves only complete files and `.*.tmp` files, which
the next run deletes.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import dataclasses
import functools
import hashlib
import multiprocessing
import os
import shutil
import sys
import time

import jax
import numpy as np
import trimesh
from scipy.spatial import cKDTree
from tqdm import tqdm

import autoavatar_jax
from autoavatar_jax import files
from autoavatar_jax.body.io import bake_betas, load_body_model, save_body_model
from autoavatar_jax.body.model import BodyModel, pose_body
from autoavatar_jax.body.uv import load_uv_layout, save_uv_layout
from autoavatar_jax.configs import ExperimentConfig, add_config_arguments, config_from_arguments, get_config, stale
from autoavatar_jax.data import formats
from autoavatar_jax.data.cache import (
    ARRAY_NAMES,
    BODY_MODEL,
    FRAME_NUMBERS,
    FRAMES_DIR,
    MANIFEST,
    SEQUENCE_MARKER,
    SETTINGS,
    UV_LAYOUT,
    array_path,
    body_digest,
    expected_shapes,
)
from autoavatar_jax.host import available_cores, keep_freed_host_memory

# Fewer frames than this are prepared in this process: a spawned worker's start (its imports,
# seconds) outweighs sharing them (docs/experiments.md, section 4).
PARALLEL_FROM_FRAMES = 100


@dataclasses.dataclass(frozen=True)
class PreprocessSettings:
    """What one frame's preprocessing reads: the configuration's data section
    (`configs.DataConfig`) and the model's height range, searched along vertex normals."""

    h_min: float
    h_max: float
    crop_margin_m: float
    outlier_distance_m: float
    decimation_vertices: int
    points: int

    @classmethod
    def of(cls, config: ExperimentConfig) -> PreprocessSettings:
        data = config.data
        return cls(config.model.h_min, config.model.h_max, data.crop_margin_m, data.outlier_distance_m,
                   data.decimation_vertices, data.points)


# The betas AMASS stores per subject.
AMASS_BETAS = 16


# --- body ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SubjectBody:
    """The subject's body model (its own template), where it came from, and its identity:
    sha256 of the template vertices (N,3) float32 and faces (F,3) int32 bytes."""

    model: BodyModel
    path: str
    gender: str
    betas_baked: int
    sha256: str

    def describe(self) -> dict:
        return {
            "path": self.path,
            "num_vertices": self.model.num_vertices,
            "num_faces": int(self.model.faces.shape[0]),
            "betas_baked": self.betas_baked,
            "sha256": self.sha256,
        }


def load_subject_body(data_root, subject) -> SubjectBody:
    """The body model of ROOT/SMPL for the subject's gender (from its shape.npz), with the
    subject's betas baked into the template when they are non-zero (the first
    min(B_model, 16) of them), so that posing needs no betas."""
    data_root = os.fspath(data_root)
    betas, gender = formats.read_shape_npz(formats.shape_path(data_root, subject))
    path = formats.body_model_paths(data_root, gender).model
    model = load_body_model(path)
    count = min(model.shapedirs.shape[-1], AMASS_BETAS, betas.shape[0])
    baked = count if np.any(betas[:count] != 0) else 0
    if baked:
        model = bake_betas(model, betas[:baked])
    return SubjectBody(model, os.path.abspath(path), gender, baked, body_digest(model))


def sequence_poses(data_root, sequence: formats.Sequence, root_joint) -> np.ndarray:
    """The sequence's fitted poses, y-up, (T,75) float32 (rows `sequence.pose_index` of its
    AMASS file); root_joint (3,) is the template's rest root joint."""
    fit = formats.read_amass_npz(formats.amass_path(data_root, sequence.subject, sequence.source))
    rows = sequence.pose_index
    return formats.amass_to_smpl_poses(fit.poses[rows], fit.trans[rows], root_joint).astype(
        np.float32
    )


# --- one frame -------------------------------------------------------------------------------


def _keep_faces(vertices, faces, keep):
    """The faces where keep (F,) holds, and only the vertices they use, in their old order."""
    faces = faces[keep]
    used, local = np.unique(faces, return_inverse=True)
    return vertices[used], local.reshape(faces.shape)


def _orient_outward(vertices, faces, body_normals, nearest_body) -> np.ndarray:
    """faces (F,3) with every connected piece wound so its normals point away from the body.

    A consistently wound piece is flipped as a whole when its area-weighted normals disagree
    with the nearest body normals; scans with holes are not watertight, so trimesh's volume
    test cannot decide this.
    """
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if not mesh.is_winding_consistent:
        trimesh.repair.fix_winding(mesh)
    faces = np.array(mesh.faces)
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, len(faces))
    nearest = nearest_body(mesh.triangles_center)
    agreement = np.einsum("fa,fa->f", mesh.face_normals, body_normals[nearest]) * mesh.area_faces
    inward = np.bincount(labels, weights=agreement)[labels] < 0
    faces[inward] = faces[inward][:, ::-1]
    return faces


def simplify_scan(
    vertices, faces, body_vertices, body_normals, settings: PreprocessSettings
) -> tuple[np.ndarray, np.ndarray]:
    """The evaluation scan: crop, decimate, drop fragments, orient outward.

    vertices (V,3), faces (F,3) the raw scan; body_vertices, body_normals (N,3) the posed body.
    Returns vertices (V',3) float32 and faces (F',3) int32. Faces with a vertex outside the
    body's box +- crop_margin_m go; a larger scan is quadric-decimated to about
    decimation_vertices vertices; vertices farther than outlier_distance_m from every body
    vertex go with their faces. Raises ValueError when nothing is left.
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    body_vertices = np.asarray(body_vertices, np.float64)
    low = body_vertices.min(axis=0) - settings.crop_margin_m
    high = body_vertices.max(axis=0) + settings.crop_margin_m
    inside = np.all((vertices >= low) & (vertices <= high), axis=1)
    vertices, faces = _keep_faces(vertices, faces, inside[faces].all(axis=1))
    if len(vertices) > settings.decimation_vertices:
        # A closed triangle mesh has about twice as many faces as vertices.
        decimated = trimesh.Trimesh(vertices, faces, process=False).simplify_quadric_decimation(
            face_count=2 * settings.decimation_vertices
        )
        vertices, faces = np.asarray(decimated.vertices), np.asarray(decimated.faces)
    tree = cKDTree(body_vertices)
    distance, _ = tree.query(vertices, distance_upper_bound=settings.outlier_distance_m)
    near = distance <= settings.outlier_distance_m
    vertices, faces = _keep_faces(vertices, faces, near[faces].all(axis=1))
    if len(faces) == 0:
        raise ValueError(
            f"no scan face lies within {settings.crop_margin_m} m of the posed body's box and "
            f"{settings.outlier_distance_m} m of its vertices; do the poses fit this scan?"
        )
    # Rounded first, so heights and points are computed on exactly the mesh that is stored.
    vertices = vertices.astype(np.float32)
    faces = _orient_outward(
        vertices.astype(np.float64), faces, np.asarray(body_normals), lambda x: tree.query(x)[1]
    )
    return vertices, faces.astype(np.int32)


def ray_heights(vertices, faces, body_vertices, body_normals, h_min, h_max) -> np.ndarray:
    """Signed heights (N,) float32 of a surface along the body's normal lines.

    vertices (V,3), faces (F,3) an outward-oriented surface; body_vertices, body_normals (N,3)
    with unit normals. The ray from v_i + h_min n_i along n_i is followed for h_max - h_min;
    the height is h_min plus the distance to its first hit on a face it leaves through
    (dot(n_i, face normal) > 0, where the signed distance goes from negative to positive).
    Without such a hit it is h_max where the line is inside throughout (its first hit, further
    on, is a leaving one: `heights.signed_heights` puts such lines near h_max too) and h_min
    otherwise.
    """
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    directions = np.asarray(body_normals, np.float64)
    origins = np.asarray(body_vertices, np.float64) + h_min * directions
    index_tri, index_ray, locations = mesh.ray.intersects_id(
        origins, directions, multiple_hits=True, return_locations=True
    )
    distance = np.einsum("ka,ka->k", locations - origins[index_ray], directions[index_ray])
    leaving = np.einsum("ka,ka->k", mesh.face_normals[index_tri], directions[index_ray]) > 0
    ahead = distance >= 0
    valid = leaving & ahead & (distance <= h_max - h_min)
    first = np.full(len(origins), np.inf)
    np.minimum.at(first, index_ray[valid], distance[valid])
    nearest = np.full(len(origins), np.inf)
    np.minimum.at(nearest, index_ray[ahead], distance[ahead])
    first_leaves = np.zeros(len(origins), bool)
    at_nearest = ahead & (distance == nearest[index_ray])
    first_leaves[index_ray[at_nearest & leaving]] = True
    inside = ~np.isfinite(first) & first_leaves
    heights = np.where(np.isfinite(first), h_min + first, np.where(inside, h_max, h_min))
    return np.clip(heights, h_min, h_max).astype(np.float32)


def surface_points(vertices, faces, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """`count` points (count,3) float32 drawn area-weighted on the mesh (vertices (V,3), faces
    (F,3)) with their unit face normals (count,3) float32; the same seed gives the same draw."""
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return points.astype(np.float32), mesh.face_normals[face_index].astype(np.float32)


def prepare_frame(
    scan_vertices, scan_faces, body_vertices, body_normals, settings: PreprocessSettings, seed: int
) -> dict[str, np.ndarray]:
    """Everything the cache keeps for one frame.

    scan_vertices (V,3), scan_faces (F,3) the raw scan; body_vertices, body_normals (N,3) the
    posed body. Returns {'scan_vertices': (V',3) float32, 'scan_faces': (F',3) int32 (the
    simplified scan), 'heights': (N,) float32, 'points': (P,3) float32, 'normals': (P,3)
    float32}.
    """
    vertices, faces = simplify_scan(
        scan_vertices, scan_faces, body_vertices, body_normals, settings
    )
    heights = ray_heights(
        vertices, faces, body_vertices, body_normals, settings.h_min, settings.h_max
    )
    points, normals = surface_points(vertices, faces, settings.points, seed)
    return {
        "scan_vertices": vertices,
        "scan_faces": faces,
        "heights": heights,
        "points": points,
        "normals": normals,
    }


def frame_seed(subject: str, source: str, frame_number: int) -> int:
    """The surface-point seed of one scan: fixed by subject, source sequence and frame number,
    so it does not depend on run order, resumption or how a sequence was split at gaps."""
    digest = hashlib.sha256(f"{subject}/{source}/{int(frame_number)}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def _prepare_scan(data_root, sequence, t, body_vertices, body_normals, settings):
    path = formats.scan_path(data_root, sequence.subject, sequence.source, sequence.frames[t])
    where = f"sequence '{sequence.name}' frame {t}"
    try:
        vertices, faces = formats.read_scan(path)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{where}: {e}") from e
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from e
    try:
        arrays = prepare_frame(
            vertices, faces, body_vertices, body_normals, settings,
            frame_seed(sequence.subject, sequence.source, sequence.frames[t]),
        )  # fmt: skip
    except ValueError as e:
        raise ValueError(f"{where} ({path}): {e}") from e
    return arrays


# --- files -----------------------------------------------------------------------------------


def _write_json(path, record) -> None:
    files.write_json(path, record, indent=1)


def _identity(subject, data_root, settings: PreprocessSettings, body: SubjectBody) -> dict:
    return {
        "subject": subject,
        "data_root": data_root,
        "settings": dataclasses.asdict(settings),
        "body_model": body.describe(),
    }


# What a cache is made from: the body model counts by its content hash, not its path.
CACHE_INPUTS = ("subject", "data_root", "settings", "body_model.sha256")


def _delete_cache(out: str) -> None:
    """Empties a cache folder, its settings and manifest last, so that a deletion cut short
    still leaves a folder recognisable (and refused, or deletable with force) as a cache."""
    records = (MANIFEST, SETTINGS)
    for name in os.listdir(out):
        path = os.path.join(out, name)
        if os.path.isdir(path):
            shutil.rmtree(path)
        elif name not in records and name != files.LOCK:
            os.remove(path)
    for name in records:
        if os.path.isfile(os.path.join(out, name)):
            os.remove(os.path.join(out, name))


def _refuse_foreign(out: str) -> None:
    """Refuses a non-empty folder that is not a cache."""
    if os.path.isdir(out) and not any(os.path.isfile(os.path.join(out, n)) for n in (MANIFEST, SETTINGS)):
        others = [n for n in os.listdir(out) if not files.is_temporary(n) and n != files.LOCK]
        if others:
            raise ValueError(
                f"{out} is not empty and holds no {SETTINGS} or {MANIFEST}, so it is not a "
                f"preprocessing cache ({', '.join(sorted(others)[:5])}, ...); pick another --out"
            )


def _open_cache(out: str, identity: dict, force: bool) -> None:
    """Makes `out` this run's cache: one made from other inputs (`configs.stale` over
    CACHE_INPUTS) is refused unless force, which deletes it; a cache of these inputs is kept
    and completed either way; a non-empty folder that is not a cache is refused. Writes
    settings.json."""
    _refuse_foreign(out)
    records = [os.path.join(out, n) for n in (MANIFEST, SETTINGS)]
    differences = [(path, found) for path in records if os.path.isfile(path)
                   if (found := stale(files.read_json(path), identity, CACHE_INPUTS))]
    if differences and force:
        _delete_cache(out)
    elif differences:
        path, found = differences[0]
        raise ValueError(
            f"{out} was prepared with other settings ({os.path.basename(path)}): "
            f"{'; '.join(found)}; pass --force (force=True) to delete it and start over, or "
            "choose another --out"
        )
    os.makedirs(out, exist_ok=True)
    files.remove_temporaries(out)
    if not os.path.isfile(os.path.join(out, SETTINGS)):
        _write_json(os.path.join(out, SETTINGS), identity)


def _sequence_record(sequence: formats.Sequence, identity: dict) -> dict:
    return {
        "frames": sequence.num_frames,
        "source": sequence.source,
        "frame_numbers": sequence.frames.tolist(),
        "settings": identity["settings"],
        "body_sha256": identity["body_model"]["sha256"],
    }


def _finished_stats(cache, sequence, record, num_vertices) -> dict | None:
    """The stats of a sequence whose arrays are all there and were made for `record`, else
    None."""
    marker = os.path.join(cache, sequence.name, SEQUENCE_MARKER)
    if not os.path.isfile(marker):
        return None
    written = files.read_json(marker)
    if any(written.get(key) != value for key, value in record.items()):
        return None
    shapes = expected_shapes(sequence.num_frames, num_vertices, record["settings"]["points"])
    for array in ARRAY_NAMES:
        try:
            files.load_npy(array_path(cache, sequence.name, array), "r", shapes.get(array))
        except (FileNotFoundError, ValueError):
            return None
    return written["stats"]


def _assemble(frames_dir, num_frames, poses) -> dict[str, np.ndarray]:
    frames = []
    for t in range(num_frames):
        frames.append(files.load_npz(_frame_path(frames_dir, t)))
    counts = {key: [len(f[key]) for f in frames] for key in ("scan_vertices", "scan_faces")}
    return {
        "poses": poses,
        "heights": np.stack([f["heights"] for f in frames]),
        "points": np.stack([f["points"] for f in frames]),
        "normals": np.stack([f["normals"] for f in frames]),
        "scan_vertices": np.concatenate([f["scan_vertices"] for f in frames]),
        "scan_vertex_offsets": np.concatenate([[0], np.cumsum(counts["scan_vertices"])]).astype(
            np.int64
        ),
        "scan_faces": np.concatenate([f["scan_faces"] for f in frames]),
        "scan_face_offsets": np.concatenate([[0], np.cumsum(counts["scan_faces"])]).astype(
            np.int64
        ),
    }


def _stats(arrays: dict, h_min: float) -> dict:
    return {
        "heights_at_h_min": float(np.mean(arrays["heights"] <= h_min)),
        "scan_vertices_mean": float(np.mean(np.diff(arrays["scan_vertex_offsets"]))),
        "scan_faces_mean": float(np.mean(np.diff(arrays["scan_face_offsets"]))),
    }


def _prepare_frame_file(data_root, sequence, settings, frames_dir, t, body_vertices, body_normals) -> None:
    """One frame's arrays (`prepare_frame`) into its own file: what a worker process runs."""
    files.write_npz(_frame_path(frames_dir, t),
                    _prepare_scan(data_root, sequence, t, body_vertices, body_normals, settings))


def _prepare_sequence(data_root, cache, sequence, record, body: SubjectBody, settings, bar, pool=None):
    """Computes the missing frames of one sequence (in pool's processes, if any), then writes
    its arrays and marker."""
    folder = os.path.join(cache, sequence.name)
    frames_dir = os.path.join(folder, FRAMES_DIR)
    files.remove_temporaries(folder)
    files.remove_temporaries(frames_dir)
    if not _frames_reusable(frames_dir, record["frame_numbers"]):
        if os.path.isdir(frames_dir):
            shutil.rmtree(frames_dir)
        _write_json(os.path.join(frames_dir, FRAME_NUMBERS), record["frame_numbers"])
    poses = sequence_poses(data_root, sequence, np.asarray(body.model.rest_joints())[0])
    body_vertices, body_normals = (np.asarray(a) for a in pose_body(body.model, poses))
    missing = [t for t in range(sequence.num_frames) if not os.path.isfile(_frame_path(frames_dir, t))]
    prepare = functools.partial(_prepare_frame_file, data_root, sequence, settings, frames_dir)
    mapped = map if pool is None else functools.partial(pool.map, chunksize=4)
    for _ in mapped(prepare, missing, body_vertices[missing], body_normals[missing]):
        bar.update(1)
    arrays = _assemble(frames_dir, sequence.num_frames, poses)
    for name in ARRAY_NAMES:
        files.write_npy(array_path(cache, sequence.name, name), arrays[name])
    stats = _stats(arrays, settings.h_min)
    _write_json(os.path.join(folder, SEQUENCE_MARKER), {**record, "stats": stats})
    shutil.rmtree(frames_dir)
    return stats


def _frame_path(frames_dir, t: int) -> str:
    return os.path.join(frames_dir, f"{t:06d}.npz")


def _frames_reusable(frames_dir, frame_numbers) -> bool:
    """Whether the frame files in `frames_dir` were computed for these scan frame numbers.

    Frame files are named by position, so they belong to a sequence only while its frame numbers
    are the ones recorded next to them; the record is written before any frame file, so files
    without it (e.g. from a deletion cut short) are of unknown origin.
    """
    path = os.path.join(frames_dir, FRAME_NUMBERS)
    return os.path.isfile(path) and files.read_json(path) == frame_numbers


def _done_frames(cache, sequence) -> int:
    frames_dir = os.path.join(cache, sequence.name, FRAMES_DIR)
    if not _frames_reusable(frames_dir, sequence.frames.tolist()):
        return 0
    return sum(os.path.isfile(_frame_path(frames_dir, t)) for t in range(sequence.num_frames))


def _check_pairs(data_root, subject) -> None:
    """Fails on a sequence with a pose file but no scan folder or the reverse.

    `formats.list_sequences` keeps only sequences having both, so an incomplete download would
    otherwise silently shrink the training and evaluation sets.
    """
    prefix, suffix = f"{subject}_", "_poses.npz"
    pose_names = os.listdir(os.path.join(data_root, formats.POSES_DIR, subject))
    posed = {
        n[len(prefix) : -len(suffix)]
        for n in pose_names
        if n.startswith(prefix) and n.endswith(suffix) and len(n) > len(prefix + suffix)
    }
    scans = os.path.join(data_root, formats.SCANS_DIR, subject)
    scanned = {n for n in os.listdir(scans) if os.path.isdir(os.path.join(scans, n))}
    missing = [f"pose file {formats.amass_path(data_root, subject, s)}" for s in scanned - posed]
    missing += [f"scan folder {formats.scan_dir(data_root, subject, s)}" for s in posed - scanned]
    if missing:
        raise FileNotFoundError(
            f"subject {subject}: every sequence needs an AMASS pose file and a scan folder; "
            f"not found: {'; '.join(sorted(missing))}"
        )


def _versions() -> dict:
    return {
        "numpy": np.__version__,
        "jax": jax.__version__,
        "trimesh": trimesh.__version__,
        "autoavatar_jax": autoavatar_jax.__version__,
    }


def _copy_body(data_root, out, body: SubjectBody) -> None:
    """The body model and UV layout into the cache, so that it is all its readers need."""
    if not os.path.isfile(os.path.join(out, BODY_MODEL)):
        save_body_model(body.model, os.path.join(out, BODY_MODEL))
    if not os.path.isfile(os.path.join(out, UV_LAYOUT)):
        uv_path = formats.body_model_paths(data_root, body.gender).uv_template
        save_uv_layout(os.path.join(out, UV_LAYOUT), load_uv_layout(uv_path, body.model.num_vertices))


def prepare_cache(
    data_root, subject, out, config: ExperimentConfig | str = "quick", split_like=None,
    show_progress: bool = True, force: bool = False, workers: int | None = None,
) -> dict:  # fmt: skip
    """Builds (or completes) the preprocessing cache of one subject; returns its manifest.

    data_root: a DFaust + AMASS root (see `formats`); subject e.g. '50002'; out: the cache
    folder; config: an ExperimentConfig or a preset name (`configs.get_config`), whose data
    section and height range (model.h_min, model.h_max) it is prepared with; split_like: a
    subject whose paper split to use (see `formats.paper_split`); force: delete a cache made
    with other settings instead of refusing it (one of these settings is kept); workers: the
    processes that prepare frames side by side (default one per available core, and none
    beside this one for fewer than `PARALLEL_FROM_FRAMES` frames; the frames are the same
    either way). Per sequence
    the cache holds poses (T,75), heights (T,N), points and normals (T,P,3) and the simplified
    scans (layout in `data.cache`). Finished frames and sequences are kept, so a re-run
    resumes; the manifest is written last.
    """
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be a positive number of processes, got {workers}")
    config = get_config(config) if isinstance(config, str) else config
    data_root = os.path.abspath(os.fspath(data_root))
    out = os.path.abspath(os.fspath(out))
    subject = str(subject)
    sequences = formats.load_sequences(data_root, subject)
    _check_pairs(data_root, subject)
    if not sequences:
        raise ValueError(f"subject {subject} has no sequences in {data_root}")
    split = formats.paper_split(subject, sequences, split_like)
    body = load_subject_body(data_root, subject)
    settings = PreprocessSettings.of(config)
    identity = _identity(subject, data_root, settings, body)
    # Checked before the lock file is made too, so a folder that is not a cache is left as it was.
    _refuse_foreign(out)
    with files.owned_directory(out):
        return _prepare_owned(data_root, subject, out, sequences, split, split_like, body, settings, identity,
                              show_progress, force, workers)


def _worker_pool(workers: int | None, frames: int):
    """The process pool that prepares `frames` frames with `workers` processes (None: one per
    available core), or None to prepare them here. Spawned, not forked: this process runs
    jax's threads."""
    if workers is None:
        workers = available_cores() if frames >= PARALLEL_FROM_FRAMES else 1
    if workers == 1:
        return None
    return concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))


def _prepare_owned(data_root, subject, out, sequences, split, split_like, body, settings, identity, show_progress,
                   force, workers) -> dict:
    _open_cache(out, identity, force)
    _copy_body(data_root, out, body)

    records = {s.name: _sequence_record(s, identity) for s in sequences}
    stats = {
        s.name: _finished_stats(out, s, records[s.name], body.model.num_vertices)
        for s in sequences
    }
    todo = [s for s in sequences if stats[s.name] is None]
    if todo and os.path.isfile(os.path.join(out, MANIFEST)):
        # The manifest vouches for a complete cache, which this one stops being until the end.
        os.remove(os.path.join(out, MANIFEST))
    total = sum(s.num_frames for s in sequences)
    done = total - sum(s.num_frames - _done_frames(out, s) for s in todo)
    started = time.perf_counter()
    pool = _worker_pool(workers, total - done)
    with pool or contextlib.nullcontext(), tqdm(
        total=total, initial=done, desc="prepare", unit="frame", disable=not show_progress
    ) as bar:
        for sequence in sequences:
            folder = os.path.join(out, sequence.name)
            if stats[sequence.name] is None:
                bar.set_postfix_str(sequence.name)
                stats[sequence.name] = _prepare_sequence(
                    data_root, out, sequence, records[sequence.name], body, settings, bar, pool
                )
            elif os.path.isdir(os.path.join(folder, FRAMES_DIR)):
                # Left by a run killed between writing the marker and removing the frames.
                shutil.rmtree(os.path.join(folder, FRAMES_DIR))
    manifest = {
        **identity,
        "gender": body.gender,
        "ray_engine": "embree" if trimesh.ray.has_embree else "trimesh",
        "sequences": {
            s.name: {
                "frames": s.num_frames,
                "source": s.source,
                "frame_numbers": s.frames.tolist(),
                "stats": stats[s.name],
            }
            for s in sequences
        },
        "split": {key: [list(r) for r in ranges] for key, ranges in split.items()},
        "split_like": None if split_like is None else str(split_like),
        "versions": _versions(),
        "seconds_this_run": round(time.perf_counter() - started, 2),
    }
    path = os.path.join(out, MANIFEST)
    if os.path.isfile(path):
        # A cache that was complete already keeps its manifest (and when it was made).
        recorded = files.read_json(path)
        if all(recorded.get(k) == v for k, v in manifest.items() if k not in ("seconds_this_run", "versions")):
            return recorded
    _write_json(path, manifest)
    return manifest


def main(argv=None) -> int:
    keep_freed_host_memory()  # before jax's backend starts its threads (autoavatar_jax.host)
    parser = argparse.ArgumentParser(
        prog="python -m autoavatar_jax.data.prepare",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--data-root", required=True, help="DFaust + AMASS data root")
    parser.add_argument("--subject", required=True, help="subject id, e.g. 50002")
    parser.add_argument("--out", required=True, help="cache folder to create or complete")
    parser.add_argument("--split-like", default=None, help="use this subject's paper split")
    parser.add_argument("--force", action="store_true", help="delete a mismatched cache first")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--workers", type=int, default=None,
                        help="processes preparing frames side by side (default: one per available core)")
    add_config_arguments(parser)
    args = parser.parse_args(argv)
    started = time.perf_counter()
    try:
        manifest = prepare_cache(
            args.data_root, args.subject, args.out, config_from_arguments(args),
            split_like=args.split_like,
            show_progress=not args.quiet, force=args.force, workers=args.workers,
        )  # fmt: skip
    except (ValueError, OSError) as error:
        print(f"error: {files.describe_error(error)}", file=sys.stderr)
        return 2
    for name, info in manifest["sequences"].items():
        s = info["stats"]
        print(
            f"{name:24s} {info['frames']:4d} frames  scan {s['scan_vertices_mean']:7.0f} vertices"
            f"  heights at h_min {100 * s['heights_at_h_min']:5.1f} %"
        )
    print(f"cache {args.out} ready in {time.perf_counter() - started:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
