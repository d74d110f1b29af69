"""`python -m experiments.dfaust`: the DFaust experiment, from raw files to the paper's table.

Stages: 4D data -> preprocessing -> training (one run per method) -> evaluation (the paper's
rollout protocol on the interpolation and extrapolation sets) -> report. With no --data-root
the built-in synthetic subject 90001 is generated under --out; with --data-root a real
DFaust/AMASS tree is read in place. Every stage whose outputs exist is skipped on a re-run;
--resume continues an interrupted training. OUT holds:

    experiment.json            the configuration (a re-run with another one is refused; --force
                               remakes what the change makes stale)
    data/, cache-<preset>/     the synthetic subject (if generated) and the preprocessing cache
    train/<method>/            training runs (python -m autoavatar_jax.train layout)
    eval/<method>.json         per-method scores; eval/<method>-meshes.npz meshes for renders
    eval/body.json, hold.json  the untrained rows' scores (the untrained Pose and Ours with the body prior)
    results.json, results.md   both sets, both metrics, the paper's numbers labelled beside
    error_vs_rollout.png       errors against rollout length
    renders/                   predicted vs scan PNGs, a GIF of one extrapolation rollout per method
    timings.json               wall time of every stage
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from autoavatar_jax import files
from autoavatar_jax.body.model import pose_body
from autoavatar_jax.configs import ExperimentConfig, changed_fields, get_config, record_differences, trained_part
from autoavatar_jax.data import formats
from autoavatar_jax.data.cache import Cache
from autoavatar_jax.data.prepare import prepare_cache
from autoavatar_jax.data.synthetic4d import SUBJECT as SYNTHETIC_SUBJECT
from autoavatar_jax.data.synthetic4d import generate_subject
from autoavatar_jax.evaluate import (
    UNTRAINED,
    ScanFractions,
    count_records,
    evaluate_sequence,
    summarise,
    untrained_config,
)
from autoavatar_jax.host import keep_freed_host_memory
from autoavatar_jax.metrics import cube_offsets
from autoavatar_jax.model.autoavatar import METHODS
from autoavatar_jax.runs import RunDir, load_run, untrained_avatar
from autoavatar_jax.sharding import data_mesh
from autoavatar_jax.train import train
from experiments import report

DEFAULT_METHODS = ("ours", "pose_dpose", "pose")
NUM_STAGES = 5


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog="python -m experiments.dfaust", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-root", type=Path, default=None,
                        help="a DFaust/AMASS tree (default: the built-in synthetic subject)")
    parser.add_argument("--subject", type=str, default=None, help="subject id (default: 90001 or the only one)")
    parser.add_argument("--preset", choices=("quick", "paper"), default="quick")
    parser.add_argument("--methods", type=str, default=",".join(DEFAULT_METHODS),
                        help=f"comma-separated, from {', '.join(METHODS)}")
    parser.add_argument("--out", type=Path, default=None, help="run directory (default runs/dfaust-<subject>)")
    parser.add_argument("--resume", action="store_true", help="continue interrupted trainings")
    parser.add_argument("--force", action="store_true",
                        help="use an --out made with another configuration, remaking what the change makes "
                             "stale (an evaluation setting keeps the trainings)")
    parser.add_argument("--frames", type=int, default=None,
                        help="cap synthetic sequences at N frames (data.frames; quick 180, which gives 6 "
                             "interpolation and 7 extrapolation starts of full 30-step rollouts)")
    parser.add_argument("--stage1-steps", type=int, default=None, help="override the preset's stage 1 steps")
    parser.add_argument("--stage2-steps", type=int, default=None, help="override the preset's stage 2 steps")
    parser.add_argument("--steps", type=str, default=None,
                        help="reported rollout steps, comma-separated; the last is the horizon (default 1,2,4,8,16,30)")
    parser.add_argument("--start-every", type=int, default=None, help="frames between rollout starts (default 20)")
    parser.add_argument("--mesh-resolution", type=int, default=None,
                        help="marching-cubes cells on the longest axis (quick 128, paper 256)")
    parser.add_argument("--uv-resolution", type=int, default=None,
                        help="override the preset's UV map size (a multiple of 16)")
    parser.add_argument("--points", type=str, default=None,
                        help="override the preset's stage 1 point counts: surface,perturbed,uniform")
    parser.add_argument("--rollout-points", type=str, default=None,
                        help="override the preset's stage 2 point counts per rollout step")
    parser.add_argument("--batch", type=int, default=None,
                        help="training windows per step (default 1, the paper's), split over the devices")
    parser.add_argument("--devices", type=int, default=None,
                        help="devices to train and evaluate on (default: every visible one)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    keep_freed_host_memory()  # before jax's backend starts its threads (autoavatar_jax.host)
    args = parse_args(argv)
    try:
        return run(args)
    except (ValueError, OSError) as error:
        print(f"error: {files.describe_error(error)}", file=sys.stderr)
        return 2


def _methods(text: str) -> list[str]:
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


def experiment_config(args) -> ExperimentConfig:
    """The configuration the arguments ask for: the preset with the flags' overrides."""
    steps = None
    if args.steps is not None:
        try:
            steps = tuple(int(s) for s in args.steps.split(","))
        except ValueError:
            raise ValueError(f"--steps takes comma-separated rollout steps, e.g. 1,2,4,8; got {args.steps!r}") from None
    return get_config(
        args.preset,
        data=dict(frames=args.frames),
        model=dict(uv_resolution=args.uv_resolution),
        train=dict(stage1_steps=args.stage1_steps, stage2_steps=args.stage2_steps, batch=args.batch,
                   stage1_points=_point_counts(args.points, "--points"),
                   stage2_points=_point_counts(args.rollout_points, "--rollout-points")),
        evaluation=dict(steps=steps, every=args.start_every, mesh_resolution=args.mesh_resolution),
    )


