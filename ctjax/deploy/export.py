"""Model directories and weight export: safetensors + JSON, StableHLO (``jax.export``), ONNX.

Model directory (written by stage-2 training through ``save_model``; ``RUN/model/`` of a run)::

    model.json            format/version, the resolved config as TOML text (``config.to_toml``), the
                          embodiment names, the input conventions, the proposer and the files + sha256
    adapter.safetensors   every CE-Adapter parameter under its flattened path (``encoder.stage0...``),
                          float32, C-contiguous
    tracer.safetensors    (proposer "vl_tracer") only the trainable VL-Tracer subtree (LoRA, visual
                          tokenizer, pose MLP, prediction tokens, head); the frozen backbone is
                          referenced by ``proposer.backbone`` ("minilm" or a checkpoint path), not copied
    backbone.safetensors  only for a ``random:...`` test backbone, which cannot be referenced

``load_model`` checks ``model.json``'s own checksum (``manifest_sha256``, see ``ctjax.checkpoint``), reads
each weight file once, checks its size and sha256 against ``model.json`` and parses the bytes it hashed;
a missing, unreadable, truncated, damaged or edited file raises ``checkpoint.IntegrityError`` (a
``ValueError``) naming the file and what to do. It then rebuilds every pytree against a
``jax.eval_shape`` template of its ``init`` and rejects missing, extra, misshapen or wrongly typed keys
by name. Weights are read only from safetensors. A model directory of format version 1 (per-file sha256,
but no checksum of ``model.json`` itself) still loads, with a warning; write it again (``ctjax export
RUN --format safetensors``) to add one. StableHLO and ONNX exports list their files with sizes and sha256
in their JSON (``crosstracer.json``, ``onnx_export.json``); ``load_stablehlo`` and ``verify_export``
check them.

Exports (``ctjax export RUN --format safetensors|stablehlo|onnx --out DIR``, RUN a run or model dir):
  safetensors  a verified copy of the model directory
  stablehlo    ``DIR/crosstracer.stablehlo`` (``jax.export`` serialisation of the full inference function,
               symbolic batch ``b``, weights embedded), ``DIR/crosstracer.mlir.bc`` (its portable
               StableHLO bytecode for other StableHLO consumers) and ``DIR/crosstracer.json`` (inputs,
               outputs, conventions)
  onnx         ``DIR/ce_adapter.onnx`` (+ ``DIR/crosstracer.onnx`` where jax2onnx converts the full
               function), converted by ``python -m ctjax.commands.export_onnx`` in a separate process, because
               jax2onnx pulls Flax, which the core package never imports
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import save as st_save

from ctjax import checkpoint, pytree, safeio
from ctjax import config as config_mod
from ctjax import embodiments as emb_table
from ctjax.config import ExperimentConfig
from ctjax.deploy import inference
from ctjax.models import adapter, bert, nn, tracer
from ctjax.models import backbone as backbone_mod

FORMAT = "ctjax-model"
VERSION = 2
OLD_VERSIONS = (1,)  # loaded with a warning: no checksum of model.json itself
WEIGHT_FILES = ("adapter.safetensors", "tracer.safetensors", "backbone.safetensors")
STABLEHLO_FILE = "crosstracer.stablehlo"
PROPOSERS = ("vl_tracer", "straight")


@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    """A loaded model: config, weights and what the inference function needs to know. ``adapter_arch``
    and ``tracer_arch`` (None for the straight-line proposer) are the models' static descriptions, made
    once from ``cfg`` (the tracer's backbone resolved once) unless given."""

    cfg: ExperimentConfig
    adapter_params: dict
    tracer_params: dict | None  # {"frozen": backbone, "train": trainable} for proposer "vl_tracer"
    proposer: str  # "vl_tracer" | "straight"
    embodiments: tuple[str, ...]
    meta: dict = dataclasses.field(default_factory=dict)
    model_dir: Path | None = None
    adapter_arch: adapter.Arch | None = None
    tracer_arch: tracer.Arch | None = None

    def __post_init__(self):
        if self.adapter_arch is None:
            object.__setattr__(self, "adapter_arch", adapter.arch(self.cfg.adapter, self.cfg.data))
        if self.tracer_arch is None and self.proposer == "vl_tracer":
            object.__setattr__(self, "tracer_arch", tracer.arch(self.cfg.tracer, self.cfg.data))


# ------------------------------------------------------------------------------------------- helpers
_atomic_bytes = checkpoint.atomic_write_bytes  # one atomic-write helper for checkpoints and exports


def _write_safetensors(path: Path, tree) -> dict:
    flat = {k: np.ascontiguousarray(np.asarray(v)) for k, v in pytree.flatten_params(tree).items()}
    data = st_save(flat, metadata={"format": FORMAT})
    _atomic_bytes(path, data)
    os.chmod(path, 0o644)
    return {**checkpoint.file_entry(path.name, data), "num_tensors": len(flat),
            "num_params": int(sum(v.size for v in flat.values()))}


def check_tree(flat: dict, template, source: str) -> dict:
    """Rebuild a pytree from flat arrays against a ``ShapeDtypeStruct`` template; ValueError naming
    missing, extra, misshapen and wrongly typed keys (prefixed by ``source``)."""
    want = pytree.flatten_params(template)
    wrong_dtype = sorted(
        f"{k}: expected {np.dtype(want[k].dtype).name}, got {np.asarray(flat[k]).dtype.name}"
        for k in set(want) & set(flat)
        if np.asarray(flat[k]).dtype != np.dtype(want[k].dtype)
    )
    try:
        tree = pytree.unflatten_params(flat, template)
    except ValueError as e:
        extra = f"; wrong dtypes: {wrong_dtype}" if wrong_dtype else ""
        raise ValueError(f"{source}: {e}{extra}") from None
    if wrong_dtype:
        raise ValueError(f"{source}: parameter tree mismatch; wrong dtypes: {wrong_dtype}")
    return tree


def adapter_template(cfg: ExperimentConfig):
    m = adapter.arch(cfg.adapter, cfg.data)
    return jax.eval_shape(lambda k: adapter.init(k, m), jax.random.key(0))


def tracer_train_template(cfg: ExperimentConfig, m: tracer.Arch | None = None):
    """The trainable VL-Tracer tree's shapes (``m``: the already resolved ``tracer.arch`` of ``cfg``)."""
    m = tracer.arch(cfg.tracer, cfg.data) if m is None else m
    return jax.eval_shape(lambda k: tracer.init_train(k, m), jax.random.key(0))


def backbone_template(cfg: ExperimentConfig, m: tracer.Arch | None = None):
    bb = backbone_mod.resolve(cfg.tracer.backbone) if m is None else m.backbone
    return bert.param_shapes(bb.config)


def input_conventions(cfg: ExperimentConfig, proposer: str = "vl_tracer") -> dict:
    s = (tracer.input_size(cfg.tracer, cfg.data.image_size) if proposer == "vl_tracer"
         else cfg.data.image_size)  # inference.image_size
    n = cfg.data.num_waypoints
    image = {"layout": "HWC", "dtype": "float32", "range": [0.0, 1.0], "channels": "RGB", "size": [s, s],
             "resize": "cv2.INTER_AREA from any size (host side)"}
    if s != cfg.data.image_size:  # tracer.image_size: the adapter reads an in-graph copy
        image["adapter_size"] = [cfg.data.image_size] * 2
    return {
        "image": image,
        "trace": {"shape": [n, 2], "range": [-1.0, 1.0], "x": "column", "y": "row",
                  "to_pixels": "u = (x + 1) / 2 * W, v = (y + 1) / 2 * H",
                  "pixel_centres": "half-integers: pixel (row r, col c) has centre u = c + 0.5, v = r + 0.5"},
        "num_waypoints": n,
        "start": "bottom centre: u = W / 2, v = H - 0.5",
        "goal_px": "[x, y] = [col, row] pixels of the original image, normalised like traces",
        "instruction": f"tokenized to tracer.max_text_len = {cfg.tracer.max_text_len} ids with the backbone tokenizer",
    }


# ---------------------------------------------------------------------------------------- save / load
def save_model(model_dir, cfg: ExperimentConfig, adapter_params, tracer_train_params=None, *, backbone=None) -> Path:
    """Write a model directory (see the module docstring) and return its path.

    ``tracer_train_params``: the trainable VL-Tracer subtree (``params["train"]``), or the whole
    ``{"frozen", "train"}`` tree (the frozen part is then written only for a ``random:`` backbone);
    None means the straight-line proposer. ``backbone``: how the frozen backbone is found at load time
    ("minilm" or a checkpoint directory; default ``cfg.tracer.backbone``). Every tree is checked
    against its ``eval_shape`` template first, so a mismatch fails here, naming the keys.
    """
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    frozen = None
    if isinstance(tracer_train_params, dict) and set(tracer_train_params) == {"frozen", "train"}:
        frozen, tracer_train_params = tracer_train_params["frozen"], tracer_train_params["train"]
    proposer = "straight" if tracer_train_params is None else "vl_tracer"
    if proposer == "straight" and cfg.proposer.kind != "straight":
        warnings.warn(
            f"save_model: proposer.kind is {cfg.proposer.kind!r} but no VL-Tracer params were given; the model "
            "will propose straight lines (bottom centre -> goal pixel) at inference", stacklevel=2)
        cfg = config_mod.replace(cfg, **{"proposer.kind": "straight"})  # model.json's config says what it holds
    if proposer == "vl_tracer":
        spec = cfg.tracer.backbone if backbone is None else str(backbone)
        if spec != "minilm" and not spec.startswith("random:"):
            spec = str(Path(spec).expanduser().resolve())
        cfg = config_mod.replace(cfg, **{"tracer.backbone": spec})
        if spec.startswith("random:") and frozen is None:
            raise ValueError(
                f"backbone: {spec!r} is a random test backbone and cannot be referenced; pass the whole tracer "
                "tree {'frozen': ..., 'train': ...} as tracer_train_params so that it is stored"
            )
    host = lambda t: jax.tree_util.tree_map(lambda x: np.asarray(x), t)  # noqa: E731
    adapter_params = host(adapter_params)
    check_tree(pytree.flatten_params(adapter_params), adapter_template(cfg), "adapter_params")
    files = {"adapter": _write_safetensors(model_dir / "adapter.safetensors", adapter_params)}
    prop = {"kind": proposer}
    if proposer == "vl_tracer":
        tarch = tracer.arch(cfg.tracer, cfg.data)
        tracer_train_params = host(tracer_train_params)
        check_tree(pytree.flatten_params(tracer_train_params), tracer_train_template(cfg, tarch), "tracer_train_params")
        files["tracer"] = _write_safetensors(model_dir / "tracer.safetensors", tracer_train_params)
        prop.update(backbone=cfg.tracer.backbone, max_text_len=cfg.tracer.max_text_len)
        if cfg.tracer.backbone.startswith("random:"):
            frozen = host(frozen)
            check_tree(pytree.flatten_params(frozen), backbone_template(cfg, tarch), "tracer frozen backbone")
            files["backbone"] = _write_safetensors(model_dir / "backbone.safetensors", frozen)
        else:
            (model_dir / "backbone.safetensors").unlink(missing_ok=True)
    else:
        for stale in ("tracer.safetensors", "backbone.safetensors"):
            (model_dir / stale).unlink(missing_ok=True)
    names = tuple(cfg.data.embodiments)
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "name": cfg.name,
        "config_toml": config_mod.to_toml(cfg),
        "embodiments": list(names),
        "navitrace_names": [emb_table.navitrace_name(n) if n in emb_table.EMBODIMENTS else n for n in names],
        "proposer": prop,
        "use_adapter": bool(cfg.use_adapter),
        "inputs": input_conventions(cfg, proposer),
        "files": files,
    }
    meta = checkpoint.seal(meta)
    _atomic_bytes(model_dir / "model.json", (json.dumps(meta, indent=1) + "\n").encode())
    return model_dir


