"""v1 park: foot paths through grass with water, sand or snow, often a cycle path beside them."""

from __future__ import annotations

import math

import numpy as np

from data_pipeline.layouts_v1.builder import Builder
from data_pipeline.scenes import CAPSULE, quat_mul, yaw_quat


def park(b: Builder):
    """The v1 park: snow or grass, a main path with a branch, ponds and sand, a cycle path, dressing."""
    rng = b.rng
    winter = rng.random() < 0.5
    b.fill("Snow" if winter else "Terrain")
    b.flags["winter"] = bool(winter)
    cycle_path = rng.random() < 0.7  # a cycle path along a foot path: bicycles keep to it, walkers do not
    path_label = "Sidewalk" if cycle_path else str(rng.choice(["Sidewalk", "Pedestrian Area"]))
    pw = rng.uniform(1.8, 3.0)
    yb = rng.uniform(3.0, 6.5)
    side = 1 if rng.random() < 0.5 else -1
    x_main = rng.uniform(-0.3, 0.3)
    if cycle_path and rng.random() < 0.5:  # a cyclist's view: the camera on the cycle path
        x_main = -side * (pw / 2 + 0.7) + rng.uniform(-0.2, 0.2)
        b.flags["camera_on"] = "bike_lane"
    end_main = (x_main + rng.uniform(-3, 3), 40.0)
    branch_end = (side * rng.uniform(9.0, 14.0), yb + rng.uniform(3, 9))
    if rng.random() < 0.6:  # pond on the side away from the branch
        b.ellipse(-side * rng.uniform(3.5, 6.0), rng.uniform(6, 11), rng.uniform(1.5, 3.0), rng.uniform(1.2, 2.5), "Water")
    if rng.random() < 0.5:
        b.ellipse(side * rng.uniform(2.5, 5.0), rng.uniform(2.5, 5.0), rng.uniform(1.0, 2.0), rng.uniform(1.0, 1.8), "Sand")
    if not winter and rng.random() < 0.3:
        b.ellipse(rng.uniform(-6, 6), rng.uniform(9, 14), rng.uniform(1.5, 3), rng.uniform(1, 2), "Snow")
    if not winter and rng.random() < 0.55:
        # a sand area (playground, volleyball court) in the corner between the main path and the branch:
        # walkers cut across it, wheels keep to the paved path
        b.rect(x_main + side * rng.uniform(0.6, 1.2), side * rng.uniform(5.0, 9.0), b.y_near + rng.uniform(0.3, 1.2),
               yb + rng.uniform(0.0, 1.5), "Sand")
        b.flags["corner_sand"] = True
    b.path([(x_main, -2.0), (x_main, yb), end_main], pw, path_label)
    b.path([(x_main, yb), branch_end], pw * 0.9, path_label)
    if cycle_path:
        b.path([(x_main + side * (pw / 2 + 0.7), -2.0), (x_main + side * (pw / 2 + 0.7), 40.0)], 1.3, "Bike Lane")
        b.flags["bike_lane"] = True
    b.flags["path"] = path_label
    edge = pw / 2 + 0.5
    # things along the branch path (reached along the path, or across the snow / sand in its corner)
    bd = np.array(branch_end) - np.array([x_main, yb])
    bd /= np.linalg.norm(bd)
    nrm = np.array([-bd[1], bd[0]])
    for _ in range(rng.integers(1, 3)):
        t = rng.uniform(2.5, 7.0)
        off = (pw * 0.45 + rng.uniform(0.3, 0.6)) * (1 if rng.random() < 0.5 else -1)
        x, y = np.array([x_main, yb]) + t * bd + off * nrm
        fn = [b.trash_can, b.person, lambda x_, y_: b.bench(x_, y_, math.atan2(bd[1], bd[0])),
              lambda x_, y_: b.pole(x_, y_, light=True)][int(rng.integers(0, 4))]
        if b.clear(x, y, 0.6):
            fn(float(x), float(y))
    for _ in range(rng.integers(1, 3)):
        s = 1 if rng.random() < 0.5 else -1
        b.try_place(lambda x, y: b.bench(x, y, math.pi / 2), (x_main + s * edge, x_main + s * (edge + 0.3)),
                    (2.5, 12), r=1.1)
    for _ in range(rng.integers(1, 3)):
        b.try_place(b.trash_can, (x_main - edge - 0.3, x_main + edge + 0.3), (2.5, 12), r=0.5)
    for _ in range(rng.integers(1, 4)):
        s = 1 if rng.random() < 0.5 else -1
        b.try_place(b.tree, (x_main + s * (edge + 1), x_main + s * (edge + 6)), (3, 15), r=1.0)
    for _ in range(rng.integers(0, 3)):
        b.try_place(b.bush, (-6, 6), (3, 14), r=0.8)
    for _ in range(rng.integers(0, 3)):
        b.try_place(b.person, (x_main - pw / 3, x_main + pw / 3), (3, 13), r=0.5)
    if rng.random() < 0.5:
        b.try_place(b.pole, (x_main + edge, x_main + edge + 0.2), (3, 12), r=0.2, light=True)
    if rng.random() < 0.3:  # a dog: horizontal capsule, a ground animal
        def dog(x, y):
            q = quat_mul(yaw_quat(rng.uniform(0, math.pi)), np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0]))
            return b.add("dog", "dog", "Ground Animal", [(CAPSULE, (x, y, 0.32), (0.16, 0.28), q)],
                         colour=b.colour(["brown", "black", "white"]), xy=(x, y), radius=0.45, target=True, moving=True)
        b.try_place(dog, (-3, 3), (3, 10), r=0.5)
