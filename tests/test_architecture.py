"""The package's shape, checked from its source (docs/architecture.md): which folder may import which, no
import cycle, no function-level import except for optional extras, no ImportError fallback around code of
the wheel, and no private name used across modules.

The oracle is the abstract syntax tree of every module of ``ctjax`` and ``data_pipeline``: nothing is
imported, so a violation is found even in a module that no test imports.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ctjax", "data_pipeline")

#: layer of each folder (lower imports nothing above it); docs/architecture.md draws the same table
LAYERS = {
    "core": 0,  # ctjax/{__init__, config, embodiments, errors, conventions, pytree, checkpoint, safeio, console,
    #             rundir}
    "data_pipeline": 1,
    "models": 2,
    "deploy": 3,
    "training": 4,
    "eval": 4,  # training and eval stand side by side: neither imports the other
    "top": 5,  # ctjax/{cli, demo, results}, ctjax/commands/
}
SIDE_BY_SIDE = {("training", "eval"), ("eval", "training")}

#: third-party modules that are optional extras (or oracles), imported where they are used
OPTIONAL = {"jax2onnx", "onnx", "onnxruntime", "torch", "transformers", "ompl", "torchvision"}


def layer_of(module: str) -> str:
    parts = module.split(".")
    if parts[0] == "data_pipeline":
        return "data_pipeline"
    if len(parts) == 1 or parts[1] in ("__init__", "config", "embodiments", "errors", "conventions", "pytree",
                                       "checkpoint", "safeio", "console", "rundir"):
        return "core"
    if parts[1] in ("models", "deploy", "training", "eval", "commands"):
        return "top" if parts[1] == "commands" else parts[1]
    return "top"


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            name = ".".join(rel.parts)
            out[name[: -len(".__init__")] if name.endswith(".__init__") else name] = path
    return out


MODULES = modules()


def _resolve(node: ast.ImportFrom, current: str) -> str:
    if not node.level:
        return node.module or ""
    base = current.split(".")
    if not MODULES[current].name == "__init__.py":
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imported(node, current: str) -> list[str]:
    """Project modules an import statement names (``from pkg import mod`` names ``pkg.mod``)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = _resolve(node, current)
        names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
    return [n for n in names if n.split(".")[0] in PACKAGES]


def _top_level(node) -> str:
    return (node.module or "").split(".")[0] if isinstance(node, ast.ImportFrom) else node.names[0].name.split(".")[0]


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def scan(name: str):
    """(module-level project imports, function-level imports [(line, module)], ImportError handlers [line],
    private names used from other project modules [(line, name)])."""
    tree = ast.parse(MODULES[name].read_text(), filename=str(MODULES[name]))
    top, nested, fallbacks, private = [], [], [], []
    aliases: dict[str, str] = {}  # local name -> project module

    def visit(node, depth: int, in_try_optional: bool = False):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            mods = imported(node, name)
            if depth == 0:
                top.extend(mods)
            elif _top_level(node) not in OPTIONAL:
                nested.append((node.lineno, ", ".join(mods) or _top_level(node)))
            for a in node.names:
                local = (a.asname or a.name).split(".")[0]
                if isinstance(node, ast.ImportFrom):
                    full = f"{_resolve(node, name)}.{a.name}"
                    if full in MODULES:
                        aliases[a.asname or a.name] = full
                    elif a.name.startswith("_") and _resolve(node, name).split(".")[0] in PACKAGES:
                        private.append((node.lineno, f"{_resolve(node, name)}.{a.name}"))
                elif a.name in MODULES and a.asname:
                    aliases[local] = a.name
            return
        if isinstance(node, ast.Try):
            for h in node.handlers:
                names = [h.type] if not isinstance(h.type, ast.Tuple) else list(h.type.elts)
                if any(isinstance(t, ast.Name) and t.id in ("ImportError", "ModuleNotFoundError") for t in names):
                    body_imports = [n for b in node.body for n in ast.walk(b) if isinstance(n, (ast.Import, ast.ImportFrom))]
                    if not body_imports or any(_top_level(n) not in OPTIONAL for n in body_imports):
                        fallbacks.append(h.lineno)
        if isinstance(node, ast.If) and _is_type_checking(node):
            return
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.attr.startswith("_") \
                and not node.attr.startswith("__") and node.value.id in aliases and aliases[node.value.id] != name:
            private.append((node.lineno, f"{aliases[node.value.id]}.{node.attr}"))
        inner = depth + (1 if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Lambda)) else 0)
        for child in ast.iter_child_nodes(node):
            visit(child, inner)

    # aliases first (module-level imports), then everything
    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            visit(node, 0)
    top.clear()
    for node in tree.body:
        visit(node, 0)
    return top, nested, fallbacks, private


