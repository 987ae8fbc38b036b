"""The synthetic NaviTrace-style benchmark as a library. Computing and writing are two steps:
``evaluate_run`` (what ``ctjax eval`` computes: a ``BenchmarkRun``, no file written) and
``write_outputs(run, out)`` (its tables, report, intervals, figures, recording and closed loop);
``run_benchmark`` is the two in a row. Also ``score_navitrace`` (a real NaviTrace prediction file) and
``aggregate_reports`` (several seeds).

    from ctjax.eval import benchmark
    result = benchmark.run_benchmark("data", run="runs/crosstracer", out="eval")   # tables, figures, JSON
    res = benchmark.evaluate_run("data", run="runs/crosstracer")                   # the same, in memory
    report = benchmark.evaluate(benchmark.open_split("data", "test"), benchmark.load_model_methods(RUN),
                                train_split=benchmark.open_split("data", "train"))   # BenchmarkReport

The parts, each in its own module and re-exported here:

* ``ctjax.eval.scoring``: ``evaluate(split, methods, train_split=...) -> BenchmarkReport`` (``ctjax.eval.report``),
  the given methods plus the reference rows (``ctjax.eval.baselines``: vertical centre line, constant trace =
  mean of the TRAINING labels, straight line to the goal pixel, planner reference), scored with NaviTrace's
  formula and a normaliser calibrated on the split (the vertical centre line's mean raw score: that line
  scores 0 on average, a perfect trace 100); the official-normaliser total is a second column. The report
  keeps every (sample, embodiment) raw error, so ``ctjax.eval.stats`` computes paired bootstrap intervals and
  seed aggregates from it. Its runner ``evaluate_methods``, the ground truths, the embodiment spread.
* ``ctjax.eval.methods``: the model rows of a trained run (``methods_from_model``, ``load_model_methods``,
  ``no_words_method``, ``trained_methods``).

The seam between the benchmark and the models is ``evaluate_methods(dataset_split, methods)``: a method
maps a batch (a dict, below) to pixel traces ``[B, E, N, 2]`` at the resolution of ``batch["seg"]``
(``[x, y] = [col, row]``, centres at half-integers). Batch keys: ``rgb u8[B,R,R,3]``, ``rgb64``,
``instruction list[str]``, ``goal_px f32[B,2]``, ``start_px f32[B,2]`` (pixels at R), ``seg u8[B,R,R]``,
``categories list[list[str]]``, the ground truths ``ref_traces f32[B,E,N,2]`` and ``grid_traces
f32[B,E,N,2]`` (normalised [-1,1], NaN where absent), ``cost_maps f32[B,E,64,64]`` (the labeler's, or
``data_pipeline.costmap.cost_maps(seg64)`` for unlabeled samples) and whatever else the samples carry
(``seg64``, ``t_init``, ``label_status``, camera fields).

Ground truths scored against (the issue's "labeler, and an optimal grid planner as a second GT"), in this
order: the labeler's trace (``ref_traces[e]`` unless ``label_status[e]`` is 1 "no path" or 5 "no free
space", or the trace is not finite), then the optimal 8-connected grid path of
``data_pipeline.grid_planner`` on the embodiment's cost map (``grid_reference_traces``). A (sample,
embodiment) with neither is skipped and counted.

Bad input raises ``ctjax.errors.UserError`` (a ValueError) naming the argument and the expected form.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ctjax.config import load_config
from ctjax.conventions import xy_to_px
from ctjax.embodiments import navitrace_name
from ctjax.errors import UserError
from ctjax.eval import closed_loop, figures, navitrace, stats, tables
from ctjax.eval import report as report_mod
from ctjax.eval.baselines import (BUILTIN_METHODS, N_POINTS, BatchMethod, constant_trace, planner_reference,
                                  reference_methods, straight_line, train_mean_traces, vertical_line)
from ctjax.eval.methods import (load_model, load_model_methods, methods_from_model, no_words_method,
                                trained_methods)
from ctjax.eval.report import BenchmarkReport
from ctjax.eval.scoring import (collate, cost_differs, embodiment_spread, evaluate, evaluate_methods,
                                grid_reference_traces, ground_truths_px)
from data_pipeline.costmap import cost_maps as labeler_cost_maps
from data_pipeline.dataset import SplitView, open_split

__all__ = [
    "BUILTIN_METHODS", "N_POINTS", "BatchMethod", "BenchmarkReport", "BenchmarkRun", "FigureInputs", "SplitView",
    "aggregate_reports", "collate", "constant_trace", "cost_differs", "embodiment_spread", "evaluate",
    "evaluate_methods", "evaluate_run", "grid_reference_traces", "ground_truths_px", "load_model",
    "load_model_methods", "methods_from_model", "no_words_method", "open_split", "planner_reference",
    "reference_methods", "run_benchmark", "score_navitrace", "straight_line", "train_mean_traces",
    "trained_methods", "vertical_line", "write_outputs",
]

# Row names (one home: ctjax.eval.tables)
VERTICAL, CONSTANT, STRAIGHT, PLANNER = tables.VERTICAL, tables.CONSTANT, tables.STRAIGHT, tables.PLANNER
VL_TRACER, CROSSTRACER = tables.VL_TRACER, tables.CROSSTRACER
VL_TRACER_GOAL, CROSSTRACER_GOAL = tables.VL_TRACER_GOAL, tables.CROSSTRACER_GOAL
CLOSED_LOOP_DEFAULT = (VL_TRACER, CROSSTRACER)


# ---------------------------------------------------------------- the benchmark of `ctjax eval`


@dataclasses.dataclass(eq=False)
class BenchmarkRun:
    """What ``evaluate_run`` computed (and ``write_outputs`` wrote; ``score_navitrace``, ``aggregate_reports``).

    report        the ``BenchmarkReport`` (None for ``aggregate_reports``); ``report.table`` is the table.
    intervals     paired bootstrap intervals (``stats.compare``; ``{label: [...]}`` for aggregates).
    closed_loop   ``closed_loop.evaluate_closed_loop``'s result, or None.
    out           the output directory (None until written); ``files`` the paths written into it.
    text          the summary ``ctjax eval`` prints, one entry per ``print``.
    notes         warnings (e.g. the constant trace left out), also in ``report.meta["notes"]``.
    figures       what ``write_outputs`` draws and records (``FigureInputs``), None for the other entry points.
    """

    out: Path | None
    report: BenchmarkReport | None = None
    intervals: Any = None
    closed_loop: dict | None = None
    files: list[Path] = dataclasses.field(default_factory=list)
    text: list[str] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)
    aggregate: dict | None = None
    figures: FigureInputs | None = None

    def summary(self) -> str:
        return "\n".join(self.text)


class FigureInputs(NamedTuple):
    """The computed inputs of ``write_outputs``' figures and recording: each method's bootstrap interval
    (error bars; None with bootstrap 0) from ``n_boot`` replicates, the first evaluated sample (the
    four-embodiment figures) and the records of ``eval.rrd``."""

    error_bars: dict | None
    n_boot: int
    first: Mapping
    recording: list[dict]


def _rerun_samples(split, result: BenchmarkReport, k: int) -> list[dict]:
    out = []
    for i in range(min(k, len(result.sample_ids))):
        s = split[i]
        h, w = np.asarray(s["seg"]).shape[:2]
        cost = s.get("cost_maps")
        if cost is None and s.get("seg64") is not None:
            cost = labeler_cost_maps(np.asarray(s["seg64"]))
        rec = {"image": np.asarray(s["rgb"]), "seg": s["seg"], "cost_maps": cost,
               "predicted": {m: p[i] for m, p in result.predictions.items() if m != PLANNER},
               "sample_id": result.sample_ids[i]}
        if s.get("t_init") is not None:
            rec["initial"] = xy_to_px(s["t_init"], w, h)
        if s.get("ref_traces") is not None:
            rec["reference"] = xy_to_px(s["ref_traces"], w, h)
        rec["scores"] = {m: [r.score for r in rows if r.sample_id == result.sample_ids[i]]
                         for m, rows in result.rows.items()}
        out.append(rec)
    return out


def _run_seed(run) -> int | None:
    """The training seed of a run (``RUN/config.toml``), for the report's provenance; None if unknown."""
    if run is None or not (Path(run) / "config.toml").exists():
        return None
    try:
        return int(load_config(Path(run) / "config.toml").train.seed)
    except Exception:  # noqa: BLE001 - provenance only
        return None


