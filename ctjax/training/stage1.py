"""Stage 1 of the two-stage protocol: train VL-Tracer with L_VL on embodiment-agnostic traces.

``make_train_stage1(cfg) -> train(train_params, frozen_params, opt_state, key, data, num_steps)`` runs
``num_steps`` Adam steps as one ``lax.scan`` inside ``jit``. The dataset is resident on the device and
sampled by index inside the scan (uniform with replacement, one key per step); modality dropout draws
from the same per-step key. Only ``params["train"]`` (LoRA, visual tokenizer, pose MLP, prediction
tokens, head) is differentiated and updated; the frozen backbone enters as an argument under
``lax.stop_gradient`` and is returned untouched by construction.

Stage-1 data (a dict of arrays, M samples):
    rgb64      u8  [M, S, S, 3]            egocentric image at the tracer's input size (S = tracer.image_size,
                                           0 = data.image_size; the key keeps its name at any S)
    input_ids  i32 [M, tracer.max_text_len] from ``tokenize_instructions``
    text_mask  bool[M, tracer.max_text_len]
    goal_xy    f32 [M, 2]                  goal pixel normalised to [-1, 1] (x = col, y = row)
    target     f32 [M, N, 2]               embodiment-agnostic reference trace in [-1, 1]
    has_text   bool[M]  (optional, default all True)  which samples have an instruction at all
    has_pose   bool[M]  (optional, default all True)  which samples have a goal pixel at all

Stage 2 uses ``predict_tinit`` to store T_init once, and ``tinit_stop_gradient`` when the proposer runs
inside the stage-2 step: no gradient reaches VL-Tracer either way.
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ctjax.config import ExperimentConfig, replace, to_toml
from ctjax.models import backbone, bert, tracer
from ctjax.training import distributed
from ctjax.training import loop as host_loop
from ctjax.training.optim import adam, make_schedule

Array = jax.Array

REQUIRED_KEYS = ("rgb64", "input_ids", "text_mask", "goal_xy", "target")


# ------------------------------------------------------------------------------------------ tokenizer
def tokenize_instructions(cfg: ExperimentConfig, texts) -> tuple[np.ndarray, np.ndarray]:
    """Instructions -> (input_ids i32 [M, tracer.max_text_len], text_mask bool [M, max_text_len]).

    The backbone's ``tokenizer.json`` (MiniLM's for "random:" backbones); longer texts are truncated by
    the tokenizer (special tokens kept).
    """
    bb = backbone.resolve(cfg.tracer.backbone)
    ids, mask = bert.tokenize(texts, backbone.tokenizer_dir(bb), cfg.tracer.max_text_len)
    vocab = bb.config.vocab_size
    if ids.size and ids.max() >= vocab:
        raise ValueError(
            f"tokenize_instructions: token id {int(ids.max())} >= backbone vocab_size {vocab} "
            f"(tracer.backbone={cfg.tracer.backbone!r}); use a backbone whose vocab matches its tokenizer"
        )
    return ids, mask


# ------------------------------------------------------------------------------------------ optimizer
def make_optimizer(cfg: ExperimentConfig):
    """Adam with the moments, clipping and weight decay of ``[optim]``; the lr is ``tracer.lr``."""
    o = cfg.optim
    return adam(o.b1, o.b2, o.eps, clip_norm=o.clip_norm or None, weight_decay=o.weight_decay)


def init_opt_state(cfg: ExperimentConfig, train_params: dict):
    return make_optimizer(cfg).init(train_params)


def init_state(cfg: ExperimentConfig, key) -> tuple[dict, host_loop.TrainState]:
    """``(frozen backbone, TrainState)`` of a run from its seed's key: VL-Tracer's init (``tracer.init``),
    the trainable tree as the state's params, its stream key by ``loop.new_state`` (the rule of stage 2)."""
    params = tracer.init(key, tracer.arch(cfg.tracer, cfg.data))
    return params["frozen"], host_loop.new_state(params["train"], init_opt_state(cfg, params["train"]), key)


