import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autoavatar_jax.data.pipeline import PointCounts, device_cache_from_arrays, sample_window, with_rollout
from autoavatar_jax.model.autoavatar import AutoAvatar, decoder_of, encode_heights, frame_sdf
from autoavatar_jax.model.losses import LossWeights
from autoavatar_jax.train import (
    init_state,
    load_run,
    load_training_data,
    make_optimizer,
    make_train_step,
    preset_config,
    rollout_histories,
    rollout_loss,
    train,
)
from autoavatar_jax import train as train_module
from helpers import perturbed


# The tiny experiment's 'ours' configuration (tests/conftest.py), logged and checkpointed more
# often: the update is the same program, so the two share one compilation per stage.
TINY = preset_config(
    "quick", method="ours", uv_resolution=16, stage1_steps=3, stage2_steps=2, stage1_points=(64, 64, 32),
    stage2_points=(32, 32, 16), checkpoint_every=2, log_every=1,
)


@pytest.fixture(scope="module")
def data(tiny_cache):
    return load_training_data(tiny_cache, TINY)


def read_metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def committed(*trees):
    return jax.device_put(trees, jax.devices()[0])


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
        assert make_train_step(TINY, stage)._cache_size() == 1  # no retracing across steps or runs
    reference = read_metrics(whole)
    assert [m["step"] for m in reference] == [1, 2, 3, 4, 5]
    assert [m["stage"] for m in reference] == [1, 1, 1, 2, 2]
    assert all({"loss", "surface", "normal", "eikonal", "off_surface"} <= m.keys() for m in reference)

    # Killed right after the checkpoint at step 2: the step-3 checkpoint never made it.
    part = tmp_path / "part"
    train(tiny_cache, part, TINY, show_progress=False, data=data, max_steps=2)
    train(tiny_cache, part, TINY, resume=True, show_progress=False, data=data, max_steps=1)
    shutil.rmtree(part / "checkpoints" / "3")
    resumed = train(tiny_cache, part, TINY, resume=True, show_progress=False, data=data)
    again = read_metrics(part)
    assert [m["step"] for m in again] == [1, 2, 3, 4, 5]
    np.testing.assert_allclose([m["loss"] for m in again], [m["loss"] for m in reference], rtol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(resumed.params), jax.tree_util.tree_leaves(final.params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)

    # load_run gives back the trained parameters, not a fresh initialisation.
    config, params, _ = load_run(whole)
    assert config == TINY
    fresh = init_state(TINY, data.context).params
    moved = 0
    for got, want, start in zip(*(jax.tree_util.tree_leaves(t) for t in (params, final.params, fresh))):
        np.testing.assert_array_equal(got, want)
        moved += not np.array_equal(got, start)
    assert moved == len(jax.tree_util.tree_leaves(fresh))


def test_the_learning_rate_drops_at_the_stage_switch(data):
    """Adam's first update moves each parameter by the learning rate (its sign, scaled); with a
    constant gradient every update does. So the schedule is read off the update sizes: the
    stage 1 rate for the first stage1_steps updates, the fine-tuning rate after."""
    config = dataclasses.replace(TINY, learning_rate=1e-3, finetune_learning_rate=1e-6)
    optimizer = make_optimizer(config)
    params = {"w": jnp.ones(3)}
    gradient = {"w": jnp.array([0.5, -2.0, 1e-3])}
    state = optimizer.init(params)
    sizes = []
    for _ in range(config.stage1_steps + 2):
        updates, state = optimizer.update(gradient, state, params)
        sizes.append(np.abs(np.asarray(updates["w"])))
    np.testing.assert_allclose(sizes, [[1e-3] * 3] * 3 + [[1e-6] * 3] * 2, rtol=1e-4)

    # And the training step uses that optimiser: TINY's rates are 1e-4 then 1e-5.
    state, caches, context = committed(init_state(TINY, data.context), data.caches, data.context)
    changes = []
    for step in range(TINY.stage1_steps + 1):
        stage = 1 if step < TINY.stage1_steps else 2
        before = jax.tree_util.tree_map(np.asarray, state.params)  # the step donates its input
        state, _ = make_train_step(TINY, stage)(state, caches[stage], context)
        after = jax.tree_util.tree_leaves(state.params)
        changes.append(max(float(np.abs(np.asarray(a) - b).max()) for a, b in zip(after, jax.tree_util.tree_leaves(before))))
    np.testing.assert_allclose(changes[0], TINY.learning_rate, rtol=1e-3)
    assert all(c < 3.0 * TINY.learning_rate for c in changes[1:3])
    # Adam's step after the switch is at most a few times the fine-tuning rate.
    assert changes[3] < 0.4 * TINY.learning_rate, changes


def test_refuses_another_configuration(tmp_path, tiny_cache, data):
    run = tmp_path / "run"
    train(tiny_cache, run, TINY, show_progress=False, data=data, max_steps=1)
    with pytest.raises(ValueError, match="pass --resume"):
        train(tiny_cache, run, TINY, show_progress=False, data=data)
    with pytest.raises(ValueError, match="method: run has 'ours', this call 'pose'"):
        train(tiny_cache, run, dataclasses.replace(TINY, method="pose"), resume=True, show_progress=False)


def test_the_command_line_reaches_the_configuration(tmp_path, monkeypatch, capsys):
    seen = {}

    class Finished:
        step, nonfinite = 7, 0

    def record(cache, out, config, **kwargs):
        seen["config"] = config
        return Finished()

    monkeypatch.setattr(train_module, "train", record)
    argv = ["--cache", str(tmp_path), "--out", str(tmp_path / "run"), "--method", "pose", "--surface-weight", "7.5",
            "--learning-rate", "3e-4", "--finetune-learning-rate", "2e-6", "--stage1-steps", "5", "--seed", "3",
            "--uv-resolution", "32", "--differentiable-rollout", "--quiet"]
    assert train_module.main(argv) == 0
    config = seen["config"]
    assert config.loss_weights == dataclasses.replace(LossWeights(), surface=7.5)
    assert (config.method, config.learning_rate, config.finetune_learning_rate) == ("pose", 3e-4, 2e-6)
    assert (config.stage1_steps, config.seed, config.uv_resolution, config.differentiable_rollout) == (5, 3, 32, True)
    assert "trained pose to step 7" in capsys.readouterr().out


def test_non_finite_steps_are_skipped(data):
    fresh, cache, context = committed(init_state(TINY, data.context), data.caches[1], data.context)
    poisoned = dataclasses.replace(cache, points=jnp.full_like(cache.points, jnp.nan))
    expected = jax.tree_util.tree_map(np.asarray, fresh.params)
    after, metrics = make_train_step(TINY, 1)(fresh, poisoned, context)
    assert not bool(metrics["finite"]) and int(after.nonfinite) == 1 and int(after.step) == 1
    for a, b in zip(jax.tree_util.tree_leaves(after.params), jax.tree_util.tree_leaves(expected)):
        np.testing.assert_array_equal(a, b)


@pytest.fixture(scope="module")
def rollout_setup(data):
    """A live 'ours' (every weight perturbed) and one stage-2 window of three rollout steps."""
    config = dataclasses.replace(TINY, rollout=3)
    params = perturbed(init_state(config, data.context).params, 5, 1e-3)
    window = sample_window(jax.random.key(0), with_rollout(data.caches[1], 3), PointCounts(64, 64, 32))
    return config, params, window


def test_detached_rollout_matches_the_scan_and_encodes_its_own_prediction(data, rollout_setup):
    """The detached rollout (a forward scan for the histories, then side-by-side losses) gives
    the loss of the differentiable scan, and step 1 reads step 0's prediction, re-encoded."""
    config, params, window = rollout_setup
    context = data.context
    scanned_config = dataclasses.replace(config, differentiable_rollout=True)

    @jax.jit
    def run(params):
        histories = rollout_histories(params, context, window, config, 3)
        detached, _ = rollout_loss(params, context, window, config, 3)
        scanned, _ = rollout_loss(params, context, window, scanned_config, 3)
        # Step 0 by hand: ground-truth history, poses 0-3, the prediction re-encoded.
        model_config = config.model_config()
        net = AutoAvatar(model_config)
        features = net.apply(params, context, window.heights[-3:], window.poses[:4], method=AutoAvatar.encode)
        sdf = frame_sdf(decoder_of(net, params), context, features, window.poses[3], model_config)
        return histories, detached, scanned, encode_heights(context, sdf, window.poses[3], model_config)

    histories, detached, scanned, by_hand = run(params)
    assert histories.shape == (3, 3, context.body.num_vertices)
    np.testing.assert_array_equal(histories[0], window.heights)
    np.testing.assert_array_equal(histories[1, :2], window.heights[1:])
    np.testing.assert_allclose(histories[1, 2], by_hand, atol=5e-5)
    np.testing.assert_array_equal(histories[2, :2], histories[1, 1:])
    assert float(jnp.abs(histories[1, 2] - window.target_heights[0]).max()) > 1e-3
    np.testing.assert_allclose(detached, scanned, rtol=1e-5)


def test_differentiable_rollout_gradient_matches_finite_differences(data, rollout_setup):
    """Through the re-encoding's root find (implicit gradients), the gradient of a two-step
    rollout loss matches a central difference. The direction is the part of the gradient that
    flows through step 1's re-encoded surface into step 2's history (differentiable minus
    detached), so the difference tells the two apart: the finite difference must side with the
    differentiable gradient. The parameters are the untrained ones: the body prior gives one
    smooth crossing per line, so the loss is smooth at the finite difference's scale (with
    random weights a line can switch between crossings within it)."""
    config, _, window = rollout_setup
    config = dataclasses.replace(config, rollout=2, differentiable_rollout=True)
    context = data.context
    params = init_state(config, context).params
    loss = lambda p, c: rollout_loss(p, context, window, c, 2)[0]  # noqa: E731
    leaves = jax.tree_util.tree_leaves
    dot = lambda a, b: sum(jnp.vdot(x, y) for x, y in zip(leaves(a), leaves(b)))  # noqa: E731

    @jax.jit
    def directional(params):
        differentiable = jax.grad(loss)(params, config)
        detached = jax.grad(loss)(params, dataclasses.replace(config, differentiable_rollout=False))
        through = jax.tree_util.tree_map(jnp.subtract, differentiable, detached)
        direction = jax.tree_util.tree_map(lambda g: g / jnp.sqrt(dot(through, through)), through)
        eps = 1e-4
        shifted = lambda s: jax.tree_util.tree_map(lambda p, d: p + s * d, params, direction)  # noqa: E731
        finite = (loss(shifted(eps), config) - loss(shifted(-eps), config)) / (2 * eps)
        return dot(differentiable, direction), dot(detached, direction), finite

    differentiable, detached, finite = (float(v) for v in directional(params))
    np.testing.assert_allclose(differentiable, finite, rtol=2e-2)
    assert abs(differentiable - finite) < 0.1 * abs(differentiable - detached), (differentiable, detached, finite)


def test_overfits_a_two_frame_window(tiny_cache, data):
    """Training fits two frames: with the history shifted outwards by 1.5-3.5 cm, varying over
    the body, the untrained model (which holds the latest surface) misses the scans by about
    that much. No single output bias undoes a shift that varies from vertex to vertex: the
    surface loss falls at least tenfold only if the UNet's features learn it, which is checked
    by zeroing them. The loss is the weighted sum
    of its terms, with non-default weights. At 5e-4 and at 1e-4 the features instead settle
    into per-channel constants at tanh's bounds and the loss stalls near 6 mm."""
    from autoavatar_jax.data.prepare import load_sequence_arrays

    weights = LossWeights(surface=2.0, normal=0.5, eikonal=0.5, off_surface=0.2)
    config = dataclasses.replace(
        TINY, stage1_steps=300, stage2_steps=0, learning_rate=3e-4, stage1_points=(256, 256, 64), loss_weights=weights
    )
    arrays = {k: np.asarray(v) for k, v in load_sequence_arrays(tiny_cache, "jumping_jacks").items()}
    vertices = np.asarray(data.context.body.v_template)
    shift = 0.025 + 0.01 * np.sin(4.0 * vertices[:, 1])
    arrays["heights"] = arrays["heights"] + shift.astype(np.float32)
    # Frames 0-4 with a history of 3 hold exactly two windows: targets 3 and 4.
    cache = device_cache_from_arrays({"jumping_jacks": arrays}, [("jumping_jacks", 0, 5)], history=3)
    assert cache.window_starts.shape == (2,)
    state, context, cache = committed(init_state(config, data.context), data.context, cache)
    initial = jax.tree_util.tree_map(np.asarray, state.params)  # the step donates its input
    step = make_train_step(config, 1)
    surface = []
    for _ in range(config.stage1_steps):
        state, metrics = step(state, cache, context)
        surface.append(float(metrics["surface"]))
        terms = {k: float(metrics[k]) for k in ("surface", "normal", "eikonal", "off_surface")}
    np.testing.assert_allclose(float(metrics["loss"]), sum(getattr(weights, k) * v for k, v in terms.items()), rtol=1e-5)
    assert surface[0] > 0.015
    assert np.mean(surface[-10:]) < 0.1 * surface[0], (surface[0], surface[-10:])
    for module in ("unet", "pose_compressor", "derivative_compressor"):
        before, after = (jax.tree_util.tree_leaves(p["params"][module]) for p in (initial, state.params))
        assert max(float(np.abs(np.asarray(a) - b).max()) for a, b in zip(after, before)) > 1e-3, module

    # The fit lives in the features: without the UNet's output it is lost again.
    out_conv = state.params["params"]["unet"]["out_conv"]
    silenced = jax.tree_util.tree_map(lambda x: x, state.params)
    silenced["params"]["unet"]["out_conv"] = jax.tree_util.tree_map(jnp.zeros_like, out_conv)
    window = sample_window(jax.random.key(1), cache, PointCounts(256, 256, 64))
    surface_of = jax.jit(lambda p: rollout_loss(p, context, window, config, 1)[1]["surface"])
    trained, without_features = float(surface_of(state.params)), float(surface_of(silenced))
    assert without_features > 3.0 * trained, (trained, without_features)
