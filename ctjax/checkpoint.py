"""Checkpoints: safetensors + JSON, written atomically, checksummed, the last k kept. Never pickle.

A checkpoint of step s is ``DIR/step_{s:08d}.safetensors`` (every array under its flattened pytree path,
C-contiguous) and ``DIR/step_{s:08d}.json`` (format/version, step, metadata, resolved config, the tree's
key names, the safetensors file's byte count and sha256, and ``manifest_sha256``: the sha256 of the JSON
itself without that field, canonically serialised). The JSON is written last, so a checkpoint exists
only when its JSON exists; both files are written to a temporary name and renamed into place.

Integrity (issue 17). ``restore`` / ``load_flat`` read the safetensors file once, check its size and
sha256 against the JSON (whose own checksum is checked first) and parse the very bytes they hashed; a
missing, unreadable, truncated, damaged or edited file raises ``IntegrityError`` (a ``ValueError``)
naming the file, what is wrong and what to do. ``restore`` then rebuilds the pytree against a template
(an ``eval_shape`` of the state) and rejects missing, extra or misshapen keys by name.

Choices:
  * No silent fallback. A checkpoint that fails verification stops the run; the message names the newest
    older step that does verify and the two ways to use it: move the damaged step's files aside, or set
    ``CTJAX_CHECKPOINT_FALLBACK=1`` (or pass ``fallback=True``), which skips every failing step with a
    warning naming its file and restores the newest one that verifies.
  * Checkpoints written before checksums (no ``manifest_sha256``) are refused with a message; with
    ``CTJAX_ALLOW_UNVERIFIED=1`` they load with a warning (keys and shapes are still checked, the
    content cannot be).
Since training resumes (and a finished run re-exports ``RUN/model``) only through ``restore``, a
finished run is never re-exported from a checkpoint that fails verification.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import load
from safetensors.numpy import save as st_save

from ctjax import safeio
from ctjax.pytree import flatten_params, path_to_key

FORMAT = "ctjax-checkpoint"
VERSION = 2
ENV_FALLBACK = "CTJAX_CHECKPOINT_FALLBACK"
ENV_ALLOW_UNVERIFIED = "CTJAX_ALLOW_UNVERIFIED"
_STEP_RE = re.compile(r"step_(\d{8})\.json$")
_HEX64 = re.compile(r"[0-9a-f]{64}")
#: the most bytes read from a weight file whose manifest states no size (legacy, unverified loads)
MAX_UNSIZED_WEIGHT_BYTES = 16 << 30


class IntegrityError(ValueError):
    """A checkpoint or model file is missing, unreadable, truncated, damaged or edited (``path`` names it)."""

    def __init__(self, path, problem: str, advice: str = ""):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}" + (f". {advice}" if advice else ""))


def _env_on(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


# ------------------------------------------------------------------------------------------- checksums
def sha256_bytes(data) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def manifest_digest(meta: dict) -> str:
    """sha256 of a JSON manifest without its ``manifest_sha256`` field (sorted keys, no spaces): a
    round trip through ``json.loads`` / ``json.dumps`` gives the same text, so any edit changes it."""
    body = {k: v for k, v in meta.items() if k != "manifest_sha256"}
    return sha256_bytes(json.dumps(body, sort_keys=True, separators=(",", ":")).encode())


def seal(meta: dict) -> dict:
    """``meta`` with its ``manifest_sha256`` set."""
    out = {k: v for k, v in meta.items() if k != "manifest_sha256"}
    out["manifest_sha256"] = manifest_digest(out)
    return out


def file_entry(name: str, data: bytes) -> dict:
    return {"file": name, "bytes": len(data), "sha256": sha256_bytes(data)}


def _read_bytes(path: Path, what: str, advice: str, max_bytes: int = safeio.MAX_MANIFEST_BYTES) -> bytes:
    """The bytes of ``path`` through ``safeio.read_bytes``: a regular file inside its folder (no special
    file, no symlink out of it), at most ``max_bytes``; IntegrityError naming the file otherwise."""
    path = Path(path)
    try:
        return safeio.read_bytes(path, max_bytes=max_bytes, root=path.parent, what=what)
    except FileNotFoundError:
        raise IntegrityError(path, f"missing ({what})", advice) from None
    except safeio.UnsafeFileError as e:
        raise IntegrityError(path, e.problem, advice) from None
    except OSError as e:
        raise IntegrityError(path, f"cannot be read ({what}: {e.strerror or e})", advice) from None


def read_json(path: Path, what: str, advice: str = "") -> dict:
    """A JSON object from ``path``; IntegrityError naming the file when it is unreadable or not JSON."""
    text = _read_bytes(path, what, advice)
    try:
        obj = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError, ValueError) as e:
        raise IntegrityError(path, f"not valid JSON ({what}; truncated or damaged: {str(e)[:120]})", advice) from None
    if not isinstance(obj, dict):
        raise IntegrityError(path, f"expected a JSON object ({what}), got {type(obj).__name__}", advice)
    return obj


def check_sealed(path: Path, meta: dict, what: str, advice: str = "") -> bool:
    """True when ``meta`` carries a matching ``manifest_sha256``; False for a manifest written before
    checksums; IntegrityError naming ``path`` when it does not match (the file was edited or damaged)."""
    if "manifest_sha256" not in meta:
        return False
    got = meta["manifest_sha256"]
    if not isinstance(got, str) or got != manifest_digest(meta):
        raise IntegrityError(path, f"manifest_sha256 does not match its content ({what} edited or damaged)", advice)
    return True


def read_verified(path: Path, entry, what: str, advice: str = "", *, verify: bool = True) -> bytes:
    """The bytes of ``path``, checked against ``entry`` ({"bytes", "sha256"}) unless ``verify`` is False;
    IntegrityError naming the file when it is missing, unreadable, of the wrong size or checksum."""
    want_n, want_sha = entry.get("bytes"), entry.get("sha256")
    bound = want_n if verify and isinstance(want_n, int) and not isinstance(want_n, bool) and want_n >= 0 else None
    try:
        data = _read_bytes(path, what, advice, MAX_UNSIZED_WEIGHT_BYTES if bound is None else bound)
    except IntegrityError as e:
        if bound is not None and e.problem.endswith("allowed"):  # a regular file larger than the manifest says
            raise IntegrityError(path, f"sha256 and size do not match the manifest: more than {want_n} bytes, "
                                 f"expected {want_n} ({what} extended)", advice) from None
        raise
    if not verify:
        return data
    if want_n is not None and len(data) != want_n:
        raise IntegrityError(path, f"sha256 and size do not match the manifest: {len(data)} bytes, expected {want_n} "
                             f"({what} truncated or extended)", advice)
    if sha256_bytes(data) != want_sha:
        raise IntegrityError(path, f"sha256 does not match the manifest ({what} changed or damaged)", advice)
    return data


def parse_safetensors(path: Path, data: bytes, what: str, advice: str = "") -> dict[str, np.ndarray]:
    try:
        flat = load(data)
    except Exception as e:  # noqa: BLE001 - safetensors raises its own SafetensorError (and others)
        raise IntegrityError(path, f"not a readable safetensors file ({what}: {type(e).__name__}: {str(e)[:120]})",
                             advice) from None
    return dict(flat)


def _to_numpy_tree(tree):
    def conv(x):
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.ascontiguousarray(np.asarray(x))

    return jax.tree_util.tree_map(conv, tree)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file, fsync and rename (never a partial file; only
    over a regular file or nothing: ``safeio.atomic_write_bytes``)."""
    safeio.atomic_write_bytes(path, data, what="output file")


