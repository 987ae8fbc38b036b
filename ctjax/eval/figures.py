"""Evaluation figures drawn with OpenCV, and a rerun recording of eval results.

* ``panel_chart``: the one bar-chart drawer: one row per method (its name on the left, no legend), one
  panel per column on a shared axis, the value printed at the end of each bar, error bars where given,
  title and caption wrapped to the figure's width (never cut). More than ``max_panels`` columns go on
  further blocks below.
* ``bar_chart``: a benchmark table (``tables.build_table``) with optional intervals per cell (the
  bootstrap interval of each method's mean, ``stats.method_intervals``); ``seeds_bar_chart``: the seed
  aggregate (``stats.aggregate_seeds``) with the seed spread as error bars; ``intervals_chart``: paired
  differences with their bootstrap intervals; ``object_selection_chart``: object-selection accuracy beside
  the per-category (and per-tier) scores, when the table carries them.
* ``four_embodiments_figure``: the image once per embodiment (a grid), each with its trace, the
  instruction as a wrapped caption above.
* ``write_rerun``: an ``.rrd`` with, per sample, the image, the label map, each embodiment's cost map and
  the predicted, initial and reference traces, for browsing results in the rerun viewer.

Why OpenCV and no plotting library: it is a runtime dependency already, these figures are bars, lines and
text, and matplotlib would add ~40 MB of wheels (and fonttools, kiwisolver, contourpy, pillow) to every
install for them. Text is OpenCV's Hershey simplex font; ``text_size`` / ``wrap`` measure it with
``cv2.getTextSize`` so nothing is drawn past the figure's edge. Fills and error bars are drawn without
anti-aliasing (exact colours: a test or a reader can measure them); text and traces with it.

Traces are pixels ``[x, y] = [col, row]`` with pixel centres at half-integers (docs/architecture.md); OpenCV
draws with pixel centres at integers, so drawing subtracts 0.5.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np
import rerun as rr

from ctjax.embodiments import NAVITRACE_NAMES
from ctjax.eval import tables
from data_pipeline.costmap import NAVITRACE_TSV

#: RGB colours, one per method / embodiment (colour-blind-friendly Okabe-Ito palette, black as grey).
PALETTE: tuple[tuple[int, int, int], ...] = (
    (230, 159, 0), (86, 180, 233), (0, 158, 115), (213, 94, 0), (204, 121, 167), (0, 114, 178), (240, 228, 66),
    (120, 120, 120),
)
#: the rows that need no model (a scale for the others): greys, the planner (the ceiling) darker
REFERENCE_COLORS = {tables.VERTICAL: (180, 180, 180), tables.CONSTANT: (180, 180, 180),
                    tables.STRAIGHT: (150, 150, 150), tables.PLANNER: (100, 100, 100)}
FONT = cv2.FONT_HERSHEY_SIMPLEX
TITLE_SCALE, TEXT_SCALE, CAPTION_SCALE = 0.55, 0.45, 0.42
WHITE, INK, GRID = (255, 255, 255), (0, 0, 0), (225, 225, 225)
MARGIN = 12  # blank border on every side: nothing is drawn there
#: blank rows between the body of a figure and its caption (the caption is the text below it)
CAPTION_GAP = 18
ROW_H, BAR_H = 24, 15  # panel_chart: row pitch and bar thickness (pixels; odd: the centre row is central)
CAP_HALF = 4  # error-bar caps: +-4 px around the bar's centre row


def _write_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                       [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"{path}: could not write PNG")
    return path


# ---------------------------------------------------------------- text


#: what the Hershey font cannot draw (it draws "?" for any non-ASCII character), in ASCII
ASCII = {"\u00b1": "+/-", "\u2013": "-", "\u2014": "-", "\u2212": "-", "\u2026": "...", "\u00d7": "x",
         "\u2264": "<=", "\u2265": ">=", "\u2018": "'", "\u2019": "'", "\u201c": '"', "\u201d": '"', "\u00b0": " deg"}


def ascii_text(text: str) -> str:
    """``text`` as the font can draw it: ``ASCII`` replacements, other non-ASCII characters as "?"."""
    return "".join(ASCII.get(ch, ch if ord(ch) < 128 else "?") for ch in str(text))


def text_size(text: str, scale: float = TEXT_SCALE, thickness: int = 1) -> tuple[int, int, int]:
    """(width, height above the baseline, depth below it) of ``text`` in pixels (``cv2.getTextSize``)."""
    (w, h), base = cv2.getTextSize(ascii_text(text), FONT, scale, thickness)
    return w, h, base + thickness


def line_height(scale: float = TEXT_SCALE) -> int:
    """Baseline-to-baseline distance of wrapped text at ``scale``."""
    _, h, d = text_size("Ag|", scale)
    return h + d + 4


def wrap(text: str, width: int, scale: float = TEXT_SCALE, thickness: int = 1) -> list[str]:
    """``text`` as lines no wider than ``width`` pixels: greedy over words, a word wider than a line cut
    into pieces that fit. Every character is kept (only spaces at the breaks are dropped)."""
    lines: list[str] = []
    for para in ascii_text(text).splitlines() or [""]:
        cur = ""
        for word in para.split():
            while text_size(word, scale, thickness)[0] > width and len(word) > 1:  # an overlong word
                k = len(word)
                while k > 1 and text_size(word[:k], scale, thickness)[0] > width:
                    k -= 1
                if cur:
                    lines.append(cur)
                    cur = ""
                lines.append(word[:k])
                word = word[k:]
            trial = f"{cur} {word}" if cur else word
            if text_size(trial, scale, thickness)[0] <= width:
                cur = trial
            else:
                lines.append(cur)
                cur = word
        lines.append(cur)
    return lines


def put_text(img: np.ndarray, text: str, x: int, y: int, scale: float = TEXT_SCALE, color=INK,
             thickness: int = 1) -> None:
    """Draw ``text`` with its baseline at row ``y`` starting at column ``x`` (anti-aliased)."""
    cv2.putText(img, ascii_text(text), (int(x), int(y)), FONT, scale, tuple(int(c) for c in color), thickness, cv2.LINE_AA)


def text_block(lines: Sequence[str], width: int, scale: float, *, center: bool = False,
               thickness: int = 1) -> np.ndarray:
    """A white ``[h, width, 3]`` strip with ``lines`` drawn one under the other."""
    lh = line_height(scale)
    _, h, d = text_size("Ag|", scale, thickness)
    img = np.full((max(1, lh * len(lines) - 4 + 2), width, 3), 255, np.uint8)
    for i, ln in enumerate(lines):
        w = text_size(ln, scale, thickness)[0]
        put_text(img, ln, (width - w) // 2 if center else 0, h + i * lh, scale, thickness=thickness)
    return img


def _frame(body: np.ndarray, *, title: str | None, caption: str | None, subtitle: str | None = None) -> np.ndarray:
    """``body`` with the wrapped title (and subtitle) above, the wrapped caption ``CAPTION_GAP`` rows below,
    and a ``MARGIN`` of white around everything."""
    w = body.shape[1]
    parts = []
    for text, scale in ((title, TITLE_SCALE), (subtitle, TEXT_SCALE)):
        if text:
            parts += [text_block(wrap(text, w, scale), w, scale), np.full((8, w, 3), 255, np.uint8)]
    parts.append(body)
    if caption:
        parts += [np.full((CAPTION_GAP, w, 3), 255, np.uint8), text_block(wrap(caption, w, CAPTION_SCALE), w,
                                                                          CAPTION_SCALE)]
    img = np.concatenate(parts, axis=0)
    return cv2.copyMakeBorder(img, MARGIN, MARGIN, MARGIN, MARGIN, cv2.BORDER_CONSTANT, value=WHITE)


# ---------------------------------------------------------------- bar charts


def nice_ticks(lo: float, hi: float, width_px: int, *, max_ticks: int = 6) -> np.ndarray:
    """Round tick values inside [lo, hi] (a step of 1, 2, 2.5 or 5 times a power of ten; 0 is one when it
    is inside): the smallest step giving 2 to ``max_ticks`` ticks whose labels, on ``width_px`` pixels for
    the range, stay at least 6 px apart; 0 alone (or ``lo``) if no step does."""
    span = max(hi - lo, 1e-9)
    mag = 10.0 ** math.floor(math.log10(span / max_ticks))
    for step in (m * mag * f for f in (1, 10, 100) for m in (1, 2, 2.5, 5)):
        t = np.arange(math.ceil(lo / step - 1e-9), math.floor(hi / step + 1e-9) + 1) * step
        if len(t) < 2:
            break
        digits = 0 if float(step).is_integer() else 1
        label_w = max(text_size(_fmt(v, digits))[0] for v in t)
        if len(t) <= max_ticks and step / span * width_px >= label_w + 6:
            return t
    return np.array([0.0]) if lo <= 0 <= hi else np.array([lo])


def _fmt(v: float, digits: int) -> str:
    s = f"{v:.{digits}f}"
    return "0" + s[2:] if s.startswith("-0") and float(s) == 0 else s  # no "-0.0"


def panel_chart(
    labels: Sequence[str],
    panels: Sequence[str],
    values,
    path: str | os.PathLike,
    *,
    lo=None,
    hi=None,
    title: str | None = None,
    caption: str | None = None,
    colors: Sequence[tuple[int, int, int]] | None = None,
    digits: int = 1,
    panel_width: int = 170,
    max_panels: int = 5,
    max_label_width: int = 300,
) -> Path:
    """Horizontal bars: row ``r`` (label ``labels[r]``) of panel ``p`` (header ``panels[p]``) is a bar from
    0 to ``values[r, p]`` in ``colors[r]`` (default ``PALETTE[r % 8]``), the value printed to its right;
    with ``lo`` / ``hi`` (``[R, P]``, NaN: none) a black error bar from ``lo`` to ``hi`` with end caps
    across the bar's centre row. Every panel shares one axis (round ticks, light grid, zero line) so bars
    compare across panels. A NaN value shows "n/a" in grey. Returns the PNG path."""
    vals = np.asarray(values, dtype=np.float64).reshape(len(labels), len(panels))
    lo = np.full_like(vals, np.nan) if lo is None else np.asarray(lo, dtype=np.float64).reshape(vals.shape)
    hi = np.full_like(vals, np.nan) if hi is None else np.asarray(hi, dtype=np.float64).reshape(vals.shape)
    colors = list(colors or [PALETTE[r % len(PALETTE)] for r in range(len(labels))])
    finite = np.concatenate([a[np.isfinite(a)] for a in (vals, lo, hi)] + [np.zeros(1)])
    axis = (float(finite.min()), float(finite.max()))
    axis = (axis[0] - 0.02 * (axis[1] - axis[0]), axis[1] + 1e-9) if axis[1] > axis[0] else (axis[0] - 1, axis[1] + 1)
    texts = [_fmt(v, digits) for v in vals[np.isfinite(vals)]] or ["0"]
    plot_w = panel_width - (max(text_size(t)[0] for t in texts) + 6)
    ticks = nice_ticks(axis[0], axis[1], plot_w)
    label_w = min(max_label_width, max(text_size(t)[0] for t in labels) if labels else 0)
    label_lines = [wrap(t, label_w) for t in labels]
    blocks = []
    for b0 in range(0, len(panels), max_panels):
        cols = range(b0, min(len(panels), b0 + max_panels))
        blocks.append(_panel_block(label_lines, label_w, [panels[c] for c in cols], vals[:, cols], lo[:, cols],
                                   hi[:, cols], colors, axis, ticks, digits, panel_width, plot_w))
    width = max(b.shape[1] for b in blocks)
    body = np.concatenate([np.pad(b, ((0, 14), (0, width - b.shape[1]), (0, 0)), constant_values=255)
                           for b in blocks], axis=0)[:-14]
    return _write_png(path, _frame(body, title=title, caption=caption))


def _panel_block(label_lines, label_w, heads, vals, lo, hi, colors, axis, ticks, digits, panel_width, plot_w):
    """One row of panels with the row labels on the left (``panel_chart``)."""
    head_lines = [wrap(h, panel_width) for h in heads]
    head_h = line_height() * max(len(h) for h in head_lines) + 4
    row_h = [max(ROW_H, line_height() * len(ls) + 4) for ls in label_lines]
    tick_h = line_height() + 6
    h = head_h + sum(row_h) + tick_h
    w = label_w + 10 + len(heads) * (panel_width + 16)
    img = np.full((h, w, 3), 255, np.uint8)
    _, th, _ = text_size("0")
    y_rows = head_h + np.concatenate([[0], np.cumsum(row_h)])
    for r, ls in enumerate(label_lines):  # row labels, right-aligned, centred on the row
        lh = line_height()
        y0 = y_rows[r] + (row_h[r] - lh * len(ls)) // 2 + th + 2
        for i, ln in enumerate(ls):
            put_text(img, ln, label_w - text_size(ln)[0], y0 + i * lh)
    for p, head in enumerate(head_lines):
        x0 = label_w + 10 + p * (panel_width + 16)
        to_x = lambda v, x0=x0: int(round(x0 + (v - axis[0]) / (axis[1] - axis[0]) * (plot_w - 1)))  # noqa: E731
        for t in ticks:  # grid and tick labels
            cv2.line(img, (to_x(t), head_h - 2), (to_x(t), y_rows[-1]), GRID, 1)
            s = _fmt(t, 0 if all(float(x).is_integer() for x in ticks) else 1)
            put_text(img, s, min(max(0, to_x(t) - text_size(s)[0] // 2), w - text_size(s)[0]), y_rows[-1] + th + 6)
        cv2.line(img, (to_x(0.0), head_h - 2), (to_x(0.0), y_rows[-1]), INK, 1)
        for i, ln in enumerate(head):
            put_text(img, ln, x0 + (panel_width - text_size(ln)[0]) // 2, th + 2 + i * line_height())
        for r in range(vals.shape[0]):
            v = vals[r, p]
            yc = int(y_rows[r] + row_h[r] // 2)
            if not math.isfinite(v):  # no valid sample in this cell
                put_text(img, "n/a", to_x(0.0) + 4, yc + th // 2, color=(150, 150, 150))
                continue
            xa, xb = sorted((to_x(0.0), to_x(v)))
            cv2.rectangle(img, (xa, yc - BAR_H // 2), (xb, yc - BAR_H // 2 + BAR_H - 1), colors[r], -1)
            end = max(to_x(0.0), to_x(v))
            if math.isfinite(lo[r, p]) and math.isfinite(hi[r, p]):
                xl, xh = to_x(lo[r, p]), to_x(hi[r, p])
                cv2.line(img, (xl, yc), (xh, yc), INK, 1)
                for xe in (xl, xh):
                    cv2.line(img, (xe, yc - CAP_HALF), (xe, yc + CAP_HALF), INK, 1)
                end = max(end, xh)
            put_text(img, _fmt(v, digits), end + 4, yc + th // 2)
    return img


def method_colors(methods: Sequence[str]) -> list[tuple[int, int, int]]:
    """Bar colour of each row: ``REFERENCE_COLORS`` for the reference rows, the others ``PALETTE``'s first
    seven colours in turn (in the order they come)."""
    out, k = [], 0
    for m in methods:
        if m in REFERENCE_COLORS:
            out.append(REFERENCE_COLORS[m])
        else:
            out.append(PALETTE[k % 7])
            k += 1
    return out


def _column_values(table: Mapping, columns: Sequence[str]) -> np.ndarray:
    """Each row's value of each column: the paper's columns from ``row["values"]``, the columns after them
    (object selection, description tiers: ``tables.add_extra_columns``) from ``row["extra"]``."""
    return np.array([[_num(r["values"].get(c, r.get("extra", {}).get(c))) for c in columns] for r in table["rows"]],
                    dtype=np.float64).reshape(len(table["rows"]), len(columns))


def _num(v) -> float:
    try:
        return math.nan if v is None else float(v)
    except (TypeError, ValueError):
        return math.nan


def bar_chart(
    table: Mapping,
    path: str | os.PathLike,
    *,
    columns: Sequence[str] | None = None,
    title: str = "NaviTrace score",
    intervals: Mapping[str, Mapping[str, Sequence[float]]] | None = None,
    caption: str | None = None,
    **kwargs,
) -> Path:
    """A ``tables.build_table`` result as ``panel_chart``: one row per method, one panel per column.

    intervals: ``{method: {column: (lo, hi)}}`` drawn as error bars (e.g. ``stats.method_intervals``);
    missing entries draw none. ``kwargs`` go to ``panel_chart``. Returns the PNG path.
    """
    cols = list(columns or table["columns"])
    methods = [r["method"] for r in table["rows"]]
    vals = _column_values(table, cols)
    lo, hi = np.full_like(vals, np.nan), np.full_like(vals, np.nan)
    for r, m in enumerate(methods):
        for c, col in enumerate(cols):
            iv = (intervals or {}).get(m, {}).get(col)
            if iv is not None:
                lo[r, c], hi[r, c] = _num(iv[0]), _num(iv[1])
    kwargs.setdefault("colors", method_colors(methods))
    return panel_chart(methods, cols, vals, path, lo=lo, hi=hi, title=title, caption=caption, **kwargs)


def seeds_bar_chart(
    agg: Mapping,
    path: str | os.PathLike,
    *,
    columns: Sequence[str] | None = None,
    spread: str = "std",
    title: str = "NaviTrace score (calibrated), mean over seeds",
    caption: str | None = None,
    **kwargs,
) -> Path:
    """``stats.aggregate_seeds``' result: bars at each cell's mean over seeds, error bars at mean +- the
    sample std (``spread="std"``, cells with two or more seeds) or at min..max (``spread="range"``).
    The default caption says which seeds and which spread."""
    if spread not in ("std", "range"):
        raise ValueError(f"spread {spread!r}: expected 'std' or 'range'")
    cols = list(columns or [c for c in agg["columns"] if c in (tables.TOTAL, *tables.TABLE_EMBODIMENTS)])
    rows = agg["rows"]
    get = lambda key: np.array([[_num(r[key].get(c)) for c in cols] for r in rows], dtype=np.float64  # noqa: E731
                               ).reshape(len(rows), len(cols))
    mean, n = get("mean"), get("n")
    if spread == "std":
        sd = np.where(n > 1, get("std"), np.nan)
        lo, hi = mean - sd, mean + sd
    else:
        lo, hi = np.where(n > 1, get("min"), np.nan), np.where(n > 1, get("max"), np.nan)
    if caption is None:
        seeds = ", ".join(str(s) for s in agg.get("seeds", []))
        caption = (f"Bars: mean over seeds {seeds}; error bars: "
                   + ("\u00b11 sample standard deviation (ddof 1) over the seeds" if spread == "std" else
                      "min..max over the seeds") + "; none where a cell has fewer than two seeds.")
    kwargs.setdefault("colors", method_colors([r["method"] for r in rows]))
    return panel_chart([r["method"] for r in rows], cols, mean, path, lo=lo, hi=hi, title=title, caption=caption,
                       **kwargs)


def intervals_chart(
    intervals: Mapping | Sequence,
    path: str | os.PathLike,
    *,
    columns: Sequence[str] | None = None,
    comparisons: Sequence[str] | None = None,
    title: str = "Paired differences of the calibrated score",
    caption: str | None = None,
    **kwargs,
) -> Path:
    """Paired bootstrap results (``stats.paired_bootstrap``; ``{seed: [result, ...]}`` or a list) as bars at
    the estimate with the interval as error bars, one row per (comparison, seed), coloured by comparison;
    ``comparisons``: only these (``"a - b"`` names), in that order."""
    items = ([(str(seed), res) for seed, lst in intervals.items() for res in lst] if isinstance(intervals, Mapping)
             else [("-", res) for res in intervals])
    if comparisons is not None:
        items = [it for it in items if it[1]["comparison"] in comparisons]
        items.sort(key=lambda it: list(comparisons).index(it[1]["comparison"]))
    if not items:
        raise ValueError("intervals: empty; expected paired bootstrap results (stats.compare)")
    cols = list(columns or [tables.TOTAL, *tables.TABLE_EMBODIMENTS])
    order = list(dict.fromkeys(res["comparison"] for _, res in items))
    items = sorted(items, key=lambda it: order.index(it[1]["comparison"]))
    labels = [f"{res['comparison']}" + (f" (seed {seed})" if seed != "-" else "") for seed, res in items]
    est, lo, hi = (np.array([[_num((res["columns"].get(c) or {}).get(k)) for c in cols] for _, res in items])
                   for k in ("estimate", "lo", "hi"))
    colors = [PALETTE[order.index(res["comparison"]) % len(PALETTE)] for _, res in items]
    if caption is None:
        first = items[0][1]
        caption = (f"Bars: the difference of the two rows' mean scores over the shared test pairs; error bars: "
                   f"paired bootstrap {100 * first['level']:g} % percentile interval over test samples "
                   f"({first['n_boot']} replicates). An interval that excludes 0 is a difference beyond the "
                   "sampling noise of the test split.")
    return panel_chart(labels, cols, est, path, lo=lo, hi=hi, title=title, caption=caption, colors=colors, **kwargs)


#: names a table column or row key may have for the object-selection accuracy (the benchmark's)
OBJECT_SELECTION_KEYS = ("object_selection", "Object selection", "Object selection (%)", "Object Selection")


def object_selection_values(table: Mapping) -> np.ndarray | None:
    """Per-row object-selection accuracy in percent, or None if no row has one. Read from
    ``row["object_selection"]`` (a share in [0, 1], or a mapping with ``"accuracy"`` / ``"value"``) or
    from a column named like ``OBJECT_SELECTION_KEYS`` (already in percent when above 1)."""
    out = []
    for r in table["rows"]:
        if tables.SELECTION in r.get("extra", {}):  # the benchmark's own column: already in percent
            out.append(_num(r["extra"][tables.SELECTION]))
            continue
        v = next((r[k] for k in OBJECT_SELECTION_KEYS if k in r), None)
        if v is None:
            v = next((r["values"][k] for k in OBJECT_SELECTION_KEYS if k in r.get("values", {})), None)
        if isinstance(v, Mapping):
            v = v.get("accuracy", v.get("value", v.get("mean")))
        v = _num(v)
        out.append(100.0 * v if math.isfinite(v) and abs(v) <= 1.0 else v)
    arr = np.asarray(out, dtype=np.float64)
    return arr if np.isfinite(arr).any() else None


def object_selection_chart(
    table: Mapping,
    path: str | os.PathLike,
    *,
    extra_columns: Sequence[str] | None = None,
    title: str = "Object selection and per-category score",
    caption: str | None = None,
    **kwargs,
) -> Path | None:
    """Object-selection accuracy (%) beside the per-category scores and any further columns (per
    description tier) of a benchmark table; None (nothing written) when the table has no object-selection
    value. ``extra_columns`` default: the table's columns that are neither the paper's nor the
    official total, nor object selection."""
    acc = object_selection_values(table)
    if acc is None:
        return None
    known = {*tables.COLUMNS, tables.OFFICIAL_TOTAL, *OBJECT_SELECTION_KEYS}
    extra = list(extra_columns if extra_columns is not None else
                 [c for c in [*table["columns"], *table.get("extra_columns", ())] if c not in known])
    cols = [c for c in tables.CATEGORIES if c in table["columns"]] + extra
    vals = np.concatenate([acc[:, None], _column_values(table, cols)], axis=1)
    if caption is None:
        caption = ("Object selection: the share of predictions whose end is nearer the target's goal point than "
                   "any other candidate's (percent). The other panels: mean calibrated score of the samples in "
                   "each category" + (" or description tier." if extra else "."))
    kwargs.setdefault("colors", method_colors([r["method"] for r in table["rows"]]))
    return panel_chart([r["method"] for r in table["rows"]], ["Object selection (%)", *cols], vals, path,
                       title=title, caption=caption, **kwargs)


# ---------------------------------------------------------------- traces


def draw_trace(img: np.ndarray, trace_px: np.ndarray, color, *, thickness: int = 2, scale: float = 1.0) -> None:
    """Draw a pixel trace (centres at half-integers) as a polyline with a dot on each waypoint, in place."""
    pts = np.asarray(trace_px, dtype=np.float64) * scale - 0.5
    if not np.isfinite(pts).all() or len(pts) == 0:
        return
    shift = 4  # sub-pixel precision of cv2 drawing
    ipts = np.round(pts * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [ipts], False, tuple(int(c) for c in color), thickness, cv2.LINE_AA, shift)
    for p in ipts[:, 0]:
        cv2.circle(img, (int(p[0]), int(p[1])), (thickness + 1) << shift, tuple(int(c) for c in color), -1,
                   cv2.LINE_AA, shift)


def four_embodiments_figure(
    image_rgb: np.ndarray,
    traces_px: np.ndarray,
    path: str | os.PathLike,
    *,
    names: Sequence[str] = NAVITRACE_NAMES,
    title: str | None = None,
    instruction: str | None = None,
    goal_px=None,
    upscale: int | None = None,
    thickness: int = 3,
    columns: int = 2,
) -> Path:
    """The image once per embodiment, in a grid of ``columns`` panels: panel ``e`` shows trace ``e`` in
    ``PALETTE[e]`` (the others faint, blended half into the image, for comparison) under a header with the
    embodiment's name; the goal pixel as a ring if given; ``title`` and the quoted ``instruction`` wrapped
    above the grid, never cut.

    image_rgb: ``uint8 [H, W, 3]``; traces_px: ``[E, N, 2]`` pixels of that image; goal_px: ``[2]``.
    ``upscale`` default: panels at least 256 px wide. Returns the PNG path.
    """
    img = np.asarray(image_rgb)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image_rgb: shape {img.shape}; expected [H, W, 3] uint8")
    tr = np.asarray(traces_px, dtype=np.float64)
    if tr.ndim != 3 or tr.shape[2] != 2 or not 1 <= tr.shape[0] <= len(names):
        raise ValueError(f"traces_px: shape {tr.shape}; expected [E, N, 2] with 1 <= E <= {len(names)}")
    h, w = img.shape[:2]
    upscale = upscale or max(1, math.ceil(256 / w))
    big = cv2.resize(img.astype(np.uint8), (w * upscale, h * upscale), interpolation=cv2.INTER_NEAREST)
    panels = []
    for e in range(tr.shape[0]):
        faint = big.copy()
        for o in range(tr.shape[0]):
            if o != e:
                draw_trace(faint, tr[o], PALETTE[o % len(PALETTE)], thickness=1, scale=upscale)
        pane = cv2.addWeighted(big, 0.5, faint, 0.5, 0.0)
        draw_trace(pane, tr[e], PALETTE[e % len(PALETTE)], thickness=thickness, scale=upscale)
        if goal_px is not None and np.isfinite(np.asarray(goal_px, dtype=np.float64)).all():
            g = (np.asarray(goal_px, dtype=np.float64) * upscale - 0.5).round().astype(int)
            cv2.circle(pane, (int(g[0]), int(g[1])), 7, INK, 3, cv2.LINE_AA)
            cv2.circle(pane, (int(g[0]), int(g[1])), 7, WHITE, 1, cv2.LINE_AA)
        panels.append(np.concatenate([_swatch_header(names[e], PALETTE[e % len(PALETTE)], pane.shape[1]), pane]))
    gap, ncol = 10, max(1, min(columns, len(panels)))
    blank = np.full_like(panels[0], 255)
    rows = []
    for r0 in range(0, len(panels), ncol):
        row = (panels[r0:r0 + ncol] + [blank] * ncol)[:ncol]
        rows.append(np.concatenate([x for p in row for x in (p, np.full((p.shape[0], gap, 3), 255, np.uint8))][:-1],
                                   axis=1))
    body = np.concatenate([x for r in rows for x in (r, np.full((gap, r.shape[1], 3), 255, np.uint8))][:-1], axis=0)
    return _write_png(path, _frame(body, title=title, subtitle=f'"{instruction}"' if instruction else None,
                                   caption=None))


def _swatch_header(name: str, color, width: int) -> np.ndarray:
    _, th, _ = text_size(name)
    strip = np.full((th + 12, width, 3), 255, np.uint8)
    cv2.rectangle(strip, (0, 3), (13, th + 6), tuple(int(c) for c in color), -1)
    put_text(strip, name, 20, th + 5)
    return strip


# ---------------------------------------------------------------- rerun


def _label_annotation() -> list[tuple[int, str]]:
    out = []
    for line in NAVITRACE_TSV.read_text(encoding="utf-8").splitlines()[1:]:
        parts = line.split("\t")
        if len(parts) >= 2 and parts[0].strip().isdigit():
            out.append((int(parts[0]), parts[1]))
    return out


def write_rerun(
    path: str | os.PathLike,
    samples: Sequence[Mapping],
    *,
    embodiment_names: Sequence[str] = NAVITRACE_NAMES,
    application_id: str = "ctjax_eval",
) -> Path:
    """Write an ``.rrd`` recording of evaluation results, one timeline step (``sample``) per sample.

    Each sample is a mapping with ``image`` (uint8 ``[H, W, 3]``) and optionally ``seg`` (label ids
    ``[h, w]``), ``cost_maps`` (``[E, h, w]``), ``predicted`` (``{method: [E, N, 2]}`` pixels of ``image``),
    ``initial`` (``[N, 2]``), ``reference`` (``[E, N, 2]``), ``sample_id`` and ``scores``
    (``{method: [E]}``). Entities: ``image``, ``image/predicted/<method>/<embodiment>``,
    ``image/initial``, ``image/reference/<embodiment>``, ``labels``, ``cost/<embodiment>``, ``scores``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(application_id)
    rec.save(str(path))
    rec.log("labels", rr.AnnotationContext(_label_annotation()), static=True)
    for i, s in enumerate(samples):
        rec.set_time("sample", sequence=i)
        img = np.asarray(s["image"])
        rec.log("image", rr.Image(img))
        if s.get("seg") is not None:
            rec.log("labels", rr.SegmentationImage(np.asarray(s["seg"]).astype(np.uint8)))
        if s.get("cost_maps") is not None:
            for e, cm in enumerate(np.asarray(s["cost_maps"], dtype=np.float32)):
                rec.log(f"cost/{_ent(embodiment_names[e])}", rr.DepthImage(cm, colormap="viridis"))
        for method, tr in (s.get("predicted") or {}).items():
            for e, t in enumerate(np.asarray(tr, dtype=np.float32)):
                rec.log(f"image/predicted/{_ent(method)}/{_ent(embodiment_names[e])}",
                        rr.LineStrips2D([t], colors=[PALETTE[e % len(PALETTE)]], radii=1.0))
        if s.get("initial") is not None:
            rec.log("image/initial", rr.LineStrips2D([np.asarray(s["initial"], np.float32)], colors=[(255, 255, 255)],
                                                      radii=1.0))
        if s.get("reference") is not None:
            for e, t in enumerate(np.asarray(s["reference"], dtype=np.float32)):
                rec.log(f"image/reference/{_ent(embodiment_names[e])}",
                        rr.LineStrips2D([t], colors=[(40, 40, 40)], radii=0.7))
        if s.get("scores") is not None or s.get("sample_id") is not None:
            info = {"sample_id": str(s.get("sample_id", i)),
                    "scores": {m: [None if not math.isfinite(v) else float(v) for v in np.ravel(sc)]
                               for m, sc in (s.get("scores") or {}).items()}}
            rec.log("scores", rr.TextDocument(json.dumps(info, indent=1), media_type="text/markdown"))
    rec.flush()
    rec.disconnect()
    return path


def _ent(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in str(name))
