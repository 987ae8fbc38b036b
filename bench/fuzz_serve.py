"""Hostile-client loops against `ctjax serve` (issue 17), loopback only, bounded in count and time.

    python bench/fuzz_serve.py                          # all phases, defaults below
    python bench/fuzz_serve.py --mutations 5000 --seed 1 --json fuzz.json

Starts ``python -m ctjax.cli serve`` in a subprocess on a free 127.0.0.1 port (a tiny model with random
weights and the straight-line proposer: the HTTP layer is what is tested, and the model size changes
only the inference time), then runs

1. ``cases``: the 202 hand-written malformed requests of ``tests/test_serve_fuzz.py`` (expected status
   per case) against the server's limits as configured here;
2. ``mutations``: ``--mutations`` random mutations (seeded) of valid requests (byte flips, inserted
   CR/LF/NUL, deleted or duplicated spans, duplicated or inserted headers, wrong Content-Length,
   truncation, nasty JSON values substituted for a field), one connection each, ``--parallel`` at a
   time; counts answers by class (2xx: the mutation left a valid request), 5xx, "no answer" (closed
   without a status line) and hangs (no answer within ``3 * request timeout + 5`` s);
3. ``slowloris``: ``--slow-connections`` connections that send one header byte every 0.5 s; counts how
   many the server still holds after the header timeout + 2 s, and times a normal request meanwhile;
4. ``memory``: ``--images`` concurrent requests with a ``--image-side`` square PNG each (a smooth
   gradient, so it fits the body limit), against servers with ``--max-decodes`` 4 and 16 (16 = one per
   request, i.e. unbounded here); reports the server's peak RSS (``VmHWM``) before and after.

Exits 1 on any 5xx, hang or unexpected status in phase 1, any 5xx or hang in phase 2, or a slow
connection still held in phase 3.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def build_model(out_dir: Path) -> Path:
    from conftest import make_tiny_cfg

    from ctjax.deploy import export

    cfg = make_tiny_cfg(**{"proposer.kind": "straight"})
    m = export.random_model(cfg, 0)
    export.save_model(out_dir, cfg, m.adapter_params)
    return out_dir


def start_server(model_dir: Path, extra: list[str]) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "ctjax.cli", "serve", str(model_dir), "--host", "127.0.0.1", "--port", "0",
           "--no-warmup", *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    deadline = time.time() + 300
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise SystemExit(f"server exited with {proc.wait()}")
        if "listening on" in line:
            return proc, int(line.strip().rsplit(":", 1)[1])
    proc.kill()
    raise SystemExit("server did not start")


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def exchange(port: int, data: bytes, timeout: float) -> tuple[str, float]:
    """Send ``data`` on a fresh connection; the class of the answer ('2xx', '4xx', '5xx', 'none', 'hang')."""
    t0 = time.monotonic()
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
            try:
                s.sendall(data)
            except (BrokenPipeError, ConnectionResetError):
                pass
            got = b""
            while True:
                while b"\r\n\r\n" not in got:
                    chunk = s.recv(4096)
                    if not chunk:
                        break
                    got += chunk
                if got.startswith(b"HTTP/1.1 100 ") and b"\r\n\r\n" in got:
                    got = got.split(b"\r\n\r\n", 1)[1]  # an interim 100 Continue: read the final answer
                    continue
                break
    except TimeoutError:
        return "hang", time.monotonic() - t0
    except ConnectionResetError:
        return "none", time.monotonic() - t0
    parts = got.split(b" ", 2)
    if len(parts) < 2 or not parts[0].startswith(b"HTTP/1.1") or not parts[1].isdigit():
        return "none", time.monotonic() - t0
    return f"{parts[1][:1].decode()}xx", time.monotonic() - t0


# ------------------------------------------------------------------------------------------ mutations
NASTY = [None, True, -1, 0, 1e308, -1e308, "", "\u0000", "\ud800", [], {}, [[[]]], "x" * 3000, 2**62,
         [1e308, 1e308], ["human"] * 70, {"a": [1] * 100}, "../../etc/passwd", "human,legged", [None, None]]


def seeds() -> list[bytes]:
    from ctjax.deploy.client import encode_image

    rng = np.random.default_rng(0)
    png = encode_image((rng.random((16, 16, 3)) * 255).astype(np.uint8))
    jpg = encode_image((rng.random((16, 16, 3)) * 255).astype(np.uint8), "jpeg")
    body = json.dumps({"image": base64.b64encode(png).decode(), "instruction": "go to the door", "goal_px": [8, 8],
                       "embodiments": ["human", "legged"]}).encode()

    def post(path, ctype, b):
        return (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {ctype}\r\nContent-Length: {len(b)}\r\n"
                f"Connection: close\r\n\r\n").encode() + b

    return [post("/v1/trace", "application/json", body),
            post("/v1/trace?goal_px=8,8&embodiments=wheeled", "image/png", png),
            post("/v1/trace?goal_px=3,4&instruction=left", "image/jpeg", jpg),
            b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"]


def mutate(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    op = rng.randrange(10)
    if op == 0:  # flip bytes
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    elif op == 1:  # insert CR / LF / NUL / space / colon
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b)):0] = rng.choice([b"\r", b"\n", b"\0", b" ", b":", b"\r\n", b"\t"])
    elif op == 2:  # delete a span
        i = rng.randrange(len(b))
        del b[i : i + rng.randint(1, 64)]
    elif op == 3:  # duplicate a span
        i = rng.randrange(len(b))
        b[i:i] = b[i : i + rng.randint(1, 64)]
    elif op == 4:  # duplicate a header line
        head, sep, rest = bytes(b).partition(b"\r\n\r\n")
        lines = head.split(b"\r\n")
        if len(lines) > 1:
            lines.insert(rng.randint(1, len(lines)), rng.choice(lines[1:]))
        b = bytearray(b"\r\n".join(lines) + sep + rest)
    elif op == 5:  # insert a header
        i = bytes(b).find(b"\r\n") + 2
        b[i:i] = rng.choice([b"Content-Length: 5\r\n", b"Transfer-Encoding: chunked\r\n", b"Expect: 100-continue\r\n",
                             b"Host: evil\r\n", b"Content-Length: -1\r\n", b"X: " + b"v" * 9000 + b"\r\n",
                             b"Content-Type: text/plain\r\n", b"Connection: keep-alive, close\r\n"])
    elif op == 6:  # wrong Content-Length
        import re

        b = bytearray(re.sub(rb"Content-Length: \d+", b"Content-Length: " + str(rng.choice(
            [0, 1, rng.randrange(10**6), 10**20, len(b) * 2])).encode(), bytes(b), count=1))
    elif op == 7:  # truncate
        b = b[: rng.randrange(len(b))]
    elif op == 8:  # a nasty JSON value for one field
        head, sep, rest = bytes(b).partition(b"\r\n\r\n")
        try:
            obj = json.loads(rest)
        except ValueError:
            return bytes(b)
        obj[rng.choice(["image", "instruction", "goal_px", "embodiments", "extra"])] = rng.choice(NASTY)
        body = json.dumps(obj).encode()
        import re

        head = re.sub(rb"Content-Length: \d+", b"Content-Length: " + str(len(body)).encode(), head)
        b = bytearray(head + sep + body)
    else:  # method / version / target
        first, sep, rest = bytes(b).partition(b"\r\n")
        words = first.split(b" ")
        k = rng.randrange(len(words))
        words[k] = rng.choice([b"BREW", b"HTTP/1.2", b"/../x", b"*", b"HTTP/1.0", b"get", b"/v1/trace?" + b"a=" * 50,
                               b"http://h/v1/trace", b""])
        b = bytearray(b" ".join(words) + sep + rest)
    return bytes(b)


# ---------------------------------------------------------------------------------------------- phases
def phase_cases(port: int, request_timeout: float) -> dict:
    import test_serve_fuzz as t

    t.PORT[0] = port
    with ThreadPoolExecutor(8) as pool:
        results = list(pool.map(lambda c: t.exchange(c[1], timeout=3 * request_timeout + 5), t.CASES))
    counts, wrong = {}, []
    for (name, _, want), r in zip(t.CASES, results):
        try:
            status = int(r["status_line"][1])
        except (IndexError, ValueError):
            status = None
        cls = "none" if status is None else f"{status // 100}xx"
        counts[cls] = counts.get(cls, 0) + 1
        if status != want or not r["closed"]:
            wrong.append({"case": name, "status": status, "expected": want, "closed": r["closed"]})
    return {"cases": len(t.CASES), "by_class": counts, "unexpected": wrong,
            "max_s": round(max(r["elapsed"] for r in results), 2)}


def phase_mutations(port: int, n: int, seed: int, parallel: int, request_timeout: float) -> dict:
    from tqdm import tqdm

    rng = random.Random(seed)
    base = seeds()
    seen: set[bytes] = set()
    for _ in range(50 * n):  # n distinct mutated requests
        seen.add(mutate(rng, rng.choice(base)))
        if len(seen) == n:
            break
    reqs = sorted(seen)
    rng.shuffle(reqs)
    timeout = 3 * request_timeout + 5
    counts, times, examples = {}, [], {}
    with ThreadPoolExecutor(parallel) as pool, tqdm(total=n, desc="mutations", unit="req") as bar:
        for data, (cls, dt) in zip(reqs, pool.map(lambda d: exchange(port, d, timeout), reqs)):
            counts[cls] = counts.get(cls, 0) + 1
            times.append(dt)
            if cls in ("5xx", "hang", "none") and cls not in examples:
                examples[cls] = data[:300].decode("latin-1")
            bar.update()
    return {"requests": n, "distinct": len(set(reqs)), "seed": seed, "by_class": counts, "examples": examples,
            "median_ms": round(1000 * float(np.median(times)), 1), "max_s": round(max(times), 2)}


def phase_slowloris(port: int, n: int, header_timeout: float) -> dict:
    socks = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        s.setblocking(False)
        socks.append(s)
    t0 = time.monotonic()
    normal_ms = None
    while time.monotonic() - t0 < header_timeout + 2.0:
        for s in socks:
            try:
                s.send(b"X")
            except (BlockingIOError, OSError):
                pass
        if normal_ms is None and time.monotonic() - t0 > 1.0:
            t1 = time.monotonic()
            cls, _ = exchange(port, b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n", 30)
            normal_ms = round(1000 * (time.monotonic() - t1), 1) if cls == "2xx" else cls
        time.sleep(0.5)
    held, answered_408 = 0, 0
    for s in socks:
        s.setblocking(True)
        s.settimeout(2)
        try:
            data = s.recv(65536)
            answered_408 += data.startswith(b"HTTP/1.1 408")
            while data:
                data = s.recv(65536)
        except TimeoutError:
            held += 1
        except OSError:
            pass
        s.close()
    return {"connections": n, "still_held_after_s": round(header_timeout + 2.0, 1), "held": held,
            "answered_408": answered_408, "normal_request_meanwhile_ms": normal_ms}


def phase_memory(model_dir: Path, images: int, side: int, decodes: int) -> dict:
    from ctjax.deploy.client import CrossTracerClient, encode_image

    y, x = np.mgrid[0:side, 0:side]
    im = np.stack([(x * 255 // side), (y * 255 // side), ((x + y) * 127 // side)], -1).astype(np.uint8)
    png = encode_image(im)
    proc, port = start_server(model_dir, ["--max-decodes", str(decodes), "--max-image-side", str(side),
                                          "--max-body-mb", str(max(16, 2 * len(png) / 2**20))])
    try:
        c = CrossTracerClient(f"http://127.0.0.1:{port}", timeout=300)
        c.trace(encode_image(im[:64, :64]), None, [8.0, 8.0], ["human"])  # compile once
        before = peak_rss_mb(proc.pid)
        errors = []

        def one(_):
            try:
                CrossTracerClient(f"http://127.0.0.1:{port}", timeout=300).trace(png, None, [10.0, 10.0], ["human"])
            except Exception as e:  # noqa: BLE001
                errors.append(repr(e)[:200])

        t0 = time.monotonic()
        with ThreadPoolExecutor(images) as pool:
            list(pool.map(one, range(images)))
        wall = time.monotonic() - t0
        after = peak_rss_mb(proc.pid)
    finally:
        stop(proc)
    return {"max_decodes": decodes, "images": images, "side": side, "png_mb": round(len(png) / 2**20, 2),
            "peak_rss_before_mb": round(before, 1), "peak_rss_after_mb": round(after, 1),
            "growth_mb": round(after - before, 1), "wall_s": round(wall, 2), "errors": errors}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mutations", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parallel", type=int, default=8)
    ap.add_argument("--slow-connections", type=int, default=32)
    ap.add_argument("--images", type=int, default=16)
    ap.add_argument("--image-side", type=int, default=4096)
    ap.add_argument("--header-timeout-s", type=float, default=1.0)
    ap.add_argument("--request-timeout-s", type=float, default=1.5)
    ap.add_argument("--phases", default="cases,mutations,slowloris,memory")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args()
    phases = set(args.phases.split(","))
    out: dict = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "args": vars(args)}
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = build_model(Path(tmp) / "model")
        limits = ["--header-timeout-s", str(args.header_timeout_s), "--request-timeout-s", str(args.request_timeout_s),
                  "--idle-timeout-s", "2", "--max-body-mb", "0.0625", "--max-image-side", "256",
                  "--max-connections", "64", "--max-batch", "2"]
        if phases & {"cases", "mutations", "slowloris"}:
            proc, port = start_server(model_dir, limits)
            try:
                if "cases" in phases:
                    out["cases"] = phase_cases(port, args.request_timeout_s)
                    print(json.dumps(out["cases"]), flush=True)
                if "mutations" in phases:
                    out["mutations"] = phase_mutations(port, args.mutations, args.seed, args.parallel,
                                                       args.request_timeout_s)
                    print(json.dumps(out["mutations"]), flush=True)
                if "slowloris" in phases:
                    out["slowloris"] = phase_slowloris(port, args.slow_connections, args.header_timeout_s)
                    print(json.dumps(out["slowloris"]), flush=True)
                out["server_alive"] = proc.poll() is None
            finally:
                stop(proc)
        if "memory" in phases:
            out["memory"] = [phase_memory(model_dir, args.images, args.image_side, d) for d in (4, 16)]
            for m in out["memory"]:
                print(json.dumps(m), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    fail = False
    if "cases" in out:
        fail |= bool(out["cases"]["unexpected"]) or out["cases"]["by_class"].get("5xx", 0) > 0
    if "mutations" in out:
        fail |= any(out["mutations"]["by_class"].get(k, 0) for k in ("5xx", "hang"))
    if "slowloris" in out:
        fail |= out["slowloris"]["held"] > 0
    if "server_alive" in out:
        fail |= not out["server_alive"]
    return 1 if fail else 0


if __name__ == "__main__":
    raise SystemExit(main())
