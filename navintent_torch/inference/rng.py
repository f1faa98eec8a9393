"""Random streams: :class:`TrajectoryRNG`, per-trajectory counter-based streams (SplitMix64 in int64
tensor arithmetic) with which a batch gives the same numbers as its members one at a time, and
the draw helpers that accept a ``TrajectoryRNG``, a ``torch.Generator``, an int seed or ``None``;
and the streaming predictor's per-person streams: :class:`SlotRNG` (a ``TrajectoryRNG`` whose counter
is kept per row and advances only on active rows), :func:`person_seed` and :func:`forecast_seed`.

A :class:`SlotRNG` row ``b`` with counter ``c_b`` draws exactly what
``TrajectoryRNG(seeds[b:b+1], counter=c_b)`` draws, so one person's filter run through the
predictor equals :func:`~navintent_torch.inference.filter.run_filter` on that person's track with
``TrajectoryRNG(torch.tensor([person_seed(...)]))`` (the streaming equivalence). A person's seed
comes from the predictor's seed, their id and the model step at which they were first seen (an id
reused later gets a fresh stream); their forecasts' from :func:`forecast_seed`, the forecast from
their ``k``-th state at counter ``k * FORECAST_COUNTER_STRIDE``.
"""

from __future__ import annotations

import math

import torch

__all__ = ["TrajectoryRNG", "SlotRNG", "person_seed", "forecast_seed", "FORECAST_COUNTER_STRIDE"]


# -- randomness ----------------------------------------------------------------
_M64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15
_C1, _C2 = 0xBF58476D1CE4E5B9, 0x94D049BB133111EB


def _signed64(c: int) -> int:
    """The int64 with the bits of ``c mod 2^64``."""
    c &= _M64
    return c - (1 << 64) if c >> 63 else c


def _mix64_int(x: int) -> int:
    """SplitMix64's finalizer on a Python int (mod 2^64): the reference of :func:`_mix64`."""
    x &= _M64
    x = ((x ^ (x >> 30)) * _C1) & _M64
    x = ((x ^ (x >> 27)) * _C2) & _M64
    return x ^ (x >> 31)


def _lsr(x: torch.Tensor, s: int) -> torch.Tensor:
    """Logical right shift of int64 bits (``>>`` on int64 tensors is arithmetic)."""
    return (x >> s) & ((1 << (64 - s)) - 1)


def _mix64(x: torch.Tensor) -> torch.Tensor:
    """SplitMix64's finalizer on int64 tensors, elementwise, with wrapping multiplication
    (two's complement, as torch's integer arithmetic does on every backend)."""
    x = (x ^ _lsr(x, 30)) * _signed64(_C1)
    x = (x ^ _lsr(x, 27)) * _signed64(_C2)
    return x ^ _lsr(x, 31)


