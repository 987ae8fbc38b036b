"""Load a torchvision ResNet (BasicBlock: resnet18/34) state dict into CE-Adapter's encoder.

The paper's visual branch "starts from a pretrained ResNet backbone". No weights can be downloaded
here, so users bring their own file: ``torchvision.models.resnet18(weights=...).state_dict()`` saved as
``.safetensors`` (preferred) or ``.pt``/``.pth`` (read with ``torch.load(weights_only=True)``, which
refuses arbitrary pickled objects). Set ``adapter.pretrained = "path"`` with ``adapter.norm =
"frozen_bn"``, ``adapter.stem_kernel = 7`` and ``adapter.padding = "torch"`` to reproduce torchvision's
features exactly (FiLM off); the stem stride and the absence of a max-pool are ours (64x64 inputs).

Key mapping (torchvision -> ctjax), convolutions OIHW -> HWIO::

    conv1.weight                       encoder.stem.w
    bn1.{weight,bias,running_*}        encoder.stem_norm.{scale,bias}       (BatchNorm folded, eval mode)
    layer{i+1}.{j}.conv{1,2}.weight    encoder.stage{i}.block{j}.conv{1,2}.w
    layer{i+1}.{j}.bn{1,2}.*           encoder.stage{i}.block{j}.norm{1,2}.*
    layer{i+1}.{j}.downsample.0.weight encoder.stage{i}.block{j}.down.w
    layer{i+1}.{j}.downsample.1.*      encoder.stage{i}.block{j}.down_norm.*

``fc.*`` is ignored. Missing or misshapen keys raise ValueError naming them.
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
from safetensors.numpy import load_file

from ctjax.config import AdapterConfig


def load_state_dict(path: str | Path) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"adapter.pretrained: {path} not found")
    if path.suffix == ".safetensors":
        return dict(load_file(str(path)))
    if path.suffix in (".pt", ".pth"):
        try:
            import torch
        except ImportError:
            raise ImportError(f"adapter.pretrained: reading {path.name} needs torch; convert it to .safetensors") from None
        sd = torch.load(str(path), map_location="cpu", weights_only=True)
        return {k: v.detach().cpu().numpy() for k, v in sd.items()}
    raise ValueError(f"adapter.pretrained: expected a .safetensors, .pt or .pth file, got {path.name}")


def _fold_bn(sd: dict, prefix: str, eps: float = 1e-5) -> dict:
    need = [f"{prefix}.{k}" for k in ("weight", "bias", "running_mean", "running_var")]
    missing = [k for k in need if k not in sd]
    if missing:
        raise ValueError(f"pretrained state dict: missing keys {missing}")
    w, b, m, v = (np.asarray(sd[k], np.float64) for k in need)
    scale = w / np.sqrt(v + eps)
    return {"scale": jnp.asarray(scale, jnp.float32), "bias": jnp.asarray(b - m * scale, jnp.float32)}


def _conv(sd: dict, key: str, want_shape) -> dict:
    if key not in sd:
        raise ValueError(f"pretrained state dict: missing key {key!r}")
    w = np.asarray(sd[key], np.float32).transpose(2, 3, 1, 0)  # OIHW -> HWIO
    if tuple(w.shape) != tuple(want_shape):
        raise ValueError(f"pretrained state dict: {key} has HWIO shape {tuple(w.shape)}, the model expects "
                         f"{tuple(want_shape)} (check adapter.stage_channels / stem_kernel)")
    return {"w": jnp.asarray(w)}


def load_into(params: dict, a: AdapterConfig, state_dict: dict | None = None) -> dict:
    """Return ``params`` with the encoder replaced by the pretrained ResNet weights (FiLM untouched);
    ``a`` is the ``[adapter]`` section (``a.pretrained`` the file, unless ``state_dict`` is given)."""
    if a.norm != "frozen_bn":
        raise ValueError("adapter.pretrained needs adapter.norm = 'frozen_bn' (torchvision ResNets use BatchNorm)")
    sd = load_state_dict(a.pretrained) if state_dict is None else state_dict
    enc = dict(params["encoder"])
    enc["stem"] = _conv(sd, "conv1.weight", enc["stem"]["w"].shape)
    enc["stem_norm"] = _fold_bn(sd, "bn1")
    for i, nb in enumerate(a.blocks_per_stage):
        stage = dict(enc[f"stage{i}"])
        for j in range(nb):
            pre = f"layer{i + 1}.{j}"
            old = stage[f"block{j}"]
            blk = {
                "conv1": _conv(sd, f"{pre}.conv1.weight", old["conv1"]["w"].shape),
                "norm1": _fold_bn(sd, f"{pre}.bn1"),
                "conv2": _conv(sd, f"{pre}.conv2.weight", old["conv2"]["w"].shape),
                "norm2": _fold_bn(sd, f"{pre}.bn2"),
            }
            if "down" in old:
                blk["down"] = _conv(sd, f"{pre}.downsample.0.weight", old["down"]["w"].shape)
                blk["down_norm"] = _fold_bn(sd, f"{pre}.downsample.1")
            elif f"{pre}.downsample.0.weight" in sd:
                raise ValueError(f"pretrained state dict: {pre} has a downsample branch the model lacks")
            stage[f"block{j}"] = blk
        enc[f"stage{i}"] = stage
    return {**params, "encoder": enc}
