"""The v1 slot filler: ground painting, slot allocation and the object library (v2's `Builder` extends it)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from data_pipeline.scenes import (BOX, CAPSULE, COLOURS, CYLINDER, L, SPHERE, STUFF_RGB, SceneConfig,
                                  yaw_quat)


class Builder:
    """Fills slots of a SceneConfig; objects that do not fit in the free slots are dropped whole."""

    def __init__(self, cfg: SceneConfig, rng: np.random.Generator):
        self.cfg, self.rng = cfg, rng
        self.types = cfg.slot_types()
        g = cfg.num_geoms
        self.pos = np.zeros((g, 3))
        self.pos[1:, 2] = -10.0  # unused slots parked below the ground (and invisible); the plane at z = 0
        self.quat = np.tile([1.0, 0, 0, 0], (g, 1))
        self.size = np.full((g, 3), 0.1)
        self.size[0] = (0, 0, 1)
        self.rgb = np.full((g, 3), 0.5)
        self.label = np.zeros(g, np.int64)
        self.inst = np.zeros(g, np.int64)
        self.visible = np.zeros(g, bool)
        self.visible[0] = True
        self.used = np.zeros(g, bool)
        self.used[0] = True
        self.objects: list[dict[str, Any]] = []
        T, c = cfg.grid_cells, cfg.cell
        self.origin = np.array([-T * c / 2, -1.0])
        self.ground = np.zeros((T, T), np.uint8)
        jj, ii = np.meshgrid(np.arange(T), np.arange(T))
        self.cx = self.origin[0] + (jj + 0.5) * c  # cell centre x [T,T]
        self.cy = self.origin[1] + (ii + 0.5) * c
        self.footprints: list[tuple[float, float, float]] = []  # (x, y, r) of placed things
        self.y_near = 1.0  # nearest ground the camera sees (set by sample_scene)

    # ground painting ------------------------------------------------------------------------------
    def fill(self, label: str):
        self.ground[:] = L[label]

    def rect(self, x0, x1, y0, y1, label: str):
        m = (self.cx >= min(x0, x1)) & (self.cx < max(x0, x1)) & (self.cy >= min(y0, y1)) & (self.cy < max(y0, y1))
        self.ground[m] = L[label]

    def ellipse(self, x, y, rx, ry, label: str):
        m = ((self.cx - x) / rx) ** 2 + ((self.cy - y) / ry) ** 2 <= 1.0
        self.ground[m] = L[label]

    def path(self, pts, width, label: str):
        """Polyline band of `width` metres through points [(x, y), ...]."""
        pts = np.asarray(pts, float)
        d = np.full(self.cx.shape, np.inf)
        for a, b in zip(pts[:-1], pts[1:]):
            ab = b - a
            t = np.clip(((self.cx - a[0]) * ab[0] + (self.cy - a[1]) * ab[1]) / max(ab @ ab, 1e-9), 0, 1)
            d = np.minimum(d, np.hypot(self.cx - a[0] - t * ab[0], self.cy - a[1] - t * ab[1]))
        self.ground[d <= width / 2] = L[label]

    def ground_at(self, x, y) -> int:
        T, c = self.cfg.grid_cells, self.cfg.cell
        j = int(np.clip(np.floor((x - self.origin[0]) / c), 0, T - 1))
        i = int(np.clip(np.floor((y - self.origin[1]) / c), 0, T - 1))
        return int(self.ground[i, j])

    # geoms ----------------------------------------------------------------------------------------
    def _free(self, t: int, n: int) -> list[int] | None:
        idx = [i for i, ti in enumerate(self.types) if ti == t and not self.used[i]]
        return idx[:n] if len(idx) >= n else None

    def add(self, kind: str, noun: str | None, label: str, parts: list[tuple], *, colour: str | None = None,
            rgb=None, xy=(0.0, 0.0), radius=0.3, base_z=0.0, support=0, target=False, moving=False,
            **attrs) -> dict | None:
        """Add one object made of `parts` = [(type, pos, size, quat or yaw), ...]; returns its record."""
        need: dict[int, int] = {}
        for p in parts:
            need[p[0]] = need.get(p[0], 0) + 1
        slots_by_type = {}
        for t, n in need.items():
            s = self._free(t, n)
            if s is None:
                return None
            slots_by_type[t] = list(s)
        inst = len(self.objects) + 1
        if rgb is None:
            rgb = COLOURS[colour] if colour else STUFF_RGB[label]
        rgb = np.clip(np.asarray(rgb) * self.rng.uniform(0.9, 1.1, 3), 0, 1)
        slots = []
        for t, pos, size, rot in parts:
            i = slots_by_type[t].pop(0)
            self.used[i] = self.visible[i] = True
            self.pos[i] = pos
            sz = np.zeros(3)
            sz[: len(size)] = size
            self.size[i] = sz
            self.quat[i] = yaw_quat(rot) if np.isscalar(rot) else np.asarray(rot, float)
            self.rgb[i] = rgb
            self.label[i] = L[label]
            self.inst[i] = inst
            slots.append(i)
        rec = dict(inst=inst, kind=kind, noun=noun, label=L[label], label_name=label, colour=colour,
                   xy=[float(xy[0]), float(xy[1])], radius=float(radius), base_z=float(base_z),
                   support=int(support), target=bool(target and noun), moving=bool(moving), slots=slots, **attrs)
        self.objects.append(rec)
        if base_z < 0.3 and kind not in ("building", "wall", "curb", "ceiling", "platform", "slab", "stairs", "ramp"):
            self.footprints.append((float(xy[0]), float(xy[1]), float(radius)))
        return rec

    def clear(self, x, y, r, margin=0.3) -> bool:
        return all(math.hypot(x - a, y - b) >= r + c + margin for a, b, c in self.footprints)

    # object library -----------------------------------------------------------------------------------
    def colour(self, options) -> str:
        return str(self.rng.choice(options))

    def trash_can(self, x, y, z=0.0, support=0, **kw):
        r, h = self.rng.uniform(0.22, 0.32), self.rng.uniform(0.40, 0.52)
        c = kw.pop("colour", None) or self.colour(["black", "green", "grey", "blue", "orange"])
        return self.add("trash_can", "trash can", "Trash Can", [(CYLINDER, (x, y, z + h), (r, h), 0.0)],
                        colour=c, xy=(x, y), radius=r, base_z=z, support=support, target=True, **kw)

    def hydrant(self, x, y, **kw):
        c = kw.pop("colour", None) or self.colour(["red", "yellow"])
        return self.add("hydrant", "fire hydrant", "Fire Hydrant",
                        [(CYLINDER, (x, y, 0.35), (0.14, 0.35), 0.0), (SPHERE, (x, y, 0.72), (0.16,), 0.0)],
                        colour=c, xy=(x, y), radius=0.16, target=True, **kw)

    def bench(self, x, y, yaw, z=0.0, support=0, noun="bench", label="Bench", **kw):
        hx, hy, hz = self.rng.uniform(0.7, 1.0), self.rng.uniform(0.22, 0.3), self.rng.uniform(0.22, 0.28)
        c = kw.pop("colour", None) or self.colour(["brown", "green", "black", "white"])
        return self.add("bench", noun, label, [(BOX, (x, y, z + hz), (hx, hy, hz), yaw)], colour=c,
                        xy=(x, y), radius=hx, base_z=z, support=support, target=True, **kw)

    def mailbox(self, x, y, **kw):
        c = kw.pop("colour", None) or self.colour(["blue", "yellow", "red"])
        return self.add("mailbox", "mailbox", "Mailbox", [(BOX, (x, y, 0.55), (0.22, 0.22, 0.55), 0.0)],
                        colour=c, xy=(x, y), radius=0.3, target=True, **kw)

    def pole(self, x, y, light=True, **kw):
        h = self.rng.uniform(2.2, 3.0)
        c = kw.pop("colour", None) or self.colour(["grey", "black", "green"])
        name = "Street Light" if light else "Pole"
        return self.add("street_light" if light else "pole", "street light" if light else "pole", name,
                        [(CYLINDER, (x, y, h), (0.07, h), 0.0)], colour=c, xy=(x, y), radius=0.08,
                        target=light, **kw)

    def person(self, x, y, z=0.0, support=0, label="Person", moving=True, **kw):
        r, hl = self.rng.uniform(0.2, 0.25), self.rng.uniform(0.5, 0.62)
        c = kw.pop("colour", None) or self.colour(["red", "blue", "green", "yellow", "black", "white", "orange"])
        noun = "cyclist" if label == "Bicyclist" else "person"
        return self.add("person", noun, label, [(CAPSULE, (x, y, z + hl + r), (r, hl), 0.0)], colour=c,
                        xy=(x, y), radius=r, base_z=z, support=support, target=True, moving=moving, **kw)

    def tree(self, x, y, **kw):
        hh, cr = self.rng.uniform(1.2, 1.8), self.rng.uniform(0.9, 1.5)
        return self.add("tree", "tree", "Vegetation",
                        [(CYLINDER, (x, y, hh), (0.15, hh), 0.0), (SPHERE, (x, y, 2 * hh + 0.6 * cr), (cr,), 0.0)],
                        rgb=STUFF_RGB["Vegetation"], xy=(x, y), radius=0.16, target=True, **kw)

    def bush(self, x, y, **kw):
        r = self.rng.uniform(0.4, 0.7)
        return self.add("bush", "bush", "Vegetation", [(SPHERE, (x, y, 0.6 * r), (r,), 0.0)],
                        rgb=STUFF_RGB["Vegetation"], xy=(x, y), radius=r, target=False, **kw)

    def car(self, x, y, yaw=0.0, moving=False, **kw):
        c = kw.pop("colour", None) or self.colour(["red", "blue", "white", "black", "grey", "yellow"])
        hx, hy = 0.9, self.rng.uniform(2.0, 2.3)
        q = yaw_quat(yaw)
        return self.add("car", "car", "Car", [(BOX, (x, y, 0.5), (hx, hy, 0.42), q),
                                               (BOX, (x, y - 0.2 * math.cos(yaw), 1.17), (0.8, 1.1, 0.27), q)],
                        colour=c, xy=(x, y), radius=1.0, target=True, moving=moving, **kw)

    def box_stuff(self, kind, label, cx, cy, cz, hx, hy, hz, yaw=0.0, **kw):
        rgb = kw.pop("rgb", None)
        if rgb is None:
            rgb = np.clip(np.asarray(STUFF_RGB.get(label, (0.6, 0.6, 0.6))) * self.rng.uniform(0.8, 1.15, 3), 0, 1)
        return self.add(kind, kw.pop("noun", None), label, [(BOX, (cx, cy, cz), (hx, hy, hz), yaw)], rgb=rgb,
                        xy=(cx, cy), radius=max(hx, hy), **kw)

    def try_place(self, fn, xr, yr, r=0.5, tries=12, **kw):
        """Place an object at a random free spot in x-range xr and y-range yr."""
        xr, yr = sorted(xr), sorted(yr)
        for _ in range(tries):
            x, y = self.rng.uniform(*xr), self.rng.uniform(*yr)
            if self.clear(x, y, r):
                return fn(x, y, **kw)
        return None
