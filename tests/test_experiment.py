"""`python -m experiments.dfaust` end to end on the tiny subject (the session's shared run),
its re-run, its refusals of bad input."""

import dataclasses
import json
import threading

import numpy as np
import pytest
import trimesh

from autoavatar_jax import files
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.runs import load_run
from autoavatar_jax.sharding import data_mesh
from experiments import dfaust, report

from helpers import count_writes, jit_once

# The smoke (and quick) preset's additions to the paper in the Ours and Pose rows.
OURS_ADDITIONS = ["hold prior", "prior on head/hands/feet", "learned retention", "dPose x60"]
POSE_ADDITIONS = ["body prior", "prior on head/hands/feet"]


def test_end_to_end_writes_the_table_plot_and_renders(tiny_experiment):
    out = tiny_experiment
    results = json.loads((out / "results.json").read_text())
    for split, starts in (("interpolation", 1), ("extrapolation", 2)):
        assert list(results[split]) == ["body", "hold", "ours", "pose"]
        for method, label in (("ours", "Ours"), ("pose", "Pose"), ("body", "Body (untrained)"),
                              ("hold", "Hold (untrained)")):
            scores = results[split][method]
            assert scores["label"] == label
            # 12 frames, a start every 4 with 3 before and 2 from it: interpolation [6, 12)
            # starts at 10 only, extrapolation [0, 12) at 4 and 8.
            assert scores["starts"] == starts
            distance = [scores["scan_to_pred_mm"][k] for k in ("1", "2")]
            assert all(0.0 < d < 50.0 for d in distance), distance
            volume = scores["volume_change_mse"]["2"]
            assert 0.0 <= volume < 1.0
        assert results[split]["ours"]["additions"] == OURS_ADDITIONS
        assert results[split]["pose"]["additions"] == POSE_ADDITIONS
        # The untrained rows are the models the trainings start from.
        assert results[split]["hold"]["additions"] == OURS_ADDITIONS
    assert results["settings"]["evaluation"]["steps"] == [1, 2]
    assert results["paper_table_1"]["extrapolation"]["ours"]["scan_to_pred_mm"][0] == 1.150
    markdown = (out / "results.md").read_text()
    assert "**Ours** (this run)" in markdown and "Ours (paper, real DFaust)" in markdown
    assert "**Hold (untrained)** (this run)" in markdown and "Rows marked 'untrained'" in markdown
    # Rows in the paper's order, the additions once in a legend instead of in the rows.
    table = markdown.split("## ")[1]
    rows = [table.index(f"| interpolation | {report.GROUPS[m]} | **{report.LABELS[m]}** (this run)")
            for m in ("body", "hold", "pose", "ours")]
    assert rows == sorted(rows)
    assert "| interpolation | Autoregressive | L-embed (paper, real DFaust) | 1.784 | 2.138 |" in table
    assert markdown.count("Additions to the paper in this run's rows: ") == 1
    assert f"Ours: {', '.join(OURS_ADDITIONS)}" in markdown
    assert (out / "error_vs_rollout.png").stat().st_size > 10_000
    assert sorted(p.name for p in (out / "renders").glob("*.gif")) == ["rollout_ours.gif", "rollout_pose.gif"]
    assert len(list((out / "renders").glob("*.png"))) >= 2
    timings = json.loads((out / "timings.json").read_text())
    assert {"data", "preprocessing", "training ours", "evaluation pose", "evaluation hold", "report"} <= set(timings)
    assert "Unless run with `--serial`, the evaluations run beside the trainings" in markdown
    # The meshes kept for the renders: each evaluation sequence's first start at both reported
    # steps, and every step of the GIF's (which here are the same two).
    meshes = report.load_meshes(out / "eval" / "ours-meshes.npz")
    assert set(meshes) == {("interpolation", "chicken_wings", 10, 1), ("interpolation", "chicken_wings", 10, 2),
                           ("extrapolation", "one_leg_jump", 4, 1), ("extrapolation", "one_leg_jump", 4, 2)}
    assert all(len(m.faces) and m.vertices.dtype == np.float32 for m in meshes.values())


def test_the_size_flags_reach_the_training_runs(tiny_experiment):
    from autoavatar_jax.configs import get_config
    from autoavatar_jax.runs import RunDir

    recorded = json.loads((tiny_experiment / "experiment.json").read_text())["config"]
    for method in ("ours", "pose"):
        config = RunDir(tiny_experiment / "train" / method).config()
        assert config.model.uv_resolution == 16 and config.model.method == method
        assert config.train.stage1_points == (64, 64, 32) and config.train.stage2_points == (32, 32, 16)
        assert (config.train.stage1_steps, config.train.stage2_steps) == (3, 2)
        # Everything else is the smoke preset's, and the experiment records the same tree.
        assert config.model.neighbours == get_config("smoke").model.neighbours and config.model.additions.body_prior
        assert {**config.to_json(), "model": {**config.to_json()["model"], "method": "ours"}} == recorded


