"""Training (Sec. 3.3 of the paper): a jitted step whose data never leaves the device, stage 1
with ground-truth height histories, stage 2 on rollouts that re-encode their own predictions.

python -m autoavatar_jax.train --cache CACHE --out RUN [--preset smoke|quick|paper]
    [--method ours|pose|pose_dpose|pose_tcn] [--set SECTION.FIELD=VALUE ...]
    [--resume [--extend]] [--tensorboard] [--devices D]
    [--distributed [--coordinator HOST:PORT --num-processes N --process-id I]]

Any configuration field is set with --set (train.stage1_steps=2000, model.uv_resolution=128,
train.loss_weights.surface=50, train.differentiable_rollout=true); --help lists them all.

The run directory's layout is `runs`': the whole configuration, metrics.jsonl (and TensorBoard
events when tensorboardX is installed), and orbax checkpoints written atomically every
train.checkpoint_every steps and at the end. One process at a time owns a run directory.
--resume continues from the newest checkpoint that restores (skipping a damaged one) with its
step, optimiser state and random stream, under the configuration the run started with;
--resume --extend with larger train.stage1_steps / train.stage2_steps trains a run for longer.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from autoavatar_jax import files
from autoavatar_jax.configs import ExperimentConfig, TrainConfig, add_config_arguments, config_from_arguments
from autoavatar_jax.cpu import compile_for_short_runs
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.data.pipeline import (
    DeviceCache,
    PointCounts,
    load_device_cache,
    sample_frame,
    sample_window,
    with_rollout,
)
from autoavatar_jax.host import keep_freed_host_memory
from autoavatar_jax.model.autoavatar import METHODS, BodyContext, ModelConfig
from autoavatar_jax.model.avatar import Avatar, rollout
from autoavatar_jax.model.latent import EMBEDDING_REGULARISATION
from autoavatar_jax.model.losses import LossWeights, igr_loss
from autoavatar_jax.runs import MetricsLog, RunDir, TrainState, fresh_at_stage_2, init_state, make_optimizer, run_record
from autoavatar_jax.sharding import BATCH_AXIS, check_batch, data_mesh, is_main_process, replicate


def _frame_loss(avatar: Avatar, window, weights: LossWeights, frame, r):
    """The IGR loss (loss, terms) of a predicted frame against rollout step r's points."""
    return igr_loss(functools.partial(avatar.sdf_and_gradient, frame), window.surface_points[r],
                    window.surface_normals[r], window.perturbed_points[r], window.uniform_points[r], weights)


def rollout_histories(avatar: Avatar, window, steps: int, warm_bracket: float = 0.0):
    """The height histories (R,T,N) that the R = steps rollout steps of a window read: the
    window's ground truth for step 0, then the rollout's own re-encoded predictions replacing
    the oldest heights, each re-encoding bracketed near the step before's heights first with
    warm_bracket > 0 (metres, `TrainConfig.warm_bracket`). Not differentiated (the paper's
    detached rollout)."""
    config = avatar.config
    history = window.heights[-config.history :]
    if not config.uses_heights or steps == 1:
        return jnp.broadcast_to(history, (steps,) + history.shape)
    # Detached at its inputs, not its output: a scan that reads differentiated parameters is
    # linearised while tracing even when its tangent is then dropped (docs/experiments.md, section 6).
    detached = dataclasses.replace(avatar, params=jax.lax.stop_gradient(avatar.params))
    predicted = rollout(detached, window.poses[: config.pose_frames + steps - 2], history, keep_frames=False,
                        warm_bracket=warm_bracket).heights
    heights = jnp.concatenate([history, predicted], axis=0)
    return jnp.stack([heights[r : r + config.history] for r in range(steps)])


