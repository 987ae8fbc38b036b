"""The model options of issue 27, each against an independent oracle:

* ``nn.area_downsample_u8`` against OpenCV's ``INTER_AREA`` (the same uint8 values, several factors);
* ``tracer.image_size``: the tracer reads its own input size, stage-1 images come from the rendered
  image (or its cv2 copy), and a saved model predicts from a full-size image what the tracer on the cv2
  copy at its size and the adapter on the cv2 copy at ``data.image_size`` give;
* ``tracer.goal_prior = "straight"``: zero residual = ``conventions.straight_line`` exactly, no pose = the
  paper's head exactly, the value = ``tanh(atanh(S) + atanh(r))`` (float64), bounded for saturated heads
  and border goals, and the gradient at zero residual = its closed form ``(1 - S^2)``;
* ``adapter.trace_self_attention``: without it a waypoint's residual depends on its own T_init waypoint
  only (exactly); with it, on the others too;
* ``data.train_fraction``: nested deterministic subsets, both stages restricted to them, recorded;
* ``ctjax.training.reach``: the shares and quantiles against a brute-force loop.
"""

import json
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_tiny_cfg

from ctjax import conventions, results
from ctjax.config import ConfigError, load_config, replace, to_toml, validate
from ctjax.deploy import export, inference
from ctjax.models import adapter, nn, tracer
from ctjax.training import reach, stage1, stages
from data_pipeline import rrt_star


def _tarch(cfg):
    """VL-Tracer's static description of an experiment config (its section, the data's two values)."""
    return tracer.arch(cfg.tracer, cfg.data)


def _aarch(cfg):
    return adapter.arch(cfg.adapter, cfg.data)

BACKBONE = "random:vocab_size=30522,hidden=32,layers=1,heads=2,intermediate=64,max_position=128"


def _cfg(**kw):
    return make_tiny_cfg(**{"tracer.backbone": BACKBONE, "tracer.max_text_len": 8, "tracer.visual": "conv",
                            "tracer.conv_channels": (8, 16, 16), "tracer.batch_size": 4, "tracer.steps": 2,
                            "train.ckpt_every": 2, "train.chunk_steps": 2, **kw})


# ----------------------------------------------------------------------------------- area downsampling
@pytest.mark.parametrize("factor", [2, 3, 4])
def test_area_downsample_gives_opencv_inter_area_values_exactly(factor):
    rng = np.random.default_rng(factor)
    size = 16
    u8 = rng.integers(0, 256, (3, size * factor, size * factor, 3), dtype=np.uint8)
    u8[0] = rng.integers(0, 2, u8[0].shape) * 255  # many exact halves for the rounding rule
    want = np.stack([cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA) for im in u8])
    got = np.asarray(nn.area_downsample_u8(jnp.asarray(u8.astype(np.float32) / 255.0), size))
    np.testing.assert_array_equal(np.round(got.astype(np.float64) * 255.0), want)  # the same uint8 image
    # and as a float the value u8 / 255 to one float32 ulp (XLA may divide by a reciprocal, as stage 2 does)
    np.testing.assert_allclose(got, want.astype(np.float32) / 255.0, rtol=0, atol=np.float32(2 ** -24))


def test_area_downsample_refuses_a_side_that_is_not_a_multiple():
    with pytest.raises(ValueError, match="multiple of 16"):
        nn.area_downsample_u8(jnp.zeros((1, 40, 40, 3)), 16)


# --------------------------------------------------------------------------------- tracer.image_size
def test_tracer_image_size_sets_the_visual_tokens_and_the_input_check():
    small, big = _cfg(), _cfg(**{"tracer.image_size": 64})
    assert _tarch(small).image_size == 32 and _tarch(big).image_size == 64
    assert tracer.num_visual_tokens(_tarch(small)) == 4 * 4 and tracer.num_visual_tokens(_tarch(big)) == 8 * 8
    p = tracer.init(jax.random.key(0), _tarch(big))
    out = tracer.apply(p, _tarch(big), np.zeros((2, 64, 64, 3), np.float32))
    assert out.shape == (2, 8, 2)
    with pytest.raises(ValueError, match=r"\[B, 64, 64, 3\].*tracer.image_size"):
        tracer.apply(p, _tarch(big), np.zeros((2, 32, 32, 3), np.float32))


