"""The experiment's report: results.json, results.md (the paper's Table 1 layout, with the
paper's own DFaust numbers beside ours), the error-versus-rollout plot and the renders."""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from autoavatar_jax import files
from autoavatar_jax.metrics import closest_distances
from autoavatar_jax.model.additions import addition_labels
from autoavatar_jax.model.autoavatar import PAPER_NAMES, ModelConfig
from autoavatar_jax.render import (
    camera_for,
    error_colors,
    plot_error_vs_rollout,
    render_mesh,
    save_gif,
    save_png,
    side_by_side,
)

SETS = ("interpolation", "extrapolation")
METRICS = ("scan_to_pred_mm", "volume_change_mse")
# Every row's display label by its method id; results, tables and plots are keyed by the id.
LABELS = {"body": "Body (untrained)", "hold": "Hold (untrained)", **PAPER_NAMES}
# Rows in the paper's order, the untrained ones first, and Table 1's groups.
ROW_ORDER = ("body", "hold", "pose", "pose_tcn", "pose_dpose", "g_embed", "l_embed", "ours")
GROUPS = {"body": "Untrained", "hold": "Untrained", "pose": "Non-autoregressive", "pose_tcn": "Non-autoregressive",
          "pose_dpose": "Non-autoregressive", "g_embed": "Autoregressive", "l_embed": "Autoregressive",
          "ours": "Autoregressive"}


def row_additions(model: ModelConfig) -> list[str]:
    """The short labels of the additions to the paper that are on in a row's model
    (`additions.addition_labels`); [] for the paper's model."""
    return list(addition_labels(model))


# Table 1 of the paper (DFaust, 50002 and 50004): mean scan-to-prediction distance (mm) and
# volume-change MSE after 1..30 rollout steps.
PAPER_TABLE_1 = {
    "interpolation": {
        "pose": {"scan_to_pred_mm": [4.218, 4.202, 4.075, 4.240, 4.409, 4.426],
                 "volume_change_mse": [0.01355, 0.01305, 0.01341, 0.01367, 0.01387]},
        "pose_tcn": {"scan_to_pred_mm": [4.068, 4.118, 4.086, 4.228, 4.405, 4.411],
                     "volume_change_mse": [0.01364, 0.01323, 0.01350, 0.01399, 0.01416]},
        "pose_dpose": {"scan_to_pred_mm": [3.852, 3.841, 3.764, 3.972, 4.164, 4.156],
                       "volume_change_mse": [0.01288, 0.01247, 0.01273, 0.01311, 0.01321]},
        "g_embed": {"scan_to_pred_mm": [2.932, 3.006, 3.131, 3.462, 3.756, 3.793],
                    "volume_change_mse": [0.01179, 0.01168, 0.01199, 0.01248, 0.01265]},
        "l_embed": {"scan_to_pred_mm": [1.784, 2.138, 2.863, 4.250, 5.448, 5.916],
                    "volume_change_mse": [0.01003, 0.01180, 0.01466, 0.01716, 0.01844]},
        "ours": {"scan_to_pred_mm": [1.569, 1.914, 2.587, 3.627, 4.736, 5.255],
                 "volume_change_mse": [0.00902, 0.01053, 0.01258, 0.01456, 0.01565]},
    },
    "extrapolation": {
        "pose": {"scan_to_pred_mm": [4.303, 4.306, 4.308, 4.299, 4.385, 4.398],
                 "volume_change_mse": [0.01027, 0.01039, 0.01074, 0.01052, 0.01039]},
        "pose_tcn": {"scan_to_pred_mm": [4.090, 4.091, 4.105, 4.119, 4.233, 4.257],
                     "volume_change_mse": [0.01020, 0.01038, 0.01064, 0.01040, 0.01029]},
        "pose_dpose": {"scan_to_pred_mm": [3.984, 3.991, 4.017, 4.063, 4.162, 4.190],
                       "volume_change_mse": [0.00992, 0.01014, 0.01048, 0.01029, 0.01013]},
        "g_embed": {"scan_to_pred_mm": [2.884, 2.926, 3.043, 3.258, 3.577, 3.787],
                    "volume_change_mse": [0.00936, 0.00959, 0.00995, 0.00996, 0.00998]},
        "l_embed": {"scan_to_pred_mm": [1.329, 1.539, 2.079, 3.326, 4.578, 5.192],
                    "volume_change_mse": [0.00648, 0.00821, 0.01100, 0.01308, 0.01402]},
        "ours": {"scan_to_pred_mm": [1.150, 1.361, 1.834, 2.689, 3.789, 4.526],
                 "volume_change_mse": [0.00567, 0.00715, 0.00915, 0.01039, 0.01107]},
    },
}
PAPER_STEPS = {"scan_to_pred_mm": ("1", "2", "4", "8", "16", "30"), "volume_change_mse": ("2", "4", "8", "16", "30")}
TITLES = {"scan_to_pred_mm": "Scan-to-prediction distance (mm, lower is better)",
          "volume_change_mse": "Mean squared error of volume change (lower is better)"}


