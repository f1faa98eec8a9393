import copy
import math
from pathlib import Path

import pytest
import torch

from navintent_torch.data.synthetic import random_scenarios, simulate
from navintent_torch.inference.filter import FilterConfig, run_filter
from navintent_torch.inference.predict import predict_bf, predict_pf
from navintent_torch.learn.fit import FitConfig, fit_residual, plot_loss_curves
from navintent_torch.learn.likelihood import marginal_control_log_likelihood, online_control_log_likelihood
from navintent_torch.learn.residual import (
    FEATURES,
    ResidualMLP,
    ResidualPolicy,
    load_residual,
    residual_features,
    save_residual,
)
from navintent_torch.learn.windows import ControlData, control_windows, filter_windows, hindsight_stops, pool_goals
from navintent_torch.model.dynamics import step
from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.model.ttr import TTRTable
from navintent_torch.model.ttr_solver import TTRConfig
from navintent_torch.model.value import QFunction, to_goal_frame
from navintent_torch.testing import assert_close, assert_grid_matches_calls
from navintent_torch.utils.checkpoints import CheckpointError, payload_checksum

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
STILL = dict(walk_sigma=(0.0, 0.0, 0.0), zeta_threshold=math.inf, ess_fraction=0.0)
"""Weight updates only: no random walk, no re-draws, no resampling."""
I_OMEGA = FEATURES.index("omega/omega_max")


@pytest.fixture(scope="module")
def q64(small_table):
    return QFunction(copy.deepcopy(small_table).double())  # .double() works in place: copy the session table


@pytest.fixture(scope="module")
def base64(q64):
    return BoltzmannPolicy(q64)


@pytest.fixture
def scene():
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0], [2.0, -1.0, 2.0, 0.3], [1.0, 5.0, -2.5, 0.0]], dtype=torch.float64)
    g = torch.tensor([[4.0, 1.0, 0.0], [-3.0, 2.0, 1.0], [0.0, -4.0, -1.5], [12.0, -9.0, 3.0]], dtype=torch.float64)
    return z, g[None].expand(3, 4, 3)


def random_mlp(seed: int, scale: float = 0.3, hidden=(16,)) -> ResidualMLP:
    """A fixed nonzero residual: random hidden layers and a random last layer."""
    m = ResidualMLP(hidden=hidden, seed=seed, dtype=torch.float64)
    g = torch.Generator().manual_seed(seed + 1000)
    with torch.no_grad():
        m.net[-1].weight.copy_(torch.randn(m.net[-1].weight.shape, generator=g, dtype=torch.float64) * scale)
    return m


class LeftTurnBonus(torch.nn.Module):
    """A hand-made residual: ``r = c * omega / omega_max`` seconds (turning left is worth more)."""

    n_features = len(FEATURES)

    def __init__(self, c: float = 0.3):
        super().__init__()
        self.c = c

    def forward(self, f):
        return self.c * f[..., I_OMEGA]


# -- features and the network -----------------------------------------------------------------
def test_features_hand_computed():
    nxt = torch.tensor([[[-3.0, 4.0, 0.0, 1.1]]], dtype=torch.float64)  # d = 5, heading +x
    u = torch.tensor([[0.75, -0.5]], dtype=torch.float64)
    f = residual_features(nxt, u)[0, 0]
    ds = math.sqrt(25 + 0.05**2)
    expect = [-0.5, 4 / 6, math.log(6.0), 0.0, 1.0, -4 / ds, 3 / ds, 0.5, 0.5, -0.5]
    assert f.shape == (len(FEATURES),)
    assert_close(f, expect, atol=1e-12)


def test_features_bearing_is_the_angle_to_the_goal():
    # the person at (-2, 0) facing +y: the goal (origin) lies 90 degrees to the right
    f = residual_features(
        torch.tensor([[-2.0, 0.0, math.pi / 2, 0.0]], dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64)
    )[0]
    sin_b, cos_b = f[FEATURES.index("sin(bearing)")], f[FEATURES.index("cos(bearing)")]
    assert_close(torch.atan2(sin_b, cos_b), -math.pi / 2, atol=1e-12)


