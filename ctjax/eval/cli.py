"""`ctjax eval`: the synthetic NaviTrace-style benchmark, closed-loop SR/SPL/STT, and scoring of real
NaviTrace prediction files.

    ctjax eval RUN --data DIR [--split test]            # table for every method, Markdown + JSON + PNG
    ctjax eval --baselines-only --data DIR              # straight line and planner reference only
    ctjax eval --navitrace-predictions P.tsv --navitrace-data validation.parquet

The seam between the benchmark and the models is ``evaluate_methods(dataset_split, methods)``: a method
maps a batch (a dict, below) to pixel traces ``[B, E, N, 2]`` at the resolution of ``batch["seg"]``
(``[x, y] = [col, row]``, centres at half-integers). Batch keys: ``rgb u8[B,R,R,3]``, ``rgb64``,
``instruction list[str]``, ``goal_px f32[B,2]``, ``start_px f32[B,2]`` (pixels at R), ``seg u8[B,R,R]``,
``categories list[list[str]]``, the ground truths ``ref_traces f32[B,E,N,2]`` and ``grid_traces
f32[B,E,N,2]`` (normalised [-1,1], NaN where absent), ``cost_maps f32[B,E,64,64]`` (the labeler's, or
``data_pipeline.costmap.cost_maps(seg64)`` for unlabeled samples) and whatever else the samples carry
(``seg64``, ``t_init``, ``label_status``, camera fields).

Ground truths scored against (the issue's "labeler, and an optimal grid planner as a second GT"), in this
order: the labeler's trace (``ref_traces[e]`` unless ``label_status[e]`` is 1 "no path" or 5 "no free
space", or the trace is not finite), then the optimal 8-connected grid path of
``data_pipeline.grid_planner`` on the embodiment's cost map (``grid_reference_traces``). A (sample,
embodiment) with neither is skipped and counted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ctjax.embodiments import EMBODIMENTS, embodiment_id, navitrace_name
from ctjax.eval import closed_loop, navitrace, tables

BatchMethod = Callable[[dict], np.ndarray]
NO_PATH, NO_FREE_SPACE = 1, 5  # label_status codes without a trace (data_pipeline.rrt_star)
NO_TRACE_STATUS = (NO_PATH, NO_FREE_SPACE)
N_POINTS = 8

STRAIGHT = "straight line"
PLANNER = "planner reference"
CLOSED_LOOP_DEFAULT = ("VL-Tracer (CrossTracer w/o CE-Adapter)", "CrossTracer")


# ---------------------------------------------------------------- coordinates


def to_pixels(traces: np.ndarray, width: int, height: int) -> np.ndarray:
    """Normalised [-1,1] traces to pixels: ``u = (x+1)/2*W``, ``v = (y+1)/2*H``."""
    t = np.asarray(traces, dtype=np.float64)
    return np.stack([(t[..., 0] + 1.0) / 2.0 * width, (t[..., 1] + 1.0) / 2.0 * height], axis=-1)


def to_normalised(px: np.ndarray, width: int, height: int) -> np.ndarray:
    p = np.asarray(px, dtype=np.float64)
    return np.stack([p[..., 0] / width * 2.0 - 1.0, p[..., 1] / height * 2.0 - 1.0], axis=-1)


def resample_polyline(points: np.ndarray, n: int) -> np.ndarray:
    """``n`` points evenly spaced by arc length along a polyline, endpoints kept."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 1:
        return np.repeat(p, n, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    if cum[-1] == 0:
        return np.repeat(p[:1], n, axis=0)
    t = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(t, cum, p[:, 0]), np.interp(t, cum, p[:, 1])], axis=-1)


# ---------------------------------------------------------------- built-in methods


def straight_line(batch: Mapping, n_points: int = N_POINTS) -> np.ndarray:
    """Straight line from the start pixel to the goal pixel, the same for every embodiment."""
    start = np.asarray(batch["start_px"], dtype=np.float64)
    goal = np.asarray(batch["goal_px"], dtype=np.float64)
    t = np.linspace(0.0, 1.0, n_points)[None, :, None]
    line = start[:, None, :] + t * (goal - start)[:, None, :]  # [B, N, 2]
    e = np.asarray(batch["ref_traces"]).shape[1] if "ref_traces" in batch else len(EMBODIMENTS)
    return np.repeat(line[:, None], e, axis=1)


