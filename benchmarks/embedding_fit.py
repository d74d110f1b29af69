"""How well the latent methods' test-time fit reconstructs a frame, against the frames training
fitted, as JSON: what `evaluation.embedding_steps` is set from.

python benchmarks/embedding_fit.py --run RUN [--cache CACHE] [--steps 0,25,50,100,200,400]
    [--training-frames 26] [--tolerance 0.1]

RUN is a trained g_embed or l_embed run. The evaluation's history frames (the T frames before
every start of both sets) are fitted as the evaluation fits them (`evaluate.fitted_histories`,
the run's evaluation settings) with each number of Adam steps in --steps; --training-frames
frames spread evenly over the training split keep the embeddings training learnt. Every frame
is decoded, meshed at the evaluation's resolution and scored as a prediction is, by its
scan-to-prediction distance (mm). Printed: each mean, the history's over the training frames'
(the ratio), the fit's seconds (compiles included), and the fewest steps whose ratio is within 1 + --tolerance.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from autoavatar_jax.data.cache import Cache
from autoavatar_jax.evaluate import (
    embedding_mesh_mm,
    fitted_histories,
    reads_before,
    start_frames,
    training_frames_mm,
)
from autoavatar_jax.runs import RunDir, load_run
from experiments.report import SETS


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, required=True, help="a trained g_embed or l_embed run")
    parser.add_argument("--cache", type=Path, default=None, help="its cache (default: the one it was trained on)")
    parser.add_argument("--steps", type=str, default="0,25,50,100,200,400", help="comma-separated step counts")
    parser.add_argument("--training-frames", type=int, default=26)
    parser.add_argument("--tolerance", type=float, default=0.1)
    args = parser.parse_args(argv)
    counts = sorted({int(s) for s in args.steps.split(",")})

    cache = Cache(args.cache or RunDir(args.run).record()["cache"])
    avatar, config = load_run(args.run, cache)
    if not config.model.uses_latents:
        raise ValueError(f"{args.run} trains {config.model.method}, not a latent method (g_embed, l_embed)")
    settings = config.evaluation
    history = config.model.history

    trained = training_frames_mm(avatar, cache, settings, args.training_frames)

    # Every start of both sets in one fit (one compiled program per step count): the
    # sequences' frames end to end, each start shifted by its sequence's offset.
    sources, starts, arrays, offset = [], [], {key: [] for key in ("points", "normals", "poses")}, 0
    for split in SETS:
        for name, first, stop in cache.split(split):
            found = first + start_frames(stop - first, reads_before(config.model), settings.horizon, settings.every)
            sequence = cache.arrays(name)
            for key in arrays:
                arrays[key].append(np.asarray(sequence[key]))
            sources += [(name, int(start) - history + j) for start in found for j in range(history)]
            starts += [offset + int(start) for start in found]
            offset += len(sequence["poses"])
    arrays = {key: np.concatenate(parts) for key, parts in arrays.items()}
    rows = []
    for count in counts:
        began = time.perf_counter()
        embeddings = np.asarray(fitted_histories(avatar, arrays, np.asarray(starts),
                                                 dataclasses.replace(settings, embedding_steps=count)))
        seconds = time.perf_counter() - began
        embeddings = embeddings.reshape(len(sources), *embeddings.shape[2:])
        distances = [embedding_mesh_mm(avatar, cache, name, frame, embedding, settings)[0] for (name, frame), embedding
                     in tqdm(zip(sources, embeddings), total=len(sources), desc=f"{count} steps", unit="mesh")]
        rows.append({"steps": count, "history_mm": float(np.nanmean(distances)),
                     "ratio": float(np.nanmean(distances) / trained), "fit_seconds": round(seconds, 1),
                     "frames": len(distances)})
        tqdm.write(json.dumps({"training_mm": trained, **rows[-1]}), file=sys.stderr)
    within = [row["steps"] for row in rows if row["ratio"] <= 1.0 + args.tolerance]
    print(json.dumps({
        "run": str(args.run), "method": config.model.method, "preset": config.preset,
        "embedding_learning_rate": settings.embedding_learning_rate, "embedding_points": settings.embedding_points,
        "mesh_resolution": settings.mesh_resolution, "training_frames": args.training_frames,
        "training_mm": trained, "fits": rows, "tolerance": args.tolerance,
        "fewest_steps_within_tolerance": within[0] if within else None,
    }, indent=2))


if __name__ == "__main__":
    main()
