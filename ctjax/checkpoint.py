"""Checkpoints: safetensors + JSON, written atomically, the last k kept. Never pickle.

A checkpoint of step s is ``DIR/step_{s:08d}.safetensors`` (every array under its flattened pytree path,
C-contiguous) and ``DIR/step_{s:08d}.json`` (step, metadata, resolved config, and the tree structure
names). The JSON is written last, so a checkpoint exists only when its JSON exists; both files are
written to a temporary name and renamed into place. ``restore`` rebuilds the pytree against a template
(an ``eval_shape`` of the state) and rejects missing, extra or misshapen keys by name.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import load_file, save_file

from ctjax.nn import flatten_params, path_to_key

_STEP_RE = re.compile(r"step_(\d{8})\.json$")


def _to_numpy_tree(tree):
    def conv(x):
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.ascontiguousarray(np.asarray(x))

    return jax.tree_util.tree_map(conv, tree)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file, fsync and rename (never a partial file)."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save(directory: str | Path, step: int, tree, *, metadata: dict | None = None, keep: int = 3) -> Path:
    """Save ``tree`` (a pytree of arrays; PRNG keys are stored as their key data) as step ``step``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    flat = flatten_params(_to_numpy_tree(tree))
    st_path = directory / f"step_{step:08d}.safetensors"
    tmp = st_path.with_name(st_path.name + ".tmp")
    save_file({k: np.ascontiguousarray(v) for k, v in flat.items()}, str(tmp))
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, st_path)
    meta = {"step": int(step), "keys": sorted(flat), "metadata": metadata or {}}
    atomic_write_bytes(directory / f"step_{step:08d}.json", json.dumps(meta, indent=1).encode())
    for old in list_steps(directory)[:-keep] if keep > 0 else []:
        for suffix in (".json", ".safetensors"):
            (directory / f"step_{old:08d}{suffix}").unlink(missing_ok=True)
    return st_path


def list_steps(directory: str | Path) -> list[int]:
    directory = Path(directory)
    if not directory.is_dir():
        return []
    steps = []
    for p in directory.iterdir():
        m = _STEP_RE.match(p.name)
        if m and (directory / f"step_{m.group(1)}.safetensors").exists():
            steps.append(int(m.group(1)))
    return sorted(steps)


def latest_step(directory: str | Path) -> int | None:
    steps = list_steps(directory)
    return steps[-1] if steps else None


def load_flat(directory: str | Path, step: int) -> tuple[dict[str, np.ndarray], dict]:
    directory = Path(directory)
    meta = json.loads((directory / f"step_{step:08d}.json").read_text())
    return load_file(str(directory / f"step_{step:08d}.safetensors")), meta


def restore(directory: str | Path, template, step: int | None = None):
    """Restore the checkpoint ``step`` (default: latest) into a pytree shaped like ``template``.

    Leaves of ``template`` that are typed PRNG keys are rebuilt with ``jax.random.wrap_key_data``.
    Returns (tree, metadata).
    """
    step = latest_step(directory) if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {directory}")
    flat, meta = load_flat(directory, step)
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    want = {}
    for path, leaf in leaves:
        want[path_to_key(path)] = leaf
    missing = sorted(set(want) - set(flat))
    extra = sorted(set(flat) - set(want))
    if missing or extra:
        raise ValueError(f"checkpoint {directory}/step_{step:08d}: missing keys {missing}, unexpected keys {extra}")
    out = []
    for key, leaf in want.items():
        arr = flat[key]
        if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            out.append(jax.random.wrap_key_data(jnp.asarray(arr)))
            continue
        if np.shape(leaf) == () and arr.shape == (1,):  # safetensors stores 0-d arrays as [1]
            arr = arr.reshape(())
        if tuple(arr.shape) != tuple(np.shape(leaf)):
            raise ValueError(f"checkpoint key {key}: expected shape {tuple(np.shape(leaf))}, got {tuple(arr.shape)}")
        out.append(jnp.asarray(arr, dtype=leaf.dtype))
    return jax.tree_util.tree_unflatten(treedef, out), meta
