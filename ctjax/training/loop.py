"""The host training loop both stages run on: chunks of steps, metrics, validation, early stopping,
checkpoints, resume, NaN/Inf checks, progress and rerun logging.

A stage describes itself as a ``Stage`` (how to run ``n`` steps from a state, how to evaluate one, what a
checkpoint holds) and ``fit_loop`` does the rest, the same way for VL-Tracer (stage 1) and CE-Adapter
(stage 2):

- Chunks end at every multiple of ``chunk_steps``, ``ckpt_every`` and (with validation) ``eval_every``, so
  an interrupted and resumed run calls ``Stage.run`` with the same (step, n) as an uninterrupted one (stage
  1 derives its chunk's keys from them).
- ``RUN/metrics.jsonl`` gets one record per logged step (``log_every`` and the last step) with every
  metric the chunk returns, one ``val_*`` record per evaluation, and an ``early_stop`` record. A resumed
  run first drops the records after its checkpoint (they will be redone) and rebuilds the early stopping
  from the rest, so a converged run stays converged.
- With ``early_stop_patience > 0`` every improvement of the watched metric also saves ``Stage.best_tree``
  to ``RUN/best/``; a fresh start removes a former run's ``best/``.
- A NaN or Inf in any metric raises ``NonFiniteLoss`` naming the step, the term and the last good
  checkpoint; nothing is written after the bad chunk.
- Under several processes only process 0 writes files; early stopping decisions agree because every
  process replays process 0's history (``broadcast``).
- A stage of several runs (``Stage.runs`` = K, the vmapped sweep) returns metrics ``[K, n]`` and gets one
  record per run (``"run": r``); its ``check`` hook masks a run whose loss turns non-finite instead of
  raising, so one bad config does not stop the others.

Also here, once for every loop: the runner choice (``use_python_loop``, ``make_runner``: one jitted call
per step on the CPU, one ``lax.scan`` per chunk elsewhere), the state both stages train (``TrainState``,
``new_state``) and the key rule of their random draws (``draw_key``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import rerun as rr

from ctjax import checkpoint, console, safeio
from ctjax.training import distributed


class TrainState(NamedTuple):
    """What a training run carries from step to step (both stages; the sweep stacks it on a run axis).

    ``params``: the trained parameters (stage 1: VL-Tracer's ``"train"`` tree; its frozen backbone is a
    constant of the stage, like the data); ``opt_state``: Adam's; ``key``: the run's stream of random draws
    (``new_state``; the draws of step s come from ``draw_key(key, s)``); ``step``: int32 scalar."""

    params: Any
    opt_state: Any
    key: jax.Array
    step: jax.Array


def new_state(params, opt_state, seed_key) -> TrainState:
    """The step-0 state of a run whose seed gives ``seed_key`` (``jax.random.key(seed)``): its stream key
    is ``fold_in(seed_key, 1)``, for both stages. (That is bit for bit ``jax.random.split(seed_key)[1]``,
    stage 2's stream before the two stages shared this rule, under jax's default partitionable threefry;
    ``tests/test_architecture.py`` checks it.)"""
    return TrainState(params, opt_state, jax.random.fold_in(seed_key, 1), jnp.zeros((), jnp.int32))


def draw_key(key, step):
    """The key rule of both stages: the random draws that start at ``step`` come from
    ``fold_in(key, step)``, ``key`` being ``TrainState.key``. Stage 2 draws step s's batch from
    ``draw_key(key, s)`` (inside the scan); stage 1 gives the chunk that starts at step s the key
    ``draw_key(key, s)`` and splits it over the chunk's steps. Either way the draws are a pure function of
    (seed, step), so a resumed run, and a run inside a sweep, draws what the run alone does."""
    return jax.random.fold_in(key, step)


# ------------------------------------------------------------------------------------------ the runner
def use_python_loop(setting: str) -> bool:
    """The runner choice of every training loop (``train.loop``): "python" runs each step as its own jitted
    call, "scan" runs a chunk as one ``lax.scan``, "auto" is "python" on the CPU and "scan" elsewhere.

    XLA:CPU runs the convolutions of these models ~20x slower inside a while loop (``lax.scan``, even with
    a one-step unrolled body) than in a plain jitted step (measured with jax 0.10.2, docs/benchmarks.md);
    accelerators scan whole chunks."""
    if setting not in ("auto", "scan", "python"):
        raise ValueError(f"train.loop: expected 'auto', 'scan' or 'python', got {setting!r}")
    return jax.default_backend() == "cpu" if setting == "auto" else setting == "python"


def make_runner(setting: str, scan: Callable[[Any, int], tuple[Any, Any]],
                step: Callable[[Any, int], tuple[Any, Any]]) -> Callable[[Any, int], tuple[Any, Any]]:
    """``run(carry, n) -> (carry, metrics stacked on a leading [n] axis)`` by the runner of ``setting``
    (``use_python_loop``): ``scan(carry, n)`` (one scanned chunk), or ``step(carry, i)`` for i < n
    (separate jitted steps; ``i`` counts from the chunk's first step) with the metrics stacked."""
    if not use_python_loop(setting):
        return scan

    def run(carry, n: int):
        ms = []
        for i in range(n):
            carry, m = step(carry, i)
            ms.append(m)
        return carry, jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ms)

    return run


