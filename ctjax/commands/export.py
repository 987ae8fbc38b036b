"""`ctjax export`: a model's weights as safetensors, StableHLO or ONNX (``ctjax.deploy.export.export_model``)."""

from __future__ import annotations

import argparse
import json

from ctjax.deploy import export as E


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="a run directory (with model/) or a model directory")
    p.add_argument("--format", choices=E.EXPORT_FORMATS, required=True,
                   help="safetensors (a verified copy of the model directory), stablehlo (jax.export of the "
                        "full inference function) or onnx (through jax2onnx, the 'onnx' extra)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--adapter-only", action="store_true", help="onnx: convert only the CE-Adapter")


def run(args) -> int:
    out = E.export_model(args.run, args.out, args.format, adapter_only=args.adapter_only)
    if args.format == "safetensors":
        print(f"safetensors model directory: {out}")
    elif args.format == "stablehlo":
        for k, v in out.items():
            print(f"{k}: {v}")
    else:
        print(json.dumps(out, indent=1))
    return 0
