"""The README's robot loop runs as written (on the small table instead of the default one)."""

from __future__ import annotations

import contextlib
import io
import re

import pytest

from navintent_torch import HumanModel
from navintent_torch.online.predictor import STATE_VERSION
from navintent_torch.utils.paths import PROJECT_ROOT


def _robot_example() -> str:
    text = (PROJECT_ROOT / "README.md").read_text()
    section = text.split("## Online use on a robot", 1)
    if len(section) != 2:
        pytest.fail("README.md has no section '## Online use on a robot'")
    m = re.search(r"```python\n(.*?)```", section[1], re.S)
    assert m, "no python example in the README's online section"
    return m.group(1)


def test_readme_robot_loop_runs(monkeypatch, small_table):
    code = _robot_example()
    assert "predictor.observe(" in code and "predictor.predict()" in code
    thesis = HumanModel.thesis.__func__
    monkeypatch.setattr(HumanModel, "thesis", classmethod(lambda cls, table=None, h=0.2: thesis(cls, small_table, h)))
    out = io.StringIO()
    scope = {}
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README.md", "exec"), scope)
    printed = out.getvalue().split()
    assert printed[:1] == ["8"] and "torch.Size([8," in " ".join(printed)
    fc = scope["forecast"]
    assert fc[fc.ids[0]]["occupancy"].shape == (3, 80, 80)
    assert isinstance(scope["state"], dict) and scope["state"]["version"] == STATE_VERSION
