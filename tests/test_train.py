import dataclasses
import json
import shutil
import struct
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from autoavatar_jax import configs, files
from autoavatar_jax import train as train_module
from autoavatar_jax.configs import ExperimentConfig, TrainConfig, config_from_json, get_config
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.data.pipeline import PointCounts, device_cache_from_arrays, sample_window, with_rollout
from autoavatar_jax.model.autoavatar import AutoAvatar, encode_heights, posed_frame
from autoavatar_jax.model.avatar import Avatar
from autoavatar_jax.model.losses import LossWeights
from autoavatar_jax.runs import Checkpoints, RunDir, load_run
from autoavatar_jax.train import (
    init_state,
    load_training_data,
    make_optimizer,
    rollout_histories,
    train,
    train_step,
    window_loss,
)

from helpers import jit_once, perturbed


def with_train(config: ExperimentConfig, **fields) -> ExperimentConfig:
    return dataclasses.replace(config, train=dataclasses.replace(config.train, **fields))


def with_model(config: ExperimentConfig, **fields) -> ExperimentConfig:
    return dataclasses.replace(config, model=dataclasses.replace(config.model, **fields))


# The tiny experiment's 'ours' configuration (tests/conftest.py), logged and checkpointed more
# often: train_step normalises those intervals away, so the two share one compilation per stage.
TINY = get_config(
    "smoke", model=dict(uv_resolution=16),
    train=dict(stage1_steps=3, stage2_steps=2, stage1_points=(64, 64, 32), stage2_points=(32, 32, 16),
               checkpoint_every=2, log_every=1),
)


@pytest.fixture(scope="module")
def data(tiny_cache):
    return load_training_data(tiny_cache, TINY)


@pytest.fixture(scope="module")
def whole_run(tmp_path_factory, tiny_cache, data):
    """TINY trained to the end in one call: (run dir, final state, how many compilations of
    the update that added)."""
    run = tmp_path_factory.mktemp("whole") / "run"
    before = train_module._jitted_update._cache_size()
    final = train(tiny_cache, run, TINY, show_progress=False, data=data)
    return run, final, train_module._jitted_update._cache_size() - before


