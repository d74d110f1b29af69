"""What each of the original implementation's conventions (`model.original`, selected by
`ModelConfig.official_conventions`) changes on the built-in synthetic subject, as JSON.

python benchmarks/official_conventions.py [--uv 64,128,256] [--sequences jumping_jacks,one_leg_jump]
    [--frames 3] [--feet-grid 32] [--channels 8] [--seed 0] [--work DIR] [--out FILE.json]

The subject (`--sequences`, `--frames` each) is generated and prepared with the smoke preset
under `--work` (kept, and reused by a later run) or a temporary folder. One entry per item,
each measured with everything else the same:

- `raster`, per UV size: texels covered by this project's raster (v up, 1.5-texel dilation)
  and the original's (v down, none), texels under another triangle once the original's rows
  are flipped back, and the error (mm) of a to_uv -> from_uv round trip of the template's
  coordinates through each.
- `sampling`, per UV size, on the original's texel tables: vertices with a bilinear tap off the
  map or on an empty texel, the share of the original's reads that falls there, and how far
  the original's reads (zeros off the map, copies padded with the first) of one map (the
  template's coordinates) are from this project's (border clamped, each copy once).
- `quaternion`: over the subject's fitted poses (the cache) and the generator's motions (all
  DFaust motions and the unseen one, full length), the joint rotations past pi, where the two
  quaternions differ in sign, and the largest difference of the localised pose features; and
  the same motions with every rotation written past pi (the same rotations).
- `hold`, per UV size: the original's UV-space hold of head, hands and feet against this
  project's per-vertex hold of the same smooth random feature maps (unit std), at the
  observers and over all vertices; again with the maps zero off the charts.
- `feet_rule`: on a grid around the feet of the last frame of the first sequence, the points
  where the rule changes the SDF's value or sign, for the posed body's signed distance, the
  scan's, and an untrained avatar with the original's conventions.
- `re_encoding`: every cached frame's heights of its scan's signed distance (exact distance,
  signed by `metrics.scan_inside`) along the fitted body's normals by the original's
  re-encoding and by this project's (`model.frame.encode_heights`'s settings), against the
  exact crossing (the same root find to 1e-7 m). The cache's ray-cast heights are compared
  too: a ray sees crossings between two of the 5 samples that neither procedure brackets.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.ndimage

from autoavatar_jax import files
from autoavatar_jax.body.model import pose_body
from autoavatar_jax.body.observers import extremity_mask, farthest_point_observers, joint_association
from autoavatar_jax.body.synthetic import synthetic_body
from autoavatar_jax.body.uv import from_uv, rasterize, to_uv
from autoavatar_jax.configs import get_config
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.data.motions import DEFAULT_LENGTHS, motion
from autoavatar_jax.data.prepare import prepare_cache
from autoavatar_jax.data.synthetic4d import SUBJECT, generate_subject
from autoavatar_jax.metrics import closest_distances, scan_inside
from autoavatar_jax.model import features as F
from autoavatar_jax.model import original
from autoavatar_jax.model.autoavatar import ModelConfig
from autoavatar_jax.model.frame import frame_geometry, frame_neighbours, freeze_extremities
from autoavatar_jax.model.heights import crossed, signed_heights
from autoavatar_jax.runs import untrained_avatar

# The exact crossing: the project's root find run to this tolerance (m), with this many steps.
EXACT_ATOL = 1e-7
EXACT_STEPS = 100
# A change of the SDF smaller than this (m) is float rounding, not the feet rule.
ROUNDING = 1e-6


def _mm(error_m, mask=None) -> dict:
    """max, mean and 99th percentile of |error_m| (any shape, metres; where mask) in mm."""
    error = 1000.0 * np.abs(np.asarray(error_m, np.float64))
    error = error[mask] if mask is not None else error.ravel()
    if error.size == 0:
        return {"max": 0.0, "mean": 0.0, "p99": 0.0}
    return {"max": round(float(error.max()), 4), "mean": round(float(error.mean()), 4),
            "p99": round(float(np.percentile(error, 99)), 4)}


def rows_down(layout):
    """The layout with v measured downward: the original's, as `original.raster` makes it."""
    return dataclasses.replace(layout, verts_uv=np.stack([layout.verts_uv[:, 0], 1.0 - layout.verts_uv[:, 1]], -1))


def round_trip_mm(raster, field) -> dict:
    """The error (mm) per vertex of field (N,3) m after to_uv -> from_uv through raster."""
    error = np.linalg.norm(np.asarray(from_uv(raster, to_uv(raster, jnp.asarray(field)))) - field, axis=-1)
    return {**_mm(error), "vertices_over_1mm": int((error > 1e-3).sum())}


