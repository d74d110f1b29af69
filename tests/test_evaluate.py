import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from autoavatar_jax.data.prepare import load_manifest, load_subject_body, simplified_scan
from autoavatar_jax.metrics import inside_fractions, scan_inside
from helpers import perturbed

from autoavatar_jax import evaluate
from autoavatar_jax.evaluate import (
    REPORTED_STEPS,
    EvaluationSettings,
    ScanFractions,
    SequenceScores,
    height_errors,
    load_registrations,
    rollout,
    rollout_inputs,
    start_frames,
    step_history,
    step_sdf,
    summarise,
)
from autoavatar_jax.model.autoavatar import (
    AutoAvatar,
    ModelConfig,
    build_context,
    encode_heights,
    frame_sdf,
    freeze_extremities,
)



def test_start_frames_bookkeeping():
    # Every 20th frame, with 30 frames from each start inside the sequence.
    np.testing.assert_array_equal(start_frames(120, history=3), [20, 40, 60, 80])
    np.testing.assert_array_equal(start_frames(240, history=3), np.arange(20, 211, 20))
    # The TCN reads 15 poses before its first prediction: 20 still has them.
    np.testing.assert_array_equal(start_frames(120, history=15), [20, 40, 60, 80])
    np.testing.assert_array_equal(start_frames(100, history=25), [40, 60])
    assert start_frames(49, history=3).size == 0
    assert REPORTED_STEPS == (1, 2, 4, 8, 16, 30)
    with pytest.raises(ValueError, match="every"):
        start_frames(100, history=3, every=0)


@pytest.fixture(scope="module")
def live_model(small_body):
    """An untrained 'ours' (paper decoder) with perturbed weights, so every input matters."""
    model, layout = small_body
    config = ModelConfig(uv_resolution=16, neighbours=8, decoder_hidden=32)
    context = build_context(model, layout, config)
    net = AutoAvatar(config)
    n = model.num_vertices
    params = jax.jit(net.init)(jax.random.key(0), context, jnp.zeros((3, n)), jnp.zeros((4, 75)), jnp.zeros((4, 3)))
    params = perturbed(params, 1, 1e-2)
    return config, context, params


def test_rollout_reads_ground_truth_then_its_own_predictions(live_model):
    config, context, params = live_model
    n = context.body.num_vertices
    length, horizon = 12, 3
    poses = 0.1 * jax.random.normal(jax.random.key(2), (length, 75))
    heights = 0.005 + 0.002 * jax.random.normal(jax.random.key(3), (length, n))
    starts = np.array([3, 6])
    inputs = rollout_inputs(poses, heights, starts, config, horizon)
    assert inputs.poses.shape == (2, 3 + horizon, 75) and inputs.history.shape == (2, 3, n)
    predicted, reference = jax.jit(rollout, static_argnums=(2, 4))(params, context, config, inputs, horizon)
    assert predicted.shape == (2, horizon, n) and reference.shape[:2] == (2, n)

    # Start 6, step by step by hand: ground truth 3..5 first, then the predictions.
    net = AutoAvatar(config)
    decode = lambda *a: net.apply(params, *a, method=AutoAvatar.decode)  # noqa: E731

    @jax.jit
    def by_hand(history, window, first, frozen):
        features = net.apply(params, context, history, window, method=AutoAvatar.encode)
        features = jnp.where(frozen, freeze_extremities(features, first, context.extremity), features)
        sdf = frame_sdf(decode, context, features, window[-1], config)
        return features, encode_heights(context, sdf, window[-1], config)

    history = heights[3:6]
    first = jnp.zeros((n, reference.shape[-1]))
    for k in range(horizon):
        window = poses[6 + k - 3 : 6 + k + 1]
        features, expected = by_hand(history, window, first, k > 0)
        if k == 0:
            first = features
        # Two capped solves to the 1e-5 m tolerance, in differently fused programs, agree to 0.05 mm.
        np.testing.assert_allclose(predicted[1, k], expected, atol=5e-5)
        np.testing.assert_array_equal(step_history(inputs.history[1], predicted[1], k + 1)[:3 - k], history[:3 - k])
        history = jnp.concatenate([history[1:], predicted[1, k][None]], axis=0)
    assert float(jnp.abs(predicted[1, 1] - predicted[1, 0]).max()) > 1e-4

    # step_sdf rebuilds a step's surface: its heights are the rollout's.
    @jax.jit
    def reencoded(predicted, reference):
        sdf = step_sdf(params, context, config, inputs.poses[1], inputs.history[1], predicted, reference, 2)
        return encode_heights(context, sdf, inputs.poses[1][-horizon + 1], config)

    again = reencoded(predicted[1], reference[1])
    np.testing.assert_allclose(again, predicted[1, 1], atol=5e-5)


