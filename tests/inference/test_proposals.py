"""Goal proposals: the motion set's geometry, the shares of motion, scene and ring particles, and
that the default configuration is the thesis's rings."""

from __future__ import annotations

import math

import pytest
import torch

from navintent_torch import FilterConfig, IntentFilter, TrajectoryRNG
from navintent_torch.inference.proposals import ProposalConfig, _cover_index, motion_set, redraw_set
from navintent_torch.testing import assert_close


def test_motion_set_geometry():
    z = torch.tensor([[1.0, -2.0, 0.7, 1.3], [0.0, 0.0, -3.0, 0.8]], dtype=torch.float64)
    n = 400
    m = motion_set(z, n, distances=(2.0, 5.0), bearing_std=0.3)
    rel = m[..., :2] - z[:, None, :2]
    d = rel.norm(dim=-1)
    assert_close(d[:, 0::2], torch.full_like(d[:, 0::2], 2.0), atol=1e-12)
    assert_close(d[:, 1::2], torch.full_like(d[:, 1::2], 5.0), atol=1e-12)
    bearing = torch.atan2(rel[..., 1], rel[..., 0])
    off = torch.remainder(bearing - z[:, 2:3] + math.pi, 2 * math.pi) - math.pi
    assert_close(off.mean(1), torch.zeros(2, dtype=torch.float64), atol=1e-9)  # symmetric quantiles
    assert float(off.std(1).sub(0.3).abs().max()) < 0.01  # the quantiles' spread is the bearing std
    assert_close(m[..., 2], bearing, atol=1e-9)  # goal heading: the direction of travel


def test_heading_uncertainty_widens_the_spread():
    z = torch.tensor([[0.0, 0.0, 0.0, 1.0]] * 2, dtype=torch.float64)
    m = motion_set(z, 200, (3.0,), 0.2, heading_std=torch.tensor([0.0, 0.6], dtype=torch.float64))
    off = torch.atan2(m[..., 1], m[..., 0])
    assert float(off[0].std()) == pytest.approx(0.2, abs=0.01)
    assert float(off[1].std()) == pytest.approx(math.sqrt(0.2**2 + 0.6**2), abs=0.02)
    with pytest.raises(ValueError):
        motion_set(z, 5, heading_std=torch.tensor([float("nan"), 0.1]))


@pytest.mark.parametrize(
    "kw",
    [
        dict(motion_fraction=1.5),
        dict(motion_fraction=0.7, scene_fraction=0.5),
        dict(distances=()),
        dict(distances=(0.0,)),
        dict(bearing_std=-1.0),
    ],
)
def test_config_rejects(kw):
    with pytest.raises(ValueError):
        ProposalConfig(**kw)


def test_counts():
    c = ProposalConfig(motion_fraction=0.5, scene_fraction=0.2)
    assert c.counts(50, True) == (25, 10, 15)
    assert c.counts(50, False) == (25, 0, 25)
    assert ProposalConfig().counts(50, True) == (0, 0, 50)


def test_default_is_the_rings(small_policy):
    z = torch.tensor([[0.5, 1.0, 0.3, 1.0], [2.0, -1.0, -2.0, 0.2]])
    flt = IntentFilter(small_policy, FilterConfig(n_goals=20, redraw_jitter=(0.0, 0.0, 0.0)))
    g = flt.spread_goals(z, 20, None)
    S = redraw_set(z, flt.config.redraw_radii, flt.config.redraw_bearings)
    assert_close(g, S[:, _cover_index(20, S.shape[1], "cpu")], atol=1e-6)


