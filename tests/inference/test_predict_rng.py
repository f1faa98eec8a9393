"""The particle forecast with per-trajectory random streams (a TrajectoryRNG): a trajectory's
particles do not depend on the rest of the batch, and they sample the same forecast."""

from __future__ import annotations

import math

import pytest
import torch

from navintent_torch.inference.belief import Belief
from navintent_torch.inference.predict import predict_pf
from navintent_torch.inference.rng import TrajectoryRNG
from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.model.ttr import SMALL_SETTINGS, load_or_build
from navintent_torch.model.value import QFunction


@pytest.fixture(scope="module")
def policy():
    return BoltzmannPolicy(QFunction(load_or_build(SMALL_SETTINGS, progress=False)))


def _case(B, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = 2.0 + 2.0 * torch.rand(B, 6, generator=g)
    phi = (2 * torch.rand(B, 6, generator=g) - 1) * math.pi
    goals = torch.stack([r * torch.cos(phi), r * torch.sin(phi), phi], -1)
    log_w = torch.randn(B, 6, 2, 2, generator=g)
    log_w = log_w - torch.logsumexp(log_w.reshape(B, -1), -1)[:, None, None, None]
    bel = Belief(
        goals=goals,
        log_w=log_w,
        betas=torch.tensor([0.1, 10.0]),
        gammas=torch.tensor([0.9, 0.99]),
        zeta=torch.zeros(B),
        redraws=torch.zeros(B, dtype=torch.int64),
    )
    states = torch.cat(
        [torch.rand(B, 2, generator=g) - 0.5, 0.3 * torch.ones(B, 1), 0.6 + torch.rand(B, 1, generator=g)], -1
    )
    return states, bel


def test_trajectory_streams_make_each_forecast_independent_of_the_batch(policy):
    states, bel = _case(5)
    seeds = torch.tensor([7, -3, 123456789012, 0, 42])
    std = torch.tensor([0.05, 0.05, 0.2, 0.1]).expand(5, 4)
    full = predict_pf(policy, states, bel, 4, n_particles=30, generator=TrajectoryRNG(seeds), state_std=std)
    order = torch.tensor([3, 0, 4])
    part = predict_pf(
        policy,
        states[order],
        bel.index(order),
        4,
        n_particles=30,
        generator=TrajectoryRNG(seeds[order]),
        state_std=std[order],
    )
    for k in (1, 4):
        assert torch.equal(part[k].states, full[k].states[order])
    other = predict_pf(policy, states, bel, 4, n_particles=30, generator=TrajectoryRNG(seeds + 1), state_std=std)
    assert not torch.equal(other[4].states, full[4].states)
    with pytest.raises(ValueError, match="streams"):
        predict_pf(policy, states, bel, 2, n_particles=4, generator=TrajectoryRNG(seeds[:2]))


def test_trajectory_streams_sample_the_same_forecast(policy):
    states, bel = _case(2, seed=3)
    M = 6000
    a = predict_pf(policy, states, bel, 3, n_particles=M, generator=TrajectoryRNG(torch.tensor([1, 2])))[3]
    b = predict_pf(policy, states, bel, 3, n_particles=M, generator=torch.Generator().manual_seed(0))[3]
    se = (a.cov_xy().diagonal(dim1=-2, dim2=-1) / M).sqrt() * math.sqrt(2)
    assert ((a.mean_xy() - b.mean_xy()).abs() <= 4 * se + 1e-6).all()
