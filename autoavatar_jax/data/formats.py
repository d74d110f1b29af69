"""DFaust + AMASS data on disk: pose files, scan folders, registrations, splits (read and write).

A data root has the layout of the real DFaust scans with their AMASS fits; the synthetic
subject is written in the same layout, so both take one code path:

    ROOT/
      DFaust_67/<subject>/<subject>_<sequence>_poses.npz   AMASS fit, z-up (SMPL+H, 156 numbers)
      DFaust_67/<subject>/shape.npz                        the subject's betas and gender
      scans/<subject>/<sequence>/<sequence>.<frame:06d>.ply  one y-up scan mesh per frame
      registrations_m.hdf5, registrations_f.hdf5           '<subject>_<sequence>' -> (N,3,T)
      SMPL/<name>.npz (or an official SMPL .pkl), SMPL/<name>.obj (UV template)

AMASS fits are z-up while the scans and the rest of the package are y-up;
`amass_to_smpl_poses` and `smpl_to_amass_poses` convert between the two. Everything is in
metres. Writers replace their file atomically (a temporary file in the same folder, then
`os.replace`), so an interrupted run never leaves a truncated file behind.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Iterable, Mapping
from typing import NamedTuple

import h5py
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from autoavatar_jax import files

DFAUST_SEQUENCES = (
    "chicken_wings", "hips", "jiggle_on_toes", "jumping_jacks", "knees", "light_hopping_loose",
    "light_hopping_stiff", "one_leg_jump", "one_leg_loose", "punching", "running_on_spot",
    "shake_arms", "shake_hips", "shake_shoulders",
)  # fmt: skip

Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
Z_UP_TO_Y_UP.setflags(write=False)

POSES_DIR = "DFaust_67"
SCANS_DIR = "scans"
SMPL_DIR = "SMPL"
AMASS_POSE_DIM = 156
SMPL_ROTATION_DIM = 72
DMPL_DIM = 8

LAYOUT = """\
ROOT/
  DFaust_67/<subject>/<subject>_<sequence>_poses.npz
  DFaust_67/<subject>/shape.npz
  scans/<subject>/<sequence>/<sequence>.<frame:06d>.ply
  registrations_m.hdf5 / registrations_f.hdf5  (optional)
  SMPL/<name>.npz or .pkl, SMPL/<name>.obj"""

_GENDERS = {"m": "male", "male": "male", "f": "female", "female": "female", "neutral": "neutral"}
_PART = re.compile(r"^(?P<source>.+)_part(?P<part>\d+)$")


def _gender(value, source: str) -> str:
    if isinstance(value, np.ndarray):
        value = value.item() if value.size == 1 else value
    if isinstance(value, bytes):
        value = value.decode()
    gender = _GENDERS.get(str(value).strip().lower()) if isinstance(value, str) else None
    if gender is None:
        raise ValueError(f"{source}: gender must be 'male', 'female' or 'neutral', got {value!r}")
    return gender


def _last_axis(value, name: str, size: int, shape: str, at_least: bool = False) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    width = array.shape[-1] if array.ndim else None
    if width is None or (width < size if at_least else width != size):
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    return array


def _root_joint(root_joint) -> np.ndarray:
    root_joint = np.asarray(root_joint, dtype=np.float64)
    if root_joint.shape != (3,):
        raise ValueError(
            f"root_joint must have shape (3,) (the rest-pose root joint, model.rest_joints()[0]), "
            f"got {root_joint.shape}"
        )
    return root_joint


def _rotate_orientation(axis_angle: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """axis_angle (...,3) -> axis-angle of rotation @ R(axis_angle), (...,3), angle in [0, pi]."""
    flat = axis_angle.reshape(-1, 3)
    rotated = rotation @ Rotation.from_rotvec(flat).as_matrix()
    return Rotation.from_matrix(rotated).as_rotvec().reshape(axis_angle.shape)


def amass_to_smpl_poses(poses, trans, root_joint) -> np.ndarray:
    """Converts AMASS fits (z-up) into the package's y-up SMPL poses.

    poses (T,156) SMPL+H axis-angles (any (T,K) with K >= 72; only the first 72 are used: global
    orientation poses[:, :3] and the 23 body joints poses[:, 3:72]), trans (T,3), root_joint (3,)
    the rest-pose root joint J0 of the subject's template (y-up, `model.rest_joints()[0]`).
    Returns (T,75) float64 = [translation (3), global orientation (3), poses[:, 3:72] (69)].

    The global orientation becomes Z_UP_TO_Y_UP @ R_root (axis-angle with angle in [0, pi]).
    SMPL places the posed root joint at J0 + trans, so the translation is re-derived to put it at
    the flipped position: new_trans = Z_UP_TO_Y_UP @ (J0 + trans) - J0. Any leading batch shape.
    """
    poses = _last_axis(poses, "poses", SMPL_ROTATION_DIM, "(T,156) or (T,K) with K >= 72", True)
    trans = _last_axis(trans, "trans", 3, "(T,3)")
    root_joint = _root_joint(root_joint)
    if poses.shape[:-1] != trans.shape[:-1]:
        raise ValueError(
            f"poses and trans must have the same frames, got shapes {poses.shape} and {trans.shape}"
        )
    orientation = _rotate_orientation(poses[..., :3], Z_UP_TO_Y_UP)
    translation = (root_joint + trans) @ Z_UP_TO_Y_UP.T - root_joint
    return np.concatenate([translation, orientation, poses[..., 3:SMPL_ROTATION_DIM]], axis=-1)


def smpl_to_amass_poses(poses75, root_joint) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of `amass_to_smpl_poses`: y-up SMPL poses back to z-up AMASS fits.

    poses75 (T,75) = translation (3) + 24 axis-angle rotations (72); root_joint (3,) as in
    `amass_to_smpl_poses`. Returns (poses (T,156), trans (T,3)) float64, the SMPL+H hand
    entries poses[:, 72:] zero. Any leading batch shape.
    """
    poses75 = _last_axis(
        poses75, "poses75", 75, "(T,75) = root translation (3) + 24 axis-angle rotations (72)"
    )
    root_joint = _root_joint(root_joint)
    # Z_UP_TO_Y_UP is orthogonal, so its transpose undoes it.
    orientation = _rotate_orientation(poses75[..., 3:6], Z_UP_TO_Y_UP.T)
    trans = (poses75[..., :3] + root_joint) @ Z_UP_TO_Y_UP - root_joint
    poses = np.zeros(poses75.shape[:-1] + (AMASS_POSE_DIM,))
    poses[..., :3] = orientation
    poses[..., 3:SMPL_ROTATION_DIM] = poses75[..., 6:]
    return poses, trans


