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
    """Each ``pf-`` variant of the benchmark is the ablation of its own name (or the thesis), with a
    fitted-like model whose every part can be switched off (a persistent Markov habit included)."""
    import torch

    from navintent_torch.evaluation.benchmark.runner import PF_VARIANTS
    from navintent_torch.inference.filter import FilterConfig
    from navintent_torch.inference.human_model import ForecastConfig, HumanModel
    from navintent_torch.model.habit import HabitPrior, HabitSettings
    from navintent_torch.model.policy import BoltzmannPolicy
    thesis = scene_model("thesis", table=small_table, h=0.4)
    q = thesis.policy.q
    hs = HabitSettings("markov", persistence=0.5)
    counts = torch.rand(1, 36, 35, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 5
    habit = HabitPrior.from_counts(counts, q.controls.double(), hs)
    habit = HabitPrior(habit.chain_log_table.to(q.controls), q.controls, hs)
    fit = HumanModel(BoltzmannPolicy(q, habit=habit), FilterConfig(betas=(0.0, 1.0)),
                     ForecastConfig(point="median", state_noise_scale=0.5), name="fit")
    got = models._variants(list(PF_VARIANTS), fit, small_table, 0.4, False)
    assert list(got) == list(PF_VARIANTS)
    want = {"pf-thesis": "thesis", "pf-no-habit": "no habit prior", "pf-no-persistence": "no habit persistence",
            "pf-no-goal-family": "no goal family", "pf-no-proposals": "no motion proposals",
            "pf-no-grids": "no fitted grids", "pf-no-spread": "no calibrated spread",
            "pf-mean-point": "mean point forecast"}
    assert {v: m.name for v, m in got.items()} == want
    assert got["pf-no-persistence"].policy.habit.settings.persistence == 1.0
    assert got["pf-no-habit"].policy.habit is None and got["pf-mean-point"].forecast.point == "mean"
    # a part already off gives the fitted model itself (the thesis's uniform prior has no persistence)
    assert models._variants(["pf-no-persistence"], thesis, small_table, 0.4, False)["pf-no-persistence"] is thesis