def test_height_errors():
    truth = jnp.array([[[0.01, -0.02, 0.0]]])
    predicted = jnp.array([[[0.012, 0.05, 0.003]]])
    np.testing.assert_allclose(height_errors(predicted, truth, -0.02), [0.0025])


def test_summarise_averages_every_start_and_counts_missing_surfaces():
    settings = EvaluationSettings(steps=(1, 2, 4))
    a = SequenceScores("a", np.array([20, 40]), np.array([[1.0, 2.0, np.nan], [3.0, 4.0, 5.0]]),
                       np.array([[0.1, 0.3], [0.2, 0.5]]), {}, 0, 0)
    b = SequenceScores("b", np.array([20]), np.array([[5.0, 9.0, 7.0]]), np.array([[0.3, 0.1]]), {}, 0, 0)
    summary = summarise([a, b], settings)
    assert summary["starts"] == 3 and summary["missing_surfaces"] == 1
    assert summary["scan_to_pred_mm"] == pytest.approx({"1": 3.0, "2": 5.0, "4": 6.0})
    assert summary["volume_change_mse"] == pytest.approx({"2": 0.2, "4": 0.3})
    without_volume = dataclasses.replace(b, volume_change=None)
    assert summarise([a, without_volume], settings)["volume_change_mse"] is None
    empty = summarise([], settings)
    assert empty["starts"] == 0 and empty["scan_to_pred_mm"] == {"1": None, "2": None, "4": None}


def _scan_to_registration_mm(cache, registrations, faces, name, t, frame):
    scan, _ = simplified_scan(cache, name, t)
    mesh = trimesh.Trimesh(registrations[name][frame], faces, process=False)
    return 1000.0 * trimesh.proximity.closest_point(mesh, scan)[1].mean()


def test_registrations_are_aligned_with_the_scans(tiny_cache):
    """Each frame's registration is the surface its scan samples: the scan of frame t lies on
    registration t, nearer than on the registrations two frames around it."""
    names = ["jumping_jacks", "one_leg_jump"]
    registrations, why = load_registrations(tiny_cache, names)
    assert why is None
    manifest = load_manifest(tiny_cache)
    faces = np.asarray(load_subject_body(manifest["data_root"], "90001").model.faces)
    for name in names:
        assert registrations[name].shape[0] == manifest["sequences"][name]["frames"]
        for t in (3, 6):
            on, before, after = (_scan_to_registration_mm(tiny_cache, registrations, faces, name, t, f)
                                 for f in (t, t - 2, t + 2))
            assert on < 0.7 * min(before, after), (name, t, on, before, after)


def test_scan_fractions_pair_frames_and_are_read_once(tiny_cache, monkeypatch):
    registrations, _ = load_registrations(tiny_cache, ["jumping_jacks"])
    offsets = np.random.default_rng(0).uniform(-0.025, 0.025, (4, 3))
    reads = []
    real = evaluate.simplified_scan
    monkeypatch.setattr(evaluate, "simplified_scan", lambda *a: reads.append(a[1:]) or real(*a))
    fractions = ScanFractions(tiny_cache, registrations, offsets)
    first = fractions("jumping_jacks", 5)
    again = fractions("jumping_jacks", 5)
    assert reads == [("jumping_jacks", 5)] and again is first
    vertices, faces = real(tiny_cache, "jumping_jacks", 5)
    expected = inside_fractions(lambda p: scan_inside(vertices, faces, p), registrations["jumping_jacks"][5], offsets)
    np.testing.assert_array_equal(first, expected)
    other, _ = real(tiny_cache, "jumping_jacks", 9)
    assert not np.array_equal(other, vertices)
    assert 0.2 < first.mean() < 0.8  # points around a surface: about half inside
