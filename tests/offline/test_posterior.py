"""Tests of navintent_torch.offline.check: the Pyro trajectory model, its exact posterior by three
routes (closed form, Pyro enumeration, infer_discrete draws), agreement with the online filter,
simulation-based calibration (and its power to detect a miscalibrated posterior), the real-data
checks and the posterior-check command."""

from __future__ import annotations

import argparse
import copy
import json
import math
from pathlib import Path

import pytest
import torch

from navintent_torch.cli.posterior_check import add_posterior_check
from navintent_torch.data import Track
from navintent_torch.data.synthetic import make_dataset, simulate
from navintent_torch.inference.filter import FilterConfig
from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.model.value import QFunction
from navintent_torch.offline.calibration import (
    hpd_statistic,
    randomized_pit,
    randomized_ranks,
    simulation_based_calibration,
)
from navintent_torch.offline.check import PosteriorCheckConfig, posterior_check_command
from navintent_torch.offline.exact import (
    agreement_check,
    direct_log_evidence,
    direct_log_posterior,
    enumerated_log_posterior,
    filter_joint_posterior,
    joint_marginals,
    posterior_over_time,
    pyro_log_evidence,
    pyro_marginals,
    sample_posterior,
    total_variation,
)
from navintent_torch.offline.model import area_goal_grid, make_goal_grid, make_problem, observation_terms, track_windows
from navintent_torch.offline.predictive import histogram_tv, online_vs_offline, posterior_predictive_check, wasserstein1
from navintent_torch.testing import assert_close

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "sfu_store_nav"
BETAS, GAMMAS = (0.1, 10.0), (0.9, 0.99)


@pytest.fixture(scope="module")
def policy64(small_table):
    return BoltzmannPolicy(QFunction(copy.deepcopy(small_table).double()))  # .double() works in place


@pytest.fixture(scope="module")
def grid():
    return make_goal_grid((1.5, 4.0, 6.5), (1.5, 4.0, 6.5), (-2.0, 0.0, 2.0))


@pytest.fixture(scope="module")
def data(policy64):
    # near goals with the usual arrival rule: lengths differ, so masks matter
    return make_dataset(6, seed=3, policy=policy64, t_max=4.0, region=5.0, min_goal_distance=1.0)


def continuous(batch):
    """Continuous controls near the grid ones (off-grid by up to a third of a bin), within bounds."""
    g = torch.Generator().manual_seed(5)
    c = batch.controls + (torch.rand(batch.controls.shape, generator=g, dtype=torch.float64) - 0.5) * torch.tensor(
        [0.33, 0.16], dtype=torch.float64
    )
    return torch.stack([c[..., 0].clamp(-1.5, 1.5), c[..., 1].clamp(-1.0, 1.0)], -1)


# -- the model and the exact posterior ---------------------------------------------------
def test_direct_posterior_matches_hand_computed(policy64, grid):
    # independent reference: Python loops over hypotheses with the policy's forward (not log_probs_grid)
    torch.manual_seed(0)
    states = torch.tensor(
        [
            [[1.0, 2.0, 0.3, 0.8], [1.2, 2.1, 0.4, 0.9], [1.4, 2.2, 0.4, 1.0]],
            [[5.0, 5.0, -2.0, 0.2], [4.9, 4.9, -2.1, 0.3], [0.0, 0.0, 0.0, 0.0]],
        ],
        dtype=torch.float64,
    )
    controls = torch.tensor([[17, 24], [3, 9]])
    mask = torch.tensor([[True, True], [True, False]])
    goals = grid[[0, 13, 26]]
    gp, bp, cp = torch.tensor([0.2, 0.5, 0.3], dtype=torch.float64), (0.25, 0.75), (0.6, 0.4)
    prob = make_problem(
        policy64, states, controls, mask, goals, BETAS, GAMMAS, goal_prior=gp, beta_prior=bp, gamma_prior=cp
    )
    expect = torch.empty(2, 3, 2, 2, dtype=torch.float64)
    for b in range(2):
        for k in range(3):
            for j, beta in enumerate(BETAS):
                for m, gamma in enumerate(GAMMAS):
                    lj = math.log(gp[k] * bp[j] * cp[m])
                    for t in range(2):
                        if mask[b, t]:
                            lj += float(policy64(states[b, t], goals[k], beta, gamma)[controls[b, t]])
                    expect[b, k, j, m] = lj
    assert_close(direct_log_evidence(prob), torch.logsumexp(expect, dim=(1, 2, 3)), atol=1e-10)
    expect = expect - torch.logsumexp(expect, dim=(1, 2, 3), keepdim=True)
    assert_close(direct_log_posterior(prob), expect, atol=1e-10)
    assert_close(enumerated_log_posterior(prob), expect, atol=1e-10)


