"""data.label_source: stage 2 trains on the CE-RRT* traces (paper) or on the grid-optimal traces, each with
its own status layer; checked against a direct restatement on an in-memory dataset."""

import numpy as np
import pytest
from conftest import make_tiny_cfg

from ctjax.training import stages as train_cli
from ctjax.config import ConfigError, from_dict, to_dict
from data_pipeline import rrt_star


class _MemoryDataset:
    """The two methods of data_pipeline.dataset.Dataset that stage-2 loading uses, over arrays."""

    def __init__(self, layers: dict, splits: dict):
        self.layers, self.splits = layers, splits

    def split_indices(self, split):
        return np.asarray(self.splits[split], np.int64)

    def arrays(self, names, split=None):
        idx = self.split_indices(split)
        return {n: self.layers[n][idx] for n in names}


def _dataset(cfg, m=12, seed=0):
    rng = np.random.default_rng(seed)
    e, n, s = len(cfg.data.embodiments), cfg.data.num_waypoints, cfg.data.image_size
    codes = np.array([rrt_star.OK, rrt_star.NO_PATH, rrt_star.START_SNAPPED, rrt_star.NO_FREE_SPACE, rrt_star.GOAL_SNAPPED])
    layers = {"rgb64": rng.integers(0, 255, (m, s, s, 3), dtype=np.uint8),
              "cost_maps": rng.uniform(0, 1, (m, e, s, s)).astype(np.float32),
              "ref_traces": rng.uniform(-1, 1, (m, e, n, 2)).astype(np.float32),
              "grid_traces": rng.uniform(-1, 1, (m, e, n, 2)).astype(np.float32),
              "label_status": rng.choice(codes, (m, e)).astype(np.int8),
              "grid_status": rng.choice(codes, (m, e)).astype(np.int8)}
    return _MemoryDataset(layers, {"train": np.arange(0, m, 2), "val": np.arange(1, m, 2)}), layers


@pytest.mark.parametrize("source,traces,status", [("rrt", "ref_traces", "label_status"),
                                                  ("grid", "grid_traces", "grid_status")])
def test_stage2_targets_come_from_the_configured_layers(source, traces, status):
    cfg = make_tiny_cfg(**{"data.label_source": source})
    ds, layers = _dataset(cfg)
    m = len(layers["rgb64"])
    t_init = np.zeros((m, cfg.data.num_waypoints, 2), np.float32)
    data = train_cli._stage2_data(cfg, ds, "train", t_init)
    idx = np.arange(0, m, 2)
    ok = ~np.isin(layers[status][idx], (rrt_star.NO_PATH, rrt_star.NO_FREE_SPACE))
    np.testing.assert_array_equal(np.asarray(data.pairs), np.argwhere(ok))
    got = np.asarray(data.ref_traces)[ok]
    np.testing.assert_array_equal(got, layers[traces][idx][ok])


def test_unknown_label_source_is_rejected_with_its_key():
    raw = to_dict(make_tiny_cfg())
    raw["data"]["label_source"] = "oracle"
    with pytest.raises(ConfigError, match="data.label_source"):
        from_dict(raw)
