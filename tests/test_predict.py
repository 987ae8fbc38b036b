"""Full inference function and host-side predict: geometry, resizing, tokenization, pixel conversion.

Oracles: NumPy straight lines and pixel formulas of docs/architecture.md, cv2.INTER_AREA + the model
functions (``tracer.apply``, ``adapter.apply``) called directly on the same inputs.
"""

import json

import cv2
import jax
import numpy as np
import pytest
from conftest import make_tiny_cfg

from ctjax.models import adapter, backbone, bert, tracer
from ctjax import cli, conventions
from ctjax.deploy import export, inference
from ctjax.config import replace

APPLY = jax.jit(adapter.apply, static_argnums=1)  # the oracle, weights as arguments
TINY_BACKBONE = "random:vocab_size=30522,hidden=32,layers=1,heads=2,intermediate=64,max_position=64"


@pytest.fixture(scope="module")
def straight_model():
    return export.random_model(make_tiny_cfg(**{"proposer.kind": "straight"}), 3)


@pytest.fixture(scope="module")
def vl_model():
    cfg = make_tiny_cfg(**{"tracer.backbone": TINY_BACKBONE, "tracer.max_text_len": 8})
    return export.random_model(cfg, 4, proposer="vl_tracer")


def _image(h, w, seed=0):
    return (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)


