"""L_CE terms and the bilinear sampler against scipy, closed forms and finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from ctjax.training import losses


@pytest.mark.parametrize("shape", [(16, 16), (9, 23)])
def test_bilinear_sample_matches_scipy_map_coordinates(shape):
    rng = np.random.default_rng(0)
    h, w = shape
    m = rng.normal(size=shape).astype(np.float32)
    pts = rng.uniform(-1.1, 1.1, size=(200, 2)).astype(np.float32)  # includes points past the edge centres
    u = (pts[:, 0] + 1) / 2 * w
    v = (pts[:, 1] + 1) / 2 * h
    ref = map_coordinates(m.astype(np.float64), [v - 0.5, u - 0.5], order=1, mode="nearest")
    np.testing.assert_allclose(losses.bilinear_sample(jnp.asarray(m), jnp.asarray(pts)), ref, rtol=1e-5, atol=1e-5)


def test_bilinear_sample_hits_pixel_centres_exactly():
    m = jnp.arange(12.0).reshape(3, 4)
    r, c = 2, 1  # pixel centre u = c + 0.5, v = r + 0.5 -> x = 2u/W - 1
    pt = jnp.array([[2 * (c + 0.5) / 4 - 1, 2 * (r + 0.5) / 3 - 1]])
    assert float(losses.bilinear_sample(m, pt)[0]) == pytest.approx(float(m[r, c]), abs=1e-5)


def test_bilinear_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    m = jnp.asarray(rng.normal(size=(12, 12)), jnp.float32)
    pts = jnp.asarray(rng.uniform(-0.8, 0.8, size=(5, 2)), jnp.float32)
    f = lambda p: jnp.sum(losses.bilinear_sample(m, p) ** 2)  # noqa: E731
    g = jax.grad(f)(pts)
    f64 = lambda p: np.sum(map_coordinates(np.asarray(m, np.float64), [(p[:, 1] + 1) / 2 * 12 - 0.5, (p[:, 0] + 1) / 2 * 12 - 0.5], order=1, mode="nearest") ** 2)  # noqa: E731
    eps = 1e-4
    p0 = np.asarray(pts, np.float64)
    fd = np.zeros_like(p0)
    for i in range(p0.shape[0]):
        for j in range(2):
            dp = np.zeros_like(p0)
            dp[i, j] = eps
            fd[i, j] = (f64(p0 + dp) - f64(p0 - dp)) / (2 * eps)
    np.testing.assert_allclose(g, fd, rtol=2e-2, atol=2e-3)


def test_trace_and_smooth_losses_closed_forms():
    t = jnp.stack([jnp.linspace(-1, 1, 8), jnp.zeros(8)], -1)
    assert float(losses.smooth_loss(t)) == pytest.approx(0.0, abs=1e-7)  # a straight line has zero 2nd difference
    bent = t.at[4, 1].set(0.3)  # second differences at t=2,3,4: 0.3, -0.6, 0.3 -> mean of squares over N-2=6
    assert float(losses.smooth_loss(bent)) == pytest.approx((0.09 + 0.36 + 0.09) / 6, rel=1e-5)
    assert float(losses.trace_loss(t + jnp.array([0.1, -0.2]), t)) == pytest.approx(0.05, rel=1e-5)


def test_vl_loss_matches_equation():
    rng = np.random.default_rng(2)
    p, g = rng.uniform(-1, 1, (8, 2)), rng.uniform(-1, 1, (8, 2))
    ref = np.mean(np.sum((p - g) ** 2, -1)) + 0.01 * np.mean(np.sum(np.diff(p, axis=0) ** 2, -1))
    assert float(losses.vl_loss(jnp.asarray(p), jnp.asarray(g), 0.01)) == pytest.approx(ref, rel=1e-5)


def _toy_alpha_training(form: str, steps=300):
    """Learn only alpha = softplus(a) under the weighted cost term with a fixed positive cost."""
    cost = 0.7

    def loss(a):
        alpha = jax.nn.softplus(a)
        return losses.weighted_cost(alpha, cost, form, alpha_mean=alpha)

    a = jnp.asarray(0.5)
    for _ in range(steps):
        a = a - 0.5 * jax.grad(loss)(a)
    return float(jax.nn.softplus(a))


def test_literal_sensitivity_collapses_and_uncertainty_form_does_not():
    alpha_paper = _toy_alpha_training("paper")
    alpha_unc = _toy_alpha_training("uncertainty")
    assert alpha_paper < 0.05  # gradient descent switches the cost term off
    assert alpha_unc == pytest.approx(1 / 0.7, rel=0.05)  # the minimiser of alpha*L - log(alpha)


def test_normalized_sensitivity_keeps_mean_weight_one():
    alphas = jnp.array([0.01, 0.5, 2.0, 9.0])
    w = losses.weighted_cost(alphas, 1.0, "normalized", alpha_mean=jnp.mean(alphas))
    assert float(jnp.mean(w)) == pytest.approx(1.0, rel=1e-5)
    with pytest.raises(ValueError, match="loss.sensitivity"):
        losses.weighted_cost(alphas, 1.0, "bogus")
