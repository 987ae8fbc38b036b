"""The full CrossTracer inference function: proposer (VL-Tracer or straight line) then CE-Adapter.

    T_init = F_prop(I, G)                       VL-Tracer (``ctjax.models.tracer``) or the straight-line proposer
    T_e    = T_init + Delta T_e                 CE-Adapter (``ctjax.models.adapter``), one embodiment per row

``make_infer_fn(model)`` returns a pure function of arrays only (the weights are closed over), the one
``predict`` jits, ``ctjax.deploy.export`` exports to StableHLO and ``ctjax.deploy.export_onnx`` converts to ONNX:

    infer(images_BxSxSx3 f32 [0,1], input_ids_BxL i32, text_mask_BxL bool, goal_xy_Bx2 f32 [-1,1],
          has_text_B bool, has_pose_B bool, embodiments_B i32) -> {"trace": [B,N,2], "t_init": [B,N,2]}

Its halves ``propose`` (T_init per image) and ``refine`` (T_e per row) are also jitted apart
(``make_stage_fns``), for the server, which runs the proposer once per image however many embodiments
a request asks for.

The host side (``prepare_rows``, ``predict``) resizes uint8 images of any size to the model size with
``cv2.INTER_AREA``, tokenizes instructions with the backbone's tokenizer and converts pixels: a goal pixel
``(u, v)`` of a W x H image ([x, y] = [col, row], pixel centres at half-integers) becomes
``x = 2u/W - 1, y = 2v/H - 1``, and traces come back as ``u = (x+1)/2*W, v = (y+1)/2*H`` in the frame of
the original image (docs/architecture.md, "Conventions").

Model size (``image_size(model)``): the images go in at VL-Tracer's input size (``tracer.image_size``, 0 =
``data.image_size``; ``data.image_size`` for the straight-line proposer). Where that is larger than
``data.image_size``, CE-Adapter reads the ``cv2.INTER_AREA`` copy at ``data.image_size`` that
``nn.area_downsample_u8`` makes inside the function, the uint8 values of the dataset's training copy of a rendered
image (``rgb64``).

Straight-line proposer (``proposer = "straight"``, for models trained without VL-Tracer): T_init is the
N evenly spaced points from the start pixel (bottom centre, ``u = W/2, v = H - 1/2``) to the goal pixel,
both included. Without a goal (``has_pose`` false) it aims at the image centre (0, 0); the host-side
entry points require a goal for this proposer.
"""

from __future__ import annotations

import functools
import threading
import weakref
from collections.abc import Callable, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from ctjax import conventions
from ctjax import embodiments as emb_table
from ctjax.models import adapter, backbone, bert, nn, tracer

INPUT_NAMES = ("images", "input_ids", "text_mask", "goal_xy", "has_text", "has_pose", "embodiments")
OUTPUT_NAMES = ("trace", "t_init")


# ------------------------------------------------------------------------------------------ the function
def check_inputs(model, images, input_ids, text_mask, goal_xy, has_text, has_pose, embodiments) -> None:
    """Shapes and dtypes (always) and values (where concrete) of the inference inputs; ValueError names
    the field and the expected form. The function's own part is the joint form (every input's batch from
    ``images``, the model size); each model's values are checked by the model's own validator:
    ``tracer.check_inputs`` (token ids in the vocabulary, goals in [-1, 1] where ``has_pose``) and
    ``adapter.check_inputs`` (images finite, embodiment ids in the table)."""
    s, lt = image_size(model), text_len(model)
    if images.ndim != 4 or tuple(images.shape[1:]) != (s, s, 3):
        raise ValueError(f"images: expected float32 [B, {s}, {s}, 3] (HWC, in [0, 1], the model size), got shape "
                         f"{tuple(images.shape)}")
    if not jnp.issubdtype(images.dtype, jnp.floating):
        raise ValueError(f"images: expected float in [0, 1], got dtype {images.dtype} (divide uint8 by 255)")
    b = images.shape[0]
    want = {
        "input_ids": ((b, lt), "integer token ids"),
        "text_mask": ((b, lt), "bool"),
        "goal_xy": ((b, 2), "float32 normalised [x, y] in [-1, 1]"),
        "has_text": ((b,), "bool"),
        "has_pose": ((b,), "bool"),
        "embodiments": ((b,), "integer embodiment ids"),
    }
    got = dict(input_ids=input_ids, text_mask=text_mask, goal_xy=goal_xy, has_text=has_text, has_pose=has_pose,
               embodiments=embodiments)
    for name, (shape, form) in want.items():
        x = got[name]
        if tuple(x.shape) != tuple(shape):
            raise ValueError(f"{name}: expected {form} of shape {list(shape)} (B from images), got {tuple(x.shape)}")
    for name in ("input_ids", "embodiments"):
        if not jnp.issubdtype(got[name].dtype, jnp.integer):
            raise ValueError(f"{name}: expected integer dtype, got {got[name].dtype}")
    adapter.check_inputs(model.adapter_arch, images, None, embodiments, image_size=s)
    if model.proposer == "vl_tracer":
        tracer.check_inputs(model.tracer_arch, None, input_ids, text_mask, goal_xy, has_text, has_pose)
    im = _concrete(images)
    if im is not None and im.size and (im.min() < 0.0 or im.max() > 1.0):
        raise ValueError("images: values must be finite and in [0, 1]")


