"""Why the CPU training path runs one jitted step per call: lax.scan vs a host loop of jitted steps.

    python bench/bench_loop.py --config ctjax/configs/demo.toml --steps 10 --reps 3

Times the same CE-Adapter training steps (same data, same batches) as (a) one jitted ``train_step``
per call from a Python loop and (b) one jitted ``lax.scan`` over ``--steps`` steps; prints the median
ms/step of each and their ratio. On XLA:CPU the scanned version is much slower (convolutions inside a
while loop); on GPUs the scan removes per-step dispatch.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from ctjax.training import stage2 as train  # noqa: E402
from ctjax.config import load_config  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "ctjax" / "configs" / "demo.toml"))
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--samples", type=int, default=256)
    p.add_argument("--json", default=None)
    a = p.parse_args()
    cfg = load_config(a.config)
    s, m, e, n = cfg.data.image_size, a.samples, len(cfg.data.embodiments), cfg.data.num_waypoints
    rng = np.random.default_rng(0)
    data = train.make_train_data(rng.integers(0, 255, (m, s, s, 3)).astype(np.uint8),
                                 rng.uniform(-.5, .5, (m, n, 2)).astype(np.float32),
                                 rng.uniform(-.5, .5, (m, e, n, 2)).astype(np.float32),
                                 rng.uniform(0, 1, (m, e, s, s)).astype(np.float32), np.ones((m, e), bool))
    hp = train.hparams_from_config(cfg)
    step, chunk = train.make_train(cfg)
    step_j = jax.jit(step)
    chunk_j = jax.jit(chunk, static_argnums=(3, 4))
    state = train.init_state(cfg, jax.random.key(0))

    def loop(st):
        for _ in range(a.steps):
            st, met = step_j(st, hp, data)
        jax.block_until_ready(met)
        return st

    def scan(st):
        st, met = chunk_j(st, hp, data, a.steps, 1)
        jax.block_until_ready(met)
        return st

    res = {"device": str(jax.devices()[0]), "backend": jax.default_backend(), "config": a.config,
           "batch": cfg.train.batch_size, "steps": a.steps}
    for name, fn in (("host loop of jitted steps", loop), ("lax.scan chunk", scan)):
        fn(state)  # compile + warm up
        times = []
        for _ in range(a.reps):
            t = time.perf_counter()
            fn(state)
            times.append((time.perf_counter() - t) / a.steps * 1e3)
        res[name] = statistics.median(times)
        print(f"{name:28s} {res[name]:9.2f} ms/step (median of {a.reps})", flush=True)
    res["scan / loop"] = res["lax.scan chunk"] / res["host loop of jitted steps"]
    print(f"ratio scan / loop: {res['scan / loop']:.2f}  ({res['device']})")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