def test_mixed_proposals(small_policy):
    z = torch.tensor([[0.0, 0.0, 0.0, 1.2]])
    cfg = FilterConfig(
        n_goals=20,
        redraw_jitter=(0.0, 0.0, 0.0),
        proposals=ProposalConfig(motion_fraction=0.5, scene_fraction=0.25, distances=(3.0,)),
    )
    flt = IntentFilter(small_policy, cfg)
    scene = torch.tensor([[7.0, 7.0, 1.0], [-7.0, 7.0, 2.0]])
    bel = flt.init(z, generator=0, scene_goals=scene)
    assert bel.goals.shape == (1, 20, 3)
    assert_close(bel.goals[0, :10, :2].norm(dim=-1), torch.full((10,), 3.0), atol=1e-5)  # motion
    assert_close(bel.goals[0, 10:15], scene[torch.arange(5) % 2], atol=1e-6)  # scene prior, cycled
    with pytest.raises(ValueError, match="scene_goals"):
        flt.init(z, generator=0, scene_goals=torch.zeros(3))


def test_batch_equals_members_with_motion_proposals(small_policy):
    from navintent_torch.data.synthetic import make_dataset

    people = make_dataset(3, seed=1, policy=small_policy, progress=False)
    cfg = FilterConfig(n_goals=12, proposals=ProposalConfig(motion_fraction=0.6), zeta_threshold=0.3)
    flt = IntentFilter(small_policy, cfg)
    hs = torch.tensor([0.1, 0.5, 2.0])
    rng = TrajectoryRNG(torch.arange(3) + 7)
    bel = flt.init(people.states[:, 0], rng, heading_std=hs)
    for t in range(4):
        bel = flt.update(bel, people.states[:, t], people.controls[:, t], generator=rng, heading_std=hs)
    for b in range(3):
        r1 = TrajectoryRNG(torch.tensor([7 + b]))
        one = flt.init(people.states[b : b + 1, 0], r1, heading_std=hs[b : b + 1])
        for t in range(4):
            one = flt.update(
                one, people.states[b : b + 1, t], people.controls[b : b + 1, t], generator=r1, heading_std=hs[b : b + 1]
            )
        assert_close(one.goals[0], bel.goals[b], atol=1e-6)
        assert_close(one.log_w[0], bel.log_w[b], atol=1e-6)


def test_refresh_keeps_the_mass_and_replaces_the_least_probable(small_policy):
    from navintent_torch.inference.belief import Belief

    cfg = FilterConfig(n_goals=6, proposals=ProposalConfig(refresh_fraction=0.34, distances=(3.0,), bearing_std=0.0))
    flt = IntentFilter(small_policy, cfg)
    z = torch.tensor([[0.0, 0.0, 0.5, 1.0]], dtype=torch.float64)
    g = torch.randn(1, 6, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    w = torch.tensor([0.3, 0.01, 0.29, 0.02, 0.28, 0.1], dtype=torch.float64)
    lw = (w[:, None, None] * torch.full((6, 2, 2), 0.25, dtype=torch.float64)).log()[None]
    bel = Belief(
        goals=g,
        log_w=lw,
        betas=torch.tensor([0.1, 10.0], dtype=torch.float64),
        gammas=torch.tensor([0.9, 0.99], dtype=torch.float64),
        zeta=torch.zeros(1, dtype=torch.float64),
        redraws=torch.zeros(1, dtype=torch.int64),
    )
    new = flt._refresh(bel, z, 2, None)
    m = torch.logsumexp(new.log_w, dim=(2, 3)).exp()[0]
    assert_close(m.sum(), torch.tensor(1.0, dtype=torch.float64), atol=1e-12)
    assert_close(m[[1, 3]], torch.tensor([0.015, 0.015], dtype=torch.float64), atol=1e-12)  # shared equally
    assert_close(m[[0, 2, 4, 5]], w[[0, 2, 4, 5]], atol=1e-12)  # the others untouched
    expect = torch.tensor([3 * math.cos(0.5), 3 * math.sin(0.5), 0.5], dtype=torch.float64)
    assert_close(new.goals[0, 1], expect, atol=1e-12)
    assert_close(new.goals[0, [0, 2, 4, 5]], g[0, [0, 2, 4, 5]], atol=0)
    cond = new.log_w[0, 1].exp() / new.log_w[0, 1].exp().sum()
    assert_close(cond, torch.full((2, 2), 0.25, dtype=torch.float64), atol=1e-12)  # the prior's conditional
