"""`ctjax eval`: the synthetic NaviTrace-style benchmark, closed-loop SR/SPL/STT, and scoring of real
NaviTrace prediction files.

    ctjax eval RUN --data DIR [--split test]            # table for every method, Markdown + JSON + PNG
    ctjax eval --baselines-only --data DIR              # the reference rows only
    ctjax eval --aggregate S0/report.json S1/report.json S2/report.json --out DIR   # seeds table + intervals
    ctjax eval --navitrace-predictions P.tsv --navitrace-data validation.parquet

Library entry point: ``evaluate(split, methods, train_split=...) -> BenchmarkReport`` (``ctjax.eval.report``):
the given methods plus the reference rows (vertical centre line, constant trace = mean of the TRAINING
labels, straight line to the goal pixel, planner reference), scored with NaviTrace's formula and a
normaliser calibrated on the split (the vertical centre line's mean raw score: that line scores 0 on
average, a perfect trace 100); the official-normaliser total is a second column. The report keeps every
(sample, embodiment) raw error, so ``ctjax.eval.stats`` computes paired bootstrap intervals and seed
aggregates from it; ``ctjax eval`` writes it as ``OUT/report.json``.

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
import json
import math
import os
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ctjax.embodiments import EMBODIMENTS, embodiment_id, navitrace_name
from ctjax.errors import non_negative_int, positive_int
from ctjax.eval import closed_loop, navitrace, stats, tables
from ctjax.eval.report import BenchmarkReport, calibrated_normaliser

BatchMethod = Callable[[dict], np.ndarray]
NO_PATH, NO_FREE_SPACE = 1, 5  # label_status codes without a trace (data_pipeline.rrt_star)
NO_TRACE_STATUS = (NO_PATH, NO_FREE_SPACE)
N_POINTS = 8

# Row names (one home: ctjax.eval.tables)
VERTICAL, CONSTANT, STRAIGHT, PLANNER = tables.VERTICAL, tables.CONSTANT, tables.STRAIGHT, tables.PLANNER
VL_TRACER, CROSSTRACER = tables.VL_TRACER, tables.CROSSTRACER
VL_TRACER_GOAL, CROSSTRACER_GOAL = tables.VL_TRACER_GOAL, tables.CROSSTRACER_GOAL
CLOSED_LOOP_DEFAULT = (VL_TRACER, CROSSTRACER)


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


def _num_embodiments(batch: Mapping) -> int:
    return np.asarray(batch["ref_traces"]).shape[1] if batch.get("ref_traces") is not None else len(EMBODIMENTS)


def _broadcast(line_px: np.ndarray, batch: Mapping) -> np.ndarray:
    """One pixel trace ``[N, 2]`` or per embodiment ``[E, N, 2]`` for every sample: ``[B, E, N, 2]``."""
    b, e = len(batch["seg"]), _num_embodiments(batch)
    t = np.asarray(line_px, dtype=np.float64)
    t = t[None] if t.ndim == 2 else t
    return np.broadcast_to(t[None], (b, e if t.shape[0] == 1 else t.shape[0], *t.shape[1:])).copy()


def vertical_line_normalised(n_points: int = N_POINTS) -> np.ndarray:
    """The straight-ahead guess ``[N, 2]`` (normalised): evenly spaced from (x, y) = (0, +1), the bottom
    centre where a trace starts, to (0, 0), the image centre. The calibration line of the benchmark."""
    return np.stack([np.zeros(n_points), np.linspace(1.0, 0.0, n_points)], axis=-1)


def vertical_line(batch: Mapping, n_points: int = N_POINTS) -> np.ndarray:
    """The vertical centre line (``vertical_line_normalised``) in pixels, the same for every sample and
    embodiment. It scores 0 on average by construction of the calibrated normaliser."""
    h, w = np.asarray(batch["seg"]).shape[1:3]
    return _broadcast(to_pixels(vertical_line_normalised(n_points), w, h), batch)


def train_mean_traces(train_split: Sequence[Mapping], *, n_embodiments: int = len(EMBODIMENTS),
                      name: str = "train split") -> np.ndarray:
    """Mean labeler trace ``[E, N, 2]`` (normalised) per embodiment over a split's samples (meant: the
    TRAINING split), over the labels that exist: ``ref_traces[e]`` finite and ``label_status[e]`` not 1
    (no path) or 5 (no free space). An embodiment without any gets the mean over every embodiment's labels;
    raises if there is no label at all. Reads the label arrays in bulk for a ``data_pipeline.dataset``
    split, sample by sample otherwise."""
    ref = status = None
    ds = getattr(train_split, "dataset", None)
    if isinstance(train_split, SplitView) and hasattr(ds, "arrays"):
        idx = np.asarray(train_split.indices, dtype=np.int64)
        try:
            ref = ds.arrays(["ref_traces"])["ref_traces"][idx]
        except KeyError as e:
            raise ValueError(f"{name}: no ref_traces ({e}); the constant trace needs a labelled split "
                             "(`ctjax label`)") from None
        try:
            status = ds.arrays(["label_status"])["label_status"][idx]
        except KeyError:
            status = None
    else:
        refs, stats = [], []
        for i in range(len(train_split)):
            smp = train_split[i]
            if smp.get("ref_traces") is None:
                raise ValueError(f"{name}: sample {i} has no ref_traces; the constant trace needs a labelled split")
            refs.append(np.asarray(smp["ref_traces"], np.float64))
            st = smp.get("label_status")
            stats.append(np.zeros(len(refs[-1]), np.int64) if st is None else np.asarray(st, np.int64))
        if not refs:
            raise ValueError(f"{name}: no samples; the constant trace is the mean of the training labels")
        ref, status = np.stack(refs), np.stack(stats)
    ref = np.asarray(ref, dtype=np.float64)[:, :n_embodiments]
    ok = np.isfinite(ref).all(axis=(-1, -2))
    if status is not None:
        ok &= ~np.isin(np.asarray(status)[:, :n_embodiments], NO_TRACE_STATUS)
    counts = ok.sum(axis=0)
    if counts.sum() == 0:
        raise ValueError(f"{name}: no labelled trace at all; the constant trace is the mean of the training labels")
    sums = np.where(ok[..., None, None], ref, 0.0).sum(axis=0)
    mean = sums / np.maximum(counts, 1)[:, None, None]
    # an embodiment without any label (e.g. no wheeled path in any training scene) gets the mean over all
    # embodiments' labels: still a trace that sees neither image nor words
    return np.where((counts == 0)[:, None, None], sums.sum(axis=0) / counts.sum(), mean)


def constant_trace(mean_traces: np.ndarray) -> BatchMethod:
    """A method that ignores image and words: the given normalised traces ``[E, N, 2]`` (per embodiment,
    e.g. ``train_mean_traces(train split)``) in each batch's pixels."""
    mean = np.asarray(mean_traces, dtype=np.float64)
    if mean.ndim != 3 or mean.shape[-1] != 2 or not np.isfinite(mean).all():
        raise ValueError(f"mean_traces: shape {mean.shape}; expected finite normalised traces [E, N, 2]")

    def method(batch: Mapping) -> np.ndarray:
        h, w = np.asarray(batch["seg"]).shape[1:3]
        e = _num_embodiments(batch)
        if e > len(mean):
            raise ValueError(f"constant trace: {len(mean)} embodiments' mean traces for a batch of {e}")
        return _broadcast(to_pixels(mean[:e], w, h), batch)

    return method


