"""Scoring a split: ``evaluate`` (the given methods plus the reference rows, one ``BenchmarkReport``) and
its runner ``evaluate_methods``, the ground truths, and the embodiment-spread check. The benchmark
(``ctjax.eval.benchmark``) builds on these; its module docstring describes the method seam, the batch keys
and the ground truths.

A method maps a batch (``collate`` of prepared sample dicts) to pixel traces ``[B, E, N, 2]`` at the
resolution of ``batch["seg"]`` (``[x, y] = [col, row]``, centres at half-integers). Ground truths, in this
order: the labeler's trace (``ref_traces[e]`` unless ``label_status[e]`` says there is none), then the
optimal 8-connected grid path (``grid_reference_traces``); a (sample, embodiment) with neither is skipped.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from ctjax import console
from ctjax.conventions import NO_TRACE_STATUS, xy_to_px
from ctjax.embodiments import EMBODIMENTS, embodiment_id, navitrace_name
from ctjax.eval import navitrace, selection, tables
from ctjax.eval.baselines import N_POINTS, BatchMethod, planner_reference, reference_methods, vertical_line
from ctjax.eval.report import BenchmarkReport, calibrated_normaliser
from data_pipeline.costmap import cost_maps as labeler_cost_maps
from data_pipeline.grid_planner import grid_plan
from data_pipeline.rrt_star import PAPER

VERTICAL, PLANNER = tables.VERTICAL, tables.PLANNER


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


def prepare_sample(sample: Mapping, emb: Sequence[int], *, grid_gt: bool = True) -> dict:
    """A copy of ``sample`` with what scoring needs: the required fields checked, the labeler's cost maps
    of an unlabeled sample, the grid-planner GT (``grid_gt``) and NaN traces where a GT is absent."""
    s = dict(sample)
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
    return s


def score_sample(s: Mapping, traces: Mapping[str, np.ndarray], emb: Sequence[int], size: tuple[int, int],
                 score_size: tuple[int, int]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(has_gt bool [E'], {method: raw error [E']}) of one prepared sample over the embodiments ``emb``:
    each method's pixel traces ``[E, N, 2]`` at ``size`` = (w, h) scaled to ``score_size`` = (sw, sh), the
    label mask upsampled by nearest pixel centre; NaN where the (sample, embodiment) has no GT."""
    (w, h), (sw, sh) = size, score_size
    mask = np.asarray(s["seg"])
    if (sw, sh) != (w, h):
        rows_ = ((np.arange(sh) + 0.5) * h / sh).astype(np.int64)
        cols_ = ((np.arange(sw) + 0.5) * w / sw).astype(np.int64)
        mask = mask[rows_][:, cols_]
    gt_row = np.zeros(len(emb), bool)
    raw_row = {m: np.full(len(emb), np.nan) for m in traces}
    for j, e in enumerate(emb):
        gts = ground_truths_px(s, e, sw, sh)
        if not gts:
            continue
        gt_row[j] = True
        pens = [navitrace.SparsePenaltyMap(mask, g, e) for g in gts]  # shared by every method
        for m, tr in traces.items():
            pred = tr[e] * [sw / w, sh / h]
            raw_row[m][j] = navitrace.raw_score(pred, gts, mask, e, penalty_maps=pens)
    return gt_row, raw_row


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
        samples = [prepare_sample(dataset_split[i], emb, grid_gt=grid_gt)
                   for i in range(lo, min(n, lo + batch_size))]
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
            gt_row, raw_row = score_sample(s, {m: out[m][b] for m in run}, emb, (w, h), (sw, sh))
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



def table_order(names: Iterable[str]) -> list[str]:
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
    ordered = {m: all_methods[m] for m in table_order(all_methods)}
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
