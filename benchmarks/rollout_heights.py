"""Height error of trained runs' evaluation rollouts, per method, split and step, as JSON.

python benchmarks/rollout_heights.py --cache CACHE --runs RUN [RUN ...] [--horizon 4]
    [--max-starts 4] [--splits interpolation,extrapolation] [--untrained]

A cheap stand-in for the mesh metrics while a model is being sized or tuned: each run rolls
out from every 20th frame of the splits (the paper's protocol on interpolation and
extrapolation; `--splits train` tunes without looking at them), and every step's predicted
surface is encoded as signed heights and compared with the cached ground-truth heights (mean
absolute difference over the vertices where the scan has a crossing, mm), over all vertices,
off head, hands and feet ("_off_extremities") and on the soft regions whose tissue moves
("_soft", `softtissue.soft_vertices`). The "_bias_mm" entries are the signed mean difference
(negative: the predicted surface lies inside the scan's), which shows a surface that sinks or
swells step by step. "predicted" is the run's own rollout, "body" the same error for the
fitted body itself (all heights zero), "hold" for the heights of the frame before each start
held (0 where they have no crossing). --untrained adds each run's untrained model (the one
its training started from) as "<method>_untrained".
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from autoavatar_jax.host import add_allocator_flag, allocator_choice

# Before numpy and jax start their threads (autoavatar_jax.host).
HOST_ALLOCATOR = allocator_choice(sys.argv)

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.data.cache import Cache
from autoavatar_jax.data.softtissue import soft_vertices
from autoavatar_jax.evaluate import height_errors, reads_before, rollout_inputs, rollouts, start_frames
from autoavatar_jax.model.heights import crossed
from autoavatar_jax.runs import load_run, untrained_avatar


@jax.jit
def encoded_frames(avatar, frames):
    """Each frame's surface as heights: (S,K,...) frames -> (S,K,N)."""
    return jax.vmap(jax.vmap(avatar.encode))(frames)


def _mean_by_step(errors) -> dict:
    return {str(k + 1): round(float(v), 3) for k, v in enumerate(np.mean(errors, axis=0))}


def split_errors(avatar, config, cache: Cache, split: str, horizon: int, max_starts: int) -> dict:
    """{prediction + ('_mm' | '_bias_mm') + ('' | '_off_extremities' | '_soft'): {step: mm}}
    over `split`'s rollout starts."""
    model = avatar.config
    regions = (("", slice(None)), ("_off_extremities", np.asarray(avatar.context.extremity) < 0.5),
               ("_soft", soft_vertices(cache.body())))
    errors = {}
    for name, start, stop in cache.split(split):
        arrays = cache.arrays(name)
        poses, heights = np.asarray(arrays["poses"]), np.asarray(arrays["heights"])
        firsts = start + start_frames(stop - start, reads_before(model), horizon, config.evaluation.every)
        firsts = firsts[:max_starts]
        if not len(firsts):
            continue
        inputs = rollout_inputs(poses, heights, firsts, model, horizon)
        result = rollouts(avatar, inputs, config.evaluation.warm_bracket)
        predicted = result.heights if model.uses_heights else encoded_frames(avatar, result.frames)
        truth = np.stack([heights[f : f + horizon] for f in firsts])
        held = heights[firsts - 1]
        held = np.where(crossed(held, model.h_min, model.h_max), held, 0.0)
        candidates = {"predicted": np.asarray(predicted), "body": np.zeros_like(truth),
                      "hold": np.broadcast_to(held[:, None], truth.shape)}
        for key, values in candidates.items():
            for suffix, mask in regions:
                for measure, signed in (("_mm", False), ("_bias_mm", True)):
                    error = height_errors(jnp.asarray(values[..., mask]), jnp.asarray(truth[..., mask]),
                                          model.h_min, model.h_max, signed=signed)
                    errors.setdefault(key + measure + suffix, []).append(np.asarray(error) * 1000)
    return {key: _mean_by_step(values) for key, values in errors.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", required=True)
    parser.add_argument("--runs", nargs="+", required=True)
    parser.add_argument("--horizon", type=int, default=4)
    parser.add_argument("--max-starts", type=int, default=4, help="starts per sequence at most")
    parser.add_argument("--splits", default="interpolation,extrapolation", help="comma-separated cache splits")
    parser.add_argument("--untrained", action="store_true", help="also each run's untrained model")
    add_allocator_flag(parser)
    args = parser.parse_args()
    cache = Cache(args.cache)
    report = {"host_allocator": HOST_ALLOCATOR}
    for run in args.runs:
        avatar, config = load_run(run, cache)
        avatars = {avatar.config.method: avatar}
        if args.untrained:
            avatars[f"{avatar.config.method}_untrained"] = untrained_avatar(cache, config)
        for label, candidate in avatars.items():
            for split in args.splits.split(","):
                started = time.perf_counter()
                entry = split_errors(candidate, config, cache, split, args.horizon, args.max_starts)
                entry["seconds"] = round(time.perf_counter() - started, 1)
                report.setdefault(split, {})[label] = entry
                print(json.dumps({"method": label, "split": split, **entry}), flush=True)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