def test_untrained_mlp_is_exactly_zero_and_seeded():
    x = torch.randn(7, 35, len(FEATURES), generator=torch.Generator().manual_seed(0)) * 10
    m = ResidualMLP()
    assert torch.equal(m(x), torch.zeros(7, 35))
    a, b, c = ResidualMLP(seed=3), ResidualMLP(seed=3), ResidualMLP(seed=4)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    assert not torch.equal(a.net[0].weight, c.net[0].weight)
    with pytest.raises(ValueError, match="features"):
        m(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="activation"):
        ResidualMLP(activation="gelu6")


# -- the policy ------------------------------------------------------------------------------------
@pytest.mark.parametrize("beta,gamma", [(0.0, 0.9), (0.1, 0.99), (10.0, 0.9), (10.0, 1.0), (100.0, 0.99)])
def test_zero_residual_reproduces_the_policy(q64, base64, scene, beta, gamma):
    z, g = scene
    rp = ResidualPolicy(q64)
    assert_close(rp(z[:, None], g, beta, gamma), base64(z[:, None], g, beta, gamma), atol=1e-12, rtol=0)
    betas = torch.tensor([beta, 1.0], dtype=torch.float64)
    gammas = torch.tensor([gamma, 0.95], dtype=torch.float64)
    assert_close(rp.log_probs_grid(z, g, betas, gammas), base64.log_probs_grid(z, g, betas, gammas), atol=1e-12, rtol=0)


def test_residual_policy_closed_form(q64, scene):
    z, g = scene
    res = random_mlp(1)
    rp = ResidualPolicy(q64, res)
    # independent route: step every control, move into the goal frame, features, softmax of beta (Q + r)
    nxt = step(z[:, None, None, :], q64.controls, q64.h).expand(3, 4, 35, 4)
    r = res(residual_features(to_goal_frame(nxt, g[:, :, None, :]), q64.controls))  # (3, 4, 35)
    assert r.abs().max() > 0.05
    for beta, gamma in ((3.0, 0.9), (10.0, 0.99), (0.1, 1.0)):
        qv = q64(z[:, None], g, gamma)
        expect = torch.log_softmax(beta * (qv + r), -1)
        assert_close(rp(z[:, None], g, beta, gamma), expect, atol=1e-10)
    betas = torch.tensor([0.1, 10.0], dtype=torch.float64)
    gammas = torch.tensor([0.9, 0.99], dtype=torch.float64)
    assert_grid_matches_calls(rp, z, g, betas, gammas, atol=1e-10)
    # per-particle betas and gammas (the PF's call) broadcast like the base policy's
    bt = torch.tensor([[0.1, 10.0, 3.0, 1.0]] * 3, dtype=torch.float64)
    out = rp(z[:, None].expand(3, 4, 4), g, bt, 0.99)
    assert_close(out[1, 2], rp(z[1], g[1, 2], 3.0, 0.99), atol=1e-12)


def test_residual_is_invariant_to_rigid_motions(q64, scene):
    z, g = scene
    rp = ResidualPolicy(q64, random_mlp(2))
    a, dx, dy = 0.7, 3.0, -2.0
    c, s = math.cos(a), math.sin(a)

    def move(p):
        x, y = p[..., 0], p[..., 1]
        out = p.clone()
        out[..., 0], out[..., 1] = c * x - s * y + dx, s * x + c * y + dy
        out[..., 2] = torch.remainder(p[..., 2] + a + math.pi, 2 * math.pi) - math.pi
        return out

    assert_close(rp.residual_values(move(z)[:, None], move(g)), rp.residual_values(z[:, None], g), atol=1e-10)


def test_zero_residual_filter_and_predictors_match(q64, base64):
    gen = torch.Generator().manual_seed(3)
    starts, goals = random_scenarios(4, gen, region=5.0, min_goal_distance=2.0, dtype=torch.float64)
    batch = simulate(base64, starts, goals, 10.0, 0.99, t_max=2.0, generator=4)
    rp = ResidualPolicy(q64)
    cfg = FilterConfig(n_goals=12)
    ra = run_filter(base64, batch.states, batch.controls, batch.state_mask, cfg, generator=5)
    rb = run_filter(rp, batch.states, batch.controls, batch.state_mask, cfg, generator=5)
    assert_close(rb.belief.log_w, ra.belief.log_w, atol=1e-12, rtol=0)
    assert_close(rb.belief.goals, ra.belief.goals, atol=1e-12, rtol=0)
    last = batch.states[torch.arange(4), batch.lengths]
    pa = predict_pf(base64, last, ra.belief, 5, n_particles=30, generator=6)
    pb = predict_pf(rp, last, rb.belief, 5, n_particles=30, generator=6)
    for k in pa:
        assert_close(pb[k].states, pa[k].states, atol=1e-12, rtol=0)
    ba = predict_bf(base64, last[:2], ra.belief.index(torch.arange(2)), 2)
    bb = predict_bf(rp, last[:2], rb.belief.index(torch.arange(2)), 2)
    assert_close(bb.log_w, ba.log_w, atol=1e-12, rtol=0)


