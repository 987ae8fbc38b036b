"""`ctjax label`: the labels layer on a tiny fake dataset written with plain numpy (documented layout)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os

import numpy as np
import pytest

from data_pipeline import costmap as cm
from data_pipeline import label as lab
from data_pipeline import rrt_star as rs

R = 128
CFG = dataclasses.replace(rs.PAPER, iterations=120, step=12.0, radius=24.0)


def _fake_dataset(root, shards=(3, 2)):
    """manifest.json + shard-XXXXX/base.npz as docs/architecture.md describes."""
    root.mkdir(parents=True, exist_ok=True)
    recs, idx = [], 0
    for k, n in enumerate(shards):
        rng = np.random.default_rng([42, k])
        seg = np.full((n, R, R), cm.CLASS_ID["Sidewalk"], np.uint8)
        seg[:, :, 70:] = cm.CLASS_ID["Bike Lane"]  # soft for all but the bicycle (Road is an obstacle on foot)
        for i in range(n):
            r0, c0 = rng.integers(20, 90, 2)
            seg[i, r0:r0 + 20, c0:c0 + 15] = cm.CLASS_ID["Car"]
        start = np.tile([R / 2, R - 0.5], (n, 1)).astype(np.float32)
        goal = rng.uniform([5, 5], [R - 5, 40], (n, 2)).astype(np.float32)
        if k == 1:  # an unreachable goal: a sidewalk pocket enclosed by a wall
            seg[0, 0:30, 0:30] = cm.CLASS_ID["Wall"]
            seg[0, 5:20, 5:20] = cm.CLASS_ID["Sidewalk"]
            goal[0] = [12.0, 12.0]
        d = root / f"shard-{k:05d}"
        d.mkdir()
        np.savez(d / "base.npz", seg=seg, start_px=start, goal_px=goal, index=np.arange(idx, idx + n, dtype=np.int64),
                 scene_seed=np.arange(idx, idx + n, dtype=np.int64))
        (d / "meta.json").write_text(json.dumps([{"instruction": "go"} for _ in range(n)]))
        files = ("base.npz", "meta.json")
        recs.append({"name": d.name, "num": n, "layers": [],
                     "sha256": {f: hashlib.sha256((d / f).read_bytes()).hexdigest() for f in files},
                     "bytes": {f: (d / f).stat().st_size for f in files}})
        idx += n
    (root / "manifest.json").write_text(json.dumps({
        "schema": 1, "num_samples": idx, "shard_size": max(shards), "resolution": R, "train_resolution": 64,
        "generator": {}, "splits": {"train": list(range(idx)), "val": [], "test": []}, "shards": recs}))
    return root


def _labels(root, shard):
    with np.load(root / shard / "labels.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def labeled(tmp_path_factory):
    root = _fake_dataset(tmp_path_factory.mktemp("ds") / "d")
    summary = lab.label_dataset(root, rrt_config=CFG, workers=1, batch=7, chunk=2, seed=3, progress=False)
    return root, summary


def test_layer_contract_and_oracles(labeled):
    root, summary = labeled
    assert summary["shards_labeled"] == 2 and summary["samples"] == 5
    m = json.loads((root / "manifest.json").read_text())
    assert all("labels" in s["layers"] for s in m["shards"])
    with np.load(root / "shard-00000" / "base.npz", allow_pickle=False) as z:
        seg, start, goal, index = z["seg"], z["start_px"], z["goal_px"], z["index"]
    L = _labels(root, "shard-00000")
    n = len(seg)
    assert L["cost_maps"].shape == (n, 4, 64, 64) and L["cost_maps"].dtype == np.float32
    assert L["ref_traces"].shape == (n, 4, 8, 2) and L["grid_traces"].shape == (n, 4, 8, 2)
    assert L["label_status"].dtype == np.int8 and L["agnostic_traces"].shape == (n, 8, 2)
    for i in range(n):
        for e in range(4):
            full = cm.cost_map(seg[i], e)
            # INTER_AREA at an integer factor is the 2x2 block mean
            np.testing.assert_allclose(L["cost_maps"][i, e], full.reshape(64, 2, 64, 2).mean((1, 3)), atol=1e-6)
            # the label is exactly the single plan with seed (seed, index), whatever the batching
            r = rs.plan(full, start[i], goal[i], seed=[3, int(index[i])], config=CFG)
            assert L["label_status"][i, e] == r.status
            if r.ok:
                np.testing.assert_array_equal(L["ref_traces"][i, e], r.trace)
                assert L["ref_cost"][i, e] == pytest.approx(r.cost, rel=1e-6)
                # trace endpoints are the normalised start and goal (u = (x+1)/2*W)
                np.testing.assert_allclose(L["ref_traces"][i, e, 0], 2 * start[i] / R - 1, atol=1e-6)
                np.testing.assert_allclose(L["ref_traces"][i, e, -1], 2 * goal[i] / R - 1, atol=1e-6)
            if L["grid_status"][i, e] in (0, 2, 3, 4):
                assert L["grid_cost"][i, e] > 0
        agn = rs.plan(cm.cost_map(seg[i], "agnostic"), start[i], goal[i], seed=[3, int(index[i])], config=CFG)
        assert L["agnostic_status"][i] == agn.status


def test_unreachable_goal_is_left_unlabeled(labeled):
    root, _ = labeled
    L = _labels(root, "shard-00001")
    assert (L["label_status"][0] == rs.NO_PATH).all()
    assert (L["ref_cost"][0] == -1).all() and (L["ref_traces"][0] == 0).all()
    assert (L["grid_status"][0] == rs.NO_PATH).all()


def test_resume_skips_complete_shards(labeled):
    root, _ = labeled
    p0 = root / "shard-00000" / "labels.npz"
    t0 = os.stat(p0).st_mtime_ns
    s = lab.label_dataset(root, rrt_config=CFG, workers=1, seed=3, progress=False)
    assert s["shards_skipped"] == 2 and s["shards_labeled"] == 0 and os.stat(p0).st_mtime_ns == t0
    # an incomplete layer (e.g. interrupted run, missing key) is redone, the other shard is not
    p1 = root / "shard-00001" / "labels.npz"
    L = _labels(root, "shard-00001")
    del L["grid_traces"]
    np.savez(p1, **L)
    s = lab.label_dataset(root, rrt_config=CFG, workers=1, seed=3, progress=False)
    assert s["shards_labeled"] == 1 and os.stat(p0).st_mtime_ns == t0
    assert "grid_traces" in _labels(root, "shard-00001")


def test_parallel_workers_give_identical_labels(labeled, tmp_path):
    root, _ = labeled
    root2 = _fake_dataset(tmp_path / "d2")
    lab.label_dataset(root2, rrt_config=CFG, workers=2, batch=64, chunk=16, seed=3, progress=False)
    for shard in ("shard-00000", "shard-00001"):
        a, b = _labels(root, shard), _labels(root2, shard)
        for k in lab.LABEL_KEYS:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_cli_errors(tmp_path):
    with pytest.raises(ValueError, match="manifest"):  # a DatasetError
        lab.label_dataset(tmp_path, rrt_config=CFG, progress=False)
    root = _fake_dataset(tmp_path / "d3", shards=(1,))
    with pytest.raises(ValueError, match="workers"):
        lab.label_dataset(root, rrt_config=CFG, workers=0, progress=False)
    with pytest.raises(ValueError, match="c_obs"):
        lab.label_dataset(root, rrt_config=dataclasses.replace(CFG, c_obs=0.5), progress=False)


def test_label_reads_through_the_validated_dataset_path(tmp_path):
    """label uses data_pipeline.dataset: an edited count, an escaping shard name or a corrupt base.npz is
    refused before anything is written; the layer records its embodiment axis."""
    from data_pipeline import dataset as D
    from ctjax.embodiments import EMBODIMENTS

    root = _fake_dataset(tmp_path / "d4", shards=(2, 2))
    m = json.loads((root / "manifest.json").read_text())
    for edit, match in ((lambda m: m["shards"][1].update(num=1), r"shards\[1\]\.num"),
                        (lambda m: m["shards"][1].update(name="../outside"), r"shards\[1\]\.name"),
                        (lambda m: m.update(num_samples=3), r"shards\[1\]\.num")):
        bad = json.loads(json.dumps(m))
        edit(bad)
        (root / "manifest.json").write_text(json.dumps(bad))
        with pytest.raises(D.DatasetError, match=match):
            lab.label_dataset(root, rrt_config=CFG, progress=False, force=True)
        assert not list(root.rglob("labels.npz")) and not (tmp_path / "outside").exists()
    (root / "manifest.json").write_text(json.dumps(m))
    p = root / "shard-00001" / "base.npz"
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))
    with pytest.raises(D.DatasetError, match="shard-00001: file base.npz fails its SHA-256"):
        lab.label_dataset(root, rrt_config=CFG, progress=False)
    assert not list(root.rglob("labels.npz"))  # shard 0 is not labelled either: all checks come first
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))
    lab.label_dataset(root, rrt_config=CFG, progress=False)
    ds = D.open(root)
    assert ds.manifest["layer_attrs"]["labels"]["embodiments"] == list(EMBODIMENTS)
    assert all(lab.shard_done(ds, k) for k in range(2))


def test_equal_cost_maps_get_equal_labels_and_different_maps_can_differ():
    """Common random numbers: the planner seed is per sample, so where two embodiments' cost maps are equal
    their reference traces are identical, and any difference between a sample's labels comes from the maps."""
    n = 3
    seg = np.full((n, R, R), cm.CLASS_ID["Sidewalk"], np.uint8)
    # a patch the bicycle prices differently (free) from the others (0.5), who share one map
    seg[:, 40:90, 55:75] = cm.CLASS_ID["Bike Lane"]
    start = np.tile([R / 2, R - 0.5], (n, 1)).astype(np.float32)
    goal = np.array([[64.0, 10.0], [30.0, 20.0], [100.0, 15.0]], np.float32)
    out = lab.label_samples(seg, start, goal, np.arange(n), rrt_config=CFG, cost_config=cm.load_cost_config(), seed=5)
    maps = np.stack([[cm.cost_map(seg[i], e) for e in range(4)] for i in range(n)])
    equal_pairs = differing = 0
    for i in range(n):
        for a in range(4):
            for b in range(a + 1, 4):
                if np.array_equal(maps[i, a], maps[i, b]):
                    equal_pairs += 1
                    assert out["label_status"][i, a] == out["label_status"][i, b]
                    np.testing.assert_array_equal(out["ref_traces"][i, a], out["ref_traces"][i, b])
                elif not np.array_equal(out["ref_traces"][i, a], out["ref_traces"][i, b]):
                    differing += 1
    assert equal_pairs > 0 and differing > 0  # the scene exercises both cases
