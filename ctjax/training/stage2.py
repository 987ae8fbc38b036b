"""CE-Adapter training (stage 2): ``make_train(cfg)`` -> pure, jittable, vmappable training functions.

Static structure comes from the config; everything a sweep varies (learning rate, loss weights,
delta_max, seed) is a traced argument (``HParams`` and the key), so a sweep is ``jit(vmap(train))``
(STYLE.md habits 4 and 7). The loop is ``lax.scan`` over steps with the dataset resident on the device
and sampled by index inside the scan; host work (logging, checkpoints, NaN checks) happens between
scanned chunks (``fit``).

Batch sampling is a pure function of (stream key, step): step s draws ``randint(loop.draw_key(key, s))``
over the valid (sample, embodiment) pairs, so an interrupted and resumed run sees exactly the data of an
uninterrupted one, and a run inside a sweep sees the same data as the same run alone.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ctjax import checkpoint
from ctjax.config import ExperimentConfig, to_toml
from ctjax.models import adapter, nn, pretrained
from ctjax.rundir import RunDir
from ctjax.training import distributed, loop
from ctjax.training import losses as L
from ctjax.training.losses import LossWeights, ce_adapter_loss
from ctjax.training.optim import adam, make_schedule


class HParams(NamedTuple):
    """Traced hyperparameters (scalars; a sweep stacks them on a leading axis)."""

    lr: jax.Array
    w_trace: jax.Array
    w_trav: jax.Array
    w_cost: jax.Array
    w_smooth: jax.Array
    delta_max: jax.Array


def hparams_from_config(cfg: ExperimentConfig) -> HParams:
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return HParams(f(cfg.optim.lr), f(cfg.loss.trace), f(cfg.loss.trav), f(cfg.loss.cost), f(cfg.loss.smooth),
                   f(cfg.adapter.delta_max))


class TrainData(NamedTuple):
    """Device-resident stage-2 data. ``pairs`` lists the valid (sample index, embodiment) pairs."""

    rgb: jax.Array  # uint8 [M, S, S, 3]
    t_init: jax.Array  # float32 [M, N, 2]
    ref_traces: jax.Array  # float32 [M, E, N, 2]
    cost_maps: jax.Array  # float16/float32 [M, E, S, S]
    pairs: jax.Array  # int32 [P, 2]


#: the state of a run (params, Adam state, the stream key of ``loop.new_state``, step): ``loop.TrainState``
TrainState = loop.TrainState


def make_train_data(rgb, t_init, ref_traces, cost_maps, valid) -> TrainData:
    """Build ``TrainData`` from host arrays; ``valid[M, E]`` marks labeled (sample, embodiment) pairs."""
    valid = np.asarray(valid, bool)
    pairs = np.argwhere(valid).astype(np.int32)
    if len(pairs) == 0:
        raise ValueError("training data: no labeled (sample, embodiment) pair (label_status all failed)")
    t = np.asarray(t_init, np.float32)
    r = np.asarray(ref_traces, np.float32)
    for name, arr in (("t_init", t), ("ref_traces", r[valid])):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"training data: {name} contains NaN or Inf")
        if np.any(np.abs(arr) > 1):
            raise ValueError(f"training data: {name} has values outside [-1, 1]")
    return TrainData(jnp.asarray(rgb, jnp.uint8), jnp.asarray(t), jnp.asarray(r), jnp.asarray(cost_maps),
                     jnp.asarray(pairs))


def _optimizer(cfg: ExperimentConfig):
    o = cfg.optim
    return adam(o.b1, o.b2, o.eps, clip_norm=o.clip_norm or None, weight_decay=o.weight_decay)


_jit_init = jax.jit(adapter.init, static_argnums=1)  # one compiled program instead of ~100 eager ops


def init_state(cfg: ExperimentConfig, key) -> TrainState:
    """Initial state from a typed key (``jax.random.key(seed)``)."""
    params = _jit_init(jax.random.split(key)[0], adapter.arch(cfg.adapter, cfg.data))
    if cfg.adapter.pretrained:  # a user's torchvision ResNet for the visual branch (paper: pretrained ResNet)
        params = pretrained.load_into(params, cfg.adapter)
    return loop.new_state(params, _optimizer(cfg).init(params), key)


def gather_batch(cfg: ExperimentConfig, data: TrainData, key, step):
    """The batch of step ``step``: (images [B,S,S,3] f32, t_init, embodiment ids, ref traces, cost maps)."""
    b = cfg.train.batch_size
    idx = jax.random.randint(loop.draw_key(key, step), (b,), 0, data.pairs.shape[0])
    sample, emb = data.pairs[idx, 0], data.pairs[idx, 1]
    images = data.rgb[sample].astype(jnp.float32) / 255.0
    return images, data.t_init[sample], emb, data.ref_traces[sample, emb], data.cost_maps[sample, emb].astype(jnp.float32)


def loss_fn(cfg: ExperimentConfig, params, hp: HParams, images, t_init, emb, ref, cost):
    """L_CE of a batch. Under ``train.compute_dtype = "bfloat16"`` the model runs on a bfloat16 copy of the
    float32 parameters (gradients flow back to the float32 masters through the cast)."""
    if cfg.train.compute_dtype == "bfloat16":
        params = nn.cast_floating(params, jnp.bfloat16)
    arch = adapter.arch(cfg.adapter, cfg.data)
    fn = lambda im, t, e: adapter.apply_one(params, arch, im, t, e, hp.delta_max)  # noqa: E731
    out = jax.vmap(fn)(images, t_init, emb)
    alpha_mean = jnp.mean(adapter.all_sensitivities(params, arch)) if cfg.loss.sensitivity == "normalized" else None
    weights = LossWeights(hp.w_trace, hp.w_trav, hp.w_cost, hp.w_smooth)
    return ce_adapter_loss(out, ref, cost, weights, form=cfg.loss.sensitivity, alpha_mean=alpha_mean)


def make_train(cfg: ExperimentConfig, batch_sharding=None):
    """Returns ``(train_step, train_chunk)``.

    ``train_step(state, hp, data) -> (state, metrics)`` is one Adam step on the batch of ``state.step``.
    ``train_chunk(state, hp, data, num_steps)`` scans ``num_steps`` (static) steps and returns per-step
    metrics stacked on a leading axis. Both are pure and can be jitted and vmapped (over ``state`` and
    ``hp``; ``data`` is shared).

    ``batch_sharding`` (``ndim -> Sharding``, e.g. ``distributed.batch_sharding(mesh)``) constrains every
    batch array to be sharded along its batch axis: data parallelism with the same math.
    """
    opt = _optimizer(cfg)
    schedule = make_schedule(cfg.optim.schedule, 1.0, cfg.train.steps, cfg.optim.warmup_steps)

    def train_step(state: TrainState, hp: HParams, data: TrainData):
        batch = gather_batch(cfg, data, state.key, state.step)
        if batch_sharding is not None:
            batch = tuple(jax.lax.with_sharding_constraint(x, batch_sharding(x.ndim)) for x in batch)
        images, t_init, emb, ref, cost = batch
        (loss, terms), grads = jax.value_and_grad(
            lambda p: loss_fn(cfg, p, hp, images, t_init, emb, ref, cost), has_aux=True
        )(state.params)
        lr = hp.lr * schedule(state.step)
        params, opt_state = opt.update(grads, state.opt_state, state.params, lr)
        metrics = {"loss": loss, **terms}
        return TrainState(params, opt_state, state.key, state.step + 1), metrics

    def train_chunk(state: TrainState, hp: HParams, data: TrainData, num_steps: int, unroll: int | bool = 1):
        return jax.lax.scan(lambda s, _: train_step(s, hp, data), state, None, length=num_steps, unroll=unroll)

    return train_step, train_chunk


def make_eval(cfg: ExperimentConfig, batch_size: int = 256):
    """``evaluate(params, hp, data) -> dict of mean loss terms`` over every valid pair of ``data``."""

    @jax.jit
    def _eval_batch(params, hp, data, pair_idx, weight):
        sample, emb = data.pairs[pair_idx, 0], data.pairs[pair_idx, 1]
        images = data.rgb[sample].astype(jnp.float32) / 255.0
        arch = adapter.arch(cfg.adapter, cfg.data)
        fn = lambda im, t, e: adapter.apply_one(params, arch, im, t, e, hp.delta_max)  # noqa: E731
        out = jax.vmap(fn)(images, data.t_init[sample], emb)
        ref = data.ref_traces[sample, emb]
        cost = data.cost_maps[sample, emb].astype(jnp.float32)
        terms = {
            "trace": L.trace_loss(out["trace"], ref),
            "trav": L.trav_loss(out["cost_map"], cost),
            "cost": jax.vmap(L.cost_term)(cost, out["trace"]),
            "smooth": L.smooth_loss(out["trace"]),
            "init_trace": L.trace_loss(data.t_init[sample], ref),
        }
        return {k: jnp.sum(v * weight) for k, v in terms.items()}

    def evaluate(params, hp, data: TrainData):
        p = int(data.pairs.shape[0])
        totals: dict[str, float] = {}
        for start in range(0, p, batch_size):
            idx = np.arange(start, start + batch_size) % p
            weight = (np.arange(start, start + batch_size) < p).astype(np.float32)
            part = _eval_batch(params, hp, data, jnp.asarray(idx), jnp.asarray(weight))
            for k, v in part.items():
                totals[k] = totals.get(k, 0.0) + float(v)
        return {k: v / p for k, v in totals.items()}

    return evaluate


# ------------------------------------------------------------------------------------------ host loop
def checkpoint_metadata(cfg: ExperimentConfig, **extra) -> dict:
    """What every checkpoint records besides the arrays: the resolved config (TOML) and the run name."""
    return {"config": to_toml(cfg), "name": cfg.name, **extra}


def best_params(cfg: ExperimentConfig, run_dir: str | Path, template=None):
    """``(params, step)`` of the best evaluation of an early-stopped run (``RUN/best/``, written by
    ``fit`` whenever ``val_<train.early_stop_metric>`` improves), or None where the run has none."""
    best_dir = Path(run_dir) / "best"
    step = checkpoint.latest_step(best_dir)
    if step is None:
        return None
    template = init_state(cfg, jax.random.key(cfg.train.seed)).params if template is None else template
    params, _ = checkpoint.restore(best_dir, template, step)
    return params, int(step)


def model_params(cfg: ExperimentConfig, run_dir: str | Path, state: TrainState):
    """``(params, best_step)``: what a finished run's model is made of. With early stopping and
    ``train.early_stop_restore_best`` the params of the best evaluation (``RUN/best/``), otherwise the
    last step's (``best_step`` None)."""
    if cfg.train.early_stop_patience > 0 and cfg.train.early_stop_restore_best:
        best = best_params(cfg, run_dir, state.params)
        if best is not None:
            return best
    return state.params, None


