"""Experiment configs: the paper's values, inheritance, and errors that name the key and the file."""

from pathlib import Path

import numpy as np
import pytest

from ctjax.config import ConfigError, ExperimentConfig, load_config, to_toml

ROOT = Path(__file__).resolve().parents[1]


def test_paper_toml_holds_the_papers_values():
    cfg = load_config(ROOT / "experiments" / "paper.toml")
    assert cfg.data.image_size == 64 and cfg.data.num_waypoints == 8
    assert cfg.optim.lr == 1e-4 and cfg.train.batch_size == 64
    assert (cfg.loss.trace, cfg.loss.trav, cfg.loss.cost, cfg.loss.smooth) == (1.0, 1.0, 1.0, 0.05)
    assert cfg.tracer.p_drop == 0.3 and cfg.tracer.lambda_smooth == 0.01
    assert cfg.data.embodiments == ("human", "legged", "wheeled", "bicycle")


def test_base_inheritance_overrides_only_given_keys(tmp_path):
    (tmp_path / "paper.toml").write_text((ROOT / "experiments" / "paper.toml").read_text())
    (tmp_path / "abl.toml").write_text('base = "paper.toml"\nname = "abl"\n[loss]\ntrav = 0.0\n')
    base = load_config(tmp_path / "paper.toml")
    cfg = load_config(tmp_path / "abl.toml")
    assert cfg.loss.trav == 0.0 and cfg.name == "abl"
    assert cfg.loss.cost == base.loss.cost and cfg.adapter == base.adapter


def test_roundtrip_through_toml(tmp_path):
    cfg = load_config(ROOT / "experiments" / "paper.toml")
    (tmp_path / "r.toml").write_text(to_toml(cfg))
    assert load_config(tmp_path / "r.toml") == cfg


@pytest.mark.parametrize(
    "body, needle",
    [
        ("[loss]\ntravv = 1.0\n", "loss.travv"),
        ("[adapter]\nd_model = 1.5\n", "adapter.d_model"),
        ("[adapter]\nfilm = 1\n", "adapter.film"),
        ("[data]\nembodiments = 'human'\n", "data.embodiments"),
        ("bogus = 3\n", "bogus"),
        ("[loss]\nsensitivity = 'nope'\n", "loss.sensitivity"),
    ],
)
def test_errors_name_key_and_file(tmp_path, body, needle):
    (tmp_path / "paper.toml").write_text((ROOT / "experiments" / "paper.toml").read_text())
    p = tmp_path / "bad.toml"
    p.write_text('base = "paper.toml"\n' + body)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert needle in str(e.value) and "bad.toml" in str(e.value)


def test_config_is_hashable_and_static():
    a, b = ExperimentConfig(), ExperimentConfig()
    assert hash(a) == hash(b) and a == b


def test_hash_is_cached_and_keeps_equality_semantics():
    """The hash is computed once per instance (the TOML is rendered once), equal configs hash equal, a
    replaced field gives a new object with its own hash, and the cache survives pickling and copying."""
    import copy
    import pickle

    from ctjax import config
    from ctjax.config import replace

    cfg = load_config(ROOT / "experiments" / "paper.toml")
    calls = []
    render = config._render_toml

    def counting(c):
        calls.append(c)
        return render(c)

    config._render_toml = counting
    try:
        h = hash(cfg)
        assert [hash(cfg) for _ in range(5)] == [h] * 5 and to_toml(cfg) == render(cfg)
        assert len(calls) == 1  # one rendering for six hashes and a to_toml
        same = load_config(ROOT / "experiments" / "paper.toml")
        assert same is not cfg and same == cfg and hash(same) == h
        other = replace(cfg, **{"optim.lr": 3e-4})
        assert other != cfg and hash(other) != h and other.optim.lr == 3e-4 and cfg.optim.lr == 1e-4
        back = replace(other, **{"optim.lr": 1e-4})
        assert back == cfg and hash(back) == h
        for c in (pickle.loads(pickle.dumps(cfg)), copy.copy(cfg), copy.deepcopy(cfg)):
            assert c == cfg and hash(c) == h and to_toml(c) == to_toml(cfg)
        # the cache is no field: it is invisible to asdict / fields, and a config with sweep params hashes
        assert "_hash" not in config.to_dict(cfg) and "_toml" not in config.to_dict(cfg)
        sw = replace(cfg, **{"sweep.params": {"lr": [1e-4, 3e-4]}})
        assert hash(sw) != h and {cfg: 1, sw: 2}[replace(cfg, **{"sweep.params": {"lr": [1e-4, 3e-4]}})] == 2
    finally:
        config._render_toml = render