@dataclasses.dataclass(frozen=True, eq=False)
class AmassSequence:
    """One AMASS pose file. poses (T,K) (K = 156 for SMPL+H), trans (T,3), betas (B,) (16 in
    AMASS), dmpls (T,D) (D = 8), gender 'male'/'female'/'neutral', framerate in frames/s."""

    poses: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    dmpls: np.ndarray
    gender: str
    framerate: float

    @property
    def num_frames(self) -> int:
        return self.poses.shape[0]


def _read_npz(path, required: tuple[str, ...], optional: tuple[str, ...], what: str) -> dict:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        arrays = files.load_npz(path, required + optional)
    except ValueError as e:
        raise ValueError(f"cannot read the {what}: {e}") from e
    for key in required:
        if key not in arrays:
            raise ValueError(
                f"{path}: missing key '{key}'; a {what} holds {', '.join(required + optional)}"
            )
    return arrays


def _check_finite(array: np.ndarray, key: str, path: str) -> None:
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{path}: '{key}' contains NaN or infinite values")


def write_amass_npz(path, poses156, trans, betas, gender, framerate=60.0, dmpls=None) -> None:
    """Writes an AMASS pose file with the keys of AMASS's DFaust_67 files.

    poses156 (T,156) z-up SMPL+H axis-angles, trans (T,3), betas (16,) (any (B,)), gender
    'male'/'m'/'female'/'f'/'neutral', framerate (mocap_framerate), dmpls (T,8) (zeros if None).
    """
    poses = _last_axis(poses156, "poses156", AMASS_POSE_DIM, "(T,156)")
    trans = _last_axis(trans, "trans", 3, "(T,3)")
    betas = np.asarray(betas, dtype=np.float64)
    num_frames = poses.shape[0] if poses.ndim == 2 else None
    if num_frames is None or trans.shape != (num_frames, 3):
        raise ValueError(
            f"poses156 (T,156) and trans (T,3) must share T, got {poses.shape} and {trans.shape}"
        )
    if betas.ndim != 1:
        raise ValueError(f"betas must have shape (B,) (16 in AMASS), got {betas.shape}")
    dmpls = np.zeros((num_frames, DMPL_DIM)) if dmpls is None else np.asarray(dmpls, np.float64)
    if dmpls.shape != (num_frames, DMPL_DIM):
        raise ValueError(f"dmpls must have shape ({num_frames},{DMPL_DIM}), got {dmpls.shape}")
    framerate = float(framerate)
    if not (np.isfinite(framerate) and framerate > 0):
        raise ValueError(f"framerate must be positive, got {framerate}")
    for key, array in (("poses156", poses), ("trans", trans), ("betas", betas), ("dmpls", dmpls)):
        _check_finite(array, key, os.fspath(path))
    with files.atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(
            f,
            poses=poses,
            trans=trans,
            betas=betas,
            dmpls=dmpls,
            gender=np.array(_gender(gender, "gender")),
            mocap_framerate=np.array(framerate),
        )