def test_a_score_recomputed_by_hand(tiny_experiment):
    """The table's interpolation Ours at steps 1 and 2 (one start: frame 10 of chicken_wings,
    so the steps are frames 10 and 11), recomputed from the trained run: a rollout written out
    here, dense marching-cubes meshes and trimesh's closest points to the scans of those
    frames. A wrong pairing of step, start and scan frame would miss by a frame's motion."""
    from skimage.measure import marching_cubes

    from autoavatar_jax.body.model import pose_body
    from autoavatar_jax.data.cache import Cache
    from autoavatar_jax.meshing import grid_for_box
    from autoavatar_jax.metrics import cube_offsets, inside_fractions, scan_inside, volume_change_mse
    from autoavatar_jax.model.autoavatar import AutoAvatar, encode_heights, freeze_extremities, posed_frame
    from autoavatar_jax.runs import load_run

    out = tiny_experiment
    cache = Cache(out / "cache-smoke")
    avatar, config = load_run(out / "train" / "ours", cache)
    params, context, model_config = avatar.params, avatar.context, avatar.config
    net = AutoAvatar(model_config)
    arrays = cache.arrays("chicken_wings")
    poses, heights = np.asarray(arrays["poses"]), np.asarray(arrays["heights"])

    # The model's functions as one program a call: op by op, each operation would compile alone.
    frame_of = jit_once(posed_frame)

    def sdf_of(features, pose):
        frame = frame_of(context, pose, features)
        return lambda points: avatar.sdf(frame, points)

    features_of = jit_once(lambda params, history, window: net.apply(params, context, history, window,
                                                                    method=AutoAvatar.features))
    encode = lambda history, window: features_of(params, history, window)  # noqa: E731
    # Step 1 predicts frame 10 from the ground truth of frames 7-9; step 2 frame 11 from 8, 9
    # and step 1's re-encoded prediction (bracketed near frame 9's heights first, as the
    # evaluation does), head, hands and feet held at step 1's features.
    settings = config.evaluation
    first = encode(heights[7:10], poses[7:11])
    sdf1 = sdf_of(first, poses[10])
    posed = frame_of(context, poses[10], first)
    predicted = jit_once(lambda: encode_heights(sdf1, posed.vertices, posed.normals, model_config,
                                               heights[9], settings.warm_bracket))()
    second = encode(np.concatenate([heights[8:10], np.asarray(predicted)[None]]), poses[8:12])
    second = jit_once(freeze_extremities)(second, first, context.extremity)
    sdf1, sdf2 = jit_once(sdf1), jit_once(sdf_of(second, poses[11]))

    assert settings.mesh_resolution == 32
    scores = json.loads((out / "results.json").read_text())["interpolation"]["ours"]
    for step, sdf, frame in ((1, sdf1, 10), (2, sdf2, 11)):
        body = pose_body(context.body, poses[frame : frame + 1])[0][0]
        grid = grid_for_box(body.min(0), body.max(0), settings.mesh_resolution, settings.mesh_margin)
        axes = [grid.origin[i] + grid.voxel * np.arange(grid.shape[i]) for i in range(3)]
        points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        values = np.array(sdf(points.astype(np.float32))).reshape(grid.shape)
        vertices, faces, _, _ = marching_cubes(values, 0.0, spacing=(grid.voxel,) * 3)
        mesh = trimesh.Trimesh(vertices + grid.origin, faces, process=False)
        by_hand, other_frame = (
            1000.0 * trimesh.proximity.closest_point(mesh, cache.scan("chicken_wings", t)[0])[1].mean()
            for t in (frame, frame + 1 if step == 1 else frame - 1)
        )
        table = scores["scan_to_pred_mm"][str(step)]
        np.testing.assert_allclose(table, by_hand, rtol=2e-3, err_msg=f"step {step}")
        assert abs(other_frame - table) > 5 * abs(table - by_hand), step  # neighbouring frames are told apart

    # The volume change at step 2: inside fractions at the cube points around the
    # registrations of frames 10 and 11, the prediction's from steps 1 and 2, the scans' own.
    registrations, why = cache.registrations(["chicken_wings"])
    assert why is None
    offsets = cube_offsets(settings.seed, settings.cube_points, settings.cube_size)
    predicted, scanned = [], []
    for frame, sdf in zip((10, 11), (sdf1, sdf2)):
        centers = registrations["chicken_wings"][frame]
        predicted.append(
            inside_fractions(lambda p: np.asarray(sdf(np.asarray(p, np.float32))) < 0.0, centers, offsets)
        )
        scan_vertices, scan_faces = cache.scan("chicken_wings", frame)
        scanned.append(inside_fractions(lambda p: scan_inside(scan_vertices, scan_faces, p), centers, offsets))
    keep = np.asarray(context.extremity) < 0.5
    volume = volume_change_mse(np.stack(scanned), np.stack(predicted), keep)
    np.testing.assert_allclose(scores["volume_change_mse"]["2"], volume, rtol=1e-5)


