"""Draw the two figures of docs/results.md from its raw JSON (no run): from the repository root,
``PYTHONPATH=. python docs/figures/make_results_figures.py``."""

import json
from ctjax.eval import figures, tables
d = json.load(open("docs/results/cpu2core_20261217_results_table.json"))
figures.seeds_bar_chart(
    d["aggregate"], "docs/figures/results_cpu2core_20261217.png",
    title="Calibrated NaviTrace score, test split (147 scenes x 4 embodiments), 2-core CPU scale, seeds 0, 1, 2",
    caption="Bars: mean over seeds 0, 1, 2; error bars: +/-1 sample standard deviation (ddof 1) over the seeds. "
            "One stage 1 is shared by the three seeds, so the VL-Tracer rows have no spread: the error bars are "
            "CE-Adapter's alone. 0 = the vertical centre line on average, 100 = the planner's trace.")
figures.intervals_chart(
    d["intervals"], "docs/figures/results_cpu2core_20261217_intervals.png",
    comparisons=["CrossTracer - VL-Tracer (CrossTracer w/o CE-Adapter)",
                 "CrossTracer w/ goal pose - VL-Tracer w/ goal pose"],
    title="What CE-Adapter adds: paired differences per seed (147 test scenes)")
