"""Embodiment-conditioned traversability cost maps (paper, "CE-RRT*: Automated Trace Generation").

For an embodiment e with cost configuration K_e = {S_free, S_soft, rho_e} (paper eq. 7):

    C_base(p) = 0              if M(p) in S_free
              = rho_e(M(p))    if M(p) in S_soft                                  (eq. 8)
              = C_obs          otherwise
    T_e       = {p | M(p) in S_free u S_soft}                                     (eq. 9)
    P_ext(p)  = lambda_ext * max(0, 1 - d_free(p) / d_max),   p in T_e            (eq. 10)
    P_int(p)  = C_obs + beta * min(1, d_obs(p) / d_int),       p not in T_e       (eq. 11)
    C_e(p)    = C_base(p) + P_ext(p) if p in T_e else P_int(p)                     (eq. 12)

then C_e is clipped to ``params.clip`` ("clipped to a fixed numerical range before planning").
d_free(p) is the Euclidean distance between the centre of p and the centre of the nearest pixel outside
T_e, d_obs(p) the distance to the nearest pixel inside T_e (exact, ``cv2.DIST_MASK_PRECISE``). Where the
other set is empty the distance is infinite (P_ext = 0, P_int = C_obs + beta). Pixels beyond the image
border are not obstacles.

Distances ``d_max`` and ``d_int`` are given in pixels of an image ``reference_width`` wide and scale
with the actual width (so labels at 128 px and 256 px look alike); ``reference_width = 0`` disables it.

The "agnostic" cost (stage-1 traces of VL-Tracer) uses only hard obstacles: a class that is an obstacle
for every configured embodiment is an obstacle, every other class is free (C_base = 0); eqs. 9-12 are then
applied unchanged with that traversable set.

Defaults live in ``data_pipeline/costs.toml``, derived from NaviTrace's per-embodiment penalty table
(``derive_cost_config``, documented in docs/costmaps.md).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import tomllib
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np

from ctjax.embodiments import EMBODIMENTS, NAVITRACE_NAMES, embodiment_id

_HERE = Path(__file__).resolve().parent
REFERENCE_DIR = _HERE / "reference"
DEFAULT_COSTS_TOML = _HERE / "costs.toml"
NAVITRACE_TSV = REFERENCE_DIR / "navitrace_category_penalty.tsv"
ID2LABEL_JSON = REFERENCE_DIR / "mapillary_vistas_id2label.json"
AGNOSTIC = "agnostic"


def _load_class_names() -> tuple[str, ...]:
    raw = json.loads(ID2LABEL_JSON.read_text())
    n = len(raw)
    if sorted(int(k) for k in raw) != list(range(n)):
        raise ValueError(f"{ID2LABEL_JSON}: ids must be 0..{n - 1}")
    return tuple(raw[str(i)] for i in range(n))


CLASS_NAMES: tuple[str, ...] = _load_class_names()  # Mapillary Vistas v1.2, ids 0..64
NUM_CLASSES = len(CLASS_NAMES)
CLASS_ID: dict[str, int] = {n: i for i, n in enumerate(CLASS_NAMES)}


@dataclasses.dataclass(frozen=True)
class CostParams:
    """Shared constants of eqs. 8-12 (values are ours; the paper gives none)."""

    c_obs: float = 1.0  # C_obs, obstacle threshold of the planner
    lambda_ext: float = 0.3  # lambda_ext, clearance penalty inside T_e
    d_max: float = 12.0  # d_max [px at reference_width]
    beta: float = 1.0  # beta, depth-into-obstacle penalty
    d_int: float = 12.0  # d_int [px at reference_width]
    clip: tuple[float, float] = (0.0, 2.0)  # clip range; clip[1] is C_max of the planner weight (eq. 14)
    reference_width: int = 256  # width at which d_max, d_int are given; 0 = no scaling


@dataclasses.dataclass(frozen=True)
class EmbodimentCost:
    """K_e = {S_free, S_soft, rho_e} (eq. 7), classes as Mapillary ids; every other class is obstacle."""

    free: frozenset[int]
    soft: tuple[tuple[int, float], ...]  # (class id, rho) pairs, sorted by id
    # (class id, radius px at reference_width): pixels within the radius of that class are obstacles
    # (a clearance kept from it, e.g. a robot from people); from [overrides.<name>].inflate
    inflate: tuple[tuple[int, float], ...] = ()

    @property
    def rho(self) -> dict[int, float]:
        return dict(self.soft)


@dataclasses.dataclass(frozen=True)
class CostConfig:
    params: CostParams
    embodiments: tuple[tuple[str, EmbodimentCost], ...]  # in ctjax.embodiments order where known

    def get(self, name: str) -> EmbodimentCost:
        for n, k in self.embodiments:
            if n == name:
                return k
        raise ValueError(f"embodiment: {name!r} has no cost config; configured: {[n for n, _ in self.embodiments]}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.embodiments)


class CostConfigError(ValueError):
    """A cost config has an unknown key, an unknown class name or a bad value."""


# ----------------------------------------------------------------------------------------------------
# Config parsing


def _class_id(name: Any, where: str) -> int:
    if not isinstance(name, str):
        raise CostConfigError(f"{where}: class names must be strings, got {name!r}")
    if name not in CLASS_ID:
        raise CostConfigError(
            f"{where}: unknown class name {name!r}; expected a Mapillary Vistas v1.2 name such as "
            f"'Road', 'Sidewalk' (see data_pipeline/reference/mapillary_vistas_id2label.json)"
        )
    return CLASS_ID[name]


def _check_keys(d: Mapping[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise CostConfigError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def _float(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise CostConfigError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def parse_cost_config(raw: Mapping[str, Any], source: str = "<dict>") -> CostConfig:
    """Validate a TOML-shaped dict (see costs.toml) into a CostConfig; errors name the key and source."""
    _check_keys(raw, {"params", "embodiments", "derivation", "overrides"}, source)
    p_raw = dict(raw.get("params", {}))
    fields = {f.name for f in dataclasses.fields(CostParams)}
    _check_keys(p_raw, fields, f"{source} [params]")
    kw: dict[str, Any] = {}
    for k, v in p_raw.items():
        where = f"{source} [params].{k}"
        if k == "clip":
            if not isinstance(v, (list, tuple)) or len(v) != 2:
                raise CostConfigError(f"{where}: expected [lo, hi], got {v!r}")
            kw[k] = (_float(v[0], where), _float(v[1], where))
        elif k == "reference_width":
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise CostConfigError(f"{where}: expected an integer >= 0, got {v!r}")
            kw[k] = v
        else:
            kw[k] = _float(v, where)
    params = CostParams(**kw)
    if params.c_obs <= 0:
        raise CostConfigError(f"{source} [params].c_obs: expected > 0, got {params.c_obs}")
    for k in ("lambda_ext", "beta"):
        if getattr(params, k) < 0:
            raise CostConfigError(f"{source} [params].{k}: expected >= 0, got {getattr(params, k)}")
    for k in ("d_max", "d_int"):
        if getattr(params, k) <= 0:
            raise CostConfigError(f"{source} [params].{k}: expected > 0 pixels, got {getattr(params, k)}")
    lo, hi = params.clip
    if not (lo < params.c_obs < hi):
        raise CostConfigError(f"{source} [params].clip: expected lo < c_obs < hi, got {params.clip} (c_obs {params.c_obs})")
    if "derivation" in raw:
        _check_keys(raw["derivation"], {"source", "obstacle_min_penalty", "rho_per_penalty", "note"},
                    f"{source} [derivation]")

    embs = raw.get("embodiments", {})
    if not isinstance(embs, Mapping) or not embs:
        raise CostConfigError(f"{source} [embodiments]: expected at least one table [embodiments.<name>]")
    out: list[tuple[str, EmbodimentCost]] = []
    for name, tbl in embs.items():
        where = f"{source} [embodiments.{name}]"
        if name == AGNOSTIC:
            raise CostConfigError(f"{where}: {AGNOSTIC!r} is derived from the others and cannot be configured")
        if not isinstance(tbl, Mapping):
            raise CostConfigError(f"{where}: expected a table with 'free' and 'soft'")
        _check_keys(tbl, {"free", "soft"}, where)
        free_l = tbl.get("free", [])
        if not isinstance(free_l, (list, tuple)):
            raise CostConfigError(f"{where}.free: expected a list of class names")
        free = [_class_id(c, f"{where}.free") for c in free_l]
        soft_t = tbl.get("soft", {})
        if not isinstance(soft_t, Mapping):
            raise CostConfigError(f"{where}.soft: expected a table {{class name = rho}}")
        soft: dict[int, float] = {}
        for c, rho in soft_t.items():
            cid = _class_id(c, f"{where}.soft")
            r = _float(rho, f"{where}.soft.{c!r}")
            if not (0 < r and r + params.lambda_ext < params.c_obs):
                raise CostConfigError(
                    f"{where}.soft.{c!r}: rho must satisfy 0 < rho and rho + lambda_ext < c_obs "
                    f"(so soft pixels stay traversable for the planner), got rho={r}"
                )
            soft[cid] = r
        both = sorted(set(free) & set(soft))
        if both:
            raise CostConfigError(f"{where}: classes both free and soft: {[CLASS_NAMES[i] for i in both]}")
        if len(set(free)) != len(free):
            raise CostConfigError(f"{where}.free: duplicate class names")
        inflate: dict[int, float] = {}
        ov = raw.get("overrides", {}).get(name) if isinstance(raw.get("overrides", {}), Mapping) else None
        if ov is not None:
            free, soft, inflate = _apply_overrides(set(free), soft, ov, params, f"{source} [overrides.{name}]")
        out.append((name, EmbodimentCost(frozenset(free), tuple(sorted(soft.items())), tuple(sorted(inflate.items())))))
    ov_all = raw.get("overrides", {})
    if not isinstance(ov_all, Mapping):
        raise CostConfigError(f"{source} [overrides]: expected tables [overrides.<embodiment>]")
    unknown = sorted(set(ov_all) - {n for n, _ in out})
    if unknown:
        raise CostConfigError(f"{source} [overrides]: embodiment(s) {unknown} have no [embodiments.<name>] table")
    order = {n: i for i, n in enumerate(EMBODIMENTS)}
    out.sort(key=lambda t: (order.get(t[0], len(order)), t[0]))
    return CostConfig(params, tuple(out))


def _apply_overrides(free: set[int], soft: dict[int, float], ov: Any, params: CostParams, where: str):
    """Apply one [overrides.<name>] table (docs/costmaps.md, "Overrides"): each listed class moves to
    obstacle / free / soft(rho); ``inflate`` = {class = radius px at reference_width} adds a clearance."""
    if not isinstance(ov, Mapping):
        raise CostConfigError(f"{where}: expected a table with obstacle / free / soft / inflate / why")
    _check_keys(ov, {"obstacle", "free", "soft", "inflate", "why"}, where)
    free, soft = set(free), dict(soft)
    seen: set[int] = set()

    def once(cid: int, key: str) -> int:
        if cid in seen:
            raise CostConfigError(f"{where}.{key}: class {CLASS_NAMES[cid]!r} is overridden twice")
        seen.add(cid)
        return cid

    for key in ("obstacle", "free"):
        lst = ov.get(key, [])
        if not isinstance(lst, (list, tuple)):
            raise CostConfigError(f"{where}.{key}: expected a list of class names")
        for c in lst:
            cid = once(_class_id(c, f"{where}.{key}"), key)
            free.discard(cid)
            soft.pop(cid, None)
            if key == "free":
                free.add(cid)
    soft_t = ov.get("soft", {})
    if not isinstance(soft_t, Mapping):
        raise CostConfigError(f"{where}.soft: expected a table {{class name = rho}}")
    for c, rho in soft_t.items():
        cid = once(_class_id(c, f"{where}.soft"), "soft")
        r = _float(rho, f"{where}.soft.{c!r}")
        if not (0 < r and r + params.lambda_ext < params.c_obs):
            raise CostConfigError(f"{where}.soft.{c!r}: rho must satisfy 0 < rho and rho + lambda_ext < c_obs, got {r}")
        free.discard(cid)
        soft[cid] = r
    inf_t = ov.get("inflate", {})
    if not isinstance(inf_t, Mapping):
        raise CostConfigError(f"{where}.inflate: expected a table {{class name = radius in pixels at reference_width}}")
    inflate: dict[int, float] = {}
    for c, rad in inf_t.items():
        cid = _class_id(c, f"{where}.inflate")
        r = _float(rad, f"{where}.inflate.{c!r}")
        if r <= 0:
            raise CostConfigError(f"{where}.inflate.{c!r}: expected a radius > 0 pixels, got {r}")
        if cid in free or cid in soft:
            raise CostConfigError(f"{where}.inflate.{c!r}: only an obstacle class can be inflated (list it under obstacle)")
        inflate[cid] = r
    why = ov.get("why", "")
    if not isinstance(why, str):
        raise CostConfigError(f"{where}.why: expected a string (the paper's words behind the override)")
    return free, soft, inflate


def load_cost_config(path: str | Path | None = None) -> CostConfig:
    """Load a cost config TOML (default: the packaged ``data_pipeline/costs.toml``)."""
    path = DEFAULT_COSTS_TOML if path is None else Path(path)
    return _load_cached(str(path.resolve()), path.stat().st_mtime_ns)


@lru_cache(maxsize=8)
def _load_cached(path: str, _mtime: int) -> CostConfig:
    with open(path, "rb") as f:
        raw = tomllib.load(f)
    return parse_cost_config(raw, source=path)


# ----------------------------------------------------------------------------------------------------
# Derivation of the defaults from NaviTrace's table (docs/costmaps.md)


def read_navitrace_penalties(tsv: str | Path | None = None) -> dict[str, dict[str, int]]:
    """{ctjax embodiment name: {class name: penalty}} from NaviTrace's per-embodiment penalty TSV."""
    tsv = NAVITRACE_TSV if tsv is None else Path(tsv)
    with open(tsv, newline="") as f:
        rows = list(csv.DictReader(f, delimiter="\t"))
    out: dict[str, dict[str, int]] = {e: {} for e in EMBODIMENTS}
    for row in rows:
        cid, name = int(row["id"]), row["category"]
        if CLASS_NAMES[cid] != name:
            raise ValueError(f"{tsv}: id {cid} is {name!r} there but {CLASS_NAMES[cid]!r} in the Vistas labels")
        for e, nt in zip(EMBODIMENTS, NAVITRACE_NAMES):
            out[e][name] = int(row[nt])
    return out