def read_amass_npz(path) -> AmassSequence:
    """Reads an AMASS pose file: poses (T,K) with K >= 72, trans (T,3), betas (B,), gender,
    mocap_framerate, and dmpls (T,D) (zeros (T,8) when the file has none).

    Raises FileNotFoundError for a missing file and ValueError naming the file for a missing
    key, mismatched frame counts or NaN/infinite values.
    """
    path = os.fspath(path)
    required = ("poses", "trans", "betas", "gender", "mocap_framerate")
    arrays = _read_npz(path, required, ("dmpls",), "AMASS pose file")
    poses = np.asarray(arrays["poses"], np.float64)
    trans = np.asarray(arrays["trans"], np.float64)
    betas = np.asarray(arrays["betas"], np.float64).reshape(-1)
    if poses.ndim != 2 or poses.shape[1] < SMPL_ROTATION_DIM:
        raise ValueError(f"{path}: 'poses' must have shape (T,156) (K >= 72), got {poses.shape}")
    if trans.ndim != 2 or trans.shape[1] != 3:
        raise ValueError(f"{path}: 'trans' must have shape (T,3), got {trans.shape}")
    if poses.shape[0] != trans.shape[0]:
        raise ValueError(
            f"{path}: 'poses' has {poses.shape[0]} frames but 'trans' has {trans.shape[0]}"
        )
    if "dmpls" in arrays:
        dmpls = np.asarray(arrays["dmpls"], np.float64)
        if dmpls.ndim != 2 or dmpls.shape[0] != poses.shape[0]:
            raise ValueError(
                f"{path}: 'dmpls' must have shape ({poses.shape[0]},D), got {dmpls.shape}"
            )
    else:
        dmpls = np.zeros((poses.shape[0], DMPL_DIM))
    for key, array in (("poses", poses), ("trans", trans), ("betas", betas), ("dmpls", dmpls)):
        _check_finite(array, key, path)
    framerate = float(np.asarray(arrays["mocap_framerate"]).reshape(-1)[0])
    if not (np.isfinite(framerate) and framerate > 0):
        raise ValueError(f"{path}: 'mocap_framerate' must be positive, got {framerate}")
    return AmassSequence(
        poses=poses,
        trans=trans,
        betas=betas,
        dmpls=dmpls,
        gender=_gender(arrays["gender"], f"{path}: 'gender'"),
        framerate=framerate,
    )


def write_shape_npz(path, betas, gender) -> None:
    """Writes `DFaust_67/<subject>/shape.npz`: betas (B,) (16 in AMASS) and gender."""
    betas = np.asarray(betas, dtype=np.float64)
    if betas.ndim != 1:
        raise ValueError(f"betas must have shape (B,), got {betas.shape}")
    _check_finite(betas, "betas", os.fspath(path))
    with files.atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, betas=betas, gender=np.array(_gender(gender, "gender")))


