"""Scores of sampled future trajectories, as the ETH/UCY literature computes them, batched.

A forecast of ``B`` windows is ``S`` sampled trajectories of ``K`` positions each,
``samples (B, S, K, 2)`` (m), scored against the true positions ``truth (B, K, 2)``:

* :func:`best_of_n`: the smallest ADE and the smallest FDE over the first ``n`` samples, per
  window (each minimised on its own, as Trajectron++'s ``compute_batch_statistics(best_of=True)``
  does: ``np.min`` of the per-sample ADEs and of the per-sample FDEs).
* :func:`scott_kde_log_density` / :func:`kde_nll`: Trajectron++'s KDE negative log-likelihood
  (``compute_kde_nll``): at every step ``k`` a 2-D Gaussian kernel density estimate of the ``S``
  sampled positions, exactly scipy's ``gaussian_kde`` with its default Scott bandwidth (kernel
  covariance ``n^(-2/6) C``, ``C`` the unbiased sample covariance, ``n = S``); the log-density of
  the true position, clamped below at ``log_pdf_floor`` (-20); averaged over the ``K`` steps and
  negated. The caller averages over windows. Where a step's sample covariance is singular scipy
  raises ``LinAlgError`` and Trajectron++ records ``nan``; here that window's value is ``nan``
  and :func:`kde_nll` also returns a mask of such windows, so a caller can count them.
* :func:`kde_hdr_coverage`: whether the true position lies in the ``level`` highest-density
  region of the same kernel density (Hyndman's estimate: the threshold is the ``1 - level``
  quantile of the density at ``n_draws`` points drawn from the density itself).

The densities are computed in whitened coordinates (one batched matrix product and one
``logsumexp`` per block of queries), the centring and whitening in float64 and the sums over
samples in ``compute_dtype`` (float64 reproduces scipy to round-off; the float32 default is within
about 1e-5 nats and several times faster), in blocks of windows to bound memory, with no Python
loop over windows, samples or steps.
"""

from __future__ import annotations

import math

import torch

__all__ = ["best_of_n", "scott_kde_bandwidth", "scott_kde_log_density", "kde_nll", "kde_hdr_coverage", "LOG_PDF_FLOOR"]

LOG_PDF_FLOOR = -20.0
"""Trajectron++'s lower bound on a step's KDE log-density (``log_pdf_lower_bound``)."""

_LOG_2PI = math.log(2.0 * math.pi)
_BLOCK_ELEMS = 1 << 22  # query points x samples evaluated at once


def _all_finite(x: torch.Tensor) -> bool:
    """Whether every element is finite, in one pass (a NaN or inf makes the float64 sum non-finite)."""
    return bool(torch.isfinite(x.sum(dtype=torch.float64)))


def _check_samples(
    samples: torch.Tensor, truth: torch.Tensor | None = None, n: int | None = None
) -> tuple[int, int, int]:
    if not isinstance(samples, torch.Tensor) or samples.dim() != 4 or samples.shape[-1] != 2:
        raise ValueError(
            f"samples must be a (B, S, K, 2) tensor, got "
            f"{tuple(samples.shape) if isinstance(samples, torch.Tensor) else type(samples).__name__}"
        )
    B, S, K, _ = samples.shape
    if S < 1 or K < 1:
        raise ValueError(f"samples needs at least one sample and one step, got {tuple(samples.shape)}")
    if not _all_finite(samples if n is None else samples[:, :n]):
        raise ValueError("samples contain NaN or inf")
    if truth is not None:
        if tuple(truth.shape) != (B, K, 2):
            raise ValueError(f"truth must be (B, K, 2) = {(B, K, 2)}, got {tuple(truth.shape)}")
        if not _all_finite(truth):
            raise ValueError("truth contains NaN or inf")
    return B, S, K


def best_of_n(samples: torch.Tensor, truth: torch.Tensor, n: int = 20) -> tuple[torch.Tensor, torch.Tensor]:
    """Best-of-``n`` ADE and FDE per window.

    Args:
        samples: ``(B, S, K, 2)`` sampled trajectories (m), ``S >= n``; the first ``n`` are used.
        truth: ``(B, K, 2)`` true positions (m).
        n: samples to take the minimum over.

    Returns:
        ``(ade (B,), fde (B,))`` (m): ``min_s mean_k |x_sk - y_k|`` and ``min_s |x_sK - y_K|``.
    """
    S = samples.shape[1] if isinstance(samples, torch.Tensor) and samples.dim() == 4 else 0
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= max(S, 1):
        raise ValueError(f"n must be an int in [1, {S}], got {n!r}")
    _check_samples(samples, truth, n)
    err = torch.linalg.vector_norm(samples[:, :n].double() - truth[:, None].double(), dim=-1)  # (B, n, K)
    return err.mean(-1).min(-1).values, err[..., -1].min(-1).values


