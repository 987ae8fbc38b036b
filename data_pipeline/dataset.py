"""The sharded on-disk dataset shared by the generator, the labeler, training and evaluation.

Layout (docs/architecture.md, "Dataset on disk"): `DIR/manifest.json` plus one directory per shard,
`DIR/shard-00000/` with `base.npz` (render outputs, camera, top-down map, pixels), `meta.json` (per
sample text and tags) and optional layers `NAME.npz` (e.g. `labels.npz` from `ctjax label`).

Guarantees:
- a shard directory appears only complete (written under a temporary name, fsynced, renamed);
- layers are written to a temporary file and renamed; the manifest is replaced atomically under a
  file lock, so several labeler processes may add layers to different shards at once;
- every file's size and SHA-256 are in the manifest; `open()` checks sizes of every shard at once and
  hashes a shard the first time it is read, raising `DatasetError` that names the shard and file;
- `open()` is the one validated way in for every reader (train, eval, viz, label): it checks the
  manifest's schema and fields (`validate_manifest`), that shard k is named `shard-{k:05d}` (so no name
  reaches outside the folder), that the shards are complete and their counts add up to `num_samples`,
  that every file of a shard has a size and a checksum, and that every split list is sorted, unique, in
  range and disjoint from the others; on first read of a shard, that every array and meta.json have the
  manifest's number of rows;
- `.npz` members are memory-mapped (uncompressed archives), so random access does not load shards.
"""

from __future__ import annotations

import builtins
import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
import struct
import zipfile
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ctjax import safeio

SCHEMA = 1
MANIFEST = "manifest.json"
SPLITS = ("train", "val", "test")
#: Fractions of scenes per split; assignment is a function of the scene seed only.
SPLIT_FRACTIONS = (0.8, 0.1, 0.1)
#: Arrays of base.npz and keys of meta.json entries (layer keys may not shadow them).
BASE_FIELDS = ("rgb", "depth", "seg", "instance", "rgb64", "seg64", "start_px", "goal_px", "index", "scene_seed",
               "cam_K", "cam_T_world", "topdown", "topdown_height", "topdown_origin", "topdown_cell", "layout_id")
META_FIELDS = ("index", "seed", "attempt", "scene_seed", "split", "layout", "instruction", "categories", "target",
               "candidates", "objects", "flags", "camera")
_LAYER_RE = re.compile(r"^[a-z][a-z0-9_]{0,63}$")
#: dtype kinds of the base arrays (checked on the first read of a shard, with "no NaN" for the float ones):
#: an int64 or float copy of the images, or NaN coordinates, re-sealed with matching checksums is refused
BASE_KINDS = {"rgb": "u1", "rgb64": "u1", "topdown": "u1", "seg": "iu", "seg64": "iu", "instance": "iu",
              "index": "iu", "scene_seed": "iu", "layout_id": "iu", "depth": "f", "start_px": "f", "goal_px": "f",
              "cam_K": "f", "cam_T_world": "f", "topdown_height": "f", "topdown_origin": "f", "topdown_cell": "f"}


class DatasetError(ValueError):
    """A dataset directory is missing, partial or corrupt; the message names the shard and file."""


def shard_name(k: int) -> str:
    return f"shard-{int(k):05d}"


def split_of(scene_seed: int, fractions=SPLIT_FRACTIONS) -> str:
    """Split of a scene from its seed alone (stable when --num changes)."""
    u = (int(scene_seed) % 1_000_003) / 1_000_003
    acc = 0.0
    for name, f in zip(SPLITS, fractions):
        acc += f
        if u < acc:
            return name
    return SPLITS[-1]


