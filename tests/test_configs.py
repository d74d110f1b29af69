"""The configuration overrides every command line reads (`configs.parse_overrides`), their
help text, and the one staleness rule (`configs.stale`)."""

import dataclasses

import pytest

from autoavatar_jax import configs
from autoavatar_jax.configs import get_config, parse_overrides, stale


def test_overrides_are_read_by_their_fields_types():
    settings = parse_overrides(["model.uv_resolution=128", "train.learning_rate=3e-4",
                                "train.stage1_points=1024,1024,256", "train.differentiable_rollout=true",
                                "evaluation.steps=1,2,4", "model.method=pose", "data.frames=none",
                                "train.loss_weights.surface=50"])
    assert settings == {"model": {"uv_resolution": 128, "method": "pose"},
                        "train": {"learning_rate": 3e-4, "stage1_points": (1024, 1024, 256),
                                  "differentiable_rollout": True, "loss_weights": {"surface": 50.0}},
                        "evaluation": {"steps": (1, 2, 4)}, "data": {"frames": None}}
    assert isinstance(settings["train"]["loss_weights"]["surface"], float)
    config = get_config("quick", settings)
    assert (config.model.uv_resolution, config.model.method, config.data.frames) == (128, "pose", None)
    assert config.train.stage1_points == (1024, 1024, 256) and config.evaluation.steps == (1, 2, 4)
    # A nested field keeps the preset's other values in its section.
    assert config.train.loss_weights == dataclasses.replace(get_config("quick").train.loss_weights, surface=50.0)
    # The later of two overrides of one field wins; false is read as False.
    later = parse_overrides(["train.seed=1", "train.seed=2", "model.additions.body_prior=false"])
    assert later == {"train": {"seed": 2}, "model": {"additions": {"body_prior": False}}}


def test_the_additions_are_set_field_by_field_or_turned_off_with_none():
    quick = get_config("quick").model.additions
    scaled = get_config("quick", parse_overrides(["model.additions.derivative_scale=30"])).model.additions
    assert scaled == dataclasses.replace(quick, derivative_scale=30.0)
    # none is the paper's model, on the command line and as a keyword override.
    assert get_config("quick", parse_overrides(["model.additions=none"])).model.additions is None
    assert get_config("quick", model=dict(additions=None)).model.additions is None
    # The paper's preset has none; setting one field starts from the additions' own defaults.
    started = get_config("paper", parse_overrides(["model.additions.derivative_scale=60"])).model.additions
    assert started is not None and started.derivative_scale == 60.0 and started.body_prior


def test_an_optional_section_is_turned_off_with_none_and_started_from_its_defaults():
    @dataclasses.dataclass(frozen=True)
    class Extra:
        width: float = 0.5
        on: bool = True

    @dataclasses.dataclass(frozen=True)
    class Holder:
        extra: Extra | None = None

    # The classes are local: their annotations resolve in this function's namespace.
    Holder.__annotations__["extra"] = Extra | None
    assert configs._field_type(Holder, "extra") == (Extra, True)
    assert configs._section_class(Holder, "extra") is Extra
    assert configs._build(Holder, {"extra": {"width": 2.0}}, "holder") == Holder(Extra(width=2.0))
    assert configs._build(Holder, {"extra": None}, "holder") == Holder(None)
    assert configs._field_paths(Holder, "holder") == ["holder.extra", "holder.extra.width", "holder.extra.on"]


def test_bad_overrides_name_the_field_and_what_it_takes():
    cases = {
        "model.uv=3": "model has no field 'uv'",
        "foo.x=1": "no configuration section 'foo'",
        "model.uv_resolution=abc": "model.uv_resolution takes an integer, got 'abc'",
        "train.learning_rate=fast": "train.learning_rate takes a number",
        "train.differentiable_rollout=maybe": "takes true or false",
        "train.stage1_points=a,b": "train.stage1_points takes comma-separated numbers",
        "train.loss_weights=3": "train.loss_weights is a section: set its fields",
        "train.loss_weights.surface.x=1": "train.loss_weights.surface is a value, not a section",
        "train.stage1_steps": "section.field=value",
        "model.uv_resolution=none": "takes an integer, got 'none'",
    }
    for assignment, message in cases.items():
        with pytest.raises(ValueError, match=message):
            parse_overrides([assignment])
    # Values of the right type are checked by the configuration itself.
    with pytest.raises(ValueError, match="stage1_points takes three positive integers"):
        get_config("quick", parse_overrides(["train.stage1_points=64,64"]))
    with pytest.raises(ValueError, match="no configuration section"):
        get_config("quick", {"modle": {}})