def derive_cost_config(
    tsv: str | Path | None = None,
    *,
    obstacle_min_penalty: int = 600,
    rho_per_penalty: float = 0.001,
    params: CostParams = CostParams(),
) -> dict[str, Any]:
    """The documented rule: penalty 0 -> S_free; 0 < penalty < obstacle_min_penalty -> S_soft with
    rho = rho_per_penalty * penalty; penalty >= obstacle_min_penalty -> obstacle. Returns a TOML-shaped dict."""
    pen = read_navitrace_penalties(tsv)
    embs: dict[str, Any] = {}
    for e in EMBODIMENTS:
        free = [c for c in CLASS_NAMES if pen[e][c] == 0]
        soft = {c: round(rho_per_penalty * pen[e][c], 6) for c in CLASS_NAMES if 0 < pen[e][c] < obstacle_min_penalty}
        embs[e] = {"free": free, "soft": soft}
    return {
        "params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(params).items()},
        "derivation": {
            "source": "navitrace_category_penalty.tsv",
            "obstacle_min_penalty": obstacle_min_penalty,
            "rho_per_penalty": rho_per_penalty,
        },
        "embodiments": embs,
    }


def dump_cost_toml(d: Mapping[str, Any], header: str = "") -> str:
    """Write the TOML-shaped dict of ``derive_cost_config`` (the small subset of TOML it needs)."""

    def val(v: Any) -> str:
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    lines = [f"# {h}" if h else "#" for h in header.splitlines()] if header else []
    for sect in ("params", "derivation"):
        lines += ["", f"[{sect}]"] + [f"{k} = {val(v)}" for k, v in d[sect].items()]
    for e, tbl in d["embodiments"].items():
        lines += ["", f"[embodiments.{e}]", "free = ["]
        lines += [f"  {val(c)}," for c in tbl["free"]]
        lines += ["]", f"[embodiments.{e}.soft]"]
        lines += [f"{val(c)} = {val(r)}" for c, r in tbl["soft"].items()]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------------