def raster_item(layout, template, resolution: int) -> dict:
    """Item 1 at one UV size: coverage, triangles and round trips of both rasters."""
    ours, theirs = rasterize(layout, resolution), original.raster(layout, resolution)
    # Row r of the original's map holds the texel centres of this project's row S-1-r.
    our_mask, their_mask = np.asarray(ours.texel_mask), np.asarray(theirs.texel_mask)[::-1]
    both = our_mask & their_mask
    other_triangle = both & (np.asarray(ours.texel_vertices) != np.asarray(theirs.texel_vertices)[::-1]).any(-1)
    barycentric = np.abs(np.asarray(ours.texel_weights) - np.asarray(theirs.texel_weights)[::-1])[both]
    return {
        "texels_covered": {"project": int(our_mask.sum()), "original": int(their_mask.sum())},
        "texels_covered_by_one_only": {"project": int((our_mask & ~their_mask).sum()),
                                       "original": int((their_mask & ~our_mask).sum())},
        "texels_other_triangle": int(other_triangle.sum()),
        "max_barycentric_difference": float(barycentric.max(initial=0.0)),
        "round_trip_mm": {"project": round_trip_mm(ours, template), "original": round_trip_mm(theirs, template)},
    }


def taps_off_map(layout, resolution: int) -> np.ndarray:
    """(N,) True where a bilinear read at one of a vertex's UV copies has a tap of non-zero
    weight outside the resolution^2 map (the original's zeros, this project's clamped border)."""
    v2uv = layout.v2uv
    uv = rows_down(layout).verts_uv[np.where(v2uv >= 0, v2uv, 0)] * resolution - 0.5
    low = np.floor(uv)
    off = (low < 0) | ((low + 1 >= resolution) & (uv > low))
    return (off.any(-1) & (v2uv >= 0)).any(-1)


def taps_on_empty(raster) -> np.ndarray:
    """(N,) True where a vertex's read has a tap of non-zero weight on a texel without a triangle."""
    empty = ~np.asarray(raster.texel_mask).ravel()
    return (empty[np.asarray(raster.sample_texels)] & (np.asarray(raster.sample_weights) > 0)).any(-1)


def weight_off_charts(raster) -> np.ndarray:
    """(N,) the share of each vertex's read that falls on empty texels or off the map: what
    a read of a constant field on the charts, zero elsewhere, loses."""
    covered = np.asarray(raster.texel_mask).ravel()[np.asarray(raster.sample_texels)]
    return 1.0 - np.sum(np.asarray(raster.sample_weights) * covered, axis=-1)


def sampling_item(layout, template, resolution: int) -> dict:
    """Item 2 at one UV size, on the original's texel tables (v down, no dilation)."""
    theirs = original.raster(layout, resolution)
    clamped = rasterize(rows_down(layout), resolution, dilation=0.0)
    uv_map = to_uv(theirs, jnp.asarray(template))
    difference = np.linalg.norm(np.asarray(from_uv(theirs, uv_map)) - np.asarray(from_uv(clamped, uv_map)), axis=-1)
    lost = weight_off_charts(theirs)
    return {
        "vertices_with_tap_off_map": int(taps_off_map(layout, resolution).sum()),
        "original_read_weight_off_charts": {"vertices": int((lost > 1e-6).sum()),
                                            "mean_over_them": round(float(lost[lost > 1e-6].mean()), 4),
                                            "max": round(float(lost.max()), 4)},
        "vertices_with_tap_on_empty_texel": {"original": int(taps_on_empty(theirs).sum()),
                                             "project_taps_without_dilation": int(taps_on_empty(clamped).sum()),
                                             "project": int(taps_on_empty(rasterize(layout, resolution)).sum())},
        "from_uv_difference_mm": {**_mm(difference), "vertices_over_1mm": int((difference > 1e-3).sum())},
    }


def past_pi(poses) -> np.ndarray:
    """(T,75) poses with every non-zero joint rotation written the other way round: angle
    2 pi - theta about the opposite axis, the same rotation past pi."""
    axis_angle = poses[:, 3:].reshape(len(poses), -1, 3)
    angle = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
    scale = np.where(angle > 1e-6, 1.0 - 2.0 * np.pi / np.maximum(angle, 1e-6), 1.0)
    return np.concatenate([poses[:, :3], (axis_angle * scale).reshape(len(poses), -1)], axis=1)


