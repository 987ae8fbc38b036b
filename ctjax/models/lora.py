"""LoRA (Hu et al. 2021) for the pure-JAX BERT backbone, as a parameter tree separate from the frozen one.

For a frozen projection y = W x + b (``w`` [d_in, d_out]) the adapted projection is

    y = W x + b + (alpha / r) * B A x,       A: [d_in, r] ~ normal(0, 1/d_in),  B: [r, d_out] = 0,

written here with row vectors as ``x @ a @ b``. Because B starts at zero the adapted model equals the
frozen model exactly at init, and only the LoRA tree (and whatever else the caller trains) receives
gradients; the frozen tree is never an argument of the optimizer.

Targets are the Hugging Face BERT module names (PEFT ``target_modules`` style): ``query``, ``key``,
``value`` (attention.self.*), ``attention_output`` (attention.output.dense), ``intermediate``
(intermediate.dense) and ``output`` (the feed-forward output.dense). The tree is
``{"layer3": {"query": {"a", "b"}, ...}, ...}``, applied by ``bert.bert_apply(..., lora=tree,
lora_scale=scale(rank, alpha))``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax

from ctjax.models import bert as _bert
from ctjax.models import nn

Array = jax.Array


def check_targets(targets: Sequence[str]) -> tuple[str, ...]:
    targets = tuple(targets)
    bad = [t for t in targets if t not in _bert.PROJECTIONS]
    if bad:
        raise ValueError(f"tracer.lora_targets: unknown {bad}; expected names among {list(_bert.PROJECTIONS)}")
    if len(set(targets)) != len(targets):
        raise ValueError(f"tracer.lora_targets: duplicates in {list(targets)}")
    return targets


def scale(rank: int, alpha: float) -> float:
    """The LoRA multiplier alpha / r."""
    if rank <= 0:
        raise ValueError(f"tracer.lora_rank must be > 0, got {rank}")
    return float(alpha) / float(rank)


def _dims(cfg: _bert.BertConfig, target: str) -> tuple[int, int]:
    d, f = cfg.hidden, cfg.intermediate
    return {"intermediate": (d, f), "output": (f, d)}.get(target, (d, d))


def param_spec(cfg: _bert.BertConfig, rank: int, targets: Sequence[str]) -> dict:
    """The LoRA tree described for ``nn.draw_params``: A normal(0, 1/sqrt(d_in)), B zeros."""
    targets = check_targets(targets)
    scale(rank, 1.0)  # validates rank
    spec = {}
    for i in range(cfg.layers):
        for t in targets:
            d_in, d_out = _dims(cfg, t)
            spec[f"layer{i}.{t}.a"] = ((d_in, rank), 1.0 / math.sqrt(d_in), "normal")
            spec[f"layer{i}.{t}.b"] = ((rank, d_out), 0.0, "const")
    return spec


def init(key, cfg: _bert.BertConfig, rank: int, targets: Sequence[str]) -> dict:
    """``{"layer{i}": {target: {"a": [d_in, r], "b": [r, d_out]}}}`` with A small normal, B = 0, so the
    adapted backbone starts exactly at the frozen one."""
    return nn.draw_params(key, param_spec(cfg, rank, targets))


# The low-rank update (alpha/r) * (x A) B for one projection, x [..., d_in] -> [..., d_out]. It lives in
# ``nn`` (below both this module and ``bert``, which applies it inside its projections) so that ``bert``
# need not import this module, which imports ``bert``.
delta = nn.lora_delta


def merge(frozen: dict, lora_tree: dict, lora_scale: float) -> dict:
    """A plain BERT tree with W' = W + scale * A B folded in (for export; equals applying LoRA)."""
    out = jax.tree_util.tree_map(lambda x: x, frozen)
    for layer, targets in lora_tree.items():
        for t, p in targets.items():
            dense = _bert.dense_params(out, layer, t)
            dense["w"] = dense["w"] + lora_scale * (p["a"] @ p["b"])
    return out
