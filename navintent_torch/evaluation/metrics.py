"""Evaluation metrics for predicted future positions, batched over ``B`` predictions.

Point errors
    :func:`displacement_error` (Euclidean, m), :func:`ade` / :func:`fde` (means
    over a set of horizons) and :func:`per_dimension_error` (the thesis's "DE"
    tables: absolute error in x, y, wrapped heading and speed).

Probabilistic scores, for every container of :mod:`navintent_torch.inference.predictions`
    :func:`nll`: negative log-likelihood (nats) of the true x-y position under
    the predicted density; :func:`coverage`: whether the true position lies in
    the predicted ``level`` highest-density region (HDR).

How each container is read as a density in x-y:

* :class:`~navintent_torch.inference.predictions.GaussianPrediction`: the 2D Gaussian
  ``N(mean, cov)`` (exact).
* :class:`~navintent_torch.inference.predictions.GridPrediction`: the piecewise-constant
  density ``p_cell / cell_area`` (exact). Where that density is 0 (a point
  outside the grid, or in a cell of probability 0) :func:`nll` uses a floor
  instead of ``+inf``: the density of a broad Gaussian fallback,
  ``grid_floor_weight * N(x; mu, Sigma + grid_floor_std^2 I)`` with ``mu``,
  ``Sigma`` the exact mean and covariance of the grid density (cells' spread
  ``dx^2/12``, ``dy^2/12`` included). The floor is used wherever it exceeds the
  grid density, i.e. ``log p = max(log p_grid, log p_floor)``; with the
  default weight ``1e-3`` it only matters where the grid density is (nearly) 0.
* :class:`~navintent_torch.inference.predictions.ParticlePrediction`: a weighted Gaussian
  kernel density estimate (KDE) of the particles' positions,
  ``p(x) = sum_m w_m N(x; x_m, H)``. The bandwidth matrix follows Scott's rule
  from the weighted covariance ``S`` and the Kish effective sample size
  ``n_eff = 1 / sum_m w_m^2``: ``H = n_eff^(-2/(d+4)) S`` with ``d = 2`` (in 2D
  Scott's and Silverman's rules coincide: ``(n (d+2)/4)^(-1/(d+4)) = n^(-1/6)``).
  Each principal variance of ``H`` is then raised to at least
  ``min_bandwidth^2`` (default ``min_bandwidth = 0.05`` m), so a degenerate
  particle set (one particle, or all on a line) gives a finite density. All sums
  over particles are ``logsumexp``.

All functions follow the inputs' dtype and device and raise ``ValueError`` on
bad shapes or non-finite inputs.
"""

from __future__ import annotations

import math

import torch

from ..inference.predictions import GaussianPrediction, GridPrediction, ParticlePrediction
from ..model.dynamics import check_states, wrap_angle

__all__ = [
    "displacement_error",
    "ade",
    "fde",
    "per_dimension_error",
    "nll",
    "coverage",
    "kde_bandwidth",
    "kde_log_density",
    "chi2_2_quantile",
    "MIN_BANDWIDTH",
]


MIN_BANDWIDTH = 0.05
"""Default smallest kernel standard deviation (m) of the particle KDE."""

_LOG_2PI = math.log(2.0 * math.pi)
_CHUNK_ELEMS = 1 << 22  # points x particles x batch evaluated at once by the KDE


# --------------------------------------------------------------------------- helpers


def _check_xy(xy: torch.Tensor, name: str, batch: int | None = None) -> None:
    check_states(xy, name, 2)
    if xy.dim() != 2:
        raise ValueError(f"{name} must have shape (B, 2), got {tuple(xy.shape)}")
    if batch is not None and xy.shape[0] != batch:
        raise ValueError(f"{name} has batch size {xy.shape[0]}, the prediction has {batch}")


def _check_level(level: float) -> float:
    level = float(level)
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    return level


def chi2_2_quantile(level: float) -> float:
    """The ``level`` quantile of the chi-square distribution with 2 degrees of freedom: ``-2 ln(1 - level)``."""
    return -2.0 * math.log1p(-_check_level(level))


