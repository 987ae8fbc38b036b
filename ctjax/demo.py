"""`ctjax demo`: the whole CrossTracer pipeline at small scale, on embedded defaults.

    1. generate   procedural scenes rendered by the pure-JAX ray caster (MJX geometry)  -> OUT/data
    2. label      CE-RRT* cost maps and reference traces for the four embodiments         -> labels layer
    3. viz        PNG contact sheets and a rerun recording of the data                    -> OUT/data_viz
    4. stage 1    VL-Tracer (MiniLM-L6 + LoRA) on embodiment-agnostic traces              -> OUT/runs/stage1
    5. stage 2    CE-Adapter on frozen VL-Tracer traces with CE-RRT* labels               -> OUT/runs/crosstracer
                  and, for the "w/ goal pose" row, on VL-Tracer traces given the goal pixel  -> OUT/runs/crosstracer_goal_pose
    6. eval       NaviTrace-style table (straight line, w/o CE-Adapter, CrossTracer, w/ goal pose, planner),
                  bar charts, four-embodiment figures, closed-loop SR/SPL/STT, rerun recording -> OUT/eval

Every step resumes: rerunning the demo with the same OUT skips what is complete. ``--scale paper`` runs
the paper-sized version (62,000 scenes, 10,000 RRT* iterations, the paper's model and steps) and is
meant for a GPU machine.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from importlib import resources
from pathlib import Path

from ctjax.errors import non_negative_int, positive_int

SCALES = {
    # name: scenes, render resolution, RRT* preset, config file, eval samples, closed-loop samples
    "tiny": dict(num=24, resolution=64, preset="fast", config="demo.toml", overrides={
        "tracer.steps": 4, "train.steps": 4, "train.ckpt_every": 2, "train.eval_every": 2, "train.log_every": 2,
        "data.render_resolution": 64, "tracer.batch_size": 4, "train.batch_size": 8}, closed_loop=4, trials=1),
    "small": dict(num=300, resolution=128, preset="fast", config="demo.toml", overrides={}, closed_loop=24, trials=2),
    "paper": dict(num=62000, resolution=256, preset="paper", config="paper.toml", overrides={}, closed_loop=200,
                  trials=5),
}


def packaged_config(name: str) -> Path:
    return Path(str(resources.files("ctjax") / "configs" / name))


def _banner(i: int, text: str) -> None:
    print(f"\n== [{i}/6] {text}", flush=True)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo_out", help="output directory (default: ./demo_out)")
    p.add_argument("--scale", choices=sorted(SCALES), default="small",
                   help="small (default, ~minutes on 2 CPU cores), tiny (smoke test), paper (GPU machine)")
    p.add_argument("--num", type=positive_int, default=None, help="override the number of scenes")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--workers", type=positive_int, default=None, help="labeler processes (default: CPU count)")
    p.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    from ctjax.config import load_config, replace

    scale = SCALES[args.scale]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    num = args.num or scale["num"]
    data_dir = out / "data"
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(out / ".jax_cache"))

    cfg = load_config(packaged_config(scale["config"]))
    over = dict(scale["overrides"])
    over["data.render_resolution"] = scale["resolution"]
    over["train.seed"] = args.seed
    cfg = replace(cfg, **over)
    (out / "config.toml").write_text(__import__("ctjax.config", fromlist=["to_toml"]).to_toml(cfg))

    # 1. generate
    _banner(1, f"generate {num} scenes at {scale['resolution']}x{scale['resolution']} -> {data_dir}")
    t = time.perf_counter()
    from data_pipeline import generate as gen

    gen.generate(data_dir, num=num, seed=args.seed, resolution=scale["resolution"], progress=progress,
                 workers=gen.auto_workers(num))
    timings["generate"] = time.perf_counter() - t

    # 2. label
    _banner(2, f"CE-RRT* labels for {len(cfg.data.embodiments)} embodiments + embodiment-agnostic traces "
               f"(preset '{scale['preset']}')")
    t = time.perf_counter()
    from data_pipeline import costmap, label, rrt_star

    rrt_cfg = rrt_star.config_from_costs(costmap.load_cost_config(None), base=rrt_star.PRESETS[scale["preset"]])
    label.label_dataset(data_dir, rrt_config=rrt_cfg, workers=args.workers or max(1, os.cpu_count() or 1),
                        progress=progress, seed=args.seed)
    timings["label"] = time.perf_counter() - t

    # 3. viz of the data
    _banner(3, "contact sheets and a rerun recording of the data")
    from data_pipeline import dataset, viz

    ds = dataset.open(data_dir)
    viz_dir = out / "data_viz"
    viz_dir.mkdir(exist_ok=True)
    sheet_idx = list(range(min(16, len(ds))))
    viz.contact_sheets(ds, sheet_idx, viz_dir)
    viz.recording(ds, sheet_idx, viz_dir / "dataset.rrd")

    # 4. stage 1
    from ctjax.training import stages as train_cli

    _banner(4, f"stage 1: VL-Tracer ({cfg.tracer.backbone} + LoRA r={cfg.tracer.lora_rank}), {cfg.tracer.steps} steps")
    t = time.perf_counter()
    s1 = train_cli.train_from_config(cfg, data_dir, out / "runs" / "stage1", stage=1, progress=progress)
    timings["stage1"] = time.perf_counter() - t

    # 5. stage 2
    _banner(5, f"stage 2: CE-Adapter on frozen VL-Tracer traces, {cfg.train.steps} steps")
    t = time.perf_counter()
    run_dir = out / "runs" / "crosstracer"
    s2 = train_cli.train_from_config(cfg, data_dir, run_dir, stage=2, stage1_dir=out / "runs" / "stage1",
                                     progress=progress)
    timings["stage2"] = time.perf_counter() - t

    # 5b. stage 2 for the "w/ goal pose" row: CE-Adapter trained on the traces VL-Tracer proposes when it is
    # given the goal pixel too (tracer.use_goal_pose, as experiments/ablations/goal_pose.toml). The adapter
    # trained on language-only proposals would see goal-conditioned ones only at test time.
    _banner(5, "stage 2 (w/ goal pose): CE-Adapter on VL-Tracer traces given the instruction and the goal pixel")
    t = time.perf_counter()
    goal_dir = out / "runs" / "crosstracer_goal_pose"
    s2g = train_cli.train_from_config(replace(cfg, **{"tracer.use_goal_pose": True}), data_dir, goal_dir, stage=2,
                                      stage1_dir=out / "runs" / "stage1", progress=progress)
    timings["stage2_goal_pose"] = time.perf_counter() - t

    # 6. eval
    _banner(6, "evaluation on the held-out test split")
    t = time.perf_counter()
    from ctjax.eval import cli as eval_cli

    p = argparse.ArgumentParser()
    eval_cli.add_arguments(p)
    eval_args = p.parse_args([str(run_dir), "--goal-pose-run", str(goal_dir), "--data", str(data_dir),
                              "--out", str(out / "eval"), "--closed-loop",
                              "--closed-loop-samples", str(scale["closed_loop"]), "--trials", str(scale["trials"]),
                              "--rerun", "8", "--score-resolution", "1024"] + (["--no-progress"] if not progress else []))
    rc = eval_cli.run(eval_args)
    timings["eval"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t_start
    summary = {"scale": args.scale, "scenes": num, "stage1": s1, "stage2": s2, "stage2_goal_pose": s2g,
               "seconds": timings,
               "outputs": {"data": str(data_dir), "data_viz": str(viz_dir), "stage1": str(out / "runs" / "stage1"),
                           "crosstracer": str(run_dir), "crosstracer_goal_pose": str(goal_dir),
                           "eval": str(out / "eval")}}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"\ndemo finished in {timings['total']:.0f} s: " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()
                                                                   if k != "total"))
    print(f"outputs in {out}/: eval/table.md, eval/*.png, eval/eval.rrd, data_viz/*.png, runs/")
    return rc
