"""Navigation tasks for rendered scenes: target, goal pixel, start pixel, instruction, categories.

For each scene the visible target-able objects are the *candidates*; one is the target. Its goal pixel
is the ground contact in front of it (a point on its supporting surface just outside its footprint,
towards the camera, that the image shows unoccluded). The English instruction names the target with
the fewest words that single it out among the same-noun candidates (colour, side, distance, a relation
to another object, the platform or the far side of the street), wrapped in varied templates with a
truthful route prefix, so the words and not only the picture pick the goal. NaviTrace's scenario
categories are tagged from what the rendered image contains.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from data_pipeline import scenes as S

#: NaviTrace scenario category names, exactly as the benchmark spells them.
CATEGORIES = ("Accessibility", "Dynamic Obstacle", "Geometric Terrain", "Semantic Terrain", "Social Norms",
              "Stationary Obstacle", "Visibility")

_STATIC_KINDS = {"bench", "trash_can", "hydrant", "mailbox", "pole", "street_light", "tree", "bush", "car", "table",
                 "plant", "pillar", "counter", "bike_rack", "sign"}
_UNWALKABLE = (S.L["Terrain"],)
_UNPAVED = tuple(S.L[n] for n in ("Terrain", "Sand", "Snow"))
#: Ground classes whose cost differs between embodiments in a way that changes routes (NaviTrace penalties:
#: sand and snow cost wheels much more than feet; roads and bike lanes versus sidewalks for bicycles).
_SPLIT_GROUND = {S.L[n] for n in ("Sand", "Snow")}
_PAVED_FOOT = {S.L[n] for n in ("Sidewalk",)}
_PAVED_WHEEL = {S.L[n] for n in ("Road", "Bike Lane")}
#: Probability that a task prefers a target whose direct approach crosses such ground (the rest: any target).
P_SPLIT_TARGET = 0.8
_SOFT_OR_SPECIAL = {S.L[n] for n in ("Terrain", "Sand", "Snow", "Water", "Bike Lane", "Parking")}

_TEMPLATES = ("Navigate to {ref}.", "Go to {ref}.", "Walk to {ref}.", "Head to {ref}.", "Move to {ref}.",
              "Take me to {ref}.", "Get to {ref}.", "Find {ref} and stop there.", "Stop next to {ref}.",
              "Make your way to {ref}.")
_THEN = ("walk to {ref}.", "stop at {ref}.", "head for {ref}.", "continue to {ref}.", "make your way to {ref}.")


def start_pixel(resolution: int) -> np.ndarray:
    """Bottom centre of the image in [x, y] = [col, row] pixels: (R/2, R - 0.5)."""
    return np.array([resolution / 2, resolution - 0.5], np.float32)


def project(scene: S.Scene, resolution: int, pts_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points [N,3] to pixels [N,2] ([x, y] = [col, row]); also returns z-depth [N]."""
    T = S.camera_pose(scene.cam_height, scene.cam_pitch).astype(np.float64)
    K = S.intrinsics(scene.cam_fovy, resolution).astype(np.float64)
    pc = (np.asarray(pts_world, np.float64) - T[:3, 3]) @ T[:3, :3]  # R^T (p - t)
    z = pc[:, 2]
    uv = (pc @ K.T)[:, :2] / np.maximum(z[:, None], 1e-9)
    return uv, z


def _contact(scene, obj, seg, inst, depth, R):
    """Ground-contact goal pixel of `obj` or None: a point on its supporting surface just in front of it."""
    ox, oy = obj["xy"]
    away = np.array([-ox, -oy])
    n = np.linalg.norm(away)
    away = away / n if n > 1e-6 else np.array([0.0, -1.0])
    # first a contact on paved ground (every embodiment can stop there), then on walkable ground (not
    # grass, which no embodiment may enter), else anywhere on the ground
    for avoid in (_UNPAVED, _UNWALKABLE, ()):
        g = _contact_pass(scene, obj, seg, inst, depth, R, away, avoid)
        if g is not None:
            return g
    return None


def _contact_pass(scene, obj, seg, inst, depth, R, away, avoid):
    ox, oy = obj["xy"]
    for dist in (0.15, 0.3, 0.5, 0.8):
        for ang in (0.0, 0.5, -0.5, 1.0, -1.0):
            c, s = math.cos(ang), math.sin(ang)
            d = np.array([c * away[0] - s * away[1], s * away[0] + c * away[1]])
            p = np.array([[ox + d[0] * (obj["radius"] + dist), oy + d[1] * (obj["radius"] + dist), obj["base_z"]]])
            uv, z = project(scene, R, p)
            u, v = uv[0]
            if not (z[0] > 0.05 and 0.5 <= u <= R - 0.5 and 0.5 <= v <= R - 0.5):
                continue
            col, row = int(u), int(v)
            if inst[row, col] != obj["support"] or depth[row, col] <= 0:
                continue
            if obj["support"] == 0 and (seg[row, col] not in S.GROUND_LABELS or seg[row, col] == S.L["Water"]):
                continue
            if seg[row, col] in avoid:
                continue
            if abs(depth[row, col] - z[0]) > 0.05 * z[0] + 0.05:
                continue
            return np.array([u, v], np.float32)
    return None