def fit(cfg: ExperimentConfig, data: TrainData, run_dir: str | Path, *, val_data: TrainData | None = None,
        hp: HParams | None = None, resume: bool = True, progress: bool = True, stop_after: int | None = None,
        mesh=None, shard_samples: bool = False, rerun: bool | str | Path = False):
    """Train CE-Adapter for ``cfg.train.steps`` steps on ``ctjax.training.loop.fit_loop`` (metrics,
    validation, early stopping, checkpoints, resume, NaN/Inf checks; see there). Returns the final
    ``TrainState``.

    ``run_dir`` gets ``config.toml``, ``metrics.jsonl`` and ``ckpt/``. With ``resume`` the latest
    checkpoint is restored and training continues from its step (bitwise the same trajectory on the
    CPU). ``stop_after`` ends the loop early after that many steps (for tests and time-boxed runs).
    A checkpoint holds the whole ``TrainState`` (params, Adam state, base RNG key, step) and, in its JSON,
    the resolved config.

    With ``train.early_stop_patience > 0`` (and ``val_data``) the run ends, with a checkpoint, once
    ``val_<train.early_stop_metric>`` has not improved by the relative ``train.early_stop_min_delta`` for
    that many evaluations in a row; each improvement saves the params to ``RUN/best/`` (``best_params``
    reads them back).

    ``mesh`` (a ``jax.sharding.Mesh`` with a ``"data"`` axis, see ``ctjax.training.distributed``) trains data
    parallel: state replicated, each batch sharded along its batch axis, the dataset replicated or, with
    ``shard_samples``, sharded by sample. ``rerun`` (True or a path) also writes the scalar metrics to a
    rerun recording, by default ``RUN/run.rrd``. Under multi-host only process 0 writes files.
    """
    run_dir = Path(run_dir)
    if jax.process_index() == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        RunDir.of(run_dir).write_config(cfg)
    hp = hparams_from_config(cfg) if hp is None else hp
    state = init_state(cfg, jax.random.key(cfg.train.seed))
    from_ckpt = lambda tree: tree  # noqa: E731 - a checkpoint holds the whole TrainState
    broadcast = None
    batch_sharding, out_shardings = None, None
    if mesh is not None:
        state, state_sh = distributed.put_state(state, mesh)
        hp = distributed.put_replicated(hp, mesh)
        data = distributed.put_data(data, mesh, shard_samples=shard_samples)
        if val_data is not None:
            val_data = distributed.put_data(val_data, mesh)
        batch_sharding = distributed.batch_sharding(mesh)
        out_shardings = (state_sh, distributed.replicated(mesh))
        from_ckpt = lambda tree: distributed.put_state(tree, mesh)[0]  # noqa: E731
        if jax.process_count() > 1:  # process 0's history everywhere: early stops agree
            broadcast = distributed.broadcast_json
    train_step, train_chunk = make_train(cfg, batch_sharding=batch_sharding)
    chunk = jax.jit(train_chunk, static_argnums=(3, 4), donate_argnums=0,
                    **({} if out_shardings is None else {"out_shardings": out_shardings}))
    step_jit = jax.jit(train_step, donate_argnums=0)
    runner = loop.make_runner(cfg.train.loop, lambda s, n: chunk(s, hp, data, n, 1),
                              lambda s, _: step_jit(s, hp, data))
    one_step = loop.use_python_loop(cfg.train.loop)  # the python runner: one step per chunk of the loop

    def run(state, step, n):
        return runner(state, n)

    evaluate = make_eval(cfg) if val_data is not None else None
    t = cfg.train
    stage = loop.Stage(
        name=cfg.name, total=t.steps, run=run, ckpt_every=t.ckpt_every, keep_checkpoints=t.keep_checkpoints,
        chunk_steps=1 if one_step else t.chunk_steps, log_every=t.log_every,
        ckpt_tree=lambda s: s, from_ckpt=from_ckpt, ckpt_metadata=checkpoint_metadata(cfg),
        best_tree=lambda s: s.params, best_metadata=checkpoint_metadata(cfg), step_of=lambda s: int(s.step),
        evaluate=None if evaluate is None else (lambda s: evaluate(s.params, hp, val_data)),
        eval_every=t.eval_every, early_stop_patience=t.early_stop_patience, early_stop_min_delta=t.early_stop_min_delta,
        early_stop_metric=t.early_stop_metric, desc=f"train {cfg.name}")
    state, _ = loop.fit_loop(stage, state, run_dir, resume=resume, progress=progress, stop_after=stop_after,
                             rerun=rerun, broadcast=broadcast)
    return state
