"""The calibrated benchmark (issue 22): the vertical centre line scores 0 on average, a ground-truth trace
100, the official column matches the reproduced official scorer, reference rows (the constant trace from
the TRAINING split only), an extensible method set, and the report's JSON round trip."""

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
from ctjax.eval import navitrace as nt, tables
from ctjax.eval import report as report_mod
from data_pipeline import dataset as D

FREE, WALL, ROAD = 8, 6, 13
R = 40  # render resolution of the fake split


def fake_split(n, seed, *, offset=0):
    """Scenes with a wall (gap at the right) or a road band, goals spread over the image, labels that bend
    per embodiment, the wheeled robot without a path in every third scene."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        seg = np.full((R, R), FREE, np.uint8)
        if i % 2:
            seg[15:18, : R - 8] = WALL
        else:
            seg[:, int(rng.integers(5, 30)):][:, :6] = ROAD
        start = np.array([R / 2, R - 0.5])
        goal = np.array([rng.uniform(4, R - 4), rng.uniform(3, 12)])
        ref = np.stack([np.linspace(start, goal, 8)] * 4)
        ref[:, 1:-1, 0] += rng.uniform(-4, 4, (4, 1))  # each embodiment's label bends its own way
        status = np.array([0, 0, 1 if i % 3 == 0 else 0, 0], np.int8)
        out.append({
            "index": np.int64(offset + i), "rgb": rng.integers(0, 255, (R, R, 3), dtype=np.uint8), "seg": seg,
            "seg64": cv2.resize(seg, (64, 64), interpolation=cv2.INTER_NEAREST),
            "start_px": start.astype(np.float32), "goal_px": goal.astype(np.float32), "instruction": "Go.",
            "categories": [["Visibility"], ["social_norms", "Accessibility"]][i % 2],
            "ref_traces": conventions.px_to_xy(ref, R, R).astype(np.float32), "label_status": status,
        })
    return out


def gt_list(s, e, size):
    """The sample's GTs at ``size`` px computed here (labeler trace unless "no path"), as the issue states."""
    if int(s["label_status"][e]) == 1:
        return []
    return [(s["ref_traces"][e].astype(np.float64) + 1) / 2 * size]


def upsampled(seg, size):
    idx = ((np.arange(size) + 0.5) * seg.shape[0] / size).astype(np.int64)
    return seg[idx][:, idx]


# ---------------------------------------------------------------- calibration


def test_vertical_line_scores_zero_on_average_and_a_ground_truth_trace_100():
    split, train = fake_split(7, 0), fake_split(5, 1, offset=100)
    S = 80  # scoring resolution != render resolution
    rep = bm.evaluate(split, {"label": bm.planner_reference}, train_split=train, grid_gt=False,
                       score_resolution=S, batch_size=3, progress=False)
    values = {r["method"]: r["values"] for r in rep.table["rows"]}
    # the normaliser recomputed here: the vertical line x = S/2, y = S .. S/2 in 8 steps, official raw
    # score against the labels, mean over the scored pairs
    vertical = np.stack([np.full(8, S / 2), np.linspace(S, S / 2, 8)], axis=-1)
    raws = [nt.raw_score(vertical, gt_list(s, e, S), upsampled(s["seg"], S), e)
            for s in split for e in range(4) if gt_list(s, e, S)]
    assert rep.normaliser == pytest.approx(np.mean(raws), rel=1e-12)
    assert rep.calibration == {"kind": "calibrated", "method": bm.VERTICAL, "rows": len(raws),
                               "score_resolution": [S, S]}
    # vertical line: 0 on average (up to float rounding of a mean of ~20 terms of size ~100)
    assert values[bm.VERTICAL][tables.TOTAL] == pytest.approx(0.0, abs=1e-10)
    assert np.nanmean(rep.scores(bm.VERTICAL)[rep.has_gt]) == pytest.approx(0.0, abs=1e-10)
    assert rep.scores(bm.VERTICAL)[rep.has_gt].std() > 1.0  # per pair it is not 0: only the mean is
    # a ground-truth trace scores exactly 100 on every pair (DTW = FDE = semantic = 0)
    for m in ("label", bm.PLANNER):
        np.testing.assert_array_equal(rep.scores(m)[rep.has_gt], 100.0)
    # the official column: the reproduced official scorer's mean, row by row
    for m in rep.methods:
        pred = rep.predictions[m] * (S / R)
        official = [nt.score_sample(pred[i, e], gt_list(s, e, S), upsampled(s["seg"], S), e)
                    for i, s in enumerate(split) for e in range(4) if gt_list(s, e, S)]
        assert values[m][tables.OFFICIAL_TOTAL] == pytest.approx(np.mean(official), rel=1e-12, abs=1e-12), m
        # and the calibrated score is the same raw error under the other normaliser
        calibrated = 100 - (100 - np.asarray(official)) * nt.MAX_RAW / rep.normaliser
        np.testing.assert_allclose(rep.scores(m)[rep.has_gt], calibrated, rtol=1e-9, atol=1e-9)
    assert values[bm.STRAIGHT][tables.TOTAL] > values[bm.VERTICAL][tables.TOTAL]  # knows the goal
    md = tables.to_markdown(rep.table)
    assert f"normaliser {rep.normaliser:.2f}" in md and "3234.75" in md


