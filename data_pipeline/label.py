"""`ctjax label --data DIR`: CE-RRT* labels for a whole dataset (layer "labels", docs/architecture.md).

Per sample (render resolution R, start_px / goal_px in pixels [x, y]) and per embodiment e (ctjax order):
  cost_maps       f32[n, E, 64, 64]  C_e (data_pipeline.costmap, eqs. 8-12) at R, area-resampled to 64x64
                                     (cv2.INTER_AREA)
  ref_traces      f32[n, E, N, 2]    CE-RRT* trace T_e* on C_e at R, normalised to [-1, 1]; zeros where no path
  label_status    i8[n, E]           planner status (ctjax.conventions: 0 OK, 1 NO_PATH, 2 START_SNAPPED,
                                     3 GOAL_SNAPPED, 4 BOTH_SNAPPED, 5 NO_FREE_SPACE); usable iff not in
                                     conventions.NO_TRACE_STATUS
  ref_cost        f32[n, E]          J of the raw RRT* path (eq. 13) on C_e at R; -1 where no path
  agnostic_traces f32[n, N, 2]       RRT* trace on the embodiment-agnostic cost (hard obstacles only)
  agnostic_status i8[n]
  grid_traces     f32[n, E, N, 2]    optimal 8-connected grid trace on C_e at R (second GT); zeros where none
  grid_status     i8[n, E]           its status (same codes)
  grid_cost       f32[n, E]          its J; -1 where none

Plan seeds are (seed, sample index), the same for every embodiment and the agnostic slot (common random
numbers): two embodiments whose cost maps are equal get the same plan, so differences between a sample's
reference traces come from its cost maps, not from planner noise, which CE-Adapter would otherwise have to
learn as embodiment signal. Labels do not depend on the number of workers, the batch size or the
chunking. Work is split into chunks of samples, run in worker processes (spawn), and a shard's layer is
written (atomically, by the main process) once all its chunks are back. Shards whose labels layer is already complete are skipped (resume); ``--force``
relabels them.

The dataset is read only through ``data_pipeline.dataset.open`` (manifest schema and counts, shard names
inside the folder, file sizes; the main process checks each shard's ``base.npz`` checksum and row counts
before its work is handed out), and the layer is written with ``dataset.write_layer``, which records the
embodiment names of its axis (``layer_attrs.labels.embodiments``). Workers die with the main process
(``worker_lifecycle.die_with_parent``) and never write.
"""

from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ctjax import console, safeio
from ctjax.embodiments import EMBODIMENTS
from ctjax.errors import UserError
from data_pipeline import costmap as cm
from data_pipeline import dataset as D
from data_pipeline import merge as MG
from data_pipeline import rrt_star as rs
from data_pipeline import worker_lifecycle as WL
from data_pipeline.grid_planner import grid_plan

LAYER = "labels"
TRAIN_RES = 64
AGNOSTIC_SLOT = len(EMBODIMENTS)
#: the most RRT* iterations per plan (the paper uses 10,000; memory grows with iterations x batch)
MAX_ITERATIONS = 1_000_000
LABEL_KEYS = ("cost_maps", "ref_traces", "label_status", "ref_cost", "agnostic_traces", "agnostic_status",
              "grid_traces", "grid_status", "grid_cost")


# ----------------------------------------------------------------------------------------------------
# Labeling of arrays (no I/O)