def test_synthetic_people_follow_the_residual(q64, base64):
    """simulate() with a ResidualPolicy: a left-turn bonus makes people turn left."""
    gen = torch.Generator().manual_seed(0)
    starts, goals = random_scenarios(40, gen, dtype=torch.float64)
    left = ResidualPolicy(q64, LeftTurnBonus(0.3))
    w_left = simulate(left, starts, goals, 10.0, 0.99, t_max=3.0, generator=1).controls[..., 0]
    w_base = simulate(base64, starts, goals, 10.0, 0.99, t_max=3.0, generator=1).controls[..., 0]
    assert float(w_left.mean()) > float(w_base.mean()) + 0.3


# -- likelihoods -----------------------------------------------------------------------------------
def _tiny_data(policy, n=3, t_max=1.6, seed=0, k_decoys=2):
    gen = torch.Generator().manual_seed(seed)
    starts, goals = random_scenarios(n, gen, dtype=torch.float64)
    batch = simulate(policy, starts, goals, 10.0, 0.99, t_max=t_max, generator=seed + 1)
    _, decoys = random_scenarios(n * k_decoys, gen, dtype=torch.float64)
    cand = torch.cat([goals[:, None], decoys.reshape(n, k_decoys, 3)], 1)
    return ControlData(batch.states, batch.controls, batch.state_mask, cand)


def test_marginal_likelihood_matches_explicit_sum(q64):
    rp = ResidualPolicy(q64, random_mlp(5))
    data = _tiny_data(rp)
    cfg = FilterConfig(betas=(0.1, 10.0), gammas=(0.9, 0.99), gamma_prior=(0.25, 0.75))
    got = marginal_control_log_likelihood(rp, data, cfg)
    omegas = torch.unique(q64.controls[:, 0])
    accels = torch.unique(q64.controls[:, 1])
    for b in range(data.batch_size):  # reference: loops over everything, policy calls one hypothesis at a time
        terms = []
        for k in range(data.goals.shape[1]):
            for _ib, beta in enumerate(cfg.betas):
                for ig, gamma in enumerate(cfg.gammas):
                    lp = math.log(1 / 3) + math.log(0.5) + math.log(cfg.gamma_prior[ig])
                    for t in range(data.states.shape[1] - 1):
                        if not (data.mask[b, t] and data.mask[b, t + 1]):
                            continue
                        with torch.no_grad():
                            p = rp(data.states[b, t], data.goals[b, k], beta, gamma).exp()
                        w, a = data.controls[b, t].tolist()
                        i, j = int((omegas - w).abs().argmin()), int((accels - a).abs().argmin())
                        lp += math.log(float(p[i * len(accels) + j]))  # simulated controls are grid controls
                    terms.append(lp)
        assert_close(got[b], torch.logsumexp(torch.tensor(terms, dtype=torch.float64), 0), atol=1e-9)


def test_online_likelihood_is_the_chain_rule_of_the_marginal(q64):
    """Without particle moves, sum_t log p(u_t | u_<t) under the filter = log p(u_1..T)."""
    rp = ResidualPolicy(q64, random_mlp(6))
    data = _tiny_data(rp, n=3, seed=2)
    cfg = FilterConfig(**STILL)
    on = online_control_log_likelihood(
        rp, data.states, data.controls, data.mask, cfg, generator=0, goal_candidates=data.goals
    )
    assert on.shape == (3, data.states.shape[1] - 1)
    assert_close(on.sum(1), marginal_control_log_likelihood(rp, data, cfg), atol=1e-9)


