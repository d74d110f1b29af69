"""`python -m experiments.dfaust` end to end on the tiny subject (the session's shared run),
its re-run, its refusals of bad input."""

import json

import numpy as np
import pytest
import trimesh

from autoavatar_jax.data import formats
from experiments import dfaust
from helpers import count_writes



def test_end_to_end_writes_the_table_plot_and_renders(tiny_experiment):
    out = tiny_experiment
    results = json.loads((out / "results.json").read_text())
    for split, starts in (("interpolation", 1), ("extrapolation", 2)):
        for method in ("Ours", "Pose"):
            scores = results[split][method]
            # 12 frames, a start every 4 with 3 before and 2 from it: interpolation [6, 12)
            # starts at 10 only, extrapolation [0, 12) at 4 and 8.
            assert scores["starts"] == starts
            distance = [scores["scan_to_pred_mm"][k] for k in ("1", "2")]
            assert all(0.0 < d < 50.0 for d in distance), distance
            volume = scores["volume_change_mse"]["2"]
            assert 0.0 <= volume < 1.0
    assert results["settings"]["evaluation"]["steps"] == [1, 2]
    assert results["paper_table_1"]["extrapolation"]["Ours"]["scan_to_pred_mm"][0] == 1.150
    markdown = (out / "results.md").read_text()
    assert "**Ours** (this run)" in markdown and "Ours (paper, real DFaust)" in markdown
    assert (out / "error_vs_rollout.png").stat().st_size > 10_000
    assert sorted(p.name for p in (out / "renders").glob("*.gif")) == ["rollout_ours.gif", "rollout_pose.gif"]
    assert len(list((out / "renders").glob("*.png"))) >= 2
    timings = json.loads((out / "timings.json").read_text())
    assert {"data", "preprocessing", "training ours", "evaluation pose", "report"} <= set(timings)


def test_the_size_flags_reach_the_training_runs(tiny_experiment):
    for method in ("ours", "pose"):
        record = json.loads((tiny_experiment / "train" / method / "config.json").read_text())["train"]
        assert record["uv_resolution"] == 16 and record["method"] == method
        assert record["stage1_points"] == [64, 64, 32] and record["stage2_points"] == [32, 32, 16]
        assert (record["stage1_steps"], record["stage2_steps"]) == (3, 2)


def test_a_score_recomputed_by_hand(tiny_experiment):
    """The table's interpolation Ours at steps 1 and 2 (one start: frame 10 of chicken_wings,
    so the steps are frames 10 and 11), recomputed from the trained run: a rollout written out
    here, dense marching-cubes meshes and trimesh's closest points to the scans of those
    frames. A wrong pairing of step, start and scan frame would miss by a frame's motion."""
    import jax
    import jax.numpy as jnp
    from skimage.measure import marching_cubes

    from autoavatar_jax.data.prepare import load_sequence_arrays, pose_body, simplified_scan
    from autoavatar_jax.evaluate import EvaluationSettings, load_registrations
    from autoavatar_jax.meshing import grid_for_box
    from autoavatar_jax.metrics import cube_offsets, inside_fractions, scan_inside, volume_change_mse
    from autoavatar_jax.model.autoavatar import AutoAvatar, decoder_of, encode_heights, frame_sdf, freeze_extremities
    from autoavatar_jax.train import load_run

    out = tiny_experiment
    config, params, context = load_run(out / "train" / "ours", out / "cache-quick")
    model_config = config.model_config()
    net = AutoAvatar(model_config)
    arrays = load_sequence_arrays(out / "cache-quick", "chicken_wings")
    poses, heights = np.asarray(arrays["poses"]), np.asarray(arrays["heights"])

    encode = jax.jit(lambda history, window: net.apply(params, context, history, window, method=AutoAvatar.encode))
    # Step 1 predicts frame 10 from the ground truth of frames 7-9; step 2 frame 11 from 8, 9
    # and step 1's re-encoded prediction, head, hands and feet held at step 1's features.
    first = encode(heights[7:10], poses[7:11])
    sdf1 = frame_sdf(decoder_of(net, params), context, first, poses[10], model_config)
    predicted = jax.jit(lambda: encode_heights(context, sdf1, poses[10], model_config))()
    second = encode(jnp.concatenate([heights[8:10], predicted[None]]), poses[8:12])
    second = freeze_extremities(second, first, context.extremity)
    sdf2 = jax.jit(frame_sdf(decoder_of(net, params), context, second, poses[11], model_config))

    settings = EvaluationSettings(mesh_resolution=32)
    scores = json.loads((out / "results.json").read_text())["interpolation"]["Ours"]
    for step, sdf, frame in ((1, jax.jit(sdf1), 10), (2, sdf2, 11)):
        body = pose_body(context.body, poses[frame : frame + 1])[0][0]
        grid = grid_for_box(body.min(0), body.max(0), settings.mesh_resolution, settings.mesh_margin)
        axes = [grid.origin[i] + grid.voxel * np.arange(grid.shape[i]) for i in range(3)]
        points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        values = np.array(sdf(jnp.asarray(points, jnp.float32))).reshape(grid.shape)
        vertices, faces, _, _ = marching_cubes(values, 0.0, spacing=(grid.voxel,) * 3)
        mesh = trimesh.Trimesh(vertices + grid.origin, faces, process=False)
        by_hand, other_frame = (
            1000.0 * trimesh.proximity.closest_point(mesh, simplified_scan(out / "cache-quick", "chicken_wings", t)[0])[1].mean()
            for t in (frame, frame + 1 if step == 1 else frame - 1)
        )
        table = scores["scan_to_pred_mm"][str(step)]
        np.testing.assert_allclose(table, by_hand, rtol=2e-3, err_msg=f"step {step}")
        assert abs(other_frame - table) > 5 * abs(table - by_hand), step  # neighbouring frames are told apart

    # The volume change at step 2: inside fractions at the cube points around the
    # registrations of frames 10 and 11, the prediction's from steps 1 and 2, the scans' own.
    registrations, why = load_registrations(out / "cache-quick", ["chicken_wings"])
    assert why is None
    offsets = cube_offsets(settings.seed, settings.cube_points, settings.cube_size)
    predicted, scanned = [], []
    for frame, sdf in zip((10, 11), (jax.jit(sdf1), sdf2)):
        centers = registrations["chicken_wings"][frame]
        predicted.append(inside_fractions(lambda p: np.asarray(sdf(jnp.asarray(p, jnp.float32))) < 0.0, centers, offsets))
        scan_vertices, scan_faces = simplified_scan(out / "cache-quick", "chicken_wings", frame)
        scanned.append(inside_fractions(lambda p: scan_inside(scan_vertices, scan_faces, p), centers, offsets))
    keep = np.asarray(context.extremity) < 0.5
    volume = volume_change_mse(np.stack(scanned), np.stack(predicted), keep)
    np.testing.assert_allclose(scores["volume_change_mse"]["2"], volume, rtol=1e-5)


