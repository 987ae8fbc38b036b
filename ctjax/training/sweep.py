"""Vmapped hyperparameter sweeps: K training runs in ONE jitted program (STYLE.md habit 4).

``ctjax sweep experiments/sweeps/<name>.toml [--data DIR] [--out DIR]``

A sweep file is an experiment config (usually ``base = "../paper.toml"``) with a ``[sweep]`` table::

    [sweep]
    method = "grid"                 # or "random" (then num_samples and seed)
    params = {lr = [1e-4, 3e-4], w_cost = [0.5, 1.0], seed = [0, 1]}
    log_uniform = ["lr"]            # random only: sampled log-uniformly in [lo, hi]

Sweepable names (short or dotted): ``lr`` (optim.lr), ``w_trace`` (loss.trace), ``w_trav`` (loss.trav),
``w_cost`` (loss.cost), ``w_smooth`` (loss.smooth), ``delta_max`` (adapter.delta_max), ``seed``
(train.seed). Grid: every combination, in the order given. Random: ``[lo, hi]`` per name, seeds drawn as
integers in [lo, hi].

Every varied value is a traced argument (``train.HParams``; the seed gives the per-run key), so the
sweep is ``jit(vmap(train_chunk))`` over stacked ``HParams`` and stacked ``TrainState`` (init is vmapped
over the seeds too); the dataset is shared. It runs on ``loop.fit_loop`` as a ``Stage`` of K runs
(``sweep_stage``): the chunks, ``metrics.jsonl`` (one record per run and logged step), checkpoints,
resume (records after the checkpoint dropped) and progress of a training run; its NaN/Inf hook masks a
run that diverges instead of stopping the others. A chunk is always one scanned program (``train.loop``
chooses the runner of single runs only). With a mesh (``--shard``) the K axis is split over the
devices with ``shard_map`` when K is a multiple of the device count; under several processes
(``JAX_COORDINATOR_ADDRESS`` etc., docs/scaling.md) the mesh spans every process's devices, every process
holds the whole dataset (runs are split, not samples), the stacked state starts from process 0's
(its checkpoint on a resume) and only process 0 writes files. Run k of the sweep draws the same batches as the same run trained alone
(batches are a pure function of (seed, step)), which ``tests/test_sweep.py`` checks.

Outputs in ``--out``: ``sweep.json`` (the runs), ``metrics.jsonl`` (per run), ``ckpt/`` (the stacked
state, for resume), ``results.json`` / ``results.md`` (final metrics per run, sorted by ``--metric``) and
``best/`` (the best run's checkpoint, a plain single-run ``TrainState`` with its resolved config).
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jax.sharding import PartitionSpec as P

from ctjax import checkpoint
from ctjax.config import ExperimentConfig, from_dict, load_config, replace, to_dict, to_toml
from ctjax.errors import UserError
from ctjax.rundir import RunDir
from ctjax.training import distributed, loop, stages
from ctjax.training import stage2 as train

# short name -> config field
SWEEP_FIELDS = {
    "lr": "optim.lr",
    "w_trace": "loss.trace",
    "w_trav": "loss.trav",
    "w_cost": "loss.cost",
    "w_smooth": "loss.smooth",
    "delta_max": "adapter.delta_max",
    "seed": "train.seed",
}
_DOTTED = {v: k for k, v in SWEEP_FIELDS.items()}


def _short(name: str) -> str:
    if name in SWEEP_FIELDS:
        return name
    if name in _DOTTED:
        return _DOTTED[name]
    raise ValueError(f"sweep.params: cannot sweep '{name}'; sweepable: {sorted(SWEEP_FIELDS)} "
                     f"(or {sorted(_DOTTED)})")


# ------------------------------------------------------------------------------------------ the runs
def expand_runs(cfg: ExperimentConfig) -> list[dict]:
    """The runs of ``cfg.sweep``: a list of {short name: value}; one empty run when nothing is swept."""
    sw = cfg.sweep
    params = {_short(k): v for k, v in sw.params.items()}
    if not params:
        return [{}]
    if sw.method == "grid":
        for k, v in params.items():
            if not isinstance(v, (list, tuple)) or not v:
                raise ValueError(f"sweep.params.{k}: grid needs a non-empty list of values, got {v!r}")
        names = list(params)
        return [dict(zip(names, combo)) for combo in itertools.product(*(params[n] for n in names))]
    if sw.num_samples <= 0:
        raise ValueError("sweep.num_samples: random search needs num_samples > 0")
    rng = np.random.default_rng(sw.seed)
    log_names = {_short(n) for n in sw.log_uniform}
    runs = [{} for _ in range(sw.num_samples)]
    for k, v in params.items():
        if not isinstance(v, (list, tuple)) or len(v) != 2 or v[0] > v[1]:
            raise ValueError(f"sweep.params.{k}: random needs [lo, hi] with lo <= hi, got {v!r}")
        lo, hi = v
        if k == "seed":
            vals = rng.integers(int(lo), int(hi) + 1, sw.num_samples)
        elif k in log_names:
            if lo <= 0:
                raise ValueError(f"sweep.params.{k}: log-uniform needs lo > 0, got {lo}")
            vals = np.exp(rng.uniform(math.log(lo), math.log(hi), sw.num_samples))
        else:
            vals = rng.uniform(lo, hi, sw.num_samples)
        for r, x in zip(runs, vals):
            r[k] = int(x) if k == "seed" else float(x)
    return runs


def run_config(cfg: ExperimentConfig, run: dict, index: int | None = None) -> ExperimentConfig:
    """The config of one sweep run trained alone (the sweep table emptied)."""
    changes = {SWEEP_FIELDS[k]: (int(v) if k == "seed" else float(v)) for k, v in run.items()}
    name = cfg.name if index is None else f"{cfg.name}-run{index:03d}"
    return replace(cfg, name=name, **changes, **{"sweep.params": {}})


def stack_hparams(cfg: ExperimentConfig, runs: list[dict]) -> train.HParams:
    hps = [train.hparams_from_config(run_config(cfg, r)) for r in runs]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *hps)


def run_seeds(cfg: ExperimentConfig, runs: list[dict]) -> np.ndarray:
    return np.asarray([int(r.get("seed", cfg.train.seed)) for r in runs], np.uint32)


@functools.lru_cache(maxsize=16)
def _init_fn(cfg: ExperimentConfig):
    return jax.jit(jax.vmap(lambda s: train.init_state(cfg, jax.random.key(s))))


def init_states(cfg: ExperimentConfig, seeds) -> train.TrainState:
    """``train.init_state`` vmapped over seeds (jitted once per config): a ``TrainState`` with a leading K
    axis."""
    return _init_fn(cfg)(jnp.asarray(seeds, jnp.uint32))


def take_run(tree, k: int):
    """Run k's slice of a stacked pytree (typed keys included)."""
    return jax.tree_util.tree_map(lambda x: x[k], tree)


