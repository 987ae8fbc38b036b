"""Import every module of the wheel (ctjax, data_pipeline) in the current environment; exit 1 naming each
module that fails. .ci/run calls it in the runtime-only venv, where no test extra is installed: a module
that needs an optional extra at import time (torch, transformers, onnx, ...) fails here."""
import importlib
import pkgutil
import sys

import ctjax
import data_pipeline

failed, n = [], 0
for pkg in (ctjax, data_pipeline):
    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        try:
            importlib.import_module(m.name)
            n += 1
        except Exception as e:  # noqa: BLE001 - every failure is reported, none hidden
            failed.append(f"{m.name}: {type(e).__name__}: {e}")
print(f"import_all: {n} modules imported, {len(failed)} failed")
for f in failed:
    print(f"import_all: FAILED {f}", file=sys.stderr)
sys.exit(1 if failed else 0)