class TrajectoryRNG:
    """Per-trajectory counter-based random streams.

    Every draw is a pure function of ``(seed of the trajectory, draw counter,
    element index)``, so the numbers of trajectory ``b`` do not depend on which
    other trajectories share the batch: ``rng.index([b])`` reproduces them
    exactly. The object is stateful like a ``torch.Generator``: each draw call
    advances one counter shared by the batch (:meth:`skip` advances it without drawing).

    The generator is SplitMix64: draw ``c`` of trajectory ``b`` keys the stream
    ``k = mix(seed_b xor mix(c))`` and element ``i`` is ``mix(k + (i + 1) phi)``
    (``phi`` the 64-bit golden ratio, ``mix`` SplitMix64's finalizer), 64 bits that
    give two 32-bit halves: two uniforms (24 bits each), or one Box-Muller pair of
    normals.

    Args:
        seeds: ``(B,)`` int64 seeds, one per trajectory (e.g. trajectory ids).
        counter: the draw counter to start from.
    """

    def __init__(self, seeds: torch.Tensor, counter: int = 0):
        seeds = torch.as_tensor(seeds)
        if seeds.dim() != 1 or seeds.dtype not in (torch.int64, torch.int32):
            raise ValueError(f"seeds must be a (B,) integer tensor, got {tuple(seeds.shape)} {seeds.dtype}")
        self.seeds = seeds.to(torch.int64)
        self.counter = int(counter)

    @classmethod
    def from_seed(cls, seed: int, batch_size: int, device=None) -> TrajectoryRNG:
        """Streams for ``batch_size`` trajectories derived from one seed (trajectory ``b`` gets ``mix(mix(seed) + b phi)``)."""
        b = torch.arange(batch_size, dtype=torch.int64, device=device)
        return cls(_mix64(b * _signed64(_GOLDEN) + _signed64(_mix64_int(int(seed)))))

    @property
    def batch_size(self) -> int:
        return self.seeds.shape[0]

    def index(self, idx) -> TrajectoryRNG:
        """The streams of the trajectories ``idx`` at the current counter (an independent copy)."""
        s = self.seeds[idx]
        return TrajectoryRNG(s.reshape(-1), self.counter)

    def skip(self, calls: int = 1) -> None:
        """Advance the counter as ``calls`` draw calls would, without drawing."""
        self.counter += int(calls)

    def _bits(self, n: int, device) -> torch.Tensor:
        """``(B, n)`` int64 of 64 random bits each; advances the counter."""
        seeds = self.seeds.to(device)
        c = self.counter
        self.counter += 1
        key = _mix64(seeds ^ _signed64(_mix64_int(c * _GOLDEN + 0x632BE59BD9B4E019)))  # (B,)
        i = torch.arange(1, n + 1, dtype=torch.int64, device=device) * _signed64(_GOLDEN)
        return _mix64(key[:, None] + i[None, :])

    def rand(self, shape: tuple[int, ...], dtype=torch.float32, device=None) -> torch.Tensor:
        """``(B, *shape)`` uniforms in the open interval (0, 1), 24-bit resolution."""
        n = math.prod(shape)
        bits = self._bits((n + 1) // 2, device if device is not None else self.seeds.device)
        halves = torch.stack([_lsr(bits, 40), (bits >> 8) & 0xFFFFFF], -1).reshape(self.batch_size, 2 * bits.shape[1])
        u = ((halves[:, :n].to(torch.float64) + 0.5) * (1.0 / (1 << 24))).to(dtype)
        if dtype != torch.float64:  # a narrower type may round the extremes to 0 or 1
            below_one = torch.nextafter(torch.ones((), dtype=dtype), torch.zeros((), dtype=dtype)).item()
            u = u.clamp_(min=torch.finfo(dtype).tiny, max=below_one)
        return u.reshape((self.batch_size, *shape))

    def randn(self, shape: tuple[int, ...], dtype=torch.float32, device=None) -> torch.Tensor:
        """``(B, *shape)`` standard normals (Box-Muller, both outputs of each pair).

        Computed in float64 for float64 output, else in float32 from 24-bit uniforms
        (the largest normal is then about 5.9)."""
        n = math.prod(shape)
        m = (n + 1) // 2
        bits = self._bits(m, device if device is not None else self.seeds.device)
        if dtype == torch.float64:
            u1 = (_lsr(bits, 32).to(torch.float64) + 0.5) * (1.0 / (1 << 32))  # (0, 1)
            u2 = (bits & 0xFFFFFFFF).to(torch.float64) * (2.0 * math.pi / (1 << 32))
        else:
            u1 = (_lsr(bits, 40).to(torch.float32) + 0.5) * (1.0 / (1 << 24))  # (0, 1]: 1 gives the normal 0
            u2 = ((bits >> 8) & 0xFFFFFF).to(torch.float32) * (2.0 * math.pi / (1 << 24))
        r = torch.sqrt(-2.0 * torch.log(u1))
        z = torch.cat([r * torch.cos(u2), r * torch.sin(u2)], -1)[:, :n]
        return z.to(dtype).reshape((self.batch_size, *shape))


def _draw(gen, B: int, shape: tuple[int, ...], dtype, device, normal: bool) -> torch.Tensor:
    """``(B, *shape)`` uniforms in (0, 1) or standard normals from a TrajectoryRNG, a torch.Generator or None."""
    if isinstance(gen, TrajectoryRNG):
        if gen.batch_size != B:
            raise ValueError(f"the TrajectoryRNG has {gen.batch_size} streams for a batch of {B}")
        return (gen.randn if normal else gen.rand)(shape, dtype, device)
    gdev = gen.device if gen is not None else device
    fn = torch.randn if normal else torch.rand
    return fn((B, *shape), generator=gen, dtype=dtype, device=gdev).to(device)


def _uniform(gen, B: int, shape: tuple[int, ...], dtype, device) -> torch.Tensor:
    return _draw(gen, B, shape, dtype, device, normal=False)


def _normal(gen, B: int, shape: tuple[int, ...], dtype, device) -> torch.Tensor:
    return _draw(gen, B, shape, dtype, device, normal=True)


def _check_generator(gen, B: int):
    if isinstance(gen, bool):
        raise TypeError("generator must be a torch.Generator, a TrajectoryRNG, an int seed or None")
    if isinstance(gen, int):
        return TrajectoryRNG.from_seed(gen, B)
    if gen is None or isinstance(gen, torch.Generator):
        return gen
    if isinstance(gen, TrajectoryRNG):
        if gen.batch_size != B:
            raise ValueError(f"the TrajectoryRNG has {gen.batch_size} streams for a batch of {B}")
        return gen
    raise TypeError(
        f"generator must be a torch.Generator, a TrajectoryRNG, an int seed or None, got {type(gen).__name__}"
    )


# -- per-person streams of the streaming predictor ---------------------------------------------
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
