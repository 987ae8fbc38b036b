"""Ray caster against MuJoCo's own C ray casting (mj_multiRay) and kinematics, on the CPU."""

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


def _scenes():
    return [LY1.sample_scene(7, i, CFG, layout=S.LAYOUTS[i % 4]) for i in range(8)]


@pytest.fixture(scope="module")
def rendered():
    sc = _scenes()
    return sc, RD.render(S.stack(sc), RES, CFG, chunk=8, hit_impl="cull")


def _ground_lookup(scene, x, y):
    T = scene.ground.shape[0]
    j = np.clip(np.floor((x - scene.ground_origin[0]) / scene.ground_cell), 0, T - 1).astype(int)
    i = np.clip(np.floor((y - scene.ground_origin[1]) / scene.ground_cell), 0, T - 1).astype(int)
    return scene.ground[i, j]


def _mujoco_oracle(scene, res):
    """Labels and z-depth per pixel from MuJoCo: its camera (`ego` of scene_xml) and mj_multiRay."""
    m = mujoco.MjModel.from_xml_string(S.scene_xml(scene, CFG))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cam = m.camera("ego").id
    pos, xmat = d.cam_xpos[cam].copy(), d.cam_xmat[cam].reshape(3, 3).copy()
    th = math.tan(math.radians(m.cam_fovy[cam]) / 2)
    c = (np.arange(res) + 0.5) / res * 2 - 1  # pixel centres in NDC
    xx, yy = np.meshgrid(c, -c)  # MuJoCo camera: x right, y up, looks along -z
    d_cam = np.stack([xx.ravel() * th, yy.ravel() * th, -np.ones(res * res)], 1)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    vec = d_cam @ xmat.T
    gid = np.zeros(res * res, np.int32)
    dist = np.zeros(res * res)
    mujoco.mj_multiRay(m, d, pos, vec.ravel(), None, 1, -1, gid, dist, None, res * res, 1e9)
    slot = np.array([int(m.geom(g).name[1:]) if g >= 0 else -1 for g in gid])
    hit = gid >= 0
    pts = pos + dist[:, None] * vec
    label = np.where(hit, np.where(slot == 0, _ground_lookup(scene, pts[:, 0], pts[:, 1]),
                                   scene.geom_label[np.maximum(slot, 0)]), S.SKY)
    zdepth = np.where(hit, dist * -d_cam[:, 2], 0.0)
    inst = np.where(hit, scene.geom_inst[np.maximum(slot, 0)], 0)
    return label.reshape(res, res), zdepth.reshape(res, res), inst.reshape(res, res)


def test_labels_and_depth_match_mujoco_mj_ray(rendered):
    """>= 99.5% of labels agree; z-depth within 1e-3 m on every agreeing pixel closer than 50 m.

    Beyond that (ground rays grazing the horizon, hundreds of metres out) the hit distance is
    ill-conditioned in float32 (t = h / d_z with d_z ~ 1e-4), so there only a relative bound holds.
    """
    sc, out = rendered
    agree, total, near_err, rel_err = 0, 0, [], []
    for k, scene in enumerate(sc):
        lab, z, inst = _mujoco_oracle(scene, RES)
        agree += int(np.sum(lab == out["seg"][k]))
        total += lab.size
        same = (lab == out["seg"][k]) & (z > 0)
        near = same & (z < 50.0)
        near_err.append(np.abs(z[near] - out["depth"][k][near]))
        rel_err.append(np.abs(z[same] - out["depth"][k][same]) / z[same])
        assert np.mean((out["depth"][k] > 0) == (z > 0)) > 0.995
        assert np.mean(inst == out["instance"][k]) > 0.99
    assert agree / total >= 0.995, f"label agreement {agree / total:.4f}"
    err = np.concatenate(near_err)
    assert err.size > 0.5 * total and err.max() < 1e-3, f"depth error max {err.max()}"
    assert np.concatenate(rel_err).max() < 1e-2


def test_mjx_kinematics_matches_mujoco_c_and_jax_fallback():
    import jax.numpy as jnp

    scene = _scenes()[2]
    m = mujoco.MjModel.from_xml_string(S.template_xml(CFG))
    m.geom_pos[1:] = scene.geom_pos[1:]
    m.geom_quat[1:] = scene.geom_quat[1:]
    m.geom_sameframe[:] = 0  # C kinematics would otherwise skip geom_quat of compile-time-aligned geoms
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    import jax

    RD._mjx_template(CFG)  # put_model outside the trace
    xpos, xmat = jax.jit(lambda p, q: RD.geometry_mjx(CFG, p, q))(scene.geom_pos, scene.geom_quat)
    np.testing.assert_allclose(np.asarray(xpos)[1:], d.geom_xpos[1:], atol=1e-5)
    np.testing.assert_allclose(np.asarray(xmat)[1:], d.geom_xmat[1:].reshape(-1, 3, 3), atol=1e-5)
    xp2, xm2 = RD.geometry_jax(CFG, jnp.asarray(scene.geom_pos), jnp.asarray(scene.geom_quat))
    np.testing.assert_allclose(np.asarray(xm2)[1:], d.geom_xmat[1:].reshape(-1, 3, 3), atol=1e-5)


