"""`ctjax train CONFIG --stage 1|2 --data DIR --out RUN`: the paper's two-stage protocol.

Stage 1 trains VL-Tracer with L_VL on embodiment-agnostic semantic traces (the labeler's
``agnostic_traces``: RRT* on a cost map where only hard obstacles count). Stage 2 freezes VL-Tracer,
computes T_init once for every sample (stored in ``RUN/t_init.npz``, so the proposer does not run every
step), and trains CE-Adapter on it with the CE-RRT* labels; no gradient reaches VL-Tracer (T_init is
data). The proposer is selectable: ``proposer.kind = "vl_tracer" | "straight" | "file"``.

A run directory holds ``config.toml``, ``metrics.jsonl``, ``ckpt/`` (safetensors + JSON), the final
model in ``model/`` (``ctjax.deploy.export`` layout) and ``final_metrics.json``. Both stages resume from their
latest checkpoint.
"""

from __future__ import annotations

import copy
from pathlib import Path

import cv2
import jax
import numpy as np

from ctjax import checkpoint, conventions, rundir, safeio
from ctjax.config import ExperimentConfig, check_data
from ctjax.deploy import export
from ctjax.models import tracer
from ctjax.rundir import RunDir, read_t_init, write_t_init
from ctjax.training import distributed, stage1, stage2
from data_pipeline import dataset

_BAD_STATUS = conventions.NO_TRACE_STATUS  # the (sample, embodiment) is unlabeled


# ------------------------------------------------------------------------------------------ data access
def _open(data_dir):
    return dataset.open(data_dir)


def goal_xy(ds, split: str) -> np.ndarray:
    r = ds.resolution
    return conventions.px_to_xy(ds.arrays(["goal_px"], split)["goal_px"], r, r).astype(np.float32)


def _require_labels(ds, data_dir):
    shards = ds.manifest["shards"]
    if not shards or any("labels" not in s.get("layers", []) for s in shards):
        raise ValueError(f"--data {data_dir}: the dataset is not labeled; run `ctjax label --data {data_dir}` first")


def train_indices(cfg: ExperimentConfig, ds) -> np.ndarray:
    """The training scenes both stages use (sorted dataset indices): the train split, or with
    ``data.train_fraction`` < 1 the first round(fraction * n) (at least one) of a ``data.train_subset_seed``
    permutation of it, so the subsets of one seed are nested (25 % inside 50 % inside 100 %)."""
    idx = np.sort(np.asarray(ds.split_indices("train")))
    f = cfg.data.train_fraction
    if f >= 1.0 or not len(idx):
        return idx
    perm = np.random.default_rng(cfg.data.train_subset_seed).permutation(idx)
    return np.sort(perm[:max(1, int(round(f * len(idx))))])


def tracer_images(cfg: ExperimentConfig, ds, split: str | None = None) -> np.ndarray:
    """VL-Tracer's input images of a split (all samples for None), uint8 [M, S, S, 3] at
    ``tracer.input_size(cfg.tracer, cfg.data.image_size)``: the dataset's training copies (``rgb64``) at data.image_size, the rendered
    images (``rgb``) at the render resolution, else their ``cv2.INTER_AREA`` copies (the resampling of the
    training copies and of ``ctjax.deploy.inference.preprocess_image``). Raises ValueError for a size above
    the render resolution."""
    s = tracer.input_size(cfg.tracer, cfg.data.image_size)
    if s == cfg.data.image_size:
        return ds.arrays(["rgb64"], split)["rgb64"]
    r = int(ds.resolution)
    if s > r:
        raise ValueError(f"tracer.image_size = {s} exceeds the render resolution {r} of the dataset "
                         f"{getattr(ds, 'root', '')} (regenerate with --resolution {s} or lower tracer.image_size)")
    rgb = ds.arrays(["rgb"], split)["rgb"]
    if s == r:
        return rgb
    return np.stack([cv2.resize(im, (s, s), interpolation=cv2.INTER_AREA) for im in rgb]) if len(rgb) else \
        np.zeros((0, s, s, 3), np.uint8)


