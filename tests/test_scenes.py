"""Procedural scenes and tasks: reproducibility, label ids, layouts, top-down map, instructions."""

from __future__ import annotations

import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from data_pipeline import layouts_v1 as LY1
from data_pipeline import scenes as S
from data_pipeline import tasks as TK

CFG = S.SceneConfig()
REF = Path("/work/shared/reference/mapillary_vistas_id2label.json")


def test_label_ids_are_mapillary_vistas_ids():
    ref = REF if REF.exists() else Path(S.__file__).with_name("reference") / "mapillary_vistas_id2label.json"
    names = {int(k): v for k, v in json.loads(ref.read_text()).items()}
    assert S.ID2LABEL == names
    for n, i in S.L.items():
        assert names[i] == n
    for i in range(40):
        sc = LY1.sample_scene(3, i, CFG)
        used = set(sc.geom_label[sc.geom_visible][1:].tolist()) | set(np.unique(sc.ground).tolist())
        assert used <= set(names), used - set(names)
        assert set(np.unique(sc.ground).tolist()) <= set(S.GROUND_LABELS)


def test_scene_is_a_function_of_seed_index_attempt():
    a, b = LY1.sample_scene(5, 11, CFG), LY1.sample_scene(5, 11, CFG)
    for f in ("geom_pos", "geom_quat", "geom_size", "geom_rgb", "geom_label", "ground", "class_rgb"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert a.objects == b.objects and a.cam_pitch == b.cam_pitch
    c = LY1.sample_scene(5, 12, CFG)
    d = LY1.sample_scene(5, 11, CFG, attempt=1)
    assert not np.array_equal(a.geom_pos, c.geom_pos) and not np.array_equal(a.geom_pos, d.geom_pos)
    assert a.scene_seed == d.scene_seed != c.scene_seed  # split is stable across attempts


def test_bad_arguments_raise_named_errors():
    with pytest.raises(ValueError, match="index"):
        LY1.sample_scene(0, -1, CFG)
    with pytest.raises(ValueError, match="layout"):
        LY1.sample_scene(0, 0, CFG, layout="beach")
    with pytest.raises(ValueError, match="n_box"):
        S.SceneConfig(n_box=0)
    with pytest.raises(ValueError, match="layouts"):
        S.SceneConfig(layouts=("moon",))
    with pytest.raises(ValueError, match="label"):
        S.label_id("Stairs")


def _ground_names(sc):
    return {S.ID2LABEL[int(i)] for i in np.unique(sc.ground)}


def test_layouts_contain_what_forces_embodiment_choices():
    seen = {lay: {"ground": set(), "kinds": set()} for lay in S.LAYOUTS}
    for i in range(48):
        lay = S.LAYOUTS[i % 4]
        sc = LY1.sample_scene(9, i, CFG, layout=lay)
        seen[lay]["ground"] |= _ground_names(sc)
        seen[lay]["kinds"] |= {o["kind"] for o in sc.objects}
        assert sum(o["target"] for o in sc.objects) >= 2, "several candidate targets per scene"
    assert {"Road", "Sidewalk", "Bike Lane", "Crosswalk - Plain", "Curb Cut", "Parking"} <= seen["street"]["ground"]
    assert {"curb", "car", "building"} <= seen["street"]["kinds"]
    assert {"Terrain", "Water", "Sand", "Snow"} <= seen["park"]["ground"]
    assert {"stairs", "ramp", "platform", "slab"} <= seen["plaza"]["kinds"]
    assert {"wall", "table", "bench"} <= seen["indoor"]["kinds"]


def test_camera_pose_and_intrinsics_match_mujoco_camera():
    """Our OpenCV camera (cam_T_world, K) and the MJCF `ego` camera MuJoCo builds are the same camera."""
    sc = LY1.sample_scene(2, 4, CFG)
    m = mujoco.MjModel.from_xml_string(S.scene_xml(sc, CFG))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cam = m.camera("ego").id
    T = S.camera_pose(sc.cam_height, sc.cam_pitch)
    np.testing.assert_allclose(T[:3, 3], d.cam_xpos[cam], atol=1e-6)
    R_mj = d.cam_xmat[cam].reshape(3, 3)
    np.testing.assert_allclose(T[:3, :3], R_mj @ np.diag([1, -1, -1]), atol=1e-6)
    K = S.intrinsics(sc.cam_fovy, 100)
    assert abs(math.degrees(2 * math.atan(50 / K[1, 1])) - m.cam_fovy[cam]) < 1e-4


def test_topdown_matches_mujoco_rays_from_above():
    """Bird's-eye map vs MuJoCo mj_ray cast straight down at each cell's 3 x 3 sample points: the cell
    shows the class of the highest thing any sample hits (else the ground class at its centre), and
    that thing's top height; thin curbs and poles are never lost between cell centres."""
    agree = total = 0
    poles = 0
    for i in range(8):
        sc = LY1.sample_scene(4, i, CFG, layout=S.LAYOUTS[i % 4])
        keep = sc.geom_visible.copy()
        for o in sc.objects:  # overhangs (ceiling, tree crowns) are left out of the map by design
            if o["kind"] in ("ceiling", "tree", "dog"):
                keep[o["slots"]] = False
        sc2 = S.Scene(**{**sc.__dict__, "geom_visible": keep})
        td, th = S.topdown_maps(sc2, CFG)
        rounded = {g for o in sc.objects if o["kind"] in ("ramp", "person", "hydrant") for g in o["slots"]}
        m = mujoco.MjModel.from_xml_string(S.scene_xml(sc2, CFG))
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        Tn, c = sc.ground.shape[0], sc.ground_cell
        gid = np.zeros(1, np.int32)
        offs = (np.arange(3) + 0.5) / 3 * c
        for ii in range(0, Tn, 2):
            for jj in range(0, Tn, 2):
                best = (-1.0, 0)
                for a in offs:
                    for b in offs:
                        x, y = sc.ground_origin[0] + jj * c + a, sc.ground_origin[1] + ii * c + b
                        dist = mujoco.mj_ray(m, d, np.array([x, y, 50.0]), np.array([0, 0, -1.0]), None, 1, -1, gid)
                        slot = int(m.geom(gid[0]).name[1:])
                        if slot != 0 and 50.0 - dist > best[0]:
                            best = (50.0 - dist, slot)
                slot = best[1]
                want = sc.ground[ii, jj] if slot == 0 else sc.geom_label[slot]
                ok = td[ii, jj] == want
                poles += int(slot != 0 and sc.geom_label[slot] in (S.L["Pole"], S.L["Street Light"]))
                if ok and slot != 0 and slot not in rounded:  # boxes / cylinders: the hit is the top
                    ok = abs(th[ii, jj] - best[0]) < 1e-3
                agree += int(ok)
                total += 1
    assert agree / total > 0.99, agree / total


def test_topdown_never_loses_thin_poles_and_curbs():
    n = 0
    for i in range(24):
        sc = LY1.sample_scene(8, i, CFG, layout="street" if i % 2 else "plaza")
        td, _ = S.topdown_maps(sc, CFG)
        for o in sc.objects:
            if o["kind"] in ("pole", "street_light", "curb"):
                x, y = sc.geom_pos[o["slots"][0]][:2]
                j = int((x - sc.ground_origin[0]) // sc.ground_cell)
                k = int((y - sc.ground_origin[1]) // sc.ground_cell)
                if 0 <= j < td.shape[1] and 0 <= k < td.shape[0]:
                    assert td[k, j] == o["label"], (o["kind"], i)
                    n += 1
    assert n >= 20


def test_tasks_goal_on_visible_ground_and_words_pick_the_target():
    """Rendered tasks: goal inside the image on the target's supporting surface near the target; the
    referring expression's words match the target and no other visible candidate."""
    from data_pipeline import render as RD

    sc = [LY1.sample_scene(7, i, CFG, layout=S.LAYOUTS[i % 4]) for i in range(8)]
    out = RD.render(S.stack(sc), 32, CFG, chunk=8)
    n_ok = 0
    for k, scene in enumerate(sc):
        task = TK.make_task(scene, out["seg"][k], out["instance"][k], out["depth"][k], np.random.default_rng(k))
        if task is None:
            continue
        n_ok += 1
        u, v = task["goal_px"]
        assert 0 <= u < 32 and 0 <= v < 32
        tgt = next(o for o in scene.objects if o["inst"] == task["target"]["inst"])
        assert out["instance"][k][int(v), int(u)] == tgt["support"]
        # lift the goal pixel to the support plane with K and cam_T_world: it lies next to the target
        K = S.intrinsics(scene.cam_fovy, 32).astype(np.float64)
        T = S.camera_pose(scene.cam_height, scene.cam_pitch).astype(np.float64)
        ray = T[:3, :3] @ np.linalg.solve(K, [u, v, 1.0])
        p = T[:3, 3] + ray * (tgt["base_z"] - T[2, 3]) / ray[2]
        assert np.hypot(p[0] - tgt["xy"][0], p[1] - tgt["xy"][1]) < tgt["radius"] + 1.0
        desc = task["target"]["description"]
        assert tgt["noun"] in desc and desc in task["instruction"]
        words = desc.split()
        others = [scene.objects[c - 1] for c in task["candidates"] if c != tgt["inst"]]
        same = [o for o in others if o["noun"] == tgt["noun"]]
        if desc == f"the {tgt['noun']}":
            assert not same
        if len(words) >= 3 and words[1] in S.COLOURS and desc == f"the {words[1]} {tgt['noun']}":
            assert words[1] == tgt["colour"] and all(o["colour"] != tgt["colour"] for o in same)
        assert set(task["categories"]) <= set(TK.CATEGORIES)
        np.testing.assert_allclose(task["start_px"], [16, 31.5])
    assert n_ok >= 6


def test_occlusion_estimate_against_rendering_the_object_alone():
    """Visibility's occlusion measure vs the truth from re-rendering each candidate with nothing else."""
    import dataclasses

    from data_pipeline import render as RD

    res = 32
    sc = [LY1.sample_scene(11, i, CFG, layout=S.LAYOUTS[i % 4]) for i in range(8)]
    full = RD.render(S.stack(sc), res, CFG, chunk=8)
    alone, keys = [], []
    for k, scene in enumerate(sc):
        for o in scene.objects:
            if o["target"] and np.sum(full["instance"][k] == o["inst"]) >= 3:
                vis = np.zeros_like(scene.geom_visible)
                vis[0] = True
                vis[o["slots"]] = True
                alone.append(dataclasses.replace(scene, geom_visible=vis))
                keys.append((k, o))
    out = RD.render(S.stack(alone), res, CFG, chunk=8)
    decided = agree = 0
    for j, (k, o) in enumerate(keys):
        n_alone = np.sum(out["instance"][j] == o["inst"])
        true_occ = 1 - np.sum(full["instance"][k] == o["inst"]) / max(n_alone, 1)
        est = TK.occluded_fraction(sc[k], o, full["instance"][k])
        if est is None or n_alone < 8 or 0.1 < true_occ < 0.8:
            continue
        decided += 1
        agree += int((est > 0.5) == (true_occ >= 0.8))
    assert decided >= 10 and agree / decided >= 0.85, (agree, decided)
