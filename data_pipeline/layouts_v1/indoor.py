"""v1 indoor: a hall with walls, a ceiling and furniture (counter, tables, sofas, plants)."""

from __future__ import annotations

import numpy as np

from data_pipeline.layouts_v1.builder import Builder
from data_pipeline.scenes import COLOURS, CYLINDER, L, SPHERE, STUFF_RGB


def indoor(b: Builder):
    """The v1 indoor hall: floor colour, walls and ceiling, a counter, tables, sofas, bins, plants."""
    rng = b.rng
    b.fill("Pedestrian Area")
    b.class_rgb[L["Pedestrian Area"]] = np.clip(
        np.asarray(COLOURS[b.colour(["beige", "grey", "brown", "white"])]) * rng.uniform(0.85, 1.05, 3), 0, 1)
    wl, wr = rng.uniform(3.0, 5.5), rng.uniform(3.0, 5.5)
    yb = rng.uniform(11.0, 16.0)
    hw = rng.uniform(2.8, 3.5)
    wall_rgb = np.asarray(COLOURS[b.colour(["white", "beige", "grey"])])
    b.box_stuff("wall", "Wall", -wl - 0.15, yb / 2, hw / 2, 0.15, yb / 2 + 3, hw / 2, rgb=wall_rgb)
    b.box_stuff("wall", "Wall", wr + 0.15, yb / 2, hw / 2, 0.15, yb / 2 + 3, hw / 2, rgb=wall_rgb)
    b.box_stuff("wall", "Wall", (wr - wl) / 2, yb + 0.15, hw / 2, (wl + wr) / 2 + 0.3, 0.15, hw / 2, rgb=wall_rgb * 0.95)
    b.box_stuff("ceiling", "Building", (wr - wl) / 2, yb / 2, hw + 0.1, (wl + wr) / 2 + 0.3, yb / 2 + 3, 0.1,
                rgb=np.array([0.9, 0.9, 0.88]))
    b.flags["walls"] = (float(-wl), float(wr), float(yb))
    xr = (-wl + 0.8, wr - 0.8)
    if rng.random() < 0.6:  # a pantry counter with a sofa or table behind it
        xc, yc = rng.uniform(-1.5, 1.5), rng.uniform(5.0, 8.0)
        cnt = b.box_stuff("counter", "Barrier", xc, yc, 0.5, rng.uniform(1.0, 1.6), 0.35, 0.5, noun="counter",
                          target=True, rgb=COLOURS[b.colour(["white", "brown", "grey"])])
        if cnt is not None:
            b.footprints.append((xc, yc, 1.2))
            fn = b.bench if rng.random() < 0.6 else None
            yb2 = yc + rng.uniform(1.6, 2.6)
            if fn is not None:
                b.bench(xc + rng.uniform(-0.5, 0.5), yb2, 0.0, noun="sofa",
                        colour=b.colour(["beige", "grey", "blue", "brown"]))
            else:
                b.box_stuff("table", "Barrier", xc + rng.uniform(-0.5, 0.5), yb2, 0.37, 0.6, 0.4, 0.37, noun="table",
                            colour=(c := b.colour(["white", "brown", "black"])), rgb=COLOURS[c], target=True)
    for _ in range(rng.integers(1, 3)):
        def table(x, y):
            c = b.colour(["white", "brown", "black"])
            return b.box_stuff("table", "Barrier", x, y, 0.37, 0.6, 0.4, 0.37, noun="table", colour=c,
                               rgb=COLOURS[c], target=True)
        b.try_place(table, xr, (2.5, yb - 1.5), r=0.8)
    for _ in range(rng.integers(0, 2)):
        b.try_place(lambda x, y: b.bench(x, y, 0.0, noun="sofa", colour=b.colour(["beige", "grey", "blue"])),
                    xr, (3, yb - 1.5), r=1.1)
    for _ in range(rng.integers(1, 3)):
        b.try_place(b.trash_can, xr, (2.5, yb - 1), r=0.5)
    for _ in range(rng.integers(0, 3)):
        def plant(x, y):
            return b.add("plant", "plant", "Vegetation", [(CYLINDER, (x, y, 0.2), (0.2, 0.2), 0.0),
                                                          (SPHERE, (x, y, 0.75), (0.4,), 0.0)],
                         rgb=STUFF_RGB["Vegetation"], xy=(x, y), radius=0.4, target=True)
        b.try_place(plant, xr, (2.5, yb - 1), r=0.5)
    for _ in range(rng.integers(0, 3)):
        b.try_place(b.person, xr, (2.5, yb - 1.5), r=0.5)
    if rng.random() < 0.4:
        b.try_place(lambda x, y: b.add("pillar", "pillar", "Pole", [(CYLINDER, (x, y, hw / 2), (0.25, hw / 2), 0.0)],
                                       rgb=wall_rgb, xy=(x, y), radius=0.25), xr, (3, yb - 2), r=0.5)
