"""Procedural scenes for the synthetic CrossTracer dataset.

A scene is one MJCF *template* (a ground plane plus a fixed number of geom slots of each primitive type)
and, per scene, arrays that vary: slot positions, rotations, sizes, colours, Mapillary Vistas class ids,
instance ids and visibility, a 2-D ground class grid looked up where a ray hits the plane, lighting and
the camera (height, pitch, field of view). Slot types are static, so a batch of scenes is a pytree of
arrays with a leading scene axis that the renderer vmaps over, the same way domain randomisation vmaps
over a batched MJX model (`render.geometry` feeds `geom_pos` / `geom_quat` through `mjx.kinematics`).

World frame (see docs/architecture.md, "Dataset on disk"): metres, z up, ground plane z = 0, the camera
stands at x = y = 0 and looks along +y (x to the right). Camera frame: OpenCV (x right, y down, z
forward); `cam_T_world` maps camera-frame points to world points.

Layouts force embodiment-specific choices (NaviTrace penalty table; docs/dataset.md): a street (sidewalk,
curb, curb cut, bike lane, road, crosswalk, parking; the camera often at the curb or on the bike lane,
snow banks along the road in winter), a park (foot paths through grass with water, sand or snow, often a
cycle path beside them), a plaza (a raised platform reached by stairs or a ramp, usually a snow or sand
band across the way with paving round it) and an indoor hall with furniture. Every scene is a
pure function of (seed, index[, attempt]) through `numpy.random.default_rng([seed, index, attempt])`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import jax
import numpy as np

# --------------------------------------------------------------------------------------------------
# Mapillary Vistas v1.2 label ids (checked against shared/reference/mapillary_vistas_id2label.json)
# --------------------------------------------------------------------------------------------------
_LABEL_FILE = Path(__file__).with_name("reference") / "mapillary_vistas_id2label.json"
ID2LABEL: dict[int, str] = {int(k): v for k, v in json.loads(_LABEL_FILE.read_text()).items()}
LABEL2ID: dict[str, int] = {v: k for k, v in ID2LABEL.items()}
NUM_LABELS = len(ID2LABEL)  # 65


def label_id(name: str) -> int:
    """Mapillary Vistas id of a class name (exact name as in the json); ValueError otherwise."""
    if name not in LABEL2ID:
        raise ValueError(f"label: unknown Mapillary Vistas class {name!r}; expected one of {sorted(LABEL2ID)}")
    return LABEL2ID[name]


L = {n: label_id(n) for n in (
    "Ground Animal", "Curb", "Barrier", "Wall", "Bike Lane", "Crosswalk - Plain", "Curb Cut", "Parking",
    "Pedestrian Area", "Road", "Sidewalk", "Building", "Person", "Bicyclist", "Sand", "Sky", "Snow",
    "Terrain", "Vegetation", "Water", "Bench", "Bike Rack", "Fire Hydrant", "Mailbox", "Street Light",
    "Pole", "Traffic Sign (Front)", "Trash Can", "Bicycle", "Car", "Junction Box", "Phone Booth", "Fence", "Bridge")}
SKY = L["Sky"]

#: Ground classes a ray hitting the plane can return (used by tests, tasks and the cost maps).
GROUND_LABELS = tuple(sorted({L[n] for n in (
    "Road", "Sidewalk", "Bike Lane", "Crosswalk - Plain", "Curb Cut", "Parking", "Pedestrian Area",
    "Terrain", "Sand", "Snow", "Water")}))

# MuJoCo geom type enums (mjtGeom)
PLANE, SPHERE, CAPSULE, CYLINDER, BOX = 0, 2, 3, 5, 6
TYPE_NAMES = {PLANE: "plane", SPHERE: "sphere", CAPSULE: "capsule", CYLINDER: "cylinder", BOX: "box"}

# Named colours: the words an instruction may use and the albedo the renderer shades.
COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.78, 0.10, 0.10), "blue": (0.10, 0.22, 0.75), "green": (0.10, 0.55, 0.18),
    "yellow": (0.92, 0.80, 0.10), "black": (0.06, 0.06, 0.07), "white": (0.93, 0.93, 0.93),
    "grey": (0.50, 0.50, 0.52), "orange": (0.95, 0.50, 0.05), "brown": (0.45, 0.28, 0.12),
    "beige": (0.86, 0.78, 0.60),
}

# Base albedo of "stuff" classes (ground and structures), jittered per scene.
_STUFF_RGB = {
    "Road": (0.30, 0.30, 0.32), "Sidewalk": (0.66, 0.64, 0.60), "Bike Lane": (0.62, 0.24, 0.20),
    "Crosswalk - Plain": (0.34, 0.34, 0.36), "Curb Cut": (0.78, 0.74, 0.62), "Parking": (0.40, 0.41, 0.44),
    "Pedestrian Area": (0.72, 0.64, 0.52), "Terrain": (0.30, 0.52, 0.18), "Sand": (0.86, 0.76, 0.52),
    "Snow": (0.93, 0.94, 0.97), "Water": (0.14, 0.34, 0.58), "Curb": (0.72, 0.72, 0.70),
    "Wall": (0.80, 0.77, 0.70), "Building": (0.60, 0.50, 0.44), "Vegetation": (0.14, 0.42, 0.12),
    "Barrier": (0.55, 0.55, 0.55),
}

#: Procedural texture per class: (noise amplitude, tile size m, tile-line darkening, stripe period m,
#: stripe amplitude). Used by the shading pass; index = Mapillary id.
TEXTURE = np.zeros((NUM_LABELS, 5), np.float32)
TEXTURE[:, 0] = 0.06
for _n, _t in {
    "Road": (0.10, 0, 0, 0, 0), "Sidewalk": (0.05, 0.6, 0.25, 0, 0), "Pedestrian Area": (0.05, 0.8, 0.2, 0, 0),
    "Crosswalk - Plain": (0.06, 0, 0, 1.0, 1.3), "Parking": (0.08, 2.5, 0.5, 0, 0), "Terrain": (0.25, 0, 0, 0, 0),
    "Sand": (0.12, 0, 0, 0, 0), "Snow": (0.04, 0, 0, 0, 0), "Water": (0.10, 0, 0, 0.7, 0.12),
    "Curb Cut": (0.05, 0.3, 0.3, 0, 0), "Bike Lane": (0.06, 0, 0, 0, 0), "Building": (0.05, 1.5, 0.35, 0, 0),
    "Wall": (0.04, 0, 0, 0, 0), "Vegetation": (0.30, 0, 0, 0, 0), "Curb": (0.08, 0.5, 0.3, 0, 0),
}.items():
    TEXTURE[L[_n]] = _t


# --------------------------------------------------------------------------------------------------
# Configuration and containers
# --------------------------------------------------------------------------------------------------
LAYOUTS = ("street", "park", "plaza", "indoor")
GENERATORS = ("v1", "v2")
#: Description tiers of the v2 generator (`target.tier`): the noun alone, colour + noun, left/right,
#: nearest/farthest, a relation to another object.
TIERS = ("noun", "colour", "side", "distance", "relation")


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Static structure of the template: slot counts per type and the ground grid.

    `slot_types()` is what makes the renderer's shapes; everything else varies per scene.
    """

    n_box: int = 15
    n_cylinder: int = 8
    n_capsule: int = 4
    n_sphere: int = 4
    grid_cells: int = 64  # T: ground grid is T x T cells
    cell: float = 0.25  # metres per cell
    layouts: tuple[str, ...] = LAYOUTS
    layout_weights: tuple[float, ...] | None = None
    generator: str = "v2"  # "v2" (data_pipeline.layouts, default) or "v1" (sample_scene below)
    tier_shares: tuple[float, ...] = (0.4, 0.2, 0.15, 0.15, 0.1)  # v2: shares of TIERS

    def __post_init__(self):
        for f in ("n_box", "n_cylinder", "n_capsule", "n_sphere"):
            v = getattr(self, f)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"SceneConfig.{f}: expected an int >= 1, got {v!r}")
        if not isinstance(self.grid_cells, int) or self.grid_cells < 8:
            raise ValueError(f"SceneConfig.grid_cells: expected an int >= 8, got {self.grid_cells!r}")
        if not (self.cell > 0):
            raise ValueError(f"SceneConfig.cell: expected metres > 0, got {self.cell!r}")
        bad = [x for x in self.layouts if x not in LAYOUTS]
        if bad or not self.layouts:
            raise ValueError(f"SceneConfig.layouts: expected a non-empty subset of {LAYOUTS}, got {self.layouts!r}")
        if self.layout_weights is not None and len(self.layout_weights) != len(self.layouts):
            raise ValueError("SceneConfig.layout_weights: expected one weight per layout")
        if self.generator not in GENERATORS:
            raise ValueError(f"SceneConfig.generator: expected one of {GENERATORS}, got {self.generator!r}")
        ts = tuple(self.tier_shares)
        if len(ts) != len(TIERS) or any(not isinstance(x, (int, float)) or x < 0 for x in ts) or sum(ts) <= 0:
            raise ValueError(f"SceneConfig.tier_shares: expected {len(TIERS)} non-negative shares of {TIERS} "
                             f"with a positive sum, got {self.tier_shares!r}")

    @property
    def num_geoms(self) -> int:
        return 1 + self.n_box + self.n_cylinder + self.n_capsule + self.n_sphere

    def slot_types(self) -> tuple[int, ...]:
        """mjtGeom type of every slot: plane, boxes, cylinders, capsules, spheres (contiguous runs)."""
        return ((PLANE,) + (BOX,) * self.n_box + (CYLINDER,) * self.n_cylinder
                + (CAPSULE,) * self.n_capsule + (SPHERE,) * self.n_sphere)


