import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from autoavatar_jax import evaluate
from autoavatar_jax.configs import REPORTED_STEPS, EvaluationConfig
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.evaluate import (
    ScanFractions,
    StepRecord,
    frame_at,
    height_errors,
    rollout_inputs,
    rollouts,
    sharded_rollouts,
    start_bucket,
    start_frames,
    summarise,
    volume_change_vertices,
)
from autoavatar_jax.metrics import inside_fractions, scan_inside
from autoavatar_jax.model.additions import Additions
from autoavatar_jax.model.autoavatar import AutoAvatar, ModelConfig, build_context
from autoavatar_jax.model.avatar import Avatar
from autoavatar_jax.model.decoder import init_decoder
from autoavatar_jax.model.frame import encode_heights, freeze_extremities, posed_frame

from helpers import jit_once, perturbed


def test_start_frames_bookkeeping():
    # Every 20th frame, with 30 frames from each start inside the sequence.
    np.testing.assert_array_equal(start_frames(120, 3, 30, 20), [20, 40, 60, 80])
    np.testing.assert_array_equal(start_frames(240, 3, 30, 20), np.arange(20, 211, 20))
    # The TCN reads 15 poses before its first prediction: 20 still has them.
    np.testing.assert_array_equal(start_frames(120, 15, 30, 20), [20, 40, 60, 80])
    np.testing.assert_array_equal(start_frames(100, 25, 30, 20), [40, 60])
    assert start_frames(49, 3, 30, 20).size == 0
    assert REPORTED_STEPS == (1, 2, 4, 8, 16, 30) == EvaluationConfig().steps
    with pytest.raises(ValueError, match="every"):
        start_frames(100, 3, 30, every=0)


def _live_avatar(small_body, method):
    """An untrained avatar (paper decoder) with perturbed weights, so every input matters."""
    model, layout = small_body
    config = ModelConfig(method=method, uv_resolution=16, neighbours=8, decoder_hidden=32)
    context = build_context(model, layout, config)
    n = model.num_vertices
    params = jit_once(AutoAvatar(config).init)(jax.random.key(0), context, jnp.zeros((3, n)),
                                              jnp.zeros((config.pose_frames, 75)))
    return Avatar(perturbed(params, 1, 1e-2), context, config)


@pytest.fixture(scope="module")
def live_avatar(small_body):
    return _live_avatar(small_body, "ours")


def test_rollout_reads_ground_truth_then_its_own_predictions(live_avatar):
    avatar = live_avatar
    config, context, params = avatar.config, avatar.context, avatar.params
    n = context.body.num_vertices
    length, horizon = 12, 3
    # Drawn in numpy: a JAX draw of each shape would compile a program.
    rng = np.random.default_rng(2)
    poses = (0.1 * rng.standard_normal((length, 75))).astype(np.float32)
    heights = (0.005 + 0.002 * rng.standard_normal((length, n))).astype(np.float32)
    starts = np.array([3, 6])
    inputs = rollout_inputs(poses, heights, starts, config, horizon)
    assert inputs.poses.shape == (2, 3 + horizon, 75) and inputs.history.shape == (2, 3, n)
    result = rollouts(avatar, inputs)
    predicted = result.heights
    assert predicted.shape == (2, horizon, n)
    assert result.frames.features.shape[:2] == (2, horizon) and result.frames.vertices.shape == (2, horizon, n, 3)

    # Start 6, step by step by hand, from the network's own features and the avatar's SDF:
    # ground truth 3..5 first, then the predictions; the extremities held on the vertices, not
    # the observers.
    net = AutoAvatar(config)
    queries = jax.device_put(np.asarray(context.body.v_template)[::40] + np.float32(0.01))

    @jit_once
    def by_hand(history, window, first, frozen):
        features = net.apply(params, context, history, window, method=AutoAvatar.features)
        features = jnp.where(frozen, freeze_extremities(features, first, context.extremity), features)
        frame = posed_frame(context, window[-1], features)
        sdf = lambda points: avatar.sdf(frame, points)  # noqa: E731
        return features, encode_heights(sdf, frame.vertices, frame.normals, config), sdf(queries)

    decoded = jit_once(lambda frame: avatar.sdf(frame, queries))
    history = heights[3:6]
    first = np.zeros((n, result.frames.features.shape[-1]), np.float32)
    for k in range(horizon):
        window = poses[6 + k - 3 : 6 + k + 1]
        features, expected, expected_sdf = by_hand(history, window, first, k > 0)
        if k == 0:
            first = features
        # Two capped solves to the 1e-5 m tolerance, in differently fused programs, agree to 0.05 mm.
        np.testing.assert_allclose(predicted[1, k], expected, atol=5e-5)
        # The kept frame is the step's surface: decoding it needs no encoder.
        np.testing.assert_allclose(decoded(frame_at(result, 1, k + 1)), expected_sdf, atol=1e-5)
        history = np.concatenate([history[1:], np.asarray(predicted[1, k])[None]], axis=0)
    assert float(np.abs(np.asarray(predicted[1, 1] - predicted[1, 0])).max()) > 1e-4
    # Re-encoding a kept frame gives back the rollout's heights of that step.
    np.testing.assert_allclose(jit_once(avatar.encode)(frame_at(result, 1, 2)), predicted[1, 1], atol=5e-5)


