"""`ctjax train CONFIG --stage 1|2 --data DIR --out RUN`: the paper's two-stage protocol.

Stage 1 trains VL-Tracer with L_VL on embodiment-agnostic semantic traces (the labeler's
``agnostic_traces``: RRT* on a cost map where only hard obstacles count). Stage 2 freezes VL-Tracer,
computes T_init once for every sample (stored in ``RUN/t_init.npz``, so the proposer does not run every
step), and trains CE-Adapter on it with the CE-RRT* labels; no gradient reaches VL-Tracer (T_init is
data). The proposer is selectable: ``proposer.kind = "vl_tracer" | "straight" | "file"``.

A run directory holds ``config.toml``, ``metrics.jsonl``, ``ckpt/`` (safetensors + JSON), the final
model in ``model/`` (``ctjax.export`` layout) and ``final_metrics.json``. Both stages resume from their
latest checkpoint.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ctjax import checkpoint
from ctjax.config import ExperimentConfig, load_config, replace, to_toml
from data_pipeline import rrt_star

_BAD_STATUS = (rrt_star.NO_PATH, rrt_star.NO_FREE_SPACE)  # the (sample, embodiment) is unlabeled


# ------------------------------------------------------------------------------------------ data access
def _open(data_dir):
    from data_pipeline import dataset

    return dataset.open(data_dir)


def goal_xy(ds, split: str) -> np.ndarray:
    r = ds.resolution
    px = ds.arrays(["goal_px"], split)["goal_px"].astype(np.float64)
    return (2.0 * px / r - 1.0).astype(np.float32)


def _require_labels(ds, data_dir):
    shards = ds.manifest["shards"]
    if not shards or any("labels" not in s.get("layers", []) for s in shards):
        raise ValueError(f"--data {data_dir}: the dataset is not labeled; run `ctjax label --data {data_dir}` first")


def stage1_arrays(cfg: ExperimentConfig, ds, split: str) -> dict:
    """Stage-1 data of a split: images, tokenized instructions, goal pixels and agnostic traces."""
    from ctjax import tracer_train

    a = ds.arrays(["rgb64", "agnostic_traces", "agnostic_status"], split)
    texts = [m["instruction"] for m in ds.meta(split)]
    ids, mask = tracer_train.tokenize_instructions(cfg, texts)
    ok = ~np.isin(a["agnostic_status"], _BAD_STATUS)
    data = {"rgb64": a["rgb64"], "input_ids": ids, "text_mask": mask, "goal_xy": goal_xy(ds, split),
            "target": a["agnostic_traces"]}
    return {k: np.asarray(v)[ok] for k, v in data.items()}


# --------------------------------------------------------------------------------------------- stage 1
def run_stage1(cfg: ExperimentConfig, data_dir, run_dir, *, resume: bool = True, progress: bool = True) -> dict:
    from tqdm import tqdm

    from ctjax import tracer, tracer_train

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.toml").write_text(to_toml(cfg))
    ds = _open(data_dir)
    _require_labels(ds, data_dir)
    train_np = stage1_arrays(cfg, ds, "train")
    val_np = stage1_arrays(cfg, ds, "val") if len(ds.split_indices("val")) else None
    key = jax.random.key(cfg.train.seed)
    params = tracer.init(key, cfg)
    opt_state = tracer_train.init_opt_state(cfg, params["train"])
    state = {"train": params["train"], "opt": opt_state, "step": jnp.zeros((), jnp.int32)}
    ckpt_dir = run_dir / "ckpt"
    if resume and checkpoint.latest_step(ckpt_dir) is not None:
        state, _ = checkpoint.restore(ckpt_dir, state)
    trainer = tracer_train.make_train_stage1(cfg)
    data = tracer_train.prepare_data(cfg, train_np)
    lr = jnp.asarray(cfg.tracer.lr, jnp.float32)
    total = cfg.tracer.steps
    step = int(state["step"])
    metrics_path = run_dir / "metrics.jsonl"
    if step == 0 and metrics_path.exists():
        metrics_path.unlink()
    bar = tqdm(total=total, initial=step, desc="stage 1 (VL-Tracer)", unit="step", disable=not progress)
    t0 = time.perf_counter()
    with open(metrics_path, "a") as mf:
        while step < total:
            n = min(cfg.train.chunk_steps, total - step, (step // cfg.train.ckpt_every + 1) * cfg.train.ckpt_every - step)
            k = jax.random.fold_in(jax.random.fold_in(key, 1), step)  # chunk key from (seed, step): resumable
            tp, opt, losses = trainer.raw(state["train"], params["frozen"], state["opt"], k, data, lr, num_steps=n)
            losses = np.asarray(losses)
            if not np.all(np.isfinite(losses)):
                bad = int(np.argmin(np.isfinite(losses)))
                raise RuntimeError(f"stage 1: non-finite loss at step {step + bad}: term 'L_VL' = {losses[bad]}; "
                                   f"last good checkpoint: step {checkpoint.latest_step(ckpt_dir)} in {ckpt_dir}")
            step += n
            state = {"train": tp, "opt": opt, "step": jnp.asarray(step, jnp.int32)}
            mf.write(json.dumps({"step": step, "loss_vl": float(losses[-1]), "loss_vl_mean": float(losses.mean()),
                                 "time": time.perf_counter() - t0}) + "\n")
            mf.flush()
            if step % cfg.train.ckpt_every == 0 or step == total:
                checkpoint.save(ckpt_dir, step, state, metadata={"stage": 1, "config": to_toml(cfg)},
                                keep=cfg.train.keep_checkpoints)
            bar.update(n)
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
    bar.close()
    final = {"stage": 1, "steps": step}
    if val_np is not None and len(val_np["rgb64"]):
        pred = tracer_train.predict_tinit({"frozen": params["frozen"], "train": state["train"]}, cfg, val_np,
                                          has_text=True, has_pose=cfg.tracer.use_goal_pose)
        final["val_trace_mse"] = float(np.mean(np.sum((pred - val_np["target"]) ** 2, -1)))
    (run_dir / "final_metrics.json").write_text(json.dumps(final, indent=1))
    return final


def load_stage1(cfg: ExperimentConfig, stage1_dir) -> dict:
    """The VL-Tracer params of a stage-1 run (its latest checkpoint) with the frozen backbone."""
    from ctjax import tracer, tracer_train

    stage1_dir = Path(stage1_dir)
    ckpt_dir = stage1_dir / "ckpt"
    if checkpoint.latest_step(ckpt_dir) is None:
        raise FileNotFoundError(f"proposer: no stage-1 checkpoint in {ckpt_dir}; run `ctjax train ... --stage 1` first")
    params = tracer.init(jax.random.key(cfg.train.seed), cfg)
    template = {"train": params["train"], "opt": tracer_train.init_opt_state(cfg, params["train"]),
                "step": jnp.zeros((), jnp.int32)}
    state, _ = checkpoint.restore(ckpt_dir, template)
    return {"frozen": params["frozen"], "train": state["train"]}


# ------------------------------------------------------------------------------------------ proposers
def compute_t_init(cfg: ExperimentConfig, ds, *, stage1_dir=None, tracer_params=None) -> np.ndarray:
    """T_init [M, N, 2] for every sample of the dataset, from the configured proposer."""
    from ctjax import inference

    n = cfg.data.num_waypoints
    gxy = goal_xy(ds, None)
    kind = cfg.proposer.kind
    if kind == "straight":
        return np.asarray(inference.straight_line(gxy, n, cfg.data.image_size))
    if kind == "file":
        path = Path(cfg.proposer.path)
        if not path.is_file():
            raise FileNotFoundError(f"proposer.path: {path} not found; expected an .npz with t_init [M, N, 2]")
        with np.load(path, allow_pickle=False) as z:
            t = np.asarray(z["t_init"], np.float32)
        if t.shape != (len(ds), n, 2):
            raise ValueError(f"proposer.path {path}: t_init must have shape [{len(ds)}, {n}, 2], got {t.shape}")
        if not np.all(np.isfinite(t)) or np.abs(t).max() > 1:
            raise ValueError(f"proposer.path {path}: t_init must be finite and in [-1, 1]")
        return t
    from ctjax import tracer_train

    params = tracer_params if tracer_params is not None else load_stage1(cfg, stage1_dir)
    texts = [m["instruction"] for m in ds.meta(None)]
    ids, mask = tracer_train.tokenize_instructions(cfg, texts)
    data = {"rgb64": ds.arrays(["rgb64"], None)["rgb64"], "input_ids": ids, "text_mask": mask, "goal_xy": gxy}
    return tracer_train.predict_tinit(params, cfg, data, has_text=True, has_pose=cfg.tracer.use_goal_pose)


#: data.label_source -> (trace layer, status layer) of the stage-2 targets
STAGE2_TARGETS = {"rrt": ("ref_traces", "label_status"), "grid": ("grid_traces", "grid_status")}


def _stage2_data(cfg: ExperimentConfig, ds, split: str, t_init_all: np.ndarray):
    from ctjax import train

    idx = ds.split_indices(split)
    if len(idx) == 0:
        return None
    traces, status = STAGE2_TARGETS[cfg.data.label_source]
    a = ds.arrays(["rgb64", traces, "cost_maps", status], split)
    valid = ~np.isin(a[status], _BAD_STATUS)
    if not valid.any():
        return None
    ref = np.where(valid[..., None, None], a[traces], 0.0).astype(np.float32)
    return train.make_train_data(a["rgb64"], t_init_all[idx], ref, a["cost_maps"].astype(np.float32), valid)


def load_stage2_data(cfg: ExperimentConfig, data_dir_or_ds, stage1_dir=None, *, tracer_params=None, cache=None,
                     write_cache=None):
    """(train, val) ``TrainData`` of a labeled dataset with T_init from the configured proposer.

    ``cache``: read T_init from this .npz when it exists; ``write_cache``: store the computed T_init
    there (atomically). ``val`` is None when the split has no labeled pair."""
    ds = _open(data_dir_or_ds) if isinstance(data_dir_or_ds, (str, Path)) else data_dir_or_ds
    _require_labels(ds, getattr(ds, "root", data_dir_or_ds))
    if cache is not None and Path(cache).is_file():
        with np.load(cache, allow_pickle=False) as z:
            t_init = z["t_init"]
    else:
        t_init = compute_t_init(cfg, ds, stage1_dir=stage1_dir or (cfg.proposer.path or None),
                                tracer_params=tracer_params)
        if write_cache is not None:
            tmp = Path(write_cache).with_suffix(".tmp.npz")
            np.savez(tmp, t_init=t_init)
            tmp.replace(write_cache)
    data = _stage2_data(cfg, ds, "train", t_init)
    if data is None:
        raise ValueError(f"--data {getattr(ds, 'root', '')}: the train split has no labeled (sample, embodiment) pair")
    return data, _stage2_data(cfg, ds, "val", t_init)


# --------------------------------------------------------------------------------------------- stage 2
def run_stage2(cfg: ExperimentConfig, data_dir, run_dir, *, stage1_dir=None, resume: bool = True,
               progress: bool = True, tracer_params=None) -> dict:
    from ctjax import export, train

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ds = _open(data_dir)
    _require_labels(ds, data_dir)
    stage1_dir = stage1_dir or (cfg.proposer.path or None)
    if cfg.proposer.kind == "vl_tracer" and tracer_params is None:
        if stage1_dir is None:
            raise ValueError("stage 2 with proposer.kind = 'vl_tracer' needs --stage1 RUN1 (or proposer.path)")
        tracer_params = load_stage1(cfg, stage1_dir)
    data, val = load_stage2_data(cfg, ds, tracer_params=tracer_params,
                                 cache=run_dir / "t_init.npz" if resume else None, write_cache=run_dir / "t_init.npz")
    hp = train.hparams_from_config(cfg)
    best_step = None
    if cfg.use_adapter:
        state = train.fit(cfg, data, run_dir, val_data=val, resume=resume, progress=progress)
        params, best_step = train.model_params(cfg, run_dir, state)
    else:  # ablation "w/o CE-Adapter": the model is VL-Tracer alone (adapter weights kept for the format)
        (run_dir / "config.toml").write_text(to_toml(cfg))
        params = train.init_state(cfg, jax.random.key(cfg.train.seed)).params
    export.save_model(run_dir / "model", cfg, params,
                      tracer_params if cfg.proposer.kind == "vl_tracer" else None)
    final = {"stage": 2, "name": cfg.name}
    if best_step is not None:
        final["best_step"] = best_step
    if val is not None:
        if cfg.use_adapter:
            ev = train.make_eval(cfg)(params, hp, val)
        else:
            t = np.asarray(val.t_init)[np.asarray(val.pairs)[:, 0]]
            r = np.asarray(val.ref_traces)[np.asarray(val.pairs)[:, 0], np.asarray(val.pairs)[:, 1]]
            ev = {"trace": float(np.mean(np.sum((t - r) ** 2, -1))), "init_trace": float(np.mean(np.sum((t - r) ** 2, -1)))}
        final.update({f"val_{k}": float(v) for k, v in ev.items()})
    (run_dir / "final_metrics.json").write_text(json.dumps(final, indent=1))
    return final


def train_from_config(cfg: ExperimentConfig, data_dir, run_dir, stage: int = 2, resume: bool = True,
                      stage1_dir=None, progress: bool = True) -> dict:
    """Train one stage of one experiment; returns its final (validation) metrics."""
    if stage == 1:
        return run_stage1(cfg, data_dir, run_dir, resume=resume, progress=progress)
    if stage == 2:
        return run_stage2(cfg, data_dir, run_dir, stage1_dir=stage1_dir, resume=resume, progress=progress)
    raise ValueError(f"--stage: expected 1 or 2, got {stage}")


# ------------------------------------------------------------------------------------------------ CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="experiment TOML (e.g. experiments/paper.toml)")
    p.add_argument("--stage", type=int, choices=(1, 2), default=2, help="1: VL-Tracer, 2: CE-Adapter")
    p.add_argument("--data", required=True, help="labeled dataset directory (ctjax generate + ctjax label)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--stage1", default=None, help="stage-1 run directory (for stage 2 with the VL-Tracer proposer)")
    p.add_argument("--steps", type=int, default=None, help="override train.steps (stage 2) / tracer.steps (stage 1)")
    p.add_argument("--no-resume", action="store_true", help="start from scratch even if checkpoints exist")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    cfg = load_config(args.config)
    if args.steps is not None:
        cfg = replace(cfg, **{("tracer.steps" if args.stage == 1 else "train.steps"): args.steps})
    final = train_from_config(cfg, args.data, args.out, stage=args.stage, resume=not args.no_resume,
                              stage1_dir=args.stage1, progress=not args.quiet)
    print(json.dumps(final, indent=1))
    return 0