def _record(args, subject: str, config: ExperimentConfig) -> dict:
    """What OUT/experiment.json holds: the subject, where its data is, the whole configuration
    (the methods' runs record their own)."""
    return {"subject": subject, "data_root": None if args.data_root is None else str(args.data_root.absolute()),
            "config": config.to_json()}


def _point_counts(text: str | None, flag: str) -> tuple[int, int, int] | None:
    if text is None:
        return None
    try:
        counts = [int(c) for c in text.split(",")]
    except ValueError:
        counts = []
    if len(counts) != 3 or min(counts) < 1:
        raise ValueError(f"{flag} takes three positive counts, surface,perturbed,uniform; got {text!r}")
    return tuple(counts)


# The fields of OUT/experiment.json that the synthetic data and the cache are made from: a
# change elsewhere keeps the data and preprocessing times. The generator and `prepare_cache`
# check their own records, and remake only what another setting makes stale.
DATA_FIELDS = ("subject", "data_root", "config.preset", "config.data.", "config.model.h_min", "config.model.h_max")


def _trained_record(record: dict) -> dict:
    return {**record, "config": trained_part(record.get("config", {}))}


def stale_outputs(old: dict, new: dict) -> tuple[str, ...]:
    """The entries of OUT (train, eval, renders) that recording `new` over `old` (experiment.json
    records) makes stale: the scores and renders when anything differs, the trainings too when
    a part that training reads differs (`configs.trained_part`)."""
    if old == new:
        return ()
    if _trained_record(old) == _trained_record(new):
        return ("eval", "renders")
    return ("train", "eval", "renders")