def ckpt_tree(state: host_loop.TrainState) -> dict:
    """What a stage-1 checkpoint holds: ``{"train", "opt", "step"}`` (the stream key is the seed's)."""
    return {"train": state.params, "opt": state.opt_state, "step": state.step}


def _pair(out):
    """``(train_params, opt_state, losses)`` as ``loop.make_runner``'s ``(carry, metrics)``."""
    return (out[0], out[1]), out[2]


# -------------------------------------------------------------------------------------------- data
def _n(data) -> int:
    return int(data["rgb64"].shape[0])


@jax.jit
def _data_stats(data):
    has_pose = data["has_pose"]
    t = data["target"]
    g = jnp.where(has_pose[:, None], data["goal_xy"], 0.0)
    return {
        "target_finite": jnp.all(jnp.isfinite(t)),
        "target_absmax": jnp.max(jnp.abs(jnp.where(jnp.isfinite(t), t, 0.0))) if t.size else jnp.float32(0),
        "goal_finite": jnp.all(jnp.isfinite(g)),
        "goal_absmax": jnp.max(jnp.abs(jnp.where(jnp.isfinite(g), g, 0.0))) if g.size else jnp.float32(0),
        "ids_min": jnp.min(data["input_ids"]) if data["input_ids"].size else jnp.int32(0),
        "ids_max": jnp.max(data["input_ids"]) if data["input_ids"].size else jnp.int32(0),
    }


def prepare_data(cfg: ExperimentConfig, data: dict, *, check_values: bool = True, pad_to: int | None = None) -> dict:
    """Validate stage-1 data (shapes, dtypes, and values: traces finite and in [-1, 1], goals in [-1, 1]
    where present, token ids in the vocab) and return it as device arrays with has_text/has_pose filled.
    Value checks are reductions on the device (no host copy of the images).

    ``pad_to``: repeat the first row up to this many rows and record the real count in ``num`` (batches
    are drawn from the first ``num`` rows only), so proposers trained on different subsets of a split
    share one compiled program."""
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise ValueError(f"stage-1 data: missing {missing}; expected keys {list(REQUIRED_KEYS)} (+ optional has_text, has_pose)")
    unknown = sorted(set(data) - set(REQUIRED_KEYS) - {"has_text", "has_pose"})
    if unknown:
        raise ValueError(f"stage-1 data: unexpected keys {unknown}")
    s, lt, n = tracer.input_size(cfg.tracer, cfg.data.image_size), cfg.tracer.max_text_len, cfg.data.num_waypoints
    m = _n(data)
    if m == 0:
        raise ValueError("stage-1 data: no samples (rgb64 has M = 0)")
    want = {
        "rgb64": (m, s, s, 3),
        "input_ids": (m, lt),
        "text_mask": (m, lt),
        "goal_xy": (m, 2),
        "target": (m, n, 2),
        "has_text": (m,),
        "has_pose": (m,),
    }
    for k, shape in want.items():
        if k in data and tuple(data[k].shape) != shape:
            raise ValueError(f"stage-1 data: {k} must have shape {shape} (M={m}, S=the tracer's input size, "
                             f"L=tracer.max_text_len, N=data.num_waypoints), got {tuple(data[k].shape)}")
    if data["rgb64"].dtype != np.uint8:
        raise ValueError(f"stage-1 data: rgb64 must be uint8 [M, S, S, 3], got dtype {data['rgb64'].dtype}")
    if not np.issubdtype(data["input_ids"].dtype, np.integer):
        raise ValueError(f"stage-1 data: input_ids must be integer token ids, got dtype {data['input_ids'].dtype}")
    out = {
        "rgb64": jnp.asarray(data["rgb64"]),
        "input_ids": jnp.asarray(data["input_ids"]).astype(jnp.int32),
        "text_mask": jnp.asarray(data["text_mask"]).astype(bool),
        "goal_xy": jnp.asarray(data["goal_xy"]).astype(jnp.float32),
        "target": jnp.asarray(data["target"]).astype(jnp.float32),
        "has_text": jnp.asarray(data.get("has_text", np.ones((m,), bool))).astype(bool),
        "has_pose": jnp.asarray(data.get("has_pose", np.ones((m,), bool))).astype(bool),
    }
    if pad_to is not None:
        if pad_to < m:
            raise ValueError(f"prepare_data: pad_to = {pad_to} is smaller than the {m} samples")
        pad = np.zeros((pad_to - m,), np.int32)
        out = {k: jnp.concatenate([v, v[pad]]) for k, v in out.items()}
        out["num"] = jnp.asarray(m, jnp.int32)
    if check_values:
        st = jax.device_get(_data_stats(out))
        if not st["target_finite"] or st["target_absmax"] > 1.0:
            raise ValueError(f"stage-1 data: target traces must be finite and in [-1, 1]; finite={bool(st['target_finite'])}, "
                             f"max |value| = {float(st['target_absmax'])}")
        if not st["goal_finite"] or st["goal_absmax"] > 1.0:
            raise ValueError(f"stage-1 data: goal_xy must be finite and in [-1, 1] where has_pose; "
                             f"finite={bool(st['goal_finite'])}, max |value| = {float(st['goal_absmax'])}")
        vocab = backbone.resolve(cfg.tracer.backbone).config.vocab_size
        if st["ids_min"] < 0 or st["ids_max"] >= vocab:
            raise ValueError(f"stage-1 data: input_ids must be in [0, {vocab}), got [{st['ids_min']}, {st['ids_max']}]")
    return out


