"""`ctjax data stats` (issue 31) and object selection: each figure against a closed form or brute force on
a tiny hand-made dataset whose labels are bent by known amounts, whose targets cover known areas and whose
candidates stand at known places.

Oracles: distances to a segment by dense sampling; deviations, pair distances and coverage by the closed
forms of the hand-made geometry; scores by NaviTrace's scorer (``navitrace.raw_score``) called pair by
pair here with the calibration written out (mean raw error of the vertical centre line), not through the
benchmark's runner; selection by the definition (nearest goal point, ties wrong)."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from ctjax import cli, conventions
from ctjax.commands import data as data_cmd
from ctjax.eval import baselines, data_stats, selection
from ctjax.eval import navitrace as nt
from data_pipeline import dataset as D

R = 64
FREE = 15  # Sidewalk: penalty 0 for walkers
START = np.array([R / 2, R - 0.5])
GOAL = np.array([R / 2, 30.5])
TARGET_X = (32, 20, 44, 32)
AREAS = (100, 256, 36, 400)
V2_OTHER_GOAL = np.array([33.0, 33.0])  # task 2's other candidate's goal point (v2 field)
OTHER_BASE = np.array([26.0, 37.5])  # bottom centre of the other candidate: row 37, columns 24..27


def target_base(i):
    side = math.isqrt(AREAS[i])
    return np.array([TARGET_X[i] - side // 2 + side / 2, 29.5])


def straight(goal, n=8):
    return np.linspace(START, goal, n)


def bent(goal, d, n=8):
    """The straight line to `goal` with its interior waypoints moved `d` px to the right (perpendicular to a
    vertical segment): max deviation from the segment exactly |d|."""
    t = straight(goal, n)
    t[1:-1, 0] += d
    return t


def make_samples():
    """Four tasks at R = 64; goals straight above the start, so 'perpendicular' is the x axis."""
    out = []
    specs = [  # (layout, tier, bends per embodiment [human, legged, wheeled, bicycle] px, status, target area px)
        ("street", None, [0.0, 0.0, 8.0, 0.0], [0, 0, 0, 0], AREAS[0]),
        ("street", "noun", [4.0, 4.0, 4.0, -4.0], [0, 0, 0, 1], AREAS[1]),
        ("indoor", "noun", [2.0, -2.0, 0.0, 0.0], [0, 0, 0, 0], AREAS[2]),
        ("indoor", None, [10.0, 10.0, 10.0, 10.0], [0, 0, 5, 0], AREAS[3]),
    ]
    for i, (layout, tier, bends, status, area) in enumerate(specs):
        goal = GOAL
        seg = np.full((R, R), FREE, np.uint8)
        inst = np.zeros((R, R), np.int32)
        side = int(math.isqrt(area))
        assert side * side == area
        # the target (id 3) a square of `area` px standing on row 29, centred on column TARGET_X[i]; another
        # candidate (id 4) a 4 x 4 square standing on row 37 at columns 24..27
        x0 = TARGET_X[i] - side // 2
        inst[30 - side: 30, x0: x0 + side] = 3
        inst[34:38, 24:28] = 4
        refs = np.stack([bent(goal, d) for d in bends])
        target = {"inst": 3, "noun": "box"}
        if tier:
            target["tier"] = tier
        extra = {}
        if i == 2:  # a v2 task: goal points given (the target's is the goal pixel), not the mask fallback
            extra = {"candidate_goals": [GOAL.tolist(), V2_OTHER_GOAL.tolist()], "generator": "v2"}
        out.append({
            "rgb": np.zeros((R, R, 3), np.uint8), "seg": seg, "seg64": seg, "instance": inst,
            "start_px": START.astype(np.float32), "goal_px": goal.astype(np.float32),
            "meta": {"layout": layout, "instruction": "Go to the box.", "categories": ["Visibility"],
                     "target": target, "candidates": [3, 4], "split": "train" if i == 0 else "test", **extra},
            "ref_traces": conventions.px_to_xy(refs, R, R).astype(np.float32),
            "label_status": np.asarray(status, np.int8),
            "agnostic_traces": conventions.px_to_xy(refs[0], R, R).astype(np.float32),
            "agnostic_status": np.int8(1 if i == 3 else 0),
        })
    return out


def write(root, samples):
    root.mkdir(parents=True)
    n = len(samples)
    base = {k: np.stack([s[k] for s in samples]) for k in ("rgb", "seg", "seg64", "instance", "start_px", "goal_px")}
    base["index"] = np.arange(n, dtype=np.int64)
    meta = [dict(s["meta"], index=i) for i, s in enumerate(samples)]
    rec = D.write_shard(root, 0, base, meta)
    splits = {sp: [i for i, m in enumerate(meta) if m["split"] == sp] for sp in ("train", "test")}
    D.write_manifest(root, {"schema": D.SCHEMA, "num_samples": n, "shard_size": n, "resolution": R,
                            "shards": [rec], "splits": splits})
    ref = np.stack([s["ref_traces"] for s in samples])
    D.write_layer(root, 0, "labels", {"ref_traces": ref, "label_status": np.stack([s["label_status"] for s in samples]),
                                      "grid_traces": ref, "grid_status": np.zeros((n, 4), np.int8),
                                      "agnostic_traces": np.stack([s["agnostic_traces"] for s in samples]),
                                      "agnostic_status": np.stack([s["agnostic_status"] for s in samples])})
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    samples = make_samples()
    return samples, write(tmp_path_factory.mktemp("stats") / "d", samples)


@pytest.fixture(scope="module")
def report(dataset):
    _, root = dataset
    return data_stats.compute(root, score_resolution=None, progress=False)


# ---------------------------------------------------------------- geometry


def test_segment_distance_matches_dense_sampling():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 64, (50, 2)), rng.uniform(0, 64, (50, 2))
    b[0] = a[0]  # a degenerate segment is its point
    p = rng.uniform(-20, 84, (50, 2))
    t = np.linspace(0, 1, 20_001)[:, None, None]
    brute = np.linalg.norm(p - (a + t * (b - a)), axis=-1).min(0)
    got = data_stats.segment_distance(p, a, b)
    # the sampled minimum exceeds the true one by at most half a sampling step
    step = np.linalg.norm(b - a, axis=-1) / 20_000
    assert np.all(got <= brute + 1e-9) and np.all(brute - got <= step / 2 + 1e-9)


def test_label_figures_follow_the_bends(report):
    o = report["overall"]
    # usable labels' deviations in % of R: the bends |d| / 64 * 100 (status 1 and 5 left out)
    devs = np.abs([0, 0, 8, 0, 4, 4, 4, 2, 2, 0, 0, 10, 10, 10]) / R * 100
    assert o["deviation_median"] == pytest.approx(np.median(devs), abs=1e-4)
    assert o["deviation_gt5"] == pytest.approx(100 * np.mean(devs > 5), abs=1e-9)
    # pair distances: two interior-shifted traces differ by |d_i - d_j| at 6 of 8 waypoints
    bends = [[0, 0, 8, 0], [4, 4, 4, -4], [2, -2, 0, 0], [10, 10, 10, 10]]
    ok = [[1, 1, 1, 1], [1, 1, 1, 0], [1, 1, 1, 1], [1, 1, 0, 1]]
    pair = [abs(b[i] - b[j]) * 6 / 8 / R * 100 for b, u in zip(bends, ok) for i in range(4) for j in range(i + 1, 4)
            if u[i] and u[j]]
    assert o["pairwise_distance"] == pytest.approx(np.mean(pair), abs=1e-4)
    # human vs legged: 0, 0, 4 * 6/8 = 3 px = 4.7 % (> 2 %), 0: one task in four
    assert o["human_legged_differ"] == pytest.approx(25.0)
    assert o["usable"] == pytest.approx(100 * 14 / 16) and o["usable_tasks"] == pytest.approx(50.0)


def test_per_embodiment_figures(report):
    emb = report["embodiments"]
    assert list(emb) == ["Human", "Legged Robot", "Wheeled Robot", "Bicycle"]
    # the agnostic trace is the human label (task 3: none): the wheeled label leaves it by |8 - 0| * 6/8 px
    # in task 0, 0 in task 1, |0 - 2| * 6/8 in task 2 (task 3: the wheeled label is unusable)
    want = np.mean([8 * 6 / 8, 0.0, 2 * 6 / 8]) / R * 100
    assert emb["Wheeled Robot"]["label_to_agnostic"] == pytest.approx(want, abs=1e-4)
    assert emb["Human"]["label_to_agnostic"] == pytest.approx(0.0, abs=1e-4)
    assert emb["Bicycle"]["usable"] == pytest.approx(75.0)
    assert emb["Wheeled Robot"]["deviation_median"] == pytest.approx(np.median([8, 4, 0]) / R * 100, abs=1e-4)
    assert emb["Human"]["refiner_headroom"] == pytest.approx(100 - emb["Human"]["agnostic"])


def test_coverage_counts_target_pixels_scaled_to_64(report):
    cov = np.array(AREAS) * (64 / R) ** 2
    o = report["overall"]
    assert o["coverage_ge64"] == pytest.approx(100 * np.mean(cov >= 64))
    assert o["coverage_p10"] == pytest.approx(np.quantile(cov, 0.1))
    np.testing.assert_allclose(data_stats.target_coverage(np.full((1, 128, 128), 7), [7]), [128 * 128 / 4])
    # the goal pixel's distance from the target's mask bottom centre, % of R
    off = np.array([np.linalg.norm(GOAL - target_base(i)) for i in range(4)]) / R * 100
    assert o["goal_offset_median"] == pytest.approx(np.median(off))
    assert o["goal_offset_p90"] == pytest.approx(np.quantile(off, 0.9))


def test_groups_split_by_layout_and_tier(report):
    lay = report["groups"]["layout"]
    assert set(lay) == {"street", "indoor"} and lay["street"]["samples"] == 2
    street_devs = np.abs([0, 0, 8, 0, 4, 4, 4]) / R * 100
    assert lay["street"]["deviation_median"] == pytest.approx(np.median(street_devs), abs=1e-4)
    tiers = report["groups"]["tier"]
    assert list(tiers) == ["noun", "untagged"] and tiers["noun"]["samples"] == 2
    assert report["groups"]["category"]["Visibility"]["samples"] == 4


# ---------------------------------------------------------------- scores


def oracle_scores(samples, method_px):
    """Mean calibrated score of a method over the scored pairs, computed pair by pair with NaviTrace's
    scorer: normaliser = mean raw error of the vertical centre line."""
    vert = conventions.xy_to_px(baselines.vertical_line_normalised(), R, R)
    raws, vraws = [], []
    for i, s in enumerate(samples):
        for e in range(4):
            gts = [conventions.xy_to_px(s["ref_traces"][e].astype(np.float64), R, R)]
            if int(s["label_status"][e]) in (1, 5):
                gts = []
            gts.append(conventions.xy_to_px(s["ref_traces"][e].astype(np.float64), R, R))  # the grid GT
            raws.append(nt.raw_score(method_px(i, s, e), gts, s["seg"], e))
            vraws.append(nt.raw_score(vert, gts, s["seg"], e))
    norm = np.mean(vraws)
    return float(np.mean([(norm - r) / norm * 100 for r in raws]))


def test_scores_are_the_benchmark_rows(dataset, report):
    samples, _ = dataset
    line = lambda i, s, e: straight(s["goal_px"].astype(np.float64))  # noqa: E731
    assert report["overall"]["straight"] == pytest.approx(oracle_scores(samples, line), abs=1e-9)
    # the agnostic proposer: the human label, the straight line where the labeler has none (task 3)
    ag = lambda i, s, e: line(i, s, e) if i == 3 else conventions.xy_to_px(  # noqa: E731
        s["agnostic_traces"].astype(np.float64), R, R)
    assert report["overall"]["agnostic"] == pytest.approx(oracle_scores(samples, ag), abs=1e-9)
    assert report["agnostic_fallback"] == 1
    # the constant trace is the mean of the train split's labels (task 0 only)
    const = lambda i, s, e: conventions.xy_to_px(samples[0]["ref_traces"][e].astype(np.float64), R, R)  # noqa: E731
    assert report["overall"]["constant"] == pytest.approx(oracle_scores(samples, const), abs=1e-9)
    assert report["overall"]["ceiling"] == pytest.approx(100.0)
    assert report["overall"]["refiner_headroom"] == pytest.approx(100.0 - report["overall"]["agnostic"])
    assert report["overall"]["agnostic_gain"] == pytest.approx(report["overall"]["agnostic"]
                                                                - report["overall"]["straight"])


def test_selection_of_the_straight_line(report):
    # by the definition: the end is strictly nearer the target's mask bottom centre than the other's
    o = report["overall"]
    assert o["multi_candidate_tasks"] == 4
    for name, end in (("straight line to goal (oracle goal)", GOAL), ("vertical centre line", np.array([32.0, 32.0]))):
        points = [(target_base(i), OTHER_BASE) if i != 2 else (GOAL, V2_OTHER_GOAL) for i in range(4)]
        want = [np.linalg.norm(end - t) < np.linalg.norm(end - o) for t, o in points]
        assert 0 < np.mean(want) < 1  # the fixture has right and wrong selections
        assert o["selection"][name] == pytest.approx(100 * np.mean(want))
    assert o["selection_straight"] == o["selection"]["straight line to goal (oracle goal)"]
    assert report["selection_source"] == "candidate_goals, instance-mask bottom centre"
    assert report["generator"] == "v1, v2"


# ---------------------------------------------------------------- selection module


def test_mask_bottom_centre_and_strict_nearest():
    inst = np.zeros((10, 10), np.int32)
    inst[2:5, 3:7] = 1  # lowest row 4 (centre 4.5), columns 3..6 (centres 3.5..6.5, mean 5.0)
    np.testing.assert_allclose(selection.mask_bottom_centre(inst, 1), [5.0, 4.5])
    assert selection.mask_bottom_centre(inst, 2) is None
    pts = np.array([[0.0, 0.0], [10.0, 0.0]])
    ends = np.array([[4.0, 3.0], [5.0, 7.0], [6.0, 0.0], [np.nan, 0.0]])  # near 0, tie, near 1, invalid
    np.testing.assert_array_equal(selection.correct(ends, pts, 0)[:3], [1.0, 0.0, 0.0])
    assert math.isnan(selection.correct(ends, pts, 0)[3])
    assert np.isnan(selection.correct(ends, pts[:1], 0)).all()  # one candidate: nothing to choose


def test_goal_points_prefer_candidate_goals_and_check_them():
    s = {"candidates": [5, 9], "target": {"inst": 9}, "candidate_goals": [[1, 2], [3, 4]]}
    pts, k, src = selection.goal_points(s)
    np.testing.assert_array_equal(pts, [[1, 2], [3, 4]])
    assert k == 1 and src == selection.FROM_FIELD
    with pytest.raises(ValueError, match="candidate_goals"):
        selection.goal_points({**s, "candidate_goals": [[1, 2]]})
    assert selection.goal_points({"candidates": [5], "target": {"inst": 9}, "instance": np.zeros((4, 4))}) is None
    assert selection.tier_of({"target": {"tier": "side"}}) == "side" and selection.tier_of({}) == "untagged"


# ---------------------------------------------------------------- the command


def test_cli_prints_markdown_and_writes_json(dataset, tmp_path, capsys):
    _, root = dataset
    p = argparse.ArgumentParser()
    data_cmd.add_arguments(p)
    args = p.parse_args(["stats", str(root), "--json", str(tmp_path / "s.json"), "--split", "test",
                         "--no-progress"])
    assert data_cmd.run(args) == 0
    md = capsys.readouterr().out
    got = json.loads((tmp_path / "s.json").read_text())
    assert got["split"] == "test" and got["samples"] == 3 and got["score_resolution"] == 1024
    assert "| straight line to the goal pixel, calibrated Total |" in md and "### Per description tier" in md
    # the test split is tasks 1-3: their labels and targets only
    assert got["overall"]["usable"] == pytest.approx(100 * 10 / 12)
    assert got["overall"]["coverage_ge64"] == pytest.approx(100 * 2 / 3)
    want = data_stats.compute(root, split="test", progress=False)
    assert got["overall"]["straight"] == pytest.approx(want["overall"]["straight"], abs=1e-12)
    assert got["overall"]["deviation_median"] == pytest.approx(want["overall"]["deviation_median"], abs=1e-12)


def test_bad_input_is_named(tmp_path, dataset, capsys):
    _, root = dataset
    with pytest.raises(ValueError, match="data"):
        data_stats.compute(tmp_path / "nope", progress=False)
    with pytest.raises(ValueError, match="split nope"):
        data_stats.compute(root, split="nope", progress=False)
    # the command line: one line naming the argument, exit status 2
    assert cli.main(["data", "stats", str(root), "--run", str(tmp_path / "no_run"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ctjax data: error: --run") and len(err.strip().splitlines()) == 1


def test_trace_accuracy_of_one_trace_per_sample_brute_force():
    """``selection.trace_accuracy`` (the learning curve's hook) against a brute-force count: the end nearer
    the target's goal than every other candidate's counts 1, a tie or a nearer other 0, a task with one
    candidate is not counted, and the tiers are split."""
    rng = np.random.default_rng(5)
    samples, truth = [], []
    for i in range(40):
        k = int(rng.integers(1, 4))  # 1..3 candidates
        goals = rng.uniform(0, 128, size=(k, 2))
        tgt = int(rng.integers(0, k))
        samples.append({"candidates": list(range(10, 10 + k)), "target": {"inst": 10 + tgt,
                        "tier": ["noun", "side"][i % 2]}, "candidate_goals": goals.tolist()})
    traces = rng.uniform(0, 128, size=(40, 8, 2))
    traces[::7, -1] = [np.asarray(s["candidate_goals"])[s["target"]["inst"] - 10] for s in samples[::7]]
    for s, t in zip(samples, traces):
        g = np.asarray(s["candidate_goals"])
        if len(g) < 2:
            truth.append(None)
            continue
        d = [math.dist(t[-1], p) for p in g]
        me = d[s["target"]["inst"] - 10]
        truth.append(all(me < x for j, x in enumerate(d) if j != s["target"]["inst"] - 10))
    rep = selection.trace_accuracy(samples, traces)
    counted = [(t, s["target"]["tier"]) for t, s in zip(truth, samples) if t is not None]
    assert rep["counted"] == len(counted) and rep["tasks"] == 40
    assert rep["accuracy"] == pytest.approx(np.mean([t for t, _ in counted]), abs=1e-12)
    for tier in ("noun", "side"):
        assert rep["by_tier"][tier] == pytest.approx(np.mean([t for t, z in counted if z == tier]), abs=1e-12)
    with pytest.raises(ValueError, match="traces_px"):
        selection.trace_accuracy(samples[:3], traces)
