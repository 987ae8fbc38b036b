"""End-to-end dataset generation (`ctjax generate`: scenes, render, tasks, top-down maps, shards and
checksums) with the host work in 0 (one process) or N worker processes beside the rendering process.

    python bench/bench_generate.py --num 3000 --resolution 64 --workers 0,2 [--reps 3] [--json F]
    python bench/bench_generate.py --num 600 --resolution 128 --workers 0 --generators v1,v2 --reps 3

With `--generators v1,v2` each generator runs (alternating, rep by rep) at the first worker count and the
ratio is to the first generator (issue 31: v2's scenes/s within 1.5x of v1's).

Each run is a fresh `python -m ctjax.cli generate` process into an empty directory (JAX start-up and
the renderer's compile included, as a user sees it); the script prints the wall time and samples/s per
worker count (median over reps), the ratio to the first (baseline) worker count measured in the same
run, and checks that every run wrote the same shards (manifest checksums).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


_ENV = dict(os.environ)  # the runs' environment, as given (before this process changes its own below)


def one_run(num: int, resolution: int, workers: int, seed: int, shard_size: int,
            generator: str | None = None) -> tuple[float, list]:
    out = Path(tempfile.mkdtemp(prefix="bench_gen_"))
    try:
        cmd = [sys.executable, "-m", "ctjax.cli", "generate", "--num", str(num), "--out", str(out / "d"),
               "--seed", str(seed), "--resolution", str(resolution), "--shard-size", str(shard_size),
               "--workers", str(workers), "--no-progress"] + (["--generator", generator] if generator else [])
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL, env=_ENV)
        wall = time.perf_counter() - t0
        m = json.loads((out / "d" / "manifest.json").read_text())
        return wall, [s["sha256"] for s in m["shards"]]
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--num", type=int, default=3000)
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--workers", default="0,2", help="comma-separated worker counts; the first is the baseline")
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shard-size", type=int, default=256)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--generators", default=None, help="comma-separated generators (v1,v2): compare them instead")
    a = ap.parse_args(argv)
    counts = [int(x) for x in a.workers.split(",")]
    # this process only names the device: it must not take the GPU's memory (XLA preallocates 75% by
    # default) from the `generate` runs it starts, which get the environment as it was given
    os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    import jax

    dev = f"{jax.default_backend()} ({jax.devices()[0].device_kind}), {os.cpu_count()} CPU cores"
    print(f"device: {dev}; jax {jax.__version__}; python {platform.python_version()}; "
          f"{a.num} samples at {a.resolution}x{a.resolution}, reps {a.reps}")
    if a.generators:
        return compare_generators(a, counts[0], dev)
    rows, ref = [], None
    for w in counts:
        walls = []
        for _ in range(a.reps):
            wall, sha = one_run(a.num, a.resolution, w, a.seed, a.shard_size)
            walls.append(wall)
            if ref is None:
                ref = sha
            elif sha != ref:
                raise SystemExit(f"workers={w}: the shards differ from workers={counts[0]}'s (checksums)")
        med = statistics.median(walls)
        rows.append({"workers": w, "wall_s": med, "walls_s": walls, "samples_per_s": a.num / med})
    base = rows[0]["wall_s"]
    print(f"{'workers':>8} {'wall s':>8} {'samples/s':>10} {'speed-up':>9}")
    for r in rows:
        r["speedup"] = base / r["wall_s"]
        print(f"{r['workers']:>8} {r['wall_s']:>8.1f} {r['samples_per_s']:>10.1f} {r['speedup']:>8.2f}x")
    print("same shards (checksums) for every worker count: yes")
    if a.json:
        a.json.write_text(json.dumps({"device": dev, "num": a.num, "resolution": a.resolution, "rows": rows,
                                      "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}, indent=1))
    return 0


def compare_generators(a, workers: int, dev: str) -> int:
    gens = [g.strip() for g in a.generators.split(",") if g.strip()]
    walls: dict[str, list[float]] = {g: [] for g in gens}
    for _ in range(a.reps):  # alternate, so a change in machine load hits both alike
        for g in gens:
            walls[g].append(one_run(a.num, a.resolution, workers, a.seed, a.shard_size, g)[0])
    rows = [{"generator": g, "workers": workers, "wall_s": statistics.median(w), "walls_s": w,
             "samples_per_s": a.num / statistics.median(w)} for g, w in walls.items()]
    print(f"{'generator':>9} {'wall s':>8} {'samples/s':>10} {'time ratio':>10}")
    for r in rows:
        r["time_ratio"] = r["wall_s"] / rows[0]["wall_s"]
        print(f"{r['generator']:>9} {r['wall_s']:>8.1f} {r['samples_per_s']:>10.1f} {r['time_ratio']:>9.2f}x")
    if a.json:
        a.json.write_text(json.dumps({"device": dev, "num": a.num, "resolution": a.resolution, "rows": rows,
                                      "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
