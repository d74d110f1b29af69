"""Accuracy of a prepared cache against the synthetic subject's exact surfaces, as JSON.

python benchmarks/data_report.py --data-root DATA --cache CACHE [--every 10]

For every `every`-th frame, the ground-truth heights the cache computed from the noisy, holed
scans are compared with heights cast from the same origins onto the generator's exact surface
(its registration), over the vertices where both find a crossing (away from holes). Also
reports the soft-tissue statistics of the generator's summary.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from autoavatar_jax.body.model import pose_body
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.data.prepare import ray_heights


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--data-root", type=Path, required=True)
    parser.add_argument("--cache", type=Path, required=True)
    parser.add_argument("--every", type=int, default=10)
    args = parser.parse_args()
    cache = Cache(args.cache)
    subject = cache.subject
    h_min, h_max = cache.height_range
    body = cache.body()
    faces = np.asarray(body.faces)
    differences, scan_at_min, exact_at_min = [], [], []
    for name in cache.sequences:
        arrays = cache.arrays(name)
        registration = np.load(args.data_root / "truth" / subject / f"{name}.npz")["registration"]
        frames = np.arange(0, len(arrays["poses"]), args.every)
        vertices, normals = pose_body(body, np.asarray(arrays["poses"][frames]))
        for i, t in enumerate(frames):
            exact = ray_heights(registration[t], faces, vertices[i], normals[i], h_min, h_max)
            cached = np.asarray(arrays["heights"][t])
            both = (exact > h_min) & (cached > h_min)
            differences.append(np.abs(exact - cached)[both])
            scan_at_min.append(np.mean(cached <= h_min))
            exact_at_min.append(np.mean(exact <= h_min))
    differences = np.concatenate(differences) * 1000
    summary_path = args.data_root / "truth" / subject / "summary.json"
    tissue = json.loads(summary_path.read_text())["sequences"] if summary_path.exists() else {}
    print(json.dumps({
        "frames_compared": len(scan_at_min),
        "height_error_mm": {"median": float(np.median(differences)), "p90": float(np.percentile(differences, 90)),
                            "p99": float(np.percentile(differences, 99))},
        "fraction_at_h_min": {"scan": float(np.mean(scan_at_min)), "exact_surface": float(np.mean(exact_at_min))},
        "soft_tissue": {k: {"peak_mm": round(v["dynamic_peak_mm"], 1), "rms_mm": round(v["dynamic_rms_mm"], 1)}
                        for k, v in tissue.items()},
        "cache_seconds": cache.manifest.get("seconds_this_run"),
    }, indent=2))


if __name__ == "__main__":
    main()
