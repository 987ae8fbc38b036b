"""Edge and raster checks of CE-RRT* (data_pipeline/rrt_star.py): is a segment free, the cost under a point.

An edge (segment) is free iff no pixel it passes through is blocked (C >= C_obs), pixel (r, c) covering
[c, c+1) x [r, r+1). ``edges_free`` decides this exactly, with shortcuts that decide most edges early: the
clearance certificate (an edge shorter than the sum of its end points' clearances, a lower bound on the
distance to any blocked pixel from a distance transform, is free), then samples at coarse-to-fine levels
(a sample in a blocked pixel proves the edge blocked, consecutive samples whose clearances cover the gap
between them prove that piece free), and only for the edges left undecided the supercover traversal
(``supercover_free``) of the grid lines the segment crosses. The tables these read are built once per
batch (``build_maps``): the obstacles and the clearance padded to [H + 1, W + 1] (so that floor(p) needs
no clamping) and the cover tables of the traversal, all flat over the batch with per-plan offsets.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.ndimage import distance_transform_edt


class Maps(NamedTuple):
    """The rasters of a batch of B plans on [H, W] maps, flat over the batch (built by ``build_maps``)."""

    cost: np.ndarray  # f32[B * H * W], C_e
    cbase: np.ndarray  # i32[B], each plan's offset into ``cost`` (b H W)
    blocked: np.ndarray  # bool[B * (H + 1) * (W + 1)], C >= C_obs, padded (``pad_last``)
    clear: np.ndarray  # f32, the same layout: the clearance (``clearance``)
    pbase: np.ndarray  # i32[B], each plan's offset into ``blocked`` / ``clear`` (b (H + 1) (W + 1))
    cover: np.ndarray  # bool, ``cover_tables`` of the obstacles, flat
    W: int
    H: int

    def free(self, base: np.ndarray, x0: np.ndarray, y0: np.ndarray, x1: np.ndarray, y1: np.ndarray,
             tk: np.ndarray, cert: str = "first") -> np.ndarray:
        """``edges_free`` on these maps; ``base``: the plans' offsets (rows of ``pbase``)."""
        return edges_free(self.blocked, self.clear, self.W, self.H, base, x0, y0, x1, y1, tk, cert, self.cover)

    def cost_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """C_e at one point per plan (all B plans): the pixel containing (x, y)."""
        return self.cost[self.cbase + pix(x, y, self.W, self.H)]


def build_maps(cmap_BxHxW: np.ndarray, c_obs: float) -> Maps:
    """The edge-check tables of a batch of f32 cost maps (C_e >= C_obs is blocked)."""
    B, H, W = cmap_BxHxW.shape
    rows = np.arange(B)
    if B * H * W >= 2**31:
        raise ValueError(f"cost_maps: batch too large ({B} x {H} x {W} pixels); split it below 2**31 pixels")
    cflat = cmap_BxHxW.reshape(-1)
    blocked = cflat >= np.float32(c_obs)  # the planner's obstacle set, flat over the batch
    blockedp = pad_last(blocked.reshape(B, H, W)).reshape(-1)
    clearp = clearance(blocked.reshape(B, H, W), pad=True).reshape(-1)
    if B * (H + 1) * (W + 1) >= 2**31:
        raise ValueError(f"cost_maps: batch too large ({B} x {H} x {W} pixels); split it below 2**31 pixels")
    return Maps(cost=cflat, cbase=(rows * H * W).astype(np.int32), blocked=blockedp, clear=clearp,
                pbase=(rows * (H + 1) * (W + 1)).astype(np.int32),
                cover=cover_tables(blocked.reshape(B, H, W)).reshape(-1), W=W, H=H)


_MARGIN = np.float32(1e-3)  # px, slack of the clearance certificate (float32 rounding of sample points)
_ONE_PASS = 4096  # edge checks of at most this many coarse samples in all go straight to the traversal


def edges_free(blocked: np.ndarray, clear: np.ndarray, W: int, H: int, base: np.ndarray, x0: np.ndarray,
               y0: np.ndarray, x1: np.ndarray, y1: np.ndarray, tk: np.ndarray, cert: str = "first",
               cover: np.ndarray | None = None) -> np.ndarray:
    """True where the segment (x0,y0)->(x1,y1) passes through no blocked pixel (C >= C_obs); one edge per row.
    ``blocked`` / ``clear`` are the batch's padded maps (``pad_last``: [H + 1, W + 1] per plan, flat), ``base`` the
    plans' offsets into them (multiples of (H + 1) (W + 1)); ``cover`` the batch's ``cover_tables`` (built
    from ``blocked`` if not given).
    Exact (a supercover traversal, ``supercover_free``), with shortcuts that decide most edges earlier: edges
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
    todo = uncertified(clear, Wp, base, x0, y0, x1, y1, ln) if cert == "first" else None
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
        hit = rows_any(blocked.take(row))
        nh = np.flatnonzero(~hit)
        if todo is None:
            ok[hit] = False
            todo = nh
            if cert == "after" and li == 0 and todo.size:  # now the certificate, on the edges left
                c = uncertified(clear, Wp, base[todo], x0[todo], y0[todo], x1[todo], y1[todo], ln[todo])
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
        np.add(clear.take(base[todo] + pixp(x0[todo], y0[todo], Wp)), cl[:, 0], out=pair[:, 0])
        np.add(cl[:, 1:], cl[:, :-1], out=pair[:, 1:])
        sure = rows_all(pair > gap[:, None])
        todo = todo[~sure]
        if todo.size == 0:
            return ok
    if cover is None:
        cover = cover_tables(unpad(blocked, W, H))
    if todo is None:
        todo = np.arange(n)
    plan = base[todo] // (Wp * (H + 1))
    ok[todo] = supercover_free(cover, W, H, plan, x0[todo], y0[todo], x1[todo], y1[todo])
    return ok


_DELTA = 1e-9  # px: crossings this close to a pixel corner count every pixel at that corner (float64 rounding)
_PM_DELTA = np.array([-_DELTA, _DELTA])[:, None, None, None]


def cover_tables(blocked_BxHxW: np.ndarray) -> np.ndarray:
    """bool[B, 3, H + 2, W + 2] for ``supercover_free``, each with a border of False (index r + 1, c + 1):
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


