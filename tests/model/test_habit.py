"""The habit prior p0(u | c) and the policy P(u | z, c) ∝ p0(u | c) exp(beta A) everywhere the policy is used.

Closed forms (beta = 0 gives p0 exactly; a uniform p0 gives the thesis's policy), independent
recomputation of the mixture rows, the fused kernel against the tensor path, the filter against the
Pyro model's exact posterior, the PF's one-step control histogram against BF's exact probabilities,
and batch = members one at a time.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch

from navintent_torch import FilterConfig, IntentFilter, TrajectoryRNG, predict_bf, predict_pf, run_filter
from navintent_torch.data.synthetic import make_dataset, simulate
from navintent_torch.inference.belief import Belief
from navintent_torch.inference.fused_step import filter_terms_available
from navintent_torch.model.control_grid import interpolation_weights
from navintent_torch.model.habit import HabitConfig, HabitPrior
from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.testing import assert_close


def _peaked_counts(U: int, settings: HabitConfig, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    """Counts that favour keeping the previous control (and control 17, omega = a = 0, with no context)."""
    g = torch.Generator().manual_seed(seed)
    S, C = settings.n_speed_bins, settings.n_contexts(U)
    counts = torch.rand(S, C, U, generator=g, dtype=dtype) * 3.0
    for c in range(min(C, U)):
        counts[:, c, c] += 40.0
    counts[:, -1, 17] += 40.0
    return counts


@pytest.fixture(scope="module")
def habit_policy(small_q):
    s = HabitConfig("markov", speed_edges=(0.5, 1.2), pseudo_count=0.5)
    habit = HabitPrior.from_counts(_peaked_counts(35, s), small_q.controls, s)
    return BoltzmannPolicy(small_q, habit=habit)


def test_from_counts_normalized_and_floored(small_q):
    s = HabitConfig("markov", speed_edges=(0.7,), pseudo_count=1e-6, floor=1e-3)
    counts = torch.zeros(2, 36, 35, dtype=torch.float64)
    counts[:, :, 0] = 1e6
    hp = HabitPrior.from_counts(counts, small_q.controls.double(), s)
    p = hp.log_table.exp()
    assert_close(p.sum(-1), torch.ones(2, 36, dtype=torch.float64), atol=1e-12)
    ratio = p / p.amax(-1, keepdim=True)
    assert float(ratio.min()) >= 1e-3 * (1 - 1e-9)
    # the pseudo-count: with no counts every row is uniform
    hp0 = HabitPrior.from_counts(torch.zeros(2, 36, 35), small_q.controls, s)
    assert_close(hp0.log_table.exp(), torch.full((2, 36, 35), 1 / 35), atol=1e-6)


@pytest.mark.parametrize(
    "kw",
    [
        dict(kind="other"),
        dict(speed_edges=(1.0, 0.5)),
        dict(pseudo_count=0.0),
        dict(floor=0.0),
        dict(floor=1.0),
        dict(speed_edges=(float("nan"),)),
        dict(persistence=1.5),
        dict(persistence=-0.1),
        dict(persistence=float("nan")),
        dict(persistence=True),
        dict(kind="state_free", persistence=0.5),
        dict(pool_chain=True),
        dict(kind="state_free", speed_edges=(1.0,), pool_chain=True),
        dict(speed_edges=(1.0,), pool_chain=1),
    ],
)
def test_settings_reject(kw):
    with pytest.raises(ValueError):
        HabitConfig(**kw)


@pytest.mark.parametrize("lam", [0.0, 0.3, 1.0])
def test_persistence_mixes_each_row_with_the_marginal(small_q, lam):
    # closed form: row c = lam * (its own normalized counts) + (1 - lam) * (the no-context row), per speed bin
    s = HabitConfig("markov", speed_edges=(0.7,), pseudo_count=0.5, floor=1e-12, persistence=lam)
    counts = _peaked_counts(35, s, seed=3)
    p = HabitPrior.from_counts(counts, small_q.controls.double(), s).log_table.exp()
    own = (counts + 0.5) / (counts + 0.5).sum(-1, keepdim=True)
    want = lam * own + (1 - lam) * own[:, -1:]
    want[:, -1] = own[:, -1]
    assert_close(p, want, atol=1e-12)
    hp = HabitPrior.from_counts(counts, small_q.controls.double(), s)
    # the chain it was mixed from, and the prior at persistence 1 from it
    assert_close(hp.chain_log_table.exp(), own, atol=1e-12)
    chain = hp.plain_chain()
    assert chain.settings.persistence == 1.0 and (chain is hp) == (lam == 1.0)
    assert_close(chain.log_table.exp(), own, atol=1e-12)
    # the floor survives the mixture: no control below floor x its row's largest
    s2 = HabitConfig("markov", pseudo_count=1e-9, floor=1e-3, persistence=lam)
    c2 = torch.zeros(1, 36, 35, dtype=torch.float64)
    c2[0, torch.arange(36), torch.arange(36) % 35] = 1e6
    p2 = HabitPrior.from_counts(c2, small_q.controls.double(), s2).log_table.exp()
    assert float((p2 / p2.amax(-1, keepdim=True)).min()) >= 1e-3 * (1 - 1e-9)
    if lam == 0.0:  # every context forecasts as the state-free prior counted on the same controls
        free = HabitConfig("state_free", speed_edges=(0.7,), pseudo_count=0.5, floor=1e-12)
        pf = HabitPrior.from_counts(counts[:, -1:], small_q.controls.double(), free)
        speeds = torch.tensor([0.2, 0.9, 1.5], dtype=torch.float64)
        prev = torch.tensor([[0.5, -1.0], [float("nan"), 0.0], [-1.2, 0.3]], dtype=torch.float64)
        assert_close(hp.log_prior(speeds, prev), pf.log_prior(speeds), atol=1e-12)


def test_table_checks(small_q):
    s = HabitConfig("state_free")
    with pytest.raises(ValueError, match="must be"):
        HabitPrior(torch.zeros(1, 2, 35), small_q.controls, s)
    with pytest.raises(ValueError, match="normalized"):
        HabitPrior(torch.zeros(1, 1, 35), small_q.controls, s)
    with pytest.raises(ValueError, match="finite"):
        HabitPrior(torch.full((1, 1, 35), -math.inf), small_q.controls, s)


def test_beta_zero_gives_the_prior(habit_policy):
    g = torch.Generator().manual_seed(1)
    B = 6
    states = torch.cat(
        [
            torch.rand(B, 2, generator=g) * 6 - 3,
            torch.rand(B, 1, generator=g) * 6 - 3,
            torch.rand(B, 1, generator=g) * 2,
        ],
        -1,
    )
    goals = torch.rand(B, 3, generator=g) * 4 - 2
    prev = torch.tensor([0, 17, 34, -1, 5, 20])
    lp = habit_policy(states, goals, 0.0, 0.95, prev_controls=prev)
    hp = habit_policy.habit
    expect = hp.log_table[hp.speed_bin(states[:, 3]), torch.where(prev < 0, torch.full_like(prev, 35), prev)]
    assert_close(lp, expect.to(lp.dtype), atol=1e-6)


def test_mixture_row_of_a_continuous_control(habit_policy):
    hp = habit_policy.habit
    ctrl = torch.tensor([[0.3, -0.2], [1.5, 1.0], [float("nan"), float("nan")]])
    speeds = torch.tensor([0.2, 1.0, 2.0])
    got = hp.log_prior(speeds, ctrl)
    idx, w = interpolation_weights(ctrl[:2], hp.omegas, hp.accels)
    for b in range(2):  # the mixture sum_k w_k p0(u | c_k), recomputed in probability space
        s = int(hp.speed_bin(speeds[b : b + 1]))
        row = sum(float(w[b, k]) * hp.log_table[s, int(idx[b, k])].exp() for k in range(4))
        assert_close(got[b].exp(), row.to(got.dtype), atol=1e-6)
    assert_close(got[2], hp.log_table[2, 35].to(got.dtype), atol=1e-6)  # NaN: no previous control


def test_uniform_prior_is_the_thesis_policy(small_q):
    base = BoltzmannPolicy(small_q)
    uni = BoltzmannPolicy(small_q, habit=HabitPrior.uniform(small_q.controls, HabitConfig("markov")))
    people = make_dataset(3, seed=5, policy=base, progress=False)
    s, c = people.states, people.controls
    g = people.goals[:, None, :].expand(3, 4, 3)
    a = base.log_probs_grid(s[:, 2], g, torch.tensor([0.1, 10.0]), torch.tensor([0.9, 0.99]))
    b = uni.log_probs_grid(s[:, 2], g, torch.tensor([0.1, 10.0]), torch.tensor([0.9, 0.99]), prev_controls=c[:, 1])
    assert_close(a, b, atol=1e-5)
    ra = run_filter(base, s, c, people.state_mask, FilterConfig(n_goals=8), generator=3)
    rb = run_filter(uni, s, c, people.state_mask, FilterConfig(n_goals=8), generator=3)
    assert_close(ra.belief.log_w, rb.belief.log_w, atol=1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_step_matches_tensor_path(habit_policy, monkeypatch, dtype):
    pol = copy.deepcopy(habit_policy).to(dtype)
    people = make_dataset(5, seed=2, policy=BoltzmannPolicy(pol.q), progress=False)
    s, c, m = people.states.to(dtype), people.controls.to(dtype), people.state_mask
    cfg = FilterConfig(n_goals=10)
    r1 = run_filter(pol, s, c, m, cfg, generator=4)
    monkeypatch.setenv("NAVINTENT_FUSED", "0")
    r2 = run_filter(pol, s, c, m, cfg, generator=4)
    tol = 1e-9 if dtype == torch.float64 else 2e-4
    assert_close(r1.belief.log_w.exp(), r2.belief.log_w.exp(), atol=tol)
    assert_close(r1.beta, r2.beta, atol=tol)


def test_fused_kernel_runs_with_the_prior(habit_policy):
    if not filter_terms_available(habit_policy):
        pytest.skip("the fused kernels are not available here")
    people = make_dataset(2, seed=9, policy=BoltzmannPolicy(habit_policy.q), progress=False)
    flt = IntentFilter(habit_policy, FilterConfig(n_goals=6))
    bel = flt.init(people.states[:, 0], generator=0)
    calls = []
    real = IntentFilter._terms
    try:
        IntentFilter._terms = lambda self, *a, **k: calls.append(1) or real(self, *a, **k)
        flt.update(bel, people.states[:, 0], people.controls[:, 0], generator=0)
    finally:
        IntentFilter._terms = real
    assert calls == []  # the fused step served the habit policy


def test_filter_hand_computation(habit_policy):
    """One update against log w + log [p0 exp(beta A) / Z] at the observed control, by hand."""
    people = make_dataset(3, seed=11, policy=BoltzmannPolicy(habit_policy.q), progress=False)
    flt = IntentFilter(
        habit_policy, FilterConfig(n_goals=5, walk_sigma=(0, 0, 0), ess_fraction=0.0, zeta_threshold=math.inf)
    )
    bel = flt.init(people.states[:, 0], generator=0)
    bel = flt.update(bel, people.states[:, 0], people.controls[:, 0], generator=0)  # sets the context
    z, u = people.states[:, 1], people.control_indices[:, 1]
    new = flt.update(bel, z, u, generator=0)
    lp0 = habit_policy.habit.log_prior(z[:, 3], bel.last_control)  # (B, U)
    adv = BoltzmannPolicy.advantages(
        habit_policy, z[:, None, None, :], bel.goals[:, :, None, :], bel.gammas.reshape(1, 1, -1)
    )  # (B, G, Ng, U)
    x = bel.betas.reshape(1, 1, -1, 1, 1) * adv[:, :, None] + lp0[:, None, None, None, :]
    lp = torch.log_softmax(x, -1)
    ll = lp.gather(-1, u.reshape(-1, 1, 1, 1, 1).expand(*lp.shape[:-1], 1)).squeeze(-1)
    expect = bel.log_w + ll
    expect = expect - torch.logsumexp(expect, dim=(1, 2, 3), keepdim=True)
    assert_close(new.log_w, expect, atol=2e-5)
    assert_close(new.last_control, habit_policy.controls[u], atol=0)


def test_batch_equals_members(habit_policy):
    people = make_dataset(4, seed=6, policy=BoltzmannPolicy(habit_policy.q), progress=False)
    cfg = FilterConfig(n_goals=8)
    rng = TrajectoryRNG(torch.arange(4) + 100)
    full = run_filter(habit_policy, people.states, people.controls, people.state_mask, cfg, generator=rng)
    for b in range(4):
        one = run_filter(
            habit_policy,
            people.states[b : b + 1],
            people.controls[b : b + 1],
            people.state_mask[b : b + 1],
            cfg,
            generator=TrajectoryRNG(torch.tensor([100 + b])),
        )
        assert_close(one.belief.log_w[0], full.belief.log_w[b], atol=1e-6)


def test_pf_one_step_histogram_matches_bf(habit_policy):
    """With a peaked habit and beta = 0.1 the PF's first controls follow p0(u | last control)."""
    torch.manual_seed(0)
    z = torch.tensor([[0.0, 0.0, 0.3, 1.0]])
    bel = Belief(
        goals=torch.tensor([[[3.0, 1.0, 0.0], [-2.0, 2.0, 1.0]]]),
        log_w=torch.log(torch.tensor([[[[0.5, 0.0001], [0.0001, 0.0001]], [[0.4997, 0.0001], [0.0001, 0.0001]]]])),
        betas=torch.tensor([0.1, 100.0]),
        gammas=torch.tensor([0.9, 0.99]),
        zeta=torch.zeros(1),
        redraws=torch.zeros(1, dtype=torch.int64),
        last_control=torch.tensor([[0.5, 0.0]]),
    )
    bel.log_w = bel.log_w - torch.logsumexp(bel.log_w.reshape(1, -1), -1).reshape(1, 1, 1, 1)
    bf = predict_bf(habit_policy, z, bel, 1)
    M = 20000
    pf = predict_pf(habit_policy, z, bel, 1, n_particles=M, generator=3, return_all_steps=False)
    # recover each particle's control from its heading and speed change
    ctrl = habit_policy.controls
    dth = torch.remainder(pf.states[0, :, 2] - z[0, 2] + math.pi, 2 * math.pi) - math.pi
    w = dth / habit_policy.q.h
    a = (pf.states[0, :, 3] - z[0, 3]) / habit_policy.q.h
    k = ((w[:, None] - ctrl[None, :, 0]).abs() + (a[:, None] - ctrl[None, :, 1]).abs()).argmin(1)
    counts = torch.bincount(k, minlength=35).double()
    p = bf.log_w[0].exp().double()
    keep = p * M >= 5
    exp = p[keep] * M
    chi2 = float((((counts[keep] - exp) ** 2) / exp).sum())
    dof = int(keep.sum()) - 1
    assert chi2 < dof + 5 * math.sqrt(2 * dof), (chi2, dof)
    # and the prior matters: the last control (omega 0.5, a 0) is the most likely first control
    assert int(p.argmax()) == 4 * 5 + 2