@pytest.mark.parametrize("key, value, needle", [
    ("tracer.image_size", 48, "multiple of data.image_size"),
    ("tracer.image_size", -32, "tracer.image_size"),
    ("tracer.goal_prior", "line", "tracer.goal_prior"),
    ("data.train_fraction", 0.0, "data.train_fraction"),
    ("data.train_fraction", 1.5, "data.train_fraction"),
])
def test_new_keys_are_validated_by_name(key, value, needle):
    with pytest.raises(ConfigError, match=needle):
        validate(_cfg(**{key: value}))


class _Dataset:
    """What stage-1 / stage-2 loading reads of a Dataset: a rendered image at 2x data.image_size and its
    cv2 INTER_AREA training copy, as the generator stores them."""

    def __init__(self, cfg, m=24, seed=0, resolution=None):
        rng = np.random.default_rng(seed)
        e, n, s = len(cfg.data.embodiments), cfg.data.num_waypoints, cfg.data.image_size
        self.resolution = r = resolution or 2 * s
        rgb = rng.integers(0, 256, (m, r, r, 3), dtype=np.uint8)
        self.layers = {
            "rgb": rgb,
            "rgb64": np.stack([cv2.resize(im, (s, s), interpolation=cv2.INTER_AREA) for im in rgb]),
            "cost_maps": rng.uniform(0, 2, (m, e, s, s)).astype(np.float32),
            "ref_traces": rng.uniform(-0.9, 0.9, (m, e, n, 2)).astype(np.float32),
            "label_status": np.full((m, e), rrt_star.OK, np.int8),
            "agnostic_traces": rng.uniform(-0.9, 0.9, (m, n, 2)).astype(np.float32),
            "agnostic_status": np.full((m,), rrt_star.OK, np.int8),
            "goal_px": rng.uniform(1, r - 1, (m, 2)).astype(np.float32),
        }
        perm = rng.permutation(m)
        self.splits = {"train": np.sort(perm[:16]), "val": np.sort(perm[16:20]), "test": np.sort(perm[20:])}
        self.manifest = {"shards": [{"layers": ["labels"]}]}
        self.m = m

    def __len__(self):
        return self.m

    def split_indices(self, split):
        return np.arange(self.m) if split is None else self.splits[split]

    def arrays(self, names, split=None):
        return {k: self.layers[k][self.split_indices(split)] for k in names}

    def meta(self, split=None):
        return [{"instruction": "go to the red car"} for _ in self.split_indices(split)]


def test_stage1_images_come_from_the_rendered_image_at_the_tracers_size():
    cfg = _cfg()
    ds = _Dataset(cfg, resolution=128)  # render 128, training copies 32
    np.testing.assert_array_equal(stages.tracer_images(cfg, ds, "val"), ds.arrays(["rgb64"], "val")["rgb64"])
    at_render = stages.tracer_images(_cfg(**{"tracer.image_size": 128}), ds, "val")
    np.testing.assert_array_equal(at_render, ds.arrays(["rgb"], "val")["rgb"])
    between = stages.tracer_images(_cfg(**{"tracer.image_size": 64}), ds, "val")
    want = np.stack([cv2.resize(im, (64, 64), interpolation=cv2.INTER_AREA) for im in ds.arrays(["rgb"], "val")["rgb"]])
    np.testing.assert_array_equal(between, want)
    with pytest.raises(ValueError, match="exceeds the render resolution 128"):
        stages.tracer_images(_cfg(**{"tracer.image_size": 256}), ds, "val")
    data = stages.stage1_arrays(_cfg(**{"tracer.image_size": 64}), ds, "train")
    assert data["rgb64"].shape == (16, 64, 64, 3)


# ---------------------------------------------------------------------------------- goal prior
def _prior_cfg(**kw):
    return _cfg(**{"tracer.goal_prior": "straight", **kw})


