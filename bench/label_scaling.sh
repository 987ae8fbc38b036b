#!/bin/bash
# `ctjax label --preset paper --workers N` scaling and the wall time of labelling K scenes (issue 19).
#
#   bash bench/label_scaling.sh LIMIT_S [K=6000] [RESOLUTION=256] [DIR=/tmp/label_scaling]
#
# LIMIT_S is the total time limit in seconds for everything (generation included): each phase runs under
# what is left of it (killed at the deadline, recorded as timed out) and phases that cannot start in time
# are recorded as skipped. Phases, in this order:
#   1. ctjax generate a scaling set of $SCALE_NUM samples (default 256) at RESOLUTION
#   2. ctjax label --preset $PRESET --workers N --chunk $SCALE_CHUNK --force on it, for N in $WORKERS_LIST
#      (default "16 2 1"; 1 last, the slowest); the labels of every N are hashed and must be identical
#   3. ctjax generate K samples, then ctjax label --workers $K_WORKERS (default nproc) on them
# Writes $OUT/label_scaling.json after every phase (OUT defaults to DIR/out): per phase the command, wall
# seconds, CPU seconds of all its processes (RUSAGE_CHILDREN), return code, timed_out/skipped; per label
# run samples/s, speed-up and parallel efficiency against 1 worker, and from the K run the projection to
# the paper's 62,000 scenes x (4 embodiments + agnostic). The machine needs what ctjax generate needs
# (mujoco; on the GPU machine: python3 -m pip install -q --no-index --no-deps --target /tmp/site
# .xwhl/*.whl and export PYTHONPATH=/tmp/site:$PWD before this script).
# Env: PYTHON (python3), PRESET (paper), PHASES ("scaling k": either or both), SCALE_NUM, SCALE_CHUNK (8: samples
# per work unit, so that 16 workers get 2 units each), WORKERS_LIST, K_WORKERS, K_CHUNK (24, label's default),
# GEN_WORKERS (auto). The JSON is $OUT/label_scaling_<phases>.json.
# Time (paper preset, 256 px, ~1.2 CPU s per sample: 4 embodiments + agnostic RRT* plans and the grid plans):
# the scaling set ~5 min at 1 worker, the K = 6,000 run ~8 min on 16 cores, plus generation. Under a limit
# of 10 minutes a command, split it: PHASES=scaling WORKERS_LIST="16 2 1" bash bench/label_scaling.sh 580,
# then PHASES=k bash bench/label_scaling.sh 580 6000 (generation resumes a dataset left by an earlier call;
# labelling K always starts over, --force).
set -uo pipefail
limit=${1:?usage: bash bench/label_scaling.sh LIMIT_S [K=6000] [RESOLUTION=256] [DIR=/tmp/label_scaling]}
K=${2:-6000}
res=${3:-256}
dir=${4:-/tmp/label_scaling}
case "$limit$K$res" in *[!0-9]*) echo "label_scaling.sh: LIMIT_S, K and RESOLUTION must be positive integers, got '$limit' '$K' '$res'" >&2; exit 2;; esac
export LS_LIMIT=$limit LS_K=$K LS_RES=$res LS_DIR=$dir LS_T0=$(date +%s)
export LS_OUT=${OUT:-$dir/out}
export LS_PY=${PYTHON:-python3}
mkdir -p "$dir" "$LS_OUT"
exec "$LS_PY" - <<'EOF'
import hashlib, json, os, platform, resource, signal, subprocess, sys, time
from pathlib import Path

E = os.environ
t0, limit = int(E["LS_T0"]), int(E["LS_LIMIT"])
deadline = t0 + limit
K, res, root, out, py = int(E["LS_K"]), int(E["LS_RES"]), Path(E["LS_DIR"]), Path(E["LS_OUT"]), E["LS_PY"]
preset = E.get("PRESET", "paper")
scale_num = int(E.get("SCALE_NUM", "256"))
scale_chunk = int(E.get("SCALE_CHUNK", "8"))
workers_list = [int(w) for w in E.get("WORKERS_LIST", "16 2 1").split()]
phases = E.get("PHASES", "scaling k").split()
if not phases or set(phases) - {"scaling", "k"}:
    sys.exit(f"label_scaling.sh: PHASES: expected 'scaling', 'k' or both, got {E.get('PHASES')!r}")
k_workers = int(E.get("K_WORKERS", str(os.cpu_count() or 1)))
k_chunk = int(E.get("K_CHUNK", "24"))
gen_workers = E.get("GEN_WORKERS", "auto")
cli = [py, "-c", "import sys; from ctjax.cli import main; sys.exit(main())"]


def sh(cmd):
    try:
        return subprocess.run(cmd, shell=True, capture_output=True, text=True, timeout=30).stdout.strip()
    except Exception as e:  # noqa: BLE001 - informational only
        return f"? ({e})"


