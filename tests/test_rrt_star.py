"""CE-RRT* (Algorithm 1, eqs. 13-14) and the grid planner, against closed forms, brute force and invariants."""

from __future__ import annotations

import dataclasses
import heapq

import numpy as np
import pytest

from data_pipeline import rrt_edges as edges
from data_pipeline import rrt_star as rs
from data_pipeline import rrt_steps
from data_pipeline.grid_planner import grid_plan

CFG = dataclasses.replace(rs.PAPER, iterations=400, step=10.0, radius=20.0)


def _wall_map(h=48, w=48, gap=(30, 36), rows=(22, 26)):
    c = np.zeros((h, w), np.float32)
    c[rows[0]:rows[1], :] = 1.6
    c[rows[0]:rows[1], gap[0]:gap[1]] = 0.2
    return c


def _assert_collision_free(path, cmap, c_obs):
    """No edge of the path meets a blocked pixel (brute force over every blocked square, continuous)."""
    p = np.asarray(path, np.float64)
    hit = _segment_hits_squares(cmap >= c_obs, p[:-1, 0], p[:-1, 1], p[1:, 0], p[1:, 1])
    assert not hit.any() and (rs.pixel_lookup(cmap, p) < c_obs).all()


def test_free_map_is_nearly_straight():
    c = np.zeros((48, 48), np.float32)
    s, g = np.array([24.0, 47.5]), np.array([5.5, 3.25])
    r = rs.plan(c, s, g, seed=[0, 1], config=CFG)
    d = np.linalg.norm(g - s)
    assert r.status == rs.OK and r.ok
    assert d - 1e-6 <= r.cost <= 1.02 * d  # J = length on a zero-cost map; straight line is optimal
    np.testing.assert_allclose(r.path[0], s)
    np.testing.assert_allclose(r.path[-1], g)


def test_constant_cost_scales_length():
    """On a constant map C = c, J = length * (1 + eta c / C_max) exactly (eq. 14)."""
    c = np.full((40, 40), 0.5, np.float32)
    r = rs.plan(c, [3.5, 3.5], [36.5, 30.5], seed=3, config=CFG)
    length = np.linalg.norm(np.diff(r.path, axis=0), axis=1).sum()
    assert r.cost == pytest.approx(length * (1 + CFG.eta * 0.5 / CFG.c_max), rel=1e-9)


def test_path_cost_matches_loop():
    rng = np.random.default_rng([0, 7])
    c = rng.uniform(0, 2, (30, 20)).astype(np.float32)
    p = rng.uniform(0, [20, 30], (9, 2))
    want = 0.0
    for a, b in zip(p[:-1], p[1:]):
        want += np.hypot(*(b - a)) * (1 + 4.0 * float(c[int(b[1]), int(b[0])]) / 2.0)
    assert rs.path_cost(p, c, eta=4.0, c_max=2.0) == pytest.approx(want, rel=1e-12)


def test_wall_gap_valid_and_above_lower_bound():
    c = _wall_map()
    s, g = np.array([8.5, 46.5]), np.array([10.5, 3.5])
    r = rs.plan(c, s, g, seed=11, config=CFG)
    assert r.status == rs.OK
    _assert_collision_free(r.path, c, CFG.c_obs)
    # every path crosses the wall inside the gap: length >= min |s - q| + |q - p| + |p - g| over the gap edges
    xs = np.linspace(30, 36, 601)
    top = np.stack([xs, np.full_like(xs, 22.0)], 1)
    bot = np.stack([xs, np.full_like(xs, 26.0)], 1)
    lb = (np.linalg.norm(bot - s, axis=1)[:, None] + np.linalg.norm(bot[:, None] - top[None], axis=2)
          + np.linalg.norm(top - g, axis=1)[None, :]).min()
    length = np.linalg.norm(np.diff(r.path, axis=0), axis=1).sum()
    assert length >= lb - 1e-6 and r.cost >= length
    assert length <= 1.15 * lb  # and it found a reasonable route through the gap


