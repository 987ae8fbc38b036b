"""Pure-JAX analytic ray caster for the procedural scenes (plane, box, sphere, capsule, cylinder).

Two passes per image: a nearest-hit pass that intersects every pixel's ray with every geom slot of its
type (vectorised over pixels x slots, one run per primitive type since slot types are static), and a
shading pass for the winning geom only (normal, Lambertian light, per-class procedural texture, fog,
sky gradient). Outputs per pixel: RGB uint8, z-depth in metres (0 where the ray hits nothing), a
Mapillary Vistas label id (the ground plane looks its class up in the scene's ground grid) and an
instance id (0 for ground and sky).

Geometry comes from MuJoCo: the scene template (`scenes.template_xml`) is put on the device with
`mjx.put_model`, per-scene `geom_pos` / `geom_quat` are swapped into the model under `vmap`, and
`mjx.kinematics` yields `geom_xpos` / `geom_xmat`. Batches are vmapped over scenes in chunks with
`lax.map`, which bounds memory to chunk x pixels x slots.

Camera: OpenCV pinhole of `scenes.intrinsics` with `cam_T_world` (camera -> world). Pixel (r, c) is
sampled at its centre (c + 0.5, r + 0.5).
"""

from __future__ import annotations

import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ctjax import console
from data_pipeline import scenes as S

with console.quiet_optional_backends():  # mjx prints "Failed to import warp" (an optional backend we never use)
    from mujoco import mjx

_BIG = 1e30


# --------------------------------------------------------------------------------------------------
# Geometry: MJX kinematics (or the same formula in JAX, `use_mjx=False`)
# --------------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=8)
def _mjx_template(cfg: S.SceneConfig):
    m = mujoco.MjModel.from_xml_string(S.template_xml(cfg))
    mx = mjx.put_model(m)
    dx = mjx.make_data(mx)
    return mx, dx


def geometry_mjx(cfg: S.SceneConfig, geom_pos, geom_quat):
    """World pose of every slot of one scene from `mjx.kinematics`: (xpos f32[G,3], xmat f32[G,3,3]).

    Every slot's pose is the scene's, the ground plane's (slot 0, in the world body) included: a raised
    or tilted plane is rendered as given, as on the pure-JAX path. The template model is built and put
    on the device outside any trace (call once eagerly first, as `render_batch_fn` does).
    """
    mx, dx = _mjx_template(cfg)
    m = mx.replace(geom_pos=jnp.asarray(geom_pos, mx.geom_pos.dtype), geom_quat=jnp.asarray(geom_quat, mx.geom_quat.dtype))
    d = mjx.kinematics(m, dx)
    return d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3)