def open_test_and_references(data, split: str, train_split: str) -> tuple[SplitView, dict[str, BatchMethod], list[str]]:
    """(the evaluated split, the reference rows, notes): the constant trace is the mean of ``train_split``'s
    labels, left out with a note when that split has none (an unlabeled dataset: the other rows still count)."""
    if train_split == split:
        raise UserError(f"train_split {train_split}: is the evaluated split; the constant trace is the mean of "
                        "the TRAINING labels")
    try:
        test = open_split(data, split)
    except (OSError, ValueError, KeyError) as e:  # DatasetError is a ValueError
        raise UserError(f"data {data} split {split}: {e}") from e
    if len(test) == 0:
        raise UserError(f"split {split}: no samples in {data}")
    notes = []
    try:
        train = open_split(data, train_split)
        if len(train) == 0:
            raise ValueError("no samples")
        references = reference_methods(train)
    except (OSError, ValueError, KeyError) as e:  # e.g. an unlabeled dataset: the other rows still make sense
        references = reference_methods(None)
        notes.append(f"constant trace left out: train_split {train_split}: {e}")
    return test, references, notes


def add_embodiment_spread(report: BenchmarkReport) -> BenchmarkReport:
    """``report.table["embodiment_spread"]`` (``embodiment_spread`` of every method) when the cost maps are known."""
    if report.cost_differs is not None:
        report.table["embodiment_spread"] = {m: embodiment_spread(p, report.cost_differs)
                                             for m, p in report.predictions.items()}
    return report