report = {
    "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t0)), "limit_s": limit, "K": K,
    "resolution": res, "preset": preset, "scale_num": scale_num, "scale_chunk": scale_chunk,
    "k_workers": k_workers, "k_chunk": k_chunk, "nproc": os.cpu_count(), "host": platform.node(),
    "cpu": sh("grep -m1 'model name' /proc/cpuinfo | cut -d: -f2"), "python": sys.version.split()[0],
    "numpy": sh(f"{py} -c 'import numpy; print(numpy.__version__)'"), "git": sh("git rev-parse HEAD"),
    "loadavg_start": os.getloadavg(), "phases_run": phases, "phases": [],
}


def save():
    report["elapsed_s"] = round(time.time() - t0, 1)
    name = "label_scaling_" + "_".join(phases)
    tmp = out / f"{name}.json.tmp"
    tmp.write_text(json.dumps(report, indent=1))
    tmp.replace(out / f"{name}.json")


def phase(name, cmd, min_s=20, **info):
    left = deadline - time.time() - 5
    rec = {"phase": name, "cmd": " ".join(cmd[3:] if cmd[:3] == cli else cmd), **info}
    if left < min_s:
        rec.update(skipped=True, reason=f"{left:.0f} s of the limit left, need >= {min_s} s")
        print(f"[label_scaling] skip {name}: {rec['reason']}", flush=True)
        report["phases"].append(rec)
        save()
        return rec
    print(f"[label_scaling] {name}: {rec['cmd']} (at most {left:.0f} s)", flush=True)
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.perf_counter()
    p = subprocess.Popen(cmd, start_new_session=True)
    try:
        rc = p.wait(timeout=left)
        timed_out = False
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)  # the process group this script started (workers included)
        rc = p.wait()
        timed_out = True
    wall = time.perf_counter() - w0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    rec.update(rc=rc, timed_out=timed_out, wall_s=round(wall, 2), cpu_s=round(cpu, 2),
               loadavg_end=os.getloadavg())
    report["phases"].append(rec)
    save()
    print(f"[label_scaling] {name}: rc {rc}, {wall:.1f} s wall, {cpu:.1f} s CPU"
          + (" (timed out)" if timed_out else ""), flush=True)
    return rec


def labels_hash(ds):
    h = hashlib.sha256()
    files = sorted(p for p in Path(ds).rglob("*") if p.is_file() and "label" in p.name and p.suffix == ".npz")
    for f in files:
        h.update(f.relative_to(ds).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest() if files else None


def label(name, ds, workers, chunk, samples):
    rec = phase(name, cli + ["label", "--data", str(ds), "--preset", preset, "--workers", str(workers),
                             "--chunk", str(chunk), "--force", "--no-progress"],
                workers=workers, samples=samples, chunk=chunk)
    if rec.get("rc") == 0:
        rec["samples_per_s"] = round(samples / rec["wall_s"], 4)
        rec["cpu_s_per_sample"] = round(rec["cpu_s"] / samples, 4)
        rec["labels_sha256"] = labels_hash(ds)
        save()
    return rec


def generate(name, ds, num, seed):
    if (ds / "manifest.json").is_file():  # from an earlier run of this script: resumed (generate resumes)
        print(f"[label_scaling] {ds} exists: generate resumes it", flush=True)
    return phase(name, cli + ["generate", "--num", str(num), "--out", str(ds), "--resolution", str(res),
                              "--seed", str(seed), "--workers", gen_workers, "--no-progress"], num=num)


scale = root / f"scale_{scale_num}_r{res}"
g = generate("generate_scaling_set", scale, scale_num, 1) if "scaling" in phases else {}
runs = {}
if g.get("rc") == 0:
    for w in workers_list:
        runs[w] = label(f"label_scaling_w{w}", scale, w, scale_chunk, scale_num)
    hashes = {w: r.get("labels_sha256") for w, r in runs.items() if r.get("labels_sha256")}
    report["scaling_labels_identical"] = len(set(hashes.values())) <= 1 if hashes else None
    base = runs.get(1, {}).get("samples_per_s")
    report["scaling"] = [{"workers": w, "wall_s": r.get("wall_s"), "samples_per_s": r.get("samples_per_s"),
                          "speedup_vs_1": round(r["samples_per_s"] / base, 3) if base and r.get("samples_per_s") else None,
                          "efficiency": round(r["samples_per_s"] / base / w, 3) if base and r.get("samples_per_s") else None}
                         for w, r in sorted(runs.items())]
    save()
big = root / f"k_{K}_r{res}"
g = generate("generate_K", big, K, 2) if "k" in phases else {}
if g.get("rc") == 0:
    r = label("label_K", big, k_workers, k_chunk, K)
    if r.get("rc") == 0:
        per = r["wall_s"] / K
        report["projection_62k"] = {
            "basis": f"measured wall of label_K: {K} samples, {k_workers} workers, {res} px, preset {preset}",
            "wall_s_per_sample": round(per, 5), "samples_62000_wall_s": round(62000 * per, 1),
            "samples_62000_wall_min": round(62000 * per / 60, 1),
            "cpu_hours_62000": round(r["cpu_s"] / K * 62000 / 3600, 2)}
save()
print(json.dumps({k: report.get(k) for k in ("scaling", "scaling_labels_identical", "projection_62k")}, indent=1))
EOF
