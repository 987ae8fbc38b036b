"""v1 plaza: a raised platform reached by stairs or a ramp, usually a snow or sand band across the way
with paving round it."""

from __future__ import annotations

import math

import numpy as np

from data_pipeline.layouts_v1.builder import Builder
from data_pipeline.scenes import BOX, COLOURS, CYLINDER, L, STUFF_RGB


def platform_scene(b: Builder, indoor: bool):
    """A raised platform with stairs and (usually) a ramp, and things on it; the plaza's (`indoor=True`, a
    lower platform without a sign, is kept from the first generator but no v1 layout calls it)."""
    rng = b.rng
    hp = rng.uniform(0.45, 0.9) if not indoor else rng.uniform(0.3, 0.5)
    yp = rng.uniform(5.5, 9.0)
    dp = rng.uniform(6.0, 10.0)
    wp = rng.uniform(10.0, 16.0)
    xo = rng.uniform(-2.0, 2.0)
    floor = "Pedestrian Area"
    wall = b.box_stuff("platform", "Wall", xo, yp + dp / 2, (hp - 0.03) / 2, wp / 2, dp / 2, (hp - 0.03) / 2)
    slab = b.box_stuff("slab", "Pedestrian Area" if not indoor else floor, xo, yp + dp / 2 + 0.01, hp - 0.025,
                       wp / 2 - 0.01, dp / 2 - 0.01, 0.025, rgb=b.class_rgb[L[floor]] * 1.05)
    if wall is None or slab is None:
        return None
    b.flags.update(platform=(float(xo - wp / 2), float(xo + wp / 2), float(yp), float(yp + dp), float(hp)))
    n = int(rng.integers(3, 6))
    tread = rng.uniform(0.28, 0.4)
    ws = rng.uniform(1.8, 3.0)
    s = 1 if rng.random() < 0.5 else -1
    xs = xo + s * rng.uniform(0.5, 2.5)
    parts = []
    for k in range(n):
        depth_k = (n - k) * tread
        hk = (k + 1) * hp / n
        parts.append((BOX, (xs, yp - depth_k / 2, hk / 2), (ws / 2, depth_k / 2, hk / 2), 0.0))
    b.add("stairs", "stairs", "Curb", parts, rgb=STUFF_RGB["Curb"], xy=(xs, yp - n * tread / 2), radius=ws / 2)
    b.flags["stairs_x"] = float(xs)
    if rng.random() < 0.8:
        th = math.radians(rng.uniform(5.0, 8.0))
        Lr = hp / math.tan(th)
        wr = rng.uniform(1.4, 2.2)
        xr = xs - s * rng.uniform(ws / 2 + wr / 2 + 1.5, ws / 2 + wr / 2 + 4.0)
        t = 0.1
        nrm = np.array([0.0, -math.sin(th), math.cos(th)])
        c = np.array([xr, yp - Lr / 2, hp / 2]) - t / 2 * nrm
        q = np.array([math.cos(th / 2), math.sin(th / 2), 0.0, 0.0])
        b.add("ramp", "ramp", "Curb Cut", [(BOX, tuple(c), (wr / 2, math.hypot(Lr, hp) / 2, t / 2), q)],
              rgb=STUFF_RGB["Curb Cut"], xy=(xr, yp - Lr / 2), radius=wr / 2)
        b.flags["ramp_x"] = float(xr)
    # things on the platform
    sup = slab["inst"]
    xlo, xhi = xo - wp / 2 + 0.6, xo + wp / 2 - 0.6
    for _ in range(rng.integers(1, 3)):
        b.try_place(lambda x, y: b.trash_can(x, y, z=hp, support=sup, on_platform=True), (xlo, xhi), (yp + 0.8, yp + 4), r=0.5)
    if rng.random() < 0.6:
        b.try_place(lambda x, y: b.bench(x, y, 0.0, z=hp, support=sup, on_platform=True), (xlo, xhi), (yp + 1, yp + 4), r=1.1)
    if rng.random() < 0.6:
        b.try_place(lambda x, y: b.person(x, y, z=hp, support=sup, on_platform=True), (xlo, xhi), (yp + 0.8, yp + 4), r=0.5)
    if not indoor and rng.random() < 0.6:
        def sign(x, y):
            c = b.colour(["blue", "red", "green", "white"])
            return b.add("sign", "sign", "Traffic Sign (Front)",
                         [(CYLINDER, (x, y, hp + 0.8), (0.04, 0.8), 0.0), (BOX, (x, y, hp + 1.8), (0.35, 0.03, 0.25), 0.0)],
                         colour=c, xy=(x, y), radius=0.35, base_z=hp, support=sup, target=True, on_platform=True)
        b.try_place(sign, (xlo, xhi), (yp + 0.8, yp + 3), r=0.5)
    return hp


