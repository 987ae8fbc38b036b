"""The run directory: one owner of the names and formats of the files a run of ``ctjax train`` (or
``ctjax sweep``, ``ctjax results``, ``ctjax demo``) leaves, used by every writer and reader.

    RUN/config.toml          the run's ``ExperimentConfig`` (``ctjax.config.to_toml``)
    RUN/final_metrics.json   the final (validation) metrics: ``json.dumps(final, indent=1)``, no newline
    RUN/proposer.json        stage 1: the dataset indices the proposer was trained on
    RUN/t_init.npz           stage 2: the proposals T_init [M, N, 2] and their ``source`` [M] (written atomically)
    RUN/ckpt/, RUN/best/     checkpoints (``ctjax.checkpoint``); RUN/model/ the exported model (``ctjax.deploy.export``)

    run = RunDir("runs/crosstracer")
    run.write_final({"stage": 2, "val_trace": 0.1})
    run.read_final()            # the dict, or None when the run has none yet

The bytes are those the writers of before wrote (``json.dumps(..., indent=1)`` without a trailing newline,
``np.savez`` of ``t_init`` and ``source``), so run directories of earlier versions read back unchanged.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ctjax import safeio
from ctjax.config import ExperimentConfig, load_config, to_toml

CONFIG, FINAL_METRICS, PROPOSER, T_INIT = "config.toml", "final_metrics.json", "proposer.json", "t_init.npz"


def write_t_init(path: str | os.PathLike, t_init: np.ndarray, source: np.ndarray) -> Path:
    """Store T_init and its source at ``path`` atomically (a ``.tmp.npz`` beside it, then a rename)."""
    path = Path(path)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, t_init=t_init, source=source)
    tmp.replace(path)
    return path


def read_t_init(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """(t_init, source) as stored at ``path``; ``source`` is None in a cache written before it existed."""
    with np.load(path, allow_pickle=False) as z:
        return z["t_init"], (z["source"] if "source" in z.files else None)


class RunDir(NamedTuple):
    """The files of one run directory (module docstring). ``path`` need not exist until a write."""

    path: Path

    @classmethod
    def of(cls, path: str | os.PathLike) -> RunDir:
        return cls(Path(path))

    # ------------------------------------------------------------------ locations
    @property
    def config_path(self) -> Path:
        return self.path / CONFIG

    @property
    def final_path(self) -> Path:
        return self.path / FINAL_METRICS

    @property
    def proposer_path(self) -> Path:
        return self.path / PROPOSER

    @property
    def t_init_path(self) -> Path:
        return self.path / T_INIT

    @property
    def model(self) -> Path:
        return self.path / "model"

    @property
    def best(self) -> Path:
        return self.path / "best"

    @property
    def ckpt(self) -> Path:
        return self.path / "ckpt"

    # ------------------------------------------------------------------ config.toml
    def write_config(self, cfg: ExperimentConfig) -> Path:
        self.config_path.write_text(to_toml(cfg))
        return self.config_path

    def read_config(self) -> ExperimentConfig:
        return load_config(self.config_path)

    def has_config(self) -> bool:
        return self.config_path.is_file()

    # ------------------------------------------------------------------ final_metrics.json
    def write_final(self, final: dict) -> Path:
        self.final_path.write_text(json.dumps(final, indent=1))
        return self.final_path

    def read_final(self) -> dict | None:
        """The run's final metrics, or None when it has written none (yet)."""
        return json.loads(self.final_path.read_text()) if self.final_path.is_file() else None

    # ------------------------------------------------------------------ proposer.json
    def write_proposer(self, record: dict) -> Path:
        self.proposer_path.write_text(json.dumps(record))
        return self.proposer_path

    def read_proposer(self) -> dict | None:
        """The stage-1 proposer record (None for runs before 2026-12-17, which have none)."""
        if not self.proposer_path.is_file():
            return None
        return json.loads(safeio.read_text(self.proposer_path, max_bytes=safeio.MAX_MANIFEST_BYTES,
                                           root=self.path, what=PROPOSER))

    # ------------------------------------------------------------------ t_init.npz
    def write_t_init(self, t_init: np.ndarray, source: np.ndarray) -> Path:
        return write_t_init(self.t_init_path, t_init, source)

    def read_t_init(self) -> tuple[np.ndarray, np.ndarray | None]:
        return read_t_init(self.t_init_path)
