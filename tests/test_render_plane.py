"""A raised, tilted ground plane on both geometry paths (MJX kinematics and pure JAX), against an
analytic ray-plane intersection in float64 and against MuJoCo's own ray caster (issue 17: the MJX path
used to reset the plane to the template's pose, z = 0 and level, without a word)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from data_pipeline import render as RD
from data_pipeline import layouts_v1 as LY1
from data_pipeline import scenes as S

CFG = S.SceneConfig()
RES = 32
TILT = math.radians(-12.0)  # about the axis K: the plane falls away ahead and to one side
K = np.array([1.0, 0.4, 0.0]) / math.hypot(1.0, 0.4)
P0 = np.array([0.3, 2.0, 0.45])  # a point of the plane, 0.45 m above the template's z = 0


def _scene():
    sc = LY1.sample_scene(3, 0, CFG, layout="park")
    sc.geom_visible[1:] = False  # the plane alone: every hit is the plane
    sc.geom_pos[0] = P0
    sc.geom_quat[0] = (math.cos(TILT / 2), *(math.sin(TILT / 2) * K))
    sc.cam_height, sc.cam_pitch = 1.6, 0.3
    return sc


def _oracle(sc, res):
    """Per pixel, in float64: hit mask, ray parameter t, z-depth, ray directions and camera origin."""
    T = S.camera_pose(sc.cam_height, sc.cam_pitch).astype(np.float64)
    f = 0.5 * res / math.tan(0.5 * sc.cam_fovy)
    uv = (np.arange(res) + 0.5 - res / 2) / f
    u, v = np.meshgrid(uv, uv)
    d_cam = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    dirs = d_cam @ T[:3, :3].T
    o = T[:3, 3]
    # plane normal R e_z by Rodrigues' formula (K is orthogonal to e_z): cos e_z + sin K x e_z
    n = np.array([math.sin(TILT) * K[1], -math.sin(TILT) * K[0], math.cos(TILT)])
    nd = dirs @ n
    t = (n @ (P0 - o)) / np.where(nd == 0, 1e-300, nd)
    hit = (nd < 0) & (t > 0)  # MuJoCo planes are one-sided: hit from the side the normal points to
    assert n @ (o - P0) > 0, "test setup: the camera must be above the plane"
    z_level = -o[2] / dirs[:, 2] * d_cam[:, 2]  # z-depth the template's level plane z = 0 would give
    return hit, np.where(hit, t, 0.0), np.where(hit, t * d_cam[:, 2], 0.0), dirs, o, nd, z_level


def _ground_label(sc, x, y):
    Tg = sc.ground.shape[0]
    j = np.clip(np.floor((x - sc.ground_origin[0]) / sc.ground_cell), 0, Tg - 1).astype(int)
    i = np.clip(np.floor((y - sc.ground_origin[1]) / sc.ground_cell), 0, Tg - 1).astype(int)
    return sc.ground[i, j]


# (chunk sizes as in test_render.py, so a joint run compiles each render function once)
@pytest.mark.parametrize("use_mjx,impl,chunk", [(True, "scan", 4), (False, "dense", 4), (True, "cull", 8)])
def test_raised_tilted_plane_matches_ray_plane_intersection(use_mjx, impl, chunk):
    sc = _scene()
    hit, t, z, dirs, o, nd, z_level = _oracle(sc, RES)
    out = RD.render(S.stack([sc]), RES, CFG, chunk=chunk, use_mjx=use_mjx, hit_impl=impl)
    depth, seg, inst = out["depth"][0].ravel(), out["seg"][0].ravel(), out["instance"][0].ravel()
    # the template's level plane would be hit at the centre too, but at a clearly different depth
    centre = (RES // 2) * RES + RES // 2
    assert hit[centre] and abs(z_level[centre] - z[centre]) > 0.5, "test setup: raise/tilt must show"
    # The hit mask differs only for rays within float32 rounding of grazing the plane.
    graze = np.abs(nd) < 1e-4
    assert hit.sum() > 0.3 * RES * RES and (~hit).sum() > 0.1 * RES * RES  # both ground and sky in view
    np.testing.assert_array_equal((depth > 0)[~graze], hit[~graze])
    # z-depth: t = n.(p0 - o) / n.d in float32 has a relative error of a few ulp times the
    # conditioning 1 / |n.d| of the division's inputs (the ray direction is itself rounded to float32);
    # 1e-5 relative covers |n.d| >= 0.05, i.e. every hit closer than ~25 m here.
    well = hit & (np.abs(nd) >= 0.05)
    assert well.sum() > 0.25 * RES * RES
    np.testing.assert_allclose(depth[well], z[well], rtol=1e-5)
    # labels: ground class of the hit point's world (x, y) on the ground grid, sky where missed
    x = o + t[:, None] * dirs
    lab = _ground_label(sc, x[:, 0], x[:, 1])
    # a hit point within float32 rounding of a grid-cell edge may fall in the neighbouring cell
    cell = sc.ground_cell
    edge = np.minimum(np.abs(np.remainder(x[:, 0] - sc.ground_origin[0] + cell / 2, cell) - cell / 2),
                      np.abs(np.remainder(x[:, 1] - sc.ground_origin[1] + cell / 2, cell) - cell / 2))
    sure = well & (edge > 1e-4 * (1 + np.linalg.norm(x, axis=1)))
    np.testing.assert_array_equal(seg[sure], lab[sure])
    np.testing.assert_array_equal(seg[~hit & ~graze], S.SKY)
    assert np.all(inst == 0)


def test_scene_xml_places_the_plane_where_the_scene_says():
    """MuJoCo's mj_multiRay on `scene_xml` (the oracle MJCF) sees the same raised, tilted plane."""
    sc = _scene()
    hit, t, _, dirs, o, nd, _ = _oracle(sc, RES)
    m = mujoco.MjModel.from_xml_string(S.scene_xml(sc, CFG))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    n = RES * RES
    gid = np.zeros(n, np.int32)
    dist = np.zeros(n)
    mujoco.mj_multiRay(m, d, o, dirs.ravel(), None, 1, -1, gid, dist, None, n, 1e9)
    well = hit & (np.abs(nd) >= 0.05)
    assert well.sum() > 0.25 * n
    np.testing.assert_array_equal(gid[well], 0)
    # the scene stores its pose in float32 (relative rounding 6e-8), which the division by |n.d| >= 0.05
    # amplifies up to 20x: 1e-6 relative
    np.testing.assert_allclose(dist[well], t[well], rtol=1e-6)
