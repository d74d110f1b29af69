"""Training: a jitted step whose data never leaves the device, stage 1 with ground-truth
height histories, stage 2 with a `lax.scan` rollout that re-encodes its own predictions.

python -m autoavatar_jax.train --cache CACHE --out RUN --preset quick|paper
    --method ours|pose|pose_dpose|pose_tcn [--stage1-steps N] [--stage2-steps M] [--resume]
    [--differentiable-rollout]

RUN/config.json records the configuration, RUN/metrics.jsonl one JSON object per logged step,
RUN/checkpoints/ the orbax checkpoints (written atomically, every --checkpoint-every steps and
at the end). --resume continues from the last checkpoint with its step, optimiser state and
random stream.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import optax
import orbax.checkpoint as ocp
from tqdm import tqdm

from autoavatar_jax.body.uv import load_uv_layout
from autoavatar_jax.data import formats
from autoavatar_jax.data.pipeline import (
    DeviceCache,
    PointCounts,
    load_device_cache,
    sample_window,
    with_rollout,
)
from autoavatar_jax.data.prepare import load_manifest, load_subject_body
from autoavatar_jax.model.autoavatar import (
    METHODS,
    AutoAvatar,
    BodyContext,
    ModelConfig,
    build_context,
    decoder_of,
    encode_heights,
    frame_sdf,
)
from autoavatar_jax.model.losses import LossWeights, igr_loss


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a run. Point counts are (surface, perturbed, uniform)."""

    preset: str = "quick"
    method: str = "ours"
    uv_resolution: int = 64
    history: int = 3
    stage1_steps: int = 300
    stage2_steps: int = 60
    learning_rate: float = 1e-4
    finetune_learning_rate: float = 1e-5
    rollout: int = 2
    stage1_points: tuple = (2048, 2048, 512)
    stage2_points: tuple = (512, 512, 256)
    differentiable_rollout: bool = False
    checkpoint_every: int = 100
    log_every: int = 10
    seed: int = 0
    body_prior: bool = False
    neighbours: int = 20
    decoder_hidden: int = 128
    loss_weights: LossWeights = LossWeights()

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; valid methods: {', '.join(METHODS)}")
        self.model_config()

    def model_config(self) -> ModelConfig:
        return ModelConfig(method=self.method, uv_resolution=self.uv_resolution, history=self.history,
                           body_prior=self.body_prior, neighbours=self.neighbours,
                           decoder_hidden=self.decoder_hidden)

    @property
    def total_steps(self) -> int:
        return self.stage1_steps + self.stage2_steps

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


PRESETS = {
    # Sized for a 2-core CPU: minutes per method.
    "quick": TrainConfig(
        preset="quick", body_prior=True, neighbours=8, decoder_hidden=64,
        stage1_points=(1024, 1024, 256), stage2_points=(512, 512, 256), stage2_steps=30,
    ),
    # The paper's numbers (Sec. 3.4 and REFERENCE): a GPU job.
    "paper": TrainConfig(
        preset="paper", uv_resolution=256, stage1_steps=90000, stage2_steps=7500,
        stage1_points=(10000, 10000, 2000), stage2_points=(1000, 1000, 500),
        checkpoint_every=2500, log_every=50,
    ),
}


def preset_config(preset: str, **overrides) -> TrainConfig:
    """The named preset with field overrides (None values are ignored)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(PRESETS[preset], **overrides)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TrainState:
    """params and opt_state pytrees; step, nonfinite (skipped updates) int32 scalars; key the
    raw uint32 (2,) data of the random stream (raw so checkpoints hold plain arrays)."""

    params: dict
    opt_state: optax.OptState
    step: jax.Array
    key: jax.Array
    nonfinite: jax.Array


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Adam at the stage 1 rate, dropping to the stage 2 rate when fine-tuning starts."""
    schedule = optax.piecewise_constant_schedule(
        config.learning_rate, {config.stage1_steps: config.finetune_learning_rate / config.learning_rate}
    )
    return optax.adam(schedule)


@functools.lru_cache(maxsize=16)
def _jitted_init(model_config: ModelConfig):
    return jax.jit(AutoAvatar(model_config).init)


