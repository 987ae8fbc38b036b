"""`ctjax results`: the paper's ablation table on the calibrated benchmark, out of fold, at several seeds.

For each seed s (``train.seed = s``: model init, data order and modality dropout of both stages):

    RESULTS/seed{s}/stage1                 VL-Tracer: the deployed proposer and its fold proposers
                                           (``proposer.oof``), validation and early stopping on val
    RESULTS/seed{s}/crosstracer            stage 2 on the out-of-fold language-only T_init   (CONFIG)
    RESULTS/seed{s}/crosstracer_goal_pose  stage 2 on the out-of-fold goal-conditioned T_init (GOAL_CONFIG)
    RESULTS/seed{s}/eval                   the benchmark on the test split (read once per seed):
                                           report.json, table.md, intervals.md, closed_loop.md
    RESULTS/seed{s}/eval_val               the same on the validation split (``--split val``, while choosing)

and then ``RESULTS/results.md`` / ``results.json``: every row's mean +- std (and min..max) over seeds, the
paired bootstrap 95 % intervals (CrossTracer - VL-Tracer, w/ goal pose - language only, total and per
embodiment) per seed, and the closed-loop SR per embodiment per seed; ``results_bars.png`` (means with the
seed std as error bars) and ``results_intervals.png`` (the paired intervals). Rows: the vertical centre line
(calibration zero), the constant trace (mean of the training labels), the straight line to the goal
pixel, VL-Tracer without words (the same proposer with language and pose masked: what it gets from the
image alone), VL-Tracer, CrossTracer, both w/ goal pose, the planner reference.

``learning_curve``: the language-only VL-Tracer at fractions of the training scenes (``data.train_fraction``,
nested subsets), one seed: its val error and, through a hook, its object-selection accuracy.

``run_protocol(..., layout=DEMO)`` is ``ctjax demo``'s steps 4-6 (one seed, OUT/runs/, the evaluation of
``ctjax eval`` in OUT/eval, no seed tables). Nothing here prints: what the protocol has to say (per-seed
timings, the results table, a skipped closed loop) goes to the ``log`` the command passes.

Every step resumes (stages from their checkpoints, an evaluation whose report exists is read back).
Choose settings on the validation split (``final_metrics.json`` of each stage); the evaluation split is
``--split`` (default ``test``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ctjax import console, conventions
from ctjax.config import ExperimentConfig, load_config, replace
from ctjax.eval import benchmark as ev
from ctjax.eval import figures, stats, tables
from ctjax.eval import report as report_mod
from ctjax.rundir import RunDir
from ctjax.training import stage1, stages
from data_pipeline import dataset

NO_WORDS = tables.NO_WORDS
#: rows whose closed loop is run
CLOSED_LOOP_ROWS = (tables.VL_TRACER, tables.CROSSTRACER, tables.VL_TRACER_GOAL, tables.CROSSTRACER_GOAL,
                    tables.STRAIGHT)
#: the paired intervals of a seed: the benchmark's, the goal-pose pair and what the words add
PAIRS = tuple(stats.DEFAULT_COMPARISONS) + ((ev.CROSSTRACER_GOAL, ev.VL_TRACER_GOAL), (ev.VL_TRACER, NO_WORDS))
#: the three runs of a seed, in training order, with their keys in ``run_protocol``'s result and timings
RUNS = (("stage1", "stage1"), ("stage2", "crosstracer"), ("stage2_goal_pose", "crosstracer_goal_pose"))


class Layout(NamedTuple):
    """Where ``run_protocol`` puts a seed's runs and which evaluation it runs there.

    seed_dir   the seed's folder under OUT (``str.format`` with ``seed``; "" is OUT itself, one seed only)
    runs       the folder of its three run directories within the seed's folder
    benchmark  evaluate as ``ctjax eval`` does (``benchmark.evaluate_run`` + ``write_outputs``: its files and
               figures, ``rerun`` samples in eval.rrd, bootstrap seed 0, recomputed on every run) with the
               protocol's rows and comparisons (the no-words row, ``PAIRS``), instead of ``evaluate_seed``
               (CLOSED_LOOP_ROWS, the training seed's bootstrap, a report read back when it exists)
    aggregate  the seeds' tables and figures (results.md / .json, ...), validation.json, timings.json
    """

    seed_dir: str = "seed{seed}"
    runs: str = ""
    benchmark: bool = False
    rerun: int = 0
    aggregate: bool = True


#: ``ctjax results``: OUT/seed{s}/{stage1, crosstracer, crosstracer_goal_pose, eval}, then the seeds' tables
SEEDS = Layout()
#: ``ctjax demo``: OUT/runs/{stage1, crosstracer, crosstracer_goal_pose}, OUT/eval as ``ctjax eval`` writes it
DEMO = Layout(seed_dir="", runs="runs", benchmark=True, rerun=8, aggregate=False)


def eval_dir_name(split: str) -> str:
    """The seed's evaluation directory: ``eval`` for the test split, ``eval_{split}`` for any other, so a
    validation run made while choosing settings is never read back as the test report."""
    return "eval" if split == "test" else f"eval_{split}"


def evaluate_seed(run_dir, goal_run_dir, data_dir, out, *, split: str = "test", score_resolution: int = 1024,
                  bootstrap: int = 10_000, closed_loop_samples: int = 48, trials: int = 2, batch_size: int = 16,
                  progress: bool = True, seed: int = 0, log=console.silent) -> dict:
    """Benchmark one seed's runs (the benchmark's model rows, reference rows, scoring and closed loop, with
    the row ``NO_WORDS``, the intervals of ``PAIRS`` and the closed loop of ``CLOSED_LOOP_ROWS``); returns
    ``{"report", "intervals", "closed_loop"}`` and writes ``report.json``, ``table.md`` / ``.json``,
    ``intervals.md`` and ``closed_loop.md`` / ``.json``. A report already in ``out`` is read back (its
    closed loop then needs the predictions: skipped, said through ``log``, when the report has none)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rep_path = out / "report.json"
    test = ev.open_split(data_dir, split)
    if rep_path.is_file():
        rep = report_mod.load(rep_path)
        if rep.meta.get("split", split) != split:
            raise ValueError(f"{rep_path}: a report of the {rep.meta['split']!r} split, asked for {split!r} "
                             f"(evaluation directories are per split: {eval_dir_name(split)!r})")
    else:
        methods = ev.trained_methods(run_dir, goal_run_dir, no_words=True)
        rep = ev.evaluate(test, methods, train_split=ev.open_split(data_dir, "train"), batch_size=batch_size,
                          score_resolution=score_resolution, progress=progress,
                          meta={"seed": seed, "split": split, "run": str(run_dir), "goal_pose_run": str(goal_run_dir)})
        tables.write_table(ev.add_embodiment_spread(rep).table, out)
        rep.save(rep_path)
    intervals = stats.compare(rep, PAIRS, n_boot=bootstrap, seed=seed)
    (out / "intervals.md").write_text(tables.intervals_markdown(intervals), encoding="utf-8")
    cl_path = out / "closed_loop.json"
    if closed_loop_samples > 0 and not cl_path.is_file():
        cl = ev.closed_loop_of(rep, test, CLOSED_LOOP_ROWS, samples=closed_loop_samples, trials=trials,
                               fallback=False, progress=progress) if getattr(rep, "predictions", None) else None
        if cl is None:
            log(f"closed loop of {out}: skipped (the report was read back without predictions; delete "
                f"{rep_path.name} to re-evaluate)")
        else:
            cl_path.write_text(json.dumps(tables.json_safe(cl), indent=2) + "\n")
            (out / "closed_loop.md").write_text(tables.closed_loop_markdown(cl))
    cl = json.loads(cl_path.read_text()) if cl_path.is_file() else None
    return {"report": rep, "intervals": intervals, "closed_loop": cl}