def resolve_model_dir(path) -> Path:
    """A model directory, or a run directory holding one in ``model/``."""
    p = Path(path).expanduser()
    if (p / "model.json").is_file():
        return p
    if (p / "model" / "model.json").is_file():
        return p / "model"
    raise FileNotFoundError(
        f"{p}: not a model directory (no model.json) nor a run directory with model/model.json; "
        "stage-2 training writes RUN/model/ through ctjax.deploy.export.save_model"
    )


_REDO = ("re-export it from its run (rerun `ctjax train` on the run directory writes RUN/model again) or "
         "restore the model directory from a copy")


def _load_tree(model_dir: Path, entry, template, what: str, verify: bool):
    mj = model_dir / "model.json"
    if (not isinstance(entry, dict) or entry.get("file") not in WEIGHT_FILES
            or not (isinstance(entry.get("sha256"), str) and len(entry["sha256"]) == 64)
            or ("bytes" in entry and not isinstance(entry["bytes"], int))):
        raise checkpoint.IntegrityError(mj, f"files: the {what} entry must be {{'file': one of {list(WEIGHT_FILES)}, "
                                        f"'sha256': 64 hex digits, 'bytes': int}}, got {str(entry)[:200]}", _REDO)
    path = model_dir / entry["file"]
    data = checkpoint.read_verified(path, entry, f"the {what} weights listed in model.json", _REDO, verify=verify)
    flat = checkpoint.parse_safetensors(path, data, f"the {what} weights", _REDO)
    return check_tree(flat, template, str(path))


