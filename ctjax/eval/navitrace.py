"""NaviTrace-compatible trace scoring, dataset loading and the official prediction TSV.

This reproduces the official NaviTrace evaluation (leggedrobotics/navitrace_evaluation, MIT licensed)
behaviour for behaviour, its quirks included, so that a score computed here equals the leaderboard's:

* Coordinates are pixels of the original image, ``[x, y] = [col, row]``, any number of points.
* For each ground-truth trace ``g`` of the (sample, embodiment) pair, ``g`` is rasterised with
  ``skimage.draw.line_aa`` between consecutive vertices rounded with Python ``round`` (half to even),
  clipped to the image; every returned pixel counts, whatever its intensity. The penalty map is
  ``0.8 * penalty[label][embodiment]`` where the Euclidean distance to the nearest GT pixel is > 35
  (strictly), else 0; labels outside 0..64 give 0.
* If the prediction and ``g`` differ in length, only the shorter one is resampled to the longer one's
  length by arc length; the resampled prediction carries over to the next GT. A shorter trace of one
  point is *multiplied* by the longer length (``array * N``), not repeated (a quirk of the original).
* Semantic term: mean penalty over the Bresenham pixels (``skimage.draw.line``) of consecutive rounded
  prediction points, both endpoints of every segment included, pixels outside the image dropped; no pixel
  at all gives NaN. FDE: distance of the last points. DTW: plain DTW with Euclidean local cost.
* ``raw = min(DTW + FDE + semantic)`` over the GTs with Python ``min`` (so a NaN first wins, a NaN later
  loses), ``score = (3234.75 - raw) / 3234.75 * 100``, no clipping.

Distances to the GT pixels come from OpenCV's exact Euclidean distance transform
(``cv2.DIST_L2`` with ``cv2.DIST_MASK_PRECISE``, Felzenszwalb's algorithm), equal to the official KD-tree
query; the strict ``> 35`` test is done on the (integer) squared distance so it is exact.

Where the original crashes, this module answers instead (documented deviations): a GT trace with no pixel
inside the image raises ``ValueError`` (the original's KD-tree of no points fails); a prediction that is
empty, unparseable, not a list of pairs or non-finite is NaN (invalid); a multi-point prediction of zero
length (resampled by 0/0) and one with a segment longer than ``MAX_SEGMENT_PIXELS`` are NaN. DTW's local
costs are ``sqrt(dx*dx + dy*dy)``, which can differ from ``np.linalg.norm`` in the last bit.
"""

from __future__ import annotations

import ast
import csv
import dataclasses
import io
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow.parquet as pq
from PIL import Image
from scipy.spatial import cKDTree
from skimage.draw import line as _sk_line
from skimage.draw import line_aa as _sk_line_aa

from ctjax import console
from ctjax.embodiments import NAVITRACE_NAMES, embodiment_id, navitrace_name
from data_pipeline.costmap import NAVITRACE_TSV

PENALTY_SCALE = 0.8
DISTANCE_THRESHOLD = 35.0
MAX_RAW = 3234.75
NUM_LABELS = 65
MAX_SEGMENT_PIXELS = 10_000_000  # longer prediction segments make the row invalid (see semantic_penalty)
PENALTY_TABLE_PATH = NAVITRACE_TSV  # the one copy in the wheel: data_pipeline/reference/

#: Embodiment columns in the paper's table order.
TABLE_EMBODIMENTS: tuple[str, ...] = ("Bicycle", "Human", "Legged Robot", "Wheeled Robot")
#: NaviTrace scenario categories in the paper's table order.
CATEGORIES: tuple[str, ...] = (
    "Accessibility",
    "Dynamic Obstacle",
    "Geometric Terrain",
    "Semantic Terrain",
    "Social Norms",
    "Stationary Obstacle",
    "Visibility",
)
TSV_COLUMNS: tuple[str, ...] = ("sample_id", "embodiment", "category", "raw_response", "reasoning", "prediction")


# ----------------------------------------------------------------------------------------------------
# Penalty table
# ----------------------------------------------------------------------------------------------------


