"""The PyTorch reference port of CE-Adapter: the SAME architecture and L_CE loss as ``ctjax``, written
independently (for benchmarks, for parity tests, and to run a trained ctjax model in PyTorch).

    python bench/torch_reference.py --check            # parity with ctjax: loss, outputs and gradients
    python bench/torch_reference.py --check --size paper
    python bench/torch_reference.py --model-dir RUN/model   # a saved model on a random image, traces printed

    from torch_reference import from_model_dir                 # (bench/ on sys.path)
    net = from_model_dir("RUN/model").eval()
    out = net(images_BxHxWx3, t_init_BxNx2, embodiments_B)     # dict trace, delta, cost_map, alpha

Trainable ``torch.nn`` modules (NCHW convolutions, ``nn.GroupNorm``, ``nn.LayerNorm``, ``nn.Linear``), so
eager and ``torch.compile`` timings are those of idiomatic PyTorch code. The layer layout follows
``ctjax/models/adapter.py`` one to one:

    z_e = RobotEmbedding[e];  F_i^e = (1 + W_g z_e) * F_i + W_b z_e             FiLM after every stage
    X   = LN_vis(Transformer([z_e || Proj(F_last^e)] + E_pos))                  pre-LN blocks
    Q   = LN(CrossBlocks(MLP_trace(T_init) + E_trace, X))
    T_e = T_init + delta_max * tanh(MLP_res(Q));  C_hat = Decoder(X[1:], F^e);  alpha = softplus(MLP_sens(z_e))
    L_CE = l_trace L_trace + l_trav L_trav + l_cost alpha_e L_cost + l_smooth L_smooth

Convolutions use XLA's "SAME" padding (stride 2: the extra pixel after), GELU the tanh approximation,
norms eps 1e-5, the cost sampler ``grid_sample(align_corners=False, padding_mode="border")`` (pixel centres
at half-integers, edge values held: the same as ``ctjax.training.losses.bilinear_sample``). ``load_ctjax_params``
copies a ctjax parameter tree in, so ``--check`` compares both implementations on the same weights;
``from_model_dir`` builds the module from a ctjax model directory (``model.json``'s config TOML and
``adapter.safetensors``, flat keys such as ``encoder.stage0.block0.conv1.w``; dense ``w`` is [d_in, d_out],
conv ``w`` HWIO) with torch, safetensors and the standard library only (no ctjax import).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from pathlib import Path

import numpy as np
import torch
import torch.nn as tnn
import torch.nn.functional as F
from safetensors.numpy import load_file


class Conv(tnn.Module):
    """Conv2d with XLA "SAME" padding (NCHW)."""

    def __init__(self, c_in, c_out, k, stride=1, bias=True):
        super().__init__()
        self.k, self.stride = k, stride
        pad = k // 2 if stride == 1 else 0
        self.conv = tnn.Conv2d(c_in, c_out, k, stride=stride, padding=pad, bias=bias)

    def forward(self, x):
        if self.stride != 1:
            h, w = x.shape[-2:]
            ph = max((-(-h // self.stride) - 1) * self.stride + self.k - h, 0)
            pw = max((-(-w // self.stride) - 1) * self.stride + self.k - w, 0)
            x = F.pad(x, (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2))
        return self.conv(x)


class Block(tnn.Module):
    def __init__(self, c_in, c_out, stride, groups):
        super().__init__()
        self.conv1, self.norm1 = Conv(c_in, c_out, 3, stride, bias=False), tnn.GroupNorm(groups, c_out, eps=1e-5)
        self.conv2, self.norm2 = Conv(c_out, c_out, 3, 1, bias=False), tnn.GroupNorm(groups, c_out, eps=1e-5)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = Conv(c_in, c_out, 1, stride, bias=False)
            self.down_norm = tnn.GroupNorm(groups, c_out, eps=1e-5)

    def forward(self, x):
        h = F.relu(self.norm1(self.conv1(x)))
        h = self.norm2(self.conv2(h))
        if self.down is not None:
            x = self.down_norm(self.down(x))
        return F.relu(x + h)


class MLP(tnn.Module):
    def __init__(self, dims):
        super().__init__()
        self.layers = tnn.ModuleList(tnn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))

    def forward(self, x):
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = F.gelu(x, approximate="tanh")
        return x


class MHA(tnn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.h = heads
        self.q, self.k, self.v, self.o = (tnn.Linear(d, d) for _ in range(4))

    def forward(self, x, kv):
        b, lq, d = x.shape
        split = lambda t: t.reshape(b, t.shape[1], self.h, d // self.h).transpose(1, 2)  # noqa: E731
        o = F.scaled_dot_product_attention(split(self.q(x)), split(self.k(kv)), split(self.v(kv)))
        return self.o(o.transpose(1, 2).reshape(b, lq, d))


class SelfBlock(tnn.Module):
    def __init__(self, d, heads, ratio):
        super().__init__()
        self.ln1, self.attn, self.ln2 = tnn.LayerNorm(d, eps=1e-5), MHA(d, heads), tnn.LayerNorm(d, eps=1e-5)
        self.mlp = MLP((d, ratio * d, d))

    def forward(self, x):
        h = self.ln1(x)
        x = x + self.attn(h, h)
        return x + self.mlp(self.ln2(x))


class CrossBlock(tnn.Module):
    def __init__(self, d, heads, ratio):
        super().__init__()
        self.ln_q, self.ln_kv, self.attn = tnn.LayerNorm(d, eps=1e-5), tnn.LayerNorm(d, eps=1e-5), MHA(d, heads)
        self.ln2, self.mlp = tnn.LayerNorm(d, eps=1e-5), MLP((d, ratio * d, d))

    def forward(self, q, kv):
        q = q + self.attn(self.ln_q(q), self.ln_kv(kv))
        return q + self.mlp(self.ln2(q))


class CEAdapter(tnn.Module):
    """CE-Adapter with the layout of ``ctjax.models.adapter`` (``a`` and ``data`` are the config tables)."""

    def __init__(self, a: dict, data: dict):
        super().__init__()
        self.a, self.data = a, data
        d, g = a["d_model"], a["groups"]
        chans = a["stage_channels"]
        n_emb = 1 if a["embodiment_agnostic"] else len(data["embodiments"])
        self.robot_emb = tnn.Parameter(0.02 * torch.randn(n_emb, d))
        self.stem, self.stem_norm = Conv(3, a["stem_channels"], 3, a["stem_stride"], bias=False), tnn.GroupNorm(g, a["stem_channels"])
        self.stages = tnn.ModuleList()
        self.films = tnn.ModuleList()
        c_in = a["stem_channels"]
        for i, (c, nb) in enumerate(zip(chans, a["blocks_per_stage"])):
            blocks = []
            for j in range(nb):
                blocks.append(Block(c_in, c, 2 if (j == 0 and i > 0) else 1, g))
                c_in = c
            self.stages.append(tnn.ModuleList(blocks))
            film = tnn.ModuleDict({"gamma": tnn.Linear(d, c), "beta": tnn.Linear(d, c)})
            self.films.append(film)
        side = data["image_size"] // (a["stem_stride"] * 2 ** (len(chans) - 1))
        self.proj = tnn.Linear(chans[-1], d)
        self.pos = tnn.Parameter(0.02 * torch.randn(1 + side * side, d))
        self.blocks = tnn.ModuleList(SelfBlock(d, a["num_heads"], a["mlp_ratio"]) for _ in range(a["num_layers"]))
        self.ln_vis = tnn.LayerNorm(d, eps=1e-5)
        self.trace_mlp = MLP((2, d, d))
        self.trace_pos = tnn.Parameter(0.02 * torch.randn(data["num_waypoints"], d))
        self.cross = tnn.ModuleList(CrossBlock(d, a["num_heads"], a["mlp_ratio"]) for _ in range(a["num_cross_layers"]))
        self.trace_ln = tnn.LayerNorm(d, eps=1e-5)
        self.res_head = MLP((d, d, 2))
        self.sens_head = MLP((d, max(d // 4, 8), 1))
        dc = a["decoder_channels"]
        self.dec_in, self.dec_in_norm = Conv(d, dc, 1), tnn.GroupNorm(g, dc)
        self.dec_up = tnn.ModuleDict({
            f"up{i}": tnn.ModuleDict({"skip": Conv(chans[i], dc, 1), "conv": Conv(2 * dc, dc, 3), "norm": tnn.GroupNorm(g, dc)})
            for i in range(len(chans) - 1)})
        self.dec_out = Conv(dc, 1, 3)

    def forward(self, images_BxHxWx3, t_init_BxNx2, emb_B, delta_max: float | None = None):
        """(images [B, S, S, 3] in [0, 1], T_init [B, N, 2], embodiment ids [B]) -> dict trace, delta,
        cost_map, alpha; ``delta_max`` defaults to the config's."""
        a = self.a
        delta_max = a["delta_max"] if delta_max is None else delta_max
        emb_B = torch.as_tensor(emb_B).long()
        z = self.robot_emb[torch.zeros_like(emb_B)] if a["embodiment_agnostic"] else self.robot_emb[emb_B]
        x = images_BxHxWx3.permute(0, 3, 1, 2)
        x = F.relu(self.stem_norm(self.stem(x)))
        feats = []
        for blocks, film in zip(self.stages, self.films):
            for blk in blocks:
                x = blk(x)
            if a["film"]:
                x = (1.0 + film["gamma"](z))[:, :, None, None] * x + film["beta"](z)[:, :, None, None]
            feats.append(x)
        b, c, hl, wl = feats[-1].shape
        tokens = self.proj(feats[-1].flatten(2).transpose(1, 2))
        robot_tok = z if a["robot_token"] else torch.zeros_like(z)
        xs = torch.cat([robot_tok[:, None], tokens], 1) + self.pos
        for blk in self.blocks:
            xs = blk(xs)
        xs = self.ln_vis(xs)
        q = self.trace_mlp(t_init_BxNx2) + self.trace_pos
        for blk in self.cross:
            q = blk(q, xs)
        q = self.trace_ln(q)
        delta = delta_max * torch.tanh(self.res_head(q))
        y = xs[:, 1:].transpose(1, 2).reshape(b, -1, hl, wl)
        y = F.relu(self.dec_in_norm(self.dec_in(y)))
        for i in reversed(range(len(feats) - 1)):
            p = self.dec_up[f"up{i}"]
            y = F.interpolate(y, scale_factor=2, mode="nearest")
            y = torch.cat([y, p["skip"](feats[i])], 1)
            y = F.relu(p["norm"](p["conv"](y)))
        for _ in range(int(math.log2(a["stem_stride"]))):
            y = F.interpolate(y, scale_factor=2, mode="nearest")
        cost = self.dec_out(y)[:, 0]
        alpha = F.softplus(self.sens_head(z))[:, 0]
        return {"trace": t_init_BxNx2 + delta, "delta": delta, "cost_map": cost, "alpha": alpha}