def quaternion_item(body, pose_sets: dict) -> dict:
    """Item 3 for each named (T,75) pose array: rotations past pi and the largest difference
    of the quaternions (T,24,4) and of the localised pose features (T,N,92) between the
    conventions."""
    association = jnp.asarray(joint_association(body.parents))

    def measured(poses):
        poses = jnp.asarray(poses, jnp.float32)
        angle = np.linalg.norm(np.asarray(poses[:, 3:]).reshape(len(poses), -1, 3), axis=-1)
        difference = jnp.abs(original.quaternions(poses) - F.quaternions(poses))
        # `localize` is linear with non-negative weights, so the largest feature difference
        # over all frames is that of each joint's and component's largest quaternion difference.
        features = F.localize(jnp.max(difference, axis=0), body.lbs_weights, association)
        return {"frames": len(poses), "joint_rotations": int(angle.size),
                "fraction_past_pi": float((angle > np.pi).mean()), "max_angle_rad": round(float(angle.max()), 4),
                "max_quaternion_difference": float(difference.max()), "max_feature_difference": float(features.max())}

    report = {name: measured(poses) for name, poses in pose_sets.items()}
    # The same rotations stored past pi, as fits elsewhere may store them: the original's sign flips.
    report["motions_written_past_pi"] = measured(past_pi(pose_sets["motions"]))
    return report


def smooth_maps(rng, resolution: int, channels: int, count: int) -> list:
    """count random (S,S,channels) maps, Gaussian-smoothed over S/32 texels, unit std per channel."""
    maps = []
    for _ in range(count):
        noise = scipy.ndimage.gaussian_filter(rng.normal(size=(resolution, resolution, channels)),
                                              (resolution / 32, resolution / 32, 0), mode="wrap")
        maps.append(jnp.asarray(noise / noise.std(axis=(0, 1)), jnp.float32))
    return maps


def hold_item(layout, mask, observers, resolution: int, channels: int, rng) -> dict:
    """Item 4 at one UV size, on the original's raster: the UV-space hold (features - part +
    reference part) against the per-vertex hold (`freeze_extremities`) of the same maps; mask
    (N,) the head/hands/feet mask, observers (M,) indices. The maps are random everywhere, as a
    UNet writes them, and again zero off the charts, which isolates what the UV-space hold
    leaves of the texels no triangle covers."""
    raster = original.raster(layout, resolution)
    covered = np.asarray(raster.texel_mask)[..., None]
    weights = jnp.asarray(mask)
    free, frozen = mask == 0, mask == 1

    def compared(current, reference):
        features, held_features = from_uv(raster, current), from_uv(raster, reference)
        uv_hold = (features - original.extremity_part(raster, current, weights)
                   + original.extremity_part(raster, reference, weights))
        difference = np.abs(np.asarray(uv_hold - freeze_extremities(features, held_features, weights))).max(-1)
        moved = np.abs(np.asarray(uv_hold - features)).max(axis=-1)
        short = np.abs(np.asarray(uv_hold - held_features)).max(axis=-1)
        summary = lambda where: {"max": round(float(difference[where].max()), 4),
                                 "mean": round(float(difference[where].mean()), 5),
                                 "over_1e-3": int((difference[where] > 1e-3).sum())}
        return {"observers": summary(observers), "vertices": summary(slice(None)),
                "vertices_masked_0_moved_over_1e-3": int((free & (moved > 1e-3)).sum()),
                "vertices_masked_1_off_reference_over_1e-3": int((frozen & (short > 1e-3)).sum())}

    maps = smooth_maps(rng, resolution, channels, 2)
    return {"maps": compared(*maps), "maps_zero_off_charts": compared(*(m * covered for m in maps)),
            "vertices_masked_1_with_tap_on_empty_texel": int((frozen & taps_on_empty(raster)).sum())}


def mesh_sdf(vertices, faces):
    """The signed distance (negative inside) of a mesh (V,3), (F,3) oriented outward, as a host
    function of points (...,3) -> (...,) float32: the exact distance, signed by the
    pseudo-normal inside test that evaluation applies to open scans (`metrics.scan_inside`)."""

    def sdf(points):
        flat = np.asarray(points, np.float64).reshape(-1, 3)
        distance = closest_distances(flat, vertices, faces)
        return np.where(scan_inside(vertices, faces, flat), -distance, distance).reshape(points.shape[:-1]).astype(
            np.float32)

    return sdf


def traced(host_sdf):
    """A host SDF as a jax function (P,3) -> (P,), callable under jit and vmap."""
    return lambda points: jax.pure_callback(host_sdf, jax.ShapeDtypeStruct(points.shape[:-1], jnp.float32), points,
                                            vmap_method="expand_dims")


