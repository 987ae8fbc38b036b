"""Worker processes die with their parent: kill -9 the parent, no child is left, nothing is written after.

Fast tests drive `worker_lifecycle.die_with_parent` in a tiny spawned child (the parent-death signal, and
the watchdog alone); the `slow` ones kill -9 a real `ctjax generate --workers 2` / `ctjax label --workers 2`
mid-run and check that every descendant is gone within a few seconds, that no shard or layer appears
afterwards and that the shared memory segments and semaphores they made are unlinked.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, ppid) of a process, None when it is gone (a zombie counts as gone: it runs no code)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    state, ppid = text.rsplit(")", 1)[1].split()[:2]
    return None if state in ("Z", "X") else (state, int(ppid))


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and (st := _stat(int(d.name))) is not None:
            children.setdefault(st[1], []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _wait_gone(pids, timeout: float) -> set[int]:
    t_end = time.monotonic() + timeout
    alive = set(pids)
    while alive and time.monotonic() < t_end:
        alive = {p for p in alive if _stat(p) is not None}
        time.sleep(0.05)
    return alive


def _kill_all(pids):
    for p in pids:  # only processes this test started (descendants of its own subprocess)
        try:
            os.kill(p, signal.SIGKILL)
        except OSError:
            pass


def _shm() -> set[str]:
    d = Path("/dev/shm")
    return {p.name for p in d.iterdir()} if d.is_dir() else set()


_PARENT = textwrap.dedent("""
    import multiprocessing as mp, os, sys, time
    from data_pipeline import worker_lifecycle as WL

    def child(parent, use_signal, out):
        WL.die_with_parent(parent, interval=0.1, use_signal=use_signal)
        while True:  # an orphan that outlived its parent would go on writing here
            with open(out, "a") as f:
                f.write("x")
            time.sleep(0.05)

    if __name__ == "__main__":
        use_signal = sys.argv[1] == "signal"
        p = mp.get_context("spawn").Process(target=child, args=(os.getpid(), use_signal, sys.argv[2]))
        p.start()
        print(p.pid, flush=True)
        time.sleep(120)