@dataclasses.dataclass
class Scene:
    """One procedural scene (NumPy). Geom arrays have one row per slot of `cfg.slot_types()`.

    `objects` describes the things placed (one entry per instance id >= 1): kind, noun, Mapillary id,
    colour name, footprint (xy, radius), base height, supporting instance, slots, flags.
    """

    seed: int
    index: int
    attempt: int
    scene_seed: int
    layout: str
    geom_pos: np.ndarray  # f32[G,3]
    geom_quat: np.ndarray  # f32[G,4] (w, x, y, z)
    geom_size: np.ndarray  # f32[G,3] MuJoCo size convention
    geom_rgb: np.ndarray  # f32[G,3] albedo in [0,1]
    geom_label: np.ndarray  # i32[G] Mapillary id (plane: unused, ground grid decides)
    geom_inst: np.ndarray  # i32[G] instance id, 0 for the ground plane
    geom_visible: np.ndarray  # bool[G]
    ground: np.ndarray  # u8[T,T] ground class grid, ground[i, j] covers y-row i, x-column j
    ground_origin: np.ndarray  # f32[2] world (x, y) of the corner of cell (0, 0)
    ground_cell: float
    class_rgb: np.ndarray  # f32[65,3] albedo of ground classes this scene
    light_dir: np.ndarray  # f32[3] unit vector towards the light
    light: float  # direct light intensity
    ambient: float
    sky_rgb: np.ndarray  # f32[2,3] horizon, zenith
    fog: float  # fog density 1/m (0 = none)
    cam_height: float
    cam_pitch: float  # radians, positive = looking down
    cam_fovy: float  # radians, vertical field of view
    objects: list[dict[str, Any]]
    flags: dict[str, Any]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SceneBatch:
    """What the renderer needs of B scenes, stacked along a leading axis (NumPy or JAX arrays)."""

    geom_pos: Any  # [B,G,3]
    geom_quat: Any  # [B,G,4]
    geom_size: Any  # [B,G,3]
    geom_rgb: Any  # [B,G,3]
    geom_label: Any  # [B,G] i32
    geom_inst: Any  # [B,G] i32
    geom_visible: Any  # [B,G] bool
    ground: Any  # [B,T,T] i32
    ground_origin: Any  # [B,2]
    ground_cell: Any  # [B]
    class_rgb: Any  # [B,65,3]
    light_dir: Any  # [B,3]
    light: Any  # [B]
    ambient: Any  # [B]
    sky_rgb: Any  # [B,2,3]
    fog: Any  # [B]
    cam_T_world: Any  # [B,4,4] camera (OpenCV) -> world
    cam_fovy: Any  # [B]
    noise_seed: Any  # [B] i32, texture/noise phase

    @property
    def batch_size(self) -> int:
        return int(self.geom_pos.shape[0])


def near_ground_y(height: float, pitch: float, fovy: float) -> float:
    """Distance ahead (world y, metres) of the nearest ground the camera sees: the bottom image row."""
    return height / math.tan(pitch + fovy / 2)


def camera_pose(height: float, pitch: float) -> np.ndarray:
    """Camera-to-world f32[4,4] for a camera at (0, 0, height) looking along +y, pitched down by `pitch`.

    Camera frame is OpenCV: x right, y down, z forward.
    """
    c, s = math.cos(pitch), math.sin(pitch)
    fwd = np.array([0.0, c, -s])
    right = np.array([1.0, 0.0, 0.0])
    down = np.cross(fwd, right)  # z x x = y (OpenCV): down = fwd x right
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = right, down, fwd
    T[:3, 3] = (0.0, 0.0, height)
    return T.astype(np.float32)


def intrinsics(fovy: float, resolution: int) -> np.ndarray:
    """Pinhole K f32[3,3] for a square image of `resolution` pixels and vertical field of view `fovy`.

    Pixel (r, c) has its centre at (u, v) = (c + 0.5, r + 0.5); the principal point is the image centre.
    """
    f = 0.5 * resolution / math.tan(0.5 * fovy)
    return np.array([[f, 0.0, resolution / 2], [0.0, f, resolution / 2], [0.0, 0.0, 1.0]], np.float32)


def stack(scenes: list[Scene]) -> SceneBatch:
    """Stack scenes (same config) into a SceneBatch of NumPy arrays."""
    if not scenes:
        raise ValueError("stack: expected at least one scene")
    g = scenes[0].geom_pos.shape[0]
    for s in scenes:
        if s.geom_pos.shape[0] != g or s.ground.shape != scenes[0].ground.shape:
            raise ValueError("stack: scenes come from different SceneConfigs (slot counts or grid differ)")

    def st(f, dtype):
        return np.stack([np.asarray(getattr(s, f), dtype) for s in scenes])

    return SceneBatch(
        geom_pos=st("geom_pos", np.float32), geom_quat=st("geom_quat", np.float32),
        geom_size=st("geom_size", np.float32), geom_rgb=st("geom_rgb", np.float32),
        geom_label=st("geom_label", np.int32), geom_inst=st("geom_inst", np.int32),
        geom_visible=st("geom_visible", bool), ground=st("ground", np.int32),
        ground_origin=st("ground_origin", np.float32), ground_cell=st("ground_cell", np.float32),
        class_rgb=st("class_rgb", np.float32), light_dir=st("light_dir", np.float32),
        light=st("light", np.float32), ambient=st("ambient", np.float32), sky_rgb=st("sky_rgb", np.float32),
        fog=st("fog", np.float32),
        cam_T_world=np.stack([camera_pose(s.cam_height, s.cam_pitch) for s in scenes]),
        cam_fovy=st("cam_fovy", np.float32),
        noise_seed=np.array([s.scene_seed % (2**31 - 1) for s in scenes], np.int32),
    )


def pad_batch(batch: SceneBatch, size: int) -> SceneBatch:
    """Repeat the last scene so the batch has `size` scenes (fixed shapes for jit)."""
    b = batch.batch_size
    if size < b:
        raise ValueError(f"pad_batch: size {size} < batch size {b}")
    if size == b:
        return batch
    idx = np.concatenate([np.arange(b), np.full(size - b, b - 1)])
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[idx], batch)