def remove_stale_temps(directory: Path) -> list[Path]:
    """Temporary files of an interrupted save in ``directory``: ``.NAME.PID.tmp`` of a dead process, and
    ``NAME.tmp`` written before temporary names carried the PID."""
    gone = safeio.remove_stale_temps(directory)
    for f in Path(directory).glob("step_*.tmp") if Path(directory).is_dir() else []:
        f.unlink(missing_ok=True)
        gone.append(f)
    return gone


# ---------------------------------------------------------------------------------------- save / list
def _names(step: int) -> tuple[str, str]:
    return f"step_{step:08d}.safetensors", f"step_{step:08d}.json"


def save(directory: str | Path, step: int, tree, *, metadata: dict | None = None, keep: int = 3) -> Path:
    """Save ``tree`` (a pytree of arrays; PRNG keys are stored as their key data) as step ``step``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(directory)
    flat = flatten_params(_to_numpy_tree(tree))
    st_name, json_name = _names(step)
    data = st_save({k: np.ascontiguousarray(v) for k, v in flat.items()})
    atomic_write_bytes(directory / st_name, data)
    meta = seal({"format": FORMAT, "version": VERSION, "step": int(step), "keys": sorted(flat),
                 "metadata": metadata or {}, "files": {"safetensors": file_entry(st_name, data)}})
    atomic_write_bytes(directory / json_name, json.dumps(meta, indent=1).encode())
    for old in list_steps(directory)[:-keep] if keep > 0 else []:
        for name in reversed(_names(old)):  # the JSON first: a step exists while its JSON does
            (directory / name).unlink(missing_ok=True)
    return directory / st_name


def list_steps(directory: str | Path) -> list[int]:
    """The steps of ``directory``: one per ``step_*.json`` (written last, so a step killed mid-write is not
    listed; a JSON whose safetensors file has gone is listed, and fails verification on load)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return sorted(int(m.group(1)) for p in directory.iterdir() if (m := _STEP_RE.match(p.name)))