def init_state(config: TrainConfig, context: BodyContext) -> TrainState:
    """Fresh parameters and optimiser state for the config's model."""
    model_config = config.model_config()
    key = jax.random.key(config.seed)
    init_key, stream = jax.random.split(key)
    heights = jnp.zeros((model_config.history, context.body.num_vertices))
    poses = jnp.zeros((model_config.pose_frames, 75))
    queries = jnp.zeros((8, 3))
    params = _jitted_init(model_config)(init_key, context, heights, poses, queries)
    return TrainState(
        params=params,
        opt_state=make_optimizer(config).init(params),
        step=jnp.zeros((), jnp.int32),
        key=jax.random.key_data(stream),
        nonfinite=jnp.zeros((), jnp.int32),
    )


def _frame(net, params, context, model_config, heights, poses):
    """Features and SDF of the frame predicted from heights (T,N) and poses (pose_frames,75)."""
    features = net.apply(params, context, heights, poses, method=AutoAvatar.encode)
    return frame_sdf(decoder_of(net, params), context, features, poses[-1], model_config)


def _window_frame(net, params, context, window, model_config, heights, r, weights: LossWeights):
    """Rollout step r of a window: the predicted frame's SDF and its IGR loss (loss, terms)."""
    poses = jax.lax.dynamic_slice_in_dim(window.poses, r, model_config.pose_frames)
    sdf = _frame(net, params, context, model_config, heights, poses)
    loss, terms = igr_loss(
        sdf, window.surface_points[r], window.surface_normals[r],
        window.perturbed_points[r], window.uniform_points[r], weights,
    )
    return sdf, poses, loss, terms


def rollout_histories(params, context: BodyContext, window, config: TrainConfig, rollout: int):
    """The height histories (R,T,N) that the R rollout steps of a window read: the window's
    ground truth for step 0, then each step's own prediction re-encoded by `encode_heights`,
    replacing the oldest heights. A `lax.scan` over the first R-1 steps; not differentiated."""
    model_config = config.model_config()
    net = AutoAvatar(model_config)
    weights = config.loss_weights
    history = window.heights[-model_config.history :]
    if not model_config.uses_heights or rollout == 1:
        return jnp.broadcast_to(history, (rollout,) + history.shape)

    def step(heights, r):
        sdf, poses, _, _ = _window_frame(net, params, context, window, model_config, heights, r, weights)
        predicted = encode_heights(context, sdf, poses[-1], model_config)
        return jnp.concatenate([heights[1:], predicted[None]], axis=0), heights

    last, earlier = jax.lax.scan(step, history, jnp.arange(rollout - 1))
    return jax.lax.stop_gradient(jnp.concatenate([earlier, last[None]], axis=0))


def rollout_loss(params, context: BodyContext, window, config: TrainConfig, rollout: int):
    """Mean IGR loss over `rollout` autoregressive steps of one window; (loss, terms).

    Step r predicts frame T+r from its height history and the poses
    window.poses[r : r + pose_frames]. Detached (the paper's default), the histories come from
    a forward-only scan (`rollout_histories`) and the R losses are then independent, so they
    are differentiated side by side under vmap: on XLA:CPU the gradient of a scan whose body
    is an IGR loss (itself a gradient) costs two to three times as much
    (benchmarks/train_step.py). With config.differentiable_rollout the loss is a `lax.scan`
    whose carry is the history, back-propagating through each re-encoding's root find
    (implicit function theorem), each step rematerialised so memory stays one step's.
    """
    model_config = config.model_config()
    net = AutoAvatar(model_config)
    weights = config.loss_weights

    def frame_loss(heights, r):
        _, _, loss, terms = _window_frame(net, params, context, window, model_config, heights, r, weights)
        return loss, terms

    if not config.differentiable_rollout:
        histories = rollout_histories(params, context, window, config, rollout)
        if rollout == 1:
            return frame_loss(histories[0], 0)
        losses, terms = jax.vmap(frame_loss)(histories, jnp.arange(rollout))
        return losses.mean(), jax.tree_util.tree_map(jnp.mean, terms)

    def step(heights, r):
        sdf, poses, loss, terms = _window_frame(net, params, context, window, model_config, heights, r, weights)
        if model_config.uses_heights:
            predicted = encode_heights(context, sdf, poses[-1], model_config)
            heights = jnp.concatenate([heights[1:], predicted[None]], axis=0)
        return heights, (loss, terms)

    history = window.heights[-model_config.history :]
    _, (losses, terms) = jax.lax.scan(jax.checkpoint(step), history, jnp.arange(rollout))
    return losses.mean(), jax.tree_util.tree_map(jnp.mean, terms)


