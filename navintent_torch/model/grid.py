"""The 4D grid of the Time-To-Reach table: warped axes in x, y and v, periodic theta.

The value function is rough near the goal pose (the target is a ball of
radius 0.2 in (x, y, theta, v)) and smooth far from it, so the position and
speed axes are *warped*: nodes are uniform in a grid coordinate ``s`` and the
physical coordinate is a monotone function of ``s`` that packs nodes near 0.

* position: ``x(s) = E sinh(alpha s) / sinh(alpha)`` for ``s`` uniform in ``[-1, 1]``
  (``alpha = 0`` gives the uniform grid ``x = E s``);
* speed: ``v(s) = v_max (exp(beta s) - 1) / (exp(beta) - 1)`` for ``s`` uniform in
  ``[0, 1]`` (``beta = 0`` gives ``v = v_max s``);
* heading: ``theta_j = -pi + j 2 pi / N_theta``, periodic.

Interpolation in the table is multilinear in the grid coordinates ``s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["SinhAxis", "ExpAxis", "PeriodicAxis"]


@dataclass(frozen=True)
class SinhAxis:
    """Symmetric axis on ``[-extent, extent]`` with ``n`` nodes, denser near 0 when ``warp > 0``."""

    extent: float
    n: int
    warp: float = 0.0

    def __post_init__(self):
        if self.n < 2 or self.extent <= 0 or self.warp < 0:
            raise ValueError(f"bad axis {self}")

    def from_unit(self, s: torch.Tensor) -> torch.Tensor:
        """Physical coordinate (m) of grid coordinate ``s`` in ``[-1, 1]``."""
        if self.warp == 0:
            return self.extent * s
        return self.extent * torch.sinh(self.warp * s) / math.sinh(self.warp)

    def to_unit(self, x: torch.Tensor) -> torch.Tensor:
        """Grid coordinate ``s`` in ``[-1, 1]`` (unclamped) of physical coordinate ``x`` (m)."""
        if self.warp == 0:
            return x / self.extent
        return torch.asinh(x * (math.sinh(self.warp) / self.extent)) / self.warp

    def nodes(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """The ``n`` node coordinates (m), increasing."""
        s = torch.linspace(-1.0, 1.0, self.n, dtype=torch.float64, device=device)
        return self.from_unit(s).to(dtype)

    def min_spacing(self) -> float:
        x = self.nodes()
        return float((x[1:] - x[:-1]).min())


@dataclass(frozen=True)
class ExpAxis:
    """Axis on ``[0, top]`` with ``n`` nodes, denser near 0 when ``warp > 0``."""

    top: float
    n: int
    warp: float = 0.0

    def __post_init__(self):
        if self.n < 2 or self.top <= 0 or self.warp < 0:
            raise ValueError(f"bad axis {self}")

    def from_unit(self, s: torch.Tensor) -> torch.Tensor:
        """Physical coordinate of grid coordinate ``s`` in ``[0, 1]``."""
        if self.warp == 0:
            return self.top * s
        return self.top * torch.expm1(self.warp * s) / math.expm1(self.warp)

    def to_unit(self, v: torch.Tensor) -> torch.Tensor:
        """Grid coordinate in ``[0, 1]`` of ``v`` (clamped below at ``v = 0`` and above at ``top``)."""
        v = v.clamp(0.0, self.top)
        if self.warp == 0:
            return v / self.top
        return torch.log1p(v * (math.expm1(self.warp) / self.top)) / self.warp

    def nodes(self, dtype=torch.float64, device=None) -> torch.Tensor:
        s = torch.linspace(0.0, 1.0, self.n, dtype=torch.float64, device=device)
        return self.from_unit(s).to(dtype)


@dataclass(frozen=True)
class PeriodicAxis:
    """Heading axis: ``n`` nodes ``-pi + j 2pi/n``, periodic."""

    n: int

    @property
    def spacing(self) -> float:
        return 2.0 * math.pi / self.n

    def nodes(self, dtype=torch.float64, device=None) -> torch.Tensor:
        return (-math.pi + self.spacing * torch.arange(self.n, dtype=torch.float64, device=device)).to(dtype)

    def to_index(self, theta: torch.Tensor) -> torch.Tensor:
        """Continuous node index in ``[0, n)`` of heading ``theta`` (rad), any real value."""
        return torch.remainder(theta + math.pi, 2.0 * math.pi) / self.spacing
