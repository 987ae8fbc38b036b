"""``ctjax data stats``: does a dataset contain the phenomenon the benchmark is about? (issue 31)

    from ctjax.eval import data_stats
    rep = data_stats.compute("data")                # a report dict (JSON-ready after tables.json_safe)
    print(data_stats.to_markdown(rep)); data_stats.write_json(rep, "stats.json")

The figures, overall and per layout (meta ``layout``), per NaviTrace category (a task counts in each of its
categories) and per description tier (``target.tier``; ``"untagged"`` on v1 data):

* ``straight`` / ``constant`` / ``agnostic`` / ``ceiling``: calibrated Total of the straight line to the
  goal pixel, of the constant trace (mean of the TRAINING split's labels), of a perfect
  embodiment-agnostic proposer (the labeler's ``agnostic_traces``, the RRT* trace on the hard-obstacle
  cost shared by every embodiment, scored against each embodiment's labels; the straight line where the
  labeler found none) and of the labels themselves (the benchmark's planner reference, the ceiling).
  They are the benchmark's own rows, scorer and calibration (``ctjax.eval.benchmark.evaluate``, scored at
  ``score_resolution``, 1024 by default like the issue's figures). ``agnostic_gain`` = agnostic -
  straight (what knowing the obstacles adds), ``refiner_headroom`` = ceiling - agnostic (what a perfect
  embodiment-specific refiner could add on top of a perfect agnostic proposer).
* ``selection_straight`` (and ``selection`` per scored row): object-selection accuracy
  (``ctjax.eval.selection``) over the (task, embodiment) predictions of tasks with >= 2 candidates;
  ``multi_candidate_tasks`` counts those tasks, ``selection_source`` says where the goal points came from.
* ``deviation_median`` (% of the image side): median over usable labels of the largest distance of a
  label's waypoints from the straight segment start_px -> goal_px (the distance to the segment, i.e.
  perpendicular where the foot falls on it; the maximum over a polyline is at a vertex, so the waypoints
  give it exactly); ``deviation_gt5``: share of usable (task, embodiment) labels deviating > 5 %.
* ``pairwise_distance``: mean over tasks and embodiment pairs (both usable) of the mean waypoint
  distance between their labels, % of the image side.
* ``human_legged_differ``: share of tasks (both labels usable) whose human and legged labels are more than
  2 % of the image side apart (mean waypoint distance).
* ``coverage_ge64``: share of tasks whose target covers >= 64 px of the 64 x 64 model input, counted as
  the target's instance pixels at the render resolution R times (64 / R)^2 (not on a downsampled map);
  ``coverage_p10``: the 10th percentile of that count.
* ``goal_offset_median`` / ``goal_offset_p90`` (% of the image side): distance of the goal pixel from the
  target's visible instance-mask bottom centre (``ctjax.eval.selection.mask_bottom_centre``), the point a
  trace to "the right object's base" would end at.
* per embodiment (``embodiments``): the straight line's and the agnostic proposer's score, the headroom
  100 - agnostic, the deviation figures, ``label_to_agnostic`` (mean waypoint distance of the label from
  the agnostic trace, % of the image side: how far this embodiment's labels leave the agnostic trace) and
  the usable share.
* ``usable``: share of (task, embodiment) labels with a usable status (``label_status`` not 1 "no path"
  or 5 "no free space", trace finite); ``usable_tasks``: share of tasks usable for every embodiment.

Image side = the render resolution (square images). Every figure is NaN (``null`` in JSON) where its
group has nothing to average. Bad input raises ``ctjax.errors.UserError`` naming the argument.
"""

from __future__ import annotations

import datetime
import itertools
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ctjax.conventions import NO_TRACE_STATUS, xy_to_px
from ctjax.embodiments import embodiment_id
from ctjax.errors import UserError
from ctjax.eval import benchmark, navitrace, selection, tables
from ctjax.eval.baselines import BatchMethod, straight_line
from data_pipeline import dataset as D

SCHEMA = "ctjax.data_stats/1"
AGNOSTIC = "perfect agnostic proposer (labeler's agnostic trace)"
DEVIATION_THRESHOLD = 5.0  # % of the image side
DIFFER_THRESHOLD = 2.0  # % of the image side
COVERAGE_PX = 64  # pixels of the 64 x 64 model input
MODEL_INPUT = 64