""")


@pytest.mark.parametrize("mode", ["signal", "watchdog"])
def test_child_dies_with_a_killed_parent(tmp_path, mode):
    script = tmp_path / "parent.py"
    script.write_text(_PARENT)
    out = tmp_path / "writes"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    parent = subprocess.Popen([sys.executable, str(script), mode, str(out)], stdout=subprocess.PIPE, text=True,
                              env=env)
    child = None
    try:
        child = int(parent.stdout.readline())
        t_end = time.monotonic() + 30
        while not (out.exists() and out.stat().st_size) and time.monotonic() < t_end:
            time.sleep(0.05)  # the child is up and writing
        assert _stat(child) is not None and out.stat().st_size > 0
        kids = _descendants(parent.pid)
        assert child in kids
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        assert not _wait_gone(kids, 5.0), f"children left after the parent's kill -9 ({mode})"
        size = out.stat().st_size
        time.sleep(0.3)
        assert out.stat().st_size == size  # nothing written after
    finally:
        _kill_all(_descendants(parent.pid) | ({child} if child else set()))
        parent.kill()
        parent.wait()


def test_watchdog_and_parent_check_in_process():
    from data_pipeline import generate as G
    from data_pipeline import worker_lifecycle as WL

    assert WL.parent_alive(os.getppid()) and not WL.parent_alive(-1)
    with pytest.raises(SystemExit, match="parent process gone"):
        G._check_parent(-1)  # what a worker runs before writing a shard
    assert WL.set_parent_death_signal(0) is sys.platform.startswith("linux")  # 0 = clear it again


# ------------------------------------------------------------------------------- real verbs, kill -9
def _run_and_kill(cmd, ready, tmp_path, *, timeout=240.0):
    """Start `cmd`; once `ready()` and two workers are up, kill -9 it; return (descendants at the kill,
    survivors after 5 s, shm entries made by the run and still there)."""
    shm0 = _shm()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    parent = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    kids: set[int] = set()
    try:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end and parent.poll() is None:
            kids = _descendants(parent.pid)
            workers = [k for k in kids if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes()]
            if len(workers) >= 2 and ready():
                break
            time.sleep(0.2)
        else:
            pytest.fail(f"the run ended or timed out before it could be killed: {parent.stderr.read()[-2000:]!r}")
        kids = _descendants(parent.pid)
        made = _shm() - shm0
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        left = _wait_gone(kids, 5.0)
        t_end = time.monotonic() + 5.0  # the resource tracker unlinks what the dead processes held
        while (_shm() & made) and time.monotonic() < t_end:
            time.sleep(0.1)
        return kids, left, _shm() & made
    finally:  # survivors (a failed run) are orphans now: kill them by the pids seen at the kill
        _kill_all((kids | _descendants(parent.pid)) - {os.getpid()})
        parent.kill()
        parent.wait()


@pytest.mark.slow
def test_kill_9_of_generate_leaves_no_worker_and_no_write(tmp_path):
    from data_pipeline import dataset as D

    out = tmp_path / "d"
    cmd = [sys.executable, "-m", "ctjax.cli", "generate", "--num", "2000", "--out", str(out), "--resolution", "32",
           "--chunk", "8", "--shard-size", "8", "--train-resolution", "8", "--workers", "2", "--no-progress"]
    kids, left, shm_left = _run_and_kill(cmd, lambda: any(out.glob("shard-*")), tmp_path)
    assert len(kids) >= 2 and not left, f"{len(left)} of {len(kids)} processes outlived the kill -9"
    assert not shm_left, f"shared memory / semaphores left: {sorted(shm_left)}"
    shards = sorted(p.name for p in out.glob("shard-*"))
    manifest = (out / "manifest.json").read_bytes()
    time.sleep(1.0)
    assert sorted(p.name for p in out.glob("shard-*")) == shards and (out / "manifest.json").read_bytes() == manifest
    recorded = D.read_manifest(out)["shards"]
    assert {s["name"] for s in recorded} <= set(shards) and recorded
    # what the killed run recorded is what one process makes of the same samples, byte for byte
    from data_pipeline import generate as G
    from data_pipeline import scenes as S

    rec = recorded[-1]
    k = int(rec["name"].split("-")[1])
    base, meta = G.generate_samples(0, range(8 * k, 8 * k + 8), S.SceneConfig(), 32, chunk=8, train_resolution=8)
    (tmp_path / "ref").mkdir()
    assert D.write_shard(tmp_path / "ref", k, base, meta)["sha256"] == rec["sha256"]


@pytest.mark.slow
def test_kill_9_of_label_leaves_no_worker(tmp_path):
    from data_pipeline import costmap as cm
    from data_pipeline import dataset as D

    out = tmp_path / "d"
    out.mkdir()
    n, r = 48, 96
    rng = np.random.default_rng(0)
    seg = np.full((n, r, r), cm.CLASS_ID["Sidewalk"], np.uint8)
    seg[:, :, 50:] = cm.CLASS_ID["Road"]
    base = {"seg": seg, "start_px": np.tile([r / 2, r - 0.5], (n, 1)).astype(np.float32),
            "goal_px": rng.uniform(5, r - 5, (n, 2)).astype(np.float32), "index": np.arange(n, dtype=np.int64)}
    D.write_manifest(out, {"schema": D.SCHEMA, "num_samples": n, "shard_size": n, "resolution": r,
                           "train_resolution": 64, "generator": {}, "splits": {"train": list(range(n))},
                           "shards": [], "layer_fields": {}})
    D.add_shard_to_manifest(out, D.write_shard(out, 0, base, [{"instruction": "go"}] * n))
    cmd = [sys.executable, "-m", "ctjax.cli", "label", "--data", str(out), "--workers", "2", "--chunk", "4",
           "--no-progress"]
    kids, left, shm_left = _run_and_kill(cmd, lambda: True, tmp_path)
    assert len(kids) >= 2 and not left, f"{len(left)} of {len(kids)} processes outlived the kill -9"
    assert not shm_left, f"shared memory / semaphores left: {sorted(shm_left)}"
    assert not (out / "shard-00000" / "labels.npz").exists()
    assert json.loads((out / "manifest.json").read_text())["shards"][0]["layers"] == []
