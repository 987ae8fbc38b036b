"""Neural-network primitives as init/apply pairs over nested-dict parameters (no Flax).

Every layer is a pair ``<layer>_init(key, ...) -> params`` and ``<layer>(params, x, ...) -> y``; params are
plain nested dicts of arrays, so their flattened paths are readable checkpoint keys. Shapes follow the
nanodo habit of shape-suffixed names: ``x_BxLxD`` is [batch, length, model dim].

Layouts: dense ``w`` is [d_in, d_out]; conv ``w`` is HWIO [k, k, c_in, c_out] on NHWC inputs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp

Params = dict
Array = jax.Array


# ----------------------------------------------------------------------------------------------- dense
def dense_init(key, d_in: int, d_out: int, *, bias: bool = True, scale: float | None = None) -> Params:
    """Lecun-normal weights (std = scale / sqrt(d_in)), zero bias."""
    std = (1.0 if scale is None else scale) / math.sqrt(d_in)
    p = {"w": std * jax.random.normal(key, (d_in, d_out), jnp.float32)}
    if bias:
        p["b"] = jnp.zeros((d_out,), jnp.float32)
    return p


def dense(p: Params, x: Array) -> Array:
    y = jnp.einsum("...i,io->...o", x, p["w"])
    return y + p["b"] if "b" in p else y


def lora_delta(p: Params, x: Array, lora_scale) -> Array:
    """The LoRA update ``lora_scale * (x A) B`` of one projection (``ctjax.models.lora``): ``p`` holds
    ``a`` [d_in, r] and ``b`` [r, d_out]; x [..., d_in] -> [..., d_out]."""
    return lora_scale * jnp.einsum("...r,ro->...o", jnp.einsum("...i,ir->...r", x, p["a"]), p["b"])


# ------------------------------------------------------------------------------------------------ conv
def conv2d_init(key, c_in: int, c_out: int, k: int, *, bias: bool = True, scale: float = 1.0) -> Params:
    """He-normal weights for ReLU nets: std = scale * sqrt(2 / (k*k*c_in))."""
    std = scale * math.sqrt(2.0 / (k * k * c_in))
    p = {"w": std * jax.random.normal(key, (k, k, c_in, c_out), jnp.float32)}
    if bias:
        p["b"] = jnp.zeros((c_out,), jnp.float32)
    return p


def conv2d(p: Params, x_BxHxWxC: Array, *, stride: int = 1, padding: str | Sequence = "SAME") -> Array:
    y = jax.lax.conv_general_dilated(
        x_BxHxWxC,
        p["w"],
        window_strides=(stride, stride),
        padding=padding,
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )
    return y + p["b"] if "b" in p else y


def conv_transpose2d_init(key, c_in: int, c_out: int, k: int) -> Params:
    return conv2d_init(key, c_in, c_out, k)


def upsample2x(x_BxHxWxC: Array) -> Array:
    """Nearest-neighbour 2x upsampling."""
    return jnp.repeat(jnp.repeat(x_BxHxWxC, 2, axis=-3), 2, axis=-2)


# ----------------------------------------------------------------------------------------------- norms
def layer_norm_init(d: int) -> Params:
    return {"scale": jnp.ones((d,), jnp.float32), "bias": jnp.zeros((d,), jnp.float32)}


def cast_floating(tree, dtype):
    """Every floating leaf of ``tree`` as ``dtype`` (integer / key leaves untouched); mixed precision."""
    return jax.tree_util.tree_map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def layer_norm(p: Params, x: Array, *, eps: float = 1e-5) -> Array:
    """LayerNorm; statistics in float32 whatever the input dtype, the result in the input dtype."""
    x32 = x.astype(jnp.float32)
    mean = jnp.mean(x32, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x32 - mean), axis=-1, keepdims=True)
    return ((x32 - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype) * p["scale"] + p["bias"]


def group_norm_init(c: int) -> Params:
    return {"scale": jnp.ones((c,), jnp.float32), "bias": jnp.zeros((c,), jnp.float32)}


def group_norm(p: Params, x_BxHxWxC: Array, *, groups: int, eps: float = 1e-5) -> Array:
    """GroupNorm over (H, W, C/groups) of NHWC inputs; batch-size independent (no running stats)."""
    *lead, h, w, c = x_BxHxWxC.shape
    if c % groups:
        raise ValueError(f"group_norm: channels {c} not divisible by groups {groups}")
    xg = x_BxHxWxC.reshape(*lead, h, w, groups, c // groups).astype(jnp.float32)  # f32 statistics
    mean = jnp.mean(xg, axis=(-4, -3, -1), keepdims=True)
    var = jnp.mean(jnp.square(xg - mean), axis=(-4, -3, -1), keepdims=True)
    xg = ((xg - mean) * jax.lax.rsqrt(var + eps)).astype(x_BxHxWxC.dtype)
    return xg.reshape(*lead, h, w, c) * p["scale"] + p["bias"]


# ------------------------------------------------------------------------------------------------- mlp
def mlp_init(key, dims: Sequence[int], *, final_scale: float = 1.0) -> Params:
    """An MLP with layers dims[0]->dims[1]->...; the last layer's weights scaled by ``final_scale``."""
    keys = jax.random.split(key, len(dims) - 1)
    n = len(dims) - 1
    return {
        f"l{i}": dense_init(keys[i], dims[i], dims[i + 1], scale=final_scale if i == n - 1 else 1.0)
        for i in range(n)
    }


