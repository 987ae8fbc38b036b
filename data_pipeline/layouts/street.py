"""v2 street: the camera on a sidewalk facing a street that runs across the view.

Pedestrians, legged and wheeled robots cross the road only at the crosswalk (Road is an obstacle for them,
docs/costmaps.md "Overrides"), whose curb cuts let wheels down; a bicycle rides the road (free for it) but
cannot climb the curbs (Curb is an obstacle for wheels), so it goes down a driveway's curb cut on the other
side of the direct line. The target stands on the far sidewalk."""

from __future__ import annotations

import numpy as np

from data_pipeline.layouts import targets as TG
from data_pipeline.layouts.builder import Builder
from data_pipeline.layouts.outdoor import dress


def street(b: Builder):
    rng = b.rng
    b.fill("Sidewalk")
    y_c = b.y_near + rng.uniform(0.6, 1.6)  # near curb line
    bike = rng.random() < 0.35
    bw = rng.uniform(1.2, 1.5) if bike else 0.0
    road_w = rng.uniform(2.8, 3.8)
    y_f = y_c + bw + road_w  # far curb line
    xr = b.half_width(y_f + 10) + 3
    if bike:
        b.rect(-xr, xr, y_c, y_c + bw, "Bike Lane")
    b.rect(-xr, xr, y_c + bw, y_f, "Road")
    s = 1 if rng.random() < 0.5 else -1
    hw = b.half_width(y_c)
    x_cw, w_cw = s * rng.uniform(0.5, 0.75) * hw, float(np.clip(rng.uniform(0.3, 0.42) * hw, 1.0, 2.4))
    x_dw, w_dw = -s * rng.uniform(0.4, 0.65) * hw, float(np.clip(rng.uniform(0.22, 0.32) * hw, 0.7, 1.6))
    b.rect(x_cw - w_cw / 2, x_cw + w_cw / 2, y_c, y_f, "Crosswalk - Plain")
    for x, w in ((x_cw, w_cw), (x_dw, w_dw)):
        b.rect(x - w / 2, x + w / 2, y_c - 0.6, y_c, "Curb Cut")
        b.rect(x - w / 2, x + w / 2, y_f, y_f + 0.6, "Curb Cut")
    gaps = [(x_cw - w_cw / 2, x_cw + w_cw / 2), (x_dw - w_dw / 2, x_dw + w_dw / 2)]
    ch = rng.uniform(0.12, 0.16)
    b.band_boxes("Curb", "curb", -xr, xr, y_c - 0.1, 0.2, ch, gaps)
    b.band_boxes("Curb", "curb", -xr, xr, y_f + 0.1, 0.2, ch, gaps)
    b.flags.update(curb_y=(float(y_c), float(y_f)), crosswalk_x=(float(x_cw), float(w_cw)),
                   driveway_x=(float(x_dw), float(w_dw)), bike_lane=bool(bike))
    y_min = y_f + 0.9
    TG.place_target(b, y_min, y_min + 1.5, x_frac=0.3)
    yb = y_min + rng.uniform(3.5, 5.0)  # building line behind the far sidewalk
    b.box_stuff("building", "Building", 0.0, yb + 3, rng.uniform(3, 6), xr, 3, rng.uniform(3, 6))
    if rng.random() < 0.5:  # a car passing on the road, coming into view at an edge
        x = (1 if rng.random() < 0.5 else -1) * (b.half_width(y_c + bw + road_w / 2) + rng.uniform(0.8, 1.6))
        b.car(x, y_c + bw + road_w / 2, yaw=1.5708, moving=True)
    dress(b, y_min, (lambda x, y: b.pole(x, y, light=True), b.hydrant, b.tree), int(rng.integers(1, 3)),
          moving_p=0.3)
