"""python -m autoavatar_jax.official import CHECKPOINT --smpl-dir DIR --out RUN
python -m autoavatar_jax.official export RUN --out FILE.pth

import: the authors' dyn_net_*.pth as a run directory (`importer.import_checkpoint`);
export: a run's network (method 'ours', the paper's model) as the original's state_dict."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from autoavatar_jax import files
from autoavatar_jax.official.importer import import_checkpoint
from autoavatar_jax.official.network import from_params
from autoavatar_jax.official.pth import save_state_dict


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m autoavatar_jax.official", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    imported = commands.add_parser("import", help="the authors' checkpoint as a run directory")
    imported.add_argument("checkpoint", type=Path, help="dyn_net_*.pth, the original DynNet's state_dict")
    imported.add_argument("--out", type=Path, required=True, help="the run directory to write")
    imported.add_argument("--smpl-dir", type=Path, default=None,
                          help="folder of the SMPL model file and UV template OBJ, read where the checkpoint "
                               "lacks its own SMPL or UV buffers")
    imported.add_argument("--gender", default=None, help="which SMPL model of --smpl-dir (male, female, neutral)")
    imported.add_argument("--cache", type=Path, default=None,
                          help="a prepared cache of the checkpoint's subject to record the run against "
                               "(default: a body-only cache inside the run)")
    imported.add_argument("--observers", type=Path, default=None,
                          help="the original's smpl_resample_idxs.npz (default: farthest-point observers)")
    exported = commands.add_parser("export", help="a run's network as the original's state_dict")
    exported.add_argument("run", type=Path, help="a finished run of 'ours' without additions")
    exported.add_argument("--out", type=Path, required=True, help="the .pth file to write")
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "import":
            run = import_checkpoint(args.checkpoint, args.out, smpl_dir=args.smpl_dir, cache=args.cache,
                                    observers=args.observers, gender=args.gender)
            print(f"wrote {run}: open it with autoavatar_jax.runs.load_run, experiments.animate --run {run}")
        else:
            from autoavatar_jax.runs import load_run

            avatar, config = load_run(args.run)
            if config.model.method != "ours" or config.model.additions is not None:
                raise ValueError(f"{args.run} is a run of {config.model.method!r} with additions "
                                 f"{config.model.additions}; the original network is the paper's 'ours'")
            save_state_dict(from_params(avatar.params), args.out)
            print(f"wrote {args.out}")
    except (FileNotFoundError, ValueError) as error:
        print(f"error: {files.describe_error(error)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