def _benchmark_seed(run_dir, goal_run_dir, data_dir, out, *, split, score_resolution, bootstrap,
                    closed_loop_samples, trials, rerun, progress) -> dict:
    """``Layout.benchmark``'s evaluation: ``ctjax eval RUN --goal-pose-run RUN2 --closed-loop`` into ``out``, with
    the protocol's rows and comparisons (the no-words row, ``PAIRS``), so the demo's table is a seed table of
    ``ctjax results``."""
    res = ev.evaluate_run(data_dir, run=run_dir, goal_pose_run=goal_run_dir, split=split, no_words=True,
                          comparisons=PAIRS, score_resolution=score_resolution, bootstrap=bootstrap,
                          closed_loop_eval=closed_loop_samples > 0, closed_loop_samples=closed_loop_samples,
                          trials=trials, rerun=rerun, progress=progress)
    ev.write_outputs(res, out)
    return {"report": res.report, "intervals": res.intervals, "closed_loop": res.closed_loop, "benchmark": res}


def check_shared_stage1(base, goal_base, config="--config", goal_config="--goal-pose-config") -> None:
    """Both row pairs use one stage 1 (trained with ``base``): refuse a goal-pose config whose [tracer],
    [data] or [proposer] settings differ from ``base``'s other than ``tracer.use_goal_pose`` (its proposer
    would not be the one it is evaluated as, e.g. a ``tracer.goal_prior`` set in one file only)."""
    diff = []
    for table in ("tracer", "data", "proposer"):
        a, b = getattr(base, table), getattr(goal_base, table)
        for k in a.__dataclass_fields__:
            if k != "use_goal_pose" and getattr(a, k) != getattr(b, k):
                diff.append(f"{table}.{k} = {getattr(b, k)!r} (--config: {getattr(a, k)!r})")
    if diff:
        raise ValueError(f"--goal-pose-config {goal_config}: {'; '.join(diff)}; both row pairs share the stage 1 "
                         f"of --config {config}, so these must agree (set them in both files)")