def _claim(out: Path, record: dict, force: bool) -> None:
    """Records the configuration in OUT/experiment.json; refuses another one unless force,
    which deletes what the changed fields make stale (`stale_outputs`) and keeps the rest: a
    new evaluation setting keeps the trainings, and the data and the cache are left to check
    themselves."""
    path = out / "experiment.json"
    if path.exists():
        old = files.read_json(path)
        changed = changed_fields(old, record)
        stale = stale_outputs(old, record)
        data_changed = any(key.startswith(DATA_FIELDS) for key in changed)
        if stale and not force:
            differences = record_differences(old, record)
            raise ValueError(f"{out} holds an experiment with another configuration ({'; '.join(differences)}); "
                             f"pass --force to remake {', '.join(stale)} there (the rest is kept), "
                             "or choose another --out")
        if stale:
            if any(key in ("subject", "data_root") for key in changed):
                stale += ("data",)
            for name in stale:
                shutil.rmtree(out / name, ignore_errors=True)
            # A cache of another preset is one this experiment no longer reads.
            for other in out.glob("cache-*"):
                if other.name != f"cache-{record['config']['preset']}":
                    shutil.rmtree(other, ignore_errors=True)
            print(f"--force: another configuration ({', '.join(changed)}); removed {', '.join(stale)} from {out}",
                  flush=True)
            timings_path = out / "timings.json"
            if timings_path.exists():
                kept = {stage: seconds for stage, seconds in files.read_json(timings_path).items()
                        if not _stale_timing(stage, stale, data_changed)}
                files.write_json(timings_path, kept)
    files.write_json(path, record)


def _stale_timing(stage: str, stale: tuple, data_changed: bool) -> bool:
    """Whether a timings.json entry belongs to a stage that will run again."""
    if stage in ("data", "preprocessing"):
        return data_changed
    if stage.startswith("training "):
        return "train" in stale
    return "eval" in stale


def run(args) -> int:
    """Runs every stage for parsed arguments; returns the exit status."""
    methods = _methods(args.methods)
    subject = _subject(args)
    config = experiment_config(args)
    if args.data_root is not None:
        formats.list_sequences(args.data_root, subject)
    out = args.out or Path("runs") / f"dfaust-{subject}"
    with files.owned_directory(out):
        return _run_owned(args, out, methods, subject, config)


def _run_owned(args, out: Path, methods: list[str], subject: str, config: ExperimentConfig) -> int:
    record = _record(args, subject, config)
    _claim(out, record, args.force)
    show = not args.quiet
    timings_path = out / "timings.json"
    timings = files.read_json(timings_path) if timings_path.exists() else {}

    def timed(stage: str, started: float, skipped_if_done: bool = False) -> None:
        # Data and preprocessing check their own outputs and return at once when they exist:
        # the time that counts is the one of the run that made them.
        if skipped_if_done and stage in timings:
            return
        timings[stage] = round(time.perf_counter() - started, 2)
        files.write_json(timings_path, timings)

    started = time.perf_counter()
    if args.data_root is None:
        data_root = out / "data"
        print(f"[1/{NUM_STAGES}] 4D data: synthetic subject {subject} in {data_root}", flush=True)
        summary = generate_subject(data_root, frames=config.data.frames, show_progress=show)
        for name, s in summary["sequences"].items():
            print(f"      {name:22s} {s['frames']:4d} frames, soft tissue peak {s['dynamic_peak_mm']:4.1f} mm")
    else:
        data_root = args.data_root
        print(f"[1/{NUM_STAGES}] 4D data: reading subject {subject} from {data_root}", flush=True)
    timed("data", started, skipped_if_done=True)

    started = time.perf_counter()
    cache_dir = out / f"cache-{args.preset}"
    print(f"[2/{NUM_STAGES}] preprocessing into {cache_dir}", flush=True)
    prepare_cache(data_root, subject, cache_dir, config, show_progress=show, force=args.force)
    cache = Cache(cache_dir)
    frames = sum(s["frames"] for s in cache.sequences.values())
    print(f"      {len(cache.sequences)} sequences, {frames} frames")
    timed("preprocessing", started, skipped_if_done=True)

    for method in methods:
        started = time.perf_counter()
        print(f"[3/{NUM_STAGES}] training {method}", flush=True)
        if _train_method(cache, out / "train" / method, config.with_method(method), args.resume, show, args.devices):
            timed(f"training {method}", started)

    evaluation = config.evaluation
    registrations, skipped = cache.registrations([name for split in report.SETS for name, _, _ in cache.split(split)])
    if skipped:
        warnings.warn(f"volume-change metric skipped: {skipped}", stacklevel=1)
    scan_fractions = None
    if registrations is not None:
        offsets = cube_offsets(evaluation.seed, evaluation.cube_points, evaluation.cube_size)
        scan_fractions = ScanFractions(cache, registrations, offsets)
    for method in (*UNTRAINED, *methods):
        path = out / "eval" / f"{method}.json"
        if path.exists():
            print(f"[4/{NUM_STAGES}] evaluating {method}: done before, {path}")
            continue
        started = time.perf_counter()
        print(f"[4/{NUM_STAGES}] evaluating {method}" + (" (untrained)" if method in UNTRAINED else ""), flush=True)
        if method in UNTRAINED:
            _evaluate_untrained(cache, out, config, method, scan_fractions, show, args.devices)
        else:
            _evaluate_method(cache, out, config.with_method(method), scan_fractions, show, args.devices)
        timed(f"evaluation {method}", started)

    started = time.perf_counter()
    print(f"[5/{NUM_STAGES}] report", flush=True)
    results = {name: {} for name in report.SETS}
    rows = {**report.UNTRAINED_NAMES, **{m: report.row_name(config.with_method(m).model) for m in methods}}
    for method, row in rows.items():
        scores = files.read_json(out / "eval" / f"{method}.json")
        for name in report.SETS:
            results[name][row] = scores[name]
    _render(cache, out, methods, evaluation, rows)
    timed("report", started)
    report_settings = {"subject": subject, "preset": config.preset, "data_root": record["data_root"],
                       "evaluation": record["config"]["evaluation"], "config": record["config"], "methods": methods,
                       "volume_change_skipped": skipped, "timings": timings}
    report.write_results(out, results, report_settings)
    print((out / "results.md").read_text())
    print(f"results in {out / 'results.md'}, {out / 'results.json'}, {out / 'error_vs_rollout.png'}, {out / 'renders'}")
    return 0


