"""ONNX conversion through jax2onnx, run as its own process (jax2onnx imports Flax; ctjax never does):

    python -m ctjax.commands.export_onnx MODEL_DIR --out DIR [--adapter-only]

Writes ``DIR/ce_adapter.onnx``: the CE-Adapter inference (inputs ``images`` f32 [B, S, S, 3] in [0, 1],
``t_init`` f32 [B, N, 2], ``embodiments`` i32 [B]; outputs ``trace`` [B, N, 2], ``cost_map`` [B, S, S],
``alpha`` [B]), and, unless ``--adapter-only``, ``DIR/crosstracer.onnx``: the full inference function of
``ctjax.deploy.inference`` (inputs as there, outputs ``trace``, ``t_init``), when jax2onnx can convert it.
``DIR/onnx_export.json`` reports the files (with size and sha256 each, checked by ``ctjax.deploy.export.verify_export``)
and, per model, any conversion error. B is dynamic.

jax2onnx (an optional extra) is imported inside ``convert`` only. The process entry (argument parsing,
what is printed) is ``ctjax.commands.export_onnx``: ``python -m ctjax.commands.export_onnx MODEL_DIR --out DIR``.
"""

from __future__ import annotations

import json
import traceback
from pathlib import Path

import jax
import jax.numpy as jnp

from ctjax import checkpoint
from ctjax.deploy import export, inference

ADAPTER_INPUTS = ("images", "t_init", "embodiments")
ADAPTER_OUTPUTS = ("trace", "cost_map", "alpha")


def adapter_fn(model):
    """(images, t_init, embodiments) -> (trace, cost_map, alpha), weights closed over."""
    def fn(images, t_init, embodiments):
        out = inference.adapter_rows(model, images, t_init, embodiments, gather_free=True)
        return out["trace"], out["cost_map"], out["alpha"]

    return fn


def full_fn(model):
    infer = inference.make_infer_fn(model, jit=False, gather_free=True)

    def fn(images, input_ids, text_mask, goal_xy, has_text, has_pose, embodiments):
        out = infer(images, input_ids, text_mask, goal_xy, has_text, has_pose, embodiments)
        return out["trace"], out["t_init"]

    return fn


def missing_extra() -> str | None:
    """None where jax2onnx (an optional extra) imports, else what to tell the user."""
    try:
        import jax2onnx  # noqa: F401
    except ImportError as e:
        return f"jax2onnx is not installed ({e}); pip install 'ctjax[onnx]'"
    return None


def convert(model_dir, out_dir, *, adapter_only: bool = False, opset: int = 23) -> tuple[dict, list[str]]:
    """Convert the model of ``model_dir`` into ``out_dir`` and write the sealed ``onnx_export.json``;
    returns (the report, the tracebacks of failed conversions, for the command to show). Needs jax2onnx
    (``missing_extra``)."""
    from jax2onnx import to_onnx

    model = export.load_model(model_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s, n, lt = model.cfg.data.image_size, model.cfg.data.num_waypoints, inference.text_len(model)
    (b,) = jax.export.symbolic_shape("B")
    report: dict = {"ce_adapter": None, "crosstracer": None, "errors": {}, "opset": opset,
                    "embodiments": list(model.embodiments)}
    specs = [jax.ShapeDtypeStruct((b, s, s, 3), jnp.float32), jax.ShapeDtypeStruct((b, n, 2), jnp.float32),
             jax.ShapeDtypeStruct((b,), jnp.int32)]
    jobs = [("ce_adapter", adapter_fn(model), specs, ADAPTER_INPUTS, ADAPTER_OUTPUTS)]
    if not adapter_only:
        jobs.append(("crosstracer", full_fn(model), inference.input_specs(model, b), inference.INPUT_NAMES,
                     ("trace", "t_init")))
    tracebacks = []
    for name, fn, in_specs, in_names, out_names in jobs:
        path = out / f"{name}.onnx"
        try:
            to_onnx(fn, in_specs, model_name=name, opset=opset, return_mode="file", output_path=str(path),
                    input_names=list(in_names), output_names=list(out_names))
            report[name] = str(path)
        except Exception as e:  # noqa: BLE001 - reported, the other conversion still runs
            report["errors"][name] = f"{type(e).__name__}: {e}"
            tracebacks.append(traceback.format_exc())
            path.unlink(missing_ok=True)
    files = {}
    for name in ("ce_adapter", "crosstracer"):
        if report[name]:
            for f in sorted(out.glob(f"{name}.onnx*")):  # the model and its external data, if any
                if f.is_file() and not f.name.endswith(".tmp"):
                    files[f.name] = checkpoint.file_entry(f.name, f.read_bytes())
    report["files"] = files
    checkpoint.atomic_write_bytes(out / "onnx_export.json",
                                  (json.dumps(checkpoint.seal(report), indent=1) + "\n").encode())
    return report, tracebacks
