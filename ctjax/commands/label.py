"""`ctjax label`: CE-RRT* labels for a dataset (``data_pipeline.label.label_dataset``)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ctjax import console
from ctjax.commands.generate import parse_shards
from ctjax.errors import int_in, non_negative_int
from data_pipeline import label as L
from data_pipeline import rrt_star as rs


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=Path, help="dataset directory (with manifest.json)")
    p.add_argument("--preset", choices=sorted(rs.PRESETS), default="paper",
                   help="planner preset: 'paper' (10,000 iterations) or 'fast' (reduced, for demos)")
    p.add_argument("--iterations", type=int_in(1, L.MAX_ITERATIONS), default=None, help="override the preset's RRT* iterations")
    p.add_argument("--early-stop", type=non_negative_int, default=None, help="override early stopping patience (0 = off)")
    p.add_argument("--costs", type=Path, default=None, help="cost config TOML (default: data_pipeline/costs.toml)")
    p.add_argument("--workers", type=int_in(1, 256), default=min(os.cpu_count() or 1, 256), help="worker processes")
    p.add_argument("--batch", type=int_in(1, 4096), default=128, help="plans advanced in lockstep per NumPy batch")
    p.add_argument("--chunk", type=int_in(1, 100_000), default=24, help="samples per work unit (x5 plans: 4 embodiments + agnostic)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="global planner seed")
    p.add_argument("--force", action="store_true", help="relabel shards that already have a labels layer")
    p.add_argument("--shards", type=str, default=None, metavar="START:STOP",
                   help="only these shard indices (processes or hosts on disjoint ranges, docs/scaling.md)")
    console.add_progress_flags(p)  # --progress / --no-progress


def run(args) -> int:
    cfg = L.planner_config(args.preset, iterations=args.iterations, early_stop=args.early_stop, costs=args.costs)
    s = L.label_dataset(args.data, rrt_config=cfg, costs_path=args.costs, workers=args.workers, batch=args.batch,
                        chunk=args.chunk, seed=args.seed, force=args.force, progress=not args.no_progress,
                        shards=parse_shards(args.shards), log=console.say)
    print(f"labeled {s['shards_labeled']} shards ({s['samples']} samples) in {s['seconds']:.1f} s; "
          f"{s['shards_skipped']} already complete", file=sys.stderr)
    return 0