def quat_to_mat(q):
    """Rotation matrices [...,3,3] of unit quaternions [...,4] (w, x, y, z), MuJoCo's convention."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def geometry_jax(cfg: S.SceneConfig, geom_pos, geom_quat):
    """Same as `geometry_mjx` without MuJoCo (all slots are static, so xpos = pos, xmat = R(quat))."""
    del cfg
    return geom_pos, quat_to_mat(geom_quat)


# --------------------------------------------------------------------------------------------------
# Ray-primitive intersections in the geom's local frame. o: [G,3] local origins, d: [P,G,3] local unit
# directions, s: [G,3] sizes. Return t [P,G] (inf where missed). Conventions follow MuJoCo's mj_ray.
# --------------------------------------------------------------------------------------------------
def _safe(x):
    return jnp.where(jnp.abs(x) < 1e-12, jnp.where(x < 0, -1e-12, 1e-12), x)


def _hit_plane(o, d, s):
    del s
    t = -o[..., 2] / _safe(d[..., 2])
    return jnp.where((d[..., 2] < -1e-12) & (t >= 0), t, jnp.inf)


def _hit_sphere(o, d, s):
    b = jnp.sum(o * d, -1)
    c = jnp.sum(o * o, -1) - s[..., 0] ** 2
    disc = b * b - c
    t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    return jnp.where((disc >= 0) & (t >= 0), t, jnp.inf)


def _hit_box(o, d, s):
    inv = 1.0 / _safe(d)
    t1 = (-s - o) * inv
    t2 = (s - o) * inv
    tn = jnp.max(jnp.minimum(t1, t2), -1)
    tf = jnp.min(jnp.maximum(t1, t2), -1)
    return jnp.where((tn <= tf) & (tn >= 0), tn, jnp.inf)


def _side(o, d, r, h):
    """Infinite-cylinder side hit restricted to |z| <= h (shared by cylinder and capsule)."""
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - r * r
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.maximum(a, 1e-12)
    z = o[..., 2] + t * d[..., 2]
    return jnp.where((disc >= 0) & (a > 1e-12) & (t >= 0) & (jnp.abs(z) <= h), t, jnp.inf)


def _hit_cylinder(o, d, s):
    r, h = s[..., 0], s[..., 1]
    t = _side(o, d, r, h)
    for sgn in (1.0, -1.0):
        tc = (sgn * h - o[..., 2]) / _safe(d[..., 2])
        x = o[..., 0] + tc * d[..., 0]
        y = o[..., 1] + tc * d[..., 1]
        t = jnp.minimum(t, jnp.where((tc >= 0) & (x * x + y * y <= r * r), tc, jnp.inf))
    return t


def _hit_capsule(o, d, s):
    r, h = s[..., 0], s[..., 1]
    t = _side(o, d, r, h)
    for sgn in (1.0, -1.0):
        oc = o - jnp.stack([jnp.zeros_like(h), jnp.zeros_like(h), sgn * h], -1)
        t = jnp.minimum(t, _hit_sphere(oc, d, s))
    return t


_HIT = {S.PLANE: _hit_plane, S.SPHERE: _hit_sphere, S.BOX: _hit_box, S.CYLINDER: _hit_cylinder,
        S.CAPSULE: _hit_capsule}


def _to_local(dirs, R):
    """Rows of `dirs` [N,3] in a geom frame (R^T d), written as fusible multiply-adds, not a matmul."""
    return dirs[:, 0:1] * R[0][None] + dirs[:, 1:2] * R[1][None] + dirs[:, 2:3] * R[2][None]


def _runs(types: tuple[int, ...]) -> list[tuple[int, int, int]]:
    """Contiguous runs (type, start, stop) of equal slot types."""
    out, start = [], 0
    for i in range(1, len(types) + 1):
        if i == len(types) or types[i] != types[start]:
            out.append((types[start], start, i))
            start = i
    return out


def nearest_hit_dense(types, xpos, xmat, size, visible, origin, dirs, cam=None):
    """Nearest-hit pass, dense form: per run of equal slot types all [P, g] ray-slot distances at once,
    reduced to the run's (min, argmin) over its slots, then the runs combined in slot order.

    Returns (t f32[P], gid i32[P]) for rays origin + t * dirs[P,3] (unit); missed rays get t = inf and
    gid 0; invisible slots never hit; ties go to the lower slot, as in `scan`. Each run's distances are
    produced and reduced in one place (no batched matmul in between), so an accelerator compiler can
    fuse them into the reduction instead of writing P x G distances to memory (not yet measured on a
    GPU).
    """
    P = dirs.shape[0]
    tb = jnp.full((P,), jnp.inf, dirs.dtype)
    gb = jnp.zeros((P,), jnp.int32)
    for t, a, b in _runs(tuple(types)):
        R = xmat[a:b]  # [g,3,3] local -> world
        o = jnp.einsum("gji,gj->gi", R, origin[None] - xpos[a:b])  # R^T (o - p)
        # R^T d as multiply-adds (an einsum would become a batched matmul that no fusion crosses)
        d = (dirs[:, None, 0:1] * R[None, :, 0] + dirs[:, None, 1:2] * R[None, :, 1]
             + dirs[:, None, 2:3] * R[None, :, 2])
        t_pg = jnp.where(visible[None, a:b], _HIT[t](o, d, size[a:b]), jnp.inf)
        tr, gr = jnp.min(t_pg, axis=1), jnp.argmin(t_pg, axis=1).astype(jnp.int32) + a
        better = tr < tb
        tb, gb = jnp.where(better, tr, tb), jnp.where(better, gr, gb)
    return tb, gb


def nearest_hit_scan(types, xpos, xmat, size, visible, origin, dirs, cam=None):
    """Nearest-hit pass, streaming form: `lax.scan` over the slots of each type run with a running
    (t, gid) minimum per pixel. Same result as `nearest_hit_dense` (ties go to the lower slot), memory
    O(P) per scene.
    """
    P = dirs.shape[0]
    carry = (jnp.full((P,), jnp.inf, dirs.dtype), jnp.zeros((P,), jnp.int32))
    for t, a, b in _runs(tuple(types)):
        hit = _HIT[t]

        def step(c, g, hit=hit):
            tb, gb = c
            R, p, s, vis, gi = g
            o = R.T @ (origin - p)
            d = _to_local(dirs, R)
            tt = jnp.where(vis, hit(o[None], d, s[None]), jnp.inf)
            better = tt < tb
            return (jnp.where(better, tt, tb), jnp.where(better, gi, gb)), None

        carry, _ = jax.lax.scan(step, carry, (xmat[a:b], xpos[a:b], size[a:b], visible[a:b],
                                              jnp.arange(a, b, dtype=jnp.int32)))
    return carry


def nearest_hit_fused(types, xpos, xmat, size, visible, origin, dirs, cam=None):
    """Nearest-hit pass, unrolled form: a Python loop over the (static) slots with a running (t, gid)
    minimum per pixel, so the whole pass is one chain of elementwise operations that an accelerator
    compiler can fuse into one kernel under vmap (ray directions read once; no pixels x slots buffer and
    no per-slot loop carry through memory, as in `scan`). Same per-pixel arithmetic, distances and ties
    as `scan` (strict `<`: ties go to the lower slot). The program grows with the slot count (32 by
    default): XLA:CPU compiles it in ~40-60 s into ~230 fusions and runs it slower than `scan`; whether
    XLA:GPU fuses it as intended has not been measured yet (docs/benchmarks_render.md).
    """
    P = dirs.shape[0]
    tb = jnp.full((P,), jnp.inf, dirs.dtype)
    gb = jnp.zeros((P,), jnp.int32)
    for t, a, b in _runs(tuple(types)):
        hit = _HIT[t]
        for g in range(a, b):
            R = xmat[g]
            o = R.T @ (origin - xpos[g])
            d = _to_local(dirs, R)
            tt = jnp.where(visible[g], hit(o[None], d, size[g][None]), jnp.inf)
            better = tt < tb
            tb, gb = jnp.where(better, tt, tb), jnp.where(better, jnp.int32(g), gb)
    return tb, gb


def _bound_radius(t, s):
    """Bounding-sphere radius of slots of type t with sizes s [g,3]."""
    if t == S.BOX:
        return jnp.linalg.norm(s, axis=-1)
    if t == S.SPHERE:
        return s[..., 0]
    if t == S.CAPSULE:
        return s[..., 0] + s[..., 1]
    return jnp.sqrt(s[..., 0] ** 2 + s[..., 1] ** 2)  # cylinder


def _screen_interval(ca, cz, rb, f, R):
    """Pixel index interval [lo, hi] covering a sphere's projection along one image axis (tangent lines)."""
    dd = jnp.maximum(cz * cz - rb * rb, 1e-9)
    ext = rb * jnp.sqrt(jnp.maximum(ca * ca + cz * cz - rb * rb, 0.0))
    lo = f * (ca * cz - ext) / dd + R / 2 - 0.5
    hi = f * (ca * cz + ext) / dd + R / 2 - 0.5
    return jnp.floor(lo).astype(jnp.int32) - 1, jnp.ceil(hi).astype(jnp.int32) + 1