def rule_changes(sdf, ruled) -> dict:
    """Where the feet rule moved sdf (P,) to ruled (P,): fractions of the points, and the
    largest change."""
    sdf, ruled = np.asarray(sdf), np.asarray(ruled)
    return {"fraction_inside": round(float((sdf < 0).mean()), 5),
            "fraction_value_changed": round(float((np.abs(ruled - sdf) > ROUNDING).mean()), 5),
            "fraction_sign_changed": round(float((np.sign(ruled) != np.sign(sdf)).mean()), 5),
            "max_change_mm": round(1000.0 * float(np.abs(ruled - sdf).max()), 3)}


def feet_item(cache: Cache, name: str, grid: int, margin: float) -> dict:
    """Item 5 on the last frame of sequence `name`: the grid of grid^3 points around the
    feet, the rule applied to three SDFs with the same observers' geometry."""
    config = get_config("smoke", model=dict(additions=None, official_conventions=True))
    avatar = untrained_avatar(cache, config)
    model = avatar.config
    poses, heights = np.asarray(cache.array(name, "poses")), np.asarray(cache.array(name, "heights"))
    t = len(poses) - 1
    # A short sequence repeats its first frame as the history the model reads.
    frame = jax.jit(avatar.frame)(jnp.asarray(heights[np.clip(np.arange(t - model.history + 1, t + 1), 0, None)]),
                                  jnp.asarray(poses[np.clip(np.arange(t - model.pose_frames + 1, t + 1), 0, None)]))
    body = avatar.context.body
    feet = original.feet_weights(body.lbs_weights)
    posed = np.asarray(frame.vertices)
    on_feet = posed[np.asarray(feet) > 0.5]
    low, high = on_feet.min(0) - margin, on_feet.max(0) + margin
    axes = [np.linspace(low[i], high[i], grid) for i in range(3)]
    points = jnp.asarray(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3), jnp.float32)
    indices = frame_neighbours(frame, points, model.neighbours)
    distance, cosine = frame_geometry(frame, points, indices)
    nearest_feet = feet[avatar.context.observers][indices[:, 0]]
    applies = (cosine[:, 0] > 0) & (jnp.mean(distance[:, :4], axis=-1) > original.FEET_DISTANCE) & (nearest_feet > 0)
    report = {"points": int(points.shape[0]), "box_m": [low.round(3).tolist(), high.round(3).tolist()],
              "fraction_where_rule_applies": round(float(applies.mean()), 5)}
    scan_vertices, scan_faces = cache.scan(name, t)
    for label, host_sdf in (("body", mesh_sdf(posed, np.asarray(body.faces))),
                            ("scan", mesh_sdf(scan_vertices, scan_faces))):
        sdf = jnp.asarray(host_sdf(np.asarray(points)))
        report[label] = rule_changes(sdf, original.feet_rule(sdf, distance, cosine, nearest_feet))
    decoded = jax.jit(avatar.sdf, static_argnames="evaluation")
    report["untrained_avatar"] = rule_changes(decoded(frame, points), decoded(frame, points, evaluation=True))
    return report


