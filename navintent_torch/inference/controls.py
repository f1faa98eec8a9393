"""The log-likelihood of observed controls (discrete indices, or continuous controls by bilinear
interpolation on the product control grid) under discrete log-probabilities.

The grid's axes and the interpolation weights are :mod:`navintent_torch.model.control_grid`'s
(re-exported here).
"""

from __future__ import annotations

import torch

from ..model.control_grid import control_grid, interpolation_weights

__all__ = ["control_grid", "interpolation_weights", "control_log_likelihood"]


def control_log_likelihood(
    log_probs: torch.Tensor,
    controls: torch.Tensor,
    omegas: torch.Tensor | None = None,
    accels: torch.Tensor | None = None,
    tolerance: float = 1e-3,
) -> torch.Tensor:
    """Log-likelihood of observed controls under discrete log-probabilities.

    Args:
        log_probs: ``(B, ..., U)`` log-probabilities over the discrete controls.
        controls: ``(B,)`` int64 control indices, or ``(B, 2)`` continuous
            controls ``(omega [rad/s], a [m/s^2])`` (bilinear interpolation of
            the probabilities; needs ``omegas`` and ``accels``, see :func:`control_grid`).
        omegas, accels: the product grid of the ``U`` controls (continuous controls only).
        tolerance: see :func:`interpolation_weights`.

    Returns:
        ``(B, ...)`` log P(observed control).
    """
    B, U = log_probs.shape[0], log_probs.shape[-1]
    mid = log_probs.shape[1:-1]
    if not controls.is_floating_point():
        if tuple(controls.shape) != (B,):
            raise ValueError(f"control indices must have shape ({B},), got {tuple(controls.shape)}")
        if ((controls < 0) | (controls >= U)).any():
            raise ValueError(
                f"control indices must lie in [0, {U}), got values in [{int(controls.min())}, {int(controls.max())}]"
            )
        idx = controls.to(torch.int64).reshape((B,) + (1,) * len(mid) + (1,)).expand(B, *mid, 1)
        return torch.gather(log_probs, -1, idx).squeeze(-1)
    if tuple(controls.shape) != (B, 2):
        raise ValueError(f"continuous controls must have shape ({B}, 2), got {tuple(controls.shape)}")
    if omegas is None or accels is None:
        raise ValueError("continuous controls need the control grid (omegas, accels)")
    idx, wts = interpolation_weights(controls.to(log_probs.dtype), omegas, accels, tolerance)  # (B, 4)
    shape = (B,) + (1,) * len(mid) + (4,)
    lp = torch.gather(log_probs, -1, idx.reshape(shape).expand(B, *mid, 4))
    return torch.logsumexp(lp + torch.log(wts).reshape(shape), -1)
