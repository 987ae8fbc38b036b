"""Draw the figures of docs/results.md (issue 27's run on the v2 benchmark) from its raw JSON, nothing rerun:
from the repository root, ``PYTHONPATH=. python docs/figures/make_results_v2_figures.py``."""

import json
from pathlib import Path

import numpy as np

from ctjax.eval import figures

R = Path("docs/results")
F = Path("docs/figures")
STEM = "results_cpu2core_20261218_v2"

d = json.loads((R / "cpu2core_20261218_v2_results_table.json").read_text())
figures.seeds_bar_chart(
    d["aggregate"], F / f"{STEM}.png",
    title="Calibrated NaviTrace score, test split (150 scenes x 4 embodiments), generator v2 seed 27031, "
          "2-core CPU scale, seeds 0, 1, 2",
    caption="Bars: mean over seeds 0, 1, 2 (each with its own stage 1); error bars: +/-1 sample standard "
            "deviation (ddof 1) over the seeds. 0 = the vertical centre line on average, 100 = the planner's "
            "trace.")
figures.intervals_chart(
    d["intervals"], F / f"{STEM}_intervals.png",
    comparisons=["CrossTracer - VL-Tracer (CrossTracer w/o CE-Adapter)",
                 "CrossTracer w/ goal pose - VL-Tracer w/ goal pose"],
    title="What CE-Adapter adds: paired differences per seed (150 test scenes, 95 % bootstrap intervals)")

# validation: the choice of CE-Adapter's reach (seed 0, the same stage 1), per row and embodiment
sel = json.loads((R / "cpu2core_20261218_v2_selection.json").read_text())
cols = ["Total Score", "Human", "Legged Robot", "Wheeled Robot", "Bicycle"]
labels, vals = [], []
for key, name in (("res_reach", "delta_max 1.0 + trace self-attention"), ("res_noreach", "delta_max 0.5 (paper)")):
    rows = {r["method"]: r for r in sel["stage2"][key]["table"]["rows"]}
    for m in ("CrossTracer", "CrossTracer w/ goal pose"):
        labels.append(f"{m}, {name}")
        vals.append([rows[m]["values"][c] for c in cols])
rows = {r["method"]: r for r in sel["stage2"]["res_noreach"]["table"]["rows"]}
for m in ("VL-Tracer (CrossTracer w/o CE-Adapter)", "VL-Tracer w/ goal pose", "straight line to goal (oracle goal)"):
    labels.append(m)
    vals.append([rows[m]["values"][c] for c in cols])
figures.panel_chart(
    labels, cols, np.asarray(vals, dtype=np.float64), F / f"{STEM}_validation.png",
    title="Validation split (154 scenes), seed 0: CE-Adapter's reach options on the chosen stage 1",
    caption="Calibrated NaviTrace score on val. The paper's delta_max 0.5 without self-attention along the trace "
            "wins both rows; chosen by the CrossTracer rows' val Total before the test split was read.",
    max_label_width=330)

lc_path = R / "cpu2core_20261218_v2_learning_curve.json"
if lc_path.is_file():
    lc = json.loads(lc_path.read_text())
    rows = lc["rows"]
    labels = [f"{r['fraction']:g} of the training scenes ({r['trained_on']})" for r in rows]
    sel_acc = [100 * r["object_selection"]["accuracy"] if isinstance(r["object_selection"], dict) else np.nan
               for r in rows]
    vals = np.array([[100 * r["val_trace_mse"], 100 * r["val_trace_mse_goal_pose"], a] for r, a in zip(rows, sel_acc)])
    figures.panel_chart(
        labels, ["val MSE x100, language only", "val MSE x100, w/ goal pose", "object selection % (val)"], vals,
        F / f"{STEM}_learning_curve.png", digits=2,
        title="Learning curve of the language-only VL-Tracer (stage 1, seed 0, nested subsets)",
        caption="Val trace MSE (normalised units, x100) and the object selection of its language-only val traces.")
