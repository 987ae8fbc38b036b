"""Evaluation figures with OpenCV drawing (no matplotlib) and a rerun recording of eval results.

* ``bar_chart``: grouped bars of the benchmark table (one group per column, one bar per method) as PNG.
* ``four_embodiments_figure``: one image with the traces of the four embodiments overlaid.
* ``write_rerun``: an ``.rrd`` with, per sample, the image, the label map, each embodiment's cost map and
  the predicted, initial and reference traces, for browsing results in the rerun viewer.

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
from data_pipeline.costmap import NAVITRACE_TSV

#: RGB colours, one per method / embodiment (colour-blind-friendly Okabe-Ito palette).
PALETTE: tuple[tuple[int, int, int], ...] = (
    (230, 159, 0), (86, 180, 233), (0, 158, 115), (213, 94, 0), (204, 121, 167), (0, 114, 178), (240, 228, 66),
    (120, 120, 120),
)


def _write_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not write PNG")
    return path


def bar_geometry(values: Sequence[float], *, plot_top: int, plot_bottom: int) -> tuple[float, float, int]:
    """Value range (lo, hi) and the zero row of a bar plot spanning rows [plot_top, plot_bottom]."""
    finite = [v for v in values if v is not None and math.isfinite(v)]
    lo, hi = min([0.0, *finite]), max([0.0, *finite])
    if hi - lo < 1e-9:
        hi = lo + 1.0
    span = hi - lo
    lo, hi = lo - 0.05 * span * (lo < 0), hi + 0.05 * span
    zero = int(round(plot_bottom - (0.0 - lo) / (hi - lo) * (plot_bottom - plot_top)))
    return lo, hi, zero


def bar_chart(
    table: Mapping,
    path: str | os.PathLike,
    *,
    columns: Sequence[str] | None = None,
    title: str = "NaviTrace score",
    group_width: int = 90,
    height: int = 420,
) -> Path:
    """Grouped bar chart of a ``tables.build_table`` result: groups are columns, bars are methods.

    Bar ``k`` of group ``g`` spans columns ``[x0, x0 + bar_w)`` with ``x0 = left + g * group_width + 8 +
    k * bar_w``; its height is proportional to the value (zero line drawn, negative bars go down).
    NaN cells are left empty. Returns the PNG path.
    """
    cols = list(columns or table["columns"])
    methods = [r["method"] for r in table["rows"]]
    vals = np.array([[r["values"].get(c, math.nan) for c in cols] for r in table["rows"]], dtype=float).reshape(
        len(methods), len(cols)
    )
    left, top, legend_h, label_h = 60, 40, 22 * max(1, len(methods)), 70
    plot_top, plot_bottom = top, height - label_h - legend_h
    width = left + group_width * len(cols) + 20
    img = np.full((height, width, 3), 255, np.uint8)
    lo, hi, zero = bar_geometry(vals.ravel().tolist(), plot_top=plot_top, plot_bottom=plot_bottom)
    scale = (plot_bottom - plot_top) / (hi - lo)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, title, (left, 24), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    for tick in np.linspace(lo, hi, 5):  # y axis ticks
        y = int(round(zero - tick * scale))
        cv2.line(img, (left - 4, y), (left, y), (0, 0, 0), 1)
        cv2.putText(img, f"{tick:.0f}", (4, y + 4), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.line(img, (left, plot_top), (left, plot_bottom), (0, 0, 0), 1)
    bar_w = max(1, (group_width - 16) // max(1, len(methods)))
    for g, c in enumerate(cols):
        gx = left + g * group_width
        for k in range(len(methods)):
            v = vals[k, g]
            if not math.isfinite(v):
                continue
            x0 = gx + 8 + k * bar_w
            y1 = int(round(zero - v * scale))
            ya, yb = sorted((zero, y1))
            cv2.rectangle(img, (x0, ya), (x0 + bar_w - 1, yb), PALETTE[k % len(PALETTE)], -1)
        for i, word in enumerate(str(c).split()[:3]):  # wrapped column label
            cv2.putText(img, word, (gx + 6, plot_bottom + 16 + 14 * i), font, 0.36, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.line(img, (left, zero), (width - 10, zero), (0, 0, 0), 1)
    for k, m in enumerate(methods):  # legend
        y = plot_bottom + label_h + 22 * k
        cv2.rectangle(img, (left, y - 10), (left + 14, y + 2), PALETTE[k % len(PALETTE)], -1)
        cv2.putText(img, str(m), (left + 20, y), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return _write_png(path, img)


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
    upscale: int | None = None,
    thickness: int = 2,
) -> Path:
    """Same image, four embodiments: the image (upscaled) with one trace per embodiment and a legend.

    image_rgb: ``uint8 [H, W, 3]``; traces_px: ``[E, N, 2]`` pixels of that image. Trace ``e`` is drawn in
    ``PALETTE[e]``. Returns the PNG path.
    """
    img = np.asarray(image_rgb)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image_rgb: shape {img.shape}; expected [H, W, 3] uint8")
    tr = np.asarray(traces_px, dtype=np.float64)
    if tr.ndim != 3 or tr.shape[2] != 2 or tr.shape[0] > len(names):
        raise ValueError(f"traces_px: shape {tr.shape}; expected [E, N, 2] with E <= {len(names)}")
    h, w = img.shape[:2]
    if upscale is None:  # at least 384 px wide
        upscale = max(1, math.ceil(384 / w))
    big = cv2.resize(img.astype(np.uint8), (w * upscale, h * upscale), interpolation=cv2.INTER_NEAREST)
    for e in range(tr.shape[0]):
        draw_trace(big, tr[e], PALETTE[e], thickness=thickness, scale=upscale)
    legend_w = max(big.shape[1], 240)
    if legend_w > big.shape[1]:
        big = np.concatenate([big, np.full((big.shape[0], legend_w - big.shape[1], 3), 255, np.uint8)], axis=1)
    legend = np.full((22 * tr.shape[0] + (24 if title else 6), legend_w, 3), 255, np.uint8)
    y = 4
    if title:
        cv2.putText(legend, title, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        y = 24
    for e in range(tr.shape[0]):
        cv2.rectangle(legend, (6, y + 4), (20, y + 16), PALETTE[e], -1)
        cv2.putText(legend, names[e], (26, y + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        y += 22
    return _write_png(path, np.concatenate([big, legend], axis=0))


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