def _gauss_log_density(d: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """``log N(d; 0, cov)`` for ``d (..., 2)`` and ``cov (..., 2, 2)`` (broadcast), via the explicit 2x2 inverse."""
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = a * c - b * b
    dx, dy = d[..., 0], d[..., 1]
    maha = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det
    return -_LOG_2PI - 0.5 * torch.log(det) - 0.5 * maha


def _check_cov(cov: torch.Tensor, name: str) -> None:
    if not torch.isfinite(cov).all():
        raise ValueError(f"{name} contains NaN or inf")
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    if not torch.allclose(b, cov[..., 1, 0], rtol=1e-5, atol=1e-9):
        raise ValueError(f"{name} must be symmetric")
    bad = ~((a > 0) & (a * c - b * b > 0))
    if bad.any():
        raise ValueError(f"{name} must be positive definite (first bad index {bad.nonzero()[0].tolist()})")


def _check_gaussian(pred: GaussianPrediction) -> int:
    _check_xy(pred.mean, "prediction.mean")
    B = pred.mean.shape[0]
    if tuple(pred.cov.shape) != (B, 2, 2):
        raise ValueError(f"prediction.cov must be (B, 2, 2) = {(B, 2, 2)}, got {tuple(pred.cov.shape)}")
    _check_cov(pred.cov, "prediction.cov")
    return B


def _check_particles(pred: ParticlePrediction) -> int:
    check_states(pred.states, "prediction.states", 4)
    if pred.states.dim() != 3 or tuple(pred.log_w.shape) != tuple(pred.states.shape[:2]):
        raise ValueError(
            f"expected states (B, M, 4) and log_w (B, M), got {tuple(pred.states.shape)} and {tuple(pred.log_w.shape)}"
        )
    if torch.isnan(pred.log_w).any() or (pred.log_w == math.inf).any():
        raise ValueError("prediction.log_w contains NaN or +inf")
    total = torch.logsumexp(pred.log_w, -1)
    if not torch.allclose(total, torch.zeros_like(total), atol=1e-4):
        raise ValueError(
            f"prediction.log_w must be normalized (logsumexp over M = 0), got up to {float(total.abs().max()):.3g}"
        )
    return pred.states.shape[0]


def _check_grid(pred: GridPrediction) -> int:
    lp = pred.log_p
    if lp.dim() != 3:
        raise ValueError(f"prediction.log_p must be (B, H, W), got {tuple(lp.shape)}")
    if pred.x.dim() != 1 or pred.y.dim() != 1 or pred.x.numel() != lp.shape[1] or pred.y.numel() != lp.shape[2]:
        raise ValueError(
            f"grid axes x {tuple(pred.x.shape)} and y {tuple(pred.y.shape)} do not match log_p "
            f"{tuple(lp.shape)} (H indexes x, W indexes y)"
        )
    if lp.shape[1] < 2 or lp.shape[2] < 2:
        raise ValueError("a GridPrediction needs at least 2 cells along each axis (to know the cell size)")
    if torch.isnan(lp).any() or (lp == math.inf).any():
        raise ValueError("prediction.log_p contains NaN or +inf")
    for ax, name in ((pred.x, "x"), (pred.y, "y")):
        d = ax[1:] - ax[:-1]
        if not (d > 0).all() or not torch.allclose(d, d[0].expand_as(d), rtol=1e-4, atol=1e-9):
            raise ValueError(f"grid axis {name} must be uniformly spaced and increasing")
    total = torch.logsumexp(lp.flatten(1), -1)
    if not torch.allclose(total, torch.zeros_like(total), atol=1e-4):
        raise ValueError(
            f"prediction.log_p must be normalized (logsumexp over cells = 0), got up to {float(total.abs().max()):.3g}"
        )
    return lp.shape[0]


def _lower_quantile(x: torch.Tensor, q: float) -> torch.Tensor:
    """Linearly interpolated ``q`` quantile along the last axis (like ``torch.quantile``, any size)."""
    srt = torch.sort(x, dim=-1).values
    pos = q * (x.shape[-1] - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, x.shape[-1] - 1)
    frac = pos - lo
    return srt[..., lo] * (1.0 - frac) + srt[..., hi] * frac


def _grid_cell_index(pred: GridPrediction, true_xy: torch.Tensor):
    """Cell indices ``(ix, iy)`` (B,) int64 of ``true_xy`` and whether each point lies inside the grid.

    Cell ``i`` covers ``[x_i - dx/2, x_i + dx/2)``.
    """
    x, y = pred.x.to(true_xy), pred.y.to(true_xy)
    dx, dy = x[1] - x[0], y[1] - y[0]
    fx = torch.floor((true_xy[:, 0] - x[0]) / dx + 0.5)
    fy = torch.floor((true_xy[:, 1] - y[0]) / dy + 0.5)
    H, W = x.numel(), y.numel()
    inside = (fx >= 0) & (fx < H) & (fy >= 0) & (fy < W)
    ix = fx.clamp(0, H - 1).long()
    iy = fy.clamp(0, W - 1).long()
    return ix, iy, inside


def _grid_moments(pred: GridPrediction, like: torch.Tensor):
    """Exact mean ``(B, 2)`` and covariance ``(B, 2, 2)`` of the piecewise-constant grid density."""
    p = pred.log_p.to(like).exp()
    x, y = pred.x.to(like), pred.y.to(like)
    dx, dy = x[1] - x[0], y[1] - y[0]
    px, py = p.sum(2), p.sum(1)
    mx, my = (px * x).sum(1), (py * y).sum(1)
    vx = (px * (x - mx[:, None]) ** 2).sum(1) + dx * dx / 12.0
    vy = (py * (y - my[:, None]) ** 2).sum(1) + dy * dy / 12.0
    cxy = torch.einsum("bij,bi,bj->b", p, x - mx[:, None], y - my[:, None])
    cov = torch.stack([torch.stack([vx, cxy], -1), torch.stack([cxy, vy], -1)], -2)
    return torch.stack([mx, my], -1), cov


# --------------------------------------------------------------------------- point errors


def displacement_error(pred_xy: torch.Tensor, true_xy: torch.Tensor) -> torch.Tensor:
    """Euclidean distance (m) between predicted and true positions.

    Args:
        pred_xy: ``(..., 2)`` predicted positions (m), e.g. ``prediction.mean_xy()``.
        true_xy: ``(..., 2)`` true positions (m), same shape.

    Returns:
        ``(...)`` errors (m); for ``(B, 2)`` inputs a ``(B,)`` tensor.
    """
    check_states(pred_xy, "pred_xy", 2)
    check_states(true_xy, "true_xy", 2)
    if pred_xy.shape != true_xy.shape:
        raise ValueError(f"pred_xy {tuple(pred_xy.shape)} and true_xy {tuple(true_xy.shape)} differ in shape")
    return torch.linalg.vector_norm(pred_xy - true_xy, dim=-1)


def _check_traj(pred_xy, true_xy, mask):
    err = displacement_error(pred_xy, true_xy)
    if err.dim() != 2:
        raise ValueError(f"expected (B, K, 2) arrays, got {tuple(pred_xy.shape)}")
    if mask is not None:
        if mask.dtype != torch.bool or tuple(mask.shape) != tuple(err.shape):
            raise ValueError(
                f"mask must be a bool tensor of shape {tuple(err.shape)}, got {mask.dtype} {tuple(mask.shape)}"
            )
    return err


def ade(pred_xy: torch.Tensor, true_xy: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Average displacement error (m): the mean over predictions and horizons.

    Args:
        pred_xy: ``(B, K, 2)`` predicted positions at ``K`` horizons (m).
        true_xy: ``(B, K, 2)`` true positions (m).
        mask: optional ``(B, K)`` bool, True where a horizon is available; the
            mean is over the True entries only.

    Returns:
        A 0-dim tensor (m).
    """
    err = _check_traj(pred_xy, true_xy, mask)
    if mask is None:
        return err.mean()
    if not mask.any():
        raise ValueError("mask selects no entries")
    return err[mask].mean()


def fde(pred_xy: torch.Tensor, true_xy: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Final displacement error (m): the mean over predictions of the error at the last horizon ``K - 1``.

    Args:
        pred_xy: ``(B, K, 2)`` predicted positions (m).
        true_xy: ``(B, K, 2)`` true positions (m).
        mask: optional ``(B, K)`` bool; only predictions whose last horizon is
            available (``mask[:, -1]``) count.

    Returns:
        A 0-dim tensor (m).
    """
    err = _check_traj(pred_xy, true_xy, mask)[:, -1]
    if mask is None:
        return err.mean()
    m = mask[:, -1]
    if not m.any():
        raise ValueError("mask selects no final horizons")
    return err[m].mean()


def per_dimension_error(pred_state: torch.Tensor, true_state: torch.Tensor) -> torch.Tensor:
    """Absolute error per state dimension (the thesis's "DE" tables).

    Args:
        pred_state: ``(B, 4)`` predicted states ``(x [m], y [m], theta [rad], v [m/s])``.
        true_state: ``(B, 4)`` true states.

    Returns:
        ``(B, 4)``: ``|dx|`` (m), ``|dy|`` (m), ``|wrap(dtheta)|`` (rad, in
        ``[0, pi]``), ``|dv|`` (m/s).
    """
    check_states(pred_state, "pred_state", 4)
    check_states(true_state, "true_state", 4)
    if pred_state.shape != true_state.shape:
        raise ValueError(
            f"pred_state {tuple(pred_state.shape)} and true_state {tuple(true_state.shape)} differ in shape"
        )
    d = pred_state - true_state
    th = wrap_angle(d[..., 2]).abs()
    return torch.stack([d[..., 0].abs(), d[..., 1].abs(), th, d[..., 3].abs()], -1)


# --------------------------------------------------------------------------- kernel density


def kde_bandwidth(pred: ParticlePrediction, min_bandwidth: float = MIN_BANDWIDTH) -> torch.Tensor:
    """Kernel covariance ``H`` (m^2) of the particle KDE: Scott's rule with a floor.

    ``H = n_eff^(-1/3) S`` (Scott's factor ``n_eff^(-1/(d+4))`` squared, ``d = 2``),
    ``S`` the weighted covariance of the positions and ``n_eff = 1 / sum w^2``;
    then every eigenvalue of ``H`` is raised to at least ``min_bandwidth^2``.

    Args:
        pred: particles ``states (B, M, 4)``, ``log_w (B, M)``.
        min_bandwidth: smallest kernel standard deviation (m), positive.

    Returns:
        ``(B, 2, 2)`` kernel covariances (m^2).
    """
    _check_particles(pred)
    if not min_bandwidth > 0:
        raise ValueError(f"min_bandwidth must be positive, got {min_bandwidth}")
    w = pred.weights()
    n_eff = 1.0 / (w * w).sum(-1)
    S = pred.cov_xy()
    S = 0.5 * (S + S.transpose(-1, -2))
    H = S * n_eff.pow(-1.0 / 3.0)[:, None, None]
    evals, evecs = torch.linalg.eigh(H)
    evals = evals.clamp_min(min_bandwidth**2)
    return torch.einsum("bij,bj,bkj->bik", evecs, evals, evecs)


def kde_log_density(
    pred: ParticlePrediction,
    points: torch.Tensor,
    min_bandwidth: float = MIN_BANDWIDTH,
    bandwidth: torch.Tensor | None = None,
) -> torch.Tensor:
    """Log-density (log 1/m^2) of the particle KDE at query points.

    Args:
        pred: particles ``states (B, M, 4)``, ``log_w (B, M)``.
        points: ``(B, N, 2)`` query positions (m).
        min_bandwidth: see :func:`kde_bandwidth`.
        bandwidth: optional precomputed ``(B, 2, 2)`` kernel covariance.

    Returns:
        ``(B, N)`` log-densities, finite.

    The sum over particles is evaluated in chunks of query points to bound memory.
    """
    B = _check_particles(pred)
    if points.dim() != 3 or points.shape[0] != B or points.shape[-1] != 2:
        raise ValueError(f"points must be (B, N, 2) with B = {B}, got {tuple(points.shape)}")
    H = kde_bandwidth(pred, min_bandwidth) if bandwidth is None else bandwidth
    xy = pred.xy.to(points)
    log_w = pred.log_w.to(points)
    M, N = xy.shape[1], points.shape[1]
    chunk = max(1, _CHUNK_ELEMS // max(1, B * M))
    out = []
    for i in range(0, N, chunk):
        q = points[:, i : i + chunk]
        d = q[:, :, None, :] - xy[:, None, :, :]  # (B, n, M, 2)
        lk = _gauss_log_density(d, H[:, None, None])
        out.append(torch.logsumexp(lk + log_w[:, None, :], -1))
    return torch.cat(out, 1)


# --------------------------------------------------------------------------- probabilistic scores


def nll(
    prediction,
    true_xy: torch.Tensor,
    *,
    min_bandwidth: float = MIN_BANDWIDTH,
    grid_floor_weight: float = 1e-3,
    grid_floor_std: float = 0.5,
) -> torch.Tensor:
    """Negative log-likelihood (nats) of the true positions under the predicted x-y density.

    Args:
        prediction: a :class:`GaussianPrediction`, :class:`GridPrediction` or
            :class:`ParticlePrediction` of batch size ``B``.
        true_xy: ``(B, 2)`` true positions (m).
        min_bandwidth: smallest KDE kernel standard deviation (m), particles only.
        grid_floor_weight, grid_floor_std: the grid's floor density (module
            docstring): weight in ``(0, 1]`` and extra standard deviation (m).

    Returns:
        ``(B,)`` ``-log p(true_xy)`` with ``p`` in 1/m^2 (finite).

    Closed forms: Gaussian ``ln(2 pi) + ln(det cov)/2 + maha^2/2``; grid
    ``-ln(p_cell) + ln(cell_area)``; particles ``-logsumexp_m(ln w_m + ln N(x; x_m, H))``.
    """
    if isinstance(prediction, GaussianPrediction):
        B = _check_gaussian(prediction)
        _check_xy(true_xy, "true_xy", B)
        d = true_xy - prediction.mean.to(true_xy)
        return -_gauss_log_density(d, prediction.cov.to(true_xy))
    if isinstance(prediction, GridPrediction):
        B = _check_grid(prediction)
        _check_xy(true_xy, "true_xy", B)
        if not 0 < grid_floor_weight <= 1 or not grid_floor_std > 0:
            raise ValueError("grid_floor_weight must lie in (0, 1] and grid_floor_std be positive")
        ix, iy, inside = _grid_cell_index(prediction, true_xy)
        lp = prediction.log_p.to(true_xy)
        log_cell = lp[torch.arange(B, device=lp.device), ix, iy]
        log_cell = torch.where(inside, log_cell, torch.full_like(log_cell, -math.inf))
        log_dens = log_cell - math.log(prediction.cell_area)
        mu, cov = _grid_moments(prediction, true_xy)
        cov = cov + (grid_floor_std**2) * torch.eye(2, dtype=cov.dtype, device=cov.device)
        log_floor = math.log(grid_floor_weight) + _gauss_log_density(true_xy - mu, cov)
        return -torch.maximum(log_dens, log_floor)
    if isinstance(prediction, ParticlePrediction):
        B = _check_particles(prediction)
        _check_xy(true_xy, "true_xy", B)
        return -kde_log_density(prediction, true_xy[:, None, :], min_bandwidth)[:, 0]
    raise TypeError(f"nll needs a Gaussian-, Grid- or ParticlePrediction, got {type(prediction).__name__}")


def coverage(
    prediction,
    true_xy: torch.Tensor,
    level: float = 0.9,
    *,
    min_bandwidth: float = MIN_BANDWIDTH,
    n_samples: int = 2000,
    generator: torch.Generator | int | None = 0,
) -> torch.Tensor:
    """Whether each true position lies in the predicted ``level`` highest-density region.

    * Gaussian (exact): ``maha^2 <= -2 ln(1 - level)``, the chi-square(2) quantile.
    * Grid (exact up to ties): cells sorted by probability; the HDR is the
      smallest set of most probable cells whose mass reaches ``level`` (within
      rounding, ``16 eps``), extended to every cell tied with the last one
      taken. Covered iff the true cell is in it; a point outside the grid is
      never covered.
    * Particles (Monte Carlo, Hyndman's HDR estimate): ``n_samples`` points are
      drawn from the KDE itself (component ``m`` with probability ``w_m``, plus
      a kernel draw ``N(0, H)``); the density threshold ``t`` is the
      ``1 - level`` quantile of the KDE density at those samples, so that the
      KDE mass of ``{p >= t}`` is ``level`` up to sampling error (about
      ``sqrt(level (1 - level) / n_samples)`` in mass). Covered iff
      ``p(true) >= t``.

    Args:
        prediction: a Gaussian-, Grid- or ParticlePrediction of batch size ``B``.
        true_xy: ``(B, 2)`` true positions (m).
        level: HDR probability in ``(0, 1)``.
        min_bandwidth: smallest KDE kernel standard deviation (m), particles only.
        n_samples: KDE samples per prediction, particles only.
        generator: a ``torch.Generator``, an int seed (default 0: reproducible),
            or ``None`` for the global RNG; particles only.

    Returns:
        ``(B,)`` bool.
    """
    level = _check_level(level)
    if isinstance(prediction, GaussianPrediction):
        B = _check_gaussian(prediction)
        _check_xy(true_xy, "true_xy", B)
        d = true_xy - prediction.mean.to(true_xy)
        cov = prediction.cov.to(true_xy)
        a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
        maha = (c * d[:, 0] ** 2 - 2 * b * d[:, 0] * d[:, 1] + a * d[:, 1] ** 2) / (a * c - b * b)
        return maha <= chi2_2_quantile(level)
    if isinstance(prediction, GridPrediction):
        B = _check_grid(prediction)
        _check_xy(true_xy, "true_xy", B)
        lp = prediction.log_p.to(true_xy)
        p = lp.flatten(1).exp()
        srt = torch.sort(p, dim=-1, descending=True).values
        csum = torch.cumsum(srt, -1)
        tol = 16.0 * torch.finfo(p.dtype).eps
        n_before = (csum < level - tol).sum(-1).clamp(max=p.shape[1] - 1)
        thresh = srt.gather(1, n_before[:, None])[:, 0]
        ix, iy, inside = _grid_cell_index(prediction, true_xy)
        p_true = lp[torch.arange(B, device=lp.device), ix, iy].exp()
        return inside & (p_true > 0) & (p_true >= thresh)
    if isinstance(prediction, ParticlePrediction):
        B = _check_particles(prediction)
        _check_xy(true_xy, "true_xy", B)
        if int(n_samples) < 10:
            raise ValueError(f"n_samples must be at least 10, got {n_samples}")
        gen = generator
        if isinstance(generator, int):
            gen = torch.Generator(device=true_xy.device)
            gen.manual_seed(generator)
        H = kde_bandwidth(prediction, min_bandwidth).to(true_xy)
        w = prediction.log_w.to(true_xy).exp()
        comp = torch.multinomial(w, int(n_samples), replacement=True, generator=gen)  # (B, S)
        centres = prediction.xy.to(true_xy).gather(1, comp[..., None].expand(-1, -1, 2))
        z = torch.randn(centres.shape, dtype=true_xy.dtype, device=true_xy.device, generator=gen)
        L = torch.linalg.cholesky(H)
        samples = centres + torch.einsum("bij,bsj->bsi", L, z)
        pts = torch.cat([true_xy[:, None, :], samples], 1)
        logp = kde_log_density(prediction, pts, min_bandwidth, bandwidth=H)
        t = _lower_quantile(logp[:, 1:], 1.0 - level)
        return logp[:, 0] >= t
    raise TypeError(f"coverage needs a Gaussian-, Grid- or ParticlePrediction, got {type(prediction).__name__}")
