"""A training run on disk, and the state its checkpoints hold.

    RUN/config.json      {"config": the whole ExperimentConfig, "cache": the cache it trained
                         on, "body_sha256": that cache's body}
    RUN/metrics.jsonl    one JSON object per logged step
    RUN/events.*         TensorBoard event files of the same values (when enabled)
    RUN/checkpoints/     orbax checkpoints of the TrainState, leaves keyed by their names
    RUN/original.npz     an imported checkpoint's raster and observers (`model.original.with_assets`)

`RunDir` is the one reader and writer of that layout; `load_run` turns a finished run into an
`Avatar`. A run's configuration is fixed when it starts: resuming it with another is refused,
except `extend`, which lets a run go on for more steps.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from autoavatar_jax import files
from autoavatar_jax.configs import TRAINED_SECTIONS, ExperimentConfig, TrainConfig, config_from_json, stale
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.data.pipeline import split_frames
from autoavatar_jax.model import original
from autoavatar_jax.model.autoavatar import AutoAvatar, BodyContext, ModelConfig
from autoavatar_jax.model.avatar import Avatar
from autoavatar_jax.model.latent import EMBEDDING_INIT_STD
from autoavatar_jax.sharding import is_main_process

CONFIG = "config.json"
METRICS = "metrics.jsonl"
CHECKPOINTS = "checkpoints"
# Fields that `RunDir.start(..., extend=True)` may raise: a run can be trained for longer.
EXTENDABLE = ("stage1_steps", "stage2_steps")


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


def make_optimizer(config: TrainConfig, stage: int = 1) -> optax.GradientTransformation:
    """Adam at the stage's rate: learning_rate in stage 1, finetune_learning_rate in stage 2.
    Both stages' states have one structure; stage 2 starts from a fresh one (`fresh_at_stage_2`)."""
    return optax.adam(config.learning_rate if stage == 1 else config.finetune_learning_rate)


def fresh_at_stage_2(optimizer: optax.GradientTransformation, opt_state, params, step, config: TrainConfig):
    """opt_state, or a freshly initialised one at the first step of stage 2: the original
    implementation fine-tunes as a second run from the stage-1 weights, with new Adam moments."""
    fresh = optimizer.init(params)
    return jax.tree_util.tree_map(lambda new, old: jnp.where(step == config.stage1_steps, new, old), fresh, opt_state)


def _init_params(key, context: BodyContext, config: ModelConfig):
    heights = jnp.zeros(config.history_shape(context.body.num_vertices))
    poses = jnp.zeros((config.pose_frames, 75))
    return AutoAvatar(config).init(key, context, heights, poses)


# jit keys its executables on the static config: one compilation per model configuration.
init_params = jax.jit(_init_params, static_argnums=2)


@functools.partial(jax.jit, static_argnums=1)
def init_optimizer_state(params, config: TrainConfig):
    """The optimiser's initial state for a parameter pytree (zeros of each leaf's shape for
    Adam's moments). Jitted, once per training configuration: optax's init builds its zeros
    one dispatch per leaf."""
    return make_optimizer(config).init(params)


def init_state(config: ExperimentConfig, context: BodyContext, frames: int = 0) -> TrainState:
    """Fresh parameters (seeded by config.train.seed) and optimiser state; the latent methods
    also embed `frames` training frames (`pipeline.split_frames`), drawn N(0, 0.01^2) as
    DeepSDF's codes."""
    init_key, stream = jax.random.split(jax.random.key(config.train.seed))
    params = init_params(init_key, context, config.model)
    if config.model.uses_latents:
        if frames < 1:
            raise ValueError(f"{config.model.method} embeds each training frame: init_state needs their number")
        table_key = jax.random.fold_in(init_key, 1)
        shape = (frames, *config.model.embedding_shape)
        params = {**params, "embeddings": EMBEDDING_INIT_STD * jax.random.normal(table_key, shape)}
    return TrainState(
        params=params,
        opt_state=init_optimizer_state(params, config.train),
        step=jnp.zeros((), jnp.int32),
        key=jax.random.key_data(stream),
        nonfinite=jnp.zeros((), jnp.int32),
    )


def leaf_name(path) -> str:
    """A pytree path as a checkpoint key, e.g. 'params.params.unet.Conv_0.kernel'."""
    parts = []
    for entry in path:
        for attribute in ("key", "name", "idx"):
            if hasattr(entry, attribute):
                parts.append(str(getattr(entry, attribute)))
                break
    return ".".join(parts)


