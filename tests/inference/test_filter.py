import copy
import inspect
import math

import pytest
import torch

from navintent_torch.data.synthetic import make_dataset, random_scenarios, simulate
from navintent_torch.inference.belief import Belief
from navintent_torch.inference.controls import control_grid, control_log_likelihood, interpolation_weights
from navintent_torch.inference.filter import FilterConfig, IntentFilter, run_filter
from navintent_torch.inference.proposals import redraw_set
from navintent_torch.inference.resampling import effective_sample_size, resample_belief, systematic_resample
from navintent_torch.inference.rng import TrajectoryRNG
from navintent_torch.model.dynamics import wrap_angle
from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.model.value import QFunction
from navintent_torch.testing import assert_close

STILL = dict(walk_sigma=(0.0, 0.0, 0.0), zeta_threshold=math.inf, ess_fraction=0.0)
"""Weight updates only: no random walk, no re-draws, no resampling."""


@pytest.fixture(scope="module")
def policy64(small_table):
    return BoltzmannPolicy(QFunction(copy.deepcopy(small_table).double()))  # .double() works in place


@pytest.fixture(scope="module")
def data(small_policy):
    # near goals, so that some arrive and the lengths differ
    return make_dataset(
        6, seed=12, fixed=(10.0, 0.99), policy=small_policy, t_max=6.0, region=4.0, min_goal_distance=1.5
    )


def lse(log_w):
    return torch.logsumexp(log_w, dim=(1, 2, 3))


# -- the Bayesian update ---------------------------------------------------------------
def test_one_update_matches_hand_computed_posterior(policy64):
    cfg = FilterConfig(**STILL, gamma_prior=(0.3, 0.7))
    filt = IntentFilter(policy64, cfg)
    z = torch.tensor([[0.0, 0.0, 0.2, 1.0], [3.0, 1.0, -2.0, 0.4]], dtype=torch.float64)
    cands = torch.tensor(
        [[[4.0, 1.0, 0.0], [-2.0, 3.0, 1.0], [0.5, -4.0, 2.0]], [[6.0, 1.0, 0.5], [3.0, -3.0, -1.0], [0.0, 0.0, 3.0]]],
        dtype=torch.float64,
    )
    bel = filt.init(z, goal_candidates=cands)
    u = torch.tensor([17, 3])
    new = filt.update(bel, z, u)
    expect = torch.empty(2, 3, 2, 2, dtype=torch.float64)
    for b in range(2):
        for i in range(3):
            for j, beta in enumerate(cfg.betas):
                for k, (gamma, pg) in enumerate(zip(cfg.gammas, (0.3, 0.7))):
                    lp = policy64(z[b], cands[b, i], beta, gamma)[u[b]]
                    expect[b, i, j, k] = math.log(pg / 6.0) + lp  # uniform over 3 goals x 2 betas
    expect = expect - torch.logsumexp(expect, dim=(1, 2, 3), keepdim=True)
    assert_close(new.log_w, expect, atol=1e-10, rtol=0)
    assert torch.equal(new.goals, bel.goals)  # no walk
    assert_close(lse(new.log_w), 0.0, atol=1e-12)


