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

What every process holds (docs/scaling.md; ``tests/test_multiprocess.py`` runs it with 2 processes):
the training state is process 0's, broadcast bit for bit (``put_state``), so a resumed run needs the run
directory only on process 0's host; the stage-2 data rows of a process are read from the dataset by
``load_stage2_sharded`` (its ``host_sample_range`` of each split); arrays that leave the devices for the
host (metrics, checkpoints) go through ``to_host``.
"""

from __future__ import annotations

import json
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
from jax._src import distributed as jdist  # the coordination service's barrier (no public API yet)
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from ctjax.pytree import path_to_key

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
        if "JAX_HEARTBEAT_TIMEOUT_SECONDS" in env:  # how soon the others stop after one process dies
            out["heartbeat_timeout_seconds"] = int(env["JAX_HEARTBEAT_TIMEOUT_SECONDS"])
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


_barriers = 0


def barrier(name: str, timeout_s: float = 1800.0) -> None:
    """Wait until every process got here (through the coordination service, not a device collective,
    so a process that is minutes late is waited for). A no-op in one process."""
    global _barriers
    if not multi_process():
        return
    _barriers += 1
    jdist.global_state.client.wait_at_barrier(f"ctjax-{name}-{_barriers}", int(timeout_s * 1000))


def is_main_process() -> bool:
    return jax.process_index() == 0


def multi_process() -> bool:
    return jax.process_count() > 1


def training_mesh() -> Mesh | None:
    """The mesh ``ctjax train`` trains on: every device of every process, or None for one device."""
    return make_mesh() if jax.device_count() > 1 else None


# ------------------------------------------------------------------------------- host <-> global arrays
def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def to_host(tree):
    """Numpy copies of a pytree's leaves on every process (typed keys as their key data): a global array
    that spans other processes is all-gathered (a collective: every process must call this)."""
    def one(x):
        if _is_key(x):
            x = jax.random.key_data(x)
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if x.is_fully_replicated:
                return np.asarray(x.addressable_data(0))
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree_util.tree_map(one, tree)


def _bits(x: np.ndarray) -> np.ndarray:
    """The raw bytes of an array as a flat uint32 (or uint8) vector: a broadcast by psum must not touch
    -0.0 or NaN, and 64-bit values would be truncated to 32 bits without jax_enable_x64."""
    raw = np.ascontiguousarray(x).reshape(-1).view(np.uint8)
    return raw.view(np.uint32) if raw.size % 4 == 0 else raw


def broadcast_from_main(tree):
    """Process 0's values of a host pytree on every process, bit for bit (typed keys included).

    Every process must call it with leaves of the same shapes and dtypes."""
    if not multi_process():
        return tree
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    impls = [jax.random.key_impl(x) if _is_key(x) else None for x in leaves]
    host = [to_host(x) for x in leaves]
    sent = _broadcast_bits([_bits(h) for h in host])
    out = []
    for h, b, impl in zip(host, sent, impls):
        v = np.ascontiguousarray(np.asarray(b)).view(np.uint8).view(h.dtype).reshape(h.shape)
        out.append(jax.random.wrap_key_data(v, impl=impl) if impl is not None else v)
    return jax.tree_util.tree_unflatten(treedef, out)


def _broadcast_bits(arrays: list[np.ndarray]) -> list[np.ndarray]:
    """``multihost_utils.broadcast_one_to_all`` of unsigned-integer arrays (a sum with zeros, exact), but
    compiled before a coordination-service barrier and run right after it: gloo gives up when a peer
    reaches a new communicator more than 30 s late ("Gloo context initialization failed ... 30 s"), and
    processes drift apart most before their first collective (loading, compiling on a busy host)."""
    devices = np.asarray(jax.devices()).reshape(jax.process_count(), jax.local_device_count())
    mesh = Mesh(devices, ("processes", "local_devices"))
    src = is_main_process()
    glob = [multihost_utils.host_local_array_to_global_array(np.expand_dims(a if src else np.zeros_like(a), 0),
                                                             mesh, P("processes")) for a in arrays]
    fn = jax.jit(lambda xs: [jnp.sum(x, axis=0, dtype=x.dtype) for x in xs], out_shardings=NamedSharding(mesh, P()))
    compiled = fn.lower(glob).compile()
    barrier("broadcast")
    return [np.asarray(o.addressable_data(0)) for o in compiled(glob)]


def broadcast_json(obj):
    """Process 0's JSON-serialisable value on every process (e.g. a resumed run's metric history)."""
    if not multi_process():
        return obj
    raw = np.frombuffer(json.dumps(obj).encode(), np.uint8) if is_main_process() else np.zeros(0, np.uint8)
    n = int(broadcast_from_main(np.asarray([raw.size], np.int64))[0])
    buf = np.zeros(n, np.uint8)
    buf[:raw.size] = raw[:n]
    return json.loads(bytes(broadcast_from_main(buf)).decode())


def put_global(tree, shardings):
    """Place a pytree whose values are the same on every process on (multi-process) shardings: leaves
    that are already global arrays stay, typed keys travel as key data."""
    def one(x, sh):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return x
        if _is_key(x):
            impl = jax.random.key_impl(x)
            return jax.random.wrap_key_data(jax.device_put(np.asarray(jax.random.key_data(x)), sh), impl=impl)
        return jax.device_put(np.asarray(x), sh)

    if isinstance(shardings, jax.sharding.Sharding):
        return jax.tree_util.tree_map(lambda x: one(x, shardings), tree)
    return jax.tree_util.tree_map(one, tree, shardings)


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
    param_rules = PARAM_RULES if param_rules is None else param_rules

    def one(path, leaf):
        key = path_to_key(path)
        for pattern, names in param_rules:
            if re.search(pattern, key) and len(names) == np.ndim(leaf):
                return NamedSharding(mesh, logical_spec(names, rules))
        return replicated(mesh)

    return jax.tree_util.tree_map_with_path(one, params)


def put_replicated(tree, mesh: Mesh):
    """Replicate ``tree`` over the mesh; under several processes, process 0's values (bit for bit)."""
    if multi_process():
        return put_global(broadcast_from_main(tree), replicated(mesh))
    return jax.device_put(tree, replicated(mesh))


