"""CE-RRT*: lockstep-batched NumPy RRT* on embodiment cost maps (paper Algorithm 1, eqs. 13-14).

Path cost (eq. 13) of a discrete path P = (q_1..q_m) on cost map C_e:

    J(P; C_e) = sum_{i=1}^{m-1} d(q_i, q_{i+1}) * w(q_{i+1}),   w(q) = 1 + eta * C_e(q) / C_max   (eq. 14)

with d Euclidean and C_e(q) read from the pixel containing q ([x, y] = [col, row], pixel (r, c) covers
[c, c+1) x [r, r+1), centre (c+0.5, r+0.5); docs/architecture.md). Algorithm 1, per iteration:

    q_rand = g with probability p_goal, else uniform on [0, W) x [0, H)       (Sample)
    q_near = argmin_{q in V} d(q, q_rand)                                     (Nearest)
    q_new  = q_near + min(1, step / d) (q_rand - q_near)                      (Steer, step = Delta_step)
    if every pixel the segment (q_near, q_new) passes through has C_e < C_obs:  (CollisionFree)
        Q_near = {q in V : d(q, q_new) <= r}
        q_best = argmin_{q in Q_near, edge (q, q_new) free} Cost(q) + d(q, q_new) w(q_new)   (choose parent)
        add q_new with parent q_best
        for q in Q_near: if Cost(q_new) + d(q_new, q) w(q) < Cost(q) and edge free: parent(q) = q_new  (Rewire)
    path = ExtractPath(goal node); T* = ResampleAndNormalize(path, N)

Goal connection: a goal sample within ``step`` of its nearest node steers exactly onto g; the first such
collision-free node is the goal node and keeps improving through rewiring. Rewiring updates the cost of
the whole subtree below a rewired node (exact costs at every iteration, as OMPL's RRTstar does).

Where the code is: this module is the driver (config, input checks, snapping, the lockstep loop ``_grow``
that calls the steps, the results); the steps of Algorithm 1 are named functions over a ``Tree`` NamedTuple
of the batched node arrays in ``data_pipeline/rrt_steps.py`` (``draw_samples`` / ``sample``, ``nearest``,
``steer``, ``choose_parent``, ``add_node``, ``rewire``, ``extract_path``); the edge and raster checks
(``edges_free``, the supercover traversal, the clearance) in ``data_pipeline/rrt_edges.py``.

Lockstep batching: B independent plans advance together; every NumPy operation of an iteration serves the
whole batch (nodes in a preallocated [B, iterations+1] array, unused slots parked far away so plain
vectorised distances need no masks). A plan's result depends only on its own (cost map, start, goal,
config, seed): its random numbers come from its own ``np.random.default_rng(seed)`` and every reduction is
along its own row. Neighbour queries are brute-force vectorised distances: the paper's near radius (60 px)
covers nearly the whole tree on a 64 px map and a large part of it on 256 px, so a bucket grid would save
little there; instead the per-iteration passes over the nodes are made cheap:

- one pass over the nodes per iteration where q_rand is within one step (q_new = q_rand, nearly always once
  the tree covers the map): the distances of the Nearest query are reused for Q_near, the unconstrained
  choose-parent argmin and a superset of the rewire candidates (Cost(q_new) >= the unconstrained minimum,
  and float32 rounding is monotone); plans whose q_new falls short of q_rand get the same pass on their
  rows. On small maps (map diagonal <= 2 r) the pass has no radius mask at all: the argmin over all nodes
  is the argmin over Q_near wherever it lies inside the radius (same minimum, same first index), the few
  other plans go to the lazy choose-parent search, which applies the radius, and rewire candidates
  outside the radius fall to the exact test. The pass runs over blocks of plans (~64k nodes, temporaries in
  preallocated buffers stay in cache), each block up to its own largest tree; plans are ordered by
  traversable fraction so that trees of similar size share blocks (results do not depend on the order).
- collision checks are exact: an edge is free iff no pixel it passes through is blocked (a supercover
  traversal of the grid lines it crosses, `rrt_edges.supercover_free`, on per-map tables of "either pixel beside this
  grid line blocked"). Shortcuts decide most edges first: an edge shorter than the sum of its end points'
  clearances (a lower bound on the distance to any blocked pixel, from a distance transform) is free;
  otherwise samples (every 16th, every 4th, then all of points <= check_resolution apart) prove it blocked
  where one lies in a blocked pixel, or free where consecutive samples' clearances cover the gap between
  them; only the edges left undecided are traversed. Conservative only within float32 rounding (~1e-4 px)
  of a blocked pixel.
- choose-parent is exact and lazy: if the cheapest candidate's edge is blocked, among the candidates no
  dearer than q_near (always free) the first in (cost, index) order that is q_near or that the clearance
  certificate proves free bounds the search (a segmented minimum, no sort); only the cheaper ones are
  filtered (a blocked sample at t = 1/8, 2/8, .., 1 of the edge drops one), sorted, and checked in rounds
  of growing size until each plan has its first free one (the bounded search, max_parent_checks > 0,
  checks the candidates in cost order without these shortcuts).
- rewiring checks only candidates whose cost would improve (their edges, mostly blocked, are sampled at
  the first coarse level before the clearance certificate). Simultaneous rewiring of all improving
  neighbours equals sequential rewiring in the order "descendants first".
- a goal sample of a plan whose goal is already a node changes nothing (q_rand is that node: no node can be
  added); such samples are skipped and the plan takes its next sample in the same lockstep step (~15 % of
  the node passes once plans are connected; not with early stopping, whose patience counts iterations).

The speed-ups change no result: the planner returns bitwise the same plans as the straightforward
version of the same algorithm (checked against the previous implementation when they were introduced).
The exact edge check (issue 19) did change plans, where the earlier check (samples every 0.5 px) had
accepted edges through blocked pixels.

Deviations and choices, documented in docs/benchmarks_rrt.md: ``eta`` (not given in the paper) defaults
to 4; ``check_resolution`` (spacing of the coarse collision pre-check samples; validity itself is exact)
to 0.5 px; Algorithm 1 line 10 has
no collision test on (q_best, q_new), we require one (else edges could cross obstacles); optional
bounded parent search (``max_parent_checks > 0``) and early stopping (``early_stop > 0``) are off in the
paper preset.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np

# the label status codes and the trace conventions live in ctjax.conventions; rrt_star re-exports them as
# the statuses of its PlanResult (rrt_star.OK, rrt_star.NO_PATH, ...)
from ctjax.conventions import (BOTH_SNAPPED, GOAL_SNAPPED, NO_FREE_SPACE, NO_PATH, OK, START_SNAPPED,  # noqa: F401
                               STATUS_NAMES, pixel_lookup, resample_normalize, snap_to_free)
from data_pipeline import rrt_steps as steps
from data_pipeline.costmap import load_cost_config
from data_pipeline.rrt_edges import Maps, build_maps


@dataclasses.dataclass(frozen=True)
class RRTConfig:
    """Planner parameters; defaults are the paper's (section CE-RRT*), others marked "ours"."""

    iterations: int = 10_000  # N_max
    p_goal: float = 0.15  # goal-biased sampling probability
    step: float = 25.0  # Delta_step [px]
    radius: float = 60.0  # near radius r [px]
    c_obs: float = 1.0  # C_obs, edge valid iff every pixel it passes through has C < C_obs (= costs.toml c_obs)
    c_max: float = 2.0  # C_max of eq. 14 (= costs.toml clip[1])
    eta: float = 4.0  # eta of eq. 14 (ours; not given in the paper)
    num_points: int = 8  # N waypoints of the resampled trace
    check_resolution: float = 0.5  # spacing of the coarse pre-check samples along an edge [px] (ours; the
    # check itself is exact, a supercover traversal)
    max_parent_checks: int = 0  # ours, 0 = exact choose-parent; else check at most this many candidates
    early_stop: int = 0  # ours, 0 = off: stop a plan once it has a path and its J has not improved by
    early_stop_tol: float = 1e-3  # more than this fraction for `early_stop` consecutive iterations

    def __post_init__(self) -> None:
        def bad(field: str, want: str) -> None:
            raise ValueError(f"RRTConfig.{field}: expected {want}, got {getattr(self, field)!r}")

        if not isinstance(self.iterations, int) or self.iterations < 1:
            bad("iterations", "an integer >= 1")
        if not 0.0 <= self.p_goal <= 1.0:
            bad("p_goal", "a probability in [0, 1]")
        for f in ("step", "radius", "c_obs", "c_max", "eta", "check_resolution"):
            v = getattr(self, f)
            if not np.isfinite(v) or v < 0 or (v == 0 and f != "eta"):
                bad(f, "a finite number > 0" if f != "eta" else "a finite number >= 0")
        if self.radius < self.step:
            bad("radius", f"a radius >= step ({self.step})")
        if not isinstance(self.num_points, int) or self.num_points < 2:
            bad("num_points", "an integer >= 2")
        if not isinstance(self.max_parent_checks, int) or self.max_parent_checks < 0:
            bad("max_parent_checks", "an integer >= 0 (0 = exact)")
        if not isinstance(self.early_stop, int) or self.early_stop < 0:
            bad("early_stop", "an integer >= 0 (0 = off)")