def _train_method(cache: Cache, run_dir: Path, config: ExperimentConfig, resume: bool, show: bool,
                  devices: int | None = None) -> bool:
    """Trains one method unless its run is finished; True when it trained."""
    run = RunDir(run_dir)
    if run.exists():
        step = run.latest_step()
        if step == config.train.total_steps:
            print(f"      finished before ({step} steps): {run_dir}")
            return False
        if not resume:
            raise ValueError(f"the training of {config.model.method} in {run_dir} stopped at step {step} of "
                             f"{config.train.total_steps}; pass --resume to continue it")
    state = train(cache, run_dir, config, resume=resume, show_progress=show, devices=devices)
    print(f"      {int(state.step)} steps, {int(state.nonfinite)} non-finite skipped")
    return True


def _evaluate_method(cache: Cache, out: Path, config: ExperimentConfig, scan_fractions, show: bool,
                     devices: int | None = None) -> None:
    """Scores one trained method on both sets (`_evaluate_avatar`)."""
    run_dir = out / "train" / config.model.method
    avatar, trained = load_run(run_dir, cache)
    # The run records the evaluation settings it was trained beside; this experiment's apply.
    if trained_part(trained.to_json()) != trained_part(config.to_json()):
        raise ValueError(f"{run_dir} was trained with another configuration than this experiment's; "
                         "pass --force to start over")
    _evaluate_avatar(cache, out, config.model.method, avatar, config.evaluation, scan_fractions, show, devices)


def _evaluate_untrained(cache: Cache, out: Path, config: ExperimentConfig, kind: str, scan_fractions, show: bool,
                        devices: int | None = None) -> None:
    """Scores an untrained row (`evaluate.UNTRAINED`) on both sets, keeping no meshes."""
    avatar = untrained_avatar(cache, untrained_config(kind, config))
    _evaluate_avatar(cache, out, kind, avatar, config.evaluation, scan_fractions, show, devices, keep_meshes=False)