def run_protocol(config, goal_config, data_dir, out, seeds, *, split: str = "test", score_resolution: int = 1024,
                 bootstrap: int = 10_000, closed_loop_samples: int = 48, trials: int = 2, progress: bool = True,
                 eval_only: bool = False, stage1_seed: int | None = None, layout: Layout = SEEDS,
                 on_step=None, log=console.silent) -> dict:
    """The protocol of the module docstring. ``config`` / ``goal_config``: config files or
    ``ExperimentConfig``s. ``stage1_seed``: every seed's stage 2 uses that seed's stage 1 (one VL-Tracer and
    fold proposers for all; the seed spread is then CE-Adapter's alone). ``layout``: where the runs go and
    which evaluation runs (``SEEDS``, ``DEMO``). ``on_step(name)`` is called before each step ("stage1",
    "stage2", "stage2_goal_pose", "eval"); ``log(text, err=False)`` gets what the protocol has to say (the
    per-seed timings and the results table). Returns ``{"aggregate", "intervals", "closed_loop",
    "validation", "timings", "finals", "evaluations"}`` (the first four None without ``layout.aggregate``)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base, goal_base = _as_config(config), _as_config(goal_config)
    if not goal_base.tracer.use_goal_pose:
        raise ValueError(f"--goal-pose-config {goal_config}: tracer.use_goal_pose must be true")
    check_shared_stage1(base, goal_base, config, goal_config)
    if "{seed}" not in layout.seed_dir and len(seeds) != 1:
        raise ValueError(f"seeds {list(seeds)}: the layout puts every seed in one folder; expected one seed")
    step = on_step or (lambda name: None)
    timings, per_seed, finals = {}, {}, {}
    for s in seeds:
        sd = out / layout.seed_dir.format(seed=s)
        runs = sd / layout.runs
        s1 = (runs if stage1_seed is None else out / layout.seed_dir.format(seed=stage1_seed) / layout.runs) / "stage1"
        cfgs = {"stage1": base, "stage2": base, "stage2_goal_pose": goal_base}
        seed_of = {"stage1": s if stage1_seed is None else stage1_seed, "stage2": s, "stage2_goal_pose": s}
        t, finals[s] = {}, {}
        if not eval_only:
            for key, name in RUNS:
                step(key)
                t0 = time.perf_counter()
                cfg = replace(cfgs[key], **{"train.seed": int(seed_of[key])})
                run_dir = s1 if key == "stage1" else runs / name
                finals[s][key] = stages.train_from_config(cfg, data_dir, run_dir, stage=1 if key == "stage1" else 2,
                                                          stage1_dir=None if key == "stage1" else s1,
                                                          progress=progress)
                t[key] = time.perf_counter() - t0
        step("eval")
        t0 = time.perf_counter()
        kw = dict(split=split, score_resolution=score_resolution, bootstrap=bootstrap,
                  closed_loop_samples=closed_loop_samples, trials=trials, progress=progress)
        if layout.benchmark:
            per_seed[s] = _benchmark_seed(runs / "crosstracer", runs / "crosstracer_goal_pose", data_dir,
                                          sd / eval_dir_name(split), rerun=layout.rerun, **kw)
        else:
            per_seed[s] = evaluate_seed(runs / "crosstracer", runs / "crosstracer_goal_pose", data_dir,
                                        sd / eval_dir_name(split), seed=s, log=log, **kw)
        t["eval"] = time.perf_counter() - t0
        timings[s] = t
        if layout.aggregate:
            if not eval_only:  # an --eval-only rerun keeps the training run's timings
                (sd / "timings.json").write_text(json.dumps(t, indent=1))
            log(f"seed {s}: " + ", ".join(f"{k} {v:.0f} s" for k, v in t.items()))
    result = {"aggregate": None, "intervals": None, "closed_loop": None, "validation": None, "timings": timings,
              "finals": finals, "evaluations": per_seed}
    if layout.aggregate:
        result.update(_aggregate(per_seed, seeds, out, split, layout, stage1_seed, eval_only, timings, log))
    return result


def _as_config(config) -> ExperimentConfig:
    return config if isinstance(config, ExperimentConfig) else load_config(config)


def _aggregate(per_seed, seeds, out: Path, split: str, layout: Layout, stage1_seed, eval_only: bool, timings,
               log) -> dict:
    """The seeds' tables and figures, the validation metrics of every run, the timings (module docstring)."""
    agg = stats.aggregate_seeds([per_seed[s]["report"] for s in seeds], labels=list(seeds))
    intervals = {s: per_seed[s]["intervals"] for s in seeds}
    stem = "results" if split == "test" else f"results_{split}"
    md, js = tables.write_seed_tables(agg, intervals, out, stem=stem)
    figures.seeds_bar_chart(agg, out / f"{stem}_bars.png")  # the figure of docs/results.md
    if any(intervals.values()):
        figures.intervals_chart(intervals, out / f"{stem}_intervals.png")
    closed = {s: per_seed[s]["closed_loop"] for s in seeds if per_seed[s]["closed_loop"] is not None}
    if closed:
        with open(md, "a", encoding="utf-8") as f:
            for s, cl in closed.items():
                f.write(f"\n### Closed loop, seed {s}\n\n{tables.closed_loop_markdown(cl)}\n")
    val = {}
    for s in seeds:
        runs = out / layout.seed_dir.format(seed=s) / layout.runs
        val[s] = {name: final for name in ("stage1", "crosstracer", "crosstracer_goal_pose")
                  if (final := RunDir.of(runs / name).read_final()) is not None}
        if stage1_seed is not None:
            val[s]["stage1_shared_from_seed"] = int(stage1_seed)
    (out / "validation.json").write_text(json.dumps(val, indent=1))
    if not eval_only:
        (out / "timings.json").write_text(json.dumps(timings, indent=1))
    log(md.read_text())
    return {"aggregate": agg, "intervals": intervals, "closed_loop": closed, "validation": val}


