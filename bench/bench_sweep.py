"""Vmapped sweeps vs sequential runs: K = 1, 4, 16, 64 CE-Adapter trainings in one jitted program.

    python bench/bench_sweep.py --size paper --steps 100                 # on one H100 (target: 16 runs <= 2x one)
    python bench/bench_sweep.py --size tiny --ks 1,4 --steps 10          # CPU smoke run

For each K: the wall time (init + steps) of ``jit(vmap(train_chunk))`` over K stacked ``HParams`` and states (K different
learning rates and seeds, shared device-resident data) for ``--steps`` steps, against K sequential runs of
the single-run ``jit(train_chunk)`` with the same steps (measured for K <= ``--max-sequential``, beyond that
extrapolated from the measured mean per run and marked so). Compilation is excluded (each program runs
once before it is timed) and reported separately. ``ratio_to_one`` is the vmapped K-run time over the
single-run time: the issue's target is ratio_to_one <= 2 at K = 16.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="paper", choices=("paper", "small", "tiny"))
    p.add_argument("--ks", default="1,4,16,64", help="comma-separated K values")
    p.add_argument("--steps", type=int, default=100, help="training steps per timed run")
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--samples", type=int, default=1024, help="synthetic dataset size (device resident)")
    p.add_argument("--reps", type=int, default=2, help="timed repetitions of each measurement (fastest kept)")
    p.add_argument("--max-sequential", type=int, default=16, help="measure sequential runs up to this K")
    p.add_argument("--precision", default="fp32", choices=("fp32", "tf32", "bf16"))
    p.add_argument("--group", type=int, default=0, help="sweep.make_sweep_chunk group (0: vmap all K runs)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_default_matmul_precision",
                      {"fp32": "highest", "tf32": "tensorfloat32", "bf16": "default"}[args.precision])
    from ctjax.training import sweep, stage2 as train
    from ctjax.config import replace
    from torch_reference import bench_config

    cfg = bench_config(args.size)
    if args.batch:
        cfg = replace(cfg, **{"train.batch_size": args.batch})
    if args.precision == "bf16":  # mixed precision: bf16 activations on f32 master weights
        cfg = replace(cfg, **{"train.compute_dtype": "bfloat16"})
    data = sweep.synthetic_data(cfg, args.samples, 0)
    ks = [int(k) for k in args.ks.split(",")]
    n = args.steps

    def runs_for(k):
        lrs = np.geomspace(3e-5, 1e-3, k) if k > 1 else np.array([cfg.optim.lr])
        return [{"lr": float(lr), "seed": i} for i, lr in enumerate(lrs)]

    # the single-run program, shared by every sequential measurement
    _, chunk_fn = train.make_train(cfg)
    single = jax.jit(chunk_fn, static_argnums=3, donate_argnums=0)

    init_one = jax.jit(lambda seed: train.init_state(cfg, jax.random.key(seed)))

    def one_run(run):  # init (jitted) + n steps, as in the vmapped measurement
        rcfg = sweep.run_config(cfg, run)
        st = init_one(jnp.uint32(rcfg.train.seed))
        st, m = single(st, train.hparams_from_config(rcfg), data, n)
        jax.block_until_ready(m)

    t0 = time.perf_counter()
    one_run(runs_for(1)[0])
    compile_single = time.perf_counter() - t0
    def best_of(fn):
        times = []
        for _ in range(max(1, args.reps)):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    t_one = best_of(lambda: one_run(runs_for(1)[0]))

    def measure_k(k):
        runs = runs_for(k)
        hps = sweep.stack_hparams(cfg, runs)
        chunk = sweep.make_sweep_chunk(cfg, group=args.group)
        states = sweep.init_states(cfg, sweep.run_seeds(cfg, runs))
        t0 = time.perf_counter()
        states, m = chunk(states, hps, data, n)
        jax.block_until_ready(m)
        compile_k = time.perf_counter() - t0
        seeds = sweep.run_seeds(cfg, runs)
        finite = int(jnp.sum(jnp.isfinite(m["loss"][:, -1])))
        del states, m

        def vmapped():
            st, mm = chunk(sweep.init_states(cfg, seeds), hps, data, n)
            jax.block_until_ready(mm)

        t_vmap = best_of(vmapped)
        if k <= args.max_sequential:
            t_seq, extrapolated = best_of(lambda: [one_run(run) for run in runs]), False
        else:
            t_seq, extrapolated = k * t_one, True
        return {"K": k, "vmapped_s": t_vmap, "sequential_s": t_seq, "sequential_extrapolated": extrapolated,
                "speedup": t_seq / t_vmap, "ratio_to_one": t_vmap / t_one, "compile_vmapped_s": compile_k,
                "samples_per_s": k * n * cfg.train.batch_size / t_vmap, "finite_runs": finite}

    dev = jax.devices()[0]
    rows = []
    for k in ks:
        try:
            rows.append(measure_k(k))
        except Exception as e:  # e.g. RESOURCE_EXHAUSTED for K = 64 at paper size
            if "RESOURCE_EXHAUSTED" not in str(e) and "out of memory" not in str(e).lower():
                raise
            rows.append({"K": k, "error": "out of memory"})
        print(json.dumps(rows[-1]), flush=True)

    kind = getattr(dev, "device_kind", dev.platform)
    print(f"\nvmapped sweep, size={args.size}, batch={cfg.train.batch_size}, {n} steps per run, device={kind}, "
          f"precision={args.precision}, group={args.group}; one run alone: {t_one:.3f} s (compile {compile_single:.1f} s)")
    print(f"{'K':>4} {'vmapped s':>10} {'sequential s':>13} {'speedup':>8} {'vs one run':>11} {'samples/s':>11}")
    for r in rows:
        if "error" in r:
            print(f"{r['K']:>4} {r['error']}")
            continue
        seq = f"{r['sequential_s']:.3f}{'*' if r['sequential_extrapolated'] else ''}"
        print(f"{r['K']:>4} {r['vmapped_s']:>10.3f} {seq:>13} {r['speedup']:>8.2f} {r['ratio_to_one']:>10.2f}x "
              f"{r['samples_per_s']:>11.0f}")
    if any(r.get("sequential_extrapolated") for r in rows):
        print("* extrapolated: K x the single-run time")
    if args.json:
        Path(args.json).write_text(json.dumps({"device": kind, "size": args.size, "steps": n,
                                               "batch": cfg.train.batch_size, "precision": args.precision, "group": args.group,
                                               "one_run_s": t_one, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