def _prior_sdf_in_float64(frame, config, points):
    """The SDF (P,) at world points (P,3) of an untrained model with the body prior, in numpy
    float64, sharing no code with `Avatar.sdf`: its decoder starts at zero, so it is the prior
    alone, the k nearest observers' tangent planes (scipy's k-d tree) moved along their normals
    by their height offsets (feature channel C), blended by softmax(-(d - d0)^2 / (w + g d0)^2)."""
    from scipy.spatial import cKDTree

    root = np.asarray(frame.joint_frames, np.float64)[0]
    local = (np.asarray(points, np.float64) - root[:3, 3]) @ root[:3, :3]
    observers, normals = (np.asarray(a, np.float64) for a in (frame.observers, frame.observer_normals))
    distance, index = cKDTree(observers).query(local, k=config.neighbours)
    cosine = np.sum((local[:, None] - observers[index]) * normals[index], axis=-1) / distance
    offsets = np.asarray(frame.features, np.float64)[:, config.feature_channels][index]
    nearest = distance[:, :1]
    logits = -((distance - nearest) ** 2) / (config.additions.prior_width + config.additions.prior_width_growth
                                             * nearest) ** 2
    weights = np.exp(logits - logits.max(axis=-1, keepdims=True))
    weights /= weights.sum(axis=-1, keepdims=True)
    return np.sum(weights * (distance * cosine - offsets), axis=-1)