# --------------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------------
def sha256(path: Path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with builtins.open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _fsync_dir(path: Path):
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_npz(path: Path, arrays: dict[str, np.ndarray]):
    for k, v in arrays.items():
        if not isinstance(v, np.ndarray) or v.dtype == object:
            raise TypeError(f"{path.name}: array {k!r} must be a numeric numpy array, got {type(v).__name__}"
                            f"{'' if not isinstance(v, np.ndarray) else ' of dtype object'}")
    with builtins.open(path, "wb") as f:
        np.savez(f, **{k: np.ascontiguousarray(v) for k, v in arrays.items()})
        f.flush()
        os.fsync(f.fileno())


def _write_json(path: Path, obj):
    with builtins.open(path, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=False)
        f.flush()
        os.fsync(f.fileno())


def load_npz_mmap(path: Path) -> dict[str, np.ndarray]:
    """Memory-map every member of an uncompressed `.npz` (as `np.savez` writes): dict of read-only arrays.

    Raises DatasetError for anything else (compressed members, object arrays, truncated files).
    """
    path = Path(path)
    out = {}
    try:
        with zipfile.ZipFile(path) as z, builtins.open(path, "rb") as f:
            for info in z.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                if info.compress_type != zipfile.ZIP_STORED:
                    raise DatasetError(f"{path}: member {info.filename} is compressed; cannot memory-map")
                f.seek(info.header_offset)
                hdr = f.read(30)
                if len(hdr) < 30 or hdr[:4] != b"PK\x03\x04":
                    raise DatasetError(f"{path}: bad local header for {info.filename}")
                n_name, n_extra = struct.unpack("<HH", hdr[26:30])
                start = info.header_offset + 30 + n_name + n_extra
                f.seek(start)
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
                else:
                    shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
                if dtype.hasobject:
                    raise DatasetError(f"{path}: member {info.filename} holds Python objects (not allowed)")
                offset = f.tell()
                nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
                if offset + nbytes > os.path.getsize(path):
                    raise DatasetError(f"{path}: member {info.filename} is truncated")
                key = info.filename[:-4]
                if nbytes == 0:
                    out[key] = np.zeros(shape, dtype)
                else:
                    out[key] = np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape,
                                         order="F" if fortran else "C")
    except (zipfile.BadZipFile, ValueError, OSError, struct.error) as e:
        if isinstance(e, DatasetError):
            raise
        raise DatasetError(f"{path}: not a readable uncompressed .npz ({e})") from e
    return out


