"""Where a CE-Adapter training step spends its device time: a jax.profiler trace, summarised.

    python bench/profile_train.py --size paper --steps 20 --precision fp32     # on the GPU
    python bench/profile_train.py --size tiny --steps 5                        # CPU smoke run

Runs ``--steps`` jitted training steps (after a warm-up) under ``jax.profiler.trace``, reads the
xplane file back with ``jax.profiler.ProfileData`` and prints, per device plane, the total time of each
XLA op (the "XLA Ops" line) grouped into classes (convolution / cuDNN, matmul, fusion, reduce, copy /
transpose, scatter / gather, other) and the top ops by time, plus the step's wall time. ``--json``
writes the same summary; ``--keep DIR`` keeps the raw trace for TensorBoard / Perfetto.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

CLASSES = (
    # ("conv" alone would also match XLA's "convert" fusions)
    ("convolution", re.compile(r"convolution|conv2d|cudnn|xmma|fprop|dgrad|wgrad|implicit_gemm|winograd|fft2d",
                               re.I)),
    ("matmul", re.compile(r"dot|gemm|cublas|matmul", re.I)),
    ("scatter/gather", re.compile(r"scatter|gather|dynamic-slice|dynamic_slice|dynamic-update", re.I)),
    ("reduce", re.compile(r"reduce", re.I)),
    ("copy/transpose", re.compile(r"copy|transpose|bitcast", re.I)),
    ("fusion (elementwise)", re.compile(r"fusion", re.I)),
)


def classify(name: str) -> str:
    for cls, rx in CLASSES:
        if rx.search(name):
            return cls
    return "other"


def summarise(xplane: str, steps: int, top: int) -> dict:
    from jax.profiler import ProfileData

    pd = ProfileData.from_file(xplane)
    out = {}
    for plane in pd.planes:
        if not (plane.name.startswith("/device:") or plane.name.startswith("/host:CPU")):
            continue
        lines = {line.name: line for line in plane.lines}
        # GPU planes have an "XLA Ops" line (HLO op names); CPU planes hold thunks in executor lines.
        # (jax 0.11 on CUDA has only the kernel lines "Stream #N(...)"; their events are kernel names).
        wanted = ([n for n in lines if n == "XLA Ops"] or [n for n in lines if n.startswith("Stream")]
                  or [n for n in lines if "XLA" in n and "Modules" not in n])
        if not wanted:
            continue
        by_op = collections.Counter()
        count = collections.Counter()
        for n in wanted:
            for ev in lines[n].events:
                by_op[ev.name] += ev.duration_ns
                count[ev.name] += 1
        total = sum(by_op.values())
        if not total:
            continue
        by_cls = collections.Counter()
        for name, ns in by_op.items():
            by_cls[classify(name)] += ns
        out[plane.name] = {
            "lines": wanted,
            "total_ms_per_step": total / 1e6 / steps,
            "classes_ms_per_step": {k: v / 1e6 / steps for k, v in by_cls.most_common()},
            "top_ops": [{"op": k, "ms_per_step": v / 1e6 / steps, "calls_per_step": count[k] / steps,
                         "class": classify(k)} for k, v in by_op.most_common(top)],
            "all_ops_ms_per_step": {k: v / 1e6 / steps for k, v in by_op.most_common()},
        }
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="paper", choices=("paper", "small", "tiny"))
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--samples", type=int, default=512)
    p.add_argument("--precision", default="fp32", choices=("fp32", "tf32", "bf16"))
    p.add_argument("--config", default=None, help="a TOML to profile instead of bench_config(--size)")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--keep", default=None, help="keep the raw trace in this directory")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_default_matmul_precision",
                      {"fp32": "highest", "tf32": "tensorfloat32", "bf16": "default"}[args.precision])
    from ctjax.training import stage2 as train
    from ctjax.config import load_config
    from ctjax.training.sweep import synthetic_data
    from torch_reference import bench_config

    cfg = load_config(args.config) if args.config else bench_config(args.size)
    if args.precision == "bf16":
        from ctjax.config import replace

        cfg = replace(cfg, **{"train.compute_dtype": "bfloat16"})
    data = train.TrainData(*(jax.device_put(x) for x in synthetic_data(cfg, args.samples, 0)))
    state = train.init_state(cfg, jax.random.key(0))
    hp = train.hparams_from_config(cfg)
    step_fn, _ = train.make_train(cfg)
    step = jax.jit(step_fn, donate_argnums=0)
    t0 = time.perf_counter()
    for _ in range(3):
        state, m = step(state, hp, data)
    jax.block_until_ready(m)
    print(f"compile + 3 warm-up steps: {time.perf_counter() - t0:.1f} s", flush=True)
    t0 = time.perf_counter()
    for _ in range(args.steps):
        state, m = step(state, hp, data)
    jax.block_until_ready(m)
    wall = (time.perf_counter() - t0) / args.steps
    trace_dir = args.keep or tempfile.mkdtemp(prefix="ctjax_prof_")
    with jax.profiler.trace(trace_dir):
        for _ in range(args.steps):
            state, m = step(state, hp, data)
        jax.block_until_ready(m)
    files = sorted(glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True))
    if not files:
        print(f"no xplane file under {trace_dir}", file=sys.stderr)
        return 1
    summary = summarise(files[-1], args.steps, args.top)
    dev = jax.devices()[0]
    report = {"device": getattr(dev, "device_kind", dev.platform), "size": args.size, "precision": args.precision,
              "batch": cfg.train.batch_size, "wall_ms_per_step": 1e3 * wall, "planes": summary}
    print(f"\n{report['device']}: size={args.size} batch={cfg.train.batch_size} precision={args.precision}: "
          f"wall {1e3 * wall:.2f} ms/step (untraced)")
    for plane, s in summary.items():
        print(f"\n[{plane}] op time {s['total_ms_per_step']:.2f} ms/step")
        for cls, ms in s["classes_ms_per_step"].items():
            print(f"  {cls:<22} {ms:8.3f} ms  {100 * ms / s['total_ms_per_step']:5.1f}%")
        print(f"  top {len(s['top_ops'])} ops:")
        for o in s["top_ops"]:
            print(f"    {o['ms_per_step']:8.3f} ms  x{o['calls_per_step']:<5.1f} {o['class']:<20} {o['op'][:90]}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
