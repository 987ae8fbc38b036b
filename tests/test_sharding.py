"""Data-parallel training over 8 forced CPU devices equals single-device training.

Runs in a subprocess because ``--xla_force_host_platform_device_count`` must be set before jax is
imported. The oracle is ``train.fit`` on one device with the same config, seed and data.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent(r'''
    import json, os, sys
    sys.path.insert(0, os.path.join(sys.argv[1], "tests"))
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_compilation_cache_dir", os.environ.get("CTJAX_JAX_CACHE", "/tmp/ctjax-jax-cache"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    from conftest import make_tiny_cfg
    from ctjax.training import distributed, sweep, stage2 as train
    from ctjax.config import replace
    from ctjax.pytree import flatten_params

    out = sys.argv[2]
    assert jax.device_count() == 8, jax.devices()
    cfg = make_tiny_cfg(**{"train.steps": 10, "train.chunk_steps": 10, "train.ckpt_every": 10,
                           "train.batch_size": 8, "train.log_every": 1})
    data = sweep.synthetic_data(cfg, 12, 0)   # 12 samples: sample sharding pads to 16
    single = train.fit(cfg, data, out + "/single", progress=False)
    mesh = distributed.make_mesh()
    dp = train.fit(cfg, data, out + "/dp", progress=False, mesh=mesh)
    dps = train.fit(cfg, data, out + "/dps", progress=False, mesh=mesh, shard_samples=True)
    leaf = dp.params["tokens"]["proj"]["w"]
    report = {"replicated": bool(leaf.sharding.is_fully_replicated), "ndev": len(leaf.sharding.device_set)}
    # the batch really is split: the lowered program constrains the batch to 8 shards
    _, chunk = train.make_train(cfg, batch_sharding=distributed.batch_sharding(mesh))
    hlo = jax.jit(chunk, static_argnums=3).lower(dp, train.hparams_from_config(cfg),
                                                 distributed.put_data(data, mesh), 1).as_text()
    import re  # Shardy ({"data"} on the image batch) or GSPMD (devices=[8,...]) annotations
    report["batch_sharded"] = bool(re.search(r'\{"data"\}[^\n]*tensor<8x32x32x3xf32>', hlo)) or "devices=[8" in hlo
    # per-host loading: this process's slice (here all 12 samples) assembled into the global sharded array
    lo, hi = distributed.host_sample_range(12, multiple=8)
    local = {k: np.asarray(getattr(data, k))[lo:hi] for k in ("rgb", "t_init", "ref_traces", "cost_maps")}
    g = train.TrainData(*distributed.global_sample_arrays(local, np.asarray(data.pairs), mesh, 12))
    placed = distributed.put_data(data, mesh, shard_samples=True)
    report["global_data"] = all(np.array_equal(np.asarray(a), np.asarray(b)) and len(a.sharding.device_set) == 8
                                and not a.sharding.is_fully_replicated for a, b in zip(g[:4], placed[:4]))
    # sweep runs sharded over a 2-device mesh: run 0 is the single-device run (seed 0, paper lr)
    scfg = replace(cfg, **{"sweep.params": {"seed": [0, 1]}})
    res = sweep.run_sweep(scfg, data, out + "/sweep", mesh=distributed.make_mesh(jax.devices()[:2]), progress=False)
    report["sweep_ndev"] = len(res["states"].step.sharding.device_set)
    np.savez(out + "/params.npz", **{f"{name}/{k}": np.asarray(v) for name, st in
             (("single", single), ("dp", dp), ("dps", dps), ("sweep0", sweep.take_run(res["states"], 0)))
             for k, v in flatten_params(st.params).items()})
    # stage 1 on the same loop: a mesh run is the single-device run (the batch of 8 split over 8 devices)
    from ctjax.training import stage1
    tcfg = make_tiny_cfg(**{"tracer.backbone": "random:hidden=32,layers=1,heads=2,intermediate=64",
                            "tracer.batch_size": 8, "tracer.max_text_len": 8, "tracer.steps": 4,
                            "train.ckpt_every": 2, "train.chunk_steps": 2, "train.log_every": 1})
    rng = np.random.default_rng(0)
    s = tcfg.data.image_size
    tdata = {"rgb64": rng.integers(0, 255, (10, s, s, 3), dtype=np.uint8),
             "input_ids": rng.integers(1, 100, (10, 8)).astype(np.int32), "text_mask": np.ones((10, 8), bool),
             "goal_xy": rng.uniform(-1, 1, (10, 2)).astype(np.float32),
             "target": rng.uniform(-1, 1, (10, 8, 2)).astype(np.float32)}
    t_single, _, _ = stage1.fit(tcfg, tdata, out + "/s1_single", progress=False)
    t_mesh, _, _ = stage1.fit(tcfg, tdata, out + "/s1_mesh", progress=False, mesh=mesh)
    report["stage1_ndev"] = len(jax.tree.leaves(t_mesh["train"])[0].sharding.device_set)
    np.savez(out + "/stage1.npz", **{f"{name}/{k}": np.asarray(v) for name, t in (("single", t_single), ("mesh", t_mesh))
                                     for k, v in flatten_params(t["train"]).items()})
    json.dump(report, open(out + "/report.json", "w"))
''')


@pytest.mark.slow
def test_data_parallel_equals_single_device(tmp_path):
    import numpy as np

    env = dict(os.environ)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=8 --xla_cpu_multi_thread_eigen=false"
    env["JAX_PLATFORMS"] = "cpu"
    script = tmp_path / "dp.py"
    script.write_text(SCRIPT)
    proc = subprocess.run([sys.executable, str(script), str(ROOT), str(tmp_path)], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    report = json.loads((tmp_path / "report.json").read_text())
    assert report == {"replicated": True, "ndev": 8, "batch_sharded": True, "global_data": True,
                      "sweep_ndev": 2, "stage1_ndev": 8}
    s1 = np.load(tmp_path / "stage1.npz")
    for k in [k.split("/", 1)[1] for k in s1.files if k.startswith("single/")]:  # four Adam steps, lr 1e-4
        x, y = s1[f"mesh/{k}"].astype(np.float64), s1[f"single/{k}"].astype(np.float64)
        np.testing.assert_allclose(x, y, rtol=0, atol=2e-5, err_msg=f"stage 1: {k}")
    p = np.load(tmp_path / "params.npz")
    keys = [k.split("/", 1)[1] for k in p.files if k.startswith("single/")]
    assert len(keys) > 20
    for other in ("dp", "dps", "sweep0"):
        for k in keys:
            if k.endswith("attn.k.b"):  # exactly-zero gradient; Adam amplifies rounding noise (test_sweep.py)
                continue
            # leaf-wise relative L2 and a loose elementwise bound (see test_sweep.assert_params_close)
            x, y = p[f"{other}/{k}"].astype(np.float64), p[f"single/{k}"].astype(np.float64)
            assert np.linalg.norm(x - y) <= 2e-4 * np.linalg.norm(y) + 1e-7, f"{other}: {k}"
            np.testing.assert_allclose(x, y, rtol=0, atol=5e-5, err_msg=f"{other}: {k}")
    # training moved the parameters (so equality is not trivially that of the initial state)
    init_like = abs(p["single/tokens.proj.b"]).max()
    assert init_like > 1e-5
    # the loss curves agree step by step
    curves = {}
    for name in ("single", "dp", "dps"):
        recs = [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
        curves[name] = np.array([r["loss"] for r in recs if "loss" in r])
    assert len(curves["single"]) == 10
    np.testing.assert_allclose(curves["dp"], curves["single"], rtol=1e-5)
    np.testing.assert_allclose(curves["dps"], curves["single"], rtol=1e-5)


def test_host_sample_ranges_partition_the_padded_samples():
    from ctjax.training import distributed

    for num, procs, mult in ((62000, 4, 8), (10, 3, 1), (5, 8, 2)):
        ranges = [distributed.host_sample_range(num, i, procs, mult) for i in range(procs)]
        sizes = {hi - lo for lo, hi in ranges}
        assert len(sizes) == 1 and sizes.pop() % mult == 0  # equal, device-divisible slices
        assert ranges[0][0] == 0 and all(a[1] == b[0] for a, b in zip(ranges, ranges[1:]))
        assert ranges[-1][1] >= num and ranges[-1][1] - num < procs * mult  # covers all, minimal padding


def test_cluster_env_reads_the_usual_variables(monkeypatch):
    from ctjax.training import distributed

    for var in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID", "JAX_LOCAL_DEVICE_IDS",
                "JAX_DISTRIBUTED", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
        monkeypatch.delenv(var, raising=False)
    assert distributed.cluster_env() == {}
    assert distributed.initialize_from_env() is False  # single process: nothing to do
    monkeypatch.setenv("SLURM_NTASKS", "4")
    assert distributed.cluster_env() == {"auto": True}
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "10.0.0.1:1234")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAX_PROCESS_ID", "1")
    monkeypatch.setenv("JAX_LOCAL_DEVICE_IDS", "0,1")
    assert distributed.cluster_env() == {"coordinator_address": "10.0.0.1:1234", "num_processes": 2,
                                         "process_id": 1, "local_device_ids": [0, 1]}