def read_shape_npz(path) -> tuple[np.ndarray, str]:
    """Reads a subject's shape.npz -> (betas (B,) float64, gender 'male'/'female'/'neutral')."""
    path = os.fspath(path)
    arrays = _read_npz(path, ("betas", "gender"), (), "subject shape file")
    betas = np.asarray(arrays["betas"], np.float64).reshape(-1)
    _check_finite(betas, "betas", path)
    return betas, _gender(arrays["gender"], f"{path}: 'gender'")


def amass_path(root, subject, sequence) -> str:
    """ROOT/DFaust_67/<subject>/<subject>_<sequence>_poses.npz"""
    return os.path.join(os.fspath(root), POSES_DIR, str(subject), f"{subject}_{sequence}_poses.npz")


def shape_path(root, subject) -> str:
    """ROOT/DFaust_67/<subject>/shape.npz"""
    return os.path.join(os.fspath(root), POSES_DIR, str(subject), "shape.npz")


def scan_dir(root, subject, sequence) -> str:
    """ROOT/scans/<subject>/<sequence>"""
    return os.path.join(os.fspath(root), SCANS_DIR, str(subject), str(sequence))


def scan_path(root, subject, sequence, frame) -> str:
    """ROOT/scans/<subject>/<sequence>/<sequence>.<frame:06d>.ply"""
    return os.path.join(scan_dir(root, subject, sequence), f"{sequence}.{int(frame):06d}.ply")


def registrations_path(root, gender) -> str:
    """ROOT/registrations_m.hdf5 for gender 'male'/'m', ROOT/registrations_f.hdf5 for
    'female'/'f'."""
    gender = _gender(gender, "gender")
    if gender == "neutral":
        raise ValueError("DFaust registrations exist for 'male' and 'female' only, got 'neutral'")
    return os.path.join(os.fspath(root), f"registrations_{gender[0]}.hdf5")


def list_scan_frames(root, subject, sequence) -> np.ndarray:
    """Sorted frame numbers (T,) int64 of the `<sequence>.<frame>.ply` files in the sequence's
    scan folder; other files are ignored."""
    directory = scan_dir(root, subject, sequence)
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"scan folder not found: {directory}")
    pattern = re.compile(rf"^{re.escape(str(sequence))}\.(\d+)\.ply$")
    matches = (pattern.match(name) for name in os.listdir(directory))
    return np.array(sorted(int(m.group(1)) for m in matches if m), dtype=np.int64)