def _concrete(x):
    if isinstance(x, jax.core.Tracer):
        return None
    return np.asarray(x)


def text_len(model) -> int:
    return model.cfg.tracer.max_text_len


def image_size(model) -> int:
    """The side of the model's input images: VL-Tracer's input size (``tracer.image_size``, 0 =
    ``data.image_size``), ``data.image_size`` for the straight-line proposer."""
    return model.tracer_arch.image_size if model.proposer == "vl_tracer" else model.cfg.data.image_size


def adapter_images(model, images):
    """CE-Adapter's input at ``data.image_size`` from images at the model size (the same array where the
    sizes agree; else the training copy's INTER_AREA resampling, ``nn.area_downsample_u8``)."""
    s = model.cfg.data.image_size
    return images if images.shape[1] == s else nn.area_downsample_u8(images, s)


def adapter_rows(model, images, t_init, embodiments, *, gather_free: bool = False) -> dict:
    """CE-Adapter over rows (one embodiment id per row) -> trace/delta [B,N,2], cost_map [B,S,S], alpha [B].

    ``gather_free`` selects the robot embedding by a one-hot product instead of an indexed gather (the
    same numbers: one term is 1 * z_e, the rest exact zeros), for converters whose gather lowering
    mishandles a dynamic batch (jax2onnx)."""
    params, m = model.adapter_params, model.adapter_arch
    embodiments = jnp.asarray(embodiments).astype(jnp.int32)
    if not gather_free:
        fn = lambda im, t, e: adapter.apply_one(params, m, im, t, e)  # noqa: E731
        return jax.vmap(fn)(images, t_init, embodiments)
    table = params["robot_emb"]
    idx = jnp.zeros_like(embodiments) if m.cfg.embodiment_agnostic else embodiments
    onehot_BxE = (idx[:, None] == jnp.arange(table.shape[0])[None, :]).astype(table.dtype)
    z_BxD = jnp.einsum("be,ed->bd", onehot_BxE, table)

    def fn(im, t, z_D):
        return adapter.apply_one({**params, "robot_emb": z_D[None]}, m, im, t, 0)

    return jax.vmap(fn)(images, t_init, z_BxD)


def propose(model, images, input_ids, text_mask, goal_xy, has_text, has_pose):
    """T_init [B, N, 2] of the model's proposer (VL-Tracer or straight line), clipped to [-1, 1]."""
    cfg = model.cfg
    images = jnp.asarray(images, jnp.float32)
    has_text, has_pose = jnp.asarray(has_text, bool), jnp.asarray(has_pose, bool)
    goal_xy = jnp.asarray(goal_xy, jnp.float32)
    if model.proposer == "vl_tracer":
        t_init = tracer.apply(model.tracer_params, model.tracer_arch, images, jnp.asarray(input_ids), jnp.asarray(text_mask, bool),
                              goal_xy, has_text, has_pose)
    else:
        t_init = conventions.straight_line(goal_xy, cfg.data.num_waypoints, cfg.data.image_size, has_pose)
    return jnp.clip(t_init, -1.0, 1.0)


def refine(model, images, t_init, embodiments, *, gather_free: bool = False):
    """T_e [B, N, 2]: CE-Adapter on (image, T_init, embodiment) rows (T_init itself without the adapter)."""
    if not model.cfg.use_adapter:  # ablation "without CE-Adapter": the proposer's trace is the output
        return jnp.asarray(t_init, jnp.float32)
    images = adapter_images(model, jnp.asarray(images, jnp.float32))
    return adapter_rows(model, images, t_init, embodiments, gather_free=gather_free)["trace"]


