"""The demo config's CE-Adapter objective must leave the CE-RRT* labels in place.

CE-RRT* puts the last waypoint on the goal, and goals sit in cells of non-zero cost (next to the object
the instruction names). ``L_cost`` pulls waypoints down the cost gradient, ``L_trace`` pulls them back to
the label. If the cost term wins, the refined traces stop short of the goal, and in the closed loop the
robot reaches the end of the trace away from the goal ("trace_end"): that is how the first demo config
(``sensitivity = "uncertainty"``, whose effective weight ``lambda_cost alpha_e`` grows towards
``lambda_cost / mean C`` during training) lowered CrossTracer's success rate below VL-Tracer's.

Oracle: on a cost map that is linear in the image row, bilinear sampling gives exactly
``C(x, y) = 1 - y`` (normalised coordinates, y down), so ``grad C = (0, -1)``. For a cost weight ``k``
that does not depend on the trace, the minimiser of ``L_trace + k * L_cost`` (+ ``L_smooth``, which a
uniform shift leaves unchanged) is the label shifted by ``k / 2`` along +y. Under the
``"normalized"`` form ``k = lambda_cost``; under ``"uncertainty"`` with ``lambda_cost = 1`` ``alpha``
settles at ``1 / mean C``, so ``k = 1 / mean C(w)``, and ``d = 1 / (2 (1 - mean y* - d))`` has no solution
when ``mean y* > 1 - sqrt(2)``: the trace runs down to the bottom of the map.

The trace is a free parameter here (an adapter with enough capacity; the real one is bounded by
``delta_max``), optimised jointly with ``alpha_e`` (one per embodiment) by Adam.
"""

import jax
import jax.numpy as jnp
import numpy as np

from ctjax.training import losses
from ctjax.config import load_config, replace
from ctjax.demo import packaged_config

N, E, S = 8, 4, 64
RAMP = jnp.broadcast_to(2.0 * (1.0 - (jnp.arange(S, dtype=jnp.float32)[:, None] + 0.5) / S), (S, S))  # C = 1 - y
REF = jnp.stack([jnp.zeros(N), jnp.linspace(0.9, 0.0, N)], -1)  # start near the bottom, goal at the centre
PIXEL = 2.0 / S  # one cost-map pixel in normalised units


def _optimise(cfg, steps=4000, lr=0.01):
    """Jointly minimise the configured L_CE over a free trace (one per embodiment) and log alpha_e."""
    w = losses.LossWeights(*(jnp.float32(v) for v in (cfg.loss.trace, cfg.loss.trav, cfg.loss.cost, cfg.loss.smooth)))
    cost = jnp.broadcast_to(RAMP, (E, S, S))
    ref = jnp.broadcast_to(REF, (E, N, 2))

    def loss(p):
        alpha = jnp.exp(p["log_alpha"])
        out = {"trace": p["trace"], "cost_map": jnp.zeros((E, S, S)), "alpha": alpha}
        total, _ = losses.ce_adapter_loss(out, ref, cost, w, form=cfg.loss.sensitivity, alpha_mean=jnp.mean(alpha))
        return total

    p = {"trace": ref, "log_alpha": jnp.zeros(E)}
    m = jax.tree.map(jnp.zeros_like, p)
    v = jax.tree.map(jnp.zeros_like, p)

    def step(i, state):
        p, m, v = state
        g = jax.grad(loss)(p)
        m = jax.tree.map(lambda a, b: 0.9 * a + 0.1 * b, m, g)
        v = jax.tree.map(lambda a, b: 0.999 * a + 0.001 * b * b, v, g)
        t = (i + 1).astype(jnp.float32)
        p = jax.tree.map(lambda x, a, b: x - lr * (a / (1 - 0.9 ** t)) / (jnp.sqrt(b / (1 - 0.999 ** t)) + 1e-8), p, m, v)
        return p, m, v

    p, _, _ = jax.jit(lambda s: jax.lax.fori_loop(0, steps, step, s))((p, m, v))
    return np.asarray(p["trace"] - ref)  # [E, N, 2] displacement from the label


def _demo():
    return load_config(packaged_config("demo.toml"))


def test_normalized_form_shifts_the_label_by_the_closed_form():
    cfg = replace(_demo(), **{"loss.sensitivity": "normalized", "loss.cost": 0.1})
    d = _optimise(cfg)
    k = cfg.loss.cost
    np.testing.assert_allclose(d[..., 0], 0.0, atol=1e-4)
    np.testing.assert_allclose(d[..., 1], k / 2, rtol=0.02)


def test_uncertainty_form_has_no_fixed_point_and_pulls_the_trace_off_the_goal():
    assert float(REF[:, 1].mean()) > 1 - np.sqrt(2)  # the fixed-point equation has no real solution
    cfg = replace(_demo(), **{"loss.sensitivity": "uncertainty", "loss.cost": 1.0})
    d = _optimise(cfg)
    assert d[:, -1, 1].min() > 10 * PIXEL  # the goal waypoint leaves the goal by more than 10 cost-map pixels


def test_demo_config_keeps_the_goal_waypoint_within_half_a_cost_map_pixel():
    d = _optimise(_demo())
    shift = np.linalg.norm(d[:, -1], axis=-1).max()
    assert shift < 0.5 * PIXEL, (f"the demo's L_cost ({_demo().loss.sensitivity}, lambda_cost "
                                 f"{_demo().loss.cost}) moves the goal waypoint by {shift / PIXEL:.2f} px")


def test_the_ramp_is_a_cost_map_the_labeler_can_produce():
    # the ramp spans the labeler's cost range [0, C_obs + beta] (costs.toml's clip) once over the image,
    # so it is no steeper than the labeler's obstacle-proximity band, which spans it over d_max pixels
    from data_pipeline import costmap

    lo, hi = costmap.load_cost_config(None).params.clip
    assert float(RAMP.min()) >= lo and float(RAMP.max()) <= hi + 1e-6 and float(RAMP.max() - RAMP.min()) > 0.9 * (hi - lo)
