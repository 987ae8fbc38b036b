"""Each lambda of [loss] is the effective weight of its term: L_CE = sum_i lambda_i * term_i with the cost
map unscaled, checked against a NumPy/SciPy restatement of every term (an independent oracle), and the
weighted terms are reported. The removed loss.cost_scale (which silently rescaled two of the weights) is
refused with the equivalent weights."""

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_tiny_cfg
from scipy import ndimage

from ctjax.training import losses
from ctjax.config import ConfigError, from_dict, to_dict

B, N, S = 5, 8, 16


def _inputs(seed=0):
    rng = np.random.default_rng(seed)
    out = {"trace": rng.uniform(-1, 1, (B, N, 2)).astype(np.float32),
           "cost_map": rng.uniform(0, 2, (B, S, S)).astype(np.float32),
           "alpha": rng.uniform(0.2, 3, (B,)).astype(np.float32)}
    ref = rng.uniform(-1, 1, (B, N, 2)).astype(np.float32)
    cost = rng.uniform(0, 2, (B, S, S)).astype(np.float32)  # the labeler's range [0, C_obs + beta]
    return out, ref, cost


def _oracle_terms(out, ref, cost):
    w = out["trace"].astype(np.float64)
    trace = np.mean(np.sum((w - ref) ** 2, -1), -1)
    trav = np.mean((out["cost_map"].astype(np.float64) - cost) ** 2, axis=(1, 2))
    u, v = (w[..., 0] + 1) / 2 * S, (w[..., 1] + 1) / 2 * S
    sampled = np.stack([ndimage.map_coordinates(cost[b].astype(np.float64), [v[b] - 0.5, u[b] - 0.5], order=1,
                                                mode="nearest") for b in range(B)])
    c = sampled.mean(-1)
    d2 = w[:, 2:] - 2 * w[:, 1:-1] + w[:, :-2]
    smooth = np.mean(np.sum(d2 ** 2, -1), -1)
    return trace.mean(), trav.mean(), c, smooth.mean()


@pytest.mark.parametrize("lam", [(1.0, 1.0, 1.0, 0.05), (0.3, 1e-4, 0.01, 2.0), (2.0, 0.0, 5.0, 0.0)])
def test_each_lambda_is_the_effective_weight_of_its_term(lam):
    out, ref, cost = _inputs()
    w = losses.LossWeights(*(jnp.float32(x) for x in lam))
    total, terms = losses.ce_adapter_loss({k: jnp.asarray(v) for k, v in out.items()}, jnp.asarray(ref),
                                          jnp.asarray(cost), w, form="paper")
    trace, trav, c, smooth = _oracle_terms(out, ref, cost)
    cost_w = np.mean(out["alpha"] * c)  # the literal alpha_e * L_cost
    want = {"w_trace": lam[0] * trace, "w_trav": lam[1] * trav, "w_cost": lam[2] * cost_w, "w_smooth": lam[3] * smooth}
    # float32 sums of O(1) terms over a few hundred elements: relative error ~1e-6; 1e-5 leaves margin
    for k, v in want.items():
        np.testing.assert_allclose(float(terms[k]), v, rtol=1e-5, atol=1e-7, err_msg=k)
    np.testing.assert_allclose(float(total), sum(want.values()), rtol=1e-5)
    np.testing.assert_allclose(float(terms["trav"]), trav, rtol=1e-5)  # unweighted terms are reported too


def test_cost_scale_is_refused_with_the_equivalent_weights():
    raw = to_dict(make_tiny_cfg())
    raw["loss"].update({"cost_scale": 100.0, "trav": 1.0, "cost": 1.0})
    with pytest.raises(ConfigError, match=r"loss\.cost_scale.*loss\.trav = 0\.0001 and loss\.cost = 0\.01"):
        from_dict(raw)
