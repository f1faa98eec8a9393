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
    from navintent_torch.model.habit import HabitConfig, HabitPrior
    from navintent_torch.model.policy import BoltzmannPolicy

    thesis = scene_model("thesis", table=small_table, h=0.4)
    q = thesis.policy.q
    hs = HabitConfig("markov", persistence=0.5)
    counts = torch.rand(1, 36, 35, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 5
    habit = HabitPrior.from_counts(counts, q.controls.double(), hs)
    habit = HabitPrior(habit.chain_log_table.to(q.controls), q.controls, hs)
    fit = HumanModel(
        BoltzmannPolicy(q, habit=habit),
        FilterConfig(betas=(0.0, 1.0)),
        ForecastConfig(point="median", state_noise_scale=0.5),
        name="fit",
    )
    got = models._variants(list(PF_VARIANTS), fit, small_table, 0.4, False)
    assert list(got) == list(PF_VARIANTS)
    want = {
        "pf-thesis": "thesis",
        "pf-no-habit": "no habit prior",
        "pf-no-persistence": "no habit persistence",
        "pf-no-goal-family": "no goal family",
        "pf-no-proposals": "no motion proposals",
        "pf-no-grids": "no fitted grids",
        "pf-no-spread": "no calibrated spread",
        "pf-no-bank": "fit",
        "pf-no-bank-noise": "fit",
        "pf-mean-point": "mean point forecast",
    }
    assert {v: m.name for v, m in got.items()} == want
    assert got["pf-no-persistence"].policy.habit.settings.persistence == 1.0
    assert got["pf-no-habit"].policy.habit is None and got["pf-mean-point"].forecast.point == "mean"
    # a part already off gives the fitted model itself (the thesis's uniform prior has no persistence)
    assert models._variants(["pf-no-persistence"], thesis, small_table, 0.4, False)["pf-no-persistence"] is thesis


# -- drawing the fit's data evenly from the training places (--fit-balance) ------------------------
def test_place_of_the_eth_ucy_files():
    from navintent_torch.workflows.benchmark import place_of

    assert [
        place_of(n)
        for n in (
            "biwi_eth_train.txt",
            "biwi_hotel_val.txt",
            "students003_val.txt",
            "uni_examples_train.txt",
            "crowds_zara03_train.txt",
            "crowds_zara01.txt",
        )
    ] == ["eth", "hotel", "univ", "univ", "zara", "zara"]
    assert place_of("somewhere_else_train.txt") == "somewhere_else"  # no known place: its own


@pytest.mark.parametrize(
    "sizes,total,expect",
    [
        ([10, 1000, 50, 3000], 150, [10, 47, 46, 47]),
        ([10, 20], 100, [10, 20]),
        ([7, 7, 7], 9, [3, 3, 3]),
        ([5, 100], 0, [0, 0]),
    ],
)
def test_even_quotas(sizes, total, expect):
    from navintent_torch.workflows.benchmark import _even_quotas

    q = _even_quotas(sizes, total)
    assert q == expect and sum(q) == min(total, sum(sizes)) and all(a <= b for a, b in zip(q, sizes))


def test_place_subsample_balances_and_keeps_the_old_draw_without():
    import torch

    from navintent_torch.workflows.benchmark import _place_subsample

    groups = ["univ"] * 300 + ["eth"] * 12 + ["zara"] * 60
    idx = _place_subsample(groups, 60, 3, True)
    got = [groups[i] for i in idx.tolist()]
    assert {g: got.count(g) for g in set(got)} == {"eth": 12, "univ": 24, "zara": 24}
    assert idx.tolist() == sorted(set(idx.tolist())) and torch.equal(idx, _place_subsample(groups, 60, 3, True))
    # without balancing: the uniform seeded draw the benchmark always made (so old fits are unchanged)
    g = torch.Generator().manual_seed(3)
    assert torch.equal(
        _place_subsample(groups, 60, 3, False), torch.randperm(len(groups), generator=g)[:60].sort().values
    )
    assert torch.equal(_place_subsample(groups, 1000, 3, False), torch.arange(len(groups)))


def _eth_ucy_file(path, n_peds: int, frames: int = 24):
    """A file of ``n_peds`` straight walkers, ``frames`` annotations each (0.4 s apart, frame step 10)."""
    rows = []
    for p in range(n_peds):
        for k in range(frames):
            rows.append(f"{10.0 * k}\t{float(p + 1)}\t{0.5 * k:.3f}\t{float(p):.3f}")
    path.write_text("\n".join(rows) + "\n")


def test_benchmark_fit_data_draws_evenly_from_the_places(tmp_path):
    from navintent_torch.workflows.benchmark import benchmark_fit_data, place_of

    few, many = tmp_path / "biwi_eth_train.txt", tmp_path / "students001_train.txt"
    _eth_ucy_file(few, 1)
    _eth_ucy_file(many, 6)
    plain = benchmark_fit_data([few, many], 10, seed=0)
    even = benchmark_fit_data([few, many], 10, seed=0, balance=True)
    count = lambda d: {p: sum(place_of(n.split(":")[0]) == p for n in d.names) for p in ("eth", "univ")}  # noqa: E731
    assert count(even) == {"eth": 5, "univ": 5}
    assert plain.n == 10 and count(plain)["eth"] < 5  # in proportion: one walker of seven