def stage1_arrays(cfg: ExperimentConfig, ds, split: str, keep=None) -> dict:
    """Stage-1 data of a split: images (``tracer_images``), tokenized instructions, goal pixels and
    agnostic traces, and ``index`` (the dataset indices of the rows). ``keep``: only these dataset indices
    of the split."""
    a = ds.arrays(["agnostic_traces", "agnostic_status"], split)
    a["rgb64"] = tracer_images(cfg, ds, split)
    index = np.asarray(ds.split_indices(split))
    texts = [m["instruction"] for m in ds.meta(split)]
    ids, mask = stage1.tokenize_instructions(cfg, texts)
    ok = ~np.isin(a["agnostic_status"], _BAD_STATUS)
    if keep is not None:
        ok &= np.isin(index, keep)
    data = {"rgb64": a["rgb64"], "input_ids": ids, "text_mask": mask, "goal_xy": goal_xy(ds, split),
            "target": a["agnostic_traces"], "index": index}
    return {k: np.asarray(v)[ok] for k, v in data.items()}


def proposer_parts(cfg: ExperimentConfig, train_idx) -> list[np.ndarray]:
    """Disjoint parts of the train split (sorted dataset indices) for out-of-fold T_init.

    ``proposer.oof = "crossfit"``: ``proposer.folds`` parts of a ``proposer.fold_seed`` permutation;
    ``"split"``: [the proposer's part (``split_fraction``), the adapter's part]; ``"none"``: []."""
    train_idx = np.sort(np.asarray(train_idx))
    mode = cfg.proposer.oof
    if mode == "none":
        return []
    perm = np.random.default_rng(cfg.proposer.fold_seed).permutation(train_idx)
    if mode == "crossfit":
        return [np.sort(perm[k::cfg.proposer.folds]) for k in range(cfg.proposer.folds)]
    n_p = int(round(cfg.proposer.split_fraction * len(perm)))
    return [np.sort(perm[:n_p]), np.sort(perm[n_p:])]


def stage1_plan(cfg: ExperimentConfig, ds) -> dict[str, np.ndarray]:
    """The proposers a stage-1 run trains: ``{subdir: dataset indices it trains on}``. "" is the proposer
    used for val / test (and, with "split", for the adapter's part); "fold_k" proposers (crossfit) make the
    T_init of train part k and never see it."""
    train_idx = train_indices(cfg, ds)
    parts = proposer_parts(cfg, train_idx)
    if cfg.proposer.oof == "split":
        return {"": parts[0]}
    plan = {"": np.sort(train_idx)}
    for k, part in enumerate(parts):
        plan[f"fold_{k}"] = np.setdiff1d(train_idx, part)
    return plan


# --------------------------------------------------------------------------------------------- stage 1
def run_stage1(cfg: ExperimentConfig, data_dir, run_dir, *, resume: bool = True, progress: bool = True) -> dict:
    """Train every proposer of ``stage1_plan`` (the deployed one in RUN1/, fold proposers in RUN1/fold_k/);
    each records the dataset indices it was trained on in ``proposer.json``."""
    run_dir = Path(run_dir)
    ds = _open(data_dir) if isinstance(data_dir, (str, Path)) else data_dir
    _require_labels(ds, data_dir)
    check_data(cfg, ds, labels=False)  # data.image_size against the dataset's training images
    val_np = stage1_arrays(cfg, ds, "val") if len(ds.split_indices("val")) else None
    plan = stage1_plan(cfg, ds)
    finals = {}
    for sub, idx in plan.items():
        finals[sub or "main"] = _run_one_proposer(cfg, ds, run_dir / sub if sub else run_dir, idx, val_np,
                                                  resume=resume, progress=progress, label=sub or "all")
    final = dict(finals["main"])
    if len(plan) > 1:
        final["folds"] = {k: v for k, v in finals.items() if k != "main"}
    RunDir.of(run_dir).write_final(final)
    return final