def window_loss(params, context: BodyContext, window, model: ModelConfig, train: TrainConfig, steps: int):
    """Mean IGR loss over `steps` autoregressive steps of one window; (loss, terms).

    Step r predicts frame T+r from its height history and the poses
    window.poses[r : r + pose_frames]. Detached (the paper's default), the histories come from
    a forward-only rollout (`rollout_histories`) and the R losses are then independent, so they
    are differentiated side by side under vmap: on XLA:CPU the gradient of a scan whose body
    is an IGR loss (itself a gradient) costs two to three times as much
    (benchmarks/train_step.py). With train.differentiable_rollout the loss is observed inside
    the rollout, back-propagating through each re-encoding's root find (implicit function
    theorem), each step rematerialised so memory stays one step's.
    """
    avatar = Avatar(params, context, model)
    loss_of = functools.partial(_frame_loss, avatar, window, train.loss_weights)
    if train.differentiable_rollout:
        history = window.heights[-model.history :]
        losses, terms = rollout(avatar, window.poses, history, observe=loss_of, keep_frames=False,
                                checkpoint=True, warm_bracket=train.warm_bracket).observed
        return losses.mean(), jax.tree_util.tree_map(jnp.mean, terms)

    def step_loss(heights, r):
        poses = jax.lax.dynamic_slice_in_dim(window.poses, r, model.pose_frames)
        return loss_of(avatar.frame(heights, poses), r)

    histories = rollout_histories(avatar, window, steps, train.warm_bracket)
    if steps == 1:
        return step_loss(histories[0], 0)
    losses, terms = jax.vmap(step_loss)(histories, jnp.arange(steps))
    return losses.mean(), jax.tree_util.tree_map(jnp.mean, terms)


def latent_window_loss(params, context: BodyContext, window, model: ModelConfig, train: TrainConfig, stage: int):
    """The latent methods' loss of one window; (loss, terms). Stage 1 auto-decodes (Sec. 4 of
    the paper, after DeepSDF): the IGR loss of the frame decoded from its own embedding, plus
    EMBEDDING_REGULARISATION |l|^2. Stage 2 trains the predictor alone: the squared error of
    the embedding it predicts from the window's T embeddings and poses against the next one's
    (the embeddings, UNet and decoder held)."""
    avatar = Avatar(params, context, model)
    table = params["embeddings"]
    if stage == 1:
        embedding = table[window.start]
        poses = jnp.broadcast_to(window.poses[-1], (model.pose_frames, window.poses.shape[-1]))
        loss, terms = _frame_loss(avatar, window, train.loss_weights, avatar.embedding_frame(embedding, poses), 0)
        regularisation = EMBEDDING_REGULARISATION * jnp.sum(embedding**2)
        return loss + regularisation, {**terms, "embedding_regularisation": regularisation}
    embeddings = jax.lax.stop_gradient(jax.lax.dynamic_slice_in_dim(table, window.start, model.history + 1))
    predicted = avatar.predict(embeddings[:-1], window.poses)
    error = jnp.mean((predicted - embeddings[-1]) ** 2)
    return error, {"embedding_mse": error}


def _bookkeeping_free(config: ExperimentConfig):
    """What the update computes: the model and the training fields that enter it. Runs that
    differ only in their length after the stage switch, logging, checkpointing, seed, data or
    evaluation settings share one compilation."""
    train = dataclasses.replace(config.train, stage2_steps=0, checkpoint_every=1, log_every=1, seed=0)
    return config.model, train


def _update(state: TrainState, cache: DeviceCache, context: BodyContext, model: ModelConfig, train: TrainConfig,
            stage: int, batch_sharding: NamedSharding | None = None):
    steps = 1 if stage == 1 else train.rollout
    counts = PointCounts(*(train.stage1_points if stage == 1 else train.stage2_points),
                         sigma=train.perturbation_sigma, margin=train.box_margin)
    optimizer = make_optimizer(train, stage)
    key, sample_key = jax.random.split(jax.random.wrap_key_data(state.key))
    # One window draws from the step's key itself, as the paper's single-window step always has.
    window_keys = sample_key[None] if train.batch == 1 else jax.random.split(sample_key, train.batch)
    if batch_sharding is not None:
        # Each device draws and differentiates its own windows; the mean over the batch, and so
        # the gradient, is then reduced across devices by XLA.
        window_keys = jax.lax.with_sharding_constraint(window_keys, batch_sharding)
    sample = sample_frame if model.uses_latents and stage == 1 else sample_window
    windows = jax.vmap(sample, in_axes=(0, None, None))(window_keys, cache, counts)
    loss_of, last = (latent_window_loss, stage) if model.uses_latents else (window_loss, steps)

    def batch_loss(params):
        losses, terms = jax.vmap(loss_of, in_axes=(None, None, 0, None, None, None))(
            params, context, windows, model, train, last)
        return losses.mean(), jax.tree_util.tree_map(jnp.mean, terms)

    (loss, terms), grads = jax.value_and_grad(batch_loss, has_aux=True)(state.params)
    finite = jnp.isfinite(loss) & jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree_util.tree_leaves(grads)])
    )
    previous = state.opt_state
    if stage == 2:
        previous = fresh_at_stage_2(optimizer, previous, state.params, state.step, train)
    updates, opt_state = optimizer.update(grads, previous, state.params)
    params = optax.apply_updates(state.params, updates)
    # A non-finite step leaves parameters and optimiser state as they were.
    keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, old)  # noqa: E731
    new_state = TrainState(
        params=keep(params, state.params),
        opt_state=keep(opt_state, previous),
        step=state.step + 1,
        key=jax.random.key_data(key),
        nonfinite=state.nonfinite + (~finite).astype(jnp.int32),
    )
    return new_state, {"loss": loss, **terms, "finite": finite}


