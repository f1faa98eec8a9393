"""predict_pf with per-trajectory streams (TrajectoryRNG): a trajectory's particles do not depend on
the rest of the batch, and the numbers are those of the stream's uniforms and normals."""

from __future__ import annotations

import torch

from navintent_torch.inference.filter import IntentFilter
from navintent_torch.inference.predict import predict_pf
from navintent_torch.inference.rng import TrajectoryRNG


def test_a_batch_gives_its_members_one_at_a_time(small_policy):
    states = torch.tensor([[0.0, 0.0, 0.0, 1.0], [2.0, 1.0, 1.0, 0.5], [-1.0, 3.0, -2.0, 0.0]])
    belief = IntentFilter(small_policy).init(states, generator=0)
    std = torch.tensor([[0.05, 0.05, 0.3, 0.1]]).expand(3, 4)
    seeds = torch.tensor([11, 12, 13])
    batch = predict_pf(
        small_policy,
        states,
        belief,
        [1, 4],
        n_particles=30,
        generator=TrajectoryRNG(seeds, 5),
        state_std=std,
        return_all_steps=False,
    )
    for b in (2, 0):  # any order
        one = predict_pf(
            small_policy,
            states[b : b + 1],
            belief.index([b]),
            [1, 4],
            n_particles=30,
            generator=TrajectoryRNG(seeds[b : b + 1], 5),
            state_std=std[b : b + 1],
            return_all_steps=False,
        )
        for k in (1, 4):
            torch.testing.assert_close(batch[k].states[b : b + 1], one[k].states, atol=1e-6, rtol=0)
    # another counter gives other particles; the same counter the same ones
    again = predict_pf(
        small_policy,
        states,
        belief,
        [1, 4],
        n_particles=30,
        generator=TrajectoryRNG(seeds, 5),
        state_std=std,
        return_all_steps=False,
    )
    other = predict_pf(
        small_policy,
        states,
        belief,
        [1, 4],
        n_particles=30,
        generator=TrajectoryRNG(seeds, 6),
        state_std=std,
        return_all_steps=False,
    )
    assert torch.equal(again[4].states, batch[4].states)
    assert not torch.equal(other[4].states, batch[4].states)
