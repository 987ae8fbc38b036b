"""Wall time of the first CE-Adapter initialisation in a process (compile + run, no compilation cache).

    python bench/bench_init.py                       # this checkout
    python bench/bench_init.py --src /tmp/wt_old     # an older commit (a `git worktree` of it)

For the tests' tiny config (tests/conftest.py ``make_tiny_cfg``) and the demo config, eagerly
(``adapter.init(key, adapter.arch(cfg.adapter, cfg.data))``) and under ``jax.jit`` (as stage 2 calls it), in one fresh process: on CPU the
time is almost all XLA compilation, which grows with the number of random ops in the program.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", default=str(ROOT), help="directory to import ctjax from (default: this checkout)")
    args = ap.parse_args(argv)
    src = Path(args.src).resolve()
    sys.path.insert(0, str(src))
    sys.path.insert(0, str(ROOT / "tests"))

    import jax

    jax.config.update("jax_enable_compilation_cache", False)
    from conftest import make_tiny_cfg

    from ctjax.config import load_config
    from ctjax.models import adapter

    out = {}
    for name, cfg in (("tiny", make_tiny_cfg()), ("demo", load_config(src / "ctjax" / "configs" / "demo.toml"))):
        t0 = time.perf_counter()
        m = adapter.arch(cfg.adapter, cfg.data)
        jax.block_until_ready(adapter.init(jax.random.key(0), m))
        t1 = time.perf_counter()
        jax.block_until_ready(jax.jit(adapter.init, static_argnums=1)(jax.random.key(0), m))
        out[f"{name}_eager_s"], out[f"{name}_jit_s"] = t1 - t0, time.perf_counter() - t1
    for k, v in out.items():
        print(f"{k:14s} {v:.2f}")
    return out


if __name__ == "__main__":
    main()
