"""The one configuration tree: `get_config(preset, **overrides)` -> a frozen `ExperimentConfig`.

    ExperimentConfig
      preset       'quick' (a 2-core CPU, minutes per method) or 'paper' (the paper's sizes)
      data         DataConfig: preprocessing and the synthetic subject's length
      model        ModelConfig (`model.autoavatar`): the method, its sizes, the height range
      train        TrainConfig: steps, rates, point counts, logging
      evaluation   EvaluationConfig: meshing, the reported steps, the volume-change cubes

The dataclass defaults are the paper's settings (Sec. 3.4 and 4.1 of the paper, and
`docs/architecture.md` for what the paper leaves out); `PRESETS` holds the only other values,
the quick preset's, as overrides. Every command line builds its configuration here and
records it whole next to its outputs (`ExperimentConfig.to_json`, `config_from_json`).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from autoavatar_jax.model.additions import from_flat_fields
from autoavatar_jax.model.autoavatar import METHODS, ModelConfig
from autoavatar_jax.model.losses import LossWeights

REPORTED_STEPS = (1, 2, 4, 8, 16, 30)


def _positive_counts(name: str, counts) -> tuple:
    counts = tuple(counts)
    if len(counts) != 3 or any(not isinstance(c, int) or isinstance(c, bool) or c < 1 for c in counts):
        raise ValueError(f"{name} takes three positive integers (surface, perturbed, uniform), got {counts}")
    return counts


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Preprocessing (`data.prepare`): scans are cropped to the posed body's box +-
    crop_margin_m, quadric-decimated to about decimation_vertices vertices and stripped of
    fragments farther than outlier_distance_m from the body; each frame keeps a pool of `points`
    surface points (stage 1 draws 10000 a step, so the paper's pool of 20000 lets draws differ).
    frames caps the built-in synthetic subject's sequences (None: full length); real data is
    always read whole."""

    crop_margin_m: float = 0.1
    outlier_distance_m: float = 0.1
    decimation_vertices: int = 10000
    points: int = 20000
    frames: int | None = None

    def __post_init__(self):
        if self.points < 1 or self.decimation_vertices < 4:
            raise ValueError(f"data.points and data.decimation_vertices must be positive, got {self}")
        if self.frames is not None and self.frames < 1:
            raise ValueError(f"data.frames must be a positive number of frames or None, got {self.frames}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Stage 1 (ground-truth height histories) for stage1_steps at learning_rate, then stage 2
    (rollouts of `rollout` steps, detached unless differentiable_rollout) for stage2_steps at
    finetune_learning_rate, averaging the loss of `batch` windows a step (the paper draws one;
    with several devices the windows are split evenly between them). Point counts per predicted
    frame are (surface, perturbed, uniform);
    perturbed points are surface points plus N(0, perturbation_sigma) noise, and perturbed and
    uniform points lie in the frame's box grown by box_margin (metres).
    A checkpoint every checkpoint_every steps, a metrics line every log_every; `seed` seeds
    the initialisation and the data stream."""

    stage1_steps: int = 90000
    stage2_steps: int = 7500
    learning_rate: float = 1e-4
    finetune_learning_rate: float = 1e-5
    rollout: int = 2
    batch: int = 1
    stage1_points: tuple = (10000, 10000, 2000)
    stage2_points: tuple = (1000, 1000, 500)
    perturbation_sigma: float = 0.1
    box_margin: float = 0.1
    differentiable_rollout: bool = False
    checkpoint_every: int = 2500
    log_every: int = 50
    seed: int = 0
    loss_weights: LossWeights = LossWeights()

    def __post_init__(self):
        object.__setattr__(self, "stage1_points", _positive_counts("train.stage1_points", self.stage1_points))
        object.__setattr__(self, "stage2_points", _positive_counts("train.stage2_points", self.stage2_points))
        if isinstance(self.loss_weights, dict):
            object.__setattr__(self, "loss_weights", LossWeights(**self.loss_weights))
        for name in ("stage1_steps", "stage2_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("rollout", "batch", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def total_steps(self) -> int:
        return self.stage1_steps + self.stage2_steps


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    """How predictions are scored (Sec. 4 of the paper): marching cubes on a grid over the
    posed body's box +- mesh_margin with mesh_resolution cells on its longest axis, refined
    from start_resolution (`meshing.mesh_sdf`, exact for SDFs of Lipschitz constant up to
    `lipschitz`); the reported rollout steps (the last is the horizon), a start every `every`
    frames; the volume change from cube_points points drawn (seed) in a cube_size cube around
    each registration vertex. Each rollout step re-encodes its prediction bracketing within
    +- warm_bracket metres of the step before's heights first, on every line where that
    brackets a crossing (`heights.bracket_near_guess`); 0 brackets every line over the
    whole height range, as training and the original implementation do (the default is a
    departure from the original for speed: `DEPARTURES_FROM_ORIGINAL`)."""

    mesh_resolution: int = 256
    start_resolution: int = 16
    mesh_margin: float = 0.1
    lipschitz: float = 1.5
    steps: tuple = REPORTED_STEPS
    every: int = 20
    cube_points: int = 10
    cube_size: float = 0.05
    seed: int = 0
    warm_bracket: float = 0.005

    def __post_init__(self):
        steps = tuple(int(s) for s in self.steps)
        if not steps or steps != tuple(sorted(set(steps))) or steps[0] < 1:
            raise ValueError(f"evaluation.steps must be increasing positive integers, got {self.steps}")
        object.__setattr__(self, "steps", steps)
        if self.every < 1:
            raise ValueError(f"evaluation.every must be a positive number of frames, got {self.every}")
        if not self.warm_bracket >= 0.0:
            raise ValueError(
                f"evaluation.warm_bracket must be a non-negative distance in metres, got {self.warm_bracket}"
            )
        ratio = self.mesh_resolution // self.start_resolution
        if self.mesh_resolution % self.start_resolution or ratio < 1 or ratio & (ratio - 1):
            raise ValueError(f"evaluation.mesh_resolution must be {self.start_resolution} times a power of two "
                             f"(16, 32, 64, 128, 256, ...), got {self.mesh_resolution}")

    @property
    def horizon(self) -> int:
        return self.steps[-1]

    @property
    def volume_steps(self) -> tuple:
        """Reported steps with a volume change: those with a predicted frame before them."""
        return tuple(s for s in self.steps if s >= 2)

    @property
    def inside_steps(self) -> tuple:
        """The steps whose inside fractions the volume changes need."""
        return tuple(sorted({t for s in self.volume_steps for t in (s - 1, s)}))


# The settings of the `paper` preset that differ from the original implementation's, each with
# why; everything else in `paper` is the original's (docs/architecture.md, "What the paper leaves
# out"). Speed approximations, measured in docs/experiments.md.
DEPARTURES_FROM_ORIGINAL = {
    "evaluation.warm_bracket": "each rollout step re-encodes within 5 mm of the step before's heights first, "
                               "where the original samples every line over the whole height range; the "
                               "roots agree to the solver's tolerance where the bracket holds one",
    "model.height_atol": "the height root find is an Illinois regula falsi (the paper's secant method) "
                         "stopped at 10 um, where the original bisects twice and interpolates once",
    "model.height_max_steps": "the same root find capped at 4 passes, which reach 10 um on almost every line",
}

SECTIONS = {"data": DataConfig, "model": ModelConfig, "train": TrainConfig, "evaluation": EvaluationConfig}


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Everything that defines an experiment, a training run or an evaluation."""

    preset: str
    data: DataConfig
    model: ModelConfig
    train: TrainConfig
    evaluation: EvaluationConfig

    def with_method(self, method: str) -> ExperimentConfig:
        return dataclasses.replace(self, model=dataclasses.replace(self.model, method=method))

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {},
    # Sized for a 2-core CPU: minutes per method. The body prior (an addition to the paper)
    # makes such short runs start from the body and the last surface; head, hands and feet
    # stay at it, since what a short run learns there is finer than the 128^3 evaluation mesh.
    # From that start the millimetres left are what the loss must see: the surface term is
    # weighted up (x50). The normal term keeps its weight (at 0.1 the surface term was bought
    # down by flattening the SDF at the scan: ||grad f|| 0.88 there), and the perturbations
    # are 1 cm, not 10, which puts the Eikonal term's points where the surface is (training
    # split, docs/architecture.md). Stage 1 is 750 steps: a stage-1 step costs a third to an
    # eighth of a stage-2 step, and from 250 steps to 750 Pose+dPose went from 3-4 % to 11-12 %
    # below Pose at steps 1, 2 and 4 in extrapolation and Pose from within 3 % of the
    # untrained body either way to below it at every step (the default run,
    # docs/architecture.md). Stage 2 is 100 steps at 3e-5, long enough to move, on rollouts
    # of 4 steps: trained on 2-step rollouts, the model's own errors compound (its surface
    # shrank 0.25 mm a step) and it fell behind its untrained start by step 4 (tuned on the
    # training split).
    # The pose derivatives are read as per-second rates (x60 at 60 fps): at their own scale,
    # ~1e-3 a frame, 350 steps left Pose+dPose 0.3-3 % behind Pose; as rates it is 4-6 %
    # below Pose at steps 1, 2 and 4 (training split), while a 10x learning rate made every
    # step worse. Ours's held surface goes stale over a rollout; a learned retention of it
    # took Ours from 1.54 / 3.03 / 4.72 mm to 1.50 / 2.78 / 3.97 at steps 1 / 4 / 30 (training
    # split), where 8-step rollouts instead cost 12 % at step 1 for 1 % at step 30.
    "quick": {
        "data": dict(points=4096, frames=180),
        "model": dict(uv_resolution=64, neighbours=8, decoder_hidden=64,
                      additions=dict(body_prior=True, derivative_scale=60.0, learned_retention=True,
                                     prior_extremities=True)),
        "train": dict(stage1_steps=750, stage2_steps=100, finetune_learning_rate=3e-5, rollout=4,
                      loss_weights=dict(surface=50.0, normal=1.0), perturbation_sigma=0.01,
                      stage1_points=(1024, 1024, 256),
                      stage2_points=(512, 512, 256), checkpoint_every=25, log_every=10),
        "evaluation": dict(mesh_resolution=128),
    },
}