def test_plan_alone_equals_plan_in_batch():
    rng = np.random.default_rng([5, 0])
    maps = np.stack([_wall_map(), np.zeros((48, 48), np.float32), rng.uniform(0, 0.9, (48, 48)).astype(np.float32)])
    starts = np.array([[8.5, 46.5], [24.0, 47.5], [40.0, 40.0]])
    goals = np.array([[10.5, 3.5], [3.0, 8.0], [2.5, 2.5]])
    seeds = [[1, 2], [3, 4], [5, 6]]
    cfg = dataclasses.replace(CFG, iterations=250)
    batch = rs.plan_batch(maps, starts, goals, seeds=seeds, config=cfg)
    for b in range(3):
        alone = rs.plan(maps[b], starts[b], goals[b], seed=seeds[b], config=cfg)
        np.testing.assert_array_equal(alone.path, batch[b].path)
        assert alone.cost == batch[b].cost and alone.iterations == batch[b].iterations
        np.testing.assert_array_equal(alone.trace, batch[b].trace)
    # batch order does not matter either
    rev = rs.plan_batch(maps[::-1], starts[::-1], goals[::-1], seeds=seeds[::-1], config=cfg)
    np.testing.assert_array_equal(rev[2].path, batch[0].path)


def test_seed_reproducible_and_matters():
    c = _wall_map()
    a = rs.plan(c, [8.5, 46.5], [10.5, 3.5], seed=[9, 9], config=CFG)
    b = rs.plan(c, [8.5, 46.5], [10.5, 3.5], seed=[9, 9], config=CFG)
    d = rs.plan(c, [8.5, 46.5], [10.5, 3.5], seed=[9, 10], config=CFG)
    np.testing.assert_array_equal(a.path, b.path)
    assert not (a.path.shape == d.path.shape and np.array_equal(a.path, d.path))


def test_snapping_start_and_goal_bruteforce():
    c = _wall_map()
    c[40:48, 0:14] = 1.8  # start region is an obstacle
    s = np.array([3.2, 45.7])
    g = np.array([33.0, 24.0])  # inside the gap pixels (0.2), not snapped
    r = rs.plan(c, s, g, seed=0, config=CFG)
    rows, cols = np.nonzero(c < CFG.c_obs)
    d = np.hypot(cols + 0.5 - s[0], rows + 0.5 - s[1])
    want = np.array([cols[d.argmin()] + 0.5, rows[d.argmin()] + 0.5])
    assert r.start_snapped and not r.goal_snapped and r.status == rs.START_SNAPPED
    np.testing.assert_allclose(r.start, want)
    np.testing.assert_allclose(r.path[0], want)
    g2 = np.array([5.0, 24.0])  # in the wall
    r2 = rs.plan(c, [8.5, 10.5], g2, seed=0, config=CFG)
    assert r2.goal_snapped and r2.status == rs.GOAL_SNAPPED
    assert rs.pixel_lookup(c, r2.path[-1:])[0] < CFG.c_obs


def test_no_path_and_no_free_space():
    c = np.zeros((40, 40), np.float32)
    c[10:30, 10:30] = 1.5
    c[14:26, 14:26] = 0.0  # enclosed pocket
    r = rs.plan(c, [20.0, 20.0], [2.5, 37.5], seed=0, config=dataclasses.replace(CFG, iterations=200))
    assert r.status == rs.NO_PATH and r.trace is None and r.cost == np.inf and len(r.path) == 0
    assert r.iterations == 200
    g = grid_plan(c, [20.0, 20.0], [2.5, 37.5], config=CFG)
    assert g.status == rs.NO_PATH and g.trace is None
    r = rs.plan(np.full((8, 8), 1.5, np.float32), [1.0, 1.0], [6.0, 6.0], seed=0, config=CFG)
    assert r.status == rs.NO_FREE_SPACE and r.trace is None


def test_trace_is_uniform_arc_length_resampling():
    c = _wall_map()
    r = rs.plan(c, [8.5, 46.5], [10.5, 3.5], seed=2, config=CFG)
    h, w = c.shape
    px = np.stack([(r.trace[:, 0] + 1) / 2 * w, (r.trace[:, 1] + 1) / 2 * h], 1)  # u = (x+1)/2*W
    dense = rs.densify(r.path, 0.01)
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    for k in range(CFG.num_points):
        target = dense[np.argmin(np.abs(s - k * s[-1] / (CFG.num_points - 1)))]
        np.testing.assert_allclose(px[k], target, atol=0.02)
    assert r.trace.shape == (8, 2) and r.trace.dtype == np.float32 and np.abs(r.trace).max() <= 1


