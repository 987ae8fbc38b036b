"""Paired A/B of CE-RRT* plan_batch: this checkout's planner against another version, on bench_rrt's problems.

    python bench/rrt_ab.py BASELINE.py PAIRS_64 PAIRS_256 [OUT.json]

BASELINE.py: a one-file planner, e.g. `git show 3088fc3:data_pipeline/rrt_star.py > BASELINE.py` (a split-era
rrt_star.py loaded as a file would import this checkout's steps: use a second checkout instead). 128 problems
per size (bench_rrt.make_problems, seed 0), batch 128, paper preset; each pair runs both planners, alternating
which goes first; prints CPU s per plan of each run, the load average before it, and the median per-pair ratio
baseline / this (> 1: this is faster). CPU time of the process, so other load inflates both sides.
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import bench_rrt as br  # noqa: E402
from data_pipeline import rrt_star as new  # noqa: E402


def main(argv: list[str]) -> int:
    old = br._load(argv[0])
    cfg = new.config_from_costs(base=new.PAPER)
    ocfg = old.RRTConfig(**{k: getattr(cfg, k) for k in cfg.__dataclass_fields__})
    out = {}
    for size, pairs in ((64, int(argv[1])), (256, int(argv[2]))):
        if pairs == 0:
            continue
        maps, starts, goals = br.make_problems(size, 128, 0, cfg)
        seeds = [[0, size, i] for i in range(len(maps))]
        rec = {"new": [], "old": [], "load": []}
        for r in range(pairs):
            for name in (("new", "old") if r % 2 == 0 else ("old", "new")):
                mod, c = (new, cfg) if name == "new" else (old, ocfg)
                rec["load"].append(os.getloadavg()[0])
                t0 = time.process_time()
                mod.plan_batch(maps, starts, goals, seeds=seeds, config=c)
                rec[name].append((time.process_time() - t0) / len(maps))
            print(f"{size} pair {r}: this {rec['new'][-1]:.4f} baseline {rec['old'][-1]:.4f} "
                  f"ratio {rec['old'][-1] / rec['new'][-1]:.3f} load {rec['load'][-1]:.1f}", flush=True)
        ratios = np.array(rec["old"]) / np.array(rec["new"])
        rec["median_ratio"] = float(np.median(ratios))
        print(f"{size}: median per-pair ratio baseline / this {rec['median_ratio']:.3f} "
              f"({ratios.min():.3f}-{ratios.max():.3f})", flush=True)
        out[size] = rec
    if len(argv) > 3:
        with open(argv[3], "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
