"""NaviTrace scorer against independent oracles: brute-force DTW over all warping paths, brute-force
distances, a KD-tree reference scorer written from the specification, closed-form cases."""

from __future__ import annotations

import csv
import json
import math
from functools import lru_cache

import cv2
import numpy as np
import pytest
from scipy.spatial import KDTree
from skimage.draw import line, line_aa

from ctjax.eval import navitrace as nt

FREE = 8  # "Crosswalk - Plain": penalty 0 for every embodiment
WALL = 6  # "Wall": penalty 1000 for every embodiment
ROAD = 13  # "Road": 400 for human/legged/wheeled, 0 for bicycle


# ---------------------------------------------------------------- oracles


def dtw_all_paths(a, b):
    """Minimum over every monotone warping path (enumerated) of the summed Euclidean costs."""
    n, m = len(a), len(b)
    d = [[math.dist(a[i], b[j]) for j in range(m)] for i in range(n)]

    @lru_cache(maxsize=None)
    def paths(i, j):  # all costs of paths from (0,0) to (i,j)
        here = d[i][j]
        if i == 0 and j == 0:
            return (here,)
        out = []
        for pi, pj in ((i - 1, j), (i, j - 1), (i - 1, j - 1)):
            if pi >= 0 and pj >= 0:
                out.extend(c + here for c in paths(pi, pj))
        return tuple(out)

    return min(paths(n - 1, m - 1))


def reference_raw(prediction, gts, mask, col):
    """A reference scorer written from the issue's specification, with scipy's KD-tree for distances."""
    table = nt.load_penalty_table()[:, col] * 0.8
    h, w = mask.shape
    pred = np.asarray(prediction, float)
    raws = []
    for g in gts:
        g = np.asarray(g, float)
        pix = []
        if len(g) == 1:
            pix.append((round(g[0, 1]), round(g[0, 0])))
        for p, q in zip(g[:-1], g[1:]):
            rr, cc, _ = line_aa(round(p[1]), round(p[0]), round(q[1]), round(q[0]))
            pix += [(r, c) for r, c in zip(rr, cc) if 0 <= r < h and 0 <= c < w]
        dist, _ = KDTree(np.array(pix)).query(np.argwhere(np.ones((h, w), bool)))
        dist = dist.reshape(h, w)
        lab = mask.astype(int)
        pen = np.where((dist > 35) & (lab >= 0) & (lab <= 64), table[np.clip(lab, 0, 64)], 0.0)
        if len(pred) != len(g):
            short_is_pred = len(pred) < len(g)
            s, L = (pred, g) if short_is_pred else (g, pred)
            if len(s) == 1:
                s = s * len(L)
            else:
                cum = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(s, axis=0).T))])
                t = np.linspace(0, 1, len(L)) * cum[-1]
                s = np.stack([np.interp(t, cum, s[:, 0]), np.interp(t, cum, s[:, 1])], 1)
            pred, g = (s, L) if short_is_pred else (L, s)
        vals = []
        for p, q in zip(pred[:-1], pred[1:]):
            rr, cc = line(round(p[1]), round(p[0]), round(q[1]), round(q[0]))
            vals += [pen[r, c] for r, c in zip(rr, cc) if 0 <= r < h and 0 <= c < w]
        sem = float(np.mean(vals)) if vals else math.nan
        raws.append(dtw_all_paths(tuple(map(tuple, pred)), tuple(map(tuple, g))) + math.dist(pred[-1], g[-1]) + sem)
    return min(raws)


# ---------------------------------------------------------------- pieces


def test_dtw_matches_enumeration_of_all_warping_paths():
    rng = np.random.default_rng(0)
    for n, m in [(1, 1), (1, 4), (3, 3), (4, 2), (5, 4), (2, 6)]:
        a, b = rng.uniform(0, 50, (n, 2)), rng.uniform(0, 50, (m, 2))
        assert nt.dtw(a, b) == pytest.approx(dtw_all_paths(tuple(map(tuple, a)), tuple(map(tuple, b))), rel=1e-12)


