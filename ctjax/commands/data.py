"""`ctjax data stats DATA`: the figures of a dataset (``ctjax.eval.data_stats``) as Markdown and JSON."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ctjax import console
from ctjax.errors import UserError, positive_int
from ctjax.eval import benchmark, data_stats


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True, help="stats: the figures of issue 31")
    s = sub.add_parser("stats", help="issue 31's data figures: straight-line and constant-trace scores, label "
                                     "deviation and spread, target coverage, usable labels, object selection",
                       description=data_stats.__doc__.splitlines()[0])
    s.add_argument("data", type=Path, help="dataset directory (`ctjax generate` + `ctjax label`)")
    s.add_argument("--json", type=Path, default=None, metavar="PATH", help="also write the report as JSON here")
    s.add_argument("--split", default=None, help="only this split (train, val, test); default every sample")
    s.add_argument("--train-split", default="train", help="split whose mean labels make the constant trace")
    s.add_argument("--score-resolution", type=positive_int, default=1024,
                   help="score in an S x S frame (default 1024, ~NaviTrace's image scale)")
    s.add_argument("--run", type=Path, default=None,
                   help="also score and rate the object selection of this trained run's model rows")
    s.add_argument("--max-samples", type=positive_int, default=None, help="only the first N samples")
    console.add_progress_flags(s)  # --progress / --no-progress


def run(args) -> int:
    methods = None
    if args.run is not None:
        try:
            methods = benchmark.load_model_methods(args.run)
        except (FileNotFoundError, ValueError) as e:
            raise UserError(f"--run: {e}") from e
    rep = data_stats.compute(args.data, split=args.split, train_split=args.train_split,
                             score_resolution=args.score_resolution, max_samples=args.max_samples,
                             methods=methods, progress=not args.no_progress)
    print(data_stats.to_markdown(rep), end="")
    if args.json is not None:
        path = data_stats.write_json(rep, args.json)
        print(f"wrote {path}", file=sys.stderr)
    return 0
