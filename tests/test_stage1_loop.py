"""Stage 1 on the shared fit loop (ctjax.training.loop): resume, early stopping, best params, schedule.

Oracles: the uninterrupted run (a resumed run must be it, bit for bit, on the CPU), the run's own
validation records (the best checkpoint is their argmin; the stop comes ``patience`` evaluations after
it), and the closed form of the learning-rate schedule (one Adam step with lr x schedule(step) equals the
step of a constant-schedule trainer handed that product as its lr)."""

import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from conftest import make_tiny_cfg

from ctjax import checkpoint
from ctjax.config import replace
from ctjax.models import tracer
from ctjax.training import loop, stage1, stage2
from ctjax.training.optim import make_schedule

BACKBONE = "random:hidden=32,layers=1,heads=2,intermediate=64"


def _cfg(**kw):
    base = {"tracer.backbone": BACKBONE, "tracer.batch_size": 4, "tracer.max_text_len": 8, "tracer.steps": 6,
            "train.ckpt_every": 2, "train.chunk_steps": 2, "train.log_every": 1}
    return make_tiny_cfg(**{**base, **kw})


def _data(cfg, m, seed):
    rng = np.random.default_rng(seed)
    s = cfg.data.image_size
    return {"rgb64": rng.integers(0, 255, (m, s, s, 3), dtype=np.uint8),
            "input_ids": rng.integers(1, 100, (m, 8)).astype(np.int32), "text_mask": np.ones((m, 8), bool),
            "goal_xy": rng.uniform(-1, 1, (m, 2)).astype(np.float32),
            "target": rng.uniform(-1, 1, (m, 8, 2)).astype(np.float32)}