def _inputs(b=6, seed=0, size=32):
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 1, (b, size, size, 3)).astype(np.float32)
    goal = rng.uniform(-0.95, 0.95, (b, 2)).astype(np.float32)
    has_pose = np.arange(b) % 2 == 0
    return img, goal, has_pose


def _zero_head(params):
    p = jax.tree_util.tree_map(lambda x: x, params)
    p["train"]["head"]["l1"] = jax.tree_util.tree_map(jnp.zeros_like, p["train"]["head"]["l1"])
    return p


def test_zero_residual_is_exactly_the_straight_line_and_no_pose_is_the_papers_head():
    cfg = _prior_cfg()
    img, goal, has_pose = _inputs()
    params = tracer.init(jax.random.key(1), _tarch(cfg))
    out = np.asarray(tracer.apply(_zero_head(params), _tarch(cfg), img, goal_xy=goal, has_pose=has_pose))
    line = np.asarray(conventions.straight_line(goal, cfg.data.num_waypoints, _tarch(cfg).image_size))
    # the line itself: to float rounding (inside the jitted forward XLA may fuse start + t * (goal - start)
    # into an FMA, which the eager reference does not); the prior's addition at r = 0: exactly
    np.testing.assert_allclose(out[has_pose], line[has_pose], rtol=0, atol=2 ** -23)
    np.testing.assert_array_equal(out[~has_pose], 0.0)  # tanh(0): the paper's head with zero weights
    zero = jnp.zeros_like(jnp.asarray(line))
    np.testing.assert_array_equal(np.asarray(tracer.add_to_prior(jnp.asarray(line), zero)), line)
    np.testing.assert_array_equal(np.asarray(jax.jit(tracer.add_to_prior)(jnp.asarray(line), zero)), line)
    # with trained-looking (random) weights the rows without a pose are the paper's head's, exactly
    paper = replace(cfg, **{"tracer.goal_prior": "none"})
    a = np.asarray(tracer.apply(params, _tarch(cfg), img, goal_xy=goal, has_pose=has_pose))
    b = np.asarray(tracer.apply(params, _tarch(paper), img, goal_xy=goal, has_pose=has_pose))
    np.testing.assert_array_equal(a[~has_pose], b[~has_pose])
    assert not np.allclose(a[has_pose], b[has_pose])


def test_prior_value_is_tanh_space_addition_and_stays_bounded():
    s = np.linspace(-0.99, 0.99, 41)
    r = np.concatenate([np.linspace(-1.0, 1.0, 41), [-0.9999999, 0.9999999]])
    S, R = (np.asarray(v, np.float32) for v in np.meshgrid(s, r))
    got = np.asarray(tracer.add_to_prior(jnp.asarray(S), jnp.asarray(R)), np.float64)
    inner = np.abs(R) < 1
    want = np.tanh(np.arctanh(S.astype(np.float64)) + np.arctanh(np.where(inner, R, 0.0).astype(np.float64)))
    want = np.where(inner, want, np.sign(R))  # r = +-1: the border, whatever S
    # float32 rounding: a few eps on each term, amplified by the condition number |S r| / (1 + S r) of the
    # denominator where S r is near -1 (S = 0.99, r = -0.9999999: a few parts in 1e5)
    s64, r64 = S.astype(np.float64), R.astype(np.float64)
    kappa = np.abs(s64 * r64) / (1.0 + s64 * r64)
    tol = 4 * np.finfo(np.float32).eps * (1.0 + kappa) * (np.abs(s64) + np.abs(want - s64) + 1e-30)
    assert np.all(np.abs(got - want) <= tol)
    assert np.all(np.abs(got) <= 1.0)
    # a saturated head and goals on the image border: finite and in range, never NaN
    cfg = _prior_cfg()
    params = tracer.init(jax.random.key(2), _tarch(cfg))
    big = jax.tree_util.tree_map(lambda x: x * 1e4, params["train"]["head"])
    params = {**params, "train": {**params["train"], "head": big}}
    img, _, _ = _inputs(4)
    goal = np.array([[1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0]], np.float32)
    out = np.asarray(tracer.apply(params, _tarch(cfg), img, goal_xy=goal, has_pose=np.ones(4, bool)))
    assert np.all(np.isfinite(out)) and np.all(np.abs(out) <= 1.0)


