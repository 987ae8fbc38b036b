"""Evaluation: NaviTrace-compatible scoring, benchmark tables, closed-loop SR/SPL/STT, figures.

* ``ctjax.eval.navitrace``: the official NaviTrace scorer reproduced (``score_sample``, ``raw_score``,
  ``score_components``), ``summarize`` over (sample, embodiment) rows, the NaviTrace parquet loader
  (``load_navitrace``) and the official prediction TSV (``read_predictions``, ``write_predictions``,
  ``score_predictions``).
* ``ctjax.eval.tables``: the paper's table layout (Total, four embodiments, seven categories) as Markdown
  and JSON; the closed-loop table; the seeds table (mean ± std, min..max) and the paired-interval table.
* ``ctjax.eval.report``: ``BenchmarkReport``, per-sample raw errors of every method with the calibrated
  normaliser (JSON ``report.json``, ``load``).
* ``ctjax.eval.stats``: paired bootstrap intervals over test samples (and of each method's mean, the
  figures' error bars), aggregation over seeds.
* ``ctjax.eval.closed_loop``: lifting pixel traces to the ground, a per-embodiment unicycle controller,
  the optimal-planner reference (``data_pipeline.grid_planner``) and the paper's SR, SPL and STT.
* ``ctjax.eval.figures``: bar charts with the value on each bar and error bars (benchmark table, seeds,
  paired intervals, object selection) and the four-embodiment grid (OpenCV), ``write_rerun``.
* ``ctjax.eval.baselines``: the reference rows that need no model (vertical centre line, constant trace,
  straight line to the goal, planner reference).
* ``ctjax.eval.scoring``: ``evaluate(split, methods, train_split=...)`` (one ``BenchmarkReport``) and its
  runner ``evaluate_methods(split, methods)``, the ground truths, the embodiment spread.
* ``ctjax.eval.methods``: the model rows of a trained run (``load_model_methods``, ``trained_methods``).
* ``ctjax.eval.benchmark``: the library entry points, computing apart from writing: ``evaluate_run(data,
  run=...)`` (what ``ctjax eval`` computes, a ``BenchmarkRun``, no file written), ``write_outputs(run, out)``,
  ``run_benchmark(data, run=..., out=...)`` (the two), ``score_navitrace`` and ``aggregate_reports``; it
  re-exports scoring's and methods' names.

* ``ctjax.eval.selection``: object selection (does a trace end nearest the described object's goal point
  among the candidates'; ``candidate_goals`` or the v1 instance-mask fallback) and description tiers.
* ``ctjax.eval.data_stats``: ``ctjax data stats`` (issue 31): how much of the benchmark's phenomenon a
  dataset holds (straight-line, constant, agnostic and ceiling scores, label deviation and spread, target
  coverage, usable labels, object selection), overall and per layout, category and tier.

The command line (``ctjax.commands.eval``) only parses arguments and calls ``ctjax.eval.benchmark``.
"""
