"""The steps of CE-RRT*'s Algorithm 1 over a lockstep-batched tree (driven by ``rrt_star.plan_batch``).

B plans advance together; every function below serves the whole batch with NumPy operations along each
plan's own row, so that a plan's result depends only on its own inputs (module docstring of rrt_star.py,
which also explains the performance tricks kept here). One lockstep step of the driver:

    sample        q_rand of each plan (``draw_samples`` draws them all up front, ``sample`` picks this step's)
    nearest       q_near, and in the same pass over the nodes the unconstrained choose-parent argmin and
                  the rewire candidates (a superset) where q_rand is within one step
    steer         q_new = q_near + min(1, step / d) (q_rand - q_near)   (then CollisionFree(q_near, q_new))
    near_far      the same quantities for plans whose q_new falls short of q_rand
    choose_parent the cheapest candidate of Q_near whose edge to q_new is free (exact and lazy)
    add_node      q_new with that parent; the goal node once a goal sample reaches g
    rewire        parent(q) = q_new where that is cheaper and free, costs pushed down the subtrees
    extract_path  the path of a plan's goal node, root first
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from data_pipeline.rrt_edges import Maps, rows_any, uncertified

_FAR = np.float32(1e6)  # position of unused node slots
_INF32 = np.float32(np.inf)
_SHRINK = np.float32(1.0 - 1e-6)  # Ct = C (1 - 1e-6), the rewire threshold
_ROUND0, _ROUNDF = 16, 8  # lazy choose-parent: candidates per plan in the first round, growth factor
_MASK_PASS = None  # None: radius mask in the node pass on large maps only; True / False force it (same plans)
_BLOCK = 1 << 16  # elements per block of the row-blocked passes over the nodes (temporaries stay in L2)


class Tree(NamedTuple):
    """B trees in preallocated [B, M] arrays (M = iterations + 1 node slots; unused slots parked at _FAR, so
    plain vectorised distances need no masks), updated in place. ``*f`` fields are flat views of the [B, M]
    arrays; node (b, j) is flat index offs[b] + j."""

    x: np.ndarray  # f32[B, M] node positions [px]
    y: np.ndarray
    cost: np.ndarray  # f32[B, M] Cost(q), cost-to-come
    edge: np.ndarray  # f32[B, M] cost of the edge from the parent
    w: np.ndarray  # f32[B, M] w(q) of eq. 14 at the node
    parent: np.ndarray  # i32[B, M] parent as a flat index (root: itself)
    thr: np.ndarray  # f32[B, M] Cost(q) (1 - 1e-6), the rewire threshold
    xf: np.ndarray
    yf: np.ndarray
    costf: np.ndarray
    edgef: np.ndarray
    wf: np.ndarray
    parentf: np.ndarray
    thrf: np.ndarray
    n: np.ndarray  # i64[B] nodes per tree
    goal: np.ndarray  # i64[B] the goal node's index in its row, -1 while none
    nch: np.ndarray  # i64[B * M] children per node
    frontier: np.ndarray  # bool[B * M] scratch of the cost propagation
    offs: np.ndarray  # i32[B] row offsets b M
    rows: np.ndarray  # arange(B)


class Work(NamedTuple):
    """Per-step quantities of the batch, in buffers reused across steps."""

    near: np.ndarray  # i64[B] q_near's index
    near_d2: np.ndarray  # f32[B] d(q_near, q_rand)^2
    best: np.ndarray  # i64[B] the choose-parent candidate
    outr: np.ndarray  # bool[B] plans for the lazy choose-parent search
    cand: np.ndarray  # f32[B, M] this step's Cost(q) + d w(q_new); beyond a tree: +inf or >= ~1e6 (parked)
    wa: np.ndarray  # work buffers of the node pass (blocks of ~_BLOCK elements stay in cache)
    wb: np.ndarray
    wm: np.ndarray


class Params(NamedTuple):
    """The config as the steps use it (float32 where the arithmetic is float32)."""

    step: np.float32
    r2: np.float32  # radius^2
    wscale: np.float32  # eta / C_max
    t_step: np.ndarray  # sample parameters of steer edges (spacing <= check_resolution)
    t_rad: np.ndarray  # of edges up to the radius
    masked: bool  # radius mask in the node pass
    bounded: int  # max_parent_checks (0: exact choose-parent)
    lim_rank: int  # ranks checked after the first candidate


class Samples(NamedTuple):
    """Every iteration's sample, [T, B]; ``nxt`` [T + 1, B]: the first non-goal sample >= i, or T (None: one
    sample per lockstep step)."""

    is_goal: np.ndarray
    qx: np.ndarray
    qy: np.ndarray
    nxt: np.ndarray | None


def make_params(cfg, W: int, H: int, M: int) -> Params:
    """``Params`` of an RRTConfig on [H, W] maps, trees of M node slots."""
    k_step = 16 * int(np.ceil(cfg.step / cfg.check_resolution / 16)) + 1  # spacing <= check_resolution
    k_rad = 16 * int(np.ceil(cfg.radius / cfg.check_resolution / 16)) + 1
    # radius mask in the pass only where the radius leaves out much of the map (else the unmasked argmin
    # nearly always lies inside it, and the mask costs more than the few plans it sends to the lazy search)
    masked = W * W + H * H > (2.0 * cfg.radius) ** 2 if _MASK_PASS is None else _MASK_PASS
    return Params(step=np.float32(cfg.step), r2=np.float32(cfg.radius**2), wscale=np.float32(cfg.eta / cfg.c_max),
                  t_step=np.linspace(0.0, 1.0, k_step, dtype=np.float32),
                  t_rad=np.linspace(0.0, 1.0, k_rad, dtype=np.float32), masked=masked,
                  bounded=cfg.max_parent_checks, lim_rank=cfg.max_parent_checks - 1 if cfg.max_parent_checks else M)


def init_tree(start_Bx2: np.ndarray, w_root: np.ndarray, M: int) -> tuple[Tree, Work]:
    """Trees of one node each (the start, with w(start) ``w_root``) and their step buffers."""
    B = len(start_Bx2)
    X = np.full((B, M), _FAR, np.float32)
    Y = np.full((B, M), _FAR, np.float32)
    C = np.zeros((B, M), np.float32)
    E = np.zeros((B, M), np.float32)
    Wn = np.ones((B, M), np.float32)
    P = np.zeros((B, M), np.int32)
    Ct = np.zeros((B, M), np.float32)
    rows = np.arange(B)
    offs = (rows * M).astype(np.int32)
    P[:] = offs[:, None]
    X[:, 0] = start_Bx2[:, 0]
    Y[:, 0] = start_Bx2[:, 1]
    Wn[:, 0] = w_root
    flat = [a.reshape(-1) for a in (X, Y, C, E, Wn, P, Ct)]
    tree = Tree(X, Y, C, E, Wn, P, Ct, *flat, n=np.ones(B, np.int64), goal=np.full(B, -1, np.int64),
                nch=np.zeros(B * M, np.int64), frontier=np.zeros(B * M, bool), offs=offs, rows=rows)
    work = Work(near=np.zeros(B, np.int64), near_d2=np.zeros(B, np.float32), best=np.zeros(B, np.int64),
                outr=np.zeros(B, bool), cand=np.full((B, M), np.inf, np.float32),
                wa=np.empty(max(_BLOCK, M), np.float32), wb=np.empty(max(_BLOCK, M), np.float32),
                wm=np.empty(max(_BLOCK, M), bool))
    return tree, work


# ----------------------------------------------------------------------------------------------------
# Sample


def draw_samples(seeds: list, goal_Bx2: np.ndarray, p_goal: float, T: int, W: int, H: int, skip: bool) -> Samples:
    """Sample(Omega, g, p_goal) for every iteration at once: plan b draws only from default_rng(seeds[b]),
    (u0, u1, u2) per iteration: q_rand = g if u0 < p_goal, else (u1 W, u2 H). ``skip``: with the table of
    the next non-goal sample (goal samples of a plan whose goal is a node change nothing: skipped)."""
    B = len(seeds)
    U = np.empty((B, T, 3), np.float32)
    for b in range(B):
        U[b] = np.random.default_rng(seeds[b]).random((T, 3), dtype=np.float32)
    gx = goal_Bx2[:, 0].astype(np.float32)
    gy = goal_Bx2[:, 1].astype(np.float32)
    is_goal = U[:, :, 0] < p_goal
    qx = np.where(is_goal, gx[:, None], U[:, :, 1] * np.float32(W)).T.copy()  # [T, B]
    qy = np.where(is_goal, gy[:, None], U[:, :, 2] * np.float32(H)).T.copy()
    is_goal = is_goal.T.copy()
    del U
    nxt = None
    if skip:
        nxt = np.where(is_goal, T, np.arange(T)[:, None])
        nxt = np.vstack([np.minimum.accumulate(nxt[::-1], axis=0)[::-1], np.full((1, B), T, nxt.dtype)])
    return Samples(is_goal, qx, qy, nxt)


def sample(smp: Samples, t: int, ptr: np.ndarray, rows: np.ndarray):
    """(is_goal, q_rand x, y) of this lockstep step t: sample t, or with skipping each plan's sample ``ptr``."""
    if smp.nxt is None:
        return smp.is_goal[t], smp.qx[t], smp.qy[t]
    si = np.minimum(ptr, len(smp.qx) - 1)
    return smp.is_goal[si, rows], smp.qx[si, rows], smp.qy[si, rows]


