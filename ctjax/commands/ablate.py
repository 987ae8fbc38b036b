"""`ctjax ablate`: every ablation config of a folder and one table (``ctjax.training.ablate.run_ablations``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ctjax import console
from ctjax.training import ablate as AB


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("directory", help="folder of ablation TOMLs (e.g. experiments/ablations/)")
    p.add_argument("--data", default="synthetic", help="labeled dataset directory, or 'synthetic' (default)")
    p.add_argument("--out", default="runs/ablations", help="output directory (one run folder per config)")
    p.add_argument("--stage1", default=None, help="stage-1 run directory (VL-Tracer) for real data")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override for every config")
    p.add_argument("--only", nargs="*", default=None, help="run only these file stems")
    p.add_argument("--no-baseline", action="store_true", help="do not run the common base config")
    p.add_argument("--no-resume", action="store_true", help="run every config afresh (default: resume from out/)")
    console.add_progress_flags(p)  # --progress / --no-progress


def run(args) -> int:
    rows = AB.run_ablations(args.directory, args.out, data_dir=args.data, sets=args.set,
                            baseline=not args.no_baseline, resume=not args.no_resume,
                            progress=not args.no_progress, stage1_dir=args.stage1, only=args.only)
    print(Path(args.out, "ablations.md").read_text())
    return 0 if rows else 1
