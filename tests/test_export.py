"""Model directories (safetensors + model.json), StableHLO, ONNX and the PyTorch reference.

Oracles: the live JAX functions (``adapter.apply``, ``inference.make_infer_fn``) for the deserialised
StableHLO and the ONNX models run by onnxruntime, and an independent PyTorch implementation
(``bench/torch_reference.py``, ``from_model_dir``) for the saved adapter weights.
"""

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import make_tiny_cfg
from safetensors.numpy import load_file, save_file

from ctjax import pytree
from ctjax.models import adapter, nn
from ctjax import cli
from ctjax.deploy import export, inference
from ctjax.config import from_dict

ROOT = Path(__file__).resolve().parents[1]
TINY_BACKBONE = "random:vocab_size=30522,hidden=32,layers=1,heads=2,intermediate=64,max_position=64"


def straight_cfg(**changes):
    return make_tiny_cfg(**{"proposer.kind": "straight", **changes})


def tracer_cfg(**changes):
    return make_tiny_cfg(**{"tracer.backbone": TINY_BACKBONE, "tracer.max_text_len": 8, **changes})


@pytest.fixture(scope="module")
def vl_model_dir(tmp_path_factory):
    """A run directory RUN with RUN/model/ holding a tiny VL-Tracer + CE-Adapter model."""
    cfg = tracer_cfg()
    m = export.random_model(cfg, 0, proposer="vl_tracer")
    run = tmp_path_factory.mktemp("run")
    export.save_model(run / "model", cfg, m.adapter_params, m.tracer_params)
    return run


@pytest.fixture(scope="module")
def vl_model(vl_model_dir):
    return export.load_model(vl_model_dir)


def _adapter_oracle(model):
    """``adapter.apply`` jitted (the eager vmap would compile op by op); weights as arguments."""
    fn = jax.jit(adapter.apply, static_argnums=1)
    return lambda im, t, e: fn(model.adapter_params, model.adapter_arch, im, t, e)


def _rows(model, b, seed=0):
    rng = np.random.default_rng(seed)
    images = [(rng.random((40, 52, 3)) * 255).astype(np.uint8) for _ in range(b)]
    instr = ["go to the red door on the left", None, "follow the sidewalk"][:b] + ["walk ahead"] * max(0, b - 3)
    goals = [[10.0, 20.0], None, [40.0, 5.5]][:b] + [None] * max(0, b - 3)
    rows, _ = inference.prepare_rows(model, images, instr, goals, ["wheeled"])
    rows[-1] = (np.arange(b) % 4).astype(np.int32)
    return rows


# ------------------------------------------------------------------------------------ model directory
def test_save_load_round_trip_straight(tmp_path):
    cfg = straight_cfg()
    m = export.random_model(cfg, 1)
    export.save_model(tmp_path, cfg, m.adapter_params)
    meta = json.loads((tmp_path / "model.json").read_text())
    assert meta["proposer"]["kind"] == "straight" and meta["embodiments"] == list(cfg.data.embodiments)
    assert meta["inputs"]["trace"]["to_pixels"] == "u = (x + 1) / 2 * W, v = (y + 1) / 2 * H"
    assert meta["inputs"]["image"]["size"] == [32, 32] and meta["inputs"]["num_waypoints"] == 8
    assert from_dict(tomllib.loads(meta["config_toml"])) == cfg
    assert not (tmp_path / "tracer.safetensors").exists()
    flat = load_file(str(tmp_path / "adapter.safetensors"))
    want = pytree.flatten_params(m.adapter_params)
    assert set(flat) == set(want) and "encoder.stage0.block0.conv1.w" in flat
    for k, v in want.items():
        np.testing.assert_array_equal(flat[k], np.asarray(v), err_msg=k)
    loaded = export.load_model(tmp_path)
    assert loaded.proposer == "straight" and loaded.cfg == cfg and loaded.tracer_params is None
    for k, v in pytree.flatten_params(loaded.adapter_params).items():
        np.testing.assert_array_equal(np.asarray(v), np.asarray(want[k]), err_msg=k)


def test_vl_tracer_model_stores_only_trainable_subtree(vl_model_dir, vl_model):
    mdir = vl_model_dir / "model"
    tracer_keys = set(load_file(str(mdir / "tracer.safetensors")))
    assert tracer_keys == set(pytree.flatten_params(export.tracer_train_template(vl_model.cfg)))
    assert not any(k.startswith(("frozen", "embeddings", "layers.")) for k in tracer_keys)
    # a random test backbone cannot be referenced, so it is stored separately (never inside tracer.*)
    assert set(load_file(str(mdir / "backbone.safetensors"))) == set(
        pytree.flatten_params(export.backbone_template(vl_model.cfg)))
    assert export.resolve_model_dir(vl_model_dir) == mdir
    assert vl_model.proposer == "vl_tracer" and set(vl_model.tracer_params) == {"frozen", "train"}


