"""Test helpers shared by the test suite (and usable by downstream projects).

:func:`assert_close` is a thin wrapper over :func:`torch.testing.assert_close`
that also accepts Python numbers, lists and NumPy arrays, converts the expected
value to the actual value's dtype and device, and lets you give only one of
``atol`` / ``rtol`` (the other is then 0). :func:`reintegrate` replays a track's
controls through the dynamics (the invariant every loader must keep).
:func:`assert_grid_matches_calls` checks a policy's hypothesis grid against its one-hypothesis calls.
"""

from __future__ import annotations

import numbers

import numpy as np
import torch

__all__ = ["assert_close", "assert_grid_matches_calls", "reintegrate", "DieOnce"]


def _as_tensor(x, like: torch.Tensor | None = None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach()
    elif isinstance(x, (numbers.Number, list, tuple, np.ndarray, np.generic)):
        t = torch.as_tensor(np.asarray(x))
    else:
        raise TypeError(f"assert_close cannot compare a {type(x).__name__}")
    if like is not None:
        dtype = like.dtype if (like.is_floating_point() or not t.is_floating_point()) else t.dtype
        t = t.to(device=like.device, dtype=dtype)
    return t


def assert_close(
    actual,
    expected,
    atol: float | None = None,
    rtol: float | None = None,
    equal_nan: bool = False,
    msg: str | None = None,
) -> None:
    """Assert ``|actual - expected| <= atol + rtol |expected|`` elementwise (broadcasting ``expected``).

    Args:
        actual: a tensor, number, list or array.
        expected: likewise; cast to ``actual``'s dtype and device (an integer
            ``actual`` compared with a float ``expected`` is compared as floats)
            and broadcast to ``actual``'s shape.
        atol, rtol: tolerances; both ``None`` uses torch's dtype defaults, one
            ``None`` means 0 for that one.
        equal_nan: treat NaNs in the same places as equal.
        msg: extra text prepended to the failure message.

    Raises:
        AssertionError: with torch's report of the largest mismatch.
    """
    a = _as_tensor(actual)
    e = _as_tensor(expected, like=a)
    if not a.is_floating_point() and e.is_floating_point():
        a = a.to(e.dtype)
    try:
        e = e.expand_as(a) if e.shape != a.shape else e
    except RuntimeError as exc:
        raise AssertionError(f"shape mismatch: actual {tuple(a.shape)}, expected {tuple(e.shape)}") from exc
    if atol is None and rtol is None:
        kw = {}
    else:
        kw = {"atol": 0.0 if atol is None else float(atol), "rtol": 0.0 if rtol is None else float(rtol)}
    if msg is None:
        torch.testing.assert_close(a, e, equal_nan=equal_nan, **kw)
    else:
        torch.testing.assert_close(a, e, equal_nan=equal_nan, msg=lambda m: f"{msg}\n{m}", **kw)


def reintegrate(track) -> torch.Tensor:
    """``(T, 4)`` states from a track's first state and its ``(T-1, 2)`` controls, stepped with
    :func:`navintent_torch.model.dynamics.step` at the track's ``h`` (s): equal to ``track.states``
    when the track's controls are consistent with its states."""
    from .model.dynamics import step

    s = [track.states[0]]
    for k in range(len(track) - 1):
        s.append(step(s[-1], track.controls[k], track.h))
    return torch.stack(s)


def assert_grid_matches_calls(
    policy, states: torch.Tensor, goals: torch.Tensor, betas: torch.Tensor, gammas: torch.Tensor, atol: float
) -> torch.Tensor:
    """Assert that ``policy.log_probs_grid`` equals ``policy(states, goal, beta, gamma)`` for every
    ``(beta, gamma)`` of the grid.

    Args:
        policy: a :class:`~navintent_torch.model.policy.BoltzmannPolicy` (or subclass).
        states: ``(B, 4)`` world-frame states; goals: ``(B, G, 3)`` goal poses.
        betas: ``(Nb,)``; gammas: ``(Ng,)``.
        atol: absolute tolerance on the log-probabilities (nats).

    Returns:
        The ``(B, G, Nb, Ng, U)`` grid, for further checks.
    """
    grid = policy.log_probs_grid(states, goals, betas, gammas)
    for ib, b in enumerate(betas.tolist()):
        for ig, gm in enumerate(gammas.tolist()):
            assert_close(
                grid[:, :, ib, ig], policy(states[:, None], goals, b, gm), atol=atol, msg=f"beta {b}, gamma {gm}"
            )
    return grid


class DieOnce:
    """A chunk function that kills the worker process running it the first time it is called
    (anywhere), then behaves as ``fn``: tests that a sharded run loses only the chunk that was
    running and retries it. ``marker`` is a file path shared by the processes; it is created by
    the call that dies, so every later call (the retry included) runs ``fn``."""

    def __init__(self, fn, marker):
        self.fn, self.marker = fn, str(marker)

    def __call__(self, *args, **kwargs):
        import os

        try:
            fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return self.fn(*args, **kwargs)
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        os._exit(17)