def nearest_hit_cull(types, xpos, xmat, size, visible, origin, dirs, cam):
    """Nearest-hit pass with screen-space culling, for one scene at a time (no vmap over scenes).

    Each slot's bounding sphere is projected to a pixel rectangle; only a square window of bucketed
    size (R/8 .. R, the smallest that covers the rectangle) is intersected, chosen by `lax.switch`,
    and slots that are invisible or off screen are skipped. Same distances and ties as `scan` (the
    per-pixel arithmetic is identical); several times fewer ray-slot tests on CPU. Under vmap the
    switch would evaluate every branch, so batched accelerator runs use `scan` or `dense`.
    """
    Rcw, f = cam
    P = dirs.shape[0]
    R = int(round(math.sqrt(P)))
    dirs_img = dirs.reshape(R, R, 3)
    sizes = sorted({max(1, R >> k) for k in range(4)})
    tb = jnp.full((R, R), jnp.inf, dirs.dtype)
    gb = jnp.zeros((R, R), jnp.int32)
    for t, a, b in _runs(tuple(types)):
        hit = _HIT[t]
        if t == S.PLANE:  # unbounded: whole image
            tp, gp = nearest_hit_scan(types[a:b], xpos[a:b], xmat[a:b], size[a:b], visible[a:b], origin, dirs)
            better = tp.reshape(R, R) < tb
            tb = jnp.where(better, tp.reshape(R, R), tb)
            gb = jnp.where(better, gp.reshape(R, R) + a, gb)
            continue

        def branch(Sz, c, g, hit=hit):
            tb, gb = c
            Rg, p, s, gi, r0, c0 = g
            o = Rg.T @ (origin - p)
            d = _to_local(jax.lax.dynamic_slice(dirs_img, (r0, c0, 0), (Sz, Sz, 3)).reshape(Sz * Sz, 3), Rg)
            tt = hit(o[None], d, s[None]).reshape(Sz, Sz)
            tw = jax.lax.dynamic_slice(tb, (r0, c0), (Sz, Sz))
            gw = jax.lax.dynamic_slice(gb, (r0, c0), (Sz, Sz))
            better = tt < tw
            tb = jax.lax.dynamic_update_slice(tb, jnp.where(better, tt, tw), (r0, c0))
            gb = jax.lax.dynamic_update_slice(gb, jnp.where(better, gi, gw), (r0, c0))
            return tb, gb

        def step(c, g, a=a, t=t):
            Rg, p, s, vis, gi = g
            cc = Rcw.T @ (p - origin)  # bounding-sphere centre in the (OpenCV) camera frame
            rb = _bound_radius(t, s) * 1.001 + 1e-4
            near = cc[2] <= rb + 1e-3
            u0, u1 = _screen_interval(cc[0], cc[2], rb, f, R)
            v0, v1 = _screen_interval(cc[1], cc[2], rb, f, R)
            u0, v0 = jnp.where(near, 0, u0), jnp.where(near, 0, v0)
            u1, v1 = jnp.where(near, R - 1, u1), jnp.where(near, R - 1, v1)
            off = (~vis) | (cc[2] < -rb) | (u1 < 0) | (v1 < 0) | (u0 > R - 1) | (v0 > R - 1)
            u0, v0 = jnp.clip(u0, 0, R - 1), jnp.clip(v0, 0, R - 1)
            u1, v1 = jnp.clip(u1, 0, R - 1), jnp.clip(v1, 0, R - 1)
            ext = jnp.maximum(u1 - u0, v1 - v0) + 1
            k = jnp.sum(jnp.asarray(sizes) < ext)  # smallest bucket that covers
            k = jnp.minimum(k, len(sizes) - 1)
            fns = [lambda c, g, Sz=Sz: branch(Sz, c, g) for Sz in sizes]
            # window origin: keep the window inside the image
            sz_k = jnp.asarray(sizes)[k]
            r0 = jnp.clip(v0, 0, R - sz_k)
            c0 = jnp.clip(u0, 0, R - sz_k)
            idx = jnp.where(off, 0, k + 1)
            out = jax.lax.switch(idx, [lambda c, g: c] + fns, c, (Rg, p, s, gi, r0, c0))
            return out, None

        (tb, gb), _ = jax.lax.scan(step, (tb, gb), (xmat[a:b], xpos[a:b], size[a:b], visible[a:b],
                                                    jnp.arange(a, b, dtype=jnp.int32)))
    return tb.reshape(P), gb.reshape(P)


