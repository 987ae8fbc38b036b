"""Optimal 8-connected grid planner on the CE-RRT* cost J (oracle for tests/bench, second GT for eval).

Graph: one vertex per traversable pixel (C < C_obs) at its centre (c + 0.5, r + 0.5); an edge to each of the
8 neighbours that is traversable too, of weight d * w(dest) with d in {1, sqrt 2} and
w(q) = 1 + eta * C(q) / C_max, i.e. the path cost J of eq. 13 restricted to grid paths. Dijkstra
(scipy.sparse.csgraph) gives the optimal grid path from the pixel containing the start to the pixel
containing the goal; its first and last vertex are then replaced by the exact start and goal points (same
pixels, so validity is unchanged) and J is evaluated by ``rrt_star.path_cost`` exactly as for RRT*.
Start or goal in an obstacle are snapped like the RRT* does (nearest traversable pixel centre).

A diagonal move is allowed when both end pixels are traversable (the segment touches the two other
pixels of the 2x2 block only at their shared corner).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from ctjax.conventions import (BOTH_SNAPPED, GOAL_SNAPPED, NO_FREE_SPACE, NO_PATH, OK, START_SNAPPED,
                               resample_normalize, snap_to_free)
from data_pipeline.rrt_star import PAPER, PlanResult, RRTConfig, check_inputs, path_cost

_MOVES = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def grid_graph(cost_map_HxW: np.ndarray, *, c_obs: float, eta: float, c_max: float) -> csr_matrix:
    """Directed 8-connected graph over pixels (index r * W + c), weight d * w(dest), traversable only."""
    c = np.asarray(cost_map_HxW, np.float64)
    h, w = c.shape
    free = c < c_obs
    wt = 1.0 + eta * c / c_max
    src, dst, val = [], [], []
    idx = np.arange(h * w).reshape(h, w)
    for dr, dc in _MOVES:
        r0, r1 = max(0, -dr), h - max(0, dr)
        c0, c1 = max(0, -dc), w - max(0, dc)
        a = idx[r0:r1, c0:c1]
        b = idx[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
        ok = free[r0:r1, c0:c1] & free[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
        src.append(a[ok])
        dst.append(b[ok])
        val.append(np.hypot(dr, dc) * wt[r0 + dr:r1 + dr, c0 + dc:c1 + dc][ok])
    src, dst, val = np.concatenate(src), np.concatenate(dst), np.concatenate(val)
    return csr_matrix((val, (src, dst)), shape=(h * w, h * w))


#: ``shortest_paths`` keyword arguments that make it plain 8-connected geometry on a boolean grid
#: (``free_cost_map``): blocked cells at C = C_obs, free cells at C = 0, so every step costs its length
FREE_GRID = {"c_obs": 1.0, "eta": 0.0, "c_max": 1.0}


def free_cost_map(free_HxW) -> np.ndarray:
    """A boolean traversability grid as a cost map for ``FREE_GRID``: 0 where free, 1 (= C_obs) where blocked."""
    return np.where(np.asarray(free_HxW, bool), 0.0, 1.0)


def shortest_paths(cost_map_HxW, source_rc, *, c_obs: float, eta: float, c_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Dijkstra over ``grid_graph`` from the pixel ``source_rc`` = (row, col): ``(dist [H, W], pred [H, W])``,
    the optimal path cost to every pixel (``inf`` where unreachable or blocked) and each pixel's predecessor
    on its optimal path (flat index ``r * W + c``; negative for the source and unreachable pixels). The
    source must be traversable."""
    c = np.asarray(cost_map_HxW, np.float64)
    if c.ndim != 2:
        raise ValueError(f"cost_map: shape {c.shape}; expected a cost map [H, W]")
    h, w = c.shape
    r, col = (int(v) for v in source_rc)
    if not (0 <= r < h and 0 <= col < w) or not c[r, col] < c_obs:
        raise ValueError(f"source_rc: {source_rc!r}; expected a traversable pixel (row, col) of the {h}x{w} map")
    graph = grid_graph(c, c_obs=c_obs, eta=eta, c_max=c_max)
    dist, pred = dijkstra(graph, directed=True, indices=r * w + col, return_predecessors=True)
    return dist.reshape(h, w), pred.reshape(h, w)


def trace_back(pred_HxW: np.ndarray, target_rc) -> np.ndarray:
    """The optimal path to ``target_rc`` from ``shortest_paths``' predecessors: pixels ``[K, 2]`` as (row,
    col), the source first (one pixel when the target is the source)."""
    pred = np.asarray(pred_HxW).ravel()
    w = pred_HxW.shape[1]
    chain = [int(target_rc[0]) * w + int(target_rc[1])]
    while pred[chain[-1]] >= 0:
        chain.append(int(pred[chain[-1]]))
    chain = np.array(chain[::-1], np.int64)
    return np.stack([chain // w, chain % w], 1)


def grid_plan(cost_map_HxW, start_xy, goal_xy, *, config: RRTConfig | None = None) -> PlanResult:
    """Optimal grid path (module docstring); same result type and status codes as ``rrt_star.plan``."""
    cfg = PAPER if config is None else config
    cmap, starts, goals, _ = check_inputs(np.asarray(cost_map_HxW)[None], np.asarray(start_xy, np.float64)[None],
                                           np.asarray(goal_xy, np.float64)[None], [0])
    c = cmap[0]
    h, w = c.shape
    s, s_snap = snap_to_free(c, starts[0], cfg.c_obs)
    g, g_snap = snap_to_free(c, goals[0], cfg.c_obs)
    empty = np.zeros((0, 2))
    if s is None or g is None:
        return PlanResult(empty, np.inf, None, NO_FREE_SPACE, 0, s_snap, g_snap, starts[0], goals[0])
    si = int(min(s[1], h - 1)) * w + int(min(s[0], w - 1))
    gi = int(min(g[1], h - 1)) * w + int(min(g[0], w - 1))
    dist, pred = shortest_paths(c, divmod(si, w), c_obs=cfg.c_obs, eta=cfg.eta, c_max=cfg.c_max)
    if not np.isfinite(dist.ravel()[gi]):
        return PlanResult(empty, np.inf, None, NO_PATH, 0, s_snap, g_snap, s, g)
    cells = trace_back(pred, divmod(gi, w))
    path = np.stack([cells[:, 1] + 0.5, cells[:, 0] + 0.5], 1).astype(np.float64)
    if len(path) == 1:
        path = np.stack([s, g])
    else:
        path[0], path[-1] = s, g
    status = BOTH_SNAPPED if s_snap and g_snap else START_SNAPPED if s_snap else GOAL_SNAPPED if g_snap else OK
    return PlanResult(path=path, cost=path_cost(path, c, eta=cfg.eta, c_max=cfg.c_max),
                      trace=resample_normalize(path, cfg.num_points, w, h), status=status, iterations=0,
                      start_snapped=s_snap, goal_snapped=g_snap, start=s, goal=g)
