"""VL-Tracer: the vision-language trace proposer of the paper (section "VL-Tracer"), stage 1.

    X_V = visual tokens of the egocentric image   (trainable patch conv + 1x1 projection into D)
    X_L = language tokens of the instruction      (the backbone's own word embeddings, frozen)
    X_P = MLP_pose(P_g)                            (one token, P_g the goal pixel in [-1,1]^2)
    Q   = N learned prediction tokens
    h   = Backbone([X_V || X_L || X_P || Q]; modality mask m)     frozen BERT + LoRA
    w_t = tanh(MLP_head(h_t)),  t = 1..N                           T_init [B, N, 2] in [-1,1]

With ``tracer.goal_prior = "straight"`` (ours, issue 27) the head's output r_t = tanh(MLP_head(h_t)) is a
residual on the straight line S_t from the start to the given goal pixel, added in tanh space:

    w_t = (S_t + r_t) / (1 + S_t r_t)  = tanh(atanh(S_t) + atanh(r_t))       (S_t = 0 without the pose)

so w_t lies in (-1, 1) by construction for |S_t| < 1 (the start and every goal pixel centre are inside
the image), equals S_t exactly at r_t = 0 and equals r_t exactly where the pose is absent (the paper's
head). ``tracer.image_size`` (ours) sets the side of the image the visual pathway reads (default
``data.image_size``).

The backbone adds its position embeddings and embedding LayerNorm to every token, as for text; the
instruction keeps its pretrained positions 0..L-1 and the other tokens follow (``position_ids``). The modality mask is a key mask: absent language (or padding) and absent pose
tokens are never attended to, so they cannot influence the prediction tokens at all (a masked pose value,
even NaN, is replaced by 0 before the MLP). The layout is fixed (language always occupies
``tracer.max_text_len`` slots), so language-only, pose-only and both are the same network with
different masks, exactly as in training, where ``modality_dropout`` drops language and pose
independently with probability ``tracer.p_drop`` per sample.

Backbone (``tracer.backbone``): "minilm" (the pretrained MiniLM-L6, D = 384), a path to any BERT-family
checkpoint directory, or ``"random:hidden=32,layers=2,heads=2,..."`` for tests and smoke runs, resolved
once by ``ctjax.models.backbone.resolve`` (config.json read, the tokenizer's directory found).

The model's static description is an ``Arch`` (the ``[tracer]`` section, the input side, N and the
resolved backbone) made once by ``arch(cfg.tracer, cfg.data)``, which checks it; no function here sees
the whole experiment config.

Params: ``{"frozen": BERT tree, "train": {"lora", "visual", "pose", "pred_tokens", "head"}}``; only
``train`` is optimised (``ctjax.training.stage1``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ctjax import conventions, pytree
from ctjax.config import DataConfig, TracerConfig
from ctjax.models import backbone as backbone_mod
from ctjax.models import bert, lora, nn

Array = jax.Array

VISUAL_WIDTH = 256  # ours: channels of the patch conv before the projection to D
HEAD_FINAL_SCALE = 0.1  # ours: small last layer so the initial trace is near the image centre


# ----------------------------------------------------------------------------------------- the model
class Arch(NamedTuple):
    """What VL-Tracer is, static (hashable, a ``jit`` static argument): its own config section, the two
    values it needs from the data section, and its backbone resolved once. Made by ``arch``, which
    checks it; every function of this module takes it."""

    cfg: TracerConfig
    image_size: int  # the side of the tracer's input image (``input_size``)
    num_waypoints: int  # N = data.num_waypoints
    backbone: backbone_mod.Backbone


def input_size(t: TracerConfig, data_image_size: int) -> int:
    """The side of VL-Tracer's input image: ``tracer.image_size``, or ``data.image_size`` where it is 0."""
    return t.image_size or data_image_size


def arch(t: TracerConfig, data: DataConfig, backbone: backbone_mod.Backbone | None = None) -> Arch:
    """VL-Tracer of section ``t`` on ``data.image_size`` / ``data.num_waypoints`` (the only fields of
    ``data`` it reads), its backbone resolved (``backbone.resolve(t.backbone)``, or the one given) and the
    whole checked (``check_config``). Call it once where the config enters and pass the result on."""
    bb = backbone_mod.resolve(t.backbone) if backbone is None else backbone
    m = Arch(t, input_size(t, data.image_size), data.num_waypoints, bb)
    check_config(m)
    return m


