"""Experiment configs: TOML files loaded into frozen dataclasses.

One file an experiment. ``base = "paper.toml"`` (a path relative to the file) inherits another file, and
the keys given here override it, table by table. Unknown keys and wrong types are errors that name the
key and the file. The config is static under ``jit`` (hashable, frozen); everything a sweep varies is
passed to the training function as a traced argument instead (see ``ctjax.train``).

Values the paper does not state (widths, depth, delta_max) are ours and are marked "ours" below.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A config file has an unknown key, a wrong type, or a bad value."""


@dataclasses.dataclass(frozen=True)
class DataConfig:
    image_size: int = 64  # paper: "Input RGB images and cost maps are resized to 64x64"
    num_waypoints: int = 8  # paper: N = 8
    render_resolution: int = 256  # labeling and scoring resolution
    embodiments: tuple[str, ...] = ("human", "legged", "wheeled", "bicycle")
    # stage-2 targets T_e*: "rrt" = the CE-RRT* traces (ref_traces, label_status; the paper), "grid" = the
    # exact 8-connected grid optimum on the same cost map (grid_traces, grid_status; ours, docs/dataset.md)
    label_source: str = "rrt"


@dataclasses.dataclass(frozen=True)
class AdapterConfig:
    stage_channels: tuple[int, ...] = (64, 128, 256, 512)  # ResNet-18 layout (paper: pretrained ResNet)
    blocks_per_stage: tuple[int, ...] = (2, 2, 2, 2)
    stem_channels: int = 64
    stem_stride: int = 2  # 3x3 stem conv stride (no max-pool on 64x64 inputs); final map = 64/(2*8) = 4x4
    groups: int = 8  # GroupNorm groups (batch-independent; ours)
    d_model: int = 256  # token width D = D_emb (ours)
    num_layers: int = 4  # transformer blocks over visual tokens (ours)
    num_heads: int = 8
    num_cross_layers: int = 2  # trace-query cross-attention blocks (ours)
    mlp_ratio: int = 4
    decoder_channels: int = 64  # feasibility decoder width (ours)
    delta_max: float = 0.5  # residual bound in normalised units (ours; paper gives no value)
    film: bool = True  # FiLM modulation at every stage
    robot_token: bool = True  # prepend z_e to the visual tokens
    embodiment_agnostic: bool = False  # ablation: one shared embedding for all embodiments
    film_init_scale: float = 0.01  # gamma = 1 + small, beta = small at init (near identity)
    pretrained: str = ""  # optional torchvision ResNet state dict (.safetensors or .pt, weights only)
    norm: str = "group"  # encoder norm: "group" (GroupNorm) | "frozen_bn" (per-channel affine, BN folded in)
    stem_kernel: int = 3  # 7 for torchvision ResNet weights
    padding: str = "same"  # conv padding: "same" (XLA SAME) | "torch" (symmetric k//2, as torchvision)


@dataclasses.dataclass(frozen=True)
class LossConfig:
    trace: float = 1.0  # lambda_trace
    trav: float = 1.0  # lambda_trav
    cost: float = 1.0  # lambda_cost
    smooth: float = 0.05  # lambda_smooth
    sensitivity: str = "paper"  # "paper" (alpha*L), "uncertainty" (alpha*L - log alpha), "normalized"
    cost_scale: float = 1.0  # divide cost maps by this before L_cost and L_trav (ours; 1 = literal)


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-4  # paper: Adam, lr 1e-4
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    clip_norm: float = 0.0  # 0 = no clipping
    weight_decay: float = 0.0
    schedule: str = "constant"  # "constant" | "cosine"
    warmup_steps: int = 0


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 64  # paper: batch 64
    steps: int = 20000
    seed: int = 0
    log_every: int = 100
    eval_every: int = 1000
    ckpt_every: int = 1000
    keep_checkpoints: int = 3
    chunk_steps: int = 100  # steps per jitted lax.scan chunk (host work happens between chunks)
    loop: str = "auto"  # "auto" (scan on accelerators, one unrolled step per call on CPU) | "scan" | "python"
    # ours: "float32" or "bfloat16" mixed precision (bf16 activations and matmuls, f32 master weights, Adam,
    # norm statistics, softmax, output heads and loss)
    compute_dtype: str = "float32"
    # ours: stop once the validation metric ``val_<early_stop_metric>`` (an evaluation term: trace, trav,
    # cost, smooth) has not improved by more than the relative ``early_stop_min_delta`` for
    # ``early_stop_patience`` evaluations in a row (0 = off: train for ``steps``)
    early_stop_patience: int = 0
    early_stop_min_delta: float = 0.001
    early_stop_metric: str = "trace"
    # ours: with early stopping, RUN/best/ keeps the params of the best evaluation and the run's model
    # (RUN/model/, what eval / export / serve load) is written from them, not from the last step
    early_stop_restore_best: bool = True


