"""The v2 scene generator (issue 31; `SceneConfig.generator = "v2"`, the default of `ctjax generate`).

Same scene representation, slot template and renderer as v1 (`data_pipeline.scenes`); what differs is
what the layouts build (docs/dataset.md, "Generator v2"): an obstacle band across the direct way low in
the image with one or two gaps, embodiment-split gaps (step vs ramp, snow, people standing in a gap), a
street crossed at a crosswalk (pedestrians) or down a driveway (bicycles), an indoor hall with a counter
row and threshold steps, targets big and near enough for the 64 x 64 input, a palette of distinct colours
and a planned description tier (`flags["plan"]`, checked by `data_pipeline.tasks2`). Every scene is a pure
function of (seed, index, attempt) through `numpy.random.default_rng([seed, index, attempt, 2])`.
"""

from __future__ import annotations

import math

import numpy as np

from data_pipeline import scenes as S
from data_pipeline.layouts.builder import Builder
from data_pipeline.layouts.indoor import indoor
from data_pipeline.layouts.outdoor import park, plaza
from data_pipeline.layouts.street import street

LAYOUT_FNS = {"street": street, "park": park, "plaza": plaza, "indoor": indoor}


def _lighting(rng, indoor_: bool):
    dusk = (not indoor_) and rng.random() < 0.12
    fog = float(rng.uniform(0.04, 0.08)) if (not indoor_ and not dusk and rng.random() < 0.08) else 0.0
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
        light, ambient = light * 0.5, ambient * 0.6
        sky = sky * 0.35 + np.array([0.2, 0.1, 0.05])
    if fog:
        sky[:] = sky.mean(0) * 0.3 + 0.6
    return ld / np.linalg.norm(ld), float(light), float(ambient), sky, bool(dusk), fog


def _mirror(b: Builder):
    """x -> -x for the whole scene (slots, ground, objects, flags with x in them)."""
    b.pos[1:, 0] *= -1
    b.quat[1:, 2:] *= -1
    b.ground = b.ground[:, ::-1].copy()
    for o in b.objects:
        o["xy"][0] = -o["xy"][0]
    cr = b.flags.get("crossing")
    if cr is not None:
        for g in cr["gaps"]:
            g["x"] = -g["x"]
    for k in ("crosswalk_x", "driveway_x"):
        if k in b.flags:
            b.flags[k] = (-b.flags[k][0], b.flags[k][1])
    if "crowd" in b.flags:
        xc, y, w, n = b.flags["crowd"]
        b.flags["crowd"] = (-xc, y, w, n)
    if "walls" in b.flags:
        lo, hi, yb = b.flags["walls"]
        b.flags["walls"] = (-hi, -lo, yb)
    b.flags["mirrored"] = True


def sample_scene(seed: int, index: int, cfg: S.SceneConfig = S.SceneConfig(), attempt: int = 0,
                 layout: str | None = None) -> S.Scene:
    """The v2 scene of (seed, index, attempt); `layout` forces one of scenes.LAYOUTS."""
    for name, v in (("seed", seed), ("index", index), ("attempt", attempt)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"sample_scene: {name} must be a non-negative int, got {v!r}")
    if layout is not None and layout not in S.LAYOUTS:
        raise ValueError(f"sample_scene: layout must be one of {S.LAYOUTS}, got {layout!r}")
    rng = np.random.default_rng([int(seed), int(index), int(attempt), 2])
    scene_seed = int(np.random.default_rng([int(seed), int(index)]).integers(0, 2**62))
    if layout is None:
        w = np.asarray(cfg.layout_weights if cfg.layout_weights is not None else [1.0] * len(cfg.layouts), float)
        layout = str(cfg.layouts[rng.choice(len(cfg.layouts), p=w / w.sum())])
    height = rng.uniform(1.0, 1.7)
    pitch = math.radians(rng.uniform(12.0, 26.0))
    fovy = math.radians(rng.uniform(50.0, 64.0))
    b = Builder(cfg, rng, height, pitch, fovy)
    for n, c in S.STUFF_RGB.items():
        b.class_rgb[S.L[n]] = np.clip(np.asarray(c) * rng.uniform(0.85, 1.12, 3), 0, 1)
    b.class_rgb[S.L["Bridge"]] = np.clip(np.array([0.55, 0.42, 0.3]) * rng.uniform(0.9, 1.1, 3), 0, 1)
    b.class_rgb[S.L["Fence"]] = np.array([0.35, 0.3, 0.25])
    LAYOUT_FNS[layout](b)
    ld, light, ambient, sky, dusk, fog = _lighting(rng, layout == "indoor")
    b.flags.update(dusk=dusk, fog=fog, generator="v2")
    if rng.random() < 0.5:
        _mirror(b)
    return S.Scene(
        seed=int(seed), index=int(index), attempt=int(attempt), scene_seed=scene_seed, layout=layout,
        geom_pos=b.pos.astype(np.float32), geom_quat=b.quat.astype(np.float32), geom_size=b.size.astype(np.float32),
        geom_rgb=b.rgb.astype(np.float32), geom_label=b.label.astype(np.int32), geom_inst=b.inst.astype(np.int32),
        geom_visible=b.visible.copy(), ground=b.ground, ground_origin=b.origin.astype(np.float32),
        ground_cell=float(cfg.cell), class_rgb=b.class_rgb.astype(np.float32), light_dir=ld.astype(np.float32),
        light=light, ambient=ambient, sky_rgb=np.clip(sky, 0, 1).astype(np.float32), fog=fog,
        cam_height=float(height), cam_pitch=float(pitch), cam_fovy=float(fovy), objects=b.objects, flags=b.flags)