def test_the_untrained_rows_recomputed_by_hand(tiny_experiment):
    """Body and Hold at step 1 of the interpolation start (frame 10 of chicken_wings): the
    untrained 'pose' and 'ours' models with the body prior, seeded as the trained runs, their
    SDFs computed in float64 numpy (`_prior_sdf_in_float64`) densely on the evaluation's grid,
    meshed by scikit-image and scored by trimesh's closest points to the scan: the row's score
    to 0.001 mm (the two agree to about 1e-6 mm). At this coarse grid both lie near the explicit
    surfaces they stand for: the fitted body, and the body moved along its normals by the
    cached heights of frame 9."""
    from skimage.measure import marching_cubes

    from autoavatar_jax.body.model import pose_body
    from autoavatar_jax.data.cache import Cache
    from autoavatar_jax.evaluate import untrained_config
    from autoavatar_jax.meshing import grid_for_box
    from autoavatar_jax.model.heights import crossed
    from autoavatar_jax.runs import RunDir, untrained_avatar

    out = tiny_experiment
    cache = Cache(out / "cache-smoke")
    config = RunDir(out / "train" / "ours").config()
    arrays = cache.arrays("chicken_wings")
    scan = cache.scan("chicken_wings", 10)[0]
    body = cache.body()
    vertices, normals = (a[0] for a in pose_body(body, np.asarray(arrays["poses"][10:11])))
    held = np.asarray(arrays["heights"][9])
    h_min, h_max = cache.height_range
    held = np.where(np.asarray(crossed(held, h_min, h_max)), held, 0.0)
    results = json.loads((out / "results.json").read_text())["interpolation"]
    evaluation = config.evaluation
    grid = grid_for_box(vertices.min(0), vertices.max(0), evaluation.mesh_resolution, evaluation.mesh_margin,
                        evaluation.start_resolution)
    axes = [grid.origin[i] + grid.voxel * np.arange(grid.shape[i]) for i in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    explicit = {"body": vertices, "hold": vertices + held[:, None] * normals}
    scores = {}
    for kind in ("body", "hold"):
        avatar = untrained_avatar(cache, untrained_config(kind, config))
        m = avatar.config
        poses = np.asarray(arrays["poses"][10 - m.pose_frames + 1 : 11])
        frame = jit_once(avatar.frame)(np.asarray(arrays["heights"][10 - m.history : 10]), poses)
        sdf = _prior_sdf_in_float64(frame, m, points).reshape(grid.shape)
        mesh_vertices, mesh_faces, _, _ = marching_cubes(sdf, 0.0, spacing=(grid.voxel,) * 3)
        mesh = trimesh.Trimesh(mesh_vertices + grid.origin, mesh_faces, process=False)
        scores[kind] = 1000.0 * trimesh.proximity.closest_point(mesh, scan)[1].mean()
        assert abs(results[kind]["scan_to_pred_mm"]["1"] - scores[kind]) < 1e-3, (kind, results[kind], scores[kind])
        surface = trimesh.Trimesh(explicit[kind], np.asarray(body.faces), process=False)
        to_surface = 1000.0 * trimesh.proximity.closest_point(surface, scan)[1].mean()
        assert abs(scores[kind] - to_surface) < 0.5 * grid.voxel * 1000.0, (kind, scores[kind], to_surface)
    # Each row is its own model: the two scores differ by more than the tolerance above.
    assert abs(scores["body"] - scores["hold"]) > 0.5, scores


@pytest.fixture(scope="module")
def moved_pose(tiny_experiment):
    """(cache, avatar): the tiny experiment's trained pose run with every weight moved, so that
    features differ between frames, committed to the device as the evaluation commits it."""
    import jax

    from autoavatar_jax.model.avatar import Avatar

    from helpers import perturbed

    cache = Cache(tiny_experiment / "cache-smoke")
    trained, _ = load_run(tiny_experiment / "train" / "pose", cache)
    avatar = Avatar(perturbed(trained.params, 2, 1e-2), trained.context, trained.config)
    return cache, jax.device_put(avatar, jax.devices()[0])


def test_a_pose_rollout_holds_the_extremities_and_reads_no_heights(moved_pose):
    """A baseline's rollout re-encodes nothing (zero heights) yet keeps every step's frame:
    head, hands and feet hold the first step's features, the rest follows the poses (`moved_pose`);
    two starts of two steps, the shapes the experiment's evaluation compiled for."""

    from autoavatar_jax.evaluate import rollout_inputs, rollouts

    cache, avatar = moved_pose
    arrays = cache.arrays("chicken_wings")
    inputs = rollout_inputs(arrays["poses"], arrays["heights"], np.array([10, 6]), avatar.config, 2)
    result = rollouts(avatar, inputs)
    assert np.all(np.asarray(result.heights) == 0.0)
    features = np.asarray(result.frames.features[0])
    mask = np.asarray(avatar.context.extremity)[np.asarray(avatar.context.observers)]
    held, free = mask == 1.0, mask == 0.0
    assert held.any() and free.any()
    np.testing.assert_array_equal(features[1][held], features[0][held])
    assert np.abs(features[1][free] - features[0][free]).max() > 1e-4
    frames = avatar.config.pose_frames
    unheld = jit_once(avatar.frame)(inputs.history[0], inputs.poses[0, 1 : 1 + frames]).features
    np.testing.assert_allclose(features[1][free], np.asarray(unheld)[free], atol=1e-6)


def test_a_pose_evaluation_computes_only_the_steps_it_reads(moved_pose, monkeypatch):
    """A method that reads no history of its own rolls out only the steps the evaluation reads
    (`model.avatar.rollout_at`): step 2 alone, with head, hands and feet held at step 1's
    features, gives the full rollout's step-2 frame; an evaluation that reports step 2 alone
    asks for step 2 alone and scores the full rollout's step-2 mesh."""
    import jax

    from autoavatar_jax import evaluate
    from autoavatar_jax.configs import EvaluationConfig
    from autoavatar_jax.metrics import scan_to_prediction_mm

    cache, avatar = moved_pose
    arrays = cache.arrays("one_leg_jump")
    inputs = evaluate.rollout_inputs(arrays["poses"], arrays["heights"], np.array([4, 8]), avatar.config, 2)
    full = evaluate.rollouts(avatar, inputs)
    second = evaluate.rollouts(avatar, inputs, steps=(2,))
    assert second.frames.features.shape[1] == 1 and second.heights.shape == full.heights.shape
    for start in (0, 1):
        for got, expected in zip(jax.tree_util.tree_leaves(evaluate.frame_at(second, start, 2, (2,))),
                                 jax.tree_util.tree_leaves(evaluate.frame_at(full, start, 2))):
            np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="step 1 was not kept"):
        evaluate.frame_at(second, 0, 1, (2,))

    asked = []
    rolled_out = evaluate.sharded_rollouts
    monkeypatch.setattr(evaluate, "sharded_rollouts", lambda *args: asked.append(args[-1]) or rolled_out(*args))
    settings = EvaluationConfig(mesh_resolution=16, steps=(2,), every=4)
    records = list(evaluate.evaluate_sequence(avatar, cache, "one_leg_jump", 0, 12, settings))
    assert asked == [(2,)] and [(r.start, r.step) for r in records] == [(4, 2), (8, 2)]
    surface = evaluate.frame_mesh(avatar, evaluate.frame_at(full, 0, 2), settings)
    expected = scan_to_prediction_mm(cache.scan("one_leg_jump", 5)[0], surface.vertices, surface.faces)
    assert records[0].distance_mm == pytest.approx(expected, rel=1e-4)

    # Several ranges roll out in one call, their records range by range as each alone gives
    # them; the meshes kept and the extra steps are per sequence.
    asked.clear()
    ranges = [("one_leg_jump", 0, 12), ("jumping_jacks", 2, 14)]
    together = list(evaluate.evaluate_ranges(avatar, cache, ranges, settings,
                                             keep_mesh=lambda name, s, step: name == "jumping_jacks" and s == 1,
                                             extra_steps={"jumping_jacks": (1,)}))
    assert asked == [None]  # steps 1 and 2: every step of the horizon
    assert [(r.sequence, r.start, r.step) for r in together] == [
        ("one_leg_jump", 4, 2), ("one_leg_jump", 8, 2), ("jumping_jacks", 6, 2), ("jumping_jacks", 10, 1),
        ("jumping_jacks", 10, 2)]
    assert [r.mesh is not None for r in together] == [False, False, False, True, True]
    alone = records + list(evaluate.evaluate_sequence(avatar, cache, "jumping_jacks", 2, 14, settings))
    np.testing.assert_allclose([r.distance_mm for r in together if r.step == 2], [r.distance_mm for r in alone],
                               rtol=1e-4)
    # Two starts at a time on threads: the same records in the same order.
    threaded = list(evaluate.evaluate_ranges(avatar, cache, ranges, settings,
                                             keep_mesh=lambda name, s, step: name == "jumping_jacks" and s == 1,
                                             extra_steps={"jumping_jacks": (1,)}, workers=2))
    assert [(r.sequence, r.start, r.step, r.distance_mm, r.mesh is None) for r in threaded] == [
        (r.sequence, r.start, r.step, r.distance_mm, r.mesh is None) for r in together]


