"""Run every ablation config of a folder and write one table of final validation metrics.

``ctjax ablate experiments/ablations/ [--data DIR] [--out DIR] [--set KEY=VALUE ...]``

Each ``*.toml`` of the folder is an experiment config overriding the paper's (``base = "../paper.toml"``);
the common base is run too, as the reference row, unless ``--no-baseline``. Every config is trained
(stage 2, CE-Adapter) through the lead's entry point ``ctjax.training.stages.train_from_config(cfg, data_dir,
run_dir, stage=2, resume=True)``, imported lazily; with ``--data synthetic`` a small random dataset
(``ctjax.training.sweep.synthetic_data``) and ``train.fit`` stand in, for tests and smoke runs. Runs are resumable
(each lives in ``OUT/<name>/``); the table goes to ``OUT/ablations.md`` and ``OUT/ablations.json``, one row
per config with the fields it changes relative to the baseline.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp

from ctjax.training import losses, stages
from ctjax.training import stage2 as train
from ctjax.config import ExperimentConfig, load_config
from ctjax.rundir import RunDir
from ctjax.training.sweep import apply_overrides, synthetic_data, write_table

METRICS = ("trace", "init_trace", "trav", "cost", "smooth")


def ablation_files(directory: str | Path) -> list[Path]:
    files = sorted(Path(directory).glob("*.toml"))
    if not files:
        raise FileNotFoundError(f"{directory}: no *.toml ablation configs")
    return files


def common_base(files: list[Path]) -> Path | None:
    """The ``base`` file all ablation configs share (resolved), or None."""
    bases = set()
    for f in files:
        b = tomllib.loads(f.read_text()).get("base")
        bases.add(None if b is None else (f.parent / b).resolve())
    return bases.pop() if len(bases) == 1 else None


def flat_config(cfg: ExperimentConfig) -> dict:
    out = {}
    for k, v in dataclasses.asdict(cfg).items():
        if isinstance(v, dict) and k != "params":
            for kk, vv in v.items():
                out[f"{k}.{kk}"] = vv
        else:
            out[k] = v
    return out


def config_changes(cfg: ExperimentConfig, base: ExperimentConfig) -> dict:
    """Dotted field -> value where ``cfg`` differs from ``base`` (name and description left out)."""
    a, b = flat_config(cfg), flat_config(base)
    return {k: a[k] for k in a if a[k] != b.get(k) and k not in ("name", "description")}


def t_init_metrics(data: train.TrainData) -> dict:
    """Metrics of the proposer's traces used as they are (the "without CE-Adapter" row; no L_trav, as
    there is no feasibility head)."""
    s, e = data.pairs[:, 0], data.pairs[:, 1]
    t, ref, cost = data.t_init[s], data.ref_traces[s, e], data.cost_maps[s, e].astype(jnp.float32)
    err = float(jnp.mean(losses.trace_loss(t, ref)))
    return {"trace": err, "init_trace": err,
            "cost": float(jnp.mean(jax.vmap(losses.cost_term)(cost, t))),
            "smooth": float(jnp.mean(losses.smooth_loss(t)))}


def run_synthetic(cfg: ExperimentConfig, run_dir: Path, data, val, *, resume: bool = True,
                  progress: bool = True) -> dict:
    """The stand-in for ``train_from_config`` on synthetic data: same outputs (``val_*`` metrics)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    if not cfg.use_adapter:
        ev = t_init_metrics(val)
    else:
        state = train.fit(cfg, data, run_dir, val_data=val, resume=resume, progress=progress)
        ev = train.make_eval(cfg)(state.params, train.hparams_from_config(cfg), val)
    final = {"stage": 2, "name": cfg.name, **{f"val_{k}": float(v) for k, v in ev.items()}}
    RunDir.of(run_dir).write_final(final)
    return final


def run_ablations(directory: str | Path, out_dir: str | Path, *, data_dir: str | None = "synthetic",
                  sets: list[str] | None = None, baseline: bool = True, resume: bool = True,
                  progress: bool = True, stage1_dir: str | None = None, only: list[str] | None = None) -> list[dict]:
    """Train every config of ``directory`` (and the common base), write the table, return its rows."""
    files = ablation_files(directory)
    if only:
        files = [f for f in files if f.stem in only]
    base_path = common_base(ablation_files(directory))
    configs = []
    base_cfg = apply_overrides(load_config(base_path), sets) if base_path is not None else None
    if baseline and base_cfg is not None:
        configs.append(base_cfg)
    configs += [apply_overrides(load_config(f), sets) for f in files]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    synthetic = data_dir in (None, "", "synthetic")
    if synthetic:
        data, val = synthetic_data(configs[0], 64, 0), synthetic_data(configs[0], 16, 1)

    rows = []
    for cfg in configs:
        run_dir = out / cfg.name
        if synthetic:
            final = run_synthetic(cfg, run_dir, data, val, resume=resume, progress=progress)
        else:
            kw = {"stage1_dir": stage1_dir} if stage1_dir else {}
            final = stages.train_from_config(cfg, data_dir, run_dir, stage=2, resume=resume, **kw)
        changes = config_changes(cfg, base_cfg) if base_cfg is not None else {}
        row = {"name": cfg.name, "changes": ", ".join(f"{k}={v}" for k, v in changes.items()) or "(baseline)",
               **{k: v for k, v in final.items() if k.startswith("val_")}}
        if synthetic and "tracer.use_goal_pose" in changes:
            row["note"] = "synthetic data: no VL-Tracer, T_init is given, so this equals the baseline"
        rows.append(row)
        _write(rows, out, data_dir)
    return rows


def _write(rows: list[dict], out: Path, data_dir) -> None:
    (out / "ablations.json").write_text(json.dumps({"data": str(data_dir), "rows": rows}, indent=1))
    cols = ["name", "changes"] + [f"val_{m}" for m in METRICS if any(f"val_{m}" in r for r in rows)]
    if any("note" in r for r in rows):
        cols.append("note")
    write_table(rows, cols, out / "ablations.md", f"Ablations (stage 2, validation metrics; data: {data_dir})")
