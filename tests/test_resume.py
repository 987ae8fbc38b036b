"""Checkpoints, resume after SIGKILL, and NaN/Inf stops.

Oracles: an uninterrupted run (for the killed-and-resumed one, bitwise on the CPU) and the batch indices
recomputed on the host (for the step at which an injected Inf first enters the loss).
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import make_tiny_cfg
from ctjax import checkpoint
from ctjax.training import sweep, stage2 as train
from ctjax.training import loop
from ctjax.config import to_toml

jax.config.update("jax_compilation_cache_dir", os.environ.get("CTJAX_JAX_CACHE", "/tmp/ctjax-jax-cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

ROOT = Path(__file__).resolve().parents[1]
STEPS = 100
NUM_SAMPLES = 64
CFG = dict(**{"train.steps": STEPS, "train.chunk_steps": 10, "train.ckpt_every": 10, "train.log_every": 5,
              "train.keep_checkpoints": 2})

SCRIPT = textwrap.dedent(f'''
    import os, sys
    sys.path.insert(0, os.path.join({str(ROOT)!r}, "tests"))
    import jax
    jax.config.update("jax_compilation_cache_dir", os.environ.get("CTJAX_JAX_CACHE", "/tmp/ctjax-jax-cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    from conftest import make_tiny_cfg
    from ctjax.training import sweep, stage2 as train
    cfg = make_tiny_cfg(**{CFG!r})
    train.fit(cfg, sweep.synthetic_data(cfg, {NUM_SAMPLES}, 0), sys.argv[1], progress=False)
''')


def _start(script: Path, run_dir: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(script), str(run_dir)], cwd=ROOT, env=dict(os.environ),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _final(run_dir: Path):
    flat, meta = checkpoint.load_flat(run_dir / "ckpt", STEPS)
    return flat, meta


@pytest.mark.slow
def test_sigkill_and_resume_is_bitwise_identical(tmp_path):
    script = tmp_path / "train_small.py"
    script.write_text(SCRIPT)
    full_dir, killed_dir = tmp_path / "uninterrupted", tmp_path / "killed"
    full = _start(script, full_dir)
    victim = _start(script, killed_dir)
    first = killed_dir / "ckpt" / "step_00000010.json"
    deadline = time.time() + 500
    while not first.exists():
        assert victim.poll() is None, victim.stderr.read()[-3000:]
        assert time.time() < deadline, "no checkpoint appeared"
        time.sleep(0.005)
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait()
    assert victim.returncode == -signal.SIGKILL
    killed_at = checkpoint.latest_step(killed_dir / "ckpt")
    assert killed_at is not None and killed_at < STEPS, "the run finished before it was killed"
    resumed = _start(script, killed_dir)
    assert resumed.wait(timeout=500) == 0, resumed.stderr.read()[-3000:]
    assert full.wait(timeout=500) == 0, full.stderr.read()[-3000:]

    a, meta_a = _final(full_dir)
    b, meta_b = _final(killed_dir)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # bitwise
    # the checkpoint holds params, Adam state, step, the RNG key and the resolved config
    cfg = make_tiny_cfg(**CFG)
    assert meta_a["metadata"]["config"] == to_toml(cfg)
    for prefix in ("params.encoder.", "opt_state.mu.encoder.", "opt_state.nu.encoder."):
        assert any(k.startswith(prefix) for k in a), prefix
    assert {"opt_state.count", "key", "step"} <= set(a)
    assert a["step"].item() == STEPS and a["opt_state.count"].item() == STEPS  # 0-d stored as [1]
    key0 = train.init_state(cfg, jax.random.key(cfg.train.seed)).key
    np.testing.assert_array_equal(a["key"], np.asarray(jax.random.key_data(key0)))
    assert checkpoint.list_steps(full_dir / "ckpt") == [STEPS - 10, STEPS]  # keep_checkpoints = 2
    # metrics of the resumed run are those of the uninterrupted one, without duplicated steps
    strip = lambda d: [{k: v for k, v in json.loads(ln).items() if k != "time"}  # noqa: E731
                       for ln in (d / "metrics.jsonl").read_text().splitlines()]
    assert strip(killed_dir) == strip(full_dir)
    assert [r["step"] for r in strip(full_dir)] == list(range(5, STEPS + 1, 5))


def _first_draw(cfg, data, sample: int, steps: int) -> int | None:
    """The first step whose batch contains ``sample`` (recomputed from the batch-sampling rule)."""
    key = train.init_state(cfg, jax.random.key(cfg.train.seed)).key
    pairs = np.asarray(data.pairs)
    for s in range(steps):
        idx = np.asarray(jax.random.randint(jax.random.fold_in(key, s), (cfg.train.batch_size,), 0, len(pairs)))
        if sample in pairs[idx, 0]:
            return s
    return None


@pytest.mark.slow
def test_inf_in_cost_map_stops_with_step_and_term_and_keeps_last_good_checkpoint(tmp_path):
    cfg = make_tiny_cfg(**CFG)
    data = sweep.synthetic_data(cfg, NUM_SAMPLES, 0)
    firsts = {m: _first_draw(cfg, data, m, 40) for m in range(NUM_SAMPLES)}
    sample, bad_step = next((m, s) for m, s in firsts.items() if s is not None and 12 <= s < 40)
    cost = np.asarray(data.cost_maps).copy()
    cost[sample] = np.inf
    bad = data._replace(cost_maps=jax.numpy.asarray(cost))
    with pytest.raises(loop.NonFiniteLoss) as err:
        train.fit(cfg, bad, tmp_path, progress=False, rerun=True)
    msg = str(err.value)
    good = (bad_step // 10) * 10
    assert f"at step {bad_step}:" in msg and "term 'trav'" in msg and f"last good checkpoint: step {good}" in msg
    assert checkpoint.latest_step(tmp_path / "ckpt") == good
    state, _ = checkpoint.restore(tmp_path / "ckpt", train.init_state(cfg, jax.random.key(0)))
    assert int(state.step) == good
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(state.params))
    # the rerun recording was written up to the failure
    assert (tmp_path / "run.rrd").stat().st_size > 1000
