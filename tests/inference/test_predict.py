import copy
import math

import numpy as np
import pytest
import torch

from navintent_torch.inference.belief import Belief
from navintent_torch.inference.predict import BF_MAX_STEPS, SequencePrediction, occupancy_grid, predict_bf, predict_pf
from navintent_torch.inference.predictions import ParticlePrediction
from navintent_torch.model.dynamics import step
from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.model.ttr import SMALL_SETTINGS, load_or_build
from navintent_torch.model.value import QFunction
from navintent_torch.testing import assert_close

U = 35


@pytest.fixture(scope="module")
def policy():
    return BoltzmannPolicy(QFunction(load_or_build(SMALL_SETTINGS, progress=False)))


def make_belief(B, G, betas=(0.1, 10.0), gammas=(0.9, 0.99), seed=0, dtype=torch.float32, zero=None):
    """Goals 2-4 m away in random directions, random normalized joint weights.

    ``zero``: optional (B, G) bool mask of goals given probability 0.
    """
    g = torch.Generator().manual_seed(seed)
    r = 2.0 + 2.0 * torch.rand(B, G, generator=g, dtype=torch.float64)
    phi = (2 * torch.rand(B, G, generator=g, dtype=torch.float64) - 1) * math.pi
    th = (2 * torch.rand(B, G, generator=g, dtype=torch.float64) - 1) * math.pi
    goals = torch.stack([r * torch.cos(phi), r * torch.sin(phi), th], -1)
    log_w = torch.randn(B, G, len(betas), len(gammas), generator=g, dtype=torch.float64)
    if zero is not None:
        log_w = log_w.masked_fill(zero[..., None, None], -math.inf)
    log_w = log_w - torch.logsumexp(log_w.reshape(B, -1), -1)[:, None, None, None]
    return Belief(
        goals=goals.to(dtype),
        log_w=log_w.to(dtype),
        betas=torch.tensor(betas, dtype=dtype),
        gammas=torch.tensor(gammas, dtype=dtype),
        zeta=torch.zeros(B, dtype=dtype),
        redraws=torch.zeros(B, dtype=torch.int64),
    )


def make_states(B, dtype=torch.float32, seed=1):
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(B, 2, generator=g, dtype=torch.float64) - 0.5
    th = 0.3 + 0.4 * (torch.rand(B, 1, generator=g, dtype=torch.float64) - 0.5)
    v = 0.6 + torch.rand(B, 1, generator=g, dtype=torch.float64)
    return torch.cat([xy, th, v], -1).to(dtype)


def mixture_prob(policy, z, belief, b, u):
    """Σ_h w_h P(u | z; h) for trajectory b, by direct per-hypothesis policy calls (no grid helper)."""
    total = 0.0
    G, Nb, Ng = belief.log_w.shape[1:]
    for gi in range(G):
        for bi in range(Nb):
            for ci in range(Ng):
                w = float(belief.log_w[b, gi, bi, ci].exp())
                if w == 0.0:
                    continue
                lp = policy(z, belief.goals[b, gi], float(belief.betas[bi]), float(belief.gammas[ci]))
                total = total + w * lp[..., u].exp()
    return total