def make_train_step(config: TrainConfig, stage: int):
    """The jitted update for stage 1 (rollout 1) or 2 (config.rollout):
    (state, cache, context) -> (state, metrics). Draws its window on the device. Memoised on
    what the update computes, so runs that differ only in their length after the stage
    switch, logging, checkpointing, seed or preset name share one compilation."""
    bookkeeping = dict(preset="", stage2_steps=0, checkpoint_every=1, log_every=1, seed=0)
    return _train_step(dataclasses.replace(config, **bookkeeping), stage)


@functools.lru_cache(maxsize=16)
def _train_step(config: TrainConfig, stage: int):
    rollout = 1 if stage == 1 else config.rollout
    counts = PointCounts(*(config.stage1_points if stage == 1 else config.stage2_points))
    optimizer = make_optimizer(config)

    def train_step(state: TrainState, cache: DeviceCache, context: BodyContext):
        key, sample_key = jax.random.split(jax.random.wrap_key_data(state.key))
        window = sample_window(sample_key, cache, counts)
        (loss, terms), grads = jax.value_and_grad(rollout_loss, has_aux=True)(
            state.params, context, window, config, rollout
        )
        finite = jnp.isfinite(loss) & jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree_util.tree_leaves(grads)])
        )
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        # A non-finite step leaves parameters and optimiser state as they were.
        keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, old)  # noqa: E731
        new_state = TrainState(
            params=keep(params, state.params),
            opt_state=keep(opt_state, state.opt_state),
            step=state.step + 1,
            key=jax.random.key_data(key),
            nonfinite=state.nonfinite + (~finite).astype(jnp.int32),
        )
        return new_state, {"loss": loss, **terms, "finite": finite}

    return jax.jit(train_step, donate_argnums=0)


@dataclasses.dataclass
class TrainingData:
    """The device-side inputs of a run: the body context and a cache per stage."""

    context: BodyContext
    caches: dict
    body_sha256: str


def load_context(cache_dir, config: TrainConfig) -> tuple[BodyContext, str]:
    """The BodyContext of a cache's subject and its body model's sha256, refusing a cache
    prepared for another body model."""
    manifest = load_manifest(cache_dir)
    body = load_subject_body(manifest["data_root"], manifest["subject"])
    recorded = manifest["body_model"]["sha256"]
    if body.sha256 != recorded:
        raise ValueError(
            f"{cache_dir} was prepared for another body model (sha256 {recorded[:12]}...) than "
            f"{body.path} (sha256 {body.sha256[:12]}...); prepare the cache again"
        )
    uv_path = formats.body_model_paths(manifest["data_root"], body.gender).uv_template
    layout = load_uv_layout(uv_path, body.model.num_vertices)
    return build_context(body.model, layout, config.model_config()), body.sha256


def load_training_data(cache_dir, config: TrainConfig) -> TrainingData:
    """Loads the cache's training split onto the device and the subject's body context."""
    context, body_sha256 = load_context(cache_dir, config)
    stage1 = load_device_cache(cache_dir, "train", history=config.model_config().pose_frames - 1, rollout=1)
    return TrainingData(context, {1: stage1, 2: with_rollout(stage1, config.rollout)}, body_sha256)


def _state_to_tree(state: TrainState) -> dict:
    leaves = jax.tree_util.tree_leaves(state)
    return {f"{i:05d}": leaf for i, leaf in enumerate(leaves)}


def _tree_to_state(tree: dict, like: TrainState) -> TrainState:
    treedef = jax.tree_util.tree_structure(like)
    return jax.tree_util.tree_unflatten(treedef, [tree[k] for k in sorted(tree)])