class NonFiniteLoss(RuntimeError):
    pass


#: the order in which ``check_finite`` names non-finite terms (L_CE's; others alphabetically, the total last)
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
        self.rec = rr.RecordingStream("ctjax", recording_id=name)
        self.rec.save(str(path))

    def log(self, step: int, values: dict, prefix: str = "train") -> None:
        if self.rec is None:
            return
        self.rec.set_time("step", sequence=int(step))
        for k, v in values.items():
            if k not in ("step", "time") and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v)):
                self.rec.log(f"{prefix}/{k}", rr.Scalars(float(v)))

    def close(self) -> None:
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()


def _record_step(line: str) -> float:
    try:
        return json.loads(line)["step"]
    except (ValueError, KeyError, TypeError):
        return math.inf


def _read_metrics(metrics_path: Path) -> str:
    """``metrics.jsonl`` of a run: a regular file inside the run directory, at most 1 GiB (``safeio``)."""
    return safeio.read_text(metrics_path, max_bytes=1 << 30, root=metrics_path.parent, what="metrics.jsonl")


def truncate_metrics(metrics_path: Path, step: int) -> None:
    """Drop the records of ``metrics.jsonl`` after ``step`` (and a partly written last line): a run killed
    after its last checkpoint logged steps that the resumed run will redo."""
    keep = [ln for ln in _read_metrics(metrics_path).splitlines() if _record_step(ln) <= step]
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


@dataclasses.dataclass
class Stage:
    """What ``fit_loop`` needs to know of a stage.

    ``run(state, step, n) -> (state, metrics)``: ``n`` steps from ``step``; ``metrics`` maps names to
    per-step arrays ``[n]`` (``[runs, n]`` for a stage of several runs; ``"loss"`` is shown on the progress
    bar). ``evaluate(state) -> {name: float}`` (None: no validation); the watched metric is
    ``early_stop_metric`` (without the ``val_`` prefix). ``ckpt_tree(state)``: what a checkpoint holds
    (restored into the template ``ckpt_tree(initial state)`` and turned back into a state by
    ``from_ckpt``; called on every process, so it may be a collective); ``place(state)`` (optional): put
    the start state, fresh or restored, where it trains (on every process); ``step_of(state)``: the step a
    state is at (a restored one: the step of the checkpoint that verified, which under
    CTJAX_CHECKPOINT_FALLBACK may be older than the newest file); ``best_tree(state)``: what ``RUN/best/``
    holds. ``check(metrics_host, first_step)``: the NaN/Inf hook after every chunk (default None:
    ``loop.check_finite`` as the module holds it when the chunk ends, so a wrapper put there is called;
    it raises ``NonFiniteLoss``; the sweep's masks the runs that diverged). ``runs`` > 0:
    metrics carry a leading run axis and ``metrics.jsonl`` one record per run and step (``"run": r``).
    ``postfix(metrics_host)``: the progress bar's postfix (default: the last loss).
    """

    name: str
    total: int
    run: Callable[[Any, int, int], tuple[Any, dict]]
    ckpt_every: int
    keep_checkpoints: int
    chunk_steps: int
    log_every: int
    ckpt_tree: Callable[[Any], Any]
    from_ckpt: Callable[[Any], Any]
    ckpt_metadata: dict
    best_tree: Callable[[Any], Any]
    best_metadata: dict
    step_of: Callable[[Any], int]
    evaluate: Callable[[Any], dict] | None = None
    eval_every: int = 0
    early_stop_patience: int = 0
    early_stop_min_delta: float = 0.0
    early_stop_metric: str = "loss"
    desc: str = "train"
    place: Callable[[Any], Any] | None = None
    check: Callable[[dict, int], None] | None = None  # None: the module's check_finite, looked up per chunk
    runs: int = 0
    postfix: Callable[[dict], dict] | None = None


def _start(stage: Stage, state, run_dir: Path, resume: bool, main: bool):
    """The state a run starts from (its latest checkpoint with ``resume``, else ``state``), placed, and its
    step; on a fresh start a former run's ``best/`` goes; ``metrics.jsonl`` loses the records after the
    step (they will be redone)."""
    ckpt_dir = run_dir / "ckpt"
    if resume and checkpoint.latest_step(ckpt_dir) is not None:
        tree, _ = checkpoint.restore(ckpt_dir, stage.ckpt_tree(state))
        state = stage.from_ckpt(tree)
    elif main and (run_dir / "best").exists():  # a fresh start: a former run's best params are stale
        shutil.rmtree(run_dir / "best")
    if stage.place is not None:
        state = stage.place(state)
    step = stage.step_of(state)
    metrics_path = run_dir / "metrics.jsonl"
    if main and metrics_path.exists():
        truncate_metrics(metrics_path, step)  # steps logged after the checkpoint will be redone
    return state, step