@pytest.mark.parametrize("kind", ["indices", "continuous"])
@pytest.mark.parametrize("priors", ["uniform", "informative"])
def test_pyro_enumeration_equals_direct_enumeration(policy64, grid, data, kind, priors):
    controls = data.control_indices if kind == "indices" else continuous(data)
    kw = {}
    if priors == "informative":
        g = torch.Generator().manual_seed(1)
        kw = dict(
            goal_prior=torch.rand(len(data), grid.shape[0], generator=g, dtype=torch.float64),  # per trajectory
            beta_prior=(0.2, 0.8),
            gamma_prior=(0.7, 0.3),
        )
    prob = make_problem(policy64, data.states, controls, data.mask, grid, BETAS, GAMMAS, **kw)
    lp_direct = direct_log_posterior(prob)
    lp_pyro = enumerated_log_posterior(prob)
    assert lp_pyro.shape == (len(data), grid.shape[0], 2, 2)
    assert_close(lp_pyro, lp_direct, atol=1e-9)
    marg = pyro_marginals(prob)
    for site, p in joint_marginals(lp_direct).items():
        assert_close(marg[site], p, atol=1e-10)
    assert_close(pyro_log_evidence(prob), float(direct_log_evidence(prob).sum()), rtol=1e-12)
    # the data moves the posterior away from the prior (the check is not vacuous)
    assert float(total_variation(lp_direct, prob.log_prior()).min()) > 0.05