def _run_one_proposer(cfg: ExperimentConfig, ds, run_dir: Path, keep, val_np, *, resume: bool, progress: bool,
                      label: str) -> dict:
    run_dir.mkdir(parents=True, exist_ok=True)
    RunDir.of(run_dir).write_config(cfg)
    train_np = stage1_arrays(cfg, ds, "train", keep=keep)
    trained_on = train_np.pop("index")
    RunDir.of(run_dir).write_proposer({"oof": cfg.proposer.oof, "trained_on": trained_on.tolist(),
                                       "train_fraction": cfg.data.train_fraction,
                                       "train_subset_seed": cfg.data.train_subset_seed})
    val = None if val_np is None or not len(val_np["rgb64"]) else {k: v for k, v in val_np.items() if k != "index"}
    last, stopper, steps = stage1.fit(cfg, train_np, run_dir, val_np=val, pad_to=len(train_indices(cfg, ds)),
                               resume=resume, progress=progress, mesh=distributed.training_mesh(), label=label)
    final = {"stage": 1, "steps": steps, "trained_on": int(len(trained_on)),
             "train_fraction": cfg.data.train_fraction, "train_scenes": int(len(train_indices(cfg, ds)))}
    proposer = _proposer_params(cfg, run_dir, last["frozen"], distributed.to_host(last["train"]))
    if stopper.best_step is not None and stopper.patience > 0:
        final["best_step"] = stopper.best_step
    if val is not None:
        final["val_trace_mse"] = stage1.val_mse(proposer, cfg, val, has_pose=False)
        final["val_trace_mse_goal_pose"] = stage1.val_mse(proposer, cfg, val, has_pose=True)
    RunDir.of(run_dir).write_final(final)
    return final


def _proposer_params(cfg: ExperimentConfig, run_dir: Path, frozen: dict, last_train: dict) -> dict:
    """The proposer of a stage-1 run dir: its best evaluation (RUN1/best/, with early stopping) or the
    last step's params."""
    best = Path(run_dir) / "best"
    if cfg.tracer.early_stop_patience > 0 and checkpoint.latest_step(best) is not None:
        restored, _ = checkpoint.restore(best, {"train": last_train})
        return {"frozen": frozen, "train": restored["train"]}
    return {"frozen": frozen, "train": last_train}


def load_stage1(cfg: ExperimentConfig, stage1_dir) -> dict:
    """The VL-Tracer params of a stage-1 run dir (its best or latest checkpoint) with the frozen backbone."""
    stage1_dir = Path(stage1_dir)
    ckpt_dir = stage1_dir / "ckpt"
    if checkpoint.latest_step(ckpt_dir) is None:
        raise FileNotFoundError(f"proposer: no stage-1 checkpoint in {ckpt_dir}; run `ctjax train ... --stage 1` first")
    frozen, state = stage1.init_state(cfg, jax.random.key(cfg.train.seed))
    tree, _ = checkpoint.restore(ckpt_dir, stage1.ckpt_tree(state))
    return _proposer_params(cfg, stage1_dir, frozen, tree["train"])


def trained_on(stage1_dir) -> np.ndarray | None:
    """The dataset indices a stage-1 run dir's proposer was trained on (None for runs before 2026-12-17)."""
    record = RunDir.of(stage1_dir).read_proposer()
    return None if record is None else np.asarray(record["trained_on"], np.int64)


# ------------------------------------------------------------------------------------------ proposers
#: ``source`` codes of ``compute_t_init``: which proposer made a sample's T_init (>= 0: fold proposer k)
SOURCE_MAIN, SOURCE_FIXED = -1, -2


