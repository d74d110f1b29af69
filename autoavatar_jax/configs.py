"""The one configuration tree: `get_config(preset, settings, **overrides)` -> a frozen `ExperimentConfig`.

    ExperimentConfig
      preset       'paper' (the paper's sizes), 'quick' (a 2-core CPU, minutes per method) or
                   'smoke' (every stage of the experiment in minutes, a first run)
      data         DataConfig: preprocessing and the synthetic subject's length
      model        ModelConfig (`model.autoavatar`): the method, its sizes, the height range
      train        TrainConfig: steps, rates, point counts, logging
      evaluation   EvaluationConfig: meshing, the reported steps, the volume-change cubes

The dataclass defaults are the paper's settings (Sec. 3.4 and 4.1 of the paper, and
`docs/architecture.md` for what the paper leaves out); `PRESETS` holds the only other values,
as overrides. Every command line builds its configuration here (`add_config_arguments`:
--preset and --set section.field=value, read by `parse_overrides`) and records it whole next to
its outputs (`ExperimentConfig.to_json`, `config_from_json`); `stale` compares such records."""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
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
    frames caps the built-in synthetic subject's sequences (None: full length) and sequences
    names the ones it makes (None: all of DFaust's; the held-out ones of the paper's split are
    always among them); real data is always read whole."""

    crop_margin_m: float = 0.1
    outlier_distance_m: float = 0.1
    decimation_vertices: int = 10000
    points: int = 20000
    frames: int | None = None
    sequences: tuple[str, ...] | None = None

    def __post_init__(self):
        if self.points < 1 or self.decimation_vertices < 4:
            raise ValueError(f"data.points and data.decimation_vertices must be positive, got {self}")
        if self.frames is not None and self.frames < 1:
            raise ValueError(f"data.frames must be a positive number of frames or None, got {self.frames}")
        if self.sequences is not None:
            from autoavatar_jax.data.formats import DFAUST_SEQUENCES, held_out_sequences

            sequences = tuple(str(name) for name in self.sequences)
            unknown = [name for name in sequences if name not in DFAUST_SEQUENCES]
            if unknown:
                raise ValueError(f"data.sequences: unknown DFaust sequence(s) {', '.join(unknown)}; valid: "
                                 f"{', '.join(DFAUST_SEQUENCES)}")
            missing = [name for name in held_out_sequences("90001") if name not in sequences]
            if missing:
                raise ValueError(f"data.sequences must hold the evaluation's held-out sequences; "
                                 f"{', '.join(missing)} missing")
            object.__setattr__(self, "sequences", sequences)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Stage 1 (ground-truth height histories) for stage1_steps at learning_rate, then stage 2
    (rollouts of `rollout` steps, detached unless differentiable_rollout) for stage2_steps at
    finetune_learning_rate, averaging the loss of `batch` windows a step (the paper draws one;
    with several devices the windows are split evenly between them). Point counts per predicted
    frame are (surface, perturbed, uniform);
    perturbed points are surface points plus N(0, perturbation_sigma) noise, and perturbed and
    uniform points lie in the frame's box grown by box_margin (metres).
    Each stage-2 rollout step re-encodes its prediction bracketing within +- warm_bracket
    metres of the step before's heights first, as the evaluation does
    (`EvaluationConfig.warm_bracket`); 0, the original's, brackets every line over the whole
    height range. A checkpoint every checkpoint_every steps, a metrics line every log_every;
    `seed` seeds the initialisation and the data stream."""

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
    warm_bracket: float = 0.0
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
        if not self.warm_bracket >= 0.0:
            raise ValueError(f"train.warm_bracket must be a non-negative distance in metres, got {self.warm_bracket}")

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
    departure from the original for speed: `DEPARTURES_FROM_ORIGINAL`). The latent methods'
    history embeddings are fitted to their scans (`model.fitting`) with embedding_steps Adam
    steps at embedding_learning_rate per frame on embedding_points (surface, perturbed,
    uniform) points."""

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
    embedding_steps: int = 100
    embedding_learning_rate: float = 1e-3
    embedding_points: tuple = (1000, 1000, 500)

    def __post_init__(self):
        object.__setattr__(self, "embedding_points", _positive_counts("evaluation.embedding_points",
                                                                      self.embedding_points))
        if self.embedding_steps < 0:
            raise ValueError(f"evaluation.embedding_steps must be >= 0, got {self.embedding_steps}")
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


# The evaluation's fields that only the latent methods' test-time fitting reads: changing them
# leaves every other method's scores current.
LATENT_FITTING_FIELDS = ("embedding_steps", "embedding_learning_rate", "embedding_points")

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
    # Sized for a 2-core CPU, minutes per method: the body prior (an addition to the paper)
    # lets such short runs start from the body and the last surface, and the loss weights, the
    # 1 cm perturbations, the step counts and the 4-step rollouts are what the training split
    # preferred at that length (docs/experiments.md).
    "quick": {
        "data": dict(points=4096, frames=180),
        "model": dict(uv_resolution=64, neighbours=8, decoder_hidden=64, global_embedding=128,
                      additions=dict(body_prior=True, derivative_scale=60.0, learned_retention=True,
                                     prior_extremities=True)),
        "train": dict(stage1_steps=750, stage2_steps=100, finetune_learning_rate=3e-5, rollout=4,
                      loss_weights=dict(surface=50.0, normal=1.0), perturbation_sigma=0.01,
                      stage1_points=(1024, 1024, 256),
                      stage2_points=(512, 512, 256), warm_bracket=0.005, checkpoint_every=25, log_every=10),
        "evaluation": dict(mesh_resolution=128, embedding_points=(512, 512, 256)),
    },
}


def _merged(base: dict, changes: dict) -> dict:
    """base with changes applied, nested dicts merged key by key (neither is modified)."""
    merged = dict(base)
    for key, value in changes.items():
        old = merged.get(key)
        if dataclasses.is_dataclass(old) and isinstance(value, dict):
            old = dataclasses.asdict(old)
        merged[key] = _merged(old, value) if isinstance(old, dict) and isinstance(value, dict) else value
    return merged


# A first run of every stage in minutes: the quick preset with every size cut down, its
# training settings otherwise kept, so that it exercises the quick preset's code paths.
PRESETS["smoke"] = _merged(PRESETS["quick"], {
    "data": dict(points=1024, frames=32, sequences=("jumping_jacks", "chicken_wings", "running_on_spot",
                                                    "one_leg_jump")),
    "model": dict(uv_resolution=32),
    "train": dict(stage1_steps=32, stage2_steps=4, stage1_points=(256, 256, 64), stage2_points=(128, 128, 64),
                  checkpoint_every=16, log_every=8),
    "evaluation": dict(mesh_resolution=32, steps=(1, 2, 4), every=12, embedding_steps=20,
                       embedding_points=(128, 128, 64)),
})


def _field_sections() -> dict[str, list[str]]:
    owners: dict[str, list[str]] = {}
    for section, cls in SECTIONS.items():
        for field in dataclasses.fields(cls):
            owners.setdefault(field.name, []).append(section)
    return owners


def _field_type(cls, name: str) -> tuple[Any, bool]:
    """The declared type of a dataclass field without None, and whether None is allowed."""
    declared = typing.get_type_hints(cls)[name]
    if typing.get_origin(declared) in (typing.Union, types.UnionType):
        members = [t for t in typing.get_args(declared) if t is not type(None)]
        return (members[0] if len(members) == 1 else declared), len(members) < len(typing.get_args(declared))
    return declared, False


def _section_class(cls, name: str):
    """The dataclass a field of cls holds (nested section), or None for a plain value."""
    kind, _ = _field_type(cls, name)
    return kind if dataclasses.is_dataclass(kind) else None


def _build(cls, fields: dict, where: str):
    """cls from a dict of its fields, nested sections from dicts too: a dict given for a
    section whose default is None starts from that section's own defaults. A ValueError
    names an unknown field by its dotted path."""
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(fields) - set(known)
    if unknown:
        raise ValueError(f"{where} has no field {', '.join(sorted(unknown))}")
    values = {}
    for name, value in fields.items():
        nested = _section_class(cls, name)
        if nested is not None and isinstance(value, dict):
            default = known[name].default
            start = dataclasses.asdict(default) if dataclasses.is_dataclass(default) else {}
            value = _build(nested, _merged(start, value), f"{where}.{name}")
        values[name] = value
    return cls(**values)


def get_config(preset: str = "quick", settings: dict | None = None, **overrides) -> ExperimentConfig:
    """The named preset with overrides. `settings` is a nested dict of sections and fields as
    `parse_overrides` makes (values as given: None sets None); keyword overrides are given per
    section (model=dict(method="pose")) or by a field name that only one section has
    (method="pose", stage1_steps=20), and their None values are ignored (a flag not given),
    except model=dict(additions=None), the paper's model. Nested sections merge field by
    field (train=dict(loss_weights=dict(surface=50))). Raises a ValueError naming an unknown
    preset, section or field."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    values = {section: dict(PRESETS[preset].get(section, {})) for section in SECTIONS}
    unknown = set(settings or {}) - set(SECTIONS)
    if unknown:
        raise ValueError(f"no configuration section {', '.join(sorted(unknown))}; sections: {', '.join(SECTIONS)}")
    values = _merged(values, settings or {})
    owners = _field_sections()
    for name, value in overrides.items():
        if value is None:
            continue
        if name in SECTIONS:
            # model.additions=None means the paper's model, not "not given".
            given = {k: v for k, v in value.items() if v is not None or k == "additions"}
            values[name] = _merged(values[name], given)
        elif len(owners.get(name, [])) == 1:
            values[owners[name][0]][name] = value
        elif name in owners:
            raise ValueError(f"{name!r} is a field of {' and '.join(owners[name])}; "
                             f"pass it as {owners[name][0]}=dict({name}=...)")
        else:
            raise ValueError(f"no configuration field {name!r}; sections: {', '.join(SECTIONS)}")
    sections = {section: _build(SECTIONS[section], fields, section) for section, fields in values.items()}
    if sections["model"].method not in METHODS:
        raise ValueError(f"unknown method {sections['model'].method!r}; valid methods: {', '.join(METHODS)}")
    return ExperimentConfig(preset=preset, **sections)