def test_rerun_skips_finished_stages(tiny_experiment, tiny_subject, experiment_args, capsys, monkeypatch):
    out = tiny_experiment
    writes = count_writes(monkeypatch, files)

    def refuse(*args, **kwargs):
        raise AssertionError("a finished stage ran again")

    monkeypatch.setattr(dfaust, "train", refuse)
    monkeypatch.setattr(dfaust, "evaluate_ranges", refuse)
    assert dfaust.main(["--data-root", str(tiny_subject), "--out", str(out), *experiment_args, "--serial"]) == 0
    printed = capsys.readouterr().out
    # Two trained methods, and the untrained body and hold.
    assert printed.count("finished before") == 2 and printed.count("done before") == 4
    assert not [w for w in writes if "/eval/" in w or "/train/" in w or "/cache-" in w], writes
    assert any(w.endswith("results.md") for w in writes)  # the report is rebuilt


def test_another_configuration_is_refused(tiny_experiment, tiny_subject, experiment_args, capsys):
    changed = [*experiment_args, "--set", "evaluation.mesh_resolution=64"]
    assert dfaust.main(["--data-root", str(tiny_subject), "--out", str(tiny_experiment), *changed]) == 2
    error = capsys.readouterr().err
    assert "another configuration" in error and "evaluation.mesh_resolution: 32 there, 64 now" in error
    # Only the evaluations are stale: the trainings and the cache are kept.
    assert "--force to remake eval/body, eval/hold, eval/ours, eval/pose there" in error


def test_scoring_refuses_a_run_trained_with_another_configuration(tiny_experiment):
    cache = Cache(tiny_experiment / "cache-smoke")
    _, trained = load_run(tiny_experiment / "train" / "pose", cache)
    other = dataclasses.replace(trained, train=dataclasses.replace(trained.train, seed=trained.train.seed + 1))
    with pytest.raises(ValueError, match=r"train/pose was trained with another configuration.*--force"):
        dfaust._evaluate_method(cache, tiny_experiment, other, scan_fractions=None, show=False)


def _stand_in_experiment(out, config, ledger=True, methods=("ours",)):
    """OUT as an experiment of config with `methods` leaves it, each artefact an empty stand-in,
    experiment.json with the artefacts' records (ledger) or, as before those were kept, without."""
    made = dfaust.artefacts("90001", None, config, methods)
    for name in made:
        for path in dfaust._paths(out, name):
            if path.suffix:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text("{}")
            else:
                path.mkdir(parents=True, exist_ok=True)
    record = dfaust._record("90001", None, config)
    if ledger:
        record["artefacts"] = {name: entry[1] for name, entry in made.items()}
    files.write_json(out / "experiment.json", record)


