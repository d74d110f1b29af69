"""`python -m experiments.dfaust`: the DFaust experiment, from raw files to the paper's table.

Stages: 4D data -> preprocessing -> training (one run per method) -> evaluation (the paper's
rollout protocol on the interpolation and extrapolation sets) -> report; the evaluations run
beside the trainings, each method's once it is trained (--serial: one stage at a time). With no --data-root
the built-in synthetic subject 90001 is generated under --out; with --data-root a real
DFaust/AMASS tree is read in place. The configuration is a preset (--preset smoke is a first
run in minutes) with any field overridden by --set section.field=value (--help lists them).
Every stage whose outputs exist is skipped on a re-run; --resume continues an interrupted
training. Each artefact (data, cache, run, evaluation) is made from parts of the
configuration (`INPUTS`): a re-run whose configuration differs in those parts is refused,
naming the fields, and --force remakes exactly those artefacts. OUT holds:

    experiment.json            the configuration, and what each artefact was made from
    data/, cache-<preset>/     the synthetic subject (if generated) and the preprocessing cache
    train/<method>/            training runs (python -m autoavatar_jax.train layout)
    eval/<method>.json         per-method scores; eval/<method>-meshes.npz meshes for renders
    eval/body.json, hold.json  the untrained rows' scores (the untrained Pose and Ours with the body prior)
    results.json, results.md   both sets, both metrics, rows keyed by method id (ours, pose_dpose,
                               pose, pose_tcn, body, hold) with their labels and additions, the
                               paper's numbers beside
    error_vs_rollout.png       errors against rollout length
    renders/                   predicted vs scan PNGs, a GIF of one extrapolation rollout per method
    timings.json               wall time of every stage
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import threading
import time
import warnings
from concurrent.futures import Future
from pathlib import Path

import numpy as np
from tqdm import tqdm

from autoavatar_jax import files
from autoavatar_jax.body.model import pose_body
from autoavatar_jax.configs import (
    LATENT_FITTING_FIELDS,
    TRAINED_SECTIONS,
    EvaluationConfig,
    ExperimentConfig,
    add_config_arguments,
    config_from_arguments,
    config_from_json,
    stale,
)
from autoavatar_jax.cpu import compile_for_short_runs
from autoavatar_jax.data import formats
from autoavatar_jax.data.cache import MANIFEST, Cache
from autoavatar_jax.data.prepare import prepare_cache
from autoavatar_jax.data.synthetic4d import SUBJECT as SYNTHETIC_SUBJECT
from autoavatar_jax.data.synthetic4d import generate_subject
from autoavatar_jax.evaluate import (
    UNTRAINED,
    ScanFractions,
    count_records,
    evaluate_ranges,
    summarise,
    training_frames_mm,
    untrained_config,
    volume_change_vertices,
)
from autoavatar_jax.host import keep_freed_host_memory
from autoavatar_jax.metrics import cube_offsets
from autoavatar_jax.model.autoavatar import METHODS
from autoavatar_jax.model.latent import LATENT_METHODS
from autoavatar_jax.runs import RunDir, load_run, untrained_avatar
from autoavatar_jax.sharding import data_mesh
from autoavatar_jax.train import train
from experiments import report

DEFAULT_METHODS = ("ours", "pose_dpose", "pose")
# `--methods table1`: every method of the paper's Table 1.
TABLE_1_METHODS = ("ours", "l_embed", "g_embed", "pose_dpose", "pose_tcn", "pose")
NUM_STAGES = 5
# Starts an evaluation scores at a time when no training runs beside it: on 2 cores, 8
# meshes take 9.1 s one after the other and 6.4 s two at a time (docs/experiments.md).
ALONE_WORKERS = 2
RECORD = "experiment.json"


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog="python -m experiments.dfaust", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-root", type=Path, default=None,
                        help="a DFaust/AMASS tree (default: the built-in synthetic subject)")
    parser.add_argument("--subject", type=str, default=None, help="subject id (default: 90001 or the only one)")
    parser.add_argument("--methods", type=str, default=",".join(DEFAULT_METHODS),
                        help=f"comma-separated, from {', '.join(METHODS)}; or table1, all of the paper's "
                             "Table 1")
    parser.add_argument("--out", type=Path, default=None, help="run directory (default runs/dfaust-<subject>)")
    parser.add_argument("--resume", action="store_true", help="continue interrupted trainings")
    parser.add_argument("--force", action="store_true",
                        help="use an --out made with another configuration, remaking exactly what the change "
                             "makes stale (an evaluation setting keeps the trainings)")
    parser.add_argument("--devices", type=int, default=None,
                        help="devices to train and evaluate on (default: every visible one)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--serial", action="store_true",
                        help="one stage at a time (by default the evaluations run beside the trainings, each "
                             "method's once it is trained: every stage's time then includes the other's share "
                             "of the machine)")
    add_config_arguments(parser)
    return parser.parse_args(argv)


def main(argv=None) -> int:
    keep_freed_host_memory()  # before jax's backend starts its threads (autoavatar_jax.host)
    args = parse_args(argv)
    if args.preset == "smoke":
        compile_for_short_runs()  # before jax's backend starts (autoavatar_jax.cpu)
    try:
        return run(args)
    except (ValueError, OSError) as error:
        print(f"error: {files.describe_error(error)}", file=sys.stderr)
        return 2


def _methods(text: str) -> list[str]:
    if text.strip() == "table1":
        return list(TABLE_1_METHODS)
    methods = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise ValueError(f"unknown method(s) {', '.join(unknown) or '(none given)'}; "
                         f"valid methods: {', '.join(METHODS)}")
    return list(dict.fromkeys(methods))


def _subject(args) -> str:
    if args.data_root is None:
        if args.subject not in (None, SYNTHETIC_SUBJECT):
            raise ValueError(f"unknown subject {args.subject!r}: without --data-root the only subject is the "
                             f"synthetic {SYNTHETIC_SUBJECT}")
        return SYNTHETIC_SUBJECT
    subjects = formats.list_subjects(args.data_root)
    if args.subject is None:
        if len(subjects) != 1:
            raise ValueError(f"--subject is needed: {args.data_root} holds subjects {', '.join(subjects)}")
        return subjects[0]
    if args.subject not in subjects:
        raise ValueError(f"unknown subject {args.subject!r}; {args.data_root} holds {', '.join(subjects) or 'none'}")
    return args.subject


def _record(subject: str, data_root: Path | None, config: ExperimentConfig) -> dict:
    """The inputs of an artefact of this experiment: the subject, where its data is, the whole
    configuration (`INPUTS` says which parts each artefact reads)."""
    return {"subject": subject, "data_root": None if data_root is None else str(data_root.absolute()),
            "config": config.to_json()}


# What each kind of artefact in OUT is made from, as paths into its record (`_record`): the
# one staleness rule (`configs.stale`) compares these, and --force remakes what differs.
_WHERE = ("subject", "data_root")
_TRAINED = tuple(f"config.{section}" for section in TRAINED_SECTIONS)
_SCORING = tuple(f"config.evaluation.{field.name}" for field in dataclasses.fields(EvaluationConfig)
                 if field.name not in LATENT_FITTING_FIELDS)
INPUTS = {
    "data": (*_WHERE, "config.data.frames", "config.data.sequences"),
    "cache": (*_WHERE, "config.data", "config.model.h_min", "config.model.h_max"),
    "train": (*_WHERE, *_TRAINED),
    "eval": (*_WHERE, *_TRAINED, *_SCORING),
    "latent_eval": (*_WHERE, *_TRAINED, "config.evaluation"),
    # An untrained row reads the training section for its seed only.
    "untrained": (*_WHERE, "config.data", "config.model", "config.train.seed", *_SCORING),
}


def artefacts(subject: str, data_root: Path | None, config: ExperimentConfig, methods) -> dict[str, tuple]:
    """Every artefact the experiment makes in OUT, by its path there: (kind in `INPUTS`, the
    record of what it is made from, its timings.json entry)."""
    made = {}
    if data_root is None:
        made["data"] = ("data", _record(subject, None, config), "data")
    made[f"cache-{config.preset}"] = ("cache", _record(subject, data_root, config), "preprocessing")
    for kind in UNTRAINED:
        made[f"eval/{kind}"] = ("untrained", _record(subject, data_root, untrained_config(kind, config)),
                                f"evaluation {kind}")
    for method in methods:
        record = _record(subject, data_root, config.with_method(method))
        made[f"train/{method}"] = ("train", record, f"training {method}")
        kind = "latent_eval" if method in LATENT_METHODS else "eval"
        made[f"eval/{method}"] = (kind, record, f"evaluation {method}")
    return made


def _paths(out: Path, name: str) -> list[Path]:
    """The files and folders of one artefact: an evaluation is its scores, kept meshes and GIF."""
    if name.startswith("eval/"):
        row = name.removeprefix("eval/")
        return [out / f"{name}.json", out / f"{name}-meshes.npz", out / "renders" / f"rollout_{row}.gif"]
    return [out / name]


def stale_artefacts(out: Path, made: dict, methods) -> dict[str, list[str]]:
    """The artefacts of OUT that are not what `made` (`artefacts`) asks for, each with what
    differs (`configs.stale`) from the record OUT/experiment.json keeps of what it was made
    from. An experiment.json written before those records were kept stands for all of them:
    its configuration is what each artefact was made from."""
    path = out / RECORD
    if not path.exists():
        return {}
    recorded = files.read_json(path)
    ledger = recorded.get("artefacts")
    if ledger is None:
        try:
            old = config_from_json(recorded["config"])
        except (KeyError, ValueError) as error:
            reason = f"{path} is of an older version than this one can compare ({error})"
            return {name: [reason] for name in made if any(p.exists() for p in _paths(out, name))}
        root = recorded.get("data_root")
        ledger = {name: entry[1] for name, entry in
                  artefacts(recorded.get("subject"), root and Path(root), old, methods).items()}
    found = {}
    for name, (kind, wanted, _) in made.items():
        if any(p.exists() for p in _paths(out, name)):
            differences = stale(ledger.get(name, {}), wanted, INPUTS[kind])
            if differences:
                found[name] = differences
    return found


def _refuse_or_remove(out: Path, found: dict, made: dict, force: bool) -> None:
    """Refuses stale artefacts (`stale_artefacts`) unless force, which deletes exactly those
    and their timings, keeping the rest."""
    if not found:
        return
    names = ", ".join(found)
    if not force:
        differences = sorted({d for listed in found.values() for d in listed})
        raise ValueError(f"{out} holds an experiment with another configuration ({'; '.join(differences)}); "
                         f"pass --force to remake {names} there (the rest is kept), or choose another --out")
    for name in found:
        for path in _paths(out, name):
            if path.is_dir():
                shutil.rmtree(path)
            else:
                path.unlink(missing_ok=True)
    timings_path = out / "timings.json"
    if timings_path.exists():
        dropped = {made[name][2] for name in found}
        files.write_json(timings_path, {stage: seconds for stage, seconds in files.read_json(timings_path).items()
                                        if stage not in dropped})
    print(f"--force: another configuration; removed {names} from {out}", flush=True)


def _write_record(out: Path, record: dict, made: dict) -> None:
    """OUT/experiment.json: the experiment's record, and under "artefacts" what each artefact
    was made from. Once the stale ones are gone, every artefact this run keeps or makes is
    (or is about to be) made from its record in `made`; other entries (methods not run now)
    are kept."""
    path = out / RECORD
    previous = files.read_json(path).get("artefacts", {}) if path.exists() else {}
    files.write_json(path, {**record, "artefacts": {**previous, **{name: entry[1] for name, entry in made.items()}}})


def run(args) -> int:
    """Runs every stage for parsed arguments; returns the exit status."""
    methods = _methods(args.methods)
    subject = _subject(args)
    config = config_from_arguments(args)
    if args.data_root is not None:
        formats.list_sequences(args.data_root, subject)
    out = args.out or Path("runs") / f"dfaust-{subject}"
    with files.owned_directory(out):
        return _run_owned(args, out, methods, subject, config)


def _run_owned(args, out: Path, methods: list[str], subject: str, config: ExperimentConfig) -> int:
    made = artefacts(subject, args.data_root, config, methods)
    _refuse_or_remove(out, stale_artefacts(out, made, methods), made, args.force)
    record = _record(subject, args.data_root, config)
    _write_record(out, record, made)
    show = not args.quiet
    timings_path = out / "timings.json"
    timings = files.read_json(timings_path) if timings_path.exists() else {}

    timings_lock = threading.Lock()

    def timed(stage: str, started: float, skipped_if_done: bool = False) -> None:
        # Data and preprocessing check their own outputs and return at once when they exist:
        # the time that counts is the one of the run that made them.
        with timings_lock:
            if skipped_if_done and stage in timings:
                return
            timings[stage] = round(time.perf_counter() - started, 2)
            files.write_json(timings_path, timings)

    started = time.perf_counter()
    if args.data_root is None:
        data_root = out / "data"
        print(f"[1/{NUM_STAGES}] 4D data: synthetic subject {subject} in {data_root}", flush=True)
        summary = generate_subject(data_root, frames=config.data.frames, sequences=config.data.sequences,
                                   show_progress=show)
        for name, s in summary["sequences"].items():
            print(f"      {name:22s} {s['frames']:4d} frames, soft tissue peak {s['dynamic_peak_mm']:4.1f} mm")
    else:
        data_root = args.data_root
        print(f"[1/{NUM_STAGES}] 4D data: reading subject {subject} from {data_root}", flush=True)
    timed("data", started, skipped_if_done=True)

    started = time.perf_counter()
    cache_dir = out / f"cache-{config.preset}"
    print(f"[2/{NUM_STAGES}] preprocessing into {cache_dir}", flush=True)
    # A cache still here is current: the staleness check above removed it otherwise.
    if not (cache_dir / MANIFEST).is_file():
        prepare_cache(data_root, subject, cache_dir, config, show_progress=show)
    cache = Cache(cache_dir)
    frames = sum(s["frames"] for s in cache.sequences.values())
    print(f"      {len(cache.sequences)} sequences, {frames} frames")
    timed("preprocessing", started, skipped_if_done=True)

    # Checked for every method before any stage starts: a refusal comes at once.
    to_train = [m for m in methods if _needs_training(out / "train" / m, config.with_method(m), args.resume)]
    evaluation = config.evaluation
    registrations, skipped = cache.registrations([name for split in report.SETS for name, _, _ in cache.split(split)])
    if skipped:
        warnings.warn(f"volume-change metric skipped: {skipped}", stacklevel=1)
    scan_fractions = None
    if registrations is not None:
        offsets = cube_offsets(evaluation.seed, evaluation.cube_points, evaluation.cube_size)
        scan_fractions = ScanFractions(cache, registrations, offsets, volume_change_vertices(cache.body()))

    def train_method(method: str) -> None:
        started = time.perf_counter()
        _say(f"[3/{NUM_STAGES}] training {method}")
        if method not in to_train:
            _say(f"      finished before ({config.train.total_steps} steps): {out / 'train' / method}")
            return
        state = train(cache, out / "train" / method, config.with_method(method), resume=args.resume,
                      show_progress=show, devices=args.devices)
        _say(f"      {int(state.step)} steps, {int(state.nonfinite)} non-finite skipped")
        timed(f"training {method}", started)

    def evaluate_row(row: str, alone: bool) -> None:
        path = out / "eval" / f"{row}.json"
        if path.exists():
            _say(f"[4/{NUM_STAGES}] evaluating {row}: done before, {path}")
            return
        started = time.perf_counter()
        _say(f"[4/{NUM_STAGES}] evaluating {row}" + (" (untrained)" if row in UNTRAINED else ""))
        # With no training beside it, an evaluation scores two starts at a time.
        workers = ALONE_WORKERS if alone else 1
        if row in UNTRAINED:
            _evaluate_untrained(cache, out, config, row, scan_fractions, show, args.devices, workers)
        else:
            _evaluate_method(cache, out, config.with_method(row), scan_fractions, show, args.devices, workers)
        timed(f"evaluation {row}", started)

    if args.serial:
        for method in methods:
            train_method(method)
        for row in (*UNTRAINED, *methods):
            evaluate_row(row, alone=True)
    else:
        train_beside_evaluation(methods, train_method, evaluate_row)

    started = time.perf_counter()
    print(f"[5/{NUM_STAGES}] report", flush=True)
    ids = (*UNTRAINED, *methods)
    configs = {kind: untrained_config(kind, config) for kind in UNTRAINED} | {m: config.with_method(m) for m in methods}
    results = {name: {} for name in report.SETS}
    for method in ids:
        scores = files.read_json(out / "eval" / f"{method}.json")
        row = {"label": report.LABELS[method], "additions": report.row_additions(configs[method].model)}
        for name in report.SETS:
            results[name][method] = {**row, **scores[name]}
    _render(cache, out, methods, evaluation)
    timed("report", started)
    report_settings = {"subject": subject, "preset": config.preset, "data_root": record["data_root"],
                       "evaluation": record["config"]["evaluation"], "config": record["config"], "methods": methods,
                       "volume_change_skipped": skipped, "timings": timings}
    report.write_results(out, results, report_settings)
    print((out / "results.md").read_text())
    print(f"results in {out / 'results.md'}, {out / 'results.json'}, {out / 'error_vs_rollout.png'}, {out / 'renders'}")
    return 0


def _say(line: str) -> None:
    """One line of progress, written in one piece: the training thread writes beside this one."""
    print(line + "\n", end="", flush=True)


def train_beside_evaluation(methods, train_method, evaluate_row) -> None:
    """Trains `methods` in order in a thread of their own while this one evaluates the
    untrained rows and then each method as soon as its training is done, evaluate_row(row,
    alone) told whether the trainings are all done when it starts. Neither stage alone
    keeps every core busy all the time (meshing and scoring run numpy and trimesh on one), so
    side by side they finish sooner, with the same results: every computation is the
    one it is run alone. A training's error is raised here, where its evaluation waits for it;
    an evaluation's ends the run, leaving the training thread's run to --resume."""
    trained = {method: Future() for method in methods}

    def train_all() -> None:
        for index, method in enumerate(methods):
            try:
                train_method(method)
            except BaseException as error:
                for later in methods[index:]:
                    trained[later].set_exception(error)
                return
            trained[method].set_result(None)

    threading.Thread(target=train_all, name="training", daemon=True).start()
    alone = lambda: all(future.done() for future in trained.values())  # noqa: E731
    for row in UNTRAINED:
        evaluate_row(row, alone())
    for method in methods:
        trained[method].result()
        evaluate_row(method, alone())


def _needs_training(run_dir: Path, config: ExperimentConfig, resume: bool) -> bool:
    """Whether a method's run is still to train (not finished); a run stopped part way is
    refused without resume."""
    run = RunDir(run_dir)
    if not run.exists():
        return True
    step = run.latest_step()
    if step == config.train.total_steps:
        return False
    if not resume:
        raise ValueError(f"the training of {config.model.method} in {run_dir} stopped at step {step} of "
                         f"{config.train.total_steps}; pass --resume to continue it")
    return True


def _evaluate_method(cache: Cache, out: Path, config: ExperimentConfig, scan_fractions, show: bool,
                     devices: int | None = None, workers: int = 1) -> None:
    """Scores one trained method on both sets (`_evaluate_avatar`)."""
    run_dir = out / "train" / config.model.method
    avatar, trained = load_run(run_dir, cache)
    # The run records the evaluation settings it was trained beside; this experiment's apply.
    differences = stale(trained.to_json(), config.to_json(), TRAINED_SECTIONS)
    if differences:
        raise ValueError(f"{run_dir} was trained with another configuration than this experiment's "
                         f"({'; '.join(differences)}); pass --force to start over")
    _evaluate_avatar(cache, out, config.model.method, avatar, config.evaluation, scan_fractions, show, devices,
                     workers=workers)


def _evaluate_untrained(cache: Cache, out: Path, config: ExperimentConfig, kind: str, scan_fractions, show: bool,
                        devices: int | None = None, workers: int = 1) -> None:
    """Scores an untrained row (`evaluate.UNTRAINED`) on both sets, keeping no meshes."""
    avatar = untrained_avatar(cache, untrained_config(kind, config))
    _evaluate_avatar(cache, out, kind, avatar, config.evaluation, scan_fractions, show, devices, keep_meshes=False,
                     workers=workers)


def _evaluate_avatar(cache: Cache, out: Path, row: str, avatar, evaluation, scan_fractions, show: bool,
                     devices: int | None = None, keep_meshes: bool = True, workers: int = 1) -> None:
    """Scores an avatar on both sets, `workers` starts at a time (`evaluate_ranges`); writes
    eval/<row>.json and, with keep_meshes, the meshes of the renders: the first start of
    every sequence at the reported steps, and every step of the first extrapolation start
    (the GIF), all from the evaluation's own rollouts."""
    mesh = data_mesh(devices)
    gif_name = _gif_sequence(cache)
    every_step = tuple(range(1, evaluation.horizon + 1))
    ranges = {split: cache.split(split) for split in report.SETS}
    total = sum(count_records(cache, split, avatar.config, evaluation) for split in report.SETS)
    if keep_meshes:
        total += len(every_step) - len(evaluation.steps)
    records = {split: [] for split in report.SETS}
    meshes = []
    with tqdm(total=total, desc=row, unit="mesh", disable=not show) as bar:
        # Both sets' starts in one rollout: one compilation, no padding between sequences.
        for record in evaluate_ranges(avatar, cache, [r for split in report.SETS for r in ranges[split]],
                                      evaluation, scan_fractions,
                                      keep_mesh=lambda name, start_index, step: keep_meshes and start_index == 0,
                                      extra_steps={gif_name: every_step} if keep_meshes else {},
                                      progress=bar, mesh=mesh, workers=workers):
            split = next(split for split in report.SETS for name, first, stop in ranges[split]
                         if name == record.sequence and first <= record.start < stop)
            records[split].append(record)
            if record.mesh is not None:
                meshes.append(report.MeshRecord(split, record.sequence, record.start, record.step,
                                                record.mesh.vertices, record.mesh.faces))
    scores = {split: summarise(records[split], evaluation) for split in report.SETS}
    if avatar.config.uses_latents:
        # What the fitted histories are held to: the training frames' own reconstruction.
        reference = training_frames_mm(avatar, cache, evaluation)
        for split in scores:
            scores[split]["training_fit_mm"] = reference
    if keep_meshes:
        report.save_meshes(out / "eval" / f"{row}-meshes.npz", meshes)
        # Here rather than in the report: beside a training this is off the run's critical path.
        _render_gif(cache, out / "renders", row, meshes, evaluation)
    files.write_json(out / "eval" / f"{row}.json", scores)


