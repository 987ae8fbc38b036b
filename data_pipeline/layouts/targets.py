"""The planned task of a v2 scene: its target, and per description tier the objects that make the tier's
words necessary (a same-noun distractor of another colour, on the other side, nearer or farther) or
possible (a relation anchor next to the target).

The plan is written to `flags["plan"]` = {"target": inst, "tier": tier, "distractors": [inst...],
"anchor": inst or 0}; `data_pipeline.tasks2.make_task` checks it on the render (visibility, coverage)
and describes the target in that tier when the render allows, else in another.
"""

from __future__ import annotations

import numpy as np

from data_pipeline import scenes as S
from data_pipeline.layouts.builder import PALETTE, Builder

#: Target kinds: (noun, builder method, width m, height m). No people: a robot keeps clear of them, so a
#: goal in front of a person would lie inside its clearance (docs/costmaps.md). Large enough to cover >= 64 px of the
#: 64 x 64 input at the distances the layouts place them (checked per scene by `Builder.coverage64`).
OUTDOOR = (("trash can", "big_bin", 0.72, 1.1), ("mailbox", "post_box", 0.72, 1.4),
           ("phone booth", "phone_booth", 1.05, 2.25), ("bench", "bench_", 1.7, 0.5))
INDOOR = (("cabinet", "cabinet", 0.95, 1.7), ("sofa", "sofa", 1.7, 0.5), ("plant", "plant", 0.9, 1.4),
          ("trash can", "big_bin", 0.72, 1.1))
ANCHORS_OUT = ("street_light", "tree")
ANCHORS_IN = ("pillar", "plant_anchor")
MIN_COVER = 110.0  # analytic pixels at 64 x 64 the plan asks of a target (the task keeps those >= 72 rendered)


def _make(b: Builder, method: str, x: float, y: float, colour: str | None, planned=True):
    if method == "bench_":
        return b.bench(x, y, 0.0, colour=colour, planned=planned)
    if method == "person_":
        return b.person(x, y, colour=colour, moving=False, planned=planned)
    return getattr(b, method)(x, y, colour=colour, planned=planned)


ANCHOR_NOUNS = {"street_light": "street light", "tree": "tree", "pillar": "pillar", "plant_anchor": "potted tree"}


def _anchor(b: Builder, kind: str, x: float, y: float):
    """The relation anchor; its noun is reserved, so no dressing repeats it (it stays unique)."""
    b.reserved.add(ANCHOR_NOUNS[kind])
    if kind == "street_light":
        return b.pole(x, y, light=True, colour=b.colour(["grey", "black"]), planned=True)
    if kind == "tree":
        return b.tree(x, y, planned=True)
    if kind == "pillar":
        return b.add("pillar", "pillar", "Pole", [(S.CYLINDER, (x, y, 1.4), (0.2, 1.4), 0.0)],
                     rgb=np.array([0.8, 0.78, 0.74]), xy=(x, y), radius=0.2, target=True, planned=True)
    return b.add("plant", "potted tree", "Vegetation", [(S.CYLINDER, (x, y, 0.3), (0.25, 0.3), 0.0),
                                                        (S.SPHERE, (x, y, 1.2), (0.5,), 0.0)],
                 rgb=S.STUFF_RGB["Vegetation"], xy=(x, y), radius=0.5, target=True, planned=True)


def choose_tier(b: Builder) -> str:
    p = np.asarray(b.cfg.tier_shares, float)
    return S.TIERS[int(b.rng.choice(len(S.TIERS), p=p / p.sum()))]


def _kind_for(b: Builder, lib, x: float, y: float):
    order = [lib[i] for i in b.rng.permutation(len(lib))]
    for k in order:
        if b.coverage64(k[2], k[3], x, y) >= MIN_COVER:
            return k
    return max(lib, key=lambda k: k[2] * k[3])


def place_target(b: Builder, y_min: float, y_max: float, x_frac: float = 0.35, indoor: bool = False,
                 x_lim: tuple[float, float] | None = None, side: int = 0) -> dict | None:
    """Plan and place the target in y_min..y_max (|x| <= x_frac of the half width), with the objects
    its tier needs (`side` = +1 / -1: the target on that side of the view); returns the plan (also flags["plan"]) or None when the target did not fit."""
    rng = b.rng
    lib = INDOOR if indoor else OUTDOOR
    tier = choose_tier(b)
    y_t = rng.uniform(y_min, max(y_min + 0.1, min(y_max, y_min + 1.2)))
    hw = b.half_width(y_t)
    x_t = rng.uniform(-x_frac, x_frac) * hw if side == 0 else side * rng.uniform(0.0, x_frac) * hw
    if tier == "side":  # target well to one side, its twin on the other
        x_t = (side or (1 if rng.random() < 0.5 else -1)) * rng.uniform(0.3, 0.5) * hw
    if x_lim is not None:
        x_t = float(np.clip(x_t, *x_lim))
    noun, method, w, hgt = _kind_for(b, lib, x_t, y_t)
    y_t = max(y_t, y_min + w / 2 + 0.3)  # y_min bounds the goal point (GOAL_OFFSET in front), not the centre
    b.reserved.add(noun)
    col = b.colour()
    tgt = _make(b, method, x_t, y_t, col)
    if tgt is None:
        return None
    plan = {"target": tgt["inst"], "tier": tier, "distractors": [], "anchor": 0}
    twins = []
    if tier == "colour":
        other = b.colour([c for c in PALETTE if c != col])
        twins.append((other, *_twin_spot(b, x_t, y_t, y_min, y_max, "any")))
    elif tier == "side":
        twins.append((col, *_twin_spot(b, x_t, y_t, y_min, y_max, "side")))
    elif tier == "distance":
        twins.append((col, *_twin_spot(b, x_t, y_t, y_min, y_max, "farther")))
    elif tier == "relation":
        s = 1 if x_t >= 0 else -1  # the anchor on the target's outer side, its twin on the other side
        kinds = ANCHORS_IN if indoor else ANCHORS_OUT
        a = _anchor(b, kinds[int(rng.integers(len(kinds)))], x_t + s * (w / 2 + rng.uniform(0.5, 0.8)), y_t + 0.2)
        if a is not None:
            plan["anchor"] = a["inst"]
        twins.append((col, *_twin_spot(b, x_t, y_t, y_min, y_max, "away")))
    for c, x, y in twins:
        d = _make(b, method, x, y, c)
        if d is not None:
            plan["distractors"].append(d["inst"])
    b.flags["plan"] = plan
    return plan


def _twin_spot(b: Builder, x_t, y_t, y_min, y_max, how):
    rng = b.rng
    if how == "farther":  # behind and beside the target (not hidden by it), towards the view's centre
        y = y_t * rng.uniform(1.4, 1.6)
        s = -1 if x_t > 0 else 1
        return float(x_t + s * rng.uniform(1.0, 1.6)), float(y)
    y = rng.uniform(y_min, max(y_min + 0.1, min(y_max, y_t + 1.0)))
    hw = b.half_width(y)
    s = -1 if x_t > 0 else 1
    if how == "side":
        return float(s * rng.uniform(0.35, 0.55) * hw), float(y)
    if how == "away":
        return float(s * rng.uniform(0.4, 0.6) * hw), float(y)
    return float(s * rng.uniform(0.25, 0.6) * hw), float(y)  # "any": elsewhere
