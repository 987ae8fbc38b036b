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

import json
import os
import time
from importlib import resources
from pathlib import Path

from ctjax import console, results
from ctjax.config import load_config, replace
from ctjax.rundir import RunDir
from data_pipeline import costmap, dataset, label, rrt_star, viz
from data_pipeline import generate as gen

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


def run_demo(out="demo_out", *, scale: str = "small", num: int | None = None, seed: int = 0,
             workers: int | None = None, progress: bool = True, log=console.silent) -> dict:
    """The whole pipeline at ``scale`` into ``out`` (see the module docstring); returns the summary that
    ``OUT/summary.json`` holds. ``num`` overrides the scale's scene count, ``workers`` the labeler's
    process count (default: the CPU count). Steps 4 to 6 are ``results.run_protocol`` at one seed in the
    demo's layout (``results.DEMO``). ``log(text, err=False)`` gets the step banners, the tables and the
    timings (``ctjax demo`` passes ``console.say``). Every step resumes from what ``out`` already holds.
    The JAX compilation cache is the caller's to set (``ctjax demo`` sets ``OUT/.jax_cache``)."""
    scale_name, scale = scale, SCALES[scale]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    num = num or scale["num"]
    data_dir = out / "data"
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    def banner(i: int, text: str) -> None:
        log(f"\n== [{i}/6] {text}")

    cfg = load_config(packaged_config(scale["config"]))
    over = dict(scale["overrides"])
    over["data.render_resolution"] = scale["resolution"]
    over["train.seed"] = seed
    cfg = replace(cfg, **over)
    RunDir.of(out).write_config(cfg)  # the demo's config, as a run's

    # 1. generate
    banner(1, f"generate {num} scenes at {scale['resolution']}x{scale['resolution']} -> {data_dir}")
    t = time.perf_counter()
    gen.generate(data_dir, num=num, seed=seed, resolution=scale["resolution"], progress=progress,
                 workers=gen.auto_workers(num), log=log)
    timings["generate"] = time.perf_counter() - t

    # 2. label
    banner(2, f"CE-RRT* labels for {len(cfg.data.embodiments)} embodiments + embodiment-agnostic traces "
              f"(preset '{scale['preset']}')")
    t = time.perf_counter()
    rrt_cfg = rrt_star.config_from_costs(costmap.load_cost_config(None), base=rrt_star.PRESETS[scale["preset"]])
    label.label_dataset(data_dir, rrt_config=rrt_cfg, workers=workers or max(1, os.cpu_count() or 1),
                        progress=progress, seed=seed, log=log)
    timings["label"] = time.perf_counter() - t

    # 3. viz of the data
    banner(3, "contact sheets and a rerun recording of the data")
    ds = dataset.open(data_dir)
    viz_dir = out / "data_viz"
    viz_dir.mkdir(exist_ok=True)
    sheet_idx = list(range(min(16, len(ds))))
    viz.contact_sheets(ds, sheet_idx, viz_dir)
    viz.recording(ds, sheet_idx, viz_dir / "dataset.rrd")

    # 4.-6. stage 1, stage 2, stage 2 for the "w/ goal pose" row, the evaluation: the protocol at one seed.
    # The "w/ goal pose" CE-Adapter is trained on the traces VL-Tracer proposes when it is given the goal
    # pixel too (tracer.use_goal_pose, as experiments/ablations/goal_pose.toml): the adapter trained on
    # language-only proposals would see goal-conditioned ones only at test time.
    steps = {"stage1": (4, f"stage 1: VL-Tracer ({cfg.tracer.backbone} + LoRA r={cfg.tracer.lora_rank}), "
                           f"{cfg.tracer.steps} steps"),
             "stage2": (5, f"stage 2: CE-Adapter on frozen VL-Tracer traces, {cfg.train.steps} steps"),
             "stage2_goal_pose": (5, "stage 2 (w/ goal pose): CE-Adapter on VL-Tracer traces given the instruction "
                                     "and the goal pixel"),
             "eval": (6, "evaluation on the held-out test split")}
    proto = results.run_protocol(cfg, replace(cfg, **{"tracer.use_goal_pose": True}), data_dir, out, [seed],
                                 score_resolution=1024, closed_loop_samples=scale["closed_loop"],
                                 trials=scale["trials"], progress=progress, layout=results.DEMO,
                                 on_step=lambda name: banner(*steps[name]), log=log)
    bench = proto["evaluations"][seed]["benchmark"]
    for note in bench.notes:
        log(f"ctjax eval: warning: {note}", err=True)
    for chunk in bench.text:
        log(chunk)
    timings.update(proto["timings"][seed])
    timings["total"] = time.perf_counter() - t_start
    runs = out / results.DEMO.runs
    finals = proto["finals"][seed]
    summary = {"scale": scale_name, "scenes": num, "stage1": finals["stage1"], "stage2": finals["stage2"],
               "stage2_goal_pose": finals["stage2_goal_pose"], "seconds": timings,
               "outputs": {"data": str(data_dir), "data_viz": str(viz_dir), "stage1": str(runs / "stage1"),
                           "crosstracer": str(runs / "crosstracer"),
                           "crosstracer_goal_pose": str(runs / "crosstracer_goal_pose"), "eval": str(out / "eval")}}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    log(f"\ndemo finished in {timings['total']:.0f} s: " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()
                                                                 if k != "total"))
    log(f"outputs in {out}/: eval/table.md, eval/*.png, eval/eval.rrd, data_viz/*.png, runs/")
    return summary
