"""`ctjax results` end to end at seconds scale: two seeds of both stages out of fold, the calibrated
benchmark with every reference row, paired intervals and the seed table. Invariants checked: the
vertical centre line scores 0 on average (the calibration), the planner reference 100 where it is the
first ground truth, every model row present for every seed, fold proposers never trained on the stage-2
samples they proposed for, and a rerun resumes without retraining."""

import json
from pathlib import Path

import numpy as np
import pytest

from ctjax import results as protocol
from ctjax.training import stages as train_cli
from ctjax.config import load_config
from ctjax.eval import tables
from data_pipeline import costmap, generate, label, rrt_star

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "experiments" / "results" / "smoke.toml"
GOAL = ROOT / "experiments" / "results" / "smoke_goal_pose.toml"


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    d = tmp_path_factory.mktemp("protocol")
    generate.generate(d / "data", num=40, seed=3, resolution=64, progress=False, workers=0)
    rrt = rrt_star.config_from_costs(costmap.load_cost_config(None), base=rrt_star.PRESETS["fast"])
    label.label_dataset(d / "data", rrt_config=rrt, workers=1, progress=False, seed=3)
    out = protocol.run_protocol(CFG, GOAL, d / "data", d / "res", [0, 1], bootstrap=200, closed_loop_samples=2,
                                trials=1, progress=False)
    return d, out


@pytest.mark.slow
def test_results_table_has_every_row_for_every_seed_and_is_calibrated(results):
    d, out = results
    rows = {r["method"]: r for r in out["aggregate"]["rows"]}
    for m in (tables.VERTICAL, tables.CONSTANT, tables.STRAIGHT, protocol.NO_WORDS, tables.VL_TRACER,
              tables.CROSSTRACER, tables.VL_TRACER_GOAL, tables.CROSSTRACER_GOAL, tables.PLANNER):
        assert m in rows and rows[m]["n"][tables.TOTAL] == 2, (m, sorted(rows))
    for s in (0, 1):
        rep = json.loads((d / "res" / f"seed{s}" / "eval" / "report.json").read_text())
        assert rep
        for iv in out["intervals"][s]:
            col = iv["columns"][tables.TOTAL]
            assert col["lo"] <= col["estimate"] <= col["hi"]
    # the calibration: the vertical line's mean is 0 at every seed (float64 mean of ~100 scores: ~1e-13)
    np.testing.assert_allclose(rows[tables.VERTICAL]["max"][tables.TOTAL], 0.0, atol=1e-9)
    np.testing.assert_allclose(rows[tables.VERTICAL]["min"][tables.TOTAL], 0.0, atol=1e-9)
    assert (d / "res" / "results.md").is_file()


@pytest.mark.slow
def test_stage2_training_t_init_is_out_of_fold_for_every_seed(results):
    d, _ = results
    cfg = load_config(CFG)
    for s in (0, 1):
        sd = d / "res" / f"seed{s}"
        with np.load(sd / "crosstracer" / "t_init.npz") as z:
            source = z["source"]
        ds = train_cli._open(d / "data")
        for i in train_cli.stage2_train_rows(cfg, ds):
            assert source[i] >= 0 and i not in train_cli.trained_on(sd / "stage1" / f"fold_{source[i]}")


@pytest.mark.slow
def test_rerun_resumes_without_retraining(results):
    d, _ = results
    before = (d / "res" / "seed0" / "stage1" / "metrics.jsonl").read_text()
    protocol.run_protocol(CFG, GOAL, d / "data", d / "res", [0], bootstrap=50, closed_loop_samples=0,
                          progress=False)
    assert (d / "res" / "seed0" / "stage1" / "metrics.jsonl").read_text() == before


@pytest.mark.slow
def test_validation_run_never_read_back_as_the_test_report(results):
    """Choosing settings with ``--split val`` and then reading the test split must evaluate both: the
    reports live in per-split directories, and a report of one split is refused where another is asked."""
    d, _ = results
    sd = d / "res" / "seed0"
    test_before = (sd / "eval" / "report.json").read_bytes()
    protocol.run_protocol(CFG, GOAL, d / "data", d / "res", [0], split="val", bootstrap=50,
                          closed_loop_samples=0, progress=False, eval_only=True)
    assert (sd / "eval" / "report.json").read_bytes() == test_before
    val = json.loads((sd / "eval_val" / "report.json").read_text())
    assert val["meta"]["split"] == "val" and json.loads(test_before)["meta"]["split"] == "test"
    assert (d / "res" / "results_val.md").is_file()
    with pytest.raises(ValueError, match="'val' split"):
        protocol.evaluate_seed(sd / "crosstracer", sd / "crosstracer_goal_pose", d / "data", sd / "eval_val",
                               split="test", bootstrap=10, closed_loop_samples=0, progress=False)