def closed_loop_of(report: BenchmarkReport, split, methods: Sequence[str], *, samples: int, trials: int,
                   convention: str = "opencv", fallback: bool = True, progress: bool = True) -> dict | None:
    """SR / SPL / STT of the report's predictions of ``methods`` (those it has; the straight line when it
    has none of them and ``fallback``, else None) on the first ``samples`` evaluated scenes of ``split``."""
    chosen = {m: report.predictions[m] for m in methods if m in report.predictions}
    if not chosen and not fallback:
        return None
    chosen = chosen or {STRAIGHT: report.predictions[STRAIGHT]}
    n = min(len(report.sample_ids), max(1, samples))
    scenes = [split[i] for i in range(n)]
    try:
        return closed_loop.evaluate_closed_loop({m: np.asarray(p)[:n] for m, p in chosen.items()}, scenes,
                                                n_trials=trials, convention=convention, progress=progress)
    except (KeyError, ValueError) as e:
        raise UserError(f"closed loop: {e}") from e


def evaluate_run(
    data: str | os.PathLike,
    *,
    run: str | os.PathLike | None = None,
    goal_pose_run: str | os.PathLike | None = None,
    methods: Mapping[str, BatchMethod] | None = None,
    baselines_only: bool = False,
    no_words: bool = False,
    split: str = "test",
    train_split: str = "train",
    batch_size: int = 16,
    max_samples: int | None = None,
    grid_gt: bool = True,
    score_resolution: int | None = None,
    bootstrap: int = 10_000,
    bootstrap_seed: int = 0,
    comparisons: Sequence[tuple[str, str]] = stats.DEFAULT_COMPARISONS,
    closed_loop_eval: bool = False,
    closed_loop_methods: Sequence[str] | str = CLOSED_LOOP_DEFAULT,
    trials: int = 5,
    closed_loop_samples: int = 200,
    camera_convention: str = "opencv",
    rerun: int = 16,
    progress: bool = True,
) -> BenchmarkRun:
    """The benchmark of ``ctjax eval RUN --data DIR`` computed, no file written (``write_outputs`` writes it):
    the report, the paired intervals, the figures' inputs, the closed loop and the text to print.

    data: dataset directory (``ctjax generate`` + ``ctjax label``); ``split`` is evaluated, the mean labels of
    ``train_split`` make the constant-trace row (left out, with a note, if that split has no labels).
    run: run directory of ``ctjax train`` whose model gives the trained rows (``methods.trained_methods``);
    goal_pose_run: a second run whose model gives the two "w/ goal pose" rows instead;
    methods: further rows ``{name: callable(batch) -> pixel traces [B, E, N, 2]}`` (after the trained ones);
    baselines_only: only the reference rows (then ``run`` is not needed); no_words: also ``run``'s
    VL-Tracer given the image alone (row ``tables.NO_WORDS``).
    batch_size, max_samples, grid_gt, score_resolution: ``evaluate_methods``'.
    bootstrap: paired bootstrap replicates for the intervals of ``comparisons`` (0: none), drawn from
    ``bootstrap_seed``.
    closed_loop_eval: also execute traces (SR / SPL / STT) of ``closed_loop_methods`` (names, or one
    comma-separated string; the straight line when none of them was evaluated) on the first ``closed_loop_samples`` samples, ``trials`` perturbed starts each.
    rerun: record the first ``rerun`` samples in ``eval.rrd`` (0: none).

    Raises ``UserError`` naming the argument on bad input.
    """
    if train_split == split:
        raise UserError(f"train_split {train_split}: is the evaluated split; the constant trace is the mean of "
                        "the TRAINING labels")
    if bootstrap < 0:
        raise UserError(f"bootstrap {bootstrap}: expected a number of replicates >= 0")
    rows: dict[str, BatchMethod] = {}
    if not baselines_only:
        if not run:
            raise UserError("run: required to evaluate the trained methods (or pass baselines_only=True)")
        rows.update(trained_methods(run, goal_pose_run, no_words=no_words))
    rows.update(methods or {})
    test, references, notes = open_test_and_references(data, split, train_split)
    meta = {"data": str(data), "split": split, "train_split": train_split, "run": None if run is None else str(run),
            "goal_pose_run": None if goal_pose_run is None else str(goal_pose_run), "grid_gt": grid_gt,
            "notes": notes}
    seed = _run_seed(run)
    if seed is not None:
        meta["seed"] = seed
    result = evaluate(test, {**references, **rows}, references=False, batch_size=batch_size, grid_gt=grid_gt,
                      max_samples=max_samples, score_resolution=score_resolution, progress=progress, meta=meta)
    res = BenchmarkRun(out=None, report=add_embodiment_spread(result), notes=list(notes))
    res.intervals = stats.compare(result, comparisons, n_boot=bootstrap, seed=bootstrap_seed) if bootstrap > 0 else []
    n_boot = min(bootstrap, 2_000)
    res.figures = FigureInputs(
        error_bars=stats.method_intervals(result, n_boot=n_boot, seed=bootstrap_seed) if n_boot > 0 else None,
        n_boot=n_boot, first=test[0], recording=_rerun_samples(test, result, rerun) if rerun > 0 else [])
    res.text += _summary_text(result, res.intervals)
    if closed_loop_eval:
        names = closed_loop_methods.split(",") if isinstance(closed_loop_methods, str) else closed_loop_methods
        res.closed_loop = closed_loop_of(result, test, [m.strip() for m in names if m.strip()],
                                         samples=closed_loop_samples, trials=trials, convention=camera_convention,
                                         progress=progress)
        res.text.append(tables.closed_loop_markdown(res.closed_loop))
    return res