def test_fixed_normaliser_gives_the_official_scores():
    split = fake_split(3, 2)
    rep = bm.evaluate_methods(split, {bm.STRAIGHT: bm.straight_line}, grid_gt=False, normaliser=nt.MAX_RAW,
                               progress=False)
    assert rep.calibration["kind"] == "fixed"
    np.testing.assert_array_equal(rep.scores(bm.STRAIGHT), rep.scores(bm.STRAIGHT, official=True))
    with pytest.raises(ValueError, match="normaliser"):
        bm.evaluate_methods(split, {bm.STRAIGHT: bm.straight_line}, grid_gt=False, normaliser=-1.0,
                             progress=False)


# ---------------------------------------------------------------- reference rows


def test_constant_trace_is_the_mean_of_the_training_labels_only():
    train, test = fake_split(6, 3, offset=50), fake_split(4, 4)
    ref = np.stack([s["ref_traces"] for s in train]).astype(np.float64)
    ok = np.stack([s["label_status"] for s in train]) != 1
    want = np.stack([ref[ok[:, e], e].mean(axis=0) for e in range(4)])
    np.testing.assert_allclose(bm.train_mean_traces(train), want, rtol=1e-12)
    method = bm.constant_trace(bm.train_mean_traces(train))
    batch = bm.collate(test)
    out = method(batch)
    assert out.shape == (4, 4, 8, 2)
    np.testing.assert_allclose(out[2], conventions.xy_to_px(want, R, R))  # the same for every sample
    for s in test:  # the test split's labels do not move it
        s["ref_traces"] = s["ref_traces"] * 0.5
    np.testing.assert_array_equal(method(bm.collate(test)), out)
    with pytest.raises(ValueError, match="TRAINING"):
        bm.evaluate(test, train_split=test, progress=False)
    # an embodiment without any training label gets the mean over every embodiment's labels
    for s in train:
        s["label_status"] = np.array([0, 0, 1, 0], np.int8)
    got = bm.train_mean_traces(train)
    np.testing.assert_allclose(got[2], ref[:, [0, 1, 3]].reshape(-1, 8, 2).mean(axis=0), rtol=1e-12)
    for s in train:
        s["label_status"] = np.ones(4, np.int8)
    with pytest.raises(ValueError, match="no labelled trace"):
        bm.train_mean_traces(train, name="--train-split train")


def test_train_mean_reads_a_dataset_split_in_bulk_with_the_same_result():
    samples = fake_split(5, 5)

    class FakeDataset:  # the data_pipeline.dataset.Dataset surface used: arrays() and [i]
        def __len__(self):
            return len(samples)

        def __getitem__(self, i):
            return samples[i]

        def arrays(self, names, split=None):
            return {n: np.stack([s[n] for s in samples]) for n in names}

    view = bm.SplitView(FakeDataset(), [4, 1, 3])
    np.testing.assert_allclose(bm.train_mean_traces(view), bm.train_mean_traces([samples[i] for i in (4, 1, 3)]),
                               rtol=1e-12)


