"""Per-person random streams of the streaming predictor.

:class:`SlotRNG` is a :class:`~navintent_torch.inference.rng.TrajectoryRNG` whose draw counter is
kept per row (per slot of the predictor's batch) instead of once for the batch, and advances only
on the rows marked active: a person's draws are then a function of their own seed and of how many
draws *they* have made, not of when they entered or of who else shares the batch. Row ``b`` with
counter ``c_b`` draws exactly what ``TrajectoryRNG(seeds[b:b+1], counter=c_b)`` draws, so the
filter run of one person through the predictor equals
:func:`~navintent_torch.inference.filter.run_filter` on that person's track with
``TrajectoryRNG(torch.tensor([person_seed(...)]))`` (the streaming equivalence).

Seeds: :func:`person_seed` derives a person's seed from the predictor's seed, their id and the
model step at which they were first seen (so an id reused later gets a fresh stream);
:func:`forecast_seed` derives the seed of their forecasts, and the forecast made from their
``k``-th state uses the counter ``k * FORECAST_COUNTER_STRIDE`` (repeated forecasts from the same
state draw the same numbers).
"""

from __future__ import annotations

import torch

from ..inference.rng import _GOLDEN, TrajectoryRNG, _mix64, _mix64_int, _signed64

__all__ = ["SlotRNG", "person_seed", "forecast_seed", "FORECAST_COUNTER_STRIDE"]

FORECAST_COUNTER_STRIDE = 256
"""Counter step between the forecasts of consecutive states of a person (room for up to 256 draw
calls per forecast; the particle forecast makes two)."""

_PERSON_SALT = 0x6A09E667F3BCC908
_FORECAST_SALT = 0xBB67AE8584CAA73B


def person_seed(seed: int, person_id: int, birth_step: int) -> int:
    """The filter stream's seed (a signed 64-bit int) of person ``person_id`` first seen at model
    step ``birth_step`` of a predictor with seed ``seed`` (SplitMix64 of the three, chained)."""
    x = _mix64_int(int(seed) ^ _PERSON_SALT)
    x = _mix64_int(x + int(person_id) * _GOLDEN)
    x = _mix64_int(x + int(birth_step) * _GOLDEN + 1)
    return _signed64(x)


def forecast_seed(person: int) -> int:
    """The forecast stream's seed of the person whose filter seed is ``person``."""
    return _signed64(_mix64_int(int(person) ^ _FORECAST_SALT))


class SlotRNG(TrajectoryRNG):
    """:class:`~navintent_torch.inference.rng.TrajectoryRNG` with one draw counter per row.

    Every draw call uses each row's own counter, then advances the counters of the ``active``
    rows by one (a :meth:`skip` likewise); inactive rows draw numbers that are thrown away and
    keep their counters, so a person whose row is masked out of a filter update is left exactly
    where they were.

    Args:
        seeds: ``(B,)`` int64 seeds.
        counters: ``(B,)`` int64 draw counters (on the seeds' device).
        active: ``(B,)`` bool rows whose counters advance; None: all.
    """

    def __init__(self, seeds: torch.Tensor, counters: torch.Tensor, active: torch.Tensor | None = None):
        super().__init__(seeds, 0)
        counters = torch.as_tensor(counters, device=self.seeds.device)
        if counters.dtype != torch.int64 or tuple(counters.shape) != tuple(self.seeds.shape):
            raise ValueError(
                f"counters must be an int64 tensor of shape {tuple(self.seeds.shape)}, got "
                f"{tuple(counters.shape)} {counters.dtype}"
            )
        if active is None:
            active = torch.ones_like(self.seeds, dtype=torch.bool)
        if active.dtype != torch.bool or tuple(active.shape) != tuple(self.seeds.shape):
            raise ValueError(f"active must be a bool tensor of shape {tuple(self.seeds.shape)}")
        self.counters = counters.clone()
        self.active = active.to(self.seeds.device)

    @property
    def counter(self) -> int:  # the scalar counter of the base class has no meaning here
        raise AttributeError("a SlotRNG keeps one counter per row: use .counters")

    @counter.setter
    def counter(self, value) -> None:  # the base class's __init__ sets it
        pass

    def index(self, idx) -> SlotRNG:
        return SlotRNG(self.seeds[idx].reshape(-1), self.counters[idx].reshape(-1), self.active[idx].reshape(-1))

    def skip(self, calls: int = 1) -> None:
        self.counters = self.counters + int(calls) * self.active.to(torch.int64)

    def _bits(self, n: int, device) -> torch.Tensor:
        seeds = self.seeds.to(device)
        c = self.counters.to(device)
        self.skip(1)
        # the base class's key, with the counter mixed per row: _mix64 on int64 tensors is
        # _mix64_int bit for bit (wrapping arithmetic)
        ck = _mix64(c * _signed64(_GOLDEN) + _signed64(0x632BE59BD9B4E019))
        key = _mix64(seeds ^ ck)  # (B,)
        i = torch.arange(1, n + 1, dtype=torch.int64, device=device) * _signed64(_GOLDEN)
        return _mix64(key[:, None] + i[None, :])