def _summary_text(result: BenchmarkReport, intervals: list) -> list[str]:
    """What ``ctjax eval`` prints of a report: the tables, the sample count, the intervals, the spread."""
    text = [tables.to_markdown(result.table)]
    if tables.extra_markdown(result.table):
        text.append(tables.extra_markdown(result.table))
    text.append(f"{len(result.sample_ids)} samples, {result.skipped} (sample, embodiment) pairs without ground "
                "truth skipped")
    if intervals:
        text.append(tables.intervals_markdown({str(result.meta.get("seed", "-")): intervals}))
    for m, sp in result.table.get("embodiment_spread", {}).items():
        text.append(f"{m}: traces differ by {sp['differing_cost']:.2f} px between embodiments whose cost maps "
                    f"differ ({sp['pairs_differing']} pairs), {sp['equal_cost']:.2f} px where they are equal "
                    f"({sp['pairs_equal']})")
    return text


def write_outputs(res: BenchmarkRun, out: str | os.PathLike) -> BenchmarkRun:
    """Write what ``evaluate_run`` computed into ``out``: ``table.md``, ``table.json``, ``report.json``,
    ``intervals.md`` / ``.json``, bar charts, four-embodiment figures, ``eval.rrd`` and, with a closed loop,
    ``closed_loop.md`` / ``.json``; records them in ``res.files`` and the last line of ``res.text``."""
    out = Path(out)
    result, intervals = res.report, res.intervals
    res.out = out
    md, js = tables.write_table(result.table, out)
    rep_path = result.save(out / "report.json")
    res.files += [md, js, rep_path]
    if intervals:
        (out / "intervals.md").write_text(tables.intervals_markdown({str(result.meta.get("seed", "-")): intervals}),
                                          encoding="utf-8")
        (out / "intervals.json").write_text(json.dumps(tables.json_safe(intervals), indent=2, allow_nan=False) + "\n",
                                            encoding="utf-8")
        res.files += [out / "intervals.md", out / "intervals.json"]
    res.files += _write_figures(result, res.figures, intervals, out)
    if res.figures.recording:
        res.files.append(figures.write_rerun(out / "eval.rrd", res.figures.recording))
    if res.closed_loop is not None:
        (out / "closed_loop.json").write_text(json.dumps(tables.json_safe(res.closed_loop), indent=2) + "\n")
        (out / "closed_loop.md").write_text(tables.closed_loop_markdown(res.closed_loop))
        res.files += [out / "closed_loop.json", out / "closed_loop.md"]
    res.text.append(f"wrote {md}, {js}, {rep_path.name} and figures into {out}")
    return res


