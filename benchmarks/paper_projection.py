"""The paper preset on this machine's first device: its stage-1 and stage-2 steps, one
evaluation start, and the projected wall time of the paper's 90000 + 7500 steps, as JSON.

python benchmarks/paper_projection.py --cache CACHE [--run RUN] [--method ours] [--steps 5]
    [--mesh-resolution 256] [--uv 64 --points 2000,2000,500 --rollout-points 500,500,250]
    [--default-allocator] [--cpu-workarounds on|off]

Meant for a GPU (the paper trains on one), and runs anywhere. The steps are timed as
`benchmarks/train_step.py` times them. The evaluation start is the paper's protocol for one
start: the 30-step rollout, one mesh at --mesh-resolution and the inside test at the cube
points around the posed body's vertices that the volume change scores. With --run the start
uses that trained avatar; without it, a freshly initialised one of the preset, whose
re-encoding may find no crossing and so stop its root finds early (the time is then a lower
bound; the JSON says which). The size flags exist to try the script on a small machine first;
--cpu-workarounds on times a GPU with `autoavatar_jax.cpu`'s gradients (off there by default).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys

from autoavatar_jax.host import add_allocator_flag, allocator_choice

# Before numpy and jax start their threads (autoavatar_jax.host).
HOST_ALLOCATOR = allocator_choice(sys.argv)

import jax
import jax.numpy as jnp
import numpy as np
from evaluation_cost import _timed
from train_step import stand_in_caches, time_stage

from autoavatar_jax import evaluate
from autoavatar_jax.configs import get_config
from autoavatar_jax.cpu import add_workarounds_flag, workarounds_choice
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.metrics import cube_offsets
from autoavatar_jax.model.avatar import Avatar
from autoavatar_jax.runs import init_state, load_run
from autoavatar_jax.train import load_training_data

# The aim on one H100: the paper's 97500 steps in about an hour.
TARGET_SECONDS_PER_STEP = 0.037


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", required=True)
    parser.add_argument("--run", default=None, help="a trained run of the preset for the evaluation start")
    parser.add_argument("--method", default="ours")
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--sequences", type=int, default=2)
    parser.add_argument("--mesh-resolution", type=int, default=None)
    parser.add_argument("--uv", type=int, default=None)
    parser.add_argument("--points", default=None)
    parser.add_argument("--rollout-points", default=None)
    add_allocator_flag(parser)
    add_workarounds_flag(parser)
    args = parser.parse_args()
    cpu_workarounds = workarounds_choice(args.cpu_workarounds)
    counts = lambda text: None if text is None else tuple(int(c) for c in text.split(","))  # noqa: E731
    config = get_config("paper", method=args.method, uv_resolution=args.uv,
                        train=dict(stage1_points=counts(args.points), stage2_points=counts(args.rollout_points)),
                        evaluation=dict(mesh_resolution=args.mesh_resolution))
    cache = Cache(args.cache)
    data = load_training_data(cache, config)
    caches = stand_in_caches(cache, config, args.sequences)
    stages = {stage: time_stage(config, stage, data, caches, args.steps) for stage in (1, 2)}
    train = config.train
    projected = (train.stage1_steps * stages[1]["seconds_per_step"]
                 + train.stage2_steps * stages[2]["seconds_per_step"])

    if args.run:
        avatar, _ = load_run(args.run, cache)
    else:
        avatar = Avatar(init_state(config, data.context).params, data.context, config.model)
    settings = config.evaluation
    name = cache.split("extrapolation")[0][0]
    arrays = cache.arrays(name)
    starts = evaluate.start_frames(len(arrays["poses"]), evaluate.reads_before(config.model), settings.horizon,
                                   settings.every)
    inputs = evaluate.rollout_inputs(np.asarray(arrays["poses"]), np.asarray(arrays["heights"]), starts[:1],
                                     config.model, settings.horizon)
    result, rollout_first, rollout_seconds = _timed(lambda: evaluate.rollouts(avatar, inputs, settings.warm_bracket), 2)
    frame = evaluate.frame_at(result, 0, 8)
    mesh, mesh_first, mesh_seconds = _timed(lambda: evaluate.frame_mesh(avatar, frame, settings), 2)
    offsets = jnp.asarray(cube_offsets(settings.seed, settings.cube_points, settings.cube_size), jnp.float32)
    scored = evaluate.volume_change_vertices(avatar.context.body)
    points = (frame.vertices[scored][:, None, :] + offsets[None]).reshape(-1, 3)
    _, inside_first, inside_seconds = _timed(lambda: evaluate.inside_test(avatar, frame, points), 2)
    # A start meshes and scores every reported step and tests the inside of the frames around them.
    start_seconds = (rollout_seconds + len(settings.steps) * mesh_seconds
                     + len(settings.inside_steps) * inside_seconds)

    print(json.dumps({
        "device": str(jax.devices()[0]), "backend": jax.default_backend(), "jax": jax.__version__,
        "cpu": platform.processor() or platform.machine(), "host_allocator": HOST_ALLOCATOR,
        "cpu_workarounds": cpu_workarounds, "method": args.method,
        "config": {"uv_resolution": config.model.uv_resolution, "stage1_points": list(train.stage1_points),
                   "stage2_points": list(train.stage2_points), "mesh_resolution": settings.mesh_resolution},
        "stage1": stages[1], "stage2": stages[2],
        "projected_training_hours": round(projected / 3600, 2),
        "target_seconds_per_step": TARGET_SECONDS_PER_STEP,
        "evaluation_start": {"trained": bool(args.run), "rollout_30_steps_s": rollout_seconds,
                             "rollout_first_call_s": rollout_first, "mesh_s": mesh_seconds,
                             "mesh_first_call_s": mesh_first,
                             "mesh_query_ratio": round(mesh.queries / mesh.dense_queries, 4),
                             "inside_test_s": inside_seconds, "inside_first_call_s": inside_first,
                             "start_s": round(start_seconds, 2)},
    }, indent=1))


if __name__ == "__main__":
    main()