def named_leaves(tree) -> dict:
    return {leaf_name(path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


# Checkpoints written before the decoder had its own parameter layout name its leaves by flax's
# automatic names; they restore through this map (the pooling and output layers were (H,1) and
# (1,) then).
EARLIER_DECODER = ".decoder.Dense_"
EARLIER_DECODER_NAMES = {
    "first": "Dense_0.kernel", "first_bias": "Dense_0.bias", "first_scale": "WeightNorm_0.Dense_0/kernel/scale",
    "hidden": "Dense_1.kernel", "hidden_bias": "Dense_1.bias", "hidden_scale": "WeightNorm_1.Dense_1/kernel/scale",
    "pool": "Dense_2.kernel", "pool_bias": "Dense_2.bias",
    "head": "Dense_3.kernel", "head_bias": "Dense_3.bias", "head_scale": "WeightNorm_2.Dense_3/kernel/scale",
    "out": "Dense_4.kernel", "out_bias": "Dense_4.bias",
}
EARLIER_SHAPES = {"pool": lambda shape: (*shape, 1), "out": lambda shape: (*shape, 1),
                  "pool_bias": lambda shape: (1,), "out_bias": lambda shape: (1,)}


def _saved_as(saved_keys, expected: dict) -> dict:
    """{key of `expected`: (the key and shape it is saved under)}: the same, or for a checkpoint
    of the earlier decoder layout (`EARLIER_DECODER_NAMES`) the decoder's leaves renamed."""
    earlier = any(EARLIER_DECODER in key for key in saved_keys)
    names = {}
    for key, value in expected.items():
        prefix, _, leaf = key.rpartition(".decoder.")
        if earlier and prefix and leaf in EARLIER_DECODER_NAMES:
            names[key] = (f"{prefix}.decoder.{EARLIER_DECODER_NAMES[leaf]}",
                          EARLIER_SHAPES.get(leaf, tuple)(tuple(value.shape)))
        else:
            names[key] = (key, tuple(value.shape))
    return names


class ConfigurationMismatch(ValueError):
    """A checkpoint of another model than the configuration's."""


class Checkpoints:
    """Orbax checkpoints of a TrainState under RUN/checkpoints, leaves keyed by name (atomic:
    orbax finalises a step by renaming its temporary directory). A checkpoint whose keys or
    shapes differ from the state restored into is refused, naming the key; one written before
    the decoder had its own parameter layout restores with its decoder leaves renamed
    (`EARLIER_DECODER_NAMES`)."""

    def __init__(self, run_dir: Path, keep: int = 2):
        self.directory = (Path(run_dir) / CHECKPOINTS).absolute()
        self.manager = ocp.CheckpointManager(self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep),
                                             item_handlers=ocp.StandardCheckpointHandler())

    def __enter__(self) -> Checkpoints:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, state: TrainState) -> None:
        # On the host: orbax fetches the leaves anyway, and a device check compiled one
        # reduction per leaf shape.
        if not all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(state.params)):
            raise FloatingPointError("refusing to checkpoint non-finite parameters")
        self.manager.save(int(state.step), args=ocp.args.StandardSave(named_leaves(state)))
        self.manager.wait_until_finished()

    def _check(self, step: int, saved, expected: dict) -> None:
        """Refuses a step whose item metadata `saved` has other keys or shapes than `expected`."""
        where = f"{self.directory / str(step)}"
        missing, unexpected = sorted(set(expected) - set(saved)), sorted(set(saved) - set(expected))
        if missing or unexpected:
            raise ConfigurationMismatch(f"{where} does not match the configuration's model: "
                                        + "; ".join([f"key {k} missing" for k in missing[:3]]
                                                    + [f"unexpected key {k}" for k in unexpected[:3]]))
        for key, value in expected.items():
            if tuple(saved[key].shape) != tuple(value.shape):
                raise ConfigurationMismatch(f"{where}: key {key} has shape {tuple(saved[key].shape)}, the "
                                            f"configuration's model {tuple(value.shape)}")

    def restore(self, like: TrainState, drop_damaged: bool = False) -> TrainState:
        """The newest checkpoint that restores completely, into the structure (and shapes) of
        `like`. A damaged newer one (a file deleted or cut short) is skipped with a warning
        naming it and why, and deleted when drop_damaged (a resumed run saves over its steps);
        ValueError naming the folder when none restores, and at once for a checkpoint of
        another model."""
        expected = {k: ocp.utils.to_shape_dtype_struct(v) for k, v in named_leaves(like).items()}
        skipped = []
        for step in sorted(self.manager.all_steps(), reverse=True):
            try:
                # Read once: orbax opens every array to report its shape (a fifth of a restore).
                metadata = self.manager.item_metadata(step)
                names, wanted = _saved_as(metadata, expected), {}
                for key, leaf in expected.items():
                    name, shape = names[key]
                    wanted[name] = leaf if shape == tuple(leaf.shape) else jax.ShapeDtypeStruct(shape, leaf.dtype)
                self._check(step, metadata, wanted)
                restored = self.manager.restore(step, args=ocp.args.StandardRestore(wanted))
            except ConfigurationMismatch:
                raise
            except Exception as error:  # orbax and tensorstore raise many kinds for damaged files
                reason = str(error).strip().splitlines()[0][:200] if str(error).strip() else type(error).__name__
                skipped.append(step)
                warnings.warn(f"skipped checkpoint {self.directory / str(step)}: it does not restore ({reason})",
                              stacklevel=2)
                continue
            if drop_damaged:
                for damaged in skipped:
                    self.manager.delete(damaged)
            # `expected` is in the flattening order of `like`.
            return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like),
                                                [restored[names[k][0]].reshape(v.shape) for k, v in expected.items()])
        raise ValueError(f"no checkpoint in {self.directory} restores"
                         + (f" (steps {', '.join(map(str, skipped))} are damaged)" if skipped else "")
                         + "; delete the folder to train the run from the start")

    def close(self) -> None:
        self.manager.close()


