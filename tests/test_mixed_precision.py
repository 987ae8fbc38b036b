"""train.compute_dtype = "bfloat16": mixed precision against the float32 computation as the oracle."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctjax.models import adapter, nn
from ctjax.training import stage2 as train
from ctjax.config import ConfigError, from_dict, replace, to_dict
from ctjax.training.sweep import synthetic_data



def _setup(cfg):
    data = train.TrainData(*(jax.device_put(x) for x in synthetic_data(cfg, 32, 0)))
    state = train.init_state(cfg, jax.random.key(0))
    hp = train.hparams_from_config(cfg)
    batch = train.gather_batch(cfg, data, state.key, 0)
    return data, state, hp, batch


@pytest.mark.slow
def test_bf16_loss_and_gradients_track_float32(tiny_cfg):
    c16 = replace(tiny_cfg, **{"train.compute_dtype": "bfloat16"})
    _, state, hp, batch = _setup(tiny_cfg)
    (l32, _), g32 = jax.jit(jax.value_and_grad(lambda p: train.loss_fn(tiny_cfg, p, hp, *batch), has_aux=True))(
        state.params)
    (l16, _), g16 = jax.jit(jax.value_and_grad(lambda p: train.loss_fn(c16, p, hp, *batch), has_aux=True))(
        state.params)
    assert np.isfinite(float(l16))
    assert abs(float(l16) - float(l32)) <= 2e-2 * abs(float(l32)) + 1e-3
    # Gradients: float32 masters get float32 gradients pointing the same way as the float32 ones.
    leaves32, leaves16 = jax.tree_util.tree_leaves(g32), jax.tree_util.tree_leaves(g16)
    assert all(x.dtype == jnp.float32 for x in leaves16)
    v32 = np.concatenate([np.ravel(x) for x in leaves32])
    v16 = np.concatenate([np.ravel(x) for x in leaves16])
    cos = float(v32 @ v16 / (np.linalg.norm(v32) * np.linalg.norm(v16)))
    assert cos > 0.97, cos  # bf16 keeps 8 mantissa bits; unrelated directions would give ~0


def test_bf16_runs_the_model_in_bfloat16(tiny_cfg):
    """The compiled loss really convolves and multiplies in bf16 (not only casts at the ends)."""
    c16 = replace(tiny_cfg, **{"train.compute_dtype": "bfloat16"})
    _, state, hp, batch = _setup(tiny_cfg)
    hlo16 = jax.jit(lambda p: train.loss_fn(c16, p, hp, *batch)[0]).lower(state.params).as_text()
    hlo32 = jax.jit(lambda p: train.loss_fn(tiny_cfg, p, hp, *batch)[0]).lower(state.params).as_text()
    conv16 = [ln for ln in hlo16.splitlines() if "convolution" in ln and "=" in ln]
    assert conv16 and all("bf16" in ln for ln in conv16)
    assert "bf16" not in hlo32


@pytest.mark.slow
def test_bf16_training_keeps_float32_masters_and_learns(tiny_cfg):
    c16 = replace(tiny_cfg, **{"train.compute_dtype": "bfloat16"})
    data, state, hp, _ = _setup(c16)
    step = jax.jit(train.make_train(c16)[0])
    losses = []
    for _ in range(25):
        state, m = step(state, hp, data)
        losses.append(float(m["loss"]))
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(state.params))
    assert np.all(np.isfinite(losses)) and np.mean(losses[-5:]) < np.mean(losses[:5])


@pytest.mark.slow
def test_outputs_stay_float32_under_bf16_params(tiny_cfg):
    p16 = nn.cast_floating(adapter.init(jax.random.key(1), adapter.arch(tiny_cfg.adapter, tiny_cfg.data)), jnp.bfloat16)
    r = tiny_cfg.data.image_size
    img = jnp.zeros((r, r, 3), jnp.float32)
    t = jnp.zeros((tiny_cfg.data.num_waypoints, 2), jnp.float32)
    out = adapter.apply_one(p16, adapter.arch(tiny_cfg.adapter, tiny_cfg.data), img, t, 0)
    assert {k: v.dtype for k, v in out.items()} == {k: jnp.float32 for k in out}


def test_compute_dtype_is_validated(tiny_cfg):
    raw = to_dict(tiny_cfg)
    raw["train"]["compute_dtype"] = "float16"
    with pytest.raises(ConfigError, match="train.compute_dtype"):
        from_dict(raw)
