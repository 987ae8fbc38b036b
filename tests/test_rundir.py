"""``ctjax.rundir``: the run directory's files read back what was written, in the format of the writers
before it (a hand-written file of that format is the oracle), and the T_init cache is replaced whole."""

import json

import numpy as np

from ctjax import rundir
from ctjax.config import ExperimentConfig, to_toml
from ctjax.rundir import RunDir


def test_files_have_the_bytes_of_before_and_read_back(tmp_path):
    run = RunDir.of(tmp_path)
    final = {"stage": 2, "name": "x", "val_trace": 0.125, "best_step": 4}
    run.write_final(final)
    assert (tmp_path / "final_metrics.json").read_text() == '{\n "stage": 2,\n "name": "x",\n "val_trace": 0.125,\n "best_step": 4\n}'
    assert run.read_final() == final
    record = {"oof": "none", "trained_on": [3, 1, 2], "train_fraction": 1.0, "train_subset_seed": 0}
    run.write_proposer(record)
    assert json.loads((tmp_path / "proposer.json").read_text()) == record
    assert run.read_proposer() == record
    cfg = ExperimentConfig()
    run.write_config(cfg)
    assert (tmp_path / "config.toml").read_text() == to_toml(cfg)
    assert run.read_config() == cfg
    assert (run.model, run.best, run.ckpt) == (tmp_path / "model", tmp_path / "best", tmp_path / "ckpt")


def test_absent_files_read_as_none(tmp_path):
    run = RunDir.of(tmp_path / "missing")
    assert run.read_final() is None and run.read_proposer() is None and not run.has_config()


def test_t_init_cache_round_trip_and_a_cache_without_source(tmp_path):
    t = np.arange(24, dtype=np.float32).reshape(3, 4, 2)
    src = np.array([-1, 0, 1], np.int64)
    run = RunDir.of(tmp_path)
    run.write_t_init(t, src)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t_init.npz"]  # the temporary file was renamed
    got_t, got_src = run.read_t_init()
    np.testing.assert_array_equal(got_t, t)
    np.testing.assert_array_equal(got_src, src)
    np.savez(tmp_path / "old.npz", t_init=t)  # a cache written before `source` existed
    old_t, old_src = rundir.read_t_init(tmp_path / "old.npz")
    np.testing.assert_array_equal(old_t, t)
    assert old_src is None
