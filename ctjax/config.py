"""Experiment configs: TOML files loaded into frozen dataclasses.

One file an experiment. ``base = "paper.toml"`` (a path relative to the file) inherits another file, and
the keys given here override it, table by table. Unknown keys and wrong types are errors that name the
key and the file. The config is static under ``jit`` (hashable, frozen); everything a sweep varies is
passed to the training function as a traced argument instead (see ``ctjax.training.stage2``).

Values the paper does not state (widths, depth, delta_max) are ours and are marked "ours" below.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

from ctjax import safeio
from ctjax.embodiments import EMBODIMENTS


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
    # ours (learning curve, issue 27): train both stages on this fraction of the train split's scenes, a
    # subset fixed by ``train_subset_seed`` (nested: the 25 % subset lies inside the 50 % one); val / test
    # unchanged. 1.0 = every training scene (the paper)
    train_fraction: float = 1.0
    train_subset_seed: int = 0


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
    # ours (issue 27): the receptive field of the trace queries along the trace: before each cross-attention
    # block the N waypoint queries attend to each other (the paper's queries each see only their own
    # waypoint and the image, so a detour that moves several waypoints together has to be found by each
    # query alone). More / finer visual tokens: fewer stage_channels or stem_stride = 1 (S / (stem_stride *
    # 2**(stages-1)) tokens a side)
    trace_self_attention: bool = False


@dataclasses.dataclass(frozen=True)
class LossConfig:
    trace: float = 1.0  # lambda_trace
    trav: float = 1.0  # lambda_trav
    cost: float = 1.0  # lambda_cost
    smooth: float = 0.05  # lambda_smooth
    sensitivity: str = "paper"  # "paper" (alpha*L), "uncertainty" (alpha*L - log alpha), "normalized"
    # removed (must stay 1): it divided the cost map for L_trav and L_cost, so the stated lambdas were not the
    # effective weights (trav / cost_scale^2 and cost / cost_scale); state the weights in trav / cost instead
    cost_scale: float = 1.0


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
    backbone: str = "minilm"  # "minilm" (pretrained MiniLM-L6, see ctjax.models.bert) or a path to a BERT-family checkpoint dir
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
    # ours (issue 27): the side of VL-Tracer's own input image (0 = data.image_size, the paper's 64x64). A
    # multiple of data.image_size, at most the dataset's render resolution: stage 1 reads the rendered
    # image (or its cv2.INTER_AREA copy at this size), and the model's input image is at this size (the
    # adapter's data.image_size copy is made from it inside the inference function, as the dataset made its
    # training copies: ``ctjax.models.nn.area_downsample_u8``)
    image_size: int = 0
    # ours (issue 27): "straight": where the goal pose is given, the trace is the straight line from the
    # start to the goal plus a residual, Moebius-added in the head's tanh space, (S + r) / (1 + S r) with
    # S the straight line and r = tanh(head) the former output; in (-1, 1) by construction, exactly S at
    # r = 0 and exactly the former output r where there is no pose (S = 0). "none": the paper's head
    goal_prior: str = "none"
    # ours: visual pathway: "patch" (a patch_size x patch_size linear patch embedding, trained from scratch)
    # or "conv" (a stem of 3x3 stride-2 convolutions with these widths + GELU; S / 2**len tokens a side, each
    # seeing a 2**(len+1)-1 pixel receptive field, so a 30-pixel object at 256 px is a few tokens wide)
    visual: str = "patch"
    conv_channels: tuple[int, ...] = (32, 64, 128)
    # ours: fraction of stage-1 draws that carry the goal pose at all, before modality dropout (1 = every
    # sample has it and p_drop alone removes it: language-only draws are then p_drop * (1 - p_drop) = 21 %)
    pose_rate: float = 1.0
    # ours: stage-1 validation every eval_every steps (0 = only at the end) on the language-only val MSE;
    # with early_stop_patience > 0 the best evaluation's params (RUN1/best/) are the proposer
    eval_every: int = 0
    early_stop_patience: int = 0
    # ours: the stage-1 learning-rate schedule on tracer.lr (the paper gives none: constant)
    schedule: str = "constant"  # "constant" | "cosine"
    warmup_steps: int = 0


@dataclasses.dataclass(frozen=True)
class ProposerConfig:
    kind: str = "vl_tracer"  # "vl_tracer" | "straight" | "file"
    path: str = ""  # for "file": .npz/.json with t_init per sample index, or a stage-1 run dir
    # ours: where stage 2's training T_init comes from. "crossfit" (default): the train split is cut into
    # `folds` parts; stage 1 also trains one proposer per part on the other parts, and each training sample's
    # T_init comes from the proposer that never saw it (val / test T_init from the proposer trained on the
    # whole train split, as at deployment). "split": stage 1 trains on a `split_fraction` part of the train
    # split only and stage 2 on the rest (the paper's setting: VL-Tracer trained on other data). "none": the
    # proposer's in-sample traces (before 2026-12-17; they are better than its test-time traces).
    oof: str = "crossfit"
    folds: int = 2
    split_fraction: float = 0.5
    fold_seed: int = 0  # the permutation of the train split into folds / parts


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

    def __hash__(self):
        """The hash of the TOML text (a dict field, sweep.params, is not hashable), computed on the first
        call and kept on the instance: ``jit`` hashes a static config on every dispatch, so later calls
        cost a dict lookup. The digest is stable across processes (a pickled config keeps a valid hash).
        Configs are immutable: ``replace`` gives a new object (with its own hash); never mutate
        ``sweep.params`` in place."""
        h = self.__dict__.get("_hash")
        if h is None:
            h = int.from_bytes(hashlib.blake2b(to_toml(self).encode(), digest_size=8).digest(), "little", signed=True)
            object.__setattr__(self, "_hash", h)  # not a field: equality, asdict and replace ignore it
        return h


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


#: upper bounds of sizes (issue 30; docs/integrity.md): a bigger value is refused by name before anything runs
UPPER_BOUNDS = {"train.steps": 10_000_000, "tracer.steps": 10_000_000, "train.batch_size": 65536,
                "tracer.batch_size": 65536, "data.num_waypoints": 1024, "data.image_size": 1024,
                "data.render_resolution": 2048}


def _load_raw(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"{path}: circular 'base' chain {' -> '.join(map(str, seen + (path,)))}")
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        raw = tomllib.loads(safeio.read_text(path, max_bytes=safeio.MAX_CONFIG_BYTES, what="config file"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from None
    except RecursionError:
        raise ConfigError(f"{path}: invalid TOML: nested too deeply") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start}); expected a TOML file") from None
    except safeio.UnsafeFileError as e:
        raise ConfigError(str(e)) from None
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
    if cfg.loss.cost_scale != 1.0:
        s = cfg.loss.cost_scale
        bad("loss.cost_scale", f"no longer supported (got {s}): it divided the cost map for both L_trav and L_cost, "
            f"so the effective weights were trav / cost_scale^2 and cost / cost_scale; remove it and set "
            f"loss.trav = {cfg.loss.trav / s**2:g} and loss.cost = {cfg.loss.cost / s:g} for the same objective")
    down = a.stem_stride * 2 ** (len(a.stage_channels) - 1)
    if cfg.data.image_size % down:
        bad("data.image_size", f"must be divisible by stem_stride * 2**(stages-1) = {down}")
    if cfg.data.num_waypoints < 3:
        bad("data.num_waypoints", "must be >= 3 (L_smooth uses second differences)")
    if cfg.optim.schedule not in ("constant", "cosine"):
        bad("optim.schedule", "expected 'constant' or 'cosine'")
    if not 0.0 < cfg.data.train_fraction <= 1.0:
        bad("data.train_fraction", f"must be in (0, 1], got {cfg.data.train_fraction}")
    if cfg.tracer.schedule not in ("constant", "cosine"):
        bad("tracer.schedule", f"expected 'constant' or 'cosine', got {cfg.tracer.schedule!r}")
    if cfg.tracer.warmup_steps < 0:
        bad("tracer.warmup_steps", f"must be >= 0, got {cfg.tracer.warmup_steps}")
    if cfg.proposer.kind not in ("vl_tracer", "straight", "file"):
        bad("proposer.kind", "expected 'vl_tracer', 'straight' or 'file'")
    if cfg.proposer.oof not in ("crossfit", "split", "none"):
        bad("proposer.oof", f"expected 'crossfit', 'split' or 'none', got {cfg.proposer.oof!r}")
    if cfg.proposer.folds < 2:
        bad("proposer.folds", f"must be >= 2 (cross-fitting needs a held-out part), got {cfg.proposer.folds}")
    if not 0.0 < cfg.proposer.split_fraction < 1.0:
        bad("proposer.split_fraction", f"must be in (0, 1), got {cfg.proposer.split_fraction}")
    t = cfg.tracer
    if t.visual not in ("patch", "conv"):
        bad("tracer.visual", f"expected 'patch' or 'conv', got {t.visual!r}")
    ts = t.image_size or cfg.data.image_size  # the tracer's input side
    if t.visual == "conv" and (not t.conv_channels or any(c <= 0 for c in t.conv_channels)
                               or ts % 2 ** len(t.conv_channels)):  # (ts <= 0: refused below)
        bad("tracer.conv_channels", f"needs positive widths, and 2**len = {2 ** len(t.conv_channels)} must divide "
            f"the tracer's input size = {ts} (tracer.image_size, 0 = data.image_size)")
    if t.image_size < 0 or (cfg.data.image_size > 0 and t.image_size % cfg.data.image_size):
        bad("tracer.image_size", f"expected 0 (= data.image_size) or a multiple of data.image_size = "
            f"{cfg.data.image_size}, got {t.image_size}")
    if t.goal_prior not in ("none", "straight"):
        bad("tracer.goal_prior", f"expected 'none' or 'straight', got {t.goal_prior!r}")
    if not 0.0 <= t.pose_rate <= 1.0:
        bad("tracer.pose_rate", f"must be in [0, 1], got {t.pose_rate}")
    if t.eval_every < 0 or t.early_stop_patience < 0:
        bad("tracer.eval_every", "tracer.eval_every and tracer.early_stop_patience must be >= 0")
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
    for key in ("batch_size", "steps", "chunk_steps", "log_every", "eval_every", "ckpt_every", "keep_checkpoints"):
        if getattr(cfg.train, key) <= 0:
            bad(f"train.{key}", f"must be an integer > 0, got {getattr(cfg.train, key)}")
    for key in ("batch_size", "steps"):
        if getattr(cfg.tracer, key) <= 0:
            bad(f"tracer.{key}", f"must be an integer > 0, got {getattr(cfg.tracer, key)}")
    for key, hi in UPPER_BOUNDS.items():  # sizes that would otherwise run forever or abort XLA
        head, _, field = key.partition(".")
        v = getattr(getattr(cfg, head), field)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and v > hi:
            bad(key, f"must be <= {hi}, got {v}")
    for key, v in (("optim.lr", cfg.optim.lr), ("tracer.lr", cfg.tracer.lr)):
        if not (math.isfinite(v) and v > 0):
            bad(key, f"must be a finite number > 0, got {v!r}")
    if cfg.optim.warmup_steps < 0:
        bad("optim.warmup_steps", f"must be >= 0, got {cfg.optim.warmup_steps}")
    emb = cfg.data.embodiments
    unknown = [e for e in emb if e not in EMBODIMENTS]
    if unknown or not emb or len(set(emb)) != len(emb):
        bad("data.embodiments", f"expected distinct names from {list(EMBODIMENTS)} (at least one), got {list(emb)}"
            + (f" ({unknown} unknown)" if unknown else ""))
    if cfg.data.image_size <= 0:
        bad("data.image_size", f"must be an integer > 0, got {cfg.data.image_size}")
    for key in ("lr", "optim.lr", "delta_max", "adapter.delta_max"):  # swept values obey the field's rule
        vals = cfg.sweep.params.get(key)
        if isinstance(vals, (list, tuple)) and any(
                isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0)
                for v in vals):
            bad(f"sweep.params.{key}", f"every value must be a finite number > 0, got {list(vals)}")


def validate(cfg: ExperimentConfig, source: str = "<config>") -> ExperimentConfig:
    """Check the values of a config built in code (e.g. after ``replace`` with a CLI override); returns it.

    Raises ConfigError naming ``source`` and the key (the same checks as ``load_config``)."""
    _check_semantics(cfg, source)
    return cfg


def check_data(cfg: ExperimentConfig, ds, *, labels: bool = True, source: str = "config") -> None:
    """Refuse a config that does not fit a dataset (``data_pipeline.dataset.Dataset``): ``data.image_size``
    must be the size of its training copies (``rgb64``, ``cost_maps``) and, with ``labels``, the labels
    layer's embodiment axis must hold ``data.embodiments`` in that order. Raises ConfigError naming both."""
    m = ds.manifest
    root = getattr(ds, "root", "<dataset>")
    size = m.get("train_resolution")
    if size is not None and int(size) != cfg.data.image_size:
        raise ConfigError(f"{source}: key 'data.image_size' = {cfg.data.image_size}, but the dataset {root} holds "
                          f"{size}x{size} training images (set data.image_size = {size} or regenerate with "
                          f"--train-resolution {cfg.data.image_size})")
    if not labels or not hasattr(ds, "shard_arrays") or not m.get("shards"):
        return  # (an in-memory stand-in without shards: nothing on disk to compare with)
    arrays = ds.shard_arrays(0)
    if "cost_maps" in arrays:
        cs = arrays["cost_maps"].shape[1:]
        if cs[-2:] != (cfg.data.image_size,) * 2:
            raise ConfigError(f"{source}: key 'data.image_size' = {cfg.data.image_size}, but the dataset {root} "
                              f"holds {cs[-2]}x{cs[-1]} cost maps")
        names = tuple(m.get("layer_attrs", {}).get("labels", {}).get("embodiments", EMBODIMENTS[:cs[0]]))
        if len(names) != cs[0]:
            raise ConfigError(f"{root}: the labels layer has {cs[0]} embodiments but its manifest names {list(names)}")
        if tuple(cfg.data.embodiments) != names:
            raise ConfigError(f"{source}: key 'data.embodiments' = {list(cfg.data.embodiments)}, but the labels of "
                              f"{root} are for {list(names)} (in this order); set data.embodiments to match or "
                              f"relabel")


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
    """The resolved config as TOML text (written into every run directory); computed once per config."""
    text = cfg.__dict__.get("_toml") if isinstance(cfg, ExperimentConfig) else None
    if text is None:
        text = _render_toml(cfg)
        if isinstance(cfg, ExperimentConfig):
            object.__setattr__(cfg, "_toml", text)
    return text


def _render_toml(cfg) -> str:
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
