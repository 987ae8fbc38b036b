"""The benchmark's reference rows: methods that need no trained model.

A method maps a batch (``ctjax.eval.benchmark``'s docstring) to pixel traces ``[B, E, N, 2]`` at the
resolution of ``batch["seg"]`` (``[x, y] = [col, row]``, centres at half-integers):

* ``vertical_line``: the vertical centre line from the bottom centre to the image centre, the calibration
  line of the benchmark (it scores 0 on average by construction of the calibrated normaliser);
* ``constant_trace(train_mean_traces(train split))``: the mean of the TRAINING labels per embodiment,
  a trace that sees neither image nor words;
* ``straight_line``: the straight line from the start pixel to the goal pixel (an oracle: it knows the goal);
* ``planner_reference``: the labels themselves (the benchmark's upper bound).

Coordinates follow ``ctjax.conventions`` (``xy_to_px``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from ctjax import conventions
from ctjax.conventions import NO_TRACE_STATUS, NUM_WAYPOINTS
from ctjax.embodiments import EMBODIMENTS
from ctjax.eval import tables
from data_pipeline.dataset import SplitView

BatchMethod = Callable[[dict], np.ndarray]
N_POINTS = NUM_WAYPOINTS

# Row names (one home: ctjax.eval.tables)
VERTICAL, CONSTANT, STRAIGHT, PLANNER = tables.VERTICAL, tables.CONSTANT, tables.STRAIGHT, tables.PLANNER


def num_embodiments(batch: Mapping) -> int:
    """Embodiments of a batch: the second axis of ``ref_traces``, or every embodiment without it."""
    return np.asarray(batch["ref_traces"]).shape[1] if batch.get("ref_traces") is not None else len(EMBODIMENTS)


def _broadcast(line_px: np.ndarray, batch: Mapping) -> np.ndarray:
    """One pixel trace ``[N, 2]`` or per embodiment ``[E, N, 2]`` for every sample: ``[B, E, N, 2]``."""
    b, e = len(batch["seg"]), num_embodiments(batch)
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
    return _broadcast(conventions.xy_to_px(vertical_line_normalised(n_points), w, h), batch)


def train_mean_traces(train_split: Sequence[Mapping], *, n_embodiments: int = len(EMBODIMENTS),
                      name: str = "train split") -> np.ndarray:
    """Mean labeler trace ``[E, N, 2]`` (normalised) per embodiment over a split's samples (meant: the
    TRAINING split), over the labels that exist: ``ref_traces[e]`` finite and ``label_status[e]`` not 1
    (no path) or 5 (no free space). An embodiment without any gets the mean over every embodiment's labels;
    raises if there is no label at all. Reads the label arrays in bulk for a ``data_pipeline.dataset``
    split (``SplitView``), sample by sample otherwise."""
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
        e = num_embodiments(batch)
        if e > len(mean):
            raise ValueError(f"constant trace: {len(mean)} embodiments' mean traces for a batch of {e}")
        return _broadcast(conventions.xy_to_px(mean[:e], w, h), batch)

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
    return conventions.xy_to_px(ref, w, h)


BUILTIN_METHODS: dict[str, BatchMethod] = {STRAIGHT: straight_line, PLANNER: planner_reference}


def reference_methods(train_split: Sequence[Mapping] | None = None) -> dict[str, BatchMethod]:
    """The reference rows that need no model: vertical centre line, constant trace (mean of
    ``train_split``'s labels; left out without it), straight line to the goal pixel. The planner
    reference (the labels) is added by ``benchmark.evaluate`` as the last row."""
    out: dict[str, BatchMethod] = {VERTICAL: vertical_line}
    if train_split is not None:
        out[CONSTANT] = constant_trace(train_mean_traces(train_split))
    out[STRAIGHT] = straight_line
    return out
