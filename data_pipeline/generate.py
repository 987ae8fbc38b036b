"""`ctjax generate`: render a synthetic dataset (scenes, tasks, camera, top-down maps) to disk.

Sample i of a dataset with seed S is a pure function of (S, i): its scene is `sample_scene(S, i, attempt=a)`
(`layouts_v1` or `layouts` by `SceneConfig.generator`) where a is the first attempt whose rendering yields a
valid task (a visible candidate with a visible ground contact); its split is a function of its scene seed.
Shards are generated one after another with a progress bar; a shard is complete only after its directory is
renamed into place and recorded in the manifest, so an interrupted run resumes at the first missing shard.

With `workers > 0` the host-side work (scene sampling, tasks, top-down maps, the 64x64 copies, shard
writing and checksums: most of the time per sample) runs in that many spawned worker processes, one
shard each at a time, while this process owns the device and only renders: workers send their scene
batches, the renderer batches the requests of all waiting workers into one device call and writes the
images back into each worker's shared-memory buffer. The dataset is the same as with `workers = 0`.

Workers die with this process (`worker_lifecycle.die_with_parent`: a parent-death signal on Linux and a
watchdog on the parent pid everywhere) and check that it is alive before writing a shard, so after a
kill -9 of `ctjax generate` no worker is left and none writes; the render buffers and the queues'
semaphores are then unlinked by multiprocessing's resource tracker.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import queue
import shutil
import time
import traceback
from multiprocessing import shared_memory
from pathlib import Path
from typing import Any, Callable

import cv2
import jax
import numpy as np

from ctjax import console, safeio
from data_pipeline import dataset as D
from data_pipeline import layouts as LY
from data_pipeline import layouts_v1 as LY1
from data_pipeline import merge as MG
from data_pipeline import render as RD
from data_pipeline import scenes as S
from data_pipeline import tasks as TK
from data_pipeline import tasks2 as TK2
from data_pipeline import worker_lifecycle as WL

MAX_ATTEMPTS = 12
#: upper bounds of `ctjax generate` (documented in docs/integrity.md): checked before anything is written
MAX_SAMPLES = 10_000_000
MAX_RESOLUTION = 2048
TRAIN_RESOLUTION = 64


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(round(float(x), 6))
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def resize_train(rgb: np.ndarray, seg: np.ndarray, size: int = TRAIN_RESOLUTION):
    """Training copies: RGB by area resampling (cv2.INTER_AREA), labels by nearest neighbour."""
    rgb_s = np.stack([cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA) for im in rgb])
    seg_s = np.stack([cv2.resize(im, (size, size), interpolation=cv2.INTER_NEAREST) for im in seg])
    return rgb_s, seg_s


def sample_scene(seed: int, index: int, cfg: S.SceneConfig, attempt: int = 0) -> S.Scene:
    """The scene of (seed, index, attempt) by the generator `cfg.generator` ("v1": layouts_v1, "v2": layouts)."""
    fn = LY.sample_scene if cfg.generator == "v2" else LY1.sample_scene
    return fn(seed, index, cfg, attempt=attempt)


def make_task(cfg: S.SceneConfig, scene: S.Scene, seg, inst, depth, rng):
    """The task of a rendered scene by the generator `cfg.generator` (tasks / tasks2)."""
    fn = TK2.make_task if cfg.generator == "v2" else TK.make_task
    return fn(scene, seg, inst, depth, rng)


def generate_samples(seed: int, indices, cfg: S.SceneConfig, resolution: int, chunk: int | None = None,
                     train_resolution: int = TRAIN_RESOLUTION,
                     render_fn: Callable[[S.SceneBatch], dict] | None = None):
    """Render and task the samples `indices` of dataset `seed`: (base arrays dict, meta list).

    `render_fn(batch) -> {rgb, depth, seg, instance}` replaces the in-process `render.render` (the
    parallel generator passes one that asks the rendering process).
    """
    indices = [int(i) for i in indices]
    if render_fn is None:
        def render_fn(batch):
            return RD.render(batch, resolution, cfg, chunk=chunk)
    attempt = {i: 0 for i in indices}
    done: dict[int, tuple] = {}
    pending = list(indices)
    while pending:
        scenes = [sample_scene(seed, i, cfg, attempt=attempt[i]) for i in pending]
        out = render_fn(S.stack(scenes))
        again = []
        for j, (i, sc) in enumerate(zip(pending, scenes)):
            task = make_task(cfg, sc, out["seg"][j], out["instance"][j], out["depth"][j],
                             np.random.default_rng([seed, i, attempt[i], 1]))
            if task is None:
                attempt[i] += 1
                if attempt[i] >= MAX_ATTEMPTS:
                    raise RuntimeError(f"sample {i}: no valid task after {MAX_ATTEMPTS} scene attempts")
                again.append(i)
            else:
                done[i] = (sc, task, {k: v[j] for k, v in out.items()})
        pending = again
    rows = [done[i] for i in indices]
    rgb = np.stack([r[2]["rgb"] for r in rows])
    seg = np.stack([r[2]["seg"] for r in rows])
    rgb64, seg64 = resize_train(rgb, seg, train_resolution)
    tds = [S.topdown_maps(r[0], cfg) for r in rows]
    base = {
        "rgb": rgb, "depth": np.stack([r[2]["depth"] for r in rows]).astype(np.float32), "seg": seg,
        "instance": np.stack([r[2]["instance"] for r in rows]).astype(np.int32),
        "rgb64": rgb64, "seg64": seg64,
        "start_px": np.stack([r[1]["start_px"] for r in rows]).astype(np.float32),
        "goal_px": np.stack([r[1]["goal_px"] for r in rows]).astype(np.float32),
        "index": np.asarray(indices, np.int64),
        "scene_seed": np.asarray([r[0].scene_seed for r in rows], np.int64),
        "cam_K": np.stack([S.intrinsics(r[0].cam_fovy, resolution) for r in rows]),
        "cam_T_world": np.stack([S.camera_pose(r[0].cam_height, r[0].cam_pitch) for r in rows]),
        "topdown": np.stack([td[0] for td in tds]).astype(np.uint8),
        "topdown_height": np.stack([td[1] for td in tds]).astype(np.float32),
        "topdown_origin": np.stack([r[0].ground_origin for r in rows]).astype(np.float32),
        "topdown_cell": np.asarray([r[0].ground_cell for r in rows], np.float32),
        "layout_id": np.asarray([S.LAYOUTS.index(r[0].layout) for r in rows], np.int8),
    }
    meta = []
    for i, (sc, task, _) in zip(indices, rows):
        objs = [{k: o.get(k) for k in ("inst", "kind", "noun", "colour", "label", "xy", "radius", "base_z",
                                         "support", "moving", "target")} | {"on_platform": bool(o.get("on_platform"))}
                for o in sc.objects]
        meta.append(_jsonable({
            "index": i, "seed": seed, "attempt": sc.attempt, "scene_seed": sc.scene_seed,
            "split": D.split_of(sc.scene_seed), "layout": sc.layout, "instruction": task["instruction"],
            "categories": task["categories"], "target": task["target"], "candidates": task["candidates"],
            "objects": objs, "flags": sc.flags, "generator": cfg.generator,
            **({"candidate_goals": task["candidate_goals"]} if "candidate_goals" in task else {}),
            "camera": {"height": sc.cam_height, "pitch": sc.cam_pitch, "fovy": sc.cam_fovy},
        }))
    return base, meta


def _pid_alive(pid: str) -> bool:
    try:
        p = int(pid)
    except ValueError:
        return False
    if p == os.getpid():
        return False
    try:
        os.kill(p, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


AUTO_WORKERS_MIN_SAMPLES = 2000  # below this, starting workers costs more than they save (2-core CPU)


def auto_workers(num: int) -> int:
    """Worker processes for `--workers auto`: none for small sets, else one per CPU core (at most 16)."""
    return 0 if num < AUTO_WORKERS_MIN_SAMPLES else min(16, os.cpu_count() or 1)


PIECE = 64  # samples per generate_samples call (progress granularity, the worker's render buffer)
_RENDER_FIELDS = (("rgb", np.uint8, 3), ("depth", np.float32, 0), ("seg", np.uint8, 0), ("instance", np.int32, 0))


def _render_views(buf, cap: int, resolution: int) -> dict[str, np.ndarray]:
    """The render outputs of up to `cap` scenes laid out one after another in a shared buffer."""
    views, off = {}, 0
    for name, dtype, ch in _RENDER_FIELDS:
        shape = (cap, resolution, resolution) + ((ch,) if ch else ())
        n = int(np.prod(shape)) * np.dtype(dtype).itemsize
        views[name] = np.ndarray(shape, dtype, buffer=buf, offset=off)
        off += n
    return views


def _render_bytes(cap: int, resolution: int) -> int:
    return sum(cap * resolution * resolution * max(ch, 1) * np.dtype(dt).itemsize for _, dt, ch in _RENDER_FIELDS)


def _make_shard(root: Path, k: int, seed: int, num: int, shard_size: int, cfg: S.SceneConfig, resolution: int,
                chunk, train_resolution: int, render_fn=None, on_piece: Callable[[int], None] | None = None,
                before_write: Callable[[], None] | None = None):
    """Generate shard k (all its samples), write it atomically and record it in the manifest.

    `before_write()` runs just before the shard and its manifest record are written (a worker's check that
    its parent is alive: it raises to stop)."""
    idx = list(range(k * shard_size, min(num, (k + 1) * shard_size)))
    bases, meta = [], []
    for lo in range(0, len(idx), PIECE):
        b, m_ = generate_samples(seed, idx[lo:lo + PIECE], cfg, resolution, chunk, train_resolution, render_fn)
        bases.append(b)
        meta += m_
        if on_piece is not None:
            on_piece(len(m_))
    base = {key: np.concatenate([b[key] for b in bases]) for key in bases[0]}
    if before_write is not None:
        before_write()
    rec = D.write_shard(root, k, base, meta)
    if before_write is not None:
        before_write()
    D.add_shard_to_manifest(root, rec)


class _Orphaned(SystemExit):
    """The parent of a worker has gone: the worker leaves at once, writing and sending nothing."""


def _get_or_orphaned(q, parent: int):
    """q.get(), but exit when the parent process has gone (killed): an orphan must not write shards."""
    while True:
        try:
            return q.get(timeout=0.5)
        except queue.Empty:
            if os.getppid() != parent:
                raise _Orphaned("generate worker: parent process gone") from None


def _check_parent(parent: int):
    if not WL.parent_alive(parent):
        raise _Orphaned("generate worker: parent process gone")


def _worker_entry(parent: int, target, *args):
    """Spawned worker: die with `parent` (signal + watchdog), then run `target(*args)` (`_worker_main`)."""
    WL.die_with_parent(parent)
    try:
        target(*args)
    except _Orphaned:
        os._exit(1)  # no queue flush into a dead parent (it would block), no cleanup that writes


def _worker_main(wid: int, shm_name: str, job_q, req_q, resp_q, args: dict):
    """A host worker: takes shard indices from job_q until None; renders through the parent."""
    cv2.setNumThreads(1)
    parent = os.getppid()
    shm = shared_memory.SharedMemory(name=shm_name)
    try:
        views = _render_views(shm.buf, PIECE, args["resolution"])

        def render_fn(batch: S.SceneBatch):
            n = batch.batch_size
            req_q.put(("render", wid, batch))
            if _get_or_orphaned(resp_q, parent) != "ok":
                raise RuntimeError("generate worker: the rendering process stopped")
            return {name: v[:n].copy() for name, v in views.items()}

        while True:
            k = _get_or_orphaned(job_q, parent)
            if k is None:
                break
            try:
                _make_shard(render_fn=render_fn, on_piece=lambda n: req_q.put(("progress", wid, n)), k=k,
                            before_write=lambda: _check_parent(parent), **args)
            except _Orphaned:
                raise
            except BaseException:  # noqa: BLE001 - reported to the parent, which stops the run
                req_q.put(("error", wid, k, traceback.format_exc()))
                return
            req_q.put(("done", wid, k))
        del views
    finally:
        shm.close()


def _concat_batches(batches: list[S.SceneBatch]) -> S.SceneBatch:
    return jax.tree_util.tree_map(lambda *a: np.concatenate([np.asarray(x) for x in a]), *batches)


def shm_free_bytes(path: str = "/dev/shm") -> int | None:
    """Free bytes of the shared-memory filesystem (None where there is none to ask, e.g. not Linux)."""
    try:
        st = os.statvfs(path)
    except (OSError, AttributeError):
        return None
    return st.f_bavail * st.f_frsize


def workers_that_fit(workers: int, resolution: int, free: int | None) -> int:
    """As many of `workers` as have room for their render buffer in `free` bytes of shared memory
    (keeping half of it for others): containers often mount a 64 MB /dev/shm."""
    if free is None:
        return workers
    return max(0, min(workers, (free // 2) // _render_bytes(PIECE, resolution)))


def _generate_parallel(root: Path, todo: list[int], workers: int, bar, *, seed, num, shard_size, cfg,
                       resolution, chunk, train_resolution):
    """Shards `todo` by `workers` host processes; this process renders their batches (see module doc)."""
    ctx = mp.get_context("spawn")
    workers = min(workers, len(todo))
    args = dict(root=root, seed=seed, num=num, shard_size=shard_size, cfg=cfg, resolution=resolution,
                chunk=chunk, train_resolution=train_resolution)
    job_q, req_q = ctx.Queue(), ctx.Queue()
    resp_qs = [ctx.Queue() for _ in range(workers)]
    shms = [shared_memory.SharedMemory(create=True, size=_render_bytes(PIECE, resolution)) for _ in range(workers)]
    views = [_render_views(m.buf, PIECE, resolution) for m in shms]
    for k in todo:
        job_q.put(k)
    for _ in range(workers):
        job_q.put(None)
    procs = []
    saved = os.environ.get("JAX_PLATFORMS")
    os.environ["JAX_PLATFORMS"] = "cpu"  # workers never touch the accelerator (spawned with this env)
    try:
        for w in range(workers):
            p = ctx.Process(target=_worker_entry,
                            args=(os.getpid(), _worker_main, w, shms[w].name, job_q, req_q, resp_qs[w], args),
                            daemon=True, name=f"generate-worker-{w}")
            p.start()
            procs.append(p)
    finally:
        if saved is None:
            os.environ.pop("JAX_PLATFORMS", None)
        else:
            os.environ["JAX_PLATFORMS"] = saved
    remaining = set(todo)
    try:
        while remaining:
            try:
                msgs = [req_q.get(timeout=1.0)]
            except queue.Empty:
                dead = [p for p in procs if not p.is_alive() and p.exitcode not in (0, None)]
                if dead or not any(p.is_alive() for p in procs):  # nothing in the queue and nobody left to send
                    why = f"worker {dead[0].name} died (exit code {dead[0].exitcode})" if dead else "all workers exited"
                    raise RuntimeError(f"generate: {why}; shards still missing: {sorted(remaining)[:8]} "
                                       f"(rerun the same command to resume)")
                continue
            while True:  # everything that is already waiting: render it in one device call
                try:
                    msgs.append(req_q.get_nowait())
                except queue.Empty:
                    break
            renders = []
            for msg in msgs:
                if msg[0] == "render":
                    renders.append(msg)
                elif msg[0] == "progress":
                    bar.update(msg[2])
                elif msg[0] == "done":
                    remaining.discard(msg[2])
                elif msg[0] == "error":
                    raise RuntimeError(f"generate: worker {msg[1]} failed on shard {msg[2]} "
                                       f"(rerun the same command to resume):\n{msg[3]}")
            if renders:
                out = RD.render(_concat_batches([m[2] for m in renders]), resolution, cfg, chunk=chunk)
                off = 0
                for _, wid, batch in renders:
                    n = batch.batch_size
                    for name, v in views[wid].items():
                        v[:n] = out[name][off:off + n]
                    off += n
                    resp_qs[wid].put("ok")
    finally:
        for p in procs:
            if p.is_alive() and remaining:
                p.terminate()
        for p in procs:
            p.join(timeout=30)
        del views
        for m in shms:
            m.close()
            m.unlink()


def generator_config(num, seed, resolution, shard_size, train_resolution, cfg: S.SceneConfig) -> dict:
    return {"num": int(num), "seed": int(seed), "resolution": int(resolution), "shard_size": int(shard_size),
            "train_resolution": int(train_resolution), "scene_config": _jsonable(dataclasses.asdict(cfg)),
            "generator": "data_pipeline.generate", "version": 1}


def generate(out, num: int, seed: int = 0, resolution: int = 256, chunk: int | None = None,
             shard_size: int = 256, train_resolution: int = TRAIN_RESOLUTION, cfg: S.SceneConfig = S.SceneConfig(),
             progress: bool = True, shards: tuple[int, int] | None = None, workers: int = 0,
             log=console.silent) -> Path:
    """Generate (or resume) a dataset at `out`; returns its path. See the module docstring.

    `workers > 0` moves the host-side work into that many processes (same dataset, see module doc).

    `shards = (start, stop)` generates only those shard indices, so several processes (or machines
    sharing the directory) can fill disjoint ranges of one dataset; the manifest is updated under a
    file lock and the result is the same as one process making everything.

    `log(text, err=False)` gets what the generator has to say (fewer workers for want of shared memory,
    the scene count and time, a part's merge); `ctjax generate` passes `console.say`, the default is silent.
    """
    for name, v, lo in (("num", num, 1), ("seed", seed, 0), ("resolution", resolution, 8),
                        ("shard_size", shard_size, 1), ("train_resolution", train_resolution, 4),
                        ("workers", workers, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"generate: {name} must be an int >= {lo}, got {v!r}")
    for name, v, hi in (("num", num, MAX_SAMPLES), ("resolution", resolution, MAX_RESOLUTION),
                        ("train_resolution", train_resolution, MAX_RESOLUTION), ("workers", workers, 256)):
        if v > hi:
            raise ValueError(f"generate: {name} must be <= {hi}, got {v!r}")
    if chunk is not None and (not isinstance(chunk, int) or chunk < 1):
        raise ValueError(f"generate: chunk must be an int >= 1, got {chunk!r}")
    n_shards = (num + shard_size - 1) // shard_size
    if shards is not None and not (len(shards) == 2 and all(isinstance(x, (int, np.integer)) for x in shards)
                                   and 0 <= shards[0] < shards[1] <= n_shards):
        raise ValueError(f"generate: shards must be START:STOP with 0 <= START < STOP <= {n_shards} "
                         f"({num} samples / shard size {shard_size}), got {shards!r}")
    if Path(out).exists() and not Path(out).is_dir():
        raise NotADirectoryError(f"--out {out}: exists and is not a folder; expected a dataset folder (new or to resume)")
    # render calls hold at most PIECE scenes per worker: a chunk no larger keeps the padding small (the
    # renderer dispatches chunk after chunk asynchronously), and both paths run the same program
    chunk = min(RD.default_chunk(resolution), PIECE) if chunk is None else chunk
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    part = None if shards is None else f"generate-{shards[0]}-{shards[1]}"
    with safeio.writer_lock(root, "this dataset", part=part):  # one generator per dataset (or per --shards part)
        return _generate_locked(root, num, seed, resolution, chunk, shard_size, train_resolution, cfg, progress,
                                shards, workers, log)


def _generate_locked(root: Path, num, seed, resolution, chunk, shard_size, train_resolution, cfg, progress, shards,
                     workers, log) -> Path:
    gen = generator_config(num, seed, resolution, shard_size, train_resolution, cfg)
    mpath = root / D.MANIFEST
    if mpath.exists():
        m = D.read_manifest(root)
        old_sc = m["generator"].get("scene_config")
        if isinstance(old_sc, dict):  # made before the generator field: v1 (and tiers did not exist)
            old_sc.setdefault("generator", "v1")
            if old_sc["generator"] == "v1":
                old_sc.setdefault("tier_shares", gen["scene_config"]["tier_shares"])
        if m["generator"] != gen:
            diff = sorted(k for k in set(gen) | set(m["generator"]) if gen.get(k) != m["generator"].get(k))
            raise ValueError(f"generate: {root} holds a dataset made with different settings ({', '.join(diff)}); "
                             f"use another --out or the same settings to resume")
    else:
        scene_seeds = [int(np.random.default_rng([int(seed), i]).integers(0, 2**62)) for i in range(num)]
        splits = {s: [i for i, ss in enumerate(scene_seeds) if D.split_of(ss) == s] for s in D.SPLITS}
        m = {"schema": D.SCHEMA, "num_samples": int(num), "shard_size": int(shard_size),
             "resolution": int(resolution), "train_resolution": int(train_resolution), "generator": gen,
             "splits": splits, "shards": [], "layer_fields": {},
             "label_names": {str(k): v for k, v in S.ID2LABEL.items()},
             "layouts": list(S.LAYOUTS), "categories": list(TK.CATEGORIES)}
        with D.locked(root):  # processes started at once on one --out (--shards): the first one writes it
            if not mpath.exists():
                D.write_manifest(root, m)
        if D.read_manifest(root)["generator"] != gen:
            raise ValueError(f"generate: {root} holds a dataset made with different settings; use another --out")
        m = D.read_manifest(root)
    with D.locked(root):  # .manifest.json.PID.tmp of a killed process (every live writer writes under this lock)
        safeio.remove_stale_temps(root)
    for tmp in root.glob(".tmp-shard-*"):  # leftovers of an interrupted run (not of a live process)
        if not _pid_alive(tmp.name.rsplit("-", 1)[-1]):
            shutil.rmtree(tmp, ignore_errors=True)
    n_shards = (num + shard_size - 1) // shard_size
    recorded = {s["name"] for s in m["shards"]}
    for k in range(n_shards):  # adopt shards renamed into place but not yet recorded (crash in between)
        name = D.shard_name(k)
        if name not in recorded and (root / name).is_dir():
            want = min(shard_size, num - k * shard_size)
            try:
                safeio.check_inside(root / name, root, name)
                meta = json.loads(safeio.read_bytes(root / name / "meta.json", max_bytes=safeio.MAX_MANIFEST_BYTES,
                                                    root=root, what=f"{name}/meta.json"))
                ok = (isinstance(meta, list) and len(meta) == want
                      and safeio.check_file(root / name / "base.npz", root=root) >= 0)
            except (OSError, ValueError):  # unreadable, not JSON, a special file or a link out: redo the shard
                ok = False
            if ok:
                sha, size = D.file_record(root / name, ["base.npz", "meta.json"])
                D.add_shard_to_manifest(root, {"name": name, "num": want, "sha256": sha, "bytes": size, "layers": []})
                recorded.add(name)
            elif (root / name).is_symlink():  # a link (out of the dataset): the link goes, never its target
                (root / name).unlink()
            else:
                shutil.rmtree(root / name)
    lo_k, hi_k = (0, n_shards) if shards is None else shards
    if not (0 <= lo_k < hi_k <= n_shards):
        raise ValueError(f"generate: shards must be START:STOP with 0 <= START < STOP <= {n_shards}, got {lo_k}:{hi_k}")
    todo = [k for k in range(lo_k, hi_k) if D.shard_name(k) not in recorded]
    if shards is not None:  # one of several parts (data_pipeline/merge.py): refused if it overlaps another
        MG.begin_part(root, "generate", lo_k, hi_k, gen)
    span = sum(min(shard_size, num - k * shard_size) for k in range(lo_k, hi_k))
    done_samples = span - sum(min(shard_size, num - k * shard_size) for k in todo)
    bar = console.bar(total=span, initial=done_samples, desc=f"generate {root.name}", unit="scene",
                      enabled=progress)
    t0 = time.time()
    if workers > 0 and todo:
        fit = workers_that_fit(workers, resolution, shm_free_bytes())
        if fit < workers:
            log(f"generate: /dev/shm has room for the render buffers of {fit} of {workers} workers "
                f"({_render_bytes(PIECE, resolution) / 2**20:.0f} MiB each); using {fit} "
                f"(a container can be given more with --shm-size)")
            workers = fit
    try:
        if workers > 0 and todo:
            _generate_parallel(root, todo, workers, bar, seed=seed, num=num, shard_size=shard_size, cfg=cfg,
                               resolution=resolution, chunk=chunk, train_resolution=train_resolution)
        else:
            for k in todo:
                _make_shard(root, k, seed, num, shard_size, cfg, resolution, chunk, train_resolution,
                            on_piece=bar.update)
    finally:
        bar.close()
    if progress and todo:
        log(f"generate: {span - done_samples} scenes in {time.time() - t0:.1f} s -> {root}")
    if shards is not None:  # the last part to finish checks every part and merges the manifest
        MG.end_part(root, "generate", lo_k, hi_k)
        MG.after_part(root, "generate", progress, log=log)
    return root