HIT_IMPLS = {"scan": nearest_hit_scan, "dense": nearest_hit_dense, "cull": nearest_hit_cull,
             "fused": nearest_hit_fused}
nearest_hit = nearest_hit_scan


# --------------------------------------------------------------------------------------------------
# Shading pass
# --------------------------------------------------------------------------------------------------
def _hash2(i, j, seed):
    """Deterministic pseudo-random value in [0,1) per integer lattice point (integer hash, no trig)."""
    h = (i.astype(jnp.uint32) * jnp.uint32(73856093)) ^ (j.astype(jnp.uint32) * jnp.uint32(19349663)) ^ seed.astype(jnp.uint32)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(1274126177)
    h = h ^ (h >> 16)
    return (h & jnp.uint32(0xFFFFFF)).astype(jnp.float32) / float(0x1000000)


def _value_noise(a, b, scale, seed):
    x, y = a / scale, b / scale
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    i, j = x0.astype(jnp.int32), y0.astype(jnp.int32)
    v00, v10 = _hash2(i, j, seed), _hash2(i + 1, j, seed)
    v01, v11 = _hash2(i, j + 1, seed), _hash2(i + 1, j + 1, seed)
    return (v00 * (1 - fx) + v10 * fx) * (1 - fy) + (v01 * (1 - fx) + v11 * fx) * fy