def test_force_remakes_exactly_the_stale_artefacts(tmp_path, capsys):
    from autoavatar_jax.configs import get_config, parse_overrides

    out = tmp_path / "out"
    config = get_config("smoke")
    timings = {"data": 1.0, "preprocessing": 2.0, "training ours": 3.0, "evaluation ours": 4.0,
               "evaluation body": 5.0, "evaluation hold": 6.0, "report": 7.0}

    def made_with(config, ledger=True):
        _stand_in_experiment(out, config, ledger)
        files.write_json(out / "timings.json", timings)

    def changed(*assignments):
        return dfaust.artefacts("90001", None, get_config("smoke", parse_overrides(assignments)), ["ours"])

    def left():
        kept = {name for name in dfaust.artefacts("90001", None, config, ["ours"])
                if any(path.exists() for path in dfaust._paths(out, name))}
        return kept, set(files.read_json(out / "timings.json"))

    everything = {"data", "cache-smoke", "train/ours", "eval/body", "eval/hold", "eval/ours"}
    assert dfaust.stale_artefacts(tmp_path / "fresh", changed(), ["ours"]) == {}
    made_with(config)
    assert dfaust.stale_artefacts(out, changed(), ["ours"]) == {}
    new = changed("evaluation.every=10")
    found = dfaust.stale_artefacts(out, new, ["ours"])
    assert found == {name: ["config.evaluation.every: 12 there, 10 now"] for name in ("eval/body", "eval/hold",
                                                                                        "eval/ours")}
    with pytest.raises(ValueError, match=r"evaluation.every: 12 there, 10 now.*--force to remake eval/body, "
                                         r"eval/hold, eval/ours there"):
        dfaust._refuse_or_remove(out, found, new, force=False)
    assert left() == (everything, set(timings))  # refused: nothing touched
    dfaust._refuse_or_remove(out, found, new, force=True)
    assert left() == ({"data", "cache-smoke", "train/ours"}, {"data", "preprocessing", "training ours", "report"})
    assert "removed eval/body, eval/hold, eval/ours" in capsys.readouterr().out

    # Each change makes stale what reads the changed field, and nothing else.
    for assignment, stale in (("train.stage1_steps=100", {"train/ours", "eval/ours"}),
                              ("train.seed=1", {"train/ours", "eval/ours", "eval/body", "eval/hold"}),
                              ("model.h_min=-0.03", everything - {"data"}),
                              ("data.points=100", everything - {"data"}),
                              ("data.frames=20", everything)):
        made_with(config)
        new = changed(assignment)
        assert set(dfaust.stale_artefacts(out, new, ["ours"])) == stale, assignment
        dfaust._refuse_or_remove(out, dfaust.stale_artefacts(out, new, ["ours"]), new, force=True)
        assert left()[0] == everything - stale, assignment
    # An experiment.json of before the artefacts' records: each artefact was made from it.
    made_with(config, ledger=False)
    assert set(dfaust.stale_artefacts(out, changed("train.stage1_steps=100"), ["ours"])) == {"train/ours", "eval/ours"}


def test_every_data_and_evaluation_field_makes_stale_what_reads_it(tmp_path):
    """Each field of the data section, changed alone, makes the cache, the training and every
    evaluation stale (the synthetic data too for its length, the only field it reads); each
    field of the evaluation section the evaluations only, and those of the latent methods'
    test-time fitting the latent methods' evaluations only. (The report is written anew by
    every run, from the evaluations.)"""
    from autoavatar_jax.configs import LATENT_FITTING_FIELDS, DataConfig, EvaluationConfig, get_config

    changes = {
        "data": dict(crop_margin_m=0.2, outlier_distance_m=0.2, decimation_vertices=5000, points=512, frames=20,
                     sequences=("shake_hips", "chicken_wings", "running_on_spot", "one_leg_jump")),
        "evaluation": dict(mesh_resolution=64, start_resolution=8, mesh_margin=0.2, lipschitz=2.0, steps=(1, 2),
                           every=10, cube_points=20, cube_size=0.1, seed=1, warm_bracket=0.0, embedding_steps=10,
                           embedding_learning_rate=2e-3, embedding_points=(64, 64, 32)),
    }
    assert set(changes["data"]) == {field.name for field in dataclasses.fields(DataConfig)}
    assert set(changes["evaluation"]) == {field.name for field in dataclasses.fields(EvaluationConfig)}
    config = get_config("smoke")
    methods = ["ours", "g_embed"]
    _stand_in_experiment(tmp_path, config, methods=methods)
    evaluations = {"eval/body", "eval/hold", "eval/ours", "eval/g_embed"}
    remade = {"data": {"cache-smoke", "train/ours", "train/g_embed"} | evaluations, "evaluation": evaluations}
    for section, fields in changes.items():
        for field, value in fields.items():
            changed = get_config("smoke", {section: {field: value}})
            assert getattr(getattr(changed, section), field) != getattr(getattr(config, section), field)
            stale = dfaust.stale_artefacts(tmp_path, dfaust.artefacts("90001", None, changed, methods), methods)
            expected = remade[section] | ({"data"} if field in ("frames", "sequences") else set())
            if section == "evaluation" and field in LATENT_FITTING_FIELDS:
                expected = {"eval/g_embed"}
            assert set(stale) == expected, (section, field, sorted(stale))