def latest_step(directory: str | Path) -> int | None:
    steps = list_steps(directory)
    return steps[-1] if steps else None


# ------------------------------------------------------------------------------------------- verify
def _read_meta(directory: Path, step: int) -> tuple[dict, bool]:
    """(manifest, sealed) of a step; IntegrityError naming the JSON file when it does not verify."""
    st_name, json_name = _names(step)
    path = directory / json_name
    meta = read_json(path, "checkpoint manifest")
    sealed = check_sealed(path, meta, "checkpoint manifest")
    if not sealed:
        if not _env_on(ENV_ALLOW_UNVERIFIED):
            raise IntegrityError(path, "written without checksums (before ctjax checkpoints carried them), so its "
                                 f"content cannot be verified. Set {ENV_ALLOW_UNVERIFIED}=1 to load it anyway "
                                 "(with a warning), or start the run over")
        warnings.warn(f"{path}: a checkpoint without checksums, loaded unverified ({ENV_ALLOW_UNVERIFIED}=1)",
                      stacklevel=3)
        return meta, False
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise IntegrityError(path, f"expected format {FORMAT!r} version {VERSION}, got {meta.get('format')!r} "
                             f"version {meta.get('version')!r}")
    if meta.get("step") != step:
        raise IntegrityError(path, f"records step {meta.get('step')!r}, but its name says step {step}")
    entry = (meta.get("files") or {}).get("safetensors") if isinstance(meta.get("files"), dict) else None
    if (not isinstance(entry, dict) or entry.get("file") != st_name or not isinstance(entry.get("bytes"), int)
            or not isinstance(entry.get("sha256"), str) or not _HEX64.fullmatch(entry["sha256"])):
        raise IntegrityError(path, f"files.safetensors must be {{'file': {st_name!r}, 'bytes': int, 'sha256': "
                             f"64 hex digits}}, got {entry!r}")
    if not isinstance(meta.get("keys"), list):
        raise IntegrityError(path, "keys: expected the list of stored tensor names")
    return meta, True


def _load_step(directory: Path, step: int) -> tuple[dict[str, np.ndarray], dict]:
    st_name, _ = _names(step)
    meta, sealed = _read_meta(directory, step)
    path = directory / st_name
    entry = meta["files"]["safetensors"] if sealed else {}
    data = read_verified(path, entry, "checkpoint tensors", verify=sealed)
    flat = parse_safetensors(path, data, "checkpoint tensors")
    if sealed and sorted(flat) != meta["keys"]:
        raise IntegrityError(path, "tensor names differ from the manifest's keys")
    return flat, meta


def _advice(directory: Path, step: int) -> str:
    older = [s for s in list_steps(directory) if s < step]
    for s in reversed(older):
        try:
            _load_step(directory, s)
        except IntegrityError:
            continue
        st_name, json_name = _names(step)
        return (f"The newest step that verifies is {s}: to resume from it, move {directory / st_name} and "
                f"{directory / json_name} aside, or set {ENV_FALLBACK}=1 to skip failing steps with a warning")
    return f"No other step in {directory} verifies: restore the files from a copy, or delete {directory} to start over"


