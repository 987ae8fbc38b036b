"""Experiment configs: the paper's values, inheritance, and errors that name the key and the file."""

from pathlib import Path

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
