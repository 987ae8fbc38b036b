"""The model rows of the benchmark: adapters from a trained run (``ctjax.deploy.inference``) to methods
``callable(batch) -> pixel traces [B, E, N, 2]`` (``ctjax.eval.benchmark``'s seam).

* ``methods_from_model(model)``: VL-Tracer (CrossTracer w/o CE-Adapter), CrossTracer and the two goal-pose rows;
* ``no_words_method(model)``: the same VL-Tracer given the image alone (row ``tables.NO_WORDS``);
* ``trained_methods(run, goal_pose_run)``: the rows of one run (and the goal-pose rows of a second one),
  bad runs as ``UserError`` naming the argument.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ctjax.deploy import export, inference
from ctjax.embodiments import EMBODIMENTS
from ctjax.errors import UserError
from ctjax.eval import tables
from ctjax.eval.baselines import BatchMethod

VL_TRACER, CROSSTRACER = tables.VL_TRACER, tables.CROSSTRACER
VL_TRACER_GOAL, CROSSTRACER_GOAL = tables.VL_TRACER_GOAL, tables.CROSSTRACER_GOAL


def methods_from_model(model, *, predict_fn: Callable | None = None) -> dict[str, BatchMethod]:
    """The paper's model rows from one loaded CrossTracer model (``ctjax.deploy.inference``):

    * "CrossTracer": instruction only, CE-Adapter's traces ``trace_px`` for the four embodiments;
    * "VL-Tracer (CrossTracer w/o CE-Adapter)": the same call's ``t_init_px``, one trace for all embodiments;
    * "VL-Tracer w/ goal pose": ``t_init_px`` of the call given instruction and goal pixel;
    * "CrossTracer w/ goal pose": that call's ``trace_px``.

    ``predict_fn(model, images, instructions, goal_px=None, embodiments=None) -> {"trace_px" [B,K,N,2],
    "t_init_px" [B,N,2]}`` defaults to ``ctjax.deploy.inference.predict``. A model with the straight-line proposer
    (no VL-Tracer) needs a goal, so it gives the goal-pose row only.
    """
    if predict_fn is None:
        predict_fn = inference.predict
    names = list(EMBODIMENTS)
    cache: list = [None, None, None]  # (batch, with_goal, result); holding the batch keeps its identity

    def call(batch, with_goal: bool) -> dict:
        if cache[0] is not batch or cache[1] != with_goal:
            goals = [np.asarray(g, np.float64) for g in batch["goal_px"]] if with_goal else None
            cache[:] = [batch, with_goal, predict_fn(model, [np.asarray(im) for im in batch["rgb"]],
                                                     list(batch["instruction"]), goal_px=goals, embodiments=names)]
        return cache[2]

    def crosstracer(batch):
        return np.asarray(call(batch, False)["trace_px"])

    def vl_tracer(batch):
        t = np.asarray(call(batch, False)["t_init_px"])
        return np.repeat(t[:, None], len(names), axis=1)

    def with_goal(batch):
        return np.asarray(call(batch, True)["trace_px"])

    def vl_tracer_goal(batch):
        t = np.asarray(call(batch, True)["t_init_px"])
        return np.repeat(t[:, None], len(names), axis=1)

    if getattr(model, "proposer", None) == "straight":
        return {CROSSTRACER_GOAL: with_goal}
    return {VL_TRACER: vl_tracer, CROSSTRACER: crosstracer, VL_TRACER_GOAL: vl_tracer_goal, CROSSTRACER_GOAL: with_goal}


def load_model(run_dir: str | os.PathLike):
    """The model of a run of ``ctjax train`` (``RUN/model``) or of a model directory
    (``ctjax.deploy.export.load_model``)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: not a run directory (expected the output of `ctjax train`)")
    return export.load_model(run_dir)


def load_model_methods(run_dir: str | os.PathLike) -> dict[str, BatchMethod]:
    """The trained methods of a run (``methods_from_model(load_model(run_dir))``): VL-Tracer (CrossTracer
    w/o CE-Adapter), CrossTracer and the two goal-pose rows."""
    return methods_from_model(load_model(run_dir))


def no_words_method(model) -> BatchMethod:
    """The model's VL-Tracer given the image only (language and pose masked), one trace for all embodiments."""

    def method(batch):
        out = inference.predict(model, [np.asarray(im) for im in batch["rgb"]], None)
        t = np.asarray(out["t_init_px"])
        return np.repeat(t[:, None], len(model.embodiments), axis=1)

    return method


def trained_methods(run, goal_pose_run=None, *, no_words: bool = False) -> dict[str, BatchMethod]:
    """The model rows of ``run`` (``methods_from_model``), the two goal-pose rows from ``goal_pose_run``
    when given, and with ``no_words`` the row ``tables.NO_WORDS`` of ``run``'s model (loaded once)."""
    try:
        model = load_model(run)
        methods = dict(methods_from_model(model))
    except (FileNotFoundError, ValueError) as e:
        raise UserError(f"run: {e}") from e
    if goal_pose_run:
        try:
            goal_methods = load_model_methods(goal_pose_run)
        except (FileNotFoundError, ValueError) as e:
            raise UserError(f"goal_pose_run: {e}") from e
        if CROSSTRACER_GOAL not in goal_methods:
            raise UserError(f"goal_pose_run {goal_pose_run}: its model gives no '{CROSSTRACER_GOAL}' row")
        for m in (VL_TRACER_GOAL, CROSSTRACER_GOAL):
            if m in goal_methods:
                methods[m] = goal_methods[m]
    if no_words:
        methods[tables.NO_WORDS] = no_words_method(model)
    return methods
