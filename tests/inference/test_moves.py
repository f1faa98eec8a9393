"""Resample-move (navintent_torch.inference.moves): the window's likelihood against the offline
observation terms, the Metropolis-Hastings target against an exact grid posterior, bookkeeping,
batching and the settings' checks."""

import copy
import math
from dataclasses import replace

import pytest
import torch

from navintent_torch.data.synthetic import make_dataset
from navintent_torch.inference.belief import Belief
from navintent_torch.inference.filter import FilterConfig, IntentFilter, run_filter
from navintent_torch.inference.moves import MoveConfig, move_goals, window_log_likelihood
from navintent_torch.inference.rng import TrajectoryRNG
from navintent_torch.model.habit import HabitConfig, HabitPrior
from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.model.value import QFunction
from navintent_torch.offline.model import make_goal_grid, observation_terms
from navintent_torch.testing import assert_close

STILL = dict(walk_sigma=(0.0, 0.0, 0.0), zeta_threshold=math.inf, ess_fraction=0.0)


@pytest.fixture(scope="module")
def policy64(small_table):
    return BoltzmannPolicy(QFunction(copy.deepcopy(small_table).double()))


@pytest.fixture(scope="module")
def habit_policy64(policy64):
    """The same value with a random Markov habit prior in two speed bins."""
    U = policy64.controls.shape[0]
    g = torch.Generator().manual_seed(3)
    lt = torch.log_softmax(torch.randn(2, U + 1, U, generator=g, dtype=torch.float64), -1)
    return BoltzmannPolicy(policy64.q, habit=HabitPrior(lt, policy64.controls, HabitConfig("markov", (0.8,))))


@pytest.fixture(scope="module")
def data(policy64):
    return make_dataset(4, seed=21, fixed=(10.0, 0.99), policy=policy64, t_max=4.0, region=5.0, min_goal_distance=2.0)


def _goal_cells():
    xs = torch.linspace(-1.0, 5.0, 4, dtype=torch.float64)
    return make_goal_grid(xs, xs, torch.tensor([-2.0, 0.5, 2.5], dtype=torch.float64))


@pytest.mark.parametrize("continuous", [True, False], ids=["continuous", "indices"])
@pytest.mark.parametrize("window", [3, 40], ids=["short", "whole"])
def test_window_likelihood_is_the_offline_observation_terms(habit_policy64, data, continuous, window):
    """The filter's window holds exactly the last ``window`` observed steps: their likelihood under any
    goal equals the offline terms (its own time loop, habit context and corner weights) summed over them."""
    pol = habit_policy64
    controls = (
        data.controls + 0.13 * torch.tensor([1.0, -0.7], dtype=torch.float64) if continuous else data.control_indices
    )
    if continuous:
        controls = controls.clamp(-1.5, 1.5)
        controls[..., 1] = controls[..., 1].clamp(-1.0, 1.0)
    lengths = data.lengths + 1
    cfg = FilterConfig(**STILL, moves=MoveConfig(window=window))
    run = run_filter(pol, data.states, controls, lengths, cfg, generator=0)
    bel = run.belief
    assert bel.window == window
    cells = _goal_cells()
    B, T = data.states.shape[:2]
    got = window_log_likelihood(pol, bel, cells.expand(B, *cells.shape))
    cmask = run.mask[:, :-1] & run.mask[:, 1:]
    terms = observation_terms(pol, data.states, controls, cmask, cells, bel.betas, bel.gammas)
    # the last `window` observed steps of each trajectory
    rank = cmask.flip(1).cumsum(1).flip(1)  # steps from the end among the observed ones
    keep = cmask & (rank <= window)
    want = (terms.log_lik * keep[..., None, None, None]).sum(1)
    assert_close(got, want, atol=1e-9, rtol=1e-9)
    assert int(bel.window_valid.sum()) == int(keep.sum())
    if window < 10:
        assert int(keep.sum()) < int(cmask.sum())  # the window really drops old steps