def test_rows_follow_the_paper_order_and_any_method_can_be_added():
    split, train = fake_split(3, 6), fake_split(3, 7, offset=10)

    def shifted(batch):  # any callable of the batch contract is a method
        return bm.straight_line(batch) + 1.0

    methods = {"my method": shifted, tables.CROSSTRACER: bm.straight_line, tables.VL_TRACER: bm.vertical_line}
    rep = bm.evaluate(split, methods, train_split=train, grid_gt=False, progress=False)
    assert rep.methods == [tables.VERTICAL, tables.CONSTANT, tables.STRAIGHT, tables.VL_TRACER, tables.CROSSTRACER,
                           "my method", tables.PLANNER]
    assert [r["method"] for r in rep.table["rows"]] == rep.methods
    np.testing.assert_array_equal(rep.raw[tables.VL_TRACER], rep.raw[tables.VERTICAL])  # same traces, same scores
    no_ref = bm.evaluate(split, {"my method": shifted}, references=False, planner=False, grid_gt=False,
                          progress=False)
    assert no_ref.methods == ["my method"] and no_ref.normaliser == rep.normaliser  # calibrated all the same
    without_train = bm.evaluate(split, grid_gt=False, progress=False)
    assert tables.CONSTANT not in without_train.methods and without_train.meta["notes"]


# ---------------------------------------------------------------- report file


def test_report_round_trips_through_json_and_refuses_other_files(tmp_path):
    split = fake_split(4, 8)

    def sometimes_invalid(batch):
        t = bm.straight_line(batch)
        t[0, 1] = np.nan  # sample 0, legged: an invalid prediction
        return t

    rep = bm.evaluate(split, {"flaky": sometimes_invalid}, grid_gt=False, progress=False, meta={"seed": 3})
    assert math.isnan(rep.raw["flaky"][0, 1]) and rep.has_gt[0, 1]
    assert math.isnan(rep.raw["flaky"][0, 2]) and not rep.has_gt[0, 2]  # no path: not scored
    p = rep.save(tmp_path / "r" / "report.json")
    assert not list(p.parent.glob("*.tmp"))
    back = report_mod.load(p)
    assert back.methods == rep.methods and back.sample_ids == rep.sample_ids and back.meta["seed"] == 3
    assert back.normaliser == rep.normaliser and back.categories == rep.categories
    for m in rep.methods:
        np.testing.assert_array_equal(back.raw[m], rep.raw[m])  # NaN where NaN, bitwise elsewhere
    assert tables.to_json(back.table) == tables.to_json(rep.table)  # NaN cells compare as null
    flaky = next(r for r in back.table["rows"] if r["method"] == "flaky")
    assert flaky["invalid"] == 1
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"schema": "something else"}))
    with pytest.raises(ValueError, match="schema"):
        report_mod.load(bad)
    broken = json.loads(p.read_text())
    broken["raw"]["flaky"] = broken["raw"]["flaky"][:2]  # a truncated method
    bad.write_text(json.dumps(broken))
    with pytest.raises(ValueError, match="raw / has_gt"):
        report_mod.load(bad)
    with pytest.raises(ValueError, match=r"raw\['x'\]"):
        report_mod.BenchmarkReport(methods=["x"], sample_ids=["a"], embodiments=["Human"], categories=[()],
                                   raw={"x": np.zeros((2, 1))}, has_gt=np.ones((1, 1), bool), normaliser=1.0)