def test_model_scores_sampled_hypotheses(policy64, grid, data):
    # run without enumeration (sites sampled from the prior), with the model computing its own terms:
    # the trace's log joint equals the closed-form joint at the sampled hypotheses
    pyro = pytest.importorskip("pyro")
    from navintent_torch.offline.model import trajectory_model

    kw = dict(
        policy=policy64,
        states=data.states,
        controls=data.control_indices,
        mask=data.mask,
        goal_grid=grid,
        betas=BETAS,
        gammas=GAMMAS,
        beta_prior=(0.3, 0.7),
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        tr = pyro.poutine.trace(trajectory_model).get_trace(**kw)
    tr.compute_log_prob()
    k, b, c = (tr.nodes[s]["value"] for s in ("goal", "beta", "gamma"))
    assert k.shape == (len(data),) and k.dtype == torch.int64
    got = sum(site["log_prob"].sum() for site in tr.nodes.values() if site["type"] == "sample")
    prob = make_problem(**kw)
    lj = prob.log_prior() + prob.terms.log_lik.sum(1)
    assert_close(got, lj[torch.arange(len(data)), k, b, c].sum(), atol=1e-9)


def test_tempered_likelihood_on_both_paths(policy64, grid, data):
    # tau != 1 switches the Categorical observation to a factor: both must equal the closed form
    for tau in (1.0, 0.3, 4.0):
        prob = make_problem(
            policy64, data.states, data.control_indices, data.mask, grid, BETAS, GAMMAS, likelihood_scale=tau
        )
        lj = prob.log_prior() + tau * prob.terms.log_lik.sum(1)
        expect = lj - torch.logsumexp(lj, dim=(1, 2, 3), keepdim=True)
        assert_close(enumerated_log_posterior(prob), expect, atol=1e-9)
        assert_close(direct_log_posterior(prob), expect, atol=1e-12)


def test_masked_steps_are_ignored(policy64, grid, data):
    prob = make_problem(policy64, data.states, data.control_indices, data.mask, grid, BETAS, GAMMAS)
    states = data.states.clone()
    ctrl = data.control_indices.clone()
    pad = ~data.mask
    assert bool(pad.any()), "the fixture should have padded steps"
    ctrl[pad] = 7
    s = states[:, :-1]
    s[pad] = float("nan")
    prob2 = make_problem(policy64, states, ctrl, data.mask, grid, BETAS, GAMMAS)
    assert_close(enumerated_log_posterior(prob2), enumerated_log_posterior(prob), atol=0, rtol=0)
    # no observed control at all: the posterior is the prior
    none = torch.zeros_like(data.mask)
    prob3 = make_problem(policy64, data.states, data.control_indices, none, grid, BETAS, GAMMAS, beta_prior=(1, 3))
    assert_close(enumerated_log_posterior(prob3), prob3.log_prior(), atol=1e-12)


def test_posterior_over_time_prefixes(policy64, grid, data):
    prob = make_problem(policy64, data.states, data.control_indices, data.mask, grid, BETAS, GAMMAS)
    pt = posterior_over_time(prob)
    assert pt.shape == (len(data), data.num_steps + 1, grid.shape[0], 2, 2)
    assert_close(pt[:, 0], prob.log_prior() - torch.logsumexp(prob.log_prior(), (1, 2, 3), keepdim=True), atol=1e-12)
    assert_close(pt[:, -1], direct_log_posterior(prob), atol=1e-10)
    t = 3
    cut = make_problem(
        policy64, data.states[:, : t + 1], data.control_indices[:, :t], data.mask[:, :t], grid, BETAS, GAMMAS
    )
    assert_close(pt[:, t], direct_log_posterior(cut), atol=1e-10)


def test_float32_policy_follows_dtype(small_policy, grid, data):
    d = data.to(torch.float32)
    prob = make_problem(small_policy, d.states, d.control_indices, d.mask, grid.float(), BETAS, GAMMAS)
    lp = enumerated_log_posterior(prob)
    assert lp.dtype == torch.float32
    assert_close(lp.exp(), direct_log_posterior(prob).exp(), atol=1e-5)


def test_sample_posterior_draws_the_exact_joint(policy64, grid, data):
    prob = make_problem(policy64, data.states, data.control_indices, data.mask, grid, BETAS, GAMMAS)
    S = 1000
    state = torch.get_rng_state()
    dr = sample_posterior(prob, S, seed=2)
    assert torch.equal(torch.get_rng_state(), state), "the global RNG must be left alone"
    assert all(v.shape == (len(data), S) for v in dr.values())
    again = sample_posterior(prob, S, seed=2)
    assert all(torch.equal(dr[k], again[k]) for k in dr)
    # chi-square goodness of fit of the draws to the exact joint, per trajectory
    st = pytest.importorskip("scipy.stats")
    p = direct_log_posterior(prob).reshape(len(data), -1).exp()
    flat = (dr["goal"] * 2 + dr["beta"]) * 2 + dr["gamma"]
    for b in range(len(data)):
        counts = torch.bincount(flat[b], minlength=p.shape[1]).double()
        big = p[b] * S >= 5
        obs = torch.cat([counts[big], counts[~big].sum()[None]])
        exp = torch.cat([p[b][big] * S, (p[b][~big] * S).sum()[None]])
        keep = exp > 0
        pv = st.chisquare(obs[keep].numpy(), exp[keep].numpy() * obs[keep].sum().item() / exp[keep].sum().item()).pvalue
        assert pv > 1e-3, f"trajectory {b}: draws do not follow the exact posterior (p = {pv:.2g})"


# -- agreement with the online filter ---------------------------------------------------
@pytest.mark.parametrize("kind", ["indices", "continuous"])
def test_filter_with_static_grid_agrees_with_exact_posterior(policy64, grid, data, kind):
    controls = data.control_indices if kind == "indices" else continuous(data)
    res = agreement_check(policy64, data.states, controls, data.state_mask, grid, BETAS, GAMMAS, gamma_prior=(0.3, 0.7))
    assert res["tv"].shape == (len(data),)
    assert res["tv_max"] < 1e-4
    assert res["tv_direct_max"] < 1e-4
    assert res["pyro_vs_direct_max"] < 1e-9
    # the comparison can fail: a filter with another prior is far off
    other = filter_joint_posterior(
        policy64,
        data.states,
        controls,
        data.state_mask,
        grid,
        BETAS,
        GAMMAS,
        beta_prior=(0.9, 0.1),
        gamma_prior=(0.3, 0.7),
    )
    assert float(total_variation(other, res["log_post_pyro"]).max()) > 1e-3


# -- calibration statistics --------------------------------------------------------------
def test_randomized_ranks_break_ties_uniformly():
    g = torch.Generator().manual_seed(0)
    truth = torch.tensor([2.0, 0.0, 5.0])
    draws = torch.tensor([[1.0, 3.0, 1.5, 4.0], [-1.0, -2.0, -3.0, -4.0], [6.0, 7.0, 8.0, 9.0]])
    assert randomized_ranks(truth, draws, g).tolist() == [2, 4, 0]  # no ties: deterministic
    # all draws tie with the truth: rank uniform on {0, ..., L}
    L, N = 4, 20000
    r = randomized_ranks(torch.zeros(N), torch.zeros(N, L), g)
    freq = torch.bincount(r, minlength=L + 1).double() / N
    assert_close(freq, torch.full((L + 1,), 1.0 / (L + 1)), atol=0.015)


def test_randomized_pit_and_hpd_are_uniform_for_truths_drawn_from_the_posterior():
    # for a truth drawn from the posterior itself both statistics are U(0, 1)
    st = pytest.importorskip("scipy.stats")
    g = torch.Generator().manual_seed(1)
    N, H = 4000, 6
    post = torch.softmax(3.0 * torch.randn(N, H, generator=g, dtype=torch.float64), -1)
    post[:, 4] = post[:, 5]  # exact ties in probability
    post = post / post.sum(-1, keepdim=True)
    truth = torch.multinomial(post, 1, generator=g).squeeze(1)
    values = torch.tensor([0.0, 1.0, 1.0, 2.0, 3.0, 3.0], dtype=torch.float64)  # ties in value
    u = randomized_pit(values, post, truth, g)
    s = hpd_statistic(post.log(), truth, g)
    assert st.kstest(u.numpy(), "uniform").pvalue > 0.01
    assert st.kstest(s.numpy(), "uniform").pvalue > 0.01
    # a wrong (shifted) posterior is detected
    wrong = torch.roll(post, 1, dims=1)
    assert st.kstest(hpd_statistic(wrong.log(), truth, g).numpy(), "uniform").pvalue < 1e-6


def test_hpd_statistic_hand_computed():
    post = torch.tensor([[0.5, 0.3, 0.2]], dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    for k, lo, hi in ((0, 0.0, 0.5), (1, 0.5, 0.8), (2, 0.8, 1.0)):  # mass above the truth + its own, randomized
        s = hpd_statistic(post.log().expand(2000, 3), torch.full((2000,), k), g)
        assert float(s.min()) >= lo and float(s.max()) <= hi
        assert_close(s.mean(), 0.5 * (lo + hi), atol=0.01)


def _bonferroni_min_p(res):
    n = len(res.rank_pvalues) + len(res.pit_pvalues) + len(res.coverage_pvalues)
    return res.min_pvalue * n


def test_sbc_is_calibrated(policy64, grid):
    res = simulation_based_calibration(policy64, grid, n_sims=40, n_steps=12, num_draws=19, n_bins=5, seed=0)
    assert res.arrived == 0
    assert set(res.rank_pvalues) == {"goal_x", "goal_y", "goal_theta", "beta", "gamma"}
    for r in res.ranks.values():
        assert r.shape == (40,) and int(r.min()) >= 0 and int(r.max()) <= 19
    # every test (chi-square of ranks, KS of PIT and HPD, binomial coverage), Bonferroni-corrected
    assert _bonferroni_min_p(res) > 0.01, res.summary()
    assert abs(res.coverage50 - 0.5) < 0.25 and abs(res.coverage90 - 0.9) < 0.15
    # plain HPD sets cover at (about) their mean mass, which is >= the level
    assert res.hpd_mass50 >= 0.5 and res.hpd_mass90 >= 0.9


@pytest.mark.parametrize(
    "wrong",
    [dict(infer_likelihood_scale=4.0), dict(infer_beta_prior=(0.98, 0.02))],
    ids=["overconfident", "wrong-beta-prior"],
)
def test_sbc_detects_miscalibrated_inference(policy64, grid, wrong):
    res = simulation_based_calibration(policy64, grid, n_sims=40, n_steps=12, num_draws=19, n_bins=5, seed=0, **wrong)
    assert _bonferroni_min_p(res) < 0.01, res.summary()


# -- distances ---------------------------------------------------------------------------
def test_wasserstein1_against_closed_forms_and_scipy():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(300, generator=g, dtype=torch.float64)
    assert_close(wasserstein1(x, x + 0.7), 0.7, atol=1e-12)
    assert_close(wasserstein1(torch.tensor([0.0]), torch.tensor([0.0, 2.0])), 1.0, atol=1e-12)
    st = pytest.importorskip("scipy.stats")
    y = 2 * torch.rand(200, generator=g, dtype=torch.float64)
    wx, wy = torch.rand(300, generator=g), torch.rand(200, generator=g)
    ref = st.wasserstein_distance(x.numpy(), y.numpy(), wx.double().numpy(), wy.double().numpy())
    assert_close(wasserstein1(x, y, wx, wy), ref, atol=1e-10)
    assert_close(histogram_tv(torch.tensor([1.0, 1.0, 0.0]), torch.tensor([0.0, 2.0, 2.0])), 0.5, atol=1e-12)
    with pytest.raises(ValueError, match="NaN"):
        wasserstein1(torch.tensor([float("nan")]), x)


# -- goal grids and windows ----------------------------------------------------------------
def test_goal_grids():
    g = make_goal_grid((0.0, 1.0), (5.0,), (0.0, math.pi))
    assert g.shape == (4, 3)
    assert_close(g[:, 0], [0.0, 0.0, 1.0, 1.0])
    assert_close(g[:, 2], [0.0, -math.pi, 0.0, -math.pi], atol=1e-12)  # wrapped to [-pi, pi)
    xy = torch.tensor([[0.0, 0.0], [3.0, 1.2]], dtype=torch.float64)
    a = area_goal_grid(xy, margin=1.0, step=1.0, n_headings=4)
    xs, ys = a[:, 0].unique(), a[:, 1].unique()
    assert xs.numel() == 6 and ys.numel() == 4 and a.shape[0] == 6 * 4 * 4
    assert float(xs.min()) >= -1.0 and float(xs.max()) <= 4.0
    assert_close(xs.mean(), 1.5, atol=1e-12) and assert_close(ys.mean(), 0.6, atol=1e-12)


def _track(batch, b, name):
    T = int(batch.lengths[b]) + 1
    return Track(
        states=batch.states[b, :T],
        controls=batch.controls[b, : T - 1],
        times=torch.arange(T, dtype=torch.float64) * batch.h,
        h=batch.h,
        heading_reliable=torch.ones(T, dtype=torch.bool),
        heading_std=torch.zeros(T, dtype=torch.float64),
        name=name,
        source="synthetic",
    )


def test_track_windows(policy64):
    starts = torch.tensor([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    goals = torch.tensor([[6.0, 0.0, 0.0], [6.0, 0.0, 0.0]], dtype=torch.float64)
    sim = simulate(policy64, starts, goals, torch.tensor([10.0, 0.0]), 0.99, t_max=5.0, generator=0, arrive_radius=1e-9)
    tracks = [_track(sim, 0, "fast"), _track(sim, 1, "random")]
    states, controls, info = track_windows(tracks, window=10, min_mean_speed=0.0)
    assert states.shape == (4, 11, 4) and controls.shape == (4, 10, 2)  # 25 steps -> 2 windows each
    assert info["names"] == ["fast@0", "fast@10", "random@0", "random@10"] and info["total"] == 4
    assert torch.equal(states[1], tracks[0].states[10:21]) and torch.equal(controls[1], tracks[0].controls[10:20])
    fast = track_windows(tracks, window=10, min_mean_speed=float(states[..., 3].mean(-1).max()) - 1e-9)[2]
    assert fast["kept"] == 1
    with pytest.raises(ValueError, match="no window"):
        track_windows(tracks, window=100)


# -- real-data style checks on synthetic windows ----------------------------------------------
@pytest.fixture(scope="module")
def windows(policy64, grid):
    # people of the model (beta = 10, gamma = 0.99) walking to grid goals; continuous controls
    g = torch.Generator().manual_seed(4)
    k = torch.randint(grid.shape[0], (6,), generator=g)
    starts = torch.cat(
        [
            torch.rand(6, 2, generator=g, dtype=torch.float64) * 8,
            (torch.rand(6, 1, generator=g, dtype=torch.float64) * 2 - 1) * math.pi,
            torch.rand(6, 1, generator=g, dtype=torch.float64),
        ],
        1,
    )
    sim = simulate(policy64, starts, grid[k], 10.0, 0.99, t_max=3.0, generator=g, arrive_radius=1e-9)
    return make_problem(policy64, sim.states, continuous(sim), None, grid, BETAS, GAMMAS)


def test_posterior_predictive_check(windows):
    ppc = posterior_predictive_check(windows, num_draws=10, seed=0)
    for name in ("posterior", "prior"):
        assert set(ppc[name]) == {"speed_w1", "turn_rate_w1", "accel_w1", "control_tv"}
        assert all(math.isfinite(v) and v >= 0 for v in ppc[name].values())
    # data from the model (beta = 10): the posterior predictive is much closer than the prior predictive
    # (the 35-bin control histogram of 90 controls is too noisy for such a comparison at this size)
    assert ppc["posterior"]["speed_w1"] < 0.7 * ppc["prior"]["speed_w1"]
    assert ppc["posterior"]["turn_rate_w1"] < 0.7 * ppc["prior"]["turn_rate_w1"]
    assert ppc["samples"]["posterior"]["speed"].numel() == 6 * 10 * windows.states.shape[1]
    assert_close(ppc["samples"]["observed"]["control_hist"].sum(), windows.controls[..., 0].numel(), atol=1e-9)


def test_online_vs_offline(windows):
    # a static filter on the grid is the exact posterior: the distances vanish
    static = FilterConfig(walk_sigma=(0.0, 0.0, 0.0), zeta_threshold=math.inf, ess_fraction=0.0)
    res = online_vs_offline(windows, config=static, goal_candidates=windows.goal_grid)
    for key in ("beta_tv", "gamma_tv", "goal_distance_m"):
        assert res[key].shape == windows.states.shape[:2]
        assert float(res[key].max()) < 1e-9
    # evolving particles: nonzero, but no distance at t = 0 for beta and gamma (both are the prior)
    ev = online_vs_offline(windows, seed=0)
    assert float(ev["beta_tv"][:, 0].max()) < 1e-12 and float(ev["goal_distance_m"].mean()) > 0
    assert set(ev["summary"]) >= {"beta_tv", "gamma_tv", "goal_distance_m"}
    with pytest.raises(ValueError, match="betas/gammas"):
        online_vs_offline(windows, config=FilterConfig(betas=(1.0, 10.0)))


# -- bad input ------------------------------------------------------------------------------
def test_bad_input_is_named(policy64, grid, data):
    s, c, m = data.states, data.control_indices, data.mask
    with pytest.raises(ValueError, match="states must be"):
        observation_terms(policy64, s[0], c, m, grid, BETAS, GAMMAS)
    with pytest.raises(ValueError, match="controls must be"):
        observation_terms(policy64, s, c[:, :-1], m, grid, BETAS, GAMMAS)
    with pytest.raises(ValueError, match="mask must be"):
        observation_terms(policy64, s, c, m.long(), grid, BETAS, GAMMAS)
    bad = c.clone()
    bad[0, 0] = 35
    with pytest.raises(ValueError, match="outside"):
        observation_terms(policy64, s, bad, m, grid, BETAS, GAMMAS)
    nan = s.clone()
    nan[1, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        observation_terms(policy64, nan, c, m, grid, BETAS, GAMMAS)
    cont = continuous(data)
    cont[0, 0, 0] = 2.0
    with pytest.raises(ValueError, match="turn rate"):
        observation_terms(policy64, s, cont, m, grid, BETAS, GAMMAS)
    with pytest.raises(ValueError, match="gammas"):
        observation_terms(policy64, s, c, m, grid, BETAS, (0.9, 1.5))
    with pytest.raises(ValueError, match="goal_grid"):
        observation_terms(policy64, s, c, m, grid[None], BETAS, GAMMAS)
    with pytest.raises(ValueError, match="beta_prior"):
        make_problem(policy64, s, c, m, grid, BETAS, GAMMAS, beta_prior=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="likelihood_scale"):
        make_problem(policy64, s, c, m, grid, BETAS, GAMMAS, likelihood_scale=0.0)


# -- the command --------------------------------------------------------------------------
TINY = PosteriorCheckConfig(
    n_sbc=12,
    sbc_steps=6,
    sbc_draws=9,
    sbc_bins=5,
    n_agree=4,
    agree_t_max=2.0,
    window=15,
    max_windows=3,
    ppc_draws=3,
    goal_axis=(2.0, 6.0),
    goal_headings=(0.0, 3.0),
)
REQUIRED = (
    "filter_vs_exact_tv_max",
    "sbc_pvalues",
    "coverage50",
    "coverage90",
    "ppc_distances",
    "prior_predictive_distances",
    "online_vs_offline",
    "real_data",
    "plots",
)


def test_command_writes_report_without_real_data(small_table, tmp_path, monkeypatch):
    # the default data folder absent: reported, and the synthetic parts still run (a path the user
    # gives that does not exist is an error instead: tests/offline/test_check.py)
    import navintent_torch.offline.check as check

    monkeypatch.setattr(check, "default_data_path", lambda: tmp_path / "missing")
    rep = posterior_check_command(tmp_path / "out", seed=1, table=small_table, progress=False, settings=TINY)
    on_disk = json.loads((tmp_path / "out" / "report.json").read_text())
    assert on_disk == rep
    assert all(k in rep for k in REQUIRED)
    assert rep["real_data"].startswith("absent")
    assert rep["ppc_distances"] is None and rep["online_vs_offline"] is None
    assert rep["filter_vs_exact_tv_max"] < 1e-4
    assert set(rep["sbc_pvalues"]) == {"goal_x", "goal_y", "goal_theta", "beta", "gamma"}
    assert all(0 <= p <= 1 for p in rep["sbc_pvalues"].values())
    assert 0 <= rep["coverage50"] <= 1 and 0 <= rep["coverage90"] <= 1
    assert Path(rep["plots"]["sbc"]).is_file()


@pytest.mark.skipif(not DATA.is_dir(), reason=f"SFU-Store-Nav data not found at {DATA}")
def test_command_on_real_data(small_table, tmp_path):
    rep = posterior_check_command(tmp_path, data=DATA, seed=0, table=small_table, progress=False, settings=TINY)
    assert rep["real_data"] == "ok"
    assert rep["real_data_info"]["windows_used"] == 3
    assert rep["real_data_info"]["agreement_tv_max"] < 1e-4 and rep["filter_vs_exact_tv_max"] < 1e-4
    for key in ("ppc_distances", "prior_predictive_distances"):
        assert set(rep[key]) == {"speed_w1", "turn_rate_w1", "accel_w1", "control_tv"}
    assert set(rep["online_vs_offline"]) >= {"beta_tv", "gamma_tv", "goal_distance_m"}
    for name in ("sbc", "ppc", "online_vs_offline"):
        assert Path(rep["plots"][name]).is_file()


def test_cli_registration(small_table, tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="navintent")
    add_posterior_check(parser.add_subparsers(dest="cmd", required=True))
    args = parser.parse_args(
        [
            "posterior-check",
            "--out",
            str(tmp_path),
            "--no-data",
            "--sbc-sims",
            "8",
            "--sbc-steps",
            "4",
            "--sbc-draws",
            "4",
            "--sbc-bins",
            "5",
            "--preset",
            "small",
            "--quiet",
        ]
    )
    assert args.sbc_sims == 8 and args.preset == "small" and args.no_data
    assert args.func(args) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["filter_vs_exact_tv_max"] < 1e-4 and printed["real_data"].startswith("skipped")
    assert (tmp_path / "report.json").is_file()
