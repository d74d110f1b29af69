"""Seconds per training step and compile times, per method, stage and preset, as JSON.

python benchmarks/train_step.py --cache CACHE [--presets quick,paper] [--methods ours,pose,...]
    [--stages 1,2] [--steps 3] [--sequences 2] [--uv 64] [--points 2000,2000,500]
    [--rollout-points 500,500,250] [--neighbours 20] [--decoder-hidden 128] [--no-body-prior]
    [--warm-bracket 0] [--default-allocator] [--cpu-workarounds on|off]

The size flags override every preset's values, e.g. the paper's network at UV 64:
`--presets paper --uv 64 --points 2000,2000,500 --neighbours 20 --decoder-hidden 128
--no-body-prior --methods ours --stages 1`.

Steps run exactly as `autoavatar_jax.train.train` runs them: inputs committed to the device
first, state threaded from step to step. The first call of a stage is its compile time (plus
one step); the steady state is the mean of the next `--steps` calls. Poses and heights come
from the cache, so the rollout's root finds see real surfaces; when a preset draws more
points per frame than the cache's pool holds (the paper preset on a quick cache), the pool is
tiled to size, which changes no shape the step compiles for and no cost it pays.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

from autoavatar_jax.host import add_allocator_flag, allocator_choice

# Before numpy and jax start their threads (autoavatar_jax.host).
HOST_ALLOCATOR = allocator_choice(sys.argv)

import jax
import numpy as np

from autoavatar_jax.configs import get_config
from autoavatar_jax.cpu import add_workarounds_flag, workarounds_choice
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.data.pipeline import device_cache_from_arrays, with_rollout
from autoavatar_jax.model.autoavatar import METHODS
from autoavatar_jax.train import init_state, load_training_data, train_step


def stand_in_caches(cache: Cache, config, sequences: int):
    """Stage 1 and 2 DeviceCaches of the first `sequences` training sequences, with every
    frame's point pool tiled up to what the config draws."""
    names = list(dict.fromkeys(name for name, _, _ in cache.split("train")))[:sequences]
    train = config.train
    need = max(max(train.stage1_points[:2]), max(train.stage2_points[:2]))
    arrays = {}
    for name in names:
        loaded = {k: np.asarray(v) for k, v in cache.arrays(name).items()}
        repeats = -(-need // loaded["points"].shape[1])
        for key in ("points", "normals"):
            loaded[key] = np.tile(loaded[key], (1, repeats, 1))
        arrays[name] = loaded
    history = config.model.pose_frames - 1
    ranges = [(name, 0, arrays[name]["poses"].shape[0]) for name in names]
    stage1 = device_cache_from_arrays(arrays, ranges, history=history, rollout=1)
    return {1: stage1, 2: with_rollout(stage1, train.rollout)}


def time_stage(config, stage: int, data, caches, steps: int) -> dict:
    device = jax.devices()[0]
    state, context, cache = jax.device_put((init_state(config, data.context), data.context, caches[stage]), device)
    step = train_step(config, stage)
    started = time.perf_counter()
    state, _ = step(state, cache, context)
    jax.block_until_ready(state)
    first = time.perf_counter() - started
    # The step after the first also runs before timing: nothing may compile inside the window.
    state, _ = step(state, cache, context)
    jax.block_until_ready(state)
    started = time.perf_counter()
    for _ in range(steps):
        state, _ = step(state, cache, context)
    jax.block_until_ready(state)
    seconds = (time.perf_counter() - started) / steps
    return {"compile_and_first_step_s": round(first, 2), "seconds_per_step": round(seconds, 3)}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", required=True)
    parser.add_argument("--presets", default="quick,paper")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--stages", default="1,2")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--sequences", type=int, default=2)
    parser.add_argument("--uv", type=int, default=None, help="UV resolution")
    parser.add_argument("--points", default=None, help="stage 1 points: surface,perturbed,uniform")
    parser.add_argument("--rollout-points", default=None, help="stage 2 points per rollout step")
    parser.add_argument("--neighbours", type=int, default=None)
    parser.add_argument("--decoder-hidden", type=int, default=None)
    parser.add_argument("--no-body-prior", action="store_true")
    parser.add_argument("--warm-bracket", type=float, default=None,
                        help="train.warm_bracket in metres; 0 re-encodes stage 2's rollouts with the full bracket "
                             "(default: the preset's)")
    add_allocator_flag(parser)
    add_workarounds_flag(parser)
    args = parser.parse_args()
    cpu_workarounds = workarounds_choice(args.cpu_workarounds)
    counts = lambda text: None if text is None else tuple(int(c) for c in text.split(","))  # noqa: E731
    model = dict(uv_resolution=args.uv, neighbours=args.neighbours, decoder_hidden=args.decoder_hidden)
    if args.no_body_prior:
        model["additions"] = None
    overrides = dict(model=model,
                     train=dict(stage1_points=counts(args.points), stage2_points=counts(args.rollout_points),
                                warm_bracket=args.warm_bracket))
    results = []
    for preset in args.presets.split(","):
        for method in args.methods.split(","):
            config = get_config(preset, **overrides).with_method(method)
            cache = Cache(args.cache)
            data = load_training_data(cache, config)
            caches = stand_in_caches(cache, config, args.sequences)
            for stage in (int(s) for s in args.stages.split(",")):
                entry = {"preset": preset, "method": method, "stage": stage,
                         "points": list(config.train.stage1_points if stage == 1 else config.train.stage2_points),
                         "uv_resolution": config.model.uv_resolution, "neighbours": config.model.neighbours,
                         "decoder_hidden": config.model.decoder_hidden,
                         "rollout": 1 if stage == 1 else config.train.rollout,
                         "warm_bracket": config.train.warm_bracket,
                         **time_stage(config, stage, data, caches, args.steps)}
                print(json.dumps(entry), flush=True)
                results.append(entry)
    print(json.dumps({"device": str(jax.devices()[0]), "backend": jax.default_backend(), "jax": jax.__version__,
                      "cpu": platform.processor() or platform.machine(), "host_allocator": HOST_ALLOCATOR,
                      "cpu_workarounds": cpu_workarounds,
                      "results": results}, indent=1))


if __name__ == "__main__":
    main()
