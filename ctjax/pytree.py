"""Parameter pytrees by path: dotted keys for checkpoints and exports, and keys for initialisation.

A parameter's path (``"encoder.layers.0.attn.q.w"``) is its name everywhere: in safetensors files, in
exported models, and in the key it is initialised from (``key_for``), so adding a layer changes no other
parameter's name or initial value.
"""

from __future__ import annotations

import hashlib

import jax
import jax.numpy as jnp

Array = jax.Array


def path_hash(path: str) -> tuple[int, int]:
    """A stable 64-bit hash of a parameter path (blake2b, the same in every process and on every
    machine), as two 32-bit halves (low, high) for ``jax.random.fold_in``."""
    if not isinstance(path, str):
        raise TypeError(f"path_hash: path must be a dotted string like 'encoder.stem.w', got {type(path).__name__}")
    h = int.from_bytes(hashlib.blake2b(path.encode(), digest_size=8).digest(), "little")
    return h & 0xFFFFFFFF, h >> 32


def key_for(key, path: str):
    """The key of the parameter at ``path`` (a dotted string) in a tree initialised from ``key``: the path's
    64-bit hash folded into ``key`` (``fold_in`` of the low half, then of the high half). It depends on
    nothing but ``key`` and ``path``, so adding, removing or renaming one parameter leaves every other
    parameter's key, hence its initial value, unchanged."""
    lo, hi = path_hash(path)
    return jax.random.fold_in(jax.random.fold_in(key, lo), hi)


def path_to_key(path) -> str:
    """A pytree key path (dict keys, sequence indices, NamedTuple fields) as a dotted string."""
    parts = []
    for k in path:
        for attr in ("key", "idx", "name"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return ".".join(parts)


def flatten_params(params, prefix: str = "") -> dict[str, Array]:
    """Nested dict -> {"a.b.c": array}; the checkpoint and export keys."""
    return {prefix + path_to_key(path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]}


def unflatten_params(flat: dict, template) -> dict:
    """Rebuild a pytree shaped like ``template`` from flat keys; rejects missing/extra/misshapen keys."""
    want = flatten_params(template)
    missing = sorted(set(want) - set(flat))
    extra = sorted(set(flat) - set(want))
    bad = sorted(
        f"{k}: expected {tuple(want[k].shape)}, got {tuple(flat[k].shape)}"
        for k in set(want) & set(flat)
        if tuple(want[k].shape) != tuple(flat[k].shape)
    )
    if missing or extra or bad:
        msg = []
        if missing:
            msg.append(f"missing keys: {missing}")
        if extra:
            msg.append(f"unexpected keys: {extra}")
        if bad:
            msg.append(f"misshapen keys: {bad}")
        raise ValueError("parameter tree mismatch; " + "; ".join(msg))
    leaves_paths = jax.tree_util.tree_flatten_with_path(template)
    keys = [path_to_key(path) for path, _ in leaves_paths[0]]
    return jax.tree_util.tree_unflatten(leaves_paths[1], [jnp.asarray(flat[k]) for k in keys])
