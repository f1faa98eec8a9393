"""The evaluation harness end to end, on tiny synthetic sets and hand-made tracks."""

import json
import math

import pytest
import torch

from navintent_torch.cli import main
from navintent_torch.evaluation.harness import EvalConfig, EvalData, evaluate, literature_windows
from navintent_torch.evaluation.report import markdown_tables


def straight_tracks(B=2, T=30, v=1.0, h=0.2):
    t = torch.arange(T, dtype=torch.float64) * h
    states = torch.zeros(B, T, 4, dtype=torch.float64)
    states[..., 0] = v * t
    states[..., 1] = torch.arange(B, dtype=torch.float64)[:, None]
    states[..., 3] = v
    controls = torch.zeros(B, T - 1, 2, dtype=torch.float64)
    mask = torch.ones(B, T, dtype=torch.bool)
    if B > 1:
        mask[1, 20:] = False  # a shorter second track
    return EvalData(states, controls, states.clone(), mask, h, [f"line{b}" for b in range(B)], "lines")


def test_cv_is_exact_on_straight_lines(small_policy):
    d = straight_tracks()
    cfg = EvalConfig(horizons=(0.2, 1.0), methods=("cv",), warmup=2, stride=3)
    res = evaluate(d, small_policy, cfg, progress=False)
    r = res["methods"]["cv"]
    assert r["ade"]["1"] == pytest.approx(0.0, abs=1e-9) and r["fde"]["1"] == pytest.approx(0.0, abs=1e-9)
    assert r["de"]["3"]["theta"] == pytest.approx(0.0, abs=1e-9)
    # scored steps: t = 2, 5, 8, ... with t + k inside each track
    exp = sum(1 for b, L in ((0, 30), (1, 20)) for t in range(2, 30, 3) if t < L and t + 5 < L)
    assert r["n"]["1"] == exp


def test_a_stop_makes_ade_smaller_than_fde(small_policy):
    d = straight_tracks(B=1, T=20)
    d.truth[0, 10:, 0] = d.truth[0, 9, 0]  # the person stops at step 9; CV keeps walking
    cfg = EvalConfig(horizons=(1.0,), methods=("cv",), warmup=8, stride=100)
    r = evaluate(d, small_policy, cfg, progress=False)["methods"]["cv"]
    # predicted from t = 8 (x = 1.6, v = 1): errors at steps 1..5 are 0, .2, .4, .6, .8 m
    assert r["fde"]["1"] == pytest.approx(0.8, abs=1e-9)
    assert r["ade"]["1"] == pytest.approx(0.4, abs=1e-9)


def test_literature_windows():
    d = straight_tracks(B=2, T=30)
    w = literature_windows(d, 8, 12, stride=5)
    # track 0: 30 states -> starts 0, 5, 10; track 1: 20 states -> start 0
    assert w.batch_size == 4
    assert torch.equal(w.states[2], d.states[0, 10:30])
    assert w.names[3] == "line1@0"
    with pytest.raises(ValueError, match="protocol"):
        literature_windows(straight_tracks(B=1, T=10), 8, 12)