def compute_t_init(cfg: ExperimentConfig, ds, *, stage1_dir=None, tracer_params=None) -> tuple[np.ndarray, np.ndarray]:
    """(T_init [M, N, 2], source int [M]) for every sample of the dataset, from the configured proposer.

    ``source`` names the proposer of each row: ``SOURCE_MAIN`` (the stage-1 run's deployed proposer),
    ``k >= 0`` (its fold proposer ``fold_k``, for the training samples of part k under ``proposer.oof =
    "crossfit"``) or ``SOURCE_FIXED`` (a proposer that learns nothing: "straight" or "file")."""
    n = cfg.data.num_waypoints
    gxy = goal_xy(ds, None)
    kind = cfg.proposer.kind
    fixed = np.full((len(ds),), SOURCE_FIXED, np.int64)
    if kind == "straight":
        return np.asarray(conventions.straight_line(gxy, n, cfg.data.image_size)), fixed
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
        return t, fixed
    params = tracer_params if tracer_params is not None else load_stage1(cfg, stage1_dir)
    texts = [m["instruction"] for m in ds.meta(None)]
    ids, mask = stage1.tokenize_instructions(cfg, texts)
    data = {"rgb64": tracer_images(cfg, ds, None), "input_ids": ids, "text_mask": mask, "goal_xy": gxy}
    pose = cfg.tracer.use_goal_pose
    source = np.full((len(ds),), SOURCE_MAIN, np.int64)
    if cfg.proposer.oof != "crossfit":
        return stage1.predict_tinit(params, cfg, data, has_text=True, has_pose=pose), source
    if stage1_dir is None:
        raise ValueError("proposer.oof = 'crossfit' needs the stage-1 run directory (its fold_k proposers), "
                         "not only the proposer's params")
    t = np.zeros((len(ds), cfg.data.num_waypoints, 2), np.float32)
    train_idx = train_indices(cfg, ds)
    rest = np.setdiff1d(np.arange(len(ds)), train_idx)  # val / test (and unused train scenes): the deployed one
    if len(rest):
        t[rest] = stage1.predict_tinit(params, cfg, {key: v[rest] for key, v in data.items()}, has_text=True,
                                             has_pose=pose)
    for k, part in enumerate(proposer_parts(cfg, train_idx)):  # the fold proposer that never saw it
        fold_dir = Path(stage1_dir) / f"fold_{k}"
        if checkpoint.latest_step(fold_dir / "ckpt") is None:
            raise FileNotFoundError(
                f"--stage1 {stage1_dir}: no fold proposer {fold_dir.name}/ (proposer.oof = 'crossfit', "
                f"folds = {cfg.proposer.folds}); train stage 1 with this config, or set proposer.oof = 'none'")
        fold = load_stage1(cfg, fold_dir)
        sub = {key: v[part] for key, v in data.items()}
        t[part] = stage1.predict_tinit(fold, cfg, sub, has_text=True, has_pose=pose)
        source[part] = k
    return t, source


def check_out_of_fold(cfg: ExperimentConfig, ds, stage1_dir, source: np.ndarray, train_rows: np.ndarray) -> None:
    """Refuse stage-2 training rows whose T_init comes from a proposer trained on that sample."""
    if stage1_dir is None or cfg.proposer.oof == "none" or cfg.proposer.kind != "vl_tracer":
        return
    seen = {SOURCE_MAIN: trained_on(stage1_dir)}
    for k in np.unique(source[train_rows]):
        if k >= 0:
            seen[int(k)] = trained_on(Path(stage1_dir) / f"fold_{int(k)}")
    for k, idx in seen.items():
        if idx is None:
            raise ValueError(f"--stage1 {stage1_dir}: a proposer without proposer.json (made before out-of-fold "
                             "T_init); retrain stage 1, or set proposer.oof = 'none'")
        rows = train_rows[source[train_rows] == k]
        leak = np.intersect1d(rows, idx)
        if leak.size:
            name = "the main proposer" if k == SOURCE_MAIN else f"fold_{k}"
            raise ValueError(f"out-of-fold T_init: {leak.size} stage-2 training samples (e.g. {leak[:5].tolist()}) "
                             f"have T_init from {name} of {stage1_dir}, which was trained on them; was stage 1 "
                             "trained with another proposer.oof / folds / fold_seed?")


#: data.label_source -> (trace layer, status layer) of the stage-2 targets
STAGE2_TARGETS = {"rrt": ("ref_traces", "label_status"), "grid": ("grid_traces", "grid_status")}


def stage2_train_rows(cfg: ExperimentConfig, ds) -> np.ndarray:
    """Dataset indices stage 2 trains on: the training scenes (``train_indices``), less the proposer's part
    under "split"."""
    idx = train_indices(cfg, ds)
    if cfg.proposer.oof == "split" and cfg.proposer.kind == "vl_tracer":
        return proposer_parts(cfg, idx)[1]
    return idx