def _records(stage: Stage, host: dict, step: int, n: int, total: int, elapsed: Callable[[], float]) -> list[dict]:
    """The ``metrics.jsonl`` records of a chunk of ``n`` steps from ``step``: the logged steps (every
    ``log_every`` and the last), one per run for a stage of several runs."""
    recs = []
    for i in range(n):
        s = step + i + 1
        if s % stage.log_every == 0 or s == total:
            if not stage.runs:
                recs.append({"step": s, **{k: float(v[i]) for k, v in host.items()}, "time": elapsed()})
                continue
            el = elapsed()
            recs += [{"step": s, "run": r, **{k: float(v[r, i]) for k, v in host.items()}, "time": el}
                     for r in range(stage.runs)]
    return recs


def _default_postfix(host: dict) -> dict:
    return {"loss": f"{float(np.asarray(host['loss']).reshape(-1)[-1]):.4f}"}


def fit_loop(stage: Stage, state, run_dir: str | Path, *, resume: bool = True, progress: bool = True,
             stop_after: int | None = None, rerun: bool | str | Path = False,
             broadcast: Callable[[list], list] | None = None):
    """Run ``stage`` from ``state`` (its step 0 state) in ``run_dir`` (``metrics.jsonl``, ``ckpt/``,
    ``best/``); with ``resume`` from the latest checkpoint. Returns ``(final state, early stopping)``."""
    run_dir = Path(run_dir)
    ckpt_dir = run_dir / "ckpt"
    main = jax.process_index() == 0
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
    state, step = _start(stage, state, run_dir, resume, main)
    total = stage.total if stop_after is None else min(stage.total, stop_after)
    metrics_path = run_dir / "metrics.jsonl"
    evaluate = stage.evaluate
    rr_path = None if not rerun else (run_dir / "run.rrd" if rerun is True else Path(rerun))
    rlog = RerunLog(rr_path if main else None, stage.name)
    stopper = EarlyStopping(stage.early_stop_patience if evaluate is not None else 0, stage.early_stop_min_delta,
                            f"val_{stage.early_stop_metric}")
    history = [json.loads(ln) for ln in _read_metrics(metrics_path).splitlines()] if main and metrics_path.exists() else []
    if broadcast is not None:
        history = broadcast(history)
    for rec in history:  # a resumed run: replay the history into the recording and the early stopping
        rlog.log(rec["step"], rec, "val" if any(k.startswith("val_") for k in rec) else "train")
        if stopper.key in rec:
            stopper.update(rec["step"], rec[stopper.key])
    every = [stage.chunk_steps, stage.ckpt_every] + ([stage.eval_every] if evaluate is not None and stage.eval_every else [])
    last_good = step
    bar = console.bar(total=total, initial=step, desc=stage.desc, unit="step", enabled=progress and main,
                      dynamic_ncols=True)
    t0 = time.perf_counter()
    mf = open(metrics_path, "a") if main else None
    try:
        while step < total and not stopper.stopped:
            n = min([total - step] + [(step // e + 1) * e - step for e in every])
            state, metrics = stage.run(state, step, n)
            host = distributed.to_host(metrics)
            try:
                (stage.check or check_finite)(host, step)
            except NonFiniteLoss as e:
                raise NonFiniteLoss(f"{e}; last good checkpoint: step {last_good} in {ckpt_dir}") from None
            for rec in _records(stage, host, step, n, total, lambda: time.perf_counter() - t0):
                if main:
                    mf.write(json.dumps(rec) + "\n")
                rlog.log(rec["step"], rec, "train" if "run" not in rec else f"run{rec['run']:03d}")
            step += n
            if evaluate is not None and ((stage.eval_every and step % stage.eval_every == 0) or step == total):
                ev = evaluate(state)
                if main:
                    mf.write(json.dumps({"step": step, **{f"val_{k}": v for k, v in ev.items()}}) + "\n")
                rlog.log(step, ev, "val")
                stopped = stopper.update(step, ev[stage.early_stop_metric])
                if main and stopper.patience > 0 and stopper.best_step == step:
                    checkpoint.save(run_dir / "best", step, stage.best_tree(state), keep=1,
                                    metadata={**stage.best_metadata, "metric": stopper.key, "best": stopper.best})
                if stopped and main:
                    mf.write(json.dumps({"step": step, "early_stop": True, "metric": stopper.key,
                                         "best": stopper.best, "best_step": stopper.best_step}) + "\n")
            if main:
                mf.flush()
            if step % stage.ckpt_every == 0 or step == total or stopper.stopped:
                tree = stage.ckpt_tree(state)  # on every process: it may gather the state (the sweep's)
                if main:
                    checkpoint.save(ckpt_dir, step, tree, metadata=stage.ckpt_metadata, keep=stage.keep_checkpoints)
                last_good = step
            bar.update(n)
            bar.set_postfix(**(stage.postfix or _default_postfix)(host))
    finally:
        bar.close()
        rlog.close()
        if mf is not None:
            mf.close()
    return state, stopper