def _visible(scene, inst, R):
    counts = np.bincount(inst.ravel(), minlength=len(scene.objects) + 1)
    min_px = max(4, int(0.0008 * R * R))
    return counts, min_px


def _describe(scene, target, cands, rng, info):
    """A referring expression that singles `target` out among `cands` (all visible candidates)."""
    same = [c for c in cands if c["noun"] == target["noun"] and c["inst"] != target["inst"]]
    noun = target["noun"]
    col = target.get("colour")
    opts: list[str] = []
    if not same:
        opts.append(f"the {noun}")
    if col and all(c.get("colour") != col for c in same):
        opts.append(f"the {col} {noun}")
    # image side among same-noun candidates
    cx = info[target["inst"]]["cx"]
    if same:
        others = [info[c["inst"]]["cx"] for c in same]
        gap = 0.1 * info["R"]
        if cx < min(others) - gap:
            opts.append(f"the {noun} on the left")
        if cx > max(others) + gap:
            opts.append(f"the {noun} on the right")
        dt = math.hypot(*target["xy"])
        do = [math.hypot(*c["xy"]) for c in same]
        if dt * 1.3 < min(do):
            opts.append(f"the nearest {noun}")
        if dt > 1.3 * max(do):
            opts.append(f"the farthest {noun}")
    # relation to a uniquely named anchor
    nouns = [c["noun"] for c in cands]
    for a in cands:
        if a["noun"] == noun or nouns.count(a["noun"]) != 1:
            continue
        for rel in ("behind", "in front of", "next to"):
            if _relation(target, a, rel) and not any(_relation(c, a, rel) for c in same):
                an = a["noun"] if not a.get("colour") or rng.random() < 0.5 else f"{a['colour']} {a['noun']}"
                opts.append(f"the {col + ' ' if col and rng.random() < 0.4 else ''}{noun} {rel} the {an}")
    if target.get("on_platform") and not any(c.get("on_platform") for c in same):
        opts.append(f"the {noun} on the platform")
    if info.get("across") is not None:
        ta = info["across"](target)
        if ta and not any(info["across"](c) for c in same):
            opts.append(f"the {noun} on the other side of the street")
    if not opts:
        return None
    return str(rng.choice(opts))


def _relation(o, a, rel) -> bool:
    """Spatial relation of object `o` to anchor `a`, seen from the camera at the origin."""
    po, pa = np.asarray(o["xy"]), np.asarray(a["xy"])
    ro, ra = np.linalg.norm(po), np.linalg.norm(pa)
    bo, ba = math.atan2(po[0], po[1]), math.atan2(pa[0], pa[1])
    gap = np.linalg.norm(po - pa) - o["radius"] - a["radius"]
    if rel == "behind":
        return ro > ra + 0.8 and abs(bo - ba) < math.radians(12)
    if rel == "in front of":
        return ro < ra - 0.8 and abs(bo - ba) < math.radians(12)
    if rel == "next to":
        return gap < 1.2
    raise ValueError(rel)


def _extent(t, size):
    if t == S.BOX:
        return np.asarray(size, np.float64)
    if t == S.SPHERE:
        return np.full(3, size[0], np.float64)
    if t == S.CAPSULE:
        return np.array([size[0], size[0], size[1] + size[0]], np.float64)
    return np.array([size[0], size[0], size[1]], np.float64)  # cylinder


def occluded_fraction(scene: S.Scene, obj: dict, inst: np.ndarray) -> float | None:
    """1 - (visible pixels of `obj`) / (pixels its projected bounding box would cover, x 0.7 fill).

    A rough occlusion measure (None when part of the object is behind the camera); near 0 for a
    fully visible object, near 1 for a mostly hidden one.
    """
    R = inst.shape[0]
    rects = []
    for g in obj["slots"]:
        t = scene_types(scene)[g]
        e = _extent(t, scene.geom_size[g])
        Rg = S.quat_to_mat(scene.geom_quat[g])
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
        uv, z = project(scene, R, scene.geom_pos[g] + (signs * e) @ Rg.T)
        if np.any(z <= 0.05):
            return None
        rects.append((np.clip(uv.min(0), 0, R), np.clip(uv.max(0), 0, R)))
    lo = np.min([r[0] for r in rects], 0)
    hi = np.max([r[1] for r in rects], 0)
    union = float(np.prod(np.maximum(hi - lo, 0)))
    parts = sum(float(np.prod(np.maximum(b - a, 0))) for a, b in rects)
    area = min(union, parts) * 0.7  # parts of one object (pole + board) cover little of their union
    if area < 4:
        return None
    vis = float(np.sum(inst == obj["inst"]))
    return float(np.clip(1.0 - vis / area, 0.0, 1.0))