@pytest.mark.parametrize("path", ["tensor", "fused"])
@pytest.mark.parametrize("continuous", [False, True])
def test_bayes_step_matches_hand_computation_on_each_path(policy64, path, continuous):
    """The Bayes step of each implementation (the tensor path ``IntentFilter._terms`` and the fused
    kernel), called directly whatever ``NAVINTENT_FUSED`` says, against per-hypothesis policy calls:
    the posterior ``w_h P(u | h) / sum``, the predictive ``sum_h w_h P(u | h)`` before the update and
    the ESS of the posterior's goal marginal; continuous controls mix the four corners' probabilities."""
    from navintent_torch.inference import fused_step

    cfg = FilterConfig(**STILL, betas=(0.1, 10.0), gammas=(0.9, 0.99), gamma_prior=(0.3, 0.7))
    filt = IntentFilter(policy64, cfg)
    z = torch.tensor([[0.0, 0.0, 0.2, 1.0], [3.0, 1.0, -2.0, 0.4]], dtype=torch.float64)
    cands = torch.tensor(
        [[[4.0, 1.0, 0.0], [-2.0, 3.0, 1.0], [0.5, -4.0, 2.0]], [[6.0, 1.0, 0.5], [3.0, -3.0, -1.0], [0.0, 0.0, 3.0]]],
        dtype=torch.float64,
    )
    bel = filt.init(z, goal_candidates=cands)
    g = torch.Generator().manual_seed(7)
    bel.log_w = torch.log_softmax(
        (bel.log_w + torch.randn(bel.log_w.shape, generator=g, dtype=torch.float64)).reshape(2, -1), -1
    ).reshape(bel.log_w.shape)  # uneven prior
    u = torch.tensor([[0.3, -0.2], [-1.2, 0.75]], dtype=torch.float64) if continuous else torch.tensor([17, 3])
    idx, wts = filt._control_weights(
        filt._check_controls(u, 2, torch.ones(2, dtype=torch.bool), "cpu", torch.float64), torch.float64
    )
    with torch.no_grad():
        if path == "tensor":
            got = filt._terms(bel, z, bel.betas, idx, wts)
        else:
            got = fused_step.filter_terms(policy64, z, bel.goals, bel.betas, bel.gammas, bel.log_w, idx, wts.log())
            if got is None:
                pytest.skip("the fused kernels are off (NAVINTENT_FUSED=0) or could not be built")
    log_w, pbar, ess = got
    expect = torch.empty(2, 3, 2, 2, dtype=torch.float64)
    mix = torch.zeros(2, 35, dtype=torch.float64)
    for b in range(2):
        for i in range(3):
            for j, beta in enumerate(cfg.betas):
                for k, gamma in enumerate(cfg.gammas):
                    p = policy64(z[b], cands[b, i], beta, gamma).exp()  # (35,)
                    w = float(bel.log_w[b, i, j, k].exp())
                    mix[b] += w * p
                    lik = float((p[idx[b]] * wts[b]).sum())  # bilinear in the corners' probabilities
                    expect[b, i, j, k] = math.log(w * lik)
    expect = expect - torch.logsumexp(expect, dim=(1, 2, 3), keepdim=True)
    assert float((expect - bel.log_w).abs().max()) > 0.5  # the observation moved the weights
    assert_close(log_w, expect, atol=1e-10, rtol=0)
    assert_close(pbar, mix, atol=1e-12, rtol=1e-10)
    m = expect.exp().sum((2, 3))
    assert_close(ess, 1.0 / (m**2).sum(-1), atol=0, rtol=1e-10)


def test_zeta_is_the_predictive_ratio(policy64):
    cfg = FilterConfig(**STILL, zeta_smoothing=0.25)
    filt = IntentFilter(policy64, cfg)
    z = torch.tensor([[1.0, 2.0, 0.5, 0.7]], dtype=torch.float64)
    cands = torch.tensor([[[5.0, 2.0, 0.0], [1.0, -3.0, 1.5]]], dtype=torch.float64)
    bel = filt.init(z, goal_candidates=cands)
    pbar = torch.zeros(35, dtype=torch.float64)
    for i in range(2):
        for beta in cfg.betas:
            for gamma in cfg.gammas:
                pbar += 0.25 * policy64(z[0], cands[0, i], beta, gamma).exp()
    for u in (0, int(pbar.argmax()), 20):
        new = filt.update(bel, z, torch.tensor([u]))
        assert_close(new.zeta, 0.25 * (1 - pbar[u] / pbar.max()), atol=1e-12)
    assert_close(filt.update(bel, z, torch.tensor([int(pbar.argmax())])).zeta, 0.0, atol=1e-15)


def test_uninformative_observation_leaves_weights_unchanged(policy64):
    # beta = 0 for every hypothesis: every hypothesis predicts the uniform policy
    cfg = FilterConfig(**STILL, betas=(0.0, 0.0), gamma_prior=(0.2, 0.8))
    filt = IntentFilter(policy64, cfg)
    g = torch.Generator().manual_seed(0)
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0], [2.0, 2.0, 1.0, 0.0], [-1.0, 3.0, -3.0, 2.0]], dtype=torch.float64)
    bel = filt.init(z, g)
    log_w = torch.randn(bel.log_w.shape, generator=g, dtype=torch.float64)
    bel.log_w = log_w - torch.logsumexp(log_w, dim=(1, 2, 3), keepdim=True)
    for u in (torch.tensor([0, 17, 34]), torch.tensor([[0.3, -0.2], [1.5, 1.0], [-1.2, 0.75]], dtype=torch.float64)):
        new = filt.update(bel, z, u)
        assert_close(new.log_w, bel.log_w, atol=1e-12, rtol=0)
        assert torch.equal(new.goals, bel.goals)


def test_masked_out_trajectories_are_unchanged(small_policy):
    filt = IntentFilter(small_policy, FilterConfig())
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0], [2.0, 2.0, 1.0, 0.5]])
    bel = filt.init(z, torch.Generator().manual_seed(1))
    z_bad = z.clone()
    z_bad[1] = float("nan")  # padding in a masked-out row is allowed
    u = torch.tensor([[0.5, 0.0], [float("nan"), 5.0]])
    new = filt.update(bel, z_bad, u, torch.tensor([True, False]), torch.Generator().manual_seed(2))
    for name in ("goals", "log_w", "zeta", "redraws"):
        assert torch.equal(getattr(new, name)[1], getattr(bel, name)[1]), name
    assert not torch.equal(new.goals[0], bel.goals[0])  # the random walk moved row 0


