"""Integrity of checkpoints, model directories and StableHLO exports (issue 17).

Oracle: the bytes as written. Every corruption below (bit flips in data and headers, truncations,
appended bytes, deleted, swapped or replaced files, edited or resealed manifests, path escapes,
unparsable JSON) must be refused with an error naming the damaged file; none may load. The valid
originals load and give back exactly the arrays that were saved, so the checks are not refusing
everything.
"""

import json
import shutil
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_tiny_cfg

from ctjax import pytree
from ctjax import checkpoint
from ctjax.training import stage2 as train
from ctjax import cli
from ctjax.deploy import export
from ctjax.models import nn
from ctjax.checkpoint import IntegrityError

TINY_BACKBONE = "random:vocab_size=30522,hidden=32,layers=1,heads=2,intermediate=64,max_position=64"


# ------------------------------------------------------------------------------------------ helpers
def _tree(seed):
    rng = np.random.default_rng(seed)
    return {"params": {"w": jnp.asarray(rng.normal(size=(64, 8)), jnp.float32),
                       "b": jnp.asarray(rng.normal(size=(8,)), jnp.float32)},
            "step": jnp.asarray(seed, jnp.int32), "key": jax.random.key(seed)}


def _same(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert np.array_equal(np.asarray(x), np.asarray(y))


def _flip(path: Path, offset: int):
    b = bytearray(path.read_bytes())
    b[offset % len(b)] ^= 0x40
    path.write_bytes(bytes(b))


def _truncate(path: Path, n: int):
    path.write_bytes(path.read_bytes()[:n])


def _edit_json(path: Path, fn, *, reseal: bool):
    meta = json.loads(path.read_text())
    fn(meta)
    if reseal:
        meta = checkpoint.seal(meta)
    path.write_text(json.dumps(meta))


def _header_len(path: Path) -> int:
    return 8 + int.from_bytes(path.read_bytes()[:8], "little")


def _replace_with_dir(path: Path):
    path.unlink()
    path.mkdir()


@pytest.fixture(scope="module")
def ckpt_src(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    checkpoint.save(d, 10, _tree(10), metadata={"config": "name = 'a'"})
    checkpoint.save(d, 20, _tree(20), metadata={"config": "name = 'a'"})
    return d


ST, JS = "step_00000020.safetensors", "step_00000020.json"
ST10 = "step_00000010.safetensors"

# (id, corruption of DIR, the file the error must name)
CKPT_CORRUPTIONS = [
    ("flip-data-middle", lambda d: _flip(d / ST, _header_len(d / ST) + 700), ST),
    ("flip-data-last-byte", lambda d: _flip(d / ST, -1), ST),
    ("flip-data-first-byte", lambda d: _flip(d / ST, _header_len(d / ST)), ST),
    ("flip-header-length", lambda d: _flip(d / ST, 1), ST),
    ("flip-header-json", lambda d: _flip(d / ST, 20), ST),
    ("truncate-empty", lambda d: _truncate(d / ST, 0), ST),
    ("truncate-7", lambda d: _truncate(d / ST, 7), ST),
    ("truncate-half", lambda d: _truncate(d / ST, (d / ST).stat().st_size // 2), ST),
    ("truncate-last-byte", lambda d: _truncate(d / ST, (d / ST).stat().st_size - 1), ST),
    ("append-byte", lambda d: (d / ST).write_bytes((d / ST).read_bytes() + b"\0"), ST),
    ("delete-tensors", lambda d: (d / ST).unlink(), ST),
    ("tensors-of-older-step", lambda d: shutil.copyfile(d / ST10, d / ST), ST),
    ("tensors-is-a-directory", lambda d: _replace_with_dir(d / ST), ST),
    ("json-truncated", lambda d: _truncate(d / JS, (d / JS).stat().st_size // 2), JS),
    ("json-empty", lambda d: _truncate(d / JS, 0), JS),
    ("json-binary", lambda d: (d / JS).write_bytes(b"\x00\xff\xfe garbage"), JS),
    ("json-invalid-utf8", lambda d: (d / JS).write_bytes(b'{"step": "\xff"}'), JS),
    ("json-a-list", lambda d: (d / JS).write_text("[1, 2]"), JS),
    ("json-deeply-nested", lambda d: (d / JS).write_text("[" * 100_000 + "]" * 100_000), JS),
    ("json-is-a-directory", lambda d: _replace_with_dir(d / JS), JS),
    ("json-step-edited", lambda d: _edit_json(d / JS, lambda m: m.update(step=21), reseal=False), JS),
    ("json-config-edited", lambda d: _edit_json(d / JS, lambda m: m["metadata"].update(config="x"), reseal=False), JS),
    ("json-sha-edited", lambda d: _edit_json(d / JS, lambda m: m["files"]["safetensors"].update(sha256="0" * 64),
                                             reseal=False), JS),
    ("json-checksum-removed", lambda d: _edit_json(d / JS, lambda m: m.pop("manifest_sha256"), reseal=False), JS),
    ("json-files-removed-resealed", lambda d: _edit_json(d / JS, lambda m: m.pop("files"), reseal=True), JS),
    ("json-path-escape-resealed", lambda d: _edit_json(
        d / JS, lambda m: m["files"]["safetensors"].update(file="../" + ST), reseal=True), JS),
    ("json-version-resealed", lambda d: _edit_json(d / JS, lambda m: m.update(version=99), reseal=True), JS),
    ("json-step-resealed", lambda d: _edit_json(d / JS, lambda m: m.update(step=10), reseal=True), JS),
    ("json-sha-resealed", lambda d: _edit_json(d / JS, lambda m: m["files"]["safetensors"].update(sha256="a" * 64),
                                               reseal=True), ST),
    ("json-size-resealed", lambda d: _edit_json(d / JS, lambda m: m["files"]["safetensors"].update(bytes=5),
                                                reseal=True), ST),
    ("json-keys-resealed", lambda d: _edit_json(d / JS, lambda m: m["keys"].pop(), reseal=True), ST),
    ("json-flip-char", lambda d: _flip(d / JS, (d / JS).stat().st_size // 2), JS),
]


@pytest.mark.parametrize("name, corrupt, culprit", CKPT_CORRUPTIONS, ids=[c[0] for c in CKPT_CORRUPTIONS])
def test_corrupted_checkpoint_is_refused_naming_the_file(ckpt_src, tmp_path, name, corrupt, culprit):
    d = tmp_path / "ckpt"
    shutil.copytree(ckpt_src, d)
    restored, meta = checkpoint.restore(d, _tree(0), 20)  # the original verifies and is exact
    _same(restored, _tree(20))
    corrupt(d)
    with pytest.raises(IntegrityError) as e:
        checkpoint.restore(d, _tree(0))
    assert str(d / culprit) in str(e.value), str(e.value)
    # and what to do: the older step still verifies
    assert "newest step that verifies is 10" in str(e.value) and checkpoint.ENV_FALLBACK in str(e.value)


def test_fallback_skips_the_damaged_step_with_a_warning(ckpt_src, tmp_path, monkeypatch):
    d = tmp_path / "ckpt"
    shutil.copytree(ckpt_src, d)
    _flip(d / ST, -1)
    with pytest.warns(UserWarning, match=f"skipping checkpoint step 20: {d / ST}"):
        tree, meta = checkpoint.restore(d, _tree(0), fallback=True)
    assert meta["step"] == 10
    _same(tree, _tree(10))
    monkeypatch.setenv(checkpoint.ENV_FALLBACK, "1")  # the same, asked for through the environment
    with pytest.warns(UserWarning, match="skipping checkpoint step 20"):
        assert checkpoint.restore(d, _tree(0))[1]["step"] == 10
    _flip(d / ST10, -1)  # nothing verifies: refused, naming the newest file
    with pytest.raises(IntegrityError, match="No step .* verifies"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        checkpoint.restore(d, _tree(0))


def test_checkpoint_without_checksums_is_refused_unless_allowed(ckpt_src, tmp_path, monkeypatch):
    d = tmp_path / "ckpt"
    shutil.copytree(ckpt_src, d)
    _edit_json(d / JS, lambda m: [m.pop(k) for k in ("manifest_sha256", "files", "format", "version")], reseal=False)
    with pytest.raises(IntegrityError, match="written without checksums") as e:
        checkpoint.restore(d, _tree(0))
    assert str(d / JS) in str(e.value)
    monkeypatch.setenv(checkpoint.ENV_ALLOW_UNVERIFIED, "1")
    with pytest.warns(UserWarning, match="loaded unverified"):
        tree, _ = checkpoint.restore(d, _tree(0))
    _same(tree, _tree(20))


def test_finished_run_is_not_resumed_or_reexported_from_a_damaged_checkpoint(tmp_path, monkeypatch):
    """``fit`` on a finished run restores its last checkpoint (``run_stage2`` then writes RUN/model from
    it): a damaged one stops ``fit`` before anything is trained or exported. The state template is
    replaced by a small tree (``init_state`` of even the tiny config compiles for a minute on a busy
    2-core machine); the restore path is ``fit``'s own."""
    cfg = make_tiny_cfg(**{"train.steps": 10, "train.ckpt_every": 10})
    monkeypatch.setattr(train, "init_state", lambda cfg, key: _tree(0))
    run = tmp_path / "run"
    checkpoint.save(run / "ckpt", 10, _tree(10), metadata=train.checkpoint_metadata(cfg))
    st = run / "ckpt" / "step_00000010.safetensors"
    _flip(st, -3)
    with pytest.raises(IntegrityError) as e:
        train.fit(cfg, None, run, progress=False)  # data is never touched: the restore comes first
    assert str(st) in str(e.value) and "sha256" in str(e.value)
    assert not (run / "model").exists()


# ---------------------------------------------------------------------------------------------- models
@pytest.fixture(scope="module")
def model_src(tmp_path_factory):
    cfg = make_tiny_cfg(**{"tracer.backbone": TINY_BACKBONE, "tracer.max_text_len": 8})
    m = export.random_model(cfg, 3, proposer="vl_tracer")
    d = tmp_path_factory.mktemp("model")
    export.save_model(d, cfg, m.adapter_params, m.tracer_params)
    assert sorted(p.name for p in d.iterdir()) == ["adapter.safetensors", "backbone.safetensors", "model.json",
                                                  "tracer.safetensors"]
    return d, m


AD, TR, BB, MJ = "adapter.safetensors", "tracer.safetensors", "backbone.safetensors", "model.json"

MODEL_CORRUPTIONS = [
    ("flip-adapter-data", lambda d: _flip(d / AD, -5), AD),
    ("flip-adapter-header", lambda d: _flip(d / AD, 30), AD),
    ("flip-tracer-data", lambda d: _flip(d / TR, -9), TR),
    ("flip-backbone-data", lambda d: _flip(d / BB, -17), BB),
    ("truncate-adapter", lambda d: _truncate(d / AD, 100), AD),
    ("truncate-backbone-empty", lambda d: _truncate(d / BB, 0), BB),
    ("append-tracer", lambda d: (d / TR).write_bytes((d / TR).read_bytes() + b"x"), TR),
    ("delete-tracer", lambda d: (d / TR).unlink(), TR),
    ("adapter-replaced-by-tracer", lambda d: shutil.copyfile(d / TR, d / AD), AD),
    ("model-json-truncated", lambda d: _truncate(d / MJ, 300), MJ),
    ("model-json-garbage", lambda d: (d / MJ).write_bytes(b"\x89PNG not json"), MJ),
    ("model-json-deeply-nested", lambda d: (d / MJ).write_text('{"a": ' + "[" * 50_000 + "]" * 50_000 + "}"), MJ),
    ("model-json-config-edited", lambda d: _edit_json(
        d / MJ, lambda m: m.update(config_toml=m["config_toml"].replace("num_waypoints = 8", "num_waypoints = 9")),
        reseal=False), MJ),
    ("model-json-embodiments-swapped", lambda d: _edit_json(
        d / MJ, lambda m: m.update(embodiments=m["embodiments"][::-1]), reseal=False), MJ),
    ("model-json-checksum-removed", lambda d: _edit_json(d / MJ, lambda m: m.pop("manifest_sha256"), reseal=False), MJ),
    ("model-json-path-escape-resealed", lambda d: _edit_json(
        d / MJ, lambda m: m["files"]["adapter"].update(file="../adapter.safetensors"), reseal=True), MJ),
    ("model-json-sha-resealed", lambda d: _edit_json(
        d / MJ, lambda m: m["files"]["tracer"].update(sha256="b" * 64), reseal=True), TR),
    ("model-json-bad-toml-resealed", lambda d: _edit_json(
        d / MJ, lambda m: m.update(config_toml="[data\nimage_size = "), reseal=True), MJ),
    ("model-json-files-dropped-resealed", lambda d: _edit_json(d / MJ, lambda m: m["files"].pop("tracer"), reseal=True),
     MJ),
]


@pytest.mark.parametrize("name, corrupt, culprit", MODEL_CORRUPTIONS, ids=[c[0] for c in MODEL_CORRUPTIONS])
def test_corrupted_model_is_refused_naming_the_file(model_src, tmp_path, name, corrupt, culprit):
    src, _ = model_src
    d = tmp_path / "model"
    shutil.copytree(src, d)
    corrupt(d)
    with pytest.raises(IntegrityError) as e:
        export.load_model(d)
    assert str(d / culprit) in str(e.value), str(e.value)


def test_valid_model_loads_exactly_and_version_1_warns(model_src, tmp_path):
    src, m = model_src
    got = export.load_model(src)
    for a, b in ((got.adapter_params, m.adapter_params), (got.tracer_params, m.tracer_params)):
        fa, fb = pytree.flatten_params(a), pytree.flatten_params(b)
        assert fa.keys() == fb.keys() and all(np.array_equal(np.asarray(fa[k]), np.asarray(fb[k])) for k in fa)
    d = tmp_path / "v1"
    shutil.copytree(src, d)
    _edit_json(d / MJ, lambda meta: (meta.pop("manifest_sha256"), meta.update(version=1)), reseal=False)
    with pytest.warns(UserWarning, match="version-1 model directory"):
        export.load_model(d)
    new = tmp_path / "v2"  # the safetensors export writes a version-2 copy, which loads without a warning
    with pytest.warns(UserWarning, match="version-1"):
        export.export_model(d, new, "safetensors")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert export.load_model(new).meta["version"] == export.VERSION
    _flip(d / AD, -5)  # a version-1 model still has per-file checksums
    with pytest.raises(IntegrityError, match="sha256"):
        export.load_model(d)


def test_cli_export_refuses_a_damaged_model(model_src, tmp_path):
    src, _ = model_src
    d = tmp_path / "model"
    shutil.copytree(src, d)
    _flip(d / TR, -9)
    with pytest.raises(IntegrityError, match=str(d / TR)):
        export.export_model(d, tmp_path / "out", "safetensors")
    assert not (tmp_path / "out" / MJ).exists()


# ------------------------------------------------------------------------------------------- StableHLO
@pytest.fixture(scope="module")
def hlo_src(tmp_path_factory):
    cfg = make_tiny_cfg(**{"proposer.kind": "straight"})
    model = export.random_model(cfg, 0)
    d = tmp_path_factory.mktemp("hlo")
    export.export_stablehlo(model, d)
    return d


HLO, BC, HJ = "crosstracer.stablehlo", "crosstracer.mlir.bc", "crosstracer.json"
HLO_CORRUPTIONS = [
    ("flip-stablehlo", lambda d: _flip(d / HLO, (d / HLO).stat().st_size // 3), HLO),
    ("truncate-stablehlo", lambda d: _truncate(d / HLO, 64), HLO),
    ("flip-bytecode", lambda d: _flip(d / BC, 100), BC),
    ("json-edited", lambda d: _edit_json(d / HJ, lambda m: m.update(embodiments=["human"]), reseal=False), HJ),
    ("json-deleted", lambda d: (d / HJ).unlink(), HJ),
    ("json-path-escape-resealed", lambda d: _edit_json(
        d / HJ, lambda m: m["files"].update({"../x": {"file": "../x", "bytes": 1, "sha256": "0" * 64}}), reseal=True), HJ),
]


@pytest.mark.parametrize("name, corrupt, culprit", HLO_CORRUPTIONS, ids=[c[0] for c in HLO_CORRUPTIONS])
def test_corrupted_stablehlo_is_refused_naming_the_file(hlo_src, tmp_path, name, corrupt, culprit):
    d = tmp_path / "hlo"
    shutil.copytree(hlo_src, d)
    assert export.load_stablehlo(d).in_avals[0].shape[1:] == (32, 32, 3)  # the original verifies
    corrupt(d)
    with pytest.raises(IntegrityError) as e:
        export.load_stablehlo(d)
    assert str(d / culprit) in str(e.value), str(e.value)


def test_onnx_report_lists_checksums(tmp_path):
    """``onnx_export.json`` is sealed like the others (written by ``ctjax.deploy.export_onnx`` with
    ``checkpoint.seal``; jax2onnx itself is optional): ``verify_export`` accepts it and refuses a flip."""
    (tmp_path / "ce_adapter.onnx").write_bytes(b"onnx-bytes" * 100)
    rep = {"ce_adapter": str(tmp_path / "ce_adapter.onnx"), "crosstracer": None, "errors": {},
           "files": {"ce_adapter.onnx": checkpoint.file_entry("ce_adapter.onnx", b"onnx-bytes" * 100)}}
    (tmp_path / "onnx_export.json").write_text(json.dumps(checkpoint.seal(rep)))
    assert set(export.verify_export(tmp_path)) == {"ce_adapter.onnx"}
    _flip(tmp_path / "ce_adapter.onnx", 7)
    with pytest.raises(IntegrityError, match=str(tmp_path / "ce_adapter.onnx")):
        export.verify_export(tmp_path)


def test_corruption_set_is_large_enough():
    assert len(CKPT_CORRUPTIONS) + len(MODEL_CORRUPTIONS) + len(HLO_CORRUPTIONS) >= 30


def test_cli_serve_refuses_a_damaged_model(model_src, tmp_path, capsys):
    src, _ = model_src
    d = tmp_path / "model"
    shutil.copytree(src, d)
    _truncate(d / AD, 10)
    try:  # the command line's error boundary turns it into one line and exit 2 (where it is in place)
        rc = cli.main(["serve", str(d), "--port", "0", "--no-warmup"])
    except IntegrityError as e:
        rc, msg = None, str(e)
    else:
        msg = capsys.readouterr().err
        assert rc == 2 and "Traceback" not in msg
    assert str(d / AD) in msg
