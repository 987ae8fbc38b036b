import os
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

# A persistent JAX compilation cache for the test run, shared by later runs and by the CLI
# subprocesses the tests start (they read the same JAX_* variables). Programs that took >= 0.3 s to
# compile are kept. The folder (default: .jax_cache/ in the repo, git-ignored) is $CTJAX_JAX_CACHE,
# the variable test modules that set the cache themselves already read; an empty value turns it off.
_jax_cache = os.environ.setdefault("CTJAX_JAX_CACHE", str(Path(__file__).resolve().parent.parent / ".jax_cache"))
if _jax_cache:
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _jax_cache)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.3")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
    import sys

    if "jax" in sys.modules:  # a plugin imported jax before us: the variables were read already
        import jax

        jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs",
                          float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
        jax.config.update("jax_persistent_cache_min_entry_size_bytes",
                          int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]))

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