def test_minilm_backbone_is_referenced_not_copied(tmp_path):
    cfg = make_tiny_cfg(**{"tracer.backbone": "minilm", "tracer.max_text_len": 8})
    ap = export.random_params(export.adapter_template(cfg), 0)
    tp = export.random_params(export.tracer_train_template(cfg), 1)
    export.save_model(tmp_path, cfg, ap, tp)
    meta = json.loads((tmp_path / "model.json").read_text())
    assert meta["proposer"]["backbone"] == "minilm" and "backbone" not in meta["files"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adapter.safetensors", "model.json", "tracer.safetensors"]
    assert (tmp_path / "tracer.safetensors").stat().st_size < 10_000_000  # MiniLM itself is ~90 MB
    m = export.load_model(tmp_path)
    word = m.tracer_params["frozen"]["embeddings"]["word"]["table"]
    assert word.shape == (30522, 384)


def _corrupt(mdir: Path, edit):
    flat = load_file(str(mdir / "adapter.safetensors"))
    edit(flat)
    save_file(flat, str(mdir / "adapter.safetensors"))


@pytest.mark.parametrize(
    "edit, names",
    [
        (lambda f: f.pop("trace.pos"), ["missing keys", "trace.pos"]),
        (lambda f: f.__setitem__("trace.extra.w", np.zeros(3, np.float32)), ["unexpected keys", "trace.extra.w"]),
        (lambda f: f.__setitem__("robot_emb", np.zeros((5, 32), np.float32)),
         ["misshapen keys", "robot_emb: expected (4, 32), got (5, 32)"]),
        (lambda f: f.__setitem__("ln_vis.scale", f["ln_vis.scale"].astype(np.float16)), ["wrong dtypes", "ln_vis.scale"]),
    ],
)
def test_load_rejects_bad_keys_by_name(tmp_path, edit, names):
    cfg = straight_cfg()
    export.save_model(tmp_path, cfg, export.random_model(cfg, 0).adapter_params)
    _corrupt(tmp_path, edit)
    with pytest.raises(ValueError, match="sha256"):
        export.load_model(tmp_path)
    with pytest.raises(ValueError) as exc:
        export.load_model(tmp_path, verify=False)
    for n in names:
        assert n in str(exc.value)


def test_save_rejects_wrong_tree_and_unreferenceable_backbone(tmp_path):
    cfg = straight_cfg()
    ap = export.random_params(export.adapter_template(cfg), 0)
    ap["trace"]["pos"] = np.zeros((9, 32), np.float32)
    with pytest.raises(ValueError, match=r"trace\.pos: expected \(8, 32\), got \(9, 32\)"):
        export.save_model(tmp_path / "a", cfg, ap)
    cfg = tracer_cfg()
    m = export.random_model(cfg, 0, proposer="vl_tracer")
    with pytest.raises(ValueError, match="cannot be referenced"):
        export.save_model(tmp_path / "b", cfg, m.adapter_params, m.tracer_params["train"])
    with pytest.raises(FileNotFoundError, match="not a model directory"):
        export.load_model(tmp_path)


def test_cli_safetensors_export_copies_verified_model(vl_model_dir, vl_model, tmp_path):
    assert cli.main(["export", str(vl_model_dir), "--format", "safetensors", "--out", str(tmp_path / "st")]) == 0
    copy = export.load_model(tmp_path / "st")
    a, b = pytree.flatten_params(copy.tracer_params), pytree.flatten_params(vl_model.tracer_params)
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), atol=1e-5, rtol=1e-5, err_msg=k)


# ------------------------------------------------------------------------------------------- StableHLO
@pytest.mark.slow  # >= 10 s of the default tier on 2 cores (the tier's 5-minute budget)
def test_stablehlo_symbolic_batch_matches_live_function(vl_model_dir, vl_model, tmp_path):
    assert cli.main(["export", str(vl_model_dir), "--format", "stablehlo", "--out", str(tmp_path)]) == 0
    desc = json.loads((tmp_path / "crosstracer.json").read_text())
    assert [i["name"] for i in desc["inputs"]] == list(inference.INPUT_NAMES)
    assert desc["inputs"][0]["shape"] == ["b", "32", "32", "3"] and desc["inputs"][-1]["dtype"] == "int32"
    assert (tmp_path / "crosstracer.mlir.bc").stat().st_size > 0
    exp = jax.export.deserialize(bytearray((tmp_path / "crosstracer.stablehlo").read_bytes()))
    live = inference.cached_infer_fn(vl_model)
    for b in (1, 2):
        rows = _rows(vl_model, b, seed=b)
        got, want = exp.call(*rows), live(*rows)
        assert got["trace"].shape == (b, 8, 2)
        np.testing.assert_allclose(np.asarray(got["trace"]), np.asarray(want["trace"]), atol=1e-6)
        np.testing.assert_allclose(np.asarray(got["t_init"]), np.asarray(want["t_init"]), atol=1e-6)
    # the refinement is real: the adapter moved the proposer's trace, differently per embodiment
    assert np.abs(np.asarray(want["trace"]) - np.asarray(want["t_init"])).max() > 1e-3