def mlp(p: Params, x: Array, *, act: Callable[[Array], Array] = jax.nn.gelu) -> Array:
    n = len(p)
    for i in range(n):
        x = dense(p[f"l{i}"], x)
        if i < n - 1:
            x = act(x)
    return x


# ------------------------------------------------------------------------------------------- attention
def mha_init(key, d_model: int, *, d_kv: int | None = None) -> Params:
    """Multi-head attention projections; ``d_kv`` is the key/value input width (cross-attention)."""
    d_kv = d_model if d_kv is None else d_kv
    kq, kk, kv, ko = jax.random.split(key, 4)
    return {
        "q": dense_init(kq, d_model, d_model),
        "k": dense_init(kk, d_kv, d_model),
        "v": dense_init(kv, d_kv, d_model),
        "o": dense_init(ko, d_model, d_model),
    }


def attention_weights(q_BxHxQxK: Array, k_BxHxLxK: Array, mask_BxL: Array | None) -> Array:
    """Softmax attention weights, computed in float32 and returned in the inputs' dtype."""
    logits = jnp.einsum("...hqk,...hlk->...hql", q_BxHxQxK, k_BxHxLxK, preferred_element_type=jnp.float32)
    logits = logits / math.sqrt(q_BxHxQxK.shape[-1])
    if mask_BxL is not None:
        logits = jnp.where(mask_BxL[..., None, None, :], logits, jnp.finfo(logits.dtype).min)
    return jax.nn.softmax(logits, axis=-1).astype(q_BxHxQxK.dtype)


def mha(
    p: Params,
    x_BxQxD: Array,
    kv_BxLxD: Array | None = None,
    *,
    num_heads: int,
    mask_BxL: Array | None = None,
) -> Array:
    """Self-attention (``kv`` None) or cross-attention of queries ``x`` to ``kv``.

    ``mask_BxL`` marks valid key positions (True = attend); masked keys get zero weight.
    """
    kv_BxLxD = x_BxQxD if kv_BxLxD is None else kv_BxLxD
    d = p["q"]["w"].shape[1]
    if d % num_heads:
        raise ValueError(f"mha: model dim {d} not divisible by num_heads {num_heads}")
    hd = d // num_heads

    def heads(t):  # [..., L, D] -> [..., H, L, hd]
        return jnp.swapaxes(t.reshape(*t.shape[:-1], num_heads, hd), -2, -3)

    q = heads(dense(p["q"], x_BxQxD))
    k = heads(dense(p["k"], kv_BxLxD))
    v = heads(dense(p["v"], kv_BxLxD))
    w = attention_weights(q, k, mask_BxL)
    o = jnp.einsum("...hql,...hlk->...hqk", w, v)
    o = jnp.swapaxes(o, -2, -3).reshape(*x_BxQxD.shape[:-1], d)
    return dense(p["o"], o)


# ----------------------------------------------------------------------------------------- transformer
def transformer_block_init(key, d_model: int, *, mlp_ratio: int = 4) -> Params:
    ka, km = jax.random.split(key)
    return {
        "ln1": layer_norm_init(d_model),
        "attn": mha_init(ka, d_model),
        "ln2": layer_norm_init(d_model),
        "mlp": mlp_init(km, (d_model, mlp_ratio * d_model, d_model)),
    }


def transformer_block(p: Params, x_BxLxD: Array, *, num_heads: int, mask_BxL: Array | None = None) -> Array:
    """Pre-LN transformer block: x + MHA(LN(x)); x + MLP(LN(x))."""
    h = layer_norm(p["ln1"], x_BxLxD)
    x_BxLxD = x_BxLxD + mha(p["attn"], h, num_heads=num_heads, mask_BxL=mask_BxL)
    h = layer_norm(p["ln2"], x_BxLxD)
    return x_BxLxD + mlp(p["mlp"], h)


def cross_attention_block_init(key, d_model: int, *, mlp_ratio: int = 4) -> Params:
    ka, km = jax.random.split(key)
    return {
        "ln_q": layer_norm_init(d_model),
        "ln_kv": layer_norm_init(d_model),
        "attn": mha_init(ka, d_model),
        "ln2": layer_norm_init(d_model),
        "mlp": mlp_init(km, (d_model, mlp_ratio * d_model, d_model)),
    }


def cross_attention_block(
    p: Params, q_BxQxD: Array, kv_BxLxD: Array, *, num_heads: int, mask_BxL: Array | None = None
) -> Array:
    """Queries attend to key/value tokens (pre-LN), then an MLP; both residual."""
    h = mha(
        p["attn"],
        layer_norm(p["ln_q"], q_BxQxD),
        layer_norm(p["ln_kv"], kv_BxLxD),
        num_heads=num_heads,
        mask_BxL=mask_BxL,
    )
    q_BxQxD = q_BxQxD + h
    return q_BxQxD + mlp(p["mlp"], layer_norm(p["ln2"], q_BxQxD))


# -------------------------------------------------------------------------------------------- utilities
def param_count(params) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))