def test_early_stop_uses_fewer_iterations():
    c = np.zeros((40, 40), np.float32)
    cfg = dataclasses.replace(CFG, iterations=2000, early_stop=50)
    r = rs.plan(c, [20.0, 39.5], [20.0, 2.5], seed=0, config=cfg)
    assert r.status == rs.OK and r.iterations < 2000
    assert r.cost == pytest.approx(37.0, rel=0.02)


def _heap_dijkstra(c, s, g, c_obs, eta, c_max):
    h, w = c.shape
    dist = {s: 0.0}
    pq = [(0.0, s)]
    while pq:
        d, (r, cc) = heapq.heappop(pq)
        if (r, cc) == g:
            return d
        if d > dist[(r, cc)]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, c2 = r + dr, cc + dc
                if (dr or dc) and 0 <= rr < h and 0 <= c2 < w and c[rr, c2] < c_obs:
                    nd = d + np.hypot(dr, dc) * (1 + eta * c[rr, c2] / c_max)
                    if nd < dist.get((rr, c2), np.inf):
                        dist[(rr, c2)] = nd
                        heapq.heappush(pq, (nd, (rr, c2)))
    return np.inf


def test_grid_planner_is_optimal_vs_heap_dijkstra():
    rng = np.random.default_rng([1, 2])
    c = rng.uniform(0, 1.3, (18, 22)).astype(np.float32)
    c[0, 0] = c[17, 21] = 0.0
    r = grid_plan(c, [0.5, 0.5], [21.5, 17.5], config=CFG)
    want = _heap_dijkstra(c.astype(np.float64), (0, 0), (17, 21), CFG.c_obs, CFG.eta, CFG.c_max)
    assert r.status == rs.OK
    assert r.cost == pytest.approx(want, rel=1e-9)
    _assert_collision_free(r.path[1:-1], c, CFG.c_obs)


def test_rrt_close_to_grid_optimum_on_free_map():
    """Any-angle RRT* beats the 8-connected grid on an empty map; the grid cost is the octile distance."""
    c = np.zeros((40, 40), np.float32)
    r = rs.plan(c, [20.0, 39.5], [3.5, 2.5], seed=0, config=CFG)
    g = grid_plan(c, [20.0, 39.5], [3.5, 2.5], config=CFG)
    assert r.cost <= g.cost * 1.01
    dr, dc = abs(39 - 2), abs(20 - 3)  # start pixel (39, 20), goal pixel (2, 3)
    octile = max(dr, dc) + (np.sqrt(2) - 1) * min(dr, dc)
    assert abs(g.cost - octile) <= 2 * np.sqrt(0.5)  # only the first/last segment differ (exact endpoints)


def test_bad_inputs():
    c = np.zeros((8, 8), np.float32)
    with pytest.raises(ValueError, match="starts"):
        rs.plan_batch(c[None], [[8.0, 1.0]], [[1.0, 1.0]], seeds=[0], config=CFG)
    with pytest.raises(ValueError, match="goals"):
        rs.plan_batch(c[None], [[1.0, 1.0]], [[np.nan, 1.0]], seeds=[0], config=CFG)
    with pytest.raises(ValueError, match="cost_maps"):
        rs.plan_batch(np.full((1, 8, 8), np.nan, np.float32), [[1.0, 1.0]], [[2.0, 2.0]], seeds=[0], config=CFG)
    with pytest.raises(ValueError, match="seeds"):
        rs.plan_batch(c[None], [[1.0, 1.0]], [[2.0, 2.0]], seeds=[0, 1], config=CFG)
    with pytest.raises(ValueError, match="radius"):
        rs.RRTConfig(step=30.0, radius=10.0)
    with pytest.raises(ValueError, match="p_goal"):
        rs.RRTConfig(p_goal=1.5)


