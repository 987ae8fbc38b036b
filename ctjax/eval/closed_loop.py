"""Closed-loop execution of pixel traces and the paper's SR / SPL / STT (section "Tasks and Evaluation
Metrics", equations for SR, SPL and STT).

A predicted trace is executed in the scene it was predicted for:

1. **Lift** each waypoint ``[u, v]`` (pixels, centres at half-integers, as every trace in ctjax) to the
   ground plane through the intrinsics ``cam_K [3, 3]`` and the camera-to-world pose ``cam_T_world [4, 4]``;
   where the ground is hidden at that pixel (the depth map says something is in front of the ground hit, or
   the ray points above the horizon) the depth-map point is used instead, projected onto the ground.
2. **Follow** the lifted waypoints with a unicycle controller whose speed and turn-rate limits come from
   ``DYNAMICS`` (one row per embodiment), from the camera's ground position and heading, perturbed per trial.
3. **Stop** on reaching the goal (within ``goal_radius`` metres, success), on entering a top-down cell the
   embodiment cannot traverse or leaving the map (collision), at the time limit (timeout), or at the end of
   the trace away from the goal (trace end).

Frames (the renderer's, ``data_pipeline/scenes.py`` and ``render.py``):

* World: right-handed, metres, z up, the ground is the plane z = 0 (the synthetic camera stands at
  x = y = 0 looking along +y).
* ``cam_T_world`` maps camera coordinates to world coordinates: ``X_w = T[:3, :3] @ X_c + T[:3, 3]``.
  The camera frame is OpenCV's (x right, y down, z forward) by default; ``convention="mujoco"`` takes a
  MuJoCo/OpenGL camera (x right, y up, looking along -z).
* ``cam_K`` maps camera coordinates to the trace pixel frame (pixel ``(r, c)`` has centre
  ``u = c + 0.5, v = r + 0.5``; ``scenes.intrinsics``); ``depth`` is z-depth in metres.
* ``topdown[i, j]`` is the Mapillary id of the cell ``x in [ox + j*s, ox + (j+1)*s)``,
  ``y in [oy + i*s, oy + (i+1)*s)`` with ``(ox, oy) = topdown_origin`` (corner of cell (0, 0)) and
  ``s = topdown_cell`` (``scenes.topdown``, ``ground_origin``, ``ground_cell``).
* Traversability of a label per embodiment: the labeler's traversable set T_e
  (``data_pipeline.costmap.class_tables``) when importable; otherwise NaviTrace's penalty table with the
  same threshold the labeler's derivation uses, ``penalty < TRAVERSABLE_BELOW`` (600: fences, guard rails,
  walls, buildings, vehicles, terrain and vegetation block every embodiment; snow blocks wheeled robots and
  bicycles). Labels outside 0..64 and cells outside the map block.

Metrics, exactly as the paper defines them: ``SR = mean S_i``, ``SPL = mean S_i * L_ref_i / L_i``,
``STT = mean S_i * T_ref_i / T_i``. ``L_ref`` comes from the optimal planner: the optimal 8-connected grid
path on the top-down traversability from the start to the traversable cells within ``goal_radius`` of the
goal, string-pulled by line of sight and cut where it enters the goal disc (``reference_path``), so that it
is comparable with an executed run, which also stops on entering the disc; ``T_ref = L_ref / max_speed``.
As in the paper there is no ``max(L_i, L_ref)``, so a ratio can exceed 1 by the grid's discretisation.
A successful trial that starts inside the goal radius (``L_i = 0``) counts a ratio of 1.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from ctjax import console
from ctjax.embodiments import EMBODIMENTS, embodiment_id, navitrace_name
from ctjax.eval.navitrace import load_penalty_table
from data_pipeline.costmap import class_tables
from data_pipeline.grid_planner import FREE_GRID, free_cost_map, shortest_paths, trace_back

TRAVERSABLE_BELOW = 600.0


@dataclasses.dataclass(frozen=True)
class Dynamics:
    """Unicycle limits of one embodiment."""

    max_speed: float  # m/s
    max_turn_rate: float  # rad/s


#: Per-embodiment limits, in ``ctjax.embodiments`` order (human, legged, wheeled, bicycle).
DYNAMICS: dict[str, Dynamics] = {
    "human": Dynamics(max_speed=1.4, max_turn_rate=2.0),
    "legged": Dynamics(max_speed=1.0, max_turn_rate=1.5),
    "wheeled": Dynamics(max_speed=0.8, max_turn_rate=1.0),
    "bicycle": Dynamics(max_speed=4.0, max_turn_rate=0.8),
}


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    dt: float = 0.1  # s, integration step
    heading_gain: float = 2.5  # omega = clip(gain * heading_error, +-max_turn_rate)
    waypoint_radius: float = 0.4  # m, switch to the next waypoint inside this radius
    goal_radius: float = 0.75  # m, success inside this radius of the goal
    time_limit_factor: float = 3.0  # t_max = factor * T_ref + time_limit_slack
    time_limit_slack: float = 10.0  # s
    start_sigma_xy: float = 0.25  # m, std of the start perturbation
    start_sigma_yaw: float = 0.15  # rad


@dataclasses.dataclass(frozen=True)
class Trial:
    """One executed trial: outcome, executed path length L_i and time T_i, reference L_ref and T_ref."""

    success: bool
    outcome: str  # "goal", "collision", "timeout", "trace_end", "no_waypoints", "no_reference"
    path_length: float
    time: float
    ref_length: float
    ref_time: float
    path: np.ndarray | None = dataclasses.field(default=None, repr=False, compare=False)  # [T, 3] x, y, yaw


# ---------------------------------------------------------------- metrics (paper equations)


def success_rate(trials: Sequence[Trial]) -> float:
    """SR = (1/N) sum_i S_i."""
    if not trials:
        return math.nan
    return float(np.mean([1.0 if t.success else 0.0 for t in trials]))


def _ratio(ref: float, actual: float) -> float:
    if actual <= 0.0:
        return 1.0  # started inside the goal radius: nothing to be more efficient about
    return ref / actual


def spl(trials: Sequence[Trial]) -> float:
    """SPL = (1/N) sum_i S_i * L_ref_i / L_i."""
    if not trials:
        return math.nan
    return float(np.mean([_ratio(t.ref_length, t.path_length) if t.success else 0.0 for t in trials]))


def stt(trials: Sequence[Trial]) -> float:
    """STT = (1/N) sum_i S_i * T_ref_i / T_i."""
    if not trials:
        return math.nan
    return float(np.mean([_ratio(t.ref_time, t.time) if t.success else 0.0 for t in trials]))


OUTCOMES = ("goal", "collision", "trace_end", "timeout", "no_waypoints", "no_reference")


def metrics(trials: Sequence[Trial]) -> dict:
    """SR, SPL, STT, the number of trials, and how the trials ended: ``outcomes[o]`` is the fraction of
    trials with outcome o (``OUTCOMES``; they sum to 1), so a low SR says whether the traces run into
    untraversable ground (collision) or stop short of the goal (trace_end)."""
    trials = list(trials)
    n = len(trials)
    outcomes = {o: (sum(t.outcome == o for t in trials) / n if n else math.nan) for o in OUTCOMES}
    return {"SR": success_rate(trials), "SPL": spl(trials), "STT": stt(trials), "trials": n, "outcomes": outcomes}


# ---------------------------------------------------------------- traversability and the grid planner


def traversable_labels(embodiment: int | str, *, source: str = "auto") -> np.ndarray:
    """Boolean ``[256]``: which label ids the embodiment can traverse (ids above 64 never).

    ``source="costmap"`` (or ``"auto"``, the same): the labeler's traversable set T_e
    (``data_pipeline.costmap.class_tables``, the paper's eq. 9 from ``data_pipeline/costs.toml``);
    ``"penalty"``: NaviTrace's penalty table with ``penalty < TRAVERSABLE_BELOW``.
    """
    e = embodiment_id(embodiment)
    lut = np.zeros(256, dtype=bool)
    if source in ("auto", "costmap"):
        trav = np.asarray(class_tables(e)[1], dtype=bool)
        lut[: len(trav)] = trav
        return lut
    if source != "penalty":
        raise ValueError(f"source: {source!r}; expected 'auto', 'costmap' or 'penalty'")
    pen = load_penalty_table()[:, e]
    lut[: len(pen)] = pen < TRAVERSABLE_BELOW
    return lut


def traversable_grid(topdown: np.ndarray, embodiment: int | str) -> np.ndarray:
    """Boolean ``[T, T]`` traversability of a top-down label map for one embodiment."""
    labels = np.asarray(topdown)
    if labels.ndim != 2:
        raise ValueError(f"topdown: shape {labels.shape}; expected a label map [T, T] of Mapillary ids")
    lut = traversable_labels(embodiment)
    li = labels.astype(np.int64)
    return lut[np.clip(li, 0, 255)] & (li >= 0) & (li < 256)


def _inside_free(free: np.ndarray, rc) -> bool:
    r, c = rc
    return bool(0 <= r < free.shape[0] and 0 <= c < free.shape[1] and free[r, c])


def _free_paths(free: np.ndarray, start_rc) -> tuple[np.ndarray, np.ndarray]:
    """``data_pipeline.grid_planner.shortest_paths`` on a boolean grid: (lengths in cells, predecessors)."""
    return shortest_paths(free_cost_map(free), start_rc, **FREE_GRID)


def grid_distances(free: np.ndarray, start_rc: tuple[int, int]) -> np.ndarray:
    """Optimal 8-connected path length (in cells; diagonal sqrt 2) from ``start_rc`` to every cell over the
    ``free`` cells (``inf`` where unreachable or blocked): the grid planner of ``data_pipeline.grid_planner``
    on ``free_cost_map(free)``."""
    free = np.asarray(free, dtype=bool)
    if not _inside_free(free, start_rc):
        return np.full(free.shape, np.inf)
    return _free_paths(free, start_rc)[0]


def grid_path(free: np.ndarray, start_rc: tuple[int, int], goal_rc: tuple[int, int]) -> np.ndarray | None:
    """Optimal 8-connected path (cells ``[K, 2]`` as (row, col)) from start to goal over ``free`` cells
    (``data_pipeline.grid_planner``); None if there is none."""
    free = np.asarray(free, dtype=bool)
    if not (_inside_free(free, start_rc) and _inside_free(free, goal_rc)):
        return None
    dist, pred = _free_paths(free, start_rc)
    if not np.isfinite(dist[goal_rc[0], goal_rc[1]]):
        return None
    return trace_back(pred, goal_rc)


def world_to_cell(xy: np.ndarray, origin: np.ndarray, cell: float) -> np.ndarray:
    """(row, col) integer cells of world points ``[..., 2]``."""
    xy = np.asarray(xy, dtype=np.float64)
    col = np.floor((xy[..., 0] - origin[0]) / cell)
    row = np.floor((xy[..., 1] - origin[1]) / cell)
    return np.stack([row, col], axis=-1).astype(np.int64)


def cell_centre(rc: np.ndarray, origin: np.ndarray, cell: float) -> np.ndarray:
    rc = np.asarray(rc, dtype=np.float64)
    return np.stack([origin[0] + (rc[..., 1] + 0.5) * cell, origin[1] + (rc[..., 0] + 0.5) * cell], axis=-1)


def _truncate_at_disc(pts: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """The polyline up to its first entry into the disc (centre, radius)."""
    if np.linalg.norm(pts[0] - centre) <= radius:
        return pts[:1]
    for k in range(1, len(pts)):
        if np.linalg.norm(pts[k] - centre) <= radius:
            a, b = pts[k - 1], pts[k]
            d, f = b - a, a - centre
            qa, qb, qc = d @ d, 2 * f @ d, f @ f - radius * radius
            t = (-qb - math.sqrt(max(qb * qb - 4 * qa * qc, 0.0))) / (2 * qa)
            return np.vstack([pts[:k], a + min(max(t, 0.0), 1.0) * d])
    return pts


def reference_path(free: np.ndarray, start_xy, goal_xy, goal_radius: float, origin, cell: float) -> np.ndarray | None:
    """The reference path (world polyline ``[K, 2]``) of the module doc, or None when there is none.

    The optimal 8-connected grid path from the start cell to the reachable traversable cell nearest by path
    among those whose centre is within ``goal_radius`` of the goal, starting at the exact start point,
    shortened by line-of-sight string pulling on the traversable cells (so it is not longer than the grid
    path and not penalised by the grid's 45-degree steps), and cut where it first enters the goal disc.
    """
    origin = np.asarray(origin, dtype=np.float64)
    free = np.asarray(free, dtype=bool)
    start = np.asarray(start_xy, dtype=np.float64)[:2]
    goal = np.asarray(goal_xy, dtype=np.float64)[:2]
    r0, c0 = world_to_cell(start, origin, cell)
    if not (0 <= r0 < free.shape[0] and 0 <= c0 < free.shape[1]) or not free[r0, c0]:
        return None
    if np.linalg.norm(start - goal) <= goal_radius:
        return start[None]
    cum, pred = _free_paths(free, (int(r0), int(c0)))
    rows, cols = np.mgrid[: free.shape[0], : free.shape[1]]
    centres = cell_centre(np.stack([rows, cols], -1), origin, cell)
    near = free & np.isfinite(cum) & (np.linalg.norm(centres - goal, axis=-1) <= goal_radius)
    if not near.any():
        return None
    target = np.unravel_index(np.argmin(np.where(near, cum, np.inf)), free.shape)
    cells = trace_back(pred, (int(target[0]), int(target[1])))
    pts = cell_centre(cells, origin, cell)
    pts[0] = start
    pulled = [pts[0]]
    i = 0
    while i < len(pts) - 1:  # string pulling: the farthest point still in line of sight
        j = i + 1
        while j + 1 < len(pts) and not _segment_blocked(free, pts[i], pts[j + 1], origin, cell):
            j += 1
        pulled.append(pts[j])
        i = j
    return _truncate_at_disc(np.asarray(pulled), goal, goal_radius)


def reference_length(free: np.ndarray, start_xy, goal_xy, goal_radius: float, origin, cell: float) -> float:
    """L_ref in metres: the length of ``reference_path``; ``inf`` when there is none."""
    path = reference_path(free, start_xy, goal_xy, goal_radius, origin, cell)
    if path is None:
        return math.inf
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0


# ---------------------------------------------------------------- lifting pixels to the ground


def _camera_rays(px: np.ndarray, cam_K: np.ndarray, convention: str) -> np.ndarray:
    """Camera-frame rays with unit z-depth (OpenCV z forward), in the camera's own convention."""
    uv1 = np.concatenate([px, np.ones((len(px), 1))], axis=1)
    rays = uv1 @ np.linalg.inv(cam_K).T  # OpenCV camera frame, z = 1
    if convention == "opencv":
        return rays
    if convention in ("mujoco", "opengl"):
        return rays * np.array([1.0, -1.0, -1.0])
    raise ValueError(f"convention: {convention!r}; expected 'opencv' or 'mujoco'")


def _check_camera(cam_K, cam_T_world) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(cam_K, dtype=np.float64)
    T = np.asarray(cam_T_world, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or abs(np.linalg.det(K)) < 1e-12:
        raise ValueError(f"cam_K: shape {K.shape}; expected invertible intrinsics [3, 3]")
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"cam_T_world: shape {T.shape}; expected a camera-to-world pose [4, 4]")
    if T[2, 3] <= 0:
        raise ValueError(
            f"cam_T_world: camera height {T[2, 3]:.3f} m is not above the ground plane z = 0; expected a "
            "camera-to-world pose (X_w = R X_c + t) in a z-up world"
        )
    return K, T


def lift_pixels(
    px: np.ndarray,
    cam_K: np.ndarray,
    cam_T_world: np.ndarray,
    *,
    depth: np.ndarray | None = None,
    convention: str = "opencv",
    hidden_tolerance: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-plane points ``[N, 2]`` (world x, y) of pixel waypoints ``[N, 2]``, and a validity mask.

    The ray through each pixel is intersected with z = 0. With ``depth`` (z-depth ``[H, W]`` at the
    pixels' resolution), a pixel whose depth is closer than its ground hit by more than
    ``hidden_tolerance`` (relative), or whose ray misses the ground, takes the depth point instead.
    Without depth such pixels are invalid.
    """
    K, T = _check_camera(cam_K, cam_T_world)
    px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    rays_c = _camera_rays(px, K, convention)
    R, t = T[:3, :3], T[:3, 3]
    rays_w = rays_c @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -t[2] / rays_w[:, 2]  # ray parameter at z = 0; equals the z-depth since rays have unit depth
    hits_ground = np.isfinite(s) & (s > 0)
    ground = t[None, :2] + s[:, None] * rays_w[:, :2]
    out = np.where(hits_ground[:, None], ground, np.nan)
    valid = hits_ground & np.isfinite(px).all(1)
    if depth is not None:
        dep = np.asarray(depth, dtype=np.float64)
        if dep.ndim != 2:
            raise ValueError(f"depth: shape {dep.shape}; expected z-depth [H, W] in metres")
        h, w = dep.shape
        rr = np.clip(np.floor(px[:, 1]).astype(np.int64), 0, h - 1)
        cc = np.clip(np.floor(px[:, 0]).astype(np.int64), 0, w - 1)
        z = dep[rr, cc]
        has_depth = np.isfinite(z) & (z > 0)
        hidden = has_depth & (~hits_ground | (z < s * (1.0 - hidden_tolerance)))
        pts = t[None, :] + (rays_c * z[:, None]) @ R.T
        out = np.where(hidden[:, None], pts[:, :2], out)
        valid = (valid | hidden) & np.isfinite(out).all(1)
    return out, valid


def camera_ground_pose(cam_T_world: np.ndarray, convention: str = "opencv") -> tuple[float, float, float]:
    """The robot's start pose: the camera's ground position and the heading of its optical axis."""
    T = np.asarray(cam_T_world, dtype=np.float64)
    fwd_c = np.array([0.0, 0.0, 1.0]) if convention == "opencv" else np.array([0.0, 0.0, -1.0])
    fwd = T[:3, :3] @ fwd_c
    return float(T[0, 3]), float(T[1, 3]), float(math.atan2(fwd[1], fwd[0]))


# ---------------------------------------------------------------- controller and rollout


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _segment_blocked(free: np.ndarray, p0, p1, origin, cell: float) -> bool:
    n = max(1, int(math.ceil(math.dist(p0, p1) / (0.25 * cell))))
    ts = np.linspace(0.0, 1.0, n + 1)[1:]
    pts = np.asarray(p0)[None] + ts[:, None] * (np.asarray(p1) - np.asarray(p0))[None]
    rc = world_to_cell(pts, origin, cell)
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < free.shape[0]) & (rc[:, 1] >= 0) & (rc[:, 1] < free.shape[1])
    if not inside.all():
        return True
    return not free[rc[:, 0], rc[:, 1]].all()


def rollout(
    waypoints_xy: np.ndarray,
    start_pose: tuple[float, float, float],
    goal_xy: np.ndarray,
    free: np.ndarray,
    origin: np.ndarray,
    cell: float,
    dynamics: Dynamics,
    config: ControllerConfig = ControllerConfig(),
    *,
    ref_length: float | None = None,
) -> Trial:
    """Follow waypoints with a unicycle (speed ``max_speed * max(cos err, 0)``, turn rate
    ``clip(gain * err, +-max_turn_rate)``, Euler steps of ``dt``) until goal, collision, timeout or trace end."""
    origin = np.asarray(origin, dtype=np.float64)
    goal = np.asarray(goal_xy, dtype=np.float64)
    wps = np.asarray(waypoints_xy, dtype=np.float64).reshape(-1, 2)
    if ref_length is None:
        ref_length = reference_length(free, start_pose[:2], goal, config.goal_radius, origin, cell)
    ref_time = ref_length / dynamics.max_speed
    x, y, yaw = (float(v) for v in start_pose)
    path = [(x, y, yaw)]
    if not math.isfinite(ref_length):
        return Trial(False, "no_reference", 0.0, 0.0, ref_length, ref_time, np.array(path))
    t_max = config.time_limit_factor * ref_time + config.time_limit_slack
    length = time = 0.0
    if math.hypot(x - goal[0], y - goal[1]) <= config.goal_radius:
        return Trial(True, "goal", 0.0, 0.0, ref_length, ref_time, np.array(path))
    if len(wps) == 0:
        return Trial(False, "no_waypoints", 0.0, 0.0, ref_length, ref_time, np.array(path))
    k = 0
    while True:
        while k < len(wps) - 1 and math.hypot(wps[k, 0] - x, wps[k, 1] - y) < config.waypoint_radius:
            k += 1
        dx, dy = wps[k, 0] - x, wps[k, 1] - y
        if k == len(wps) - 1 and math.hypot(dx, dy) < config.waypoint_radius:
            return Trial(False, "trace_end", length, time, ref_length, ref_time, np.array(path))
        err = _wrap(math.atan2(dy, dx) - yaw)
        omega = max(-dynamics.max_turn_rate, min(dynamics.max_turn_rate, config.heading_gain * err))
        v = dynamics.max_speed * max(math.cos(err), 0.0)
        step = min(v * config.dt, math.hypot(dx, dy)) if k == len(wps) - 1 else v * config.dt
        nx, ny = x + step * math.cos(yaw), y + step * math.sin(yaw)
        blocked = _segment_blocked(free, (x, y), (nx, ny), origin, cell) if step > 0 else False
        time += config.dt
        if blocked:
            return Trial(False, "collision", length + step, time, ref_length, ref_time, np.array(path))
        x, y, yaw = nx, ny, _wrap(yaw + omega * config.dt)
        length += step
        path.append((x, y, yaw))
        if math.hypot(x - goal[0], y - goal[1]) <= config.goal_radius:
            return Trial(True, "goal", length, time, ref_length, ref_time, np.array(path))
        if time >= t_max:
            return Trial(False, "timeout", length, time, ref_length, ref_time, np.array(path))


def _scene_field(scene: Mapping, name: str, shape: tuple | None = None) -> np.ndarray:
    if name not in scene or scene[name] is None:
        raise KeyError(f"closed-loop scene: missing field {name!r} (cam_K [3,3], cam_T_world [4,4], topdown [T,T], "
                       "topdown_origin [2], topdown_cell scalar, goal_px [2] or goal_world [2])")
    arr = np.asarray(scene[name])
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name}: shape {arr.shape}; expected {list(shape)}")
    return arr


def run_trials(
    trace_px: np.ndarray,
    scene: Mapping,
    embodiment: int | str,
    *,
    n_trials: int = 5,
    seed: int = 0,
    config: ControllerConfig = ControllerConfig(),
    convention: str = "opencv",
    dynamics: Mapping[str, Dynamics] = DYNAMICS,
) -> list[Trial]:
    """Execute one pixel trace ``[N, 2]`` of one scene for one embodiment from ``n_trials`` starts: the
    camera's ground pose first, then perturbed ones (``numpy.random.default_rng([seed, trial])``)."""
    e = embodiment_id(embodiment)
    K = _scene_field(scene, "cam_K", (3, 3))
    T = _scene_field(scene, "cam_T_world", (4, 4))
    topdown = _scene_field(scene, "topdown")
    origin = _scene_field(scene, "topdown_origin", (2,)).astype(np.float64)
    cell = float(_scene_field(scene, "topdown_cell"))
    if not cell > 0:
        raise ValueError(f"topdown_cell: {cell}; expected a positive cell size in metres")
    depth = scene.get("depth")
    wps, ok = lift_pixels(np.asarray(trace_px, dtype=np.float64), K, T, depth=depth, convention=convention)
    wps = wps[ok]
    if scene.get("goal_world") is not None:
        goal = np.asarray(scene["goal_world"], dtype=np.float64)[:2]
    else:
        g, gok = lift_pixels(_scene_field(scene, "goal_px", (2,))[None], K, T, depth=depth, convention=convention)
        if not gok[0]:
            raise ValueError("goal_px: the goal pixel does not lift to the ground; give goal_world [2] instead")
        goal = g[0]
    free = traversable_grid(topdown, e)
    dyn = dynamics[EMBODIMENTS[e]]
    x0, y0, yaw0 = camera_ground_pose(T, convention)
    trials = []
    for i in range(n_trials):
        pose = (x0, y0, yaw0)
        if i > 0:
            rng = np.random.default_rng([seed, i])
            for _ in range(20):  # perturbed starts that land on a traversable cell
                cand = (x0 + rng.normal(0, config.start_sigma_xy), y0 + rng.normal(0, config.start_sigma_xy),
                        yaw0 + rng.normal(0, config.start_sigma_yaw))
                r, c = world_to_cell(np.array(cand[:2]), origin, cell)
                if 0 <= r < free.shape[0] and 0 <= c < free.shape[1] and free[r, c]:
                    pose = cand
                    break
        trials.append(rollout(wps, pose, goal, free, origin, cell, dyn, config))
    return trials


def evaluate_closed_loop(
    traces_px: Mapping[str, np.ndarray],
    scenes: Sequence[Mapping],
    *,
    embodiments: Iterable[int | str] = range(len(EMBODIMENTS)),
    n_trials: int = 5,
    seed: int = 0,
    config: ControllerConfig = ControllerConfig(),
    convention: str = "opencv",
    progress: bool = True,
) -> dict[str, dict[str, dict[str, float]]]:
    """SR / SPL / STT per method and embodiment: ``{method: {NaviTrace name: {"SR", "SPL", "STT",
    "trials"}}}``. ``traces_px[method]`` is ``[S, E, N, 2]`` pixels for the S scenes (``E`` in ctjax order)."""
    emb = [embodiment_id(e) for e in embodiments]
    out: dict[str, dict[str, dict[str, float]]] = {}
    for method, tr in traces_px.items():
        tr = np.asarray(tr, dtype=np.float64)
        if tr.ndim != 4 or tr.shape[0] != len(scenes) or tr.shape[-1] != 2:
            raise ValueError(f"traces_px[{method!r}]: shape {tr.shape}; expected [S={len(scenes)}, E, N, 2] pixels")
        per_e: dict[int, list[Trial]] = {e: [] for e in emb}
        jobs = [(s, e) for s in range(len(scenes)) for e in emb]
        for s, e in console.bar(jobs, desc=f"closed loop: {method}", enabled=progress):
            per_e[e] += run_trials(tr[s, e], scenes[s], e, n_trials=n_trials, seed=seed + s, config=config,
                                   convention=convention)
        out[method] = {navitrace_name(e): metrics(v) for e, v in per_e.items()}
    return out