def label_samples(
    seg_nxRxR: np.ndarray,
    start_px_nx2: np.ndarray,
    goal_px_nx2: np.ndarray,
    index_n: np.ndarray,
    *,
    rrt_config: rs.RRTConfig,
    cost_config: cm.CostConfig,
    seed: int = 0,
    batch: int = 128,
) -> dict[str, np.ndarray]:
    """The labels-layer arrays (module docstring) for n samples."""
    seg = np.asarray(seg_nxRxR)
    if seg.ndim != 3:
        raise ValueError(f"seg: expected [n, R, R] label images, got shape {seg.shape}")
    n, h, w = seg.shape
    E, N = len(EMBODIMENTS), rrt_config.num_points
    slots = list(EMBODIMENTS) + [cm.AGNOSTIC]
    maps = np.empty((n, E + 1, h, w), np.float32)
    for i in range(n):
        for k, e in enumerate(slots):
            maps[i, k] = cm.cost_map(seg[i], e, cost_config)
    jobs = [(i, k) for i in range(n) for k in range(E + 1)]
    results: dict[tuple[int, int], rs.PlanResult] = {}
    starts = np.asarray(start_px_nx2, np.float64)
    goals = np.asarray(goal_px_nx2, np.float64)
    for j0 in range(0, len(jobs), batch):
        part = jobs[j0:j0 + batch]
        res = rs.plan_batch(np.stack([maps[i, k] for i, k in part]), np.stack([starts[i] for i, _ in part]),
                            np.stack([goals[i] for i, _ in part]),
                            seeds=[[seed, int(index_n[i])] for i, _ in part], config=rrt_config)
        results.update(zip(part, res))
    out = {
        "cost_maps": np.empty((n, E, TRAIN_RES, TRAIN_RES), np.float32),
        "ref_traces": np.zeros((n, E, N, 2), np.float32),
        "label_status": np.zeros((n, E), np.int8),
        "ref_cost": np.full((n, E), -1.0, np.float32),
        "agnostic_traces": np.zeros((n, N, 2), np.float32),
        "agnostic_status": np.zeros(n, np.int8),
        "grid_traces": np.zeros((n, E, N, 2), np.float32),
        "grid_status": np.zeros((n, E), np.int8),
        "grid_cost": np.full((n, E), -1.0, np.float32),
    }
    for i in range(n):
        for e in range(E):
            out["cost_maps"][i, e] = (maps[i, e] if (h, w) == (TRAIN_RES, TRAIN_RES) else
                                      cv2.resize(maps[i, e], (TRAIN_RES, TRAIN_RES), interpolation=cv2.INTER_AREA))
            r = results[(i, e)]
            out["label_status"][i, e] = r.status
            if r.ok:
                out["ref_traces"][i, e] = r.trace
                out["ref_cost"][i, e] = r.cost
            g = grid_plan(maps[i, e], starts[i], goals[i], config=rrt_config)
            out["grid_status"][i, e] = g.status
            if g.ok:
                out["grid_traces"][i, e] = g.trace
                out["grid_cost"][i, e] = g.cost
        r = results[(i, AGNOSTIC_SLOT)]
        out["agnostic_status"][i] = r.status
        if r.ok:
            out["agnostic_traces"][i] = r.trace
    return out


# ----------------------------------------------------------------------------------------------------
# Dataset I/O (through data_pipeline.dataset: one validated path)

BASE_KEYS = ("seg", "start_px", "goal_px", "index")


def _load_base(ds: D.Dataset, k: int) -> dict[str, np.ndarray]:
    """The arrays of shard position k that the labeler needs (memory-mapped; checked by `ds`)."""
    arrays = ds.shard_file(k, "base.npz")
    missing = [key for key in BASE_KEYS if key not in arrays]
    if missing:
        raise D.DatasetError(f"{ds.root}: shard {ds.manifest['shards'][k]['name']}: base.npz lacks {missing} "
                             f"(expected {list(BASE_KEYS)})")
    seg = arrays["seg"]
    if seg.ndim != 3 or arrays["start_px"].shape[1:] != (2,) or arrays["goal_px"].shape[1:] != (2,):
        raise D.DatasetError(f"{ds.root}: shard {ds.manifest['shards'][k]['name']}: expected seg [n, R, R], start_px "
                             f"and goal_px [n, 2], got {seg.shape}, {arrays['start_px'].shape}, {arrays['goal_px'].shape}")
    return {key: arrays[key] for key in BASE_KEYS}