# ---------------------------------------------------------------------------
# brute force
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 2, 3])
def test_bf_weights_sum_to_one_and_shapes(policy, k):
    B, G = 2, 3 if k == 3 else 6
    pred = predict_bf(policy, make_states(B), make_belief(B, G), k)
    assert isinstance(pred, SequencePrediction) and isinstance(pred, ParticlePrediction)
    assert pred.states.shape == (B, U**k, 4) and pred.log_w.shape == (B, U**k)
    assert pred.sequences.shape == (B, U**k, k)
    assert_close(pred.log_w.exp().sum(1), torch.ones(B), atol=2e-6)  # not renormalized when exact
    # sequence m has base-35 digits (u_1, ..., u_k)
    digits = torch.stack([(torch.arange(U**k) // U ** (k - 1 - j)) % U for j in range(k)], -1)
    assert torch.equal(pred.sequences[0], digits) and torch.equal(pred.sequences[1], digits)


def test_bf_one_step_matches_hand_computation(policy):
    B, G = 2, 4
    states, belief = make_states(B), make_belief(B, G, seed=3)
    pred = predict_bf(policy, states, belief, 1)
    controls = policy.controls
    for b in range(B):
        p = mixture_prob(policy, states[b], belief, b, slice(None))  # (35,)
        assert_close(pred.log_w[b].exp(), p, atol=1e-6, rtol=1e-5)
        assert_close(pred.states[b], step(states[b].expand(U, 4), controls, policy.q.h), atol=1e-6)


@pytest.mark.parametrize("k", [2, 3])
def test_bf_multi_step_matches_per_sequence_products(policy, k):
    """P(u_1..u_k) = Σ_h w_h Π_t P(u_t | z_{t-1}; h), recomputed sequence by sequence."""
    B, G = 2, 3
    states, belief = make_states(B, seed=5), make_belief(B, G, seed=6)
    pred = predict_bf(policy, states, belief, k)
    gen = torch.Generator().manual_seed(0)
    picks = torch.randint(0, U**k, (4,), generator=gen).tolist()
    # also the most likely sequence, so that a sizeable weight is checked
    picks.append(int(pred.log_w[0].argmax()))
    Gs, Nb, Ng = belief.log_w.shape[1:]
    for b in range(B):
        for m in picks:
            seq = [(m // U ** (k - 1 - j)) % U for j in range(k)]
            total = 0.0
            for gi in range(Gs):
                for bi in range(Nb):
                    for ci in range(Ng):
                        z, lp = states[b], float(belief.log_w[b, gi, bi, ci])
                        for u in seq:
                            lp = lp + float(
                                policy(z, belief.goals[b, gi], float(belief.betas[bi]), float(belief.gammas[ci]))[u]
                            )
                            z = step(z, policy.controls[u], policy.q.h)
                        total += math.exp(lp)
            assert_close(pred.log_w[b, m].exp(), total, rtol=1e-4, atol=1e-12)
            assert_close(pred.states[b, m], z, atol=1e-5)
            assert pred.sequences[b, m].tolist() == seq


def test_bf_batched_equals_one_at_a_time_and_chunking_is_invisible(policy):
    B, G = 3, 5
    states, belief = make_states(B, seed=7), make_belief(B, G, seed=8)
    full = predict_bf(policy, states, belief, 2)
    chunked = predict_bf(policy, states, belief, 2, chunk_size=7)
    assert_close(chunked.log_w, full.log_w, atol=1e-6)
    assert_close(chunked.states, full.states, atol=0.0, rtol=0.0)
    for b in range(B):
        one = predict_bf(policy, states[b : b + 1], belief.index(slice(b, b + 1)), 2)
        assert_close(one.log_w, full.log_w[b : b + 1], atol=1e-6)
        assert_close(one.states, full.states[b : b + 1], atol=1e-6)


def test_bf_all_steps_are_the_tree_levels(policy):
    B, G = 2, 4
    states, belief = make_states(B), make_belief(B, G)
    levels = predict_bf(policy, states, belief, 2, return_all_steps=True)
    assert sorted(levels) == [1, 2]
    one = predict_bf(policy, states, belief, 1)
    assert_close(levels[1].log_w, one.log_w, atol=1e-6)
    # the level-2 weights marginalize to the level-1 weights
    assert_close(torch.logsumexp(levels[2].log_w.reshape(B, U, U), -1), one.log_w, atol=1e-5)
    assert list(predict_bf(policy, states, belief, [2])) == [2]


@pytest.mark.parametrize("prune", [1e-3, 1.5e-2])
def test_bf_pruning_keeps_exactly_the_likely_sequences(policy, prune):
    """Pruning prefixes is exact: a prefix's probability bounds its extensions'."""
    B, G = 2, 4
    states, belief = make_states(B, seed=9), make_belief(B, G, betas=(10.0, 50.0), seed=10)
    exact = predict_bf(policy, states, belief, 2, return_all_steps=True)
    pruned = predict_bf(policy, states, belief, 2, prune=prune, return_all_steps=True)
    n_level1 = []
    for k in (1, 2):
        assert_close(pruned[k].log_w.exp().sum(1), torch.ones(B), atol=1e-5)
        for b in range(B):
            keep = pruned[k].log_w[b] > -math.inf
            ids = pruned[k].sequences[b][keep]
            m = ids[:, 0] * U + ids[:, 1] if k == 2 else ids[:, 0]
            expected = (exact[k].log_w[b] >= math.log(prune)).nonzero().squeeze(-1)
            assert torch.equal(m, expected)  # same set, in the original order
            if k == 1:
                n_level1.append(m.numel())
            else:
                assert 0 < m.numel() < U**2
            p_exact = exact[k].log_w[b, m].exp()
            assert_close(pruned[k].log_w[b][keep].exp(), p_exact / p_exact.sum(), rtol=1e-4)
            assert_close(pruned[k].states[b][keep], exact[k].states[b, m], atol=0.0, rtol=0.0)
    if prune > 1e-2:
        assert min(n_level1) < U  # the first level was pruned too


def test_bf_float64_follows_input_dtype(policy):
    pred = predict_bf(policy, make_states(1, torch.float64), make_belief(1, 3, dtype=torch.float64), 2)
    assert pred.states.dtype == torch.float64 and pred.log_w.dtype == torch.float64
    assert abs(float(pred.log_w.exp().sum()) - 1.0) < 1e-6


# ---------------------------------------------------------------------------
# particle forecast
# ---------------------------------------------------------------------------


def _moments(states, log_w):
    """Linear mean (B, 4) and covariance (B, 4, 4) of weighted states, plus SE helpers."""
    w = log_w.exp()
    mean = torch.einsum("bm,bmi->bi", w, states)
    d = states - mean[:, None]
    cov = torch.einsum("bm,bmi,bmj->bij", w, d, d)
    fourth = torch.einsum("bm,bmi,bmj->bij", w, d * d, d * d)  # E[d_i^2 d_j^2]
    return mean, cov, fourth


@pytest.mark.parametrize("k", [1, 2])
def test_pf_mean_and_covariance_converge_to_bf(policy, k):
    B, G = 2, 3
    dtype = torch.float64
    states, belief = make_states(B, dtype), make_belief(B, G, seed=11, dtype=dtype)
    bf = predict_bf(policy, states, belief, k)
    mean_bf, cov_bf, fourth = _moments(bf.states, bf.log_w)
    var = torch.diagonal(cov_bf, dim1=-2, dim2=-1)  # (B, 4)
    random = var > 1e-12  # x, y after one step are deterministic
    rel_err = {}
    for M in (200, 20000):
        pf = predict_pf(
            policy, states, belief, k, n_particles=M, generator=torch.Generator().manual_seed(M), return_all_steps=False
        )
        assert pf.states.shape == (B, M, 4)
        assert_close(pf.log_w, torch.full((B, M), -math.log(M), dtype=dtype))
        mean_pf, cov_pf, _ = _moments(pf.states, pf.log_w)
        # deterministic components agree exactly, random ones within a few standard errors
        assert_close(mean_pf[~random], mean_bf[~random], atol=1e-6)  # BF weights sum to 1 up to float32
        z_mean = (mean_pf - mean_bf)[random] / (var[random] / M).sqrt()
        var_prod = fourth - cov_bf**2  # variance of d_i d_j
        both = random[:, :, None] & random[:, None, :]
        z_cov = (cov_pf - cov_bf)[both] / (var_prod[both] / M).sqrt()
        assert z_mean.abs().max() < 5.0, (M, z_mean)
        assert z_cov.abs().max() < 5.0, (M, z_cov)
        rel_err[M] = torch.cat([z_mean, z_cov]).pow(2).mean().sqrt() / math.sqrt(M)
    # the error shrinks like 1/sqrt(M): expected ratio 0.1
    assert rel_err[20000] < 0.3 * rel_err[200], rel_err
    # the mean and covariance of the containers agree with the linear moments (k=2: x-y not degenerate)
    if k == 2:
        assert_close(bf.mean_xy(), mean_bf[:, :2])
        assert_close(bf.cov_xy(), cov_bf[:, :2, :2])


@pytest.mark.parametrize(
    "cells",
    [
        [[0.05, 0.1], [0.8, 0.05]],  # beta (0.1, 100) x gamma (0.9, 0.99)
        [[0.05, 0.1], [0.05, 0.05], [0.7, 0.05]],  # beta (0.1, 3, 100) x gamma (0.9, 0.99)
    ],
)
def test_pf_one_step_controls_follow_the_exact_mixture(policy, cells):
    """The PF's one-step control histogram against BF's exact probabilities (a chi-square test),
    for well-separated hypotheses (beta = 0.1, near uniform, against beta = 100, near greedy; goals
    1.5-2.5 m ahead) with uneven joint weights: a hypothesis decoded with beta and gamma mixed up,
    or with the wrong goal, draws its controls from another policy."""
    from scipy import stats

    betas = (0.1, 3.0, 100.0) if len(cells) == 3 else (0.1, 100.0)
    B, G, M = 2, 3, 20000
    states = torch.tensor([[0.0, 0.0, 0.3, 1.0], [1.0, -0.5, -2.0, 0.8]])
    g = torch.Generator().manual_seed(21)
    r = 1.5 + torch.rand(B, G, generator=g)
    phi = states[:, 2:3] + (torch.rand(B, G, generator=g) - 0.5) * 2.5
    goals = torch.stack(
        [
            states[:, :1] + r * torch.cos(phi),
            states[:, 1:2] + r * torch.sin(phi),
            (torch.rand(B, G, generator=g) - 0.5) * 6,
        ],
        -1,
    )
    # (beta, gamma) cells of uneven weight, most on (beta = 100, gamma = 0.9); goals weighted 0.5 / 0.3 / 0.2
    w = torch.tensor([0.5, 0.3, 0.2])[:, None, None] * torch.tensor(cells)[None] / torch.tensor(cells).sum()
    log_w = w.log().expand(B, G, len(betas), 2).contiguous()

    def belief_with(lw):
        return Belief(
            goals=goals,
            log_w=lw,
            betas=torch.tensor(betas),
            gammas=torch.tensor([0.9, 0.99]),
            zeta=torch.zeros(B),
            redraws=torch.zeros(B, dtype=torch.int64),
        )

    belief = belief_with(log_w)
    bf = predict_bf(policy, states, belief, 1)
    p = bf.log_w.exp().double()  # (B, 35) exact control probabilities
    # the test has power: the same weights on the (beta, gamma) cells in reverse order differ clearly
    rev = predict_bf(policy, states, belief_with(log_w.reshape(B, G, -1).flip(-1).reshape(log_w.shape)), 1)
    assert bool((0.5 * (rev.log_w.exp().double() - p).abs().sum(-1) > 0.1).all())
    pf = predict_pf(
        policy, states, belief, 1, n_particles=M, generator=torch.Generator().manual_seed(3), return_all_steps=False
    )
    for b in range(B):
        # the control of each particle: the BF successor it landed on (the 35 successors are distinct)
        dist = (pf.states[b][:, None, :] - bf.states[b][None, :, :]).abs().sum(-1)  # (M, 35)
        assert float(dist.min(-1).values.max()) < 1e-5
        counts = torch.bincount(dist.argmin(-1), minlength=U).double()
        expect = M * p[b]
        big = expect >= 5.0  # pool the rare controls (if any) into one cell
        obs, exp_ = counts[big], expect[big]
        if not bool(big.all()):
            obs, exp_ = (
                torch.cat([obs, counts[~big].sum().reshape(1)]),
                torch.cat([exp_, expect[~big].sum().reshape(1)]),
            )
        chi2 = float(((obs - exp_) ** 2 / exp_).sum())
        pval = float(stats.chi2.sf(chi2, obs.numel() - 1))
        assert pval > 1e-4, (b, chi2, obs.numel() - 1)


def test_pf_large_beta_follows_argmax(policy):
    """One hypothesis with beta huge: every particle takes the greedy control at every step."""
    B, k, beta = 2, 4, 1e6
    states = make_states(B, seed=12)
    belief = make_belief(B, 1, betas=(beta,), gammas=(0.99,), seed=13)
    pf = predict_pf(policy, states, belief, k, n_particles=50, generator=0)
    for b in range(B):
        z = states[b]
        for t in range(1, k + 1):
            q = policy.q(z, belief.goals[b, 0], 0.99)
            top2 = q.topk(2).values
            assert beta * float(top2[0] - top2[1]) > 40.0  # the arg-max is unambiguous in float32
            z = step(z, policy.controls[q.argmax()], policy.q.h)
            assert_close(pf[t].states[b], z.expand(50, 4), atol=1e-6)
    # with beta small, the particles spread out (the test above could not pass by accident)
    soft = make_belief(B, 1, betas=(0.1,), gammas=(0.99,), seed=13)
    pf_soft = predict_pf(policy, states, soft, k, n_particles=50, generator=0)
    assert pf_soft[k].states[0].std(0)[2] > 0.05


def test_pf_reproducible_with_seeded_generator(policy):
    B, G = 2, 4
    states, belief = make_states(B), make_belief(B, G)
    a = predict_pf(policy, states, belief, 3, n_particles=64, generator=torch.Generator().manual_seed(5))
    b = predict_pf(policy, states, belief, 3, n_particles=64, generator=torch.Generator().manual_seed(5))
    c = predict_pf(policy, states, belief, 3, n_particles=64, generator=torch.Generator().manual_seed(6))
    d = predict_pf(policy, states, belief, 3, n_particles=64, generator=5)  # an int seed
    for t in (1, 2, 3):
        assert torch.equal(a[t].states, b[t].states) and torch.equal(a[t].states, d[t].states)
    assert not torch.equal(a[3].states, c[3].states)
    torch.manual_seed(2)
    e = predict_pf(policy, states, belief, 2, n_particles=64)
    torch.manual_seed(2)
    f = predict_pf(policy, states, belief, 2, n_particles=64)
    assert torch.equal(e[2].states, f[2].states)


def test_pf_batched_equals_one_at_a_time_with_the_same_stream(policy):
    B, G, M = 3, 4, 40
    states, belief = make_states(B, seed=14), make_belief(B, G, seed=15)
    full = predict_pf(policy, states, belief, 3, n_particles=M, generator=torch.Generator().manual_seed(9))
    gen = torch.Generator().manual_seed(9)
    for b in range(B):
        one = predict_pf(policy, states[b : b + 1], belief.index(slice(b, b + 1)), 3, n_particles=M, generator=gen)
        for t in (1, 2, 3):
            assert_close(one[t].states, full[t].states[b : b + 1], atol=1e-5)


def test_pf_never_draws_zero_weight_hypotheses(policy):
    """Goals of probability 0 change nothing: same particles as the belief without them."""
    B, G, M = 2, 5, 100
    zero = torch.zeros(B, G, dtype=torch.bool)
    zero[:, 1] = True
    zero[:, 4] = True  # also the last one (the end of the CDF)
    full = make_belief(B, G, seed=16, zero=zero)
    keep = [0, 2, 3]
    small = Belief(
        goals=full.goals[:, keep],
        log_w=full.log_w[:, keep],
        betas=full.betas,
        gammas=full.gammas,
        zeta=full.zeta,
        redraws=full.redraws,
    )
    states = make_states(B)
    a = predict_pf(policy, states, full, 2, n_particles=M, generator=3)
    b = predict_pf(policy, states, small, 2, n_particles=M, generator=3)
    assert_close(a[2].states, b[2].states, atol=1e-6)


def test_pf_return_forms(policy):
    B, G = 1, 3
    states, belief = make_states(B), make_belief(B, G)
    single = predict_pf(policy, states, belief, 2, n_particles=10, generator=1, return_all_steps=False)
    assert isinstance(single, ParticlePrediction)
    every = predict_pf(policy, states, belief, 3, n_particles=10, generator=1)
    assert sorted(every) == [1, 2, 3]
    some = predict_pf(policy, states, belief, [3, 1], n_particles=10, generator=1, return_all_steps=False)
    assert sorted(some) == [1, 3]
    # the same noise serves every horizon, so listed steps equal the all-steps run
    assert torch.equal(some[1].states, every[1].states) and torch.equal(some[3].states, every[3].states)


def test_pf_float64_follows_input_dtype(policy):
    pred = predict_pf(
        policy,
        make_states(2, torch.float64),
        make_belief(2, 3, dtype=torch.float64),
        1,
        n_particles=8,
        generator=0,
        return_all_steps=False,
    )
    assert pred.states.dtype == torch.float64 and pred.log_w.dtype == torch.float64


# ---------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------


def test_bad_inputs_raise(policy):
    B, G = 2, 3
    states, belief = make_states(B), make_belief(B, G)
    with pytest.raises(ValueError, match="k <= 3"):
        predict_bf(policy, states, belief, BF_MAX_STEPS + 1)
    with pytest.raises(ValueError, match="k <= 3"):
        predict_bf(policy, states, belief, [1, 4])
    for bad_k in (0, -1, 1.5, [], True):
        with pytest.raises(ValueError, match="k_steps"):
            predict_pf(policy, states, belief, bad_k)
    with pytest.raises(ValueError, match="prune"):
        predict_bf(policy, states, belief, 1, prune=1.0)
    with pytest.raises(ValueError, match="n_particles"):
        predict_pf(policy, states, belief, 1, n_particles=0)
    with pytest.raises(ValueError, match=r"\(B, 4\)"):
        predict_pf(policy, states[0], belief, 1)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        predict_bf(policy, states[:, :3], belief, 1)
    nan_states = states.clone()
    nan_states[1, 2] = float("nan")
    for fn in (predict_pf, predict_bf):
        with pytest.raises(ValueError, match="NaN"):
            fn(policy, nan_states, belief, 1)
    with pytest.raises(ValueError, match="trajectories"):
        predict_bf(policy, states, belief.index(slice(0, 1)), 1)
    nan_belief = belief.clone()
    nan_belief.log_w[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        predict_pf(policy, states, nan_belief, 1)
    unnormalized = belief.clone()
    unnormalized.log_w += 0.5
    with pytest.raises(ValueError, match="not normalized"):
        predict_bf(policy, states, unnormalized, 1)
    with pytest.raises(TypeError, match="generator"):
        predict_pf(policy, states, belief, 1, generator="seed")


# ---------------------------------------------------------------------------
# occupancy grid
# ---------------------------------------------------------------------------


def _random_prediction(B, M, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    states = torch.randn(B, M, 4, generator=g, dtype=dtype)
    log_w = torch.log_softmax(torch.randn(B, M, generator=g, dtype=dtype), -1)
    return ParticlePrediction(states=states, log_w=log_w)


def test_occupancy_histogram_matches_numpy():
    pred = _random_prediction(2, 500)
    x_edges = torch.tensor([-1.5, -0.7, -0.2, 0.0, 0.4, 1.1, 1.6], dtype=torch.float64)  # non-uniform
    y_edges = torch.linspace(-1.0, 1.2, 9, dtype=torch.float64)
    # particles exactly on the outer edges and outside
    pred.states[0, 0, :2] = torch.tensor([1.6, 1.2])
    pred.states[0, 1, :2] = torch.tensor([-1.5, -1.0])
    pred.states[0, 2, :2] = torch.tensor([5.0, 0.0])
    grid = occupancy_grid(pred, x_edges, y_edges)
    assert grid.shape == (2, 6, 8)
    for b in range(2):
        ref, _, _ = np.histogram2d(
            pred.states[b, :, 0].numpy(),
            pred.states[b, :, 1].numpy(),
            bins=[x_edges.numpy(), y_edges.numpy()],
            weights=pred.log_w[b].exp().numpy(),
        )
        assert_close(grid[b], ref, atol=1e-12)
    assert (grid.sum((1, 2)) < 1.0).all()  # mass outside the grid is left out


def test_occupancy_kde_closed_form_and_limits():
    from scipy.stats import norm

    x_edges = torch.linspace(-2.0, 2.0, 11, dtype=torch.float64)
    y_edges = torch.linspace(-1.0, 3.0, 9, dtype=torch.float64)
    one = ParticlePrediction(
        states=torch.tensor([[[0.3, 0.8, 0.0, 1.0]]], dtype=torch.float64), log_w=torch.zeros(1, 1, dtype=torch.float64)
    )
    sx, sy = 0.4, 0.7
    grid = occupancy_grid(one, x_edges, y_edges, bandwidth=(sx, sy))[0]
    px = np.diff(norm.cdf(x_edges.numpy(), loc=0.3, scale=sx))
    py = np.diff(norm.cdf(y_edges.numpy(), loc=0.8, scale=sy))
    assert_close(grid, np.outer(px, py), atol=1e-12)
    # a wide grid holds all the mass; a tiny kernel reproduces the histogram
    pred = _random_prediction(2, 300, seed=1)
    wide = torch.linspace(-30.0, 30.0, 13, dtype=torch.float64)
    assert_close(occupancy_grid(pred, wide, wide, bandwidth=0.5).sum((1, 2)), torch.ones(2), atol=1e-9)
    edges = torch.linspace(-3.0, 3.0, 7, dtype=torch.float64) + 0.0123  # particles not within 1e-6 of an edge
    hist = occupancy_grid(pred, edges, edges)
    assert_close(occupancy_grid(pred, edges, edges, bandwidth=1e-7), hist, atol=1e-9)


def test_occupancy_of_bf_prediction_sums_to_one(policy):
    B, G = 2, 3
    pred = predict_bf(policy, make_states(B), make_belief(B, G), 2)
    edges = torch.linspace(-5.0, 5.0, 41)
    grid = occupancy_grid(pred, edges, edges)
    assert_close(grid.sum((1, 2)), torch.ones(B), atol=1e-5)


def test_occupancy_bad_input():
    pred = _random_prediction(1, 10)
    e = torch.linspace(-1, 1, 5, dtype=torch.float64)
    with pytest.raises(ValueError, match="increasing"):
        occupancy_grid(pred, e.flip(0), e)
    with pytest.raises(ValueError, match="2 edges"):
        occupancy_grid(pred, e[:1], e)
    with pytest.raises(ValueError, match="NaN"):
        occupancy_grid(pred, e, torch.tensor([0.0, float("nan")]))
    with pytest.raises(ValueError, match="bandwidth"):
        occupancy_grid(pred, e, e, bandwidth=0.0)
    bad = ParticlePrediction(states=pred.states.clone(), log_w=pred.log_w)
    bad.states[0, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        occupancy_grid(bad, e, e)


def test_inverse_cdf_draws_and_never_returns_zero_probability_indices():
    from navintent_torch.inference.predict import _inverse_cdf

    probs = torch.tensor([[0.0, 0.3, 0.0, 0.7, 0.0, 0.0]])
    u = torch.tensor([[0.0, 0.29, 0.31, 0.999, 1.0]])  # 1.0 (v = total) stands for round-off at the top
    assert _inverse_cdf(probs, u).tolist() == [[1, 1, 3, 3, 3]]
    # frequencies of many draws match the probabilities
    gen = torch.Generator().manual_seed(0)
    p = torch.tensor([0.1, 0.0, 0.5, 0.4], dtype=torch.float64)
    draws = _inverse_cdf(p[None], torch.rand(1, 40000, generator=gen, dtype=torch.float64))[0]
    freq = torch.bincount(draws, minlength=4).double() / 40000
    assert freq[1] == 0 and (freq - p).abs().max() < 4 * math.sqrt(0.25 / 40000)


def test_pf_state_std_spreads_the_start_and_zero_changes_nothing(policy):
    B, M = 2, 4000
    belief = make_belief(B, 3)
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0], [2.0, 1.0, 1.0, 0.5]])
    base = predict_pf(policy, z, belief, 1, n_particles=M, generator=0)
    same = predict_pf(policy, z, belief, 1, n_particles=M, generator=0, state_std=torch.zeros(B, 4))
    assert torch.allclose(base[1].states, same[1].states, atol=1e-5)
    std = torch.tensor([[0.3, 0.1, 0.0, 0.0], [0.0, 0.2, 0.0, 0.0]])
    spread = predict_pf(policy, z, belief, 1, n_particles=M, generator=0, state_std=std)
    # after one Euler step the position is the start position plus h v (cos, sin): its spread is the start's
    got = spread[1].states[..., :2].std(1)
    assert torch.allclose(got, std[:, :2], atol=0.02)
    with pytest.raises(ValueError, match="state_std"):
        predict_pf(policy, z, belief, 1, n_particles=10, state_std=-torch.ones(B, 4))


class _WorldFramePolicy(BoltzmannPolicy):
    """Overrides only ``advantages``: the PF must then step particles in the world frame."""

    def advantages(self, states, goals, gamma):
        return super().advantages(states, goals, gamma)


def test_pf_in_the_goals_frames_equals_the_world_frame_forecast():
    """Stepping each particle in its goal's frame (the default) gives the particles of the plain
    world-frame forecast (same random numbers), up to float64 round-off."""
    from navintent_torch.inference.predict import _has_local_advantages

    q = QFunction(copy.deepcopy(load_or_build(SMALL_SETTINGS, progress=False)).double())
    local, world = BoltzmannPolicy(q), _WorldFramePolicy(q)
    assert _has_local_advantages(local) and not _has_local_advantages(world)
    belief = make_belief(3, 6, dtype=torch.float64, seed=4)
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0], [2.0, 1.0, 1.0, 0.5], [-1.0, 3.0, -2.0, 1.5]], dtype=torch.float64)
    a = predict_pf(local, z, belief, 8, n_particles=300, generator=5)
    b = predict_pf(world, z, belief, 8, n_particles=300, generator=5)
    assert sorted(a) == sorted(b) == list(range(1, 9))
    for k in a:
        assert_close(a[k].states, b[k].states, atol=1e-9)


def test_inverse_cdf_by_counting_equals_searchsorted():
    from navintent_torch.inference.predict import _inverse_cdf

    gen = torch.Generator().manual_seed(7)
    p = torch.rand(50, 35, generator=gen, dtype=torch.float64) ** 4
    p[p < 0.05] = 0.0
    u = torch.rand(50, 9, generator=gen, dtype=torch.float64)
    cdf = p.cumsum(-1)
    v = torch.minimum(u * cdf[:, -1:], torch.nextafter(cdf[:, -1:], torch.zeros(1, dtype=torch.float64)))
    assert torch.equal(_inverse_cdf(p, u), torch.searchsorted(cdf, v, right=True))
    assert (p.gather(-1, _inverse_cdf(p, u)) > 0).all()


def test_inverse_cdf_all_zero_row_stays_in_range():
    from navintent_torch.inference.predict import _inverse_cdf

    out = _inverse_cdf(torch.zeros(2, 5), torch.rand(2, 3))
    assert ((out >= 0) & (out < 5)).all()


def test_pf_and_bf_follow_a_subclass_value_and_refuse_bypassed_overrides(policy):
    class OwnValue(BoltzmannPolicy):
        def advantages(self, states, goals, gamma):
            a = super().advantages(states, goals, gamma)
            v = a + torch.linspace(0.0, 0.5, a.shape[-1], dtype=a.dtype)
            return v - v.amax(-1, keepdim=True)

    class ForwardOnly(BoltzmannPolicy):
        def forward(self, states, goals, beta, gamma):
            return super().forward(states, goals, beta, gamma)

    belief = make_belief(2, 3)
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0], [2.0, 1.0, 1.0, 0.5]])
    own = OwnValue(policy.q)
    pf = predict_pf(own, z, belief, 1, n_particles=20000, generator=1)[1]
    bf = predict_bf(own, z, belief, 1)
    # one step: the PF's mean heading and speed follow the BF's exact probabilities of the subclass's
    # policy, which differ from the base policy's (so following the base would fail here)
    base = predict_bf(policy, z, belief, 1)
    for d in (2, 3):
        exact = (bf.states[..., d] * bf.log_w.exp()).sum(1)
        assert_close(pf.states[..., d].mean(1), exact, atol=0.01)
    heading_shift = (bf.states[..., 2] * bf.log_w.exp()).sum(1) - (base.states[..., 2] * base.log_w.exp()).sum(1)
    assert (heading_shift.abs() > 0.05).all()  # the bonus favours left turns: 0.1 rad, ten times the tolerance
    for fn in (
        lambda p: predict_pf(p, z, belief, 1, n_particles=10, generator=0),
        lambda p: predict_bf(p, z, belief, 1),
    ):
        with pytest.raises(TypeError, match="forward"):
            fn(ForwardOnly(policy.q))


