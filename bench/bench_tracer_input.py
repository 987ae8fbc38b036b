"""The CPU cost of one stage-1 step for VL-Tracer's visual pathway options (issue 27), in one process.

    python bench/bench_tracer_input.py --config experiments/results/crosstracer_cpu.toml --reps 5 --steps 5

For each variant (a tracer.image_size / tracer.conv_channels pair on top of --config) this times the
stage-1 steps the CPU loop runs (one jitted step per call, ``stage1.make_train_stage1(cfg).chunk`` with
loop "python", the path ``ctjax results`` takes on the CPU) on resident random data of the variant's
input size, the real backbone of the config and its batch size. Variants are timed round-robin (rep 1
of every variant, then rep 2, ...) so a change of machine load hits them alike; each rep is ``--steps``
steps after one warm-up chunk (compilation). Prints the median ms/step of each and its ratio to the
first variant (the current setting), and the load average before and after; ``--json`` keeps them.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from ctjax.config import load_config, replace, validate  # noqa: E402
from ctjax.models import tracer  # noqa: E402
from ctjax.training import stage1  # noqa: E402

#: name -> (tracer.image_size, tracer.conv_channels); the first is the baseline
VARIANTS = {
    "64px_4conv_4x4tok": (0, (32, 64, 128, 128)),  # experiments/results/crosstracer_cpu.toml
    "128px_5conv_4x4tok": (128, (16, 32, 64, 128, 128)),
    "128px_4conv_8x8tok": (128, (32, 64, 128, 128)),
    "64px_3conv_8x8tok": (0, (32, 64, 128)),  # experiments/results/crosstracer.toml (medium scale)
    "64px_2conv_16x16tok": (0, (32, 64)),
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "experiments" / "results" / "crosstracer_cpu.toml"))
    p.add_argument("--steps", type=int, default=5, help="steps per timed rep")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--samples", type=int, default=64)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--json", default=None)
    a = p.parse_args()
    base = load_config(a.config)
    names = [v for v in a.variants.split(",") if v]
    rng = np.random.default_rng(0)
    runs = {}
    load0 = os.getloadavg()
    for name in names:
        size, chans = VARIANTS[name]
        cfg = validate(replace(base, **{"tracer.image_size": size, "tracer.conv_channels": chans,
                                        "tracer.visual": "conv"}))
        s, m, lt, n = tracer.input_size(cfg.tracer, cfg.data.image_size), a.samples, cfg.tracer.max_text_len, cfg.data.num_waypoints
        data = stage1.prepare_data(cfg, {
            "rgb64": rng.integers(0, 256, (m, s, s, 3), dtype=np.uint8),
            "input_ids": rng.integers(1000, 2000, (m, lt)).astype(np.int32),
            "text_mask": np.ones((m, lt), bool),
            "goal_xy": rng.uniform(-0.9, 0.9, (m, 2)).astype(np.float32),
            "target": rng.uniform(-0.9, 0.9, (m, n, 2)).astype(np.float32)})
        arch = tracer.arch(cfg.tracer, cfg.data)
        params = tracer.init(jax.random.key(0), arch)
        train = stage1.make_train_stage1(cfg)
        st = {"tp": params["train"], "opt": stage1.init_opt_state(cfg, params["train"])}
        lr = jax.numpy.float32(cfg.tracer.lr)

        def chunk(st, k, cfg=cfg, train=train, frozen=params["frozen"], data=data, lr=lr):
            tp, opt, losses = train.chunk(st["tp"], frozen, st["opt"], jax.random.key(k), data, lr, a.steps,
                                          "python")
            jax.block_until_ready(losses)
            return {"tp": tp, "opt": opt}

        t0 = time.perf_counter()
        st = chunk(st, 0)  # compile + warm up
        runs[name] = {"chunk": chunk, "state": st, "times": [], "tokens": tracer.num_visual_tokens(arch),
                      "input_size": s, "conv_channels": list(chans), "warmup_s": time.perf_counter() - t0,
                      "sequence": tracer.sequence_layout(arch)["pred"].stop}
    for r in range(a.reps):
        for name in names:
            run = runs[name]
            t0 = time.perf_counter()
            run["state"] = run["chunk"](run["state"], r + 1)
            run["times"].append((time.perf_counter() - t0) / a.steps * 1e3)
    load1 = os.getloadavg()
    base_ms = statistics.median(runs[names[0]]["times"])
    out = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "machine": f"{platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} cores",
           "device": str(jax.devices()[0]), "config": a.config, "batch_size": base.tracer.batch_size,
           "backbone": base.tracer.backbone, "steps_per_rep": a.steps, "reps": a.reps,
           "loadavg_before": load0, "loadavg_after": load1, "variants": {}}
    print(f"stage-1 step, batch {base.tracer.batch_size}, backbone {base.tracer.backbone}, "
          f"median of {a.reps} reps x {a.steps} steps; load {load0[0]:.1f} -> {load1[0]:.1f}")
    for name in names:
        run = runs[name]
        med = statistics.median(run["times"])
        out["variants"][name] = {k: run[k] for k in ("input_size", "conv_channels", "tokens", "sequence", "times",
                                                     "warmup_s")} | {"median_ms": med, "ratio": med / base_ms}
        print(f"  {name:22s} input {run['input_size']:4d} px, {run['tokens']:4d} visual tokens (sequence "
              f"{run['sequence']:4d}): {med:8.1f} ms/step  x{med / base_ms:.2f}   reps {[round(t) for t in run['times']]}")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