def _parse_value(text: str, kind, optional: bool, path: str):
    """One --set value read as its field's type."""
    if optional and text.strip().lower() == "none":
        return None
    try:
        if kind is bool:
            words = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}
            return words[text.strip().lower()]
        if kind in (int, float, str):
            return kind(text)
        if typing.get_args(kind) == (str, Ellipsis):
            return tuple(item.strip() for item in text.split(","))
        if kind is tuple or typing.get_origin(kind) is tuple:
            return tuple(int(item) if item.strip().lstrip("-").isdigit() else float(item)
                         for item in text.split(","))
    except (KeyError, ValueError):
        pass
    else:
        raise ValueError(f"{path} has a type ({kind}) that --set cannot parse")
    expected = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        kind, "comma-separated numbers, e.g. 1,2,4")
    raise ValueError(f"{path} takes {expected}{' or none' if optional else ''}, got {text!r}")


def parse_overrides(assignments) -> dict:
    """Overrides written section.field=value (model.uv_resolution=128,
    train.loss_weights.surface=50, train.stage1_points=1024,1024,256, model.additions=none)
    -> the nested dict `get_config(preset, settings)` takes, each value read as its field's
    type. A ValueError names an unknown section or field, or a value of the wrong type."""
    settings: dict = {}
    for assignment in assignments:
        path, equals, text = assignment.partition("=")
        names = path.strip().split(".")
        if not equals or len(names) < 2 or not all(names):
            raise ValueError(f"an override is written section.field=value (e.g. model.uv_resolution=128), "
                             f"got {assignment!r}")
        if names[0] not in SECTIONS:
            raise ValueError(f"no configuration section {names[0]!r} in {assignment!r}; sections: "
                             f"{', '.join(SECTIONS)}")
        cls = SECTIONS[names[0]]
        for depth, name in enumerate(names[1:], start=1):
            where = ".".join(names[:depth])
            fields = [f.name for f in dataclasses.fields(cls)]
            if name not in fields:
                raise ValueError(f"{where} has no field {name!r} (in {assignment!r}); its fields: {', '.join(fields)}")
            nested = _section_class(cls, name)
            if depth < len(names) - 1:
                if nested is None:
                    raise ValueError(f"{where}.{name} is a value, not a section (in {assignment!r})")
                cls = nested
        kind, optional = _field_type(cls, names[-1])
        if dataclasses.is_dataclass(kind):
            if not (optional and text.strip().lower() == "none"):
                raise ValueError(f"{path} is a section: set its fields ({path}.FIELD=VALUE)"
                                 + (" or turn it off with none" if optional else ""))
            value = None
        else:
            value = _parse_value(text, kind, optional, path)
        override = value
        for name in reversed(names):
            override = {name: override}
        settings = _merged(settings, override)
    return settings