def read_scan(path) -> tuple[np.ndarray, np.ndarray]:
    """Reads a scan mesh (PLY or anything trimesh reads) as-is, vertices neither merged nor
    reordered -> (vertices (V,3) float64, faces (F,3) int64).

    Raises FileNotFoundError for a missing file, ValueError naming the file for an empty or
    unreadable file, a mesh without faces (e.g. a point cloud), faces that index past the
    vertices, or NaN/infinite vertices.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"scan not found: {path}")
    if os.path.getsize(path) == 0:
        raise ValueError(f"{path}: the scan file is empty")
    try:
        mesh = trimesh.load(path, process=False)
    except Exception as e:
        # trimesh's loaders raise many exception types for malformed files; all mean "unreadable".
        raise ValueError(f"{path}: cannot read the scan: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(
            f"{path}: the scan has no faces (read as a {type(mesh).__name__}); scans must be "
            "triangle meshes, not point clouds"
        )
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"{path}: the scan's faces index vertices outside [0, {len(vertices)}): "
                         f"from {faces.min()} to {faces.max()}")
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"{path}: the scan has NaN or infinite vertex coordinates")
    return vertices, faces


def write_scan(path, vertices, faces) -> None:
    """Writes a scan as a binary PLY (coordinates stored as float32, as in DFaust), creating
    folders. vertices (V,3), faces (F,3) indexing them."""
    path = os.fspath(path)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"{path}: vertices must have shape (V,3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
        raise ValueError(f"{path}: faces must have shape (F,3) with F > 0, got {faces.shape}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"{path}: faces index vertices outside [0, {len(vertices)})")
    _check_finite(vertices, "vertices", path)
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    with files.atomic_path(path) as tmp:
        mesh.export(tmp, file_type="ply", encoding="binary")


def write_registrations(path, registrations: Mapping[str, np.ndarray], faces) -> None:
    """Writes a DFaust registrations file, replacing any existing one: one dataset per
    '<subject>_<sequence>' key, each (N,3,T) (float dtype kept), plus 'faces' (F,3) int64."""
    path = os.fspath(path)
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{path}: faces must have shape (F,3), got {faces.shape}")
    arrays = {}
    for key, value in registrations.items():
        array = np.asarray(value)
        if key == "faces":
            raise ValueError(f"{path}: 'faces' is reserved for the mesh faces, not a sequence key")
        if array.ndim != 3 or array.shape[1] != 3:
            raise ValueError(
                f"{path}: registration '{key}' must have shape (N,3,T), got {array.shape}"
            )
        arrays[key] = array if array.dtype.kind == "f" else array.astype(np.float64)
    with files.atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for key, array in arrays.items():
            f.create_dataset(key, data=array)
        f.create_dataset("faces", data=faces.astype(np.int64))


def _open_registrations(path) -> h5py.File:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"registrations file not found: {path}")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path}: cannot read the registrations as HDF5: {e}") from e


def read_registration(path, subject, sequence) -> np.ndarray | None:
    """Registered meshes of one sequence, (N,3,T) float64 (N = 6890 for DFaust), or None when
    the file has no '<subject>_<sequence>' dataset. T runs over the sequence's scans in frame
    order, so `Sequence.pose_index` indexes it too."""
    key = f"{subject}_{sequence}"
    with _open_registrations(path) as f:
        if key not in f:
            return None
        array = np.asarray(f[key], dtype=np.float64)
    if array.ndim != 3 or array.shape[1] != 3:
        raise ValueError(f"{os.fspath(path)}: '{key}' must have shape (N,3,T), got {array.shape}")
    return array


def read_registration_faces(path) -> np.ndarray:
    """The registrations' mesh faces, (F,3) int64."""
    with _open_registrations(path) as f:
        if "faces" not in f:
            raise ValueError(f"{os.fspath(path)}: no 'faces' dataset")
        return np.asarray(f["faces"], dtype=np.int64)


def _check_root(root) -> str:
    root = os.fspath(root)
    for folder in (POSES_DIR, SCANS_DIR):
        if not os.path.isdir(os.path.join(root, folder)):
            raise ValueError(
                f"{root}: missing folder '{folder}' ({os.path.join(root, folder)}); a data root "
                f"must have the DFaust + AMASS layout:\n{LAYOUT}"
            )
    return root


def _subfolders(directory: str) -> set[str]:
    return {name for name in os.listdir(directory) if os.path.isdir(os.path.join(directory, name))}


def list_subjects(root) -> list[str]:
    """Sorted subjects having both a DFaust_67/<subject> and a scans/<subject> folder."""
    root = _check_root(root)
    return sorted(
        _subfolders(os.path.join(root, POSES_DIR)) & _subfolders(os.path.join(root, SCANS_DIR))
    )


def list_sequences(root, subject) -> list[str]:
    """Sorted sequences of `subject` having both an AMASS pose file and a scan folder."""
    subjects = list_subjects(root)
    subject = str(subject)
    if subject not in subjects:
        raise ValueError(
            f"unknown subject '{subject}' in {os.fspath(root)}; subjects found (with both a "
            f"{POSES_DIR} and a {SCANS_DIR} folder): {', '.join(subjects) or 'none'}"
        )
    prefix, suffix = f"{subject}_", "_poses.npz"
    pose_sequences = {
        name[len(prefix) : -len(suffix)]
        for name in os.listdir(os.path.join(os.fspath(root), POSES_DIR, subject))
        if name.startswith(prefix) and name.endswith(suffix) and len(name) > len(prefix + suffix)
    }
    scan_sequences = _subfolders(os.path.join(os.fspath(root), SCANS_DIR, subject))
    return sorted(pose_sequences & scan_sequences)


def split_at_gaps(frames) -> list[tuple[int, int]]:
    """Index ranges [start, stop) of the maximal runs of consecutive frame numbers.

    frames (T,) ints. A run ends wherever the next number is not the previous one plus 1.
    """
    frames = np.asarray(frames)
    if frames.ndim != 1:
        raise ValueError(f"frames must have shape (T,), got {frames.shape}")
    if frames.size == 0:
        return []
    breaks = (np.flatnonzero(np.diff(frames) != 1) + 1).tolist()
    bounds = [0, *breaks, frames.size]
    return list(zip(bounds[:-1], bounds[1:]))


