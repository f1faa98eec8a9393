"""Progress bars stay readable where the output is not a terminal, and every bar of the package
comes from utils.progress."""

import ast
import io
import time
from pathlib import Path

import pytest

import navintent_torch
from navintent_torch.utils.progress import LOG_WIDTH, progress_bar, progress_mode

PACKAGE = Path(navintent_torch.__file__).resolve().parent


class FakeTTY(io.StringIO):
    def isatty(self):
        return True


def test_log_mode_writes_few_short_lines(monkeypatch):
    """Not a terminal: a refresh is a line of its own (no carriage returns piling up into one line of
    thousands of characters), at most one per LOG_INTERVAL, and a final summary line."""
    monkeypatch.delenv("NAVINTENT_PROGRESS", raising=False)
    monkeypatch.setattr("navintent_torch.utils.progress.LOG_INTERVAL", 0.05)
    buf = io.StringIO()
    assert progress_mode(buf) == "log"
    bar = progress_bar(total=400, desc="work", file=buf, mininterval=0.05, maxinterval=0.05)
    for _ in range(400):
        time.sleep(0.0005)
        bar.update()
    bar.close()
    out = buf.getvalue()
    assert "\r" not in out
    lines = out.splitlines()
    assert 2 <= len(lines) <= 40, len(lines)
    assert all(len(line) <= LOG_WIDTH for line in lines)
    assert lines[-1].startswith("work: 100%") and "400/400" in lines[-1]


def test_a_terminal_gets_the_usual_bar_and_a_bar_can_be_off(monkeypatch):
    monkeypatch.delenv("NAVINTENT_PROGRESS", raising=False)
    assert progress_mode(FakeTTY()) == "tty"
    buf = io.StringIO()
    assert list(progress_bar(range(3), disable=True, file=buf)) == [0, 1, 2] and buf.getvalue() == ""
    monkeypatch.setenv("NAVINTENT_PROGRESS", "off")
    assert progress_mode(FakeTTY()) == "off"
    monkeypatch.setenv("NAVINTENT_PROGRESS", "log")
    assert progress_mode(FakeTTY()) == "log"
    monkeypatch.setenv("NAVINTENT_PROGRESS", "sometimes")
    with pytest.raises(ValueError, match="NAVINTENT_PROGRESS"):
        progress_mode()


def test_every_bar_comes_from_utils_progress():
    """No module but utils/progress.py imports tqdm, so every bar gets the log-friendly settings."""
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        if path.name == "progress.py" and path.parent.name == "utils":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            if any(n.split(".")[0] == "tqdm" for n in names):
                offenders.append(str(path.relative_to(PACKAGE)))
    assert not offenders, offenders