# -- bad input: empty batches, beliefs of another precision ----------------------------------------------------
def test_empty_batches_give_empty_forecasts(small_policy):
    from navintent_torch.inference.filter import IntentFilter

    flt = IntentFilter(small_policy)
    b0 = flt.init(torch.zeros(0, 4))
    assert b0.goals.shape[0] == 0 and b0.log_w.shape[0] == 0
    pf = predict_pf(small_policy, torch.zeros(0, 4), b0, 3, n_particles=7, generator=0)
    assert sorted(pf) == [1, 2, 3] and pf[3].states.shape == (0, 7, 4) and pf[3].mean_xy().shape == (0, 2)
    bf = predict_bf(small_policy, torch.zeros(0, 4), b0, 2)
    assert bf.states.shape == (0, 35**2, 4) and bf.sequences.shape == (0, 35**2, 2)


@pytest.mark.parametrize("cast", ["states", "belief"])
def test_a_float32_belief_works_with_float64_states(small_policy, cast):
    """A float32 belief is normalized to float32 precision: used with float64 states (or cast to
    float64) it is accepted (and renormalized), not refused as "total probability 1"."""
    from navintent_torch.inference.filter import IntentFilter

    z = torch.tensor([[0.0, 0.0, 0.3, 1.0], [1.0, -1.0, -2.0, 0.4]])
    bel = IntentFilter(small_policy).init(z, generator=0)
    bel = bel.to(dtype=torch.float64) if cast == "belief" else bel
    z64 = z.double()
    pf = predict_pf(small_policy, z64, bel, 2, n_particles=20, generator=0)
    bf = predict_bf(small_policy, z64, bel, 1)
    assert pf[2].states.dtype == torch.float64 and bf.log_w.dtype == torch.float64
    assert torch.allclose(torch.logsumexp(bf.log_w, -1), torch.zeros(2, dtype=torch.float64), atol=1e-6)
    # a belief that really is not normalized is refused, and the message says by how much
    bad = bel.to(dtype=torch.float64)
    bad.log_w = bad.log_w + math.log(0.5)
    with pytest.raises(ValueError, match=r"total probability 0\.5"):
        predict_pf(small_policy, z64, bad, 1)
    near = bel.to(dtype=torch.float64)
    near.log_w = near.log_w + 3e-4  # just outside the tolerance: the message must not read "probability 1"
    with pytest.raises(ValueError) as err:
        predict_bf(small_policy, z64, near, 1)
    assert "probability 1.0003" in str(err.value)