def make_sweep_chunk(cfg: ExperimentConfig, mesh=None, k: int | None = None, group: int = 0):
    """``chunk(states, hps, data, num_steps) -> (states, metrics [K, num_steps])``, jitted, vmapped over
    runs. With ``mesh`` (and ``k`` a multiple of its size) the run axis is sharded over the mesh.

    ``group`` > 0 vmaps groups of that many runs and loops over the groups inside the same program
    (``lax.map(..., batch_size=group)``): per-run weights make every vmapped convolution a grouped one,
    which some backends run slower than ``group`` separate ones; 0 vmaps all K at once."""
    _, train_chunk = train.make_train(cfg)

    def sweep_chunk(states, hps, data, num_steps: int):
        one = lambda s, h: train_chunk(s, h, data, num_steps)  # noqa: E731
        if group > 0:
            return jax.lax.map(lambda sh: one(*sh), (states, hps), batch_size=group)
        return jax.vmap(one)(states, hps)

    if mesh is None:
        return jax.jit(sweep_chunk, static_argnums=3, donate_argnums=0)

    n = distributed.mesh_size(mesh)
    if k is None or k % n:
        raise ValueError(f"sweep sharding: K={k} runs is not a multiple of the {n} devices of the mesh")
    # shard_map, not automatic partitioning: every device runs vmap over its own K/n runs with no
    # communication at all. (XLA's SPMD partitioner of jax 0.10.2 on CPU miscomputes vmapped 1x1
    # convolutions -- batched weights become a grouped convolution -- sharded over the group axis.)
    runs_spec = P(distributed.RULES["runs"])

    def sharded_chunk(states, hps, data, num_steps: int):
        local = lambda s, h, d: sweep_chunk(s, h, d, num_steps)  # noqa: E731
        return jax.shard_map(local, mesh=mesh, in_specs=(runs_spec, runs_spec, P()),
                             out_specs=(runs_spec, runs_spec))(states, hps, data)

    return jax.jit(sharded_chunk, static_argnums=3, donate_argnums=0)