def _records(run_dir):
    return [{k: v for k, v in json.loads(ln).items() if k != "time"} for ln in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_resumed_stage1_is_the_uninterrupted_run(tmp_path):
    cfg = _cfg()
    data = _data(cfg, 10, 0)
    full, _, steps = stage1.fit(cfg, data, tmp_path / "full", progress=False)
    stage1.fit(cfg, data, tmp_path / "cut", progress=False, stop_after=4)
    assert checkpoint.latest_step(tmp_path / "cut" / "ckpt") == 4
    resumed, _, steps_resumed = stage1.fit(cfg, data, tmp_path / "cut", progress=False)
    for a, b in zip(jax.tree.leaves(full["train"]), jax.tree.leaves(resumed["train"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert steps == steps_resumed == 6 and _records(tmp_path / "full") == _records(tmp_path / "cut")
    assert [r["step"] for r in _records(tmp_path / "full")] == [1, 2, 3, 4, 5, 6]


def test_early_stopping_keeps_the_best_evaluation(tmp_path):
    cfg = _cfg(**{"tracer.steps": 12, "tracer.eval_every": 1, "tracer.early_stop_patience": 2, "tracer.lr": 3e-2})
    data, val = _data(cfg, 10, 1), _data(cfg, 6, 2)
    last, stopper, _ = stage1.fit(cfg, data, tmp_path / "run", val_np=val, progress=False)
    recs = _records(tmp_path / "run")
    vals = [(r["step"], r["val_trace_mse"]) for r in recs if "val_trace_mse" in r]
    best_step = min(vals, key=lambda x: (x[1], x[0]))[0]
    assert stopper.best_step == best_step and checkpoint.latest_step(tmp_path / "run" / "best") == best_step
    stops = [r for r in recs if r.get("early_stop")]
    if stops:  # the stop comes `patience` evaluations after the best one, and training ends there
        assert stops[0]["best_step"] == best_step and vals[-1][0] == stops[0]["step"]
        assert sum(1 for s, _ in vals if s > best_step) == 2
        assert checkpoint.latest_step(tmp_path / "run" / "ckpt") == stops[0]["step"] < 12
    else:
        assert vals[-1][0] == 12
    # the best params are the ones that scored best: re-evaluating them gives the recorded value
    best, _ = checkpoint.restore(tmp_path / "run" / "best", {"train": last["train"]})
    got = stage1.val_mse({"frozen": last["frozen"], "train": best["train"]}, cfg, val, has_pose=False)
    np.testing.assert_allclose(got, dict(vals)[best_step], rtol=1e-6)


def test_schedule_scales_each_steps_lr():
    cfg_c = _cfg(**{"tracer.schedule": "cosine", "tracer.warmup_steps": 2, "tracer.steps": 10})
    cfg_k = replace(cfg_c, **{"tracer.schedule": "constant", "tracer.warmup_steps": 0})
    data = stage1.prepare_data(cfg_c, _data(cfg_c, 8, 3))
    p = tracer.init(jax.random.key(0), tracer.arch(cfg_c.tracer, cfg_c.data))
    opt = stage1.init_opt_state(cfg_c, p["train"])
    key, lr, step = jax.random.key(5), 1e-2, 7
    factor = float(make_schedule("cosine", 1.0, 10, 2)(step))
    assert 0 < factor < 1
    a = stage1.make_train_stage1(cfg_c).chunk(p["train"], p["frozen"], opt, key, data, jnp.float32(lr), 1, "python", step0=step)
    b = stage1.make_train_stage1(cfg_k).chunk(p["train"], p["frozen"], opt, key, data, jnp.float32(lr * factor), 1, "python")
    np.testing.assert_array_equal(np.asarray(a[2]), np.asarray(b[2]))  # same batch, same loss before the update
    # lr x factor rounds once or twice (1 ULP of the step size, |Adam's first update| <= ~1), then p - step
    # rounds to p's float32 grid: at most one ULP of p apart, plus the step-size difference
    for x, y in zip(jax.tree.leaves(a[0]), jax.tree.leaves(b[0])):
        x, y = np.asarray(x), np.asarray(y)
        assert np.all(np.abs(x - y) <= np.spacing(np.abs(y).astype(np.float32)) + lr * 1e-6)


def test_resume_from_an_older_checkpoint_under_fallback(tmp_path, monkeypatch):
    """With CTJAX_CHECKPOINT_FALLBACK=1 a corrupt newest checkpoint is skipped: the loop continues from the
    step of the checkpoint it restored (not the newest file's), so the run still equals the uninterrupted one."""
    cfg = _cfg()
    data = _data(cfg, 10, 4)
    full, _, _ = stage1.fit(cfg, data, tmp_path / "full", progress=False)
    stage1.fit(cfg, data, tmp_path / "cut", progress=False, stop_after=4)
    newest = sorted((tmp_path / "cut" / "ckpt").glob("step_00000004*.safetensors"))[0]
    raw = bytearray(newest.read_bytes())
    raw[-1] ^= 0xFF
    newest.write_bytes(bytes(raw))
    monkeypatch.setenv("CTJAX_CHECKPOINT_FALLBACK", "1")
    with warnings.catch_warnings():  # the skipped file is announced by a warning
        warnings.simplefilter("ignore")
        resumed, _, steps = stage1.fit(cfg, data, tmp_path / "cut", progress=False)
    assert steps == 6
    for a, b in zip(jax.tree.leaves(full["train"]), jax.tree.leaves(resumed["train"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_both_stages_draw_by_the_one_key_rule():
    """``loop.new_state`` / ``loop.draw_key`` reproduce the keys each stage drew before they shared them
    (the oracle: the former derivations, written out): stage 2's stream ``split(key(seed))[1]`` and its
    batch key ``fold_in(stream, step)``; stage 1's chunk key ``fold_in(fold_in(key(seed), 1), step)``."""
    data = lambda k: np.asarray(jax.random.key_data(k))  # noqa: E731
    cfg = _cfg()
    for seed in (0, 1, 7, 2**31 + 5):
        key = jax.random.key(seed)
        s2 = stage2.init_state(make_tiny_cfg(), key)
        np.testing.assert_array_equal(data(s2.key), data(jax.random.split(key)[1]))
        _, s1 = stage1.init_state(cfg, key)
        assert isinstance(s1, loop.TrainState) and int(s1.step) == 0
        for step in (0, 3, 1000):
            np.testing.assert_array_equal(data(loop.draw_key(s1.key, step)),
                                          data(jax.random.fold_in(jax.random.fold_in(key, 1), step)))
            np.testing.assert_array_equal(data(loop.draw_key(s2.key, step)),
                                          data(jax.random.fold_in(jax.random.split(key)[1], step)))
