import pytest
import torch

from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.model.ttr import SMALL_SETTINGS, load_or_build
from navintent_torch.model.value import QFunction
from navintent_torch.testing import assert_close, assert_grid_matches_calls


@pytest.fixture(scope="module")
def policy():
    return BoltzmannPolicy(QFunction(load_or_build(SMALL_SETTINGS, progress=False).double()))


@pytest.fixture
def scene():
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0], [2.0, -1.0, 2.0, 0.3]], dtype=torch.float64)
    g = torch.tensor([[[4.0, 1.0, 0.0], [-3.0, 2.0, 1.0], [0.0, -4.0, -1.5]]] * 2, dtype=torch.float64)
    return z, g


@pytest.mark.parametrize("beta", [0.0, 0.1, 1.0, 10.0, 100.0])
def test_sums_to_one(policy, scene, beta):
    z, g = scene
    lp = policy(z[:, None], g, beta, 0.99)
    assert lp.shape == (2, 3, 35)
    assert_close(torch.logsumexp(lp, -1), torch.zeros(2, 3, dtype=torch.float64), atol=1e-10)


def test_uniform_as_beta_goes_to_zero(policy, scene):
    z, g = scene
    p = policy(z[:, None], g, 1e-8, 0.9).exp()
    assert_close(p, torch.full_like(p, 1 / 35), atol=1e-8)
    assert_close(policy(z[:, None], g, 0.0, 0.9).exp(), torch.full_like(p, 1 / 35), atol=1e-12)


def test_greedy_as_beta_grows(policy, scene):
    z, g = scene
    qv = policy.q(z[:, None], g, 0.99)
    p = policy(z[:, None], g, 1e4, 0.99).exp()
    best = qv.argmax(-1)
    top2 = qv.topk(2, -1).values
    clear = (top2[..., 0] - top2[..., 1]) > 1e-3
    assert clear.any()
    assert (p.gather(-1, best[..., None])[..., 0][clear] > 0.99).all()


def test_closed_form_softmax(policy, scene):
    z, g = scene
    qv = policy.q(z[:, None], g, 0.9)
    lp = policy(z[:, None], g, 3.0, 0.9)
    expect = 3.0 * qv - torch.log(torch.exp(3.0 * qv).sum(-1, keepdim=True))
    assert_close(lp, expect, atol=1e-10)


def test_grid_matches_broadcast_calls(policy, scene):
    z, g = scene
    betas = torch.tensor([0.1, 10.0], dtype=torch.float64)
    gammas = torch.tensor([0.9, 0.99], dtype=torch.float64)
    grid = assert_grid_matches_calls(policy, z, g, betas, gammas, atol=1e-10)
    assert grid.shape == (2, 3, 2, 2, 35)


def test_stable_for_huge_beta(policy, scene):
    """beta = 1e12: the greedy policy, uniform over the controls tied at the maximum of Q (to 1e-12
    relative) and exactly zero elsewhere, with no NaN and log-probabilities that still normalize."""
    z, g = scene
    lp = policy(z[:, None], g, 1e12, 0.99)
    assert torch.isfinite(lp.logsumexp(-1)).all() and not torch.isnan(lp).any()
    qv = policy.q(z[:, None], g, 0.99)
    best = qv >= qv.amax(-1, keepdim=True) - 1e-12 * qv.abs().amax(-1, keepdim=True)  # (2, 3, 35)
    greedy = best.double() / best.sum(-1, keepdim=True)
    assert_close(lp.exp(), greedy, atol=1e-12, rtol=0)
    assert bool((best.sum(-1) == 1).any())  # a single arg-max somewhere: a true one-hot is checked


def test_bad_input(policy, scene):
    z, g = scene
    with pytest.raises(ValueError, match="beta"):
        policy(z[:, None], g, -1.0, 0.9)
    with pytest.raises(ValueError, match="expected states"):
        policy.log_probs_grid(z[0], g, torch.tensor([1.0]), torch.tensor([0.9]))


def test_advantages_are_q_minus_its_maximum(policy, scene):
    """A = Q - max_u Q for gamma < 1, gamma = 1 and a mix of both; 0 at the best control."""
    z, g = scene
    for gamma in (0.9, 0.99, 0.999, 1.0):
        qv = policy.q(z[:, None], g, gamma)
        adv = policy.advantages(z[:, None], g, gamma)
        assert_close(adv, qv - qv.amax(-1, keepdim=True), atol=1e-9)
        assert (adv <= 0).all() and (adv.amax(-1) == 0).all()
    gam = torch.tensor([[0.9, 1.0, 0.99]] * 2, dtype=torch.float64)
    qv = torch.stack([policy.q(z[:, None], g, float(c))[:, i] for i, c in enumerate(gam[0])], 1)
    assert_close(policy.advantages(z[:, None], g, gam), qv - qv.amax(-1, keepdim=True), atol=1e-9)


