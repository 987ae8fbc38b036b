"""Closed-loop execution and SR/SPL/STT: projection round trips, a pure-Python Dijkstra oracle for the grid
planner, closed-form corridor runs, blocked paths, and the paper's formulas against hand computation."""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest

from ctjax.eval import closed_loop as cl
from data_pipeline import grid_planner as gp

FREE, WALL = 11, 6  # Pedestrian Area (penalty 0), Wall (1000)


def look_at_pose(eye, target):
    """Camera-to-world pose of an OpenCV camera (x right, y down, z forward) at eye looking at target."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def project(points_w, K, T):
    Xc = (points_w - T[:3, 3]) @ T[:3, :3]  # R^T (X - t)
    uv = Xc @ K.T
    return uv[:, :2] / uv[:, 2:3], Xc[:, 2]


K = np.array([[128.0, 0, 128.0], [0, 128.0, 128.0], [0, 0, 1]])
T = look_at_pose([0.5, 0.0, 1.2], [4.0, 0.0, 0.0])


def corridor_scene(blocked=False, width_cells=10):
    topdown = np.full((40, 120), WALL, np.uint8)  # 0.1 m cells, y in [-2, 2), x in [0, 12)
    topdown[20 - width_cells // 2 : 20 + width_cells // 2, :] = FREE
    if blocked:
        topdown[:, 60:62] = WALL  # a wall across the corridor at x = 6 m
    return {"cam_K": K, "cam_T_world": T, "topdown": topdown, "topdown_origin": np.array([0.0, -2.0]),
            "topdown_cell": 0.1, "goal_world": np.array([10.0, 0.0])}


# ---------------------------------------------------------------- lifting


def test_lift_inverts_projection_of_ground_points():
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(1.5, 12, 20), rng.uniform(-3, 3, 20), np.zeros(20)])
    uv, _ = project(pts, K, T)
    xy, ok = cl.lift_pixels(uv, K, T)
    assert ok.all()
    np.testing.assert_allclose(xy, pts[:, :2], atol=1e-9)


def test_lift_uses_depth_where_ground_is_hidden():
    box = np.array([[3.0, 0.2, 0.5]])  # a point on an obstacle face, above the ground
    uv, zc = project(box, K, T)
    depth = np.full((256, 256), 100.0)
    r, c = int(uv[0, 1]), int(uv[0, 0])
    depth[r, c] = zc[0]
    xy, ok = cl.lift_pixels(uv, K, T, depth=depth)
    assert ok[0]
    # the depth point is off by at most the half-pixel sampling of the depth map; far from the ground hit
    np.testing.assert_allclose(xy[0], box[0, :2], atol=1e-9)
    ground, _ = cl.lift_pixels(uv, K, T)
    assert np.linalg.norm(ground[0] - box[0, :2]) > 0.5


def test_pixel_above_horizon_invalid_without_depth():
    sky = np.array([[128.0, 2.0]])  # near the top of the image, camera pitched down only ~19 degrees
    _, ok = cl.lift_pixels(sky, K, T)
    assert not ok[0]


def test_mujoco_convention_matches_opencv_after_axis_flip():
    uv = np.array([[100.0, 200.0], [128.0, 250.0]])
    T_gl = T.copy()
    T_gl[:3, 1] *= -1  # y up
    T_gl[:3, 2] *= -1  # looking along -z
    a, _ = cl.lift_pixels(uv, K, T)
    b, _ = cl.lift_pixels(uv, K, T_gl, convention="mujoco")
    np.testing.assert_allclose(a, b, atol=1e-9)
    assert cl.camera_ground_pose(T) == pytest.approx(cl.camera_ground_pose(T_gl, "mujoco"))


def test_bad_camera_raises_naming_field():
    with pytest.raises(ValueError, match="cam_T_world"):
        cl.lift_pixels(np.zeros((1, 2)), K, np.linalg.inv(T))  # world-to-camera given by mistake
    with pytest.raises(ValueError, match="cam_K"):
        cl.lift_pixels(np.zeros((1, 2)), np.zeros((3, 3)), T)


# ---------------------------------------------------------------- grid planner vs Dijkstra oracle


def dijkstra(free, start):
    h, w = free.shape
    dist = np.full((h, w), np.inf)
    if not free[start]:
        return dist
    dist[start] = 0.0
    heap = [(0.0, start)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if d > dist[r, c]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr or dc) and 0 <= rr < h and 0 <= cc < w and free[rr, cc]:
                    nd = d + math.hypot(dr, dc)
                    if nd < dist[rr, cc]:
                        dist[rr, cc] = nd
                        heapq.heappush(heap, (nd, (rr, cc)))
    return dist


def test_grid_distances_match_dijkstra():
    rng = np.random.default_rng(1)
    for _ in range(4):
        free = rng.random((17, 23)) > 0.3
        free[8, 11] = True
        np.testing.assert_allclose(cl.grid_distances(free, (8, 11)), dijkstra(free, (8, 11)), atol=1e-9)


def test_grid_path_is_connected_and_optimal():
    rng = np.random.default_rng(2)
    free = rng.random((20, 20)) > 0.25
    free[0, 0] = free[19, 19] = True
    d = dijkstra(free, (0, 0))
    path = cl.grid_path(free, (0, 0), (19, 19))
    if not np.isfinite(d[19, 19]):
        assert path is None
        return
    steps = np.abs(np.diff(path, axis=0))
    assert (steps.max(1) == 1).all() and free[path[:, 0], path[:, 1]].all()
    assert np.hypot(steps[:, 0], steps[:, 1]).sum() == pytest.approx(d[19, 19])


def test_grid_planner_on_a_boolean_grid_matches_dijkstra_and_refuses_a_blocked_source():
    # the one grid planner (data_pipeline.grid_planner) on free_cost_map: plain 8-connected lengths, and the
    # traced-back path costs exactly its distance
    rng = np.random.default_rng(4)
    free = rng.random((15, 19)) > 0.3
    free[7, 9] = True
    dist, pred = gp.shortest_paths(gp.free_cost_map(free), (7, 9), **gp.FREE_GRID)
    np.testing.assert_allclose(dist, dijkstra(free, (7, 9)), atol=1e-9)
    for goal in zip(*np.nonzero(np.isfinite(dist))):
        cells = gp.trace_back(pred, goal)
        assert tuple(cells[0]) == (7, 9) and tuple(cells[-1]) == tuple(goal)
        assert np.hypot(*np.diff(cells, axis=0).T).sum() == pytest.approx(dist[goal], abs=1e-9)
    blocked = tuple(np.argwhere(~free)[0])
    with pytest.raises(ValueError, match="source_rc"):
        gp.shortest_paths(gp.free_cost_map(free), blocked, **gp.FREE_GRID)


def test_reference_is_any_angle_in_open_field():
    # an 8-connected grid path at 22.5 degrees is ~8% longer than the straight line; the string-pulled
    # reference is the straight line to the goal disc
    free = np.ones((80, 80), bool)
    start, goal = np.array([0.55, 0.55]), np.array([0.55 + 6 * math.cos(0.3927), 0.55 + 6 * math.sin(0.3927)])
    L = cl.reference_length(free, start, goal, 0.5, np.zeros(2), 0.1)
    assert L == pytest.approx(6.0 - 0.5, abs=0.05)
    grid = cl.grid_distances(free, (5, 5))[tuple(cl.world_to_cell(goal, np.zeros(2), 0.1))] * 0.1
    assert grid > 1.05 * 6.0  # what a plain grid length would have said


def test_reference_goes_around_a_wall_through_the_gap():
    free = np.ones((60, 60), bool)
    free[30, :50] = False  # wall along y = 3.0..3.1 m, gap at x >= 5 m
    start, goal = np.array([1.05, 1.05]), np.array([1.05, 5.05])
    path = cl.reference_path(free, start, goal, 0.3, np.zeros(2), 0.1)
    L = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    # lower bound: via the gap's corner (5.0, 3.0..3.1), minus the disc; upper bound: plus a cell of slack
    via = math.dist(start, (5.0, 3.0)) + 0.1 + math.dist((5.0, 3.1), goal) - 0.3
    assert via - 0.05 <= L <= via + 0.3
    assert (path[:, 0].max() >= 5.0) and not any(
        cl._segment_blocked(free, a, b, np.zeros(2), 0.1) for a, b in zip(path[:-1], path[1:]))


def test_traversability_fallback_from_penalty_table():
    lut_h = cl.traversable_labels("human", source="penalty")
    lut_w = cl.traversable_labels("wheeled", source="penalty")
    assert lut_h[FREE] and not lut_h[WALL] and not lut_h[200]
    assert lut_h[28] and not lut_w[28]  # snow: penalty 150 for humans, 800 for wheeled robots
    assert lut_h[2] and not cl.traversable_labels("human", source="penalty")[4]  # curb 200 yes, guard rail 600 no
    with pytest.raises(ValueError, match="source"):
        cl.traversable_labels(0, source="nope")
    grid = cl.traversable_grid(np.array([[FREE, WALL], [300, -1]]), "human")
    np.testing.assert_array_equal(grid, [[True, False], [False, False]])


# ---------------------------------------------------------------- rollouts


def test_straight_corridor_closed_form():
    scene = corridor_scene()
    goal = scene["goal_world"]
    wps_w = np.column_stack([np.linspace(2, 10, 8), np.zeros(8), np.zeros(8)])
    uv, _ = project(wps_w, K, T)
    trials = cl.run_trials(uv, scene, "legged", n_trials=1)
    t = trials[0]
    assert t.success and t.outcome == "goal"
    x0 = 0.5
    r = cl.ControllerConfig().goal_radius
    v, dt = cl.DYNAMICS["legged"].max_speed, cl.ControllerConfig().dt
    # straight at full speed from x0 until within r of the goal: L = v*dt*ceil((D - r)/(v dt))
    steps = math.ceil((goal[0] - x0 - r) / (v * dt) - 1e-9)
    assert t.path_length == pytest.approx(steps * v * dt)
    assert t.time == pytest.approx(steps * dt)
    # reference by hand: straight from the start to where the corridor axis enters the goal disc,
    # D - r - x0 (the grid's target cell centre is 0.05 m off the axis: a 2 mm slack)
    assert t.ref_length == pytest.approx(goal[0] - r - x0, abs=2e-3)
    m = cl.metrics(trials)
    assert m["SR"] == 1.0 and m["outcomes"]["goal"] == 1.0 and sum(m["outcomes"].values()) == 1.0
    assert m["SPL"] == pytest.approx(t.ref_length / t.path_length)
    assert m["STT"] == pytest.approx((t.ref_length / v) / t.time)
    assert m["STT"] == pytest.approx(m["SPL"])  # constant full speed: time ratio equals length ratio


def test_blocked_corridor_fails_with_zero_metrics():
    scene = corridor_scene(blocked=True)
    uv, _ = project(np.column_stack([np.linspace(2, 10, 8), np.zeros(8), np.zeros(8)]), K, T)
    trials = cl.run_trials(uv, scene, "human", n_trials=3)
    assert all(not t.success for t in trials)
    assert {t.outcome for t in trials} <= {"no_reference", "collision"}
    m = cl.metrics(trials)
    assert {k: m[k] for k in ("SR", "SPL", "STT", "trials")} == {"SR": 0.0, "SPL": 0.0, "STT": 0.0, "trials": 3}
    counts = {o: sum(t.outcome == o for t in trials) for o in cl.OUTCOMES}  # the fractions, counted again
    assert m["outcomes"] == {o: counts[o] / 3 for o in cl.OUTCOMES} and m["outcomes"]["goal"] == 0.0


def test_trace_into_wall_is_a_collision():
    scene = corridor_scene()
    uv, _ = project(np.array([[2.0, 0.0, 0.0], [4.0, 1.5, 0.0], [10.0, 0.0, 0.0]]), K, T)
    t = cl.run_trials(uv, scene, "wheeled", n_trials=1)[0]
    assert not t.success and t.outcome == "collision"
    x, y = t.path[-1, :2]
    assert abs(y) <= 0.5 + 1e-9  # stopped before entering the wall (the last pose is still free)


def test_perturbed_starts_are_seeded_and_differ():
    scene = corridor_scene(width_cells=20)
    uv, _ = project(np.column_stack([np.linspace(2, 10, 8), np.zeros(8), np.zeros(8)]), K, T)
    a = cl.run_trials(uv, scene, "human", n_trials=3, seed=5)
    b = cl.run_trials(uv, scene, "human", n_trials=3, seed=5)
    assert [t.path_length for t in a] == [t.path_length for t in b]
    starts = {tuple(np.round(t.path[0], 6)) for t in a}
    assert len(starts) == 3


# ---------------------------------------------------------------- formulas


def test_sr_spl_stt_by_hand():
    trials = [
        cl.Trial(True, "goal", path_length=10.0, time=8.0, ref_length=8.0, ref_time=4.0),
        cl.Trial(False, "collision", path_length=3.0, time=2.0, ref_length=5.0, ref_time=5.0),
        cl.Trial(True, "goal", path_length=4.0, time=5.0, ref_length=4.0, ref_time=4.0),
        cl.Trial(False, "timeout", path_length=30.0, time=60.0, ref_length=9.0, ref_time=9.0),
    ]
    assert cl.success_rate(trials) == 0.5
    assert cl.spl(trials) == pytest.approx((8 / 10 + 0 + 4 / 4 + 0) / 4)
    assert cl.stt(trials) == pytest.approx((4 / 8 + 0 + 4 / 5 + 0) / 4)
    assert math.isnan(cl.spl([]))


def test_evaluate_closed_loop_table_shape_and_errors():
    scene = corridor_scene()
    uv, _ = project(np.column_stack([np.linspace(2, 10, 8), np.zeros(8), np.zeros(8)]), K, T)
    tr = np.broadcast_to(uv, (1, 4, 8, 2))
    out = cl.evaluate_closed_loop({"m": tr}, [scene], n_trials=1, embodiments=["human", "bicycle"], progress=False)
    assert set(out["m"]) == {"Human", "Bicycle"} and out["m"]["Human"]["SR"] == 1.0
    with pytest.raises(ValueError, match="traces_px"):
        cl.evaluate_closed_loop({"m": tr[0]}, [scene], progress=False)
    with pytest.raises(KeyError, match="topdown"):
        cl.run_trials(uv, {k: v for k, v in scene.items() if k != "topdown"}, 0)