def unpad(blockedp: np.ndarray, W: int, H: int) -> np.ndarray:
    return blockedp.reshape(-1, H + 1, W + 1)[:, :H, :W]


def supercover_free(cover: np.ndarray, W: int, H: int, plan: np.ndarray, x0: np.ndarray, y0: np.ndarray,
                    x1: np.ndarray, y1: np.ndarray) -> np.ndarray:
    """True where no pixel that the segment (x0,y0)->(x1,y1) passes through is blocked (a supercover
    traversal; pixel (r, c) = [c, c+1) x [r, r+1)). Every pixel the segment enters after its first is entered
    through a grid line: at each crossing of a vertical line x = X (X integer, strictly between the end
    points' columns) at height y, the two pixels beside it in row floor(y) are looked up at once (cover plane
    1), likewise the horizontal lines (plane 2); with the first pixel this is the set of pixels the segment
    passes through, never fewer. Crossings are computed in float64 from the float32 end points (error
    ~1e-13 px); a crossing within _DELTA of a pixel corner looks up the rows (columns) on both sides, so the
    check is conservative only there. ``cover``: ``cover_tables`` of the batch, flat or not; ``plan``: the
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


def uncertified(clear, Wp, base, x0, y0, x1, y1, ln):
    """Indices of the edges that the clearance certificate does not prove free."""
    c = clear.take(base + pixp(x0, y0, Wp))
    c += clear.take(base + pixp(x1, y1, Wp))
    return np.flatnonzero(c <= ln + _MARGIN)


def pixp(x, y, Wp):
    """Flat index of the pixel containing (x, y) in a padded [H + 1, W + 1] map (x, y >= 0)."""
    r = y.astype(np.int32)
    r *= Wp
    r += x.astype(np.int32)
    return r


def pad_last(a_BxHxW: np.ndarray) -> np.ndarray:
    """[B, H + 1, W + 1], the last column and row repeated: a[min(r, H - 1), min(c, W - 1)] at (r, c)."""
    B, H, W = a_BxHxW.shape
    out = np.empty((B, H + 1, W + 1), a_BxHxW.dtype)
    out[:, :H, :W] = a_BxHxW
    out[:, :H, W] = a_BxHxW[:, :, W - 1]
    out[:, H] = out[:, H - 1]
    return out


_ONES8 = np.ones(8, bool).view(np.uint64)[0]


def rows_any(g: np.ndarray) -> np.ndarray:
    """g.any(1) for a C-contiguous bool [E, w]; rows of 8k bytes are read as k uint64 (any(1) on short rows is
    slow in NumPy)."""
    if g.shape[1] % 8:
        return g.any(1)
    v = g.view(np.uint64)
    acc = v[:, 0]
    for j in range(1, v.shape[1]):
        acc = acc | v[:, j]
    return acc != 0


def rows_all(g: np.ndarray) -> np.ndarray:
    """g.all(1) for a C-contiguous bool [E, w] (see rows_any)."""
    if g.shape[1] % 8:
        return g.all(1)
    v = g.view(np.uint64)
    acc = v[:, 0]
    for j in range(1, v.shape[1]):
        acc = acc & v[:, j]
    return acc == _ONES8


def clearance(blocked_BxHxW: np.ndarray, pad: bool = False) -> np.ndarray:
    """f32[B, H, W]: a lower bound on the distance from any point of a pixel to any blocked pixel (the
    Euclidean distance between pixel centres minus sqrt(2)), 1e9 on maps without blocked pixels; ``pad``: as
    ``pad_last`` of that, [B, H + 1, W + 1], written in place."""
    B, H, W = blocked_BxHxW.shape
    out = np.full((B, H + pad, W + pad), 1e9, np.float32)
    for b, blk in enumerate(blocked_BxHxW):
        if blk.any():
            out[b, :H, :W] = np.maximum(distance_transform_edt(~blk) - np.sqrt(2.0), 0.0)
    if pad:
        out[:, :H, W] = out[:, :H, W - 1]
        out[:, H] = out[:, H - 1]
    return out


def pix(x: np.ndarray, y: np.ndarray, w: int, h: int) -> np.ndarray:
    col = np.minimum(np.asarray(x).astype(np.int64), w - 1)
    row = np.minimum(np.asarray(y).astype(np.int64), h - 1)
    return row * w + col
