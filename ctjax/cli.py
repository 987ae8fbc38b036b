"""`ctjax` command line: one verb per pipeline step.

Each verb lives in its own module of `ctjax.commands` exposing `add_arguments(parser)` and `run(args) -> int`,
which parse arguments and call the library; the module is imported only when its verb runs, so `ctjax
--help` stays fast and optional parts stay optional. `ctjax --version` prints the version. Every verb that shows
progress draws bars on a terminal and one line per 10 % when stderr is not one; `--progress` forces the bars,
`--no-progress` turns progress off (ctjax.console).

One error boundary for every verb: a user error (`ctjax.errors.is_user_error`: a ValueError such as
UserError, ConfigError or DatasetError, or an OSError about a named path) ends the command with exit
status 2 and one line `ctjax VERB: error: MESSAGE` on stderr, no traceback; an environment failure
(`ctjax.errors.is_environment_error`: disk full, read-only file system, port in use) the same way with
exit status 1. `--debug` (anywhere on the
command line) or the environment variable CTJAX_DEBUG=1 lets the exception through with its traceback.
Other exceptions are bugs and keep their traceback. Ctrl-C exits with 130.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

import ctjax
from ctjax import console, errors

VERBS: dict[str, tuple[str, str]] = {
    "generate": ("ctjax.commands.generate", "render a synthetic dataset (scenes, labels, tasks)"),
    "label": ("ctjax.commands.label", "CE-RRT* labels: cost maps and reference traces per embodiment"),
    "data": ("ctjax.commands.data", "dataset figures: `ctjax data stats DATA` (issue 31's table, Markdown + JSON)"),
    "merge": ("ctjax.commands.merge", "check and merge a dataset made in parts (--shards A:B)"),
    "viz": ("ctjax.commands.viz", "rerun recording and PNG contact sheets of a dataset"),
    "train": ("ctjax.commands.train", "train VL-Tracer (stage 1) or CE-Adapter (stage 2) from a config"),
    "predict": ("ctjax.commands.predict", "traces for images, instructions, goal pixels and embodiments"),
    "sweep": ("ctjax.commands.sweep", "vmapped hyperparameter sweep in one jitted program"),
    "ablate": ("ctjax.commands.ablate", "run every ablation config of a folder and write one table"),
    "eval": ("ctjax.commands.eval", "NaviTrace-style benchmark tables and closed-loop SR/SPL/STT"),
    "results": ("ctjax.commands.results",
              "the ablation table: both stages out of fold at several seeds, calibrated, with intervals"),
    "export": ("ctjax.commands.export", "export weights: safetensors, StableHLO, ONNX"),
    "serve": ("ctjax.commands.serve", "HTTP inference server for robot-side clients"),
    "demo": ("ctjax.commands.demo", "the whole pipeline at small scale on the CPU"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ctjax", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"ctjax {ctjax.__version__}",
                        help="print the version (ctjax X.Y.Z) and exit")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb, (module, help_text) in VERBS.items():
        p = sub.add_parser(verb, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if verb in sys.argv[1:2]:  # only the chosen verb's module is imported
            importlib.import_module(module).add_arguments(p)
    return parser


def debug_requested(argv: list[str]) -> tuple[bool, list[str]]:
    """(debug?, argv without `--debug`): the flag is taken anywhere before a `--`; CTJAX_DEBUG=1 also."""
    cut = argv.index("--") if "--" in argv else len(argv)
    flag = "--debug" in argv[:cut]
    rest = [a for a in argv[:cut] if a != "--debug"] + argv[cut:]
    env = os.environ.get("CTJAX_DEBUG", "").strip().lower() not in ("", "0", "false", "no", "off")
    return flag or env, rest


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    debug, argv = debug_requested(argv)
    console.set_debug(debug)  # before any verb module is imported: --debug shows optional-backend messages
    sys_argv = sys.argv
    sys.argv = [sys_argv[0], *argv]
    try:
        parser = build_parser()
        parser.add_argument("--debug", action="store_true",
                            help="show the traceback of an error (also: environment variable CTJAX_DEBUG=1)")
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse: usage errors exit 2, --help 0 (in-process callers get the code)
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    finally:
        sys.argv = sys_argv
    if not getattr(args, "verb", None):
        parser.print_help()
        return 2
    console.configure_from_args(args)  # --progress: bars even when stderr is not a terminal
    try:
        module = importlib.import_module(args._module)
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"ctjax {args.verb}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the one error boundary of the command line
        env = errors.is_environment_error(e)  # disk full, read-only, port in use: exit 1
        if debug or not (env or errors.is_user_error(e)):
            raise
        print(f"ctjax {args.verb}: error: {errors.one_line(e)}", file=sys.stderr)
        return 1 if env else 2


if __name__ == "__main__":
    raise SystemExit(main())
