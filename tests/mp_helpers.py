"""Helpers of tests/test_multiprocess*.py: several local JAX processes through the documented path.

``launch`` starts one process per ``JAX_PROCESS_ID`` with ``JAX_COORDINATOR_ADDRESS=127.0.0.1:PORT`` and
``JAX_NUM_PROCESSES`` (README, docs/scaling.md), forced host devices per process and CPU collectives (gloo,
jax's default on the CPU), each running ``python -m ctjax.cli ARGS`` under a spy that records which rows
of which arrays the process read from the dataset.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

#: the per-process driver: the ctjax CLI, with ``Dataset.arrays`` wrapped to log (names, split, rows)
DRIVER = textwrap.dedent(r'''
    import faulthandler, json, signal, sys
    faulthandler.register(signal.SIGUSR1)  # `kill -USR1 PID` prints where a process waits
    import data_pipeline.dataset as D
    log = []
    _orig = D.Dataset.arrays
    def _spy(self, names, split=None):
        out = _orig(self, names, split)
        rows = self.manifest["splits"][split] if split is not None else list(range(len(self)))
        log.append({"names": list(names), "split": split, "rows": [int(r) for r in rows]})
        return out
    D.Dataset.arrays = _spy
    import os, signal
    kill = os.environ.get("CTJAX_TEST_KILL_AT_STEP")  # "P:S": process P kills itself (SIGKILL) at step S
    if kill and os.environ.get("JAX_PROCESS_ID") == kill.split(":")[0]:
        import ctjax.training.loop as T  # the shared fit loop calls loop.check_finite after every chunk
        _check = T.check_finite
        def _check_and_die(metrics, first_step):
            if first_step + 1 >= int(kill.split(":")[1]):
                os.kill(os.getpid(), signal.SIGKILL)
            return _check(metrics, first_step)
        T.check_finite = _check_and_die
    from ctjax.cli import main
    rc = main(sys.argv[2:])
    json.dump(log, open(sys.argv[1], "w"))
    sys.exit(rc)
''')


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_env(devices: int, pid: int | None = None, num: int | None = None, port: int | None = None,
             extra: dict | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_") and k != "XLA_FLAGS"}
    env.update({"JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""),
                "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices} --xla_cpu_multi_thread_eigen=false",
                "JAX_COMPILATION_CACHE_DIR": os.environ.get("CTJAX_JAX_CACHE", "/tmp/ctjax-jax-cache"),
                "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1"})
    if pid is not None:
        env.update({"JAX_COORDINATOR_ADDRESS": f"127.0.0.1:{port}", "JAX_NUM_PROCESSES": str(num),
                    "JAX_PROCESS_ID": str(pid)})
    env.update(extra or {})
    return env


def start(workdir: Path, args: list[str], *, procs: int, devices: int, tag: str, extra_env: dict | None = None):
    """Start ``procs`` processes (1: a plain single-process run, no distributed variables) of the CLI."""
    workdir.mkdir(parents=True, exist_ok=True)
    driver = workdir / "driver.py"
    driver.write_text(DRIVER)
    port = free_port()
    out = []
    for pid in range(procs):
        env = proc_env(devices, *( (pid, procs, port) if procs > 1 else (None, None, None)), extra=extra_env)
        log = workdir / f"{tag}-p{pid}.log"
        p = subprocess.Popen([sys.executable, "-u", str(driver), str(workdir / f"{tag}-reads-p{pid}.json"), *args],
                             env=env, cwd=ROOT, stdout=open(log, "w"), stderr=subprocess.STDOUT)
        out.append(p)
    return out


def wait(ps, workdir: Path, tag: str, timeout: float = 600) -> list[list[dict]]:
    """Wait for every process; raise with the logs if any failed; the rows each one read."""
    try:
        for p in ps:
            p.wait(timeout=timeout)
    finally:
        for p in ps:
            if p.poll() is None:
                p.kill()
    bad = [(i, p.returncode) for i, p in enumerate(ps) if p.returncode != 0]
    if bad:
        logs = "\n".join(f"--- process {i} (rc {rc}):\n" + (workdir / f"{tag}-p{i}.log").read_text()[-3000:]
                         for i, rc in bad)
        raise AssertionError(f"{tag}: processes failed:\n{logs}")
    return [json.loads((workdir / f"{tag}-reads-p{i}.json").read_text()) for i in range(len(ps))]


def run(workdir: Path, args: list[str], *, procs: int, devices: int, tag: str, timeout: float = 600,
        extra_env: dict | None = None):
    return wait(start(workdir, args, procs=procs, devices=devices, tag=tag, extra_env=extra_env), workdir, tag,
                timeout)


# ------------------------------------------------------------------------------------------ the data
def write_synthetic_dataset(root: Path, cfg, num: int = 28, val: int = 8, shard_size: int = 8, seed: int = 0):
    """A labeled ctjax dataset (manifest, shards, labels layer) of ``sweep.synthetic_data`` samples: the
    first ``num - val`` in the train split, the rest in val; a few (sample, embodiment) pairs unlabeled."""
    from ctjax.training import sweep
    from data_pipeline import dataset as D

    d = sweep.synthetic_data(cfg, num, seed)
    rgb, t_init, ref, cost = (np.asarray(a) for a in d[:4])
    res = cfg.data.image_size
    goal_px = ((t_init[:, -1] + 1.0) / 2.0 * res).astype(np.float32)
    status = np.zeros(ref.shape[:2], np.int8)
    status[3, 1] = status[11, 0] = status[num - 2, 2] = 1  # NO_PATH: never drawn
    root.mkdir(parents=True)
    splits = {"train": list(range(num - val)), "val": list(range(num - val, num)), "test": []}
    D.write_manifest(root, {"schema": D.SCHEMA, "num_samples": num, "shard_size": shard_size, "resolution": res,
                            "train_resolution": res, "generator": {"synthetic": True}, "splits": splits,
                            "shards": [], "layer_fields": {}})
    for k, lo in enumerate(range(0, num, shard_size)):
        sl = slice(lo, min(num, lo + shard_size))
        n = sl.stop - sl.start
        base = {"rgb64": rgb[sl], "goal_px": goal_px[sl], "index": np.arange(sl.start, sl.stop)}
        meta = [{"index": i, "instruction": "go to the goal", "split": "train" if i < num - val else "val"}
                for i in range(sl.start, sl.stop)]
        D.add_shard_to_manifest(root, D.write_shard(root, k, base, meta))
        D.write_layer(root, k, "labels", {"ref_traces": ref[sl].astype(np.float32), "label_status": status[sl],
                                          "cost_maps": cost[sl].astype(np.float32)},
                      attrs={"embodiments": list(cfg.data.embodiments)})
        assert n > 0
    return root
