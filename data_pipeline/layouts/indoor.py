"""v2 indoor hall: walls, a row of low counters / planters across the room with one or two openings,
one of them with a threshold step (the other a threshold ramp) or people standing in it."""

from __future__ import annotations

import numpy as np

from data_pipeline import scenes as S
from data_pipeline.layouts.builder import PALETTE, Builder
from data_pipeline.layouts.outdoor import FEATURES_IN, band_scene, dress


def indoor(b: Builder):
    rng = b.rng
    b.fill("Pedestrian Area")
    floor = b.colour(["grey", "white"])
    from_palette = np.asarray(PALETTE[floor]) * rng.uniform(0.75, 0.9)
    b.class_rgb[S.L["Pedestrian Area"]] = np.clip(from_palette * rng.uniform(0.9, 1.1, 3), 0, 1)  # the floor
    yb = rng.uniform(12.0, 16.0)
    hw_room = b.half_width(yb) + 0.5
    wl, wr = hw_room * rng.uniform(0.9, 1.2), hw_room * rng.uniform(0.9, 1.2)
    hwall = rng.uniform(2.8, 3.4)
    rgb = np.asarray(PALETTE[b.colour(["white", "grey"])]) * 0.95
    b.box_stuff("wall", "Wall", -wl - 0.15, yb / 2, hwall / 2, 0.15, yb / 2 + 3, hwall / 2, rgb=rgb)
    b.box_stuff("wall", "Wall", wr + 0.15, yb / 2, hwall / 2, 0.15, yb / 2 + 3, hwall / 2, rgb=rgb)
    b.box_stuff("wall", "Wall", (wr - wl) / 2, yb + 0.15, hwall / 2, (wl + wr) / 2 + 0.3, 0.15, hwall / 2, rgb=rgb)
    b.flags["walls"] = (float(-wl), float(wr), float(yb))
    out = band_scene(b, ("furniture", "wall", "furniture"), "Pedestrian Area", "Pedestrian Area", FEATURES_IN,
                     indoor=True)
    dress(b, out["y_min"], (lambda x, y: b.bench(x, y, 0.0), b.trash_can), int(rng.integers(0, 3)), moving_p=0.3)
