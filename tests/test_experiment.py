"""A tiny end-to-end run of `python -m experiments.dfaust` and its refusals of bad input."""

import json

import pytest

from experiments import dfaust

TINY = ["--methods", "ours,pose", "--stage1-steps", "2", "--stage2-steps", "1", "--steps", "1,2",
        "--start-every", "4", "--mesh-resolution", "32", "--quiet"]


@pytest.fixture(scope="module")
def tiny_subject(tmp_path_factory, small_body):
    """A DFaust-layout tree of the synthetic subject: 3 sequences of 12 frames, coarse body."""
    from autoavatar_jax.data.synthetic4d import generate_subject

    root = tmp_path_factory.mktemp("tiny-dfaust") / "data"
    generate_subject(root, frames=12, sequences=["jumping_jacks", "chicken_wings", "one_leg_jump"],
                     body=small_body, show_progress=False)
    return root


@pytest.fixture(scope="module")
def finished_run(tiny_subject, tmp_path_factory):
    out = tmp_path_factory.mktemp("experiment")
    assert dfaust.main(["--data-root", str(tiny_subject), "--out", str(out), *TINY]) == 0
    return out


def test_end_to_end_writes_the_table_plot_and_renders(finished_run):
    out = finished_run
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


def test_rerun_skips_finished_stages(finished_run, tiny_subject, capsys):
    out = finished_run
    before = (out / "eval" / "ours.json").stat().st_mtime_ns
    assert dfaust.main(["--data-root", str(tiny_subject), "--out", str(out), *TINY]) == 0
    printed = capsys.readouterr().out
    assert "finished before" in printed and "done before" in printed
    assert (out / "eval" / "ours.json").stat().st_mtime_ns == before


def test_another_configuration_is_refused(finished_run, tiny_subject, capsys):
    changed = [a if a != "32" else "64" for a in TINY]
    assert dfaust.main(["--data-root", str(tiny_subject), "--out", str(finished_run), *changed]) == 2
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
    assert not (tmp_path / "a").exists() and not (tmp_path / "d").exists()


def test_evaluation_bookkeeping_of_the_settings():
    from autoavatar_jax.evaluate import EvaluationSettings

    settings = EvaluationSettings()
    assert settings.horizon == 30
    assert settings.volume_steps == (2, 4, 8, 16, 30)
    assert settings.inside_steps == (1, 2, 3, 4, 7, 8, 15, 16, 29, 30)
    with pytest.raises(ValueError, match="increasing"):
        EvaluationSettings(steps=(2, 1))