def test_beliefs_stay_normalized_through_walks_resampling_and_redraws(small_policy, data):
    for cfg in (FilterConfig(), FilterConfig(zeta_threshold=0.3, ess_fraction=0.9)):
        run = run_filter(
            small_policy, data.states, data.controls, data.state_mask, cfg, generator=3, record_beliefs=True
        )
        assert len(run.beliefs) == data.num_steps + 1
        for bel in run.beliefs:
            assert_close(lse(bel.log_w), 0.0, atol=2e-5)
            assert torch.isfinite(bel.log_w).all() and torch.isfinite(bel.goals).all()
            assert (bel.goals[..., 2] >= -math.pi).all() and (bel.goals[..., 2] < math.pi).all()
        assert_close(run.beta.sum(-1)[run.mask], 1.0, atol=1e-5)
        assert_close(run.gamma.sum(-1)[run.mask], 1.0, atol=1e-5)
    assert run.belief.redraws.sum() > 0  # the second configuration re-draws


# -- continuous controls ------------------------------------------------------------------
def test_control_grid_of_the_default_set(small_policy):
    w, a = control_grid(small_policy.controls)
    assert_close(w, [-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5])
    assert_close(a, [-1.0, -0.5, 0.0, 0.5, 1.0])
    with pytest.raises(ValueError, match="product grid"):
        control_grid(small_policy.controls.flip(0))


def test_bilinear_control_likelihood():
    w, a = torch.tensor([-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5]), torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0])
    g = torch.Generator().manual_seed(0)
    logp = torch.log_softmax(torch.randn(4, 3, 35, generator=g, dtype=torch.float64), -1)
    p = logp.exp()
    k = lambda i, j: i * 5 + j  # noqa: E731
    u = torch.tensor(
        [
            [0.5, -0.5],  # exactly control (4, 1)
            [0.75, -0.5],  # omega midpoint between bins 4 and 5
            [-1.25, 0.25],  # midpoint on both axes: bins (0..1) x (2..3)
            [1.5 + 5e-4, -1.0 - 5e-4],
        ],
        dtype=torch.float64,
    )  # clipped to (6, 0)
    ll = control_log_likelihood(logp, u, w, a, tolerance=1e-3).exp()
    assert_close(ll[0], p[0, :, k(4, 1)], atol=1e-15, rtol=0)
    assert_close(ll[1], 0.5 * (p[1, :, k(4, 1)] + p[1, :, k(5, 1)]), atol=1e-14)
    assert_close(ll[2], 0.25 * (p[2, :, k(0, 2)] + p[2, :, k(0, 3)] + p[2, :, k(1, 2)] + p[2, :, k(1, 3)]), atol=1e-14)
    assert_close(ll[3], p[3, :, k(6, 0)], atol=1e-14)
    # general point: weights from the fractional positions, summing to 1
    idx, wts = interpolation_weights(torch.tensor([[0.1, 0.8]], dtype=torch.float64), w, a)
    assert idx.tolist() == [[k(3, 3), k(3, 4), k(4, 3), k(4, 4)]]
    assert_close(wts, [[0.8 * 0.4, 0.8 * 0.6, 0.2 * 0.4, 0.2 * 0.6]], atol=1e-12)
    with pytest.raises(ValueError, match="turn rate .* outside the control bounds"):
        control_log_likelihood(logp, torch.tensor([[1.6, 0.0]] * 4, dtype=torch.float64), w, a)
    with pytest.raises(ValueError, match="acceleration"):
        control_log_likelihood(logp, torch.tensor([[0.0, -1.01]] * 4, dtype=torch.float64), w, a)


def test_exact_bin_control_equals_its_index(small_policy, data):
    a = run_filter(small_policy, data.states, data.controls, data.state_mask, FilterConfig(**STILL), generator=0)
    b = run_filter(small_policy, data.states, data.control_indices, data.state_mask, FilterConfig(**STILL), generator=0)
    assert_close(a.belief.log_w, b.belief.log_w, atol=1e-6, rtol=0)


# -- identification on synthetic data ----------------------------------------------------------
def test_concentrates_on_beta_10(small_policy):
    ds = make_dataset(16, seed=21, fixed=(10.0, 0.99), policy=small_policy)
    run = run_filter(small_policy, ds.states, ds.control_indices, ds.state_mask, FilterConfig(), generator=0)
    p10 = run.belief.beta_marginal()[:, 1]
    assert (p10 > 0.9).sum() >= 9, p10  # most of them
    assert p10.median() > 0.9


