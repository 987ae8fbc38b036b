"""Parameters initialised by path: each leaf's key comes from its path alone (``pytree.key_for``), so adding a
layer leaves every other parameter's initial value bit-identical; init is deterministic in the key; the
init distributions are the fan-in rules they were (closed forms below)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_tiny_cfg

from ctjax import pytree
from ctjax.config import ExperimentConfig, replace
from ctjax.models import adapter, bert, lora, nn, tracer

KEY = jax.random.key(0)
SPEC = "random:hidden=32,layers=2,heads=2,intermediate=64,max_position=64"
TRACER_CFG = replace(ExperimentConfig(), **{
    "data.image_size": 32, "tracer.backbone": SPEC, "tracer.max_text_len": 8, "tracer.patch_size": 8,
    "tracer.lora_rank": 4,
})


def _aarch(cfg):
    """CE-Adapter's static description of an experiment config (its section and the data's values)."""
    return adapter.arch(cfg.adapter, cfg.data)


def _tarch(cfg):
    return tracer.arch(cfg.tracer, cfg.data)


def documented_normal(key, path: str, shape, std) -> np.ndarray:
    """``nn.draw_params``'s stated rule for a normal leaf: std times the first n values of
    normal(fold_in(key_for(key, path), j), (DRAW_BLOCK,)), j = 0, 1, ..., concatenated (row-major)."""
    n, b = math.prod(shape), nn.DRAW_BLOCK
    k = pytree.key_for(key, path)
    z = np.concatenate([np.asarray(jax.random.normal(jax.random.fold_in(k, j), (b,), jnp.float32))
                        for j in range(-(-n // b))])
    return (np.float32(std) * z[:n]).reshape(shape)


def flat(tree) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in pytree.flatten_params(tree).items()}


def assert_shared_leaves_identical(small: dict, big: dict, added_prefixes: tuple[str, ...]):
    """Every leaf of ``small`` is in ``big`` with the same bits; ``big``'s extra leaves are all under
    ``added_prefixes`` (and there are some)."""
    missing = sorted(set(small) - set(big))
    assert not missing, f"leaves lost: {missing}"
    extra = sorted(set(big) - set(small))
    assert extra and all(k.startswith(added_prefixes) for k in extra), extra
    changed = [k for k in small if small[k].shape != big[k].shape or not np.array_equal(small[k], big[k])]
    assert not changed, f"leaves whose initial value changed: {changed}"


@pytest.mark.parametrize("change, added", [
    ({"adapter.num_layers": 2}, ("transformer.block1.",)),
    ({"adapter.num_cross_layers": 2}, ("trace.cross1.",)),
    ({"adapter.blocks_per_stage": (1, 2)}, ("encoder.stage1.block1.",)),
])
def test_adapter_with_one_more_layer_keeps_every_other_initial_value(change, added):
    base = flat(adapter.init(KEY, _aarch(make_tiny_cfg())))
    more = flat(adapter.init(KEY, _aarch(make_tiny_cfg(**change))))
    assert_shared_leaves_identical(base, more, added)


def test_adapter_init_is_deterministic_and_each_leaf_follows_its_path_key():
    cfg = _aarch(make_tiny_cfg())
    spec = adapter.param_spec(cfg)
    a, b = flat(adapter.init(KEY, cfg)), flat(adapter.init(KEY, cfg))
    other = flat(adapter.init(jax.random.key(1), cfg))
    jitted = flat(jax.jit(adapter.init, static_argnums=1)(KEY, cfg))
    assert set(a) == set(spec)
    for k, (shape, value, kind) in spec.items():
        assert a[k].shape == tuple(shape) and a[k].dtype == np.float32, k
        assert np.array_equal(a[k], b[k]) and np.array_equal(a[k], jitted[k]), k  # deterministic, jit or not
        if kind == "const":
            assert np.all(a[k] == np.float32(value)), k
        else:  # the documented derivation, eagerly, block by block, to the bit
            np.testing.assert_array_equal(a[k], documented_normal(KEY, k, shape, value), err_msg=k)
            assert np.mean(a[k] == other[k]) < 0.01, k  # another key: other values
    normals = [k for k, (_, _, kind) in spec.items() if kind == "normal"]
    firsts = {a[k].ravel()[0] for k in normals}
    assert len(firsts) == len(normals)  # no two leaves share a key


def test_adapter_init_keeps_the_fan_in_rules():
    """The stds of the spec are the closed forms of the layers (He for convolutions, Lecun for dense
    layers, 0.02 for embeddings, small FiLM and residual head), and the drawn values follow them."""
    cfg = _aarch(make_tiny_cfg())
    a = cfg.cfg
    spec = adapter.param_spec(cfg)
    d = a.d_model
    want = {
        "encoder.stem.w": math.sqrt(2.0 / (a.stem_kernel ** 2 * 3)),
        "encoder.stage1.block0.conv1.w": math.sqrt(2.0 / (9 * a.stage_channels[0])),
        "encoder.stage1.block0.down.w": math.sqrt(2.0 / a.stage_channels[0]),
        "encoder.stage0.film.gamma.w": a.film_init_scale / math.sqrt(d),
        "encoder.stage0.film.beta.w": a.film_init_scale / math.sqrt(d),
        "transformer.block0.attn.q.w": 1.0 / math.sqrt(d),
        "transformer.block0.mlp.l1.w": 1.0 / math.sqrt(a.mlp_ratio * d),
        "res_head.l1.w": 0.01 / math.sqrt(d),
        "robot_emb": 0.02,
        "tokens.pos": 0.02,
        "feas_decoder.up0.conv.w": math.sqrt(2.0 / (9 * 2 * a.decoder_channels)),
    }
    for k, std in want.items():
        assert spec[k][2] == "normal" and spec[k][1] == pytest.approx(std, rel=1e-12), k
    params = flat(adapter.init(KEY, cfg))
    for k, (shape, std, kind) in spec.items():
        x = params[k].astype(np.float64)
        if kind == "normal" and x.size >= 2000:  # sample std within 5 standard errors of the rule
            assert abs(x.std() / std - 1) < 5 / math.sqrt(2 * x.size), (k, x.std(), std)
            assert abs(x.mean()) < 5 * std / math.sqrt(x.size), k
    # FiLM near identity at init: |gamma - 1| and |beta| small for a unit-norm embedding
    z = np.ones(d) / math.sqrt(d)
    for i in range(len(a.stage_channels)):
        g = z @ params[f"encoder.stage{i}.film.gamma.w"]
        assert np.abs(g).max() < 10 * a.film_init_scale / math.sqrt(d)


def test_tracer_trainable_parts_keep_their_values_when_a_lora_target_is_added():
    base = flat(tracer.init_train(KEY, _tarch(TRACER_CFG)))
    more = flat(tracer.init_train(KEY, _tarch(replace(TRACER_CFG, **{"tracer.lora_targets": ("query", "value", "key")}))))
    assert_shared_leaves_identical(base, more, tuple(f"lora.layer{i}.key." for i in range(2)))
    conv = replace(TRACER_CFG, **{"tracer.visual": "conv", "tracer.conv_channels": (8, 16, 16)})
    conv_more = replace(conv, **{"tracer.conv_channels": (8, 16, 16, 32)})
    a, b = flat(tracer.init_train(KEY, _tarch(conv))), flat(tracer.init_train(KEY, _tarch(conv_more)))
    # one more conv: conv3 is new and the projection's input width changes (16 -> 32); the rest stays
    same = [k for k in a if k != "visual.proj.w"]
    assert all(np.array_equal(a[k], b[k]) for k in same), [k for k in same if not np.array_equal(a[k], b[k])]
    assert {"visual.conv3.w", "visual.conv3.b"} <= set(b) - set(a)


def test_random_backbone_with_one_more_layer_keeps_the_others():
    small = bert.BertConfig(vocab_size=50, hidden=16, layers=1, heads=2, intermediate=32, max_position=16)
    big = bert.BertConfig(vocab_size=50, hidden=16, layers=2, heads=2, intermediate=32, max_position=16)
    assert_shared_leaves_identical(flat(bert.random_init(KEY, small)), flat(bert.random_init(KEY, big)),
                                   ("layers.layer1.",))
    lo_small = flat(lora.init(KEY, small, 2, ("query",)))
    lo_big = flat(lora.init(KEY, big, 2, ("query",)))
    assert_shared_leaves_identical(lo_small, lo_big, ("layer1.",))


def test_tracer_init_draws_its_parts_from_named_keys():
    p = tracer.init(KEY, _tarch(TRACER_CFG))
    np.testing.assert_array_equal(flat(p["train"])["pred_tokens"],
                                  flat(tracer.init_train(pytree.key_for(KEY, "train"), _tarch(TRACER_CFG)))["pred_tokens"])
    bcfg = _tarch(TRACER_CFG).backbone.config
    np.testing.assert_array_equal(flat(p["frozen"])["embeddings.word.table"],
                                  flat(bert.random_init(pytree.key_for(KEY, "frozen"), bcfg))["embeddings.word.table"])


def test_nn_helpers_and_draw_params():
    two = flat(nn.mlp_init(KEY, (3, 5, 4)))
    three = flat(nn.mlp_init(KEY, (3, 5, 4, 2)))
    # l0 is the same layer in both; l1 is 5 -> 4 in both but the last (scaled) layer only in ``two``
    assert np.array_equal(two["l0.w"], three["l0.w"]) and np.array_equal(two["l1.w"], three["l1.w"])
    scaled = flat(nn.mlp_init(KEY, (3, 5, 4), final_scale=0.5))
    np.testing.assert_allclose(scaled["l1.w"], 0.5 * two["l1.w"], rtol=1e-6)
    assert np.array_equal(scaled["l0.w"], two["l0.w"])
    with pytest.raises(ValueError, match=r"spec\['a.w'\]: unknown kind 'uniform'"):
        nn.draw_params(KEY, {"a.w": ((2,), 1.0, "uniform")})
    with pytest.raises(ValueError, match=r"spec\['a.w'\] must be \(shape, value, kind\)"):
        nn.draw_params(KEY, {"a.w": ((2,), 1.0)})
    with pytest.raises(TypeError, match="spec must be a dict"):
        nn.draw_params(KEY, [("a.w", (2,), 1.0, "normal")])


def test_key_for_depends_on_the_path_only():
    data = lambda k: tuple(np.asarray(jax.random.key_data(k)).tolist())  # noqa: E731
    paths = ["a.w", "a.b", "b.w", "encoder.stage0.block0.conv1.w", "encoder.stage0.block0.conv2.w", ""]
    keys = [data(pytree.key_for(KEY, p)) for p in paths]
    assert len(set(keys)) == len(paths)
    assert data(pytree.key_for(KEY, "a.w")) == keys[0]
    assert data(pytree.key_for(jax.random.key(1), "a.w")) != keys[0]
    raw = pytree.key_for(jax.random.PRNGKey(0), "a.w")  # raw uint32 keys work too
    assert tuple(np.asarray(raw).tolist()) == keys[0]
    with pytest.raises(TypeError, match="dotted string"):
        pytree.key_for(KEY, ("a", "w"))