def num_visual_tokens(m: Arch) -> int:
    t = m.cfg
    if t.visual == "conv":
        return (m.image_size // 2 ** len(t.conv_channels)) ** 2
    return (m.image_size // t.patch_size) ** 2


def sequence_layout(m: Arch) -> dict[str, slice]:
    """Where each modality sits in the backbone sequence [X_V || X_L || X_P || Q]."""
    mv, ml, n = num_visual_tokens(m), m.cfg.max_text_len, m.num_waypoints
    return {
        "visual": slice(0, mv),
        "language": slice(mv, mv + ml),
        "pose": slice(mv + ml, mv + ml + 1),
        "pred": slice(mv + ml + 1, mv + ml + 1 + n),
    }


def position_ids(m: Arch) -> np.ndarray:
    """Backbone position ids of the sequence [X_V || X_L || X_P || Q] (int32 [M]).

    The instruction keeps the positions 0..L-1 it had in the backbone's pretraining ([CLS] at 0), so the
    pretrained text prior is not shifted by the visual tokens in front of it; the visual, pose and
    prediction tokens take the positions after it (ours; the order of the sequence is the paper's, and
    for a bidirectional encoder only the position ids, not the order, carry meaning)."""
    lay = sequence_layout(m)
    mv, ml = num_visual_tokens(m), m.cfg.max_text_len
    pos = np.zeros((lay["pred"].stop,), np.int32)
    pos[lay["language"]] = np.arange(ml)
    pos[lay["visual"]] = ml + np.arange(mv)
    pos[lay["pose"]] = ml + mv
    pos[lay["pred"]] = ml + mv + 1 + np.arange(m.num_waypoints)
    return pos


def check_config(m: Arch) -> None:
    """Raise ValueError naming the field where the section does not fit its input size or backbone
    (called by ``arch``, the one place the config enters the model)."""
    t, bcfg = m.cfg, m.backbone.config
    if t.visual == "patch" and (t.patch_size <= 0 or m.image_size % t.patch_size):
        raise ValueError(f"tracer.patch_size: {t.patch_size} must divide the tracer's input size {m.image_size} "
                         "(tracer.image_size, 0 = data.image_size)")
    if t.max_text_len < 2:
        raise ValueError(f"tracer.max_text_len: must be >= 2 ([CLS] and [SEP]), got {t.max_text_len}")
    if not 0.0 <= t.p_drop <= 1.0:
        raise ValueError(f"tracer.p_drop: must be in [0, 1], got {t.p_drop}")
    lora.check_targets(t.lora_targets)
    lora.scale(t.lora_rank, t.lora_alpha)
    total = sequence_layout(m)["pred"].stop
    if total > bcfg.max_position:
        raise ValueError(
            f"tracer: sequence of {total} tokens (visual {num_visual_tokens(m)} + text {t.max_text_len} + pose 1 + "
            f"prediction {m.num_waypoints}) exceeds the backbone's max_position_embeddings {bcfg.max_position}; "
            "raise tracer.patch_size or lower tracer.max_text_len"
        )


# ----------------------------------------------------------------------------------------------- init
def init_train(key, m: Arch) -> dict:
    """The trainable tree: LoRA, visual tokenizer, pose MLP, prediction tokens, trace head."""
    return _init_train_jit(key, m)


def train_param_spec(m: Arch) -> dict:
    """Every trainable leaf described (shape, std or value, kind) for ``nn.draw_params``.

    Dense layers are Lecun-normal (std = scale / sqrt(d_in)) with zero bias, as ``nn.dense_init``.
    """
    t, bcfg = m.cfg, m.backbone.config
    d, p, n = bcfg.hidden, t.patch_size, m.num_waypoints
    spec = {f"lora.{k}": v for k, v in lora.param_spec(bcfg, t.lora_rank, t.lora_targets).items()}

    def dense(name, d_in, d_out, scale=1.0):
        spec[f"{name}.w"] = ((d_in, d_out), scale / math.sqrt(d_in), "normal")
        spec[f"{name}.b"] = ((d_out,), 0.0, "const")

    if t.visual == "conv":
        c_in = 3
        for i, c in enumerate(t.conv_channels):  # He-normal 3x3 convs (GELU); pixels centred (std ~0.29)
            spec[f"visual.conv{i}.w"] = ((3, 3, c_in, c), (4.0 if i == 0 else 1.4) / math.sqrt(9 * c_in), "normal")
            spec[f"visual.conv{i}.b"] = ((c,), 0.0, "const")
            c_in = c
        dense("visual.proj", c_in, d)
    else:
        dense("visual.patch", p * p * 3, VISUAL_WIDTH, 4.0)  # pixels centred to [-0.5, 0.5] (std ~0.29)
        dense("visual.proj", VISUAL_WIDTH, d)
    dense("pose.l0", 2, d)
    dense("pose.l1", d, d)
    spec["pred_tokens"] = ((n, d), bcfg.initializer_range, "normal")
    dense("head.l0", d, d)
    dense("head.l1", d, 2, HEAD_FINAL_SCALE)
    return spec


def _init_train(key, m: Arch) -> dict:
    return nn.draw_params(key, train_param_spec(m))


_init_train_jit = jax.jit(_init_train, static_argnums=1)


def init(key, m: Arch, *, frozen: dict | None = None) -> dict:
    """``{"frozen": backbone, "train": trainable}``. ``frozen`` reuses an already loaded backbone. The two
    parts are drawn from ``key_for(key, "frozen")`` and ``key_for(key, "train")`` (``ctjax.pytree``), each
    leaf of a part from its path in it (``nn.draw_params``)."""
    k_backbone, k_train = pytree.key_for(key, "frozen"), pytree.key_for(key, "train")
    if frozen is None:
        frozen = backbone_mod.load(m.backbone, k_backbone)
    else:
        pytree.unflatten_params(pytree.flatten_params(frozen), bert.param_shapes(m.backbone.config))  # shape check, names keys
    return {"frozen": frozen, "train": init_train(k_train, m)}


# ------------------------------------------------------------------------------------------ validation
def _concrete(x):
    """A NumPy view of ``x`` when it is a concrete value, None under tracing."""
    if x is None:
        return None
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def check_inputs(m: Arch, image, input_ids, text_mask, goal_xy, has_text, has_pose):
    """VL-Tracer's input validator: the checks of ``apply`` on its already filled-in arguments (the form
    ``forward`` takes), also run by ``ctjax.deploy.inference.check_inputs``: shapes and dtypes always,
    values where the arrays are concrete; ``image`` None skips the image. Raises ValueError naming the
    field."""
    s, lt = m.image_size, m.cfg.max_text_len
    if image is not None:
        if image.ndim != 4 or tuple(image.shape[1:]) != (s, s, 3):
            raise ValueError(f"tracer.apply: image must be [B, {s}, {s}, 3] (HWC, the tracer's input size: "
                             f"tracer.image_size, 0 = data.image_size), got {tuple(image.shape)}")
        if not jnp.issubdtype(image.dtype, jnp.floating):
            raise ValueError(f"tracer.apply: image must be float in [0, 1], got dtype {image.dtype} (divide uint8 by 255)")
    b = image.shape[0] if image is not None else input_ids.shape[0]
    if tuple(input_ids.shape) != (b, lt) or tuple(text_mask.shape) != (b, lt):
        raise ValueError(
            f"tracer.apply: input_ids and text_mask must be [B, tracer.max_text_len] = {(b, lt)}, got "
            f"{tuple(input_ids.shape)} and {tuple(text_mask.shape)} (use ctjax.training.stage1.tokenize_instructions)"
        )
    if not jnp.issubdtype(input_ids.dtype, jnp.integer):
        raise ValueError(f"tracer.apply: input_ids must be integer token ids, got dtype {input_ids.dtype}")
    if tuple(goal_xy.shape) != (b, 2):
        raise ValueError(f"tracer.apply: goal_xy must be [B, 2] (x=col, y=row in [-1, 1]), got {tuple(goal_xy.shape)}")
    for name, flag in (("has_text", has_text), ("has_pose", has_pose)):
        if tuple(flag.shape) != (b,):
            raise ValueError(f"tracer.apply: {name} must be a bool vector [B] = [{b}], got shape {tuple(flag.shape)}")
    img = _concrete(image)
    if image is not None and img is not None and img.size and (not np.all(np.isfinite(img)) or img.min() < 0.0 or img.max() > 1.0):
        raise ValueError(
            f"tracer.apply: image values must be finite and in [0, 1], got range [{np.nanmin(img)}, {np.nanmax(img)}]"
        )
    ids = _concrete(input_ids)
    if ids is not None and ids.size and (ids.min() < 0 or ids.max() >= m.backbone.config.vocab_size):
        raise ValueError(f"tracer.apply: input_ids must be in [0, {m.backbone.config.vocab_size}) (backbone vocab), got [{ids.min()}, {ids.max()}]")
    g, hp = _concrete(goal_xy), _concrete(has_pose)
    if g is not None and hp is not None:
        gp = g[hp.astype(bool)]
        if gp.size and (not np.all(np.isfinite(gp)) or np.abs(gp).max() > 1.0):
            raise ValueError(
                "tracer.apply: goal_xy must be finite and in [-1, 1] (normalised pixel, u = (x+1)/2*W) where has_pose; "
                f"got {gp[~np.all(np.isfinite(gp) & (np.abs(gp) <= 1.0), axis=-1)][:3].tolist()}"
            )


# ---------------------------------------------------------------------------------------------- apply
def patchify(image_BxHxWx3: Array, p: int) -> Array:
    """[B, S, S, C] -> [B, (S/p)^2, p*p*C], row-major patches, each flattened (row, col, channel)."""
    b, h, w, c = image_BxHxWx3.shape
    x = image_BxHxWx3.reshape(b, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, (h // p) * (w // p), p * p * c)


def visual_tokens(p: dict, t: TracerConfig, image_BxHxWx3: Array) -> Array:
    """[B, S, S, 3] in [0,1] -> X_V [B, T, D]. ``tracer.visual = "patch"``: a p x p stride-p patch conv (as
    patchify + dense, the same linear map and much faster on CPU) to VISUAL_WIDTH channels, GELU, and a 1x1
    conv to D, T = (S/p)^2. ``"conv"``: 3x3 stride-2 convolutions (``tracer.conv_channels``, GELU) and a 1x1
    conv to D, T = (S / 2**len)^2."""
    if t.visual == "conv":  # row-major tokens of the stem's last feature map
        x = image_BxHxWx3 - 0.5
        for i in range(len(t.conv_channels)):
            x = jax.nn.gelu(nn.conv2d(p[f"conv{i}"], x, stride=2))
        b, h, w, c = x.shape
        return nn.dense(p["proj"], x.reshape(b, h * w, c))
    x = patchify(image_BxHxWx3 - 0.5, t.patch_size)
    return nn.dense(p["proj"], jax.nn.gelu(nn.dense(p["patch"], x)))


def apply(
    params: dict,
    m: Arch,
    image: Array,
    input_ids: Array | None = None,
    text_mask: Array | None = None,
    goal_xy: Array | None = None,
    has_text: Array | None = None,
    has_pose: Array | None = None,
) -> Array:
    """T_init [B, N, 2] in [-1, 1] from image [B, S, S, 3] float in [0,1] and the available goal inputs.

    input_ids/text_mask: [B, tracer.max_text_len] from ``ctjax.training.stage1.tokenize_instructions`` (None = no
    language). goal_xy: [B, 2] goal pixel normalised to [-1, 1], x = column, y = row (None = no pose).
    has_text/has_pose: bool [B] per-sample availability (default: True where the input was given).
    """
    image = jnp.asarray(image)
    if image.ndim != 4:
        s = m.image_size
        raise ValueError(f"tracer.apply: image must be [B, {s}, {s}, 3] (HWC, float in [0, 1]), got shape {tuple(image.shape)}")
    b, lt = image.shape[0], m.cfg.max_text_len
    if input_ids is None:
        input_ids = jnp.zeros((b, lt), jnp.int32)
        text_mask = jnp.zeros((b, lt), bool)
        has_text = jnp.zeros((b,), bool) if has_text is None else has_text
    if text_mask is None:
        raise ValueError("tracer.apply: text_mask [B, tracer.max_text_len] is required with input_ids")
    if goal_xy is None:
        goal_xy = jnp.zeros((b, 2), jnp.float32)
        has_pose = jnp.zeros((b,), bool) if has_pose is None else has_pose
    has_text = jnp.ones((b,), bool) if has_text is None else has_text
    has_pose = jnp.ones((b,), bool) if has_pose is None else has_pose
    input_ids, text_mask, goal_xy = jnp.asarray(input_ids), jnp.asarray(text_mask), jnp.asarray(goal_xy)
    has_text, has_pose = jnp.asarray(has_text).astype(bool), jnp.asarray(has_pose).astype(bool)
    check_inputs(m, image, input_ids, text_mask, goal_xy, has_text, has_pose)
    return forward_jit(params, m, image.astype(jnp.float32), input_ids.astype(jnp.int32),
                       text_mask.astype(bool), goal_xy.astype(jnp.float32), has_text, has_pose)


def forward(params, m: Arch, image, input_ids, text_mask, goal_xy, has_text, has_pose):
    """T_init [B, N, 2] from every input given explicitly (no defaults, no checks: see ``apply``, which
    fills the absent ones in, and ``check_inputs``); traceable, for callers that jit or grad through it.
    Image float32, input_ids int32, masks bool."""
    frozen, tp, t, bcfg = params["frozen"], params["train"], m.cfg, m.backbone.config
    b, n = image.shape[0], m.num_waypoints
    x_v = visual_tokens(tp["visual"], t, image)
    x_l = bert.word_embeddings(frozen, input_ids)
    safe_goal = jnp.where(has_pose[:, None], goal_xy, 0.0)  # an absent pose (even NaN) contributes nothing
    x_p = nn.mlp(tp["pose"], safe_goal)[:, None, :]
    q = jnp.broadcast_to(tp["pred_tokens"][None], (b, n, bcfg.hidden))
    x = jnp.concatenate([x_v, x_l, x_p, q], axis=1)
    mask = jnp.concatenate(
        [
            jnp.ones((b, x_v.shape[1]), bool),
            text_mask & has_text[:, None],
            has_pose[:, None],
            jnp.ones((b, n), bool),
        ],
        axis=1,
    )
    h = bert.bert_apply(
        frozen, bcfg, None, mask, inputs_embeds=x, position_ids=jnp.asarray(position_ids(m)), lora=tp["lora"],
        lora_scale=lora.scale(t.lora_rank, t.lora_alpha),
    )
    h_pred = h[:, sequence_layout(m)["pred"]]
    r = jnp.tanh(nn.mlp(tp["head"], h_pred))
    if t.goal_prior == "straight":
        return add_to_prior(goal_prior(m, goal_xy, has_pose), r)
    return r


def goal_prior(m: Arch, goal_xy: Array, has_pose: Array) -> Array:
    """S [B, N, 2] of ``tracer.goal_prior = "straight"``: the straight line (``conventions.straight_line``)
    from the start (bottom centre pixel of the tracer's input image) to the goal where ``has_pose``, 0
    elsewhere. A goal on the image border (|x| = 1, which the API admits) aims at the outermost pixel
    centre (|x| = 1 - 1/S) instead, so |S| < 1 and the residual can move every waypoint."""
    edge = 1.0 - 1.0 / m.image_size
    safe_goal = jnp.clip(jnp.where(has_pose[:, None], goal_xy, 0.0), -edge, edge)
    line = conventions.straight_line(safe_goal, m.num_waypoints, m.image_size)
    return jnp.where(has_pose[:, None, None], line, 0.0)


def add_to_prior(prior: Array, r: Array) -> Array:
    """``S + r (1 - S^2) / (1 + S r)`` = ``(S + r) / (1 + S r)`` = ``tanh(atanh(S) + atanh(r))``: the
    residual r added to the prior S in tanh space. For |S| < 1 and |r| <= 1 the denominator is > 0 and
    the value lies in [-1, 1] in exact arithmetic; it is exactly S at r = 0 and exactly r at S = 0. The
    final clip can act only on float rounding next to +-1 (one ulp), never on a trace out of range."""
    return jnp.clip(prior + r * (1.0 - prior * prior) / (1.0 + prior * r), -1.0, 1.0)


# ``forward`` jitted (the Arch static): eager calls of ``apply`` run one compiled program per input
# shape; inside a caller's jit it inlines.
forward_jit = jax.jit(forward, static_argnums=1)


def modality_dropout(key, has_text: Array, has_pose: Array, p_drop: float) -> tuple[Array, Array]:
    """Training-time modality dropout: language and pose each dropped independently with prob p_drop."""
    k_t, k_p = jax.random.split(key)
    keep_t = jax.random.uniform(k_t, has_text.shape) >= p_drop
    keep_p = jax.random.uniform(k_p, has_pose.shape) >= p_drop
    return has_text & keep_t, has_pose & keep_p


# ----------------------------------------------------------------------------------------------- loss
def loss_vl(pred: Array, target: Array, lambda_smooth: float) -> Array:
    """L_VL of the paper, averaged over the batch:

    (1/N) sum_t ||w_t - w_t^gt||^2 + lambda_smooth (1/(N-1)) sum_t ||w_{t+1} - w_t||^2   (on predictions).
    """
    if pred.shape != target.shape or pred.ndim < 2 or pred.shape[-1] != 2 or pred.shape[-2] < 2:
        raise ValueError(
            f"loss_vl: pred and target must both be [..., N, 2] with N >= 2, got {tuple(pred.shape)} and {tuple(target.shape)}"
        )
    mse = jnp.mean(jnp.sum(jnp.square(pred - target), axis=-1), axis=-1)
    smooth = jnp.mean(jnp.sum(jnp.square(jnp.diff(pred, axis=-2)), axis=-1), axis=-1)
    return jnp.mean(mse + lambda_smooth * smooth)