@pytest.mark.parametrize("impl", ["dense", "scan", pytest.param("fused", marks=pytest.mark.slow)])
def test_nearest_hit_implementations_and_geometry_paths_agree(rendered, impl):
    """cull (the fixture, CPU default), scan, dense and fused passes; MJX and pure-JAX geometry: same image.
    (fused compiles for about a minute on the CPU, hence slow.)"""
    sc, out = rendered
    batch = S.stack(sc[:4])
    other = RD.render(batch, RES, CFG, chunk=4, hit_impl=impl, use_mjx=impl == "scan")
    _assert_renders_agree(other, {k: v[:4] for k, v in out.items()})


def _silhouette(inst):
    """[B, H, W] -> pixels whose 3x3 neighbourhood holds another instance id (an object's outline)."""
    p = np.pad(inst, ((0, 0), (1, 1), (1, 1)), mode="edge")
    h, w = inst.shape[1:]
    return np.any([p[:, 1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w] != inst
                   for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)


def _assert_renders_agree(a, b):
    """Two float32 code paths (hit passes, MJX vs pure-JAX geometry) that round differently.

    Almost every pixel: labels equal, depth within 3e-5 relative (a few float32 ulps through the
    ray-geometry algebra) + 1e-4 m, colour within 1 level. A few pixels see a surface tangentially or
    edge-on, where t = -b - sqrt(b^2 - c) (spheres, cylinders, capsules) or t = h / (d . n) (planes,
    box faces) amplifies rounding: |dt| / t <~ sqrt(eps32) ~ 2.4e-4 at a tangent and 1 / (d . n) ulps
    edge-on. Such pixels (at most 1% of the image; they carry shading from a perturbed normal, so
    colour is not compared there) must stay within 1e-3 relative; a label may differ only there and
    only on an object's outline, where a grazing ray can change which object it meets first.
    (Another CPU produced 1 of 4,096 depths 5e-4 m = 8e-5 relative off with equal labels.)"""
    n = a["depth"].size
    label_diff = (a["seg"] != b["seg"]) | (a["instance"] != b["instance"])
    assert not np.any(label_diff & ~_silhouette(b["instance"])), "labels differ off an outline"
    assert label_diff.sum() <= 0.005 * n, f"{label_diff.sum()} label differences"
    da, db = a["depth"].astype(np.float64), b["depth"].astype(np.float64)
    err = np.abs(da - db)
    odd = label_diff | (err > 3e-5 * np.abs(db) + 1e-4)
    assert odd.sum() <= 0.01 * n, f"{odd.sum()} of {n} pixels outside the float32 bound, max err {err.max()}"
    same = ~label_diff
    assert np.all(err[same] <= 1e-3 * np.abs(db[same]) + 1e-4), f"max depth err {err[same].max()} on equal labels"
    assert np.abs(a["rgb"].astype(int) - b["rgb"])[~odd].max() <= 1


def test_sphere_depth_closed_form():
    """A lone sphere straight ahead: per-pixel silhouette and z-depth from the closed-form ray-sphere hit."""
    scene = LY1.sample_scene(0, 0, CFG, layout="park")
    scene.geom_visible[1:] = False
    g = CFG.slot_types().index(S.SPHERE)
    scene.geom_visible[g] = True
    scene.geom_inst[g] = 99
    scene.cam_pitch, scene.cam_height = 0.0, 1.0
    dist, r = 6.0, 0.8
    scene.geom_pos[g] = (0.3, dist, 1.2)
    scene.geom_size[g] = (r, 0, 0)
    res = RES
    out = RD.render(S.stack([scene]), res, CFG, chunk=8)  # same compiled function as the fixture
    f = 0.5 * res / math.tan(0.5 * scene.cam_fovy)
    u = (np.arange(res) + 0.5 - res / 2) / f
    uu, vv = np.meshgrid(u, u)
    dirs = np.stack([uu, np.ones_like(uu), -vv], -1)  # world: x right, y forward, z up (pitch 0)
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    centre = np.array([0.3, dist, 0.2])  # relative to the camera at height 1
    b = dirs @ centre
    disc = b * b - (centre @ centre - r * r)
    expect = disc > 0
    t = b - np.sqrt(np.maximum(disc, 0))
    mine = out["instance"][0] == scene.geom_inst[g]
    assert expect.sum() > 10
    assert np.mean(mine == expect) > 0.995
    both = mine & expect
    # float32 rounding of disc = b^2 - (|c|^2 - r^2) is up to ~8 eps32 |c|^2; through sqrt it moves t by
    # delta / (2 sqrt(disc)), at most sqrt(delta) on a tangent ray (silhouette pixels).
    delta = 8 * np.finfo(np.float32).eps * (centre @ centre)
    tol = 1e-4 + np.minimum(delta / (2 * np.sqrt(np.maximum(disc, 1e-30))), np.sqrt(delta))
    err = np.abs(out["depth"][0] - t * dirs[..., 1])
    assert np.all(err[both] <= tol[both]), f"max depth err {err[both].max()}"


def test_render_rejects_bad_input():
    sc = _scenes()[:1]
    with pytest.raises(ValueError, match="resolution"):
        RD.render_batch_fn(CFG, 0, 1)
    with pytest.raises(ValueError, match="block"):
        RD.render(S.stack(sc), RES, CFG, chunk=2, block=3)
    with pytest.raises(ValueError, match="hit_impl"):
        RD.render_batch_fn(CFG, 8, 1, hit_impl="bvh")
    bad = S.stack(sc)
    bad.geom_pos[0, 3, 1] = np.nan
    with pytest.raises(ValueError, match="geom_pos"):
        RD.render(bad, RES, CFG, chunk=8)
    with pytest.raises(ValueError, match="geom slots"):
        RD.render(S.stack(sc), RES, S.SceneConfig(n_box=3))