def _local_normal(types_arr, gid, xl, size):
    """Outward normal in the winning geom's local frame, per pixel, by a select over primitive types."""
    tp = types_arr[gid]
    r, h = size[:, 0], size[:, 1]
    ez = jnp.zeros_like(xl).at[:, 2].set(1.0)
    n_sph = xl
    q = jnp.abs(xl) / jnp.maximum(size, 1e-9)
    k = jnp.argmax(q, axis=1)
    n_box = jax.nn.one_hot(k, 3, dtype=xl.dtype) * jnp.sign(jnp.take_along_axis(xl, k[:, None], 1))
    rho = jnp.sqrt(xl[:, 0] ** 2 + xl[:, 1] ** 2)
    cap = (h - jnp.abs(xl[:, 2])) < (r - rho)
    n_cyl = jnp.where(cap[:, None], ez * jnp.sign(xl[:, 2:3]), xl * jnp.array([1.0, 1.0, 0.0]))
    n_cap = xl - jnp.stack([jnp.zeros_like(h), jnp.zeros_like(h), jnp.clip(xl[:, 2], -h, h)], 1)
    n = jnp.where((tp == S.PLANE)[:, None], ez,
        jnp.where((tp == S.SPHERE)[:, None], n_sph,
        jnp.where((tp == S.BOX)[:, None], n_box,
        jnp.where((tp == S.CYLINDER)[:, None], n_cyl, n_cap))))
    return n / jnp.maximum(jnp.linalg.norm(n, axis=1, keepdims=True), 1e-9)


