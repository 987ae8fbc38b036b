"""Parameter pytrees by path: dotted keys for checkpoints and exports, and keys for initialisation.

A parameter's path (``"encoder.layers.0.attn.q.w"``) is its name everywhere: in safetensors files, in
exported models, and in the key it is initialised from (``key_for``), so adding a layer changes no other
parameter's name or initial value.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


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
