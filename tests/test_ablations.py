"""Ablation configs differ from paper.toml in exactly their field; ``ctjax ablate`` trains each and tables it."""

import dataclasses
import json
import os
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import make_tiny_cfg
from ctjax import checkpoint
from ctjax.training import ablate, sweep, stage2 as train
from ctjax.config import load_config

jax.config.update("jax_compilation_cache_dir", os.environ.get("CTJAX_JAX_CACHE", "/tmp/ctjax-jax-cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

ROOT = Path(__file__).resolve().parents[1]
ABL = ROOT / "experiments" / "ablations"
EXPECTED = {
    "no_adapter": {"use_adapter": False},
    "no_trav": {"loss.trav": 0.0},
    "no_cost": {"loss.cost": 0.0},
    "no_smooth": {"loss.smooth": 0.0},
    "no_film": {"adapter.film": False},
    "no_robot_token": {"adapter.robot_token": False},
    "sensitivity_uncertainty": {"loss.sensitivity": "uncertainty"},
    "sensitivity_normalized": {"loss.sensitivity": "normalized"},
    "goal_pose": {"tracer.use_goal_pose": True},
    "embodiment_agnostic": {"adapter.embodiment_agnostic": True},
    "grid_labels": {"data.label_source": "grid"},
}


def _flat(cfg):
    d = dataclasses.asdict(cfg)
    out = {k: v for k, v in d.items() if not isinstance(v, dict)}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update({f"{k}.{kk}": vv for kk, vv in v.items()})
    return out


def test_every_ablation_differs_from_paper_in_exactly_its_field():
    paper = _flat(load_config(ROOT / "experiments" / "paper.toml"))
    assert paper["loss.sensitivity"] == "paper"  # the literal form is the reference row
    files = {f.stem: f for f in ABL.glob("*.toml")}
    assert set(files) == set(EXPECTED)
    for stem, want in EXPECTED.items():
        raw = tomllib.loads(files[stem].read_text())
        assert raw["base"] == "../paper.toml", stem
        cfg = _flat(load_config(files[stem]))
        diff = {k: cfg[k] for k in cfg if cfg[k] != paper[k] and k not in ("name", "description")}
        assert diff == want, stem
        assert cfg["name"] == stem and cfg["description"]


TINY_SETS = ["data.image_size=32", "adapter.stage_channels=[8, 16]", "adapter.blocks_per_stage=[1, 1]",
             "adapter.stem_channels=8", "adapter.groups=4", "adapter.d_model=32", "adapter.num_layers=1",
             "adapter.num_heads=4", "adapter.num_cross_layers=1", "adapter.mlp_ratio=2",
             "adapter.decoder_channels=8", "train.batch_size=8", "train.steps=10", "train.chunk_steps=10",
             "train.ckpt_every=10", "train.log_every=5", "train.eval_every=10"]


@pytest.mark.slow
def test_ablate_trains_each_config_and_writes_one_table(tmp_path):
    abl = tmp_path / "ablations"
    abl.mkdir()
    for stem in ("no_adapter", "no_smooth"):
        text = (ABL / f"{stem}.toml").read_text().replace('"../paper.toml"', json.dumps(str(ROOT / "experiments" / "paper.toml")))
        (abl / f"{stem}.toml").write_text(text)
    out = tmp_path / "out"
    rows = ablate.run_ablations(abl, out, data_dir="synthetic", sets=TINY_SETS, progress=False)
    by = {r["name"]: r for r in rows}
    assert list(by) == ["paper", "no_adapter", "no_smooth"]
    assert by["paper"]["changes"] == "(baseline)" and by["no_smooth"]["changes"] == "loss.smooth=0.0"
    table = json.loads((out / "ablations.json").read_text())["rows"]
    assert table == rows
    md = (out / "ablations.md").read_text()
    assert all(f"| {n} |" in md for n in by)

    # oracle for "without CE-Adapter": the error of T_init itself, computed here with numpy
    cfg = make_tiny_cfg()
    val = sweep.synthetic_data(cfg, 16, 1)
    pairs = np.asarray(val.pairs)
    t = np.asarray(val.t_init)[pairs[:, 0]]
    ref = np.asarray(val.ref_traces)[pairs[:, 0], pairs[:, 1]]
    np.testing.assert_allclose(by["no_adapter"]["val_trace"], np.mean(np.sum((t - ref) ** 2, -1)), rtol=1e-5)
    assert not (out / "no_adapter" / "ckpt").exists()  # nothing trained

    # trained rows: the metrics are those of the run's own final checkpoint, trained with its own config
    for name, smooth in (("paper", 0.05), ("no_smooth", 0.0)):
        text = (out / name / "config.toml").read_text()
        assert f"smooth = {smooth}" in text and "image_size = 32" in text
        template = train.init_state(make_tiny_cfg(), jax.random.key(0))
        state, meta = checkpoint.restore(out / name / "ckpt", template)
        assert int(state.step) == 10 and meta["metadata"]["config"] == text
        hp = train.hparams_from_config(make_tiny_cfg(**{"loss.smooth": smooth}))
        ev = train.make_eval(make_tiny_cfg())(state.params, hp, val)
        np.testing.assert_allclose(by[name]["val_trace"], ev["trace"], rtol=1e-5)
        assert by[name]["val_trace"] < by["no_adapter"]["val_trace"] * 10  # finite, sane
    # the weight took effect: the two trained runs differ
    assert by["paper"]["val_smooth"] != by["no_smooth"]["val_smooth"]