PAPER = RRTConfig()
# Reduced preset for `ctjax demo` and quick runs (`ctjax label --preset fast`): 800 iterations and early
# stopping after 200 iterations without a 0.1 % gain. Not the paper's setting: ~100x faster, median J ~2-3 %
# above PAPER's (docs/benchmarks_rrt.md); somewhat more "no path" results in narrow passages.
FAST = RRTConfig(iterations=800, early_stop=200)
PRESETS = {"paper": PAPER, "fast": FAST}


def config_from_costs(cost_config: Any = None, base: RRTConfig = PAPER, **overrides: Any) -> RRTConfig:
    """An RRTConfig whose c_obs and c_max match a costmap.CostConfig (default: packaged costs.toml)."""
    cc = load_cost_config() if cost_config is None else cost_config
    return dataclasses.replace(base, c_obs=cc.params.c_obs, c_max=cc.params.clip[1], **overrides)


@dataclasses.dataclass(frozen=True)
class PlanResult:
    """One plan. ``path`` f64[m, 2] pixels [x, y] (empty if no path); ``cost`` J of eq. 13 (inf if none);
    ``trace`` f32[N, 2] in [-1, 1] or None; ``status`` one of the codes above; ``iterations`` used."""

    path: np.ndarray
    cost: float
    trace: np.ndarray | None
    status: int
    iterations: int
    start_snapped: bool
    goal_snapped: bool
    start: np.ndarray  # effective (possibly snapped) start [x, y]
    goal: np.ndarray

    @property
    def ok(self) -> bool:
        return self.trace is not None


