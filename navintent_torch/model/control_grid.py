"""The product control grid: its axes and the bilinear weights of continuous controls on it.

The policy is over a discrete product grid ``omegas x accels`` (omega-major); a continuous
control ``(omega, a)`` is represented by the four surrounding grid controls with the weights of
its fractional position on each axis (an exact grid control gets weight 1, a midpoint 1/2 on each
neighbour). The filter's likelihood (:func:`~navintent_torch.inference.controls.control_log_likelihood`)
and the habit prior's contexts (:mod:`navintent_torch.model.habit`) use the same weights.
"""

from __future__ import annotations

import torch

from .dynamics import check_states, product_axes

__all__ = ["control_grid", "grid_spacing", "interpolation_weights"]


# -- continuous controls ---------------------------------------------------------
def control_grid(controls: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The axes of a product control set in omega-major order.

    Args:
        controls: ``(U, 2)`` controls ``(omega [rad/s], a [m/s^2])``.

    Returns:
        ``omegas (Nw,)`` and ``accels (Na,)``, increasing, with
        ``controls[i * Na + j] == (omegas[i], accels[j])``.

    Raises:
        ValueError: the set is not such a product grid (continuous controls
            then cannot be interpolated; control indices still work).
    """
    axes = product_axes(controls)
    if axes is None:
        raise ValueError(
            "the policy's controls are not an omega-major product grid of increasing values; "
            "continuous controls cannot be interpolated (pass control indices instead)"
        )
    return axes


def grid_spacing(controls: torch.Tensor, rtol: float = 1e-4) -> torch.Tensor:
    """``(2,)`` the spacing ``(d_omega [rad/s], d_a [m/s^2])`` of an evenly spaced product grid
    (0 on an axis with one value), in ``controls``' dtype and device; "evenly" within ``rtol`` of
    the first spacing, checked in float64 (a float32 copy of an even grid passes).

    Raises:
        ValueError: the set is not a product grid, or an axis is not evenly spaced.
    """
    out = []
    for name, ax in zip(("turn rate", "acceleration"), control_grid(controls)):
        d = (ax[1:] - ax[:-1]).double()
        if d.numel() == 0:
            out.append(ax.new_zeros(()))
            continue
        if bool(((d - d[0]).abs() > rtol * d[0].abs().clamp_min(1e-12)).any()):
            raise ValueError(
                f"the {name} axis of the control grid is not evenly spaced ({ax.tolist()}): a cell "
                "jitter needs one spacing per axis"
            )
        out.append(d.mean().to(ax.dtype))
    return torch.stack(out)


def _axis_weights(x: torch.Tensor, nodes: torch.Tensor):
    n = nodes.numel()
    if n == 1:
        z = torch.zeros_like(x, dtype=torch.int64)
        return z, z, torch.zeros_like(x)
    i0 = (torch.searchsorted(nodes, x.contiguous(), right=True) - 1).clamp(0, n - 2)
    lo, hi = nodes[i0], nodes[i0 + 1]
    frac = ((x - lo) / (hi - lo)).clamp(0.0, 1.0)
    return i0, i0 + 1, frac


def interpolation_weights(
    controls: torch.Tensor, omegas: torch.Tensor, accels: torch.Tensor, tolerance: float = 1e-3
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear weights of continuous controls on the product grid ``omegas x accels``.

    Args:
        controls: ``(..., 2)`` controls ``(omega [rad/s], a [m/s^2])``.
        omegas: ``(Nw,)`` increasing turn rates of the grid.
        accels: ``(Na,)`` increasing accelerations of the grid.
        tolerance: controls within this distance outside the grid's range are clipped.

    Returns:
        ``idx (..., 4)`` int64 flat (omega-major) indices of the four corners and
        ``w (..., 4)`` their weights (non-negative, summing to 1).

    Raises:
        ValueError: a control is NaN/inf or outside the range by more than ``tolerance``.
    """
    check_states(controls, "controls", 2)
    omegas = omegas.to(controls)
    accels = accels.to(controls)
    w, a = controls[..., 0], controls[..., 1]
    for name, v, nodes, unit in (("turn rate", w, omegas, "rad/s"), ("acceleration", a, accels, "m/s^2")):
        lo, hi = float(nodes[0]), float(nodes[-1])
        bad = (v < lo - tolerance) | (v > hi + tolerance)
        if bool(bad.any()):
            first = bad.nonzero()[0].tolist()
            raise ValueError(
                f"control {name} {float(v[tuple(first)]):.4g} {unit} at index {first} is outside "
                f"the control bounds [{lo:g}, {hi:g}] (tolerance {tolerance:g})"
            )
    w = w.clamp(float(omegas[0]), float(omegas[-1]))
    a = a.clamp(float(accels[0]), float(accels[-1]))
    i0, i1, fw = _axis_weights(w, omegas)
    j0, j1, fa = _axis_weights(a, accels)
    Na = accels.numel()
    idx = torch.stack([i0 * Na + j0, i0 * Na + j1, i1 * Na + j0, i1 * Na + j1], -1)
    wts = torch.stack([(1 - fw) * (1 - fa), (1 - fw) * fa, fw * (1 - fa), fw * fa], -1)
    return idx, wts