@pytest.mark.parametrize("max_parent_checks", [0, 20])
def test_random_cost_maps_paths_are_valid(max_parent_checks):
    """Invariants on cost maps from real segmentations: collision free, right endpoints, J = eq. 13."""
    from data_pipeline import costmap as cm

    rng = np.random.default_rng([3, 3])
    names = ["Sidewalk", "Road", "Car", "Building", "Curb", "Sand", "Terrain"]
    maps, starts, goals = [], [], []
    for i in range(6):
        seg = np.full((48, 48), cm.CLASS_ID["Sidewalk"], np.uint8)
        rr, cc = np.mgrid[:48, :48]
        for _ in range(5):
            r0, c0, rad = rng.uniform(0, 48), rng.uniform(0, 48), rng.uniform(3, 9)
            seg[(rr - r0) ** 2 + (cc - c0) ** 2 < rad**2] = cm.CLASS_ID[names[rng.integers(len(names))]]
        maps.append(cm.cost_map(seg, i % 4))
        starts.append([24.0, 47.5])
        goals.append(rng.uniform(1, 47, 2))
    cfg = dataclasses.replace(CFG, iterations=300, early_stop=60, max_parent_checks=max_parent_checks)
    res = rs.plan_batch(np.stack(maps), np.array(starts), np.array(goals), seeds=list(range(6)), config=cfg)
    for i, r in enumerate(res):
        alone = rs.plan(maps[i], starts[i], goals[i], seed=i, config=cfg)  # early stop rows finish apart
        np.testing.assert_array_equal(alone.path, r.path)
        assert alone.iterations == r.iterations
        if r.ok:
            _assert_collision_free(r.path, maps[i], cfg.c_obs)
            np.testing.assert_allclose(r.path[0], r.start)
            np.testing.assert_allclose(r.path[-1], r.goal)
            assert r.cost == pytest.approx(rs.path_cost(r.path, maps[i], eta=cfg.eta, c_max=cfg.c_max))
        else:
            assert r.status in (rs.NO_PATH, rs.NO_FREE_SPACE)


def test_clearance_is_a_lower_bound_bruteforce():
    """rrt_edges.clearance: no point of a pixel is closer than its clearance to any blocked pixel (as a square)."""
    rng = np.random.default_rng([7, 1])
    blk = rng.random((2, 14, 17)) < 0.12
    blk[1] = False  # no obstacle at all
    cl = edges.clearance(blk)
    assert (cl[1] >= 1e8).all()
    rows, cols = np.nonzero(blk[0])
    pts = rng.uniform(0, [17, 14], (4000, 2))
    # distance from each point to the nearest blocked square [c, c+1) x [r, r+1)
    dx = np.maximum(np.maximum(cols[None] - pts[:, :1], pts[:, :1] - cols[None] - 1), 0)
    dy = np.maximum(np.maximum(rows[None] - pts[:, 1:], pts[:, 1:] - rows[None] - 1), 0)
    true = np.hypot(dx, dy).min(1)
    got = cl[0][pts[:, 1].astype(int), pts[:, 0].astype(int)]
    assert (got <= true + 1e-6).all()
    assert (got > 0).any()


def _segment_hits_squares(blk, x0, y0, x1, y1, grow=0.0):
    """Brute force, independent of the planner's traversal: for each segment, whether it meets any blocked pixel
    square [c - grow, c + 1 + grow] x [r - grow, r + 1 + grow] over a piece of positive length (Liang-Barsky
    clipping against every blocked square, float64), or starts in a blocked pixel. bool per segment."""
    rows, cols = np.nonzero(blk)
    out = blk[np.floor(y0).astype(int), np.floor(x0).astype(int)].copy()
    if rows.size == 0:
        return out
    p0 = np.stack([np.asarray(x0, np.float64), np.asarray(y0, np.float64)])
    d = np.stack([np.asarray(x1, np.float64), np.asarray(y1, np.float64)]) - p0
    lo_b = np.stack([cols, rows]).astype(np.float64) - grow
    for i in range(len(out)):
        tlo, thi = np.zeros(rows.size), np.ones(rows.size)
        for ax in (0, 1):
            lo, hi = lo_b[ax], lo_b[ax] + 1.0 + 2 * grow
            if d[ax, i] == 0.0:
                inside = (p0[ax, i] >= lo) & (p0[ax, i] <= hi)
                thi = np.where(inside, thi, -1.0)
            else:
                ta, tb = (lo - p0[ax, i]) / d[ax, i], (hi - p0[ax, i]) / d[ax, i]
                tlo, thi = np.maximum(tlo, np.minimum(ta, tb)), np.minimum(thi, np.maximum(ta, tb))
        out[i] |= bool((tlo < thi).any())
    return out