def infer_core(model, images, input_ids, text_mask, goal_xy, has_text, has_pose, embodiments, *,
               gather_free: bool = False) -> dict:
    """Full CrossTracer on arrays (traceable; no host work). See the module docstring for the form."""
    t_init = propose(model, images, input_ids, text_mask, goal_xy, has_text, has_pose)
    return {"trace": refine(model, images, t_init, embodiments, gather_free=gather_free), "t_init": t_init}


def make_infer_fn(model, *, jit: bool = True, gather_free: bool = False) -> Callable[..., dict]:
    """A pure function ``(images, input_ids, text_mask, goal_xy, has_text, has_pose, embodiments) ->
    {"trace", "t_init"}`` with the model's weights closed over (jitted unless ``jit=False``).

    Inputs are checked (shapes at trace time, values when concrete); errors name the field."""

    def infer(images, input_ids, text_mask, goal_xy, has_text, has_pose, embodiments):
        args = [jnp.asarray(a) for a in (images, input_ids, text_mask, goal_xy, has_text, has_pose, embodiments)]
        check_inputs(model, *args)
        return infer_core(model, *args, gather_free=gather_free)

    if not jit:
        return infer
    # Jitted with the weights as arguments (not constants): one compile per (config, proposer, batch
    # size) shared by every model of that config, and no weight copy inside the executable.
    static = (model.cfg, model.proposer, bool(gather_free), model.adapter_arch, model.tracer_arch)
    weights = (model.adapter_params, model.tracer_params)

    def jitted(*args):
        return _infer_jit(static, weights, *args)

    def infer_jit(images, input_ids, text_mask, goal_xy, has_text, has_pose, embodiments):
        args = [np.asarray(a) if not isinstance(a, jax.Array) else a
                for a in (images, input_ids, text_mask, goal_xy, has_text, has_pose, embodiments)]
        check_inputs(model, *args)  # value checks on the host, before the jitted call
        return jitted(*args)

    infer_jit.jitted = jitted
    return infer_jit


class _Weights:
    """What ``infer_core`` reads from a model, rebuilt inside jit from static parts and traced weights."""

    def __init__(self, static, weights):
        self.cfg, self.proposer, _, self.adapter_arch, self.tracer_arch = static
        self.adapter_params, self.tracer_params = weights


@functools.partial(jax.jit, static_argnums=0)
def _infer_jit(static, weights, *args):
    m = _Weights(static, weights)
    check_inputs(m, *args)
    return infer_core(m, *args, gather_free=static[2])


@functools.partial(jax.jit, static_argnums=0)
def _propose_jit(static, weights, *args):
    return propose(_Weights(static, weights), *args)


@functools.partial(jax.jit, static_argnums=0)
def _refine_jit(static, weights, images, t_init, embodiments):
    return refine(_Weights(static, weights), images, t_init, embodiments, gather_free=static[2])


def make_stage_fns(model) -> tuple[Callable, Callable]:
    """The two halves of the inference function, jitted separately (weights as arguments), for callers
    that run the proposer once per image and the CE-Adapter once per (image, embodiment) row:
    ``propose(images, input_ids, text_mask, goal_xy, has_text, has_pose) -> t_init`` and
    ``refine(images, t_init, embodiments) -> trace``. No input checks (use ``prepare_rows``)."""
    static = (model.cfg, model.proposer, False, model.adapter_arch, model.tracer_arch)
    weights = (model.adapter_params, model.tracer_params)
    return (lambda *a: _propose_jit(static, weights, *a)), (lambda *a: _refine_jit(static, weights, *a))


_FN_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_FN_LOCK = threading.Lock()


def cached_infer_fn(model) -> Callable[..., dict]:
    """``make_infer_fn(model)`` memoised per model object (jit caches then live as long as the model)."""
    with _FN_LOCK:
        fn = _FN_CACHE.get(model)
        if fn is None:
            fn = _FN_CACHE[model] = make_infer_fn(model)
        return fn


