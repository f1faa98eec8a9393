import math

import pytest
import torch

from navintent_torch.baselines import WACA
from navintent_torch.evaluation.metrics import coverage, nll
from navintent_torch.testing import assert_close

D = torch.float64


def tiny(betas=(10.0,), goal=(3.0, 0.0), n_headings=4, **kw):
    """4 headings + stay, step L = 2 m/s * 0.2 s = 0.4 m = exactly 2 cells of 0.2 m."""
    return WACA(torch.tensor([goal], dtype=D), speed=2.0, betas=betas, h=0.2, cell=0.2, n_headings=n_headings, **kw)


def hand_policy(beta, L=0.4, D_goal=3.0, stay_cost=0.4):
    """P(a) for the person at the origin, goal at (D_goal, 0): order stay, E, N, W, S."""
    q = [
        -stay_cost - D_goal,
        -L - (D_goal - L),
        -L - math.hypot(D_goal, L),
        -L - (D_goal + L),
        -L - math.hypot(D_goal, L),
    ]
    z = [math.exp(beta * v) for v in q]
    return [v / sum(z) for v in z]


def test_q_values_and_policy_by_hand():
    w = tiny()
    q = w.q_values(torch.zeros(1, 2, dtype=D))[0, 0]
    assert_close(q, [-3.4, -3.0, -0.4 - math.hypot(3, 0.4), -3.8, -0.4 - math.hypot(3, 0.4)])
    assert_close(w.log_policy(torch.zeros(1, 2, dtype=D))[0, 0, 0].exp(), hand_policy(10.0))
    # the literal formula of the papers: stay as good as walking straight to the goal
    q0 = tiny(stay_cost=0.0).q_values(torch.zeros(1, 2, dtype=D))[0, 0]
    assert_close(q0[0], q0[1])


def test_one_step_occupancy_by_hand():
    w = tiny()
    pred = w.predict(w.init_belief(1, D), torch.zeros(1, 2, dtype=D), 1)
    p = pred.log_p[0].exp()
    ix = {round(float(v), 6): i for i, v in enumerate(pred.x)}
    iy = {round(float(v), 6): i for i, v in enumerate(pred.y)}
    ps, pe, pn, pw, pS = hand_policy(10.0)
    assert pe > 0.95  # beta = 10: the mass goes to the cell toward the goal
    expect = {(0.0, 0.0): ps, (0.4, 0.0): pe, (0.0, 0.4): pn, (-0.4, 0.0): pw, (0.0, -0.4): pS}
    for (x, y), v in expect.items():
        assert_close(p[ix[x], iy[y]], v, atol=1e-12)
    assert_close(p.sum(), 1.0, atol=1e-12)
    assert int((p > 0).sum()) == 5


def test_bilinear_split_of_a_non_integer_step():
    # L = 1.3 * 0.2 = 0.26 m = 1.3 cells; beta = 1000 walks east for sure
    w = WACA(torch.tensor([[50.0, 0.0]], dtype=D), speed=1.3, betas=(1000.0,), h=0.2, cell=0.2, n_headings=8)
    pred = w.predict(w.init_belief(1, D), torch.zeros(1, 2, dtype=D), 1)
    p = pred.log_p[0].exp()
    i0 = int(torch.argmin(pred.x.abs()))
    j0 = int(torch.argmin(pred.y.abs()))
    assert_close(p[i0 + 1, j0], 0.7, atol=1e-9)
    assert_close(p[i0 + 2, j0], 0.3, atol=1e-9)


@pytest.mark.parametrize("start", [(0.0, 0.0), (0.07, -0.13)])
def test_confident_mean_moves_toward_the_goal_at_nominal_speed(start):
    w = WACA(torch.tensor([[60.0, 0.0]], dtype=D), speed=1.3, betas=(1000.0,), h=0.2, cell=0.2, n_headings=8)
    pos = torch.tensor([start], dtype=D)
    out = w.predict(w.init_belief(1, D), pos, [1, 3, 6])
    for k, g in out.items():
        assert_close(g.mean_xy(), pos + torch.tensor([[k * 0.26, 0.0]], dtype=D), atol=1e-9)