def shard_done(ds: D.Dataset, k: int, log=console.silent) -> bool:
    """True if shard position k has a recorded labels layer that passes its checksum, with every key, n rows
    (a damaged one is said through ``log(text, err=True)`` and redone)."""
    rec = ds.manifest["shards"][k]
    if LAYER not in rec["layers"]:
        return False
    try:
        z = ds.shard_file(k, f"{LAYER}.npz")
    except D.DatasetError as e:
        log(f"ctjax label: relabelling {rec['name']}: {e}", err=True)
        return False
    return all(key in z for key in LABEL_KEYS)


def _work(args: tuple) -> tuple[str, int, dict[str, np.ndarray]]:
    root, k, lo, hi, rrt_config, costs_path, seed, batch = args
    ds = D.open(root, verify=False, check_layers=False)  # the main process checked base.npz's checksum
    base = _load_base(ds, k)
    cc = cm.load_cost_config(costs_path)
    arr = label_samples(np.asarray(base["seg"][lo:hi]), np.asarray(base["start_px"][lo:hi]),
                        np.asarray(base["goal_px"][lo:hi]), np.asarray(base["index"][lo:hi]),
                        rrt_config=rrt_config, cost_config=cc, seed=seed, batch=batch)
    return ds.manifest["shards"][k]["name"], lo, arr


def label_dataset(
    root: str | Path,
    *,
    rrt_config: rs.RRTConfig | None = None,
    costs_path: str | Path | None = None,
    workers: int = 1,
    batch: int = 128,
    chunk: int = 24,
    seed: int = 0,
    force: bool = False,
    progress: bool = True,
    shards: tuple[int, int] | None = None,
    log=console.silent,
) -> dict[str, Any]:
    """Label every shard that lacks a complete labels layer; returns a summary (shards, samples, seconds).

    ``shards = (start, stop)``: only those shard indices, one part of several (data_pipeline/merge.py).
    One labeler per dataset (``safeio.writer_lock``; parts on disjoint ``shards`` share it): a second one
    exits with an error naming the first one's PID. ``log(text, err=False)`` gets what the labeler has to
    say (a damaged labels layer redone, a part's merge), on stderr in ``ctjax label``."""
    root = Path(root)
    if not root.is_dir():
        D.read_manifest(root)  # the reader's own message for a missing or wrong --data
    part = None if shards is None else f"label-{shards[0]}-{shards[1]}"
    with safeio.writer_lock(root, "this dataset", part=part):
        return _label_locked(root, rrt_config=rrt_config, costs_path=costs_path, workers=workers, batch=batch,
                             chunk=chunk, seed=seed, force=force, progress=progress, shards=shards, log=log)