def test_force_on_the_command_line_rescores_without_retraining(tiny_experiment, tiny_subject, experiment_args,
                                                                tmp_path, capsys, monkeypatch):
    """An evaluation setting changed with --force: the trainings and the cache are kept, every
    evaluation is made again, and experiment.json records what each artefact is made from. The
    volume change's cube size changes no compiled program, so the rescoring compiles nothing new,
    and only the volume change moves."""
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(tiny_experiment, out)
    before = json.loads((out / "results.json").read_text())
    writes = count_writes(monkeypatch, files)

    def refuse(*args, **kwargs):
        raise AssertionError("a kept artefact was made again")

    monkeypatch.setattr(dfaust, "train", refuse)
    monkeypatch.setattr(dfaust, "prepare_cache", refuse)
    # Every evaluation runs on the devices the command line names.
    meshes_asked = []
    monkeypatch.setattr(dfaust, "data_mesh", lambda devices: meshes_asked.append(devices) or data_mesh(devices))
    changed = [*experiment_args, "--set", "evaluation.cube_size=0.03", "--devices", "1"]
    assert dfaust.main(["--data-root", str(tiny_subject), "--out", str(out), *changed, "--force"]) == 0
    assert meshes_asked == [1, 1, 1, 1]
    printed = capsys.readouterr().out
    assert "removed eval/body, eval/hold, eval/ours, eval/pose" in printed
    assert printed.count("finished before") == 2 and "done before" not in printed
    assert not [w for w in writes if "/train/" in w], writes
    ledger = files.read_json(out / "experiment.json")["artefacts"]
    assert ledger["eval/ours"]["config"]["evaluation"]["cube_size"] == 0.03
    assert {"cache-smoke", "train/ours", "train/pose", "eval/body", "eval/hold", "eval/pose"} <= set(ledger)
    after = json.loads((out / "results.json").read_text())
    for split in ("interpolation", "extrapolation"):
        for method in ("body", "hold", "ours", "pose"):
            old_scores, new_scores = before[split][method], after[split][method]
            assert new_scores["scan_to_pred_mm"] == pytest.approx(old_scores["scan_to_pred_mm"], rel=1e-5)
            assert new_scores["volume_change_mse"]["2"] != old_scores["volume_change_mse"]["2"], (split, method)


def test_the_devices_reach_the_training(tiny_experiment, tiny_subject, experiment_args, tmp_path, monkeypatch):
    """--devices is handed to the training of a method that is not trained yet."""
    import shutil

    out = tmp_path / "copy"
    untrained_pose = lambda directory, names: ["pose"] if directory.endswith("train") else []  # noqa: E731
    shutil.copytree(tiny_experiment, out, ignore=untrained_pose)

    class Trained(Exception):
        pass

    def record(*args, **kwargs):
        raise Trained(args[2].model.method, kwargs["devices"])

    monkeypatch.setattr(dfaust, "train", record)
    with pytest.raises(Trained) as trained:
        dfaust.main(["--data-root", str(tiny_subject), "--out", str(out), *experiment_args, "--devices", "1"])
    assert trained.value.args == ("pose", 1)


def test_evaluations_run_beside_the_trainings_each_after_its_own():
    """The untrained rows are scored while the first method trains (its training waits for
    them here, which one stage at a time could not), and each method once it is trained; the
    last one alone, with the trainings done (it may then score starts two at a time)."""
    events, hold_scored, alone = [], threading.Event(), {}

    def train_method(method):
        if method == "ours":
            assert hold_scored.wait(timeout=60), "the untrained rows were not scored beside the training"
        events.append(("train", method))

    def evaluate_row(row, evaluated_alone):
        events.append(("evaluate", row))
        alone[row] = evaluated_alone
        if row == "hold":
            hold_scored.set()

    dfaust.train_beside_evaluation(["ours", "pose"], train_method, evaluate_row)
    assert sorted(events) == sorted([("evaluate", r) for r in ("body", "hold", "ours", "pose")]
                                    + [("train", m) for m in ("ours", "pose")])
    for method in ("ours", "pose"):
        assert events.index(("train", method)) < events.index(("evaluate", method))
    assert not alone["body"] and not alone["hold"] and alone["pose"]


