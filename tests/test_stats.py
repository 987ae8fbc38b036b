"""Benchmark statistics against independent oracles: the exact bootstrap distribution by enumeration of
every resample (tiny S), the normal approximation (large S), hand-computed seed aggregates."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from ctjax.eval import stats, tables
from ctjax.eval.report import BenchmarkReport

EMB = ["Human", "Legged Robot", "Wheeled Robot", "Bicycle"]


def exact_bootstrap(diff):
    """Every one of the S**S equally likely resamples (samples without a pair dropped first), its
    statistic sum / count over the drawn samples' pairs."""
    d = np.asarray(diff, float).reshape(len(diff), -1)
    ok = np.isfinite(d)
    keep = ok.any(1)
    sums, counts = np.where(ok, d, 0).sum(1)[keep], ok.sum(1)[keep]
    s = len(sums)
    return np.array([sums[list(idx)].sum() / counts[list(idx)].sum()
                     for idx in itertools.product(range(s), repeat=s)])


def test_bootstrap_distribution_matches_enumeration_of_every_resample():
    # 5 samples x 3 embodiments, some pairs missing (a cluster bootstrap of a ratio)
    diff = np.array([[1.0, 2.0, np.nan], [-3.0, np.nan, np.nan], [0.5, 4.0, 6.0], [np.nan] * 3, [2.0, -1.0, 0.0]])
    exact = np.sort(exact_bootstrap(diff))  # 4**4 = 256 resamples: the sample without pairs is dropped
    assert len(exact) == 256
    n = 20_000
    reps = stats.bootstrap_replicates(diff, n_boot=n, seed=1)
    # Kolmogorov distance of the empirical CDF to the exact one: DKW gives P(> 0.02) <= 2 exp(-2 n 0.02^2) = 2e-7
    grid = np.unique(exact)
    f_exact = np.searchsorted(exact, grid, side="right") / len(exact)
    f_emp = np.searchsorted(np.sort(reps), grid, side="right") / n
    assert np.abs(f_exact - f_emp).max() < 0.02
    assert set(np.round(reps, 12)) <= set(np.round(exact, 12))  # every replicate is a possible resample
    # the point estimate is sum / count of all pairs; the interval's ends are the exact distribution's
    # 2.5 % and 97.5 % points within the same CDF tolerance
    iv = stats.bootstrap_interval(diff, n_boot=n, seed=1)
    valid = diff[np.isfinite(diff)]
    assert iv["estimate"] == pytest.approx(valid.mean(), rel=1e-15) and (iv["samples"], iv["pairs"]) == (4, 9)
    for q, end in ((0.025, iv["lo"]), (0.975, iv["hi"])):
        assert np.mean(exact < end) <= q + 0.02 and np.mean(exact <= end) >= q - 0.02


def test_bootstrap_interval_matches_the_normal_approximation_for_many_samples():
    rng = np.random.default_rng(0)
    s = 2000
    d = rng.normal(1.5, 4.0, s)
    iv = stats.bootstrap_interval(d, n_boot=4000, seed=2)
    se = d.std(ddof=1) / math.sqrt(s)
    # Monte Carlo error of the 2.5 % quantile of 4000 replicates: sqrt(p (1 - p) / n) / phi(1.96) = 0.042 se;
    # the bootstrap distribution of a mean of 2000 normal draws is normal to far less: 0.2 se is ~5 sigma
    assert iv["lo"] == pytest.approx(d.mean() - 1.959964 * se, abs=0.2 * se)
    assert iv["hi"] == pytest.approx(d.mean() + 1.959964 * se, abs=0.2 * se)
    assert iv["estimate"] == pytest.approx(d.mean(), rel=1e-12)
    # the 90 % interval's half-width in se: 1.645 (Monte Carlo error ~0.024 se; 0.12 is 5 sigma)
    iv90 = stats.bootstrap_interval(d, n_boot=4000, seed=2, level=0.90)
    assert (iv90["hi"] - iv90["lo"]) / (2 * se) == pytest.approx(1.644854, abs=0.12)