def plaza(b: Builder):
    """The v1 plaza: paving, perhaps a pond and grass, the platform, a snow or sand band, dressing."""
    rng = b.rng
    b.fill("Pedestrian Area")
    if rng.random() < 0.4:
        b.ellipse(rng.uniform(-5, 5), rng.uniform(2.5, 4.5), rng.uniform(1.0, 1.8), rng.uniform(0.8, 1.3), "Water")
    if rng.random() < 0.4:
        b.rect(-8, -4.5 + rng.uniform(-1, 1), -2, 6, "Terrain")
    platform_scene(b, indoor=False)
    yp = b.flags.get("platform", (0, 0, 8, 0, 0))[2]
    if rng.random() < 0.9:
        # snow left on the square after a cleared lane was swept, or a sand area (a playground): a band across
        # the direct line with paving on one side. Walkers cross it; wheels go round (snow stops them).
        lab = "Snow" if rng.random() < 0.8 else "Sand"
        side = 1 if rng.random() < 0.5 else -1
        y0 = b.y_near + rng.uniform(0.4, 1.2)  # starts just ahead of the camera, so it fills the view
        # the lane's edge inside the view at the band's near edge (else the image shows no way round)
        x_lane = side * min(2.5, rng.uniform(0.3, 0.65) * y0 * b.view_tan)
        y1 = min(y0 + rng.uniform(1.5, 4.0), yp - 0.8)
        x_out = -side * rng.uniform(2.5, 7.0)  # often paving on both sides
        b.rect(x_lane, x_out, y0, y1, lab)
        b.flags["patch"] = (float(min(x_lane, x_out)), float(max(x_lane, x_out)), float(y0), float(y1), lab)
        for _ in range(rng.integers(1, 3)):  # things beyond it
            fn = [b.trash_can, b.person, lambda x, y: b.pole(x, y, light=True)][int(rng.integers(0, 3))]
            b.try_place(fn, (-5, 5), (y1 + 0.4, max(y1 + 0.5, yp - 0.5)), r=0.5)
    for _ in range(rng.integers(1, 3)):
        b.try_place(b.trash_can, (-5, 5), (2.5, yp - 2.0), r=0.5)
    if rng.random() < 0.5:
        b.try_place(lambda x, y: b.bench(x, y, 0.0), (-5, 5), (2.5, yp - 2.5), r=1.1)
    for _ in range(rng.integers(0, 3)):
        b.try_place(b.person, (-5, 5), (2.5, yp - 1.5), r=0.5)
    for _ in range(rng.integers(0, 3)):
        b.try_place(lambda x, y: b.pole(x, y, light=False), (-5, 5), (2.5, yp - 1.5), r=0.3)
    if rng.random() < 0.4:
        def rack(x, y):
            return b.box_stuff("bike_rack", "Bike Rack", x, y, 0.4, 0.8, 0.05, 0.4, noun="bike rack",
                               rgb=COLOURS["grey"], target=True, colour="grey")
        b.try_place(rack, (-5, 5), (2.5, yp - 2), r=0.9)
    for _ in range(rng.integers(0, 2)):
        b.try_place(b.tree, (-7, 7), (3, yp - 1.0), r=1.0)
