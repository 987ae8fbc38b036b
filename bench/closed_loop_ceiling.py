"""The closed loop's ceiling on a dataset: SR / SPL / STT of the planner's own labels (the benchmark's
planner reference row, ``ref_traces``) executed by the same controller as the model rows of
``ctjax results`` (``ctjax.eval.closed_loop``, the first S test scenes, the same trial seeds).

A diagnostic, not a speed benchmark: where the labels themselves collide, the closed loop measures the
controller and the lift to the ground rather than the traces (docs/results.md, "Closed loop").

    python bench/closed_loop_ceiling.py DATA [--split test] [--samples 32] [--trials 1] [--json OUT]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from ctjax.conventions import xy_to_px
from ctjax.embodiments import EMBODIMENTS
from ctjax.eval import closed_loop, tables
from data_pipeline.dataset import open_split

PLANNER = "planner reference (the labels)"


def label_traces_px(samples) -> np.ndarray:
    """``[S, E, N, 2]`` render-resolution pixels of every sample's labels (NaN where a label is missing)."""
    out = []
    for s in samples:
        h, w = np.asarray(s["seg"]).shape[:2]
        ref = np.asarray(s["ref_traces"], dtype=np.float64)
        if ref.shape[0] != len(EMBODIMENTS):
            raise ValueError(f"sample {s.get('index', '?')}: ref_traces has shape {ref.shape}; expected "
                             f"[{len(EMBODIMENTS)}, N, 2]")
        out.append(xy_to_px(ref, w, h))
    return np.stack(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data")
    p.add_argument("--split", default="test")
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--trials", type=int, default=1)
    p.add_argument("--json")
    a = p.parse_args(argv)
    split = open_split(a.data, a.split)
    n = min(a.samples, len(split))
    scenes = [split[i] for i in range(n)]
    cl = closed_loop.evaluate_closed_loop({PLANNER: label_traces_px(scenes)}, scenes, n_trials=a.trials,
                                          progress=False)
    print(tables.closed_loop_markdown(cl))
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(tables.json_safe(cl), f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
