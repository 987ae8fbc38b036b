"""On-disk dataset: generate, read, resume, corruption detection, layers, splits, training copies."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from data_pipeline import dataset as D
from data_pipeline import generate as G
from data_pipeline import scenes as S

RES, NUM, SHARD = 32, 6, 4
KW = dict(resolution=RES, chunk=8, shard_size=SHARD, train_resolution=8, progress=False)


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "d"
    G.generate(root, NUM, seed=3, **KW)
    return root


def _copy(made, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(made, dst)
    return dst


def test_layout_fields_and_shapes(made):
    ds = D.open(made)
    assert len(ds) == NUM
    m = ds.manifest
    assert [s["name"] for s in m["shards"]] == ["shard-00000", "shard-00001"]
    assert m["resolution"] == RES and m["num_samples"] == NUM
    s = ds[5]
    shapes = {"rgb": ((RES, RES, 3), np.uint8), "depth": ((RES, RES), np.float32), "seg": ((RES, RES), np.uint8),
              "instance": ((RES, RES), np.int32), "rgb64": ((8, 8, 3), np.uint8), "seg64": ((8, 8), np.uint8),
              "start_px": ((2,), np.float32), "goal_px": ((2,), np.float32), "cam_K": ((3, 3), np.float32),
              "cam_T_world": ((4, 4), np.float32), "topdown": ((64, 64), np.uint8),
              "topdown_height": ((64, 64), np.float32), "topdown_origin": ((2,), np.float32)}
    for k, (shape, dt) in shapes.items():
        assert s[k].shape == shape and s[k].dtype == dt, k
    assert int(s["index"]) == 5
    assert isinstance(s["instruction"], str) and s["instruction"].endswith(".")
    assert s["split"] == D.split_of(int(s["scene_seed"]))
    assert np.all(np.isfinite(s["depth"])) and s["depth"].min() >= 0


def test_training_copies_area_and_nearest(made):
    ds = D.open(made)
    for i in range(NUM):
        s = ds[i]
        block = s["rgb"].astype(np.float64).reshape(8, 4, 8, 4, 3).mean(axis=(1, 3))  # area = block mean
        assert np.abs(block - s["rgb64"]).max() <= 1.0
        np.testing.assert_array_equal(s["seg64"], s["seg"][::4, ::4])  # nearest picks floor(i * 4)


def test_samples_reproducible_from_seed_and_index(made):
    ds = D.open(made)
    base, meta = G.generate_samples(3, [4], S.SceneConfig(), RES, chunk=8, train_resolution=8)
    s = ds[4]
    for k, v in base.items():
        np.testing.assert_array_equal(s[k], v[0], err_msg=k)
    assert s["instruction"] == meta[0]["instruction"]


def test_splits_partition_by_scene_seed(made):
    ds = D.open(made)
    sp = ds.manifest["splits"]
    allidx = sorted(sum((sp[k] for k in D.SPLITS), []))
    assert allidx == list(range(NUM))
    for name in D.SPLITS:
        for i in sp[name]:
            assert D.split_of(int(ds[i]["scene_seed"])) == name
    arr = ds.arrays(["goal_px", "index"], split="train")
    np.testing.assert_array_equal(arr["index"], sp["train"])


def test_resume_regenerates_missing_shard_identically(made, tmp_path):
    root = _copy(made, tmp_path)
    m = json.loads((root / "manifest.json").read_text())
    before = m["shards"][1]["sha256"]
    shutil.rmtree(root / "shard-00001")
    m["shards"] = m["shards"][:1]
    (root / "manifest.json").write_text(json.dumps(m))
    (root / ".tmp-shard-00001-4194305").mkdir()  # leftover of a crashed process (pid > pid_max)
    G.generate(root, NUM, seed=3, **KW)
    after = D.read_manifest(root)["shards"][1]["sha256"]
    assert after == before
    assert not list(root.glob(".tmp-*"))
    with pytest.raises(ValueError, match="resolution"):
        G.generate(root, NUM, seed=3, **{**KW, "resolution": 16})


def test_disjoint_shard_ranges_make_the_same_dataset(made, tmp_path):
    root = tmp_path / "parts"
    G.generate(root, NUM, seed=3, shards=(1, 2), **KW)
    assert [s["name"] for s in D.read_manifest(root)["shards"]] == ["shard-00001"]
    G.generate(root, NUM, seed=3, shards=(0, 1), **KW)
    a, b = D.read_manifest(root), D.read_manifest(made)
    assert [s["sha256"] for s in a["shards"]] == [s["sha256"] for s in b["shards"]]
    assert a["splits"] == b["splits"]
    with pytest.raises(ValueError, match="shards"):
        G.generate(root, NUM, seed=3, shards=(2, 5), **KW)


def _shm_entries():
    d = Path("/dev/shm")  # SharedMemory segments (not the queues' semaphores, which live with the queues)
    return set(d.glob("psm_*")) if d.is_dir() else set()


@pytest.mark.slow  # >= 10 s of the default tier on 2 cores (the tier's 5-minute budget)
def test_parallel_workers_make_the_same_dataset(made, tmp_path):
    """Host workers render through the parent; the shards (checksums) equal the one-process dataset."""
    shm_before = _shm_entries()
    root = tmp_path / "par"
    G.generate(root, NUM, seed=3, workers=2, **KW)
    a, b = D.read_manifest(root), D.read_manifest(made)
    assert [s["sha256"] for s in a["shards"]] == [s["sha256"] for s in b["shards"]]
    assert a["splits"] == b["splits"] and not list(root.glob(".tmp-*"))
    assert _shm_entries() <= shm_before  # the render buffers are unlinked
    with pytest.raises(ValueError, match="workers"):
        G.generate(tmp_path / "neg", NUM, seed=3, workers=-1, **KW)


def test_workers_are_limited_by_shared_memory():
    per = G._render_bytes(G.PIECE, 256)
    assert per == G.PIECE * 256 * 256 * (3 + 4 + 1 + 4)  # rgb u8x3, depth f32, seg u8, instance i32
    assert G.workers_that_fit(16, 256, 64 * 2**20) == 0  # a container's default 64 MiB /dev/shm
    assert G.workers_that_fit(16, 256, 10 * per) == 5  # half of it for us
    assert G.workers_that_fit(3, 64, 10 * per) == 3 and G.workers_that_fit(3, 64, None) == 3


def _dying_worker(wid, shm_name, job_q, req_q, resp_q, args):
    os._exit(3)


def _failing_worker(wid, shm_name, job_q, req_q, resp_q, args):
    req_q.put(("error", wid, job_q.get(), "Traceback (most recent call last):\nValueError: boom"))


def _quitting_worker(wid, shm_name, job_q, req_q, resp_q, args):
    job_q.get()  # takes a shard and leaves without a word (exit code 0)


@pytest.mark.parametrize("worker, match", [(_dying_worker, r"died \(exit code 3\)"),
                                           (_quitting_worker, r"all workers exited; shards still missing: \[0, 1\]"),
                                           (_failing_worker, r"(?s)worker 0 failed on shard 0.*boom")])
def test_parallel_worker_failure_stops_the_run_resumably(tmp_path, monkeypatch, worker, match):
    monkeypatch.setattr(G, "_worker_main", worker)  # spawned by reference: this module's function
    root = tmp_path / "fail"
    with pytest.raises(RuntimeError, match=match):
        G.generate(root, NUM, seed=3, workers=1, **KW)
    assert D.read_manifest(root)["shards"] == []  # nothing looks complete
    monkeypatch.undo()
    G.generate(root, NUM, seed=3, **KW)  # and the same command (here one process) finishes it
    assert len(D.open(root)) == NUM


def test_worker_reports_its_error_and_leaves_when_orphaned(tmp_path):
    """The real worker loop, in this process: a failed render comes back as ("error", shard, traceback)."""
    import multiprocessing as mp
    from multiprocessing import shared_memory

    ctx = mp.get_context("spawn")
    job_q, req_q, resp_q = ctx.Queue(), ctx.Queue(), ctx.Queue()
    shm = shared_memory.SharedMemory(create=True, size=G._render_bytes(G.PIECE, RES))
    try:
        job_q.put(1)
        resp_q.put("stop")  # the parent's answer to the worker's first render request
        args = dict(root=tmp_path, seed=3, num=NUM, shard_size=SHARD, cfg=S.SceneConfig(), resolution=RES,
                    chunk=8, train_resolution=8)
        G._worker_main(0, shm.name, job_q, req_q, resp_q, args)
        kind, wid, batch = req_q.get(timeout=10)
        assert (kind, wid, batch.batch_size) == ("render", 0, NUM - SHARD)  # shard 1 holds samples 4, 5
        kind, wid, k, tb = req_q.get(timeout=10)
        assert (kind, wid, k) == ("error", 0, 1) and "rendering process stopped" in tb
    finally:
        shm.close()
        shm.unlink()
    with pytest.raises(SystemExit, match="parent process gone"):
        G._get_or_orphaned(job_q, parent=-1)  # empty queue and a parent that is not ours


def test_corrupt_and_partial_shards_are_named(made, tmp_path):
    root = _copy(made, tmp_path)
    p = root / "shard-00001" / "base.npz"
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))
    ds = D.open(root)
    ds[0]  # shard 0 is fine
    with pytest.raises(D.DatasetError, match="shard-00001.*base.npz"):
        ds[4]
    p.write_bytes(bytes(b[: len(b) // 2]))  # truncated
    with pytest.raises(D.DatasetError, match="shard-00001.*base.npz"):
        D.open(root)
    shutil.rmtree(root / "shard-00000")
    with pytest.raises(D.DatasetError, match="shard-00000"):
        D.open(root)


_LABELER = """
import sys, numpy as np
from data_pipeline import dataset as D
root, shard, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
D.write_layer(root, shard, "labels", {"ref_traces": np.full((n, 4, 8, 2), shard, np.float32),
                                      "label_status": np.zeros((n, 4), np.int8)})