def gather_batch(data: dict, idx: Array) -> dict:
    """Rows ``idx`` of the resident data; the image becomes float32 in [0, 1]."""
    batch = {k: v[idx] for k, v in data.items() if k != "num"}
    batch["rgb64"] = batch["rgb64"].astype(jnp.float32) / 255.0
    return batch


# ------------------------------------------------------------------------------------------- training
def stage1_loss(train_params: dict, frozen_params: dict, cfg: ExperimentConfig, batch: dict, key) -> Array:
    """L_VL on one batch with modality dropout from ``key``; gradients stop at the frozen tree."""
    frozen = jax.lax.stop_gradient(frozen_params)
    has_pose = batch["has_pose"]
    if cfg.tracer.pose_rate < 1.0:  # the goal pose is present on a pose_rate fraction of draws, p_drop on top
        has_pose = has_pose & (jax.random.uniform(jax.random.fold_in(key, 7), has_pose.shape) < cfg.tracer.pose_rate)
    has_text, has_pose = tracer.modality_dropout(key, batch["has_text"], has_pose, cfg.tracer.p_drop)
    pred = tracer.forward(
        {"frozen": frozen, "train": train_params}, tracer.arch(cfg.tracer, cfg.data), batch["rgb64"], batch["input_ids"],
        batch["text_mask"], batch["goal_xy"], has_text, has_pose,
    )
    return tracer.loss_vl(pred, batch["target"], cfg.tracer.lambda_smooth)


