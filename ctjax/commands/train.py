"""`ctjax train CONFIG --stage 1|2 --data DIR --out RUN`: one stage of the two-stage protocol
(``ctjax.training.stages.train_from_config``)."""

from __future__ import annotations

import argparse
import json
import sys

from ctjax import console
from ctjax.config import UPPER_BOUNDS, load_config, replace
from ctjax.errors import int_in
from ctjax.training import distributed, stages


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="experiment TOML (e.g. experiments/paper.toml)")
    p.add_argument("--stage", type=int, choices=(1, 2), default=2, help="1: VL-Tracer, 2: CE-Adapter (default 2)")
    p.add_argument("--data", required=True, help="labeled dataset directory (ctjax generate + ctjax label)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--stage1", default=None, help="stage-1 run directory (for stage 2 with the VL-Tracer proposer)")
    p.add_argument("--steps", type=int_in(1, UPPER_BOUNDS["train.steps"]), default=None,
                   help="override train.steps (stage 2) / tracer.steps (stage 1)")
    p.add_argument("--no-resume", action="store_true", help="start from scratch even if checkpoints exist")
    console.add_progress_flags(p)  # --progress / --no-progress
    p.add_argument("--quiet", action="store_true", help=argparse.SUPPRESS)  # the former spelling of --no-progress


def run(args) -> int:
    distributed.initialize_from_env()  # JAX_COORDINATOR_ADDRESS etc.: before any device is touched
    if args.quiet:
        print("ctjax train: --quiet is now --no-progress (the spelling of every verb)", file=sys.stderr)
    cfg = load_config(args.config)
    if args.steps is not None:
        cfg = replace(cfg, **{("tracer.steps" if args.stage == 1 else "train.steps"): args.steps})
    final = stages.train_from_config(cfg, args.data, args.out, stage=args.stage, resume=not args.no_resume,
                                     stage1_dir=args.stage1, progress=not (args.no_progress or args.quiet))
    print(json.dumps(final, indent=1))
    return 0
