"""A reference PyTorch CE-Adapter that loads a ctjax model directory and reproduces ``adapter.apply``.

    python examples/torch_ce_adapter.py MODEL_DIR            # runs it on a random image, prints traces

    from torch_ce_adapter import TorchCEAdapter
    net = TorchCEAdapter.from_model_dir("RUN/model")
    out = net(images_BxHxWx3, t_init_BxNx2, embodiments_B)   # dict trace, delta, cost_map, alpha

Stand-alone on purpose (torch, safetensors and the standard library; no ctjax import): it reads
``model.json`` (the resolved config TOML) and ``adapter.safetensors`` (flat keys such as
``encoder.stage0.block0.conv1.w``; dense ``w`` is [d_in, d_out], conv ``w`` is HWIO), and is a second,
independent implementation of the CE-Adapter forward pass of ``ctjax/models/adapter.py``:

    z_e = RobotEmbedding[e];  F_i^e = (1 + W_g z_e) * F_i + W_b z_e             FiLM after every stage
    X   = LN_vis(Transformer([z_e || Proj(F_last^e)] + E_pos))                  pre-LN blocks
    Q   = LN(CrossBlocks(MLP_trace(T_init) + E_trace, X))
    T_e = T_init + delta_max * tanh(MLP_res(Q));  C_hat = Decoder(X[1:], F^e);  alpha = softplus(MLP_sens(z_e))

Inputs follow the ctjax conventions: images NHWC float32 in [0, 1], traces [B, N, 2] in [-1, 1].
Convolutions use TensorFlow/XLA "SAME" padding (for stride 2 the extra pad goes after), GroupNorm and
LayerNorm use eps 1e-5 and GELU is the tanh approximation, as in ``ctjax.models.nn``.
"""

from __future__ import annotations

import json
import math
import sys
import tomllib
from pathlib import Path

import torch
import torch.nn.functional as F