def _field_paths(cls, prefix: str) -> list[str]:
    """Every field of cls by dotted path, a nested section's fields after the section."""
    paths = []
    for field in dataclasses.fields(cls):
        path = f"{prefix}.{field.name}"
        nested = _section_class(cls, field.name)
        if nested is None or _field_type(cls, field.name)[1]:
            paths.append(path)
        if nested is not None:
            paths += _field_paths(nested, path)
    return paths


def _shown(value) -> str:
    if value is None:
        return "none"
    if isinstance(value, list | tuple):
        return ",".join(map(str, value))
    return str(value)


def fields_help() -> str:
    """Every configuration field with each preset's value, as the commands' --help shows it."""
    leaves = {name: _flat(get_config(name).to_json()) for name in PRESETS}
    paths = [path for section, cls in SECTIONS.items() for path in _field_paths(cls, section)]
    rows = [["field", *PRESETS]] + [[path, *(_shown(leaves[name][path]) if path in leaves[name] else "-"
                                             for name in PRESETS)] for path in paths]
    widths = [max(len(row[column]) for row in rows) + 2 for column in range(len(rows[0]))]
    lines = ["configuration fields (--set SECTION.FIELD=VALUE; tuples comma-separated, none for an",
             "optional field or section), with each preset's value:", ""]
    lines += ["  " + "".join(cell.ljust(width) for cell, width in zip(row, widths)).rstrip() for row in rows]
    return "\n".join(lines)