def test_distance_transform_is_exact_euclidean():
    rng = np.random.default_rng(1)
    for _ in range(5):
        h, w = rng.integers(10, 70, 2)
        mask = np.zeros((h, w), bool)
        mask[rng.integers(0, h, 4), rng.integers(0, w, 4)] = True
        rr, cc = np.nonzero(mask)
        r, c = np.mgrid[:h, :w]
        brute = np.sqrt(((r[..., None] - rr) ** 2 + (c[..., None] - cc) ** 2).min(-1))
        np.testing.assert_allclose(nt.distance_to_mask(mask), brute, atol=1e-4)


def test_penalty_threshold_is_strict_at_35_pixels():
    mask = np.full((8, 60), WALL)
    gt = [[0, 0], [0, 7]]  # the column x = 0
    pen = nt.penalty_map(mask, gt, "human")
    assert (pen[:, :36] == 0).all()  # distance exactly 35 at x = 35 is not penalised
    assert (pen[:, 36:] == 800.0).all()  # 0.8 * 1000


def test_penalty_map_against_brute_force_distance():
    rng = np.random.default_rng(2)
    mask = rng.integers(0, 70, (48, 80))  # includes labels 65..69 outside the table
    gt = [[3.5, 40.2], [30.5, 20.5], [77.9, 2.49]]
    got = nt.penalty_map(mask, gt, "wheeled")
    pix = set()
    for p, q in zip(gt[:-1], gt[1:]):
        rr, cc, _ = line_aa(round(p[1]), round(p[0]), round(q[1]), round(q[0]))
        pix |= {(r, c) for r, c in zip(rr, cc) if 0 <= r < 48 and 0 <= c < 80}
    col = nt.NAVITRACE_NAMES.index("Wheeled Robot")
    table = nt.load_penalty_table()
    for r in range(0, 48, 3):
        for c in range(0, 80, 3):
            d2 = min((r - a) ** 2 + (c - b) ** 2 for a, b in pix)
            lab = mask[r, c]
            want = 0.8 * table[lab, col] if (d2 > 35**2 and lab <= 64) else 0.0
            assert got[r, c] == want, (r, c)


def test_python_round_half_to_even_in_rasterisation():
    # 2.5 rounds to 2 and 3.5 to 4 (banker's rounding), so the GT pixels are rows 2 and 4.
    gt = nt.rasterize_ground_truth(np.array([[2.5, 2.5], [2.5, 3.5]]), 10, 10)
    assert set(zip(*np.nonzero(gt))) == {(r, c) for r, c in zip(*line_aa(2, 2, 4, 2)[:2])}


def test_penalty_table_values_and_embodiment_dependence():
    assert nt.penalty_lut("Bicycle")[ROAD] == 0.0
    assert nt.penalty_lut("human")[ROAD] == 0.8 * 400
    assert nt.penalty_lut(2)[28] == 0.8 * 800  # snow for the wheeled robot
    assert (nt.label_penalties(np.array([[65, -1, 255]]), 0) == 0).all()


# ---------------------------------------------------------------- closed forms


def test_straight_gt_on_free_mask_closed_form():
    n, dx = 6, 7.0
    ys = np.linspace(90, 10, n)
    gt = np.stack([np.full(n, 50.0), ys], 1)
    pred = gt + [dx, 0]
    mask = np.full((100, 100), FREE)
    c = nt.score_components(pred, [gt], mask, "human")[0]
    assert c["dtw"] == pytest.approx(n * dx)  # every match costs >= dx, the diagonal path achieves it
    assert c["fde"] == pytest.approx(dx)
    assert c["semantic"] == 0.0
    raw = n * dx + dx
    assert nt.score_sample(pred, [gt], mask, "Human") == pytest.approx((3234.75 - raw) / 3234.75 * 100)
    assert nt.score_sample(gt, [gt], mask, 0) == pytest.approx(100.0)


def test_semantic_term_counts_shared_endpoints_twice():
    mask = np.full((64, 64), FREE)
    mask[:25] = WALL
    gt = [[60, 0], [60, 63]]  # column 60: far from column 5
    pred = [[5, 10], [5, 20], [5, 30]]  # rows 10..20 (11 px) and 20..30 (11 px)
    c = nt.score_components(pred, [gt], mask, "legged")[0]
    assert c["semantic"] == pytest.approx(800.0 * 16 / 22)


def test_prediction_outside_image_gives_nan():
    mask = np.full((32, 32), FREE)
    gt = [[16, 31], [16, 0]]
    assert math.isnan(nt.score_sample([[-10, 40], [-10, -5]], [gt], mask, "human"))