def test_pyro_model_uses_the_residual(q64):
    from navintent_torch.offline.exact import pyro_log_evidence
    from navintent_torch.offline.model import make_problem

    rp = ResidualPolicy(q64, random_mlp(7))
    data = _tiny_data(rp, n=2, seed=4)
    grid = data.goals[0]  # one shared grid for the Pyro model
    shared = ControlData(data.states, data.controls, data.mask, grid.expand(2, *grid.shape))
    prob = make_problem(
        rp, data.states, data.controls, data.control_mask, grid, torch.tensor([0.1, 10.0]), torch.tensor([0.9, 0.99])
    )
    expect = marginal_control_log_likelihood(rp, shared, FilterConfig()).sum()
    assert_close(pyro_log_evidence(prob), float(expect), atol=1e-6)
    base_prob = make_problem(
        BoltzmannPolicy(q64),
        data.states,
        data.controls,
        data.control_mask,
        grid,
        torch.tensor([0.1, 10.0]),
        torch.tensor([0.9, 0.99]),
    )
    assert abs(pyro_log_evidence(base_prob) - pyro_log_evidence(prob)) > 1e-3  # the switch changes the model


# -- fitting ---------------------------------------------------------------------------------------------
def _synthetic_split(truth_policy, n_train=24, n_val=8, n_test=16, t_max=5.0):
    gen = torch.Generator().manual_seed(11)
    n = n_train + n_val + n_test
    starts, goals = random_scenarios(n, gen, dtype=torch.float64)
    batch = simulate(truth_policy, starts, goals, 10.0, 0.99, t_max=t_max, generator=12)
    _, decoys = random_scenarios(n * 3, gen, dtype=torch.float64)
    cand = torch.cat([goals[:, None], decoys.reshape(n, 3, 3)], 1)  # the true goal among 4 candidates
    sm = batch.state_mask

    def part(sl):
        return ControlData(batch.states[sl], batch.controls[sl], sm[sl], cand[sl])

    return part(slice(0, n_train)), part(slice(n_train, n_train + n_val)), part(slice(n_train + n_val, n))


@pytest.mark.parametrize("truth", ["left-turn bonus", "random MLP"])
def test_fit_recovers_a_known_residual(q64, base64, truth):
    true_res = LeftTurnBonus(0.3) if truth == "left-turn bonus" else random_mlp(21, scale=0.4)
    true_pol = ResidualPolicy(q64, true_res)
    train, val, test = _synthetic_split(true_pol, 12, 6, 10, t_max=3.0)
    cfg = FitConfig(epochs=30, patience=5, batch_size=4, lr=1e-2, seed=0)
    res, hist = fit_residual(base64, train, val, cfg, progress=False)
    # the fit's own losses agree with the independent likelihood code (before and after training)
    assert_close(hist["val"][0], -float(marginal_control_log_likelihood(base64, val).sum()) / val.n_controls, atol=1e-9)
    fitted = ResidualPolicy(q64, res)
    assert_close(
        hist["best_val"], -float(marginal_control_log_likelihood(fitted, val).sum()) / val.n_controls, atol=1e-9
    )
    assert hist["best_val"] < hist["val"][0]

    def held_out(p):
        return float(marginal_control_log_likelihood(p, test).sum()) / test.n_controls

    l_base, l_true, l_fit = held_out(base64), held_out(true_pol), held_out(fitted)
    assert l_true > l_base + 0.05  # the residual matters
    assert (l_fit - l_base) / (l_true - l_base) > 0.6, (l_base, l_fit, l_true)


def test_fit_is_reproducible_and_plots(q64, base64, tmp_path):
    train, val, _ = _synthetic_split(ResidualPolicy(q64, LeftTurnBonus(0.3)), 6, 3, 1, t_max=2.0)
    cfg = FitConfig(epochs=3, batch_size=2, seed=7)
    a, ha = fit_residual(base64, train, val, cfg, progress=False)
    b, hb = fit_residual(base64, train, val, cfg, progress=False)
    assert ha["train"] == hb["train"] and ha["val"] == hb["val"]
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    assert len(ha["epoch"]) == 4 and ha["epoch"][0] == 0
    assert plot_loss_curves(ha, tmp_path / "loss.png").stat().st_size > 1000