# ----------------------------------------------------------------------------------------------------
# Path utilities (eqs. 13-14, ResampleAndNormalize)


def path_cost(path_Mx2: np.ndarray, cost_map_HxW: np.ndarray, *, eta: float, c_max: float) -> float:
    """J(P; C) = sum d(q_i, q_{i+1}) * (1 + eta * C(q_{i+1}) / C_max)  (eqs. 13-14), in float64."""
    p = np.asarray(path_Mx2, np.float64)
    if len(p) < 2:
        return 0.0
    d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    w = 1.0 + eta * pixel_lookup(cost_map_HxW, p[1:]).astype(np.float64) / c_max
    return float((d * w).sum())


def densify(path_Mx2: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    """Insert points so that consecutive points are at most ``spacing`` apart (same polyline)."""
    p = np.asarray(path_Mx2, np.float64)
    if len(p) < 2:
        return p
    out = [p[:1]]
    for a, b in zip(p[:-1], p[1:]):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
        t = np.arange(1, k + 1)[:, None] / k
        out.append(a + (b - a) * t)
    return np.concatenate(out)


# ----------------------------------------------------------------------------------------------------
# Input checks


def check_inputs(cost_maps: Any, starts: Any, goals: Any, seeds: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Validated planner inputs: cost maps f32 [B, H, W] (finite, >= 0), starts and goals float64 [B, 2] pixels
    [x, y] inside the map, and one seed per plan; ValueError / TypeError names the field and the expected form."""
    c = np.asarray(cost_maps)
    if c.ndim != 3 or min(c.shape) < 1:
        raise ValueError(f"cost_maps: expected float [B, H, W], got shape {c.shape}")
    if not np.issubdtype(c.dtype, np.floating):
        raise TypeError(f"cost_maps: expected a float array, got dtype {c.dtype}")
    c = np.ascontiguousarray(c, np.float32)
    if not np.isfinite(c).all() or (c < 0).any():
        raise ValueError("cost_maps: expected finite costs >= 0 (got NaN, inf or negative values)")
    b, h, w = c.shape
    out = []
    for name, a in (("starts", starts), ("goals", goals)):
        a = np.asarray(a, np.float64)
        if a.shape != (b, 2):
            raise ValueError(f"{name}: expected [B, 2] = [{b}, 2] pixels [x, y], got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"{name}: expected finite pixel coordinates")
        inside = (a[:, 0] >= 0) & (a[:, 0] < w) & (a[:, 1] >= 0) & (a[:, 1] < h)
        if not inside.all():
            i = int(np.flatnonzero(~inside)[0])
            raise ValueError(f"{name}[{i}] = {a[i].tolist()}: expected [x, y] with 0 <= x < {w}, 0 <= y < {h}")
        out.append(a)
    if isinstance(seeds, (int, np.integer)) or seeds is None:
        raise TypeError("seeds: expected one seed per plan (a sequence of length B of ints or int sequences)")
    seeds = list(seeds)
    if len(seeds) != b:
        raise ValueError(f"seeds: expected {b} seeds (one per plan), got {len(seeds)}")
    return c, out[0], out[1], seeds


# ----------------------------------------------------------------------------------------------------
# The planner


def plan(cost_map_HxW: Any, start_xy: Any, goal_xy: Any, *, seed: Any, config: RRTConfig | None = None) -> PlanResult:
    """One CE-RRT* plan (a batch of one)."""
    return plan_batch(np.asarray(cost_map_HxW)[None], np.asarray(start_xy, np.float64)[None],
                      np.asarray(goal_xy, np.float64)[None], seeds=[seed], config=config)[0]


def plan_batch(
    cost_maps_BxHxW: Any, starts_Bx2: Any, goals_Bx2: Any, *, seeds: Sequence[Any], config: RRTConfig | None = None
) -> list[PlanResult]:
    """B independent CE-RRT* plans advanced in lockstep; see the module docstring."""
    cfg = PAPER if config is None else config
    cmap, starts, goals, seeds = check_inputs(cost_maps_BxHxW, starts_Bx2, goals_Bx2, seeds)
    # Plans with similar tree sizes side by side (the node passes run over blocks of plans, each up to its
    # own largest tree): order by the traversable fraction of the map, which the tree growth follows.
    # Results do not depend on the order (every plan is computed on its own row).
    order = np.argsort(-(cmap < np.float32(cfg.c_obs)).mean((1, 2)), kind="stable")
    res = _plan_core(cmap[order], starts[order], goals[order], [seeds[i] for i in order], cfg)
    out: list[PlanResult] = [None] * len(order)  # type: ignore[list-item]
    for k, i in enumerate(order):
        out[i] = res[k]
    return out
_SKIP_CONNECTED_GOAL = True  # skip goal samples once the goal is a node (False: one sample per step; same plans)


def _plan_core(cmap: np.ndarray, starts: np.ndarray, goals: np.ndarray, seeds: list, cfg: RRTConfig) -> list[PlanResult]:
    """The plans of one batch (in the batch's order): snapping, samples, the tree grown for T iterations."""
    B, H, W = cmap.shape
    T = cfg.iterations
    M = T + 1
    s_eff, g_eff, s_snap, g_snap, usable = _snap(cmap, starts, goals, cfg.c_obs)
    early = cfg.early_stop > 0
    # A goal sample of a plan whose goal is already a node changes nothing (q_rand = g = that node at distance 0:
    # no node is added, nothing rewired): such samples are skipped, each plan taking its next other sample in the
    # same lockstep step, so that lockstep steps are not spent on rows that cannot add a node (plans are unchanged;
    # not with early stopping, whose patience counts iterations)
    smp = steps.draw_samples(seeds, g_eff, cfg.p_goal, T, W, H, skip=_SKIP_CONNECTED_GOAL and not early and T > 1)
    if B * M >= 2**31:
        raise ValueError(f"cost_maps: batch of {B} plans x {M} nodes too large; split it below 2**31 nodes")
    maps = build_maps(cmap, cfg.c_obs)
    tree, work = steps.init_tree(s_eff, 1.0 + cfg.eta * maps.cost_at(s_eff[:, 0], s_eff[:, 1]) / cfg.c_max, M)
    trivial = usable & (np.hypot(*(g_eff - s_eff).T) < 1e-9)
    active = usable & ~trivial
    stopped_at = np.full(B, T, np.int64)
    stopped_at[~active] = 0
    err = np.seterr(divide="ignore")  # d2 / 0 = +inf outside the radius, by design
    try:
        _grow(tree, work, maps, smp, steps.make_params(cfg, W, H, M), cfg, active, stopped_at)
    finally:
        np.seterr(**err)
    results = []
    for b in range(B):
        path = np.zeros((0, 2))
        status = OK if usable[b] else NO_FREE_SPACE
        if status == OK and trivial[b]:
            path = np.stack([s_eff[b], g_eff[b]])
        elif status == OK and tree.goal[b] < 0:
            status = NO_PATH
        elif status == OK:
            path = steps.extract_path(tree, b)
            path[0], path[-1] = s_eff[b], g_eff[b]
        results.append(_result(path, status, cmap[b], cfg, int(stopped_at[b]), s_eff[b], g_eff[b],
                               bool(s_snap[b]), bool(g_snap[b])))
    return results


def _snap(cmap: np.ndarray, starts: np.ndarray, goals: np.ndarray, c_obs: float):
    """Start and goal snapped out of obstacles: (start, goal [B, 2], start snapped, goal snapped, usable [B]);
    a plan is not usable where its map has no traversable pixel."""
    B = len(cmap)
    s_eff = np.zeros((B, 2))
    g_eff = np.zeros((B, 2))
    s_snap = np.zeros(B, bool)
    g_snap = np.zeros(B, bool)
    usable = np.ones(B, bool)
    for b in range(B):
        s, s_snap[b] = snap_to_free(cmap[b], starts[b], c_obs)
        g, g_snap[b] = snap_to_free(cmap[b], goals[b], c_obs)
        if s is None or g is None:
            usable[b] = False
            s, g = starts[b], goals[b]
        s_eff[b], g_eff[b] = s, g
    return s_eff, g_eff, s_snap, g_snap, usable


def _grow(tree: steps.Tree, work: steps.Work, maps: Maps, smp: steps.Samples, prm: steps.Params, cfg: RRTConfig,
          active: np.ndarray, stopped_at: np.ndarray) -> None:
    """Algorithm 1's loop, one lockstep step per iteration (with skipping: per sample of each plan), until every
    plan has used its samples or stopped early; ``stopped_at`` gets the iterations of the plans stopped early."""
    T = cfg.iterations
    early = cfg.early_stop > 0
    best_j = np.full(len(active), np.inf)
    since = np.zeros(len(active), np.int64)
    ptr = np.zeros(len(active), np.int64)  # next sample of each plan
    for t in range(T):
        if smp.nxt is not None:
            conn = np.flatnonzero(tree.goal >= 0)
            ptr[conn] = smp.nxt[ptr[conn], conn]
            active &= ptr < T  # all its samples used (stopped_at stays T)
        if not active.any():
            break
        nm = int(tree.n.max())
        is_goal, qx, qy = steps.sample(smp, t, ptr, tree.rows)
        ptr += 1
        np.minimum(ptr, T, out=ptr)
        rew = steps.nearest(tree, work, maps, prm, qx, qy, active, nm)
        dist, nx, ny, reach, newx, newy = steps.steer(tree, work, qx, qy, prm.step)
        valid = active & (dist > 1e-6)
        valid &= maps.free(maps.pbase, nx, ny, newx, newy, prm.t_step)  # CollisionFree(q_near, q_new)
        if valid.any():
            w_new = np.float32(1.0) + prm.wscale * maps.cost_at(newx, newy)
            steps.near_far(tree, work, prm, valid, reach, newx, newy, w_new, rew)
            steps.choose_parent(tree, work, maps, prm, valid, newx, newy, nm)
            vr, c_new = steps.add_node(tree, work, valid, reach, is_goal, newx, newy, w_new)
            steps.rewire(tree, maps, prm, vr, c_new, newx, newy, rew, nm)
        if early:
            active, since, best_j = steps.early_stop(tree, cfg.early_stop, cfg.early_stop_tol, t, active, since,
                                                     best_j, stopped_at)


def _result(path, status, cmap_HxW, cfg, iterations, start, goal, s_snap, g_snap) -> PlanResult:
    """PlanResult of a path (empty if none): J (eq. 13), the resampled trace, the snapping status."""
    trace = None
    cost = np.inf
    if status == OK:
        H, W = cmap_HxW.shape
        cost = path_cost(path, cmap_HxW, eta=cfg.eta, c_max=cfg.c_max)
        trace = resample_normalize(path, cfg.num_points, W, H)
        status = BOTH_SNAPPED if s_snap and g_snap else START_SNAPPED if s_snap else GOAL_SNAPPED if g_snap else OK
    return PlanResult(path=path, cost=cost, trace=trace, status=status, iterations=iterations,
                      start_snapped=s_snap, goal_snapped=g_snap, start=start.copy(), goal=goal.copy())
