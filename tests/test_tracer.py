"""VL-Tracer (stage 1): modality mask, L_VL, modality dropout, training, T_init and stage-2 isolation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctjax.models import backbone, tracer
from ctjax.training import stage1 as tracer_train
from ctjax.config import ExperimentConfig, replace

SPEC = "random:hidden=32,layers=2,heads=2,intermediate=64,max_position=64"
CFG = replace(ExperimentConfig(), **{
    "data.image_size": 32, "tracer.backbone": SPEC, "tracer.max_text_len": 8, "tracer.patch_size": 8,
    "tracer.batch_size": 8, "tracer.lr": 3e-3, "tracer.lora_rank": 4,
})
ARCH = tracer.arch(CFG.tracer, CFG.data)  # the model's own section and what it needs of the data
M = 8
N = CFG.data.num_waypoints

apply = tracer.apply  # validates, then one compiled forward per input shape


def _data(m=M, seed=0):
    rng = np.random.default_rng(seed)
    texts = ["go to the door", "turn left at the tree", "walk past the bench to the car", "stop"] * (m // 4 + 1)
    ids, mask = tracer_train.tokenize_instructions(CFG, texts[:m])
    return {
        "rgb64": rng.integers(0, 256, (m, 32, 32, 3), dtype=np.uint8),
        "input_ids": ids,
        "text_mask": mask,
        "goal_xy": rng.uniform(-1, 1, (m, 2)).astype(np.float32),
        "target": rng.uniform(-0.8, 0.8, (m, N, 2)).astype(np.float32),
    }


@pytest.fixture(scope="module")
def params():
    return tracer.init(jax.random.key(0), ARCH)


@pytest.fixture(scope="module")
def data():
    return _data()


@pytest.fixture(scope="module")
def trained(params, data):
    frozen_before = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), params["frozen"])
    train = tracer_train.make_train_stage1(CFG)
    opt = tracer_train.init_opt_state(CFG, params["train"])
    tp, opt, losses1 = train(params["train"], params["frozen"], opt, jax.random.key(1), data, 100)
    tp, opt, losses2 = train(tp, params["frozen"], opt, jax.random.key(2), data, 100)  # same shape: no recompile
    return {"train": tp, "losses": np.concatenate([np.asarray(losses1), np.asarray(losses2)]),
            "frozen_before": frozen_before, "opt": opt}


def _inputs(data, sl=slice(None)):
    return (jnp.asarray(data["rgb64"][sl] / 255.0, jnp.float32), jnp.asarray(data["input_ids"][sl]),
            jnp.asarray(data["text_mask"][sl]), jnp.asarray(data["goal_xy"][sl]))


# --------------------------------------------------------------------------------------------- model
def test_init_tree_and_output_range(params, data):
    assert set(params) == {"frozen", "train"}
    assert set(params["train"]) == {"lora", "visual", "pose", "pred_tokens", "head"}
    assert params["train"]["pred_tokens"].shape == (N, 32)
    img, ids, tm, goal = _inputs(data)
    on = jnp.ones((M,), bool)
    out = jax.jit(tracer.apply, static_argnums=1)(params, ARCH, img, ids, tm, goal, on, on)  # under a caller's jit
    assert out.shape == (M, N, 2) and out.dtype == jnp.float32
    assert bool(jnp.all(jnp.abs(out) < 1.0))
    np.testing.assert_allclose(np.asarray(tracer.apply(params, ARCH, img, ids, tm, goal, on, on)), np.asarray(out), atol=1e-5)
    # deterministic in the key, different for another key
    again = tracer.init(jax.random.key(0), ARCH)
    assert np.array_equal(np.asarray(again["train"]["head"]["l0"]["w"]), np.asarray(params["train"]["head"]["l0"]["w"]))
    assert np.array_equal(np.asarray(again["frozen"]["layers"]["layer0"]["attention"]["query"]["w"]),
                          np.asarray(params["frozen"]["layers"]["layer0"]["attention"]["query"]["w"]))


def test_modality_mask_removes_absent_inputs(params, data):
    """An absent modality cannot influence T_init (bit-exact); a present one does (controls)."""
    img, ids, tm, goal = _inputs(data)
    on, off = jnp.ones((M,), bool), jnp.zeros((M,), bool)
    other_ids = jnp.asarray(np.roll(np.asarray(ids), 1, axis=0))
    other_tm = jnp.asarray(np.roll(np.asarray(tm), 1, axis=0))
    other_goal = -goal
    # language absent: any instruction gives the same trace
    a = apply(params, ARCH, img, ids, tm, goal, off, on)
    b = apply(params, ARCH, img, other_ids, other_tm, goal, off, on)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    c = apply(params, ARCH, img, other_ids, other_tm, goal, on, on)
    d = apply(params, ARCH, img, ids, tm, goal, on, on)
    assert np.abs(np.asarray(c) - np.asarray(d)).max() > 1e-6
    # pose absent: any goal (even NaN) gives the same trace
    e = apply(params, ARCH, img, ids, tm, goal, on, off)
    f = apply(params, ARCH, img, ids, tm, jnp.full_like(goal, jnp.nan), on, off)
    np.testing.assert_array_equal(np.asarray(e), np.asarray(f))
    g = apply(params, ARCH, img, ids, tm, other_goal, on, on)
    assert np.abs(np.asarray(g) - np.asarray(d)).max() > 1e-6
    # padding inside a present instruction is masked too
    padded = jnp.where(tm, ids, 999)
    np.testing.assert_array_equal(np.asarray(apply(params, ARCH, img, padded, tm, goal, on, on)), np.asarray(d))


def test_inference_language_only_pose_only_both(params, data):
    img, ids, tm, goal = _inputs(data, slice(0, 4))
    on, off = jnp.ones((4,), bool), jnp.zeros((4,), bool)
    lang = tracer.apply(params, ARCH, img, ids, tm)  # no goal pixel given
    pose = tracer.apply(params, ARCH, img, goal_xy=goal)  # no instruction given
    both = tracer.apply(params, ARCH, img, ids, tm, goal)
    np.testing.assert_allclose(np.asarray(lang), np.asarray(apply(params, ARCH, img, ids, tm, goal, on, off)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(pose), np.asarray(apply(params, ARCH, img, ids, tm, goal, off, on)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(both), np.asarray(apply(params, ARCH, img, ids, tm, goal, on, on)), atol=1e-6)
    for x, y in ((lang, pose), (lang, both), (pose, both)):
        assert np.abs(np.asarray(x) - np.asarray(y)).max() > 1e-6


def test_default_minilm_backbone_paper_sizes():
    """The paper config: MiniLM-L6 (D = 384) from the installed package, 64x64 images, patch 8."""
    cfg = ExperimentConfig()
    assert cfg.tracer.backbone == "minilm" and cfg.data.image_size == 64
    m = tracer.arch(cfg.tracer, cfg.data)
    assert tracer.sequence_layout(m)["pred"] == slice(64 + 32 + 1, 64 + 32 + 1 + 8)
    pos = tracer.position_ids(m)  # a permutation of 0..M-1 with the text at 0..31
    assert sorted(pos.tolist()) == list(range(105)) and pos[64:96].tolist() == list(range(32))
    p = tracer.init(jax.random.key(0), m)
    assert p["frozen"]["embeddings"]["word"]["table"].shape == (30522, 384)
    assert p["train"]["lora"]["layer5"]["value"]["a"].shape == (384, 8)
    ids, mask = tracer_train.tokenize_instructions(cfg, ["walk to the blue car behind the tree"])
    img = jnp.asarray(np.random.default_rng(0).uniform(0, 1, (1, 64, 64, 3)), jnp.float32)
    out = tracer.apply(p, m, img, ids, mask, jnp.array([[0.2, -0.1]]))
    assert out.shape == (1, 8, 2) and bool(jnp.all(jnp.isfinite(out))) and bool(jnp.all(jnp.abs(out) < 1))


def test_bad_inputs_raise_clear_errors(params, data):
    img, ids, tm, goal = _inputs(data, slice(0, 4))
    with pytest.raises(ValueError, match=r"image must be \[B, 32, 32, 3\]"):
        tracer.apply(params, ARCH, img[:, :16], ids, tm, goal)
    with pytest.raises(ValueError, match=r"image must be \[B, 32, 32, 3\]"):
        tracer.apply(params, ARCH, img[0], ids, tm, goal)
    with pytest.raises(ValueError, match="float in"):
        tracer.apply(params, ARCH, jnp.asarray(data["rgb64"][:4]), ids, tm, goal)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        tracer.apply(params, ARCH, img * 255.0, ids, tm, goal)
    with pytest.raises(ValueError, match="max_text_len"):
        tracer.apply(params, ARCH, img, ids[:, :5], tm[:, :5], goal)
    with pytest.raises(ValueError, match="goal_xy"):
        tracer.apply(params, ARCH, img, ids, tm, goal * 3.0)
    with pytest.raises(ValueError, match="goal_xy"):
        tracer.apply(params, ARCH, img, ids, tm, goal.at[0, 0].set(jnp.nan))
    # an out-of-range or NaN goal is fine where the pose is absent
    tracer.apply(params, ARCH, img, ids, tm, goal.at[0, 0].set(jnp.nan), has_pose=jnp.array([False, True, True, True]))
    with pytest.raises(ValueError, match="has_text"):
        tracer.apply(params, ARCH, img, ids, tm, goal, jnp.ones((3,), bool))
    with pytest.raises(ValueError, match="input_ids must be in"):
        tracer.apply(params, ARCH, img, ids + 10**6, tm, goal)


def test_config_errors():
    with pytest.raises(ValueError, match="unknown BertConfig field 'width'"):
        backbone.resolve(replace(CFG, **{"tracer.backbone": "random:width=3"}).tracer.backbone)
    with pytest.raises(ValueError, match="max_position_embeddings"):
        tracer.arch(replace(CFG, **{"tracer.max_text_len": 60}).tracer, CFG.data)
    with pytest.raises(ValueError, match="tracer.patch_size"):
        tracer.arch(replace(CFG, **{"tracer.patch_size": 5}).tracer, CFG.data)
    with pytest.raises(ValueError, match="tracer.lora_targets"):
        tracer.init(jax.random.key(0), tracer.arch(replace(CFG, **{"tracer.lora_targets": ("qkv",)}).tracer, CFG.data))


def test_tokenize_instructions_shape_and_truncation():
    ids, mask = tracer_train.tokenize_instructions(CFG, ["go to the door", "walk " * 50])
    assert ids.shape == mask.shape == (2, CFG.tracer.max_text_len) and ids.dtype == np.int32
    assert ids[0, 0] == 101 and mask[0].sum() == 6 and not mask[0, -1]  # [CLS] go to the door [SEP] pad pad
    assert mask[1].all() and ids[1, -1] == 102  # truncated by the tokenizer, [SEP] kept
    with pytest.raises(ValueError, match="vocab_size"):
        tracer_train.tokenize_instructions(replace(CFG, **{"tracer.backbone": SPEC + ",vocab_size=50"}), ["door"])


# ---------------------------------------------------------------------------------------------- loss
def test_loss_vl_is_the_papers_formula():
    rng = np.random.default_rng(0)
    pred = rng.uniform(-1, 1, (5, N, 2)).astype(np.float32)
    gt = rng.uniform(-1, 1, (5, N, 2)).astype(np.float32)
    lam = 0.01
    per_sample = []
    for b in range(5):  # literal sums of the paper's L_VL
        mse = sum(float(np.sum((pred[b, t] - gt[b, t]) ** 2)) for t in range(N)) / N
        sm = sum(float(np.sum((pred[b, t + 1] - pred[b, t]) ** 2)) for t in range(N - 1)) / (N - 1)
        per_sample.append(mse + lam * sm)
    got = float(tracer.loss_vl(jnp.asarray(pred), jnp.asarray(gt), lam))
    assert got == pytest.approx(np.mean(per_sample), rel=1e-5)
    # a straight line at constant speed: mse 0 against itself, smooth = step^2 (0.1^2 + 0.05^2)
    line = np.stack([np.linspace(0, 0.7, N), np.linspace(0, 0.35, N)], -1)[None].astype(np.float32)
    assert float(tracer.loss_vl(jnp.asarray(line), jnp.asarray(line), 1.0)) == pytest.approx(0.1**2 + 0.05**2, rel=1e-5)
    with pytest.raises(ValueError, match="N, 2"):
        tracer.loss_vl(jnp.zeros((2, N, 2)), jnp.zeros((2, N, 3)), lam)


# ---------------------------------------------------------------------------------- modality dropout
def test_modality_dropout_frequency_matches_p_drop():
    b, p = 40_000, CFG.tracer.p_drop
    assert p == 0.3
    on = jnp.ones((b,), bool)
    ht, hp = jax.jit(tracer.modality_dropout, static_argnums=3)(jax.random.key(7), on, on, p)
    ht, hp = np.asarray(ht), np.asarray(hp)
    sigma = np.sqrt(p * (1 - p) / b)  # binomial standard error, ~0.0023
    assert abs((~ht).mean() - p) < 5 * sigma
    assert abs((~hp).mean() - p) < 5 * sigma
    assert abs((~ht & ~hp).mean() - p * p) < 5 * np.sqrt(p * p * (1 - p * p) / b)  # independent draws
    # an already-absent modality stays absent; p = 0 keeps everything, p = 1 drops everything
    half = jnp.arange(b) % 2 == 0
    ht2, _ = tracer.modality_dropout(jax.random.key(8), half, on, p)
    assert not np.asarray(ht2)[1::2].any()
    keep_t, keep_p = tracer.modality_dropout(jax.random.key(9), on, on, 0.0)
    assert np.asarray(keep_t).all() and np.asarray(keep_p).all()
    drop_t, drop_p = tracer.modality_dropout(jax.random.key(9), on, on, 1.0)
    assert not np.asarray(drop_t).any() and not np.asarray(drop_p).any()


# ------------------------------------------------------------------------------------------ training
@pytest.mark.slow
def test_stage1_overfits_tiny_set(trained, params, data):
    losses = trained["losses"]
    assert losses.shape == (200,) and np.all(np.isfinite(losses))
    assert losses[-20:].mean() < 0.1 * losses[:5].mean()
    assert int(trained["opt"].count) == 200
    tinit = tracer_train.predict_tinit({"frozen": params["frozen"], "train": trained["train"]}, CFG, data, 4,
                                       has_text=True, has_pose=True)
    before = tracer_train.predict_tinit(params, CFG, data, 4, has_text=True, has_pose=True)
    err_after = np.mean(np.sum((tinit - data["target"]) ** 2, -1))
    err_before = np.mean(np.sum((before - data["target"]) ** 2, -1))
    assert err_after < 0.1 * err_before


def test_stage1_frozen_weights_bit_identical_and_no_gradient_to_them(trained, params, data):
    same = jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(np.asarray(a), b)), params["frozen"], trained["frozen_before"])
    assert all(jax.tree_util.tree_leaves(same))
    moved = jax.tree_util.tree_map(lambda a, b: float(jnp.abs(a - b).max()), trained["train"], params["train"])
    assert moved["lora"]["layer1"]["value"]["b"] > 0 and moved["visual"]["patch"]["w"] > 0 and moved["head"]["l1"]["w"] > 0
    batch = tracer_train.gather_batch(tracer_train.prepare_data(CFG, data), jnp.arange(M))
    g_frozen = jax.jit(jax.grad(tracer_train.stage1_loss, argnums=1), static_argnums=2)(
        params["train"], params["frozen"], CFG, batch, jax.random.key(0))
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree_util.tree_leaves(g_frozen))


def test_stage1_data_validation(data):
    with pytest.raises(ValueError, match="missing"):
        tracer_train.prepare_data(CFG, {k: v for k, v in data.items() if k != "target"})
    with pytest.raises(ValueError, match=r"target traces must be finite and in \[-1, 1\]"):
        tracer_train.prepare_data(CFG, {**data, "target": data["target"] * 2.0})
    bad = data["target"].copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="target traces must be finite"):
        tracer_train.prepare_data(CFG, {**data, "target": bad})
    with pytest.raises(ValueError, match="rgb64 must be uint8"):
        tracer_train.prepare_data(CFG, {**data, "rgb64": data["rgb64"].astype(np.float32)})
    with pytest.raises(ValueError, match=r"goal_xy must be finite and in \[-1, 1\]"):
        tracer_train.prepare_data(CFG, {**data, "goal_xy": data["goal_xy"] + 5.0})
    # goals of samples without a pose are not checked
    tracer_train.prepare_data(CFG, {**data, "goal_xy": data["goal_xy"] + 5.0, "has_pose": np.zeros((M,), bool)})
    with pytest.raises(ValueError, match=r"input_ids must have shape \(8, 8\)"):
        tracer_train.prepare_data(CFG, {**data, "input_ids": data["input_ids"][:, :4]})


# -------------------------------------------------------------------------------------- T_init / stage 2
def test_predict_tinit_batches_pad_and_default_modalities(params, data):
    img, ids, tm, goal = _inputs(data)
    on, off = jnp.ones((M,), bool), jnp.zeros((M,), bool)
    ref_lang = np.asarray(apply(params, ARCH, img, ids, tm, goal, on, off))
    got = tracer_train.predict_tinit(params, CFG, data, batch_size=3)  # 3 + 3 + 2 (padded to 3) rows
    assert got.shape == (M, N, 2) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref_lang, atol=1e-5)  # config default: language only
    cfg_pose = replace(CFG, **{"tracer.use_goal_pose": True})
    got_both = tracer_train.predict_tinit(params, cfg_pose, data, batch_size=4)
    np.testing.assert_allclose(got_both, np.asarray(apply(params, ARCH, img, ids, tm, goal, on, on)), atol=1e-5)
    per_sample = np.arange(M) % 2 == 0
    got_mix = tracer_train.predict_tinit(params, CFG, data, batch_size=8, has_pose=per_sample)
    np.testing.assert_allclose(got_mix, np.asarray(apply(params, ARCH, img, ids, tm, goal, on, jnp.asarray(per_sample))), atol=1e-5)
    with pytest.raises(ValueError, match="no 'input_ids'"):
        tracer_train.predict_tinit(params, CFG, {"rgb64": data["rgb64"]}, has_text=True)


def test_stage2_gradient_isolation_through_stop_gradient(params, data):
    """A stage-2 loss of T_init has exactly zero gradient w.r.t. every VL-Tracer parameter."""
    img, ids, tm, goal = _inputs(data, slice(0, 4))
    ref = jnp.asarray(data["target"][:4])

    def adapter_like_loss(tracer_params, use_stop):
        t_init = (tracer_train.tinit_stop_gradient(tracer_params, CFG, img, ids, tm, goal) if use_stop
                  else tracer.apply(tracer_params, ARCH, img, ids, tm, goal))
        t_e = t_init + 0.1 * jnp.sin(3.0 * t_init)  # a refinement that depends on T_init
        return jnp.mean(jnp.square(t_e - ref))

    g = jax.jit(jax.grad(adapter_like_loss), static_argnums=1)(params, True)
    leaves = jax.tree_util.tree_leaves(g)
    assert len(leaves) == len(jax.tree_util.tree_leaves(params))
    assert all(float(jnp.abs(x).max()) == 0.0 for x in leaves)

    def open_loss(head):  # control: without stop_gradient the same loss does reach the tracer (its head)
        return adapter_like_loss({"frozen": params["frozen"], "train": {**params["train"], "head": head}}, False)

    g_open = jax.jit(jax.grad(open_loss))(params["train"]["head"])
    assert float(jnp.abs(g_open["l1"]["w"]).max()) > 0.0
