"""`python -m experiments.animate`: drives a trained avatar with a new motion.

    python -m experiments.animate --run RUN --motion MOTION [--out DIR] [--pose-run DIR]
        [--frames N] [--mesh-resolution R] [--fps F] [--quiet]

RUN is a training run (what `python -m autoavatar_jax.train` or `python -m experiments.dfaust`
writes, e.g. runs/dfaust-90001/train/ours). MOTION is one of

    an AMASS pose file  .npz   z-up SMPL+H fits (poses (T,156), trans (T,3)), made y-up here
    an AIST++ motion    .pkl   smpl_poses (T,72), smpl_trans (T,3), smpl_scaling (y-up)
    synthetic:<name>           a motion of the built-in synthetic subject, e.g. synthetic:dance
                               (the dance is one the synthetic subject never trained on)

A motion has no ground-truth initial surface. The autoregressive method ('ours') therefore
starts, as in the paper, from the pose baseline: the baseline predicts the first T frames
(T = the height history), their re-encoded surfaces become Ours' history and Ours predicts
the rest. The baseline run is --pose-run, by default RUN/../pose (the layout of
experiments.dfaust). The non-autoregressive methods predict every frame from poses alone.
Prediction windows reaching before frame 0 repeat frame 0: the motion is taken to be at rest
before it starts.

OUT (default RUN/animation-<motion name>) holds

    frames/frame_000000.ply ...   the predicted surface of every frame (marching cubes)
    animation.gif                 the frames rendered by one camera, coloured by the distance
                                  to the posed body (0 to 2 cm), so the soft tissue shows
    animation.json                the motion, the runs, which method predicted each frame,
                                  per-frame vertex and face counts, empty frames, seconds

A frame whose prediction has no surface gets no PLY, is listed under "empty_frames" and
renders as the background.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import pickle
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from tqdm import tqdm

from autoavatar_jax import files, render
from autoavatar_jax.body.model import SMPL_NUM_JOINTS, SMPL_POSE_DIM, BodyModel, pose_body
from autoavatar_jax.configs import EvaluationConfig
from autoavatar_jax.data import formats, motions
from autoavatar_jax.evaluate import RolloutInputs, frame_at, frame_mesh, rollouts
from autoavatar_jax.host import keep_freed_host_memory
from autoavatar_jax.meshing import MeshResult
from autoavatar_jax.metrics import closest_distances
from autoavatar_jax.model.autoavatar import PAPER_NAMES, Frame, ModelConfig
from autoavatar_jax.model.avatar import Avatar, Rollout
from autoavatar_jax.model.fitting import training_mean
from autoavatar_jax.runs import RunDir, load_run

SYNTHETIC_PREFIX = "synthetic:"
AIST_KEYS = ("smpl_poses", "smpl_trans", "smpl_scaling")
# Distance to the posed body (m) that gets the brightest colour: soft tissue and clothing
# offsets stay within it.
COLOR_RANGE = 0.02


class Motion(NamedTuple):
    """poses (L,75) float32 y-up, in metres; source, the file (absolute) or synthetic:<name>;
    kind 'amass', 'aist++' or 'synthetic'; fps, the motion's frame rate."""

    poses: np.ndarray
    source: str
    kind: str
    fps: float


@dataclasses.dataclass(frozen=True)
class Segment:
    """Frames first .. first+K-1 of a motion, predicted by one rollout (one start) of
    `avatar`: its inputs and its Rollout (heights (1,K,N), frames leading with (1,K))."""

    avatar: Avatar
    first: int
    inputs: RolloutInputs
    result: Rollout

    @property
    def num_frames(self) -> int:
        return int(self.result.heights.shape[1])


# --- motions -------------------------------------------------------------------------------


