"""Random streams: :class:`TrajectoryRNG`, per-trajectory counter-based streams (SplitMix64 in int64
tensor arithmetic) with which a batch gives the same numbers as its members one at a time, and
the draw helpers that accept a ``TrajectoryRNG``, a ``torch.Generator``, an int seed or ``None``.
"""

from __future__ import annotations

import math

import torch

__all__ = ["TrajectoryRNG"]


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
