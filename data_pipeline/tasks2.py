"""Tasks of v2 scenes (`data_pipeline.layouts`): the planned target checked on the render, the goal rule,
description tiers, candidate goals.

* **Goal rule** (one rule, every target): the ground point `GOAL_OFFSET` metres in front of the target's
  footprint, on the line from its centre towards the camera (x = y = 0), projected into the image. The
  target is used only where that pixel shows ground (no object, not water) at the point's own depth.
* **Coverage**: a target must cover at least `MIN_COVER64` pixels of the 64 x 64 input (its instance pixels
  at the render resolution x (64 / R)^2).
* **Ambiguity**: a target whose noun is also carried by an object showing fewer than `AMBIGUOUS_PX` x the
  visibility threshold (partly in view, mostly hidden) is not used: no same-noun object just under the
  visibility threshold.
* **Tiers** (`target.tier`, scenes.TIERS): the scene's planned tier when the render supports it, else the
  first of the others that does.
* `candidate_goals`: the goal rule's pixel of every candidate (in the order of `candidates`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from data_pipeline import scenes as S
from data_pipeline import tasks as TK

GOAL_OFFSET = 0.3  # metres in front of the footprint edge
MIN_COVER64 = 80.0
AMBIGUOUS_PX = 2.0
TRAIN = 64

_TEMPLATES = ("Navigate to {ref}.", "Go to {ref}.", "Walk to {ref}.", "Head to {ref}.", "Move to {ref}.",
              "Take me to {ref}.", "Get to {ref}.", "Find {ref} and stop there.", "Stop in front of {ref}.",
              "Make your way to {ref}.")


def goal_point(obj: dict) -> np.ndarray:
    """World point of the goal rule: GOAL_OFFSET in front of the footprint, towards the camera."""
    xy = np.asarray(obj["xy"], float)
    n = np.linalg.norm(xy)
    u = -xy / n if n > 1e-6 else np.array([0.0, -1.0])
    p = xy + u * (obj["radius"] + GOAL_OFFSET)
    return np.array([p[0], p[1], obj.get("base_z", 0.0)])


def goal_pixel(scene: S.Scene, obj: dict, R: int) -> tuple[np.ndarray, float]:
    uv, z = TK.project(scene, R, goal_point(obj)[None])
    return uv[0].astype(np.float32), float(z[0])


def goal_visible(scene, obj, seg, inst, depth) -> np.ndarray | None:
    """The goal rule's pixel when the image shows it (ground, unoccluded), else None."""
    R = seg.shape[0]
    uv, z = goal_pixel(scene, obj, R)
    u, v = float(uv[0]), float(uv[1])
    if not (z > 0.05 and 0.5 <= u <= R - 0.5 and 0.5 <= v <= R - 0.5):
        return None
    r, c = int(v), int(u)
    if inst[r, c] != obj.get("support", 0) or seg[r, c] == S.L["Water"] or depth[r, c] <= 0:
        return None
    if abs(depth[r, c] - z) > 0.05 * z + 0.05:
        return None
    return uv


def _next_to(o, a) -> bool:
    return float(np.linalg.norm(np.subtract(o["xy"], a["xy"]))) - o["radius"] - a["radius"] < 1.2


def describe(tier: str, t: dict, cands: list[dict], cx: dict, R: int, rng) -> str | None:
    """The referring expression of tier `tier` for target t among the visible candidates, or None."""
    same = [c for c in cands if c["noun"] == t["noun"] and c["inst"] != t["inst"]]
    noun, col = t["noun"], t.get("colour")
    if tier == "noun":
        return None if same else f"the {noun}"
    if tier == "colour":
        return f"the {col} {noun}" if col and all(c.get("colour") != col for c in same) else None
    if not same:
        return None
    if tier == "side":
        others, gap = [cx[c["inst"]] for c in same], 0.1 * R
        if cx[t["inst"]] < min(others) - gap:
            return f"the {noun} on the left"
        if cx[t["inst"]] > max(others) + gap:
            return f"the {noun} on the right"
        return None
    if tier == "distance":
        dt, do = math.hypot(*t["xy"]), [math.hypot(*c["xy"]) for c in same]
        if dt * 1.3 < min(do):
            return f"the nearest {noun}"
        if dt > 1.3 * max(do):
            return f"the farthest {noun}"
        return None
    nouns = [c["noun"] for c in cands]
    for a in cands:
        if a["noun"] != noun and nouns.count(a["noun"]) == 1 and _next_to(t, a) and not any(_next_to(c, a) for c in same):
            return f"the {noun} next to the {a['noun']}"
    return None


def _tiers_for(planned: str | None) -> list[str]:
    return ([planned] if planned in S.TIERS else []) + [x for x in S.TIERS if x != planned]


def make_task(scene: S.Scene, seg: np.ndarray, inst: np.ndarray, depth: np.ndarray,
              rng: np.random.Generator) -> dict[str, Any] | None:
    """The task of a rendered v2 scene (same keys as tasks.make_task plus target.tier and candidate_goals),
    or None when no candidate meets the goal rule, the coverage and the ambiguity rule."""
    R = seg.shape[0]
    if seg.shape != (R, R) or inst.shape != (R, R) or depth.shape != (R, R):
        raise ValueError(f"make_task: seg, instance, depth must be [R,R], got {seg.shape}, {inst.shape}, {depth.shape}")
    counts = np.bincount(inst.ravel(), minlength=len(scene.objects) + 1)
    min_px = max(4, int(0.0008 * R * R))
    cands = [o for o in scene.objects if o["target"] and counts[o["inst"]] >= min_px]
    cols = np.broadcast_to(np.arange(R), (R, R))
    cx = {o["inst"]: float(cols[inst == o["inst"]].mean()) for o in cands}
    plan = scene.flags.get("plan") or {}
    order = [cands[k] for k in rng.permutation(len(cands))]
    order.sort(key=lambda o: o["inst"] != plan.get("target"))
    scale = (TRAIN / R) ** 2
    for t in order:
        if counts[t["inst"]] * scale < MIN_COVER64:
            continue
        if any(o["noun"] == t["noun"] and 0 < counts[o["inst"]] < AMBIGUOUS_PX * min_px for o in scene.objects
               if o["inst"] != t["inst"]):
            continue
        goal = goal_visible(scene, t, seg, inst, depth)
        if goal is None:
            continue
        planned = plan.get("tier") if t["inst"] == plan.get("target") else None
        for tier in _tiers_for(planned):
            ref = describe(tier, t, cands, cx, R, rng)
            if ref is not None:
                break
        else:
            continue
        instr = str(rng.choice(_TEMPLATES)).format(ref=ref)
        instr = instr[0].upper() + instr[1:]
        cats = TK.categories(scene, seg, inst, t, goal)
        tgt = {k: t.get(k) for k in ("inst", "kind", "noun", "colour", "label", "label_name", "xy", "base_z")}
        tgt.update(description=ref, tier=tier, planned_tier=plan.get("tier") if planned else None)
        return {"start_px": TK.start_pixel(R), "goal_px": goal, "instruction": instr, "categories": cats,
                "target": tgt, "candidates": [int(c["inst"]) for c in cands],
                "candidate_goals": [goal if c["inst"] == t["inst"] else goal_pixel(scene, c, R)[0] for c in cands]}
    return None
