"""The v1 generator after its split into data_pipeline/layouts_v1/ (issue 28): the same scenes as before.

Oracle: the pre-split generator itself, `data_pipeline/scenes.py` of commit 3088fc3 (v1 builder, layouts and
`sample_scene` in one file), read from git history and loaded under another module name; its scenes are
compared field by field with the split package's on a few dozen (seed, index, attempt) per layout. Both run
on the same machine, so the comparison is exact on any CPU (a digest recorded on one machine would move where
numpy's SIMD sin/cos round differently). Without git history (a source archive) the test is skipped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from data_pipeline import generate as G
from data_pipeline import layouts_v1 as LY1
from data_pipeline import scenes as S

ROOT = Path(__file__).resolve().parents[1]
PRE_SPLIT = "3088fc3"  # the last commit with the whole v1 generator in data_pipeline/scenes.py

CFG = S.SceneConfig(generator="v1")
#: (seed, index, attempt, layout): 24 per layout forced, 24 with the layout drawn from the seed
CASES = ([(13, i, i % 3, lay) for lay in S.LAYOUTS for i in range(24)]
         + [(2026, 100 + i, 0, None) for i in range(24)])


def _pre_split_module():
    """data_pipeline/scenes.py of PRE_SPLIT as module `scenes_pre_split`, or None without git history."""
    try:
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{PRE_SPLIT}:data_pipeline/scenes.py"],
                             capture_output=True, text=True, check=True, timeout=60).stdout
    except (OSError, subprocess.CalledProcessError, subprocess.TimeoutExpired):
        return None
    mod = types.ModuleType("scenes_pre_split")
    mod.__file__ = S.__file__  # its label table (reference/ beside scenes.py) is where it was
    sys.modules[mod.__name__] = mod  # dataclasses look their module up
    try:
        exec(compile(src, f"git:{PRE_SPLIT}:data_pipeline/scenes.py", "exec"), mod.__dict__)
    except BaseException:
        del sys.modules[mod.__name__]
        raise
    return mod


def _scenes(sample, cases):
    return [sample(seed, index, CFG, attempt=attempt, layout=lay) for seed, index, attempt, lay in cases]


def _fields(scene):
    """Every field of a Scene: arrays as themselves, everything else by repr (types and order included)."""
    return {f.name: (v if isinstance(v := getattr(scene, f.name), np.ndarray) else repr(v))
            for f in dataclasses.fields(scene)}


def _digest(scenes) -> str:
    h = hashlib.sha256()
    for sc in scenes:
        for name, v in _fields(sc).items():
            h.update(name.encode())
            if isinstance(v, np.ndarray):
                h.update(f"{v.dtype}|{v.shape}|".encode())
                h.update(np.ascontiguousarray(v).tobytes())
            else:
                h.update(v.encode())
    return h.hexdigest()


@pytest.fixture(scope="module")
def split_scenes():
    return _scenes(LY1.sample_scene, CASES)


def test_split_v1_equals_pre_split_source(split_scenes):
    old = _pre_split_module()
    if old is None:
        pytest.skip(f"no git history with commit {PRE_SPLIT}")
    try:
        ref = _scenes(old.sample_scene, CASES)
    finally:
        del sys.modules["scenes_pre_split"]
    assert len({sc.layout for sc in ref}) == len(S.LAYOUTS)
    for case, a, b in zip(CASES, ref, split_scenes):
        fa, fb = _fields(a), _fields(b)
        assert fa.keys() == fb.keys()
        for name in fa:
            if isinstance(fa[name], np.ndarray):
                assert fa[name].dtype == fb[name].dtype and fa[name].shape == fb[name].shape, (case, name)
                assert np.array_equal(fa[name], fb[name]), (case, name)
            else:
                assert fa[name] == fb[name], (case, name)


def test_dispatcher_picks_the_split_v1():
    a, b = G.sample_scene(5, 3, CFG, attempt=1), LY1.sample_scene(5, 3, CFG, attempt=1)
    assert _digest([a]) == _digest([b])
    assert _digest([a]) != _digest([LY1.sample_scene(5, 3, CFG, attempt=2)])  # the digest sees a change