def aist_to_smpl_poses(smpl_poses, smpl_trans, smpl_scaling) -> np.ndarray:
    """AIST++ SMPL fits -> the package's poses (T,75) float64 = [translation (3), smpl_poses (72)].

    smpl_poses (T,72) axis-angles, global orientation then the 23 body joints in SMPL's order,
    which is the package's joint order (`body.model.SMPL_JOINT_NAMES`); smpl_trans (T,3);
    smpl_scaling, a positive scalar. AIST++ poses SMPL with transl = smpl_trans / smpl_scaling
    and then scales the body into its capture units, so the division gives the translation of
    the unscaled body in metres. Both AIST++ and the package are y-up and put the posed root
    joint at J0 + translation (SMPL's convention, `lbs`), so no root-joint correction is
    needed: the translation carries over as it is, whatever the body.
    """
    return np.concatenate([np.asarray(smpl_trans, np.float64) / float(smpl_scaling),
                           np.asarray(smpl_poses, np.float64)], axis=-1)


class _ArrayUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays and plain containers only: a pickle may otherwise run any code,
    and an AIST++ motion file holds nothing else."""

    def find_class(self, module, name):
        if module.split(".")[0] == "numpy" and name in ("_reconstruct", "ndarray", "dtype", "scalar", "_frombuffer"):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}: only numpy arrays are expected")


def _aist_field(path: str, data: dict, key: str, shape: str, valid) -> np.ndarray:
    array = np.asarray(data[key], np.float64)
    if not valid(array):
        raise ValueError(f"{path}: '{key}' must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{path}: '{key}' contains NaN or infinite values")
    return array


def read_aist_pkl(path) -> np.ndarray:
    """An AIST++ motion file (a pickled dict with smpl_poses (T,72) or (T,24,3), smpl_trans
    (T,3), smpl_scaling (1,) or a scalar) -> poses (T,75) float64 (`aist_to_smpl_poses`).
    Raises FileNotFoundError for a missing file and ValueError naming the file and the field
    for anything else."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"AIST++ motion file not found: {path}")
    try:
        with open(path, "rb") as f:
            data = _ArrayUnpickler(f).load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: cannot read the AIST++ motion as a pickle: {e}") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: an AIST++ motion is a dict with {', '.join(AIST_KEYS)}, got a {type(data).__name__}")
    for key in AIST_KEYS:
        if key not in data:
            raise ValueError(f"{path}: missing key '{key}'; an AIST++ motion holds {', '.join(AIST_KEYS)} "
                             f"(it has {', '.join(map(str, data)) or 'none'})")
    rotations = 3 * SMPL_NUM_JOINTS
    poses = _aist_field(path, data, "smpl_poses", f"(T,{rotations}) or (T,{SMPL_NUM_JOINTS},3)",
                        lambda a: a.shape[1:] in ((rotations,), (SMPL_NUM_JOINTS, 3)))
    poses = poses.reshape(len(poses), rotations)
    trans = _aist_field(path, data, "smpl_trans", f"({len(poses)},3) (one row per pose)",
                        lambda a: a.shape == (len(poses), 3))
    scaling = _aist_field(path, data, "smpl_scaling", "(1,) or a scalar", lambda a: a.size == 1).item()
    if not scaling > 0:
        raise ValueError(f"{path}: 'smpl_scaling' must be positive, got {scaling}")
    return aist_to_smpl_poses(poses, trans, scaling)


def motion_kind(spec: str) -> str:
    """'synthetic', 'amass' or 'aist++': the kind of motion `spec` names. Raises a ValueError
    for an unknown synthetic motion or file extension, FileNotFoundError for a missing file,
    before anything slow is loaded."""
    if spec.startswith(SYNTHETIC_PREFIX):
        if spec[len(SYNTHETIC_PREFIX):] not in motions.DEFAULT_LENGTHS:
            known = ", ".join(SYNTHETIC_PREFIX + n for n in motions.DEFAULT_LENGTHS)
            raise ValueError(f"unknown synthetic motion {spec!r}; known motions: {known}")
        return "synthetic"
    path = os.path.abspath(spec)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"motion file not found: {path}")
    kind = {".npz": "amass", ".pkl": "aist++"}.get(os.path.splitext(path)[1].lower())
    if kind is None:
        raise ValueError(f"{path}: unknown motion format '{os.path.splitext(path)[1] or '(no extension)'}'; "
                         f"expected an AMASS .npz, an AIST++ .pkl or {SYNTHETIC_PREFIX}<name>")
    return kind