@lru_cache(maxsize=4)
def load_penalty_table(path: str | os.PathLike | None = None) -> np.ndarray:
    """NaviTrace's per-embodiment penalty table as float64 ``[65, E]`` in ctjax embodiment order.

    Rows are Mapillary Vistas v1.2 ids 0..64 (the table's ``id`` column), columns follow
    ``ctjax.embodiments`` (human, legged, wheeled, bicycle). Values are the table's, unscaled.
    """
    path = Path(path) if path is not None else PENALTY_TABLE_PATH
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f, delimiter="\t"))
    header, body = rows[0], [r for r in rows[1:] if r]
    missing = [c for c in ("id", "category", *NAVITRACE_NAMES) if c not in header]
    if missing:
        raise ValueError(
            f"{path}: penalty table lacks column(s) {missing}; expected id, category, {list(NAVITRACE_NAMES)}")
    table = np.full((NUM_LABELS, len(NAVITRACE_NAMES)), np.nan)
    for r in body:
        i = int(r[header.index("id")])
        if not 0 <= i < NUM_LABELS:
            raise ValueError(f"{path}: id {i} outside 0..{NUM_LABELS - 1}")
        for e, name in enumerate(NAVITRACE_NAMES):
            table[i, e] = float(r[header.index(name)])
    if np.isnan(table).any():
        raise ValueError(f"{path}: ids {np.nonzero(np.isnan(table).any(1))[0].tolist()} missing from the table")
    table.setflags(write=False)
    return table


def penalty_lut(embodiment: int | str) -> np.ndarray:
    """``0.8 * penalty[label][embodiment]`` for label ids 0..64 as float64 ``[65]``."""
    return PENALTY_SCALE * load_penalty_table()[:, embodiment_id(embodiment)]


def label_penalties(mask: np.ndarray, embodiment: int | str) -> np.ndarray:
    """Per-pixel scaled penalty of a label mask, 0 for labels outside 0..64 (float64 ``[H, W]``)."""
    lut = penalty_lut(embodiment)
    m = np.asarray(mask).astype(np.int64)
    inside = (m >= 0) & (m < NUM_LABELS)
    return np.where(inside, lut[np.clip(m, 0, NUM_LABELS - 1)], 0.0)


# ----------------------------------------------------------------------------------------------------
# Scorer pieces
# ----------------------------------------------------------------------------------------------------


def rasterize_ground_truth(gt_px: np.ndarray, height: int, width: int) -> np.ndarray:
    """Boolean ``[H, W]`` mask of the GT pixels: ``line_aa`` between rounded vertices, clipped."""
    gt = np.asarray(gt_px, dtype=np.float64)
    out = np.zeros((height, width), dtype=bool)
    if len(gt) == 1:
        r, c = int(round(gt[0, 1])), int(round(gt[0, 0]))
        if 0 <= r < height and 0 <= c < width:
            out[r, c] = True
        return out
    for p1, p2 in zip(gt[:-1], gt[1:]):
        rr, cc, _ = _sk_line_aa(int(round(p1[1])), int(round(p1[0])), int(round(p2[1])), int(round(p2[0])))
        ok = (rr >= 0) & (rr < height) & (cc >= 0) & (cc < width)
        out[rr[ok], cc[ok]] = True
    return out


