"""One error boundary for every verb: bad input gives exit status 2 and one line naming the thing, no
traceback, never a silent accept; `--debug` / CTJAX_DEBUG=1 show the traceback.

Every case runs `ctjax.cli.main([...])` in this process and fails before any heavy work (argument, config
or dataset validation), so the whole set takes seconds. The oracle of each case is the exit status (2, not
0), the absence of "Traceback" and a last stderr line `ctjax ...: error: ...` holding the named field.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from ctjax import errors
from ctjax.cli import main
from data_pipeline import dataset as D

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "experiments" / "paper.toml"
N, SHARD, RES, TRAIN_RES = 6, 3, 32, 64


def _write_dataset(root: Path, labels: bool = True) -> Path:
    """A tiny valid dataset through the real writer (manifest, 2 shards, optional labels layer)."""
    rng = np.random.default_rng(0)
    root.mkdir(parents=True)
    D.write_manifest(root, {"schema": D.SCHEMA, "num_samples": N, "shard_size": SHARD, "resolution": RES,
                            "train_resolution": TRAIN_RES, "generator": {"synthetic": True},
                            "splits": {"train": [0, 1, 2, 3], "val": [4], "test": [5]}, "shards": [],
                            "layer_fields": {}})
    for k in range(N // SHARD):
        n = SHARD
        base = {"rgb": rng.integers(0, 255, (n, RES, RES, 3), dtype=np.uint8),
                "rgb64": rng.integers(0, 255, (n, TRAIN_RES, TRAIN_RES, 3), dtype=np.uint8),
                "seg": np.full((n, RES, RES), 2, np.uint8), "depth": np.ones((n, RES, RES), np.float32),
                "start_px": np.tile([RES / 2, RES - 1.0], (n, 1)).astype(np.float32),
                "goal_px": rng.uniform(2, RES - 2, (n, 2)).astype(np.float32),
                "index": np.arange(k * SHARD, k * SHARD + n, dtype=np.int64)}
        meta = [{"index": int(i), "instruction": "go to the bench", "split": "train", "categories": [],
                 "layout": "street"} for i in base["index"]]
        D.add_shard_to_manifest(root, D.write_shard(root, k, base, meta))
        if labels:
            D.write_layer(root, k, "labels", {
                "cost_maps": rng.uniform(0, 1, (n, 4, TRAIN_RES, TRAIN_RES)).astype(np.float32),
                "ref_traces": rng.uniform(-1, 1, (n, 4, 8, 2)).astype(np.float32),
                "label_status": np.zeros((n, 4), np.int8),
                "agnostic_traces": rng.uniform(-1, 1, (n, 8, 2)).astype(np.float32),
                "agnostic_status": np.zeros(n, np.int8)}, attrs={"embodiments": ["human", "legged", "wheeled", "bicycle"]})
    return root


def _variant(src: Path, dst: Path, edit) -> Path:
    shutil.copytree(src, dst)
    m = json.loads((dst / D.MANIFEST).read_text())
    edit(m, dst)
    if m is not None:
        (dst / D.MANIFEST).write_text(json.dumps(m))
    return dst


def _flip(p: Path):
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))


#: manifest / file damage -> the field the refusal names
DAMAGE = {
    "escaping_name": (lambda m, d: m["shards"][1].update(name="../outside"), "shards[1].name"),
    "edited_num": (lambda m, d: m["shards"][1].update(num=2), "shards[1].num"),
    "num_samples": (lambda m, d: m.update(num_samples=5), "shards[1].num"),
    "unsorted_split": (lambda m, d: m["splits"].update(train=[1, 0, 2, 3]), "splits.train"),
    "duplicate_index": (lambda m, d: m["splits"].update(train=[0, 1, 1, 3]), "splits.train"),
    "negative_index": (lambda m, d: m["splits"].update(train=[-1, 0, 1]), "splits.train"),
    "index_out_of_range": (lambda m, d: m["splits"].update(test=[5, 6]), "splits.test"),
    "overlapping_splits": (lambda m, d: m["splits"].update(val=[3, 4]), "splits.val"),
    "schema": (lambda m, d: m.update(schema=2), "schema 2"),
    "missing_shard": (lambda m, d: shutil.rmtree(d / "shard-00001"), "shard-00001 is missing"),
    "missing_record": (lambda m, d: m["shards"].pop(), "1 of 2 shards"),
    "truncated_base": (lambda m, d: (d / "shard-00000" / "base.npz").write_bytes(
        (d / "shard-00000" / "base.npz").read_bytes()[:1000]), "base.npz has 1000 bytes"),
    "flipped_byte": (lambda m, d: _flip(d / "shard-00000" / "base.npz"), "fails its SHA-256"),
    "no_checksum": (lambda m, d: m["shards"][0]["sha256"].pop("meta.json"), "shards[0].sha256"),
    "bad_layer_name": (lambda m, d: m["shards"][0].update(layers=["../x"]), "shards[0].layers"),
    "shards_not_a_list": (lambda m, d: m.update(shards={}), "shards"),
}


@pytest.fixture(scope="module")
def P(tmp_path_factory):
    t = tmp_path_factory.mktemp("cli_errors")

    class Paths:
        pass

    p = Paths()
    p.t = t
    p.data = _write_dataset(t / "data")
    p.unlabeled = _write_dataset(t / "unlabeled", labels=False)
    for name, (edit, _) in DAMAGE.items():
        _variant(p.data, t / f"bad_{name}", edit)
    (t / "bad_json").mkdir()
    (t / "bad_json" / D.MANIFEST).write_text("{not json")
    (t / "empty").mkdir()
    (t / "a_file").write_text("x")
    (t / "img_dir").mkdir()
    (t / "not_an_image.png").write_text("not a png")
    import cv2

    cv2.imwrite(str(t / "ok.png"), np.zeros((8, 8, 3), np.uint8))
    (t / "bad_costs.toml").write_text("[params\nc_obs = ")

    def cfg(name, body):
        (t / f"{name}.toml").write_text(f'base = "{PAPER}"\n[proposer]\nkind = "straight"\n' + body)
        return str(t / f"{name}.toml")

    p.cfg = cfg
    cfg("ok", "")
    (t / "syntax.toml").write_text("[train\nsteps = ")
    (t / "loop_a.toml").write_text('base = "loop_b.toml"\n')
    (t / "loop_b.toml").write_text('base = "loop_a.toml"\n')
    (t / "missing_base.toml").write_text('base = "nowhere.toml"\n')
    for d, body in (("abl", ""), ("abl_bad", "[train]\nckpt_every = 0\n")):
        (t / d).mkdir()
        (t / d / "one.toml").write_text(f'base = "{PAPER}"\n' + body)
    _write_navitrace(t)
    return p


def _write_navitrace(t: Path):
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    import cv2

    from ctjax.eval import navitrace as nt

    def png(img):
        return cv2.imencode(".png", img)[1].tobytes()

    img_t = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    trace_t = pa.list_(pa.list_(pa.list_(pa.float64())))
    schema = pa.schema([("sample_id", pa.string()), ("task", pa.string()), ("embodiments", pa.list_(pa.string())),
                        ("image", img_t), ("segmentation_mask", img_t),
                        ("ground_truth", pa.struct([(n, trace_t) for n in nt.NAVITRACE_NAMES])),
                        ("category", pa.list_(pa.string()))])
    gt = [[[24.0, 39.0], [24.0, 5.0]]]
    row = {"sample_id": "s1", "task": "Go.", "embodiments": ["Human", "Legged Robot"],
           "image": {"bytes": png(np.zeros((40, 48, 3), np.uint8)), "path": None},
           "segmentation_mask": {"bytes": png(np.full((40, 48), 11, np.uint8)), "path": None},
           "ground_truth": {"Human": gt, "Legged Robot": gt, "Wheeled Robot": None, "Bicycle": None},
           "category": ["Visibility"]}
    pq.write_table(pa.Table.from_pylist([row], schema=schema), t / "nt.parquet")
    pred = np.array([[20.0, 39.0], [22.0, 5.0]])
    R = nt.PredictionRow
    nt.write_predictions(t / "unknown_id.tsv", [R("s2", "Human", ["Visibility"], prediction=pred)])
    nt.write_predictions(t / "hidden.tsv", [R("s1", "Bicycle", ["Visibility"], prediction=pred)])
    nt.write_predictions(t / "dup.tsv", [R("s1", "Human", ["Visibility"], prediction=pred),
                                         R("s1", "Legged Robot", ["Visibility"], prediction=pred),
                                         R("s1", "Human", ["Visibility"], prediction=pred)])
    (t / "no_columns.tsv").write_text("a\tb\n1\t2\n")


def _C(**kw):  # noqa: N802 - a config case: TOML body for [section] keys
    return kw


CASES: list[tuple[str, object, str]] = [
    # ---- top level
    ("no_verb", lambda P: [], ""),
    ("unknown_verb", lambda P: ["bogus"], "invalid choice"),
    # ---- generate
    ("gen_num_0", lambda P: ["generate", "--num", "0", "--out", str(P.t / "g")], "--num"),
    ("gen_num_neg", lambda P: ["generate", "--num", "-3", "--out", str(P.t / "g")], "--num"),
    ("gen_num_text", lambda P: ["generate", "--num", "many", "--out", str(P.t / "g")], "--num"),
    ("gen_no_out", lambda P: ["generate", "--num", "4"], "--out"),
    ("gen_resolution", lambda P: ["generate", "--num", "4", "--out", str(P.t / "g"), "--resolution", "4"], "resolution"),
    ("gen_shard_size", lambda P: ["generate", "--num", "4", "--out", str(P.t / "g"), "--shard-size", "0"], "--shard-size"),
    ("gen_train_res", lambda P: ["generate", "--num", "4", "--out", str(P.t / "g"), "--train-resolution", "2"],
     "train_resolution"),
    ("gen_chunk", lambda P: ["generate", "--num", "4", "--out", str(P.t / "g"), "--chunk", "0"], "--chunk"),
    ("gen_seed", lambda P: ["generate", "--num", "4", "--out", str(P.t / "g"), "--seed", "-1"], "--seed"),
    ("gen_workers_neg", lambda P: ["generate", "--num", "4", "--out", str(P.t / "g"), "--workers", "-1"], "--workers"),
    ("gen_workers_text", lambda P: ["generate", "--num", "4", "--out", str(P.t / "g"), "--workers", "lots"], "--workers"),
    ("gen_shards_one", lambda P: ["generate", "--num", "4", "--out", str(P.t / "g"), "--shards", "3"], "--shards"),
    ("gen_shards_text", lambda P: ["generate", "--num", "4", "--out", str(P.t / "g"), "--shards", "a:b"], "--shards"),
    ("gen_shards_reversed", lambda P: ["generate", "--num", "4", "--out", str(P.t / "g"), "--shards", "5:2"], "--shards"),
    ("gen_shards_beyond", lambda P: ["generate", "--num", "4", "--out", str(P.t / "g"), "--shards", "0:99"], "shards"),
    ("gen_layouts", lambda P: ["generate", "--num", "4", "--out", str(P.t / "g"), "--layouts", "moon"], "--layouts"),
    ("gen_layouts_empty", lambda P: ["generate", "--num", "4", "--out", str(P.t / "g"), "--layouts", ","], "--layouts"),
    ("gen_out_file", lambda P: ["generate", "--num", "4", "--out", str(P.t / "a_file")], "not a folder"),
    ("gen_other_settings", lambda P: ["generate", "--num", "4", "--out", str(P.data), "--resolution", "32"],
     "different settings"),
    # ---- label
    ("label_missing", lambda P: ["label", "--data", str(P.t / "nowhere")], "no such dataset directory"),
    ("label_file", lambda P: ["label", "--data", str(P.t / "a_file")], "not a directory"),
    ("label_empty", lambda P: ["label", "--data", str(P.t / "empty")], "no manifest.json"),
    ("label_bad_json", lambda P: ["label", "--data", str(P.t / "bad_json")], "corrupt JSON"),
    ("label_workers", lambda P: ["label", "--data", str(P.data), "--workers", "0"], "--workers"),
    ("label_batch", lambda P: ["label", "--data", str(P.data), "--batch", "0"], "--batch"),
    ("label_chunk", lambda P: ["label", "--data", str(P.data), "--chunk", "-2"], "--chunk"),
    ("label_iterations", lambda P: ["label", "--data", str(P.data), "--iterations", "0"], "--iterations"),
    ("label_early_stop", lambda P: ["label", "--data", str(P.data), "--early-stop", "-1"], "--early-stop"),
    ("label_preset", lambda P: ["label", "--data", str(P.data), "--preset", "slow"], "--preset"),
    ("label_costs_missing", lambda P: ["label", "--data", str(P.data), "--costs", str(P.t / "no.toml")], "--costs"),
    ("label_costs_syntax", lambda P: ["label", "--data", str(P.data), "--costs", str(P.t / "bad_costs.toml")],
     "bad_costs.toml"),
    # ---- viz
    ("viz_num", lambda P: ["viz", "--data", str(P.data), "--out", str(P.t / "v"), "--num", "0"], "--num"),
    ("viz_split", lambda P: ["viz", "--data", str(P.data), "--out", str(P.t / "v"), "--split", "dev"], "split"),
    ("viz_out_file", lambda P: ["viz", "--data", str(P.data), "--out", str(P.t / "a_file")], "--out"),
    ("viz_missing", lambda P: ["viz", "--data", str(P.t / "nowhere"), "--out", str(P.t / "v")], "nowhere"),
    # ---- train: flags
    ("train_steps_0", lambda P: ["train", P.cfg("ok", ""), "--data", str(P.data), "--out", str(P.t / "r"),
                                 "--steps", "0"], "--steps"),
    ("train_steps_neg", lambda P: ["train", P.cfg("ok", ""), "--data", str(P.data), "--out", str(P.t / "r"),
                                   "--steps", "-5"], "--steps"),
    ("train_stage", lambda P: ["train", P.cfg("ok", ""), "--data", str(P.data), "--out", str(P.t / "r"),
                               "--stage", "3"], "--stage"),
    ("train_no_data", lambda P: ["train", P.cfg("ok", ""), "--out", str(P.t / "r")], "--data"),
    ("train_data_missing", lambda P: ["train", P.cfg("ok", ""), "--data", str(P.t / "nowhere"), "--out",
                                      str(P.t / "r")], "nowhere"),
    ("train_unlabeled", lambda P: ["train", P.cfg("ok", ""), "--data", str(P.unlabeled), "--out", str(P.t / "r")],
     "not labeled"),
    ("train_config_missing", lambda P: ["train", str(P.t / "none.toml"), "--data", str(P.data), "--out",
                                        str(P.t / "r")], "config file not found"),
    ("train_config_folder", lambda P: ["train", str(P.t / "empty"), "--data", str(P.data), "--out", str(P.t / "r")],
     "config file not found"),
    ("train_config_syntax", lambda P: ["train", str(P.t / "syntax.toml"), "--data", str(P.data), "--out",
                                       str(P.t / "r")], "invalid TOML"),
    ("train_config_loop", lambda P: ["train", str(P.t / "loop_a.toml"), "--data", str(P.data), "--out",
                                     str(P.t / "r")], "circular"),
    ("train_config_base", lambda P: ["train", str(P.t / "missing_base.toml"), "--data", str(P.data), "--out",
                                     str(P.t / "r")], "nowhere.toml"),
]

#: config bodies -> the key the refusal names (each also names the file)
CONFIGS = {
    "unknown_key": ("[train]\nstepz = 3\n", "train.stepz"),
    "lr_negative": ("[optim]\nlr = -1.0\n", "optim.lr"),
    "lr_zero": ("[optim]\nlr = 0.0\n", "optim.lr"),
    "lr_nan": ("[optim]\nlr = nan\n", "optim.lr"),
    "lr_inf": ("[optim]\nlr = inf\n", "optim.lr"),
    "tracer_lr": ("[tracer]\nlr = 0.0\n", "tracer.lr"),
    "steps_zero": ("[train]\nsteps = 0\n", "train.steps"),
    "steps_negative": ("[train]\nsteps = -5\n", "train.steps"),
    "tracer_steps": ("[tracer]\nsteps = 0\n", "tracer.steps"),
    "batch_zero": ("[train]\nbatch_size = 0\n", "train.batch_size"),
    "tracer_batch": ("[tracer]\nbatch_size = -1\n", "tracer.batch_size"),
    "ckpt_every": ("[train]\nckpt_every = 0\n", "train.ckpt_every"),
    "log_every": ("[train]\nlog_every = 0\n", "train.log_every"),
    "eval_every": ("[train]\neval_every = 0\n", "train.eval_every"),
    "chunk_steps": ("[train]\nchunk_steps = 0\n", "train.chunk_steps"),
    "keep_checkpoints": ("[train]\nkeep_checkpoints = 0\n", "train.keep_checkpoints"),
    "warmup": ("[optim]\nwarmup_steps = -1\n", "optim.warmup_steps"),
    "embodiment_unknown": ('[data]\nembodiments = ["human", "tank"]\n', "data.embodiments"),
    "embodiment_empty": ("[data]\nembodiments = []\n", "data.embodiments"),
    "embodiment_twice": ('[data]\nembodiments = ["human", "human"]\n', "data.embodiments"),
    "embodiment_type": ("[data]\nembodiments = [1, 2]\n", "data.embodiments"),
    "image_size_zero": ("[data]\nimage_size = 0\n", "data.image_size"),
    "image_size_odd": ("[data]\nimage_size = 60\n", "data.image_size"),
    "lr_type": ('[optim]\nlr = "fast"\n', "optim.lr"),
    "steps_float": ("[train]\nsteps = 1.5\n", "train.steps"),
    # fit to the data (checked once the dataset is open)
    "image_size_vs_data": ("[data]\nimage_size = 32\n", "data.image_size"),
    "embodiments_vs_labels": ('[data]\nembodiments = ["human", "legged"]\n', "data.embodiments"),
    "embodiment_order_vs_labels": ('[data]\nembodiments = ["legged", "human", "wheeled", "bicycle"]\n',
                                   "data.embodiments"),
}
for _name, (_body, _key) in CONFIGS.items():
    CASES.append((f"config_{_name}", (lambda body, name: lambda P: [
        "train", P.cfg(f"c_{name}", body), "--data", str(P.data), "--out", str(P.t / f"run_{name}")])(_body, _name),
        _key))
for _name, (_, _field) in DAMAGE.items():
    CASES.append((f"viz_{_name}", (lambda name: lambda P: [
        "viz", "--data", str(P.t / f"bad_{name}"), "--out", str(P.t / f"v_{name}"), "--no-rrd"])(_name), _field))
for _name in ("escaping_name", "edited_num", "unsorted_split", "flipped_byte", "no_checksum"):
    CASES.append((f"label_{_name}", (lambda name: lambda P: [
        "label", "--data", str(P.t / f"bad_{name}"), "--force", "--no-progress"])(_name), DAMAGE[_name][1]))
    CASES.append((f"train_{_name}", (lambda name: lambda P: [
        "train", P.cfg("ok", ""), "--data", str(P.t / f"bad_{name}"), "--out", str(P.t / "r")])(_name),
        DAMAGE[_name][1]))
CASES += [
    # ---- predict
    ("predict_run_missing", lambda P: ["predict", str(P.t / "norun"), "--image", str(P.t / "ok.png")],
     "not a model directory"),
    ("predict_image_folder", lambda P: ["predict", str(P.t / "norun"), "--image", str(P.t / "img_dir")],
     "is a folder"),
    ("predict_image_missing", lambda P: ["predict", str(P.t / "norun"), "--image", str(P.t / "no.png")],
     "does not exist"),
    ("predict_image_not_image", lambda P: ["predict", str(P.t / "norun"), "--image", str(P.t / "not_an_image.png")],
     "not a readable image"),
    ("predict_json_missing_folder", lambda P: ["predict", str(P.t / "norun"), "--image", str(P.t / "ok.png"),
                                               "--json", str(P.t / "no_dir" / "out.json")], "--json"),
    ("predict_json_folder", lambda P: ["predict", str(P.t / "norun"), "--image", str(P.t / "ok.png"),
                                       "--json", str(P.t / "empty")], "--json"),
    ("predict_goal_nan", lambda P: ["predict", str(P.t / "norun"), "--image", str(P.t / "ok.png"),
                                    "--goal", "nan", "3"], "--goal"),
    ("predict_goal_text", lambda P: ["predict", str(P.t / "norun"), "--image", str(P.t / "ok.png"),
                                     "--goal", "x", "3"], "--goal"),
    ("predict_no_image", lambda P: ["predict", str(P.t / "norun")], "--image"),
    # ---- eval
    ("eval_batch_0", lambda P: ["eval", "--baselines-only", "--data", str(P.data), "--batch-size", "0"],
     "--batch-size"),
    ("eval_max_samples_neg", lambda P: ["eval", "--baselines-only", "--data", str(P.data), "--max-samples", "-1"],
     "--max-samples"),
    ("eval_max_samples_0", lambda P: ["eval", "--baselines-only", "--data", str(P.data), "--max-samples", "0"],
     "--max-samples"),
    ("eval_trials", lambda P: ["eval", "--baselines-only", "--data", str(P.data), "--trials", "0"], "--trials"),
    ("eval_cl_samples", lambda P: ["eval", "--baselines-only", "--data", str(P.data), "--closed-loop-samples", "0"],
     "--closed-loop-samples"),
    ("eval_score_res", lambda P: ["eval", "--baselines-only", "--data", str(P.data), "--score-resolution", "0"],
     "--score-resolution"),
    ("eval_rerun", lambda P: ["eval", "--baselines-only", "--data", str(P.data), "--rerun", "-1"], "--rerun"),
    ("eval_no_data", lambda P: ["eval", "--baselines-only"], "--data"),
    ("eval_data_missing", lambda P: ["eval", "--baselines-only", "--data", str(P.t / "nowhere")], "nowhere"),
    ("eval_split", lambda P: ["eval", "--baselines-only", "--data", str(P.data), "--split", "dev"], "dev"),
    ("eval_no_run", lambda P: ["eval", "--data", str(P.data)], "RUN is required"),
    ("eval_run_missing", lambda P: ["eval", str(P.t / "norun"), "--data", str(P.data)], "norun"),
    ("eval_damaged_data", lambda P: ["eval", "--baselines-only", "--data", str(P.t / "bad_unsorted_split")],
     "splits.train"),
    ("nt_no_data", lambda P: ["eval", "--navitrace-predictions", str(P.t / "dup.tsv")], "--navitrace-data"),
    ("nt_missing_tsv", lambda P: ["eval", "--navitrace-predictions", str(P.t / "none.tsv"), "--navitrace-data",
                                  str(P.t / "nt.parquet")], "none.tsv"),
    ("nt_unknown_id", lambda P: ["eval", "--navitrace-predictions", str(P.t / "unknown_id.tsv"), "--navitrace-data",
                                 str(P.t / "nt.parquet"), "--out", str(P.t / "nt_o")], "'s2'"),
    ("nt_hidden_gt", lambda P: ["eval", "--navitrace-predictions", str(P.t / "hidden.tsv"), "--navitrace-data",
                                str(P.t / "nt.parquet"), "--out", str(P.t / "nt_o")], "'Bicycle'"),
    ("nt_duplicate_rows", lambda P: ["eval", "--navitrace-predictions", str(P.t / "dup.tsv"), "--navitrace-data",
                                     str(P.t / "nt.parquet"), "--out", str(P.t / "nt_o")], "row 3"),
    ("nt_columns", lambda P: ["eval", "--navitrace-predictions", str(P.t / "no_columns.tsv"), "--navitrace-data",
                              str(P.t / "nt.parquet")], "missing column"),
    ("nt_parquet_missing", lambda P: ["eval", "--navitrace-predictions", str(P.t / "dup.tsv"), "--navitrace-data",
                                      str(P.t / "none.parquet")], "none.parquet"),
    # ---- export, serve, sweep, ablate, demo
    ("export_missing", lambda P: ["export", str(P.t / "norun"), "--format", "safetensors", "--out", str(P.t / "x")],
     "not a model directory"),
    ("export_format", lambda P: ["export", str(P.t / "norun"), "--format", "pickle", "--out", str(P.t / "x")],
     "--format"),
    ("serve_missing", lambda P: ["serve", str(P.t / "norun")], "not a model directory"),
    ("sweep_missing", lambda P: ["sweep", str(P.t / "none.toml")], "config file not found"),
    ("sweep_set_steps", lambda P: ["sweep", str(PAPER), "--set", "train.steps=0"], "train.steps"),
    ("sweep_set_float", lambda P: ["sweep", str(PAPER), "--set", "train.steps=1.5"], "train.steps"),
    ("sweep_set_unknown", lambda P: ["sweep", str(PAPER), "--set", "train.stepz=3"], "train.stepz"),
    ("sweep_set_no_value", lambda P: ["sweep", str(PAPER), "--set", "train.steps"], "KEY=VALUE"),
    ("sweep_set_not_toml", lambda P: ["sweep", str(PAPER), "--set", "optim.lr=@"], "not a TOML value"),
    ("sweep_params_lr", lambda P: ["sweep", P.cfg("c_sweep_lr", "[sweep]\nparams = {lr = [-1.0, 1e-3]}\n")],
     "sweep.params.lr"),
    ("ablate_set_lr", lambda P: ["ablate", str(P.t / "abl"), "--set", "optim.lr=-1"], "optim.lr"),
    ("ablate_bad_config", lambda P: ["ablate", str(P.t / "abl_bad")], "train.ckpt_every"),
    ("ablate_missing", lambda P: ["ablate", str(P.t / "nowhere")], "nowhere"),
    ("demo_num", lambda P: ["demo", "--num", "0", "--out", str(P.t / "demo")], "--num"),
    ("demo_workers", lambda P: ["demo", "--workers", "0", "--out", str(P.t / "demo")], "--workers"),
    ("demo_scale", lambda P: ["demo", "--scale", "huge", "--out", str(P.t / "demo")], "--scale"),
]


def test_there_are_at_least_80_distinct_bad_inputs():
    names = [c[0] for c in CASES]
    assert len(names) == len(set(names)) and len(names) >= 80, len(names)


@pytest.mark.parametrize("name, argv, needle", CASES, ids=[c[0] for c in CASES])
def test_bad_input_exits_2_with_one_line_and_no_traceback(P, capsys, monkeypatch, name, argv, needle):
    monkeypatch.delenv("CTJAX_DEBUG", raising=False)
    args = argv(P)
    rc = main(args)
    out, err = capsys.readouterr()
    assert rc == 2, f"{name}: exit status {rc} (0 = silently accepted)\n{out[-500:]}\n{err[-500:]}"
    assert "Traceback" not in err and "Traceback" not in out
    if not args:  # no verb: the help, on stdout
        assert "VERB" in out
        return
    last = [line for line in err.splitlines() if line.strip()][-1]
    assert last.startswith("ctjax") and "error:" in last, err[-800:]
    assert needle in last, f"{name}: {needle!r} not in {last!r}"


def test_debug_flag_and_environment_show_the_traceback(P, capsys, monkeypatch):
    bad = ["viz", "--data", str(P.t / "bad_escaping_name"), "--out", str(P.t / "v_dbg")]
    with pytest.raises(D.DatasetError, match=r"shards\[1\]\.name"):
        main(["--debug", *bad])
    with pytest.raises(D.DatasetError):
        main([*bad, "--debug"])  # anywhere on the line
    monkeypatch.setenv("CTJAX_DEBUG", "1")
    with pytest.raises(D.DatasetError):
        main(bad)
    monkeypatch.setenv("CTJAX_DEBUG", "0")
    assert main(bad) == 2
    assert not (P.t / "outside").exists()


def test_which_errors_are_user_errors():
    assert issubclass(errors.UserError, ValueError)
    for e in (errors.UserError("x"), D.DatasetError("x"), FileNotFoundError(2, "No such file", "/a"),
              IsADirectoryError("d"), PermissionError("p"), json.JSONDecodeError("m", "doc", 0)):
        assert errors.is_user_error(e)
    for e in (TypeError("t"), KeyError("k"), RuntimeError("r"), AssertionError("a"), ZeroDivisionError()):
        assert not errors.is_user_error(e)
    assert errors.one_line(FileNotFoundError(2, "No such file or directory", "/a/b")) == \
        "/a/b: No such file or directory"
    assert errors.one_line(ValueError("first\n  second\n")) == "first second"


def test_a_bug_keeps_its_traceback(monkeypatch):
    from ctjax.commands import viz

    def boom(args):
        raise TypeError("a bug, not a user error")

    monkeypatch.setattr(viz, "run", boom)
    with pytest.raises(TypeError, match="a bug"):
        main(["viz", "--data", "x", "--out", "y"])


def test_valid_dataset_passes_the_same_checks(P):
    """The oracle for the damaged copies: the undamaged one opens and reads every sample."""
    ds = D.open(P.data)
    assert len(ds) == N and [int(ds[i]["index"]) for i in range(N)] == list(range(N))
    assert list(ds.split_indices("train")) == [0, 1, 2, 3]
