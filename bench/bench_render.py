"""Benchmark: frames/s of the JAX ray caster vs MuJoCo's renderers on the same procedural scenes.

Ours: `render.render_batch_fn` (jit, vmap over `chunk` scenes, lax.map over chunks), a device-resident
batch of `batch` scenes with 32 geom slots, each nearest-hit implementation (`cull`: one scene at a time with
screen-space culling, the CPU default; `scan`, `dense` and `fused`: vmapped chunks, for accelerators).
Timed frames hold RGB, z-depth, labels and instance ids. With `--ref-dir` every implementation's frames
are compared with those of the first one run (labels, instances, depth, RGB), across processes too.
Baselines, measured in the same run on the same scenes (compiled per scene from `scenes.scene_xml`):
- `mujoco.Renderer` offscreen (RGB + depth + segmentation passes), tried with MUJOCO_GL=egl, then
  osmesa, then glfw, each in a subprocess; reported as unavailable with the reason when none works;
- MuJoCo's C ray caster `mj_multiRay` (one call per image, single thread), always available.

Prints medians over repeats and the ratios to the baselines. Runs on CPU and GPU; on a GPU the pixel
budget per chunk defaults to 2^24 (2^18 on CPU). Distinct scenes are `--distinct` (default 256) tiled
to the batch, since sampling scenes is host Python.

    python bench/bench_render.py --res 64 256                 # CPU defaults
    python bench/bench_render.py --res 64 256 --batch-pixels 67108864 --json out.json   # GPU
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _scenes(n, cfg):
    from data_pipeline import layouts_v1 as LY1

    return [LY1.sample_scene(0, i, cfg) for i in range(n)]


def _gl_worker(backend: str, res: int, n: int, repeats: int) -> dict:
    """Runs in a subprocess with MUJOCO_GL set: time mujoco.Renderer on n scenes.

    One model (the template with an `ego` camera) and one GL context; each scene is loaded by writing
    its slot poses, sizes, colours and camera into the model (alpha 0 hides unused slots), which is
    what MuJoCo's renderer reads at update_scene. Scene loading is outside the timed loop.
    """
    import mujoco
    import numpy as np

    from data_pipeline import scenes as S

    cfg = S.SceneConfig()
    xml = S.template_xml(cfg).replace("<worldbody>", "<worldbody><camera name='ego' pos='0 0 1'/>", 1)
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    cam = m.camera("ego").id
    loaded = []
    for s in _scenes(n, cfg):
        T = S.camera_pose(s.cam_height, s.cam_pitch).astype(np.float64)
        R_mj = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, R_mj.ravel())
        rgba = np.concatenate([s.geom_rgb, s.geom_visible[:, None].astype(np.float32)], 1)
        loaded.append((s.geom_pos, s.geom_quat, s.geom_size, rgba, T[:3, 3], q, np.degrees(s.cam_fovy)))

    def load(k):
        gp, gq, gs, rgba, cp, cq, fovy = loaded[k]
        m.geom_pos[1:], m.geom_quat[1:], m.geom_size[1:], m.geom_rgba[1:] = gp[1:], gq[1:], gs[1:], rgba[1:]
        m.cam_pos[cam], m.cam_quat[cam], m.cam_fovy[cam] = cp, cq, fovy
        mujoco.mj_kinematics(m, d)

    r = mujoco.Renderer(m, res, res)
    times = {"rgb": [], "rgb+depth+seg": []}
    for _ in range(repeats):
        for mode in times:
            total = 0.0
            for k in range(n):
                load(k)
                t0 = time.perf_counter()
                r.update_scene(d, camera="ego")
                r.render()
                if mode != "rgb":
                    r.enable_depth_rendering()
                    r.render()
                    r.disable_depth_rendering()
                    r.enable_segmentation_rendering()
                    r.render()
                    r.disable_segmentation_rendering()
                total += time.perf_counter() - t0
            times[mode].append(total / n)
    r.close()
    return {k: statistics.median(v) for k, v in times.items()}


def bench_gl(res, n, repeats):
    errors = {}
    for backend in ("egl", "osmesa", "glfw"):
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend if backend != "glfw" else "")
        cmd = [sys.executable, __file__, "--_gl-worker", backend, "--res", str(res), "--distinct", str(n),
               "--repeats", str(repeats)]
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
        if p.returncode == 0 and p.stdout.strip():
            return backend, json.loads(p.stdout.strip().splitlines()[-1]), errors
        errors[backend] = (p.stderr.strip().splitlines() or ["no output"])[-1][:160]
    return None, None, errors


def bench_mj_ray(res, n, repeats):
    import mujoco
    import numpy as np

    from data_pipeline import scenes as S

    cfg = S.SceneConfig()
    sc = _scenes(n, cfg)
    items = []
    for s in sc:
        m = mujoco.MjModel.from_xml_string(S.scene_xml(s, cfg))
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        cam = m.camera("ego").id
        th = math.tan(math.radians(m.cam_fovy[cam]) / 2)
        c = (np.arange(res) + 0.5) / res * 2 - 1
        xx, yy = np.meshgrid(c, -c)
        dc = np.stack([xx.ravel() * th, yy.ravel() * th, -np.ones(res * res)], 1)
        dc /= np.linalg.norm(dc, axis=1, keepdims=True)
        vec = (dc @ d.cam_xmat[cam].reshape(3, 3).T).ravel().copy()
        items.append((m, d, d.cam_xpos[cam].copy(), vec))
    gid = np.zeros(res * res, np.int32)
    dist = np.zeros(res * res)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for m, d, pos, vec in items:
            mujoco.mj_multiRay(m, d, pos, vec, None, 1, -1, gid, dist, None, res * res, 1e9)
        times.append((time.perf_counter() - t0) / n)
    return statistics.median(times)


def profile_call(fn, arg, top=8):
    """Device kernels of one call of `fn(arg)` under jax.profiler (bench/profile_train.py's summary)."""
    import glob
    import tempfile

    import jax

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from profile_train import summarise

    d = tempfile.mkdtemp(prefix="render_prof_")
    with jax.profiler.trace(d):
        jax.block_until_ready(fn(arg))
    files = sorted(glob.glob(f"{d}/**/*.xplane.pb", recursive=True))
    out = summarise(files[-1], 1, top) if files else {}
    for plane, v in out.items():
        v.pop("all_ops_ms_per_step", None)
        if plane.startswith("/device:"):
            print(f"  profile {plane}: {v['total_ms_per_step']:.2f} ms of kernels in one call; top:")
            for o in v["top_ops"]:
                print(f"    {o['ms_per_step']:8.3f} ms  x{o['calls_per_step']:.0f}  {o['op'][:110]}")
    return out


def bench_ours(res, batch, chunk, impl, repeats, distinct, use_mjx, ref_dir=None, profile=False):
    import jax
    import numpy as np

    from data_pipeline import render as RD
    from data_pipeline import scenes as S

    cfg = S.SceneConfig()
    base = S.stack(_scenes(distinct, cfg))
    idx = np.arange(batch) % distinct
    host = jax.tree_util.tree_map(lambda a: np.asarray(a)[idx], base)
    dev = jax.device_put(host)
    fn = RD.render_batch_fn(cfg, res, chunk, use_mjx=use_mjx, hit_impl=impl)
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(dev))
    compile_s = time.perf_counter() - t0
    check = compare_to_ref(res, impl, {k: np.asarray(v[:distinct]) for k, v in out.items()}, ref_dir)
    del out
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(dev))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    prof = None
    if profile:
        try:
            prof = profile_call(fn, dev)
        except Exception as e:  # noqa: BLE001 - a profile is extra; the timing stands without it
            prof = {"error": f"{type(e).__name__}: {str(e)[:200]}"}
            print(f"  profile failed: {prof['error']}")
    return {"median_s": med, "fps": batch / med, "compile_s": compile_s, "batch": batch, "chunk": chunk,
            "times_s": times, "check": check, "profile": prof}


