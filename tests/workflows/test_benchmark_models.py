"""``--model``: thesis, and clear failures for fit / FILE where navintent_torch.learn.fit_model is missing."""

from __future__ import annotations

import importlib

import pytest

from navintent_torch.workflows import benchmark as models
from navintent_torch.workflows.benchmark import ModelUnavailable, check_model_spec, scene_model


def _without_fit_module(monkeypatch):
    real = importlib.import_module

    def fake(name, *a, **k):
        if name == "navintent_torch.learn.fit_model":
            raise ImportError("No module named 'navintent_torch.learn.fit_model'")
        return real(name, *a, **k)
    monkeypatch.setattr(models.importlib, "import_module", fake)


def test_thesis_model(small_table):
    m = scene_model("thesis", table=small_table, h=0.4)
    assert m.name == "thesis" and m.h == pytest.approx(0.4)
    assert check_model_spec(" thesis ") == "thesis"


def test_fit_and_file_fail_clearly_without_the_fit_module(monkeypatch, tmp_path):
    _without_fit_module(monkeypatch)
    with pytest.raises(ModelUnavailable, match=r"--model fit needs navintent_torch\.learn\.fit_model.*--model thesis"):
        check_model_spec("fit")
    f = tmp_path / "m.pt"
    f.write_bytes(b"x")
    with pytest.raises(ModelUnavailable, match=r"learn\.fit_model"):
        check_model_spec(str(f))
    with pytest.raises(ModelUnavailable, match="not 'fit', 'thesis' or an existing model file"):
        check_model_spec(str(tmp_path / "absent.pt"))


def test_benchmark_refuses_fit_before_any_work(monkeypatch, tmp_path):
    _without_fit_module(monkeypatch)
    from navintent_torch.workflows.benchmark import run_benchmark
    with pytest.raises(ModelUnavailable):
        run_benchmark(tmp_path / "no-data-needed", None, ["hotel"], ["pf"], "fit", progress=False)


def test_every_pf_variant_has_its_model(small_table):
    """Each ``pf-`` variant of the benchmark maps to the ablation of that name (or the thesis)."""
    from navintent_torch.evaluation.benchmark.runner import PF_VARIANTS
    from navintent_torch.inference.human_model import HumanModel
    from navintent_torch.learn.fit_model import ablations
    fit = scene_model("thesis", table=small_table, h=0.4)
    got = models._variants(list(PF_VARIANTS), fit, small_table, 0.4, False)
    assert list(got) == list(PF_VARIANTS) and all(isinstance(m, HumanModel) for m in got.values())
    ab = ablations(fit, got["pf-thesis"])
    names = {m.name for m in ab.values()}
    for v, m in got.items():  # the variant's model is the ablation's (a part already off: the fit itself)
        assert m.name in names | {"thesis"}, v
    assert got["pf-no-persistence"] is fit  # the thesis's uniform prior has no persistence to switch off
