"""The mutation check's list stays applicable: every mutation edits a line that is there, once, and
names tests that exist (``tools/mutation_check.py``; a mutation whose line has moved would be
reported "not applicable" and silently test nothing)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _mutations():
    spec = importlib.util.spec_from_file_location("navintent_mutation_check", ROOT / "tools" / "mutation_check.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("navintent_mutation_check", mod)  # dataclasses look their module up there
    mod.__name__ = "navintent_mutation_check"
    spec.loader.exec_module(mod)
    return mod.MUTATIONS


MUTATIONS = _mutations()


def test_mutation_names_are_unique():
    names = [m.name for m in MUTATIONS]
    assert len(names) == len(set(names))


@pytest.mark.parametrize("m", MUTATIONS, ids=[m.name for m in MUTATIONS])
def test_each_mutation_applies_once_and_names_real_tests(m):
    text = (ROOT / m.file).read_text()
    assert text.count(m.old) == 1, f"{m.name}: its line occurs {text.count(m.old)} times in {m.file}"
    assert m.old != m.new
    assert m.tests
    for t in m.tests:
        path, _, name = t.partition("::")
        src = ROOT / path
        assert src.is_file(), f"{m.name}: no test file {path}"
        if name:
            func = name.split("[")[0]
            assert f"def {func}(" in src.read_text(), f"{m.name}: no test {func} in {path}"
