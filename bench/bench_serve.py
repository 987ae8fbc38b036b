"""Load test of `ctjax serve`: N concurrent clients on loopback, a bounded number of requests, latency
percentiles. Runs on CPU and GPU alike (the server process uses whatever JAX device it finds).

    python bench/bench_serve.py                                  # paper-size model, random weights
    python bench/bench_serve.py --model RUN --clients 8 --requests 400
    python bench/bench_serve.py --url http://127.0.0.1:8000      # an already running server

Without ``--model`` it writes a model directory with random weights for ``--config`` (default
experiments/paper.toml: 64x64 inputs, ResNet-18-sized CE-Adapter) and the ``--proposer`` (vl_tracer =
MiniLM-L6 backbone + trainable parts, or straight), then starts ``python -m ctjax.cli serve`` on a free
port in a subprocess (so clients and server do not share a GIL), waits for its warm-up (every batch
bucket compiled), sends ``--warmup-requests`` unmeasured requests, then ``--requests`` measured ones
from ``--clients`` threads, each a ``CrossTracerClient`` with its own keep-alive connection, one 64x64
PNG frame, an instruction, a goal pixel and ``--embodiments`` embodiments per request.

Prints (and with ``--json`` writes) latency p50/p90/p99/mean/max in ms, throughput, the server-side
medians (queue, infer) and the mean rows per device call. Exits 1 if any request failed.
``--direct`` instead times the jitted inference function in-process at batch sizes 1, 4 and 16.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ctjax.deploy.client import CrossTracerClient  # noqa: E402

EMBODIMENTS = ("human", "legged", "wheeled", "bicycle")


def build_model(config: str, proposer: str, out_dir: Path) -> Path:
    from ctjax.deploy import export
    from ctjax.config import load_config, replace

    cfg = load_config(config)
    if proposer == "straight":
        cfg = replace(cfg, **{"proposer.kind": "straight"})
    m = export.random_model(cfg, 0, proposer=proposer)
    export.save_model(out_dir, cfg, m.adapter_params, m.tracer_params)
    return out_dir


def start_server(model_dir: Path, args) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "ctjax.cli", "serve", str(model_dir), "--host", "127.0.0.1", "--port", "0",
           "--max-batch", str(args.max_batch), "--max-wait-ms", str(args.max_wait_ms)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    deadline = time.time() + args.startup_timeout
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        print("  server:", line.rstrip(), flush=True)
        if "listening on" in line:
            return proc, line.strip().split()[-1]
    proc.kill()
    raise RuntimeError(f"server did not start:\n{proc.stderr.read()[-4000:]}")


def run_load(url: str, args) -> dict:
    rng = np.random.default_rng(0)
    s = args.image_size
    frames = [(rng.random((s, s, 3)) * 255).astype(np.uint8) for _ in range(16)]
    instructions = ["go to the red door", "follow the sidewalk to the bench", "turn left at the tree"]
    embs = EMBODIMENTS[: args.embodiments]

    def one(client, i):
        return client.trace(frames[i % len(frames)], instructions[i % 3],
                            [float(rng.uniform(4, s - 4)), float(rng.uniform(4, s / 2))], embs)

    with CrossTracerClient(url, timeout=120) as c:
        health = c.health()
        for i in range(args.warmup_requests):
            one(c, i)
    lat, server_t, errors = [], [], []
    lock = threading.Lock()
    counter = iter(range(args.requests))
    t_stop = time.perf_counter() + args.max_seconds

    def worker():
        with CrossTracerClient(url, timeout=120) as client:
            while time.perf_counter() < t_stop:
                with lock:
                    i = next(counter, None)
                if i is None:
                    return
                t0 = time.perf_counter()
                try:
                    out = one(client, i)
                except Exception as e:  # noqa: BLE001 - counted, reported, exit code 1
                    with lock:
                        errors.append(repr(e))
                    continue
                dt = (time.perf_counter() - t0) * 1000.0
                with lock:
                    lat.append(dt)
                    server_t.append(out["timing"])

    threads = [threading.Thread(target=worker) for _ in range(args.clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    lat_a = np.asarray(lat) if lat else np.zeros(1)
    med = lambda k: float(np.median([t[k] for t in server_t])) if server_t else float("nan")  # noqa: E731
    return {
        "url": url,
        "device": health.get("device"),
        "model": health.get("model"),
        "clients": args.clients,
        "embodiments_per_request": len(embs),
        "requests_ok": len(lat),
        "errors": len(errors),
        "first_errors": errors[:5],
        "wall_s": wall,
        "throughput_rps": len(lat) / wall if wall > 0 else 0.0,
        "latency_ms": {"p50": float(np.percentile(lat_a, 50)), "p90": float(np.percentile(lat_a, 90)),
                       "p99": float(np.percentile(lat_a, 99)), "mean": float(lat_a.mean()), "max": float(lat_a.max())},
        "server_median_ms": {"decode": med("decode_ms"), "queue": med("queue_ms"), "infer": med("infer_ms"),
                             "total": med("total_ms")},
        "mean_batch_rows": float(np.mean([t["batch_rows"] for t in server_t])) if server_t else 0.0,
    }


def direct(model_dir: Path, args) -> dict:
    """The jitted inference function alone (no HTTP, no batching thread), per batch size."""
    from ctjax.deploy import export, inference

    model = export.load_model(model_dir)
    fn = inference.cached_infer_fn(model)
    rng = np.random.default_rng(0)
    s = args.image_size
    out = {}
    for b in (1, 4, 16):
        frames = [(rng.random((s, s, 3)) * 255).astype(np.uint8) for _ in range(b)]
        goals = [[float(rng.uniform(4, s - 4)), float(rng.uniform(4, s / 2))] for _ in range(b)]
        rows, _ = inference.prepare_rows(model, frames, ["go to the red door"] * b, goals, ["wheeled"])
        np.asarray(fn(*rows)["trace"])  # compile
        times = []
        for _ in range(args.direct_repeats):
            t0 = time.perf_counter()
            np.asarray(fn(*rows)["trace"])
            times.append((time.perf_counter() - t0) * 1000.0)
        out[b] = {"median_ms": float(np.median(times)), "per_row_ms": float(np.median(times)) / b}
        print(f"direct B={b:<3} median {out[b]['median_ms']:.1f} ms  ({out[b]['per_row_ms']:.1f} ms/row)", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="run or model directory (default: random weights for --config)")
    ap.add_argument("--config", default=str(ROOT / "experiments" / "paper.toml"))
    ap.add_argument("--proposer", choices=("vl_tracer", "straight"), default="vl_tracer")
    ap.add_argument("--url", help="benchmark an already running server instead of starting one")
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--warmup-requests", type=int, default=10)
    ap.add_argument("--max-seconds", type=float, default=300.0, help="stop measuring after this long")
    ap.add_argument("--embodiments", type=int, default=1, choices=(1, 2, 3, 4))
    ap.add_argument("--image-size", type=int, default=64, help="side of the sent frames")
    ap.add_argument("--max-batch", type=int, default=16)
    ap.add_argument("--max-wait-ms", type=float, default=2.0)
    ap.add_argument("--startup-timeout", type=float, default=900.0)
    ap.add_argument("--json", help="write the result here")
    ap.add_argument("--direct", action="store_true", help="time the jitted inference function in-process instead")
    ap.add_argument("--direct-repeats", type=int, default=20)
    args = ap.parse_args(argv)
    if args.direct:
        tmp = Path(tempfile.mkdtemp(prefix="ctjax-bench-"))
        model_dir = Path(args.model) if args.model else build_model(args.config, args.proposer, tmp / "model")
        res = direct(model_dir, args)
        if args.json:
            Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
        return 0

    proc = None
    try:
        if args.url:
            url = args.url
        else:
            tmp = Path(tempfile.mkdtemp(prefix="ctjax-bench-"))
            model_dir = Path(args.model) if args.model else build_model(args.config, args.proposer, tmp / "model")
            proc, url = start_server(model_dir, args)
        res = run_load(url, args)
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
    res["proposer"] = (res.get("model") or {}).get("proposer")
    lat = res["latency_ms"]
    print(f"device {res['device']}, proposer {res['proposer']}, {res['clients']} clients, "
          f"{res['embodiments_per_request']} embodiment(s)/request, {res['requests_ok']} ok, {res['errors']} errors")
    print(f"latency ms: p50 {lat['p50']:.1f}  p90 {lat['p90']:.1f}  p99 {lat['p99']:.1f}  mean {lat['mean']:.1f}  "
          f"max {lat['max']:.1f};  throughput {res['throughput_rps']:.1f} req/s")
    sm = res["server_median_ms"]
    print(f"server medians ms: decode {sm['decode']:.2f}  queue {sm['queue']:.2f}  infer {sm['infer']:.2f}  "
          f"total {sm['total']:.2f};  mean rows per device call {res['mean_batch_rows']:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 1 if res["errors"] or not res["requests_ok"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