def _stage2_data(cfg: ExperimentConfig, ds, split: str, t_init_all: np.ndarray, keep=None):
    idx = ds.split_indices(split)
    if len(idx) == 0:
        return None
    traces, status = STAGE2_TARGETS[cfg.data.label_source]
    a = ds.arrays(["rgb64", traces, "cost_maps", status], split)
    valid = ~np.isin(a[status], _BAD_STATUS)
    if keep is not None:
        valid &= np.isin(idx, keep)[:, None]
    if not valid.any():
        return None
    ref = np.where(valid[..., None, None], a[traces], 0.0).astype(np.float32)
    return stage2.make_train_data(a["rgb64"], t_init_all[idx], ref, a["cost_maps"].astype(np.float32), valid)


def load_stage2_data(cfg: ExperimentConfig, data_dir_or_ds, stage1_dir=None, *, tracer_params=None, cache=None,
                     write_cache=None):
    """(train, val) ``TrainData`` of a labeled dataset with T_init from the configured proposer.

    ``cache``: read T_init from this .npz when it exists; ``write_cache``: store the computed T_init
    there (atomically). ``val`` is None when the split has no labeled pair."""
    ds = _open(data_dir_or_ds) if isinstance(data_dir_or_ds, (str, Path)) else data_dir_or_ds
    _require_labels(ds, getattr(ds, "root", data_dir_or_ds))
    check_data(cfg, ds)  # data.image_size and data.embodiments against the dataset and its labels
    stage1_dir = stage1_dir or (cfg.proposer.path or None)
    if cache is not None and Path(cache).is_file():
        t_init, source = read_t_init(cache)
        source = np.full((len(ds),), SOURCE_MAIN, np.int64) if source is None else source
    else:
        t_init, source = compute_t_init(cfg, ds, stage1_dir=stage1_dir, tracer_params=tracer_params)
        if write_cache is not None:
            write_t_init(write_cache, t_init, source)
    rows = stage2_train_rows(cfg, ds)
    check_out_of_fold(cfg, ds, stage1_dir, source, rows)
    data = _stage2_data(cfg, ds, "train", t_init, keep=rows)
    if data is None:
        raise ValueError(f"--data {getattr(ds, 'root', '')}: the train split has no labeled (sample, embodiment) pair")
    return data, _stage2_data(cfg, ds, "val", t_init)


# ------------------------------------------------------------------------------ stage 2 under several processes
def _read_rows(ds, names, rows) -> dict[str, np.ndarray]:
    """Arrays ``names`` of the dataset rows ``rows`` (sorted global sample indices) only: the shards that
    hold other rows are not read (``Dataset.arrays`` on a split made of these rows)."""
    view = copy.copy(ds)
    view.manifest = {**ds.manifest, "splits": {"_rows": [int(i) for i in rows]}}
    return view.arrays(names, "_rows")


def load_stage2_for_hosts(cfg, ds, mesh, stage1_dir=None, *, tracer_params=None, cache=None, write_cache=None):
    """``load_stage2_data`` under several processes: (train, val) global sample-sharded
    ``TrainData`` of which each process has read only its own rows.

    T_init (small: [M, N, 2]) is made once, by process 0 (the proposer pass, or ``cache`` when it exists,
    written to ``write_cache``), and broadcast; the training rows and the out-of-fold check are those of
    the one-process loader."""
    stage1_dir = stage1_dir or (cfg.proposer.path or None)
    m, n = len(ds), cfg.data.num_waypoints
    t_init, source = np.zeros((m, n, 2), np.float32), np.full((m,), -1, np.int64)
    if distributed.is_main_process():
        if cache is not None and Path(cache).is_file():
            t_init, stored = read_t_init(cache)
            t_init, source = np.asarray(t_init, np.float32), (source if stored is None else np.asarray(stored, np.int64))
        else:
            out = compute_t_init(cfg, ds, stage1_dir=stage1_dir, tracer_params=tracer_params)
            t_init, source = (out if isinstance(out, tuple) else (out, source))
            t_init, source = np.asarray(t_init, np.float32), np.asarray(source, np.int64)
            if write_cache is not None:
                write_t_init(write_cache, t_init, source)
        if t_init.shape != (m, n, 2):
            raise ValueError(f"T_init: expected shape [{m}, {n}, 2], got {t_init.shape} (stale {cache}?)")
    t_init, source = distributed.broadcast_from_main((t_init, source))
    keep = stage2_train_rows(cfg, ds)
    check_out_of_fold(cfg, ds, stage1_dir, source, keep)
    data = load_stage2_sharded(cfg, ds, mesh, t_init, "train", keep=keep)
    if data is None:
        raise ValueError(f"--data {getattr(ds, 'root', '')}: the train split has no labeled (sample, embodiment) pair")
    return data, load_stage2_sharded(cfg, ds, mesh, t_init, "val")


