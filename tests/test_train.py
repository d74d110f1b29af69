import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autoavatar_jax.train import (
    TrainConfig,
    init_state,
    load_training_data,
    make_train_step,
    preset_config,
    train,
)

TINY = TrainConfig(
    uv_resolution=16, stage1_steps=3, stage2_steps=2, stage1_points=(64, 64, 32),
    stage2_points=(32, 32, 16), checkpoint_every=2, log_every=1, body_prior=True,
)


@pytest.fixture(scope="module")
def data(tiny_cache):
    return load_training_data(tiny_cache, TINY)


def read_metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_presets_and_bad_configs():
    paper = preset_config("paper")
    assert paper.uv_resolution == 256 and paper.stage1_steps == 90000 and paper.stage2_steps == 7500
    assert paper.stage1_points == (10000, 10000, 2000) and paper.stage2_points == (1000, 1000, 500)
    assert (paper.learning_rate, paper.finetune_learning_rate, paper.rollout) == (1e-4, 1e-5, 2)
    assert not paper.body_prior
    with pytest.raises(ValueError, match="unknown preset 'fast'"):
        preset_config("fast")
    with pytest.raises(ValueError, match="unknown method"):
        preset_config("quick", method="snarf")
    with pytest.raises(ValueError, match="multiple of 16"):
        preset_config("quick", uv_resolution=40)


def test_steps_trace_once_and_resume_reproduces_the_run(tmp_path, tiny_cache, data):
    whole = tmp_path / "whole"
    final = train(tiny_cache, whole, TINY, show_progress=False, data=data)
    assert int(final.step) == 5
    for stage in (1, 2):
        assert make_train_step(TINY, stage)._cache_size() == 1  # no retracing across steps
    reference = read_metrics(whole)
    assert [m["step"] for m in reference] == [1, 2, 3, 4, 5]
    assert [m["stage"] for m in reference] == [1, 1, 1, 2, 2]
    assert all({"loss", "surface", "normal", "eikonal", "off_surface"} <= m.keys() for m in reference)

    # Interrupted after 3 steps, as if killed right after the checkpoint at step 2.
    part = tmp_path / "part"
    train(tiny_cache, part, TINY, show_progress=False, data=data, max_steps=3)
    import shutil

    shutil.rmtree(part / "checkpoints" / "3")
    resumed = train(tiny_cache, part, TINY, resume=True, show_progress=False, data=data)
    again = read_metrics(part)
    assert [m["step"] for m in again] == [1, 2, 3, 4, 5]
    np.testing.assert_allclose([m["loss"] for m in again], [m["loss"] for m in reference], rtol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(resumed.params), jax.tree_util.tree_leaves(final.params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_refuses_another_configuration(tmp_path, tiny_cache, data):
    run = tmp_path / "run"
    train(tiny_cache, run, TINY, show_progress=False, data=data, max_steps=1)
    with pytest.raises(ValueError, match="pass --resume"):
        train(tiny_cache, run, TINY, show_progress=False, data=data)
    with pytest.raises(ValueError, match="method: run has 'ours', this call 'pose'"):
        train(tiny_cache, run, dataclasses.replace(TINY, method="pose"), resume=True, show_progress=False)


def test_non_finite_steps_are_skipped(data):
    state = init_state(TINY, data.context)
    cache = data.caches[1]
    poisoned = dataclasses.replace(cache, points=jnp.full_like(cache.points, jnp.nan))
    step = make_train_step(TINY, 1)
    after, metrics = step(state, poisoned, data.context)
    assert not bool(metrics["finite"]) and int(after.nonfinite) == 1 and int(after.step) == 1
    fresh = init_state(TINY, data.context)
    for a, b in zip(jax.tree_util.tree_leaves(after.params), jax.tree_util.tree_leaves(fresh.params)):
        np.testing.assert_array_equal(a, b)