def verify(directory: str | Path, step: int) -> dict:
    """Check one step's files (manifest checksum, size and sha256 of the tensors, their names); returns
    its manifest or raises IntegrityError naming the file."""
    directory = Path(directory)
    try:
        return _load_step(directory, step)[1]
    except IntegrityError as e:
        raise IntegrityError(e.path, e.problem, _advice(directory, step)) from None


def load_flat(directory: str | Path, step: int) -> tuple[dict[str, np.ndarray], dict]:
    """(flat arrays, manifest) of a verified step; IntegrityError naming the file otherwise."""
    directory = Path(directory)
    try:
        return _load_step(directory, step)
    except IntegrityError as e:
        raise IntegrityError(e.path, e.problem, _advice(directory, step)) from None


def restore(directory: str | Path, template, step: int | None = None, *, fallback: bool | None = None):
    """Restore the checkpoint ``step`` (default: latest) into a pytree shaped like ``template``.

    Every file is verified first (see the module docstring). ``fallback`` (default: the environment
    variable ``CTJAX_CHECKPOINT_FALLBACK``) applies when ``step`` is None: failing steps are skipped with a
    warning naming the file, and the newest step that verifies is restored. Leaves of ``template`` that
    are typed PRNG keys are rebuilt with ``jax.random.wrap_key_data``. Returns (tree, metadata).
    """
    directory = Path(directory)
    fallback = _env_on(ENV_FALLBACK) if fallback is None else fallback
    if step is None:
        steps = list_steps(directory)
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {directory}")
        if fallback:
            first_error = None
            for s in reversed(steps):
                try:
                    flat, meta = _load_step(directory, s)
                    step = s
                    break
                except IntegrityError as e:
                    first_error = first_error or e
                    warnings.warn(f"skipping checkpoint step {s}: {e} ({ENV_FALLBACK}=1)", stacklevel=2)
            else:
                raise IntegrityError(first_error.path, first_error.problem,
                                     f"No step in {directory} verifies: restore the files from a copy, or delete "
                                     f"{directory} to start over")
        else:
            step = steps[-1]
            flat, meta = load_flat(directory, step)
    else:
        flat, meta = load_flat(directory, step)
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    want = {}
    for path, leaf in leaves:
        want[path_to_key(path)] = leaf
    st_path = directory / _names(step)[0]
    missing = sorted(set(want) - set(flat))
    extra = sorted(set(flat) - set(want))
    if missing or extra:
        raise IntegrityError(st_path, f"missing keys {missing}, unexpected keys {extra}")
    out, wrong = [], []
    for key, leaf in want.items():
        arr = flat[key]
        if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            out.append(jax.random.wrap_key_data(jnp.asarray(arr)))
            continue
        if np.shape(leaf) == () and arr.shape == (1,):  # safetensors stores 0-d arrays as [1]
            arr = arr.reshape(())
        if tuple(arr.shape) != tuple(np.shape(leaf)):
            raise IntegrityError(st_path, f"key {key}: expected shape {tuple(np.shape(leaf))}, got {tuple(arr.shape)}")
        want_dtype = np.dtype(getattr(leaf, "dtype", np.asarray(leaf).dtype))
        if arr.dtype != want_dtype:  # exact: a float16 or int32 copy of float32 weights is not restored by a cast
            wrong.append(f"{key}: expected {want_dtype.name}, got {arr.dtype.name}")
        out.append(arr)
    if wrong:
        raise IntegrityError(st_path, f"wrong dtypes ({len(wrong)} tensors): {'; '.join(wrong[:5])}"
                             + (" ..." if len(wrong) > 5 else ""))
    if "step" in flat and np.asarray(flat["step"]).size == 1 and np.issubdtype(flat["step"].dtype, np.integer):
        got = int(np.asarray(flat["step"]).reshape(()))
        if got != meta.get("step", got):
            raise IntegrityError(st_path, f"the step tensor says {got}, the manifest step {meta.get('step')} "
                                 "(the files do not belong together)")
    out = [x if isinstance(x, jax.Array) else jnp.asarray(x) for x in out]
    return jax.tree_util.tree_unflatten(treedef, out), meta