def check_meaning(mj: Path, meta: dict, cfg: ExperimentConfig, proposer: str) -> None:
    """model.json's own fields must say what its stored config says (issue 30: a re-sealed model.json with
    the embodiment list reversed, the proposer switched or the adapter flag flipped is refused)."""
    names = list(cfg.data.embodiments)
    if meta["embodiments"] != names:
        raise checkpoint.IntegrityError(mj, f"embodiments {meta['embodiments']} differ from the stored config's "
                                        f"data.embodiments {names} (the row order of the embodiment table)", _REDO)
    if "use_adapter" in meta and meta["use_adapter"] is not bool(cfg.use_adapter):
        raise checkpoint.IntegrityError(mj, f"use_adapter {meta['use_adapter']!r} differs from the stored config's "
                                        f"use_adapter = {str(bool(cfg.use_adapter)).lower()}", _REDO)
    files = meta.get("files") or {}
    if (proposer == "vl_tracer") != (cfg.proposer.kind == "vl_tracer") and (proposer == "vl_tracer" or "tracer" in files):
        raise checkpoint.IntegrityError(mj, f"proposer.kind {proposer!r} differs from the stored config's "
                                        f"proposer.kind = {cfg.proposer.kind!r}", _REDO)
    if proposer == "straight" and "tracer" in files:
        raise checkpoint.IntegrityError(mj, "proposer.kind 'straight', but files lists VL-Tracer weights", _REDO)


