"""Extended Dubins car: the human motion model.

State ``z = (x, y, theta, v)``: position (m), heading (rad), speed (m/s).
Control ``u = (omega, a)``: turn rate (rad/s), acceleration (m/s^2).

Continuous time::

    xdot = v cos(theta),  ydot = v sin(theta),  thetadot = omega,  vdot = a

The discrete model used by the policy, the filter and the predictors is the
explicit Euler step of length ``h`` (0.2 s by default)::

    x' = x + h v cos(theta)
    y' = y + h v sin(theta)
    theta' = wrap(theta + h omega)
    v' = clip(v + h a, 0, v_max)

Speed bounds: the new speed is clipped to ``[0, v_max]`` (2.2 m/s). A person
cannot walk backwards or faster than ``v_max``; braking at ``v = 0`` leaves the
person standing, accelerating at ``v_max`` keeps ``v_max``. The position update
uses the speed *before* the step, exactly as in the Euler scheme, so the clip
never changes the position of the step in which it happens.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = [
    "V_MAX",
    "A_MAX",
    "OMEGA_MAX",
    "DEFAULT_H",
    "ControlSet",
    "default_controls",
    "wrap_angle",
    "step",
    "check_states",
    "product_axes",
]


V_MAX = 2.2
"""Largest walking speed (m/s)."""
A_MAX = 1.0
"""Largest absolute acceleration (m/s^2)."""
OMEGA_MAX = 1.5
"""Largest absolute turn rate (rad/s)."""
DEFAULT_H = 0.2
"""Default time step of the discrete model (s)."""


def wrap_angle(theta: torch.Tensor) -> torch.Tensor:
    """Wrap angles (rad) to ``[-pi, pi)``; any shape."""
    return torch.remainder(theta + math.pi, 2.0 * math.pi) - math.pi


def _all_finite(t: torch.Tensor) -> bool:
    """Whether ``t`` is free of NaN and inf: ``0 * t`` sums to 0 exactly unless ``t`` has one
    (``0 * inf`` and ``0 * NaN`` are NaN); two operations instead of ``isfinite(t).all()``'s five."""
    return bool((t * 0.0).sum() == 0.0)


def check_states(states: torch.Tensor, name: str = "states", dim: int = 4) -> None:
    """Raise ``ValueError`` unless ``states`` is a floating tensor ``(..., dim)`` free of NaN/inf."""
    if not isinstance(states, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(states).__name__}")
    if states.dim() < 1 or states.shape[-1] != dim:
        raise ValueError(f"{name} must have shape (..., {dim}), got {tuple(states.shape)}")
    if not states.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {states.dtype}")
    if not _all_finite(states):
        bad = (~torch.isfinite(states)).any(-1).nonzero()
        raise ValueError(f"{name} contains NaN or inf (first bad index {bad[0].tolist()})")


@dataclass(frozen=True)
class ControlSet:
    """A discrete set of controls, the product ``omegas x accels``.

    Attributes:
        omegas: turn rates (rad/s).
        accels: accelerations (m/s^2).

    The flattened order is omega-major: control ``k = i * len(accels) + j``
    is ``(omegas[i], accels[j])``.
    """

    omegas: tuple[float, ...] = (-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5)
    accels: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)

    def __post_init__(self):
        if len(self.omegas) == 0 or len(self.accels) == 0:
            raise ValueError("a control set needs at least one turn rate and one acceleration")
        if any(abs(w) > OMEGA_MAX + 1e-9 for w in self.omegas):
            raise ValueError(f"turn rates must lie in [-{OMEGA_MAX}, {OMEGA_MAX}] rad/s, got {self.omegas}")
        if any(abs(a) > A_MAX + 1e-9 for a in self.accels):
            raise ValueError(f"accelerations must lie in [-{A_MAX}, {A_MAX}] m/s^2, got {self.accels}")

    def __len__(self) -> int:
        return len(self.omegas) * len(self.accels)

    def tensor(self, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
        """The controls as a tensor ``(U, 2)`` of ``(omega, a)`` rows (rad/s, m/s^2)."""
        w = torch.tensor(self.omegas, dtype=dtype, device=device)
        a = torch.tensor(self.accels, dtype=dtype, device=device)
        return torch.stack(torch.meshgrid(w, a, indexing="ij"), -1).reshape(-1, 2)


def default_controls(dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """The thesis's 35 controls as a tensor ``(35, 2)`` of ``(omega, a)`` (rad/s, m/s^2)."""
    return ControlSet().tensor(dtype=dtype, device=device)


def step(states: torch.Tensor, controls: torch.Tensor, h: float = DEFAULT_H, v_max: float = V_MAX) -> torch.Tensor:
    """One Euler step of the extended Dubins car.

    Args:
        states: ``(..., 4)`` states ``(x [m], y [m], theta [rad], v [m/s])``.
        controls: ``(..., 2)`` controls ``(omega [rad/s], a [m/s^2])``; broadcast
            against ``states`` over the leading dimensions.
        h: time step (s), positive.
        v_max: speed bound (m/s); the new speed is clipped to ``[0, v_max]``.

    Returns:
        ``(..., 4)`` next states, the broadcast of the leading shapes, with
        ``theta`` wrapped to ``[-pi, pi)``.
    """
    check_states(states, "states", 4)
    check_states(controls, "controls", 2)
    if not h > 0:
        raise ValueError(f"time step h must be positive, got {h}")
    return _step(states, controls, h, v_max)


def _step(states: torch.Tensor, controls: torch.Tensor, h: float, v_max: float = V_MAX) -> torch.Tensor:
    """:func:`step` without the input checks (for loops whose states are finite by construction)."""
    x, y, th, v = states.unbind(-1)
    w, a = controls.unbind(-1)
    nx = x + h * v * torch.cos(th)
    ny = y + h * v * torch.sin(th)
    nth = wrap_angle(th + h * w)
    nv = (v + h * a).clamp(0.0, v_max)
    return torch.stack(torch.broadcast_tensors(nx, ny, nth, nv), -1)


def product_axes(controls: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The axes of a product control set in omega-major order, or ``None``.

    Args:
        controls: ``(U, 2)`` controls ``(omega [rad/s], a [m/s^2])``.

    Returns:
        ``omegas (Nw,)`` and ``accels (Na,)``, increasing, with
        ``controls[i * Na + j] == (omegas[i], accels[j])``, if the set is such a
        grid (as :class:`ControlSet` makes it); ``None`` otherwise.
    """
    check_states(controls, "controls", 2)
    if controls.dim() != 2:
        raise ValueError(f"controls must have shape (U, 2), got {tuple(controls.shape)}")
    w = torch.unique(controls[:, 0])
    a = torch.unique(controls[:, 1])
    grid = torch.stack(torch.meshgrid(w, a, indexing="ij"), -1).reshape(-1, 2)
    if grid.shape != controls.shape or not torch.equal(grid, controls):
        return None
    return w, a
