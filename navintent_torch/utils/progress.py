"""Progress bars that stay readable where the output is not a terminal.

Every bar of the package comes from :func:`progress_bar` (a ``tqdm`` bar). On a terminal it is
tqdm's usual bar, redrawn in place (``tqdm.auto``, so a notebook with ``ipywidgets`` gets its
widget). Elsewhere (CI, a log file, a pipe, a notebook without widgets) tqdm would write every
refresh after a carriage return, which a log keeps as one line of thousands of characters; there
the bar is written in *log mode* instead: tqdm's own settings for slow output
(``mininterval`` = :data:`LOG_INTERVAL` seconds between refreshes, a fixed width of
:data:`LOG_WIDTH` characters, ASCII) and each refresh on a line of its own, so a long job leaves
one status line per half minute plus a final summary line (kept even for bars that are cleared
on a terminal).

The mode can be forced with the environment variable ``NAVINTENT_PROGRESS``: ``tty`` (the
terminal bar), ``log`` (log mode) or ``off`` (no bars); unset or ``auto``, it follows whether the
bar's stream is a terminal.
"""

from __future__ import annotations

import os
import sys

__all__ = ["progress_bar", "progress_mode", "LOG_INTERVAL", "LOG_WIDTH"]

LOG_INTERVAL = 30.0
"""Seconds between two status lines of a bar in log mode."""

LOG_WIDTH = 100
"""Width (characters) of a status line in log mode."""

_MODES = ("auto", "tty", "log", "off")


class _LineStream:
    """A file-like wrapper that turns tqdm's carriage-return refreshes into lines: every piece of
    text ended by ``\\r`` or ``\\n`` becomes one line (trailing blanks removed, empty pieces dropped)."""

    def __init__(self, stream):
        self.stream = stream
        self._line = ""

    def write(self, s: str) -> int:
        start = 0
        for i, ch in enumerate(s):
            if ch in "\r\n":
                self._line += s[start:i]
                self._emit()
                start = i + 1
        self._line += s[start:]
        return len(s)

    def _emit(self) -> None:
        line, self._line = self._line.rstrip(), ""
        if line:
            self.stream.write(line + "\n")

    def flush(self) -> None:
        if hasattr(self.stream, "flush"):
            self.stream.flush()


def _in_notebook_with_widgets() -> bool:
    if "ipykernel" not in sys.modules:
        return False
    try:
        import ipywidgets  # noqa: F401
    except ImportError:
        return False
    return True


def progress_mode(file=None) -> str:
    """``"tty"``, ``"log"`` or ``"off"``: how a bar on ``file`` (default ``sys.stderr``) is shown
    (see the module docstring).

    Raises:
        ValueError: ``NAVINTENT_PROGRESS`` holds something other than auto, tty, log or off.
    """
    env = os.environ.get("NAVINTENT_PROGRESS", "auto").strip().lower() or "auto"
    if env not in _MODES:
        raise ValueError(f"NAVINTENT_PROGRESS must be one of {', '.join(_MODES)}, got {env!r}")
    if env != "auto":
        return env
    stream = sys.stderr if file is None else file
    try:
        tty = bool(stream.isatty())
    except (AttributeError, ValueError):
        tty = False
    return "tty" if tty or _in_notebook_with_widgets() else "log"


def progress_bar(
    iterable=None,
    *,
    total=None,
    desc: str | None = None,
    unit: str = "it",
    disable: bool = False,
    leave: bool = True,
    file=None,
    **kwargs,
):
    """A tqdm bar over ``iterable`` (or a manual one of ``total`` steps) that stays readable in logs.

    Args:
        iterable: what to iterate over, or None for a bar updated with ``.update()``.
        total: number of steps (default ``len(iterable)``).
        desc, unit, leave: as for ``tqdm`` (``leave`` is always true in log mode, which keeps
            the final line as a summary).
        disable: no bar (the iterable passes through a disabled tqdm, so ``.update()`` and
            ``.close()`` still work).
        file: the stream (default ``sys.stderr``).
        kwargs: further ``tqdm`` arguments (``postfix``, ``position``...).

    Returns:
        A ``tqdm`` instance (iterate over it, or call ``update``, ``set_postfix``, ``close``).
    """
    mode = "off" if disable else progress_mode(file)
    if mode == "tty":
        from tqdm.auto import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, leave=leave, file=file, **kwargs)
    from tqdm.std import tqdm

    if mode == "off":
        return tqdm(iterable, total=total, desc=desc, unit=unit, disable=True, **kwargs)
    stream = sys.stderr if file is None else file
    settings = dict(
        mininterval=LOG_INTERVAL, maxinterval=max(LOG_INTERVAL, 10.0), ncols=LOG_WIDTH, ascii=True, dynamic_ncols=False
    )
    settings.update(kwargs)
    return tqdm(iterable, total=total, desc=desc, unit=unit, leave=True, file=_LineStream(stream), **settings)