def test_concentrates_on_beta_01(small_policy):
    # with gamma = 0.9 among the hypotheses, beta = 10 with a far goal is nearly uniform too (the
    # discounted cost saturates), so beta is only identifiable for the random walker when gamma is known
    ds = make_dataset(16, seed=22, fixed=(0.1, 0.99), policy=small_policy, t_max=10.0)
    cfg = FilterConfig(gammas=(0.99,))
    run = run_filter(small_policy, ds.states, ds.control_indices, ds.state_mask, cfg, generator=0)
    p01 = run.belief.beta_marginal()[:, 0]
    assert (p01 > 0.9).sum() >= 14, p01
    # with both gammas it still leans to beta = 0.1
    run2 = run_filter(small_policy, ds.states, ds.control_indices, ds.state_mask, FilterConfig(), generator=0)
    p01_both = run2.belief.beta_marginal()[:, 0]
    assert (p01_both > 0.5).all() and p01_both.median() > 0.65, p01_both


# -- batching, masks, randomness -----------------------------------------------------------------
@pytest.mark.parametrize(
    "cfg", [FilterConfig(), FilterConfig(zeta_threshold=0.3, ess_fraction=0.9)], ids=["default", "redraws"]
)
def test_batch_equals_single_runs(small_policy, data, cfg):
    rng = TrajectoryRNG.from_seed(5, len(data))
    run = run_filter(small_policy, data.states, data.controls, data.lengths + 1, cfg, generator=rng)
    assert len(set(data.lengths.tolist())) > 1  # different lengths in the batch
    for b in range(len(data)):
        n = int(data.lengths[b]) + 1
        one = run_filter(
            small_policy,
            data.states[b : b + 1, :n],
            data.controls[b : b + 1, : n - 1],
            None,
            cfg,
            generator=TrajectoryRNG.from_seed(5, len(data)).index([b]),
        )
        assert_close(run.belief.goals[b], one.belief.goals[0], atol=1e-5, rtol=0)
        assert_close(run.belief.log_w[b], one.belief.log_w[0], atol=1e-4, rtol=0)
        assert run.belief.redraws[b] == one.belief.redraws[0]
        assert_close(run.beta[b, :n], one.beta[0], atol=1e-5)
        # after the end the record stays constant
        assert_close(run.beta[b, n:], run.beta[b, n - 1].expand(run.beta.shape[1] - n, -1), atol=0, rtol=0)
    if cfg.zeta_threshold < 0.5:
        assert run.belief.redraws.sum() > 0


def test_int_seed_means_per_trajectory_streams(small_policy, data):
    a = run_filter(small_policy, data.states, data.controls, data.state_mask, generator=9, record=False)
    b = run_filter(
        small_policy,
        data.states,
        data.controls,
        data.state_mask,
        generator=TrajectoryRNG.from_seed(9, len(data)),
        record=False,
    )
    c = run_filter(small_policy, data.states, data.controls, data.state_mask, generator=10, record=False)
    assert torch.equal(a.belief.goals, b.belief.goals)
    assert not torch.equal(a.belief.goals, c.belief.goals)
    assert a.beta is None


def test_bool_mask_and_lengths_agree_and_padding_may_be_nan(small_policy, data):
    states = data.states.clone()
    states[~data.state_mask] = float("nan")
    controls = data.controls.clone()
    controls[~data.mask] = float("nan")
    a = run_filter(small_policy, states, controls, data.state_mask, generator=4)
    b = run_filter(small_policy, data.states, data.controls, data.lengths + 1, generator=4)
    assert torch.equal(a.belief.log_w, b.belief.log_w) and torch.equal(a.belief.goals, b.belief.goals)
    assert torch.equal(a.mask, data.state_mask)


def test_torch_generator_is_reproducible(small_policy, data):
    runs = [
        run_filter(
            small_policy,
            data.states,
            data.control_indices,
            data.state_mask,
            generator=torch.Generator().manual_seed(s),
            record=False,
        )
        for s in (1, 1, 2)
    ]
    assert torch.equal(runs[0].belief.goals, runs[1].belief.goals)
    assert not torch.equal(runs[0].belief.goals, runs[2].belief.goals)


def test_trajectory_rng_streams():
    rng = TrajectoryRNG(torch.tensor([0, 1, 2**62, -5]))
    u = rng.rand((20000,), torch.float64)
    assert u.shape == (4, 20000) and (u > 0).all() and (u < 1).all()
    assert_close(u.mean(1), 0.5, atol=0.01)
    assert_close(u.var(1), 1 / 12, atol=0.003)
    n = rng.randn((20000,), torch.float64)
    assert_close(n.mean(1), 0.0, atol=0.03)
    assert_close(n.std(1), 1.0, atol=0.03)
    assert rng.counter == 2
    # a sub-batch reproduces its rows, draws differ between rows and between calls
    again = TrajectoryRNG(torch.tensor([0, 1, 2**62, -5]))
    first = again.rand((5,))
    sub = TrajectoryRNG(torch.tensor([2**62])).rand((5,))
    assert torch.equal(first[2], sub[0])
    assert not torch.equal(first[0], first[1])
    assert not torch.equal(first, again.rand((5,)))
    with pytest.raises(ValueError, match="seeds"):
        TrajectoryRNG(torch.zeros(2, 2, dtype=torch.int64))


