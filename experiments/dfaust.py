"""`python -m experiments.dfaust`: the DFaust experiment, from raw files to the paper's table.

Stages: body model -> 4D data -> preprocessing -> training -> evaluation -> report. The body
model stage runs today (the built-in synthetic SMPL-format body, cached under --out); the
stages after it are announced and skipped until they exist.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

PENDING_STAGES = ("4D data", "preprocessing", "training", "evaluation", "report")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog="python -m experiments.dfaust", description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("runs/dfaust-90001"), help="run directory")
    parser.add_argument("--num-vertices", type=int, default=7000, help="synthetic body vertex count")
    return parser.parse_args(argv)


def build_body(out: Path, num_vertices: int) -> dict:
    """Builds (or reuses) the synthetic body under out/body and returns its summary."""
    from autoavatar_jax.body.io import load_body_model, save_body_model
    from autoavatar_jax.body.synthetic import everyday_poses, flipped_faces, synthetic_body
    from autoavatar_jax.body.uv import load_obj_uv, rasterize, save_obj_uv, uv_coverage

    body_dir = out / "body"
    model_path, obj_path = body_dir / "synthetic.npz", body_dir / "synthetic.obj"
    start = time.perf_counter()
    if model_path.exists() and obj_path.exists():
        model = load_body_model(model_path)
        _, _, layout = load_obj_uv(obj_path)
        built = False
    else:
        model, layout = synthetic_body(num_vertices)
        body_dir.mkdir(parents=True, exist_ok=True)
        save_body_model(model, model_path)
        save_obj_uv(obj_path, np.asarray(model.v_template), np.asarray(model.faces), layout)
        built = True
    poses = everyday_poses()
    flipped = np.asarray(flipped_faces(model, np.stack(list(poses.values()))))
    coverage = {s: uv_coverage(rasterize(layout, s), model.num_vertices) for s in (64, 128, 256)}
    vertices = np.asarray(model.v_template)
    return {
        "model": str(model_path),
        "uv_template": str(obj_path),
        "built_now": built,
        "seconds": round(time.perf_counter() - start, 2),
        "vertices": model.num_vertices,
        "faces": int(model.faces.shape[0]),
        "height_m": round(float(vertices[:, 1].max() - vertices[:, 1].min()), 3),
        "flipped_face_fraction": {k: float(f) for k, f in zip(poses, flipped.mean(axis=1))},
        "uv_vertex_coverage": {str(s): c["vertex_fraction"] for s, c in coverage.items()},
    }


def main(argv=None) -> int:
    args = parse_args(argv)
    print(f"[1/6] body model: building the synthetic SMPL-format body in {args.out / 'body'}", flush=True)
    summary = build_body(args.out, args.num_vertices)
    worst = max(summary["flipped_face_fraction"].values())
    print(
        f"      {summary['vertices']} vertices, {summary['height_m']} m tall, "
        f"worst pose flips {100 * worst:.2f}% of faces, UV vertex coverage "
        + ", ".join(f"{100 * c:.1f}% at {s}" for s, c in summary["uv_vertex_coverage"].items())
        + f" ({summary['seconds']} s)"
    )
    (args.out / "body" / "summary.json").write_text(json.dumps(summary, indent=2))
    for number, stage in enumerate(PENDING_STAGES, start=2):
        print(f"[{number}/6] {stage}: not implemented yet, skipped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
