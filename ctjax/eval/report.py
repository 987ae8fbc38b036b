"""The benchmark's report: per-sample raw errors of every method, the calibrated normaliser, and the tables
built from them.

A ``BenchmarkReport`` keeps, for each method, the raw NaviTrace error (DTW + FDE + semantic penalty, min
over the ground truths) of every (sample, embodiment) as a float64 ``[S, E]`` array, so that scores under
any normaliser, tables, and statistics over samples or seeds (``ctjax.eval.stats``) can be computed after
the fact. It is written as strict JSON (``save`` / ``load``), never pickle.

Calibration (docs/architecture.md, "Benchmark score"): NaviTrace's normaliser 3234.75 is the mean raw
score of a vertical centre line on its own images. A synthetic split is calibrated the same way: the
normaliser is the mean raw score of the straight-ahead line (8 evenly spaced waypoints from the
normalised (x, y) = (0, +1) to (0, 0), i.e. bottom centre to image centre) over the split's scored
(sample, embodiment) rows at the scoring resolution. Then ``score = (normaliser - raw) / normaliser * 100``
puts that line at 0 on average (Total Score) and a perfect trace at 100; negative scores are allowed. The
official-normaliser total stays in the table as a second, labelled column.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from ctjax.eval import navitrace, selection, tables

SCHEMA = "ctjax.eval.report/1"


@dataclasses.dataclass(eq=False)  # arrays inside: identity, not element-wise ==
class BenchmarkReport:
    """Per-sample raw errors of every method on one split, with the normaliser that scores them.

    Fields:
      methods       table rows in order.
      sample_ids    ``[S]`` sample ids (str).
      embodiments   ``[E]`` NaviTrace names of the scored embodiments (ctjax order: Human, Legged Robot,
                    Wheeled Robot, Bicycle for the default four).
      categories    ``[S]`` canonical NaviTrace category names of each sample.
      raw           ``{method: float64 [S, E]}`` raw error; NaN where the pair has no ground truth
                    (``has_gt`` False) or the prediction is invalid.
      has_gt        bool ``[S, E]``: the pair has a ground truth and is scored (False ones are "skipped").
      normaliser    the calibrated normaliser (mean raw of ``calibration_method`` over the scored pairs),
                    or a fixed one if the caller passed it.
      calibration   how ``normaliser`` was obtained: ``{"method", "rows", "score_resolution", "kind"}``
                    with kind "calibrated" or "fixed".
      meta          free-form provenance (split, data directory, train split of the constant trace, ...).
      predictions   ``{method: [S, E, N, 2]}`` pixel traces at the render resolution (not saved).
      cost_differs  bool ``[S, E, E]`` (cost maps of embodiments i, j differ), None if unknown (not saved).
      tiers         ``[S]`` description tier of each sample's task (``ctjax.eval.selection.tier_of``:
                    ``target.tier``, "untagged" on v1 data), or None (a report of an older version).
      selected      ``{method: float64 [S, E]}`` object selection (``ctjax.eval.selection.correct``): 1.0 where
                    the prediction ends strictly nearest the target's goal point, 0.0 where another
                    candidate's is as near or nearer, NaN where it cannot be told. Empty if not computed.
      n_candidates  int ``[S]`` candidate goal points of each sample (0: unknown), or None.
      selection_source  where the goal points came from (``candidate_goals`` or the v1 mask fallback).

    Object selection is counted over the (sample, embodiment) predictions of samples with >= 2 candidates
    (a task with one candidate has nothing to choose between: left out, and its number reported).
    """

    methods: list[str]
    sample_ids: list[str]
    embodiments: list[str]
    categories: list[tuple[str, ...]]
    raw: dict[str, np.ndarray]
    has_gt: np.ndarray
    normaliser: float
    calibration: dict = dataclasses.field(default_factory=dict)
    meta: dict = dataclasses.field(default_factory=dict)
    predictions: dict[str, np.ndarray] = dataclasses.field(default_factory=dict, repr=False)
    cost_differs: np.ndarray | None = dataclasses.field(default=None, repr=False)
    tiers: list[str] | None = None
    selected: dict[str, np.ndarray] = dataclasses.field(default_factory=dict, repr=False)
    n_candidates: np.ndarray | None = None
    selection_source: str = ""

    def __post_init__(self):
        s, e = len(self.sample_ids), len(self.embodiments)
        self.has_gt = np.asarray(self.has_gt, dtype=bool).reshape(s, e)
        if len(self.categories) != s:
            raise ValueError(f"categories: {len(self.categories)} entries for {s} samples; expected one per sample")
        raw = {}
        for m in self.methods:
            if m not in self.raw:
                raise ValueError(f"raw: no scores for method {m!r}; expected one [S, E] array per method")
            a = np.asarray(self.raw[m], dtype=np.float64)
            if a.shape != (s, e):
                raise ValueError(f"raw[{m!r}]: shape {a.shape}; expected [S={s}, E={e}]")
            raw[m] = a
        self.raw = raw
        if self.tiers is not None:
            if len(self.tiers) != s:
                raise ValueError(f"tiers: {len(self.tiers)} entries for {s} samples; expected one per sample")
            self.tiers = [str(t) for t in self.tiers]
        sel = {}
        for m, a in self.selected.items():
            a = np.asarray(a, dtype=np.float64)
            if a.shape != (s, e):
                raise ValueError(f"selected[{m!r}]: shape {a.shape}; expected [S={s}, E={e}]")
            sel[m] = a
        self.selected = sel
        if self.n_candidates is not None:
            self.n_candidates = np.asarray(self.n_candidates, dtype=np.int64).reshape(s)
        try:
            norm = float(self.normaliser)
        except (TypeError, ValueError):
            norm = math.nan
        if not (math.isfinite(norm) and norm > 0):
            raise ValueError(f"normaliser: {self.normaliser!r}; expected a positive finite mean raw score")
        self.normaliser = norm

    # ------------------------------------------------------------ scores

    @property
    def skipped(self) -> int:
        """(sample, embodiment) pairs without any ground truth."""
        return int((~self.has_gt).sum())

    def scores(self, method: str, *, official: bool = False) -> np.ndarray:
        """float64 ``[S, E]`` scores of ``method``: calibrated (default) or with NaviTrace's 3234.75; NaN
        where not scored or invalid."""
        if method not in self.raw:
            raise KeyError(f"method {method!r}: not in the report (has {self.methods})")
        norm = navitrace.MAX_RAW if official else self.normaliser
        return navitrace.raw_to_score(self.raw[method], norm)

    def scored_rows(self, *, official: bool = False) -> dict[str, list[navitrace.ScoredRow]]:
        """``{method: [ScoredRow]}`` over the pairs with a ground truth, sample-major (for ``summarize``)."""
        out = {}
        pairs = np.argwhere(self.has_gt)
        for m in self.methods:
            sc = self.scores(m, official=official)
            out[m] = [navitrace.ScoredRow(self.sample_ids[i], self.embodiments[j], self.categories[i],
                                          float(sc[i, j])) for i, j in pairs]
        return out

    @cached_property
    def rows(self) -> dict[str, list[navitrace.ScoredRow]]:
        """Calibrated ``ScoredRow`` lists per method (the table's scores)."""
        return self.scored_rows()

    @cached_property
    def rows_official(self) -> dict[str, list[navitrace.ScoredRow]]:
        return self.scored_rows(official=True)

    def calibration_info(self) -> dict:
        return {"value": self.normaliser, "official": navitrace.MAX_RAW, **self.calibration}

    def tier_scores(self, method: str) -> dict[str, float]:
        """``{tier: mean calibrated score}`` over the scored pairs of each tier's samples (NaN rows left
        out, as every mean of ``summarize``), tiers in ``selection.tier_order``; empty without tiers."""
        if self.tiers is None:
            return {}
        sc = self.scores(method)
        tiers = np.asarray(self.tiers, dtype=object)
        out = {}
        for t in selection.tier_order(self.tiers):
            v = sc[(tiers == t)[:, None] & self.has_gt]
            v = v[np.isfinite(v)]
            out[t] = float(v.mean()) if v.size else math.nan
        return out

    def selection_summary(self, method: str) -> dict:
        """Object selection of ``method``: ``{"accuracy"`` (% of the counted predictions), ``"correct"``,
        ``"predictions"`` (counted: finite ends on samples with >= 2 candidates), ``"per_tier"``
        ``{tier: %}``}``; accuracy NaN when nothing is counted (or not computed)."""
        a = self.selected.get(method)
        if a is None:
            return {"accuracy": math.nan, "correct": 0, "predictions": 0, "per_tier": {}}
        multi = (self.n_candidates >= 2) if self.n_candidates is not None else np.ones(len(a), bool)
        counted = np.isfinite(a) & multi[:, None]
        pct = lambda m: float(100.0 * a[m].mean()) if m.any() else math.nan  # noqa: E731
        per_tier = {}
        if self.tiers is not None:
            tiers = np.asarray(self.tiers, dtype=object)
            per_tier = {t: pct(counted & (tiers == t)[:, None]) for t in selection.tier_order(self.tiers)}
        return {"accuracy": pct(counted), "correct": int(a[counted].sum()), "predictions": int(counted.sum()),
                "per_tier": per_tier}

    def selection_info(self) -> dict:
        """How object selection was counted: tasks with >= 2 candidates (counted), with 1 (left out), with
        none known, and where the goal points came from."""
        n = self.n_candidates if self.n_candidates is not None else np.zeros(len(self.sample_ids), np.int64)
        return {"multi_candidate_tasks": int((n >= 2).sum()), "single_candidate_tasks": int((n == 1).sum()),
                "unknown_tasks": int((n == 0).sum()), "source": self.selection_source or "none"}

    @cached_property
    def table(self) -> dict:
        """``tables.build_table`` of the calibrated rows with the official-normaliser total as a second
        column and the normaliser stored under ``"normaliser"``; with object selection or tiers known, the
        extra columns (``tables.add_extra_columns``: object selection %, one calibrated score per
        description tier) under ``"extra_columns"`` and each row's ``"extra"``. Cached: callers may add
        keys."""
        table = tables.build_table(self.rows, official=self.rows_official, normaliser=self.calibration_info())
        if self.selected or self.tiers is not None:
            tables.add_extra_columns(table, {m: self.selection_summary(m) for m in self.methods if m in self.selected},
                                     {m: self.tier_scores(m) for m in self.methods}, self.selection_info())
        return table

    def subset(self, methods: Sequence[str]) -> BenchmarkReport:
        """The same report restricted to ``methods`` (in that order)."""
        missing = [m for m in methods if m not in self.raw]
        if missing:
            raise KeyError(f"methods {missing}: not in the report (has {self.methods})")
        return dataclasses.replace(self, methods=list(methods), raw={m: self.raw[m] for m in methods},
                                   predictions={m: p for m, p in self.predictions.items() if m in methods},
                                   selected={m: a for m, a in self.selected.items() if m in methods})

    # ------------------------------------------------------------ files

    def to_dict(self) -> dict:
        nan_to_none = lambda a: [[None if not math.isfinite(v) else v for v in row] for row in a.tolist()]  # noqa: E731
        d = {
            "schema": SCHEMA,
            "methods": list(self.methods),
            "sample_ids": list(self.sample_ids),
            "embodiments": list(self.embodiments),
            "categories": [list(c) for c in self.categories],
            "has_gt": self.has_gt.astype(int).tolist(),
            "normaliser": self.normaliser,
            "calibration": tables.json_safe(self.calibration),
            "meta": tables.json_safe(self.meta),
            "raw": {m: nan_to_none(self.raw[m]) for m in self.methods},
        }
        if self.tiers is not None:
            d["tiers"] = list(self.tiers)
        if self.selected:
            d["selected"] = {m: nan_to_none(self.selected[m]) for m in self.methods if m in self.selected}
        if self.n_candidates is not None:
            d["n_candidates"] = self.n_candidates.tolist()
            d["selection_source"] = self.selection_source
        return d

    def save(self, path: str | os.PathLike) -> Path:
        """Write the report as strict JSON (written to a temporary file, then renamed: never partial)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), allow_nan=False) + "\n", encoding="utf-8")
        os.replace(tmp, path)
        return path

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, source: str = "report") -> BenchmarkReport:
        if d.get("schema") != SCHEMA:
            raise ValueError(f"{source}: schema {d.get('schema')!r}; expected {SCHEMA!r} "
                             "(a report.json of `ctjax eval`)")
        missing = [k for k in ("methods", "sample_ids", "embodiments", "categories", "has_gt", "normaliser", "raw")
                   if k not in d]
        if missing:
            raise ValueError(f"{source}: missing field(s) {missing}")
        shape = (len(d["sample_ids"]), len(d["embodiments"]))
        try:
            raw = {m: np.array([[math.nan if v is None else float(v) for v in row] for row in d["raw"][m]],
                               dtype=np.float64).reshape(shape) for m in d["methods"]}
            has_gt = np.asarray(d["has_gt"], dtype=bool).reshape(shape)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{source}: raw / has_gt are not [S={shape[0]}, E={shape[1]}] arrays for every "
                             f"method ({type(e).__name__}: {e})") from None
        try:
            selected = {m: np.array([[math.nan if v is None else float(v) for v in row] for row in a],
                                    dtype=np.float64).reshape(shape) for m, a in (d.get("selected") or {}).items()}
        except (TypeError, ValueError) as e:
            raise ValueError(f"{source}: selected is not an [S={shape[0]}, E={shape[1]}] array per method "
                             f"({type(e).__name__}: {e})") from None
        return cls(methods=list(d["methods"]), sample_ids=[str(s) for s in d["sample_ids"]],
                   embodiments=list(d["embodiments"]), categories=[tuple(c) for c in d["categories"]],
                   raw=raw, has_gt=has_gt, normaliser=d["normaliser"], calibration=dict(d.get("calibration") or {}),
                   meta=dict(d.get("meta") or {}), tiers=d.get("tiers"), selected=selected,
                   n_candidates=d.get("n_candidates"), selection_source=str(d.get("selection_source") or ""))


def load(path: str | os.PathLike) -> BenchmarkReport:
    """Read a report written by ``BenchmarkReport.save`` (``ctjax eval`` writes ``OUT/report.json``)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a JSON report ({e})") from None
    return BenchmarkReport.from_dict(d, source=str(path))


def calibrated_normaliser(raw_vertical: np.ndarray, has_gt: np.ndarray) -> tuple[float, int]:
    """Mean raw error of the vertical centre line over the scored pairs (invalid ones left out, as every
    mean of ``summarize``), and the number of pairs it averages. Raises if none is finite or it is not > 0."""
    v = np.asarray(raw_vertical, dtype=np.float64)[np.asarray(has_gt, dtype=bool)]
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise ValueError("calibration: the vertical centre line has no valid score on this split "
                         "(no (sample, embodiment) with a ground truth?)")
    norm = float(v.mean())
    if not norm > 0:
        raise ValueError(f"calibration: the vertical centre line's mean raw score is {norm}; expected > 0")
    return norm, int(v.size)