def test_gradient_reaches_the_residual_with_its_closed_form_at_zero():
    cfg = _prior_cfg()
    img, goal, has_pose = _inputs()
    params = _zero_head(tracer.init(jax.random.key(3), _tarch(cfg)))
    ids, mask = np.zeros((6, 8), np.int32), np.zeros((6, 8), bool)

    def total(head_b):
        p = {**params, "train": {**params["train"], "head": {**params["train"]["head"],
                                                              "l1": {**params["train"]["head"]["l1"], "b": head_b}}}}
        out = tracer.forward(p, _tarch(cfg), jnp.asarray(img), jnp.asarray(ids), jnp.asarray(mask), jnp.asarray(goal),
                             jnp.zeros(6, bool), jnp.asarray(has_pose))
        return jnp.sum(out)

    g = np.asarray(jax.jit(jax.grad(total))(params["train"]["head"]["l1"]["b"]))
    # d out / d b at r = 0: tanh'(0) = 1 times d(S (+) r)/dr = 1 - S^2 (S = 0 without the pose)
    line = np.asarray(tracer.goal_prior(_tarch(cfg), jnp.asarray(goal), jnp.asarray(has_pose)), np.float64)
    np.testing.assert_allclose(g, np.sum(1.0 - line ** 2, axis=(0, 1)), rtol=1e-5)
    assert np.all(g > 0)  # every coordinate's residual gets a gradient, the pose rows' too


# --------------------------------------------------------------------------- adapter trace self-attention
def test_trace_self_attention_widens_a_waypoints_receptive_field_to_the_whole_trace():
    rng = np.random.default_rng(0)
    img = jnp.asarray(rng.uniform(0, 1, (32, 32, 3)).astype(np.float32))
    t0 = rng.uniform(-0.8, 0.8, (8, 2)).astype(np.float32)
    t1 = t0.copy()
    t1[5] += 0.3  # move one waypoint
    for flag in (False, True):
        cfg = make_tiny_cfg(**{"adapter.trace_self_attention": flag})
        params = adapter.init(jax.random.key(0), _aarch(cfg))
        assert ("self0" in params["trace"]) == flag
        delta = jax.jit(lambda t, p=params, c=_aarch(cfg): adapter.apply_one(p, c, img, t, 1)["delta"])
        d0, d1 = np.asarray(delta(jnp.asarray(t0))), np.asarray(delta(jnp.asarray(t1)))
        others = np.arange(8) != 5
        if flag:
            assert np.abs(d0[others] - d1[others]).max() > 1e-6
        else:  # the paper's queries: every other waypoint's residual is unchanged, exactly
            np.testing.assert_array_equal(d0[others], d1[others])
        assert np.abs(d0[5] - d1[5]).max() > 0


# ------------------------------------------------------------------------------- data.train_fraction
def test_train_fraction_subsets_are_nested_deterministic_and_used_by_both_stages():
    cfg = _cfg()
    ds = _Dataset(cfg)
    full = stages.train_indices(cfg, ds)
    np.testing.assert_array_equal(full, ds.split_indices("train"))
    subsets = {f: stages.train_indices(_cfg(**{"data.train_fraction": f}), ds) for f in (0.25, 0.5)}
    assert [len(subsets[f]) for f in (0.25, 0.5)] == [4, 8]
    assert set(subsets[0.25]) <= set(subsets[0.5]) <= set(full)
    np.testing.assert_array_equal(subsets[0.5], stages.train_indices(_cfg(**{"data.train_fraction": 0.5}), ds))
    other = stages.train_indices(_cfg(**{"data.train_fraction": 0.5, "data.train_subset_seed": 1}), ds)
    assert not np.array_equal(other, subsets[0.5])
    half = _cfg(**{"data.train_fraction": 0.5})
    plan = stages.stage1_plan(half, ds)
    assert set(plan[""]) == set(subsets[0.5]) and all(set(v) < set(subsets[0.5]) for k, v in plan.items() if k)
    np.testing.assert_array_equal(stages.stage2_train_rows(half, ds), subsets[0.5])