def load_model(model_dir, *, verify: bool = True) -> Model:
    """Load a model directory (or ``RUN/model``): every file verified (``verify=False`` skips only the
    weight files' checksums), weights only from safetensors, checked by name."""
    model_dir = resolve_model_dir(model_dir)
    mj = model_dir / "model.json"
    meta = checkpoint.read_json(mj, "model description", _REDO)
    sealed = checkpoint.check_sealed(mj, meta, "model description", _REDO)
    version = meta.get("version")
    if meta.get("format") != FORMAT or version not in (VERSION, *OLD_VERSIONS):
        raise checkpoint.IntegrityError(mj, f"expected format {FORMAT!r} version {VERSION}, got {meta.get('format')!r} "
                                        f"version {version!r}")
    if version == VERSION and not sealed:
        raise checkpoint.IntegrityError(mj, "manifest_sha256: missing (every version-2 model.json carries it)", _REDO)
    if version != VERSION:
        warnings.warn(f"{mj}: a version-{version} model directory; model.json itself carries no checksum (its weight "
                      "files do). `ctjax export DIR --format safetensors --out NEW` writes a checksummed copy",
                      stacklevel=2)
    for key, kind in (("config_toml", str), ("embodiments", list), ("proposer", dict), ("files", dict)):
        if not isinstance(meta.get(key), kind):
            raise checkpoint.IntegrityError(mj, f"{key}: missing or not a {kind.__name__}", _REDO)
    if not all(isinstance(e, str) for e in meta["embodiments"]):
        raise checkpoint.IntegrityError(mj, "embodiments: expected a list of names", _REDO)
    try:
        cfg = config_mod.from_dict(tomllib.loads(meta["config_toml"]), str(mj))
    except (tomllib.TOMLDecodeError, ValueError, TypeError, KeyError, RecursionError) as e:
        raise checkpoint.IntegrityError(mj, f"config_toml: not a valid ctjax config ({str(e)[:200]})", _REDO) from None
    proposer = meta["proposer"].get("kind")
    if proposer not in PROPOSERS:
        raise checkpoint.IntegrityError(mj, f"proposer.kind must be one of {PROPOSERS}, got {proposer!r}")
    check_meaning(mj, meta, cfg, proposer)
    files = meta["files"]
    if "adapter" not in files or (proposer == "vl_tracer" and "tracer" not in files):
        raise checkpoint.IntegrityError(mj, f"files: expected entries {['adapter', 'tracer'] if proposer == 'vl_tracer' else ['adapter']}, "
                                        f"got {sorted(files)}", _REDO)
    adapter_params = _load_tree(model_dir, files["adapter"], adapter_template(cfg), "CE-Adapter", verify)
    tracer_params = tarch = None
    if proposer == "vl_tracer":
        tarch = tracer.arch(cfg.tracer, cfg.data)  # the backbone resolved here, once
        train = _load_tree(model_dir, files["tracer"], tracer_train_template(cfg, tarch), "VL-Tracer", verify)
        if "backbone" in files:
            frozen = _load_tree(model_dir, files["backbone"], backbone_template(cfg, tarch), "backbone", verify)
        else:
            frozen = backbone_mod.load(tarch.backbone)
        tracer_params = {"frozen": frozen, "train": train}
    return Model(cfg=cfg, adapter_params=adapter_params, tracer_params=tracer_params, proposer=proposer,
                 embodiments=tuple(meta["embodiments"]), meta=meta, model_dir=model_dir, tracer_arch=tarch)