def _random_segments(rng, n, w, h, short_len=6.0):
    x0, x1 = (rng.uniform(0, w, n).astype(np.float32) for _ in range(2))
    y0, y1 = (rng.uniform(0, h, n).astype(np.float32) for _ in range(2))
    short = rng.random(n) < 0.5  # many short edges, as in the planner
    x1[short] = np.clip(x0[short] + rng.uniform(-short_len, short_len, short.sum()), 0, w - 1e-3).astype(np.float32)
    y1[short] = np.clip(y0[short] + rng.uniform(-short_len, short_len, short.sum()), 0, h - 1e-3).astype(np.float32)
    axis = rng.random(n) < 0.05  # axis-parallel edges (no crossings along one axis)
    x1[axis] = x0[axis]
    return x0, y0, x1, y1


def test_supercover_equals_bruteforce_continuous_check():
    """rrt_edges.supercover_free: blocked iff the exact segment meets a blocked pixel (brute force over every blocked
    square); disagreements only where the segment passes within 1e-6 px of a blocked square (corners: conservative)."""
    rng = np.random.default_rng([7, 5])
    b, h, w = 3, 23, 31
    blk = rng.random((b, h, w)) < 0.05
    blk[1, 5:15, 10:13] = True
    blk[2] = False
    cover = edges.cover_tables(blk)
    n = 1500
    plan = rng.integers(0, b, n)
    x0, y0, x1, y1 = _random_segments(rng, n, w, h)
    got = edges.supercover_free(cover, w, h, plan, x0, y0, x1, y1)
    want = np.ones(n, bool)
    near = np.zeros(n, bool)
    for p in range(b):
        s = plan == p
        want[s] = ~_segment_hits_squares(blk[p], x0[s], y0[s], x1[s], y1[s])
        near[s] = _segment_hits_squares(blk[p], x0[s], y0[s], x1[s], y1[s], grow=1e-6)
    assert not (got & ~want).any()  # never free when the segment meets a blocked pixel
    assert ((~got & want) <= near).all()  # stricter only within 1e-6 px of one
    assert (got == want).mean() > 0.999
    assert 0.1 < want.mean() < 0.9


def test_plans_do_not_slip_through_diagonal_walls():
    """A wall of pixels touching only at their corners (the diagonal r = c) with one gap: every plan goes through
    the gap, no edge meets a wall pixel (brute force). A checker sampling every 0.5 px lets edges cut the corners."""
    h = w = 48
    c = np.zeros((h, w), np.float32)
    idx = np.arange(w)
    c[idx, idx] = 1.5
    c[30:35, 30:35] = 0.0  # the gap
    k = 4
    starts = np.tile([[6.5, 40.5]], (k, 1))  # below the diagonal (r > c)
    goals = np.tile([[40.5, 6.5]], (k, 1))  # above it
    cfg = dataclasses.replace(CFG, iterations=500, step=12.0, radius=24.0)
    res = rs.plan_batch(np.repeat(c[None], k, 0), starts, goals, seeds=list(range(k)), config=cfg)
    assert sum(r.ok for r in res) >= k - 1
    for r in res:
        if r.ok:
            _assert_collision_free(r.path, c, cfg.c_obs)


def test_supercover_corner_cases():
    """Diagonals through pixel corners and edges 1e-5 px beside them: a pixel counts iff the segment passes through it
    (a sampled check at any spacing sees the same samples for both offsets)."""
    h = w = 8
    cover_of = lambda r, c: edges.cover_tables(np.pad(np.ones((1, 1), bool), ((r, h - r - 1), (c, w - c - 1)))[None])
    up = (np.float32([2.5]), np.float32([2.50001]), np.float32([5.5]), np.float32([5.50001]))  # y > x: just below
    dn = (np.float32([2.50001]), np.float32([2.5]), np.float32([5.50001]), np.float32([5.5]))  # the diagonal's corners
    pl = np.zeros(1, np.int64)
    # pixel (3, 2) = [2, 3) x [3, 4): the segment with y = x + 1e-5 passes through it near the corner (3, 3)
    assert not edges.supercover_free(cover_of(3, 2), w, h, pl, *up)[0]
    assert edges.supercover_free(cover_of(2, 3), w, h, pl, *up)[0]
    assert not edges.supercover_free(cover_of(2, 3), w, h, pl, *dn)[0]
    assert edges.supercover_free(cover_of(3, 2), w, h, pl, *dn)[0]
    # exactly through the corners: the pixels beside them count (conservative)
    ex = (np.float32([2.5]), np.float32([2.5]), np.float32([5.5]), np.float32([5.5]))
    assert not edges.supercover_free(cover_of(3, 2), w, h, pl, *ex)[0]
    assert not edges.supercover_free(cover_of(2, 3), w, h, pl, *ex)[0]
    assert edges.supercover_free(cover_of(1, 3), w, h, pl, *ex)[0]
    # end points and axis-parallel edges
    assert not edges.supercover_free(cover_of(4, 4), w, h, pl, *(np.float32([v]) for v in (4.2, 1.5, 4.2, 4.0)))[0]
    assert edges.supercover_free(cover_of(4, 4), w, h, pl, *(np.float32([v]) for v in (4.2, 1.5, 4.2, 3.999)))[0]
    assert not edges.supercover_free(cover_of(4, 4), w, h, pl, *(np.float32([v]) for v in (4.7, 4.5, 4.2, 4.6)))[0]


