"""User errors and the rule for which exceptions the `ctjax` command reports as one line.

`UserError` is what code raises when the input (a flag, a file, a config key, a dataset) is wrong: the
message names the thing and the form that was expected. It subclasses ValueError, so callers that catch
ValueError keep working, and so `ConfigError` and `DatasetError` (also ValueErrors) count the same way.

At the command-line boundary (`ctjax.cli.main`) these count as user errors, printed as one line on
stderr with exit status 2 and no traceback (`--debug` or CTJAX_DEBUG=1 shows the traceback):

- ValueError and its subclasses (UserError, ConfigError, DatasetError, json/TOML/Unicode decode errors):
  a value that is not of the expected form;
- the OSErrors about a path the user named: FileNotFoundError, FileExistsError, IsADirectoryError,
  NotADirectoryError, PermissionError.

Everything else (TypeError, KeyError, RuntimeError, AssertionError, ...) is a bug or an internal failure
and keeps its traceback.
"""

from __future__ import annotations

import argparse
import math

USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, FileExistsError, IsADirectoryError,
                                                 NotADirectoryError, PermissionError)


class UserError(ValueError):
    """Bad input: the message names the field (flag, file, key) and the expected form."""


def is_user_error(e: BaseException) -> bool:
    return isinstance(e, USER_ERRORS)


def one_line(e: BaseException) -> str:
    """The message of `e` on one line (OSErrors keep their path; an empty message gives the type's name)."""
    if isinstance(e, OSError) and e.filename is not None and e.strerror:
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


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return v