def test_float64_run(policy64, data):
    d = data.to(torch.float64)
    run = run_filter(policy64, d.states, d.controls, d.state_mask, generator=0)
    assert run.belief.log_w.dtype == torch.float64 and run.mean_goal.dtype == torch.float64
    assert_close(lse(run.belief.log_w), 0.0, atol=1e-12)


# -- goal particles ----------------------------------------------------------------------
def test_redraw_set_geometry():
    z = torch.tensor([[1.0, -2.0, 0.5, 1.0]], dtype=torch.float64)
    S = redraw_set(z, radii=(1.0, 2.0, 4.0), bearings=8)
    assert S.shape == (1, 24, 3)
    d = S[0, :, :2] - z[0, :2]
    assert_close(d.norm(dim=-1), torch.tensor([1.0] * 8 + [2.0] * 8 + [4.0] * 8, dtype=torch.float64), atol=1e-12)
    bearing = torch.atan2(d[:, 1], d[:, 0])
    assert_close(wrap_angle(S[0, :, 2] - bearing), 0.0, atol=1e-12)  # headings point away from the person
    assert_close(S[0, 0], [1.0 + math.cos(0.5), -2.0 + math.sin(0.5), 0.5], atol=1e-12)  # straight ahead
    rel = wrap_angle(bearing - 0.5)
    assert_close(rel[8], math.pi / 8, atol=1e-12)  # the second ring is offset by half a step


def test_init_spreads_particles_around_the_person(small_policy):
    cfg = FilterConfig()
    filt = IntentFilter(small_policy, cfg)
    z = torch.tensor([[3.0, 4.0, 1.0, 0.5], [0.0, 0.0, -2.0, 1.0]])
    bel = filt.init(z, torch.Generator().manual_seed(0))
    assert bel.goals.shape == (2, 50, 3) and bel.log_w.shape == (2, 50, 2, 2)
    assert_close(bel.log_w, -math.log(200.0), atol=1e-6)
    r = (bel.goals[..., :2] - z[:, None, :2]).norm(dim=-1)
    assert (r > 1.0).all() and (r < 9.0).all()
    assert (r < 3).sum(1).min() >= 10 and (r > 7).sum(1).min() >= 10  # every ring is populated
    assert bel.zeta.tolist() == [0.0, 0.0] and bel.redraws.tolist() == [0, 0]


def test_no_api_for_the_true_goal(small_policy):
    for fn in (IntentFilter.init, IntentFilter.update, run_filter):
        names = set(inspect.signature(fn).parameters)
        assert not names & {"goal", "goals", "true_goal", "true_goals"}, names
    # the initial particles depend on the start only, never on where the person is going
    g = torch.Generator().manual_seed(0)
    starts, goals_a = random_scenarios(8, g)
    _, goals_b = random_scenarios(8, g)
    a = simulate(small_policy, starts, goals_a, 10.0, 0.99, t_max=1.0, generator=1)
    b = simulate(small_policy, starts, goals_b, 10.0, 0.99, t_max=1.0, generator=1)
    filt = IntentFilter(small_policy, FilterConfig())
    pa = filt.init(a.states[:, 0], torch.Generator().manual_seed(3)).goals
    pb = filt.init(b.states[:, 0], torch.Generator().manual_seed(3)).goals
    assert torch.equal(pa, pb)
    assert ((pa[..., :2] - goals_a[:, None, :2]).norm(dim=-1) > 1e-3).all()


def test_redraw_replaces_particles_and_resets_weights(small_policy):
    cfg = FilterConfig(
        walk_sigma=(0.0, 0.0, 0.0),
        zeta_threshold=0.0,
        zeta_smoothing=1.0,
        redraw_jitter=(0.0, 0.0, 0.0),
        ess_fraction=0.0,
        n_goals=30,
    )
    filt = IntentFilter(small_policy, cfg)
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0], [2.0, 1.0, 2.0, 0.5]])
    cands = torch.tensor([[5.0, 5.0, 0.0]]).expand(30, 3).clone()
    cands[:, 0] += torch.arange(30.0) * 0.1
    bel = filt.init(z, goal_candidates=cands)
    new = filt.update(bel, z, torch.tensor([0, 34]))  # extreme controls: zeta_t > 0
    S = redraw_set(z, cfg.redraw_radii, cfg.redraw_bearings)
    idx = (torch.arange(30) * 48) // 30
    assert_close(new.goals, S[:, idx], atol=1e-6)
    assert_close(new.log_w, -math.log(30 * 4.0), atol=1e-6)
    assert new.redraws.tolist() == [1, 1] and new.zeta.tolist() == [0.0, 0.0]
    # well-fitting synthetic people rarely trigger a re-draw with the default settings
    assert FilterConfig().zeta_threshold == 0.8