@dataclasses.dataclass(frozen=True)
class TracerConfig:
    backbone: str = "minilm"  # "minilm" (the shipped MiniLM-L6) or a path to a BERT-family checkpoint dir
    lora_rank: int = 8
    lora_alpha: float = 16.0
    lora_targets: tuple[str, ...] = ("query", "value")
    patch_size: int = 8  # visual tokenizer patch size on the 64x64 image
    max_text_len: int = 32
    p_drop: float = 0.3  # paper: language and pose dropped with probability 0.3
    lambda_smooth: float = 0.01  # paper: L_VL smoothness weight
    lr: float = 1e-4
    batch_size: int = 64
    steps: int = 5000
    use_goal_pose: bool = False  # inference default: language only (goal pose is the "w/ goal pose" row)


@dataclasses.dataclass(frozen=True)
class ProposerConfig:
    kind: str = "vl_tracer"  # "vl_tracer" | "straight" | "file"
    path: str = ""  # for "file": .npz/.json with t_init per sample index, or a stage-1 run dir


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    method: str = "grid"  # "grid" | "random"
    num_samples: int = 0  # for "random"
    seed: int = 0
    params: dict = dataclasses.field(default_factory=dict)  # name -> list (grid) or [lo, hi] (random)
    log_uniform: tuple[str, ...] = ("lr",)


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    name: str = "paper"
    description: str = ""
    use_adapter: bool = True  # ablation "without CE-Adapter" sets False
    data: DataConfig = DataConfig()
    adapter: AdapterConfig = AdapterConfig()
    loss: LossConfig = LossConfig()
    optim: OptimConfig = OptimConfig()
    train: TrainConfig = TrainConfig()
    tracer: TracerConfig = TracerConfig()
    proposer: ProposerConfig = ProposerConfig()
    sweep: SweepConfig = SweepConfig()

    def __hash__(self):  # dict field (sweep.params) is not hashable; hash the TOML text instead
        return hash(to_toml(self))


SENSITIVITY_FORMS = ("paper", "uncertainty", "normalized")