@pytest.mark.slow  # >= 10 s of the default tier on 2 cores (the tier's 5-minute budget)
def test_train_fraction_is_recorded_in_the_stage1_run(tmp_path):
    cfg = _cfg(**{"data.train_fraction": 0.5, "proposer.oof": "none", "tracer.image_size": 64})
    ds = _Dataset(cfg)
    final = stages.run_stage1(cfg, ds, tmp_path / "s1", progress=False)
    rec = json.loads((tmp_path / "s1" / "proposer.json").read_text())
    assert rec["train_fraction"] == 0.5 and sorted(rec["trained_on"]) == stages.train_indices(cfg, ds).tolist()
    assert final["train_scenes"] == 8 and final["train_fraction"] == 0.5 and "val_trace_mse" in final
    t, _ = stages.compute_t_init(cfg, ds, stage1_dir=tmp_path / "s1")
    assert t.shape == (len(ds), 8, 2) and np.all(np.abs(t) <= 1)


# ------------------------------------------------------------------------------ save / load / predict
@pytest.mark.slow  # >= 10 s of the default tier on 2 cores (the tier's 5-minute budget)
def test_saved_model_with_the_new_options_predicts_what_its_parts_give(tmp_path):
    cfg = _cfg(**{"tracer.image_size": 64, "tracer.goal_prior": "straight", "adapter.trace_self_attention": True,
                  "adapter.delta_max": 1.0})
    m = export.random_model(cfg, 0, proposer="vl_tracer")
    export.save_model(tmp_path / "model", cfg, m.adapter_params, m.tracer_params)
    model = export.load_model(tmp_path / "model")
    assert model.cfg == export.load_model(tmp_path / "model").cfg
    assert (model.cfg.tracer.image_size, model.cfg.tracer.goal_prior, model.cfg.adapter.trace_self_attention) == \
        (64, "straight", True)
    meta = json.loads((tmp_path / "model" / "model.json").read_text())
    assert meta["inputs"]["image"]["size"] == [64, 64] and meta["inputs"]["image"]["adapter_size"] == [32, 32]
    assert inference.image_size(model) == 64
    rng = np.random.default_rng(0)
    # a rendered image at the tracer's size (the benchmark passes the render-resolution image): the adapter's
    # in-graph copy is then the training copy's uint8 values (from a larger image, an area copy of an area
    # copy, within 1/255 a pixel of it)
    image = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    goal_px = [45.5, 20.5]
    pred = inference.predict(model, image, "go to the red car", goal_px, ["human", "bicycle"])
    # the oracle: the tracer on the cv2 copy at 64, the adapter on the cv2 copy at 32
    im64 = cv2.resize(image, (64, 64), interpolation=cv2.INTER_AREA).astype(np.float32)[None] / 255.0
    im32 = cv2.resize(image, (32, 32), interpolation=cv2.INTER_AREA).astype(np.float32)[None] / 255.0
    ids, mask, _ = inference.tokenize(model, ["go to the red car"])
    gxy = conventions.px_to_xy(np.asarray([goal_px]), 64, 64).astype(np.float32)
    t_init = np.asarray(tracer.apply(model.tracer_params, model.tracer_arch, im64, ids, mask, gxy))
    np.testing.assert_allclose(pred["t_init"][0], t_init[0], atol=1e-5)
    refine = jax.jit(lambda e: adapter.apply(model.adapter_params, model.adapter_arch, im32, t_init, e)["trace"])
    for k, e in enumerate((0, 3)):
        want = refine(jnp.array([e]))
        np.testing.assert_allclose(pred["trace"][0, k], np.asarray(want)[0], atol=1e-5)
    # the model's inputs are at the tracer's size: a 32 px float image is refused by name
    rows, _ = inference.prepare_rows(model, image, None, goal_px, ["human"])
    assert rows[0].shape == (1, 64, 64, 3)
    with pytest.raises(ValueError, match=r"images: expected float32 \[B, 64, 64, 3\]"):
        inference.make_infer_fn(model, jit=False)(im32, *rows[1:])
    # StableHLO with a symbolic batch: the in-graph adapter copy exports too, and gives the live numbers
    paths = export.export_stablehlo(model, tmp_path / "hlo")
    exp = jax.export.deserialize(bytearray(paths["stablehlo"].read_bytes()))
    rows2, _ = inference.prepare_rows(model, [image, image[::-1]], ["go to the red car", None], [goal_px, None],
                                      ["wheeled"])
    got, live = exp.call(*rows2), inference.cached_infer_fn(model)(*rows2)
    np.testing.assert_allclose(np.asarray(got["trace"]), np.asarray(live["trace"]), atol=1e-6)


