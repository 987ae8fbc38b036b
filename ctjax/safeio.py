"""Safe file I/O: the one helper every reader and writer of ctjax artefacts goes through (issue 30).

Reading (``read_bytes``, ``read_text``, ``check_file``): a weight file, checkpoint, shard, manifest or
config is read only when it is a *regular file*, *inside its root* (the run, model or dataset directory;
a symlink that resolves outside is refused) and *no larger than a bound* (the size its manifest states,
or a documented cap, ``MAX_MANIFEST_BYTES`` / ``MAX_CONFIG_BYTES``). The file is opened with
``O_NONBLOCK`` (a FIFO does not hang the open), its type and size come from ``fstat`` of the open
descriptor (what is checked is what is read), and at most ``max_bytes + 1`` bytes are read, so
``/dev/zero`` or a file that grows cannot exhaust memory. A refusal raises ``UnsafeFileError`` (a
``UserError``: one line, exit 2 at the command line) naming the path and what was expected.

Writing (``check_target``, ``atomic_write_bytes``): an output path may name a regular file or nothing;
an existing device, FIFO, socket or folder (also through a symlink) is refused before anything is
written. The data go to ``.NAME.PID.tmp`` beside it (created exclusively, never following a symlink),
are fsynced and renamed over the target, so no partial file is ever left under the final name, and a
failed write (disk full, read-only, file too large) removes its temporary file.
``remove_stale_temps`` deletes the temporary files of processes that are gone (at the start of a writer).

Locking (``writer_lock``): one writer per run and per dataset. ``fcntl.flock`` on ``DIR/.ctjax.lock``
(exclusive, or shared for one of several ``--shards`` parts, which also take an exclusive lock of their
own part); the holder writes its PID into the lock file, and a second writer gets ``LockedError`` (a
``UserError``) naming that PID. The lock is advisory and released by the kernel when the holder dies
(kill -9 included), so a stale lock file never blocks a later run.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import stat
from pathlib import Path

from ctjax.errors import UserError

#: caps for files whose size no manifest states (JSON manifests, TOML configs, tokenizer files)
MAX_MANIFEST_BYTES = 64 << 20
MAX_CONFIG_BYTES = 4 << 20
LOCK_NAME = ".ctjax.lock"
_TMP_RE = re.compile(r"^\..+\.(\d+)\.tmp$")

_KINDS = ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"),
          (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a folder"), (stat.S_ISLNK, "a symlink"))


class UnsafeFileError(UserError):
    """A file that is not a regular file inside its root, or larger than its bound (``path`` names it)."""

    def __init__(self, path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class LockedError(UserError):
    """Another process holds the writer lock of a run or dataset directory (``pid`` names it)."""

    def __init__(self, directory, what: str, pid: int | None):
        self.pid = pid
        who = f"PID {pid}" if pid else "another process"
        super().__init__(f"{directory}: {what} is being written by {who} (lock {Path(directory) / LOCK_NAME}); "
                         "wait for it to finish or stop it, or use another directory")


def kind_of(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def inside(path, root) -> bool:
    """True when ``path`` (symlinks resolved) lies in ``root`` (symlinks resolved) or is it."""
    real, base = os.path.realpath(path), os.path.realpath(root)
    return real == base or real.startswith(base.rstrip(os.sep) + os.sep)


def check_inside(path, root, what: str = "file") -> None:
    if root is not None and not inside(path, root):
        raise UnsafeFileError(path, f"{what} resolves to {os.path.realpath(path)}, outside {root} (a symlink out "
                                    "of its directory is not followed); replace the link with the file itself")


def check_file(path, *, root=None, what: str = "file", max_bytes: int | None = None) -> int:
    """The size of ``path`` after checking it is a regular file (inside ``root``, at most ``max_bytes``);
    FileNotFoundError when missing, UnsafeFileError otherwise. Does not open it."""
    check_inside(path, root, what)
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        raise UnsafeFileError(path, f"{what} is {kind_of(st.st_mode)}; expected a regular file")
    if max_bytes is not None and st.st_size > max_bytes:
        raise UnsafeFileError(path, f"{what} has {st.st_size} bytes, more than the {max_bytes} allowed")
    return st.st_size


def read_bytes(path, *, max_bytes: int, root=None, what: str = "file") -> bytes:
    """The bytes of the regular file ``path`` (inside ``root`` when given), at most ``max_bytes`` of them.

    FileNotFoundError / PermissionError / IsADirectoryError as ``open`` raises them; UnsafeFileError for a
    special file, a link out of ``root`` or a file over the bound (checked on the open descriptor, and
    again while reading: never more than ``max_bytes + 1`` bytes are read)."""
    check_inside(path, root, what)
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            if stat.S_ISDIR(st.st_mode):
                raise IsADirectoryError(errno.EISDIR, f"{what} is a folder; expected a file", str(path))
            raise UnsafeFileError(path, f"{what} is {kind_of(st.st_mode)}; expected a regular file")
        if st.st_size > max_bytes:
            raise UnsafeFileError(path, f"{what} has {st.st_size} bytes, more than the {max_bytes} allowed")
        os.set_blocking(fd, True)
        parts, got = [], 0
        while got <= max_bytes:
            chunk = os.read(fd, min(1 << 22, max_bytes + 1 - got))
            if not chunk:
                break
            parts.append(chunk)
            got += len(chunk)
        if got > max_bytes:
            raise UnsafeFileError(path, f"{what} grew past the {max_bytes} bytes allowed while being read")
        return b"".join(parts)
    finally:
        os.close(fd)


def read_text(path, *, max_bytes: int = MAX_CONFIG_BYTES, root=None, what: str = "file") -> str:
    """``read_bytes`` decoded as UTF-8 (UnicodeDecodeError, a ValueError, when it is not)."""
    return read_bytes(path, max_bytes=max_bytes, root=root, what=what).decode("utf-8")


# ---------------------------------------------------------------------------------------------- writing
def check_target(path, what: str = "output") -> Path:
    """``path`` as a Path after checking that it names a regular file or nothing (symlinks followed): an
    existing device, FIFO, socket or folder raises UnsafeFileError / IsADirectoryError naming it."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        return p
    except NotADirectoryError:
        raise NotADirectoryError(errno.ENOTDIR, f"{what}: a part of the path is not a folder", str(p)) from None
    if stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(errno.EISDIR, f"{what} is a folder; expected a file name", str(p))
    if not stat.S_ISREG(st.st_mode):
        raise UnsafeFileError(p, f"{what} is {kind_of(st.st_mode)}; refusing to replace it (expected a regular "
                                 "file or a new name)")
    return p