def test_control_data_rejects_bad_input():
    s = torch.zeros(2, 5, 4)
    c = torch.zeros(2, 4, 2)
    m = torch.ones(2, 5, dtype=torch.bool)
    g = torch.zeros(2, 3, 3)
    with pytest.raises(ValueError, match="controls must be"):
        ControlData(s, torch.zeros(2, 5, 2), m, g)
    bad = s.clone()
    bad[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="window 1, step 2"):
        ControlData(bad, c, m, g)
    m2 = m.clone()
    m2[1, 2:] = False
    ControlData(bad, c, m2, g)  # NaN only at an invalid state: fine
    with pytest.raises(ValueError, match="goal candidate"):
        ControlData(s, c, m, g, torch.zeros(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="goals must be"):
        ControlData(s, c, m, torch.zeros(2, 3))


def test_filter_belief_windows_match_the_online_likelihood(q64, base64):
    """Per-step hypotheses from the base filter: their likelihood under the base policy is the
    filter's own online predictive likelihood, and the fit's epoch-0 loss is that number."""
    gen = torch.Generator().manual_seed(8)
    starts, goals = random_scenarios(3, gen, region=5.0, min_goal_distance=2.0, dtype=torch.float64)
    batch = simulate(ResidualPolicy(q64, LeftTurnBonus(0.3)), starts, goals, 10.0, 0.99, t_max=2.4, generator=9)
    tracks = batch.to_tracks("sim", heading_std=0.0)
    cfg = FilterConfig(n_goals=10)
    w = filter_windows(base64, tracks, window=5, config=cfg, seed=3)
    assert w.per_step and w.goals.dim() == 4 and w.log_w.shape[2:] == (10, 2, 2)
    assert w.n_controls == int(batch.lengths.sum())
    assert_close(torch.logsumexp(w.log_w.flatten(2), -1)[w.control_mask], 0.0, atol=1e-9)
    online = online_control_log_likelihood(base64, batch.states, batch.controls, batch.state_mask, cfg, generator=3)
    assert_close(marginal_control_log_likelihood(base64, w, cfg).sum(), online.sum(), atol=1e-9)
    _, hist = fit_residual(
        base64,
        w,
        w,
        FitConfig(epochs=2, batch_size=4, filter=cfg, seed=3),
        online_val=(batch.states, batch.controls, batch.state_mask),
        progress=False,
    )
    assert_close(hist["val"][0], -float(online.sum()) / w.n_controls, atol=1e-9)
    assert hist["val"][-1] < hist["val"][0]
    # early stopping on the online criterion: epoch 0 is the TTR-only filter run with the fit's seed
    assert hist["criterion"] == "online" and len(hist["val_online"]) == 3
    assert_close(hist["val_online"][0], -float(online.sum()) / w.n_controls, atol=1e-9)
    assert hist["best_val_online"] <= min(hist["val_online"]) + 1e-4
    with pytest.raises(ValueError, match="betas"):
        marginal_control_log_likelihood(base64, w, FilterConfig(betas=(1.0,)))
    with pytest.raises(ValueError, match="log_w must be"):
        ControlData(w.states, w.controls, w.mask, w.goals, log_w=w.log_w[:, :, :3])


# -- hindsight goals and windows ---------------------------------------------------------------------
def _track_states(speeds, headings):
    T = len(speeds)
    x = torch.arange(T, dtype=torch.float64)
    th = torch.tensor(headings, dtype=torch.float64)
    return torch.stack([x, -x, th, torch.tensor(speeds, dtype=torch.float64)], 1)


def test_hindsight_stops_hand_made_track():
    # h = 0.2 s, min 1 s -> 5 slow states; slow runs at 3..7 (5 states: a stop), 10..12 (too short), 15..19 (end)
    v = [1, 1, 1, 0, 0, 0, 0, 0, 1, 1, 0, 0, 0, 1, 1, 0, 0, 0, 0, 0]
    th = [0.1 * i for i in range(20)]
    s = _track_states(v, th)
    stops = hindsight_stops(s, 0.2)
    assert_close(stops, [[3.0, -3.0, 0.2], [15.0, -15.0, 1.4]], atol=1e-12)  # headings of states 2 and 14
    walking_end = hindsight_stops(s[:15], 0.2)  # ends while walking: the end is a goal
    assert_close(walking_end, [[3.0, -3.0, 0.2], [14.0, -14.0, 1.4]], atol=1e-12)
    assert hindsight_stops(s[:15], 0.2, include_end=False).shape == (1, 3)
    # with 2 s no run is a stop; the track ends standing, so its end pose has the last walking heading
    assert_close(hindsight_stops(s, 0.2, min_duration=2.0), [[19.0, -19.0, 1.4]], atol=1e-12)


def test_pool_goals_clusters_with_circular_mean_headings():
    p = torch.tensor(
        [[0.0, 0.0, math.pi - 0.1], [0.1, 0.0, -math.pi + 0.1], [5.0, 5.0, 0.5], [5.1, 5.0, 0.7]], dtype=torch.float64
    )
    assert torch.equal(pool_goals(p, 4), p)
    k = pool_goals(p, 2)
    k = k[k[:, 0].argsort()]
    assert_close(k[:, :2], [[0.05, 0.0], [5.05, 5.0]], atol=1e-9)
    assert_close(torch.cos(k[0, 2]), -1.0, atol=1e-9)  # the mean of pi - 0.1 and -pi + 0.1 is pi, not 0
    assert_close(k[1, 2], 0.6, atol=1e-9)


def test_control_windows_cover_every_control_once():
    from navintent_torch.data import Track

    def track(name, rec, T, x0):
        s = torch.zeros(T, 4, dtype=torch.float64)
        s[:, 0] = x0 + 0.2 * torch.arange(T, dtype=torch.float64)
        s[:, 3] = 1.0
        return Track(
            states=s,
            controls=torch.zeros(T - 1, 2, dtype=torch.float64),
            times=0.2 * torch.arange(T, dtype=torch.float64),
            h=0.2,
            heading_reliable=torch.ones(T, dtype=torch.bool),
            heading_std=torch.zeros(T, dtype=torch.float64),
            name=name,
            source="test",
            recording=rec,
        )

    tracks = [track("a", "r1", 30, 0.0), track("b", "r1", 7, 10.0), track("c", "r2", 2, 20.0)]
    w = control_windows(tracks, window=10)
    assert w.n_controls == 29 + 6 + 1
    assert w.batch_size == 4 + 1 + 1  # 29 controls -> windows of 9, 9, 9, 2
    assert w.names[:2] == ["a@0", "a@9"]
    assert_close(w.states[1, 0], tracks[0].states[9])  # windows share their boundary state
    # candidates: the end of each track of the recording (nobody stops), padded per recording
    assert w.goals.shape[1] == 2 and w.goal_mask[:5].all() and w.goal_mask[5].tolist() == [True, False]
    assert_close(w.goals[5, 0, :2], [20.2, 0.0])
    with pytest.raises(ValueError, match="no goal candidates"):
        control_windows(tracks, 10, goals={"r1": torch.zeros(1, 3, dtype=torch.float64)})


# -- checkpoints ----------------------------------------------------------------------------------------
@pytest.fixture
def saved(tmp_path, q64):
    res = random_mlp(9, hidden=(8, 8))
    path = save_residual(
        tmp_path / "r.pt",
        res,
        q64.table,
        q64.h,
        q64.controls,
        {"dataset": "synthetic", "seed": 9, "final_losses": {"val": 1.5}},
    )
    return path, res


def test_checkpoint_round_trip(saved, q64, scene):
    path, res = saved
    assert path.stat().st_size < 1_000_000
    loaded, info = load_residual(path, q64.table, h=q64.h, controls=q64.controls)
    assert (
        loaded.architecture()
        == res.architecture()
        == {"class": "ResidualMLP", "n_features": len(FEATURES), "hidden": [8, 8], "activation": "tanh"}
    )
    assert all(torch.equal(p, q) for p, q in zip(loaded.state_dict().values(), res.state_dict().values()))
    assert info["meta"]["seed"] == 9 and info["table"]["key"] == q64.table.settings.key()
    assert info["features"] == list(FEATURES) and not any(p.requires_grad for p in loaded.parameters())
    z, g = scene
    a = ResidualPolicy(q64, res)
    b = ResidualPolicy.from_checkpoint(path, q64)
    assert_close(
        b.log_probs_grid(z, g, torch.tensor([10.0]), torch.tensor([0.99])),
        a.log_probs_grid(z, g, torch.tensor([10.0]), torch.tensor([0.99])),
        atol=0,
        rtol=0,
    )


def _tamper(path, rechecksum=True, **changes):
    """Change a saved checkpoint; with ``rechecksum`` the checksum is made to match again (a
    consistent file written by other code), so the checks behind the checksum are reached."""
    p = torch.load(path, weights_only=True)
    for k, v in changes.items():
        if callable(v):
            v(p)
        else:
            p[k] = v
    if rechecksum:
        p["sha256"] = payload_checksum(p)
    torch.save(p, path)


def _bump_weight(p):
    p["state_dict"]["net.0.weight"][0, 0] += 1.0


def _nan_weight(p):
    p["state_dict"]["net.0.weight"][0, 0] = float("nan")


def _other_hidden(p):
    p["architecture"]["hidden"] = [16, 8]


def _drop_layer(p):
    p["architecture"]["hidden"] = [8]


@pytest.mark.parametrize(
    "change,match",
    [
        (dict(format="something-else"), "not a navintent value-residual"),
        (dict(version=99), "version 99"),
        (dict(features=["x", "y"]), "features"),
        (dict(feature_version=0), "features"),
        (dict(table={"key": "0123456789ab", "settings": {"n_xy": 3}}), "TTR table 0123456789ab"),
        (dict(h=0.4), "h = 0.4"),
        (dict(mod=_bump_weight, rechecksum=False), "checksum"),
        (dict(h=0.4, rechecksum=False), "checksum"),
        (dict(meta={"seed": 1}, rechecksum=False), "checksum"),
        (dict(mod=_nan_weight), "NaN or infinite"),
        (dict(mod=_other_hidden), "do not fit the recorded architecture"),
        (dict(mod=_drop_layer), "do not fit the recorded architecture"),
    ],
)
def test_mismatched_checkpoints_are_refused(saved, q64, change, match):
    path, _ = saved
    change = dict(change)
    mod = change.pop("mod", None)
    if mod is not None:
        change["_"] = mod
    _tamper(path, **change)
    with pytest.raises(CheckpointError, match=match):
        load_residual(path, q64.table, h=q64.h, controls=q64.controls)


def test_single_bit_flips_never_load_altered(saved, q64, tmp_path):
    """Every byte of what is loaded is checksummed: a checkpoint with one bit flipped anywhere either
    is refused or loads exactly the original metadata and weights (a flip in bytes the loader never
    reads), never something else. (Before the whole-payload checksum, flips in the metadata loaded.)"""
    path, _ = saved
    ref_res, ref_info = load_residual(path)
    raw = bytearray(path.read_bytes())
    gen = torch.Generator().manual_seed(0)
    positions = torch.randint(0, len(raw) * 8, (150,), generator=gen).tolist()
    refused = 0
    for bit in positions:
        flipped = bytearray(raw)
        flipped[bit // 8] ^= 1 << (bit % 8)
        f = tmp_path / "flip.pt"
        f.write_bytes(bytes(flipped))
        try:
            res, info = load_residual(f)
        except CheckpointError:
            refused += 1
            continue
        info.pop("path")
        want = dict(ref_info)
        want.pop("path")
        assert info == want, f"bit {bit}: the metadata changed and loaded"
        assert all(torch.equal(a, b) for a, b in zip(res.state_dict().values(), ref_res.state_dict().values())), (
            f"bit {bit}: the weights changed and loaded"
        )
    assert refused > 100  # most of the file is read; flips there are found


def test_non_finite_weights_are_neither_saved_nor_loaded(saved, q64, tmp_path):
    path, res = saved
    bad = copy.deepcopy(res)
    with torch.no_grad():
        next(bad.parameters()).view(-1)[0] = float("inf")
    with pytest.raises(ValueError, match="NaN or inf"):
        save_residual(tmp_path / "bad.pt", bad, q64.table, q64.h, q64.controls)
    assert not (tmp_path / "bad.pt").exists() and not (tmp_path / "bad.pt.tmp").exists()


def test_other_table_step_controls_and_bad_files_are_refused(saved, q64, tmp_path):
    path, _ = saved
    other = TTRTable(torch.zeros(TTRConfig(n_xy=5, n_theta=4, n_v=2).shape), TTRConfig(n_xy=5, n_theta=4, n_v=2))
    with pytest.raises(CheckpointError, match=f"the table in use is {other.settings.key()}"):
        ResidualPolicy.from_checkpoint(path, QFunction(other))
    with pytest.raises(CheckpointError, match="h = 0.4 s"):
        ResidualPolicy.from_checkpoint(path, QFunction(q64.table, h=0.4))
    with pytest.raises(CheckpointError, match="control set"):
        load_residual(path, q64.table, controls=q64.controls[:10])
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="cannot read"):
        load_residual(junk)
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="cannot read"):
        load_residual(trunc)
    with pytest.raises(FileNotFoundError):
        load_residual(tmp_path / "missing.pt")
    with pytest.raises(TypeError, match="ResidualMLP"):
        save_residual(tmp_path / "x.pt", LeftTurnBonus(), q64.table, q64.h, q64.controls)


