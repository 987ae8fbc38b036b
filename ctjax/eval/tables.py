"""The paper's benchmark table layout (Table "Performance comparison on the NaviTrace benchmark").

Columns: Total Score, the four embodiments (Bicycle, Human, Legged Robot, Wheeled Robot) and the seven
scenario categories, one row per method, each cell the NaviTrace score mean of ``navitrace.summarize``.
Rendered as Markdown (printed and written) and JSON (for tools); figures live in ``figures.py``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from ctjax.eval.navitrace import CATEGORIES, MAX_RAW, TABLE_EMBODIMENTS, ScoredRow, summarize

TOTAL = "Total Score"
OFFICIAL_TOTAL = f"Total (official {MAX_RAW:g})"
COLUMNS: tuple[str, ...] = (TOTAL, *TABLE_EMBODIMENTS, *CATEGORIES)

# Reference rows and model rows of every benchmark table (``ctjax.eval.benchmark.evaluate``), in table order.
VERTICAL = "vertical centre line"
CONSTANT = "constant trace (train mean)"
STRAIGHT = "straight line to goal (oracle goal)"
VL_TRACER = "VL-Tracer (CrossTracer w/o CE-Adapter)"
CROSSTRACER = "CrossTracer"
VL_TRACER_GOAL = "VL-Tracer w/ goal pose"
CROSSTRACER_GOAL = "CrossTracer w/ goal pose"
PLANNER = "planner reference"
#: VL-Tracer given the image alone (language and pose masked): a row of `ctjax results`
NO_WORDS = "VL-Tracer w/o words"

#: Methods of the paper's table in its order, with the names `ctjax eval` uses, reference rows included.
PAPER_METHODS: tuple[str, ...] = (VERTICAL, CONSTANT, STRAIGHT, VL_TRACER, CROSSTRACER, VL_TRACER_GOAL,
                                  CROSSTRACER_GOAL, PLANNER)
#: The model rows (those a trained run provides), in table order.
MODEL_METHODS: tuple[str, ...] = (VL_TRACER, CROSSTRACER, VL_TRACER_GOAL, CROSSTRACER_GOAL)


def build_table(results: Mapping[str, Iterable[ScoredRow]], *,
                official: Mapping[str, Iterable[ScoredRow]] | None = None,
                normaliser: Mapping | None = None) -> dict:
    """``{"columns": [...], "rows": [{"method", "values": {column: score}, "count", "invalid"}]}``.

    ``results`` maps a method name to its scored (sample, embodiment) rows; the methods keep their order.
    A column without any valid row is NaN (``null`` in JSON). With ``official`` (the same rows scored with
    NaviTrace's normaliser), the column ``OFFICIAL_TOTAL`` follows Total Score; ``normaliser`` (the
    calibration, ``BenchmarkReport.calibration_info()``) is stored under ``"normaliser"`` and printed under
    the Markdown table.
    """
    official = dict(official) if official is not None else None
    rows = []
    for method, scored in results.items():
        s = summarize(scored)
        values = {TOTAL: s["total"]}
        if official is not None:
            values[OFFICIAL_TOTAL] = summarize(official[method])["total"] if method in official else math.nan
        values.update({e: s["embodiment"].get(e, math.nan) for e in TABLE_EMBODIMENTS})
        values.update({c: s["category"].get(c, math.nan) for c in CATEGORIES})
        rows.append({"method": method, "values": values, "count": s["count"], "invalid": s["invalid"]})
    columns = [TOTAL, *([OFFICIAL_TOTAL] if official is not None else []), *COLUMNS[1:]]
    table = {"columns": columns, "rows": rows}
    if normaliser is not None:
        table["normaliser"] = dict(normaliser)
    return table


SELECTION = "Object selection (%)"
TIER_PREFIX = "Tier: "


def add_extra_columns(table: dict, selection: Mapping[str, Mapping], tier_scores: Mapping[str, Mapping[str, float]],
                      info: Mapping) -> dict:
    """Add the columns that follow the paper's table (issues 27 and 31) to ``table`` in place:
    ``"extra_columns"`` = [``SELECTION``, ``"Tier: <tier>"``...] and each row's ``"extra"`` ``{column:
    value}``, plus ``row["selection"]`` (the method's ``BenchmarkReport.selection_summary``) and
    ``table["selection"]`` (``info``: counted tasks and the goal points' source). ``columns`` and
    ``values`` stay as they were, so the first table reads the same. Returns ``table``."""
    tiers = list(dict.fromkeys(t for v in tier_scores.values() for t in v))
    cols = [SELECTION, *(TIER_PREFIX + t for t in tiers)]
    for r in table["rows"]:
        m = r["method"]
        sel = selection.get(m)
        extra = {SELECTION: math.nan if sel is None else float(sel["accuracy"])}
        extra.update({TIER_PREFIX + t: float(tier_scores.get(m, {}).get(t, math.nan)) for t in tiers})
        r["extra"] = extra
        if sel is not None:
            r["selection"] = dict(sel)
    table["extra_columns"] = cols
    table["selection"] = dict(info)
    return table


def extra_markdown(table: Mapping, *, digits: int = 2) -> str:
    """The second table: the rows of the first with ``table["extra_columns"]`` (object selection, calibrated
    score per description tier) and a line saying how selection was counted; "" without extra columns."""
    cols = list(table.get("extra_columns") or [])
    if not cols:
        return ""
    head = ["Method", *cols, "Selection predictions"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for r in table["rows"]:
        ex = r.get("extra", {})
        n = r.get("selection", {}).get("predictions")
        lines.append("| " + " | ".join([r["method"], *(_fmt(ex.get(c), digits) for c in cols),
                                        "-" if n is None else str(n)]) + " |")
    info = table.get("selection") or {}
    lines += ["", f"Object selection: % of predictions whose end is strictly nearer the target's goal point than "
                  f"any other candidate's (goal points: {info.get('source', '?')}), over the (sample, embodiment) "
                  f"predictions of the {info.get('multi_candidate_tasks', '?')} tasks with >= 2 candidates; "
                  f"{info.get('single_candidate_tasks', '?')} single-candidate and {info.get('unknown_tasks', '?')} "
                  f"tasks without candidates are left out. Tier columns: calibrated Total over each description "
                  f"tier's tasks ('untagged': no target.tier, v1 data)."]
    return "\n".join(lines) + "\n"


def normaliser_note(norm: Mapping) -> str:
    """One line saying how the scores are normalised (under a table)."""
    value = norm.get("value")
    if norm.get("kind") == "calibrated":
        res = norm.get("score_resolution")
        at = f" at {res[0]}x{res[1]} px" if isinstance(res, (list, tuple)) and len(res) == 2 else ""
        return (f"Scores are calibrated: normaliser {_fmt(value, 2)} = mean raw score (DTW + FDE + penalty) of the "
                f"{norm.get('method', VERTICAL)} over the {norm.get('rows', '?')} scored (sample, embodiment) pairs"
                f"{at}, so that line scores 0 on average and a perfect trace 100. "
                f"'{OFFICIAL_TOTAL}' uses NaviTrace's normaliser {norm.get('official', MAX_RAW):g}.")
    return f"Scores use the normaliser {_fmt(value, 2)} ({norm.get('kind', 'fixed')})."


def _fmt(v: float | None, digits: int) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def to_markdown(table: Mapping, *, digits: int = 2, columns: Sequence[str] | None = None) -> str:
    """A GitHub Markdown table: one row per method, the paper's columns, plus valid/invalid counts."""
    cols = list(columns or table["columns"])
    head = ["Method", *cols, "Rows", "Invalid"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for r in table["rows"]:
        cells = [r["method"], *(_fmt(r["values"].get(c), digits) for c in cols), str(r["count"]), str(r["invalid"])]
        lines.append("| " + " | ".join(cells) + " |")
    if isinstance(table.get("normaliser"), Mapping):
        lines += ["", normaliser_note(table["normaliser"])]
    return "\n".join(lines) + "\n"


def json_safe(obj):
    """``obj`` with NumPy arrays and scalars as Python lists and numbers, mapping keys as strings and
    non-finite floats as None: what ``json.dumps(..., allow_nan=False)`` accepts."""
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    elif isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def to_json(table: Mapping) -> str:
    """JSON text of the table; NaN becomes ``null`` (strict JSON)."""
    return json.dumps(json_safe(table), indent=2, allow_nan=False)


def table_from_json(text: str) -> dict:
    """Inverse of ``to_json``: ``null`` cells come back as NaN."""
    t = json.loads(text)
    for r in t["rows"]:
        r["values"] = {k: (math.nan if v is None else float(v)) for k, v in r["values"].items()}
        if "extra" in r:
            r["extra"] = {k: (math.nan if v is None else float(v)) for k, v in r["extra"].items()}
    return t


def write_table(table: Mapping, out_dir: str | os.PathLike, *, stem: str = "table") -> tuple[Path, Path]:
    """Write ``<stem>.md`` (the table, then ``extra_markdown``'s second table if it has extra columns) and
    ``<stem>.json`` into ``out_dir``; returns both paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / f"{stem}.md", out / f"{stem}.json"
    extra = extra_markdown(table)
    md.write_text(to_markdown(table) + (f"\n{extra}" if extra else ""), encoding="utf-8")
    js.write_text(to_json(table) + "\n", encoding="utf-8")
    return md, js


# ---------------------------------------------------------------- closed-loop table


CLOSED_LOOP_METRICS: tuple[str, ...] = ("SR", "SPL", "STT")


def closed_loop_markdown(table: Mapping[str, Mapping[str, Mapping[str, float]]], *, digits: int = 2) -> str:
    """Markdown for ``{method: {embodiment: {"SR", "SPL", "STT", "trials"}}}`` in the paper's real-world
    table layout (embodiments as column groups, three metrics each)."""
    embodiments: list[str] = []
    for per_e in table.values():
        for e in per_e:
            if e not in embodiments:
                embodiments.append(e)
    head = ["Method"] + [f"{e} {m}" for e in embodiments for m in CLOSED_LOOP_METRICS]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for method, per_e in table.items():
        cells = [method]
        for e in embodiments:
            cells += [_fmt(per_e.get(e, {}).get(m, math.nan), digits) for m in CLOSED_LOOP_METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    outcome_rows = [(method, e, per_e[e]["outcomes"]) for method, per_e in table.items() for e in embodiments
                    if isinstance(per_e.get(e, {}).get("outcomes"), Mapping)]
    if outcome_rows:  # why the trials ended, as fractions of the trials
        names = [o for o in dict.fromkeys(o for _, _, oc in outcome_rows for o in oc)
                 if any(oc.get(o, 0) for _, _, oc in outcome_rows)]
        lines += ["", "| Method | Embodiment | " + " | ".join(names) + " |",
                  "|---|---|" + "|".join(["---:"] * len(names)) + "|"]
        for method, e, oc in outcome_rows:
            lines.append(f"| {method} | {e} | " + " | ".join(_fmt(oc.get(o, 0.0), digits) for o in names) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- tables over seeds (docs)


def seeds_markdown(agg: Mapping, *, digits: int = 2, columns: Sequence[str] | None = None,
                   show_range: bool = False) -> str:
    """Markdown of ``stats.aggregate_seeds``: one row per method, each cell ``mean ± std`` over the seeds
    (``[min..max]`` appended with ``show_range``), a last column with the number of seeds. A cell with one
    seed shows its value alone; one with none ``n/a``."""
    cols = list(columns or agg["columns"])
    head = ["Method", *cols, "Seeds"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for r in agg["rows"]:
        cells = [r["method"]]
        for c in cols:
            n = r["n"].get(c, 0)
            if n == 0:
                cells.append("n/a")
                continue
            cell = _fmt(r["mean"][c], digits)
            if n > 1:
                cell += f" ± {_fmt(r['std'][c], digits)}"
                if show_range:
                    cell += f" [{_fmt(r['min'][c], digits)}..{_fmt(r['max'][c], digits)}]"
            cells.append(cell)
        cells.append(str(max(r["n"].values(), default=0)))
        lines.append("| " + " | ".join(cells) + " |")
    seeds = ", ".join(str(s) for s in agg.get("seeds", []))
    lines += ["", f"Mean ± sample standard deviation (ddof 1) over seeds {seeds}"
                  + ("; [min..max] over the seeds." if show_range else ".")]
    norms = [n for n in agg.get("normaliser", []) if n is not None]
    if norms:
        lines[-1] += " Calibrated normaliser per seed: " + ", ".join(_fmt(float(n), 2) for n in norms) + "."
    return "\n".join(lines) + "\n"


def _signed(v: float, digits: int) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:+.{digits}f}"


def intervals_markdown(intervals: Mapping | Sequence, *, digits: int = 2,
                       columns: Sequence[str] | None = None) -> str:
    """Markdown of paired bootstrap intervals (``stats.paired_bootstrap`` results): one row per
    (comparison, seed), cells ``+estimate [lo, hi]`` for Total Score and each embodiment; a cell whose
    interval lies above 0 is marked ``*``.

    intervals: ``{seed label: [result, ...]}`` (the training seed of each report) or a list of results
    (one report, seed column "-")."""
    if isinstance(intervals, Mapping):
        items = [(seed, res) for seed, lst in intervals.items() for res in lst]
    else:
        items = [("-", res) for res in intervals]
    if not items:
        return "(no comparisons: the methods of the paired intervals are not in the report)\n"
    cols = list(columns or [TOTAL, *TABLE_EMBODIMENTS])
    head = ["Comparison", "Seed", *cols, "Samples"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---", "---"] + ["---:"] * (len(head) - 2)) + "|"]
    order = list(dict.fromkeys(res["comparison"] for _, res in items))
    for comp in order:
        for seed, res in items:
            if res["comparison"] != comp:
                continue
            cells = [comp, str(seed)]
            for c in cols:
                iv = res["columns"].get(c)
                if iv is None or not math.isfinite(iv["estimate"]):
                    cells.append("n/a")
                    continue
                mark = " *" if iv["lo"] > 0 else ""
                cells.append(f"{_signed(iv['estimate'], digits)} [{_signed(iv['lo'], digits)}, "
                             f"{_signed(iv['hi'], digits)}]{mark}")
            cells.append(str(res["columns"][TOTAL]["samples"]))
            lines.append("| " + " | ".join(cells) + " |")
    first = items[0][1]
    lines += ["", f"Paired bootstrap over test samples ({first['n_boot']} replicates, bootstrap seed "
                  f"{first.get('bootstrap_seed', '?')}, percentile {100 * first['level']:g} % interval); "
                  "* : interval above 0. Scores "
                  f"{'with the official normaliser' if first.get('official') else 'calibrated'}."]
    return "\n".join(lines) + "\n"


def write_seed_tables(agg: Mapping, intervals: Mapping | Sequence | None, out_dir: str | os.PathLike, *,
                      stem: str = "seeds") -> list[Path]:
    """Write ``<stem>.md`` (the mean ± std table with the [min..max] table and the intervals under it) and
    ``<stem>.json`` (``{"aggregate", "intervals"}``) into ``out_dir``; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = ["## Benchmark over seeds", "", seeds_markdown(agg), "### Spread [min..max]", "",
          seeds_markdown(agg, show_range=True)]
    if agg.get("extra_columns"):
        md += ["### Object selection and description tiers", "", seeds_markdown(agg, columns=agg["extra_columns"])]
    if intervals:
        md += ["### Paired bootstrap intervals", "", intervals_markdown(intervals)]
    paths = [out / f"{stem}.md", out / f"{stem}.json"]
    payload = {"aggregate": agg, "intervals": intervals}
    for p, text in zip(paths, ("\n".join(md), json.dumps(json_safe(payload), indent=2, allow_nan=False) + "\n")):
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, p)
    return paths
