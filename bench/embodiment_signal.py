"""How much embodiment signal the synthetic data carries (docs/dataset.md, "Embodiment signal").

Generates N samples (or reads `--data DIR`), labels them with CE-RRT* (`--preset fast` by default) and
prints, per layout and overall:

  samples      number of samples
  cm_diff      fraction of embodiment pairs (6 per sample) whose cost maps C_e differ (at the render
               resolution, computed from the stored segmentation with data_pipeline.costmap)
  rrt_med      median over samples of the max-pair trace spread of the CE-RRT* reference traces
               (`ref_traces`): max over embodiment pairs (both labels usable) of the mean waypoint
               distance, in pixels at the render resolution
  rrt>4, rrt>10  fraction of samples whose max-pair spread exceeds 4 / 10 px
  grid_med, grid>4, grid>10  the same for the exact grid planner's traces (`grid_traces`)
  usable       fraction of samples whose label is usable for every embodiment (label_status in {0,2,3,4})

Usage:
  .venv/bin/python bench/embodiment_signal.py --num 600 --seed 0            # generate + label in a temp dir
  .venv/bin/python bench/embodiment_signal.py --data DIR                    # an existing (labelled) dataset
  ... --json                                                                 # machine-readable output
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from data_pipeline import rrt_star  # noqa: E402

USABLE = (rrt_star.OK, rrt_star.START_SNAPPED, rrt_star.GOAL_SNAPPED, rrt_star.BOTH_SNAPPED)


def _cli(*args: str) -> None:
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    subprocess.run([sys.executable, "-m", "ctjax.cli", *args], check=True, env=env, cwd=ROOT)


def spread(traces_ExNx2: np.ndarray, status_E: np.ndarray, resolution: int) -> float:
    """Max over embodiment pairs (both usable) of the mean waypoint distance, pixels at `resolution`."""
    ok = np.isin(status_E, USABLE)
    best = 0.0
    for a, b in itertools.combinations(range(len(status_E)), 2):
        if ok[a] and ok[b]:
            d = np.linalg.norm(traces_ExNx2[a] - traces_ExNx2[b], axis=-1).mean() * resolution / 2
            best = max(best, float(d))
    return best


def measure(root: Path) -> dict:
    from ctjax.embodiments import EMBODIMENTS
    from data_pipeline import costmap as cm
    from data_pipeline import dataset as D
    from data_pipeline import scenes as S

    ds = D.open(root)
    R = ds.resolution
    arr = ds.arrays(["seg", "layout_id", "ref_traces", "label_status", "grid_traces", "grid_status"])
    cc = cm.load_cost_config()
    pairs = list(itertools.combinations(range(len(EMBODIMENTS)), 2))
    rows = []
    for i in range(len(arr["seg"])):
        maps = [cm.cost_map(arr["seg"][i], e, cc) for e in EMBODIMENTS]
        diff = np.mean([not np.array_equal(maps[a], maps[b]) for a, b in pairs])
        st = arr["label_status"][i]
        rows.append(dict(layout=S.LAYOUTS[int(arr["layout_id"][i])], cm_diff=float(diff),
                         rrt=spread(arr["ref_traces"][i], st, R),
                         grid=spread(arr["grid_traces"][i], arr["grid_status"][i], R),
                         usable=bool(np.isin(st, USABLE).all())))

    def summarise(rs):
        if not rs:
            return {"samples": 0}
        rrt = np.array([r["rrt"] for r in rs])
        grid = np.array([r["grid"] for r in rs])
        return {"samples": len(rs), "cm_diff": float(np.mean([r["cm_diff"] for r in rs])),
                "rrt_med": float(np.median(rrt)), "rrt>4": float(np.mean(rrt > 4)), "rrt>10": float(np.mean(rrt > 10)),
                "grid_med": float(np.median(grid)), "grid>4": float(np.mean(grid > 4)),
                "grid>10": float(np.mean(grid > 10)), "usable": float(np.mean([r["usable"] for r in rs]))}

    out = {"resolution": R, "layouts": {}}
    for lay in S.LAYOUTS:
        out["layouts"][lay] = summarise([r for r in rows if r["layout"] == lay])
    out["overall"] = summarise(rows)
    return out


def table(res: dict) -> str:
    keys = ["samples", "cm_diff", "rrt_med", "rrt>4", "rrt>10", "grid_med", "grid>4", "grid>10", "usable"]
    lines = ["| layout | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for name, s in list(res["layouts"].items()) + [("overall", res["overall"])]:
        vals = [str(s.get("samples", 0))] + [f"{s[k]:.2f}" if k in s else "-" for k in keys[1:]]
        lines.append(f"| {name} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num", type=int, default=600)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--preset", default="fast")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--data", type=Path, default=None, help="existing dataset (labelled here if it has no labels)")
    p.add_argument("--keep", type=Path, default=None, help="generate into this directory and keep it")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    tmp = None
    if a.data is not None:
        root = a.data
    elif a.keep is not None:
        root = a.keep
    else:
        tmp = tempfile.TemporaryDirectory(prefix="ctjax_signal_")
        root = Path(tmp.name) / "data"
    try:
        if a.data is None:
            _cli("generate", "--num", str(a.num), "--out", str(root), "--resolution", str(a.resolution),
                 "--seed", str(a.seed), "--no-progress")
        _cli("label", "--data", str(root), "--preset", a.preset, "--workers", str(a.workers), "--no-progress")
        res = measure(root)
    finally:
        if tmp is not None:
            tmp.cleanup()
    res.update(num=a.num if a.data is None else res["overall"]["samples"], seed=a.seed, preset=a.preset,
               seconds=round(time.perf_counter() - t0, 1))
    print(json.dumps(res, indent=1) if a.json else table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