def run_benchmark(data: str | os.PathLike, *, out: str | os.PathLike | None = None,
                  run: str | os.PathLike | None = None, **kwargs) -> BenchmarkRun:
    """The benchmark of ``ctjax eval RUN --data DIR``: ``evaluate_run`` (its arguments), then ``write_outputs``
    into ``out`` (default ``RUN/eval``, or ``./eval`` without ``run``). Returns the ``BenchmarkRun``;
    raises ``UserError`` naming the argument on bad input."""
    out = Path(out) if out else (Path(run) / "eval" if run else Path("eval"))
    return write_outputs(evaluate_run(data, run=run, **kwargs), out)


def _write_figures(result: BenchmarkReport, fig: FigureInputs, intervals: list, out: Path) -> list[Path]:
    """The PNGs of ``write_outputs``: score bars (total and embodiments; categories) with each method's
    bootstrap interval as error bars, the paired intervals, object selection when the table has it, and
    one four-embodiment figure per method on the first sample."""
    err, first = fig.error_bars, fig.first
    note = (f"Error bars: 95 % bootstrap interval of the mean over the {len(result.sample_ids)} test samples "
            f"({fig.n_boot} replicates)." if err else "No error bars (bootstrap 0).")
    cap = f"Calibrated score: the vertical centre line scores 0 on average, a ground-truth trace 100. {note}"
    files = [figures.bar_chart(result.table, out / "bars_embodiments.png", columns=tables.COLUMNS[:5], intervals=err,
                               title="NaviTrace score (calibrated): total and per embodiment", caption=cap),
             figures.bar_chart(result.table, out / "bars_categories.png", columns=tables.COLUMNS[5:], intervals=err,
                               title="NaviTrace score (calibrated) per scenario category", caption=cap, max_panels=4)]
    if intervals:
        files.append(figures.intervals_chart(intervals, out / "intervals.png"))
    sel = figures.object_selection_chart(result.table, out / "object_selection.png", max_panels=4)
    if sel is not None:
        files.append(sel)
    for m, p in result.predictions.items():
        safe = "".join(ch if ch.isalnum() else "_" for ch in m)
        files.append(figures.four_embodiments_figure(
            np.asarray(first["rgb"]), p[0], out / f"four_embodiments_{safe}.png", title=m,
            instruction=first.get("instruction") or None, goal_px=first.get("goal_px")))
    return files


# ---------------------------------------------------------------- real NaviTrace predictions, seed aggregates


def _check_prediction_rows(preds, samples, path) -> str | None:
    """Why a prediction file cannot be scored against `samples` (None if it can): a row whose sample_id is
    not in the data, a row whose embodiment's ground truth is hidden, or the same (sample_id, embodiment)
    twice (it would be counted twice)."""
    seen: dict[tuple[str, str], int] = {}
    for row, p in enumerate(preds, start=1):  # data rows of the TSV, after its header
        if p.sample_id not in samples:
            return (f"predictions {path} row {row}: sample_id {p.sample_id!r} is not in the NaviTrace data "
                    f"({len(samples)} samples); expected the ids of the parquet files given")
        name = navitrace_name(p.embodiment)
        if samples[p.sample_id].ground_truth.get(name) is None:
            return (f"predictions {path} row {row}: sample {p.sample_id!r} has no public ground truth "
                    f"for {name!r} (hidden test split?); only samples with ground truth can be scored locally")
        key = (p.sample_id, name)
        if key in seen:
            return (f"predictions {path} row {row}: a second prediction for sample {p.sample_id!r}, "
                    f"{name!r} (first in row {seen[key]}); expected one row per sample and embodiment")
        seen[key] = row
    return None


