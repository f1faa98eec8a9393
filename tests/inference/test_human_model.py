"""HumanModel: the same numbers as the filter and predict_pf it wraps; the thesis configuration."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest
import torch

from navintent_torch import FilterConfig, ForecastConfig, HumanModel, IntentFilter, TrajectoryRNG, predict_pf
from navintent_torch.data.synthetic import make_dataset
from navintent_torch.inference.human_model import last_step_states
from navintent_torch.testing import assert_close


def test_thesis_configuration(small_table):
    m = HumanModel.thesis(small_table)
    assert m.name == "thesis" and m.h == pytest.approx(0.2)
    assert m.config == FilterConfig() and m.forecast == ForecastConfig()
    assert m.config.betas == (0.1, 10.0) and m.config.gammas == (0.9, 0.99) and m.config.n_goals == 50
    assert type(m.policy).__name__ == "BoltzmannPolicy"
    json.dumps(m.describe())
    assert HumanModel.thesis(small_table, h=0.4).h == pytest.approx(0.4)


def test_same_numbers_as_filter_and_pf(small_policy):
    people = make_dataset(4, seed=3, policy=small_policy, progress=False)
    model = HumanModel(small_policy, FilterConfig(n_goals=12), ForecastConfig(n_particles=30, state_noise_scale=2.0))
    flt = IntentFilter(small_policy, FilterConfig(n_goals=12))
    s, c = people.states, people.controls
    r1, r2 = TrajectoryRNG.from_seed(7, 4), TrajectoryRNG.from_seed(7, 4)
    b1, b2 = model.init(s[:, 0], r1), flt.init(s[:, 0], r2)
    for t in range(3):
        b1 = model.update(b1, s[:, t], c[:, t], generator=r1)
        b2 = flt.update(b2, s[:, t], c[:, t], generator=r2)
    assert_close(b1.log_w, b2.log_w, atol=0, rtol=0)
    sd = torch.full((4, 4), 0.1)
    p1 = model.predict(s[:, 3], b1, 5, generator=11, state_std=sd)
    p2 = predict_pf(small_policy, s[:, 3], b2, 5, n_particles=30, generator=11, state_std=2.0 * sd)
    assert set(p1) == set(range(1, 6))
    assert_close(p1[5].states, p2[5].states, atol=0, rtol=0)
    # without state noise the particles start at the state
    off = HumanModel(small_policy, FilterConfig(n_goals=12), ForecastConfig(n_particles=30, state_noise=False))
    p3 = off.predict(s[:, 3], b1, 1, generator=11, state_std=sd)
    p4 = predict_pf(small_policy, s[:, 3], b2, 1, n_particles=30, generator=11)
    assert_close(p3[1].states, p4[1].states, atol=0, rtol=0)


@pytest.mark.parametrize(
    "kw",
    [
        dict(n_particles=0),
        dict(n_particles=2.5),
        dict(state_noise_scale=0.0),
        dict(state_noise_scale=float("nan")),
        dict(start="kalman"),
    ],
)
def test_forecast_config_rejects(kw):
    with pytest.raises(ValueError):
        ForecastConfig(**kw)


def test_last_step_states_closed_form():
    z = torch.tensor([[9.0, 9.0, 0.7, 3.0], [9.0, 9.0, -1.1, 3.0]], dtype=torch.float64)
    xy = torch.tensor([[[1.0, 2.0], [1.4, 2.3]], [[5.0, 5.0], [5.0, 5.0]]], dtype=torch.float64)
    out = last_step_states(z, xy, 0.4)
    assert_close(out[0], torch.tensor([1.4, 2.3, math.atan2(0.3, 0.4), 0.5 / 0.4], dtype=torch.float64), atol=1e-12)
    # no displacement: no direction, the tracker's heading is kept, speed 0
    assert_close(out[1], torch.tensor([5.0, 5.0, -1.1, 0.0], dtype=torch.float64), atol=0, rtol=0)
    with pytest.raises(ValueError, match="recent_xy"):
        last_step_states(z, xy[:, :1], 0.4)
    with pytest.raises(ValueError, match="dt"):
        last_step_states(z, xy, 0.0)
    with pytest.raises(ValueError, match="infinite"):
        last_step_states(z, torch.full_like(xy, math.inf), 0.4)
    # a missed (NaN) position: the tracker's state for that person, the other's as before
    gap = xy.clone()
    gap[1, 0] = math.nan
    out2 = last_step_states(z, gap, 0.4)
    assert_close(out2[1], z[1], atol=0, rtol=0)
    assert_close(out2[0], out[0], atol=0, rtol=0)


def test_last_step_start_is_the_tracker_start_from_those_states(small_policy):
    """A model with start='last_step' gives the numbers of the tracker-start model run from
    last_step_states; it refuses a call without the positions."""
    people = make_dataset(3, seed=5, policy=small_policy, progress=False)
    s = people.states
    fc = ForecastConfig(n_particles=25, control_jitter=(0.2, 0.1))
    tracker = HumanModel(small_policy, FilterConfig(n_goals=8), fc)
    last = HumanModel(small_policy, FilterConfig(n_goals=8), replace(fc, start="last_step"))
    bel = tracker.init(s[:, 0], TrajectoryRNG.from_seed(1, 3))
    xy = s[:, 2:4, :2] + 0.05
    sd = torch.full((3, 4), 0.1)
    p_last = last.predict(
        s[:, 3], bel, 4, generator=TrajectoryRNG.from_seed(3, 3), state_std=sd, recent_xy=xy, recent_dt=0.2
    )
    z0 = last_step_states(s[:, 3], xy, 0.2)
    p_ref = tracker.predict(z0, bel, 4, generator=TrajectoryRNG.from_seed(3, 3), state_std=sd)
    assert_close(p_last[4].states, p_ref[4].states, atol=0, rtol=0)
    assert not torch.allclose(
        p_last[1].states,
        tracker.predict(s[:, 3], bel, 1, generator=TrajectoryRNG.from_seed(3, 3), state_std=sd)[1].states,
    )
    with pytest.raises(ValueError, match="recent_xy"):
        last.predict(s[:, 3], bel, 4, generator=3)


def test_point_forecast_setting(small_policy):
    with pytest.raises(ValueError, match="point must be one of"):
        ForecastConfig(point="mode")
    people = make_dataset(2, seed=1, policy=small_policy, progress=False)
    s = people.states
    m = HumanModel(small_policy, FilterConfig(n_goals=6), ForecastConfig(n_particles=40, point="median"))
    bel = m.init(s[:, 0], TrajectoryRNG.from_seed(1, 2))
    pred = m.predict(s[:, 2], bel, 3, generator=TrajectoryRNG.from_seed(2, 2))[3]
    assert torch.equal(m.point_xy(pred), pred.median_xy())
    assert torch.equal(HumanModel(small_policy, m.config, ForecastConfig()).point_xy(pred), pred.mean_xy())


def test_habit_start_marginal_is_the_no_context_row(small_q):
    """habit_start='marginal' forecasts as if the belief had no last control (the habit's "no
    previous control" row at the first step); 'tracker' uses the belief's; both checked."""
    from navintent_torch.inference.human_model import HABIT_STARTS
    from navintent_torch.model.habit import HabitConfig, HabitPrior
    from navintent_torch.model.policy import BoltzmannPolicy

    assert HABIT_STARTS == ("tracker", "marginal")
    with pytest.raises(ValueError, match="habit_start"):
        ForecastConfig(habit_start="last")
    s = HabitConfig("markov")
    g = torch.Generator().manual_seed(2)
    counts = torch.rand(1, 36, 35, generator=g, dtype=torch.float64) ** 8 * 50  # peaked transitions
    pol = BoltzmannPolicy(small_q, habit=HabitPrior.from_counts(counts.float(), small_q.controls, s))
    people = make_dataset(3, seed=4, policy=BoltzmannPolicy(small_q), progress=False)
    st = people.states
    fc = ForecastConfig(n_particles=30)
    tr = HumanModel(pol, FilterConfig(n_goals=6), fc)
    mg = HumanModel(pol, FilterConfig(n_goals=6), replace(fc, habit_start="marginal"))
    bel = tr.init(st[:, 0], TrajectoryRNG.from_seed(1, 3))
    bel = tr.update(bel, st[:, 0], people.controls[:, 0], generator=TrajectoryRNG.from_seed(2, 3))
    assert bool(torch.isfinite(bel.last_control).all())
    nan_bel = replace(bel, last_control=torch.full_like(bel.last_control, float("nan")))
    a = mg.predict(st[:, 1], bel, 3, generator=TrajectoryRNG.from_seed(5, 3))
    b = tr.predict(st[:, 1], nan_bel, 3, generator=TrajectoryRNG.from_seed(5, 3))
    c = tr.predict(st[:, 1], bel, 3, generator=TrajectoryRNG.from_seed(5, 3))
    assert torch.equal(a[3].states, b[3].states) and not torch.equal(a[3].states, c[3].states)
    assert bool(torch.isfinite(bel.last_control).all())  # the caller's belief is left alone
