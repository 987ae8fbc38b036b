"""The v2 scene builder: the v1 slot filler (`layouts_v1.builder.Builder`) plus what every v2 layout shares.

* the camera's view on the ground (`half_width`, `hidden_to`), so obstacles, gaps and targets are placed
  in what the image shows;
* a colour palette whose pairwise albedo distance is at least `MIN_PALETTE_DISTANCE` (see `palette_distance`);
* `crossing`: an obstacle band across the direct way with one or two passable gaps, each gap optionally
  split by embodiment (a step = Curb, which wheels cannot climb, against a ramp = Curb Cut; people standing
  in it, whom a robot keeps clear of and a person walks past);
* `crowd`: people standing across the way with gaps a person walks through and a robot does not;
* `place_target`: the task's target beyond the obstacle with, per description tier, its same-noun
  distractor or relation anchor (the scene plans the task; `data_pipeline.tasks2` checks it on the render).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from data_pipeline import scenes as S
from data_pipeline.layouts_v1 import builder as B1

#: Colour words of the v2 generator and their albedo. Every pair is >= MIN_PALETTE_DISTANCE apart in
#: albedo after the builder's per-channel jitter (x 0.9-1.1); light multiplies both colours of a scene alike.
PALETTE: dict[str, tuple[float, float, float]] = {
    "red": (0.80, 0.08, 0.06), "blue": (0.08, 0.22, 0.85), "green": (0.08, 0.62, 0.12),
    "yellow": (0.95, 0.88, 0.06), "black": (0.05, 0.05, 0.05), "white": (0.95, 0.95, 0.95),
    "grey": (0.48, 0.48, 0.48),
}
MIN_PALETTE_DISTANCE = 0.45
JITTER = (0.9, 1.1)  # per-channel albedo jitter of layouts_v1.builder.Builder.add


def palette_distance(a, b, jitter=JITTER) -> float:
    """Smallest Euclidean distance between albedos a * j1 and b * j2 over per-channel jitters j in
    [jitter] (clipped to [0, 1]): the distance between the two boxes of possible albedos."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    la, ha = np.clip(a * jitter[0], 0, 1), np.clip(a * jitter[1], 0, 1)
    lb, hb = np.clip(b * jitter[0], 0, 1), np.clip(b * jitter[1], 0, 1)
    gap = np.maximum(0.0, np.maximum(la - hb, lb - ha))
    return float(np.linalg.norm(gap))


def min_palette_distance() -> float:
    return min(palette_distance(PALETTE[a], PALETTE[b]) for a, b in itertools.combinations(PALETTE, 2))


GAP_FEATURES = ("plain", "step", "snow", "people", "step_people", "ramp")


