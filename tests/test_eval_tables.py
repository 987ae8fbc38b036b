"""Benchmark tables, figures, the rerun recording and the synthetic benchmark runner (on a duck-typed
fake dataset), against hand computation and independently computed scores."""

from __future__ import annotations

import argparse
import json
import math

import cv2
import numpy as np
import pytest

from ctjax import conventions
from ctjax.commands import eval as eval_cmd
from ctjax.eval import benchmark as bm
from ctjax.eval import figures, navitrace as nt, tables
from ctjax.eval import report as report_mod

FREE, WALL = 8, 6
R = 48  # render resolution of the fake dataset


def _rows(scores, emb="Human", cats=("Visibility",)):
    return [nt.ScoredRow(str(i), emb, cats, s) for i, s in enumerate(scores)]


# ---------------------------------------------------------------- tables


def test_build_table_means_and_layout():
    results = {
        "A": _rows([10.0, 20.0], "Human", ("Accessibility",))
        + _rows([40.0], "Bicycle", ("Accessibility", "Visibility")),
        "B": _rows([math.nan, -5.0], "Wheeled Robot", ("Social Norms",)),
    }
    t = tables.build_table(results)
    assert t["columns"] == ["Total Score", "Bicycle", "Human", "Legged Robot", "Wheeled Robot", "Accessibility",
                            "Dynamic Obstacle", "Geometric Terrain", "Semantic Terrain", "Social Norms",
                            "Stationary Obstacle", "Visibility"]
    a, b = t["rows"]
    assert a["method"] == "A" and a["values"]["Total Score"] == pytest.approx(70 / 3)
    assert a["values"]["Human"] == 15.0 and a["values"]["Bicycle"] == 40.0
    assert a["values"]["Accessibility"] == pytest.approx(70 / 3) and a["values"]["Visibility"] == 40.0
    assert math.isnan(a["values"]["Legged Robot"])
    assert (b["count"], b["invalid"], b["values"]["Total Score"]) == (2, 1, -5.0)
    md = tables.to_markdown(t).splitlines()
    assert md[0].startswith("| Method | Total Score | Bicycle | Human |")
    assert md[2].split("|")[2].strip() == f"{70 / 3:.2f}" and "n/a" in md[2]
    back = tables.table_from_json(tables.to_json(t))
    assert back["rows"][0]["values"]["Human"] == 15.0 and math.isnan(back["rows"][0]["values"]["Legged Robot"])
    assert "NaN" not in tables.to_json(t)


def test_write_table_files(tmp_path):
    t = tables.build_table({"A": _rows([1.0, 2.0])})
    md, js = tables.write_table(t, tmp_path)
    assert md.read_text() == tables.to_markdown(t)
    assert json.loads(js.read_text())["rows"][0]["values"]["Total Score"] == 1.5


def test_closed_loop_markdown_layout():
    cl = {"CrossTracer": {"Wheeled Robot": {"SR": 0.65, "SPL": 0.59, "STT": 0.3, "trials": 20}}}
    md = tables.closed_loop_markdown(cl).splitlines()
    assert md[0] == "| Method | Wheeled Robot SR | Wheeled Robot SPL | Wheeled Robot STT |"
    assert md[2] == "| CrossTracer | 0.65 | 0.59 | 0.30 |" and len(md) == 3  # no outcomes given: no second table
    cl["CrossTracer"]["Wheeled Robot"]["outcomes"] = {"goal": 0.65, "collision": 0.25, "trace_end": 0.1, "timeout": 0.0}
    md = tables.closed_loop_markdown(cl).splitlines()
    assert md[4] == "| Method | Embodiment | goal | collision | trace_end |"  # outcomes that never happen are left out
    assert md[6] == "| CrossTracer | Wheeled Robot | 0.65 | 0.25 | 0.10 |"


# ---------------------------------------------------------------- figures


# bar charts and the four-embodiment figure: tests/test_figures.py


