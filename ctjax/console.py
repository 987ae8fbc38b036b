"""What a command prints beside its results: progress, and no noise from optional backends.

Progress (``bar``), the one helper every long verb's library code uses instead of ``tqdm`` directly:

* ``enabled=False`` (the verb's ``--no-progress``, a library caller's ``progress=False``): nothing.
* mode ``"auto"`` (the default): a tqdm bar when stderr is a terminal; otherwise (a log file, a pipe, CI)
  one plain line per ``LINE_EVERY_PCT`` % of the total (and one at the end), never a carriage-return
  refresh: ``generate D: 30% 90/300 scene, 12 s, ~28 s left``.
* mode ``"bars"`` (the verb's ``--progress``, or CTJAX_PROGRESS=bars): a tqdm bar even when stderr is not a
  terminal. ``"lines"`` (CTJAX_PROGRESS=lines) the lines on a terminal too; ``"off"`` (CTJAX_PROGRESS=off)
  nothing anywhere.

``add_progress_flags(parser)`` gives a verb ``--progress`` and ``--no-progress`` (mutually exclusive);
``ctjax.cli.main`` calls ``configure_from_args`` after parsing, so the library keeps taking a plain
``progress: bool``.

Optional backends: mujoco-mjx probes NVIDIA Warp at import and ``print``s "Failed to import warp: ..." and
"Failed to import mujoco_warp: ..." on stdout when it is not installed (we never use it).
``quiet_optional_backends()`` is the context the import runs in (``data_pipeline/render.py``): those two
lines are dropped, any other output of the import is passed on unchanged; under ``--debug``
(``set_debug(True)``, which ``ctjax.cli.main`` calls) or CTJAX_DEBUG=1 nothing is filtered.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import sys
import time
from collections.abc import Iterable, Iterator

from tqdm import tqdm

MODES = ("auto", "bars", "lines", "off")
#: in line mode, one line each time the count crosses a multiple of this share of the total (percent)
LINE_EVERY_PCT = 10
#: in line mode without a known total, one line at most this often (seconds)
LINE_EVERY_S = 60.0
#: what mujoco-mjx prints when the optional Warp backend is missing (line prefixes)
BACKEND_NOISE = ("Failed to import warp:", "Failed to import mujoco_warp:")

_state = {"mode": None, "debug": None}


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() not in ("", "0", "false", "no", "off")


def mode() -> str:
    """The progress mode: set by ``configure``, else CTJAX_PROGRESS (auto | bars | lines | off), else auto."""
    if _state["mode"] is not None:
        return _state["mode"]
    env = os.environ.get("CTJAX_PROGRESS", "").strip().lower()
    if env in ("1", "on", "true", "yes"):
        return "bars"
    if env in ("0", "false", "no"):
        return "off"
    return env if env in MODES else "auto"


def configure(mode_: str | None) -> None:
    """Set the progress mode for this process (None: back to CTJAX_PROGRESS / auto)."""
    if mode_ is not None and mode_ not in MODES:
        raise ValueError(f"progress mode {mode_!r}: expected one of {', '.join(MODES)}")
    _state["mode"] = mode_


def add_progress_flags(p: argparse.ArgumentParser) -> None:
    """``--progress`` (bars even when stderr is not a terminal) and ``--no-progress`` (none), exclusive."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--progress", action="store_true",
                   help="progress bars even when stderr is not a terminal (default: bars on a terminal, "
                        f"one line per {LINE_EVERY_PCT} %% otherwise)")
    g.add_argument("--no-progress", action="store_true", help="no progress bars or progress lines")


def configure_from_args(args: argparse.Namespace) -> None:
    """The mode a verb's parsed ``--progress`` asks for (``--no-progress`` reaches the library as
    ``progress=False``)."""
    configure("bars" if getattr(args, "progress", False) else None)


def _is_tty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or odd stream
        return False


def bar(iterable: Iterable | None = None, *, total: float | None = None, desc: str = "", unit: str = "it",
        initial: float = 0, enabled: bool = True, **tqdm_kwargs):
    """A progress display with the subset of tqdm's interface the code uses: ``update(n)``,
    ``set_postfix(**kw)``, ``close()``, iteration, ``with``. What it shows follows ``mode()`` (module doc);
    ``tqdm_kwargs`` (``dynamic_ncols``, ``unit_scale``, ...) reach tqdm's bars."""
    m = mode() if enabled else "off"
    if m == "auto":
        m = "bars" if _is_tty(sys.stderr) else "lines"
    if m == "bars":
        return tqdm(iterable, total=total, desc=desc, unit=unit, initial=initial, **tqdm_kwargs)
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)
    return LineProgress(iterable, total=total, desc=desc, unit=unit, initial=initial, enabled=m == "lines",
                        unit_scale=bool(tqdm_kwargs.get("unit_scale")))