def scene_types(scene: S.Scene) -> tuple[int, ...]:
    """Slot types of a scene (its SceneConfig is implied by the slot count and type-run layout)."""
    g = scene.geom_pos.shape[0]
    cfg = S.SceneConfig()
    if cfg.num_geoms != g:
        raise ValueError(f"scene has {g} slots; pass scenes of the default SceneConfig or set slot_types")
    return cfg.slot_types()


def categories(scene: S.Scene, seg: np.ndarray, inst: np.ndarray, target: dict | None,
               goal_px: np.ndarray | None = None) -> list[str]:
    """NaviTrace scenario categories present in a rendered scene (subset of CATEGORIES, in that order)."""
    R = seg.shape[0]
    n = seg.size
    frac = np.bincount(seg.ravel(), minlength=S.NUM_LABELS) / n
    counts, min_px = _visible(scene, inst, R)
    vis = [o for o in scene.objects if counts[o["inst"]] >= min_px]
    kinds = {o["kind"] for o in vis}
    tid = target["inst"] if target else -1
    out = set()
    if kinds & {"stairs", "ramp"} or frac[S.L["Curb Cut"]] > 0.002 or frac[S.L["Curb"]] > 0.005:
        out.add("Accessibility")
    if kinds & {"stairs", "ramp", "platform", "curb"}:
        out.add("Geometric Terrain")
    ground = [lab for lab in S.GROUND_LABELS if frac[lab] >= 0.03]
    if (len(ground) >= 2 and any(lab in _SOFT_OR_SPECIAL or lab == S.L["Road"] for lab in ground)) or \
            any(frac[lab] >= 0.02 for lab in _SOFT_OR_SPECIAL):
        out.add("Semantic Terrain")
    if any(o["moving"] and o["inst"] != tid for o in vis):
        out.add("Dynamic Obstacle")
    lower = inst[int(0.4 * R):]
    low_counts = np.bincount(lower.ravel(), minlength=len(scene.objects) + 1)
    if any(o["kind"] in _STATIC_KINDS and not o["moving"] and o["inst"] != tid and low_counts[o["inst"]] >= min_px
           for o in vis):
        out.add("Stationary Obstacle")
    persons = sum(1 for o in vis if o["label"] in (S.L["Person"], S.L["Bicyclist"]))
    if frac[S.L["Crosswalk - Plain"]] > 0.005 or frac[S.L["Bike Lane"]] > 0.01 or persons >= 2 or \
            (frac[S.L["Road"]] > 0.02 and frac[S.L["Sidewalk"]] > 0.02):
        out.add("Social Norms")
    small = target is not None and counts[tid] < 0.002 * n
    far = target is not None and math.hypot(*target["xy"]) > 12.0
    hidden = False
    if target is not None and "slots" in target:
        occ = occluded_fraction(scene, target, inst)
        hidden = occ is not None and occ > 0.5
    if scene.flags.get("dusk") or scene.flags.get("fog") or small or far or hidden:
        out.add("Visibility")
    return [c for c in CATEGORIES if c in out]


def _across_fn(scene):
    if scene.layout != "street" or "curb_x" not in scene.flags:
        return None
    a, b = scene.flags["curb_x"]
    far = a if abs(a) > abs(b) else b  # the near curb may lie on either side (camera on the bike lane)
    sgn = 1.0 if far > 0 else -1.0
    return lambda o: sgn * o["xy"][0] > abs(far)


def near_ground(scene: S.Scene) -> tuple[float, float]:
    """World (x, y) of the ground under the bottom centre pixel (the start)."""
    return 0.0, S.near_ground_y(scene.cam_height, scene.cam_pitch, scene.cam_fovy)


