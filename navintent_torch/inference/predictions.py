"""Containers for predicted distributions of a person's future x-y position (and state).

Every predictor returns one of these so the metrics treat all methods alike:

* :class:`ParticlePrediction`: weighted samples (our PF and BF, whose exact
  enumeration is a weighted particle set);
* :class:`GaussianPrediction`: a Gaussian in x-y (constant velocity);
* :class:`GridPrediction`: an occupancy grid in x-y (the WA-CA baseline).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = [
    "ParticlePrediction",
    "GaussianPrediction",
    "GridPrediction",
    "geometric_median",
    "POINT_KINDS",
    "MEDIAN_ITERATIONS",
]

POINT_KINDS = ("mean", "median")
"""Point forecasts of a particle set: the weighted mean (minimises the expected *squared* distance)
or the weighted geometric median (minimises the expected distance, the quantity ADE/FDE average)."""

MEDIAN_ITERATIONS = 12
"""Weiszfeld iterations of :func:`geometric_median` (each one batched over every set): from the mean,
12 bring the median of skewed, heavy-tailed 2000-sample clouds up to 5 m wide within about 1 mm."""


def geometric_median(
    xy: torch.Tensor, weights: torch.Tensor | None = None, iterations: int = MEDIAN_ITERATIONS, eps: float = 1e-9
) -> torch.Tensor:
    """The weighted geometric (spatial) median of point sets, by Weiszfeld's iteration.

    ``argmin_m sum_i w_i ||x_i - m||``: the point that minimises the expected Euclidean distance to
    a draw of the set, so the point forecast of a predictive distribution that minimises its expected
    ADE/FDE (the mean minimises the expected squared distance instead).

    Args:
        xy: ``(..., M, 2)`` points (m), any leading batch shape.
        weights: ``(..., M)`` non-negative weights (normalised here); ``None``: equal weights.
        iterations: Weiszfeld steps from the weighted mean (each lowers the objective).
        eps: distances (m) below this count as ``eps`` (a point on a sample stays finite).

    Returns:
        ``(..., 2)`` medians (m). Computed about the first point of each set, so translating every
        point by ``d`` moves the median by ``d``; rotating them rotates it.
    """
    if xy.dim() < 2 or xy.shape[-1] != 2:
        raise ValueError(f"xy must be (..., M, 2), got {tuple(xy.shape)}")
    if xy.shape[-2] == 0:
        raise ValueError("geometric_median needs at least one point per set")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"iterations must be a non-negative int, got {iterations!r}")
    if weights is None:
        w = torch.full(xy.shape[:-1], 1.0 / xy.shape[-2], dtype=xy.dtype, device=xy.device)
    else:
        if weights.shape != xy.shape[:-1]:
            raise ValueError(f"weights must be {tuple(xy.shape[:-1])}, got {tuple(weights.shape)}")
        if bool((weights < 0).any()) or not bool(torch.isfinite(weights).all()):
            raise ValueError("weights must be finite and non-negative")
        w = weights.to(xy.dtype)
        w = w / w.sum(-1, keepdim=True).clamp(min=torch.finfo(xy.dtype).tiny)
    lead, M = xy.shape[:-2], xy.shape[-2]
    ref = xy[..., :1, :]
    d = (xy - ref).reshape(-1, M, 2)  # (N, M, 2) about a point of each set
    w = w.reshape(-1, M)
    x, y = d[..., 0], d[..., 1]
    m = torch.bmm(w[:, None, :], d)  # (N, 1, 2) the weighted mean to start from
    for _ in range(iterations):  # Weiszfeld: the weighted mean with weights w_i / ||x_i - m||
        r = torch.hypot(x - m[..., 0], y - m[..., 1]).clamp_(min=eps)  # (N, M)
        r = torch.div(w, r)
        m = torch.bmm(r[:, None, :], d) / r.sum(-1)[:, None, None]
    return ref[..., 0, :] + m[:, 0].reshape(*lead, 2)


def _check_point_kind(kind: str) -> None:
    if kind not in POINT_KINDS:
        raise ValueError(f"point kind must be one of {POINT_KINDS}, got {kind!r}")


@dataclass
class ParticlePrediction:
    """Weighted state particles.

    Attributes:
        states: ``(B, M, 4)`` particles ``(x [m], y [m], theta [rad], v [m/s])``.
        log_w: ``(B, M)`` log-weights, normalized (``logsumexp`` over M is 0) up to round-off:
            the moments renormalize them (in log space), so they do not depend on it.

    The moments are computed about a reference point (the heaviest particle), so they are
    translation-invariant: moving every particle by ``d`` moves the mean by exactly ``d`` up to
    the rounding of the positions themselves, even at positions of 1e6 m.
    """

    states: torch.Tensor
    log_w: torch.Tensor

    @property
    def xy(self) -> torch.Tensor:
        """``(B, M, 2)`` positions (m)."""
        return self.states[..., :2]

    def weights(self) -> torch.Tensor:
        """``(B, M)`` the normalized weights, ``softmax(log_w)`` (sum exactly 1 up to round-off)."""
        return torch.softmax(self.log_w, dim=-1)

    def _reference(self) -> torch.Tensor:
        """``(B, 4)`` the heaviest particle of each trajectory (the point moments are taken about)."""
        B, M = self.log_w.shape
        if M == 0:
            return self.states.new_zeros(B, self.states.shape[-1])
        idx = self.log_w.argmax(-1)
        return self.states[torch.arange(B, device=self.states.device), idx]

    def mean(self) -> torch.Tensor:
        """``(B, 4)`` weighted mean; the heading is the circular mean (rad)."""
        w = self.weights()
        ref = self._reference()
        lin = ref + (w[..., None] * (self.states - ref[:, None])).sum(1)
        th = torch.atan2((w * torch.sin(self.states[..., 2])).sum(1), (w * torch.cos(self.states[..., 2])).sum(1))
        return torch.stack([lin[:, 0], lin[:, 1], th, lin[:, 3]], -1)

    def mean_xy(self) -> torch.Tensor:
        """``(B, 2)`` weighted mean position (m)."""
        ref = self._reference()[:, :2]
        return ref + (self.weights()[..., None] * (self.xy - ref[:, None])).sum(1)

    def median_xy(self, iterations: int = MEDIAN_ITERATIONS) -> torch.Tensor:
        """``(B, 2)`` weighted geometric median position (m), see :func:`geometric_median`."""
        return geometric_median(self.xy, self.weights(), iterations)

    def point_xy(self, kind: str = "mean") -> torch.Tensor:
        """``(B, 2)`` the point forecast (m) of ``kind`` in :data:`POINT_KINDS`."""
        _check_point_kind(kind)
        return self.mean_xy() if kind == "mean" else self.median_xy()

    def cov_xy(self) -> torch.Tensor:
        """``(B, 2, 2)`` weighted covariance of the position (m^2)."""
        w = self.weights()
        ref = self._reference()[:, :2]
        d = self.xy - ref[:, None]
        d = d - (w[..., None] * d).sum(1, keepdim=True)
        return torch.einsum("bm,bmi,bmj->bij", w, d, d)


@dataclass
class GaussianPrediction:
    """Gaussian position prediction.

    Attributes:
        mean: ``(B, 2)`` mean position (m).
        cov: ``(B, 2, 2)`` covariance (m^2), positive definite.
        state_mean: optional ``(B, 4)`` mean state, for per-dimension errors.
    """

    mean: torch.Tensor
    cov: torch.Tensor
    state_mean: torch.Tensor | None = None

    def mean_xy(self) -> torch.Tensor:
        return self.mean

    def point_xy(self, kind: str = "mean") -> torch.Tensor:
        """``(B, 2)`` the point forecast (m): a Gaussian's geometric median is its mean."""
        _check_point_kind(kind)
        return self.mean