def _posterior_on_grid(pol, bel, radius, centre, step=0.1):
    """Exact target of the moves for one person: flat on the disc, the window's likelihood, the
    (beta, gamma) prior; its mean goal position and P(beta) on a fine grid (every heading)."""
    xs = torch.arange(-radius, radius + 1e-9, step, dtype=torch.float64)
    hs = torch.arange(-math.pi, math.pi, math.pi / 8, dtype=torch.float64)
    grid = make_goal_grid(xs + float(centre[0]), xs + float(centre[1]), hs)
    grid = grid[(grid[:, :2] - centre[:2]).norm(dim=-1) <= radius]
    ll = window_log_likelihood(pol, bel, grid[None])[0]  # (K, Nb, Ng)
    lj = ll + FilterConfig().log_prior(torch.float64)
    lj = lj - torch.logsumexp(lj, dim=(0, 1, 2))
    p_goal = lj.logsumexp(dim=(1, 2)).exp()
    return (p_goal[:, None] * grid[:, :2]).sum(0), lj.logsumexp(dim=(0, 2)).exp()


def test_moves_sample_the_exact_window_posterior(policy64, data):
    """Started from one point, many sweeps of the moves leave the particles distributed as the exact
    posterior given the window (flat goal prior on the disc): mean goal position and P(beta), from a
    fine grid, within Monte Carlo error."""
    pol, b, radius = policy64, 1, 3.0
    n = 7
    states = data.states[b : b + 1, : n + 1]
    G = 3000
    start = torch.tensor([[[float(states[0, n, 0]) + 1.0, float(states[0, n, 1]), 0.0]]], dtype=torch.float64)
    cfg = FilterConfig(**STILL, moves=MoveConfig(window=20))
    run = run_filter(
        pol, states, data.control_indices[b : b + 1, :n], None, cfg, generator=0, goal_candidates=start.expand(1, G, 3)
    )
    bel = run.belief  # every particle at `start`, its conditional the exact one there
    mv = MoveConfig(window=20, sweeps=120, step_std=(0.6, 0.6, 0.8), radius=radius)
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(1, mv.sweeps, G, 3, generator=g, dtype=torch.float64)
    unif = torch.rand(1, mv.sweeps, G, generator=g, dtype=torch.float64)
    moved = move_goals(pol, bel, states[:, n], mv, noise, unif)
    mean_xy, p_beta = _posterior_on_grid(pol, bel, radius, states[0, n])
    got_xy = moved.goals[0, :, :2].mean(0)
    spread = moved.goals[0, :, :2].std(0)
    assert float(spread.min()) > 0.3  # the particles left their start
    assert (got_xy - mean_xy).abs().max() < 0.08, (got_xy, mean_xy)
    assert_close(moved.beta_marginal()[0], p_beta, atol=0.03)
    assert ((moved.goals[0, :, :2] - states[0, n, :2]).norm(dim=-1) <= radius + 1e-9).all()
    assert int(moved.moves[0]) > 0
    # the goal marginal is kept (uniform here) and the belief stays normalized
    assert_close(moved.goal_marginal()[0], torch.full((G,), 1.0 / G, dtype=torch.float64), atol=1e-12)


def test_a_move_with_zero_step_changes_nothing(habit_policy64, data):
    pol = habit_policy64
    cfg = FilterConfig(walk_sigma=(0.2, 0.2, 0.1), zeta_threshold=math.inf, moves=MoveConfig(window=4))
    run = run_filter(pol, data.states, data.control_indices, data.lengths + 1, cfg, generator=1)
    bel = run.belief
    B, G = bel.goals.shape[:2]
    mv = MoveConfig(window=4, sweeps=3, step_std=(0.0, 0.0, 0.0))
    out = move_goals(
        pol,
        bel,
        data.states[:, 0],
        mv,
        torch.randn(B, 3, G, 3, dtype=torch.float64),
        torch.rand(B, 3, G, dtype=torch.float64) * 0.999,
    )
    assert_close(out.goals, bel.goals, atol=0, rtol=0)
    assert_close(out.log_w, bel.log_w, atol=1e-10, rtol=0)
    assert bool((out.moves - bel.moves == 3 * G).all())