def planner_reference(batch: Mapping) -> np.ndarray:
    """The labels themselves (the benchmark's upper bound): the labeler's reference traces in pixels, the
    grid planner's trace where the labeler found no path (``label_status`` 1 or 5) or gave NaN."""
    h, w = np.asarray(batch["seg"]).shape[1:3]
    ref = np.array(batch["ref_traces"], dtype=np.float64)
    bad = ~np.isfinite(ref).all(axis=(-1, -2))
    if batch.get("label_status") is not None:
        bad |= np.isin(np.asarray(batch["label_status"]), NO_TRACE_STATUS)
    if batch.get("grid_traces") is not None:
        grid = np.asarray(batch["grid_traces"], dtype=np.float64)
        ref[bad] = grid[bad]
    return to_pixels(ref, w, h)


BUILTIN_METHODS: dict[str, BatchMethod] = {STRAIGHT: straight_line, PLANNER: planner_reference}


VL_TRACER, CROSSTRACER, CROSSTRACER_GOAL = tables.PAPER_METHODS[1:4]


def methods_from_model(model, *, predict_fn: Callable | None = None) -> dict[str, BatchMethod]:
    """The paper's three model rows from one loaded CrossTracer model (``ctjax.inference``):

    * "CrossTracer": instruction only, CE-Adapter's traces ``trace_px`` for the four embodiments;
    * "VL-Tracer (CrossTracer w/o CE-Adapter)": the same call's ``t_init_px``, one trace for all embodiments;
    * "CrossTracer w/ goal pose": instruction and goal pixel.

    ``predict_fn(model, images, instructions, goal_px=None, embodiments=None) -> {"trace_px" [B,K,N,2],
    "t_init_px" [B,N,2]}`` defaults to ``ctjax.inference.predict``. A model with the straight-line proposer
    (no VL-Tracer) needs a goal, so it gives the goal-pose row only.
    """
    if predict_fn is None:
        from ctjax.inference import predict as predict_fn
    names = list(EMBODIMENTS)
    cache: list = [None, None, None]  # (batch, with_goal, result); holding the batch keeps its identity

    def call(batch, with_goal: bool) -> dict:
        if cache[0] is not batch or cache[1] != with_goal:
            goals = [np.asarray(g, np.float64) for g in batch["goal_px"]] if with_goal else None
            cache[:] = [batch, with_goal, predict_fn(model, [np.asarray(im) for im in batch["rgb"]],
                                                     list(batch["instruction"]), goal_px=goals, embodiments=names)]
        return cache[2]

    def crosstracer(batch):
        return np.asarray(call(batch, False)["trace_px"])

    def vl_tracer(batch):
        t = np.asarray(call(batch, False)["t_init_px"])
        return np.repeat(t[:, None], len(names), axis=1)

    def with_goal(batch):
        return np.asarray(call(batch, True)["trace_px"])

    if getattr(model, "proposer", None) == "straight":
        return {CROSSTRACER_GOAL: with_goal}
    return {VL_TRACER: vl_tracer, CROSSTRACER: crosstracer, CROSSTRACER_GOAL: with_goal}


