"""Out-of-fold T_init (proposer.oof): no stage-2 training sample's T_init comes from a proposer that was
trained on that sample. Checked on an in-memory labeled dataset with a tiny random backbone, against the
indices each stage-1 proposer records (proposer.json) and a re-prediction with the fold proposer."""

import numpy as np
import pytest
from conftest import make_tiny_cfg

from ctjax.training import stage1 as tracer_train, stages as train_cli
from data_pipeline import rrt_star

M, TRAIN, VAL = 20, 14, 3


class _MemoryDataset:
    """What stage-1 / stage-2 loading uses of data_pipeline.dataset.Dataset, over arrays."""

    def __init__(self, cfg, seed=0):
        rng = np.random.default_rng(seed)
        e, n, s = len(cfg.data.embodiments), cfg.data.num_waypoints, cfg.data.image_size
        self.resolution = s
        self.layers = {
            "rgb64": rng.integers(0, 255, (M, s, s, 3), dtype=np.uint8),
            "cost_maps": rng.uniform(0, 2, (M, e, s, s)).astype(np.float32),
            "ref_traces": rng.uniform(-1, 1, (M, e, n, 2)).astype(np.float32),
            "label_status": np.full((M, e), rrt_star.OK, np.int8),
            "agnostic_traces": rng.uniform(-1, 1, (M, n, 2)).astype(np.float32),
            "agnostic_status": np.full((M,), rrt_star.OK, np.int8),
            "goal_px": rng.uniform(1, s - 1, (M, 2)).astype(np.float32),
        }
        perm = rng.permutation(M)  # splits interleaved, as split_of hashes scene seeds
        self.splits = {"train": np.sort(perm[:TRAIN]), "val": np.sort(perm[TRAIN:TRAIN + VAL]),
                       "test": np.sort(perm[TRAIN + VAL:])}
        self.manifest = {"shards": [{"layers": ["labels"]}]}
        self.instr = [f"go to the {c} car" for c in rng.choice(["red", "blue", "green"], M)]

    def __len__(self):
        return M

    def split_indices(self, split):
        return np.arange(M) if split is None else self.splits[split]

    def arrays(self, names, split=None):
        return {k: self.layers[k][self.split_indices(split)] for k in names}

    def meta(self, split=None):
        return [{"instruction": self.instr[i]} for i in self.split_indices(split)]


def _cfg(**kw):
    return make_tiny_cfg(**{"tracer.backbone": "random:hidden=32,layers=1,heads=2,intermediate=64",
                            "tracer.steps": 2, "tracer.batch_size": 4, "tracer.max_text_len": 8,
                            "tracer.patch_size": 8, "train.ckpt_every": 2, "train.chunk_steps": 2, **kw})


@pytest.fixture(scope="module")
def crossfit(tmp_path_factory):
    cfg = _cfg(**{"proposer.oof": "crossfit", "proposer.folds": 3, "tracer.eval_every": 1,
                  "tracer.early_stop_patience": 5})
    ds = _MemoryDataset(cfg)
    s1 = tmp_path_factory.mktemp("oof") / "stage1"
    train_cli.run_stage1(cfg, ds, s1, progress=False)
    return cfg, ds, s1


def test_crossfit_t_init_never_comes_from_a_proposer_trained_on_the_sample(crossfit):
    cfg, ds, s1 = crossfit
    t, source = train_cli.compute_t_init(cfg, ds, stage1_dir=s1)
    train = ds.split_indices("train")
    assert np.all(source[train] >= 0)  # every training sample has a fold proposer's T_init
    others = np.setdiff1d(np.arange(M), train)
    assert np.all(source[others] == train_cli.SOURCE_MAIN)  # val / test: the deployed proposer
    np.testing.assert_array_equal(train_cli.trained_on(s1), train)
    for i in train:
        seen = train_cli.trained_on(s1 / f"fold_{source[i]}")
        assert i not in seen
        assert len(seen) >= TRAIN - int(np.ceil(TRAIN / 3))  # each fold proposer sees the other folds
    # the rows really are the fold proposer's predictions (an independent re-prediction)
    texts = [m["instruction"] for m in ds.meta(None)]
    ids, mask = tracer_train.tokenize_instructions(cfg, texts)
    for k in range(3):
        rows = np.flatnonzero(source == k)
        fold = train_cli.load_stage1(cfg, s1 / f"fold_{k}")
        data = {"rgb64": ds.layers["rgb64"][rows], "input_ids": ids[rows], "text_mask": mask[rows],
                "goal_xy": train_cli.goal_xy(ds, None)[rows]}
        np.testing.assert_array_equal(t[rows], tracer_train.predict_tinit(fold, cfg, data, has_text=True,
                                                                           has_pose=False))


def test_stage2_loader_refuses_in_sample_t_init(crossfit, tmp_path):
    cfg, ds, s1 = crossfit
    t, _ = train_cli.compute_t_init(cfg, ds, stage1_dir=s1)
    cache = tmp_path / "t_init.npz"
    np.savez(cache, t_init=t, source=np.full((M,), train_cli.SOURCE_MAIN))  # claims the main proposer made all
    with pytest.raises(ValueError, match="out-of-fold T_init"):
        train_cli.load_stage2_data(cfg, ds, s1, cache=cache)
    data, val = train_cli.load_stage2_data(cfg, ds, s1)  # the honest path loads
    assert int(np.asarray(data.pairs)[:, 0].max()) < TRAIN


@pytest.mark.slow
def test_split_mode_trains_the_adapter_on_the_part_the_proposer_never_saw(tmp_path):
    cfg = _cfg(**{"proposer.oof": "split", "proposer.split_fraction": 0.5})
    ds = _MemoryDataset(cfg, seed=1)
    train_cli.run_stage1(cfg, ds, tmp_path / "s1", progress=False)
    seen = train_cli.trained_on(tmp_path / "s1")
    rows = train_cli.stage2_train_rows(cfg, ds)
    assert len(np.intersect1d(seen, rows)) == 0
    np.testing.assert_array_equal(np.union1d(seen, rows), ds.split_indices("train"))
    assert not (tmp_path / "s1" / "fold_0").exists()
    data, _ = train_cli.load_stage2_data(cfg, ds, tmp_path / "s1")
    used = ds.split_indices("train")[np.unique(np.asarray(data.pairs)[:, 0])]  # rows of the train split
    np.testing.assert_array_equal(used, rows)


def test_stage1_validates_and_the_proposer_is_its_best_evaluation(crossfit):
    import json

    cfg, ds, s1 = crossfit
    recs = [json.loads(ln) for ln in (s1 / "metrics.jsonl").read_text().splitlines()]
    vals = {r["step"]: r["val_trace_mse"] for r in recs if "val_trace_mse" in r}
    assert sorted(vals) == [1, 2]  # tracer.eval_every = 1
    final = json.loads((s1 / "final_metrics.json").read_text())
    best = final["best_step"]  # the first evaluation within early_stop_min_delta (relative) of the minimum
    assert vals[best] * (1 - cfg.train.early_stop_min_delta) <= min(vals.values())
    assert all(vals[k] * (1 - cfg.train.early_stop_min_delta) > vals[best] for k in vals if k < best)
    # the proposer load_stage1 returns is the best evaluation's: its val MSE is the logged minimum
    # (same program, same inputs: equal up to float32 summation order of one mean, ~1e-7 relative)
    np.testing.assert_allclose(final["val_trace_mse"], vals[best], rtol=1e-5)