def make_train_stage1(cfg: ExperimentConfig, batch_sharding=None):
    """-> ``train(train_params, frozen_params, opt_state, key, data, num_steps, lr=None)``
    returning ``(train_params, opt_state, losses [num_steps])``.

    ``lr`` (default ``tracer.lr``) is a traced argument, scaled per step by ``tracer.schedule`` (constant:
    by exactly 1); ``num_steps`` is static (the scan length), so call it in fixed-size chunks and do host
    work (logging, checkpoints) between them. ``train.raw`` is the jitted function without validation,
    over prepared data (``prepare_data``), for vmapped sweeps; ``train.chunk`` is the host loop's entry
    (``fit``). ``batch_sharding`` (``ndim -> Sharding``, ``distributed.batch_sharding(mesh)``) constrains
    every batch array to be sharded along its batch axis: data parallelism with the same math.
    """
    tracer.arch(cfg.tracer, cfg.data)  # checks the [tracer] section against its backbone
    opt = make_optimizer(cfg)
    bsz = cfg.tracer.batch_size
    if bsz <= 0:
        raise ValueError(f"tracer.batch_size must be > 0, got {bsz}")
    schedule = make_schedule(cfg.tracer.schedule, 1.0, cfg.tracer.steps, cfg.tracer.warmup_steps)

    def one_step(tp, frozen_params, st, step_key, data, lr, step):
        m = data["num"] if "num" in data else data["rgb64"].shape[0]
        k_idx, k_drop = jax.random.split(step_key)
        batch = gather_batch(data, jax.random.randint(k_idx, (bsz,), 0, m))
        if batch_sharding is not None:
            batch = {k: jax.lax.with_sharding_constraint(v, batch_sharding(v.ndim)) for k, v in batch.items()}
        loss, grads = jax.value_and_grad(stage1_loss)(tp, frozen_params, cfg, batch, k_drop)
        tp, st = opt.update(grads, st, tp, lr * schedule(step))
        return tp, st, loss

    @functools.partial(jax.jit, static_argnames="num_steps")
    def raw(train_params, frozen_params, opt_state, key, data, lr, num_steps: int, step0=0):
        def step(carry, xs):
            (tp, st), (k, i) = carry, xs
            tp, st, loss = one_step(tp, frozen_params, st, k, data, lr, i)
            return (tp, st), loss

        xs = (jax.random.split(key, num_steps), step0 + jnp.arange(num_steps, dtype=jnp.int32))
        (tp, st), losses = jax.lax.scan(step, (train_params, opt_state), xs)
        return tp, st, losses

    one = jax.jit(one_step)  # one step of ``raw``'s scan body with that step's key (``split(key, n)[i]``)

    def chunk(train_params, frozen_params, opt_state, key, data, lr, num_steps: int, loop: str = "auto", step0: int = 0):
        """``num_steps`` steps by the runner of ``loop`` (``ctjax.training.loop.make_runner``): ``raw``, or
        on the CPU the same steps (the same per-step keys) as separate jitted calls of ``one``."""
        keys = jax.random.split(key, num_steps)
        runner = host_loop.make_runner(
            loop,
            lambda c, n: _pair(raw(c[0], frozen_params, c[1], key, data, lr, num_steps=n, step0=step0)),
            lambda c, i: _pair(one(c[0], frozen_params, c[1], keys[i], data, lr, jnp.int32(step0 + i))))
        (tp, st), losses = runner((train_params, opt_state), num_steps)
        return tp, st, losses

    def train(train_params, frozen_params, opt_state, key, data, num_steps: int, lr=None):
        if int(num_steps) <= 0:
            raise ValueError(f"train: num_steps must be > 0, got {num_steps}")
        data = prepare_data(cfg, data)
        lr = jnp.asarray(cfg.tracer.lr if lr is None else lr, jnp.float32)
        return raw(train_params, frozen_params, opt_state, key, data, lr, num_steps=int(num_steps))

    train.raw = raw
    train.chunk = chunk
    return train


# ------------------------------------------------------------------------------------------- host loop
_TRAINERS: dict = {}


def trainer_for(cfg: ExperimentConfig, mesh=None):
    """One compiled stage-1 trainer per config (and mesh), shared by the proposers and seeds of a process:
    the seed, name and description enter as keys and labels only."""
    key = (replace(cfg, **{"train.seed": 0, "name": "", "description": ""}), mesh)
    if key not in _TRAINERS:
        _TRAINERS.clear()
        _TRAINERS[key] = make_train_stage1(key[0], None if mesh is None else distributed.batch_sharding(mesh))
    return _TRAINERS[key]


def val_mse(params, cfg: ExperimentConfig, val_np: dict, has_pose: bool) -> float:
    """Mean squared waypoint error of VL-Tracer on ``val_np`` (language given; the goal pose if ``has_pose``)."""
    pred = predict_tinit(params, cfg, val_np, has_text=True, has_pose=has_pose)
    return float(np.mean(np.sum((pred - val_np["target"]) ** 2, -1)))