def place_runs(tree, mesh):
    """Put a stacked pytree on ``mesh`` with its run axis sharded."""

    return jax.tree_util.tree_map(
        lambda x: jax.device_put(x, distributed.leading_sharding(mesh, np.ndim(x), "runs")), tree)


# ------------------------------------------------------------------------------------------------ data
def synthetic_data(cfg: ExperimentConfig, num_samples: int = 32, seed: int = 0) -> train.TrainData:
    """A small random but learnable stage-2 dataset (for tests, benchmarks and ``--data synthetic``).

    Images are smooth random fields; the cost map of embodiment e is a per-embodiment blend of the image
    channels (so L_trav is learnable); T_init is a noisy straight line from the bottom centre to a random
    goal; the reference trace of e bends T_init by an e-dependent lateral offset. Every pair is labeled.
    """
    rng = np.random.default_rng([seed, 6])
    s, n, e = cfg.data.image_size, cfg.data.num_waypoints, len(cfg.data.embodiments)
    coarse = rng.uniform(0, 1, (num_samples, 4, 4, 3))
    img = np.repeat(np.repeat(coarse, s // 4, axis=1), s // 4, axis=2)
    img = np.clip(img + 0.1 * rng.standard_normal(img.shape), 0, 1)
    rgb = (img * 255).astype(np.uint8)
    mix = rng.uniform(0, 1, (e, 3))
    mix /= mix.sum(1, keepdims=True)
    cost = np.einsum("mhwc,ec->mehw", rgb.astype(np.float32) / 255.0, mix).astype(np.float32)
    t = np.linspace(0, 1, n)[None, :, None]
    start = np.array([0.0, 0.95])
    goal = np.stack([rng.uniform(-0.8, 0.8, num_samples), rng.uniform(-0.8, 0.0, num_samples)], -1)
    t_init = start + t * (goal[:, None] - start) + 0.02 * rng.standard_normal((num_samples, n, 2))
    bend = np.sin(np.pi * t[0, :, 0])[None, None, :, None] * np.linspace(-0.2, 0.2, e)[None, :, None, None]
    ref = t_init[:, None] + np.concatenate([bend, np.zeros_like(bend)], -1)
    return train.make_train_data(rgb, np.clip(t_init, -1, 1), np.clip(ref, -1, 1), cost,
                                 np.ones((num_samples, e), bool))


def load_data(cfg: ExperimentConfig, data_dir: str | None, stage1_dir: str | None = None):
    """(train, val) ``TrainData``: synthetic for ``None``/``"synthetic"``, else the labeled dataset through
    the stage-2 loader of ``ctjax.training.stages`` (``load_stage2_data(cfg, data_dir, stage1_dir)``), with T_init
    from ``proposer`` (a stage-1 run for "vl_tracer", out of fold per ``proposer.oof``)."""
    if data_dir in (None, "", "synthetic"):
        return synthetic_data(cfg, 64, 0), synthetic_data(cfg, 16, 1)

    return stages.load_stage2_data(cfg, data_dir, stage1_dir)


def apply_overrides(cfg: ExperimentConfig, sets: list[str] | None) -> ExperimentConfig:
    """``--set key.sub=VALUE`` overrides (VALUE parsed as TOML: 3, 1e-4, true, "x", [8, 16])."""

    changes = {}
    for item in sets or []:
        if "=" not in item:
            raise UserError(f"--set {item!r}: expected KEY=VALUE (VALUE as TOML, e.g. train.steps=100)")
        key, value = item.split("=", 1)
        try:
            v = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError as e:
            raise UserError(f"--set {item!r}: VALUE is not a TOML value ({e}); e.g. 3, 1e-4, true, \"x\", [8, 16]") from None
        changes[key.strip()] = tuple(v) if isinstance(v, list) else v
    if not changes:
        return cfg
    try:
        new = replace(cfg, **changes)
    except (TypeError, AttributeError) as e:
        raise UserError(f"--set: unknown key in {sorted(changes)} ({e})") from None
    return from_dict(to_dict(new), source=f"--set {' '.join(sets)}")  # types and values, as a config file's


# ------------------------------------------------------------------------------------------ host loop
def _fmt(v) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.4g}"
    return str(v)


def write_table(rows: list[dict], columns: list[str], path_md: Path, title: str) -> None:
    lines = [f"# {title}", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    path_md.write_text("\n".join(lines) + "\n")


class Divergence:
    """The sweep's NaN/Inf hook (``loop.Stage.check``): a run whose loss turns non-finite is masked (its
    step and term recorded in ``diverged``; it ranks last), the other runs go on (they are independent
    under vmap). Also keeps every run's last loss of the latest chunk (``final_loss``)."""

    def __init__(self, k: int):
        self.diverged: dict[int, str] = {}
        self.final_loss = np.full(k, np.nan)

    def __call__(self, host: dict, step: int) -> None:
        for r in range(len(self.final_loss)):
            if r in self.diverged:
                continue
            try:
                loop.check_finite({name: v[r] for name, v in host.items()}, step)
            except loop.NonFiniteLoss as e:
                self.diverged[r] = str(e)
        self.final_loss = host["loss"][:, -1]

    def postfix(self, host: dict) -> dict:
        fl = host["loss"][:, -1]
        return {"best_loss": f"{np.nanmin(fl) if np.isfinite(fl).any() else float('nan'):.4f}",
                "diverged": len(self.diverged)}


def _run_step(step) -> int:
    """The step of stacked runs (every run is at the same step), read from this process's own shard."""
    x = step.addressable_shards[0].data if isinstance(step, jax.Array) else step
    return int(np.asarray(x).reshape(-1)[0])


def _host_states(states: train.TrainState, impl) -> train.TrainState:
    """Every run of a stacked state on this host (all-gathered: a collective), typed keys kept."""
    host = distributed.to_host(states)
    return host._replace(key=jax.random.wrap_key_data(host.key, impl=impl))


def sweep_stage(cfg: ExperimentConfig, runs: list[dict], data: train.TrainData, mesh=None, group: int = 0):
    """The sweep as a ``loop.Stage`` of ``K = len(runs)`` runs: ``(stage, start states, hps, data,
    divergence hook)``. One chunk is the jitted vmapped ``make_sweep_chunk``; the start state (fresh or
    its checkpoint) is placed by ``Stage.place``: with ``mesh`` its run axis sharded, under several
    processes process 0's state broadcast first. A checkpoint holds the stacked ``TrainState`` (gathered to
    process 0's host under several processes) and, in its JSON, the config and the runs."""
    k = len(runs)
    hps = stack_hparams(cfg, runs)
    states = init_states(cfg, run_seeds(cfg, runs))
    impl = jax.random.key_impl(states.key)
    multi = mesh is not None and distributed.multi_process()
    place = None
    if mesh is not None:
        runs_sharding = lambda t: jax.tree_util.tree_map(  # noqa: E731
            lambda x: distributed.leading_sharding(mesh, np.ndim(x), "runs"), t)
        if multi:  # process 0's state everywhere, then each process places its runs
            place = lambda t: distributed.put_global(distributed.broadcast_from_main(t), runs_sharding(t))  # noqa: E731
        else:
            place = lambda t: place_runs(t, mesh)  # noqa: E731
        hps = place(hps)
        data = distributed.put_data(data, mesh)
    chunk = make_sweep_chunk(cfg, mesh, k, group=group)
    divergence = Divergence(k)
    t = cfg.train
    stage = loop.Stage(
        name=cfg.name, total=t.steps, run=lambda s, step, n: chunk(s, hps, data, n), ckpt_every=t.ckpt_every,
        keep_checkpoints=t.keep_checkpoints, chunk_steps=t.chunk_steps, log_every=t.log_every,
        ckpt_tree=(lambda s: _host_states(s, impl)) if multi else (lambda s: s), from_ckpt=lambda tree: tree,
        ckpt_metadata={"config": to_toml(cfg), "runs": runs}, best_tree=lambda s: s, best_metadata={},
        step_of=lambda s: _run_step(s.step), desc=f"sweep {cfg.name} (K={k})", place=place, check=divergence,
        runs=k, postfix=divergence.postfix)
    return stage, states, hps, data, divergence


def evaluate_runs(cfg: ExperimentConfig, runs: list[dict], states, hps, eval_data, prefix: str, metric: str,
                  divergence: Divergence) -> list[dict]:
    """One row per run (its swept values, last loss, and ``prefix``-ed mean loss terms on ``eval_data``,
    or ``diverged`` with the step and term), sorted by ``prefix + metric`` with diverged runs last."""
    evaluate = train.make_eval(cfg)
    results = []
    for r in range(len(runs)):
        row = {"run": r, **{kk: runs[r][kk] for kk in runs[r]}, "loss": float(divergence.final_loss[r])}
        if r in divergence.diverged:
            row["diverged"] = divergence.diverged[r]
        else:
            ev = evaluate(take_run(states.params, r), take_run(hps, r), eval_data)
            row.update({prefix + kk: float(v) for kk, v in ev.items()})
        results.append(row)
    key = prefix + metric

    def rank(row):
        v = row.get(key, float("nan"))
        return (1, 0.0) if (row.get("diverged") or not math.isfinite(v)) else (0, v)

    return sorted(results, key=rank)


def write_results(cfg: ExperimentConfig, out: Path, runs: list[dict], results: list[dict], best_state, step: int,
                  prefix: str, metric: str) -> None:
    """``best/`` (the best run's ``TrainState`` with its resolved config), ``results.json``, ``results.md``."""
    best = results[0]["run"]
    best_cfg = run_config(cfg, runs[best], best)
    key = prefix + metric
    checkpoint.save(out / "best", step, best_state,
                    metadata=train.checkpoint_metadata(best_cfg, sweep_run=best, hparams=runs[best],
                                                       results=results[0]), keep=1)
    RunDir.of(out / "best").write_config(best_cfg)
    (out / "results.json").write_text(json.dumps({"metric": key, "steps": step, "results": results}, indent=1))
    swept = sorted({kk for r in runs for kk in r})
    cols = ["run", *swept, "loss"] + [c for c in (prefix + m for m in ("trace", "trav", "cost", "smooth", "init_trace"))
                                      if any(c in row for row in results)]
    write_table(results, cols, out / "results.md", f"Sweep {cfg.name}: {len(runs)} runs, {step} steps, sorted by {key}")


def run_sweep(cfg: ExperimentConfig, data: train.TrainData, out_dir: str | Path, *,
              val_data: train.TrainData | None = None, metric: str = "trace", mesh=None, resume: bool = True,
              progress: bool = True, stop_after: int | None = None, group: int = 0) -> dict:
    """Train every run of ``cfg.sweep`` in one jitted vmapped program on ``loop.fit_loop`` (its resume,
    metrics, checkpoints and progress; ``sweep_stage``); returns ``{"runs", "results" (sorted), "best",
    "states", "notes"}``. A run whose loss turns NaN/Inf is masked: marked diverged (step and term) and
    ranked last; the others are unaffected. ``notes``: what the caller may tell the user (a mesh that
    does not divide K, the runs that diverged); nothing is printed here."""
    out = Path(out_dir)
    main = jax.process_index() == 0  # under several processes only process 0 writes files
    out.mkdir(parents=True, exist_ok=True)
    runs = expand_runs(cfg)
    k = len(runs)
    if main:
        (out / "sweep.json").write_text(json.dumps({"name": cfg.name, "runs": runs, "config": to_toml(cfg)}, indent=1))
    notes = []
    use_mesh = mesh is not None and k % mesh.devices.size == 0
    if mesh is not None and not use_mesh:
        if jax.process_count() > 1:
            raise ValueError(f"sweep: under {jax.process_count()} processes K={k} runs must be a multiple of the "
                             f"{mesh.devices.size} devices")
        notes.append(f"sweep: K={k} is not a multiple of {mesh.devices.size} devices; running on one device")
    stage, states, hps, placed_data, divergence = sweep_stage(cfg, runs, data, mesh if use_mesh else None, group)
    impl = jax.random.key_impl(states.key)
    states, _ = loop.fit_loop(stage, states, out, resume=resume, progress=progress, stop_after=stop_after)
    if use_mesh and jax.process_count() > 1:  # the runs back on every process, evaluated locally
        states, hps = _host_states(states, impl), distributed.to_host(hps)
    else:
        data = placed_data
    prefix = "val_" if val_data is not None else "train_"
    results = evaluate_runs(cfg, runs, states, hps, val_data if val_data is not None else data, prefix, metric,
                            divergence)
    best, step = results[0]["run"], _run_step(states.step)
    if main:
        write_results(cfg, out, runs, results, take_run(states, best), step, prefix, metric)
    notes += [f"sweep run {r} ({runs[r]}): {e}" for r, e in sorted(divergence.diverged.items())]
    return {"runs": runs, "results": results, "best": best, "states": states, "notes": notes}
