"""Goal proposals: where the initial and re-drawn goal particles are placed.

* :func:`redraw_set`: the thesis's fixed spread-out set, rings of bearings measured from the
  person's heading;
* :func:`motion_set`: goals where the observed motion points, along the direction of travel at
  several distances, spread around it by the tracker's heading uncertainty (a person standing
  still, whose heading is unreliable, gets proposals all around);
* :class:`ProposalConfig`: the share of each, and an optional scene prior (goal poses the user
  supplies from earlier tracks of the same scene).

:meth:`IntentFilter.spread_goals <navintent_torch.inference.filter.IntentFilter.spread_goals>`
mixes them; with the default config (no motion share, no scene prior) it is the thesis's rings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..model.dynamics import check_states, wrap_angle

__all__ = ["redraw_set", "motion_set", "ProposalConfig"]


# -- the spread-out goal set -------------------------------------------------------
def redraw_set(states: torch.Tensor, radii=(2.0, 4.0, 6.0, 8.0), bearings: int = 12) -> torch.Tensor:
    """The fixed spread-out goal set around each person.

    Ring ``r`` (radius ``radii[r]`` m) has ``bearings`` goals at bearings
    ``theta + 2 pi (k + (r mod 2) / 2) / bearings`` (rad) from the person's
    heading ``theta``, ``k = 0..bearings-1``; each goal's heading is its bearing
    (pointing away from the person).

    Args:
        states: ``(B, 4)`` world-frame states.
        radii: ring radii (m).
        bearings: goals per ring.

    Returns:
        ``(B, R, 3)`` goal poses, ``R = len(radii) * bearings``, ring-major.
    """
    check_states(states, "states", 4)
    dtype, device = states.dtype, states.device
    r = torch.as_tensor(radii, dtype=dtype, device=device)
    k = torch.arange(bearings, dtype=dtype, device=device)
    offs = (torch.arange(r.numel(), device=device) % 2).to(dtype) * 0.5
    rel = 2.0 * math.pi * (k[None, :] + offs[:, None]) / bearings  # (nr, nb)
    phi = states[:, 2, None, None] + rel  # (B, nr, nb)
    x = states[:, 0, None, None] + r[None, :, None] * torch.cos(phi)
    y = states[:, 1, None, None] + r[None, :, None] * torch.sin(phi)
    return torch.stack([x, y, wrap_angle(phi)], -1).reshape(states.shape[0], r.numel() * bearings, 3)


def _cover_index(G: int, R: int, device) -> torch.Tensor:
    i = torch.arange(G, device=device)
    return (i * R) // G if G <= R else i % R


@dataclass(frozen=True)
class ProposalConfig:
    """How goal particles are proposed (initially and on re-draws).

    Attributes:
        motion_fraction: share in ``[0, 1]`` of the particles placed by :func:`motion_set`; the
            rest come from the rings (:func:`redraw_set`). 0 is the thesis's proposal.
        distances: distances (m) ahead along the direction of travel, cycled over the motion particles.
        bearing_std: spread (rad) of the motion particles' bearings around the heading, combined in
            quadrature with the tracker's heading uncertainty where the filter is given one.
        scene_fraction: share in ``[0, 1 - motion_fraction]`` of the particles drawn from a scene
            prior when the caller supplies scene goals (ignored otherwise).
        heading_offsets: goal headings of the motion proposals relative to their bearing (rad),
            cycled over the proposals of each distance (an at-rest goal pose may be approached from
            any side; ``(0.0,)``: the heading of travel).
        refresh_fraction: share in ``[0, 1)`` of the particles renewed at every update: the
            least probable ones are replaced by motion proposals at the current state, which share
            the replaced particles' probability equally (the goal marginal's total is kept; their
            (beta, gamma) conditional is the prior). A person's heading tells where they go only once
            they walk there; 0 (the thesis) never renews.
    """

    motion_fraction: float = 0.0
    distances: tuple[float, ...] = (2.0, 4.0, 6.0, 8.0)
    bearing_std: float = 0.35
    scene_fraction: float = 0.0
    heading_offsets: tuple[float, ...] = (0.0,)
    refresh_fraction: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.refresh_fraction < 1.0:
            raise ValueError(f"refresh_fraction must lie in [0, 1), got {self.refresh_fraction}")
        if not 0.0 <= self.motion_fraction <= 1.0:
            raise ValueError(f"motion_fraction must lie in [0, 1], got {self.motion_fraction}")
        if not 0.0 <= self.scene_fraction <= 1.0 - self.motion_fraction + 1e-12:
            raise ValueError(f"scene_fraction must lie in [0, 1 - motion_fraction], got {self.scene_fraction}")
        if len(self.distances) < 1 or any(not (d > 0 and math.isfinite(d)) for d in self.distances):
            raise ValueError(f"distances must be positive and finite, got {self.distances}")
        if len(self.heading_offsets) < 1 or any(not math.isfinite(o) for o in self.heading_offsets):
            raise ValueError(f"heading_offsets must be finite, got {self.heading_offsets}")
        if not (self.bearing_std >= 0 and math.isfinite(self.bearing_std)):
            raise ValueError(f"bearing_std must be finite and >= 0, got {self.bearing_std}")

    def counts(self, G: int, has_scene: bool) -> tuple[int, int, int]:
        """``(motion, scene, rings)`` particle counts of ``G`` (summing to ``G``)."""
        n_m = int(round(self.motion_fraction * G))
        n_s = int(round(self.scene_fraction * G)) if has_scene else 0
        n_s = min(n_s, G - n_m)
        return n_m, n_s, G - n_m - n_s


def motion_set(
    states: torch.Tensor,
    n: int,
    distances=(2.0, 4.0, 6.0, 8.0),
    bearing_std: float = 0.35,
    heading_std: torch.Tensor | None = None,
    heading_offsets=(0.0,),
) -> torch.Tensor:
    """``n`` goals per person where the observed motion points.

    Goal ``i`` lies at distance ``distances[i mod D]`` (m) from the person at bearing
    ``theta + sigma q_i``, where ``q_i`` are evenly spaced standard-normal quantiles (the goals of
    one distance cover the central part of ``N(0, 1)``) and ``sigma = sqrt(bearing_std^2 +
    heading_std^2)`` (rad, capped at ``pi``); its heading is its bearing (the direction of travel)
    plus ``heading_offsets[(i // D) mod len(heading_offsets)]``.

    Args:
        states: ``(B, 4)`` world-frame states (m, m, rad, m/s).
        n: goals per person (>= 0).
        distances: distances (m).
        bearing_std: spread (rad) of the bearings.
        heading_std: optional ``(B,)`` tracker heading uncertainty (rad).

    Returns:
        ``(B, n, 3)`` goal poses (m, m, rad).
    """
    check_states(states, "states", 4)
    B, dtype, device = states.shape[0], states.dtype, states.device
    if n == 0:
        return states.new_zeros((B, 0, 3))
    D = len(distances)
    i = torch.arange(n, device=device)
    dist = torch.as_tensor(distances, dtype=dtype, device=device)[i % D]  # (n,)
    per = torch.bincount(i % D, minlength=D)  # goals per distance
    rank = (i // D).to(dtype)
    level = (rank + 0.5) / per[i % D].to(dtype)
    q = math.sqrt(2.0) * torch.erfinv(2.0 * level - 1.0)  # (n,) standard-normal quantiles
    sig = torch.full((B,), float(bearing_std), dtype=dtype, device=device)
    if heading_std is not None:
        hs = torch.as_tensor(heading_std, dtype=dtype, device=device).reshape(B)
        if not bool(torch.isfinite(hs).all()) or bool((hs < 0).any()):
            raise ValueError("heading_std must be finite and >= 0")
        sig = torch.sqrt(sig**2 + hs**2)
    sig = sig.clamp(max=math.pi)
    phi = states[:, 2, None] + sig[:, None] * q[None, :]  # (B, n)
    x = states[:, 0, None] + dist[None, :] * torch.cos(phi)
    y = states[:, 1, None] + dist[None, :] * torch.sin(phi)
    off = torch.as_tensor(heading_offsets, dtype=dtype, device=device)[(i // D) % len(heading_offsets)]
    return torch.stack([x, y, wrap_angle(phi + off[None, :])], -1)
