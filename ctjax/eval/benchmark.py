"""The synthetic NaviTrace-style benchmark as a library: ``run_benchmark`` (what ``ctjax eval`` does),
``evaluate`` (one report), ``evaluate_methods`` (the runner), the model rows and the ground truths; also
``score_navitrace`` (a real NaviTrace prediction file) and ``aggregate_reports`` (several seeds).

    from ctjax.eval import benchmark
    result = benchmark.run_benchmark("data", run="runs/crosstracer", out="eval")   # tables, figures, JSON
    report = benchmark.evaluate(benchmark.open_split("data", "test"), benchmark.load_model_methods(RUN),
                                train_split=benchmark.open_split("data", "train"))   # BenchmarkReport

``evaluate(split, methods, train_split=...) -> BenchmarkReport`` (``ctjax.eval.report``): the given methods
plus the reference rows (``ctjax.eval.baselines``: vertical centre line, constant trace = mean of the
TRAINING labels, straight line to the goal pixel, planner reference), scored with NaviTrace's formula and a
normaliser calibrated on the split (the vertical centre line's mean raw score: that line scores 0 on
average, a perfect trace 100); the official-normaliser total is a second column. The report keeps every
(sample, embodiment) raw error, so ``ctjax.eval.stats`` computes paired bootstrap intervals and seed
aggregates from it; ``run_benchmark`` writes it as ``OUT/report.json``.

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

Bad input raises ``ctjax.errors.UserError`` (a ValueError) naming the argument and the expected form.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ctjax import console
from ctjax.config import load_config
from ctjax.conventions import NO_TRACE_STATUS, xy_to_px
from ctjax.deploy import export, inference
from ctjax.embodiments import EMBODIMENTS, embodiment_id, navitrace_name
from ctjax.errors import UserError
from ctjax.eval import closed_loop, figures, navitrace, selection, stats, tables
from ctjax.eval import report as report_mod
from ctjax.eval.baselines import (BUILTIN_METHODS, N_POINTS, BatchMethod, constant_trace, planner_reference,
                                  reference_methods, straight_line, train_mean_traces, vertical_line)
from ctjax.eval.report import BenchmarkReport, calibrated_normaliser
from data_pipeline.costmap import cost_maps as labeler_cost_maps
from data_pipeline.dataset import SplitView, open_split
from data_pipeline.grid_planner import grid_plan
from data_pipeline.rrt_star import PAPER

__all__ = [
    "BUILTIN_METHODS", "BatchMethod", "BenchmarkReport", "BenchmarkRun", "SplitView", "aggregate_reports",
    "collate", "constant_trace", "cost_differs", "embodiment_spread", "evaluate", "evaluate_methods",
    "grid_reference_traces", "ground_truths_px", "load_model", "load_model_methods", "methods_from_model",
    "no_words_method", "open_split", "planner_reference", "reference_methods", "run_benchmark", "score_navitrace",
    "straight_line", "train_mean_traces", "vertical_line",
]

# Row names (one home: ctjax.eval.tables)
VERTICAL, CONSTANT, STRAIGHT, PLANNER = tables.VERTICAL, tables.CONSTANT, tables.STRAIGHT, tables.PLANNER
VL_TRACER, CROSSTRACER = tables.VL_TRACER, tables.CROSSTRACER
VL_TRACER_GOAL, CROSSTRACER_GOAL = tables.VL_TRACER_GOAL, tables.CROSSTRACER_GOAL
CLOSED_LOOP_DEFAULT = (VL_TRACER, CROSSTRACER)


# ---------------------------------------------------------------- model rows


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
        predict_fn = inference.predict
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


def load_model(run_dir: str | os.PathLike):
    """The model of a run of ``ctjax train`` (``RUN/model``) or of a model directory
    (``ctjax.deploy.export.load_model``)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: not a run directory (expected the output of `ctjax train`)")
    return export.load_model(run_dir)


def load_model_methods(run_dir: str | os.PathLike) -> dict[str, BatchMethod]:
    """The trained methods of a run (``methods_from_model(load_model(run_dir))``): VL-Tracer (CrossTracer
    w/o CE-Adapter), CrossTracer and the two goal-pose rows."""
    return methods_from_model(load_model(run_dir))