def test_simulate_follows_the_transitions(small_q):
    s = HabitConfig("markov")
    habit = HabitPrior.from_counts(_peaked_counts(35, s, seed=4), small_q.controls, s)
    pol = BoltzmannPolicy(small_q, habit=habit)
    B = 400
    starts = torch.zeros(B, 4)
    starts[:, 3] = 1.0
    goals = torch.tensor([[6.0, 0.0, 0.0]]).expand(B, 3)
    sim = simulate(pol, starts, goals, 0.0, 0.99, t_max=1.0, generator=1)
    k = sim.control_indices
    first = k[:, 0]
    same = (k[:, 1:] == k[:, :-1])[k[:, 1:] >= 0].double().mean()
    p_keep = torch.stack([habit.log_table[0, c, c].exp() for c in range(35)]).mean()
    assert float(torch.bincount(first, minlength=35).argmax()) == 17  # the no-context row's favourite
    assert abs(float(same) - float(p_keep)) < 0.05


def test_pyro_model_agrees_with_filter_under_habit(habit_policy):
    from navintent_torch.offline.exact import agreement_check
    from navintent_torch.offline.model import make_goal_grid

    people = make_dataset(4, seed=8, policy=BoltzmannPolicy(habit_policy.q), progress=False)
    pol = copy.deepcopy(habit_policy).double()
    grid = make_goal_grid([-4.0, 0.0, 4.0], [-4.0, 0.0, 4.0], [0.0, math.pi / 2]).double()
    res = agreement_check(
        pol,
        people.states.double(),
        people.controls.double(),
        people.state_mask,
        grid,
        torch.tensor([0.1, 10.0], dtype=torch.float64),
        torch.tensor([0.9, 0.99], dtype=torch.float64),
    )
    tv = res["tv_max"] if isinstance(res, dict) else res
    assert float(tv) < 1e-4