def say(text: str, *, err: bool = False) -> None:
    """A command's message, flushed: on stdout, or on stderr with ``err`` (a warning or a note). The
    ``log`` a command passes to the library functions that have something to say (below ``ctjax.commands``
    nothing prints: a function returns its text or takes ``log(text, err=False)``)."""
    print(text, file=sys.stderr if err else sys.stdout, flush=True)


def silent(text: str, *, err: bool = False) -> None:
    """The ``log`` of a library caller that wants nothing said (the default of every ``log`` argument)."""


def write(msg: str) -> None:
    """A message between progress updates (``tqdm.write``: keeps a bar on a terminal intact)."""
    tqdm.write(msg, file=sys.stderr)


class LineProgress:
    """Progress as plain lines on stderr: one per ``every_pct`` % of ``total`` crossed (the last at 100 %),
    or, without a total, one per ``every_s`` seconds and one at the end. ``enabled=False``: silent."""

    def __init__(self, iterable: Iterable | None = None, *, total: float | None = None, desc: str = "",
                 unit: str = "it", initial: float = 0, enabled: bool = True, every_pct: float = LINE_EVERY_PCT,
                 every_s: float = LINE_EVERY_S, unit_scale: bool = False, file=None, clock=time.monotonic):
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.n = initial
        self.enabled, self.every_pct, self.every_s, self.unit_scale = enabled, every_pct, every_s, unit_scale
        self.file, self.clock = file, clock
        self.postfix = ""
        self.t0 = self.last_t = clock()
        self.n0 = self.last_n = initial
        self.last_step = self._step(initial)
        self.closed = False

    def _step(self, n: float) -> int:
        if not self.total or self.total <= 0:
            return 0
        return int(math.floor(100.0 * min(n, self.total) / self.total / self.every_pct + 1e-9))

    def _qty(self, n: float) -> str:
        if self.unit_scale:  # bytes and the like: 1.5 MiB
            for k, prefix in ((1 << 30, "Gi"), (1 << 20, "Mi"), (1 << 10, "Ki")):
                if n >= k:
                    return f"{n / k:.1f} {prefix}{self.unit}"
            return f"{n:.0f} {self.unit}"
        return f"{n:g}"

    def line(self) -> str:
        """The current progress line (what is printed)."""
        el = self.clock() - self.t0
        head = f"{self.desc}: " if self.desc else ""
        unit = "" if self.unit_scale else f" {self.unit}"
        if self.total:
            parts = [f"{head}{math.floor(100.0 * self.n / self.total + 1e-9):.0f}% {self._qty(self.n)}/{self._qty(self.total)}{unit}",
                     f"{el:.0f} s"]
            done = self.n - self.n0
            if 0 < done and self.n < self.total:
                parts.append(f"~{el / done * (self.total - self.n):.0f} s left")
        else:
            parts = [f"{head}{self._qty(self.n)}{unit}", f"{el:.0f} s"]
        if self.postfix:
            parts.append(self.postfix)
        return ", ".join(parts)

    def _emit(self) -> None:
        if self.enabled:
            print(self.line(), file=self.file if self.file is not None else sys.stderr, flush=True)
        self.last_t, self.last_n = self.clock(), self.n

    def update(self, n: float = 1) -> None:
        self.n += n
        if self.total:
            step = self._step(self.n)
            if step > self.last_step:
                self.last_step = step
                self._emit()
        elif self.clock() - self.last_t >= self.every_s:
            self._emit()

    def set_postfix(self, ordered_dict=None, refresh: bool = True, **kwargs) -> None:
        items = {**(ordered_dict or {}), **kwargs}
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = str(s)

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or ""

    def refresh(self) -> None:
        pass

    def close(self) -> None:
        """A last line if the count moved since the last one (a run that ends before 100 %, or no total)."""
        if self.closed:
            return
        self.closed = True
        if self.n != self.last_n:
            self._emit()

    def __iter__(self) -> Iterator:
        if self.iterable is None:
            raise TypeError("LineProgress: iteration needs an iterable")
        try:
            for x in self.iterable:
                yield x
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------- optional-backend noise


def set_debug(debug: bool | None) -> None:
    """``--debug``: let optional-backend messages through (None: back to CTJAX_DEBUG)."""
    _state["debug"] = debug


def debug() -> bool:
    return _state["debug"] if _state["debug"] is not None else _env_flag("CTJAX_DEBUG")


@contextlib.contextmanager
def quiet_optional_backends():
    """Run an import with mujoco-mjx's "Failed to import warp/mujoco_warp" lines dropped from stdout
    (``BACKEND_NOISE``); every other line it prints is passed on. Does nothing under ``debug()``."""
    if debug():
        yield
        return
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            yield
    finally:
        rest = [ln for ln in buf.getvalue().splitlines(keepends=True) if not ln.startswith(BACKEND_NOISE)]
        if rest:
            sys.stdout.write("".join(rest))