def temp_name(path) -> Path:
    p = Path(path)
    return p.with_name(f".{p.name}.{os.getpid()}.tmp")


def fsync_dir(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path, data: bytes, *, what: str = "output", mode: int = 0o644) -> Path:
    """Write ``data`` to ``path`` through ``.NAME.PID.tmp``, fsync and rename: only over a regular file or
    nothing (``check_target``, before and again just before the rename); the temporary file is removed
    when anything fails."""
    p = check_target(path, what)
    tmp = temp_name(p)
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)  # our own leftover (same PID): never followed, never appended to
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
                 | getattr(os, "O_CLOEXEC", 0), mode)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        check_target(p, what)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):
        fsync_dir(p.parent if str(p.parent) else ".")
    return p


def pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(directory, *, all_pids: bool = False) -> list[Path]:
    """Delete ``.NAME.PID.tmp`` files (and legacy ``NAME.tmp``) in ``directory`` whose PID is not a live
    process (``all_pids``: every one, for a writer that holds the directory's exclusive lock); returns them."""
    d = Path(directory)
    gone = []
    if not d.is_dir():
        return gone
    for f in d.iterdir():
        m = _TMP_RE.match(f.name)
        if m:
            pid = int(m.group(1))
            stale = all_pids or pid == os.getpid() or not pid_alive(pid)
        else:
            stale = all_pids and f.name.endswith(".tmp")
        if stale and (f.is_symlink() or f.is_file()):
            with contextlib.suppress(OSError):
                f.unlink()
                gone.append(f)
    return gone


# ---------------------------------------------------------------------------------------------- locking
def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
        return int(text.split()[0]) if text else None
    except (OSError, ValueError, IndexError):
        return None


def _open_lock(path: Path) -> int:
    return os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0), 0o644)


def _try_lock(fd: int, shared: bool) -> bool:
    try:
        fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False


def _write_pid(fd: int) -> None:
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)


def _part_holders(directory: Path) -> list[int]:
    pids = []
    for f in sorted(directory.glob(".ctjax-part-*.lock")):
        try:
            fd = _open_lock(f)
        except OSError:
            continue
        try:
            if not _try_lock(fd, shared=False):
                pid = _read_pid(fd)
                if pid:
                    pids.append(pid)
            else:
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)
    return pids


@contextlib.contextmanager
def writer_lock(directory, what: str = "this directory", *, part: str | None = None, enabled: bool = True):
    """Hold the writer lock of ``directory`` (created if needed) for the ``with`` block.

    Without ``part``: exclusive; a second writer raises LockedError naming the holder's PID. With
    ``part`` (e.g. ``"label-0-4"`` for ``--shards 0:4``): shared with other parts, exclusive against
    a whole-directory writer and against the same part."""
    if not enabled:
        yield
        return
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    main = d / LOCK_NAME
    if main.exists() and not main.is_file() or main.is_symlink():
        raise UnsafeFileError(main, "lock file is not a regular file; remove it")
    fd = _open_lock(main)
    part_fd = None
    try:
        if not _try_lock(fd, shared=part is not None):
            pid = (None if part is not None else next(iter(_part_holders(d)), None)) or _read_pid(fd)
            raise LockedError(d, what, pid)
        if part is None:
            _write_pid(fd)
        else:
            part_path = d / f".ctjax-part-{part}.lock"
            part_fd = _open_lock(part_path)
            if not _try_lock(part_fd, shared=False):
                raise LockedError(d, f"{what} (part {part})", _read_pid(part_fd))
            _write_pid(part_fd)
        yield
    finally:
        if part_fd is not None:
            os.close(part_fd)
        os.close(fd)