def test_moves_follow_resampling(policy64):
    """Filter-level: with moves the resampled rows' particles move (counted), only those, and the belief
    stays normalized; without, none move. (Whether moves find goals better is measured by
    experiments/synthetic_inference.py, not asserted here.)"""
    data = make_dataset(12, seed=5, fixed=(10.0, 0.99), policy=policy64, t_max=6.0, region=5.0, min_goal_distance=2.5)
    for w in (0, 15):
        cfg = FilterConfig(n_goals=40, redraw_radii=(1.5, 3.0, 4.5), moves=MoveConfig(window=w, sweeps=3))
        run = run_filter(policy64, data.states, data.control_indices, data.lengths + 1, cfg, generator=2)
        bel = run.belief
        assert_close(torch.logsumexp(bel.log_w, dim=(1, 2, 3)), torch.zeros(12, dtype=torch.float64), atol=1e-9)
        if w:
            assert bool(((bel.moves > 0) == (bel.resamples > 0)).all()) and int(bel.moves.sum()) > 0
        else:
            assert int(bel.moves.sum()) == 0


def test_batch_equals_single_runs_with_moves(policy64, data):
    cfg = FilterConfig(ess_fraction=0.9, moves=MoveConfig(window=6))
    rng = TrajectoryRNG.from_seed(9, len(data))
    run = run_filter(policy64, data.states, data.control_indices, data.lengths + 1, cfg, generator=rng)
    assert int(run.belief.moves.sum()) > 0
    for b in range(len(data)):
        n = int(data.lengths[b]) + 1
        one = run_filter(
            policy64,
            data.states[b : b + 1, :n],
            data.control_indices[b : b + 1, : n - 1],
            None,
            cfg,
            generator=TrajectoryRNG.from_seed(9, len(data)).index([b]),
        )
        assert_close(run.belief.goals[b], one.belief.goals[0], atol=1e-9, rtol=0)
        assert_close(run.belief.log_w[b], one.belief.log_w[0], atol=1e-9, rtol=0)
        assert run.belief.moves[b] == one.belief.moves[0]


def test_masked_rows_keep_their_window(policy64, data):
    filt = IntentFilter(policy64, FilterConfig(moves=MoveConfig(window=3)))
    bel = filt.init(data.states[:, 0], generator=0)
    assert bel.window == 3 and not bool(bel.window_valid.any())
    mask = torch.tensor([True, False, True, False])
    new = filt.update(bel, data.states[:, 0], data.control_indices[:, 0], mask=mask, generator=0)
    assert new.window_valid[:, -1].tolist() == mask.tolist()
    assert_close(new.window_states[mask, -1], data.states[mask, 0], atol=0, rtol=0)
    for name in Belief.WINDOW:
        assert torch.equal(getattr(new, name)[~mask], getattr(bel, name)[~mask])


def test_window_fields_are_checked_and_carried():
    B, G = 2, 3
    kw = dict(
        goals=torch.zeros(B, G, 3),
        log_w=torch.full((B, G, 1, 1), -math.log(G)),
        betas=torch.ones(1),
        gammas=torch.ones(1),
        zeta=torch.zeros(B),
        redraws=torch.zeros(B, dtype=torch.int64),
    )
    bel = Belief(**kw)
    assert bel.window == 0 and bel.window_log_prior.shape == (B, 0, 0)
    with pytest.raises(ValueError, match="come together"):
        Belief(**kw, window_states=torch.zeros(B, 2, 4))
    win = dict(
        window_states=torch.zeros(B, 2, 4),
        window_controls=torch.zeros(B, 2, 4, dtype=torch.int64),
        window_log_weights=torch.zeros(B, 2, 4),
        window_log_prior=torch.zeros(B, 2, 5),
        window_valid=torch.zeros(B, 2, dtype=torch.bool),
    )
    full = Belief(**kw, **win)
    assert full.index([1]).window_log_prior.shape == (1, 2, 5)
    assert full.to(torch.float64).window_valid.dtype == torch.bool
    with pytest.raises(ValueError, match="window_controls must be"):
        Belief(**kw, **{**win, "window_controls": torch.zeros(B, 3, 4, dtype=torch.int64)})
    from navintent_torch.inference.moves import push_window

    step = (torch.zeros(B, 4), torch.zeros(B, 1, dtype=torch.int64), torch.zeros(B, 1))
    with pytest.raises(ValueError, match="no window"):
        push_window(bel, *step, None, torch.ones(B, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"log_prior must be \(2, 5\)"):
        push_window(full, *step, torch.zeros(B, 4), torch.ones(B, dtype=torch.bool))
    pushed = push_window(full, *step, None, torch.tensor([True, False]))
    assert pushed.window_valid[:, -1].tolist() == [True, False] and pushed.window_log_weights[0, -1, 1] == -math.inf


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(window=-1), "window"),
        (dict(window=2, sweeps=0), "sweep"),
        (dict(step_std=(1.0, 1.0)), "step_std"),
        (dict(radius=0.0), "radius"),
        (dict(window=1.5), "window"),
    ],
)
def test_bad_move_config_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MoveConfig(**kwargs)
    with pytest.raises(ValueError, match="moves must be a MoveConfig"):
        FilterConfig(moves={"window": 3})