def _gif_sequence(cache: Cache) -> str:
    """The sequence whose first rollout is shown as a GIF: the first extrapolation one."""
    return cache.split("extrapolation")[0][0]


def _fitted_body(cache: Cache, name: str, t: int):
    """The fitted body's mesh, vertices (N,3) and faces (F,3), at frame t of a sequence."""
    body = cache.body()
    return pose_body(body, np.asarray(cache.array(name, "poses")[t : t + 1]))[0][0], np.asarray(body.faces)


def _render_gif(cache: Cache, renders: Path, method: str, meshes, evaluation) -> None:
    """renders/rollout_<method>.gif from a method's kept meshes (`report.MeshRecord`s): every
    step of the first extrapolation start beside its scans, if all were kept."""
    gif_name = _gif_sequence(cache)
    gif = sorted((m for m in meshes if (m.split, m.sequence) == ("extrapolation", gif_name)),
                 key=lambda m: m.step)
    if len(gif) < evaluation.horizon:
        return
    frames = [m.start + m.step - 1 for m in gif]
    renders.mkdir(parents=True, exist_ok=True)
    report.render_rollout_gif(renders / f"rollout_{method}.gif", [(m.vertices, m.faces) for m in gif],
                              [cache.scan(gif_name, t) for t in frames],
                              [_fitted_body(cache, gif_name, t) for t in frames])