def ce_loss(out, ref_BxNx2, cost_BxHxW, w, form="paper", cost_scale=1.0, alpha_mean=None):
    """L_CE of ``ctjax.training.losses.ce_adapter_loss``; ``w`` = (trace, trav, cost, smooth)."""
    c = cost_BxHxW / cost_scale
    tr = out["trace"]
    l_trace = ((tr - ref_BxNx2) ** 2).sum(-1).mean()
    l_trav = ((out["cost_map"] - c) ** 2).mean()
    sampled = F.grid_sample(c[:, None], tr[:, None], mode="bilinear", padding_mode="border", align_corners=False)
    cost_value = sampled[:, 0, 0].mean(-1)  # [B]
    alpha = out["alpha"]
    if form == "paper":
        wc = alpha * cost_value
    elif form == "uncertainty":
        wc = alpha * cost_value - torch.log(alpha + 1e-8)
    else:
        wc = alpha / (alpha_mean + 1e-8) * cost_value
    d2 = tr[:, 2:] - 2 * tr[:, 1:-1] + tr[:, :-2]
    l_smooth = (d2 ** 2).sum(-1).mean()
    return w[0] * l_trace + w[1] * l_trav + w[2] * wc.mean() + w[3] * l_smooth


# ----------------------------------------------------------------------------------- ctjax interop
def load_ctjax_params(model: CEAdapter, params: dict) -> None:
    """Copy a ctjax CE-Adapter parameter tree (nested dict of arrays) into ``model``."""
    t = lambda x: torch.as_tensor(np.array(x, np.float32))  # noqa: E731 - a copy (safetensors arrays are read-only)

    def dense(lin, p):
        lin.weight.data.copy_(t(p["w"]).T)
        lin.bias.data.copy_(t(p["b"]))

    def conv(c, p):
        c.conv.weight.data.copy_(t(p["w"]).permute(3, 2, 0, 1))
        if "b" in p:
            c.conv.bias.data.copy_(t(p["b"]))

    def norm(n, p):
        n.weight.data.copy_(t(p["scale"]))
        n.bias.data.copy_(t(p["bias"]))

    def mlp(m, p):
        for i, layer in enumerate(m.layers):
            dense(layer, p[f"l{i}"])

    def mha(m, p):
        for name in "qkvo":
            dense(getattr(m, name), p[name])

    enc = params["encoder"]
    model.robot_emb.data.copy_(t(params["robot_emb"]))
    conv(model.stem, enc["stem"])
    norm(model.stem_norm, enc["stem_norm"])
    for i, (blocks, film) in enumerate(zip(model.stages, model.films)):
        st = enc[f"stage{i}"]
        for j, blk in enumerate(blocks):
            p = st[f"block{j}"]
            conv(blk.conv1, p["conv1"]), norm(blk.norm1, p["norm1"]), conv(blk.conv2, p["conv2"]), norm(blk.norm2, p["norm2"])
            if blk.down is not None:
                conv(blk.down, p["down"]), norm(blk.down_norm, p["down_norm"])
        dense(film["gamma"], st["film"]["gamma"]), dense(film["beta"], st["film"]["beta"])
    dense(model.proj, params["tokens"]["proj"])
    model.pos.data.copy_(t(params["tokens"]["pos"]))
    for i, blk in enumerate(model.blocks):
        p = params["transformer"][f"block{i}"]
        norm(blk.ln1, p["ln1"]), mha(blk.attn, p["attn"]), norm(blk.ln2, p["ln2"]), mlp(blk.mlp, p["mlp"])
    norm(model.ln_vis, params["ln_vis"])
    tr = params["trace"]
    mlp(model.trace_mlp, tr["mlp"])
    model.trace_pos.data.copy_(t(tr["pos"]))
    for i, blk in enumerate(model.cross):
        p = tr[f"cross{i}"]
        norm(blk.ln_q, p["ln_q"]), norm(blk.ln_kv, p["ln_kv"]), mha(blk.attn, p["attn"])
        norm(blk.ln2, p["ln2"]), mlp(blk.mlp, p["mlp"])
    norm(model.trace_ln, tr["ln"])
    mlp(model.res_head, params["res_head"]), mlp(model.sens_head, params["sens_head"])
    dec = params["feas_decoder"]
    conv(model.dec_in, dec["in"]), norm(model.dec_in_norm, dec["in_norm"])
    for name, m in model.dec_up.items():
        conv(m["skip"], dec[name]["skip"]), conv(m["conv"], dec[name]["conv"]), norm(m["norm"], dec[name]["norm"])
    conv(model.dec_out, dec["out"])


