"""User errors and the rule for which exceptions the `ctjax` command reports as one line.

`UserError` is what code raises when the input (a flag, a file, a config key, a dataset) is wrong: the
message names the thing and the form that was expected. It subclasses ValueError, so callers that catch
ValueError keep working, and so `ConfigError` and `DatasetError` (also ValueErrors) count the same way.

At the command-line boundary (`ctjax.cli.main`) these count as user errors, printed as one line on
stderr with exit status 2 and no traceback (`--debug` or CTJAX_DEBUG=1 shows the traceback):

- ValueError and its subclasses (UserError, ConfigError, DatasetError, json/TOML/Unicode decode errors):
  a value that is not of the expected form;
- the OSErrors about a path the user named: FileNotFoundError, FileExistsError, IsADirectoryError,
  NotADirectoryError, PermissionError; and socket.gaierror (a host name that does not resolve).

Environment failures (``is_environment_error``: an OSError whose errno says the machine, not the input,
is the problem: disk full, file too large, read-only file system, quota, port in use or not available,
too many open files, I/O error) are printed the same way with exit status 1.

Everything else (TypeError, KeyError, RuntimeError, AssertionError, ...) is a bug or an internal failure
and keeps its traceback.
"""

from __future__ import annotations

import argparse
import errno
import math
import socket

USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, FileExistsError, IsADirectoryError,
                                                 NotADirectoryError, PermissionError, socket.gaierror)
ENVIRONMENT_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, errno.EROFS, errno.EDQUOT, errno.EADDRINUSE,
                                errno.EADDRNOTAVAIL, errno.EMFILE, errno.ENFILE, errno.EIO, errno.ENOMEM})


class UserError(ValueError):
    """Bad input: the message names the field (flag, file, key) and the expected form."""


def is_user_error(e: BaseException) -> bool:
    return isinstance(e, USER_ERRORS)


def is_environment_error(e: BaseException) -> bool:
    """An OSError of the machine (disk full, read-only, port in use, ...): exit 1, one line."""
    return isinstance(e, OSError) and not isinstance(e, socket.gaierror) and e.errno in ENVIRONMENT_ERRNOS


def one_line(e: BaseException) -> str:
    """The message of `e` on one line (OSErrors keep their path; an empty message gives the type's name)."""
    if isinstance(e, socket.gaierror):
        msg = f"host name does not resolve ({e.strerror or e}); expected an IP address or a known host name"
    elif isinstance(e, OSError) and e.filename is not None and e.strerror:
        msg = f"{e.filename}: {e.strerror}"
    else:
        msg = str(e)
    msg = " ".join(part.strip() for part in msg.splitlines() if part.strip())
    return msg or type(e).__name__


# ------------------------------------------------------------------ argparse types (errors exit 2)
def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _int_at_least(text, 1)


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _int_at_least(text, 0)


def _int_at_least(text: str, lo: int) -> int:
    try:
        v = int(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {text!r}") from None
    if v < lo:
        raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {v}")
    return v


def int_in(lo: int, hi: int):
    """argparse type: an integer in lo..hi (the bound of a size, named in the message)."""
    def parse(text: str) -> int:
        v = _int_at_least(text, lo)
        if v > hi:
            raise argparse.ArgumentTypeError(f"expected an integer in {lo}..{hi}, got {v}")
        return v
    parse.__name__ = f"integer {lo}..{hi}"
    return parse


def utf8_text(text: str) -> str:
    """argparse type: text that is valid UTF-8 (a non-UTF-8 argument arrives as lone surrogates)."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise argparse.ArgumentTypeError("expected UTF-8 text (the argument holds bytes that are not UTF-8)") from None
    return text


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return v