def _render(cache: Cache, out: Path, methods, evaluation) -> None:
    """renders/<set>_<sequence>_frame<t>_step<s>.png for the first start's reported steps, made
    again from the evaluations' meshes, each method's panel named by its label
    (`report.LABELS`), beside renders/rollout_<method>.gif, each evaluation's own (made here
    from its meshes where it is missing)."""
    meshes = {method: report.load_meshes(out / "eval" / f"{method}-meshes.npz") for method in methods}
    renders = out / "renders"
    renders.mkdir(parents=True, exist_ok=True)
    # Renders of an earlier evaluation's steps or methods would be shown beside these.
    gifs = {f"rollout_{method}.gif" for method in methods}
    for path in renders.iterdir():
        if path.name not in gifs:
            path.unlink() if path.is_file() else shutil.rmtree(path)

    keys = sorted({key for kept in meshes.values() for key in kept})
    shown_steps = {evaluation.steps[0], evaluation.steps[len(evaluation.steps) // 2], evaluation.steps[-1]}
    for key in keys:
        split, name, start, step = key
        if step not in shown_steps:
            continue
        t = start + step - 1
        predictions = {report.LABELS[m]: (meshes[m][key].vertices, meshes[m][key].faces)
                       for m in methods if key in meshes[m]}
        report.render_comparison(renders / f"{split}_{name}_frame{t:04d}_step{step:02d}.png", cache.scan(name, t),
                                 predictions, _fitted_body(cache, name, t), f"{name} frame {t}, rollout step {step}")
    for method in methods:
        if not (renders / f"rollout_{method}.gif").is_file():
            _render_gif(cache, renders, method, meshes[method].values(), evaluation)


if __name__ == "__main__":
    sys.exit(main())