def straight_line(batch: Mapping, n_points: int = N_POINTS) -> np.ndarray:
    """Straight line from the start pixel to the goal pixel (an oracle: it knows the goal), the same for
    every embodiment."""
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


def reference_methods(train_split: Sequence[Mapping] | None = None) -> dict[str, BatchMethod]:
    """The reference rows that need no model: vertical centre line, constant trace (mean of
    ``train_split``'s labels; left out without it), straight line to the goal pixel. The planner
    reference (the labels) is added by ``evaluate`` as the last row."""
    out: dict[str, BatchMethod] = {VERTICAL: vertical_line}
    if train_split is not None:
        out[CONSTANT] = constant_trace(train_mean_traces(train_split))
    out[STRAIGHT] = straight_line
    return out


def methods_from_model(model, *, predict_fn: Callable | None = None) -> dict[str, BatchMethod]:
    """The paper's model rows from one loaded CrossTracer model (``ctjax.deploy.inference``):

    * "CrossTracer": instruction only, CE-Adapter's traces ``trace_px`` for the four embodiments;
    * "VL-Tracer (CrossTracer w/o CE-Adapter)": the same call's ``t_init_px``, one trace for all embodiments;
    * "VL-Tracer w/ goal pose": ``t_init_px`` of the call given instruction and goal pixel;
    * "CrossTracer w/ goal pose": that call's ``trace_px``.

    ``predict_fn(model, images, instructions, goal_px=None, embodiments=None) -> {"trace_px" [B,K,N,2],
    "t_init_px" [B,N,2]}`` defaults to ``ctjax.deploy.inference.predict``. A model with the straight-line proposer
    (no VL-Tracer) needs a goal, so it gives the goal-pose row only.
    """
    if predict_fn is None:
        from ctjax.deploy.inference import predict as predict_fn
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

    def vl_tracer_goal(batch):
        t = np.asarray(call(batch, True)["t_init_px"])
        return np.repeat(t[:, None], len(names), axis=1)

    if getattr(model, "proposer", None) == "straight":
        return {CROSSTRACER_GOAL: with_goal}
    return {VL_TRACER: vl_tracer, CROSSTRACER: crosstracer, VL_TRACER_GOAL: vl_tracer_goal, CROSSTRACER_GOAL: with_goal}