@dataclass
class GridPrediction:
    """Occupancy on a regular x-y grid of cell centres.

    Attributes:
        log_p: ``(B, H, W)`` normalized log-probabilities of the cells
            (``logsumexp`` over H, W is 0); H indexes x, W indexes y.
        x: ``(H,)`` cell-centre x coordinates (m), uniformly spaced.
        y: ``(W,)`` cell-centre y coordinates (m), uniformly spaced.
    """

    log_p: torch.Tensor
    x: torch.Tensor
    y: torch.Tensor

    @property
    def cell_area(self) -> float:
        return float((self.x[1] - self.x[0]) * (self.y[1] - self.y[0]))

    def mean_xy(self) -> torch.Tensor:
        """``(B, 2)`` mean position (m): the probabilities renormalized (in log space), the moments
        taken about the first cell centre (translation-invariant, like :class:`ParticlePrediction`'s)."""
        B = self.log_p.shape[0]
        p = torch.softmax(self.log_p.reshape(B, -1), -1).reshape(self.log_p.shape)
        mx = self.x[0] + (p.sum(2) * (self.x - self.x[0])).sum(1)
        my = self.y[0] + (p.sum(1) * (self.y - self.y[0])).sum(1)
        return torch.stack([mx, my], -1)

    def point_xy(self, kind: str = "mean") -> torch.Tensor:
        """``(B, 2)`` the point forecast (m): the mean, or the geometric median of the cell centres
        weighted by their probabilities (:func:`geometric_median`)."""
        _check_point_kind(kind)
        if kind == "mean":
            return self.mean_xy()
        B, H, W = self.log_p.shape
        cx, cy = torch.meshgrid(self.x, self.y, indexing="ij")  # (H, W) like log_p's cells
        centres = torch.stack([cx, cy], -1).reshape(1, H * W, 2).expand(B, H * W, 2)
        return geometric_median(centres, torch.softmax(self.log_p.reshape(B, -1), -1))