def run_record(config: ExperimentConfig, cache: Cache) -> dict:
    """What RUN/config.json holds."""
    return {"config": config.to_json(), "cache": str(cache.path), "body_sha256": cache.body_sha256}


def _differences(recorded: dict, record: dict, extend: bool, latest_step: int | None) -> list[str]:
    """Why `record` may not continue the run recorded as `recorded` ([] when it may): the
    sections training reads (`configs.stale`; the evaluation settings may differ), the body,
    and step counts that only `extend` may raise."""
    old_config, new_config = recorded.get("config", {}), record["config"]
    differences = stale(old_config, new_config, TRAINED_SECTIONS, ignore=[f"train.{f}" for f in EXTENDABLE])
    if recorded.get("body_sha256") != record["body_sha256"]:
        differences.append("body model: the run was trained on another body model")
    old, new = old_config.get("train", {}), new_config["train"]
    for field in EXTENDABLE:
        if old.get(field) == new[field]:
            continue
        if not extend:
            differences.append(f"train.{field}: {old.get(field)!r} there, {new[field]!r} now (pass --extend to "
                               "train the run for more steps)")
        elif not isinstance(old.get(field), int) or new[field] < old[field]:
            differences.append(f"train.{field}: {old.get(field)!r} there, {new[field]!r} now (a run can be "
                               "extended, not shortened)")
    if (extend and new["stage1_steps"] != old.get("stage1_steps") and latest_step is not None
            and latest_step > old.get("stage1_steps", 0)):
        differences.append(f"train.stage1_steps: the run is in stage 2 (step {latest_step}), so stage 1 can no "
                           "longer be extended")
    return differences


class RunDir:
    """The directory of one training run (layout in the module docstring)."""

    def __init__(self, path):
        self.path = Path(path)

    @property
    def config_path(self) -> Path:
        return self.path / CONFIG

    @property
    def metrics_path(self) -> Path:
        return self.path / METRICS

    def exists(self) -> bool:
        return self.config_path.is_file()

    def record(self) -> dict:
        if not self.config_path.is_file():
            raise FileNotFoundError(f"{self.config_path} not found: {self.path} is not a training run "
                                    "(python -m autoavatar_jax.train)")
        return files.read_json(self.config_path)

    def config(self) -> ExperimentConfig:
        """The ExperimentConfig the run was trained with: what a run is, known before the slow
        load."""
        try:
            return config_from_json(self.record()["config"])
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{self.config_path}: not a configuration this version can read ({error})") from error

    def start(self, record: dict, resume: bool, extend: bool = False) -> None:
        """Makes the directory this run's: refuses another configuration's run (extend lets
        the step counts grow), and a run that exists unless resume; writes config.json. The
        caller holds the directory (`files.owned_directory`)."""
        if not self.exists():
            if (self.path / CHECKPOINTS).exists():
                raise ValueError(f"{self.path} holds checkpoints but no {CONFIG}; use another --out")
        else:
            if not resume:
                raise ValueError(f"{self.path} already holds a run; pass --resume to continue it or use another --out")
            differences = _differences(self.record(), record, extend, self.latest_step())
            if differences:
                raise ValueError(f"{self.path} holds a run of another configuration: " + "; ".join(differences))
        if is_main_process():
            files.write_json(self.config_path, record)

    def checkpoints(self) -> Checkpoints:
        return Checkpoints(self.path)

    def latest_step(self) -> int | None:
        with self.checkpoints() as checkpoints:
            return checkpoints.latest_step()

    def rewind_metrics(self, step: int) -> None:
        """Drops logged steps after `step`: they are recomputed on resume, never repeated (and
        a line torn by a kill, with a warning)."""
        if self.metrics_path.exists() and is_main_process():
            kept = [entry for entry in files.read_json_lines(self.metrics_path) if entry["step"] <= step]
            files.write_text(self.metrics_path, "".join(json.dumps(entry) + "\n" for entry in kept))

    def metrics(self) -> list[dict]:
        return files.read_json_lines(self.metrics_path)