def test_walk_statistics(small_policy):
    cfg = FilterConfig(walk_sigma=(0.2, 0.1, 0.05), zeta_threshold=math.inf, ess_fraction=0.0)
    filt = IntentFilter(small_policy, cfg)
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float32)
    cands = torch.tensor([[3.0, 0.0, math.pi - 0.01]]).expand(4000, 3)
    bel = filt.init(z, goal_candidates=cands)
    new = filt.update(bel, z, torch.tensor([17]), generator=torch.Generator().manual_seed(0))
    d = new.goals[0] - bel.goals[0]
    assert_close(d[:, 0].std(), 0.2, rtol=0.05)
    assert_close(d[:, 1].std(), 0.1, rtol=0.05)
    assert_close(wrap_angle(d[:, 2]).std(), 0.05, rtol=0.05)
    assert (new.goals[0, :, 2] < math.pi).all() and (new.goals[0, :, 2] < 0).any()  # wrapped across pi
    assert_close(new.log_w, filt.update(bel, z, torch.tensor([17]), generator=1).log_w, atol=0, rtol=0)


# -- resampling -----------------------------------------------------------------------------
def test_systematic_resampling_counts():
    w = torch.tensor([0.5, 0.25, 0.125, 0.0625, 0.0625 - 1e-3, 1e-3, 0.0, 0.0], dtype=torch.float64)
    G = w.numel()
    n = 4000
    u = torch.rand(n, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    idx = systematic_resample(torch.log(w).expand(n, G), u)
    counts = torch.nn.functional.one_hot(idx, G).sum(1).double()  # (n, G)
    assert (counts >= torch.floor(G * w) - 1e-9).all() and (counts <= torch.ceil(G * w) + 1e-9).all()
    assert_close(counts.mean(0), G * w, atol=0.03)
    assert (counts[:, 6:] == 0).all()
    assert_close(effective_sample_size(torch.full((1, 10), -math.log(10))), [10.0], atol=1e-5)


def test_resample_belief_keeps_conditionals_and_marginals_in_expectation():
    g = torch.Generator().manual_seed(1)
    G = 6
    log_w = torch.randn(1, G, 2, 2, generator=g, dtype=torch.float64) * 2
    log_w = log_w - torch.logsumexp(log_w, dim=(1, 2, 3), keepdim=True)
    n = 3000
    bel = Belief(
        goals=torch.randn(1, G, 3, generator=g, dtype=torch.float64).expand(n, G, 3),
        log_w=log_w.expand(n, G, 2, 2),
        betas=torch.tensor([0.1, 10.0], dtype=torch.float64),
        gammas=torch.tensor([0.9, 0.99], dtype=torch.float64),
        zeta=torch.zeros(n, dtype=torch.float64),
        redraws=torch.zeros(n, dtype=torch.int64),
    )
    u = torch.rand(n, generator=g, dtype=torch.float64)
    res = resample_belief(bel, u)
    assert_close(res.goal_marginal(), 1.0 / G, atol=1e-12)
    cond_old = log_w[0] - torch.logsumexp(log_w[0], dim=(1, 2), keepdim=True)  # (G, 2, 2)
    src = systematic_resample(torch.logsumexp(log_w, dim=(2, 3)).expand(n, G), u)
    assert torch.equal(res.goals, bel.goals[0][src])
    assert_close(res.log_w + math.log(G), cond_old[src], atol=1e-12)
    assert_close(res.beta_marginal().mean(0), bel.beta_marginal()[0], atol=0.01)
    assert_close(res.gamma_marginal().mean(0), bel.gamma_marginal()[0], atol=0.01)


def _goal_marginal_with_ess(G, ess):
    """``(G,)`` goal marginal ``(p, q, ..., q)`` whose ESS ``1 / sum m^2`` is ``ess`` (in ``(1, G)``)."""
    # p^2 + (1 - p)^2 / (G - 1) = 1 / ess, the root with p > 1 / G
    a, b, c = G / (G - 1), -2.0 / (G - 1), 1.0 / (G - 1) - 1.0 / ess
    p = (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)
    m = torch.full((G,), (1.0 - p) / (G - 1), dtype=torch.float64)
    m[0] = p
    assert abs(1.0 / float((m**2).sum()) - ess) < 1e-9 * ess
    return m


def test_resampling_trigger_at_the_ess_threshold(policy64):
    """Beliefs whose goal marginal has an ESS just below and just above ``ess_fraction * G`` (an
    uninformative step, beta = 0, keeps the weights): below, the goal index is resampled (the goal
    marginal becomes uniform, each particle carries its source's goal and conditional over
    (beta, gamma), the counter goes up); above, the belief is left as it was."""
    G, frac = 8, 0.5
    cfg = FilterConfig(walk_sigma=(0.0, 0.0, 0.0), zeta_threshold=math.inf, ess_fraction=frac, betas=(0.0, 0.0))
    filt = IntentFilter(policy64, cfg)
    z = torch.tensor([[0.0, 0.0, 0.3, 1.0], [1.0, -1.0, 2.0, 0.5]], dtype=torch.float64)
    gen = torch.Generator().manual_seed(4)
    cands = torch.randn(2, G, 3, generator=gen, dtype=torch.float64) * 3  # distinct goals
    bel = filt.init(z, goal_candidates=cands)
    cond = torch.log_softmax(torch.randn(2, G, 4, generator=gen, dtype=torch.float64) * 2, -1).reshape(2, G, 2, 2)
    target = frac * G
    marg = torch.stack(
        [_goal_marginal_with_ess(G, target * (1 - 1e-6)), _goal_marginal_with_ess(G, target * (1 + 1e-6))]
    )
    marg = marg[:, torch.randperm(G, generator=gen)]  # the heavy particle anywhere
    bel.log_w = marg.log()[..., None, None] + cond
    assert_close(
        effective_sample_size(torch.logsumexp(bel.log_w, dim=(2, 3))),
        [target * (1 - 1e-6), target * (1 + 1e-6)],
        rtol=1e-10,
        atol=0,
    )
    for seed in range(3):
        new = filt.update(bel, z, torch.tensor([3, 30]), generator=torch.Generator().manual_seed(seed))
        # below the threshold: resampled
        assert new.resamples.tolist() == [1, 0]
        assert_close(new.goal_marginal()[0], torch.full((G,), 1.0 / G, dtype=torch.float64), atol=1e-12, rtol=0)
        src = (new.goals[0, :, None, :] - bel.goals[0, None, :, :]).abs().sum(-1).argmin(-1)  # (G,) sources
        assert torch.equal(new.goals[0], bel.goals[0, src])
        new_cond = new.log_w[0] - torch.logsumexp(new.log_w[0], dim=(1, 2), keepdim=True)
        assert_close(new_cond, cond[0, src], atol=1e-12, rtol=0)
        counts = torch.bincount(src, minlength=G).double()  # systematic: floor or ceil of G m
        assert bool(((counts >= torch.floor(G * marg[0])) & (counts <= torch.ceil(G * marg[0]))).all())
        # above it: untouched
        assert torch.equal(new.goals[1], bel.goals[1])
        assert_close(new.log_w[1], bel.log_w[1], atol=1e-12, rtol=0)


def test_a_run_reports_its_resamplings(small_policy, data):
    """``FilterRun.resamples`` counts the resamplings per trajectory: it rises by one exactly at the
    steps after which the goal marginal is uniform without a re-draw (a resampling makes it so,
    and otherwise the posterior is uneven), and the belief carries the final count."""
    run = run_filter(
        small_policy, data.states, data.controls, data.state_mask, FilterConfig(), generator=3, record_beliefs=True
    )
    B, T = data.states.shape[:2]
    assert run.resamples.shape == (B, T) and run.resamples.dtype == torch.int64
    assert torch.equal(run.resamples[:, -1], run.belief.resamples)
    step = run.resamples.diff(dim=1)  # (B, T - 1)
    assert bool(((step == 0) | (step == 1)).all())
    assert int(run.resamples[:, -1].sum()) > 0, "the default filter resamples on these tracks"
    redrawn = run.redraws.diff(dim=1) > 0
    for t in range(1, T):
        m = run.beliefs[t].goal_marginal()
        G = m.shape[1]
        uniform = (m - 1.0 / G).abs().amax(-1) < 1e-5
        live = run.mask[:, t] & ~redrawn[:, t - 1]
        assert torch.equal((step[:, t - 1] == 1)[live], uniform[live]), t
    assert bool((step[~run.mask[:, 1:]] == 0).all())  # nothing is counted after a track's end


# -- bad input -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "change,match",
    [
        ("nan_state", "NaN"),
        ("state_dim", "states must be"),
        ("control_len", "controls must be"),
        ("control_batch", "batch size"),
        ("control_bounds", "outside the control bounds"),
        ("bad_index", "outside \\[0, 35\\)"),
        ("mask_shape", "mask must be"),
        ("zero_length", "lengths"),
    ],
)
def test_bad_run_input_raises(small_policy, data, change, match):
    states, controls, mask = data.states.clone(), data.controls.clone(), data.state_mask
    if change == "nan_state":
        states[1, 2, 0] = float("nan")
    elif change == "state_dim":
        states = states[..., :3]
    elif change == "control_len":
        controls = controls[:, :-1]
    elif change == "control_batch":
        controls = torch.cat([controls, controls[:1]])
    elif change == "control_bounds":
        controls[0, 1, 0] = 2.0
    elif change == "bad_index":
        controls = data.control_indices.clone()
        controls[0, 0] = 35
    elif change == "mask_shape":
        mask = mask[:, :-1]
    elif change == "zero_length":
        mask = torch.zeros(len(data), dtype=torch.int64)
    with pytest.raises(ValueError, match=match):
        run_filter(small_policy, states, controls, mask)


