"""What the synthetic subject's data holds for a model to learn, as JSON (and a Markdown table).

python benchmarks/data_report.py --data-root DATA --cache CACHE [--every 10] [--steps 1,2,4,8,16,30]
    [--start-every 20] [--markdown PATH]

Three parts:

- `height_accuracy`: for every `every`-th frame, the ground-truth heights the cache computed
  from the noisy, holed scans against heights cast from the same origins onto the
  generator's exact surface (its registration), where both find a crossing.
- `error_budget`: per sequence and overall, the mean |normal component| (mm) along the fitted
  body's normals of each way the scans depart from the fitted body: the pose-fit error, the
  static (pose-dependent) tissue, the dynamic (history-dependent) tissue, and the scan noise;
  over all vertices and over the soft regions (`softtissue.soft_vertices`).
- `oracles`: the mean height error (mm) against the cache's ground truth at the reported
  rollout steps, over the evaluation starts of the interpolation and extrapolation sets
  (`evaluate.start_frames`, as `experiments.dfaust` scores them), of four predictions that
  need no training: Body (the fitted body: heights 0), Static oracle (the fitted body with the
  generator's static tissue: the best a model of the pose alone can do), Hold (the last
  observed heights held; lines without a crossing on the body), and Dynamics oracle (the
  exact surface: what is left is the scans' own error). A learned model's headroom lies
  between them.

`targets` checks the headroom the default run needs, in the soft regions: the dynamic tissue is
at least twice the fit error; Hold at step 1 is at least 1.5 times the Dynamics oracle; Body is
at least twice the Dynamics oracle at every step. Over all vertices the exact surface is no
oracle for the scans: where the scanner fuses or sags (finger gaps, finger tips, the cut
holes' rims) the scans differ from it the same way in every frame, so the held scan heights
beat it there; those ratios are reported as `ratios_all_vertices`, not as targets.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from autoavatar_jax.body.model import pose_body, vertex_normals
from autoavatar_jax.configs import REPORTED_STEPS, get_config
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.data.prepare import ray_heights
from autoavatar_jax.data.softtissue import deform, soft_vertices
from autoavatar_jax.data.synthetic4d import error_budget
from autoavatar_jax.evaluate import height_errors, reads_before, start_frames
from autoavatar_jax.model.heights import crossed

PREDICTIONS = ("Body", "Static oracle", "Hold", "Dynamics oracle")
PARTS = ("fit", "static", "dynamic")


def _truth(data_root: Path, subject: str, name: str) -> dict:
    with np.load(data_root / "truth" / subject / f"{name}.npz") as truth:
        return {key: truth[key] for key in truth.files}


def height_accuracy(cache: Cache, data_root: Path, every: int) -> dict:
    h_min, h_max = cache.height_range
    body = cache.body()
    faces = np.asarray(body.faces)
    differences, scan_at_min, exact_at_min = [], [], []
    for name in cache.sequences:
        arrays = cache.arrays(name)
        registration = _truth(data_root, cache.subject, name)["registration"]
        frames = np.arange(0, len(arrays["poses"]), every)
        vertices, normals = pose_body(body, np.asarray(arrays["poses"][frames]))
        for i, t in enumerate(frames):
            exact = ray_heights(registration[t], faces, vertices[i], normals[i], h_min, h_max)
            cached = np.asarray(arrays["heights"][t])
            both = crossed(exact, h_min, h_max) & crossed(cached, h_min, h_max)
            differences.append(np.abs(exact - cached)[both])
            scan_at_min.append(np.mean(cached <= h_min))
            exact_at_min.append(np.mean(exact <= h_min))
    differences = np.concatenate(differences) * 1000
    return {
        "frames_compared": len(scan_at_min),
        "height_error_mm": {"median": float(np.median(differences)), "p90": float(np.percentile(differences, 90)),
                            "p99": float(np.percentile(differences, 99))},
        "fraction_at_h_min": {"scan": float(np.mean(scan_at_min)), "exact_surface": float(np.mean(exact_at_min))},
    }


def budget_table(cache: Cache, data_root: Path, summary: dict) -> dict:
    """{sequence or 'overall': {'all' | 'soft': {part: mean |normal component| mm}}}."""
    body = cache.body()
    soft = soft_vertices(body)
    sums = {"all": dict.fromkeys(PARTS, 0.0), "soft": dict.fromkeys(PARTS, 0.0)}
    counts = {"all": 0, "soft": 0}
    noise, frames = 0.0, 0
    table = {}
    for name in tqdm(cache.sequences, desc="error budget", unit="sequence"):
        budget = error_budget(body, _truth(data_root, cache.subject, name))
        noise_mm = summary[name]["noise_normal_mm"]
        row = {}
        for where, mask in (("all", slice(None)), ("soft", soft)):
            row[where] = {part: float(1000 * np.abs(budget[part][:, mask]).mean()) for part in PARTS}
            row[where]["noise"] = noise_mm
            for part in PARTS:
                sums[where][part] += float(np.abs(budget[part][:, mask]).sum())
            counts[where] += budget["fit"][:, mask].size
        t = len(budget["fit"])
        noise, frames = noise + noise_mm * t, frames + t
        table[name] = row
    table["overall"] = {where: {**{part: 1000 * sums[where][part] / counts[where] for part in PARTS},
                                "noise": noise / frames} for where in sums}
    return table


def oracle_table(cache: Cache, data_root: Path, steps: tuple, every: int) -> dict:
    """{split: {'starts': S, 'all' | 'soft': {prediction: [mm per step]}}}."""
    h_min, h_max = cache.height_range
    body = cache.body()
    faces = np.asarray(body.faces)
    rest_normals = np.asarray(vertex_normals(body.v_template, body.faces))
    soft = soft_vertices(body)
    history = reads_before(get_config("quick").model)
    horizon = steps[-1]
    tables = {}
    for split in ("interpolation", "extrapolation"):
        predictions = {p: [] for p in PREDICTIONS}
        truths, starts_used = [], 0
        for name, first, stop in cache.split(split):
            starts = first + start_frames(stop - first, history, horizon, every)
            if not len(starts):
                continue
            arrays = cache.arrays(name)
            truth = _truth(data_root, cache.subject, name)
            frames = np.array([[s + k - 1 for k in steps] for s in starts])
            fitted = np.asarray(arrays["poses"][frames.ravel()])
            vertices, normals = pose_body(body, fitted)
            static_surface = deform(body, fitted, truth["static_tissue"][frames.ravel()][..., None] * rest_normals)

            def cast(surfaces):
                return np.stack([ray_heights(s, faces, v, n, h_min, h_max)
                                 for s, v, n in zip(surfaces, vertices, normals)]).reshape(frames.shape + (-1,))

            ground = np.asarray(arrays["heights"])
            held = ground[starts - 1]
            held = np.where(crossed(held, h_min, h_max), held, 0.0)
            predictions["Body"].append(np.zeros(frames.shape + ground.shape[1:], np.float32))
            predictions["Static oracle"].append(cast(static_surface))
            predictions["Hold"].append(np.broadcast_to(held[:, None], frames.shape + ground.shape[1:]))
            predictions["Dynamics oracle"].append(cast(truth["registration"][frames.ravel()]))
            truths.append(ground[frames])
            starts_used += len(starts)
        if not truths:
            tables[split] = {"starts": 0}
            continue
        truth = np.concatenate(truths)
        tables[split] = {"starts": starts_used}
        for where, mask in (("all", slice(None)), ("soft", soft)):
            errors = {p: height_errors(np.concatenate(v)[..., mask], truth[..., mask], h_min, h_max)
                      for p, v in predictions.items()}
            tables[split][where] = {p: [float(1000 * e) for e in e_steps] for p, e_steps in errors.items()}
    return tables


def _oracle_ratios(oracles: dict, where: str) -> dict:
    ratios = {}
    for split, table in oracles.items():
        if not table.get("starts"):
            continue
        errors = table[where]
        exact = np.asarray(errors["Dynamics oracle"])
        ratios[f"{split}_hold_over_dynamics_oracle_at_step_1"] = errors["Hold"][0] / exact[0]
        ratios[f"{split}_body_over_dynamics_oracle_min"] = float(np.min(np.asarray(errors["Body"]) / exact))
    return ratios


def targets(budget: dict, oracles: dict) -> dict:
    soft = budget["overall"]["soft"]
    checks = {"dynamic_over_fit_in_soft_regions": soft["dynamic"] / soft["fit"], **_oracle_ratios(oracles, "soft")}
    met = (checks["dynamic_over_fit_in_soft_regions"] >= 2.0
           and all(v >= 1.5 for k, v in checks.items() if "hold" in k)
           and all(v >= 2.0 for k, v in checks.items() if "body" in k))
    return {"ratios": {k: round(float(v), 2) for k, v in checks.items()}, "met": bool(met),
            "ratios_all_vertices": {k: round(float(v), 2) for k, v in _oracle_ratios(oracles, "all").items()}}


def markdown(report: dict, steps: tuple) -> str:
    lines = ["## Error budget (mean |normal component|, mm)", "",
             "| sequence | fit (all) | static (all) | dynamic (all) | fit (soft) | static (soft) | dynamic (soft) "
             "| noise |", "|---|---|---|---|---|---|---|---|"]
    for name, row in report["error_budget"].items():
        cells = [f"{row[w][p]:.2f}" for w in ("all", "soft") for p in PARTS]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {row['all']['noise']:.2f} |")
    for split, table in report["oracles"].items():
        lines += ["", f"## Height error of the untrained predictions, {split} ({table.get('starts', 0)} starts, mm)",
                  "", "| prediction | " + " | ".join(str(s) for s in steps) + " |",
                  "|---|" + "---|" * len(steps)]
        for where in ("all", "soft"):
            for prediction, errors in table.get(where, {}).items():
                label = prediction if where == "all" else f"{prediction} (soft regions)"
                lines.append(f"| {label} | " + " | ".join(f"{e:.2f}" for e in errors) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-root", type=Path, required=True)
    parser.add_argument("--cache", type=Path, required=True)
    parser.add_argument("--every", type=int, default=10, help="frames between height-accuracy checks")
    parser.add_argument("--steps", default=",".join(str(s) for s in REPORTED_STEPS))
    parser.add_argument("--start-every", type=int, default=20, help="frames between rollout starts")
    parser.add_argument("--markdown", type=Path, default=None, help="also write the tables here")
    args = parser.parse_args(argv)
    cache = Cache(args.cache)
    steps = tuple(int(s) for s in args.steps.split(","))
    summary_path = args.data_root / "truth" / cache.subject / "summary.json"
    summary = json.loads(summary_path.read_text())["sequences"]
    budget = budget_table(cache, args.data_root, summary)
    oracles = oracle_table(cache, args.data_root, steps, args.start_every)
    report = {
        "height_accuracy": height_accuracy(cache, args.data_root, args.every),
        "error_budget": budget,
        "oracles": oracles,
        "targets": targets(budget, oracles),
        "soft_tissue_peaks_mm": {k: round(v["dynamic_peak_mm"], 1) for k, v in summary.items()},
        "steps": list(steps),
        "cache_seconds": cache.manifest.get("seconds_this_run"),
    }
    print(json.dumps(report, indent=2))
    if args.markdown is not None:
        args.markdown.write_text(markdown(report, steps))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