def ground_along(scene: S.Scene, xy, start=None, step: float = 0.125) -> list[int]:
    """Ground classes (scene.ground) at `step` spacing along the straight segment from `start` (default:
    the start's ground point) to `xy` (world metres)."""
    p0 = np.asarray(near_ground(scene) if start is None else start, float)
    p1 = np.asarray(xy, float)
    n = max(2, int(np.linalg.norm(p1 - p0) / step) + 1)
    pts = p0 + np.linspace(0.0, 1.0, n)[:, None] * (p1 - p0)
    T = scene.ground.shape[0]
    j = np.clip(np.floor((pts[:, 0] - scene.ground_origin[0]) / scene.ground_cell), 0, T - 1).astype(int)
    i = np.clip(np.floor((pts[:, 1] - scene.ground_origin[1]) / scene.ground_cell), 0, T - 1).astype(int)
    return [int(v) for v in scene.ground[i, j]]


def splits_embodiments(scene: S.Scene, obj: dict) -> bool:
    """Whether the direct approach to `obj` crosses ground that embodiments value differently: sand or
    snow, or both a sidewalk and a road / bike lane (street). A geometric heuristic of the generator,
    not a planner: whether routes actually part is measured by bench/embodiment_signal.py."""
    xy = np.asarray(obj["xy"], float)
    d = np.linalg.norm(xy)
    if d < 1e-6:
        return False
    end = xy - xy / d * (obj["radius"] + 0.2)
    along = ground_along(scene, end)
    cnt = {c: along.count(c) for c in set(along)}
    n_min = 4  # at least 0.5 m of it, not a grazed corner
    split = sum(cnt.get(c, 0) for c in _SPLIT_GROUND) >= n_min
    return split or (sum(cnt.get(c, 0) for c in _PAVED_FOOT) >= n_min and sum(cnt.get(c, 0) for c in _PAVED_WHEEL) >= n_min)


def _prefix(scene, target, goal_px, R, rng, across):
    opts = []
    u = goal_px[0] / R
    if u < 0.3:
        opts += ["Turn left, then", "Bear left and"]
    elif u > 0.7:
        opts += ["Turn right, then", "Bear right and"]
    else:
        opts += ["Go straight ahead and"]
    if across is not None and across(target):
        opts = ["Cross the street at the crosswalk, then" if "crosswalk" in scene.flags else "Cross the street, then"]
    elif scene.layout == "street":
        opts.append("Stay on the sidewalk and")
    if target.get("on_platform"):
        opts = ["Get up onto the platform, then", "Go up to the platform and"]
    elif scene.layout == "park":
        opts.append("Follow the path and")
    elif scene.layout == "indoor":
        opts.append("Walk through the hall and")
    return str(rng.choice(opts))


def make_task(scene: S.Scene, seg: np.ndarray, inst: np.ndarray, depth: np.ndarray,
              rng: np.random.Generator) -> dict[str, Any] | None:
    """The task of a rendered scene, or None when no visible candidate has a visible ground contact.

    Returns start_px, goal_px (f32[2], [x, y] pixels at the render resolution), instruction, categories,
    target (inst, kind, noun, colour, label, xy, description), candidates (instance ids).
    """
    R = seg.shape[0]
    if seg.shape != (R, R) or inst.shape != (R, R) or depth.shape != (R, R):
        raise ValueError(f"make_task: seg, instance, depth must be [R,R], got {seg.shape}, {inst.shape}, {depth.shape}")
    counts, min_px = _visible(scene, inst, R)
    cands = [o for o in scene.objects if o["target"] and counts[o["inst"]] >= min_px]
    info: dict[Any, Any] = {"R": R, "across": _across_fn(scene)}
    cols = np.broadcast_to(np.arange(R), (R, R))
    for o in cands:
        info[o["inst"]] = {"cx": float(cols[inst == o["inst"]].mean())}
    order = list(rng.permutation(len(cands)))
    if rng.random() < P_SPLIT_TARGET:  # targets reached across embodiment-specific ground first
        order.sort(key=lambda k: not splits_embodiments(scene, cands[k]))
    for k in order:
        t = cands[k]
        goal = _contact(scene, t, seg, inst, depth, R)
        if goal is None:
            continue
        ref = _describe(scene, t, cands, rng, info)
        if ref is None:
            continue
        if rng.random() < 0.45:
            instr = f"{_prefix(scene, t, goal, R, rng, info['across'])} {str(rng.choice(_THEN)).format(ref=ref)}"
        else:
            instr = str(rng.choice(_TEMPLATES)).format(ref=ref)
            instr = instr[0].upper() + instr[1:]
        cats = categories(scene, seg, inst, t, goal)  # t: the full object record (with slots)
        tgt = {k2: t.get(k2) for k2 in ("inst", "kind", "noun", "colour", "label", "label_name", "xy", "base_z")}
        tgt["description"] = ref
        return {"start_px": start_pixel(R), "goal_px": goal, "instruction": instr, "categories": cats,
                "target": tgt, "candidates": [int(c["inst"]) for c in cands]}
    return None
