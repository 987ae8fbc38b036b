"""The command line is documented and uniform: every flag of every verb has `--help` text, one spelling
(`--no-progress`) turns progress off in every verb that shows progress, and `ctjax --version` prints the
package version.

Oracle: the parsers themselves. Each verb's module (``ctjax.cli.VERBS``) builds its arguments on a fresh
parser, and every argparse action is inspected; the version comes from ``ctjax.__version__`` (the one
place it is stated) and is checked against its own form, not against a copy.
"""

from __future__ import annotations

import argparse
import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

import ctjax
from ctjax import cli

ROOT = Path(__file__).resolve().parents[1]

#: verbs that show a progress bar or progress lines (dataset making and labelling, training, sweeps,
#: ablations, evaluation, the results protocol, the demo). viz (a handful of samples), merge (a check),
#: predict, export and serve show none.
PROGRESS_VERBS = ("generate", "label", "train", "sweep", "ablate", "eval", "results", "demo")


def verb_parser(verb: str) -> argparse.ArgumentParser:
    module, _ = cli.VERBS[verb]
    p = argparse.ArgumentParser(prog=f"ctjax {verb}")
    importlib.import_module(module).add_arguments(p)
    return p


def test_progress_verbs_are_verbs():
    assert set(PROGRESS_VERBS) <= set(cli.VERBS)


@pytest.mark.parametrize("verb", sorted(cli.VERBS))
def test_every_flag_has_help_text(verb):
    p = verb_parser(verb)
    missing = [a.dest if not a.option_strings else "/".join(a.option_strings) for a in p._actions
               if not isinstance(a, argparse._HelpAction) and not (a.help and a.help.strip())
               and a.help is not argparse.SUPPRESS]
    assert not missing, f"ctjax {verb}: no --help text for {missing}"
    assert len(p._actions) > 1, f"ctjax {verb}: no arguments at all"


@pytest.mark.parametrize("verb", PROGRESS_VERBS)
def test_no_progress_is_the_one_spelling(verb):
    p = verb_parser(verb)
    flags = {s for a in p._actions for s in a.option_strings}
    assert "--no-progress" in flags, f"ctjax {verb}: no --no-progress flag"
    # a former spelling may stay as a hidden alias (it still parses old command lines), never a documented one
    shown = {s for a in p._actions if a.help is not argparse.SUPPRESS for s in a.option_strings}
    assert not shown & {"--quiet", "-q"}, f"ctjax {verb}: a second documented spelling of --no-progress"
    assert p.parse_args(_required(p) + ["--no-progress"]).no_progress is True
    assert p.parse_args(_required(p)).no_progress is False


def _required(p: argparse.ArgumentParser) -> list[str]:
    """A minimal argv that satisfies the parser's required arguments (values are never used)."""
    argv = []
    for a in p._actions:
        if not a.option_strings and a.nargs not in ("?", "*"):
            argv.append("x")
        elif a.option_strings and a.required:
            argv += [a.option_strings[0], a.choices[0] if a.choices else "1"]
    return argv


def test_version_is_stated_in_its_form():
    assert re.fullmatch(r"\d+\.\d+\.\d+", ctjax.__version__)


def test_version_flag_in_process(capsys):
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"ctjax {ctjax.__version__}"


def test_version_flag_of_the_command():
    out = subprocess.run([sys.executable, "-m", "ctjax.cli", "--version"], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"ctjax {ctjax.__version__}"


def test_top_level_help_lists_every_verb(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "--version" in out
    for verb in cli.VERBS:
        assert re.search(rf"^\s+{verb}\s", out, re.M), f"{verb} missing from ctjax --help"