def test_starts_roll_out_in_equal_chunks_each_start_its_own(live_avatar, monkeypatch):
    assert [start_bucket(n) for n in (1, 2, 3, 13, 16, 17, 40)] == [1, 2, 3, 13, 16, 9, 14]
    assert start_bucket(1, devices=2) == 2 and start_bucket(5, devices=3) == 6
    avatar, n = live_avatar, live_avatar.context.body.num_vertices
    rng = np.random.default_rng(4)
    poses = (0.1 * rng.standard_normal((10, 75))).astype(np.float32)
    heights = (0.005 + 0.002 * rng.standard_normal((10, n))).astype(np.float32)
    three, four = (rollout_inputs(poses, heights, np.arange(3, 3 + s), avatar.config, 1) for s in (3, 4))
    whole_three, whole_four = sharded_rollouts(avatar, three), sharded_rollouts(avatar, four)
    assert whole_three.heights.shape == (3, 1, n) and whole_four.heights.shape == (4, 1, n)
    # Past the chunk size the starts roll out in equal chunks (three in two of two, the last
    # padded), one compilation, each start's rollout its own: the same frames to float32
    # rounding, and re-encoded heights that two capped solves to the 1e-5 m tolerance, in
    # differently fused programs, give to 0.05 mm.
    monkeypatch.setattr(evaluate, "ROLLOUT_CHUNK", 2)
    before = rollouts._cache_size()
    chunked = sharded_rollouts(avatar, three)
    assert rollouts._cache_size() == before + 1
    for got, expected in zip(jax.tree_util.tree_leaves(chunked.frames), jax.tree_util.tree_leaves(whole_four.frames)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(expected)[:3], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(chunked.heights), np.asarray(whole_four.heights[:3]), atol=5e-5)
    np.testing.assert_allclose(np.asarray(whole_three.heights), np.asarray(whole_four.heights[:3]), atol=5e-5)


def test_warm_bracketed_encoding_equals_the_full_bracket_on_the_body_prior(small_body):
    """A frame re-encoded bracketing near the frame before's heights (the evaluation's default,
    `Rollout` steps with warm_bracket) finds the roots the full bracket finds, to the root
    finder's tolerance, on a surface that crosses each line once: the body prior (the decoder's
    residual is zero at initialisation) offset by a smooth field that moves between the frames,
    on a body that moves too. The root finder runs to convergence here; capped at a few
    iterations (the quick preset's 4) the two also differ where neither has converged. (The
    fallback where the guess misses: tests/test_heights.py.)"""
    model, layout = small_body
    config = ModelConfig(method="ours", uv_resolution=16, neighbours=8, decoder_hidden=32, additions=Additions(),
                         height_max_steps=32)
    # The decoder reads no prior bias, so the context need not measure it.
    context = build_context(model, layout, dataclasses.replace(config, additions=None))
    channels = config.feature_width
    decoder = init_decoder(jax.random.key(0), config.feature_channels, config.decoder_hidden, zero_output=True)
    params = {"params": {"decoder": decoder}}
    avatar = Avatar(params, context, config)
    rest = np.asarray(model.v_template)

    def frame(seed, phase):
        pose = 0.1 * jax.random.normal(jax.random.key(seed), (75,))
        offsets = 0.004 + 0.003 * np.sin(12.0 * rest[:, 1] + phase) * np.cos(9.0 * rest[:, 0])
        features = np.zeros((model.num_vertices, channels), np.float32)
        features[:, -1] = offsets
        return jit_once(posed_frame)(context, pose, jnp.asarray(features))

    before, after = frame(1, 0.0), frame(2, 0.4)
    full_bracket = jit_once(lambda frame: avatar.encode(frame))
    warm_bracket = jit_once(lambda frame, guess: avatar.encode(frame, guess, 0.005))
    guess = full_bracket(before)
    full, warm = np.asarray(full_bracket(after)), np.asarray(warm_bracket(after, guess))
    assert np.ptp(warm - np.asarray(guess)) > 2e-3  # the surface moved
    # Where the k-NN's switching neighbours make the SDF jump, a line can cross twice within a
    # millimetre; either crossing is a root.
    assert np.mean(np.abs(warm - full) > 2e-5) < 1e-3
    crossing = jit_once(lambda dh: avatar.sdf(after, after.vertices + (warm + dh)[:, None] * after.normals))
    assert bool(jnp.all((crossing(-2e-5) < 0) & (crossing(2e-5) >= 0)))