def put_state(state, mesh: Mesh, param_rules=None):
    """Place a ``stage2.TrainState`` (params, opt_state, key, step): params (and Adam moments, which share
    their shapes) by the param rules, everything else replicated."""
    ps = param_shardings(state.params, mesh, param_rules)
    opt = state.opt_state
    opt_sh = type(opt)(replicated(mesh), ps, ps)
    shardings = type(state)(ps, opt_sh, replicated(mesh), replicated(mesh))
    if multi_process():  # process 0's state (its checkpoint on a resume) on every process
        return put_global(broadcast_from_main(state), shardings), shardings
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
    so training is unchanged). Data that is already global (``global_sample_arrays``, ``stages.load_stage2_sharded``)
    is returned as it is. Under several processes host data is replicated (every process must pass the
    same data); sample-sharded multi-process data comes from ``global_sample_arrays``."""
    if all(isinstance(a, jax.Array) and not a.is_fully_addressable for a in data):
        return data
    if multi_process():
        if shard_samples:
            raise ValueError("put_data: under several processes, sample-sharded data must be assembled from each "
                             "process's rows with global_sample_arrays / stages.load_stage2_sharded")
        return put_global(data, replicated(mesh))
    if not shard_samples:
        return jax.device_put(data, replicated(mesh))
    n = mesh_size(mesh)
    m = int(data.rgb.shape[0])
    rows = -(-m // n) * n
    arrays = [_pad_rows(np.asarray(a), rows) for a in (data.rgb, data.t_init, data.ref_traces, data.cost_maps)]
    placed = [jax.device_put(a, leading_sharding(mesh, a.ndim, "samples")) for a in arrays]
    return type(data)(*placed, jax.device_put(data.pairs, replicated(mesh)))


def global_sample_arrays(local: dict, pairs: np.ndarray, mesh: Mesh, num_samples: int) -> tuple:
    """Sample-sharded global ``(rgb, t_init, ref_traces, cost_maps, pairs)`` (the fields of
    ``stage2.TrainData``) from this process's slice.

    ``local`` holds this process's rows (``host_sample_range(num_samples, multiple=local devices)``) of
    ``rgb, t_init, ref_traces, cost_maps``; ``pairs`` (global sample indices, small) is the same on every
    process.
    """
    n_local = len(mesh.local_devices)
    lo, hi = host_sample_range(num_samples, multiple=n_local)
    out = []
    for name in ("rgb", "t_init", "ref_traces", "cost_maps"):
        a = _pad_rows(np.asarray(local[name]), hi - lo)
        sh = leading_sharding(mesh, a.ndim, "samples")
        out.append(jax.make_array_from_process_local_data(sh, a))
    return (*out, put_global(np.asarray(pairs, np.int32), replicated(mesh)))