def load_run(run_dir, cache=None, finished: bool = True) -> tuple[Avatar, ExperimentConfig]:
    """A trained run as (Avatar, ExperimentConfig), from RUN/config.json and its last
    checkpoint. cache (a `Cache` or its directory) defaults to the one it was trained on, and
    provides the body; finished refuses a run whose training stopped early."""
    run = RunDir(run_dir)
    record, config = run.record(), run.config()
    cache = cache if isinstance(cache, Cache) else Cache(record["cache"] if cache is None else cache)
    if cache.body_sha256 != record["body_sha256"]:
        raise ValueError(f"{run.path} was trained on another body model than {cache.path}'s")
    context = cache.context(config.model)
    if (run.path / original.ASSETS).is_file():
        context = original.with_assets(context, files.load_npz(run.path / original.ASSETS), config.model.uv_resolution)
    with run.checkpoints() as checkpoints:
        if checkpoints.latest_step() is None:
            raise ValueError(f"{run.path} holds no checkpoint yet: its training has not reached its first one; "
                             "continue it with --resume")
        # Only shapes are needed to restore into: no initialisation is compiled.
        frames = split_frames(cache, "train", config.model.pose_frames) if config.model.uses_latents else 0
        state = checkpoints.restore(jax.eval_shape(lambda: init_state(config, context, frames)))
    if finished and int(state.step) != config.train.total_steps:
        raise ValueError(f"{run.path} holds no finished training: its newest checkpoint that restores is at step "
                         f"{int(state.step)} of {config.train.total_steps}; continue it with --resume")
    return Avatar(state.params, context, config.model).with_zero_decoder_known(), config


def untrained_avatar(cache, config: ExperimentConfig) -> Avatar:
    """The Avatar a training run of `config` starts from (`init_state`, seeded by
    config.train.seed) on cache's body (a `Cache` or its directory); on the body prior its
    decoder's output is zero, which its `sdf` skips (`Avatar.with_zero_decoder_known`)."""
    cache = cache if isinstance(cache, Cache) else Cache(cache)
    context = cache.context(config.model)
    return Avatar(init_state(config, context).params, context, config.model).with_zero_decoder_known()


class MetricsLog:
    """Appends logged steps to RUN/metrics.jsonl and, with TensorBoard on, writes the same
    scalars as event files in RUN (`tensorboard --logdir RUN`). tensorboard: True requires
    tensorboardX, None uses it when it is installed, False never. resumed_at, the step a
    resumed run restarts from: TensorBoard drops the events logged after it, as
    `RunDir.rewind_metrics` drops the lines."""

    def __init__(self, run: RunDir, tensorboard: bool | None = None, resumed_at: int | None = None):
        self.writer = self.file = None
        if not is_main_process():
            return
        if tensorboard is not False:
            try:
                from tensorboardX import SummaryWriter
            except ImportError as error:
                if tensorboard:
                    raise ValueError("TensorBoard logging needs tensorboardX: python -m pip install tensorboardX") \
                        from error
            else:
                self.writer = SummaryWriter(str(run.path), purge_step=None if resumed_at is None else resumed_at + 1)
        self.file = run.metrics_path.open("a")

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def write(self, entry: dict) -> None:
        """entry: {"step": int, name: number, ...}, one line of metrics.jsonl."""
        if self.file is None:
            return
        self.file.write(json.dumps(entry) + "\n")
        self.file.flush()
        if self.writer is not None:
            for name, value in entry.items():
                if name != "step" and isinstance(value, (int, float)):
                    self.writer.add_scalar(f"train/{name}", value, entry["step"])
            self.writer.flush()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
        if self.writer is not None:
            self.writer.close()
