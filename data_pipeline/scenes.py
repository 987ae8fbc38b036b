"""The scene model shared by both generators: labels, scene types, camera, batches, MJCF, top-down maps.

A scene is one MJCF *template* (a ground plane plus a fixed number of geom slots of each primitive type)
and, per scene, arrays that vary: slot positions, rotations, sizes, colours, Mapillary Vistas class ids,
instance ids and visibility, a 2-D ground class grid looked up where a ray hits the plane, lighting and
the camera (height, pitch, field of view). Slot types are static, so a batch of scenes is a pytree of
arrays with a leading scene axis that the renderer vmaps over, the same way domain randomisation vmaps
over a batched MJX model (`render.geometry` feeds `geom_pos` / `geom_quat` through `mjx.kinematics`).

World frame (see docs/architecture.md, "Dataset on disk"): metres, z up, ground plane z = 0, the camera
stands at x = y = 0 and looks along +y (x to the right). Camera frame: OpenCV (x right, y down, z
forward); `cam_T_world` maps camera-frame points to world points. Quaternions are (w, x, y, z), MuJoCo's
order.

What fills a scene is a generator's: v1 in `data_pipeline.layouts_v1` (its slot filler `Builder` is the
base of v2's), v2 in `data_pipeline.layouts`; `generate.sample_scene` picks by `SceneConfig.generator`.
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

#: Base albedo of "stuff" classes (ground and structures), jittered per scene by the generators.
STUFF_RGB = {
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
    generator: str = "v2"  # "v2" (data_pipeline.layouts, default) or "v1" (data_pipeline.layouts_v1)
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


def yaw_quat(a: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by `a` radians about world z."""
    return np.array([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])


def quat_mul(a, b):
    """Hamilton product a * b of quaternions (w, x, y, z): rotate by b, then by a."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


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
# Top-down maps (the closed loop's grid world and the dataset's topdown arrays)
# --------------------------------------------------------------------------------------------------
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
