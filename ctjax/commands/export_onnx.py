"""`python -m ctjax.commands.export_onnx MODEL_DIR --out DIR [--adapter-only] [--opset N]`: the ONNX
conversion's own process (``ctjax.deploy.export_onnx.convert``; jax2onnx imports Flax, which the ctjax
process never does). ``ctjax export --format onnx`` runs it (``ctjax.deploy.export.export_onnx``).

Prints the report as JSON on stdout and each failed conversion's traceback on stderr; exits 0 when the
CE-Adapter converted, 1 when it did not, 3 when jax2onnx is not installed."""

from __future__ import annotations

import argparse
import json
import sys

from ctjax.deploy import export_onnx


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ctjax.commands.export_onnx",
                                 description="ONNX conversion of a model directory through jax2onnx")
    ap.add_argument("model_dir", help="a model directory (ctjax.deploy.export.save_model)")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--adapter-only", action="store_true", help="convert only the CE-Adapter")
    ap.add_argument("--opset", type=int, default=23, help="ONNX opset (jax2onnx emits opset >= 18 forms)")
    args = ap.parse_args(argv)
    missing = export_onnx.missing_extra()
    if missing:
        print(f"export_onnx: {missing}", file=sys.stderr)
        return 3
    report, tracebacks = export_onnx.convert(args.model_dir, args.out, adapter_only=args.adapter_only,
                                             opset=args.opset)
    for tb in tracebacks:
        print(tb, file=sys.stderr, end="")
    print(json.dumps(report, indent=1))
    return 0 if report["ce_adapter"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