# --------------------------------------------------------------------------------------------------
# MJCF template and per-scene MJCF (the latter for MuJoCo's own ray caster / renderer as oracle)
# --------------------------------------------------------------------------------------------------
def template_xml(cfg: SceneConfig = SceneConfig()) -> str:
    """MJCF of the template: a plane in the world body and all other slots in one free body "props".

    The free joint (qpos at the identity) gives `mjx.kinematics` a DoF to scan over; geom world poses
    are then exactly the slot's `geom_pos` / `geom_quat`.
    """
    parts = ["<mujoco model='ctjax_scene'>", "<visual><global offwidth='1024' offheight='1024'/></visual>",
             "<default><geom contype='0' conaffinity='0'/></default>", "<worldbody>",
             "<geom name='ground' type='plane' size='0 0 1'/>", "<body name='props'><freejoint/>"]
    for i, t in enumerate(cfg.slot_types()[1:], start=1):
        size = {BOX: "0.1 0.1 0.1", CYLINDER: "0.1 0.1", CAPSULE: "0.1 0.1", SPHERE: "0.1"}[t]
        # a non-trivial placeholder pose, so no "same frame as body" shortcut applies to any slot
        parts.append(f"<geom name='g{i}' type='{TYPE_NAMES[t]}' size='{size}' pos='0 0 -10' quat='0.9 0.1 0.2 0.3'/>")
    parts += ["</body>", "</worldbody>", "</mujoco>"]
    return "\n".join(parts)


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] of a quaternion (w, x, y, z) (MuJoCo's order), normalised first."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def scene_xml(scene: Scene, cfg: SceneConfig = SceneConfig()) -> str:
    """A standalone MJCF of one scene (visible slots only, static geoms, an `ego` camera).

    Geom names are `g{slot}` so a ray's geom id maps back to its slot. Used as an independent oracle
    (mujoco.mj_ray, mujoco.Renderer); the dataset itself never goes through it.
    """
    types = cfg.slot_types()
    T = camera_pose(scene.cam_height, scene.cam_pitch).astype(np.float64)
    xaxis, yaxis = T[:3, 0], -T[:3, 1]  # MuJoCo camera: x right, y up, looks along -z
    parts = ["<mujoco model='ctjax_scene'>", "<visual><global offwidth='1024' offheight='1024'/></visual>",
             "<worldbody>",
             f"<geom name='g0' type='plane' size='0 0 1' pos='{' '.join(f'{v:.9g}' for v in scene.geom_pos[0])}' "
             f"quat='{' '.join(f'{v:.9g}' for v in scene.geom_quat[0])}'/>",
             f"<camera name='ego' pos='0 0 {scene.cam_height:.9g}' fovy='{math.degrees(scene.cam_fovy):.9g}' "
             f"xyaxes='{' '.join(f'{v:.9g}' for v in (*xaxis, *yaxis))}'/>"]
    for i in range(1, len(types)):
        if not scene.geom_visible[i]:
            continue
        t = types[i]
        n = {BOX: 3, CYLINDER: 2, CAPSULE: 2, SPHERE: 1}[t]
        size = " ".join(f"{v:.9g}" for v in scene.geom_size[i][:n])
        pos = " ".join(f"{v:.9g}" for v in scene.geom_pos[i])
        quat = " ".join(f"{v:.9g}" for v in scene.geom_quat[i])
        rgb = " ".join(f"{v:.4g}" for v in scene.geom_rgb[i])
        parts.append(f"<geom name='g{i}' type='{TYPE_NAMES[t]}' size='{size}' pos='{pos}' quat='{quat}' "
                     f"rgba='{rgb} 1'/>")
    parts += ["</worldbody>", "</mujoco>"]
    return "\n".join(parts)


# --------------------------------------------------------------------------------------------------
# Scene builder
# --------------------------------------------------------------------------------------------------
def _yaw_quat(a: float) -> np.ndarray:
    return np.array([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


class _Builder:
    """Fills slots of a SceneConfig; objects that do not fit in the free slots are dropped whole."""

    def __init__(self, cfg: SceneConfig, rng: np.random.Generator):
        self.cfg, self.rng = cfg, rng
        self.types = cfg.slot_types()
        g = cfg.num_geoms
        self.pos = np.zeros((g, 3))
        self.pos[1:, 2] = -10.0  # unused slots parked below the ground (and invisible); the plane at z = 0
        self.quat = np.tile([1.0, 0, 0, 0], (g, 1))
        self.size = np.full((g, 3), 0.1)
        self.size[0] = (0, 0, 1)
        self.rgb = np.full((g, 3), 0.5)
        self.label = np.zeros(g, np.int64)
        self.inst = np.zeros(g, np.int64)
        self.visible = np.zeros(g, bool)
        self.visible[0] = True
        self.used = np.zeros(g, bool)
        self.used[0] = True
        self.objects: list[dict[str, Any]] = []
        T, c = cfg.grid_cells, cfg.cell
        self.origin = np.array([-T * c / 2, -1.0])
        self.ground = np.zeros((T, T), np.uint8)
        jj, ii = np.meshgrid(np.arange(T), np.arange(T))
        self.cx = self.origin[0] + (jj + 0.5) * c  # cell centre x [T,T]
        self.cy = self.origin[1] + (ii + 0.5) * c
        self.footprints: list[tuple[float, float, float]] = []  # (x, y, r) of placed things
        self.y_near = 1.0  # nearest ground the camera sees (set by sample_scene)

    # ground painting ------------------------------------------------------------------------------
    def fill(self, label: str):
        self.ground[:] = L[label]

    def rect(self, x0, x1, y0, y1, label: str):
        m = (self.cx >= min(x0, x1)) & (self.cx < max(x0, x1)) & (self.cy >= min(y0, y1)) & (self.cy < max(y0, y1))
        self.ground[m] = L[label]

    def ellipse(self, x, y, rx, ry, label: str):
        m = ((self.cx - x) / rx) ** 2 + ((self.cy - y) / ry) ** 2 <= 1.0
        self.ground[m] = L[label]

    def path(self, pts, width, label: str):
        """Polyline band of `width` metres through points [(x, y), ...]."""
        pts = np.asarray(pts, float)
        d = np.full(self.cx.shape, np.inf)
        for a, b in zip(pts[:-1], pts[1:]):
            ab = b - a
            t = np.clip(((self.cx - a[0]) * ab[0] + (self.cy - a[1]) * ab[1]) / max(ab @ ab, 1e-9), 0, 1)
            d = np.minimum(d, np.hypot(self.cx - a[0] - t * ab[0], self.cy - a[1] - t * ab[1]))
        self.ground[d <= width / 2] = L[label]

    def ground_at(self, x, y) -> int:
        T, c = self.cfg.grid_cells, self.cfg.cell
        j = int(np.clip(np.floor((x - self.origin[0]) / c), 0, T - 1))
        i = int(np.clip(np.floor((y - self.origin[1]) / c), 0, T - 1))
        return int(self.ground[i, j])

    # geoms ----------------------------------------------------------------------------------------
    def _free(self, t: int, n: int) -> list[int] | None:
        idx = [i for i, ti in enumerate(self.types) if ti == t and not self.used[i]]
        return idx[:n] if len(idx) >= n else None

    def add(self, kind: str, noun: str | None, label: str, parts: list[tuple], *, colour: str | None = None,
            rgb=None, xy=(0.0, 0.0), radius=0.3, base_z=0.0, support=0, target=False, moving=False,
            **attrs) -> dict | None:
        """Add one object made of `parts` = [(type, pos, size, quat or yaw), ...]; returns its record."""
        need: dict[int, int] = {}
        for p in parts:
            need[p[0]] = need.get(p[0], 0) + 1
        slots_by_type = {}
        for t, n in need.items():
            s = self._free(t, n)
            if s is None:
                return None
            slots_by_type[t] = list(s)
        inst = len(self.objects) + 1
        if rgb is None:
            rgb = COLOURS[colour] if colour else _STUFF_RGB[label]
        rgb = np.clip(np.asarray(rgb) * self.rng.uniform(0.9, 1.1, 3), 0, 1)
        slots = []
        for t, pos, size, rot in parts:
            i = slots_by_type[t].pop(0)
            self.used[i] = self.visible[i] = True
            self.pos[i] = pos
            sz = np.zeros(3)
            sz[: len(size)] = size
            self.size[i] = sz
            self.quat[i] = _yaw_quat(rot) if np.isscalar(rot) else np.asarray(rot, float)
            self.rgb[i] = rgb
            self.label[i] = L[label]
            self.inst[i] = inst
            slots.append(i)
        rec = dict(inst=inst, kind=kind, noun=noun, label=L[label], label_name=label, colour=colour,
                   xy=[float(xy[0]), float(xy[1])], radius=float(radius), base_z=float(base_z),
                   support=int(support), target=bool(target and noun), moving=bool(moving), slots=slots, **attrs)
        self.objects.append(rec)
        if base_z < 0.3 and kind not in ("building", "wall", "curb", "ceiling", "platform", "slab", "stairs", "ramp"):
            self.footprints.append((float(xy[0]), float(xy[1]), float(radius)))
        return rec

    def clear(self, x, y, r, margin=0.3) -> bool:
        return all(math.hypot(x - a, y - b) >= r + c + margin for a, b, c in self.footprints)

    # object library -----------------------------------------------------------------------------------
    def colour(self, options) -> str:
        return str(self.rng.choice(options))

    def trash_can(self, x, y, z=0.0, support=0, **kw):
        r, h = self.rng.uniform(0.22, 0.32), self.rng.uniform(0.40, 0.52)
        c = kw.pop("colour", None) or self.colour(["black", "green", "grey", "blue", "orange"])
        return self.add("trash_can", "trash can", "Trash Can", [(CYLINDER, (x, y, z + h), (r, h), 0.0)],
                        colour=c, xy=(x, y), radius=r, base_z=z, support=support, target=True, **kw)

    def hydrant(self, x, y, **kw):
        c = kw.pop("colour", None) or self.colour(["red", "yellow"])
        return self.add("hydrant", "fire hydrant", "Fire Hydrant",
                        [(CYLINDER, (x, y, 0.35), (0.14, 0.35), 0.0), (SPHERE, (x, y, 0.72), (0.16,), 0.0)],
                        colour=c, xy=(x, y), radius=0.16, target=True, **kw)

    def bench(self, x, y, yaw, z=0.0, support=0, noun="bench", label="Bench", **kw):
        hx, hy, hz = self.rng.uniform(0.7, 1.0), self.rng.uniform(0.22, 0.3), self.rng.uniform(0.22, 0.28)
        c = kw.pop("colour", None) or self.colour(["brown", "green", "black", "white"])
        return self.add("bench", noun, label, [(BOX, (x, y, z + hz), (hx, hy, hz), yaw)], colour=c,
                        xy=(x, y), radius=hx, base_z=z, support=support, target=True, **kw)

    def mailbox(self, x, y, **kw):
        c = kw.pop("colour", None) or self.colour(["blue", "yellow", "red"])
        return self.add("mailbox", "mailbox", "Mailbox", [(BOX, (x, y, 0.55), (0.22, 0.22, 0.55), 0.0)],
                        colour=c, xy=(x, y), radius=0.3, target=True, **kw)

    def pole(self, x, y, light=True, **kw):
        h = self.rng.uniform(2.2, 3.0)
        c = kw.pop("colour", None) or self.colour(["grey", "black", "green"])
        name = "Street Light" if light else "Pole"
        return self.add("street_light" if light else "pole", "street light" if light else "pole", name,
                        [(CYLINDER, (x, y, h), (0.07, h), 0.0)], colour=c, xy=(x, y), radius=0.08,
                        target=light, **kw)

    def person(self, x, y, z=0.0, support=0, label="Person", moving=True, **kw):
        r, hl = self.rng.uniform(0.2, 0.25), self.rng.uniform(0.5, 0.62)
        c = kw.pop("colour", None) or self.colour(["red", "blue", "green", "yellow", "black", "white", "orange"])
        noun = "cyclist" if label == "Bicyclist" else "person"
        return self.add("person", noun, label, [(CAPSULE, (x, y, z + hl + r), (r, hl), 0.0)], colour=c,
                        xy=(x, y), radius=r, base_z=z, support=support, target=True, moving=moving, **kw)

    def tree(self, x, y, **kw):
        hh, cr = self.rng.uniform(1.2, 1.8), self.rng.uniform(0.9, 1.5)
        return self.add("tree", "tree", "Vegetation",
                        [(CYLINDER, (x, y, hh), (0.15, hh), 0.0), (SPHERE, (x, y, 2 * hh + 0.6 * cr), (cr,), 0.0)],
                        rgb=_STUFF_RGB["Vegetation"], xy=(x, y), radius=0.16, target=True, **kw)

    def bush(self, x, y, **kw):
        r = self.rng.uniform(0.4, 0.7)
        return self.add("bush", "bush", "Vegetation", [(SPHERE, (x, y, 0.6 * r), (r,), 0.0)],
                        rgb=_STUFF_RGB["Vegetation"], xy=(x, y), radius=r, target=False, **kw)

    def car(self, x, y, yaw=0.0, moving=False, **kw):
        c = kw.pop("colour", None) or self.colour(["red", "blue", "white", "black", "grey", "yellow"])
        hx, hy = 0.9, self.rng.uniform(2.0, 2.3)
        q = _yaw_quat(yaw)
        return self.add("car", "car", "Car", [(BOX, (x, y, 0.5), (hx, hy, 0.42), q),
                                               (BOX, (x, y - 0.2 * math.cos(yaw), 1.17), (0.8, 1.1, 0.27), q)],
                        colour=c, xy=(x, y), radius=1.0, target=True, moving=moving, **kw)

    def box_stuff(self, kind, label, cx, cy, cz, hx, hy, hz, yaw=0.0, **kw):
        rgb = kw.pop("rgb", None)
        if rgb is None:
            rgb = np.clip(np.asarray(_STUFF_RGB.get(label, (0.6, 0.6, 0.6))) * self.rng.uniform(0.8, 1.15, 3), 0, 1)
        return self.add(kind, kw.pop("noun", None), label, [(BOX, (cx, cy, cz), (hx, hy, hz), yaw)], rgb=rgb,
                        xy=(cx, cy), radius=max(hx, hy), **kw)

    def try_place(self, fn, xr, yr, r=0.5, tries=12, **kw):
        """Place an object at a random free spot in x-range xr and y-range yr."""
        xr, yr = sorted(xr), sorted(yr)
        for _ in range(tries):
            x, y = self.rng.uniform(*xr), self.rng.uniform(*yr)
            if self.clear(x, y, r):
                return fn(x, y, **kw)
        return None


Builder = _Builder  # public name for the v2 layouts (data_pipeline.layouts), which extend it
STUFF_RGB = _STUFF_RGB


# ---- layouts -------------------------------------------------------------------------------------
def _street(b: _Builder):
    rng = b.rng
    sw = rng.uniform(2.6, 4.0)
    bike = rng.random() < 0.6
    bw = rng.uniform(1.4, 1.9) if bike else 0.0
    # where the camera stands across the street: anywhere on the sidewalk, at its curb edge (the road and
    # bike lane fill half the view, so bicycles and pedestrians part at once), or, a cyclist's view, on
    # the bike lane itself
    stand = rng.random()
    if bike and stand < 0.2:
        a = sw + rng.uniform(0.45, bw - 0.45)
    elif stand < 0.75:
        a = sw - rng.uniform(0.35, 1.0)
    else:
        a = rng.uniform(0.8, sw - 0.8)
    x_bld, x_curb = -a, sw - a  # near building face, near curb line
    b.flags["camera_on"] = "bike_lane" if a > sw else "sidewalk"
    road_w = rng.uniform(5.6, 7.5)
    park = rng.random() < 0.5
    pw = rng.uniform(2.0, 2.5) if park else 0.0
    x_road0 = x_curb + bw
    x_far_curb = x_road0 + road_w + pw
    fsw = rng.uniform(2.5, 4.0)
    b.fill("Sidewalk")
    b.rect(x_curb, x_far_curb, -5, 80, "Road")
    if bike:
        b.rect(x_curb, x_road0, -5, 80, "Bike Lane")
    if park:
        b.rect(x_road0 + road_w, x_far_curb, -5, 80, "Parking")
    crosswalk = rng.random() < 0.7
    curb_w, curb_h = rng.uniform(0.15, 0.25), rng.uniform(0.12, 0.2)
    ys = [(-3.0, 60.0)]
    if crosswalk:
        yc, wc = rng.uniform(4.0, 9.0), rng.uniform(2.5, 3.8)
        b.rect(x_curb, x_far_curb, yc, yc + wc, "Crosswalk - Plain")
        b.rect(x_curb - 0.6, x_curb + 0.01, yc, yc + wc, "Curb Cut")
        b.rect(x_far_curb - 0.01, x_far_curb + 0.6, yc, yc + wc, "Curb Cut")
        ys = [(-3.0, yc), (yc + wc, 60.0)]
        b.flags["crosswalk"] = (float(yc), float(yc + wc))
    if b.flags["camera_on"] != "bike_lane" and rng.random() < 0.45:
        # winter: plowed snow banked along both road edges, open at the crosswalk and at one cleared gap;
        # walkers step over it, wheels must find the gap
        bank = rng.uniform(0.5, 1.0)
        yg = rng.uniform(3.0, 11.0)
        gaps = sorted(([b.flags["crosswalk"]] if crosswalk else []) + [(yg, yg + rng.uniform(1.5, 2.5))])
        cuts, y = [], -5.0
        for g0, g1 in gaps:
            if g0 > y:
                cuts.append((y, g0))
            y = max(y, g1)
        cuts.append((y, 80.0))
        for y0, y1 in cuts:
            b.rect(x_curb, x_curb + bank, y0, y1, "Snow")
            b.rect(x_far_curb - bank, x_far_curb, y0, y1, "Snow")
        b.flags["snow_banks"] = True
    for y0, y1 in ys:  # near and far curbs (boxes), interrupted at the curb cuts
        for xc, sgn in ((x_curb, -1), (x_far_curb, 1)):
            b.box_stuff("curb", "Curb", xc + sgn * curb_w / 2, (y0 + y1) / 2, curb_h / 2, curb_w / 2,
                        (y1 - y0) / 2, curb_h / 2)
    b.flags.update(curb_x=(float(x_curb), float(x_far_curb)), bike_lane=bool(bike))
    for xface, sgn in ((x_bld, -1), (x_far_curb + fsw, 1)):  # buildings on both sides
        y0 = rng.uniform(-3, 2)
        for _ in range(2):
            ln = rng.uniform(8, 25)
            hx, hz = rng.uniform(3, 5), rng.uniform(3, 9)
            b.box_stuff("building", "Building", xface + sgn * hx, y0 + ln / 2, hz, hx, ln / 2, hz)
            y0 += ln + rng.uniform(0, 4)
    # things on the near sidewalk
    near = (x_bld + 0.5, x_curb - 0.4)
    far = (x_far_curb + 0.4, x_far_curb + fsw - 0.5)
    for fn, n in ((b.trash_can, rng.integers(1, 3)), (b.bench, rng.integers(0, 2)), (b.hydrant, rng.integers(0, 2)),
                  (b.mailbox, rng.integers(0, 2)), (b.person, rng.integers(0, 3))):
        for _ in range(n):
            if fn == b.bench:
                b.try_place(lambda x, y: b.bench(x_bld + 0.45, y, math.pi / 2), near, (3, 13), r=1.0)
            else:
                b.try_place(fn, near, (2.5, 14), r=0.5)
    for fn, n in ((b.trash_can, rng.integers(0, 2)), (b.person, rng.integers(0, 2)), (b.tree, rng.integers(0, 2))):
        for _ in range(n):
            b.try_place(fn, far, (3, 15), r=0.6)
    b.try_place(b.pole, (x_curb - 0.5, x_curb - 0.3), (2, 12), r=0.2, light=rng.random() < 0.7)
    if rng.random() < 0.5:
        b.try_place(b.tree, (x_curb - 0.9, x_curb - 0.6), (4, 14), r=0.5)
    # vehicles: moving on the road, parked in the parking strip; a cyclist on the bike lane
    for _ in range(rng.integers(1, 3)):
        lane = rng.integers(0, 2)
        x = x_road0 + road_w * (0.25 + 0.5 * lane)
        b.try_place(lambda x_, y_: b.car(x_, y_, 0.0 if lane else math.pi, moving=True), (x - 0.2, x + 0.2), (6, 20),
                    r=2.2)
    if park:
        for _ in range(rng.integers(1, 3)):
            xp = x_road0 + road_w + pw / 2
            b.try_place(lambda x_, y_: b.car(x_, y_, 0.0, moving=False), (xp - 0.1, xp + 0.1), (3, 18), r=2.3)
    if bike and rng.random() < 0.5:
        b.try_place(lambda x, y: b.person(x, y, label="Bicyclist"), (x_curb + 0.5, x_road0 - 0.5), (4, 14), r=0.4)
    if crosswalk and rng.random() < 0.4:
        yc0, yc1 = b.flags["crosswalk"]
        b.try_place(b.person, (x_curb + 0.5, x_far_curb - 0.5), (yc0 + 0.5, yc1 - 0.5), r=0.4)


def _park(b: _Builder):
    rng = b.rng
    winter = rng.random() < 0.5
    b.fill("Snow" if winter else "Terrain")
    b.flags["winter"] = bool(winter)
    cycle_path = rng.random() < 0.7  # a cycle path along a foot path: bicycles keep to it, walkers do not
    path_label = "Sidewalk" if cycle_path else str(rng.choice(["Sidewalk", "Pedestrian Area"]))
    pw = rng.uniform(1.8, 3.0)
    yb = rng.uniform(3.0, 6.5)
    side = 1 if rng.random() < 0.5 else -1
    x_main = rng.uniform(-0.3, 0.3)
    if cycle_path and rng.random() < 0.5:  # a cyclist's view: the camera on the cycle path
        x_main = -side * (pw / 2 + 0.7) + rng.uniform(-0.2, 0.2)
        b.flags["camera_on"] = "bike_lane"
    end_main = (x_main + rng.uniform(-3, 3), 40.0)
    branch_end = (side * rng.uniform(9.0, 14.0), yb + rng.uniform(3, 9))
    if rng.random() < 0.6:  # pond on the side away from the branch
        b.ellipse(-side * rng.uniform(3.5, 6.0), rng.uniform(6, 11), rng.uniform(1.5, 3.0), rng.uniform(1.2, 2.5), "Water")
    if rng.random() < 0.5:
        b.ellipse(side * rng.uniform(2.5, 5.0), rng.uniform(2.5, 5.0), rng.uniform(1.0, 2.0), rng.uniform(1.0, 1.8), "Sand")
    if not winter and rng.random() < 0.3:
        b.ellipse(rng.uniform(-6, 6), rng.uniform(9, 14), rng.uniform(1.5, 3), rng.uniform(1, 2), "Snow")
    if not winter and rng.random() < 0.55:
        # a sand area (playground, volleyball court) in the corner between the main path and the branch:
        # walkers cut across it, wheels keep to the paved path
        b.rect(x_main + side * rng.uniform(0.6, 1.2), side * rng.uniform(5.0, 9.0), b.y_near + rng.uniform(0.3, 1.2),
               yb + rng.uniform(0.0, 1.5), "Sand")
        b.flags["corner_sand"] = True
    b.path([(x_main, -2.0), (x_main, yb), end_main], pw, path_label)
    b.path([(x_main, yb), branch_end], pw * 0.9, path_label)
    if cycle_path:
        b.path([(x_main + side * (pw / 2 + 0.7), -2.0), (x_main + side * (pw / 2 + 0.7), 40.0)], 1.3, "Bike Lane")
        b.flags["bike_lane"] = True
    b.flags["path"] = path_label
    edge = pw / 2 + 0.5
    # things along the branch path (reached along the path, or across the snow / sand in its corner)
    bd = np.array(branch_end) - np.array([x_main, yb])
    bd /= np.linalg.norm(bd)
    nrm = np.array([-bd[1], bd[0]])
    for _ in range(rng.integers(1, 3)):
        t = rng.uniform(2.5, 7.0)
        off = (pw * 0.45 + rng.uniform(0.3, 0.6)) * (1 if rng.random() < 0.5 else -1)
        x, y = np.array([x_main, yb]) + t * bd + off * nrm
        fn = [b.trash_can, b.person, lambda x_, y_: b.bench(x_, y_, math.atan2(bd[1], bd[0])),
              lambda x_, y_: b.pole(x_, y_, light=True)][int(rng.integers(0, 4))]
        if b.clear(x, y, 0.6):
            fn(float(x), float(y))
    for _ in range(rng.integers(1, 3)):
        s = 1 if rng.random() < 0.5 else -1
        b.try_place(lambda x, y: b.bench(x, y, math.pi / 2), (x_main + s * edge, x_main + s * (edge + 0.3)),
                    (2.5, 12), r=1.1)
    for _ in range(rng.integers(1, 3)):
        b.try_place(b.trash_can, (x_main - edge - 0.3, x_main + edge + 0.3), (2.5, 12), r=0.5)
    for _ in range(rng.integers(1, 4)):
        s = 1 if rng.random() < 0.5 else -1
        b.try_place(b.tree, (x_main + s * (edge + 1), x_main + s * (edge + 6)), (3, 15), r=1.0)
    for _ in range(rng.integers(0, 3)):
        b.try_place(b.bush, (-6, 6), (3, 14), r=0.8)
    for _ in range(rng.integers(0, 3)):
        b.try_place(b.person, (x_main - pw / 3, x_main + pw / 3), (3, 13), r=0.5)
    if rng.random() < 0.5:
        b.try_place(b.pole, (x_main + edge, x_main + edge + 0.2), (3, 12), r=0.2, light=True)
    if rng.random() < 0.3:  # a dog: horizontal capsule, a ground animal
        def dog(x, y):
            q = _quat_mul(_yaw_quat(rng.uniform(0, math.pi)), np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0]))
            return b.add("dog", "dog", "Ground Animal", [(CAPSULE, (x, y, 0.32), (0.16, 0.28), q)],
                         colour=b.colour(["brown", "black", "white"]), xy=(x, y), radius=0.45, target=True, moving=True)
        b.try_place(dog, (-3, 3), (3, 10), r=0.5)


def _platform_scene(b: _Builder, indoor: bool):
    """A raised platform with stairs and (usually) a ramp; shared by the plaza and some indoor halls."""
    rng = b.rng
    hp = rng.uniform(0.45, 0.9) if not indoor else rng.uniform(0.3, 0.5)
    yp = rng.uniform(5.5, 9.0)
    dp = rng.uniform(6.0, 10.0)
    wp = rng.uniform(10.0, 16.0)
    xo = rng.uniform(-2.0, 2.0)
    floor = "Pedestrian Area"
    wall = b.box_stuff("platform", "Wall", xo, yp + dp / 2, (hp - 0.03) / 2, wp / 2, dp / 2, (hp - 0.03) / 2)
    slab = b.box_stuff("slab", "Pedestrian Area" if not indoor else floor, xo, yp + dp / 2 + 0.01, hp - 0.025,
                       wp / 2 - 0.01, dp / 2 - 0.01, 0.025, rgb=b.class_rgb[L[floor]] * 1.05)
    if wall is None or slab is None:
        return None
    b.flags.update(platform=(float(xo - wp / 2), float(xo + wp / 2), float(yp), float(yp + dp), float(hp)))
    n = int(rng.integers(3, 6))
    tread = rng.uniform(0.28, 0.4)
    ws = rng.uniform(1.8, 3.0)
    s = 1 if rng.random() < 0.5 else -1
    xs = xo + s * rng.uniform(0.5, 2.5)
    parts = []
    for k in range(n):
        depth_k = (n - k) * tread
        hk = (k + 1) * hp / n
        parts.append((BOX, (xs, yp - depth_k / 2, hk / 2), (ws / 2, depth_k / 2, hk / 2), 0.0))
    b.add("stairs", "stairs", "Curb", parts, rgb=_STUFF_RGB["Curb"], xy=(xs, yp - n * tread / 2), radius=ws / 2)
    b.flags["stairs_x"] = float(xs)
    if rng.random() < 0.8:
        th = math.radians(rng.uniform(5.0, 8.0))
        Lr = hp / math.tan(th)
        wr = rng.uniform(1.4, 2.2)
        xr = xs - s * rng.uniform(ws / 2 + wr / 2 + 1.5, ws / 2 + wr / 2 + 4.0)
        t = 0.1
        nrm = np.array([0.0, -math.sin(th), math.cos(th)])
        c = np.array([xr, yp - Lr / 2, hp / 2]) - t / 2 * nrm
        q = np.array([math.cos(th / 2), math.sin(th / 2), 0.0, 0.0])
        b.add("ramp", "ramp", "Curb Cut", [(BOX, tuple(c), (wr / 2, math.hypot(Lr, hp) / 2, t / 2), q)],
              rgb=_STUFF_RGB["Curb Cut"], xy=(xr, yp - Lr / 2), radius=wr / 2)
        b.flags["ramp_x"] = float(xr)
    # things on the platform
    sup = slab["inst"]
    xlo, xhi = xo - wp / 2 + 0.6, xo + wp / 2 - 0.6
    for _ in range(rng.integers(1, 3)):
        b.try_place(lambda x, y: b.trash_can(x, y, z=hp, support=sup, on_platform=True), (xlo, xhi), (yp + 0.8, yp + 4), r=0.5)
    if rng.random() < 0.6:
        b.try_place(lambda x, y: b.bench(x, y, 0.0, z=hp, support=sup, on_platform=True), (xlo, xhi), (yp + 1, yp + 4), r=1.1)
    if rng.random() < 0.6:
        b.try_place(lambda x, y: b.person(x, y, z=hp, support=sup, on_platform=True), (xlo, xhi), (yp + 0.8, yp + 4), r=0.5)
    if not indoor and rng.random() < 0.6:
        def sign(x, y):
            c = b.colour(["blue", "red", "green", "white"])
            return b.add("sign", "sign", "Traffic Sign (Front)",
                         [(CYLINDER, (x, y, hp + 0.8), (0.04, 0.8), 0.0), (BOX, (x, y, hp + 1.8), (0.35, 0.03, 0.25), 0.0)],
                         colour=c, xy=(x, y), radius=0.35, base_z=hp, support=sup, target=True, on_platform=True)
        b.try_place(sign, (xlo, xhi), (yp + 0.8, yp + 3), r=0.5)
    return hp


def _plaza(b: _Builder):
    rng = b.rng
    b.fill("Pedestrian Area")
    if rng.random() < 0.4:
        b.ellipse(rng.uniform(-5, 5), rng.uniform(2.5, 4.5), rng.uniform(1.0, 1.8), rng.uniform(0.8, 1.3), "Water")
    if rng.random() < 0.4:
        b.rect(-8, -4.5 + rng.uniform(-1, 1), -2, 6, "Terrain")
    _platform_scene(b, indoor=False)
    yp = b.flags.get("platform", (0, 0, 8, 0, 0))[2]
    if rng.random() < 0.9:
        # snow left on the square after a cleared lane was swept, or a sand area (a playground): a band across
        # the direct line with paving on one side. Walkers cross it; wheels go round (snow stops them).
        lab = "Snow" if rng.random() < 0.8 else "Sand"
        side = 1 if rng.random() < 0.5 else -1
        y0 = b.y_near + rng.uniform(0.4, 1.2)  # starts just ahead of the camera, so it fills the view
        # the lane's edge inside the view at the band's near edge (else the image shows no way round)
        x_lane = side * min(2.5, rng.uniform(0.3, 0.65) * y0 * b.view_tan)
        y1 = min(y0 + rng.uniform(1.5, 4.0), yp - 0.8)
        x_out = -side * rng.uniform(2.5, 7.0)  # often paving on both sides
        b.rect(x_lane, x_out, y0, y1, lab)
        b.flags["patch"] = (float(min(x_lane, x_out)), float(max(x_lane, x_out)), float(y0), float(y1), lab)
        for _ in range(rng.integers(1, 3)):  # things beyond it
            fn = [b.trash_can, b.person, lambda x, y: b.pole(x, y, light=True)][int(rng.integers(0, 3))]
            b.try_place(fn, (-5, 5), (y1 + 0.4, max(y1 + 0.5, yp - 0.5)), r=0.5)
    for _ in range(rng.integers(1, 3)):
        b.try_place(b.trash_can, (-5, 5), (2.5, yp - 2.0), r=0.5)
    if rng.random() < 0.5:
        b.try_place(lambda x, y: b.bench(x, y, 0.0), (-5, 5), (2.5, yp - 2.5), r=1.1)
    for _ in range(rng.integers(0, 3)):
        b.try_place(b.person, (-5, 5), (2.5, yp - 1.5), r=0.5)
    for _ in range(rng.integers(0, 3)):
        b.try_place(lambda x, y: b.pole(x, y, light=False), (-5, 5), (2.5, yp - 1.5), r=0.3)
    if rng.random() < 0.4:
        def rack(x, y):
            return b.box_stuff("bike_rack", "Bike Rack", x, y, 0.4, 0.8, 0.05, 0.4, noun="bike rack",
                               rgb=COLOURS["grey"], target=True, colour="grey")
        b.try_place(rack, (-5, 5), (2.5, yp - 2), r=0.9)
    for _ in range(rng.integers(0, 2)):
        b.try_place(b.tree, (-7, 7), (3, yp - 1.0), r=1.0)


def _indoor(b: _Builder):
    rng = b.rng
    b.fill("Pedestrian Area")
    b.class_rgb[L["Pedestrian Area"]] = np.clip(
        np.asarray(COLOURS[b.colour(["beige", "grey", "brown", "white"])]) * rng.uniform(0.85, 1.05, 3), 0, 1)
    wl, wr = rng.uniform(3.0, 5.5), rng.uniform(3.0, 5.5)
    yb = rng.uniform(11.0, 16.0)
    hw = rng.uniform(2.8, 3.5)
    wall_rgb = np.asarray(COLOURS[b.colour(["white", "beige", "grey"])])
    b.box_stuff("wall", "Wall", -wl - 0.15, yb / 2, hw / 2, 0.15, yb / 2 + 3, hw / 2, rgb=wall_rgb)
    b.box_stuff("wall", "Wall", wr + 0.15, yb / 2, hw / 2, 0.15, yb / 2 + 3, hw / 2, rgb=wall_rgb)
    b.box_stuff("wall", "Wall", (wr - wl) / 2, yb + 0.15, hw / 2, (wl + wr) / 2 + 0.3, 0.15, hw / 2, rgb=wall_rgb * 0.95)
    b.box_stuff("ceiling", "Building", (wr - wl) / 2, yb / 2, hw + 0.1, (wl + wr) / 2 + 0.3, yb / 2 + 3, 0.1,
                rgb=np.array([0.9, 0.9, 0.88]))
    b.flags["walls"] = (float(-wl), float(wr), float(yb))
    xr = (-wl + 0.8, wr - 0.8)
    if rng.random() < 0.6:  # a pantry counter with a sofa or table behind it
        xc, yc = rng.uniform(-1.5, 1.5), rng.uniform(5.0, 8.0)
        cnt = b.box_stuff("counter", "Barrier", xc, yc, 0.5, rng.uniform(1.0, 1.6), 0.35, 0.5, noun="counter",
                          target=True, rgb=COLOURS[b.colour(["white", "brown", "grey"])])
        if cnt is not None:
            b.footprints.append((xc, yc, 1.2))
            fn = b.bench if rng.random() < 0.6 else None
            yb2 = yc + rng.uniform(1.6, 2.6)
            if fn is not None:
                b.bench(xc + rng.uniform(-0.5, 0.5), yb2, 0.0, noun="sofa",
                        colour=b.colour(["beige", "grey", "blue", "brown"]))
            else:
                b.box_stuff("table", "Barrier", xc + rng.uniform(-0.5, 0.5), yb2, 0.37, 0.6, 0.4, 0.37, noun="table",
                            colour=(c := b.colour(["white", "brown", "black"])), rgb=COLOURS[c], target=True)
    for _ in range(rng.integers(1, 3)):
        def table(x, y):
            c = b.colour(["white", "brown", "black"])
            return b.box_stuff("table", "Barrier", x, y, 0.37, 0.6, 0.4, 0.37, noun="table", colour=c,
                               rgb=COLOURS[c], target=True)
        b.try_place(table, xr, (2.5, yb - 1.5), r=0.8)
    for _ in range(rng.integers(0, 2)):
        b.try_place(lambda x, y: b.bench(x, y, 0.0, noun="sofa", colour=b.colour(["beige", "grey", "blue"])),
                    xr, (3, yb - 1.5), r=1.1)
    for _ in range(rng.integers(1, 3)):
        b.try_place(b.trash_can, xr, (2.5, yb - 1), r=0.5)
    for _ in range(rng.integers(0, 3)):
        def plant(x, y):
            return b.add("plant", "plant", "Vegetation", [(CYLINDER, (x, y, 0.2), (0.2, 0.2), 0.0),
                                                          (SPHERE, (x, y, 0.75), (0.4,), 0.0)],
                         rgb=_STUFF_RGB["Vegetation"], xy=(x, y), radius=0.4, target=True)
        b.try_place(plant, xr, (2.5, yb - 1), r=0.5)
    for _ in range(rng.integers(0, 3)):
        b.try_place(b.person, xr, (2.5, yb - 1.5), r=0.5)
    if rng.random() < 0.4:
        b.try_place(lambda x, y: b.add("pillar", "pillar", "Pole", [(CYLINDER, (x, y, hw / 2), (0.25, hw / 2), 0.0)],
                                       rgb=wall_rgb, xy=(x, y), radius=0.25), xr, (3, yb - 2), r=0.5)


def sample_scene(seed: int, index: int, cfg: SceneConfig = SceneConfig(), attempt: int = 0,
                 layout: str | None = None) -> Scene:
    """The scene of (seed, index, attempt): layout, geometry, ground grid, lighting and camera.

    `layout` forces one of LAYOUTS (otherwise drawn with `cfg.layout_weights`).
    """
    for name, v in (("seed", seed), ("index", index), ("attempt", attempt)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"sample_scene: {name} must be a non-negative int, got {v!r}")
    if layout is not None and layout not in LAYOUTS:
        raise ValueError(f"sample_scene: layout must be one of {LAYOUTS}, got {layout!r}")
    rng = np.random.default_rng([int(seed), int(index), int(attempt)])
    scene_seed = int(np.random.default_rng([int(seed), int(index)]).integers(0, 2**62))
    if layout is None:
        w = np.asarray(cfg.layout_weights if cfg.layout_weights is not None else [1.0] * len(cfg.layouts), float)
        layout = str(cfg.layouts[rng.choice(len(cfg.layouts), p=w / w.sum())])
    b = _Builder(cfg, rng)
    b.flags = {}
    b.class_rgb = np.full((NUM_LABELS, 3), 0.5)
    for n, c in _STUFF_RGB.items():
        b.class_rgb[L[n]] = np.clip(np.asarray(c) * rng.uniform(0.85, 1.12, 3), 0, 1)
    if rng.random() < 0.5:
        b.class_rgb[L["Bike Lane"]] = np.clip(np.array([0.25, 0.5, 0.3]) * rng.uniform(0.85, 1.12, 3), 0, 1)
    # camera: height of the carrying embodiment's sensor, pitch, field of view
    height = rng.uniform(0.45, 1.7)
    pitch = math.radians(rng.uniform(6.0, 24.0))
    fovy = math.radians(rng.uniform(55.0, 80.0))
    b.view_tan = math.tan(fovy / 2)
    b.y_near = near_ground_y(height, pitch, fovy)
    {"street": _street, "park": _park, "plaza": _plaza, "indoor": _indoor}[layout](b)
    indoor = layout == "indoor"
    dusk = (not indoor) and rng.random() < 0.12
    fog = float(rng.uniform(0.04, 0.09)) if (not indoor and not dusk and rng.random() < 0.08) else 0.0
    if indoor:
        ld = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.6, -0.1), 1.0])
        light, ambient = rng.uniform(0.45, 0.6), rng.uniform(0.4, 0.5)
        sky = np.array([[0.85, 0.85, 0.85], [0.8, 0.8, 0.8]])
    else:
        az, el = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(25, 70))
        ld = np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
        light, ambient = rng.uniform(0.6, 0.8), rng.uniform(0.3, 0.42)
        sky = np.array([[0.75, 0.82, 0.92], [0.35, 0.55, 0.85]]) * rng.uniform(0.9, 1.1)
    if dusk:
        light, ambient = light * 0.45, ambient * 0.55
        sky = sky * 0.35 + np.array([0.2, 0.1, 0.05])
    if fog:
        sky[:] = sky.mean(0) * 0.3 + 0.6
    b.flags.update(dusk=bool(dusk), fog=fog)
    if rng.random() < 0.5:  # mirror the scene left-right: x -> -x
        b.pos[1:, 0] *= -1
        b.quat[1:, 2:] *= -1
        b.ground = b.ground[:, ::-1].copy()
        for o in b.objects:
            o["xy"][0] = -o["xy"][0]
        for k in ("curb_x",):
            if k in b.flags:
                b.flags[k] = tuple(sorted(-v for v in b.flags[k]))
        for k in ("stairs_x", "ramp_x"):
            if k in b.flags:
                b.flags[k] = -b.flags[k]
        if "platform" in b.flags:
            x0, x1, y0, y1, h = b.flags["platform"]
            b.flags["platform"] = (-x1, -x0, y0, y1, h)
        if "patch" in b.flags:
            x0, x1, y0, y1, lab = b.flags["patch"]
            b.flags["patch"] = (-x1, -x0, y0, y1, lab)
        if "walls" in b.flags:
            l, r, yb = b.flags["walls"]
            b.flags["walls"] = (-r, -l, yb)
        b.flags["mirrored"] = True
    return Scene(
        seed=int(seed), index=int(index), attempt=int(attempt), scene_seed=scene_seed, layout=layout,
        geom_pos=b.pos.astype(np.float32), geom_quat=b.quat.astype(np.float32), geom_size=b.size.astype(np.float32),
        geom_rgb=b.rgb.astype(np.float32), geom_label=b.label.astype(np.int32), geom_inst=b.inst.astype(np.int32),
        geom_visible=b.visible.copy(), ground=b.ground, ground_origin=b.origin.astype(np.float32),
        ground_cell=float(cfg.cell), class_rgb=b.class_rgb.astype(np.float32),
        light_dir=(ld / np.linalg.norm(ld)).astype(np.float32), light=float(light), ambient=float(ambient),
        sky_rgb=np.clip(sky, 0, 1).astype(np.float32), fog=fog, cam_height=float(height), cam_pitch=float(pitch),
        cam_fovy=float(fovy), objects=b.objects, flags=b.flags)