# ----------------------------------------------------------------------------------------------------
# Nearest (one pass over the nodes), Steer


def _sq_dist(xs, ys, px, py, out, tmp):
    """out = (xs - px)^2 + (ys - py)^2 in float32, the same operations everywhere (bitwise equal)."""
    np.subtract(xs, px, out=out)
    np.multiply(out, out, out=out)
    np.subtract(ys, py, out=tmp)
    np.multiply(tmp, tmp, out=tmp)
    out += tmp
    return out


def nearest(tree: Tree, work: Work, maps: Maps, prm: Params, qx, qy, active, nm: int) -> tuple[list, list]:
    """Nearest: q_near of every active plan (``work.near``, ``work.near_d2``), and where q_rand is within one
    step (q_new = q_rand, the usual case once the tree covers the map) in the same pass over the nodes: Q_near,
    the unconstrained argmin of Cost(q) + d w(q_new) (choose-parent, ``work.best``, the candidates in
    ``work.cand``) and the rewire candidates {q : d w(q) + min cand < Cost(q)}, a superset of the exact rewire
    test (Cost(q_new) >= min cand; float32 rounding is monotone), returned as lists of (plan, node) arrays.
    Blocks of plans, each up to its own largest tree (the slots beyond are parked far away), keep temporaries
    in cache. (One function with the block loop inside: it runs ~20 times per step on 256 px maps, where a
    call per block cost measurable time.)"""
    B = len(qx)
    rb_ = max(1, min(B, _BLOCK // nm))  # plans per block
    w_q = np.float32(1.0) + prm.wscale * maps.cost_at(qx, qy)  # w(q_rand)
    rew_b, rew_j = [], []
    X, Y, C, Wn, CB, n = tree.x, tree.y, tree.cost, tree.w, work.cand, tree.n
    wa, wb, wm, near_i, near_d2, best, outr = work.wa, work.wb, work.wm, work.near, work.near_d2, work.best, work.outr
    step, r2, masked = prm.step, prm.r2, prm.masked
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
        d2 = _sq_dist(X[a:e, :nb], Y[a:e, :nb], qx[a:e, None], qy[a:e, None],
                      wa[: k * nb].reshape(k, nb), wb[: k * nb].reshape(k, nb))
        ni = d2.argmin(1)
        near_i[a:e] = ni
        nd = d2[ar, ni]
        near_d2[a:e] = nd
        rch = np.sqrt(nd) <= step  # = reach in steer
        if not rch.any():
            continue
        # small maps (the radius covers most of the tree): choose-parent argmin over all nodes, without the
        # radius; where it lies inside the radius it is also the argmin over Q_near (same minimum, same first
        # index); plans where it lies outside (`outr`) get the lazy choose-parent search, which applies the
        # radius. Large maps: d = +inf outside the radius (d / 1 inside, d / 0 outside)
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
        cm[~(rch & active[a:e])] = _INF32
        # rewire superset: the exact test fl(fl(d w(q)) + Cost(q_new)) < Cost(q) (1 - 1e-6) implies
        # fl(fl(d w(q)) + cm) < Cost(q), as Cost(q_new) >= cm and float32 rounding is monotone (nodes outside
        # the radius may pass; the exact test drops them)
        newc = np.multiply(dn, Wn[a:e, :nb], out=wa[: k * nb].reshape(k, nb))
        newc += cm[:, None]
        msk = np.less(newc, cb, out=wm[: k * nb].reshape(k, nb))
        f = np.flatnonzero(msk)
        if f.size:
            fb, fj = np.divmod(f, nb)
            rew_b.append(fb + a)
            rew_j.append(fj)
    return rew_b, rew_j


def steer(tree: Tree, work: Work, qx, qy, step: np.float32):
    """Steer: (d(q_near, q_rand), q_near x, y, reach = d <= step, q_new x, y) of every plan."""
    dist = np.sqrt(work.near_d2)
    nx, ny = tree.x[tree.rows, work.near], tree.y[tree.rows, work.near]
    reach = dist <= step
    sc = np.where(reach, np.float32(1.0), step / np.maximum(dist, np.float32(1e-12)))
    newx = np.where(reach, qx, nx + (qx - nx) * sc).astype(np.float32)
    newy = np.where(reach, qy, ny + (qy - ny) * sc).astype(np.float32)
    return dist, nx, ny, reach, newx, newy


def _near_costs(tree: Tree, prm: Params, rows, nm: int, newx, newy, w_new):
    """dn (distance to q_new, +inf outside the radius) and cand = Cost(q) + dn w(q_new) for some plans."""
    k = len(rows)
    d2 = _sq_dist(tree.x[rows, :nm], tree.y[rows, :nm], newx[rows, None], newy[rows, None],
                  np.empty((k, nm), np.float32), np.empty((k, nm), np.float32))
    d2[d2 > prm.r2] = _INF32
    np.sqrt(d2, out=d2)
    return d2, d2 * w_new[rows, None] + tree.cost[rows, :nm]


def near_far(tree: Tree, work: Work, prm: Params, valid, reach, newx, newy, w_new, rew: tuple[list, list]) -> None:
    """The node pass's quantities for the plans whose q_new falls short of q_rand (their rewire candidates
    appended to ``rew``); with the bounded search, the choose-parent argmin redone inside the radius."""
    outr = work.outr
    outr &= valid & reach  # the pass's argmin is outside the radius: the lazy search finds the cheapest free
    if prm.bounded and outr.any():  # one inside; bounded search: redo the argmin
        redo = np.flatnonzero(work.outr)
        work.best[redo] = _near_costs(tree, prm, redo, int(tree.n[redo].max()), newx, newy, w_new)[1].argmin(1)
        work.outr[:] = False
    far = np.flatnonzero(valid & ~reach)
    if far.size:
        nbf = int(tree.n[far].max())
        dn, cand = _near_costs(tree, prm, far, nbf, newx, newy, w_new)
        work.cand[far, :nbf] = cand
        bi = cand.argmin(1)
        work.best[far] = bi
        cm = cand[np.arange(far.size), bi]
        f = np.flatnonzero(dn * tree.w[far, :nbf] + cm[:, None] < tree.thr[far, :nbf])
        if f.size:
            fb, fj = np.divmod(f, nbf)
            rew[0].append(far[fb])
            rew[1].append(fj)


# ----------------------------------------------------------------------------------------------------
# Choose parent


def choose_parent(tree: Tree, work: Work, maps: Maps, prm: Params, valid, newx, newy, nm: int) -> None:
    """The cheapest candidate of Q_near whose edge to q_new is free, into ``work.best`` (q_near is known to
    be free): the pass's argmin if its edge is free, else the lazy search (``_lazy_parent``)."""
    best, outr = work.best, work.outr
    pending = valid & (best != work.near) & ~outr
    if not (pending.any() or outr.any()):
        return
    r = np.flatnonzero(pending)
    ok = maps.free(maps.pbase[r], tree.x[r, best[r]], tree.y[r, best[r]], newx[r], newy[r], prm.t_rad)
    outr[r[~ok]] = True
    rows = np.flatnonzero(outr)
    if rows.size and prm.lim_rank <= 0:
        best[rows] = work.near[rows]  # bounded search: fall back to q_near (free)
    elif rows.size:
        best[rows] = _lazy_parent(tree, work, maps, prm, rows, newx, newy, nm)


def _lazy_parent(tree: Tree, work: Work, maps: Maps, prm: Params, rows, newx, newy, nm: int) -> np.ndarray:
    """Choose-parent of the plans ``rows``: of the candidates no dearer than q_near, cheapest first (ties: lower
    index), the first free one, checked lazily in rounds of _ROUND0, x _ROUNDF, ... per plan."""
    near = work.near
    nr = len(rows)
    ar = np.arange(nr)
    cr = work.cand[rows, :nm]  # valid up to each plan's tree size, not masked by the radius
    lim = cr[ar, near[rows]]
    cr[ar, work.best[rows]] = _INF32  # checked: blocked (or outside the radius)
    fl = np.flatnonzero(cr <= lim[:, None])  # includes q_near
    cv = cr.ravel()[fl]
    li, lj = np.divmod(fl, nm)
    rl = rows[li]
    gl = tree.offs[rl] + lj
    bx, by = tree.xf.take(gl), tree.yf.take(gl)
    ex = np.subtract(bx, newx.take(rl))  # Q_near: d^2 <= r^2, the same operations as the pass
    ex *= ex
    ey = np.subtract(by, newy.take(rl))
    ey *= ey
    ex += ey
    keep = ex <= prm.r2
    li, lj, cv, rl, bx, by = li[keep], lj[keep], cv[keep], rl[keep], bx[keep], by[keep]
    res = near[rows].copy()
    if not prm.bounded:
        res, li, lj = _known_free_bound(maps, prm, near, li, lj, cv, rl, bx, by, newx, newy)
    else:
        # by plan, then cost, then index: one stable sort of (plan << 32 | float32 bits of cost), costs being
        # finite and >= +0 (their bit patterns order as the values)
        o = np.argsort((li << 32) | cv.view(np.int32).astype(np.int64), kind="stable")
        li, lj = li[o], lj[o]
    _check_rounds(tree, maps, prm, rows, near, li, lj, res, newx, newy)
    return res


def _first_of_runs(v: np.ndarray) -> np.ndarray:
    """Indices of the first element of each run of equal values in v (non-empty)."""
    f = np.empty(v.size, bool)
    f[0] = True
    np.not_equal(v[1:], v[:-1], out=f[1:])
    return np.flatnonzero(f)


def _known_free_bound(maps: Maps, prm: Params, near, li, lj, cv, rl, bx, by, newx, newy):
    """Exact search: known free are q_near and the edges the clearance certificate proves free. The answer is
    the first known-free one of each plan in (cost, index) order or a cheaper one: (that first one per plan,
    the cheaper candidates that survive a sample filter, sorted by plan, cost, index) as (res, li, lj)."""
    nx_, ny_ = newx.take(rl), newy.take(rl)
    ex, ey = nx_ - bx, ny_ - by
    kf = np.ones(len(li), bool)
    kf[uncertified(maps.clear, maps.W + 1, maps.pbase.take(rl), bx, by, nx_, ny_, np.sqrt(ex * ex + ey * ey))] = False
    kf |= lj == near.take(rl)
    # (cost, index) as one int64: float32 bits of the cost (finite, >= +0: they order as the values) above the
    # index (< 2**31)
    key = cv.view(np.int32).astype(np.int64)
    key <<= 31
    key |= lj
    thr = np.minimum.reduceat(np.where(kf, key, np.iinfo(np.int64).max), _first_of_runs(li))
    res = thr & (2**31 - 1)  # one per plan (q_near is always a candidate), in plan order
    keep = np.flatnonzero(key < thr[li])
    li, lj, key, rl, bx, by, nx_, ny_ = (v[keep] for v in (li, lj, key, rl, bx, by, nx_, ny_))
    # drop those with a blocked sample at t = 1/8, 2/8, .., 1 of their edge (sample points of the full check,
    # so such edges are blocked; a certified edge has none, so the first known-free one is the same with or
    # without this filter)
    tq = prm.t_rad[16::16]
    px = bx[:, None] + (nx_ - bx)[:, None] * tq
    py = by[:, None] + (ny_ - by)[:, None] * tq
    row = py.astype(np.int32)
    row *= maps.W + 1
    row += px.astype(np.int32)
    row += maps.pbase.take(rl)[:, None]
    keep = ~rows_any(maps.blocked.take(row))
    li, lj, key = li[keep], lj[keep], key[keep]
    o = np.lexsort((key, li))  # by plan, then cost, then index
    return res, li[o], lj[o]


def _check_rounds(tree: Tree, maps: Maps, prm: Params, rows, near, li, lj, res, newx, newy) -> None:
    """Check the sorted candidates (li, lj) in rounds of growing size per plan, up to ``prm.lim_rank`` ranks;
    each plan's first free one into ``res``."""
    nr = len(rows)
    done = np.zeros(nr, bool)
    rank = np.arange(len(li)) - np.searchsorted(li, np.arange(nr))[li]
    lo, kk = 0, _ROUND0
    while lo < prm.lim_rank:
        hi = min(lo + kk, prm.lim_rank)
        s = np.flatnonzero((rank >= lo) & (rank < hi))
        s = s[~done[li[s]]]
        if s.size == 0:
            break
        pi, pj = li[s], lj[s]
        rr = rows[pi]
        if prm.bounded:
            okk = pj == near[rr]
            chk = np.flatnonzero(~okk)
            if chk.size:
                rc = rr[chk]
                okk[chk] = maps.free(maps.pbase[rc], tree.x[rc, pj[chk]], tree.y[rc, pj[chk]], newx[rc], newy[rc],
                                     prm.t_rad)
        else:  # none known free (none proven free by the certificate)
            okk = maps.free(maps.pbase[rr], tree.x[rr, pj], tree.y[rr, pj], newx[rr], newy[rr], prm.t_rad, "none")
        fs = s[okk]  # sorted by plan, then cost
        if fs.size:
            fr = li[fs]
            first = _first_of_runs(fr)
            res[fr[first]] = lj[fs[first]]
            done[fr[first]] = True
        lo, kk = hi, kk * _ROUNDF


# ----------------------------------------------------------------------------------------------------
# Add the node, Rewire


def add_node(tree: Tree, work: Work, valid, reach, is_goal, newx, newy, w_new):
    """q_new into the tree of every valid plan, with parent ``work.best``: (those plans, Cost(q_new)). A goal
    sample that reached g makes q_new the goal node (the first only; it keeps improving by rewiring)."""
    vr = np.flatnonzero(valid)
    gnew = tree.offs[vr] + tree.n[vr]
    bv = work.best[vr]
    ex = tree.x[vr, bv] - newx[vr]  # d(q_best, q_new), bitwise equal to the node pass
    ey = tree.y[vr, bv] - newy[vr]
    ex *= ex
    ey *= ey
    ex += ey
    e_new = np.sqrt(ex) * w_new[vr]
    c_new = e_new + tree.cost[vr, bv]
    tree.xf[gnew] = newx[vr]
    tree.yf[gnew] = newy[vr]
    tree.parentf[gnew] = tree.offs[vr] + bv
    tree.nch[tree.offs[vr] + bv] += 1  # parents are distinct across rows
    tree.edgef[gnew] = e_new
    tree.costf[gnew] = c_new
    tree.thrf[gnew] = c_new * _SHRINK
    tree.wf[gnew] = w_new[vr]
    tree.n[vr] += 1
    hit = valid & reach & is_goal & (tree.goal < 0)
    tree.goal[hit] = tree.n[hit] - 1
    return vr, c_new


def rewire(tree: Tree, maps: Maps, prm: Params, vr, c_new, newx, newy, rew: tuple[list, list], nm: int) -> None:
    """Rewire: parent(q) = q_new for the candidates ``rew`` that pass the exact test Cost(q_new) + d w(q) <
    Cost(q) (1 - 1e-6) and whose edge is free; their subtrees' costs follow. The relative margin makes it a
    strict improvement; float32 sums along a path never decrease, so an ancestor of q_new can never pass it
    (no cycles). Simultaneous rewiring of all improving neighbours equals sequential rewiring in the order
    "descendants first"."""
    if not rew[0]:
        return
    rb, rj = np.concatenate(rew[0]), np.concatenate(rew[1])
    cn = np.full(len(tree.n), _INF32, np.float32)
    cn[vr] = c_new
    g = tree.offs.take(rb) + rj
    qx_, qy_ = tree.xf.take(g), tree.yf.take(g)
    de2 = np.subtract(qx_, newx.take(rb))  # the same operations as the pass
    de2 *= de2
    ey = np.subtract(qy_, newy.take(rb))
    ey *= ey
    de2 += ey
    de = np.sqrt(de2) * tree.wf.take(g)
    nc = de + cn.take(rb)
    keep = np.flatnonzero((nc < tree.thrf.take(g)) & (de2 <= prm.r2))
    rb, rj, de, nc, qx_, qy_ = rb[keep], rj[keep], de[keep], nc[keep], qx_[keep], qy_[keep]
    if not rb.size:
        return
    ok = np.flatnonzero(maps.free(maps.pbase.take(rb), newx.take(rb), newy.take(rb), qx_, qy_, prm.t_rad, "after"))
    rb, rj, de, nc = rb[ok], rj[ok], de[ok], nc[ok]
    if not rb.size:
        return
    g = tree.offs[rb] + rj
    np.subtract.at(tree.nch, tree.parentf[g], 1)
    gn = tree.offs[rb] + tree.n[rb] - 1
    tree.parentf[g] = gn
    np.add.at(tree.nch, gn, 1)
    tree.edgef[g] = de
    tree.costf[g] = nc
    tree.thrf[g] = nc * _SHRINK
    _propagate(tree, g, nm)


def _propagate(tree: Tree, g: np.ndarray, nm: int) -> None:
    """Push the new costs of the rewired nodes ``g`` down their subtrees, level by level (only nodes with
    children): exact costs at every iteration, as OMPL's RRTstar keeps them."""
    B, M = tree.parent.shape
    nm1 = nm + 1
    prev = g[tree.nch[g] > 0]
    while prev.size:
        tree.frontier[prev] = True
        rws = np.unique(prev // M)
        if 3 * len(rws) < B:  # few plans involved: scan only their rows
            ch = tree.frontier.take(tree.parent[rws, :nm1]).ravel()
            lr, lj = np.divmod(np.flatnonzero(ch), nm1)
            lr = rws[lr]
        else:
            ch = tree.frontier.take(tree.parent[:, :nm1]).ravel()
            lr, lj = np.divmod(np.flatnonzero(ch), nm1)
        tree.frontier[prev] = False
        gc = tree.offs[lr] + lj
        tree.costf[gc] = tree.costf[tree.parentf[gc]] + tree.edgef[gc]
        tree.thrf[gc] = tree.costf[gc] * _SHRINK
        prev = gc[tree.nch[gc] > 0]


# ----------------------------------------------------------------------------------------------------
# Early stopping, ExtractPath


def early_stop(tree: Tree, patience: int, tol: float, t: int, active, since, best_j, stopped_at):
    """Per-plan patience counter, run after every iteration t (also when no plan of the batch moved): a plan
    with a path stops once its J has not improved by more than ``tol`` for ``patience`` iterations."""
    has = tree.goal >= 0
    jg = np.where(has, tree.costf[tree.offs + np.maximum(tree.goal, 0)], np.inf)
    improved = jg < best_j * (1.0 - tol)
    since = np.where(improved, 0, since + 1)
    best_j = np.minimum(best_j, jg)
    stop = active & has & (since >= patience)
    stopped_at[stop] = t + 1
    return active & ~stop, since, best_j


def extract_path(tree: Tree, b: int) -> np.ndarray:
    """ExtractPath: the nodes from plan b's root to its goal node, f64[m, 2] [x, y] (the goal must be a node)."""
    idx = [int(tree.goal[b])]
    while idx[-1] != 0:
        idx.append(int(tree.parent[b, idx[-1]] - tree.offs[b]))
    idx.reverse()
    return np.stack([tree.x[b, idx], tree.y[b, idx]], 1).astype(np.float64)