def _evaluate_avatar(cache: Cache, out: Path, row: str, avatar, evaluation, scan_fractions, show: bool,
                     devices: int | None = None, keep_meshes: bool = True) -> None:
    """Scores an avatar on both sets; writes eval/<row>.json and, with keep_meshes, the meshes
    of the renders: the first start of every sequence at the reported steps, and every step
    of the first extrapolation start (the GIF), all from the evaluation's own rollouts."""
    mesh = data_mesh(devices)
    gif_name = _gif_sequence(cache)
    every_step = tuple(range(1, evaluation.horizon + 1))
    scores, meshes = {}, []
    for split in report.SETS:
        started = time.perf_counter()
        total = count_records(cache, split, avatar.config, evaluation)
        records = []
        with tqdm(total=total, desc=f"{row} {split}", unit="mesh", disable=not show) as bar:
            for name, first, stop in cache.split(split):
                extra = every_step if keep_meshes and (split, name) == ("extrapolation", gif_name) else ()
                if extra:
                    bar.total += len(extra) - len(evaluation.steps)
                for record in evaluate_sequence(avatar, cache, name, first, stop, evaluation, scan_fractions,
                                                keep_mesh=lambda start_index, step: keep_meshes and start_index == 0,
                                                extra_steps=extra, progress=bar, mesh=mesh):
                    records.append(record)
                    if record.mesh is not None:
                        meshes.append(report.MeshRecord(split, name, record.start, record.step,
                                                        record.mesh.vertices, record.mesh.faces))
        scores[split] = {**summarise(records, evaluation), "seconds": round(time.perf_counter() - started, 1)}
    if keep_meshes:
        report.save_meshes(out / "eval" / f"{row}-meshes.npz", meshes)
    files.write_json(out / "eval" / f"{row}.json", scores)


def _gif_sequence(cache: Cache) -> str:
    """The sequence whose first rollout is shown as a GIF: the first extrapolation one."""
    return cache.split("extrapolation")[0][0]


def _render(cache: Cache, out: Path, methods, evaluation, rows: dict) -> None:
    """renders/<set>_<sequence>_frame<t>_step<s>.png for the first start's reported steps, and
    renders/rollout_<method>.gif; rows names each method's row (`report.row_name`)."""
    body = cache.body()
    faces = np.asarray(body.faces)
    meshes = {method: report.load_meshes(out / "eval" / f"{method}-meshes.npz") for method in methods}
    renders = out / "renders"
    renders.mkdir(parents=True, exist_ok=True)

    def fitted(name, t):
        poses = cache.array(name, "poses")
        return pose_body(body, np.asarray(poses[t : t + 1]))[0][0], faces

    keys = sorted({key for kept in meshes.values() for key in kept})
    shown_steps = {evaluation.steps[0], evaluation.steps[len(evaluation.steps) // 2], evaluation.steps[-1]}
    for key in keys:
        split, name, start, step = key
        if step not in shown_steps:
            continue
        t = start + step - 1
        predictions = {rows[m]: (meshes[m][key].vertices, meshes[m][key].faces)
                       for m in methods if key in meshes[m]}
        report.render_comparison(renders / f"{split}_{name}_frame{t:04d}_step{step:02d}.png", cache.scan(name, t),
                                 predictions, fitted(name, t), f"{name} frame {t}, rollout step {step}")
    gif_name = _gif_sequence(cache)
    for method in methods:
        gif = sorted((m for m in meshes[method].values() if (m.split, m.sequence) == ("extrapolation", gif_name)),
                     key=lambda m: m.step)
        if len(gif) < evaluation.horizon:
            continue
        frames = [m.start + m.step - 1 for m in gif]
        report.render_rollout_gif(renders / f"rollout_{method}.gif", [(m.vertices, m.faces) for m in gif],
                                  [cache.scan(gif_name, t) for t in frames], [fitted(gif_name, t) for t in frames])


if __name__ == "__main__":
    sys.exit(main())