def render_one(types: tuple[int, ...], resolution: int, scene: S.SceneBatch, xpos, xmat, hit_impl: str = "scan"):
    """Render one scene (unbatched SceneBatch fields) given slot world poses. Returns a dict of arrays."""
    R = resolution
    T = scene.cam_T_world
    f = 0.5 * R / jnp.tan(0.5 * scene.cam_fovy)
    uv = (jnp.arange(R, dtype=jnp.float32) + 0.5 - R / 2) / f
    u, v = jnp.meshgrid(uv, uv)  # u varies along columns, v along rows
    d_cam = jnp.stack([u.ravel(), v.ravel(), jnp.ones(R * R)], -1)
    norm = jnp.linalg.norm(d_cam, axis=1)
    d_cam = d_cam / norm[:, None]
    dirs = d_cam @ T[:3, :3].T
    origin = T[:3, 3]
    size = scene.geom_size
    t, gid = HIT_IMPLS[hit_impl](types, xpos, xmat, size, scene.geom_visible, origin, dirs, (T[:3, :3], f))
    hit = jnp.isfinite(t)
    t = jnp.where(hit, t, 0.0)
    types_arr = jnp.asarray(types, jnp.int32)

    # shading pass for the winner only
    x = origin[None] + t[:, None] * dirs
    p_w, m_w, s_w = xpos[gid], xmat[gid], size[gid]
    xl = jnp.einsum("pji,pj->pi", m_w, x - p_w)
    nl = _local_normal(types_arr, gid, xl, s_w)
    n = jnp.einsum("pij,pj->pi", m_w, nl)
    n = jnp.where(jnp.sum(n * dirs, 1, keepdims=True) > 0, -n, n)
    is_plane = types_arr[gid] == S.PLANE
    Tg = scene.ground.shape[0]
    cj = jnp.clip(jnp.floor((x[:, 0] - scene.ground_origin[0]) / scene.ground_cell), 0, Tg - 1).astype(jnp.int32)
    ci = jnp.clip(jnp.floor((x[:, 1] - scene.ground_origin[1]) / scene.ground_cell), 0, Tg - 1).astype(jnp.int32)
    g_label = scene.ground[ci, cj]
    label = jnp.where(hit, jnp.where(is_plane, g_label, scene.geom_label[gid]), S.SKY).astype(jnp.int32)
    inst = jnp.where(hit, scene.geom_inst[gid], 0).astype(jnp.int32)
    albedo = jnp.where(is_plane[:, None], scene.class_rgb[label], scene.geom_rgb[gid])

    # procedural texture: ground in world xy; objects in the local face coordinates
    an = jnp.abs(nl)
    ta = jnp.where(is_plane, x[:, 0], jnp.where(an[:, 2] > 0.5, xl[:, 0], jnp.where(an[:, 0] > an[:, 1], xl[:, 1], xl[:, 0])))
    tb = jnp.where(is_plane, x[:, 1], jnp.where(an[:, 2] > 0.5, xl[:, 1], xl[:, 2]))
    tex = jnp.asarray(S.TEXTURE)[label]
    seed = scene.noise_seed + label * 7919
    grain = _hash2(jnp.floor(ta / 0.04).astype(jnp.int32), jnp.floor(tb / 0.04).astype(jnp.int32), seed)
    patch = _value_noise(ta, tb, 0.6, seed + 1)
    fac = 1.0 + tex[:, 0] * (0.6 * (grain - 0.5) + 0.9 * (patch - 0.5))
    tile = jnp.maximum(tex[:, 1], 1e-3)
    lw = 0.03
    on_line = ((jnp.mod(ta, tile) < lw) | (jnp.mod(tb, tile) < lw)) & (tex[:, 1] > 0)
    fac = fac * (1.0 - tex[:, 2] * on_line)
    period = jnp.maximum(tex[:, 3], 1e-3)
    stripe = (jnp.mod(ta, period) < 0.5 * period) & (tex[:, 3] > 0)
    fac = fac * (1.0 + tex[:, 4] * stripe)
    lam = scene.ambient + scene.light * jnp.maximum(0.0, n @ scene.light_dir)
    col = albedo * (fac * lam)[:, None]
    fogf = jnp.exp(-scene.fog * t)[:, None]
    horizon, zenith = scene.sky_rgb[0], scene.sky_rgb[1]
    col = col * fogf + horizon[None] * (1 - fogf)
    sky = horizon[None] + (zenith - horizon)[None] * jnp.clip(dirs[:, 2:3] * 2.5, 0.0, 1.0)
    col = jnp.where(hit[:, None], col, sky)
    pix = jnp.arange(R * R, dtype=jnp.int32)
    col = col + (_hash2(pix, pix * 3 + 1, scene.noise_seed)[:, None] - 0.5) * (4.0 / 255.0)
    rgb = jnp.clip(jnp.round(col * 255.0), 0, 255).astype(jnp.uint8)
    zdepth = jnp.where(hit, t * d_cam[:, 2], 0.0)
    return {"rgb": rgb.reshape(R, R, 3), "depth": zdepth.reshape(R, R).astype(jnp.float32),
            "seg": label.reshape(R, R).astype(jnp.uint8), "instance": inst.reshape(R, R)}


