"""Vmapped sweeps: every run of ``jit(vmap(train_chunk))`` equals the same run trained alone."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import make_tiny_cfg
from ctjax.models import adapter
from ctjax import checkpoint
from ctjax.training import sweep, stage2 as train
from ctjax.config import replace
from ctjax.pytree import flatten_params

jax.config.update("jax_compilation_cache_dir", os.environ.get("CTJAX_JAX_CACHE", "/tmp/ctjax-jax-cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def assert_params_close(a, b, rel=2e-4, atol=5e-5):
    """Parameters equal within float tolerance: each leaf's relative L2 difference below ``rel`` and every
    element within ``atol`` (far below the ~lr * steps that training moves a weight).

    Adam divides by sqrt(v): for an element whose gradient is at rounding level, a change of summation
    order (vmapped or sharded convolutions) flips the sign of its update, so isolated elements may differ
    by a few lr-sized steps; the L2 criterion keeps the comparison tight for the leaf as a whole.
    Attention key biases are skipped: softmax is invariant to a per-query constant, so their gradient is
    exactly zero and their updates are pure rounding noise. Callers compare model outputs as well."""
    fa, fb = flatten_params(a), flatten_params(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        if k.endswith("attn.k.b"):
            continue
        x, y = np.asarray(fa[k], np.float64), np.asarray(fb[k], np.float64)
        assert np.linalg.norm(x - y) <= rel * np.linalg.norm(y) + 1e-7, k
        np.testing.assert_allclose(x, y, rtol=0, atol=atol, err_msg=k)


def _sweep_cfg(params, method="grid", **kw):
    cfg = make_tiny_cfg(**{"train.steps": 20, "train.chunk_steps": 10, "train.ckpt_every": 10})
    return replace(cfg, name="tiny-sweep", **{"sweep.params": params, "sweep.method": method},
                   **{f"sweep.{k}": v for k, v in kw.items()})


def test_expand_runs_grid_and_random():
    runs = sweep.expand_runs(_sweep_cfg({"lr": [1e-4, 3e-4], "loss.cost": [0.5, 1.0, 2.0]}))
    assert runs == [{"lr": a, "w_cost": b} for a in (1e-4, 3e-4) for b in (0.5, 1.0, 2.0)]
    cfg = _sweep_cfg({"lr": [1e-5, 1e-2], "w_smooth": [0.0, 0.1], "seed": [0, 9]}, method="random",
                     num_samples=200, seed=3)
    runs = sweep.expand_runs(cfg)
    assert runs == sweep.expand_runs(cfg) and len(runs) == 200
    lr = np.array([r["lr"] for r in runs])
    assert lr.min() >= 1e-5 and lr.max() <= 1e-2
    # log-uniform: about half the samples below the geometric mean (a uniform draw would put ~3% there)
    assert 0.35 < np.mean(lr < np.sqrt(1e-5 * 1e-2)) < 0.65
    assert {r["seed"] for r in runs} <= set(range(10)) and all(isinstance(r["seed"], int) for r in runs)
    with pytest.raises(ValueError, match="cannot sweep 'optim.b1'"):
        sweep.expand_runs(_sweep_cfg({"optim.b1": [0.9]}))
    # stacked hparams carry each run's values
    hps = sweep.stack_hparams(_sweep_cfg({"lr": [1e-4, 3e-4], "delta_max": [0.25]}), [{"lr": 1e-4}, {"delta_max": 0.25}])
    np.testing.assert_allclose(np.asarray(hps.lr), [1e-4, 1e-4])
    np.testing.assert_allclose(np.asarray(hps.delta_max), [0.5, 0.25])


@pytest.mark.slow
def test_vmapped_sweep_matches_each_run_alone(tmp_path):
    cfg = _sweep_cfg({"lr": [1e-3, 3e-3], "w_cost": [0.5], "seed": [0, 1]})
    data = sweep.synthetic_data(cfg, 16, 0)
    val = sweep.synthetic_data(cfg, 8, 1)
    res = sweep.run_sweep(cfg, data, tmp_path, val_data=val, progress=False)
    runs, states = res["runs"], res["states"]
    assert len(runs) == 4 and np.all(np.asarray(states.step) == 20)

    # the oracle: each run trained alone with the unvmapped training function and its own config
    _, train_chunk = train.make_train(cfg)
    alone_chunk = jax.jit(train_chunk, static_argnums=3)
    evaluate = train.make_eval(cfg)
    alone_val = {}
    for r, run in enumerate(runs):
        rcfg = sweep.run_config(cfg, run)
        assert rcfg.train.seed == run["seed"] and rcfg.optim.lr == run["lr"]
        st = train.init_state(rcfg, jax.random.key(rcfg.train.seed))
        hp = train.hparams_from_config(rcfg)
        for _ in range(2):
            st, _ = alone_chunk(st, hp, data, 10)
        got = sweep.take_run(states.params, r)
        assert_params_close(got, st.params)
        images = val.rgb[:4].astype(jnp.float32) / 255.0
        out_sweep = adapter.apply(got, adapter.arch(cfg.adapter, cfg.data), images, val.t_init[:4], jnp.arange(4) % 4, hp.delta_max)
        out_alone = adapter.apply(st.params, adapter.arch(cfg.adapter, cfg.data), images, val.t_init[:4], jnp.arange(4) % 4, hp.delta_max)
        # the outputs of parameters that assert_params_close accepts: as close in relative L2 (2e-4), and
        # elementwise within the 5e-5 an isolated parameter may differ by, times 2 for the layers it feeds
        for name in ("trace", "cost_map", "alpha"):
            x, y = np.asarray(out_sweep[name], np.float64), np.asarray(out_alone[name], np.float64)
            assert np.linalg.norm(x - y) <= 2e-4 * np.linalg.norm(y) + 1e-7, name
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-4, err_msg=name)
        # the runs really differ from each other (the test would catch a sweep that ignores hparams)
        if r:
            first = jax.tree_util.tree_leaves(sweep.take_run(states.params, 0))
            assert max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(first, jax.tree_util.tree_leaves(got))) > 1e-3
        alone_val[r] = evaluate(st.params, hp, val)["trace"]

    # table sorted by val trace error, values those of the runs alone; best checkpoint = best run alone
    table = json.loads((tmp_path / "results.json").read_text())["results"]
    vals = [row["val_trace"] for row in table]
    assert vals == sorted(vals) and [row["run"] for row in table] != [] and len(table) == 4
    for row in table:
        np.testing.assert_allclose(row["val_trace"], alone_val[row["run"]], rtol=1e-3)
    best = table[0]["run"]
    assert best == min(alone_val, key=alone_val.get)
    template = train.init_state(cfg, jax.random.key(0))
    restored, meta = checkpoint.restore(tmp_path / "best", template)
    assert int(restored.step) == 20 and meta["metadata"]["sweep_run"] == best
    assert f"seed = {runs[best]['seed']}" in meta["metadata"]["config"]
    for a, b in zip(jax.tree_util.tree_leaves(restored.params), jax.tree_util.tree_leaves(sweep.take_run(states.params, best))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert "| run |" in (tmp_path / "results.md").read_text()


def _strip_time(path):
    return [{k: v for k, v in json.loads(ln).items() if k != "time"} for ln in path.read_text().splitlines()]


@pytest.mark.slow  # ~35 s of CPU (three sweeps compiled, resumed and evaluated)
def test_sweep_on_fit_loop_masks_a_diverged_run_and_resumes_as_the_uninterrupted_one(tmp_path):
    """The sweep is a stage of ``loop.fit_loop``: a run whose loss is NaN from its first step (w_cost = NaN)
    is masked (diverged, named at step 0, ranked last) while the other trains on; killed after its
    checkpoint at step 2 with steps logged beyond it (and half a line), the resumed sweep drops those
    records and ends as the uninterrupted one, bit for bit (oracle: the uninterrupted sweep)."""
    cfg = make_tiny_cfg(**{"train.steps": 4, "train.chunk_steps": 2, "train.ckpt_every": 2, "train.log_every": 1})
    cfg = replace(cfg, name="mask", **{"sweep.params": {"w_cost": [1.0, float("nan")]}})
    data = sweep.synthetic_data(cfg, 8, 0)
    full = sweep.run_sweep(cfg, data, tmp_path / "full", progress=False)
    assert [r["run"] for r in full["results"]] == [0, 1]
    assert "non-finite loss at step 0" in full["results"][1]["diverged"] and "diverged" not in full["results"][0]
    assert np.isfinite(full["results"][0]["train_trace"]) and full["notes"] == [
        f"sweep run 1 ({{'w_cost': nan}}): {full['results'][1]['diverged']}"]
    recs = _strip_time(tmp_path / "full" / "metrics.jsonl")
    assert [(r["step"], r["run"]) for r in recs] == [(s, k) for s in (1, 2, 3, 4) for k in (0, 1)]
    assert all(np.isfinite(r["loss"]) != (r["run"] == 1) for r in recs)

    sweep.run_sweep(cfg, data, tmp_path / "cut", progress=False, stop_after=2)
    assert checkpoint.latest_step(tmp_path / "cut" / "ckpt") == 2
    with open(tmp_path / "cut" / "metrics.jsonl", "a") as f:  # what a kill during steps 3-4 leaves behind
        f.write(json.dumps({"step": 3, "run": 0, "loss": -1.0}) + "\n" + '{"step": 4, "ru')
    cut = sweep.run_sweep(cfg, data, tmp_path / "cut", progress=False)
    assert _strip_time(tmp_path / "cut" / "metrics.jsonl") == recs
    for a, b in zip(jax.tree.leaves(full["states"]), jax.tree.leaves(cut["states"])):
        if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert (tmp_path / "cut" / "ckpt" / "step_00000004.safetensors").read_bytes() == \
        (tmp_path / "full" / "ckpt" / "step_00000004.safetensors").read_bytes()