def _peaked_habit_policy(q, u: int = 17):
    """A state-free habit with all but 1e-8 of its mass on control ``u`` (omega = a = 0 for 17)."""
    from navintent_torch.model.habit import HabitConfig, HabitPrior

    lp = torch.full((1, 1, U), -30.0, dtype=torch.float64)
    lp[0, 0, u] = 0.0
    lp = lp - torch.logsumexp(lp, -1, keepdim=True)
    return BoltzmannPolicy(q, habit=HabitPrior(lp.to(q.controls.dtype), q.controls, HabitConfig("state_free")))


def test_cell_jitter_is_the_grid_hat_around_the_sampled_control(policy):
    """beta = 0 and a habit on one control: the one-step turn rate and acceleration are that control
    plus independent triangular offsets of half-width one spacing (0.5 rad/s, 0.5 m/s^2): variance
    spacing^2 / 6, three quarters within half a spacing."""
    from navintent_torch.model.control_grid import grid_spacing

    pol = _peaked_habit_policy(policy.q)
    assert_close(grid_spacing(pol.controls), torch.tensor([0.5, 0.5]), atol=1e-7)
    belief = make_belief(1, 2, betas=(0.0,), gammas=(0.9,), dtype=torch.float64)
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
    M, h = 40000, pol.q.h
    one = predict_pf(pol, z, belief, 1, n_particles=M, generator=2, cell_jitter=True, return_all_steps=False)
    w = (one.states[0, :, 2] - z[0, 2]) / h
    a = (one.states[0, :, 3] - z[0, 3]) / h
    for x in (w, a):
        assert float(x.abs().max()) <= 0.5 + 1e-9
        assert float(x.mean()) == pytest.approx(0.0, abs=0.005)
        assert float(x.var()) == pytest.approx(0.25 / 6, abs=0.0015)
        assert float((x.abs() < 0.25).double().mean()) == pytest.approx(0.75, abs=0.01)
    assert abs(float(torch.corrcoef(torch.stack([w, a]))[0, 1])) < 0.02
    # with a Gaussian jitter beside it the variances add; off, the grid control exactly
    both = predict_pf(
        pol,
        z,
        belief,
        1,
        n_particles=M,
        generator=2,
        cell_jitter=True,
        control_jitter=(0.2, 0.1),
        return_all_steps=False,
    )
    wb = (both.states[0, :, 2] - z[0, 2]) / h
    assert float(wb.var()) == pytest.approx(0.25 / 6 + 0.04, abs=0.002)
    off = predict_pf(pol, z, belief, 1, n_particles=M, generator=2, return_all_steps=False)
    assert float(((off.states[0, :, 2] - z[0, 2]) / h).abs().max()) < 1e-9