def render_batch_fn(cfg: S.SceneConfig, resolution: int, chunk: int, use_mjx: bool = True,
                    hit_impl: str = "scan") -> Callable:
    """A jitted `f(batch: SceneBatch) -> dict` for batches whose size is a multiple of `chunk`.

    Scenes are vmapped `chunk` at a time and the chunks run one after another under `lax.map`.
    """
    if not isinstance(resolution, int) or resolution < 2:
        raise ValueError(f"resolution: expected an int >= 2, got {resolution!r}")
    if not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk: expected an int >= 1, got {chunk!r}")
    if hit_impl not in HIT_IMPLS:
        raise ValueError(f"hit_impl: expected one of {sorted(HIT_IMPLS)}, got {hit_impl!r}")
    types = cfg.slot_types()
    if use_mjx:
        with jax.ensure_compile_time_eval():
            _mjx_template(cfg)  # put_model eagerly, never under a trace
    geom = functools.partial(geometry_mjx if use_mjx else geometry_jax, cfg)

    def one(sc: S.SceneBatch):
        xpos, xmat = geom(sc.geom_pos, sc.geom_quat)
        return render_one(types, resolution, sc, xpos, xmat, hit_impl)

    @jax.jit
    def f(batch: S.SceneBatch):
        b = batch.geom_pos.shape[0]
        chunks = jax.tree_util.tree_map(lambda a: a.reshape((b // chunk, chunk) + a.shape[1:]), batch)
        if hit_impl == "cull":  # one scene per step, no vmap, so lax.switch really skips work
            out = jax.lax.map(lambda c: jax.lax.map(one, c), chunks)
        else:
            out = jax.lax.map(jax.vmap(one), chunks)
        return jax.tree_util.tree_map(lambda a: a.reshape((b,) + a.shape[2:]), out)

    return f


@functools.lru_cache(maxsize=16)
def _cached_fn(cfg, resolution, chunk, use_mjx, hit_impl="scan"):
    return render_batch_fn(cfg, resolution, chunk, use_mjx, hit_impl)


def default_hit_impl() -> str:
    """`cull` on CPU (one scene at a time, culled windows), `scan` on accelerators (vmapped chunks)."""
    return "cull" if jax.default_backend() == "cpu" else "scan"


def default_chunk(resolution: int) -> int:
    """Scenes per vmapped chunk: chunk x pixels near 2^16 on CPU (cache-sized, fastest there) and 2^24
    on accelerators (enough parallel work per scan step)."""
    budget = 1 << 16 if jax.default_backend() == "cpu" else 1 << 24
    return max(1, budget // (resolution * resolution))


def render(batch: S.SceneBatch, resolution: int = 256, cfg: S.SceneConfig = S.SceneConfig(),
           chunk: int | None = None, use_mjx: bool | None = None, block: int | None = None,
           hit_impl: str | None = None) -> dict[str, np.ndarray]:
    """Render a SceneBatch to NumPy arrays: rgb u8[B,R,R,3], depth f32[B,R,R], seg u8[B,R,R], instance i32[B,R,R].

    Scenes go to the device in blocks of `block` scenes (default: one chunk), each rendered by one call
    of the jitted `render_batch_fn` (vmap over `chunk` scenes, `lax.map` over the chunks of a block);
    the last block is padded, so any batch size compiles exactly once per (config, resolution, chunk,
    block). Blocks are dispatched asynchronously and gathered at the end.
    """
    if batch.geom_pos.shape[1] != cfg.num_geoms:
        raise ValueError(f"render: batch has {batch.geom_pos.shape[1]} geom slots, cfg expects {cfg.num_geoms}")
    for name in ("geom_pos", "geom_quat", "geom_size", "geom_rgb", "cam_T_world", "cam_fovy", "light_dir"):
        a = np.asarray(getattr(batch, name))
        if not np.all(np.isfinite(a)):
            raise ValueError(f"render: SceneBatch.{name} contains NaN or inf (expected finite floats)")
    fovy = np.asarray(batch.cam_fovy)
    if np.any((fovy <= 0) | (fovy >= np.pi)):
        raise ValueError("render: SceneBatch.cam_fovy must be in (0, pi) radians")
    chunk = default_chunk(resolution) if chunk is None else int(chunk)
    block = chunk if block is None else int(block)
    if block < 1 or block % chunk:
        raise ValueError(f"render: block must be a positive multiple of chunk={chunk}, got {block}")
    use_mjx = True if use_mjx is None else use_mjx
    hit_impl = default_hit_impl() if hit_impl is None else hit_impl
    fn = _cached_fn(cfg, int(resolution), chunk, bool(use_mjx), hit_impl)
    b = batch.batch_size
    outs = []
    for lo in range(0, b, block):
        part = jax.tree_util.tree_map(lambda a: np.asarray(a)[lo:lo + block], batch)
        outs.append(fn(S.pad_batch(part, block)))
    res = {k: np.concatenate([np.asarray(o[k]) for o in outs])[:b] for k in outs[0]}
    return res
