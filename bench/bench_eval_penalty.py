"""Benchmark scoring cost: the full penalty map (distance transform) vs ``SparsePenaltyMap`` per ground truth.

    python bench/bench_eval_penalty.py [--size 1024] [--repeats 15] [--methods 8]

Per (sample, embodiment, GT) the benchmark needs the GT's penalty map; the semantic term reads it at the
prediction's pixels only. Times, on one random label image with a bent 8-point GT: (a) ``penalty_map``
plus scoring ``--methods`` predictions, (b) ``SparsePenaltyMap`` plus the same scores. Checks the raw
errors are identical, prints medians and the ratio (both measured in this run).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from ctjax.eval import navitrace as nt


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--size", type=int, default=1024)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--methods", type=int, default=8)
    a = p.parse_args()
    rng = np.random.default_rng(0)
    s = a.size
    mask = np.repeat(np.repeat(rng.integers(0, 65, (s // 16, s // 16)), 16, 0), 16, 1).astype(np.uint8)
    gt = np.stack([np.linspace(s / 2, s * 0.6, 8) + rng.normal(0, s / 40, 8), np.linspace(s, s * 0.4, 8)], -1)
    preds = [gt + rng.normal(0, s / 20, gt.shape) for _ in range(a.methods)]

    def full():
        pen = [nt.penalty_map(mask, gt, 0)]
        return [nt.raw_score(q, [gt], mask, 0, penalty_maps=pen) for q in preds]

    def sparse():
        pen = [nt.SparsePenaltyMap(mask, gt, 0)]
        return [nt.raw_score(q, [gt], mask, 0, penalty_maps=pen) for q in preds]

    assert full() == sparse(), "the two paths must give identical raw errors"
    times = {"full map": [], "sparse map": []}
    for _ in range(a.repeats):
        for name, fn in (("full map", full), ("sparse map", sparse)):
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    for k, v in med.items():
        print(f"{k}: median {v * 1e3:.2f} ms per GT ({a.methods} methods scored, {s} px, {a.repeats} repeats)")
    print(f"ratio full / sparse: {med['full map'] / med['sparse map']:.1f}x")


if __name__ == "__main__":
    main()