def read_motion(spec: str, root_joint=None, frames: int | None = None) -> Motion:
    """The motion `spec` names (an AMASS .npz, an AIST++ .pkl or synthetic:<name>), its
    first `frames` frames when given. root_joint (3,), needed for AMASS fits only, is the
    avatar's rest root joint, which their z-up to y-up turn pivots about (as in
    preprocessing)."""
    if frames is not None and frames < 1:
        raise ValueError(f"--frames must be a positive integer, got {frames}")
    kind = motion_kind(spec)
    if kind == "synthetic":
        # Synthetic motions are functions of time: any length is their first frames.
        return Motion(motions.motion(spec[len(SYNTHETIC_PREFIX):], frames), spec, kind, motions.FPS)
    path = os.path.abspath(spec)
    if kind == "amass":
        if root_joint is None:
            raise ValueError(f"{path}: an AMASS fit is turned y-up about the avatar's rest root joint; pass root_joint")
        fit = formats.read_amass_npz(path)
        poses, fps = formats.amass_to_smpl_poses(fit.poses, fit.trans, root_joint), fit.framerate
    else:
        poses, fps = read_aist_pkl(path), motions.FPS
    if frames is not None:
        if frames > len(poses):
            raise ValueError(f"--frames {frames} but {path} holds only {len(poses)} frames")
        poses = poses[:frames]
    return Motion(np.asarray(poses, np.float32), path, kind, float(fps))


