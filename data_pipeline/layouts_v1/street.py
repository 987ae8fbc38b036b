"""v1 street: sidewalk, curb, curb cut, bike lane, road, crosswalk, parking; the camera often at the curb
or on the bike lane, snow banks along the road in winter.

The cross-section runs along +y (the camera looks down the street): near building face, near sidewalk,
near curb, bike lane, road, parking strip, far curb, far sidewalk, far buildings. The steps below draw
from the scene's generator in the order `street` calls them."""

from __future__ import annotations

import math
from typing import NamedTuple

from data_pipeline.layouts_v1.builder import Builder


class Street(NamedTuple):
    """x positions (metres) of the cross-section's lines and what the street has."""

    x_bld: float  # near building face
    x_curb: float  # near curb line
    x_road0: float  # road's near edge (beyond the bike lane, if any)
    x_far_curb: float
    road_w: float
    pw: float  # parking strip width (0 without one)
    fsw: float  # far sidewalk width
    bike: bool
    park: bool


def cross_section(b: Builder) -> Street:
    """Where the camera stands across the street and the ground of road, bike lane and parking strip."""
    rng = b.rng
    sw = rng.uniform(2.6, 4.0)
    bike = rng.random() < 0.6
    bw = rng.uniform(1.4, 1.9) if bike else 0.0
    # where the camera stands across the street: anywhere on the sidewalk, at its curb edge (the road and
    # bike lane fill half the view, so bicycles and pedestrians part at once), or, a cyclist's view, on
    # the bike lane itself
    stand = rng.random()
    if bike and stand < 0.2:
        a = sw + rng.uniform(0.45, bw - 0.45)
    elif stand < 0.75:
        a = sw - rng.uniform(0.35, 1.0)
    else:
        a = rng.uniform(0.8, sw - 0.8)
    x_bld, x_curb = -a, sw - a  # near building face, near curb line
    b.flags["camera_on"] = "bike_lane" if a > sw else "sidewalk"
    road_w = rng.uniform(5.6, 7.5)
    park = rng.random() < 0.5
    pw = rng.uniform(2.0, 2.5) if park else 0.0
    x_road0 = x_curb + bw
    x_far_curb = x_road0 + road_w + pw
    fsw = rng.uniform(2.5, 4.0)
    b.fill("Sidewalk")
    b.rect(x_curb, x_far_curb, -5, 80, "Road")
    if bike:
        b.rect(x_curb, x_road0, -5, 80, "Bike Lane")
    if park:
        b.rect(x_road0 + road_w, x_far_curb, -5, 80, "Parking")
    return Street(x_bld, x_curb, x_road0, x_far_curb, road_w, pw, fsw, bike, park)


def snow_banks(b: Builder, s: Street, crosswalk: bool):
    """Winter: plowed snow banked along both road edges, open at the crosswalk and at one cleared gap;
    walkers step over it, wheels must find the gap."""
    rng = b.rng
    bank = rng.uniform(0.5, 1.0)
    yg = rng.uniform(3.0, 11.0)
    gaps = sorted(([b.flags["crosswalk"]] if crosswalk else []) + [(yg, yg + rng.uniform(1.5, 2.5))])
    cuts, y = [], -5.0
    for g0, g1 in gaps:
        if g0 > y:
            cuts.append((y, g0))
        y = max(y, g1)
    cuts.append((y, 80.0))
    for y0, y1 in cuts:
        b.rect(s.x_curb, s.x_curb + bank, y0, y1, "Snow")
        b.rect(s.x_far_curb - bank, s.x_far_curb, y0, y1, "Snow")
    b.flags["snow_banks"] = True


def buildings(b: Builder, s: Street):
    """Two blocks of buildings on each side."""
    rng = b.rng
    for xface, sgn in ((s.x_bld, -1), (s.x_far_curb + s.fsw, 1)):  # buildings on both sides
        y0 = rng.uniform(-3, 2)
        for _ in range(2):
            ln = rng.uniform(8, 25)
            hx, hz = rng.uniform(3, 5), rng.uniform(3, 9)
            b.box_stuff("building", "Building", xface + sgn * hx, y0 + ln / 2, hz, hx, ln / 2, hz)
            y0 += ln + rng.uniform(0, 4)


