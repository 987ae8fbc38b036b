"""CE-Adapter training throughput: ctjax (jit + lax.scan) vs PyTorch eager vs torch.compile, same device.

    python bench/bench_train.py --size paper --steps 200            # on the GPU: the paper's settings
    python bench/bench_train.py --size small --steps 20 --frameworks jax,torch   # CPU smoke run

Paper settings: 64x64 RGB, batch 64, Adam lr 1e-4, L_CE with (1.0, 1.0, 1.0, 0.05), the ResNet-18-layout
CE-Adapter of experiments/paper.toml. Both implementations train on the same synthetic device-resident
dataset (``ctjax.training.sweep.synthetic_data``), draw a random batch per step on the device and run one Adam step;
timings exclude compilation (a warm-up is run first) and end with a device synchronisation.

Reports samples/s, the model FLOPs per training sample from XLA's cost analysis of the lowered train step
(``jax.jit(step).lower(...).cost_analysis()``, forward + backward + Adam, divided by the batch),
and the fraction of the device's peak (``--peak-tflops``, default from the device name and ``--precision``).

``--precision``: ``fp32`` (full f32 matmuls: jax "highest", torch TF32 off), ``tf32`` (jax "tensorfloat32",
torch TF32 on), ``bf16`` (mixed precision on both sides: ctjax ``train.compute_dtype = "bfloat16"``, bf16
activations and matmuls on f32 master weights; torch autocast to bfloat16). The report says which.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

# Dense peak TFLOP/s (no sparsity) by device-name fragment and precision.
PEAKS = {
    "H100 80GB HBM3": {"fp32": 67.0, "tf32": 494.7, "bf16": 989.4},  # SXM
    "H100 PCIe": {"fp32": 51.0, "tf32": 378.0, "bf16": 756.0},
    "H100": {"fp32": 67.0, "tf32": 494.7, "bf16": 989.4},
    "H200": {"fp32": 67.0, "tf32": 494.7, "bf16": 989.4},
    "A100": {"fp32": 19.5, "tf32": 156.0, "bf16": 312.0},
    "RTX 4090": {"fp32": 82.6, "tf32": 82.6, "bf16": 165.2},
}


def peak_tflops(device_kind: str, precision: str) -> float | None:
    for frag, table in PEAKS.items():
        if frag.lower() in device_kind.lower():
            return table[precision]
    return None


def flops_of(compiled) -> float:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return float(ca.get("flops", float("nan"))) if ca else float("nan")


def model_flops(fn, *args) -> float:
    """XLA's FLOP count of ``jit(fn)(*args)`` from the HLO lowered for the CPU (any host has that backend;
    the CUDA lowering's cost analysis carries no FLOP count, and the compiled CUDA module leaves out the
    convolutions that become cuDNN calls)."""
    import jax

    f = flops_of(jax.jit(fn).lower(*args))
    if f != f:  # NaN
        f = flops_of(jax.jit(fn).trace(*args).lower(lowering_platforms=("cpu",)))
    return f


# ------------------------------------------------------------------------------------------------- jax
def bench_jax(cfg, data_np, steps: int, warmup: int, precision: str, loop: str = "scan") -> dict:
    import jax

    jax.config.update("jax_default_matmul_precision",
                      {"fp32": "highest", "tf32": "tensorfloat32", "bf16": "default"}[precision])
    from ctjax.training import stage2 as train
    from ctjax.config import replace

    if precision == "bf16":  # mixed precision, as torch.autocast: bf16 activations, f32 master weights
        cfg = replace(cfg, **{"train.compute_dtype": "bfloat16"})

    data = train.TrainData(*(jax.device_put(x) for x in data_np))
    state = train.init_state(cfg, jax.random.key(0))
    hp = train.hparams_from_config(cfg)
    step_fn, chunk_fn = train.make_train(cfg)
    flops_step = model_flops(step_fn, state, hp, data)
    batch = train.gather_batch(cfg, data, state.key, 0)
    flops_fwd = model_flops(lambda p, *b: train.loss_fn(cfg, p, hp, *b)[0], state.params, *batch)
    if loop == "scan":
        chunk = jax.jit(chunk_fn, static_argnums=3, donate_argnums=0)
    else:  # one jitted step per call (what train.fit does on the CPU: XLA:CPU convs are slow inside scan)
        step_jit = jax.jit(step_fn, donate_argnums=0)

        def chunk(state, hp, data, n):
            for _ in range(n):
                state, m = step_jit(state, hp, data)
            return state, jax.tree_util.tree_map(lambda x: x[None], m)
    t0 = time.perf_counter()
    state, m = chunk(state, hp, data, steps)  # compile + one pass (the warm-up)
    jax.block_until_ready(m)
    t_compile = time.perf_counter() - t0
    times = []
    for _ in range(max(1, warmup)):
        t0 = time.perf_counter()
        state, m = chunk(state, hp, data, steps)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    dt = min(times)
    b = cfg.train.batch_size
    return {"framework": "jax" if loop == "scan" else "jax (step loop)", "samples_per_s": b * steps / dt, "step_ms": 1e3 * dt / steps,
            "compile_s": t_compile,
            "flops_per_sample_train": flops_step / b, "flops_per_sample_forward": flops_fwd / b,
            "final_loss": float(m["loss"][-1])}


# ----------------------------------------------------------------------------------------------- torch
def bench_torch(cfg, data_np, steps: int, warmup: int, precision: str, compiled: bool, device: str) -> dict:
    import numpy as np
    import torch

    from torch_reference import CEAdapter, ce_loss, config_tables

    torch.manual_seed(0)
    if device.startswith("cuda"):
        torch.backends.cuda.matmul.allow_tf32 = precision == "tf32"
        torch.backends.cudnn.allow_tf32 = precision == "tf32"
        torch.backends.cudnn.benchmark = True
    a, d = config_tables(cfg)
    model = CEAdapter(a, d).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr, betas=(cfg.optim.b1, cfg.optim.b2), eps=cfg.optim.eps,
                           **({"fused": True} if device.startswith("cuda") else {"foreach": True}))
    rgb, t_init, ref, cost, pairs = (torch.as_tensor(np.array(x)).to(device) for x in data_np)
    cost = cost.float()
    pairs = pairs.long()
    b = cfg.train.batch_size
    w = (cfg.loss.trace, cfg.loss.trav, cfg.loss.cost, cfg.loss.smooth)
    gen = torch.Generator(device=device).manual_seed(0)
    amp = precision == "bf16"

    def loss_of(images, t0, emb, r, c):
        with torch.autocast(device_type="cuda" if device.startswith("cuda") else "cpu", dtype=torch.bfloat16, enabled=amp):
            out = model(images, t0, emb, cfg.adapter.delta_max)
        out = {k: v.float() for k, v in out.items()}
        return ce_loss(out, r, c, w, cfg.loss.sensitivity, cfg.loss.cost_scale)

    loss_fn = torch.compile(loss_of) if compiled else loss_of

    def step():
        idx = torch.randint(0, pairs.shape[0], (b,), device=device, generator=gen)
        s, e = pairs[idx, 0], pairs[idx, 1]
        loss = loss_fn(rgb[s].float() / 255.0, t_init[s], e, ref[s, e], cost[s, e])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss

    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    t0 = time.perf_counter()
    for _ in range(3):  # compile / autotune / warm caches
        step()
    sync()
    t_compile = time.perf_counter() - t0
    times = []
    for _ in range(max(1, warmup)):
        t0 = time.perf_counter()
        for _ in range(steps):
            loss = step()
        sync()
        times.append(time.perf_counter() - t0)
    dt = min(times)
    return {"framework": "torch.compile" if compiled else "torch eager", "samples_per_s": b * steps / dt,
            "step_ms": 1e3 * dt / steps, "compile_s": t_compile, "final_loss": float(loss.detach())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="paper", choices=("paper", "small", "tiny"), help="CE-Adapter size")
    p.add_argument("--batch", type=int, default=None, help="batch size (default: the size's, paper 64)")
    p.add_argument("--samples", type=int, default=1024, help="synthetic dataset size (device resident)")
    p.add_argument("--steps", type=int, default=200, help="steps per timed repetition")
    p.add_argument("--reps", type=int, default=3, help="timed repetitions (the fastest is reported)")
    p.add_argument("--frameworks", default="jax,torch,torch_compile",
                   help="any of jax (lax.scan chunks), jax_step (a jitted step per call), torch, torch_compile")
    p.add_argument("--precision", default="fp32", choices=("fp32", "tf32", "bf16"))
    p.add_argument("--peak-tflops", type=float, default=None, help="device peak for the utilisation figure")
    p.add_argument("--torch-device", default=None, help="default: cuda if available, else cpu")
    p.add_argument("--torch-threads", type=int, default=None, help="torch.set_num_threads (CPU runs)")
    p.add_argument("--flops-only", action="store_true", help="print XLA's FLOPs per training sample and exit")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)

    import jax

    from ctjax.config import replace
    from ctjax.training.sweep import synthetic_data
    from torch_reference import bench_config

    cfg = bench_config(args.size)
    if args.batch:
        cfg = replace(cfg, **{"train.batch_size": args.batch})
    data = synthetic_data(cfg, args.samples, 0)
    data_np = tuple(jax.device_get(x) for x in data)
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", dev.platform)
    if args.flops_only:
        from ctjax.training import stage2 as train

        d = train.TrainData(*(jax.device_put(x) for x in data_np))
        st = train.init_state(cfg, jax.random.key(0))
        step_fn, _ = train.make_train(cfg)
        f = model_flops(step_fn, st, train.hparams_from_config(cfg), d)
        b = cfg.train.batch_size
        print(json.dumps({"device": kind, "size": args.size, "batch": b, "flops_per_step": f,
                          "flops_per_sample_train": f / b,
                          "params": int(sum(x.size for x in jax.tree_util.tree_leaves(st.params)))}))
        return 0
    peak = args.peak_tflops or peak_tflops(kind, args.precision)
    results = []
    fws = [f.strip() for f in args.frameworks.split(",") if f.strip()]
    flops = None
    for fw in fws:
        if fw in ("jax", "jax_step"):
            r = bench_jax(cfg, data_np, args.steps, args.reps, args.precision, "scan" if fw == "jax" else "step")
            flops = r["flops_per_sample_train"]
        else:
            import torch

            tdev = args.torch_device or ("cuda" if torch.cuda.is_available() else "cpu")
            if args.torch_threads:
                torch.set_num_threads(args.torch_threads)
            r = bench_torch(cfg, data_np, args.steps, args.reps, args.precision, fw == "torch_compile", tdev)
            r["device"] = tdev
        results.append(r)
        print(json.dumps(r), flush=True)
    if flops is not None:
        for r in results:
            r["achieved_tflops"] = r["samples_per_s"] * flops / 1e12
            r["peak_fraction"] = r["achieved_tflops"] / peak if peak else math.nan
    base = {r["framework"]: r["samples_per_s"] for r in results}
    report = {"device": kind, "platform": dev.platform, "size": args.size, "batch": cfg.train.batch_size,
              "precision": args.precision, "peak_tflops": peak, "steps": args.steps, "results": results}
    print(f"\nCE-Adapter training, size={args.size}, batch={cfg.train.batch_size}, precision={args.precision}, "
          f"device={kind}")
    if flops is not None:
        print(f"model FLOPs per training sample (XLA cost analysis, fwd+bwd+Adam): {flops / 1e9:.3f} GFLOP")
    print(f"{'framework':<15} {'samples/s':>11} {'ms/step':>9} {'TFLOP/s':>9} {'of peak':>8} {'vs eager':>9} {'vs compile':>10}")
    for r in results:
        ve = r["samples_per_s"] / base["torch eager"] if "torch eager" in base else math.nan
        vc = r["samples_per_s"] / base["torch.compile"] if "torch.compile" in base else math.nan
        print(f"{r['framework']:<15} {r['samples_per_s']:>11.1f} {r['step_ms']:>9.2f} {r.get('achieved_tflops', math.nan):>9.3f} "
              f"{100 * r.get('peak_fraction', math.nan):>7.2f}% {ve:>9.2f} {vc:>10.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
