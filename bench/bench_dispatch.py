"""Dispatch overhead of a jitted call that takes the ``ExperimentConfig`` as a static argument.

    python bench/bench_dispatch.py                         # this checkout
    python bench/bench_dispatch.py --src /tmp/wt_old       # an older commit (a `git worktree` of it)
    python bench/bench_dispatch.py --json out.json

``jit`` hashes its static arguments on every call (and compares them with ``==`` on a cache hit), so what
a config costs to hash is paid on every dispatch. Measured, each as the median over ``--repeats`` blocks of
``--calls`` calls (the time per call):

- ``hash(cfg)`` alone;
- a jitted ``x + 1`` on a float32[4] with the config as a static argument, against the same function
  with a static int (the floor: what any dispatch costs);
- the same with a fresh but equal config per call (``dataclasses.replace(cfg)``: a cache hit through
  ``__eq__``, as when a caller rebuilds its config);
- ``ctjax.deploy.inference``'s jitted batch call (``make_infer_fn(model).jitted``, the server's call;
  its static part is ``(cfg, proposer, gather_free)``) at batch 1 on the demo config with the straight
  proposer, results blocked on; and the ``hash`` of that static tuple alone.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def per_call_us(fn, calls: int, repeats: int) -> float:
    """Median over ``repeats`` blocks of the mean time of one call in a block of ``calls``, in us."""
    fn()  # warm (compile)
    blocks = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        blocks.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(blocks)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", default=str(ROOT), help="directory to import ctjax from (default: this checkout)")
    ap.add_argument("--config", default=None, help="experiment TOML (default: ctjax/configs/demo.toml of --src)")
    ap.add_argument("--calls", type=int, default=2000, help="calls per timed block (default 2000)")
    ap.add_argument("--repeats", type=int, default=7, help="timed blocks; the median is reported (default 7)")
    ap.add_argument("--no-inference", action="store_true", help="skip the inference batch call")
    ap.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = ap.parse_args(argv)
    if args.calls <= 0 or args.repeats <= 0:
        ap.error(f"--calls and --repeats must be > 0, got {args.calls} and {args.repeats}")
    sys.path.insert(0, str(Path(args.src).resolve()))

    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np

    import ctjax
    from ctjax.config import load_config

    src = Path(ctjax.__file__).resolve().parent
    cfg = load_config(args.config or src / "configs" / "demo.toml")
    x = jnp.zeros((4,), jnp.float32)
    add = lambda x, s: x + 1  # noqa: E731
    f_cfg = jax.jit(add, static_argnums=1)
    f_int = jax.jit(add, static_argnums=1)
    n, r = args.calls, args.repeats
    out = {
        "src": str(src.parent),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
        "calls": n,
        "repeats": r,
        "hash_cfg_us": per_call_us(lambda: hash(cfg), n, r),
        "jit_static_int_us": per_call_us(lambda: f_int(x, 3), n, r),
        "jit_static_cfg_us": per_call_us(lambda: f_cfg(x, cfg), n, r),
        "jit_static_equal_cfg_us": per_call_us(lambda: f_cfg(x, dataclasses.replace(cfg)), n // 4 or 1, r),
        "replace_cfg_us": per_call_us(lambda: dataclasses.replace(cfg), n // 4 or 1, r),
    }
    if not args.no_inference:
        from ctjax.config import replace
        from ctjax.deploy import export, inference

        icfg = replace(cfg, **{"proposer.kind": "straight"})
        model = export.random_model(icfg, 0, proposer="straight")
        s, lt = icfg.data.image_size, inference.text_len(model)
        batch = (np.full((1, s, s, 3), 0.5, np.float32), np.zeros((1, lt), np.int32), np.zeros((1, lt), bool),
                 np.zeros((1, 2), np.float32), np.zeros((1,), bool), np.zeros((1,), bool), np.zeros((1,), np.int32))
        jitted = inference.make_infer_fn(model).jitted
        dev = [jnp.asarray(a) for a in batch]
        static = (model.cfg, model.proposer, False)
        out["hash_static_tuple_us"] = per_call_us(lambda: hash(static), n, r)
        out["infer_batch1_us"] = per_call_us(lambda: jax.block_until_ready(jitted(*dev)), max(n // 10, 1), r)
    for k, v in out.items():
        print(f"{k:26s} {v:.2f}" if isinstance(v, float) else f"{k:26s} {v}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
