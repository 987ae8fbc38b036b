"""CE-Adapter: FiLM near identity, vmapped embodiments == loop, tanh bound, shapes, input errors."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_tiny_cfg

from ctjax.models import adapter


@pytest.fixture(scope="module")
def setup():
    c = make_tiny_cfg()
    cfg = adapter.arch(c.adapter, c.data)  # the model's own section and what it needs of the data
    params = adapter.init(jax.random.key(0), cfg)
    rng = np.random.default_rng(0)
    images = rng.uniform(0, 1, (3, 32, 32, 3)).astype(np.float32)
    t_init = rng.uniform(-0.9, 0.9, (3, 8, 2)).astype(np.float32)
    return cfg, params, images, t_init


def test_film_is_near_identity_at_init_for_every_embodiment(setup):
    cfg, params, images, _ = setup
    for e in range(4):
        z = adapter.robot_embedding(params, cfg, e)
        with_film = adapter.encode(params, cfg, jnp.asarray(images[0]), z, film=True)
        without = adapter.encode(params, cfg, jnp.asarray(images[0]), z, film=False)
        for a, b in zip(with_film, without):
            scale = float(jnp.max(jnp.abs(b))) + 1e-6
            assert float(jnp.max(jnp.abs(a - b))) / scale < 0.02
    # and FiLM does act once its generator is trained away from zero
    p2 = jax.tree_util.tree_map(lambda x: x, params)
    p2["encoder"]["stage0"]["film"]["gamma"]["b"] = jnp.full_like(p2["encoder"]["stage0"]["film"]["gamma"]["b"], 1.0)
    z = adapter.robot_embedding(p2, cfg, 0)
    a = adapter.encode(p2, cfg, jnp.asarray(images[0]), z, film=True)[0]
    b = adapter.encode(p2, cfg, jnp.asarray(images[0]), z, film=False)[0]
    np.testing.assert_allclose(a, 2.0 * b + (a - 2.0 * b), rtol=1e-6)  # gamma=2 up to the tiny beta
    assert float(jnp.max(jnp.abs(a - 2.0 * b))) < 0.05 * float(jnp.max(jnp.abs(b)))


@pytest.mark.slow
def test_vmap_over_embodiments_equals_python_loop(setup):
    cfg, params, images, t_init = setup
    allout = adapter.apply_all_embodiments(params, cfg, images, t_init)
    # the vmapped and the looped programs sum in other orders: float32 reassociation, through layers whose
    # normalisations keep activations O(1), bounds each difference by a few tens of eps times the output's
    # scale (measured worst: ~10 eps); 32 eps x max(1, max |out|)
    for e in range(4):
        one = adapter.apply(params, cfg, images, t_init, np.full(3, e))
        for k in ("trace", "delta", "cost_map", "alpha"):
            y = np.asarray(one[k])
            tol = 32 * np.finfo(np.float32).eps * max(1.0, float(np.abs(y).max()))
            np.testing.assert_allclose(allout[k][:, e], y, rtol=0, atol=tol, err_msg=k)
    # embodiments differ (distinct robot embeddings), so the loop is not trivially constant
    assert float(jnp.max(jnp.abs(allout["alpha"][:, 0] - allout["alpha"][:, 1]))) > 0


def test_shapes_dtypes_and_residual_structure(setup):
    cfg, params, images, t_init = setup
    out = adapter.apply(params, cfg, images, t_init, np.array([0, 1, 3]))
    assert out["trace"].shape == (3, 8, 2) and out["trace"].dtype == jnp.float32
    assert out["cost_map"].shape == (3, 32, 32) and out["alpha"].shape == (3,)
    np.testing.assert_allclose(out["trace"], t_init + out["delta"], rtol=1e-6, atol=1e-7)
    assert bool(jnp.all(out["alpha"] > 0))


def test_tanh_bound_holds_even_for_huge_head_weights(setup):
    cfg, params, images, t_init = setup
    p = jax.tree_util.tree_map(lambda x: x, params)
    p["res_head"] = jax.tree_util.tree_map(lambda x: 1e4 * x + 1e3, p["res_head"])
    for dm in (0.05, 0.5):
        out = adapter.apply(p, cfg, images, t_init, np.zeros(3, int), delta_max=dm)
        assert float(jnp.max(jnp.abs(out["delta"]))) <= dm + 1e-6
        assert float(jnp.max(jnp.abs(out["delta"]))) > 0.9 * dm  # saturated: the bound is what limits it


def test_jit_matches_eager(setup):
    cfg, params, images, t_init = setup
    eager = adapter.apply(params, cfg, images, t_init, np.array([0, 1, 2]))
    jitted = jax.jit(lambda p, i, t, e: adapter.apply(p, cfg, i, t, e))(params, images, t_init, jnp.array([0, 1, 2]))
    np.testing.assert_allclose(eager["trace"], jitted["trace"], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "change, field",
    [
        (lambda i, t, e: (i[0], t, e), "images"),
        (lambda i, t, e: (i[:, :16], t, e), "images"),
        (lambda i, t, e: (i, t * 2.0, e), "t_init"),
        (lambda i, t, e: (i, np.where(np.arange(8)[None, :, None] == 3, np.nan, t), e), "t_init"),
        (lambda i, t, e: (i, t[:, :5], e), "t_init"),
        (lambda i, t, e: (i, t, np.array([0, 1, 7])), "embodiments"),
        (lambda i, t, e: (i, t, np.array([0.0, 1.0, 2.0])), "embodiments"),
    ],
)
def test_bad_inputs_raise_clear_errors(setup, change, field):
    cfg, params, images, t_init = setup
    i, t, e = change(images, t_init, np.array([0, 1, 2]))
    with pytest.raises(ValueError, match=field):
        adapter.apply(params, cfg, i, t, e)


@pytest.mark.slow
def test_embodiment_agnostic_and_no_robot_token_variants():
    c = make_tiny_cfg(**{"adapter.embodiment_agnostic": True})
    cfg = adapter.arch(c.adapter, c.data)
    p = adapter.init(jax.random.key(1), cfg)
    assert p["robot_emb"].shape[0] == 1
    rng = np.random.default_rng(1)
    im = rng.uniform(0, 1, (1, 32, 32, 3)).astype(np.float32)
    t = rng.uniform(-0.5, 0.5, (1, 8, 2)).astype(np.float32)
    out = adapter.apply_all_embodiments(p, cfg, im, t)
    np.testing.assert_allclose(out["trace"][0, 0], out["trace"][0, 3], rtol=1e-6)  # one shared embodiment


def test_import_ctjax_pulls_neither_flax_nor_optax():
    code = ("import sys, ctjax, ctjax.models.adapter, ctjax.training.stage2, ctjax.training.losses, ctjax.training.optim, ctjax.config;"
            "bad=[m for m in ('flax','optax','equinox') if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