def test_write_rerun_recording(tmp_path):
    rng = np.random.default_rng(0)
    samples = [{
        "image": rng.integers(0, 255, (R, R, 3), dtype=np.uint8),
        "seg": np.full((R, R), FREE, np.uint8),
        "cost_maps": rng.random((4, 16, 16)).astype(np.float32),
        "predicted": {"CrossTracer": rng.random((4, 8, 2)) * R},
        "initial": rng.random((8, 2)) * R,
        "reference": rng.random((4, 8, 2)) * R,
        "scores": {"CrossTracer": [1.0, math.nan, 3.0, 4.0]},
        "sample_id": "7",
    } for _ in range(2)]
    p = figures.write_rerun(tmp_path / "eval.rrd", samples)
    assert p.stat().st_size > 1000 and p.read_bytes()[:3] == b"RRF"
    from rerun.chunk import RrdReader

    paths = {str(c.entity_path) for c in RrdReader(str(p)).stream()}
    assert {"/image", "/labels", "/cost/Wheeled_Robot", "/image/initial", "/image/reference/Human",
            "/image/predicted/CrossTracer/Legged_Robot", "/scores"} <= paths


# ---------------------------------------------------------------- the runner on a fake dataset


def fake_sample(i, rng, wall=False):
    seg = np.full((R, R), FREE, np.uint8)
    if wall:
        seg[20:24, :40] = WALL  # a wall with a gap on the right
    start, goal = np.array([R / 2, R - 1.5]), np.array([R / 2 + rng.uniform(-10, 10), 6.5])
    ref = np.stack([np.linspace(start, goal, 8)] * 4)  # straight traces, pixels
    ref[3, 1:-1, 0] += 3.0  # the bicycle's reference bends
    return {
        "index": np.int64(100 + i),
        "rgb": rng.integers(0, 255, (R, R, 3), dtype=np.uint8),
        "rgb64": np.zeros((64, 64, 3), np.uint8),
        "seg": seg,
        "seg64": cv2.resize(seg, (64, 64), interpolation=cv2.INTER_NEAREST),
        "start_px": start.astype(np.float32),
        "goal_px": goal.astype(np.float32),
        "instruction": "Go to the red car.",
        "categories": ["stationary_obstacle", "Visibility"],
        "ref_traces": conventions.px_to_xy(ref, R, R).astype(np.float32),
        "label_status": np.array([0, 0, 1, 0], np.int8),
    }


def test_pixel_conversion_convention():
    px = conventions.xy_to_px(np.array([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]), 256, 128)
    np.testing.assert_allclose(px, [[0, 0], [256, 128], [128, 64]])
    np.testing.assert_allclose(conventions.px_to_xy(px, 256, 128), [[-1, -1], [1, 1], [0, 0]])


