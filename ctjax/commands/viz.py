"""`ctjax viz`: PNG contact sheets and a rerun recording of a dataset (``data_pipeline.viz.visualize``).
Shows no progress bar: it draws a few samples (``--num``, 16 by default)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ctjax.errors import positive_int
from data_pipeline import viz as V


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="dataset directory")
    p.add_argument("--out", type=Path, required=True, help="output directory for PNGs and dataset.rrd")
    p.add_argument("--num", type=positive_int, default=16, help="samples to show (default 16)")
    p.add_argument("--split", type=str, default=None, help="only this split (train/val/test)")
    p.add_argument("--no-rrd", action="store_true", help="PNG contact sheets only")


def run(args) -> int:
    for p in V.visualize(args.data, args.out, num=args.num, split=args.split, rrd=not args.no_rrd):
        print(p)
    return 0