def read_metrics(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def read_event_scalars(run) -> dict:
    """{tag: [(step, value), ...]} of every scalar in the run's TensorBoard event files, read
    with TensorBoard's record framing (u64 length, u32 crc, payload, u32 crc) and
    tensorboardX's Event proto, restarts purged as TensorBoard purges them."""
    from tensorboardX.proto.event_pb2 import Event

    scalars = {}
    for path in sorted(run.glob("events.out.tfevents.*")):
        content, offset = path.read_bytes(), 0
        while offset < len(content):
            (length,) = struct.unpack_from("<Q", content, offset)
            event = Event.FromString(content[offset + 12 : offset + 12 + length])
            offset += 12 + length + 4
            if event.HasField("session_log") and event.session_log.status == event.session_log.START:
                # A restart: TensorBoard drops what was logged at or after its step.
                scalars = {tag: [(t, v) for t, v in values if t < event.step] for tag, values in scalars.items()}
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append((int(event.step), float(value.simple_value)))
        assert offset == len(content), f"{path} ends inside a record"
    return scalars


def committed(*trees):
    return jax.device_put(trees, jax.devices()[0])


def test_presets_and_bad_configs():
    paper = get_config("paper")
    assert paper.preset == "paper" and paper.model.uv_resolution == 256
    assert paper.train.stage1_steps == 90000 and paper.train.stage2_steps == 7500 and paper.train.total_steps == 97500
    assert paper.train.stage1_points == (10000, 10000, 2000) and paper.train.stage2_points == (1000, 1000, 500)
    assert (paper.train.learning_rate, paper.train.finetune_learning_rate, paper.train.rollout) == (1e-4, 1e-5, 2)
    assert paper.model.additions is None
    quick = get_config()
    assert quick.preset == "quick" and quick.model.additions.body_prior
    assert (quick.model.neighbours, quick.model.decoder_hidden) == (8, 64)
    assert (TINY.model.method, TINY.model.uv_resolution, TINY.train.total_steps) == ("ours", 16, 5)

    # A field only one section has may be given by name; None leaves the preset's value.
    by_name = get_config("quick", method="pose", stage1_steps=3, uv_resolution=None)
    assert by_name == get_config("quick", model=dict(method="pose"), train=dict(stage1_steps=3))
    assert by_name.model.uv_resolution == quick.model.uv_resolution
    assert quick.with_method("pose") == get_config("quick", method="pose")
    seeded = get_config(train=dict(seed=1))
    assert (seeded.train.seed, seeded.evaluation.seed) == (1, 0)
    with pytest.raises(ValueError, match="'seed' is a field of train and evaluation"):
        get_config(seed=1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        TINY.train.stage1_steps = 4

    # The whole tree goes through its JSON record and back (tuples, loss weights included).
    weighted = with_train(TINY, loss_weights=LossWeights(surface=2.0))
    assert config_from_json(json.loads(json.dumps(weighted.to_json()))) == weighted

    with pytest.raises(ValueError, match="unknown preset 'fast'"):
        get_config("fast")
    with pytest.raises(ValueError, match="unknown method"):
        get_config("quick", method="snarf")
    with pytest.raises(ValueError, match="unknown method"):
        TINY.with_method("snarf")
    with pytest.raises(ValueError, match="multiple of 16"):
        get_config("quick", uv_resolution=40)
    with pytest.raises(ValueError, match="model has no field width"):
        get_config("quick", model=dict(width=3))
    with pytest.raises(ValueError, match="no configuration field 'widht'"):
        get_config("quick", widht=3)
    for counts in ((64, 64), (64, 0, 32), (64, 64.0, 32), (64, True, 32)):
        with pytest.raises(ValueError, match="three positive integers"):
            get_config("quick", stage1_points=counts)
    with pytest.raises(ValueError, match="stage2_points"):
        TrainConfig(stage2_points=(1, 2, -3))
    with pytest.raises(ValueError, match="rollout must be >= 1"):
        get_config("quick", rollout=0)


def test_training_data_per_stage(tiny_cache, data):
    """One set of device arrays, windows of one target frame for stage 1 and train.rollout for
    stage 2; a Cache or its directory."""
    assert isinstance(data.cache, Cache) and data.cache.path == Cache(tiny_cache).path
    first, second = data.stages[1], data.stages[2]
    assert (first.history, first.rollout, second.history, second.rollout) == (3, 1, 3, TINY.train.rollout)
    assert second.heights is first.heights and second.points is first.points
    assert first.heights.shape[1] == data.context.body.num_vertices
    starts, longer = np.asarray(first.window_starts), np.asarray(second.window_starts)
    # Each range loses its last rollout - 1 stage-1 starts (all of them when it is shorter).
    lost = sum(min(TINY.train.rollout - 1, max(0, stop - start - first.history)) for _, start, stop in first.ranges)
    assert set(longer) < set(starts) and len(starts) - len(longer) == lost > 0
    again = load_training_data(Cache(tiny_cache), TINY)
    np.testing.assert_array_equal(again.stages[2].window_starts, second.window_starts)


def test_steps_trace_once_and_resume_reproduces_the_run(tmp_path, tiny_cache, data, whole_run):
    whole, final, compiled = whole_run
    assert int(final.step) == 5
    # One compilation per stage at most (none when the tiny experiment made them already): no
    # retracing across steps.
    assert compiled <= 2
    size = train_module._jitted_update._cache_size()
    reference = read_metrics(whole)
    assert [m["step"] for m in reference] == [1, 2, 3, 4, 5]
    assert [m["stage"] for m in reference] == [1, 1, 1, 2, 2]
    keys = {"loss", "surface", "normal", "eikonal", "off_surface", "finite", "nonfinite_total", "seconds",
            "steps_per_second"}
    assert all(keys <= m.keys() for m in reference)
    assert all(m["steps_per_second"] > 0 for m in reference)
    assert [m["seconds"] for m in reference] == sorted(m["seconds"] for m in reference)

    # RUN/config.json: the whole configuration, the cache and its body.
    record = json.loads((whole / "config.json").read_text())
    cache = Cache(tiny_cache)
    assert record == {"config": TINY.to_json(), "cache": str(cache.path), "body_sha256": cache.body_sha256}
    assert RunDir(whole).config() == TINY == config_from_json(record["config"])

    # Killed right after the checkpoint at step 2: the step-3 checkpoint never made it.
    part = tmp_path / "part"
    train(tiny_cache, part, TINY, show_progress=False, data=data, max_steps=2)
    with pytest.raises(ValueError, match="checkpoint that restores is at step 2 of 5"):
        load_run(part)
    assert load_run(part, finished=False)[1] == TINY
    train(tiny_cache, part, TINY, resume=True, show_progress=False, data=data, max_steps=1)
    shutil.rmtree(part / "checkpoints" / "3")
    resumed = train(tiny_cache, part, TINY, resume=True, show_progress=False, data=data)
    again = read_metrics(part)
    assert [m["step"] for m in again] == [1, 2, 3, 4, 5]
    # TensorBoard, too, shows each step once: the lost step 3 is purged, not shown twice.
    assert [step for step, _ in read_event_scalars(part)["train/loss"]] == [1, 2, 3, 4, 5]
    np.testing.assert_allclose([m["loss"] for m in again], [m["loss"] for m in reference], rtol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(resumed.params), jax.tree_util.tree_leaves(final.params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    # Neither the later runs nor a configuration differing only in stage 2's length, logging,
    # checkpointing and seed compile the update again.
    other = with_train(TINY, stage2_steps=9, checkpoint_every=5, log_every=3, seed=4)
    state, cache_1, cache_2, context = committed(init_state(other, data.context), data.stages[1], data.stages[2],
                                                 data.context)
    state, _ = train_step(other, 1)(state, cache_1, context)
    train_step(other, 2)(state, cache_2, context)
    assert train_module._jitted_update._cache_size() == size

    # load_run gives back the trained parameters, not a fresh initialisation.
    avatar, config = load_run(whole)
    assert config == TINY and isinstance(avatar, Avatar) and avatar.config == TINY.model
    fresh = init_state(TINY, data.context).params
    moved = 0
    for got, want, start in zip(*(jax.tree_util.tree_leaves(t) for t in (avatar.params, final.params, fresh))):
        np.testing.assert_array_equal(got, want)
        moved += not np.array_equal(got, start)
    assert moved == len(jax.tree_util.tree_leaves(fresh))


def test_tensorboard_events_hold_the_logged_scalars(whole_run):
    """With tensorboardX installed and tensorboard left at None, the run directory holds event
    files with every metrics line's scalars (tensorboard=False writes none: see
    test_refuses_another_configuration)."""
    pytest.importorskip("tensorboardX")
    whole, _, _ = whole_run
    files = list(whole.glob("events.out.tfevents.*"))
    assert files and all(f.stat().st_size > 0 for f in files)
    scalars = read_event_scalars(whole)
    metrics = read_metrics(whole)
    assert [step for step, _ in scalars["train/loss"]] == [m["step"] for m in metrics]
    np.testing.assert_allclose([v for _, v in scalars["train/loss"]], [m["loss"] for m in metrics], rtol=1e-6)
    assert [v for _, v in scalars["train/stage"]] == [1, 1, 1, 2, 2]
    assert all(v > 0 for _, v in scalars["train/steps_per_second"])
    assert {"train/surface", "train/normal", "train/eikonal", "train/off_surface"} <= scalars.keys()


def test_a_checkpoint_refuses_another_model(whole_run, data):
    """A checkpoint of the 'ours' run restored into the state of another model configuration
    is refused, naming the first key that differs; the run's own configuration restores it."""
    whole, final, _ = whole_run
    shape_of = lambda config: jax.eval_shape(lambda: init_state(config, data.context))  # noqa: E731
    with Checkpoints(whole) as checkpoints:
        assert checkpoints.latest_step() == 5
        with pytest.raises(ValueError, match=r"key params\.params\.decoder\.\S+ has shape \(\d+,?.*\), the "
                                             r"configuration's model \("):
            checkpoints.restore(shape_of(with_model(TINY, decoder_hidden=32)))
        # 'pose' has no derivative compressor.
        with pytest.raises(ValueError, match=r"unexpected key \S*params\.derivative_compressor\."):
            checkpoints.restore(shape_of(TINY.with_method("pose")))
        restored = checkpoints.restore(shape_of(TINY))
    assert int(restored.step) == 5
    for got, want in zip(jax.tree_util.tree_leaves(restored), jax.tree_util.tree_leaves(final)):
        np.testing.assert_array_equal(got, want)


def test_stage_2_starts_a_fresh_adam_at_its_own_rate(data):
    """Adam's first update from a fresh state moves each parameter by the learning rate (its
    sign, scaled); with a constant gradient every update does. So the rates are read off the
    update sizes, and the fresh start of stage 2 off the optimiser's step count."""
    config = with_train(TINY, learning_rate=1e-3, finetune_learning_rate=1e-6)
    params = {"w": jnp.ones(3)}
    gradient = {"w": jnp.array([0.5, -2.0, 1e-3])}
    for stage, rate in ((1, 1e-3), (2, 1e-6)):
        optimizer = make_optimizer(config.train, stage)
        updates, _ = optimizer.update(gradient, optimizer.init(params), params)
        np.testing.assert_allclose(np.abs(np.asarray(updates["w"])), [rate] * 3, rtol=1e-4)

    # The training step: TINY's rates are 1e-4 then 1e-5, and stage 2's first update is a
    # fresh Adam's (exactly the fine-tuning rate on the parameter that moves most).
    state, stages, context = committed(init_state(TINY, data.context), data.stages, data.context)
    changes, counts = [], []
    for step in range(TINY.train.stage1_steps + 2):
        stage = 1 if step < TINY.train.stage1_steps else 2
        before = jax.tree_util.tree_map(np.asarray, state.params)  # the step donates its input
        state, _ = train_step(TINY, stage)(state, stages[stage], context)
        after = zip(jax.tree_util.tree_leaves(state.params), jax.tree_util.tree_leaves(before))
        changes.append(max(float(np.abs(np.asarray(a) - b).max()) for a, b in after))
        counts.append(int(state.opt_state[0].count))
    stage1 = TINY.train.stage1_steps
    assert counts == list(range(1, stage1 + 1)) + [1, 2]
    np.testing.assert_allclose(changes[0], TINY.train.learning_rate, rtol=1e-3)
    assert all(c < 3.0 * TINY.train.learning_rate for c in changes[1:stage1])
    # float32 parameters near 1 resolve a change of 1e-5 to about 1e-7.
    np.testing.assert_allclose(changes[stage1], TINY.train.finetune_learning_rate, rtol=0.02)


def test_refuses_another_configuration(tmp_path, tiny_cache, data):
    run = tmp_path / "run"
    train(tiny_cache, run, TINY, show_progress=False, data=data, max_steps=1, tensorboard=False)
    assert not list(run.glob("events.out.tfevents.*"))  # tensorboard=False writes no events
    with pytest.raises(ValueError, match="pass --resume"):
        train(tiny_cache, run, TINY, show_progress=False, data=data)
    with pytest.raises(ValueError, match="model.method: 'ours' there, 'pose' now"):
        train(tiny_cache, run, TINY.with_method("pose"), resume=True, show_progress=False)
    with pytest.raises(ValueError, match="train.seed: 0 there, 1 now"):
        train(tiny_cache, run, with_train(TINY, seed=1), resume=True, show_progress=False, data=data)
    assert RunDir(run).config() == TINY  # the refused calls left the record alone
    # Training never reads the evaluation settings: a resume with others is the same run.
    other_evaluation = dataclasses.replace(TINY, evaluation=dataclasses.replace(TINY.evaluation, every=7))
    train(tiny_cache, run, other_evaluation, resume=True, show_progress=False, data=data, max_steps=1,
          tensorboard=False)
    assert RunDir(run).config() == other_evaluation and RunDir(run).latest_step() == 2
    (run / "config.json").unlink()
    with pytest.raises(ValueError, match="holds checkpoints but no config.json"):
        train(tiny_cache, run, TINY, show_progress=False, data=data)


def test_the_command_line_reaches_the_configuration(tmp_path, monkeypatch, capsys):
    seen = {}

    class Finished:
        step, nonfinite = 7, 0

    def record(cache, out, config, **kwargs):
        seen.update(cache=cache, out=out, config=config, **kwargs)
        return Finished()

    monkeypatch.setattr(train_module, "train", record)
    # A preset whose other weights differ from the defaults too, so keeping them shows.
    quick_train = {**configs.PRESETS["quick"]["train"], "loss_weights": dict(surface=50.0, normal=0.3)}
    monkeypatch.setitem(configs.PRESETS["quick"], "train", quick_train)
    sets = ["train.loss_weights.surface=7.5", "train.learning_rate=3e-4", "train.finetune_learning_rate=2e-6",
            "train.stage1_steps=5", "train.seed=3", "model.uv_resolution=32", "train.differentiable_rollout=true",
            "train.batch=2"]
    argv = ["--cache", str(tmp_path), "--out", str(tmp_path / "run"), "--method", "pose", "--devices", "1",
            "--quiet", *(arg for assignment in sets for arg in ("--set", assignment))]
    assert train_module.main(argv) == 0
    config = seen["config"]
    assert isinstance(config, ExperimentConfig) and config.preset == "quick"
    # A nested field replaces the preset's surface weight, keeping its other weights.
    quick_weights = get_config("quick").train.loss_weights
    assert config.train.loss_weights == dataclasses.replace(quick_weights, surface=7.5) != LossWeights(surface=7.5)
    assert config.model.method == "pose"
    assert (config.train.learning_rate, config.train.finetune_learning_rate) == (3e-4, 2e-6)
    assert (config.train.stage1_steps, config.train.seed, config.model.uv_resolution) == (5, 3, 32)
    assert config.train.differentiable_rollout and config.evaluation.seed == 0
    # Everything not given is the preset's.
    assert config == get_config("quick", model=dict(method="pose", uv_resolution=32), train=dict(
        stage1_steps=5, seed=3, learning_rate=3e-4, finetune_learning_rate=2e-6, differentiable_rollout=True,
        loss_weights=dataclasses.replace(quick_weights, surface=7.5), batch=2))
    assert seen["devices"] == 1
    assert (seen["cache"], seen["out"]) == (tmp_path, tmp_path / "run")
    assert not seen["resume"] and not seen["show_progress"]
    assert seen["tensorboard"] is None  # tensorboardX decides
    assert "trained pose to step 7" in capsys.readouterr().out

    assert train_module.main(["--cache", str(tmp_path), "--out", str(tmp_path / "run"), "--tensorboard",
                              "--resume", "--preset", "paper"]) == 0
    assert seen["tensorboard"] is True and seen["resume"] and seen["show_progress"] and seen["devices"] is None
    assert seen["config"] == get_config("paper")
    assert train_module.main(["--cache", str(tmp_path), "--out", str(tmp_path / "run"), "--set",
                              "train.checkpoint_every=7", "--resume", "--extend"]) == 0
    assert seen["config"].train.checkpoint_every == 7 and seen["extend"]
    assert train_module.main(["--cache", str(tmp_path), "--out", str(tmp_path / "run"), "--method", "snarf"]) == 2
    assert "error: unknown method 'snarf'" in capsys.readouterr().err
    for field, value in (("stage1_steps", "-5"), ("stage2_steps", "-1"), ("checkpoint_every", "0"), ("batch", "0")):
        argv = ["--cache", str(tmp_path), "--out", str(tmp_path / "run"), "--set", f"train.{field}={value}"]
        assert train_module.main(argv) == 2
        assert f"train.{field} must be >= {0 if 'steps' in field else 1}, got {value}" in capsys.readouterr().err
    argv = ["--cache", str(tmp_path), "--out", str(tmp_path / "run"), "--set", "train.stage1_steps=many"]
    assert train_module.main(argv) == 2
    assert "error: train.stage1_steps takes an integer, got 'many'" in capsys.readouterr().err
    # --help lists every field with each preset's value.
    with pytest.raises(SystemExit):
        train_module.main(["--help"])
    shown = capsys.readouterr().out
    assert "train.loss_weights.surface" in shown and "model.uv_resolution" in shown and "smoke" in shown


def test_non_finite_steps_are_skipped(data):
    fresh, cache, context = committed(init_state(TINY, data.context), data.stages[1], data.context)
    poisoned = dataclasses.replace(cache, points=jnp.full_like(cache.points, jnp.nan))
    expected = jax.tree_util.tree_map(np.asarray, fresh.params)
    after, metrics = train_step(TINY, 1)(fresh, poisoned, context)
    assert not bool(metrics["finite"]) and int(after.nonfinite) == 1 and int(after.step) == 1
    for a, b in zip(jax.tree_util.tree_leaves(after.params), jax.tree_util.tree_leaves(expected)):
        np.testing.assert_array_equal(a, b)


def test_a_batch_steps_along_the_mean_gradient_of_distinct_windows(data):
    """train.batch=2: one update draws two different windows from its step's key and follows
    the mean of their gradients. Adam's first moment after one step from a fresh state is
    (1 - b1) g, so the gradient the update used is read back from it, magnitudes included, and
    compared with the two windows' gradients computed one at a time."""
    config = with_train(TINY, batch=2)
    state, context, cache = committed(init_state(config, data.context), data.context, data.stages[1])
    params, key = jax.tree_util.tree_map(np.asarray, (state.params, state.key))  # the step donates its input
    after, metrics = train_step(config, 1)(state, cache, context)
    assert bool(metrics["finite"])
    used = [np.asarray(mu) / (1.0 - 0.9) for mu in jax.tree_util.tree_leaves(after.opt_state[0].mu)]
    # The update's own key derivation: its sample key split into one key a window.
    _, sample_key = jax.random.split(jax.random.wrap_key_data(key))
    train = config.train
    counts = PointCounts(*train.stage1_points, sigma=train.perturbation_sigma, margin=train.box_margin)
    windows = [sample_window(k, cache, counts) for k in jax.random.split(sample_key, 2)]
    assert np.abs(np.asarray(windows[0].surface_points) - np.asarray(windows[1].surface_points)).max() > 1e-3
    gradient = jit_once(jax.grad(lambda p, c, w: window_loss(p, c, w, config.model, train, 1)[0]))
    first, second = ([np.asarray(g) for g in jax.tree_util.tree_leaves(gradient(params, context, w))] for w in windows)
    scale = max(np.abs(g).max() for g in used)
    assert scale > 0.0
    for got, a, b in zip(used, first, second):
        np.testing.assert_allclose(got, 0.5 * (a + b), rtol=1e-3, atol=1e-5 * scale)
    assert max(np.abs(a - b).max() for a, b in zip(first, second)) > 0.1 * scale


@pytest.fixture(scope="module")
def rollout_setup(data):
    """'ours' untrained and live (every weight perturbed), and stage-2 windows of three and of
    two rollout steps. All committed to the device: jit compiles again for arguments placed
    otherwise, and the two rollout tests share their programs."""
    config = with_train(TINY, rollout=3)
    untrained = init_state(config, data.context).params
    windows = {steps: sample_window(jax.random.key(0), with_rollout(data.stages[1], steps), PointCounts(64, 64, 32))
               for steps in (3, 2)}
    return config, *committed(perturbed(untrained, 5, 1e-3), untrained, windows)


# The quick preset's: the rollout tests' two-step losses bracket near the history's heights.
WARM_BRACKET = 0.005


# The two-step window's loss and its gradient, detached or differentiable (the static training
# fields): one program each that both rollout tests call. The context and the window are
# arguments, not constants folded into each program.
def _two_step_loss(params, context, window, model, train):
    return window_loss(params, context, window, model, train, 2)[0]


two_step_loss_and_gradient = jax.jit(jax.value_and_grad(_two_step_loss), static_argnums=(3, 4))


def test_detached_rollout_matches_the_scan_and_encodes_its_own_prediction(data, rollout_setup):
    """The detached rollout (a forward scan for the histories, then side-by-side losses) gives
    the loss of the differentiable scan, and each step reads the previous step's prediction,
    re-encoded: checked against predictions made by hand from the network's encode and decode,
    without `Avatar` or `rollout`."""
    config, params, _, windows = rollout_setup
    window = windows[3]
    context, model = data.context, config.model
    histories = jit_once(lambda p: rollout_histories(Avatar(p, context, model), window, 3))(params)

    @jit_once
    def predicted_heights(params, heights, poses):
        net, avatar = AutoAvatar(model), Avatar(params, context, model)
        features = net.apply(params, context, heights, poses, method=AutoAvatar.features)
        frame = posed_frame(context, poses[-1], features)
        sdf = lambda points: avatar.sdf(frame, points)  # noqa: E731
        return encode_heights(sdf, frame.vertices, frame.normals, model)

    # Step 0: ground-truth history, poses 0-3; step 1: step 1's history, poses 1-4.
    first = predicted_heights(params, window.heights[-3:], window.poses[:4])
    second = predicted_heights(params, histories[1], window.poses[1:5])
    assert histories.shape == (3, 3, context.body.num_vertices)
    np.testing.assert_array_equal(histories[0], window.heights)
    np.testing.assert_array_equal(histories[1, :2], window.heights[1:])
    np.testing.assert_allclose(histories[1, 2], first, atol=5e-5)
    np.testing.assert_array_equal(histories[2, :2], histories[1, 1:])
    np.testing.assert_allclose(histories[2, 2], second, atol=5e-5)
    assert float(jnp.abs(histories[1, 2] - window.target_heights[0]).max()) > 1e-3
    # The loss over the two-step window, both ways, re-encoding near the history's heights first.
    two_steps = with_train(config, rollout=2, warm_bracket=WARM_BRACKET).train
    (detached, _), (scanned, _) = (
        two_step_loss_and_gradient(params, context, windows[2], model, dataclasses.replace(two_steps, **how))
        for how in (dict(differentiable_rollout=False), dict(differentiable_rollout=True)))
    np.testing.assert_allclose(detached, scanned, rtol=1e-5)


def test_differentiable_rollout_gradient_matches_finite_differences(data, rollout_setup):
    """Through the re-encoding's root find (implicit gradients; bracketed near the history's
    heights first, whose loop is not differentiated), the gradient of a two-step rollout loss
    matches a central difference. The direction is the part of the gradient that
    flows through step 1's re-encoded surface into step 2's history (differentiable minus
    detached), so the difference tells the two apart: the finite difference must side with the
    differentiable gradient. The parameters are the untrained ones: the body prior gives one
    smooth crossing per line, so the loss is smooth at the finite difference's scale (with
    random weights a line can switch between crossings within it)."""
    config, _, params, windows = rollout_setup
    config = with_train(config, rollout=2, differentiable_rollout=True, warm_bracket=WARM_BRACKET)
    context, model, window = data.context, config.model, windows[2]
    detached_config = dataclasses.replace(config.train, differentiable_rollout=False)
    loss_and_gradient = lambda p, t: two_step_loss_and_gradient(p, context, window, model, t)  # noqa: E731
    leaves = jax.tree_util.tree_leaves
    dot = jax.jit(lambda a, b: sum(jnp.vdot(x, y) for x, y in zip(leaves(a), leaves(b))))

    @jit_once
    def unit_direction(differentiable, detached):
        through = jax.tree_util.tree_map(jnp.subtract, differentiable, detached)
        return jax.tree_util.tree_map(lambda g: g / jnp.sqrt(dot(through, through)), through)

    shifted = jit_once(lambda step, params, direction: jax.tree_util.tree_map(lambda p, d: p + step * d, params,
                                                                             direction))
    _, differentiable_gradient = loss_and_gradient(params, config.train)
    _, detached_gradient = loss_and_gradient(params, detached_config)
    direction = unit_direction(differentiable_gradient, detached_gradient)
    eps = 1e-4
    finite = (float(loss_and_gradient(shifted(eps, params, direction), config.train)[0])
              - float(loss_and_gradient(shifted(-eps, params, direction), config.train)[0])) / (2 * eps)
    differentiable, detached = float(dot(differentiable_gradient, direction)), float(dot(detached_gradient, direction))
    # The root find stops at 4 iterations or a 10 um bracket, so the loss is smooth only to a
    # few percent at this scale: on one CPU the central differences at eps 3e-5, 1e-4 and 3e-4
    # gave 1.099, 1.188 and 1.159 against the implicit gradient's 1.148 (a 2 cm prior blend;
    # with the default one, 60.76 at 1e-4 against 58.51, the detached gradient 40.00). The
    # check that matters is the next one: the finite difference is several times closer to
    # the differentiable gradient than to the detached one.
    np.testing.assert_allclose(differentiable, finite, rtol=5e-2)
    assert abs(differentiable - finite) < 0.25 * abs(differentiable - detached), (differentiable, detached, finite)


def test_overfits_a_two_frame_window(tiny_cache, data):
    """Training fits two frames: with the history shifted outwards by 1.5-3.5 cm, varying over
    the body, the untrained model (which holds the latest surface) misses the scans by about
    that much. No single output bias undoes a shift that varies from vertex to vertex: the
    surface loss falls at least tenfold only if the UNet's features learn it, which is checked
    by zeroing them. The loss is the weighted sum
    of its terms, with non-default weights. At 5e-4 and at 1e-4 the features instead settle
    into per-channel constants at tanh's bounds and the loss stalls near 6 mm."""
    weights = LossWeights(surface=2.0, normal=0.5, eikonal=0.5, off_surface=0.2)
    config = with_train(
        TINY, stage1_steps=120, stage2_steps=0, learning_rate=3e-4, stage1_points=(256, 256, 64), loss_weights=weights
    )
    # The shift covers head, hands and feet too, where prior_extremities would hold it.
    config = with_model(config, additions=dataclasses.replace(config.model.additions, prior_extremities=False))
    arrays = {k: np.asarray(v) for k, v in Cache(tiny_cache).arrays("jumping_jacks").items()}
    vertices = np.asarray(data.context.body.v_template)
    shift = 0.025 + 0.01 * np.sin(4.0 * vertices[:, 1])
    arrays["heights"] = arrays["heights"] + shift.astype(np.float32)
    # Frames 0-4 with a history of 3 hold exactly two windows: targets 3 and 4.
    cache = device_cache_from_arrays({"jumping_jacks": arrays}, [("jumping_jacks", 0, 5)], history=3)
    assert cache.window_starts.shape == (2,)
    state, context, cache = committed(init_state(config, data.context), data.context, cache)
    initial = jax.tree_util.tree_map(np.asarray, state.params)  # the step donates its input
    step = train_step(config, 1)
    compiled = train_module._jitted_update._cache_size()
    surface = []
    for _ in range(config.train.stage1_steps):
        state, metrics = step(state, cache, context)
        surface.append(float(metrics["surface"]))
        terms = {k: float(metrics[k]) for k in ("surface", "normal", "eikonal", "off_surface")}
    # Another learning rate and point counts are another program, compiled once for 120 steps.
    assert train_module._jitted_update._cache_size() == compiled + 1
    weighted = sum(getattr(weights, k) * v for k, v in terms.items())
    np.testing.assert_allclose(float(metrics["loss"]), weighted, rtol=1e-5)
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
    surface_of = jit_once(lambda p: window_loss(p, context, window, config.model, config.train, 1)[1]["surface"])
    trained, without_features = float(surface_of(state.params)), float(surface_of(silenced))
    assert without_features > 3.0 * trained, (trained, without_features)


HOLD_DIRECTORY = """
import sys, time
from autoavatar_jax import files
with files.owned_directory(sys.argv[1]):
    print("held", flush=True)
    time.sleep(600)
"""


def test_a_run_directory_has_one_owner_at_a_time(tmp_path, tiny_cache, data):
    """Another live process holding the run directory is refused, naming it and the holder's
    pid; once the holder is killed (SIGKILL, no cleanup) the OS has released the lock."""
    run = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", HOLD_DIRECTORY, str(run)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(files.DirectoryBusy, match=rf"{run} is in use by process {holder.pid}"):
            train(tiny_cache, run, TINY, show_progress=False, data=data, max_steps=1)
        assert not (run / "config.json").exists()
    finally:
        holder.kill()
        holder.wait()
    train(tiny_cache, run, TINY, show_progress=False, data=data, max_steps=1, tensorboard=False)
    assert RunDir(run).latest_step() == 1
    # Released at the end of the call: the same process may go on.
    train(tiny_cache, run, TINY, resume=True, show_progress=False, data=data, max_steps=1, tensorboard=False)
    assert RunDir(run).latest_step() == 2


def damage(checkpoint, how: str) -> None:
    """Truncates every array chunk of an orbax checkpoint folder, or deletes its item."""
    if how == "delete":
        shutil.rmtree(checkpoint / "default")
        return
    chunks = [p for p in (checkpoint / "default").rglob("*") if p.is_file() and p.parent.name == "d"]
    assert chunks
    for chunk in chunks:
        chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 3])


# Orbax's event loop reports the futures of a failed restore as it closes; nothing is lost.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("how", ["truncate", "delete"])
def test_a_damaged_checkpoint_falls_back_to_the_one_before(tmp_path, tiny_cache, data, whole_run, how):
    """With the newest checkpoint cut short (or its item deleted), load_run and --resume take
    the one before, saying which they skipped; the resumed run ends where the whole run did.
    With none left that restores, the error names the folder."""
    whole, final, _ = whole_run
    run = tmp_path / "run"
    shutil.copytree(whole, run)
    damage(run / "checkpoints" / "5", how)
    skipped = pytest.warns(UserWarning, match=r"skipped checkpoint .*checkpoints/5: it does not restore")
    with skipped, pytest.raises(ValueError, match="checkpoint that restores is at step 4 of 5; continue it with"):
        load_run(run)
    with pytest.warns(UserWarning, match="skipped checkpoint"):
        avatar, _ = load_run(run, finished=False)
    with pytest.warns(UserWarning, match="skipped checkpoint"):
        resumed = train(tiny_cache, run, TINY, resume=True, show_progress=False, data=data, tensorboard=False)
    assert int(resumed.step) == 5
    for a, b in zip(jax.tree_util.tree_leaves(resumed.params), jax.tree_util.tree_leaves(final.params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    assert [m["step"] for m in read_metrics(run)] == [1, 2, 3, 4, 5]
    load_run(run)  # the damaged step was written again

    for step in (4, 5):
        damage(run / "checkpoints" / str(step), how)
    none_left = pytest.raises(ValueError, match=rf"no checkpoint in {run / 'checkpoints'} restores")
    with pytest.warns(UserWarning), none_left:
        load_run(run, finished=False)


def test_a_resumed_run_keeps_its_configuration_unless_extended(tmp_path, tiny_cache, data, whole_run):
    """--resume with other step counts is refused, naming them; --extend may raise them (stage 1
    only before stage 2 began), never lower them. A torn last metrics line is dropped with a
    warning; a truncated config.json is an error naming it."""
    whole, _, _ = whole_run
    run = tmp_path / "run"
    shutil.copytree(whole, run)
    longer = with_train(TINY, stage2_steps=3)
    with pytest.raises(ValueError, match=r"train.stage2_steps: 2 there, 3 now \(pass --extend"):
        train(tiny_cache, run, longer, resume=True, show_progress=False, data=data)
    with pytest.raises(ValueError, match="extended, not shortened"):
        train(tiny_cache, run, with_train(TINY, stage2_steps=1), resume=True, extend=True, show_progress=False,
              data=data)
    with pytest.raises(ValueError, match="in stage 2 \\(step 5\\), so stage 1 can no longer be extended"):
        train(tiny_cache, run, with_train(TINY, stage1_steps=4), resume=True, extend=True, show_progress=False,
              data=data)
    assert RunDir(run).config() == TINY
    with pytest.raises(ValueError, match="extend continues an existing run"):
        train(tiny_cache, tmp_path / "new", TINY, extend=True, show_progress=False, data=data)

    with (run / "metrics.jsonl").open("a") as log:
        log.write('{"step": 6, "loss": 0.1')
    with pytest.warns(UserWarning, match=r"metrics.jsonl: dropped its last line, cut short"):
        state = train(tiny_cache, run, longer, resume=True, extend=True, show_progress=False, data=data,
                      tensorboard=False)
    assert int(state.step) == 6 and RunDir(run).config() == longer
    assert [m["step"] for m in read_metrics(run)] == [1, 2, 3, 4, 5, 6]
    assert load_run(run)[1] == longer

    text = (run / "config.json").read_text()
    (run / "config.json").write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match=rf"{run / 'config.json'} is not valid JSON"):
        load_run(run)


def test_a_run_is_resumed_and_loaded_only_on_its_own_body(tmp_path, tiny_cache, data, whole_run):
    """A run whose record names another body model than the cache's is neither resumed nor
    loaded (to be scored or animated) on that cache."""
    whole, _, _ = whole_run
    run = tmp_path / "run"
    shutil.copytree(whole, run)
    record = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**record, "body_sha256": "0" * 64}))
    with pytest.raises(ValueError, match="the run was trained on another body model"):
        train(tiny_cache, run, TINY, resume=True, show_progress=False, data=data)
    with pytest.raises(ValueError, match=f"trained on another body model than {Cache(tiny_cache).path}"):
        load_run(run, tiny_cache)