def _same_pad(x, k: int, stride: int):
    """Pad NCHW ``x`` like XLA's "SAME": total = max((ceil(n/s)-1)*s + k - n, 0), low = total // 2."""
    pads = []
    for n in (x.shape[3], x.shape[2]):  # F.pad order: last dim first (W, then H)
        out = -(-n // stride)
        total = max((out - 1) * stride + k - n, 0)
        pads += [total // 2, total - total // 2]
    return F.pad(x, pads)


class TorchCEAdapter(torch.nn.Module):
    def __init__(self, config: dict, tensors: dict[str, torch.Tensor], embodiments=None):
        super().__init__()
        self.cfg = config
        self.a = config["adapter"]
        self.embodiments = list(embodiments or config["data"]["embodiments"])
        self._names = {}
        for k, v in tensors.items():
            name = k.replace(".", "__")
            self._names[k] = name
            self.register_buffer(name, v.to(torch.float32).contiguous())
        self._used: set[str] = set()
        self._check_keys()

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_model_dir(cls, model_dir) -> TorchCEAdapter:
        from safetensors.torch import load_file

        d = Path(model_dir)
        if not (d / "model.json").is_file() and (d / "model" / "model.json").is_file():
            d = d / "model"
        meta = json.loads((d / "model.json").read_text())
        config = tomllib.loads(meta["config_toml"])
        return cls(config, load_file(str(d / meta["files"]["adapter"]["file"])), meta.get("embodiments"))

    def _check_keys(self) -> None:
        """Run once on zeros to record which keys the forward pass reads; missing keys fail by name
        (KeyError), unused ones are reported as unexpected."""
        s, n = self.cfg["data"]["image_size"], self.cfg["data"]["num_waypoints"]
        with torch.no_grad():
            self.forward(torch.zeros(1, s, s, 3), torch.zeros(1, n, 2), torch.zeros(1, dtype=torch.long))
        unused_ok = (lambda k: ".film." in k) if not self.a["film"] else (lambda k: False)  # kept by init
        extra = sorted(k for k in set(self._names) - self._used if not unused_ok(k))
        if extra:
            raise ValueError(f"adapter.safetensors: unexpected keys {extra}")

    def w(self, key: str) -> torch.Tensor:
        if key not in self._names:
            raise KeyError(f"adapter.safetensors: missing key {key!r}")
        self._used.add(key)
        return getattr(self, self._names[key])

    def has(self, key: str) -> bool:
        return key in self._names

    # ------------------------------------------------------------------ layers
    def dense(self, p: str, x):
        y = x @ self.w(p + ".w")
        return y + self.w(p + ".b") if self.has(p + ".b") else y

    def mlp(self, p: str, x):
        n = 0
        while self.has(f"{p}.l{n}.w"):
            n += 1
        for i in range(n):
            x = self.dense(f"{p}.l{i}", x)
            if i < n - 1:
                x = F.gelu(x, approximate="tanh")
        return x

    def conv(self, p: str, x, stride: int = 1):
        w = self.w(p + ".w")  # HWIO
        k = w.shape[0]
        y = F.conv2d(_same_pad(x, k, stride), w.permute(3, 2, 0, 1), stride=stride)
        if self.has(p + ".b"):
            y = y + self.w(p + ".b")[None, :, None, None]
        return y

    def gn(self, p: str, x):
        return F.group_norm(x, self.a["groups"], self.w(p + ".scale"), self.w(p + ".bias"), eps=1e-5)

    def ln(self, p: str, x):
        return F.layer_norm(x, x.shape[-1:], self.w(p + ".scale"), self.w(p + ".bias"), eps=1e-5)

    def mha(self, p: str, x, kv):
        h = self.a["num_heads"]
        q, k, v = self.dense(p + ".q", x), self.dense(p + ".k", kv), self.dense(p + ".v", kv)
        b, lq, d = q.shape
        split = lambda t: t.reshape(b, t.shape[1], h, d // h).transpose(1, 2)  # noqa: E731
        q, k, v = split(q), split(k), split(v)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d // h), dim=-1)
        o = (att @ v).transpose(1, 2).reshape(b, lq, d)
        return self.dense(p + ".o", o)

    # ------------------------------------------------------------------ forward
    def forward(self, images_BxHxWx3, t_init_BxNx2, embodiments_B) -> dict:
        a = self.a
        x = images_BxHxWx3.to(torch.float32).permute(0, 3, 1, 2)  # NCHW
        t_init = t_init_BxNx2.to(torch.float32)
        e = torch.as_tensor(embodiments_B, dtype=torch.long)
        table = self.w("robot_emb")
        z = table[torch.zeros_like(e)] if a["embodiment_agnostic"] else table[e]  # [B, D]

        x = F.relu(self.gn("encoder.stem_norm", self.conv("encoder.stem", x, a["stem_stride"])))
        feats = []
        for i, nb in enumerate(a["blocks_per_stage"]):
            for j in range(nb):
                p = f"encoder.stage{i}.block{j}"
                stride = 2 if (j == 0 and i > 0) else 1
                hh = F.relu(self.gn(p + ".norm1", self.conv(p + ".conv1", x, stride)))
                hh = self.gn(p + ".norm2", self.conv(p + ".conv2", hh))
                if self.has(p + ".down.w"):
                    x = self.gn(p + ".down_norm", self.conv(p + ".down", x, stride))
                x = F.relu(x + hh)
            if a["film"]:
                g = 1.0 + self.dense(f"encoder.stage{i}.film.gamma", z)
                bta = self.dense(f"encoder.stage{i}.film.beta", z)
                x = g[:, :, None, None] * x + bta[:, :, None, None]
            feats.append(x)

        f_last = feats[-1]
        b, c, hl, wl = f_last.shape
        tokens = self.dense("tokens.proj", f_last.permute(0, 2, 3, 1).reshape(b, hl * wl, c))
        robot_tok = z if a["robot_token"] else torch.zeros_like(z)
        xs = torch.cat([robot_tok[:, None], tokens], dim=1) + self.w("tokens.pos")
        for i in range(a["num_layers"]):
            p = f"transformer.block{i}"
            xs = xs + self.mha(p + ".attn", self.ln(p + ".ln1", xs), self.ln(p + ".ln1", xs))
            xs = xs + self.mlp(p + ".mlp", self.ln(p + ".ln2", xs))
        xs = self.ln("ln_vis", xs)
        vis = xs[:, 1:]

        q = self.mlp("trace.mlp", t_init) + self.w("trace.pos")
        for i in range(a["num_cross_layers"]):
            p = f"trace.cross{i}"
            q = q + self.mha(p + ".attn", self.ln(p + ".ln_q", q), self.ln(p + ".ln_kv", xs))
            q = q + self.mlp(p + ".mlp", self.ln(p + ".ln2", q))
        q = self.ln("trace.ln", q)
        delta = a["delta_max"] * torch.tanh(self.mlp("res_head", q))

        y = vis.reshape(b, hl, wl, -1).permute(0, 3, 1, 2)
        y = F.relu(self.gn("feas_decoder.in_norm", self.conv("feas_decoder.in", y)))
        up = lambda t: t.repeat_interleave(2, dim=2).repeat_interleave(2, dim=3)  # noqa: E731
        for i in reversed(range(len(feats) - 1)):
            p = f"feas_decoder.up{i}"
            y = torch.cat([up(y), self.conv(p + ".skip", feats[i])], dim=1)
            y = F.relu(self.gn(p + ".norm", self.conv(p + ".conv", y)))
        for _ in range(int(math.log2(a["stem_stride"]))):
            y = up(y)
        cost = self.conv("feas_decoder.out", y)[:, 0]

        alpha = F.softplus(self.mlp("sens_head", z))[:, 0]
        return {"trace": t_init + delta, "delta": delta, "cost_map": cost, "alpha": alpha}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python examples/torch_ce_adapter.py MODEL_DIR", file=sys.stderr)
        return 2
    net = TorchCEAdapter.from_model_dir(argv[0]).eval()
    s, n = net.cfg["data"]["image_size"], net.cfg["data"]["num_waypoints"]
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, s, s, 3, generator=g)
    t_init = torch.stack([torch.zeros(n), torch.linspace(1.0, -0.5, n)], -1)[None]
    with torch.no_grad():
        for e, name in enumerate(net.embodiments):
            out = net(images, t_init, torch.tensor([e]))
            print(f"{name:<9} alpha={out['alpha'].item():.4f} trace={out['trace'][0].numpy().round(4).tolist()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