# The configurations and the batch sharding are static: jit compiles once per (model, training
# fields, stage, device mesh).
_jitted_update = jax.jit(_update, static_argnums=(3, 4, 5, 6), donate_argnums=0)


def train_step(config: ExperimentConfig, stage: int, mesh: Mesh | None = None):
    """The jitted update of stage 1 (rollout 1) or 2 (train.rollout):
    (state, cache, context) -> (state, metrics). Draws its train.batch windows on the device;
    with a `data_mesh` of several devices, each draws and differentiates its share of them
    (the inputs replicated over the mesh: `replicate`)."""
    model, train = _bookkeeping_free(config)
    batch_sharding = None
    if mesh is not None and mesh.size > 1:
        check_batch(train.batch, mesh)
        batch_sharding = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    return lambda state, cache, context: _jitted_update(state, cache, context, model, train, stage, batch_sharding)


@dataclasses.dataclass
class TrainingData:
    """The device-side inputs of a run: the cache, the body context and a DeviceCache per
    stage (one set of arrays: stage 2 re-derives the window starts)."""

    cache: Cache
    context: BodyContext
    stages: dict


def load_training_data(cache, config: ExperimentConfig) -> TrainingData:
    """The cache's training split on the device and the subject's body context; cache a
    `Cache` or its directory."""
    cache = cache if isinstance(cache, Cache) else Cache(cache)
    context = cache.context(config.model)
    stage1 = load_device_cache(cache, "train", history=config.model.pose_frames - 1, rollout=1)
    return TrainingData(cache, context, {1: stage1, 2: with_rollout(stage1, stage2_rollout(config))})


def stage2_rollout(config: ExperimentConfig) -> int:
    """Stage 2's rollout length: train.rollout, or 1 for the latent methods, whose stage 2
    trains the predictor one step at a time."""
    return 1 if config.model.uses_latents else config.train.rollout


def train(cache, run_dir, config: ExperimentConfig, resume: bool = False, show_progress: bool = True,
          data: TrainingData | None = None, max_steps: int | None = None,
          tensorboard: bool | None = None, devices: int | None = None, extend: bool = False) -> TrainState:
    """Trains (or resumes) a run of config on a cache (a `Cache` or its directory); returns the
    final state. The process owns run_dir throughout (`files.owned_directory`; another one is
    refused). A resumed run keeps its configuration; extend lets its step counts grow
    (`RunDir.start`). `max_steps` stops this call after that many steps (checkpointing where
    it stops), for time-sliced training; tensorboard as for `runs.MetricsLog`. The batch is
    split over the first `devices` devices (default: every visible one, `sharding.data_mesh`);
    a batch they do not divide is refused before anything runs."""
    if extend and not resume:
        raise ValueError("extend continues an existing run: pass it with resume")
    mesh = data_mesh(devices)
    check_batch(config.train.batch, mesh)
    data = load_training_data(cache, config) if data is None else data
    if (data.stages[1].history, data.stages[2].rollout) != (config.model.pose_frames - 1, stage2_rollout(config)):
        raise ValueError(f"the training data holds windows of {data.stages[1].history} poses before and "
                         f"{data.stages[2].rollout} rollout steps, the configuration reads "
                         f"{config.model.pose_frames - 1} and {stage2_rollout(config)}: "
                         "use load_training_data(cache, config)")
    run = RunDir(run_dir)
    # Processes of one distributed run share the directory; the first one owns it.
    owner = files.owned_directory(run.path) if is_main_process() else contextlib.nullcontext()
    with owner:
        return _train_run(run, config, data, resume, extend, mesh, max_steps, show_progress, tensorboard)


