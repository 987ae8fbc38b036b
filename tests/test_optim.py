"""Hand-written Adam against the closed-form update."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctjax.training.optim import adam, clip_by_global_norm, global_norm, warmup_cosine_schedule


def _reference_adam(grads_seq, p0, lr, b1=0.9, b2=0.999, eps=1e-8):
    p, m, v = p0.copy(), np.zeros_like(p0), np.zeros_like(p0)
    for t, g in enumerate(grads_seq, start=1):
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        mhat, vhat = m / (1 - b1**t), v / (1 - b2**t)
        p = p - lr * mhat / (np.sqrt(vhat) + eps)
    return p


def test_adam_matches_closed_form_over_several_steps():
    rng = np.random.default_rng(0)
    p0 = rng.normal(size=(3, 4)).astype(np.float64)
    grads = [rng.normal(size=(3, 4)) for _ in range(5)]
    opt = adam()
    params = {"w": jnp.asarray(p0, jnp.float32)}
    state = opt.init(params)
    for g in grads:
        params, state = opt.update({"w": jnp.asarray(g, jnp.float32)}, state, params, 1e-2)
    np.testing.assert_allclose(params["w"], _reference_adam(grads, p0, 1e-2), rtol=1e-5, atol=1e-6)
    assert int(state.count) == 5


def test_first_adam_step_moves_every_coordinate_by_lr():
    # closed form: after one step mhat/sqrt(vhat) = g/|g| = sign(g)
    opt = adam(eps=0.0)
    g = jnp.array([3.0, -0.5, 1e-3])
    params, _ = opt.update({"w": g}, opt.init({"w": jnp.zeros(3)}), {"w": jnp.zeros(3)}, 0.1)
    np.testing.assert_allclose(params["w"], -0.1 * jnp.sign(g), rtol=1e-4)


@pytest.mark.slow
def test_adam_minimises_a_quadratic():
    opt = adam()
    params = {"x": jnp.array([5.0, -3.0])}
    state = opt.init(params)
    grad = jax.grad(lambda p: jnp.sum((p["x"] - jnp.array([1.0, 2.0])) ** 2))
    for _ in range(2000):
        params, state = opt.update(grad(params), state, params, 0.05)
    np.testing.assert_allclose(params["x"], [1.0, 2.0], atol=1e-3)


def test_global_norm_clipping():
    g = {"a": jnp.array([3.0, 4.0]), "b": jnp.array([12.0])}
    assert np.isclose(float(global_norm(g)), 13.0)
    c = clip_by_global_norm(g, 1.0)
    assert np.isclose(float(global_norm(c)), 1.0)
    np.testing.assert_allclose(c["a"], np.array([3.0, 4.0]) / 13.0, rtol=1e-6)
    same = clip_by_global_norm(g, 100.0)
    np.testing.assert_allclose(same["b"], g["b"])


def test_lr_is_traceable_for_vmapped_sweeps():
    opt = adam()
    params = {"w": jnp.ones(2)}
    state = opt.init(params)
    lrs = jnp.array([0.0, 0.1, 0.2])
    new, _ = jax.vmap(lambda lr: opt.update({"w": jnp.ones(2)}, state, params, lr))(lrs)
    np.testing.assert_allclose(new["w"][:, 0], 1.0 - lrs, rtol=1e-5)


def test_warmup_cosine_schedule_endpoints():
    s = warmup_cosine_schedule(1.0, total_steps=110, warmup_steps=10)
    assert np.isclose(float(s(0)), 0.1) and np.isclose(float(s(9)), 1.0)
    assert np.isclose(float(s(10)), 1.0) and np.isclose(float(s(110)), 0.0, atol=1e-6)
