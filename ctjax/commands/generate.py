"""`ctjax generate`: render a synthetic dataset (``data_pipeline.generate.generate``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ctjax import console
from ctjax.errors import int_in, non_negative_int
from data_pipeline import generate as G
from data_pipeline import scenes as S


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--num", type=int_in(1, G.MAX_SAMPLES), required=True, help="number of samples")
    p.add_argument("--out", type=Path, required=True, help="dataset directory (created or resumed)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="global seed; sample i is a function of (seed, i)")
    p.add_argument("--resolution", type=int_in(8, G.MAX_RESOLUTION), default=256,
                   help="render resolution R (square), default 256")
    p.add_argument("--chunk", type=int_in(1, 4096), default=None, help="scenes per vmapped render chunk (default by R)")
    p.add_argument("--shard-size", type=int_in(1, 100_000), default=256, help="samples per shard")
    p.add_argument("--train-resolution", type=int, default=G.TRAIN_RESOLUTION, help="size of rgb64/seg64 copies")
    p.add_argument("--layouts", type=str, default=",".join(S.LAYOUTS),
                   help=f"comma-separated subset of {','.join(S.LAYOUTS)}")
    p.add_argument("--shards", type=str, default=None, metavar="START:STOP",
                   help="only these shard indices (run several processes on disjoint ranges)")
    p.add_argument("--workers", type=str, default="auto",
                   help="host worker processes (scenes, tasks, shard writing) beside the rendering process: "
                        f"an integer (0 = all in this process) or auto (0 below {G.AUTO_WORKERS_MIN_SAMPLES} "
                        "samples, else one per CPU core, at most 16). Same dataset either way")
    p.add_argument("--generator", choices=S.GENERATORS, default="v2",
                   help="scene and task generator: v2 (default; docs/dataset.md) or v1 (the old one, for old datasets)")
    console.add_progress_flags(p)  # --progress / --no-progress


def parse_shards(text: str | None) -> tuple[int, int] | None:
    """``--shards START:STOP`` -> (start, stop), or None."""
    if not text:
        return None
    try:
        a, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise ValueError(f"--shards: expected START:STOP (two integers), got {text!r}") from None
    return a, b


def run(args) -> int:
    layouts = tuple(x.strip() for x in args.layouts.split(",") if x.strip())
    bad = [x for x in layouts if x not in S.LAYOUTS]
    if bad or not layouts:
        raise ValueError(f"--layouts: expected a comma-separated subset of {','.join(S.LAYOUTS)}, got {args.layouts!r}")
    shards = parse_shards(args.shards)
    if shards is not None and not 0 <= shards[0] < shards[1]:
        raise ValueError(f"--shards: expected START:STOP with 0 <= START < STOP, got {args.shards!r}")
    if args.workers == "auto":
        workers = G.auto_workers(args.num)
    else:
        try:
            workers = int(args.workers)
        except ValueError:
            raise ValueError(f"--workers: expected a non-negative integer or auto, got {args.workers!r}") from None
        if workers < 0:
            raise ValueError(f"--workers: expected a non-negative integer or auto, got {args.workers!r}")
    G.generate(args.out, args.num, args.seed, args.resolution, args.chunk, args.shard_size, args.train_resolution,
               S.SceneConfig(layouts=layouts, generator=getattr(args, "generator", "v2")), progress=not args.no_progress, shards=shards, workers=workers,
               log=console.say)
    return 0
