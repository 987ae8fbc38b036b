"""Neural-network primitives as init/apply pairs over nested-dict parameters (no Flax).

Every layer is a pair ``<layer>_init(key, ...) -> params`` and ``<layer>(params, x, ...) -> y``; params are
plain nested dicts of arrays, so their flattened paths are readable checkpoint keys. Shapes follow the
nanodo habit of shape-suffixed names: ``x_BxLxD`` is [batch, length, model dim].

Parameters are described before they are made: ``<layer>_spec(...)`` is a flat dict ``{"path.to.leaf":
(shape, value, kind)}`` (kind "normal": normal(0, value); "const": filled with value), specs nest with
``prefixed``, and ``draw_params(key, spec)`` makes the tree, each leaf from a key derived from its path
alone (``pytree.key_for``): adding a layer leaves every other parameter's initial value unchanged.
``<layer>_init(key, ...)`` is ``draw_params(key, <layer>_spec(...))``.

Layouts: dense ``w`` is [d_in, d_out]; conv ``w`` is HWIO [k, k, c_in, c_out] on NHWC inputs.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ctjax import pytree

Params = dict
Array = jax.Array
Spec = dict  # {"path.to.leaf": (shape, value, kind)}


# ------------------------------------------------------------------------------------- parameter specs
def prefixed(prefix: str, spec: Spec) -> Spec:
    """``spec`` with every path under ``prefix`` (``prefixed("attn", {"q.w": ...}) == {"attn.q.w": ...}``)."""
    return {f"{prefix}.{k}": v for k, v in spec.items()}


def draw_params(key, spec: Spec) -> Params:
    """Make a nested param tree from a description ``{"a.b.w": (shape, value, kind)}``: kind "normal"
    draws normal(0, value) (value = the standard deviation), kind "const" fills with value; float32.

    A normal leaf at path ``P`` with std ``s`` and ``size`` elements is ``s`` times the first ``size``
    values (row-major) of ``normal(fold_in(key_for(key, P), j), (DRAW_BLOCK,))`` for blocks j = 0, 1, ...
    concatenated: it depends only on ``key``, ``P``, its shape and std, never on the other leaves, so adding
    a layer changes no other initial value. One compiled program per spec, with ONE random op for all the
    blocks of all leaves (one op per leaf, or per shape, compiled far slower on CPU: ~1 s an op)."""
    if not isinstance(spec, dict):
        raise TypeError(f"draw_params: spec must be a dict {{'path.to.leaf': (shape, value, kind)}}, got {type(spec).__name__}")
    items = []
    for n in sorted(spec):
        try:
            shape, value, kind = spec[n]
        except (TypeError, ValueError):
            raise ValueError(f"draw_params: spec[{n!r}] must be (shape, value, kind), got {spec[n]!r}") from None
        if kind not in ("normal", "const"):
            raise ValueError(f"draw_params: spec[{n!r}]: unknown kind {kind!r}; expected 'normal' or 'const'")
        items.append((n, tuple(int(d) for d in shape), float(value), kind))
    return _draw(key, tuple(items))


DRAW_BLOCK = 1024  # normal values per key in ``draw_params`` (a leaf of n values uses ceil(n / 1024) keys)


@functools.partial(jax.jit, static_argnums=1)
def _draw(key, items: tuple) -> Params:
    flat = {n: jnp.full(shape, v, jnp.float32) for n, shape, v, kind in items if kind == "const"}
    normal = [(n, shape, std) for n, shape, std, kind in items if kind == "normal"]
    if normal:
        sizes = [math.prod(shape) for _, shape, _ in normal]
        blocks = [-(-size // DRAW_BLOCK) for size in sizes]
        first = np.concatenate([[0], np.cumsum(blocks)]).astype(np.int64)
        leaf_of_block = np.repeat(np.arange(len(normal)), blocks)
        block_in_leaf = np.concatenate([np.arange(b) for b in blocks]).astype(np.uint32)
        lo, hi = (jnp.asarray(np.asarray(h, np.uint32)) for h in zip(*(pytree.path_hash(n) for n, _, _ in normal)))
        leaf_keys = jax.vmap(lambda a, b: jax.random.fold_in(jax.random.fold_in(key, a), b))(lo, hi)  # key_for
        block_keys = jax.vmap(jax.random.fold_in)(leaf_keys[leaf_of_block], jnp.asarray(block_in_leaf))
        z = jax.vmap(lambda k: jax.random.normal(k, (DRAW_BLOCK,), jnp.float32))(block_keys)
        # the barrier keeps XLA from folding a std into the normal's own constants, which it does for some
        # leaves and not others (depending on their neighbours): a leaf's value must not depend on the
        # other leaves, to the last bit, jitted or not
        z = jax.lax.optimization_barrier(z)
        for (n, shape, std), size, a, b in zip(normal, sizes, first[:-1], first[1:]):
            flat[n] = std * z[int(a) : int(b)].reshape(-1)[:size].reshape(shape)
    tree: dict = {}
    for n, *_ in items:
        *parents, leaf = n.split(".")
        node = tree
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = flat[n]
    return tree


# ----------------------------------------------------------------------------------------------- dense
def dense_spec(d_in: int, d_out: int, *, bias: bool = True, scale: float | None = None) -> Spec:
    """Lecun-normal weights (std = scale / sqrt(d_in)), zero bias."""
    std = (1.0 if scale is None else scale) / math.sqrt(d_in)
    s = {"w": ((d_in, d_out), std, "normal")}
    if bias:
        s["b"] = ((d_out,), 0.0, "const")
    return s


def dense_init(key, d_in: int, d_out: int, *, bias: bool = True, scale: float | None = None) -> Params:
    """Lecun-normal weights (std = scale / sqrt(d_in)), zero bias."""
    return draw_params(key, dense_spec(d_in, d_out, bias=bias, scale=scale))


def dense(p: Params, x: Array) -> Array:
    y = jnp.einsum("...i,io->...o", x, p["w"])
    return y + p["b"] if "b" in p else y


def lora_delta(p: Params, x: Array, lora_scale) -> Array:
    """The LoRA update ``lora_scale * (x A) B`` of one projection (``ctjax.models.lora``): ``p`` holds
    ``a`` [d_in, r] and ``b`` [r, d_out]; x [..., d_in] -> [..., d_out]."""
    return lora_scale * jnp.einsum("...r,ro->...o", jnp.einsum("...i,ir->...r", x, p["a"]), p["b"])


# ------------------------------------------------------------------------------------------------ conv
def conv2d_spec(c_in: int, c_out: int, k: int, *, bias: bool = True, scale: float = 1.0) -> Spec:
    """He-normal weights for ReLU nets: std = scale * sqrt(2 / (k*k*c_in)); zero bias."""
    std = scale * math.sqrt(2.0 / (k * k * c_in))
    s = {"w": ((k, k, c_in, c_out), std, "normal")}
    if bias:
        s["b"] = ((c_out,), 0.0, "const")
    return s


def conv2d_init(key, c_in: int, c_out: int, k: int, *, bias: bool = True, scale: float = 1.0) -> Params:
    """He-normal weights for ReLU nets: std = scale * sqrt(2 / (k*k*c_in))."""
    return draw_params(key, conv2d_spec(c_in, c_out, k, bias=bias, scale=scale))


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


def area_downsample_u8(x_BxHxWxC: Array, size: int) -> Array:
    """``cv2.resize(u8, (size, size), interpolation=cv2.INTER_AREA) / 255`` for images given as float
    ``u8 / 255`` [B, H, W, C] whose side is an integer multiple ``f`` of ``size``: the mean of each f x f
    block on the uint8 grid, rounded as OpenCV rounds it (half up for f = 2, its fast path; half to even
    otherwise), so a model's in-graph copy holds the uint8 values of the dataset's stored training copy
    (as a float within one ulp of u8 / 255). Inputs off the 1/255 grid are first rounded to it (the uint8
    image they stand for)."""
    b, h, w, c = x_BxHxWxC.shape
    if h != w or h % size:
        raise ValueError(f"area_downsample_u8: expected a square image whose side is a multiple of {size}, got {h}x{w}")
    f = h // size
    if f == 1:
        return x_BxHxWxC
    u = jnp.round(x_BxHxWxC.astype(jnp.float32) * 255.0)
    s = u.reshape(b, size, f, size, f, c).sum(axis=(2, 4))  # integers < 2**24: exact in float32
    q = jnp.floor((s + 2.0) / 4.0) if f == 2 else jnp.round(s / float(f * f))
    return (q / 255.0).astype(x_BxHxWxC.dtype)


def upsample2x(x_BxHxWxC: Array) -> Array:
    """Nearest-neighbour 2x upsampling."""
    return jnp.repeat(jnp.repeat(x_BxHxWxC, 2, axis=-3), 2, axis=-2)


# ----------------------------------------------------------------------------------------------- norms
def layer_norm_spec(d: int) -> Spec:
    return {"scale": ((d,), 1.0, "const"), "bias": ((d,), 0.0, "const")}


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


def group_norm_spec(c: int) -> Spec:
    return {"scale": ((c,), 1.0, "const"), "bias": ((c,), 0.0, "const")}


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
def mlp_spec(dims: Sequence[int], *, final_scale: float = 1.0) -> Spec:
    """An MLP with layers dims[0]->dims[1]->... (``l0``, ``l1``, ...); the last layer's weights scaled by
    ``final_scale``."""
    n = len(dims) - 1
    s = {}
    for i in range(n):
        s.update(prefixed(f"l{i}", dense_spec(dims[i], dims[i + 1], scale=final_scale if i == n - 1 else 1.0)))
    return s


def mlp_init(key, dims: Sequence[int], *, final_scale: float = 1.0) -> Params:
    """An MLP with layers dims[0]->dims[1]->...; the last layer's weights scaled by ``final_scale``."""
    return draw_params(key, mlp_spec(dims, final_scale=final_scale))


