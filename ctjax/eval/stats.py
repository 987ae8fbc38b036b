"""Statistics over benchmark reports: paired bootstrap intervals over test samples, aggregation over seeds.

* ``paired_bootstrap(report, a, b)``: 95 % percentile interval of ``score(a) - score(b)``, total and per
  embodiment, resampling test *samples* with replacement (a sample's embodiments stay together, so the
  total's interval accounts for their correlation). Seeded, reproducible.
* ``method_intervals(report)``: the same bootstrap interval of each method's mean score per column (the
  error bars of the figures).
* ``compare(report)``: the issue's comparisons (CrossTracer - VL-Tracer, w/ goal pose - language only)
  for the methods a report has.
* ``aggregate_seeds(reports)``: mean, sample std (ddof 1) and min..max per row and column over several
  seeds' reports (or tables).

Statistic. For a column set (all embodiments for the total, one for a column) let ``d[s, e]`` be the
paired difference of sample ``s``, embodiment ``e`` over the pairs where both methods have a valid score.
The point estimate is the table's: ``sum(d) / count(d)`` over those pairs (the difference of the two
Total Scores restricted to the shared valid pairs). A replicate draws ``S`` samples with replacement from
the ``S`` samples that have at least one such pair and takes ``sum(d[drawn]) / count(d[drawn])`` (the
ratio estimator of the clustered bootstrap); the interval is the ``(1 - level) / 2`` and
``(1 + level) / 2`` quantiles of the replicates (``numpy.quantile``, linear).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from ctjax.eval import tables

#: (a, b) pairs reported by ``compare``: the CE-Adapter gain and the goal pose's gain, for either model.
DEFAULT_COMPARISONS: tuple[tuple[str, str], ...] = (
    (tables.CROSSTRACER, tables.VL_TRACER),
    (tables.CROSSTRACER_GOAL, tables.CROSSTRACER),
    (tables.VL_TRACER_GOAL, tables.VL_TRACER),
)


def _check_diff(diff_SxE) -> np.ndarray:
    d = np.asarray(diff_SxE, dtype=np.float64)
    if d.ndim == 1:
        d = d[:, None]
    if d.ndim != 2:
        raise ValueError(f"diff: shape {d.shape}; expected per-sample differences [S] or [S, E] (NaN: no pair)")
    return d


def point_estimate(diff_SxE) -> float:
    """``sum / count`` of the finite entries (NaN if none)."""
    d = _check_diff(diff_SxE)
    ok = np.isfinite(d)
    return float(d[ok].sum() / ok.sum()) if ok.any() else math.nan


def bootstrap_replicates(diff_SxE, *, n_boot: int = 10_000, seed: int = 0, chunk: int = 2_000) -> np.ndarray:
    """``n_boot`` bootstrap replicates of ``point_estimate`` resampling rows (samples) with replacement.

    diff_SxE: ``[S]`` or ``[S, E]`` paired differences, NaN where a pair is missing; samples without any
    finite entry are dropped before resampling. Replicates come from ``numpy.random.default_rng(seed)``
    in chunks of ``chunk`` replicates (memory ``chunk * S`` indices); the same (data, seed, n_boot, chunk)
    gives the same replicates.
    """
    if not isinstance(n_boot, (int, np.integer)) or n_boot < 1:
        raise ValueError(f"n_boot: {n_boot!r}; expected a positive integer")
    d = _check_diff(diff_SxE)
    ok = np.isfinite(d)
    keep = ok.any(axis=1)
    sums = np.where(ok, d, 0.0).sum(axis=1)[keep]
    counts = ok.sum(axis=1)[keep].astype(np.float64)
    s = len(sums)
    if s == 0:
        return np.full(n_boot, math.nan)
    rng = np.random.default_rng(seed)
    out = np.empty(n_boot)
    for lo in range(0, n_boot, chunk):
        k = min(chunk, n_boot - lo)
        idx = rng.integers(0, s, size=(k, s))
        out[lo:lo + k] = sums[idx].sum(axis=1) / counts[idx].sum(axis=1)
    return out


def bootstrap_interval(diff_SxE, *, n_boot: int = 10_000, seed: int = 0, level: float = 0.95) -> dict:
    """``{"estimate", "lo", "hi", "samples", "pairs", "level", "n_boot", "bootstrap_seed"}`` for paired differences
    ``[S]`` or ``[S, E]`` (NaN: no pair): the point estimate and the percentile bootstrap interval."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level: {level!r}; expected a coverage in (0, 1), e.g. 0.95")
    d = _check_diff(diff_SxE)
    ok = np.isfinite(d)
    reps = bootstrap_replicates(d, n_boot=n_boot, seed=seed)
    if ok.any():
        lo, hi = np.quantile(reps, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    else:
        lo = hi = math.nan
    return {"estimate": point_estimate(d), "lo": float(lo), "hi": float(hi), "samples": int(ok.any(axis=1).sum()),
            "pairs": int(ok.sum()), "level": float(level), "n_boot": int(n_boot), "bootstrap_seed": int(seed)}


def paired_bootstrap(report, a: str, b: str, *, n_boot: int = 10_000, seed: int = 0, level: float = 0.95,
                     official: bool = False) -> dict:
    """Paired bootstrap interval of ``score(a) - score(b)`` over the report's samples.

    report: a ``ctjax.eval.report.BenchmarkReport``. Scores are calibrated unless ``official``.
    Returns ``{"a", "b", "comparison": "a - b", "level", "n_boot", "bootstrap_seed", "official",
    "columns": {tables.TOTAL: interval, <embodiment name>: interval, ...}}`` with intervals as
    ``bootstrap_interval``; each column uses a generator seeded with ``seed`` (the same draws of samples
    for every column whose samples are the same).
    """
    for m in (a, b):
        if m not in report.raw:
            raise KeyError(f"paired_bootstrap: method {m!r} not in the report (has {report.methods})")
    diff = report.scores(a, official=official) - report.scores(b, official=official)  # NaN unless both valid
    diff = np.where(report.has_gt, diff, np.nan)
    cols = {tables.TOTAL: bootstrap_interval(diff, n_boot=n_boot, seed=seed, level=level)}
    for j, e in enumerate(report.embodiments):
        cols[e] = bootstrap_interval(diff[:, j], n_boot=n_boot, seed=seed, level=level)
    return {"a": a, "b": b, "comparison": f"{a} - {b}", "level": float(level), "n_boot": int(n_boot),
            "bootstrap_seed": int(seed), "official": bool(official), "columns": cols}


def compare(report, pairs: Iterable[tuple[str, str]] = DEFAULT_COMPARISONS, **kwargs) -> list[dict]:
    """``paired_bootstrap`` for each (a, b) of ``pairs`` whose two methods are in the report."""
    return [paired_bootstrap(report, a, b, **kwargs) for a, b in pairs if a in report.raw and b in report.raw]


def method_intervals(report, *, n_boot: int = 2_000, seed: int = 0, level: float = 0.95,
                     official: bool = False) -> dict[str, dict[str, tuple[float, float]]]:
    """Bootstrap interval of each method's mean score, per table column: ``{method: {column: (lo, hi)}}``
    for Total Score, each embodiment and each category (the error bars of the benchmark's figures).

    The same clustered bootstrap as ``paired_bootstrap`` on one method's scores instead of a difference:
    test samples are resampled with replacement, the statistic is the table's mean over the drawn samples'
    valid (sample, embodiment) pairs. A category column uses the samples tagged with it, a pair counted
    as often as its sample lists the category (as ``navitrace.summarize`` does).
    """
    out: dict[str, dict[str, tuple[float, float]]] = {}
    cats = sorted({c for cs in report.categories for c in cs})
    for m in report.methods:
        sc = np.where(report.has_gt, report.scores(m, official=official), np.nan)
        cols = {tables.TOTAL: sc, **{e: sc[:, j] for j, e in enumerate(report.embodiments)}}
        for c in cats:
            count = np.array([cs.count(c) for cs in report.categories])
            cols[c] = np.concatenate([np.where((count >= k)[:, None], sc, np.nan) for k in range(1, count.max() + 1)],
                                     axis=1)
        res = {name: bootstrap_interval(d, n_boot=n_boot, seed=seed, level=level) for name, d in cols.items()}
        out[m] = {name: (r["lo"], r["hi"]) for name, r in res.items() if math.isfinite(r["lo"])}
    return out


# ---------------------------------------------------------------- seeds


def _table_of(item) -> Mapping:
    if isinstance(item, Mapping) and "rows" in item:
        return item
    t = getattr(item, "table", None)
    if isinstance(t, Mapping) and "rows" in t:
        return t
    raise TypeError(f"aggregate_seeds: got {type(item).__name__}; expected a BenchmarkReport or a table dict "
                    "({'columns', 'rows'})")


def aggregate_seeds(reports: Sequence, *, labels: Sequence | None = None) -> dict:
    """Mean and spread over seeds of every row and column of several reports' (or tables') tables.

    Returns ``{"seeds": labels, "columns": [...], "rows": [{"method", "mean", "std", "min", "max", "n",
    "values"}], "normaliser": [per seed]}``; each of mean/std/min/max/n is ``{column: value}``, ``values``
    ``{column: [per seed]}``. Rows are matched by method name (first report's order, then new ones); a
    seed where a row or cell is missing or NaN is left out of that cell (``n`` counts the others). ``std``
    is the sample standard deviation (ddof 1), NaN below two seeds. Tables with ``"extra_columns"``
    (object selection, description tiers: ``tables.add_extra_columns``) have them aggregated too, listed
    under ``"extra_columns"`` (absent when no table has any).
    """
    tabs = [_table_of(r) for r in reports]
    if not tabs:
        raise ValueError("aggregate_seeds: no reports; expected one per seed")
    labels = list(labels) if labels is not None else list(range(len(tabs)))
    if len(labels) != len(tabs):
        raise ValueError(f"labels: {len(labels)} for {len(tabs)} reports; expected one per report")
    columns: list[str] = []
    extra: list[str] = []
    methods: list[str] = []
    for t in tabs:
        columns += [c for c in t["columns"] if c not in columns]
        extra += [c for c in t.get("extra_columns", ()) if c not in extra and c not in columns]
        methods += [r["method"] for r in t["rows"] if r["method"] not in methods]
    rows = []
    for m in methods:
        per = {c: [] for c in columns + extra}
        for t in tabs:
            row = next((r for r in t["rows"] if r["method"] == m), None)
            for c in columns + extra:
                cells = {} if row is None else (row["values"] if c in columns else row.get("extra", {}))
                v = cells.get(c, math.nan)
                per[c].append(math.nan if v is None else float(v))
        out = {"method": m, "mean": {}, "std": {}, "min": {}, "max": {}, "n": {}, "values": per}
        for c, vals in per.items():
            v = np.asarray(vals, dtype=np.float64)
            v = v[np.isfinite(v)]
            out["n"][c] = int(v.size)
            out["mean"][c] = float(v.mean()) if v.size else math.nan
            out["std"][c] = float(v.std(ddof=1)) if v.size > 1 else math.nan
            out["min"][c] = float(v.min()) if v.size else math.nan
            out["max"][c] = float(v.max()) if v.size else math.nan
        rows.append(out)
    norms = [t.get("normaliser", {}).get("value") if isinstance(t.get("normaliser"), Mapping) else None for t in tabs]
    out = {"seeds": labels, "columns": columns, "rows": rows, "normaliser": norms}
    if extra:  # the tables' second table (object selection, description tiers), aggregated the same way
        out["extra_columns"] = extra
    return out
