"""Data parallelism on two fake CPU devices (a subprocess: XLA reads the device count once, when
it starts): the sharded training step and the sharded evaluation rollouts equal their
single-device forms, a batch the devices do not divide is refused, and the training command
joins a distributed run and trains on the devices it is given."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

from autoavatar_jax.configs import get_config
from autoavatar_jax.runs import RunDir, load_run
from autoavatar_jax.sharding import check_batch, data_mesh

SCRIPT = textwrap.dedent("""
    import dataclasses, json, socket, sys
    import jax, jax.numpy as jnp, numpy as np
    from autoavatar_jax import train as train_command
    from autoavatar_jax.configs import get_config
    from autoavatar_jax.evaluate import rollout_inputs, rollouts, sharded_rollouts, start_frames
    from autoavatar_jax.data.cache import Cache
    from autoavatar_jax.model.avatar import Avatar
    from autoavatar_jax.runs import init_state
    from autoavatar_jax.sharding import data_mesh, replicate
    from autoavatar_jax.train import load_training_data, train_step

    # The training command first, as one process of a distributed run (before anything starts
    # jax's backend) on one of the two devices: its step is the one-device step below.
    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
    sizes = ["model.uv_resolution=16", "train.stage1_points=64,64,32", "train.batch=2", "train.stage1_steps=1",
             "train.stage2_steps=0"]
    status = train_command.main(["--cache", sys.argv[1], "--out", sys.argv[2], "--preset", "quick", "--method", "pose",
                                 *(a for size in sizes for a in ("--set", size)), "--devices", "1", "--distributed",
                                 "--coordinator", f"127.0.0.1:{port}", "--num-processes", "1", "--process-id", "0",
                                 "--quiet"])
    out = {"command_status": status, "distributed": jax.distributed.is_initialized(),
           "compiled": [train_command._jitted_update._cache_size()]}
    config = get_config("quick", method="pose", uv_resolution=16, stage1_points=(64, 64, 32), batch=2,
                        stage1_steps=1, stage2_steps=0)
    data = load_training_data(sys.argv[1], config)
    out["devices"] = len(jax.devices())
    # Random parameters and a fresh optimiser state: compiling the initialisation would cost
    # more than the steps under test.
    rng = np.random.default_rng(0)
    shapes = jax.eval_shape(lambda: init_state(config, data.context))
    initial = dataclasses.replace(
        jax.tree.map(lambda leaf: np.zeros(leaf.shape, leaf.dtype), shapes),
        params=jax.tree.map(lambda leaf: (0.1 * rng.standard_normal(leaf.shape)).astype(leaf.dtype), shapes.params),
        key=np.array([0, 7], np.uint32))
    states = {}
    for count in (1, 2):
        mesh = data_mesh(count)
        state, context, stages = replicate((initial, data.context, data.stages), mesh)
        state, metrics = train_step(config, 1, mesh)(state, stages[1], context)
        states[count] = jax.device_get(state.params)
        out["compiled"].append(train_command._jitted_update._cache_size())
        out[f"loss_{count}"] = float(metrics["loss"])
        out[f"finite_{count}"] = bool(metrics["finite"])
        out[f"param_devices_{count}"] = sorted({tuple(sorted(d.id for d in leaf.sharding.device_set))
                                               for leaf in jax.tree.leaves(state)})
    def absolute_differences(a, b):
        return np.concatenate([np.abs(np.asarray(x) - np.asarray(y)).ravel()
                               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))])

    differences = absolute_differences(states[1], states[2])
    updates = absolute_differences(states[1], initial.params)
    out["update_difference_p999"] = float(np.percentile(differences, 99.9))
    out["max_update"] = float(updates.max())
    # Adam's first update is lr g / (|g| + eps): at least 0.99 lr where |g| > 99 eps = 1e-6.
    clear = updates >= 0.99 * out["max_update"]
    out["clear_fraction"] = float(clear.mean())
    out["max_clear_update_difference"] = float(differences[clear].max())
    try:
        train_step(get_config("quick", method="pose", batch=3), 1, data_mesh(2))
    except ValueError as error:
        out["odd_batch_error"] = str(error)

    cache = Cache(sys.argv[1])
    avatar = Avatar(states[1], data.context, config.model)
    name, first, stop = cache.split("train")[0]
    arrays = cache.arrays(name)
    starts = first + np.arange(3, 6)
    inputs = rollout_inputs(arrays["poses"], arrays["heights"], starts, config.model, 2)
    split = sharded_rollouts(avatar, inputs, data_mesh(2))
    # Each device rolls out two of the starts padded to four (the last one repeated): one
    # device's rollouts of those same pairs.
    pairs = [jax.tree.map(lambda x: x[0:2], inputs), jax.tree.map(lambda x: x[np.array([2, 2])], inputs)]
    single = jax.tree.map(lambda *parts: np.concatenate(parts)[:3],
                          *[jax.device_get(rollouts(avatar, pair)) for pair in pairs])
    out["rollout_starts"] = int(split.frames.features.shape[0])
    out["rollout_difference"] = max(jax.tree.leaves(jax.tree.map(
        lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max() / max(1.0, np.abs(np.asarray(a)).max())),
        single.frames, split.frames)))
    out["rollout_devices"] = sorted({tuple(sorted(d.id for d in leaf.sharding.device_set))
                                     for leaf in jax.tree.leaves(split)})
    print(json.dumps(out))
