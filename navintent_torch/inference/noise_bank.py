"""The noise bank: a constant-velocity Kalman filter run under a grid of noise hypotheses, whose
posterior over them is inferred per person from the positions just measured.

Annotated and tracked positions differ in how noisy they are and people in how steadily they
walk: on one street the positions are smooth (the last step is the best velocity), on another
they jitter by centimetres, so that the last step's velocity is mostly noise and a velocity
averaged over several steps forecasts better. A single tracker tuned on pooled training data
fits the majority of it. The bank instead runs, for every pair ``(sigma_a, sigma_r)`` of
:class:`NoiseBankConfig` (white acceleration noise, m/s^2 per sqrt(s), and position noise,
m), the same two-axis constant-velocity Kalman filter over a person's last positions, and weighs
the hypotheses by their marginal likelihood of those positions (the prediction-error
decomposition) under a prior over the grid (default uniform):
``P(j | z_1..n) ∝ prior_j prod_k N(z_k; predicted_k^j, S_k^j)``. Each hypothesis ends with a
Gaussian over position and velocity; the bank's estimate is their mixture.

* :func:`noise_bank_posterior`: the filters over ``(B, n, 2)`` positions, batched over people
  and hypotheses (the loop runs over the ``n`` positions only), as a :class:`NoiseBankEstimate`;
* :meth:`NoiseBankEstimate.sample_states`: start states ``(x, y, theta, v)`` drawn from the
  mixture (a hypothesis per draw, then position and velocity from its Gaussian): what a particle
  forecast with ``ForecastConfig.start = "noise_bank"`` starts from
  (:meth:`~navintent_torch.inference.human_model.HumanModel.predict`);
* :meth:`NoiseBankEstimate.mean_state`: the mixture's mean position and velocity (a constant-velocity
  forecast from it is the benchmark's ``cv-bank``);
* a missed measurement (a NaN row) is predicted through, so the online predictor's windows of
  positions at the model's steps may have gaps;
* with ``ForecastConfig.bank_accel_scale > 0`` each forecast particle keeps the white acceleration
  of the hypothesis it was drawn from (``sample_states(..., return_hypotheses=True)``,
  :attr:`NoiseBankEstimate.accel_std`) as process noise (an option; README says what it measured).

The model per axis: state ``(p, v)``, ``p' = p + dt v``, ``v' = v + w`` with white acceleration of
spectral density ``sigma_a^2`` (``Q = sigma_a^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]]``), measured
``z = p + e``, ``e ~ N(0, sigma_r^2)``. It starts at the first position with variance
``sigma_r^2`` and at velocity 0 with standard deviation ``velocity_std``: the first position only
sets the origin, and the likelihood is that of the following ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..model.dynamics import V_MAX
from .rng import _normal, _uniform

__all__ = ["NoiseBankConfig", "NoiseBankEstimate", "noise_bank_posterior", "DEFAULT_NOISE_BANK"]


@dataclass(frozen=True)
class NoiseBankConfig:
    """The hypotheses of the noise bank and its priors.

    Attributes:
        accel_stds: ``sigma_a`` candidates (m/s^2 per sqrt(s)): how fast the velocity may drift.
        meas_stds: ``sigma_r`` candidates (m): the position noise.
        velocity_std: prior standard deviation (m/s) of each velocity component at the first
            position (its mean is 0).
        window: at most this many of the latest positions are filtered (>= 2).
        log_prior: ``None`` (uniform over the ``len(accel_stds) * len(meas_stds)`` pairs) or their
            log prior weights, ``accel_stds``-major (normalized on use).
    """

    accel_stds: tuple[float, ...] = (0.05, 0.2, 0.5, 1.0, 2.0, 4.0)
    meas_stds: tuple[float, ...] = (0.003, 0.01, 0.03, 0.06, 0.1, 0.2)
    velocity_std: float = 1.5
    window: int = 8
    log_prior: tuple[float, ...] | None = None

    def __post_init__(self):
        for name in ("accel_stds", "meas_stds"):
            v = getattr(self, name)
            if len(v) == 0 or any(not (float(x) > 0 and math.isfinite(float(x))) for x in v):
                raise ValueError(f"{name} must be a non-empty tuple of positive finite values, got {v}")
        if not (self.velocity_std > 0 and math.isfinite(self.velocity_std)):
            raise ValueError(f"velocity_std must be positive and finite, got {self.velocity_std}")
        if isinstance(self.window, bool) or not isinstance(self.window, int) or self.window < 2:
            raise ValueError(f"window must be an int >= 2, got {self.window!r}")
        if self.log_prior is not None:
            if len(self.log_prior) != self.n_hypotheses:
                raise ValueError(
                    f"log_prior must have {self.n_hypotheses} entries (accel_stds x meas_stds), "
                    f"got {len(self.log_prior)}"
                )
            lp = [float(x) for x in self.log_prior]
            if any(math.isnan(x) or x == math.inf for x in lp) or all(x == -math.inf for x in lp):
                raise ValueError("log_prior must be finite or -inf, and not -inf everywhere")

    @property
    def n_hypotheses(self) -> int:
        return len(self.accel_stds) * len(self.meas_stds)

    def grid(self, dtype=torch.float64, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(sigma_a (H,), sigma_r (H,))`` of the ``H`` hypotheses, ``accel_stds``-major."""
        a = torch.tensor(self.accel_stds, dtype=dtype, device=device)
        r = torch.tensor(self.meas_stds, dtype=dtype, device=device)
        aa, rr = torch.meshgrid(a, r, indexing="ij")
        return aa.reshape(-1), rr.reshape(-1)

    def prior(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """``(H,)`` normalized log prior."""
        if self.log_prior is None:
            return torch.full((self.n_hypotheses,), -math.log(self.n_hypotheses), dtype=dtype, device=device)
        lp = torch.tensor(self.log_prior, dtype=dtype, device=device)
        return lp - torch.logsumexp(lp, 0)


DEFAULT_NOISE_BANK = NoiseBankConfig()
"""The bank a model with ``ForecastConfig.start = "noise_bank"`` uses: 6 x 6 hypotheses from
nearly constant velocity (0.05) to 4 m/s^2 per sqrt(s), and from 3 mm to 20 cm of position noise,
uniform prior, the last 8 positions (the ETH/UCY observation). It is not stored with a model (a
model saved with ``start = "noise_bank"`` uses this default when loaded), so a change of it here is
a change of every such model."""


@dataclass
class NoiseBankEstimate:
    """The bank's filters after the last position, for ``B`` people and ``H`` hypotheses.

    Attributes:
        log_post: ``(B, H)`` normalized log posterior over the hypotheses.
        mean: ``(B, H, 2, 2)`` per hypothesis and axis (x, y), the mean of (position [m],
            velocity [m/s]).
        cov: ``(B, H, 2, 2)`` per hypothesis, the (position, velocity) covariance of one axis (the
            same for both: the axes share the noise and the filter's gain), m^2, m^2/s, m^2/s^2.
        log_evidence: ``(B, H)`` log marginal likelihood of the positions after the first.
        accel_std: ``(H,)`` each hypothesis's white acceleration ``sigma_a`` (m/s^2 per sqrt(s)), or
            ``None`` where unknown (an estimate built by hand).
    """

    log_post: torch.Tensor
    mean: torch.Tensor
    cov: torch.Tensor
    log_evidence: torch.Tensor
    accel_std: torch.Tensor | None = None

    def mean_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(position (B, 2) [m], velocity (B, 2) [m/s])``: the mixture's means."""
        w = self.log_post.exp()[..., None, None]
        m = (w * self.mean).sum(1)  # (B, 2 axes, (p, v))
        return m[..., 0], m[..., 1]

    def sample_states(
        self,
        n: int,
        generator=None,
        scale: float = 1.0,
        tail_fraction: float = 0.0,
        tail_scale: float = 1.0,
        v_max: float = V_MAX,
        dtype=None,
        heading: torch.Tensor | None = None,
        return_hypotheses: bool = False,
    ):
        """``(B, n, 4)`` start states (x [m], y [m], theta [rad], v [m/s]) drawn from the mixture.

        Each draw picks a hypothesis by its posterior (one uniform, inverse CDF), then position and
        velocity from its Gaussian with the standard deviations times ``scale`` (``0``: its mean);
        the first ``round(tail_fraction n)`` draws use ``tail_scale`` times that (a heavy-tailed
        start, as :func:`~navintent_torch.inference.predict.predict_pf`'s). Heading and speed are
        the velocity's direction and length, the speed clipped to ``[0, v_max]``; a draw with no
        velocity at all (``scale = 0`` for a person at rest) takes ``heading (B,)`` (rad) where
        given, else 0. With ``return_hypotheses`` also each draw's hypothesis: ``(states, j (B, n)
        int64)``, an index into the ``H`` hypotheses (``accel_std[j]`` is its acceleration noise).

        Randomness: ``(B, n)`` uniforms, then ``(B, n, 4)`` normals, from ``generator`` (a
        :class:`~navintent_torch.inference.rng.TrajectoryRNG`, a ``torch.Generator`` or ``None``).
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        if not (scale >= 0 and math.isfinite(scale)):
            raise ValueError(f"scale must be finite and >= 0, got {scale}")
        if not 0.0 <= tail_fraction < 1.0 or not (tail_scale > 0 and math.isfinite(tail_scale)):
            raise ValueError(
                f"tail_fraction must lie in [0, 1) and tail_scale be positive, got {tail_fraction}, {tail_scale}"
            )
        B, H = self.log_post.shape
        dtype = dtype or self.mean.dtype
        device = self.mean.device
        u = _uniform(generator, B, (n,), torch.float64, device)  # (B, n)
        eps = _normal(generator, B, (n, 4), torch.float64, device)  # (B, n, 4): (p_x, p_y, v_x, v_y) whitened
        cdf = self.log_post.double().exp().cumsum(-1)
        j = torch.searchsorted(cdf / cdf[:, -1:], u.contiguous(), right=True).clamp_(max=H - 1)  # (B, n)
        mean = self.mean.double().gather(1, j[..., None, None].expand(B, n, 2, 2))  # (B, n, axis, (p, v))
        L_h = torch.linalg.cholesky(self.cov.double() + 1e-15 * torch.eye(2, dtype=torch.float64, device=device))
        L = L_h.gather(1, j[..., None, None].expand(B, n, 2, 2))  # (B, n, 2, 2): each draw's hypothesis's factor
        k = int(round(tail_fraction * n))
        if k and tail_scale != 1.0:
            eps[:, :k] *= tail_scale
        e = eps.reshape(B, n, 2, 2) * scale  # (B, n, (p, v) draw, axis)
        # per axis a: (p, v)_a = mean_a + L e_a, with e_a = (e[..., 0, a], e[..., 1, a])
        pv = mean + torch.einsum("bnij,bnja->bnai", L, e)  # (B, n, axis, (p, v))
        vx, vy = pv[..., 0, 1], pv[..., 1, 1]
        length = torch.sqrt(vx * vx + vy * vy)
        theta = torch.atan2(vy, vx)
        if heading is not None:
            if tuple(heading.shape) != (B,):
                raise ValueError(f"heading must be ({B},), got {tuple(heading.shape)}")
            theta = torch.where(length > 1e-12, theta, heading.to(device=device, dtype=torch.float64)[:, None])
        out = torch.stack([pv[..., 0, 0], pv[..., 1, 0], theta, length.clamp(0.0, v_max)], -1).to(dtype)
        return (out, j) if return_hypotheses else out


def noise_bank_posterior(
    positions: torch.Tensor, dt: float, settings: NoiseBankConfig = DEFAULT_NOISE_BANK
) -> NoiseBankEstimate:
    """Run the bank over each person's latest positions.

    Args:
        positions: ``(B, n, 2)`` measured positions (m), oldest first, ``dt`` s apart, ``n >= 1``;
            only the last ``settings.window`` are used. A NaN row (both coordinates) is a missed
            measurement: the filters predict through it (an unobserved step) and start at each
            person's first measured position in the window, so leading NaNs are as if the window
            began later. With one measured position the estimate is the prior (velocity 0 with
            ``velocity_std``, the hypotheses' prior): a forecast does not start from that
            (:meth:`~navintent_torch.inference.human_model.HumanModel.predict` starts from the
            tracker's state with fewer than two positions).
        dt: seconds between consecutive positions (> 0).
        settings: the :class:`NoiseBankConfig`.

    Returns:
        A :class:`NoiseBankEstimate` (float64, on ``positions``' device).

    Raises:
        ValueError: bad shapes or ``dt``, an infinite coordinate, a row with one coordinate NaN,
            or a person without any measured position in the window.
    """
    if positions.dim() != 3 or positions.shape[-1] != 2 or positions.shape[1] < 1:
        raise ValueError(f"positions must be (B, n >= 1, 2), got {tuple(positions.shape)}")
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be positive and finite, got {dt}")
    if not isinstance(settings, NoiseBankConfig):
        raise TypeError(f"settings must be a NoiseBankConfig, got {type(settings).__name__}")
    z = positions[:, -settings.window :].double()
    nan = torch.isnan(z)
    if bool(torch.isinf(z).any()) or bool((nan[..., 0] != nan[..., 1]).any()):
        raise ValueError(
            "positions has infinite values or a row with only one coordinate NaN (a missed measurement is NaN in both)"
        )
    seen = ~nan[..., 0]  # (B, n) measured
    if not bool(seen.any(1).all()):
        raise ValueError(
            f"person(s) {(~seen.any(1)).nonzero().squeeze(1).tolist()} have no measured position in the "
            f"window of {z.shape[1]}"
        )
    B, n, _ = z.shape
    dev = z.device
    sa, sr = settings.grid(device=dev)
    H = sa.numel()
    R = sr * sr  # (H,)
    F = torch.tensor([[1.0, dt], [0.0, 1.0]], dtype=torch.float64, device=dev)
    Q = (sa * sa)[:, None, None] * torch.tensor(
        [[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]], dtype=torch.float64, device=dev
    )  # (H, 2, 2)
    P0 = torch.zeros(H, 2, 2, dtype=torch.float64, device=dev)
    P0[:, 0, 0], P0[:, 1, 1] = R, settings.velocity_std**2
    zz = torch.where(nan, torch.zeros_like(z), z)
    if bool(seen.all()):
        # every position measured: the covariance and gain do not depend on the person, run once per hypothesis
        P = P0.clone()
        x = torch.zeros(B, H, 2, 2, dtype=torch.float64, device=dev)  # (B, H, axis, (p, v))
        x[..., 0] = zz[:, None, 0, :]
        ll = torch.zeros(B, H, dtype=torch.float64, device=dev)
        for k in range(1, n):  # loop over time
            x = x @ F.T
            P = F @ P @ F.T + Q
            S = P[:, 0, 0] + R  # (H,)
            K = P[:, :, 0] / S[:, None]  # (H, 2)
            innov = zz[:, None, k, :] - x[..., 0]  # (B, H, axis)
            ll = ll - 0.5 * (innov * innov / S[None, :, None] + torch.log(2 * math.pi * S)[None, :, None]).sum(-1)
            x = x + innov[..., None] * K[None, :, None, :]
            P = P - K[:, :, None] * P[:, None, 0, :]
            P = 0.5 * (P + P.transpose(-1, -2))
        P = P[None].expand(B, H, 2, 2).clone()
    else:
        # missed measurements: each person's own covariance (B, H, 2, 2); a person starts at their first measurement
        P = P0[None].expand(B, H, 2, 2).clone()
        x = torch.zeros(B, H, 2, 2, dtype=torch.float64, device=dev)
        ll = torch.zeros(B, H, dtype=torch.float64, device=dev)
        started = torch.zeros(B, dtype=torch.bool, device=dev)
        for k in range(n):  # loop over time
            first = seen[:, k] & ~started
            if bool(first.any()):
                x = torch.where(
                    first[:, None, None, None],
                    zz[:, None, k, :, None] * torch.tensor([1.0, 0.0], dtype=torch.float64, device=dev),
                    x,
                )
            go = started  # predict (and update where measured) the people already started
            if bool(go.any()):
                xp = x @ F.T
                Pp = F @ P @ F.T + Q
                upd = go & seen[:, k]
                S = Pp[..., 0, 0] + R  # (B, H)
                K = Pp[..., :, 0] / S[..., None]  # (B, H, 2)
                innov = zz[:, None, k, :] - xp[..., 0]  # (B, H, axis)
                dll = -0.5 * (innov * innov / S[..., None] + torch.log(2 * math.pi * S)[..., None]).sum(-1)
                xu = xp + innov[..., None] * K[:, :, None, :]
                Pu = Pp - K[..., :, None] * Pp[..., None, 0, :]
                Pu = 0.5 * (Pu + Pu.transpose(-1, -2))
                x = torch.where(upd[:, None, None, None], xu, torch.where(go[:, None, None, None], xp, x))
                P = torch.where(upd[:, None, None, None], Pu, torch.where(go[:, None, None, None], Pp, P))
                ll = ll + torch.where(upd[:, None], dll, torch.zeros_like(dll))
            started = started | first
    log_post = ll + settings.prior(device=dev)[None]
    log_post = log_post - torch.logsumexp(log_post, -1, keepdim=True)
    return NoiseBankEstimate(log_post=log_post, mean=x, cov=P, log_evidence=ll, accel_std=sa)