def mlp(p: Params, x: Array, *, act: Callable[[Array], Array] = jax.nn.gelu) -> Array:
    n = len(p)
    for i in range(n):
        x = dense(p[f"l{i}"], x)
        if i < n - 1:
            x = act(x)
    return x


# ------------------------------------------------------------------------------------------- attention
def mha_spec(d_model: int, *, d_kv: int | None = None) -> Spec:
    """Multi-head attention projections; ``d_kv`` is the key/value input width (cross-attention)."""
    d_kv = d_model if d_kv is None else d_kv
    return {
        **prefixed("q", dense_spec(d_model, d_model)),
        **prefixed("k", dense_spec(d_kv, d_model)),
        **prefixed("v", dense_spec(d_kv, d_model)),
        **prefixed("o", dense_spec(d_model, d_model)),
    }


def mha_init(key, d_model: int, *, d_kv: int | None = None) -> Params:
    """Multi-head attention projections; ``d_kv`` is the key/value input width (cross-attention)."""
    return draw_params(key, mha_spec(d_model, d_kv=d_kv))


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
def transformer_block_spec(d_model: int, *, mlp_ratio: int = 4) -> Spec:
    return {
        **prefixed("ln1", layer_norm_spec(d_model)),
        **prefixed("attn", mha_spec(d_model)),
        **prefixed("ln2", layer_norm_spec(d_model)),
        **prefixed("mlp", mlp_spec((d_model, mlp_ratio * d_model, d_model))),
    }