def test_help_lists_every_field_with_each_presets_value():
    shown = configs.fields_help().splitlines()
    row = next(line for line in shown if line.split()[:1] == ["model.uv_resolution"])
    assert row.split() == ["model.uv_resolution", "256", "64", "32"]
    assert any(line.split()[:2] == ["evaluation.steps", "1,2,4,8,16,30"] for line in shown)
    assert any(line.split()[:2] == ["data.frames", "none"] for line in shown)
    fields = {f"{section}.{field.name}" for section, cls in configs.SECTIONS.items()
              for field in dataclasses.fields(cls)}
    listed = {line.split()[0] for line in shown if line.startswith("  ")}
    # A section that is always there is listed by its own fields.
    assert all(field in listed or any(path.startswith(field + ".") for path in listed) for field in fields)
    assert "train.loss_weights.gamma" in listed


def test_the_smoke_preset_is_the_quick_one_cut_down():
    smoke, quick = get_config("smoke"), get_config("quick")
    assert smoke.model == dataclasses.replace(quick.model, uv_resolution=32)
    same = ("learning_rate", "finetune_learning_rate", "rollout", "perturbation_sigma", "loss_weights")
    assert all(getattr(smoke.train, name) == getattr(quick.train, name) for name in same)
    assert smoke.train.total_steps < quick.train.total_steps and smoke.evaluation.horizon == 4
    assert quick.data.sequences is None and len(smoke.data.sequences) == 4


def test_the_synthetic_sequences_are_named_and_keep_the_held_out_ones():
    wanted = "shake_hips, chicken_wings,running_on_spot,one_leg_jump"
    settings = parse_overrides([f"data.sequences={wanted}"])
    assert settings == {"data": {"sequences": ("shake_hips", "chicken_wings", "running_on_spot", "one_leg_jump")}}
    assert get_config("smoke", settings).data.sequences == settings["data"]["sequences"]
    with pytest.raises(ValueError, match="running_on_spot, one_leg_jump missing"):
        get_config("smoke", parse_overrides(["data.sequences=jumping_jacks,chicken_wings"]))
    with pytest.raises(ValueError, match="unknown DFaust sequence.s. jumping_jack;"):
        get_config("smoke", parse_overrides(["data.sequences=jumping_jack,chicken_wings,running_on_spot,one_leg_jump"]))
    recorded = get_config("smoke").to_json()
    assert configs.config_from_json(recorded).data.sequences == get_config("smoke").data.sequences
    assert stale(recorded, get_config("smoke", settings).to_json(), ["data"]) != []


def test_stale_names_the_differing_fields_of_the_given_sections_only():
    old = get_config("quick").to_json()
    new = get_config("quick", parse_overrides(["data.points=100", "evaluation.every=10"])).to_json()
    assert stale(old, old, ("data", "model", "train", "evaluation")) == []
    assert stale(old, new, ("data",)) == ["data.points: 4096 there, 100 now"]
    assert stale(old, new, ("data", "evaluation")) == ["data.points: 4096 there, 100 now",
                                                       "evaluation.every: 20 there, 10 now"]
    assert stale(old, new, ("model", "train")) == []
    # A dotted path picks one field; ignore leaves fields out of a section.
    assert stale(old, new, ("data.frames", "evaluation")) == ["evaluation.every: 20 there, 10 now"]
    assert stale(old, new, ("data", "evaluation"), ignore=("evaluation.every",)) == ["data.points: 4096 there, 100 now"]
    # A field the record lacks in a section it holds was added since: not a difference; one
    # that is gone now, or a whole section the record lacks, is.
    assert stale({"a": {"b": 1}}, {"a": {"b": 1, "c": 2}}, ("a",)) == []
    assert stale({"a": {"b": 1, "c": 2}}, {"a": {"b": 1}}, ("a",)) == ["a.c: 2 there, None now"]
    assert stale({}, {"a": {"b": 1}}, ("a",)) == ["a.b: None there, 1 now"]
