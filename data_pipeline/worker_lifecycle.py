"""Worker processes that die with their parent (`ctjax generate --workers N`, `ctjax label --workers N`).

`die_with_parent(parent_pid)` is the first thing a worker runs. It

1. on Linux asks the kernel for a parent-death signal (prctl(PR_SET_PDEATHSIG, SIGKILL) through ctypes): the
   moment the process that started the worker exits, for whatever reason (kill -9 included), the kernel
   kills the worker, so it cannot write a file after its parent is gone;
2. everywhere starts a watchdog thread that polls `os.getppid()` every `WATCHDOG_S` seconds and ends the
   worker with `os._exit` once the parent has changed (portability: macOS and other systems have no prctl);
3. checks once that the parent is still the one named (it may have died before step 1 ran).

A worker killed this way frees nothing itself; what it held is freed by the kernel (file descriptors, its
mappings of shared memory) and by multiprocessing's resource tracker, which unlinks the parent's shared
memory segments and semaphores once every process holding its pipe (the parent and all workers) is gone.

Caveat: the kernel's parent-death signal follows the *thread* that started the worker; the pools here are
started from the thread that runs the command and lives until they are shut down.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
import threading

PR_SET_PDEATHSIG = 1
WATCHDOG_S = 0.2


def set_parent_death_signal(sig: int = signal.SIGKILL) -> bool:
    """Ask the Linux kernel to send `sig` to this process when its parent exits; False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch(parent: int, interval: float) -> None:
    ev = threading.Event()
    while not ev.wait(interval):
        if os.getppid() != parent:
            os._exit(1)  # noqa: SLF001 - no cleanup handlers: nothing may be written after the parent died


def die_with_parent(parent: int, interval: float = WATCHDOG_S, use_signal: bool = True) -> None:
    """Make this (worker) process end when process `parent` (its parent) does; see the module docstring.

    `use_signal=False` relies on the watchdog alone (as on systems without prctl; used by the tests)."""
    if use_signal:
        set_parent_death_signal(signal.SIGKILL)
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)
    threading.Thread(target=_watch, args=(parent, interval), name="parent-watchdog", daemon=True).start()


def parent_alive(parent: int) -> bool:
    """True while `parent` is still this process's parent (a check before writing anything)."""
    return os.getppid() == parent