def load_stage2_sharded(cfg, ds, mesh, t_init_all: np.ndarray, split: str, keep=None):
    """Global sample-sharded stage-2 ``TrainData`` of ``split`` in which this process has read only its
    own rows (``host_sample_range`` of the split) of the images, cost maps and reference traces.

    The result is the array ``_stage2_data`` builds in one process (same rows in the same order,
    the same ``pairs``; zero padding beyond the split), so training on it is the single-process training.
    ``t_init_all`` [M, N, 2] is the proposer's T_init of every sample (small); ``keep``: only these dataset
    indices train. Returns None where the split has no labeled pair (as ``_stage2_data``)."""
    idx = ds.split_indices(split)
    if len(idx) == 0:
        return None
    traces, status = STAGE2_TARGETS[cfg.data.label_source]
    st = ds.arrays([status], split)[status]  # [M_split, E] int8: every process reads all (small)
    valid = ~np.isin(st, _BAD_STATUS)
    if keep is not None:  # only these dataset indices train (stage2_train_rows)
        valid &= np.isin(idx, keep)[:, None]
    if not valid.any():
        return None
    pairs = np.argwhere(valid).astype(np.int32)
    lo, hi = distributed.host_sample_range(len(idx), multiple=len(mesh.local_devices))
    rows = idx[lo:min(hi, len(idx))]
    if len(rows):
        a = _read_rows(ds, ["rgb64", traces, "cost_maps"], rows)
    else:  # this process holds padding only
        a = {k: v[:0] for k, v in _read_rows(ds, ["rgb64", traces, "cost_maps"], idx[:1]).items()}
    v = valid[lo:lo + len(rows)]
    ref = np.where(v[..., None, None], a[traces], 0.0).astype(np.float32)
    t = np.asarray(t_init_all, np.float32)[rows]
    for name, arr in (("t_init", t), ("ref_traces", ref[v])):  # the checks of train.make_train_data
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"training data ({split}, rows {lo}:{lo + len(rows)}): {name} contains NaN or Inf")
        if np.any(np.abs(arr) > 1):
            raise ValueError(f"training data ({split}, rows {lo}:{lo + len(rows)}): {name} has values outside [-1, 1]")
    local = {"rgb": a["rgb64"].astype(np.uint8), "t_init": t, "ref_traces": ref,
             "cost_maps": a["cost_maps"].astype(np.float32)}
    return stage2.TrainData(*distributed.global_sample_arrays(local, pairs, mesh, len(idx)))


