"""Datasets made in parts: several processes or hosts that share one dataset folder each take a disjoint
shard range (``ctjax generate --shards A:B``, ``ctjax label --shards A:B``); the run that finishes the
last part, or ``ctjax merge --data DIR``, checks and merges them.

A part is recorded in ``DIR/parts/<step>-<A>-<B>.json`` (step ``generate`` or ``label``) when it starts
(``begin_part``: refused, naming the other part, when its range overlaps another part's or its settings
differ) and marked done when it ends (``end_part``). ``check`` lists every problem by name:

- a shard no part has made (``missing``), with the part that claims it and its state (running, or
  stopped without finishing) or "no part claims it";
- a shard claimed by two parts (``duplicated``), naming both;
- a shard whose files fail their size or SHA-256 record, a shard directory on disk but not in the
  manifest (its process stopped between the rename and the record);
- label parts made with different planner settings.

``merge`` raises ``MergeError`` with that list, or, when there is nothing to report, rewrites the
manifest from the shard records (sorted, the same bytes as a one-process run makes) and removes the
part records of the step, so the folder is the one-process dataset file for file.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

from ctjax import console, safeio
from data_pipeline import dataset as D

PARTS_DIR = "parts"
STEPS = ("generate", "label")


class MergeError(RuntimeError):
    """Parts of a dataset that are missing, duplicated, corrupt or inconsistent (named in the message)."""


def part_name(step: str, lo: int, hi: int) -> str:
    return f"{step}-{int(lo):05d}-{int(hi):05d}"


def _shard_index(name: str) -> int:
    return int(name.rsplit("-", 1)[1])


def num_shards(manifest: dict) -> int:
    return -(-int(manifest["num_samples"]) // int(manifest["shard_size"]))


def read_parts(root, step: str) -> dict[str, dict]:
    """The part records of ``step``: {name: record}."""
    d = Path(root) / PARTS_DIR
    out = {}
    for p in sorted(d.glob(f"{step}-*.json")) if d.is_dir() else []:
        try:
            out[p.stem] = json.loads(safeio.read_bytes(p, max_bytes=safeio.MAX_MANIFEST_BYTES, root=d,
                                                       what="part record"))
        except (json.JSONDecodeError, UnicodeDecodeError, safeio.UnsafeFileError) as e:
            raise MergeError(f"{p}: corrupt part record ({e})") from e
    return out


def _write_part(root: Path, name: str, rec: dict) -> None:
    d = root / PARTS_DIR
    d.mkdir(exist_ok=True)
    tmp = d / f".{name}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(rec, indent=1))
    os.replace(tmp, d / f"{name}.json")


def _plain(o):
    """JSON for settings values: sets sorted (their repr's order is not stable), the rest as str."""
    return sorted(o) if isinstance(o, (set, frozenset)) else str(o)


def begin_part(root, step: str, lo: int, hi: int, settings: dict) -> str:
    """Record that this process makes shards [lo, hi) of ``step``; returns the part's name.

    Raises ``MergeError`` naming the other part when [lo, hi) overlaps another part of the step, or when
    ``settings`` differ from those of the step's other parts (the parts would not make one dataset). The
    same range again (a resumed part) is allowed."""
    if step not in STEPS:
        raise ValueError(f"step: expected one of {STEPS}, got {step!r}")
    root = Path(root)
    name = part_name(step, lo, hi)
    settings = json.loads(json.dumps(settings, default=_plain))
    with D.locked(root):
        for other, rec in read_parts(root, step).items():
            if other == name:
                continue
            olo, ohi = rec["shards"]
            if olo < hi and lo < ohi:
                both = ", ".join(D.shard_name(k) for k in range(max(lo, olo), min(hi, ohi)))
                raise MergeError(f"{step} part {name} overlaps part {other} on {both}: every process must take a "
                                 f"disjoint --shards range (remove {root / PARTS_DIR / (other + '.json')} if that "
                                 "part was abandoned)")
            if rec.get("settings") != settings:
                diff = sorted(k for k in set(settings) | set(rec.get("settings", {}))
                              if settings.get(k) != rec.get("settings", {}).get(k))
                raise MergeError(f"{step} part {name}: settings differ from part {other} ({', '.join(diff)}); "
                                 "all parts of a dataset must use the same settings")
        _write_part(root, name, {"step": step, "shards": [int(lo), int(hi)], "settings": settings,
                                 "host": socket.gethostname(), "pid": os.getpid(), "state": "running",
                                 "started": time.time()})
    return name


def end_part(root, step: str, lo: int, hi: int) -> None:
    root = Path(root)
    name = part_name(step, lo, hi)
    with D.locked(root):
        rec = read_parts(root, step).get(name)
        if rec is None:
            raise MergeError(f"{step} part {name}: no record in {root / PARTS_DIR} (removed while it ran?)")
        rec.update(state="done", finished=time.time())
        _write_part(root, name, rec)


def _shard_complete(step: str, rec: dict) -> bool:
    """Recorded in the manifest = renamed into place complete (generate); a recorded labels layer (label)."""
    return step == "generate" or "labels" in rec.get("layers", [])


def _verify_shard(root: Path, rec: dict) -> list[str]:
    d = root / rec["name"]
    out = []
    for f, h in rec.get("sha256", {}).items():
        p = d / f
        if not p.is_file():
            out.append(f"corrupt: {rec['name']}: file {f} is missing")
        elif os.path.getsize(p) != rec["bytes"].get(f):
            out.append(f"corrupt: {rec['name']}: file {f} has {os.path.getsize(p)} bytes, the manifest says "
                       f"{rec['bytes'].get(f)}")
        elif D.sha256(p) != h:
            out.append(f"corrupt: {rec['name']}: file {f} fails its SHA-256 check")
    return out


def check(root, step: str, verify: bool = True) -> list[str]:
    """Every problem of ``step`` in the dataset at ``root``, each naming its shard or part (empty: none)."""
    root = Path(root)
    m = D.read_manifest(root)
    n = num_shards(m)
    parts = read_parts(root, step)
    recorded = {s["name"]: s for s in m["shards"]}
    problems = []
    claims: dict[int, list[str]] = {}
    for name, rec in parts.items():
        lo, hi = rec["shards"]
        for k in range(lo, hi):
            claims.setdefault(k, []).append(name)
    settings = {json.dumps(r.get("settings"), sort_keys=True) for r in parts.values()}
    if len(settings) > 1:
        problems.append(f"{step} parts {', '.join(parts)} were made with different settings")
    for k in range(n):
        sname = D.shard_name(k)
        by = claims.get(k, [])
        if len(by) > 1:
            problems.append(f"duplicated: {sname} is claimed by {step} parts {' and '.join(by)}")
        rec = recorded.get(sname)
        done = rec is not None and _shard_complete(step, rec)
        if not done:
            if step == "generate" and rec is None and (root / sname).is_dir():
                problems.append(f"missing: {sname} is on disk but not in the manifest (its process stopped between "
                                "writing and recording it; rerun its generate part to adopt it)")
            elif not by:
                problems.append(f"missing: {sname} ({step}: no part claims it)")
            else:
                st = parts[by[0]]["state"]
                why = "is still running or was killed" if st == "running" else "finished without it"
                problems.append(f"missing: {sname} ({step} part {by[0]} {why})")
    extra = sorted(set(recorded) - {D.shard_name(k) for k in range(n)})
    problems += [f"unexpected: {s} is in the manifest but beyond the {n} shards of the dataset" for s in extra]
    if verify:
        for s in m["shards"]:
            problems += _verify_shard(root, s)
    return problems


def merge(root, step: str, verify: bool = True) -> dict:
    """Check ``step`` (``check``) and, if nothing is wrong, write the manifest canonically and remove the
    step's part records. Raises ``MergeError`` listing every problem by name."""
    root = Path(root)
    problems = check(root, step, verify)
    if problems:
        raise MergeError(f"{root}: {step} is not complete ({len(problems)} problem(s)):\n  " + "\n  ".join(problems))
    with D.locked(root):
        m = D.read_manifest(root)
        m["shards"] = sorted(m["shards"], key=lambda s: s["name"])
        D.write_manifest(root, m)
        parts = read_parts(root, step)
        for name in parts:
            (root / PARTS_DIR / f"{name}.json").unlink()
        d = root / PARTS_DIR
        if d.is_dir() and not any(d.iterdir()):
            d.rmdir()
    return {"step": step, "shards": len(m["shards"]), "parts": sorted(parts)}


def after_part(root, step: str, progress: bool = True, log=console.silent) -> bool:
    """Called by a part's run when it ends: merge if every part is done and verified (True), otherwise
    say what is still missing (False; the first 8 problems, 3 without ``progress``): a later part's run,
    or ``ctjax merge``, merges. Both outcomes go to ``log(text, err=True)`` (the command's stderr)."""
    root = Path(root)
    problems = check(root, step, verify=False)
    if problems:
        cap = 8 if progress else 3
        shown = "\n  ".join(problems[:cap]) + ("\n  ..." if len(problems) > cap else "")
        log(f"{step}: this part is done; the dataset is not complete yet:\n  {shown}", err=True)
        return False
    try:
        merge(root, step)
    except MergeError as e:
        log(str(e), err=True)
        return False
    log(f"{step}: every part done and verified; manifest merged ({root})", err=True)
    return True


# ------------------------------------------------------------------------------------------------ CLI


def merge_steps(root, step: str = "all", verify: bool = True):
    """``ctjax merge``: check and merge the parts of ``step`` ("generate", "label", or "all": generate, then
    label if any label part was recorded), yielding (step, ``merge``'s summary) as each step is merged;
    MergeError (listing what is missing) stops at the first step that cannot be merged."""
    if step not in ("generate", "label", "all"):
        raise ValueError(f"--step: expected generate, label or all, got {step!r}")
    root = Path(root)
    for s in (["generate", "label"] if step == "all" else [step]):
        if s == "label" and step == "all" and not read_parts(root, "label"):
            continue
        yield s, merge(root, s, verify=verify)
