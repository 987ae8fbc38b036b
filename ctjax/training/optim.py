"""Hand-written optimizers over pytrees (no Optax).

An optimizer is ``(init, update)``: ``init(params) -> state`` and
``update(grads, state, params, lr) -> (new_params, new_state)``. The state is a NamedTuple with the step
count inside, and the learning rate is an ordinary (traceable) argument, so a sweep can ``vmap`` over it
(STYLE.md habit 3).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp


class AdamState(NamedTuple):
    count: jax.Array  # int32 scalar, number of updates applied
    mu: dict  # first moment
    nu: dict  # second moment


class Optimizer(NamedTuple):
    init: Callable
    update: Callable


def global_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))


def clip_by_global_norm(grads, max_norm):
    """Scale ``grads`` so their global L2 norm is at most ``max_norm`` (no-op when below)."""
    norm = global_norm(grads)
    scale = jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-12))
    return jax.tree_util.tree_map(lambda g: g * scale, grads)


def adam(
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
    *,
    clip_norm: float | None = None,
    weight_decay: float = 0.0,
) -> Optimizer:
    """Adam (Kingma & Ba 2015) with bias correction; optional global-norm clipping and decoupled
    weight decay (AdamW when ``weight_decay > 0``).

    m_t = b1 m + (1-b1) g;  v_t = b2 v + (1-b2) g^2;  p -= lr * (m_t/(1-b1^t)) / (sqrt(v_t/(1-b2^t)) + eps)
    """

    def init(params) -> AdamState:
        zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
        return AdamState(count=jnp.zeros((), jnp.int32), mu=zeros, nu=jax.tree_util.tree_map(jnp.zeros_like, params))

    def update(grads, state: AdamState, params, lr):
        if clip_norm is not None:
            grads = clip_by_global_norm(grads, clip_norm)
        count = state.count + 1
        mu = jax.tree_util.tree_map(lambda m, g: b1 * m + (1 - b1) * g, state.mu, grads)
        nu = jax.tree_util.tree_map(lambda v, g: b2 * v + (1 - b2) * jnp.square(g), state.nu, grads)
        t = count.astype(jnp.float32)
        c1 = 1 - b1**t
        c2 = 1 - b2**t

        def step(p, m, v):
            upd = (m / c1) / (jnp.sqrt(v / c2) + eps)
            if weight_decay:
                upd = upd + weight_decay * p
            return p - lr * upd

        new_params = jax.tree_util.tree_map(step, params, mu, nu)
        return new_params, AdamState(count=count, mu=mu, nu=nu)

    return Optimizer(init, update)


# --------------------------------------------------------------------------------------------- schedules
def constant_schedule(lr):
    return lambda step: jnp.asarray(lr, jnp.float32) * jnp.ones((), jnp.float32)


def warmup_cosine_schedule(peak_lr, total_steps: int, warmup_steps: int = 0, final_fraction: float = 0.0):
    """Linear warm-up to ``peak_lr`` then cosine decay to ``final_fraction * peak_lr``."""

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        warm = jnp.where(warmup_steps > 0, jnp.minimum(1.0, (step + 1) / max(warmup_steps, 1)), 1.0)
        progress = jnp.clip((step - warmup_steps) / max(total_steps - warmup_steps, 1), 0.0, 1.0)
        cos = final_fraction + (1 - final_fraction) * 0.5 * (1 + jnp.cos(jnp.pi * progress))
        return peak_lr * jnp.where(step < warmup_steps, warm, cos)

    return schedule


def make_schedule(kind: str, peak_lr, total_steps: int, warmup_steps: int = 0):
    if kind == "constant":
        return constant_schedule(peak_lr)
    if kind == "cosine":
        return warmup_cosine_schedule(peak_lr, total_steps, warmup_steps)
    raise ValueError(f"optim.schedule: unknown {kind!r}; expected 'constant' or 'cosine'")
