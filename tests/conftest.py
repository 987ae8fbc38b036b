import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest  # noqa: E402

from ctjax.config import ExperimentConfig, replace  # noqa: E402


def make_tiny_cfg(**changes) -> ExperimentConfig:
    """A CE-Adapter small enough for CPU tests: 32x32 inputs, 2 stages, D = 32."""
    base = {
        "data.image_size": 32,
        "adapter.stage_channels": (8, 16),
        "adapter.blocks_per_stage": (1, 1),
        "adapter.stem_channels": 8,
        "adapter.groups": 4,
        "adapter.d_model": 32,
        "adapter.num_layers": 1,
        "adapter.num_heads": 4,
        "adapter.num_cross_layers": 1,
        "adapter.mlp_ratio": 2,
        "adapter.decoder_channels": 8,
        "train.batch_size": 8,
        "train.steps": 20,
        "train.chunk_steps": 10,
        "train.ckpt_every": 10,
        "train.log_every": 5,
    }
    base.update(changes)
    return replace(ExperimentConfig(), **base)


@pytest.fixture
def tiny_cfg():
    return make_tiny_cfg()