""")


@pytest.fixture(scope="module")
def two_devices(tiny_cache, tmp_path_factory):
    env = dict(os.environ)
    # LLVM at -O0 halves XLA's compile time here, and the steps are tiny.
    env["XLA_FLAGS"] = " ".join([env.get("XLA_FLAGS", ""), "--xla_force_host_platform_device_count=2",
                                 "--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true"])
    run = tmp_path_factory.mktemp("distributed") / "pose"
    result = subprocess.run([sys.executable, "-c", SCRIPT, str(tiny_cache), str(run)], env=env, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return {**json.loads(result.stdout.strip().splitlines()[-1]), "run": run}


def test_a_sharded_step_equals_the_single_device_step(two_devices):
    assert two_devices["devices"] == 2
    assert two_devices["finite_1"] and two_devices["finite_2"]
    assert two_devices["loss_1"] == pytest.approx(two_devices["loss_2"], rel=1e-5)
    # Adam's first update is lr g / (|g| + eps), about the learning rate (1e-4) for every
    # parameter whose gradient is well above eps (1e-8): there the two steps agree to a
    # percent of it. Where |g| is near eps or below, the rounding of the gradient's reduction
    # across devices can move the update by up to a whole one (a near-zero gradient's sign
    # decides it), so those elements are held to the 99.9th percentile alone.
    assert two_devices["max_update"] == pytest.approx(1e-4, rel=0.01)
    # 93 % of the parameters are such (near-zero gradients are the rest).
    assert two_devices["clear_fraction"] > 0.5
    assert two_devices["max_clear_update_difference"] < 0.01 * two_devices["max_update"]
    assert two_devices["update_difference_p999"] < 0.05 * two_devices["max_update"]
    # The updated state is replicated over both devices, ready for the next step.
    assert two_devices["param_devices_2"] == [[0, 1]]
    assert two_devices["param_devices_1"] == [[0]]


def test_the_training_command_trains_on_the_devices_it_is_given(two_devices, tiny_cache):
    """`python -m autoavatar_jax.train --distributed --devices 1` in a process that sees two
    devices: it joins its one-process distributed run, trains on one device (the step it
    compiled is the one-device step, which the two-device step is not) and writes the run."""
    assert two_devices["command_status"] == 0 and two_devices["distributed"]
    after_command, after_one, after_two = two_devices["compiled"]
    assert (after_one, after_two) == (after_command, after_command + 1)
    _, config = load_run(two_devices["run"], tiny_cache)
    assert config.model.method == "pose" and config.train.batch == 2
    assert RunDir(two_devices["run"]).metrics()[-1]["step"] == 1


def test_an_odd_batch_is_refused_naming_the_devices(two_devices):
    message = two_devices["odd_batch_error"]
    assert "train.batch = 3" in message and "2 devices" in message and "--set train.batch=N" in message


def test_sharded_evaluation_starts_equal_the_single_device_rollouts(two_devices):
    # Three starts over two devices: padded to four, the copy dropped again.
    assert two_devices["rollout_starts"] == 3
    # Against one device's rollouts at the same per-device batch: XLA:CPU picks its convolution
    # kernels by batch size, and a UNet of random weights amplifies their rounding to 1e-3
    # between batches of 2 and 4. At equal batch only float reassociation is left; a start sent
    # to the wrong device or dropped differs by order 1.
    assert two_devices["rollout_difference"] < 1e-5
    assert two_devices["rollout_devices"] == [[0]]


def test_one_device_meshes_and_bad_device_counts():
    mesh = data_mesh()
    assert mesh.size == 1 and mesh.axis_names == ("batch",)
    check_batch(3, mesh)
    with pytest.raises(ValueError, match="between 1 and the 1 visible"):
        data_mesh(2)
    with pytest.raises(ValueError, match="train.batch must be >= 1"):
        get_config("quick", batch=0)