def learning_curve(config, data_dir, out, fractions=(0.25, 0.5, 1.0), *, seed: int = 0, progress: bool = True,
                   selection_fn=None) -> dict:
    """Stage 1 (the deployed proposer only: ``proposer.oof = "none"``, no fold proposers) at each fraction of
    the training scenes (``data.train_fraction``; one ``data.train_subset_seed``, so the subsets are nested),
    at one seed, into ``OUT/frac{f}/``; returns and writes ``OUT/learning_curve.json`` / ``.md``: per fraction
    the training scenes, steps, best step, the language-only and goal-pose val trace MSE, and the
    object-selection accuracy of the language-only val traces where ``selection_fn(samples, traces_px) ->
    {"accuracy": float, ...}`` is given (samples: the val ``SplitView``, traces_px [M, N, 2] render-resolution
    pixels; the benchmark's object selection is meant to plug in here; ``data_dir`` may be an open dataset,
    which is then passed as the samples). Validation only: the test split is not read."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base = load_config(config)
    fractions = [float(f) for f in fractions]
    if not fractions or any(not 0.0 < f <= 1.0 for f in fractions) or len(set(fractions)) != len(fractions):
        raise ValueError(f"learning curve: fractions must be distinct numbers in (0, 1], got {fractions}")
    is_path = isinstance(data_dir, (str, Path))
    val = None if selection_fn is None else dataset.open_split(data_dir, "val") if is_path else data_dir
    rows = []
    for f in sorted(fractions):
        cfg = replace(base, **{"data.train_fraction": f, "train.seed": int(seed), "proposer.oof": "none"})
        run = out / f"frac{f:g}"
        t0 = time.perf_counter()
        final = stages.run_stage1(cfg, data_dir, run / "stage1", progress=progress)
        row = {"fraction": f, "train_scenes": final.get("train_scenes"), "trained_on": final.get("trained_on"),
               "steps": final.get("steps"), "best_step": final.get("best_step"),
               "val_trace_mse": final.get("val_trace_mse"), "val_trace_mse_goal_pose": final.get("val_trace_mse_goal_pose"),
               "seconds": time.perf_counter() - t0, "object_selection": None}
        if selection_fn is not None:
            row["object_selection"] = selection_fn(val, _val_traces_px(cfg, data_dir, run / "stage1"))
        rows.append(row)
    rep = {"config": str(config), "data": str(data_dir) if is_path else "<in memory>", "seed": int(seed), "rows": rows,
           "object_selection": "computed" if selection_fn is not None else
           "not computed (no selection_fn: pass the benchmark's object-selection accuracy)"}
    (out / "learning_curve.json").write_text(json.dumps(tables.json_safe(rep), indent=1) + "\n")
    (out / "learning_curve.md").write_text(learning_curve_markdown(rep), encoding="utf-8")
    return rep


def _val_traces_px(cfg, data_dir, stage1_dir) -> np.ndarray:
    """The language-only val traces of a stage-1 run in render-resolution pixels [M, N, 2]."""
    ds = dataset.open(data_dir) if isinstance(data_dir, (str, Path)) else data_dir
    params = stages.load_stage1(cfg, stage1_dir)
    texts = [m["instruction"] for m in ds.meta("val")]
    ids, mask = stage1.tokenize_instructions(cfg, texts)
    data = {"rgb64": stages.tracer_images(cfg, ds, "val"), "input_ids": ids, "text_mask": mask}
    t = stage1.predict_tinit(params, cfg, data, has_text=True, has_pose=False)
    r = int(ds.resolution)
    return conventions.xy_to_px(t, r, r)


def learning_curve_markdown(rep: dict) -> str:
    lines = [f"Learning curve of the language-only VL-Tracer (seed {rep['seed']}, validation split)", "",
             "| train fraction | training scenes | steps (best) | val trace MSE | val MSE w/ goal pose | object selection |",
             "|---:|---:|---:|---:|---:|---:|"]
    num = lambda v, fmt: "n/a" if v is None else format(v, fmt)  # noqa: E731
    for r in rep["rows"]:
        sel = r["object_selection"]
        acc = sel.get("accuracy") if isinstance(sel, dict) else sel
        lines.append(f"| {r['fraction']:g} | {r['train_scenes']} | {r['steps']} ({num(r['best_step'], 'd')}) | "
                     f"{num(r['val_trace_mse'], '.4f')} | {num(r['val_trace_mse_goal_pose'], '.4f')} | "
                     f"{num(acc, '.3f')} |")
    return "\n".join(lines) + "\n"
