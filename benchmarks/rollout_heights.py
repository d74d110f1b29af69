"""Height error of trained runs' evaluation rollouts, per method, split and step, as JSON.

python benchmarks/rollout_heights.py --cache CACHE --runs RUN [RUN ...] [--horizon 4]
    [--max-starts 4]

A cheap stand-in for the mesh metrics while a model is being sized: each run rolls out from
every 20th frame of the interpolation and extrapolation splits (the paper's protocol), and
every step's predicted surface is encoded as signed heights and compared with the cached
ground-truth heights (mean absolute difference over the vertices where the scan has a
crossing, mm). "body" is the same error for the fitted body itself (all heights zero), "hold"
for the heights of the frame before each start held (0 where they have no crossing).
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
from autoavatar_jax.evaluate import height_errors, reads_before, rollout_inputs, rollouts, start_frames
from autoavatar_jax.model.heights import crossed
from autoavatar_jax.runs import load_run


@jax.jit
def encoded_frames(avatar, frames):
    """Each frame's surface as heights: (S,K,...) frames -> (S,K,N)."""
    return jax.vmap(jax.vmap(avatar.encode))(frames)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", required=True)
    parser.add_argument("--runs", nargs="+", required=True)
    parser.add_argument("--horizon", type=int, default=4)
    parser.add_argument("--max-starts", type=int, default=4)
    add_allocator_flag(parser)
    args = parser.parse_args()
    cache = Cache(args.cache)
    report = {"host_allocator": HOST_ALLOCATOR}
    for run in args.runs:
        avatar, config = load_run(run, cache)
        model = avatar.config
        for split in ("interpolation", "extrapolation"):
            started = time.perf_counter()
            errors, body, hold = [], [], []
            for name, start, stop in cache.split(split):
                arrays = cache.arrays(name)
                poses, heights = np.asarray(arrays["poses"]), np.asarray(arrays["heights"])
                firsts = start + start_frames(stop - start, reads_before(model), args.horizon, config.evaluation.every)
                firsts = firsts[: args.max_starts]
                inputs = rollout_inputs(poses, heights, firsts, model, args.horizon)
                result = rollouts(avatar, inputs, config.evaluation.warm_bracket)
                predicted = result.heights if model.uses_heights else encoded_frames(avatar, result.frames)
                truth = jnp.asarray(np.stack([heights[f : f + args.horizon] for f in firsts]))
                errors.append(np.asarray(height_errors(predicted, truth, model.h_min, model.h_max)) * 1000)
                body.append(np.asarray(height_errors(jnp.zeros_like(truth), truth, model.h_min, model.h_max)) * 1000)
                held = heights[firsts - 1]
                held = np.where(crossed(held, model.h_min, model.h_max), held, 0.0)
                held = jnp.asarray(np.broadcast_to(held[:, None], truth.shape))
                hold.append(np.asarray(height_errors(held, truth, model.h_min, model.h_max)) * 1000)
            entry = {
                "height_error_mm": {str(k + 1): round(float(v), 3) for k, v in enumerate(np.mean(errors, axis=0))},
                "body_mm": {str(k + 1): round(float(v), 3) for k, v in enumerate(np.mean(body, axis=0))},
                "hold_mm": {str(k + 1): round(float(v), 3) for k, v in enumerate(np.mean(hold, axis=0))},
                "seconds": round(time.perf_counter() - started, 1),
            }
            report.setdefault(split, {})[model.method] = entry
            print(json.dumps({"method": model.method, "split": split, **entry}), flush=True)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