def compare_to_ref(res, impl, frames, ref_dir):
    """Agreement of `frames` with the reference frames of this resolution in `ref_dir` (written by the
    first implementation that runs): label and instance agreement, largest depth and RGB differences."""
    import numpy as np

    if ref_dir is None:
        return None
    ref_dir.mkdir(parents=True, exist_ok=True)
    f = ref_dir / f"render_ref_{res}.npz"
    if not f.exists():
        np.savez(f, impl=impl, **frames)
        return {"reference": impl}
    ref = np.load(f)
    c = {"against": str(ref["impl"]), "seg_agree": float(np.mean(ref["seg"] == frames["seg"])),
         "instance_agree": float(np.mean(ref["instance"] == frames["instance"])),
         "depth_max_abs_diff": float(np.max(np.abs(ref["depth"] - frames["depth"]))),
         "rgb_max_abs_diff": int(np.max(np.abs(ref["rgb"].astype(int) - frames["rgb"])))}
    print(f"  check {impl} vs {c['against']}: seg agree {c['seg_agree']:.6f}, instance agree "
          f"{c['instance_agree']:.6f}, depth max diff {c['depth_max_abs_diff']:.2e} m, rgb max diff {c['rgb_max_abs_diff']}")
    return c


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--impl", nargs="+", default=["cull", "scan", "dense"], choices=["cull", "scan", "dense", "fused"])
    ap.add_argument("--chunk-pixels", type=int, default=None, help="pixels per vmapped chunk (default 2^18 CPU, 2^24 GPU)")
    ap.add_argument("--batch-pixels", type=int, default=None, help="pixels per timed batch (default 4 chunks)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--distinct", type=int, default=64, help="distinct scenes tiled to the batch")
    ap.add_argument("--baseline-scenes", type=int, default=32)
    ap.add_argument("--no-mjx", action="store_true", help="geometry without MJX (same numbers expected)")
    ap.add_argument("--skip-gl", action="store_true")
    ap.add_argument("--skip-baselines", action="store_true", help="no MuJoCo baselines (mj_multiRay, Renderer)")
    ap.add_argument("--dense-chunk-div", type=int, default=8, help="on a GPU, dense runs chunk / this many scenes")
    ap.add_argument("--profile", action="store_true", help="trace one timed call per implementation and print its top kernels")
    ap.add_argument("--ref-dir", type=Path, default=None,
                    help="compare every implementation's first --distinct frames with the reference frames stored "
                         "here per resolution (the first implementation run writes them)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--_gl-worker", dest="gl_worker", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.gl_worker:
        print(json.dumps(_gl_worker(a.gl_worker, a.res[0], a.distinct, a.repeats)))
        return 0
    import jax

    dev = jax.devices()[0]
    gpu = dev.platform != "cpu"
    chunk_px = a.chunk_pixels or (1 << 24 if gpu else 1 << 18)
    info = {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "jax": jax.__version__,
            "host": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "argv": sys.argv[1:], "results": []}
    print(f"device {info['device']}  jax {info['jax']}  cpus {info['cpus']}  {info['date']}")
    for res in a.res:
        chunk = max(1, chunk_px // (res * res))
        batch = max(chunk, (a.batch_pixels or 4 * chunk_px) // (res * res) // chunk * chunk)
        row = {"res": res}
        mj = None
        try:
            if a.skip_baselines:
                raise ImportError("--skip-baselines")
            mj = bench_mj_ray(res, a.baseline_scenes, max(1, a.repeats // 2))
            row["mj_multiRay_fps"] = 1 / mj
            print(f"[{res}x{res}] mujoco mj_multiRay (C, 1 thread, depth+geom id only): {1 / mj:10.1f} frames/s")
        except ImportError as e:  # a machine without mujoco: ours only (run with --no-mjx)
            mj = None
            print(f"[{res}x{res}] MuJoCo baselines skipped ({e})")
        if not a.skip_gl and mj is not None:
            backend, gl, errs = bench_gl(res, a.baseline_scenes, max(1, a.repeats // 2))
            if gl is None:
                row["gl"] = {"unavailable": errs}
                print(f"[{res}x{res}] mujoco.Renderer: unavailable ({'; '.join(f'{k}: {v}' for k, v in errs.items())})")
            else:
                row["gl"] = {"backend": backend, "rgb_fps": 1 / gl["rgb"], "rgb_depth_seg_fps": 1 / gl["rgb+depth+seg"]}
                print(f"[{res}x{res}] mujoco.Renderer ({backend}): rgb {1 / gl['rgb']:10.1f} frames/s, "
                      f"rgb+depth+seg {1 / gl['rgb+depth+seg']:10.1f} frames/s")
        for impl in a.impl:
            if impl == "cull" and gpu:
                continue  # per-scene lax.switch; meant for CPU
            ch = max(1, chunk // a.dense_chunk_div) if impl == "dense" and gpu else chunk  # dense: P x g per run
            try:
                r = bench_ours(res, batch, ch, impl, a.repeats, a.distinct, not a.no_mjx, a.ref_dir, a.profile)
            except Exception as e:  # noqa: BLE001 - e.g. out of device memory: record it, go on with the next
                row[impl] = {"error": f"{type(e).__name__}: {str(e)[:300]}"}
                print(f"[{res}x{res}] ours ({impl}): failed: {row[impl]['error']}", flush=True)
                continue
            row[impl] = r
            ratios = f"x{r['fps'] * mj:.1f} vs mj_multiRay" if mj else "no baseline"
            if isinstance(row.get("gl"), dict) and "rgb_depth_seg_fps" in row["gl"]:
                ratios += f", x{r['fps'] / row['gl']['rgb_depth_seg_fps']:.2f} vs Renderer rgb+depth+seg"
            print(f"[{res}x{res}] ours ({impl}, batch {batch}, chunk {ch}): median {r['median_s'] * 1e3:9.1f} ms "
                  f"-> {r['fps']:10.1f} frames/s ({ratios}); compile {r['compile_s']:.1f} s; "
                  f"62k frames in {62000 / r['fps']:.1f} s")
        info["results"].append(row)
        if a.json:  # after every resolution, so a step stopped at its limit keeps what it measured
            a.json.write_text(json.dumps(info, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
