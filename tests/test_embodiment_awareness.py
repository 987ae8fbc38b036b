"""CE-Adapter learns embodiment-specific residuals where the embodiments' costs differ, and none where
they are equal (issue 7's check that traces differ across embodiments where their cost maps differ)."""

import jax
import numpy as np
import pytest
from conftest import make_tiny_cfg

from ctjax.models import adapter
from ctjax.training import stage2 as train


def _task(m=32, seed=0):
    """Half the images carry a bright 'stairs' patch: there the legged robot's reference bends left and
    the wheeled robot's right (their cost maps differ); elsewhere every embodiment's reference is T_init."""
    rng = np.random.default_rng(seed)
    imgs = rng.integers(60, 120, (m, 32, 32, 3)).astype(np.uint8)
    stairs = np.arange(m) % 2 == 0
    imgs[stairs, 8:24, 8:24] = 250
    t = np.linspace(0.8, -0.6, 8)
    t_init = np.stack([np.zeros(8), t], -1)[None].repeat(m, 0).astype(np.float32)
    shift = np.array([0.0, -0.25, 0.25, 0.0], np.float32)  # human, legged, wheeled, bicycle
    bump = np.sin(np.linspace(0, np.pi, 8)).astype(np.float32)
    ref = np.repeat(t_init[:, None], 4, 1).copy()
    ref[stairs, :, :, 0] += shift[None, :, None] * bump[None, None, :]
    cost = np.zeros((m, 4, 32, 32), np.float32)
    cost[stairs, 1, 8:24, 8:24] = 1.0  # the costs differ only on stairs images
    cost[stairs, 2, 8:24, 8:24] = 0.5
    return imgs, t_init, ref, cost, np.ones((m, 4), bool), stairs


@pytest.mark.slow
def test_adapter_traces_differ_across_embodiments_only_where_costs_differ():
    cfg = make_tiny_cfg(**{"optim.lr": 3e-3, "loss.cost": 0.0, "loss.trav": 0.2, "train.batch_size": 16})
    imgs, t_init, ref, cost, valid, stairs = _task()
    data = train.make_train_data(imgs, t_init, ref, cost, valid)
    state = train.init_state(cfg, jax.random.key(0))
    step, _ = train.make_train(cfg)
    step = jax.jit(step)
    hp = train.hparams_from_config(cfg)
    for _ in range(250):
        state, _ = step(state, hp, data)
    out = adapter.apply_all_embodiments(state.params, adapter.arch(cfg.adapter, cfg.data), imgs[:8].astype(np.float32) / 255.0, t_init[:8])
    tr = np.asarray(out["trace"])  # [8, E, N, 2]
    spread = np.abs(tr[:, 1, :, 0] - tr[:, 2, :, 0]).mean(-1)  # legged vs wheeled, mean |dx| per image
    on, off = spread[stairs[:8]].mean(), spread[~stairs[:8]].mean()
    assert on > 0.15, (on, off)  # the reference gap is 0.5 * mean(bump) ~ 0.3
    assert off < 0.5 * on, (on, off)