def test_evaluate_methods_scores_against_independent_gt_pixels():
    rng = np.random.default_rng(0)
    ds = [fake_sample(i, rng) for i in range(5)]
    res = bm.evaluate_methods(ds, dict(bm.BUILTIN_METHODS), batch_size=2, grid_gt=False, progress=False)
    # embodiment 2 has label_status 1 ("no path") and no grid GT: skipped for every sample
    assert res.skipped == 5 and len(res.rows[bm.STRAIGHT]) == 15
    assert res.sample_ids == ["100", "101", "102", "103", "104"]
    # the planner reference is its own first GT: DTW = FDE = semantic = 0, score exactly 100
    assert all(r.score == pytest.approx(100.0) for r in res.rows[bm.PLANNER])
    # the calibration by hand: the vertical line (x = W/2, y from H down to H/2 in 8 steps) scored with the
    # official scorer on every scored pair, averaged
    vertical = np.stack([np.full(8, R / 2), np.linspace(R, R / 2, 8)], axis=-1)
    v_raw = [nt.raw_score(vertical, [(s["ref_traces"][e].astype(np.float64) + 1) / 2 * R], s["seg"], e)
             for s in ds for e in (0, 1, 3)]
    assert res.normaliser == pytest.approx(np.mean(v_raw), rel=1e-12)
    assert res.calibration["rows"] == 15 and res.calibration["kind"] == "calibrated"
    # the straight line scored by hand: GT pixels u = (x+1)/2*W of the normalised labels
    for r, off in zip(res.rows[bm.STRAIGHT], res.rows_official[bm.STRAIGHT]):
        s = ds[int(r.sample_id) - 100]
        e = nt.NAVITRACE_NAMES.index(r.embodiment)
        gt = (s["ref_traces"][e].astype(np.float64) + 1) / 2 * R
        start, goal = s["start_px"].astype(np.float64), s["goal_px"].astype(np.float64)
        pred = start + np.linspace(0, 1, 8)[:, None] * (goal - start)  # in float64, as straight_line does
        assert off.score == nt.score_sample(pred, [gt], s["seg"], e)  # the same computation: bitwise equal
        raw = nt.raw_score(pred, [gt], s["seg"], e)
        assert r.score == pytest.approx((res.normaliser - raw) / res.normaliser * 100, rel=1e-12, abs=1e-12)
        assert r.categories == ("Stationary Obstacle", "Visibility")
    assert res.predictions[bm.STRAIGHT].shape == (5, 4, 8, 2)
    assert bm.VERTICAL not in res.predictions and bm.VERTICAL not in res.raw  # calibration only
    t = res.table
    assert [row["method"] for row in t["rows"]] == [bm.STRAIGHT, bm.PLANNER]
    assert t["rows"][1]["values"]["Total Score"] == pytest.approx(100.0)
    assert t["rows"][0]["values"]["Bicycle"] < 100.0  # the bent bicycle reference is not a straight line
    assert t["columns"][:2] == ["Total Score", tables.OFFICIAL_TOTAL] and t["normaliser"]["value"] == res.normaliser


def test_grid_ground_truth_goes_around_a_wall():
    rng = np.random.default_rng(1)
    s = fake_sample(0, rng, wall=True)
    grid = bm.grid_reference_traces(s)
    assert grid.shape == (4, 8, 2) and np.isfinite(grid).all()
    px = conventions.xy_to_px(grid, R, R)
    for p, q in ((px[0, 0], s["start_px"]), (px[0, -1], s["goal_px"])):
        np.testing.assert_allclose(p, q, atol=1e-4)  # the labeler's grid planner keeps the exact start and goal
    # the path passes the wall (rows 20..23, columns < 40) through the gap on the right
    crossing = px[0][(px[0, :, 1] > 19) & (px[0, :, 1] < 25)]
    assert len(crossing) == 0 or (crossing[:, 0] >= 39).all()
    mid = np.interp(22.0, px[0, ::-1, 1], px[0, ::-1, 0])  # x where the polyline crosses the wall row
    assert mid >= 39.0
    # with the grid GT, the embodiment without a labeler path is scored too
    res = bm.evaluate_methods([s], {bm.STRAIGHT: bm.straight_line}, grid_gt=True, progress=False)
    assert res.skipped == 0 and len(res.rows[bm.STRAIGHT]) == 4