def scott_kde_bandwidth(points: torch.Tensor) -> torch.Tensor:
    """Kernel covariances of scipy's ``gaussian_kde`` with Scott's rule, batched.

    Args:
        points: ``(..., S, 2)`` samples (m), ``S >= 2``.

    Returns:
        ``(..., 2, 2)`` float64 kernel covariances (m^2): ``S^(-1/3) C`` with ``C`` the unbiased
        sample covariance (``d = 2``: Scott's factor ``S^(-1/(d+4))`` squared).
    """
    S = points.shape[-2]
    if S < 2:
        raise ValueError(f"a kernel density needs at least 2 samples, got {S}")
    p = points.double()
    c = p - p.mean(-2, keepdim=True)
    C = c.transpose(-1, -2) @ c / (S - 1)
    return C * (S ** (-1.0 / 3.0))


class _WhitenedKDE:
    """The Scott KDE of ``points (N, S, 2)`` in whitened coordinates.

    With ``H = L L^T`` (Cholesky) and ``u = L^-1 (x - m)`` (``m`` the sample mean), the
    log-density at ``q`` is ``-log 2 pi - log det L - log S - |u_q|^2 / 2 +
    logsumexp_s(u_q . u_s - |u_s|^2 / 2)``: one batched matrix product and one ``logsumexp`` per
    block of queries. The whitened samples are ``O(S^(1/6))`` from the origin, so the expansion of
    ``|u_q - u_s|^2`` loses nothing to cancellation and ``compute_dtype`` may be float32 (the
    centring and whitening are done in float64).
    """

    def __init__(self, points: torch.Tensor, compute_dtype=torch.float32):
        N, S, _ = points.shape
        self.S, self.dtype = S, compute_dtype
        p = points.to(compute_dtype)
        mean = (points.sum(1, dtype=torch.float64) / S).to(compute_dtype)  # (N, 2), rounded like the samples
        self.mean = mean.double()
        c = p - mean[:, None]  # centred samples, (N, S, 2)
        c64 = c.double()
        C = c64.transpose(1, 2) @ c64 / (S - 1)  # unbiased sample covariance (N, 2, 2), in float64
        H = C * (S ** (-1.0 / 3.0))
        a, b, c2 = H[:, 0, 0], H[:, 0, 1], H[:, 1, 1]
        det = a * c2 - b * b
        self.singular = ~(det > 1e-12 * (a * c2).clamp_min(torch.finfo(torch.float64).tiny)) | ~torch.isfinite(det)
        a = torch.where(self.singular, torch.ones_like(a), a)
        c2 = torch.where(self.singular, torch.ones_like(c2), c2)
        b = torch.where(self.singular, torch.zeros_like(b), b)
        l11 = a.sqrt()
        l21 = b / l11
        l22 = (c2 - l21 * l21).clamp_min(1e-300).sqrt()
        self.linv = torch.stack(
            [torch.stack([1.0 / l11, torch.zeros_like(l11)], -1), torch.stack([-l21 / (l11 * l22), 1.0 / l22], -1)], -2
        )  # (N, 2, 2)
        self.chol = (l11, l21, l22)
        self.const = -_LOG_2PI - torch.log(l11) - torch.log(l22) - math.log(S)  # (N,)
        self.u_t = self.linv.to(compute_dtype) @ c.transpose(1, 2)  # (N, 2, S) whitened samples
        self.bias = (-0.5 * (self.u_t * self.u_t).sum(1))[:, None, :]  # (N, 1, S)

    def log_density(self, queries: torch.Tensor) -> torch.Tensor:
        """``(N, Q)`` float64 log-densities at ``queries (N, Q, 2)`` (m); ``nan`` where singular."""
        uq = (queries.double() - self.mean[:, None]) @ self.linv.transpose(-1, -2)  # (N, Q, 2)
        N, Q, _ = uq.shape
        out = []
        step = max(1, _BLOCK_ELEMS // max(1, N * self.S))
        uqc = uq.to(self.dtype)
        for q0 in range(0, Q, step):  # blocks of query points bound the memory
            A = torch.baddbmm(self.bias, uqc[:, q0 : q0 + step], self.u_t)  # (N, q, S)
            out.append(torch.logsumexp(A, -1))
        lse = torch.cat(out, 1).double()
        lp = lse - 0.5 * (uq * uq).sum(-1) + self.const[:, None]
        return lp.masked_fill(self.singular[:, None], float("nan"))


def scott_kde_log_density(
    samples: torch.Tensor, queries: torch.Tensor, compute_dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """Log-density of the per-step Scott kernel density of the samples at query points.

    Args:
        samples: ``(B, S, K, 2)`` sampled trajectories (m).
        queries: ``(B, K, Q, 2)`` query positions per step (m).
        compute_dtype: dtype of the sums over samples (float64: scipy's numbers to round-off;
            float32: about 1e-5 nats, several times faster).

    Returns:
        ``(B, K, Q)`` float64 log-densities (log 1/m^2), scipy's ``gaussian_kde(samples[b, :, k].T)
        .logpdf(queries[b, k].T)``; ``nan`` for a step whose sample covariance is singular.
    """
    B, S, K = _check_samples(samples)
    if queries.dim() != 4 or tuple(queries.shape[:2]) != (B, K) or queries.shape[-1] != 2:
        raise ValueError(f"queries must be (B, K, Q, 2) with B, K = {B}, {K}, got {tuple(queries.shape)}")
    return _step_log_density(samples, queries, compute_dtype)


def _step_log_density(samples, queries, compute_dtype):
    B, S, K, _ = samples.shape
    pts = samples.transpose(1, 2).reshape(B * K, S, 2)
    kde = _WhitenedKDE(pts, compute_dtype)
    return kde.log_density(queries.reshape(B * K, -1, 2)).reshape(B, K, -1)


def kde_nll(
    samples: torch.Tensor,
    truth: torch.Tensor,
    log_pdf_floor: float = LOG_PDF_FLOOR,
    block: int = 256,
    compute_dtype: torch.dtype = torch.float32,
    per_step: bool = False,
):
    """Trajectron++'s KDE negative log-likelihood per window (module docstring).

    Args:
        samples: ``(B, S, K, 2)`` sampled trajectories (m); Trajectron++ uses ``S = 2000``.
        truth: ``(B, K, 2)`` true positions (m).
        log_pdf_floor: lower clamp of each step's log-density (-20).
        block: windows evaluated at once (memory ``block * K * S`` numbers, times a few).
        compute_dtype: dtype of the sums over samples (see :func:`scott_kde_log_density`).

        per_step: also return the ``(B, K)`` per-step values ``-max(log p_k(y_k), floor)``
            (the NLL at one horizon, e.g. the last: 4.8 s on ETH/UCY).

    Returns:
        ``(nll (B,), singular (B,) bool)``: ``-mean_k max(log p_k(y_k), floor)`` (nats), ``nan``
        where some step's sample covariance is singular (``singular`` True); with ``per_step``
        a third tensor ``(B, K)`` (``nan`` where that step's covariance is singular).
    """
    B, S, K = _check_samples(samples, truth)
    if not math.isfinite(log_pdf_floor):
        raise ValueError(f"log_pdf_floor must be finite, got {log_pdf_floor}")
    out, sing, steps = [], [], []
    for b0 in range(0, B, block):  # blocks of windows bound the memory
        s, t = samples[b0 : b0 + block], truth[b0 : b0 + block]
        lp = _step_log_density(s, t.double()[:, :, None, :], compute_dtype)[..., 0]  # (b, K)
        bad = torch.isnan(lp).any(-1)
        out.append(-lp.clamp_min(log_pdf_floor).mean(-1).masked_fill(bad, float("nan")))
        sing.append(bad)
        steps.append(-lp.clamp_min(log_pdf_floor))  # clamp_min keeps nan
    if per_step:
        return torch.cat(out), torch.cat(sing), torch.cat(steps)
    return torch.cat(out), torch.cat(sing)


def kde_hdr_coverage(
    samples: torch.Tensor,
    truth: torch.Tensor,
    normals: torch.Tensor,
    level: float = 0.9,
    compute_dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Whether each true position lies in the ``level`` highest-density region of the Scott KDE.

    The threshold is Hyndman's: the ``1 - level`` quantile (linear interpolation) of the density
    at ``D`` points drawn from the density itself, the first ``D`` samples each moved by a
    kernel draw ``L z`` (``L L^T = H``, ``z = normals``); the KDE mass above it is ``level`` up to
    sampling error (about ``sqrt(level (1 - level) / D)``).

    Args:
        samples: ``(B, S, 2)`` sampled positions at one step (m), ``S >= D``.
        truth: ``(B, 2)`` true positions (m).
        normals: ``(B, D, 2)`` standard normals (the caller's random stream).
        level: the region's probability, in ``(0, 1)``.
        compute_dtype: dtype of the sums over samples.

    Returns:
        ``(B,)`` bool; False where the sample covariance is singular.
    """
    if samples.dim() != 3 or samples.shape[-1] != 2 or tuple(truth.shape) != (samples.shape[0], 2):
        raise ValueError(f"need samples (B, S, 2) and truth (B, 2), got {tuple(samples.shape)}, {tuple(truth.shape)}")
    B, S, _ = samples.shape
    if normals.dim() != 3 or normals.shape[0] != B or normals.shape[-1] != 2 or not 2 <= normals.shape[1] <= S:
        raise ValueError(f"normals must be (B, D, 2) with 2 <= D <= S = {S}, got {tuple(normals.shape)}")
    if not 0.0 < float(level) < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    if not (_all_finite(samples) and _all_finite(truth)):
        raise ValueError("samples or truth contain NaN or inf")
    kde = _WhitenedKDE(samples, compute_dtype)
    D = normals.shape[1]
    l11, l21, l22 = kde.chol
    z = normals.double()
    draws = samples[:, :D].double() + torch.stack(
        [l11[:, None] * z[..., 0], l21[:, None] * z[..., 0] + l22[:, None] * z[..., 1]], -1
    )
    lp = kde.log_density(torch.cat([truth.double()[:, None, :], draws], 1))
    srt = torch.sort(lp[:, 1:], dim=-1).values
    pos = (1.0 - float(level)) * (D - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, D - 1)
    frac = pos - lo
    thresh = srt[:, lo] * (1.0 - frac) + srt[:, hi] * frac
    return (lp[:, 0] >= thresh) & ~kde.singular