def test_bootstrap_is_seeded():
    d = np.random.default_rng(3).normal(size=(50, 4))
    a = stats.bootstrap_replicates(d, n_boot=500, seed=7)
    np.testing.assert_array_equal(a, stats.bootstrap_replicates(d, n_boot=500, seed=7))
    assert not np.array_equal(a, stats.bootstrap_replicates(d, n_boot=500, seed=8))
    assert np.isnan(stats.bootstrap_interval(np.full((3, 2), np.nan), n_boot=10)["estimate"])
    with pytest.raises(ValueError, match="n_boot"):
        stats.bootstrap_replicates(d, n_boot=0)
    with pytest.raises(ValueError, match="level"):
        stats.bootstrap_interval(d, level=95)


def _report(raw, has_gt=None, normaliser=100.0):
    s = next(iter(raw.values())).shape[0]
    return BenchmarkReport(methods=list(raw), sample_ids=[str(i) for i in range(s)], embodiments=EMB,
                           categories=[("Visibility",)] * s, raw=raw,
                           has_gt=np.ones((s, 4), bool) if has_gt is None else has_gt, normaliser=normaliser)


def test_paired_bootstrap_on_a_report_pairs_samples_and_columns():
    rng = np.random.default_rng(4)
    s = 60
    base = rng.uniform(20, 80, (s, 4))
    raw = {tables.VL_TRACER: base, tables.CROSSTRACER: base - rng.normal(5, 2, (s, 4))}  # lower raw: better
    raw[tables.CROSSTRACER][0, 2] = np.nan  # an invalid prediction: that pair leaves the comparison
    has = np.ones((s, 4), bool)
    has[1, 0] = False
    raw[tables.VL_TRACER][1, 0] = raw[tables.CROSSTRACER][1, 0] = np.nan
    rep = _report(raw, has)
    res = stats.paired_bootstrap(rep, tables.CROSSTRACER, tables.VL_TRACER, n_boot=2000, seed=0)
    diff = rep.scores(tables.CROSSTRACER) - rep.scores(tables.VL_TRACER)  # normaliser 100: diff = raw gap
    tot = res["columns"][tables.TOTAL]
    assert tot["estimate"] == pytest.approx(np.nanmean(diff), rel=1e-12) and tot["pairs"] == s * 4 - 2
    assert 0 < tot["lo"] < tot["estimate"] < tot["hi"]
    for j, e in enumerate(EMB):
        col = res["columns"][e]
        assert col["estimate"] == pytest.approx(np.nanmean(diff[:, j]), rel=1e-12)
        assert col["samples"] == s - (j in (0, 2))
        want = stats.bootstrap_interval(diff[:, j], n_boot=2000, seed=0)
        assert (col["lo"], col["hi"]) == (want["lo"], want["hi"])
    assert res["comparison"] == f"{tables.CROSSTRACER} - {tables.VL_TRACER}"
    # the per-embodiment intervals are wider than the total's (a quarter of the pairs each)
    assert all(res["columns"][e]["hi"] - res["columns"][e]["lo"] > tot["hi"] - tot["lo"] for e in EMB)
    # compare() runs the comparisons that the report can answer
    assert [c["comparison"] for c in stats.compare(rep, n_boot=100)] == [res["comparison"]]
    with pytest.raises(KeyError, match="not in the report"):
        stats.paired_bootstrap(rep, tables.CROSSTRACER_GOAL, tables.CROSSTRACER)