def test_edge_check_equals_supercover():
    """The clearance-certified, coarse-to-fine edge check (certificate first, after the first level or none, on padded
    maps) gives the supercover traversal's answer, except where a float32 coarse sample lands in a blocked pixel that
    the segment misses by < 1e-4 px (then blocked)."""
    rng = np.random.default_rng([7, 2])
    b, h, w = 3, 40, 52
    blk = rng.random((b, h, w)) < 0.03
    blk[1, 10:30, 20:24] = True
    blk[2] = False
    clear = edges.clearance(blk, pad=True).reshape(-1)
    np.testing.assert_array_equal(clear, edges.pad_last(edges.clearance(blk)).reshape(-1))
    rr, cc = np.minimum(np.arange(h + 1), h - 1), np.minimum(np.arange(w + 1), w - 1)
    np.testing.assert_array_equal(edges.pad_last(blk), blk[:, rr[:, None], cc[None, :]])  # a[min(r, H-1), min(c, W-1)]
    flatp = edges.pad_last(blk).reshape(-1)
    cover = edges.cover_tables(blk)
    n = 6000
    plan = rng.integers(0, b, n)
    x0, y0, x1, y1 = _random_segments(rng, n, w, h)
    want = edges.supercover_free(cover, w, h, plan, x0, y0, x1, y1)
    near = np.zeros(n, bool)
    for p in range(b):
        s = plan == p
        near[s] = _segment_hits_squares(blk[p], x0[s], y0[s], x1[s], y1[s], grow=1e-4)
    pbase = (plan * (h + 1) * (w + 1)).astype(np.int32)
    for k in (17, 129):
        tk = np.linspace(0.0, 1.0, k, dtype=np.float32)
        for cert in ("first", "after", "none"):
            for cv in (cover, None):
                got = edges.edges_free(flatp, clear, w, h, pbase, x0, y0, x1, y1, tk, cert, cv)
                assert not (got & ~want).any()
                assert ((~got & want) <= near).all() and (got == want).mean() > 0.999
            few = rng.random(n) < 0.002  # under the one-pass size
            got = edges.edges_free(flatp, clear, w, h, pbase[few], x0[few], y0[few], x1[few], y1[few], tk, cert, cover)
            np.testing.assert_array_equal(got, want[few])
    assert 0.05 < want.mean() < 0.95


def test_blocking_and_rounds_do_not_change_results(monkeypatch):
    """One plan per node block and tiny choose-parent rounds give the same plans as the defaults."""
    maps = np.stack([_wall_map(), np.zeros((48, 48), np.float32)])
    starts = np.array([[8.5, 46.5], [24.0, 47.5]])
    goals = np.array([[10.5, 3.5], [3.0, 8.0]])
    cfg = dataclasses.replace(CFG, iterations=300)
    ref = rs.plan_batch(maps, starts, goals, seeds=[1, 2], config=cfg)
    # the blocked-candidate filter of choose-parent is exact: an unreachable bound on the checks skips it
    unb = rs.plan_batch(maps, starts, goals, seeds=[1, 2], config=dataclasses.replace(cfg, max_parent_checks=10**6))
    for a, b in zip(ref, unb):
        np.testing.assert_array_equal(a.path, b.path)
    monkeypatch.setattr(rrt_steps, "_BLOCK", 1)
    monkeypatch.setattr(rrt_steps, "_ROUND0", 1)
    monkeypatch.setattr(rrt_steps, "_ROUNDF", 2)
    got = rs.plan_batch(maps, starts, goals, seeds=[1, 2], config=cfg)
    for a, b in zip(ref, got):
        np.testing.assert_array_equal(a.path, b.path)
        assert a.cost == b.cost


