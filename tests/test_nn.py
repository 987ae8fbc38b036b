"""Primitives against independent references (NumPy closed forms, PyTorch)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctjax import pytree
from ctjax.models import nn

torch = pytest.importorskip("torch")


def test_dense_and_mlp_match_numpy():
    p = nn.mlp_init(jax.random.key(0), (5, 7, 3))
    x = np.random.default_rng(0).normal(size=(4, 5)).astype(np.float32)
    h = x @ np.asarray(p["l0"]["w"]) + np.asarray(p["l0"]["b"])
    h = np.asarray(jax.nn.gelu(h))
    y = h @ np.asarray(p["l1"]["w"]) + np.asarray(p["l1"]["b"])
    np.testing.assert_allclose(nn.mlp(p, jnp.asarray(x)), y, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("stride", [1, 2])
def test_conv2d_matches_torch(stride):
    p = nn.conv2d_init(jax.random.key(1), 3, 6, 3)
    p["b"] = jnp.arange(6, dtype=jnp.float32)
    x = np.random.default_rng(1).normal(size=(2, 8, 8, 3)).astype(np.float32)
    ours = np.asarray(nn.conv2d(p, jnp.asarray(x), stride=stride))
    w = torch.from_numpy(np.asarray(p["w"]).transpose(3, 2, 0, 1).copy())
    ref = torch.nn.functional.conv2d(torch.from_numpy(x.transpose(0, 3, 1, 2)), w, torch.from_numpy(np.array(p["b"])),
                                     stride=stride, padding=1).numpy().transpose(0, 2, 3, 1)
    if stride == 2:  # XLA "SAME" pads (0, 1) for even inputs, torch pads (1, 1): compare the shared region
        ours = np.asarray(nn.conv2d(p, jnp.asarray(x), stride=2, padding=((1, 1), (1, 1))))
    np.testing.assert_allclose(ours, ref, rtol=1e-4, atol=1e-4)


def test_group_and_layer_norm_match_torch():
    x = np.random.default_rng(2).normal(size=(2, 4, 4, 8)).astype(np.float32) * 3 + 1
    p = nn.group_norm_init(8)
    p = {"scale": jnp.linspace(0.5, 2, 8), "bias": jnp.linspace(-1, 1, 8)}
    ours = np.asarray(nn.group_norm(p, jnp.asarray(x), groups=4))
    ref = torch.nn.functional.group_norm(torch.from_numpy(x.transpose(0, 3, 1, 2)), 4, torch.from_numpy(np.array(p["scale"])),
                                         torch.from_numpy(np.array(p["bias"])), eps=1e-5).numpy().transpose(0, 2, 3, 1)
    np.testing.assert_allclose(ours, ref, rtol=1e-4, atol=1e-4)
    lp = {"scale": jnp.linspace(0.5, 2, 8), "bias": jnp.linspace(-1, 1, 8)}
    ref = torch.nn.functional.layer_norm(torch.from_numpy(x), (8,), torch.from_numpy(np.array(lp["scale"])),
                                         torch.from_numpy(np.array(lp["bias"]))).numpy()
    np.testing.assert_allclose(nn.layer_norm(lp, jnp.asarray(x)), ref, rtol=1e-4, atol=1e-4)


def _np_attention(p, xq, xkv, heads, mask=None):
    def lin(q, x):
        return x @ np.asarray(q["w"]) + np.asarray(q["b"])

    q, k, v = lin(p["q"], xq), lin(p["k"], xkv), lin(p["v"], xkv)
    d = q.shape[-1] // heads
    out = np.zeros_like(q)
    for h in range(heads):
        s = slice(h * d, (h + 1) * d)
        logits = q[:, s] @ k[:, s].T / np.sqrt(d)
        if mask is not None:
            logits = np.where(mask[None, :], logits, -np.inf)
        w = np.exp(logits - logits.max(-1, keepdims=True))
        w /= w.sum(-1, keepdims=True)
        out[:, s] = w @ v[:, s]
    return lin(p["o"], out)


def test_multihead_self_and_cross_attention_match_bruteforce():
    rng = np.random.default_rng(3)
    p = nn.mha_init(jax.random.key(3), 16, d_kv=12)
    xq = rng.normal(size=(5, 16)).astype(np.float32)
    xkv = rng.normal(size=(7, 12)).astype(np.float32)
    mask = np.array([1, 1, 0, 1, 0, 1, 1], bool)
    ours = nn.mha(p, jnp.asarray(xq), jnp.asarray(xkv), num_heads=4, mask_BxL=jnp.asarray(mask))
    np.testing.assert_allclose(ours, _np_attention(p, xq, xkv, 4, mask), rtol=1e-4, atol=1e-5)
    ps = nn.mha_init(jax.random.key(4), 16)
    np.testing.assert_allclose(nn.mha(ps, jnp.asarray(xq), num_heads=2), _np_attention(ps, xq, xq, 2), rtol=1e-4, atol=1e-5)


def test_masked_keys_do_not_influence_output():
    p = nn.transformer_block_init(jax.random.key(5), 8)
    x = jax.random.normal(jax.random.key(6), (6, 8))
    mask = jnp.array([1, 1, 1, 0, 0, 1], bool)
    y = nn.transformer_block(p, x, num_heads=2, mask_BxL=mask)
    x2 = x.at[3].set(100.0).at[4].set(-50.0)
    y2 = nn.transformer_block(p, x2, num_heads=2, mask_BxL=mask)
    np.testing.assert_allclose(y[jnp.array([0, 1, 2, 5])], y2[jnp.array([0, 1, 2, 5])], rtol=1e-5, atol=1e-5)


def test_flatten_unflatten_roundtrip_and_errors():
    p = {"a": {"w": jnp.ones((2, 3))}, "b": jnp.zeros(4)}
    flat = pytree.flatten_params(p)
    assert set(flat) == {"a.w", "b"}
    back = pytree.unflatten_params({k: np.asarray(v) for k, v in flat.items()}, p)
    assert jax.tree_util.tree_all(jax.tree_util.tree_map(lambda x, y: bool(jnp.all(x == y)), p, back))
    with pytest.raises(ValueError, match="missing keys: \\['b'\\]"):
        pytree.unflatten_params({"a.w": np.ones((2, 3))}, p)
    with pytest.raises(ValueError, match="unexpected keys"):
        pytree.unflatten_params({**flat, "c": np.ones(1)}, p)
    with pytest.raises(ValueError, match="a.w: expected \\(2, 3\\)"):
        pytree.unflatten_params({"a.w": np.ones((3, 2)), "b": np.zeros(4)}, p)