def re_encoding_item(cache: Cache, h_min: float, h_max: float) -> dict:
    """Item 6 over every cached frame: heights (N,) of the scan's signed distance along the
    fitted body's normals by the original's procedure, this project's and the exact one."""
    defaults = ModelConfig()
    project = dict(max_steps=defaults.height_max_steps, atol=defaults.height_atol, rtol=0.0)
    exact = dict(max_steps=EXACT_STEPS, atol=EXACT_ATOL, rtol=0.0)
    found = {key: [] for key in ("original", "project", "exact", "ray_cast")}
    for name in cache.sequences:
        poses = np.asarray(cache.array(name, "poses"))
        vertices, normals = pose_body(cache.body(), poses)
        found["ray_cast"] += list(np.asarray(cache.array(name, "heights")))
        for t in range(len(poses)):
            sdf = traced(mesh_sdf(*cache.scan(name, t)))
            v, n = jnp.asarray(vertices[t]), jnp.asarray(normals[t])
            # Each frame's scan is another callback, so each frame traces anew.
            found["original"].append(jax.jit(lambda v, n: original.encode_heights(sdf, v, n, h_min, h_max))(v, n))
            found["project"].append(jax.jit(lambda v, n: signed_heights(sdf, v, n, h_min, h_max, **project))(v, n))
            found["exact"].append(jax.jit(lambda v, n: signed_heights(sdf, v, n, h_min, h_max, **exact))(v, n))
    heights = {key: np.stack([np.asarray(h) for h in value]) for key, value in found.items()}
    lines = {key: np.asarray(crossed(h, h_min, h_max)) for key, h in heights.items()}
    # The original's bracket after its bisections (6.25 mm for the paper's range).
    bracket = (h_max - h_min) / (original.SAMPLES - 1) / 2**original.BISECTIONS

    def against_exact(key):
        difference = heights[key] - heights["exact"]
        both = lines[key] & lines["exact"]
        return {"all_lines": _mm(difference), "lines_crossed_in_both": _mm(difference, both),
                "lines_over_0.1mm": int((np.abs(difference) > 1e-4).sum()),
                "lines_crossed_in_one_only": int((lines[key] != lines["exact"]).sum()),
                "lines_crossed_in_both_beyond_original_bracket": int((both & (np.abs(difference) > bracket)).sum())}

    return {"frames": int(heights["exact"].shape[0]), "lines": int(heights["exact"].size),
            "fraction_crossed_exact": round(float(lines["exact"].mean()), 4),
            "original_minus_exact_mm": against_exact("original"), "project_minus_exact_mm": against_exact("project"),
            "original_minus_project_mm": _mm(heights["original"] - heights["project"]),
            "ray_cast_minus_exact_mm": against_exact("ray_cast"),
            "settings": {"project": project, "exact": exact,
                         "original": {"samples": original.SAMPLES, "bisections": original.BISECTIONS}}}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--uv", default="64,128,256", help="UV sizes of the raster, sampling and hold items")
    parser.add_argument("--sequences", default="jumping_jacks,one_leg_jump", help="sequences of the subject")
    parser.add_argument("--frames", type=int, default=3, help="frames per sequence (every one is re-encoded)")
    parser.add_argument("--feet-grid", type=int, default=32, help="grid points per axis around the feet")
    parser.add_argument("--feet-margin", type=float, default=0.05, help="metres around the feet's box")
    parser.add_argument("--channels", type=int, default=8, help="channels of the hold's random maps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", type=Path, default=None, help="keep the subject and cache here (default: temporary)")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args()
    started = time.perf_counter()
    resolutions = [int(s) for s in args.uv.split(",")]
    rng = np.random.default_rng(args.seed)
    body, layout = synthetic_body()
    template = np.asarray(body.v_template)
    seconds = {}

    def timed(key, fn, *fn_args, **fn_kwargs):
        start = time.perf_counter()
        result = fn(*fn_args, **fn_kwargs)
        seconds[key] = round(time.perf_counter() - start, 1)
        return result

    report = {"device": str(jax.devices()[0]), "vertices": body.num_vertices, "uv_sizes": resolutions}
    report["raster"] = timed("raster", lambda: {str(s): raster_item(layout, template, s) for s in resolutions})
    copies = (layout.v2uv >= 0).sum(axis=1)
    report["sampling"] = {
        # Padding with the first copy reweights the average of a vertex with 1 < copies < K.
        "vertices_with_copies": {str(k): int((copies == k).sum()) for k in range(1, copies.max() + 1)},
        **timed("sampling", lambda: {str(s): sampling_item(layout, template, s) for s in resolutions})}

    with contextlib.ExitStack() as stack:
        work = args.work or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="official-conventions-")))
        timed("subject", generate_subject, work / "data", frames=args.frames, sequences=args.sequences.split(","),
              body=(body, layout), show_progress=False)
        timed("cache", prepare_cache, work / "data", SUBJECT, work / "cache", "smoke", show_progress=False)
        cache = Cache(work / "cache")
        cached_poses = np.concatenate([np.asarray(cache.array(name, "poses")) for name in cache.sequences])
        report["quaternion"] = timed("quaternion", quaternion_item, body, {
            "cache": cached_poses, "motions": np.concatenate([motion(name) for name in DEFAULT_LENGTHS])})
        mask = extremity_mask(np.asarray(body.lbs_weights))
        observers = farthest_point_observers(template)
        report["hold"] = timed("hold", lambda: {
            str(s): hold_item(layout, mask, observers, s, args.channels, rng) for s in resolutions})
        report["feet_rule"] = timed("feet_rule", feet_item, cache, next(iter(cache.sequences)), args.feet_grid,
                                    args.feet_margin)
        report["re_encoding"] = timed("re_encoding", re_encoding_item, cache, *cache.height_range)
    report["seconds"] = {**seconds, "total": round(time.perf_counter() - started, 1)}
    print(json.dumps(report, indent=1))
    if args.out is not None:
        files.write_json(args.out, report, indent=1)


if __name__ == "__main__":
    main()
