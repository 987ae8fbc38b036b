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
def _sha256(path: Path) -> str:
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
def _locked(root: Path):
    with builtins.open(root / ".lock", "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def read_manifest(root: Path) -> dict:
    root = Path(root)
    p = root / MANIFEST
    if not p.exists():
        raise DatasetError(f"{root}: no {MANIFEST}; not a ctjax dataset (run `ctjax generate --out {root}`)")
    try:
        m = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{p}: corrupt JSON ({e})") from e
    if m.get("schema") != SCHEMA:
        raise DatasetError(f"{p}: schema {m.get('schema')!r}, this code reads schema {SCHEMA}")
    return m


def write_manifest(root: Path, manifest: dict):
    """Replace the manifest atomically (callers that read-modify-write hold `_locked(root)`)."""
    root = Path(root)
    tmp = root / f".{MANIFEST}.{os.getpid()}.tmp"
    _write_json(tmp, manifest)
    os.replace(tmp, root / MANIFEST)
    _fsync_dir(root)


def _file_record(d: Path, files: Iterable[str]) -> tuple[dict, dict]:
    return ({f: _sha256(d / f) for f in files}, {f: os.path.getsize(d / f) for f in files})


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
    sha, size = _file_record(final, ["base.npz", "meta.json"])
    return {"name": name, "num": n, "sha256": sha, "bytes": size, "layers": []}


def add_shard_to_manifest(root: Path, record: dict):
    root = Path(root)
    with _locked(root):
        m = read_manifest(root)
        m["shards"] = sorted([s for s in m["shards"] if s["name"] != record["name"]] + [record],
                             key=lambda s: s["name"])
        write_manifest(root, m)


def write_layer(root, shard, name: str, arrays: dict[str, np.ndarray]) -> dict:
    """Add (or replace) layer `name` of `shard` (index or 'shard-00000') atomically; record its checksum.

    Every array must lead with the shard's sample count; array keys become sample-dict keys, so they
    may not clash with base fields or other layers' keys.
    """
    root = Path(root)
    if not isinstance(name, str) or not _LAYER_RE.match(name) or name in ("base", "meta", "manifest"):
        raise ValueError(f"write_layer: name must match [a-z][a-z0-9_]* and not be base/meta/manifest, got {name!r}")
    if not isinstance(arrays, dict) or not arrays:
        raise TypeError("write_layer: arrays must be a non-empty dict of numpy arrays")
    sname = shard_name(shard) if isinstance(shard, (int, np.integer)) else str(shard)
    m = read_manifest(root)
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
    tmp = d / f".{name}.npz.{os.getpid()}.tmp"
    _write_npz(tmp, arrays)
    sha = _sha256(tmp)
    size = os.path.getsize(tmp)
    os.replace(tmp, d / f"{name}.npz")
    _fsync_dir(d)
    with _locked(root):
        m = read_manifest(root)
        rec = next(s for s in m["shards"] if s["name"] == sname)
        rec["sha256"][f"{name}.npz"] = sha
        rec["bytes"][f"{name}.npz"] = size
        rec["layers"] = sorted(set(rec["layers"]) | {name})
        m.setdefault("layer_fields", {})[name] = sorted(set(m.get("layer_fields", {}).get(name, [])) | set(arrays))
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

    def __init__(self, root, verify: bool = True):
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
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
            for f, size in s["bytes"].items():
                p = d / f
                if not p.exists():
                    raise DatasetError(f"{self.root}: shard {s['name']}: file {f} is missing")
                if os.path.getsize(p) != size:
                    raise DatasetError(f"{self.root}: shard {s['name']}: file {f} has {os.path.getsize(p)} bytes, "
                                       f"the manifest says {size} (partial or corrupt shard)")
        self._n = n
        self._starts_arr = np.asarray(self._starts + [n])

    def __len__(self) -> int:
        return self._n

    @property
    def resolution(self) -> int:
        return int(self.manifest["resolution"])

    def split_indices(self, split: str) -> np.ndarray:
        if split not in self.manifest["splits"]:
            raise ValueError(f"split: expected one of {sorted(self.manifest['splits'])}, got {split!r}")
        return np.asarray(self.manifest["splits"][split], np.int64)

    def verify(self):
        """Hash every file of every shard now (DatasetError on the first mismatch)."""
        for s in self.manifest["shards"]:
            self._check(s)

    def _check(self, s):
        if s["name"] in self._verified:
            return
        d = self.root / s["name"]
        for f, h in s["sha256"].items():
            if _sha256(d / f) != h:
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
            try:
                meta = json.loads((d / "meta.json").read_text())
            except json.JSONDecodeError as e:
                raise DatasetError(f"{self.root}: shard {s['name']}: meta.json is corrupt ({e})") from e
            if len(meta) != s["num"]:
                raise DatasetError(f"{self.root}: shard {s['name']}: meta.json has {len(meta)} entries, expected {s['num']}")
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


def open(root, verify: bool = True) -> Dataset:  # noqa: A001 - the contract's name
    """Open a dataset directory for reading (see `Dataset`)."""
    return Dataset(root, verify=verify)
