"""The generator's tasks need embodiment-specific routes (issue #4), checked with an independent oracle:
cost maps C_e from the rendered segmentation (data_pipeline.costmap) and the exact grid planner
(data_pipeline.grid_planner), not the generator's own target heuristic (tasks.splits_embodiments)."""

from __future__ import annotations

import numpy as np
import pytest

from data_pipeline import costmap as cm
from data_pipeline import generate as G
from data_pipeline import rrt_star as rs
from data_pipeline import scenes as S
from data_pipeline.grid_planner import grid_plan

RES = 128
CFG = S.SceneConfig(layouts=("street", "plaza"), generator="v1")  # the old generator's own claims (issue #4)
CFG2 = S.SceneConfig()  # v2 (issue 31)
EMB = ("human", "legged", "wheeled", "bicycle")


@pytest.fixture(scope="module")
def planned():
    base, meta = G.generate_samples(21, range(48), CFG, RES, chunk=8, train_resolution=16)
    cc = cm.load_cost_config()
    rcfg = rs.config_from_costs(cc, base=rs.FAST)
    out = []
    for j, m in enumerate(meta):
        maps = {e: cm.cost_map(base["seg"][j], e, cc) for e in EMB}
        plans = {e: grid_plan(maps[e], base["start_px"][j], base["goal_px"][j], config=rcfg) for e in EMB}
        out.append((dict(m, _seg=base["seg"][j]), maps, plans))
    return out


def _dist(pa, pb) -> float:
    """Mean waypoint distance of two grid traces in pixels at RES; inf where either has no path."""
    if not (pa.ok and pb.ok):
        return float("inf")
    return float(np.linalg.norm(pa.trace - pb.trace, axis=-1).mean() * RES / 2)


def test_street_bicycles_and_pedestrians_take_different_routes(planned):
    street = [(m, p) for m, _, p in planned if m["layout"] == "street"]
    assert len(street) >= 10
    d = [_dist(p["human"], p["bicycle"]) for _, p in street]
    frac = np.mean([4.0 < x < np.inf for x in d])
    assert frac >= 0.4, (frac, d)


def test_plaza_snow_and_sand_part_wheels_from_feet(planned):
    plaza = [(m, p) for m, _, p in planned if m["layout"] == "plaza" and "patch" in m["flags"]]
    assert len(plaza) >= 6
    d = [_dist(p["human"], p["wheeled"]) for _, p in plaza]
    frac = np.mean([4.0 < x < np.inf for x in d])
    assert frac >= 0.2, (frac, d)


def test_human_and_legged_differ_only_near_overridden_classes(planned):
    # docs/costmaps.md "Overrides": legged differs from human only on Curb, Sand, Snow and the people
    # classes (and their clearance); a cost-map difference farther than the clearance plus d_max / d_int
    # from such pixels would be a bug. (Equal maps give equal grid paths: the planner is deterministic.)
    cc = cm.load_cost_config()
    bh, th = cm.class_tables("human", cc)
    bl, tl = cm.class_tables("legged", cc)
    changed = np.nonzero((bh != bl) | (th != tl))[0]
    reach = (max(cc.params.d_max, cc.params.d_int) + max(r for _, r in cc.get("legged").inflate)) * RES / 256 + 1.5
    for m, maps, _ in planned:
        diff = maps["human"] != maps["legged"]
        if not diff.any():
            continue
        src = np.isin(m["_seg"], changed)
        assert src.any(), m["layout"]
        assert (cm.distance_to(src)[diff] <= reach).all(), m["layout"]
    assert any(not np.array_equal(maps["human"], maps["bicycle"]) for _, maps, _ in planned)


@pytest.fixture(scope="module")
def planned_v2():
    base, meta = G.generate_samples(23, range(32), CFG2, RES, chunk=8, train_resolution=16)
    cc = cm.load_cost_config()
    rcfg = rs.config_from_costs(cc, base=rs.FAST)
    out = []
    for j, m in enumerate(meta):
        maps = {e: cm.cost_map(base["seg"][j], e, cc) for e in EMB}
        out.append((m, {e: grid_plan(maps[e], base["start_px"][j], base["goal_px"][j], config=rcfg) for e in EMB}))
    return out


def test_v2_routes_part_by_embodiment(planned_v2):
    """Issue 31 on the exact grid planner (not the labeler): wheels and feet part in most v2 tasks, human
    and legged in a good share (people in gaps, crowds)."""
    hw = [_dist(p["human"], p["wheeled"]) for _, p in planned_v2]
    hl = [_dist(p["human"], p["legged"]) for _, p in planned_v2]
    assert np.mean([4.0 < x < np.inf for x in hw]) >= 0.4, hw
    assert np.mean([2.5 < x < np.inf for x in hl]) >= 0.2, hl