# ---------------------------------------------------------------- resampling quirks


def test_shorter_prediction_resampled_by_arc_length():
    pred = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 30.0]])  # length 40
    gt = np.zeros((5, 2))
    p2, g2 = nt.resample_to_match_length(pred, gt)
    np.testing.assert_allclose(p2, [[0, 0], [10, 0], [10, 10], [10, 20], [10, 30]])
    assert g2 is gt


def test_shorter_ground_truth_resampled_prediction_unchanged():
    pred = np.arange(10.0).reshape(5, 2)
    gt = np.array([[0.0, 0.0], [0.0, 8.0]])
    p2, g2 = nt.resample_to_match_length(pred, gt)
    assert p2 is pred
    np.testing.assert_allclose(g2, [[0, 0], [0, 2], [0, 4], [0, 6], [0, 8]])


def test_one_point_trace_is_multiplied_not_repeated():
    p2, g2 = nt.resample_to_match_length(np.array([[3.0, 4.0]]), np.zeros((4, 2)))
    np.testing.assert_allclose(p2, [[12.0, 16.0]])
    mask = np.full((64, 64), FREE)
    # a one-point GT against a 4-point prediction: FDE to 4 * g, semantic of the prediction
    pred = np.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0], [5.0, 6.0]])
    c = nt.score_components(pred, [[[2.0, 3.0]]], mask, "human")[0]
    assert c["fde"] == pytest.approx(math.dist((5, 6), (8, 12)))
    # a one-point prediction has no segment: semantic NaN, so the sample is invalid
    assert math.isnan(nt.score_sample([[3, 4]], [[[1, 1], [9, 9]]], mask, "human"))


def test_resampled_prediction_carries_over_to_next_gt():
    mask = np.full((64, 64), FREE)
    pred = np.array([[10.0, 60.0], [40.0, 20.0]])
    gt1 = np.array([[10.0, 60], [20, 50], [25, 40], [30, 30], [35, 20]])  # 5 points
    gt2 = np.array([[12.0, 60], [20, 40], [45, 20]])  # 3 points
    comps = nt.score_components(pred, [gt1, gt2], mask, "human")
    p5, _ = nt.resample_to_match_length(pred, gt1)
    _, g2_5 = nt.resample_to_match_length(p5, gt2)
    assert comps[1]["dtw"] == pytest.approx(dtw_all_paths(tuple(map(tuple, p5)), tuple(map(tuple, g2_5))))
    alone = nt.score_components(pred, [gt2], mask, "human")[0]
    assert alone["dtw"] != pytest.approx(comps[1]["dtw"])  # order of the GTs matters


def test_python_min_lets_a_leading_nan_win():
    # The L-shaped prediction lies outside the image; resampled to 4 points its corner chord cuts in.
    mask = np.full((32, 32), FREE)
    pred = [[-2, 20], [-2, -2], [20, -2]]
    g3 = [[5, 30], [5, 10], [20, 5]]
    g4 = [[5, 30], [5, 20], [5, 10], [20, 5]]
    assert math.isnan(nt.score_components(pred, [g3], mask, 0)[0]["raw"])
    assert not math.isnan(nt.score_components(pred, [g4], mask, 0)[0]["raw"])
    assert math.isnan(nt.score_sample(pred, [g3, g4], mask, 0))


