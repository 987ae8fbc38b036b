"""Early stopping on a validation metric: the patience rule against a brute-force restatement, and fit()
stopping, checkpointing and staying stopped on resume."""

import json

import numpy as np
import pytest
from conftest import make_tiny_cfg
from test_train import _toy_data

from ctjax import checkpoint
from ctjax.training import stage2 as train
from ctjax.training import loop
from ctjax.config import ConfigError, from_dict, to_dict


def _first_stop_brute_force(values, patience):
    """With min_delta = 0 a value is 'bad' iff it is not below the minimum of all earlier values; stop at
    the first index whose last ``patience`` values are all bad."""
    bad = [i > 0 and values[i] >= min(values[:i]) for i in range(len(values))]
    for i in range(len(values)):
        if i + 1 >= patience and all(bad[i - patience + 1 : i + 1]):
            return i
    return None


@pytest.mark.parametrize("seed", range(20))
def test_patience_rule_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    values = list(np.round(rng.uniform(0, 1, 30) + np.linspace(0.5, 0, 30), 2))  # ties happen too
    patience = int(rng.integers(1, 5))
    es = loop.EarlyStopping(patience, 0.0, "val_trace")
    got = next((i for i, v in enumerate(values) if es.update(i, v)), None)
    assert got == _first_stop_brute_force(values, patience)


def test_min_delta_is_relative():
    es = loop.EarlyStopping(1, 0.1, "val_trace")
    assert not es.update(0, 1.0)
    assert es.update(1, 0.95)  # 5 % better: not enough for a 10 % min_delta
    es = loop.EarlyStopping(1, 0.1, "val_trace")
    es.update(0, 1.0)
    assert not es.update(1, 0.85) and es.best_step == 1


@pytest.mark.slow  # >= 10 s of the default tier on 2 cores (the tier's 5-minute budget)
def test_fit_stops_checkpoints_and_stays_stopped(tmp_path):
    # min_delta 10 (1000 %): no evaluation can improve on the first, so the run stops at the third.
    cfg = make_tiny_cfg(**{"train.steps": 40, "train.chunk_steps": 2, "train.eval_every": 2,
                           "train.ckpt_every": 10, "train.log_every": 2, "train.early_stop_patience": 2,
                           "train.early_stop_min_delta": 10.0})
    data = train.make_train_data(*_toy_data())
    val = train.make_train_data(*_toy_data(seed=1))
    state = train.fit(cfg, data, tmp_path / "run", val_data=val, progress=False)
    assert int(state.step) == 6
    assert checkpoint.latest_step(tmp_path / "run" / "ckpt") == 6
    rows = [json.loads(ln) for ln in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    stop = [r for r in rows if r.get("early_stop")]
    assert stop == [{"step": 6, "early_stop": True, "metric": "val_trace", "best": stop[0]["best"], "best_step": 2}]
    assert stop[0]["best"] == next(r["val_trace"] for r in rows if r["step"] == 2 and "val_trace" in r)
    again = train.fit(cfg, data, tmp_path / "run", val_data=val, progress=False)  # resume: nothing to do
    assert int(again.step) == 6
    assert len((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()) == len(rows)


def test_without_patience_the_run_goes_to_the_end(tmp_path):
    cfg = make_tiny_cfg(**{"train.steps": 6, "train.chunk_steps": 2, "train.eval_every": 2,
                           "train.early_stop_min_delta": 10.0})
    data = train.make_train_data(*_toy_data())
    state = train.fit(cfg, data, tmp_path / "run", val_data=train.make_train_data(*_toy_data(seed=1)),
                      progress=False)
    assert int(state.step) == 6


@pytest.mark.parametrize("key,value", [("early_stop_patience", -1), ("early_stop_min_delta", -0.1),
                                       ("early_stop_metric", "loss")])
def test_early_stop_fields_are_validated(key, value):
    raw = to_dict(make_tiny_cfg())
    raw["train"][key] = value
    with pytest.raises(ConfigError, match=f"train.{key}"):
        from_dict(raw)


def _leaves_equal(a, b):
    import jax

    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


@pytest.mark.slow
def test_best_params_are_those_of_the_run_stopped_at_the_best_step(tmp_path):
    # Oracle: the same run trained without early stopping for exactly best_step steps (bitwise on the CPU).
    over = {"train.steps": 40, "train.chunk_steps": 2, "train.eval_every": 2, "train.ckpt_every": 10,
            "train.log_every": 2, "train.early_stop_patience": 2, "train.early_stop_min_delta": 10.0}
    cfg = make_tiny_cfg(**over)
    data = train.make_train_data(*_toy_data())
    val = train.make_train_data(*_toy_data(seed=1))
    state = train.fit(cfg, data, tmp_path / "run", val_data=val, progress=False)
    params, best_step = train.model_params(cfg, tmp_path / "run", state)
    assert best_step == 2 and int(state.step) == 6  # min_delta 1000 %: the first evaluation stays the best
    alone = train.fit(make_tiny_cfg(**{**over, "train.steps": 2, "train.early_stop_patience": 0}), data,
                      tmp_path / "alone", progress=False)
    assert _leaves_equal(params, alone.params)
    assert not _leaves_equal(params, state.params)  # the last step's params are not the model
    # without restore_best the model is the last step's
    keep_last = make_tiny_cfg(**{**over, "train.early_stop_restore_best": False})
    last, none = train.model_params(keep_last, tmp_path / "run", state)
    assert none is None and _leaves_equal(last, state.params)
    # a fresh start (no resume) in the same directory drops the former run's best params
    train.fit(make_tiny_cfg(**{**over, "train.steps": 2, "train.early_stop_patience": 0}), data,
              tmp_path / "run", val_data=val, resume=False, progress=False)
    assert not (tmp_path / "run" / "best").exists() and train.best_params(cfg, tmp_path / "run") is None