def unflatten(flat: dict) -> dict:
    """Flat keys (``encoder.stage0.block0.conv1.w``) -> the nested dict that ``load_ctjax_params`` reads."""
    tree: dict = {}
    for key, v in flat.items():
        *path, leaf = key.split(".")
        node = tree
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = v
    return tree


def from_model_dir(model_dir) -> CEAdapter:
    """The CE-Adapter of a ctjax model directory (``RUN/model``, or RUN itself) with its saved weights:
    the config tables from ``model.json``'s ``config_toml``, the weights from ``adapter.safetensors``. A
    missing key raises KeyError naming it; a file with more or other weights than the architecture
    raises ValueError. ``.embodiments`` holds the model's embodiment names (id order)."""
    d = Path(model_dir)
    if not (d / "model.json").is_file() and (d / "model" / "model.json").is_file():
        d = d / "model"
    meta = json.loads((d / "model.json").read_text())
    cfg = tomllib.loads(meta["config_toml"])
    flat = load_file(str(d / meta["files"]["adapter"]["file"]))
    model = CEAdapter(cfg["adapter"], cfg["data"])
    try:
        load_ctjax_params(model, unflatten(flat))
    except KeyError as e:
        raise KeyError(f"adapter.safetensors: missing key {e.args[0]!r} (expected the layout of ctjax.models.adapter)") from None
    n_file, n_model = sum(v.size for v in flat.values()), sum(p.numel() for p in model.parameters())
    if n_file != n_model:
        raise ValueError(f"adapter.safetensors: {n_file} weights, the architecture of its config has {n_model}")
    model.embodiments = list(meta.get("embodiments") or cfg["data"]["embodiments"])
    return model