def no_words_method(model) -> BatchMethod:
    """The model's VL-Tracer given the image only (language and pose masked), one trace for all embodiments."""

    def method(batch):
        out = inference.predict(model, [np.asarray(im) for im in batch["rgb"]], None)
        t = np.asarray(out["t_init_px"])
        return np.repeat(t[:, None], len(model.embodiments), axis=1)

    return method


# ---------------------------------------------------------------- ground truths


def grid_reference_traces(
    sample: Mapping, *, n_points: int = N_POINTS, embodiments: Sequence[int] = range(4)
) -> np.ndarray:
    """Optimal 8-connected grid traces ``[E, N, 2]`` (normalised), NaN rows where no path exists.

    ``data_pipeline.grid_planner.grid_plan`` on the CE-RRT* cost J of each embodiment's cost map (the
    labeler's own second GT): the sample's ``cost_maps`` or, for unlabeled samples,
    ``data_pipeline.costmap.cost_maps(seg64)`` (of ``seg`` subsampled to about 64 x 64 without ``seg64``).
    """
    H, W = np.asarray(sample["seg"]).shape[:2]
    cost = sample.get("cost_maps")
    if cost is None:
        seg = sample.get("seg64")
        if seg is None:
            full = np.asarray(sample["seg"])
            step = max(1, full.shape[0] // 64)
            seg = full[step // 2 :: step, step // 2 :: step]
        cost = labeler_cost_maps(np.asarray(seg))
    cost = np.asarray(cost)
    h, w = cost.shape[-2:]
    scale = np.array([w / W, h / H])
    config = None if n_points == PAPER.num_points else dataclasses.replace(PAPER, num_points=int(n_points))
    out = np.full((max(embodiments) + 1 if len(embodiments) else 0, n_points, 2), np.nan)
    for e in embodiments:
        res = grid_plan(cost[e], np.asarray(sample["start_px"], np.float64) * scale,
                        np.asarray(sample["goal_px"], np.float64) * scale, config=config)
        if res.trace is not None:
            out[e] = res.trace
    return out


def ground_truths_px(sample: Mapping, e: int, width: int, height: int) -> list[np.ndarray]:
    """The GT pixel traces of one (sample, embodiment), labeler first, grid planner second."""
    gts = []
    for traces, status in (("ref_traces", "label_status"), ("grid_traces", "grid_status")):
        tr, st = sample.get(traces), sample.get(status)
        if tr is None or e >= len(tr) or (st is not None and int(np.asarray(st)[e]) in NO_TRACE_STATUS):
            continue  # a planner that found no path writes zeros there: no ground truth, not the image centre
        t = np.asarray(tr[e], dtype=np.float64)
        if np.isfinite(t).all():
            gts.append(xy_to_px(t, width, height))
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
    ``sample_ids``, ``skipped``, ``cost_differs``, and per sample its description tier (``tiers``), its
    number of candidate goal points (``n_candidates``) and, per method, whether each (sample, embodiment)
    prediction ends nearest the target's goal point (``selected``, ``ctjax.eval.selection``; NaN where it
    cannot be told: no candidates on the sample, or a non-finite end).
    """
    emb = [embodiment_id(e) for e in embodiments]
    if not emb:
        raise ValueError("embodiments: empty; expected at least one embodiment id or name")
    if not methods:
        raise ValueError("methods: empty; expected {name: callable(batch) -> pixel traces [B, E, N, 2]}")
    if normaliser is not None and not (math.isfinite(normaliser) and normaliser > 0):
        raise ValueError(f"normaliser: {normaliser!r}; expected a positive number or None (calibrate)")
    if score_resolution is not None and int(score_resolution) < 1:
        raise ValueError(f"score_resolution: {score_resolution!r}; expected a positive number of pixels")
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
    tiers: list[str] = []
    n_cands: list[int] = []
    sources: set[str] = set()
    selected: dict[str, list[np.ndarray]] = {m: [] for m in methods}
    sw = sh = None
    bar = console.bar(total=n, desc="benchmark", unit="sample", enabled=progress)
    for lo in range(0, n, batch_size):
        samples = [dict(dataset_split[i]) for i in range(lo, min(n, lo + batch_size))]
        for s in samples:
            for key in ("seg", "start_px", "goal_px"):
                if key not in s:
                    raise KeyError(f"sample {s.get('index', '?')}: missing field {key!r}; see docs/architecture.md")
            if s.get("cost_maps") is None and s.get("seg64") is not None:
                s["cost_maps"] = labeler_cost_maps(np.asarray(s["seg64"]))  # unlabeled: the labeler's C_e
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
            differs.append(cost_differs(s.get("cost_maps")))
            cats_all.append(tuple(navitrace.canonical_category(c) for c in (s.get("categories") or ())))
            tiers.append(selection.tier_of(s))
            gp = selection.goal_points(s)
            n_cands.append(0 if gp is None else len(gp[0]))
            if gp is not None:
                sources.add(gp[2])
            for m in methods:  # object selection: NaN where it cannot be told (module ctjax.eval.selection)
                selected[m].append(np.full(len(emb), np.nan) if gp is None
                                   else selection.correct(out[m][b, emb, -1], gp[0], gp[1]))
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
    differs_all = np.stack(differs) if differs and all(d is not None for d in differs) else None
    if not sources and all(t == selection.UNTAGGED for t in tiers):  # nothing to add: the report of before
        tiers, selected, n_cands = None, {}, None
    return BenchmarkReport(
        methods=list(methods), sample_ids=ids, embodiments=[navitrace_name(e) for e in emb], categories=cats_all,
        raw={m: raw_arr[m] for m in methods}, has_gt=has, normaliser=norm, calibration=calibration,
        meta={"samples": n, **(dict(meta) if meta else {})},
        predictions={m: np.concatenate(v) for m, v in preds.items()}, cost_differs=differs_all,
        tiers=tiers, selected={m: np.stack(v) for m, v in selected.items()},
        n_candidates=None if n_cands is None else np.asarray(n_cands),
        selection_source=", ".join(sorted(sources)))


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


def cost_differs(cost_maps, tol: float = 1e-6) -> np.ndarray | None:
    """Bool ``[E, E]``: whether the cost maps ``[E, h, w]`` of embodiments i and j differ (None without them)."""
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




# ---------------------------------------------------------------- the benchmark of `ctjax eval`


@dataclasses.dataclass(eq=False)
class BenchmarkRun:
    """What ``run_benchmark`` (and ``score_navitrace``, ``aggregate_reports``) produced.

    report        the ``BenchmarkReport`` (None for ``aggregate_reports``); ``report.table`` is the table.
    intervals     paired bootstrap intervals (``stats.compare``; ``{label: [...]}`` for aggregates).
    closed_loop   ``closed_loop.evaluate_closed_loop``'s result, or None.
    out           the output directory; ``files`` the paths written into it.
    text          the summary ``ctjax eval`` prints, one entry per ``print``.
    notes         warnings (e.g. the constant trace left out), also in ``report.meta["notes"]``.
    """

    out: Path
    report: BenchmarkReport | None = None
    intervals: Any = None
    closed_loop: dict | None = None
    files: list[Path] = dataclasses.field(default_factory=list)
    text: list[str] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)
    aggregate: dict | None = None

    def summary(self) -> str:
        return "\n".join(self.text)


def _rerun_samples(split, result: BenchmarkReport, k: int) -> list[dict]:
    out = []
    for i in range(min(k, len(result.sample_ids))):
        s = split[i]
        h, w = np.asarray(s["seg"]).shape[:2]
        cost = s.get("cost_maps")
        if cost is None and s.get("seg64") is not None:
            cost = labeler_cost_maps(np.asarray(s["seg64"]))
        rec = {"image": np.asarray(s["rgb"]), "seg": s["seg"], "cost_maps": cost,
               "predicted": {m: p[i] for m, p in result.predictions.items() if m != PLANNER},
               "sample_id": result.sample_ids[i]}
        if s.get("t_init") is not None:
            rec["initial"] = xy_to_px(s["t_init"], w, h)
        if s.get("ref_traces") is not None:
            rec["reference"] = xy_to_px(s["ref_traces"], w, h)
        rec["scores"] = {m: [r.score for r in rows if r.sample_id == result.sample_ids[i]]
                         for m, rows in result.rows.items()}
        out.append(rec)
    return out


def _run_seed(run) -> int | None:
    """The training seed of a run (``RUN/config.toml``), for the report's provenance; None if unknown."""
    if run is None or not (Path(run) / "config.toml").exists():
        return None
    try:
        return int(load_config(Path(run) / "config.toml").train.seed)
    except Exception:  # noqa: BLE001 - provenance only
        return None


def _trained_methods(run, goal_pose_run) -> dict[str, BatchMethod]:
    try:
        methods = dict(load_model_methods(run))
    except (FileNotFoundError, ValueError) as e:
        raise UserError(f"run: {e}") from e
    if goal_pose_run:
        try:
            goal_methods = load_model_methods(goal_pose_run)
        except (FileNotFoundError, ValueError) as e:
            raise UserError(f"goal_pose_run: {e}") from e
        if CROSSTRACER_GOAL not in goal_methods:
            raise UserError(f"goal_pose_run {goal_pose_run}: its model gives no '{CROSSTRACER_GOAL}' row")
        for m in (VL_TRACER_GOAL, CROSSTRACER_GOAL):
            if m in goal_methods:
                methods[m] = goal_methods[m]
    return methods


def run_benchmark(
    data: str | os.PathLike,
    *,
    out: str | os.PathLike | None = None,
    run: str | os.PathLike | None = None,
    goal_pose_run: str | os.PathLike | None = None,
    methods: Mapping[str, BatchMethod] | None = None,
    baselines_only: bool = False,
    split: str = "test",
    train_split: str = "train",
    batch_size: int = 16,
    max_samples: int | None = None,
    grid_gt: bool = True,
    score_resolution: int | None = None,
    bootstrap: int = 10_000,
    bootstrap_seed: int = 0,
    closed_loop_eval: bool = False,
    closed_loop_methods: Sequence[str] = CLOSED_LOOP_DEFAULT,
    trials: int = 5,
    closed_loop_samples: int = 200,
    camera_convention: str = "opencv",
    rerun: int = 16,
    progress: bool = True,
) -> BenchmarkRun:
    """The benchmark of ``ctjax eval RUN --data DIR``: evaluate, then write ``OUT/table.md``, ``table.json``,
    ``report.json``, ``intervals.md`` / ``.json``, bar charts, four-embodiment figures, ``eval.rrd`` and,
    with ``closed_loop_eval``, ``closed_loop.md`` / ``.json``.

    data: dataset directory (``ctjax generate`` + ``ctjax label``); ``split`` is evaluated, the mean labels of
    ``train_split`` make the constant-trace row (left out, with a note, if that split has no labels).
    out: output directory (default ``RUN/eval``, or ``./eval`` without ``run``).
    run: run directory of ``ctjax train`` whose model gives the trained rows (``load_model_methods``);
    goal_pose_run: a second run whose model gives the two "w/ goal pose" rows instead;
    methods: further rows ``{name: callable(batch) -> pixel traces [B, E, N, 2]}`` (after the trained ones);
    baselines_only: only the reference rows (then ``run`` is not needed).
    batch_size, max_samples, grid_gt, score_resolution: ``evaluate_methods``'.
    bootstrap: paired bootstrap replicates for the intervals (0: none), drawn from ``bootstrap_seed``.
    closed_loop_eval: also execute traces (SR / SPL / STT) of ``closed_loop_methods`` (names, or one
    comma-separated string; the straight line when none of them was evaluated) on the first ``closed_loop_samples`` samples, ``trials`` perturbed starts each.
    rerun: record the first ``rerun`` samples in ``eval.rrd`` (0: none).

    Returns a ``BenchmarkRun``; raises ``UserError`` naming the argument on bad input.
    """
    out = Path(out) if out else (Path(run) / "eval" if run else Path("eval"))
    if train_split == split:
        raise UserError(f"train_split {train_split}: is the evaluated split; the constant trace is the mean of "
                        "the TRAINING labels")
    if bootstrap < 0:
        raise UserError(f"bootstrap {bootstrap}: expected a number of replicates >= 0")
    rows: dict[str, BatchMethod] = {}
    if not baselines_only:
        if not run:
            raise UserError("run: required to evaluate the trained methods (or pass baselines_only=True)")
        rows.update(_trained_methods(run, goal_pose_run))
    rows.update(methods or {})
    try:
        test = open_split(data, split)
    except (OSError, ValueError, KeyError) as e:  # DatasetError is a ValueError
        raise UserError(f"data {data} split {split}: {e}") from e
    if len(test) == 0:
        raise UserError(f"split {split}: no samples in {data}")
    notes = []
    try:
        train = open_split(data, train_split)
        if len(train) == 0:
            raise ValueError("no samples")
        references = reference_methods(train)
    except (OSError, ValueError, KeyError) as e:  # e.g. an unlabeled dataset: the other rows still make sense
        references = reference_methods(None)
        notes.append(f"constant trace left out: train_split {train_split}: {e}")
    meta = {"data": str(data), "split": split, "train_split": train_split, "run": None if run is None else str(run),
            "goal_pose_run": None if goal_pose_run is None else str(goal_pose_run), "grid_gt": grid_gt,
            "notes": notes}
    seed = _run_seed(run)
    if seed is not None:
        meta["seed"] = seed
    result = evaluate(test, {**references, **rows}, references=False, batch_size=batch_size, grid_gt=grid_gt,
                      max_samples=max_samples, score_resolution=score_resolution, progress=progress, meta=meta)
    res = BenchmarkRun(out=out, report=result, notes=list(notes))
    if result.cost_differs is not None:
        result.table["embodiment_spread"] = {m: embodiment_spread(p, result.cost_differs)
                                             for m, p in result.predictions.items()}
    md, js = tables.write_table(result.table, out)
    rep_path = result.save(out / "report.json")
    res.files += [md, js, rep_path]
    intervals = stats.compare(result, n_boot=bootstrap, seed=bootstrap_seed) if bootstrap > 0 else []
    res.intervals = intervals
    seed_label = str(result.meta.get("seed", "-"))
    if intervals:
        (out / "intervals.md").write_text(tables.intervals_markdown({seed_label: intervals}), encoding="utf-8")
        (out / "intervals.json").write_text(json.dumps(tables.json_safe(intervals), indent=2, allow_nan=False) + "\n",
                                            encoding="utf-8")
        res.files += [out / "intervals.md", out / "intervals.json"]
    res.files += _write_figures(result, test[0], intervals, out, bootstrap=bootstrap, bootstrap_seed=bootstrap_seed)
    res.text.append(tables.to_markdown(result.table))
    if tables.extra_markdown(result.table):
        res.text.append(tables.extra_markdown(result.table))
    res.text.append(f"{len(result.sample_ids)} samples, {result.skipped} (sample, embodiment) pairs without ground "
                    "truth skipped")
    if intervals:
        res.text.append(tables.intervals_markdown({seed_label: intervals}))
    for m, sp in result.table.get("embodiment_spread", {}).items():
        res.text.append(f"{m}: traces differ by {sp['differing_cost']:.2f} px between embodiments whose cost maps "
                        f"differ ({sp['pairs_differing']} pairs), {sp['equal_cost']:.2f} px where they are equal "
                        f"({sp['pairs_equal']})")
    if rerun > 0:
        res.files.append(figures.write_rerun(out / "eval.rrd", _rerun_samples(test, result, rerun)))
    if closed_loop_eval:
        names = closed_loop_methods.split(",") if isinstance(closed_loop_methods, str) else closed_loop_methods
        wanted = [m.strip() for m in names if m.strip()]
        chosen = {m: result.predictions[m] for m in wanted if m in result.predictions} or {
            STRAIGHT: result.predictions[STRAIGHT]}
        n = min(len(result.sample_ids), max(1, closed_loop_samples))
        scenes = [test[i] for i in range(n)]
        chosen = {m: p[:n] for m, p in chosen.items()}
        try:
            cl = closed_loop.evaluate_closed_loop(chosen, scenes, n_trials=trials, convention=camera_convention,
                                                  progress=progress)
        except (KeyError, ValueError) as e:
            raise UserError(f"closed loop: {e}") from e
        res.closed_loop = cl
        (out / "closed_loop.json").write_text(json.dumps(tables.json_safe(cl), indent=2) + "\n")
        (out / "closed_loop.md").write_text(tables.closed_loop_markdown(cl))
        res.files += [out / "closed_loop.json", out / "closed_loop.md"]
        res.text.append(tables.closed_loop_markdown(cl))
    res.text.append(f"wrote {md}, {js}, {rep_path.name} and figures into {out}")
    return res


def _write_figures(result: BenchmarkReport, first: Mapping, intervals: list, out: Path, *, bootstrap: int,
                   bootstrap_seed: int) -> list[Path]:
    """The PNGs of ``run_benchmark``: score bars (total and embodiments; categories) with each method's
    bootstrap interval as error bars, the paired intervals, object selection when the table has it, and
    one four-embodiment figure per method on the first sample."""
    n_boot = min(bootstrap, 2_000)
    err = stats.method_intervals(result, n_boot=n_boot, seed=bootstrap_seed) if n_boot > 0 else None
    note = (f"Error bars: 95 % bootstrap interval of the mean over the {len(result.sample_ids)} test samples "
            f"({n_boot} replicates)." if err else "No error bars (bootstrap 0).")
    cap = f"Calibrated score: the vertical centre line scores 0 on average, a ground-truth trace 100. {note}"
    files = [figures.bar_chart(result.table, out / "bars_embodiments.png", columns=tables.COLUMNS[:5], intervals=err,
                               title="NaviTrace score (calibrated): total and per embodiment", caption=cap),
             figures.bar_chart(result.table, out / "bars_categories.png", columns=tables.COLUMNS[5:], intervals=err,
                               title="NaviTrace score (calibrated) per scenario category", caption=cap, max_panels=4)]
    if intervals:
        files.append(figures.intervals_chart(intervals, out / "intervals.png"))
    sel = figures.object_selection_chart(result.table, out / "object_selection.png", max_panels=4)
    if sel is not None:
        files.append(sel)
    for m, p in result.predictions.items():
        safe = "".join(ch if ch.isalnum() else "_" for ch in m)
        files.append(figures.four_embodiments_figure(
            np.asarray(first["rgb"]), p[0], out / f"four_embodiments_{safe}.png", title=m,
            instruction=first.get("instruction") or None, goal_px=first.get("goal_px")))
    return files


# ---------------------------------------------------------------- real NaviTrace predictions, seed aggregates


def _check_prediction_rows(preds, samples, path) -> str | None:
    """Why a prediction file cannot be scored against `samples` (None if it can): a row whose sample_id is
    not in the data, a row whose embodiment's ground truth is hidden, or the same (sample_id, embodiment)
    twice (it would be counted twice)."""
    seen: dict[tuple[str, str], int] = {}
    for row, p in enumerate(preds, start=1):  # data rows of the TSV, after its header
        if p.sample_id not in samples:
            return (f"predictions {path} row {row}: sample_id {p.sample_id!r} is not in the NaviTrace data "
                    f"({len(samples)} samples); expected the ids of the parquet files given")
        name = navitrace_name(p.embodiment)
        if samples[p.sample_id].ground_truth.get(name) is None:
            return (f"predictions {path} row {row}: sample {p.sample_id!r} has no public ground truth "
                    f"for {name!r} (hidden test split?); only samples with ground truth can be scored locally")
        key = (p.sample_id, name)
        if key in seen:
            return (f"predictions {path} row {row}: a second prediction for sample {p.sample_id!r}, "
                    f"{name!r} (first in row {seen[key]}); expected one row per sample and embodiment")
        seen[key] = row
    return None


def score_navitrace(predictions: str | os.PathLike, data: str | os.PathLike, *, out: str | os.PathLike = "eval",
                    progress: bool = True) -> BenchmarkRun:
    """Score a NaviTrace prediction TSV (``predictions``) against NaviTrace parquet ``data`` (file or
    directory) with the official normaliser; writes ``OUT/navitrace.md`` / ``.json``, ``navitrace_bars.png``
    and ``navitrace_scores.tsv``. The table is ``BenchmarkRun.aggregate``."""
    out = Path(out)
    try:
        preds = navitrace.read_predictions(predictions)
        samples = navitrace.load_navitrace(data)
    except (OSError, ValueError) as e:
        raise UserError(str(e)) from e
    problem = _check_prediction_rows(preds, samples, predictions)
    if problem:
        raise UserError(problem)
    scored = navitrace.score_predictions(preds, samples, progress=progress)
    name = Path(predictions).stem
    table = tables.build_table({name: scored}, normaliser={"value": navitrace.MAX_RAW, "kind": "official NaviTrace"})
    md, js = tables.write_table(table, out, stem="navitrace")  # creates out
    figures.bar_chart(table, out / "navitrace_bars.png")
    with open(out / "navitrace_scores.tsv", "w", encoding="utf-8") as f:
        f.write("sample_id\tembodiment\tscore\n")
        for r in scored:
            f.write(f"{r.sample_id}\t{r.embodiment}\t{'' if math.isnan(r.score) else repr(r.score)}\n")
    return BenchmarkRun(out=out, aggregate=table, files=[md, js, out / "navitrace_bars.png", out / "navitrace_scores.tsv"],
                        text=[tables.to_markdown(table),
                              f"invalid predictions: {table['rows'][0]['invalid']}; wrote {md}, {js}"])


def aggregate_reports(reports: Sequence[str | os.PathLike], *, out: str | os.PathLike = "eval",
                      bootstrap: int = 10_000, bootstrap_seed: int = 0) -> BenchmarkRun:
    """Aggregate the ``report.json`` of several seeds' runs into ``OUT/seeds.md`` / ``.json`` (mean ± std,
    min..max per cell; paired intervals per seed unless ``bootstrap`` is 0) and ``seeds_bars.png`` /
    ``seeds_intervals.png``. ``BenchmarkRun.aggregate`` is
    ``stats.aggregate_seeds``' result, ``intervals`` ``{seed label: [...]}``."""
    if not reports:
        raise UserError("reports: empty; expected the report.json of one or more `ctjax eval` runs")
    if bootstrap < 0:
        raise UserError(f"bootstrap {bootstrap}: expected a number of replicates >= 0")
    out = Path(out)
    loaded, labels = [], []
    for path in reports:
        try:
            r = report_mod.load(path)
        except (OSError, ValueError, KeyError) as e:
            raise UserError(f"reports: {path}: {e}") from e
        loaded.append(r)
        label = str(r.meta.get("seed", Path(path).parent.name or path))
        labels.append(label if label not in labels else f"{label}#{len(labels)}")  # two runs of one seed
    agg = stats.aggregate_seeds(loaded, labels=labels)
    intervals = {}
    if bootstrap > 0:
        for lab, r in zip(labels, loaded):
            intervals[str(lab)] = stats.compare(r, n_boot=bootstrap, seed=bootstrap_seed)
    md, js = tables.write_seed_tables(agg, intervals, out)
    files = [md, js, figures.seeds_bar_chart(agg, out / "seeds_bars.png")]
    if any(intervals.values()):
        files.append(figures.intervals_chart(intervals, out / "seeds_intervals.png"))
    text = [tables.seeds_markdown(agg)]
    if agg.get("extra_columns"):
        text.append(tables.seeds_markdown(agg, columns=agg["extra_columns"]))
    if intervals:
        text.append(tables.intervals_markdown(intervals))
    text.append(f"wrote {md}, {js}")
    return BenchmarkRun(out=out, intervals=intervals, aggregate=agg, files=files, text=text)