def load_model_methods(run_dir: str | os.PathLike) -> dict[str, BatchMethod]:
    """The trained methods of a run: VL-Tracer (CrossTracer w/o CE-Adapter), CrossTracer and CrossTracer
    with goal pose.

    Contract with ``ctjax.predict`` (imported lazily), first match wins:
    ``ctjax.predict.eval_methods(run_dir)`` returning ``{method name: callable(batch) -> pixel traces
    [B, E, N, 2]}`` (names of ``tables.PAPER_METHODS``, batch as in this module's docstring);
    ``ctjax.predict.load_model(run_dir)`` returning a model for ``methods_from_model``; otherwise the model
    ``ctjax predict`` itself loads, ``ctjax.export.load_model(run_dir)`` (``RUN/model`` or a model
    directory), through ``methods_from_model``. Raises ``ImportError`` when ``ctjax.predict`` is missing
    and nothing can load the model.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"RUN: {run_dir} is not a run directory (expected the output of `ctjax train`)")
    try:
        import ctjax.predict as predict
    except ImportError as e:
        raise ImportError(
            "load_model_methods: ctjax.predict is not available, so the trained methods (VL-Tracer, CrossTracer, "
            "CrossTracer w/ goal pose) cannot be loaded; run with --baselines-only for the built-in methods"
        ) from e
    hook = getattr(predict, "eval_methods", None)
    loader = getattr(predict, "load_model", None)
    if loader is None:
        try:
            from ctjax.export import load_model as loader
        except ImportError:
            loader = None
    if hook is not None:
        methods = dict(hook(run_dir))
    elif loader is not None:
        methods = methods_from_model(loader(run_dir))
    else:
        raise ImportError(
            "load_model_methods: ctjax.predict has neither eval_methods(run_dir) -> {name: callable(batch) -> "
            "pixel traces [B, E, N, 2]} nor load_model(run_dir) -> model; see ctjax/eval/cli.py"
        )
    for name, fn in methods.items():
        if not callable(fn):
            raise TypeError(f"ctjax.predict.eval_methods: method {name!r} is not callable")
    return methods


# ---------------------------------------------------------------- ground truths


def _nearest_free(free: np.ndarray, rc: tuple[int, int]) -> tuple[int, int] | None:
    if not free.any():
        return None
    r, c = rc
    if free[r, c]:
        return r, c
    rr, cc = np.nonzero(free)
    k = int(np.argmin((rr - r) ** 2 + (cc - c) ** 2))
    return int(rr[k]), int(cc[k])


def grid_reference_traces(
    sample: Mapping, *, n_points: int = N_POINTS, embodiments: Sequence[int] = range(4)
) -> np.ndarray:
    """Optimal 8-connected grid traces ``[E, N, 2]`` (normalised), NaN rows where no path exists.

    With ``data_pipeline.grid_planner``: its optimal grid path on the CE-RRT* cost J of each embodiment's
    cost map (the labeler's own second GT), the sample's ``cost_maps`` or, for unlabeled samples,
    ``data_pipeline.costmap.cost_maps(seg64)``. Without it: the shortest 8-connected path over each
    embodiment's traversable cells of ``seg64`` (``closed_loop.traversable_grid``); start and goal snapped
    to the nearest traversable cell."""
    cost = sample.get("cost_maps")
    H, W = np.asarray(sample["seg"]).shape[:2]
    try:
        from data_pipeline.grid_planner import grid_plan
    except ImportError:
        grid_plan = None
    if cost is None and grid_plan is not None and sample.get("seg64") is not None:
        try:
            from data_pipeline.costmap import cost_maps as _cost_maps
        except ImportError:
            pass
        else:
            cost = _cost_maps(np.asarray(sample["seg64"]))
    if cost is not None and n_points == N_POINTS:
        if grid_plan is not None:
            cost = np.asarray(cost)
            h, w = cost.shape[-2:]
            scale = np.array([w / W, h / H])
            out = np.full((max(embodiments) + 1, n_points, 2), np.nan)
            for e in embodiments:
                res = grid_plan(cost[e], np.asarray(sample["start_px"], np.float64) * scale,
                                np.asarray(sample["goal_px"], np.float64) * scale)
                if res.trace is not None:
                    out[e] = res.trace
            return out
    seg = sample.get("seg64")
    if seg is None:
        full = np.asarray(sample["seg"])
        step = max(1, full.shape[0] // 64)
        seg = full[step // 2 :: step, step // 2 :: step]
    seg = np.asarray(seg)
    h, w = seg.shape
    start = np.asarray(sample["start_px"], dtype=np.float64) * [w / W, h / H]
    goal = np.asarray(sample["goal_px"], dtype=np.float64) * [w / W, h / H]
    to_rc = lambda p: (int(np.clip(np.floor(p[1]), 0, h - 1)), int(np.clip(np.floor(p[0]), 0, w - 1)))  # noqa: E731
    out = np.full((max(embodiments) + 1 if len(embodiments) else 0, n_points, 2), np.nan)
    for e in embodiments:
        free = closed_loop.traversable_grid(seg, e)
        s, g = _nearest_free(free, to_rc(start)), _nearest_free(free, to_rc(goal))
        if s is None or g is None:
            continue
        path = closed_loop.grid_path(free, s, g)
        if path is None:
            continue
        px = np.stack([path[:, 1] + 0.5, path[:, 0] + 0.5], axis=-1)
        out[e] = to_normalised(resample_polyline(px, n_points), w, h)
    return out


def ground_truths_px(sample: Mapping, e: int, width: int, height: int) -> list[np.ndarray]:
    """The GT pixel traces of one (sample, embodiment), labeler first, grid planner second."""
    gts = []
    ref = sample.get("ref_traces")
    status = sample.get("label_status")
    if ref is not None and (status is None or int(np.asarray(status)[e]) not in NO_TRACE_STATUS):
        t = np.asarray(ref[e], dtype=np.float64)
        if np.isfinite(t).all():
            gts.append(to_pixels(t, width, height))
    grid = sample.get("grid_traces")
    if grid is not None and e < len(grid):
        t = np.asarray(grid[e], dtype=np.float64)
        if np.isfinite(t).all():
            gts.append(to_pixels(t, width, height))
    return gts


# ---------------------------------------------------------------- the runner


def collate(samples: Sequence[Mapping]) -> dict:
    """Stack sample dicts into a batch: arrays stacked, everything else as lists."""
    batch: dict[str, Any] = {}
    for key in samples[0]:
        vals = [s.get(key) for s in samples]
        if all(isinstance(v, np.ndarray) or np.isscalar(v) and not isinstance(v, str) for v in vals):
            try:
                batch[key] = np.stack([np.asarray(v) for v in vals])
                continue
            except ValueError:
                pass
        batch[key] = vals
    return batch


@dataclasses.dataclass
class BenchmarkResult:
    rows: dict[str, list[navitrace.ScoredRow]]  # per method
    table: dict  # tables.build_table(rows)
    predictions: dict[str, np.ndarray]  # per method [S, E, N, 2] pixels at the scoring resolution
    sample_ids: list[str]
    skipped: int  # (sample, embodiment) pairs without any ground truth
    cost_differs: np.ndarray | None = None  # [S, E, E] bool: cost maps of embodiments i, j differ (if known)


def _sample_id(sample: Mapping, i: int) -> str:
    v = sample.get("sample_id", sample.get("index", i))
    return str(int(v)) if isinstance(v, (np.integer, int)) or (isinstance(v, np.ndarray) and v.ndim == 0) else str(v)


def evaluate_methods(
    dataset_split: Sequence[Mapping],
    methods: Mapping[str, BatchMethod],
    *,
    batch_size: int = 16,
    embodiments: Iterable[int | str] = range(len(EMBODIMENTS)),
    grid_gt: bool = True,
    max_samples: int | None = None,
    score_resolution: int | None = None,
    progress: bool = True,
) -> BenchmarkResult:
    """Score every method on every (sample, embodiment) of a split with the NaviTrace scorer.

    dataset_split: anything with ``len`` and integer indexing giving sample dicts (docs/architecture.md).
    methods: ``{name: callable(batch) -> pixel traces [B, E, N, 2]}`` (module docstring).
    score_resolution: score in an S x S frame instead of the render resolution (traces scaled, labels
    upsampled by nearest pixel centre). NaviTrace's normaliser 3234.75 and its 35 px radius are made for its
    ~1000 px images, so at 256 px every score sits near 100; S = 1024 spreads them like the benchmark's.
    ``predictions`` stay in render-resolution pixels.
    """
    from tqdm import tqdm

    emb = [embodiment_id(e) for e in embodiments]
    try:
        from data_pipeline.costmap import cost_maps as _labeler_cost_maps
    except ImportError:
        _labeler_cost_maps = None
    n = len(dataset_split) if max_samples is None else min(len(dataset_split), max_samples)
    if n == 0:
        raise ValueError("dataset_split: no samples to evaluate")
    rows: dict[str, list[navitrace.ScoredRow]] = {m: [] for m in methods}
    preds: dict[str, list[np.ndarray]] = {m: [] for m in methods}
    ids: list[str] = []
    differs: list[np.ndarray | None] = []
    skipped = 0
    bar = tqdm(total=n, desc="benchmark", unit="sample", disable=not progress)
    for lo in range(0, n, batch_size):
        samples = [dict(dataset_split[i]) for i in range(lo, min(n, lo + batch_size))]
        for s in samples:
            for key in ("seg", "start_px", "goal_px"):
                if key not in s:
                    raise KeyError(f"sample {s.get('index', '?')}: missing field {key!r}; see docs/architecture.md")
            if s.get("cost_maps") is None and s.get("seg64") is not None and _labeler_cost_maps is not None:
                s["cost_maps"] = _labeler_cost_maps(np.asarray(s["seg64"]))  # unlabeled: the labeler's C_e
            if grid_gt and s.get("grid_traces") is None:
                s["grid_traces"] = grid_reference_traces(s, embodiments=emb)
            if s.get("grid_traces") is None:
                s["grid_traces"] = np.full((len(EMBODIMENTS), N_POINTS, 2), np.nan)
            if s.get("ref_traces") is None:
                s["ref_traces"] = np.full((len(EMBODIMENTS), N_POINTS, 2), np.nan)
        batch = collate(samples)
        h, w = np.asarray(batch["seg"]).shape[1:3]
        out = {}
        for m, fn in methods.items():
            tr = np.asarray(fn(batch), dtype=np.float64)
            if tr.ndim != 4 or tr.shape[0] != len(samples) or tr.shape[-1] != 2 or tr.shape[1] <= max(emb):
                raise ValueError(f"method {m!r}: returned shape {tr.shape}; expected pixel traces "
                                 f"[B={len(samples)}, E>={max(emb) + 1}, N, 2]")
            out[m] = tr
            preds[m].append(tr)
        sw, sh = (w, h) if score_resolution is None else (int(score_resolution), int(score_resolution))
        for b, s in enumerate(samples):
            sid = _sample_id(s, lo + b)
            ids.append(sid)
            differs.append(_cost_differs(s.get("cost_maps")))
            cats = tuple(navitrace.canonical_category(c) for c in (s.get("categories") or ()))
            mask = np.asarray(s["seg"])
            if (sw, sh) != (w, h):
                rows_ = ((np.arange(sh) + 0.5) * h / sh).astype(np.int64)
                cols_ = ((np.arange(sw) + 0.5) * w / sw).astype(np.int64)
                mask = mask[rows_][:, cols_]
            for e in emb:
                gts = ground_truths_px(s, e, sw, sh)
                if not gts:
                    skipped += 1
                    continue
                for m in methods:
                    pred = out[m][b, e] * [sw / w, sh / h]
                    sc = navitrace.score_sample(pred, gts, mask, e)
                    rows[m].append(navitrace.ScoredRow(sid, navitrace_name(e), cats, sc))
        bar.update(len(samples))
    bar.close()
    table = tables.build_table(rows)
    cost_differs = np.stack(differs) if differs and all(d is not None for d in differs) else None
    return BenchmarkResult(rows, table, {m: np.concatenate(v) for m, v in preds.items()}, ids, skipped, cost_differs)


def _cost_differs(cost_maps, tol: float = 1e-6) -> np.ndarray | None:
    if cost_maps is None:
        return None
    c = np.asarray(cost_maps, dtype=np.float64)
    return np.abs(c[:, None] - c[None, :]).reshape(len(c), len(c), -1).max(-1) > tol


def embodiment_spread(traces_px: np.ndarray, cost_differs: np.ndarray) -> dict:
    """How much a method's traces differ between embodiments, split by whether the pair's cost maps differ.

    traces_px ``[S, E, N, 2]``, cost_differs ``[S, E, E]`` bool. Returns the mean waypoint distance
    (pixels) over embodiment pairs ``i < j`` whose cost maps differ (``"differing_cost"``) and whose cost
    maps are equal (``"equal_cost"``), with the pair counts (pairs with a NaN trace left out). An
    embodiment-aware method shows ``differing_cost > 0``; an embodiment-blind one (straight line,
    VL-Tracer) shows 0 everywhere. This is the benchmark's check that CE-Adapter's traces differ across
    embodiments where their cost maps differ.
    """
    t = np.asarray(traces_px, dtype=np.float64)
    d = np.linalg.norm(t[:, :, None] - t[:, None, :], axis=-1).mean(-1)  # [S, E, E]
    e = t.shape[1]
    iu = np.triu_indices(e, 1)
    dist, diff = d[:, iu[0], iu[1]].ravel(), np.asarray(cost_differs)[:, iu[0], iu[1]].ravel()
    ok = np.isfinite(dist)  # pairs with a missing trace (NaN) are left out
    dist, diff = dist[ok], diff[ok]
    mean = lambda v: float(v.mean()) if v.size else math.nan  # noqa: E731
    return {"differing_cost": mean(dist[diff]), "equal_cost": mean(dist[~diff]),
            "pairs_differing": int(diff.sum()), "pairs_equal": int((~diff).sum())}


# ---------------------------------------------------------------- dataset access


class DiskSplit:
    """Read-only access to one split of a dataset directory in the on-disk layout of docs/architecture.md
    (used when ``data_pipeline.dataset`` is not importable). Arrays are read per shard with
    ``np.load(allow_pickle=False)``; one shard is kept in memory at a time."""

    LAYERS = ("base.npz", "labels.npz", "tinit.npz")

    def __init__(self, root: str | os.PathLike, split: str):
        self.root = Path(root)
        mf = self.root / "manifest.json"
        if not mf.exists():
            raise FileNotFoundError(
                f"--data: {self.root} has no manifest.json; expected a dataset from `ctjax generate`")
        self.manifest = json.loads(mf.read_text())
        self._cache: tuple[int, dict] | None = None
        self.items: list[tuple[int, int]] = []  # (shard number, row)
        wanted = self.manifest.get("splits", {}).get(split)
        if wanted is None:
            known = sorted(self.manifest.get("splits", {}))
            raise ValueError(f"--split: {split!r} not in the manifest's splits {known}")
        wanted = {int(i) for i in wanted}  # global sample positions (shards in manifest order)
        start = 0
        for k, sh in enumerate(self.manifest["shards"]):
            for r in range(int(sh["num"])):
                if start + r in wanted:
                    self.items.append((k, r))
            start += int(sh["num"])

    def _meta(self, k: int) -> list[dict]:
        p = self.root / self.manifest["shards"][k]["name"] / "meta.json"
        if not p.exists():
            return []
        m = json.loads(p.read_text())
        return m["samples"] if isinstance(m, dict) and "samples" in m else m

    def _shard(self, k: int) -> dict:
        if self._cache is None or self._cache[0] != k:
            d = self.root / self.manifest["shards"][k]["name"]
            arrays: dict[str, Any] = {}
            for layer in self.LAYERS:
                if (d / layer).exists():
                    with np.load(d / layer, allow_pickle=False) as z:
                        arrays.update({key: z[key] for key in z.files})
            arrays["_meta"] = self._meta(k)
            self._cache = (k, arrays)
        return self._cache[1]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        k, r = self.items[i]
        sh = self._shard(k)
        out = {key: v[r] for key, v in sh.items() if key != "_meta"}
        if sh["_meta"]:
            out.update(sh["_meta"][r])
        return out


def open_split(data_dir: str | os.PathLike, split: str = "test") -> Sequence[Mapping]:
    """One split of a dataset as a sequence of sample dicts: ``data_pipeline.dataset.open(DIR)`` with its
    ``split_indices(split)`` when importable, else ``DiskSplit``."""
    try:
        from data_pipeline import dataset as dpd
    except ImportError:
        dpd = None
    if dpd is not None and hasattr(dpd, "open"):
        ds = dpd.open(data_dir)
        if hasattr(ds, "split_indices"):
            return SplitView(ds, ds.split_indices(split))
    return DiskSplit(data_dir, split)


class SplitView:
    """The samples of one split of a ``data_pipeline.dataset.Dataset`` (global indices ``indices``)."""

    def __init__(self, dataset, indices):
        self.dataset, self.indices = dataset, [int(i) for i in indices]

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict:
        return self.dataset[self.indices[i]]


# ---------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", nargs="?", help="run directory of `ctjax train` (models to evaluate; outputs go to RUN/eval)")
    p.add_argument("--data", help="synthetic dataset directory (from `ctjax generate` + `ctjax label`)")
    p.add_argument("--split", default="test", help="dataset split to evaluate (default: test)")
    p.add_argument("--out", help="output directory (default: RUN/eval, or ./eval without RUN)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--max-samples", type=int, default=None, help="evaluate at most this many samples")
    p.add_argument("--baselines-only", action="store_true", help="only the straight line and planner reference")
    p.add_argument("--goal-pose-run", default=None, metavar="RUN2",
                   help="take the 'CrossTracer w/ goal pose' row from this run (stage 2 trained on goal-conditioned "
                        "T_init, tracer.use_goal_pose = true) instead of RUN's adapter given the goal")
    p.add_argument("--no-grid-gt", action="store_true", help="score against the labeler's traces only")
    p.add_argument("--score-resolution", type=int, default=None, metavar="S",
                   help="score in an S x S frame (default: the render resolution; 1024 ~ NaviTrace's image scale)")
    p.add_argument("--closed-loop", action="store_true", help="also execute traces: SR / SPL / STT")
    p.add_argument("--closed-loop-methods", default=",".join(CLOSED_LOOP_DEFAULT),
                   help="comma-separated methods for the closed loop (default: VL-Tracer and CrossTracer)")
    p.add_argument("--trials", type=int, default=5, help="closed-loop trials (perturbed starts) per trace")
    p.add_argument("--closed-loop-samples", type=int, default=200, metavar="K",
                   help="closed loop on the first K evaluated samples (default 200)")
    p.add_argument("--camera-convention", default="opencv", choices=("opencv", "mujoco"))
    p.add_argument("--rerun", type=int, default=16, metavar="K",
                   help="record the first K samples in eval.rrd (0: none)")
    p.add_argument("--navitrace-predictions",
                   help="score a NaviTrace prediction TSV instead of the synthetic benchmark")
    p.add_argument("--navitrace-data", help="NaviTrace parquet file or directory (with --navitrace-predictions)")
    p.add_argument("--no-progress", action="store_true")


def _err(msg: str) -> int:
    print(f"ctjax eval: error: {msg}", file=sys.stderr)
    return 2


def _run_navitrace(args, out: Path) -> int:
    if not args.navitrace_data:
        return _err("--navitrace-predictions needs --navitrace-data PARQUET (file or directory)")
    try:
        preds = navitrace.read_predictions(args.navitrace_predictions)
        samples = navitrace.load_navitrace(args.navitrace_data)
    except (OSError, ValueError) as e:
        return _err(str(e))
    scored = navitrace.score_predictions(preds, samples, progress=not args.no_progress)
    name = Path(args.navitrace_predictions).stem
    table = tables.build_table({name: scored})
    from ctjax.eval import figures

    md, js = tables.write_table(table, out, stem="navitrace")  # creates out
    figures.bar_chart(table, out / "navitrace_bars.png")
    with open(out / "navitrace_scores.tsv", "w", encoding="utf-8") as f:
        f.write("sample_id\tembodiment\tscore\n")
        for r in scored:
            f.write(f"{r.sample_id}\t{r.embodiment}\t{'' if math.isnan(r.score) else repr(r.score)}\n")
    print(tables.to_markdown(table))
    print(f"invalid predictions: {table['rows'][0]['invalid']}; wrote {md}, {js}")
    return 0


def _rerun_samples(split, result: BenchmarkResult, k: int) -> list[dict]:
    out = []
    for i in range(min(k, len(result.sample_ids))):
        s = split[i]
        h, w = np.asarray(s["seg"]).shape[:2]
        cost = s.get("cost_maps")
        if cost is None and s.get("seg64") is not None:
            try:
                from data_pipeline.costmap import cost_maps as _cost_maps
            except ImportError:
                pass
            else:
                cost = _cost_maps(np.asarray(s["seg64"]))
        rec = {"image": np.asarray(s["rgb"]), "seg": s["seg"], "cost_maps": cost,
               "predicted": {m: p[i] for m, p in result.predictions.items() if m != PLANNER},
               "sample_id": result.sample_ids[i]}
        if s.get("t_init") is not None:
            rec["initial"] = to_pixels(s["t_init"], w, h)
        if s.get("ref_traces") is not None:
            rec["reference"] = to_pixels(s["ref_traces"], w, h)
        rec["scores"] = {m: [r.score for r in rows if r.sample_id == result.sample_ids[i]]
                         for m, rows in result.rows.items()}
        out.append(rec)
    return out


def run(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else (Path(args.run) / "eval" if args.run else Path("eval"))
    if args.navitrace_predictions:
        return _run_navitrace(args, out)
    if not args.data:
        return _err("--data DIR is required (or --navitrace-predictions TSV --navitrace-data PARQUET)")
    methods: dict[str, BatchMethod] = {STRAIGHT: straight_line}
    if not args.baselines_only:
        if not args.run:
            return _err("RUN is required to evaluate the trained methods (or pass --baselines-only)")
        try:
            methods.update(load_model_methods(args.run))
        except (ImportError, FileNotFoundError, ValueError) as e:
            return _err(str(e))
        if args.goal_pose_run:
            try:
                goal_methods = load_model_methods(args.goal_pose_run)
            except (ImportError, FileNotFoundError, ValueError) as e:
                return _err(f"--goal-pose-run: {e}")
            if CROSSTRACER_GOAL not in goal_methods:
                return _err(f"--goal-pose-run {args.goal_pose_run}: its model gives no '{CROSSTRACER_GOAL}' row")
            methods[CROSSTRACER_GOAL] = goal_methods[CROSSTRACER_GOAL]
    methods[PLANNER] = planner_reference
    try:
        split = open_split(args.data, args.split)
    except (OSError, ValueError, KeyError) as e:  # DatasetError is a ValueError
        return _err(f"--data {args.data} --split {args.split}: {e}")
    if len(split) == 0:
        return _err(f"--split {args.split}: no samples in {args.data}")
    result = evaluate_methods(split, methods, batch_size=args.batch_size, grid_gt=not args.no_grid_gt,
                              max_samples=args.max_samples, score_resolution=args.score_resolution,
                              progress=not args.no_progress)
    from ctjax.eval import figures

    if result.cost_differs is not None:
        result.table["embodiment_spread"] = {m: embodiment_spread(p, result.cost_differs)
                                             for m, p in result.predictions.items()}
    md, js = tables.write_table(result.table, out)
    figures.bar_chart(result.table, out / "bars_embodiments.png", columns=tables.COLUMNS[:5],
                      title="NaviTrace score: total and per embodiment")
    figures.bar_chart(result.table, out / "bars_categories.png", columns=tables.COLUMNS[5:],
                      title="NaviTrace score per category")
    first = split[0]
    for m, p in result.predictions.items():
        safe = "".join(ch if ch.isalnum() else "_" for ch in m)
        figures.four_embodiments_figure(np.asarray(first["rgb"]), p[0], out / f"four_embodiments_{safe}.png",
                                        title=f"{m}: {first.get('instruction', '')}"[:80])
    print(tables.to_markdown(result.table))
    print(f"{len(result.sample_ids)} samples, {result.skipped} (sample, embodiment) pairs without ground truth skipped")
    for m, sp in result.table.get("embodiment_spread", {}).items():
        print(f"{m}: traces differ by {sp['differing_cost']:.2f} px between embodiments whose cost maps differ "
              f"({sp['pairs_differing']} pairs), {sp['equal_cost']:.2f} px where they are equal ({sp['pairs_equal']})")
    if args.rerun > 0:
        figures.write_rerun(out / "eval.rrd", _rerun_samples(split, result, args.rerun))
    if args.closed_loop:
        wanted = [m.strip() for m in args.closed_loop_methods.split(",") if m.strip()]
        chosen = {m: result.predictions[m] for m in wanted if m in result.predictions} or {
            STRAIGHT: result.predictions[STRAIGHT]}
        n = min(len(result.sample_ids), max(1, args.closed_loop_samples))
        scenes = [split[i] for i in range(n)]
        chosen = {m: p[:n] for m, p in chosen.items()}
        try:
            cl = closed_loop.evaluate_closed_loop(chosen, scenes, n_trials=args.trials,
                                                  convention=args.camera_convention, progress=not args.no_progress)
        except (KeyError, ValueError) as e:
            return _err(f"closed loop: {e}")
        (out / "closed_loop.json").write_text(json.dumps(tables._json_safe(cl), indent=2) + "\n")
        (out / "closed_loop.md").write_text(tables.closed_loop_markdown(cl))
        print(tables.closed_loop_markdown(cl))
    print(f"wrote {md}, {js} and figures into {out}")
    return 0