def input_specs(model, batch) -> list[jax.ShapeDtypeStruct]:
    """ShapeDtypeStructs of the inference inputs for a batch size (an int or a symbolic dimension)."""
    s, lt = image_size(model), text_len(model)
    f32, i32, b_ = jnp.float32, jnp.int32, jnp.bool_
    return [
        jax.ShapeDtypeStruct((batch, s, s, 3), f32),
        jax.ShapeDtypeStruct((batch, lt), i32),
        jax.ShapeDtypeStruct((batch, lt), b_),
        jax.ShapeDtypeStruct((batch, 2), f32),
        jax.ShapeDtypeStruct((batch,), b_),
        jax.ShapeDtypeStruct((batch,), b_),
        jax.ShapeDtypeStruct((batch,), i32),
    ]


# ------------------------------------------------------------------------------------------- host side
def resolve_embodiment(model, e) -> int:
    """An embodiment given by id, ctjax name or NaviTrace name -> its id in the model's table."""
    names = list(model.embodiments)
    if isinstance(e, bool):
        raise ValueError(f"embodiment: expected a name {names} or an id 0..{len(names) - 1}, got {e!r}")
    if isinstance(e, (int, np.integer)):
        if 0 <= int(e) < len(names):
            return int(e)
        raise ValueError(f"embodiment: id {int(e)} out of range 0..{len(names) - 1} ({names})")
    if isinstance(e, str):
        key = e.strip().lower()
        if key.isdigit():
            return resolve_embodiment(model, int(key))
        if key in names:
            return names.index(key)
        navi = {n.lower(): emb_table.EMBODIMENTS[i] for i, n in enumerate(emb_table.NAVITRACE_NAMES)}
        if key in navi and navi[key] in names:
            return names.index(navi[key])
    raise ValueError(f"embodiment: unknown {e!r}; expected one of {names} (or NaviTrace names, or an id 0..{len(names) - 1})")


def preprocess_image(image_uint8, size: int) -> np.ndarray:
    """uint8 HxWx3 RGB (or HxW grey, or HxWx4 RGBA) -> float32 [size, size, 3] in [0, 1] (cv2.INTER_AREA)."""
    im = np.asarray(image_uint8)
    if im.dtype != np.uint8:
        raise ValueError(f"image: expected uint8 HxWx3 RGB, got dtype {im.dtype}")
    if im.ndim == 2:
        im = np.repeat(im[..., None], 3, axis=-1)
    if im.ndim != 3 or im.shape[-1] not in (3, 4) or im.shape[0] < 1 or im.shape[1] < 1:
        raise ValueError(f"image: expected uint8 HxWx3 RGB, got shape {tuple(im.shape)}")
    im = im[..., :3]
    if im.shape[:2] != (size, size):
        im = cv2.resize(np.ascontiguousarray(im), (size, size), interpolation=cv2.INTER_AREA)
    return im.astype(np.float32) / 255.0


