"""VL-Tracer's frozen backbone, resolved once: ``tracer.backbone`` -> ``Backbone(spec, config, path)``.

``tracer.backbone`` is "minilm" (the pinned MiniLM-L6, fetched once into ~/.cache/ctjax:
``ctjax.models.bert``), a path to any BERT-family checkpoint directory (Hugging Face layout), or
``"random:hidden=32,layers=2,heads=2,..."`` (fields of ``bert.BertConfig``; weights drawn from the init key)
for tests and smoke runs. ``resolve`` locates the checkpoint directory and reads its config.json once;
the ``Backbone`` it returns is static (hashable, a ``jit`` static argument) and carries everything the
tracer and the tokenizer need afterwards: the ``BertConfig`` and the directory, which holds both the
weights and ``tokenizer.json``. A random backbone has no directory and uses the MiniLM tokenizer
(``tokenizer_dir``).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import NamedTuple

from ctjax.models import bert


class Backbone(NamedTuple):
    """A resolved ``tracer.backbone``: the spec as configured, its ``BertConfig``, and the checkpoint
    directory (None for a ``random:`` spec)."""

    spec: str
    config: bert.BertConfig
    path: Path | None


@functools.lru_cache(maxsize=32)
def _parse_random_spec(spec: str) -> bert.BertConfig:
    body = spec[len("random:") :].strip()
    fields = {f.name: f.type for f in dataclasses.fields(bert.BertConfig)}
    kwargs = {}
    for item in filter(None, (s.strip() for s in body.split(","))):
        if "=" not in item:
            raise ValueError(f"tracer.backbone: {spec!r}: expected 'name=value' items, got {item!r}")
        k, v = (s.strip() for s in item.split("=", 1))
        if k not in fields:
            raise ValueError(f"tracer.backbone: {spec!r}: unknown BertConfig field {k!r} (known: {sorted(fields)})")
        try:
            kwargs[k] = v if k == "hidden_act" else (float(v) if k in ("layer_norm_eps", "initializer_range") else int(v))
        except ValueError:
            raise ValueError(f"tracer.backbone: {spec!r}: bad value for {k}: {v!r}") from None
    return bert.BertConfig(**kwargs)


def resolve(spec: str) -> Backbone:
    """``tracer.backbone`` -> its ``Backbone``: the checkpoint directory located (``bert.resolve_path``) and
    its config.json read, or the ``random:`` spec parsed. Raises naming ``tracer.backbone`` or the file."""
    if spec.startswith("random:"):
        return Backbone(spec, _parse_random_spec(spec), None)
    path = bert.resolve_path(spec)
    return Backbone(spec, bert.load_config(path), path)


def tokenizer_dir(bb: Backbone) -> Path:
    """The directory whose ``tokenizer.json`` tokenizes for this backbone (a random backbone: MiniLM's)."""
    return bert.default_backbone_path() if bb.path is None else bb.path


def load(bb: Backbone, key=None) -> dict:
    """The frozen backbone tree: read from the checkpoint directory, or random from ``key`` (``random:``)."""
    if bb.path is None:
        return bert.random_init(key, bb.config)
    params, _ = bert.load_bert(bb.path)
    return params