def _ordered(ids) -> list[str]:
    """Method ids in the paper's order (`ROW_ORDER`), any other id after them."""
    return sorted(ids, key=lambda row: (ROW_ORDER.index(row) if row in ROW_ORDER else len(ROW_ORDER), row))


def _legend(rows: dict) -> str:
    """One line naming the additions to the paper that are on in each row that has any."""
    listed = [f"{row['label']}: {', '.join(row['additions'])}" for row in rows.values() if row.get("additions")]
    return "Additions to the paper in this run's rows: " + "; ".join(listed) + "." if listed else ""


def _cell(value, metric: str) -> str:
    if value is None:
        return "-"
    return f"{value:.3f}" if metric == "scan_to_pred_mm" else f"{value:.5f}"


def markdown_tables(results: dict, settings: dict) -> str:
    """Both metrics' tables, each set's rows ours then the paper's, as Markdown."""
    lines = [f"# DFaust experiment: subject {settings['subject']}, preset {settings['preset']}", ""]
    source = "the built-in synthetic subject" if settings["data_root"] is None else settings["data_root"]
    counts = ", ".join(f"{name}: {next(iter(results[name].values()))['starts']} starts"
                       for name in SETS if results.get(name))
    lines += [f"Data: {source}. Every {settings['evaluation']['every']}th frame of each evaluation sequence "
              f"starts a rollout; errors are averaged over starts ({counts}).", ""]
    for metric in METRICS:
        lines += [f"## {TITLES[metric]}", ""]
        if metric == "volume_change_mse" and settings.get("volume_change_skipped"):
            lines += [f"Skipped: {settings['volume_change_skipped']}.", ""]
        steps = [str(s) for s in settings["evaluation"]["steps"] if metric == "scan_to_pred_mm" or s >= 2]
        lines += ["| set | group | method | " + " | ".join(steps) + " |", "|---|---|---|" + "---|" * len(steps)]
        for name in SETS:
            for method in _ordered(results.get(name, {})):
                row = results[name][method]
                values = row.get(metric) or {}
                label = row.get("label", LABELS.get(method, method))
                lines.append(f"| {name} | {GROUPS.get(method, '')} | **{label}** (this run) | "
                             + " | ".join(_cell(values.get(s), metric) for s in steps) + " |")
            for method in _ordered(PAPER_TABLE_1[name]):
                paper = dict(zip(PAPER_STEPS[metric], PAPER_TABLE_1[name][method][metric]))
                lines.append(f"| {name} | {GROUPS[method]} | {LABELS[method]} (paper, real DFaust) | "
                             + " | ".join(_cell(paper.get(s), metric) for s in steps) + " |")
        lines.append("")
        legend = _legend({row: entry for name in SETS for row, entry in results.get(name, {}).items()})
        if legend and metric == METRICS[0]:
            lines += [legend, ""]
    lines += ["Rows marked 'untrained' are the models before any training step, with the body prior (an "
              "addition to the paper): Body is the untrained Pose (the fitted body's own signed distance), "
              "Hold the untrained Ours (the last observed surface held). They are meshed and scored exactly "
              "as the trained rows, so a trained row below its untrained one shows what training added. A "
              "trained row with a prior was trained from that start. Rows marked 'paper' "
              "are the paper's Table 1 (real DFaust scans, subjects 50002 and 50004, full training); they "
              "are there for scale, not as a like-for-like comparison.", ""]
    lines += _embedding_distances(results, settings)
    timings = settings.get("timings", {})
    if timings:
        lines += ["## Wall time per stage (s)", "", "| stage | seconds |", "|---|---|"]
        lines += [f"| {stage} | {seconds:.1f} |" for stage, seconds in timings.items()]
        lines.append("")
        lines += ["Unless run with `--serial`, the evaluations run beside the trainings, each method's once "
                  "it is trained, so training and evaluation times overlap and each includes the other's "
                  "share of the machine.", ""]
    return "\n".join(lines)


def _embedding_distances(results: dict, settings: dict) -> list[str]:
    """The latent rows' distance of each predicted embedding to the training frames' mean, as
    Markdown lines (none without latent rows)."""
    rows = [(name, method) for name in SETS for method in _ordered(results.get(name, {}))
            if results[name][method].get("embedding_distance_to_mean")]
    if not rows:
        return []
    steps = [str(s) for s in settings["evaluation"]["steps"]]
    lines = ["## Latent methods: predicted embedding's distance to the training mean (RMS per component)", "",
             "A rollout that collapses to the mean shape shows as a distance falling towards zero. The "
             "fitted history's last frame and training frames (with their learnt embeddings), scored as "
             "predictions are (mm), show how good the history the rollout starts from is.", "",
             "| set | method | " + " | ".join(steps) + " | history (mm) | training frames (mm) |",
             "|---|---|" + "---|" * (len(steps) + 2)]
    for name, method in rows:
        row = results[name][method]
        values = row["embedding_distance_to_mean"]
        fits = [row.get("history_fit_mm"), row.get("training_fit_mm")]
        lines.append(f"| {name} | {row.get('label', LABELS.get(method, method))} | "
                     + " | ".join("-" if values.get(s) is None else f"{values[s]:.4f}" for s in steps) + " | "
                     + " | ".join("-" if v is None else f"{v:.3f}" for v in fits) + " |")
    return [*lines, ""]