def test_cli_aggregates_seed_reports_into_docs_tables(tmp_path, capsys):
    split = fake_split(4, 9)
    paths = []
    for seed in (0, 1):
        def crosstracer(batch, seed=seed):  # the straight line, nudged per seed: better than "VL-Tracer"
            return bm.straight_line(batch) + 0.5 * seed

        rep = bm.evaluate(split, {tables.VL_TRACER: bm.vertical_line, tables.CROSSTRACER: crosstracer},
                           grid_gt=False, progress=False, meta={"seed": seed})
        paths.append(str(rep.save(tmp_path / f"seed{seed}" / "report.json")))
    parser = argparse.ArgumentParser()
    eval_cmd.add_arguments(parser)
    args = parser.parse_args(["--aggregate", *paths, "--out", str(tmp_path / "agg"), "--bootstrap", "300"])
    assert eval_cmd.run(args) == 0
    data = json.loads((tmp_path / "agg" / "seeds.json").read_text())
    reports = [report_mod.load(p) for p in paths]
    row = next(r for r in data["aggregate"]["rows"] if r["method"] == tables.CROSSTRACER)
    totals = [next(r for r in rp.table["rows"] if r["method"] == tables.CROSSTRACER)["values"][tables.TOTAL]
              for rp in reports]
    assert row["mean"][tables.TOTAL] == pytest.approx(np.mean(totals)) and row["n"][tables.TOTAL] == 2
    assert row["std"][tables.TOTAL] == pytest.approx(np.std(totals, ddof=1))
    assert set(data["intervals"]) == {"0", "1"}
    gain = data["intervals"]["0"][0]
    assert gain["comparison"] == f"{tables.CROSSTRACER} - {tables.VL_TRACER}"
    assert gain["columns"][tables.TOTAL]["lo"] > 0
    md = (tmp_path / "agg" / "seeds.md").read_text()
    assert "± " in md and "Paired bootstrap" in md
    args = parser.parse_args(["--aggregate", str(tmp_path / "missing.json"), "--out", str(tmp_path / "x")])
    assert eval_cmd.run(args) == 2 and "--aggregate" in capsys.readouterr().err


# ---------------------------------------------------------------- on disk: the library entry point and the CLI


def write_dataset(root, splits: dict[str, list[dict]]):
    """A dataset directory in the layout of ``data_pipeline.dataset`` (one shard, a labels layer) holding
    the samples of ``splits`` in order; returns the global indices of each split."""
    samples = [s for v in splits.values() for s in v]
    n = len(samples)
    root.mkdir(parents=True)
    base = {k: np.stack([np.asarray(s[k]) for s in samples]) for k in ("rgb", "seg", "seg64", "start_px", "goal_px")}
    base["index"] = np.arange(n, dtype=np.int64)
    names = [name for name, v in splits.items() for _ in v]
    meta = [{"instruction": s["instruction"], "categories": s["categories"], "split": sp}
            for s, sp in zip(samples, names)]
    rec = D.write_shard(root, 0, base, meta)
    index = {name: [i for i, sp in enumerate(names) if sp == name] for name in splits}
    D.write_manifest(root, {"schema": D.SCHEMA, "num_samples": n, "shard_size": n, "resolution": R,
                            "shards": [rec], "splits": index})
    D.write_layer(root, 0, "labels", {"ref_traces": np.stack([s["ref_traces"] for s in samples]),
                                      "label_status": np.stack([s["label_status"] for s in samples])})
    return index


def test_open_split_reads_one_split_of_a_dataset_directory(tmp_path):
    train, test = fake_split(4, 11), fake_split(3, 12)
    index = write_dataset(tmp_path / "d", {"train": train, "test": test})
    split = bm.open_split(tmp_path / "d", "test")
    assert len(split) == 3 and split.indices == index["test"] == [4, 5, 6]
    for i, s in enumerate(test):
        got = split[i]
        assert int(got["index"]) == index["test"][i] and got["categories"] == s["categories"]
        np.testing.assert_array_equal(got["ref_traces"], s["ref_traces"])
        np.testing.assert_array_equal(got["seg"], s["seg"])
    # the bulk read of the training labels agrees with the sample-by-sample one
    np.testing.assert_array_equal(bm.train_mean_traces(bm.open_split(tmp_path / "d", "train")),
                                  bm.train_mean_traces(train))
    with pytest.raises(ValueError, match="split"):
        bm.open_split(tmp_path / "d", "nope")


