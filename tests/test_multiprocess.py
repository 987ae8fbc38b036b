"""Several JAX processes on 127.0.0.1 through the documented path (README "several hosts", docs/scaling.md).

Each process gets ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``, 2 forced host
devices and jax's CPU collectives (gloo), and runs the plain CLI (``ctjax train --stage 2``, ``ctjax sweep
--shard``), which calls ``distributed.initialize_from_env``. Oracles:

- training: the single-process, single-device ``ctjax train`` run of the same config and data. The
  gradient all-reduce sums the batch in another order, so float32 results differ by rounding: per-step
  losses and validation terms agree to rtol 1e-5 (~170 ULP; observed <= 3e-7 for the loss and its trace,
  traversability and cost terms, 3.4e-6 for the smoothness term, a sum of squared second differences of
  O(1) waypoints that cancels ~3 digits), and the parameters follow
  the same trajectory: ||theta_mp - theta_1|| <= 1e-2 ||theta_1 - theta_0|| (observed ~2e-3; a wrong data
  shard or a missing all-reduce moves them by O(1) of the distance travelled) with no coordinate further
  than the Adam bound 2 lr steps (coordinates whose true gradient is 0, e.g. attention key biases, get
  +-lr per step from rounding noise alone);
- per-process loading: the rows each process read, logged by a spy on ``Dataset.arrays``, are its
  ``host_sample_range`` of each split and nothing else of the images, cost maps and traces;
- resume after one process is killed: the rerun of the same commands ends bit-identical to the
  uninterrupted multi-process run (same programs, same reduction order, state restored from process 0's
  checkpoint);
- sweep: runs are split over devices with shard_map (no communication), so 2 processes x 2 devices equal
  1 process x 4 devices bit for bit.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

import mp_helpers as H
from conftest import make_tiny_cfg

pytestmark = pytest.mark.slow

STEPS, LR = 6, 1e-4
HEAVY = {"rgb64", "cost_maps", "ref_traces"}


def _cfg(**kw):
    return make_tiny_cfg(**{"proposer.kind": "straight", "train.steps": STEPS, "train.ckpt_every": 3,
                            "train.log_every": 1, "train.eval_every": 3, "optim.lr": LR, **kw})


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    from ctjax.config import to_toml

    w = tmp_path_factory.mktemp("mp")
    (w / "train.toml").write_text(to_toml(_cfg()))
    (w / "sweep.toml").write_text(to_toml(_cfg(**{"train.steps": 4, "train.ckpt_every": 2, "train.chunk_steps": 2,
                                                  "sweep.params": {"seed": [0, 1], "lr": [1e-4, 3e-4]}})))
    H.write_synthetic_dataset(w / "ds", _cfg(), num=28, val=8, shard_size=8)
    return w


def _train_args(w: Path, out: str):
    return ["train", str(w / "train.toml"), "--stage", "2", "--data", str(w / "ds"), "--out", str(w / out), "--no-progress"]


def _ckpt(run: Path) -> dict[str, np.ndarray]:
    from ctjax import checkpoint

    return checkpoint.load_flat(run / "ckpt", checkpoint.latest_step(run / "ckpt"))[0]


def _metrics(run: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(ln).items() if k != "time"} for ln in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def trained(work):
    reads = {}
    reads["one"] = H.run(work, _train_args(work, "one"), procs=1, devices=1, tag="one")
    reads["mp"] = H.run(work, _train_args(work, "mp"), procs=2, devices=2, tag="mp")
    return reads


def test_each_process_reads_only_its_rows(work, trained):
    from ctjax.training import distributed
    from data_pipeline import dataset as D

    ds = D.open(work / "ds")
    for pid, log in enumerate(trained["mp"]):
        heavy = [r for r in log if HEAVY & set(r["names"])]
        assert heavy and all(r["split"] == "_rows" for r in heavy), heavy
        want = []
        for split in ("train", "val"):
            idx = ds.split_indices(split)
            lo, hi = distributed.host_sample_range(len(idx), pid, 2, multiple=2)
            want.append(idx[lo:min(hi, len(idx))].tolist())
        assert [r["rows"] for r in heavy] == want
    # the single-process run read everything (the oracle of the rows above)
    assert any(r["split"] == "train" and HEAVY & set(r["names"]) for r in trained["one"][0])


def test_two_processes_train_like_one(work, trained):
    import jax

    from ctjax.training import stage2 as train
    from ctjax.pytree import flatten_params

    one, mp = work / "one", work / "mp"
    m1, m2 = _metrics(one), _metrics(mp)
    assert [r["step"] for r in m1] == [r["step"] for r in m2] and m1[-1]["step"] == STEPS
    for a, b in zip(m1, m2):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-12, err_msg=f"step {a['step']} {k}")
    p1, p2 = _ckpt(one), _ckpt(mp)
    assert p1.keys() == p2.keys()
    np.testing.assert_array_equal(p2["step"], p1["step"])
    p0 = {f"params.{k}": np.asarray(v) for k, v in
          flatten_params(train.init_state(_cfg(), jax.random.key(_cfg().train.seed)).params).items()}
    keys = sorted(p0)
    assert keys and all(k in p1 for k in keys)
    d_mp = np.sqrt(sum(np.sum((p2[k].astype(np.float64) - p1[k]) ** 2) for k in keys))
    moved = np.sqrt(sum(np.sum((p1[k].astype(np.float64) - p0[k]) ** 2) for k in keys))
    assert moved > 0 and d_mp <= 1e-2 * moved, (d_mp, moved)
    worst = max(float(np.max(np.abs(p2[k].astype(np.float64) - p1[k]))) for k in keys)
    assert worst <= 2 * LR * STEPS, worst
    # only process 0 wrote the run's outputs, and they describe the same model
    f1, f2 = (json.loads((r / "final_metrics.json").read_text()) for r in (one, mp))
    assert f1.keys() == f2.keys()
    for k in f1:
        if isinstance(f1[k], float):
            np.testing.assert_allclose(f2[k], f1[k], rtol=1e-5)
    assert (mp / "model").is_dir()


def test_resume_after_one_process_is_killed(work, trained):
    # process 1 dies (SIGKILL) at step 4, after process 0 wrote the step-3 checkpoint; process 0 is left
    # blocked in the next collective and exits once the coordinator misses process 1's heartbeats
    env = {"CTJAX_TEST_KILL_AT_STEP": "1:4", "JAX_HEARTBEAT_TIMEOUT_SECONDS": "10"}
    ps = H.start(work, _train_args(work, "killed"), procs=2, devices=2, tag="killed", extra_env=env)
    t0 = time.time()
    ps[1].wait(timeout=900)
    assert ps[1].returncode == -9
    try:
        ps[0].wait(timeout=240)
        survivor = ("exited", ps[0].returncode, round(time.time() - t0))
    except Exception:  # noqa: BLE001 - still blocked: what a job scheduler would kill
        ps[0].kill()
        ps[0].wait()
        survivor = ("killed by the test", None, None)
    (work / "killed-survivor.json").write_text(json.dumps(survivor))
    from ctjax import checkpoint

    assert checkpoint.latest_step(work / "killed" / "ckpt") == 3
    # the same commands again: every process resumes from process 0's checkpoint
    H.run(work, _train_args(work, "killed"), procs=2, devices=2, tag="resumed")
    a, b = _ckpt(work / "mp"), _ckpt(work / "killed")
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(b[k], a[k], err_msg=k)
    assert _metrics(work / "killed") == _metrics(work / "mp")


def test_sweep_two_processes_equal_one_with_the_same_devices(work):
    args = lambda out: ["sweep", str(work / "sweep.toml"), "--shard", "--data", str(work / "ds"),  # noqa: E731
                        "--out", str(work / out), "--no-progress"]
    H.run(work, args("sw4"), procs=1, devices=4, tag="sw4")
    H.run(work, args("swmp"), procs=2, devices=2, tag="swmp")
    a, b = _ckpt(work / "sw4"), _ckpt(work / "swmp")
    assert a.keys() == b.keys() and a["step"].shape == (4,)
    for k in a:
        np.testing.assert_array_equal(b[k], a[k], err_msg=k)
    ra, rb = (json.loads((work / r / "results.json").read_text()) for r in ("sw4", "swmp"))
    assert ra == rb
    assert _metrics(work / "sw4") == _metrics(work / "swmp")
