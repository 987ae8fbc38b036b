"""`ctjax eval`: the synthetic NaviTrace-style benchmark, closed-loop SR/SPL/STT, and scoring of real
NaviTrace prediction files. Parses its arguments and calls ``ctjax.eval.benchmark``.

    ctjax eval RUN --data DIR [--split test]            # table for every method, Markdown + JSON + PNG
    ctjax eval --baselines-only --data DIR              # the reference rows only
    ctjax eval --aggregate S0/report.json S1/report.json S2/report.json --out DIR   # seeds table + intervals
    ctjax eval --navitrace-predictions P.tsv --navitrace-data validation.parquet
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ctjax import console
from ctjax.errors import UserError, non_negative_int, positive_int
from ctjax.eval import benchmark


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", nargs="?", help="run directory of `ctjax train` (models to evaluate; outputs go to RUN/eval)")
    p.add_argument("--data", help="synthetic dataset directory (from `ctjax generate` + `ctjax label`)")
    p.add_argument("--split", default="test", help="dataset split to evaluate (default: test)")
    p.add_argument("--out", help="output directory (default: RUN/eval, or ./eval without RUN)")
    p.add_argument("--batch-size", type=positive_int, default=16, help="samples per method call (default 16)")
    p.add_argument("--max-samples", type=positive_int, default=None, help="evaluate at most this many samples")
    p.add_argument("--baselines-only", action="store_true",
                   help="only the reference rows (vertical line, constant trace, straight line to goal, planner)")
    p.add_argument("--train-split", default="train", metavar="SPLIT",
                   help="split whose mean labels make the constant-trace row (default: train; never the evaluated one)")
    p.add_argument("--bootstrap", type=int, default=10_000, metavar="B",
                   help="paired bootstrap replicates for the intervals (CrossTracer - VL-Tracer, w/ goal pose - "
                        "language only); 0: none")
    p.add_argument("--bootstrap-seed", type=int, default=0, help="seed of the bootstrap resampling (default 0)")
    p.add_argument("--aggregate", nargs="+", metavar="REPORT", default=None,
                   help="aggregate the report.json of several seeds' `ctjax eval` runs into OUT/seeds.md + .json "
                        "(mean ± std, min..max, paired intervals per seed) instead of evaluating")
    p.add_argument("--goal-pose-run", default=None, metavar="RUN2",
                   help="take the 'CrossTracer w/ goal pose' row from this run (stage 2 trained on goal-conditioned "
                        "T_init, tracer.use_goal_pose = true) instead of RUN's adapter given the goal")
    p.add_argument("--no-grid-gt", action="store_true", help="score against the labeler's traces only")
    p.add_argument("--score-resolution", type=positive_int, default=None, metavar="S",
                   help="score in an S x S frame (default: the render resolution; 1024 ~ NaviTrace's image scale)")
    p.add_argument("--closed-loop", action="store_true", help="also execute traces: SR / SPL / STT")
    p.add_argument("--closed-loop-methods", default=",".join(benchmark.CLOSED_LOOP_DEFAULT),
                   help="comma-separated methods for the closed loop (default: VL-Tracer and CrossTracer)")
    p.add_argument("--trials", type=positive_int, default=5, help="closed-loop trials (perturbed starts) per trace")
    p.add_argument("--closed-loop-samples", type=positive_int, default=200, metavar="K",
                   help="closed loop on the first K evaluated samples (default 200)")
    p.add_argument("--camera-convention", default="opencv", choices=("opencv", "mujoco"),
                   help="camera frame of cam_T_world for the closed loop (default opencv)")
    p.add_argument("--rerun", type=non_negative_int, default=16, metavar="K",
                   help="record the first K samples in eval.rrd (0: none)")
    p.add_argument("--navitrace-predictions",
                   help="score a NaviTrace prediction TSV instead of the synthetic benchmark")
    p.add_argument("--navitrace-data", help="NaviTrace parquet file or directory (with --navitrace-predictions)")
    console.add_progress_flags(p)  # --progress / --no-progress


#: the library's argument names (``ctjax.eval.benchmark``) and this command's spelling of them
FLAGS = {"data": "--data", "split": "--split", "train_split": "--train-split", "run": "RUN",
         "goal_pose_run": "--goal-pose-run", "bootstrap": "--bootstrap", "reports": "--aggregate",
         "predictions": "--navitrace-predictions"}


def _err(msg: str) -> int:
    print(f"ctjax eval: error: {msg}", file=sys.stderr)
    return 2


def flag_message(msg: str) -> str:
    """A library error in this command's words: the argument names before the first ``": "`` as flags."""
    head, sep, rest = msg.partition(": ")
    if not sep:
        return msg
    return " ".join(FLAGS.get(tok, tok) for tok in head.split(" ")) + sep + rest


def run(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else (Path(args.run) / "eval" if args.run else Path("eval"))
    try:
        if args.aggregate:
            result = benchmark.aggregate_reports(args.aggregate, out=out, bootstrap=args.bootstrap,
                                                 bootstrap_seed=args.bootstrap_seed)
        elif args.navitrace_predictions:
            if not args.navitrace_data:
                return _err("--navitrace-predictions needs --navitrace-data PARQUET (file or directory)")
            result = benchmark.score_navitrace(args.navitrace_predictions, args.navitrace_data, out=out,
                                               progress=not args.no_progress)
        elif not args.data:
            return _err("--data DIR is required (or --navitrace-predictions TSV --navitrace-data PARQUET)")
        elif not args.baselines_only and not args.run:
            return _err("RUN is required to evaluate the trained methods (or pass --baselines-only)")
        else:
            result = benchmark.run_benchmark(
                args.data, out=out, run=args.run, goal_pose_run=args.goal_pose_run, baselines_only=args.baselines_only,
                split=args.split, train_split=args.train_split, batch_size=args.batch_size,
                max_samples=args.max_samples, grid_gt=not args.no_grid_gt, score_resolution=args.score_resolution,
                bootstrap=args.bootstrap, bootstrap_seed=args.bootstrap_seed, closed_loop_eval=args.closed_loop,
                closed_loop_methods=args.closed_loop_methods, trials=args.trials,
                closed_loop_samples=args.closed_loop_samples, camera_convention=args.camera_convention,
                rerun=args.rerun, progress=not args.no_progress)
    except UserError as e:
        return _err(flag_message(str(e)))
    for note in result.notes:
        print(f"ctjax eval: warning: {note}", file=sys.stderr)
    for chunk in result.text:
        print(chunk)
    return 0