def test_library_entry_point_gives_the_report_of_the_cli(tmp_path, capsys):
    train, test = fake_split(5, 13, offset=100), fake_split(4, 14)
    write_dataset(tmp_path / "d", {"train": train, "test": test})
    parser = argparse.ArgumentParser()
    eval_cmd.add_arguments(parser)
    args = parser.parse_args(["--data", str(tmp_path / "d"), "--baselines-only", "--out", str(tmp_path / "cli"),
                              "--bootstrap", "200", "--rerun", "0", "--no-grid-gt", "--no-progress"])
    assert eval_cmd.run(args) == 0
    printed = capsys.readouterr().out
    res = bm.run_benchmark(tmp_path / "d", baselines_only=True, out=tmp_path / "lib", bootstrap=200, rerun=0,
                           grid_gt=False, progress=False)
    for f in ("table.json", "table.md", "report.json"):
        assert (tmp_path / "cli" / f).read_bytes() == (tmp_path / "lib" / f).read_bytes(), f
    cli_rep = report_mod.load(tmp_path / "cli" / "report.json")
    for m in res.report.methods:
        np.testing.assert_array_equal(cli_rep.raw[m], res.report.raw[m])
    assert printed.replace(str(tmp_path / "cli"), "OUT") == (res.summary() + "\n").replace(str(tmp_path / "lib"), "OUT")
    # and what both report is the benchmark: the test split's samples, the constant trace the mean of the
    # training labels (status 1 = no path left out), the planner reference the labels themselves (100)
    assert res.report.sample_ids == ["5", "6", "7", "8"]  # global indices of the test split
    ref = np.stack([s["ref_traces"] for s in train]).astype(np.float64)
    ok = np.stack([s["label_status"] for s in train]) != 1
    mean = np.stack([ref[ok[:, e], e].mean(axis=0) for e in range(4)])
    np.testing.assert_allclose(res.report.predictions[bm.CONSTANT][2], conventions.xy_to_px(mean, R, R), rtol=1e-12)
    np.testing.assert_array_equal(res.report.scores(bm.PLANNER)[res.report.has_gt], 100.0)
    assert [r["method"] for r in res.report.table["rows"]] == [bm.VERTICAL, bm.CONSTANT, bm.STRAIGHT, bm.PLANNER]
    assert (tmp_path / "lib" / "intervals.json").is_file() is False  # no model rows: nothing to compare
    with pytest.raises(ValueError, match="train_split"):
        bm.run_benchmark(tmp_path / "d", baselines_only=True, train_split="test", out=tmp_path / "x")
    with pytest.raises(ValueError, match="run"):
        bm.run_benchmark(tmp_path / "d", out=tmp_path / "x")


# ---------------------------------------------------------------- object selection and description tiers (issue 31)


def with_candidates(split):
    """The fake split with two candidates per task (one for the last task) and a tier on every other task.
    Tasks 0-2 carry ``candidate_goals`` (v2): the target's is the goal pixel, the other's 10 px to the right;
    tasks 3.. only an instance map (v1 fallback: mask bottom centres)."""
    out = []
    for i, s in enumerate(split):
        s = dict(s)
        g = np.asarray(s["goal_px"], np.float64)
        s["target"] = {"inst": 1, **({"tier": "side"} if i % 2 else {})}
        s["candidates"] = [2, 1] if i < len(split) - 1 else [1]
        if i < 3:
            s["candidate_goals"] = [[g[0] + 10, g[1]], g.tolist()]
        else:
            inst = np.zeros((R, R), np.int32)
            inst[5:9, 3:7] = 1  # bottom centre (5.0, 8.5)
            inst[30:34, 30:34] = 2  # bottom centre (32.0, 33.5)
            s["instance"] = inst
        out.append(s)
    return out


