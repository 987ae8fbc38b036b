"""CE-Adapter: adaptive trace residual learning (paper, section "CE-Adapter").

Given an RGB observation I, an initial trace T_init and an embodiment id e, CE-Adapter predicts

    z_e                  = RobotEmbedding[e]                                   (robot embedding)
    F_i^e                = gamma_i(z_e) * F_i + beta_i(z_e)                     (eq. FiLM, every stage)
    X_0^e                = [z_e || Proj(flatten(F_last^e))] + E_pos             (robot token + tokens)
    X_vis^e              = Transformer(X_0^e)
    Q_trace              = MLP_trace(T_init) + E_trace                         (trace queries)
    Z_trace              = CrossAttn(Q_trace, X_vis^e)                         (trace-to-visual)
                           (``adapter.trace_self_attention``, ours: each cross-attention block is
                           preceded by a transformer block over the N queries, so every waypoint's
                           residual sees the whole trace)
    Delta T_e            = delta_max * tanh(MLP_res(Z_trace))                  (residual head)
    T_e                  = T_init + Delta T_e
    C_hat_e              = Decoder_trav(X_vis^e, {F_i^e})                      (feasibility head)
    alpha_e              = softplus(MLP_sens(z_e))                             (sensitivity head)

The core is written for one sample (one image, one embodiment); ``apply`` vmaps it over a batch and
``apply_all_embodiments`` over the embodiment axis too, so one call gives all E traces of an image.
Normalisation is GroupNorm (batch-independent, so vmapping and sharding never change the result).

The model's static description is an ``Arch`` (the ``[adapter]`` section and what CE-Adapter needs of the
data: image side, N, the embodiment table) made by ``arch(cfg.adapter, cfg.data)``; no function here sees
the whole experiment config. ``check_inputs`` is its one input validator (``apply`` and
``ctjax.deploy.inference`` run it).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ctjax.config import AdapterConfig, DataConfig
from ctjax.models import nn

Params = dict


class Arch(NamedTuple):
    """What CE-Adapter is, static (hashable, a ``jit`` static argument): its own config section and the
    three values it needs from the data section. Every function of this module takes it."""

    cfg: AdapterConfig
    image_size: int  # S = data.image_size (the adapter's input side)
    num_waypoints: int  # N = data.num_waypoints
    embodiments: tuple[str, ...]  # data.embodiments (the ids 0..E-1 of the robot embedding table)


def arch(a: AdapterConfig, data: DataConfig) -> Arch:
    """CE-Adapter of section ``a`` on ``data.image_size``, ``data.num_waypoints`` and ``data.embodiments``
    (the only fields of ``data`` it reads)."""
    return Arch(a, data.image_size, data.num_waypoints, tuple(data.embodiments))


# ------------------------------------------------------------------------------------------------ init
def _num_embodiments(m: Arch) -> int:
    return 1 if m.cfg.embodiment_agnostic else len(m.embodiments)


def _film_spec(d: int, c: int, scale: float) -> nn.Spec:
    """FiLM generator z_e -> (gamma, beta); gamma = 1 + dg(z), beta = db(z) with small weights, zero bias,
    so that at init gamma ~ 1 and beta ~ 0 (near identity, as the paper requires)."""
    return {**nn.prefixed("gamma", nn.dense_spec(d, c, scale=scale)),
            **nn.prefixed("beta", nn.dense_spec(d, c, scale=scale))}


def _block_spec(c_in: int, c_out: int, stride: int) -> nn.Spec:
    s = {
        **nn.prefixed("conv1", nn.conv2d_spec(c_in, c_out, 3, bias=False)),
        **nn.prefixed("norm1", nn.group_norm_spec(c_out)),
        **nn.prefixed("conv2", nn.conv2d_spec(c_out, c_out, 3, bias=False)),
        **nn.prefixed("norm2", nn.group_norm_spec(c_out)),
    }
    if stride != 1 or c_in != c_out:
        s.update(nn.prefixed("down", nn.conv2d_spec(c_in, c_out, 1, bias=False)))
        s.update(nn.prefixed("down_norm", nn.group_norm_spec(c_out)))
    return s


def param_spec(m: Arch) -> nn.Spec:
    """Every CE-Adapter parameter described, ``{"encoder.stem.w": (shape, std or value, kind)}`` (see
    ``nn.draw_params``): He-normal convolutions, Lecun-normal dense layers, zero biases, unit norm scales,
    normal(0, 0.02) embeddings; FiLM and the residual head's last layer small (near identity at init)."""
    a = m.cfg
    d = a.d_model
    n = m.num_waypoints
    chans = a.stage_channels
    spec: nn.Spec = {
        **nn.prefixed("encoder.stem", nn.conv2d_spec(3, a.stem_channels, a.stem_kernel, bias=False)),
        **nn.prefixed("encoder.stem_norm", nn.group_norm_spec(a.stem_channels)),
    }
    c_in = a.stem_channels
    for i, (c, nb) in enumerate(zip(chans, a.blocks_per_stage)):
        for j in range(nb):
            spec.update(nn.prefixed(f"encoder.stage{i}.block{j}", _block_spec(c_in, c, 2 if (j == 0 and i > 0) else 1)))
            c_in = c
        spec.update(nn.prefixed(f"encoder.stage{i}.film", _film_spec(d, c, a.film_init_scale)))
    side = m.image_size // (a.stem_stride * 2 ** (len(chans) - 1))
    num_tokens = side * side
    spec["robot_emb"] = ((_num_embodiments(m), d), 0.02, "normal")
    spec.update(nn.prefixed("tokens.proj", nn.dense_spec(chans[-1], d)))
    spec["tokens.pos"] = ((1 + num_tokens, d), 0.02, "normal")
    for i in range(a.num_layers):
        spec.update(nn.prefixed(f"transformer.block{i}", nn.transformer_block_spec(d, mlp_ratio=a.mlp_ratio)))
    spec.update(nn.prefixed("ln_vis", nn.layer_norm_spec(d)))
    spec.update(nn.prefixed("trace.mlp", nn.mlp_spec((2, d, d))))
    spec["trace.pos"] = ((n, d), 0.02, "normal")
    for i in range(a.num_cross_layers):
        if a.trace_self_attention:
            spec.update(nn.prefixed(f"trace.self{i}", nn.transformer_block_spec(d, mlp_ratio=a.mlp_ratio)))
        spec.update(nn.prefixed(f"trace.cross{i}", nn.cross_attention_block_spec(d, mlp_ratio=a.mlp_ratio)))
    spec.update(nn.prefixed("trace.ln", nn.layer_norm_spec(d)))
    # small last layer: Delta starts near 0, so T_e starts at T_init
    spec.update(nn.prefixed("res_head", nn.mlp_spec((d, d, 2), final_scale=0.01)))
    spec.update(nn.prefixed("sens_head", nn.mlp_spec((d, max(d // 4, 8), 1))))
    dc = a.decoder_channels
    spec.update(nn.prefixed("feas_decoder.in", nn.conv2d_spec(d, dc, 1)))
    spec.update(nn.prefixed("feas_decoder.in_norm", nn.group_norm_spec(dc)))
    for i in reversed(range(len(chans) - 1)):
        spec.update(nn.prefixed(f"feas_decoder.up{i}.skip", nn.conv2d_spec(chans[i], dc, 1)))
        spec.update(nn.prefixed(f"feas_decoder.up{i}.conv", nn.conv2d_spec(2 * dc, dc, 3)))
        spec.update(nn.prefixed(f"feas_decoder.up{i}.norm", nn.group_norm_spec(dc)))
    spec.update(nn.prefixed("feas_decoder.out", nn.conv2d_spec(dc, 1, 3)))
    return spec


def init(key, m: Arch) -> Params:
    """Initialise CE-Adapter parameters (nested dict; flattened paths are checkpoint keys). Each leaf is
    drawn from a key derived from its path (``nn.draw_params``), so a config with one more layer leaves
    every other parameter's initial value bit-identical."""
    return nn.draw_params(key, param_spec(m))


# ----------------------------------------------------------------------------------------------- apply
def _film(p: Params, z_D: jax.Array, f_HxWxC: jax.Array) -> jax.Array:
    gamma = 1.0 + nn.dense(p["gamma"], z_D)
    beta = nn.dense(p["beta"], z_D)
    return gamma * f_HxWxC + beta


def _conv(a, p: Params, x, stride: int = 1):
    """Encoder conv: XLA "SAME" padding, or torchvision's symmetric k//2 (``adapter.padding``)."""
    if a.padding == "torch":
        k = p["w"].shape[0] // 2
        return nn.conv2d(p, x, stride=stride, padding=((k, k), (k, k)))
    return nn.conv2d(p, x, stride=stride)


def _norm(a, p: Params, x):
    """Encoder norm: GroupNorm, or a per-channel affine with BatchNorm statistics folded in
    ("frozen_bn", used with pretrained torchvision weights; see ``ctjax.models.pretrained``)."""
    if a.norm == "frozen_bn":
        return x * p["scale"] + p["bias"]
    return nn.group_norm(p, x, groups=a.groups)


def _block(p: Params, x, stride: int, a):
    h = jax.nn.relu(_norm(a, p["norm1"], _conv(a, p["conv1"], x, stride)))
    h = _norm(a, p["norm2"], _conv(a, p["conv2"], h))
    if "down" in p:
        x = _norm(a, p["down_norm"], _conv(a, p["down"], x, stride))
    return jax.nn.relu(x + h)


def encode(params: Params, m: Arch, image_HxWx3: jax.Array, z_D: jax.Array, *, film: bool | None = None):
    """FiLM-conditioned ResNet encoder for one image; returns the list of modulated stage maps F_i^e."""
    a = m.cfg
    use_film = a.film if film is None else film
    enc = params["encoder"]
    x = image_HxWx3[None]  # [1, H, W, 3]
    x = jax.nn.relu(_norm(a, enc["stem_norm"], _conv(a, enc["stem"], x, a.stem_stride)))
    feats = []
    for i, nb in enumerate(a.blocks_per_stage):
        stage = enc[f"stage{i}"]
        for j in range(nb):
            x = _block(stage[f"block{j}"], x, 2 if (j == 0 and i > 0) else 1, a)
        if use_film:
            x = _film(stage["film"], z_D, x)
        feats.append(x[0])
    return feats


def _decode(params: Params, m: Arch, vis_LxD: jax.Array, feats) -> jax.Array:
    a = m.cfg
    dec = params["feas_decoder"]
    h_last, w_last, _ = feats[-1].shape
    x = vis_LxD.reshape(1, h_last, w_last, -1)
    x = jax.nn.relu(nn.group_norm(dec["in_norm"], nn.conv2d(dec["in"], x), groups=a.groups))
    for i in reversed(range(len(feats) - 1)):
        p = dec[f"up{i}"]
        x = nn.upsample2x(x)
        skip = nn.conv2d(p["skip"], feats[i][None])
        x = jnp.concatenate([x, skip], axis=-1)
        x = jax.nn.relu(nn.group_norm(p["norm"], nn.conv2d(p["conv"], x), groups=a.groups))
    for _ in range(int(np.log2(a.stem_stride))):
        x = nn.upsample2x(x)
    return nn.conv2d(dec["out"], x)[0, ..., 0]  # [H, W]


def robot_embedding(params: Params, m: Arch, embodiment) -> jax.Array:
    idx = 0 if m.cfg.embodiment_agnostic else embodiment
    return params["robot_emb"][idx]


def sensitivity(params: Params, z_D: jax.Array) -> jax.Array:
    """alpha_e = softplus(MLP_sens(z_e)) (eq. sensitivity head)."""
    return jax.nn.softplus(nn.mlp(params["sens_head"], z_D)[0].astype(jnp.float32))


def all_sensitivities(params: Params, m: Arch) -> jax.Array:
    """alpha for every embodiment of the table, [E]."""
    e = len(m.embodiments)
    return jax.vmap(lambda i: sensitivity(params, robot_embedding(params, m, i)))(jnp.arange(e))


def apply_one(params: Params, m: Arch, image_HxWx3, t_init_Nx2, embodiment, delta_max=None) -> dict:
    """CE-Adapter for one (image, T_init, embodiment). No input validation (use ``apply``)."""
    a = m.cfg
    delta_max = a.delta_max if delta_max is None else delta_max
    cd = params["tokens"]["pos"].dtype  # compute dtype: float32, or bfloat16 under mixed precision
    z = robot_embedding(params, m, embodiment)
    feats = encode(params, m, image_HxWx3.astype(cd), z)
    f_last = feats[-1]
    tokens = nn.dense(params["tokens"]["proj"], f_last.reshape(-1, f_last.shape[-1]))  # [L, D]
    robot_tok = z if a.robot_token else jnp.zeros_like(z)
    x = jnp.concatenate([robot_tok[None], tokens], axis=0) + params["tokens"]["pos"]
    for i in range(a.num_layers):
        x = nn.transformer_block(params["transformer"][f"block{i}"], x, num_heads=a.num_heads)
    x = nn.layer_norm(params["ln_vis"], x)
    vis = x[1:]  # visual tokens without the robot token, for the decoder
    tr = params["trace"]
    q = nn.mlp(tr["mlp"], t_init_Nx2.astype(cd)) + tr["pos"]
    for i in range(a.num_cross_layers):
        if a.trace_self_attention:
            q = nn.transformer_block(tr[f"self{i}"], q, num_heads=a.num_heads)
        q = nn.cross_attention_block(tr[f"cross{i}"], q, x, num_heads=a.num_heads)
    q = nn.layer_norm(tr["ln"], q)
    # Output heads in float32 (a no-op at full precision): tanh, the residual sum and softplus.
    delta = delta_max * jnp.tanh(nn.mlp(params["res_head"], q).astype(jnp.float32))
    return {
        "trace": t_init_Nx2 + delta,
        "delta": delta,
        "cost_map": _decode(params, m, vis, feats).astype(jnp.float32),
        "alpha": sensitivity(params, z),
    }


# ------------------------------------------------------------------------------------ validated entry
def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_inputs(m: Arch, images, t_init, embodiments=None, *, image_size: int | None = None) -> None:
    """CE-Adapter's input validator: raise ValueError naming the field for inputs of the wrong form
    (checked before any XLA work; values where concrete). ``t_init`` None skips the trace (a caller that
    makes it inside, as ``ctjax.deploy.inference``); ``image_size`` is the side the images come at where
    the caller resamples them to ``m.image_size`` inside (default ``m.image_size``)."""
    s = m.image_size if image_size is None else image_size
    n = m.num_waypoints
    if images.ndim != 4 or tuple(images.shape[1:]) != (s, s, 3):
        raise ValueError(f"images: expected float32 [B, {s}, {s}, 3] in [0, 1], got shape {tuple(images.shape)}")
    b = images.shape[0]
    if t_init is not None and (t_init.ndim != 3 or tuple(t_init.shape) != (b, n, 2)):
        raise ValueError(f"t_init: expected [B={b}, N={n}, 2] normalised to [-1, 1], got {tuple(t_init.shape)}")
    if t_init is not None and _is_concrete(t_init):
        t = np.asarray(t_init)
        if not np.all(np.isfinite(t)):
            raise ValueError("t_init: contains NaN or Inf; expected finite values in [-1, 1]")
        if np.any(np.abs(t) > 1.0):
            raise ValueError(f"t_init: values outside [-1, 1] (max |x| = {np.abs(t).max():.4g}); expected normalised traces")
    if _is_concrete(images):
        im = np.asarray(images)
        if not np.all(np.isfinite(im)):
            raise ValueError("images: contains NaN or Inf")
    if embodiments is not None:
        if embodiments.ndim != 1 or embodiments.shape[0] != b:
            raise ValueError(f"embodiments: expected int [B={b}], got shape {tuple(embodiments.shape)}")
        if _is_concrete(embodiments):
            e = np.asarray(embodiments)
            if not np.issubdtype(e.dtype, np.integer):
                raise ValueError(f"embodiments: expected integer ids, got dtype {e.dtype}")
            ne = len(m.embodiments)
            if np.any((e < 0) | (e >= ne)):
                raise ValueError(f"embodiments: ids must be in 0..{ne - 1} ({list(m.embodiments)}), got {e.tolist()}")


def apply(params: Params, m: Arch, images_BxHxWx3, t_init_BxNx2, embodiments_B, delta_max=None) -> dict:
    """Batched CE-Adapter: one embodiment id per sample. Outputs trace/delta [B,N,2], cost_map [B,H,W],
    alpha [B]."""
    images_BxHxWx3 = jnp.asarray(images_BxHxWx3)
    t_init_BxNx2 = jnp.asarray(t_init_BxNx2)
    embodiments_B = jnp.asarray(embodiments_B)
    check_inputs(m, images_BxHxWx3, t_init_BxNx2, embodiments_B)
    fn = lambda im, t, e: apply_one(params, m, im, t, e, delta_max)  # noqa: E731
    return jax.vmap(fn)(images_BxHxWx3, t_init_BxNx2, embodiments_B)


def apply_all_embodiments(params: Params, m: Arch, images_BxHxWx3, t_init_BxNx2, delta_max=None) -> dict:
    """All embodiments for each image by ``jax.vmap`` over the embodiment id: outputs lead [B, E, ...]."""
    images_BxHxWx3 = jnp.asarray(images_BxHxWx3)
    t_init_BxNx2 = jnp.asarray(t_init_BxNx2)
    check_inputs(m, images_BxHxWx3, t_init_BxNx2)
    e_ids = jnp.arange(len(m.embodiments))
    per_image = lambda im, t: jax.vmap(lambda e: apply_one(params, m, im, t, e, delta_max))(e_ids)  # noqa: E731
    return jax.vmap(per_image)(images_BxHxWx3, t_init_BxNx2)
