"""The benchmark's methods and chunk scores: CV in closed form, the front end against the loader,
per-window independence of the scores, and the CV row against the published figures."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from navintent_torch.data import load_eth_ucy
from navintent_torch.evaluation.benchmark.protocol import BenchmarkProtocol, Windows
from navintent_torch.evaluation.benchmark.report import PUBLISHED
from navintent_torch.evaluation.benchmark.runner import (
    BenchmarkConfig,
    SceneContext,
    cv_forecast,
    fit_cv_spread,
    observe_windows,
    score_chunk,
)
from navintent_torch.inference.human_model import HumanModel
from navintent_torch.workflows.benchmark import run_benchmark

DATA = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "eth_ucy"
needs_data = pytest.mark.skipif(
    not (DATA / "biwi_hotel.txt").is_file(), reason=f"real ETH/UCY data not found at {DATA}"
)
P = BenchmarkProtocol()


def _windows(xy: torch.Tensor, seeds=None) -> Windows:
    W = xy.shape[0]
    return Windows(
        xy.double(),
        torch.zeros(W, dtype=torch.float64),
        torch.zeros(W, dtype=torch.int64),
        torch.arange(W),
        torch.arange(W) if seeds is None else seeds,
        ("f",),
        tuple(str(i) for i in range(W)),
        8,
    )


def _walks(W=12, seed=0):
    """Walks with a gentle turn, 0.4 s steps (positions of 20 frames)."""
    g = torch.Generator().manual_seed(seed)
    th0 = torch.rand(W, generator=g, dtype=torch.float64) * 6.28
    v = 0.8 + 0.6 * torch.rand(W, generator=g, dtype=torch.float64)
    w = (torch.rand(W, generator=g, dtype=torch.float64) - 0.5) * 0.4
    t = 0.4 * torch.arange(20, dtype=torch.float64)
    th = th0[:, None] + w[:, None] * t
    xy = torch.stack(
        [torch.cumsum(0.4 * v[:, None] * torch.cos(th), 1), torch.cumsum(0.4 * v[:, None] * torch.sin(th), 1)], -1
    )
    return (
        xy
        + 0.02 * torch.randn(xy.shape, generator=g, dtype=torch.float64)
        + torch.tensor([3.0, -2.0], dtype=torch.float64)
    )


def test_cv_spread_closed_form():
    # straight walks along x at 1 m/s observed exactly, then an error of +d across and +a along
    W = 4
    xy = torch.zeros(W, 20, 2, dtype=torch.float64)
    xy[:, :, 0] = 0.4 * torch.arange(20)
    across = torch.tensor([0.1, -0.1, 0.3, -0.3], dtype=torch.float64)
    along = torch.tensor([0.2, 0.2, -0.2, -0.2], dtype=torch.float64)
    k = torch.arange(1, 13, dtype=torch.float64)
    xy[:, 8:, 1] += across[:, None] * k / 12
    xy[:, 8:, 0] += along[:, None] * k / 12
    cv = fit_cv_spread(_windows(xy), P, min_std=1e-6)
    for j in range(12):
        f = (j + 1) / 12
        assert cv.var_perp[j] == pytest.approx(float((across * f).pow(2).mean()), rel=1e-9)
        assert cv.var_par[j] == pytest.approx(float((along * f).pow(2).mean()), rel=1e-9)
    assert cv.horizons_s[-1] == pytest.approx(4.8)
    # rotating the scene rotates nothing in the fit (errors are along/across the velocity)
    R = torch.tensor([[0.6, -0.8], [0.8, 0.6]], dtype=torch.float64)
    cv2 = fit_cv_spread(_windows(xy @ R.T + 5.0), P, min_std=1e-6)
    assert cv2.var_perp == pytest.approx(cv.var_perp, rel=1e-9) and cv2.var_par == pytest.approx(cv.var_par, rel=1e-9)


def test_cv_forecast_line_and_sample_spread():
    xy = _walks(3)
    cv = fit_cv_spread(_windows(_walks(50, seed=1)), P)
    point, samples = cv_forecast(xy[:, :8], torch.tensor([1, 2, 3]), cv, P, 20000)
    v = (xy[:, 7] - xy[:, 6]) / 0.4
    torch.testing.assert_close(point[:, 4], xy[:, 7] + 5 * 0.4 * v)
    # along/across the velocity, the samples' spread is the fitted one at every step
    u = v / v.norm(dim=-1, keepdim=True)
    d = samples - point[:, None]
    par = (d * u[:, None, None]).sum(-1)
    perp = d[..., 0] * -u[:, None, 1:2].squeeze(-1)[:, None] + d[..., 1] * u[:, None, 0:1].squeeze(-1)[:, None]
    for k in (0, 11):
        vp, vq = cv.variances(0.4 * (k + 1))
        assert par[:, :, k].var(1).tolist() == pytest.approx([vp] * 3, rel=0.05)
        assert perp[:, :, k].var(1).tolist() == pytest.approx([vq] * 3, rel=0.05)
    # the streams are the windows': another batch order gives the same samples per window
    _, s2 = cv_forecast(xy[[2, 0]][:, :8], torch.tensor([3, 1]), cv, P, 20000)
    assert torch.equal(s2[0], samples[2]) and torch.equal(s2[1], samples[0])


def test_cv_bank_line_is_the_bank_mean_and_its_spread_is_fitted_around_it():
    from navintent_torch.inference.noise_bank import noise_bank_posterior

    xy = _walks(3)
    train = _windows(_walks(50, seed=1))
    cvb = fit_cv_spread(train, P, velocity="noise_bank")
    point, samples = cv_forecast(xy[:, :8], torch.tensor([1, 2, 3]), cvb, P, 20000, velocity="noise_bank")
    p, v = noise_bank_posterior(xy[:, :8], 0.4).mean_state()
    torch.testing.assert_close(point[:, 4], p + 5 * 0.4 * v)
    # the spread is fitted around the bank's line: not the standard line's
    cv = fit_cv_spread(train, P)
    assert cvb.var_par != pytest.approx(cv.var_par, rel=1e-3)
    # on noise-free straight lines the bank finds the velocity: the line is exact
    t = 0.4 * torch.arange(20, dtype=torch.float64)
    lines = torch.stack([torch.stack([1.3 * t + 1.0, -0.5 * t], -1), torch.stack([0.2 * t, 0.9 * t - 3.0], -1)])
    pt, _ = cv_forecast(lines[:, :8], torch.tensor([1, 2]), cvb, P, 10, velocity="noise_bank")
    torch.testing.assert_close(pt, lines[:, 8:], atol=2e-3, rtol=0)
    with pytest.raises(ValueError, match="velocity"):
        fit_cv_spread(train, P, velocity="kalman")


def test_front_end_is_the_causal_loader_on_the_observed_positions(tmp_path):
    xy = _walks(2)
    rows = [f"{10 * k}\t{p + 1}\t{xy[p, k, 0].item()!r}\t{xy[p, k, 1].item()!r}" for p in range(2) for k in range(8)]
    (tmp_path / "o.txt").write_text("\n".join(rows) + "\n")
    tracks = load_eth_ucy(tmp_path / "o.txt", causal=True).tracks
    states, controls, hstd = observe_windows(xy[:, :8], P)
    for p in range(2):
        torch.testing.assert_close(states[p], tracks[p].states, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(controls[p], tracks[p].controls, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(hstd[p], tracks[p].heading_std, rtol=1e-9, atol=1e-9)
    # causal: moving the future does not change the observed states
    xy2 = xy.clone()
    xy2[:, 8:] += 3.0
    s2, _, _ = observe_windows(xy2[:, :8], P)
    assert torch.equal(s2, states)


def test_chunk_scores_do_not_depend_on_the_chunk(small_table):
    model = HumanModel.thesis(small_table, h=0.4)
    xy = _walks(6)
    train = _windows(_walks(40, seed=2))
    st = BenchmarkConfig(n_samples=64, best_of=20, coverage_draws=16)
    ctx = SceneContext(
        "t",
        P,
        st,
        ("pf", "cv", "cv-bank"),
        fit_cv_spread(train, P),
        model,
        cv_bank=fit_cv_spread(train, P, velocity="noise_bank"),
    )
    seeds = torch.tensor([11, 12, 13, 14, 15, 16])
    whole = score_chunk(xy, seeds, ctx)
    parts = [score_chunk(xy[i:j], seeds[i:j], ctx) for i, j in ((0, 1), (1, 4), (4, 6))]
    rev = score_chunk(xy.flip(0), seeds.flip(0), ctx)
    for m in ("pf", "cv", "cv-bank"):
        for k, v in whole["methods"][m].items():
            joined = torch.cat([torch.as_tensor(p["methods"][m][k]) for p in parts])
            assert torch.equal(torch.as_tensor(v), joined), (m, k)
            assert torch.equal(torch.as_tensor(v), torch.as_tensor(rev["methods"][m][k]).flip(0)), (m, k)
        assert all(math.isfinite(x) for x in whole["methods"][m]["kde_nll"])
    # a different seed gives different pf samples (the scores are random, not constant)
    other = score_chunk(xy, seeds + 100, ctx)
    assert not torch.equal(
        torch.as_tensor(other["methods"]["pf"]["kde_nll"]), torch.as_tensor(whole["methods"]["pf"]["kde_nll"])
    )
    assert set(whole["seconds"]) >= {"front_end", "filter", "forecast", "metrics", "cv"}


def test_context_checks(small_table):
    st = BenchmarkConfig(n_samples=32, best_of=20, coverage_draws=8)
    with pytest.raises(ValueError, match="step"):
        SceneContext("t", P, st, ("pf",), None, HumanModel.thesis(small_table, h=0.2))
    with pytest.raises(ValueError, match="unknown"):
        SceneContext("t", P, st, ("waca",))
    with pytest.raises(ValueError, match="cv-bank"):
        SceneContext("t", P, st, ("cv-bank",), fit_cv_spread(_windows(_walks(10)), P))
    with pytest.raises(ValueError, match="best_of"):
        BenchmarkConfig(n_samples=10, best_of=20)


@needs_data
def test_cv_row_matches_the_published_constant_velocity_figures():
    st = BenchmarkConfig(n_samples=20, best_of=20, coverage_draws=8, chunk_size=2048)
    res = run_benchmark(DATA, None, ["eth", "hotel", "zara1"], ["cv"], settings=st, progress=False)
    for scene in ("eth", "hotel", "zara1"):
        ours, pub = res["scenes"][scene]["methods"]["cv"], PUBLISHED["cv_linear"]["scenes"][scene]
        assert abs(ours["ade"] / pub["ade"] - 1) <= 0.05 and abs(ours["fde"] / pub["fde"] - 1) <= 0.05, scene
    assert res["scenes"]["hotel"]["n_windows"] == 1197 and not res["scenes"]["hotel"]["subsampled"]


def test_median_point_forecast_is_the_samples_geometric_median(small_table):
    """A model whose forecast.point is 'median' scores the geometric median of its own samples; the
    samples, and so every density score, are those of the mean-point model."""
    from dataclasses import replace

    from navintent_torch.evaluation.benchmark.runner import pf_forecast
    from navintent_torch.inference.predictions import geometric_median

    mean_m = HumanModel.thesis(small_table, h=0.4)
    med_m = HumanModel(mean_m.policy, mean_m.config, replace(mean_m.forecast, point="median"), name="median")
    xy = _walks(5)
    seeds = torch.arange(5) + 7
    st = BenchmarkConfig(n_samples=64, best_of=20, coverage_draws=16)
    p_mean, s_mean = pf_forecast(xy[:, :8], seeds, mean_m, P, st)
    p_med, s_med = pf_forecast(xy[:, :8], seeds, med_m, P, st)
    assert torch.equal(s_mean, s_med) and torch.equal(p_mean, s_mean.mean(1))
    ref = torch.stack([torch.stack([geometric_median(s_med[i, :, k]) for k in range(P.n_pred)]) for i in range(5)])
    assert torch.allclose(p_med, ref, atol=1e-12, rtol=0) and not torch.allclose(p_med, p_mean)
    train = _windows(_walks(40, seed=2))
    a = score_chunk(xy, seeds, SceneContext("t", P, st, ("pf",), fit_cv_spread(train, P), mean_m))["methods"]["pf"]
    b = score_chunk(xy, seeds, SceneContext("t", P, st, ("pf",), fit_cv_spread(train, P), med_m))["methods"]["pf"]
    assert torch.equal(torch.as_tensor(a["kde_nll"]), torch.as_tensor(b["kde_nll"]))
    assert not torch.equal(torch.as_tensor(a["ade"]), torch.as_tensor(b["ade"]))


def test_shuffle_samples_permutes_each_windows_paths_on_its_own_stream():
    from navintent_torch.evaluation.benchmark.runner import shuffle_samples

    C, S, K = 4, 500, 3
    idx = torch.arange(S, dtype=torch.float64)
    x = torch.stack(
        [
            idx[None, :, None].expand(C, S, K) + 1000 * torch.arange(C)[:, None, None],
            -idx[None, :, None].expand(C, S, K),
        ],
        -1,
    )  # (C, S, K, 2): path s of window c
    seeds = torch.tensor([3, 9, 27, 81])
    y = shuffle_samples(x, seeds)
    for c in range(C):  # whole paths, a permutation of them
        assert torch.equal(y[c].sort(0).values, x[c].sort(0).values)
        assert torch.equal(y[c, :, :, 0] - 1000 * c, (-y[c, :, :, 1]))
        assert bool((y[c, :, 0:1, 0] == y[c, :, :, 0]).all())
    first = y[:, :64, 0, 0] - 1000 * torch.arange(C)[:, None]  # the first 64: spread over every ancestor
    assert (first.mean(1) - (S - 1) / 2).abs().max() < 0.15 * S
    assert not torch.equal(y[0, :, 0, 1], y[1, :, 0, 1])  # each window its own order
    for c in range(C):  # a window's order does not depend on the others in its chunk
        assert torch.equal(shuffle_samples(x[c : c + 1], seeds[c : c + 1])[0], y[c])
    with pytest.raises(ValueError, match="seeds"):
        shuffle_samples(x, seeds[:2])


def test_pf_forecast_returns_its_samples_shuffled(small_table, monkeypatch):
    from navintent_torch.evaluation.benchmark import runner

    model = HumanModel.thesis(small_table, h=0.4)
    xy, seeds = _walks(3), torch.arange(3) + 11
    st = BenchmarkConfig(n_samples=64, best_of=20, coverage_draws=16)
    shuffle = runner.shuffle_samples
    _, shuffled = runner.pf_forecast(xy[:, :8], seeds, model, P, st)
    monkeypatch.setattr(runner, "shuffle_samples", lambda s, _seeds: s)
    _, raw = runner.pf_forecast(xy[:, :8], seeds, model, P, st)
    assert torch.equal(shuffled, shuffle(raw, seeds)) and not torch.equal(shuffled, raw)
