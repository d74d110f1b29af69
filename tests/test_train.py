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


def test_detached_rollout_matches_the_scan_and_encodes_its_own_prediction(data):
    """The detached rollout (forward scan for the histories, then side-by-side losses) gives
    the same loss as the differentiable scan, and step 1 reads step 0's re-encoded prediction."""
    from autoavatar_jax.data.pipeline import PointCounts, sample_window
    from autoavatar_jax.train import rollout_histories, rollout_loss

    config = dataclasses.replace(TINY, rollout=3, neighbours=8, decoder_hidden=32)
    state = init_state(config, data.context)
    # A live output layer, so the prediction differs from the ground truth it starts from.
    leaves, treedef = jax.tree_util.tree_flatten(state.params)
    keys = jax.random.split(jax.random.key(5), len(leaves))
    params = jax.tree_util.tree_unflatten(
        treedef, [x + 1e-3 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)]
    )
    from autoavatar_jax.data.pipeline import with_rollout

    window = sample_window(jax.random.key(0), with_rollout(data.caches[1], 3), PointCounts(64, 64, 32))
    histories = rollout_histories(params, data.context, window, config, 3)
    assert histories.shape == (3, 3, data.context.body.num_vertices)
    np.testing.assert_array_equal(histories[0], window.heights)
    np.testing.assert_array_equal(histories[1, :2], window.heights[1:])
    assert not np.allclose(histories[1, 2], window.target_heights[0])
    detached, _ = rollout_loss(params, data.context, window, config, 3)
    scanned, _ = rollout_loss(params, data.context, window, dataclasses.replace(config, differentiable_rollout=True), 3)
    np.testing.assert_allclose(detached, scanned, rtol=1e-5)


def test_overfits_a_two_frame_window(tiny_cache):
    """Training fits two frames: with the history shifted 2.5 cm outwards the untrained model
    (which holds the latest surface) misses the scans by about that much, and training must
    learn to undo it through the UNet, the features and the decoder: the surface loss falls at
    least tenfold."""
    from autoavatar_jax.data.pipeline import device_cache_from_arrays
    from autoavatar_jax.data.prepare import load_sequence_arrays

    config = dataclasses.replace(
        TINY, stage1_steps=150, stage2_steps=0, learning_rate=1e-3, stage1_points=(256, 256, 64)
    )
    data = load_training_data(tiny_cache, config)
    arrays = {k: np.asarray(v) for k, v in load_sequence_arrays(tiny_cache, "jumping_jacks").items()}
    arrays["heights"] = arrays["heights"] + 0.025
    # Frames 0-4 with a history of 3 hold exactly two windows: targets 3 and 4.
    cache = device_cache_from_arrays({"jumping_jacks": arrays}, [("jumping_jacks", 0, 5)], history=3)
    assert cache.window_starts.shape == (2,)
    state, context = jax.device_put((init_state(config, data.context), data.context), jax.devices()[0])
    step = make_train_step(config, 1)
    surface = []
    for _ in range(config.stage1_steps):
        state, metrics = step(state, cache, context)
        surface.append(float(metrics["surface"]))
    assert surface[0] > 0.015
    assert np.mean(surface[-10:]) < 0.1 * surface[0], (surface[0], surface[-10:])