def write_results(out: Path, results: dict, settings: dict) -> None:
    """results.json, results.md and error_vs_rollout.png from results {set: {method id: {"label",
    "additions", metric: {step: value}, "starts"}}}; the plot names each row by its label."""
    record = {**results, "settings": settings, "paper_table_1": PAPER_TABLE_1}
    files.write_json(out / "results.json", record)
    files.write_text(out / "results.md", markdown_tables(results, settings))
    labelled = {name: {rows[method].get("label", method): rows[method] for method in _ordered(rows)}
                for name, rows in results.items()}
    plot_error_vs_rollout(labelled, out / "error_vs_rollout.png")


def _soft_tissue_colors(vertices, body_vertices, body_faces, vmax: float) -> np.ndarray:
    """Vertex colours (V,3) by distance to the fitted body, light yellow (on it) to red (vmax
    off it): where the soft tissue sits, light enough that the shading still shows its shape."""
    return error_colors(closest_distances(vertices, body_vertices, body_faces), vmax, cmap="YlOrRd")


def render_comparison(path: Path, scan, predictions: dict, body, label: str, vmax: float = 0.02,
                      width: int = 600, height: int = 800) -> None:
    """One PNG: the scan then each method's prediction of the same frame, coloured by
    distance to the fitted body (vmax metres saturates), each panel width x height pixels."""
    meshes = [scan] + list(predictions.values())
    camera = camera_for([m[0] for m in meshes if len(m[0])], width=width, height=height)
    images = [render_mesh(scan[0], scan[1], camera)]
    images += [render_mesh(v, f, camera, vertex_colors=_soft_tissue_colors(v, *body, vmax) if len(v) else None)
               for v, f in predictions.values()]
    labels = [f"scan ({label})"] + [f"{m} (colour: 0-{vmax * 1000:.0f} mm off the body)" if i == 0 else m
                                    for i, m in enumerate(predictions)]
    save_png(path, side_by_side(images, labels))


def render_rollout_gif(path: Path, meshes: list, scans: list, bodies: list, fps: float = 10.0,
                       vmax: float = 0.02) -> None:
    """A GIF of one rollout: per frame the scan beside the prediction coloured by its distance
    to the fitted body, one camera for the whole sequence."""
    camera = camera_for([v for v, _ in scans] + [v for v, _ in meshes if len(v)])
    frames = []
    for step, ((v, f), scan, body) in enumerate(zip(meshes, scans, bodies), start=1):
        colors = _soft_tissue_colors(v, *body, vmax) if len(v) else None
        frames.append(side_by_side([render_mesh(scan[0], scan[1], camera),
                                    render_mesh(v, f, camera, vertex_colors=colors)],
                                   ["scan", f"prediction, step {step} (colour: 0-{vmax * 1000:.0f} mm off the body)"]))
    save_gif(path, frames, fps=fps)


class MeshRecord(NamedTuple):
    """A predicted mesh kept for the renders: the set, sequence, first predicted frame and
    1-based rollout step it belongs to; vertices (V,3) float32 and faces (F,3) int32."""

    split: str
    sequence: str
    start: int
    step: int
    vertices: np.ndarray
    faces: np.ndarray

    @property
    def key(self) -> tuple[str, str, int, int]:
        return self.split, self.sequence, self.start, self.step


def save_meshes(path: Path, meshes: list[MeshRecord]) -> None:
    """An npz of every mesh's arrays and, as JSON, what each one is."""
    arrays = {"records": np.array(json.dumps([[m.split, m.sequence, m.start, m.step] for m in meshes]))}
    for i, mesh in enumerate(meshes):
        arrays[f"vertices_{i}"], arrays[f"faces_{i}"] = mesh.vertices, mesh.faces
    files.write_npz(path, arrays, compressed=True)


def load_meshes(path: Path) -> dict[tuple, MeshRecord]:
    """The meshes `save_meshes` wrote, keyed by MeshRecord.key."""
    data = files.load_npz(path)
    records = json.loads(str(data["records"]))
    meshes = [MeshRecord(split, sequence, int(start), int(step), data[f"vertices_{i}"], data[f"faces_{i}"])
              for i, (split, sequence, start, step) in enumerate(records)]
    return {mesh.key: mesh for mesh in meshes}