def distance_to_mask(mask_HxW: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance of every pixel to the nearest True pixel (float64 ``[H, W]``).

    ``inf`` everywhere when the mask has no True pixel.
    """
    mask = np.asarray(mask_HxW, dtype=bool)
    if not mask.any():
        return np.full(mask.shape, np.inf)
    src = np.where(mask, 0, 1).astype(np.uint8)
    return cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64)


def penalty_map(mask: np.ndarray, gt_px: np.ndarray, embodiment: int | str) -> np.ndarray:
    """The official penalty mask for one GT trace: label penalty where distance to GT > 35, else 0."""
    mask = np.asarray(mask)
    h, w = mask.shape
    gt_pixels = rasterize_ground_truth(gt_px, h, w)
    if not gt_pixels.any():
        raise ValueError(
            f"ground_truths_px: a ground-truth trace has no pixel inside the {w}x{h} image; "
            "expected [x, y] pixel coordinates of the original image"
        )
    d = distance_to_mask(gt_pixels)
    far = np.rint(d * d) > DISTANCE_THRESHOLD**2  # squared distances are integers: exact strict test
    return np.where(far, label_penalties(mask, embodiment), 0.0)


class SparsePenaltyMap:
    """``penalty_map(mask, gt_px, embodiment)`` evaluated only at the pixels asked for, same values exactly.

    The benchmark scores many methods against the same GT, and the full map costs a distance transform of
    the whole image (about 70 ms at 1024 px); the semantic term reads it at a few hundred pixels. This
    keeps the GT pixels in a KD-tree and gives ``m[rr, cc]`` = label penalty where the squared distance to
    the nearest GT pixel (integers, so exact) exceeds 35**2, else 0. ``semantic_penalty`` accepts it in
    place of the array.
    """

    def __init__(self, mask: np.ndarray, gt_px: np.ndarray, embodiment: int | str):
        self._mask = np.asarray(mask)
        self.shape = self._mask.shape
        h, w = self.shape
        gt_pixels = rasterize_ground_truth(gt_px, h, w)
        if not gt_pixels.any():
            raise ValueError(
                f"ground_truths_px: a ground-truth trace has no pixel inside the {w}x{h} image; "
                "expected [x, y] pixel coordinates of the original image"
            )
        self._pts = np.argwhere(gt_pixels).astype(np.int64)  # [M, 2] (row, col)
        self._tree = cKDTree(self._pts)
        self._lut = penalty_lut(embodiment)

    def __getitem__(self, index: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        rr, cc = (np.asarray(i, dtype=np.int64).ravel() for i in index)
        if rr.size == 0:
            return np.zeros(0)
        # pixels with no GT pixel within 35.5 (a margin over 35 that float rounding cannot cross) are far;
        # for the others the squared distance to the nearest GT pixel is recomputed in integers (exact)
        dist, k = self._tree.query(np.stack([rr, cc], axis=-1).astype(np.float64),
                                   distance_upper_bound=DISTANCE_THRESHOLD + 0.5)
        found = np.isfinite(dist)
        near = self._pts[np.where(found, k, 0)]
        d2 = np.where(found, (near[:, 0] - rr) ** 2 + (near[:, 1] - cc) ** 2, np.iinfo(np.int64).max)
        labels = self._mask[rr, cc].astype(np.int64)
        inside = (labels >= 0) & (labels < NUM_LABELS)
        pen = np.where(inside, self._lut[np.clip(labels, 0, NUM_LABELS - 1)], 0.0)
        return np.where(d2 > int(DISTANCE_THRESHOLD**2), pen, 0.0)


def resample_to_match_length(trace_1: np.ndarray, trace_2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Resample only the shorter trace to the longer one's length by arc length (official quirks)."""
    if len(trace_1) == len(trace_2):
        return trace_1, trace_2
    if len(trace_1) > len(trace_2):
        longer, shorter = trace_1, trace_2
    else:
        shorter, longer = trace_1, trace_2
    if len(shorter) == 1:
        resampled = shorter * len(longer)  # sic: the original multiplies the point by N
    else:
        seg = [np.linalg.norm(shorter[i] - shorter[i - 1]) for i in range(1, len(shorter))]
        with np.errstate(invalid="ignore", divide="ignore"):
            dists = np.cumsum([0.0, *seg])
            dists = dists / dists[-1]
        t = np.linspace(0.0, 1.0, len(longer))
        resampled = np.column_stack([np.interp(t, dists, shorter[:, 0]), np.interp(t, dists, shorter[:, 1])])
    if len(trace_1) > len(trace_2):
        return longer, resampled
    return resampled, longer


def semantic_penalty(prediction_px: np.ndarray, penalty_HxW: np.ndarray) -> float:
    """Mean penalty over the Bresenham pixels of the rounded prediction segments; NaN if none."""
    h, w = penalty_HxW.shape
    if not np.isfinite(prediction_px).all():  # a zero-length trace resampled by 0/0 (the original crashes)
        return math.nan
    if np.abs(np.diff(np.asarray(prediction_px, dtype=np.float64), axis=0)).max(initial=0.0) > MAX_SEGMENT_PIXELS:
        return math.nan  # the original would rasterise billions of pixels and run out of memory
    values = []
    for p1, p2 in zip(prediction_px[:-1], prediction_px[1:]):
        x1, y1 = int(round(p1[0])), int(round(p1[1]))
        x2, y2 = int(round(p2[0])), int(round(p2[1]))
        rr, cc = _sk_line(y1, x1, y2, x2)
        ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        values.append(penalty_HxW[rr[ok], cc[ok]])
    if not values:
        return math.nan
    allv = np.concatenate(values)
    return float(np.mean(allv)) if allv.size else math.nan


def fde(prediction_px: np.ndarray, gt_px: np.ndarray) -> float:
    """Final displacement error: Euclidean distance of the last points."""
    return float(np.linalg.norm(prediction_px[-1] - gt_px[-1]))


def dtw(a: np.ndarray, b: np.ndarray) -> float:
    """Plain dynamic time warping with Euclidean local cost, steps (i-1,j), (i,j-1), (i-1,j-1)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    diff = a[:, None, :] - b[None, :, :]
    local = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]).tolist()
    n, m = len(a), len(b)
    inf = math.inf
    prev = [0.0] + [inf] * m
    for i in range(n):
        cur = [inf] * (m + 1)
        row = local[i]
        for j in range(1, m + 1):
            best = prev[j]
            if cur[j - 1] < best:
                best = cur[j - 1]
            if prev[j - 1] < best:
                best = prev[j - 1]
            cur[j] = row[j - 1] + best
        prev = cur
    return float(prev[m])


def raw_to_score(raw: float, normaliser: float = MAX_RAW) -> float:
    """NaviTrace's normalised score (higher is better): ``(normaliser - raw) / normaliser * 100``; NaN stays
    NaN. The official normaliser is 3234.75; a calibrated benchmark passes its own (``ctjax.eval.report``)."""
    return (normaliser - raw) / normaliser * 100.0


# ----------------------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------------------


def parse_prediction(prediction: Any) -> np.ndarray | None:
    """A prediction as float64 ``[n, 2]`` pixels, or None when invalid (unparseable, empty, not pairs,
    non-finite). Strings are parsed as JSON (the TSV's ``prediction`` column)."""
    if prediction is None:
        return None
    if isinstance(prediction, float) and math.isnan(prediction):  # empty TSV cell read as NaN
        return None
    if isinstance(prediction, (bytes, str)):
        text = prediction.decode() if isinstance(prediction, bytes) else prediction
        if not text.strip():
            return None
        try:
            prediction = json.loads(text)
        except (json.JSONDecodeError, ValueError):
            return None
    try:
        arr = np.asarray(prediction, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] == 0 or not np.isfinite(arr).all():
        return None
    return arr


def _ground_truths(ground_truths_px: Any) -> list[np.ndarray]:
    expected = "a list of [M, 2] pixel traces ([x, y] = [col, row]) or one [M, 2] / [K, M, 2] array"
    if ground_truths_px is None:
        raise ValueError(f"ground_truths_px: got None (hidden ground truth?); expected {expected}")
    if isinstance(ground_truths_px, np.ndarray):
        arr = ground_truths_px.astype(np.float64)
        if arr.ndim == 2:
            items = [arr]
        elif arr.ndim == 3:
            items = list(arr)
        else:
            raise ValueError(f"ground_truths_px: array of shape {arr.shape}; expected {expected}")
    else:
        items = list(ground_truths_px)
        if items and np.ndim(items[0]) == 1:  # a single trace given as a list of points
            items = [items]
    out = []
    for k, g in enumerate(items):
        try:
            g = np.asarray(g, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"ground_truths_px[{k}]: not numeric; expected {expected}") from None
        if g.ndim != 2 or g.shape[1] != 2 or len(g) == 0 or not np.isfinite(g).all():
            raise ValueError(f"ground_truths_px[{k}]: shape {g.shape} or non-finite values; expected {expected}")
        out.append(g)
    if not out:
        raise ValueError(f"ground_truths_px: empty; expected {expected}")
    return out


def _mask(mask: Any) -> np.ndarray:
    m = np.asarray(mask)
    if m.ndim == 3 and m.shape[2] == 1:
        m = m[..., 0]
    if m.ndim != 2 or not np.issubdtype(m.dtype, np.integer) and not np.issubdtype(m.dtype, np.floating):
        raise ValueError(f"mask: got shape {m.shape} dtype {m.dtype}; expected an integer label image [H, W]")
    return m


def score_components(prediction_px: Any, ground_truths_px: Any, mask: Any, embodiment: int | str, *,
                     penalty_maps: Sequence[Any] | None = None) -> list[dict]:
    """Per GT (in order): ``{"dtw", "fde", "semantic", "raw"}`` as the official scorer computes them,
    the resampled prediction carried over from one GT to the next. Empty list for an invalid prediction.

    penalty_maps: optional, one per GT, ``penalty_map(mask, gt, embodiment)`` or a ``SparsePenaltyMap`` of
    it, precomputed to score several predictions against the same GTs; the result is the same."""
    embodiment_id(embodiment)  # validates
    gts = _ground_truths(ground_truths_px)
    m = _mask(mask)
    if penalty_maps is not None and len(penalty_maps) != len(gts):
        raise ValueError(f"penalty_maps: {len(penalty_maps)} maps for {len(gts)} ground truths; expected one per GT")
    pred = parse_prediction(prediction_px)
    if pred is None:
        return []
    out = []
    for k, gt in enumerate(gts):
        pen = penalty_map(m, gt, embodiment) if penalty_maps is None else penalty_maps[k]
        if len(pred) != len(gt):
            pred, gt = resample_to_match_length(pred, gt)
        sem = semantic_penalty(pred, pen)
        f = fde(pred, gt)
        d = dtw(pred, gt)
        out.append({"dtw": d, "fde": f, "semantic": sem, "raw": d + f + sem})
    return out


def raw_score(prediction_px: Any, ground_truths_px: Any, mask: Any, embodiment: int | str, *,
              penalty_maps: Sequence[Any] | None = None) -> float:
    """The official raw error (lower is better): Python ``min`` over the GTs; NaN if invalid.
    ``penalty_maps`` as in ``score_components``."""
    comps = score_components(prediction_px, ground_truths_px, mask, embodiment, penalty_maps=penalty_maps)
    if not comps:
        return math.nan
    return float(min(c["raw"] for c in comps))


def score_sample(prediction_px: Any, ground_truths_px: Any, mask: Any, embodiment: int | str) -> float:
    """NaviTrace score of one (sample, embodiment) prediction: ``(3234.75 - raw) / 3234.75 * 100``.

    prediction_px: ``[n, 2]`` pixels ``[x, y]`` (array, nested list or JSON string); invalid -> NaN.
    ground_truths_px: the GT traces of this embodiment, ``[M_k, 2]`` pixels each.
    mask: Mapillary label ids ``[H, W]`` of the original image.
    embodiment: NaviTrace name ("Legged Robot"), ctjax name ("legged") or id.
    """
    return raw_to_score(raw_score(prediction_px, ground_truths_px, mask, embodiment))


# ----------------------------------------------------------------------------------------------------
# Tables over many rows
# ----------------------------------------------------------------------------------------------------


def canonical_category(name: str) -> str:
    """Map "social_norms", "social norms", "Social Norms" to the NaviTrace spelling; others unchanged."""
    key = str(name).strip().replace("_", " ").replace("-", " ").lower()
    for c in CATEGORIES:
        if c.lower() == key:
            return c
    return str(name).strip()


@dataclasses.dataclass(frozen=True)
class ScoredRow:
    """One (sample, embodiment) row with its score (NaN when invalid)."""

    sample_id: str
    embodiment: str  # NaviTrace name
    categories: tuple[str, ...]
    score: float


def _nanmean(values: Sequence[float]) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[~np.isnan(v)]
    return float(v.mean()) if v.size else math.nan


def summarize(rows: Iterable[ScoredRow]) -> dict:
    """The official summary: total mean over rows, per-embodiment and per-category means (a row counts
    fully in each of its categories); NaN rows are excluded from every mean and counted as invalid.

    Returns ``{"total", "count", "invalid", "embodiment": {name: mean}, "category": {name: mean},
    "embodiment_count": {...}, "category_count": {...}}``; the paper's embodiments and categories are
    always present (NaN when they have no valid row), others seen in the rows are added after them.
    """
    rows = list(rows)
    by_e: dict[str, list[float]] = {e: [] for e in TABLE_EMBODIMENTS}
    by_c: dict[str, list[float]] = {c: [] for c in CATEGORIES}
    for r in rows:
        by_e.setdefault(r.embodiment, []).append(r.score)
        for c in r.categories:  # like the original's pandas explode: a repeated category counts twice
            by_c.setdefault(c, []).append(r.score)
    scores = [r.score for r in rows]
    return {
        "total": _nanmean(scores),
        "count": len(rows),
        "invalid": int(sum(math.isnan(s) for s in scores)),
        "embodiment": {k: _nanmean(v) for k, v in by_e.items()},
        "category": {k: _nanmean(v) for k, v in by_c.items()},
        "embodiment_count": {k: int(sum(not math.isnan(s) for s in v)) for k, v in by_e.items()},
        "category_count": {k: int(sum(not math.isnan(s) for s in v)) for k, v in by_c.items()},
    }


# ----------------------------------------------------------------------------------------------------
# NaviTrace dataset (parquet layout of the Hugging Face dataset)
# ----------------------------------------------------------------------------------------------------


def decode_image(value: Any, *, field: str, unchanged: bool = False) -> np.ndarray:
    """Decode an HF ``Image`` feature (``{"bytes", "path"}``), raw bytes, a path or a nested list.

    Colour images come back RGB ``uint8 [H, W, 3]``; ``unchanged=True`` keeps the stored channels and depth
    (label masks).
    """
    if isinstance(value, Mapping):
        data, path = value.get("bytes"), value.get("path")
        if data is None and path:
            data = Path(path).read_bytes()
        value = data
    if isinstance(value, (str, os.PathLike)):
        value = Path(value).read_bytes()
    if isinstance(value, (bytes, bytearray, memoryview)):
        img = _decode_bytes(bytes(value), field=field, unchanged=unchanged)
        if unchanged and img.ndim == 3:
            # a colour-encoded label mask: all channels equal is the only form we accept
            if not (img == img[..., :1]).all():
                raise ValueError(f"{field}: multi-channel mask with differing channels; expected one label channel")
            img = img[..., 0]
        return img
    if value is None:
        raise ValueError(f"{field}: missing; expected image bytes {{'bytes': ..., 'path': ...}}")
    return np.asarray(value)


def _decode_bytes(data: bytes, *, field: str, unchanged: bool) -> np.ndarray:
    """Decode like ``np.array(PIL.Image.open(...))`` does for HF datasets (palette PNGs give their indices)."""
    try:
        im = Image.open(io.BytesIO(data))
        im.load()
    except Exception as e:  # noqa: BLE001 - any decoder error is a bad field
        raise ValueError(f"{field}: bytes are not a decodable image ({e}); expected PNG/JPEG bytes") from None
    if not unchanged:
        im = im.convert("RGB")
    return np.array(im)


@dataclasses.dataclass
class NaviTraceSample:
    """One NaviTrace sample; images are decoded lazily from their stored bytes."""

    sample_id: str
    task: str
    embodiments: list[str]
    category: list[str]
    ground_truth: dict[str, list[np.ndarray] | None]
    image_data: Any = dataclasses.field(default=None, repr=False)
    mask_data: Any = dataclasses.field(default=None, repr=False)

    @property
    def image(self) -> np.ndarray:
        return decode_image(self.image_data, field=f"sample {self.sample_id}: image")

    @property
    def segmentation_mask(self) -> np.ndarray:
        return decode_image(self.mask_data, field=f"sample {self.sample_id}: segmentation_mask", unchanged=True)


def _parquet_files(path: str | os.PathLike) -> list[Path]:
    p = Path(path)
    if p.is_dir():
        files = sorted(p.rglob("*.parquet"))
        if not files:
            raise FileNotFoundError(f"{p}: no *.parquet files; expected the NaviTrace dataset's parquet shards")
        return files
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file")
    return [p]


def load_navitrace(path: str | os.PathLike, *, split: str | None = None) -> dict[str, NaviTraceSample]:
    """Load NaviTrace samples from a parquet file or a directory of them (the HF dataset's layout).

    Columns: ``sample_id, task, embodiments, image, segmentation_mask, ground_truth, category``;
    ``ground_truth`` is a struct keyed by NaviTrace embodiment name whose value is a list of traces
    (lists of [x, y]) or null (hidden). With ``split``, only files whose name contains it are read.
    Returns samples keyed by ``str(sample_id)``.
    """
    files = _parquet_files(path)
    if split is not None:
        files = [f for f in files if split in f.name] or files
    required = ("sample_id", "task", "embodiments", "image", "segmentation_mask", "ground_truth", "category")
    samples: dict[str, NaviTraceSample] = {}
    for f in files:
        table = pq.read_table(f)
        missing = [c for c in required if c not in table.column_names]
        if missing:
            raise ValueError(f"{f}: missing column(s) {missing}; expected {list(required)}")
        for row in table.to_pylist():
            sid = str(row["sample_id"])
            gt_raw = row["ground_truth"]
            if isinstance(gt_raw, str):
                gt_raw = json.loads(gt_raw)
            if not isinstance(gt_raw, Mapping):
                raise ValueError(
                    f"{f}: sample {sid}: ground_truth must be keyed by embodiment name, got {type(gt_raw)}")
            gt = {
                navitrace_name(k): (None if v is None else [np.asarray(t, dtype=np.float64) for t in v])
                for k, v in gt_raw.items()
            }
            cats = row["category"]
            cats = [cats] if isinstance(cats, str) else list(cats or [])
            samples[sid] = NaviTraceSample(
                sample_id=sid,
                task=str(row["task"]),
                embodiments=[navitrace_name(e) for e in (row["embodiments"] or [])],
                category=[canonical_category(c) for c in cats],
                ground_truth=gt,
                image_data=row["image"],
                mask_data=row["segmentation_mask"],
            )
    return samples


# ----------------------------------------------------------------------------------------------------
# Prediction TSV (official layout)
# ----------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class PredictionRow:
    sample_id: str
    embodiment: str
    category: list[str]
    raw_response: str = ""
    reasoning: str = ""
    prediction: np.ndarray | None = None  # None: invalid / unparseable


def _parse_category(text: str) -> list[str]:
    text = (text or "").strip()
    if not text:
        return []
    for parse in (json.loads, ast.literal_eval):  # JSON or the Python list repr pandas writes
        try:
            val = parse(text)
        except (ValueError, SyntaxError):
            continue
        if isinstance(val, str):
            return [canonical_category(val)]
        if isinstance(val, (list, tuple)):
            return [canonical_category(v) for v in val]
    return [canonical_category(c) for c in text.split(",") if c.strip()]


def read_predictions(path: str | os.PathLike) -> list[PredictionRow]:
    """Read the official prediction TSV (as written by pandas ``to_csv(sep="\\t")``)."""
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f, delimiter="\t")
        missing = [c for c in ("sample_id", "embodiment", "prediction") if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing column(s) {missing}; expected {list(TSV_COLUMNS)}")
        rows = []
        for line in reader:
            rows.append(
                PredictionRow(
                    sample_id=str(line["sample_id"]),
                    embodiment=navitrace_name(line["embodiment"]),
                    category=_parse_category(line.get("category", "")),
                    raw_response=line.get("raw_response") or "",
                    reasoning=line.get("reasoning") or "",
                    prediction=parse_prediction(line.get("prediction")),
                )
            )
    return rows


def write_predictions(path: str | os.PathLike, rows: Iterable[PredictionRow]) -> None:
    """Write the official prediction TSV; ``prediction`` as a JSON list of [x, y] (``[]`` if invalid)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.writer(buf, delimiter="\t", lineterminator="\n")
    w.writerow(TSV_COLUMNS)
    for r in rows:
        pred = [] if r.prediction is None else np.asarray(r.prediction, dtype=np.float64).tolist()
        w.writerow([r.sample_id, navitrace_name(r.embodiment), json.dumps(list(r.category)),
                    r.raw_response, r.reasoning, json.dumps(pred)])
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(buf.getvalue(), encoding="utf-8")
    os.replace(tmp, path)


def score_predictions(
    predictions: Iterable[PredictionRow], samples: Mapping[str, NaviTraceSample], *, progress: bool = True
) -> list[ScoredRow]:
    """Score prediction rows against loaded NaviTrace samples (one mask decode per sample)."""
    preds = list(predictions)
    mask_cache: dict[str, np.ndarray] = {}
    out = []
    for p in console.bar(preds, desc="NaviTrace scoring", enabled=progress):
        if p.sample_id not in samples:
            raise KeyError(f"prediction for sample_id {p.sample_id!r}: no such sample in the dataset")
        s = samples[p.sample_id]
        name = navitrace_name(p.embodiment)
        gts = s.ground_truth.get(name)
        if gts is None:
            raise ValueError(f"sample {p.sample_id}: ground truth for {name!r} is hidden or absent")
        if p.prediction is None:
            sc = math.nan
        else:
            if p.sample_id not in mask_cache:
                mask_cache = {p.sample_id: s.segmentation_mask}  # rows of a sample are usually adjacent
            sc = score_sample(p.prediction, gts, mask_cache[p.sample_id], name)
        cats = tuple(p.category) if p.category else tuple(s.category)
        out.append(ScoredRow(p.sample_id, name, tuple(canonical_category(c) for c in cats), sc))
    return out
