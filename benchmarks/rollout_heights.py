"""Height error of trained runs' evaluation rollouts, per method, split and step, as JSON.

python benchmarks/rollout_heights.py --cache CACHE --runs RUN [RUN ...] [--horizon 4]
    [--max-starts 4]

A cheap stand-in for the mesh metrics while a model is being sized: each run rolls out from
every 20th frame of the interpolation and extrapolation splits (the paper's protocol), and
every step's predicted surface is encoded as signed heights and compared with the cached
ground-truth heights (mean absolute difference over the vertices where the scan has a
crossing, mm). "body" is the same error for the fitted body itself (all heights zero).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.data.prepare import load_sequence_arrays
from autoavatar_jax.evaluate import (
    evaluation_ranges,
    height_errors,
    rollout,
    rollout_inputs,
    start_frames,
    step_sdf,
)
from autoavatar_jax.model.autoavatar import encode_heights
from autoavatar_jax.train import load_run


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", required=True)
    parser.add_argument("--runs", nargs="+", required=True)
    parser.add_argument("--horizon", type=int, default=4)
    parser.add_argument("--max-starts", type=int, default=4)
    args = parser.parse_args()
    report = {}
    for run in args.runs:
        config, params, context = load_run(run, args.cache)
        model_config = config.model_config()
        roll = jax.jit(rollout, static_argnums=(2, 4))

        @jax.jit
        def heights_of_steps(params, poses, history, predicted, reference):
            def one(poses, history, predicted, reference):
                return jnp.stack([
                    encode_heights(context, step_sdf(params, context, model_config, poses, history, predicted,
                                                     reference, k), poses[model_config.pose_frames - 2 + k],
                                   model_config)
                    for k in range(1, args.horizon + 1)
                ])
            return jax.vmap(one)(poses, history, predicted, reference)

        for split in ("interpolation", "extrapolation"):
            started = time.perf_counter()
            errors, body = [], []
            for name, start, stop in evaluation_ranges(args.cache, split):
                arrays = load_sequence_arrays(args.cache, name)
                poses, heights = np.asarray(arrays["poses"]), np.asarray(arrays["heights"])
                firsts = start + start_frames(stop - start, model_config.pose_frames - 1, horizon=args.horizon)
                firsts = firsts[: args.max_starts]
                inputs = rollout_inputs(poses, heights, firsts, model_config, args.horizon)
                predicted, reference = roll(params, context, model_config, inputs, args.horizon)
                if not model_config.uses_heights:
                    predicted = heights_of_steps(params, inputs.poses, inputs.history, predicted, reference)
                truth = jnp.asarray(np.stack([heights[f : f + args.horizon] for f in firsts]))
                errors.append(np.asarray(height_errors(predicted, truth, model_config.h_min)) * 1000)
                body.append(np.asarray(height_errors(jnp.zeros_like(truth), truth, model_config.h_min)) * 1000)
            entry = {
                "height_error_mm": {str(k + 1): round(float(v), 3) for k, v in enumerate(np.mean(errors, axis=0))},
                "body_mm": {str(k + 1): round(float(v), 3) for k, v in enumerate(np.mean(body, axis=0))},
                "seconds": round(time.perf_counter() - started, 1),
            }
            report.setdefault(split, {})[config.method] = entry
            print(json.dumps({"method": config.method, "split": split, **entry}), flush=True)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