# -- command line --------------------------------------------------------------------------------------------
def test_cli_registers_fit_residual_and_reports_missing_data(tmp_path, capsys):
    from navintent_torch.cli import build_parser, main

    args = build_parser().parse_args(["fit-residual", "--data", "x", "--out", "y.pt", "--epochs", "3"])
    assert args.epochs == 3 and args.split == 0.7
    rc = main(["fit-residual", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r.pt"), "--quiet"])
    assert rc == 2 and "not found" in capsys.readouterr().err


@pytest.mark.skipif(not (DATA / "sfu_store_nav").is_dir(), reason=f"SFU-Store-Nav data not found at {DATA}")
def test_fit_residual_command_on_sfu_store_nav(tmp_path, small_table):
    from navintent_torch.learn.fit import fit_residual_command

    out = tmp_path / "res.pt"
    # small sizes: the first 30 % only, one epoch, hindsight-stop windows (the filter-belief objective is
    # tested on synthetic data above)
    info = fit_residual_command(
        "sfu-store-nav",
        str(DATA / "sfu_store_nav"),
        str(out),
        split=0.3,
        epochs=1,
        goals="stops",
        progress=False,
        table=small_table,
    )
    assert out.exists() and info["bytes"] < 1_000_000 and Path(info["loss_plot"]).exists()
    res, meta = load_residual(out, small_table, h=0.2)
    sp = meta["meta"]["split"]
    assert sp["fit_fraction"] == 0.3 and sp["goals"] == "stops" and sp["n_train_controls"] > sp["n_val_controls"] > 0
    fl = meta["meta"]["final_losses"]
    assert fl["val_online"] <= fl["val_online_ttr_only"] and fl["unit"] == "nats per control"
    with pytest.raises(CheckpointError, match="TTR table"):
        load_residual(
            out,
            TTRTable(torch.zeros(TTRConfig(n_xy=5, n_theta=4, n_v=2).shape), TTRConfig(n_xy=5, n_theta=4, n_v=2)),
        )


def test_residual_advantages_in_goal_frame_grid_and_world_agree(q64, scene):
    """With a nonzero residual, the goal-frame, grid and world-frame advantages are one function,
    and its log-softmax is the documented policy log_softmax(beta (Q_TTR + r))."""
    z, g = scene
    rp = ResidualPolicy(q64, random_mlp(3, scale=0.5))
    gammas = torch.tensor([0.9, 0.99], dtype=torch.float64)
    grid = rp.advantages_grid(z, g, gammas)
    for k, c in enumerate(gammas.tolist()):
        world = rp.advantages(z[:, None], g, c)
        assert_close(grid[:, :, k], world, atol=1e-12)
        assert_close(rp.advantages_local(to_goal_frame(z[:, None], g), c), world, atol=1e-9)
        val = q64(z[:, None], g, c) + rp.residual_values(z[:, None], g)
        assert_close(rp(z[:, None], g, 2.0, c), torch.log_softmax(2.0 * val, -1), atol=1e-10)
    assert (grid.amax(-1) == 0).all()


def test_filter_update_with_a_residual_that_requires_grad(q64, scene):
    """The update runs without autograd, so a trainable residual (parameters requiring grad) works
    and gives the numbers of a no-grad run."""
    from navintent_torch.inference.filter import IntentFilter

    z, g = scene
    rp = ResidualPolicy(q64, random_mlp(2))
    assert any(p.requires_grad for p in rp.residual.parameters())
    filt = IntentFilter(rp, FilterConfig(**STILL))
    bel = filt.init(z, goal_candidates=g)
    a = filt.update(bel, z, torch.tensor([3, 17, 30]), generator=0)
    with torch.no_grad():
        b = filt.update(bel, z, torch.tensor([3, 17, 30]), generator=0)
    assert not a.log_w.requires_grad
    assert_close(a.log_w, b.log_w, atol=0)
    # and the residual's own grid is differentiable in its parameters
    lp = rp.log_probs_grid(z, g, torch.tensor([1.0], dtype=torch.float64), torch.tensor([0.9], dtype=torch.float64))
    lp[..., 0].sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in rp.residual.parameters())
