"""`ctjax generate` / `ctjax label` split over several processes sharing one folder (data_pipeline/merge.py).

Oracle: the dataset one process makes with the same settings; the parts' result must equal it file for
file, byte for byte. The reporting tests build their faults (a missing part, two overlapping parts, a
corrupt file) on a small synthetic dataset and check that each is named.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from data_pipeline import dataset as D
from data_pipeline import merge as MG

ROOT = Path(__file__).resolve().parents[1]
RES, NUM, SHARD = 32, 13, 4  # 4 shards, the last one short
GEN = ["--num", str(NUM), "--seed", "5", "--resolution", str(RES), "--chunk", "8", "--shard-size", str(SHARD),
       "--train-resolution", "8", "--workers", "0", "--no-progress"]
LAB = ["--preset", "fast", "--iterations", "150", "--workers", "1", "--chunk", "3", "--no-progress"]


def _files(root: Path) -> dict[str, bytes]:
    """Every file of a dataset folder by relative path (the flock files excluded: `.lock` of the manifest and
    the writer locks `.ctjax*.lock`, which hold their last holder's PID; none of them is data)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and not p.name.endswith(".lock")}


def _cli(*args, env=None):
    e = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu", **(env or {}))
    return subprocess.Popen([sys.executable, "-m", "ctjax.cli", *args], cwd=ROOT, env=e, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _wait_all(ps):
    outs = [p.communicate(timeout=900)[0] for p in ps]
    for p, out in zip(ps, outs):
        assert p.returncode == 0, out[-3000:]
    return outs


@pytest.mark.slow
def test_generate_and_label_in_parts_equal_one_process_byte_for_byte(tmp_path):
    one, parts = tmp_path / "one", tmp_path / "parts"
    _wait_all([_cli("generate", "--out", str(one), *GEN)])
    _wait_all([_cli("label", "--data", str(one), *LAB)])
    # three processes take disjoint shard ranges of one folder at the same time
    outs = _wait_all([_cli("generate", "--out", str(parts), "--shards", r, *GEN) for r in ("0:1", "1:3", "3:4")])
    assert any("manifest merged" in o for o in outs), outs  # the last part to finish merged
    assert not (parts / MG.PARTS_DIR).exists()
    # two label processes (the folder is complete, each labels its shards)
    outs = _wait_all([_cli("label", "--data", str(parts), "--shards", r, *LAB) for r in ("0:2", "2:4")])
    assert any("manifest merged" in o for o in outs), outs
    a, b = _files(one), _files(parts)
    assert sorted(a) == sorted(b)
    differ = [k for k in a if a[k] != b[k]]
    assert not differ, differ
    assert len(D.open(parts)) == NUM


# ---------------------------------------------------------------------------------- reporting by name
@pytest.fixture
def synthetic(tmp_path):
    from conftest import make_tiny_cfg
    from mp_helpers import write_synthetic_dataset

    cfg = make_tiny_cfg()
    return write_synthetic_dataset(tmp_path / "ds", cfg, num=14, val=4, shard_size=4)  # 4 shards


def _as_parts(root: Path, step: str, ranges, done=True):
    for lo, hi in ranges:
        MG.begin_part(root, step, lo, hi, {"s": 1})
        if done:
            MG.end_part(root, step, lo, hi)


def test_complete_parts_merge_and_leave_no_records(synthetic):
    _as_parts(synthetic, "generate", [(0, 1), (1, 4)])
    before = json.loads((synthetic / D.MANIFEST).read_text())
    assert MG.check(synthetic, "generate") == []
    s = MG.merge(synthetic, "generate")
    assert s["parts"] == ["generate-00000-00001", "generate-00001-00004"] and s["shards"] == 4
    assert not (synthetic / MG.PARTS_DIR).exists()
    assert json.loads((synthetic / D.MANIFEST).read_text()) == before


def test_overlapping_part_is_refused_naming_the_other(synthetic):
    _as_parts(synthetic, "label", [(0, 2)], done=False)
    with pytest.raises(MG.MergeError, match=r"label part label-00001-00003 overlaps part label-00000-00002 on shard-00001"):
        MG.begin_part(synthetic, "label", 1, 3, {"s": 1})
    MG.begin_part(synthetic, "label", 0, 2, {"s": 1})  # the same range again: a resumed part
    with pytest.raises(MG.MergeError, match=r"settings differ from part label-00000-00002 \(s\)"):
        MG.begin_part(synthetic, "label", 2, 4, {"s": 2})


def test_missing_duplicated_and_corrupt_parts_are_reported_by_name(synthetic):
    # two parts that overlap (written by hand: begin_part would refuse the second)
    _as_parts(synthetic, "generate", [(0, 2)])
    rec = json.loads((synthetic / MG.PARTS_DIR / "generate-00000-00002.json").read_text())
    (synthetic / MG.PARTS_DIR / "generate-00001-00003.json").write_text(json.dumps({**rec, "shards": [1, 3],
                                                                                     "state": "running"}))
    m = D.read_manifest(synthetic)
    gone = m["shards"].pop(2)  # shard 2: not recorded (its part is still running) ...
    last = m["shards"].pop()  # ... shard 3: no part claims it
    D.write_manifest(synthetic, m)
    (synthetic / gone["name"]).rename(synthetic / ".gone")
    (synthetic / last["name"]).rename(synthetic / ".gone3")
    f = synthetic / "shard-00001" / "meta.json"
    f.write_bytes(f.read_bytes().replace(b"goal", b"gaol"))  # same size, other bytes
    problems = MG.check(synthetic, "generate")
    assert "duplicated: shard-00001 is claimed by generate parts generate-00000-00002 and generate-00001-00003" in problems
    assert "missing: shard-00002 (generate part generate-00001-00003 is still running or was killed)" in problems
    assert "missing: shard-00003 (generate: no part claims it)" in problems
    assert "corrupt: shard-00001: file meta.json fails its SHA-256 check" in problems
    assert len(problems) == 4, problems
    with pytest.raises(MG.MergeError, match="4 problem"):
        MG.merge(synthetic, "generate")
    assert (synthetic / MG.PARTS_DIR).is_dir()  # nothing merged, nothing lost
    rc = subprocess.run([sys.executable, "-m", "ctjax.cli", "merge", "--data", str(synthetic)], cwd=ROOT,
                        env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True)
    assert rc.returncode == 1 and "missing: shard-00003" in rc.stderr


def test_a_label_part_that_stopped_is_named(synthetic):
    _as_parts(synthetic, "label", [(0, 2), (2, 4)])
    m = D.read_manifest(synthetic)
    rec = m["shards"][3]
    rec["layers"] = []
    for d in (rec["sha256"], rec["bytes"]):
        d.pop("labels.npz")
    D.write_manifest(synthetic, m)
    assert MG.check(synthetic, "label") == ["missing: shard-00003 (label part label-00002-00004 finished without it)"]
    np.testing.assert_equal(MG.num_shards(m), 4)