def check_motion(motion: Motion, config: ModelConfig) -> None:
    """Raises a ValueError unless the motion's poses (L,75) are finite and long enough for the
    method: 'ours' needs its T history frames (from the pose baseline) and one to predict."""
    poses = motion.poses
    if poses.ndim != 2 or poses.shape[1] != SMPL_POSE_DIM:
        raise ValueError(f"{motion.source}: poses must have shape (L,{SMPL_POSE_DIM}), got {poses.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(poses), axis=1))
    if len(bad):
        raise ValueError(f"{motion.source}: the poses of {len(bad)} frames (first: frame {bad[0]}) are NaN or infinite")
    if config.uses_heights and len(poses) <= config.history:
        raise ValueError(f"{motion.source}: {len(poses)} frames, but ours needs at least {config.history + 1}: "
                         f"{config.history} to start its height history from the pose baseline, 1 to predict")
    if not len(poses):
        raise ValueError(f"{motion.source}: the motion has no frames")


# --- prediction ----------------------------------------------------------------------------


def motion_inputs(poses, first: int, config: ModelConfig, num_vertices: int, history=None) -> RolloutInputs:
    """RolloutInputs of one start predicting frames first .. L-1 of poses (L,75): poses
    (1, F-1+L-first, 75), the F-1 poses before `first` being frame 0 repeated where they would
    precede the motion; history (T,N) (or (T,*E) for the latent baselines), zeros when None
    (only the autoregressive methods read it)."""
    before = config.pose_frames - 1
    poses = np.asarray(poses, np.float32)
    padded = np.concatenate([np.repeat(poses[:1], before, axis=0), poses])
    if history is None:
        history = np.zeros((config.history, num_vertices), np.float32)
    return RolloutInputs(jnp.asarray(padded[first:][None]), jnp.asarray(history, jnp.float32)[None])


def predict_segment(avatar: Avatar, poses, first: int = 0, history=None) -> Segment:
    """The avatar's rollout over frames first .. L-1 of poses (L,75), reading history (T,N)
    before `first` ('ours') or none."""
    inputs = motion_inputs(poses, first, avatar.config, avatar.context.body.num_vertices, history)
    return Segment(avatar, first, inputs, rollouts(avatar, inputs))


@jax.jit
def _encoded_steps(source: Avatar, frames: Frame, poses, target: Avatar):
    """Heights (K,N) of the surfaces of K frames of `source`, encoded for `target` along its
    body posed by poses (K,75)."""
    return jax.vmap(lambda frame, pose: target.heights_of(functools.partial(source.sdf, frame), pose))(frames, poses)


def history_from(segment: Segment, target: Avatar):
    """The height history (K,N) that `target` ('ours') reads from the K frames a baseline
    predicted: each frame's SDF as `segment_meshes` meshes it (extremities held at the first
    frame's), re-encoded in the target's height convention, as its own rollout re-encodes
    its predictions."""
    frames = jax.tree_util.tree_map(lambda x: x[0], segment.result.frames)
    poses = segment.inputs.poses[0, segment.avatar.config.pose_frames - 1 :]
    return _encoded_steps(segment.avatar, frames, poses, target)


def predict(avatar: Avatar, poses, baseline: Avatar | None = None) -> list[Segment]:
    """The segments predicting every frame of poses (L,75): one rollout of a
    non-autoregressive avatar, or for 'ours' the baseline's first T frames then Ours' rollout
    from the heights of those; the latent baselines start from T copies of the training
    frames' mean embedding, a motion having no scans to fit their history to."""
    if avatar.config.uses_latents:
        mean = training_mean(avatar)
        return [predict_segment(avatar, poses, 0, jnp.broadcast_to(mean, (avatar.config.history, *mean.shape)))]
    if not avatar.config.uses_heights:
        return [predict_segment(avatar, poses)]
    if baseline is None:
        raise ValueError("ours needs a pose baseline run for its first frames")
    frames = avatar.config.history
    head = predict_segment(baseline, poses[:frames])
    return [head, predict_segment(avatar, poses, frames, history_from(head, avatar))]


def segment_meshes(segment: Segment, settings: EvaluationConfig):
    """Yields (frame, MeshResult) for every frame of the segment."""
    for step in range(1, segment.num_frames + 1):
        yield segment.first + step - 1, frame_mesh(segment.avatar, frame_at(segment.result, 0, step), settings)


# --- output --------------------------------------------------------------------------------


def write_ply(path, vertices, faces) -> None:
    """Writes a mesh, vertices (V,3) and faces (F,3), as a binary PLY, atomically."""
    with files.atomic_path(path) as tmp:
        # The temporary name ends in .tmp, so the format is named explicitly.
        trimesh.Trimesh(vertices, faces, process=False).export(tmp, file_type="ply")


def render_frames(meshes: list[MeshResult], poses, body: BodyModel, labels: list[str]) -> list[np.ndarray]:
    """One (H,W,3) uint8 picture per mesh, all seen by one camera, each mesh coloured by the
    distance of its vertices to the body posed by its pose (L,75) and labelled (so that no two
    frames are identical and a GIF keeps them all). Empty meshes show the background."""
    faces = np.asarray(body.faces)
    bodies = list(pose_body(body, np.asarray(poses))[0])
    surfaces = [mesh.vertices for mesh in meshes if len(mesh.faces)]
    # With no surface at all, the bodies still give the framing of the (empty) pictures.
    camera = render.camera_for(surfaces or bodies)
    pictures = []
    for mesh, posed, label in zip(meshes, bodies, labels):
        colors = None
        if len(mesh.faces):
            distances = closest_distances(mesh.vertices, posed, faces)
            colors = render.error_colors(distances, COLOR_RANGE, cmap="YlOrRd")
        image = render.render_mesh(mesh.vertices, mesh.faces, camera, vertex_colors=colors)
        pictures.append(render.side_by_side([image], [label]))
    return pictures


def _remove_stale_frames(frames_dir: Path, written: set) -> None:
    # A previous animation in the same folder (longer, or with surfaces where this one has
    # none) must not leave PLYs that look like this one's.
    for path in frames_dir.glob("frame_*.ply"):
        if path.name not in written:
            path.unlink()


def animate(avatar: Avatar, motion: Motion, out: Path, baseline: Avatar | None, settings: EvaluationConfig,
            fps: float, show_progress: bool = True, sources: dict | None = None) -> dict:
    """Predicts, meshes (settings: the grid) and renders every frame of the motion into `out`;
    returns the animation.json record. sources {"run": path, "pose_run": path or None} are
    recorded."""
    started = time.perf_counter()
    check_motion(motion, avatar.config)
    segments = predict(avatar, motion.poses, baseline)
    frames_dir = out / "frames"
    frames_dir.mkdir(parents=True, exist_ok=True)
    meshes, methods, per_frame, empty, written = [], [], [], [], set()
    with tqdm(total=len(motion.poses), desc=f"animate {avatar.config.method}", unit="frame",
              disable=not show_progress) as bar:
        for segment in segments:
            method = segment.avatar.config.method
            for frame, mesh in segment_meshes(segment, settings):
                if len(mesh.faces):
                    name = f"frame_{frame:06d}.ply"
                    write_ply(frames_dir / name, mesh.vertices, mesh.faces)
                    written.add(name)
                else:
                    empty.append(frame)
                meshes.append(mesh)
                methods.append(method)
                per_frame.append({"frame": frame, "predicted_by": method, "vertices": len(mesh.vertices),
                                  "faces": len(mesh.faces)})
                bar.update(1)
    _remove_stale_frames(frames_dir, written)
    labels = [f"frame {t} ({PAPER_NAMES[m]})" for t, m in enumerate(methods)]
    render.save_gif(out / "animation.gif", render_frames(meshes, motion.poses, avatar.context.body, labels), fps)
    record = {
        "motion": {"source": motion.source, "format": motion.kind, "fps": motion.fps},
        "frames": len(motion.poses),
        "method": avatar.config.method,
        "run": (sources or {}).get("run"),
        "pose_run": (sources or {}).get("pose_run") if avatar.config.uses_heights else None,
        "history_frames_from_pose_run": segments[0].num_frames if avatar.config.uses_heights else 0,
        "mesh_resolution": settings.mesh_resolution,
        "evaluation": dataclasses.asdict(settings),
        "gif_fps": fps,
        "seconds": round(time.perf_counter() - started, 2),
        "empty_frames": empty,
        "per_frame": per_frame,
    }
    files.write_json(out / "animation.json", record)
    return record


# --- command line --------------------------------------------------------------------------


def recorded_config(run: Path) -> ModelConfig:
    """The model config RUN/config.json records: what a run is, known before the slow load."""
    return RunDir(run).config().model


def pose_run_for(run: Path, config: ModelConfig, pose_run: Path | None) -> Path | None:
    """The pose baseline run that 'ours' (config) starts from: pose_run, else RUN/../pose;
    None for the other methods, which refuse a pose_run they would not read."""
    if not config.uses_heights:
        if pose_run is not None:
            raise ValueError(f"--pose-run is only read by ours; {run} is a {config.method} run")
        return None
    if pose_run is None:
        # Through the OS's '..', so a symlinked run finds the sibling of what it points to.
        pose_run = (run / ".." / "pose").resolve()
        if not pose_run.is_dir():
            raise ValueError(f"ours needs a pose baseline run for its first {config.history} frames (a motion has "
                             f"no ground-truth surface to start from): none at {pose_run}; pass --pose-run DIR")
    return pose_run


def check_baseline(avatar: Avatar, baseline: Avatar, baseline_path: Path) -> None:
    """Raises a ValueError unless `baseline` can start `avatar`: non-autoregressive, same body."""
    if baseline.config.uses_heights:
        raise ValueError(f"--pose-run {baseline_path} is an {baseline.config.method} run; ours starts from a "
                         "non-autoregressive baseline (pose)")
    same_body = all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in (
        (avatar.context.body.v_template, baseline.context.body.v_template),
        (avatar.context.body.faces, baseline.context.body.faces)))
    if not same_body:
        raise ValueError(f"{baseline_path} was trained on another body than the avatar")