def test_aggregate_seeds_mean_std_and_range_by_hand():
    def table(vals):
        return {"columns": [tables.TOTAL, "Human"], "rows": [{"method": m, "values": v} for m, v in vals.items()],
                "normaliser": {"value": 10.0}}

    tabs = [table({"A": {tables.TOTAL: 1.0, "Human": 2.0}, "B": {tables.TOTAL: 5.0, "Human": math.nan}}),
            table({"A": {tables.TOTAL: 3.0, "Human": 4.0}, "B": {tables.TOTAL: 7.0, "Human": 1.0}}),
            table({"A": {tables.TOTAL: 8.0, "Human": 6.0}})]
    agg = stats.aggregate_seeds(tabs, labels=[0, 1, 2])
    a, b = agg["rows"]
    assert a["mean"][tables.TOTAL] == pytest.approx(4.0)
    assert a["std"][tables.TOTAL] == pytest.approx(math.sqrt(((1 - 4) ** 2 + (3 - 4) ** 2 + (8 - 4) ** 2) / 2))
    assert (a["min"][tables.TOTAL], a["max"][tables.TOTAL], a["n"][tables.TOTAL]) == (1.0, 8.0, 3)
    assert (b["n"][tables.TOTAL], b["mean"][tables.TOTAL]) == (2, 6.0)  # seed 2 has no B row
    assert b["n"]["Human"] == 1 and math.isnan(b["std"]["Human"])  # one value: no spread
    md = tables.seeds_markdown(agg).splitlines()
    assert md[0] == "| Method | Total Score | Human | Seeds |"
    assert md[2] == f"| A | 4.00 ± {a['std'][tables.TOTAL]:.2f} | 4.00 ± 2.00 | 3 |"
    assert md[3] == "| B | 6.00 ± 1.41 | 1.00 | 2 |"
    assert "[1.00..8.00]" in tables.seeds_markdown(agg, show_range=True)
    with pytest.raises(ValueError, match="labels"):
        stats.aggregate_seeds(tabs, labels=[0])
    # reports work too: their calibrated tables
    rep = _report({"A": np.full((3, 4), 40.0)})
    agg2 = stats.aggregate_seeds([rep, rep])
    assert agg2["rows"][0]["mean"][tables.TOTAL] == pytest.approx(60.0) and agg2["rows"][0]["std"]["Human"] == 0.0


def test_aggregate_seeds_carries_the_extra_columns(tmp_path):
    def table(total, sel):
        return {"columns": [tables.TOTAL], "extra_columns": [tables.SELECTION],
                "rows": [{"method": "A", "values": {tables.TOTAL: total}, "extra": {tables.SELECTION: sel}}]}

    agg = stats.aggregate_seeds([table(1.0, 50.0), table(3.0, 70.0), table(2.0, None)])
    assert agg["columns"] == [tables.TOTAL] and agg["extra_columns"] == [tables.SELECTION]
    row = agg["rows"][0]
    assert row["mean"][tables.SELECTION] == pytest.approx(60.0) and row["n"][tables.SELECTION] == 2
    assert row["std"][tables.SELECTION] == pytest.approx(math.sqrt(200.0))
    assert tables.seeds_markdown(agg).splitlines()[0] == "| Method | Total Score | Seeds |"  # the first as before
    md = tables.write_seed_tables(agg, None, tmp_path)[0].read_text()
    assert "### Object selection and description tiers" in md and "60.00 ± 14.14" in md
    assert "extra_columns" not in stats.aggregate_seeds([{"columns": [tables.TOTAL], "rows": []}])


def test_interval_table_and_seed_files(tmp_path):
    iv = {"estimate": 5.6, "lo": 1.25, "hi": 9.0, "samples": 40, "pairs": 160}
    neg = {"estimate": -0.5, "lo": -2.0, "hi": 1.0, "samples": 40, "pairs": 160}
    res = {"comparison": "CrossTracer - VL-Tracer", "level": 0.95, "n_boot": 1000, "bootstrap_seed": 0,
           "official": False,
           "columns": {tables.TOTAL: iv, **{e: neg for e in EMB}}}
    md = tables.intervals_markdown({0: [res], 1: [res]}).splitlines()
    assert md[0] == "| Comparison | Seed | Total Score | Bicycle | Human | Legged Robot | Wheeled Robot | Samples |"
    assert md[2] == ("| CrossTracer - VL-Tracer | 0 | +5.60 [+1.25, +9.00] * | -0.50 [-2.00, +1.00] | "
                     "-0.50 [-2.00, +1.00] | -0.50 [-2.00, +1.00] | -0.50 [-2.00, +1.00] | 40 |")
    assert md[3].startswith("| CrossTracer - VL-Tracer | 1 |")
    assert tables.intervals_markdown([res]).splitlines()[2].startswith("| CrossTracer - VL-Tracer | - |")
    agg = stats.aggregate_seeds([_report({"A": np.full((2, 4), 50.0)})])
    paths = tables.write_seed_tables(agg, {0: [res]}, tmp_path)
    assert [p.name for p in paths] == ["seeds.md", "seeds.json"] and "+5.60" in paths[0].read_text()
    assert not list(tmp_path.glob("*.tmp"))