@pytest.mark.parametrize("mask", [True, False])
def test_radius_mask_mode_does_not_change_results(monkeypatch, mask):
    """The node pass with the radius mask (large maps) and without it (small maps: argmin outside the radius
    goes to the lazy search, rewire candidates outside it are dropped by the exact test) give the same plans."""
    maps = np.stack([_wall_map(), np.zeros((48, 48), np.float32)])
    starts = np.array([[8.5, 46.5], [24.0, 47.5]])
    goals = np.array([[10.5, 3.5], [3.0, 8.0]])
    cfg = dataclasses.replace(CFG, iterations=400, radius=20.0, step=8.0)  # radius well below the map size
    ref = rs.plan_batch(maps, starts, goals, seeds=[3, 4], config=cfg)
    monkeypatch.setattr(rrt_steps, "_MASK_PASS", mask)
    got = rs.plan_batch(maps, starts, goals, seeds=[3, 4], config=cfg)
    for a, b in zip(ref, got):
        np.testing.assert_array_equal(a.path, b.path)
        assert a.cost == b.cost
    assert all(r.ok for r in ref)


def test_skipping_connected_goal_samples_does_not_change_results(monkeypatch):
    """Skipping goal samples once the goal is a node (each plan then takes its next sample in the same lockstep
    step) gives the same plans as one sample per step, the plain Algorithm 1 schedule. Blocky random costs keep
    the paths improving until the end, so a wrongly skipped sample shows."""
    rng = np.random.default_rng([7, 3])
    maps = np.kron(rng.uniform(0, 0.95, (4, 8, 8)), np.ones((6, 6))).astype(np.float32)
    maps[0] = np.maximum(maps[0], _wall_map())
    starts = np.array([[8.5, 46.5], [24.0, 47.5], [40.5, 46.5], [3.5, 3.5]])
    goals = np.array([[10.5, 3.5], [3.0, 8.0], [30.5, 3.5], [44.5, 44.5]])
    cfg = dataclasses.replace(CFG, iterations=1500, p_goal=0.3)
    got = rs.plan_batch(maps, starts, goals, seeds=[5, 6, 7, 8], config=cfg)
    monkeypatch.setattr(rs, "_SKIP_CONNECTED_GOAL", False)
    ref = rs.plan_batch(maps, starts, goals, seeds=[5, 6, 7, 8], config=cfg)
    assert all(r.ok for r in ref)
    for a, b in zip(ref, got):
        np.testing.assert_array_equal(a.path, b.path)
        assert a.cost == b.cost and a.iterations == b.iterations == cfg.iterations


_REF_REV = "bd64114"  # the planner before issue 19's second round (= 20b51cb's)