class Builder(B1.Builder):
    """The v1 Builder with the camera known (height, pitch, fovy) and the v2 palette."""

    def __init__(self, cfg: S.SceneConfig, rng: np.random.Generator, height: float, pitch: float, fovy: float):
        super().__init__(cfg, rng)
        self.h, self.pitch, self.fovy = height, pitch, fovy
        self.view_tan = math.tan(fovy / 2)
        self.y_near = S.near_ground_y(height, pitch, fovy)
        self.flags: dict = {}
        self.reserved: set[str] = set()  # nouns the dressing must not use (the target's)
        self.class_rgb = np.full((S.NUM_LABELS, 3), 0.5)

    # view ---------------------------------------------------------------------------------------------
    def half_width(self, y: float) -> float:
        """Half the width (metres) of the ground the image shows at distance y ahead (square image)."""
        return (y * math.cos(self.pitch) + self.h * math.sin(self.pitch)) * self.view_tan

    def hidden_to(self, y: float, hb: float) -> float:
        """Ground beyond an obstacle of height hb whose far side is at y is hidden up to this distance."""
        return y * self.h / max(self.h - hb, 1e-3)

    def depth(self, x: float, y: float) -> float:
        return y * math.cos(self.pitch) + self.h * math.sin(self.pitch)

    def coverage64(self, w: float, hgt: float, x: float, y: float) -> float:
        """Approximate pixels a w x hgt (metres) upright object at (x, y) covers in the 64 x 64 input."""
        f = 32.0 / self.view_tan
        z = self.depth(x, y)
        return (f * w / z) * (f * hgt / z)

    # palette -------------------------------------------------------------------------------------------
    def colour(self, options=None) -> str:
        opts = [c for c in (options or ()) if c in PALETTE] or list(PALETTE)
        return str(self.rng.choice(opts))

    def add(self, kind, noun, label, parts, *, colour=None, rgb=None, **kw):
        if colour is not None and rgb is None:
            if colour not in PALETTE:
                colour = self.colour()
            rgb = PALETTE[colour]
        if noun in self.reserved and not kw.pop("planned", False):
            return None  # no dressing of the target's noun: its same-noun objects are the planned ones
        kw.pop("planned", None)
        return super().add(kind, noun, label, parts, colour=colour, rgb=rgb, **kw)

    # objects beyond the v1 library ---------------------------------------------------------------------
    def phone_booth(self, x, y, **kw):
        c = kw.pop("colour", None) or self.colour()
        hx, hz = self.rng.uniform(0.45, 0.6), self.rng.uniform(1.05, 1.2)
        return self.add("phone_booth", "phone booth", "Phone Booth", [(S.BOX, (x, y, hz), (hx, hx, hz), 0.0)],
                        colour=c, xy=(x, y), radius=hx * 1.2, target=True, **kw)

    def big_bin(self, x, y, **kw):
        c = kw.pop("colour", None) or self.colour()
        r, h = self.rng.uniform(0.32, 0.4), self.rng.uniform(0.5, 0.6)
        return self.add("trash_can", "trash can", "Trash Can", [(S.CYLINDER, (x, y, h), (r, h), 0.0)],
                        colour=c, xy=(x, y), radius=r, target=True, **kw)

    def post_box(self, x, y, **kw):
        c = kw.pop("colour", None) or self.colour()
        hx, hz = self.rng.uniform(0.32, 0.4), self.rng.uniform(0.65, 0.75)
        return self.add("mailbox", "mailbox", "Mailbox", [(S.BOX, (x, y, hz), (hx, 0.3, hz), 0.0)],
                        colour=c, xy=(x, y), radius=hx * 1.2, target=True, **kw)

    def cabinet(self, x, y, **kw):
        c = kw.pop("colour", None) or self.colour()
        hx, hz = self.rng.uniform(0.4, 0.55), self.rng.uniform(0.75, 0.95)
        return self.add("cabinet", "cabinet", "Barrier", [(S.BOX, (x, y, hz), (hx, 0.3, hz), 0.0)],
                        colour=c, xy=(x, y), radius=hx * 1.2, target=True, **kw)

    def sofa(self, x, y, **kw):
        c = kw.pop("colour", None) or self.colour()
        return self.bench(x, y, 0.0, noun="sofa", colour=c, **kw)

    def plant(self, x, y, **kw):
        r = self.rng.uniform(0.4, 0.5)
        return self.add("plant", "plant", "Vegetation", [(S.CYLINDER, (x, y, 0.25), (0.25, 0.25), 0.0),
                                                         (S.SPHERE, (x, y, 0.5 + r), (r,), 0.0)],
                        rgb=S.STUFF_RGB["Vegetation"], xy=(x, y), radius=r, target=True, **kw)

    def rect(self, x0, x1, y0, y1, label: str):
        m = (self.cx >= min(x0, x1)) & (self.cx < max(x0, x1)) & (self.cy >= min(y0, y1)) & (self.cy < max(y0, y1))
        self.ground[m] = S.label_id(label)

    # obstacles and splits ------------------------------------------------------------------------------
    def band_boxes(self, label, kind, x0, x1, yc, thick, hb, gaps, rgb=None):
        """Boxes of class `label` along y = yc from x0 to x1, interrupted at `gaps` [(xa, xb), ...]."""
        xs, x = [], x0
        for a, b in sorted(gaps):
            if a > x:
                xs.append((x, a))
            x = max(x, b)
        if x < x1:
            xs.append((x, x1))
        for a, b in xs:
            if b - a > 0.05:
                self.box_stuff(kind, label, (a + b) / 2, yc, hb / 2, (b - a) / 2, thick / 2, hb / 2, rgb=rgb)

    def crossing(self, kind: str, y0: float, depth: float, hb: float, gaps: list[dict], floor: str,
                 path: str = "Sidewalk") -> dict:
        """An obstacle band across the view from y0 to y0 + depth with passable `gaps`.

        kind: "hedge" (Vegetation boxes on grass), "water" (a channel, bridged at the gaps), "wall" (a low
        wall), "barrier" (construction barriers on a dug-up strip), "fence" (a low fence on grass),
        "furniture" (indoor: a row of low counters). Each gap: {"x": centre, "w": width, "feature": one of
        GAP_FEATURES}. Returns the crossing's record (also in flags["crossing"])."""
        y1 = y0 + depth
        xr = self.half_width(y1 + 3.0) + 2.0
        ground = {"hedge": "Terrain", "water": "Water", "wall": floor, "barrier": "Terrain", "fence": "Terrain",
                  "furniture": floor}[kind]
        self.rect(-xr, xr, y0, y1, ground)
        spans = [(g["x"] - g["w"] / 2, g["x"] + g["w"] / 2) for g in gaps]
        for a, b in spans:
            self.rect(a, b, y0 - 0.3, y1 + 0.3, "Bridge" if kind == "water" else path)
        yc = (y0 + y1) / 2
        if kind == "hedge":
            self.band_boxes("Vegetation", "hedge", -xr, xr, yc, depth * 0.8, hb, spans)
        elif kind == "wall":
            self.band_boxes("Wall", "wall", -xr, xr, yc, min(depth, 0.35), hb, spans)
        elif kind == "barrier":
            rgb = PALETTE["white"] if self.rng.random() < 0.5 else np.array([0.95, 0.45, 0.05])
            self.band_boxes("Barrier", "barrier", -xr, xr, y0 + 0.2, 0.3, hb, spans, rgb=rgb)
        elif kind == "fence":
            self.band_boxes("Fence", "fence", -xr, xr, yc, 0.06, hb, spans, rgb=np.array([0.35, 0.3, 0.25]))
        elif kind == "furniture":
            self.band_boxes("Barrier", "counter", -xr, xr, yc, depth * 0.8, hb, spans,
                            rgb=PALETTE[self.colour(["white", "grey", "black"])])
        for g, (a, b) in zip(gaps, spans):
            self.gap_feature(g, a, b, y0, y1)
        rec = {"kind": kind, "y0": float(y0), "y1": float(y1), "hb": float(hb),
               "gaps": [{"x": float(g["x"]), "w": float(g["w"]), "feature": g["feature"]} for g in gaps]}
        self.flags["crossing"] = rec
        return rec

    def gap_feature(self, g: dict, a: float, b: float, y0: float, y1: float):
        """A step (Curb box across the gap: wheels cannot climb it; the other gap then has a ramp, Curb
        Cut) and/or people standing in the gap (robots keep clear of them, a person walks past)."""
        f = g["feature"]
        if f in ("step", "step_people"):
            hs = self.rng.uniform(0.12, 0.18)
            self.box_stuff("stairs", "Curb", (a + b) / 2, y0 - 0.1, hs / 2, (b - a) / 2 + 0.05, 0.25, hs / 2)
        if f == "snow":  # a path under snow: wheels cannot (NaviTrace: snow 800 for them), feet can
            self.rect(a, b, y0 - 0.5, y1 + 0.5, "Snow")
        if f == "ramp":
            self.rect(a, b, y0 - 0.6, y1 + 0.3, "Curb Cut")
        if f in ("people", "step_people"):
            n = 2 if b - a > 1.1 else 1  # passages of 0.1-0.35 m: a person squeezes by, a robot does not
            for k in range(n):
                x = a + (k + 1) * (b - a) / (n + 1)
                self.person(x, (y0 + y1) / 2 + self.rng.uniform(-0.2, 0.2), moving=False)

    def crowd(self, xc: float, y: float, width: float, n: int):
        """n people standing in a row across the way, about width metres wide, with gaps of 0.5-0.8 m."""
        xs = np.linspace(xc - width / 2, xc + width / 2, n)
        for x in xs:
            self.person(float(x + self.rng.uniform(-0.1, 0.1)), y + self.rng.uniform(-0.3, 0.3), moving=False)
        self.flags["crowd"] = (float(xc), float(y), float(width), int(n))

    def gaps_for(self, y0: float, n_gaps: int, feature_probs: dict[str, float]) -> list[dict]:
        """One or two gaps inside the view at distance y0: the first on a random side at 40-60 % of the
        half width, the second (if any) on the other side; the first may carry a split feature (then the
        second is plain, with a ramp where the first has a step)."""
        hw = self.half_width(y0)
        s = 1 if self.rng.random() < 0.5 else -1

        def width():  # in image terms: a fifth to a third of the view's half width, 0.6-1.6 m
            return float(np.clip(self.rng.uniform(0.22, 0.34) * hw, 0.6, 1.6))

        g1 = {"x": s * self.rng.uniform(0.4, 0.6) * hw, "w": width(), "feature": "plain"}
        if n_gaps == 1:
            return [g1]
        names = list(feature_probs)
        p = np.asarray([feature_probs[k] for k in names], float)
        g1["feature"] = str(names[self.rng.choice(len(names), p=p / p.sum())])
        g2 = {"x": -s * self.rng.uniform(0.5, 0.75) * hw, "w": width(),
              "feature": "ramp" if "step" in g1["feature"] else "plain"}
        return [g1, g2]