def tokenize(model, instructions: Sequence[str | None]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(input_ids i32 [B, L], text_mask bool [B, L], has_text bool [B]); None or "" means no language."""
    lt = text_len(model)
    b = len(instructions)
    ids = np.zeros((b, lt), np.int32)
    mask = np.zeros((b, lt), bool)
    has = np.array([bool(t and t.strip()) for t in instructions], bool)
    for t in instructions:
        if t is not None and not isinstance(t, str):
            raise ValueError(f"instruction: expected a string or null, got {type(t).__name__}")
        if t is not None:
            try:
                t.encode("utf-8")
            except UnicodeEncodeError:  # a lone surrogate (e.g. a non-UTF-8 command-line argument)
                raise ValueError("instruction: not valid UTF-8 text (a lone surrogate or undecodable bytes); "
                                 "expected UTF-8 text") from None
    if model.proposer == "vl_tracer" and has.any():
        texts = [t for t, h in zip(instructions, has) if h]
        with _TOK_LOCK:  # the tokenizers object is configured per call; keep calls apart
            i, m = bert.tokenize(texts, backbone.tokenizer_dir(model.tracer_arch.backbone), lt)
        ids[has], mask[has] = i, m
    return ids, mask, has


_TOK_LOCK = threading.Lock()


def _is_pixel(g) -> bool:
    """True for one [x, y] pair of numbers (as opposed to a list of per-image pixels)."""
    if isinstance(g, np.ndarray):
        return g.shape == (2,)
    return (isinstance(g, (list, tuple)) and len(g) == 2
            and all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) for v in g))


def prepare_rows(model, images_uint8, instructions, goal_px, embodiments) -> tuple[list[np.ndarray], dict]:
    """Host preprocessing: per image a uint8 array of any size, an instruction (or None) and a goal pixel
    (or None) in that image's pixels (one string / one [x, y] applies to every image); every image is
    paired with every embodiment (rows image-major).

    Returns (the seven inference inputs for B*K rows, info with sizes and embodiment ids)."""
    s = image_size(model)
    if isinstance(images_uint8, np.ndarray) and images_uint8.ndim in (2, 3):
        images_uint8 = [images_uint8]
    images = list(images_uint8)
    b = len(images)
    if b == 0:
        raise ValueError("images: expected at least one image")
    if instructions is None or isinstance(instructions, str):
        instructions = [instructions] * b
    instructions = list(instructions)
    if len(instructions) != b:
        raise ValueError(f"instructions: expected {b} (one per image), got {len(instructions)}")
    if goal_px is None:
        goals = [None] * b
    else:
        goals = [goal_px] * b if _is_pixel(goal_px) else list(goal_px)  # one pixel: the same for every image
        if len(goals) != b:
            raise ValueError(f"goal_px: expected one [x, y] pixel (or null) per image ({b}), got {len(goals)}")
    emb_ids = [resolve_embodiment(model, e) for e in (embodiments if embodiments is not None else model.embodiments)]
    if not emb_ids:
        raise ValueError("embodiments: expected at least one embodiment")
    floats, sizes, goal_xy, has_pose = [], [], [], []
    for i, (im, g) in enumerate(zip(images, goals)):
        im = np.asarray(im)
        floats.append(preprocess_image(im, s))
        h, w = im.shape[:2]
        sizes.append((w, h))
        if g is None:
            goal_xy.append(np.zeros(2, np.float32))
            has_pose.append(False)
            continue
        gp = np.asarray(g, np.float64)
        if gp.shape != (2,) or not np.all(np.isfinite(gp)):
            raise ValueError(f"goal_px: expected [x, y] pixels (x = column, y = row), got {g!r}")
        if not (0.0 <= gp[0] <= w and 0.0 <= gp[1] <= h):
            raise ValueError(f"goal_px: {gp.tolist()} lies outside the {w}x{h} image (0 <= x <= {w}, 0 <= y <= {h})")
        goal_xy.append(conventions.px_to_xy(gp, w, h).astype(np.float32))
        has_pose.append(True)
    if model.proposer == "straight" and not all(has_pose):
        raise ValueError("goal_px: required for every image by this model's straight-line proposer (it has no VL-Tracer)")
    ids, mask, has_text = tokenize(model, instructions)
    k = len(emb_ids)
    rep = lambda a: np.repeat(np.asarray(a), k, axis=0)  # noqa: E731
    rows = [
        rep(np.stack(floats)),
        rep(ids),
        rep(mask),
        rep(np.stack(goal_xy).astype(np.float32)),
        rep(has_text),
        rep(np.asarray(has_pose, bool)),
        np.tile(np.asarray(emb_ids, np.int32), b),
    ]
    return rows, {"sizes": sizes, "embodiment_ids": emb_ids, "num_images": b}


def predict(model, images_uint8, instructions=None, goal_px=None, embodiments=None) -> dict:
    """Traces for uint8 images of any size (one array, or a list), one instruction and goal pixel per
    image, and every embodiment of ``embodiments`` (default: all of the model's).

    Returns numpy arrays: ``trace``/``trace_px`` [B, K, N, 2], ``t_init``/``t_init_px`` [B, N, 2] (pixels
    in each original image's frame, [x, y] = [col, row]) and ``embodiments`` (the K names)."""
    rows, info = prepare_rows(model, images_uint8, instructions, goal_px, embodiments)
    out = cached_infer_fn(model)(*rows)
    b, k = info["num_images"], len(info["embodiment_ids"])
    n = model.cfg.data.num_waypoints
    trace = np.asarray(out["trace"]).reshape(b, k, n, 2)
    t_init = np.asarray(out["t_init"]).reshape(b, k, n, 2)[:, 0]
    trace_px = np.stack([conventions.xy_to_px(trace[i], *info["sizes"][i]).astype(np.float32) for i in range(b)])
    t_init_px = np.stack([conventions.xy_to_px(t_init[i], *info["sizes"][i]).astype(np.float32) for i in range(b)])
    return {
        "trace": trace,
        "trace_px": trace_px,
        "t_init": t_init,
        "t_init_px": t_init_px,
        "embodiments": [model.embodiments[i] for i in info["embodiment_ids"]],
        "image_sizes": info["sizes"],
    }