def test_accel_noise_is_a_white_acceleration_kick_of_the_velocity(policy):
    """beta = 0 and a habit on omega = a = 0: only the kicks move a particle. One step: the speed
    changes by sqrt(h) sigma N(0, 1) and the heading by sqrt(h) sigma / v N(0, 1) (the cross-track
    kick over the speed; at rest over ACCEL_NOISE_MIN_SPEED); K steps: the speed's variance is
    K h sigma^2 (independent kicks); a particle of sigma 0 goes straight at constant speed."""
    from navintent_torch.inference.predict import ACCEL_NOISE_MIN_SPEED

    pol = _peaked_habit_policy(policy.q)
    belief = make_belief(2, 2, betas=(0.0,), gammas=(0.9,), dtype=torch.float64)
    z = torch.tensor([[0.0, 0.0, 0.4, 1.2], [1.0, 2.0, -1.0, 0.0]], dtype=torch.float64)
    M, h, sig = 40000, pol.q.h, 0.15
    sigma = torch.full((2, M), sig, dtype=torch.float64)
    sigma[:, : M // 4] = 0.0  # a quarter without noise
    one = predict_pf(pol, z, belief, 1, n_particles=M, generator=3, accel_noise=sigma, return_all_steps=False)
    dth = (one.states[:, M // 4 :, 2] - z[:, None, 2] + math.pi) % (2 * math.pi) - math.pi
    dv = one.states[0, M // 4 :, 3] - z[0, 3]
    assert float(dv.std()) == pytest.approx(math.sqrt(h) * sig, rel=0.02)
    assert float(dth[0].std()) == pytest.approx(math.sqrt(h) * sig / 1.2, rel=0.02)
    assert float(dth[1].std()) == pytest.approx(math.sqrt(h) * sig / ACCEL_NOISE_MIN_SPEED, rel=0.02)
    assert float(torch.corrcoef(torch.stack([dv, dth[0]]))[0, 1]) == pytest.approx(0.0, abs=0.02)
    still = one.states[:, : M // 4]
    assert float((still[..., 2:] - z[:, None, 2:]).abs().max()) < 1e-12  # sigma 0: the grid control exactly
    K = 6
    many = predict_pf(pol, z, belief, K, n_particles=M, generator=3, accel_noise=sigma, return_all_steps=False)
    vK = many.states[0, M // 4 :, 3]
    assert float(vK.var()) == pytest.approx(K * h * sig**2, rel=0.04)
    assert float(vK.mean()) == pytest.approx(1.2, abs=0.005)
    straight = many.states[0, : M // 4]
    assert_close(
        straight[:, :2],
        (z[0, :2] + K * h * 1.2 * torch.tensor([math.cos(0.4), math.sin(0.4)], dtype=torch.float64)).expand(M // 4, 2),
        atol=1e-9,
    )
    # zero noise is the forecast without it, draw for draw; bad noise is refused
    none = predict_pf(pol, z, belief, 3, n_particles=50, generator=1)
    zero = predict_pf(
        pol, z, belief, 3, n_particles=50, generator=1, accel_noise=torch.zeros(2, 50, dtype=torch.float64)
    )
    assert torch.equal(none[3].states, zero[3].states)
    for bad in (torch.zeros(2, 49), torch.full((2, 50), -0.1), torch.full((2, 50), math.nan)):
        with pytest.raises(ValueError, match="accel_noise must be"):
            predict_pf(pol, z, belief, 1, n_particles=50, generator=1, accel_noise=bad.double())


def test_accel_noise_batch_equals_its_members(policy):
    from navintent_torch.inference.rng import TrajectoryRNG

    belief = make_belief(3, 4, dtype=torch.float64)
    z = torch.tensor([[0.0, 0.0, 0.4, 1.2], [1.0, 2.0, -1.0, 0.2], [-1.0, 0.5, 2.0, 0.8]], dtype=torch.float64)
    sig = torch.rand(3, 30, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    seeds = torch.tensor([11, 12, 13])
    pol = policy
    full = predict_pf(
        pol, z, belief, 4, n_particles=30, generator=TrajectoryRNG(seeds), accel_noise=sig, control_jitter=(0.1, 0.1)
    )
    for b in range(3):
        one = predict_pf(
            pol,
            z[b : b + 1],
            belief.index(slice(b, b + 1)),
            4,
            n_particles=30,
            generator=TrajectoryRNG(seeds[b : b + 1]),
            accel_noise=sig[b : b + 1],
            control_jitter=(0.1, 0.1),
        )
        assert torch.equal(full[4].states[b], one[4].states[0])


def test_cell_jitter_needs_an_evenly_spaced_grid():
    from navintent_torch.model.control_grid import grid_spacing

    ok = torch.cartesian_prod(torch.tensor([-1.0, 0.0, 1.0]), torch.tensor([-0.5, 0.0, 0.5]))
    assert_close(grid_spacing(ok), torch.tensor([1.0, 0.5]), atol=0)  # (omega, a), in that order
    fine = torch.cartesian_prod(
        torch.linspace(-1.5, 1.5, 31, dtype=torch.float64), torch.tensor([0.0, 0.3], dtype=torch.float64)
    )
    assert_close(grid_spacing(fine.float()), torch.tensor([0.1, 0.3]), atol=1e-6)  # float32 round-off is even
    bad = torch.cartesian_prod(torch.tensor([-1.0, 0.0, 2.0]), torch.tensor([-0.5, 0.5]))
    with pytest.raises(ValueError, match="turn rate axis .* not evenly spaced"):
        grid_spacing(bad)
