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
CFG = S.SceneConfig(layouts=("street", "plaza"))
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
        out.append((m, maps, plans))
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


def test_human_and_legged_share_every_cost_map(planned):
    # docs/dataset.md: NaviTrace's table gives human and legged the same costs on every class these scenes
    # use, so at most 5 of the 6 embodiment pairs can differ; the maps are built here from the segmentation.
    # (Equal maps then give equal grid paths by construction: the grid planner is deterministic.)
    for m, maps, _ in planned:
        np.testing.assert_array_equal(maps["human"], maps["legged"], err_msg=m["layout"])
    assert any(not np.array_equal(maps["human"], maps["bicycle"]) for _, maps, _ in planned)
