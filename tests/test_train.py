"""Scanned training: it learns (overfit), resume is bitwise, NaN/Inf stops the run with its step and term."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_tiny_cfg

from ctjax import checkpoint
from ctjax.training import stage2 as train
from ctjax.training import loop


def _toy_data(m=8, seed=0):
    rng = np.random.default_rng(seed)
    imgs = rng.integers(0, 255, (m, 32, 32, 3)).astype(np.uint8)
    t_init = rng.uniform(-0.5, 0.5, (m, 8, 2)).astype(np.float32)
    ref = np.clip(t_init[:, None] + rng.normal(0, 0.15, (m, 4, 8, 2)), -1, 1).astype(np.float32)
    cost = rng.uniform(0, 1, (m, 4, 32, 32)).astype(np.float32)
    valid = np.ones((m, 4), bool)
    valid[0, 2] = False
    return imgs, t_init, ref, cost, valid


@pytest.mark.slow
def test_training_overfits_a_tiny_batch():
    cfg = make_tiny_cfg(**{"optim.lr": 2e-3, "loss.trav": 0.0, "loss.cost": 0.0, "loss.smooth": 0.0,
                           "train.steps": 300, "train.chunk_steps": 300, "train.batch_size": 8})
    data = train.make_train_data(*_toy_data(m=4))
    state = train.init_state(cfg, jax.random.key(0))
    _, chunk = train.make_train(cfg)
    state, metrics = jax.jit(chunk, static_argnums=3)(state, train.hparams_from_config(cfg), data, 300)
    first = float(np.mean(metrics["trace"][:5]))
    last = float(np.mean(metrics["trace"][-5:]))
    assert last < first / 10, (first, last)


def test_invalid_pairs_are_never_sampled():
    data = train.make_train_data(*_toy_data())
    pairs = np.asarray(data.pairs)
    assert len(pairs) == 8 * 4 - 1 and not any((p == [0, 2]).all() for p in pairs)


@pytest.mark.slow
def test_resume_is_bitwise_identical(tmp_path):
    cfg = make_tiny_cfg(**{"train.steps": 20, "train.chunk_steps": 10, "train.ckpt_every": 10})
    data = train.make_train_data(*_toy_data())
    full = train.fit(cfg, data, tmp_path / "full", progress=False)
    train.fit(cfg, data, tmp_path / "part", progress=False, stop_after=10)
    assert checkpoint.latest_step(tmp_path / "part" / "ckpt") == 10
    resumed = train.fit(cfg, data, tmp_path / "part", progress=False)
    for a, b in zip(jax.tree_util.tree_leaves(full.params), jax.tree_util.tree_leaves(resumed.params)):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    rows = [json.loads(line) for line in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "loss" in r] == [5, 10, 15, 20]


@pytest.mark.slow
def test_nonfinite_loss_names_step_and_term_and_keeps_last_good_checkpoint(tmp_path):
    cfg = make_tiny_cfg(**{"train.steps": 30, "train.chunk_steps": 10, "train.ckpt_every": 10})
    imgs, t_init, ref, cost, valid = _toy_data()
    data = train.make_train_data(imgs, t_init, ref, cost, valid)
    train.fit(cfg, data, tmp_path / "run", progress=False, stop_after=10)
    bad = data._replace(cost_maps=jnp.full_like(data.cost_maps, jnp.inf))
    with pytest.raises(loop.NonFiniteLoss, match=r"step 10: term '(loss|trav|cost|cost_weighted)'.*last good checkpoint: step 10"):
        train.fit(cfg, bad, tmp_path / "run", progress=False)
    assert checkpoint.latest_step(tmp_path / "run" / "ckpt") == 10


def test_bad_training_data_is_rejected():
    imgs, t_init, ref, cost, valid = _toy_data()
    with pytest.raises(ValueError, match="t_init"):
        train.make_train_data(imgs, t_init * 3, ref, cost, valid)
    with pytest.raises(ValueError, match="no labeled"):
        train.make_train_data(imgs, t_init, ref, cost, np.zeros_like(valid))
