"""`python -m experiments.dfaust`: the DFaust experiment, from raw files to the paper's table.

Stages: 4D data -> preprocessing -> training -> evaluation -> report. With no --data-root
the built-in synthetic subject 90001 is generated under --out (once; a re-run reuses it);
with --data-root a real DFaust/AMASS tree is read in place. Training, evaluation and the
report are announced and skipped until they exist.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from autoavatar_jax.data import formats
from autoavatar_jax.data.prepare import prepare_cache
from autoavatar_jax.data.synthetic4d import SUBJECT as SYNTHETIC_SUBJECT
from autoavatar_jax.data.synthetic4d import generate_subject

PENDING_STAGES = ("training", "evaluation", "report")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(prog="python -m experiments.dfaust", description=__doc__)
    parser.add_argument("--data-root", type=Path, default=None,
                        help=f"a DFaust/AMASS tree:\n{formats.LAYOUT}\n(default: the synthetic subject)")
    parser.add_argument("--subject", type=str, default=None, help="subject id (default: 90001 or the only one)")
    parser.add_argument("--preset", choices=("quick", "paper"), default="quick")
    parser.add_argument("--out", type=Path, default=None, help="run directory (default runs/dfaust-<subject>)")
    parser.add_argument("--frames", type=int, default=None, help="cap synthetic sequences at N frames")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        return run(args)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


def run(args) -> int:
    """Runs every stage for parsed arguments; returns the exit status."""
    subject = args.subject or (SYNTHETIC_SUBJECT if args.data_root is None else None)
    if subject is None:
        subjects = formats.list_subjects(args.data_root)
        if len(subjects) != 1:
            raise SystemExit(f"--subject is needed: {args.data_root} holds subjects {', '.join(subjects)}")
        subject = subjects[0]
    out = args.out or Path("runs") / f"dfaust-{subject}"
    timings = {}

    started = time.perf_counter()
    if args.data_root is None:
        data_root = out / "data"
        print(f"[1/5] 4D data: synthetic subject {subject} in {data_root}", flush=True)
        summary = generate_subject(data_root, frames=args.frames)
        for name, s in summary["sequences"].items():
            print(f"      {name:22s} {s['frames']:4d} frames, soft tissue peak {s['dynamic_peak_mm']:4.1f} mm")
    else:
        data_root = args.data_root
        print(f"[1/5] 4D data: reading subject {subject} from {data_root}", flush=True)
        formats.list_sequences(data_root, subject)
    timings["data_seconds"] = round(time.perf_counter() - started, 2)

    started = time.perf_counter()
    cache = out / f"cache-{args.preset}"
    print(f"[2/5] preprocessing into {cache}", flush=True)
    manifest = prepare_cache(data_root, subject, cache, preset=args.preset)
    frames = sum(s["frames"] for s in manifest["sequences"].values())
    print(f"      {len(manifest['sequences'])} sequences, {frames} frames")
    timings["preprocessing_seconds"] = round(time.perf_counter() - started, 2)

    for number, stage in enumerate(PENDING_STAGES, start=3):
        print(f"[{number}/5] {stage}: not implemented yet, skipped")
    (out / "timings.json").write_text(json.dumps(timings, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