def test_bad_update_input_raises(small_policy):
    filt = IntentFilter(small_policy, FilterConfig())
    z = torch.zeros(2, 4)
    bel = filt.init(z, 0)
    with pytest.raises(ValueError, match="batch size"):
        filt.update(bel, torch.zeros(3, 4), torch.tensor([0, 1, 2]))
    with pytest.raises(ValueError, match="control indices"):
        filt.update(bel, z, torch.tensor([0, 1, 2]))
    with pytest.raises(ValueError, match="mask"):
        filt.update(bel, z, torch.tensor([0, 1]), mask=torch.tensor([1, 0]))
    with pytest.raises(ValueError, match="TrajectoryRNG"):
        filt.update(bel, z, torch.tensor([0, 1]), generator=TrajectoryRNG.from_seed(0, 3))
    with pytest.raises(ValueError, match="goal_candidates"):
        filt.init(z, goal_candidates=torch.zeros(3, 2, 3))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(n_goals=0), "n_goals"),
        (dict(betas=(-1.0,)), "betas"),
        (dict(gammas=(0.0,)), "gammas"),
        (dict(beta_prior=(1.0,)), "beta_prior"),
        (dict(walk_sigma=(0.1, 0.1)), "walk_sigma"),
        (dict(zeta_smoothing=0.0), "zeta_smoothing"),
        (dict(ess_fraction=1.5), "ess_fraction"),
        (dict(redraw_radii=()), "redraw_radii"),
    ],
)
def test_bad_config_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FilterConfig(**kwargs)