def test_a_training_error_beside_the_evaluations_is_raised_and_nothing_after_it_runs():
    evaluated, trained = [], []

    def train_method(method):
        if method == "pose_dpose":
            raise RuntimeError("pose_dpose diverged")
        trained.append(method)

    with pytest.raises(RuntimeError, match="pose_dpose diverged"):
        dfaust.train_beside_evaluation(["ours", "pose_dpose", "pose"], train_method,
                                       lambda row, alone: evaluated.append(row))
    assert trained == ["ours"] and evaluated == ["body", "hold", "ours"]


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
    assert dfaust.main(["--set", "train.stage1_points=64,64", "--out", str(tmp_path / "e")]) == 2
    assert "train.stage1_points takes three positive integers" in capsys.readouterr().err
    # Values are checked with the configuration, before any data is made.
    for assignment, expected in (("train.stage2_steps=-3", "train.stage2_steps must be >= 0, got -3"),
                                 ("data.frames=0", "data.frames must be a positive number of frames"),
                                 ("train.batch=0", "train.batch must be >= 1, got 0"),
                                 ("evaluation.every=0", "evaluation.every"),
                                 ("evaluation.every=often", "evaluation.every takes an integer, got 'often'"),
                                 ("evaluation.evry=2", "evaluation has no field 'evry'")):
        assert dfaust.main(["--set", assignment, "--out", str(tmp_path / "f")]) == 2
        assert expected in capsys.readouterr().err
    assert not any((tmp_path / name).exists() for name in "abdef")


def test_an_unwritable_out_is_one_line_naming_it(tmp_path, tiny_subject, tiny_cache, tiny_experiment,
                                                   experiment_args, capsys):
    """Every command given an --out it cannot create says so in one line naming the path, with
    exit status 2 (here a path under a regular file; a read-only file system reads the same)."""
    from autoavatar_jax import train
    from autoavatar_jax.data import prepare, synthetic4d
    from experiments import animate

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    out = blocker / "out"
    commands = {
        "synthetic4d": lambda: synthetic4d.main(["--out", str(out), "--frames", "2", "--sequences", "hips"]),
        "prepare": lambda: prepare.main(["--data-root", str(tiny_subject), "--subject", "90001", "--out", str(out),
                                         "--quiet"]),
        "train": lambda: train.main(["--cache", str(tiny_cache), "--out", str(out), "--set",
                                     "model.uv_resolution=16", "--quiet"]),
        "dfaust": lambda: dfaust.main(["--data-root", str(tiny_subject), "--out", str(out), *experiment_args]),
        "animate": lambda: animate.main(["--run", str(tiny_experiment / "train" / "ours"), "--motion",
                                         "synthetic:dance", "--frames", "5", "--out", str(out), "--quiet"]),
    }
    for name, command in commands.items():
        assert command() == 2, name
        error = capsys.readouterr().err.strip()
        assert error.startswith("error: ") and "\n" not in error and str(blocker) in error, (name, error)


def test_evaluation_bookkeeping_of_the_settings():
    from autoavatar_jax.configs import EvaluationConfig

    settings = EvaluationConfig()
    assert settings.horizon == 30
    assert settings.volume_steps == (2, 4, 8, 16, 30)
    assert settings.inside_steps == (1, 2, 3, 4, 7, 8, 15, 16, 29, 30)
    with pytest.raises(ValueError, match="increasing"):
        EvaluationConfig(steps=(2, 1))
    with pytest.raises(ValueError, match="power of two"):
        EvaluationConfig(mesh_resolution=48)


def test_rows_list_the_additions_to_the_paper_that_are_on():
    from autoavatar_jax.configs import get_config

    paper = {m: report.row_additions(get_config("paper").with_method(m).model) for m in ("ours", "pose", "pose_dpose")}
    assert paper == {"ours": [], "pose": [], "pose_dpose": []}
    quick = {m: report.row_additions(get_config("quick").with_method(m).model) for m in ("ours", "pose", "pose_dpose")}
    # Pose reads no derivatives, so their scale is no part of its model.
    assert quick == {"ours": OURS_ADDITIONS, "pose": POSE_ADDITIONS,
                     "pose_dpose": [*POSE_ADDITIONS, "dPose x60"]}
    # The hold prior alone, without the learned retention; only a model that holds heights has one.
    quick_model = get_config("quick").model
    holding = dataclasses.replace(quick_model, additions=dataclasses.replace(
        quick_model.additions, learned_retention=False, prior_extremities=False))
    assert report.row_additions(holding) == ["hold prior", "dPose x60"]
    retaining = dataclasses.replace(holding, method="pose", additions=dataclasses.replace(
        holding.additions, learned_retention=True))
    assert report.row_additions(retaining) == ["body prior"]
    # Rows are ordered by method id, as the paper lists them.
    assert report._ordered(["ours", "pose_dpose", "hold", "pose", "body", "pose_tcn"]) == [
        "body", "hold", "pose", "pose_tcn", "pose_dpose", "ours"]
    assert {report.LABELS[m] for m in report.ROW_ORDER} == {"Body (untrained)", "Hold (untrained)", "Pose",
                                                             "PoseTCN", "Pose+dPose", "G-embed", "L-embed", "Ours"}