def test_score_resolution_scales_traces_and_upsamples_labels():
    rng = np.random.default_rng(6)
    s = fake_sample(0, rng, wall=True)
    res = bm.evaluate_methods([s], {bm.STRAIGHT: bm.straight_line}, grid_gt=False, score_resolution=96,
                               progress=False)
    mask96 = np.repeat(np.repeat(s["seg"], 2, axis=0), 2, axis=1)  # exact 2x nearest upsampling
    pred = np.linspace(s["start_px"], s["goal_px"], 8).astype(np.float64) * 2
    vertical = np.stack([np.full(8, 48.0), np.linspace(96, 48, 8)], axis=-1)  # calibrated at the scoring size
    gts = {e: (s["ref_traces"][e].astype(np.float64) + 1) / 2 * 96 for e in (0, 1, 3)}
    assert res.normaliser == pytest.approx(np.mean([nt.raw_score(vertical, [gts[e]], mask96, e) for e in gts]))
    assert res.calibration["score_resolution"] == [96, 96]
    for r in res.rows_official[bm.STRAIGHT]:
        e = nt.NAVITRACE_NAMES.index(r.embodiment)
        assert r.score == pytest.approx(nt.score_sample(pred, [gts[e]], mask96, e))
    np.testing.assert_allclose(res.predictions[bm.STRAIGHT][0, 0], pred / 2)  # kept at render pixels


def test_grid_ground_truth_on_cost_maps_uses_the_labelers_planner():
    pytest.importorskip("scipy")
    s = fake_sample(0, np.random.default_rng(5), wall=False)  # labels all free: only the cost map has the wall
    wall64 = fake_sample(0, np.random.default_rng(5), wall=True)["seg64"] == WALL
    s["cost_maps"] = np.stack([np.where(wall64, 1.5, 0.0)] * 4).astype(np.float32)  # C_obs = 1: the wall blocks
    px = conventions.xy_to_px(bm.grid_reference_traces(s), R, R)
    assert np.isfinite(px).all()
    assert np.interp(22.0, px[0, ::-1, 1], px[0, ::-1, 0]) >= 39.0  # through the gap


def test_embodiment_spread_separates_pairs_by_cost_map_difference():
    rng = np.random.default_rng(8)
    ds = []
    for i in range(2):
        s = fake_sample(i, rng)
        cm = np.zeros((4, 16, 16), np.float32)
        cm[3, :8] = 1.5  # only the bicycle's cost map differs
        s["cost_maps"] = cm
        ds.append(s)

    def aware(batch):  # moves the bicycle's trace by 3 px right, 4 px down
        t = bm.straight_line(batch)
        t[:, 3] += [3.0, 4.0]
        return t

    res = bm.evaluate_methods(ds, {"aware": aware, "blind": bm.straight_line}, grid_gt=False, progress=False)
    assert res.cost_differs.shape == (2, 4, 4) and res.cost_differs[0, 0, 3] and not res.cost_differs[0, 0, 1]
    a = bm.embodiment_spread(res.predictions["aware"], res.cost_differs)
    b = bm.embodiment_spread(res.predictions["blind"], res.cost_differs)
    assert (a["pairs_differing"], a["pairs_equal"]) == (2 * 3, 2 * 3)
    assert a["differing_cost"] == pytest.approx(5.0) and a["equal_cost"] == 0.0
    assert b["differing_cost"] == 0.0


def test_method_with_wrong_shape_is_named():
    ds = [fake_sample(0, np.random.default_rng(2))]
    with pytest.raises(ValueError, match="method 'bad'"):
        bm.evaluate_methods(ds, {"bad": lambda b: np.zeros((1, 8, 2))}, grid_gt=False, progress=False)


def test_load_model_methods_names_a_missing_model(tmp_path):
    with pytest.raises(FileNotFoundError, match="model.json"):  # a directory without a model
        bm.load_model_methods(tmp_path)
    with pytest.raises(FileNotFoundError, match="run"):
        bm.load_model_methods(tmp_path / "missing")