def model_from_params(cfg: ExperimentConfig, adapter_params, tracer_params=None, *,
                      tracer_arch: tracer.Arch | None = None) -> Model:
    """An in-memory Model (no directory), e.g. right after training (``tracer_arch``: the resolved
    ``tracer.arch`` of ``cfg`` where the caller has it)."""
    dev = lambda t: None if t is None else jax.tree_util.tree_map(jnp.asarray, t)  # noqa: E731
    return Model(cfg=cfg, adapter_params=dev(adapter_params), tracer_params=dev(tracer_params),
                 proposer="straight" if tracer_params is None else "vl_tracer",
                 embodiments=tuple(cfg.data.embodiments), tracer_arch=tracer_arch)


def random_params(template, seed: int = 0, std: float = 0.1):
    """NumPy random weights shaped like a ``ShapeDtypeStruct`` template (no XLA compiles; for tests and
    benchmarks): norm scales 1 + N(0, std), everything else N(0, std)."""
    rng = np.random.default_rng(seed)

    def leaf(path, s):
        x = rng.normal(0.0, std, s.shape)
        if pytree.path_to_key(path).endswith(".scale"):
            x = x + 1.0
        return x.astype(s.dtype)

    return jax.tree_util.tree_map_with_path(leaf, template)


def random_model(cfg: ExperimentConfig, seed: int = 0, *, proposer: str = "straight") -> Model:
    """A Model with random weights (``random_params``) for tests and benchmarks; for "vl_tracer" the
    backbone is random too when ``cfg.tracer.backbone`` is a ``random:`` spec, else loaded."""
    ap = random_params(adapter_template(cfg), seed)
    tp = None
    if proposer == "vl_tracer":
        tarch = tracer.arch(cfg.tracer, cfg.data)
        frozen = (random_params(backbone_template(cfg, tarch), seed + 1, std=0.02) if tarch.backbone.path is None
                  else backbone_mod.load(tarch.backbone))
        tp = {"frozen": frozen, "train": random_params(tracer_train_template(cfg, tarch), seed + 2)}
        return model_from_params(cfg, ap, tp, tracer_arch=tarch)
    return model_from_params(cfg, ap, tp)


