"""How far CE-Adapter must move its proposals: the share of (label - T_init) beyond ``adapter.delta_max``.

CE-Adapter's residual is ``Delta = delta_max * tanh(.)`` per coordinate, so a waypoint of the label is
reachable from T_init only where both ``|label_x - T_init_x|`` and ``|label_y - T_init_y|`` are below
``delta_max``: the waypoint's *needed residual* is the larger of the two (the L-infinity norm of the
difference, normalised units), and a trace is reachable only when all its waypoints are.

``reach(run_dir, data_dir)`` reads a stage-2 run's ``RUN/t_init.npz`` (the proposals it trained and
validated on) and the dataset's stage-2 labels (``data.label_source``: ``ref_traces`` / ``grid_traces``,
unlabeled pairs left out), and reports per split and per embodiment:

    waypoints_beyond   share of labeled waypoints whose needed residual exceeds delta_max
    traces_beyond      share of labeled traces with at least one such waypoint
    needed_q50/q90/q95/q99/max   quantiles of the needed residual over waypoints
    trace_needed_q95   the 95th percentile over traces of the trace's largest needed residual

(each for ``delta_max`` of the run's config or the values given). Only the train and val splits by
default: the test split is read once per final run. ``python -m ctjax.training.reach RUN --data D``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ctjax import conventions
from ctjax.rundir import RunDir
from ctjax.training import stages
from data_pipeline import dataset

QUANTILES = (0.5, 0.9, 0.95, 0.99)


def needed_residual(labels_MxExNx2, t_init_MxNx2) -> np.ndarray:
    """The residual each waypoint needs, ``max(|dx|, |dy|)`` of label - T_init: [M, E, N]."""
    d = np.asarray(labels_MxExNx2, np.float64) - np.asarray(t_init_MxNx2, np.float64)[:, None]
    return np.abs(d).max(axis=-1)


def summarize(need_MxExN, valid_MxE, delta_max: float) -> dict:
    """The shares and quantiles of the module docstring for the valid (sample, embodiment) pairs."""
    need = np.asarray(need_MxExN, np.float64)[np.asarray(valid_MxE, bool)]  # [P, N]
    if need.size == 0:
        return {"pairs": 0}
    per_trace = need.max(axis=-1)
    out = {"pairs": int(need.shape[0]), "delta_max": float(delta_max),
           "waypoints_beyond": float(np.mean(need > delta_max)),
           "traces_beyond": float(np.mean(per_trace > delta_max))}
    for q in QUANTILES:
        out[f"needed_q{int(round(q * 100))}"] = float(np.quantile(need, q))
    out["needed_max"] = float(need.max())
    out["trace_needed_q95"] = float(np.quantile(per_trace, 0.95))
    return out


def reach(run_dir, data_dir, *, splits=("train", "val"), delta_max=None) -> dict:
    """``{split: {"all": summary, embodiment: summary, ...}}`` for a stage-2 run (module docstring).
    ``delta_max``: a value or a list of values (default: the run's ``adapter.delta_max``); with several,
    each summary is a ``{str(value): summary}`` dict."""
    run = RunDir.of(run_dir)
    run_dir, tinit_path = run.path, run.t_init_path
    for p, what in ((run.config_path, "the run's config"), (tinit_path, "the stored T_init")):
        if not p.is_file():
            raise FileNotFoundError(f"{run_dir}: no {p.name} ({what}); give a stage-2 run directory (ctjax train --stage 2)")
    cfg = run.read_config()
    ds = dataset.open(data_dir) if isinstance(data_dir, (str, Path)) else data_dir  # or an open dataset
    t_init = np.asarray(run.read_t_init()[0], np.float32)
    if t_init.shape != (len(ds), cfg.data.num_waypoints, 2):
        raise ValueError(f"{tinit_path}: t_init has shape {t_init.shape}, expected [{len(ds)}, "
                         f"{cfg.data.num_waypoints}, 2] for the dataset {data_dir} (another dataset's run?)")
    values = [cfg.adapter.delta_max] if delta_max is None else list(np.atleast_1d(delta_max))
    traces_key, status_key = stages.STAGE2_TARGETS[cfg.data.label_source]
    names = list(cfg.data.embodiments)
    out = {"run": str(run_dir), "data": str(getattr(ds, "root", data_dir)), "label_source": cfg.data.label_source,
           "config_delta_max": cfg.adapter.delta_max, "splits": {}}
    for split in splits:
        idx = np.asarray(ds.split_indices(split))
        if split == "train":  # the rows stage 2 trained on (train_fraction, proposer.oof = "split")
            keep = np.isin(idx, stages.stage2_train_rows(cfg, ds))
        else:
            keep = np.ones(len(idx), bool)
        a = ds.arrays([traces_key, status_key], split)
        valid = ~np.isin(a[status_key], conventions.NO_TRACE_STATUS) & keep[:, None]
        labels = np.where(valid[..., None, None], a[traces_key], 0.0)
        need = needed_residual(labels, t_init[idx])
        res = {}
        for v in values:
            per = {"all": summarize(need, valid, v)}
            for e, name in enumerate(names):
                m = np.zeros_like(valid)
                m[:, e] = valid[:, e]
                per[name] = summarize(need, m, v)
            res[f"{float(v):g}"] = per
        out["splits"][split] = res if delta_max is not None else res[f"{float(values[0]):g}"]
    return out


def markdown(rep: dict) -> str:
    """One table per split (and delta_max): rows = all + each embodiment."""
    lines = [f"Residual reach of {rep['run']} (labels: {rep['label_source']})", ""]
    for split, res in rep["splits"].items():
        tables = res if "all" not in res else {f"{rep['config_delta_max']:g}": res}
        for v, per in tables.items():
            lines += [f"### {split}, delta_max = {v}", "",
                      "| | pairs | waypoints beyond | traces beyond | needed q50 | q90 | q95 | q99 | max |",
                      "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
            for name, s in per.items():
                if not s.get("pairs"):
                    continue
                lines.append(f"| {name} | {s['pairs']} | {s['waypoints_beyond']:.3f} | {s['traces_beyond']:.3f} | "
                             f"{s['needed_q50']:.3f} | {s['needed_q90']:.3f} | {s['needed_q95']:.3f} | "
                             f"{s['needed_q99']:.3f} | {s['needed_max']:.3f} |")
            lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ctjax.training.reach", description=__doc__.split("\n")[0])
    ap.add_argument("run", help="stage-2 run directory (holds config.toml and t_init.npz)")
    ap.add_argument("--data", required=True, help="the labeled dataset the run was trained on")
    ap.add_argument("--splits", default="train,val", help="comma-separated splits (default train,val)")
    ap.add_argument("--delta-max", default=None, help="comma-separated delta_max values (default: the run's)")
    ap.add_argument("--json", default=None, help="also write the report here")
    args = ap.parse_args(argv)
    try:
        dm = None if args.delta_max is None else [float(v) for v in args.delta_max.split(",") if v.strip()]
    except ValueError:
        print(f"--delta-max {args.delta_max!r}: expected comma-separated numbers, e.g. 0.5,1.0", file=sys.stderr)
        return 2
    rep = reach(args.run, args.data, splits=tuple(s.strip() for s in args.splits.split(",") if s.strip()),
                delta_max=dm)
    print(markdown(rep))
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