# --------------------------------------------------------------------------------- PyTorch reference
@pytest.mark.parametrize("changes", [{}, {"adapter.stem_stride": 1, "adapter.robot_token": False,
                                          "adapter.blocks_per_stage": (2, 1)}])
def test_torch_reference_reproduces_adapter(tmp_path, changes):
    torch = pytest.importorskip("torch")
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        from torch_reference import from_model_dir
    finally:
        sys.path.remove(str(ROOT / "bench"))
    cfg = straight_cfg(**changes)
    export.save_model(tmp_path, cfg, export.random_model(cfg, 7).adapter_params)
    model = export.load_model(tmp_path)
    net = from_model_dir(tmp_path).eval()
    rng = np.random.default_rng(1)
    im = rng.random((3, 32, 32, 3), dtype=np.float32)
    t = rng.uniform(-0.9, 0.9, (3, 8, 2)).astype(np.float32)
    e = np.array([0, 2, 3], np.int32)
    want = _adapter_oracle(model)(im, t, e)
    with torch.no_grad():
        got = net(torch.from_numpy(im), torch.from_numpy(t), torch.from_numpy(e))
    for k in ("trace", "cost_map", "alpha"):
        assert float(np.abs(got[k].numpy() - np.asarray(want[k])).max()) <= 1e-4, k
    assert float(np.abs(np.asarray(want["delta"])).max()) > 1e-2  # the residual path is exercised


# ----------------------------------------------------------------------------------------------- ONNX
def test_onnx_matches_onnxruntime(vl_model_dir, vl_model, tmp_path):
    pytest.importorskip("jax2onnx")
    ort = pytest.importorskip("onnxruntime")
    assert cli.main(["export", str(vl_model_dir), "--format", "onnx", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "onnx_export.json").read_text())
    assert report["ce_adapter"] and report["crosstracer"], report["errors"]
    sess = ort.InferenceSession(report["ce_adapter"], providers=["CPUExecutionProvider"])
    full = ort.InferenceSession(report["crosstracer"], providers=["CPUExecutionProvider"])
    live = inference.cached_infer_fn(vl_model)
    oracle = _adapter_oracle(vl_model)
    rng = np.random.default_rng(2)
    for b in (1, 2):
        im = rng.random((b, 32, 32, 3), dtype=np.float32)
        t = rng.uniform(-1, 1, (b, 8, 2)).astype(np.float32)
        e = (np.arange(b) + 1).astype(np.int32) % 4
        got = sess.run(None, {"images": im, "t_init": t, "embodiments": e})
        want = oracle(im, t, e)
        for k, g in zip(("trace", "cost_map", "alpha"), got):
            assert float(np.abs(g - np.asarray(want[k])).max()) <= 1e-4, (b, k)
        rows = _rows(vl_model, b, seed=10 + b)
        got = full.run(None, dict(zip(inference.INPUT_NAMES, rows)))
        want = live(*rows)
        assert float(np.abs(got[0] - np.asarray(want["trace"])).max()) <= 1e-4
        assert float(np.abs(got[1] - np.asarray(want["t_init"])).max()) <= 1e-4


def test_core_modules_never_import_flax():
    code = ("import sys, ctjax, ctjax.deploy.export, ctjax.deploy.serve, ctjax.deploy.inference, ctjax.deploy.client, ctjax.deploy.predict, "
            "ctjax.deploy.export_onnx; bad = [m for m in ('flax', 'jax2onnx', 'optax', 'equinox', 'onnx', 'torch') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr


def test_save_warns_when_the_proposer_is_silently_replaced(tmp_path):
    cfg = make_tiny_cfg()  # proposer.kind = "vl_tracer", but no tracer params given
    with pytest.warns(UserWarning, match="straight lines"):
        export.save_model(tmp_path, cfg, export.random_model(cfg, 0).adapter_params)
    assert export.load_model(tmp_path).proposer == "straight"


@pytest.mark.parametrize("agnostic", [False, True])
def test_gather_free_robot_embedding_is_exact(agnostic):
    """The converter-friendly one-hot selection (used for ONNX) gives the same outputs (up to XLA fusion
    rounding) as ``adapter.apply``."""
    m = export.random_model(straight_cfg(**{"adapter.embodiment_agnostic": agnostic}), 0)
    rng = np.random.default_rng(0)
    im = rng.random((3, 32, 32, 3), dtype=np.float32)
    t = rng.uniform(-1, 1, (3, 8, 2)).astype(np.float32)
    e = np.array([0, 1, 3], np.int32)
    a = jax.jit(lambda *x: inference.adapter_rows(m, *x, gather_free=True))(im, t, e)
    b = _adapter_oracle(m)(im, t, e)
    for k in ("trace", "cost_map", "alpha"):
        np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), atol=1e-5, rtol=1e-5, err_msg=k)