# --------------------------------------------------------------------------------------------- stage 2
def run_stage2(cfg: ExperimentConfig, data_dir, run_dir, *, stage1_dir=None, resume: bool = True,
               progress: bool = True, tracer_params=None) -> dict:
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ds = _open(data_dir)
    _require_labels(ds, data_dir)
    check_data(cfg, ds)  # before the proposer loads (load_stage2_data checks again; the multi-host path does not)
    stage1_dir = stage1_dir or (cfg.proposer.path or None)
    if cfg.proposer.kind == "vl_tracer" and tracer_params is None:
        if stage1_dir is None:
            raise ValueError("stage 2 with proposer.kind = 'vl_tracer' needs --stage1 RUN1 (or proposer.path)")
        tracer_params = load_stage1(cfg, stage1_dir)
    mesh = distributed.training_mesh()  # every device of every process (docs/scaling.md); None: one device
    if mesh is not None and distributed.multi_process():  # each process reads only its own rows
        data, val = load_stage2_for_hosts(cfg, ds, mesh, stage1_dir, tracer_params=tracer_params,
                                                      cache=run_dir / "t_init.npz" if resume else None,
                                                      write_cache=run_dir / "t_init.npz")
    else:
        data, val = load_stage2_data(cfg, ds, stage1_dir, tracer_params=tracer_params,
                                     cache=run_dir / "t_init.npz" if resume else None, write_cache=run_dir / "t_init.npz")
    hp = stage2.hparams_from_config(cfg)
    best_step = None
    if cfg.use_adapter:
        state = stage2.fit(cfg, data, run_dir, val_data=val, resume=resume, progress=progress, mesh=mesh,
                          shard_samples=mesh is not None and distributed.multi_process())
        params, best_step = stage2.model_params(cfg, run_dir, state)
        if distributed.multi_process():  # process 0's model (RUN/best/ may exist on its host only)
            params, hp = distributed.put_replicated((params, hp), mesh)
    else:  # ablation "w/o CE-Adapter": the model is VL-Tracer alone (adapter weights kept for the format)
        RunDir.of(run_dir).write_config(cfg)
        params = stage2.init_state(cfg, jax.random.key(cfg.train.seed)).params
    if jax.process_index() == 0:
        export.save_model(run_dir / "model", cfg, distributed.to_host(params),
                          tracer_params if cfg.proposer.kind == "vl_tracer" else None)
    final = {"stage": 2, "name": cfg.name, "train_fraction": cfg.data.train_fraction,
             "train_scenes": int(len(stage2_train_rows(cfg, ds)))}
    if best_step is not None:
        final["best_step"] = best_step
    if val is not None:
        if cfg.use_adapter:
            ev = stage2.make_eval(cfg)(params, hp, val)
        else:
            t = np.asarray(val.t_init)[np.asarray(val.pairs)[:, 0]]
            r = np.asarray(val.ref_traces)[np.asarray(val.pairs)[:, 0], np.asarray(val.pairs)[:, 1]]
            ev = {"trace": float(np.mean(np.sum((t - r) ** 2, -1))), "init_trace": float(np.mean(np.sum((t - r) ** 2, -1)))}
        final.update({f"val_{k}": float(v) for k, v in ev.items()})
    if jax.process_index() == 0:
        RunDir.of(run_dir).write_final(final)
    return final


#: the files a run directory holds beside ckpt/, best/ and model/ (each a regular file or absent)
RUN_FILES = (rundir.CONFIG, rundir.FINAL_METRICS, rundir.PROPOSER, "metrics.jsonl", "run.rrd")


def train_from_config(cfg: ExperimentConfig, data_dir, run_dir, stage: int = 2, resume: bool = True,
                      stage1_dir=None, progress: bool = True) -> dict:
    """Train one stage of one experiment; returns its final (validation) metrics. One trainer per run
    directory (``safeio.writer_lock``, held by the writing process 0): a second one on the same ``run_dir``
    raises LockedError naming the first one's PID."""
    if stage not in (1, 2):
        raise ValueError(f"--stage: expected 1 or 2, got {stage}")
    if Path(run_dir).exists() and not Path(run_dir).is_dir():
        raise NotADirectoryError(f"--out {run_dir}: exists and is not a folder; expected a run directory")
    with safeio.writer_lock(run_dir, "this run directory", enabled=jax.process_index() == 0):
        for sub in ("ckpt", "best", "model"):  # temporary files of a killed or failed earlier run
            checkpoint.remove_stale_temps(Path(run_dir) / sub)
        for name in RUN_FILES:  # a device, FIFO or folder in place of an output: one line, not a hang
            safeio.check_target(Path(run_dir) / name, f"run file {name}")
        if stage == 1:
            return run_stage1(cfg, data_dir, run_dir, resume=resume, progress=progress)
        return run_stage2(cfg, data_dir, run_dir, stage1_dir=stage1_dir, resume=resume, progress=progress)