SCANS = {m: scan(m) for m in MODULES}


def test_no_import_cycle():
    """Tarjan's strongly connected components over module-level imports: every component is one module."""
    graph = {m: sorted({d for d in SCANS[m][0] if d in MODULES and d != m}) for m in MODULES}
    index, low, stack, on, comps, counter = {}, {}, [], set(), [], [0]

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            comps.append(comp)

    for v in graph:
        if v not in index:
            strong(v)
    cycles = [sorted(c) for c in comps if len(c) > 1]
    assert not cycles, f"import cycles: {cycles}"


def test_layers():
    """A module imports only from its own folder or the folders below it (docs/architecture.md)."""
    bad = []
    for m, (top, *_rest) in SCANS.items():
        lm = layer_of(m)
        for d in top:
            if d not in MODULES and d.split(".")[0] not in PACKAGES:
                continue
            ld = layer_of(d)
            if ld == lm:
                continue
            if LAYERS[ld] > LAYERS[lm] or (lm, ld) in SIDE_BY_SIDE:
                bad.append(f"{m} ({lm}) imports {d} ({ld})")
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


@pytest.mark.parametrize("kind", ["function-level imports", "ImportError fallbacks", "private names across modules"])
def test_import_hygiene(kind):
    col = {"function-level imports": 1, "ImportError fallbacks": 2, "private names across modules": 3}[kind]
    bad = [f"{MODULES[m].relative_to(ROOT)}:{item if isinstance(item, int) else item[0]}"
           f"{'' if isinstance(item, int) else ' ' + item[1]}" for m, s in SCANS.items() for item in s[col]]
    assert not bad, f"{len(bad)} {kind}:\n" + "\n".join(bad)


def _package_of(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def test_scene_model_below_its_generators():
    """data_pipeline.scenes (the scene model) imports neither generator; v1 (layouts_v1) imports nothing of
    v2 (layouts), which builds on v1's slot filler (docs/architecture.md)."""
    deps = {m: {d for d in SCANS[m][0] if d in MODULES} for m in MODULES}
    bad = [f"data_pipeline.scenes imports {d}" for d in deps["data_pipeline.scenes"]
           if _package_of(d, "data_pipeline.layouts") or _package_of(d, "data_pipeline.layouts_v1")]
    bad += [f"{m} imports {d}" for m in MODULES if _package_of(m, "data_pipeline.layouts_v1")
            for d in deps[m] if _package_of(d, "data_pipeline.layouts")]
    assert not bad, "\n".join(bad)
    # the scan sees the edges this rule is about: v2's builder on v1's, both on the model
    assert "data_pipeline.layouts_v1.builder" in deps["data_pipeline.layouts.builder"]
    assert "data_pipeline.scenes" in deps["data_pipeline.layouts_v1.builder"]


def test_checker_finds_what_it_should(tmp_path):
    """The scanner against a hand-made package with one of each violation."""
    pkg = tmp_path / "ctjax"
    (pkg / "models").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "models" / "__init__.py").write_text("")
    (pkg / "models" / "a.py").write_text("from ctjax.models import b\n\ndef f():\n    import json\n    return b._x\n")
    (pkg / "models" / "b.py").write_text(
        "from ctjax.models import a\ntry:\n    import ctjax.models.a\nexcept ImportError:\n    pass\n")
    (pkg / "config.py").write_text("from ctjax.models import a\n")
    global MODULES
    saved = MODULES
    try:
        MODULES = {"ctjax": pkg / "__init__.py", "ctjax.models": pkg / "models" / "__init__.py",
                   "ctjax.models.a": pkg / "models" / "a.py", "ctjax.models.b": pkg / "models" / "b.py",
                   "ctjax.config": pkg / "config.py"}
        a, b, c = scan("ctjax.models.a"), scan("ctjax.models.b"), scan("ctjax.config")
    finally:
        MODULES = saved
    assert a[0] == ["ctjax.models.b"] and a[1] == [(4, "json")] and a[3] == [(5, "ctjax.models.b._x")]
    assert b[0] == ["ctjax.models.a", "ctjax.models.a"] and b[2] == [4]
    assert layer_of("ctjax.config") == "core" and layer_of(c[0][0]) == "models"