def run_model_dir(model_dir) -> None:
    """Print each embodiment's trace of a saved model for one random image and a fixed T_init."""
    net = from_model_dir(model_dir).eval()
    s, n = net.data["image_size"], net.data["num_waypoints"]
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, s, s, 3, generator=g)
    t_init = torch.stack([torch.zeros(n), torch.linspace(1.0, -0.5, n)], -1)[None]
    with torch.no_grad():
        for e, name in enumerate(net.embodiments):
            out = net(images, t_init, torch.tensor([e]))
            print(f"{name:<9} alpha={out['alpha'].item():.4f} trace={[[round(float(v), 4) for v in pt] for pt in out['trace'][0]]}")


def config_tables(cfg) -> tuple[dict, dict]:
    import dataclasses

    return dataclasses.asdict(cfg.adapter), dataclasses.asdict(cfg.data)


def check(size: str = "tiny") -> dict:
    """Same weights, same batch: compare outputs, L_CE and the gradient norm of every parameter group."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import jax
    import jax.numpy as jnp

    from ctjax.models import adapter
    from ctjax.training import stage2 as train
    from ctjax.training.sweep import synthetic_data

    jax.config.update("jax_default_matmul_precision", "highest")
    cfg = bench_config(size)
    params = adapter.init(jax.random.key(0), adapter.arch(cfg.adapter, cfg.data))
    data = synthetic_data(cfg, 8, 0)
    hp = train.hparams_from_config(cfg)
    images, t_init, emb, ref, cost = train.gather_batch(cfg, data, jax.random.key(1), 0)
    loss_j, grads_j = jax.value_and_grad(lambda p: train.loss_fn(cfg, p, hp, images, t_init, emb, ref, cost)[0])(params)
    out_j = adapter.apply(params, adapter.arch(cfg.adapter, cfg.data), images, t_init, emb)

    a, d = config_tables(cfg)
    model = CEAdapter(a, d)
    load_ctjax_params(model, params)
    tt = lambda x: torch.as_tensor(np.asarray(x))  # noqa: E731
    out_t = model(tt(images), tt(t_init), tt(emb).long(), cfg.adapter.delta_max)
    w = (cfg.loss.trace, cfg.loss.trav, cfg.loss.cost, cfg.loss.smooth)
    loss_t = ce_loss(out_t, tt(ref), tt(cost), w, cfg.loss.sensitivity, cfg.loss.cost_scale)
    loss_t.backward()
    res = {"loss_jax": float(loss_j), "loss_torch": loss_t.item()}
    for k in ("trace", "cost_map", "alpha"):
        res[f"max_abs_diff_{k}"] = float(np.max(np.abs(np.asarray(out_j[k]) - out_t[k].detach().numpy())))
    gj = float(jnp.sqrt(sum(jnp.sum(g ** 2) for g in jax.tree_util.tree_leaves(grads_j))))
    gt = float(torch.sqrt(sum((p.grad ** 2).sum() for p in model.parameters() if p.grad is not None)))
    res.update(grad_norm_jax=gj, grad_norm_torch=gt,
               params_jax=int(sum(x.size for x in jax.tree_util.tree_leaves(params))),
               params_torch=int(sum(p.numel() for p in model.parameters())))
    return res


def bench_config(size: str):
    """The paper's CE-Adapter (``paper``) or a CPU-sized one (``small``, ``tiny``)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from ctjax.config import load_config, replace

    cfg = load_config(Path(__file__).resolve().parents[1] / "experiments" / "paper.toml")
    if size == "paper":
        return cfg
    if size == "small":
        return replace(cfg, **{"adapter.stage_channels": (16, 32, 64, 128), "adapter.blocks_per_stage": (1, 1, 1, 1),
                               "adapter.stem_channels": 16, "adapter.d_model": 64, "adapter.num_layers": 2,
                               "adapter.num_heads": 4, "adapter.num_cross_layers": 1, "adapter.decoder_channels": 16,
                               "train.batch_size": 16})
    if size == "tiny":
        return replace(cfg, **{"data.image_size": 32, "adapter.stage_channels": (8, 16), "adapter.blocks_per_stage": (1, 1),
                               "adapter.stem_channels": 8, "adapter.groups": 4, "adapter.d_model": 32,
                               "adapter.num_layers": 1, "adapter.num_heads": 4, "adapter.num_cross_layers": 1,
                               "adapter.mlp_ratio": 2, "adapter.decoder_channels": 8, "train.batch_size": 8})
    raise ValueError(f"--size: expected paper, small or tiny, got {size!r}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="compare with ctjax on the same weights and batch")
    p.add_argument("--size", default="tiny", choices=("paper", "small", "tiny"), help="model size for --check")
    p.add_argument("--model-dir", default=None, help="run a saved ctjax model directory on a random image")
    args = p.parse_args(argv)
    if args.model_dir:
        run_model_dir(args.model_dir)
        return 0
    if not args.check:
        p.print_help()
        return 0
    res = check(args.size)
    for k, v in res.items():
        print(f"{k:>24}: {v}")
    ok = (abs(res["loss_jax"] - res["loss_torch"]) <= 1e-4 * max(1.0, abs(res["loss_jax"]))
          and abs(res["grad_norm_jax"] - res["grad_norm_torch"]) <= 1e-3 * res["grad_norm_jax"]
          and res["params_jax"] == res["params_torch"])
    print("parity:", "OK" if ok else "MISMATCH")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
