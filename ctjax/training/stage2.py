"""CE-Adapter training (stage 2): ``make_train(cfg)`` -> pure, jittable, vmappable training functions.

Static structure comes from the config; everything a sweep varies (learning rate, loss weights,
delta_max, seed) is a traced argument (``HParams`` and the key), so a sweep is ``jit(vmap(train))``
(STYLE.md habits 4 and 7). The loop is ``lax.scan`` over steps with the dataset resident on the device
and sampled by index inside the scan; host work (logging, checkpoints, NaN checks) happens between
scanned chunks (``fit``).

Batch sampling is a pure function of (base key, step): step s draws ``randint(fold_in(key, s))`` over
the valid (sample, embodiment) pairs, so an interrupted and resumed run sees exactly the data of an
uninterrupted one, and a run inside a sweep sees the same data as the same run alone.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ctjax.models import adapter, nn
from ctjax import checkpoint
from ctjax.config import ExperimentConfig, to_toml
from ctjax.training.losses import LossWeights, ce_adapter_loss
from ctjax.training.optim import AdamState, adam, make_schedule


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


class TrainState(NamedTuple):
    params: dict
    opt_state: AdamState
    key: jax.Array  # base key (typed); batches use fold_in(key, step)
    step: jax.Array  # int32 scalar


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
    k_init, k_data = jax.random.split(key)
    params = _jit_init(k_init, cfg)
    if cfg.adapter.pretrained:  # a user's torchvision ResNet for the visual branch (paper: pretrained ResNet)
        from ctjax.models import pretrained

        params = pretrained.load_into(params, cfg)
    return TrainState(params, _optimizer(cfg).init(params), k_data, jnp.zeros((), jnp.int32))


def gather_batch(cfg: ExperimentConfig, data: TrainData, key, step):
    """The batch of step ``step``: (images [B,S,S,3] f32, t_init, embodiment ids, ref traces, cost maps)."""
    b = cfg.train.batch_size
    idx = jax.random.randint(jax.random.fold_in(key, step), (b,), 0, data.pairs.shape[0])
    sample, emb = data.pairs[idx, 0], data.pairs[idx, 1]
    images = data.rgb[sample].astype(jnp.float32) / 255.0
    return images, data.t_init[sample], emb, data.ref_traces[sample, emb], data.cost_maps[sample, emb].astype(jnp.float32)


def loss_fn(cfg: ExperimentConfig, params, hp: HParams, images, t_init, emb, ref, cost):
    """L_CE of a batch. Under ``train.compute_dtype = "bfloat16"`` the model runs on a bfloat16 copy of the
    float32 parameters (gradients flow back to the float32 masters through the cast)."""
    if cfg.train.compute_dtype == "bfloat16":
        params = nn.cast_floating(params, jnp.bfloat16)
    fn = lambda im, t, e: adapter.apply_one(params, cfg, im, t, e, hp.delta_max)  # noqa: E731
    out = jax.vmap(fn)(images, t_init, emb)
    alpha_mean = jnp.mean(adapter.all_sensitivities(params, cfg)) if cfg.loss.sensitivity == "normalized" else None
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
        fn = lambda im, t, e: adapter.apply_one(params, cfg, im, t, e, hp.delta_max)  # noqa: E731
        out = jax.vmap(fn)(images, data.t_init[sample], emb)
        ref = data.ref_traces[sample, emb]
        cost = data.cost_maps[sample, emb].astype(jnp.float32)
        from ctjax.training import losses as L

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
class NonFiniteLoss(RuntimeError):
    pass


TERM_ORDER = ("trace", "trav", "cost", "cost_weighted", "smooth", "alpha")


def check_finite(metrics_host: dict, first_step: int) -> None:
    """Raise naming the first step with a NaN or Inf, and its first non-finite loss term in the order of
    L_CE (trace, trav, cost, smooth; the total last), listing the other non-finite ones."""
    names = [k for k in TERM_ORDER if k in metrics_host]
    names += sorted(k for k in metrics_host if k not in names and k != "loss") + (["loss"] if "loss" in metrics_host else [])
    for i in range(len(metrics_host[names[0]])):
        bad = [n for n in names if not math.isfinite(float(metrics_host[n][i]))]
        if bad:
            also = f" (also non-finite: {', '.join(bad[1:])})" if len(bad) > 1 else ""
            raise NonFiniteLoss(f"non-finite loss at step {first_step + i}: term '{bad[0]}' = "
                                f"{float(metrics_host[bad[0]][i])}{also}")


class RerunLog:
    """Scalar time series to a rerun recording (``RUN/run.rrd``); a no-op when ``path`` is None."""

    def __init__(self, path: str | Path | None, name: str):
        self.rec = None
        if path is None:
            return
        import rerun as rr

        self._rr = rr
        self.rec = rr.RecordingStream("ctjax", recording_id=name)
        self.rec.save(str(path))

    def log(self, step: int, values: dict, prefix: str = "train") -> None:
        if self.rec is None:
            return
        self.rec.set_time("step", sequence=int(step))
        for k, v in values.items():
            if k not in ("step", "time") and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v)):
                self.rec.log(f"{prefix}/{k}", self._rr.Scalars(float(v)))

    def close(self) -> None:
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()


def _record_step(line: str) -> float:
    try:
        return json.loads(line)["step"]
    except (ValueError, KeyError, TypeError):
        return math.inf


def truncate_metrics(metrics_path: Path, step: int) -> None:
    """Drop the records of ``metrics.jsonl`` after ``step`` (and a partly written last line): a run killed
    after its last checkpoint logged steps that the resumed run will redo."""
    keep = [ln for ln in metrics_path.read_text().splitlines() if _record_step(ln) <= step]
    metrics_path.write_text("".join(ln + "\n" for ln in keep))


class EarlyStopping:
    """Patience on a validation metric (lower is better), rebuilt from ``metrics.jsonl`` on resume."""

    def __init__(self, patience: int, min_delta: float, key: str):
        self.patience, self.min_delta, self.key = patience, min_delta, key
        self.best, self.best_step, self.bad = math.inf, None, 0

    def update(self, step: int, value: float) -> bool:
        """Record an evaluation; True once ``patience`` evaluations in a row did not improve."""
        if value < self.best * (1.0 - self.min_delta) or self.best_step is None:
            self.best, self.best_step, self.bad = value, step, 0
        else:
            self.bad += 1
        return self.stopped

    @property
    def stopped(self) -> bool:
        return self.patience > 0 and self.bad >= self.patience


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
    """Train CE-Adapter for ``cfg.train.steps`` steps in scanned chunks, with metrics, checkpoints,
    resume and NaN/Inf checks. Returns the final ``TrainState``.

    ``run_dir`` gets ``config.toml``, ``metrics.jsonl`` and ``ckpt/``. With ``resume`` the latest
    checkpoint is restored and training continues from its step (bitwise the same trajectory on the
    CPU). ``stop_after`` ends the loop early after that many steps (for tests and time-boxed runs).
    A checkpoint holds the whole ``TrainState`` (params, Adam state, base RNG key, step) and, in its JSON,
    the resolved config. A NaN or Inf in any loss term raises ``NonFiniteLoss`` naming the step and the
    term; the last good checkpoint stays in place (nothing is written after the bad chunk).

    With ``train.early_stop_patience > 0`` (and ``val_data``) the run ends, with a checkpoint, once
    ``val_<train.early_stop_metric>`` has not improved by the relative ``train.early_stop_min_delta`` for
    that many evaluations in a row; ``metrics.jsonl`` gets an ``early_stop`` record naming the best step. A
    resumed run rebuilds that state from ``metrics.jsonl``, so a converged run stays converged. Each
    improvement also saves the params to ``RUN/best/`` (``best_params`` reads them back).

    ``mesh`` (a ``jax.sharding.Mesh`` with a ``"data"`` axis, see ``ctjax.training.distributed``) trains data
    parallel: state replicated, each batch sharded along its batch axis, the dataset replicated or, with
    ``shard_samples``, sharded by sample. ``rerun`` (True or a path) also writes the scalar metrics to a
    rerun recording, by default ``RUN/run.rrd``. Under multi-host only process 0 writes files.
    """
    from tqdm import tqdm

    run_dir = Path(run_dir)
    ckpt_dir = run_dir / "ckpt"
    main = jax.process_index() == 0
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.toml").write_text(to_toml(cfg))
    hp = hparams_from_config(cfg) if hp is None else hp
    state = init_state(cfg, jax.random.key(cfg.train.seed))
    if resume and checkpoint.latest_step(ckpt_dir) is not None:
        state, _ = checkpoint.restore(ckpt_dir, state)
    elif main and (run_dir / "best").exists():  # a fresh start: a former run's best params are stale
        shutil.rmtree(run_dir / "best")
    if mesh is None:
        _, train_chunk = make_train(cfg)
        chunk = jax.jit(train_chunk, static_argnums=(3, 4), donate_argnums=0)
    else:
        from ctjax.training import distributed

        state, state_sh = distributed.put_state(state, mesh)
        hp = distributed.put_replicated(hp, mesh)
        data = distributed.put_data(data, mesh, shard_samples=shard_samples)
        if val_data is not None:
            val_data = distributed.put_data(val_data, mesh)
        _, train_chunk = make_train(cfg, batch_sharding=distributed.batch_sharding(mesh))
        chunk = jax.jit(train_chunk, static_argnums=(3, 4), donate_argnums=0,
                        out_shardings=(state_sh, distributed.replicated(mesh)))
    # XLA:CPU runs the convolutions of this model ~20x slower inside a while loop (lax.scan, even with a
    # one-step unrolled body) than in a plain jitted step (measured with jax 0.10.2, see
    # docs/benchmarks.md), so on the CPU each call is one jitted step; accelerators scan whole chunks.
    cpu = jax.default_backend() == "cpu" if cfg.train.loop == "auto" else cfg.train.loop == "python"
    chunk_steps, unroll = (1, 1) if cpu else (cfg.train.chunk_steps, 1)
    if cpu:
        train_step, _ = make_train(cfg) if mesh is None else make_train(
            cfg, batch_sharding=distributed.batch_sharding(mesh))
        step_jit = jax.jit(train_step, donate_argnums=0)

        def chunk(state, hp, data, n, unroll):  # noqa: F811 - the CPU replacement of the scanned chunk
            state, m = step_jit(state, hp, data)
            return state, jax.tree_util.tree_map(lambda x: x[None], m)
    evaluate = make_eval(cfg) if val_data is not None else None
    total = cfg.train.steps if stop_after is None else min(cfg.train.steps, stop_after)
    step = int(state.step)
    metrics_path = run_dir / "metrics.jsonl"
    if main and metrics_path.exists():
        # a run killed after its last checkpoint may have logged steps past it; they will be redone
        # (and a partly written last line)
        truncate_metrics(metrics_path, step)
    rr_path = None if not rerun else (run_dir / "run.rrd" if rerun is True else Path(rerun))
    rlog = RerunLog(rr_path if main else None, cfg.name)
    stopper = EarlyStopping(cfg.train.early_stop_patience if evaluate is not None else 0,
                            cfg.train.early_stop_min_delta, f"val_{cfg.train.early_stop_metric}")
    history = [json.loads(ln) for ln in metrics_path.read_text().splitlines()] if main and metrics_path.exists() else []
    if mesh is not None and jax.process_count() > 1:  # process 0's history everywhere: early stops agree
        history = distributed.broadcast_json(history)
    for rec in history:  # a resumed run: replay the history into the recording and the early stopping
        rlog.log(rec["step"], rec, "val" if any(k.startswith("val_") for k in rec) else "train")
        if stopper.key in rec:
            stopper.update(rec["step"], rec[stopper.key])
    last_good = step
    bar = tqdm(total=total, initial=step, desc=f"train {cfg.name}", unit="step", disable=not (progress and main),
               dynamic_ncols=True)
    t0 = time.perf_counter()
    mf = open(metrics_path, "a") if main else None
    try:
        while step < total and not stopper.stopped:
            n = min(chunk_steps, total - step)
            next_ckpt = (step // cfg.train.ckpt_every + 1) * cfg.train.ckpt_every
            n = min(n, next_ckpt - step)
            state, metrics = chunk(state, hp, data, n, unroll)
            host = jax.tree_util.tree_map(np.asarray, metrics)
            try:
                check_finite(host, step)
            except NonFiniteLoss as e:
                raise NonFiniteLoss(f"{e}; last good checkpoint: step {last_good} in {ckpt_dir}") from None
            for i in range(n):
                s = step + i + 1
                if s % cfg.train.log_every == 0 or s == total:
                    rec = {"step": s, **{k: float(v[i]) for k, v in host.items()}, "time": time.perf_counter() - t0}
                    if main:
                        mf.write(json.dumps(rec) + "\n")
                    rlog.log(s, rec)
            step += n
            if evaluate is not None and (step % cfg.train.eval_every == 0 or step == total):
                ev = evaluate(state.params, hp, val_data)
                if main:
                    mf.write(json.dumps({"step": step, **{f"val_{k}": v for k, v in ev.items()}}) + "\n")
                rlog.log(step, ev, "val")
                stopped = stopper.update(step, ev[cfg.train.early_stop_metric])
                if main and stopper.patience > 0 and stopper.best_step == step:
                    checkpoint.save(run_dir / "best", step, state.params, keep=1,
                                    metadata=checkpoint_metadata(cfg, metric=stopper.key, best=stopper.best))
                if stopped and main:
                    mf.write(json.dumps({"step": step, "early_stop": True, "metric": stopper.key,
                                         "best": stopper.best, "best_step": stopper.best_step}) + "\n")
            if main:
                mf.flush()
            if step % cfg.train.ckpt_every == 0 or step == total or stopper.stopped:
                if main:
                    checkpoint.save(ckpt_dir, step, state, metadata=checkpoint_metadata(cfg),
                                    keep=cfg.train.keep_checkpoints)
                last_good = step
            bar.update(n)
            bar.set_postfix(loss=f"{float(host['loss'][-1]):.4f}")
    finally:
        bar.close()
        rlog.close()
        if mf is not None:
            mf.close()
    return state
