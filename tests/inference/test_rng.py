"""Per-slot random streams: row b of a SlotRNG is TrajectoryRNG(seeds[b:b+1], counter=c_b) bit for
bit, inactive rows keep their counters, and person seeds differ by id and birth."""

from __future__ import annotations

import torch

from navintent_torch.inference.rng import SlotRNG, TrajectoryRNG, forecast_seed, person_seed


def test_rows_are_trajectory_streams_at_their_own_counters():
    seeds = torch.tensor([5, -7, 2**62 + 3, 0], dtype=torch.int64)
    counters = torch.tensor([0, 3, 11, 2**40], dtype=torch.int64)
    rng = SlotRNG(seeds, counters)
    u = rng.rand((3, 5), torch.float64)
    z = rng.randn((7,), torch.float32)
    for b in range(4):
        ref = TrajectoryRNG(seeds[b : b + 1], counter=int(counters[b]))
        assert torch.equal(u[b : b + 1], ref.rand((3, 5), torch.float64))
        assert torch.equal(z[b : b + 1], ref.randn((7,), torch.float32))
    assert torch.equal(rng.counters, counters + 2)


def test_inactive_rows_keep_their_counters():
    seeds = torch.arange(3, dtype=torch.int64)
    rng = SlotRNG(seeds, torch.zeros(3, dtype=torch.int64), active=torch.tensor([True, False, True]))
    rng.rand((2,))
    rng.skip(4)
    assert rng.counters.tolist() == [5, 0, 5]
    sub = rng.index(torch.tensor([1]))
    assert sub.counters.tolist() == [0] and not bool(sub.active[0])


def test_seeds_differ_by_person_and_birth():
    s = {person_seed(0, pid, birth) for pid in range(20) for birth in range(20)}
    assert len(s) == 400
    assert person_seed(0, 3, 4) != person_seed(1, 3, 4)
    assert forecast_seed(person_seed(0, 3, 4)) != person_seed(0, 3, 4)
    assert all(-(2**63) <= x < 2**63 for x in s)