def test_methods_from_model_maps_the_paper_rows():
    calls = []

    def fake_predict(model, images, instructions, goal_px=None, embodiments=None):
        calls.append(goal_px is not None)
        b, k = len(images), len(embodiments)
        base = np.arange(b, dtype=float)[:, None, None, None] + np.zeros((b, k, 8, 2))
        emb = np.array([["human", "legged", "wheeled", "bicycle"].index(e) for e in embodiments], float)
        trace = base + emb[None, :, None, None] * 10 + (100.0 if goal_px is not None else 0.0)
        return {"trace_px": trace, "t_init_px": base[:, 0] - 1.0}

    class Model:
        proposer = "vl_tracer"

    ds = [fake_sample(i, np.random.default_rng(7)) for i in range(3)]
    methods = bm.methods_from_model(Model(), predict_fn=fake_predict)
    assert list(methods) == list(tables.MODEL_METHODS)
    batch = bm.collate(ds)
    vl, ct, vlg, goal = (methods[m](batch) for m in tables.MODEL_METHODS)  # paper order
    assert calls == [False, True]  # the language-only rows share one call per batch, the goal rows another
    np.testing.assert_array_equal(ct[2, 3], np.full((8, 2), 2 + 30))  # sample 2, bicycle
    np.testing.assert_array_equal(vl[1], np.full((4, 8, 2), 1 - 1.0))  # one trace for every embodiment
    np.testing.assert_array_equal(goal[0, 1], np.full((8, 2), 110.0))
    np.testing.assert_array_equal(vlg, vl)  # the fake's t_init ignores the goal
    Model.proposer = "straight"
    assert list(bm.methods_from_model(Model(), predict_fn=fake_predict)) == [tables.CROSSTRACER_GOAL]


def test_cli_writes_tables_figures_and_recording(tmp_path, monkeypatch, capsys):
    rng = np.random.default_rng(4)
    ds = [fake_sample(i, rng) for i in range(3)]
    monkeypatch.setattr(bm, "open_split", lambda data, split: ds)
    parser = argparse.ArgumentParser()
    eval_cmd.add_arguments(parser)
    args = parser.parse_args(["--data", str(tmp_path), "--baselines-only", "--out", str(tmp_path / "o"),
                              "--no-progress", "--rerun", "2"])
    assert eval_cmd.run(args) == 0
    out = tmp_path / "o"
    for f in ("table.md", "table.json", "bars_embodiments.png", "bars_categories.png",
              "four_embodiments_vertical_centre_line.png", "report.json", "eval.rrd"):
        assert (out / f).stat().st_size > 0, f
    printed = capsys.readouterr().out
    for m in (bm.VERTICAL, bm.CONSTANT, bm.STRAIGHT, bm.PLANNER):
        assert f"| {m} |" in printed, m
    t = tables.table_from_json((out / "table.json").read_text())
    assert [r["method"] for r in t["rows"]] == [bm.VERTICAL, bm.CONSTANT, bm.STRAIGHT, bm.PLANNER]
    assert t["rows"][-1]["values"]["Total Score"] == pytest.approx(100.0)
    assert t["rows"][0]["values"]["Total Score"] == pytest.approx(0.0, abs=1e-9)  # the calibration line
    rep = report_mod.load(out / "report.json")
    assert rep.normaliser == t["normaliser"]["value"] and rep.methods == [r["method"] for r in t["rows"]]
    np.testing.assert_allclose(rep.scores(bm.STRAIGHT)[rep.has_gt],
                               [r.score for r in rep.rows[bm.STRAIGHT]])
    assert "calibrated" in (out / "table.md").read_text()
    # the constant trace may not come from the evaluated split
    args = parser.parse_args(["--data", str(tmp_path), "--baselines-only", "--out", str(out), "--train-split", "test"])
    assert eval_cmd.run(args) == 2
    # without --baselines-only, RUN is required
    args = parser.parse_args(["--data", str(tmp_path), "--out", str(out)])
    assert eval_cmd.run(args) == 2
    # the closed loop needs the camera and the top-down map: a clear error naming the field
    args = parser.parse_args(["--data", str(tmp_path), "--baselines-only", "--out", str(out), "--no-progress",
                              "--rerun", "0", "--closed-loop"])
    capsys.readouterr()
    assert eval_cmd.run(args) == 2
    assert "cam_K" in capsys.readouterr().err