def test_mixture_mean_after_one_step_is_the_expected_action():
    w = tiny(betas=(0.1, 1.0, 10.0))
    lb = torch.log(torch.tensor([[[0.2, 0.3, 0.5]]], dtype=D))
    g = w.predict(lb, torch.zeros(1, 2, dtype=D), 1)
    mean = 0.0
    for b, wb in zip((0.1, 1.0, 10.0), (0.2, 0.3, 0.5)):
        ps, pe, pn, pw, pS = hand_policy(b)
        mean += wb * 0.4 * (pe - pw)
    assert_close(g.mean_xy(), [[mean, 0.0]], atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_occupancy_sums_to_one_at_every_step(dtype):
    goals = torch.tensor([[5.0, 1.0], [-3.0, 4.0], [0.0, -6.0]], dtype=dtype)
    w = WACA(goals, speed=1.25, h=0.4, cell=0.2, n_headings=16)
    lb = torch.log_softmax(
        torch.randn(3, 3, 5, generator=torch.Generator().manual_seed(0), dtype=dtype).flatten(1), -1
    ).view(3, 3, 5)
    pos = torch.tensor([[0.0, 0.0], [2.3, -1.1], [-4.0, 3.5]], dtype=dtype)
    out = w.predict(lb, pos, list(range(1, 7)))
    assert sorted(out) == [1, 2, 3, 4, 5, 6]
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    for g in out.values():
        assert g.log_p.dtype == dtype
        assert_close(torch.logsumexp(g.log_p.flatten(1), -1), torch.zeros(3, dtype=dtype), atol=tol)
        assert not torch.isnan(g.log_p).any()
        # and the metrics accept it
        assert torch.isfinite(nll(g, pos)).all()
        coverage(g, pos, 0.9)


def test_batch_equals_one_at_a_time():
    goals = torch.tensor([[5.0, 1.0], [-3.0, 4.0]], dtype=D)
    w = WACA(goals, speed=1.1, h=0.2, cell=0.25, n_headings=8)
    lb = torch.log_softmax(torch.randn(2, 10, generator=torch.Generator().manual_seed(1), dtype=D), -1)
    lb = lb.view(2, 2, 5)
    pos = torch.tensor([[0.3, 0.1], [7.9, -2.2]], dtype=D)
    both = w.predict(lb, pos, 4)
    probe = pos + torch.tensor([[0.5, 0.2], [-0.4, 0.3]], dtype=D)
    for b in range(2):
        one = w.predict(lb[b : b + 1], pos[b : b + 1], 4)
        assert_close(both.mean_xy()[b], one.mean_xy()[0], atol=1e-12)
        assert_close(nll(both, probe)[b], nll(one, probe[b : b + 1])[0], atol=1e-10)


def test_belief_moves_to_high_beta_walking_to_the_goal_and_low_beta_walking_away():
    w = WACA(torch.tensor([[20.0, 0.0]], dtype=D), speed=1.2, h=0.2, n_headings=16)
    L = w.step_length
    step = torch.tensor([[L, 0.0]], dtype=D)
    for sign, expect_idx in ((1.0, 4), (-1.0, 0)):
        lb = w.init_belief(1, D)
        p = torch.zeros(1, 2, dtype=D)
        prev = lb.exp()[0, 0, expect_idx]
        for _ in range(5):
            lb = w.update(lb, p, p + sign * step)
            p = p + sign * step
            cur = lb.exp()[0, 0, expect_idx]
            assert cur > prev  # monotone toward beta = 10 (to the goal) / 0.1 (away)
            prev = cur
        assert int(lb[0, 0].argmax()) == expect_idx
        assert_close(torch.logsumexp(lb.flatten(1), -1), [0.0], atol=1e-12)


def test_update_is_bayes_rule_by_hand():
    betas = (0.1, 1.0, 10.0)
    w = tiny(betas=betas)
    lb = w.init_belief(1, D)
    post = w.update(lb, torch.zeros(1, 2, dtype=D), torch.tensor([[0.4, 0.0]], dtype=D)).exp()[0, 0]
    lik = [hand_policy(b)[1] for b in betas]
    assert_close(post, [v / sum(lik) for v in lik], atol=1e-12)
    # a short step is a stay
    post = w.update(lb, torch.zeros(1, 2, dtype=D), torch.tensor([[0.05, 0.1]], dtype=D)).exp()[0, 0]
    lik = [hand_policy(b)[0] for b in betas]
    assert_close(post, [v / sum(lik) for v in lik], atol=1e-12)


def test_observation_likelihood_interpolates_between_ring_headings():
    w = tiny(betas=(1.0, 10.0))
    d = 0.4 * torch.tensor(
        [
            [math.cos(math.pi / 8), math.sin(math.pi / 8)],  # a quarter of the way E -> N
            [math.cos(-math.pi / 4), math.sin(-math.pi / 4)],
        ],
        dtype=D,
    )  # half way S -> E
    ll = w.observation_log_likelihood(torch.zeros(2, 2, dtype=D), d)[:, 0].exp()
    for i, beta in enumerate((1.0, 10.0)):
        ps, pe, pn, pw, pS = hand_policy(beta)
        assert_close(ll[0, i], 0.75 * pe + 0.25 * pn, atol=1e-12)
        assert_close(ll[1, i], 0.5 * pS + 0.5 * pe, atol=1e-12)
    near = tiny(betas=(1.0, 10.0), interpolate=False).observation_log_likelihood(torch.zeros(2, 2, dtype=D), d)
    for i, beta in enumerate((1.0, 10.0)):
        assert_close(near[0, 0, i].exp(), hand_policy(beta)[1], atol=1e-12)  # nearest: E


def test_update_valid_mask_and_validation():
    w = tiny()
    lb = w.init_belief(2, D)
    p0 = torch.zeros(2, 2, dtype=D)
    p1 = torch.tensor([[0.4, 0.0], [0.0, 0.4]], dtype=D)
    out = w.update(lb, p0, p1, valid=torch.tensor([True, False]))
    assert torch.equal(out[1], lb[1])
    with pytest.raises(ValueError, match="log_belief"):
        w.update(torch.zeros(2, 3, 1, dtype=D), p0, p1)
    with pytest.raises(ValueError, match="normalized"):
        w.predict(torch.ones(2, 1, 1, dtype=D), p0, 1)
    with pytest.raises(ValueError, match="k_steps"):
        w.predict(lb, p0, 0)
    with pytest.raises(ValueError, match="NaN"):
        w.predict(lb, torch.full((2, 2), math.nan, dtype=D), 1)
    with pytest.raises(ValueError, match="n_headings"):
        tiny(n_headings=2)


def test_fit_goals_finds_clusters_reproducibly():
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 8.0]], dtype=D)
    pts = torch.cat([c + 0.3 * torch.randn(40, 2, generator=g, dtype=D) for c in centres])
    goals = WACA.fit_goals(pts, 3, seed=1)
    order = torch.argsort(goals[:, 0] * 100 + goals[:, 1])
    means = torch.stack([pts[i * 40 : (i + 1) * 40].mean(0) for i in (0, 2, 1)])  # sorted like `order`
    assert_close(goals[order], means, atol=1e-12)
    assert torch.equal(WACA.fit_goals(pts, 3, seed=1), goals)
    with pytest.raises(ValueError, match="n_goals"):
        WACA.fit_goals(pts[:2], 3)


def test_fit_speed_is_the_median_walking_speed():
    s = torch.tensor([0.0, 0.1, 0.2, 1.0, 1.2, 1.4, 2.0])
    assert WACA.fit_speed(s) == pytest.approx(1.2)
    with pytest.raises(ValueError, match="min_speed"):
        WACA.fit_speed(torch.zeros(4))