def test_pixel_conventions():
    # pixel (row r, col c) has centre u = c + 0.5, v = r + 0.5; x = column, y = row
    xy = conventions.px_to_xy([[0.5, 0.5], [99.5, 49.5], [50.0, 25.0]], 100, 50)
    np.testing.assert_allclose(xy, [[-0.99, -0.98], [0.99, 0.98], [0.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(conventions.xy_to_px(xy, 100, 50), [[0.5, 0.5], [99.5, 49.5], [50.0, 25.0]], atol=1e-4)


def test_straight_proposer_runs_from_bottom_centre_to_goal(straight_model):
    im = _image(32, 32)
    goal = [7.5, 4.5]
    out = inference.predict(straight_model, im, None, goal, ["human"])
    want = np.linspace([16.0, 31.5], goal, 8)  # bottom centre u = W/2, v = H - 0.5
    np.testing.assert_allclose(out["t_init_px"][0], want, atol=1e-4)
    # on a non-square image the same normalised line lands in that image's pixels
    out2 = inference.predict(straight_model, _image(48, 80), None, [60.0, 12.0], ["human"])
    np.testing.assert_allclose(out2["t_init_px"][0, -1], [60.0, 12.0], atol=1e-4)
    np.testing.assert_allclose(out2["t_init_px"][0, 0], [40.0, 48 - 48 / 64], atol=1e-4)


def test_predict_equals_model_functions_on_resized_image(straight_model):
    m = straight_model
    im = _image(45, 70, seed=1)
    goal = [50.0, 10.0]
    out = inference.predict(m, im, "ignored by the straight proposer", goal, ["legged", "bicycle"])
    assert out["trace"].shape == (1, 2, 8, 2) and out["embodiments"] == ["legged", "bicycle"]
    small = cv2.resize(im, (32, 32), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    g = np.array([2 * 50.0 / 70 - 1, 2 * 10.0 / 45 - 1], np.float32)
    start = np.array([0.0, 1 - 1 / 32], np.float32)
    t_init = start + np.linspace(0, 1, 8)[:, None] * (g - start)
    want = APPLY(m.adapter_params, m.adapter_arch, np.stack([small, small]), np.stack([t_init, t_init]).astype(np.float32),
                 np.array([1, 3]))
    np.testing.assert_allclose(out["trace"][0], np.asarray(want["trace"]), atol=1e-5)
    u = (np.asarray(want["trace"])[..., 0] + 1) / 2 * 70
    v = (np.asarray(want["trace"])[..., 1] + 1) / 2 * 45
    np.testing.assert_allclose(out["trace_px"][0], np.stack([u, v], -1), atol=1e-3)
    assert not np.allclose(out["trace"][0, 0], out["trace"][0, 1], atol=1e-4)  # embodiments differ


def test_vl_tracer_pipeline_matches_direct_calls(vl_model):
    m = vl_model
    ims = [_image(32, 32, 2), _image(64, 48, 3)]
    instr = ["go to the red door", None]
    goals = [None, [10.0, 20.0]]
    out = inference.predict(m, ims, instr, goals, ["wheeled"])
    ids, mask = bert.tokenize(["go to the red door"], backbone.tokenizer_dir(m.tracer_arch.backbone), 8)
    ids = np.concatenate([ids, np.zeros_like(ids)])
    mask = np.concatenate([mask, np.zeros_like(mask)])
    small = np.stack([cv2.resize(i, (32, 32), interpolation=cv2.INTER_AREA) for i in ims]).astype(np.float32) / 255
    goal_xy = np.array([[0, 0], [2 * 10 / 48 - 1, 2 * 20 / 64 - 1]], np.float32)
    t_init = jax.jit(tracer.apply, static_argnums=1)(
        m.tracer_params, m.tracer_arch, small, ids, mask, goal_xy, np.array([True, False]), np.array([False, True]))
    np.testing.assert_allclose(out["t_init"], np.asarray(t_init), atol=1e-5)
    want = APPLY(m.adapter_params, m.adapter_arch, small, t_init, np.array([2, 2]))
    np.testing.assert_allclose(out["trace"][:, 0], np.asarray(want["trace"]), atol=1e-5)


def test_absent_language_ignores_token_contents(vl_model):
    fn = inference.cached_infer_fn(vl_model)
    rows, _ = inference.prepare_rows(vl_model, [_image(32, 32, 5)], [None], [[3.0, 4.0]], ["human"])
    a = fn(*rows)
    rows[1] = np.full_like(rows[1], 1000)  # garbage ids, but has_text is false
    b = fn(*rows)
    np.testing.assert_array_equal(np.asarray(a["trace"]), np.asarray(b["trace"]))


def test_without_adapter_the_trace_is_t_init():
    cfg = replace(make_tiny_cfg(**{"proposer.kind": "straight"}), use_adapter=False)
    m = export.random_model(cfg, 0)
    out = inference.predict(m, _image(32, 32), None, [5.0, 5.0], ["human", "bicycle"])
    np.testing.assert_array_equal(out["trace"][0, 0], out["t_init"][0])
    np.testing.assert_array_equal(out["trace"][0, 1], out["t_init"][0])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(goal_px=[40.0, 3.0]), r"goal_px: \[40.0, 3.0\] lies outside the 32x32 image"),
        (dict(goal_px=[3.0, 3.0], embodiments=["hovercraft"]), r"embodiment: unknown 'hovercraft'"),
        (dict(goal_px=None), "goal_px: required .* straight-line proposer"),
        (dict(goal_px=[1.0, 2.0], image=np.zeros((32, 32, 3), np.float32)), "image: expected uint8"),
        (dict(goal_px=[1.0, 2.0], image=np.zeros((32, 32, 2), np.uint8)), r"image: expected uint8 HxWx3"),
        (dict(goal_px=[[1.0, 2.0], [1.0, 2.0]]), r"goal_px: expected one \[x, y\] pixel .* per image \(1\)"),
    ],
)
def test_predict_errors_name_the_field(straight_model, kwargs, match):
    image = kwargs.pop("image", _image(32, 32))
    with pytest.raises(ValueError, match=match):
        inference.predict(straight_model, image, None, **kwargs)


def test_infer_fn_checks_shapes_by_name(straight_model):
    fn = inference.make_infer_fn(straight_model)
    rows, _ = inference.prepare_rows(straight_model, [_image(32, 32)], None, [[1.0, 1.0]], ["human"])
    bad = list(rows)
    bad[3] = np.zeros((1, 3), np.float32)
    with pytest.raises(ValueError, match=r"goal_xy: expected .* shape \[1, 2\]"):
        fn(*bad)
    bad = list(rows)
    bad[6] = np.array([7], np.int32)
    with pytest.raises(ValueError, match=r"embodiments: ids must be in 0..3"):
        fn(*bad)


def test_cli_predict_prints_and_writes_json(tmp_path, straight_model, capsys):
    export.save_model(tmp_path / "run" / "model", straight_model.cfg, straight_model.adapter_params)
    im = _image(40, 60, 9)
    cv2.imwrite(str(tmp_path / "a.png"), im[..., ::-1])
    rc = cli.main(["predict", str(tmp_path / "run"), "--image", str(tmp_path / "a.png"), "--goal", "30", "8",
                   "--embodiment", "wheeled", "legged", "--json", str(tmp_path / "out.json")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "wheeled" in text and "trace_px" in text and "(60x40" in text
    doc = json.loads((tmp_path / "out.json").read_text())
    pred = doc["predictions"][0]
    want = inference.predict(export.load_model(tmp_path / "run"), im, None, [30.0, 8.0], ["wheeled", "legged"])
    np.testing.assert_allclose(pred["traces"]["legged"]["trace_px"], want["trace_px"][0, 1], atol=1e-4)
    np.testing.assert_allclose(pred["t_init_px"][-1], [30.0, 8.0], atol=1e-3)
    rc = cli.main(["predict", str(tmp_path / "run"), "--image", str(tmp_path / "missing.png"), "--goal", "1", "1"])
    assert rc == 2 and "missing.png" in capsys.readouterr().err