def test_rerun_skips_finished_stages(tiny_experiment, tiny_subject, experiment_args, capsys, monkeypatch):
    out = tiny_experiment
    writes = count_writes(monkeypatch, formats)

    def refuse(*args, **kwargs):
        raise AssertionError("a finished stage ran again")

    monkeypatch.setattr(dfaust, "train", refuse)
    monkeypatch.setattr(dfaust, "evaluate_sequence", refuse)
    assert dfaust.main(["--data-root", str(tiny_subject), "--out", str(out), *experiment_args]) == 0
    printed = capsys.readouterr().out
    assert printed.count("finished before") == 2 and printed.count("done before") == 2
    assert not [w for w in writes if "/eval/" in w or "/train/" in w or "/cache-" in w], writes
    assert any(w.endswith("results.md") for w in writes)  # the report is rebuilt


def test_another_configuration_is_refused(tiny_experiment, tiny_subject, experiment_args, capsys):
    changed = [a if a != "32" else "64" for a in experiment_args]
    assert dfaust.main(["--data-root", str(tiny_subject), "--out", str(tiny_experiment), *changed]) == 2
    error = capsys.readouterr().err
    assert "another configuration" in error and "mesh_resolution" in error and "--force" in error


def test_bad_arguments_name_what_is_wrong(tmp_path, tiny_subject, capsys):
    assert dfaust.main(["--methods", "ours,snarf", "--out", str(tmp_path / "a")]) == 2
    assert "snarf" in capsys.readouterr().err
    assert dfaust.main(["--subject", "50002", "--out", str(tmp_path / "b")]) == 2
    assert "synthetic 90001" in capsys.readouterr().err
    assert dfaust.main(["--data-root", str(tiny_subject), "--subject", "50004", "--out", str(tmp_path / "c")]) == 2
    assert "90001" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert dfaust.main(["--data-root", str(tmp_path / "empty"), "--out", str(tmp_path / "d")]) == 2
    error = capsys.readouterr().err
    assert "missing folder" in error and "DFaust_67" in error
    assert dfaust.main(["--points", "64,64", "--out", str(tmp_path / "e")]) == 2
    assert "--points takes three positive counts" in capsys.readouterr().err
    assert not any((tmp_path / name).exists() for name in "abde")


def test_evaluation_bookkeeping_of_the_settings():
    from autoavatar_jax.evaluate import EvaluationSettings

    settings = EvaluationSettings()
    assert settings.horizon == 30
    assert settings.volume_steps == (2, 4, 8, 16, 30)
    assert settings.inside_steps == (1, 2, 3, 4, 7, 8, 15, 16, 29, 30)
    with pytest.raises(ValueError, match="increasing"):
        EvaluationSettings(steps=(2, 1))