def add_config_arguments(parser: argparse.ArgumentParser, default_preset: str = "quick") -> None:
    """--preset and repeatable --set on a command line; the fields and every preset's values
    go to its --help (`fields_help`). Read them back with `config_from_arguments`."""
    parser.add_argument("--preset", choices=list(PRESETS), default=default_preset,
                        help=f"{' | '.join(PRESETS)} (default {default_preset}): smoke is a first run in "
                             "minutes, quick a 2-core CPU's, paper the paper's sizes")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="override one configuration field, repeatable (fields listed below)")
    parser.epilog = fields_help()


def config_from_arguments(args: argparse.Namespace, **shortcuts) -> ExperimentConfig:
    """The configuration `add_config_arguments`'s flags ask for; shortcuts (sections of
    fields, None for a flag not given) apply after the --set overrides."""
    return get_config(args.preset, parse_overrides(args.overrides), **shortcuts)


def config_from_json(record: dict) -> ExperimentConfig:
    """The ExperimentConfig that `to_json` wrote (lists back to tuples); a record written before
    the model's additions nested has them moved into `model.additions`
    (`additions.from_flat_fields`). A ValueError names a section or field this version does not
    know."""
    def tuples(tree):
        if isinstance(tree, dict):
            return {key: tuples(value) for key, value in tree.items()}
        return tuple(tree) if isinstance(tree, list) else tree

    sections = {}
    if isinstance(record.get("model"), dict):
        record = {**record, "model": from_flat_fields(record["model"])}
    for section, cls in SECTIONS.items():
        if section not in record:
            raise ValueError(f"the configuration record has no section {section!r}")
        try:
            sections[section] = _build(cls, tuples(record[section]), section)
        except ValueError as error:
            raise ValueError(f"the configuration record's {error}") from None
    return ExperimentConfig(preset=record.get("preset", "custom"), **sections)


def _flat(tree, prefix: str = "") -> dict:
    if isinstance(tree, dict) and tree:
        return {k: v for key, value in tree.items() for k, v in _flat(value, f"{prefix}{key}.").items()}
    return {prefix[:-1]: tree}


# The sections a training run reads: its evaluation settings may change under it.
TRAINED_SECTIONS = ("data", "model", "train")


def _under(path: str, prefixes) -> bool:
    return any(path == prefix or path.startswith(prefix + ".") for prefix in prefixes)


def stale(recorded: dict, wanted: dict, sections, ignore=()) -> list[str]:
    """Why an artefact made from the inputs `recorded` is not the one `wanted` asks for: 'path:
    old there, new now' for every leaf of the two JSON records (nested dicts) under one of
    `sections` (dotted paths such as 'config.data' or 'config.model.h_min') and not under
    `ignore` in which they differ, sorted by path; [] when the artefact is current. A field
    that a record lacks in a section it holds is one added since the record was written, and
    an added field keeps the behaviour before it by default: it is not a difference. The one
    staleness rule of every artefact: data root, cache, run, evaluation."""
    old, new = _flat(recorded), _flat(wanted)
    sections_held = {path.rsplit(".", 1)[0] for path in old if "." in path}

    def differs(path) -> bool:
        if path not in old and "." in path and path.rsplit(".", 1)[0] in sections_held:
            return False
        return old.get(path) != new.get(path)

    return [f"{path}: {old.get(path)!r} there, {new.get(path)!r} now" for path in sorted(set(old) | set(new))
            if _under(path, sections) and not _under(path, ignore) and differs(path)]