@dataclasses.dataclass(frozen=True, eq=False)
class Sequence:
    """A run of consecutive scan frames of one DFaust sequence.

    Naming: a source sequence without gaps keeps its name ('chicken_wings'); one whose frame
    numbers jump is split into parts named '<source>_part1', '<source>_part2', ... in frame
    order, so no part can be mistaken for the whole recording. frames (T,) int64 scan frame
    numbers; pose_index (T,) int64 rows of the source's AMASS file, which are also positions in
    its sorted scan list and columns of its registration.
    """

    name: str
    subject: str
    source: str
    frames: np.ndarray
    pose_index: np.ndarray

    @property
    def num_frames(self) -> int:
        return len(self.frames)


def source_of(name: str) -> str:
    """The source sequence of a Sequence name: 'hips_part2' -> 'hips', 'hips' -> 'hips'."""
    match = _PART.match(name)
    return match.group("source") if match else name


def load_sequences(root, subject) -> list[Sequence]:
    """All sequences of `subject` (see list_sequences), split at gaps in their scan frame
    numbers, in sorted source order.

    The DFaust_67 fits hold one pose row per scan, so the k-th scan in frame order maps to pose
    row k; a pose file with another number of rows than there are scans raises ValueError.
    """
    subject = str(subject)
    sequences = []
    for source in list_sequences(root, subject):
        path = amass_path(root, subject, source)
        num_poses = read_amass_npz(path).num_frames
        frames = list_scan_frames(root, subject, source)
        if num_poses != len(frames):
            raise ValueError(
                f"sequence '{source}' of subject {subject}: {path} has {num_poses} pose rows but "
                f"{scan_dir(root, subject, source)} has {len(frames)} scans; the DFaust_67 fits "
                "hold one row per scan"
            )
        runs = split_at_gaps(frames)
        for part, (start, stop) in enumerate(runs, start=1):
            sequences.append(
                Sequence(
                    name=source if len(runs) == 1 else f"{source}_part{part}",
                    subject=subject,
                    source=source,
                    frames=frames[start:stop],
                    pose_index=np.arange(start, stop, dtype=np.int64),
                )
            )
    return sequences


class _HeldOut(NamedTuple):
    interpolation: tuple[str, ...]
    extrapolation: tuple[str, ...]


_PAPER_SPLITS = {
    "50002": _HeldOut(("chicken_wings", "running_on_spot"), ("one_leg_jump",)),
    "50004": _HeldOut(("chicken_wings", "running_on_spot"), ("one_leg_loose",)),
    # The synthetic subject mimics 50002.
    "90001": _HeldOut(("chicken_wings", "running_on_spot"), ("one_leg_jump",)),
}


def held_out_sequences(subject) -> tuple[str, ...]:
    """The sequences a known subject's paper split holds out (interpolation, then
    extrapolation); a ValueError names an unknown subject."""
    if str(subject) not in _PAPER_SPLITS:
        raise ValueError(f"no paper split for subject '{subject}'; known subjects: {', '.join(_PAPER_SPLITS)}")
    held_out = _PAPER_SPLITS[str(subject)]
    return (*held_out.interpolation, *held_out.extrapolation)


def _sequence_list(sequences: Iterable) -> list[Sequence]:
    sequences = list(sequences)
    for s in sequences:
        if not isinstance(s, Sequence):
            raise TypeError(
                f"sequences must be a mapping name -> frame count or Sequence objects, got {s!r}"
            )
    return sequences


