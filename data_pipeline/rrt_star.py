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
  outside the radius fall to the exact test. The pass runs over blocks of plans (~64k nodes, temporaries in preallocated buffers stay in cache),
  each block up to its own largest tree; plans are ordered by traversable fraction so that trees of
  similar size share blocks (results do not depend on the order).
- collision checks are exact: an edge is free iff no pixel it passes through is blocked (a supercover
  traversal of the grid lines it crosses, `_supercover_free`, on per-map tables of "either pixel beside this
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
from scipy.ndimage import distance_transform_edt

# the label status codes and the trace conventions live in ctjax.conventions; rrt_star re-exports them as
# the statuses of its PlanResult (rrt_star.OK, rrt_star.NO_PATH, ...)
from ctjax.conventions import (BOTH_SNAPPED, GOAL_SNAPPED, NO_FREE_SPACE, NO_PATH, OK, START_SNAPPED,  # noqa: F401
                               STATUS_NAMES, pixel_lookup, resample_normalize, snap_to_free)
from data_pipeline.costmap import load_cost_config

_FAR = np.float32(1e6)  # position of unused node slots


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


def _plan_core(cmap: np.ndarray, starts: np.ndarray, goals: np.ndarray, seeds: list, cfg: RRTConfig) -> list[PlanResult]:
    B, H, W = cmap.shape
    T = cfg.iterations
    M = T + 1
    cflat = cmap.reshape(-1)
    hw = H * W

    # --- snapping (start / goal in an obstacle) ---
    s_eff = np.zeros((B, 2))
    g_eff = np.zeros((B, 2))
    s_snap = np.zeros(B, bool)
    g_snap = np.zeros(B, bool)
    usable = np.ones(B, bool)
    for b in range(B):
        s, s_snap[b] = snap_to_free(cmap[b], starts[b], cfg.c_obs)
        g, g_snap[b] = snap_to_free(cmap[b], goals[b], cfg.c_obs)
        if s is None or g is None:
            usable[b] = False
            s, g = starts[b], goals[b]
        s_eff[b], g_eff[b] = s, g

    # --- per-plan random streams: plan b draws only from default_rng(seeds[b]) ---
    U = np.empty((B, T, 3), np.float32)
    for b in range(B):
        U[b] = np.random.default_rng(seeds[b]).random((T, 3), dtype=np.float32)
    gx = g_eff[:, 0].astype(np.float32)
    gy = g_eff[:, 1].astype(np.float32)

    # --- tree in preallocated arrays ---
    X = np.full((B, M), _FAR, np.float32)
    Y = np.full((B, M), _FAR, np.float32)
    C = np.zeros((B, M), np.float32)  # Cost(q), cost-to-come
    E = np.zeros((B, M), np.float32)  # cost of the edge from the parent
    Wn = np.ones((B, M), np.float32)  # w(q) of eq. 14 at the node
    if B * M >= 2**31:
        raise ValueError(f"cost_maps: batch of {B} plans x {M} nodes too large; split it below 2**31 nodes")
    P = np.zeros((B, M), np.int32)  # parent as a flat index into the [B, M] arrays (root: itself)
    Ct = np.zeros((B, M), np.float32)  # C * (1 - 1e-6), the rewire threshold
    shrink = np.float32(1.0 - 1e-6)
    rows_all = np.arange(B)
    offs = (rows_all * M).astype(np.int32)
    P[:] = offs[:, None]
    X[:, 0] = s_eff[:, 0]
    Y[:, 0] = s_eff[:, 1]
    Wn[:, 0] = 1.0 + cfg.eta * cflat[rows_all * hw + _pix(s_eff[:, 0], s_eff[:, 1], W, H)] / cfg.c_max
    n = np.ones(B, np.int64)
    goal_idx = np.full(B, -1, np.int64)
    trivial = usable & (np.hypot(*(g_eff - s_eff).T) < 1e-9)
    active = usable & ~trivial
    early = cfg.early_stop > 0
    best_j = np.full(B, np.inf)
    since = np.zeros(B, np.int64)
    cbase = (rows_all * hw).astype(np.int32)
    if B * hw >= 2**31:
        raise ValueError(f"cost_maps: batch too large ({B} x {H} x {W} pixels); split it below 2**31 pixels")
    blocked = cflat >= np.float32(cfg.c_obs)  # the planner's obstacle set, flat over the batch
    # padded (index floor(y) (W + 1) + floor(x) needs no clamping) for the edge checks: the obstacles and the
    # clearance, a lower bound on the distance to the nearest blocked pixel
    blockedp = _pad(blocked.reshape(B, H, W)).reshape(-1)
    clearp = _clearance(blocked.reshape(B, H, W), pad=True).reshape(-1)
    if B * (H + 1) * (W + 1) >= 2**31:
        raise ValueError(f"cost_maps: batch too large ({B} x {H} x {W} pixels); split it below 2**31 pixels")
    pbase = (rows_all * (H + 1) * (W + 1)).astype(np.int32)
    cover = _cover_tables(blocked.reshape(B, H, W)).reshape(-1)  # the exact (supercover) edge check's tables
    k_step = 16 * int(np.ceil(cfg.step / cfg.check_resolution / 16)) + 1  # spacing <= check_resolution
    k_rad = 16 * int(np.ceil(cfg.radius / cfg.check_resolution / 16)) + 1
    t_step = np.linspace(0.0, 1.0, k_step, dtype=np.float32)
    t_rad = np.linspace(0.0, 1.0, k_rad, dtype=np.float32)
    r2 = np.float32(cfg.radius**2)
    step = np.float32(cfg.step)
    wscale = np.float32(cfg.eta / cfg.c_max)
    inf32 = np.float32(np.inf)
    Cf, Ef, Pf, Xf, Yf, Ctf, Wf = (a.reshape(-1) for a in (C, E, P, X, Y, Ct, Wn))
    frontier = np.zeros(B * M, bool)
    nch = np.zeros(B * M, np.int64)  # number of children of each node
    # preallocated work buffers of the row-blocked passes (blocks of ~_BLOCK elements stay in cache)
    wa = np.empty(max(_BLOCK, M), np.float32)
    wb = np.empty(max(_BLOCK, M), np.float32)
    wm = np.empty(max(_BLOCK, M), bool)
    # this iteration's cand = Cost(q) + d w(q_new), for the lazy choose-parent; slots beyond a plan's tree hold
    # +inf or the cand of a parked node (>= ~1e6), both above any candidate bound
    CB = np.full((B, M), np.inf, np.float32)
    outr = np.zeros(B, bool)  # the pass's unconstrained choose-parent argmin lies outside the radius
    # radius mask in the pass only where the radius leaves out much of the map (else the unmasked argmin
    # nearly always lies inside it, and the mask costs more than the few plans it sends to the lazy search)
    masked = W * W + H * H > (2.0 * cfg.radius) ** 2 if _MASK_PASS is None else _MASK_PASS
    near_i = np.zeros(B, np.int64)
    near_d2 = np.zeros(B, np.float32)
    best = np.zeros(B, np.int64)
    cmin = np.zeros(B, np.float32)

    def free(base, x0, y0, x1, y1, tk, cert="first"):
        return _edges_free(blockedp, clearp, W, H, base, x0, y0, x1, y1, tk, cert, cover)

    def sq_dist(xs, ys, px, py, out, tmp):
        """out = (xs - px)^2 + (ys - py)^2 in float32, the same operations everywhere (bitwise equal)."""
        np.subtract(xs, px, out=out)
        np.multiply(out, out, out=out)
        np.subtract(ys, py, out=tmp)
        np.multiply(tmp, tmp, out=tmp)
        out += tmp
        return out

    def near_costs(rows, nm):
        """dn (distance to q_new, +inf outside the radius) and cand = Cost(q) + dn w(q_new) for some plans."""
        k = len(rows)
        d2 = sq_dist(X[rows, :nm], Y[rows, :nm], newx[rows, None], newy[rows, None],
                     np.empty((k, nm), np.float32), np.empty((k, nm), np.float32))
        d2[d2 > r2] = inf32
        np.sqrt(d2, out=d2)
        return d2, d2 * w_new[rows, None] + C[rows, :nm]

    def edge_d2(rows, j):
        """d2 of single (plan, node) pairs to q_new, bitwise equal to the blocked pass."""
        ex = X[rows, j] - newx[rows]
        ey = Y[rows, j] - newy[rows]
        ex *= ex
        ey *= ey
        ex += ey
        return ex

    def edge_len(rows, j):
        return np.sqrt(edge_d2(rows, j))

    # Sample(Omega, g, p_goal) for every iteration at once
    IS_GOAL = U[:, :, 0] < cfg.p_goal
    QX = np.where(IS_GOAL, gx[:, None], U[:, :, 1] * np.float32(W)).T.copy()  # [T, B]
    QY = np.where(IS_GOAL, gy[:, None], U[:, :, 2] * np.float32(H)).T.copy()
    IS_GOAL = IS_GOAL.T.copy()
    del U
    stopped_at = np.full(B, T, np.int64)
    stopped_at[~active] = 0
    # A goal sample of a plan whose goal is already a node changes nothing (q_rand = g = that node at distance 0:
    # no node is added, nothing rewired): such samples are skipped, each plan taking its next other sample in the
    # same lockstep step, so that lockstep steps are not spent on rows that cannot add a node (plans are unchanged;
    # not with early stopping, whose patience counts iterations). nxt[i, b]: the first non-goal sample >= i, or T
    skip = _SKIP_CONNECTED_GOAL and not early and T > 1
    if skip:
        nxt = np.where(IS_GOAL, T, np.arange(T)[:, None])
        nxt = np.vstack([np.minimum.accumulate(nxt[::-1], axis=0)[::-1], np.full((1, B), T, nxt.dtype)])
    ptr = np.zeros(B, np.int64)  # next sample of each plan
    lim_rank = cfg.max_parent_checks - 1 if cfg.max_parent_checks else M  # ranks after the first check
    err = np.seterr(divide="ignore")  # d2 / 0 = +inf outside the radius, by design
    try:
        for t in range(T):
            if skip:
                conn = np.flatnonzero(goal_idx >= 0)
                ptr[conn] = nxt[ptr[conn], conn]
                active &= ptr < T  # all its samples used (stopped_at stays T)
            if not active.any():
                break
            nm = int(n.max())
            if skip:
                si = np.minimum(ptr, T - 1)
                is_goal, qx, qy = IS_GOAL[si, rows_all], QX[si, rows_all], QY[si, rows_all]
            else:
                is_goal, qx, qy = IS_GOAL[t], QX[t], QY[t]
            ptr += 1
            np.minimum(ptr, T, out=ptr)
            rb_ = max(1, min(B, _BLOCK // nm))  # plans per block
            # Nearest, and where q_rand is within one step (q_new = q_rand, the usual case once the tree covers
            # the map) in the same pass over the nodes: Q_near, the unconstrained argmin of Cost(q) + d w(q_new)
            # (choose-parent) and the rewire candidates {q : d w(q) + min cand < Cost(q) (1 - 1e-6)}, a superset
            # of the exact rewire test (Cost(q_new) >= min cand; float32 rounding is monotone). Blocks of plans,
            # each up to its own largest tree (the slots beyond are parked far away), keep temporaries in cache.
            w_q = np.float32(1.0) + wscale * cflat[cbase + _pix(qx, qy, W, H)]  # w(q_rand)
            rew_b, rew_j = [], []
            outr[:] = False
            trim = not active.all()  # plans done (all samples used) or inactive: blocks leave out their end rows
            for a in range(0, B, rb_):
                e = min(B, a + rb_)
                if trim:
                    act = np.flatnonzero(active[a:e])
                    if act.size == 0:
                        continue
                    a, e = a + int(act[0]), a + int(act[-1]) + 1
                k = e - a
                nb = int(n[a:e].max())
                ar = np.arange(k)
                d2 = sq_dist(X[a:e, :nb], Y[a:e, :nb], qx[a:e, None], qy[a:e, None],
                             wa[: k * nb].reshape(k, nb), wb[: k * nb].reshape(k, nb))
                ni = d2.argmin(1)
                near_i[a:e] = ni
                nd = d2[ar, ni]
                near_d2[a:e] = nd
                rch = np.sqrt(nd) <= step  # = reach below
                if not rch.any():
                    continue
                # small maps (the radius covers most of the tree): choose-parent argmin over all nodes, without
                # the radius; where it lies inside the radius it is also the argmin over Q_near (same minimum, same
                # first index); plans where it lies outside (`outr`) get the lazy choose-parent search below,
                # which applies the radius. Large maps: d = +inf outside the radius (d / 1 inside, d / 0 outside)
                dn = np.sqrt(d2, out=wb[: k * nb].reshape(k, nb))
                if masked:
                    np.divide(dn, np.less_equal(d2, r2, out=wm[: k * nb].reshape(k, nb)), out=dn)
                cb = C[a:e, :nb]
                cand = np.multiply(dn, w_q[a:e, None], out=CB[a:e, :nb])
                cand += cb
                bi = cand.argmin(1)
                best[a:e] = bi
                if not masked:
                    outr[a:e] = d2[ar, bi] > r2
                cm = cand[ar, bi]
                cm[~(rch & active[a:e])] = inf32
                # rewire superset: the exact test fl(fl(d w(q)) + Cost(q_new)) < Cost(q) (1 - 1e-6) implies
                # fl(fl(d w(q)) + cm) < Cost(q), as Cost(q_new) >= cm and float32 rounding is monotone (nodes
                # outside the radius may pass; the exact test drops them)
                newc = np.multiply(dn, Wn[a:e, :nb], out=wa[: k * nb].reshape(k, nb))
                newc += cm[:, None]
                msk = np.less(newc, cb, out=wm[: k * nb].reshape(k, nb))
                f = np.flatnonzero(msk)
                if f.size:
                    fb, fj = np.divmod(f, nb)
                    rew_b.append(fb + a)
                    rew_j.append(fj)
            dist = np.sqrt(near_d2)
            nx, ny = X[rows_all, near_i], Y[rows_all, near_i]
            # Steer
            reach = dist <= step
            sc = np.where(reach, np.float32(1.0), step / np.maximum(dist, np.float32(1e-12)))
            newx = np.where(reach, qx, nx + (qx - nx) * sc).astype(np.float32)
            newy = np.where(reach, qy, ny + (qy - ny) * sc).astype(np.float32)
            # CollisionFree(q_near, q_new)
            valid = active & (dist > 1e-6)
            valid &= free(pbase, nx, ny, newx, newy, t_step)
            if not valid.any():
                if early:
                    active, since, best_j = _early_stop(cfg, t, active, since, best_j, goal_idx, Cf, offs, stopped_at)
                continue
            c_new_pix = cflat[cbase + _pix(newx, newy, W, H)]
            w_new = np.float32(1.0) + wscale * c_new_pix  # = w_q where reached
            outr &= valid & reach  # the pass's argmin is outside the radius: the lazy search below finds the
            if cfg.max_parent_checks and outr.any():  # cheapest free one inside; bounded search: redo the argmin
                redo = np.flatnonzero(outr)
                best[redo] = near_costs(redo, int(n[redo].max()))[1].argmin(1)
                outr[:] = False
            far = np.flatnonzero(valid & ~reach)  # q_new short of q_rand: the same quantities for these plans
            if far.size:
                nbf = int(n[far].max())
                dn, cand = near_costs(far, nbf)
                CB[far, :nbf] = cand
                bi = cand.argmin(1)
                best[far] = bi
                cm = cand[np.arange(far.size), bi]
                f = np.flatnonzero(dn * Wn[far, :nbf] + cm[:, None] < Ct[far, :nbf])
                if f.size:
                    fb, fj = np.divmod(f, nbf)
                    rew_b.append(far[fb])
                    rew_j.append(fj)
            # choose-parent: the cheapest candidate whose edge to q_new is free (q_near is known to be free)
            pending = valid & (best != near_i) & ~outr
            if pending.any() or outr.any():
                r = np.flatnonzero(pending)
                ok = free(pbase[r], X[r, best[r]], Y[r, best[r]], newx[r], newy[r], t_rad)
                outr[r[~ok]] = True
                rows = np.flatnonzero(outr)
                if rows.size and lim_rank <= 0:
                    best[rows] = near_i[rows]  # bounded search: fall back to q_near (free)
                elif rows.size:
                    # candidates no dearer than q_near, cheapest first (ties: lower index), checked lazily in
                    # rounds of _ROUND0, x _ROUNDF, ... per plan until each plan has its first free one
                    nr = len(rows)
                    ar = np.arange(nr)
                    cr = CB[rows, :nm]  # valid up to each plan's tree size, not masked by the radius
                    lim = cr[ar, near_i[rows]]
                    cr[ar, best[rows]] = inf32  # checked above: blocked (or outside the radius)
                    fl = np.flatnonzero(cr <= lim[:, None])  # includes q_near
                    cv = cr.ravel()[fl]
                    li, lj = np.divmod(fl, nm)
                    rl = rows[li]
                    gl = offs[rl] + lj
                    bx, by = Xf.take(gl), Yf.take(gl)
                    ex = np.subtract(bx, newx.take(rl))  # Q_near: d^2 <= r^2, the same operations as the pass
                    ex *= ex
                    ey = np.subtract(by, newy.take(rl))
                    ey *= ey
                    ex += ey
                    keep = ex <= r2
                    li, lj, cv, rl, gl, bx, by = li[keep], lj[keep], cv[keep], rl[keep], gl[keep], bx[keep], by[keep]
                    res = near_i[rows].copy()
                    done = np.zeros(nr, bool)
                    if not cfg.max_parent_checks:
                        # known free: q_near and the edges the clearance certificate proves free. The answer is the
                        # first known-free one of each plan in (cost, index) order or a cheaper one: only the cheaper
                        # ones are filtered by their samples and need the full check
                        nx_, ny_ = newx.take(rl), newy.take(rl)
                        ex, ey = nx_ - bx, ny_ - by
                        kf = np.ones(len(li), bool)
                        kf[_cert(clearp, W + 1, pbase.take(rl), bx, by, nx_, ny_, np.sqrt(ex * ex + ey * ey))] = False
                        kf |= lj == near_i.take(rl)
                        # (cost, index) as one int64: float32 bits of the cost (finite, >= +0: they order as the
                        # values) above the index (< 2**31)
                        key = cv.view(np.int32).astype(np.int64)
                        key <<= 31
                        key |= lj
                        thr = np.minimum.reduceat(np.where(kf, key, np.iinfo(np.int64).max), _first_of_runs(li))
                        res = thr & (2**31 - 1)  # one per plan (q_near is always a candidate), in plan order
                        keep = np.flatnonzero(key < thr[li])
                        li, lj, key, rl, bx, by, nx_, ny_ = (v[keep] for v in (li, lj, key, rl, bx, by, nx_, ny_))
                        # drop those with a blocked sample at t = 1/8, 2/8, .., 1 of their edge (sample points of the
                        # full check, so such edges are blocked; a certified edge has none, so the first known-free
                        # one is the same with or without this filter)
                        tq = t_rad[16::16]
                        px = bx[:, None] + (nx_ - bx)[:, None] * tq
                        py = by[:, None] + (ny_ - by)[:, None] * tq
                        row = py.astype(np.int32)
                        row *= W + 1
                        row += px.astype(np.int32)
                        row += pbase.take(rl)[:, None]
                        keep = ~_rows_any(blockedp.take(row))
                        li, lj, key = li[keep], lj[keep], key[keep]
                        o = np.lexsort((key, li))  # by plan, then cost, then index
                        li, lj = li[o], lj[o]
                    else:
                        # by plan, then cost, then index: one stable sort of (plan << 32 | float32 bits of cost), costs
                        # being finite and >= +0 (their bit patterns order as the values)
                        o = np.argsort((li << 32) | cv.view(np.int32).astype(np.int64), kind="stable")
                        li, lj = li[o], lj[o]
                    rank = np.arange(len(li)) - np.searchsorted(li, ar)[li]
                    lo, kk = 0, _ROUND0
                    while lo < lim_rank:
                        hi = min(lo + kk, lim_rank)
                        s = np.flatnonzero((rank >= lo) & (rank < hi))
                        s = s[~done[li[s]]]
                        if s.size == 0:
                            break
                        pi, pj = li[s], lj[s]
                        rr = rows[pi]
                        if cfg.max_parent_checks:
                            okk = pj == near_i[rr]
                            chk = np.flatnonzero(~okk)
                            if chk.size:
                                rc = rr[chk]
                                okk[chk] = free(pbase[rc], X[rc, pj[chk]], Y[rc, pj[chk]], newx[rc], newy[rc], t_rad)
                        else:  # none known free (none proven free by the certificate)
                            okk = free(pbase[rr], X[rr, pj], Y[rr, pj], newx[rr], newy[rr], t_rad, "none")
                        fs = s[okk]  # sorted by plan, then cost
                        if fs.size:
                            fr = li[fs]
                            first = _first_of_runs(fr)
                            res[fr[first]] = lj[fs[first]]
                            done[fr[first]] = True
                        lo, kk = hi, kk * _ROUNDF
                    best[rows] = res
            # add q_new
            vr = np.flatnonzero(valid)
            slot = n[vr]
            gnew = offs[vr] + slot
            bv = best[vr]
            e_new = edge_len(vr, bv) * w_new[vr]
            c_new = e_new + C[vr, bv]
            Xf[gnew] = newx[vr]
            Yf[gnew] = newy[vr]
            Pf[gnew] = offs[vr] + bv
            nch[offs[vr] + bv] += 1  # parents are distinct across rows
            Ef[gnew] = e_new
            Cf[gnew] = c_new
            Ctf[gnew] = c_new * shrink
            Wf[gnew] = w_new[vr]
            n[vr] += 1
            hit = valid & reach & is_goal & (goal_idx < 0)
            goal_idx[hit] = n[hit] - 1
            # Rewire: exact test Cost(q_new) + d w(q) < Cost(q) (1 - 1e-6) on the candidates, then collisions.
            # The relative margin makes it a strict improvement; float32 sums along a path never decrease, so an
            # ancestor of q_new can never pass it (no cycles)
            if rew_b:
                rb, rj = np.concatenate(rew_b), np.concatenate(rew_j)
                cn = np.full(B, inf32, np.float32)
                cn[vr] = c_new
                g = offs.take(rb) + rj
                qx_, qy_ = Xf.take(g), Yf.take(g)
                de2 = np.subtract(qx_, newx.take(rb))  # the same operations as the pass
                de2 *= de2
                ey = np.subtract(qy_, newy.take(rb))
                ey *= ey
                de2 += ey
                de = np.sqrt(de2) * Wf.take(g)
                nc = de + cn.take(rb)
                keep = np.flatnonzero((nc < Ctf.take(g)) & (de2 <= r2))
                rb, rj, de, nc, qx_, qy_ = rb[keep], rj[keep], de[keep], nc[keep], qx_[keep], qy_[keep]
                if rb.size:
                    ok = np.flatnonzero(free(pbase.take(rb), newx.take(rb), newy.take(rb), qx_, qy_, t_rad, "after"))
                    rb, rj, de, nc = rb[ok], rj[ok], de[ok], nc[ok]
            else:
                rb = rj = np.zeros(0, np.int64)
            if rb.size:
                g = offs[rb] + rj
                np.subtract.at(nch, Pf[g], 1)
                gn = offs[rb] + n[rb] - 1
                Pf[g] = gn
                np.add.at(nch, gn, 1)
                Ef[g] = de
                Cf[g] = nc
                Ctf[g] = nc * shrink
                # propagate the new costs down the rewired subtrees, level by level (only nodes with children)
                nm1 = nm + 1
                prev = g[nch[g] > 0]
                while prev.size:
                    frontier[prev] = True
                    rws = np.unique(prev // M)
                    if 3 * len(rws) < B:  # few plans involved: scan only their rows
                        ch = frontier.take(P[rws, :nm1]).ravel()
                        lr, lj = np.divmod(np.flatnonzero(ch), nm1)
                        lr = rws[lr]
                    else:
                        ch = frontier.take(P[:, :nm1]).ravel()
                        lr, lj = np.divmod(np.flatnonzero(ch), nm1)
                    frontier[prev] = False
                    gc = offs[lr] + lj
                    Cf[gc] = Cf[Pf[gc]] + Ef[gc]
                    Ctf[gc] = Cf[gc] * shrink
                    prev = gc[nch[gc] > 0]
            if early:
                active, since, best_j = _early_stop(cfg, t, active, since, best_j, goal_idx, Cf, offs, stopped_at)
    finally:
        np.seterr(**err)

    # --- ExtractPath, J, ResampleAndNormalize ---
    results = []
    for b in range(B):
        status = OK
        path = np.zeros((0, 2))
        trace = None
        cost = np.inf
        if not usable[b]:
            status = NO_FREE_SPACE
        elif trivial[b]:
            path = np.stack([s_eff[b], g_eff[b]])
        elif goal_idx[b] < 0:
            status = NO_PATH
        else:
            idx = [int(goal_idx[b])]
            while idx[-1] != 0:
                idx.append(int(P[b, idx[-1]] - offs[b]))
            idx.reverse()
            path = np.stack([X[b, idx], Y[b, idx]], 1).astype(np.float64)
            path[0], path[-1] = s_eff[b], g_eff[b]
        if status == OK:
            cost = path_cost(path, cmap[b], eta=cfg.eta, c_max=cfg.c_max)
            trace = resample_normalize(path, cfg.num_points, W, H)
            status = (BOTH_SNAPPED if s_snap[b] and g_snap[b] else START_SNAPPED if s_snap[b]
                      else GOAL_SNAPPED if g_snap[b] else OK)
        results.append(PlanResult(path=path, cost=cost, trace=trace, status=status, iterations=int(stopped_at[b]),
                                  start_snapped=bool(s_snap[b]), goal_snapped=bool(g_snap[b]),
                                  start=s_eff[b].copy(), goal=g_eff[b].copy()))
    return results


def _early_stop(cfg, t, active, since, best_j, goal_idx, Cf, offs, stopped_at):
    """Per-plan patience counter, run after every iteration t (also when no plan of the batch moved)."""
    has = goal_idx >= 0
    jg = np.where(has, Cf[offs + np.maximum(goal_idx, 0)], np.inf)
    improved = jg < best_j * (1.0 - cfg.early_stop_tol)
    since = np.where(improved, 0, since + 1)
    best_j = np.minimum(best_j, jg)
    stop = active & has & (since >= cfg.early_stop)
    stopped_at[stop] = t + 1
    return active & ~stop, since, best_j


_ROUND0, _ROUNDF = 16, 8  # lazy choose-parent: candidates per plan in the first round, growth factor
_MARGIN = np.float32(1e-3)  # px, slack of the clearance certificate (float32 rounding of sample points)
def _edges_free(blocked: np.ndarray, clear: np.ndarray, W: int, H: int, base: np.ndarray, x0: np.ndarray,
                y0: np.ndarray, x1: np.ndarray, y1: np.ndarray, tk: np.ndarray, cert: str = "first",
                cover: np.ndarray | None = None) -> np.ndarray:
    """True where the segment (x0,y0)->(x1,y1) passes through no blocked pixel (C >= C_obs); one edge per row.
    ``blocked`` / ``clear`` are the batch's padded maps (``_pad``: [H + 1, W + 1] per plan, flat), ``base`` the
    plans' offsets into them (multiples of (H + 1) (W + 1)); ``cover`` the batch's ``_cover_tables`` (built
    from ``blocked`` if not given).
    Exact (a supercover traversal, ``_supercover_free``), with shortcuts that decide most edges earlier: edges
    shorter than the clearance of their end points (every point of the segment is then farther than that from
    any blocked pixel) are free; the others are sampled at the parameters tk[16::16], tk[4::4], then all of tk
    (16 m + 1 parameters in [0, 1]; small edge sets: all at once): a sample in a blocked pixel proves the
    edge blocked, consecutive samples whose clearances sum to more than their spacing prove the piece
    between them free; the few edges left undecided (free at every sample, but close to a blocked pixel)
    get the supercover traversal. ``cert``: the clearance certificate "first", "after" the first coarse level
    (edge sets that are mostly blocked, e.g. rewire candidates) or "none" (edges known to fail it).
    The shortcuts are conservative only within float32 rounding (~1e-4 px): a sample point computed in float32
    can land in a blocked pixel that the exact segment misses by less than that."""
    Wp = W + 1
    n = len(x0)
    ok = np.ones(n, bool)
    S = np.empty((4, n), np.float32)  # x0, y0, x1 - x0, y1 - y0 (one gather per level)
    S[0], S[1] = x0, y0
    np.subtract(x1, x0, out=S[2])
    np.subtract(y1, y0, out=S[3])
    sq = np.square(S[2:])
    ln = np.sqrt(np.add(sq[0], sq[1], out=sq[0]))
    todo = _cert(clear, Wp, base, x0, y0, x1, y1, ln) if cert == "first" else None
    if todo is not None and todo.size == 0:
        return ok
    m = n if todo is None else todo.size
    # the coarse levels leave out the sample at t = 0 (x0 itself, whose clearance enters the gap test below)
    levels = (tk[16::16], tk[4::4], tk[1:]) if m * len(tk) > _ONE_PASS else (tk[1:],)  # small: one level
    for li, sub in enumerate(levels):
        St, bs = (S, base) if todo is None else (S[:, todo], base[todo])
        # floor(p) in [0, W] x [0, H] (the padding repeats the last column and row: = min(floor(p), W - 1))
        P = np.multiply(St[2:, :, None], sub)
        P += St[:2, :, None]
        I = P.astype(np.int32)
        row = I[1]
        row *= Wp
        row += I[0]
        row += bs[:, None]
        hit = _rows_any(blocked.take(row))
        nh = np.flatnonzero(~hit)
        if todo is None:
            ok[hit] = False
            todo = nh
            if cert == "after" and li == 0 and todo.size:  # now the certificate, on the edges left
                c = _cert(clear, Wp, base[todo], x0[todo], y0[todo], x1[todo], y1[todo], ln[todo])
                todo = todo[c]
                nh = nh[c]
        else:
            ok[todo[hit]] = False
            todo = todo[nh]
        if todo.size == 0:
            return ok
        # free between consecutive samples (x0 first) whose clearances sum to more than their spacing: such
        # edges need no finer samples
        cl = clear.take(row[nh])
        gap = ln[todo] * np.float32(sub[0]) + _MARGIN
        pair = np.empty(cl.shape, np.float32)
        np.add(clear.take(base[todo] + _pixp(x0[todo], y0[todo], Wp)), cl[:, 0], out=pair[:, 0])
        np.add(cl[:, 1:], cl[:, :-1], out=pair[:, 1:])
        sure = _rows_all(pair > gap[:, None])
        todo = todo[~sure]
        if todo.size == 0:
            return ok
    if cover is None:
        cover = _cover_tables(_unpad(blocked, W, H))
    if todo is None:
        todo = np.arange(n)
    plan = base[todo] // (Wp * (H + 1))
    ok[todo] = _supercover_free(cover, W, H, plan, x0[todo], y0[todo], x1[todo], y1[todo])
    return ok


_DELTA = 1e-9  # px: crossings this close to a pixel corner count every pixel at that corner (float64 rounding)
_PM_DELTA = np.array([-_DELTA, _DELTA])[:, None, None, None]


def _cover_tables(blocked_BxHxW: np.ndarray) -> np.ndarray:
    """bool[B, 3, H + 2, W + 2] for ``_supercover_free``, each with a border of False (index r + 1, c + 1):
    plane 0 the blocked pixels, plane 1 at (r, X) "pixel (r, X - 1) or (r, X) blocked" (the two pixels beside
    the vertical grid line x = X in row r), plane 2 at (Y, c) "pixel (Y - 1, c) or (Y, c) blocked" (beside the
    horizontal line y = Y)."""
    B, H, W = blocked_BxHxW.shape
    t = np.zeros((B, 3, H + 2, W + 2), bool)
    t[:, 0, 1:H + 1, 1:W + 1] = blocked_BxHxW
    t[:, 1, 1:H + 1, 1:W + 1] = blocked_BxHxW  # line X = c: pixel c on its right
    t[:, 1, 1:H + 1, 2:W + 2] |= blocked_BxHxW  # line X = c + 1: pixel c on its left
    t[:, 2, 1:H + 1, 1:W + 1] = blocked_BxHxW
    t[:, 2, 2:H + 2, 1:W + 1] |= blocked_BxHxW
    return t


def _unpad(blockedp: np.ndarray, W: int, H: int) -> np.ndarray:
    return blockedp.reshape(-1, H + 1, W + 1)[:, :H, :W]


def _supercover_free(cover: np.ndarray, W: int, H: int, plan: np.ndarray, x0: np.ndarray, y0: np.ndarray,
                     x1: np.ndarray, y1: np.ndarray) -> np.ndarray:
    """True where no pixel that the segment (x0,y0)->(x1,y1) passes through is blocked (a supercover
    traversal; pixel (r, c) = [c, c+1) x [r, r+1)). Every pixel the segment enters after its first is entered
    through a grid line: at each crossing of a vertical line x = X (X integer, strictly between the end
    points' columns) at height y, the two pixels beside it in row floor(y) are looked up at once (cover plane
    1), likewise the horizontal lines (plane 2); with the first pixel this is the set of pixels the segment
    passes through, never fewer. Crossings are computed in float64 from the float32 end points (error
    ~1e-13 px); a crossing within _DELTA of a pixel corner looks up the rows (columns) on both sides, so the
    check is conservative only there. ``cover``: ``_cover_tables`` of the batch, flat or not; ``plan``: the
    plan of each edge."""
    cover = cover.reshape(-1)
    Wq = W + 2
    plane = (H + 2) * Wq
    b2 = plan.astype(np.int64) * (3 * plane)
    P = np.array([[x0, y0], [x1, y1]], np.float64)  # [end, axis (x, y), E]
    I = np.floor(P).astype(np.int64)
    first = b2 + (I[0, 1] + 1) * Wq + (I[0, 0] + 1)  # the first pixel (plane 0)
    cnt = np.abs(I[1] - I[0])  # lines x = X crossed (axis 0), lines y = Y (axis 1)
    K = int(cnt.max()) if cnt.size else 0
    if K == 0:
        return ~cover.take(first)
    pos = I[1] > I[0]
    A = (2 * pos - 1)[:, :, None] * np.arange(K)
    A += (I[0] + pos)[:, :, None]  # [2, E, K] the lines crossed, in order
    d = P[1] - P[0]
    slope = d[::-1] / np.where(cnt > 0, d, 1.0)  # d(other coordinate) / d(this one)
    cx = A - P[0][:, :, None]
    cx *= slope[:, :, None]
    cx += P[0, ::-1, :, None]  # the other coordinate at each crossing
    Q = np.floor(cx + _PM_DELTA).astype(np.int64)  # [2 (-delta, +delta), 2, E, K]
    # flat index in the cover tables (border offset 1): x = X lines in plane 1 at (row, X), y = Y in plane 2
    # at (Y, column); crossings past an edge's last one read index 0 of its plan (the border: False)
    Q *= np.array([Wq, 1])[:, None, None]  # the other coordinate's stride
    A *= np.array([1, Wq])[:, None, None]
    A += np.array([plane + Wq + 1, 2 * plane + Wq + 1])[:, None, None]
    Q += A
    Q *= np.arange(K) < cnt[:, :, None]
    Q += b2[:, None]
    return ~(cover.take(Q).any((0, 1, 3)) | cover.take(first))
    pos = i1 > i0
    k = np.arange(K)
    A = (i0 + pos)[:, :, None] + (2 * pos - 1)[:, :, None] * k  # [2, E, K] the lines crossed, in order
    d = p1 - p0
    slope = d[::-1] / np.where(cnt > 0, d, 1.0)  # d(other coordinate) / d(this one)
    cx = A - p0[:, :, None]
    cx *= slope[:, :, None]
    cx += p0[::-1, :, None]  # the other coordinate at each crossing
    lo = np.floor(cx - _DELTA).astype(np.int64)
    hi = np.floor(cx + _DELTA).astype(np.int64)
    # flat index in the cover tables (border offset 1): x = X lines in plane 1 at (row, X), y = Y in plane 2
    # at (Y, column); crossings past an edge's last one read index 0 of its plan (the border: False)
    mo = np.array([Wq, 1])[:, None, None]  # stride of the other coordinate, of the crossed one: the other
    base = A + 1
    base *= np.array([1, Wq])[:, None, None]
    base += np.array([plane + Wq, 2 * plane + 1])[:, None, None]
    valid = k < cnt[:, :, None]
    il = lo * mo
    il += base
    il *= valid
    il += b2[:, None]
    ih = hi * mo
    ih += base
    ih *= valid
    ih += b2[:, None]
    g = cover.take(il)
    g |= cover.take(ih)
    hit |= g.any(2).any(0)
    return ~hit


_ONE_PASS = 4096  # edge checks of at most this many coarse samples in all go straight to the traversal


def _first_of_runs(v: np.ndarray) -> np.ndarray:
    """Indices of the first element of each run of equal values in v (non-empty)."""
    f = np.empty(v.size, bool)
    f[0] = True
    np.not_equal(v[1:], v[:-1], out=f[1:])
    return np.flatnonzero(f)


def _cert(clear, Wp, base, x0, y0, x1, y1, ln):
    """Indices of the edges that the clearance certificate does not prove free."""
    c = clear.take(base + _pixp(x0, y0, Wp))
    c += clear.take(base + _pixp(x1, y1, Wp))
    return np.flatnonzero(c <= ln + _MARGIN)


def _pixp(x, y, Wp):
    """Flat index of the pixel containing (x, y) in a padded [H + 1, W + 1] map (x, y >= 0)."""
    r = y.astype(np.int32)
    r *= Wp
    r += x.astype(np.int32)
    return r


def _pad(a_BxHxW: np.ndarray) -> np.ndarray:
    """[B, H + 1, W + 1], the last column and row repeated: a[min(r, H - 1), min(c, W - 1)] at (r, c)."""
    B, H, W = a_BxHxW.shape
    out = np.empty((B, H + 1, W + 1), a_BxHxW.dtype)
    out[:, :H, :W] = a_BxHxW
    out[:, :H, W] = a_BxHxW[:, :, W - 1]
    out[:, H] = out[:, H - 1]
    return out


_ONES8 = np.ones(8, bool).view(np.uint64)[0]


def _rows_any(g: np.ndarray) -> np.ndarray:
    """g.any(1) for a C-contiguous bool [E, w]; rows of 8k bytes are read as k uint64 (any(1) on short rows is
    slow in NumPy)."""
    if g.shape[1] % 8:
        return g.any(1)
    v = g.view(np.uint64)
    acc = v[:, 0]
    for j in range(1, v.shape[1]):
        acc = acc | v[:, j]
    return acc != 0


def _rows_all(g: np.ndarray) -> np.ndarray:
    """g.all(1) for a C-contiguous bool [E, w] (see _rows_any)."""
    if g.shape[1] % 8:
        return g.all(1)
    v = g.view(np.uint64)
    acc = v[:, 0]
    for j in range(1, v.shape[1]):
        acc = acc & v[:, j]
    return acc == _ONES8


_SKIP_CONNECTED_GOAL = True  # skip goal samples once the goal is a node (False: one sample per step; same plans)
_MASK_PASS = None  # None: radius mask in the node pass on large maps only; True / False force it (same plans)
_BLOCK = 1 << 16  # elements per block of the row-blocked passes over the nodes (temporaries stay in L2)


def _clearance(blocked_BxHxW: np.ndarray, pad: bool = False) -> np.ndarray:
    """f32[B, H, W]: a lower bound on the distance from any point of a pixel to any blocked pixel (the
    Euclidean distance between pixel centres minus sqrt(2)), 1e9 on maps without blocked pixels; ``pad``: as
    ``_pad`` of that, [B, H + 1, W + 1], written in place."""
    B, H, W = blocked_BxHxW.shape
    out = np.full((B, H + pad, W + pad), 1e9, np.float32)
    for b, blk in enumerate(blocked_BxHxW):
        if blk.any():
            out[b, :H, :W] = np.maximum(distance_transform_edt(~blk) - np.sqrt(2.0), 0.0)
    if pad:
        out[:, :H, W] = out[:, :H, W - 1]
        out[:, H] = out[:, H - 1]
    return out


def _pix(x: np.ndarray, y: np.ndarray, w: int, h: int) -> np.ndarray:
    col = np.minimum(np.asarray(x).astype(np.int64), w - 1)
    row = np.minimum(np.asarray(y).astype(np.int64), h - 1)
    return row * w + col
