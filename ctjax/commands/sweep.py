"""`ctjax sweep`: a vmapped hyperparameter sweep in one jitted program (``ctjax.training.sweep.run_sweep``)."""

from __future__ import annotations

import argparse
from pathlib import Path

import jax

from ctjax import console
from ctjax.config import load_config
from ctjax.training import distributed
from ctjax.training import sweep as SW


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="sweep TOML (an experiment config with a [sweep] table)")
    p.add_argument("--data", default="synthetic", help="dataset directory, or 'synthetic' (default)")
    p.add_argument("--out", default=None, help="output directory (default runs/sweeps/<name>)")
    p.add_argument("--stage1", default=None, help="stage-1 run directory (T_init from VL-Tracer) for real data")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    p.add_argument("--metric", default="trace", help="validation term to rank runs by (default trace)")
    p.add_argument("--shard", action="store_true", help="shard the K runs over all devices (K a multiple of them)")
    p.add_argument("--group", type=int, default=0,
                   help="vmap groups of this many runs, looped in the same program (0: all K at once)")
    p.add_argument("--no-resume", action="store_true", help="start every run afresh (default: resume from out/)")
    console.add_progress_flags(p)  # --progress / --no-progress


def run(args) -> int:
    mesh = None
    if distributed.initialize_from_env() or args.shard:  # env first, before any device is touched
        if not args.shard:
            raise SystemExit("ctjax sweep: under several processes (JAX_COORDINATOR_ADDRESS ...) pass --shard: "
                             "the K runs are split over every process's devices")
        mesh = distributed.make_mesh()
    cfg = SW.apply_overrides(load_config(args.config), args.set)
    out = Path(args.out or Path("runs") / "sweeps" / cfg.name)
    data, val = SW.load_data(cfg, args.data, args.stage1)
    res = SW.run_sweep(cfg, data, out, val_data=val, metric=args.metric, mesh=mesh, resume=not args.no_resume,
                       progress=not args.no_progress, group=args.group)
    if jax.process_index() == 0:
        for note in res["notes"]:  # a mesh that does not divide K, the runs that diverged
            console.write(note)
        print((out / "results.md").read_text())
        print(f"best run {res['best']}: checkpoint in {out / 'best'}")
    return 0
