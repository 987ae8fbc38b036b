"""Object selection: did a trace go to the described object or to another candidate?

A prediction *selects the target* when its end is strictly nearer the target's goal point than any other
candidate's goal point (Euclidean, render-resolution pixels, ``[x, y] = [col, row]``); a tie counts as a
wrong selection. The goal points come from the sample:

* ``candidate_goals`` (v2 data, docs/dataset.md): one ``[x, y]`` goal pixel per entry of ``candidates``,
  by the same rule as the target's ``goal_px``;
* otherwise (v1 data) the **visible instance-mask bottom centre** of each candidate: the centre of the
  lowest image row the candidate's ``instance`` pixels occupy (row + 0.5), at the mean column centre of
  that row's pixels. The target's point is found the same way (not its ``goal_px``), so every candidate is
  treated alike. A candidate with no visible pixel is left out.

A task with fewer than two candidate points has nothing to choose between: it is not counted
(``goal_points`` still returns it; ``correct`` gives NaN), and the benchmark reports how many tasks were
counted. The tier of a task's description is ``target.tier`` (v2), ``"untagged"`` without it (v1).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

#: description tiers of the v2 generator in table order, and the tier of a task without one
TIERS: tuple[str, ...] = ("noun", "colour", "side", "distance", "relation")
UNTAGGED = "untagged"
#: where the goal points of a sample came from
FROM_FIELD = "candidate_goals"
FROM_MASK = "instance-mask bottom centre"


def tier_of(sample: Mapping) -> str:
    """The description tier of a sample's task: ``target.tier``, or ``"untagged"`` (v1 data)."""
    target = sample.get("target")
    tier = target.get("tier") if isinstance(target, Mapping) else None
    return str(tier) if tier else UNTAGGED


def tier_order(tiers) -> list[str]:
    """The tiers present, in ``TIERS`` order, unknown ones after them, ``"untagged"`` last."""
    seen = list(dict.fromkeys(tiers))
    known = [t for t in TIERS if t in seen]
    rest = [t for t in seen if t not in TIERS and t != UNTAGGED]
    return known + rest + ([UNTAGGED] if UNTAGGED in seen else [])


def mask_bottom_centre(instance: np.ndarray, inst_id: int) -> np.ndarray | None:
    """``[x, y]`` of the bottom centre of instance ``inst_id``'s visible pixels (module docstring), or
    None when it has none."""
    rows, cols = np.nonzero(np.asarray(instance) == int(inst_id))
    if rows.size == 0:
        return None
    low = rows.max()
    return np.array([cols[rows == low].mean() + 0.5, low + 0.5], np.float64)


def goal_points(sample: Mapping) -> tuple[np.ndarray, int, str] | None:
    """``(points [K, 2], index of the target among them, source)`` of a sample, or None when it cannot be
    told (no candidates, no target among them, no ``instance`` map on v1 data).

    source is ``FROM_FIELD`` or ``FROM_MASK``. Raises ValueError for a ``candidate_goals`` field that does
    not match ``candidates``."""
    cands = sample.get("candidates")
    target = sample.get("target")
    if not cands or not isinstance(target, Mapping) or target.get("inst") is None:
        return None
    cands = [int(c) for c in cands]
    tid = int(target["inst"])
    if tid not in cands:
        return None
    goals = sample.get("candidate_goals")
    if goals is not None:
        pts = np.asarray(goals, dtype=np.float64)
        if pts.shape != (len(cands), 2) or not np.isfinite(pts).all():
            raise ValueError(f"sample {sample.get('index', '?')}: candidate_goals has shape {pts.shape}; "
                             f"expected finite [x, y] pixels, one per candidate ([{len(cands)}, 2])")
        return pts, cands.index(tid), FROM_FIELD
    inst = sample.get("instance")
    if inst is None:
        return None
    pts, k = [], -1
    for c in cands:
        p = mask_bottom_centre(inst, c)
        if p is None:
            continue
        if c == tid:
            k = len(pts)
        pts.append(p)
    if k < 0:
        return None
    return np.stack(pts), k, FROM_MASK


def correct(ends_px: np.ndarray, points: np.ndarray, k: int) -> np.ndarray:
    """Float ``[...]`` for trace ends ``[..., 2]``: 1.0 where the end is strictly nearer ``points[k]``
    than every other point, 0.0 where not, NaN where the end is not finite or there are fewer than two
    points (nothing to choose between)."""
    ends = np.asarray(ends_px, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    out = np.full(ends.shape[:-1], np.nan)
    if len(pts) < 2:
        return out
    d = np.linalg.norm(ends[..., None, :] - pts, axis=-1)  # [..., K]
    others = np.delete(d, k, axis=-1).min(axis=-1)
    ok = np.isfinite(ends).all(axis=-1)
    out[ok] = (d[..., k] < others)[ok].astype(np.float64)
    return out


def trace_accuracy(samples, traces_px) -> dict:
    """Object selection of one trace per sample (e.g. the language-only proposer's, embodiment-agnostic):
    ``samples`` a sequence of samples (a split view), ``traces_px`` ``[M, N, 2]`` render-resolution pixels of
    its first M samples. Returns ``{"accuracy": mean of ``correct`` over the counted tasks (NaN if none),
    "counted": tasks with >= 2 candidate points, "tasks": M, "by_tier": {tier: accuracy}}`` (the hook of
    ``ctjax.results.learning_curve``)."""
    traces = np.asarray(traces_px, dtype=np.float64)
    if traces.ndim != 3 or traces.shape[-1] != 2 or len(traces) > len(samples):
        raise ValueError(f"traces_px: expected [M, N, 2] pixels for at most {len(samples)} samples, "
                         f"got shape {traces.shape}")
    hits, tiers = [], []
    for i in range(len(traces)):
        s = samples[i]
        gp = goal_points(s)
        hits.append(np.nan if gp is None else float(correct(traces[i, -1], gp[0], gp[1])))
        tiers.append(tier_of(s))
    hits = np.asarray(hits, dtype=np.float64)
    counted = np.isfinite(hits)

    def mean(mask):
        return float(hits[mask & counted].mean()) if (mask & counted).any() else float("nan")

    tiers = np.asarray(tiers, dtype=object)
    return {"accuracy": mean(np.ones(len(hits), bool)), "counted": int(counted.sum()), "tasks": int(len(hits)),
            "by_tier": {t: mean(tiers == t) for t in tier_order(set(tiers.tolist()))}}