class Checkpoints:
    """Orbax checkpoints of TrainState under RUN/checkpoints (atomic: orbax finalises a step
    by renaming its temporary directory)."""

    def __init__(self, run_dir: Path, keep: int = 2):
        self.manager = ocp.CheckpointManager(
            (run_dir / "checkpoints").absolute(), options=ocp.CheckpointManagerOptions(max_to_keep=keep)
        )

    def latest_step(self):
        return self.manager.latest_step()

    def save(self, state: TrainState) -> None:
        if not all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(state.params)):
            raise FloatingPointError("refusing to checkpoint non-finite parameters")
        self.manager.save(int(state.step), args=ocp.args.StandardSave(_state_to_tree(state)))
        self.manager.wait_until_finished()

    def restore(self, like: TrainState) -> TrainState:
        step = self.manager.latest_step()
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, _state_to_tree(like))
        return _tree_to_state(self.manager.restore(step, args=ocp.args.StandardRestore(abstract)), like)

    def close(self) -> None:
        self.manager.close()


def _write_atomic(path: Path, text: str) -> None:
    with formats.atomic_path(path) as temporary, open(temporary, "w") as f:
        f.write(text)


def _run_record(config: TrainConfig, cache_dir, body_sha256: str) -> dict:
    return {"train": config.to_json(), "model": dataclasses.asdict(config.model_config()),
            "cache": str(Path(cache_dir).absolute()), "body_sha256": body_sha256}


def _check_run_dir(run_dir: Path, record: dict, resume: bool) -> None:
    config_path = run_dir / "config.json"
    if not config_path.exists():
        if (run_dir / "checkpoints").exists():
            raise ValueError(f"{run_dir} holds checkpoints but no config.json; use another --out")
        return
    recorded = json.loads(config_path.read_text())
    differences = [
        f"{section}.{key}: run has {recorded.get(section, {}).get(key)!r}, this call {value!r}"
        for section in ("train", "model") for key, value in record[section].items()
        if recorded.get(section, {}).get(key) != value and key not in ("stage1_steps", "stage2_steps")
    ]
    if recorded.get("body_sha256") != record["body_sha256"]:
        differences.append("body model: the run was trained on another body model")
    if differences:
        raise ValueError(f"{run_dir} belongs to another configuration: " + "; ".join(differences))
    if not resume:
        raise ValueError(f"{run_dir} already holds a run; pass --resume to continue it or use another --out")


def _rewind_metrics(path: Path, step: int) -> None:
    """Drops logged steps after `step`: they are recomputed on resume, never repeated."""
    if not path.exists():
        return
    kept = [line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= step]
    _write_atomic(path, "".join(line + "\n" for line in kept))


def train(cache_dir, run_dir, config: TrainConfig, resume: bool = False, show_progress: bool = True,
          data: TrainingData | None = None, max_steps: int | None = None) -> TrainState:
    """Trains (or resumes) a run; returns the final state. Writes RUN/config.json,
    RUN/metrics.jsonl and RUN/checkpoints/. `max_steps` stops this call after that many steps
    (checkpointing where it stops), for time-sliced training."""
    run_dir = Path(run_dir)
    data = load_training_data(cache_dir, config) if data is None else data
    record = _run_record(config, cache_dir, data.body_sha256)
    _check_run_dir(run_dir, record, resume)
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_atomic(run_dir / "config.json", json.dumps(record, indent=2))

    checkpoints = Checkpoints(run_dir)
    metrics_path = run_dir / "metrics.jsonl"
    if resume and checkpoints.latest_step() is not None:
        # Restored into shapes only: no initialisation is compiled or run.
        state = checkpoints.restore(jax.eval_shape(lambda: init_state(config, data.context)))
    else:
        state = init_state(config, data.context)
    _rewind_metrics(metrics_path, int(state.step))
    steps = {stage: make_train_step(config, stage) for stage in (1, 2)}
    # Committing every input to one device up front: jit keys its executables on whether
    # arguments are committed, and step outputs are, so uncommitted first inputs would cost a
    # second compilation of each stage.
    device = jax.devices()[0]
    state, context, caches = jax.device_put((state, data.context, data.caches), device)

    start = int(state.step)
    stop = config.total_steps if max_steps is None else min(config.total_steps, start + max_steps)
    started = time.perf_counter()
    with tqdm(total=config.total_steps, initial=start, desc=f"train {config.method}", unit="step",
              disable=not show_progress) as bar, metrics_path.open("a") as log:
        for step in range(start, stop):
            stage = 1 if step < config.stage1_steps else 2
            state, metrics = steps[stage](state, caches[stage], context)
            done = step + 1
            if done % config.log_every == 0 or done == config.total_steps:
                values = {k: float(v) for k, v in jax.device_get(metrics).items()}
                entry = {"step": done, "stage": stage, **values, "nonfinite_total": int(state.nonfinite),
                         "seconds": round(time.perf_counter() - started, 3)}
                log.write(json.dumps(entry) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{values['loss']:.4f}", stage=stage)
            if done % config.checkpoint_every == 0 or done == config.total_steps:
                checkpoints.save(state)
            bar.update(1)
    if checkpoints.latest_step() != int(state.step):
        checkpoints.save(state)
    checkpoints.close()
    return state


def config_from_record(record: dict) -> TrainConfig:
    """The TrainConfig a RUN/config.json records (lists back to tuples)."""
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in record["train"].items() if k in fields}
    if "loss_weights" in values:
        values["loss_weights"] = LossWeights(**values["loss_weights"])
    return TrainConfig(**values)


