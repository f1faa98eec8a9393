"""Checking output paths before the work that fills them.

Every command that writes files checks where they go first, with one of these, so that a bad
``--out`` (or ``--cache-dir``) is one clear error before minutes of work rather than a
traceback after them, and so that no command overwrites a file that git tracks (a committed
checkpoint, figure or document) unless asked to (``force``, the commands' ``--force``):

* :func:`check_output_file`: ``path`` will be a file: it is not a folder, no folder above it is
  a file, the nearest existing folder above it is writable, and it is not a tracked file;
* :func:`check_output_dir`: ``path`` will be a folder: it is not a file, no folder above it is a
  file, it (or the nearest existing folder above it) is writable, and the files the command
  writes into it (given as names or glob patterns) are not tracked files.

Both raise :class:`OutputPathError` (a ``ValueError``, which the command line turns into one
``navintent: error: ...`` line and exit status 2). "Tracked" is what ``git ls-files`` says in the
repository holding the path; outside a git repository (or without git) nothing is tracked.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

__all__ = ["OutputPathError", "check_output_file", "check_output_dir", "tracked_files", "write_text_atomic"]


class OutputPathError(ValueError):
    """An output path that cannot be written, or that would overwrite a tracked file."""


def _existing_ancestor(path: Path, what: str) -> Path:
    """The nearest existing path among ``path``'s parents; an error if it is not a folder."""
    p = path.parent
    while not p.exists():
        if p == p.parent:
            break
        p = p.parent
    if p.exists() and not p.is_dir():
        raise OutputPathError(f"{what} {path} lies under {p}, which is a file, not a folder")
    return p


def _check_writable(folder: Path, path: Path, what: str) -> None:
    if folder.exists() and not os.access(folder, os.W_OK | os.X_OK):
        raise OutputPathError(f"{what} {path}: the folder {folder} is not writable")


def tracked_files(folder: str | os.PathLike, patterns: tuple[str, ...] = ("*",)) -> list[Path]:
    """Files directly in ``folder`` that match one of ``patterns`` (globs) and that git tracks;
    empty outside a git repository or without git."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    names = {p for pat in patterns for p in folder.glob(pat) if p.is_file()}
    if not names:
        return []
    try:
        proc = subprocess.run(
            ["git", "ls-files", "-z", "--", *[n.name for n in sorted(names)]],
            cwd=folder,
            capture_output=True,
            timeout=30,
        )
    except (OSError, subprocess.SubprocessError):
        return []
    if proc.returncode != 0:
        return []
    return sorted(folder / n for n in proc.stdout.decode(errors="replace").split("\0") if n)


def _refuse_tracked(files: list[Path], force: bool, what: str) -> None:
    if files and not force:
        names = ", ".join(str(f) for f in files[:3]) + (" ..." if len(files) > 3 else "")
        raise OutputPathError(
            f"{what} would overwrite {names}, tracked by git; choose another output (--out) "
            f"or pass --force to overwrite"
        )


def check_output_file(
    path: str | os.PathLike,
    force: bool = False,
    what: str = "output file",
    suffix: str | None = None,
    tracked_ok: bool = False,
) -> Path:
    """Check that ``path`` can be written as a file (see the module docstring).

    Args:
        path: the file to be written.
        force: allow overwriting a file tracked by git.
        what: what the file is, for the message.
        suffix: the suffix it must have (e.g. ``".json"``), or None.
        tracked_ok: never refuse a tracked file (e.g. a cache).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        OutputPathError: naming the problem.
    """
    if path is None or str(path).strip() == "":
        raise OutputPathError(f"{what}: no path given")
    path = Path(path)
    if suffix is not None and path.suffix.lower() != suffix.lower():
        raise OutputPathError(f"{what} must be a {suffix} file, got {path}")
    if path.is_dir():
        raise OutputPathError(f"{what} {path} is a folder; give a file name")
    folder = _existing_ancestor(path, what)
    _check_writable(folder, path, what)
    if path.exists() and not tracked_ok:
        _refuse_tracked(tracked_files(path.parent, (path.name,)), force, what)
    return path


def check_output_dir(
    path: str | os.PathLike,
    force: bool = False,
    what: str = "output folder",
    writes: tuple[str, ...] = ("*",),
    tracked_ok: bool = False,
) -> Path:
    """Check that ``path`` can be (or is) a folder to write into (see the module docstring).

    Args:
        path: the folder.
        force: allow overwriting files tracked by git.
        what: what the folder is, for the message.
        writes: names or glob patterns of the files the command writes there (directly in it).
        tracked_ok: never refuse tracked files (e.g. a cache folder next to committed files).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        OutputPathError: naming the problem.
    """
    if path is None or str(path).strip() == "":
        raise OutputPathError(f"{what}: no path given")
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputPathError(f"{what} {path} is a file, not a folder")
    folder = path if path.is_dir() else _existing_ancestor(path, what)
    _check_writable(folder, path, what)
    if path.is_dir() and not tracked_ok:
        _refuse_tracked(tracked_files(path, tuple(writes)), force, what)
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file beside it, renamed over it (an
    interrupted write leaves the old file or none, never half a file); the temporary file is
    removed if anything fails. Creates the parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