def mesh_settings(run: Path, resolution: int) -> EvaluationConfig:
    """The run's own evaluation grid settings at another resolution."""
    try:
        return dataclasses.replace(RunDir(run).config().evaluation, mesh_resolution=resolution)
    except ValueError as error:
        if "mesh_resolution" not in str(error):
            raise
        raise ValueError(f"--mesh-resolution must be 16 times a power of two (16, 32, 64, 128, 256, ...), "
                         f"got {resolution}") from None


def _default_out(run: Path, spec: str) -> Path:
    name = spec.replace(":", "-") if spec.startswith(SYNTHETIC_PREFIX) else Path(spec).stem
    return run / f"animation-{name}"


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog="python -m experiments.animate", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, required=True, help="a finished training run")
    parser.add_argument("--motion", required=True,
                        help=f"an AMASS .npz, an AIST++ .pkl or {SYNTHETIC_PREFIX}<name> "
                             f"(e.g. {SYNTHETIC_PREFIX}dance)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default RUN/animation-<motion>)")
    parser.add_argument("--pose-run", type=Path, default=None,
                        help="the pose baseline run that starts ours (default RUN/../pose)")
    parser.add_argument("--frames", type=int, default=None, help="animate the first N frames only")
    parser.add_argument("--mesh-resolution", type=int, default=128,
                        help="marching-cubes cells on the longest axis, 16 times a power of two (default 128)")
    parser.add_argument("--fps", type=float, default=30.0,
                        help="GIF frame rate (default 30; GIF delays below 20 ms are slowed down by most viewers)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    keep_freed_host_memory()  # before jax's backend starts its threads (autoavatar_jax.host)
    args = parse_args(argv)
    try:
        settings = mesh_settings(args.run, args.mesh_resolution)
        if not args.fps > 0:
            raise ValueError(f"--fps must be positive, got {args.fps}")
        # Everything that can be checked without the runs is, before their slow load. An
        # AMASS fit turns about the avatar's root joint, so it is read once the avatar is.
        config = recorded_config(args.run)
        pose_run = pose_run_for(args.run, config, args.pose_run)
        motion = None if motion_kind(args.motion) == "amass" else read_motion(args.motion, frames=args.frames)
        if motion is not None:
            check_motion(motion, config)
        out = args.out or _default_out(args.run, args.motion)
        out.mkdir(parents=True, exist_ok=True)
        avatar, _ = load_run(args.run)
        baseline = None
        if pose_run is not None:
            baseline, _ = load_run(pose_run)
            check_baseline(avatar, baseline, pose_run)
        if motion is None:
            motion = read_motion(args.motion, np.asarray(avatar.context.body.rest_joints())[0], args.frames)
        if abs(motion.fps - motions.FPS) > 1e-6:
            print(f"warning: {motion.source} is at {motion.fps:g} fps; the avatar learnt its dynamics at "
                  f"{motions.FPS:g} fps, one pose per frame, so its soft tissue moves as if the motion played "
                  f"at {motions.FPS:g} fps", file=sys.stderr)
        sources = {"run": str(args.run.absolute()), "pose_run": None if pose_run is None else str(pose_run.absolute())}
        record = animate(avatar, motion, out, baseline, settings, args.fps, show_progress=not args.quiet,
                         sources=sources)
    except (ValueError, OSError, KeyError) as error:
        print(f"error: {files.describe_error(error)}", file=sys.stderr)
        return 2
    print(f"animated {record['frames']} frames with {record['method']} in {record['seconds']} s: {out} "
          f"({len(record['empty_frames'])} without a surface)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
