"""``navintent fit-model`` and ``navintent evaluate --model``: a quick fit on the real SFU data (small
table), the saved model loads, and evaluate runs it beside the thesis's model."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from navintent_torch.cli import main
from navintent_torch.learn.fit_model import load_human_model

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


@pytest.fixture(scope="module")
def sfu():
    p = DATA / "sfu_store_nav"
    if not p.is_dir():
        pytest.skip(f"SFU-Store-Nav data not found at {p} (see shared/data/README.md)")
    return p


def test_fit_model_then_evaluate(sfu, tmp_path, capsys):
    out = tmp_path / "m.pt"
    assert (
        main(
            [
                "fit-model",
                "--dataset",
                "sfu-store-nav",
                "--data",
                str(sfu),
                "--out",
                str(out),
                "--preset",
                "small",
                "--quick",
                "--quiet",
            ]
        )
        == 0
    )
    assert out.is_file() and out.with_suffix(".pt.json").is_file()
    model = load_human_model(out, progress=False)
    assert model.name == "fit" and model.policy.habit is not None
    summary = json.loads(out.with_suffix(".pt.json").read_text())
    assert summary["data"]["dataset"] == "sfu-store-nav" and summary["validation"]["control_ll"] < 0
    # an existing output is not replaced without --force, before any work
    assert (
        main(
            [
                "fit-model",
                "--dataset",
                "sfu-store-nav",
                "--data",
                str(sfu),
                "--out",
                str(out),
                "--preset",
                "small",
                "--quick",
                "--quiet",
            ]
        )
        == 2
    )
    assert "exists" in capsys.readouterr().err
    # evaluate with the saved model and the thesis's model beside it
    ev = tmp_path / "ev"
    assert (
        main(
            [
                "evaluate",
                "--dataset",
                "sfu-store-nav",
                "--data",
                str(sfu),
                "--split",
                "0.7",
                "--preset",
                "small",
                "--methods",
                "pf,pf-thesis,cv",
                "--model",
                str(out),
                "--stride",
                "25",
                "--particles",
                "50",
                "--horizons",
                "0.2,1.2",
                "--out",
                str(ev),
                "--quiet",
            ]
        )
        == 0
    )
    res = json.loads((ev / "results.json").read_text())
    assert set(res["methods"]) == {"pf", "pf-thesis", "cv"}
    assert res["model"]["name"] == "fit" and res["models"]["pf-thesis"]["name"] == "thesis"


def test_evaluate_model_errors(tmp_path, capsys):
    assert (
        main(
            [
                "evaluate",
                "--dataset",
                "synthetic",
                "--model",
                "fit",
                "--preset",
                "small",
                "--n",
                "4",
                "--out",
                str(tmp_path / "e"),
                "--quiet",
            ]
        )
        == 2
    )
    assert "real training data" in capsys.readouterr().err
    assert (
        main(
            [
                "evaluate",
                "--dataset",
                "synthetic",
                "--model",
                str(tmp_path / "nope.pt"),
                "--preset",
                "small",
                "--n",
                "4",
                "--out",
                str(tmp_path / "e2"),
                "--quiet",
            ]
        )
        == 2
    )
    assert "does not exist" in capsys.readouterr().err