def test_full_scorer_matches_kdtree_reference_on_random_cases():
    rng = np.random.default_rng(3)
    for k in range(12):
        h, w = 40 + 8 * (k % 3), 56
        mask = cv2.resize(rng.integers(0, 66, (5, 7)).astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
        n_gt = 1 + k % 2
        gts = [rng.uniform(-3, [w + 3, h + 3], (rng.integers(2, 7), 2)) for _ in range(n_gt)]
        pred = rng.uniform(-5, [w + 5, h + 5], (rng.integers(2, 7), 2))
        emb = int(rng.integers(0, 4))
        want = reference_raw(pred, gts, mask, emb)
        got = nt.raw_score(pred, gts, mask, emb)
        if math.isnan(want):
            assert math.isnan(got)
        else:
            assert got == pytest.approx(want, rel=1e-9, abs=1e-9), k


def test_sparse_penalty_map_equals_the_full_map_and_scores_the_same():
    """The benchmark's shared per-GT penalty (KD-tree, evaluated at the asked pixels) against the full map
    (distance transform) at every pixel, and the scores computed with each against the KD-tree reference."""
    rng = np.random.default_rng(11)
    for k in range(10):
        h, w = 37 + 9 * (k % 4), 61
        mask = cv2.resize(rng.integers(0, 70, (6, 5)).astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
        gts = [rng.uniform(-4, [w + 4, h + 4], (rng.integers(1, 6), 2)) for _ in range(1 + k % 2)]
        emb = k % 4
        try:
            full = [nt.penalty_map(mask, g, emb) for g in gts]
        except ValueError:  # a GT entirely outside the image: the sparse map must refuse it the same way
            with pytest.raises(ValueError, match="ground_truths_px"):
                [nt.SparsePenaltyMap(mask, g, emb) for g in gts]
            continue
        sparse = [nt.SparsePenaltyMap(mask, g, emb) for g in gts]
        rr, cc = np.mgrid[0:h, 0:w]
        for f, s in zip(full, sparse):
            np.testing.assert_array_equal(s[rr.ravel(), cc.ravel()], f.ravel())
        pred = rng.uniform(-5, [w + 5, h + 5], (rng.integers(2, 7), 2))
        got = nt.raw_score(pred, gts, mask, emb, penalty_maps=sparse)
        plain = nt.raw_score(pred, gts, mask, emb)
        assert got == plain or (math.isnan(got) and math.isnan(plain))  # bitwise the same computation
        want = reference_raw(pred, gts, mask, emb)
        assert (math.isnan(got) and math.isnan(want)) or got == pytest.approx(want, rel=1e-9, abs=1e-9)
    with pytest.raises(ValueError, match="penalty_maps"):
        nt.raw_score([[1, 1], [5, 5]], [[[1, 1], [9, 9]]], np.full((16, 16), FREE), 0, penalty_maps=[])


# ---------------------------------------------------------------- inputs, NaN handling, tables


@pytest.mark.parametrize("bad", [None, "", "[]", "not a trace", "[[1, 2, 3]]", [[np.nan, 1.0], [2, 3]], [],
                                 [[0, 0], [1e12, 5]]])
def test_invalid_predictions_are_nan(bad):
    mask = np.full((16, 16), FREE)
    assert math.isnan(nt.score_sample(bad, [[[1, 1], [9, 9]]], mask, "human"))


def test_bad_ground_truth_mask_and_embodiment_raise_naming_the_field():
    mask = np.full((16, 16), FREE)
    with pytest.raises(ValueError, match="ground_truths_px"):
        nt.score_sample([[1, 1], [2, 2]], [[[1, 2, 3]]], mask, "human")
    with pytest.raises(ValueError, match="ground_truths_px"):
        nt.score_sample([[1, 1], [2, 2]], [[[100, 100], [200, 200]]], mask, "human")
    with pytest.raises(ValueError, match="mask"):
        nt.score_sample([[1, 1], [2, 2]], [[[1, 1], [9, 9]]], np.zeros(5), "human")
    with pytest.raises(ValueError, match="embodiment"):
        nt.score_sample([[1, 1], [2, 2]], [[[1, 1], [9, 9]]], mask, "car")


def test_embodiment_by_name_or_id_is_the_same():
    mask = np.full((64, 64), ROAD)
    gt, pred = [[60, 63], [60, 0]], [[5, 63], [5, 0]]
    s = [nt.score_sample(pred, [gt], mask, e) for e in ("Legged Robot", "legged", 1)]
    assert s[0] == s[1] == s[2]
    assert nt.score_sample(pred, [gt], mask, "Bicycle") > s[0]  # roads are free for bicycles


def test_summarize_counts_rows_in_each_category_and_excludes_nan():
    rows = [
        nt.ScoredRow("a", "Human", ("Accessibility", "Visibility"), 10.0),
        nt.ScoredRow("a", "Bicycle", ("Accessibility", "Visibility"), 30.0),
        nt.ScoredRow("b", "Human", ("Social Norms",), math.nan),
        nt.ScoredRow("c", "Wheeled Robot", ("Social Norms", "Accessibility"), -20.0),
    ]
    s = nt.summarize(rows)
    assert s["total"] == pytest.approx((10 + 30 - 20) / 3)
    assert (s["count"], s["invalid"]) == (4, 1)
    assert s["embodiment"]["Human"] == 10.0 and s["embodiment"]["Bicycle"] == 30.0
    assert math.isnan(s["embodiment"]["Legged Robot"])
    assert s["category"]["Accessibility"] == pytest.approx((10 + 30 - 20) / 3)
    assert s["category"]["Visibility"] == pytest.approx(20.0)
    assert s["category"]["Social Norms"] == -20.0 and s["category_count"]["Social Norms"] == 1
    assert list(s["category"])[:7] == list(nt.CATEGORIES)
    # as pandas' explode does, a category listed twice weighs its row twice
    dup = nt.summarize([nt.ScoredRow("a", "Human", ("Visibility", "Visibility"), 10.0),
                        nt.ScoredRow("b", "Human", ("Visibility",), 40.0)])
    assert dup["category"]["Visibility"] == pytest.approx((10 + 10 + 40) / 3) and dup["total"] == 25.0


# ---------------------------------------------------------------- files: parquet and TSV


def _png(img):
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _write_parquet(path, samples):
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    img_t = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    trace_t = pa.list_(pa.list_(pa.list_(pa.float64())))
    gt_t = pa.struct([(n, trace_t) for n in nt.NAVITRACE_NAMES])
    schema = pa.schema([
        ("sample_id", pa.string()), ("task", pa.string()), ("embodiments", pa.list_(pa.string())),
        ("image", img_t), ("segmentation_mask", img_t), ("ground_truth", gt_t), ("category", pa.list_(pa.string())),
    ])
    pq.write_table(pa.Table.from_pylist(samples, schema=schema), path)


def test_parquet_loader_and_tsv_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    h, w = 40, 48
    mask = np.full((h, w), FREE, np.uint8)
    mask[:, :10] = WALL
    rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    gt_h = [[[24.0, 39.0], [24.0, 5.0]], [[30.0, 39.0], [20.0, 5.0], [22.0, 2.0]]]
    gt_b = [[[26.0, 39.0], [30.0, 4.0]]]
    samples = [{
        "sample_id": "s1", "task": "Go to the door.", "embodiments": ["Human", "Bicycle"],
        "image": {"bytes": _png(rgb[..., ::-1]), "path": "s1.png"},
        "segmentation_mask": {"bytes": _png(mask), "path": None},
        "ground_truth": {"Human": gt_h, "Legged Robot": None, "Wheeled Robot": None, "Bicycle": gt_b},
        "category": ["Accessibility", "Social Norms"],
    }]
    _write_parquet(tmp_path / "validation-00000.parquet", samples)
    loaded = nt.load_navitrace(tmp_path)
    s = loaded["s1"]
    np.testing.assert_array_equal(s.image, rgb)
    np.testing.assert_array_equal(s.segmentation_mask, mask)
    assert s.ground_truth["Legged Robot"] is None and len(s.ground_truth["Human"]) == 2
    assert s.embodiments == ["Human", "Bicycle"] and s.category == ["Accessibility", "Social Norms"]

    pred_h = np.array([[20.0, 39.0], [21.0, 20.0], [22.0, 4.0]])
    rows = [
        nt.PredictionRow("s1", "Human", ["Accessibility", "Social Norms"], "r\tx\ny", "", pred_h),
        nt.PredictionRow("s1", "Bicycle", ["Accessibility", "Social Norms"], "unparseable", "", None),
    ]
    nt.write_predictions(tmp_path / "pred.tsv", rows)
    back = nt.read_predictions(tmp_path / "pred.tsv")
    assert back[0].raw_response == "r\tx\ny"
    np.testing.assert_array_equal(back[0].prediction, pred_h)
    assert back[1].prediction is None
    scored = nt.score_predictions(back, loaded, progress=False)
    want = nt.raw_to_score(reference_raw(pred_h, gt_h, mask, 0))
    assert scored[0].score == pytest.approx(want) and math.isnan(scored[1].score)
    summ = nt.summarize(scored)
    assert summ["invalid"] == 1 and summ["total"] == pytest.approx(want)


def test_reads_tsv_as_pandas_writes_it(tmp_path):
    # pandas to_csv(sep="\t") writes lists with their Python repr and ints for int pixels
    p = tmp_path / "official.tsv"
    with open(p, "w", newline="") as f:
        wr = csv.writer(f, delimiter="\t", lineterminator="\n")
        wr.writerow(nt.TSV_COLUMNS)
        wr.writerow([7, "Legged Robot", "['Geometric Terrain', 'Visibility']", "[[1,2],[3,4]]", "", "[[1, 2], [3, 4]]"])
        wr.writerow([8, "Wheeled Robot", "['Visibility']", "", "", "[]"])
    rows = nt.read_predictions(p)
    assert rows[0].sample_id == "7" and rows[0].category == ["Geometric Terrain", "Visibility"]
    np.testing.assert_array_equal(rows[0].prediction, [[1, 2], [3, 4]])
    assert rows[1].prediction is None
    assert json.loads(open(p).read().splitlines()[1].split("\t")[-1]) == [[1, 2], [3, 4]]


def test_palette_mask_decodes_to_label_indices():
    Image = pytest.importorskip("PIL.Image")
    import io

    labels = np.array([[6, 8, 13], [55, 0, 64]], np.uint8)
    im = Image.fromarray(labels, mode="P")
    im.putpalette(list(np.random.default_rng(0).integers(0, 255, 768)))  # colours unrelated to the ids
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    got = nt.decode_image({"bytes": buf.getvalue(), "path": None}, field="segmentation_mask", unchanged=True)
    np.testing.assert_array_equal(got, labels)
    with pytest.raises(ValueError, match="segmentation_mask"):
        nt.decode_image({"bytes": b"not a png", "path": None}, field="segmentation_mask", unchanged=True)


def test_loader_names_missing_columns(tmp_path):
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    pq.write_table(pa.table({"sample_id": ["x"]}), tmp_path / "bad.parquet")
    with pytest.raises(ValueError, match="missing column"):
        nt.load_navitrace(tmp_path / "bad.parquet")


def test_dtw_one_point_visits_every_cell():
    # for 1 x M the only warping path visits every cell: the sum of all distances
    b = np.array([(0.0, float(j)) for j in range(4)])
    assert nt.dtw(np.zeros((1, 2)), b) == pytest.approx(0 + 1 + 2 + 3)


def test_cli_scores_a_navitrace_prediction_file(tmp_path, capsys):
    import argparse

    from ctjax.commands import eval as eval_cmd

    mask = np.full((40, 48), FREE, np.uint8)
    mask[:, :10] = WALL
    gt = [[[24.0, 39.0], [24.0, 5.0]]]
    _write_parquet(tmp_path / "validation.parquet", [{
        "sample_id": "s1", "task": "Go.", "embodiments": ["Human", "Legged Robot"],
        "image": {"bytes": _png(np.zeros((40, 48, 3), np.uint8)), "path": None},
        "segmentation_mask": {"bytes": _png(mask), "path": None},
        "ground_truth": {"Human": gt, "Legged Robot": gt, "Wheeled Robot": None, "Bicycle": None},
        "category": ["Visibility"],
    }])
    pred = np.array([[20.0, 39.0], [22.0, 5.0]])
    nt.write_predictions(tmp_path / "p.tsv", [nt.PredictionRow("s1", "Human", ["Visibility"], prediction=pred),
                                             nt.PredictionRow("s1", "Legged Robot", ["Visibility"])])
    parser = argparse.ArgumentParser()
    eval_cmd.add_arguments(parser)
    args = parser.parse_args(["--navitrace-predictions", str(tmp_path / "p.tsv"), "--navitrace-data",
                              str(tmp_path / "validation.parquet"), "--out", str(tmp_path / "o"), "--no-progress"])
    assert eval_cmd.run(args) == 0
    table = json.loads((tmp_path / "o" / "navitrace.json").read_text())
    want = (3234.75 - reference_raw(pred, gt, mask, 0)) / 3234.75 * 100  # real NaviTrace: the official constant
    assert table["rows"][0]["values"]["Total Score"] == pytest.approx(want)
    assert table["normaliser"]["value"] == 3234.75
    assert table["rows"][0]["invalid"] == 1 and table["rows"][0]["values"]["Legged Robot"] is None
    assert "invalid predictions: 1" in capsys.readouterr().out
