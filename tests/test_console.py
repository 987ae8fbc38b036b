"""Progress and import noise (ctjax.console): bars only on a terminal, a few plain lines in a log, and no
"Failed to import warp" from mujoco-mjx in front of a verb's output.

Oracles: the line count is the number of multiples of 10 % that the running count crosses, counted by brute
force over the cumulative sums; the subprocess tests read what a real `ctjax VERB --help` writes to its
pipes (a pipe is not a terminal), and `--debug` shows that the messages exist and that the filter is what
removes them.
"""

from __future__ import annotations

import importlib.util
import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tqdm import tqdm

from ctjax import cli, console
from test_cli_help import PROGRESS_VERBS, verb_parser

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _reset_mode():
    console.configure(None)
    yield
    console.configure(None)


def _crossings(total: int, steps: list[int], every_pct: float) -> int:
    """Brute force: the updates after which the count has reached a threshold k * every_pct % of total
    that it had not reached before (one line each, however many thresholds one update passes)."""
    thresholds = [k * every_pct / 100.0 * total for k in range(1, int(100 // every_pct) + 1)]
    before, lines = 0, 0
    for s in steps:
        after = before + s
        lines += any(before < t <= after for t in thresholds)
        before = after
    return lines


@pytest.mark.parametrize("total,step", [(300, 1), (300, 7), (1000, 333), (5, 1), (17, 4)])
def test_line_mode_prints_one_line_per_ten_percent(total, step, monkeypatch):
    monkeypatch.delenv("CTJAX_PROGRESS", raising=False)
    out = io.StringIO()
    steps = [step] * (total // step) + ([total % step] if total % step else [])
    bar = console.LineProgress(total=total, desc="stage 1", unit="step", file=out)
    for s in steps:
        bar.update(s)
        bar.set_postfix(loss="0.1234")
    bar.close()
    text = out.getvalue()
    lines = text.splitlines()
    assert "\r" not in text
    assert len(lines) == _crossings(total, steps, console.LINE_EVERY_PCT)
    assert lines[-1].startswith(f"stage 1: 100% {total}/{total} step") and "loss=0.1234" in lines[-1]


def test_line_mode_run_that_stops_early_ends_with_a_line():
    out = io.StringIO()
    bar = console.LineProgress(total=300, initial=100, desc="resumed", unit="step", file=out)
    bar.update(50)  # 150/300: crosses 40 % and 50 %, from 33 %
    bar.close()  # early stopping at 150: a last line says where it ended (already said: none)
    assert [ln.split(",")[0] for ln in out.getvalue().splitlines()] == ["resumed: 50% 150/300 step"]
    out2 = io.StringIO()
    bar = console.LineProgress(total=300, desc="x", unit="step", file=out2)
    bar.update(40)  # 13 %: the 10 % line
    bar.update(10)  # 16 % (floor): no threshold crossed
    bar.close()  # early stop: one more line at 50/300
    assert [ln.split(",")[0] for ln in out2.getvalue().splitlines()] == ["x: 13% 40/300 step", "x: 16% 50/300 step"]


def test_line_mode_iteration_and_silence():
    out = io.StringIO()
    seen = list(console.LineProgress(range(20), total=20, desc="it", file=out))
    assert seen == list(range(20)) and len(out.getvalue().splitlines()) == 10
    quiet = io.StringIO()
    bar = console.LineProgress(total=10, enabled=False, file=quiet)
    for _ in range(10):
        bar.update()
    bar.close()
    assert quiet.getvalue() == ""


class _Stream(io.StringIO):
    def __init__(self, tty: bool):
        super().__init__()
        self.tty = tty

    def isatty(self) -> bool:
        return self.tty


def test_bar_follows_the_mode(monkeypatch):
    monkeypatch.delenv("CTJAX_PROGRESS", raising=False)
    err = _Stream(tty=False)  # a log file or a pipe: lines, never a bar
    monkeypatch.setattr(sys, "stderr", err)
    b = console.bar(total=100, desc="auto", unit="step")
    assert isinstance(b, console.LineProgress) and b.enabled
    for _ in range(100):
        b.update()
    b.close()
    assert "\r" not in err.getvalue() and len(err.getvalue().splitlines()) == 10
    off = console.bar(total=100, desc="off", enabled=False)
    off.update(100)
    off.close()
    assert len(err.getvalue().splitlines()) == 10  # nothing more
    tty = _Stream(tty=True)  # a terminal: a tqdm bar
    monkeypatch.setattr(sys, "stderr", tty)
    b = console.bar(total=10, desc="terminal", file=tty)
    assert isinstance(b, tqdm)
    b.close()
    monkeypatch.setattr(sys, "stderr", err)
    console.configure("bars")  # --progress: a bar in the log too
    b = console.bar(total=10, desc="forced", file=err)
    assert isinstance(b, tqdm)
    b.update(10)
    b.close()
    assert "\r" in err.getvalue()
    console.configure(None)
    monkeypatch.setenv("CTJAX_PROGRESS", "off")
    assert console.mode() == "off"
    monkeypatch.setenv("CTJAX_PROGRESS", "bars")
    assert console.mode() == "bars"
    with pytest.raises(ValueError, match="progress mode"):
        console.configure("loud")


@pytest.mark.parametrize("verb", PROGRESS_VERBS)
def test_progress_flag_forces_bars_and_excludes_no_progress(verb, capsys):
    p = verb_parser(verb)
    required = [a for a in p._actions if not a.option_strings and a.nargs not in ("?", "*")]
    argv = ["x"] * len(required) + [x for a in p._actions if a.option_strings and a.required
                                     for x in (a.option_strings[0], a.choices[0] if a.choices else "1")]
    args = p.parse_args(argv + ["--progress"])
    console.configure_from_args(args)
    assert console.mode() == "bars" and args.no_progress is False
    console.configure_from_args(p.parse_args(argv))
    assert console.mode() != "bars" or os.environ.get("CTJAX_PROGRESS") in ("bars", "1", "on")
    with pytest.raises(SystemExit):
        p.parse_args(argv + ["--progress", "--no-progress"])
    assert "not allowed with argument" in capsys.readouterr().err


def test_quiet_import_drops_only_the_backend_lines(capsys):
    console.set_debug(False)
    try:
        with console.quiet_optional_backends():
            print("Failed to import warp: No module named 'warp'")
            print("something else the import says")
            print("Failed to import mujoco_warp: No module named 'warp'")
        assert capsys.readouterr().out == "something else the import says\n"
        console.set_debug(True)
        with console.quiet_optional_backends():
            print("Failed to import warp: No module named 'warp'")
        assert capsys.readouterr().out == "Failed to import warp: No module named 'warp'\n"
    finally:
        console.set_debug(None)


def _cli(*argv: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("CTJAX_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "ctjax.cli", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=300, env=env)


@pytest.mark.parametrize("verb", ["generate", "demo"])
def test_help_of_a_mujoco_verb_is_quiet(verb):
    r = _cli(verb, "--help")
    assert r.returncode == 0
    assert r.stderr == ""
    assert r.stdout.startswith(f"usage: ctjax {verb}"), r.stdout[:200]
    assert "Failed to import" not in r.stdout


@pytest.mark.skipif(importlib.util.find_spec("warp") is not None, reason="NVIDIA Warp installed: no message")
def test_debug_lets_the_backend_messages_through():
    r = _cli("generate", "--help", "--debug")
    assert r.returncode == 0
    assert "Failed to import warp" in r.stdout  # mjx prints them on stdout; the filter is what hid them