def _train_run(run: RunDir, config: ExperimentConfig, data: TrainingData, resume: bool, extend: bool, mesh: Mesh,
               max_steps: int | None, show_progress: bool, tensorboard: bool | None) -> TrainState:
    run.start(run_record(config, data.cache), resume, extend)
    train_config = config.train
    frames = data.stages[1].poses.shape[0]
    with run.checkpoints() as checkpoints:
        if resume and checkpoints.latest_step() is not None:
            # Restored into shapes only: no initialisation is compiled or run.
            state = checkpoints.restore(jax.eval_shape(lambda: init_state(config, data.context, frames)),
                                        drop_damaged=is_main_process())
        else:
            state = init_state(config, data.context, frames)
        run.rewind_metrics(int(state.step))
        steps = {stage: train_step(config, stage, mesh) for stage in (1, 2)}
        # Committing every input up front: jit keys its executables on whether arguments are
        # committed, and step outputs are, so uncommitted first inputs would cost a second
        # compilation of each stage.
        state, context, stages = replicate((state, data.context, data.stages), mesh)

        start, total = int(state.step), train_config.total_steps
        stop = total if max_steps is None else min(total, start + max_steps)
        started = last_time = time.perf_counter()
        last_step = start
        with MetricsLog(run, tensorboard, resumed_at=start if start else None) as log, \
                tqdm(total=total, initial=start, desc=f"train {config.model.method}", unit="step",
                     disable=not show_progress or not is_main_process()) as bar:
            for step in range(start, stop):
                stage = 1 if step < train_config.stage1_steps else 2
                state, metrics = steps[stage](state, stages[stage], context)
                done = step + 1
                if done % train_config.log_every == 0 or done == total:
                    values = {k: float(v) for k, v in jax.device_get(metrics).items()}
                    now = time.perf_counter()
                    log.write({"step": done, "stage": stage, **values, "nonfinite_total": int(state.nonfinite),
                               "seconds": round(now - started, 3),
                               "steps_per_second": round((done - last_step) / max(now - last_time, 1e-9), 3)})
                    last_time, last_step = now, done
                    bar.set_postfix(loss=f"{values['loss']:.4f}", stage=stage)
                if done % train_config.checkpoint_every == 0 or done == total:
                    checkpoints.save(state)
                bar.update(1)
        if checkpoints.latest_step() != int(state.step):
            checkpoints.save(state)
    return state


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m autoavatar_jax.train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, required=True, help="a prepared cache (autoavatar_jax.data.prepare)")
    parser.add_argument("--out", type=Path, required=True, help="run directory")
    parser.add_argument("--method", default=None, help=f"{' | '.join(METHODS)} (model.method; default ours)")
    parser.add_argument("--devices", type=int, default=None, help="devices to train on (default: every visible one)")
    parser.add_argument("--distributed", action="store_true",
                        help="call jax.distributed.initialize() first: one process per host, every host's devices")
    parser.add_argument("--coordinator", default=None,
                        help="with --distributed: host:port of process 0 (auto-detected on SLURM and Open MPI)")
    parser.add_argument("--num-processes", type=int, default=None, help="with --distributed: processes in all")
    parser.add_argument("--process-id", type=int, default=None, help="with --distributed: this process's index")
    parser.add_argument("--tensorboard", action="store_true", default=None,
                        help="write TensorBoard events (default: when tensorboardX is installed)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--extend", action="store_true",
                        help="with --resume: train the run for more steps (a larger train.stage1_steps or "
                             "train.stage2_steps)")
    parser.add_argument("--quiet", action="store_true")
    add_config_arguments(parser)
    args = parser.parse_args(argv)
    keep_freed_host_memory()
    if args.preset == "smoke":
        compile_for_short_runs()  # before jax's backend starts (autoavatar_jax.cpu)
    if args.distributed:
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    try:
        config = config_from_arguments(args, model=dict(method=args.method))
        state = train(args.cache, args.out, config, resume=args.resume, show_progress=not args.quiet,
                      tensorboard=args.tensorboard, devices=args.devices, extend=args.extend)
    except (ValueError, OSError) as error:
        print(f"error: {files.describe_error(error)}", file=sys.stderr)
        return 2
    print(f"trained {config.model.method} to step {int(state.step)} ({int(state.nonfinite)} non-finite steps skipped)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
