"""`ctjax demo` at its smallest size writes every artefact it promises, and they are consistent."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from ctjax.eval import tables


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    r = subprocess.run([sys.executable, "-m", "ctjax.cli", "demo", "--scale", "tiny", "--out", str(out), "--no-progress",
                        "--workers", "1"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out, r.stdout


@pytest.mark.slow
def test_demo_writes_every_artefact(demo_out):
    out, stdout = demo_out
    for rel in ("summary.json", "config.toml", "eval/table.md", "eval/table.json", "eval/bars_embodiments.png",
                "eval/bars_categories.png", "eval/closed_loop.json", "eval/closed_loop.md", "eval/eval.rrd",
                "data_viz/rgb.png", "data_viz/labels.png", "data_viz/depth.png", "data_viz/dataset.rrd",
                "runs/stage1/final_metrics.json", "runs/crosstracer/model/model.json",
                "runs/crosstracer/model/adapter.safetensors", "runs/crosstracer/model/tracer.safetensors",
                "runs/crosstracer/metrics.jsonl", "runs/crosstracer_goal_pose/model/adapter.safetensors"):
        p = out / rel
        assert p.is_file() and p.stat().st_size > 0, rel
    for png in out.glob("**/*.png"):
        im = cv2.imread(str(png))
        assert im is not None and im.size > 0 and im.std() > 0, png  # a real picture, not a blank
    assert list((out / "eval").glob("four_embodiments_*.png"))


@pytest.mark.slow
def test_demo_table_has_the_papers_rows_and_columns(demo_out):
    out, stdout = demo_out
    table = json.loads((out / "eval" / "table.json").read_text())
    methods = [row["method"] for row in table["rows"]] if "rows" in table else list(table["methods"])
    for m in tables.PAPER_METHODS[:4]:
        assert m in methods, (m, methods)
    assert tables.NO_WORDS in methods  # the rows of a `ctjax results` seed table (issue 27)
    assert "VL-Tracer w/o words" in (out / "eval" / "intervals.md").read_text()
    md = (out / "eval" / "table.md").read_text()
    for col in ("Total Score", "Bicycle", "Human", "Legged Robot", "Wheeled Robot", "Accessibility", "Visibility"):
        assert col in md
    assert "Total Score" in stdout  # the table is printed too
    cl = json.loads((out / "eval" / "closed_loop.json").read_text())
    for method in cl.values():
        for m in method.values():
            assert 0.0 <= m["SR"] <= 1.0 and 0.0 <= m["SPL"] <= m["SR"] + 1e-9


@pytest.mark.slow
def test_demo_model_reloads_and_predicts(demo_out):
    from ctjax.deploy import export
    from ctjax.deploy.inference import predict

    out, _ = demo_out
    model = export.load_model(out / "runs" / "crosstracer")
    img = (np.random.default_rng(0).uniform(0, 255, (64, 64, 3))).astype(np.uint8)
    res = predict(model, [img], ["go to the red car"], embodiments=["human", "bicycle"])
    t = np.asarray(res["trace"])
    assert t.shape == (1, 2, 8, 2) and np.all(np.isfinite(t))


@pytest.mark.slow
def test_goal_pose_row_has_its_own_adapter_trained_on_goal_conditioned_proposals(demo_out):
    """The "w/ goal pose" row's CE-Adapter saw goal-conditioned VL-Tracer traces in training (as the
    goal_pose ablation), not only the language-only ones of the main run."""
    from ctjax.config import load_config

    out, _ = demo_out
    main, goal = out / "runs" / "crosstracer", out / "runs" / "crosstracer_goal_pose"
    assert load_config(goal / "config.toml").tracer.use_goal_pose
    assert not load_config(main / "config.toml").tracer.use_goal_pose
    t_main, t_goal = np.load(main / "t_init.npz"), np.load(goal / "t_init.npz")
    assert t_main["t_init"].shape == t_goal["t_init"].shape
    assert not np.allclose(t_main["t_init"], t_goal["t_init"])  # different proposals: with vs without the goal pixel
    np.testing.assert_array_equal(t_main["source"], t_goal["source"])  # the same out-of-fold proposers made them


@pytest.mark.slow
def test_eval_goal_pose_run_must_be_a_run(tmp_path, demo_out, capsys):
    from ctjax.cli import main

    out, _ = demo_out
    rc = main(["eval", str(out / "runs" / "crosstracer"), "--goal-pose-run", str(tmp_path / "missing"),
               "--data", str(out / "data"), "--out", str(tmp_path / "ev"), "--no-progress"])
    assert rc == 2 and "--goal-pose-run" in capsys.readouterr().err
    assert not (tmp_path / "ev" / "table.md").exists()
