"""Systematic resampling of the goal particles by the goal marginal, and the effective sample size."""

from __future__ import annotations

import math
from dataclasses import replace

import torch

from .belief import Belief

__all__ = ["systematic_resample", "resample_belief", "effective_sample_size"]


# -- resampling ------------------------------------------------------------------
def effective_sample_size(log_w: torch.Tensor) -> torch.Tensor:
    """``(B, G)`` normalized log-weights -> ``(B,)`` ESS ``1 / sum w^2``."""
    return torch.exp(-torch.logsumexp(2.0 * log_w, -1))


def systematic_resample(log_w: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Systematic resampling, batched.

    Args:
        log_w: ``(B, G)`` log-weights (normalized or not).
        u: ``(B,)`` uniforms in [0, 1), one per row.

    Returns:
        ``(B, G)`` int64 indices: row ``b`` selects particle ``j`` for the
        positions ``(i + u_b) / G`` that fall in ``j``'s cumulative-weight
        interval, so particle ``j`` appears ``floor(G w_j)`` or ``ceil(G w_j)``
        times and ``G w_j`` times in expectation.
    """
    B, G = log_w.shape
    w = torch.softmax(log_w, -1)
    cdf = torch.cumsum(w, -1)
    cdf = cdf / cdf[:, -1:]
    pos = (torch.arange(G, dtype=w.dtype, device=w.device)[None, :] + u.to(w.dtype)[:, None]) / G
    return torch.searchsorted(cdf.contiguous(), pos.contiguous(), right=True).clamp(max=G - 1)


def resample_belief(belief: Belief, u: torch.Tensor) -> Belief:
    """Systematically resample the goal particles of every trajectory by the goal marginal.

    Each new particle copies a source particle's goal and its conditional
    distribution over ``(beta, gamma)``; the goal marginal becomes uniform, so
    the ``(beta, gamma)`` marginal is kept in expectation.

    Args:
        belief: the belief, ``B`` trajectories of ``G`` particles.
        u: ``(B,)`` uniforms in [0, 1).

    Returns:
        The resampled :class:`Belief`: ``resamples`` one higher, the other per-trajectory
        fields (``zeta``, ``redraws``, ...) copied.
    """
    B, G = belief.goals.shape[:2]
    log_m = torch.logsumexp(belief.log_w, dim=(2, 3))  # (B, G)
    idx = systematic_resample(log_m, u)
    finite = torch.isfinite(log_m)[..., None, None]
    cond = torch.where(finite, belief.log_w - log_m[..., None, None], torch.zeros_like(belief.log_w))
    Nb, Ng = cond.shape[2:]
    new_cond = torch.gather(cond, 1, idx[:, :, None, None].expand(B, G, Nb, Ng))
    new_goals = torch.gather(belief.goals, 1, idx[:, :, None].expand(B, G, 3))
    log_w = new_cond - math.log(G)
    log_w = log_w - torch.logsumexp(log_w, dim=(1, 2, 3), keepdim=True)
    kept = {
        name: getattr(belief, name).clone()
        for name in belief.per_trajectory()
        if name not in ("goals", "log_w", "resamples")
    }
    return replace(belief, goals=new_goals, log_w=log_w, resamples=belief.resamples + 1, **kept)
