"""Data parallelism and multi-host training through ``jax.sharding`` (STYLE.md habit 10).

One ``Mesh`` over every device (of every process) with a single axis ``"data"``. Parameters and the
optimizer state are replicated (or placed by logical axis names through ``RULES``); the batch axis of
every training batch is sharded over ``"data"``, so XLA's SPMD partitioner splits the forward and backward
pass over devices and all-reduces the gradients. The math is that of single-device training: the batch of
step s is still drawn by global index from the whole dataset (``train.gather_batch``), only where it is
computed changes. Normalisation is GroupNorm, so no statistic depends on the per-device batch.

The dataset is either replicated on every device (``shard_samples=False``, the default where it fits:
62k x 64 x 64 x 3 bytes is 0.8 GB) or sharded by sample over ``"data"`` (``shard_samples=True``), in which
case each process loads only its slice of samples (``host_sample_range``) and the global array is
assembled with ``jax.make_array_from_process_local_data``; the gather of a batch from a sample-sharded
array is partitioned by XLA (masked local gather + all-reduce of the batch, not of the dataset).

Multi-host: ``initialize_from_env()`` calls ``jax.distributed.initialize`` when the usual variables are set
(``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``, optional ``JAX_LOCAL_DEVICE_IDS``)
or a cluster is detected (SLURM with more than one task, Open MPI, or ``JAX_DISTRIBUTED=auto``); otherwise
it does nothing. Only process 0 writes checkpoints and metrics (``is_main_process``).
"""

from __future__ import annotations

import os
import re
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"

# Logical axis name -> mesh axis (None = replicated). Parameters are replicated by default; a rule maps a
# parameter path (regex over the dotted checkpoint key) to logical names of its dimensions.
RULES: dict[str, str | None] = {"batch": DATA_AXIS, "samples": DATA_AXIS, "runs": DATA_AXIS, "embed": None,
                                "mlp": None, "heads": None, "channels": None}
PARAM_RULES: tuple[tuple[str, tuple[str | None, ...]], ...] = ()  # e.g. ((r"transformer\..*mlp\.l0\.w$", (None, "mlp")),)

_initialized = False


# ------------------------------------------------------------------------------------------ multi-host
def cluster_env() -> dict:
    """The multi-host settings found in the environment (empty when single-process)."""
    env = os.environ
    if "JAX_COORDINATOR_ADDRESS" in env:
        out = {"coordinator_address": env["JAX_COORDINATOR_ADDRESS"]}
        if "JAX_NUM_PROCESSES" in env:
            out["num_processes"] = int(env["JAX_NUM_PROCESSES"])
        if "JAX_PROCESS_ID" in env:
            out["process_id"] = int(env["JAX_PROCESS_ID"])
        if "JAX_LOCAL_DEVICE_IDS" in env:
            out["local_device_ids"] = [int(x) for x in env["JAX_LOCAL_DEVICE_IDS"].split(",") if x]
        return out
    if env.get("JAX_DISTRIBUTED", "").lower() == "auto":
        return {"auto": True}
    if int(env.get("SLURM_NTASKS", "1") or 1) > 1 or int(env.get("OMPI_COMM_WORLD_SIZE", "1") or 1) > 1:
        return {"auto": True}  # jax.distributed.initialize() detects SLURM / Open MPI itself
    return {}


def initialize_from_env() -> bool:
    """``jax.distributed.initialize`` from the environment when a multi-host setup is present.

    Must run before any other JAX call touches devices. Returns True when initialised (now or before).
    """
    global _initialized
    if _initialized:
        return True
    settings = cluster_env()
    if not settings:
        return False
    if settings.pop("auto", False):
        jax.distributed.initialize()
    else:
        jax.distributed.initialize(**settings)
    _initialized = True
    return True


def is_main_process() -> bool:
    return jax.process_index() == 0