def _field_sections() -> dict[str, list[str]]:
    owners: dict[str, list[str]] = {}
    for section, cls in SECTIONS.items():
        for field in dataclasses.fields(cls):
            owners.setdefault(field.name, []).append(section)
    return owners


def get_config(preset: str = "quick", **overrides) -> ExperimentConfig:
    """The named preset with overrides, given per section (model=dict(method="pose")) or by a
    field name that only one section has (method="pose", stage1_steps=20); None values are
    ignored, except model=dict(additions=None), the paper's model. Raises a ValueError naming
    an unknown preset, section or field."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    values = {section: dict(PRESETS[preset].get(section, {})) for section in SECTIONS}
    owners = _field_sections()
    for name, value in overrides.items():
        if value is None:
            continue
        if name in SECTIONS:
            unknown = set(value) - {f.name for f in dataclasses.fields(SECTIONS[name])}
            if unknown:
                raise ValueError(f"{name} has no field {', '.join(sorted(unknown))}")
            # model.additions=None means the paper's model, not "not given".
            values[name].update({k: v for k, v in value.items() if v is not None or k == "additions"})
        elif len(owners.get(name, [])) == 1:
            values[owners[name][0]][name] = value
        elif name in owners:
            raise ValueError(f"{name!r} is a field of {' and '.join(owners[name])}; "
                             f"pass it as {owners[name][0]}=dict({name}=...)")
        else:
            raise ValueError(f"no configuration field {name!r}; sections: {', '.join(SECTIONS)}")
    sections = {section: SECTIONS[section](**fields) for section, fields in values.items()}
    if sections["model"].method not in METHODS:
        raise ValueError(f"unknown method {sections['model'].method!r}; valid methods: {', '.join(METHODS)}")
    return ExperimentConfig(preset=preset, **sections)


def config_from_json(record: dict) -> ExperimentConfig:
    """The ExperimentConfig that `to_json` wrote (lists back to tuples); a record written before
    the model's additions nested has them moved into `model.additions`
    (`additions.from_flat_fields`). A ValueError names a section or field this version does not
    know."""
    sections = {}
    if isinstance(record.get("model"), dict):
        record = {**record, "model": from_flat_fields(record["model"])}
    for section, cls in SECTIONS.items():
        if section not in record:
            raise ValueError(f"the configuration record has no section {section!r}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(record[section]) - known
        if unknown:
            raise ValueError(f"the configuration record's {section} has unknown fields {', '.join(sorted(unknown))}")
        sections[section] = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in record[section].items()})
    return ExperimentConfig(preset=record.get("preset", "custom"), **sections)


def _flat(tree, prefix: str = "") -> dict:
    if isinstance(tree, dict):
        return {k: v for key, value in tree.items() for k, v in _flat(value, f"{prefix}{key}.").items()}
    return {prefix[:-1]: tree}


def trained_part(record: dict) -> dict:
    """A configuration's JSON record (`ExperimentConfig.to_json`) without its evaluation
    section, which training never reads: a run trained beside one set of evaluation settings
    resumes, and is scored, beside another."""
    return {section: fields for section, fields in record.items() if section != "evaluation"}


def _changed_leaves(old: dict, new: dict, ignore: tuple) -> list[str]:
    return [key for key in sorted(set(old) | set(new))
            if old.get(key) != new.get(key) and key.rsplit(".", 1)[-1] not in ignore]


def changed_fields(old: dict, new: dict, ignore: tuple = ()) -> list[str]:
    """The dotted paths of the leaves in which two JSON records (nested dicts) differ, sorted;
    fields whose last name is in `ignore` may differ."""
    return _changed_leaves(_flat(old), _flat(new), ignore)


def record_differences(old: dict, new: dict, ignore: tuple = ()) -> list[str]:
    """'field: old there, new now' for every leaf in which two JSON records (nested dicts)
    differ, named by their dotted path (`changed_fields`)."""
    old_leaves, new_leaves = _flat(old), _flat(new)
    return [f"{key}: {old_leaves.get(key)!r} there, {new_leaves.get(key)!r} now"
            for key in _changed_leaves(old_leaves, new_leaves, ignore)]