def test_end_to_end_cli_json_fields(tmp_path, capsys):
    out = tmp_path / "ev"
    code = main(
        [
            "evaluate",
            "--dataset",
            "synthetic",
            "--preset",
            "small",
            "--n",
            "4",
            "--methods",
            "pf,bf,waca,cv",
            "--horizons",
            "0.2,0.6,1.0",
            "--stride",
            "12",
            "--particles",
            "40",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    res = json.loads((out / "results.json").read_text())
    assert res["dataset"] == "synthetic" and res["h"] == pytest.approx(0.2) and res["n_predictions"] > 0
    for m in ("pf", "bf", "waca", "cv"):
        r = res["methods"][m]
        for key in ("ade", "fde", "nll", "coverage90"):
            assert set(r[key]) == {"0.2", "0.6", "1"}
        assert set(r["de"]) == {"1", "3"} and r["seconds_per_step"] > 0
        for key in ("ade", "fde", "nll", "coverage90"):
            vals = [v for v in r[key].values() if v is not None]
            assert all(math.isfinite(v) for v in vals)
    # BF predicts at most 3 steps: the 1.0 s horizon (5 steps) is left out, not faked
    assert res["methods"]["bf"]["ade"]["1"] is None and res["methods"]["bf"]["ade"]["0.6"] is not None
    assert 0.0 <= res["methods"]["pf"]["coverage90"]["0.6"] <= 1.0
    assert (out / "results.md").exists() and (out / "ade_vs_horizon.png").stat().st_size > 0
    assert "ADE" in markdown_tables(res)


def test_unknown_method_and_mismatched_step(small_policy):
    d = straight_tracks()
    with pytest.raises(ValueError, match="unknown method"):
        evaluate(d, small_policy, EvalConfig(methods=("oracle",)), progress=False)
    d4 = EvalData(d.states, d.controls, d.truth, d.mask, 0.4, d.names)
    with pytest.raises(ValueError, match="differs"):
        evaluate(d4, small_policy, EvalConfig(methods=("cv",)), progress=False)


def test_synth_command_writes_a_file(tmp_path, capsys):
    out = tmp_path / "people.pt"
    assert main(["synth", "--preset", "small", "--n", "3", "--seed", "1", "--out", str(out), "--quiet"]) == 0
    from navintent_torch.data.synthetic import load_synthetic

    b = load_synthetic(out)
    assert b.states.shape[0] == 3


def test_nll_and_coverage_are_scored_at_t_plus_k(small_policy, monkeypatch):
    """A Gaussian forecast of known spread on straight tracks, scored against positions drawn from
    that spread: the harness's NLL is the closed form at ``truth[t + k]`` (not at any other step),
    and about 90 % of the true positions fall in the 90 % region."""
    from navintent_torch.baselines.cv import CVBaseline
    from navintent_torch.evaluation import harness
    from navintent_torch.evaluation.metrics import chi2_2_quantile

    sigma, h, v = 0.1, 0.2, 1.0
    # CV with zero velocity error: N(z_t + k h v (cos, sin), sigma^2 I) at every horizon
    monkeypatch.setattr(harness.CVBaseline, "default", classmethod(lambda cls: CVBaseline(0.0, 0.0, sigma)))
    B, T = 48, 30
    d = straight_tracks(B=1, T=T, v=v, h=h)
    states = d.states.expand(B, T, 4).clone()
    states[..., 1] = torch.arange(B, dtype=torch.float64)[:, None]  # one line per track
    truth = states.clone()
    truth[..., :2] += sigma * torch.randn(B, T, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    data = EvalData(
        states,
        d.controls.expand(B, T - 1, 2),
        truth,
        torch.ones(B, T, dtype=torch.bool),
        h,
        [f"line{b}" for b in range(B)],
        "lines",
    )
    horizons = (0.2, 0.6, 1.0)
    cfg = EvalConfig(horizons=horizons, methods=("cv",), warmup=2, stride=1)
    r = evaluate(data, small_policy, cfg, progress=False)["methods"]["cv"]
    q90 = chi2_2_quantile(0.9)
    for H in horizons:
        k = round(H / h)
        ts = torch.arange(2, T - k)  # scored steps with t + k inside the track
        mean = states[:, ts, :2] + torch.tensor([k * h * v, 0.0], dtype=torch.float64)
        d2 = ((truth[:, ts + k, :2] - mean) ** 2).sum(-1) / sigma**2  # (B, n) squared Mahalanobis
        expect_nll = math.log(2 * math.pi * sigma**2) + 0.5 * d2
        key = f"{H:g}"
        assert r["n"][key] == d2.numel()
        assert r["nll"][key] == pytest.approx(float(expect_nll.mean()), abs=1e-9)
        assert r["coverage90"][key] == pytest.approx(float((d2 <= q90).double().mean()), abs=1e-6)  # float32 mean
        assert r["coverage90"][key] == pytest.approx(0.9, abs=0.035)  # ~1300 draws: 3 binomial sd
        # the closed form of the NLL's mean: log(2 pi sigma^2) + 1 (E d2 / 2 = 1)
        assert r["nll"][key] == pytest.approx(math.log(2 * math.pi * sigma**2) + 1.0, abs=0.1)


def test_a_last_step_model_needs_and_uses_the_measured_positions(small_policy):
    from dataclasses import replace

    from navintent_torch import FilterConfig, ForecastConfig, HumanModel

    d = straight_tracks(B=2, T=30)
    model = HumanModel(small_policy, FilterConfig(n_goals=6), ForecastConfig(n_particles=20, start="last_step"))
    cfg = EvalConfig(horizons=(0.2, 1.0), methods=("pf",), warmup=3, stride=7)
    with pytest.raises(ValueError, match="measured"):
        evaluate(d, model, cfg, progress=False)
    with pytest.raises(ValueError, match="measured"):
        EvalData(d.states, d.controls, d.truth, d.mask, d.h, d.names, measured=d.states[..., :1])
    # the tracker's states are off by 3 m; the measurements are right: the first step's error is small
    off = d.states.clone()
    off[..., 1] += 3.0
    d2 = EvalData(off, d.controls, d.truth, d.mask, d.h, d.names, "lines", measured=d.truth[..., :2].clone())
    r = evaluate(d2, model, cfg, progress=False)["methods"]["pf"]
    r_tracker = evaluate(
        d2, HumanModel(model.policy, model.config, replace(model.forecast, start="tracker")), cfg, progress=False
    )["methods"]["pf"]
    assert r["fde"]["1"] < 0.5 < 2.5 < r_tracker["fde"]["1"]
    w = literature_windows(d2, 8, 12, stride=5)
    assert torch.equal(w.measured[2], d2.measured[0, 10:30])
    # the noise bank's start reads the same measurements (its last window of them): right too
    bank = HumanModel(model.policy, model.config, replace(model.forecast, start="noise_bank"))
    with pytest.raises(ValueError, match="measured"):
        evaluate(d, bank, cfg, progress=False)
    r_bank = evaluate(d2, bank, cfg, progress=False)["methods"]["pf"]
    assert r_bank["fde"]["1"] < 0.5


def test_recent_xy_windows():
    from navintent_torch import ForecastConfig
    from navintent_torch.evaluation.harness import _recent_xy
    from navintent_torch.inference.noise_bank import DEFAULT_NOISE_BANK

    d = straight_tracks(B=3, T=20)
    d = EvalData(d.states, d.controls, d.truth, d.mask, d.h, d.names, "lines", measured=d.truth[..., :2].clone())
    active = torch.tensor([0, 2])

    class _M:  # only the forecast settings are read
        def __init__(self, start):
            self.forecast = ForecastConfig(start=start)

    n = DEFAULT_NOISE_BANK.window
    assert _recent_xy(d, _M("tracker"), active, 5) is None
    assert torch.equal(_recent_xy(d, _M("last_step"), active, 5), d.measured[active, 4:6])
    assert torch.equal(_recent_xy(d, _M("last_step"), active, 0), d.measured[active, :1].expand(-1, 2, -1))
    assert torch.equal(_recent_xy(d, _M("noise_bank"), active, 12), d.measured[active, 13 - n : 13])
    assert torch.equal(_recent_xy(d, _M("noise_bank"), active, 2), d.measured[active, :3])  # fewer at the start
    assert torch.equal(_recent_xy(d, _M("noise_bank"), active, 0), d.measured[active, :1])
    from dataclasses import replace

    m4 = _M("noise_bank")  # the model's own bank window
    m4.forecast = ForecastConfig(start="noise_bank", noise_bank=replace(DEFAULT_NOISE_BANK, window=4))
    assert torch.equal(_recent_xy(d, m4, active, 12), d.measured[active, 9:13])


@pytest.mark.parametrize("seed_kind", ["train", "rings"])
def test_the_training_goals_are_the_filters_scene_prior(small_policy, monkeypatch, seed_kind):
    """With ``goal_seed="train"`` every update gets the training goal candidates as its scene prior
    (for re-draws and goal moves); with the rings, none."""
    from navintent_torch import FilterConfig, ForecastConfig, HumanModel
    from navintent_torch.evaluation import harness

    seen = []
    orig = HumanModel.update

    def spy(self, *args, **kwargs):
        seen.append(kwargs.get("scene_goals"))
        return orig(self, *args, **kwargs)

    monkeypatch.setattr(HumanModel, "update", spy)
    d = straight_tracks(B=2, T=14)
    train = straight_tracks(B=3, T=20)
    model = HumanModel(small_policy, FilterConfig(n_goals=6), ForecastConfig(n_particles=10))
    cfg = EvalConfig(horizons=(0.2,), methods=("pf",), warmup=3, stride=5, goal_seed=seed_kind, n_train_goals=2)
    fitted = []
    orig_fit = harness._Fitted.__init__

    def keep(self, *a, **k):
        orig_fit(self, *a, **k)
        fitted.append(self)

    monkeypatch.setattr(harness._Fitted, "__init__", keep)
    evaluate(d, model, cfg, train=train, progress=False)
    assert len(seen) == 13
    if seed_kind == "train":
        assert all(s is not None and torch.equal(s, fitted[0].goal_candidates) for s in seen)
    else:
        assert all(s is None for s in seen)