# ------------------------------------------------------------------------------------------ StableHLO
def export_stablehlo(model: Model, out_dir) -> dict[str, Path]:
    """Serialise the full inference function (symbolic batch ``b``, weights embedded) to ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (b,) = jax.export.symbolic_shape("b")
    fn = inference.make_infer_fn(model, jit=False)
    exp = jax.export.export(jax.jit(fn))(*inference.input_specs(model, b))
    paths = {"stablehlo": out_dir / STABLEHLO_FILE, "mlir_bc": out_dir / "crosstracer.mlir.bc",
             "json": out_dir / "crosstracer.json"}
    blobs = {paths["stablehlo"].name: bytes(exp.serialize()), paths["mlir_bc"].name: bytes(exp.mlir_module_serialized)}
    for name, data in blobs.items():
        _atomic_bytes(out_dir / name, data)
    desc = {
        "format": "jax.export",
        "file": STABLEHLO_FILE,
        "stablehlo_bytecode": paths["mlir_bc"].name,
        "load": "jax.export.deserialize(open(file, 'rb').read()).call(*inputs)",
        "platforms": list(exp.platforms),
        "inputs": [{"name": n, "shape": [str(d) for d in a.shape], "dtype": str(a.dtype)}
                   for n, a in zip(inference.INPUT_NAMES, exp.in_avals)],
        "outputs": [{"name": n, "shape": [str(d) for d in a.shape], "dtype": str(a.dtype)}
                    for n, a in zip(sorted(inference.OUTPUT_NAMES), exp.out_avals)],
        "output_tree": "dict with keys " + ", ".join(sorted(inference.OUTPUT_NAMES)),
        "embodiments": list(model.embodiments),
        "proposer": model.proposer,
        "conventions": input_conventions(model.cfg, model.proposer),
        "meaning": {
            "images": "RGB HWC float32 in [0, 1] at the model size",
            "input_ids": "backbone token ids, zeros where has_text is false",
            "text_mask": "true on real tokens",
            "goal_xy": "normalised goal pixel [x, y] in [-1, 1], ignored where has_pose is false",
            "has_text": "an instruction is given", "has_pose": "a goal pixel is given",
            "embodiments": "embodiment id per row (see embodiments)",
            "trace": "refined trace T_e [b, N, 2] in [-1, 1]", "t_init": "proposer trace [b, N, 2]",
        },
        "files": {name: checkpoint.file_entry(name, data) for name, data in blobs.items()},
    }
    _atomic_bytes(paths["json"], (json.dumps(checkpoint.seal(desc), indent=1) + "\n").encode())
    return paths


EXPORT_MANIFESTS = ("crosstracer.json", "onnx_export.json")
_REEXPORT = "export it again (`ctjax export RUN --format stablehlo|onnx --out DIR`)"


def verify_export(out_dir, manifest: str | None = None) -> dict[str, bytes]:
    """Check an export directory against its JSON (``crosstracer.json`` of a StableHLO export or
    ``onnx_export.json`` of an ONNX one): the JSON's own checksum, then the size and sha256 of every file
    it lists. Returns {file name: bytes}; IntegrityError naming the file otherwise."""
    out_dir = Path(out_dir)
    if manifest is None:
        found = [m for m in EXPORT_MANIFESTS if (out_dir / m).is_file()]
        if not found:
            raise checkpoint.IntegrityError(out_dir, f"no export manifest ({' or '.join(EXPORT_MANIFESTS)}); {_REEXPORT}")
        manifest = found[0]
    mpath = out_dir / manifest
    desc = checkpoint.read_json(mpath, "export manifest", _REEXPORT)
    if not checkpoint.check_sealed(mpath, desc, "export manifest", _REEXPORT):
        raise checkpoint.IntegrityError(mpath, "written without checksums (manifest_sha256 missing)", _REEXPORT)
    files = desc.get("files")
    if not isinstance(files, dict) or not files:
        raise checkpoint.IntegrityError(mpath, "files: expected {name: {'file', 'bytes', 'sha256'}}", _REEXPORT)
    out = {}
    for name, entry in files.items():
        if (not isinstance(entry, dict) or entry.get("file") != name or Path(name).name != name
                or name in ("", ".", "..")):
            raise checkpoint.IntegrityError(mpath, f"files: bad entry {str(name)[:100]!r}: {str(entry)[:200]}", _REEXPORT)
        out[name] = checkpoint.read_verified(out_dir / name, entry, f"listed in {manifest}", _REEXPORT)
    return out


def load_stablehlo(path, *, verify: bool = True):
    """The deserialised ``jax.export.Exported`` of a StableHLO export (a file or its directory); with
    ``verify`` (default) the files are first checked against ``crosstracer.json`` (``verify_export``)."""
    p = Path(path)
    p = p / STABLEHLO_FILE if p.is_dir() else p
    if verify:
        blobs = verify_export(p.parent, "crosstracer.json")
        if p.name not in blobs:
            raise checkpoint.IntegrityError(p, "not listed in crosstracer.json", _REEXPORT)
        data = blobs[p.name]
    else:
        data = safeio.read_bytes(p, max_bytes=checkpoint.MAX_UNSIZED_WEIGHT_BYTES, root=p.parent, what="StableHLO export")
    try:
        return jax.export.deserialize(bytearray(data))
    except Exception as e:  # noqa: BLE001 - a flatbuffer that verifies but does not deserialise
        raise checkpoint.IntegrityError(p, f"not a jax.export serialisation ({type(e).__name__}: {str(e)[:120]})",
                                        _REEXPORT) from None


# ---------------------------------------------------------------------------------------------- ONNX
def export_onnx(model_dir, out_dir, *, full: bool = True, timeout: float | None = 1800) -> dict:
    """Convert through jax2onnx in a separate process (``python -m ctjax.commands.export_onnx``); returns its
    JSON report ({"ce_adapter": path, "crosstracer": path or None, "errors": {...}})."""
    model_dir = resolve_model_dir(model_dir)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "ctjax.commands.export_onnx", str(model_dir), "--out", str(out_dir)]
    if not full:
        cmd.append("--adapter-only")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    report_path = out_dir / "onnx_export.json"
    if proc.returncode != 0 or not report_path.is_file():
        raise RuntimeError(f"ONNX export failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}")
    verify_export(out_dir, "onnx_export.json")
    return json.loads(report_path.read_text())


# ------------------------------------------------------------------------------------- entry point
EXPORT_FORMATS = ("safetensors", "stablehlo", "onnx")


def export_model(run, out, fmt: str, *, adapter_only: bool = False):
    """``ctjax export``: the model of ``run`` (a run or model directory) to ``out`` as ``fmt``.

    safetensors: a verified copy of the model directory (an older format version is rewritten with sizes
    and a sealed ``model.json``); returns ``out``. stablehlo: ``export_stablehlo``; returns its paths.
    onnx: ``export_onnx`` (only the CE-Adapter with ``adapter_only``); returns its report."""
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"format: expected one of {list(EXPORT_FORMATS)}, got {fmt!r}")
    src = resolve_model_dir(run)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out}: exists and is not a folder; expected an output directory")
    with safeio.writer_lock(out, "this export directory"):  # one exporter per output directory
        safeio.remove_stale_temps(out)
        return _export_locked(src, out, fmt, adapter_only)


def _export_locked(src: Path, out: Path, fmt: str, adapter_only: bool):
    if fmt == "safetensors":
        model = load_model(src)  # verifies every tree before copying
        out.mkdir(parents=True, exist_ok=True)
        if out.resolve() != src.resolve():
            for entry in model.meta["files"].values():  # the checked bytes, bounded; only over regular files
                data = checkpoint.read_verified(src / entry["file"], entry, "weights listed in model.json", _REDO)
                _atomic_bytes(out / entry["file"], data)
            _atomic_bytes(out / "model.json", safeio.read_bytes(src / "model.json", max_bytes=safeio.MAX_MANIFEST_BYTES,
                                                                root=src, what="model description"))
        if model.meta.get("version") != VERSION:  # an older format: the copy gets sizes and a sealed model.json
            meta = dict(model.meta, version=VERSION)
            meta["files"] = {k: {**e, "bytes": (out / e["file"]).stat().st_size} for k, e in meta["files"].items()}
            _atomic_bytes(out / "model.json", (json.dumps(checkpoint.seal(meta), indent=1) + "\n").encode())
        load_model(out)
        return out
    if fmt == "stablehlo":
        return export_stablehlo(load_model(src), out)
    return export_onnx(src, out, full=not adapter_only)
