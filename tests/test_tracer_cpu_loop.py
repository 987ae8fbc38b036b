"""Stage 1's CPU path (one jitted call per step, because XLA:CPU runs convolutions ~20x slower inside a
while loop) takes the same steps as the scanned chunk: same per-step keys, same batches, same losses."""

import pytest
import jax
import jax.numpy as jnp
import numpy as np
from conftest import make_tiny_cfg

from ctjax.models import tracer
from ctjax.training import stage1 as tracer_train


@pytest.mark.slow  # >= 10 s of the default tier on 2 cores (the tier's 5-minute budget)
def test_python_loop_takes_the_scanned_steps():
    cfg = make_tiny_cfg(**{"tracer.backbone": "random:hidden=32,layers=1,heads=2,intermediate=64",
                           "tracer.visual": "conv", "tracer.batch_size": 4, "tracer.max_text_len": 8,
                           "tracer.pose_rate": 0.5})
    rng = np.random.default_rng(0)
    m, s = 10, cfg.data.image_size
    data = {"rgb64": rng.integers(0, 255, (m, s, s, 3), dtype=np.uint8),
            "input_ids": rng.integers(0, 100, (m, 8)).astype(np.int32), "text_mask": np.ones((m, 8), bool),
            "goal_xy": rng.uniform(-1, 1, (m, 2)).astype(np.float32),
            "target": rng.uniform(-1, 1, (m, 8, 2)).astype(np.float32)}
    p = tracer.init(jax.random.key(0), tracer.arch(cfg.tracer, cfg.data))
    tr = tracer_train.make_train_stage1(cfg)
    d = tracer_train.prepare_data(cfg, data, pad_to=12)  # padded rows are never drawn (num = 10)
    st = tracer_train.init_opt_state(cfg, p["train"])
    args = (p["train"], p["frozen"], st, jax.random.key(3), d, jnp.float32(1e-3), 3)
    a, b = tr.chunk(*args, "scan"), tr.chunk(*args, "python")
    # one program fused two ways: float32 rounding differs by a few ULP per op; three Adam steps of lr 1e-3
    # move each parameter by <= 3e-3, so the paths agree to ~1e-6 absolute
    np.testing.assert_allclose(np.asarray(a[2]), np.asarray(b[2]), rtol=1e-5)
    for x, y in zip(jax.tree.leaves(a[0]), jax.tree.leaves(b[0])):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=2e-6, rtol=0)