def test_a_checkpoint_keeps_the_move_settings(small_table, tmp_path):
    from navintent_torch.inference.human_model import HumanModel
    from navintent_torch.learn.model_checkpoints import load_human_model, save_human_model

    base = HumanModel.thesis(small_table)
    assert not base.config.moves.enabled  # the thesis makes no moves
    mv = MoveConfig(window=12, sweeps=3, step_std=(0.4, 0.3, 0.2), radius=7.0)
    model = HumanModel(base.policy, replace(base.config, moves=mv), base.forecast, name="moves")
    back = load_human_model(save_human_model(tmp_path / "m.pt", model), table=small_table, progress=False)
    assert back.config.moves == mv and back.config == model.config


def test_a_redraw_clears_the_window_and_a_renewal_carries_its_evidence(policy64, data):
    """The moves read the window's evidence off each particle's conditional: re-drawn particles (the
    prior) get an empty window; renewed ones get the prior times the window's likelihood."""
    from navintent_torch.inference.proposals import ProposalConfig

    len(data)
    cfg = FilterConfig(
        walk_sigma=(0.0, 0.0, 0.0),
        ess_fraction=0.0,
        zeta_threshold=math.inf,
        proposals=ProposalConfig(refresh_fraction=0.2),
        moves=MoveConfig(window=5),
    )
    filt = IntentFilter(policy64, cfg)
    bel = filt.init(data.states[:, 0], generator=0)
    for t in range(3):
        new = filt.update(bel, data.states[:, t], data.control_indices[:, t], generator=0)
        renewed = ~(new.goals == bel.goals).all(-1)  # (B, G): the particles the renewal replaced
        assert int(renewed.sum(1).min()) == round(0.2 * cfg.n_goals)
        cond = new.log_w - torch.logsumexp(new.log_w, dim=(2, 3), keepdim=True)
        want = window_log_likelihood(policy64, new, new.goals) + cfg.log_prior(torch.float64)
        want = want - torch.logsumexp(want, dim=(2, 3), keepdim=True)
        assert_close(cond[renewed], want[renewed], atol=1e-9, rtol=0)
        bel = new
    # a re-draw at every step: the re-drawn rows' windows are empty, their weights the prior's
    red = IntentFilter(policy64, replace(cfg, zeta_threshold=0.0, proposals=ProposalConfig()))
    b0 = red.init(data.states[:, 0], generator=0)
    b1 = red.update(b0, data.states[:, 0], data.control_indices[:, 0], generator=0)
    redrawn = b1.redraws == 1
    assert int(redrawn.sum()) > 0 and bool((b1.window_valid.any(1) == ~redrawn).all())


def test_a_belief_without_the_window_takes_a_partly_masked_update(policy64, data):
    plain = IntentFilter(policy64, FilterConfig()).init(data.states[:, 0], generator=0)
    filt = IntentFilter(policy64, FilterConfig(moves=MoveConfig(window=3)))
    mask = torch.tensor([True, False, True, True])
    new = filt.update(plain, data.states[:, 0], data.control_indices[:, 0], mask=mask, generator=0)
    assert new.window == 3 and new.window_valid[:, -1].tolist() == mask.tolist()
    assert not bool(new.window_valid[:, :-1].any())