def test_object_selection_and_tier_columns_beside_the_table(tmp_path):
    split = with_candidates(fake_split(6, 21))

    def to_other(batch):  # ends at the other candidate's point: never right
        t = bm.straight_line(batch).copy()
        for b in range(len(t)):
            s = split[b]
            other = np.asarray(s["candidate_goals"][0]) if "candidate_goals" in s else np.array([32.0, 33.5])
            t[b, :, -1] = other
        return t

    rep = bm.evaluate(split, {"to other": to_other}, grid_gt=False, progress=False)
    info = rep.selection_info()
    assert info == {"multi_candidate_tasks": 5, "single_candidate_tasks": 1, "unknown_tasks": 0,
                    "source": "candidate_goals, instance-mask bottom centre"}
    assert rep.selection_summary("to other")["accuracy"] == 0.0
    # the straight line ends at the goal pixel: the target's candidate_goal in tasks 0-2; in tasks 3-4 the
    # nearer of the two mask bottom centres decides, computed here
    want = [1.0] * 3 + [float(np.linalg.norm(split[i]["goal_px"] - [5.0, 8.5])
                              < np.linalg.norm(split[i]["goal_px"] - [32.0, 33.5])) for i in (3, 4)]
    sel = rep.selection_summary(tables.STRAIGHT)
    assert sel["predictions"] == 5 * 4 and sel["accuracy"] == pytest.approx(100 * np.mean(want))
    assert np.isnan(rep.selected[tables.STRAIGHT][5]).all()  # one candidate: not counted
    # per tier: the mean calibrated score over the scored pairs of that tier's tasks
    sc = rep.scores(tables.STRAIGHT)
    tier = np.array(["side" if i % 2 else "untagged" for i in range(6)])
    for t in ("side", "untagged"):
        v = sc[(tier == t)[:, None] & rep.has_gt]
        assert rep.tier_scores(tables.STRAIGHT)[t] == pytest.approx(v[np.isfinite(v)].mean())
    table = rep.table
    assert table["extra_columns"] == [tables.SELECTION, "Tier: side", "Tier: untagged"]
    row = next(r for r in table["rows"] if r["method"] == tables.STRAIGHT)
    assert row["extra"][tables.SELECTION] == pytest.approx(sel["accuracy"])
    # the first table reads as before; the extras are a second table after it
    plain = tables.build_table(rep.rows, official=rep.rows_official, normaliser=rep.calibration_info())
    assert plain["columns"] == table["columns"] and tables.to_markdown(plain) == tables.to_markdown(table)
    md, js = tables.write_table(table, tmp_path / "t")
    text = md.read_text()
    assert text.startswith(tables.to_markdown(plain)) and tables.extra_markdown(table) in text
    back_table = tables.table_from_json(js.read_text())
    assert back_table["extra_columns"] == table["extra_columns"]
    # and the report keeps it through its JSON file
    back = report_mod.load(rep.save(tmp_path / "report.json"))
    assert back.tiers == rep.tiers and back.selection_info() == info
    for m in rep.methods:
        np.testing.assert_array_equal(back.selected[m], rep.selected[m])
    assert back.table["rows"][2]["extra"] == table["rows"][2]["extra"]


def test_no_candidates_no_tiers_no_extra_output(tmp_path):
    rep = bm.evaluate(fake_split(3, 22), grid_gt=False, progress=False)
    assert rep.tiers is None and not rep.selected and "extra_columns" not in rep.table
    md, _ = tables.write_table(rep.table, tmp_path)
    assert md.read_text() == tables.to_markdown(rep.table)
    assert not {"tiers", "selected", "n_candidates"} & set(rep.to_dict())


def test_ground_truths_skip_a_planner_that_found_no_path():
    """A failed grid plan is stored as zeros with grid_status NO_PATH: it is no ground truth (before, it
    counted as a trace through the image centre, which a centre-ish prediction matched)."""
    cv, ground_truths_px = conventions, bm.ground_truths_px
    ref = np.full((2, 8, 2), 0.5)
    sample = {"ref_traces": ref, "label_status": np.array([cv.OK, cv.NO_PATH]),
              "grid_traces": np.zeros((2, 8, 2)), "grid_status": np.array([cv.NO_PATH, cv.OK])}
    gts0 = ground_truths_px(sample, 0, 100, 100)
    assert len(gts0) == 1 and np.array_equal(gts0[0], np.full((8, 2), 75.0))  # (0.5 + 1) / 2 * 100
    gts1 = ground_truths_px(sample, 1, 100, 100)  # the labeler failed, the grid planner did not
    assert len(gts1) == 1 and np.array_equal(gts1[0], np.full((8, 2), 50.0))
    del sample["grid_status"]  # data without the status layer: every finite trace counts, as before
    assert len(ground_truths_px(sample, 0, 100, 100)) == 2