def test_trajectory_rng_is_splitmix64():
    """Known answers: SplitMix64's first output for seed 1234567 (the reference implementation's
    6457827717110365317), and the tensor mixer against the Python-int one on edge values."""
    from navintent_torch.inference.rng import _GOLDEN, _mix64, _mix64_int, _signed64

    assert _mix64_int(1234567 + _GOLDEN) == 6457827717110365317
    xs = [0, 1, -1, 2**62, 2**63 - 1, -(2**63), 123456789123, -987654321]
    assert _mix64(torch.tensor(xs, dtype=torch.int64)).tolist() == [_signed64(_mix64_int(x)) for x in xs]
    # the element stream of a draw is SplitMix64's sequence from the draw's key
    rng = TrajectoryRNG(torch.tensor([42]))
    bits = rng._bits(3, torch.device("cpu"))[0].tolist()
    key = _mix64_int(42 ^ _mix64_int(0 * _GOLDEN + 0x632BE59BD9B4E019))
    assert bits == [_signed64(_mix64_int(key + (i + 1) * _GOLDEN)) for i in range(3)]
    # skip() advances the counter like a draw
    a, b = TrajectoryRNG(torch.tensor([3, 4])), TrajectoryRNG(torch.tensor([3, 4]))
    a.rand((2,))
    b.skip()
    assert torch.equal(a.rand((4,)), b.rand((4,)))


def test_trajectory_rng_normals_pass_a_ks_test():
    from scipy import stats

    z = TrajectoryRNG.from_seed(11, 2).randn((20001,), torch.float64)
    assert z.shape == (2, 20001)
    for row in z:
        assert stats.kstest(row.numpy(), "norm").pvalue > 1e-3
    u = TrajectoryRNG.from_seed(12, 1).rand((20001,), torch.float32)
    assert stats.kstest(u[0].double().numpy(), "uniform").pvalue > 1e-3 and float(u.max()) < 1.0


def test_trajectory_rng_edge_cases():
    assert TrajectoryRNG(torch.zeros(0, dtype=torch.int64)).rand((3,)).shape == (0, 3)
    u = TrajectoryRNG.from_seed(1, 4).rand((5000,), torch.float16)
    assert (u > 0).all() and (u < 1).all()


# -- bad input: empty batches and settings ---------------------------------------------------------------------
def test_an_empty_batch_runs_and_returns_empty_results(small_policy):
    run = run_filter(
        small_policy, torch.zeros(0, 6, 4), torch.zeros(0, 5, 2), config=FilterConfig(n_goals=8), generator=0
    )
    assert run.belief.goals.shape == (0, 8, 3) and run.beta.shape == (0, 6, 2) and run.mask.shape == (0, 6)
    flt = IntentFilter(small_policy, FilterConfig(n_goals=8))
    b = flt.init(torch.zeros(0, 4))
    assert flt.update(b, torch.zeros(0, 4), torch.zeros(0, 2)).log_w.shape == (0, 8, 2, 2)


@pytest.mark.parametrize("kw", [dict(n_goals=2.5), dict(n_goals=0), dict(n_goals=True), dict(redraw_bearings=1.5)])
def test_filter_config_refuses_non_integer_counts(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        FilterConfig(**kw)