def test_height_errors_skip_lines_without_a_crossing():
    """The line at h_min and the one inside throughout (in the last sample interval) are no
    surface to compare with."""
    truth = jnp.array([[[0.01, -0.02, 0.0, 0.08, 0.06]]])
    predicted = jnp.array([[[0.008, 0.05, 0.003, 0.0, 0.0]]])
    np.testing.assert_allclose(height_errors(predicted, truth, -0.02, 0.08), [0.0025], rtol=1e-6)
    np.testing.assert_allclose(height_errors(predicted, truth, -0.02, 0.08, signed=True), [0.0005], atol=1e-9)


def _records(sequence, start, distances, volumes):
    steps = (1, 2, 4)
    return [StepRecord(sequence, 0, start, step, start + step - 1, d, v, None, 10, 100)
            for step, d, v in zip(steps, distances, volumes)]


def test_summarise_averages_every_start_and_counts_missing_surfaces():
    settings = EvaluationConfig(steps=(1, 2, 4))
    records = (_records("a", 20, [1.0, 2.0, np.nan], [None, 0.1, 0.3])
               + _records("a", 40, [3.0, 4.0, 5.0], [None, 0.2, 0.5])
               + _records("b", 20, [5.0, 9.0, 7.0], [None, 0.3, 0.1]))
    unreported = StepRecord("b", 0, 20, 3, 22, None, None, None, 1000, 1000)
    summary = summarise(records + [unreported], settings)
    assert summary["starts"] == 3 and summary["missing_surfaces"] == 1
    assert summary["scan_to_pred_mm"] == pytest.approx({"1": 3.0, "2": 5.0, "4": 6.0})
    assert summary["volume_change_mse"] == pytest.approx({"2": 0.2, "4": 0.3})
    assert summary["query_ratio"] == 0.1  # meshes made for pictures only do not count
    without_volume = records[:-1] + [StepRecord("b", 0, 20, 4, 23, 7.0, None, None, 10, 100)]
    assert summarise(without_volume, settings)["volume_change_mse"] is None
    empty = summarise([], settings)
    assert empty["starts"] == 0 and empty["scan_to_pred_mm"] == {"1": None, "2": None, "4": None}


def _scan_to_registration_mm(cache, registrations, faces, name, t, frame):
    scan, _ = cache.scan(name, t)
    mesh = trimesh.Trimesh(registrations[name][frame], faces, process=False)
    return 1000.0 * trimesh.proximity.closest_point(mesh, scan)[1].mean()


def test_registrations_are_aligned_with_the_scans(tiny_cache):
    """Each frame's registration is the surface its scan samples: the scan of frame t lies on
    registration t, nearer than on the registrations two frames around it."""
    names = ["jumping_jacks", "one_leg_jump"]
    cache = Cache(tiny_cache)
    registrations, why = cache.registrations(names)
    assert why is None
    faces = np.asarray(cache.body().faces)
    for name in names:
        assert registrations[name].shape[0] == cache.sequences[name]["frames"]
        for t in (3, 6):
            on, before, after = (_scan_to_registration_mm(cache, registrations, faces, name, t, f)
                                 for f in (t, t - 2, t + 2))
            assert on < 0.7 * min(before, after), (name, t, on, before, after)


def test_scan_fractions_pair_frames_and_are_read_once(tiny_cache, monkeypatch):
    cache = Cache(tiny_cache)
    registrations, _ = cache.registrations(["jumping_jacks"])
    offsets = np.random.default_rng(0).uniform(-0.025, 0.025, (4, 3))
    reads = []
    real = cache.scan
    monkeypatch.setattr(cache, "scan", lambda *a: reads.append(a) or real(*a))
    fractions = ScanFractions(cache, registrations, offsets)
    first = fractions("jumping_jacks", 5)
    again = fractions("jumping_jacks", 5)
    assert reads == [("jumping_jacks", 5)] and again is first
    vertices, faces = real("jumping_jacks", 5)
    expected = inside_fractions(lambda p: scan_inside(vertices, faces, p), registrations["jumping_jacks"][5], offsets)
    np.testing.assert_array_equal(first, expected)
    other, _ = real("jumping_jacks", 9)
    assert not np.array_equal(other, vertices)
    assert 0.2 < first.mean() < 0.8  # points around a surface: about half inside
    scored = volume_change_vertices(cache.body())
    assert 0 < len(scored) < len(expected)
    subset = ScanFractions(cache, registrations, offsets, scored)
    np.testing.assert_array_equal(subset.centers("jumping_jacks", 5), registrations["jumping_jacks"][5][scored])
    np.testing.assert_array_equal(subset("jumping_jacks", 5), expected[scored])
    with pytest.raises(ValueError, match="vertices must be indices"):
        ScanFractions(cache, registrations, offsets, [0, len(expected)])
