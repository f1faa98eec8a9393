"""Helpers shared by the front-end tests (tests/data/test_kalman.py, tests/data/test_smoothing.py)."""

from __future__ import annotations

import torch


def assert_close(actual, expected, atol, rtol=0.0, msg=""):
    """Both sides compared in float64 (the front end's own precision)."""
    torch.testing.assert_close(
        torch.as_tensor(actual, dtype=torch.float64),
        torch.as_tensor(expected, dtype=torch.float64),
        atol=atol,
        rtol=rtol,
        msg=msg,
    )


def gentle_walk(n=60, dt=0.1, seed=0):
    """A person walking a gentle curve at about 1.2 m/s, sampled every ``dt`` s with 2 cm noise."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(n, dtype=torch.float64) * dt
    xy = torch.stack([1.2 * t, 0.5 * torch.sin(0.3 * t)], -1) + 0.02 * torch.randn(
        n, 2, generator=g, dtype=torch.float64
    )
    return t, xy