def load_run(run_dir, cache_dir=None, finished: bool = True):
    """A trained run: (TrainConfig, params, BodyContext) from RUN/config.json and its last
    checkpoint. cache_dir defaults to the cache it was trained on (it provides the body);
    finished refuses a run whose training stopped early."""
    run_dir = Path(run_dir)
    path = run_dir / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {run_dir} is not a training run (python -m autoavatar_jax.train)")
    record = json.loads(path.read_text())
    config = config_from_record(record)
    context, body_sha256 = load_context(record["cache"] if cache_dir is None else cache_dir, config)
    if body_sha256 != record["body_sha256"]:
        raise ValueError(f"{run_dir} was trained on another body model than the cache's")
    checkpoints = Checkpoints(run_dir)
    step = checkpoints.latest_step()
    if step is None or (finished and step != config.total_steps):
        checkpoints.close()
        raise ValueError(f"{run_dir} holds no finished training: its last checkpoint is at step {step} of "
                         f"{config.total_steps}; continue it with --resume")
    # Only shapes are needed to restore into: no initialisation is compiled.
    state = checkpoints.restore(jax.eval_shape(lambda: init_state(config, context)))
    checkpoints.close()
    return config, state.params, context


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m autoavatar_jax.train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, required=True, help="a prepared cache (autoavatar_jax.data.prepare)")
    parser.add_argument("--out", type=Path, required=True, help="run directory")
    parser.add_argument("--preset", default="quick", help="quick | paper")
    parser.add_argument("--method", default="ours", help=" | ".join(METHODS))
    parser.add_argument("--stage1-steps", type=int, default=None)
    parser.add_argument("--stage2-steps", type=int, default=None)
    parser.add_argument("--uv-resolution", type=int, default=None)
    parser.add_argument("--learning-rate", type=float, default=None, help="stage 1 Adam rate")
    parser.add_argument("--finetune-learning-rate", type=float, default=None, help="stage 2 Adam rate")
    parser.add_argument("--surface-weight", type=float, default=None, help="weight of the mean |f| loss term")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--differentiable-rollout", action="store_true",
                        help="back-propagate through the height encoding of the rollout")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    try:
        config = preset_config(
            args.preset, method=args.method, stage1_steps=args.stage1_steps, stage2_steps=args.stage2_steps,
            uv_resolution=args.uv_resolution, seed=args.seed, learning_rate=args.learning_rate,
            finetune_learning_rate=args.finetune_learning_rate,
            loss_weights=None if args.surface_weight is None else LossWeights(surface=args.surface_weight),
            differentiable_rollout=args.differentiable_rollout or None,
        )
        state = train(args.cache, args.out, config, resume=args.resume, show_progress=not args.quiet)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"trained {config.method} to step {int(state.step)} ({int(state.nonfinite)} non-finite steps skipped)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