def _label_locked(root: Path, *, rrt_config, costs_path, workers, batch, chunk, seed, force, progress, shards,
                  log):
    cc = cm.load_cost_config(costs_path)
    rrt_config = rs.config_from_costs(cc) if rrt_config is None else rrt_config
    if (rrt_config.c_obs, rrt_config.c_max) != (cc.params.c_obs, cc.params.clip[1]):
        raise ValueError(f"rrt_config: c_obs/c_max {rrt_config.c_obs}/{rrt_config.c_max} differ from the cost "
                         f"config's c_obs/clip[1] {cc.params.c_obs}/{cc.params.clip[1]}")
    for name, v in (("workers", workers), ("batch", batch), ("chunk", chunk)):
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
    with D.locked(root):  # .manifest.json.PID.tmp of a killed process (every live writer writes under this lock)
        safeio.remove_stale_temps(root)
    ds = D.open(root, check_layers=False)  # a damaged labels layer is redone, not a reason to stop
    m = ds.manifest
    todo_k = [k for k in range(len(m["shards"])) if force or not shard_done(ds, k, log)]
    if shards is not None:  # one of several parts (data_pipeline/merge.py): refused if it overlaps another
        if not (0 <= shards[0] < shards[1] <= len(m["shards"])):
            raise ValueError(f"--shards: expected START:STOP with 0 <= START < STOP <= {len(m['shards'])}, "
                             f"got {shards[0]}:{shards[1]}")
        todo_k = [k for k in todo_k if shards[0] <= k < shards[1]]
        MG.begin_part(root, "label", *shards, {"rrt": dataclasses.asdict(rrt_config), "seed": seed,
                                               "costs": dataclasses.asdict(cc)})
    for k in todo_k:
        _load_base(ds, k)  # checksum and rows of base.npz, once, before any work is handed out
        ds.shard_meta(k)  # and a readable meta.json of the shard's samples
    todo = [m["shards"][k] for k in todo_k]
    skipped = len(m["shards"]) - len(todo)
    units = [(str(root), k, lo, min(lo + chunk, m["shards"][k]["num"]), rrt_config,
              None if costs_path is None else str(costs_path), seed, batch)
             for k in todo_k for lo in range(0, m["shards"][k]["num"], chunk)]
    parts: dict[str, dict[int, dict]] = {s["name"]: {} for s in todo}
    nchunks = {s["name"]: -(-s["num"] // chunk) for s in todo}
    t0 = time.perf_counter()
    bar = console.bar(total=sum(s["num"] for s in todo), unit="sample", desc="ctjax label", enabled=progress)

    def collect(shard: str, lo: int, arr: dict) -> None:
        parts[shard][lo] = arr
        bar.update(len(arr["label_status"]))
        if len(parts[shard]) == nchunks[shard]:
            los = sorted(parts[shard])
            full = {k: np.concatenate([parts[shard][l][k] for l in los]) for k in LABEL_KEYS}
            D.write_layer(root, shard, LAYER, full, attrs={"embodiments": list(EMBODIMENTS)})
            del parts[shard]

    if workers == 1 or len(units) <= 1:
        for u in units:
            collect(*_work(u))
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                                 initializer=WL.die_with_parent, initargs=(os.getpid(),)) as ex:
            for fut in as_completed([ex.submit(_work, u) for u in units]):
                collect(*fut.result())
    bar.close()
    if shards is not None:  # the last part to finish checks every part and merges
        MG.end_part(root, "label", *shards)
        MG.after_part(root, "label", progress, log=log)
    return {"shards_labeled": len(todo), "shards_skipped": skipped,
            "samples": sum(s["num"] for s in todo), "seconds": time.perf_counter() - t0}


def planner_config(preset: str = "paper", *, iterations: int | None = None, early_stop: int | None = None,
                   costs: str | Path | None = None) -> rs.RRTConfig:
    """The CE-RRT* config of ``ctjax label``: a preset of ``rrt_star.PRESETS`` with optional overrides of its
    iterations and early-stopping patience, tied to the cost config ``costs`` (default
    data_pipeline/costs.toml) for C_obs and C_max."""
    if preset not in rs.PRESETS:
        raise UserError(f"--preset: expected one of {sorted(rs.PRESETS)}, got {preset!r}")
    over = {}
    if iterations is not None:
        if not isinstance(iterations, int) or not 1 <= iterations <= MAX_ITERATIONS:
            raise UserError(f"--iterations: expected an integer in 1..{MAX_ITERATIONS} (the paper uses 10000), "
                            f"got {iterations!r}")
        over["iterations"] = iterations
    if early_stop is not None:
        over["early_stop"] = early_stop
    if costs is not None and not Path(costs).is_file():
        raise UserError(f"--costs: {costs} is not a file; expected a cost config TOML "
                        f"(like data_pipeline/costs.toml)")
    try:
        cc = cm.load_cost_config(costs)
    except (ValueError, RecursionError) as e:  # TOML syntax (tomllib names no file), nesting or a bad value
        raise UserError(f"--costs {costs or cm.DEFAULT_COSTS_TOML}: {str(e)[:300] or 'nested too deeply'}") from e
    return rs.config_from_costs(cc, base=dataclasses.replace(rs.PRESETS[preset], **over))
