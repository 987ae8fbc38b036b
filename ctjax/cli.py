"""`ctjax` command line: one verb per pipeline step.

Each verb lives in its own module exposing `add_arguments(parser)` and `run(args) -> int`; the module is
imported only when its verb runs, so `ctjax --help` stays fast and optional parts stay optional.
"""

from __future__ import annotations

import argparse
import importlib
import sys

VERBS: dict[str, tuple[str, str]] = {
    "generate": ("data_pipeline.generate", "render a synthetic dataset (scenes, labels, tasks)"),
    "label": ("data_pipeline.label", "CE-RRT* labels: cost maps and reference traces per embodiment"),
    "viz": ("data_pipeline.viz", "rerun recording and PNG contact sheets of a dataset"),
    "train": ("ctjax.train_cli", "train VL-Tracer (stage 1) or CE-Adapter (stage 2) from a config"),
    "predict": ("ctjax.predict", "traces for images, instructions, goal pixels and embodiments"),
    "sweep": ("ctjax.sweep", "vmapped hyperparameter sweep in one jitted program"),
    "ablate": ("ctjax.ablate", "run every ablation config of a folder and write one table"),
    "eval": ("ctjax.eval.cli", "NaviTrace-style benchmark tables and closed-loop SR/SPL/STT"),
    "export": ("ctjax.export", "export weights: safetensors, StableHLO, ONNX"),
    "serve": ("ctjax.serve", "HTTP inference server for robot-side clients"),
    "demo": ("ctjax.demo", "the whole pipeline at small scale on the CPU"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ctjax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb, (module, help_text) in VERBS.items():
        p = sub.add_parser(verb, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if verb in sys.argv[1:2]:  # only the chosen verb's module is imported
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    sys_argv = sys.argv
    sys.argv = [sys_argv[0], *argv]
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    finally:
        sys.argv = sys_argv
    if not getattr(args, "verb", None):
        parser.print_help()
        return 2
    module = importlib.import_module(args._module)
    return int(module.run(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
