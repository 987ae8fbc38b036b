"""The trace interface, written once: every part of ctjax and data_pipeline reads its conventions here.

A trace is ``N`` waypoints ``[N, 2]`` in ``[-1, 1]^2`` with ``x`` the column and ``y`` the row of the
image. A ``W x H`` image maps them to pixels by ``u = (x + 1) / 2 * W``, ``v = (y + 1) / 2 * H`` (pixel
centres at half-integers). The start is the bottom row's centre pixel. Reference traces come from a
planner's polyline resampled to ``N`` points evenly spaced by arc length (endpoints kept); a start or goal
on a blocked pixel is snapped to the nearest traversable pixel centre, and the label status records it.

The conversions compute in float64 (``2 u / W - 1`` is exact to the last bit in either order); callers
that store float32 cast the result.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

#: waypoints per trace (the paper's N)
NUM_WAYPOINTS = 8

# label status codes (``label_status``, ``grid_status``, ``agnostic_status`` layers of a dataset)
OK = 0  #: a trace from start to goal
NO_PATH = 1  #: no path within the planner's budget: no trace
START_SNAPPED = 2  #: the start was on a blocked pixel and moved to the nearest traversable one
GOAL_SNAPPED = 3  #: likewise the goal
BOTH_SNAPPED = 4  #: both
NO_FREE_SPACE = 5  #: no traversable pixel at all: no trace
STATUS_NAMES = {OK: "ok", NO_PATH: "no path", START_SNAPPED: "start snapped", GOAL_SNAPPED: "goal snapped",
                BOTH_SNAPPED: "start and goal snapped", NO_FREE_SPACE: "no traversable pixel"}
#: statuses whose (sample, embodiment) has no trace: unlabeled for training, the planner's fallback in eval
NO_TRACE_STATUS = (NO_PATH, NO_FREE_SPACE)


def snapped_status(start_snapped: bool, goal_snapped: bool) -> int:
    """The status of a found path whose start and/or goal was snapped."""
    if start_snapped and goal_snapped:
        return BOTH_SNAPPED
    return START_SNAPPED if start_snapped else GOAL_SNAPPED if goal_snapped else OK


# --------------------------------------------------------------------------------------- coordinates
def px_to_xy(px, width: int, height: int) -> np.ndarray:
    """Pixels ``[..., 2]`` ([u, v] = [col, row]) -> normalised ``[-1, 1]`` (float64): ``x = 2 u / W - 1``."""
    p = np.asarray(px, np.float64)
    return np.stack([2.0 * p[..., 0] / width - 1.0, 2.0 * p[..., 1] / height - 1.0], -1)


def xy_to_px(xy, width: int, height: int) -> np.ndarray:
    """Normalised ``[..., 2]`` -> pixels of a ``W x H`` image (float64): ``u = (x + 1) / 2 * W``."""
    t = np.asarray(xy, np.float64)
    return np.stack([(t[..., 0] + 1.0) / 2.0 * width, (t[..., 1] + 1.0) / 2.0 * height], -1)


def start_xy(image_size: int) -> np.ndarray:
    """The normalised start point: bottom centre, ``u = W / 2``, ``v = H - 1/2`` (the bottom row's centre)."""
    return np.array([0.0, 1.0 - 1.0 / image_size], np.float32)


def straight_line(goal_xy_Bx2, num_waypoints: int, image_size: int, has_pose_B=None):
    """``[B, N, 2]`` straight lines from the start to ``goal_xy`` (to the image centre without a pose),
    as a JAX array (usable under ``jit``)."""
    goal = jnp.clip(jnp.asarray(goal_xy_Bx2, jnp.float32), -1.0, 1.0)
    if has_pose_B is not None:
        goal = jnp.where(jnp.asarray(has_pose_B, bool)[:, None], goal, 0.0)
    start = jnp.asarray(start_xy(image_size))
    t_N = jnp.linspace(0.0, 1.0, num_waypoints, dtype=jnp.float32)
    return start + t_N[None, :, None] * (goal - start)[:, None, :]


# ---------------------------------------------------------------------------------------- polylines
def resample_polyline(points, n: int) -> np.ndarray:
    """``n`` points evenly spaced by arc length along a polyline ``[M, 2]``, endpoints kept (float64).
    A polyline of one point or of zero length gives its first point ``n`` times."""
    p = np.asarray(points, np.float64)
    if len(p) == 1:
        return np.repeat(p, n, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    if cum[-1] <= 0:
        return np.repeat(p[:1], n, axis=0)
    t = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(t, cum, p[:, 0]), np.interp(t, cum, p[:, 1])], axis=-1)


def resample_normalize(path_Mx2, num_points: int, width: int, height: int) -> np.ndarray:
    """A planner's pixel polyline -> the trace: ``resample_polyline`` to N points, then ``px_to_xy``
    (float32)."""
    return px_to_xy(resample_polyline(path_Mx2, num_points), width, height).astype(np.float32)


# ------------------------------------------------------------------------------------------ cost maps
def pixel_lookup(cost_map_HxW: np.ndarray, pts_Px2) -> np.ndarray:
    """C(q) for points ``[..., 2]`` = [x, y] in pixels: the pixel containing q (row floor(y), col floor(x));
    the right and bottom edges belong to the last column / row."""
    h, w = cost_map_HxW.shape
    pts = np.asarray(pts_Px2, np.float64)
    col = np.minimum(np.floor(pts[..., 0]).astype(np.int64), w - 1)
    row = np.minimum(np.floor(pts[..., 1]).astype(np.int64), h - 1)
    return cost_map_HxW[row, col]


def snap_to_free(cost_map_HxW: np.ndarray, pt, c_obs: float) -> tuple[np.ndarray | None, bool]:
    """(point, snapped): ``pt`` itself if its pixel has C < C_obs, else the centre of the traversable pixel
    nearest to it (first in raster order on ties); (None, True) if no pixel is traversable."""
    if pixel_lookup(cost_map_HxW, np.asarray(pt)[None])[0] < c_obs:
        return np.asarray(pt, np.float64), False
    rows, cols = np.nonzero(cost_map_HxW < c_obs)
    if rows.size == 0:
        return None, True
    d2 = (cols + 0.5 - pt[0]) ** 2 + (rows + 0.5 - pt[1]) ** 2
    i = int(np.argmin(d2))
    return np.array([cols[i] + 0.5, rows[i] + 0.5]), True
