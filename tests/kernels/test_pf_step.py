"""The fused particle-forecast step against predict_pf's tensor path (NAVINTENT_FUSED=0)."""

from __future__ import annotations

import copy

import pytest
import torch

from navintent_torch import FilterConfig, IntentFilter, predict_pf
from navintent_torch.data.synthetic import make_dataset
from navintent_torch.inference.fused_step import pf_step_table
from navintent_torch.model.habit import HabitConfig, HabitPrior
from navintent_torch.model.policy import BoltzmannPolicy


def _habit(q, seed=0):
    s = HabitConfig("markov", speed_edges=(0.5, 1.2))
    counts = torch.rand(3, 36, 35, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 3
    counts[:, torch.arange(35), torch.arange(35)] += 30
    return HabitPrior.from_counts(counts, q.controls.double(), s).to(q.controls.dtype)


@pytest.fixture(scope="module")
def setup(small_q):
    people = make_dataset(6, seed=1, policy=BoltzmannPolicy(small_q), progress=False)
    return people


@pytest.mark.parametrize("habit", [False, True])
@pytest.mark.parametrize("jitter", [None, (0.2, 0.1), "cell", "accel"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_matches_tensor_path(small_q, setup, monkeypatch, habit, jitter, dtype):
    q = copy.deepcopy(small_q).to(dtype)
    pol = BoltzmannPolicy(q, habit=_habit(q) if habit else None)
    if pf_step_table(pol, torch.zeros(1, 4, dtype=dtype)) is None:
        pytest.skip("the fused kernels are not available here")
    people = setup
    flt = IntentFilter(pol, FilterConfig(n_goals=10))
    s, c = people.states.to(dtype), people.controls.to(dtype)
    b = flt.init(s[:, 0], 0)
    for k in range(3):
        b = flt.update(b, s[:, k], c[:, k], generator=0)
    z, sd = s[:, 3], torch.full((6, 4), 0.05, dtype=dtype)
    if jitter == "accel":  # the noise bank's per-particle velocity kicks (at each particle's own speed)
        sig = torch.rand(6, 300, generator=torch.Generator().manual_seed(4), dtype=torch.float64).to(dtype) * 0.8
        kw = dict(accel_noise=sig, control_jitter=(0.1, 0.0))
    else:
        kw = dict(cell_jitter=True) if jitter == "cell" else dict(control_jitter=jitter)
    fused = predict_pf(pol, z, b, 8, n_particles=300, generator=3, state_std=sd, **kw)
    monkeypatch.setenv("NAVINTENT_FUSED", "0")
    ref = predict_pf(pol, z, b, 8, n_particles=300, generator=3, state_std=sd, **kw)
    for k in (1, 4, 8):
        d = (fused[k].states - ref[k].states).abs().amax(-1)
        # the same draws; a draw within round-off of a CDF step may pick the neighbouring control
        assert float((d > 1e-4).float().mean()) < 5e-3, k
        ok = d <= 1e-4
        assert float(d[ok].max()) < (1e-5 if dtype == torch.float32 else 1e-9)


def test_fused_pf_follows_the_habit(small_q):
    """beta = 0: the first control of every particle is distributed as p0(u | last control)."""
    from navintent_torch.inference.belief import Belief

    pol = BoltzmannPolicy(small_q, habit=_habit(small_q, 3))
    if pf_step_table(pol, torch.zeros(1, 4)) is None:
        pytest.skip("the fused kernels are not available here")
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0]])
    bel = Belief(
        goals=torch.tensor([[[4.0, 0.0, 0.0]]]),
        log_w=torch.zeros(1, 1, 1, 1),
        betas=torch.tensor([0.0]),
        gammas=torch.tensor([0.9]),
        zeta=torch.zeros(1),
        redraws=torch.zeros(1, dtype=torch.int64),
        last_control=small_q.controls[12:13].clone(),
    )
    M = 40000
    pf = predict_pf(pol, z, bel, 1, n_particles=M, generator=5, return_all_steps=False)
    h = small_q.h
    w = (pf.states[0, :, 2] - z[0, 2]) / h
    a = (pf.states[0, :, 3] - z[0, 3]) / h
    ctrl = small_q.controls
    k = ((w[:, None] - ctrl[None, :, 0]).abs() + (a[:, None] - ctrl[None, :, 1]).abs()).argmin(1)
    freq = torch.bincount(k, minlength=35).double() / M
    p0 = pol.habit.log_prior(z[:, 3], small_q.controls[12:13]).exp()[0].double()
    assert float((freq - p0).abs().max()) < 0.01
