"""CE-Adapter objective (paper, "Training Objective and Data Pipeline") and the bilinear cost sampler.

    L_CE = lambda_trace L_trace + lambda_trav L_trav + lambda_cost L_cost + lambda_smooth L_smooth
    L_trace  = 1/N sum_t ||w_t^e - w_t^*||^2
    L_trav   = 1/|P| sum_p (C_hat_e(p) - C_e(p))^2
    L_cost   = alpha_e * 1/N sum_t C_e(w_t^e)          (C_e(w) by bilinear sampling at normalised w)
    L_smooth = 1/(N-2) sum_t ||(w_{t+2}-w_{t+1}) - (w_{t+1}-w_t)||^2

The literal ``alpha_e * L_cost`` can be minimised by driving alpha_e to 0, which switches the cost term
off. ``sensitivity`` selects the form:
    "paper"        alpha_e * L_cost                           (literal; collapses, see tests)
    "uncertainty"  alpha_e * L_cost - log(alpha_e)            (minimum at alpha_e = 1 / L_cost > 0)
    "normalized"   alpha_e / mean_e'(alpha_e') * L_cost       (mean weight over embodiments fixed at 1)
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


def bilinear_sample(map_HxW: jax.Array, points_Nx2: jax.Array) -> jax.Array:
    """Sample a map at normalised points [-1,1]^2 (x = column, y = row) with bilinear interpolation.

    u = (x+1)/2*W and v = (y+1)/2*H are pixel coordinates with pixel centres at half-integers, so the
    continuous index is (v - 0.5, u - 0.5); outside the centres the edge value is held, i.e. equal to
    ``scipy.ndimage.map_coordinates(map, [v-0.5, u-0.5], order=1, mode='nearest')``. Returns [N].
    """
    h, w = map_HxW.shape
    u = (points_Nx2[..., 0] + 1.0) * 0.5 * w
    v = (points_Nx2[..., 1] + 1.0) * 0.5 * h
    r = jnp.clip(v - 0.5, 0.0, h - 1.0)
    c = jnp.clip(u - 0.5, 0.0, w - 1.0)
    r0 = jnp.floor(r)
    c0 = jnp.floor(c)
    fr = r - r0
    fc = c - c0
    r0 = r0.astype(jnp.int32)
    c0 = c0.astype(jnp.int32)
    r1 = jnp.minimum(r0 + 1, h - 1)
    c1 = jnp.minimum(c0 + 1, w - 1)
    m00 = map_HxW[r0, c0]
    m01 = map_HxW[r0, c1]
    m10 = map_HxW[r1, c0]
    m11 = map_HxW[r1, c1]
    return (1 - fr) * ((1 - fc) * m00 + fc * m01) + fr * ((1 - fc) * m10 + fc * m11)


def trace_loss(pred_Nx2, target_Nx2):
    return jnp.mean(jnp.sum(jnp.square(pred_Nx2 - target_Nx2), axis=-1), axis=-1)


def trav_loss(cost_hat_HxW, cost_HxW):
    return jnp.mean(jnp.square(cost_hat_HxW - cost_HxW), axis=(-2, -1))


def cost_term(cost_HxW, pred_Nx2):
    """1/N sum_t C_e(w_t^e), before the alpha_e weight."""
    return jnp.mean(bilinear_sample(cost_HxW, pred_Nx2), axis=-1)


def smooth_loss(pred_Nx2):
    d2 = pred_Nx2[..., 2:, :] - 2 * pred_Nx2[..., 1:-1, :] + pred_Nx2[..., :-2, :]
    return jnp.mean(jnp.sum(jnp.square(d2), axis=-1), axis=-1)


def weighted_cost(alpha, cost_value, form: str, alpha_mean=None):
    if form == "paper":
        return alpha * cost_value
    if form == "uncertainty":
        return alpha * cost_value - jnp.log(alpha + 1e-8)
    if form == "normalized":
        return alpha / (alpha_mean + 1e-8) * cost_value
    raise ValueError(f"loss.sensitivity: unknown {form!r}; expected 'paper', 'uncertainty' or 'normalized'")


class LossWeights(NamedTuple):
    trace: jax.Array
    trav: jax.Array
    cost: jax.Array
    smooth: jax.Array


def ce_adapter_loss(out: dict, target_trace, target_cost, weights: LossWeights, *, form: str,
                    alpha_mean=None) -> tuple[jax.Array, dict]:
    """Batched L_CE; ``out`` is ``adapter.apply``'s output ([B,...]), targets [B,N,2] and [B,H,W].

    The cost map enters L_trav and L_cost as it is (no rescaling), so each lambda of ``weights`` is the
    term's effective weight. Returns the scalar loss and the per-term batch means (``cost`` is the
    unweighted mean cost of the refined waypoints; ``cost_weighted`` the alpha-weighted term that enters
    the loss) and the weighted terms ``w_trace``, ``w_trav``, ``w_cost``, ``w_smooth`` (lambda x term),
    whose sum is the loss.
    """
    c = target_cost
    l_trace = trace_loss(out["trace"], target_trace)
    l_trav = trav_loss(out["cost_map"], c)
    cost_value = jax.vmap(cost_term)(c, out["trace"])
    l_cost = weighted_cost(out["alpha"], cost_value, form, alpha_mean)
    l_smooth = smooth_loss(out["trace"])
    terms = {
        "trace": jnp.mean(l_trace),
        "trav": jnp.mean(l_trav),
        "cost": jnp.mean(cost_value),
        "cost_weighted": jnp.mean(l_cost),
        "smooth": jnp.mean(l_smooth),
        "alpha": jnp.mean(out["alpha"]),
    }
    terms["w_trace"] = weights.trace * terms["trace"]
    terms["w_trav"] = weights.trav * terms["trav"]
    terms["w_cost"] = weights.cost * terms["cost_weighted"]
    terms["w_smooth"] = weights.smooth * terms["smooth"]
    total = terms["w_trace"] + terms["w_trav"] + terms["w_cost"] + terms["w_smooth"]
    return total, terms


def vl_loss(pred_Nx2, target_Nx2, lambda_smooth: float = 0.01):
    """L_VL = 1/N sum ||w_hat - w_gt||^2 + lambda_smooth 1/(N-1) sum ||w_{t+1} - w_t||^2."""
    mse = jnp.mean(jnp.sum(jnp.square(pred_Nx2 - target_Nx2), axis=-1), axis=-1)
    d1 = pred_Nx2[..., 1:, :] - pred_Nx2[..., :-1, :]
    return mse + lambda_smooth * jnp.mean(jnp.sum(jnp.square(d1), axis=-1), axis=-1)