#: the figures of issue 31's table in its order: (key, label, unit)
FIGURES: tuple[tuple[str, str, str], ...] = (
    ("straight", "straight line to the goal pixel, calibrated Total", ""),
    ("constant", "constant trace (train mean), calibrated Total", ""),
    ("deviation_median", "median max-perpendicular deviation of a label from the start->goal segment", "%"),
    ("deviation_gt5", "share of (task, embodiment) labels deviating > 5 % of the image", "%"),
    ("pairwise_distance", "mean pairwise waypoint distance between two embodiments' labels, same task", "%"),
    ("human_legged_differ", "tasks whose human and legged labels differ (> 2 % of the image)", "%"),
    ("coverage_ge64", "targets covering >= 64 px in the 64x64 model input", "%"),
    ("coverage_p10", "p10 of the target's pixels in the 64x64 input", "px"),
    ("goal_offset_median", "median distance of the goal pixel from the target's mask bottom centre", "%"),
    ("goal_offset_p90", "p90 of that distance", "%"),
    ("usable", "(task, embodiment) labels usable", "%"),
    ("usable_tasks", "tasks usable for every embodiment", "%"),
    ("agnostic", "perfect agnostic proposer, calibrated Total", ""),
    ("ceiling", "the labels themselves (ceiling), calibrated Total", ""),
    ("agnostic_gain", "agnostic proposer - straight line", ""),
    ("refiner_headroom", "ceiling - agnostic proposer (what a perfect refiner could add)", ""),
    ("selection_straight", "object-selection accuracy of the straight line (multi-candidate tasks)", "%"),
    ("multi_candidate_tasks", "tasks with >= 2 candidates", ""),
    ("samples", "tasks", ""),
)
#: the short column names of the per-group tables
GROUP_COLUMNS: tuple[tuple[str, str], ...] = (
    ("samples", "tasks"), ("straight", "straight"), ("constant", "constant"), ("agnostic", "agnostic"),
    ("ceiling", "ceiling"), ("deviation_median", "dev med %"), ("deviation_gt5", "dev>5 %"),
    ("pairwise_distance", "pair dist %"), ("human_legged_differ", "H/L differ %"),
    ("coverage_ge64", "cov>=64 %"), ("coverage_p10", "cov p10 px"), ("usable", "usable %"),
    ("selection_straight", "sel. straight %"), ("multi_candidate_tasks", "multi-cand."),
)


# ---------------------------------------------------------------- geometry of the labels


def usable_mask(ref_traces: np.ndarray, status: np.ndarray | None) -> np.ndarray:
    """Bool ``[..., E]``: the label exists (status not 1 or 5) and is finite."""
    ok = np.isfinite(np.asarray(ref_traces, np.float64)).all(axis=(-1, -2))
    if status is not None:
        ok &= ~np.isin(np.asarray(status), NO_TRACE_STATUS)
    return ok


def segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance of points ``[..., 2]`` to the segment a -> b (``[..., 2]``, broadcast); a
    degenerate segment is its point."""
    p, a, b = (np.asarray(x, np.float64) for x in (points, a, b))
    ab = b - a
    den = (ab * ab).sum(-1)
    t = np.where(den > 0, ((p - a) * ab).sum(-1) / np.where(den > 0, den, 1.0), 0.0)
    foot = a + np.clip(t, 0.0, 1.0)[..., None] * ab
    return np.linalg.norm(p - foot, axis=-1)


def max_deviation_px(traces_px: np.ndarray, start_px: np.ndarray, goal_px: np.ndarray) -> np.ndarray:
    """Largest distance ``[...]`` of a pixel trace's waypoints ``[..., N, 2]`` from the segment start -> goal
    (``[..., 2]``, broadcast over the trace axis)."""
    s = np.asarray(start_px, np.float64)[..., None, :]
    g = np.asarray(goal_px, np.float64)[..., None, :]
    return segment_distance(traces_px, s, g).max(axis=-1)


def mean_waypoint_distance(a_px: np.ndarray, b_px: np.ndarray) -> np.ndarray:
    """Mean over waypoints of ``|a_i - b_i|`` for traces ``[..., N, 2]``."""
    return np.linalg.norm(np.asarray(a_px, np.float64) - np.asarray(b_px, np.float64), axis=-1).mean(-1)


def label_geometry(ref_traces: np.ndarray, status: np.ndarray | None, start_px: np.ndarray, goal_px: np.ndarray,
                   resolution: int) -> dict[str, np.ndarray]:
    """Per-task label figures in % of the image side (NaN where a label is unusable):

    ``deviation [S, E]`` (max distance from the start->goal segment), ``pair_distance [S, P]`` (mean
    waypoint distance of each embodiment pair ``i < j``, ``P = E (E - 1) / 2``), ``human_legged [S]`` and
    ``usable [S, E]`` (bool). ``ref_traces`` normalised ``[S, E, N, 2]``, pixels at ``resolution``."""
    ref = np.asarray(ref_traces, np.float64)
    ok = usable_mask(ref, status)
    px = xy_to_px(ref, resolution, resolution)
    pct = 100.0 / resolution
    dev = max_deviation_px(px, np.asarray(start_px)[:, None], np.asarray(goal_px)[:, None]) * pct
    dev = np.where(ok, dev, np.nan)
    n_e = ref.shape[1]
    pairs = list(itertools.combinations(range(n_e), 2))
    pd = np.stack([np.where(ok[:, i] & ok[:, j], mean_waypoint_distance(px[:, i], px[:, j]) * pct, np.nan)
                   for i, j in pairs], axis=1) if pairs else np.zeros((len(ref), 0))
    h, lg = embodiment_id("human"), embodiment_id("legged")
    hl = pd[:, pairs.index((min(h, lg), max(h, lg)))] if n_e > max(h, lg) else np.full(len(ref), np.nan)
    return {"deviation": dev, "pair_distance": pd, "human_legged": hl, "usable": ok}


def goal_offset(instance: np.ndarray, target_inst: Sequence[int | None], goal_px: np.ndarray) -> np.ndarray:
    """Distance ``[S]`` (pixels at the render resolution) of each goal pixel from its target's visible
    instance-mask bottom centre; NaN without a target id or a visible target pixel."""
    out = np.full(len(goal_px), np.nan)
    for i, t in enumerate(target_inst):
        base = None if t is None else selection.mask_bottom_centre(instance[i], int(t))
        if base is not None:
            out[i] = float(np.linalg.norm(np.asarray(goal_px[i], np.float64) - base))
    return out


def target_coverage(instance: np.ndarray, target_inst: Sequence[int | None]) -> np.ndarray:
    """Target pixels in the 64 x 64 model input per task: the count of ``instance == target`` at the render
    resolution times ``(64 / R)^2`` (float ``[S]``; NaN for a task without a target id)."""
    inst = np.asarray(instance)
    r = inst.shape[-1]
    out = np.full(len(inst), np.nan)
    for i, t in enumerate(target_inst):
        if t is not None:
            out[i] = float(np.count_nonzero(inst[i] == int(t))) * (MODEL_INPUT / r) ** 2
    return out


# ---------------------------------------------------------------- the scored rows


def agnostic_method(batch: Mapping) -> np.ndarray:
    """The labeler's agnostic trace (``agnostic_traces``, normalised ``[B, N, 2]``) in pixels for every
    embodiment; the straight line to the goal where it has none (``agnostic_status`` 1 or 5, not finite)."""
    h, w = np.asarray(batch["seg"]).shape[1:3]
    line = straight_line(batch)
    if batch.get("agnostic_traces") is None:
        return line
    ag = xy_to_px(np.asarray(batch["agnostic_traces"], np.float64), w, h)  # [B, N, 2]
    ok = usable_mask(ag[:, None], None if batch.get("agnostic_status") is None
                     else np.asarray(batch["agnostic_status"])[:, None])[:, 0]
    if ag.shape[1] != line.shape[2]:
        return line
    out = line.copy()
    out[ok] = ag[ok][:, None]
    return out


def _group_mean(values: np.ndarray, idx: np.ndarray) -> float:
    v = np.asarray(values, np.float64)[idx]
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else math.nan


def _share(values: np.ndarray, idx: np.ndarray, thr: float, *, ge: bool = False) -> float:
    v = np.asarray(values, np.float64)[idx]
    v = v[np.isfinite(v)]
    if not v.size:
        return math.nan
    return float(100.0 * np.mean(v >= thr if ge else v > thr))


def _quantile(values: np.ndarray, idx: np.ndarray, q: float) -> float:
    v = np.asarray(values, np.float64)[idx]
    v = v[np.isfinite(v)]
    return float(np.quantile(v, q)) if v.size else math.nan


def _figures(idx: np.ndarray, per: Mapping[str, np.ndarray], scores: Mapping[str, np.ndarray],
             has_gt: np.ndarray, sel: Mapping[str, np.ndarray], multi: np.ndarray) -> dict:
    """The figures of one group of tasks (indices ``idx`` into the per-task arrays)."""
    out: dict = {"samples": int(len(idx))}
    for m, sc in scores.items():
        v = np.where(has_gt[idx], sc[idx], np.nan)
        out[f"score:{m}"] = _group_mean(v, slice(None))
    dev = per["deviation"][idx]
    out["deviation_median"] = _quantile(dev.ravel(), slice(None), 0.5)
    out["deviation_gt5"] = _share(dev.ravel(), slice(None), DEVIATION_THRESHOLD)
    out["pairwise_distance"] = _group_mean(per["pair_distance"][idx].ravel(), slice(None))
    out["human_legged_differ"] = _share(per["human_legged"], idx, DIFFER_THRESHOLD)
    out["coverage_ge64"] = _share(per["coverage"], idx, COVERAGE_PX, ge=True)
    out["coverage_p10"] = _quantile(per["coverage"], idx, 0.1)
    out["goal_offset_median"] = _quantile(per["goal_offset"], idx, 0.5)
    out["goal_offset_p90"] = _quantile(per["goal_offset"], idx, 0.9)
    us = per["usable"][idx]
    out["usable"] = float(100.0 * us.mean()) if us.size else math.nan
    out["usable_tasks"] = float(100.0 * us.all(axis=1).mean()) if us.size else math.nan
    out["multi_candidate_tasks"] = int(multi[idx].sum())
    out["selection"] = {m: (float(100.0 * np.nanmean(s[idx])) if np.isfinite(s[idx]).any() else math.nan)
                        for m, s in sel.items()}
    return out


def _named(out: dict) -> dict:
    """Adds the table's named scores (straight, constant, agnostic, ceiling, gains) to a group's figures."""
    s = lambda m: out.get(f"score:{m}", math.nan)  # noqa: E731
    out["straight"], out["constant"] = s(benchmark.STRAIGHT), s(benchmark.CONSTANT)
    out["agnostic"], out["ceiling"] = s(AGNOSTIC), s(benchmark.PLANNER)
    out["agnostic_gain"] = out["agnostic"] - out["straight"]
    out["refiner_headroom"] = out["ceiling"] - out["agnostic"]
    out["selection_straight"] = out["selection"].get(benchmark.STRAIGHT, math.nan)
    return out


def compute(data: str | os.PathLike, *, split: str | None = None, train_split: str = "train",
            score_resolution: int | None = 1024, methods: Mapping[str, BatchMethod] | None = None,
            batch_size: int = 16, max_samples: int | None = None, progress: bool = True) -> dict:
    """The data stats of a dataset directory (module docstring) as a report dict.

    split: one split (``"test"``...) or None for every sample. train_split: the split whose mean labels make
    the constant trace (its row is left out, with a note, if it has no labels). score_resolution: the
    scoring frame (None: the render resolution). methods: further rows ``{name: callable(batch) -> pixel
    traces [B, E, N, 2]}`` scored and object-selection-rated beside the references."""
    try:
        ds = D.open(data)
    except (OSError, ValueError) as e:
        raise UserError(f"data {data}: {e}") from e
    if split is not None and split not in ds.manifest["splits"]:
        raise UserError(f"split {split}: not in {data} (has {sorted(ds.manifest['splits'])})")
    idx = np.arange(len(ds)) if split is None else ds.split_indices(split)
    if max_samples is not None:
        idx = idx[:max_samples]
    if len(idx) == 0:
        raise UserError(f"data {data}: no samples{'' if split is None else f' in split {split}'}")
    unlabelled = [s["name"] for s in ds.manifest["shards"] if "labels" not in s.get("layers", [])]
    if unlabelled:
        raise UserError(f"data {data}: shard(s) {unlabelled[:3]} have no labels layer; run `ctjax label --data "
                        f"{data}` first")
    r = ds.resolution
    view = D.SplitView(ds, idx)
    arr = ds.arrays(["ref_traces", "label_status", "start_px", "goal_px", "instance", "agnostic_traces",
                     "agnostic_status"], split)  # rows in increasing global index, as idx
    arr = {k: v[: len(idx)] for k, v in arr.items()}
    all_meta = ds.meta()
    meta = [all_meta[int(i)] for i in idx]
    notes = []
    train = None
    if train_split in ds.manifest["splits"] and len(ds.split_indices(train_split)):
        train = D.SplitView(ds, ds.split_indices(train_split))
    else:
        notes.append(f"constant trace left out: no split {train_split!r} with samples")
    rows = {AGNOSTIC: agnostic_method, **(methods or {})}
    rep = benchmark.evaluate(view, rows, train_split=train, score_resolution=score_resolution,
                             batch_size=batch_size, progress=progress)
    geo = label_geometry(arr["ref_traces"], arr["label_status"], arr["start_px"], arr["goal_px"], r)
    target_ids = [(m.get("target") or {}).get("inst") for m in meta]
    geo["coverage"] = target_coverage(arr["instance"], target_ids)
    geo["goal_offset"] = goal_offset(arr["instance"], target_ids, arr["goal_px"]) * (100.0 / r)
    # object selection of every scored row: the benchmark's (ctjax.eval.selection), counted on tasks with
    # >= 2 candidate goal points
    multi = rep.n_candidates >= 2
    sel = {m: np.where(multi[:, None], a, np.nan) for m, a in rep.selected.items()}
    scores = {m: rep.scores(m) for m in rep.methods}
    groups: dict[str, dict[str, np.ndarray]] = {"layout": {}, "category": {}, "tier": {}}
    layouts = [str(m.get("layout", "?")) for m in meta]
    for name in dict.fromkeys(layouts):
        groups["layout"][name] = np.array([j for j, x in enumerate(layouts) if x == name], np.int64)
    cats = rep.categories
    for c in [*navitrace.CATEGORIES, *sorted({c for cs in cats for c in cs} - set(navitrace.CATEGORIES))]:
        members = np.array([j for j, cs in enumerate(cats) if c in cs], np.int64)
        if members.size:
            groups["category"][c] = members
    tiers = rep.tiers
    for t in selection.tier_order(tiers):
        groups["tier"][t] = np.array([j for j, x in enumerate(tiers) if x == t], np.int64)
    everything = np.arange(len(idx))
    out = {
        "schema": SCHEMA,
        "data": str(data), "split": split or "all", "samples": int(len(idx)), "resolution": r,
        "generator": _generator(ds, meta),
        "score_resolution": score_resolution or r, "normaliser": rep.calibration_info(),
        "rows": list(rep.methods),
        "selection_source": rep.selection_source or "none",
        "selection_counted": rep.selection_info(),
        "skipped_pairs": rep.skipped,
        "agnostic_fallback": int(np.sum(~usable_mask(arr["agnostic_traces"][:, None],
                                                     arr["agnostic_status"][:, None]))),
        "thresholds": {"deviation_pct": DEVIATION_THRESHOLD, "differ_pct": DIFFER_THRESHOLD,
                       "coverage_px": COVERAGE_PX, "model_input": MODEL_INPUT,
                       "coverage_counted": f"instance pixels at {r} px x (64/{r})^2"},
        "notes": notes + list(rep.meta.get("notes", [])),
        "created": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "overall": _named(_figures(everything, geo, scores, rep.has_gt, sel, multi)),
        "groups": {g: {k: _named(_figures(v, geo, scores, rep.has_gt, sel, multi)) for k, v in d.items()}
                   for g, d in groups.items()},
        "embodiments": _per_embodiment(rep, geo, arr, r),
    }
    return out


def _per_embodiment(rep, geo: Mapping[str, np.ndarray], arr: Mapping[str, np.ndarray], r: int) -> dict:
    """Per embodiment (NaviTrace names): the straight line's and the agnostic proposer's calibrated score,
    the refiner headroom (100 - agnostic), the label deviation figures, the mean waypoint distance of the
    label from the agnostic trace (% of R, tasks where both exist: how far this embodiment's labels leave
    the agnostic trace) and the usable share."""
    ag = xy_to_px(np.asarray(arr["agnostic_traces"], np.float64), r, r)
    ag_ok = usable_mask(arr["agnostic_traces"][:, None], arr["agnostic_status"][:, None])[:, 0]
    ref = xy_to_px(np.asarray(arr["ref_traces"], np.float64), r, r)
    out = {}
    for j, name in enumerate(rep.embodiments):
        ok = geo["usable"][:, j]
        mean = lambda m: _group_mean(np.where(rep.has_gt[:, j], rep.scores(m)[:, j], np.nan), slice(None))  # noqa: E731
        dev = geo["deviation"][:, j]
        dist = np.where(ok & ag_ok, mean_waypoint_distance(ref[:, j], ag) * 100.0 / r, np.nan)
        f = {"straight": mean(benchmark.STRAIGHT), "agnostic": mean(AGNOSTIC)}
        f["refiner_headroom"] = 100.0 - f["agnostic"]
        f.update(deviation_median=_quantile(dev, slice(None), 0.5),
                 deviation_gt5=_share(dev, slice(None), DEVIATION_THRESHOLD),
                 label_to_agnostic=_group_mean(dist, slice(None)), usable=float(100.0 * ok.mean()))
        out[name] = f
    return out


def _generator(ds, meta) -> str:
    gens = {str(m.get("generator") or "v1") for m in meta}
    return ", ".join(sorted(gens))


# ---------------------------------------------------------------- writers


def _fmt(v, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(int(v))
    v = float(v) + 0.0  # no "-0.00"
    text = f"{v:.1f}" if unit in ("%", "px") else f"{v:.2f}"
    return text[1:] if text.startswith("-") and float(text) == 0 else text


def _unit(key: str) -> str:
    """The unit of a per-group column: % for shares and % of the image, px for the coverage p10."""
    return "%" if "%" in dict(GROUP_COLUMNS)[key] else ("px" if key == "coverage_p10" else "")


def to_markdown(rep: Mapping) -> str:
    """The report as Markdown: the issue's table (overall), the per-row scores and selection accuracies,
    then one table per grouping (layout, category, tier)."""
    o = rep["overall"]
    lines = [f"## Data stats: {rep['data']} ({rep['split']}, {rep['samples']} tasks at {rep['resolution']} px, "
             f"generator {rep['generator']})", "",
             "| figure | value |", "|---|---:|"]
    for key, label, unit in FIGURES:
        text = _fmt(o.get(key), unit)
        lines.append(f"| {label} | {text}{' ' + unit if unit and text != 'n/a' else ''} |")
    lines += ["", "| row | calibrated Total | object selection % |", "|---|---:|---:|"]
    for m in rep["rows"]:
        lines.append(f"| {m} | {_fmt(o.get(f'score:{m}'))} | {_fmt(o['selection'].get(m), '%')} |")
    emb = rep.get("embodiments") or {}
    if emb:
        cols = (("straight", "straight", ""), ("agnostic", "agnostic", ""), ("refiner_headroom", "headroom", ""),
                ("deviation_median", "dev med %", "%"), ("deviation_gt5", "dev>5 %", "%"),
                ("label_to_agnostic", "label-agnostic %", "%"), ("usable", "usable %", "%"))
        lines += ["", "### Per embodiment", "", "| embodiment | " + " | ".join(c for _, c, _ in cols) + " |",
                  "|---|" + "|".join(["---:"] * len(cols)) + "|"]
        for name, f in emb.items():
            lines.append(f"| {name} | " + " | ".join(_fmt(f.get(k), u) for k, _, u in cols) + " |")
    for g, title in (("layout", "layout"), ("category", "NaviTrace category"), ("tier", "description tier")):
        d = rep["groups"].get(g, {})
        if not d:
            continue
        lines += ["", f"### Per {title}", "", "| " + title + " | " + " | ".join(c for _, c in GROUP_COLUMNS) + " |",
                  "|---|" + "|".join(["---:"] * len(GROUP_COLUMNS)) + "|"]
        for name, f in d.items():
            lines.append(f"| {name} | " + " | ".join(_fmt(f.get(k), _unit(k)) for k, _ in GROUP_COLUMNS) + " |")
    norm = rep["normaliser"]
    lines += ["", tables.normaliser_note(norm).split(" '")[0],
              f"Scored at {rep['score_resolution']} px; object selection over tasks with >= 2 candidates "
              f"({o['multi_candidate_tasks']} of {o['samples']}), goal points from {rep['selection_source']}. "
              f"Coverage: {rep['thresholds']['coverage_counted']}. Percentages of the image side or of the tasks "
              f"/ labels; 'agnostic' is the labeler's agnostic trace (straight line for "
              f"{rep['agnostic_fallback']} tasks without one)."]
    for n in rep.get("notes", []):
        lines.append(f"Note: {n}")
    return "\n".join(lines) + "\n"


def to_json(rep: Mapping) -> str:
    """Strict JSON text of the report (NaN as ``null``)."""
    return json.dumps(tables.json_safe(rep), indent=2, allow_nan=False) + "\n"


def write_json(rep: Mapping, path: str | os.PathLike) -> Path:
    """Write the report as JSON (temporary file, then renamed: never partial)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(to_json(rep), encoding="utf-8")
    os.replace(tmp, path)
    return path
