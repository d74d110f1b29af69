"""The latent-code baselines (g_embed, l_embed): their predictors read every input, auto-decoding
fits embeddings that test-time fitting recovers for an unseen frame, and they run through the
shared rollout and evaluation."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autoavatar_jax.configs import get_config
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.evaluate import evaluate_sequence, summarise, training_frames_mm
from autoavatar_jax.model import latent
from autoavatar_jax.model.fitting import embedding_loss, fit_embeddings, frame_points, training_mean
from autoavatar_jax.runs import load_run
from autoavatar_jax.train import train

from helpers import jit_once, perturbed

LATENT = get_config(
    "smoke", model=dict(method="g_embed", uv_resolution=16, global_embedding=16, additions=None),
    train=dict(stage1_steps=30, stage2_steps=10, stage1_points=(128, 128, 64), stage2_points=(32, 32, 16),
               learning_rate=1e-3, checkpoint_every=40, log_every=20),
    evaluation=dict(steps=(1, 2), every=4, mesh_resolution=16, embedding_steps=10, embedding_points=(64, 64, 32)),
)


def test_every_input_of_each_predictor_reaches_its_output():
    rng = np.random.default_rng(0)
    history = jnp.asarray(rng.standard_normal((3, 8)), jnp.float32)
    poses = jnp.asarray(0.3 * rng.standard_normal((4, 75)), jnp.float32)
    mlp = latent.GlobalPredictor(8)
    # Jitted, as every model call here: op by op, flax's init and the gradient dispatch (and
    # compile) each operation on its own, ten times the cost of one program.
    params = jit_once(mlp.init)(jax.random.key(0), history, poses)
    gradients = jit_once(jax.grad(lambda p, h, x: jnp.sum(mlp.apply(p, h, x) ** 2), argnums=(1, 2)))(
        params, history, poses)
    # Every history embedding, the predicted frame's rotations, every earlier pose's (through the derivatives).
    assert all(float(jnp.abs(gradients[0][t]).max()) > 0 for t in range(3))
    assert all(float(jnp.abs(gradients[1][t, 6:]).max()) > 0 for t in range(4))

    unet = latent.LocalPredictor(4)
    maps = (jnp.asarray(rng.standard_normal((16, 16, 92)), jnp.float32),
            jnp.asarray(rng.standard_normal((3, 16, 16, 98)), jnp.float32),
            jnp.asarray(rng.standard_normal((3, 4, 4, 4)), jnp.float32))
    params = jit_once(unet.init)(jax.random.key(1), *maps)
    # The UNet's output layer starts at zero (as the paper's); a live one shows the paths.
    params = perturbed(params, 2, 0.05)
    out, (pose_grad, derivative_grad, history_grad) = jit_once(
        jax.value_and_grad(lambda p, *m: jnp.sum(unet.apply(p, *m)), argnums=(1, 2, 3)))(params, *maps)
    assert jax.eval_shape(unet.apply, params, *maps).shape == (4, 4, 4)
    assert float(jnp.abs(pose_grad).max()) > 0
    assert all(float(jnp.abs(derivative_grad[t]).max()) > 0 for t in range(3))
    assert all(float(jnp.abs(history_grad[t]).max()) > 0 for t in range(3))


def test_an_embedding_map_repeats_a_global_code_and_upsamples_a_local_one():
    code = jnp.arange(3.0)
    np.testing.assert_array_equal(np.asarray(latent.embedding_map(code, 4)), np.broadcast_to(np.arange(3.0), (4, 4, 3)))
    local = np.random.default_rng(1).standard_normal((4, 4, 2))
    # Half-pixel centres, edges clamped (torch's F.interpolate(mode="bilinear", align_corners=False)).
    source = np.clip((np.arange(16) + 0.5) / 4 - 0.5, 0, 3)
    low = np.floor(source).astype(int)
    high, frac = np.minimum(low + 1, 3), source - low
    rows = local[low] * (1 - frac)[:, None, None] + local[high] * frac[:, None, None]
    expected = rows[:, low] * (1 - frac)[None, :, None] + rows[:, high] * frac[None, :, None]
    np.testing.assert_allclose(np.asarray(latent.embedding_map(jnp.asarray(local, jnp.float32), 16)), expected,
                               atol=1e-5)
    assert latent.embedding_shape("l_embed", 256, 512, 16) == (64, 64, 16)


@pytest.fixture(scope="module")
def latent_run(tmp_path_factory, tiny_cache):
    run = tmp_path_factory.mktemp("latent") / "g_embed"
    train(tiny_cache, run, LATENT, show_progress=False)
    avatar, config = load_run(run, tiny_cache)
    return avatar, config, Cache(tiny_cache)


def test_test_time_fitting_recovers_an_unseen_frame_better_than_the_mean(latent_run):
    avatar, config, cache = latent_run
    assert avatar.params["embeddings"].shape[1:] == (16,)
    name, first, _ = cache.split("extrapolation")[0]
    arrays = cache.arrays(name)
    frame = first + 3
    pool, normals = jnp.asarray(arrays["points"][frame]), jnp.asarray(arrays["normals"][frame])
    points = jit_once(frame_points, static_argnums=3)(jax.random.key(0), pool, normals, (128, 128, 64))
    pose = jnp.asarray(arrays["poses"][frame])
    mean = training_mean(avatar)
    stacked = jax.tree_util.tree_map(lambda x: x[None], points)
    fitted, losses = fit_embeddings(avatar, pose[None], stacked, mean, steps=30, learning_rate=1e-2)
    at_mean = float(jit_once(embedding_loss)(avatar, mean, pose, points))
    assert float(losses[0]) < 0.97 * at_mean
    assert float(jnp.abs(fitted[0] - mean).max()) > 1e-3


def test_the_latent_methods_go_through_the_shared_rollout_and_evaluation(latent_run):
    avatar, config, cache = latent_run
    name, first, stop = cache.split("extrapolation")[0]
    settings = config.evaluation
    records = list(evaluate_sequence(avatar, cache, name, first, stop, settings))
    summary = summarise(records, settings)
    assert summary["starts"] >= 1 and set(summary["scan_to_pred_mm"]) == {"1", "2"}
    assert all(np.isfinite(v) for v in summary["scan_to_pred_mm"].values())
    # Each start's fitted history is scored too, on the frame before its first prediction.
    histories = [r for r in records if r.step == 0]
    assert [(r.start_index, r.frame) for r in histories] == [(i, r.start - 1) for i, r in enumerate(histories)]
    assert len(histories) == summary["starts"] and not any(r.reported for r in histories)
    assert np.isfinite(summary["history_fit_mm"])
    assert np.isfinite(training_frames_mm(avatar, cache, settings, count=2))
    distances = summary["embedding_distance_to_mean"]
    assert set(distances) == {"1", "2"} and all(d > 0 for d in distances.values())
    l_config = dataclasses.replace(config.model, method="l_embed")
    assert l_config.embedding_shape == (4, 4, 16) and l_config.unet_input_channels == 16 + 32


def test_the_report_shows_the_latent_rows_distance_to_the_mean():
    from experiments.report import markdown_tables

    def row(label, **extra):
        return {"label": label, "additions": [], "starts": 2, "scan_to_pred_mm": {"1": 1.0, "2": 2.0},
                "volume_change_mse": {"2": 0.001}, **extra}

    settings = {"subject": "90001", "preset": "smoke", "data_root": None, "evaluation": {"every": 12, "steps": [1, 2]}}
    title = "## Latent methods: predicted embedding's distance to the training mean"
    results = {name: {"ours": row("Ours")} for name in ("interpolation", "extrapolation")}
    assert title not in markdown_tables(results, settings)
    results["extrapolation"]["g_embed"] = row("G-embed", embedding_distance_to_mean={"1": 0.25, "2": 0.0312},
                                              history_fit_mm=2.0714, training_fit_mm=2.05)
    section = markdown_tables(results, settings).split(title)[1].split("## ")[0]
    assert "| extrapolation | G-embed | 0.2500 | 0.0312 | 2.071 | 2.050 |" in section
    assert "Ours" not in section and "interpolation" not in section
