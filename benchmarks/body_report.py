"""The built-in body: its size, what its conversion measured, how cleanly it poses, UV
round trips and LBS timings, printed as JSON.

python benchmarks/body_report.py [--num-vertices 6890] [--render docs/figures/built_in_body.png]

--render also writes a picture of the body at rest (front and side) and in three poses.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from autoavatar_jax import render
from autoavatar_jax.body.model import lbs
from autoavatar_jax.body.synthetic import (
    BUILT_IN_SIZES,
    everyday_poses,
    flipped_faces,
    synthetic_body,
    synthetic_body_report,
)
from autoavatar_jax.body.uv import from_uv, rasterize, to_uv, uv_coverage
from autoavatar_jax.data.motions import DEFAULT_LENGTHS, motion


def timed(fn, *args, repeats=20):
    jax.block_until_ready(fn(*args))
    start = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(fn(*args))
    return (time.perf_counter() - start) / repeats


def write_render(path, model, poses):
    """Rest pose from the front and the side, then a squat, a running stride and a twist."""
    shown = [("rest", np.zeros(75, np.float32), 0.0), ("rest, side", np.zeros(75, np.float32), 90.0)]
    shown += [(name.replace("_", " "), poses[name], 25.0) for name in ("squat", "running_stride", "torso_twist_bend")]
    images = []
    for _, pose, azimuth in shown:
        vertices = np.asarray(lbs(model, jnp.asarray(pose)).vertices)
        camera = render.camera_for(vertices, width=480, height=720, azimuth_deg=azimuth)
        images.append(render.render_mesh(vertices, np.asarray(model.faces), camera))
    render.save_png(path, render.side_by_side(images, [label for label, _, _ in shown]))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--num-vertices", type=int, default=6890, choices=BUILT_IN_SIZES)
    parser.add_argument("--render", type=str, default=None, help="PNG of the body at rest and in three poses")
    args = parser.parse_args()

    start = time.perf_counter()
    model, layout = synthetic_body(args.num_vertices)
    load_seconds = time.perf_counter() - start
    vertices = np.asarray(model.v_template)
    mesh = trimesh.Trimesh(vertices, np.asarray(model.faces), process=False)

    poses = everyday_poses()
    flipped = np.asarray(flipped_faces(model, jnp.asarray(np.stack(list(poses.values())))))
    dfaust_flipped = {
        name: float(np.asarray(flipped_faces(model, jnp.asarray(motion(name), jnp.float32))).mean(axis=1).max())
        for name in DEFAULT_LENGTHS
    }
    smooth = np.stack([np.sin(4 * np.pi * vertices[:, 0]) * np.cos(4 * np.pi * vertices[:, 1]),
                       np.cos(4 * np.pi * vertices[:, 2] + vertices[:, 1])], axis=1)
    uv = {}
    for resolution in (64, 128, 256):
        raster = rasterize(layout, resolution)
        error = np.abs(np.asarray(from_uv(raster, to_uv(raster, jnp.asarray(smooth, jnp.float32)))) - smooth)
        uv[str(resolution)] = {
            **uv_coverage(raster, model.num_vertices),
            "round_trip_error_median": float(np.median(error)),
            "round_trip_error_p99": float(np.percentile(error, 99)),
        }

    pose_lbs = jax.jit(lambda p: lbs(model, p).vertices)
    key = jax.random.key(0)
    timings = {}
    for batch in (1, 64):
        p = 0.3 * jax.random.normal(key, (batch, 75))
        timings[f"lbs_batch{batch}_ms"] = 1e3 * timed(pose_lbs, p)

    if args.render:
        write_render(args.render, model, poses)

    print(json.dumps({
        "device": str(jax.devices()[0]),
        "vertices": model.num_vertices,
        "faces": int(model.faces.shape[0]),
        "uv_vertices": int(len(layout.verts_uv)),
        "load_seconds": round(load_seconds, 3),
        "height_m": float(np.ptp(vertices[:, 1])),
        "volume_m3": float(mesh.volume),
        "watertight": bool(mesh.is_watertight),
        "winding_consistent": bool(mesh.is_winding_consistent),
        "euler_number": int(mesh.euler_number),
        "conversion": synthetic_body_report(args.num_vertices),
        "flipped_face_fraction": {k: float(v) for k, v in zip(poses, flipped.mean(axis=1))},
        "flipped_face_fraction_all_poses": float(flipped.mean()),
        "dfaust_motions_worst_frame_flipped_fraction": dfaust_flipped,
        "uv": uv,
        **timings,
    }, indent=2))


if __name__ == "__main__":
    main()