def paper_split(subject, sequences, split_like=None) -> dict[str, list[tuple[str, int, int]]]:
    """The paper's train / interpolation / extrapolation protocol as frame index ranges.

    sequences: a mapping {sequence name: number of frames T} or an iterable of Sequence. Returns
    {'train', 'interpolation', 'extrapolation'} -> lists of (name, start, stop), [start, stop)
    indices into that sequence, in input order; empty ranges are left out. For 50002 (and the
    synthetic 90001) the second halves [T//2, T) of chicken_wings and running_on_spot are the
    interpolation set and all of one_leg_jump the extrapolation set; 50004 holds out
    one_leg_loose instead. Everything else, first halves included, is training data.
    Parts of a sequence split at gaps ('<source>_partK') count as separate sequences: each part
    of a halved source gives its own second half to interpolation. `split_like` names a known
    subject whose split to apply to another subject.
    """
    key = str(subject if split_like is None else split_like)
    if key not in _PAPER_SPLITS:
        what = f"subject '{subject}'" if split_like is None else f"split_like='{split_like}'"
        raise ValueError(
            f"no paper split for {what}; known subjects: {', '.join(_PAPER_SPLITS)} (90001 is the "
            "synthetic subject); pass split_like='50002' to reuse a known split"
        )
    held_out = _PAPER_SPLITS[key]
    if isinstance(sequences, Mapping):
        lengths = [(str(name), int(length)) for name, length in sequences.items()]
    else:
        lengths = [(s.name, s.num_frames) for s in _sequence_list(sequences)]
    split = {"train": [], "interpolation": [], "extrapolation": []}

    def add(which, name, start, stop):
        if stop > start:
            split[which].append((name, start, stop))

    for name, length in lengths:
        source = source_of(name)
        if source in held_out.extrapolation:
            add("extrapolation", name, 0, length)
        elif source in held_out.interpolation:
            add("train", name, 0, length // 2)
            add("interpolation", name, length // 2, length)
        else:
            add("train", name, 0, length)
    return split


class BodyModelPaths(NamedTuple):
    """The body model file (.npz or .pkl) and the UV template OBJ of a data root."""

    model: str
    uv_template: str


def _name_gender(filename: str) -> str | None:
    tokens = re.split(r"[^a-z0-9]+", filename.lower())
    found = {_GENDERS[t] for t in tokens if t in _GENDERS}
    return found.pop() if len(found) == 1 else None


def body_model_paths(root, gender=None) -> BodyModelPaths:
    """The body model and UV template of a data root: `smpl_folder_paths` of ROOT/SMPL."""
    return smpl_folder_paths(os.path.join(os.fspath(root), SMPL_DIR), gender)


def smpl_folder_paths(folder, gender=None) -> BodyModelPaths:
    """Finds FOLDER/<name>.npz (as written by body.io.save_body_model) or an official SMPL
    pickle (basicmodel_m_lbs_10_207_0_v1.0.0.pkl, SMPL_MALE.pkl, ...) and the UV template
    FOLDER/<name>.obj.

    With several model files, `gender` ('male'/'m', 'female'/'f', 'neutral') picks the one whose
    name says that gender, and .npz wins over .pkl; the OBJ with the model's name wins over other
    OBJs. Raises FileNotFoundError listing what was looked for, ValueError when still ambiguous.
    """
    folder = os.fspath(folder)
    looked_for = (
        f"{folder}/<name>.npz (save_body_model) or an SMPL pickle such as "
        "basicmodel_m_lbs_10_207_0_v1.0.0.pkl / SMPL_MALE.pkl, and a UV template <name>.obj"
    )
    names = sorted(os.listdir(folder)) if os.path.isdir(folder) else []
    models = [n for n in names if os.path.splitext(n)[1].lower() in (".npz", ".pkl")]
    if gender is not None:
        wanted = _gender(gender, "gender")
        models = [n for n in models if _name_gender(n) == wanted] or models
    if len(models) > 1:
        models = [n for n in models if n.lower().endswith(".npz")] or models
    objs = [n for n in names if n.lower().endswith(".obj")]
    if not models or not objs:
        missing = "body model" if not models else "UV template OBJ"
        raise FileNotFoundError(f"no {missing} found; looked for {looked_for}")
    if len(models) > 1:
        raise ValueError(
            f"{folder}: several body models ({', '.join(models)}); pass gender= or keep one"
        )
    stem = os.path.splitext(models[0])[0]
    objs = [n for n in objs if os.path.splitext(n)[0] == stem] or objs
    if len(objs) > 1:
        raise ValueError(
            f"{folder}: several UV templates ({', '.join(objs)}) and none named {stem}.obj"
        )
    return BodyModelPaths(os.path.join(folder, models[0]), os.path.join(folder, objs[0]))
