"""The v2 scene and task generator (issue 31): determinism, palette, goal rule, tiers, contract fields."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from data_pipeline import dataset as D
from data_pipeline import generate as G
from data_pipeline import layouts as LY
from data_pipeline import layouts_v1 as LY1
from data_pipeline import scenes as S
from data_pipeline import tasks2 as TK2
from data_pipeline.layouts import builder as LB

CFG = S.SceneConfig()


def test_v2_is_default_and_v1_stays_selectable():
    assert CFG.generator == "v2"
    gen = G.generator_config(10, 0, 64, 8, 64, CFG)
    assert gen["scene_config"]["generator"] == "v2"
    v1 = S.SceneConfig(generator="v1")
    a, b = G.sample_scene(4, 2, v1), LY1.sample_scene(4, 2, v1)  # v1 through the dispatcher = layouts_v1's
    np.testing.assert_array_equal(a.geom_pos, b.geom_pos)
    with pytest.raises(ValueError, match="generator"):
        S.SceneConfig(generator="v3")
    with pytest.raises(ValueError, match="tier_shares"):
        S.SceneConfig(tier_shares=(1.0, 0.0))


def test_scene_is_a_function_of_seed_index_attempt():
    a, b = LY.sample_scene(7, 3, CFG), LY.sample_scene(7, 3, CFG)
    for f in ("geom_pos", "geom_quat", "geom_size", "geom_rgb", "geom_label", "ground", "class_rgb"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert a.objects == b.objects and a.flags == b.flags
    assert not np.array_equal(a.geom_pos, LY.sample_scene(7, 4, CFG).geom_pos)
    assert not np.array_equal(a.geom_pos, LY.sample_scene(7, 3, CFG, attempt=1).geom_pos)


def test_every_layout_plans_a_target_and_crossing():
    for lay in S.LAYOUTS:
        for i in range(6):
            sc = LY.sample_scene(1, i, CFG, layout=lay)
            plan = sc.flags["plan"]
            assert plan["tier"] in S.TIERS
            insts = {o["inst"]: o for o in sc.objects}
            t = insts[plan["target"]]
            assert t["target"] and t["noun"]
            for d in plan["distractors"]:  # a twin carries the target's noun
                assert insts[d]["noun"] == t["noun"]
            others = [o for o in sc.objects if o["noun"] == t["noun"] and o["inst"] != t["inst"]]
            assert {o["inst"] for o in others} == set(plan["distractors"])  # no unplanned same-noun object
            if lay != "street":
                assert len(sc.flags["crossing"]["gaps"]) in (1, 2)


def test_palette_pairwise_distance_brute_force():
    """Every pair of colour words >= 0.45 apart over a grid of per-channel jitters (independent of the
    box-distance formula in palette_distance, which must not exceed the brute-force minimum)."""
    js = np.linspace(LB.JITTER[0], LB.JITTER[1], 5)
    grid = np.array(list(itertools.product(js, repeat=3)))  # [125, 3]
    for a, b in itertools.combinations(LB.PALETTE, 2):
        A = np.clip(np.asarray(LB.PALETTE[a]) * grid, 0, 1)
        B = np.clip(np.asarray(LB.PALETTE[b]) * grid, 0, 1)
        brute = np.sqrt(((A[:, None] - B[None]) ** 2).sum(-1)).min()
        assert brute >= LB.MIN_PALETTE_DISTANCE, (a, b, brute)
        assert LB.palette_distance(LB.PALETTE[a], LB.PALETTE[b]) <= brute + 1e-9
    assert LB.min_palette_distance() >= LB.MIN_PALETTE_DISTANCE


def _project(scene, R, p):
    """Independent pinhole: camera at (0, 0, h) looking along +y pitched down, square image."""
    c, s = math.cos(scene.cam_pitch), math.sin(scene.cam_pitch)
    d = np.asarray(p, float) - (0.0, 0.0, scene.cam_height)
    z = d[1] * c - d[2] * s  # forward
    yd = -d[1] * s - d[2] * c  # down
    f = 0.5 * R / math.tan(0.5 * scene.cam_fovy)
    return np.array([R / 2 + f * d[0] / z, R / 2 + f * yd / z]), z


@pytest.fixture(scope="module")
def samples():
    base, meta = G.generate_samples(11, range(6), CFG, 64)
    return base, meta, [G.sample_scene(11, i, CFG, attempt=m["attempt"]) for i, m in enumerate(meta)]


def test_goal_rule_tiers_and_contract_fields(samples):
    base, meta, scenes = samples
    R = 64
    for j, (m, sc) in enumerate(zip(meta, scenes)):
        assert m["generator"] == "v2"
        t = m["target"]
        assert t["tier"] in S.TIERS
        obj = next(o for o in sc.objects if o["inst"] == t["inst"])
        xy = np.asarray(obj["xy"])
        p = xy - xy / np.linalg.norm(xy) * (obj["radius"] + TK2.GOAL_OFFSET)
        uv, z = _project(sc, R, (p[0], p[1], 0.0))
        np.testing.assert_allclose(base["goal_px"][j], uv, atol=1e-3)
        r, c = int(uv[1]), int(uv[0])
        assert base["instance"][j][r, c] == 0 and abs(base["depth"][j][r, c] - z) <= 0.05 * z + 0.05
        k = m["candidates"].index(t["inst"])
        assert len(m["candidate_goals"]) == len(m["candidates"])
        np.testing.assert_allclose(m["candidate_goals"][k], base["goal_px"][j], atol=1e-4)
        cover = np.sum(base["instance"][j] == t["inst"])  # at 64 px the render is the model input
        assert cover >= TK2.MIN_COVER64
        words = {"colour": t["colour"], "side": ("left", "right"), "distance": ("nearest", "farthest"),
                 "relation": ("next to",), "noun": ()}[t["tier"]]
        desc = t["description"]
        assert t["noun"] in desc and (not words or any(w in desc for w in ([words] if isinstance(words, str) else words)))
        same = [o for o in sc.objects if o["noun"] == t["noun"] and o["inst"] in m["candidates"] and o["inst"] != t["inst"]]
        if t["tier"] == "noun":
            assert not same


def test_describe_tiers_on_hand_made_candidates():
    t = {"inst": 1, "noun": "mailbox", "colour": "red", "xy": [-1.0, 5.0], "radius": 0.4}
    d = {"inst": 2, "noun": "mailbox", "colour": "blue", "xy": [1.5, 9.0], "radius": 0.4}
    a = {"inst": 3, "noun": "tree", "colour": None, "xy": [-1.0, 6.2], "radius": 0.2}
    cx = {1: 10.0, 2: 50.0, 3: 12.0}
    rng = np.random.default_rng(0)
    assert TK2.describe("noun", t, [t, d, a], cx, 64, rng) is None
    assert TK2.describe("colour", t, [t, d, a], cx, 64, rng) == "the red mailbox"
    assert TK2.describe("side", t, [t, d, a], cx, 64, rng) == "the mailbox on the left"
    assert TK2.describe("distance", t, [t, d, a], cx, 64, rng) == "the nearest mailbox"
    assert TK2.describe("relation", t, [t, d, a], cx, 64, rng) == "the mailbox next to the tree"
    assert TK2.describe("noun", t, [t, a], cx, 64, rng) == "the mailbox"


def test_old_manifest_without_generator_field_resumes_as_v1(tmp_path):
    """A dataset made before the generator field (scene_config without generator / tier_shares) is a v1
    dataset: resuming it with generator v1 works, with v2 (the default) is refused naming the setting."""
    root = tmp_path / "d"
    v1 = S.SceneConfig(generator="v1")
    G.generate(root, 1, seed=0, resolution=48, shard_size=1, train_resolution=16, cfg=v1, progress=False)
    m = D.read_manifest(root)
    for k in ("generator", "tier_shares"):
        del m["generator"]["scene_config"][k]
    (root / D.MANIFEST).write_text(json.dumps(m))
    G.generate(root, 1, seed=0, resolution=48, shard_size=1, train_resolution=16, cfg=v1, progress=False)
    with pytest.raises(ValueError, match="scene_config"):
        G.generate(root, 1, seed=0, resolution=48, shard_size=1, train_resolution=16, cfg=CFG, progress=False)