def transformer_block_init(key, d_model: int, *, mlp_ratio: int = 4) -> Params:
    return draw_params(key, transformer_block_spec(d_model, mlp_ratio=mlp_ratio))


def transformer_block(p: Params, x_BxLxD: Array, *, num_heads: int, mask_BxL: Array | None = None) -> Array:
    """Pre-LN transformer block: x + MHA(LN(x)); x + MLP(LN(x))."""
    h = layer_norm(p["ln1"], x_BxLxD)
    x_BxLxD = x_BxLxD + mha(p["attn"], h, num_heads=num_heads, mask_BxL=mask_BxL)
    h = layer_norm(p["ln2"], x_BxLxD)
    return x_BxLxD + mlp(p["mlp"], h)


def cross_attention_block_spec(d_model: int, *, mlp_ratio: int = 4) -> Spec:
    return {
        **prefixed("ln_q", layer_norm_spec(d_model)),
        **prefixed("ln_kv", layer_norm_spec(d_model)),
        **prefixed("attn", mha_spec(d_model)),
        **prefixed("ln2", layer_norm_spec(d_model)),
        **prefixed("mlp", mlp_spec((d_model, mlp_ratio * d_model, d_model))),
    }


def cross_attention_block_init(key, d_model: int, *, mlp_ratio: int = 4) -> Params:
    return draw_params(key, cross_attention_block_spec(d_model, mlp_ratio=mlp_ratio))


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