def score_navitrace(predictions: str | os.PathLike, data: str | os.PathLike, *, out: str | os.PathLike = "eval",
                    progress: bool = True) -> BenchmarkRun:
    """Score a NaviTrace prediction TSV (``predictions``) against NaviTrace parquet ``data`` (file or
    directory) with the official normaliser; writes ``OUT/navitrace.md`` / ``.json``, ``navitrace_bars.png``
    and ``navitrace_scores.tsv``. The table is ``BenchmarkRun.aggregate``."""
    out = Path(out)
    try:
        preds = navitrace.read_predictions(predictions)
        samples = navitrace.load_navitrace(data)
    except (OSError, ValueError) as e:
        raise UserError(str(e)) from e
    problem = _check_prediction_rows(preds, samples, predictions)
    if problem:
        raise UserError(problem)
    scored = navitrace.score_predictions(preds, samples, progress=progress)
    name = Path(predictions).stem
    table = tables.build_table({name: scored}, normaliser={"value": navitrace.MAX_RAW, "kind": "official NaviTrace"})
    md, js = tables.write_table(table, out, stem="navitrace")  # creates out
    figures.bar_chart(table, out / "navitrace_bars.png")
    with open(out / "navitrace_scores.tsv", "w", encoding="utf-8") as f:
        f.write("sample_id\tembodiment\tscore\n")
        for r in scored:
            f.write(f"{r.sample_id}\t{r.embodiment}\t{'' if math.isnan(r.score) else repr(r.score)}\n")
    return BenchmarkRun(out=out, aggregate=table, files=[md, js, out / "navitrace_bars.png", out / "navitrace_scores.tsv"],
                        text=[tables.to_markdown(table),
                              f"invalid predictions: {table['rows'][0]['invalid']}; wrote {md}, {js}"])


def aggregate_reports(reports: Sequence[str | os.PathLike], *, out: str | os.PathLike = "eval",
                      bootstrap: int = 10_000, bootstrap_seed: int = 0) -> BenchmarkRun:
    """Aggregate the ``report.json`` of several seeds' runs into ``OUT/seeds.md`` / ``.json`` (mean ± std,
    min..max per cell; paired intervals per seed unless ``bootstrap`` is 0) and ``seeds_bars.png`` /
    ``seeds_intervals.png``. ``BenchmarkRun.aggregate`` is
    ``stats.aggregate_seeds``' result, ``intervals`` ``{seed label: [...]}``."""
    if not reports:
        raise UserError("reports: empty; expected the report.json of one or more `ctjax eval` runs")
    if bootstrap < 0:
        raise UserError(f"bootstrap {bootstrap}: expected a number of replicates >= 0")
    out = Path(out)
    loaded, labels = [], []
    for path in reports:
        try:
            r = report_mod.load(path)
        except (OSError, ValueError, KeyError) as e:
            raise UserError(f"reports: {path}: {e}") from e
        loaded.append(r)
        label = str(r.meta.get("seed", Path(path).parent.name or path))
        labels.append(label if label not in labels else f"{label}#{len(labels)}")  # two runs of one seed
    agg = stats.aggregate_seeds(loaded, labels=labels)
    intervals = {}
    if bootstrap > 0:
        for lab, r in zip(labels, loaded):
            intervals[str(lab)] = stats.compare(r, n_boot=bootstrap, seed=bootstrap_seed)
    md, js = tables.write_seed_tables(agg, intervals, out)
    files = [md, js, figures.seeds_bar_chart(agg, out / "seeds_bars.png")]
    if any(intervals.values()):
        files.append(figures.intervals_chart(intervals, out / "seeds_intervals.png"))
    text = [tables.seeds_markdown(agg)]
    if agg.get("extra_columns"):
        text.append(tables.seeds_markdown(agg, columns=agg["extra_columns"]))
    if intervals:
        text.append(tables.intervals_markdown(intervals))
    text.append(f"wrote {md}, {js}")
    return BenchmarkRun(out=out, intervals=intervals, aggregate=agg, files=files, text=text)
