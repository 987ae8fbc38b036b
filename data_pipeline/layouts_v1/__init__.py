"""The v1 scene generator (`SceneConfig.generator = "v1"`, `ctjax generate --generator v1`).

Layouts force embodiment-specific choices (NaviTrace penalty table; docs/dataset.md), one module each: a
street (`street`: sidewalk, curb, curb cut, bike lane, road, crosswalk, parking; the camera often at the
curb or on the bike lane, snow banks along the road in winter), a park (`park`: foot paths through grass
with water, sand or snow, often a cycle path beside them), a plaza (`plaza`: a raised platform reached by
stairs or a ramp, usually a snow or sand band across the way with paving round it) and an indoor hall
with furniture (`indoor`). `builder.Builder` fills the slots of the template (`data_pipeline.scenes`);
v2 (`data_pipeline.layouts`) extends it. Every scene is a pure function of (seed, index[, attempt])
through `numpy.random.default_rng([seed, index, attempt])`; the draws happen in the order below.
"""

from __future__ import annotations

import math

import numpy as np

from data_pipeline.layouts_v1.builder import Builder
from data_pipeline.layouts_v1.indoor import indoor
from data_pipeline.layouts_v1.park import park
from data_pipeline.layouts_v1.plaza import plaza
from data_pipeline.layouts_v1.street import street
from data_pipeline.scenes import LAYOUTS, NUM_LABELS, STUFF_RGB, L, Scene, SceneConfig, near_ground_y

LAYOUT_FNS = {"street": street, "park": park, "plaza": plaza, "indoor": indoor}


def _class_colours(b: Builder, rng: np.random.Generator):
    """Albedo of the ground and structure classes this scene: the base colours jittered, the bike lane
    red or (half the time) green."""
    b.class_rgb = np.full((NUM_LABELS, 3), 0.5)
    for n, c in STUFF_RGB.items():
        b.class_rgb[L[n]] = np.clip(np.asarray(c) * rng.uniform(0.85, 1.12, 3), 0, 1)
    if rng.random() < 0.5:
        b.class_rgb[L["Bike Lane"]] = np.clip(np.array([0.25, 0.5, 0.3]) * rng.uniform(0.85, 1.12, 3), 0, 1)


def _lighting(rng: np.random.Generator, indoor_: bool):
    """(light direction (not normalised), light, ambient, sky [2,3], dusk, fog density)."""
    dusk = (not indoor_) and rng.random() < 0.12
    fog = float(rng.uniform(0.04, 0.09)) if (not indoor_ and not dusk and rng.random() < 0.08) else 0.0
    if indoor_:
        ld = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.6, -0.1), 1.0])
        light, ambient = rng.uniform(0.45, 0.6), rng.uniform(0.4, 0.5)
        sky = np.array([[0.85, 0.85, 0.85], [0.8, 0.8, 0.8]])
    else:
        az, el = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(25, 70))
        ld = np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
        light, ambient = rng.uniform(0.6, 0.8), rng.uniform(0.3, 0.42)
        sky = np.array([[0.75, 0.82, 0.92], [0.35, 0.55, 0.85]]) * rng.uniform(0.9, 1.1)
    if dusk:
        light, ambient = light * 0.45, ambient * 0.55
        sky = sky * 0.35 + np.array([0.2, 0.1, 0.05])
    if fog:
        sky[:] = sky.mean(0) * 0.3 + 0.6
    return ld, light, ambient, sky, dusk, fog


def _mirror(b: Builder):
    """x -> -x for the whole scene (slots, ground, objects, flags with x in them)."""
    b.pos[1:, 0] *= -1
    b.quat[1:, 2:] *= -1
    b.ground = b.ground[:, ::-1].copy()
    for o in b.objects:
        o["xy"][0] = -o["xy"][0]
    for k in ("curb_x",):
        if k in b.flags:
            b.flags[k] = tuple(sorted(-v for v in b.flags[k]))
    for k in ("stairs_x", "ramp_x"):
        if k in b.flags:
            b.flags[k] = -b.flags[k]
    if "platform" in b.flags:
        x0, x1, y0, y1, h = b.flags["platform"]
        b.flags["platform"] = (-x1, -x0, y0, y1, h)
    if "patch" in b.flags:
        x0, x1, y0, y1, lab = b.flags["patch"]
        b.flags["patch"] = (-x1, -x0, y0, y1, lab)
    if "walls" in b.flags:
        l, r, yb = b.flags["walls"]
        b.flags["walls"] = (-r, -l, yb)
    b.flags["mirrored"] = True


def sample_scene(seed: int, index: int, cfg: SceneConfig = SceneConfig(), attempt: int = 0,
                 layout: str | None = None) -> Scene:
    """The scene of (seed, index, attempt): layout, geometry, ground grid, lighting and camera.

    `layout` forces one of LAYOUTS (otherwise drawn with `cfg.layout_weights`).
    """
    for name, v in (("seed", seed), ("index", index), ("attempt", attempt)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"sample_scene: {name} must be a non-negative int, got {v!r}")
    if layout is not None and layout not in LAYOUTS:
        raise ValueError(f"sample_scene: layout must be one of {LAYOUTS}, got {layout!r}")
    rng = np.random.default_rng([int(seed), int(index), int(attempt)])
    scene_seed = int(np.random.default_rng([int(seed), int(index)]).integers(0, 2**62))
    if layout is None:
        w = np.asarray(cfg.layout_weights if cfg.layout_weights is not None else [1.0] * len(cfg.layouts), float)
        layout = str(cfg.layouts[rng.choice(len(cfg.layouts), p=w / w.sum())])
    b = Builder(cfg, rng)
    b.flags = {}
    _class_colours(b, rng)
    # camera: height of the carrying embodiment's sensor, pitch, field of view
    height = rng.uniform(0.45, 1.7)
    pitch = math.radians(rng.uniform(6.0, 24.0))
    fovy = math.radians(rng.uniform(55.0, 80.0))
    b.view_tan = math.tan(fovy / 2)
    b.y_near = near_ground_y(height, pitch, fovy)
    LAYOUT_FNS[layout](b)
    ld, light, ambient, sky, dusk, fog = _lighting(rng, layout == "indoor")
    b.flags.update(dusk=bool(dusk), fog=fog)
    if rng.random() < 0.5:  # mirror the scene left-right: x -> -x
        _mirror(b)
    return Scene(
        seed=int(seed), index=int(index), attempt=int(attempt), scene_seed=scene_seed, layout=layout,
        geom_pos=b.pos.astype(np.float32), geom_quat=b.quat.astype(np.float32), geom_size=b.size.astype(np.float32),
        geom_rgb=b.rgb.astype(np.float32), geom_label=b.label.astype(np.int32), geom_inst=b.inst.astype(np.int32),
        geom_visible=b.visible.copy(), ground=b.ground, ground_origin=b.origin.astype(np.float32),
        ground_cell=float(cfg.cell), class_rgb=b.class_rgb.astype(np.float32),
        light_dir=(ld / np.linalg.norm(ld)).astype(np.float32), light=float(light), ambient=float(ambient),
        sky_rgb=np.clip(sky, 0, 1).astype(np.float32), fog=fog, cam_height=float(height), cam_pitch=float(pitch),
        cam_fovy=float(fovy), objects=b.objects, flags=b.flags)