# ------------------------------------------------------------------------------------------------ mesh
def make_mesh(devices=None, axis: str = DATA_AXIS) -> Mesh:
    """A 1-D mesh over ``devices`` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (axis,))


def mesh_size(mesh: Mesh, axis: str = DATA_AXIS) -> int:
    return int(mesh.shape[axis])


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def logical_spec(names: tuple[str | None, ...], rules: dict | None = None) -> P:
    """PartitionSpec from logical axis names through ``rules`` (default ``RULES``)."""
    rules = RULES if rules is None else rules
    return P(*(rules.get(n) if n is not None else None for n in names))


def leading_sharding(mesh: Mesh, ndim: int, logical: str = "batch") -> NamedSharding:
    """Shard axis 0 (batch, samples or sweep runs) over the mesh, replicate the rest."""
    return NamedSharding(mesh, logical_spec((logical,) + (None,) * (ndim - 1)))


def batch_sharding(mesh: Mesh):
    """``sharding(ndim) -> NamedSharding`` for batch-leading arrays (passed to ``train.make_train``)."""
    return lambda ndim: leading_sharding(mesh, ndim, "batch")


def param_shardings(params, mesh: Mesh, param_rules=None, rules: dict | None = None):
    """A NamedSharding per leaf: replicated unless a rule of ``param_rules`` names the leaf's axes."""
    from ctjax.nn import path_to_key

    param_rules = PARAM_RULES if param_rules is None else param_rules

    def one(path, leaf):
        key = path_to_key(path)
        for pattern, names in param_rules:
            if re.search(pattern, key) and len(names) == np.ndim(leaf):
                return NamedSharding(mesh, logical_spec(names, rules))
        return replicated(mesh)

    return jax.tree_util.tree_map_with_path(one, params)


def put_replicated(tree, mesh: Mesh):
    return jax.device_put(tree, replicated(mesh))


def put_state(state, mesh: Mesh, param_rules=None):
    """Place a ``train.TrainState``: params (and Adam moments, which share their shapes) by the param
    rules, everything else replicated."""
    from ctjax.train import TrainState

    ps = param_shardings(state.params, mesh, param_rules)
    opt = state.opt_state
    opt_sh = type(opt)(replicated(mesh), ps, ps)
    shardings = TrainState(ps, opt_sh, replicated(mesh), replicated(mesh))
    return jax.device_put(state, shardings), shardings


# ------------------------------------------------------------------------------------------------ data
def host_sample_range(num_samples: int, process_index: int | None = None, process_count: int | None = None,
                      multiple: int = 1) -> tuple[int, int]:
    """The contiguous slice [lo, hi) of ``num_samples`` (padded up to a multiple of ``multiple``) that
    process ``process_index`` of ``process_count`` loads. Slices are equal-sized; the padded tail lies in
    the last processes (callers pad with zeros; padded samples are never drawn, see ``put_data``)."""
    pi = jax.process_index() if process_index is None else process_index
    pc = jax.process_count() if process_count is None else process_count
    m = multiple * pc
    padded = -(-num_samples // m) * m
    per = padded // pc
    return pi * per, (pi + 1) * per


def _pad_rows(x: np.ndarray, rows: int) -> np.ndarray:
    if x.shape[0] == rows:
        return x
    pad = np.zeros((rows - x.shape[0], *x.shape[1:]), x.dtype)
    return np.concatenate([x, pad], axis=0)


def put_data(data, mesh: Mesh, *, shard_samples: bool = False):
    """Place ``train.TrainData`` on the mesh: replicated, or sharded by sample over ``"data"`` (the sample
    axis padded with zero samples to a multiple of the mesh size; ``pairs`` never names a padded sample,
    so training is unchanged). Single-process only; multi-host callers use ``make_global_data``."""
    from ctjax.train import TrainData

    if not shard_samples:
        return jax.device_put(data, replicated(mesh))
    n = mesh_size(mesh)
    m = int(data.rgb.shape[0])
    rows = -(-m // n) * n
    arrays = [_pad_rows(np.asarray(a), rows) for a in (data.rgb, data.t_init, data.ref_traces, data.cost_maps)]
    placed = [jax.device_put(a, leading_sharding(mesh, a.ndim, "samples")) for a in arrays]
    return TrainData(*placed, jax.device_put(data.pairs, replicated(mesh)))


def make_global_data(local: dict, pairs: np.ndarray, mesh: Mesh, num_samples: int):
    """Assemble sample-sharded global ``TrainData`` from this process's slice.

    ``local`` holds this process's rows (``host_sample_range(num_samples, multiple=local devices)``) of
    ``rgb, t_init, ref_traces, cost_maps``; ``pairs`` (global sample indices, small) is the same on every
    process.
    """
    from ctjax.train import TrainData

    n_local = len(mesh.local_devices)
    lo, hi = host_sample_range(num_samples, multiple=n_local)
    out = []
    for name in ("rgb", "t_init", "ref_traces", "cost_maps"):
        a = _pad_rows(np.asarray(local[name]), hi - lo)
        sh = leading_sharding(mesh, a.ndim, "samples")
        out.append(jax.make_array_from_process_local_data(sh, a))
    return TrainData(*out, jax.device_put(jnp.asarray(pairs, jnp.int32), replicated(mesh)))