def load_model_methods(run_dir: str | os.PathLike) -> dict[str, BatchMethod]:
    """The trained methods of a run: VL-Tracer (CrossTracer w/o CE-Adapter), CrossTracer and CrossTracer
    with goal pose.

    Contract with ``ctjax.deploy.predict`` (imported lazily), first match wins:
    ``ctjax.deploy.predict.eval_methods(run_dir)`` returning ``{method name: callable(batch) -> pixel traces
    [B, E, N, 2]}`` (names of ``tables.PAPER_METHODS``, batch as in this module's docstring);
    ``ctjax.deploy.predict.load_model(run_dir)`` returning a model for ``methods_from_model``; otherwise the model
    ``ctjax predict`` itself loads, ``ctjax.deploy.export.load_model(run_dir)`` (``RUN/model`` or a model
    directory), through ``methods_from_model``. Raises ``ImportError`` when ``ctjax.deploy.predict`` is missing
    and nothing can load the model.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"RUN: {run_dir} is not a run directory (expected the output of `ctjax train`)")
    try:
        import ctjax.deploy.predict as predict
    except ImportError as e:
        raise ImportError(
            "load_model_methods: ctjax.deploy.predict is not available, so the trained methods (VL-Tracer, CrossTracer, "
            "CrossTracer w/ goal pose) cannot be loaded; run with --baselines-only for the built-in methods"
        ) from e
    hook = getattr(predict, "eval_methods", None)
    loader = getattr(predict, "load_model", None)
    if loader is None:
        try:
            from ctjax.deploy.export import load_model as loader
        except ImportError:
            loader = None
    if hook is not None:
        methods = dict(hook(run_dir))
    elif loader is not None:
        methods = methods_from_model(loader(run_dir))
    else:
        raise ImportError(
            "load_model_methods: ctjax.deploy.predict has neither eval_methods(run_dir) -> {name: callable(batch) -> "
            "pixel traces [B, E, N, 2]} nor load_model(run_dir) -> model; see ctjax/eval/cli.py"
        )
    for name, fn in methods.items():
        if not callable(fn):
            raise TypeError(f"ctjax.deploy.predict.eval_methods: method {name!r} is not callable")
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


#: The runner's result (kept name): per-sample raw errors, calibrated normaliser, tables (report.py).
BenchmarkResult = BenchmarkReport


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
    normaliser: float | None = None,
    progress: bool = True,
    meta: Mapping | None = None,
) -> BenchmarkReport:
    """Score every method on every (sample, embodiment) of a split with the NaviTrace scorer.

    dataset_split: anything with ``len`` and integer indexing giving sample dicts (docs/architecture.md).
    methods: ``{name: callable(batch) -> pixel traces [B, E, N, 2]}`` (module docstring), scored as given
    (``evaluate`` adds the reference rows).
    score_resolution: score in an S x S frame instead of the render resolution (traces scaled, labels
    upsampled by nearest pixel centre); 1024 ~ NaviTrace's image scale. ``predictions`` stay in
    render-resolution pixels.
    normaliser: None (default) calibrates: the mean raw score of the vertical centre line
    (``vertical_line``, scored whether or not it is among ``methods``) over the scored pairs of this split
    at this resolution; a number fixes it (``navitrace.MAX_RAW`` for NaviTrace's).

    Returns a ``BenchmarkReport`` (``ctjax.eval.report``): ``raw[method]`` float64 ``[S, E]``, ``has_gt``,
    ``normaliser``, ``table`` (calibrated columns plus the official total), ``rows``, ``predictions``,
    ``sample_ids``, ``skipped``, ``cost_differs``.
    """
    from tqdm import tqdm

    emb = [embodiment_id(e) for e in embodiments]
    if not emb:
        raise ValueError("embodiments: empty; expected at least one embodiment id or name")
    if not methods:
        raise ValueError("methods: empty; expected {name: callable(batch) -> pixel traces [B, E, N, 2]}")
    if normaliser is not None and not (math.isfinite(normaliser) and normaliser > 0):
        raise ValueError(f"normaliser: {normaliser!r}; expected a positive number or None (calibrate)")
    if score_resolution is not None and int(score_resolution) < 1:
        raise ValueError(f"score_resolution: {score_resolution!r}; expected a positive number of pixels")
    try:
        from data_pipeline.costmap import cost_maps as _labeler_cost_maps
    except ImportError:
        _labeler_cost_maps = None
    n = len(dataset_split) if max_samples is None else min(len(dataset_split), max_samples)
    if n == 0:
        raise ValueError("dataset_split: no samples to evaluate")
    run = dict(methods)
    if normaliser is None and VERTICAL not in run:
        run[VERTICAL] = vertical_line  # scored for the calibration only
    raw: dict[str, list[np.ndarray]] = {m: [] for m in run}
    preds: dict[str, list[np.ndarray]] = {m: [] for m in methods}
    ids: list[str] = []
    cats_all: list[tuple[str, ...]] = []
    has_gt: list[np.ndarray] = []
    differs: list[np.ndarray | None] = []
    sw = sh = None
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
        for m, fn in run.items():
            tr = np.asarray(fn(batch), dtype=np.float64)
            if tr.ndim != 4 or tr.shape[0] != len(samples) or tr.shape[-1] != 2 or tr.shape[1] <= max(emb):
                raise ValueError(f"method {m!r}: returned shape {tr.shape}; expected pixel traces "
                                 f"[B={len(samples)}, E>={max(emb) + 1}, N, 2]")
            out[m] = tr
            if m in preds:
                preds[m].append(tr)
        sw, sh = (w, h) if score_resolution is None else (int(score_resolution), int(score_resolution))
        for b, s in enumerate(samples):
            ids.append(_sample_id(s, lo + b))
            differs.append(_cost_differs(s.get("cost_maps")))
            cats_all.append(tuple(navitrace.canonical_category(c) for c in (s.get("categories") or ())))
            mask = np.asarray(s["seg"])
            if (sw, sh) != (w, h):
                rows_ = ((np.arange(sh) + 0.5) * h / sh).astype(np.int64)
                cols_ = ((np.arange(sw) + 0.5) * w / sw).astype(np.int64)
                mask = mask[rows_][:, cols_]
            gt_row = np.zeros(len(emb), bool)
            raw_row = {m: np.full(len(emb), np.nan) for m in run}
            for j, e in enumerate(emb):
                gts = ground_truths_px(s, e, sw, sh)
                if not gts:
                    continue
                gt_row[j] = True
                pens = [navitrace.SparsePenaltyMap(mask, g, e) for g in gts]  # shared by every method
                for m in run:
                    pred = out[m][b, e] * [sw / w, sh / h]
                    raw_row[m][j] = navitrace.raw_score(pred, gts, mask, e, penalty_maps=pens)
            has_gt.append(gt_row)
            for m in run:
                raw[m].append(raw_row[m])
        bar.update(len(samples))
    bar.close()
    has = np.stack(has_gt)
    raw_arr = {m: np.stack(v) for m, v in raw.items()}
    if normaliser is None:
        norm, n_rows = calibrated_normaliser(raw_arr[VERTICAL], has)
        calibration = {"kind": "calibrated", "method": VERTICAL, "rows": n_rows, "score_resolution": [sw, sh]}
    else:
        norm, calibration = float(normaliser), {"kind": "fixed", "score_resolution": [sw, sh]}
    cost_differs = np.stack(differs) if differs and all(d is not None for d in differs) else None
    return BenchmarkReport(
        methods=list(methods), sample_ids=ids, embodiments=[navitrace_name(e) for e in emb], categories=cats_all,
        raw={m: raw_arr[m] for m in methods}, has_gt=has, normaliser=norm, calibration=calibration,
        meta={"samples": n, **(dict(meta) if meta else {})},
        predictions={m: np.concatenate(v) for m, v in preds.items()}, cost_differs=cost_differs)


def _table_order(names: Iterable[str]) -> list[str]:
    """Paper rows in the paper's order, other methods after the model rows, the planner reference last."""
    names = list(names)
    known = [m for m in tables.PAPER_METHODS if m in names and m != PLANNER]
    return known + [m for m in names if m not in tables.PAPER_METHODS] + ([PLANNER] if PLANNER in names else [])


def evaluate(
    split: Sequence[Mapping],
    methods: Mapping[str, BatchMethod] | None = None,
    *,
    train_split: Sequence[Mapping] | None = None,
    references: bool = True,
    planner: bool = True,
    **kwargs,
) -> BenchmarkReport:
    """The benchmark: ``methods`` plus the reference rows on one split, as a ``BenchmarkReport``.

    split: the evaluation split (sequence of sample dicts; ``open_split(DIR, "test")``).
    methods: ``{name: callable(batch) -> pixel traces [B, E, N, 2]}``, e.g. ``load_model_methods(RUN)``
    (VL-Tracer, CrossTracer, VL-Tracer w/ goal pose, CrossTracer w/ goal pose) or any other mapping.
    train_split: the TRAINING split whose mean labels make the constant-trace row (never the evaluated
    split); without it that row is left out (noted in ``report.meta["notes"]``).
    references: add the vertical centre line, the constant trace and the straight line to the goal pixel;
    planner: add the planner reference (the labels: 100 when the labeler's trace is the first GT).
    A method of ``methods`` with a reference row's name replaces it. Rows follow ``tables.PAPER_METHODS``,
    other methods after the model rows, the planner reference last.
    kwargs: ``evaluate_methods``' (batch_size, embodiments, grid_gt, max_samples, score_resolution,
    normaliser, progress, meta).
    """
    if train_split is not None and train_split is split:
        raise ValueError("train_split: is the evaluated split; the constant trace must be the mean of the "
                         "TRAINING labels")
    all_methods: dict[str, BatchMethod] = {}
    notes = []
    if references:
        all_methods.update(reference_methods(train_split))
        if train_split is None:
            notes.append("constant trace left out: no train_split given")
    all_methods.update(methods or {})
    if planner and PLANNER not in all_methods:
        all_methods[PLANNER] = planner_reference
    ordered = {m: all_methods[m] for m in _table_order(all_methods)}
    meta = dict(kwargs.pop("meta", None) or {})
    if notes:
        meta["notes"] = meta.get("notes", []) + notes
    return evaluate_methods(split, ordered, meta=meta, **kwargs)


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
    p.add_argument("--batch-size", type=positive_int, default=16)
    p.add_argument("--max-samples", type=positive_int, default=None, help="evaluate at most this many samples")
    p.add_argument("--baselines-only", action="store_true",
                   help="only the reference rows (vertical line, constant trace, straight line to goal, planner)")
    p.add_argument("--train-split", default="train", metavar="SPLIT",
                   help="split whose mean labels make the constant-trace row (default: train; never the evaluated one)")
    p.add_argument("--bootstrap", type=int, default=10_000, metavar="B",
                   help="paired bootstrap replicates for the intervals (CrossTracer - VL-Tracer, w/ goal pose - "
                        "language only); 0: none")
    p.add_argument("--bootstrap-seed", type=int, default=0)
    p.add_argument("--aggregate", nargs="+", metavar="REPORT", default=None,
                   help="aggregate the report.json of several seeds' `ctjax eval` runs into OUT/seeds.md + .json "
                        "(mean ± std, min..max, paired intervals per seed) instead of evaluating")
    p.add_argument("--goal-pose-run", default=None, metavar="RUN2",
                   help="take the 'CrossTracer w/ goal pose' row from this run (stage 2 trained on goal-conditioned "
                        "T_init, tracer.use_goal_pose = true) instead of RUN's adapter given the goal")
    p.add_argument("--no-grid-gt", action="store_true", help="score against the labeler's traces only")
    p.add_argument("--score-resolution", type=positive_int, default=None, metavar="S",
                   help="score in an S x S frame (default: the render resolution; 1024 ~ NaviTrace's image scale)")
    p.add_argument("--closed-loop", action="store_true", help="also execute traces: SR / SPL / STT")
    p.add_argument("--closed-loop-methods", default=",".join(CLOSED_LOOP_DEFAULT),
                   help="comma-separated methods for the closed loop (default: VL-Tracer and CrossTracer)")
    p.add_argument("--trials", type=positive_int, default=5, help="closed-loop trials (perturbed starts) per trace")
    p.add_argument("--closed-loop-samples", type=positive_int, default=200, metavar="K",
                   help="closed loop on the first K evaluated samples (default 200)")
    p.add_argument("--camera-convention", default="opencv", choices=("opencv", "mujoco"))
    p.add_argument("--rerun", type=non_negative_int, default=16, metavar="K",
                   help="record the first K samples in eval.rrd (0: none)")
    p.add_argument("--navitrace-predictions",
                   help="score a NaviTrace prediction TSV instead of the synthetic benchmark")
    p.add_argument("--navitrace-data", help="NaviTrace parquet file or directory (with --navitrace-predictions)")
    p.add_argument("--no-progress", action="store_true")


def _err(msg: str) -> int:
    print(f"ctjax eval: error: {msg}", file=sys.stderr)
    return 2


def _check_prediction_rows(preds, samples, path) -> str | None:
    """Why a prediction file cannot be scored against `samples` (None if it can): a row whose sample_id is
    not in the data, a row whose embodiment's ground truth is hidden, or the same (sample_id, embodiment)
    twice (it would be counted twice)."""
    seen: dict[tuple[str, str], int] = {}
    for row, p in enumerate(preds, start=1):  # data rows of the TSV, after its header
        if p.sample_id not in samples:
            return (f"--navitrace-predictions {path} row {row}: sample_id {p.sample_id!r} is not in --navitrace-data "
                    f"({len(samples)} samples); expected the ids of the parquet files given")
        name = navitrace_name(p.embodiment)
        if samples[p.sample_id].ground_truth.get(name) is None:
            return (f"--navitrace-predictions {path} row {row}: sample {p.sample_id!r} has no public ground truth "
                    f"for {name!r} (hidden test split?); only samples with ground truth can be scored locally")
        key = (p.sample_id, name)
        if key in seen:
            return (f"--navitrace-predictions {path} row {row}: a second prediction for sample {p.sample_id!r}, "
                    f"{name!r} (first in row {seen[key]}); expected one row per sample and embodiment")
        seen[key] = row
    return None


def _run_navitrace(args, out: Path) -> int:
    if not args.navitrace_data:
        return _err("--navitrace-predictions needs --navitrace-data PARQUET (file or directory)")
    try:
        preds = navitrace.read_predictions(args.navitrace_predictions)
        samples = navitrace.load_navitrace(args.navitrace_data)
    except (OSError, ValueError) as e:
        return _err(str(e))
    problem = _check_prediction_rows(preds, samples, args.navitrace_predictions)
    if problem:
        return _err(problem)
    scored = navitrace.score_predictions(preds, samples, progress=not args.no_progress)
    name = Path(args.navitrace_predictions).stem
    table = tables.build_table({name: scored}, normaliser={"value": navitrace.MAX_RAW, "kind": "official NaviTrace"})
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


def _run_aggregate(args, out: Path) -> int:
    from ctjax.eval import report as report_mod

    reports, labels = [], []
    for path in args.aggregate:
        try:
            r = report_mod.load(path)
        except (OSError, ValueError, KeyError) as e:
            return _err(f"--aggregate {path}: {e}")
        reports.append(r)
        label = str(r.meta.get("seed", Path(path).parent.name or path))
        labels.append(label if label not in labels else f"{label}#{len(labels)}")  # two runs of one seed
    agg = stats.aggregate_seeds(reports, labels=labels)
    intervals = {}
    if args.bootstrap > 0:
        for lab, r in zip(labels, reports):
            intervals[str(lab)] = stats.compare(r, n_boot=args.bootstrap, seed=args.bootstrap_seed)
    md, js = tables.write_seed_tables(agg, intervals, out)
    print(tables.seeds_markdown(agg))
    if intervals:
        print(tables.intervals_markdown(intervals))
    print(f"wrote {md}, {js}")
    return 0


def run(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else (Path(args.run) / "eval" if args.run else Path("eval"))
    if args.aggregate:
        return _run_aggregate(args, out)
    if args.navitrace_predictions:
        return _run_navitrace(args, out)
    if not args.data:
        return _err("--data DIR is required (or --navitrace-predictions TSV --navitrace-data PARQUET)")
    if args.train_split == args.split:
        return _err(f"--train-split {args.train_split}: is the evaluated split; the constant trace is the mean of the "
                    "TRAINING labels")
    if args.bootstrap < 0:
        return _err(f"--bootstrap {args.bootstrap}: expected a number of replicates >= 0")
    methods: dict[str, BatchMethod] = {}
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
            for m in (VL_TRACER_GOAL, CROSSTRACER_GOAL):
                if m in goal_methods:
                    methods[m] = goal_methods[m]
    try:
        split = open_split(args.data, args.split)
    except (OSError, ValueError, KeyError) as e:  # DatasetError is a ValueError
        return _err(f"--data {args.data} --split {args.split}: {e}")
    if len(split) == 0:
        return _err(f"--split {args.split}: no samples in {args.data}")
    notes = []
    try:
        train = open_split(args.data, args.train_split)
        if len(train) == 0:
            raise ValueError("no samples")
        references = reference_methods(train)
    except (OSError, ValueError, KeyError) as e:  # e.g. an unlabeled dataset: the other rows still make sense
        references = reference_methods(None)
        notes.append(f"constant trace left out: --train-split {args.train_split}: {e}")
        print(f"ctjax eval: warning: {notes[-1]}", file=sys.stderr)
    meta = {"data": str(args.data), "split": args.split, "train_split": args.train_split, "run": args.run,
            "goal_pose_run": args.goal_pose_run, "grid_gt": not args.no_grid_gt, "notes": notes}
    if args.run and (Path(args.run) / "config.toml").exists():
        try:
            from ctjax.config import load_config

            meta["seed"] = int(load_config(Path(args.run) / "config.toml").train.seed)
        except Exception:  # noqa: BLE001 - provenance only
            pass
    result = evaluate(split, {**references, **methods}, references=False, batch_size=args.batch_size,
                      grid_gt=not args.no_grid_gt, max_samples=args.max_samples, score_resolution=args.score_resolution,
                      progress=not args.no_progress, meta=meta)
    from ctjax.eval import figures

    if result.cost_differs is not None:
        result.table["embodiment_spread"] = {m: embodiment_spread(p, result.cost_differs)
                                             for m, p in result.predictions.items()}
    md, js = tables.write_table(result.table, out)
    rep_path = result.save(out / "report.json")
    intervals = stats.compare(result, n_boot=args.bootstrap, seed=args.bootstrap_seed) if args.bootstrap > 0 else []
    seed_label = str(result.meta.get("seed", "-"))
    if intervals:
        (out / "intervals.md").write_text(tables.intervals_markdown({seed_label: intervals}), encoding="utf-8")
        (out / "intervals.json").write_text(json.dumps(tables._json_safe(intervals), indent=2, allow_nan=False) + "\n",
                                            encoding="utf-8")
    figures.bar_chart(result.table, out / "bars_embodiments.png", columns=tables.COLUMNS[:5],
                      title="NaviTrace score (calibrated): total and per embodiment")
    figures.bar_chart(result.table, out / "bars_categories.png", columns=tables.COLUMNS[5:],
                      title="NaviTrace score (calibrated) per category")
    first = split[0]
    for m, p in result.predictions.items():
        safe = "".join(ch if ch.isalnum() else "_" for ch in m)
        figures.four_embodiments_figure(np.asarray(first["rgb"]), p[0], out / f"four_embodiments_{safe}.png",
                                        title=f"{m}: {first.get('instruction', '')}"[:80])
    print(tables.to_markdown(result.table))
    print(f"{len(result.sample_ids)} samples, {result.skipped} (sample, embodiment) pairs without ground truth skipped")
    if intervals:
        print(tables.intervals_markdown({seed_label: intervals}))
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
    print(f"wrote {md}, {js}, {rep_path.name} and figures into {out}")
    return 0