# Cost maps


def class_tables(embodiment: int | str, config: CostConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-class lookup tables: base cost C_base f32[65] (eq. 8) and traversable bool[65] (eq. 9)."""
    config = load_cost_config() if config is None else config
    c_obs = config.params.c_obs
    if isinstance(embodiment, str) and embodiment.strip().lower() == AGNOSTIC:
        # hard obstacles: obstacle for every configured embodiment
        trav = np.zeros(NUM_CLASSES, bool)
        for _, k in config.embodiments:
            trav[list(k.free | set(k.rho))] = True
        base = np.where(trav, 0.0, c_obs).astype(np.float32)
        return base, trav
    name = EMBODIMENTS[embodiment_id(embodiment)]
    k = config.get(name)
    base = np.full(NUM_CLASSES, c_obs, np.float32)
    trav = np.zeros(NUM_CLASSES, bool)
    base[list(k.free)] = 0.0
    trav[list(k.free)] = True
    for cid, rho in k.soft:
        base[cid] = rho
        trav[cid] = True
    return base, trav


def _check_seg(seg: Any) -> np.ndarray:
    seg = np.asarray(seg)
    if seg.ndim != 2 or seg.shape[0] < 1 or seg.shape[1] < 1:
        raise ValueError(f"seg: expected a 2-D label image [H, W], got shape {seg.shape}")
    if not np.issubdtype(seg.dtype, np.integer):
        raise TypeError(f"seg: expected integer Mapillary Vistas ids, got dtype {seg.dtype}")
    lo, hi = int(seg.min()), int(seg.max())
    if lo < 0 or hi >= NUM_CLASSES:
        raise ValueError(f"seg: ids must be in 0..{NUM_CLASSES - 1}, got range [{lo}, {hi}]")
    return seg


def distance_to(mask_to: np.ndarray) -> np.ndarray:
    """Euclidean distance from every pixel centre to the nearest pixel centre where ``mask_to`` is True
    (0 on those pixels, +inf everywhere if ``mask_to`` is empty). Exact (cv2 DIST_MASK_PRECISE)."""
    if not mask_to.any():
        return np.full(mask_to.shape, np.inf, np.float32)
    src = np.where(mask_to, 0, 1).astype(np.uint8)  # cv2 measures distance to the nearest zero pixel
    return cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float32)


def cost_map(seg_HxW: Any, embodiment: int | str, config: CostConfig | None = None) -> np.ndarray:
    """C_e (eqs. 8-12, then clipped) for one segmentation; ``embodiment`` by name, id or "agnostic"."""
    seg = _check_seg(seg_HxW)
    config = load_cost_config() if config is None else config
    p = config.params
    base_lut, trav_lut = class_tables(embodiment, config)
    base = base_lut[seg]
    trav = trav_lut[seg]
    scale = seg.shape[1] / p.reference_width if p.reference_width else 1.0
    d_max, d_int = p.d_max * scale, p.d_int * scale
    if not (isinstance(embodiment, str) and embodiment.strip().lower() == AGNOSTIC):
        k = config.get(EMBODIMENTS[embodiment_id(embodiment)])
        for cid, rad in k.inflate:  # clearance from a class: pixels within rad of it become obstacle
            m = seg == cid
            if m.any():
                near = distance_to(m) <= rad * scale
                trav = trav & ~near
                base = np.where(near, p.c_obs, base)
    d_free = distance_to(~trav)  # for p in T_e: distance to the nearest pixel outside T_e
    d_obs = distance_to(trav)  # for p not in T_e: distance to the nearest pixel in T_e
    p_ext = p.lambda_ext * np.maximum(0.0, 1.0 - d_free / d_max)  # eq. 10
    p_int = p.c_obs + p.beta * np.minimum(1.0, d_obs / d_int)  # eq. 11
    c = np.where(trav, base + p_ext, p_int)  # eq. 12
    return np.clip(c, p.clip[0], p.clip[1]).astype(np.float32)


def cost_maps(
    seg_HxW: Any, embodiments: tuple[int | str, ...] = EMBODIMENTS, config: CostConfig | None = None
) -> np.ndarray:
    """Stacked C_e for several embodiments: float32 [E, H, W]."""
    return np.stack([cost_map(seg_HxW, e, config) for e in embodiments])