def topdown(scene: Scene, cfg: SceneConfig = SceneConfig(), clearance: float = 1.0) -> np.ndarray:
    """Bird's-eye semantic map u8[T,T] (see `topdown_maps`)."""
    return topdown_maps(scene, cfg, clearance)[0]


def topdown_maps(scene: Scene, cfg: SceneConfig = SceneConfig(), clearance: float = 1.0, sub: int = 3):
    """Bird's-eye maps on the ground grid: (classes u8[T,T], top-surface height f32[T,T] in metres).

    Classes are the ground classes with obstacle footprints. Every visible geom whose bottom is below
    `clearance` metres paints each cell whose `sub` x `sub` sample points (at the centres of a regular
    sub-grid) include one inside its footprint (its horizontal cross-section's bounding shape: a
    rotated rectangle for boxes, a disc otherwise), lower tops first, so the map shows the top-most
    surface (a platform's slab over its walls, a ramp over the ground) and thin things (a 0.15 m curb,
    a 0.07 m pole) always mark a cell (sample spacing 0.083 m at 0.25 m cells). Overhangs (tree crowns,
    ceilings) are left out. The ground class is the class at the cell centre.
    """
    T, c = cfg.grid_cells, scene.ground_cell
    ox, oy = float(scene.ground_origin[0]), float(scene.ground_origin[1])
    out = scene.ground.copy()
    offs = (np.arange(sub) + 0.5) / sub * c  # sample offsets inside a cell
    types = cfg.slot_types()
    items = []
    for g in range(1, len(types)):
        if not scene.geom_visible[g]:
            continue
        R = quat_to_mat(scene.geom_quat[g])
        s = scene.geom_size[g].astype(np.float64)
        p = scene.geom_pos[g].astype(np.float64)
        t = types[g]
        if t == BOX:
            ext_z = np.abs(R[2]) @ s
        elif t == SPHERE:
            ext_z = s[0]
        else:  # capsule / cylinder along local z
            ext_z = abs(R[2, 2]) * (s[1] + (s[0] if t == CAPSULE else 0)) + math.sqrt(max(0, 1 - R[2, 2] ** 2)) * s[0]
        bottom, top = p[2] - ext_z, p[2] + ext_z
        if bottom >= clearance:
            continue
        items.append((top, g, t, R, s, p))
    height = np.zeros(out.shape, np.float32)
    for top, g, t, R, s, p in sorted(items, key=lambda x: x[0]):
        if t == BOX:
            # footprint = rectangle in the box's yaw frame bounding the box's horizontal projection
            # (exact for yaw-only boxes and for ramps pitched about their local x axis)
            yaw = math.atan2(R[1, 0], R[0, 0])
            cu, su = math.cos(yaw), math.sin(yaw)
            ex = float(np.abs(cu * R[0] + su * R[1]) @ s)
            ey = float(np.abs(-su * R[0] + cu * R[1]) @ s)
            reach = math.hypot(ex, ey)
        else:
            r = s[0] + s[1] if (t == CAPSULE and abs(R[2, 2]) < 0.5) else s[0]  # lying capsule: its length
            reach = r
        j0 = max(0, int(math.floor((p[0] - reach - ox) / c)))
        j1 = min(T, int(math.floor((p[0] + reach - ox) / c)) + 1)
        i0 = max(0, int(math.floor((p[1] - reach - oy) / c)))
        i1 = min(T, int(math.floor((p[1] + reach - oy) / c)) + 1)
        if j0 >= j1 or i0 >= i1:
            continue
        xs = ox + np.arange(j0, j1)[:, None] * c + offs[None, :]  # [nj, sub]
        ys = oy + np.arange(i0, i1)[:, None] * c + offs[None, :]  # [ni, sub]
        dx = xs[None, :, None, :] - p[0]  # [1, nj, 1, sub]
        dy = ys[:, None, :, None] - p[1]  # [ni, 1, sub, 1]
        if t == BOX:
            m = (np.abs(cu * dx + su * dy) <= ex) & (np.abs(-su * dx + cu * dy) <= ey)
        else:
            m = dx * dx + dy * dy <= r * r
        m = m.any(axis=(2, 3))  # [ni, nj]
        out[i0:i1, j0:j1][m] = scene.geom_label[g]
        height[i0:i1, j0:j1][m] = top
    return out, height
