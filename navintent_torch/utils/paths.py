"""Where the package looks for things outside itself: the project root, the shared data and
reference files next to it, and the repository's ``checkpoints/`` folder.

The layout is that of a source checkout::

    <parent>/shared/data/        real data sets (SFU-Store-Nav, ETH/UCY), read-only
    <parent>/shared/reference/   grid-free TTR reference values
    <parent>/<project>/checkpoints/
    <parent>/<project>/navintent_torch/

Every default path of the package comes from here, so a module's depth in the package never
changes where it looks.
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "PACKAGE_DIR",
    "PROJECT_ROOT",
    "shared_dir",
    "default_data_dir",
    "default_reference_path",
    "repo_checkpoint_dir",
]

PACKAGE_DIR = Path(__file__).resolve().parents[1]
"""The ``navintent_torch`` package folder."""

PROJECT_ROOT = PACKAGE_DIR.parent
"""The folder holding the package (the repository root in a source checkout)."""


def shared_dir() -> Path:
    """``<project root>/../shared``."""
    return PROJECT_ROOT.parent / "shared"


def default_data_dir() -> Path:
    """``<project root>/../shared/data``, where the real data sets are looked for by default."""
    return shared_dir() / "data"


def default_reference_path() -> Path:
    """``<project root>/../shared/reference/ttr_reference.json``, the grid-free TTR reference."""
    return shared_dir() / "reference" / "ttr_reference.json"


def repo_checkpoint_dir() -> Path:
    """``<project root>/checkpoints`` (it may not exist outside a source checkout)."""
    return PROJECT_ROOT / "checkpoints"