# ------------------------------------------------------------------------------------------- reach
def test_reach_shares_and_quantiles_match_a_brute_force_loop():
    rng = np.random.default_rng(0)
    m, e, n = 7, 3, 5
    labels = rng.uniform(-1, 1, (m, e, n, 2))
    t_init = rng.uniform(-1, 1, (m, n, 2))
    valid = rng.uniform(size=(m, e)) < 0.7
    need = reach.needed_residual(labels, t_init)
    dm = 0.6
    beyond_w, beyond_t, vals = [], [], []
    for i in range(m):
        for j in range(e):
            if not valid[i, j]:
                continue
            per = [max(abs(labels[i, j, k, 0] - t_init[i, k, 0]), abs(labels[i, j, k, 1] - t_init[i, k, 1]))
                   for k in range(n)]
            vals += per
            beyond_w += [v > dm for v in per]
            beyond_t.append(any(v > dm for v in per))
    s = reach.summarize(need, valid, dm)
    assert s["pairs"] == int(valid.sum())
    assert s["waypoints_beyond"] == pytest.approx(np.mean(beyond_w), abs=1e-12)
    assert s["traces_beyond"] == pytest.approx(np.mean(beyond_t), abs=1e-12)
    assert s["needed_max"] == pytest.approx(max(vals), abs=1e-12)
    assert s["needed_q50"] == pytest.approx(float(np.median(vals)), abs=1e-12)
    assert reach.summarize(need, np.zeros_like(valid), dm) == {"pairs": 0}


# --------------------------------------------------------------------------------- experiment configs
def test_v2_configs_load_and_each_pair_shares_its_stage1():
    root = Path(__file__).resolve().parents[1] / "experiments" / "results"
    v2 = load_config(root / "crosstracer_cpu_v2.toml")
    assert (v2.tracer.image_size, v2.tracer.goal_prior, v2.adapter.trace_self_attention) == (128, "straight", True)
    assert tracer.num_visual_tokens(_tarch(v2)) == 16  # 5 convs on 128 px: the sequence of crosstracer_cpu.toml
    assert tracer.num_visual_tokens(_tarch(load_config(root / "crosstracer_cpu_v2_8x8.toml"))) == 64
    assert tracer.num_visual_tokens(_tarch(load_config(root / "crosstracer_cpu_v2_no_128px.toml"))) == 16
    off = {"128px": ("tracer", "image_size", 0), "prior": ("tracer", "goal_prior", "none"),
           "reach": ("adapter", "trace_self_attention", False)}
    for name, (table, key, value) in off.items():
        cfg = load_config(root / f"crosstracer_cpu_v2_no_{name}.toml")
        assert getattr(getattr(cfg, table), key) == value
        results.check_shared_stage1(cfg, load_config(root / f"crosstracer_cpu_v2_no_{name}_goal_pose.toml"))
    for stem in ("crosstracer_cpu_v2", "crosstracer_cpu_v2_8x8", "crosstracer_v2"):
        results.check_shared_stage1(load_config(root / f"{stem}.toml"), load_config(root / f"{stem}_goal_pose.toml"))
    paper = load_config(root / "paper_literal.toml")  # the literal setting keeps the paper's model
    assert (paper.tracer.image_size, paper.tracer.goal_prior, paper.adapter.trace_self_attention,
            paper.adapter.delta_max, paper.data.train_fraction) == (0, "none", False, 0.5, 1.0)
    with pytest.raises(ValueError, match="tracer.goal_prior = 'none'.*share the stage 1"):
        results.check_shared_stage1(v2, replace(v2, **{"tracer.goal_prior": "none", "tracer.use_goal_pose": True}))