def test_goal_frame_and_grid_advantages(policy, scene):
    from navintent_torch.model.value import to_goal_frame

    z, g = scene
    gammas = torch.tensor([0.9, 0.99], dtype=torch.float64)
    grid = policy.advantages_grid(z, g, gammas)  # (B, G, Ng, U)
    for k, c in enumerate(gammas.tolist()):
        assert_close(grid[:, :, k], policy.advantages(z[:, None], g, c), atol=1e-12)
        assert_close(policy.advantages_local(to_goal_frame(z[:, None], g), c), grid[:, :, k], atol=1e-9)
    # scaled advantages are the log-probabilities up to their normalization
    sa = policy.scaled_advantages(z[:, None], g, 3.0, 0.9)
    assert_close(torch.log_softmax(sa, -1), policy(z[:, None], g, 3.0, 0.9), atol=1e-12)
    with pytest.raises(ValueError, match="gamma"):
        policy.advantages_local(to_goal_frame(z[:, None], g), 1.5)
    with pytest.raises(ValueError, match="beta"):
        policy.scaled_advantages(z[:, None], g, float("nan"), 0.9)


def test_differentiable_in_goals_and_states(policy, scene):
    """Gradients through the advantages (no in-place step under autograd) match finite differences."""
    z, g = scene
    g = g.clone().requires_grad_(True)
    betas = torch.tensor([0.1, 10.0], dtype=torch.float64)
    gammas = torch.tensor([0.9, 0.99], dtype=torch.float64)
    w = torch.linspace(-1.0, 1.0, 35, dtype=torch.float64)

    def f(goals):
        return (policy.log_probs_grid(z, goals, betas, gammas) * w).sum() + (
            policy(z[:, None], goals, 2.0, 0.9) * w
        ).sum()

    f(g).backward()
    num = torch.zeros_like(g)
    eps = 1e-6
    with torch.no_grad():
        for idx in [(0, 0, 0), (1, 2, 1), (0, 1, 2)]:
            d = torch.zeros_like(g)
            d[idx] = eps
            num[idx] = (f(g + d) - f(g - d)) / (2 * eps)
    for idx in [(0, 0, 0), (1, 2, 1), (0, 1, 2)]:
        assert_close(g.grad[idx], num[idx], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("gamma", [0.999, 0.9999, 0.99999])
def test_float32_accurate_for_gamma_near_one(gamma):
    """No cancellation in float32 as gamma -> 1 (expm1 path): log-probabilities within 1e-4 nats of float64."""
    import copy

    from navintent_torch.model.ttr import SMALL_SETTINGS, load_or_build

    t32 = load_or_build(SMALL_SETTINGS, progress=False)
    p32 = BoltzmannPolicy(QFunction(t32))
    p64 = BoltzmannPolicy(QFunction(copy.deepcopy(t32).double()))
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0], [2.0, -1.0, 2.0, 0.3]])
    g = torch.tensor([[[4.0, 1.0, 0.0], [-3.0, 2.0, 1.0]]] * 2)
    betas = torch.tensor([10.0])
    a = p32.log_probs_grid(z, g, betas, torch.tensor([gamma]))
    b = p64.log_probs_grid(z.double(), g.double(), betas.double(), torch.tensor([gamma], dtype=torch.float64))
    # the float32 table lookup itself differs by ~1e-6 s; beta = 10 and c ~ 1 / (1 - gamma) scale it
    assert (a.double() - b).abs().max() < 1e-4 + 20.0 * 1e-6


@pytest.mark.parametrize("eps", [1e-7, 1e-9, 1e-12, 1e-15])
def test_float64_continuous_as_gamma_goes_to_one(policy, scene, eps):
    """In float64 too, gamma = 1 - eps gives the gamma = 1 advantages up to O(eps K) (expm1 path:
    exp(x) - 1 would err by about 2e-16 h / eps seconds, 4e-2 s at eps = 1e-15)."""
    z, g = scene
    gam = torch.tensor([1.0 - eps, 1.0], dtype=torch.float64)
    a = policy.advantages_grid(z, g, gam)  # (B, G, 2, U)
    assert (a[:, :, 0] - a[:, :, 1]).abs().max() < 1e-9 + 100 * eps


class _ForwardOnly(BoltzmannPolicy):
    def forward(self, states, goals, beta, gamma):
        return super().forward(states, goals, beta, gamma)


class _OwnValue(BoltzmannPolicy):
    """A different value through ``advantages`` alone: grid and forecasts must follow it."""

    def advantages(self, states, goals, gamma):
        a = super().advantages(states, goals, gamma)
        bonus = torch.linspace(0.0, 0.5, a.shape[-1], dtype=a.dtype)
        v = a + bonus
        return v - v.amax(-1, keepdim=True)


def test_check_policy_refuses_bypassed_overrides(policy, scene):
    from navintent_torch.inference.filter import IntentFilter
    from navintent_torch.model.policy import check_policy

    with pytest.raises(TypeError, match="forward"):
        IntentFilter(_ForwardOnly(policy.q))
    with pytest.raises(TypeError, match="BoltzmannPolicy"):
        check_policy(object())
    own = _OwnValue(policy.q)
    check_policy(own)  # accepted: its grid falls back to its advantages
    z, g = scene
    betas = torch.tensor([0.1, 10.0], dtype=torch.float64)
    gammas = torch.tensor([0.9, 0.99], dtype=torch.float64)
    grid = assert_grid_matches_calls(own, z, g, betas, gammas, atol=1e-12)
    assert not torch.allclose(grid, policy.log_probs_grid(z, g, betas, gammas))
    with pytest.raises(TypeError, match="advantages_local"):
        own.advantages_local(z, 0.9)