@contextlib.contextmanager
def locked(root: Path):
    """Context manager: an exclusive lock on ``root/.lock`` (processes that share one dataset folder)."""
    with builtins.open(root / ".lock", "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def read_manifest(root: Path) -> dict:
    root = Path(root)
    p = root / MANIFEST
    if not root.exists():
        raise DatasetError(f"{root}: no such dataset directory (expected the --out folder of `ctjax generate`)")
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory (expected a dataset folder with {MANIFEST})")
    if not p.is_file():
        raise DatasetError(f"{root}: no {MANIFEST}; not a ctjax dataset (run `ctjax generate --out {root}`)")
    try:
        m = json.loads(safeio.read_bytes(p, max_bytes=safeio.MAX_MANIFEST_BYTES, root=root, what=MANIFEST))
    except safeio.UnsafeFileError as e:
        raise DatasetError(str(e)) from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise DatasetError(f"{p}: corrupt JSON ({str(e)[:200]})") from None
    if not isinstance(m, dict):
        raise DatasetError(f"{p}: expected a JSON object, got {type(m).__name__}")
    if m.get("schema") != SCHEMA:
        raise DatasetError(f"{p}: schema {m.get('schema')!r}, this code reads schema {SCHEMA}")
    return m


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def validate_manifest(root: Path, m: dict, *, complete: bool = True) -> None:
    """Refuse a manifest that is malformed, inconsistent or points outside `root` (DatasetError naming the
    field and what was expected). With `complete`, every shard of `num_samples` must be recorded."""
    p = Path(root) / MANIFEST

    def bad(field, msg):
        raise DatasetError(f"{p}: {field}: {msg}")

    for key in ("num_samples", "shard_size", "resolution"):
        if not _is_int(m.get(key)) or m[key] < 1:
            bad(key, f"expected an integer >= 1, got {m.get(key)!r}")
    if "train_resolution" in m and (not _is_int(m["train_resolution"]) or m["train_resolution"] < 1):
        bad("train_resolution", f"expected an integer >= 1, got {m['train_resolution']!r}")
    shards = m.get("shards")
    if not isinstance(shards, list):
        bad("shards", f"expected a list of shard records, got {type(shards).__name__}")
    num, size = m["num_samples"], m["shard_size"]
    n_shards = -(-num // size)
    if len(shards) > n_shards:
        bad("shards", f"{len(shards)} records, but num_samples {num} / shard_size {size} make {n_shards}")
    if complete and len(shards) != n_shards:
        bad("shards", f"{len(shards)} of {n_shards} shards recorded: the dataset is incomplete (rerun `ctjax generate` "
                      f"with the same settings to finish it)")
    prev = -1
    for j, s in enumerate(shards):
        where = f"shards[{j}]"
        if not isinstance(s, dict):
            bad(where, f"expected a record {{name, num, sha256, bytes, layers}}, got {s!r:.60}")
        name = s.get("name")
        hit = re.fullmatch(r"shard-(\d{5})", name) if isinstance(name, str) else None
        k = int(hit.group(1)) if hit else -1
        if not hit or k <= prev or k >= n_shards or (complete and k != j):
            bad(f"{where}.name", f"expected {shard_name(j) if complete else 'shard-NNNNN'!r} (shard k is named "
                                 f"shard-{{k:05d}}, k < {n_shards}, in increasing order, inside the dataset folder), "
                                 f"got {name!r}")
        prev = k
        want = min(size, num - k * size)
        if not _is_int(s.get("num")) or s["num"] != want:
            bad(f"{where}.num", f"expected {want} (num_samples {num}, shard_size {size}), got {s.get('num')!r}")
        layers = s.get("layers", [])
        if not isinstance(layers, list) or any(not isinstance(x, str) or not _LAYER_RE.match(x) for x in layers):
            bad(f"{where}.layers", f"expected a list of layer names matching [a-z][a-z0-9_]*, got {layers!r}")
        files = {"base.npz", "meta.json"} | {f"{x}.npz" for x in layers}
        for rec in ("sha256", "bytes"):
            r = s.get(rec)
            if not isinstance(r, dict) or set(r) != files:
                got = sorted(r) if isinstance(r, dict) else r
                bad(f"{where}.{rec}", f"expected one entry for each of {sorted(files)}, got {got!r}")
        if any(not isinstance(h, str) or not re.fullmatch(r"[0-9a-f]{64}", h) for h in s["sha256"].values()):
            bad(f"{where}.sha256", "expected 64-digit hex SHA-256 strings")
        if any(not _is_int(b) or b < 0 for b in s["bytes"].values()):
            bad(f"{where}.bytes", "expected byte counts (integers >= 0)")
    splits = m.get("splits")
    if not isinstance(splits, dict) or not splits:
        bad("splits", f"expected an object of index lists (e.g. {list(SPLITS)}), got {splits!r:.60}")
    seen: dict[int, str] = {}
    for name, idx in splits.items():
        if not isinstance(idx, list) or any(not _is_int(i) for i in idx):
            bad(f"splits.{name}", "expected a list of integer sample indices")
        if any(b <= a for a, b in zip(idx, idx[1:])):
            j = next(j for j, (a, b) in enumerate(zip(idx, idx[1:])) if b <= a)
            bad(f"splits.{name}", f"must be sorted and without repeats; entry {j + 1} ({idx[j + 1]}) follows {idx[j]}")
        if idx and (idx[0] < 0 or idx[-1] >= num):
            bad(f"splits.{name}", f"indices must be in 0..{num - 1}, got {idx[0] if idx[0] < 0 else idx[-1]}")
        for i in idx:
            if i in seen:
                bad(f"splits.{name}", f"sample {i} is also in split {seen[i]!r}; splits must be disjoint")
            seen[i] = name


def manifest_digest(m: dict) -> str:
    """sha256 of the manifest without its ``manifest_sha256`` field (sorted keys, no spaces): it covers the
    splits, the settings and every shard file's size and checksum, so any edit of them is caught."""
    body = {k: v for k, v in m.items() if k != "manifest_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def check_manifest_seal(root: Path, m: dict) -> None:
    """DatasetError when the manifest's ``manifest_sha256`` does not match its content (an edited split,
    count or checksum). A manifest written before datasets carried it has none and is accepted; the next
    write (``write_manifest``: label, merge, a resumed generate) adds it."""
    if "manifest_sha256" in m and m["manifest_sha256"] != manifest_digest(m):
        raise DatasetError(f"{Path(root) / MANIFEST}: manifest_sha256 does not match its content (splits, shard "
                           "records or settings edited or damaged); restore the dataset from a copy or regenerate it")


def write_manifest(root: Path, manifest: dict):
    """Replace the manifest atomically, sealed with ``manifest_sha256`` (callers that read-modify-write hold
    `locked(root)`); only over a regular file or nothing."""
    root = Path(root)
    manifest.pop("manifest_sha256", None)
    manifest["manifest_sha256"] = manifest_digest(manifest)
    tmp = root / f".{MANIFEST}.{os.getpid()}.tmp"
    safeio.check_target(root / MANIFEST, MANIFEST)
    _write_json(tmp, manifest)
    os.replace(tmp, root / MANIFEST)
    _fsync_dir(root)


def file_record(d: Path, files: Iterable[str]) -> tuple[dict, dict]:
    """({file: sha256}, {file: bytes}) of ``files`` in folder ``d``: a shard record's checksums and sizes."""
    return ({f: sha256(d / f) for f in files}, {f: os.path.getsize(d / f) for f in files})


def write_shard(root: Path, k: int, base: dict[str, np.ndarray], meta: list[dict]) -> dict:
    """Write shard k atomically (temporary directory, fsync, rename); returns its manifest record.

    Does not touch the manifest; `add_shard_to_manifest` records it.
    """
    root = Path(root)
    n = len(meta)
    for key, v in base.items():
        if v.shape[:1] != (n,):
            raise ValueError(f"write_shard: base array {key!r} has leading dim {v.shape[:1]}, expected {n} samples")
    name = shard_name(k)
    tmp = root / f".tmp-{name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    _write_npz(tmp / "base.npz", base)
    _write_json(tmp / "meta.json", meta)
    _fsync_dir(tmp)
    final = root / name
    if final.exists():
        raise DatasetError(f"{final}: already exists; refusing to overwrite a complete shard")
    os.rename(tmp, final)
    _fsync_dir(root)
    sha, size = file_record(final, ["base.npz", "meta.json"])
    return {"name": name, "num": n, "sha256": sha, "bytes": size, "layers": []}


def add_shard_to_manifest(root: Path, record: dict):
    root = Path(root)
    with locked(root):
        m = read_manifest(root)
        m["shards"] = sorted([s for s in m["shards"] if s["name"] != record["name"]] + [record],
                             key=lambda s: s["name"])
        write_manifest(root, m)


def write_layer(root, shard, name: str, arrays: dict[str, np.ndarray], attrs: dict | None = None) -> dict:
    """Add (or replace) layer `name` of `shard` (index or 'shard-00000') atomically; record its checksum.

    Every array must lead with the shard's sample count; array keys become sample-dict keys, so they
    may not clash with base fields or other layers' keys. `attrs` (JSON values) describe the layer for
    every shard (e.g. the labeler's embodiment names): kept in the manifest's `layer_attrs[name]`.
    """
    root = Path(root)
    if not isinstance(name, str) or not _LAYER_RE.match(name) or name in ("base", "meta", "manifest"):
        raise ValueError(f"write_layer: name must match [a-z][a-z0-9_]* and not be base/meta/manifest, got {name!r}")
    if not isinstance(arrays, dict) or not arrays:
        raise TypeError("write_layer: arrays must be a non-empty dict of numpy arrays")
    sname = shard_name(shard) if isinstance(shard, (int, np.integer)) else str(shard)
    m = read_manifest(root)
    validate_manifest(root, m, complete=False)  # shard names confined to the dataset folder
    rec = next((s for s in m["shards"] if s["name"] == sname), None)
    if rec is None:
        raise DatasetError(f"{root}: shard {sname!r} is not in the manifest (known: {len(m['shards'])} shards)")
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    for k, v in arrays.items():
        if v.shape[:1] != (rec["num"],):
            raise ValueError(f"write_layer: {name}.{k} has leading dim {v.shape[:1]}, shard {sname} has {rec['num']} samples")
        if v.dtype.kind in "fc" and not np.all(np.isfinite(v)):
            raise ValueError(f"write_layer: {name}.{k} contains NaN or inf")
    taken = set(BASE_FIELDS) | set(META_FIELDS)
    for lay, keys in m.get("layer_fields", {}).items():
        if lay != name:
            taken |= set(keys)
    clash = sorted(set(arrays) & taken)
    if clash:
        raise ValueError(f"write_layer: {name} keys {clash} clash with base fields or other layers")
    d = root / sname
    safeio.check_inside(d, root, f"shard {sname}")  # a shard folder linked out of the dataset is not written
    safeio.check_target(d / f"{name}.npz", f"shard {sname}: {name}.npz")
    safeio.remove_stale_temps(d)  # of killed labelers (their PID is gone)
    tmp = d / f".{name}.npz.{os.getpid()}.tmp"
    _write_npz(tmp, arrays)
    sha = sha256(tmp)
    size = os.path.getsize(tmp)
    os.replace(tmp, d / f"{name}.npz")
    _fsync_dir(d)
    with locked(root):
        m = read_manifest(root)
        rec = next(s for s in m["shards"] if s["name"] == sname)
        rec["sha256"][f"{name}.npz"] = sha
        rec["bytes"][f"{name}.npz"] = size
        rec["layers"] = sorted(set(rec["layers"]) | {name})
        m.setdefault("layer_fields", {})[name] = sorted(set(m.get("layer_fields", {}).get(name, [])) | set(arrays))
        if attrs is not None:
            m.setdefault("layer_attrs", {})[name] = json.loads(json.dumps(attrs))
        write_manifest(root, m)
    return rec


# --------------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------------
class Dataset:
    """Random access to a dataset directory: `ds[i]` is a dict; `ds.arrays(names, split)` bulk arrays.

    Arrays of `ds[i]` are read-only views of the memory-mapped shard files (copy before modifying).

    Sample dicts hold the base arrays (rgb, depth, seg, instance, rgb64, seg64, start_px, goal_px,
    cam_K, cam_T_world, topdown, ...), the per-sample meta (instruction, categories, target, split, ...)
    and every layer's arrays (cost_maps, ref_traces, label_status, ... once labeled).
    """

    def __init__(self, root, verify: bool = True, check_layers: bool = True):
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        validate_manifest(self.root, self.manifest)
        check_manifest_seal(self.root, self.manifest)
        self.verify_on_read = verify
        self._verified: set[str] = set()
        self._cache: dict[str, dict] = {}
        self._starts = []
        n = 0
        for s in self.manifest["shards"]:
            self._starts.append(n)
            n += s["num"]
            d = self.root / s["name"]
            if not d.is_dir():
                raise DatasetError(f"{self.root}: shard {s['name']} is missing (listed in the manifest)")
            try:  # every file a regular file inside the dataset folder (no device, FIFO, link out of it)
                safeio.check_inside(d, self.root, f"shard {s['name']}")
                for f, size in s["bytes"].items():
                    if not check_layers and f not in ("base.npz", "meta.json"):
                        continue  # the labeler reads no layer and redoes a damaged one
                    p = d / f
                    if not p.exists():
                        raise DatasetError(f"{self.root}: shard {s['name']}: file {f} is missing")
                    got = safeio.check_file(p, root=self.root, what=f"shard {s['name']}: file {f}")
                    if got != size:
                        raise DatasetError(f"{self.root}: shard {s['name']}: file {f} has {got} bytes, "
                                           f"the manifest says {size} (partial or corrupt shard)")
            except safeio.UnsafeFileError as e:
                raise DatasetError(str(e)) from None
        self._n = n
        self._starts_arr = np.asarray(self._starts + [n])

    def __len__(self) -> int:
        return self._n

    @property
    def resolution(self) -> int:
        return int(self.manifest["resolution"])

    def split_indices(self, split: str) -> np.ndarray:
        if split not in self.manifest["splits"]:
            raise DatasetError(f"split: expected one of {sorted(self.manifest['splits'])}, got {split!r}")
        return np.asarray(self.manifest["splits"][split], np.int64)

    def shard_file(self, k: int, filename: str) -> dict[str, np.ndarray]:
        """The arrays of one recorded `.npz` file of shard position k (e.g. "base.npz"), memory-mapped and
        read-only, after its checksum (if this dataset verifies on read) and row counts are checked."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k < len(self.manifest["shards"]):
            raise IndexError(f"shard: expected a position 0..{len(self.manifest['shards']) - 1}, got {k!r}")
        s = self.manifest["shards"][int(k)]
        if filename not in s["sha256"] or not filename.endswith(".npz"):
            raise DatasetError(f"{self.root}: shard {s['name']}: no recorded file {filename!r} "
                               f"(has {sorted(s['sha256'])})")
        p = self.root / s["name"] / filename
        if p.exists():
            try:
                safeio.check_file(p, root=self.root, what=f"shard {s['name']}: file {filename}")
            except safeio.UnsafeFileError as e:
                raise DatasetError(str(e)) from None
        if not p.is_file() or os.path.getsize(p) != s["bytes"][filename]:
            got = f"{os.path.getsize(p)} bytes" if p.is_file() else "missing"
            raise DatasetError(f"{self.root}: shard {s['name']}: file {filename} is {got}, the manifest says "
                               f"{s['bytes'][filename]} bytes (partial or corrupt shard)")
        if self.verify_on_read and (s["name"] not in self._verified and sha256(p) != s["sha256"][filename]):
            raise DatasetError(f"{self.root}: shard {s['name']}: file {filename} fails its SHA-256 check (corrupt shard)")
        arrays = load_npz_mmap(p)
        for key, a in arrays.items():
            if a.shape[:1] != (s["num"],):
                raise DatasetError(f"{self.root}: shard {s['name']}: {filename} array {key!r} has "
                                   f"{a.shape[0] if a.ndim else 'no'} rows, the manifest says {s['num']} samples")
        self._check_kinds(s["name"], filename, arrays)
        return arrays

    def shard_meta(self, k: int) -> list[dict]:
        """meta.json of shard position k (read with its manifest size as the bound): a list of the
        manifest's number of sample objects, each with an integer ``index`` and a known ``split``."""
        s = self.manifest["shards"][int(k)]
        p = self.root / s["name"] / "meta.json"
        try:
            meta = json.loads(safeio.read_bytes(p, max_bytes=s["bytes"]["meta.json"], root=self.root,
                                                what=f"shard {s['name']}: meta.json"))
        except safeio.UnsafeFileError as e:
            raise DatasetError(str(e)) from None
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
            raise DatasetError(f"{self.root}: shard {s['name']}: meta.json is corrupt ({str(e)[:200]})") from None
        if not isinstance(meta, list) or len(meta) != s["num"] or not all(isinstance(x, dict) for x in meta):
            got = f"{len(meta)} entries" if isinstance(meta, list) else type(meta).__name__
            raise DatasetError(f"{self.root}: shard {s['name']}: meta.json has {got}, expected a list of "
                               f"{s['num']} sample objects")
        lo = sum(x["num"] for x in self.manifest["shards"][:int(k)])
        for j, x in enumerate(meta):
            if "index" in x and x["index"] != lo + j:
                raise DatasetError(f"{self.root}: shard {s['name']}: meta.json entry {j} has index {x['index']!r}, "
                                   f"expected {lo + j}")
        return meta

    def _check_kinds(self, name: str, filename: str, arrays: dict) -> None:
        for key, a in arrays.items():
            want = BASE_KINDS.get(key)
            if want is None:
                continue
            ok = a.dtype == np.uint8 if want == "u1" else a.dtype.kind in want
            if not ok:
                raise DatasetError(f"{self.root}: shard {name}: {filename} array {key!r} has dtype {a.dtype}, "
                                   f"expected {'uint8' if want == 'u1' else 'an integer' if want == 'iu' else 'a float'} "
                                   "array")
            if want == "f" and a.size and np.isnan(a).any():
                raise DatasetError(f"{self.root}: shard {name}: {filename} array {key!r} contains NaN")

    def shard_arrays(self, k: int) -> dict[str, np.ndarray]:
        """Every array (base and layers, memory-mapped, read-only) of shard position k, checked as `ds[i]`."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k < len(self.manifest["shards"]):
            raise IndexError(f"shard: expected a position 0..{len(self.manifest['shards']) - 1}, got {k!r}")
        return self._shard(int(k))["arrays"]

    def verify(self):
        """Hash every file of every shard now (DatasetError on the first mismatch)."""
        for s in self.manifest["shards"]:
            self._check(s)

    def _check(self, s):
        if s["name"] in self._verified:
            return
        d = self.root / s["name"]
        for f, h in s["sha256"].items():
            if sha256(d / f) != h:
                raise DatasetError(f"{self.root}: shard {s['name']}: file {f} fails its SHA-256 check (corrupt shard)")
        self._verified.add(s["name"])

    def _shard(self, k: int) -> dict:
        s = self.manifest["shards"][k]
        if s["name"] not in self._cache:
            if self.verify_on_read:
                self._check(s)
            d = self.root / s["name"]
            arrays = load_npz_mmap(d / "base.npz")
            for lay in s["layers"]:
                arrays.update(load_npz_mmap(d / f"{lay}.npz"))
            meta = self.shard_meta(k)
            if not isinstance(meta, list) or len(meta) != s["num"] or not all(isinstance(x, dict) for x in meta):
                got = f"{len(meta)} entries" if isinstance(meta, list) else type(meta).__name__
                raise DatasetError(f"{self.root}: shard {s['name']}: meta.json has {got}, expected a list of "
                                   f"{s['num']} sample objects")
            for key, a in arrays.items():
                if a.shape[:1] != (s["num"],):
                    raise DatasetError(f"{self.root}: shard {s['name']}: array {key!r} has {a.shape[0] if a.ndim else 'no'} rows, "
                                       f"the manifest says {s['num']} samples")
            self._check_kinds(s["name"], "base.npz", arrays)
            self._cache[s["name"]] = {"arrays": arrays, "meta": meta}
        return self._cache[s["name"]]

    def locate(self, i: int) -> tuple[int, int]:
        """(shard position, row) of global sample index i."""
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"index: expected an int, got {type(i).__name__}")
        if not 0 <= i < self._n:
            raise IndexError(f"index {i} out of range for a dataset of {self._n} samples")
        k = int(np.searchsorted(self._starts_arr, i, side="right") - 1)
        return k, int(i - self._starts[k])

    def __getitem__(self, i: int) -> dict[str, Any]:
        k, r = self.locate(i)
        sh = self._shard(k)
        out = {name: np.asarray(a[r]) for name, a in sh["arrays"].items()}
        out.update(sh["meta"][r])
        return out

    def arrays(self, names: Iterable[str], split: str | None = None) -> dict[str, np.ndarray]:
        """Bulk arrays `names` for a split (all samples if None), rows in increasing global index."""
        names = list(names)
        idx = np.arange(self._n) if split is None else self.split_indices(split)
        parts: dict[str, list] = {n: [] for n in names}
        for k, s in enumerate(self.manifest["shards"]):
            lo, hi = self._starts[k], self._starts[k] + s["num"]
            sel = idx[(idx >= lo) & (idx < hi)] - lo
            if sel.size == 0:
                continue
            arrs = self._shard(k)["arrays"]
            for n in names:
                if n not in arrs:
                    raise KeyError(f"arrays: {n!r} not in shard {s['name']} (has {sorted(arrs)})")
                parts[n].append(np.asarray(arrs[n][sel]))
        out = {}
        for n, v in parts.items():
            if v:
                out[n] = np.concatenate(v)
            else:  # empty split: keep the trailing shape and dtype
                a = self._shard(0)["arrays"].get(n) if self.manifest["shards"] else None
                out[n] = np.zeros((0,) + (a.shape[1:] if a is not None else ()), a.dtype if a is not None else np.float32)
        return out

    def meta(self, split: str | None = None) -> list[dict]:
        idx = np.arange(self._n) if split is None else self.split_indices(split)
        out = []
        for i in idx:
            k, r = self.locate(int(i))
            out.append(self._shard(k)["meta"][r])
        return out


def open(root, verify: bool = True, check_layers: bool = True) -> Dataset:  # noqa: A001 - the contract's name
    """Open a dataset directory for reading (see `Dataset`); `verify=False` skips the checksums (not the other
    checks), `check_layers=False` the size checks of layer files (for a writer that replaces them)."""
    return Dataset(root, verify=verify, check_layers=check_layers)


class SplitView:
    """The samples of one split of a ``Dataset`` as a sequence: ``view[i]`` is ``dataset[indices[i]]``
    (``indices``: global sample indices, e.g. ``dataset.split_indices(name)``)."""

    def __init__(self, dataset: Dataset, indices):
        self.dataset, self.indices = dataset, [int(i) for i in indices]

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.dataset[self.indices[i]]


def open_split(root, split: str, verify: bool = True) -> SplitView:
    """One split (``"train"``, ``"val"``, ``"test"``, ...) of a dataset directory as a sequence of sample
    dicts: ``open(root, verify)`` with its ``split_indices(split)``."""
    ds = open(root, verify=verify)
    return SplitView(ds, ds.split_indices(split))
