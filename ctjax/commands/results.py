"""`ctjax results`: the ablation table, both stages out of fold at several seeds (``ctjax.results.run_protocol``)."""

from __future__ import annotations

import argparse

from ctjax import console, results
from ctjax.eval import selection


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="experiments/results/crosstracer.toml",
                   help="stage-1 + language-only stage-2 config (default: experiments/results/crosstracer.toml)")
    p.add_argument("--goal-pose-config", default="experiments/results/crosstracer_goal_pose.toml",
                   help="the w/ goal pose stage-2 config (same stage 1; tracer.use_goal_pose = true)")
    p.add_argument("--data", required=True, help="labeled dataset directory (ctjax generate + ctjax label)")
    p.add_argument("--out", required=True, help="results directory (one seed{S}/ folder per seed)")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds (default 0,1,2)")
    p.add_argument("--split", default="test", help="evaluation split (default test; val while choosing settings)")
    p.add_argument("--score-resolution", type=int, default=1024, help="scoring frame in pixels (default 1024)")
    p.add_argument("--bootstrap", type=int, default=10_000, help="paired bootstrap replicates (default 10000)")
    p.add_argument("--closed-loop-samples", type=int, default=48, help="test scenes in the closed loop (0 = off)")
    p.add_argument("--trials", type=int, default=2, help="closed-loop starts per scene and embodiment")
    p.add_argument("--eval-only", action="store_true", help="skip training (the runs must exist)")
    p.add_argument("--stage1-seed", type=int, default=None,
                   help="share this seed's stage 1 with every seed's stage 2 (default: one stage 1 per seed)")
    p.add_argument("--learning-curve", default=None, metavar="FRACTIONS",
                   help="instead of the protocol: the language-only VL-Tracer's learning curve at these fractions "
                        "of the training scenes (e.g. 0.25,0.5,1), stage 1 only, at the first of --seeds, val "
                        "split only; writes OUT/learning_curve.json and .md")
    console.add_progress_flags(p)  # --progress / --no-progress


def run(args) -> int:
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--seeds {args.seeds!r}: expected comma-separated integers, e.g. 0,1,2") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds {args.seeds!r}: expected distinct integers, e.g. 0,1,2")
    for name in ("score_resolution", "bootstrap", "trials"):
        if getattr(args, name) < (1 if name != "bootstrap" else 0):
            raise ValueError(f"--{name.replace('_', '-')}: expected a positive integer, got {getattr(args, name)}")
    if args.learning_curve is not None:
        try:
            fractions = [float(f) for f in args.learning_curve.split(",") if f.strip()]
        except ValueError:
            raise ValueError(f"--learning-curve {args.learning_curve!r}: expected comma-separated fractions in "
                             "(0, 1], e.g. 0.25,0.5,1") from None
        if not fractions or any(not 0.0 < f <= 1.0 for f in fractions) or len(set(fractions)) != len(fractions):
            raise ValueError(f"--learning-curve {args.learning_curve!r}: expected distinct fractions in (0, 1], "
                             "e.g. 0.25,0.5,1")
        rep = results.learning_curve(args.config, args.data, args.out, fractions, seed=seeds[0],
                                     progress=not args.no_progress, selection_fn=selection.trace_accuracy)
        print(results.learning_curve_markdown(rep))
        return 0
    if args.closed_loop_samples < 0:
        raise ValueError(f"--closed-loop-samples: expected >= 0, got {args.closed_loop_samples}")
    results.run_protocol(args.config, args.goal_pose_config, args.data, args.out, seeds, split=args.split,
                 score_resolution=args.score_resolution, bootstrap=args.bootstrap,
                 closed_loop_samples=args.closed_loop_samples, trials=args.trials, progress=not args.no_progress,
                 eval_only=args.eval_only, stage1_seed=args.stage1_seed, log=console.say)
    return 0