def fit(cfg: ExperimentConfig, train_np: dict, run_dir, *, val_np: dict | None = None, pad_to: int | None = None,
        resume: bool = True, progress: bool = True, stop_after: int | None = None, rerun=False, mesh=None,
        label: str = "all"):
    """Train VL-Tracer for ``tracer.steps`` steps on ``ctjax.training.loop.fit_loop`` (the loop of stage 2:
    metrics, validation every ``tracer.eval_every`` steps on the language-only ``val_np`` MSE, early stopping
    after ``tracer.early_stop_patience`` evaluations without improvement with the best params in
    ``RUN1/best/``, checkpoints, resume, NaN/Inf checks, progress, rerun logging; ``mesh``: data parallel).

    The state is a ``loop.TrainState`` (the frozen backbone a constant beside it); a chunk's keys come
    from ``loop.draw_key(state.key, first step of the chunk)``, so a resumed run is the uninterrupted one.
    Returns ``(params {"frozen", "train"}, early stopping state, steps taken)``: the last step's params."""
    run_dir = Path(run_dir)
    key = jax.random.key(cfg.train.seed)
    frozen, state = init_state(cfg, key)
    data = prepare_data(cfg, train_np, pad_to=pad_to)
    lr = jnp.asarray(cfg.tracer.lr, jnp.float32)
    place = None
    if mesh is not None:
        frozen, data, lr = distributed.put_replicated((frozen, data, lr), mesh)

        def place(s):  # the start state (fresh or restored) replicated; the stream key stays on the host's device
            tp, opt, step = distributed.put_replicated((s.params, s.opt_state, s.step), mesh)
            return s._replace(params=tp, opt_state=opt, step=step)

    trainer = trainer_for(cfg, mesh)

    def run(state, step, n):
        k = host_loop.draw_key(state.key, step)  # chunk key from (seed, step): resumable
        tp, opt, losses = trainer.chunk(state.params, frozen, state.opt_state, k, data, lr, n, cfg.train.loop,
                                        step0=step)
        return state._replace(params=tp, opt_state=opt, step=jnp.asarray(step + n, jnp.int32)), {"loss": losses}

    t = cfg.tracer
    evaluate = None
    if val_np is not None and t.eval_every:
        evaluate = lambda s: {"trace_mse": val_mse({"frozen": frozen, "train": s.params}, cfg, val_np, False)}  # noqa: E731
    stage = host_loop.Stage(
        name=cfg.name, total=t.steps, run=run, ckpt_every=cfg.train.ckpt_every,
        keep_checkpoints=cfg.train.keep_checkpoints, chunk_steps=cfg.train.chunk_steps, log_every=cfg.train.log_every,
        ckpt_tree=ckpt_tree, ckpt_metadata={"stage": 1, "config": to_toml(cfg)}, place=place,
        from_ckpt=lambda tree: state._replace(params=tree["train"], opt_state=tree["opt"], step=tree["step"]),
        best_tree=lambda s: {"train": s.params}, best_metadata={"stage": 1}, step_of=lambda s: int(s.step),
        evaluate=evaluate,
        eval_every=t.eval_every, early_stop_patience=t.early_stop_patience,
        early_stop_min_delta=cfg.train.early_stop_min_delta, early_stop_metric="trace_mse",
        desc=f"stage 1 (VL-Tracer, {label})")
    state, stopper = host_loop.fit_loop(stage, state, run_dir, resume=resume, progress=progress,
                                        stop_after=stop_after, rerun=rerun)
    return {"frozen": frozen, "train": state.params}, stopper, int(state.step)