#: every module of both packages (issue 28 "done when": the giants split at their seams, ../shared/STYLE.md
#: habit 22): no module over 700 lines, no function over 120
SIZE_CHECKED = ("ctjax/", "data_pipeline/")
MAX_MODULE_LINES, MAX_FUNCTION_LINES = 700, 120


def test_split_folders_stay_under_the_size_limits():
    """No module of a split folder over 700 lines, no function (or method) over 120, counted from the AST."""
    bad = []
    checked = 0
    for m, path in MODULES.items():
        rel = path.relative_to(ROOT).as_posix()
        if not rel.startswith(SIZE_CHECKED):
            continue
        checked += 1
        text = path.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            bad.append(f"{rel}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    bad.append(f"{rel}:{node.lineno} {node.name}: {n} lines")
    assert checked >= len(SIZE_CHECKED), f"no module under {SIZE_CHECKED}"
    assert not bad, "too large:\n" + "\n".join(bad)


def test_server_http_side_is_standard_library_and_blind_to_the_service():
    """The server's three parts (docs/serving.md): ``deploy.httpio`` (HTTP reading and every HTTP limit)
    imports only the standard library, so it cannot reach into the service or the model; the batcher
    imports nothing of the service; only ``deploy.serve`` puts them together."""
    stdlib = set(sys.stdlib_module_names)
    tree = ast.parse(MODULES["ctjax.deploy.httpio"].read_text())
    roots = [_top_level(n) for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert roots and all(r in stdlib or r == "__future__" for r in roots), roots
    assert "ctjax.deploy.serve" not in SCANS["ctjax.deploy.batcher"][0]
    assert {"ctjax.deploy.httpio", "ctjax.deploy.batcher"} <= set(SCANS["ctjax.deploy.serve"][0])


#: modules that may print: the command line (its verbs, the entry point, the console helpers)
MAY_PRINT = ("ctjax/commands/", "ctjax/cli.py", "ctjax/console.py")
#: the one scoped environment change: JAX_PLATFORMS=cpu around spawning the generator's workers (they
#: inherit the environment at spawn), restored in a ``finally`` before the function returns
ENVIRON_ALLOWANCE = {"data_pipeline/generate.py": "_generate_parallel"}


def _main_entry_points(tree: ast.Module) -> set[int]:
    """Line spans of a module's own ``python -m`` entry point: a top-level ``main`` when the module has an
    ``if __name__ == "__main__":`` block (a command of its own, e.g. ``python -m ctjax.training.reach``)."""
    has_main_guard = any(isinstance(n, ast.If) and isinstance(n.test, ast.Compare)
                         and isinstance(n.test.left, ast.Name) and n.test.left.id == "__name__" for n in tree.body)
    return {ln for n in tree.body if has_main_guard and isinstance(n, ast.FunctionDef) and n.name == "main"
            for ln in range(n.lineno, n.end_lineno + 1)}


def library_output_violations(tree: ast.Module, rel: str) -> list[str]:
    """``print(...)`` calls outside a module's own entry point, and assignments to ``os.environ`` (item,
    ``setdefault``, ``update``, ``pop``, ``clear``, ``putenv``) outside ``ENVIRON_ALLOWANCE``."""
    entry = _main_entry_points(tree)
    allowed_env = {ln for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)
                   and ENVIRON_ALLOWANCE.get(rel) == n.name for ln in range(n.lineno, n.end_lineno + 1)}

    def is_environ(node) -> bool:
        return (isinstance(node, ast.Attribute) and node.attr == "environ"
                and isinstance(node.value, ast.Name) and node.value.id == "os")

    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print" \
                and node.lineno not in entry:
            bad.append(f"{rel}:{node.lineno} print()")
        env = None
        if isinstance(node, (ast.Assign, ast.AugAssign, ast.Delete)):
            targets = node.targets if isinstance(node, (ast.Assign, ast.Delete)) else [node.target]
            if any(isinstance(t, ast.Subscript) and is_environ(t.value) for t in targets) or \
                    any(is_environ(t) for t in targets):
                env = "os.environ[...] ="
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            f = node.func
            if is_environ(f.value) and f.attr in ("setdefault", "update", "pop", "popitem", "clear"):
                env = f"os.environ.{f.attr}()"
            elif f.attr in ("putenv", "unsetenv") and isinstance(f.value, ast.Name) and f.value.id == "os":
                env = f"os.{f.attr}()"
        if env and node.lineno not in allowed_env:
            bad.append(f"{rel}:{node.lineno} {env}")
    return sorted(bad, key=lambda b: int(b.split(":")[1].split(" ")[0]))


def test_library_modules_neither_print_nor_set_the_environment():
    """Below ``ctjax/commands/`` nothing prints (a function returns what it has to say or takes the
    ``log`` a command passes) and nothing changes ``os.environ`` behind its caller's back (issue 28)."""
    bad = []
    for m, path in MODULES.items():
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith(MAY_PRINT):
            continue
        found = library_output_violations(ast.parse(path.read_text()), rel)
        bad += found
    assert not bad, "library output or environment changes:\n" + "\n".join(bad)


def test_output_scan_finds_what_it_should():
    """The scan against hand-written modules: one of each violation, and what it must let pass."""
    src = ("import os\n"
           "def f():\n    print('x')\n"                      # 3: print
           "def g():\n    os.environ['A'] = '1'\n"            # 5: item assignment
           "def h():\n    os.environ.setdefault('B', '2')\n"  # 7: setdefault
           "def k():\n    os.putenv('C', '3')\n"              # 9: putenv
           "def ok():\n    return os.environ.get('D')\n"      # reading is fine
           "def main():\n    print('entry point')\n"          # a python -m entry point ...
           "if __name__ == '__main__':\n    main()\n")        # ... with its guard
    assert library_output_violations(ast.parse(src), "x.py") == [
        "x.py:3 print()", "x.py:5 os.environ[...] =", "x.py:7 os.environ.setdefault()", "x.py:9 os.putenv()"]
    no_guard = "def main():\n    print('not an entry point without the guard')\n"
    assert library_output_violations(ast.parse(no_guard), "y.py") == ["y.py:2 print()"]


def _calls(tree: ast.AST) -> list[str]:
    """Dotted names of the calls in ``tree`` (``loop.fit_loop(...)`` -> "loop.fit_loop")."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f, parts = node.func, []
            while isinstance(f, ast.Attribute):
                parts.append(f.attr)
                f = f.value
            if isinstance(f, ast.Name):
                out.append(".".join([f.id, *reversed(parts)]))
    return out


def test_one_host_loop_the_sweep_runs_on_fit_loop():
    """Issue 28 item 1: the sweep is a ``Stage`` on ``loop.fit_loop``, with no chunk loop of its own (no
    ``while``, no progress bar, no checkpoint of the training state, no ``metrics.jsonl`` writer, no print:
    only ``best/`` is its own); the training modules stay under the size limits."""
    tree = ast.parse(MODULES["ctjax.training.sweep"].read_text())
    calls = _calls(tree)
    assert "loop.fit_loop" in calls and "loop.Stage" in calls
    assert not [n for n in ast.walk(tree) if isinstance(n, ast.While)], "sweep.py has a loop of its own"
    assert not {"print", "console.bar", "console.write", "open"} & set(calls), "sweep.py writes or prints itself"
    saves = [f.name for f in ast.walk(tree) if isinstance(f, ast.FunctionDef) and "checkpoint.save" in _calls(f)]
    assert saves == ["write_results"], saves  # the best run's checkpoint; the stacked state is fit_loop's
    bad = []
    for m, path in MODULES.items():
        if m.startswith("ctjax.training.") or m == "ctjax.commands.sweep":
            text = path.read_text()
            if len(text.splitlines()) > MAX_MODULE_LINES:
                bad.append(f"{m}: {len(text.splitlines())} lines")
            bad += [f"{m}:{n.lineno} {n.name}: {n.end_lineno - n.lineno + 1} lines" for n in ast.walk(ast.parse(text))
                    if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno >= MAX_FUNCTION_LINES]
    assert not bad, "too large:\n" + "\n".join(bad)


def test_only_loop_decides_the_runner():
    """The CPU-vs-``lax.scan`` runner choice is ``loop.use_python_loop`` (``make_runner``) alone: no other
    training module asks for the backend or compares a setting with "python" / "scan"; both stages go
    through ``make_runner`` and draw their keys with ``loop.draw_key``."""
    found = []
    for m, path in MODULES.items():
        if not m.startswith("ctjax.training.") or m == "ctjax.training.loop":
            continue
        tree = ast.parse(path.read_text())
        if any(isinstance(n, ast.Attribute) and n.attr == "default_backend" for n in ast.walk(tree)):
            found.append(f"{m}: default_backend")
        for n in ast.walk(tree):
            if isinstance(n, ast.Compare):
                consts = {c.value for c in ast.walk(n) if isinstance(c, ast.Constant)}
                if consts & {"python", "scan"}:
                    found.append(f"{m}:{n.lineno} compares with {sorted(consts & {'python', 'scan'})}")
    assert not found, found
    loop_calls = set(_calls(ast.parse(MODULES["ctjax.training.loop"].read_text())))
    assert "jax.default_backend" in loop_calls
    for stage in ("stage1", "stage2"):
        calls = set(_calls(ast.parse(MODULES[f"ctjax.training.{stage}"].read_text())))
        assert calls & {"loop.make_runner", "host_loop.make_runner"}, stage
        assert calls & {"loop.draw_key", "host_loop.draw_key"}, stage
        assert calls & {"loop.new_state", "host_loop.new_state"}, stage


def _calls_named(tree, name: str) -> list[ast.Call]:
    """Every call in ``tree`` of a function spelled ``name`` or ``X.name``."""
    return [n for n in ast.walk(tree) if isinstance(n, ast.Call)
            and ((isinstance(n.func, ast.Name) and n.func.id == name)
                 or (isinstance(n.func, ast.Attribute) and n.func.attr == name))]


def _enclosing_functions(tree) -> dict[int, str]:
    """id(node) -> the name of the innermost function around it."""
    out = {}

    def visit(node, fn):
        for child in ast.iter_child_nodes(node):
            inner = child.name if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) else fn
            out[id(child)] = inner
            visit(child, inner)

    visit(tree, None)
    return out


def test_models_see_only_their_own_config_and_resolve_the_backbone_once():
    """Issue 28 item 4: no function of ``ctjax.models`` takes (or imports) the whole ``ExperimentConfig``;
    ``tracer.check_config`` is defined once and called only by ``tracer.arch``, where the config enters the
    model; the backbone's checkpoint directory and config.json are resolved only by ``models.backbone``
    (``bert`` reads them for itself); one input validator per model (``check_inputs``), which
    ``deploy.inference.check_inputs`` calls; nothing in ``ctjax.models`` or ``ctjax.deploy`` prints."""
    bad = []
    check_defs, check_calls, bb_calls, validators = [], [], [], {}
    for m, path in MODULES.items():
        if not m.startswith("ctjax."):
            continue
        tree = ast.parse(path.read_text())
        rel = path.relative_to(ROOT).as_posix()
        where = _enclosing_functions(tree)
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if node.name == "check_config":
                    check_defs.append(m)
                if m.startswith("ctjax.models.") and node.name in ("check_inputs", "validate_inputs"):
                    validators.setdefault(m, []).append(node.name)
                if m.startswith("ctjax.models."):
                    for a in [*node.args.posonlyargs, *node.args.args, *node.args.kwonlyargs]:
                        if a.annotation is not None and "ExperimentConfig" in ast.unparse(a.annotation):
                            bad.append(f"{rel}:{node.lineno} {node.name}({a.arg}: ExperimentConfig)")
            if m.startswith("ctjax.models.") and isinstance(node, ast.ImportFrom) and \
                    any(a.name == "ExperimentConfig" for a in node.names):
                bad.append(f"{rel}:{node.lineno} imports ExperimentConfig")
        check_calls += [(m, where.get(id(c))) for c in _calls_named(tree, "check_config")]
        bb_calls += [(m, c.lineno) for name in ("resolve_path", "load_config") for c in _calls_named(tree, name)
                     if isinstance(c.func, ast.Attribute) and ast.unparse(c.func.value) == "bert"]
        if m.startswith(("ctjax.models.", "ctjax.deploy.")):
            bad += [f"{rel}:{c.lineno} prints" for c in _calls_named(tree, "print") + _calls_named(tree, "print_exc")]
    assert not bad, "\n".join(bad)
    assert check_defs == ["ctjax.models.tracer"], check_defs
    assert check_calls == [("ctjax.models.tracer", "arch")], check_calls
    assert bb_calls and {m for m, _ in bb_calls} == {"ctjax.models.backbone"}, bb_calls
    assert validators == {"ctjax.models.adapter": ["check_inputs"], "ctjax.models.tracer": ["check_inputs"]}, validators
    inf = ast.parse(MODULES["ctjax.deploy.inference"].read_text())
    fn = next(n for n in inf.body if isinstance(n, ast.FunctionDef) and n.name == "check_inputs")
    called = {ast.unparse(c.func) for c in _calls_named(fn, "check_inputs")}
    assert called == {"adapter.check_inputs", "tracer.check_inputs"}, called