# ------------------------------------------------------------------------------------------- validation
def _check_value(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected a boolean, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return value
    if origin is tuple:
        (elem, _ellipsis) = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(_check_value(v, elem, f"{where}[{i}]") for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{where}: unsupported union type")  # not used
    raise ConfigError(f"{where}: unsupported field type {tp}")


def _validate_table(raw: dict, cls, where: str, source: str) -> None:
    """Check ``raw`` (one file's keys) against dataclass ``cls``; raise naming key and file."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key, value in raw.items():
        full = f"{where}{key}"
        if key not in names:
            raise ConfigError(f"{source}: unknown key '{full}' (known: {sorted(names)})")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: key '{full}' must be a table [{full}]")
            _validate_table(value, tp, f"{full}.", source)
        else:
            try:
                _check_value(value, tp, f"key '{full}'")
            except ConfigError as e:
                raise ConfigError(f"{source}: {e}") from None


def _build(cls, raw: dict):
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in raw:
            continue
        tp = hints[f.name]
        value = raw[f.name]
        kwargs[f.name] = _build(tp, value) if dataclasses.is_dataclass(tp) else _check_value(value, tp, f.name)
    return cls(**kwargs)


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k != "params":
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _load_raw(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"{path}: circular 'base' chain {' -> '.join(map(str, seen + (path,)))}")
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from None
    base = raw.pop("base", None)
    _validate_table(raw, ExperimentConfig, "", str(path))
    if base is None:
        return raw
    if not isinstance(base, str):
        raise ConfigError(f"{path}: key 'base' must be a path string, got {base!r}")
    return _merge(_load_raw(path.parent / base, seen + (path,)), raw)


def _check_semantics(cfg: ExperimentConfig, source: str) -> None:
    def bad(key, msg):
        raise ConfigError(f"{source}: key '{key}': {msg}")

    if cfg.data.label_source not in ("rrt", "grid"):
        bad("data.label_source", f"expected 'rrt' (CE-RRT* traces) or 'grid' (grid-optimal traces), got {cfg.data.label_source!r}")
    a = cfg.adapter
    if len(a.stage_channels) != len(a.blocks_per_stage):
        bad("adapter.blocks_per_stage", f"needs one entry per stage ({len(a.stage_channels)})")
    if a.d_model % a.num_heads:
        bad("adapter.num_heads", f"must divide adapter.d_model={a.d_model}")
    if any(c % a.groups for c in (a.stem_channels, *a.stage_channels, a.decoder_channels)):
        bad("adapter.groups", "must divide every channel count")
    if not a.delta_max > 0:
        bad("adapter.delta_max", "must be > 0")
    if a.norm not in ("group", "frozen_bn"):
        bad("adapter.norm", "expected 'group' or 'frozen_bn'")
    if a.padding not in ("same", "torch"):
        bad("adapter.padding", "expected 'same' or 'torch'")
    if a.stem_kernel < 1 or a.stem_kernel % 2 == 0:
        bad("adapter.stem_kernel", "must be an odd integer >= 1")
    if cfg.loss.sensitivity not in SENSITIVITY_FORMS:
        bad("loss.sensitivity", f"expected one of {SENSITIVITY_FORMS}")
    down = a.stem_stride * 2 ** (len(a.stage_channels) - 1)
    if cfg.data.image_size % down:
        bad("data.image_size", f"must be divisible by stem_stride * 2**(stages-1) = {down}")
    if cfg.data.num_waypoints < 3:
        bad("data.num_waypoints", "must be >= 3 (L_smooth uses second differences)")
    if cfg.optim.schedule not in ("constant", "cosine"):
        bad("optim.schedule", "expected 'constant' or 'cosine'")
    if cfg.proposer.kind not in ("vl_tracer", "straight", "file"):
        bad("proposer.kind", "expected 'vl_tracer', 'straight' or 'file'")
    if cfg.train.loop not in ("auto", "scan", "python"):
        bad("train.loop", "expected 'auto', 'scan' or 'python'")
    if cfg.train.compute_dtype not in ("float32", "bfloat16"):
        bad("train.compute_dtype", "expected 'float32' or 'bfloat16'")
    if cfg.train.early_stop_patience < 0:
        bad("train.early_stop_patience", "must be >= 0 (0 = off)")
    if cfg.train.early_stop_min_delta < 0:
        bad("train.early_stop_min_delta", "must be >= 0")
    if cfg.train.early_stop_metric not in ("trace", "trav", "cost", "smooth"):
        bad("train.early_stop_metric", "expected one of 'trace', 'trav', 'cost', 'smooth'")
    if cfg.sweep.method not in ("grid", "random"):
        bad("sweep.method", "expected 'grid' or 'random'")
    for key in ("batch_size", "steps", "chunk_steps"):
        if getattr(cfg.train, key) <= 0:
            bad(f"train.{key}", "must be > 0")


def load_config(path: str | Path) -> ExperimentConfig:
    """Load an experiment TOML (following ``base`` chains) into an ``ExperimentConfig``."""
    path = Path(path)
    raw = _load_raw(path)
    cfg = _build(ExperimentConfig, raw)
    _check_semantics(cfg, str(path))
    return cfg


def from_dict(raw: dict, source: str = "<dict>") -> ExperimentConfig:
    _validate_table(raw, ExperimentConfig, "", source)
    cfg = _build(ExperimentConfig, raw)
    _check_semantics(cfg, source)
    return cfg


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def to_toml(cfg: ExperimentConfig) -> str:
    """The resolved config as TOML text (written into every run directory)."""
    d = to_dict(cfg)
    lines = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for k, v in d.items():
        if isinstance(v, dict):
            lines.append(f"\n[{k}]")
            lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def replace(cfg, **changes):
    """``dataclasses.replace`` with dotted keys: ``replace(cfg, **{"adapter.d_model": 32})``."""
    nested: dict[str, dict] = {}
    flat = {}
    for k, v in changes.items():
        if "." in k:
            head, rest = k.split(".", 1)
            nested.setdefault(head, {})[rest] = v
        else:
            flat[k] = v
    for head, sub in nested.items():
        flat[head] = replace(getattr(cfg, head), **sub)
    return dataclasses.replace(cfg, **flat)