def _planner_at(rev):
    """data_pipeline/rrt_star.py of commit ``rev`` as a module of its own (skips without that git history)."""
    import subprocess
    import sys
    import types
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    try:
        src = subprocess.run(["git", "-C", str(root), "show", f"{rev}:data_pipeline/rrt_star.py"],
                             capture_output=True, check=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip(f"git show {rev}:data_pipeline/rrt_star.py not available (a checkout without that history)")
    name = f"_rrt_star_{rev}"
    mod = types.ModuleType(name)
    sys.modules[name] = mod  # dataclasses look their module up
    exec(compile(src, f"{rev}:data_pipeline/rrt_star.py", "exec"), mod.__dict__)
    return mod


@pytest.mark.parametrize("bounded", [False, True])
def test_plans_equal_the_planner_before_issue19_round2(bounded):
    """The lazy choose-parent search that filters only the candidates cheaper than the first known-free one
    (issue 19, round 2) gives bitwise the plans of the version before it (from git history), on maps with many
    blocked cheapest candidates (blocky obstacles at 64 px, paper step and radius) and on the small test maps;
    ``bounded``: the bounded search (max_parent_checks > 0), whose path is unchanged."""
    old = _planner_at(_REF_REV)
    rng = np.random.default_rng([19, 2])
    maps = np.kron(rng.uniform(0.0, 1.4, (6, 8, 8)), np.ones((8, 8))).astype(np.float32)
    maps[:, 56:, 28:36] = 0.1  # start region free
    starts = np.tile([32.0, 63.5], (6, 1))
    goals = np.stack([rng.uniform(2, 62, 6), rng.uniform(1, 20, 6)], 1)
    extra = dict(max_parent_checks=8) if bounded else {}
    cfg = dataclasses.replace(rs.PAPER, iterations=1500, **extra)
    ocfg = old.RRTConfig(**dataclasses.asdict(cfg))
    got = rs.plan_batch(maps, starts, goals, seeds=range(6), config=cfg)
    ref = old.plan_batch(maps, starts, goals, seeds=range(6), config=ocfg)
    small = np.stack([_wall_map(), np.zeros((48, 48), np.float32)])
    s2, g2 = np.array([[8.5, 46.5], [24.0, 47.5]]), np.array([[10.5, 3.5], [3.0, 8.0]])
    c2 = dataclasses.replace(CFG, iterations=600, **extra)
    got += rs.plan_batch(small, s2, g2, seeds=[1, 2], config=c2)
    ref += old.plan_batch(small, s2, g2, seeds=[1, 2], config=old.RRTConfig(**dataclasses.asdict(c2)))
    assert sum(r.ok for r in ref) >= 4
    for a, b in zip(ref, got):
        np.testing.assert_array_equal(a.path, b.path)
        assert (a.cost == b.cost or (np.isinf(a.cost) and np.isinf(b.cost))) and a.status == b.status
        assert a.iterations == b.iterations


_PRE_SPLIT_REV = "3088fc3"  # the planner before it was split at the steps of Algorithm 1 (issue 28)


def _assert_same_plans(ref, got):
    for a, b in zip(ref, got, strict=True):
        np.testing.assert_array_equal(a.path, b.path)
        assert (a.cost == b.cost or (np.isinf(a.cost) and np.isinf(b.cost))) and a.status == b.status
        assert a.iterations == b.iterations and (a.trace is None) == (b.trace is None)
        if a.trace is not None:
            np.testing.assert_array_equal(a.trace, b.trace)
        np.testing.assert_array_equal(a.start, b.start)
        np.testing.assert_array_equal(a.goal, b.goal)


@pytest.mark.parametrize("variant", ["paper", "bounded", "early_stop"])
def test_plans_equal_the_planner_before_the_split(variant):
    """The planner split into rrt_star (driver), rrt_steps (Algorithm 1's steps over a Tree) and rrt_edges (edge
    checks) gives bitwise the plans of the one-module planner before (3088fc3, from git history): 24 tasks on
    blocky 64 px maps (no radius mask in the node pass; many blocked cheapest parents; starts and goals in
    obstacles, snapped) and 4 on 128 px maps (radius mask), exact, bounded and early-stopped choose-parent."""
    old = _planner_at(_PRE_SPLIT_REV)
    rng = np.random.default_rng([28, 5])
    extra = {"paper": {}, "bounded": dict(max_parent_checks=8), "early_stop": dict(early_stop=60)}[variant]
    snapped = 0
    for size, num, iters, top in ((64, 24, 500, 1.4), (128, 4, 500, 1.15)):
        maps = np.kron(rng.uniform(0.0, top, (num, 8, 8)), np.ones((size // 8, size // 8))).astype(np.float32)
        starts = np.stack([rng.uniform(0, size, num), rng.uniform(size * 0.6, size, num)], 1)
        goals = np.stack([rng.uniform(0, size, num), rng.uniform(0, size * 0.4, num)], 1)
        cfg = dataclasses.replace(rs.PAPER, iterations=iters, **extra)
        seeds = [[28, size, i] for i in range(num)]
        got = rs.plan_batch(maps, starts, goals, seeds=seeds, config=cfg)
        ref = old.plan_batch(maps, starts, goals, seeds=seeds, config=old.RRTConfig(**dataclasses.asdict(cfg)))
        assert sum(r.ok for r in ref) >= num // 2
        snapped += sum(r.start_snapped or r.goal_snapped for r in ref)
        _assert_same_plans(ref, got)
    assert snapped >= 1
