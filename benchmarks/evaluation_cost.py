"""What one evaluation start costs, component by component, as JSON.

python benchmarks/evaluation_cost.py --run RUN [--cache CACHE] [--sequence one_leg_jump]
    [--mesh-resolution 128] [--repeats 2] [--warm-bracket METRES] [--horizon 30]
    [--knn-queries 100000] [--knn-neighbours 20]
python benchmarks/evaluation_cost.py --untrained body|hold --cache CACHE [--preset quick] [--run-decoder] ...
python benchmarks/evaluation_cost.py [--preset quick] [--knn-queries 100000] [--knn-neighbours 20]

For the first start of an evaluation sequence: the rollout to the horizon (which keeps every
step's Frame, so what follows decodes only; with a warm bracket also the same rollout
re-encoded with the full bracket, and how far the two rollouts' heights differ on the lines
crossed in both; for a method that reads no history also the rollout of only the steps the
evaluation reads, side by side), one marching-cubes mesh (and its queries against the dense
grid), one inside test of the prediction at the cube points around every registration vertex, the
scan's inside fractions of one frame, and one scan-to-prediction distance. Each is timed
after a warm-up call (compile excluded; the compile time of the first call is reported
apart).

The k-NN and `Avatar.sdf` on that frame, per 10^5 queries on and near its posed surface,
with the blocked search (the k-NN before the cell list) and with the cell list side by side,
and the share of queries that fall back to the blocked search; --knn-neighbours times the
k-NN alone at other k too. Without --run, that section alone on an untrained avatar of
--preset on the built-in body, in an everyday pose.

--untrained times an untrained row of --preset instead of a run, on the cache's body; those
skip their decoder, whose output layer is zero (`Avatar.with_zero_decoder_known`), and
--run-decoder runs it, for the cost before that.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from unittest import mock

from autoavatar_jax.host import add_allocator_flag, allocator_choice

# Before numpy and jax start their threads (autoavatar_jax.host).
HOST_ALLOCATOR = allocator_choice(sys.argv)

import jax
import jax.numpy as jnp
import numpy as np

from autoavatar_jax.body.synthetic import everyday_poses, synthetic_body
from autoavatar_jax.configs import get_config
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.evaluate import (
    UNTRAINED,
    ScanFractions,
    frame_at,
    frame_mesh,
    inside_test,
    reads_before,
    rollout_inputs,
    rollouts,
    start_frames,
    steps_to_compute,
    untrained_config,
    volume_change_vertices,
)
from autoavatar_jax.metrics import cube_offsets, scan_to_prediction_mm
from autoavatar_jax.model import features as F
from autoavatar_jax.model import frame as frame_module
from autoavatar_jax.model.autoavatar import build_context
from autoavatar_jax.model.avatar import Avatar
from autoavatar_jax.model.heights import crossed
from autoavatar_jax.model.neighbours import build_cell_list, cell_candidates, knn, knn_blocked
from autoavatar_jax.runs import RunDir, init_state, load_run, untrained_avatar


def _timed(fn, repeats: int):
    started = time.perf_counter()
    result = jax.block_until_ready(fn())
    first = time.perf_counter() - started
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - started)
    return result, round(first, 3), round(float(np.median(times)), 3)


def knn_cost(avatar: Avatar, frame, count: int, repeats: int, other_neighbours=()) -> dict:
    """Seconds per 10^5 queries of the k-NN and of `Avatar.sdf` on a frame, with the blocked
    search and with the cell list, and the share of queries the cell list hands to the blocked
    search; for each k of other_neighbours the k-NN alone. Two sets of `count` world points
    along the posed body's vertex normals: within 1 cm of the surface (meshing near it, the
    inside test, the root find's later passes) and over the heights' range (the re-encoding's
    bracket samples)."""
    config = avatar.config
    rng = np.random.default_rng(0)
    vertex = rng.integers(0, frame.vertices.shape[0], count)
    offsets = {"surface": rng.uniform(-0.01, 0.01, count),
               "height_range": rng.uniform(config.h_min, config.h_max, count)}
    per_1e5 = lambda seconds: round(seconds * 1e5 / count, 4)  # noqa: E731
    after = jax.jit(lambda avatar, frame, points: avatar.sdf(frame, points))
    # Traced on its first call, under the patch below: Avatar.sdf with the blocked search.
    before = jax.jit(lambda avatar, frame, points: avatar.sdf(frame, points))
    report = {"neighbours": config.neighbours, "observers": int(frame.observers.shape[0]), "queries": count}
    for name, offset in offsets.items():
        points = frame.vertices[vertex] + jnp.asarray(offset, jnp.float32)[:, None] * frame.normals[vertex]
        local = F.to_root_frame(points, frame.joint_frames)
        entry = {}
        for k in (config.neighbours, *other_neighbours):
            suffix = "" if k == config.neighbours else f"_k{k}"
            exact = jax.jit(lambda q, o, k=k: cell_candidates(build_cell_list(o, k), q, k)[1].mean())
            entry[f"fallback_fraction{suffix}"] = round(1.0 - float(exact(local, frame.observers)), 4)
            for label, search in (("blocked", knn_blocked), ("cells", knn)):
                timed = jax.jit(lambda q, o, search=search, k=k: search(q, o, k))
                entry[f"knn_{label}{suffix}"] = per_1e5(_timed(lambda: timed(local, frame.observers), repeats)[2])
        entry["sdf_cells"] = per_1e5(_timed(lambda: after(avatar, frame, points), repeats)[2])
        # Avatar.sdf finds its neighbours through model.frame's knn: the blocked search in its place.
        with mock.patch.object(frame_module, "knn", knn_blocked):
            entry["sdf_blocked"] = per_1e5(_timed(lambda: before(avatar, frame, points), repeats)[2])
        report[name] = entry
    return report


def untrained_avatar_frame(preset: str):
    """An untrained avatar of a preset on the built-in body (`runs.init_state`'s parameters)
    and the frame it predicts from a flat history in the 'arms_raised' pose."""
    config = get_config(preset)
    body, layout = synthetic_body()
    context = build_context(body, layout, config.model)
    avatar = Avatar(init_state(config, context).params, context, config.model)
    poses = jnp.tile(jnp.asarray(everyday_poses()["arms_raised"])[None], (config.model.pose_frames, 1))
    history = jnp.zeros(config.model.history_shape(body.num_vertices), jnp.float32)
    return avatar, jax.jit(lambda avatar, history, poses: avatar.frame(history, poses))(avatar, history, poses)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", default=None, help="a trained run; without it, the k-NN section alone on an "
                                                   "untrained avatar of --preset")
    parser.add_argument("--preset", default="quick", help="the untrained avatar's preset, without --run")
    parser.add_argument("--untrained", choices=sorted(UNTRAINED), default=None,
                        help="an untrained row of --preset on --cache's body instead of a run")
    parser.add_argument("--run-decoder", action="store_true",
                        help="with --untrained, run the decoder that the row skips (its output is zero)")
    parser.add_argument("--cache", default=None)
    parser.add_argument("--sequence", default="one_leg_jump")
    parser.add_argument("--mesh-resolution", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--horizon", type=int, default=30, help="rollout steps (the paper's 30)")
    parser.add_argument("--warm-bracket", type=float, default=None,
                        help="metres; 0 re-encodes with the full bracket (default: the run's evaluation setting)")
    parser.add_argument("--knn-queries", type=int, default=100_000, help="queries per set the k-NN section times")
    parser.add_argument("--knn-neighbours", default="", help="comma-separated k at which the k-NN is timed too")
    add_allocator_flag(parser)
    args = parser.parse_args()
    other_neighbours = tuple(int(k) for k in args.knn_neighbours.split(",") if k)
    if args.run is None and args.untrained is None:
        avatar, frame = untrained_avatar_frame(args.preset)
        report = {"preset": args.preset, "host_allocator": HOST_ALLOCATOR,
                  "knn": knn_cost(avatar, frame, args.knn_queries, args.repeats, other_neighbours)}
        print(json.dumps(report, indent=1))
        return
    if args.untrained is not None:
        if args.cache is None:
            sys.exit("error: --untrained needs --cache")
        cache = Cache(args.cache)
        run_config = untrained_config(args.untrained, get_config(args.preset))
        avatar = untrained_avatar(cache, run_config)
        if args.run_decoder:
            avatar = dataclasses.replace(avatar, zero_decoder=jnp.asarray(False))
    else:
        cache = Cache(args.cache or RunDir(args.run).record()["cache"])
        avatar, run_config = load_run(args.run, cache)
    config = avatar.config
    settings = dataclasses.replace(run_config.evaluation, mesh_resolution=args.mesh_resolution,
                                   steps=tuple(s for s in (1, 2, 4, 8, 16) if s < args.horizon) + (args.horizon,))
    if args.warm_bracket is not None:
        settings = dataclasses.replace(settings, warm_bracket=args.warm_bracket)
    arrays = cache.arrays(args.sequence)
    starts = start_frames(len(arrays["poses"]), reads_before(config), settings.horizon, settings.every)
    if len(starts) == 0:
        sys.exit(f"error: {args.sequence} has {len(arrays['poses'])} frames, too few for a {settings.horizon}-step "
                 f"rollout after the {reads_before(config)} it reads first; pass a smaller --horizon")
    start = int(starts[0])
    inputs = rollout_inputs(np.asarray(arrays["poses"]), np.asarray(arrays["heights"]), np.array([start]),
                            config, settings.horizon)
    result, rollout_first, rollout_seconds = _timed(lambda: rollouts(avatar, inputs, settings.warm_bracket),
                                                    args.repeats)
    report = {"method": config.method, "untrained": args.untrained, "zero_decoder": bool(avatar.zero_decoder),
              "sequence": args.sequence, "start": start, "host_allocator": HOST_ALLOCATOR,
              "warm_bracket": settings.warm_bracket,
              "horizon": settings.horizon, "rollout_s": rollout_seconds, "rollout_first_call_s": rollout_first}
    read = steps_to_compute(config, settings, inside=True)
    if read is not None:
        # What the evaluation rolls out of a method that reads no history: the steps it reads.
        _, read_first, read_seconds = _timed(lambda: rollouts(avatar, inputs, settings.warm_bracket, read),
                                             args.repeats)
        report.update(rollout_read_steps=list(read), rollout_read_steps_s=read_seconds,
                      rollout_read_steps_first_call_s=read_first)
    if settings.warm_bracket > 0 and config.uses_heights:
        cold, _, cold_seconds = _timed(lambda: rollouts(avatar, inputs, 0.0), args.repeats)
        warm, full = np.asarray(result.heights), np.asarray(cold.heights)
        # A line without a crossing carries a placeholder height (h_min, or near h_max), not a
        # surface, and the rollout reads it as the body: only lines crossed in both compare.
        warm_crossed = np.asarray(crossed(warm, config.h_min, config.h_max))
        full_crossed = np.asarray(crossed(full, config.h_min, config.h_max))
        both = warm_crossed & full_crossed
        difference = np.where(both, np.abs(warm - full) * 1000, 0.0)
        over = (difference[0] > 0.1).sum(axis=-1)
        report.update(rollout_full_bracket_s=cold_seconds,
                      warm_minus_full_bracket_heights_mm={
                          "mean": round(float(difference[both].mean()), 5),
                          "max": round(float(difference.max()), 3),
                          "mean_at_horizon": round(float(difference[0, -1][both[0, -1]].mean()), 5),
                          "lines_crossed_in_both": round(float(both.mean()), 4),
                          "lines_over_0.1mm_per_step": [int(over.min()), int(over.max())],
                          "lines_crossed_in_one_only_per_step": int((warm_crossed != full_crossed)[0].sum(-1).max()),
                      })

    # The mesh, inside test and distance of one step in the rollout's middle, the 8th of 30.
    step = min(8, settings.horizon)
    frame = frame_at(result, 0, step)
    mesh, mesh_first, mesh_seconds = _timed(lambda: frame_mesh(avatar, frame, settings), args.repeats)
    report.update(mesh_s=mesh_seconds, mesh_first_call_s=mesh_first, mesh_faces=int(len(mesh.faces)),
                  mesh_query_ratio=round(mesh.queries / mesh.dense_queries, 4))
    scan_vertices, _ = cache.scan(args.sequence, start + step - 1)
    _, _, distance_seconds = _timed(lambda: scan_to_prediction_mm(scan_vertices, mesh.vertices, mesh.faces),
                                    args.repeats)
    report.update(scan_to_prediction_s=distance_seconds, scan_vertices=int(len(scan_vertices)))

    registrations, skipped = cache.registrations([args.sequence])
    if registrations is None:
        report["volume_change"] = f"skipped: {skipped}"
    else:
        offsets = cube_offsets(settings.seed, settings.cube_points, settings.cube_size)
        # The vertices the experiment scores: those off head, hands and feet.
        scan = ScanFractions(cache, registrations, offsets, volume_change_vertices(cache.body()))
        centers = jnp.asarray(scan.centers(args.sequence, start + step - 1), jnp.float32)
        points = (centers[:, None, :] + jnp.asarray(offsets, jnp.float32)[None]).reshape(-1, 3)
        _, inside_first, inside_seconds = _timed(lambda: inside_test(avatar, frame, points), args.repeats)
        started = time.perf_counter()
        scan(args.sequence, start + step - 1)
        report.update(prediction_inside_test_s=inside_seconds, prediction_inside_first_call_s=inside_first,
                      inside_points=int(points.shape[0]),
                      scan_inside_fractions_s=round(time.perf_counter() - started, 3))
    report["knn"] = knn_cost(avatar, frame, args.knn_queries, args.repeats, other_neighbours)
    report["frames_in_cache"] = sum(s["frames"] for s in cache.sequences.values())
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