def test_hash_is_the_same_in_another_process():
    """The digest does not depend on the interpreter's hash seed (a pickled config's cached hash is valid)."""
    import os
    import subprocess
    import sys

    code = "from ctjax.config import ExperimentConfig; print(hash(ExperimentConfig()))"
    outs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT,
                           env={**os.environ, "PYTHONHASHSEED": seed}).stdout.strip() for seed in ("1", "2")}
    assert outs == {str(hash(ExperimentConfig()))}


@pytest.mark.parametrize("key, value", [
    ("optim.lr", -1.0), ("optim.lr", 0.0), ("optim.lr", float("nan")), ("tracer.lr", float("inf")),
    ("train.steps", 0), ("train.steps", -5), ("tracer.steps", 0), ("train.batch_size", 0),
    ("tracer.batch_size", 0), ("train.ckpt_every", 0), ("train.log_every", 0), ("train.eval_every", 0),
    ("train.chunk_steps", 0), ("train.keep_checkpoints", 0), ("optim.warmup_steps", -1),
    ("data.embodiments", ("human", "tank")), ("data.embodiments", ()), ("data.embodiments", ("human", "human")),
])
def test_validate_refuses_bad_values_set_in_code(key, value):
    """The same checks as load_config for a config changed in code (e.g. a CLI override through replace)."""
    from ctjax.config import replace, validate

    cfg = ExperimentConfig()
    assert validate(cfg) is cfg
    with pytest.raises(ConfigError, match=f"--override: key '{key}'"):
        validate(replace(cfg, **{key: value}), "--override")


class _DS:
    """A stand-in for data_pipeline.dataset.Dataset: a manifest and the arrays of shard 0."""

    def __init__(self, train_res=64, e=4, names=None, cost_res=64):
        self.root = "DS"
        self.manifest = {"train_resolution": train_res, "shards": [{"name": "shard-00000"}]}
        if names is not None:
            self.manifest["layer_attrs"] = {"labels": {"embodiments": names}}
        self._a = {"cost_maps": np.zeros((2, e, cost_res, cost_res), np.float32)}

    def shard_arrays(self, k):
        return self._a


def test_check_data_compares_image_size_and_the_labels_embodiment_axis():
    from ctjax.config import check_data, replace

    cfg = ExperimentConfig()
    check_data(cfg, _DS())
    check_data(cfg, _DS(names=["human", "legged", "wheeled", "bicycle"]))
    with pytest.raises(ConfigError, match="data.image_size' = 64, but the dataset DS holds 32x32"):
        check_data(cfg, _DS(train_res=32))
    with pytest.raises(ConfigError, match="32x32 cost maps"):
        check_data(cfg, _DS(cost_res=32))
    with pytest.raises(ConfigError, match=r"data.embodiments' = \['human', 'legged'\]"):
        check_data(replace(cfg, **{"data.embodiments": ("human", "legged")}), _DS())
    with pytest.raises(ConfigError, match="in this order"):
        check_data(replace(cfg, **{"data.embodiments": ("legged", "human", "wheeled", "bicycle")}), _DS())
    two = replace(cfg, **{"data.embodiments": ("human", "wheeled")})
    check_data(two, _DS(e=2, names=["human", "wheeled"]))  # labels made for these two, in this order
    check_data(two, _DS(train_res=64, e=4), labels=False)  # stage 1 reads no labels of embodiments


def test_swept_learning_rates_obey_the_fields_rule():
    from ctjax.config import replace, validate

    cfg = ExperimentConfig()
    validate(replace(cfg, **{"sweep.params": {"lr": [1e-4, 3e-4], "seed": [0, 1]}}))
    for params in ({"lr": [-1.0, 1e-3]}, {"optim.lr": [0.0]}, {"delta_max": [float("nan")]}):
        with pytest.raises(ConfigError, match="sweep.params"):
            validate(replace(cfg, **{"sweep.params": params}))