"""


def test_write_layer_atomic_concurrent_and_validated(made, tmp_path):
    root = _copy(made, tmp_path)
    procs = [subprocess.Popen([sys.executable, "-c", _LABELER, str(root), str(k), str(n)])  # two labelers at once
             for k, n in ((0, 4), (1, 2))]
    assert [p.wait(timeout=60) for p in procs] == [0, 0]
    m = D.read_manifest(root)
    assert all(s["layers"] == ["labels"] and "labels.npz" in s["sha256"] for s in m["shards"])
    ds = D.open(root)
    assert ds[5]["ref_traces"].shape == (4, 8, 2) and np.all(ds[5]["ref_traces"] == 1)
    assert ds.arrays(["label_status"])["label_status"].shape == (NUM, 4)
    with pytest.raises(ValueError, match="leading dim"):
        D.write_layer(root, 0, "labels", {"ref_traces": np.zeros((3, 4, 8, 2), np.float32)})
    with pytest.raises(ValueError, match="NaN"):
        D.write_layer(root, 0, "tinit", {"t_init": np.full((4, 8, 2), np.nan, np.float32)})
    with pytest.raises(ValueError, match="clash"):
        D.write_layer(root, 0, "extra", {"rgb": np.zeros((4, 1), np.float32)})
    with pytest.raises(D.DatasetError, match="shard-00009"):
        D.write_layer(root, 9, "tinit", {"t_init": np.zeros((4, 8, 2), np.float32)})
    with pytest.raises(TypeError, match="object"):
        D.write_layer(root, 0, "bad", {"x": np.array([None] * 4, dtype=object)})


def test_cli_generate(tmp_path):
    from ctjax.cli import main

    out = tmp_path / "cli"
    rc = main(["generate", "--num", "2", "--out", str(out), "--seed", "1", "--resolution", str(RES), "--chunk", "8",
               "--shard-size", "4", "--train-resolution", "8", "--no-progress"])
    assert rc == 0 and len(D.open(out)) == 2
    with pytest.raises(ValueError, match="--workers"):
        main(["--debug", "generate", "--num", "2", "--out", str(out), "--workers", "many", "--no-progress"])
    assert main(["generate", "--num", "2", "--out", str(out), "--workers", "many", "--no-progress"]) == 2
    assert G.auto_workers(G.AUTO_WORKERS_MIN_SAMPLES - 1) == 0 and G.auto_workers(10**6) >= 1
    with pytest.raises(ValueError, match="num"):
        G.generate(tmp_path / "x", 0, **KW)


def test_viz_writes_sheets_and_recording(made, tmp_path):
    import cv2

    from data_pipeline import viz

    ds = D.open(made)
    paths = viz.contact_sheets(ds, range(NUM), tmp_path / "v", tile=40)
    rgb = cv2.imread(str(tmp_path / "v" / "rgb.png"))[..., ::-1]
    assert rgb.shape == (2 * 40, 3 * 40, 3)  # 6 samples -> 3 x 2 grid
    labels = cv2.imread(str(tmp_path / "v" / "labels.png"))[..., ::-1]
    pal = viz.palette()
    seg0 = cv2.resize(pal[ds[0]["seg"]], (40, 40), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(labels[:40, :40], seg0)  # colour-coded labels of sample 0
    assert len(set(map(tuple, pal[: 65]))) == 65  # every class has its own colour
    rrd = viz.recording(ds, range(2), tmp_path / "v" / "d.rrd")
    assert rrd.stat().st_size > 1000 and all(p.exists() for p in paths)


def test_open_is_the_validated_way_in(made, tmp_path):
    """Counts, names and splits are checked when the dataset opens; rows when a shard is first read."""
    root = _copy(made, tmp_path)
    m = D.read_manifest(root)
    D.validate_manifest(root, m)  # the generated manifest passes
    part = json.loads(json.dumps(m))
    part["shards"] = part["shards"][1:]  # as while another process still makes shard 0 (--shards)
    D.validate_manifest(root, part, complete=False)
    with pytest.raises(D.DatasetError, match="1 of 2 shards recorded"):
        D.validate_manifest(root, part)
    # a shard whose arrays hold fewer rows than the manifest says (file re-recorded to pass its checksum)
    d = root / "shard-00001"
    arrays = {k: np.array(v[:1]) for k, v in D.load_npz_mmap(d / "base.npz").items()}
    D._write_npz(d / "base.npz", arrays)
    sha, size = D.file_record(d, ["base.npz"])
    m["shards"][1]["sha256"].update(sha)
    m["shards"][1]["bytes"].update(size)
    D.write_manifest(root, m)
    ds = D.open(root)
    ds[0]
    with pytest.raises(D.DatasetError, match="shard-00001: array '.*' has 1 rows, the manifest says 2"):
        ds[4]
    with pytest.raises(D.DatasetError, match="base.npz array"):
        ds.shard_file(1, "base.npz")
    with pytest.raises(D.DatasetError, match="no recorded file 'x.npz'"):
        ds.shard_file(0, "x.npz")
    with pytest.raises(D.DatasetError, match="split: expected one of"):
        ds.split_indices("dev")


def test_layer_attrs_are_kept_in_the_manifest(made, tmp_path):
    root = _copy(made, tmp_path)
    for k, n in ((0, 4), (1, 2)):
        D.write_layer(root, k, "extra", {"x": np.zeros((n, 2), np.float32)}, attrs={"names": ["a", "b"]})
    assert D.read_manifest(root)["layer_attrs"] == {"extra": {"names": ["a", "b"]}}
    assert D.open(root)[5]["x"].shape == (2,)
