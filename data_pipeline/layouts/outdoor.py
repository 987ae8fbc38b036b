"""v2 park and plaza: an obstacle band across the direct way (hedge, water, low wall, construction
barriers, fence) with one or two gaps; the gap nearer the direct line often split by embodiment (a step
against a ramp, a snowed-over path, people standing in it), sometimes a crowd on the way beyond; the
target beyond the band where the image shows its ground (`Builder.hidden_to`)."""

from __future__ import annotations

import math

from data_pipeline import scenes as S
from data_pipeline.layouts import targets as TG
from data_pipeline.layouts.builder import Builder

#: Feature of the gap nearer the direct line (the other gap is plain, or a ramp where this one has a
#: step): who takes which gap. step: feet vs wheels; people: a person vs robots; snow: feet vs wheels.
FEATURES_OUT = {"step": 0.25, "people": 0.3, "step_people": 0.25, "snow": 0.15, "plain": 0.05}
FEATURES_IN = {"step": 0.3, "people": 0.35, "step_people": 0.3, "plain": 0.05}
P_TWO_GAPS = 0.95


def band_scene(b: Builder, kinds: tuple[str, ...], floor: str, path: str, features: dict[str, float],
               indoor: bool = False) -> dict:
    """Band, gaps, target beyond it (in that order of slot use: the target's objects first)."""
    rng = b.rng
    kind = kinds[int(rng.integers(len(kinds)))]
    y0 = b.y_near + rng.uniform(0.5, 1.6)
    depth = rng.uniform(1.0, 2.0) if kind == "water" else rng.uniform(0.5, 1.1)
    hb = 0.0 if kind == "water" else min(rng.uniform(0.15, 0.3) * b.h, 0.55)
    y_min = b.hidden_to(y0 + depth, hb) + 0.9
    gaps = b.gaps_for(y0, 2 if rng.random() < P_TWO_GAPS else 1, features)
    # the target on the side of the first gap, so the gap with the split feature is the shorter way
    plan = TG.place_target(b, y_min, y_min + 2.0, indoor=indoor, side=1 if gaps[0]["x"] > 0 else -1)
    rec = b.crossing(kind, y0, depth, hb, gaps, floor, path)
    b.flags["target_zone"] = (float(y_min), float(y_min + 2.0))
    return {"crossing": rec, "plan": plan, "y_min": y_min}


def dress(b: Builder, y_min: float, kinds, n: int, moving_p: float = 0.3):
    """n dressing objects beyond the band at the sides, and sometimes a walking person or a dog."""
    for _ in range(n):
        fn = kinds[int(b.rng.integers(len(kinds)))]
        s = 1 if b.rng.random() < 0.5 else -1
        y = b.rng.uniform(y_min, y_min + 3.0)
        hw = b.half_width(y)
        b.try_place(fn, (s * 0.55 * hw, s * 0.9 * hw), (y, y + 0.5), r=0.6)
    if b.rng.random() < moving_p:  # someone walking by at a side, beyond the target
        y = b.rng.uniform(y_min + 2.0, y_min + 4.0)
        hw = b.half_width(y)
        s = 1 if b.rng.random() < 0.5 else -1
        b.try_place(lambda x, y_: b.person(x, y_, moving=True), (s * 0.6 * hw, s * 0.9 * hw), (y, y + 0.3), r=0.5)


def _light(b):
    return lambda x, y: b.pole(x, y, light=True)


def park(b: Builder):
    rng = b.rng
    winter = rng.random() < 0.25
    b.fill("Snow" if winter else "Terrain")
    b.flags["winter"] = bool(winter)
    path = "Sidewalk" if rng.random() < 0.6 else "Pedestrian Area"
    # paved ground in front of the camera and beyond the band (a promenade), grass or snow at the sides
    xr = b.half_width(30.0) + 3
    b.rect(-xr, xr, -1.0, 40.0, path)
    if rng.random() < 0.5:
        side = 1 if rng.random() < 0.5 else -1
        b.rect(side * b.half_width(6.0) * 0.75, side * xr, -1.0, 40.0, "Snow" if winter else "Terrain")
    out = band_scene(b, ("hedge", "water", "fence", "hedge", "water"), path, path, FEATURES_OUT)
    if rng.random() < 0.5:  # a cycle path beyond the band: bicycles free on it, others pay (Bike Lane 500)
        y = out["y_min"] + 2.5
        b.rect(-xr, xr, y, y + 1.4, "Bike Lane")
    dress(b, out["y_min"], (b.tree, _light(b), lambda x, y: b.bench(x, y, math.pi / 2), b.bush, b.hydrant),
          int(rng.integers(1, 4)))
    if rng.random() < 0.25:
        def dog(x, y):
            a = rng.uniform(0, math.pi)  # yaw a after 90 degrees about x: a lying capsule
            c, s_ = math.cos(a / 2), math.sin(a / 2)
            r2 = math.sqrt(0.5)
            q = (c * r2, c * r2, s_ * r2, s_ * r2)
            return b.add("dog", "dog", "Ground Animal", [(S.CAPSULE, (x, y, 0.32), (0.16, 0.28), q)],
                         colour=b.colour(["black", "white", "grey"]), xy=(x, y), radius=0.45, target=True,
                         moving=True)
        hw = b.half_width(out["y_min"])
        b.try_place(dog, (-0.7 * hw, 0.7 * hw), (out["y_min"], out["y_min"] + 2), r=0.5)


def plaza(b: Builder):
    rng = b.rng
    b.fill("Pedestrian Area")
    out = band_scene(b, ("barrier", "wall", "water", "barrier", "fence"), "Pedestrian Area", "Pedestrian Area",
                     FEATURES_OUT)
    y_min = out["y_min"]
    if rng.random() < 0.3:  # a crowd on the way beyond the band: a person walks through, robots go round
        plan = out["plan"]
        tx = 0.0
        if plan is not None:
            tx = next(o["xy"][0] for o in b.objects if o["inst"] == plan["target"])
        y = out["crossing"]["y1"] + 0.5 * (y_min - out["crossing"]["y1"]) + 0.4
        b.crowd(tx * 0.5, y, rng.uniform(1.4, 2.2), 3)
    if rng.random() < 0.35:  # a sand pit (playground) at a side: walkers may cross it, wheels pay
        s = 1 if rng.random() < 0.5 else -1
        b.rect(s * b.half_width(y_min) * 0.5, s * 30, y_min, y_min + 4, "Sand")
    dress(b, y_min, (_light(b), lambda x, y: b.bench(x, y, 0.0), b.tree, b.hydrant), int(rng.integers(1, 4)),
          moving_p=0.4)