@pytest.mark.slow  # >= 10 s of the default tier on 2 cores (the tier's 5-minute budget)
def test_learning_curve_trains_each_fraction_and_hands_the_val_traces_to_the_selection_hook(tmp_path):
    cfg = _cfg(**{"tracer.eval_every": 1})
    ds = _Dataset(cfg)
    (tmp_path / "c.toml").write_text(to_toml(cfg))
    seen = {}

    def selection(samples, traces_px):
        seen[len(seen)] = np.asarray(traces_px)
        return {"accuracy": float(np.mean(traces_px[:, -1, 0] < ds.resolution / 2))}

    rep = results.learning_curve(tmp_path / "c.toml", ds, tmp_path / "lc", (1.0, 0.5), progress=False,
                                 selection_fn=selection)
    assert [r["fraction"] for r in rep["rows"]] == [0.5, 1.0] and [r["train_scenes"] for r in rep["rows"]] == [8, 16]
    for k, r in enumerate(rep["rows"]):
        run = tmp_path / "lc" / f"frac{r['fraction']:g}" / "stage1"
        final = json.loads((run / "final_metrics.json").read_text())
        assert r["val_trace_mse"] == final["val_trace_mse"] and final["train_fraction"] == r["fraction"]
        assert not (run / "fold_0").exists()  # the deployed proposer only
        # the hook got the val traces of that run's proposer, in render-resolution pixels
        sub = replace(cfg, **{"data.train_fraction": r["fraction"], "proposer.oof": "none"})
        t = stage1_predict(sub, ds, run)
        np.testing.assert_allclose(seen[k], (t + 1.0) / 2.0 * ds.resolution, atol=1e-4)
        assert r["object_selection"]["accuracy"] == pytest.approx(np.mean(seen[k][:, -1, 0] < ds.resolution / 2))
    assert "| 0.5 | 8 |" in (tmp_path / "lc" / "learning_curve.md").read_text()


def stage1_predict(cfg, ds, run):
    params = stages.load_stage1(cfg, run)
    ids, mask = stage1.tokenize_instructions(cfg, [m["instruction"] for m in ds.meta("val")])
    data = {"rgb64": stages.tracer_images(cfg, ds, "val"), "input_ids": ids, "text_mask": mask}
    return stage1.predict_tinit(params, cfg, data, has_text=True, has_pose=False)


def test_reach_of_a_run_counts_the_stage2_training_rows_per_embodiment(tmp_path):
    cfg = _cfg(**{"data.train_fraction": 0.5})
    ds = _Dataset(cfg)
    rng = np.random.default_rng(1)
    t_init = rng.uniform(-0.9, 0.9, (len(ds), 8, 2)).astype(np.float32)
    np.savez(tmp_path / "t_init.npz", t_init=t_init)
    (tmp_path / "config.toml").write_text(to_toml(cfg))
    ds.layers["label_status"][ds.split_indices("train")[0], 2] = conventions.NO_PATH  # one unlabeled pair
    rep = reach.reach(tmp_path, ds, splits=("train", "val"))
    rows = stages.stage2_train_rows(cfg, ds)  # the 50 % subset
    for split, idx in (("train", rows), ("val", ds.split_indices("val"))):
        for e, name in enumerate(cfg.data.embodiments):
            ok = [i for i in idx if ds.layers["label_status"][i, e] == conventions.OK]
            need = [np.abs(ds.layers["ref_traces"][i, e] - t_init[i]).max(-1) for i in ok]
            got = rep["splits"][split][name]
            assert got["pairs"] == len(ok)
            assert got["traces_beyond"] == pytest.approx(np.mean([n.max() > 0.5 for n in need]), abs=1e-12)
            assert got["waypoints_beyond"] == pytest.approx(np.mean(np.concatenate(need) > 0.5), abs=1e-12)
