"""Constant-velocity (CV) baseline with a Gaussian spread fitted by maximum likelihood.

Mean: from the (smoothed) current state ``z = (x, y, theta, v)`` the person keeps
heading and speed, so at horizon ``t = k h`` seconds::

    mean(t) = (x, y) + t v (cos theta, sin theta),  theta(t) = theta,  v(t) = v

Spread: the error ``e = p_true(t) - mean(t)`` is modelled as a zero-mean Gaussian
with independent components along the heading (``e_par = e . (cos, sin)``) and
across it (``e_perp = e . (-sin, cos)``), so the world-frame covariance is
``R(theta) diag(var_par(t), var_perp(t)) R(theta)^T``. Two variance models:

* per-horizon table (used for every horizon the model was fitted at): one
  ``(var_par_k, var_perp_k)`` per fitted horizon ``t_k``. Closed-form MLE:
  ``var_par_k = mean(e_par^2)`` and ``var_perp_k = mean(e_perp^2)`` over every
  (origin, horizon ``k``) pair of the training tracks.
* rate model (any other horizon, and the defaults): ``var(t) = (r t)^2``, i.e.
  the person's true velocity differs from the estimated one by a Gaussian
  velocity error of standard deviation ``r_par``, ``r_perp`` (m/s). Closed-form
  MLE pooled over all fitted horizons: ``r^2 = mean(e^2 / t^2)``.

Every variance is finally raised to at least ``min_std^2`` (a position-noise
floor that also keeps the covariance positive definite when errors vanish).
Origins of overlapping windows of one track are treated as independent (a
composite likelihood; the estimates stay consistent).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ..inference.predictions import GaussianPrediction
from ..model.dynamics import DEFAULT_H, check_states

__all__ = ["CVBaseline", "DEFAULT_RATE_PAR", "DEFAULT_RATE_PERP", "DEFAULT_MIN_STD"]

DEFAULT_RATE_PAR = 0.20
"""Default velocity-error standard deviation along the heading (m/s)."""
DEFAULT_RATE_PERP = 0.25
"""Default velocity-error standard deviation across the heading (m/s)."""
DEFAULT_MIN_STD = 0.05
"""Default floor of the position standard deviation (m)."""


def _pad_tracks(tracks, mask):
    """``(B, T, 4)`` states and ``(B, T)`` bool mask from a list of ``(T_i, 4)`` tensors or a padded tensor."""
    if isinstance(tracks, torch.Tensor):
        if tracks.dim() != 3 or tracks.shape[-1] != 4:
            raise ValueError(f"padded tracks must be (B, T, 4), got {tuple(tracks.shape)}")
        if mask is None:
            mask = torch.ones(tracks.shape[:2], dtype=torch.bool, device=tracks.device)
        if mask.dtype != torch.bool or tuple(mask.shape) != tuple(tracks.shape[:2]):
            raise ValueError(
                f"mask must be a bool tensor of shape {tuple(tracks.shape[:2])}, got {mask.dtype} {tuple(mask.shape)}"
            )
        states = tracks
    else:
        if mask is not None:
            raise ValueError("mask is only for padded (B, T, 4) tracks; a list needs none")
        tracks = list(tracks)
        if not tracks:
            raise ValueError("no training tracks given")
        for i, t in enumerate(tracks):
            if not isinstance(t, torch.Tensor) or t.dim() != 2 or t.shape[-1] != 4:
                raise ValueError(
                    f"track {i} must be a (T, 4) tensor, got "
                    f"{tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__}"
                )
        T = max(t.shape[0] for t in tracks)
        ref = tracks[0]
        states = torch.zeros(len(tracks), T, 4, dtype=ref.dtype, device=ref.device)
        mask = torch.zeros(len(tracks), T, dtype=torch.bool, device=ref.device)
        for i, t in enumerate(tracks):  # data assembly, not a hot path
            states[i, : t.shape[0]] = t.to(states)
            mask[i, : t.shape[0]] = True
    if not states.is_floating_point():
        raise ValueError(f"tracks must be floating point, got {states.dtype}")
    if not torch.isfinite(states[mask]).all():
        raise ValueError("tracks contain NaN or inf at valid (unmasked) samples")
    states = torch.where(mask[..., None], states, torch.zeros_like(states))
    return states, mask


def _cv_errors(states: torch.Tensor, mask: torch.Tensor, k: int, h: float):
    """Along/across-heading CV errors at horizon ``k`` for every valid origin: ``(e_par, e_perp)`` 1-D."""
    T = states.shape[1]
    if k >= T:
        return states.new_zeros(0), states.new_zeros(0)
    o, tgt = states[:, : T - k], states[:, k:, :2]
    valid = mask[:, : T - k] & mask[:, k:]
    t = k * h
    c, s = torch.cos(o[..., 2]), torch.sin(o[..., 2])
    e = tgt - o[..., :2] - t * o[..., 3:4] * torch.stack([c, s], -1)
    e_par = e[..., 0] * c + e[..., 1] * s
    e_perp = -e[..., 0] * s + e[..., 1] * c
    return e_par[valid], e_perp[valid]


@dataclass(frozen=True)
class CVBaseline:
    """Constant-velocity predictor with a Gaussian spread (module docstring for the model).

    Attributes:
        rate_par: velocity-error standard deviation along the heading (m/s).
        rate_perp: velocity-error standard deviation across the heading (m/s).
        min_std: floor of the position standard deviation (m), positive.
        horizons_s: fitted horizons (s) of the per-horizon table (empty: none).
        var_par: per-horizon variances along the heading (m^2), one per ``horizons_s``.
        var_perp: per-horizon variances across the heading (m^2).
        n_samples: number of (origin, horizon) pairs behind each table entry.
    """

    rate_par: float = DEFAULT_RATE_PAR
    rate_perp: float = DEFAULT_RATE_PERP
    min_std: float = DEFAULT_MIN_STD
    horizons_s: tuple[float, ...] = ()
    var_par: tuple[float, ...] = ()
    var_perp: tuple[float, ...] = ()
    n_samples: tuple[int, ...] = ()

    def __post_init__(self):
        if not (self.rate_par >= 0 and self.rate_perp >= 0 and self.min_std > 0):
            raise ValueError(
                f"rates must be >= 0 and min_std > 0, got {self.rate_par}, {self.rate_perp}, {self.min_std}"
            )
        n = len(self.horizons_s)
        if not (len(self.var_par) == len(self.var_perp) == n) or (self.n_samples and len(self.n_samples) != n):
            raise ValueError("horizons_s, var_par, var_perp (and n_samples) must have equal lengths")
        if any(not math.isfinite(v) or v < 0 for v in self.var_par + self.var_perp):
            raise ValueError("per-horizon variances must be finite and >= 0")

    @classmethod
    def default(cls) -> CVBaseline:
        """The built-in model for when no training data is given.

        Rate model only, ``rate_par = 0.20`` and ``rate_perp = 0.25`` m/s,
        ``min_std = 0.05`` m: rough values that give a mean error of about 1.35 m
        at 4.8 s, the order of magnitude of constant-velocity errors on the
        ETH/UCY benchmark. Fit on training data whenever it is available.
        """
        return cls()

    @classmethod
    def fit(
        cls,
        tracks,
        h: float,
        horizons_steps: Sequence[int],
        mask: torch.Tensor | None = None,
        min_std: float = DEFAULT_MIN_STD,
    ) -> CVBaseline:
        """Maximum-likelihood fit on training tracks (closed form, module docstring).

        Args:
            tracks: a list of ``(T_i, 4)`` state tensors ``(x [m], y [m], theta
                [rad], v [m/s])`` sampled every ``h`` s (smoothed states), or a
                padded ``(B, T, 4)`` tensor with ``mask``.
            h: the tracks' time step (s).
            horizons_steps: horizons ``k >= 1`` (steps of ``h``) to fit.
            mask: ``(B, T)`` bool, True at valid samples of padded tracks; a
                False sample is a missing one, the time grid stays uniform.
            min_std: floor of the position standard deviation (m).

        Returns:
            A fitted :class:`CVBaseline` (per-horizon table for ``horizons_steps``
            plus the pooled rate model).

        Raises:
            ValueError: bad tracks, or fewer than 2 (origin, horizon) pairs at a horizon.
        """
        if not h > 0:
            raise ValueError(f"time step h must be positive, got {h}")
        hs = list(horizons_steps)
        if not hs or any(isinstance(k, bool) or int(k) != k or k < 1 for k in hs):
            raise ValueError(f"horizons_steps must be a non-empty list of integers >= 1, got {horizons_steps}")
        ks = sorted(set(int(k) for k in hs))
        states, mask = _pad_tracks(tracks, mask)
        var_par, var_perp, counts = [], [], []
        sum_par = sum_perp = 0.0
        n_total = 0
        for k in ks:  # loop over horizons
            e_par, e_perp = _cv_errors(states, mask, k, h)
            n = int(e_par.numel())
            if n < 2:
                raise ValueError(
                    f"only {n} (origin, horizon) pairs at horizon k = {k}; need at least 2 (tracks too short?)"
                )
            var_par.append(float((e_par**2).mean()))
            var_perp.append(float((e_perp**2).mean()))
            counts.append(n)
            t2 = (k * h) ** 2
            sum_par += float((e_par**2).sum()) / t2
            sum_perp += float((e_perp**2).sum()) / t2
            n_total += n
        return cls(
            rate_par=math.sqrt(sum_par / n_total),
            rate_perp=math.sqrt(sum_perp / n_total),
            min_std=min_std,
            horizons_s=tuple(k * h for k in ks),
            var_par=tuple(var_par),
            var_perp=tuple(var_perp),
            n_samples=tuple(counts),
        )

    def variances(self, t: float) -> tuple[float, float]:
        """``(var_par, var_perp)`` (m^2) at horizon ``t`` (s).

        The table entry if ``t`` was fitted, else the rate model; floored at ``min_std^2``.
        """
        if not t >= 0:
            raise ValueError(f"horizon must be >= 0 s, got {t}")
        vp, vq = (self.rate_par * t) ** 2, (self.rate_perp * t) ** 2
        for ts, a, b in zip(self.horizons_s, self.var_par, self.var_perp):
            if abs(ts - t) <= 1e-9 * max(1.0, t):
                vp, vq = a, b
                break
        floor = self.min_std**2
        return max(vp, floor), max(vq, floor)

    def predict(self, states: torch.Tensor, k_steps: int, h: float = DEFAULT_H) -> GaussianPrediction:
        """Gaussian prediction ``k_steps`` steps of ``h`` s ahead.

        Args:
            states: ``(B, 4)`` current (smoothed) states ``(x [m], y [m], theta [rad], v [m/s])``.
            k_steps: horizon ``k >= 0`` in steps.
            h: step length (s); the horizon is ``t = k h`` seconds.

        Returns:
            :class:`GaussianPrediction` with ``mean (B, 2)`` (m), ``cov (B, 2, 2)``
            (m^2) and ``state_mean (B, 4)`` (heading and speed unchanged); same
            dtype and device as ``states``.
        """
        check_states(states, "states", 4)
        if states.dim() != 2:
            raise ValueError(f"states must be (B, 4), got {tuple(states.shape)}")
        if isinstance(k_steps, bool) or int(k_steps) != k_steps or k_steps < 0:
            raise ValueError(f"k_steps must be an integer >= 0, got {k_steps!r}")
        if not h > 0:
            raise ValueError(f"time step h must be positive, got {h}")
        t = int(k_steps) * h
        x, y, th, v = states.unbind(-1)
        c, s = torch.cos(th), torch.sin(th)
        mean = torch.stack([x + t * v * c, y + t * v * s], -1)
        vp, vq = self.variances(t)
        # R diag(vp, vq) R^T with R = [[c, -s], [s, c]]
        cxx = vp * c * c + vq * s * s
        cyy = vp * s * s + vq * c * c
        cxy = (vp - vq) * c * s
        cov = torch.stack([torch.stack([cxx, cxy], -1), torch.stack([cxy, cyy], -1)], -2)
        state_mean = torch.stack([mean[:, 0], mean[:, 1], th, v], -1)
        return GaussianPrediction(mean=mean, cov=cov, state_mean=state_mean)