# ------------------------------------------------------------------------------------------ inference
def _availability(value, default: bool, m: int) -> np.ndarray:
    if value is None:
        return np.full((m,), default, bool)
    a = np.asarray(value)
    if a.ndim == 0:
        return np.full((m,), bool(a), bool)
    if a.shape != (m,):
        raise ValueError(f"predict_tinit: availability must be a bool or a bool vector [M] = [{m}], got shape {a.shape}")
    return a.astype(bool)


def predict_tinit(params: dict, cfg: ExperimentConfig, data: dict, batch_size: int = 256, *,
                  has_text=None, has_pose=None) -> np.ndarray:
    """Batched VL-Tracer inference -> T_init float32 [M, N, 2] (NumPy), e.g. to store for stage 2.

    ``data``: ``rgb64`` u8 [M, S, S, 3] and optionally ``input_ids``/``text_mask`` and ``goal_xy``.
    Availability (bool or bool [M]): by default from ``data["has_text"]``/``data["has_pose"]`` when
    present, else language wherever ``input_ids`` is given and the pose only when
    ``tracer.use_goal_pose`` (the config's inference default) and ``goal_xy`` is given.
    """
    if "rgb64" not in data:
        raise ValueError("predict_tinit: data needs 'rgb64' u8 [M, S, S, 3]")
    if batch_size <= 0:
        raise ValueError(f"predict_tinit: batch_size must be > 0, got {batch_size}")
    arch = tracer.arch(cfg.tracer, cfg.data)
    m, lt = _n(data), cfg.tracer.max_text_len
    s = arch.image_size
    rgb = np.asarray(data["rgb64"])
    if rgb.dtype != np.uint8 or rgb.shape[1:] != (s, s, 3):
        raise ValueError(f"predict_tinit: rgb64 must be uint8 [M, {s}, {s}, 3], got {rgb.dtype} {rgb.shape}")
    text_given = "input_ids" in data
    pose_given = "goal_xy" in data
    ht = _availability(has_text if has_text is not None else data.get("has_text"), text_given, m)
    hp = _availability(has_pose if has_pose is not None else data.get("has_pose"),
                       pose_given and cfg.tracer.use_goal_pose, m)
    if ht.any() and not text_given:
        raise ValueError("predict_tinit: has_text requested but data has no 'input_ids'/'text_mask'")
    if hp.any() and not pose_given:
        raise ValueError("predict_tinit: has_pose requested but data has no 'goal_xy'")
    ids = np.asarray(data["input_ids"]).astype(np.int32) if text_given else np.zeros((m, lt), np.int32)
    tmask = np.asarray(data["text_mask"]).astype(bool) if text_given else np.zeros((m, lt), bool)
    goal = np.asarray(data["goal_xy"], np.float32) if pose_given else np.zeros((m, 2), np.float32)
    # The public boundary: shapes and values of the goal inputs, once, on the host arrays.
    tracer.check_inputs(arch, None, ids, tmask, goal, ht, hp)

    out = np.zeros((m, cfg.data.num_waypoints, 2), np.float32)
    bs = min(batch_size, m)
    for start in range(0, m, bs):
        sl = np.arange(start, start + bs)
        valid = sl < m
        sl = np.minimum(sl, m - 1)  # pad the last batch by repeating the final row (one compiled shape)
        img = jnp.asarray(rgb[sl]).astype(jnp.float32) / 255.0
        res = tracer.forward_jit(params, arch, img, jnp.asarray(ids[sl]), jnp.asarray(tmask[sl]),
                                  jnp.asarray(goal[sl]), jnp.asarray(ht[sl]), jnp.asarray(hp[sl]))
        out[sl[valid]] = np.asarray(res)[valid]
    return out


def tinit_stop_gradient(params: dict, cfg: ExperimentConfig, *args, **kwargs) -> Array:
    """``tracer.apply`` behind ``lax.stop_gradient``: T_init for a stage-2 step, with no gradient path
    back into VL-Tracer (neither LoRA nor the trainable tokenizers/head nor the backbone)."""
    return jax.lax.stop_gradient(tracer.apply(params, tracer.arch(cfg.tracer, cfg.data), *args, **kwargs))