def sidewalk_things(b: Builder, s: Street):
    """Street furniture and people on both sidewalks, a pole and perhaps a tree at the near curb."""
    rng = b.rng
    x_bld, x_curb = s.x_bld, s.x_curb
    # things on the near sidewalk
    near = (x_bld + 0.5, x_curb - 0.4)
    far = (s.x_far_curb + 0.4, s.x_far_curb + s.fsw - 0.5)
    for fn, n in ((b.trash_can, rng.integers(1, 3)), (b.bench, rng.integers(0, 2)), (b.hydrant, rng.integers(0, 2)),
                  (b.mailbox, rng.integers(0, 2)), (b.person, rng.integers(0, 3))):
        for _ in range(n):
            if fn == b.bench:
                b.try_place(lambda x, y: b.bench(x_bld + 0.45, y, math.pi / 2), near, (3, 13), r=1.0)
            else:
                b.try_place(fn, near, (2.5, 14), r=0.5)
    for fn, n in ((b.trash_can, rng.integers(0, 2)), (b.person, rng.integers(0, 2)), (b.tree, rng.integers(0, 2))):
        for _ in range(n):
            b.try_place(fn, far, (3, 15), r=0.6)
    b.try_place(b.pole, (x_curb - 0.5, x_curb - 0.3), (2, 12), r=0.2, light=rng.random() < 0.7)
    if rng.random() < 0.5:
        b.try_place(b.tree, (x_curb - 0.9, x_curb - 0.6), (4, 14), r=0.5)


def traffic(b: Builder, s: Street, crosswalk: bool):
    """Vehicles: moving on the road, parked in the parking strip; a cyclist on the bike lane; perhaps a
    person on the crosswalk."""
    rng = b.rng
    x_curb, x_road0, road_w = s.x_curb, s.x_road0, s.road_w
    for _ in range(rng.integers(1, 3)):
        lane = rng.integers(0, 2)
        x = x_road0 + road_w * (0.25 + 0.5 * lane)
        b.try_place(lambda x_, y_: b.car(x_, y_, 0.0 if lane else math.pi, moving=True), (x - 0.2, x + 0.2), (6, 20),
                    r=2.2)
    if s.park:
        for _ in range(rng.integers(1, 3)):
            xp = x_road0 + road_w + s.pw / 2
            b.try_place(lambda x_, y_: b.car(x_, y_, 0.0, moving=False), (xp - 0.1, xp + 0.1), (3, 18), r=2.3)
    if s.bike and rng.random() < 0.5:
        b.try_place(lambda x, y: b.person(x, y, label="Bicyclist"), (x_curb + 0.5, x_road0 - 0.5), (4, 14), r=0.4)
    if crosswalk and rng.random() < 0.4:
        yc0, yc1 = b.flags["crosswalk"]
        b.try_place(b.person, (x_curb + 0.5, s.x_far_curb - 0.5), (yc0 + 0.5, yc1 - 0.5), r=0.4)


def street(b: Builder):
    """The v1 street scene: cross-section, crosswalk with curb cuts, snow banks, curbs, buildings, dressing."""
    rng = b.rng
    s = cross_section(b)
    x_curb, x_far_curb = s.x_curb, s.x_far_curb
    crosswalk = rng.random() < 0.7
    curb_w, curb_h = rng.uniform(0.15, 0.25), rng.uniform(0.12, 0.2)
    ys = [(-3.0, 60.0)]
    if crosswalk:
        yc, wc = rng.uniform(4.0, 9.0), rng.uniform(2.5, 3.8)
        b.rect(x_curb, x_far_curb, yc, yc + wc, "Crosswalk - Plain")
        b.rect(x_curb - 0.6, x_curb + 0.01, yc, yc + wc, "Curb Cut")
        b.rect(x_far_curb - 0.01, x_far_curb + 0.6, yc, yc + wc, "Curb Cut")
        ys = [(-3.0, yc), (yc + wc, 60.0)]
        b.flags["crosswalk"] = (float(yc), float(yc + wc))
    if b.flags["camera_on"] != "bike_lane" and rng.random() < 0.45:
        snow_banks(b, s, crosswalk)
    for y0, y1 in ys:  # near and far curbs (boxes), interrupted at the curb cuts
        for xc, sgn in ((x_curb, -1), (x_far_curb, 1)):
            b.box_stuff("curb", "Curb", xc + sgn * curb_w / 2, (y0 + y1) / 2, curb_h / 2, curb_w / 2,
                        (y1 - y0) / 2, curb_h / 2)
    b.flags.update(curb_x=(float(x_curb), float(x_far_curb)), bike_lane=bool(s.bike))
    buildings(b, s)
    sidewalk_things(b, s)
    traffic(b, s, crosswalk)
