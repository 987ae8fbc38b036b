"""`ctjax demo`: the whole CrossTracer pipeline at small scale on the CPU (``ctjax.demo.run_demo``)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ctjax import console, demo
from ctjax.errors import non_negative_int, positive_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo_out", help="output directory (default: ./demo_out)")
    p.add_argument("--scale", choices=sorted(demo.SCALES), default="small",
                   help="small (default, ~minutes on 2 CPU cores), tiny (smoke test), paper (GPU machine)")
    p.add_argument("--num", type=positive_int, default=None, help="override the number of scenes")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the scenes, labels and training (default 0)")
    p.add_argument("--workers", type=positive_int, default=None, help="labeler processes (default: CPU count)")
    console.add_progress_flags(p)  # --progress / --no-progress


def run(args) -> int:
    # the workers the demo spawns (generate, label) share a JAX compilation cache in OUT unless one is set
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(args.out) / ".jax_cache"))
    demo.run_demo(args.out, scale=args.scale, num=args.num, seed=args.seed, workers=args.workers,
                  progress=not args.no_progress, log=console.say)
    return 0
